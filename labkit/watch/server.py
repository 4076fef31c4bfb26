"""The page: a Starlette app on 127.0.0.1, pushed to by server-sent events, run by uvicorn.

Every route answers GET and nothing else, so the page can show a run and never command one.
Each browser connection gets its own cursor into the follower's records, and is sent only what
is new to it once a look has found something: the plots' bins from the first one that changed,
the events it has not seen. The plotting library is the one the `plotly` package ships, served
from that package's own files: no asset comes from the network.
"""
from __future__ import annotations

import json
import math
import os
import threading
import time
from importlib import resources

import anyio
import numpy as np
from starlette.applications import Starlette
from starlette.middleware import Middleware
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Route

from labkit.core.errors import SessionError
from labkit.session.peek import pid_alive
from labkit.watch.find import NextSession
from labkit.watch.follow import Follower

HOST = "127.0.0.1"
PUSH_CHECK_S = 0.2            # how often a connection looks for a new version
KEEPALIVE_S = 15.0
STATIC = ("index.html", "watch.js", "watch.css")
_TYPES = {"html": "text/html; charset=utf-8", "js": "text/javascript; charset=utf-8",
          "css": "text/css; charset=utf-8"}


def plotly_js_path():
    """plotly.min.js as the installed `plotly` package ships it."""
    return resources.files("plotly").joinpath("package_data", "plotly.min.js")


class Watch:
    """The follower of one session (or, until it appears, the wait for it) and the loop that
    looks at the file every `interval_s`. `linger_s`: after the session has ended (or the run
    that was to write it is gone), serve that much longer and then stop."""

    def __init__(self, path=None, *, next_in=None, writer_pid: int | None = None,
                 interval_s: float = 1.0, linger_s: float | None = None, follower_kw=None):
        self.follower_kw = follower_kw or {}
        self.follower = Follower(path, **self.follower_kw) if path is not None else None
        self.next = NextSession(next_in, writer_pid) if next_in is not None else None
        self.writer_pid = writer_pid
        self.interval_s, self.linger_s = interval_s, linger_s
        self.waiting = None if self.follower else f"waiting for the next session in {next_in}"
        self.stopping = threading.Event()
        self.on_done = None                  # called once when the watch decides to stop
        self._attach_version = 0
        self._over_since: float | None = None

    @property
    def version(self) -> tuple:
        return (self._attach_version, self.follower.version if self.follower else 0)

    def look(self) -> None:
        if self.follower is None and self.next is not None:
            found = self.next.find()
            if found is not None:
                self.follower = Follower(found, **self.follower_kw)
                self.waiting = None
                self._attach_version += 1
        if self.follower is not None:
            self.follower.look()

    def loop(self) -> None:
        while not self.stopping.is_set():
            try:
                self.look()
            except Exception as e:  # noqa: BLE001 - the page says it; the watch goes on
                if self.follower is not None:
                    self.follower._set_error(f"internal error: {type(e).__name__}: {e}")
            if self._should_stop():
                self.stop()
                return
            self.stopping.wait(self.interval_s)

    def _should_stop(self) -> bool:
        if self.linger_s is None:
            return False
        ended = self.follower is not None and self.follower.state.get("status", {}).get("ended")
        parent_gone = self.writer_pid is not None and not pid_alive(self.writer_pid)
        if parent_gone and self.follower is None:
            return True                       # the run ended before it wrote a session
        if not (ended or parent_gone):
            self._over_since = None
            return False
        if self._over_since is None:
            self._over_since = time.monotonic()
        return time.monotonic() - self._over_since >= self.linger_s

    def stop(self) -> None:
        if not self.stopping.is_set():
            self.stopping.set()
            if self.on_done is not None:
                self.on_done()

    # -- what a connection is sent ---------------------------------------------------------
    def message(self, cursor: dict) -> dict:
        """Everything new to the connection whose cursor this is (updated in place)."""
        fol = self.follower
        if fol is None:
            return {"type": "waiting", "waiting": self.waiting}
        with fol.lock:
            if cursor.get("attach") != self._attach_version:
                cursor.clear()
                cursor["attach"] = self._attach_version
            msg = {"type": "update", "version": list(self.version), "error": fol.error,
                   "state": _clean(fol.state), "series": {}}
            if fol.info is not None and not cursor.get("info"):
                msg["info"] = _clean(fol.info)
                cursor["info"] = True
            seen = cursor.get("events", -1)
            msg["events"] = [e for e in fol.events if e["i"] > seen]
            if fol.events:
                cursor["events"] = fol.events[-1]["i"]
            named = [("imu", fol.imu, 6), ("table", fol.table, 5)]
            if fol.gps is not None:
                named += [("pdop", fol.gps.pdop, 3), ("track", fol.gps.track, 2)]
            for name, bins, decimals in named:
                part = _series(bins, cursor.get(name), decimals)
                if part is not None:
                    msg["series"][name] = part
                    cursor[name] = (bins.gen, bins.stable)
        return msg


def _series(bins, cur, decimals: int) -> dict | None:
    """The bins a connection lacks: all of them after a merge, else from its last stable one."""
    start = cur[1] if cur is not None and cur[0] == bins.gen else 0
    if cur is not None and cur[0] == bins.gen and start >= bins.n:
        return None
    t, v = bins.points(start)
    per_column_t = t.ndim == 2
    k = 2 if per_column_t else 1              # points per bin
    return {"gen": bins.gen, "start": k * start,
            "width": getattr(bins, "width", getattr(bins, "stride", 1)),
            "t": [_numbers(t[:, j], 4) for j in range(t.shape[1])] if per_column_t
            else _numbers(t, 4),
            "v": [_numbers(v[:, j], decimals) for j in range(v.shape[1])]}


