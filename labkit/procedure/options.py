"""What a `labkit run` is asked to do (`RunOptions`, the `--sim-fault` test aids) and what it
answers (`RunResult`, whose exit code the command returns)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from labkit.core.axes import AXES
from labkit.core.errors import ConfigError
from labkit.core.status import (EXIT_CALIBRATION_FAILED, EXIT_NOT_COMPLETED, EXIT_OK,
                                EXIT_TABLE_UNSAFE, EndStatus)


@dataclass
class RunOptions:
    procedure: str
    station: str | None = None
    imu: str | None = None          # 'sim' or a port; overrides the station
    table: str | None = None        # 'sim' or a VISA resource; overrides the station
    mounting: str | None = None     # None: the station's mounting.default_id, else DEFAULT_MOUNTING
    operator: str | None = None
    out_dir: str = "sessions"
    speed: float | None = None
    seed: int | None = None
    calibrate: bool = True
    sim_imu_faults: dict = field(default_factory=dict)     # ImuFaults keywords (simulator only)
    sim_table_faults: dict = field(default_factory=dict)   # TableFaults keywords (simulator only)
    gps: str | None = None          # field procedures: 'sim' or a port; overrides the station
    scenario: str | None = None     # field procedures on simulators: the drive (name or file)
    sim_gps_faults: dict = field(default_factory=dict)     # GpsFaults keywords (simulator only)
    sim_disk_faults: dict = field(default_factory=dict)    # the session's disk, filled at an instant


@dataclass
class RunResult:
    path: object | None             # the session file (pathlib.Path), once created
    status: str
    reason: str
    simulated: bool
    table_safe: bool | None = None          # None: the run never owned the table
    table_state: str = ""
    found_live: str | None = None
    quality: dict = field(default_factory=dict)
    calibration: object = None
    calibration_error: str | None = None
    full_model: dict | None = None          # the end-of-run calibration's full model, if any
    compensation: dict | None = None        # provenance of imu_compensated/ (a station model)
    compensation_error: str | None = None
    error: str | None = None                # what went wrong after the table was owned
    procedure: object = None
    no_table: bool = False                  # a field run (table: none): no table at all
    hdf5_write_failed: bool = False         # the interpreter must not tear HDF5 down (cli)
    guardian_note: str | None = None        # the guardian's part in the end, if it had one
    mounting: str | None = None             # the mounting id recorded, and where it came from
    mounting_source: str | None = None
    pass_limits: object = None              # the station's PassLimits for this unit
    limits_source: str | None = None        # whose they are, in words

    @property
    def exit_code(self) -> int:
        if self.table_safe is False:
            return EXIT_TABLE_UNSAFE
        if self.status != EndStatus.COMPLETED or self.error:
            return EXIT_NOT_COMPLETED
        return EXIT_CALIBRATION_FAILED if self.calibration_error else EXIT_OK


DEFAULT_MOUNTING = "M1"


def resolve_mounting(given: str | None, station) -> tuple[str, str]:
    """The mounting id a run records, and where it came from: --mounting, else the station's
    mounting.default_id, else DEFAULT_MOUNTING."""
    if given:
        return given, "--mounting"
    named = getattr(station.mounting, "default_id", None)
    if named:
        return named, "station mounting.default_id"
    return DEFAULT_MOUNTING, "default"


# `--sim-fault KEY=VALUE`: the simulator a key belongs to, and the keys whose values are text.
SIM_FAULT_KEYS = {
    "corrupt_byte_rate": "imu", "drop_byte_rate": "imu", "link_loss_at_s": "imu",
    "close_port_at_s": "imu", "interlock_fault_at_s": "table", "velocity_trip_at_s": "table",
    "axis": "table", "refuse_stop": "table", "refuse_stop_until_s": "table",
    "reject_command": "table", "ignore_command": "table", "foreign_command": "table",
    "foreign_command_at_s": "table", "restart_at_s": "table", "restart_s": "table",
    "link_down_at_s": "table", "link_down_s": "table", "link_down": "table",
    "max_clients": "table", "extra_client": "table", "position_limits": "table"}
TEXT_FAULT_KEYS = ("axis", "refuse_stop", "reject_command", "ignore_command", "foreign_command",
                   "link_down", "extra_client", "position_limits")
TEXT_FAULT_CHOICES = {"refuse_stop": ("mode", "interlock", "both"), "link_down": ("reset", "deaf"),
                      "extra_client": ("refuse", "replace"),
                      "position_limits": ("enforced", "unenforced")}
GPS_FAULT_KEYS = ("corrupt_line_rate", "garbage_rate", "link_loss_at_s")
# The session's disk, filled by another program at an instant of the simulators' clock.
DISK_FAULT_KEYS = ("fill_at_s", "leave_bytes")


@dataclass(frozen=True)
class SimFaults:
    imu: dict
    table: dict
    gps: dict
    disk: dict = field(default_factory=dict)


def parse_sim_faults(pairs) -> SimFaults:
    """`--sim-fault KEY=VALUE` items, checked. KEY is a field of ImuFaults or TableFaults,
    optionally prefixed `imu.` / `table.`, or `gps.KEY` for GpsFaults; times are seconds of the
    simulators' clock from their start."""
    out: dict[str, dict] = {"imu": {}, "table": {}, "gps": {}, "disk": {}}
    for item in pairs or ():
        key, sep, value = str(item).partition("=")
        key, value = key.strip(), value.strip()
        owner, dot, name = key.rpartition(".")
        if owner == "gps":
            out["gps"][name] = _gps_fault(item, sep, name, value)
            continue
        if owner == "disk":
            out["disk"][name] = _disk_fault(item, sep, name, value)
            continue
        if not dot:
            owner = SIM_FAULT_KEYS.get(name, "")
        if not sep or SIM_FAULT_KEYS.get(name) != owner:
            raise ConfigError("--sim-fault", None, "",
                              f"expected KEY=VALUE with KEY one of {', '.join(SIM_FAULT_KEYS)} "
                              f"(or gps.KEY, KEY one of {', '.join(GPS_FAULT_KEYS)}), got {item!r}")
        if name in TEXT_FAULT_KEYS:
            out[owner][name] = value
        elif name == "max_clients":
            try:
                out[owner][name] = int(value)
            except ValueError:
                raise ConfigError("--sim-fault", None, name, f"expected a whole number, got "
                                  f"{value!r}") from None
        else:
            try:
                out[owner][name] = float(value)
            except ValueError:
                raise ConfigError("--sim-fault", None, name, f"expected a number, got {value!r}") \
                    from None
    check_sim_faults(out["imu"], out["table"])
    if out["disk"] and "fill_at_s" not in out["disk"]:
        raise ConfigError("--sim-fault", None, "disk", "disk.fill_at_s says when the disk fills")
    return SimFaults(out["imu"], out["table"], out["gps"], out["disk"])


