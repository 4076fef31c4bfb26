"""`labkit run`: from a procedure to a closed session, with the table safe at the end, read back.

Order, so that a refusal costs nothing and nothing is ever left moving:
1. everything that can be checked without an instrument (station, plan, disk, options);
2. simulators (if any), then the instrument locks, before the first byte;
3. the IMU identified (a wrong serial is refused before the table is even opened);
4. the table opened and identified, the guardian started with a connection of its own;
5. the session created, the engine run under signal handlers (SIGINT, SIGTERM, SIGHUP, SIGQUIT);
6. the session closed with the end status, the safe stop's read-back and the data quality, then
   the guardian dismissed, the locks released, and the record calibrated.
"""
from __future__ import annotations

import getpass
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import traceback as tb
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING

from labkit import __version__
from labkit.core.errors import ConfigError, ImuError, LabkitError, SessionError, TableError
from labkit.core.status import (EXIT_NOT_COMPLETED, EXIT_OK, EXIT_TABLE_UNSAFE, EndStatus)
from labkit.core.station import SIM

if TYPE_CHECKING:
    from labkit.core.station import Station
    from labkit.procedure.plan import Plan
    from labkit.procedure.resolve import ResolvedProcedure

# Table telemetry: at least the 10 Hz a session promises. In virtual time it is exact; on wall
# clocks a little margin covers a busy host.
TELEMETRY_HZ_VIRTUAL = 10.0
# In virtual time every telemetry read is a lockstep round of every process, so while a static
# segment holds the table still it is read once a second: a fault there is seen within 1 s of
# simulated time (the controller opens the faulted axis itself at once). On wall clocks reads
# cost nothing and the rate stays TELEMETRY_HZ_WALL throughout.
TELEMETRY_HOLD_HZ_VIRTUAL = 1.0
TELEMETRY_HZ_WALL = 12.5
# A silent IMU must stop the table within 0.5 s: the driver's 1 s default would not.
IMU_LINK_TIMEOUT_S = 0.25
# Session size: about 120 bytes per IMU packet (row + raw bytes + read index), telemetry rows
# of 56 bytes, and a fixed part (datasets, end record, one chunk of slack per dataset).
SESSION_BYTES_PER_PACKET = 120.0
SESSION_FIXED_BYTES = 1 << 20
SIGNAL_REASONS = {
    signal.SIGINT: "operator interrupt (Ctrl-C)",
    signal.SIGTERM: "SIGTERM: asked to terminate",
    signal.SIGHUP: "SIGHUP: the controlling terminal closed or the login session hung up",
    signal.SIGQUIT: "SIGQUIT: asked to quit",
}


@dataclass
class RunOptions:
    procedure: str
    station: str | None = None
    imu: str | None = None          # 'sim' or a port; overrides the station
    table: str | None = None        # 'sim' or a VISA resource; overrides the station
    mounting: str = "M1"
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


@dataclass
class RunResult:
    path: Path | None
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

    @property
    def exit_code(self) -> int:
        if self.table_safe is False:
            return EXIT_TABLE_UNSAFE
        return EXIT_OK if self.status == EndStatus.COMPLETED and not self.error else EXIT_NOT_COMPLETED


@dataclass
class Prepared:
    station: Station
    plan: Plan
    procedure: ResolvedProcedure
    speed: float | None             # None: virtual time
    out: Path


def _apply_overrides(station, imu, table):
    if imu is not None:
        station.imu = station.imu.model_copy(update={"port": imu})
    if table is not None:
        station.table = station.table.model_copy(update={"resource": table})
    return station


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
    per_s = packets_per_s * SESSION_BYTES_PER_PACKET + TELEMETRY_HZ_WALL * 56.0
    return SESSION_FIXED_BYTES + plan.worst_duration_s * per_s


def check_free_space(out: Path, plan) -> None:
    """A disk that cannot hold the whole session is known before anything moves."""
    need = estimated_session_bytes(plan)
    try:
        free = shutil.disk_usage(out).free
    except OSError:
        return                                  # unknown: the writer reports a full disk itself
    if free < need:
        raise LabkitError(f"not enough space for the session in {out}: {free / 1e6:.1f} MB free, "
                          f"the procedure (at most {plan.worst_duration_s:.0f} s) needs about "
                          f"{need / 1e6:.1f} MB")


