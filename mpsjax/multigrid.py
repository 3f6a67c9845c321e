"""Cell-aggregation multigrid: a V-cycle preconditioner for the particle PPE that fits jit (fixed shapes).

Level 1 aggregates the unknown particles by the cells of a Cartesian grid of side h = `cell` l0 over the search
box; its operator is the Galerkin product A1 = P^T K P (P = piecewise-constant prolongation), accumulated from
the particle matrix by segment sums every step, and stored as a (2m+1)^d stencil per cell, m = ceil(re_lap/h).
Coarser levels aggregate 2^d cells (Galerkin again, now a 3^d stencil) until at most `coarsest` cells remain,
which are solved exactly (dense inverse from a Cholesky factor). Smoothing is damped Jacobi, the same number of
sweeps before and after the coarse correction, so the cycle is a symmetric positive definite preconditioner for
CG. Every coarse correction is scaled by `overcorrection` (default 1.5): a piecewise-constant aggregation
under-corrects the smooth error, and any factor in (0, 2) keeps each level's correction a convergent symmetric
iteration, hence the cycle SPD (tested up to 1.9). PCG iterations per step of the 5 mm dam break over its first
0.4 s: 12.3 unscaled, 9.9 at 1.3, 9.7 at 1.4-1.6, 10.2 at 1.8 (over the whole 1 s at 1.5: 11.6 -> 10.3).
Grid cells without unknowns are identity rows that never receive a residual. Everything has a static shape,
so the cycle runs under jit, vmap (batched sweeps) and inside `custom_linear_solve`. With a `Coupling` (K P of
the step in stencil form, `coupling`), the residual after the coarse correction comes from K x + (K P) e instead
of a new product K (x + P e): one fine-level product fewer per cycle.
"""

from __future__ import annotations

import dataclasses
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
    coupled: bool = False  # residual after the coarse correction from K P in stencil form (`Coupling`)
    overcorrection: float = 1.5  # factor on every coarse correction (0 < a < 2 keeps the cycle SPD)


def make_layout(origin: np.ndarray, box: np.ndarray, l0: float, re_lap: float, cell: float = 4.0,
                coarsest: int = 10, omega: float = 1.0, sweeps: int = 1, symmetric: bool = True,
                coupled: bool = False, overcorrection: float = 1.5) -> MultigridLayout:
    """Grid levels over the box [origin, origin + box]: cells of side `cell` l0, then 2^d aggregation.

    `re_lap` is the longest reach of a matrix row; `symmetric=False` (multiresolution) inverts the coarsest
    level by LU, and the cycle is then a preconditioner for GMRES rather than CG. `coupled` asks the steps
    for a `Coupling` with the hierarchy (K of the form diag - offdiag over the table only)."""
    h = cell * l0
    shape = tuple(int(math.ceil(b / h)) for b in np.asarray(box))
    coupled = coupled and max(shape) < 2 ** (_field_bits(len(shape)) - 1)  # packed cell codes (`pack_cells`)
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
                           sweeps=sweeps, coarse_map=coarse_map, symmetric=symmetric, coupled=coupled,
                           overcorrection=overcorrection)


def _stencil_apply(a: jnp.ndarray, x: jnp.ndarray, level: GridLevel) -> jnp.ndarray:
    """y_c = sum_s a[s, c] x[c + o_s] on a grid (x of shape level.shape, zero outside; `a` slot-major, (S,) +
    level.shape, so each offset reads one contiguous array: slot-minor, XLA copied out a strided slice per offset
    at every apply; README, Performance, change 29)."""
    r = level.radius
    xp = jnp.pad(x, r)
    y = jnp.zeros_like(x)
    for s, o in enumerate(level.offsets):
        sl = tuple(slice(r + oi, r + oi + n) for oi, n in zip(o, level.shape, strict=True))
        y = y + a[s] * xp[sl]
    return y


