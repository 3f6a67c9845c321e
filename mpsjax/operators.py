"""MPS discrete operators over a dense neighbour table: PND, gradient, Laplacian, divergence.

Every function takes arrays and returns arrays; `weights` are kernel values per pair slot (0 where a pair does
not take part), so callers choose the radius and which neighbour kinds count by the weights they pass.
"""

from __future__ import annotations

import jax.numpy as jnp

from mpsjax.neighbors import Pairs, component_sum


def number_density(weights: jnp.ndarray) -> jnp.ndarray:
    """Particle number density n_i = sum_j w_ij."""
    return jnp.sum(weights, axis=1)


def gradient(phi: jnp.ndarray, pairs: Pairs, weights: jnp.ndarray, n0: float, phi_ref: jnp.ndarray | None = None):
    """<grad phi>_i = d/n0 sum_j (phi_j - ref_i) x_ij w_ij / r_ij^2.

    `phi_ref` defaults to phi_i (the plain gradient); pass the local minimum pressure for the repulsive
    pressure gradient of Koshizuka, Nobe & Oka (1998).
    """
    dim = pairs.xij.shape[0]
    ref = phi if phi_ref is None else phi_ref
    diff = pairs.neighbour_values(phi) - ref[:, None]
    coef = jnp.where(weights > 0, diff * weights / jnp.where(weights > 0, pairs.r**2, 1.0), 0.0)
    return (dim / n0) * jnp.sum(coef[None] * pairs.xij, axis=2).T


def laplacian(phi: jnp.ndarray, pairs: Pairs, weights: jnp.ndarray, n0: float, lambda0: float) -> jnp.ndarray:
    """<lap phi>_i = 2d/(lambda0 n0) sum_j (phi_j - phi_i) w_ij, for scalar (N,) or vector (N, d) fields."""
    dim = pairs.xij.shape[0]
    c = 2 * dim / (lambda0 * n0)  # a number, or (N,) per row (multiresolution)
    if phi.ndim == 1:
        return c * jnp.sum((pairs.neighbour_values(phi) - phi[:, None]) * weights, axis=1)
    diff = pairs.neighbour_components(phi) - phi.T[:, :, None]
    return (c * jnp.sum(diff * weights[None], axis=2)).T


def divergence(u: jnp.ndarray, pairs: Pairs, weights: jnp.ndarray, n0: float) -> jnp.ndarray:
    """<div u>_i = d/n0 sum_j (u_j - u_i) . x_ij w_ij / r_ij^2."""
    dim = pairs.xij.shape[0]
    du = pairs.neighbour_components(u) - u.T[:, :, None]
    proj = component_sum(du * pairs.xij)
    coef = jnp.where(weights > 0, proj * weights / jnp.where(weights > 0, pairs.r**2, 1.0), 0.0)
    return (dim / n0) * jnp.sum(coef, axis=1)


def pnd_gradient(pairs: Pairs, re: float | jnp.ndarray) -> jnp.ndarray:
    """grad n_i = sum_j re x_ij / r_ij^3 (the kernel w = re/r - 1 differentiated at r_i), slot factors applied.

    It points toward the crowded side; on a full lattice it is zero. Used by particle shifting.
    """
    re = jnp.asarray(re)
    re = re[:, None] if re.ndim == 1 else re
    inside = pairs.valid & (pairs.r < re)
    c = pairs.scale(jnp.where(inside, re / jnp.where(inside, pairs.r, 1.0) ** 3, 0.0))
    return jnp.sum(c[None] * pairs.xij, axis=2).T


def neighbour_count(pairs: Pairs, radius: float) -> jnp.ndarray:
    """Number of neighbours closer than `radius` (for the neighbour-count free-surface criterion)."""
    return jnp.sum(pairs.r < radius, axis=1)


def corrective_matrix(pairs: Pairs, weights: jnp.ndarray, n0: float) -> jnp.ndarray:
    """Inverse of C_i = d/n0 sum_j w_ij e_ij e_ij^T (identity on a full lattice), for a first-order exact gradient.

    Rows whose C_i is near singular (fewer than d independent neighbour directions) get the identity.
    """
    dim = pairs.xij.shape[0]
    e = pairs.xij / jnp.where(pairs.valid, pairs.r, 1.0)[None]
    we = weights[None] * e
    c = (dim / n0) * jnp.stack([jnp.stack([jnp.sum(we[a] * e[b], axis=1) for b in range(dim)], -1)
                                for a in range(dim)], -2)  # (N, d, d)
    eye = jnp.broadcast_to(jnp.eye(dim, dtype=c.dtype), c.shape)
    if dim == 2:  # closed form: batched LAPACK calls on 2x2 blocks cost more than the whole operator
        det = c[:, 0, 0] * c[:, 1, 1] - c[:, 0, 1] * c[:, 1, 0]
        ok = det > 1e-3
        safe = jnp.where(ok, det, 1.0)
        inv = jnp.stack([jnp.stack([c[:, 1, 1], -c[:, 0, 1]], -1), jnp.stack([-c[:, 1, 0], c[:, 0, 0]], -1)], -2)
        return jnp.where(ok[:, None, None], inv / safe[:, None, None], eye)
    det = jnp.linalg.det(c)
    ok = det > 1e-3
    return jnp.where(ok[:, None, None], jnp.linalg.inv(jnp.where(ok[:, None, None], c, eye)), eye)
