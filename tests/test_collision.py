"""Collision model: close approaching pairs rebound with restitution e, momentum kept; a fraction spreads it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mpsjax  # noqa: F401
from mpsjax.collision import collide
from mpsjax.neighbors import pair_geometry

L0 = 0.01
E = 0.2


def _pair(gap: float, u_a, u_b, movable=(True, True), fraction=1.0):
    """Two particles on the x axis `gap` l0 apart, each the other's only neighbour; velocities after collide."""
    position = jnp.array([[0.0, 0.0], [gap * L0, 0.0]])
    velocity = jnp.array([u_a, u_b], dtype=jnp.float64)
    idx = jnp.array([[1, 2], [0, 2]])  # slot 2 = padding (N = 2)
    return np.asarray(collide(velocity, pair_geometry(position, idx), jnp.array(movable), 0.85 * L0, E, fraction))


def test_close_approaching_fluid_pair_rebounds_with_restitution_and_keeps_momentum():
    u0 = np.array([[1.0, 0.3], [-0.5, -0.2]])
    u = _pair(0.8, *u0)
    vn_before, vn_after = u0[0, 0] - u0[1, 0], u[0, 0] - u[1, 0]
    assert vn_after == pytest.approx(-E * vn_before)
    np.testing.assert_allclose(u.sum(axis=0), u0.sum(axis=0), atol=1e-15)  # equal masses
    np.testing.assert_allclose(u[:, 1], u0[:, 1])  # tangential velocities untouched


@pytest.mark.parametrize("gap, u_a, u_b", [(0.9, [1.0, 0.0], [-1.0, 0.0]),   # beyond the collision distance
                                           (0.8, [-1.0, 0.0], [1.0, 0.0])])  # close but separating
def test_far_or_separating_pairs_are_left_alone(gap, u_a, u_b):
    np.testing.assert_array_equal(_pair(gap, u_a, u_b), np.array([u_a, u_b]))


def test_fixed_partner_reflects_the_moving_particle_alone():
    u = _pair(0.8, [1.0, 0.0], [0.0, 0.0], movable=(True, False))
    np.testing.assert_allclose(u, [[-E, 0.0], [0.0, 0.0]], atol=1e-15)


def test_fraction_applies_that_share_of_the_impulse_per_step():
    f = 0.1
    u = _pair(0.8, [1.0, 0.0], [-1.0, 0.0], fraction=f)
    assert u[0, 0] - u[1, 0] == pytest.approx(2.0 * (1 - f * (1 + E)))
    per_particle = _pair(0.8, [1.0, 0.0], [-1.0, 0.0], fraction=jnp.array([f, f]))
    np.testing.assert_allclose(per_particle, u)


def test_collision_time_l0_over_cs_is_a_step_fraction_of_cs_dt_over_l0():
    """`collision.duration: l0/c_s` multiplies the impulse by min(1, c_s dt/l0); 'step' keeps the whole impulse."""
    from mpsjax.config import load_config
    from mpsjax.model import build_model
    from mpsjax.step import make_substages

    case = {"case": "c", "particle_spacing": L0, "reference_height": 0.1, "tank": {"length": 0.2, "height": 0.2},
            "fluid": {"blocks": [[0, 0, 0.1, 0.1]]}, "probes": {"pressure": []},
            "time": {"dt": 5e-4, "end": 0.01, "output_every": 0.005}, "pressure": {"c_s": 2.0}}
    u_star = {}
    for duration in ("step", "l0/c_s"):
        model, state, params = build_model(load_config(case, [f"collision.duration={duration}"]))
        fluid = jnp.asarray(model.kind == 0)[:, None]
        noise = jax.random.uniform(jax.random.PRNGKey(3), state.position.shape, minval=-0.3, maxval=0.3)
        state = state.__class__(position=state.position + jnp.where(fluid, noise * L0, 0.0),
                                velocity=jnp.where(fluid, noise, 0.0), pressure=state.pressure,
                                time=state.time, step=state.step)
        st = make_substages(model)
        nbrs = model.search.allocate(state.position)
        pred = st.predict(state, nbrs, params)
        u_star[duration] = st.prepare(state, pred, model.search.allocate(pred.r_star), params).u_star
        u_pred = pred.u_star
    du_step, du_frac = u_star["step"] - u_pred, u_star["l0/c_s"] - u_pred
    assert float(jnp.max(jnp.abs(du_step))) > 0.01  # the perturbed lattice does collide
    np.testing.assert_allclose(du_frac, (2.0 * 5e-4 / L0) * du_step, atol=1e-12)
