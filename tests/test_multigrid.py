"""Multigrid preconditioner: Galerkin coarse operators, a symmetric positive definite cycle, fewer CG iterations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from poisson_case import poisson_system, stencil_matrix

import mpsjax  # noqa: F401
from mpsjax import multigrid, ppe
from mpsjax.config import load_config
from mpsjax.model import build_model

TANK = {"case": "t", "particle_spacing": 0.01, "reference_height": 0.2, "tank": {"length": 0.4, "height": 0.3},
        "fluid": {"blocks": [[0, 0, 0.4, 0.2]]}, "probes": {"pressure": []}}


def _system(cfg_dict, perturb=0.0):
    cfg = load_config(cfg_dict)
    model, state, _ = build_model(cfg)
    pos = state.position
    if perturb:
        fluid = jnp.asarray(model.kind == 0)[:, None]
        noise = jax.random.uniform(jax.random.PRNGKey(0), pos.shape, minval=-perturb, maxval=perturb)
        pos = pos + jnp.where(fluid, noise * model.l0, 0.0)
    system, _ = poisson_system(model, pos, lambda coef: 1e-4 * coef)  # ~ rho alpha / dt^2
    return model, pos, system


def _dense(fn, n):
    return np.stack([np.asarray(fn(jnp.eye(n)[i])) for i in range(n)], axis=1)


@pytest.mark.parametrize(("cell", "over", "omega"), [(2.0, 1.5, 1.0), (4.0, 1.0, 1.0), (4.0, 1.5, 0.8),
                                                     (4.0, 1.5, 1.0), (4.0, 1.9, 1.0)])
def test_cycle_is_symmetric_positive_definite(cell, over, omega):
    model, pos, k = _system(dict(TANK, particle_spacing=0.02), perturb=0.2)
    lay = multigrid.make_layout(model.search.origin, model.search.box, model.l0, model.c_lap.re, cell=cell,
                                coarsest=8, overcorrection=over, omega=omega)
    assert len(lay.levels) >= 2  # the test exercises grid-to-grid coarsening too
    hier = multigrid.build(lay, pos, k.idx, k.offdiag, k.diag, k.unknown)
    cycle = jax.jit(multigrid.make_preconditioner(lay, hier, k.matvec, k.diag, k.unknown))
    m = _dense(cycle, k.diag.shape[0])
    assert np.allclose(m, m.T, atol=1e-10 * np.abs(m).max())
    assert np.linalg.eigvalsh(0.5 * (m + m.T)).min() > 0


def test_grid_ends_at_the_wall_tops_and_the_cycle_stays_spd_with_water_above_it():
    """The model's grid stops at the wall tops (the headroom above costs no cells); a lump of water thrown above
    them is aggregated into the top cells (clipped), and the cycle is still the SPD Galerkin one."""
    cfg = load_config(dict(TANK, particle_spacing=0.02))
    model, state, _ = build_model(cfg)
    lay = model.multigrid
    top = float(np.max(np.asarray(state.position)[:, 1])) + 0.5 * model.l0
    assert model.upper[1] > top + 0.25  # the domain reaches a wall height above the walls
    grid_top = lay.origin[1] + lay.levels[0].shape[1] * lay.h
    assert grid_top - lay.h < top <= grid_top
    fluid = np.asarray(model.kind) == 0
    lump = fluid & (np.asarray(state.position)[:, 1] > 0.11)  # the upper half of the pool, 0.25 m up
    pos = state.position + jnp.where(jnp.asarray(lump)[:, None], jnp.asarray([0.0, 0.25]), 0.0)
    k, _ = poisson_system(model, pos, lambda coef: 1e-4 * coef)
    above = np.asarray(k.unknown) & (np.asarray(pos)[:, 1] > top + lay.h)
    assert above.sum() >= 5  # unknowns beyond the grid's top row
    hier = multigrid.build(lay, pos, k.idx, k.offdiag, k.diag, k.unknown)
    m = _dense(jax.jit(multigrid.make_preconditioner(lay, hier, k.matvec, k.diag, k.unknown)), k.diag.shape[0])
    assert np.allclose(m, m.T, atol=1e-10 * np.abs(m).max())
    assert np.linalg.eigvalsh(0.5 * (m + m.T)).min() > 0


def test_first_level_is_the_galerkin_product():
    model, pos, k = _system(dict(TANK, particle_spacing=0.02), perturb=0.2)
    lay = multigrid.make_layout(model.search.origin, model.search.box, model.l0, model.c_lap.re, cell=3.0,
                                coarsest=10**6)
    hier = multigrid.build(lay, pos, k.idx, k.offdiag, k.diag, k.unknown)
    n = k.diag.shape[0]
    kd = _dense(k.matvec, n)
    unk = np.asarray(k.unknown)
    cell = np.asarray(hier.cell)
    lv = lay.levels[0]
    p = np.zeros((n, lv.size))
    p[np.arange(n)[unk], cell[unk]] = 1.0
    galerkin = p.T @ kd @ p
    rebuilt, _ = stencil_matrix(jnp.moveaxis(hier.stencils[0], 0, -1), lv)
    assert np.allclose(rebuilt, galerkin, atol=1e-9 * np.abs(galerkin).max())


def test_coarsening_is_the_galerkin_product_of_aggregation():
    fine = multigrid.GridLevel((5, 4), 2)
    coarse = multigrid.GridLevel((3, 2), 1)
    rng = np.random.default_rng(1)
    a = rng.normal(size=(fine.size, len(fine.offsets)))
    dense, outside = stencil_matrix(a, fine)
    for c, s in outside:
        a[c, s] = 0.0  # coefficients pointing outside the grid do not exist
    a = a.reshape(fine.shape + (len(fine.offsets),))
    p = np.zeros((fine.size, coarse.size))
    for c in range(fine.size):
        ci = np.array(np.unravel_index(c, fine.shape))
        p[c, np.ravel_multi_index(tuple(ci // 2), coarse.shape)] = 1.0
    want = p.T @ dense @ p
    got_st = np.asarray(multigrid._coarsen(jnp.asarray(a), fine, coarse)).reshape(coarse.size, -1)
    got, outside = stencil_matrix(got_st, coarse)
    assert all(abs(got_st[c, s]) < 1e-12 for c, s in outside)
    assert np.allclose(got, want)


def test_multigrid_pcg_matches_jacobi_in_far_fewer_iterations():
    deep = dict(TANK, tank={"length": 0.8, "height": 0.5}, fluid={"blocks": [[0, 0, 0.8, 0.4]]})
    model, pos, k = _system(deep, perturb=0.02)
    lay = multigrid.make_layout(model.search.origin, model.search.box, model.l0, model.c_lap.re)
    hier = multigrid.build(lay, pos, k.idx, k.offdiag, k.diag, k.unknown)
    pre = multigrid.make_preconditioner(lay, hier, k.matvec, k.diag, k.unknown)
    f = jnp.where(k.unknown, 1.0 + jax.random.uniform(jax.random.PRNGKey(1), pos[:, 0].shape), 0.0)
    p_j, info_j = ppe.solve(k, f, jnp.zeros_like(f), 1e-10, 5000)
    p_m, info_m = ppe.solve(k, f, jnp.zeros_like(f), 1e-10, 5000, pre)
    assert bool(info_j.converged) and bool(info_m.converged)
    assert float(jnp.max(jnp.abs(p_m - p_j))) < 1e-7 * float(jnp.max(jnp.abs(p_j)))
    assert int(info_m.iterations) * 3 <= int(info_j.iterations)


def _deep_pcg_iterations(*layouts: dict) -> list[int]:
    """PCG iterations to 1e-8 on a deep, slightly perturbed tank, one per V-cycle (`make_layout` keywords)."""
    deep = dict(TANK, tank={"length": 0.8, "height": 0.5}, fluid={"blocks": [[0, 0, 0.8, 0.4]]})
    model, pos, k = _system(deep, perturb=0.02)
    f = jnp.where(k.unknown, 1.0 + jax.random.uniform(jax.random.PRNGKey(1), pos[:, 0].shape), 0.0)
    its = []
    for kw in layouts:
        lay = multigrid.make_layout(model.search.origin, model.search.box, model.l0, model.c_lap.re, **kw)
        hier = multigrid.build(lay, pos, k.idx, k.offdiag, k.diag, k.unknown)
        pre = multigrid.make_preconditioner(lay, hier, k.matvec, k.diag, k.unknown)
        _, info = ppe.solve(k, f, jnp.zeros_like(f), 1e-8, 500, pre)
        assert bool(info.converged)
        its.append(int(info.iterations))
    return its


def test_overcorrected_cycle_takes_fewer_pcg_iterations_than_the_plain_one():
    """Piecewise-constant aggregation under-corrects; scaling each coarse correction by 1.5 (the default) speeds
    PCG up (the 5 mm dam break: 12.3 -> 9.7 iterations per step over its first 0.4 s)."""
    plain, over = _deep_pcg_iterations({"overcorrection": 1.0}, {"overcorrection": 1.5})
    assert over < plain, (plain, over)


def test_undamped_jacobi_sweeps_take_fewer_pcg_iterations_than_damped_ones():
    """omega = 1 (the default since Performance, change 51) against the 0.8 before it: on the Fig. 8a tank PCG
    12 -> 10 iterations, GMRES 12 -> 9; the cycle stays SPD at 1 (test_cycle_is_symmetric_positive_definite)."""
    damped, undamped = _deep_pcg_iterations({"omega": 0.8}, {"omega": 1.0})
    assert undamped < damped, (damped, undamped)


def test_dam_break_with_multigrid_equals_jacobi_run():
    from mpsjax.simulate import run

    case = {"case": "mini", "particle_spacing": 0.01, "reference_height": 0.24,
            "tank": {"length": 0.4, "height": 0.4}, "fluid": {"blocks": [[0, 0, 0.12, 0.24]]},
            "time": {"dt": 5e-4, "end": 0.1, "output_every": 0.05},
            "pressure": {"tolerance": 1e-10},
            "probes": {"pressure": [{"name": "P1", "position": [0.0, 0.005]}]}}
    base = run(load_config(case, ["pressure.preconditioner=jacobi"]))
    mg = run(load_config(case, ["pressure.preconditioner=multigrid"]))
    pj, pm = base.probes["P1"], mg.probes["P1"]
    assert np.max(np.abs(pj)) > 1000  # the column base under about 0.2 m of water
    assert np.max(np.abs(pm - pj)) < 1e-5 * np.max(np.abs(pj))
    assert np.mean(mg.diagnostics["ppe_iterations"]) * 2 < np.mean(base.diagnostics["ppe_iterations"])


@pytest.mark.parametrize("cell", [2.0, 4.0])
def test_coupled_cycle_is_the_product_cycle(cell):
    """K x + (K U P) e in place of K (x + U P e): the same operator to rounding, exact at the build."""
    model, pos, k = _system(dict(TANK, particle_spacing=0.02), perturb=0.2)
    lay = multigrid.make_layout(model.search.origin, model.search.box, model.l0, model.c_lap.re, cell=cell,
                                coarsest=8)
    hier = multigrid.build(lay, pos, k.idx, k.offdiag, k.diag, k.unknown)
    cpl = multigrid.coupling(lay, hier, k.idx, k.offdiag, k.diag, k.unknown)
    assert bool(cpl.exact)
    n = k.diag.shape[0]
    e = jax.random.normal(jax.random.PRNGKey(3), lay.levels[0].shape)
    ue = jnp.where(k.unknown, jnp.concatenate([e.ravel(), jnp.zeros(1)])[hier.cell], 0.0)
    kue = k.matvec(ue)
    assert float(jnp.max(jnp.abs(multigrid.apply_coupling(lay, cpl, e) - kue))) < 1e-12 * float(jnp.max(jnp.abs(kue)))
    plain = _dense(jax.jit(multigrid.make_preconditioner(lay, hier, k.matvec, k.diag, k.unknown)), n)
    coupled = _dense(jax.jit(multigrid.make_preconditioner(lay, hier, k.matvec, k.diag, k.unknown, cpl)), n)
    assert np.allclose(coupled, plain, rtol=0, atol=1e-12 * np.abs(plain).max())


@pytest.mark.parametrize(("sweeps", "coupled", "products"), [(1, False, 2), (2, False, 4), (1, True, 1), (2, True, 3)])
def test_cycle_makes_no_fine_product_of_zeros(sweeps, coupled, products):
    """The first sweep from x = 0 is omega D^-1 r: a cycle of s sweeps costs 2s fine products (2s - 1 coupled),
    not one more for K 0, which XLA does not fold away."""
    model, pos, k = _system(dict(TANK, particle_spacing=0.02), perturb=0.2)
    lay = multigrid.make_layout(model.search.origin, model.search.box, model.l0, model.c_lap.re, coarsest=8,
                                sweeps=sweeps)
    hier = multigrid.build(lay, pos, k.idx, k.offdiag, k.diag, k.unknown)
    cpl = multigrid.coupling(lay, hier, k.idx, k.offdiag, k.diag, k.unknown) if coupled else None
    calls = []

    def counted(x):
        calls.append(1)
        return k.matvec(x)

    r = jax.random.normal(jax.random.PRNGKey(5), k.diag.shape)
    z = multigrid.make_preconditioner(lay, hier, counted, k.diag, k.unknown, cpl)(r)
    assert len(calls) == products
    assert bool(jnp.all(jnp.isfinite(z)))


def test_coupling_to_an_aged_hierarchy_forces_a_rebuild():
    """Particles moved far since the build: pairs reach past the stencil, so the coupling is not exact and
    `refreshed` rebuilds the hierarchy although it is young; a young hierarchy that fits is kept."""
    model, pos, k = _system(dict(TANK, particle_spacing=0.02), perturb=0.2)
    lay = multigrid.make_layout(model.search.origin, model.search.box, model.l0, model.c_lap.re, coupled=True)
    fluid = jnp.asarray(model.kind == 0)[:, None]
    moved = pos + jnp.where(fluid, jax.random.uniform(jax.random.PRNGKey(7), pos.shape, minval=-3, maxval=3), 0.0) \
        * model.l0
    old = multigrid.build(lay, moved, k.idx, k.offdiag, k.diag, k.unknown, built=5)
    assert not bool(multigrid.coupling(lay, old, k.idx, k.offdiag, k.diag, k.unknown).exact)
    new, new_cpl = multigrid.refreshed(lay, old, jnp.asarray(6), 10, pos, k.idx, k.offdiag, k.diag, k.unknown)
    assert int(new.built) == 6 and bool(new_cpl.exact)
    kept, kept_cpl = multigrid.refreshed(lay, new, jnp.asarray(7), 10, pos, k.idx, k.offdiag, k.diag, k.unknown)
    assert int(kept.built) == 6 and bool(kept_cpl.exact)
    due, _ = multigrid.refreshed(lay, new, jnp.asarray(16), 10, pos, k.idx, k.offdiag, k.diag, k.unknown)
    assert int(due.built) == 16


@pytest.mark.parametrize("table", ["full", "near"])
def test_dam_break_with_coupled_cycle_equals_product_cycle(table):
    """Also over the near table, whose Dirichlet (surface) columns change between the hierarchy's builds."""
    from mpsjax.simulate import run

    case = {"case": "mini", "particle_spacing": 0.01, "reference_height": 0.24,
            "tank": {"length": 0.4, "height": 0.4}, "fluid": {"blocks": [[0, 0, 0.12, 0.24]]},
            "time": {"dt": 5e-4, "end": 0.05, "output_every": 0.05},
            "probes": {"pressure": [{"name": "P1", "position": [0.0, 0.005]}]}}
    plain = run(load_config(case, ["multigrid.coupled=false", f"multigrid.sweep_table={table}"]))
    coupled = run(load_config(case, ["multigrid.coupled=true", f"multigrid.sweep_table={table}"]))
    assert coupled.model.multigrid.coupled and not plain.model.multigrid.coupled
    pp, pc = plain.probes["P1"], coupled.probes["P1"]
    assert np.max(np.abs(pp)) > 1000
    assert np.max(np.abs(pc - pp)) < 1e-6 * np.max(np.abs(pp))
    assert np.array_equal(coupled.diagnostics["ppe_iterations"], plain.diagnostics["ppe_iterations"])


