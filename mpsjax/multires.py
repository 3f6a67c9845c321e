"""Multiresolution MPS by border mapping (report Part 2): a fine (l0) and a coarse (2 l0) subdomain.

Near the border each particle sees an equivalent distribution of its own resolution, so the original MPS
operators apply unchanged with its own kernel radius:
- simplification: a coarse row sees the coarse particles plus the *simplified* fine particles, one per 2x2 block
  of the fine lattice (the one nearest the block's coarse-lattice node); the other fine particles are invisible;
- refinement: a fine row sees the fine particles, the coarse particles and *fictitious* particles at the
  midpoints of the edges of a triangulation of the *reference* particles (the coarse band and the simplified
  fine particles next to it) that have a coarse end; a fictitious value (pressure, velocity) is the mean of its
  two reference particles, so it is not an unknown of the PPE, which becomes asymmetric.
The triangulation is jittable: candidate edges are reference pairs closer than 1.5 l_coarse, and an edge is
dropped when a shorter candidate edge crosses it (ties broken by particle index). On a lattice this keeps the axis
edges and one diagonal per cell, which is a triangulation; on a perturbed one it keeps the shorter diagonal.
The lattices must be aligned: coarse particles sit on fine-lattice nodes (see `geometry.build_multires_tank`).
The map is built with a skin, as a neighbour table is, and kept while every particle moved less than half of it
and no particle changed resolution (fixed capacities, an overflow flag, host re-allocation). It is made
continuous in time where the report leaves it open, because every flip of the map is a jump in some particle's
neighbourhood (a one-step pressure spike in still water):
- sticky: each rebuild prefers the last step's representatives and triangle edges (STICKY_SIMPLIFY, STICKY_EDGE);
- strays: a representative that crossed the border keeps its block while it waits to merge (the fictitious
  particles between it and the coarse ones are on its edges), and fictitious particles fade out smoothly
  (`fictitious_fade`) as a real fine particle comes onto their sites, each real particle taking the place of at
  most one of them in all;
- blended PND: what a rebuild changes in a particle's PND at fixed positions (`MappedTable.pnd_offset`) enters
  the PND source over `multires.blend` x 2 l0/c_s instead of in one step (see `step.make_step`).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from mpsjax.kernel import lattice_constants
from mpsjax.neighbors import (
    CellGrid,
    Pairs,
    Spare,
    StripGrid,
    _squared_distances,
    build_pairs,
    compact_rows,
    component_sum,
    densest_count,
    gather,
    moved_past_half_skin,
)
from mpsjax.ppe import PoissonSystem

FINE, COARSE = 0, 1
EDGE = 1.5  # longest triangulation edge, in coarse spacings (axis edges 1, diagonals 1.41)
CLOSE = 12  # slots of the close-neighbour list used for the triangulation (8 on a lattice)
STICKY_SIMPLIFY = 0.75  # a new representative must be nearer its block node by this much (l_fine^2, squared)
FADE = (0.4, 0.8)  # a fictitious particle fades out as a real fine particle comes this close (l_fine)
CORE = (0.2, 0.4)  # ... and is gone, whatever its share, once one is this close (the kernel grows as 1/r)
STRAY_PRIORITY = 16.0  # a strayed representative's head start, in l_fine^2: more than any squared distance to a node
STRAYS = 32  # fine particles out of the box that the band reaches around (the farthest out, `_near_strays`)
STRAY_ROOM = 4  # room in the band, at allocate, for this many more strays than it finds
MERGE_CLEAR = 1.0  # a merge waits while a coarse particle is closer than this (l_fine) to its centroid
SHORT_FINE, SHORT_COARSE = 1, 2  # `Conversion.out_of_slots` bits: splits or merges lacked spare slots
STICKY_EDGE = 0.15  # an edge of the last map counts this fraction shorter (keeps a diagonal until it is clearly long)


@dataclass(frozen=True)
class MappedTable:
    """The border map and neighbour rows of one step (indices over real particles, then fictitious ones).

    Rows 0..n_fine-1 are fine particles (fine radius), the rest coarse (coarse radius); padding is N + F.
    """

    idx: jnp.ndarray  # (N, K) neighbour indices over N real + F fictitious particles
    parents: jnp.ndarray  # (F, 2) reference (coarse) particles of each fictitious particle
    fictitious: jnp.ndarray  # (F,) bool: slot in use
    simplified: jnp.ndarray  # (N,) bool: fine particle seen by coarse rows
    did_buffer_overflow: jnp.ndarray  # bool
    reference_position: jnp.ndarray  # (N, d) positions the map was built at (search-box coordinates)
    reference_active: jnp.ndarray  # (N,) slots in use when it was built (a conversion forces a rebuild)
    border_rows: jnp.ndarray  # (R,) the fine rows that list fictitious neighbours, padded with N
    pnd_offset: jnp.ndarray  # (N,) part of each row's PND jumps at past rebuilds not yet let into the source
    caps: tuple  # static: (cell_fine, cell_coarse, width_fine, width_coarse, band, fictitious, fict_per_row,
    #                       fict_rows: fine rows with a fictitious neighbour, near: width of `near`, 0 for none)
    near: jnp.ndarray | None = None  # (N, Kn) the entries of idx within the near radius + skin of the row, or None

    def set(self, **changes) -> MappedTable:
        return dataclasses.replace(self, **changes)

    @property
    def fict_per_row(self) -> int:
        return self.caps[6]


jax.tree_util.register_dataclass(MappedTable, data_fields=["idx", "parents", "fictitious", "simplified",
                                                           "did_buffer_overflow", "reference_position",
                                                           "reference_active", "border_rows", "pnd_offset",
                                                           "near"],
                             meta_fields=["caps"])


@jax.jit  # one program where the host calls it (the allocate), not one per operation
def _box_distances(x: jnp.ndarray, lo: jnp.ndarray, hi: jnp.ndarray):
    """(distance from outside to the box, distance from inside to its boundary); 0 on the other side.

    Component by component (explicit adds and minima, as `neighbors.component_sum`): XLA's CPU reduce over the
    minor axis of size d of an (N, d) array took 10-13 ms per call at 411 345 particles."""
    cols = [x[:, a] for a in range(x.shape[1])]
    gap = [jnp.maximum(jnp.maximum(lo[a] - c, c - hi[a]), 0.0) for a, c in enumerate(cols)]
    room = [jnp.minimum(c - lo[a], hi[a] - c) for a, c in enumerate(cols)]
    outside, inside = gap[0] * gap[0], room[0]
    for g, m in zip(gap[1:], room[1:], strict=True):
        outside, inside = outside + g * g, jnp.minimum(inside, m)
    return jnp.sqrt(outside), jnp.maximum(inside, 0.0)


def _orient(ax, ay, bx, by, cx, cy):
    return (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)


@dataclass(frozen=True)
class BorderMapping:
    """Static description of a two-resolution model and the jittable builder of its border map.

    Particles 0..n_fine-1 are fine (spacing l_fine), the rest coarse (2 l_fine); the fine subdomain is the box
    [lo, hi] (physical coordinates, may extend past the tank for a half-plane). Same interface as
    `neighbors.NeighborSearch` (allocate / update / rebuild / pairs), except that `update` always rebuilds.
    """

    origin: np.ndarray  # search-box origin (positions are shifted by it, as in NeighborSearch)
    box: np.ndarray
    lo: np.ndarray  # fine box, physical coordinates
    hi: np.ndarray
    l_fine: float
    n_fine: int
    n_particles: int
    radius_fine: float  # table radius of fine rows: largest fine operator radius + skin
    radius_coarse: float
    band_fine: float  # fine particles closer than this to the coarse side may be simplified
    band_coarse: float  # coarse particles closer than this to the fine box are reference particles
    grid_fine: StripGrid | CellGrid  # search grid of the fine rows (column strips by default)
    grid_coarse: StripGrid | CellGrid
    capacity_multiplier: float
    cutoff: float  # largest operator radius (coarse), for callers that read it
    skin: float  # extra radius of the fine rows, m (coarse rows: twice); the map is kept while moves < skin/2
    keep: bool = True  # keep the map between rebuilds (False: rebuild at every step)
    radius_near: float | None = None  # fine rows' near-table radius (+ skin), m (coarse rows: twice); None: none
    cover_strays: bool = False  # the band also reaches around fine particles out of the box (`_near_strays`)

    @classmethod
    def create(cls, lower: np.ndarray, upper: np.ndarray, lo: np.ndarray, hi: np.ndarray, l_fine: float,
               n_fine: int, n_particles: int, re_max: float, skin: float,
               capacity_multiplier: float, keep: bool = True, re_near: float | None = None,
               backend: str = "strips", cover_strays: bool = False) -> BorderMapping:
        """`re_max`, `skin` and `re_near` (radius of the near table, None for none) in fine spacings; the coarse
        rows use twice each. `backend`: "strips" (column strips) or "cells" (3^d cells), as `neighbors.backend`."""
        if backend not in ("strips", "cells"):
            raise ValueError(f"neighbors.backend: {backend!r} is not available with multires; use strips or cells")
        grid = StripGrid if backend == "strips" else CellGrid
        rf = (re_max + skin) * l_fine
        rc = 2 * rf
        margin = rc
        origin = np.asarray(lower, np.float64) - margin
        box = np.asarray(upper, np.float64) - origin + margin
        lc = 2 * l_fine
        return cls(origin=origin, box=box, lo=np.asarray(lo, np.float64), hi=np.asarray(hi, np.float64),
                   l_fine=l_fine, n_fine=n_fine, n_particles=n_particles, radius_fine=rf, radius_coarse=rc,
                   band_fine=rc + lc, band_coarse=rf + lc, grid_fine=grid.over(box, rf),
                   grid_coarse=grid.over(box, rc), capacity_multiplier=capacity_multiplier,
                   cutoff=re_max * 2 * l_fine, skin=skin * l_fine, keep=keep,
                   radius_near=None if re_near is None or re_near >= re_max else (re_near + skin) * l_fine,
                   cover_strays=cover_strays)

    @property
    def stray_reach(self) -> float:
        """How far the band reaches around a fine particle out of the box (`cover_strays`): its table radius plus
        half the longest triangle edge, so every edge midpoint within its radius has both ends in the band."""
        return self.radius_fine + 0.5 * EDGE * 2 * self.l_fine

    @property
    def level(self) -> np.ndarray:
        return np.where(np.arange(self.n_particles) < self.n_fine, FINE, COARSE).astype(np.int8)

    @property
    def scale(self) -> np.ndarray:
        """l0 of every particle in units of the fine spacing (1 or 2)."""
        return np.where(self.level == FINE, 1.0, 2.0)

    # ---- the map -------------------------------------------------------------------------------------------

    def _blocks(self, phys: jnp.ndarray, shift: float = 0.0) -> tuple[jnp.ndarray, jnp.ndarray, int]:
        """Flat index of the 2x2 fine-lattice block (coarse cell) of every position, its node, block count.

        `shift` moves the block edges by that much (m) without moving the nodes."""
        lf, lc = self.l_fine, 2 * self.l_fine
        kmin = np.floor(self.origin / lc).astype(np.int64) - 1
        shape = tuple(int(s) for s in np.ceil(self.box / lc).astype(np.int64) + 3)
        k = jnp.floor((phys - shift) / lc).astype(jnp.int32) - jnp.asarray(kmin, jnp.int32)
        k = jnp.clip(k, 0, jnp.asarray(shape, jnp.int32) - 1)
        block = jnp.ravel_multi_index(tuple(k.T), shape, mode="clip")
        node = (k + jnp.asarray(kmin, jnp.int32)).astype(phys.dtype) * lc + 1.5 * lf  # upper-right fine cell
        return block, node, int(np.prod(shape))

    def simplify(self, x: jnp.ndarray, active: jnp.ndarray | None = None,
                 previous: jnp.ndarray | None = None) -> jnp.ndarray:
        """(N,) bool: per 2x2 block of the fine lattice in the band, the fine particle nearest the block node.

        A fine particle that strayed less than l_fine out of the box (it waits there until it can merge, see
        `convert`) counts in the block of its projection onto the box, so the block keeps its representative.
        With `previous` (last step's selection) the map is sticky: a block changes representative only when
        another fine particle is nearer its node by STICKY_SIMPLIFY l_fine^2 in squared distance, so jitter does
        not flip the selection, and a representative that strayed out of the box keeps its block while it is out.
        """
        phys = x + jnp.asarray(self.origin, x.dtype)
        lo, hi = jnp.asarray(self.lo, x.dtype), jnp.asarray(self.hi, x.dtype)
        out, depth = _box_distances(phys, lo, hi)
        n = x.shape[0]
        fine = jnp.arange(n) < self.n_fine
        band = fine & (depth < self.band_fine) & (out < self.l_fine)
        if active is not None:
            band = band & active
        inner = 0.3 * self.l_fine  # project strays just inside the box, into its edge blocks
        proj = jnp.clip(phys, lo + inner, hi - inner)
        # blocks shifted by l_fine/4 so that the node, the upper-right fine site of its block, lies 0.75 l_fine
        # (not 0.5) from the nearest block edge: a representative jittering about its node keeps its block
        block, node, nb = self._blocks(proj, 0.25 * self.l_fine)
        d2 = jnp.sum((phys - node) ** 2, axis=1)
        if previous is not None:
            d2 = d2 - jnp.where(previous, STICKY_SIMPLIFY * self.l_fine**2, 0.0)
            # a representative that strayed out of the box keeps its block while it is out: the fictitious particles
            # around it are on its edges to the coarse ones, and handing the block to a particle inside would take
            # them away and leave it in a hole of the coarse lattice (n ~ n0/2, free surface inside the water)
            d2 = jnp.where(previous & (out > 0), d2 - STRAY_PRIORITY * self.l_fine**2, d2)
        key = jnp.where(band, d2, jnp.inf)
        best = band & (key <= jax.ops.segment_min(key, block, num_segments=nb)[block])
        ids = jnp.where(best, jnp.arange(n), n)
        return best & (jnp.arange(n) == jax.ops.segment_min(ids, block, num_segments=nb)[block])

    def refine(self, x: jnp.ndarray, coarse_idx: jnp.ndarray, simplified: jnp.ndarray, band_cap: int,
               fict_cap: int, active: jnp.ndarray | None = None, previous: jnp.ndarray | None = None):
        """Fictitious particles from the reference particles: parents (F, 2), in-use mask (F,), overflow flag.

        `coarse_idx` are the coarse rows' neighbour indices (over real particles, padded with N). Edges are
        found from the coarse rows of the band; a coarse-simplified edge closes the row of the fine lattice
        between the border and the first coarse row. With `previous` (last step's parents, (F, 2), unused rows
        (0, 0)) the triangulation is sticky: its edges count STICKY_EDGE shorter, so a near-square cell keeps its
        diagonal instead of flipping with every jitter.
        """
        n, lc = x.shape[0], 2 * self.l_fine
        phys = x + jnp.asarray(self.origin, x.dtype)
        dist, depth = _box_distances(phys, jnp.asarray(self.lo, x.dtype), jnp.asarray(self.hi, x.dtype))
        coarse = jnp.arange(n) >= self.n_fine
        act = jnp.ones(n, bool) if active is None else active
        band = coarse & act & (dist < self.band_coarse)
        if self.cover_strays:
            band = band | (coarse & act & self._near_strays(phys, dist, ~coarse & act))
        reference = band | (simplified & (depth < EDGE * lc))
        (rows,) = jnp.nonzero(band, size=band_cap, fill_value=n)
        band_over = jnp.sum(band) > band_cap
        cand = coarse_idx[jnp.clip(rows - self.n_fine, 0, coarse_idx.shape[0] - 1)]  # (B, Kc)
        cand = jnp.where((rows < n)[:, None], cand, n)
        xp = jnp.concatenate([x, jnp.zeros((1, x.shape[1]), x.dtype)])
        ref_p = jnp.concatenate([reference, jnp.zeros(1, bool)])
        diff = xp[cand] - xp[rows][:, None, :]
        r = jnp.sqrt(jnp.sum(diff**2, axis=-1))
        keep = (cand < n) & ref_p[cand] & (r < EDGE * lc)
        (close,), _ = compact_rows(keep, CLOSE, cand, fill=(n,))  # (B, M)
        i = rows[:, None]
        j = close
        pa, pb = (np.array(v, np.int32) for v in zip(*itertools.combinations(range(CLOSE), 2), strict=True))
        kk, ll = close[:, pa], close[:, pb]  # (B, P) candidate crossing edges K-L
        xi, xj, xk, xl = xp[rows], xp[j], xp[kk], xp[ll]
        len_ij = jnp.sqrt(jnp.sum((xj - xi[:, None]) ** 2, axis=-1))  # (B, M)
        len_kl = jnp.sqrt(jnp.sum((xl - xk) ** 2, axis=-1))  # (B, P)
        ok_kl = (kk < n) & (ll < n) & (len_kl < EDGE * lc)  # the candidates' test, on true lengths
        if previous is not None:  # edges of the last map: looked up by sorted (low, high) keys
            pk = jnp.sort(jnp.minimum(previous[:, 0], previous[:, 1]).astype(jnp.int64) * n
                          + jnp.maximum(previous[:, 0], previous[:, 1]))

            def was_edge(a, b):
                k = jnp.minimum(a, b).astype(jnp.int64) * n + jnp.maximum(a, b)
                pos = jnp.clip(jnp.searchsorted(pk, k), 0, pk.shape[0] - 1)
                return (pk[pos] == k) & (a != b)

            len_ij = len_ij * jnp.where(was_edge(i, j), 1.0 - STICKY_EDGE, 1.0)
            len_kl = len_kl * jnp.where(was_edge(kk, ll), 1.0 - STICKY_EDGE, 1.0)

        def c(a, axis):
            return a[..., axis]

        # orientation tests for every (edge, crossing candidate): (B, M, P)
        ix, iy = c(xi, 0)[:, None, None], c(xi, 1)[:, None, None]
        jx, jy = c(xj, 0)[:, :, None], c(xj, 1)[:, :, None]
        kx, ky = c(xk, 0)[:, None, :], c(xk, 1)[:, None, :]
        lx, ly = c(xl, 0)[:, None, :], c(xl, 1)[:, None, :]
        eps = 1e-9 * lc**2  # collinear points must not count as crossing, whatever the rounding (FMA under jit)

        def apart(a, b):
            return ((a > eps) & (b < -eps)) | ((a < -eps) & (b > eps))

        cross = (apart(_orient(ix, iy, jx, jy, kx, ky), _orient(ix, iy, jx, jy, lx, ly))
                 & apart(_orient(kx, ky, lx, ly, ix, iy), _orient(kx, ky, lx, ly, jx, jy)))
        lij, lkl = len_ij[:, :, None], len_kl[:, None, :]
        tie = jnp.abs(lkl - lij) <= 1e-9 * lc
        lo_ij, hi_ij = jnp.minimum(i, j)[:, :, None], jnp.maximum(i, j)[:, :, None]
        lo_kl, hi_kl = jnp.minimum(kk, ll)[:, None, :], jnp.maximum(kk, ll)[:, None, :]
        first = (lo_kl < lo_ij) | ((lo_kl == lo_ij) & (hi_kl < hi_ij))
        shorter = (lkl < lij - 1e-9 * lc) | (tie & first)
        dropped = jnp.any(cross & shorter & ok_kl[:, None, :], axis=2)
        mid = 0.5 * (xi[:, None, :] + xj) + jnp.asarray(self.origin, x.dtype)
        lo, hi = jnp.asarray(self.lo, x.dtype), jnp.asarray(self.hi, x.dtype)
        mid_depth = jnp.maximum(jnp.min(jnp.minimum(mid - lo, hi - mid), axis=-1), 0.0)
        outside = mid_depth < self.l_fine  # a midpoint just inside the box fades out near real fine particles
        once = (j > i) | (j < self.n_fine)  # a coarse-coarse edge from its lower index, a coarse-fine one always
        edge = (j < n) & once & (i < n) & outside & ~dropped
        flat = edge.ravel()
        (slot,) = jnp.nonzero(flat, size=fict_cap, fill_value=flat.shape[0])
        used = slot < flat.shape[0]
        s = jnp.minimum(slot, flat.shape[0] - 1)
        # in the neighbour tables' integer type (`rows` from jnp.nonzero is int64 under x64)
        parents = jnp.stack([jnp.broadcast_to(i, j.shape).ravel()[s], j.ravel()[s]], axis=1).astype(coarse_idx.dtype)
        parents = jnp.where(used[:, None], parents, 0)
        return parents, used, band_over | (jnp.sum(flat) > fict_cap)

    def _near_strays(self, phys: jnp.ndarray, dist: jnp.ndarray, fine: jnp.ndarray) -> jnp.ndarray:
        """(N,) bool: within reach of a `fine` particle out of the box (by `dist`) farther than the band covers.

        The band's coarse particles (within band_coarse of the box) make the fictitious particles of the fine rows
        that reach across the border; a fine particle more than l0/2 out (waiting to merge, or alone, which may
        never merge) reaches coarse particles beyond them. Its row would list coarse particles only (n ~ n0/3:
        free surface, P = 0, inside the water), so the coarse particles within its table radius plus half an
        edge join the band, and it gets fictitious neighbours wherever it is. The STRAYS farthest out only: a
        loop over them, not an (N, STRAYS) array."""
        n, lf = phys.shape[0], self.l_fine
        far = fine & (dist > 0.5 * lf)
        key, who = jax.lax.top_k(jnp.where(far, dist, -jnp.inf), min(STRAYS, n))
        count = jnp.sum(key > 0)
        reach2 = self.stray_reach**2

        def near(_):
            def one(k, hit):
                d2 = component_sum((phys - phys[who[k]]).T ** 2)
                return hit | (d2 < reach2)

            return jax.lax.fori_loop(0, count, one, jnp.zeros(n, bool))

        return jax.lax.cond(count > 0, near, lambda _: jnp.zeros(n, bool), None)

    def _map(self, x: jnp.ndarray, caps: tuple, active: jnp.ndarray | None = None,
             previous: MappedTable | None = None):
        cell_f, cell_c, width_f, width_c, band_cap, fict_cap, fict_row, fict_rows, width_near = caps
        n, nf = x.shape[0], self.n_fine
        act = jnp.ones(n, bool) if active is None else active
        simplified = self.simplify(x, act, None if previous is None else previous.simplified)
        coarse = (jnp.arange(n) >= nf) & act
        idx_c, over_c = build_pairs(self.grid_coarse, x[nf:], x, self.radius_coarse, cell_c, width_c,
                                    eligible=coarse | simplified, self_index=jnp.arange(nf, n, dtype=jnp.int32),
                                    query_mask=act[nf:])
        prev_parents = None if previous is None else jnp.where(previous.fictitious[:, None], previous.parents, 0)
        parents, used, over_r = self.refine(x, idx_c, simplified, band_cap, fict_cap, act, prev_parents)
        fpos = 0.5 * (x[parents[:, 0]] + x[parents[:, 1]])
        points = jnp.concatenate([x, fpos])
        eligible = jnp.concatenate([act, used])
        idx_f, over_f = build_pairs(self.grid_fine, x[:nf], points, self.radius_fine, cell_f, width_f,
                                    eligible=eligible, self_index=jnp.arange(nf, dtype=jnp.int32),
                                    query_mask=act[:nf])
        m = n + fict_cap
        width = max(width_f, width_c)
        idx_f = jnp.pad(idx_f, ((0, 0), (0, width - width_f)), constant_values=m)
        idx_c = jnp.where(idx_c >= n, m, idx_c)
        idx_c = jnp.pad(idx_c, ((0, 0), (0, width - width_c)), constant_values=m)
        idx = jnp.concatenate([idx_f, idx_c])
        n_fict = jnp.sum((idx >= n) & (idx < m), axis=1)
        per_row, rows = jnp.max(n_fict), jnp.sum(n_fict > 0)
        (border_rows,) = jnp.nonzero(n_fict > 0, size=fict_rows, fill_value=n)
        offset = jnp.zeros(n, x.dtype) if previous is None else previous.pnd_offset
        # one bool, not bits per capacity: a re-allocation grows every capacity of the map
        over = (over_c != 0) | over_r | (over_f != 0) | (per_row > fict_row) | (rows > fict_rows)
        near = None
        if width_near:  # the pairs within the near radius + skin of each row, packed in table order
            radius = jnp.where(jnp.arange(n) < nf, self.radius_near, 2 * self.radius_near)[:, None]
            keep = (idx < m) & (_squared_distances(x, points, idx) < radius * radius)
            (near,), most = compact_rows(keep, width_near, idx, fill=(m,))
            over = over | (most > width_near)
        return MappedTable(idx=idx, parents=parents, fictitious=used, simplified=simplified,
                           did_buffer_overflow=over, reference_position=x, reference_active=act,
                           border_rows=border_rows, caps=caps, pnd_offset=offset, near=near), (per_row, rows)

    # ---- NeighborSearch interface -------------------------------------------------------------------------

    def allocate(self, position: jnp.ndarray, extra_capacity: int | Spare = 0, active: jnp.ndarray | None = None,
                 previous: MappedTable | None = None) -> MappedTable:
        """Size every capacity from the map at `position` (host side), with capacity_multiplier and extra slots;
        a re-allocation passes the table it replaces as `previous`, so the map sticks to it as `update` does.

        Capacities of the band and the cells also cover the region near the border filled at both resolutions
        (the spare slots of a model with conversions fill it as fluid crosses)."""
        x = position - jnp.asarray(self.origin, position.dtype)
        mult, extra = self.capacity_multiplier, max(0, Spare.of(extra_capacity).most())
        act = np.ones(len(x), bool) if active is None else np.asarray(active)
        xn = np.asarray(x)
        seen_by_coarse = (np.arange(len(xn)) >= self.n_fine) | np.asarray(jax.jit(self.simplify)(x, jnp.asarray(act)))
        fine = np.arange(len(xn)) < self.n_fine
        cell_f = int(np.ceil(self._densest(self.grid_fine, xn[act], xn[fine & act], self.radius_fine,
                                           self.l_fine) * mult)) + extra
        cell_c = int(np.ceil(self._densest(self.grid_coarse, xn[seen_by_coarse & act], xn[~fine & act],
                                           self.radius_coarse, 2 * self.l_fine) * mult)) + extra
        phys = np.asarray(position)
        lo, hi = jnp.asarray(self.lo, position.dtype), jnp.asarray(self.hi, position.dtype)
        out = np.asarray(_box_distances(jnp.asarray(phys), lo, hi)[0])
        lc = 2 * self.l_fine  # coarse lattice sites of the search region in the band: fluid may fill any of them
        axes = [np.arange(o + self.radius_coarse, o + b - self.radius_coarse, lc) for o, b in zip(
            self.origin, self.box, strict=True)]
        sites = np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)
        d_site = np.asarray(_box_distances(jnp.asarray(sites, position.dtype), lo, hi)[0])
        coarse = (np.arange(len(phys)) >= self.n_fine) & act
        dim = x.shape[1]
        near, per_stray = np.zeros(int(coarse.sum()), bool), 0
        if self.cover_strays:  # the band also holds the coarse particles around fine ones out of the box, with
            # room for STRAY_ROOM more strays, each reaching a ball of coarse sites
            near = np.asarray(jax.jit(self._near_strays)(jnp.asarray(phys), jnp.asarray(out),
                                                         jnp.asarray(fine & act)))[coarse]
            per_stray = int(np.ceil(math.pi ** (dim / 2) / math.gamma(dim / 2 + 1) * (self.stray_reach / lc) ** dim))
        n_band = max(int(np.sum((out[coarse] < self.band_coarse) | near)),
                     int(np.sum((d_site > 0) & (d_site < self.band_coarse)))) + STRAY_ROOM * per_stray
        band = max(8, int(np.ceil(n_band * mult)) + extra)
        fict = 4 * band
        runs = len(self.grid_fine.shifts)  # cells or strips a row reads
        probe_caps = (cell_f, cell_c, cell_f * runs, cell_c * runs, band, fict, fict, self.n_fine,
                      0 if self.radius_near is None else max(cell_f, cell_c) * runs)

        def mapped(caps: tuple):  # jitted: op by op, the map runs hundreds of small programs (35 s at 1 545 slots)
            return jax.jit(lambda y, a, p: self._map(y, caps, a, p))(x, jnp.asarray(act), previous)

        probe, (_, n_rows) = mapped(probe_caps)
        m = x.shape[0] + fict
        filled = np.asarray(probe.idx < m)
        nf = self.n_fine
        dens_f = int(filled[:nf].sum(axis=1).max()) if nf else 1
        dens_c = int(filled[nf:].sum(axis=1).max()) if nf < len(filled) else 1
        fict_row = int(np.asarray((probe.idx >= x.shape[0]) & (probe.idx < m)).sum(axis=1).max())
        # rows with a fictitious neighbour: as many as the band has coarse sites within a fine radius (x 4 fine
        # rows per coarse site), so that fluid filling the band later still fits
        rows_cap = max(int(n_rows), int(np.sum((d_site > 0) & (d_site < self.band_coarse))) * 4)
        # rows at least as wide as a full lattice of their resolution needs (what a single-resolution table gets
        # from its first, full lattice): an empty fine box or a dry border at the start would otherwise size them
        # too small, and the first flow across would overflow and re-allocate (a recompile of the whole step)
        dens_f = max(dens_f, lattice_constants(self.radius_fine / self.l_fine, 1.0, dim).count)
        dens_c = max(dens_c, lattice_constants(self.radius_coarse / lc, 1.0, dim).count)
        width_f, width_c = int(dens_f * mult) + extra, int(dens_c * mult) + extra
        # a fine row has fictitious neighbours on the coarse side only: half of a full row across a straight border,
        # three quarters (the fine-lattice nodes that are no coarse site) for a stray deep in the coarse side
        fict_row = max(fict_row, int(np.ceil((0.75 if self.cover_strays else 0.5) * dens_f)))
        near_w = 0 if probe.near is None else min(max(width_f, width_c),
                                                  int(np.asarray(probe.near < m).sum(axis=1).max() * mult) + extra)
        # the border rows by the band alone, not also at most the fine slots: a model grown by spare slots
        # (`model.grow_slots`) then keeps the program of one built with them (the same shapes, one compile)
        caps = (cell_f, cell_c, width_f, width_c, band, fict, max(1, int(fict_row * mult) + extra),
                max(8, int(rows_cap * mult) + extra), near_w)
        table, _ = mapped(caps)
        return table

    @staticmethod
    def _densest(grid: StripGrid | CellGrid, points: np.ndarray, queries: np.ndarray, radius: float,
                 spacing: float) -> int:
        """Particles of the densest cell, or of the longest strip a query reads, at the allocate (host side).

        A strip is given at least what a lattice of `spacing` with one more column of particles puts in it, as the
        fine box may start dry: a strip is under two spacings wide, so the disorder of a flow adds a column to some
        strips, and near the border strays and fictitious particles overlap (22 in a strip of a 16-particle lattice
        bound in the small dam break of `tests/test_multires.py`)."""
        counted = densest_count(grid, points, radius, queries)
        if isinstance(grid, CellGrid):
            return counted
        d = points.shape[1]
        lattice = (np.floor(grid.side / spacing) + 2) ** (d - 1) * (np.floor((2 * radius + grid.height) / spacing) + 1)
        return max(int(lattice), counted)

    def update(self, position: jnp.ndarray, table: MappedTable, active: jnp.ndarray | None = None) -> MappedTable:
        """The map at `position`, keeping the capacities: `table` itself while every particle moved less than
        skin/2 since it was built and no slot changed use (a conversion), else rebuilt (jittable, a real branch).

        Between rebuilds the representatives and the triangle edges stay as they are (the pair geometry, the
        fictitious positions and their fade follow the particles every step); a rebuild sticks to `table`'s
        simplification and triangulation where they are still valid."""
        x = position - jnp.asarray(self.origin, position.dtype)
        act = jnp.ones(x.shape[0], bool) if active is None else active
        stale = (moved_past_half_skin(x, table.reference_position, self.skin)
                 | jnp.any(act != table.reference_active) | (not self.keep))

        def rebuild(t):
            new, _ = self._map(x, t.caps, act, previous=t)
            return new.set(did_buffer_overflow=new.did_buffer_overflow | t.did_buffer_overflow)

        return jax.lax.cond(stale, rebuild, lambda t: t, table)

    def rebuild(self, position: jnp.ndarray, table: MappedTable, active: jnp.ndarray | None = None) -> MappedTable:
        """Rebuild the map at `position` unconditionally (sticking to `table`), keeping its capacities."""
        forced = table.set(reference_position=jnp.full_like(table.reference_position, jnp.inf))
        return self.update(position, forced, active)

    def band(self, position: jnp.ndarray, width: float) -> jnp.ndarray:
        """(N,) 1 within `width` coarse spacings of the fine box's border (either side), 0 beyond one more, smooth
        between: the rows whose neighbourhoods the map builds or that border on them."""
        outside, inside = _box_distances(position, jnp.asarray(self.lo, position.dtype),
                                         jnp.asarray(self.hi, position.dtype))
        s = jnp.clip((jnp.maximum(outside, inside) / (2 * self.l_fine) - width), 0.0, 1.0)
        return 1.0 - s * s * (3.0 - 2.0 * s)

    def update_batch(self, position: jnp.ndarray, table: MappedTable, members: jnp.ndarray,
                     active: jnp.ndarray) -> MappedTable:
        """Update a batch of maps (leading axis), each member deciding for itself as `update` does (`active`: (B, N)
        slots in use). A `lax.map` over members, not a `vmap`, under which the rebuild's `cond` would become a
        select that rebuilds every map at every step; frozen members (`members` false) keep theirs."""
        def one(args):
            x, t, run, act = args
            return jax.lax.cond(run, lambda m: self.update(x, m, act), lambda m: m, t)

        return jax.lax.map(one, (position, table, members, active))

    def _site_fade(self, position: jnp.ndarray, table: MappedTable) -> jnp.ndarray:
        """(F,) kernel factor of every fictitious site: it fades out as real fine particles take its place.

        Over the few rows that list fictitious particles: the nearest real fine particle of every site, and each
        real fine particle takes the place of at most one site in all, shared among the sites it overlaps
        (1 - fade of each), so a stray between two sites removes one of them, not both."""
        n, nf, f = position.shape[0], self.n_fine, table.parents.shape[0]
        m = n + f
        fpos = 0.5 * (position[table.parents[:, 0]] + position[table.parents[:, 1]])
        rows = table.border_rows
        r_rows = jnp.minimum(rows, n - 1)
        idx = table.idx[r_rows]
        f_rows = (idx >= n) & (idx < m) & (rows < n)[:, None] & (rows < nf)[:, None]
        r_f = jnp.where(f_rows, jnp.sqrt(_squared_distances(position[r_rows], jnp.concatenate([position, fpos]),
                                                            idx)), jnp.inf)
        seg_f = jnp.where(f_rows, idx - n, f).ravel()
        nearest = jax.ops.segment_min(r_f.ravel(), seg_f, num_segments=f + 1)[:f]
        overlap = jnp.where(f_rows, 1.0 - fictitious_fade(r_f / self.l_fine), 0.0)
        total = jnp.sum(overlap, axis=1, keepdims=True)
        share = overlap * jnp.minimum(1.0, total) / jnp.where(total > 0, total, 1.0)
        taken = jax.ops.segment_sum(share.ravel(), seg_f, num_segments=f + 1)[:f]
        core = fictitious_fade(nearest / self.l_fine, CORE)
        return jnp.minimum(jnp.clip(1.0 - taken, 0.0, 1.0), core)

    def _geometry(self, position: jnp.ndarray, table: MappedTable, idx: jnp.ndarray, fade: jnp.ndarray) -> Pairs:
        """Pair geometry of the rows `idx` (point indices over real, then fictitious particles) with the sites'
        fade as the factor of fictitious slots. Only the map's border rows list fictitious particles, so the
        factor is 1 elsewhere and is kept for those R rows only (`Pairs.factor_rows`)."""
        n = position.shape[0]
        fpos = 0.5 * (position[table.parents[:, 0]] + position[table.parents[:, 1]])
        points = jnp.concatenate([position, fpos])
        m = points.shape[0]
        valid = idx < m
        xij = jnp.stack([gather(points[:, a], idx) for a in range(position.shape[1])])
        xij = xij - position.T[:, :, None]
        r = jnp.where(valid, jnp.sqrt(component_sum(xij * xij)), jnp.inf)
        rows = table.border_rows
        site = jnp.concatenate([jnp.ones(n, r.dtype), fade, jnp.ones(1, r.dtype)])  # real, fictitious, padding
        factor = site[idx[jnp.minimum(rows, n - 1)]]
        return Pairs(idx=idx, valid=valid, xij=xij, r=r, parents=table.parents, factor=factor, factor_rows=rows)

    def pairs(self, position: jnp.ndarray, table: MappedTable) -> Pairs:
        """Pair geometry over real and fictitious neighbours (fictitious at the midpoint of their parents)."""
        return self._geometry(position, table, table.idx, self._site_fade(position, table))

    def near_pairs(self, position: jnp.ndarray, table: MappedTable) -> Pairs | None:
        """Pair geometry of the near sub-table (the pairs within the near radius of each row), None without one."""
        if table.near is None:
            return None
        return self._geometry(position, table, table.near, self._site_fade(position, table))


def fictitious_fade(d: jnp.ndarray, window: tuple[float, float] | None = None) -> jnp.ndarray:
    """1 where a real fine particle is d >= FADE[1] fine spacings from a fictitious site (the site is free), 0 at
    d <= FADE[0] (the particle has taken it), smooth between; 1 - fade is how much of the site it overlaps.
    `window` replaces FADE (CORE: the site is gone, whatever its share, when a particle is that close)."""
    lo, hi = FADE if window is None else window
    s = jnp.clip((d - lo) / (hi - lo), 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def grow_table(table: MappedTable, ins, park: np.ndarray, origin: np.ndarray, batch_axes: int = 0) -> MappedTable:
    """`table` moved into a model grown by `ins` (`model.SlotInsertion`): indices renumbered, rows of the new slots
    empty, the new (parked, inactive) slots unselected, so a map re-allocated from it sticks to it (`allocate`)."""
    a = batch_axes
    pad_old = table.reference_position.shape[a] + table.fictitious.shape[-1]  # N + F, an empty entry

    def rows(idx):
        return ins.insert(ins.index(idx), ins.index(jnp.asarray(pad_old)), a)

    ref = jnp.asarray(np.asarray(park) - np.asarray(origin), table.reference_position.dtype)
    return table.set(idx=rows(table.idx), near=None if table.near is None else rows(table.near),
                     parents=ins.index(table.parents), border_rows=ins.index(table.border_rows),
                     simplified=ins.insert(table.simplified, False, a),
                     reference_position=ins.insert(table.reference_position, ref, a),
                     reference_active=ins.insert(table.reference_active, False, a),
                     pnd_offset=ins.insert(table.pnd_offset, 0.0, a))


def slot_kinds(j: np.ndarray, n_fine: int, n: int, n_fictitious: int) -> dict[str, np.ndarray]:
    """Masks of neighbour slots `j` by what they point at: fine or coarse real particles, or fictitious sites (the
    padding, j >= n + n_fictitious, in none); splits a row's PND into its parts in the diagnostics."""
    j = np.asarray(j)
    return {"fine": j < n_fine, "coarse": (j >= n_fine) & (j < n), "fictitious": (j >= n) & (j < n + n_fictitious)}


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Conversion:
    """Particles after the resolution changes of one step, and what happened."""

    position: jnp.ndarray
    velocity: jnp.ndarray
    pressure: jnp.ndarray
    pnd: jnp.ndarray | None  # n^t, carried to the new particles (PND / n0 is the same on both lattices)
    active: jnp.ndarray
    merged: jnp.ndarray  # coarse particles made of 4 fine ones
    split: jnp.ndarray  # coarse particles split into 4 fine ones
    out_of_slots: jnp.ndarray  # int: SHORT_FINE | SHORT_COARSE where conversions waited for lack of spare slots


def convert(mapping: BorderMapping, fluid_slot: np.ndarray, position: jnp.ndarray, velocity: jnp.ndarray,
            pressure: jnp.ndarray, pnd: jnp.ndarray | None, active: jnp.ndarray, park: np.ndarray,
            max_per_step: int, table: MappedTable | None = None) -> Conversion:
    """Resolution changes of fluid particles that crossed the border by more than l0/2 (hysteresis), jittable.

    Fine -> coarse: four fine particles that left the fine box and lie in one 2x2 block become one coarse particle
    at their centroid with their mean velocity (mass 4 m_fine = m_coarse and momentum conserved exactly); fewer
    than four wait, as fine particles, until the block holds four. Coarse -> fine: a coarse particle that entered
    the fine box becomes four fine ones on a 2x2 lattice of spacing l0 around it with its velocity (mass and momentum
    conserved). Without `table` the four sit at +-l0/2 (centre of mass conserved too); with the step's map `table`
    the pattern is the one of `SPLIT_PATTERNS` that keeps the four farthest from the fine particles already there
    (`_child_sites`), and a merge waits while its centroid lies within MERGE_CLEAR l0 of a coarse particle
    (`_merge_clear`). Slots come from the spare (inactive) fluid slots of each resolution; freed slots are parked at
    `park`. At most `max_per_step` of each kind per step; the rest wait for the next step.
    """
    n = position.shape[0]
    lf = mapping.l_fine
    dtype = position.dtype
    lo, hi = jnp.asarray(mapping.lo, dtype), jnp.asarray(mapping.hi, dtype)
    fine = jnp.arange(n) < mapping.n_fine
    fluid = jnp.asarray(fluid_slot)
    dist, depth = _box_distances(position, lo, hi)
    inside = depth > 0  # strictly inside the box (x - lo > 0 exactly where x > lo)
    hyst = 0.5 * lf
    leave = active & fine & fluid & ~inside & (dist > hyst)
    enter = active & ~fine & fluid & inside & (depth > hyst)
    nt = pnd if pnd is not None else jnp.zeros(n, dtype)
    zero = jnp.zeros((), jnp.int32)
    unchanged = Conversion(position=position, velocity=velocity, pressure=pressure, pnd=nt, active=active,
                           merged=zero, split=zero, out_of_slots=zero)
    # the sort and scatters below only where a merge (four leavers in a block) or a split can happen
    possible = (jnp.sum(leave) >= 4) | jnp.any(enter)
    c = jax.lax.cond(possible, lambda: _merge_split(mapping, fluid, fine, leave, enter, position, velocity,
                                                    pressure, nt, active, park, max_per_step, table),
                     lambda: unchanged)
    return c if pnd is not None else dataclasses.replace(c, pnd=None)


def _merge_split(mapping: BorderMapping, fluid, fine, leave, enter, position, velocity, pressure, nt, active,
                 park, max_per_step: int, table: MappedTable | None = None) -> Conversion:
    """The resolution changes of `convert` for the particles flagged to leave (fine) or enter (coarse) the box."""
    n = position.shape[0]
    lf = mapping.l_fine
    dtype = position.dtype
    x, u, p = position, velocity, pressure
    g = max_per_step
    # ---- fine -> coarse: groups of four in one block
    block, _, nb = mapping._blocks(x)
    key = jnp.where(leave, block, nb)
    order = jnp.argsort(key)
    sk = key[order]
    first = jnp.searchsorted(sk, sk, side="left")
    rank = jnp.arange(n) - first
    count = jnp.searchsorted(sk, sk, side="right") - first
    leader = (sk < nb) & (count >= 4) & (rank == 0)
    gid = (jnp.cumsum(leader) - 1)[first]
    free_c = ~active & ~fine & fluid
    (cslot,) = jnp.nonzero(free_c, size=g, fill_value=n)
    ok_g = (jnp.arange(g) < jnp.sum(leader)) & (cslot < n)
    member = (sk < nb) & (count >= 4) & (rank < 4) & (gid < g)
    if table is not None:
        ok_g = ok_g & _merge_clear(mapping, x, order, leader, active, table, g)
    member = member & ok_g[jnp.clip(gid, 0, g - 1)]
    seg = jnp.where(member, gid, g)

    def mean4(v):
        return jax.ops.segment_sum(v[order], seg, num_segments=g + 1)[:g] / 4.0

    gx, gu, gp, gn = mean4(x), mean4(u), mean4(p), mean4(nt)
    gone = jnp.zeros(n, bool).at[order].set(member)
    target = jnp.where(ok_g, cslot, n)
    # ---- coarse -> fine: one into four
    (src,) = jnp.nonzero(enter, size=g, fill_value=n)
    free_f = ~active & fine & fluid
    (fslot,) = jnp.nonzero(free_f, size=4 * g, fill_value=n)
    n_split = jnp.minimum(jnp.sum(enter), jnp.sum(free_f) // 4)
    ok_s = (jnp.arange(g) < n_split) & (src < n)
    srcc = jnp.clip(src, 0, n - 1)
    cx = _lattice_children(x[srcc], lf)
    if table is not None:  # a merge alone (or strays waiting to merge) needs no sites: most steps with a branch here
        cx = jax.lax.cond(jnp.any(ok_s), lambda: _child_sites(mapping, x, srcc, ok_s, active & fine & ~gone,
                                                              table), lambda: cx)
    cx = cx.reshape(-1, x.shape[1])
    child = jnp.where(jnp.repeat(ok_s, 4), fslot, n)
    split_src = jnp.zeros(n, bool).at[jnp.where(ok_s, src, n)].set(True, mode="drop")
    # ---- apply: deactivate the sources, activate the targets
    off = gone | split_src
    parkv = jnp.asarray(park, dtype)
    x = jnp.where(off[:, None], parkv, x)
    u = jnp.where(off[:, None], 0.0, u)
    p = jnp.where(off, 0.0, p)
    act = active & ~off
    x = x.at[target].set(gx, mode="drop").at[child].set(cx, mode="drop")
    u = u.at[target].set(gu, mode="drop").at[child].set(jnp.repeat(velocity[srcc], 4, axis=0), mode="drop")
    p = p.at[target].set(gp, mode="drop").at[child].set(jnp.repeat(pressure[srcc], 4), mode="drop")
    nt = nt.at[target].set(gn, mode="drop").at[child].set(jnp.repeat(nt[srcc], 4), mode="drop")
    act = act.at[target].set(True, mode="drop").at[child].set(True, mode="drop")
    short = (jnp.where(jnp.sum(enter) > jnp.sum(free_f) // 4, SHORT_FINE, 0)
             | jnp.where(jnp.sum(leader) > jnp.sum(free_c), SHORT_COARSE, 0)).astype(jnp.int32)
    return Conversion(position=x, velocity=u, pressure=p, pnd=nt, active=act,
                      merged=jnp.sum(ok_g).astype(jnp.int32), split=jnp.sum(ok_s).astype(jnp.int32),
                      out_of_slots=short)


def _merge_clear(mapping: BorderMapping, x: jnp.ndarray, order: jnp.ndarray, leader: jnp.ndarray,
                 active: jnp.ndarray, table: MappedTable, g: int) -> jnp.ndarray:
    """(G,) True where the centroid of merge group k lies at least MERGE_CLEAR l_fine from every real coarse particle.

    A merge at the free surface can put the new coarse particle almost on top of one already there (0.07 l_fine in
    the still-water run that blew up, 2026-12-22): both are surface particles with P = 0, nothing parts them, and
    once their PND marks them inside the water the PPE answers the overlap with some 10^4 Pa and throws them out
    (0.3 -> 5.7 m/s in one step). Such a group waits, as fine particles, until the coarse particle has moved on.
    The coarse particles near the centroid are read from the four members' map rows (a fine row lists the coarse
    particles within the fine radius; the centroid is within 1.5 l_fine of every member)."""
    n, nf = x.shape[0], mapping.n_fine
    (lead,) = jnp.nonzero(leader, size=g, fill_value=0)  # sorted position of each group's first member, gid order
    members = order[jnp.clip(lead[:, None] + jnp.arange(4), 0, n - 1)]  # (G, 4)
    centre = jnp.mean(x[members], axis=1)
    rows = table.idx[members].reshape(g, -1)
    real = jnp.clip(rows, 0, n - 1)
    coarse = (rows >= nf) & (rows < n) & active[real]
    d2 = jnp.sum((x[real] - centre[:, None]) ** 2, axis=-1)
    return ~jnp.any(coarse & (d2 < (MERGE_CLEAR * mapping.l_fine) ** 2), axis=1)


def _split_patterns() -> np.ndarray:
    """(P, 4, 2) candidate child offsets of a split, in fine spacings: the 2x2 lattice turned by 0, 22.5, 45 and
    67.5 degrees, each centred on the parent and moved by l0/4 along either axis (the first: the plain lattice)."""
    square = 0.5 * np.array([[-1.0, -1.0], [1.0, -1.0], [-1.0, 1.0], [1.0, 1.0]])
    moves = 0.25 * np.array([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    out = []
    for m in moves:
        for a in np.arange(4) * np.pi / 8:
            rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
            out.append(square @ rot.T + m)
    return np.stack(out)


SPLIT_PATTERNS = _split_patterns()
SPLIT_MOVE_COST = 0.05  # a moved pattern (centre of mass off the parent's) must clear by this much more, fine l0
SPLIT_REPS = 12  # fine representatives nearest the parent whose fine rows the choice of pattern reads
SPLIT_FEW = 8  # at most this many splits in a step: the placement runs over that many parents, not all slots


def _lattice_children(centre: jnp.ndarray, l_fine: float) -> jnp.ndarray:
    """(G, 4, d) the four children of each parent at `centre` on the plain 2x2 lattice, +-l0/2 along each axis
    (`split: lattice`, and the parents that `_place_children` does not place)."""
    return centre[:, None] + jnp.asarray(SPLIT_PATTERNS[0], centre.dtype)[None] * l_fine


def _child_sites(mapping: BorderMapping, x: jnp.ndarray, parent: jnp.ndarray, valid: jnp.ndarray,
                 fine_live: jnp.ndarray, table: MappedTable) -> jnp.ndarray:
    """`_place_children` over the first SPLIT_FEW parents only when no more are valid (most steps with a split)."""
    g = parent.shape[0]
    if g <= SPLIT_FEW:
        return _place_children(mapping, x, parent, valid, fine_live, table)
    lattice = _lattice_children(x[parent], mapping.l_fine)

    def few():
        head = _place_children(mapping, x, parent[:SPLIT_FEW], valid[:SPLIT_FEW], fine_live, table)
        return jnp.concatenate([head, lattice[SPLIT_FEW:]])

    return jax.lax.cond(jnp.sum(valid) <= SPLIT_FEW, few,
                        lambda: _place_children(mapping, x, parent, valid, fine_live, table))


def _place_children(mapping: BorderMapping, x: jnp.ndarray, parent: jnp.ndarray, valid: jnp.ndarray,
                    fine_live: jnp.ndarray, table: MappedTable) -> jnp.ndarray:
    """(G, 4, d) sites of the children of the splitting coarse particles `parent` (where `valid`, a prefix): of
    `SPLIT_PATTERNS`, the one whose nearest fine particle is farthest (a moved one only if clearer by
    SPLIT_MOVE_COST l0).

    Four children at fixed +-l0/2 often land on fine particles already there (n/n0 up to 2.5), and the collision
    that parts them is an expansion the PPE answers with a negative pressure over the fine side. The fine
    particles near a parent are read from the map: the fine representatives in its coarse row and their fine
    rows (each fine particle of the band is within one block of a representative). The parents are placed one
    after another, each clear of the children placed before it, so that neighbours' children do not collide."""
    n, lf, nf, d = x.shape[0], mapping.l_fine, mapping.n_fine, x.shape[1]
    centre = x[parent]
    row = table.idx[parent]  # (G, Kc): coarse and simplified fine particles
    reps = jnp.where((row < nf) & fine_live[jnp.clip(row, 0, n - 1)], row, n)
    d2 = jnp.where(reps < n, jnp.sum((x[jnp.clip(reps, 0, n - 1)] - centre[:, None]) ** 2, axis=-1), jnp.inf)
    _, pos = jax.lax.top_k(-d2, min(SPLIT_REPS, reps.shape[1]))  # the representatives nearest the parent
    reps = jnp.take_along_axis(reps, pos, axis=1)
    two_hop = table.idx[jnp.clip(reps, 0, n - 1)]  # (G, R, Kf): their fine rows (duplicates do no harm to a min)
    cand = jnp.concatenate([reps, jnp.where(reps[:, :, None] < n, two_hop, n).reshape(reps.shape[0], -1)], axis=1)
    cand = jnp.where((cand < nf) & fine_live[jnp.clip(cand, 0, n - 1)], cand, n)
    rel = jnp.where((cand < n)[..., None], x[jnp.clip(cand, 0, n - 1)] - centre[:, None], jnp.inf)  # (G, C, d)
    sites = jnp.asarray(SPLIT_PATTERNS, x.dtype) * lf  # (P, 4, d)

    def gap2(a, b):  # (P, 4, d) sites against (..., M, d) points -> (..., P) squared distance of the nearest pair
        # component by component: XLA's CPU code for a minor axis of size d is several times slower
        s2 = sum((a[:, :, None, i] - b[..., None, None, :, i]) ** 2 for i in range(d))
        return jnp.min(s2, axis=(-2, -1))

    fine_gap2 = gap2(sites, rel)  # (G, P)
    cost = jnp.where(jnp.asarray(np.any(np.abs(SPLIT_PATTERNS.mean(axis=1)) > 0, axis=1)), SPLIT_MOVE_COST * lf, 0.0)
    g = parent.shape[0]

    def place(k, chosen):  # one parent after another: each keeps clear of the children placed before it
        gap = jnp.sqrt(jnp.minimum(fine_gap2[k], gap2(sites, chosen.reshape(-1, d) - centre[k])))
        return chosen.at[k].set(sites[jnp.argmax(gap - cost)] + centre[k])

    # the valid parents come first (`convert` takes them in slot order): the loop runs over them only
    chosen = jax.lax.fori_loop(0, jnp.sum(valid), place, jnp.full((g, 4, d), jnp.inf, x.dtype))
    return jnp.where(valid[:, None, None], chosen, _lattice_children(centre, lf))


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class BorderSystem(PoissonSystem):
    """K of a multiresolution model: the particle rows as in `PoissonSystem` (a fictitious neighbour's first
    parent in its slot) plus, for the few fine rows with fictitious neighbours, the second parents' columns.

    The second parents live in a small (R, F) block of their own instead of F extra slots in every row, so the
    matrix-vector product costs what a single-resolution one does over the same rows."""

    rows: jnp.ndarray = None  # (R,) the rows of the block (N where unused)
    cols: jnp.ndarray = None  # (R, F) second-parent columns (N where unused)
    vals: jnp.ndarray = None  # (R, F) their entries

    def matvec(self, x: jnp.ndarray) -> jnp.ndarray:
        extra = jnp.sum(self.vals * gather(x, self.cols), axis=1)
        return super().matvec(x) - jnp.zeros_like(x).at[self.rows].add(extra, mode="drop")


def assemble(pairs: Pairs, w_lap: jnp.ndarray, coef: jnp.ndarray, unknown: jnp.ndarray, counts: jnp.ndarray,
             shift: jnp.ndarray, fict_per_row: int, rows: jnp.ndarray) -> BorderSystem:
    """The asymmetric multiresolution K over the real unknowns (report Part 2, "Pressure calculation").

    A fictitious neighbour f of row i enters as  coef_i w_if (P_f - P_i)  with P_f = (P_a + P_b)/2, so its entry
    goes half to each parent's column: P_a's half in the slot of f, P_b's into the border block (the map's border
    `rows`, `fict_per_row` entries each); `counts` marks the neighbours that enter the diagonal, as in
    `ppe.assemble`.
    """
    n = unknown.shape[0]
    idx = pairs.idx
    # fictitious slots sit in the border `rows` only: their columns and halves are set over those rows alone
    r = jnp.minimum(rows, n - 1)
    used = (rows < n)[:, None]
    idx_r = idx[r]
    fict_r = (idx_r >= n) & pairs.valid[r] & used
    f_r = jnp.clip(idx_r - n, 0, pairs.parents.shape[0] - 1)
    first = jnp.where(fict_r, pairs.parents[f_r, 0], jnp.minimum(idx_r, n))
    pa = jnp.minimum(idx, n).at[rows].set(first, mode="drop")
    a_w = coef[:, None] * w_lap
    unk_p = jnp.concatenate([unknown, jnp.zeros(1, bool)])
    off_a = jnp.where(unknown[:, None] & unk_p[pa], a_w, 0.0)
    off_a = off_a.at[rows].multiply(jnp.where(fict_r, 0.5, 1.0), mode="drop")
    pb = jnp.where(fict_r, pairs.parents[f_r, 1], n)
    off_b = jnp.where(unknown[r][:, None] & unk_p[pb] & fict_r, 0.5 * a_w[r], 0.0)
    (col_b, val_b), _ = compact_rows(fict_r, fict_per_row, pb, off_b, fill=(n, 0.0))
    diag = jnp.where(unknown, jnp.sum(jnp.where(counts, a_w, 0.0), axis=1) + shift, 1.0)
    return BorderSystem(idx=pa, offdiag=off_a, diag=diag, unknown=unknown, rows=rows, cols=col_b, vals=val_b)
