"""Simulated records for the full model: a timeline of held table states through the simulator's
physics (World.imu_inputs with held gimbals, SensorProcess at the unit's rate, continuous).

The sensor runs through the whole timeline, moves and settling included, so its Gauss-Markov
wander and low-pass state carry across the gaps between records exactly as on the bench; only
the pieces with a label become segments.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labkit.calib.data import CalibInput, Segment
from labkit.core.site import LABSIM, Site
from labkit.sim.imu_errors import ImuErrorModel, SensorProcess
from labkit.sim.world import HeldGimbal, World


@dataclass(frozen=True)
class Piece:
    """The table held from t0_s to t1_s at angles_deg = (outer, middle, inner) at t0_s, the outer
    axis turning at outer_rate_dps; label None: not recorded."""

    t0_s: float
    t1_s: float
    angles_deg: tuple
    outer_rate_dps: float = 0.0
    label: str | None = None


@dataclass
class SimulatedUnit:
    data: CalibInput
    truth: dict                       # SensorProcess.to_truth_dict()
    mount_misalignment_rad: tuple
    temperature_c: np.ndarray


def simulate(pieces, model: ImuErrorModel, seed: int, rate_hz: float = 133.0,
             site: Site = LABSIM, mount_misalignment_rad=(0.0, 0.0, 0.0),
             turn_on=None) -> SimulatedUnit:
    """Run the sensor through the pieces (power-on at t = 0); one CalibInput with every sample."""
    seq = np.random.SeedSequence(seed)
    s_turn, s_sensor = seq.spawn(2)
    if turn_on is None:
        turn_on = model.draw_turn_on(np.random.default_rng(s_turn))
    end = max(p.t1_s for p in pieces)
    t = np.arange(int(np.floor(end * rate_hz))) / rate_hz
    w = np.zeros((t.size, 3))
    f = np.zeros((t.size, 3))
    segments = []
    for p in pieces:
        sel = (t >= p.t0_s) & (t < p.t1_s)
        if not sel.any():
            continue
        outer, middle, inner = p.angles_deg
        world = World(site=site, mount_misalignment_rad=tuple(mount_misalignment_rad),
                      gimbals={"outer": HeldGimbal(outer, p.outer_rate_dps, p.t0_s),
                               "middle": HeldGimbal(middle), "inner": HeldGimbal(inner)})
        w[sel], f[sel] = world.imu_inputs(t[sel])
        if p.label is not None:
            ts = t[sel]
            segments.append(Segment(label=p.label, kind="rate" if p.outer_rate_dps else "static",
                                    t_start_s=float(p.t0_s), t_end_s=float(ts[-1]),
                                    attitude_deg=(float(inner), float(middle), float(outer)),
                                    yaw_rate_dps=float(p.outer_rate_dps)))
    proc = SensorProcess(model, turn_on, rate_hz, 0.0, s_sensor)
    rate_dps, accel, temp = proc.step(t, np.rad2deg(w), f)
    data = CalibInput(t_s=t, rate_dps=rate_dps, accel_mps2=accel, segments=segments, site=site,
                      nominal_rate_hz=rate_hz, meta={"synthetic": True, "seed": seed})
    return SimulatedUnit(data, proc.to_truth_dict(), tuple(mount_misalignment_rad), temp)


def static_pieces(orientations_deg, dwell_s: float, gap_s: float = 2.0, warmup_s: float = 60.0,
                  rates_dps=None):
    """A simple timeline: warm-up at the first orientation, then each orientation (and outer
    rate) held for gap_s unrecorded and dwell_s recorded as `seg<i>`."""
    pieces, t = [], 0.0
    rates = [0.0] * len(orientations_deg) if rates_dps is None else list(rates_dps)
    pieces.append(Piece(0.0, warmup_s, tuple(orientations_deg[0])))
    t = warmup_s
    for i, (ori, r) in enumerate(zip(orientations_deg, rates)):
        pieces.append(Piece(t, t + gap_s, tuple(ori), r))
        start = tuple(ori) if not r else (ori[0] + r * gap_s, ori[1], ori[2])
        pieces.append(Piece(t + gap_s, t + gap_s + dwell_s, start, r, f"seg{i}"))
        t += gap_s + dwell_s
    return pieces
