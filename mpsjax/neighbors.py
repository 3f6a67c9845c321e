"""Neighbour search (a sorted cell list, or jax-md's neighbour lists) and the pair geometry every operator reads."""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from mpsjax.kernel import weight

if TYPE_CHECKING:  # jax-md is imported only for its backend: `import jax_md` takes some 7 s
    from jax_md import partition


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Pairs:
    """Geometry of the neighbour table at one set of positions: for row i and slot k, neighbour j = idx[i, k].

    Padded slots (idx == N) have valid == False and r larger than any radius, so every kernel gives 0 there.
    Pair vectors are stored component-major, (d, N, K): XLA's CPU code for (N, K, d) arrays with a tiny minor
    axis is several times slower (measured 2.8 ms against 0.4 ms for the distances of 8 904 x 57 pairs).
    """

    idx: jnp.ndarray  # (N, K) int, padded with N (N + F with fictitious neighbours)
    valid: jnp.ndarray  # (N, K) bool
    xij: jnp.ndarray  # (d, N, K) r_j - r_i, component-major
    r: jnp.ndarray  # (N, K) |r_j - r_i|
    parents: jnp.ndarray | None = None  # (F, 2) real particles behind each fictitious neighbour (multiresolution)
    factor: jnp.ndarray | None = None  # (R, K) kernel factor of the slots of rows `factor_rows` (fictitious ones fade
    factor_rows: jnp.ndarray | None = None  # (R,) near real ones); every other slot's factor is 1. Padded with N.
    # Without factor_rows, factor is (N, K), one per slot

    def scale(self, a: jnp.ndarray) -> jnp.ndarray:
        """(N, K) values per slot times the slot factors: a scatter over the R factor rows, so that no (N, K) array
        of ones is made and read (the factor rows are the few that list fictitious neighbours)."""
        if self.factor is None:
            return a
        if self.factor_rows is None:
            return a * self.factor
        return a.at[self.factor_rows].multiply(self.factor, mode="drop")

    def slot_factor(self) -> jnp.ndarray:
        """(N, K) kernel factor of every slot (1 where there is none), for diagnostics and tests."""
        return self.scale(jnp.ones_like(self.r))

    def weight(self, re) -> jnp.ndarray:
        """Kernel weights w(r_ij) of every slot for radius `re`, times the slot factor where there is one."""
        return self.scale(weight(self.r, re))

    def extend(self, values: jnp.ndarray) -> jnp.ndarray:
        """Values of the real particles followed by those of the fictitious ones: the mean of the two parents
        (report Part 2, refinement), or for booleans true only where both parents are."""
        if self.parents is None:
            return values
        a, b = values[self.parents[:, 0]], values[self.parents[:, 1]]
        fict = (a & b) if values.dtype == jnp.bool_ else 0.5 * (a + b)
        return jnp.concatenate([values, fict], axis=0)

    def neighbour_values(self, values: jnp.ndarray, fill=0.0) -> jnp.ndarray:
        """(N,) values -> (N, K) values of every neighbour slot (fictitious neighbours interpolated)."""
        return gather(self.extend(values), self.idx, fill=fill)

    def neighbour_components(self, values: jnp.ndarray) -> jnp.ndarray:
        """(N, d) values -> (d, N, K) per component (fictitious neighbours interpolated)."""
        return gather_components(self.extend(values), self.idx)


def pair_geometry(position: jnp.ndarray, idx: jnp.ndarray) -> Pairs:
    """Pair vectors and distances for a dense neighbour table (gather only, no scatter)."""
    n = position.shape[0]
    valid = idx < n
    xij = gather_components(position, idx) - position.T[:, :, None]
    r = jnp.sqrt(component_sum(xij * xij))
    r = jnp.where(valid, r, jnp.inf)
    return Pairs(idx=idx, valid=valid, xij=xij, r=r)


