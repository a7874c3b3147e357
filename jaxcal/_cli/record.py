HELP = "record ADIS16405 samples from a serial bridge into a CSV file"
DESCRIPTION = """Record ADIS16405 bursts through a bridge (usb-iss: a Devantech USB-ISS on the SPI bus;
stream: jaxcal's binary frames from a microcontroller, see docs/stream-format.md; ascii: lines of
12 integers) into FILE.csv, one decoded row per sample:
t,seq,supply_v,gyro_x,gyro_y,gyro_z,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z,temp_c,aux_v,nd,ea,diag
(s, -, V, deg/s, mg, mG, degC, V; nd/ea: 12-bit masks of the words' flags; diag: DIAG_STAT read
when EA was set). Rows are flushed as they arrive; a summary is printed at the end. --port takes a
device (/dev/ttyUSB0, COM3) or a pyserial URL (socket://host:port, rfc2217://host:port, loop://)."""


def add_bridge_arguments(p):
    """Options shared by `record` and `capture`."""
    p.add_argument("--port", required=True, metavar="URL", help="serial device or pyserial URL")
    from ..device.bridges import BRIDGES

    p.add_argument("--bridge", required=True, choices=BRIDGES)
    p.add_argument("--baud", type=int, default=115200,
                   help="UART baud rate of a stream/ascii bridge (USB CDC devices ignore it); default 115200")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S",
                   help="stop with an error after S seconds without a valid sample (default 2)")
    p.add_argument("--gyro-range", type=int, choices=(75, 150, 300),
                   help="gyro range in deg/s: usb-iss writes it to SENS_AVG (default: read SENS_AVG); "
                        "stream/ascii decode with it (default 300)")
    p.add_argument("--rate", type=float, metavar="HZ",
                   help="usb-iss: set SMPL_PRD to the nearest rate (<= 819.2) and poll at it; "
                        "stream/ascii send at their firmware's rate")
    p.add_argument("--avg", type=int, metavar="M", choices=range(8),
                   help="usb-iss: SENS_AVG filter, 2**M taps (default: leave as set)")


def open_bridge(args):
    """The bridge of `--bridge/--port/...`, opened."""
    import sys

    from ..device.bridges import make_bridge

    if args.rate is not None and args.bridge != "usb-iss":
        print(f"jaxcal {args.command}: note: --rate is ignored with --bridge {args.bridge} "
              f"(the bridge sends at its firmware's rate)", file=sys.stderr)
    if args.avg is not None and args.bridge != "usb-iss":
        print(f"jaxcal {args.command}: note: --avg applies to usb-iss only; ignored", file=sys.stderr)
    return make_bridge(args.bridge, args.port, timeout=args.timeout, baudrate=args.baud, gyro_range=args.gyro_range,
                       rate=args.rate, taps_log2=args.avg).open()


def add_arguments(p):
    add_bridge_arguments(p)
    p.add_argument("--out", required=True, metavar="FILE.csv")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--count", type=int, metavar="N", help="stop after N samples")
    g.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")


def run(args):
    import sys

    from ..device.bridges import BridgeError
    from ..device.recording import RecordResult, check_record_args, record

    check_record_args(args.out, args.count, args.duration)  # before touching the port
    res = RecordResult(0, 0.0, "")
    bridge = open_bridge(args)
    ended = "stopped by an error"
    try:
        record(bridge, args.out, count=args.count, duration=args.duration, result=res)
        ended = None
    except KeyboardInterrupt:
        ended = "interrupted"
        raise
    except BridgeError as e:
        ended = f"stopped: {e}"
        raise type(e)(f"{e}; {args.out} holds the {res.rows} samples received before that") from None
    finally:
        bridge.close()
        rate = res.rows / res.seconds if res.seconds > 0 else 0.0
        print(f"recorded {res.rows} samples to {args.out} in {res.seconds:.2f} s ({rate:.1f}/s): "
              f"{bridge.stats.summary(bridge.name)}" + (f" [{ended}]" if ended else ""), file=sys.stdout, flush=True)
    return 0
