"""labkit watch in headless Chromium, on real runs on the simulators, in virtual time.

1. `labkit run yaw_rate_6dps --watch`: the page the run's own watcher serves shows the step, the
   outer-axis angle and the sample count advance with the run; each angle it shows is the
   session's telemetry at the time it names, and they advance at 6 deg/s of run time; the
   safe stop's read-back appears, the console's words, within 2 s of run time of the console's
   last line; a zoom into the IMU plot shows every sample of the session.
2. A run killed with kill -9 while the outer axis turns: `labkit watch` on the unclosed session
   shows every sample up to the last flush and the guardian's safe stop, and writes nothing.
3. An hour of 133 Hz samples on screen: every trace is drawn from at most 3000 points (what
   keeps the page responsive; benchmarks/watch_page.py times it), and a zoom gets every sample.

Everything compared is run time (the session's clock), never wall time: in virtual time the
run goes as fast as the machine allows, and a watcher that looks once a wall second sees it at
whatever run times it sees it. Screenshots go to $LABKIT_ARTIFACTS_DIR when it is set.
"""
from __future__ import annotations

import math
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import ROOT
from labkit.session.layout import sidecar_path
from labkit.session.store import SessionStore
from watch_support import (browser, chromium_missing, imu_rows, new_session, page_state,
                           save_artifact, serving, sha)

sys.path.insert(0, str(ROOT / "validation"))
from campaign.runs import PROCEDURES, LiveRun, session_in  # noqa: E402

pytestmark = pytest.mark.timeout(600)
RATE_DPS = 6.0
# The procedure's own steadiness check accepts the outer axis within 0.01 deg/s of 6 deg/s:
# what the page shows must meet the same bound.
RATE_TOL_DPS = 0.01
READ_BACK = "all axes off, interlocks open"     # the console's words for the safe table
RUN_STAMP = re.compile(r"run\s+([0-9.]+) s\]")
# Chromium compiles the 4.8 MB plotly.min.js before the page runs: seconds on a quiet machine,
# much longer on a loaded one. No result depends on how long; the waits only must not give up.
PAGE_WAIT_MS = 240_000


@pytest.fixture(autouse=True)
def _needs_chromium():
    why = chromium_missing()
    if why:
        pytest.skip(why)


def _wrap(x):
    return (np.asarray(x, float) + 180.0) % 360.0 - 180.0


def _follow_page(page, until, timeout_s: float) -> list[dict]:
    """Distinct states of the page, read every 0.2 s until `until(state)` or the timeout."""
    seen: list[dict] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        s = page_state(page)
        key = {k: v for k, v in s.items() if k != "messages"}
        if not seen or key != {k: v for k, v in seen[-1].items() if k != "messages"}:
            seen.append(s)
        if until(s):
            return seen
        time.sleep(0.2)
    raise AssertionError(f"the page did not get there in {timeout_s} s; last: {seen[-1:]}")


