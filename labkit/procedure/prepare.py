"""Everything a run can check before it touches an instrument: the station with the command
line's overrides, the procedure and its plan (a field procedure's fitted to the simulated drive),
the clock's speed, the simulator faults, the output folder and the disk's room."""
from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from labkit.core.errors import ConfigError, LabkitError

if TYPE_CHECKING:
    from labkit.core.station import Station
    from labkit.procedure.options import RunOptions
    from labkit.procedure.plan import Plan
    from labkit.procedure.resolve import ResolvedProcedure

# Session size: about 120 bytes per IMU packet (row + raw bytes + read index), telemetry rows
# of 56 bytes, and a fixed part (datasets, end record, one chunk of slack per dataset).
SESSION_BYTES_PER_PACKET = 120.0
SESSION_FIXED_BYTES = 1 << 20
TELEMETRY_ROW_BYTES = 56.0
TELEMETRY_HZ_MAX = 12.5          # the most the table is read (wall clock; see runner)
DEFAULT_SCENARIO = "short"
# What a run keeps free on the session's disk: the bytes its end needs (the write cache flushed,
# the end record) and the data of the seconds between two looks at the free space. Below it the
# record ends; a run starts only with room for the whole session and this.
DISK_RESERVE_BYTES = 2 << 20


@dataclass
class Prepared:
    station: Station
    plan: Plan
    procedure: ResolvedProcedure
    speed: float | None             # None: virtual time
    out: Path
    scenario: object = None         # a field run's simulated drive (labkit.sim.scenario)
    mounting: str = "M1"            # the mounting id recorded (options.resolve_mounting)
    mounting_source: str = "--mounting"

    @property
    def field(self) -> bool:
        return self.plan.field

    @property
    def simulated(self) -> bool:
        """Some instrument is the run's own simulator."""
        st = self.station
        return st.is_simulated_imu or (not self.field and st.is_simulated_table)


def resolve_speed(opts: RunOptions, any_real: bool) -> float | None:
    if any_real:
        if opts.speed is not None and opts.speed != 1.0:
            raise ConfigError("--speed", None, "", "time acceleration is only possible when every "
                                                   "instrument is simulated; a real instrument "
                                                   "runs in real time")
        return 1.0
    if opts.speed is None:
        return None
    if not (opts.speed > 0 and opts.speed <= 10_000):
        raise ConfigError("--speed", None, "", f"must be in (0, 10000], got {opts.speed:g}")
    return float(opts.speed)


def check_out_dir(out_dir: str) -> Path:
    """Know before anything moves that the session can be written."""
    p = Path(out_dir)
    try:
        p.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=p, prefix=".labkit-write-test-"):
            pass
    except OSError as e:
        raise LabkitError(f"cannot write sessions to {p}: {e.strerror or e}") from None
    return p


def estimated_session_bytes(plan) -> float:
    packets_per_s = plan.imu_rate_hz if plan.imu_mode != "none" else 0.0
    per_s = packets_per_s * SESSION_BYTES_PER_PACKET + TELEMETRY_HZ_MAX * TELEMETRY_ROW_BYTES
    return SESSION_FIXED_BYTES + plan.worst_duration_s * per_s


def free_bytes(folder) -> int | None:
    try:
        return shutil.disk_usage(folder).free
    except OSError:
        return None                             # unknown: the writer reports a full disk itself


def check_free_space(out: Path, plan) -> None:
    """A disk that cannot hold the whole session (and the reserve its end needs) is known
    before anything moves."""
    need = estimated_session_bytes(plan) + DISK_RESERVE_BYTES
    free = free_bytes(out)
    if free is None:
        return
    if free < need:
        raise LabkitError(f"not enough space for the session in {out}: {free / 1e6:.1f} MB free, "
                          f"the procedure (at most {plan.worst_duration_s:.0f} s) needs about "
                          f"{need / 1e6:.1f} MB")


def load_run_station(opts: RunOptions) -> Station:
    """The station file (or the built-in one) with --imu and --table applied."""
    from labkit.core.station import load_station

    station = load_station(opts.station)
    if opts.imu is not None:
        station.imu = station.imu.model_copy(update={"port": opts.imu})
    if opts.table is not None:
        station.table = station.table.model_copy(update={"resource": opts.table})
    return station


