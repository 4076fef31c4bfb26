"""`labkit run`: from a procedure to a closed session, with the table safe at the end, read back.

One use case for table runs and field runs (`table: none`: the IMU and a GPS receiver in a car).
Order, so that a refusal costs nothing and nothing is ever left moving:
1. everything that can be checked without an instrument (station, plan, disk, options);
2. simulators (if any), then the instrument locks, before the first byte;
3. the IMU identified (a wrong serial is refused before the table is even opened);
4. the table opened and identified, the guardian started with a connection of its own (table
   runs); the GPS receiver opened and identified (field runs);
5. the session created, the engine run under signal handlers (SIGINT, SIGTERM, SIGHUP, SIGQUIT);
6. the end said at once (status, the safe stop's read-back, data quality) and the session closed
   with it, then the guardian dismissed, the locks released, and the record calibrated, its
   result judged against the station's pass limits.

Everything a run opens is entered into one ExitStack as it is opened, so every exit path
releases it in the reverse order: the engine's safe stop first, the session's end record next,
then the drivers, the guardian, the locks, the clock and the simulators.
"""
from __future__ import annotations

import contextlib
import secrets
from typing import Any

from labkit.core.errors import LabkitError
from labkit.core.status import EXIT_TABLE_UNSAFE, EndStatus
from labkit.procedure import bench as B
from labkit.procedure.options import RunOptions, RunResult, parse_sim_faults  # noqa: F401
from labkit.procedure.prepare import Prepared, load_run_station, prepare
from labkit.procedure.signals import RunRefused, SignalGuard  # noqa: F401

# Table telemetry: at least the 10 Hz a session promises. In virtual time it is exact; on wall
# clocks a little margin covers a busy host.
TELEMETRY_HZ_VIRTUAL = 10.0
# In virtual time every telemetry read is a lockstep round of every process, so while a static
# segment holds the table still it is read twice a second, on the grid the guardian's own reads
# and the heartbeats share: a fault there is seen within 0.5 s of simulated time (the controller
# opens the faulted axis itself at once). On wall clocks reads cost nothing and the rate stays
# TELEMETRY_HZ_WALL throughout.
TELEMETRY_HOLD_HZ_VIRTUAL = 2.0
TELEMETRY_HZ_WALL = 12.5


def telemetry_rates(clock) -> tuple[float, float | None]:
    """(while the table may move, while a static segment holds it: None, the same) in Hz of
    the clock's time."""
    if clock.virtual:
        return TELEMETRY_HZ_VIRTUAL, TELEMETRY_HOLD_HZ_VIRTUAL
    return TELEMETRY_HZ_WALL, None


def run(opts: RunOptions, ui) -> RunResult:
    with SignalGuard(ui) as guard:
        station = load_run_station(opts)
        try:
            prep = prepare(opts, station)
        except LabkitError as e:
            if _look_after_refusal(station, ui):
                e.exit_code = EXIT_TABLE_UNSAFE   # type: ignore[attr-defined]
            raise
        return _Run(opts, ui, guard, prep).execute()


def _look_after_refusal(station, ui) -> bool:
    """A run refused before it opened anything still looks at a real table: a live one nobody
    owns (left by a run that died with its guardian) is made safe and said first. True: such
    a table could not be made safe."""
    from labkit.core.errors import TableError
    from labkit.procedure.table_look import look_at_station_table

    if station.is_simulated_table:
        return False                        # the run's own simulator: nothing left from before
    try:
        found = look_at_station_table(station, station.table.resource, "run (refused)",
                                      stop=True)
    except (TableError, LabkitError):
        return False                        # not reachable: the refusal is all there is to say
    line = found.first_line()
    if line:
        ui.notice(line, "bold red")
    return found.live_unowned and not (found.look.stop and found.look.stop.confirmed)


def _quiet(fn) -> None:
    try:
        fn()
    except Exception:
        pass


