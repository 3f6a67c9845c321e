"""Particle shifting: a small displacement after each corrector that moves particles down their PND gradient.

Projection methods let the particle arrangement drift away from a lattice (clusters and voids) even in still
water; shifting (Xu, Stansby & Laurence 2009; Lind et al. 2012) moves each particle a little toward the voids, which
keeps the PND, and so the PND source term of the PPE, close to n0 without any pressure. Not in the report: mpsjax
uses it at the resolution border (issue 5), where the map's neighbourhoods are noisier than the lattice.
"""

from __future__ import annotations

import jax.numpy as jnp

from mpsjax.neighbors import Pairs
from mpsjax.operators import pnd_gradient


def displacement(pairs: Pairs, surface: jnp.ndarray, moving: jnp.ndarray, *, re, l0, n0: float, coefficient: float,
                 speed, dt, limit: float) -> jnp.ndarray:
    """(N, d) shift dr_i = -A c dt l0 grad n_i / n0, at most `limit` l0, zero near the free surface.

    A (`coefficient`) is the fraction of the PND gradient removed per time l0/c, c = `speed` (the c_s of the PPE
    source), so the shift per unit time does not depend on Δt. Rows with a free-surface neighbour within `re`
    (and surface particles themselves) do not move: grad n points into the water there and would pull the
    surface layer down. `re` and `l0` are numbers or per-row arrays ((N, 1) and (N,), multiresolution).
    """
    near_surface = surface | jnp.any(pairs.neighbour_values(surface, fill=False) & (pairs.r < re), axis=1)
    scale = jnp.asarray(l0)
    scale = scale[:, None] if scale.ndim == 1 else scale
    dr = -(coefficient * speed * dt / n0) * scale * pnd_gradient(pairs, re)
    size = jnp.sqrt(jnp.sum(dr * dr, axis=1, keepdims=True))
    cap = limit * scale
    dr = dr * jnp.minimum(1.0, cap / jnp.maximum(size, 1e-30 * cap))
    return jnp.where((moving & ~near_surface)[:, None], dr, 0.0)
