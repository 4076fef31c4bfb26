"""The lab's configuration: site, IMU serial line and units, table resource and axis envelope.

A station file is YAML, safe-loaded and checked field by field (unknown keys are errors, numbers
must be finite). It states its site, its instruments' port and resource and its table's axes,
or says `base: builtin` to take what it leaves out from the built-in station
(labkit/data/default_station.yaml, both simulators): labkit.core.station_base. Other keys have
documented defaults. Axis numbering and limits come from here, never from driver code.
"""
from __future__ import annotations

import math
import re
import textwrap
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal, get_args

import yaml
from pydantic import (BaseModel, BeforeValidator, ConfigDict, Field, PrivateAttr, ValidationInfo,
                      field_validator)
from pydantic_core import PydanticCustomError

from labkit.core import station_base, yamlsrc
from labkit.core.axes import AXES, TABLE_53M2B, AxisLimits, AxisName, PhysicalAxis
from labkit.core.site import Site
from labkit.core.units import ImuUnit

SIM = "sim"                                 # port/resource value that means "start the simulator"
DEFAULT_STATION_FILE = station_base.DEFAULT_STATION_FILE

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False,
                              validate_default=True)


def _unit_key(key):
    if key == "default" or (isinstance(key, int) and not isinstance(key, bool)):
        return key
    raise PydanticCustomError("unit_key", "a units entry is named by a serial number or 'default', "
                                          "got {key}", {"key": repr(key)})


UnitKey = Annotated[Annotated[int, Field(ge=0, lt=2**32)] | Literal["default"],
                    BeforeValidator(_unit_key)]


# Appendix A of the thesis gives the IMU's attitude to 0.05 deg (roll, pitch) and 0.2 deg (yaw).
# The table reads its angles far better than that, so these figures can only describe how well
# the IMU case is aligned with the table: a constant of each mounting, not a per-sample noise.
TILT_SIGMA_DEG = 0.05
HEADING_SIGMA_DEG = 0.2
# Data sheet (thesis table 2.1): accelerometer bias < +-12 mg, gyro bias < +-1.0 deg/s.
DATASHEET_ACCEL_BIAS_MG = 12.0
DATASHEET_GYRO_BIAS_DEG_H = 3600.0


NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
# Data sheet (thesis table 2.1): random walks < 4.5 deg/sqrt(h) (gyro), < 1 m/s/sqrt(h) (accel);
# no in-run bias instability is given.
DATASHEET_ARW_DEG_RTHR = 4.5
DATASHEET_VRW_MPS_RTHR = 1.0


class UnitNoise(_Model):
    """The unit's noise figures a calibration assumes (docs/calibration.md, "Noise model").

    arw_deg_rthr / vrw_mps_rthr: white-noise densities (angle and velocity random walk); the
      data sheet's bounds unless the unit's Allan deviation says better.
    *_bias_instability_*, bias_correlation_time_s: the in-run bias wander as a first-order
      Gauss-Markov process (1 sigma, time constant), which the full model carries between its
      records. The data sheet gives none; the defaults are labkit's simulator assumption: take
      them from an Allan analysis of the unit.
    warn_ratio / refuse_ratio: a record whose measured white-noise density exceeds the expected
      one by more than warn_ratio is reported; by more than refuse_ratio, it is left out of the
      calibration with the reason."""

    arw_deg_rthr: Positive = DATASHEET_ARW_DEG_RTHR
    vrw_mps_rthr: Positive = DATASHEET_VRW_MPS_RTHR
    gyro_bias_instability_dps: NonNegative = 0.01
    accel_bias_instability_mps2: NonNegative = 5e-4
    bias_correlation_time_s: Positive = 100.0
    warn_ratio: Annotated[float, Field(gt=1, allow_inf_nan=False)] = 2.0
    refuse_ratio: Annotated[float, Field(gt=1, allow_inf_nan=False)] = 5.0


