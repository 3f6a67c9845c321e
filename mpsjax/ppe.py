"""Pressure Poisson equation: matrix-free MPS Laplacian, Dirichlet rows, preconditioned CG.

The PPE  <lap P>_i - rho alpha/dt^2 P_i = S_i  is solved in its negated, symmetric positive definite form K P = f
(K = -lap + rho alpha/dt^2, f = -S) over the unknowns (fluid and wall particles that are not on the free surface).
Free-surface rows are Dirichlet (P = 0) and dummy rows are identity, so one fixed-size vector holds everything.
The preconditioner is Jacobi or the multigrid V-cycle of `mpsjax.multigrid`. The Krylov loop is our own (it
reports iterations, which `jax.scipy.sparse.linalg.cg` does not) and is wrapped in `jax.lax.custom_linear_solve`,
so derivatives through the solve are implicit (another solve), not unrolled. The asymmetric K of a
multiresolution model is solved by GMRES: cycles of `jax.scipy.sparse.linalg.gmres` (`solve_gmres`) or our
right-preconditioned GMRES (`solve_fgmres`), which stops at the Arnoldi step that meets the tolerance.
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


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class NearOperator:
    """K over the near sub-table (the pairs within max(re_pnd, re_grad, collision distance) + skin at its build),
    K's own diagonal: an approximate K for the V-cycle's fine-level sweeps. It leaves out the weights of K's
    farthest pairs (beyond that radius, within re_lap: about 3 % of the off-diagonal sum on a lattice) and reads
    about half the slots of a product. Fictitious neighbours (multiresolution) take the mean of their parents, as
    in K."""

    idx: jnp.ndarray  # (N, Kn) the near table, padded with N (N + F with fictitious neighbours)
    offdiag: jnp.ndarray  # (N, Kn) a w_ij of every non-dummy neighbour of an unknown row i, else 0
    diag: jnp.ndarray  # (N,) K's diagonal
    unknown: jnp.ndarray  # (N,) bool
    parents: jnp.ndarray | None = None  # (F, 2) of the fictitious neighbours, or None

    def matvec(self, x: jnp.ndarray) -> jnp.ndarray:
        """K x over the near table; the off-diagonal sum in the precision of `offdiag` (float32 reads half the
        bytes), the diagonal term in x's."""
        xm = jnp.where(self.unknown, x, 0.0).astype(self.offdiag.dtype)  # K's columns are the unknowns
        if self.parents is not None:
            xm = jnp.concatenate([xm, 0.5 * (xm[self.parents[:, 0]] + xm[self.parents[:, 1]])])
        return self.diag * x - jnp.sum(self.offdiag * gather(xm, self.idx), axis=1).astype(x.dtype)


def near_operator(pairs, w_lap: jnp.ndarray, coef, system: PoissonSystem, dtype=None) -> NearOperator:
    """The `NearOperator` of K = `system` from the near pairs and their Laplacian weights (0 at dummies); `coef`
    is 2d/(lambda0 n0), a number or one per row. `dtype` (default the weights') is that of the off-diagonal
    entries and of the products' neighbour sums (`multigrid.sweep_precision`)."""
    coef = jnp.asarray(coef)
    a_w = (coef[:, None] if coef.ndim == 1 else coef) * w_lap
    keep = system.unknown[:, None]
    if pairs.parents is None:  # K's entries: unknown rows and columns (the coupling reads them as they are)
        keep = keep & gather(system.unknown, pairs.idx, fill=False)
    offdiag = jnp.where(keep, a_w, 0.0)
    if dtype is not None:
        offdiag = offdiag.astype(dtype)
    return NearOperator(idx=pairs.idx, offdiag=offdiag, diag=system.diag, unknown=system.unknown,
                        parents=pairs.parents)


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


def _info(system: PoissonSystem, f, p, iters, tol, res=None) -> SolveInfo:
    """True relative residual after a solve; converged when it meets the tolerance (allowing the rounding of
    the recursive residual). `res`: ||f - K p||, where the solver already computed it (no product here)."""
    fnorm = jnp.sqrt(jnp.vdot(f, f))
    if res is None:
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