def test_a_run_watched_in_the_browser(tmp_path):
    out = tmp_path / "sessions"
    run = LiveRun("run", "yaw_rate_6dps", "--watch", "--out", out, "--seed", 11,
                  "--no-calibrate")
    watcher = None
    shots = tmp_path / "shots"
    shots.mkdir()
    try:
        line = run.wait_for(r"^watch: http://127\.0\.0\.1:\d+/", 120)
        url = re.search(r"http://\S+", line).group(0)
        watcher = int(re.search(r"watcher pid (\d+)", line).group(1))
        with browser() as b:
            page = b.new_page(viewport={"width": 1400, "height": 2400})
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url, wait_until="domcontentloaded", timeout=PAGE_WAIT_MS)
            states = _follow_page(page, lambda s: s["status"] == "running" and
                                  (s["samples"] or 0) > 0, 300)
            page.screenshot(path=str(shots / "live.png"), full_page=True)
            states += _follow_page(page, lambda s: s["status"] == "completed" and
                                   s["safe"] == "confirmed", 400)
            page.screenshot(path=str(shots / "finished.png"), full_page=True)
            plotted = page.evaluate("window.labkitWatch.series.table")
            zoom = _zoom_imu(page)
            assert errors == []
        rc = run.finish(120)
    finally:
        run.kill()
        if watcher is not None:
            _stop(watcher)
    save_artifact(shots / "live.png", "watch-live-run.png")
    save_artifact(shots / "finished.png", "watch-finished-run.png")
    assert rc == 0, run.stderr[-3000:]
    session = session_in(out)
    s = SessionStore.open(session)
    tel = s.telemetry
    (record,) = [g for g in s.segments if g.label == "yaw_rate_6dps"]
    running = [x for x in states if x["status"] == "running" and x["samples"]]

    # the sample count, the step and the angle advance with the run
    assert len({x["samples"] for x in running}) >= 2, states
    for a, b in zip(states, states[1:]):
        for k in ("samples", "run_s", "step", "outer_t_s"):
            if a[k] is not None and b[k] is not None:
                assert b[k] >= a[k], (k, a, b)
    assert any(x["step"] < 8 for x in running) and states[-1]["step"] == 8
    assert states[-1]["samples"] == len(s.imu)

    # each angle shown is the session's telemetry at the time the page names for it
    for x in running + states[-1:]:
        k = int(np.searchsorted(tel.t_s, x["outer_t_s"]))
        assert tel.t_s[k] == pytest.approx(x["outer_t_s"], abs=1e-9)
        assert tel.position_deg[k, 0] == pytest.approx(x["outer_deg"], abs=1e-9)
    # ... and, while the record turns the table, they advance at 6 deg/s of run time
    turning = [x for x in running if record.t_start_s + 1 < x["outer_t_s"] < record.t_end_s - 1]
    assert len(turning) >= 2, running
    first = turning[0]
    for x in turning[1:]:
        dt = x["outer_t_s"] - first["outer_t_s"]
        off = _wrap(x["outer_deg"] - first["outer_deg"] - RATE_DPS * dt)
        assert abs(off) <= RATE_TOL_DPS * dt + 1e-6, (first, x)
    # the plotted angle (its points are samples of the record) gives the rate itself
    t = np.asarray(plotted["t"][0], float)
    a = np.asarray(plotted["v"][0], float)
    inside = (t > record.t_start_s + 1) & (t < record.t_end_s - 1)
    slope = np.polyfit(t[inside], np.degrees(np.unwrap(np.radians(a[inside]))), 1)[0]
    assert abs(slope - RATE_DPS) < RATE_TOL_DPS, slope
    k = np.searchsorted(tel.t_s, t[inside] - 1e-4)          # the page's times: 0.1 ms
    np.testing.assert_allclose(tel.t_s[k], t[inside], atol=1e-4)
    np.testing.assert_allclose(_wrap(tel.position_deg[k, 0] - a[inside]), 0, atol=1e-4)

    # the safe stop's read-back: the console's words, within 2 s of run time of its last line
    last_stamp = float(RUN_STAMP.findall(run.stderr)[-1])
    assert f"table safe: {READ_BACK} (read back)" in run.stdout
    final = states[-1]
    assert READ_BACK in final["safe_text"] and final["safe"] == "confirmed"
    assert abs(final["safe_t_s"] - last_stamp) <= 2.0, (final, last_stamp)
    shown = next(x for x in states if x["safe"] == "confirmed")
    assert shown["run_s"] - shown["safe_t_s"] <= 2.0, shown

    # zoomed in, the IMU plot holds every sample of the session in its window
    t0, t1, got = zoom
    keep = (s.imu.t_s >= t0) & (s.imu.t_s <= t1)
    assert got["full_rate"] and 190 <= keep.sum() <= 210           # 10 s at 20 Hz
    np.testing.assert_allclose(got["t"][2], s.imu.t_s[keep], atol=1e-4)
    np.testing.assert_allclose(got["v"][2], s.imu.rate_dps[keep, 2], atol=1e-6)


def _zoom_imu(page):
    """Zoom the gyro plot onto 10 s of the record, as a drag does; what the page then drew."""
    t0 = 100.0
    t1 = t0 + 10.0
    page.evaluate(f"Plotly.relayout('plot-gyro', {{'xaxis.range[0]': {t0}, "
                  f"'xaxis.range[1]': {t1}}})")
    page.wait_for_function("document.getElementById('plot-gyro').dataset.fullRate === 'true'",
                           timeout=PAGE_WAIT_MS)
    return t0, t1, page.evaluate("window.labkitWatch.windows['plot-gyro']")


def _stop(pid: int) -> None:
    import os
    try:
        os.kill(pid, signal.SIGTERM)
    except ProcessLookupError:
        pass