class StationUnit(ImuUnit):
    """A units entry: the unit's scaled-mode constants, and optionally

    model: its full error model file (labkit calibrate --export-model), relative to the station
      file; `labkit run` and `labkit import` then record compensated samples beside the raw ones.
    noise: the noise figures its calibration assumes (UnitNoise).
    sim_errors: simulators only, the simulated unit: its error model (labkit.sim.imu_errors
      ImuErrorModel field names: scale_factor_accel, misalignment_gyro_rad, nonlinearity_accel_fs,
      ...), its counter (counter_tick_s, counter_rollover, counter_step) and how its bytes reach
      the host (read_samples_min/max, read_latency_min_s/max_s, usb_latency_timer_s:
      labkit.sim.imu_link), replacing the simulator's defaults; checked when a run starts the
      simulators."""

    model: Annotated[str, Field(min_length=1)] | None = None
    sim_errors: dict[str, float | list[float] | None] | None = None
    noise: UnitNoise = Field(default_factory=UnitNoise)


class PassLimits(_Model):
    """Absolute pass limits for one unit's calibration, in mg and deg/h.

    accel_bias_mg / gyro_drift_deg_h: the bound every estimate must lie inside (the data sheet's
    turn-on bias bound by default). *_repeatability_*: the largest accepted deviation of a
    mounting's estimate from the mean of the mountings; absent, the bias bound (a unit inside
    its data sheet may turn on anywhere within it, so that is the most the data sheet
    promises)."""

    accel_bias_mg: Positive = DATASHEET_ACCEL_BIAS_MG
    gyro_drift_deg_h: Positive = DATASHEET_GYRO_BIAS_DEG_H
    accel_repeatability_mg: Positive | None = None
    gyro_repeatability_deg_h: Positive | None = None

    def repeatability(self, quantity: str) -> float:
        """The deviation limit of 'accel_bias' (mg) or 'gyro_drift' (deg/h)."""
        if quantity == "accel_bias":
            return self.accel_repeatability_mg or self.accel_bias_mg
        return self.gyro_repeatability_deg_h or self.gyro_drift_deg_h

    def bound(self, quantity: str) -> float:
        return self.accel_bias_mg if quantity == "accel_bias" else self.gyro_drift_deg_h


if TYPE_CHECKING:
    StopBits = float             # a Literal may not hold a float for a type checker
else:
    StopBits = Literal[1, 1.5, 2]    # pyserial's three values; pydantic checks them


def _default_units() -> dict[UnitKey, StationUnit]:
    return {"default": StationUnit()}


def _default_pass_limits() -> dict[UnitKey, PassLimits]:
    return {"default": PassLimits()}


class ImuConfig(_Model):
    port: Annotated[str, Field(min_length=1)] = SIM   # 'sim', a device path or a pyserial URL
    baudrate: Literal[1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200] = 38400
    bytesize: Literal[5, 6, 7, 8] = 8
    parity: Literal["N", "E", "O", "M", "S"] = "N"
    stopbits: StopBits = 1
    timeout_s: Annotated[float, Field(gt=0, le=60)] = 1.0
    native_rate_hz: Annotated[float, Field(gt=0, le=1000)] = 133.0   # continuous-mode output rate
    expected_serial: Annotated[int, Field(ge=0, lt=2**32)] | None = None
    units: dict[UnitKey, StationUnit] = Field(default_factory=_default_units)
    # calibration pass limits by serial number or 'default' (data sheet unless given)
    pass_limits: dict[UnitKey, PassLimits] = Field(default_factory=_default_pass_limits)


def _axis_default(number: int, name: AxisName) -> AxisLimits:
    phys = TABLE_53M2B[name]
    return AxisLimits(number=number, max_rate_dps=phys.max_rate_dps, max_accel_dps2=phys.max_accel_dps2)


class Axes(_Model):
    outer: AxisLimits = Field(default_factory=lambda: _axis_default(1, "outer"))
    middle: AxisLimits = Field(default_factory=lambda: _axis_default(2, "middle"))
    inner: AxisLimits = Field(default_factory=lambda: _axis_default(3, "inner"))

    @field_validator("middle", "inner")
    @classmethod
    def _distinct_numbers(cls, axis: AxisLimits, info: ValidationInfo):
        for name, other in info.data.items():
            if other.number == axis.number:
                raise ValueError(f"axis number {axis.number} is already the {name} axis")
        return axis