def gather(values: jnp.ndarray, idx: jnp.ndarray, fill: float = 0.0) -> jnp.ndarray:
    """values[j] for every pair slot; the padding row N reads `fill`. For (N,) values (see gather_components)."""
    pad = jnp.full((1,) + values.shape[1:], fill, values.dtype)
    return jnp.concatenate([values, pad], axis=0)[idx]


def component_sum(a: jnp.ndarray) -> jnp.ndarray:
    """Sum over the leading (component) axis as explicit adds: XLA's CPU reduce over a major axis of size d is
    several times slower than the adds (7 ms against 1 ms for the pair distances at 8 904 particles)."""
    out = a[0]
    for k in range(1, a.shape[0]):
        out = out + a[k]
    return out


def gather_components(values: jnp.ndarray, idx: jnp.ndarray) -> jnp.ndarray:
    """(N, d) values -> (d, N, K) values[j, a] for every pair slot, one scalar gather per component (pad 0)."""
    return jnp.stack([gather(values[:, a], idx) for a in range(values.shape[1])])


ROW, RUN, NEAR = 1, 2, 4  # overflow bits of a table: a row past its width, a cell or strip run past its capacity,
#                         a near row past its width (each is grown alone on a re-run: `Spare.grown`)
ALL_CAPACITIES = ROW | RUN | NEAR


def overflow_bits(flag: jnp.ndarray) -> jnp.ndarray:
    """int32 mask of the capacities that ran out (ROW | RUN | NEAR); a bool flag (jax-md's, the border map's) does
    not say which, so True counts as all of them."""
    flag = jnp.asarray(flag)
    if flag.dtype == jnp.bool_:
        return jnp.where(flag, ALL_CAPACITIES, 0).astype(jnp.int32)
    return flag.astype(jnp.int32)


