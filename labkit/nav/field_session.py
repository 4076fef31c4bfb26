"""FieldData from a recorded field session: the IMU group (sample times from the unit's counter
and the clock model), the gps/ group (receiver epochs placed on the session clock by the stored
alignment), the parked record as the static period, the lever arm the run recorded; and, for a
simulated drive, the truth rebuilt from what the session stores (labkit.sim.drive), so the
report shows errors against it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from labkit.core.errors import LabkitError
from labkit.core.site import Site
from labkit.nav.field import FieldData, FieldTruth, GpsSeries, ImuSeries


@dataclass
class SessionWorld:
    """A drive's world seen on the session clock: world time = session time + t0_s."""

    world: object
    t0_s: float

    def state(self, t_s):
        t = np.atleast_1d(np.asarray(t_s, float))
        st = self.world.state(t + self.t0_s)
        st.t_s = t
        return st

    def antenna(self, t_s):
        return self.world.antenna(np.asarray(t_s, float) + self.t0_s)

    @property
    def duration_s(self) -> float:
        return self.world.duration_s - self.t0_s


def _strictly_increasing(t: np.ndarray) -> np.ndarray:
    """Rows to keep so that t increases strictly (a sample read twice is kept once)."""
    keep = np.ones(t.size, bool)
    if t.size:
        best = -np.inf
        for i, v in enumerate(t):          # short loop over a mask the vectorised form misses
            if not v > best:
                keep[i] = False
            else:
                best = v
    return keep


def field_data_from_session(path) -> FieldData:
    from labkit.session.gps import read_gps
    from labkit.session.store import SessionStore

    s = SessionStore.open(path)
    md = s.meta.get("metadata", {})
    if len(s.imu) < 10:
        raise LabkitError(f"{path}: {len(s.imu)} IMU samples: not a field record to navigate")
    try:
        g = read_gps(path)
    except LabkitError as e:
        raise LabkitError(f"{e} (record the receiver with a field procedure, or add a download "
                          "with labkit import-gps)") from None
    t = np.asarray(s.imu.t_s, float)
    ok = np.isfinite(t) & np.isfinite(s.imu.rate_dps).all(1) & np.isfinite(s.imu.accel_mps2).all(1)
    ok &= _strictly_increasing(np.where(ok, t, -np.inf))
    imu = ImuSeries(t[ok], np.asarray(s.imu.rate_dps)[ok], np.asarray(s.imu.accel_mps2)[ok],
                    float(s.nominal_rate_hz), s.stream_mode == "polled", float(s.native_rate_hz))
    keep = np.isfinite(g.t_s) & _strictly_increasing(np.where(np.isfinite(g.t_s), g.t_s, -np.inf))
    fix = g.has_fix[keep]
    gps = GpsSeries(g.t_s[keep], fix, g.lat_deg[keep], g.lon_deg[keep], g.h_m[keep],
                    g.vel_ned_mps[keep], g.pdop[keep], g.hdop[keep], g.vdop[keep],
                    g.n_sats[keep])
    parked = [x for x in s.segments if x.kind == "parked" and math.isfinite(x.t_end_s)]
    static = (float(parked[0].t_start_s), float(parked[0].t_end_s)) if parked else None
    lever = md.get("lever_arm_m")
    if lever is None and s.station is not None and s.station.gps is not None:
        lever = s.station.gps.lever_arm_m
    site = _start_site(gps, static, s.site)
    truth = _truth(md, g, keep) if (md.get("sim_truth") or {}).get("drive") else None
    meta = {"session": str(s.path), "start_utc": s.meta.get("start_utc"), "status": s.status,
            "simulated": bool(md.get("simulated")),
            "scenario": md.get("sim_scenario"), "seed": md.get("sim_seed"),
            "gps_alignment": g.alignment.to_dict(), "procedure": md.get("procedure_name")}
    return FieldData(imu=imu, gps=gps, lever_arm_m=np.asarray(lever or (0, 0, 0), float),
                     site=site, static_period_s=static, truth=truth, meta=meta)


def _start_site(gps: GpsSeries, static, fallback: Site) -> Site:
    """Where the drive starts: the mean fix of the parked record, else the first fix."""
    fix = np.asarray(gps.has_fix, bool)
    if not fix.any():
        return fallback
    sel = fix
    if static is not None:
        sel = fix & (gps.t_s >= static[0]) & (gps.t_s <= static[1])
        if not sel.any():
            sel = fix
    i = np.flatnonzero(sel)
    if static is None:
        i = i[:1]
    return Site(name="drive start", latitude_deg=float(np.mean(gps.lat_deg[i])),
                longitude_deg=float(np.mean(gps.lon_deg[i])), height_m=float(np.mean(gps.h_m[i])))


def _truth(md: dict, g, keep) -> FieldTruth:
    """The simulated drive, on the session clock: the world shifted by the world time at the
    session's start; the receiver's epochs at their true instants (from the receiver's own UTC,
    exact in the simulation) with their injected errors."""
    from labkit.sim.drive import drive_truth

    doc = md["sim_truth"]["drive"]
    drive = drive_truth(doc)
    t0 = float(md["sim_world_t0_s"])
    start = drive.scenario.start_posix_s
    from labkit.session.gps import receiver_elapsed_s

    t_world = (receiver_elapsed_s(np.asarray(g.utc_s, float)[keep],
                                  np.asarray(g.utc_sod_s, float)[keep], start)
               - float(doc["gps_clock_offset_s"]))
    e = drive.gps.fixes(t_world)
    e = replace(e, t_s=t_world - t0)
    imu = md["sim_truth"].get("imu") or {}
    return FieldTruth(SessionWorld(drive.world, t0), e,
                      np.asarray(imu.get("bias_accel_mps2", (np.nan,) * 3), float),
                      np.asarray(imu.get("bias_gyro_dps", (np.nan,) * 3), float))
