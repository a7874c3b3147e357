"""An on-disk cache of compiled JAX programs, for the CLI's start-up.

JAX's persistent compilation cache skips XLA compilation on a second run, but every run
still traces and lowers the program (≈ 1 s for the optimistix solvers; ≈ 0.2 s even for a
`jax.export`ed one), which dominates a command that takes milliseconds to compute. `call`
keeps the compiled executable itself (`jax.experimental.serialize_executable`) in the
cache directory, keyed on the function, its static settings, the argument shapes, the
versions of jax and jaxlib, the CPU and a hash of jaxcal's own source, so any change of
code, versions or machine misses the cache and compiles again. A warm call reads the file
and runs: no trace, no lowering. Only active when the CLI has switched the compilation
cache on (`_config.enable_compilation_cache`); the library path is plain `jax.jit`.

The files are pickles of XLA executables: loading one runs the code in it, so the cache
directory is trusted as the program itself is (it is the user's own cache directory).
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
import platform
import tempfile

import jax

_DIR: str | None = None
#: Executables already loaded by this process, by key (a second call neither reads nor loads).
_LOADED: dict = {}


def activate(cache_dir: str | None) -> None:
    global _DIR
    _DIR = None if cache_dir is None else os.path.join(cache_dir, "executables")


def active() -> bool:
    return _DIR is not None


@functools.cache
def _source_hash() -> str:
    h = hashlib.sha256()
    root = os.path.dirname(__file__)
    for dirpath, _, files in sorted(os.walk(root)):
        for f in sorted(files):
            if f.endswith(".py"):
                with open(os.path.join(dirpath, f), "rb") as fh:
                    h.update(fh.read())
    return h.hexdigest()


def _key(name, static, args) -> str:
    shapes = [(tuple(jax.numpy.shape(a)), str(jax.numpy.result_type(a))) for a in args]
    raw = repr((name, static, shapes, jax.__version__, getattr(jax.lib, "__version__", ""), platform.machine(),
                _cpu_flags(), jax.config.jax_enable_x64, _source_hash()))
    return hashlib.sha256(raw.encode()).hexdigest()[:32]


@functools.cache
def _cpu_flags() -> str:
    """The CPU's feature flags (an executable compiled for one CPU may not run on another)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return hashlib.sha256(line.encode()).hexdigest()[:16]
    except OSError:
        pass
    return platform.processor()


def call(name: str, jitted, args: tuple, static=()):
    """`jitted(*args)` (a `jax.jit` function returning a flat tuple of arrays) through the
    executable cache."""
    if _DIR is None:
        return jitted(*args)
    from jax.experimental import serialize_executable as se

    key = _key(name, static, args)
    if key in _LOADED:
        return _LOADED[key](*args)
    path = os.path.join(_DIR, key + ".xla")
    try:
        with open(path, "rb") as f:
            blob, in_tree, out_tree = pickle.load(f)
        compiled = se.deserialize_and_load(blob, in_tree, out_tree)
    except Exception:  # noqa: BLE001 — not cached yet, or unreadable: compile below
        compiled = None
    if compiled is not None:
        try:
            out = compiled(*args)
            _LOADED[key] = compiled
            return out
        except Exception:  # noqa: BLE001 — a stale or foreign file: compile afresh
            pass
    compiled = jitted.lower(*args).compile()
    _LOADED[key] = compiled
    try:
        blob = pickle.dumps(se.serialize(compiled))
        os.makedirs(_DIR, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=_DIR)
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.replace(tmp, path)
    except Exception:  # noqa: BLE001 — the cache is an optimisation; never fail a calibration for it
        pass
    return compiled(*args)
