"""The chunk of `mpsjax run` (`step.make_run_chunk`): one compiled program for every number of steps up to its
capacity, chunks that add up to the same steps end alike, and runs whose output intervals differ share it."""

import jax
import numpy as np

import mpsjax.simulate as simulate
from mpsjax.config import load_config
from mpsjax.model import build_model
from mpsjax.step import make_run_chunk

CASE = {"case": "column", "particle_spacing": 0.02, "reference_height": 0.1,
        "tank": {"length": 0.2, "height": 0.2}, "fluid": {"blocks": [[0, 0, 0.1, 0.1]]},
        "time": {"dt": 1e-3, "end": 0.07, "output_every": 0.07}, "probes": {"pressure": []}}


def test_one_program_takes_any_number_of_steps_up_to_its_capacity_and_three_then_two_are_five():
    model, state, params = build_model(load_config(CASE))
    nbrs = model.search.allocate(state.position)
    chunk = jax.jit(make_run_chunk(model, simulate.CHUNK_STEPS))  # the program of the runs below
    five, _, d5 = chunk(state, nbrs, params, np.int32(5))
    mid, nb, d3 = chunk(state, nbrs, params, np.int32(3))
    end, _, d2 = chunk(mid, nb, params, np.int32(2))
    np.testing.assert_array_equal(np.asarray(end.position), np.asarray(five.position))
    np.testing.assert_array_equal(np.asarray(end.pressure), np.asarray(five.pressure))
    for name in ("time", "ppe_iterations", "ppe_residual", "max_speed"):
        got = np.concatenate([np.asarray(getattr(d3, name))[:3], np.asarray(getattr(d2, name))[:2]])
        np.testing.assert_array_equal(got, np.asarray(getattr(d5, name))[:5])
    np.testing.assert_allclose(np.asarray(d5.time)[:5], 1e-3 * np.arange(1, 6), rtol=1e-12)
    assert np.asarray(d5.ppe_iterations)[:5].min() > 0
    assert not np.asarray(d5.time)[5:].any() and not np.asarray(d3.time)[3:].any()  # rows past n: no step
    assert chunk._cache_size() == 1  # every length from the one compiled program


def test_runs_with_other_output_intervals_and_a_partial_last_interval_build_one_chunk_each_and_end_alike(monkeypatch):
    """70 steps: one interval longer than a chunk (64 + 6 steps), or 7 of 10, or 3 of 30 and a last one of 10: the
    runner builds one program each time and every run ends in the same state to the last bit."""
    built = []

    def counted(model, capacity):
        built.append(capacity)
        return make_run_chunk(model, capacity)

    monkeypatch.setattr(simulate, "make_run_chunk", counted)
    ends = []
    for every in ("0.07", "0.01", "0.03"):
        res = simulate.run(load_config(CASE, [f"time.output_every={every}"]))
        assert len(res.diagnostics["time"]) == 70
        np.testing.assert_allclose(res.diagnostics["time"], 1e-3 * np.arange(1, 71), rtol=1e-12)
        ends.append(np.asarray(res.state.position))
    assert built == [simulate.CHUNK_STEPS] * 3
    for end in ends[1:]:
        np.testing.assert_array_equal(end, ends[0])
