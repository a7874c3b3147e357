import argparse

HELP = "record ADIS16405 samples from a serial bridge into a CSV file"
DESCRIPTION = """Record ADIS16405 bursts through a bridge into FILE.csv, one decoded row per sample:
t,seq,supply_v,gyro_x,gyro_y,gyro_z,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z,temp_c,aux_v,nd,ea,diag
(s, -, V, deg/s, mg, mG, degC, V). nd/ea: 12-bit masks of the words' ND/EA flags, bit k = word k
in burst order (bit 0 SUPPLY, 1-3 X/Y/ZGYRO, 4-6 X/Y/ZACCL, 7-9 X/Y/ZMAGN, 10 TEMP, 11 AUX_ADC;
4095 = every word). diag: DIAG_STAT read when EA was set, else 0. Rows are flushed as they
arrive; a summary of the bridge's counters is printed at the end. --port takes a device
(/dev/ttyUSB0, COM3) or a pyserial URL (socket://host:port, rfc2217://host:port, loop://).

usb-iss: a Devantech USB-ISS on the SPI bus. Input is cleared before every command; every reply
is checked (first byte, length, and a burst's ND/EA flags, 12-bit words and value ranges; with
EA set, only what DIAG_STAT flags may be out of range); a bad or missing reply is drained and
the command sent again, at most 3 tries, each waiting min(1 s, timeout/3). Counted: retries,
rejected replies, missing replies, stray bytes.

stream: jaxcal's binary frames (docs/stream-format.md). seq starts at the first frame's own
counter and is unwrapped; garbage bytes are those of no accepted or CRC-failed frame; with
d = (seq - previous) mod 65536, d = 1 is the next frame, 2..32768 a gap of d-1, and 0 or
>= 32769 a bridge restart.

ascii: one line per sample, 12 decimal integers in burst order separated by one comma (blanks
around it allowed) or by blanks; LF or CR LF line ends; blank lines skipped; no underscores,
signs other than '-', or fractions. Signed words are -8192..8191 (TEMP -2048..2047), or the raw
codes 0..16383 with --ascii-codes unsigned. Other lines are counted as bad lines. seq counts
the lines accepted from 0.

Exit codes: 0 stopped by --count/--duration; 1 an unexpected internal error (a traceback; please
report it); 2 bad arguments, or the bridge failed (port gone, silence, retries used up) - FILE
then holds every row received before that; 130 Ctrl-C (FILE holds every row received)."""
FORMATTER = argparse.RawDescriptionHelpFormatter
#: jaxcal.cli: this command computes nothing with JAX (a recorder starts fast, issue 16).
USES_JAX = False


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
    p.add_argument("--ascii-codes", choices=("signed", "unsigned"), default="signed",
                   help="ascii: signed words written sign-extended (-8192..8191, default) or as raw "
                        "two's-complement codes (0..16383, 16383 = -1)")


def open_bridge(args):
    """The bridge of `--bridge/--port/...`, opened."""
    import sys

    from ..device.bridges import make_bridge

    if args.rate is not None and args.bridge != "usb-iss":
        print(f"jaxcal {args.command}: note: --rate is ignored with --bridge {args.bridge} "
              f"(the bridge sends at its firmware's rate)", file=sys.stderr)
    if args.avg is not None and args.bridge != "usb-iss":
        print(f"jaxcal {args.command}: note: --avg applies to usb-iss only; ignored", file=sys.stderr)
    if args.ascii_codes != "signed" and args.bridge != "ascii":
        print(f"jaxcal {args.command}: note: --ascii-codes applies to ascii only; ignored", file=sys.stderr)
    return make_bridge(args.bridge, args.port, timeout=args.timeout, baudrate=args.baud, gyro_range=args.gyro_range,
                       rate=args.rate, taps_log2=args.avg, codes=args.ascii_codes).open()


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
