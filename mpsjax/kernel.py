"""MPS weight function and the reference constants n0, lambda0, N0 of a full lattice."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np


def weight(r: jnp.ndarray, re: float | jnp.ndarray) -> jnp.ndarray:
    """Koshizuka-Oka kernel w = re/r - 1 for 0 < r < re, else 0 (singularity guarded so masked pairs give 0)."""
    safe = jnp.where(r > 0, r, re)
    return jnp.where((r > 0) & (r < re), re / safe - 1.0, 0.0)


@dataclass(frozen=True)
class LatticeConstants:
    """Reference values of a perfect square/cubic lattice (spacing l0) for one effective radius re."""

    re: float  # effective radius in metres
    n0: float  # particle number density sum_j w(r_j)
    lambda0: float  # sum r^2 w / sum w, in m^2 (Laplacian normalisation)
    count: int  # number of lattice neighbours with r < re


def lattice_constants(re_over_l0: float, l0: float, dim: int = 2) -> LatticeConstants:
    """n0, lambda0 and the neighbour count from a full lattice excluding the centre node (float64, host side)."""
    half = int(np.ceil(re_over_l0)) + 1
    offsets = np.array(list(itertools.product(range(-half, half + 1), repeat=dim)), dtype=np.float64)
    r = np.linalg.norm(offsets, axis=1)
    inside = (r > 0) & (r < re_over_l0)
    w = re_over_l0 / r[inside] - 1.0
    n0 = float(w.sum())
    lambda0 = float((r[inside] ** 2 * w).sum() / w.sum()) * l0**2
    return LatticeConstants(re=re_over_l0 * l0, n0=n0, lambda0=lambda0, count=int(inside.sum()))
