"""The batch's results: per-unit flags, the QA thresholds, `BatchResult` and its CSV."""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from ...core import diagnostics as dg
from ...core import model
from ...core import status as st
from ...core.engines import AbstractEngine, Robust
from ...core.model import MIN_POSITIONS
from .. import checks

FLAGS = (
    "unreadable_input",
    "too_few_positions",
    "nonfinite_input",
    "reference_mismatch",
    "degenerate_geometry",
    "not_converged",
    "nonfinite_result",
    "ill_conditioned",
    "weak_coverage",
    "qa_max_rmse",
    "qa_max_sigma",
    "qa_max_angle",
    "qa_sf_range",
    "qa_max_bias",
    "not_identifiable",
)
#: Flags that mean the unit was not fitted (`not_identifiable`, issue 14, is fitted and
#: then withheld: appended last so that the other flags keep their bits).
REFUSALS = FLAGS[:5] + ("not_identifiable",)
BIT = {name: 1 << i for i, name in enumerate(FLAGS)}
_REFUSED_MASK = sum(BIT[f] for f in REFUSALS)


@dataclasses.dataclass(frozen=True)
class QA:
    """Production thresholds; `None` switches a check off. Angles in degrees, RMSE and bias
    in the data's units, σ in units², `max_sf_deviation` on |sf − 1|."""

    max_rmse: float | None = None
    max_sigma: float | None = None
    max_condition: float | None = dg.CONDITION_LIMIT
    min_per_quadrant: int | None = dg.MIN_PER_QUADRANT
    max_angle_deg: float | None = None
    max_sf_deviation: float | None = None
    max_bias: float | None = None

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"QA {f.name} must be a non-negative number or None, got {v!r}")


def qa_flags(r: "BatchResult", qa: QA) -> np.ndarray:
    """The flags that depend on the fit and the thresholds (vectorised over units)."""
    fitted = (r.flags & _REFUSED_MASK) == 0
    finite = fitted & np.all(np.isfinite(r.vector), axis=1) & np.isfinite(r.sigma_after)
    bits = np.zeros(len(r), np.uint32)

    def put(name, cond):
        bits[:] |= np.where(cond, BIT[name], 0).astype(np.uint32)

    put("not_converged", fitted & (r.status != st.NAMES.index("converged")))
    put("nonfinite_result", fitted & ~finite)
    if qa.max_condition is not None:
        put("ill_conditioned", finite & ~(r.condition_number <= qa.max_condition))
    if qa.min_per_quadrant:
        cov = np.where(finite[:, None, None], r.coverage_after, r.coverage_before)
        put("weak_coverage", fitted & (cov.min(axis=(1, 2)) < qa.min_per_quadrant))
    with np.errstate(invalid="ignore"):
        if qa.max_rmse is not None:
            put("qa_max_rmse", finite & (r.rmse_after > qa.max_rmse))
        if qa.max_sigma is not None:
            put("qa_max_sigma", finite & (r.sigma_after > qa.max_sigma))
        if qa.max_angle_deg is not None:
            put("qa_max_angle", finite & (np.degrees(np.abs(r.vector[:, :3])).max(axis=1) > qa.max_angle_deg))
        if qa.max_sf_deviation is not None:
            put("qa_sf_range", finite & (np.abs(r.vector[:, 3:6] - 1).max(axis=1) > qa.max_sf_deviation))
        if qa.max_bias is not None:
            put("qa_max_bias", finite & (np.abs(r.vector[:, 6:]).max(axis=1) > qa.max_bias))
    return bits


# --- the result ---------------------------------------------------------------------------

