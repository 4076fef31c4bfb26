"""IMU400CD bulk decoder throughput on one core, against a plain struct-based reference decoder.

    python benchmarks/decoder_speed.py [--packets 4000000] [--reference-packets 200000] [--smoke]

The stream mimics a real record: small signed rates and accelerations (so 0xFF bytes are common
inside packets), plus bursts of garbage and single-byte corruptions. The last line is a JSON summary.
"""
from __future__ import annotations

import argparse
import json
import os
import struct
import time

import numpy as np

from labkit.instruments.imu400_codec import ImuUnit, decode_buffer, encode_packets, warm_up

PACKET = struct.Struct(">B6h2HB")


def make_stream(n_packets: int, seed: int = 0, garbage_per_million: int = 2000,
                corrupt_per_million: int = 2000) -> bytes:
    rng = np.random.default_rng(seed)
    counts = np.empty((n_packets, 8), np.int64)
    counts[:, 0:3] = rng.normal(0, 40, (n_packets, 3))                 # a few deg/s
    counts[:, 3:5] = rng.normal(0, 20, (n_packets, 2))
    counts[:, 5] = -5350 + rng.normal(0, 20, n_packets)               # -1 g on z
    counts[:, 6] = 1470
    counts[:, 7] = np.arange(n_packets) * 55
    raw = np.frombuffer(encode_packets(counts), np.uint8).copy()
    n_bad = n_packets * corrupt_per_million // 1_000_000
    hit = rng.integers(0, raw.size, n_bad)
    raw[hit] ^= rng.integers(1, 256, n_bad).astype(np.uint8)
    n_garbage = n_packets * garbage_per_million // 1_000_000
    cuts = np.sort(rng.integers(0, raw.size, n_garbage))
    pieces, prev = [], 0
    for c in cuts:
        pieces.append(raw[prev:c].tobytes())
        pieces.append(rng.integers(0, 256, rng.integers(1, 40)).astype(np.uint8).tobytes())
        prev = c
    pieces.append(raw[prev:].tobytes())
    return b"".join(pieces)


def reference_decode(buf: bytes, unit: ImuUnit = ImuUnit()):
    """First valid window wins; resynchronise one byte on; struct for the fields."""
    out, p, n = [], 0, len(buf)
    k_rate, k_acc = unit.rate_dps_per_count, unit.accel_mps2_per_count
    while p + 18 <= n:
        if buf[p] == 0xFF and (sum(buf[p + 1:p + 17]) & 0xFF) == buf[p + 17]:
            f = PACKET.unpack_from(buf, p)
            out.append((f[1] * k_rate, f[2] * k_rate, f[3] * k_rate,
                        f[4] * k_acc, f[5] * k_acc, f[6] * k_acc, f[7], f[8]))
            p += 18
        else:
            p += 1
    return out


def best_of(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--packets", type=int, default=4_000_000)
    ap.add_argument("--reference-packets", type=int, default=200_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--smoke", action="store_true",
                    help="tiny sizes: the script runs, the times mean nothing")
    a = ap.parse_args(argv)
    if a.smoke:
        a.packets, a.reference_packets, a.repeat = 20_000, 2_000, 1
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})   # one core
    buf = make_stream(a.packets)
    t = time.perf_counter()
    warm_up()
    compile_s = time.perf_counter() - t
    res = decode_buffer(buf, final=True)
    bulk_s = best_of(lambda: decode_buffer(buf, final=True), a.repeat)
    bulk_rate = res.stats.good_packets / bulk_s
    print(f"stream: {len(buf) / 1e6:.1f} MB, {a.packets} packets sent, "
          f"good {res.stats.good_packets}, bad {res.stats.bad_packets}, "
          f"skipped {res.stats.skipped_bytes} bytes")
    print(f"kernel load/compile (first call): {compile_s:.2f} s")
    print(f"bulk decoder: {bulk_s:.3f} s -> {bulk_rate / 1e6:.2f} M packets/s (best of {a.repeat})")
    ref_buf = make_stream(a.reference_packets, seed=1)
    ref_s = best_of(lambda: reference_decode(ref_buf), 1)
    n_ref = len(reference_decode(ref_buf))
    ref_rate = n_ref / ref_s
    print(f"reference (pure Python + struct): {ref_s:.3f} s for {n_ref} packets -> "
          f"{ref_rate / 1e3:.0f} k packets/s")
    summary = {"packets": a.packets, "good_packets": res.stats.good_packets,
               "bad_packets": res.stats.bad_packets, "skipped_bytes": res.stats.skipped_bytes,
               "bulk_packets_per_s": round(bulk_rate), "reference_packets_per_s": round(ref_rate),
               "speedup": round(bulk_rate / ref_rate, 1), "compile_s": round(compile_s, 3)}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
