"""`Robust`: a robust fit by iteratively reweighted least squares (IRLS) around any engine
that works on the compressed problem (`LM`, `GaussNewton`, `Dogleg`, `BFGS`, `Optimistix`).

    Robust(inner=LM(), loss="cauchy")        # calibrate(..., robust="cauchy") builds this

Each round standardises the shared residuals rᵢ = |ŷᵢ|² − |y|² by their first-order sd
(`diagnostics.residual_sd_factor`) and by a robust scale (1.4826 × their median absolute
value: the noise sd an outlier cannot inflate), turns them into weights wᵢ = ψ(zᵢ)/zᵢ of the
`loss`, and re-fits the compressed problem of the weighted rows (φ(xᵢ)·√wᵢ, the same ten
residuals, `problem.Problem`) from the previous fit.

* `huber`: wᵢ = min(1, k/|zᵢ|); convex, an outlier keeps the pull of a k-σ residual.
* `cauchy`: wᵢ = 1 within ±k, beyond it a Cauchy tail 1/(1 + ((|zᵢ| − k)/k)²):
  redescending, an outlier loses its pull.

First, the outliers are searched as least trimmed squares: the `max_outliers` positions
whose removal lowers the studentised cost most. With at most `EXHAUSTIVE_MAX_SUBSETS`
subsets (1 330 for 21 positions) every one is ranked by its first-order cost drop about the
plain fit (`trimmed_cost_drop`, the hat-matrix formula) and the `REFIT_SUBSETS` best are
refitted; else a greedy backward elimination. A greedy search lets three 10–50 σ outliers
mask each other (it removed clean positions first in 5 % of such units,
benchmarks/robust.py); the exhaustive one does not. Then every removed position whose
prediction residual is within `REJECT_K` studentised sds returns, one at a time: the
smallest residual first, each judged at the refit with those already back. (The rms scale
of a fit that left out the largest residuals is biased low — about 0.73 of the noise sd
with 3 of 21 positions out, 0.88 with one — so each return rescales; returning all at once
left 1.3 % of clean units differing from the plain fit on seed 0 of benchmarks/robust.py,
one at a time 1.0 %.) The others are rejected for good. No position rejected: the answer
is the plain fit, bit for bit. Else IRLS rounds with the loss on the positions kept.

`k` is in units of the studentised noise sd; the loss acts only on the positions kept, so
on a unit where nothing is rejected — 99.0–99.7 % of clean 21-position units on
benchmarks/robust.py with the noise estimated, all 300 with the noise sd given
(`run_kept`'s `noise_sd`, what `calibrate(noise_sd=...)` or `position_sd=...` passes) —
the robust fit *is* the inner fit. Why a wrapper and not a registered method: it modifies
any compressed-problem engine, and the registry's tables assert the least-squares optimum,
which a robust fit by design is not.
"""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp

from .. import _linalg, model
from .. import problem as pb
from ._base import AbstractEngine, Solved
from .lm import LM

LOSSES = ("huber", "cauchy")


def _sd_factor(vector, y):
    from ..diagnostics import residual_sd_factor

    return residual_sd_factor(vector, y)


#: A position left out by the search returns when its prediction residual at the fit
#: without it is within this many studentised sds (the rms scale of that fit, on its own
#: degrees of freedom). Chosen on benchmarks/robust.py (300 units, seeds 0 and 1): 4.5
#: keeps 99.0–99.7 % of clean units exactly the plain fit and 95.3–96.3 % of displaced
#: units within 3 CRB sd; 5 lets more high-leverage outliers back (94.0 % within, clean
#: units differing 0.7 / 0.3 %), 5.5 more still (89.7–91.3 %, 0.3 / 0.0 %).
REJECT_K = 4.5
#: The search ranks every subset of `max_outliers` positions up to this many subsets (21
#: positions: 1 330; 36: 7 140), else it eliminates greedily (one refit per row and step) ...
EXHAUSTIVE_MAX_SUBSETS = 8000
#: Of the subsets ranked by their first-order cost drop (`trimmed_cost_drop`), this many
#: are refitted exactly.
REFIT_SUBSETS = 16
#: ... and only up to this many rows at all (above it, only the IRLS rounds: an outlier
#: among thousands of rows pulls the fit little).
ELIMINATE_MAX_ROWS = 128
#: 1 / Φ⁻¹(3/4): a median absolute deviation times this estimates a normal sd.
MAD_TO_SD = 1.4826