class _Run:
    def __init__(self, opts: RunOptions, ui, guard: SignalGuard, prep: Prepared):
        self.opts, self.ui, self.guard, self.prep = opts, ui, guard, prep
        self.seed = opts.seed if opts.seed is not None else secrets.randbits(31)
        self.bench = B.RunBench()
        self.writer: Any = None
        self.engine: Any = None
        self.result = RunResult(None, EndStatus.FAILED.value, "did not start", prep.simulated,
                                procedure=prep.procedure, no_table=prep.field)

    def execute(self) -> RunResult:
        with contextlib.ExitStack() as stack:
            try:
                self._open(stack)
                self._record(stack)
            except LabkitError as e:
                if self.engine is None:
                    raise                         # nothing was commanded: a plain refusal
                self.result.error = str(e)
        self.ui.end_part(self.result)             # an end not said yet (an error on the way out)
        self._after()
        return self.result

    # -- opening, in order ----------------------------------------------------------------------
    def _open(self, stack) -> None:
        prep, bench, guard = self.prep, self.bench, self.guard
        station = prep.station
        guard.check()
        if prep.simulated:
            self._start_simulators(stack)
        bench.clock = bench.sims.make_clock() if bench.sims is not None else _real_clock()
        if hasattr(bench.clock, "close"):
            stack.callback(_quiet, bench.clock.close)
        B.addresses(bench, prep)
        self.ui.banner(station, prep, bench.sims)
        B.take_locks(bench, prep, stack)
        guard.check()
        if prep.field:
            self._open_field(stack)
        else:
            self._open_table_run(stack)
        guard.check()

    def _open_field(self, stack) -> None:
        prep, bench = self.prep, self.bench
        bench.imu, bench.imu_ident, bench.unit_note = B.identified_imu(
            prep.station, bench.imu_port, bench.clock, "not recording")
        stack.callback(_quiet, bench.imu.close)
        bench.gps = B.open_gps(prep.station, bench.gps_port, bench.clock)
        stack.callback(_quiet, bench.gps.close)
        bench.gps_ident = bench.gps.identify()

    def _open_table_run(self, stack) -> None:
        """The table first, looked at before anything is sent (a live one with no owner is made
        safe, even if the run then refuses for another reason), then the IMU, then the
        guardian's own connection, and this run's link proved to have survived it."""
        from labkit.procedure.table_look import look

        prep, bench = self.prep, self.bench
        station = prep.station
        if station.table.guardian != "none":
            from labkit.procedure.guardian_link import Guardian
            # Its start-up overlaps the instruments' identification; it is waited for below,
            # before anything is commanded.
            bench.guardian = Guardian.spawn(station, bench.table_resource, prep.plan, prep.out,
                                            bench.sims, bench.held, bench.clock)
            stack.callback(self._leave_guardian)
        bench.table = B.open_table(station, bench.table_resource, bench.clock)
        bench.table.on_link_event = lambda text, level: None   # the refusal will say it
        stack.callback(_quiet, bench.table.close)
        bench.table_idn = bench.table.identify()
        lock = B.take_identity_lock(bench, prep, stack)
        if bench.guardian is not None and lock is not None:
            bench.guardian.hand_lock(lock)
        bench.found = look(bench.table)
        spared = "nothing was sent to the table but queries"
        if bench.found.is_live:
            self._make_found_table_safe()
            spared = (f"the table, found live with no owner ({bench.found.summary()}), was "
                      "brought to its safe state first")
        bench.imu, bench.imu_ident, bench.unit_note = B.identified_imu(
            station, bench.imu_port, bench.clock, spared)
        stack.callback(_quiet, bench.imu.close)
        if bench.guardian is not None:
            bench.guardian.open()
            bench.guardian.wait_ready()
            B.prove_link_survived(bench)

    def _make_found_table_safe(self) -> None:
        """A live table nobody living owns (we hold its locks): safe before anything else."""
        from labkit.core.errors import TableError
        from labkit.procedure.table_look import make_safe, record

        bench = self.bench
        make_safe(bench.table, self.prep.plan.safe_stop_acl, bench.found, clock=bench.clock)
        record("found live, no owner", bench.found, "run", procedure=self.prep.plan.name)
        if not bench.found.stop.confirmed:
            self.result.table_safe = False
            raise TableError(f"found the table live ({bench.found.summary()}) and could not "
                             f"make it safe: {bench.found.stop.summary()}")

    def _start_simulators(self, stack) -> None:
        from labkit.sim.serve import spawn_subprocess

        log_dir = self.prep.out / ".labkit"
        log_dir.mkdir(exist_ok=True)
        booting = spawn_subprocess(B.sim_config(self.prep, self.opts, self.seed, log_dir))
        B.preload(self.prep.field, self.prep.speed is None)   # while the simulators start
        self.bench.sims = booting.wait_ready()
        stack.callback(self._leave_simulators)

    # -- the record -----------------------------------------------------------------------------
    def _record(self, stack) -> None:
        from labkit.procedure.run_session import create_session, finish

        prep, bench, guard = self.prep, self.bench, self.guard
        self.writer, t0_s = create_session(self.opts, prep, bench, self.seed, bench.clock)
        stack.callback(self._close_unfinished_session)
        self.ui.spill_to(self.writer.add_event)   # what the console cannot show goes there
        if bench.guardian is not None:
            bench.guardian.tell_session(self.writer.path)
        engine = self.engine = self._make_engine(t0_s)
        stack.callback(self._shut_down_engine)
        guard.engine = engine
        self.ui.attach(bench.clock, t0_s)
        self._note_start(engine, t0_s)
        if guard.pending is not None:
            engine.request_stop(guard.pending[0], immediate=True)
        g = bench.guardian
        if g is not None:
            # Heartbeats both ways from here on; each telemetry read goes to it too.
            engine.guardian = g
            g.on_problem = engine.wake.set
            g.on_warning = engine.event
            engine.poller.on_read = g.forward
            g.start(bench.clock)
        with self.ui.live():
            end = engine.run()
        self.result = finish(self.writer, engine, end, prep, show=self.ui.end_part)
        if g is not None and self.result.table_safe:
            g.dismiss()
            bench.guardian = None

    def _make_engine(self, t0_s: float):
        prep, bench, clock = self.prep, self.bench, self.bench.clock
        if prep.field:
            from labkit.procedure.field import FieldEngine
            return FieldEngine(prep.plan, bench.imu, bench.gps, self.writer, clock, t0_s=t0_s,
                               ui=self.ui)
        from labkit.procedure.engine import Engine
        hz, hold_hz = telemetry_rates(clock)
        engine = Engine(prep.plan, bench.imu, bench.table, self.writer, clock, t0_s=t0_s,
                        ui=self.ui, telemetry_hz=hz, telemetry_hold_hz=hold_hz)
        engine.found_before = bench.found
        return engine

    def _note_start(self, engine, t0_s: float) -> None:
        prep, bench = self.prep, self.bench
        if not prep.field and bench.guardian is None:
            engine.event("no guardian (station table.guardian: none): a killed run leaves the "
                         "table as it is", "warning")
        note = bench.unit_note
        if note:
            engine.event(note, "warning" if "default" in note else "info")
        if prep.scenario is not None:
            _note_drive(engine, prep.scenario, bench.sims, t0_s)

    # -- the ExitStack's callbacks (run in reverse order of entry) ------------------------------
    def _shut_down_engine(self) -> None:
        """An error before the engine's own end: the table first (never raises)."""
        engine = self.engine
        if engine is not None and not engine.shut_down:
            rep = engine.shutdown()
            if engine.has_table:
                self.result.table_safe = rep.confirmed if rep is not None else None

    def _close_unfinished_session(self) -> None:
        from labkit.procedure.run_session import drop_reserve

        w = self.writer
        if w is not None and not w.closed:
            _quiet(lambda: w.close("failed", self.result.error or
                                   "labkit stopped before the run ended"))
            if w.error is None:
                drop_reserve(w.path)

    def _leave_guardian(self) -> None:
        g = self.bench.guardian
        if g is None:
            return
        if self.result.table_safe or self.engine is None:   # refused before any command
            g.dismiss()
        else:
            g.release()                   # stays, and stops the table once we are gone
            self._guardian_stays = True

    def _leave_simulators(self) -> None:
        sims = self.bench.sims
        if getattr(self, "_guardian_stays", False):
            sims.release()                # the guardian's still at work on their table
        else:
            sims.stop()

    # -- after the instruments are closed -------------------------------------------------------
    def _after(self) -> None:
        res, bench = self.result, self.bench
        if res.path is not None and bench.imu_ident is not None and not res.hdf5_write_failed:
            res.compensation, res.compensation_error = _compensate(res.path, self.prep.station,
                                                                   bench.imu_ident.serial)
        if (self.opts.calibrate and not self.prep.field and res.status == EndStatus.COMPLETED
                and res.table_safe and res.path is not None and not res.error):
            serial = bench.imu_ident.serial if bench.imu_ident is not None else None
            res.pass_limits, res.limits_source = pass_limits(self.prep.station, serial)
            with self.ui.calibrating(res) as progress:
                res.calibration, res.calibration_error, res.full_model = _calibrate(res.path,
                                                                                    progress)


