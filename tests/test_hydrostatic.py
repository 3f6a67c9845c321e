"""Still water: bottom pressure and profile against rho g H; neighbour overflow is re-run, not ignored."""

import numpy as np
import pytest

import mpsjax  # noqa: F401
from mpsjax.config import load_config
from mpsjax.metrics import hydrostatic_errors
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
def runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("hydro")
    return {source: run(_case(source), out / source) for source in SOURCES}


@pytest.mark.parametrize("source", SOURCES)
def test_hydrostatic_pressure_is_within_2_percent_of_rho_g_h(runs, source):
    """Second half of 1.5 s: bottom within 2 % of rho g H, profile within 3 % (mean over snapshots)."""
    res = runs[source]
    e = hydrostatic_errors(res.path, DEPTH, (0.1, 0.3))
    assert e["snapshots"] >= 10
    assert abs(e["bottom"] - 1.0) < 0.02
    assert abs(e["profile_mean"]) < 0.03
    d = res.diagnostics
    assert int(d["escaped"].max()) == 0
    assert d["ppe_converged"].all()
    assert d["max_speed"].max() < 0.15 * np.sqrt(9.81 * DEPTH)


def test_neighbour_overflow_is_detected_and_the_chunk_rerun():
    """A table 12 slots short overflows in the first chunk, grows and re-runs it; a run that starts with the table
    it grows into (one compiled chunk for both) gives the same answers."""
    from mpsjax.model import build_model
    from mpsjax.simulate import allocate_neighbors, grown_capacity

    cfg = _case("P-PND-DF", **{"neighbors.capacity_multiplier": 1.0, "time.end": 0.3})
    model, state, _ = build_model(cfg)
    # in its first chunk the tight table runs out of all three capacities (its rows and near rows at once, a strip
    # run as the column moves), so all three grow
    grown = grown_capacity(0, allocate_neighbors(model, state, -12))
    tight = run(cfg, extra_capacity=-12)
    roomy = run(cfg, extra_capacity=grown)
    assert tight.reallocations >= 1 and roomy.reallocations == 0
    assert tight.capacities == roomy.capacities and set(tight.capacities) == {"row", "run", "near"}
    assert not tight.diagnostics["overflow"].any()
    np.testing.assert_allclose(tight.probes["bottom"], roomy.probes["bottom"], rtol=1e-6, atol=1e-3)


def test_a_table_that_keeps_overflowing_stops_the_run_with_a_clear_message():
    """Each re-run grows the table (a quarter of its width more) until MAX_REALLOCATIONS in a row, then stops."""
    from types import SimpleNamespace

    from mpsjax.model import build_model
    from mpsjax.simulate import MAX_REALLOCATIONS, SimulationError, allocate_neighbors, run_growing

    model, state, params = build_model(_case("P-PND-DF"))
    widths = []

    def always_overflows(st, nb, p):
        widths.append(nb.idx.shape[1])
        return st, nb, SimpleNamespace(overflow=np.array([False, True]))

    with pytest.raises(SimulationError, match=r"step 7: the neighbour table keeps overflowing after 10 re-allocations"):
        run_growing(always_overflows, model, state, allocate_neighbors(model, state), params, where="step 7")
    assert len(widths) == MAX_REALLOCATIONS + 1
    assert all(b >= a + max(4, a // 4) for a, b in zip(widths, widths[1:], strict=False))

    def fine(st, nb, p):
        return st, nb, SimpleNamespace(overflow=np.array([False, False]))

    nbrs = allocate_neighbors(model, state)
    used, _, grown = run_growing(fine, model, state, nbrs, params)
    assert grown == 0 and used is nbrs


@pytest.mark.parametrize("bit", ["ROW", "RUN", "NEAR"])
def test_a_chunk_re_run_grows_only_the_capacity_its_steps_ran_out_of(bit):
    """The re-run loop reads which capacity ran out from the steps' overflow bits and grows that one alone: the
    other capacities of the new table are those of a first allocation at the same state."""
    from types import SimpleNamespace

    from mpsjax import neighbors
    from mpsjax.model import build_model
    from mpsjax.simulate import allocate_neighbors, run_growing

    model, state, params = build_model(_case("P-PND-DF"))
    flag = getattr(neighbors, bit)
    seen = []

    def overflows_once(st, nb, p):
        seen.append(nb)
        return st, nb, SimpleNamespace(overflow=np.array([0, flag if len(seen) == 1 else 0, 0], np.int32))

    first = allocate_neighbors(model, state)
    used, _, grown = run_growing(overflows_once, model, state, first, params)
    assert grown == 1 and used is seen[-1] and used.near is not None
    sizes = {b: (t.idx.shape[1], t.cell_capacity, t.near.shape[1]) for b, t in (("before", first), ("after", used))}
    changed = [k for k, (a, b) in zip(("ROW", "RUN", "NEAR"), zip(*sizes.values(), strict=True), strict=True)
               if a != b]
    assert changed == [bit]
    k = ("ROW", "RUN", "NEAR").index(bit)
    assert sizes["after"][k] >= sizes["before"][k] + 4