LimitMode = Literal["P", "R", "A", "S", "T", "O"]
ALL_LIMIT_MODES: tuple[LimitMode, ...] = get_args(LimitMode)
# One ACL line as the station gives it: printable ASCII, no terminator (the driver adds LF).
AclLine = Annotated[str, Field(min_length=1, max_length=200, pattern=r"^[ -~]+$")]


class LimitForm(_Model):
    """How the controller is told (and asked back) its per-mode rate and acceleration limits.

    `combined` is the manual's `:Limit <axis>,<mode>,<rate>,<acc>`; `legacy` is the older pair
    `:Limit:Rate <mode>,<axis>,<v>` / `:Limit:Acceleration <mode>,<axis>,<v>`. Mode names go out
    as letters (P, R, ...) or words (position, rate, ...).
    """

    style: Literal["combined", "legacy"] = "combined"
    mode_names: Literal["letters", "words"] = "letters"
    modes: list[LimitMode] = Field(default_factory=lambda: list(ALL_LIMIT_MODES))

    @field_validator("modes")
    @classmethod
    def _needs_position_rate_off(cls, modes: list[str]):
        if len(set(modes)) != len(modes):
            raise ValueError(f"each profiler mode once, got {modes}")
        missing = [m for m in "PRO" if m not in modes]
        if missing:
            raise ValueError("the position, rate and off profilers (P, R, O) bound every move "
                             f"labkit makes and must be programmed; missing {', '.join(missing)}")
        return modes


class WatchdogConfig(_Model):
    """A host-link watchdog, if the controller has one: the lines that arm, kick and disarm it.
    No public source documents one on the ACL3000, so the lines are the lab's to give."""

    arm: list[AclLine] = Field(min_length=1)
    kick: AclLine
    period_s: Annotated[float, Field(gt=0, le=3600, allow_inf_nan=False)]
    disarm: list[AclLine] = Field(default_factory=list)


class TableConfig(_Model):
    resource: Annotated[str, Field(min_length=1)] = SIM   # 'sim' or a VISA resource string
    framing: Literal["tcp", "gpib"] = "tcp"
    tcp_length_byteorder: Literal["little", "big"] = "little"
    # The table's own maxima. Absent: the 53M-2B's (thesis table 2.2). A lab with another table
    # states its envelope here; labkit says so on every check and run.
    physical_envelope: dict[AxisName, PhysicalAxis] | None = None
    axes: Axes = Field(default_factory=Axes)
    # The guardian keeps a connection of its own to stop the table if a run dies (kill -9).
    # 'none' only for a controller that refuses a second connection: a killed run then leaves
    # the table as it was, and every run says so.
    guardian: Literal["own_connection", "none"] = "own_connection"
    limit_form: LimitForm = Field(default_factory=LimitForm)
    watchdog: WatchdogConfig | None = None          # absent: no watchdog is armed

    def physical(self) -> dict[AxisName, PhysicalAxis]:
        return {**TABLE_53M2B, **(self.physical_envelope or {})}

    @field_validator("resource")
    @classmethod
    def _resource_form(cls, resource: str):
        from labkit.core.resource_names import BadResourceName, parse

        if resource == SIM:
            return resource
        if "::" not in resource:
            raise ValueError(f"{resource!r} is neither 'sim' nor a VISA resource string such as "
                             "'TCPIP0::192.168.0.10::9878::SOCKET' or 'GPIB0::1::INSTR'")
        try:
            parse(resource)
        except BadResourceName as e:
            raise ValueError(str(e)) from None
        return resource

    @field_validator("framing")
    @classmethod
    def _framing_matches(cls, framing: str, info: ValidationInfo):
        head = info.data.get("resource", SIM).upper()
        if head.startswith("GPIB") and framing != "gpib":
            raise ValueError("a GPIB resource needs framing: gpib")
        if head.startswith("TCPIP") and framing != "tcp":
            raise ValueError("a TCPIP resource needs framing: tcp")
        return framing


