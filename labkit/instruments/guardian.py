"""The guardian: a small process that outlives a `labkit run` and stops the table if the run dies
without saying goodbye (kill -9, OOM, a segfault, a power cut of the shell).

The run starts it before the first command, in its own session and process group (a closed
terminal or a signal to the run's group does not reach it), with a pipe on its standard input
that only the run holds. When the run says "open" (once the IMU has been identified as the
station's unit: a run refused before that sends the table nothing), the guardian opens its OWN
connection to the controller and proves it with `*IDN?`. When the pipe ends without the run's "bye" line, it sends the safe-stop
lines on that connection, reads mode and interlocks back, and records what it did in a sidecar
next to the session (`.labkit/<session>.guardian.json`; the session itself may be half-written).
It inherits the run's instrument locks, so no other run can take the table before it is safe.

Limits: it needs a controller that accepts a second connection (the ACL3000's TCP port as the
simulator does; over GPIB a second VISA session on the same address). A run whose guardian
cannot connect refuses to start (station `table.guardian: none` runs without one, and says so).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

from labkit.core.axes import AxisLimits


def _sidecar(session: str | None, fallback_dir: str) -> Path:
    if session:
        p = Path(session)
        return p.parent / ".labkit" / f"{p.stem}.guardian.json"
    return Path(fallback_dir) / ".labkit" / f"guardian-{os.getpid()}.json"


def main(argv=None) -> int:
    from labkit.instruments.acutrol import Acl3000

    p = argparse.ArgumentParser(prog="python -m labkit.instruments.guardian")
    p.add_argument("--json", required=True, help="resource, framing, axes, safe-stop lines")
    a = p.parse_args(argv)
    cfg = json.loads(a.json)
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT):
        signal.signal(sig, signal.SIG_IGN)     # only the end of the run's pipe moves us
    axes = {k: AxisLimits(**v) for k, v in cfg["axes"].items()}
    table = Acl3000(cfg["resource"], framing=cfg["framing"], axes=axes,
                    tcp_length_byteorder=cfg.get("tcp_length_byteorder", "little"),
                    timeout_s=2.0, safe_timeout_s=0.5)
    # Started early so that its interpreter's start-up overlaps the run's; the table is not
    # touched until the run has decided to use it (a pipe that ends first: nothing to guard).
    first = sys.stdin.readline().strip()
    if first != "open":
        return 0
    try:
        table.open()
        idn = table.identify()
    except Exception as e:  # noqa: BLE001 - say why on the pipe the run reads
        print(json.dumps({"ready": False, "error": str(e)}), flush=True)
        return 2
    print(json.dumps({"ready": True, "idn": idn, "pid": os.getpid()}), flush=True)
    session, said_bye = None, False
    for line in sys.stdin:
        word, _, rest = line.strip().partition(" ")
        if word == "session":
            session = rest
        elif word == "bye":
            said_bye = True
            break
    if said_bye:
        table.close()
        # Released: no teardown to sit through (the run waits for this process to end).
        sys.stdout.flush()
        os._exit(0)
    t_lost = time.time()
    report = table.safe_stop(cfg["safe_stop_lines"])
    doc = {"event": "the labkit run process ended without closing the run; the guardian "
                    "brought the table to its safe state",
           "run_pid": cfg.get("run_pid"), "guardian_pid": os.getpid(),
           "lost_utc": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t_lost)) +
           f".{int(1e3 * (t_lost % 1)):03d}Z",
           "safe_stop_s": round(time.time() - t_lost, 4),
           "confirmed": report.confirmed, "summary": ("table safe: " if report.confirmed else
                                                      "TABLE NOT CONFIRMED SAFE: ") + report.summary(),
           "lines": [list(x) for x in report.lines],
           "states": {k: {"mode": v.mode, "interlock": v.interlock} for k, v in report.states.items()}}
    out = _sidecar(session, cfg.get("sessions_dir", "."))
    if session:      # the bytes the run set aside for its own end record: it will not write it
        out.with_name(f"{Path(session).stem}.end.json.reserve").unlink(missing_ok=True)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    except OSError as e:
        print(f"labkit guardian: could not write {out}: {e}", file=sys.stderr)
    print(("labkit guardian: " + doc["summary"]), file=sys.stderr, flush=True)
    table.close()
    return 0 if report.confirmed else 3


if __name__ == "__main__":
    sys.exit(main())
