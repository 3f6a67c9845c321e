"""A multiresolution model whose conversions run out of spare slots grows them and re-runs the chunk (issue 5)."""

from pathlib import Path

import h5py
import jax
import numpy as np
import pytest

import mpsjax.simulate as simulate
from mpsjax.config import load_config
from mpsjax.model import SlotInsertion, build_model, grow_slots
from mpsjax.multires import SHORT_COARSE, SHORT_FINE, grow_table
from mpsjax.sweep import sweep

ROOT = Path(__file__).resolve().parents[1]
DAM_BREAK = ["particle_spacing=0.01", "tank.length=0.4", "tank.height=0.24", "fluid.blocks=[[0.0, 0.0, 0.16, 0.12]]",
             "reference_height=0.12", "time.dt=5e-4", "time.output_every=0.05", "probes.pressure=[]",
             "multires.enabled=true", "multires.fine_region=[0.2, -.inf, .inf, .inf]", "multires.spare=0.02"]


def test_slot_insertion_moves_old_indices_past_the_new_slots():
    ins = SlotInsertion(at_fine=3, fine=2, at_end=5, coarse=1)
    np.testing.assert_array_equal(ins.index(np.arange(7)), [0, 1, 2, 5, 6, 8, 9])  # 5, 6: fictitious / padding
    np.testing.assert_array_equal(ins.insert(np.arange(5), -1), [0, 1, 2, -1, -1, 3, 4, -1])
    batched = ins.insert(np.arange(10).reshape(2, 5), -1, axis=1)
    np.testing.assert_array_equal(batched[1], [5, 6, 7, -1, -1, 8, 9, -1])


def _sets(table, rows):
    idx = np.asarray(table.idx)
    pad = idx.max()
    return [set(idx[r][idx[r] < pad].tolist()) for r in rows]


def _still_tank():
    return load_config(ROOT / "configs" / "hydrostatic_multires.yaml", [
        "particle_spacing=0.02", "tank.length=0.64", "fluid.blocks=[[0, 0, 0.64, 0.48]]", "reference_height=0.48",
        "multires.fine_region=[-.inf, -.inf, 0.32, .inf]"])


@pytest.mark.parametrize("short", [SHORT_FINE, SHORT_COARSE])
def test_only_the_side_that_ran_short_gets_more_spare_slots(short):
    model, state, _ = build_model(_still_tank())
    new, grown, ins = grow_slots(model, state, short)
    assert (new.spare[0] > model.spare[0]) == (short == SHORT_FINE)
    assert (new.spare[1] > model.spare[1]) == (short == SHORT_COARSE)
    assert new.n_particles == model.n_particles + ins.fine + ins.coarse
    assert new.search.n_fine == model.search.n_fine + ins.fine


def test_a_grown_border_map_is_the_map_of_the_grown_model():
    """Renumbering the map (`grow_table`) gives what a map built over the grown model gives: the same neighbours,
    fictitious parents and representatives, on both sides of the border of a still tank."""
    model, state, _ = build_model(_still_tank())
    table = simulate.allocate_neighbors(model, state)
    new, grown, ins = grow_slots(model, state, SHORT_FINE | SHORT_COARSE)
    assert ins.fine > 0 and ins.coarse > 0
    np.testing.assert_array_equal(new.kind, np.asarray(ins.insert(model.kind, 0)))  # the new slots are fluid
    np.testing.assert_array_equal(np.asarray(grown.position)[np.asarray(grown.active)],
                                  np.asarray(state.position)[np.asarray(state.active)])
    moved = grow_table(table, ins, model.park, model.search.origin)
    fresh = simulate.allocate_neighbors(new, grown)
    assert fresh.caps == moved.caps
    live = np.nonzero(np.asarray(grown.active))[0]
    assert _sets(moved, live) == _sets(fresh, live)
    np.testing.assert_array_equal(np.asarray(moved.simplified), np.asarray(fresh.simplified))
    used = np.asarray(fresh.fictitious)
    np.testing.assert_array_equal(np.asarray(moved.fictitious), used)
    np.testing.assert_array_equal(np.sort(np.asarray(moved.parents)[used], axis=1),
                                  np.sort(np.asarray(fresh.parents)[used], axis=1))


def test_a_model_grown_by_spare_slots_has_the_border_map_shapes_of_one_built_with_them():
    """The map's capacities do not depend on the spare slots, so a grown model runs the program a model built with
    those slots compiles. Here the fine box holds no fluid at the start, only its walls (300 slots) and 4 spare
    ones, and the border rows are sized by the band alone: they had been capped at the fine slots, 304 rows
    against 368 in the grown model, which then compiled its chunk again."""
    model, state, _ = build_model(load_config(None, DAM_BREAK))
    new, grown, ins = grow_slots(model, state, SHORT_FINE)
    moved = grow_table(simulate.allocate_neighbors(model, state), ins, model.park, model.search.origin)
    fresh = simulate.allocate_neighbors(new, grown)
    assert moved.caps == fresh.caps
    assert jax.tree.map(np.shape, moved) == jax.tree.map(np.shape, fresh)


