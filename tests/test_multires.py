"""Multiresolution border mapping (issue 5): border PND, triangulation, asymmetric PPE, GMRES, config errors."""

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from repo_scripts import load_script

from mpsjax import ppe
from mpsjax.config import ConfigError, load_config
from mpsjax.geometry import two_resolution_block
from mpsjax.kernel import lattice_constants, weight
from mpsjax.multires import BorderMapping
from mpsjax.operators import number_density

ROOT = Path(__file__).resolve().parents[1]
L0 = 0.01


def _load(name):
    return load_script("experiments", name)


def _block(perturb=0.0, seed=0, length=0.4, height=0.3, border=0.2):
    pos, nf = two_resolution_block(length, height, border, L0, perturb=perturb, seed=seed)
    mapping = BorderMapping.create(pos.min(0) - L0, pos.max(0) + L0, lo=np.array([-np.inf, -np.inf]),
                                   hi=np.array([border, np.inf]), l_fine=L0, n_fine=nf, n_particles=len(pos),
                                   re_max=3.1, skin=0.0, capacity_multiplier=1.3)
    return pos, nf, mapping


def _pnd(pos, mapping, table):
    re = jnp.asarray(2.1 * L0 * mapping.scale)[:, None]
    n = jax.jit(lambda x, t: number_density(mapping.pairs(x, t).weight(re)))(jnp.asarray(pos), table)  # one program
    return np.asarray(n) / lattice_constants(2.1, 1.0).n0


def _regions(pos, nf, length=0.4, height=0.3, border=0.2):
    spacing = np.where(np.arange(len(pos)) < nf, L0, 2 * L0)
    margin = 2.1 * 2 * L0 + 2 * L0
    inner = ((pos[:, 0] > margin) & (pos[:, 0] < length - margin) & (pos[:, 1] > margin)
             & (pos[:, 1] < height - margin))
    near = inner & (np.abs(pos[:, 0] - border) < 2.6 * spacing)
    return inner, near


def test_border_pnd_equals_n0_on_aligned_lattices_and_the_map_is_what_makes_it_so():
    pos, nf, mapping = _block()
    table = mapping.allocate(jnp.asarray(pos))
    assert not bool(table.did_buffer_overflow)
    n = _pnd(pos, mapping, table)
    inner, near = _regions(pos, nf)
    fine = np.arange(len(pos)) < nf
    assert (near & fine).sum() > 20 and (near & ~fine).sum() > 10
    assert np.max(np.abs(n[near] - 1.0)) < 1e-9
    # without simplification the coarse rows would count every fine particle (spurious compression)
    d = np.sqrt(((pos[near & ~fine][:, None] - pos[None]) ** 2).sum(-1))
    plain = np.asarray(weight(jnp.asarray(d), 2.1 * 2 * L0)).sum(1) / lattice_constants(2.1, 1.0).n0
    assert plain.max() > 1.3


def test_border_pnd_on_a_perturbed_lattice_is_within_3_percent_and_no_worse_than_the_interior():
    pos, nf, mapping = _block(perturb=0.02, seed=3)
    table = mapping.allocate(jnp.asarray(pos))
    n = _pnd(pos, mapping, table)
    inner, near = _regions(pos, nf)
    border_err = np.max(np.abs(n[near] - 1.0))
    interior_err = np.max(np.abs(n[inner & ~near] - 1.0))
    assert border_err < 0.03
    assert border_err <= 1.1 * interior_err


def test_with_cover_strays_a_lone_fine_particle_deep_in_the_coarse_side_gets_fictitious_neighbours_and_a_full_pnd():
    # a fine particle 10 fine spacings out of the box, at the centre of a coarse cell (a fine-lattice node), far
    # beyond the band's coarse particles (5.1 fine spacings here): without fictitious particles around it its row
    # lists four coarse particles only, n ~ 0.3 n0, and it is free surface inside the water
    pos, nf, plain = _block(length=0.6)
    mapping = dataclasses.replace(plain, cover_strays=True)
    lone = int(np.argmin(np.sum((pos[:nf] - [0.155, 0.155]) ** 2, axis=1)))
    corner = pos[nf:][np.argmin(np.sum((pos[nf:] - [0.30, 0.16]) ** 2, axis=1))]
    pos = pos.copy()
    pos[lone] = corner + L0  # the centre of the coarse cell
    table = mapping.allocate(jnp.asarray(pos))
    assert not bool(table.did_buffer_overflow)
    n = _pnd(pos, mapping, table)
    assert abs(n[lone] - 1.0) < 0.03, n[lone]
    idx = np.asarray(table.idx[lone])
    assert np.sum(idx >= len(pos)) - np.sum(idx == np.asarray(table.idx).max()) >= 8  # its fictitious neighbours
    # the coarse rows are untouched: they never list fictitious particles, and the lone particle is no representative
    coarse = np.arange(len(pos)) >= nf
    inner, _ = _regions(pos, nf, length=0.6)
    assert np.max(np.abs(n[inner & coarse & (pos[:, 0] > 0.26)] - 1.0)) < 1e-9
    # `multires.cover_strays: false` (the default): fictitious particles within the band only
    assert _pnd(pos, plain, plain.allocate(jnp.asarray(pos)))[lone] < 0.5


