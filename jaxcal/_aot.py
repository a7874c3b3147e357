"""An on-disk cache of exported (traced and lowered) and compiled JAX programs, for the
CLI's start-up.

JAX's persistent compilation cache skips XLA compilation on a second run, but every run
still traces and lowers the program (≈ 1 s for the optimistix solvers), which dominates a
command that takes milliseconds to compute. `call` keeps two files per program, keyed on
the function, its static settings, the argument shapes, the versions of jax and jaxlib and
a hash of jaxcal's own source, so any change of code or versions misses the cache:

* `exported/KEY.jaxexport`: the lowered program (`jax.export`), which a warm run compiles
  through JAX's persistent compilation cache (lowering its wrapper and hashing it for the
  cache key: ≈ 0.2 s for the calibration program, and LAPACK's set-up, which imports scipy);
* `executables/KEY-CPU.xla`: the compiled executable itself (`jax.experimental.
  serialize_executable`), which a warm run loads and runs with nothing traced, lowered or
  hashed (measured by `benchmarks/cli_startup.py`). Its key adds the host's CPU (an
  executable is compiled for the CPU's instruction set). Only for programs without custom
  calls: a LAPACK call needs the set-up that only the export path does.

Loading an executable takes ≈ 0.45 s (it grows with the program) and releases the GIL, so
the CLI starts loading the one a command used last (`prefetch`, named in `last/NAME`) in a
thread as soon as jax is imported, while the main thread imports the rest and reads the
input; the call that needs it waits for that load. A command whose program differs this
time (another shape, other settings) loads its own as before.

Only active when the CLI has switched the compilation cache on
(`_config.enable_compilation_cache`); the library path is plain `jax.jit`.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
import platform
import re
import tempfile
import threading

import jax

_DIR: str | None = None
_EXE_DIR: str | None = None
_LAST_DIR: str | None = None


def _dirs(cache_dir: str | None) -> tuple:
    """(exported, executables, last) directories under `cache_dir` (Nones without one)."""
    return tuple(None if cache_dir is None else os.path.join(cache_dir, d) for d in ("exported", "executables", "last"))


def activate(cache_dir: str | None) -> None:
    global _DIR, _EXE_DIR, _LAST_DIR
    _DIR, _EXE_DIR, _LAST_DIR = _dirs(cache_dir)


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


@functools.cache
def _cpu() -> str:
    """The host's CPU as far as compiled code cares: its architecture and feature flags."""
    flags = ""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith(("flags", "Features"))), "")
    except OSError:
        pass
    return hashlib.sha256(f"{platform.machine()} {platform.processor()} {flags}".encode()).hexdigest()[:16]


def _key(name, static, args) -> str:
    shapes = [(tuple(jax.numpy.shape(a)), str(jax.numpy.result_type(a))) for a in args]
    raw = repr((name, static, shapes, jax.__version__, jax.lib.__version__ if hasattr(jax.lib, "__version__") else "",
                _source_hash()))
    return hashlib.sha256(raw.encode()).hexdigest()[:32]


def _write(directory, name, blob) -> None:
    """`blob` to directory/name, atomically (a reader never sees half a file)."""
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory)
    with os.fdopen(fd, "wb") as f:
        f.write(blob)
    os.replace(tmp, os.path.join(directory, name))


def call(name: str, jitted, args: tuple, static=()):
    """`jitted(*args)` (a `jax.jit` function returning a flat tuple of arrays) through the
    export cache."""
    if _DIR is None:
        return jitted(*args)
    key = _key(name, static, args)
    exe = os.path.join(_EXE_DIR, f"{key}-{_cpu()}.xla")
    if os.path.exists(exe):
        try:
            out = jax.block_until_ready(_load(exe)(*args))  # errors surface here, not later
            _remember(name, exe)
            return out
        except Exception:  # noqa: BLE001 — unreadable or damaged: set aside, and the export path below
            _give_up(exe)
    path = os.path.join(_DIR, key + ".jaxexport")
    try:
        with open(path, "rb") as f:
            exp = jax.export.deserialize(bytearray(f.read()))
    except Exception:  # noqa: BLE001 — not cached yet, unreadable or damaged (flatbuffers raises struct.error): export below
        exp = None
    try:
        if exp is None:
            lowered = jitted.lower(*args)
            # A local cache keyed on the exact jax version: the custom calls' lack of a
            # cross-version compatibility guarantee does not matter here.
            targets = sorted(set(re.findall(r"custom_call @([\w.]+)", lowered.as_text())))
            checks = [jax.export.DisabledSafetyCheck.custom_call(t) for t in targets]
            exp = jax.export.export(jitted, disabled_checks=checks)(*args)
            _write(_DIR, key + ".jaxexport", exp.serialize())
        if "custom_call" in exp.mlir_module() or os.path.exists(exe + ".failed"):
            return exp.call(*args)
        return _compile_and_keep(exp, args, exe, name)
    except Exception:  # noqa: BLE001 — the cache is an optimisation; never fail a calibration for it
        return jitted(*args)