def _fgmres_cycle(matvec, precondition, x, r, beta, thresh, restart: int, limit):
    """One cycle of right-preconditioned (flexible) GMRES from x with residual r, |r| = beta > 0, at most
    min(restart, limit) Arnoldi steps.

    Arnoldi on K M by classical Gram-Schmidt done twice, the Hessenberg matrix reduced by Givens rotations as it
    grows, so |g_{k+1}| is the residual of the k-th iterate; with right preconditioning that is the true
    ||b - K x||, and the cycle stops as soon as it meets `thresh`. Z = M V is kept (one V-cycle per step, none
    at the end). Returns the new x and the number of Arnoldi steps taken.
    """
    m, dtype = restart, r.dtype
    basis = jnp.zeros((m + 1,) + r.shape, dtype).at[0].set(r / beta)
    search = jnp.zeros((m,) + r.shape, dtype)
    tri = jnp.zeros((m, m), dtype)  # R of the rotated Hessenberg matrix, column by column
    rot = jnp.zeros((m, 2), dtype)  # (cos, sin) of each Givens rotation
    g = jnp.zeros(m + 1, dtype).at[0].set(beta)

    def cond(c):
        k, err = c[0], c[1]
        return (k < m) & (k < limit) & (err > thresh)

    def body(c):
        k, _, basis, search, tri, rot, g = c
        z = precondition(basis[k])
        w = matvec(z)
        h = basis @ w  # rows past k are zero
        w = w - h @ basis
        h2 = basis @ w
        w = w - h2 @ basis
        h = h + h2
        hn = jnp.sqrt(jnp.vdot(w, w))
        basis = basis.at[k + 1].set(w / jnp.where(hn > 0, hn, 1.0))
        h = h.at[k + 1].set(hn)

        def rotate(i, h):
            a, b = h[i], h[i + 1]
            return h.at[i].set(rot[i, 0] * a + rot[i, 1] * b).at[i + 1].set(-rot[i, 1] * a + rot[i, 0] * b)

        h = jax.lax.fori_loop(0, k, rotate, h)
        d = jnp.hypot(h[k], h[k + 1])
        cs, sn = jnp.where(d > 0, h[k] / jnp.where(d > 0, d, 1.0), 1.0), jnp.where(d > 0, h[k + 1] / d, 0.0)
        rot = rot.at[k].set(jnp.stack([cs, sn]))
        tri = tri.at[:, k].set(h[:m].at[k].set(d).at[k + 1].set(0.0))  # k + 1 = m: dropped
        g = g.at[k + 1].set(-sn * g[k]).at[k].set(cs * g[k])
        return k + 1, jnp.abs(g[k + 1]), basis, search.at[k].set(z), tri, rot, g

    k, _, _, search, tri, _, g = jax.lax.while_loop(cond, body, (jnp.asarray(0), beta, basis, search, tri, rot, g))
    used = jnp.arange(m) < k
    tri = jnp.where(used[:, None] & used[None, :], tri, jnp.eye(m, dtype=dtype))  # unused steps: identity
    y = jax.scipy.linalg.solve_triangular(tri, jnp.where(used, g[:m], 0.0), lower=False)
    return x + y @ search, k


def solve_fgmres(system: PoissonSystem, f: jnp.ndarray, x0: jnp.ndarray, tol: float, restart: int,
                 maxiter: int, precondition: Callable | None = None):
    """Solve the asymmetric K P = f by right-preconditioned restarted GMRES(restart): our own Arnoldi loop.

    Why not `jax.scipy.sparse.linalg.gmres` (`solve_gmres`): it preconditions from the left, so it can only stop
    on the preconditioned residual ||M (f - K P)||, and it does not say how many steps it took; here the
    residual estimate inside a cycle is the true one, so a solve stops at the first Arnoldi step that meets
    ||f - K P|| <= tol ||f|| (checked again on the true residual after each cycle, which SolveInfo reports),
    counts its steps and takes at most `maxiter` of them, as PCG.
    Wrapped in `custom_linear_solve`; the transposed solve runs the same on K^T.
    """
    f, x0, precondition = _start(system, f, x0, precondition)

    def cycles(mv, b, x_start):
        thresh = tol * jnp.sqrt(jnp.vdot(b, b))

        def cond(c):
            _, _, res, steps = c
            return (res > thresh) & (steps < maxiter)

        def body(c):
            x, r, res, steps = c
            x, k = _fgmres_cycle(mv, precondition, x, r, res, thresh, restart, maxiter - steps)
            r = b - mv(x)
            return x, r, jnp.sqrt(jnp.vdot(r, r)), steps + k

        r0 = b - mv(x_start)
        x, _, res, steps = jax.lax.while_loop(cond, body, (x_start, r0, jnp.sqrt(jnp.vdot(r0, r0)), jnp.asarray(0)))
        return x, (steps, res)

    # the loop ends on the true residual of its x, so SolveInfo takes it from there instead of another product
    p, (iters, res) = jax.lax.custom_linear_solve(system.matvec, f, lambda mv, b: cycles(mv, b, x0),
                                                  lambda mv, b: cycles(mv, b, jnp.zeros_like(b)), has_aux=True)
    return p, _info(system, f, p, iters, tol, jax.lax.stop_gradient(res))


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
