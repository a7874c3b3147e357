"""Transports that bring ADIS16405 samples from a serial port: `usb-iss`, `stream`, `ascii`.

Every port is opened with `serial.serial_for_url`, so a device path (`/dev/ttyUSB0`,
`/dev/ttyACM0`, `COM3`) and pyserial's URLs (`loop://`, `socket://host:port`,
`rfc2217://host:port`) all work. Each bridge yields `Batch`es of raw 16-bit burst words
(ND/EA flags included) with a time and a sequence number; decoding to physical units is
`jaxcal.device.adis16405.decode_burst`, with the gyro range in `bridge.gyro_range`.

One module per protocol, each with its rules in its docstring:

- `usb_iss` — a Devantech USB-ISS USB-to-SPI adapter wired to the IMU: checked,
  resynchronised and retried exchanges (`UsbIssBridge`);
- `stream` — jaxcal's binary frames from a microcontroller (`docs/stream-format.md`;
  `FrameParser`, `pack_frame`, `StreamBridge`);
- `ascii` — lines of 12 integers with a strict grammar (`parse_ascii_line`, `AsciiBridge`);
- `port` — what they share: `BridgeError` (a `jaxcal.errors.InputError`) and its kinds
  `PortVanished`, `Silence`, `BadReplies`; `Batch`, `Stats`, `open_port`, `Bridge`.

This module gathers them and picks one by name (`make_bridge`).
"""

from __future__ import annotations

from ..errors import InputError
from .ascii import ASCII_CODES, AsciiBridge, parse_ascii_line  # noqa: F401
from .port import BadReplies, Batch, Bridge, BridgeError, PortVanished, Silence, Stats, open_port  # noqa: F401
from .stream import FRAME_BYTES, SYNC, FrameParser, StreamBridge, crc16, pack_frame  # noqa: F401
from .usb_iss import ISS_MAX_WAIT, ISS_TRIES, UsbIssBridge  # noqa: F401

BRIDGES = ("usb-iss", "stream", "ascii")


def make_bridge(name: str, port: str, **kw) -> Bridge:
    """The bridge called `name` ('usb-iss', 'stream' or 'ascii') on `port` (not yet open).
    `rate` and `taps_log2` apply to usb-iss only, `codes` to ascii only."""
    if name not in BRIDGES:
        raise InputError(f"unknown bridge {name!r}; choose one of {', '.join(BRIDGES)}")
    codes = kw.pop("codes", None)
    if name == "usb-iss":
        return UsbIssBridge(port, **kw)
    kw.pop("rate", None)
    kw.pop("taps_log2", None)
    if name == "ascii":
        return AsciiBridge(port, codes=codes or "signed", **kw)
    return StreamBridge(port, **kw)
