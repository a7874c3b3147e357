"""Batch calibration of many units: one jit-compiled, vmapped computation over the unit axis.

    result = jaxcal.calibrate_batch(positions, reference, method="lm")   # positions (n, m, 3)
    result.vector        # (n, 9) parameters, model units (see `model.to_vector`)
    result.flag_names(i) # why unit i failed, e.g. ['not_converged']

Each unit is fitted by `solvers.solve` and described by `diagnostics.summary`, vmapped over
units, as `calibrate` does for one unit. The results agree with `calibrate` to the resolution
of each method, not bit for bit (vmapping changes the rounding; see `tests/test_batch.py`):
≤ 1e-10 in the solvers' normalised parameters (angles, scale factors, bias / |y|) for `lm`,
`gn`, `dogleg`, `bfgs` and `ellipsoid`; Thin-Shell compares values of σ, which resolve its
minimum only to ~1e-9 of the parameters, and agrees to that. A unit's result does not
depend on the chunk size, its neighbours or the number of devices (bit for bit).

What `diagnostics.check_inputs` refuses for one unit with an `InputError` becomes per-unit
*flags* here, computed inside the vmapped computation: a bad unit is flagged and replaced by
a benign stand-in problem before the solve, so that it neither raises, nor NaNs its
neighbours, nor holds the batch's loops at the step limit. Every input unit gets a result.

**Units with different numbers of positions** pass a `mask` (n, m) of the rows that count, or
a list of (m_i, 3) arrays (`pad_units` builds positions and mask). Masked rows are ignored by
every method; their contents do not matter (NaN is fine).

**Memory** stays bounded for any n: units are streamed through the device in chunks of
`chunk_size`; results go into preallocated numpy arrays (≈ 300 bytes per unit). `positions`
may be any array-like with `.shape` and slicing (a numpy array, a memmap, an HDF5 dataset or
an object that makes units on demand), so the inputs need not be in memory either.

**Devices**: each chunk's unit axis is split over all local JAX devices (a 1-D mesh) and each
device runs the jitted program on its shard. On a CPU, JAX makes one device unless told
otherwise, and one device runs one chunk at a time on (mostly) one core: for a batch, make
one CPU device per core before JAX's first computation — `jaxcal.use_cpu_cores()` (what
`jaxcal batch` does), `jax.config.update("jax_num_cpu_devices", N)` or
`XLA_FLAGS=--xla_force_host_platform_device_count=N` — ≈ 1.8× faster on 2 cores
(16 → 8–9 µs a unit: `python benchmarks/batch.py --devices 1` against its default).
Thin-Shell (`LAPACK_METHODS`) stays on one CPU device.

**Dask**: pass a `distributed.Client` as `client` and the chunks go to its workers, each
running the same jitted chunk function (`compute_chunk`); the results are identical to a
local run. Run workers with one thread each (`dask worker --nthreads 1`): JAX uses the
cores itself, and two JAX calls at once in one process can deadlock on jaxlib 0.10's CPU
LAPACK kernels.

Flags (`FLAGS`; a bit mask per unit in `BatchResult.flags`, names by `flag_names`):

| flag | meaning |
|---|---|
| `unreadable_input` | the unit's file could not be read (directory input); no fit |
| `too_few_positions` | fewer than 9 valid positions; no fit |
| `nonfinite_input` | a position is NaN or infinite (`drop_invalid=True` skips such rows instead); no fit |
| `reference_mismatch` | median \\|y\\| more than 20 % from the reference (other units?), or a reference that is not a positive number; no fit |
| `degenerate_geometry` | the positions lie on one plane or one cone (planarity below `PLANARITY_LIMIT`); no fit |
| `not_converged` | the solver stopped without converging (see the reason) |
| `nonfinite_result` | the fitted parameters or σ are NaN or infinite |
| `ill_conditioned` | Jacobian condition number above `QA.max_condition` (default `CONDITION_LIMIT`) |
| `weak_coverage` | fewer than `QA.min_per_quadrant` positions in some quadrant per axis (the paper's rule) |
| `qa_max_rmse`, `qa_max_sigma` | RMSE after (units) / σ after (units²) above the threshold |
| `qa_max_angle`, `qa_sf_range`, `qa_max_bias` | a parameter outside its production limit |

The first five are *refusals*: the unit is not fitted and its parameters, σ and RMSE after
are NaN (σ and RMSE before are still computed from its valid positions). The others keep the
fit. A unit passes when it has no flag.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from ..core import diagnostics as dg
from ..core import model
from ..errors import InputError
from ..core.model import MIN_POSITIONS
from ..core.solvers import METHODS, STATUS, Settings, compress, solve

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
)
#: Flags that mean the unit was not fitted.
REFUSALS = FLAGS[:5]
BIT = {name: 1 << i for i, name in enumerate(FLAGS)}
_REFUSED_MASK = sum(BIT[f] for f in REFUSALS)

#: Default units per jitted call (per device): measured on a 2-core CPU (benchmarks/batch.py),
#: larger chunks lose the cache and every unit pays for the slowest unit's loop.
CHUNK_PER_DEVICE = 512


# --- quality thresholds -------------------------------------------------------------------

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

    put("not_converged", fitted & (r.status != STATUS.index("converged")))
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
    units; `status` indexes `solvers.STATUS` (-1: not fitted); `flags` a bit mask over
    `FLAGS`; `coverage_*` the (3, 4) quadrant counts; `crb_sd` (n, 9) model units."""

    method: str
    thinshell_mode: str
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
    coverage_before: np.ndarray
    coverage_after: np.ndarray
    flags: np.ndarray
    qa: QA
    notes: dict = dataclasses.field(default_factory=dict)  # unit index → why it was not read

    def __len__(self):
        return len(self.unit)

    @property
    def params(self) -> model.Params:
        return model.from_vector(jnp.asarray(self.vector))

    @property
    def fitted(self) -> np.ndarray:
        return (self.flags & _REFUSED_MASK) == 0

    @property
    def converged(self) -> np.ndarray:
        return self.fitted & (self.status == STATUS.index("converged"))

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
            med, ref = float(self.median_norm[i]), float(self.reference[i])
            if not (math.isfinite(ref) and ref > 0):
                return f"refused: the reference must be a positive number, got {ref}"
            hint = f"; the data look like {dg.guess_units(med)}" if med > 0 else ""
            return (f"refused: median |y| {med:.6g} is more than {dg.REFERENCE_TOLERANCE:.0%} from the "
                    f"reference {ref:.6g}{hint}")
        if "degenerate_geometry" in f:
            return (f"refused: the positions lie on one plane or one cone (singular value ratio "
                    f"{float(self.planarity[i]):.2g}); add positions rotated about the other axes")
        return self._status_reason(int(self.status[i]))

    def _status_reason(self, code: int) -> str:
        from .calibration import _REASONS, _THINSHELL_REASONS

        status = STATUS[code]
        if self.method == "thinshell":
            return _THINSHELL_REASONS.get((self.thinshell_mode, status), _REASONS[status])
        return _REASONS[status]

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
        from .calibration import Calibration, crb_dict, report

        if not self.fitted[i]:
            raise ValueError(f"unit {self.unit[i]} was not fitted: {self.reason(i)}")
        v = self.vector[i]
        converged = bool(self.converged[i])
        reason = self.reason(i)
        diagnostics = report(self.method, reason, converged, v, self.coverage_before[i], self.coverage_after[i],
                             self.condition_number[i], self.planarity[i])
        crb = crb_dict(self.crb_sd[i])
        ev = int(self.evaluations[i])
        return Calibration(
            params=model.from_vector(jnp.asarray(v)), method=self.method, converged=converged, reason=reason,
            iterations=int(self.iterations[i]), evaluations=None if ev < 0 else ev,
            sigma_before=float(self.sigma_before[i]), sigma_after=float(self.sigma_after[i]),
            rmse_before=float(self.rmse_before[i]), rmse_after=float(self.rmse_after[i]),
            residuals=None, reference=float(self.reference[i]), n_positions=int(self.n_positions[i]),
            noise_sd=float(self.noise_sd[i]), noise_sd_source="given" if self.noise_sd_given else "residuals",
            crb_sd=crb, diagnostics=diagnostics,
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


# --- the per-unit computation -------------------------------------------------------------

def _filler(m: int) -> np.ndarray:
    """m unit directions (the 6 axes and 8 diagonals, repeated): the stand-in for masked
    rows and refused units. Well spread, so a stand-in unit converges at once."""
    d = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
                 + [[a, b, c] for a in (1, -1) for b in (1, -1) for c in (1, -1)], dtype=float)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d[np.arange(m) % len(d)]


