"""Procedure + station -> plan: the checked, printable list of exactly what a run will send.

`compile_plan` validates the file (schema), then walks the steps tracking each axis's servo,
mode, angle and rate, so that every demand is checked against the station's envelope, every
record knows the table's reference motion, and every axis with position limits provably stays
inside them. Choices made here (docs/procedures.md explains them):
- every motion step completes before the next one starts (the engine waits in position / for a
  steady rate), so durations add up; moves follow a trapezoidal profile at the station's limits;
- each step has a worst case (`worst_s`): the engine's timeout for it. An axis with position
  limits may turn only if its worst-case excursion stays inside them: the ramp, every step it
  turns through at its worst-case duration, the time a stop takes to reach the controller, and
  the braking distance at the off-mode deceleration;
- the controller is told the station's limits before the first step and reads them back, so it
  enforces them whatever is sent later;
- positioning an axis that is in rate mode is an error: write `stop` first;
- an angle never set by a position step is unknown: moves from it are timed for the longest
  path and a record needs every angle known;
- a record (and a rate check) needs the IMU configured by an earlier `imu` step, and one
  procedure uses one IMU configuration;
- motion while an axis's servo is off is an error, and the procedure must end with no axis
  turning (`stop` or `servo: off`); the engine's safe stop runs on every exit anyway;
- a field procedure (`table: none`) has no table step and sends no controller line at all; it
  records the IMU and, after a `gps` step, the GPS receiver. Its records may say `until:
  drive_start | drive_end`: compiled against a simulated drive (a scenario) they last until the
  car moves off (less START_ALLOWANCE_S for the run's own start-up) or to the drive's end.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from typing import Any, Callable

from labkit.core.angles import wrap_deg
from labkit.core.axes import AXES, AxisName, check_envelope
from labkit.core.errors import ConfigError, EnvelopeError
from labkit.core.station import Station
from labkit.core.yamlsrc import LoadedYaml
from labkit.instruments import acl_commands as acl
from labkit.instruments.monitor import AxisExpect, StepExpect, tolerance_text
from labkit.instruments.imu400_codec import COMMANDS, PACKET_LEN
from labkit.procedure import schema as sch
from labkit.procedure.steps import (CheckStep, GpsStep, ImuStep, MoveStep, RateStep, RecordStep,
                                    Reference, ServoStep, Step, StopStep, WaitStep, WarmupStep)

BITS_PER_BYTE_8N1 = 10
# Worst cases. A profile the controller runs is exact; these margins cover a slow read-back, a
# controller frame or two, and a busy host. Each is the engine's timeout for that step.
MOTION_FACTOR = 1.5            # worst = 1.5 x the nominal profile time ...
MOTION_MARGIN_S = 5.0          # ... + 5 s
RATE_SETTLE_S = 1.0            # a rate is steady after staying within tolerance this long
RATE_TOLERANCE_DPS = 0.01
SEGMENT_TAIL_S = 1.0           # a record waits this long (clock time) for packets in flight
IMU_SETUP_S = 2.0              # mode commands with their replies
CHECK_S = 0.5
STOP_LATENCY_S = 0.5           # from any fault to the safe-stop lines at the controller
# A field run's session starts this long (world time, at most) after the simulated drive's
# zero: identifying the IMU and the receiver. A record `until: drive_start` ends this much
# before the car moves off, so it holds no motion.
START_ALLOWANCE_S = 5.0
TABLE_STEPS = ("servo", "position", "orient", "rate", "stop")


@dataclass(frozen=True)
class Excursion:
    """The worst-case angular range a limited axis can sweep while it turns."""

    axis: AxisName
    low_deg: float
    high_deg: float
    limit_low_deg: float
    limit_high_deg: float
    rate_line: int


@dataclass(frozen=True)
class Plan:
    procedure_path: str
    procedure_text: str
    name: str
    station: Station
    steps: tuple[Step, ...]
    imu_mode: str                      # 'continuous' | 'polled' | 'none'
    imu_rate_hz: float                 # the native rate when the procedure never configures it
    start_acl: tuple[str, ...]         # before the first step: control, format, limits
    limit_queries: tuple[str, ...]     # read back after the start lines; must match
    safe_stop_acl: tuple[str, ...]     # on every exit, however the run ends
    excursions: tuple[Excursion, ...] = ()
    # What each axis may do during each step (labkit.instruments.monitor): the run's telemetry
    # and the guardian hold the table to it. [0] is before the first step; [k + 1] step k.
    expectations: tuple[StepExpect, ...] = ()
    description: str = ""
    table: str = "station"             # 'none': a field procedure, no table opened
    scenario: str | None = None        # the simulated drive the `until` records were fitted to

    @property
    def field(self) -> bool:
        return self.table == "none"

    @property
    def gps_step(self):
        return next((s for s in self.steps if isinstance(s, GpsStep)), None)

    @property
    def procedure_sha256(self) -> str:
        return hashlib.sha256(self.procedure_text.encode("utf-8")).hexdigest()

    @property
    def total_duration_s(self) -> float:
        return sum(s.expected_s for s in self.steps)

    @property
    def worst_duration_s(self) -> float:
        return sum(s.worst_s for s in self.steps)

    def expectation(self, step_index: int) -> StepExpect | None:
        """What the table may do during step `step_index` (-1: before the first step)."""
        k = step_index + 1
        return self.expectations[k] if 0 <= k < len(self.expectations) else None

    def command_lines(self) -> list[str]:
        """Every ACL command line a completed run sends, in order (queries excluded)."""
        out = list(self.start_acl)
        for s in self.steps:
            out += s.acl
        return out + list(self.safe_stop_acl)


def move_time_s(distance_deg: float, max_rate_dps: float, accel_dps2: float) -> float:
    """Rest-to-rest time of a trapezoidal (or triangular) profile."""
    d = abs(distance_deg)
    if d * accel_dps2 >= max_rate_dps ** 2:                  # reaches max rate: cruise phase
        return d / max_rate_dps + max_rate_dps / accel_dps2
    return 2.0 * math.sqrt(d / accel_dps2)                     # triangle: d = a (t/2)^2


def motion_worst_s(nominal_s: float) -> float:
    return MOTION_FACTOR * nominal_s + MOTION_MARGIN_S


def start_lines(station: Station) -> list[str]:
    """Exclusive control, ASCII replies, latched faults cleared, every axis in OFF, the station's
    envelope into the controller's own limits, then the host-link watchdog if the station has
    one."""
    nums = [station.axis(a).number for a in AXES]
    wd = station.table.watchdog
    return (acl.commands_start(nums)
            + acl.limit_program_lines(station.axis_configs(), station.table.limit_form)
            + (list(wd.arm) if wd is not None else []))


def safe_stop_lines(station: Station) -> list[str]:
    nums = [station.axis(a).number for a in AXES]
    wd = station.table.watchdog
    return acl.commands_safe_stop(nums) + (list(wd.disarm) if wd is not None else [])


@dataclass
class _Axis:
    name: AxisName
    limited: bool
    servo: bool = False
    rate_mode: bool = False
    position_deg: float | None = None
    rate_dps: float = 0.0
    rate_line: int = 0          # line and index of the rate step that set the present rate
    rate_index: int = 0
    r_accel_dps2: float = 0.0   # the rate-mode acceleration limit the controller holds now
    # worst-case reach while turning: the farthest the axis may be (both ways) at this point
    reach_low_deg: float = 0.0
    reach_high_deg: float = 0.0
    swept_low_deg: float = math.inf
    swept_high_deg: float = -math.inf


class _Compiler:
    def __init__(self, proc: sch.Procedure, loaded: LoadedYaml, station: Station, scenario=None):
        self.proc, self.loaded, self.station = proc, loaded, station
        self.field = proc.table == "none"
        self.scenario = scenario           # labkit.sim.scenario.Scenario, or None
        self.gps_line = 0
        self.axes = {a: _Axis(a, station.axis(a).limited,
                              r_accel_dps2=station.axis(a).max_accel_dps2) for a in AXES}
        self.configs = station.axis_configs()
        self.imu: tuple[str, float] | None = None
        self.imu_line = 0
        self.labels: dict[str, int] = {}
        self.last_record: str | None = None
        self.steps: list[Step] = []
        self.excursions: dict[AxisName, Excursion] = {}
        self.i = 0

    # -- helpers ------------------------------------------------------------------------------
    def err(self, path: tuple, message: str) -> ConfigError:
        return self.loaded.error(("steps", self.i) + path, message)

    @property
    def line(self) -> int:
        return self.loaded.line_of(("steps", self.i))

    def number(self, axis: str) -> int:
        return self.station.axis(axis).number

    def base(self, description: str, expected_s: float, worst_s: float, acl_lines=(), imu=()):
        return dict(index=self.i, line=self.line, description=description,
                    expected_s=float(expected_s), worst_s=float(worst_s), acl=tuple(acl_lines),
                    imu=tuple(imu))

    def envelope(self, path: tuple, axis: AxisName, **demand) -> None:
        try:
            check_envelope({axis: self.configs[axis]}, **{k: {axis: v} for k, v in demand.items()})
        except EnvelopeError as exc:
            raise self.err(path, f"{exc} (station limits)") from None

    def need_servo(self, path: tuple, axes) -> None:
        for a in axes:
            if not self.axes[a].servo:
                raise self.err(path, f"the {a} axis servo is off: add `servo: on` before moving it")

    def elapse(self, expected_s: float, worst_s: float, what: str, skip: _Axis | None = None) -> None:
        """Axes in rate mode advance during a step."""
        for ax in self.axes.values():
            if ax.rate_mode and ax is not skip:
                self.advance(ax, expected_s, worst_s, ax.rate_dps, what)

    def advance(self, ax: _Axis, expected_s: float, worst_s: float, mean_rate_dps: float,
                what: str) -> None:
        """Move a turning axis on; a limited axis must stay inside its limits even in the worst
        case, including the stop that may come at any instant."""
        if ax.position_deg is None or expected_s < 0:
            return
        new = ax.position_deg + mean_rate_dps * expected_s
        lim = self.station.axis(ax.name)
        bounds = lim.position_bounds()
        if bounds is None:                   # turns without limit (not ax.limited)
            ax.position_deg = wrap_deg(new)
            return
        limit_low_deg, limit_high_deg = bounds
        ax.position_deg = new
        # worst case: the step runs its full worst time at the axis's present rate
        travel = abs(ax.rate_dps) * worst_s
        ax.reach_low_deg = ax.reach_low_deg - (travel if ax.rate_dps < 0 else 0.0)
        ax.reach_high_deg = ax.reach_high_deg + (travel if ax.rate_dps > 0 else 0.0)
        brake = abs(ax.rate_dps) * STOP_LATENCY_S + ax.rate_dps ** 2 / (2.0 * lim.max_accel_dps2)
        low = ax.reach_low_deg - (brake if ax.rate_dps < 0 else 0.0)
        high = ax.reach_high_deg + (brake if ax.rate_dps > 0 else 0.0)
        ax.swept_low_deg, ax.swept_high_deg = min(ax.swept_low_deg, low), max(ax.swept_high_deg, high)
        self.excursions[ax.name] = Excursion(ax.name, ax.swept_low_deg, ax.swept_high_deg,
                                             limit_low_deg, limit_high_deg, ax.rate_line)
        if low < limit_low_deg or high > limit_high_deg:
            bound = limit_high_deg if high > limit_high_deg else limit_low_deg
            far = high if high > limit_high_deg else low
            raise self.err((), f"the {ax.name} axis, turning at {ax.rate_dps:g} deg/s since line "
                               f"{ax.rate_line}, could reach {far:.1f} deg during this {what} in "
                               f"the worst case (every wait and timeout at its longest, "
                               f"{STOP_LATENCY_S:g} s to stop and "
                               f"{ax.rate_dps ** 2 / (2.0 * lim.max_accel_dps2):.2f} deg of "
                               f"braking), beyond its limit {bound:g} deg")

    def reference(self, need_known: bool) -> Reference:
        unknown = [a for a in AXES if self.axes[a].position_deg is None]
        if need_known and unknown:
            raise self.err((), f"the {', '.join(unknown)} angle is not known: add a position step "
                               f"before recording (the record needs the table's reference attitude)")
        outer, middle, inner = (self.axes[a] for a in AXES)     # in AXES order
        r_outer, r_middle, r_inner = ((ax.rate_dps if ax.rate_mode else 0.0)
                                      for ax in (outer, middle, inner))
        rates = (r_outer, r_middle, r_inner)
        return Reference("rate" if any(rates) else "static",
                         (outer.position_deg, middle.position_deg, inner.position_deg), rates)

    # -- steps --------------------------------------------------------------------------------
    def servo(self, p: sch.ServoParams) -> None:
        axes = tuple(AXES) if p.axes == "all" else tuple(dict.fromkeys(p.axes))
        nums = [self.number(a) for a in axes]
        if p.state:
            brake = 0.0
            for a in axes:
                self.axes[a].servo = True
        else:
            brake = self.brake(axes)
            for a in axes:
                self.axes[a].servo = False
        self.steps.append(ServoStep(
            **self.base(f"servo {'on' if p.state else 'off'}: {', '.join(axes)}", brake,
                        motion_worst_s(brake), acl.commands_servo(nums, p.state)),
            axes=axes, on=p.state))

    def brake(self, axes) -> float:
        """Bring turning axes to rest at their acceleration limit; they end holding position."""
        dt = 0.0
        stopping = [self.axes[a] for a in axes if self.axes[a].rate_mode]
        for ax in stopping:
            dt = max(dt, abs(ax.rate_dps) / self.station.axis(ax.name).max_accel_dps2)
        for ax in stopping:
            t = abs(ax.rate_dps) / self.station.axis(ax.name).max_accel_dps2
            self.advance(ax, t, motion_worst_s(t), ax.rate_dps / 2.0, "stop")
            ax.rate_mode, ax.rate_dps = False, 0.0
        for ax in self.axes.values():      # axes not stopped here keep turning meanwhile
            if ax.rate_mode:
                self.advance(ax, dt, motion_worst_s(dt), ax.rate_dps, "stop")
        return dt

    def orient(self, p: sch.OrientParams) -> None:
        from labkit.procedure.orient import OrientError, orient_angles

        spec = p.spec()
        try:
            g = orient_angles(spec, self.station.mounting)
        except OrientError as e:
            raise self.err(("orient", e.field) if e.field else ("orient",), e.detail) from None
        named = ", ".join(f"{k} {v}" for k, v in spec.items())
        self.position(sch.PositionParams(outer_deg=g.outer_deg, middle_deg=g.middle_deg,
                                         inner_deg=g.inner_deg),
                      kind="orient", what=f"orient {named}: ")

    def position(self, p: sch.PositionParams, kind: str = "position", what: str = "") -> None:
        targets = p.targets_deg()
        for a, deg in targets.items():
            path = (kind, f"{a}_deg") if kind == "position" else (kind,)
            self.need_servo(path, [a])
            ax = self.axes[a]
            if ax.rate_mode:
                raise self.err(path, f"the {a} axis is turning at {ax.rate_dps:g} deg/s (rate step "
                                     f"at line {ax.rate_line}): add `stop` before positioning it")
            self.envelope(path, a, position_deg=deg)
        duration, notes = 0.0, []
        for a, deg in targets.items():
            ax, lim = self.axes[a], self.station.axis(a)
            bounds = lim.position_bounds()    # None exactly when not ax.limited
            if ax.position_deg is None:
                dist = (max(deg - bounds[0], bounds[1] - deg) if bounds is not None else 180.0)
                notes.append(a)
            else:
                dist = deg - ax.position_deg if ax.limited else wrap_deg(deg - ax.position_deg)
            duration = max(duration, move_time_s(dist, lim.max_rate_dps, lim.max_accel_dps2))
        self.elapse(duration, motion_worst_s(duration), "move")
        for a, deg in targets.items():
            self.axes[a].position_deg = deg if self.axes[a].limited else wrap_deg(deg)
        desc = what + "move " + ", ".join(f"{a} to {d:g} deg" for a, d in targets.items())
        if notes:
            desc += f" (start angle of {', '.join(notes)} unknown: timed for the longest path)"
        self.steps.append(MoveStep(
            **self.base(desc, duration, motion_worst_s(duration),
                        acl.commands_move_to({self.number(a): d for a, d in targets.items()})),
            targets_deg=tuple(targets.items())))

    def rate(self, p: sch.RateParams) -> None:
        a, ax, lim = p.axis, self.axes[p.axis], self.station.axis(p.axis)
        self.need_servo(("rate", "axis"), [a])
        if ax.limited and not p.allow_limited_axis:
            raise self.err(("rate", "axis"),
                           f"the {a} axis has position limits ({lim.position_min_deg:g} .. "
                           f"{lim.position_max_deg:g} deg): turning it needs allow_limited_axis: true")
        if p.rate_dps == 0:
            raise self.err(("rate", "rate_dps"), "a zero rate leaves the axis unlocked: use `stop`")
        self.envelope(("rate", "rate_dps"), a, rate_dps=p.rate_dps)
        if p.accel_dps2 is not None:
            self.envelope(("rate", "accel_dps2"), a, accel_dps2=p.accel_dps2)
        accel = p.accel_dps2 if p.accel_dps2 is not None else lim.max_accel_dps2
        if ax.limited and ax.position_deg is None:
            raise self.err(("rate", "axis"), f"the {a} axis has position limits and its angle is not "
                                             "known: add a position step first")
        v0 = ax.rate_dps if ax.rate_mode else 0.0
        ramp_s = abs(p.rate_dps - v0) / accel
        worst = motion_worst_s(ramp_s) + RATE_SETTLE_S
        lines: list[str] = []
        if not math.isclose(accel, ax.r_accel_dps2):
            # the rate-mode profiler limit for this ramp (and until another rate step resets it)
            lines += acl.limit_mode_lines(lim.number, "R", lim.max_rate_dps, accel,
                                          self.station.table.limit_form)
            ax.r_accel_dps2 = accel
        n_limit = len(lines)
        lines += acl.commands_rate(lim.number, p.rate_dps)
        self.elapse(ramp_s + RATE_SETTLE_S, worst, "ramp", skip=ax)
        if not ax.rate_mode and ax.limited and ax.position_deg is not None:   # known: see above
            ax.reach_low_deg = ax.reach_high_deg = ax.position_deg
        # this axis: the ramp at the mean rate, then the settle time at the new rate; the worst
        # case is the new rate (the larger in magnitude, or v0) for the whole worst time
        ax.rate_mode, ax.rate_line, ax.rate_index = True, self.line, self.i
        ax.rate_dps = p.rate_dps if abs(p.rate_dps) >= abs(v0) else v0
        self.advance(ax, ramp_s, worst, (v0 + p.rate_dps) / 2.0, "ramp")
        ax.rate_dps = p.rate_dps
        if ax.position_deg is not None:
            ax.position_deg = (ax.position_deg + p.rate_dps * RATE_SETTLE_S)
            if not ax.limited:
                ax.position_deg = wrap_deg(ax.position_deg)
        desc = (f"turn {a} at {p.rate_dps:g} deg/s (ramp {ramp_s:.2f} s at {accel:g} deg/s^2"
                f"{', station limit' if p.accel_dps2 is None else ''}; steady within "
                f"{RATE_TOLERANCE_DPS:g} deg/s for {RATE_SETTLE_S:g} s)")
        queries = (tuple(acl.limit_readback_queries({a: lim}, self.station.table.limit_form))
                   if n_limit else ())
        in_force = tuple((name, "R", self.station.axis(name).max_rate_dps, x.r_accel_dps2)
                         for name, x in self.axes.items()
                         if not math.isclose(x.r_accel_dps2, self.station.axis(name).max_accel_dps2))
        self.steps.append(RateStep(**self.base(desc, ramp_s + RATE_SETTLE_S, worst, lines),
                                   axis=a, rate_dps=p.rate_dps, accel_dps2=accel,
                                   tolerance_dps=RATE_TOLERANCE_DPS, settle_s=RATE_SETTLE_S,
                                   limit_lines=n_limit, limit_queries=queries,
                                   limits_in_force=in_force))

    def stop(self, p: sch.StopParams) -> None:
        axes = tuple(AXES) if p.axes == "all" else tuple(dict.fromkeys(p.axes))
        duration = self.brake(axes)
        self.steps.append(StopStep(
            **self.base(f"stop {', '.join(axes)} (zero rate, hold position)", duration,
                        motion_worst_s(duration), acl.commands_stop([self.number(a) for a in axes])),
            axes=axes))

    def wait(self, p: sch.WaitParams) -> None:
        self.elapse(p.duration_s, p.duration_s + SEGMENT_TAIL_S, "wait")
        self.steps.append(WaitStep(
            **self.base(f"wait {p.duration_s:g} s" + (f": {p.reason}" if p.reason else ""),
                        p.duration_s, p.duration_s + SEGMENT_TAIL_S),
            duration_s=p.duration_s, reason=p.reason))

    def warmup(self, p: sch.WarmupParams) -> None:
        ref = self.reference(need_known=False)
        self.elapse(p.duration_s, p.duration_s + SEGMENT_TAIL_S, "warm-up")
        self.steps.append(WarmupStep(
            **self.base(f"IMU warm-up {p.duration_s:g} s", p.duration_s,
                        p.duration_s + SEGMENT_TAIL_S),
            duration_s=p.duration_s, reference=ref))

    def imu_step(self, p: sch.ImuParams) -> None:
        native = self.station.imu.native_rate_hz
        wire_hz = self.station.imu.baudrate / BITS_PER_BYTE_8N1 / PACKET_LEN
        if p.mode == "continuous":
            if p.rate_hz is not None and not math.isclose(p.rate_hz, native):
                raise self.err(("imu", "rate_hz"), f"continuous mode runs at the unit's native "
                                                   f"{native:g} Hz; use mode: polled for other rates")
            rate = native
        else:
            if p.rate_hz is None:        # the schema requires it when polled; said here too
                raise self.err(("imu", "rate_hz"), "polled mode needs rate_hz (e.g. rate_hz: 20)")
            rate = p.rate_hz
            if rate > native:
                raise self.err(("imu", "rate_hz"), f"polling at {rate:g} Hz is faster than the "
                                                   f"unit's {native:g} Hz output")
        if rate > wire_hz:
            raise self.err(("imu", "rate_hz" if p.rate_hz is not None else "mode"),
                           f"{rate:g} Hz needs more than the {self.station.imu.baudrate} baud line "
                           f"carries ({wire_hz:.0f} packets/s)")
        if self.imu is not None and self.imu != (p.mode, rate):
            raise self.err(("imu",), f"the IMU was configured {self.imu[0]} at {self.imu[1]:g} Hz "
                                     f"at line {self.imu_line}; one procedure records at one rate")
        if self.imu is None:
            self.imu, self.imu_line = (p.mode, rate), self.line
        desc = (f"IMU scaled, continuous at {rate:g} Hz (native rate)" if p.mode == "continuous"
                else f"IMU scaled, polled at {rate:g} Hz")
        self.elapse(0.0, IMU_SETUP_S, "IMU set-up")
        self.steps.append(ImuStep(**self.base(desc, 0.0, IMU_SETUP_S,
                                              imu=("scaled", "continuous" if p.mode == "continuous"
                                                   else "polled")),
                                  mode=p.mode, rate_hz=rate))

    def record(self, p: sch.RecordParams) -> None:
        if self.imu is None:
            raise self.err(("record",), "the IMU is not configured: add an `imu` step "
                                        "(e.g. imu: {mode: continuous}) before recording")
        if p.label in self.labels:
            raise self.err(("record", "label"), f"label {p.label!r} already used at line "
                                                f"{self.labels[p.label]}")
        if self.field:
            self.field_record(p)
            return
        for key in ("parked", "until"):
            if getattr(p, key) not in (None, False):
                raise self.err(("record", key), f"{key} is for field procedures (table: none)")
        ref = self.reference(need_known=True)
        self.labels[p.label] = self.line
        self.last_record = p.label
        self.elapse(p.duration_s, p.duration_s + SEGMENT_TAIL_S, "record")
        mode, rate = self.imu
        n = int(round(p.duration_s * rate))
        att = ", ".join(f"{v:g}" for v in ref.attitude_deg)
        motion = (f"table static at ({att}) deg" if ref.kind == "static" else
                  f"table from ({att}) deg turning " + ", ".join(
                      f"{a} {r:g} deg/s" for a, r in zip(AXES, ref.rate_dps) if r))
        polls = (f"; IMU '{COMMANDS['get'].decode('ascii')}' (get) every {1000.0 / rate:.1f} ms"
                 if mode == "polled" else "")
        self.steps.append(RecordStep(
            **self.base(f"record {p.label!r} for {p.duration_s:g} s at {rate:g} Hz (~{n} samples); "
                        f"{motion}{polls}", p.duration_s, p.duration_s + SEGMENT_TAIL_S),
            duration_s=p.duration_s, label=p.label, reference=ref))

    def field_record(self, p: sch.RecordParams) -> None:
        """A record in a vehicle: no table, no reference attitude; `until` fits it to the
        simulated drive when the plan is compiled against one."""
        if p.until == "drive_start" and not p.parked:
            raise self.err(("record", "until"), "until: drive_start records the car parked: "
                                                "add parked: true")
        if self.imu is None:
            raise self.err(("record",), "the IMU is not configured: add an `imu` step "
                                        "(e.g. imu: {mode: continuous}) before recording")
        duration, note = p.duration_s, ""
        if p.until is not None and self.scenario is not None:
            from labkit.sim.vehicle import SpeedProfile
            prof = SpeedProfile(self.scenario.motion)
            start = sum(s.expected_s for s in self.steps)
            if p.until == "drive_start":
                duration = prof.parked_at_start_s - START_ALLOWANCE_S - start
                what = (f"until {START_ALLOWANCE_S:g} s before the car moves off at "
                        f"{prof.parked_at_start_s:g} s")
            else:
                duration = prof.duration_s - start
                what = f"to the end of the drive at {prof.duration_s:.1f} s"
            if not duration > 0:
                raise self.err(("record", "until"), f"scenario {self.scenario.name!r}: nothing "
                                                    f"left to record {what}")
            note = f"; simulated drive {self.scenario.name!r}: {what}"
        elif p.until is not None:
            note = ("; on a simulated drive: until the car moves off" if p.until == "drive_start"
                    else "; on a simulated drive: to the drive's end")
        mode, rate = self.imu
        self.labels[p.label] = self.line
        self.last_record = p.label
        kind = "parked" if p.parked else "drive"
        polls = (f"; IMU '{COMMANDS['get'].decode('ascii')}' (get) every {1000.0 / rate:.1f} ms"
                 if mode == "polled" else "")
        gps = "" if self.gps_line else "; no GPS (no gps step before it)"
        self.steps.append(RecordStep(
            **self.base(f"record {p.label!r} ({kind}) for {duration:g} s at {rate:g} Hz "
                        f"(~{int(round(duration * rate))} samples){polls}{gps}{note}",
                        duration, duration + SEGMENT_TAIL_S),
            duration_s=duration, label=p.label, segment_kind=kind,
            reference=Reference("static", (None, None, None), (0.0, 0.0, 0.0))))

    def gps(self, p: sch.GpsParams) -> None:
        if not self.field:
            raise self.err(("gps",), "a gps step belongs to a field procedure: add `table: none`")
        if self.gps_line:
            raise self.err(("gps",), f"the GPS was configured at line {self.gps_line}; one "
                                     "procedure records one GPS configuration")
        cfg = self.station.gps
        kind = cfg.kind if cfg is not None else "ashtech"
        messages = tuple(p.messages or (cfg.effective_messages() if cfg is not None else ["POS"]))
        if kind == "ashtech":
            steps = p.period_s / 0.5
            if not 0.5 <= p.period_s <= 999.5 or abs(steps - round(steps)) > 1e-9:
                raise self.err(("gps", "period_s"), f"the Z-12 output period is 0.5 to 999.5 s in "
                                                    f"0.5 s steps, got {p.period_s:g}")
        elif "POS" in messages:
            raise self.err(("gps", "messages"), "POS is the Ashtech $PASHR,POS line; an nmea "
                                                "receiver sends GGA, GSA, RMC, VTG, ZDA")
        self.gps_line = self.line
        port = cfg.receiver_port if cfg is not None else "A"
        cmds = ([f"$PASHS,NME,ALL,{port},OFF", f"$PASHS,NME,PER,{p.period_s:g}"]
                + [f"$PASHS,NME,{m},{port},ON" for m in messages]) if kind == "ashtech" else []
        desc = (f"GPS every {p.period_s:g} s ({1.0 / p.period_s:g} Hz): {' '.join(messages)}; "
                f"link lost -> {'abort (data kept)' if p.on_link_loss == 'abort' else 'event'}")
        self.elapse(0.0, IMU_SETUP_S, "GPS set-up")
        self.steps.append(GpsStep(**self.base(desc, 0.0, IMU_SETUP_S), period_s=p.period_s,
                                  messages=messages, on_link_loss=p.on_link_loss,
                                  gps_commands=tuple(cmds)))

    def check(self, p: sch.CheckParams) -> None:
        if self.field and p.rate_steady is not None:
            raise self.err(("check", "rate_steady"), "a field procedure has no table to check")
        parts = []
        on_record = (p.packet_loss_max, p.temperature_min_c, p.temperature_max_c,
                     p.timing_faults_max)
        if any(v is not None for v in on_record) and self.last_record is None:
            raise self.err(("check",), "packet loss, timing and temperature are checked on the "
                                       "last record: put this check after a `record` step")
        if p.packet_loss_max is not None:
            parts.append(f"packet loss <= {p.packet_loss_max:.3%}")
        if p.timing_faults_max is not None:
            parts.append(f"timing faults <= {p.timing_faults_max}")
        if p.temperature_min_c is not None or p.temperature_max_c is not None:
            lo = "" if p.temperature_min_c is None else f"{p.temperature_min_c:g} <= "
            hi = "" if p.temperature_max_c is None else f" <= {p.temperature_max_c:g}"
            parts.append(f"{lo}temperature{hi} degC")
        axis = tol = None
        if p.rate_steady is not None:
            ax = self.axes[p.rate_steady.axis]
            if not ax.rate_mode:
                raise self.err(("check", "rate_steady", "axis"),
                               f"the {ax.name} axis is not in rate mode here: nothing to check")
            axis, tol = ax.name, p.rate_steady.tolerance_dps
            parts.append(f"{ax.name} rate {ax.rate_dps:g} +- {tol:g} deg/s")
        where = f" of {self.last_record!r}" if any(v is not None for v in on_record) else ""
        self.elapse(0.0, CHECK_S, "check")
        self.steps.append(CheckStep(
            **self.base(f"check{where}: " + "; ".join(parts), 0.0, CHECK_S),
            applies_to=self.last_record, packet_loss_max=p.packet_loss_max,
            timing_faults_max=p.timing_faults_max, temperature_min_c=p.temperature_min_c,
            temperature_max_c=p.temperature_max_c, rate_steady_axis=axis,
            rate_steady_tolerance_dps=tol, reference=self.reference(need_known=False)))

    def run(self) -> Plan:
        # each takes its own step kind's parameters (schema.step_params)
        handlers: dict[str, Callable[[Any], None]] = {
            "servo": self.servo, "position": self.position, "orient": self.orient,
            "rate": self.rate, "stop": self.stop, "wait": self.wait, "warmup": self.warmup,
            "imu": self.imu_step, "record": self.record, "check": self.check, "gps": self.gps}
        self.expect_raw = [self._expect_raw(self._snapshot(), self._snapshot(), None)]
        for i, step in enumerate(self.proc.steps):
            self.i = i
            kind = sch.step_kind(step)
            if self.field and kind in TABLE_STEPS:
                raise self.err((kind,), f"a procedure with table: none has no table: a {kind} "
                                        "step is not allowed")
            before = self._snapshot()
            handlers[kind](sch.step_params(step))
            self.expect_raw.append(self._expect_raw(before, self._snapshot(), self.steps[-1]))
        if self.field:
            return self.field_plan()
        turning = [ax for ax in self.axes.values() if ax.rate_mode]
        if turning:
            ax = turning[0]
            raise ConfigError(self.loaded.file, ax.rate_line, f"steps[{ax.rate_index}].rate",
                              f"the procedure ends with the {ax.name} axis turning at "
                              f"{ax.rate_dps:g} deg/s (set at line {ax.rate_line}): end with "
                              "`stop: all` or `servo: off`")
        # Without an imu step nothing is recorded; the nominal rate keeps the recorder well defined.
        mode, rate = self.imu if self.imu else ("none", self.station.imu.native_rate_hz)
        return Plan(procedure_path=self.loaded.file, procedure_text=self.loaded.text,
                    name=self.proc.name, description=self.proc.description, station=self.station,
                    steps=tuple(self.steps), imu_mode=mode, imu_rate_hz=rate,
                    start_acl=tuple(start_lines(self.station)),
                    limit_queries=tuple(acl.limit_readback_queries(
                        self.station.axis_configs(), self.station.table.limit_form)),
                    safe_stop_acl=tuple(safe_stop_lines(self.station)),
                    excursions=tuple(self.excursions.values()),
                    expectations=self._expectations())

    # -- what the table may do, step by step (labkit.instruments.monitor) ---------------------
    def _snapshot(self) -> dict:
        return {a: (ax.servo, ax.rate_dps if ax.rate_mode else 0.0, ax.rate_mode)
                for a, ax in self.axes.items()}

    def _expect_raw(self, before: dict, after: dict, step: Step | None) -> tuple:
        """(index, label, {axis: (closed_ok, closed_required, rate_lo, rate_hi, accel, turning)})."""
        moved: dict[str, float] = {}        # axis -> the acceleration its profile may use
        if isinstance(step, MoveStep):
            moved = {a: self.station.axis(a).max_accel_dps2 for a in step.axes}
        elif isinstance(step, RateStep):
            moved = {step.axis: step.accel_dps2}
        elif isinstance(step, (StopStep, ServoStep)):
            moved = {a: self.station.axis(a).max_accel_dps2 for a in step.axes
                     if before[a][1] != after[a][1]}
        axes = {}
        for a in AXES:
            (servo_b, rate_b, turn_b), (servo_a, rate_a, turn_a) = before[a], after[a]
            lo, hi = min(rate_b, rate_a), max(rate_b, rate_a)
            if isinstance(step, MoveStep) and a in moved:
                top = self.station.axis(a).max_rate_dps
                lo, hi = -top, top
            axes[a] = (servo_b or servo_a, servo_b and servo_a, lo, hi, moved.get(a, 0.0),
                       turn_b or turn_a)
        if step is None:
            return -1, "the start", axes
        return step.index, f"step {step.index + 1} (line {step.line}, {step.kind})", axes

    def _expectations(self) -> tuple[StepExpect, ...]:
        """The raw steps with each limited axis's reach: its limits, narrowed to its worst-case
        excursion while it turns."""
        out = []
        for index, label, raw in self.expect_raw:
            axes = {}
            for a, (closed_ok, required, lo, hi, accel, turning) in raw.items():
                bounds = self.station.axis(a).position_bounds()
                reach: tuple[float | None, float | None] = (None, None)
                if bounds is not None:
                    e = self.excursions.get(a)
                    reach = ((max(bounds[0], e.low_deg), min(bounds[1], e.high_deg))
                             if (e is not None and turning) else bounds)
                brake = self.station.axis(a).max_accel_dps2 if bounds is not None else 0.0
                axes[a] = AxisExpect(closed_ok, required, lo, hi, accel, *reach,
                                     brake_dps2=brake)
            out.append(StepExpect(index, label, axes))
        return tuple(out)


    def field_plan(self) -> Plan:
        mode, rate = self.imu if self.imu else ("none", self.station.imu.native_rate_hz)
        return Plan(procedure_path=self.loaded.file, procedure_text=self.loaded.text,
                    name=self.proc.name, description=self.proc.description, station=self.station,
                    steps=tuple(self.steps), imu_mode=mode, imu_rate_hz=rate, start_acl=(),
                    limit_queries=(), safe_stop_acl=(), table="none",
                    scenario=self.scenario.name if self.scenario is not None else None)


def compile_loaded(proc: sch.Procedure, loaded: LoadedYaml, station: Station,
                   scenario=None) -> Plan:
    return _Compiler(proc, loaded, station, scenario).run()


def compile_plan(procedure_path: str, station: Station, scenario=None) -> Plan:
    """Validate a procedure file against the schema and the station; ConfigError if wrong.
    scenario (labkit.sim.scenario.Scenario): a field procedure's `until` records fit its drive."""
    proc, loaded = sch.load_procedure(procedure_path)
    return compile_loaded(proc, loaded, station, scenario)