def _numbers(a: np.ndarray, decimals: int) -> list:
    a = np.round(np.asarray(a, float), decimals)
    out = a.tolist()
    if not np.isfinite(a).all():
        out = [x if math.isfinite(x) else None for x in out]
    return out


def _clean(doc):
    """JSON-safe: NaN and infinities as null, numpy scalars as numbers."""
    if isinstance(doc, dict):
        return {str(k): _clean(v) for k, v in doc.items()}
    if isinstance(doc, (list, tuple)):
        return [_clean(v) for v in doc]
    if isinstance(doc, (np.floating, float)):
        x = float(doc)
        return x if math.isfinite(x) else None
    if isinstance(doc, np.integer):
        return int(doc)
    if isinstance(doc, np.ndarray):
        return _clean(doc.tolist())
    return doc


def make_app(watch: Watch) -> Starlette:
    static = resources.files("labkit.watch").joinpath("static")

    async def page(request: Request) -> Response:
        return Response(static.joinpath("index.html").read_bytes(), media_type=_TYPES["html"],
                        headers={"Cache-Control": "no-store"})

    async def asset(request: Request) -> Response:
        name = request.path_params["name"]
        if name not in STATIC:
            return Response("not found", status_code=404)
        return Response(static.joinpath(name).read_bytes(),
                        media_type=_TYPES[name.rsplit(".", 1)[1]],
                        headers={"Cache-Control": "no-store"})

    async def plotly_js(request: Request) -> Response:
        return FileResponse(str(plotly_js_path()), media_type=_TYPES["js"],
                            headers={"Cache-Control": "max-age=86400"})

    async def state(request: Request) -> Response:
        msg = await anyio.to_thread.run_sync(watch.message, {})
        return Response(json.dumps(msg), media_type="application/json")

    async def window(request: Request) -> Response:
        q = request.query_params
        fol = watch.follower
        try:
            series = q.get("series", "imu")
            t0, t1 = float(q["t0"]), float(q["t1"])
            points = max(10, min(20000, int(q.get("points", 4000))))
            if series not in ("imu", "table") or not (math.isfinite(t0) and math.isfinite(t1)):
                raise ValueError(series)
        except (KeyError, ValueError):
            return JSONResponse({"error": "series=imu|table&t0=S&t1=S[&points=N]"}, 400)
        if fol is None:
            return JSONResponse({"error": "no session yet"}, 404)
        try:
            got = await anyio.to_thread.run_sync(fol.window, series, t0, t1, points)
        except (SessionError, OSError, KeyError, RuntimeError, ValueError) as e:
            return JSONResponse({"error": str(e)}, 503)
        got["t"] = [_numbers(x, 4) for x in got["t"]]
        got["v"] = [_numbers(x, 6) for x in got["v"]]
        return Response(json.dumps(got), media_type="application/json")

    async def stream(request: Request) -> Response:
        async def events():
            cursor: dict = {}
            sent = None
            quiet_since = time.monotonic()
            while not watch.stopping.is_set():
                if await request.is_disconnected():
                    return
                v = watch.version
                if v != sent:
                    msg = await anyio.to_thread.run_sync(watch.message, cursor)
                    sent = v
                    quiet_since = time.monotonic()
                    yield f"data: {json.dumps(msg)}\n\n"
                elif time.monotonic() - quiet_since > KEEPALIVE_S:
                    quiet_since = time.monotonic()
                    yield ": still here\n\n"
                await anyio.sleep(PUSH_CHECK_S)
            yield f"data: {json.dumps({'type': 'closing'})}\n\n"

        return StreamingResponse(events(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})

    async def no_icon(request: Request) -> Response:
        return Response(status_code=204)

    routes = [Route("/", page, methods=["GET"]),
              Route("/favicon.ico", no_icon, methods=["GET"]),
              Route("/static/{name}", asset, methods=["GET"]),
              Route("/assets/plotly.min.js", plotly_js, methods=["GET"]),
              Route("/api/state", state, methods=["GET"]),
              Route("/api/window", window, methods=["GET"]),
              Route("/api/stream", stream, methods=["GET"])]
    # A page elsewhere in the browser could reach a loopback server through a name it
    # controls (DNS rebinding): only the loopback names are answered.
    return Starlette(routes=routes, middleware=[
        Middleware(TrustedHostMiddleware, allowed_hosts=["127.0.0.1", "localhost"])])


def serve(watch: Watch, sock) -> None:
    """Serve on an already bound socket until Ctrl-C, SIGTERM or the watch's own end."""
    import uvicorn

    config = uvicorn.Config(make_app(watch), log_level="warning", access_log=False,
                            lifespan="off", ws="none", timeout_graceful_shutdown=2)
    server = uvicorn.Server(config)

    def done():
        server.should_exit = True

    watch.on_done = done
    looker = threading.Thread(target=watch.loop, name="watch-looks", daemon=True)
    looker.start()
    try:
        server.run(sockets=[sock])
    finally:
        watch.stop()
        looker.join(timeout=5)


def bind(port: int):
    """A listening socket on 127.0.0.1 (port 0: any free one)."""
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    if os.name == "posix":
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((HOST, port))
    sock.listen(64)
    return sock


def url_of(sock) -> str:
    host, port = sock.getsockname()[:2]
    return f"http://{host}:{port}/"