def test_fictitious_particles_fill_the_fine_lattice_nodes_across_the_border_once_under_jit_and_eagerly():
    pos, nf, mapping = _block()
    x = jnp.asarray(pos)
    table = mapping.allocate(x)
    for t in (mapping.update(x, table), jax.jit(mapping.update)(x, table)):
        par = np.asarray(t.parents)[np.asarray(t.fictitious)]
        fpos = 0.5 * (pos[par[:, 0]] + pos[par[:, 1]])
        assert np.all(fpos[:, 0] > 0.2)  # only on the coarse side
        node = (fpos - 0.5 * L0) / L0
        assert np.allclose(node, np.round(node), atol=1e-9)  # on fine-lattice nodes
        keys = {tuple(k) for k in np.round(node).astype(int).tolist()}
        assert len(keys) == len(fpos)  # no duplicates (one diagonal per cell)
        real = {tuple(k) for k in np.round((pos - 0.5 * L0) / L0).astype(int).tolist()}
        assert not keys & real  # never on top of a real particle
        # every fine node of the two coarse-side columns next to the border is filled (real or fictitious)
        for i in (20, 21, 22):
            for j in range(4, 26):
                assert (i, j) in keys | real, (i, j)


def _map_sets(table):
    par = np.sort(np.asarray(table.parents)[np.asarray(table.fictitious)], axis=1)
    return set(np.nonzero(np.asarray(table.simplified))[0].tolist()), {tuple(e) for e in par.tolist()}


def test_the_map_sticks_to_the_last_one_while_particles_jitter_and_a_fresh_map_would_flip():
    pos, nf, mapping = _block()
    table = mapping.allocate(jnp.asarray(pos))
    first = _map_sets(table)
    rng = np.random.default_rng(7)
    update = jax.jit(mapping.update)
    fresh_changed = 0
    for _ in range(5):  # jitter of +-3 % of each particle's l0 around the lattice
        x = pos + rng.uniform(-0.03, 0.03, pos.shape) * L0 * mapping.scale[:, None]
        table = update(jnp.asarray(x), table)
        assert _map_sets(table) == first  # same representatives, same triangulation
        fresh_changed += _map_sets(mapping.allocate(jnp.asarray(x))) != first
    assert fresh_changed >= 1  # without the last map, ties flip diagonals


def test_a_fine_particle_that_strays_onto_a_fictitious_site_fades_that_fictitious_particle_out():
    pos, nf, mapping = _block()
    x = jnp.asarray(pos)
    table = mapping.allocate(x)
    par = np.asarray(table.parents)[np.asarray(table.fictitious)]
    fpos = 0.5 * (pos[par[:, 0]] + pos[par[:, 1]])
    fine = np.arange(len(pos)) < nf
    simplified = np.asarray(table.simplified)

    def behind(f):  # the fine particle one spacing inside the border from a fictitious site
        return int(np.argmin(np.where(fine, np.sum((pos - (f - [L0, 0])) ** 2, axis=1), np.inf)))

    sites = [f for f in fpos if abs(f[0] - 0.205) < 1e-9 and 0.1 < f[1] < 0.2 and not simplified[behind(f)]]
    site = sites[0]  # next to the border, in front of a fine particle that no coarse row sees
    stray = behind(site)
    moved = pos.copy()
    moved[stray] = site + [0.05 * L0, 0.0]  # crossed the border, 0.05 l0 from the fictitious site
    table = mapping.update(jnp.asarray(moved), table)
    pairs = mapping.pairs(jnp.asarray(moved), table)
    row = np.asarray(pairs.idx[stray])
    r = np.asarray(pairs.r[stray])
    factor = np.asarray(pairs.slot_factor()[stray])
    on_site = (row >= len(pos)) & (r < 0.2 * L0)
    assert on_site.sum() == 1 and factor[on_site][0] < 1e-6  # faded out
    far = (row >= len(pos)) & (r > 0.9 * L0) & (r < 2.1 * L0)
    assert far.sum() > 0 and np.all(factor[far] == 1.0)  # fictitious particles a spacing away are untouched
    n = _pnd(moved, mapping, table)[stray]
    assert 0.75 < n < 1.1  # one lattice site short (the stray's old site), not on top of a neighbour
    w_on_site = float(weight(jnp.asarray(r[on_site][0]), 2.1 * L0))
    assert w_on_site / lattice_constants(2.1, 1.0).n0 > 5  # what it would have added without the fade