def compile_plan_text(text: str, station: Station, file: str = "<procedure>",
                      scenario=None) -> Plan:
    proc, loaded = sch.load_procedure_text(text, file)
    return compile_loaded(proc, loaded, station, scenario)


def fmt_duration(t_s: float) -> str:
    if t_s < 60:
        return f"{t_s:.1f} s"
    m, s = divmod(t_s, 60.0)
    h, m = divmod(int(m), 60)
    return (f"{h} h {m:02d} min {s:04.1f} s" if h else f"{m} min {s:04.1f} s")


def format_plan(plan: Plan) -> str:
    """What `labkit check` prints: every line the engine will send, step by step, with the
    procedure line, the expected and worst-case duration and the limited axes' excursions."""
    st = plan.station
    if plan.field:
        return format_field_plan(plan)
    inst = ["IMU simulator" if st.is_simulated_imu else f"IMU on {st.imu.port}",
            "table simulator" if st.is_simulated_table else f"table at {st.table.resource}"]
    out = [f"procedure {plan.name} ({plan.procedure_path}, sha256 {plan.procedure_sha256[:12]})"]
    if plan.description:
        out.append(f"  {plan.description.strip()}")
    out.append(f"station {st.site.name} ({st.source_path or 'built-in'}): {', '.join(inst)}")
    if st.table.physical_envelope is not None:
        out.append("  note: the table's physical envelope comes from the station file "
                   "(table.physical_envelope), not the 53M-2B's")
    out.append("IMU not used" if plan.imu_mode == "none"
               else f"IMU {plan.imu_mode} at {plan.imu_rate_hz:g} Hz")
    out.append("")
    out.append("before the first step (the controller is told the station's limits and they are "
               "read back):")
    out += [f"{'':>12}ACL {c}" for c in plan.start_acl]
    out += [f"{'':>12}ACL {q}   (read back)" for q in plan.limit_queries]
    t = 0.0
    for s in plan.steps:
        out.append(f"{s.index + 1:>3}. line {s.line:<4} t={fmt_duration(t):>14}  {s.kind:<8} "
                   f"{s.description}  [{s.expected_s:.2f} s, at most {s.worst_s:.2f} s]")
        n = getattr(s, "limit_lines", 0)
        out += [f"{'':>12}ACL {c}" for c in s.acl[:n]]
        out += [f"{'':>12}ACL {q}   (read back before the demand)"
                for q in getattr(s, "limit_queries", ())]
        out += [f"{'':>12}ACL {c}" for c in s.acl[n:]]
        out += [f"{'':>12}IMU '{COMMANDS[c].decode('ascii')}' ({c})" for c in s.imu]
        t += s.expected_s
    for e in plan.excursions:
        out.append(f"worst-case excursion of the {e.axis} axis (turning from line {e.rate_line}): "
                   f"{e.low_deg:.1f} .. {e.high_deg:.1f} deg within its limits "
                   f"{e.limit_low_deg:g} .. {e.limit_high_deg:g} deg")
    out.append("safety monitor (the run's telemetry and the guardian, each on its own link, at "
               "every read-back): " + tolerance_text())
    out.append("on every exit, however the run ends (safe stop, then mode and interlock read back "
               "on every axis):")
    out += [f"{'':>12}ACL {c}" for c in plan.safe_stop_acl]
    out.append("")
    out.append(f"total expected duration: {fmt_duration(plan.total_duration_s)} "
               f"({plan.total_duration_s:.1f} s); at most {fmt_duration(plan.worst_duration_s)}")
    return "\n".join(out)