SIM_FAULT_KEYS = {
    "corrupt_byte_rate": "imu", "drop_byte_rate": "imu", "link_loss_at_s": "imu",
    "close_port_at_s": "imu", "interlock_fault_at_s": "table", "velocity_trip_at_s": "table",
    "axis": "table", "refuse_stop": "table", "reject_command": "table"}
TEXT_FAULT_KEYS = ("axis", "refuse_stop", "reject_command")


def parse_sim_faults(pairs) -> tuple[dict, dict]:
    """`--sim-fault KEY=VALUE` items -> (imu faults, table faults), checked.

    KEY is a field of ImuFaults or TableFaults, optionally prefixed `imu.` / `table.`; times are
    seconds of the simulators' clock from their start."""
    out: dict[str, dict] = {"imu": {}, "table": {}}
    for item in pairs or ():
        key, sep, value = str(item).partition("=")
        key, value = key.strip(), value.strip()
        owner, dot, name = key.rpartition(".")
        if not dot:
            owner = SIM_FAULT_KEYS.get(name, "")
        if not sep or SIM_FAULT_KEYS.get(name) != owner:
            raise ConfigError("--sim-fault", None, "",
                              f"expected KEY=VALUE with KEY one of {', '.join(SIM_FAULT_KEYS)}, "
                              f"got {item!r}")
        if name in TEXT_FAULT_KEYS:
            out[owner][name] = value
        else:
            try:
                out[owner][name] = float(value)
            except ValueError:
                raise ConfigError("--sim-fault", None, name, f"expected a number, got {value!r}") \
                    from None
    check_sim_faults(out["imu"], out["table"])
    return out["imu"], out["table"]


def check_sim_faults(imu: dict, table: dict) -> None:
    import math

    from labkit.core.axes import AXES

    for name, v in {**imu, **table}.items():
        if SIM_FAULT_KEYS.get(name) is None:
            raise ConfigError("--sim-fault", None, name, f"not a simulator fault; use one of "
                                                         f"{', '.join(SIM_FAULT_KEYS)}")
        if name == "axis":
            if v not in AXES:
                raise ConfigError("--sim-fault", None, name,
                                  f"expected one of {', '.join(AXES)}, got {v!r}")
        elif name == "refuse_stop":
            if v not in ("mode", "interlock", "both"):
                raise ConfigError("--sim-fault", None, name,
                                  f"expected mode, interlock or both, got {v!r}")
        elif name == "reject_command":
            if not (isinstance(v, str) and v.strip()[:1] in (":", "*")):
                raise ConfigError("--sim-fault", None, name,
                                  f"expected the start of an ACL command line (':Demand:Rate 1'), "
                                  f"got {v!r}")
        elif not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ConfigError("--sim-fault", None, name, f"expected a finite number >= 0, got {v!r}")
        elif name.endswith("_rate") and not v < 1:
            raise ConfigError("--sim-fault", None, name, f"a per-byte probability is below 1, got {v!r}")


def prepare(opts: RunOptions) -> Prepared:
    """Everything that can be checked without touching an instrument."""
    from labkit.core.station import load_station
    from labkit.procedure.plan import compile_plan
    from labkit.procedure.resolve import resolve_procedure

    from labkit.calib.unit_model import check_station_units

    station = _apply_overrides(load_station(opts.station), opts.imu, opts.table)
    check_station_units(station)          # model files and simulated error models, read whole
    proc = resolve_procedure(opts.procedure, station.procedures_dir)
    plan = compile_plan(str(proc.path), station)
    any_real = not (station.is_simulated_imu and station.is_simulated_table)
    speed = resolve_speed(opts, any_real)
    check_sim_faults(opts.sim_imu_faults, opts.sim_table_faults)
    for faults, simulated, what in ((opts.sim_imu_faults, station.is_simulated_imu, "IMU"),
                                    (opts.sim_table_faults, station.is_simulated_table, "table")):
        if faults and not simulated:
            raise ConfigError("--sim-fault", None, "",
                              f"faults are injected into simulators only; the {what} is a real "
                              f"instrument")
    out = check_out_dir(opts.out_dir)
    check_free_space(out, plan)
    return Prepared(station, plan, proc, speed, out)


