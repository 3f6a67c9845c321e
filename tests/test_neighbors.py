"""Neighbour tables: the `cells` backend finds the same pairs as jax-md, reuses its table and flags overflow."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mpsjax  # noqa: F401
from mpsjax.config import load_config
from mpsjax.model import build_model

MINI = {"case": "mini", "particle_spacing": 0.01, "reference_height": 0.24, "tank": {"length": 0.4, "height": 0.4},
        "fluid": {"blocks": [[0, 0, 0.12, 0.24]]}, "probes": {"pressure": []}}


def _rows(idx, n):
    idx = np.asarray(idx)
    return [set(r[r < n].tolist()) for r in idx]


@pytest.fixture(scope="module")
def models():
    cells, state, _ = build_model(load_config(MINI, ["neighbors.backend=cells"]))
    jaxmd, _, _ = build_model(load_config(MINI, ["neighbors.backend=jax-md"]))
    return cells, jaxmd, state


@pytest.fixture(scope="module")
def strips():
    model, _, _ = build_model(load_config(MINI, ["neighbors.backend=strips"]))
    return model


def _scrambled(model, state, amount):
    fluid = jnp.asarray(model.kind == 0)[:, None]
    noise = jax.random.uniform(jax.random.PRNGKey(3), state.position.shape, minval=-amount, maxval=amount)
    return state.position + jnp.where(fluid, noise, 0.0)


@pytest.mark.parametrize("amount", [0.0, 0.4])
def test_cells_backend_finds_the_same_pairs_as_jax_md(models, amount):
    cells, jaxmd, state = models
    x = _scrambled(cells, state, amount * cells.l0)
    a = cells.search.allocate(x)
    b = jaxmd.search.allocate(x)
    n = x.shape[0]
    assert not bool(a.did_buffer_overflow)
    assert _rows(a.idx, n) == _rows(b.idx, n)
    # every pair closer than the search radius, and no other, by brute force
    d = np.linalg.norm(np.asarray(x)[:, None] - np.asarray(x)[None], axis=-1)
    radius = cells.search.cutoff + cells.search.skin
    want = [set(np.nonzero((row < radius) & (np.arange(n) != i))[0].tolist()) for i, row in enumerate(d)]
    assert _rows(a.idx, n) == want


@pytest.mark.parametrize("amount", [0.0, 0.4])
def test_strips_backend_finds_every_pair_within_the_radius_and_no_other(models, strips, amount):
    """Column strips give the cell list's rows as sets, near sub-table included, and the brute-force pairs."""
    cells, _, state = models
    x = _scrambled(cells, state, amount * cells.l0)
    a, b = cells.search.allocate(x), strips.search.allocate(x)
    n = x.shape[0]
    assert not bool(b.did_buffer_overflow)
    assert len(strips.search.grid.shifts) == 5  # 2D: five columns of side >= radius/2 around each particle
    assert _rows(b.idx, n) == _rows(a.idx, n) and _rows(b.near, n) == _rows(a.near, n)
    d = np.linalg.norm(np.asarray(x)[:, None] - np.asarray(x)[None], axis=-1)
    radius = strips.search.cutoff + strips.search.skin
    assert _rows(b.idx, n) == [set(np.nonzero((row < radius) & (np.arange(n) != i))[0].tolist())
                               for i, row in enumerate(d)]
    moved = _scrambled(cells, state, (amount + 0.1) * cells.l0)  # a rebuild in the jitted update, same shapes
    rebuilt = jax.jit(strips.search.rebuild)(moved, b)
    assert not bool(rebuilt.did_buffer_overflow)
    assert _rows(rebuilt.idx, n) == _rows(cells.search.allocate(moved).idx, n)


