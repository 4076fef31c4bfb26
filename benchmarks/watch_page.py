"""How long the live page takes to draw an hour of 133 Hz IMU samples (478,800 rows), against a
peer that draws every sample.

The same session file is served twice by `labkit watch`'s server: as shipped (1500 min/max bins
a plot, at most 3000 points a trace) and with bins as wide as two samples (a min and a max of
each pair: every sample, once). Headless Chromium loads each page; printed, as the page itself
measures them: the time its first drawing of the IMU plots took, the time one redraw of them
takes after an update (fresh arrays, as each update from the run gives the page), the
points per trace, and the ratios. The page's load (Chromium compiling plotly.min.js, 4.8 MB)
is the same for both and is not counted.
Usage: python benchmarks/watch_page.py [--minutes M] [--smoke]
(--smoke: 6 s of samples, the shipped page only: it runs, the times mean nothing.)
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


def measure(path, capacity: int, n: int, timeout_s: float) -> dict:
    from labkit.watch.server import Watch
    from watch_support import browser, serving

    w = Watch(path, interval_s=0.5, follower_kw={"capacity": capacity})
    with serving(w) as url, browser() as b:
        page = b.new_page(viewport={"width": 1400, "height": 2400})
        page.goto(url)
        page.wait_for_function(f"window.labkitWatch.state && window.labkitWatch.state.samples "
                               f"=== {n} && !window.labkitWatch.state.catching_up && "
                               f"window.labkitWatch.drawn && window.labkitWatch.drawn['plot-temp']",
                               timeout=timeout_s * 1000)
        first = page.evaluate("window.labkitWatch.firstRenderMs")
        redraw = min(page.evaluate("""() => { const s = window.labkitWatch.series.imu;
            s.t = s.t.map(c => c.slice()); s.v = s.v.map(c => c.slice());
            const t = performance.now();
            for (const id of ['plot-gyro', 'plot-accel', 'plot-temp']) drawPlot(id);
            return performance.now() - t; }""") for _ in range(3))
        points = page.evaluate("document.getElementById('plot-gyro').data[0].x.length")
    return {"capacity_bins": capacity, "points_per_trace": points,
            "first_drawing_ms": round(first, 1), "redraw_ms": round(redraw, 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--smoke", action="store_true")
    a = ap.parse_args(argv)
    if a.smoke:
        a.minutes = 0.1
    from watch_support import imu_rows, new_session

    n = int(a.minutes * 60 * 133)
    with tempfile.TemporaryDirectory() as tmp:
        w = new_session(tmp, procedure="static_133hz", rate_hz=133.0)
        for s in range(0, n, 120_000):
            imu_rows(w, s, min(s + 120_000, n), rate_hz=133.0)
            w.flush()
        w.close("completed", "all steps done")
        shipped = measure(w.path, 1500, n, 120)
        print(json.dumps({"page": "as shipped", **shipped}), flush=True)
        peer = shipped if a.smoke else measure(w.path, math.ceil(n / 2) + 2, n, 900)
        print(json.dumps({"page": "every sample", **peer}), flush=True)
    print(json.dumps({"samples": n, "minutes": a.minutes,
                      "first_drawing_ratio_peer_over_shipped":
                          round(peer["first_drawing_ms"] / max(shipped["first_drawing_ms"], 0.1), 1),
                      "redraw_ratio_peer_over_shipped":
                          round(peer["redraw_ms"] / max(shipped["redraw_ms"], 0.1), 1)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