def _disk_fault(item, sep: str, name: str, value: str) -> float:
    if not sep or name not in DISK_FAULT_KEYS:
        raise ConfigError("--sim-fault", None, "", f"expected disk.KEY=VALUE with KEY one of "
                          f"{', '.join(DISK_FAULT_KEYS)}, got {item!r}")
    try:
        v = float(value)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v >= 0):
        raise ConfigError("--sim-fault", None, name, f"expected a number >= 0, got {value!r}")
    return int(v) if name == "leave_bytes" else v


def _gps_fault(item, sep: str, name: str, value: str) -> float:
    if not sep or name not in GPS_FAULT_KEYS:
        raise ConfigError("--sim-fault", None, "", f"expected gps.KEY=VALUE with KEY one of "
                          f"{', '.join(GPS_FAULT_KEYS)}, got {item!r}")
    try:
        v = float(value)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v >= 0) or (name.endswith("_rate") and not v < 1):
        raise ConfigError("--sim-fault", None, name, f"expected a number >= 0 (a rate below 1), "
                          f"got {value!r}")
    return v


def check_sim_faults(imu: dict, table: dict) -> None:
    for name, v in {**imu, **table}.items():
        if SIM_FAULT_KEYS.get(name) is None:
            raise ConfigError("--sim-fault", None, name, f"not a simulator fault; use one of "
                                                         f"{', '.join(SIM_FAULT_KEYS)}")
        if name == "axis":
            if v not in AXES:
                raise ConfigError("--sim-fault", None, name,
                                  f"expected one of {', '.join(AXES)}, got {v!r}")
        elif name in TEXT_FAULT_CHOICES:
            if v not in TEXT_FAULT_CHOICES[name]:
                *rest, last = TEXT_FAULT_CHOICES[name]
                raise ConfigError("--sim-fault", None, name, f"expected {', '.join(rest)} or "
                                  f"{last}, got {v!r}")
        elif name in ("reject_command", "foreign_command"):
            if not (isinstance(v, str) and v.strip()[:1] in (":", "*")):
                raise ConfigError("--sim-fault", None, name,
                                  f"expected the start of an ACL command line (':Demand:Rate 1'), "
                                  f"got {v!r}")
        elif name == "ignore_command":
            import re
            try:
                re.compile(str(v))
            except re.error as e:
                raise ConfigError("--sim-fault", None, name,
                                  f"expected a regular expression of command lines: {e}") from None
        elif name == "max_clients":
            if not (isinstance(v, (int, float)) and v >= 1 and float(v).is_integer()):
                raise ConfigError("--sim-fault", None, name, f"expected a whole number >= 1, "
                                  f"got {v!r}")
        elif not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ConfigError("--sim-fault", None, name, f"expected a finite number >= 0, got {v!r}")
        elif name.endswith("_rate") and not v < 1:
            raise ConfigError("--sim-fault", None, name, f"a per-byte probability is below 1, got {v!r}")