def test_a_stray_between_two_fictitious_sites_takes_the_place_of_one_fictitious_particle_not_two():
    pos, nf, mapping = _block()
    table = mapping.allocate(jnp.asarray(pos))
    par = np.asarray(table.parents)[np.asarray(table.fictitious)]
    fpos = 0.5 * (pos[par[:, 0]] + pos[par[:, 1]])
    fine = np.arange(len(pos)) < nf
    simplified = np.asarray(table.simplified)
    column = [f for f in fpos if abs(f[0] - 0.205) < 1e-9 and 0.1 < f[1] < 0.2]
    a = min(column, key=lambda f: f[1])
    b = a + [0.0, L0]  # the next site up the same column
    stray = int(np.argmin(np.where(fine & ~simplified, np.sum((pos - (a - [L0, 0])) ** 2, axis=1), np.inf)))
    for frac, lost in ((0.5, 1.0), (0.0, 1.0), (0.3, 1.0)):
        moved = pos.copy()
        moved[stray] = a + frac * (b - a)  # crossed the border onto the segment between the two sites
        t = mapping.update(jnp.asarray(moved), table)
        pairs = mapping.pairs(jnp.asarray(moved), t)
        idx, factor = np.asarray(pairs.idx), np.asarray(pairs.slot_factor())
        n_real = len(pos)
        seen = {}  # one factor per fictitious particle, as any fine row sees it
        for i in range(nf):
            for k in np.nonzero(idx[i] >= n_real)[0]:
                if idx[i, k] < n_real + len(t.fictitious):
                    seen[int(idx[i, k])] = float(factor[i, k])
        removed = sum(1.0 - v for v in seen.values())
        assert abs(removed - lost) < 1e-6, (frac, removed)  # the stray's one place, whatever the position


def test_the_map_is_kept_while_particles_move_less_than_half_the_skin_and_rebuilt_when_more_or_on_conversion():
    pos, nf, _ = _block()
    mapping = BorderMapping.create(pos.min(0) - L0, pos.max(0) + L0, lo=np.array([-np.inf, -np.inf]),
                                   hi=np.array([0.2, np.inf]), l_fine=L0, n_fine=nf, n_particles=len(pos),
                                   re_max=3.1, skin=0.6, capacity_multiplier=1.3)
    x = jnp.asarray(pos)
    table = mapping.allocate(x)
    update = jax.jit(mapping.update)
    near = x.at[nf - 1].add(jnp.asarray([0.29 * L0, 0.0]))  # under skin/2 = 0.3 l0
    kept = update(near, table)
    assert np.array_equal(np.asarray(kept.reference_position), np.asarray(table.reference_position))
    far = x.at[nf - 1].add(jnp.asarray([0.31 * L0, 0.0]))
    moved = update(far, table)
    np.testing.assert_allclose(np.asarray(moved.reference_position) + mapping.origin, np.asarray(far))
    active = jnp.ones(len(pos), bool).at[len(pos) - 1].set(False)  # a slot changed use: rebuild at once
    converted = update(near, table, active)
    assert not np.any(np.asarray(converted.idx) == len(pos) - 1)
    assert np.any(np.asarray(table.idx) == len(pos) - 1)
    # the kept map's pair geometry still follows the particles, and equals the rebuilt map's
    fresh = jax.jit(mapping.rebuild)(near, kept)
    np.testing.assert_allclose(_pnd(np.asarray(near), mapping, kept), _pnd(np.asarray(near), mapping, fresh),
                               atol=1e-12)


def test_strip_and_cell_border_maps_give_every_row_the_same_neighbours_and_fictitious_particles():
    pos, nf = two_resolution_block(0.4, 0.3, 0.2, L0, perturb=0.1, seed=3)
    active = np.ones(len(pos), bool)
    active[[5, nf + 7]] = False  # a fine and a coarse slot out of use: in no row, and their own rows empty
    x = jnp.asarray(pos)

    def rows(backend):
        mapping = BorderMapping.create(pos.min(0) - L0, pos.max(0) + L0, lo=np.array([-np.inf, -np.inf]),
                                       hi=np.array([0.2, np.inf]), l_fine=L0, n_fine=nf, n_particles=len(pos),
                                       re_max=3.1, skin=0.6, capacity_multiplier=1.3, backend=backend)
        table = mapping.allocate(x, active=jnp.asarray(active))
        assert not bool(table.did_buffer_overflow)
        parents = np.asarray(table.parents)[np.asarray(table.fictitious)]
        points = np.concatenate([pos, 0.5 * (pos[parents[:, 0]] + pos[parents[:, 1]])])
        idx = np.asarray(table.idx)
        keys = np.round(points / (1e-6 * L0)).astype(np.int64)
        return [sorted(map(tuple, keys[r[r < len(points)]])) for r in idx], idx

    strips, idx_s = rows("strips")
    cells, _ = rows("cells")
    assert strips == cells
    assert not strips[5] and not strips[nf + 7]
    assert not np.any(np.isin(idx_s, [5, nf + 7]))
    assert sum(len(r) for r in strips[:nf]) > 20 * nf and sum(len(r) for r in strips[nf:]) > 20 * (len(pos) - nf)
    with pytest.raises(ValueError, match="neighbors.backend"):
        BorderMapping.create(pos.min(0), pos.max(0), lo=np.array([-np.inf, -np.inf]), hi=np.array([0.2, np.inf]),
                             l_fine=L0, n_fine=nf, n_particles=len(pos), re_max=3.1, skin=0.6,
                             capacity_multiplier=1.3, backend="jax-md")


