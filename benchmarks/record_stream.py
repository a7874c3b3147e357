"""Sustained recording through the `stream` bridge on a pseudo-terminal at the ADIS16405's
full 819.2 samples/s: the emulator (a subprocess, paced in real time) sends N frames and
`jaxcal record` (another subprocess, as a user runs it) records them.

    python benchmarks/record_stream.py [--seconds 20]

Prints samples expected / received / lost (from the recorded sequence numbers), the CRC and
gap counters of the recorder's summary, the recorded rate against the bridge timestamps and
the wall clock, and how far the paced sender ever fell behind schedule (a pty blocks the
writer instead of dropping bytes, so a reader that cannot keep up shows as lag, not loss).
"""

from __future__ import annotations

import argparse
import csv
import os
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

RATE = 1 / (2 * 0.61035e-3)  # SMPL_PRD = 1: 819.2 samples/s


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=20.0)
    args = p.parse_args()
    n = int(round(args.seconds * RATE))
    env = {**os.environ, "JAXCAL_CACHE_DIR": "off"}
    emu = subprocess.Popen([sys.executable, "-m", "jaxcal.sim.emulator", "--bridge", "stream", "--rate", str(RATE),
                            "--loop", "--hold", "400", "--move", "100"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    path = emu.stdout.readline().strip()
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "rec.csv")
        t = time.monotonic()
        rec = subprocess.run([sys.executable, "-m", "jaxcal", "record", "--port", path, "--bridge", "stream",
                              "--out", out, "--count", str(n)], capture_output=True, text=True, env=env)
        wall = time.monotonic() - t
        emu.send_signal(signal.SIGINT)
        _, emu_err = emu.communicate(timeout=30)
        if rec.returncode:
            sys.exit(f"jaxcal record failed ({rec.returncode}): {rec.stderr.strip()}")
        with open(out, newline="") as f:
            rows = list(csv.reader(f))[1:]
    seq = np.array([int(r[1]) for r in rows])
    ts = np.array([float(r[0]) for r in rows])
    span = int(seq[-1] - seq[0] + 1) if len(seq) else 0
    lost = span - len(seq)
    lag = [ln for ln in emu_err.splitlines() if ln.startswith("sent ")]
    print(f"stream bridge on a pty at {RATE:.1f} samples/s for {args.seconds:g} s")
    print(f"  samples expected : {n}")
    print(f"  samples received : {len(seq)}")
    print(f"  samples lost     : {lost} (sequence numbers {seq[0]}..{seq[-1]}, "
          f"{int(np.count_nonzero(np.diff(seq) != 1))} discontinuities)")
    print(f"  recorder         : {rec.stdout.strip().replace(out, 'FILE')}")
    print(f"  recorded rate    : {(len(ts) - 1) / (ts[-1] - ts[0]):.2f} samples/s by the bridge clock; "
          f"wall clock {wall:.2f} s for {n / RATE:.2f} s of data (with the recorder's start-up)")
    if lag:
        print(f"  sender           : {lag[0]}")


if __name__ == "__main__":
    main()
