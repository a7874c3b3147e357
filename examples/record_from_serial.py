"""Record an ADIS16405 from a serial port, cut the recording into static positions, calibrate.

    python examples/record_from_serial.py                         # against the built-in emulator
    python examples/record_from_serial.py --port /dev/ttyUSB0 --bridge usb-iss --count 20000

Without --port the script starts `jaxcal.sim.emulator` on a pseudo-terminal: an ADIS16405 behind
the `stream` bridge, turned through the paper's magnetometer protocol (simulated from Table I,
data-sheet noise), so the whole pipeline runs without hardware. On the command line the same steps
are `jaxcal record`, `jaxcal segment` and `jaxcal calibrate`.
"""

import argparse

import jaxcal
from jaxcal.device.bridges import make_bridge
from jaxcal.device.recording import record, segment, write_positions

ap = argparse.ArgumentParser()
ap.add_argument("--port", help="serial device or pyserial URL (default: start the emulator)")
ap.add_argument("--bridge", default="stream", choices=("usb-iss", "stream", "ascii"))
ap.add_argument("--count", type=int, default=None, help="samples to record (default: the emulated session)")
ap.add_argument("--reference", type=float, default=481.25, help="|F| in mG (default: the paper's 481.25 mG)")
args = ap.parse_args()

emulator = None
if args.port is None:
    from jaxcal.sim.emulator import Emulator, make_session

    session = make_session(protocol="paper-mag", hold=150, move=40, seed=1)  # still 150 samples per position
    emulator = Emulator(args.bridge, session, rate=None).start()  # rate=None: as fast as we read
    args.port, args.count = emulator.path, args.count or len(session)
    print(f"emulator on {args.port}: {len(session)} samples, {session.position.max() + 1} positions")

# 1. record: one decoded row per sample (t, seq, supply, gyro °/s, acc mg, mag mG, temp, flags)
with make_bridge(args.bridge, args.port, timeout=2.0) as bridge:
    result = record(bridge, "recording.csv", count=args.count)
    print(f"recorded {result.rows} samples in {result.seconds:.2f} s: {bridge.stats.summary(bridge.name)}")
if emulator is not None:
    emulator.stop()

# 2. segment: the still intervals (every axis within 4x its own noise sd, unsettled ends
#    trimmed), each averaged into one position
seg = segment("recording.csv", window=64, min_samples=100)
write_positions("positions.csv", seg.rows)
print(f"{len(seg.rows)} static positions found ({len(seg.rejected)} still intervals too short)")

# 3. calibrate the magnetometer from the positions
positions = jaxcal.read_positions("positions.csv", "mag")
cal = jaxcal.calibrate(positions.xyz, args.reference, method="thinshell")
print(f"MAG: norm RMSE {cal.rmse_before:.2f} -> {cal.rmse_after:.2f} mG ({cal.reason})")
for key, value in jaxcal.model.to_dict(cal.params).items():
    print(f"  {key:<13} {value:>10.4f}")
jaxcal.files.io.save_json("mag_calibration.json", cal.to_json(sensor="mag", units="mG"))
print("wrote recording.csv, positions.csv, mag_calibration.json")
