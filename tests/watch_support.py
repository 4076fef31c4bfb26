"""What the watcher's tests share: sessions written with the real writer, a watcher's server on a
free loopback port, plain HTTP requests to it, and headless Chromium through Playwright."""
from __future__ import annotations

import contextlib
import json
import os
import pathlib
import shutil
import threading
import time
import urllib.error
import urllib.request
from datetime import datetime, timezone

import numpy as np

from labkit.core.station import default_station
from labkit.session.writer import SessionWriter

START = datetime(2026, 12, 14, 16, 5, 1, tzinfo=timezone.utc)
PROCEDURES = pathlib.Path(__file__).resolve().parents[1] / "labkit" / "data" / "procedures"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync"]


def new_session(out, procedure="yaw_rate_6dps", rate_hz=20.0, **kw) -> SessionWriter:
    """A session as a run creates it: its procedure's text and the built-in station's snapshot."""
    args = dict(start_utc=START, procedure_name=procedure, imu_serial=10597059, mounting_id="M1",
                metadata={"stream_mode": "polled", "nominal_rate_hz": rate_hz, "simulated": True},
                procedure_text=(PROCEDURES / f"{procedure}.yaml").read_text(),
                station_yaml=default_station().snapshot_yaml(), flush_interval_s=1.0,
                background_flush=False)
    args.update(kw)
    return SessionWriter.create(out, **args)


def imu_rows(w: SessionWriter, k0: int, k1: int, rate_hz: float = 20.0):
    """Rows k0..k1 of a deterministic record: gyro z = k, the rest functions of k."""
    k = np.arange(k0, k1)
    t = k / rate_hz
    rate = np.stack([np.sin(k / 7.0), np.cos(k / 5.0), k.astype(float)], -1)
    acc = np.stack([0.01 * k, -0.01 * k, np.full(len(k), -9.78)], -1)
    w.append_imu(t, k % 65536, k, rate, acc, 30.0 + 0.001 * k)
    return t, rate, acc


def sha(path) -> str:
    import hashlib
    return hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()


@contextlib.contextmanager
def serving(watch):
    """The watcher's server in a thread, on a free port; its URL."""
    from labkit.watch.server import bind, serve, url_of

    sock = bind(0)
    url = url_of(sock)
    th = threading.Thread(target=serve, args=(watch, sock), daemon=True)
    th.start()
    deadline = time.monotonic() + 30
    while True:
        try:
            request(url + "api/state")
            break
        except (OSError, urllib.error.URLError):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
    try:
        yield url
    finally:
        watch.stop()
        th.join(10)


def request(url, method="GET", headers=None, timeout=30):
    """(status, headers, body bytes) of one plain HTTP request."""
    req = urllib.request.Request(url, method=method, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def state(url) -> dict:
    return json.loads(request(url + "api/state")[2])


def chromium_missing() -> str | None:
    """Why the browser tests cannot run here, or None."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install -e '.[test]')"
    if not os.path.exists(CHROMIUM) and shutil.which("chromium") is None:
        return "chromium is not installed (CI: apt-get update && apt-get install -y chromium)"
    return None


@contextlib.contextmanager
def browser():
    from playwright.sync_api import sync_playwright

    exe = CHROMIUM if os.path.exists(CHROMIUM) else shutil.which("chromium")
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


def save_artifact(png: pathlib.Path, name: str) -> None:
    artifacts = os.environ.get("LABKIT_ARTIFACTS_DIR")      # CI keeps the screenshots
    if artifacts:
        pathlib.Path(artifacts).mkdir(parents=True, exist_ok=True)
        shutil.copy(png, pathlib.Path(artifacts) / name)


# What the page says, read from its elements (data-* attributes hold the exact numbers).
PAGE_STATE_JS = """() => {
  const d = (id) => document.getElementById(id);
  return {status: d('status').dataset.status, run_s: d('run-time').dataset.value,
          samples: d('samples').dataset.value, step: d('step-current').dataset.index,
          step_text: d('step-current').textContent,
          outer_deg: d('angle-outer').dataset.value, outer_t_s: d('angle-outer').dataset.t,
          safe: d('safe-stop').dataset.state, safe_text: d('safe-stop').textContent,
          safe_t_s: d('safe-stop').dataset.t, messages: window.labkitWatch.messages,
          events: d('events').children.length};
}"""


def page_state(page) -> dict:
    s = page.evaluate(PAGE_STATE_JS)
    for k in ("run_s", "outer_deg", "outer_t_s", "safe_t_s"):
        s[k] = float(s[k]) if s.get(k) not in (None, "") else None
    for k in ("samples", "step"):
        s[k] = int(s[k]) if s.get(k) not in (None, "") else None
    return s
