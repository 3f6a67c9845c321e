"""PPE: the matrix-free K is symmetric positive definite, PCG solves a manufactured system, gradients are implicit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from poisson_case import poisson_system

import mpsjax  # noqa: F401
from mpsjax import ppe
from mpsjax.config import load_config
from mpsjax.model import build_model

TINY = {"case": "t", "particle_spacing": 0.02, "reference_height": 0.2, "tank": {"length": 0.3, "height": 0.3},
        "fluid": {"blocks": [[0, 0, 0.3, 0.2]]}, "probes": {"pressure": []}}


@pytest.fixture(scope="module")
def system():
    cfg = load_config(TINY)
    model, state, params = build_model(cfg)
    return poisson_system(model, state.position, 1e-3)


def _dense(sys_):
    n = sys_.diag.shape[0]
    return np.stack([np.asarray(sys_.matvec(jnp.eye(n)[i])) for i in range(n)], axis=1)


def test_matrix_is_symmetric_positive_definite_with_identity_rows(system):
    sys_, unknown = system
    k = _dense(sys_)
    assert np.allclose(k, k.T, atol=1e-9 * np.abs(k).max())
    assert np.linalg.eigvalsh(k).min() > 0
    off = ~np.asarray(unknown)
    assert np.allclose(k[off][:, off], np.eye(off.sum()))
    assert unknown.sum() > 50 and off.sum() > 50


def test_pcg_solves_a_manufactured_system_and_reports_iterations(system):
    sys_, unknown = system
    rng = np.random.default_rng(0)
    p_true = jnp.where(unknown, jnp.asarray(rng.uniform(0, 1000, unknown.shape[0])), 0.0)
    f = sys_.matvec(p_true)
    p, info = ppe.solve(sys_, f, jnp.zeros_like(f), 1e-10, 1000)
    assert np.allclose(p, p_true, rtol=0, atol=1e-5)
    assert bool(info.converged) and float(info.residual) < 1e-9
    assert 5 < int(info.iterations) < 1000
    # warm start from the solution converges immediately
    _, info2 = ppe.solve(sys_, f, p_true, 1e-10, 1000)
    assert int(info2.iterations) <= 1


def test_iteration_cap_is_reported_as_not_converged(system):
    sys_, unknown = system
    f = jnp.where(unknown, 1.0, 0.0)
    _, info = ppe.solve(sys_, f, jnp.zeros_like(f), 1e-12, 3)
    assert int(info.iterations) == 3 and not bool(info.converged)


def test_gradient_through_the_solve_matches_the_adjoint(system):
    sys_, unknown = system
    f0 = jnp.where(unknown, 1.0, 0.0)
    c = jnp.where(unknown, jnp.linspace(0, 1, f0.shape[0]), 0.0)

    def loss(scale):
        p, _ = ppe.solve(sys_, scale * f0, jnp.zeros_like(f0), 1e-12, 2000)
        return jnp.vdot(c, p)

    g = jax.grad(loss)(2.0)
    fd = (loss(2.0 + 1e-3) - loss(2.0 - 1e-3)) / 2e-3
    assert float(g) == pytest.approx(float(fd), rel=1e-6)


def test_default_tolerance_keeps_dam_break_pressure_within_a_thousandth_of_rho_g_h():
    """The default PCG tolerance is chosen for the pressure it leaves (benchmarks/ppe_tolerance.py): on a flowing
    dam-break state the pressure stopped there is within 1e-3 rho g H of a solve to 1e-11, in fewer iterations."""
    from mpsjax.config import PressureConfig
    from mpsjax.simulate import run
    from mpsjax.step import make_substages

    case = {"case": "mini", "particle_spacing": 0.01, "reference_height": 0.24,
            "tank": {"length": 0.4, "height": 0.4}, "fluid": {"blocks": [[0, 0, 0.12, 0.24]]},
            "time": {"dt": 5e-4, "end": 0.15, "output_every": 0.05},
            "probes": {"pressure": [{"name": "P1", "position": [0.4, 0.005]}]}}
    state = run(load_config(case)).state  # the column has hit the far wall
    solved = {}
    for tol in (PressureConfig().tolerance, 1e-11):
        model, _, params = build_model(load_config(case, [f"pressure.tolerance={tol!r}"]))
        st = make_substages(model)
        nbrs = model.search.allocate(state.position)
        pred = st.predict(state, nbrs, params)
        prob = st.prepare(state, pred, model.search.allocate(pred.r_star), params)
        solved[tol] = st.solve(state, prob)
    (p, info), (p_ref, info_ref) = solved.values()
    rho_g_h = 997.0 * 9.81 * 0.24
    assert bool(info.converged) and int(info.iterations) < int(info_ref.iterations)
    assert float(jnp.max(jnp.abs(p_ref))) > 0.5 * rho_g_h
    assert float(jnp.max(jnp.abs(p - p_ref))) <= 1e-3 * rho_g_h


def _asymmetric(sys_):
    """The tiny tank's K with every off-diagonal entry scaled by its own factor in [0.7, 1]: asymmetric, still
    diagonally dominant (as the multiresolution K, whose border rows reach coarse unknowns by halves)."""
    rng = np.random.default_rng(1)
    scale = jnp.asarray(rng.uniform(0.7, 1.0, sys_.offdiag.shape))
    return ppe.PoissonSystem(idx=sys_.idx, offdiag=sys_.offdiag * scale, diag=sys_.diag, unknown=sys_.unknown)


def test_fgmres_solves_an_asymmetric_system_through_restarts_and_counts_its_steps(system):
    sys_, unknown = system
    k = _asymmetric(sys_)
    dense = _dense(k)
    assert np.abs(dense - dense.T).max() > 0.1 * np.abs(dense - np.diag(np.diag(dense))).max()
    rng = np.random.default_rng(0)
    p_true = jnp.where(unknown, jnp.asarray(rng.uniform(0, 1000, unknown.shape[0])), 0.0)
    f = k.matvec(p_true)
    p, info = ppe.solve_fgmres(k, f, jnp.zeros_like(f), 1e-10, 8, 2000)
    assert bool(info.converged) and float(info.residual) <= 1e-10 * 1.001
    np.testing.assert_allclose(np.asarray(p), np.asarray(p_true), rtol=0, atol=1e-5)
    steps = int(info.iterations)
    assert steps > 8  # it restarted
    p_jax, info_jax = ppe.solve_gmres(k, f, jnp.zeros_like(f), 1e-10, 8, 2000)
    assert bool(info_jax.converged) and int(info_jax.iterations) % 8 == 0
    assert steps <= int(info_jax.iterations)  # stops at the step, not at the end of the cycle
    # the Jacobi-preconditioned residual estimate is the true residual: one step fewer would not have met tol
    p_short, short = ppe.solve_fgmres(k, f, jnp.zeros_like(f), 1e-10, 8, steps - 1)
    assert float(short.residual) > 1e-10 and int(short.iterations) == steps - 1
    # the residual it reports (the loop's own, no product of its own) is the true one of the P it returns
    for q, inf in ((p, info), (p_short, short)):
        true = float(jnp.linalg.norm(jnp.where(unknown, f, 0.0) - k.matvec(q)) / jnp.linalg.norm(f))
        assert float(inf.residual) == pytest.approx(true, rel=1e-6)
    _, warm = ppe.solve_fgmres(k, f, p_true, 1e-10, 8, 2000)
    assert int(warm.iterations) == 0 and bool(warm.converged)


def test_fgmres_gradient_through_the_solve_matches_finite_differences(system):
    sys_, unknown = system
    k = _asymmetric(sys_)
    f0 = jnp.where(unknown, 1.0, 0.0)
    c = jnp.where(unknown, jnp.linspace(0, 1, f0.shape[0]), 0.0)

    def loss(scale):
        p, _ = ppe.solve_fgmres(k, scale * f0 + c, jnp.zeros_like(f0), 1e-12, 20, 4000)
        return jnp.vdot(c, p)

    g = jax.grad(loss)(2.0)
    fd = (loss(2.0 + 1e-3) - loss(2.0 - 1e-3)) / 2e-3
    assert float(g) == pytest.approx(float(fd), rel=1e-6)


def test_a_float32_near_operator_reads_float32_entries_and_gives_k_x_to_float32_rounding(system):
    """`multigrid.sweep_precision: float32`: the sweep operator's entries are float32, its product keeps x's dtype
    and differs from the float64 product by float32 rounding only (the preconditioner, not K, is rounded)."""
    system, _ = system
    unknown = system.unknown
    offdiag = jnp.where(unknown[:, None], system.offdiag, 0.0)
    full = ppe.NearOperator(idx=system.idx, offdiag=offdiag, diag=system.diag, unknown=unknown)
    low = ppe.NearOperator(idx=system.idx, offdiag=offdiag.astype(jnp.float32), diag=system.diag, unknown=unknown)
    x = jnp.asarray(np.random.default_rng(0).normal(size=unknown.shape), system.diag.dtype)
    exact, rounded = full.matvec(x), low.matvec(x)
    assert low.offdiag.dtype == jnp.float32 and rounded.dtype == x.dtype == jnp.float64
    scale = float(jnp.max(jnp.abs(system.diag * x)))
    gap = float(jnp.max(jnp.abs(rounded - exact)))
    assert 0.0 < gap < 1e-5 * scale  # rounded (not the float64 product), within float32 precision