def test_border_matrix_splits_fictitious_entries_between_parents_and_gmres_solves_it_like_a_dense_solve():
    bvp = _load("multires_bvp")
    model, state, _ = bvp.case(0.1, True, "jacobi")
    from mpsjax.simulate import allocate_neighbors
    from mpsjax.step import assemble_pressure, row_constants

    x = state.position
    table = allocate_neighbors(model, state)
    pairs = model.search.pairs(x, table)
    n = len(model.kind)
    unknown = jnp.asarray(model.kind != 2) & (x[:, 1] < 1.9) & state.active
    rows = row_constants(model)
    system, carrier_j, _ = jax.jit(lambda p, t, u: assemble_pressure(model, rows, p, t, u, jnp.asarray(1.0)))(
        pairs, table, unknown)  # jitted: op by op the assembly takes ten seconds
    assert int(np.sum(np.asarray(system.rows) < n)) > 10  # fine rows with fictitious neighbours
    assert system.cols.shape[0] < n / 4  # the second parents sit in a small block, not in every row
    # the product, entry by entry in numpy from the pair weights: a fictitious entry goes half to each parent
    idx, par = np.asarray(pairs.idx), np.asarray(pairs.parents)
    a_w = np.asarray(rows.lap_coef)[:, None] * np.where(np.asarray(carrier_j), np.asarray(pairs.weight(rows.re_lap)), 0)
    unk = np.asarray(unknown)
    v = np.random.default_rng(0).normal(size=n)
    ref = np.zeros(n)
    for i in np.nonzero(unk)[0]:
        ref[i] = np.asarray(system.diag)[i] * v[i]
        for k, j in enumerate(idx[i]):
            if j < n and unk[j]:
                ref[i] -= a_w[i, k] * v[j]
            elif n <= j < n + len(par):
                for q in par[j - n]:
                    ref[i] -= 0.5 * a_w[i, k] * v[q] * unk[q]
    ref[~unk] = v[~unk]
    np.testing.assert_allclose(np.asarray(system.matvec(jnp.asarray(v))), ref, rtol=1e-12, atol=1e-9)
    # too few rows for the block: the map says so (the driver then re-allocates)
    cap = int(np.sum(np.asarray(system.rows) < n)) - 1
    small = table.set(caps=table.caps[:7] + (cap,) + table.caps[8:], border_rows=table.border_rows[:cap])
    assert bool(jax.jit(model.search.rebuild)(x, small, state.active).did_buffer_overflow)
    # GMRES on the asymmetric K gives the dense solution
    dense = np.asarray(jax.vmap(system.matvec)(jnp.eye(n))).T
    assert np.max(np.abs(dense - dense.T)) > 1e-3 * np.max(np.abs(dense))  # really asymmetric
    f = jnp.asarray(np.where(np.asarray(unknown), np.sin(np.asarray(x[:, 0])), 0.0))
    p, info = ppe.solve_gmres(system, f, jnp.zeros(n), 1e-10, 30, 5000)
    assert bool(info.converged) and int(info.iterations) > 0 and int(info.iterations) % 30 == 0
    np.testing.assert_allclose(np.asarray(p), np.linalg.solve(dense, np.asarray(f)), rtol=1e-7, atol=1e-9)
    p, info = ppe.solve_fgmres(system, f, jnp.zeros(n), 1e-10, 30, 5000)
    assert bool(info.converged) and int(info.iterations) > 0
    np.testing.assert_allclose(np.asarray(p), np.linalg.solve(dense, np.asarray(f)), rtol=1e-7, atol=1e-9)

def test_multigrid_hierarchy_of_the_border_system_is_the_galerkin_product_of_the_whole_k_second_parents_too():
    from poisson_case import stencil_matrix

    from mpsjax import multigrid
    from mpsjax.simulate import allocate_neighbors
    from mpsjax.step import _block, assemble_pressure, row_constants

    model, state, _ = _load("multires_bvp").case(0.1, True)
    lay = model.multigrid
    x = state.position
    table = allocate_neighbors(model, state)
    n = len(model.kind)
    unknown = jnp.asarray(model.kind != 2) & (x[:, 1] < 1.9) & state.active
    system = jax.jit(lambda t, u: assemble_pressure(model, row_constants(model), model.search.pairs(x, t), t, u,
                                                    jnp.asarray(1.0))[0])(table, unknown)
    kd = np.asarray(jax.vmap(system.matvec)(jnp.eye(n))).T
    build = jax.jit(lambda k, b: multigrid.build(lay, x, k.idx, k.offdiag, k.diag, k.unknown, block=b))
    hier = build(system, _block(system))
    unk, cell = np.asarray(unknown), np.asarray(hier.cell)
    lv = lay.levels[0]
    agg = np.zeros((n, lv.size))
    agg[np.arange(n)[unk], cell[unk]] = 1.0
    galerkin = agg.T @ kd @ agg

    def first_level(h):
        return stencil_matrix(jnp.moveaxis(h.stencils[0], 0, -1), lv)[0]

    scale = np.abs(galerkin).max()
    assert np.allclose(first_level(hier), galerkin, atol=1e-9 * scale)
    # without the second parents' block the coarse operator misses half of every fictitious coupling
    assert np.abs(first_level(build(system, None)) - galerkin).max() > 1e-3 * scale


