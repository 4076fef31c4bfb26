"""Servo model of one gimbal: the controller's modes, interlock and a time-optimal profiler.

Motion is a list of analytic segments (constant acceleration, or a sine with a smooth amplitude
ramp), so `state(t)` is exact at any instant, past or present; a command cuts the list at the
instant it takes effect and appends the new profile. Jerk limits are stored but not applied: the
real profiler's trapezoids are faithful enough for the IMU's inputs.
"""
from __future__ import annotations

import math
import threading
from bisect import bisect_right
from dataclasses import dataclass

import numpy as np

from labkit.core.angles import wrap_deg

MODES = ("off", "position", "rate", "synthesis", "abort")
LIMIT_MODES = "PRASTO"  # position, rate, absolute rate, synthesis, tracking, off
_MODE_LETTER = {"position": "P", "rate": "R", "synthesis": "S", "off": "O"}
_POLY, _SINE = 0, 1


class GimbalError(Exception):
    """The servo refuses a command in its present state (mapped to an ACL error code)."""

    def __init__(self, message: str, code: int = -221):
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class ModeLimit:
    rate_dps: float
    accel_dps2: float
    jerk_dps3: float = 0.0


@dataclass(frozen=True)
class AbsoluteLimits:
    """Factory limits of an axis; the abort profile brakes at `accel_dps2`."""

    rate_dps: float
    accel_dps2: float
    jerk_dps3: float = 0.0
    position_min_deg: float | None = None   # None: continuous rotation
    position_max_deg: float | None = None
    vtrip_dps: float = math.inf


@dataclass(frozen=True)
class _Seg:
    t0: float
    p0: float
    v0: float
    a0: float
    kind: int = _POLY
    center: float = 0.0   # sine: p = center + amp * s(u) * sin(omega*tau + phase), u = tau/ramp
    amp: float = 0.0
    omega: float = 0.0
    phase: float = 0.0
    ramp_s: float = 1.0


# --- pure profile planners: phases are (duration_s, acceleration_dps2) ------------------------

def rate_phases(v0: float, v_target: float, accel: float) -> list[tuple[float, float]]:
    """One constant-acceleration ramp: reaches the rate without overshoot."""
    dv = v_target - v0
    return [(abs(dv) / accel, math.copysign(accel, dv))] if dv else []


def position_phases(d: float, v0: float, vmax: float, amax: float) -> list[tuple[float, float]]:
    """Time-optimal phases covering displacement d and ending at rest, from rate v0."""
    stop = v0 * abs(v0) / (2.0 * amax)  # signed braking displacement
    if v0 and math.copysign(1.0, v0) * (d - stop) < 0:
        # Cannot stop in time (or moving away): brake to rest, then a rest-to-rest move.
        return [(abs(v0) / amax, -math.copysign(amax, v0))] + position_phases(d - stop, 0.0, vmax, amax)
    if d == 0 and v0 == 0:
        return []
    s = math.copysign(1.0, v0) if v0 else math.copysign(1.0, d)
    x, u0 = s * d, s * v0                       # work in the direction of travel: x >= 0, u0 >= 0
    vp = min(math.sqrt((2.0 * amax * x + u0 * u0) / 2.0), vmax)  # peak rate of the triangle, capped
    d1 = abs(vp * vp - u0 * u0) / (2.0 * amax)
    d3 = vp * vp / (2.0 * amax)
    cruise = max(x - d1 - d3, 0.0) / vp if vp > 0 else 0.0
    return [(abs(vp - u0) / amax, s * math.copysign(amax, vp - u0)), (cruise, 0.0), (vp / amax, -s * amax)]


def chain(t0: float, p0: float, v0: float, phases, p_end=None, v_end=None) -> tuple[list[_Seg], float]:
    """Segments for the phases, then a final constant-rate segment; returns (segments, t_end)."""
    segs, t, p, v = [], t0, p0, v0
    for dur, acc in phases:
        if dur <= 0.0:
            continue
        segs.append(_Seg(t, p, v, acc))
        p, v, t = p + v * dur + 0.5 * acc * dur * dur, v + acc * dur, t + dur
    segs.append(_Seg(t, p if p_end is None else p_end, v if v_end is None else v_end, 0.0))
    return segs, t


