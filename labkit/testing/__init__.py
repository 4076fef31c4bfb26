"""Test doubles shared by every labkit test (and usable by a lab's own): scripted instruments at
the edges labkit does not own, the serial port and the VISA resource.

A driver test is a list of exchanges, (bytes the driver must send, bytes the instrument then
replies), as PyMeasure's `expected_protocol` does it:

    script = ProtocolScript([(b"S", b"\\xff\\x00\\xa1\\xb2\\xc3\\x16"), (b"v", VERSION_REPLY)])
    imu = Imu400("script", serial_factory=script.serial_factory)
    ...
    script.assert_done()

A write that is not the next expected one fails at once, naming both. Reads never wait on the
wall clock for bytes that cannot come: an empty read returns at once (serial) or raises the VISA
timeout (VISA), so a missing reply fails fast instead of hanging.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Iterable, Mapping, Sequence

from labkit.instruments import acl_commands as acl

if TYPE_CHECKING:
    from labkit.core.axes import AxisLimits
    from labkit.instruments.acutrol import Acl3000

__all__ = ["Exchange", "ProtocolScript", "ScriptedSerial", "ScriptedResourceManager", "StepClock",
           "tcp_reply", "ok_reply", "TableMoves", "VirtualLab", "SimulatedBench"]


@dataclass(frozen=True)
class Exchange:
    """One step of a conversation: `sent` the driver must write (None: nothing, the reply comes
    unasked, e.g. a streaming unit), then `reply` becomes readable."""

    sent: bytes | None
    reply: bytes = b""


def _as_exchange(item) -> Exchange:
    if isinstance(item, Exchange):
        return item
    sent, reply = item
    return Exchange(None if sent is None else bytes(sent), bytes(reply or b""))


def tcp_reply(text: str | bytes, code: int = 0, byteorder: str = "little") -> bytes:
    """ACL3000 TCP framing: error code and text length as two 32-bit words, then the text."""
    body = text.encode("ascii") if isinstance(text, str) else bytes(text)
    return (code.to_bytes(4, byteorder, signed=True) + len(body).to_bytes(4, byteorder) + body)


def ok_reply(byteorder: str = "little") -> bytes:
    return tcp_reply("OK", 0, byteorder)


class ProtocolMismatch(AssertionError):
    pass


@dataclass
class ProtocolScript:
    """The expected conversation and what actually happened."""

    exchanges: list = field(default_factory=list)
    written: bytearray = field(default_factory=bytearray)

    def __post_init__(self):
        self._todo = [_as_exchange(e) for e in self.exchanges]
        self._pending = bytearray()          # written bytes not yet matched to an exchange
        self._rx = bytearray()
        self._cv = threading.Condition()
        self.errors: list[str] = []
        self.taken = 0                       # bytes the host has read
        self._release_unasked()

    # -- the instrument's side ---------------------------------------------------------------
    def _release_unasked(self) -> None:
        while self._todo and self._todo[0].sent is None:
            self._rx += self._todo.pop(0).reply

    def _on_write(self, data: bytes) -> None:
        with self._cv:
            self.written += data
            self._pending += data
            while self._pending:
                if not self._todo:
                    self._fail(f"unexpected write {bytes(self._pending)!r}: the script is done")
                want = self._todo[0].sent
                n = min(len(want), len(self._pending))
                if bytes(self._pending[:n]) != want[:n]:
                    self._fail(f"wrote {bytes(self._pending)!r}, expected {want!r}")
                if len(self._pending) < len(want):
                    break                      # the rest of this exchange's bytes are to come
                del self._pending[:len(want)]
                self._rx += self._todo.pop(0).reply
                self._release_unasked()
            self._cv.notify_all()

    def _fail(self, message: str):
        self.errors.append(message)
        raise ProtocolMismatch(message)

    def _take(self, size: int | None, wait_s: float) -> bytes:
        with self._cv:
            if not self._rx and wait_s > 0:
                self._cv.wait(wait_s)
            n = len(self._rx) if size is None else min(size, len(self._rx))
            out = bytes(self._rx[:n])
            del self._rx[:n]
            self.taken += n
            return out

    def feed(self, data: bytes) -> None:
        """Bytes that arrive now, outside the script (a unit streaming on its own)."""
        with self._cv:
            self._rx += data
            self._cv.notify_all()

    @property
    def unread(self) -> int:
        return len(self._rx)

    def assert_done(self) -> None:
        if self.errors:
            raise ProtocolMismatch(self.errors[0])
        if self._todo:
            raise ProtocolMismatch(f"{len(self._todo)} exchange(s) never happened; next: "
                                   f"{self._todo[0]!r}")

    # -- the host's side ---------------------------------------------------------------------
    def serial_factory(self, url: str, **settings) -> "ScriptedSerial":
        """Stands in for serial.serial_for_url(url, do_not_open=True, **settings)."""
        return ScriptedSerial(self, url, settings)

    def resource_manager(self) -> "ScriptedResourceManager":
        return ScriptedResourceManager(self)


class ScriptedSerial:
    """The pyserial calls labkit's serial drivers make, answered from a ProtocolScript."""

    # An empty read returns after at most this much wall time: long enough for a reader thread
    # not to spin, short enough that a missing reply fails a test in milliseconds.
    EMPTY_READ_WAIT_S = 0.005

    def __init__(self, script: ProtocolScript, url: str, settings: dict):
        self.script, self.portstr = script, url
        self.baudrate = settings.get("baudrate", 9600)
        self.timeout = settings.get("timeout")
        self.write_timeout = settings.get("write_timeout")
        self.bytesize = settings.get("bytesize", 8)
        self.parity = settings.get("parity", "N")
        self.stopbits = settings.get("stopbits", 1)
        self.is_open = False

    def open(self) -> None:
        self.is_open = True

    def close(self) -> None:
        self.is_open = False

    @property
    def in_waiting(self) -> int:
        return self.script.unread

    def write(self, data) -> int:
        self.script._on_write(bytes(data))
        return len(data)

    def read(self, size: int = 1) -> bytes:
        wait = min(self.timeout if self.timeout is not None else 1.0, self.EMPTY_READ_WAIT_S)
        return self.script._take(size, wait)

    def reset_input_buffer(self) -> None:
        self.script._take(None, 0.0)

    def reset_output_buffer(self) -> None:
        pass

    def flush(self) -> None:
        pass


