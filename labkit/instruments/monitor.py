"""The safety monitor's rules: what a table may be doing during each step of a plan, and the
read-backs that say it is not.

The plan (labkit.procedure.plan) writes, for every step, what each axis may do while the step
runs (`StepExpect`): whether its interlock may be closed (or must be), the range of rates it may
read, the acceleration its profile allows, and for an axis with position limits the angles it
may reach (its limits, and while it turns the plan's worst-case excursion). The run's own
telemetry and the guardian, each on its own link, hold every read of position, rate and
interlock against the step in force with `check`; a violation stops the table.

The tolerances are part of the plan (`labkit check` prints them) and deliberately coarse: they
catch a table doing something the plan did not ask (another client's demand, a controller that
ignored a limit, lost its state or clamps nothing), not the controller's own small errors.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

RATE_TOL_DPS = 0.5          # a rate read-back may differ this much from the plan's ...
RATE_TOL_FRACTION = 0.02    # ... plus this fraction of the rate
ACCEL_TOL_FRACTION = 0.10   # an acceleration may exceed its profile limit by this fraction ...
RATE_NOISE_DPS = 0.05       # ... plus the noise of two rate reads over the interval
ACCEL_MIN_DT_S = 0.05       # accelerations from reads at least this far apart
POSITION_TOL_DEG = 0.5      # beyond a limit or the worst-case excursion


def tolerance_text() -> str:
    return (f"rates within {RATE_TOL_DPS:g} deg/s + {100 * RATE_TOL_FRACTION:g} % of the plan's, "
            f"accelerations within {100 * ACCEL_TOL_FRACTION:g} % (+{RATE_NOISE_DPS:g} deg/s "
            f"between reads) of the step's profile, limited axes within {POSITION_TOL_DEG:g} deg "
            "of their limits and worst-case excursion (and able to stop inside them at the "
            "station's acceleration), interlocks closed only on the axes the "
            "step servos")


@dataclass(frozen=True)
class AxisExpect:
    closed_ok: bool                 # the interlock may be closed during the step
    closed_required: bool           # ... and must be (servoed before and after it)
    rate_lo_dps: float              # the range of rates the plan allows (before tolerance)
    rate_hi_dps: float
    accel_max_dps2: float           # the profile's acceleration limit (0: held at a rate)
    pos_lo_deg: float | None = None  # a limited axis: the angles it may reach
    pos_hi_deg: float | None = None
    brake_dps2: float = 0.0         # ... and the station's acceleration it brakes at (0: unknown)

    def rate_band(self) -> tuple[float, float]:
        tol = RATE_TOL_DPS + RATE_TOL_FRACTION * max(abs(self.rate_lo_dps), abs(self.rate_hi_dps))
        return self.rate_lo_dps - tol, self.rate_hi_dps + tol


@dataclass(frozen=True)
class StepExpect:
    index: int                      # the step's index in the plan (-1: before the first step)
    label: str                      # what the step is, for the messages
    axes: dict                      # axis name -> AxisExpect

    def to_dict(self) -> dict:
        return {"index": self.index, "label": self.label,
                "axes": {a: asdict(e) for a, e in self.axes.items()}}

    @classmethod
    def from_dict(cls, d: dict) -> "StepExpect":
        return cls(int(d["index"]), str(d["label"]),
                   {a: AxisExpect(**e) for a, e in d["axes"].items()})


@dataclass(frozen=True)
class AxisRead:
    """One axis in one read-back."""

    position_deg: float
    rate_dps: float
    interlock: str                  # close, open, fault


def check(expect: StepExpect, t_s: float, read: dict, previous: tuple | None = None,
          uncertainty_s: float = 0.0) -> list[str]:
    """What in `read` (axis -> AxisRead, taken at t_s) the step does not allow; `previous`:
    (t_s, read, uncertainty_s) of the same reader's last read-back, for the accelerations.
    A read's uncertainty is how long its round trip took: the controller sampled somewhere in
    it (nothing in virtual time), so an acceleration is allowed over the interval widened by
    both reads' uncertainties."""
    out = []
    for a, e in expect.axes.items():
        r = read.get(a)
        if r is None:
            continue
        where = f"{a} axis during {expect.label}"
        if r.interlock == "close" and not e.closed_ok:
            out.append(f"{where}: interlock closed, and the plan does not servo this axis here")
        elif r.interlock == "open" and e.closed_required:
            out.append(f"{where}: interlock open, and the plan has it closed (the controller "
                       "restarted, or another client opened it)")
        lo, hi = e.rate_band()
        if not (math.isfinite(r.rate_dps) and lo <= r.rate_dps <= hi):
            want = (f"{e.rate_lo_dps:g}" if e.rate_lo_dps == e.rate_hi_dps
                    else f"{e.rate_lo_dps:g} .. {e.rate_hi_dps:g}")
            out.append(f"{where}: turning at {r.rate_dps:+.3f} deg/s, the plan commands {want} "
                       f"deg/s (tolerance {lo:g} .. {hi:g})")
        if e.pos_lo_deg is not None:
            out += _reach(e, where, r, uncertainty_s)
        if previous is not None:
            t0, before, u0 = previous
            dt, p = t_s - t0, before.get(a)
            if p is not None and dt >= ACCEL_MIN_DT_S:
                span = dt + u0 + uncertainty_s
                allowed = e.accel_max_dps2 * (1 + ACCEL_TOL_FRACTION) * span + 2 * RATE_NOISE_DPS
                dv = abs(r.rate_dps - p.rate_dps)
                if dv > allowed:
                    out.append(f"{where}: accelerating at {dv / dt:.1f} deg/s^2 ({p.rate_dps:+.3f} "
                               f"to {r.rate_dps:+.3f} deg/s in {dt:.3f} s), the step's profile "
                               f"allows {e.accel_max_dps2:g} deg/s^2")
    return out


def _reach(e: AxisExpect, where: str, r: AxisRead, uncertainty_s: float) -> list[str]:
    """A limited axis outside the angles it may reach, or turning so that, braked now at the
    station's acceleration, it would come to rest outside them: a stop then still ends inside."""
    assert e.pos_lo_deg is not None and e.pos_hi_deg is not None
    lo, hi = e.pos_lo_deg - POSITION_TOL_DEG, e.pos_hi_deg + POSITION_TOL_DEG
    if not lo <= r.position_deg <= hi:
        return [f"{where}: at {r.position_deg:.3f} deg, outside the {e.pos_lo_deg:g} .. "
                f"{e.pos_hi_deg:g} deg it may reach"]
    if e.brake_dps2 <= 0 or not math.isfinite(r.rate_dps):
        return []
    v = r.rate_dps
    # rest = x + v |v| / (2 a): the braking distance, plus the read's age at that rate
    rest = r.position_deg + v * abs(v) / (2.0 * e.brake_dps2) + v * uncertainty_s
    if lo <= rest <= hi:
        return []
    return [f"{where}: at {r.position_deg:.3f} deg turning {v:+.3f} deg/s, it cannot stop "
            f"before {rest:.3f} deg (braking at {e.brake_dps2:g} deg/s^2), outside the "
            f"{e.pos_lo_deg:g} .. {e.pos_hi_deg:g} deg it may reach"]