def _coarsen(a: jnp.ndarray, fine: GridLevel, coarse: GridLevel) -> jnp.ndarray:
    """Galerkin operator of 2^d aggregation: A_c[I, J] = sum of A[i, j] over children i of I and j of J.

    The (child, fine slot) -> coarse slot sums are one product with a constant 0/1 matrix: one dot in the
    program instead of 2^d x S_fine scatters (5 mm start-up to the first chunk 13 -> 11 s, `benchmarks/startup.py`)."""
    d = len(fine.shape)
    pad = [(0, 2 * c - f) for f, c in zip(fine.shape, coarse.shape, strict=True)] + [(0, 0)]
    a = jnp.pad(a, pad)
    split = []
    for c in coarse.shape:
        split += [c, 2]
    a = a.reshape(tuple(split) + (a.shape[-1],))
    # move the child axes next to the slot axis: coarse.shape + (2,) * d + (S_fine,)
    a = jnp.transpose(a, tuple(range(0, 2 * d, 2)) + tuple(range(1, 2 * d, 2)) + (2 * d,))
    a = a.reshape(coarse.shape + (-1,))
    coarse_index = {tuple(o): s for s, o in enumerate(coarse.offsets)}
    sums = np.zeros((2**d * len(fine.offsets), len(coarse.offsets)))
    for c, child in enumerate(itertools.product((0, 1), repeat=d)):
        for s, o in enumerate(fine.offsets):
            oc = tuple((ch + oi) // 2 for ch, oi in zip(child, o, strict=True))
            sums[c * len(fine.offsets) + s, coarse_index[oc]] = 1.0
    return jnp.matmul(a, jnp.asarray(sums, a.dtype), precision=jax.lax.Precision.HIGHEST)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Hierarchy:
    """Per-step numeric part: cell of every unknown particle, grid stencils and the coarsest inverse."""

    cell: jnp.ndarray  # (N,) flat level-1 cell of each unknown particle, level-1 size for the others
    anchor: jnp.ndarray  # (N,) level-1 cell of every particle at the build, packed (`pack_cells`; `Coupling`)
    stencils: tuple  # per grid level, (S,) + shape: slot-major (`_stencil_apply`)
    coarse_inverse: jnp.ndarray  # inverse of the coarsest level (dense, from its Cholesky factor)
    built: jnp.ndarray  # () int: the step it was built at (a hierarchy carried between steps ages)


def placeholder(layout: MultigridLayout, n: int, dtype) -> Hierarchy:
    """An empty hierarchy of the right shapes for N particles, old enough to be rebuilt at the first step."""
    # built in numpy and put on the device: jnp.zeros and jnp.full compile a program for every shape
    stencils = tuple(jnp.asarray(np.zeros((len(lv.offsets),) + lv.shape, dtype)) for lv in layout.levels)
    size = layout.levels[-1].size
    return Hierarchy(cell=jnp.asarray(np.full(n, layout.levels[0].size, np.int32)),
                     anchor=jnp.asarray(np.full(n, _UNKNOWN_NOT, np.int32)), stencils=stencils,
                     coarse_inverse=jnp.asarray(np.zeros((size, size), dtype)),
                     built=jnp.asarray(np.int32(-(2**30))))


def with_slots(layout: MultigridLayout, hier: Hierarchy, insert: Callable) -> Hierarchy:
    """`hier` over more particle slots, the new ones no unknowns at the build (`insert(array, fill)` adds them): the
    same operator as a build over the larger set, so a grown model keeps its hierarchy (`model.grow_slots`; the
    new slots' anchors hold no cell, which only the single-resolution `Coupling` reads)."""
    return dataclasses.replace(hier, cell=insert(hier.cell, layout.levels[0].size), anchor=insert(hier.anchor,
                                                                                                  _UNKNOWN_NOT))


def refreshed(layout: MultigridLayout, hier: Hierarchy, step: jnp.ndarray, every: int, position: jnp.ndarray,
              idx: jnp.ndarray, offdiag: jnp.ndarray, diag: jnp.ndarray,
              unknown: jnp.ndarray, block: tuple | None = None,
              sweep: tuple | None = None) -> tuple[Hierarchy, Coupling | None]:
    """`hier` while it is younger than `every` steps, else a new one built from K at `step` (a real branch), and
    with `layout.coupled` this step's `Coupling` to it (else None) of the sweeps' operator: K, or the (idx,
    offdiag) of `sweep` (`ppe.NearOperator`, K's diagonal).

    A hierarchy a few steps old is still a symmetric positive definite preconditioner (the smoothing uses the
    current K, the coarse levels the older one) and converges as fast: PCG iterations at tolerance 1e-4 in the
    5 mm dam break were the same rebuilding every step and every 10, 20 or 40 steps (`multigrid.refresh`).
    A coupled hierarchy is also rebuilt when a pair of K reaches past the stencil of the cells its particles
    had at the build; built at this step's positions, every pair of K fits (re_lap <= radius x cell)."""
    def rebuild(_):
        return fresh(layout, position, idx, offdiag, diag, unknown, built=step, block=block, sweep=sweep)

    old = _sweep_coupling(layout, hier, idx, offdiag, diag, unknown, sweep)
    due = step - hier.built >= every
    if old is not None:
        due = due | ~old.exact
    return jax.lax.cond(due, rebuild, lambda _: (hier, old), None)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Coupling:
    """K U P of one step in stencil form (U P: the prolongation onto this step's unknowns): row i's coefficients
    on the level-1 cells around the cell i had at the hierarchy's build, so that K U P e costs a gather of
    (2 radius + 1)^d cell values per particle instead of a product over the neighbour table."""

    coef: jnp.ndarray  # (S, N) coefficient of row i on the cell at stencil offset s from its anchor
    base: jnp.ndarray  # (N,) flat index of the anchor cell in the level-1 grid padded by the radius
    exact: jnp.ndarray  # () bool: every pair of K fits the stencil (else K U P is not exact: rebuild)


_UNKNOWN_NOT = 1 << 30  # packed cell code of a particle that was not an unknown at the build


def _field_bits(d: int) -> int:
    return 30 // d


def pack_cells(ci: jnp.ndarray) -> jnp.ndarray:
    """(N, d) cell coordinates -> one int32 per particle, 30 // d bits per axis (first axis highest), so that the
    difference of two codes holds the coordinate differences field by field (axes shorter than 2^(bits - 1))."""
    b = _field_bits(ci.shape[1])
    code = jnp.zeros(ci.shape[0], jnp.int32)
    for k in range(ci.shape[1]):
        code = (code << b) | ci[:, k].astype(jnp.int32)
    return code


def coupling(layout: MultigridLayout, hier: Hierarchy, idx: jnp.ndarray, offdiag: jnp.ndarray, diag: jnp.ndarray,
             unknown: jnp.ndarray) -> Coupling:
    """K U P for K = diag - offdiag over `idx` and the cells of `hier`: one integer gather of the packed cells over
    the table (their differences decode by shifts, no division) and one segment sum of K's coefficients into
    (particle, stencil slot) bins, as in `build`."""
    lv = layout.levels[0]
    r = lv.radius
    width = 2 * r + 1
    d = len(lv.shape)
    b = _field_bits(d)
    half, mask = 1 << (b - 1), (1 << b) - 1
    n_slots = width**d
    n = idx.shape[0]
    own = hier.anchor
    code_j = jnp.concatenate([own, jnp.full(1, _UNKNOWN_NOT, own.dtype)])[idx]
    w = jnp.where(code_j < _UNKNOWN_NOT, -offdiag, 0.0)  # j's prolongation is zero off the build's unknowns
    # row anchors: the build's cell of every particle (unknown then or not), unpacked
    mine = own & (_UNKNOWN_NOT - 1)
    ci = [(mine >> (b * (d - 1 - k))) & mask for k in range(d)]
    shifted = (code_j & (_UNKNOWN_NOT - 1)) - mine[:, None] + sum(half << (b * k) for k in range(d))
    slot = jnp.zeros(idx.shape, jnp.int32)
    far = jnp.zeros(idx.shape, bool)
    for k in range(d):
        o = ((shifted >> (b * (d - 1 - k))) & mask) - half
        far = far | (jnp.abs(o) > r)
        slot = slot * width + jnp.clip(o, -r, r) + r
    seg = (jnp.arange(n, dtype=jnp.int32)[:, None] * n_slots + slot).ravel()
    coef = jax.ops.segment_sum(w.ravel(), seg, num_segments=n * n_slots).reshape(n, n_slots)
    coef = coef.at[:, n_slots // 2].add(jnp.where(unknown & (hier.cell < lv.size), diag, 0.0))
    padded = tuple(s + 2 * r for s in lv.shape)
    base = jnp.ravel_multi_index(tuple(c + r for c in ci), padded, mode="clip").astype(jnp.int32)
    return Coupling(coef=coef.T, base=base, exact=~jnp.any(far & (w != 0)))


def apply_coupling(layout: MultigridLayout, cpl: Coupling, e: jnp.ndarray) -> jnp.ndarray:
    """K U P e for a level-1 grid vector e (of shape levels[0].shape)."""
    lv = layout.levels[0]
    r = lv.radius
    padded = tuple(s + 2 * r for s in lv.shape)
    ep = jnp.pad(e, r).ravel()
    strides = np.cumprod((1,) + padded[:0:-1])[::-1]
    y = jnp.zeros(cpl.base.shape, e.dtype)
    for s, o in enumerate(lv.offsets):
        y = y + cpl.coef[s] * ep[cpl.base + int(np.dot(o, strides))]
    return y


def _pair_slots(ci: jnp.ndarray, rows: jnp.ndarray, cols: jnp.ndarray, r: int) -> jnp.ndarray:
    """Stencil slot (radius r) of the cell of particle cols[i, k] seen from that of particle rows[i] (index N: a
    zero cell); one scalar gather per axis (an (N, K, d) gather is slow on the CPU)."""
    slot = jnp.zeros(cols.shape, jnp.int32)
    for k in range(ci.shape[1]):
        c = jnp.concatenate([ci[:, k], jnp.zeros(1, ci.dtype)])
        slot = slot * (2 * r + 1) + jnp.clip(c[cols] - c[rows][:, None], -r, r) + r
    return slot


def build(layout: MultigridLayout, position: jnp.ndarray, idx: jnp.ndarray, offdiag: jnp.ndarray,
          diag: jnp.ndarray, unknown: jnp.ndarray, built: jnp.ndarray | int = 0,
          block: tuple | None = None) -> Hierarchy:
    """Aggregate the particle matrix K = diag - offdiag (over unknowns) into the grid hierarchy.

    `block` = (rows (R,), cols (R, F), vals (R, F)): entries of K off the table (K_ij = -vals, rows or cols N where
    unused), aggregated too: the second parents of a multiresolution K (`multires.BorderSystem`), without which
    the coarse levels see the border rows short of half their fictitious coupling."""
    lv = layout.levels[0]
    shape = jnp.asarray(lv.shape)
    ci = jnp.clip(jnp.floor((position - jnp.asarray(layout.origin, position.dtype)) / layout.h).astype(jnp.int32),
                  0, shape - 1)
    flat = jnp.ravel_multi_index(tuple(ci.T), lv.shape, mode="clip")
    cell = jnp.where(unknown, flat, lv.size).astype(jnp.int32)
    # stencil slot of every pair: offset of j's cell from i's cell
    r = lv.radius
    width = 2 * r + 1
    n = idx.shape[0]
    slot = _pair_slots(ci, jnp.arange(n), idx, r)
    n_slots = width ** ci.shape[1]
    centre = n_slots // 2
    # per-particle row sums by stencil slot (a segment sum into N x S bins, nearly sorted), then one segment sum
    # of the (N, S) rows into cells; masked dense sums per slot or one scatter into cell bins cost 3-5x more here
    seg = (jnp.arange(n, dtype=jnp.int32)[:, None] * n_slots + slot).ravel()
    per_particle = jax.ops.segment_sum((-offdiag).ravel(), seg, num_segments=n * n_slots).reshape(n, n_slots)
    per_particle = per_particle.at[:, centre].add(jnp.where(unknown, diag, 0.0))
    a1 = jax.ops.segment_sum(per_particle, cell, num_segments=lv.size + 1)
    if block is not None:  # a few rows: added to their cells' stencils, not to the (N, S) rows
        rows, cols, vals = block
        slot_b = _pair_slots(ci, jnp.minimum(rows, n), jnp.minimum(cols, n), r)
        cell_r = jnp.concatenate([cell, jnp.full(1, lv.size, cell.dtype)])[jnp.minimum(rows, n)]
        a1 = a1.at[jnp.broadcast_to(cell_r[:, None], cols.shape), slot_b].add(jnp.where(cols < n, -vals, 0.0))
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
    anchor = pack_cells(ci) | jnp.where(unknown, 0, _UNKNOWN_NOT).astype(jnp.int32)  # flag above the coordinates
    return Hierarchy(cell=cell, anchor=anchor, stencils=tuple(jnp.moveaxis(a, -1, 0) for a in stencils),
                     coarse_inverse=inverse,
                     built=jnp.asarray(built, jnp.int32))


def fresh(layout: MultigridLayout, position: jnp.ndarray, idx: jnp.ndarray, offdiag: jnp.ndarray, diag: jnp.ndarray,
          unknown: jnp.ndarray, built: jnp.ndarray | int = 0,
          block: tuple | None = None, sweep: tuple | None = None) -> tuple[Hierarchy, Coupling | None]:
    """A hierarchy built from K at `position` (with the off-table `block`, as in `build`) and, with
    `layout.coupled`, the `Coupling` to it of the sweeps' operator, K or the (idx, offdiag) of `sweep` (else None;
    a coupled layout takes no block)."""
    hier = build(layout, position, idx, offdiag, diag, unknown, built=built, block=block)
    return hier, _sweep_coupling(layout, hier, idx, offdiag, diag, unknown, sweep)


def _sweep_coupling(layout: MultigridLayout, hier: Hierarchy, idx: jnp.ndarray, offdiag: jnp.ndarray,
                    diag: jnp.ndarray, unknown: jnp.ndarray, sweep: tuple | None) -> Coupling | None:
    """With `layout.coupled`, the `Coupling` to `hier` of the sweeps' operator: K, or the (idx, offdiag) of `sweep`."""
    if not layout.coupled:
        return None
    s_idx, s_off = (idx, offdiag) if sweep is None else sweep
    return coupling(layout, hier, s_idx, s_off, diag, unknown)


def _materialized(x: jnp.ndarray) -> jnp.ndarray:
    """x, computed into a buffer of its own: a scatter, which XLA's CPU fusion does not merge into a consumer
    (`jax.lax.optimization_barrier` measured no gain in its place: README, Performance, change 29)."""
    flat = x.ravel()
    return jnp.zeros_like(flat).at[jnp.arange(flat.shape[0])].set(flat, unique_indices=True).reshape(x.shape)


def make_preconditioner(layout: MultigridLayout, hier: Hierarchy, matvec: Callable, diag: jnp.ndarray,
                        unknown: jnp.ndarray, coupled: Coupling | None = None,
                        sweep_matvec: Callable | None = None) -> Callable:
    """The V-cycle z = M^-1 r (symmetric: Jacobi sweeps before and after, exact coarsest solve).

    `sweep_matvec` (default `matvec`) is the operator of the fine-level sweeps and residual, e.g. a cheaper
    approximate K (`ppe.NearOperator`) under flexible GMRES, which takes any fixed linear preconditioner.

    With `coupled` (A U P of the sweeps' operator A and `hier`) the cycle tracks A x: the first post-smoothing
    residual is r - A x - (A U P) e, so a cycle of s sweeps makes 2s - 1 fine-level products instead of 2s; the
    same operator to rounding where `coupled.exact` (`refreshed` rebuilds the hierarchy where it is not, and one built
    at the positions of K is). No branch on it here: under vmap a branch would run both sides."""
    levels = layout.levels
    omega, sweeps, over = layout.omega, layout.sweeps, layout.overcorrection
    n_cells = levels[0].size
    fine_dinv = jnp.where(unknown, 1.0 / diag, 0.0)

    def grid_dinv(a, lv):
        c = a[len(lv.offsets) // 2]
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

    def smooth(apply, dinv, b, x=None):
        """`sweeps` damped-Jacobi sweeps; from x = None (zero) the first is omega D^-1 b, without a product of
        zeros (XLA keeps K 0: a whole fine-level product per cycle)."""
        for _ in range(sweeps):
            x = omega * dinv * b if x is None else x + omega * dinv * (b - apply(x))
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

        x = smooth(apply, dinv, b)
        rc = restrict_grid(b - apply(x), lv, levels[k + 1])
        x = x + prolong_grid(over * grid_cycle(k + 1, rc), lv, levels[k + 1])
        # a barrier per level: else XLA fuses the prolongations and post-smoothings of every level into the one
        # loop over the particles that consumes them, and recomputes each coarse value at every fine point
        return _materialized(smooth(apply, dinv, b, x))

    sweep = matvec if sweep_matvec is None else sweep_matvec

    def cycle(r):
        x = smooth(sweep, fine_dinv, r)
        rc = restrict_particles(r - sweep(x)).reshape(levels[0].shape)
        x = x + jnp.where(unknown, prolong_particles(over * grid_cycle(0, rc)), 0.0)
        x = smooth(sweep, fine_dinv, r, x)
        return jnp.where(unknown, x, r)  # identity rows stay the identity

    def coupled_cycle(r):
        x, kx = jnp.zeros_like(r), jnp.zeros_like(r)
        for _ in range(sweeps):
            x = x + omega * fine_dinv * (r - kx)
            kx = sweep(x)
        e = over * grid_cycle(0, restrict_particles(r - kx).reshape(levels[0].shape))
        x = x + jnp.where(unknown, prolong_particles(e), 0.0)
        kx = kx + apply_coupling(layout, coupled, e)
        for s in range(sweeps):
            x = x + omega * fine_dinv * (r - kx)
            if s < sweeps - 1:
                kx = sweep(x)
        return jnp.where(unknown, x, r)

    return cycle if coupled is None else coupled_cycle