def test_strips_backend_flags_a_full_strip_or_a_full_row(models, strips):
    from mpsjax.neighbors import NEAR, ROW, RUN, Spare, _strip_counts, build_strip_table

    _, _, state = models
    search = strips.search
    n = state.position.shape[0]
    roomy = search.allocate(state.position)
    exact = dataclasses.replace(search, capacity_multiplier=1.0)
    assert not bool(exact.allocate(state.position).did_buffer_overflow)
    assert bool(exact.allocate(state.position, extra_capacity=-1).did_buffer_overflow)  # a strip or row one short
    assert int(exact.allocate(state.position, Spare(row=-1)).did_buffer_overflow) == ROW  # the row alone
    assert int(exact.allocate(state.position, Spare(near=-1)).did_buffer_overflow) == NEAR
    fluid = np.nonzero(strips.kind == 0)[0]
    column = state.position.at[fluid[:60], 0].set(0.05)  # 60 particles crowded into one column
    assert bool(search.rebuild(column, roomy).did_buffer_overflow)
    assert not bool(search.rebuild(state.position, roomy).did_buffer_overflow)
    # the strip check alone: rows as wide as they can be, strips of exactly the longest run, then one short
    x = state.position - jnp.asarray(search.origin)
    radius = search.cutoff + search.skin
    longest = _strip_counts(search.grid, x, radius)
    assert not bool(build_strip_table(search.grid, x, radius, longest, n - 1)[1])
    assert int(build_strip_table(search.grid, x, radius, longest - 1, n - 1)[1]) == RUN


def test_strip_pairs_of_other_points_leave_out_ineligible_points_and_masked_queries(models, strips):
    from mpsjax.neighbors import _strip_counts, build_strip_pairs

    _, _, state = models
    search = strips.search
    x = np.asarray(state.position - jnp.asarray(search.origin))
    rng = np.random.default_rng(5)
    queries = x[rng.choice(len(x), 40, replace=False)] + rng.uniform(-0.004, 0.004, (40, 2))
    eligible = rng.random(len(x)) < 0.7
    mask = np.arange(40) % 3 != 0
    radius = search.cutoff + search.skin
    cap = _strip_counts(search.grid, x[eligible], radius, queries[mask])
    idx, over = build_strip_pairs(search.grid, jnp.asarray(queries), jnp.asarray(x), radius, cap, len(x),
                                  eligible=jnp.asarray(eligible), query_mask=jnp.asarray(mask))
    assert not bool(over)
    d = np.linalg.norm(queries[:, None] - x[None], axis=-1)
    want = [set(np.nonzero((row < radius) & eligible)[0].tolist()) if mask[q] else set() for q, row in enumerate(d)]
    assert _rows(idx, len(x)) == want and sum(map(len, want)) > 400
    assert bool(build_strip_pairs(search.grid, jnp.asarray(queries), jnp.asarray(x), radius, cap - 1, len(x),
                                  eligible=jnp.asarray(eligible), query_mask=jnp.asarray(mask))[1])
    with pytest.raises(ValueError, match="scalar"):
        build_strip_pairs(search.grid, jnp.asarray(queries), jnp.asarray(x), jnp.full(40, radius), cap, len(x))


def test_table_is_kept_for_small_moves_and_rebuilt_for_large_ones(models):
    cells, _, state = models
    search = cells.search
    nb = search.allocate(state.position)
    update = jax.jit(search.update)
    small = state.position.at[0, 0].add(0.4 * search.skin)  # < skin/2: keep
    kept = update(small, nb)
    assert np.array_equal(np.asarray(kept.reference_position), np.asarray(nb.reference_position))
    large = _scrambled(cells, state, 0.4 * cells.l0).at[0, 0].add(0.6 * search.skin)
    rebuilt = update(large, nb)
    assert not np.array_equal(np.asarray(rebuilt.reference_position), np.asarray(nb.reference_position))
    n = state.position.shape[0]
    assert _rows(rebuilt.idx, n) == _rows(search.allocate(large).idx, n)
    assert not bool(rebuilt.did_buffer_overflow)


