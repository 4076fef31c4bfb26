"""The engine of a field procedure (`table: none`): the IMU and the GPS receiver in a vehicle.

The table engine with the table taken out: no start-up or safe-stop lines, no telemetry, no
found-live check; a `gps` step configures the receiver and records its stream into the
session's gps/ group (`GpsAcquisition`). A receiver that goes silent is an event and, by the
step's choice (default), an abort with the data kept. The end is the table engine's: the IMU
stream stopped and drained, the recorder closed; then the GPS stream stopped, its quality and
the receiver-to-session time alignment stored.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from labkit.core.errors import GpsError, LinkLost
from labkit.procedure.telemetry import TablePoller
from labkit.procedure.engine import Engine
from labkit.procedure.steps import GpsStep, RecordStep

if TYPE_CHECKING:
    from labkit.instruments.protocols import Gps, Imu
    from labkit.procedure.plan import Plan
    from labkit.session.gps_align import GpsAlignment


class NoTelemetry:
    """Stands where the table telemetry poller is: nothing to read, no fault ever."""

    fault = None
    error = None
    write_error = None
    n = 0
    latest = None
    expect = None
    on_read = None

    def __init__(self) -> None:
        self.servoed: set[str] = set()

    def watch(self, expect) -> None:
        pass

    def start(self) -> None:
        pass

    def hold(self, holding: bool) -> None:
        pass

    def halt(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def fit_segment(self, t_start_s, t_end_s):
        return None


class GpsAcquisition:
    """Callable handed to the GPS driver's stream: every piece of the stream into gps/raw with
    its host receive time, every epoch into gps/fix (session time = clock time - t0_s).

    At 2 Hz a chunk is a line or two: written from the reader's thread directly (the writer
    buffers; its flushes run on their own thread)."""

    def __init__(self, writer, t0_s: float):
        self.writer, self.t0_s = writer, t0_s
        self.lines = 0
        self.epochs = 0
        self.error: BaseException | None = None

    def __call__(self, chunk) -> None:
        w, t = self.writer, chunk.t_s - self.t0_s
        for ln in chunk.lines:
            w.append_gps_raw(ln.raw, t, ln.status)
            self.lines += 1
        for e in chunk.epochs:
            # the driver numbers lines from its stream's start, which is gps/raw's first row
            w.append_gps_fix(e.fix, e.t_rx_s - self.t0_s, e.first_line_index)
            self.epochs += 1
        w.maybe_flush()


class FieldEngine(Engine):
    def __init__(self, plan: Plan, imu: Imu, gps: Gps | None, writer, clock, *, t0_s: float, ui=None,
                 line_rate_bps: float | None = None):
        super().__init__(plan, imu, None, writer, clock, t0_s=t0_s, ui=ui)
        # No table: the telemetry poller's clock participant must not hold virtual time.
        if isinstance(self.poller, TablePoller):
            self.poller._part.close()
        self.poller = NoTelemetry()
        self.gps = gps
        self.gps_recorder: GpsAcquisition | None = None
        self.gps_streaming = False
        self.gps_step: GpsStep | None = None
        self.gps_alignment: GpsAlignment | None = None
        self.gps_lost_noted = False
        self.line_rate_bps = line_rate_bps
        self._handlers[GpsStep] = self._gps

    # -- the table's parts, absent --------------------------------------------------------------
    def _start(self) -> str | None:
        return None                       # nothing to find live, no line to send

    def _watch(self) -> None:
        super()._watch()
        err = self.gps.error if self.gps is not None else None
        if err is not None and self.gps_streaming:
            if not self.gps_lost_noted:
                self.gps_lost_noted = True
                what = "lost" if isinstance(err, LinkLost) else "failed"
                self.event(f"GPS link {what}: {err}", "error")
            if self.gps_step is not None and self.gps_step.on_link_loss == "abort":
                if isinstance(err, LinkLost):
                    raise LinkLost(f"GPS link lost: {err}")
                raise GpsError(f"recording the GPS stream failed: {type(err).__name__}: {err}")

    def shutdown(self):
        if self.shut_down:
            return None
        self.shut_down = True
        try:
            self.imu.stop_stream()
        except Exception as e:
            self._note("warning", f"IMU stop: {e}")
        self.streaming = False
        self.clock_model = self.recorder.close()
        self._stop_gps()
        return None

    def _stop_gps(self) -> None:
        if self.gps is None or not self.gps_streaming:
            return
        try:
            self.gps.stop_stream()
        except Exception as e:
            self._note("warning", f"GPS stop: {e}")
        self.gps_streaming = False
        try:
            st = self.gps.stats
            self.writer.set_gps_quality(st.good_lines, st.bad_lines, st.skipped_bytes, st.fixes,
                                        st.no_fix)
            # the station's gps.line_delay as the driver resolved it for its port, unless the
            # caller gave a line rate
            delay = None if self.line_rate_bps else getattr(self.gps, "line_delay", None)
            self.gps_alignment = align = self.writer.fit_gps_alignment(self.line_rate_bps,
                                                                       line_delay=delay)
            self._note("info", f"GPS: {st.fixes} epochs with a fix, {st.no_fix} without, "
                               f"{st.bad_lines} bad lines; {align.summary()}")
        except Exception as e:  # a failing session write: the end record says so
            self._note("error", f"GPS record: {e}")

    # -- steps ------------------------------------------------------------------------------------
    def _gps(self, step: GpsStep) -> None:
        if self.gps is None:
            raise GpsError("a gps step needs a GPS receiver and none is open")
        self.gps_step = step
        self.gps.configure(step.period_s, list(step.messages))
        self.gps_recorder = GpsAcquisition(self.writer, self.t0_s)
        self.gps.start_stream(self.gps_recorder, on_error=lambda e: self.wake.set())
        self.gps_streaming = True
        self.event(f"GPS streaming: {' '.join(step.messages)} every {step.period_s:g} s")

    def _record(self, step: RecordStep) -> None:
        self._segment(step, step.label, step.segment_kind or "drive", step.duration_s,
                      step.reference)

    def extra_quality(self) -> dict:
        if self.gps is None or self.gps_recorder is None:
            return {}
        st = self.gps.stats
        a = self.gps_alignment
        return {"gps_lines": self.gps_recorder.lines, "gps_good_lines": st.good_lines,
                "gps_bad_lines": st.bad_lines, "gps_fixes": st.fixes, "gps_no_fix": st.no_fix,
                "gps_alignment": a.to_dict() if a is not None else None,
                "gps_link": ("lost" if isinstance(self.gps.error, LinkLost)
                             else "failed" if self.gps.error is not None else "ok")}