@dataclasses.dataclass
class BatchResult:
    """Per-unit results of `calibrate_batch`, as numpy arrays with the unit axis first.

    `vector` (n, 9) in model units (angles in radians; `params` gives a batched
    `model.Params`, `record(i)` the calibration JSON in its units); σ in units², RMSE in
    units; `status` holds codes of `status.Status` (-1: not fitted); `flags` a bit mask over
    `FLAGS`; `coverage_*` the (3, 4) quadrant counts; `crb_sd` (n, 9) model units."""

    engine: AbstractEngine
    unit: np.ndarray
    reference: np.ndarray
    vector: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    evaluations: np.ndarray
    n_positions: np.ndarray
    sigma_before: np.ndarray
    sigma_after: np.ndarray
    rmse_before: np.ndarray
    rmse_after: np.ndarray
    noise_sd: np.ndarray
    noise_sd_given: bool
    crb_sd: np.ndarray
    condition_number: np.ndarray
    planarity: np.ndarray
    median_norm: np.ndarray
    radius: np.ndarray  # the fitted sphere radius the reference is checked against (checks.sphere_fits)
    identifiability: np.ndarray  # (n, 9) CRB sd / plausible range at the fit (diagnostics.identifiability)
    coverage_before: np.ndarray
    coverage_after: np.ndarray
    flags: np.ndarray
    qa: QA
    notes: dict = dataclasses.field(default_factory=dict)  # unit index → why it was not read
    input_units: str | None = None  # 'counts': see calibrate_batch
    position_sd: np.ndarray | None = None  # (n,) what calibrate_batch was given (NaN: unknown)

    def __len__(self):
        return len(self.unit)

    @property
    def method(self) -> str:
        """The method written into the CSV and the JSON (the engine's name)."""
        return self.engine.name

    @property
    def params(self) -> model.Params:
        return model.from_vector(jnp.asarray(self.vector))

    @property
    def fitted(self) -> np.ndarray:
        return (self.flags & _REFUSED_MASK) == 0

    @property
    def converged(self) -> np.ndarray:
        return self.fitted & (self.status == st.NAMES.index("converged"))

    @property
    def ok(self) -> np.ndarray:
        """Units with no flag at all."""
        return self.flags == 0

    def flag_names(self, i) -> list[str]:
        f = int(self.flags[i])
        return [name for name in FLAGS if f & BIT[name]]

    def flag_counts(self) -> dict[str, int]:
        return {name: int(np.count_nonzero(self.flags & BIT[name])) for name in FLAGS
                if np.any(self.flags & BIT[name])}

    def with_qa(self, qa: QA) -> "BatchResult":
        """The same fits judged against other thresholds (no re-solve)."""
        keep = self.flags & np.uint32(_REFUSED_MASK)
        out = dataclasses.replace(self, qa=qa, flags=keep)
        out.flags = keep | qa_flags(out, qa)
        return out

    def reason(self, i) -> str:
        """Why unit i ended as it did, in the words of `calibrate` (or of its refusal)."""
        f = self.flag_names(i)
        if "unreadable_input" in f:
            return f"not read: {self.notes.get(i, 'the input could not be read')}"
        if "nonfinite_input" in f:
            return "refused: a position is NaN or infinite; remove those rows or skip them (drop_invalid, --drop-invalid)"
        if "too_few_positions" in f:
            return (f"refused: {int(self.n_positions[i])} valid position(s); the nine-parameter model needs "
                    f"at least {MIN_POSITIONS}")
        if "reference_mismatch" in f:
            rad, ref = float(self.radius[i]), float(self.reference[i])
            if not (math.isfinite(ref) and ref > 0):
                return f"refused: the reference must be a positive number, got {ref}"
            if not rad > 0:
                return "refused: the positions do not define a sphere"
            return "refused: " + checks.reference_message(rad, ref)
        if "degenerate_geometry" in f:
            return (f"refused: the positions lie on one plane or one cone (singular value ratio "
                    f"{float(self.planarity[i]):.2g}); add positions rotated about the other axes")
        if "not_identifiable" in f:
            rel = [float(x) for x in self.identifiability[i]]
            keys = [k for k, x in zip(model.PARAM_KEYS, rel) if not x <= dg.IDENTIFY_LIMIT]
            what = (f"do not determine {', '.join(f'{k} ({x:.3g})' for k, x in zip(model.PARAM_KEYS, rel) if k in keys)}"
                    f" (Cramér–Rao sd over its plausible range, limit {dg.IDENTIFY_LIMIT:g})" if keys
                    else "give a physically implausible fit")
            return f"refused: the positions {what}; " + checks._motion_hint(keys or ["sf_x", "sf_y", "sf_z"])
        return self._status_reason(int(self.status[i]))

    def _status_reason(self, code: int) -> str:
        return self.engine.reason(code)

    def reasons(self) -> np.ndarray:
        """`reason(i)` for every unit (fitted units share one text per status)."""
        out = np.empty(len(self), dtype=object)
        fitted = self.fitted
        for code in np.unique(self.status[fitted]):
            out[fitted & (self.status == code)] = self._status_reason(int(code))
        for i in np.flatnonzero(~fitted):
            out[i] = self.reason(i)
        return out

    def flag_strings(self) -> np.ndarray:
        """The `flags` column: each unit's flag names joined by ';' ('' for none)."""
        values, inverse = np.unique(self.flags, return_inverse=True)
        text = np.array([";".join(n for n in FLAGS if int(v) & BIT[n]) for v in values], dtype=object)
        return text[inverse.reshape(-1)]

    def mark_unreadable(self, errors: dict) -> None:
        """Flag units whose input could not be read ({index: message}; the message becomes
        the reason). In place."""
        for i, msg in errors.items():
            self.flags[i] = BIT["unreadable_input"]
            self.notes[i] = msg

    def calibration(self, i):
        """Unit i as a `Calibration` (the type `calibrate` returns; `residuals` is None: the
        batch keeps none). Not available for a unit that was not fitted."""
        from ..calibration import Calibration, crb_dict, report

        if not self.fitted[i]:
            raise ValueError(f"unit {self.unit[i]} was not fitted: {self.reason(i)}")
        v = self.vector[i]
        converged = bool(self.converged[i])
        reason = self.reason(i)
        diagnostics = report(self.engine.label, reason, converged, v, self.coverage_before[i], self.coverage_after[i],
                             self.condition_number[i], self.planarity[i], n_positions=int(self.n_positions[i]),
                             noise_given=self.noise_sd_given)
        ps = None if self.position_sd is None else float(self.position_sd[i])
        if ps is not None and math.isfinite(ps) and isinstance(self.engine, Robust):
            diagnostics["position_sd"] = ps  # as calibrate's: what the outlier test was floored by
        crb = crb_dict(self.crb_sd[i])
        ev = int(self.evaluations[i])
        return Calibration(
            params=model.from_vector(jnp.asarray(v)), method=self.method, converged=converged, reason=reason,
            iterations=int(self.iterations[i]), evaluations=None if ev < 0 else ev,
            sigma_before=float(self.sigma_before[i]), sigma_after=float(self.sigma_after[i]),
            rmse_before=float(self.rmse_before[i]), rmse_after=float(self.rmse_after[i]),
            residuals=None, reference=float(self.reference[i]), n_positions=int(self.n_positions[i]),
            noise_sd=float(self.noise_sd[i]), noise_sd_source="given" if self.noise_sd_given else "residuals",
            crb_sd=crb, diagnostics=diagnostics, input_units=self.input_units,
        )

    def record(self, i, *, sensor=None, units=None) -> dict:
        """The calibration JSON of unit i (the contract keys, `calibrate`'s extras, and
        `unit` and `flags`)."""
        return self.calibration(i).to_json(sensor=sensor, units=units, unit=str(self.unit[i]),
                                           flags=self.flag_names(i))

    def columns(self) -> dict[str, np.ndarray]:
        """The results CSV: one row per unit, columns `CSV_COLUMNS`."""
        deg = np.degrees(self.vector[:, :3])
        cols = {
            "unit": self.unit,
            "method": np.full(len(self), self.method, dtype=object),
            "converged": self.converged,
            "reason": self.reasons(),
            "sigma_before": self.sigma_before, "sigma_after": self.sigma_after,
            "rmse_before": self.rmse_before, "rmse_after": self.rmse_after,
        }
        for j, k in enumerate(model.PARAM_KEYS):
            cols[k] = deg[:, j] if j < 3 else self.vector[:, j]
        cols["n_positions"] = self.n_positions
        cols["flags"] = self.flag_strings()
        assert tuple(cols) == CSV_COLUMNS
        return cols


CSV_COLUMNS = ("unit", "method", "converged", "reason", "sigma_before", "sigma_after", "rmse_before",
               "rmse_after", *model.PARAM_KEYS, "n_positions", "flags")
