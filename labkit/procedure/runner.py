"""`labkit run`: from a procedure to a closed session, with the table safe at the end, read back.

One use case for table runs and field runs (`table: none`: the IMU and a GPS receiver in a car).
Order, so that a refusal costs nothing and nothing is ever left moving:
1. everything that can be checked without an instrument (station, plan, disk, options);
2. simulators (if any), then the instrument locks, before the first byte;
3. the IMU identified (a wrong serial is refused before the table is even opened);
4. the table opened and identified, the guardian started with a connection of its own (table
   runs); the GPS receiver opened and identified (field runs);
5. the session created, the engine run under signal handlers (SIGINT, SIGTERM, SIGHUP, SIGQUIT);
6. the session closed with the end status, the safe stop's read-back and the data quality, then
   the guardian dismissed, the locks released, and the record calibrated.

Everything a run opens is entered into one ExitStack as it is opened, so every exit path
releases it in the reverse order: the engine's safe stop first, the session's end record next,
then the drivers, the guardian, the locks, the clock and the simulators.
"""
from __future__ import annotations

import contextlib
import secrets

from labkit.core.errors import LabkitError
from labkit.core.status import EndStatus
from labkit.procedure import bench as B
from labkit.procedure.options import RunOptions, RunResult, parse_sim_faults  # noqa: F401
from labkit.procedure.prepare import Prepared, prepare
from labkit.procedure.signals import RunRefused, SignalGuard  # noqa: F401

# Table telemetry: at least the 10 Hz a session promises. In virtual time it is exact; on wall
# clocks a little margin covers a busy host.
TELEMETRY_HZ_VIRTUAL = 10.0
# In virtual time every telemetry read is a lockstep round of every process, so while a static
# segment holds the table still it is read once a second: a fault there is seen within 1 s of
# simulated time (the controller opens the faulted axis itself at once). On wall clocks reads
# cost nothing and the rate stays TELEMETRY_HZ_WALL throughout.
TELEMETRY_HOLD_HZ_VIRTUAL = 1.0
TELEMETRY_HZ_WALL = 12.5


def run(opts: RunOptions, ui) -> RunResult:
    with SignalGuard(ui) as guard:
        prep = prepare(opts)
        return _Run(opts, ui, guard, prep).execute()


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
        self.writer = self.engine = None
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
        if not prep.field and station.table.guardian != "none":
            from labkit.procedure.guardian_link import Guardian
            # Its start-up overlaps the instruments' identification; it is waited for below,
            # before anything is commanded.
            bench.guardian = Guardian.spawn(station, bench.table_resource, prep.plan, prep.out,
                                            bench.sims, bench.held)
            stack.callback(self._leave_guardian)
        spared = "not recording" if prep.field else "nothing was sent to the table"
        bench.imu, bench.imu_ident, bench.unit_note = B.identified_imu(
            station, bench.imu_port, bench.clock, spared)
        stack.callback(_quiet, bench.imu.close)
        if prep.field:
            bench.gps = B.open_gps(station, bench.gps_port, bench.clock)
            stack.callback(_quiet, bench.gps.close)
            bench.gps_ident = bench.gps.identify()
        else:
            if bench.guardian is not None:
                bench.guardian.open()
            bench.table = B.open_table(station, bench.table_resource, bench.clock)
            stack.callback(_quiet, bench.table.close)
            bench.table_idn = bench.table.identify()
        guard.check()
        if bench.guardian is not None:
            bench.guardian.wait_ready()

    def _start_simulators(self, stack) -> None:
        from labkit.sim.serve import spawn_subprocess

        log_dir = self.prep.out / ".labkit"
        log_dir.mkdir(exist_ok=True)
        booting = spawn_subprocess(B.sim_config(self.prep, self.opts, self.seed, log_dir))
        B.preload(self.prep.field)              # while the simulators start
        self.bench.sims = booting.wait_ready()
        stack.callback(self.bench.sims.stop)

    # -- the record -----------------------------------------------------------------------------
    def _record(self, stack) -> None:
        from labkit.procedure.run_session import create_session, finish

        prep, bench, guard = self.prep, self.bench, self.guard
        self.writer, t0_s = create_session(self.opts, prep, bench, self.seed, bench.clock)
        stack.callback(self._close_unfinished_session)
        if bench.guardian is not None:
            bench.guardian.tell_session(self.writer.path)
        engine = self.engine = self._make_engine(t0_s)
        stack.callback(self._shut_down_engine)
        guard.engine = engine
        self.ui.attach(bench.clock, t0_s)
        self._note_start(engine, t0_s)
        if guard.pending is not None:
            engine.request_stop(guard.pending[0], immediate=True)
        with self.ui.live():
            end = engine.run()
        self.result = finish(self.writer, engine, end, prep)
        if bench.guardian is not None and self.result.table_safe:
            bench.guardian.dismiss()
            bench.guardian = None

    def _make_engine(self, t0_s: float):
        prep, bench, clock = self.prep, self.bench, self.bench.clock
        if prep.field:
            from labkit.procedure.field import FieldEngine
            return FieldEngine(prep.plan, bench.imu, bench.gps, self.writer, clock, t0_s=t0_s,
                               ui=self.ui, line_rate_bps=None if bench.sims is not None
                               else prep.station.gps.baudrate)
        from labkit.procedure.engine import Engine
        return Engine(prep.plan, bench.imu, bench.table, self.writer, clock, t0_s=t0_s, ui=self.ui,
                      telemetry_hz=TELEMETRY_HZ_VIRTUAL if clock.virtual else TELEMETRY_HZ_WALL,
                      telemetry_hold_hz=TELEMETRY_HOLD_HZ_VIRTUAL if clock.virtual else None)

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

    # -- after the instruments are closed -------------------------------------------------------
    def _after(self) -> None:
        res, bench = self.result, self.bench
        if res.path is not None and bench.imu_ident is not None and not res.hdf5_write_failed:
            res.compensation, res.compensation_error = _compensate(res.path, self.prep.station,
                                                                   bench.imu_ident.serial)
        if (self.opts.calibrate and not self.prep.field and res.status == EndStatus.COMPLETED
                and res.table_safe and res.path is not None and not res.error):
            res.calibration, res.calibration_error, res.full_model = _calibrate(res.path)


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


def _calibrate(path):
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