class ScriptedResourceManager:
    """pyvisa's ResourceManager, opening one scripted message-based resource."""

    def __init__(self, script: ProtocolScript):
        self.script = script
        self.opened: list[tuple[str, dict]] = []

    def open_resource(self, resource: str, **kwargs) -> "ScriptedResource":
        self.opened.append((resource, kwargs))
        return ScriptedResource(self.script, kwargs)

    def close(self) -> None:
        pass


class ScriptedResource:
    def __init__(self, script: ProtocolScript, kwargs: dict):
        self.script = script
        self.timeout = kwargs.get("timeout", 2000)
        self.read_termination = kwargs.get("read_termination")
        self.write_termination = kwargs.get("write_termination")
        self.closed = False

    def write_raw(self, data: bytes) -> int:
        self.script._on_write(bytes(data))
        return len(data)

    def _timeout(self):
        from pyvisa.constants import StatusCode
        from pyvisa.errors import VisaIOError
        return VisaIOError(StatusCode.error_timeout)

    def read_bytes(self, count: int, **_kw) -> bytes:
        with self.script._cv:
            if len(self.script._rx) < count:
                raise self._timeout()
            return self.script._take(count, 0.0)

    def read_raw(self, size: int | None = None) -> bytes:
        with self.script._cv:
            rx = self.script._rx
            i = rx.find(b"\n")
            if i < 0:
                raise self._timeout()
            return self.script._take(i + 1, 0.0)

    def close(self) -> None:
        self.closed = True


def script(pairs: Iterable) -> ProtocolScript:
    return ProtocolScript(list(pairs))


