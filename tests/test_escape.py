"""tank.on_escape: a particle thrown out of the top is removed and counted; one leaving through a wall stops."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mpsjax  # noqa: F401
from mpsjax.config import load_config
from mpsjax.model import build_model
from mpsjax.step import make_chunk

CASE = {"case": "splash", "particle_spacing": 0.02, "reference_height": 0.1,
        "tank": {"length": 0.2, "height": 0.2}, "fluid": {"blocks": [[0, 0, 0.2, 0.1]]},
        "time": {"dt": 1e-3, "end": 0.04, "output_every": 0.02}, "probes": {"pressure": []}}


def _launch(on_escape: str, velocity, steps: int = 40, shift=(0.0, 0.0)):
    """Run `steps` steps with the top fluid particle in the middle given `velocity` (m/s) and moved by `shift`
    (m) at the start."""
    model, state, params = build_model(load_config(CASE, [f"tank.on_escape={on_escape}"]))
    fluid = np.asarray(model.kind) == 0
    pos = np.asarray(state.position)
    top = np.where(fluid & (pos[:, 1] == pos[fluid, 1].max()))[0]
    i = int(top[np.argmin(np.abs(pos[top, 0] - 0.1))])
    state = dataclasses.replace(state, position=state.position.at[i].add(jnp.asarray(shift)),
                                velocity=state.velocity.at[i].set(jnp.asarray(velocity)))
    nbrs = model.search.allocate(state.position)
    final, _, diags = jax.jit(make_chunk(model, steps))(state, nbrs, params)
    return model, i, final, diags


def test_particle_thrown_out_of_the_top_is_removed_once_and_the_run_goes_on():
    model, i, final, d = _launch("remove", [0.0, 40.0])  # 0.04 m/s per step: out of the 0.3 m box in ~10 steps
    assert int(jnp.sum(d.removed)) == 1 and int(jnp.sum(d.escaped)) == 0
    assert bool(jnp.all(d.finite))
    assert not bool(final.active[i]) and int(jnp.sum(final.active)) == model.n_particles - 1
    assert float(final.position[i, 1]) > model.upper[1] and float(jnp.abs(final.velocity[i]).max()) == 0.0
    # the rest of the water is unaffected by the parked particle: it stays inside the box
    others = np.asarray(final.position)[np.arange(model.n_particles) != i]
    assert np.all(others[:, 1] < model.upper[1])


def test_default_stop_counts_the_same_particle_as_escaped():
    _, _, _, d = _launch("stop", [0.0, 40.0])
    assert int(jnp.sum(d.escaped)) >= 1 and int(jnp.sum(d.removed)) == 0


def test_particle_leaving_through_a_wall_is_never_removed():
    model, i, final, d = _launch("remove", [1.0, 0.0], steps=2, shift=(0.5, 0.0))  # beyond the right wall
    assert float(final.position[i, 0]) > model.upper[0]
    assert int(d.escaped[0]) == 1 and int(jnp.sum(d.removed)) == 0


def test_remove_is_recorded_in_the_result_file(tmp_path):
    from mpsjax.io import read_result
    from mpsjax.simulate import run

    run(load_config(CASE, ["tank.on_escape=remove"]), out_dir=tmp_path)
    res = read_result(tmp_path / "result.h5")
    assert res.status == "completed"
    assert res.diagnostics["removed"].shape == res.diagnostics["time"].shape
    assert int(res.diagnostics["removed"].sum()) == 0  # still water: nothing thrown out


def test_multiresolution_removal_frees_a_slot_of_its_resolution():
    """A fine and a coarse particle thrown out of the top of a multiresolution tank: both removed, the run goes on,
    each slot becomes a spare slot of its own resolution (parked where spare slots wait), and the fluid volume drops
    by exactly theirs, l0^2 + (2 l0)^2."""
    sets = ["particle_spacing=0.01", "tank.length=0.4", "tank.height=0.24", "fluid.blocks=[[0.0, 0.0, 0.4, 0.12]]",
            "reference_height=0.12", "time.dt=5e-4", "probes.pressure=[]", "multires.enabled=true",
            "multires.fine_region=[-.inf, -.inf, 0.2, .inf]", "multires.spare=0.05", "tank.on_escape=remove"]
    model, state, params = build_model(load_config(CASE, sets))
    fluid = (np.asarray(model.kind) == 0) & np.asarray(state.active)
    pos, scale = np.asarray(state.position), np.asarray(model.scale)
    launched = []
    for x, s in ((0.1, 1.0), (0.3, 2.0)):  # the top particle of each side, near its middle
        side = fluid & (scale == s)
        top = np.where(side & (pos[:, 1] > pos[side, 1].max() - 1e-9))[0]
        launched.append(int(top[np.argmin(np.abs(pos[top, 0] - x))]))
    state = dataclasses.replace(state, velocity=state.velocity.at[np.array(launched)].set(jnp.asarray([0.0, 40.0])))
    volume = float(np.sum(np.where(fluid, (scale * model.l0) ** 2, 0.0)))
    nbrs = model.search.allocate(state.position)
    final, _, d = jax.jit(make_chunk(model, 40))(state, nbrs, params)
    assert int(jnp.sum(d.removed)) == 2 and int(jnp.sum(d.escaped)) == 0 and bool(jnp.all(d.finite))
    active = np.asarray(final.active)
    assert not active[launched].any()
    np.testing.assert_array_equal(np.asarray(final.position)[launched], np.tile(model.park, (2, 1)))
    left = np.sum(np.where((np.asarray(model.kind) == 0) & active, (scale * model.l0) ** 2, 0.0))
    assert left == pytest.approx(volume - 5 * model.l0**2, rel=1e-12)


def _launch_up(headroom: float, chunks: int):
    """A particle launched at 2.3 m/s from the surface of a 0.1 m deep pool in a 0.2 m tank rises about 0.27 m in
    0.23 s, above the old domain top (half a wall height over the walls). Returns the model, its height after each
    chunk of 0.23 s, and the chunks' diagnostics."""
    model, state, params = build_model(load_config(CASE, [f"tank.headroom={headroom}"]))
    fluid = np.asarray(model.kind) == 0
    pos = np.asarray(state.position)
    top = np.where(fluid & (pos[:, 1] == pos[fluid, 1].max()))[0]
    i = int(top[np.argmin(np.abs(pos[top, 0] - 0.1))])
    state = dataclasses.replace(state, velocity=state.velocity.at[i].set(jnp.asarray([0.0, 2.3])))
    nbrs = model.search.allocate(state.position)
    chunk = jax.jit(make_chunk(model, 230))
    heights, diags = [], []
    for _ in range(chunks):
        state, nbrs, d = chunk(state, nbrs, params)
        heights.append(float(state.position[i, 1]))
        diags.append(d)
    return model, heights, diags


def test_splash_above_the_walls_falls_back_inside_the_headroom():
    model, (apex, landed), diags = _launch_up(1.0, 2)
    assert model.upper[1] == pytest.approx(0.4)  # the wall tops plus one wall height
    assert 0.3 < apex < model.upper[1]  # above the wall tops by more than half a wall height
    assert sum(int(jnp.sum(d.escaped)) for d in diags) == 0 and bool(jnp.all(diags[1].finite))
    assert landed < 0.2  # back inside the tank


def test_splash_beyond_the_headroom_has_left_the_domain():
    model, _, (d,) = _launch_up(0.5, 1)
    assert model.upper[1] < 0.31 and int(jnp.sum(d.escaped)) >= 1