def test_overflow_is_flagged_for_a_full_row_or_a_full_cell(models):
    from mpsjax.neighbors import ROW, RUN, Spare

    cells, _, state = models
    search = cells.search
    roomy = search.allocate(state.position)
    n = state.position.shape[0]
    densest = int(jnp.max(jnp.sum(roomy.idx < n, axis=1)))
    exact = dataclasses.replace(search, capacity_multiplier=1.0)
    assert exact.allocate(state.position).idx.shape[1] == densest
    assert not bool(exact.rebuild(state.position, exact.allocate(state.position)).did_buffer_overflow)
    tight = exact.allocate(state.position, extra_capacity=Spare(row=-1))  # one slot short of the densest row
    assert int(tight.did_buffer_overflow) == ROW  # which capacity ran out, so that a re-run grows that one alone
    assert int(exact.rebuild(state.position, tight).did_buffer_overflow) == ROW
    fluid = np.nonzero(cells.kind == 0)[0]
    crowded = state.position.at[fluid[:200]].set(jnp.asarray([0.05, 0.05]) + 1e-4 * jnp.arange(200)[:, None])
    assert int(search.rebuild(crowded, roomy).did_buffer_overflow) & RUN


def test_compact_rows_packs_kept_entries_in_order_and_reports_the_largest_count():
    from mpsjax.neighbors import compact_rows

    rng = np.random.default_rng(0)
    keep = rng.random((50, 23)) < 0.3
    values = rng.normal(size=(50, 23))
    ids = np.tile(np.arange(23), (50, 1))
    width = 9
    (v, i), most = compact_rows(jnp.asarray(keep), width, jnp.asarray(values), jnp.asarray(ids), fill=(0.0, -1))
    assert int(most) == keep.sum(axis=1).max() > width  # some rows overflow, and the count says so
    for r in range(50):
        want = ids[r][keep[r]][:width]
        got = np.asarray(i[r])
        assert np.array_equal(got[: len(want)], want) and np.all(got[len(want):] == -1)
        assert np.allclose(np.asarray(v[r])[: len(want)], values[r][keep[r]][:width])



@pytest.mark.parametrize(("m", "block"), [(1, 8), (7, 8), (8, 8), (23, 8), (120, 8), (121, 8), (300, 16)])
def test_row_counts_are_the_running_count_of_every_row(m, block):
    """The blocked-product running count equals numpy's cumsum, for widths on and off the block size, under jit."""
    from mpsjax.neighbors import row_counts

    keep = np.random.default_rng(m).random((37, m)) < 0.6
    got = np.asarray(jax.jit(row_counts, static_argnums=1)(jnp.asarray(keep), block))
    assert got.dtype == np.int32 and np.array_equal(got, np.cumsum(keep, axis=1))


@pytest.mark.parametrize("amount", [0.0, 0.4])
def test_near_table_holds_exactly_the_short_range_pairs_at_the_build(models, amount):
    """The near sub-table is the pairs closer than near_cutoff + skin at the build positions, in table order."""
    cells, _, state = models
    search = cells.search
    assert search.near_cutoff is not None and search.near_cutoff < search.cutoff
    x = _scrambled(cells, state, amount * cells.l0)
    nb = search.allocate(x)
    n = x.shape[0]
    assert not bool(nb.did_buffer_overflow) and nb.near.shape[1] < nb.idx.shape[1]
    d = np.linalg.norm(np.asarray(x)[:, None] - np.asarray(x)[None], axis=-1)
    radius = search.near_cutoff + search.skin
    idx, near = np.asarray(nb.idx), np.asarray(nb.near)
    for i in range(n):
        row = idx[i][idx[i] < n]
        want = row[d[i, row] < radius]
        assert np.array_equal(near[i][: len(want)], want) and np.all(near[i][len(want):] == n)


