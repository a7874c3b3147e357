"""The `jaxcal` command line. Each subcommand lives in `jaxcal/_cli/<name>.py` with
`HELP`, `add_arguments(parser)` and `run(args)`. Only the command being run builds its
arguments (a command's options may come from the engine registry, which loads JAX), and
heavy imports happen inside `run`, so `--help` and the recorder start fast. Optional
module attributes: `DESCRIPTION`, `FORMATTER`, `USES_JAX = False` (no compilation cache,
no JAX), `PROGRAMS` (the `jaxcal._aot` programs it runs: the one run last starts loading in
a thread before the parser's imports) and `QUICK_EXIT = True` (its outputs are closed when
`run` returns, so `entry` may end the process without JAX's teardown).

Bad input ends with a one-line message on stderr and exit code 2 (no traceback);
`JAXCAL_DEBUG=1` shows the traceback. `KeyboardInterrupt` ends with exit code 130; a reader
that closes stdout early (`| head`) ends it quietly with 0.
"""

from __future__ import annotations

import argparse
import atexit
import importlib
import os
import re
import sys

from .errors import InputError

COMMANDS = ("simulate", "calibrate", "compare", "heading", "posterior", "batch",
            "record", "capture", "segment", "demo", "export", "apply", "store", "compass")


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse's own errors: one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; with `command`, only that subcommand's arguments are built (the others
    are listed with their help line; another command's `add_arguments` may import JAX for
    its choices)."""
    parser = _Parser(prog="jaxcal", description="Calibrate tri-axial magnetometers and accelerometers; tilt-compensated heading.")
    from . import __version__

    parser.add_argument("--version", action="version", version=f"jaxcal {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name in COMMANDS:
        mod = importlib.import_module(f"jaxcal._cli.{name}")
        p = sub.add_parser(name, help=mod.HELP, description=getattr(mod, "DESCRIPTION", mod.HELP),
                           formatter_class=getattr(mod, "FORMATTER", argparse.HelpFormatter))
        if command in (None, name):
            mod.add_arguments(p)
        p.set_defaults(_run=mod.run, _uses_jax=getattr(mod, "USES_JAX", True),
                       _quick_exit=getattr(mod, "QUICK_EXIT", False))
    return parser


# An axis mapping such as -Y+X+Z starts with "-", so argparse takes `--axes -Y+X+Z` for two
# options and fails with "expected one argument". No option name contains "+", so a token
# of this shape is always a value: glue it to the option before it (`--axes=-Y+X+Z`).
_AXIS_VALUE = re.compile(r"[+-][XYZ][+-][XYZ][+-][XYZ]", re.IGNORECASE)


def _glue_axis_values(argv: list[str]) -> list[str]:
    out: list[str] = []
    for a in argv:
        prev = out[-1] if out else ""
        if _AXIS_VALUE.fullmatch(a) and prev.startswith("--") and prev != "--" and "=" not in prev:
            out[-1] = f"{prev}={a}"
        else:
            out.append(a)
    return out


def _prefetch(command: str) -> None:
    """Start loading the compiled programs the command ran last (`jaxcal._aot.prefetch`)
    before the parser's imports: loading one takes ≈ 0.45 s and runs beside them."""
    programs = getattr(importlib.import_module(f"jaxcal._cli.{command}"), "PROGRAMS", ())
    if programs:
        from . import _aot
        from ._config import cache_dir

        d = cache_dir()
        for name in programs:
            _aot.prefetch(name, d)


#: Set by `main` when the command that ran allows `entry` to end the process at once.
_QUICK_EXIT = [False]


def entry() -> None:
    """The `jaxcal` program (the console script and `python -m jaxcal`): `main`, then exit.

    A command that sets `QUICK_EXIT` (it has written and closed its outputs when `run`
    returns) ends with `os._exit` once stdout/stderr are flushed and the atexit handlers
    have run: tearing down JAX's backend, its loaded programs and the modules takes
    0.2–0.4 s at exit, longer than a warm calibration's own work, and keeps nothing.
    Called in-process (`main`), nothing changes."""
    code = main()
    if _QUICK_EXIT[0]:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        except BrokenPipeError:
            code = _reader_went_away()
        atexit._run_exitfuncs()
        os._exit(code)
    sys.exit(code)


def main(argv=None) -> int:
    argv = _glue_axis_values(list(sys.argv[1:] if argv is None else argv))
    command = next((a for a in argv if not a.startswith("-")), None)
    if command in COMMANDS and not {"-h", "--help"} & set(argv):
        _prefetch(command)
    args = build_parser(command if command in COMMANDS else None).parse_args(argv)
    _QUICK_EXIT[0] = args._quick_exit
    if args._uses_jax:  # record and segment load no JAX at all (issue 16)
        from ._config import enable_compilation_cache

        enable_compilation_cache()
    try:
        code = args._run(args)
    except BrokenPipeError:  # before OSError, of which it is one
        return _reader_went_away()
    except (InputError, ValueError, OSError) as e:
        if os.environ.get("JAXCAL_DEBUG"):
            raise
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        print(f"jaxcal {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jaxcal {args.command}: interrupted", file=sys.stderr)
        return 130
    try:
        sys.stdout.flush()  # a reader that left early (`| head`) is seen here, or at exit
    except BrokenPipeError:
        return _reader_went_away()
    return int(code or 0)


def _reader_went_away() -> int:
    """The reader of stdout closed the pipe (`jaxcal heading ... | head -4`): what it wanted
    it has; end quietly with 0, as Unix tools do, without a second error when Python flushes
    stdout at exit."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return 0


if __name__ == "__main__":
    entry()