class StepClock:
    """A clock that moves only when the code under test waits on it: each `sleep`/`wait` adds its
    timeout to `t` at once (a set wake ends it without time passing). For single-threaded driver
    tests: the same answers whatever the machine load."""

    virtual = True
    speed = None

    def __init__(self, t0_s: float = 0.0):
        self.t = float(t0_s)
        self.sleeps: list[float] = []

    def now(self) -> float:
        return self.t

    def participant(self, name: str):
        from labkit.core.clock import _NoParticipant
        return _NoParticipant(name)

    def wake(self):
        return threading.Event()

    def wait(self, wake, timeout_s: float) -> bool:
        if wake is not None and wake.is_set():
            return True
        self.sleeps.append(float(timeout_s))
        self.t += max(float(timeout_s), 0.0)
        return bool(wake is not None and wake.is_set())

    def sleep(self, dt_s: float) -> None:
        self.wait(None, dt_s)

    def waiting(self, deadline_s, wake=None, link=None):
        import contextlib

        from labkit.core.clock import DeadlineWait
        return contextlib.nullcontext(DeadlineWait(self, deadline_s))

    def note_io(self, link: str, tx: int = 0, rx: int = 0, closed: bool = False) -> None:
        pass


class TableMoves:
    """A test's short way to move a table the one way labkit does: the lines a plan carries,
    formed by labkit.instruments.acl_commands, sent with the driver's `send`, axes named as the
    station names them. Nothing here is checked against the envelope: that is the plan
    compiler's, and a test of a refusal compiles a procedure."""

    def __init__(self, table: "Acl3000"):
        self.table = table

    def _numbers(self, axes: str | Sequence[str] | None) -> list[int]:
        names = list(self.table.axes) if axes is None else [axes] if isinstance(axes, str) else axes
        return [self.table.axes[a].number for a in names]

    def start(self) -> None:
        """The axes asked for, then the plan's first lines: lockout, ASCII replies, latched
        faults reset, every axis in OFF."""
        self.table.check_axes()
        self.table.send(acl.commands_start(self._numbers(None)))

    def limits(self, limits: Mapping[str, "AxisLimits"] | None = None) -> None:
        """The station's limits into the controller, as a plan's start lines tell it."""
        self.table.send(acl.limit_program_lines(limits or self.table.axes, self.table.limit_form))

    def servo(self, axes: str | Sequence[str] | None = None, on: bool = True) -> None:
        self.table.send(acl.commands_servo(self._numbers(axes), on))

    def move_to(self, position_deg: Mapping[str, float]) -> None:
        self.table.send(acl.commands_move_to(
            {self.table.axes[a].number: p for a, p in position_deg.items()}))

    def rate(self, axis: str, rate_dps: float, accel_dps2: float | None = None) -> None:
        """Rate mode, after a rate-mode acceleration limit of its own when given (as a `rate`
        step with `accel_dps2` sends it)."""
        lim = self.table.axes[axis]
        lines = [] if accel_dps2 is None else acl.limit_mode_lines(
            lim.number, "R", lim.max_rate_dps, accel_dps2, self.table.limit_form)
        self.table.send(lines + acl.commands_rate(lim.number, rate_dps))

    def stop(self, axes: str | Sequence[str] | None = None) -> None:
        self.table.send(acl.commands_stop(self._numbers(axes)))