def test_near_table_follows_the_table_and_keeps_every_close_pair_until_the_rebuild(models):
    cells, _, state = models
    search = cells.search
    nb = search.allocate(state.position)
    update = jax.jit(search.update)
    n = state.position.shape[0]
    x = np.asarray(state.position)
    fluid = np.asarray(cells.kind == 0)
    rng = np.random.default_rng(1)
    for k in range(6):  # moves just under skin/2 each, so the table is kept or rebuilt in turn
        step = rng.uniform(-1, 1, x.shape) * (0.49 * search.skin / np.sqrt(2))
        x = x + np.where(fluid[:, None], step, 0.0)
        nb = update(jnp.asarray(x), nb)
        assert not bool(nb.did_buffer_overflow)
        d = np.linalg.norm(x[:, None] - x[None], axis=-1)
        near = _rows(nb.near, n)
        close = [set(np.nonzero((row < search.near_cutoff) & (np.arange(n) != i))[0].tolist())
                 for i, row in enumerate(d)]
        assert all(c <= s for c, s in zip(close, near, strict=True)), f"a close pair is missing after move {k}"
        assert all(s <= t for s, t in zip(near, _rows(nb.idx, n), strict=True))


def test_overflow_of_the_near_table_is_flagged(models):
    from mpsjax.neighbors import NEAR

    cells, _, state = models
    search = cells.search
    nb = search.allocate(state.position)
    n = state.position.shape[0]
    densest = int(jnp.max(jnp.sum(nb.near < n, axis=1)))
    exact = dataclasses.replace(search, capacity_multiplier=1.0)
    assert exact.allocate(state.position).near.shape[1] == densest
    short = nb.set(near=nb.near[:, : densest - 1])
    assert int(search.rebuild(state.position, short).did_buffer_overflow) == NEAR


@pytest.mark.parametrize("short", ["row", "near"])
def test_a_re_allocation_grows_only_the_capacity_that_ran_out(models, short):
    """A table one slot short in its rows (or its near rows) flags that capacity alone; the growth rule then adds a
    quarter of it (at least 4) there and leaves the other capacities as a first allocation sizes them."""
    from mpsjax.neighbors import NEAR, ROW, Spare
    from mpsjax.simulate import grown_capacity

    cells, _, state = models
    exact = dataclasses.replace(cells.search, capacity_multiplier=1.0)
    fit = exact.allocate(state.position)
    tight = exact.allocate(state.position, Spare(**{short: -1}))
    assert int(tight.did_buffer_overflow) == {"row": ROW, "near": NEAR}[short]
    grown = grown_capacity(0, tight, int(tight.did_buffer_overflow))
    width, near_width = tight.idx.shape[1], tight.near.shape[1]
    assert grown == Spare(**{short: max(4, (width if short == "row" else near_width) // 4)})
    again = exact.allocate(state.position, grown)
    assert not bool(again.did_buffer_overflow) and again.cell_capacity == fit.cell_capacity
    assert again.idx.shape[1] == fit.idx.shape[1] + grown.row
    assert again.near.shape[1] == fit.near.shape[1] + grown.near
    everything = grown_capacity(0, tight)  # a flag that does not say which (jax-md's, the border map's): all grow
    assert min(everything.row, everything.run, everything.near) >= 4


def test_step_with_the_near_table_equals_the_step_without():
    """The short-range operators read the near sub-table; the particles and pressures stay the same to rounding.
    Both runs sweep the V-cycle over K (`multigrid.sweep_table=full`): its near-table sweeps need the near table,
    and a different preconditioner moves the pressure within the PCG tolerance, not to rounding."""
    from mpsjax.simulate import run

    over = ["time.end=0.02", "time.output_every=0.01", "multigrid.sweep_table=full"]
    with_near = run(load_config(MINI, over)).state
    without = run(load_config(MINI, [*over, "neighbors.near_table=false"])).state
    scale = float(jnp.max(without.pressure))
    assert scale > 100.0  # the column is loaded
    np.testing.assert_allclose(np.asarray(with_near.pressure), np.asarray(without.pressure), rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(np.asarray(with_near.position), np.asarray(without.position), rtol=0, atol=1e-12)
    near_sweeps = run(load_config(MINI, over[:2])).state  # the default: near-table sweeps, to the PCG tolerance
    gap = float(jnp.max(jnp.abs(near_sweeps.pressure - without.pressure))) / scale
    print(f"near-table sweeps: max |dp| = {gap:.2e} of the peak")
    assert 1e-12 < gap < 1e-4
