"""Round-trip time of the ACL3000 driver against the simulator in each TCP reply framing.

The peer is the bare framing (`none`): a ratio near 1 for every other variant means the tolerant
reader adds no per-transaction wait (the uncounted-NUL probe runs once, at the first reply,
outside the timed loop). Usage: python benchmarks/acl_framing_speed.py [ROUND_TRIPS] [--smoke]
(--smoke: 20 round trips, to see the script still runs; its times mean nothing.)
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from labkit.core.clock import SimClock  # noqa: E402
from labkit.instruments.acutrol import Acl3000  # noqa: E402
from labkit.sim.acutrol import TCP_TERMINATORS, TableSimulator  # noqa: E402
from labkit.sim.world import World  # noqa: E402


def round_trip_s(terminator: str, n: int) -> float:
    with TableSimulator(World(clock=SimClock()), terminator=terminator) as sim, \
            Acl3000(sim.resource) as drv:
        drv.read()                                  # first reply: framing detected here
        t0 = time.perf_counter()
        for _ in range(n):
            drv.read()
        return (time.perf_counter() - t0) / n


def main(argv):
    smoke = "--smoke" in argv
    argv = [a for a in argv if a != "--smoke"]
    n = 20 if smoke else int(argv[0]) if argv else 2000
    times = {t: round_trip_s(t, n) for t in TCP_TERMINATORS}
    peer = times["none"]
    for t, s in times.items():
        print(f"{t:>14}: {s * 1e6:8.1f} us per read()  ratio {s / peer:.2f}")
    print(json.dumps({"round_trips": n, "us_per_read": {t: round(s * 1e6, 1) for t, s in times.items()},
                      "ratio_vs_none": {t: round(s / peer, 2) for t, s in times.items()}}))


if __name__ == "__main__":
    main(sys.argv[1:])
