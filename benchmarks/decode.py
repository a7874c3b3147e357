"""Decode throughput of ADIS16405 bursts: the vectorised decoder (`jaxcal.device.adis16405`)
against a per-frame `struct` loop, measured in the same run, plus the stream-frame parser.

    python benchmarks/decode.py [--frames 200000]

Prints frames/s of each and the ratio. The decoders are numpy/Python (no JAX), so there
is nothing to block on; each timing is the best of 3 after a warm-up call.
"""

from __future__ import annotations

import argparse
import struct
import time

import numpy as np

from jaxcal.device import adis16405 as adis
from jaxcal.device.bridges import FrameParser, pack_frame

_BURST = struct.Struct(">12H")
_GYRO = adis.GYRO_DPS_PER_LSB[300]


def _s14(w):
    w &= 0x3FFF
    return w - 0x4000 if w & 0x2000 else w


def decode_loop(data: bytes):
    """The baseline: one `struct.unpack` per frame and per-word Python arithmetic."""
    out = []
    for off in range(0, len(data), adis.BURST_BYTES):
        w = _BURST.unpack_from(data, off)
        t = w[10] & 0x0FFF
        out.append((
            (w[0] & 0x3FFF) * adis.SUPPLY_V_PER_LSB,
            _s14(w[1]) * _GYRO, _s14(w[2]) * _GYRO, _s14(w[3]) * _GYRO,
            _s14(w[4]) * adis.ACC_MG_PER_LSB, _s14(w[5]) * adis.ACC_MG_PER_LSB, _s14(w[6]) * adis.ACC_MG_PER_LSB,
            _s14(w[7]) * adis.MAG_MG_PER_LSB, _s14(w[8]) * adis.MAG_MG_PER_LSB, _s14(w[9]) * adis.MAG_MG_PER_LSB,
            adis.TEMP_C_AT_ZERO + (t - 0x1000 if t & 0x800 else t) * adis.TEMP_C_PER_LSB,
            (w[11] & 0x0FFF) * adis.AUX_V_PER_LSB,
            tuple(bool(x & adis.ND_BIT) for x in w), tuple(bool(x & adis.EA_BIT) for x in w),
        ))
    return out


def decode_vectorised(data: bytes):
    return adis.decode_burst(adis.words_from_bytes(data))


def best(fn, *args, repeat=3):
    fn(*args)  # warm-up
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn(*args)
        times.append(time.perf_counter() - t)
    return min(times)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=200_000)
    n = p.parse_args().frames
    rng = np.random.default_rng(0)
    data = rng.integers(0, 1 << 16, size=(n, 12)).astype(">u2").tobytes()

    # the two decoders agree
    check = decode_loop(data[:24 * 1000])
    b = decode_vectorised(data[:24 * 1000])
    ref = np.array([r[:12] for r in check])
    got = np.column_stack([b.supply_v, b.gyro, b.acc, b.mag, b.temp_c, b.aux_v])
    assert np.allclose(ref, got, rtol=0, atol=1e-9), "decoders disagree"
    assert (np.array([r[12] for r in check]) == b.nd).all() and (np.array([r[13] for r in check]) == b.ea).all()

    t_loop = best(decode_loop, data)
    t_vec = best(decode_vectorised, data)
    print(f"decode {n} bursts (12 words each)")
    print(f"  per-frame struct loop : {n / t_loop:12,.0f} frames/s  ({t_loop * 1e3:8.1f} ms)")
    print(f"  vectorised numpy      : {n / t_vec:12,.0f} frames/s  ({t_vec * 1e3:8.1f} ms)")
    print(f"  ratio                 : {t_loop / t_vec:12.1f} x")

    # the stream bridge's parser (sync search, CRC, sequence) on the same bursts
    m = min(n, 100_000)
    bursts = np.frombuffer(data, dtype=">u2").reshape(-1, 12)[:m]
    stream = b"".join(pack_frame(k, k * 1221, 0, bursts[k].tobytes()) for k in range(m))

    def parse():
        frames = FrameParser().feed(stream)
        assert len(frames) == m
        return adis.decode_burst(adis.words_from_bytes(b"".join(f[3] for f in frames)))

    t_parse = best(parse)
    print(f"stream frames parsed and decoded: {m / t_parse:,.0f} frames/s "
          f"({m / t_parse / adis.FULL_RATE_HZ:,.0f} x the ADIS16405's 819.2 samples/s)")


if __name__ == "__main__":
    main()