GpsMessage = Literal["POS", "GGA", "GSA", "RMC", "VTG", "ZDA"]
_DEFAULT_MESSAGES = {"ashtech": ["POS"], "nmea": ["GGA", "GSA", "RMC"]}


class GpsConfig(_Model):
    """A GPS receiver on a serial line (the field system: IMU + receiver in a car)."""

    port: Annotated[str, Field(min_length=1)] = SIM   # 'sim', a device path or a pyserial URL
    kind: Literal["ashtech", "nmea"] = "ashtech"     # Z-12 commands, or a listen-only NMEA receiver
    baudrate: Literal[1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200] = 9600
    bytesize: Literal[7, 8] = 8
    parity: Literal["N", "E", "O"] = "N"
    stopbits: Literal[1, 2] = 1
    timeout_s: Annotated[float, Field(gt=0, le=60)] = 1.0
    receiver_port: Literal["A", "B", "C", "D"] = "A"  # the receiver's port the cable is on
    period_s: Positive = 0.5                          # output interval (0.5 s = 2 Hz)
    messages: list[GpsMessage] | None = None          # default: POS (ashtech), GGA GSA RMC (nmea)
    lever_arm_m: Annotated[list[Finite], Field(min_length=3, max_length=3)] = \
        Field(default_factory=lambda: [0.0, 0.0, 0.0])   # IMU -> antenna, IMU body x, y, z
    vertical_velocity_unit: Literal["dm/s", "m/s"] = "dm/s"   # $PASHR,POS f12 (unconfirmed)
    # How late a line's last byte reaches the host after its first left the receiver, taken off
    # the receive times before the alignment: auto (the line rate on a real serial device,
    # none on a pseudo-terminal, a socket:// or rfc2217:// URL, a USB CDC-ACM receiver, which
    # hand over whole lines), none, line-rate, or a constant in seconds.
    line_delay: Literal["auto", "none", "line-rate"] | Annotated[
        float, Field(ge=0, le=5, allow_inf_nan=False)] = "auto"
    command_checksum: bool = False                    # append *cc to $PASHS / $PASHQ commands
    identify_query: bool = True                       # ask $PASHQ,RID in `station check`

    @field_validator("period_s")
    @classmethod
    def _period_steps(cls, period_s: float, info: ValidationInfo):
        if info.data.get("kind") == "ashtech":
            steps = period_s / 0.5
            if not 0.5 <= period_s <= 999.5 or abs(steps - round(steps)) > 1e-9:
                raise ValueError(f"the Z-12 output period is 0.5 to 999.5 s in 0.5 s steps, "
                                 f"got {period_s:g}")
        return period_s

    @field_validator("messages")
    @classmethod
    def _messages_fit_kind(cls, messages, info: ValidationInfo):
        if messages is None:
            return None
        if not messages:
            raise ValueError("name at least one message (or leave the key out)")
        if info.data.get("kind") == "nmea" and "POS" in messages:
            raise ValueError("POS is the Ashtech $PASHR,POS line; an nmea receiver sends "
                             "GGA, GSA, RMC, VTG, ZDA")
        if len(set(messages)) != len(messages):
            raise ValueError(f"a message is listed twice: {messages}")
        return messages

    def effective_messages(self) -> list[str]:
        return list(self.messages or _DEFAULT_MESSAGES[self.kind])

    def serial_settings(self) -> dict:
        return {"baudrate": self.baudrate, "bytesize": self.bytesize, "parity": self.parity,
                "stopbits": self.stopbits, "timeout_s": self.timeout_s}


Direction = Literal["N", "E", "D", "S", "W", "U"]
_DIR_VEC = {"N": (1, 0, 0), "E": (0, 1, 0), "D": (0, 0, 1),
            "S": (-1, 0, 0), "W": (0, -1, 0), "U": (0, 0, -1)}