def _residuals_and_hat(vector, y, reference, mask, w):
    """The residuals rᵢ / (2|Mᵀŷᵢ|) at `vector` (masked rows 0) and X (9, m) = L⁻¹ Jᵀ with
    L Lᵀ = Jᵀ W J (J: their Jacobian in normalised parameters), so that the hat matrix of the
    weighted fit is √W Xᵀ X √W: hᵢⱼ = Jᵢ (JᵀWJ)⁻¹ Jⱼᵀ = Xᵢ·Xⱼ."""
    from ..diagnostics import residual_sd_factor

    f = residual_sd_factor(vector, y)
    ys = jnp.where(mask[:, None], y, 0.0)

    def res(u):
        return model.residuals(model.from_vector(pb.denormalise(u, reference)), ys, reference) / f

    u = pb.normalise(vector, reference)
    r = jnp.where(mask, res(u), 0.0)
    J = jnp.where(mask[:, None], jax.jacfwd(res)(u), 0.0)
    L = _linalg.cholesky(_linalg.gram(J * jnp.sqrt(w)[:, None]), rolled=True)
    return r, _linalg.solve_lower(L, J.T, rolled=True)


def trimmed_cost_drop(vector, y, reference, mask, subsets):
    """For each row of `subsets` (n, k) of position indices, how much the least-squares cost
    Σ rᵢ² falls when those positions are left out, to first order about the fit at `vector`:
    r_Sᵀ (I − H_SS)⁻¹ r_S (H the hat matrix; exact for a linear model). −inf where leaving
    them out leaves the fit undetermined (I − H_SS singular)."""
    r, X = _residuals_and_hat(vector, y, reference, mask, mask.astype(y.dtype))

    def drop(idx):
        XS = X[:, idx]
        A = jnp.eye(idx.shape[0], dtype=y.dtype) - XS.T @ XS
        z = _linalg.solve_lower(_linalg.cholesky(A), r[idx])
        d = jnp.sum(z * z)
        return jnp.where(jnp.isfinite(d), d, -jnp.inf)

    return jax.vmap(drop)(subsets)


def standardised_residuals(vector, y, reference, mask, w=None, scale="mad"):
    """Studentised residuals rᵢ / (2|Mᵀŷᵢ| · s · √(1 − hᵢ)) (masked rows 0) and the robust
    per-axis noise sd s: hᵢ is the leverage of position i in the (weighted, `w`) fit — with
    9 parameters and 21 positions it averages 0.43, so a raw residual hides half of an
    outlier — and s is 1.4826 × the median absolute studentised residual (which outliers
    do not inflate). All written out (`_linalg`): no LAPACK call per unit under vmap."""
    w = mask.astype(y.dtype) if w is None else jnp.where(mask, w, 0.0)
    r, X = _residuals_and_hat(vector, y, reference, mask, w)
    h = jnp.sum(X * X, axis=0)  # Jᵢ (JᵀWJ)⁻¹ Jᵢᵀ
    # A position in the fit: var rᵢ = 1 − wᵢhᵢ; one left out (w = 0): a prediction, 1 + hᵢ.
    v = jnp.where(w > 0, jnp.clip(1.0 - w * h, 1e-6, 1.0), 1.0 + h)
    t = jnp.where(mask, r / jnp.sqrt(v), 0.0)
    if scale == "mad":
        s = MAD_TO_SD * jnp.nanmedian(jnp.where(mask, jnp.abs(t), jnp.nan))
    else:  # the weighted rms, on m − 9 degrees of freedom: efficient once the outliers are out
        s = jnp.sqrt(jnp.sum(w * t * t) / jnp.maximum(jnp.sum(w) - 9, 1.0))
    return t / jnp.where(s > 0, s, 1.0), s


def weights(z, loss: str, k: float):
    """IRLS weights ψ(z)/z of standardised residuals `z`: exactly 1 within ±k (so that
    clean data are fitted by the plain least squares), beyond it Huber's k/|z| or a Cauchy
    tail 1/(1 + ((|z| − k)/k)²)."""
    a = jnp.abs(z)
    if loss == "huber":
        return jnp.where(a <= k, 1.0, k / jnp.where(a > 0, a, 1.0))
    return jnp.where(a <= k, 1.0, 1.0 / (1.0 + ((a - k) / k) ** 2))


def weighted_problem(y, problem: pb.Problem, w) -> pb.Problem:
    """The compressed problem of the rows weighted by w (m,): the ten residuals of Σ wᵢ rᵢ²."""
    F = pb.quadric_rows(y, problem.mask, problem.centre, problem.scale) * jnp.sqrt(w)[:, None]
    return problem._replace(L=_linalg.cholesky(_linalg.gram(F)))