def test_near_table_sweeps_keep_the_single_resolution_cycle_spd_and_the_pcg_iterations():
    """Sweeps over the near table (K without its farthest pairs, K's diagonal) are a V-cycle of an SPD matrix:
    still a symmetric positive-definite preconditioner for PCG, about as strong, to the same pressure; coupled to
    the near-table K (A U P in stencil form) it is the same cycle with one near product fewer."""
    from mpsjax.kernel import weight

    model, pos, k = _system(dict(TANK, particle_spacing=0.02), perturb=0.2)
    lay = model.multigrid
    assert lay.coupled
    nbrs = model.search.allocate(pos)
    near = model.search.near_pairs(pos, nbrs)
    assert near.idx.shape[1] < 0.7 * k.idx.shape[1]  # fewer slots to read than K
    carrier = jnp.asarray(model.kind != 2)
    w = jnp.where(near.neighbour_values(carrier, fill=False), weight(near.r, model.c_lap.re), 0.0)
    sweeper = ppe.near_operator(near, w, 4 / (model.c_lap.lambda0 * model.c_lap.n0), k)
    n = k.diag.shape[0]
    v = jax.random.normal(jax.random.PRNGKey(5), (n,))
    kv = k.matvec(v)
    gap = float(jnp.linalg.norm(sweeper.matvec(v) - kv) / jnp.linalg.norm(kv))
    assert 1e-4 < gap < 0.1  # close to K, and not K
    hier = multigrid.build(lay, pos, k.idx, k.offdiag, k.diag, k.unknown)
    product = _dense(jax.jit(multigrid.make_preconditioner(lay, hier, k.matvec, k.diag, k.unknown,
                                                           sweep_matvec=sweeper.matvec)), n)
    assert np.allclose(product, product.T, atol=1e-10 * np.abs(product).max())
    assert np.linalg.eigvalsh(0.5 * (product + product.T)).min() > 0
    cpl = multigrid.coupling(lay, hier, sweeper.idx, sweeper.offdiag, k.diag, k.unknown)
    assert bool(cpl.exact)
    coupled = _dense(jax.jit(multigrid.make_preconditioner(lay, hier, k.matvec, k.diag, k.unknown, cpl,
                                                           sweep_matvec=sweeper.matvec)), n)
    assert np.allclose(coupled, product, rtol=0, atol=1e-12 * np.abs(product).max())
    f = jnp.where(k.unknown, jnp.sin(7 * pos[:, 0]) + 1.0, 0.0)

    def solve(sweep, c):
        pc = multigrid.make_preconditioner(lay, hier, k.matvec, k.diag, k.unknown, c, sweep_matvec=sweep)
        return ppe.solve(k, f, jnp.zeros(n), 1e-10, 500, pc)

    p_full, info_full = jax.jit(lambda: solve(None, None))()
    p_near, info_near = jax.jit(lambda: solve(sweeper.matvec, cpl))()
    assert bool(info_full.converged) and bool(info_near.converged)
    assert int(info_near.iterations) <= int(info_full.iterations) + 2
    np.testing.assert_allclose(np.asarray(p_near), np.asarray(p_full), atol=1e-8 * np.abs(np.asarray(p_full)).max())
