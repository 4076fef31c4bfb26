"""What a procedure file may say: pydantic models of the YAML and their JSON Schema.

A procedure is a name, a description and a list of steps; each step is a one-key mapping whose key
is the step's kind (`- wait: {duration_s: 10, reason: settle}`). Every quantity carries its unit
in its name, unknown keys are errors and numbers must be finite and of a plausible size. Whether
the steps make sense together and fit the table is the plan's business (procedure/plan.py).
"""
from __future__ import annotations

import difflib
from typing import TYPE_CHECKING, Annotated, Any, Literal, Union

from pydantic import (BaseModel, BeforeValidator, ConfigDict, Discriminator, Field, Tag,
                      model_validator)
from pydantic_core import PydanticCustomError

from labkit.core import yamlsrc
from labkit.core.axes import AXES, AxisName

MAX_DURATION_S = 86400.0        # one step longer than a day is a typing mistake
NAME_PATTERN = r"^[A-Za-z0-9_.-]+$"

Duration_s = Annotated[float, Field(gt=0, le=MAX_DURATION_S, description="seconds")]
Angle_deg = Annotated[float, Field(ge=-360, le=360, description="degrees")]
Name = Annotated[str, Field(pattern=NAME_PATTERN, min_length=1, max_length=64)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


# ------------------------------------------------------------------------------ step parameters

class ServoParams(_Model):
    """Close (on) or open (off) the interlock of some axes. `servo: on` means all axes."""

    state: bool = Field(description="on: servo closed, axis holds position; off: brakes and opens")
    axes: list[AxisName] | Literal["all"] = Field("all", min_length=1)


class PositionParams(_Model):
    """Move axes to absolute angles (degrees) and wait until they are in position.
    Axes not named keep their position."""

    outer_deg: Angle_deg | None = None
    middle_deg: Angle_deg | None = None
    inner_deg: Angle_deg | None = None

    @model_validator(mode="after")
    def _some_axis(self):
        if self.outer_deg is None and self.middle_deg is None and self.inner_deg is None:
            raise ValueError("name at least one of outer_deg, middle_deg, inner_deg")
        return self

    def targets_deg(self) -> dict[AxisName, float]:
        return {a: v for a in AXES
                if (v := getattr(self, f"{a}_deg")) is not None}


Direction = Literal["north", "east", "down", "south", "west", "up"]


class OrientParams(_Model):
    """Move the table so that the named IMU axes point the named ways (one or two axes; the
    angles come from the station's mounting convention, and `labkit check` prints them)."""

    x: Direction | None = Field(None, description="where the IMU's x axis points")
    y: Direction | None = Field(None, description="where the IMU's y axis points")
    z: Direction | None = Field(None, description="where the IMU's z axis points")

    @model_validator(mode="after")
    def _some_axis(self):
        if self.x is None and self.y is None and self.z is None:
            raise ValueError("name at least one IMU axis, e.g. {x: up}")
        return self

    def spec(self) -> dict[str, str]:
        return {k: v for k in ("x", "y", "z") if (v := getattr(self, k)) is not None}


class RateParams(_Model):
    """Turn one axis at a constant rate and wait until the rate is steady."""

    axis: AxisName
    rate_dps: Annotated[float, Field(ge=-10000, le=10000, description="deg/s, signed")]
    accel_dps2: Annotated[float, Field(gt=0, le=100000,
                                       description="deg/s^2 for the ramp; default: the station's "
                                                   "limit for the axis")] | None = None
    allow_limited_axis: bool = Field(False, description="let an axis with position limits turn "
                                                        "(the plan checks it stays inside them)")


class StopParams(_Model):
    """Bring axes to zero rate; they then hold their position (servo stays on)."""

    axes: list[AxisName] | Literal["all"] = Field("all", min_length=1)


class WaitParams(_Model):
    duration_s: Duration_s
    reason: str = Field("", max_length=200)


class WarmupParams(_Model):
    """Let the IMU settle (30 s recommended after power-up); data is not kept as a segment."""

    duration_s: Duration_s


class ImuParams(_Model):
    """Start the IMU in scaled mode: continuous at its native rate, or polled at rate_hz."""

    mode: Literal["continuous", "polled"]
    rate_hz: Annotated[float, Field(gt=0, le=1000, description="Hz; required when polled")] | None = None

    @model_validator(mode="after")
    def _polled_needs_rate(self):
        if self.mode == "polled" and self.rate_hz is None:
            raise ValueError("polled mode needs rate_hz (e.g. rate_hz: 20)")
        return self


class RecordParams(_Model):
    """Record IMU data and table telemetry as one labelled segment."""

    duration_s: Duration_s
    label: Name
    # Field procedures (table: none) only.
    parked: bool = Field(False, description="table: none only: the vehicle stands still during "
                                            "this record (the navigator aligns on it)")
    until: Literal["drive_start", "drive_end"] | None = Field(
        None, description="table: none only, simulated drives: the record lasts until the "
                          "scenario's car moves off / ends its drive instead of duration_s")


class GpsParams(_Model):
    """Configure the station's GPS receiver and record its stream into the session's gps/ group
    (table: none procedures)."""

    period_s: Annotated[float, Field(gt=0, le=999.5, description="output interval, s "
                                                                   "(0.5 = 2 Hz)")] = 0.5
    messages: list[Literal["POS", "GGA", "GSA", "RMC", "VTG", "ZDA"]] | None = Field(
        None, min_length=1, description="default: the station's (POS for an Ashtech receiver)")
    on_link_loss: Literal["abort", "continue"] = Field(
        "abort", description="a silent receiver ends the run (data kept) or is only an event")


class RateSteadyParams(_Model):
    axis: AxisName
    tolerance_dps: Annotated[float, Field(gt=0, le=100)]


class CheckParams(_Model):
    """Verify the last record (packet loss, temperature) or the table's rate; fails the run."""

    packet_loss_max: Annotated[float, Field(ge=0, le=1, description="fraction, 0.001 = 0.1 %")] | None = None
    timing_faults_max: Annotated[int, Field(ge=0, le=10_000_000, description="sample times going "
                                           "backwards, gaps over 1.5 periods and duplicates, "
                                           "counted together")] | None = None
    temperature_min_c: Annotated[float, Field(ge=-60, le=150)] | None = None
    temperature_max_c: Annotated[float, Field(ge=-60, le=150)] | None = None
    rate_steady: RateSteadyParams | None = None

    @model_validator(mode="after")
    def _something_to_check(self):
        if all(v is None for v in (self.packet_loss_max, self.timing_faults_max,
                                   self.temperature_min_c, self.temperature_max_c,
                                   self.rate_steady)):
            raise ValueError("name at least one of packet_loss_max, timing_faults_max, "
                             "temperature_min_c, temperature_max_c, rate_steady")
        lo, hi = self.temperature_min_c, self.temperature_max_c
        if lo is not None and hi is not None and not lo < hi:
            raise ValueError(f"temperature_min_c ({lo}) must be below temperature_max_c ({hi})")
        return self


# ------------------------------------------------------------------------------ steps

def _short_or_full(value: Any) -> str:
    return "full" if isinstance(value, (dict, BaseModel)) else "short"


class ServoStep(_Model):
    servo: Annotated[
        Union[Annotated[bool, Tag("short"), Field(description="on | off: all axes")],
              Annotated[ServoParams, Tag("full")]],
        Discriminator(_short_or_full)]

    def params(self) -> ServoParams:
        return ServoParams(state=self.servo) if isinstance(self.servo, bool) else self.servo


class PositionStep(_Model):
    position: PositionParams


class OrientStep(_Model):
    orient: OrientParams


class RateStep(_Model):
    rate: RateParams


class StopStep(_Model):
    stop: Annotated[Union[Annotated[Literal["all"], Tag("short")], Annotated[StopParams, Tag("full")]],
                    Discriminator(_short_or_full)]

    def params(self) -> StopParams:
        return StopParams() if self.stop == "all" else self.stop


class WaitStep(_Model):
    wait: WaitParams


class WarmupStep(_Model):
    warmup: WarmupParams


class ImuStep(_Model):
    imu: ImuParams


class RecordStep(_Model):
    record: RecordParams


class CheckStep(_Model):
    check: CheckParams


class GpsStep(_Model):
    gps: GpsParams


STEP_MODELS: dict[str, type[_Model]] = {
    "servo": ServoStep, "position": PositionStep, "orient": OrientStep, "rate": RateStep,
    "stop": StopStep,
    "wait": WaitStep, "warmup": WarmupStep, "imu": ImuStep, "record": RecordStep,
    "check": CheckStep, "gps": GpsStep,
}
STEP_KINDS = tuple(STEP_MODELS)


def step_kind(step: BaseModel) -> str:
    return next(iter(type(step).model_fields))


def step_params(step: BaseModel):
    """The step's parameter model, shorthand forms (`servo: on`, `stop: all`) expanded."""
    return step.params() if hasattr(step, "params") else getattr(step, step_kind(step))


def _step_tag(value: Any) -> str | None:
    if isinstance(value, dict) and len(value) == 1:
        return next(iter(value))
    if isinstance(value, BaseModel):
        return step_kind(value)
    return None


def _check_step_shape(value: Any) -> Any:
    if isinstance(value, BaseModel):
        return value
    if not isinstance(value, dict):
        raise PydanticCustomError(
            "step_shape", "a step is a one-key mapping such as `{example}`, got {got}",
            {"example": "- wait: {duration_s: 5}", "got": repr(value)[:40]})
    if len(value) != 1:
        raise PydanticCustomError(
            "step_shape", "one step per list item, found keys {keys}; start each step with '-'",
            {"keys": ", ".join(map(str, value)) or "none"})
    kind = next(iter(value))
    if kind not in STEP_MODELS:
        close = difflib.get_close_matches(str(kind), STEP_KINDS, n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise PydanticCustomError("unknown_step", "unknown step {kind}; {hint}steps are: {kinds}",
                                  {"kind": repr(kind), "hint": hint, "kinds": ", ".join(STEP_KINDS)})
    return value


if TYPE_CHECKING:
    Step = _Model                # the union below is built from STEP_MODELS at import time
else:
    Step = Annotated[
        Union[tuple(Annotated[m, Tag(k)] for k, m in STEP_MODELS.items())],
        Discriminator(_step_tag),
        BeforeValidator(_check_step_shape),
    ]


class MountingUncertainty(_Model):
    """How well this procedure's fixture holds the IMU case on the table (1 sigma, deg); either
    key replaces the station's `mounting.tilt_sigma_deg` / `heading_sigma_deg` for its runs."""

    tilt_sigma_deg: Annotated[float, Field(ge=0, le=10, description="deg, about the level "
                                                                   "axes")] | None = None
    heading_sigma_deg: Annotated[float, Field(ge=0, le=45, description="deg, about the "
                                                                      "vertical")] | None = None


class Procedure(_Model):
    """A labkit procedure: what the table and the IMU do, step by step."""

    name: Name
    description: str = ""
    mounting: MountingUncertainty | None = None
    # none: a field procedure (IMU and GPS in a vehicle): no table is opened, no table step
    # allowed, nothing is sent to a controller.
    table: Literal["none"] | None = Field(None, description="'none' for a field procedure "
                                                           "(no rate table)")
    steps: Annotated[list[Step], Field(min_length=1, max_length=1000)]


def json_schema() -> dict:
    """JSON Schema of procedure files, for editors (`labkit schema`)."""
    schema = Procedure.model_json_schema()
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", **schema,
            "title": "labkit procedure"}


def load_procedure_text(text: str, file: str = "<procedure>") -> tuple[Procedure, yamlsrc.LoadedYaml]:
    loaded = yamlsrc.load_mapping(yamlsrc.load_yaml_text(text, file), "procedure")
    return yamlsrc.validate(Procedure, loaded), loaded


def load_procedure(path: str) -> tuple[Procedure, yamlsrc.LoadedYaml]:
    """Parse and validate a procedure file; ConfigError(file, line, field, message) if wrong."""
    loaded = yamlsrc.load_mapping(yamlsrc.load_yaml(path), "procedure")
    return yamlsrc.validate(Procedure, loaded), loaded