def _return_z(v, y, ref, mask, w, noise_sd):
    """The studentised residuals that decide whether a left-out position returns. The scale
    is the rms of the fit without the left-out positions, on its m − k − 9 degrees of
    freedom (about 9–12 for 21 positions): its t-distributed tail rejects a clean position
    in 0.3–1.0 % of clean 21-position units (benchmarks/robust.py, seeds 0 and 1). With the
    noise sd known the scale is the larger of the two, so a clean position's residual has a
    normal tail (a too small given sd cannot make clean positions outliers; a too large one
    can only let outliers back). The outlier flags of `calibrate` divide by the given sd
    itself: they report, they do not decide the fit."""
    z, s = standardised_residuals(v, y, ref, mask, w, "rms")
    noise = jnp.asarray(noise_sd, dtype=y.dtype)
    return jnp.where(jnp.isfinite(noise) & (noise > 0), z * s / jnp.maximum(s, noise), z)


class Robust(AbstractEngine):
    """IRLS with `loss` ('huber' or 'cauchy', tuning `k` in robust noise sds) around `inner`
    (an engine on the compressed problem; not Thin-Shell or the ellipsoid fit), `rounds`
    re-weightings."""

    inner: AbstractEngine = LM()
    loss: str = "cauchy"
    k: float = 4.0
    rounds: int = 10
    max_outliers: int = 3

    def __check_init__(self):
        from .ellipsoid import Ellipsoid
        from .thinshell import ThinShell

        if self.loss not in LOSSES:
            raise ValueError(f"Robust: loss must be one of {', '.join(LOSSES)}, got {self.loss!r}")
        if not (isinstance(self.k, (int, float)) and self.k > 0):
            raise ValueError(f"Robust: k must be a positive number (robust noise sds), got {self.k!r}")
        if not (isinstance(self.max_outliers, int) and self.max_outliers >= 0):
            raise ValueError(f"Robust: max_outliers must be a non-negative integer, got {self.max_outliers!r}")
        if not (isinstance(self.rounds, int) and self.rounds >= 1):
            raise ValueError(f"Robust: rounds must be a positive integer, got {self.rounds!r}")
        if isinstance(self.inner, (ThinShell, Ellipsoid, Robust)) or not isinstance(self.inner, AbstractEngine):
            raise ValueError("Robust: inner must be an engine on the compressed problem (lm, gn, dogleg, bfgs or "
                             f"Optimistix(...)), got {getattr(self.inner, 'label', type(self.inner).__name__)}")

    @property
    def uses_lapack(self):
        return self.inner.uses_lapack

    @property
    def name(self) -> str:
        return self.inner.name

    @property
    def label(self) -> str:
        return f"{self.inner.label} (robust {self.loss}, k={self.k:g})"

    def reason(self, status) -> str:
        return self.inner.reason(status)

    def run(self, y, problem, init, intervals) -> Solved:
        return self.run_kept(y, problem, init, intervals)[0]

    def run_kept(self, y, problem, init, intervals, noise_sd=math.nan) -> tuple[Solved, jax.Array]:
        """`run`, and the mask of the positions the fit kept (the problem's mask less the
        rejected outliers): what the noise estimate and the CRB of a robust fit are
        computed on. `noise_sd` (per-axis sd of one position, NaN: unknown): when known,
        a left-out position's residual is judged against the larger of it and the fit's
        own scale (`_return_z`)."""
        mask = problem.mask
        ref = problem.reference
        first = self.inner.run(y, problem, init, intervals)

        def fit_w(w, start):
            return self.inner.run(y, weighted_problem(y, problem, w), start, intervals)

        # 1. The outliers as least trimmed squares (IRLS from the least-squares fit cannot
        # find them: with 9 parameters and 21 positions that fit spreads three outliers
        # over every residual): the `max_outliers` positions whose removal lowers the
        # studentised cost most.
        f = lambda v: model.residuals(model.from_vector(v), jnp.where(mask[:, None], y, 0.0), ref) / \
            _sd_factor(v, y)
        m = y.shape[0]
        real = mask.astype(y.dtype)
        k = self.max_outliers if m <= ELIMINATE_MAX_ROWS else 0

        def best(cand, start):
            """The fit of the candidate weights (rows of `cand`) of lowest cost, keeping ≥ 3
            degrees of freedom (else the weights `real` and `start` stand)."""
            vs = jax.vmap(lambda wc: fit_w(wc, start).vector)(cand)
            cost = jax.vmap(lambda vv, wc: jnp.sum(wc * f(vv) ** 2))(vs, cand)
            ok = (jnp.sum(cand, axis=1) >= 9 + 3) & jnp.all(jnp.isfinite(vs), axis=1)
            cost = jnp.where(ok, cost, jnp.inf)
            i = jnp.argmin(cost)
            go = jnp.isfinite(cost[i])
            return jnp.where(go, cand[i], real), jnp.where(go, vs[i], start)

        w, v = real, first.vector
        if k and math.comb(m, k) <= EXHAUSTIVE_MAX_SUBSETS:
            # Every subset ranked by its first-order cost drop; the `REFIT_SUBSETS` best
            # are refitted, and the lowest cost of those wins.
            subsets = jnp.asarray(list(itertools.combinations(range(m), k)), dtype=jnp.int32)
            drop = trimmed_cost_drop(v, y, ref, mask, subsets)
            top = subsets[jax.lax.top_k(drop, min(REFIT_SUBSETS, subsets.shape[0]))[1]]
            cand = real[None, :] * jnp.ones((top.shape[0], m), y.dtype).at[jnp.arange(top.shape[0])[:, None], top].set(0.0)
            w, v = best(cand, v)
        else:
            for _ in range(k):
                w, v = best(w[None, :] * (1.0 - jnp.eye(m, dtype=y.dtype)), v)
        # 2. Removed positions return one at a time, the smallest prediction residual first,
        # while it is within REJECT_K at the refit with those already back. The others are
        # outliers for good (weight 0: re-weighting alone would let them pull the fit back).
        for _ in range(k):
            z = _return_z(v, y, ref, mask, w, noise_sd)
            az = jnp.where(mask & (w == 0), jnp.abs(z), jnp.inf)
            i = jnp.argmin(az)
            back = az[i] <= jnp.maximum(self.k, REJECT_K)
            w = w.at[i].set(jnp.where(back, 1.0, w[i]))
            v = jnp.where(back, fit_w(w, v).vector, v)
        rejected = mask & (w == 0)
        # 3. IRLS with the loss on the positions kept: weights from the residuals
        # standardised by their scale, re-fits until the weights no longer change.
        z, _ = standardised_residuals(v, y, ref, mask, w, "rms")
        w1 = jnp.where(mask & ~rejected, weights(z, self.loss, self.k), 0.0)
        start = fit_w(w1, v)

        def round_(carry, _):
            sol, w_prev = carry
            z, _ = standardised_residuals(sol.vector, y, ref, mask, w_prev, "rms")
            w = jnp.where(mask & ~rejected, weights(z, self.loss, self.k), 0.0)
            nxt = fit_w(w, sol.vector)
            # Weights unchanged: the fit stands. A round that fails (not finite) keeps the
            # previous fit too.
            keep = jnp.all(w == w_prev) | ~jnp.all(jnp.isfinite(nxt.vector))
            out = jax.tree.map(lambda a, b: jnp.where(keep, b, a), nxt, sol)
            return (out._replace(iterations=sol.iterations + jnp.where(keep, 0, nxt.iterations)),
                    jnp.where(keep, w_prev, w)), None

        (sol, w_end), _ = jax.lax.scan(round_, (start, w1), None, length=self.rounds)
        # No position rejected: no outlier, and the answer is the plain fit, bit for bit.
        clean = ~jnp.any(rejected)
        return jax.tree.map(lambda a, b: jnp.where(clean, a, b), first,
                            sol._replace(iterations=first.iterations + sol.iterations)), mask & ~rejected




