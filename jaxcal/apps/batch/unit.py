"""The per-unit computation of the batch (check, sanitise, fit, describe; vmapped) and the
program that runs a chunk of units on each device."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ...core import diagnostics as dg
from ...core import model
from ...core import problem as pb
from ...core.engines import AbstractEngine, robust
from ...core.model import MIN_POSITIONS
from ..checks import sphere_fits
from .result import BIT

#: Default units per jitted call (per device): measured on a 2-core CPU (benchmarks/batch.py),
#: larger chunks lose the cache and every unit pays for the slowest unit's loop.
CHUNK_PER_DEVICE = 512

_OUTPUTS = {  # name: (per-unit shape, dtype)
    "vector": ((9,), float), "status": ((), np.int8), "iterations": ((), np.int32),
    "evaluations": ((), np.int32), "n_positions": ((), np.int32), "sigma_before": ((), float),
    "rmse_before": ((), float), "sigma_after": ((), float), "rmse_after": ((), float),
    "noise_sd": ((), float), "crb_sd": ((9,), float), "condition_number": ((), float),
    "planarity": ((), float), "median_norm": ((), float), "radius": ((), float),
    "identifiability": ((9,), float), "coverage_before": ((3, 4), np.int16),
    "coverage_after": ((3, 4), np.int16), "flags": ((), np.uint32),
}


def _filler(m: int) -> np.ndarray:
    """m unit directions (the 6 axes and 8 diagonals, repeated): the stand-in for masked
    rows and refused units. Well spread, so a stand-in unit converges at once."""
    d = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
                 + [[a, b, c] for a in (1, -1) for b in (1, -1) for c in (1, -1)], dtype=float)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d[np.arange(m) % len(d)]


def median_norms(y, mask) -> np.ndarray:
    """Median |y| over the valid, finite rows of each unit (NaN when there are none), for
    the CSV and the benchmarks (the reference is checked against the fitted radius,
    `checks.sphere_fits`, since issue 14), computed on the host while the device works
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


def _unit(y, mask, reference, noise_sd, position_sd, med, radius=None, *, engine, drop_invalid):
    """Check, sanitise, fit and describe one unit (vmapped over units); `position_sd` the
    noise measured within its positions (NaN: unknown), which floors a robust engine's
    outlier test where `noise_sd` is NaN (as `calibrate`); `med` is its `median_norms`,
    `radius` its fitted sphere radius (`checks.sphere_fits`, what `check_inputs` compares
    with the reference; None: the traced sphere fit's)."""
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
    if radius is None:
        radius = pb.sphere_fit(y0, use)[1]
    pl = dg.planarity(y0, use)
    degenerate = ~too_few & ~(pl >= dg.PLANARITY_LIMIT)
    # The radius of a sphere through data on one plane means nothing: degenerate says it.
    mismatch = ~ref_ok | ((n > 0) & ~too_few & ~degenerate & ~(jnp.abs(radius - ref) <= dg.REFERENCE_TOLERANCE * ref))
    refused = too_few | nonfinite | mismatch | degenerate

    # A refused unit is replaced by a perfect sphere, which converges at once and so never
    # holds the batch's solver loops open.
    ys = jnp.where(refused, fill, y0)
    ms = use | refused
    problem = pb.compress(ys, ref, ms)
    sol, sm = robust.solve_and_summarise(engine, ys, ref, ms, noise_sd, problem, position_sd=position_sd)
    # Identifiability and plausibility at the fit, as calibrate's checks.check_identifiable.
    centre, rad = pb.sphere_fit(ys, ms)
    v0 = pb.initial_vector(ys, ref, ms, problem)
    rel = dg.identifiability(sol.vector, ys, ref, dg.identifiability_noise(v0, sol.vector, ys, ref, noise_sd, ms),
                             ms, problem, rad)
    not_identifiable = ~refused & ~(jnp.all(rel <= dg.IDENTIFY_LIMIT) & dg.plausible(sol.vector, centre, rad))
    ident = model.Params.identity()
    nan = jnp.nan
    fit = lambda x: jnp.where(refused | not_identifiable, nan, x)
    bits = (too_few * BIT["too_few_positions"] + nonfinite * BIT["nonfinite_input"]
            + mismatch * BIT["reference_mismatch"] + degenerate * BIT["degenerate_geometry"]
            + not_identifiable * BIT["not_identifiable"])
    return {
        "vector": fit(sol.vector),
        "status": jnp.where(refused | not_identifiable, -1, sol.status).astype(jnp.int8),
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
        "radius": radius,
        "identifiability": jnp.where(refused, nan, rel),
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
#: Engines whose chunk program calls LAPACK say so (`AbstractEngine.uses_lapack`;
#: tests/test_batch.py checks every registered engine against its compiled program). On a
#: CPU these run on one device: jaxlib 0.10's batched LAPACK kernels split a batch over the
#: host's thread pool and block until it is done, and with several CPU devices sharing that
#: pool they deadlock (seen on 2 cores with 2 devices at 8 units per device). The other
#: engines' programs are LAPACK-free (`_linalg`) and use every device.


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
def _unit_function(engine: AbstractEngine, drop_invalid: bool, cpu: bool):
    """`_unit` vmapped over units and jitted (one program, run on each device's shard). Its
    outputs come packed into two arrays (`_pack`): fewer device-to-host copies per chunk."""
    f = jax.vmap(functools.partial(_unit, engine=engine, drop_invalid=drop_invalid))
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

    def __init__(self, engine, drop_invalid, devices):
        from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

        self.fn = _unit_function(engine, drop_invalid, _is_cpu(devices))
        self.sharding = NamedSharding(Mesh(np.array(devices), ("units",)), P("units"))

    def launch(self, y, mask, reference, noise_sd, position_sd):
        """Start the chunk on every device (asynchronous); `collect` waits for it. The
        median |y| of each unit is computed here, on the host, while the devices may still
        be running the previous chunk."""
        args = (y, mask, reference, noise_sd, position_sd, median_norms(y, mask), sphere_fits(y, mask)[1])
        placed = [jax.device_put(a, self.sharding) for a in args]
        shards = [sorted(x.addressable_shards, key=lambda s: s.index[0].start or 0) for x in placed]
        return [self.fn(*(s.data for s in per_device)) for per_device in zip(*shards)]

    @staticmethod
    def collect(outs) -> dict:
        host = jax.device_get(outs)
        return _unpack(*(np.concatenate([o[j] for o in host]) for j in range(2)))


def compute_chunk(y, mask, reference, noise_sd, position_sd, *, engine: AbstractEngine, drop_invalid: bool,
                  devices=None) -> dict:
    """Run one chunk: y (c, m, 3), mask (c, m), reference, noise_sd and position_sd (c,). Returns the
    per-unit outputs as numpy arrays. This is what a Dask worker runs (on its own devices)."""
    run = _Sharded(engine, drop_invalid, _devices_for(devices, len(y), engine))
    return run.collect(run.launch(y, mask, reference, noise_sd, position_sd))


def _devices_for(devices, chunk: int, engine: AbstractEngine) -> tuple:
    """The devices a chunk of `chunk` units is sharded over: all of them when the chunk
    divides evenly (and the engine may run on several CPU devices), else the first."""
    devices = tuple(jax.local_devices() if devices is None else devices)
    if chunk % len(devices) or (engine.uses_lapack and _is_cpu(devices)):
        devices = devices[:1]
    return devices


def _units_per_call(chunk_size, devices) -> int:
    return chunk_size or CHUNK_PER_DEVICE * len(devices)