def _smoothstep(u):
    """s(u) = 3u^2 - 2u^3 on [0, 1], 1 after; with s' and s''."""
    u = np.clip(u, 0.0, 1.0)
    inside = u < 1.0
    return 3 * u**2 - 2 * u**3, np.where(inside, 6 * u - 6 * u**2, 0.0), np.where(inside, 6 - 12 * u, 0.0)


def _reach(a: float, b: float, c: float) -> float | None:
    """Smallest dt > 0 with a dt^2 + b dt + c = 0."""
    if a == 0:
        return -c / b if b and -c / b > 0 else None
    disc = b * b - 4 * a * c
    if disc < 0:
        return None
    q = math.sqrt(disc)
    roots = [r for r in sorted(((-b - q) / (2 * a), (-b + q) / (2 * a))) if r > 0]
    return roots[0] if roots else None


def first_trip(seg: _Seg, dur: float, vtrip: float, lo, hi) -> tuple[float, str] | None:
    """Earliest offset in [0, dur) where a polynomial segment exceeds vtrip or leaves [lo, hi]."""
    if seg.kind != _POLY:
        return None
    vt, eps = vtrip * (1 + 1e-9) + 1e-9, 1e-9  # a profile that just touches a limit must not trip
    a, b = 0.5 * seg.a0, seg.v0
    cands = []
    if abs(seg.v0) > vt:
        cands.append((0.0, "velocity trip"))
    elif seg.a0 and (math.copysign(vt, seg.a0) - seg.v0) / seg.a0 > 0:
        cands.append(((math.copysign(vt, seg.a0) - seg.v0) / seg.a0, "velocity trip"))
    # Beyond a limit (after braking past it), holding or coming back is allowed; going further
    # out trips at once.
    if lo is not None:
        if seg.p0 < lo - eps:
            dt = 0.0 if seg.v0 < 0 or (seg.v0 == 0 and seg.a0 < 0) else None
        else:
            dt = _reach(a, b, seg.p0 - (lo - eps))
        cands += [(dt, "position limit")] if dt is not None else []
    if hi is not None:
        if seg.p0 > hi + eps:
            dt = 0.0 if seg.v0 > 0 or (seg.v0 == 0 and seg.a0 > 0) else None
        else:
            dt = _reach(a, b, seg.p0 - (hi + eps))
        cands += [(dt, "position limit")] if dt is not None else []
    cands = [c for c in cands if c[0] < dur]
    return min(cands) if cands else None


