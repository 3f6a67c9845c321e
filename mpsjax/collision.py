"""Collision model against particle clustering (Lee et al. 2011, as in PolyMPS)."""

from __future__ import annotations

import jax.numpy as jnp

from mpsjax.neighbors import Pairs, component_sum


def collide(velocity: jnp.ndarray, pairs: Pairs, movable: jnp.ndarray, distance: float,
            restitution: float, fraction: float | jnp.ndarray = 1.0) -> jnp.ndarray:
    """Velocity after inelastic collisions of pairs closer than `distance` that approach each other.

    du_i = -f (1 + e) mu_ij v_n e_ij with v_n = (u_i - u_j).e_ij > 0, mu_ij = 1/2 for a fluid partner (equal mass,
    momentum conserved pairwise) and 1 for a fixed wall/dummy partner. All pairs use pre-collision velocities.
    f = 1 completes the collision within the step; f = c_s dt/l0 < 1 (scalar or per particle) spreads it over the
    report's physical time l0/c_s, so that its effect per unit time does not grow as dt falls.
    """
    e = pairs.xij / jnp.where(pairs.valid, pairs.r, 1.0)[None]
    u_j = pairs.neighbour_components(velocity)
    vn = component_sum((velocity.T[:, :, None] - u_j) * e)
    hit = pairs.valid & (pairs.r < distance) & (vn > 0)
    mu = jnp.where(pairs.neighbour_values(movable, fill=False), 0.5, 1.0)
    du = -jnp.sum(jnp.where(hit, (1 + restitution) * mu * vn, 0.0)[None] * e, axis=2).T
    du = du * (fraction[:, None] if jnp.ndim(fraction) == 1 else fraction)
    return jnp.where(movable[:, None], velocity + du, velocity)
