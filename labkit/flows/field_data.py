"""FieldData for the navigator, from a recorded field session or from a drive simulated
in-process.

From a session: the IMU group (sample times from the unit's counter and the clock model), the
gps/ group (receiver epochs placed on the session clock by the stored alignment), the parked
record as the static period, the lever arm the run recorded; and, for a simulated drive, the
truth rebuilt from what the session stores (labkit.sim.drive), so the report shows errors
against it. From a scenario: the IMU through labkit.sim.imu_errors.SensorProcess (the very error
chain of the IMU simulator), the GPS through labkit.sim.gps_errors, the truth attached.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from labkit.core.errors import LabkitError
from labkit.core.site import Site
from labkit.nav.field import NATIVE_RATE_HZ, FieldData, FieldTruth, GpsSeries, ImuSeries
from labkit.session.gps import read_gps, receiver_elapsed_s
from labkit.session.store import SessionStore
from labkit.sim.drive import drive_truth
from labkit.sim.gps_errors import ScenarioGps
from labkit.sim.imu_errors import ImuErrorModel, SensorProcess
from labkit.sim.scenario import Scenario, load_scenario
from labkit.sim.vehicle import VehicleWorld


def field_data_from_scenario(scenario, seed: int | None = None, imu_rate_hz: float = 20.0,
                             polled: bool = True, native_rate_hz: float = NATIVE_RATE_HZ,
                             imu_errors=None, power_on_s: float = -120.0) -> FieldData:
    """Simulate a drive: IMU samples (polled or continuous) and GPS epochs, truth attached.

    The unit runs at native_rate_hz from power_on_s; a polled record keeps, at each poll, the
    newest native sample (so each sample carries the native stream's noise); a continuous one
    keeps them all. seed: None takes the scenario's.
    """
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    world = VehicleWorld(sc)
    s_turn_on, s_noise, s_gps = np.random.SeedSequence(sc.seed if seed is None else seed).spawn(3)
    model = ImuErrorModel() if imu_errors is None else imu_errors
    turn_on = model.draw_turn_on(np.random.default_rng(s_turn_on))
    sensor = SensorProcess(model, turn_on, native_rate_hz, power_on_s, s_noise)
    k0 = math.ceil(-power_on_s * native_rate_hz - 1e-9)
    k1 = math.floor((world.duration_s - power_on_s) * native_rate_hz + 1e-9)
    t_int = power_on_s + np.arange(k0, k1 + 1) / native_rate_hz
    rate, accel = np.empty((t_int.size, 3)), np.empty((t_int.size, 3))
    for a in range(0, t_int.size, 50_000):          # bounded memory for long drives
        sl = slice(a, a + 50_000)
        w, f = world.imu_inputs(t_int[sl])
        rate[sl], accel[sl], _ = sensor.step(t_int[sl], np.rad2deg(w), f)
    if polled and imu_rate_hz < native_rate_hz:
        t_poll = np.arange(0.0, world.duration_s, 1.0 / imu_rate_hz)
        idx = np.floor((t_poll - power_on_s) * native_rate_hz + 1e-9).astype(int) - k0
        idx = np.unique(np.clip(idx, 0, t_int.size - 1))
        t_int, rate, accel = t_int[idx], rate[idx], accel[idx]
        nominal = imu_rate_hz
    else:
        polled, nominal = False, native_rate_hz
    gps_src = ScenarioGps(world, s_gps)
    e = gps_src.fixes(gps_src.epoch_times(0.0, world.duration_s))
    gps = GpsSeries(e.t_s, e.has_fix, e.lat_deg, e.lon_deg, e.h_m, e.vel_ned_mps, e.pdop,
                    e.hdop, e.vdop, e.n_sats)
    parked = world.speed.parked_at_start_s
    static = (0.0, float(parked)) if parked > 0 else None
    return FieldData(
        imu=ImuSeries(t_int, rate, accel, float(nominal), bool(polled), native_rate_hz),
        gps=gps, lever_arm_m=np.asarray(sc.lever_arm_m, float), site=world.site,
        static_period_s=static,
        truth=FieldTruth(world, e, turn_on.bias_accel_mps2.copy(), turn_on.bias_gyro_dps.copy()),
        meta={"scenario": sc.name, "seed": sc.seed if seed is None else seed,
              "start_utc": sc.start_utc,
              "simulated": True, "gps_model": sc.gps.model_dump()})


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
    doc = md["sim_truth"]["drive"]
    drive = drive_truth(doc)
    t0 = float(md["sim_world_t0_s"])
    start = drive.scenario.start_posix_s
    t_world = (receiver_elapsed_s(np.asarray(g.utc_s, float)[keep],
                                  np.asarray(g.utc_sod_s, float)[keep], start)
               - float(doc["gps_clock_offset_s"]))
    e = drive.gps.fixes(t_world)
    e = replace(e, t_s=t_world - t0)
    imu = md["sim_truth"].get("imu") or {}
    return FieldTruth(SessionWorld(drive.world, t0), e,
                      np.asarray(imu.get("bias_accel_mps2", (np.nan,) * 3), float),
                      np.asarray(imu.get("bias_gyro_dps", (np.nan,) * 3), float))