@dataclass(frozen=True)
class Spare:
    """Slots added to each capacity of a table beyond capacity_multiplier x its densest (negative: fewer; host
    side): `row` to the row width, `run` to a cell or strip run, `near` to the near rows."""

    row: int = 0
    run: int = 0
    near: int = 0

    @classmethod
    def of(cls, extra: int | Spare) -> Spare:
        """An int adds the same slots to every capacity."""
        return extra if isinstance(extra, Spare) else cls(row=int(extra), run=int(extra), near=int(extra))

    def grown(self, overflow: int, table) -> Spare:
        """The slots after `table` ran out of the capacities in `overflow` (bits): each of those grows by a quarter
        of its size at least 4, the others stay (the one growth rule of every re-run on overflow)."""
        sizes = capacities(table)  # a table without runs or near rows grows those by its row width
        bits = {"row": ROW, "run": RUN, "near": NEAR}
        return Spare(**{k: getattr(self, k) + (max(4, sizes.get(k, sizes["row"]) // 4) if int(overflow) & b else 0)
                        for k, b in bits.items()})

    def most(self) -> int:
        """The largest of the three: what a table with one spare count for every capacity gets."""
        return max(self.row, self.run, self.near)


def capacities(table) -> dict[str, int]:
    """Slots of a table's rows, and where it has them of its cell or strip runs and near rows (host side): what a
    run reports after re-allocations."""
    out = {"row": int(table.idx.shape[-1])}
    if getattr(table, "cell_capacity", None) is not None:
        out["run"] = int(table.cell_capacity)
    if getattr(table, "near", None) is not None:
        out["near"] = int(table.near.shape[-1])
    return out


@dataclass(frozen=True)
class NeighborTable:
    """A dense neighbour table built at `reference_position` (mpsjax's `strips` and `cells` backends; fields as
    jax-md's).

    `cell_capacity` (particles per search cell, or per column strip) is static: it fixes the shapes of the next
    rebuild.
    """

    idx: jnp.ndarray  # (N, K) int32, padded with N
    reference_position: jnp.ndarray  # (N, d) positions the table was built at (search-box coordinates)
    did_buffer_overflow: jnp.ndarray  # int32 bits: ROW, RUN (a cell or strip past cell_capacity), NEAR ran out
    cell_capacity: int
    near: jnp.ndarray | None = None  # (N, Kn) the slots of idx within near_cutoff + skin at the build, or None

    def set(self, **changes) -> NeighborTable:
        return dataclasses.replace(self, **changes)


jax.tree_util.register_dataclass(NeighborTable, data_fields=["idx", "reference_position", "did_buffer_overflow",
                                                             "near"], meta_fields=["cell_capacity"])


def _squared_distances(queries: jnp.ndarray, points: jnp.ndarray, cand: jnp.ndarray) -> jnp.ndarray:
    """|points[cand] - query|^2 for (Q, C) candidate indices into points (index len(points) reads the origin)."""
    d2 = None
    for a in range(queries.shape[1]):
        xa = jnp.concatenate([points[:, a], jnp.zeros(1, points.dtype)])[cand] - queries[:, a, None]
        d2 = xa * xa if d2 is None else d2 + xa * xa
    return d2


def near_rows(x: jnp.ndarray, idx: jnp.ndarray, radius: float, width: int):
    """The slots of table `idx` closer than `radius` at positions x, packed in order into `width` slots (jittable);
    returns (near, overflow bit NEAR). Valid as long as the table is: moves below skin/2 keep every pair that comes
    within radius - skin inside it."""
    n = x.shape[0]
    keep = (idx < n) & (_squared_distances(x, x, idx) < radius * radius)
    (near,), total = compact_rows(keep, width, idx, fill=(n,))
    return near, jnp.where(total > width, NEAR, 0).astype(jnp.int32)


@dataclass(frozen=True)
class CellGrid:
    """Static search grid: cells of side >= cutoff + skin over the box, so candidates lie in the 3^d cells around."""

    shape: tuple[int, ...]
    side: float

    @classmethod
    def over(cls, box: np.ndarray, radius: float) -> CellGrid:
        shape = tuple(max(1, int(np.floor(b / radius))) for b in np.asarray(box))
        side = float(max(np.asarray(box)[k] / shape[k] for k in range(len(shape))))
        return cls(shape=shape, side=side)

    @property
    def shifts(self) -> np.ndarray:
        """(3^d, d) neighbouring-cell offsets (a property, so the grid hashes: a static argument of jit)."""
        return np.array(list(itertools.product((-1, 0, 1), repeat=len(self.shape))), dtype=np.int32)

    def cells(self, x: jnp.ndarray) -> jnp.ndarray:
        """(N, d) integer cell of every position (clipped into the grid)."""
        hi = jnp.asarray(self.shape, jnp.int32) - 1
        return jnp.clip(jnp.floor(x / self.side).astype(jnp.int32), 0, hi)


@dataclass(frozen=True)
class StripGrid:
    """Static search grid of strips: columns of side >= radius/2 across every axis but the last, each cut along
    the last axis into slices of radius/8. Sorted by (column, slice), the particles of one column between two
    heights are one contiguous run, so a particle's candidates are 5^(d-1) runs, one per column around it, each
    spanning [y - radius, y + radius] to the slice: about 0.6 of the area of the 3^d cells of side radius."""

    columns: tuple[int, ...]  # column counts along the first d - 1 axes
    side: float  # column side
    slices: int  # slices of each column along the last axis
    height: float  # slice height

    @classmethod
    def over(cls, box: np.ndarray, radius: float) -> StripGrid:
        box = np.asarray(box, np.float64)
        columns = tuple(max(1, int(np.floor(2.0 * b / radius))) for b in box[:-1])
        side = float(max(box[a] / columns[a] for a in range(len(columns))))
        height = radius / 8.0
        return cls(columns=columns, side=side, slices=max(1, int(np.ceil(box[-1] / height))), height=height)

    @property
    def shifts(self) -> np.ndarray:
        """(5^(d-1), d-1) neighbouring-column offsets (a property, so the grid hashes: a static argument of jit)."""
        shifts = np.array(list(itertools.product(range(-2, 3), repeat=len(self.columns))), dtype=np.int32)
        return shifts.reshape(len(shifts), len(self.columns))

    def keys(self, x: jnp.ndarray, eligible: jnp.ndarray | None = None) -> jnp.ndarray:
        """(N,) sort key of every position: its flat column, then its slice (both clipped into the grid); points
        outside `eligible` get the key after the last, so they sort to the end and lie in no run."""
        keys = self._column(self._coords(x)) * self.slices + self._slice(x[:, -1])
        return keys if eligible is None else jnp.where(eligible, keys, self.n_keys)

    @property
    def n_keys(self) -> int:
        return math.prod(self.columns) * self.slices

    def runs(self, queries: jnp.ndarray, first: jnp.ndarray, radius: float):
        """(Q, S) start and stop, into the sorted order, of the run of every column around each query; `first`
        (n_keys + 1,) is the sorted position of each key's first particle (`first_of_keys`)."""
        c = self._coords(queries)[:, None, :] + jnp.asarray(self.shifts)[None]
        inside = jnp.all((c >= 0) & (c < jnp.asarray(self.columns, jnp.int32)), axis=-1)
        base = self._column(c) * self.slices
        y = queries[:, -1, None]
        start = first[base + self._slice(y - radius)]
        stop = first[base + self._slice(y + radius) + 1]
        return start, jnp.where(inside, stop, start)

    def first_of_keys(self, keys: jnp.ndarray) -> jnp.ndarray:
        """Sorted position of the first particle of every key, and the particle count at the end."""
        count = jnp.zeros(self.n_keys, jnp.int32).at[keys].add(1, mode="drop")
        return jnp.concatenate([jnp.zeros(1, jnp.int32), jnp.cumsum(count, dtype=jnp.int32)])

    def _coords(self, x):
        return jnp.clip(jnp.floor(x[:, :-1] / self.side).astype(jnp.int32), 0,
                        jnp.asarray(self.columns, jnp.int32) - 1)

    def _column(self, c):
        return jnp.ravel_multi_index(tuple(jnp.moveaxis(c, -1, 0)), self.columns, mode="clip")

    def _slice(self, y):
        return jnp.clip(jnp.floor(y / self.height).astype(jnp.int32), 0, self.slices - 1)


def _strip_counts(grid: StripGrid, x: np.ndarray, radius: float, queries: np.ndarray | None = None) -> int:
    """Largest run of one column around any query (default: every point): the strip capacity a table needs."""
    x = jnp.asarray(x)
    return int(_longest_run(grid, x, x if queries is None else jnp.asarray(queries), radius))


@functools.partial(jax.jit, static_argnames=("grid", "radius"))
def _longest_run(grid: StripGrid, x: jnp.ndarray, queries: jnp.ndarray, radius: float) -> jnp.ndarray:
    # one program, cached by shape: op by op the count compiled some 15 small programs at every allocate
    start, stop = grid.runs(queries, grid.first_of_keys(grid.keys(x)), radius)
    return jnp.max(stop - start, initial=0)


def build_strip_table(grid: StripGrid, x: jnp.ndarray, radius: float, capacity: int, width: int):
    """Neighbour rows within `radius` (self excluded) from column strips; returns (idx, overflow bits), jittable.

    Particles are sorted by (column, slice); every particle reads `capacity` slots of each of the 5^(d-1) runs
    around it, keeps the candidates closer than `radius` and packs them in order into `width` slots
    (`compact_rows`). Overflow: RUN for a run longer than `capacity`, ROW for a row with more than `width` pairs.
    """
    return build_strip_pairs(grid, x, x, radius, capacity, width, self_index=jnp.arange(x.shape[0], dtype=jnp.int32))


def build_strip_pairs(grid: StripGrid, queries: jnp.ndarray, points: jnp.ndarray, radius: float, capacity: int,
                      width: int, eligible: jnp.ndarray | None = None, self_index: jnp.ndarray | None = None,
                      query_mask: jnp.ndarray | None = None):
    """Rows of `points` indices within `radius` of each query from column strips (the general form of
    `build_strip_table`, as `build_pairs` is of the cell table), jittable; arguments as for `build_pairs`.

    Points outside `eligible` are sorted after every run, so they are never read; the run-length overflow only
    counts the runs of queries inside `query_mask`, whose rows stay empty otherwise. Rows are padded with M."""
    if jnp.ndim(radius) != 0:
        raise ValueError("build_strip_pairs: the strips need one radius for every query (a scalar)")
    n, m = queries.shape[0], points.shape[0]
    keys = grid.keys(points, eligible)
    order = jnp.argsort(keys).astype(jnp.int32)
    start, stop = grid.runs(queries, grid.first_of_keys(keys), radius)
    if query_mask is not None:
        stop = jnp.where(query_mask[:, None], stop, start)
    pos = start[:, :, None] + jnp.arange(capacity, dtype=jnp.int32)[None, None]
    cand = jnp.where(pos < stop[:, :, None], order[jnp.clip(pos, 0, m - 1)], m).reshape(n, -1)
    keep = (cand < m) & (_squared_distances(queries, points, cand) < radius * radius)
    if self_index is not None:
        keep = keep & (cand != self_index[:, None])
    (idx,), total = compact_rows(keep, width, cand, fill=(m,))
    return idx, _bits(total > width, jnp.max(stop - start) > capacity)


def _bits(row: jnp.ndarray, run: jnp.ndarray) -> jnp.ndarray:
    return jnp.where(row, ROW, 0).astype(jnp.int32) | jnp.where(run, RUN, 0).astype(jnp.int32)


def row_counts(keep: jnp.ndarray, block: int = 8) -> jnp.ndarray:
    """Running count of True along each row of an (N, M) mask, int32, by two small matrix products.

    XLA's CPU cumsum over a row is a reduce-window of the whole row (O(M^2) adds per row: 120 candidates are a
    large part of a table build); here the running count inside blocks of `block` entries is one product with a
    (block, block) triangle of ones and the blocks' offsets one with an (M/block)^2 one, exact in float32 for
    M < 2^24."""
    n, m = keep.shape
    nb = -(-m // block)
    k = jnp.pad(keep, ((0, 0), (0, nb * block - m))).astype(jnp.float32).reshape(n, nb, block)
    exact = jax.lax.Precision.HIGHEST  # no reduced-precision products (TF32 on a GPU)
    inner = jnp.einsum("nij,jk->nik", k, jnp.triu(jnp.ones((block, block), jnp.float32)), precision=exact)
    offset = jnp.dot(inner[:, :, -1], jnp.triu(jnp.ones((nb, nb), jnp.float32), 1), precision=exact)
    return (inner + offset[:, :, None]).reshape(n, nb * block)[:, :m].astype(jnp.int32)


def compact_rows(keep: jnp.ndarray, width: int, *arrays: jnp.ndarray, fill=None):
    """Pack the kept entries of every row of (N, M) arrays, in order, into `width` slots (jittable).

    Returns (packed arrays, largest kept count); rows with more than `width` kept entries lose the rest, so the
    caller flags overflow when the count exceeds `width`. The running count of kept entries (`row_counts`) gives
    each kept entry its slot, and one scatter per array writes it there (entries past `width` and the dropped ones fall
    outside and are discarded). On the CPU this beats the binary search over the running count that it replaced
    (a gather per halving): the 5 mm dam break's cell table 26.8 -> 16.4 ms, its near rows 8.0 -> 4.6 ms
    (`benchmarks/stage_breakdown.py`).
    """
    n, m = keep.shape
    count = row_counts(keep)
    col = jnp.where(keep, count - 1, width)  # column `width` is outside the packed rows: dropped
    rows = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[:, None], (n, m))
    fill = (0,) * len(arrays) if fill is None else fill
    packed = tuple(jnp.full((n, width), f, a.dtype).at[rows, col].set(a, mode="drop")
                   for a, f in zip(arrays, fill, strict=True))
    return packed, jnp.max(count[:, -1])


def _cell_counts(grid: CellGrid, x: np.ndarray) -> int:
    c = np.clip(np.floor(np.asarray(x) / grid.side).astype(np.int64), 0, np.asarray(grid.shape) - 1)
    flat = np.ravel_multi_index(tuple(c.T), grid.shape)
    return int(np.bincount(flat, minlength=int(np.prod(grid.shape))).max())


def densest_count(grid: CellGrid | StripGrid, points: np.ndarray, radius: float,
                  queries: np.ndarray | None = None) -> int:
    """Particles of the densest cell, or of the longest strip a query (default: every point) reads: the per-cell
    or per-strip capacity a table at `points` needs (host side)."""
    if isinstance(grid, StripGrid):
        return _strip_counts(grid, points, radius, queries)
    return _cell_counts(grid, points)


def build_table(grid: CellGrid | StripGrid, x: jnp.ndarray, radius: float, cell_capacity: int, width: int):
    """Neighbour rows within `radius` (self excluded) by a sorted cell list; returns (idx, overflow bits ROW | RUN),
    jittable.

    Particles are sorted by cell; every particle reads the 3^d cells around its own (`cell_capacity` slots each),
    keeps the candidates closer than `radius`, and the kept ones are packed in order into `width` slots
    (`compact_rows`: a scatter at their running count). A `StripGrid` reads column strips instead
    (`build_strip_table`; `cell_capacity` is then the slots of each strip): `build_pairs` dispatches on the grid.
    """
    return build_pairs(grid, x, x, radius, cell_capacity, width, self_index=jnp.arange(x.shape[0], dtype=jnp.int32))


def build_pairs(grid: CellGrid | StripGrid, queries: jnp.ndarray, points: jnp.ndarray, radius: float | jnp.ndarray,
                cell_capacity: int, width: int, eligible: jnp.ndarray | None = None,
                self_index: jnp.ndarray | None = None, query_mask: jnp.ndarray | None = None):
    """Rows of `points` indices within `radius` of each query (the general form of `build_table`), jittable.

    `eligible` (M,) bool leaves points out (they are not even binned, so they cannot fill a cell); `self_index`
    (Q,) is the point index of each query, excluded from its own row; rows of queries outside `query_mask` stay
    empty. Rows are padded with M = len(points). A `StripGrid` reads column strips (`build_strip_pairs`, a
    scalar radius); `cell_capacity` is then the slots of each strip.
    """
    if isinstance(grid, StripGrid):
        return build_strip_pairs(grid, queries, points, radius, cell_capacity, width, eligible, self_index,
                                 query_mask)
    n, d = queries.shape
    m = points.shape[0]
    n_cells = int(np.prod(grid.shape))
    flat = jnp.ravel_multi_index(tuple(grid.cells(points).T), grid.shape, mode="clip")
    if eligible is not None:
        flat = jnp.where(eligible, flat, n_cells)  # a bucket after every real cell: never read
    order = jnp.argsort(flat).astype(jnp.int32)
    sorted_cells = flat[order]
    ids = jnp.arange(n_cells, dtype=flat.dtype)
    start = jnp.searchsorted(sorted_cells, ids, side="left").astype(jnp.int32)
    stop = jnp.searchsorted(sorted_cells, ids, side="right").astype(jnp.int32)
    slot = start[:, None] + jnp.arange(cell_capacity, dtype=jnp.int32)[None]
    table = jnp.where(slot < stop[:, None], order[jnp.clip(slot, 0, m - 1)], m)
    table = jnp.concatenate([table, jnp.full((1, cell_capacity), m, jnp.int32)])  # row n_cells: empty
    c = grid.cells(queries)
    around = c[:, None, :] + jnp.asarray(grid.shifts)[None]
    inside = jnp.all((around >= 0) & (around < jnp.asarray(grid.shape, jnp.int32)), axis=-1)
    around_flat = jnp.ravel_multi_index(tuple(jnp.moveaxis(around, -1, 0)), grid.shape, mode="clip")
    cand = table[jnp.where(inside, around_flat, n_cells)].reshape(n, -1)
    d2 = _squared_distances(queries, points, cand)
    r2 = jnp.asarray(radius) ** 2
    keep = (d2 < (r2[:, None] if r2.ndim == 1 else r2)) & (cand < m)
    if self_index is not None:
        keep = keep & (cand != self_index[:, None])
    if query_mask is not None:
        keep = keep & query_mask[:, None]
    (idx,), total = compact_rows(keep, width, cand, fill=(m,))
    return idx, _bits(total > width, jnp.max(stop - start) > cell_capacity)


# the allocate's builds, compiled once per grid, shape and capacities (the grids hash: static arguments)
_build_table_jit = jax.jit(build_table, static_argnums=(0, 2, 3, 4))
_near_rows_jit = jax.jit(near_rows, static_argnums=(2, 3))


def moved_past_half_skin(x: jnp.ndarray, reference: jnp.ndarray, skin: float) -> jnp.ndarray:
    """True when some particle moved skin/2 or more since `reference` (or a position is not finite): a table built
    with radius cutoff + skin is then no longer sure to hold every pair closer than cutoff."""
    moved = jnp.max(jnp.sum((x - reference) ** 2, axis=1))
    return ~(moved < (0.5 * skin) ** 2)


@dataclass(frozen=True)
class NeighborSearch:
    """Host-side factory of dense neighbour tables over the (shifted) tank box, by one of three backends.

    `allocate` runs on the host and sizes the table; `update` is jittable and sets an overflow flag instead of
    dropping pairs, which the driver checks after every scan chunk. Backend `strips` (default) reads column strips
    (`build_strip_table`), `cells` mpsjax's sorted cell list (`build_table`), `jax-md` jax-md's
    `partition.neighbor_list` (Dense). All rebuild when a particle has moved more than skin/2 since the last build
    and give the same neighbour sets (tested); at 8 904 particles a rebuild took 17 ms with `cells` against 46 ms
    with jax-md (2026-12-13), and `strips` 15.2 / 14.5 ms against 21.0 / 18.5 ms with `cells` (2026-12-18,
    `benchmarks/stage_breakdown.py`, alternating runs).
    """

    origin: np.ndarray  # lower corner of the search box in physical coordinates
    box: np.ndarray  # box side lengths
    cutoff: float  # largest operator radius
    skin: float  # extra radius; the table stays valid while every particle moved less than skin/2
    capacity_multiplier: float
    fn: object  # jax-md NeighborListFns (backend jax-md) or None
    grid: CellGrid | StripGrid | None = None  # backends cells and strips
    near_cutoff: float | None = None  # cells / strips: also keep the sub-table of pairs within this + skin

    @classmethod
    def create(
        cls, lower: np.ndarray, upper: np.ndarray, cutoff: float, skin: float, capacity_multiplier: float,
        backend: str = "cells", near_cutoff: float | None = None,
    ) -> NeighborSearch:
        margin = cutoff + skin
        origin = np.asarray(lower, np.float64) - margin
        box = np.asarray(upper, np.float64) - origin + margin
        if backend in ("cells", "strips"):
            grid = (CellGrid if backend == "cells" else StripGrid).over(box, cutoff + skin)
            return cls(origin=origin, box=box, cutoff=cutoff, skin=skin, capacity_multiplier=capacity_multiplier,
                       fn=None, grid=grid,
                       near_cutoff=near_cutoff if near_cutoff is not None and near_cutoff < cutoff else None)
        from jax_md import partition, space  # imported here: `import jax_md` takes some 7 s (jax_md.rigid_body)

        displacement, _ = space.free()
        fn = partition.neighbor_list(
            displacement,
            jnp.asarray(box),
            cutoff,
            dr_threshold=skin,
            capacity_multiplier=capacity_multiplier,
            format=partition.Dense,
        )
        return cls(origin=origin, box=box, cutoff=cutoff, skin=skin, capacity_multiplier=capacity_multiplier, fn=fn)

    def allocate(self, position: jnp.ndarray, extra_capacity: int | Spare = 0):
        """Build a first table on the host, each capacity sized capacity_multiplier x its densest (+ its spare slots,
        `Spare`; an int adds the same to all)."""
        x = position - jnp.asarray(self.origin, position.dtype)
        spare = Spare.of(extra_capacity)
        if self.grid is None:
            return self.fn.allocate(x, extra_capacity=spare.most())
        radius = self.cutoff + self.skin
        densest = densest_count(self.grid, np.asarray(x), radius)
        cell_cap = max(1, int(np.ceil(densest * self.capacity_multiplier)) + max(0, spare.run))

        def build(width: int):  # jitted: op by op, the build compiles some 140 small programs (8 s at 8 904)
            return _build_table_jit(self.grid, x, radius, cell_cap, width)

        def sized(probe: jnp.ndarray, most: int, extra: int) -> int:  # slots for the densest row of a roomy probe
            densest = int(np.max(np.sum(np.asarray(probe) < x.shape[0], axis=1)))
            return max(1, min(most, int(densest * self.capacity_multiplier) + extra))

        idx, overflow = build(sized(build(cell_cap * len(self.grid.shifts))[0], x.shape[0] - 1, spare.row))
        near = None
        if self.near_cutoff is not None:
            r_near = self.near_cutoff + self.skin

            def pack(width: int):
                return _near_rows_jit(x, idx, r_near, width)

            near, short = pack(sized(pack(idx.shape[1])[0], idx.shape[1], spare.near))
            overflow = overflow | short
        return NeighborTable(idx=idx, reference_position=x, did_buffer_overflow=overflow, cell_capacity=cell_cap,
                             near=near)

    def pairs(self, position: jnp.ndarray, nbrs) -> Pairs:
        """Pair geometry of the table at `position`."""
        return pair_geometry(position, nbrs.idx)

    def near_pairs(self, position: jnp.ndarray, nbrs) -> Pairs | None:
        """Pair geometry of the near sub-table (pairs within near_cutoff), None where the table has none."""
        near = getattr(nbrs, "near", None)
        return None if near is None else pair_geometry(position, near)

    def update(self, position: jnp.ndarray, nbrs):
        """Keep the table while every particle moved less than skin/2 since it was built, else rebuild (jittable)."""
        x = position - jnp.asarray(self.origin, position.dtype)
        if self.grid is None:
            return nbrs.update(x)
        radius = self.cutoff + self.skin

        def rebuild(nb):
            idx, overflow = build_table(self.grid, x, radius, nb.cell_capacity, nb.idx.shape[1])
            near = nb.near
            if near is not None:
                near, short = near_rows(x, idx, self.near_cutoff + self.skin, near.shape[1])
                overflow = overflow | short
            return nb.set(idx=idx, reference_position=x, did_buffer_overflow=nb.did_buffer_overflow | overflow,
                          near=near)

        return jax.lax.cond(moved_past_half_skin(x, nbrs.reference_position, self.skin), rebuild, lambda nb: nb,
                            nbrs)

    def rebuild(self, position: jnp.ndarray, nbrs: partition.NeighborList) -> partition.NeighborList:
        """Rebuild the table at `position` unconditionally, keeping its capacities (jittable)."""
        forced = nbrs.set(reference_position=jnp.full_like(nbrs.reference_position, jnp.inf))
        return self.update(position, forced)

    def update_batch(self, position: jnp.ndarray, nbrs: partition.NeighborList,
                     active: jnp.ndarray) -> partition.NeighborList:
        """Update a batch of tables (leading axis), each member deciding for itself as `update` does.

        A `lax.map` over members, not a `vmap`: under `vmap` jax-md's `cond` becomes a select that rebuilds
        every table at every step. Inactive members (frozen by the caller) are not rebuilt.
        """
        def one(args):
            x, nb, act = args
            return jax.lax.cond(act, lambda n: self.update(x, n), lambda n: n, nb)

        return jax.lax.map(one, (position, nbrs, active))
