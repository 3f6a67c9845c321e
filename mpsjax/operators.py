"""MPS discrete operators over a dense neighbour table: PND, gradient, Laplacian, divergence.

Every function takes arrays and returns arrays; `weights` are kernel values per pair slot (0 where a pair does
not take part), so callers choose the radius and which neighbour kinds count by the weights they pass.
"""

from __future__ import annotations

import jax.numpy as jnp

from mpsjax.neighbors import Pairs, gather


def number_density(weights: jnp.ndarray) -> jnp.ndarray:
    """Particle number density n_i = sum_j w_ij."""
    return jnp.sum(weights, axis=1)


def gradient(phi: jnp.ndarray, pairs: Pairs, weights: jnp.ndarray, n0: float, phi_ref: jnp.ndarray | None = None):
    """<grad phi>_i = d/n0 sum_j (phi_j - ref_i) x_ij w_ij / r_ij^2.

    `phi_ref` defaults to phi_i (the plain gradient); pass the local minimum pressure for the repulsive
    pressure gradient of Koshizuka, Nobe & Oka (1998).
    """
    dim = pairs.xij.shape[-1]
    ref = phi if phi_ref is None else phi_ref
    diff = gather(phi, pairs.idx) - ref[:, None]
    coef = jnp.where(weights > 0, diff * weights / jnp.where(weights > 0, pairs.r**2, 1.0), 0.0)
    return (dim / n0) * jnp.einsum("ik,ikd->id", coef, pairs.xij)


def laplacian(phi: jnp.ndarray, pairs: Pairs, weights: jnp.ndarray, n0: float, lambda0: float) -> jnp.ndarray:
    """<lap phi>_i = 2d/(lambda0 n0) sum_j (phi_j - phi_i) w_ij, for scalar (N,) or vector (N, d) fields."""
    dim = pairs.xij.shape[-1]
    diff = gather(phi, pairs.idx) - phi[:, None]
    w = weights if phi.ndim == 1 else weights[..., None]
    return (2 * dim / (lambda0 * n0)) * jnp.sum(diff * w, axis=1)


def divergence(u: jnp.ndarray, pairs: Pairs, weights: jnp.ndarray, n0: float) -> jnp.ndarray:
    """<div u>_i = d/n0 sum_j (u_j - u_i) . x_ij w_ij / r_ij^2."""
    dim = pairs.xij.shape[-1]
    du = gather(u, pairs.idx) - u[:, None, :]
    proj = jnp.sum(du * pairs.xij, axis=-1)
    coef = jnp.where(weights > 0, proj * weights / jnp.where(weights > 0, pairs.r**2, 1.0), 0.0)
    return (dim / n0) * jnp.sum(coef, axis=1)


def neighbour_count(pairs: Pairs, radius: float) -> jnp.ndarray:
    """Number of neighbours closer than `radius` (for the neighbour-count free-surface criterion)."""
    return jnp.sum(pairs.r < radius, axis=1)


def corrective_matrix(pairs: Pairs, weights: jnp.ndarray, n0: float) -> jnp.ndarray:
    """Inverse of C_i = d/n0 sum_j w_ij e_ij e_ij^T (identity on a full lattice), for a first-order exact gradient.

    Rows whose C_i is near singular (fewer than d independent neighbour directions) get the identity.
    """
    dim = pairs.xij.shape[-1]
    e = pairs.xij / jnp.where(pairs.valid, pairs.r, 1.0)[..., None]
    c = (dim / n0) * jnp.einsum("ik,ika,ikb->iab", weights, e, e)
    det = jnp.linalg.det(c)
    ok = det > 1e-3 * 1.0
    eye = jnp.broadcast_to(jnp.eye(dim, dtype=c.dtype), c.shape)
    return jnp.where(ok[:, None, None], jnp.linalg.inv(jnp.where(ok[:, None, None], c, eye)), eye)