class SignalGuard:
    """SIGINT, SIGTERM, SIGHUP and SIGQUIT become stop requests (never an exception in the
    middle of a command); before the engine exists they are remembered and refuse the start."""

    def __init__(self):
        self.engine = None
        self.pending: tuple[str, int] | None = None
        self._old: dict = {}
        self._counts: dict = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in SIGNAL_REASONS:
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()

    def _handle(self, signum, frame):
        n = self._counts[signum] = self._counts.get(signum, 0) + 1
        reason = SIGNAL_REASONS.get(signum, f"signal {signum}")
        if n > 1 and signum == signal.SIGINT:
            reason += " twice: straight to the safe state"
        if self.engine is not None:
            self.engine.request_stop(reason, immediate=n > 1 or signum != signal.SIGINT)
        else:
            self.pending = (reason, n)
        ui = getattr(self, "ui", None)
        if ui is not None:
            ui.signal(reason, first=n == 1, running=self.engine is not None)

    def check(self) -> None:
        if self.pending is not None and self.engine is None:
            raise RunRefused(f"{self.pending[0]} before the run started; nothing was moved")


class RunRefused(LabkitError):
    """The run ended before it owned the table: nothing was sent to it."""


def _open_clock(prep: Prepared, sims):
    from labkit.core.clock import RealClock

    if sims is not None:
        return sims.make_clock()
    return RealClock()


def run(opts: RunOptions, ui) -> RunResult:
    with SignalGuard() as guard:
        guard.ui = ui
        return _run(opts, ui, guard)