def test_the_near_table_sweep_operator_is_k_over_its_pairs_and_its_v_cycle_keeps_the_gmres_steps():
    from mpsjax import multigrid
    from mpsjax.simulate import allocate_neighbors
    from mpsjax.step import _block, assemble_pressure, row_constants

    model, state, _ = _load("multires_bvp").case(0.1, True)
    x = state.position
    table = allocate_neighbors(model, state)
    n = len(model.kind)
    unknown = jnp.asarray(model.kind != 2) & (x[:, 1] < 1.9) & state.active
    rows = row_constants(model)
    carrier = jnp.asarray(model.kind != 2)

    @jax.jit
    def operators(t, u):
        full, near = model.search.pairs(x, t), model.search.near_pairs(x, t)
        system, carrier_j, w_l = assemble_pressure(model, rows, full, t, u, jnp.asarray(1.0))
        w_near = jnp.where(near.neighbour_values(carrier, fill=False), near.weight(rows.re_lap), 0.0)
        return (system, ppe.near_operator(full, jnp.where(carrier_j, w_l, 0.0), rows.lap_coef, system),
                ppe.near_operator(near, w_near, rows.lap_coef, system))

    system, over_full, over_near = operators(table, unknown)
    assert over_near.idx.shape[1] < 0.7 * system.idx.shape[1]  # the near table: fewer slots to read
    v = jnp.asarray(np.random.default_rng(2).normal(size=n))
    kv = np.asarray(system.matvec(v))
    # over the whole table it is K itself (fictitious neighbours as the mean of their parents, identity rows)
    np.testing.assert_allclose(np.asarray(over_full.matvec(v)), kv, rtol=1e-12, atol=1e-9 * np.abs(kv).max())
    # over the near table it leaves out the farthest pairs only: close to K, and not K
    gap = np.linalg.norm(np.asarray(over_near.matvec(v)) - kv) / np.linalg.norm(kv)
    assert 1e-4 < gap < 0.1
    # the V-cycle sweeping with it preconditions flexible GMRES about as well, to the same pressure
    f = jnp.where(unknown, jnp.sin(x[:, 0]), 0.0)
    hier = jax.jit(lambda k, b: multigrid.build(model.multigrid, x, k.idx, k.offdiag, k.diag, k.unknown, block=b))(
        system, _block(system))

    def solve(sweep):
        pc = multigrid.make_preconditioner(model.multigrid, hier, system.matvec, system.diag, system.unknown,
                                           sweep_matvec=sweep)
        return ppe.solve_fgmres(system, f, jnp.zeros(n), 1e-8, 50, 2000, pc)

    p_full, info_full = jax.jit(lambda: solve(None))()
    p_near, info_near = jax.jit(lambda: solve(over_near.matvec))()
    assert bool(info_full.converged) and bool(info_near.converged)
    assert int(info_near.iterations) <= int(info_full.iterations) + 2
    scale = np.abs(np.asarray(p_full)).max()
    np.testing.assert_allclose(np.asarray(p_near), np.asarray(p_full), atol=1e-6 * scale)


def test_multires_pressure_of_the_fine_half_matches_the_single_resolution_bvp():
    bvp = _load("multires_bvp")
    l0 = 0.05
    single, multi = bvp.solve(l0, False), bvp.solve(l0, True)
    assert single["converged"] and multi["converged"] and not multi["overflow"]
    assert multi["n_fluid"] < 0.7 * single["n_fluid"]
    assert bvp.compare(single, multi, l0)["rel_l2_fine_half"] < 0.02


@pytest.mark.parametrize("region, message", [
    ([-1.0, -1.0, 0.25, 5.0], "multiple of the coarse spacing"),
    ([-1.0, -1.0, 5.0, 5.0], "not none or all of it"),
    ([0.3, 0.0, 0.2, 1.0], "x1 > x0"),
])
def test_bad_fine_region_is_refused_before_any_compute(region, message):
    with pytest.raises(ConfigError, match="multires.fine_region") as err:
        load_config(ROOT / "configs" / "hydrostatic_multires.yaml",
                    [f"multires.fine_region={region}"])
    assert message in str(err.value)


