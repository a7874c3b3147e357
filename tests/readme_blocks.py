"""The README's output blocks, run and compared: a README that cannot go stale.

    python tests/readme_blocks.py --check     # what tests/test_readme.py does in CI
    python tests/readme_blocks.py --update    # rewrite the blocks with what the commands print now
    python tests/readme_blocks.py --update --bench   # the benchmark blocks too (slow)

A *session block* is a fenced block whose first line starts with `$ `: each `$ COMMAND`
line is followed by what the command prints (stdout and stderr, as a terminal shows them).
All session blocks run in order, in one scratch directory that holds copies of the bundled
`data/adis16405_*.csv` (as the README says) and links to `examples/` and `benchmarks/`, so
a later block may use a file an earlier one wrote. Comparison is exact for the text and to a
relative 1e-5 for the numbers in it (the last digits of a float differ between CPUs and
library builds; a number printed to six digits may round the other way), except for
timings: a number followed by a unit of time (s, ms, µs, us, min; also per unit, "s/unit")
is masked, and so is anything a block's directive masks. A directive is an HTML comment on
the line before the block:

* `<!-- readme: bench -->` — a benchmark (so is every block that runs `python benchmarks/`):
  its numbers are timings and ratios on a noisy machine, so it is regenerated with
  `--update --bench` and not compared (the check only makes sure the script exists);
* `<!-- readme: mask REGEX -->` — mask what REGEX matches in this block (e.g. a column of
  milliseconds);
* `<!-- readme: rtol X -->` — compare this block's numbers to a relative X (sampler output:
  an MCMC chain follows the last bits of every log-density, so its means and quantiles move
  by their Monte-Carlo error from one CPU to another).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import re
import shutil
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
TIME = re.compile(r"\d+(?:\.\d+)?(?:e[+-]?\d+)?(?=\s*(?:s|ms|µs|us|min)(?:/unit)?\b)")
DIRECTIVE = re.compile(r"<!--\s*readme:\s*(bench|mask\s+(.+?)|rtol\s+(\S+))\s*-->")
NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")
RTOL = 1e-5


class Block:
    def __init__(self, start: int, end: int, lines: list[str], directive: str | None):
        self.start, self.end, self.lines = start, end, lines  # README line indices of the fences
        self.bench = directive == "bench" or any(c.startswith("python benchmarks/") for c in self.commands())
        self.mask = re.compile(directive.split(None, 1)[1]) if directive and directive.startswith("mask") else None
        self.rtol = float(directive.split()[1]) if directive and directive.startswith("rtol") else RTOL

    def commands(self) -> list[str]:
        return [line[2:] for line in self.lines if line.startswith("$ ")]

    def normalised(self, lines: list[str]) -> list[str]:
        out = []
        for line in lines:
            if not line.startswith("$ "):
                line = TIME.sub("<t>", line)
                if self.mask is not None:
                    line = self.mask.sub("<masked>", line)
            out.append(line.rstrip())
        return out


def same(want: str, got: str, rtol: float) -> bool:
    """The lines agree: the same text around the numbers, and the numbers within `rtol`."""
    if NUMBER.sub("#", want) != NUMBER.sub("#", got):
        return False
    for a, b in zip(NUMBER.findall(want), NUMBER.findall(got)):
        x, y = float(a), float(b)
        if abs(x - y) > rtol * max(abs(x), abs(y)):
            return False
    return True


def blocks(text: str) -> list[Block]:
    lines = text.split("\n")
    found, i = [], 0
    while i < len(lines):
        if lines[i].startswith("```") and i + 1 < len(lines) and lines[i + 1].startswith("$ "):
            j = i + 1
            while not lines[j].startswith("```"):
                j += 1
            m = DIRECTIVE.search(lines[i - 1]) if i > 0 else None
            found.append(Block(i, j, lines[i + 1:j], m.group(1) if m else None))
            i = j
        i += 1
    return found


def scratch_dir() -> pathlib.Path:
    d = pathlib.Path(tempfile.mkdtemp(prefix="jaxcal-readme-"))
    for f in (ROOT / "data").glob("adis16405_*.csv"):
        shutil.copy(f, d / f.name)
    for sub in ("examples", "benchmarks"):  # `python examples/...` as from a clone
        (d / sub).symlink_to(ROOT / sub)
    return d


def run(block: Block, cwd: pathlib.Path, env: dict) -> list[str]:
    """The block as the commands print it now."""
    out = []
    for cmd in block.commands():
        proc = subprocess.run(["bash", "-c", cmd], cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True)
        out.append(f"$ {cmd}")
        out += proc.stdout.rstrip("\n").split("\n") if proc.stdout.strip() else []
    return out


def environment(cache: pathlib.Path) -> dict:
    env = dict(os.environ, JAXCAL_CACHE_DIR=str(cache), COLUMNS="100", PYTHONPATH=str(ROOT))
    env["PATH"] = os.path.dirname(sys.executable) + os.pathsep + env.get("PATH", "")
    return env


def check(text: str | None = None) -> list[str]:
    """Differences between the README's session blocks and what their commands print now
    (empty when the README is true)."""
    text = README.read_text() if text is None else text
    cwd = scratch_dir()
    env = environment(cwd / ".cache")
    problems = []
    try:
        for b in blocks(text):
            if b.bench:
                for cmd in b.commands():
                    script = re.search(r"python (\S+\.py)", cmd)
                    if script and not (ROOT / script.group(1)).exists():
                        problems.append(f"README line {b.start + 2}: {script.group(1)} does not exist")
                continue
            want, got = b.normalised(b.lines), b.normalised(run(b, cwd, env))
            if len(want) != len(got) or not all(same(w, g, b.rtol) for w, g in zip(want, got)):
                first = next(i for i, (w, g) in enumerate(zip(want + [""] * len(got), got + [""] * len(want)))
                             if not same(w, g, b.rtol))
                problems.append(f"README line {b.start + 2 + first}: the block of `{b.commands()[0]}` is stale:\n"
                                f"  README: {(want + [''])[min(first, len(want))]!r}\n"
                                f"  now:    {(got + [''])[min(first, len(got))]!r}\n"
                                "  (regenerate with: python tests/readme_blocks.py --update)")
    finally:
        shutil.rmtree(cwd, ignore_errors=True)
    return problems


def update(bench: bool) -> None:
    lines = README.read_text().split("\n")
    cwd = scratch_dir()
    env = environment(cwd / ".cache")
    try:
        out, last = [], 0  # in reading order: later blocks may use earlier blocks' files
        for b in blocks("\n".join(lines)):
            out += lines[last:b.start + 1]
            out += run(b, cwd, env) if (bench or not b.bench) else b.lines
            last = b.end
        out += lines[last:]
    finally:
        shutil.rmtree(cwd, ignore_errors=True)
    README.write_text("\n".join(out))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--check", action="store_true")
    g.add_argument("--update", action="store_true")
    ap.add_argument("--bench", action="store_true", help="with --update: re-run the benchmark blocks too")
    a = ap.parse_args()
    if a.update:
        update(a.bench)
        return 0
    problems = check()
    print("\n".join(problems) if problems else "README: every session block is what its commands print")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