#: The summary entries of a robust fit taken from the positions it kept.
KEPT_SUMMARY_KEYS = ("noise_sd_estimate", "noise_sd", "crb_sd", "condition_number")


def solve_and_summarise(engine, y, reference, mask, noise_sd, problem, init=None, intervals=None,
                        position_sd=None):
    """`solve(engine, ...)` and `diagnostics.summary` of its fit, for `calibrate` and the
    batch alike. For a `Robust` engine the noise estimate, the CRB and the conditioning are
    those of the positions it kept (its rejected outliers would inflate the noise); σ, RMSE
    and the residuals stay those of every position. Its outlier test is floored by
    `noise_sd` (`run_kept`'s), or where that is NaN (not given) by `position_sd`, the noise
    measured within the positions (NaN or None: unknown)."""
    from ..diagnostics import summary
    from ._base import solve

    if not isinstance(engine, Robust):
        out = solve(engine, y, reference, mask=mask, init=init, problem=problem, intervals=intervals)
        return out, summary(out.vector, y, reference, mask, noise_sd, problem)
    test_sd = noise_sd if position_sd is None else jnp.where(jnp.isnan(noise_sd), position_sd, noise_sd)
    out, kept = engine.run_kept(y, problem, init, intervals, test_sd)
    sm = summary(out.vector, y, reference, mask, noise_sd, problem)
    on_kept = summary(out.vector, y, reference, kept, noise_sd, pb.compress(y, reference, kept))
    return out, {**sm, **{k: on_kept[k] for k in KEPT_SUMMARY_KEYS}}
