"""How soon `jaxcal record` opens its port, against the floor of starting Python and
importing pyserial, measured in the same run (issue 16: the recorder must not load JAX).

    python benchmarks/record_startup.py [--repeat 7]

A pseudo-terminal stands in for the serial port: the benchmark holds its master side and
sees the moment a process opens the slave (POLLHUP on the master clears). Measured, each
as the median of `--repeat` runs after one warm-up run:

- floor: `python -c "import serial"`, start to exit (the issue's floor);
- floor + open: `python -c` that imports pyserial, opens the port and waits for a byte,
  start to open;
- `jaxcal record --bridge stream --count 1`: start to open, and start to exit (one frame
  is sent once the port is open);
- for scale, `python -c "import jax"`, start to exit (what the recorder used to load first).

Goal: `jaxcal record` opens the port within 0.5 s of the floor.
"""

from __future__ import annotations

import argparse
import os
import select
import statistics
import subprocess
import sys
import tempfile
import time
import tty

ENV = {**os.environ, "JAXCAL_CACHE_DIR": "off"}


class Pty:
    def __init__(self):
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        os.close(slave)
        os.set_blocking(self.master, False)
        self.poll = select.poll()
        self.poll.register(self.master, select.POLLIN | select.POLLOUT)

    def opened(self) -> bool:
        ev = self.poll.poll(0)
        return bool(ev) and not ev[0][1] & select.POLLHUP

    def drain(self):
        try:
            while os.read(self.master, 4096):
                pass
        except OSError:
            pass


def time_to_exit(cmd) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, env=ENV, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def time_to_open(pty: Pty, cmd, frame: bytes | None = None) -> tuple[float, float]:
    """(start → the port is open, start → exit); `frame` is written until the process exits."""
    while pty.opened():  # the previous client is still closing
        time.sleep(0.001)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t_open = None
    while proc.poll() is None:
        if t_open is None and pty.opened():
            t_open = time.perf_counter() - t0
        if t_open is not None and frame is not None:
            try:
                os.write(pty.master, frame)
            except OSError:
                pass
            time.sleep(0.01)
        else:
            time.sleep(0.0005)
    t_exit = time.perf_counter() - t0
    err = proc.stderr.read().decode()
    if proc.returncode:
        sys.exit(f"{' '.join(cmd[:4])} … failed ({proc.returncode}): {err.strip()}")
    pty.drain()
    if t_open is None:
        sys.exit(f"{' '.join(cmd[:4])} … never opened the port")
    return t_open, t_exit


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    a = ap.parse_args()
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
    from jaxcal.device.bridges import pack_frame

    frame = pack_frame(0, 0, 0, bytes.fromhex("8814" + "8000" * 11))
    pty = Pty()
    py = sys.executable
    floor_cmd = [py, "-c", "import serial"]
    # it waits for a byte, so that the benchmark sees the port open
    open_cmd = [py, "-c", "import sys, serial; serial.serial_for_url(sys.argv[1], timeout=10).read(1)", pty.path]
    with tempfile.TemporaryDirectory() as d:
        rec_cmd = [py, "-m", "jaxcal", "record", "--port", pty.path, "--bridge", "stream", "--out",
                   os.path.join(d, "rec.csv"), "--count", "1"]
        # warm-up: the OS file cache, Python's bytecode cache
        time_to_exit(floor_cmd)
        time_to_open(pty, open_cmd, b"x")
        time_to_open(pty, rec_cmd, frame)
        floor, floor_open, rec_open, rec_exit = [], [], [], []
        for _ in range(a.repeat):  # interleaved, so that a load spike hits every measurement alike
            floor.append(time_to_exit(floor_cmd))
            floor_open.append(time_to_open(pty, open_cmd, b"x")[0])
            o, e = time_to_open(pty, rec_cmd, frame)
            rec_open.append(o)
            rec_exit.append(e)
        jax = [time_to_exit([py, "-c", "import jax"]) for _ in range(max(1, a.repeat // 3))]
    med = statistics.median
    f = med(floor)
    print(f"jaxcal record start-up, median of {a.repeat} runs (pty as the serial port):")
    print(f"  floor: python -c 'import serial' (start to exit) {f:6.3f} s")
    print(f"  python imports serial and opens the port         {med(floor_open):6.3f} s")
    print(f"  jaxcal record: start to port open                {med(rec_open):6.3f} s   "
          f"({med(rec_open) / f:.2f}x floor, floor + {med(rec_open) - f:.3f} s; goal: floor + 0.5 s)")
    print(f"  jaxcal record: start to exit (--count 1)         {med(rec_exit):6.3f} s")
    print(f"  for scale: python -c 'import jax'                {med(jax):6.3f} s")
    verdict = "met" if med(rec_open) - f <= 0.5 else "NOT met"
    print(f"  goal {verdict}: the port opens {med(rec_open) - f:.3f} s after the floor (worst run: "
          f"{max(rec_open) - f:.3f} s)")


if __name__ == "__main__":
    main()