#: Executables loaded in this process, by file (loading one takes ≈ 0.5 s: `jaxcal segment`
#: calibrates the same shape many times).
_LOADED: dict = {}
#: Loads that `prefetch` started, by file.
_LOADING: dict = {}


def prefetch(name: str, cache_dir: str | None) -> None:
    """Start loading, in a thread, the executable that program `name` used last in
    `cache_dir` (if any): the CLI calls it before it imports the rest. The thread is not a
    daemon (the interpreter waits for it at exit: a load is not cut off inside XLA); a load
    that fails leaves nothing, and the call that needs the file loads it itself."""
    if cache_dir is None:
        return
    _, exe_dir, last_dir = _dirs(cache_dir)
    try:
        with open(os.path.join(last_dir, name)) as f:
            exe = os.path.join(exe_dir, f.read().strip())
    except OSError:
        return
    if exe in _LOADED or exe in _LOADING or not os.path.isfile(exe):
        return
    t = threading.Thread(target=_load_quietly, args=(exe,), name=f"jaxcal-prefetch-{name}")
    _LOADING[exe] = t
    t.start()


def _load_quietly(exe) -> None:
    try:
        _load(exe, prefetched=True)
    except Exception:  # noqa: BLE001 — `call` loads it again, and sets it aside if it fails there too
        pass


def _remember(name, exe) -> None:
    """`last/name` names `exe` (written only when it changes)."""
    if _LAST_DIR is None:
        return
    path, base = os.path.join(_LAST_DIR, name), os.path.basename(exe)
    try:
        with open(path) as f:
            if f.read() == base:
                return
    except OSError:
        pass
    try:
        _write(_LAST_DIR, name, base.encode())
    except OSError:
        pass


def _load(exe, prefetched=False):
    if not prefetched and exe in _LOADING:
        _LOADING.pop(exe).join()
    if exe not in _LOADED:
        from jax.experimental import serialize_executable

        with open(exe, "rb") as f:
            blob, in_tree, out_tree = pickle.loads(f.read())
        _LOADED[exe] = serialize_executable.deserialize_and_load(blob, in_tree, out_tree)
    return _LOADED[exe]


def _give_up(exe) -> None:
    """No executable file for this program from now on: the export path serves it."""
    _LOADED.pop(exe, None)
    try:
        os.remove(exe)
    except OSError:  # not there (never written), or not ours to remove
        pass
    try:
        _write(os.path.dirname(exe), os.path.basename(exe) + ".failed", b"")
    except OSError:
        pass


#: JAX's persistent-cache hits, counted by a `jax.monitoring` listener (`_compile_and_keep`).
_HITS = [0]


def _count_hit(event, **_):
    if event == "/jax/compilation_cache/cache_hits":
        _HITS[0] += 1


@functools.cache
def _listen() -> None:
    jax.monitoring.register_event_listener(_count_hit)


def _compile_and_keep(exp, args, exe, name):
    """Compile the exported program, keep its executable in `exe`, and run it.

    What jaxlib 0.10 serializes whole (found by trying): an executable compiled afresh and
    not yet run. One that has run fails to serialize ("`LessThan` is not serializable": the
    sort's comparator), and one that JAX's persistent cache *loaded* serializes without its
    kernels (the copy fails with "NOT_FOUND: Function ... not found" when run). So the
    executable is serialized before it first runs, and only when this compilation was not
    a hit of the persistent cache (`jax.monitoring` says which; a hit keeps nothing, and
    the next run takes the export path again, as fast as before executables were kept). The
    copy is loaded and run once, and kept only if it gives the same numbers; otherwise (and
    for any other failure) a `.failed` marker sends later runs down the export path."""
    from jax.experimental import serialize_executable

    _listen()
    hits = _HITS[0]
    compiled = jax.jit(exp.call).lower(*args).compile()
    fresh = _HITS[0] == hits
    blob = None
    if fresh:
        try:
            blob = pickle.dumps(serialize_executable.serialize(compiled))
        except Exception:  # noqa: BLE001 — an executable that cannot be kept
            _give_up(exe)
    out = jax.block_until_ready(compiled(*args))
    if blob is not None:
        try:
            again = jax.block_until_ready(serialize_executable.deserialize_and_load(*pickle.loads(blob))(*args))
            same = len(again) == len(out) and all(
                a.shape == b.shape and bool(jax.numpy.array_equal(a, b, equal_nan=True)) for a, b in zip(again, out))
            if not same:
                raise ValueError("the loaded executable gives other numbers")
            _write(_EXE_DIR, os.path.basename(exe), blob)
            _remember(name, exe)
        except Exception:  # noqa: BLE001 — not loadable, or not the same: the export path
            _give_up(exe)
    return out
