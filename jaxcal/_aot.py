"""An on-disk cache of exported (traced and lowered) JAX programs, for the CLI's start-up.

JAX's persistent compilation cache skips XLA compilation on a second run, but every run
still traces and lowers the program (≈ 1 s for the optimistix solvers), which dominates a
command that takes milliseconds to compute. `call` keeps the lowered program with
`jax.export` next to the compilation cache, keyed on the function, its static settings, the
argument shapes, the versions of jax and jaxlib, and a hash of jaxcal's own source, so any
change of code or versions misses the cache and re-exports. Only active when the CLI has
switched the compilation cache on (`_config.enable_compilation_cache`); the library path
is plain `jax.jit`.
"""

from __future__ import annotations

import functools
import hashlib
import os
import re
import tempfile

import jax

_DIR: str | None = None


def activate(cache_dir: str | None) -> None:
    global _DIR
    _DIR = None if cache_dir is None else os.path.join(cache_dir, "exported")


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
    raw = repr((name, static, shapes, jax.__version__, jax.lib.__version__ if hasattr(jax.lib, "__version__") else "",
                _source_hash()))
    return hashlib.sha256(raw.encode()).hexdigest()[:32]


def call(name: str, jitted, args: tuple, static=()):
    """`jitted(*args)` (a `jax.jit` function returning a flat tuple of arrays) through the
    export cache."""
    if _DIR is None:
        return jitted(*args)
    path = os.path.join(_DIR, _key(name, static, args) + ".jaxexport")
    try:
        with open(path, "rb") as f:
            exp = jax.export.deserialize(bytearray(f.read()))
        return exp.call(*args)
    except Exception:  # noqa: BLE001 — not cached yet, unreadable or damaged (flatbuffers raises struct.error): export below
        pass
    try:
        lowered = jitted.lower(*args)
        # A local cache keyed on the exact jax version: the custom calls' lack of a
        # cross-version compatibility guarantee does not matter here.
        targets = sorted(set(re.findall(r"custom_call @([\w.]+)", lowered.as_text())))
        checks = [jax.export.DisabledSafetyCheck.custom_call(t) for t in targets]
        exp = jax.export.export(jitted, disabled_checks=checks)(*args)
        blob = exp.serialize()
        os.makedirs(_DIR, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=_DIR)
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.replace(tmp, path)
        return exp.call(*args)
    except Exception:  # noqa: BLE001 — the cache is an optimisation; never fail a calibration for it
        return jitted(*args)