class ImuAxesAtZero(_Model):
    """Where the IMU's x, y, z point when the table reads (0, 0, 0)."""

    x: Direction = "N"
    y: Direction = "E"
    z: Direction = "D"

    @field_validator("z")
    @classmethod
    def _right_handed(cls, z: str, info: ValidationInfo):
        if "x" not in info.data or "y" not in info.data:
            return z
        x, y = (_DIR_VEC[info.data[k]] for k in ("x", "y"))
        cross = (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])
        if cross != _DIR_VEC[z]:
            raise ValueError(f"x={info.data['x']}, y={info.data['y']}, z={z} is not a right-handed "
                             "frame")
        return z


class Misalignment(_Model):
    """Small rotations (deg) from the inner gimbal frame to the IMU case, about x, y, z."""

    x: Annotated[float, Field(ge=-10, le=10)] = 0.0
    y: Annotated[float, Field(ge=-10, le=10)] = 0.0
    z: Annotated[float, Field(ge=-10, le=10)] = 0.0


class Mounting(_Model):
    imu_axes_at_zero: ImuAxesAtZero = Field(default_factory=ImuAxesAtZero)
    misalignment_deg: Misalignment = Field(default_factory=Misalignment)
    # Table angles are the yaw (outer), pitch (middle), roll (inner) Euler angles of the inner
    # gimbal relative to local NED, applied in that order, each positive right-handed about its
    # axis: outer about Down (North turns towards East), middle about the yawed East (nose up),
    # inner about the yawed-and-pitched North (East side down). The only convention supported.
    angle_convention: Literal["yaw_pitch_roll_right_hand"] = "yaw_pitch_roll_right_hand"
    # How well the IMU case's attitude on the table is known (1 sigma, deg): a constant of each
    # mounting that no record averages away. Tilt about the level axes, heading about the
    # vertical. The calibration adds what they do to the biases (g x tilt, rate x tilt) to the
    # estimates' sigma.
    tilt_sigma_deg: Annotated[float, Field(ge=0, le=10, allow_inf_nan=False)] = TILT_SIGMA_DEG
    heading_sigma_deg: Annotated[float, Field(ge=0, le=45, allow_inf_nan=False)] = HEADING_SIGMA_DEG
    # The mounting id `labkit run` records when given no --mounting (absent: M1, said so).
    default_id: Annotated[str, Field(pattern=r"^[A-Za-z0-9._-]{1,32}$")] | None = None


_REGISTRY_URL = re.compile(r"^(sqlite|postgresql|postgres)(\+[a-z0-9_]+)?://")


