"""Still water: bottom pressure and profile against rho g H; neighbour overflow is re-run, not ignored."""

import numpy as np
import pytest

import mpsjax  # noqa: F401
from mpsjax.config import load_config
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


@pytest.mark.parametrize("source", ["O-PND", "P-PND", "O-PND-DF", "P-PND-DF"])
def test_hydrostatic_pressure_matches_rho_g_h(source):
    res = run(_case(source))
    d = res.diagnostics
    rho_g = 997.0 * 9.81
    t = d["time"]
    late = t > t[-1] / 2
    bottom = res.probes["bottom"][late].mean()
    # the bottom wall particle sits l0/2 below the floor, the Dirichlet layer l0/2 below the surface: rho g H
    assert bottom == pytest.approx(rho_g * DEPTH, rel=0.02)
    # profile in the middle of the tank over the depth (fluid particles), against rho g (H - l0/2 - y)
    st = res.state
    pos, p = np.asarray(st.position), np.asarray(st.pressure)
    fluid = res.model.kind == 0
    mid = fluid & (np.abs(pos[:, 0] - 0.2) < 0.1) & (pos[:, 1] < DEPTH - 2 * L0)
    expected = rho_g * (DEPTH - L0 / 2 - pos[mid, 1])
    assert np.max(np.abs(p[mid] - expected)) < 0.03 * rho_g * DEPTH * 3  # single instant: 3x the mean tolerance
    assert np.abs(np.mean(p[mid] - expected)) < 0.03 * rho_g * DEPTH
    assert int(d["escaped"].max()) == 0
    assert d["ppe_converged"].all()
    assert d["max_speed"].max() < 0.05 * np.sqrt(9.81 * DEPTH)


def test_neighbour_overflow_is_detected_and_the_chunk_rerun():
    tight = run(_case("P-PND-DF", **{"neighbors.capacity_multiplier": 1.0, "time.end": 0.6}))
    roomy = run(_case("P-PND-DF", **{"neighbors.capacity_multiplier": 2.0, "time.end": 0.6}))
    assert tight.reallocations >= 1 and roomy.reallocations == 0
    assert not tight.diagnostics["overflow"].any()
    np.testing.assert_allclose(tight.probes["bottom"], roomy.probes["bottom"], rtol=1e-6, atol=1e-3)
