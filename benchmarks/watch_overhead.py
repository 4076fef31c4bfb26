"""What a live view costs the run: the wall time of `labkit run PROCEDURE` on the built-in
simulators without a watcher and with one (`--watch`, with a client reading its event stream as
a browser does), alternating, same seed, REPEATS of each.

Prints each time (with the watcher's own CPU seconds), the medians and their ratio (with /
without): the goal is below 1.05. In
virtual time the run goes as fast as the machine allows, so the ratio is what the watcher's
process takes from the run's on this machine (two cores here: the run and its simulators
already use both). `--browser` reads the page with headless Chromium instead of a plain event
stream client (the browser's own drawing then competes too).
Usage: python benchmarks/watch_overhead.py [PROCEDURE] [--repeats N] [--browser] [--smoke]
(--smoke: a 5 s record, once without and once with the watcher: it runs, times mean nothing.)
"""
from __future__ import annotations

import argparse
import json
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from run_speed import SMOKE  # noqa: E402 - the script's own folder, made importable just above


def _stream_client(url: str, stop: threading.Event, counts: dict) -> None:
    """Reads /api/stream as the page does, until the watcher stops or `stop` is set."""
    deadline = time.monotonic() + 60
    while not stop.is_set() and time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(url + "api/stream", timeout=30) as r:
                for line in r:
                    if line.startswith(b"data: "):
                        counts["messages"] += 1
                        counts["bytes"] += len(line)
                    if stop.is_set():
                        return
        except OSError:
            time.sleep(0.2)


def _browser_client(url: str, stop: threading.Event, counts: dict) -> None:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path="/usr/bin/chromium",
                               args=["--no-sandbox", "--disable-gpu", "--disable-quic"])
        page = b.new_page()
        page.goto(url)
        while not stop.is_set():
            time.sleep(0.5)
        counts["messages"] = page.evaluate("window.labkitWatch.messages")
        b.close()


def _cpu_s(pid: int) -> float | None:
    """User + system CPU seconds a process has used so far (Linux /proc)."""
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return round((int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK"), 2)


def one_run(procedure: str, seed: int, watch: bool, browser: bool) -> dict:
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-m", "labkit", "run", procedure, "--out", out, "--seed", str(seed),
               "--quiet", "--no-calibrate"] + (["--watch"] if watch else [])
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             cwd=ROOT)
        counts = {"messages": 0, "bytes": 0}
        stop = threading.Event()
        client = watcher = None
        if watch:
            line = p.stderr.readline()
            m = re.search(r"(http://\S+).*watcher pid (\d+)", line)
            if m is None:
                raise SystemExit(f"no watcher address: {line!r}")
            url, watcher = m.group(1), int(m.group(2))
            target = _browser_client if browser else _stream_client
            client = threading.Thread(target=target, args=(url, stop, counts), daemon=True)
            client.start()
        stdout, stderr = p.communicate()
        wall = time.perf_counter() - t0
        if watcher is not None:
            counts["watcher_cpu_s"] = _cpu_s(watcher)
        stop.set()
        if client is not None:
            client.join(30)
        if watcher is not None:
            try:
                os.kill(watcher, signal.SIGTERM)
            except ProcessLookupError:
                pass
        if p.returncode != 0:
            raise SystemExit(f"labkit run failed ({p.returncode}): {stderr[-600:]}")
    return {"watch": watch, "wall_s": round(wall, 2), **({"client": counts} if watch else {})}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("procedure", nargs="?", default="static_133hz")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--browser", action="store_true")
    ap.add_argument("--smoke", action="store_true")
    a = ap.parse_args(argv)
    if a.smoke:
        with tempfile.TemporaryDirectory() as tmp:
            a.procedure, a.repeats = str(Path(tmp) / "smoke.yaml"), 1
            Path(a.procedure).write_text(SMOKE)
            return compare(a)
    return compare(a)


def compare(a) -> int:
    runs = []
    for k in range(a.repeats):
        for watch in ((False, True) if k % 2 == 0 else (True, False)):
            r = one_run(a.procedure, a.seed, watch, a.browser)
            runs.append(r)
            print(json.dumps(r), flush=True)
    without = statistics.median(r["wall_s"] for r in runs if not r["watch"])
    with_ = statistics.median(r["wall_s"] for r in runs if r["watch"])
    print(json.dumps({"procedure": a.procedure, "repeats": a.repeats,
                      "client": "chromium" if a.browser else "event stream",
                      "median_wall_s_without": without, "median_wall_s_with": with_,
                      "ratio_with_over_without": round(with_ / without, 3),
                      "goal": "< 1.05"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
