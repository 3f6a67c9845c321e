"""Cell-aggregation multigrid: a V-cycle preconditioner for the particle PPE that fits jit (fixed shapes).

Level 1 aggregates the unknown particles by the cells of a Cartesian grid of side h = `cell` l0 over the search
box; its operator is the Galerkin product A1 = P^T K P (P = piecewise-constant prolongation), accumulated from
the particle matrix by segment sums every step, and stored as a (2m+1)^d stencil per cell, m = ceil(re_lap/h).
Coarser levels aggregate 2^d cells (Galerkin again, now a 3^d stencil) until at most `coarsest` cells remain,
which are solved exactly (dense inverse from a Cholesky factor). Smoothing is damped Jacobi, the same number of
sweeps before and after the coarse correction, so the cycle is a symmetric positive definite preconditioner for
CG. Grid cells without unknowns are identity rows that never receive a residual. Everything has a static
shape, so the cycle runs under jit, vmap (batched sweeps) and inside `custom_linear_solve`.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np


@dataclass(frozen=True)
class GridLevel:
    """Static description of one grid level: cell counts per axis and stencil radius."""

    shape: tuple[int, ...]
    radius: int

    @property
    def size(self) -> int:
        return math.prod(self.shape)

    @property
    def offsets(self) -> np.ndarray:
        r = self.radius
        return np.array(list(itertools.product(range(-r, r + 1), repeat=len(self.shape))), dtype=np.int64)


@dataclass(frozen=True)
class MultigridLayout:
    """The hierarchy's static part, fixed at model build: grid origin, cell side, levels, smoother."""

    origin: np.ndarray
    h: float
    levels: tuple[GridLevel, ...]
    omega: float  # damped-Jacobi weight
    sweeps: int  # smoothing sweeps before and after each coarse correction
    coarse_map: tuple  # numpy (rows, cols, stencil slot) of the coarsest level's dense matrix
    symmetric: bool = True  # K symmetric (single resolution): coarsest inverse from Cholesky, else from LU