def _real_clock():
    from labkit.core.clock import RealClock

    return RealClock()


def _note_drive(engine, scenario, sims, t0_s: float) -> None:
    from labkit.procedure.plan import START_ALLOWANCE_S

    drive = sims.truth["drive"]
    parked = drive["parked_at_start_s"]
    engine.event(f"simulated drive {scenario.name!r}: the session starts {t0_s:.3f} s into it; "
                 f"the car moves off at session time {parked - t0_s:.3f} s, the drive ends at "
                 f"{drive['duration_s'] - t0_s:.3f} s")
    if t0_s > START_ALLOWANCE_S:
        engine.event(f"the run took {t0_s:.1f} s to start, more than the {START_ALLOWANCE_S:g} s "
                     "allowed for: the parked record holds the first moments of the drive",
                     "warning")


def _calibrate(path, progress=None):
    """(result, None, full model) or (None, why it failed, None): a failed calibration is the
    run's last error line and exit status, never a traceback after a run that went well.
    procedure sits below labkit.flows: the session is opened here, once, and calibrated by the
    pure calib API (labkit.calib.full_run.calibrate_opened), what is new stored in it."""
    from labkit.calib.full_run import calibrate_opened
    from labkit.calib.run import LONG_RECORD_SAMPLES, stored
    from labkit.session.store import SessionStore

    try:
        cal = calibrate_opened(SessionStore.open(path, lazy_above=LONG_RECORD_SAMPLES),
                               progress=progress)
        entries = cal.to_store(path)
        if entries:
            stored(lambda: SessionStore.add_results(path, entries))
        return cal.result, None, cal.full_model
    except LabkitError as e:
        return None, _strip_session(str(e), path), None
    except Exception as e:  # noqa: BLE001 - a defect in the calibration: said, the session kept
        return None, f"internal error: {type(e).__name__}: {e}", None


def _strip_session(text: str, path) -> str:
    head = f"{path}: "
    return text[len(head):] if text.startswith(head) else text


def pass_limits(station, serial) -> tuple:
    """The station's pass limits for this unit, and whose they are, in words."""
    imu = station.imu
    if serial is not None and serial in imu.pass_limits:
        return imu.pass_limits[serial], f"the station's pass limits for SN {serial}"
    if "pass_limits" in imu.model_fields_set:
        return station.pass_limits(serial), "the station's default pass limits"
    return station.pass_limits(serial), "the data sheet's bias bounds, the station names none"


def _compensate(path, station, serial):
    """Compensated samples beside the raw ones when the station names the unit's model."""
    from labkit.calib.unit_model import compensated, unit_model
    from labkit.session.compensated import add_compensated
    from labkit.session.store import SessionStore

    try:
        ref = unit_model(station, serial)
        if ref is None:
            return None, None
        out, prov = compensated(SessionStore.open(path, results=False), ref)
        add_compensated(path, out.rate_dps, out.accel_mps2, prov)
        return prov, None
    except LabkitError as e:
        return None, str(e)
