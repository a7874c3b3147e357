"""Small dense linear algebra (n ≤ 10) written out element by element.

jnp.linalg on a CPU calls LAPACK once per matrix: under `vmap` over thousands of units that
is a loop of tiny library calls (an SVD of a 10 × 9 matrix costs ≈ 8 µs a unit here, more
than a whole Levenberg–Marquardt solve). Written out as scalar expressions, the same
factorisations become a few fused element-wise loops over the unit axis when vmapped, and
the programs contain no LAPACK call at all (which is also what lets several CPU devices run
them side by side; see `jaxcal.apps.batch`). For one unit they are as exact as LAPACK's
(Cholesky and Householder QR are backward stable; `condition_number` is within 3e-4 of an
SVD here).

Matrices are jnp arrays of static shape. The factorisations' column steps are unrolled at
trace time, or with `rolled=True` a `lax.fori_loop` (`_steps`): the diagnostics use that,
so that the CLI's one-unit program is smaller (issue 13).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax


def _steps(n, step, carry, out, rolled, order=lambda i: i, axis=0):
    """Run step(j, carry) -> (carry, o) for j = order(0), …, order(n − 1); returns the last
    carry and the o's placed at index j along `axis` of an array like `out` (None: no o's).

    Unrolled at trace time (the default: straight-line code XLA fuses best, what the
    solvers' inner loops and the vmapped batch want), or `rolled` into a `lax.fori_loop`
    (one copy of the step in the program: for code run once per fit, the diagnostics, where
    the size of the program — what the CLI lowers, compiles and loads at each start —
    matters more than the loop's overhead)."""
    if rolled:
        def body(i, c):
            carry, acc = c
            j = order(i)
            carry, o = step(j, carry)
            if acc is None:
                return carry, None
            return carry, (acc.at[j].set(o) if axis == 0 else acc.at[:, j].set(o))

        return lax.fori_loop(0, n, body, (carry, out))
    outs = [None] * n
    for i in range(n):
        j = order(i)
        carry, outs[j] = step(j, carry)
    return carry, None if out is None else jnp.stack(outs, axis=axis)


def cholesky(A, rolled: bool = False):
    """Lower-triangular L with L Lᵀ = A, for a symmetric positive *semi*definite A.

    Column by column (outer-product form: n steps of vector operations). A pivot that is
    not positive (an exactly singular direction, up to rounding) gives a zero column
    instead of a NaN, so L Lᵀ = A + O(ε|A|) still holds: what a least-squares compression
    needs for data that fit a quadric exactly."""
    n = A.shape[0]
    idx = jnp.arange(n)

    def step(j, A):
        d = A[j, j]
        ok = d > 0
        col = jnp.where((idx >= j) & ok, A[:, j] / jnp.sqrt(jnp.where(ok, d, 1.0)), 0.0)
        return A - col[:, None] * col[None, :], col

    return _steps(n, step, A, jnp.zeros_like(A), rolled, axis=1)[1]


def _substitute(T, b, order, rolled):
    b = jnp.asarray(b, jnp.result_type(T, b))

    def step(j, b):
        xj = b[j] / T[j, j]
        return b - (T[:, j] if b.ndim == 1 else T[:, j][:, None]) * xj, xj

    return _steps(T.shape[0], step, b, jnp.zeros_like(b), rolled, order)[1]


def solve_lower(L, b, rolled: bool = False):
    """x with L x = b (L lower-triangular, nonzero diagonal); b may be a vector or a
    matrix of right-hand sides (one per column)."""
    return _substitute(L, b, lambda i: i, rolled)


def solve_upper(U, b, rolled: bool = False):
    """x with U x = b (U upper-triangular, nonzero diagonal); b a vector or a matrix."""
    n = U.shape[0]
    return _substitute(U, b, lambda i: n - 1 - i, rolled)


def cho_solve(L, b):
    """x with L Lᵀ x = b."""
    return solve_upper(L.T, solve_lower(L, b))


def spd_solve(A, b):
    """x with A x = b for a symmetric positive definite A (NaN when it is not)."""
    L = cholesky(A)
    return cho_solve(L, b)


def inverse_diagonal(A, rolled: bool = False):
    """diag(A⁻¹) of a symmetric positive definite A: Σ_k (L⁻¹)_{ki}² with A = L Lᵀ."""
    Linv = solve_lower(cholesky(A, rolled), jnp.eye(A.shape[0], dtype=A.dtype), rolled)
    return jnp.sum(Linv * Linv, axis=0)


def adjugate3(A):
    """(adj A, det A) of a 3 × 3 matrix: A⁻¹ = adj A / det A, by cross products of the rows."""
    r0, r1, r2 = A[0], A[1], A[2]
    adj = jnp.stack([jnp.cross(r1, r2), jnp.cross(r2, r0), jnp.cross(r0, r1)], axis=1)
    return adj, r0 @ jnp.cross(r1, r2)


def qr_r(A, rolled: bool = False):
    """R (n × n, upper) of A = Q R for an m × n matrix A (m ≥ n), by Householder
    reflections; |R x| = |A x| for every x."""
    m, n = A.shape
    idx = jnp.arange(m)

    def step(j, A):
        col = jnp.where(idx >= j, A[:, j], 0.0)
        norm = jnp.sqrt(jnp.sum(col * col))
        alpha = jnp.where(A[j, j] >= 0, -norm, norm)
        v = col - jnp.where(idx == j, alpha, 0.0)
        vv = jnp.sum(v * v)
        tau = jnp.where(vv > 0, 2.0 / jnp.where(vv > 0, vv, 1.0), 0.0)
        return A - tau * v[:, None] * jnp.sum(v[:, None] * A, axis=0)[None, :], None

    A = _steps(n, step, A, None, rolled)[0]
    return jnp.triu(A[:n])


def gram(F):
    """Fᵀ F. Products between the unrolled steps are left to dots on purpose: a dot is
    where XLA stops fusing, and without it XLA fuses the producer of a matrix into each
    of the many small kernels of an unrolled factorisation and recomputes it there
    (measured: a 36-row Gram matrix written as a sum, then a 10 × 10 Cholesky, 4× slower
    than with the dot)."""
    return F.T @ F


def matmul(A, B):
    """A @ B for small matrices, as a broadcast product and a sum rather than a dot: under
    vmap on a CPU a batched dot of 9 × 9 matrices costs ~2× the element-wise loop (one
    library call per matrix). Use it where the operands come out of element-wise code
    (see `gram` for where a dot is the better choice)."""
    return jnp.sum(A[:, :, None] * B[None, :, :], axis=1)


def largest_eigenvalue(S, squarings: int = 6):
    """λ_max of a symmetric positive semidefinite S by repeated squaring: S^(2^k) (traces
    normalised) is all but rank one along the top eigenvector, whose Rayleigh quotient
    in S is then exact to rounding unless the top two eigenvalues are within a factor
    ~ 1 + 2^-k of each other; the Rayleigh quotient's relative error is at most about
    2^-(k+1) / e, 0.3 % for k = 6, and far smaller unless eigenvalues crowd the top."""
    P = S
    for _ in range(squarings):
        P = P / jnp.trace(P)
        P = matmul(P, P)
    v = jnp.sum(P * jnp.sign(P[jnp.argmax(jnp.diagonal(P))])[None, :], axis=1)
    return jnp.sum(v * (S @ v)) / jnp.sum(v * v)


def condition_number(A, rolled: bool = False):
    """2-norm condition number σ_max / σ_min of an m × n matrix A (m ≥ n): R of a QR
    factorisation (same singular values), then the largest eigenvalues of Rᵀ R and of
    R⁻¹ R⁻ᵀ (`largest_eigenvalue`; R is inverted, never Rᵀ R, so nothing squares the
    conditioning). Agrees with an SVD to 1e-6 when the extreme singular values are well
    apart from their neighbours (tests/test_linalg.py) and to 3e-4 on calibration
    Jacobians, where they crowd; never above the true value. ∞ when A is rank deficient."""
    R = qr_r(A, rolled)
    Rinv = solve_upper(R, jnp.eye(R.shape[1], dtype=A.dtype), rolled)
    big = largest_eigenvalue(gram(R))
    small = largest_eigenvalue(gram(Rinv.T))
    cond = jnp.sqrt(big * small)
    return jnp.where(jnp.isfinite(cond), cond, jnp.inf)