def make_layout(origin: np.ndarray, box: np.ndarray, l0: float, re_lap: float, cell: float = 4.0,
                coarsest: int = 10, omega: float = 0.8, sweeps: int = 1, symmetric: bool = True) -> MultigridLayout:
    """Grid levels over the box [origin, origin + box]: cells of side `cell` l0, then 2^d aggregation.

    `re_lap` is the longest reach of a matrix row; `symmetric=False` (multiresolution) inverts the coarsest
    level by LU, and the cycle is then a preconditioner for GMRES rather than CG."""
    h = cell * l0
    shape = tuple(int(math.ceil(b / h)) for b in np.asarray(box))
    levels = [GridLevel(shape, int(math.ceil(re_lap / h - 1e-12)))]
    while levels[-1].size > coarsest:
        levels.append(GridLevel(tuple((s + 1) // 2 for s in levels[-1].shape), 1))
    last = levels[-1]
    rows, cols, slots = [], [], []
    for c in range(last.size):
        idx = np.array(np.unravel_index(c, last.shape))
        for s, o in enumerate(last.offsets):
            j = idx + o
            if np.all(j >= 0) and np.all(j < np.array(last.shape)):
                rows.append(c)
                cols.append(int(np.ravel_multi_index(tuple(j), last.shape)))
                slots.append(s)
    coarse_map = (np.array(rows), np.array(cols), np.array(slots))
    return MultigridLayout(origin=np.asarray(origin, np.float64), h=h, levels=tuple(levels), omega=omega,
                           sweeps=sweeps, coarse_map=coarse_map, symmetric=symmetric)


def _stencil_apply(a: jnp.ndarray, x: jnp.ndarray, level: GridLevel) -> jnp.ndarray:
    """y_c = sum_s a[c, s] x[c + o_s] on a grid (x of shape level.shape, zero outside)."""
    r = level.radius
    xp = jnp.pad(x, r)
    y = jnp.zeros_like(x)
    for s, o in enumerate(level.offsets):
        sl = tuple(slice(r + oi, r + oi + n) for oi, n in zip(o, level.shape, strict=True))
        y = y + a[..., s] * xp[sl]
    return y


def _coarsen(a: jnp.ndarray, fine: GridLevel, coarse: GridLevel) -> jnp.ndarray:
    """Galerkin operator of 2^d aggregation: A_c[I, J] = sum of A[i, j] over children i of I and j of J."""
    d = len(fine.shape)
    pad = [(0, 2 * c - f) for f, c in zip(fine.shape, coarse.shape, strict=True)] + [(0, 0)]
    a = jnp.pad(a, pad)
    split = []
    for c in coarse.shape:
        split += [c, 2]
    a = a.reshape(tuple(split) + (a.shape[-1],))
    out = jnp.zeros(coarse.shape + (len(coarse.offsets),), a.dtype)
    coarse_index = {tuple(o): s for s, o in enumerate(coarse.offsets)}
    for child in itertools.product((0, 1), repeat=d):
        sel = tuple(x for ch in child for x in (slice(None), ch))
        block = a[sel]  # coarse.shape + (S_fine,)
        for s, o in enumerate(fine.offsets):
            oc = tuple((ch + oi) // 2 for ch, oi in zip(child, o, strict=True))
            out = out.at[..., coarse_index[oc]].add(block[..., s])
    return out


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Hierarchy:
    """Per-step numeric part: cell of every unknown particle, grid stencils and the coarsest inverse."""

    cell: jnp.ndarray  # (N,) flat level-1 cell of each unknown particle, level-1 size for the others
    stencils: tuple  # per grid level, shape + (S,)
    coarse_inverse: jnp.ndarray  # inverse of the coarsest level (dense, from its Cholesky factor)
    built: jnp.ndarray  # () int: the step it was built at (a hierarchy carried between steps ages)


def placeholder(layout: MultigridLayout, n: int, dtype) -> Hierarchy:
    """An empty hierarchy of the right shapes for N particles, old enough to be rebuilt at the first step."""
    stencils = tuple(jnp.zeros(lv.shape + (len(lv.offsets),), dtype) for lv in layout.levels)
    size = layout.levels[-1].size
    return Hierarchy(cell=jnp.full(n, layout.levels[0].size, jnp.int32), stencils=stencils,
                     coarse_inverse=jnp.zeros((size, size), dtype), built=jnp.asarray(-(2**30), jnp.int32))


def refreshed(layout: MultigridLayout, hier: Hierarchy, step: jnp.ndarray, every: int, position: jnp.ndarray,
              idx: jnp.ndarray, offdiag: jnp.ndarray, diag: jnp.ndarray, unknown: jnp.ndarray) -> Hierarchy:
    """`hier` while it is younger than `every` steps, else a new one built from K at `step` (a real branch).

    A hierarchy a few steps old is still a symmetric positive definite preconditioner (the smoothing uses the
    current K, the coarse levels the older one) and converges as fast: PCG iterations at tolerance 1e-4 in the
    5 mm dam break were the same rebuilding every step and every 10, 20 or 40 steps (`multigrid.refresh`)."""
    def rebuild(_):
        return build(layout, position, idx, offdiag, diag, unknown, built=step)

    return jax.lax.cond(step - hier.built >= every, rebuild, lambda h: h, hier)


def build(layout: MultigridLayout, position: jnp.ndarray, idx: jnp.ndarray, offdiag: jnp.ndarray,
          diag: jnp.ndarray, unknown: jnp.ndarray, built: jnp.ndarray | int = 0) -> Hierarchy:
    """Aggregate the particle matrix K = diag - offdiag (over unknowns) into the grid hierarchy."""
    lv = layout.levels[0]
    shape = jnp.asarray(lv.shape)
    ci = jnp.clip(jnp.floor((position - jnp.asarray(layout.origin, position.dtype)) / layout.h).astype(jnp.int32),
                  0, shape - 1)
    flat = jnp.ravel_multi_index(tuple(ci.T), lv.shape, mode="clip")
    cell = jnp.where(unknown, flat, lv.size).astype(jnp.int32)
    # stencil slot of every pair: offset of j's cell from i's cell
    r = lv.radius
    width = 2 * r + 1
    slot = jnp.zeros(idx.shape, jnp.int32)
    for k in range(ci.shape[1]):  # one scalar gather per axis (an (N, K, d) gather is slow on the CPU)
        cj = jnp.concatenate([ci[:, k], jnp.zeros(1, ci.dtype)])[idx]
        slot = slot * width + jnp.clip(cj - ci[:, k, None], -r, r) + r
    n_slots = width ** ci.shape[1]
    centre = n_slots // 2
    # per-particle row sums by stencil slot (a segment sum into N x S bins, nearly sorted), then one segment sum
    # of the (N, S) rows into cells; masked dense sums per slot or one scatter into cell bins cost 3-5x more here
    n = idx.shape[0]
    seg = (jnp.arange(n, dtype=jnp.int32)[:, None] * n_slots + slot).ravel()
    per_particle = jax.ops.segment_sum((-offdiag).ravel(), seg, num_segments=n * n_slots).reshape(n, n_slots)
    per_particle = per_particle.at[:, centre].add(jnp.where(unknown, diag, 0.0))
    a1 = jax.ops.segment_sum(per_particle, cell, num_segments=lv.size + 1)
    a = a1[: lv.size].reshape(lv.shape + (n_slots,))
    stencils = [a]
    for fine, coarse in zip(layout.levels[:-1], layout.levels[1:], strict=True):
        stencils.append(_coarsen(stencils[-1], fine, coarse))
    last = layout.levels[-1]
    rows, cols, slots = layout.coarse_map
    flat_a = stencils[-1].reshape(last.size, -1)
    dense = jnp.zeros((last.size, last.size), a.dtype).at[rows, cols].add(flat_a[rows, slots])
    empty = jnp.diagonal(dense) == 0
    dense = dense + jnp.diag(jnp.where(empty, 1.0, 0.0).astype(a.dtype))
    if layout.symmetric:
        factor = jnp.linalg.cholesky(dense)
        inverse = jax.scipy.linalg.cho_solve((factor, True), jnp.eye(last.size, dtype=dense.dtype))
    else:
        inverse = jnp.linalg.inv(dense)
    return Hierarchy(cell=cell, stencils=tuple(stencils), coarse_inverse=inverse,
                     built=jnp.asarray(built, jnp.int32))


def make_preconditioner(layout: MultigridLayout, hier: Hierarchy, matvec: Callable, diag: jnp.ndarray,
                        unknown: jnp.ndarray) -> Callable:
    """The V-cycle z = M^-1 r (symmetric: Jacobi sweeps before and after, exact coarsest solve)."""
    levels = layout.levels
    omega, sweeps = layout.omega, layout.sweeps
    n_cells = levels[0].size
    fine_dinv = jnp.where(unknown, 1.0 / diag, 0.0)

    def grid_dinv(a, lv):
        c = a[..., len(lv.offsets) // 2]
        return jnp.where(c > 0, 1.0 / jnp.where(c > 0, c, 1.0), 0.0)

    dinvs = [grid_dinv(a, lv) for a, lv in zip(hier.stencils, levels, strict=True)]

    def restrict_particles(r):
        return jax.ops.segment_sum(jnp.where(unknown, r, 0.0), hier.cell, num_segments=n_cells + 1)[:n_cells]

    def prolong_particles(xc):
        return jnp.concatenate([xc.ravel(), jnp.zeros(1, xc.dtype)])[hier.cell]

    def restrict_grid(r, fine, coarse):
        pad = [(0, 2 * c - f) for f, c in zip(fine.shape, coarse.shape, strict=True)]
        r = jnp.pad(r, pad)
        split = []
        for c in coarse.shape:
            split += [c, 2]
        return r.reshape(split).sum(axis=tuple(range(1, 2 * len(coarse.shape), 2)))

    def prolong_grid(xc, fine, coarse):
        x = xc
        for ax in range(len(coarse.shape)):
            x = jnp.repeat(x, 2, axis=ax)
        return x[tuple(slice(0, f) for f in fine.shape)]

    def smooth(apply, dinv, b, x):
        for _ in range(sweeps):
            x = x + omega * dinv * (b - apply(x))
        return x

    def coarse_solve(b):
        last = levels[-1]
        return (hier.coarse_inverse @ b.ravel()).reshape(last.shape)  # small: cheaper than two triangular solves

    def grid_cycle(k, b):
        lv = levels[k]
        if k == len(levels) - 1:
            return coarse_solve(b)
        a, dinv = hier.stencils[k], dinvs[k]

        def apply(x):
            return _stencil_apply(a, x, lv)

        x = smooth(apply, dinv, b, jnp.zeros_like(b))
        rc = restrict_grid(b - apply(x), lv, levels[k + 1])
        x = x + prolong_grid(grid_cycle(k + 1, rc), lv, levels[k + 1])
        return smooth(apply, dinv, b, x)

    def cycle(r):
        x = smooth(matvec, fine_dinv, r, jnp.zeros_like(r))
        rc = restrict_particles(r - matvec(x)).reshape(levels[0].shape)
        x = x + jnp.where(unknown, prolong_particles(grid_cycle(0, rc)), 0.0)
        x = smooth(matvec, fine_dinv, r, x)
        return jnp.where(unknown, x, r)  # identity rows stay the identity

    return cycle
