"""The steps of a plan: typed, immutable, each holding the exact commands it will send.

`labkit check` prints these objects and the engine executes these objects; nothing else reaches
an instrument. `acl` are ACL3000 lines, sent in order; `imu` names IMU400 commands (keys of
labkit.instruments.imu400_codec.COMMANDS). `worst_s` is the longest the step can take before it
completes or the engine gives up on it: the engine's timeouts are these numbers, and the plan's
worst-case excursions of limited axes are computed from them.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

from labkit.core.axes import AXES, AxisName


@dataclass(frozen=True)
class Reference:
    """The table's reference motion during a step: angles (None: not known) and rates, in
    (outer, middle, inner) order."""

    kind: Literal["static", "rate"]
    attitude_deg: tuple[float | None, float | None, float | None]
    rate_dps: tuple[float, float, float]

    def rate_of(self, axis: AxisName) -> float:
        return self.rate_dps[AXES.index(axis)]


@dataclass(frozen=True, kw_only=True)
class Step:
    kind: ClassVar[str] = "step"
    index: int                    # 0-based position in the procedure
    line: int                     # line of the step in the procedure file
    description: str
    expected_s: float             # nominal duration
    worst_s: float                # the longest it may take before completing or failing
    acl: tuple[str, ...] = ()     # ACL3000 lines, in order
    imu: tuple[str, ...] = ()     # IMU400 commands by name, in order


@dataclass(frozen=True, kw_only=True)
class ServoStep(Step):
    kind: ClassVar[str] = "servo"
    axes: tuple[AxisName, ...]
    on: bool


@dataclass(frozen=True, kw_only=True)
class MoveStep(Step):
    kind: ClassVar[str] = "position"
    targets_deg: tuple[tuple[AxisName, float], ...]

    @property
    def axes(self) -> tuple[AxisName, ...]:
        return tuple(a for a, _ in self.targets_deg)


@dataclass(frozen=True, kw_only=True)
class RateStep(Step):
    kind: ClassVar[str] = "rate"
    axis: AxisName
    rate_dps: float
    accel_dps2: float             # the ramp's acceleration (the step's or the station's limit)
    tolerance_dps: float          # steady when within this of the demand ...
    settle_s: float               # ... for this long
    # The first `limit_lines` of `acl` set the axis's rate-mode limit for this ramp; the engine
    # reads them back (`limit_queries`) before the demand. `limits_in_force`: every profiler
    # limit a step has set that differs from the station's, after this step: (axis, mode
    # letter, rate, acceleration).
    limit_lines: int = 0
    limit_queries: tuple[str, ...] = ()
    limits_in_force: tuple[tuple[str, str, float, float], ...] = ()


@dataclass(frozen=True, kw_only=True)
class StopStep(Step):
    kind: ClassVar[str] = "stop"
    axes: tuple[AxisName, ...]


@dataclass(frozen=True, kw_only=True)
class WaitStep(Step):
    kind: ClassVar[str] = "wait"
    duration_s: float
    reason: str = ""


@dataclass(frozen=True, kw_only=True)
class WarmupStep(Step):
    kind: ClassVar[str] = "warmup"
    duration_s: float
    reference: Reference


@dataclass(frozen=True, kw_only=True)
class ImuStep(Step):
    kind: ClassVar[str] = "imu"
    mode: Literal["continuous", "polled"]
    rate_hz: float


@dataclass(frozen=True, kw_only=True)
class RecordStep(Step):
    kind: ClassVar[str] = "record"
    duration_s: float
    label: str
    reference: Reference
    segment_kind: str = ""        # field records: 'parked' or 'drive'; else the reference's


@dataclass(frozen=True, kw_only=True)
class GpsStep(Step):
    kind: ClassVar[str] = "gps"
    period_s: float
    messages: tuple[str, ...]
    on_link_loss: Literal["abort", "continue"] = "abort"
    gps_commands: tuple[str, ...] = ()   # what an Ashtech receiver is sent (none for nmea)


@dataclass(frozen=True, kw_only=True)
class CheckStep(Step):
    kind: ClassVar[str] = "check"
    applies_to: str | None                 # the record a data check looks at
    packet_loss_max: float | None = None
    timing_faults_max: int | None = None
    temperature_min_c: float | None = None
    temperature_max_c: float | None = None
    rate_steady_axis: AxisName | None = None
    rate_steady_tolerance_dps: float | None = None
    reference: Reference | None = None


STEP_TYPES: tuple[type[Step], ...] = (ServoStep, MoveStep, RateStep, StopStep, WaitStep,
                                      WarmupStep, ImuStep, RecordStep, CheckStep, GpsStep)