def test_a_neighbour_backend_that_cannot_build_the_border_map_is_refused_before_any_compute():
    with pytest.raises(ConfigError, match="neighbors.backend: 'jax-md'.*strips or cells"):
        load_config(ROOT / "configs" / "hydrostatic_multires.yaml", ["neighbors.backend=jax-md"])
    assert load_config(ROOT / "configs" / "hydrostatic_multires.yaml", ["neighbors.backend=cells"]).multires.enabled


def _mass_momentum(x, u, active, nf):
    m = np.where(np.arange(len(x)) < nf, 1.0, 4.0) * np.asarray(active)
    return m.sum(), (m[:, None] * np.asarray(u)).sum(0), (m[:, None] * np.asarray(x)).sum(0)


def test_crossing_particles_change_resolution_conserving_mass_momentum_and_centre_of_mass():
    from mpsjax.multires import convert

    border, nf, nc = 0.2, 12, 6  # fine slots 0..11, coarse slots 12..17
    mapping = BorderMapping.create(np.zeros(2) - 0.1, np.ones(2), lo=np.array([-np.inf, -np.inf]),
                                   hi=np.array([border, np.inf]), l_fine=L0, n_fine=nf, n_particles=nf + nc,
                                   re_max=3.1, skin=0.0, capacity_multiplier=1.3)
    park = np.array([-0.5, -0.5])
    x = np.tile(park, (nf + nc, 1))
    active = np.zeros(nf + nc, bool)
    # four fine particles past the border (by more than l0/2) in the block [0.22, 0.24) x [0.10, 0.12)
    x[:4] = [[0.2251, 0.1049], [0.2352, 0.1052], [0.2249, 0.1151], [0.2348, 0.1148]]
    # three more past the border in another block: too few to merge, they wait
    x[4:7] = [[0.2651, 0.1449], [0.2752, 0.1452], [0.2649, 0.1551]]
    # one fine particle still inside; one coarse particle deep inside the fine box; one coarse outside
    x[7] = [0.1, 0.1]
    x[12], x[13] = [0.1512, 0.2013], [0.3, 0.3]
    active[:8] = True
    active[12:14] = True
    rng = np.random.default_rng(1)
    u = rng.normal(size=x.shape) * active[:, None]
    p = rng.uniform(1, 2, len(x)) * active
    before = _mass_momentum(x, u, active, nf)
    c = jax.jit(lambda *a: convert(mapping, np.ones(nf + nc, bool), *a, park, 8))(
        jnp.asarray(x), jnp.asarray(u), jnp.asarray(p), None, jnp.asarray(active))
    act = np.asarray(c.active)
    assert int(c.merged) == 1 and int(c.split) == 1 and not bool(c.out_of_slots)
    assert not act[:4].any() and act[4:8].all()  # merged four gone, the three wait, the inner one stays
    new_coarse = [i for i in range(nf, nf + nc) if act[i] and i not in (13,)]
    assert len(new_coarse) == 1 and not act[12]
    np.testing.assert_allclose(np.asarray(c.position)[new_coarse[0]], x[:4].mean(0))
    np.testing.assert_allclose(np.asarray(c.velocity)[new_coarse[0]], u[:4].mean(0))
    children = [i for i in range(8, nf) if act[i]]
    assert len(children) == 4
    np.testing.assert_allclose(np.asarray(c.position)[children].mean(0), x[12])
    assert np.allclose(np.abs(np.asarray(c.position)[children] - x[12]), 0.5 * L0)
    after = _mass_momentum(np.asarray(c.position), np.asarray(c.velocity), act, nf)
    for a, b in zip(before, after, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-12)
    assert np.all(np.asarray(c.position)[~act] == park)


def test_split_children_are_placed_clear_of_the_fine_particles_already_there():
    from mpsjax.multires import convert

    pos, nf, mapping = _block()
    x = pos.copy()
    active = np.ones(len(x), bool)
    park = np.array([-0.5, -0.5])
    centre = np.array([0.16, 0.15])  # a 2x2 hole in the fine lattice, 3.5 l0 inside the box (border x = 0.2)
    hole = np.nonzero(np.all(np.abs(pos[:nf] - centre) < L0, axis=1))[0]
    assert len(hole) == 4
    x[hole], active[hole] = park, False
    parent = len(x) - 1  # a coarse particle that entered the box, off the hole's centre by l0/2
    x[parent] = centre + [0.5 * L0, 0.0]
    table = mapping.allocate(jnp.asarray(x), active=jnp.asarray(active))
    u = np.where(active[:, None], [0.3, -0.1], 0.0)
    args = (jnp.asarray(x), jnp.asarray(u), jnp.zeros(len(x)), None, jnp.asarray(active))

    def gap(c):
        act = np.asarray(c.active)
        assert int(c.split) == 1 and not act[parent] and act[hole].all()
        y = np.asarray(c.position)
        others = np.delete(np.arange(nf), hole)
        d = np.linalg.norm(y[hole][:, None] - y[others][None], axis=-1)
        m_before = _mass_momentum(x, u, active, nf)[:2]
        for a, b in zip(m_before, _mass_momentum(y, np.asarray(c.velocity), act, nf)[:2], strict=True):
            np.testing.assert_allclose(a, b, atol=1e-12)
        return d.min() / L0

    fluid = np.ones(len(x), bool)
    lattice = gap(jax.jit(lambda *a: convert(mapping, fluid, *a, park, 8))(*args))
    clear = gap(jax.jit(lambda *a, t: convert(mapping, fluid, *a, park, 8, t))(*args, t=table))
    assert lattice < 0.55  # at +-l0/2 two children sit l0/2 from fine particles
    assert clear > 0.7  # the pattern moved by l0/4 toward the hole's centre