class Station(_Model):
    # 'builtin': what the file leaves out comes from the built-in station (listed by `labkit
    # station check`); absent: the file states its site, ports and axes itself.
    base: Literal["builtin"] | None = None
    site: Site = Field(default_factory=Site)
    procedures_dir: str | None = None          # the lab's procedures, looked up by name
    imu: ImuConfig = Field(default_factory=ImuConfig)
    table: TableConfig = Field(default_factory=TableConfig)
    mounting: Mounting = Field(default_factory=Mounting)
    gps: GpsConfig | None = None                      # absent: the station has no receiver
    # The calibration registry as an SQLAlchemy URL; None: the lab-folder default (labkit.registry).
    registry: Annotated[str, Field(min_length=1)] | None = None

    @field_validator("registry")
    @classmethod
    def _registry_url(cls, url: str | None):
        if url is None:
            return url
        if not _REGISTRY_URL.match(url):
            raise ValueError(f"{url!r} is not a registry URL such as 'sqlite:///path/registry.sqlite' "
                             "or 'postgresql://user@host/dbname'")
        # The station text is copied into every session file: a password must not be.
        if re.match(r"^[^:]+://[^/@]*:[^/@]*@", url):
            raise ValueError("the URL holds a password; keep it in ~/.pgpass or PGPASSWORD instead "
                             "(the station file is copied into every session)")
        return url

    _source_path: str | None = PrivateAttr(default=None)
    _source_text: str = PrivateAttr(default="")
    _loaded: yamlsrc.LoadedYaml | None = PrivateAttr(default=None)
    _provenance: station_base.Provenance | None = PrivateAttr(default=None)

    def error(self, path, message: str):
        """A ConfigError at the station file's line of `path` (a tuple of keys)."""
        from labkit.core.errors import ConfigError

        if self._loaded is None:
            return ConfigError(self._source_path or "<station>", None,
                               yamlsrc.format_path(tuple(path)), message)
        return self._loaded.error(tuple(path), message)

    def unit_key(self, serial: int | None):
        """The units key a serial number resolves to ('default' when it has no entry)."""
        return serial if serial is not None and serial in self.imu.units else "default"

    @property
    def source_path(self) -> str | None:
        return self._source_path

    @property
    def source_text(self) -> str:
        return self._source_text

    @property
    def provenance(self) -> station_base.Provenance | None:
        """Which values a station file took from the built-in station and which are defaults
        (None: not read from a station file, e.g. a session's snapshot)."""
        return self._provenance

    @property
    def is_simulated_imu(self) -> bool:
        return self.imu.port == SIM

    @property
    def has_gps(self) -> bool:
        return self.gps is not None

    @property
    def is_simulated_gps(self) -> bool:
        return self.gps is not None and self.gps.port == SIM

    @property
    def is_simulated_table(self) -> bool:
        return self.table.resource == SIM

    def axis(self, name: str) -> AxisLimits:
        return getattr(self.table.axes, name)

    def imu_unit(self, serial: int | None = None) -> StationUnit:
        """The units entry for this serial number (falls back to the 'default' entry)."""
        unit = self.imu.units.get(serial) if serial is not None else None
        return unit or self.imu.units.get("default") or StationUnit()

    def pass_limits(self, serial: int | None = None) -> PassLimits:
        """The calibration pass limits for this serial number (falls back to 'default')."""
        found = self.imu.pass_limits.get(serial) if serial is not None else None
        return found or self.imu.pass_limits.get("default") or PassLimits()

    def axis_configs(self) -> dict[AxisName, AxisLimits]:
        """name -> AxisLimits, the envelope the plan checks and the controller is told."""
        return {name: self.axis(name) for name in AXES}

    def world_site(self) -> Site:
        return self.site

    def misalignment_rad(self) -> tuple[float, float, float]:
        m = self.mounting.misalignment_deg
        return (math.radians(m.x), math.radians(m.y), math.radians(m.z))

    def snapshot_yaml(self) -> str:
        """The effective configuration (defaults filled in) as YAML that loads back the same."""
        head = f"# labkit station, effective values (from {self.source_path or 'built-in default'})\n"
        p = self._provenance
        if p is not None and p.inherited:
            head += "# inherited from the built-in station (base: builtin): " + ", ".join(
                t.split(" ", 1)[0] for t in p.inherited) + "\n"
        return head + yaml.safe_dump(self.model_dump(mode="python"), sort_keys=False)


def _check_physical(station: Station, loaded: yamlsrc.LoadedYaml) -> None:
    """Every station limit inside what the table can do: a typo of 5000 deg/s is refused here,
    not by the controller mid-run."""
    phys = station.table.physical()
    where = "the 53M-2B's" if station.table.physical_envelope is None else \
        "the table's (table.physical_envelope)"
    for name in AXES:
        lim, top = station.axis(name), phys[name]
        for key in ("max_rate_dps", "max_accel_dps2"):
            if getattr(lim, key) > getattr(top, key):
                unit = "deg/s" if key == "max_rate_dps" else "deg/s^2"
                raise loaded.error(("table", "axes", name, key),
                                   f"{getattr(lim, key):g} {unit} exceeds {where} physical "
                                   f"maximum of {getattr(top, key):g} {unit}")