class ProfiledGimbal:
    """One axis: mode, interlock, latched fault and the commanded motion, exact at any t."""

    def __init__(self, clock, absolute: AbsoluteLimits, *, position_deg: float = 0.0,
                 limits: dict[str, ModeLimit] | None = None, name: str = "axis"):
        self.clock, self.name = clock, name
        self.absolute = absolute
        default = ModeLimit(absolute.rate_dps, absolute.accel_dps2, absolute.jerk_dps3)
        self.limits = {m: (limits or {}).get(m, default) for m in LIMIT_MODES}
        self.position_min_deg, self.position_max_deg = absolute.position_min_deg, absolute.position_max_deg
        self.vtrip_dps = absolute.vtrip_dps
        self.mode, self.interlock, self.fault = "off", "open", None
        self.demand_position_deg, self.demand_rate_dps = float(position_deg), 0.0
        self.oscillator = (0.0, 1.0, 0.0)  # amplitude deg, frequency Hz, phase deg
        self._lock = threading.RLock()
        self._segs = [_Seg(-math.inf, float(position_deg), 0.0, 0.0)]
        self._t0s = [-math.inf]
        self._arrays = None
        self._t_end = -math.inf   # end of the current profile (start of its final segment)
        self._t_last = -math.inf  # latest instant a command took effect: keeps edits in order
        # (t_s, text, kind): kind 'fault' (injected, kept), 'trip' (the plan's own, replanned
        # with it) or 'stop' (an orderly stop due, e.g. an unkicked host-link watchdog; kept)
        self._events: list[tuple[float, str, str]] = []

    @property
    def continuous(self) -> bool:
        return self.position_min_deg is None and self.position_max_deg is None

    # --- evaluation ---------------------------------------------------------------------------
    def state(self, t_s):
        """(position_deg, rate_dps, accel_dps2) at simulated instants t_s (vectorised, exact)."""
        shape = np.shape(t_s)
        t = np.asarray(t_s, dtype=float).reshape(-1)
        with self._lock:
            if t.size:
                self._apply_events(min(float(t.max()), self.clock.now()))
            if self._arrays is None:
                cols = [[getattr(s, f) for s in self._segs]
                        for f in ("t0", "p0", "v0", "a0", "kind", "center", "amp", "omega", "phase",
                                  "ramp_s")]
                self._arrays = [np.array(c, dtype=float) for c in cols]
            t0, p0, v0, a0, kind, center, amp, omega, phase, ramp = self._arrays
        i = np.clip(np.searchsorted(t0, t, side="right") - 1, 0, None)
        dt = np.where(np.isfinite(t0[i]), t - t0[i], 0.0)
        pos = p0[i] + v0[i] * dt + 0.5 * a0[i] * dt * dt   # p = p0 + v0 dt + a dt^2 / 2
        rate = v0[i] + a0[i] * dt
        acc = a0[i].copy()
        sine = kind[i] == _SINE
        if np.any(sine):
            j, tau = i[sine], dt[sine]
            w, amp_j, rmp = omega[j], amp[j], ramp[j]
            s, ds, dds = _smoothstep(tau / rmp)
            th = w * tau + np.deg2rad(phase[j])
            sn, cs = np.sin(th), np.cos(th)
            pos[sine] = center[j] + amp_j * s * sn
            rate[sine] = amp_j * (ds / rmp * sn + s * w * cs)
            acc[sine] = amp_j * (dds / rmp**2 * sn + 2 * ds / rmp * w * cs - s * w * w * sn)
        return pos.reshape(shape), rate.reshape(shape), acc.reshape(shape)

    def held_over(self, t0_s: float, t1_s: float) -> float | None:
        """The position if the axis stands still at it for all of [t0_s, t1_s], else None (a
        shortcut for the sensor model: a parked table feels the same at every instant)."""
        with self._lock:
            self._apply_events(min(t1_s, self.clock.now()))
            i = max(bisect_right(self._t0s, t0_s) - 1, 0)
            if i + 1 < len(self._t0s) and self._t0s[i + 1] <= t1_s:
                return None                  # another segment starts within the interval
            seg = self._segs[i]
        if seg.kind == _SINE or seg.v0 != 0.0 or seg.a0 != 0.0:
            return None
        return seg.p0

    def state_at(self, t_s: float) -> tuple[float, float, float]:
        """Scalar state for the controller's read-backs (same segments, no array overhead)."""
        with self._lock:
            self._apply_events(min(t_s, self.clock.now()))
            seg = self._segs[max(bisect_right(self._t0s, t_s) - 1, 0)]
        if seg.kind == _SINE:
            p, v, a = self.state(np.array([t_s]))
            return float(p[0]), float(v[0]), float(a[0])
        dt = t_s - seg.t0 if math.isfinite(seg.t0) else 0.0
        return seg.p0 + seg.v0 * dt + 0.5 * seg.a0 * dt * dt, seg.v0 + seg.a0 * dt, seg.a0

    def profile_complete(self, t_s: float) -> tuple[bool, bool]:
        """(position profile complete, rate profile complete) at t_s."""
        with self._lock:
            self._apply_events(min(t_s, self.clock.now()))
            done = t_s >= self._t_end
            return done and self.mode in ("position", "off", "abort"), done and self.mode == "rate"

    def update(self, t_s: float | None = None) -> None:
        """Apply the faults due by t_s, so mode and interlock read back as of that instant."""
        with self._lock:
            self._apply_events(min(self.clock.now() if t_s is None else t_s, self.clock.now()))

    # --- commands -----------------------------------------------------------------------------
    def _now(self, t_s):
        t = self.clock.now() if t_s is None else float(t_s)
        t = max(t, self._t_last)
        self._apply_events(t)
        self._t_last = t
        return t

    def close_interlock(self, t_s=None):
        with self._lock:
            t = self._now(t_s)
            if self.interlock == "fault":
                raise GimbalError(f"{self.name} axis fault latched ({self.fault}): "
                                  "send :Interlock:Reset", -300)
            if self.interlock == "close":
                return
            self.interlock, self.mode = "close", "off"
            p, _, _ = self.state_at(t)
            self.demand_position_deg, self.demand_rate_dps = self._clamp(p), 0.0
            self._replan(t)

    def open_interlock(self, t_s=None):
        with self._lock:
            t = self._now(t_s)
            if self.interlock == "close":
                self.interlock, self.mode = "open", "abort"
                self._replan(t)

    def reset_faults(self, t_s=None):
        with self._lock:
            self._now(t_s)
            if self.interlock == "fault":
                self.interlock, self.fault = "open", None

    def trip(self, reason: str, t_s=None):
        """A latched fault: abort profile, interlock to Fault until reset_faults()."""
        with self._lock:
            t = self._now(t_s)
            self._trip(reason, t)

    def schedule_fault(self, t_s: float, reason: str):
        with self._lock:
            self._events.append((float(t_s), reason, "fault"))
            self._events.sort()

    def schedule_stop(self, t_s: float, reason: str, cancellable: bool = True):
        """At t_s the axis goes to OFF and its interlock opens (the abort profile brakes it),
        unless cancel_stops() comes first (not for a stop that is not `cancellable`: a
        controller restart); applied lazily like a fault, so exact at any t."""
        with self._lock:
            self._events.append((float(t_s), reason, "stop" if cancellable else "halt"))
            self._events.sort()

    def cancel_stops(self):
        with self._lock:
            self._events = [e for e in self._events if e[2] != "stop"]

    def set_mode(self, mode: str, t_s=None):
        if mode not in MODES:
            raise GimbalError(f"unknown mode {mode!r}", -224)
        with self._lock:
            t = self._now(t_s)
            if self.interlock != "close":
                if mode in ("off", "abort"):
                    return  # already braked and unpowered
                raise GimbalError(f"{self.name} axis interlock is {self.interlock}: close it first")
            if mode == "synthesis":
                if self.mode != "position":
                    raise GimbalError(f"{self.name} axis: synthesis is entered from position mode")
                self._start_sine(t)
                return
            self.mode = mode
            self._replan(t)

    def demand_position(self, position_deg: float, t_s=None, *, delta: bool = False):
        with self._lock:
            t = self._now(t_s)
            if delta:
                base = self.demand_position_deg if self.mode == "position" else self.state_at(t)[0]
                position_deg = base + position_deg
            self.demand_position_deg = self._clamp(float(position_deg))
            if self.mode == "position" and self.interlock == "close":
                self._replan(t)

    def demand_rate(self, rate_dps: float, t_s=None):
        with self._lock:
            t = self._now(t_s)
            self.demand_rate_dps = float(rate_dps)
            if self.mode == "rate" and self.interlock == "close":
                self._replan(t)

    def demand_oscillator(self, amplitude_deg: float, frequency_hz: float, phase_deg: float, t_s=None):
        """Stored; takes effect at the next entry to synthesis mode."""
        with self._lock:
            self._now(t_s)
            self.oscillator = (float(amplitude_deg), float(frequency_hz), float(phase_deg))

    def set_limit(self, letter: str, limit: ModeLimit, t_s=None):
        with self._lock:
            t = self._now(t_s)
            self.limits[letter] = limit
            if (self.interlock == "close" and _MODE_LETTER.get(self.mode) == letter
                    and self.mode != "synthesis"):
                self._replan(t)

    def set_soft_limits(self, *, low_deg=None, high_deg=None, vtrip_dps=None, t_s=None):
        """New position limits or velocity trip; a motion already beyond them trips at once."""
        with self._lock:
            t = self._now(t_s)
            if low_deg is not None:
                self.position_min_deg = float(low_deg)
            if high_deg is not None:
                self.position_max_deg = float(high_deg)
            if vtrip_dps is not None:
                self.vtrip_dps = float(vtrip_dps)
            if self.interlock == "close":
                self._events = [e for e in self._events if e[2] != "trip"]
                i = max(bisect_right(self._t0s, t) - 1, 0)
                if self._segs[i].kind == _POLY:
                    p, v, a = self.state_at(t)
                    self._watch([_Seg(t, p, v, a)] + self._segs[i + 1:])
                self._apply_events(t)

    # --- internals ----------------------------------------------------------------------------
    def _clamp(self, p: float) -> float:
        if self.continuous:
            return float(wrap_deg(p))
        lo = -math.inf if self.position_min_deg is None else self.position_min_deg
        hi = math.inf if self.position_max_deg is None else self.position_max_deg
        return min(max(p, lo), hi)

    def _trip(self, reason: str, t: float):
        self.interlock, self.fault, self.mode = "fault", reason, "abort"
        self._replan(t)

    def _apply_events(self, upto: float):
        while self._events and self._events[0][0] <= upto:
            t_ev, reason, kind = self._events.pop(0)
            if kind in ("stop", "halt"):
                if self.interlock == "close":
                    self._t_last = max(self._t_last, t_ev)
                    # OFF then interlock open in the same frame: what remains is the abort
                    # profile, as for `:Mode:Off n;:Int:Open n`
                    self.interlock, self.mode = "open", "abort"
                    self._replan(t_ev)
                continue
            if self.interlock == "fault":
                continue
            self._t_last = max(self._t_last, t_ev)
            self._trip(reason, t_ev)

    def _install(self, t: float, segs: list[_Seg], t_end: float):
        keep = bisect_right(self._t0s, t)
        while keep > 1 and self._t0s[keep - 1] >= t:
            keep -= 1
        self._segs = self._segs[:keep] + segs
        self._t0s = [s.t0 for s in self._segs]
        self._arrays, self._t_end = None, t_end
        self._events = [e for e in self._events if e[2] != "trip"]   # a new plan drops the old plan's trips
        if self.interlock == "close":
            self._watch(segs)

    def _watch(self, segs: list[_Seg]):
        """Schedule the trip the new profile would cause: velocity trip or position limit."""
        for k, seg in enumerate(segs):
            dur = segs[k + 1].t0 - seg.t0 if k + 1 < len(segs) else math.inf
            hit = first_trip(seg, dur, self.vtrip_dps, self.position_min_deg, self.position_max_deg)
            if hit is not None:
                self._events.append((seg.t0 + hit[0], hit[1], "trip"))
                self._events.sort()
                return

    def _replan(self, t: float):
        p, v, _ = self.state_at(t)
        if self.mode == "position":
            lim = self.limits["P"]
            target = self.demand_position_deg
            if self.continuous:  # shortest path from where a full brake would stop
                stop = p + v * abs(v) / (2 * lim.accel_dps2)
                target = stop + float(wrap_deg(target - stop))
            phases = position_phases(target - p, v, lim.rate_dps, lim.accel_dps2)
            segs, t_end = chain(t, p, v, phases, p_end=target, v_end=0.0)
        elif self.mode == "rate":
            lim = self.limits["R"]
            r = max(-lim.rate_dps, min(lim.rate_dps, self.demand_rate_dps))
            segs, t_end = chain(t, p, v, rate_phases(v, r, lim.accel_dps2), v_end=r)
        else:  # off brakes at the OFF limit; abort (and an open interlock) as hard as allowed
            acc = self.limits["O"].accel_dps2 if self.mode == "off" else self.absolute.accel_dps2
            segs, t_end = chain(t, p, v, rate_phases(v, 0.0, acc), v_end=0.0)
        self._install(t, segs, t_end)

    def _start_sine(self, t: float):
        amp, f_hz, ph = self.oscillator
        w = 2 * math.pi * f_hz
        lim = self.limits["S"]
        if amp * w > lim.rate_dps or amp * w * w > lim.accel_dps2:
            raise GimbalError(f"{self.name} axis: oscillator peak rate {amp * w:.3f} deg/s or "
                              f"acceleration {amp * w * w:.3f} deg/s^2 exceeds the synthesis limits", -222)
        # The sine runs about the position demand, once the position profile has finished; its
        # amplitude ramps in over one period so position and rate stay continuous.
        t_start = max(t, self._t_end)
        center = self.state_at(t_start)[0]
        self.mode = "synthesis"
        self._install(t_start, [_Seg(t_start, center, 0.0, 0.0, _SINE, center, amp, w, ph, 1.0 / f_hz)],
                      math.inf)