def test_neighbouring_splits_place_their_children_clear_of_each_other():
    from mpsjax.multires import _child_sites, convert

    pos, nf, mapping = _block()
    x, active = pos.copy(), np.ones(len(pos), bool)
    park = np.array([-0.5, -0.5])
    centre = np.array([0.14, 0.15])
    empty = np.nonzero(np.all(np.abs(pos[:nf] - centre) < [3 * L0, 2 * L0], axis=1))[0]  # a 6 x 4 hole
    walls, spare = empty[:4], empty[4:]
    # four fine particles 0.1 l0 beyond the outer children of the two parents' +-l0/2 lattices: each parent alone
    # would turn and move its pattern toward the other
    x[walls] = centre + L0 * np.array([[-1.6, -0.5], [-1.6, 0.5], [1.6, -0.5], [1.6, 0.5]])
    x[spare], active[spare] = park, False
    pa, pb = len(x) - 1, len(x) - 2  # two coarse particles 2 l0 apart that entered the box
    x[pa], x[pb] = centre - [L0, 0.0], centre + [L0, 0.0]
    table = mapping.allocate(jnp.asarray(x), active=jnp.asarray(active))
    c = jax.jit(lambda *a, t: convert(mapping, np.ones(len(x), bool), *a, park, 8, t))(
        jnp.asarray(x), jnp.zeros_like(jnp.asarray(x)), jnp.zeros(len(x)), None, jnp.asarray(active), t=table)
    assert int(c.split) == 2
    y, act = np.asarray(c.position), np.asarray(c.active)
    children = y[spare[act[spare]]]
    assert len(children) == 8
    d = np.linalg.norm(children[:, None] - children[None], axis=-1) + np.eye(8)
    assert d.min() > 0.5 * L0
    fine_live = jnp.asarray(active & (np.arange(len(x)) < nf))
    sites = jax.jit(lambda p: _child_sites(mapping, jnp.asarray(x), p, jnp.ones(1, bool), fine_live, table))
    a, b = np.asarray(sites(jnp.asarray([pa])))[0], np.asarray(sites(jnp.asarray([pb])))[0]
    assert np.linalg.norm(a[:, None] - b[None], axis=-1).min() < 0.2 * L0  # chosen alone, they would collide


@pytest.mark.parametrize("offset, merges", [(0.3, False), (1.5, True)])
def test_a_merge_waits_while_its_centroid_lies_on_a_coarse_particle(offset, merges):
    """A merge at the surface once put its coarse particle 0.07 l0 from another (the still-water run that blew up,
    2026-12-22): with the map, a group whose centroid is within l0 of a coarse particle waits as fine particles."""
    from mpsjax.multires import convert

    nf, nc = 4, 2
    mapping = BorderMapping.create(np.zeros(2) - 0.1, np.ones(2), lo=np.array([-np.inf, -np.inf]),
                                   hi=np.array([0.2, np.inf]), l_fine=L0, n_fine=nf, n_particles=nf + nc,
                                   re_max=3.1, skin=0.0, capacity_multiplier=1.3)
    x = np.array([[0.2251, 0.1049], [0.2352, 0.1052], [0.2249, 0.1151], [0.2348, 0.1148], [0.0, 0.0], [-0.5, -0.5]])
    x[4] = x[:4].mean(0) + [0.0, offset * L0]  # a coarse particle above the centroid of the four
    active = np.array([True] * 5 + [False])  # one spare coarse slot
    table = mapping.allocate(jnp.asarray(x), active=jnp.asarray(active))
    args = (jnp.asarray(x), jnp.zeros((6, 2)), jnp.zeros(6), None, jnp.asarray(active))
    park = np.array([-0.5, -0.5])
    with_map = jax.jit(lambda *a, t: convert(mapping, np.ones(6, bool), *a, park, 8, t))(*args, t=table)
    without = jax.jit(lambda *a: convert(mapping, np.ones(6, bool), *a, park, 8))(*args)
    assert int(without.merged) == 1  # without the map (split: lattice) a merge is never held back
    assert int(with_map.merged) == int(merges) and not bool(with_map.out_of_slots)
    act = np.asarray(with_map.active)
    assert act[:4].all() != merges and act[5] == merges


