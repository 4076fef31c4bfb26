"""The table's three gimbals: names, the envelope a station allows, the 53M-2B's physical one.

Axis order everywhere is (outer, middle, inner) = (yaw, pitch, roll). Numbers are the
controller's axis numbers on this station (configuration, never code).
"""
from __future__ import annotations

import math
from typing import Annotated, Literal, Mapping, TypeVar, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from labkit.core.errors import EnvelopeError

AxisName = Literal["outer", "middle", "inner"]
AXES: tuple[AxisName, ...] = get_args(AxisName)      # yaw, pitch, roll
# The key of a per-axis mapping: AxisName from a station, plain text where a driver takes a name
# from its caller and checks it itself.
AxisKey = TypeVar("AxisKey", bound=str)

Finite = Annotated[float, Field(allow_inf_nan=False)]


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True,
                              validate_default=True)


class AxisLimits(_Frozen):
    """One axis: its controller number and the envelope every demand must stay in."""

    number: Annotated[int, Field(ge=1, le=8)]
    max_rate_dps: Annotated[float, Field(gt=0, le=10000)]
    max_accel_dps2: Annotated[float, Field(gt=0, le=100000)]
    position_min_deg: Finite | None = None          # None and None: continuous rotation
    position_max_deg: Finite | None = None

    @field_validator("position_max_deg")
    @classmethod
    def _limits_pair(cls, hi, info: ValidationInfo):
        if "position_min_deg" not in info.data:
            return hi                      # position_min_deg itself was wrong: reported there
        lo = info.data["position_min_deg"]
        if (lo is None) != (hi is None):
            raise ValueError("give both position_min_deg and position_max_deg, or neither "
                             "(neither means the axis turns without limit)")
        if lo is not None and not lo < hi:
            raise ValueError(f"position_min_deg ({lo}) must be below position_max_deg ({hi})")
        return hi

    @property
    def limited(self) -> bool:
        return self.position_min_deg is not None

    @property
    def continuous(self) -> bool:
        return not self.limited

    def position_bounds(self) -> tuple[float, float] | None:
        """(low, high) in degrees on a limited axis, None on one that turns without limit."""
        if self.position_min_deg is None or self.position_max_deg is None:
            return None
        return self.position_min_deg, self.position_max_deg


class PhysicalAxis(_Frozen):
    """What the table itself can do; a station may only narrow it."""

    max_rate_dps: Annotated[float, Field(gt=0)]
    max_accel_dps2: Annotated[float, Field(gt=0)]


# Contraves 53M-2B (thesis table 2.2): maximum rates and peak accelerations (4.8, 6.4 and
# 15 rad/s^2) of the outer, middle and inner axes.
TABLE_53M2B: dict[AxisName, PhysicalAxis] = {
    "outer": PhysicalAxis(max_rate_dps=500.0, max_accel_dps2=round(math.degrees(4.8), 3)),
    "middle": PhysicalAxis(max_rate_dps=750.0, max_accel_dps2=round(math.degrees(6.4), 3)),
    "inner": PhysicalAxis(max_rate_dps=1000.0, max_accel_dps2=round(math.degrees(15.0), 3)),
}


def full_envelope(physical: dict[AxisName, PhysicalAxis] = TABLE_53M2B) -> dict[AxisName, AxisLimits]:
    """Axes 1, 2, 3 at the physical maxima, all continuous: what the simulator's table can do."""
    return {a: AxisLimits(number=i + 1, max_rate_dps=physical[a].max_rate_dps,
                          max_accel_dps2=physical[a].max_accel_dps2)
            for i, a in enumerate(AXES)}


def _finite(v) -> bool:
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


def check_envelope(axes: Mapping[AxisKey, AxisLimits], *, position_deg: dict | None = None,
                   rate_dps: dict | None = None, accel_dps2: dict | None = None) -> None:
    """Raise EnvelopeError naming the axis, the value and the limit of the first demand outside."""
    def cfg(name):
        if name not in axes:
            raise EnvelopeError(f"unknown axis {name!r}; configured axes: {', '.join(axes)}")
        return axes[name]

    def must_be_finite(name, what, v):
        if not _finite(v):
            raise EnvelopeError(f"{name} axis: {what} {v!r} is not a finite number")

    for name, p in (position_deg or {}).items():
        c = cfg(name)
        must_be_finite(name, "position", p)
        if c.position_min_deg is not None and p < c.position_min_deg:
            raise EnvelopeError(f"{name} axis: position {p:g} deg is below the limit "
                                f"{c.position_min_deg:g} deg")
        if c.position_max_deg is not None and p > c.position_max_deg:
            raise EnvelopeError(f"{name} axis: position {p:g} deg is above the limit "
                                f"{c.position_max_deg:g} deg")
    for name, r in (rate_dps or {}).items():
        c = cfg(name)
        must_be_finite(name, "rate", r)
        if abs(r) > c.max_rate_dps:
            raise EnvelopeError(f"{name} axis: rate {r:g} deg/s exceeds the limit "
                                f"{c.max_rate_dps:g} deg/s")
    for name, a in (accel_dps2 or {}).items():
        c = cfg(name)
        must_be_finite(name, "acceleration", a)
        if abs(a) > c.max_accel_dps2:
            raise EnvelopeError(f"{name} axis: acceleration {a:g} deg/s^2 exceeds the limit "
                                f"{c.max_accel_dps2:.6g} deg/s^2")