def test_a_small_dam_break_flows_across_the_border_conserving_fluid_volume_and_grows_its_spare_slots(tmp_path,
                                                                                                    monkeypatch):
    """The front enters the fine region and splits; the model starts with 4 spare fine slots and needs 48 by 0.2 s: it
    grows them and re-runs the chunk instead of stopping, and ends where a model built with the grown slots from
    the start ends (to rounding)."""
    res = simulate.run(load_config(None, DAM_BREAK + ["time.end=0.2"]), tmp_path)
    d = res.diagnostics
    start, _, _ = build_model(load_config(None, DAM_BREAK + ["time.end=0.2"]))
    assert res.slot_growths >= 1 and res.model.spare[0] > 4 * start.spare[0]
    assert d["converted"].sum() >= 40 and not d["out_of_slots"].any()  # coarse particles split at the front
    assert not d["overflow"].any() and d["ppe_converged"].all()
    # the fine box is empty at the start: the map's first capacities must still hold the flow across the border
    # (a re-allocation recompiles the whole step; before the lattice floors this run needed one)
    assert res.reallocations == 0
    with h5py.File(res.path) as f:
        assert f.attrs["status"] == "completed" and f.attrs["n_particles"] == res.model.n_particles
        np.testing.assert_array_equal(f["diagnostics/converted"][:], d["converted"])  # the events, step by step
        vols = []
        for g in f["snapshots"].values():
            fluid = g["kind"][:] == 0
            assert np.all(g["position"][:][:, 1] > -0.1)  # parked spare slots are not written
            vols.append(np.sum(g["spacing"][:][fluid] ** 2))
    np.testing.assert_allclose(vols, vols[0], rtol=1e-12)  # 1 coarse = 4 fine, exactly, through every growth
    act = np.asarray(res.state.active)
    assert np.max(np.asarray(res.state.position)[act & (res.model.kind == 0), 0]) > 0.25
    built = simulate.build_model

    def with_grown_slots(cfg, spare=None):
        return built(cfg, spare=res.model.spare if spare is None else spare)

    monkeypatch.setattr(simulate, "build_model", with_grown_slots)
    ref = simulate.run(load_config(None, DAM_BREAK + ["time.end=0.2"]))
    assert ref.slot_growths == 0 and ref.model.n_particles == res.model.n_particles
    np.testing.assert_array_equal(d["converted"], ref.diagnostics["converted"])
    np.testing.assert_array_equal(act, np.asarray(ref.state.active))
    gap = np.abs(np.asarray(res.state.position)[act] - np.asarray(ref.state.position)[act]).max()
    print(f"largest position difference from the model built with the grown slots: {gap:.2e} m")
    assert gap < 1e-10


def test_a_batched_multires_sweep_grows_its_spare_slots_and_matches_single_runs(tmp_path):
    """In the `vmap` form (the form of GPUs and several devices; its border maps are updated member by member,
    `BorderMapping.update_batch`), with conversions and one growth of the spare slots. The growth is the same host
    code in the `map` form, whose multiresolution chunk `tests/test_sweep.py` checks against single runs. The
    members' densities are 1e-10 apart, so one single run is the reference of both."""
    over = DAM_BREAK + ["time.end=0.1"]  # one growth, in the second chunk
    densities = [1000.0, 1000.0 * (1 + 1e-10)]
    start, _, _ = build_model(load_config(None, over))
    single = simulate.run(load_config(None, over + ["fluid.density=1000.0"]))
    assert single.slot_growths >= 1 and single.diagnostics["converted"].sum() > 0  # coarse particles split
    res = sweep(load_config(None, over), "fluid.density", densities, out_dir=tmp_path / "sweep", vectorize="vmap")
    assert res.mode == "batched" and res.vectorize == "vmap"
    assert [m.status for m in res.members] == ["completed"] * 2
    for m in res.members:
        assert m.n_particles == single.model.n_particles > start.n_particles  # grown
        np.testing.assert_array_equal(m.diagnostics["converted"], single.diagnostics["converted"])
        np.testing.assert_array_equal(m.diagnostics["ppe_iterations"], single.diagnostics["ppe_iterations"])
        np.testing.assert_allclose(m.diagnostics["max_speed"], single.diagnostics["max_speed"], rtol=1e-9, atol=1e-12)