def median_norms(y, mask) -> np.ndarray:
    """Median |y| over the valid, finite rows of each unit (NaN when there are none): the
    number `check_inputs` compares with the reference (the same arithmetic as its
    `np.median(np.linalg.norm(y, axis=1))`), computed on the host while the device works
    on the previous chunk; a median is a sort, which costs more per unit inside the vmapped
    program than here. Written per component: numpy's reductions over an axis of length 3
    cost more than the sort."""
    y = np.asarray(y, dtype=float)
    y0, y1, y2 = y[..., 0], y[..., 1], y[..., 2]
    use = np.asarray(mask, dtype=bool) & np.isfinite(y0) & np.isfinite(y1) & np.isfinite(y2)
    with np.errstate(invalid="ignore", over="ignore"):
        s = np.sort(np.where(use, np.sqrt(y0 * y0 + y1 * y1 + y2 * y2), np.inf), axis=-1)
    n = np.count_nonzero(use, axis=-1)
    i = np.arange(len(s))
    lo, hi = s[i, np.maximum((n - 1) // 2, 0)], s[i, n // 2]  # (m ≥ 9 rows: MIN_POSITIONS)
    return np.where(n > 0, (lo + hi) / 2, np.nan)


def _unit(y, mask, reference, noise_sd, med, *, method, settings, drop_invalid):
    """Check, sanitise, fit and describe one unit (vmapped over units); `med` is its
    `median_norms`."""
    m = y.shape[0]
    finite = jnp.all(jnp.isfinite(y), axis=-1)
    use = mask & finite
    n = jnp.sum(use)
    ref_ok = jnp.isfinite(reference) & (reference > 0)
    ref = jnp.where(ref_ok, reference, 1.0)
    fill = jnp.asarray(_filler(m)) * ref
    y0 = jnp.where(use[:, None], y, fill)  # NaN never enters any arithmetic below

    # What check_inputs refuses, as flags.
    too_few = n < MIN_POSITIONS
    nonfinite = jnp.any(mask & ~finite) if not drop_invalid else jnp.asarray(False)
    mismatch = ~ref_ok | ((n > 0) & ~(jnp.abs(med - ref) <= dg.REFERENCE_TOLERANCE * ref))
    pl = dg.planarity(y0, use)
    degenerate = ~too_few & ~(pl >= dg.PLANARITY_LIMIT)
    refused = too_few | nonfinite | mismatch | degenerate

    # A refused unit is replaced by a perfect sphere, which converges at once and so never
    # holds the batch's solver loops open.
    ys = jnp.where(refused, fill, y0)
    ms = use | refused
    problem = compress(ys, ref, ms)
    sol = solve(ys, ref, ms, problem=problem, method=method, settings=settings)
    sm = dg.summary(sol.vector, ys, ref, ms, noise_sd, problem)
    ident = model.Params.identity()
    nan = jnp.nan
    fit = lambda x: jnp.where(refused, nan, x)
    bits = (too_few * BIT["too_few_positions"] + nonfinite * BIT["nonfinite_input"]
            + mismatch * BIT["reference_mismatch"] + degenerate * BIT["degenerate_geometry"])
    return {
        "vector": fit(sol.vector),
        "status": jnp.where(refused, -1, sol.status).astype(jnp.int8),
        "iterations": jnp.where(refused, 0, sol.iterations).astype(jnp.int32),
        "evaluations": jnp.where(refused, -1, sol.evaluations).astype(jnp.int32),
        "n_positions": n.astype(jnp.int32),
        "sigma_before": jnp.where(ref_ok & (n >= 2), model.sigma(ident, y0, ref, use), nan),
        "rmse_before": jnp.where(ref_ok & (n >= 1), model.norm_rmse(ident, y0, ref, use), nan),
        "sigma_after": fit(sm["sigma_after"]),
        "rmse_after": fit(sm["rmse_after"]),
        "noise_sd": fit(sm["noise_sd"]),
        "crb_sd": fit(sm["crb_sd"]),
        "condition_number": fit(sm["condition_number"]),
        "planarity": jnp.where(n > 0, pl, nan),
        "median_norm": med,
        "coverage_before": jnp.where(refused, 0, sm["coverage_before"]).astype(jnp.int16),
        "coverage_after": jnp.where(refused, 0, sm["coverage_after"]).astype(jnp.int16),
        "flags": bits.astype(jnp.uint32),
    }


#: XLA options for the chunk program on CPU, each measured on 2 cores with 2 devices
#: (benchmarks/batch.py and A/B runs of the chunk program in one process):
#: without YNNPACK fusions the many small batched dots run ~20 % faster; XLA's older
#: element-wise emitters compile the unrolled small linear algebra ~15 % faster than its
#: fusion emitters (9.3 → 7.7 µs/unit); and with one device per core, Eigen's own threads
#: in each device's dots only contend. They change results by rounding only (measured ≤ 4e-16).
#: Debug options come and go between XLA releases: `cpu_compiler_options()` keeps the ones
#: this jaxlib accepts.
CPU_COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "", "xla_cpu_use_fusion_emitters": False,
                        "xla_cpu_multi_thread_eigen": False}
#: Methods whose chunk program calls LAPACK (tests/test_batch.py checks this list against
#: the compiled programs). On a CPU these run on one device: jaxlib 0.10's batched LAPACK
#: kernels split a batch over the host's thread pool and block until it is done, and with
#: several CPU devices sharing that pool they deadlock (seen on 2 cores with 2 devices at 8
#: units per device). The other methods' programs are LAPACK-free (`_linalg`) and use
#: every device.
LAPACK_METHODS = ("thinshell",)


def _is_cpu(devices) -> bool:
    return all(d.platform == "cpu" for d in devices)


@functools.lru_cache(maxsize=None)
def cpu_compiler_options() -> dict:
    """The `CPU_COMPILER_OPTIONS` this jaxlib's CPU compiler knows (an unknown one is an
    error at compile time): each is tried once on a trivial program."""
    known = {}
    for k, v in CPU_COMPILER_OPTIONS.items():
        try:
            jax.jit(lambda x: x + 1, compiler_options={k: v}).lower(1.0).compile()
        except Exception:  # noqa: BLE001  (jaxlib raises its own runtime error types)
            continue
        known[k] = v
    return known


@functools.lru_cache(maxsize=None)
def _unit_function(method: str, settings: Settings, drop_invalid: bool, cpu: bool):
    """`_unit` vmapped over units and jitted (one program, run on each device's shard). Its
    outputs come packed into two arrays (`_pack`): fewer device-to-host copies per chunk."""
    f = jax.vmap(functools.partial(_unit, method=method, settings=settings, drop_invalid=drop_invalid))
    return jax.jit(lambda *a: _pack(f(*a)), compiler_options=cpu_compiler_options() if cpu else None)


def _columns(kind):
    """(name, first column, width) of the `_OUTPUTS` packed into the float or int array."""
    cols, at = [], 0
    for k, (shape, dtype) in _OUTPUTS.items():
        if (np.dtype(dtype).kind == "f") == (kind == "f"):
            w = int(np.prod(shape, dtype=int))
            cols.append((k, at, w))
            at += w
    return cols


def _pack(out: dict) -> tuple:
    n = out["flags"].shape[0]
    return tuple(jnp.concatenate([out[k].reshape(n, -1).astype(jnp.float64 if kind == "f" else jnp.int64)
                                  for k, _, _ in _columns(kind)], axis=1) for kind in ("f", "i"))


def _unpack(floats: np.ndarray, ints: np.ndarray) -> dict:
    res = {}
    for kind, a in (("f", floats), ("i", ints)):
        for k, at, w in _columns(kind):
            shape, dtype = _OUTPUTS[k]
            res[k] = a[:, at:at + w].reshape((len(a), *shape)).astype(dtype)
    return res


class _Sharded:
    """A chunk function over a 1-D mesh of devices: the unit axis of the inputs is split by
    a `NamedSharding` over the mesh, and each device runs the one-device program on its own
    shard (what `jax.shard_map` does; written out because optimistix/lineax fail under
    `jax.shard_map` in JAX 0.10: lineax compares output structures that carry the manual
    mesh's sharding with ones that do not). Each device stops its solver loops when its own
    units are done, and a unit's result does not depend on the device count or the chunk
    size (bit for bit, tested)."""

    def __init__(self, method, settings, drop_invalid, devices):
        from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

        self.fn = _unit_function(method, settings, drop_invalid, _is_cpu(devices))
        self.sharding = NamedSharding(Mesh(np.array(devices), ("units",)), P("units"))

    def launch(self, y, mask, reference, noise_sd):
        """Start the chunk on every device (asynchronous); `collect` waits for it. The
        median |y| of each unit is computed here, on the host, while the devices may still
        be running the previous chunk."""
        args = (y, mask, reference, noise_sd, median_norms(y, mask))
        placed = [jax.device_put(a, self.sharding) for a in args]
        shards = [sorted(x.addressable_shards, key=lambda s: s.index[0].start or 0) for x in placed]
        return [self.fn(*(s.data for s in per_device)) for per_device in zip(*shards)]

    @staticmethod
    def collect(outs) -> dict:
        host = jax.device_get(outs)
        return _unpack(*(np.concatenate([o[j] for o in host]) for j in range(2)))


def compute_chunk(y, mask, reference, noise_sd, *, method: str, settings: Settings, drop_invalid: bool,
                  devices=None) -> dict:
    """Run one chunk: y (c, m, 3), mask (c, m), reference and noise_sd (c,). Returns the
    per-unit outputs as numpy arrays. This is what a Dask worker runs (on its own devices)."""
    run = _Sharded(method, settings, drop_invalid, _devices_for(devices, len(y), method))
    return run.collect(run.launch(y, mask, reference, noise_sd))


def _devices_for(devices, chunk: int, method: str) -> tuple:
    """The devices a chunk of `chunk` units is sharded over: all of them when the chunk
    divides evenly (and the method may run on several CPU devices), else the first."""
    devices = tuple(jax.local_devices() if devices is None else devices)
    if chunk % len(devices) or (method in LAPACK_METHODS and _is_cpu(devices)):
        devices = devices[:1]
    return devices


def _units_per_call(chunk_size, devices) -> int:
    return chunk_size or CHUNK_PER_DEVICE * len(devices)


# --- inputs -------------------------------------------------------------------------------

def pad_units(units) -> tuple[np.ndarray, np.ndarray]:
    """A list of (m_i, 3) arrays → positions (n, max m_i, 3) (padding NaN) and mask (n, m)."""
    arrays = [np.asarray(u, dtype=float).reshape(-1, 3) if np.size(u) else np.zeros((0, 3)) for u in units]
    m = max([len(a) for a in arrays], default=0)
    y = np.full((len(arrays), m, 3), np.nan)
    mask = np.zeros((len(arrays), m), bool)
    for i, a in enumerate(arrays):
        y[i, : len(a)] = a
        mask[i, : len(a)] = True
    return y, mask


def _per_unit(x, n, name) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim == 0:
        return np.full(n, float(a))
    if a.shape != (n,):
        raise InputError(f"{name} must be a number or one per unit ({n},), got shape {a.shape}")
    return a


def _next_chunk(n: int, chunk_size: int, n_dev: int) -> int:
    """Units per jitted call: `chunk_size` for long runs; for short ones the next power of
    two (≥ 8), so that small batches compile a few shapes, not one per size."""
    c = 8
    while c < n and c < chunk_size:
        c *= 2
    c = min(c, chunk_size)
    return -(-c // n_dev) * n_dev


_OUTPUTS = {  # name: (per-unit shape, dtype)
    "vector": ((9,), float), "status": ((), np.int8), "iterations": ((), np.int32),
    "evaluations": ((), np.int32), "n_positions": ((), np.int32), "sigma_before": ((), float),
    "rmse_before": ((), float), "sigma_after": ((), float), "rmse_after": ((), float),
    "noise_sd": ((), float), "crb_sd": ((9,), float), "condition_number": ((), float),
    "planarity": ((), float), "median_norm": ((), float), "coverage_before": ((3, 4), np.int16),
    "coverage_after": ((3, 4), np.int16), "flags": ((), np.uint32),
}


def calibrate_batch(positions, reference, *, method: str = "lm", mask=None, unit=None,
                    thinshell_mode: str = "default", settings: Settings | None = None, noise_sd=None,
                    drop_invalid: bool = False, qa: QA | None = None, chunk_size: int | None = None,
                    devices=None, client=None, progress: bool | None = None) -> BatchResult:
    """Calibrate many units at once.

    **Arguments:**
    - `positions`: (n, m, 3) raw readings (any array-like with `.shape` and slicing), or a
      list of (m_i, 3) arrays; `reference`: |y|, one number or one per unit (n,).
    - `method`, `thinshell_mode`, `settings`, `noise_sd` (one or per unit): as `calibrate`.
    - `mask`: (n, m) bool, the positions that count (for units with fewer positions).
    - `unit`: n names (default "0", "1", ...).
    - `drop_invalid`: skip NaN/infinite positions instead of refusing the unit.
    - `qa`: thresholds (`QA`; default: condition number and coverage checks only).
    - `chunk_size`: units per jitted call (default `CHUNK_PER_DEVICE` × devices).
    - `devices`: JAX devices to shard the unit axis over (default: all local devices).
    - `client`: a `distributed.Client`: run the chunks on its workers.
    - `progress`: a tqdm progress bar (default: for runs of more than a few chunks when
      stderr is a terminal).

    **Returns:** a `BatchResult`, one entry per input unit in input order. Bad units are
    flagged (see the module docstring), never raised.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    settings = dataclasses.replace(settings or Settings(), thinshell_mode=thinshell_mode)
    qa = qa or QA()
    if isinstance(positions, (list, tuple)):
        if mask is not None:
            raise ValueError("pass either a list of (m_i, 3) arrays or positions with a mask, not both")
        positions, mask = pad_units(positions)
    shape = tuple(getattr(positions, "shape", np.shape(positions)))
    if len(shape) != 3 or shape[2] != 3:
        raise InputError(f"positions must be (n_units, m, 3), got shape {shape}")
    n, m = shape[0], shape[1]
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (n, m):
            raise InputError(f"mask must be (n_units, m) = {(n, m)}, got {mask.shape}")
    reference = _per_unit(reference, n, "reference")
    noise = _per_unit(np.nan if noise_sd is None else noise_sd, n, "noise_sd")
    if noise_sd is not None and not np.all((noise > 0) & np.isfinite(noise)):
        raise ValueError("noise_sd must be positive and finite")
    unit = np.array([str(i) for i in range(n)] if unit is None else [str(u) for u in unit], dtype=object)
    if len(unit) != n:
        raise InputError(f"{len(unit)} unit names for {n} units")

    if chunk_size is not None and chunk_size < 1:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    if client is not None:  # the workers' devices are theirs: chunks as for one device
        devs = ()
        chunk = _next_chunk(n, chunk_size or CHUNK_PER_DEVICE, 1)
    else:
        devs = _devices_for(devices, 0, method)
        chunk = _next_chunk(n, _units_per_call(chunk_size, devs), len(devs))
    mp = max(m, MIN_POSITIONS)  # at least nine rows, so that a stand-in unit is a problem

    out = {k: np.empty((n, *s), d) for k, (s, d) in _OUTPUTS.items()}

    def load(start):
        stop = min(start + chunk, n)
        y = np.full((chunk, mp, 3), np.nan)
        msk = np.zeros((chunk, mp), bool)
        if stop > start:
            y[: stop - start, :m] = np.asarray(positions[start:stop], dtype=float)
            msk[: stop - start, :m] = True if mask is None else mask[start:stop]
        ref = np.ones(chunk)
        ref[: stop - start] = reference[start:stop]
        ns = np.full(chunk, np.nan)
        ns[: stop - start] = noise[start:stop]
        return stop, (y, msk, ref, ns)

    def store(start, stop, res):
        for k in out:
            out[k][start:stop] = res[k][: stop - start]

    kw = dict(method=method, settings=settings, drop_invalid=drop_invalid)
    starts = range(0, n, chunk)
    bar = _progress_bar(progress, n, len(starts))
    try:
        if client is not None:
            _run_dask(client, starts, load, store, kw, bar)
        else:
            run = _Sharded(method, settings, drop_invalid, _devices_for(devs, chunk, method))
            pending = None  # one chunk in flight while the previous one is copied out
            for start in starts:
                stop, args = load(start)
                outs = run.launch(*args)
                if pending is not None:
                    _finish(run, pending, store, bar)
                pending = (start, stop, outs)
            if pending is not None:
                _finish(run, pending, store, bar)
    finally:
        if bar is not None:
            bar.close()

    r = BatchResult(method=method, thinshell_mode=thinshell_mode, unit=unit, reference=reference,
                    noise_sd_given=noise_sd is not None, qa=qa, **out)
    r.flags |= qa_flags(r, qa)
    return r


def _finish(run, pending, store, bar):
    start, stop, outs = pending
    store(start, stop, run.collect(outs))
    if bar is not None:
        bar.update(stop - start)


def _run_dask(client, starts, load, store, kw, bar):
    """Chunks to the workers, a bounded number in flight; results stored as they come."""
    from distributed import as_completed

    nthreads = sum(client.nthreads().values()) or 1
    it = iter(starts)
    meta = {}
    ac = as_completed()

    def submit():
        start = next(it, None)
        if start is None:
            return
        stop, args = load(start)
        fut = client.submit(compute_chunk, *args, **kw, pure=False)
        meta[fut.key] = (start, stop)
        ac.add(fut)

    for _ in range(2 * nthreads):
        submit()
    for fut in ac:
        start, stop = meta.pop(fut.key)
        store(start, stop, fut.result())
        if bar is not None:
            bar.update(stop - start)
        fut.release()
        submit()


def _progress_bar(progress, n, n_chunks):
    if progress is None:
        progress = n_chunks > 4 and sys.stderr.isatty()
    if not progress:
        return None
    try:
        from tqdm.auto import tqdm
    except ImportError:
        raise ImportError("the progress bar needs tqdm: pip install tqdm (or pass progress=False)") from None
    return tqdm(total=n, unit="unit", desc="calibrating", file=sys.stderr)


# --- files --------------------------------------------------------------------------------

@dataclasses.dataclass
class BatchInput:
    """Many units read from files: `positions` (n, m, 3), `mask` (n, m), names `unit`, the
    sensor and its units, the number of invalid sample rows dropped, and `errors`
    {index: message} for units whose file could not be read."""

    positions: np.ndarray
    mask: np.ndarray
    unit: np.ndarray
    sensor: str | None
    units: str | None
    path: str
    dropped: int = 0
    errors: dict = dataclasses.field(default_factory=dict)


NPZ_KEYS = """NPZ input: `positions` (n, m, 3) float — or `acc` / `mag` (n, m, 3), chosen by
--sensor —; optional `mask` (n, m) bool (True: the position counts); optional `unit` (n,)
names (default 0 … n−1)."""


def read_batch(path, sensor: str | None = None, *, drop_invalid: bool = False) -> BatchInput:
    """Read many units from a CSV with a `unit` column (and optionally `position`: rows with
    one (unit, position) are averaged), a directory of per-unit CSV files (unit = file
    stem; a file that cannot be read becomes an `unreadable_input` unit), or an NPZ file
    (see `NPZ_KEYS`). Sensor columns as in `jaxcal.files.io`. With `drop_invalid` NaN/infinite
    sample rows are left out before averaging; otherwise they stay, and flag their unit."""
    path = os.fspath(path)
    if os.path.isdir(path):
        return _read_directory(path, sensor, drop_invalid)
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file or directory")
    if path.lower().endswith(".npz"):
        return _read_npz(path, sensor)
    from ..files.io import read_table

    table = read_table(path)
    names, xyz, sensor, units, dropped = _table_units(table, sensor, drop_invalid, _stem(path))
    y, mask = pad_units(xyz)
    return BatchInput(y, mask, np.array(names, dtype=object), sensor, units, path, dropped)


def _stem(path):
    return os.path.splitext(os.path.basename(os.path.normpath(path)))[0]


def _table_units(table, sensor, drop_invalid, default_name):
    """(names, list of (m_i, 3), sensor, units, dropped) of one table; units in order of
    first appearance, positions within a unit too. A unit all of whose rows are dropped
    keeps its name, with no positions."""
    from ..files.io import group_mean, sensor_columns

    cols, sensor, units = sensor_columns(table, sensor)
    values = table.numeric(cols)
    names = table.text("unit") if table.has("unit") else np.full(len(values), default_name, dtype=object)
    uniq, first, u_idx = np.unique(names, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    u_idx = rank[u_idx.reshape(-1)]
    keep = np.all(np.isfinite(values), axis=1) if drop_invalid else np.ones(len(values), bool)
    u_idx, values = u_idx[keep], values[keep]
    if table.has("position"):
        pos = table.numeric(["position"])[keep, 0]
        p_vals, p_idx = np.unique(pos, return_inverse=True)
        keys, values, _ = group_mean(u_idx * len(p_vals) + p_idx.reshape(-1), values)
        u_idx = keys // len(p_vals)
    by_unit = np.argsort(u_idx, kind="stable")
    split = np.cumsum(np.bincount(u_idx, minlength=len(order)))[:-1]
    return list(uniq[order]), np.split(values[by_unit], split), sensor, units, int((~keep).sum())


def _read_directory(path, sensor, drop_invalid):
    from ..files.io import read_table

    files = sorted(f for f in os.listdir(path) if f.lower().endswith(".csv"))
    if not files:
        raise InputError(f"{path}: no .csv files in the directory")
    names, xyz, errors, dropped = [], [], {}, 0
    found_sensor = found_units = None
    for i, f in enumerate(files):
        stem = os.path.splitext(f)[0]
        try:
            table = read_table(os.path.join(path, f))
            _, parts, s, u, d = _table_units(table, sensor, drop_invalid, stem)
            if len(parts) != 1:
                raise InputError(f"{f}: a per-unit file must hold one unit, its unit column has {len(parts)}")
            xyz.append(parts[0])
            found_sensor, found_units = found_sensor or s, found_units or u
            dropped += d
        except InputError as e:
            xyz.append(np.zeros((0, 3)))
            errors[i] = str(e).splitlines()[0]
        names.append(stem)
    y, mask = pad_units(xyz)
    return BatchInput(y, mask, np.array(names, dtype=object), sensor or found_sensor,
                      found_units, path, dropped, errors)


def _read_npz(path, sensor):
    from ..files.io import SENSOR_UNITS

    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: not a readable NPZ file ({e})") from None
    with data:
        key = sensor if sensor in data.files else "positions"
        if key not in data.files:
            raise InputError(f"{path}: no 'positions' array (keys: {', '.join(data.files)}); {NPZ_KEYS}")
        y = np.asarray(data[key], dtype=float)
        if y.ndim != 3 or y.shape[2] != 3:
            raise InputError(f"{path}: '{key}' must be (n_units, m, 3), got shape {y.shape}")
        mask = np.asarray(data["mask"], dtype=bool) if "mask" in data.files else np.ones(y.shape[:2], bool)
        if mask.shape != y.shape[:2]:
            raise InputError(f"{path}: 'mask' must be {y.shape[:2]}, got {mask.shape}")
        try:
            names = data["unit"].astype(str) if "unit" in data.files else np.arange(len(y)).astype(str)
        except ValueError as e:  # object arrays need pickle, which is not loaded
            raise InputError(f"{path}: 'unit' must be an array of strings or numbers ({e})") from None
        if names.shape != (len(y),):
            raise InputError(f"{path}: 'unit' must hold {len(y)} names, got shape {names.shape}")
    return BatchInput(y, mask, names.astype(object), sensor, SENSOR_UNITS.get(sensor), path)
