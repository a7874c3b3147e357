"""Every script in examples/ runs on the bundled data (issue 7); every example the issue
asks for (EXPECTED) must exist."""

from __future__ import annotations

import os
import pathlib
import re
import subprocess
import sys

import pytest
from conftest import HANG_GUARD_S

EXAMPLES = pathlib.Path(__file__).resolve().parent.parent / "examples"

#: The examples the issues ask for (7, and 19's differentiable one), and what each shows.
EXPECTED = {
    "calibrate_file.py": "jaxcal.calibrate",
    "compare_strategies.py": "jaxcal.calibrate (every method)",
    "posterior_corner.py": "jaxcal.apps.posterior (jaxcal posterior)",
    "batch_units.py": "jaxcal.apps.batch (jaxcal batch)",
    "record_from_serial.py": "jaxcal.device.recording and jaxcal.sim.emulator (jaxcal record)",
    "differentiable.py": "jaxcal.fit under jax.grad: heading sensitivity and a gradient-based design",
}


def _scripts():
    found = sorted(p.name for p in EXAMPLES.glob("*.py")) if EXAMPLES.is_dir() else []
    return sorted(set(found) | set(EXPECTED))


#: The examples that compile the most (a corner plot's chains, every method, derivatives, the
#: emulated serial line): in the slow run only.
SLOW_EXAMPLES = ("compare_strategies.py", "posterior_corner.py", "differentiable.py", "record_from_serial.py")


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow if n in SLOW_EXAMPLES else ())
                                  for n in _scripts()])
def test_example_runs(name, tmp_path):
    script = EXAMPLES / name
    assert script.exists(), f"examples/{name} is missing (it shows {EXPECTED[name]})"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True,
                          timeout=HANG_GUARD_S, env=env)
    assert proc.returncode == 0, f"{name} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
    assert proc.stdout.strip(), f"{name} printed nothing"
    CHECKS.get(name, lambda out: None)(proc.stdout)


def _design_lowers_the_heading_sd(out):
    m = re.search(r"random attitudes ([\d.]+) deg -> after \d+ gradient steps ([\d.]+) deg", out)
    assert m, out
    assert float(m.group(2)) < float(m.group(1)) / 2, m.group(0)


#: What an example's output must show, beyond running.
CHECKS = {"differentiable.py": _design_lowers_the_heading_sd}


@pytest.mark.slow
def test_calibrate_file_writes_a_loadable_calibration(tmp_path):
    import jaxcal

    proc = subprocess.run([sys.executable, str(EXAMPLES / "calibrate_file.py"), "--out", "m.json"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=HANG_GUARD_S)
    assert proc.returncode == 0, proc.stderr
    rec = jaxcal.load_calibration(tmp_path / "m.json")
    assert rec["sensor"] == "mag" and rec["units"] == "mG" and rec["n_positions"] == 21 and rec["converged"]


@pytest.mark.slow
def test_batch_units_input_file_gives_jaxcal_batch_the_same_results(tmp_path, run_cli):
    """`--input-out` writes the run as the one-CSV-with-a-unit-column input of `jaxcal batch`
    (the README's batch example); the CLI on it gives the example's own results."""
    proc = subprocess.run([sys.executable, str(EXAMPLES / "batch_units.py"), "--units", "12", "--input-out", "line.csv",
                           "--out", "example.csv"], cwd=tmp_path, capture_output=True, text=True, timeout=HANG_GUARD_S)
    assert proc.returncode == 0, proc.stderr
    code, _, stderr = run_cli("batch", tmp_path / "line.csv", "--sensor", "mag", "--reference", "481.25",
                              "--max-rmse", "0.5", "--out", tmp_path / "cli.csv")
    assert code == 1, stderr  # three units spoilt on purpose
    with open(tmp_path / "example.csv") as a, open(tmp_path / "cli.csv") as b:
        ours, theirs = a.read().splitlines(), b.read().splitlines()
    assert len(ours) == 13 and [r.split(",")[0] for r in ours[1:]] == [f"SN{1000 + i}" for i in range(12)]
    assert ours == theirs

