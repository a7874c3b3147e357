"""The `jaxcal` command line. Each subcommand lives in `jaxcal/_cli/<name>.py` with
`HELP`, `add_arguments(parser)` and `run(args)`; heavy imports (JAX) happen inside `run`, so
`--help` is instant.

Bad input ends with a one-line message on stderr and exit code 2 (no traceback);
`JAXCAL_DEBUG=1` shows the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import sys

from .errors import InputError

COMMANDS = ("simulate", "calibrate", "compare", "heading", "posterior", "batch",
            "record", "capture", "segment", "demo", "compass")


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse's own errors: one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="jaxcal", description="Calibrate tri-axial magnetometers and accelerometers; tilt-compensated heading.")
    from . import __version__

    parser.add_argument("--version", action="version", version=f"jaxcal {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name in COMMANDS:
        mod = importlib.import_module(f"jaxcal._cli.{name}")
        p = sub.add_parser(name, help=mod.HELP, description=getattr(mod, "DESCRIPTION", mod.HELP))
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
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


def main(argv=None) -> int:
    argv = _glue_axis_values(list(sys.argv[1:] if argv is None else argv))
    args = build_parser().parse_args(argv)
    from ._config import enable_compilation_cache

    enable_compilation_cache()
    try:
        code = args._run(args)
    except (InputError, ValueError, OSError, KeyError) as e:
        if os.environ.get("JAXCAL_DEBUG"):
            raise
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        print(f"jaxcal {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jaxcal {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