def prepare(opts: RunOptions, station: Station | None = None) -> Prepared:
    """Everything that can be checked without touching an instrument."""
    from labkit.procedure.station_units import check_station_units
    from labkit.procedure.plan import compile_plan
    from labkit.procedure.resolve import resolve_procedure

    station = station if station is not None else load_run_station(opts)
    check_station_units(station)          # model files and simulated error models, read whole
    proc = resolve_procedure(opts.procedure, station.procedures_dir)
    plan = compile_plan(str(proc.path), station)
    scenario = None
    if plan.field:
        station = field_station(station, opts)
        if opts.scenario is not None and not station.is_simulated_imu:
            raise ConfigError("--scenario", None, "", "a scenario is a simulated drive: it needs "
                              "the IMU and the GPS simulated")
        if station.is_simulated_imu:
            from labkit.sim.scenario import load_scenario
            scenario = load_scenario(opts.scenario or DEFAULT_SCENARIO)
        plan = compile_plan(str(proc.path), station, scenario)
        any_real = not station.is_simulated_imu
        simulated = {"IMU": station.is_simulated_imu, "GPS receiver": station.is_simulated_imu}
    else:
        if opts.gps is not None or opts.scenario is not None or opts.sim_gps_faults:
            raise ConfigError("--gps" if opts.gps is not None else "--scenario", None, "",
                              "a GPS receiver and a simulated drive belong to field procedures "
                              "(table: none)")
        any_real = not (station.is_simulated_imu and station.is_simulated_table)
        simulated = {"IMU": station.is_simulated_imu, "table": station.is_simulated_table}
    speed = resolve_speed(opts, any_real)
    from labkit.procedure.options import check_sim_faults

    check_sim_faults(opts.sim_imu_faults, opts.sim_table_faults)
    injected = {"IMU": opts.sim_imu_faults, "table": opts.sim_table_faults,
                "GPS receiver": opts.sim_gps_faults, "disk": opts.sim_disk_faults}
    simulated["disk"] = not plan.field and station.is_simulated_table
    for what, faults in injected.items():
        if faults and not simulated.get(what, False):
            raise ConfigError("--sim-fault", None, "",
                              f"faults are injected into simulators only; the {what} "
                              + ("is a real instrument" if what in simulated else
                                 "is not part of this procedure"))
    out = check_out_dir(opts.out_dir)
    if opts.sim_disk_faults:
        from labkit.sim.disk import refusal

        why = refusal(out)
        if why:
            raise ConfigError("--sim-fault", None, "disk", why)
    check_free_space(out, plan)
    from labkit.procedure.options import resolve_mounting

    mounting, source = resolve_mounting(opts.mounting, station)
    return Prepared(station, plan, proc, speed, out, scenario, mounting, source)


def field_station(station: Station, opts: RunOptions) -> Station:
    """The station with --gps applied; a simulated IMU brings a simulated receiver along."""
    from labkit.core.station import GpsConfig

    gps = station.gps
    if opts.gps is not None:
        gps = (gps or GpsConfig()).model_copy(update={"port": opts.gps})
    elif gps is None and station.is_simulated_imu:
        gps = GpsConfig()
    station = station.model_copy(update={"gps": gps})
    if station.gps is None:
        raise ConfigError("--gps", None, "", "the field procedure records a GPS receiver and the "
                          "station has no gps: section; give --gps PORT (or sim)")
    imu_sim, gps_sim = station.is_simulated_imu, station.is_simulated_gps
    if gps_sim and station.gps.kind != "ashtech":
        raise ConfigError("--gps", None, "gps.kind", "the GPS simulator is an Ashtech Z-12: "
                          "leave gps.kind out (or ashtech) to run on it")
    if imu_sim != gps_sim:
        raise ConfigError("--gps" if imu_sim else "--imu", None, "",
                          "a simulated drive needs both the IMU and the GPS simulated (one world "
                          "moves both); give real ports for both, or sim for both")
    return station