def _run(opts: RunOptions, ui, guard: SignalGuard) -> RunResult:
    from labkit.instruments import locks

    prep = prepare(opts)
    if prep.plan.field:
        from labkit.procedure.field_run import run_field
        return run_field(opts, ui, guard, prep)
    if opts.gps is not None or opts.scenario is not None or opts.sim_gps_faults:
        raise ConfigError("--gps" if opts.gps is not None else "--scenario", None, "",
                          "a GPS receiver and a simulated drive belong to field procedures "
                          "(table: none)")
    station, plan = prep.station, prep.plan
    simulated = station.is_simulated_imu or station.is_simulated_table
    seed = opts.seed if opts.seed is not None else secrets.randbits(31)
    sims = clock = imu = table = writer = guardian = engine = ident = None
    held: list = []
    result = RunResult(None, EndStatus.FAILED.value, "did not start", simulated,
                       procedure=prep.procedure)
    try:
        guard.check()
        if simulated:
            from labkit.sim.serve import SimConfig, spawn_subprocess
            log_dir = prep.out / ".labkit"
            log_dir.mkdir(exist_ok=True)
            booting = spawn_subprocess(SimConfig(
                speed=prep.speed, seed=seed, site=station.site, framing=station.table.framing,
                table_log_path=str(log_dir / f"sim-table-{os.getpid()}.log"),
                mount_misalignment_deg=tuple(getattr(station.mounting.misalignment_deg, k)
                                             for k in "xyz"),
                imu_faults=opts.sim_imu_faults, table_faults=opts.sim_table_faults,
                imu_errors=dict(station.imu_unit(SimConfig.imu_serial).sim_errors or {})))
            _preload()                            # while the simulators start
            sims = booting.wait_ready()
        clock = _open_clock(prep, sims)
        port, resource = station.imu.port, station.table.resource
        if sims is not None:              # started above exactly when an instrument is simulated
            port = sims.imu_port if station.is_simulated_imu else port
            if station.is_simulated_table:
                if sims.table_resource is None:   # a field drive's simulators: no table
                    raise TableError("the simulators started without a table")
                resource = sims.table_resource
        ui.banner(station, prep, sims)
        holder = {"procedure": plan.name, "out": str(prep.out.resolve())}
        # A simulator's pty path is reused by the system once freed: its lock is keyed by the
        # simulators' process too, or a lingering holder of an old run would block a new one.
        tag = f" (simulator pid {sims.pid})" if sims is not None else ""
        for kind, address, sim in (("table", resource, station.is_simulated_table),
                                   ("imu", port, station.is_simulated_imu)):
            held.append(locks.acquire(kind, address + (tag if sim else ""), holder,
                                      ephemeral=sim))
        guard.check()
        if station.table.guardian != "none":
            # Its start-up overlaps the instruments' identification; it is waited for below,
            # before anything is commanded.
            guardian = Guardian.spawn(station, resource, plan, prep.out, sims, held)
        imu, ident, unit_note = _identified_imu(station, port, clock,
                                                "nothing was sent to the table")
        if guardian is not None:
            guardian.open()
        table = _open_table(station, resource, clock)
        table_idn = table.identify()
        guard.check()
        if guardian is not None:
            guardian.wait_ready()
        writer, t0_s = _create_session(opts, station, prep, ident, table_idn, sims, seed, clock,
                                       guardian, unit_note)
        if guardian is not None:
            guardian.tell_session(writer.path)
        from labkit.procedure.engine import Engine
        engine = Engine(plan, imu, table, writer, clock, t0_s=t0_s, ui=ui,
                        telemetry_hz=TELEMETRY_HZ_VIRTUAL if clock.virtual else TELEMETRY_HZ_WALL,
                        telemetry_hold_hz=TELEMETRY_HOLD_HZ_VIRTUAL if clock.virtual else None)
        guard.engine = engine
        ui.attach(clock, t0_s)
        if guardian is None:
            engine.event("no guardian (station table.guardian: none): a killed run leaves the "
                         "table as it is", "warning")
        if unit_note:
            engine.event(unit_note, "warning" if "default" in unit_note else "info")
        if guard.pending is not None:
            engine.request_stop(guard.pending[0], immediate=True)
        with ui.live():
            end = engine.run()
        result = _finish(writer, engine, end, simulated, prep, sims)
        if guardian is not None and result.table_safe:
            guardian.dismiss()
            guardian = None
    except LabkitError as e:
        if engine is None:
            raise                                 # nothing was commanded: a plain refusal
        result.error = str(e)
    finally:
        # A table never owned (refused before the engine) was sent nothing, not even a stop.
        if engine is not None and not engine.shut_down:
            rep = engine.shutdown()               # an error before the engine's own end
            result.table_safe = rep.confirmed if rep is not None else None
        for dev in (imu, table):
            if dev is not None:
                _quiet(dev.close)
        if writer is not None and not writer.closed:
            _quiet(lambda: writer.close("failed", result.error or "labkit stopped before the run ended"))
            if writer.error is None:
                _drop_reserve(writer.path)
        if guardian is not None:
            if result.table_safe or engine is None:   # refused before anything was commanded
                guardian.dismiss()
            else:
                guardian.release()                # stays, and stops the table once we are gone
        if clock is not None and hasattr(clock, "close"):
            _quiet(clock.close)
        if sims is not None:
            sims.stop()
        for lock in held:
            lock.release()
    if result.path is not None and ident is not None and \
            not getattr(result, "hdf5_write_failed", False):
        result.compensation, result.compensation_error = _compensate(result.path, station,
                                                                     ident.serial)
    if opts.calibrate and result.status == EndStatus.COMPLETED and result.table_safe \
            and result.path is not None and not result.error:
        result.calibration, result.calibration_error, result.full_model = \
            _calibrate(result.path, ui)
    return result


def _preload() -> None:
    """Import what the run needs next, so it overlaps the simulators' own start-up."""
    import labkit.instruments.acutrol  # noqa: F401
    import labkit.instruments.imu400  # noqa: F401
    import labkit.procedure.engine  # noqa: F401
    import labkit.session.writer  # noqa: F401
    from labkit.instruments.imu400_codec import warm_up

    warm_up()                  # the framing kernel (numba), which the IMU's open needs first


