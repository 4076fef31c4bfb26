"""A field session's receiver as the page shows it: the track on a local north/east plane,
PDOP, the fix status and the outages, read epoch by epoch as they are flushed.

Times are the host's receive times on the run clock (the receiver's own time is aligned to the
session only at the run's end); an import without host times uses the receiver's time.
"""
from __future__ import annotations

import math

import h5py
import numpy as np

from labkit.core.earth import radii_m
from labkit.session import layout as L
from labkit.watch.bins import MinMaxBins, Stride

SOLUTIONS = {0: "autonomous", 1: "differential", 2: "carrier float", 3: "carrier fixed"}
OUTAGE_PERIODS = 2.5            # no epoch for this many periods is an outage too (a silent line)
OUTAGES_KEPT = 500


class GpsView:
    def __init__(self, period_s: float | None, capacity: int = 1500):
        self.period_s = float(period_s) if period_s else None
        self.track = Stride(2, capacity)             # north, east (m) from the first fix
        self.pdop = MinMaxBins(1, capacity)
        self.rows = 0
        self.total = 0
        self.origin: tuple | None = None             # lat, lon (rad), h (m) of the first fix
        self.latest: dict | None = None
        self.fixes = self.no_fix = 0
        self.outages: list[dict] = []
        self.outages_total = 0
        self._open: dict | None = None               # the outage going on, if any
        self._last_t: float | None = None
        self.quality: dict = {}

    @property
    def behind(self) -> bool:
        return self.rows < self.total

    def last_time(self) -> float | None:
        return self._last_t

    def read(self, f: h5py.File, block_rows: int) -> None:
        g = f[L.GPS_FIXES.group]
        self.total = min(g[c.name].shape[0] for c in L.GPS_FIXES.columns)
        q = f[L.GPS_QUALITY][()]
        self.quality = {k: int(v) for k, v in zip(L.GPS_QUALITY_FIELDS, q)}
        for a in range(self.rows, self.total, block_rows):
            b = min(a + block_rows, self.total)
            cols = {c: g[c][a:b] for c in ("t_host_s", "t_rx_s", "lat_deg", "lon_deg", "h_m",
                                           "pdop", "hdop", "n_sats", "solution_type", "has_fix")}
            self._add(cols)
            self.rows = b

    def _add(self, c: dict) -> None:
        t = np.where(np.isfinite(c["t_host_s"]), c["t_host_s"], c["t_rx_s"])
        fix = c["has_fix"].astype(bool) & np.isfinite(c["lat_deg"]) & np.isfinite(c["lon_deg"])
        self.fixes += int(fix.sum())
        self.no_fix += int((~fix).sum())
        if self.origin is None and fix.any():
            k = int(np.argmax(fix))
            self.origin = (math.radians(c["lat_deg"][k]), math.radians(c["lon_deg"][k]),
                           float(c["h_m"][k]))
        if fix.any():
            n, e = self._north_east(c["lat_deg"][fix], c["lon_deg"][fix])
            self.track.add(t[fix], np.column_stack([n, e]))
        self.pdop.add(t, c["pdop"][:, None])
        self._outages(t, fix)
        k = len(t) - 1
        self.latest = {"t_s": float(t[k]), "has_fix": bool(fix[k]),
                       "lat_deg": _num(c["lat_deg"][k]), "lon_deg": _num(c["lon_deg"][k]),
                       "h_m": _num(c["h_m"][k]), "pdop": _num(c["pdop"][k]),
                       "hdop": _num(c["hdop"][k]), "n_sats": int(c["n_sats"][k]),
                       "solution": SOLUTIONS.get(int(c["solution_type"][k]), "unknown")}
        self._last_t = float(t[k])

    def _north_east(self, lat_deg, lon_deg):
        lat0, lon0, h0 = self.origin
        r_m, r_n = radii_m(lat0)
        # local level plane at the first fix: dN = dlat (R_M + h), dE = dlon (R_N + h) cos(lat0)
        north = (np.radians(lat_deg) - lat0) * (r_m + h0)
        east = (np.radians(lon_deg) - lon0) * (r_n + h0) * math.cos(lat0)
        return north, east

    def _outages(self, t: np.ndarray, fix: np.ndarray) -> None:
        """Stretches without a fix: epochs without one, and silences longer than
        OUTAGE_PERIODS periods between epochs."""
        gap = OUTAGE_PERIODS * self.period_s if self.period_s else None
        for ti, ok in zip(t.tolist(), fix.tolist()):
            if gap is not None and self._last_t is not None and ti - self._last_t > gap:
                if self._open is None:
                    self._start_outage(self._last_t, "no epochs")
            if ok:
                if self._open is not None:
                    self._open["t_end_s"] = ti
                    self._open["duration_s"] = ti - self._open["t_start_s"]
                    self._open = None
            elif self._open is None:
                self._start_outage(ti, "epochs without a fix")
            self._last_t = ti
        if self._open is not None:
            self._open["duration_s"] = self._last_t - self._open["t_start_s"]

    def _start_outage(self, t0: float, what: str) -> None:
        self._open = {"t_start_s": t0, "t_end_s": None, "duration_s": 0.0, "what": what}
        self.outages.append(self._open)
        self.outages_total += 1
        del self.outages[:-OUTAGES_KEPT]

    def summary(self) -> dict:
        return {"epochs": self.rows, "fixes": self.fixes, "no_fix": self.no_fix,
                "latest": self.latest, "outages": self.outages,
                "outages_total": self.outages_total, "quality": self.quality,
                "origin_deg": None if self.origin is None else
                [math.degrees(self.origin[0]), math.degrees(self.origin[1]), self.origin[2]],
                "track_points": self.track.n}


def _num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None