def test_a_killed_run_is_shown_up_to_its_last_flush(tmp_path):
    out = tmp_path / "sessions"
    run = LiveRun("run", PROCEDURES / "exit_yaw_6dps.yaml", "--out", out, "--seed", 7,
                  "--no-calibrate")
    try:
        run.wait_for(r"step \d+/\d+ \(line \d+\): record 'yaw_rate_6dps'", 180)
        time.sleep(1.0)
        run.proc.send_signal(signal.SIGKILL)
        run.finish(30)
    finally:
        run.kill()
    session = session_in(out)
    guardian = sidecar_path(session, "guardian")
    deadline = time.monotonic() + 30
    while not guardian.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    s = SessionStore.open(session)
    assert s.status == "unclosed" and len(s.imu) > 0
    before = sha(session)
    w = subprocess.Popen([sys.executable, "-m", "labkit", "watch", str(session), "--port", "0"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    png = tmp_path / "unclosed.png"
    try:
        url = re.search(r"http://\S+", w.stdout.readline()).group(0)
        with browser() as b:
            page = b.new_page(viewport={"width": 1400, "height": 2400})
            page.goto(url, wait_until="domcontentloaded", timeout=PAGE_WAIT_MS)
            states = _follow_page(page, lambda x: x["status"] == "unclosed" and
                                  x["safe"] == "confirmed", 120)
            page.screenshot(path=str(png), full_page=True)
            last_imu_t = page.evaluate("window.labkitWatch.state.latest_imu.t_s")
            text = page.inner_text("body")
    finally:
        w.send_signal(signal.SIGTERM)
        w.communicate(timeout=30)
    save_artifact(png, "watch-unclosed-session.png")
    final = states[-1]
    assert final["samples"] == len(s.imu)                      # every sample up to the last flush
    assert final["outer_t_s"] == pytest.approx(s.telemetry.t_s[-1], abs=1e-9)
    assert final["outer_deg"] == pytest.approx(s.telemetry.position_deg[-1, 0], abs=1e-9)
    assert last_imu_t == pytest.approx(s.imu.t_s[-1], abs=1e-9)
    assert "by the guardian" in final["safe_text"] and READ_BACK in final["safe_text"]
    assert "never closed" in text
    assert math.isfinite(final["run_s"]) and final["run_s"] >= s.telemetry.t_s[-1]
    assert sha(session) == before                              # the watcher wrote nothing


PLOT_POINTS_MAX = 3000          # 1500 bins of a min and a max


def test_an_hour_at_133_hz_is_drawn_from_bounded_points_and_zooms_to_every_sample(tmp_path):
    from labkit.watch.server import Watch

    n = 3600 * 133
    w = new_session(tmp_path, procedure="static_133hz", rate_hz=133.0)
    for a in range(0, n, 120_000):
        imu_rows(w, a, min(a + 120_000, n), rate_hz=133.0)
        w.flush()
    w.close("completed", "all steps done")
    with serving(Watch(w.path, interval_s=0.5)) as url, browser() as b:
        page = b.new_page(viewport={"width": 1400, "height": 2400})
        page.goto(url, wait_until="domcontentloaded", timeout=PAGE_WAIT_MS)
        page.wait_for_function(f"window.labkitWatch.state && window.labkitWatch.state.samples "
                               f"=== {n} && !window.labkitWatch.state.catching_up && "
                               f"window.labkitWatch.drawn && window.labkitWatch.drawn['plot-gyro']",
                               timeout=PAGE_WAIT_MS)
        drawn = page.evaluate("['plot-gyro', 'plot-accel', 'plot-temp'].map(id => "
                              "document.getElementById(id).data.map(t => t.x.length))")
        extremes = page.evaluate("[Math.min(...document.getElementById('plot-gyro').data[2].y),"
                                 " Math.max(...document.getElementById('plot-gyro').data[2].y)]")
        page.evaluate("Plotly.relayout('plot-gyro', {'xaxis.range[0]': 1800, "
                      "'xaxis.range[1]': 1810})")
        page.wait_for_function("document.getElementById('plot-gyro').dataset.fullRate === "
                               "'true'", timeout=PAGE_WAIT_MS)
        zoomed = page.evaluate("document.getElementById('plot-gyro').data[2]")
    assert all(0 < k <= PLOT_POINTS_MAX for plot in drawn for k in plot), drawn
    assert extremes == [0, n - 1]                  # the hour's extremes are on screen
    k = np.arange(math.ceil(1800 * 133), math.floor(1810 * 133) + 1)
    np.testing.assert_array_equal(zoomed["y"], k)   # gyro z = row: every sample, in order
    np.testing.assert_allclose(zoomed["x"], k / 133.0, atol=1e-4)