class VirtualLab:
    """A simulated world in virtual time for tests: the lockstep hub (labkit.sim.lockstep), the
    world on its clock, and a LockstepClock for the drivers of this process. Simulators built on
    `world` with `hub=lab.hub` produce their output as time advances; drivers given `lab.clock`
    see the same bytes at the same instants on any machine at any load."""

    def __init__(self, **world_kw):
        from labkit.core.clock import LockstepClock
        from labkit.sim.lockstep import LockstepHub
        from labkit.sim.world import World

        self.hub = LockstepHub()
        self.world = World(clock=self.hub.clock, **world_kw)
        self.clock = LockstepClock(self.hub.address)

    def close(self) -> None:
        self.clock.close()
        self.hub.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class SimulatedBench:
    """The whole bench in this process, in virtual time: both simulators on the lab's world and
    the real drivers connected to them (pty and 127.0.0.1 TCP), ready for an Engine. What the
    engine's unit tests run against: the real code path, in milliseconds of wall time.

        with SimulatedBench(tmp_path) as bench:
            end = bench.run(plan)
    """

    def __init__(self, out_dir, *, seed: int = 1, imu_faults=None, table_faults=None,
                 station=None, table_options: dict | None = None):
        from labkit.core.station import default_station
        from labkit.instruments.acutrol import Acl3000
        from labkit.instruments.imu400 import Imu400
        from labkit.sim.acutrol import TableSimulator
        from labkit.sim.imu400 import ImuFaults, ImuSimulator

        self.out_dir = out_dir
        self.station = station or default_station()
        self.lab = VirtualLab()
        self.imu_sim = ImuSimulator(self.lab.world, seed=seed, hub=self.lab.hub,
                                    faults=imu_faults or ImuFaults())
        self.table_sim = TableSimulator(self.lab.world, faults=table_faults, hub=self.lab.hub,
                                        **(table_options or {}))
        resource = self.table_sim.start()
        port = self.imu_sim.start()
        clock = self.lab.clock
        self.imu = Imu400(port, clock=clock, link_timeout_s=0.25)
        self.imu.open()
        self.table = Acl3000(resource, clock=clock, axes=self.station.axis_configs(),
                             limit_form=self.station.table.limit_form,
                             watchdog=self.station.table.watchdog)
        self.table.open()
        self.writer = None
        self.engine = None

    @property
    def clock(self):
        return self.lab.clock

    def received(self) -> list[str]:
        """Every line the table simulator received, in order."""
        return [line for _, line in self.table_sim.command_log]

    def commands(self) -> list[str]:
        """The command lines it received (queries left out)."""
        return [line for line in self.received() if "?" not in line]

    def make_engine(self, plan, ui=None):
        from datetime import datetime, timezone

        from labkit.procedure.engine import Engine
        from labkit.session.writer import SessionWriter

        self.writer = SessionWriter.create(
            self.out_dir, start_utc=datetime.now(timezone.utc), procedure_name=plan.name,
            imu_serial=None, mounting_id="bench",
            metadata={"imu_mode": plan.imu_mode, "nominal_rate_hz": plan.imu_rate_hz,
                      "simulated": True},
            procedure_text=plan.procedure_text, station_yaml=self.station.snapshot_yaml())
        self.engine = Engine(plan, self.imu, self.table, self.writer, self.clock,
                             t0_s=self.clock.now(), ui=ui)
        return self.engine

    def run(self, plan, ui=None):
        engine = self.make_engine(plan, ui)
        end = engine.run()
        self.writer.close(end.status.value, end.reason, end.traceback)
        return end

    def close(self) -> None:
        for dev in (self.imu, self.table):
            try:
                dev.close()
            except Exception:
                pass
        if self.writer is not None and not self.writer.closed:
            self.writer.close("failed", "bench closed")
        self.imu_sim.stop()
        self.table_sim.stop()
        self.lab.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def badly_timed_station(wrap_samples: float = 3.0, samples=(5, 15), latency_s=(0.010, 0.080),
                        rate_hz: float = 133.0) -> str:
    """A station file's text whose simulated unit's counter wraps every `wrap_samples` samples
    and whose bytes reach the host in deliveries of `samples` samples, `latency_s` after their
    last (labkit.sim.imu_link): the bench on which a counter unwrapped from one step per read
    invented whole wraps."""
    tick_s = wrap_samples / rate_hz / 65536
    return ("base: builtin\nimu:\n  port: sim\n  units:\n    default:\n      sim_errors:\n"
            f"        counter_tick_s: {tick_s!r}\n"
            f"        read_samples_min: {samples[0]}\n        read_samples_max: {samples[1]}\n"
            f"        read_latency_min_s: {latency_s[0]}\n"
            f"        read_latency_max_s: {latency_s[1]}\n")