def _from_loaded(loaded: yamlsrc.LoadedYaml, path: str | None,
                 resolve_files: bool = False, explicit: bool = False) -> Station:
    """explicit: hold the text to a station file's rules (labkit.core.station_base)."""
    yamlsrc.load_mapping(loaded, "station description")
    given, inherited = loaded, ()
    if explicit and loaded.data.get("base") == station_base.BUILTIN:
        given, inherited = station_base.with_base(loaded)
    station = yamlsrc.validate(Station, given)
    if explicit:
        if station.base is None and (why := station_base.refuse_missing(loaded)) is not None:
            raise why
        dumped = station.model_dump(mode="python")
        station._provenance = station_base.Provenance(
            station.base, station_base.format_values(inherited, dumped),
            station_base.format_values(station_base.defaulted(dumped, given.data), dumped))
    loaded = given
    _check_physical(station, loaded)
    if station.procedures_dir and path is not None:   # relative to the station file, not the cwd
        station.procedures_dir = str(Path(path).parent / Path(station.procedures_dir).expanduser())
    if resolve_files:        # a station file, not a snapshot read back from a session
        _resolve_unit_models(station, loaded, path)
    station._source_path = path
    station._source_text = loaded.text
    station._loaded = loaded
    return station


def _resolve_unit_models(station: Station, loaded: yamlsrc.LoadedYaml, path: str | None) -> None:
    """A units entry's `model:` is relative to the station file; it must name a file. (What the
    file holds is checked by labkit.calib.model_file when a run or an import uses it.)"""
    if path is None:
        return
    for key, unit in list(station.imu.units.items()):
        if unit.model is None:
            continue
        where = Path(unit.model).expanduser()
        where = where if where.is_absolute() else Path(path).parent / where
        if not where.is_file():
            raise loaded.error(("imu", "units", key, "model"),
                               f"no such model file {unit.model!r} (looked for {where})")
        station.imu.units[key] = unit.model_copy(update={"model": str(where.resolve())})


def default_station() -> Station:
    """The built-in LABSIM station with both instruments simulated."""
    return _from_loaded(station_base.builtin_loaded(), None, explicit=True)


def load_station(path: str | None) -> Station:
    """Load a station file; None gives the built-in default. Raises ConfigError(file:line:field),
    also for a file that leaves out its site, ports or axes without `base: builtin`."""
    if path is None:
        return default_station()
    return _from_loaded(yamlsrc.load_yaml(path), str(path), resolve_files=True, explicit=True)


def load_station_text(text: str, file: str = "<station>", *, explicit: bool = False) -> Station:
    """Station text. By default a session's snapshot (labkit wrote every value; what an older
    labkit did not write takes its default); explicit=True holds it to a station file's rules."""
    return _from_loaded(yamlsrc.load_yaml_text(text, file), file, explicit=explicit)


def _fmt_limits(a: AxisLimits) -> str:
    pos = ("continuous" if not a.limited
           else f"{a.position_min_deg:g} .. {a.position_max_deg:g} deg")
    return (f"axis {a.number}  rate <= {a.max_rate_dps:g} deg/s  accel <= {a.max_accel_dps2:g} "
            f"deg/s^2 ({math.radians(a.max_accel_dps2):.2f} rad/s^2)  position {pos}")