def format_field_plan(plan: Plan) -> str:
    """`labkit check` of a field procedure: no table, the IMU and GPS commands step by step."""
    st = plan.station
    g = st.gps
    out = [f"procedure {plan.name} ({plan.procedure_path}, sha256 {plan.procedure_sha256[:12]})"]
    if plan.description:
        out.append(f"  {plan.description.strip()}")
    gps = ("GPS simulator" if g is None or st.is_simulated_gps else f"GPS ({g.kind}) on {g.port}")
    out.append(f"station {st.site.name} ({st.source_path or 'built-in'}): "
               f"{'IMU simulator' if st.is_simulated_imu else 'IMU on ' + st.imu.port}, {gps}")
    out.append("no table (table: none): no table is opened or locked, no controller line is "
               "sent, no safe stop and no guardian")
    if plan.scenario:
        out.append(f"durations fitted to the simulated drive {plan.scenario!r}")
    out.append("IMU not used" if plan.imu_mode == "none"
               else f"IMU {plan.imu_mode} at {plan.imu_rate_hz:g} Hz")
    out.append("")
    t = 0.0
    for s in plan.steps:
        out.append(f"{s.index + 1:>3}. line {s.line:<4} t={fmt_duration(t):>14}  {s.kind:<8} "
                   f"{s.description}  [{s.expected_s:.2f} s, at most {s.worst_s:.2f} s]")
        out += [f"{'':>12}IMU '{COMMANDS[c].decode('ascii')}' ({c})" for c in s.imu]
        out += [f"{'':>12}GPS {c}" for c in getattr(s, "gps_commands", ())]
        t += s.expected_s
    out.append("")
    out.append(f"total expected duration: {fmt_duration(plan.total_duration_s)} "
               f"({plan.total_duration_s:.1f} s); at most {fmt_duration(plan.worst_duration_s)}")
    return "\n".join(out)