def _quiet(fn):
    try:
        fn()
    except Exception:
        pass


def _unit_note(station, serial: int) -> str | None:
    if serial in station.imu.units:
        return f"IMU SN {serial}: scaled-mode constants from the station's entry for this unit"
    return (f"IMU SN {serial}: no units entry for this serial in the station; using 'default' "
            "scaled-mode constants")


def _identified_imu(station, port, clock, spared: str):
    """The IMU opened and identified, with the scaled-mode constants of its serial's units
    entry, and the note on that choice; a serial other than the station's expected one is
    refused (`spared`: what the refusal left untouched). A refused or silent unit's port is
    closed."""
    imu = _open_imu(station, port, clock)
    try:
        ident = imu.identify()
        expected = station.imu.expected_serial
        if expected is not None and ident.serial != expected:
            raise RunRefused(f"{port}: IMU serial {ident.serial} is not the station's expected "
                             f"serial {expected}; {spared}")
    except BaseException:
        imu.close()
        raise
    imu.unit = station.imu_unit(ident.serial)
    return imu, ident, _unit_note(station, ident.serial)


def _open_imu(station, port, clock):
    from labkit.instruments.imu400 import Imu400

    c = station.imu
    imu = Imu400(port, unit=station.imu_unit(c.expected_serial), baudrate=c.baudrate,
                 bytesize=c.bytesize, parity=c.parity, stopbits=c.stopbits, timeout_s=c.timeout_s,
                 link_timeout_s=IMU_LINK_TIMEOUT_S, clock=clock)
    imu.open()
    return imu


def _open_table(station, resource, clock):
    from labkit.instruments.acutrol import Acl3000

    framing = "tcp" if station.is_simulated_table else station.table.framing
    table = Acl3000(resource, framing=framing, axes=station.axis_configs(), clock=clock,
                    tcp_length_byteorder=station.table.tcp_length_byteorder,
                    limit_form=station.table.limit_form, watchdog=station.table.watchdog)
    table.open()
    return table