def station_report(station: Station) -> str:
    """What `labkit station check` prints about the configuration itself."""
    s, imu, tab, mnt = station.site, station.imu, station.table, station.mounting
    sim = " (simulator)"
    lines = [
        f"station: {station.source_path or 'built-in default'}",
        f"site {s.name}: latitude {s.latitude_deg:.8f} deg, longitude {s.longitude_deg:.8f} deg, "
        f"height {s.height_m:.3f} m",
        f"IMU: port {imu.port}{sim if station.is_simulated_imu else ''}, {imu.baudrate} baud "
        f"{imu.bytesize}{imu.parity}{imu.stopbits:g}, timeout {imu.timeout_s:g} s, "
        f"native rate {imu.native_rate_hz:g} Hz",
        f"  expected serial: {imu.expected_serial if imu.expected_serial is not None else 'any'}",
    ]
    for key, u in imu.units.items():
        lines.append(f"  units [{key}]: +-{u.rate_range_dps:g} deg/s, +-{u.g_range:g} g, "
                     f"x{u.full_scale_factor:g}/{u.divisor:g}, 1 g = {u.g_mps2:g} m/s^2")
    lines.append(f"table: resource {tab.resource}{sim if station.is_simulated_table else ''}, "
                 f"framing {tab.framing}"
                 + (f" (length words {tab.tcp_length_byteorder}-endian)" if tab.framing == "tcp" else ""))
    for name in AXES:
        lines.append(f"  {name:<6} {_fmt_limits(station.axis(name))}")
    if tab.physical_envelope is not None:
        lines.append("  physical envelope from the station file (not the 53M-2B's): "
                     + "; ".join(f"{a} <= {p.max_rate_dps:g} deg/s, {p.max_accel_dps2:g} deg/s^2"
                                 for a, p in tab.physical().items()))
    z, m = mnt.imu_axes_at_zero, mnt.misalignment_deg
    lines.append(f"mounting: at (0, 0, 0) IMU x={z.x} y={z.y} z={z.z}; misalignment "
                 f"({m.x:g}, {m.y:g}, {m.z:g}) deg; angles {mnt.angle_convention}")
    lines.append(f"  mounting uncertainty (1 sigma): tilt {mnt.tilt_sigma_deg:g} deg, heading "
                 f"{mnt.heading_sigma_deg:g} deg")
    for key, lim in imu.pass_limits.items():
        lines.append(f"  pass limits [{key}]: accel bias {lim.accel_bias_mg:g} mg, gyro drift "
                     f"{lim.gyro_drift_deg_h:g} deg/h; repeatability "
                     f"{lim.repeatability('accel_bias'):g} mg, "
                     f"{lim.repeatability('gyro_drift'):g} deg/h")
    g = station.gps
    if g is not None:
        lines.append(f"GPS: {g.kind} on port {g.port}{sim if station.is_simulated_gps else ''}, "
                     f"{g.baudrate} baud {g.bytesize}{g.parity}{g.stopbits}, receiver port "
                     f"{g.receiver_port}, every {g.period_s:g} s: {' '.join(g.effective_messages())}")
        lines.append(f"  lever arm IMU -> antenna ({', '.join(f'{v:g}' for v in g.lever_arm_m)}) m "
                     f"body axes; vertical velocity in {g.vertical_velocity_unit}; command "
                     f"checksum {'on' if g.command_checksum else 'off'}; line delay "
                     f"{g.line_delay}")
        from labkit.core.gpstime import leap_table_note
        lines.append(f"  {leap_table_note()}")
    return "\n".join(lines + provenance_lines(station))


def provenance_lines(station: Station, width: int = 100) -> list[str]:
    """Every value a station file took from the built-in station, one a line, and the keys it
    left at their documented defaults."""
    p = station.provenance
    if p is None or station.source_path is None:
        return []
    out = []
    if p.inherited:
        out.append(f"inherited from the built-in station (base: builtin), {len(p.inherited)} "
                   "values:")
        out += [f"  {t}" for t in p.inherited]
    elif p.base is None:
        out.append("inherited from the built-in station: nothing (the file states its site, "
                   "ports and axes)")
    if p.defaulted:
        out.append("defaults (not in the file; docs/station.md):")
        groups: dict[str, list[str]] = {}
        for text in p.defaulted:
            path, value = text.split(" ", 1)
            parent, _, key = path.rpartition(".")
            groups.setdefault(parent, []).append(f"{key}\xa0{value}")   # kept on one line
        for parent, items in groups.items():
            out += [ln.replace("\xa0", " ") for ln in textwrap.wrap(
                ", ".join(items), width, initial_indent=f"  {parent}: ",
                subsequent_indent="      ", break_on_hyphens=False)]
    return out


__all__ = ["Station", "GpsConfig", "AxisLimits", "ImuUnit", "StationUnit", "PassLimits", "load_station",
           "load_station_text",
           "default_station", "station_report", "SIM"]