def test_conversion_waits_and_says_so_when_no_spare_slot_is_left():
    from mpsjax.multires import SHORT_COARSE, convert

    nf, nc = 4, 1
    mapping = BorderMapping.create(np.zeros(2) - 0.1, np.ones(2), lo=np.array([-np.inf, -np.inf]),
                                   hi=np.array([0.2, np.inf]), l_fine=L0, n_fine=nf, n_particles=nf + nc,
                                   re_max=3.1, skin=0.0, capacity_multiplier=1.3)
    x = np.array([[0.2251, 0.1049], [0.2352, 0.1052], [0.2249, 0.1151], [0.2348, 0.1148], [0.5, 0.5]])
    active = np.ones(5, bool)  # the only coarse slot is taken
    c = convert(mapping, np.ones(5, bool), jnp.asarray(x), jnp.zeros((5, 2)), jnp.zeros(5), None,
                jnp.asarray(active), np.array([-1.0, -1.0]), 8)
    assert int(c.merged) == 0 and int(c.out_of_slots) == SHORT_COARSE and np.asarray(c.active).all()


def test_a_map_rebuild_enters_the_pnd_source_over_the_blend_time_not_at_once():
    import dataclasses

    from mpsjax.model import build_model
    from mpsjax.simulate import allocate_neighbors
    from mpsjax.step import make_step, row_constants

    cfg = load_config(ROOT / "configs" / "hydrostatic_multires.yaml", [
        "particle_spacing=0.02", "tank.length=0.32", "fluid.blocks=[[0, 0, 0.32, 0.24]]", "reference_height=0.24",
        "multires.fine_region=[-.inf, -.inf, 0.16, .inf]", "time.dt=1e-3", "multires.blend=1.0", "probes.pressure=[]",
        "probes.water_level=[]"])
    model, state, params = build_model(cfg)
    rng = np.random.default_rng(2)
    fluid = (model.kind == 0)[:, None] & np.asarray(state.active)[:, None]
    jitter = rng.uniform(-0.2, 0.2, state.position.shape) * 0.02 * np.asarray(model.search.scale)[:, None] * fluid
    state = dataclasses.replace(state, position=state.position + jnp.asarray(jitter))
    # the map of other positions (so its representatives and edges differ), marked stale: the step rebuilds it
    old = allocate_neighbors(model, dataclasses.replace(state, position=state.position - 0.5 * jnp.asarray(jitter)))
    old = old.set(reference_position=jnp.full_like(old.reference_position, jnp.inf))
    step = jax.jit(make_step(model))
    s1, t1, _ = step(state, old, params)
    re_n = row_constants(model).re_pnd

    @jax.jit
    def pnd(x, table):
        return number_density(model.search.pairs(x, table).weight(re_n))

    # r^t of the step = the state's positions (still water: u = 0, r* = r^t + dt^2 g, r^t = r* - dt u*)
    jump = np.asarray(pnd(state.position, t1) - pnd(state.position, old))
    held = np.asarray(t1.pnd_offset)
    act = np.asarray(s1.active)
    assert np.abs(jump[act]).max() > 0.05 * model.c_pnd.n0  # the rebuild changed some PND by more than 5 %
    np.testing.assert_allclose(held[act], jump[act], atol=1e-9 * model.c_pnd.n0)  # all of it held back at first
    s2, t2, _ = step(s1, t1, params)  # map kept: the held part decays by exp(-dt c_s / (2 l0 blend))
    assert not np.any(np.asarray(t2.reference_position) != np.asarray(t1.reference_position))
    decay = np.exp(-1e-3 * 2.0 / (2 * 0.02))
    np.testing.assert_allclose(np.asarray(t2.pnd_offset)[act], decay * held[act], atol=1e-12)


def test_still_water_across_the_border_stays_within_a_few_percent_of_rho_g_h():
    """Issue 5, stage 3, at 2 cm / 4 cm for 2 s: with the border band (eased PND, shifting) the bottom pressure on
    both sides stays near rho g H. Without it (multires.border_pnd=1, shifting off) the same tank is unstable
    from about 0.9 s: the 90th percentile of |p/rho g H - 1| over 0.5-2 s is about 0.1 (0.06 over 0.3-1.5 s)."""
    from mpsjax.simulate import run

    cfg = load_config(ROOT / "configs" / "hydrostatic_multires.yaml", [
        "particle_spacing=0.02", "tank.length=0.64", "fluid.blocks=[[0, 0, 0.64, 0.48]]", "reference_height=0.48",
        "multires.fine_region=[-.inf, -.inf, 0.32, .inf]", "time.dt=1e-3", "time.end=2.0", "time.output_every=0.5"])
    res = run(cfg)
    t = np.asarray(res.diagnostics["time"])
    late = t > 0.5
    for name in ("bottom_fine", "bottom_coarse"):
        p = np.asarray(res.probes[name]) / (997.0 * 9.81 * 0.48)
        assert abs(p[late].mean() - 1.0) < 0.02, name
        assert np.percentile(np.abs(p[late] - 1.0), 90) < 0.05, name
    assert np.asarray(res.diagnostics["max_speed"]).max() < 1.0
