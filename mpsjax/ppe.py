"""Pressure Poisson equation: matrix-free MPS Laplacian, Dirichlet rows, preconditioned CG.

The PPE  <lap P>_i - rho alpha/dt^2 P_i = S_i  is solved in its negated, symmetric positive definite form K P = f
(K = -lap + rho alpha/dt^2, f = -S) over the unknowns (fluid and wall particles that are not on the free surface).
Free-surface rows are Dirichlet (P = 0) and dummy rows are identity, so one fixed-size vector holds everything.
The preconditioner is Jacobi or the multigrid V-cycle of `mpsjax.multigrid`. The Krylov loop is our own (it
reports iterations, which `jax.scipy.sparse.linalg.cg` does not) and is wrapped in `jax.lax.custom_linear_solve`,
so derivatives through the solve are implicit (another solve), not unrolled.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from mpsjax.neighbors import gather


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PoissonSystem:
    """K = diag - offdiag over a neighbour table; rows that are not unknowns are the identity."""

    idx: jnp.ndarray  # (N, K) neighbour table
    offdiag: jnp.ndarray  # (N, K) a w_ij for unknown i and unknown j, else 0
    diag: jnp.ndarray  # (N,) a sum_j w_ij + rho alpha/dt^2 for unknowns, 1 elsewhere
    unknown: jnp.ndarray  # (N,) bool

    def matvec(self, x: jnp.ndarray) -> jnp.ndarray:
        return self.diag * x - jnp.sum(self.offdiag * gather(x, self.idx), axis=1)


def assemble(idx: jnp.ndarray, w_lap: jnp.ndarray, coef: float, unknown: jnp.ndarray,
             counts: jnp.ndarray, shift: jnp.ndarray) -> PoissonSystem:
    """Build K from Laplacian weights `w_lap` (0 for dummy or absent neighbours), coef = 2d/(lambda0 n0).

    `counts` marks the neighbours that enter the diagonal (every non-dummy one, Dirichlet included); `shift`
    is the compressibility term rho alpha/dt^2 added to the unknowns' diagonal.
    """
    unk_j = gather(unknown, idx, fill=False)
    a_w = coef * w_lap
    offdiag = jnp.where(unknown[:, None] & unk_j, a_w, 0.0)
    diag = jnp.where(unknown, jnp.sum(jnp.where(counts, a_w, 0.0), axis=1) + shift, 1.0)
    return PoissonSystem(idx=idx, offdiag=offdiag, diag=diag, unknown=unknown)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class SolveInfo:
    iterations: jnp.ndarray  # int
    residual: jnp.ndarray  # true relative residual ||f - K P|| / ||f||
    converged: jnp.ndarray  # bool


def _pcg(matvec, b, x0, precondition, tol, maxiter):
    """Preconditioned CG; stops on ||r|| <= tol ||b|| (recursive residual) or maxiter."""
    bnorm2 = jnp.vdot(b, b)
    thresh = tol**2 * bnorm2
    r = b - matvec(x0)
    z = precondition(r)
    rz = jnp.vdot(r, z)

    def cond(c):
        _, r, _, _, _, k = c
        return (jnp.vdot(r, r) > thresh) & (k < maxiter)

    def body(c):
        x, r, z, p, rz, k = c
        q = matvec(p)
        alpha = rz / jnp.vdot(p, q)
        x = x + alpha * p
        r = r - alpha * q
        z = precondition(r)
        rz_new = jnp.vdot(r, z)
        p = z + (rz_new / rz) * p
        return x, r, z, p, rz_new, k + 1

    x, *_, k = jax.lax.while_loop(cond, body, (x0, r, z, z, rz, jnp.asarray(0)))
    return x, k


def _start(system: PoissonSystem, f, x0, precondition):
    """Right-hand side and warm start on the unknowns only; Jacobi unless a preconditioner is given."""
    f = jnp.where(system.unknown, f, 0.0)
    x0 = jax.lax.stop_gradient(jnp.where(system.unknown, x0, 0.0))
    if precondition is None:
        precondition = jacobi(jax.lax.stop_gradient(system))
    return f, x0, precondition


def _info(system: PoissonSystem, f, p, iters, tol) -> SolveInfo:
    """True relative residual after a solve; converged when it meets the tolerance (allowing the rounding of
    the recursive residual)."""
    fnorm = jnp.sqrt(jnp.vdot(f, f))
    res = jnp.sqrt(jnp.sum((f - system.matvec(p)) ** 2))
    rel = jnp.where(fnorm > 0, res / jnp.where(fnorm > 0, fnorm, 1.0), res)
    return SolveInfo(iterations=iters, residual=jax.lax.stop_gradient(rel),
                     converged=jax.lax.stop_gradient(rel <= 10 * tol))


def jacobi(system: PoissonSystem) -> Callable:
    """Diagonal (Jacobi) preconditioner z = r / diag(K)."""
    inv_diag = 1.0 / system.diag
    return lambda r: inv_diag * r


def solve(system: PoissonSystem, f: jnp.ndarray, x0: jnp.ndarray, tol: float, maxiter: int,
          precondition: Callable | None = None):
    """Solve K P = f by PCG from the warm start x0; returns P and SolveInfo (iterations, true residual).

    `precondition` (r -> z, symmetric positive definite, built from a constant copy of K) defaults to Jacobi.
    """
    f, x0, precondition = _start(system, f, x0, precondition)

    def _solve(mv, b):
        return _pcg(mv, b, x0, precondition, tol, maxiter)

    def _tsolve(mv, b):  # K is symmetric; a cold start keeps the transposed solve independent of x0
        return _pcg(mv, b, jnp.zeros_like(b), precondition, tol, maxiter)

    p, iters = jax.lax.custom_linear_solve(system.matvec, f, _solve, _tsolve, symmetric=True, has_aux=True)
    return p, _info(system, f, p, iters, tol)


def solve_gmres(system: PoissonSystem, f: jnp.ndarray, x0: jnp.ndarray, tol: float, restart: int,
                maxiter: int, precondition: Callable | None = None):
    """Solve the asymmetric K P = f of a multiresolution model by restarted GMRES(restart), preconditioned by
    `precondition` (any r -> z, e.g. the multigrid V-cycle; Jacobi by default).

    Each cycle is one call of `jax.scipy.sparse.linalg.gmres` (maxiter=1, 'batched': `restart` Arnoldi steps);
    our loop around it stops on the true residual ||f - K P|| <= tol ||f|| or after maxiter Krylov steps and
    reports iterations = cycles x restart. Wrapped in `custom_linear_solve`; the transposed solve (derivatives)
    runs the same cycles on K^T.
    """
    f, x0, precondition = _start(system, f, x0, precondition)
    max_cycles = max(1, -(-maxiter // restart))

    def cycles(mv, b, x_start):
        thresh = tol * jnp.sqrt(jnp.vdot(b, b))

        def cond(c):
            _, res, k = c
            return (res > thresh) & (k < max_cycles)

        def body(c):
            x, _, k = c
            x, _ = jax.scipy.sparse.linalg.gmres(mv, b, x, tol=0.0, atol=0.0, restart=restart, maxiter=1,
                                                 M=precondition, solve_method="batched")
            return x, jnp.sqrt(jnp.sum((b - mv(x)) ** 2)), k + 1

        res0 = jnp.sqrt(jnp.sum((b - mv(x_start)) ** 2))
        x, _, k = jax.lax.while_loop(cond, body, (x_start, res0, jnp.asarray(0)))
        return x, k * restart

    p, iters = jax.lax.custom_linear_solve(system.matvec, f, lambda mv, b: cycles(mv, b, x0),
                                           lambda mv, b: cycles(mv, b, jnp.zeros_like(b)), has_aux=True)
    return p, _info(system, f, p, iters, tol)
