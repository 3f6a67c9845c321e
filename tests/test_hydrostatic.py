"""Still water: bottom pressure and profile against rho g H; neighbour overflow is re-run, not ignored."""

import numpy as np
import pytest

import mpsjax  # noqa: F401
from mpsjax.config import load_config
from mpsjax.metrics import hydrostatic_profile_error
from mpsjax.simulate import run

L0 = 0.02
DEPTH = 0.3


def _case(source, **over):
    data = {"case": "hydro", "particle_spacing": L0, "reference_height": DEPTH,
            "tank": {"length": 0.4, "height": 0.4}, "fluid": {"blocks": [[0, 0, 0.4, DEPTH]]},
            "time": {"dt": 1e-3, "end": 1.5, "output_every": 0.05},
            "pressure": {"source": source, "tolerance": 1e-8},
            "probes": {"pressure": [{"name": "bottom", "position": [0.2, 0.0]}]}}
    return load_config(data, [f"{k}={v}" for k, v in over.items()])


SOURCES = ["O-PND", "P-PND", "O-PND-DF", "P-PND-DF"]


@pytest.fixture(scope="module")
def runs():
    return {source: run(_case(source)) for source in SOURCES}


def _errors(res):
    """Time-mean bottom pressure and mean/max profile error (fluid, tank middle), relative to rho g H."""
    rho_g = 997.0 * 9.81
    t = res.diagnostics["time"]
    late = t > t[-1] / 2
    bottom = res.probes["bottom"][late].mean() / (rho_g * DEPTH)
    err = hydrostatic_profile_error(res.state.position, res.state.pressure, res.model.kind, DEPTH, L0, rho_g,
                                    (0.1, 0.3))
    return bottom, float(np.mean(err)), float(np.max(np.abs(err)))


@pytest.mark.parametrize("source", SOURCES)
def test_hydrostatic_tank_stays_in_place_with_pressure_near_rho_g_h(runs, source):
    """Regression bounds of the current solver (README, 'Hydrostatic'): bottom within 6 %, profile mean within 10 %."""
    res = runs[source]
    d = res.diagnostics
    bottom, mean_err, _ = _errors(res)
    assert abs(bottom - 1.0) < 0.06
    assert abs(mean_err) < 0.10
    assert int(d["escaped"].max()) == 0
    assert d["ppe_converged"].all()
    assert d["max_speed"].max() < 0.25 * np.sqrt(9.81 * DEPTH)


@pytest.mark.xfail(strict=True, reason="open in issue 2: the time-mean bottom pressure is 4-5 % above rho g H "
                                       "once the initial square lattice has rearranged (README, 'Hydrostatic')")
@pytest.mark.parametrize("source", SOURCES)
def test_hydrostatic_pressure_meets_the_2_percent_target(runs, source):
    bottom, mean_err, _ = _errors(runs[source])
    assert abs(bottom - 1.0) < 0.02 and abs(mean_err) < 0.03


def test_neighbour_overflow_is_detected_and_the_chunk_rerun():
    tight = run(_case("P-PND-DF", **{"neighbors.capacity_multiplier": 1.0, "time.end": 0.3}), extra_capacity=-12)
    roomy = run(_case("P-PND-DF", **{"neighbors.capacity_multiplier": 2.0, "time.end": 0.3}))
    assert tight.reallocations >= 1 and roomy.reallocations == 0
    assert not tight.diagnostics["overflow"].any()
    np.testing.assert_allclose(tight.probes["bottom"], roomy.probes["bottom"], rtol=1e-6, atol=1e-3)