class Guardian:
    """The run's side of the guardian process (labkit.instruments.guardian)."""

    resource: str                 # the controller it watches, set by spawn

    def __init__(self, proc):
        self.proc = proc

    @classmethod
    def start(cls, station, resource, plan, out: Path, sims, held) -> "Guardian":
        g = cls.spawn(station, resource, plan, out, sims, held)
        g.open()
        g.wait_ready()
        return g

    @classmethod
    def spawn(cls, station, resource, plan, out: Path, sims, held) -> "Guardian":
        """Start the process; it opens its connection while the run gets on (wait_ready)."""
        framing = "tcp" if station.is_simulated_table else station.table.framing
        cfg = {"resource": resource, "framing": framing,
               "tcp_length_byteorder": station.table.tcp_length_byteorder,
               "axes": {a: lim.model_dump() for a, lim in station.axis_configs().items()},
               "safe_stop_lines": list(plan.safe_stop_acl), "run_pid": os.getpid(),
               "sessions_dir": str(out)}
        fds = [lock.fd for lock in held]
        if sims is not None and sims.stdin_fd is not None:
            fds.append(sims.stdin_fd)             # the simulators live as long as we both do
        proc = subprocess.Popen([sys.executable, "-m", "labkit.instruments.guardian", "--json",
                                 json.dumps(cfg)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                text=True, start_new_session=True, pass_fds=fds)
        g = cls(proc)
        g.resource = resource
        return g

    def open(self) -> None:
        """The run will use the table: the guardian connects to it (wait_ready says it did)."""
        self._say("open")

    def wait_ready(self) -> None:
        line = self.proc.stdout.readline()
        try:
            hello = json.loads(line)
        except ValueError:
            hello = {"ready": False, "error": line.strip() or "no answer"}
        if not hello.get("ready"):
            self.proc.kill()
            raise TableError(f"{self.resource}: the guardian could not open its own connection "
                             f"to the controller ({hello.get('error')}); not starting (station "
                             f"table.guardian: none runs without one)")

    def tell_session(self, path) -> None:
        self._say(f"session {path}")

    def _say(self, line: str) -> None:
        try:
            self.proc.stdin.write(line + "\n")
            self.proc.stdin.flush()
        except OSError:
            pass

    def dismiss(self) -> None:
        """The run ended with the table safe: the guardian leaves without acting."""
        self._say("bye")
        self.release()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()

    def release(self) -> None:
        try:
            self.proc.stdin.close()
        except OSError:
            pass


def _create_session(opts, station, prep, ident, table_idn, sims, seed, clock, guardian,
                    unit_note):
    from labkit.session.writer import SessionWriter

    plan = prep.plan
    start = datetime.now(timezone.utc)
    t0_s = clock.now()
    meta = {
        **run_metadata(opts, station, prep, sims, seed, clock, unit_note),
        "sim_table_log": sims.table_log_path if sims is not None else None,
        "table_resource": station.table.resource,
        "guardian": guardian is not None,
        # Session time 0 on the run's clock (the simulators' command log is stamped with it),
        # and a wall clock's origin on the host's monotonic clock, to place outside events.
        "clock_t0_s": t0_s,
        "clock_t0_mono_s": getattr(clock, "t0_mono_s", None),
    }
    writer = SessionWriter.create(prep.out, start_utc=start, procedure_name=plan.name,
                                  imu_serial=ident.serial, mounting_id=opts.mounting,
                                  metadata=meta, procedure_text=plan.procedure_text,
                                  station_yaml=station.snapshot_yaml(), clock=clock)
    writer.set_identity(ident.serial, ident.firmware, table_idn)
    _reserve_sidecar(writer.path)
    return writer, t0_s


def run_metadata(opts, station, prep, sims, seed, clock, unit_note) -> dict:
    """What every run's session says of itself: software, operator, mounting, simulation,
    procedure and IMU; table and field runs add their own."""
    plan = prep.plan
    simulated = sims is not None
    return {
        "labkit_version": __version__,
        "operator": opts.operator or _user(),
        "mounting_id": opts.mounting,
        "simulated": simulated,
        "sim_clock": ("virtual" if clock.virtual else f"x{clock.speed:g} wall") if simulated else None,
        "sim_seed": seed if simulated else None,
        "sim_truth": sims.truth if simulated else None,
        "procedure_path": str(prep.procedure.path),
        "procedure_source": prep.procedure.source,
        "procedure_sha256": prep.procedure.sha256,
        "procedure_name": plan.name,
        "imu_mode": plan.imu_mode,
        "nominal_rate_hz": plan.imu_rate_hz,
        "imu_port": station.imu.port,
        "imu_units": unit_note,
    }


def _user() -> str:
    try:
        return getpass.getuser()
    except Exception:  # noqa: BLE001 - no login name in some containers
        return "unknown"


def quality_summary(engine) -> dict:
    imu = engine.imu
    st = imu.stats
    t = engine.recorder.timing
    records = [s for s in engine.segments if s.kind != "warmup"]
    recorded = sum(s.n_samples for s in records)
    expected = sum(s.expected_samples for s in records)
    missing = sum(s.missing_samples for s in records)
    return {"good_packets": st.good_packets, "bad_packets": st.bad_packets,
            "skipped_bytes": st.skipped_bytes, "samples": engine.recorder.n_samples,
            "recorded_in_segments": recorded, "expected_in_segments": round(expected),
            "loss_fraction": (missing / expected if expected else None),
            **{f"timing_{k}": v for k, v in t.to_dict().items() if k != "samples"},
            "telemetry_rows": engine.poller.n, "memory": engine.recorder.memory.to_dict()}


def _finish(writer, engine, end, simulated, prep, sims) -> RunResult:
    from labkit.session.layout import sidecar_path

    stop = end.safe_stop
    q = quality_summary(engine)
    result = RunResult(writer.path, end.status.value, end.reason, simulated,
                       table_safe=stop.confirmed if stop is not None else None,
                       table_state=stop.summary() if stop is not None else "never commanded",
                       found_live=end.found_live, quality=q, procedure=prep.procedure)
    extra = {"safe_stop": ({"confirmed": stop.confirmed, "summary": stop.summary(),
                            "attempts": stop.attempts,
                            "states": {a: {"mode": s.mode, "interlock": s.interlock}
                                       for a, s in stop.states.items()}}
                           if stop is not None else None),
             "found_live": end.found_live, "data_quality": q}
    if engine.write_failed_at_s is not None:
        extra["write_failed_at_s"] = engine.write_failed_at_s     # session time
    close_error = None
    try:
        if engine.clock_model is not None:
            writer.set_clock_model(engine.clock_model)
        writer.close(end.status.value, end.reason, end.traceback, extra=extra)
    except Exception as e:  # a full disk surfaces here: keep the end record beside the file
        close_error = e
    failed = engine.write_error or close_error
    if failed is None:
        _drop_reserve(writer.path)
        return result
    # HDF5's state after a failed write can crash the interpreter's teardown (cli.entry).
    result.hdf5_write_failed = True
    why = _strip_session_path(failed, writer.path)
    on_disk = writer.flushed
    result.error = (f"{why}; the run ended '{end.status.value}' with the table "
                    f"{'safe' if result.table_safe else 'NOT confirmed safe'}; the file holds the "
                    f"{on_disk.get('imu', 0)} IMU samples and {on_disk.get('telemetry', 0)} "
                    f"telemetry rows written before"
                    + ("" if close_error is None else
                       f"; its end record is beside it ({sidecar_path(writer.path, 'end')}); "
                       f"`labkit repair` makes it readable if the disk cut it short"))
    if close_error is None:
        _drop_reserve(writer.path)
        return result
    _write_sidecar(sidecar_path(writer.path, "end"), {
        "summary": f"{end.status.value}: {end.reason}", "status": end.status.value,
        "reason": end.reason, "error": why, "rows_on_disk": on_disk, **extra})
    return result


def _strip_session_path(err: Exception, path) -> str:
    text = " ".join(str(err).split())
    head = f"{path}: "
    return text[len(head):] if text.startswith(head) else text


# The end record beside a session is written when the session itself can no longer be: on a
# full disk. Its bytes are set aside when the session is created, so it needs no new space.
RESERVE_BYTES = 16384


def _reserve_path(session: Path) -> Path:
    from labkit.session.layout import sidecar_path

    p = sidecar_path(session, "end")
    return p.with_name(p.name + ".reserve")


def _reserve_sidecar(session: Path) -> None:
    p = _reserve_path(session)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        with open(p, "wb") as f:
            f.write(b" " * RESERVE_BYTES)
            f.flush()
            os.fsync(f.fileno())
    except OSError:
        pass                       # without it, the end record beside the file is best effort


def _drop_reserve(session: Path) -> None:
    try:
        _reserve_path(session).unlink()
    except OSError:
        pass


def _write_sidecar(path: Path, doc: dict) -> None:
    """Into the bytes reserved for it (a full disk has no new ones), then under its name."""
    from labkit.core.jsonconv import to_jsonable

    data = (json.dumps(to_jsonable(doc), indent=1) + "\n").encode("utf-8")
    reserve = path.with_name(path.name + ".reserve")
    try:
        if reserve.is_file() and len(data) <= reserve.stat().st_size:
            with open(reserve, "r+b") as f:
                f.write(data)
                f.truncate(len(data))
            os.replace(reserve, path)
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    except OSError:
        try:
            path.unlink(missing_ok=True)    # not a half-written record
        except OSError:
            pass


def _calibrate(path, ui):
    from labkit.calib.full_run import calibrate_with_model

    try:
        cal = calibrate_with_model(path, store=True)
        return cal.result, None, cal.full_model
    except LabkitError as e:
        return None, str(e), None


def _compensate(path, station, serial):
    """Compensated samples beside the raw ones when the station names the unit's model."""
    from labkit.calib.unit_model import compensate_session, unit_model

    try:
        ref = unit_model(station, serial)
        return (compensate_session(path, ref), None) if ref is not None else (None, None)
    except LabkitError as e:
        return None, str(e)
