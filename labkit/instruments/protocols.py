"""Small device contracts that the real drivers, the in-process fakes (labkit.testing) and the
engine all agree on. A simulated and a real instrument differ only in the address they open: the
IMU driver opens a serial port (a pseudo-terminal for the simulator), the table driver a VISA
resource (a TCP socket on 127.0.0.1 for the simulator).
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Mapping, Protocol, Sequence

import numpy as np

from labkit.core.axes import AXES, AxisName  # noqa: F401  (axis order of every per-axis record)

if TYPE_CHECKING:     # the table's read-back and configuration types, for the contract only
    from labkit.core.station import WatchdogConfig
    from labkit.instruments.acl_commands import LimitReadback


# ---------------------------------------------------------------------------- IMU

@dataclass
class ImuSamples:
    """Decoded samples, one row per packet, in engineering units."""

    rate_dps: np.ndarray         # (N, 3) roll, pitch, yaw rate (x, y, z gyro)
    accel_mps2: np.ndarray       # (N, 3) x, y, z specific force
    temp_c: np.ndarray           # (N,)
    counter: np.ndarray          # (N,) uint16, the unit's free-running time field

    def __len__(self) -> int:
        return len(self.counter)


@dataclass(frozen=True)
class CounterSpec:
    """The unit's time counter as its units entry knows it: where it rolls over (the 16-bit
    field's 65536 unless said otherwise) and its tick (None: learnt from the stream)."""

    rollover: int = 1 << 16
    tick_s: float | None = None


@dataclass(frozen=True)
class PollSends:
    """The G's a polled stream sent since the previous read was handed on, and what the unit's
    entry says of the replies. G number `first + i` of stream `stream` went out at `sent_s[i]`
    (run clock, taken just before its write, which took `write_s[i]`: NaN if not yet known); a
    reply's sample was taken `delay_s` after its G's send instant (`delay_sigma_s`, 1 sigma;
    `delay_source`: where the value comes from)."""

    stream: int
    first: int
    sent_s: np.ndarray
    write_s: np.ndarray
    delay_s: float
    delay_sigma_s: float
    delay_source: str


@dataclass
class ImuChunk:
    """What the reader hands the recorder: the bytes as received and what they decoded to."""

    raw: bytes                   # unchanged, including garbage and bad packets
    samples: ImuSamples
    t_s: float                   # run clock when the bytes were read (receive time)
    t_utc_s: float               # host UTC at the same instant
    offsets: np.ndarray | None = None   # each sample's packet: byte offset in the stream
    stream_bytes: int | None = None      # bytes of the stream received up to this read's end
    mode: str | None = None      # the stream's: 'continuous' or 'polled'
    counter: CounterSpec = CounterSpec()
    polls: PollSends | None = None       # polled streams: the G's sent (their replies' clock)


@dataclass
class StreamStats:
    good_packets: int = 0
    bad_packets: int = 0         # a header and 18 bytes were there but the checksum failed
    skipped_bytes: int = 0       # bytes discarded while searching for a valid packet


@dataclass(frozen=True)
class ImuIdentity:
    serial: int
    firmware: str


class Imu(Protocol):
    port: str
    stats: StreamStats
    error: Exception | None      # set by the stream when the link is lost or the consumer fails

    def open(self) -> None: ...
    def close(self) -> None: ...
    def identify(self) -> ImuIdentity: ...
    def set_scaled(self) -> None: ...
    def start_stream(self, on_chunk: Callable[[ImuChunk], None], mode: str = "continuous",
                     rate_hz: float | None = None,
                     on_error: Callable[[Exception], None] | None = None) -> None: ...
    def stop_stream(self) -> None: ...


@dataclass
class GpsLine:
    """A run of bytes from a GPS receiver: a sentence, garbage between sentences, or a cut line.
    Together the lines of a stream hold every byte received, in order."""

    raw: bytes
    status: str                  # nmea_codec.LINE_STATUSES: good, bad-checksum, malformed, ...
    kind: str = ""               # sentence kind of a good line ('POS', 'GGA', 'ACK', ...)


@dataclass
class GpsChunk:
    """What the GPS reader hands the recorder for one read from the port."""

    raw: bytes                   # unchanged
    lines: list                  # GpsLine pieces completed by this read (their last byte is here)
    epochs: list                 # gps_fix.Epoch completed by this read; t_rx_s on the driver's clock
    t_s: float                   # host receive time: the driver's clock.now() at the read
    t_utc_s: float               # host time.time() at the same instant


@dataclass
class GpsStats:
    good_lines: int = 0
    bad_lines: int = 0           # failed or missing checksum, unreadable fields, cut short
    skipped_bytes: int = 0       # garbage between lines
    fixes: int = 0               # epochs with a position
    no_fix: int = 0              # epochs without one (empty POS, GGA quality 0)


@dataclass
class GpsIdentity:
    kind: str                    # 'ashtech' | 'nmea'
    model: str                   # what the receiver said it is ('' when it cannot say)
    firmware: str
    details: dict = field(default_factory=dict)


class Gps(Protocol):
    port: str
    stats: GpsStats
    error: Exception | None

    def open(self) -> None: ...
    def close(self) -> None: ...
    def identify(self) -> GpsIdentity: ...
    def configure(self, period_s: float, messages: Sequence[str]) -> None: ...
    def start_stream(self, on_chunk: Callable[[GpsChunk], None],
                     on_error: Callable[[Exception], None] | None = None) -> None: ...
    def stop_stream(self) -> None: ...


# ---------------------------------------------------------------------------- serial line

class SerialPort(Protocol):
    """The pyserial calls the serial drivers make: serial.Serial, or a test's scripted port."""

    timeout: float | None        # seconds a read waits; set by the drivers as they go
    baudrate: int

    @property
    def in_waiting(self) -> int: ...
    def open(self) -> None: ...
    def close(self) -> None: ...
    def write(self, data: bytes) -> int | None: ...
    def read(self, size: int = 1) -> bytes: ...


# ---------------------------------------------------------------------------- table

@dataclass(frozen=True)
class TableState:
    position_deg: dict = field(default_factory=dict)   # axis name -> degrees
    rate_dps: dict = field(default_factory=dict)       # axis name -> deg/s


@dataclass(frozen=True)
class AxisState:
    mode: str                    # a word of acl_commands.MODES (off, position, rate, ...)
    interlock: str               # close, open, fault

    @property
    def safe(self) -> bool:
        """Off (or braking to a stop with the servo open) and not powered."""
        return self.interlock in ("open", "fault") and self.mode in ("off", "abort")


@dataclass(frozen=True)
class SafeStopReport:
    """What a safe stop did and what the controller said afterwards, axis by axis."""

    lines: tuple[tuple[str, str], ...]            # (line, "ok" or the error), in order sent
    states: dict                                  # axis -> AxisState read back (missing: unknown)
    attempts: int

    @property
    def confirmed(self) -> bool:
        return set(self.states) == set(AXES) and all(s.safe for s in self.states.values())

    def unsafe_axes(self) -> list[str]:
        out = []
        for a in AXES:
            s = self.states.get(a)
            if s is None:
                out.append(f"{a} axis state unknown (no read-back)")
            elif not s.safe:
                out.append(f"{a} axis mode {s.mode}, interlock {s.interlock}")
        return out

    def summary(self) -> str:
        if self.confirmed:
            return "all axes off, interlocks open"
        return "; ".join(self.unsafe_axes())


class Cancelled(Exception):
    """A wait ended early because the engine was asked to stop."""


class Table(Protocol):
    resource: str
    watchdog: WatchdogConfig | None       # the station's host-link watchdog, if it has one
    # every loss and return of the link, and the check of the controller after a reconnection
    on_link_event: Callable[[str, str], None] | None
    verify: Callable[[], None] | None

    def open(self) -> None: ...
    def close(self) -> None: ...
    def identify(self) -> str: ...
    def query_axes(self) -> list[int]: ...
    def check_axes(self) -> None: ...
    def send(self, lines: Sequence[str]) -> None: ...
    def query(self, line: str) -> str: ...
    def read(self) -> TableState: ...
    def read_with_interlocks(self) -> tuple[TableState, dict[str, str]]: ...
    def axis_states(self) -> dict[str, AxisState]: ...
    def read_limits(self, overrides: Mapping[tuple, tuple] | None = None) -> LimitReadback: ...
    def parse_limits(self, limits: Mapping, replies: Sequence[str],
                     overrides: Mapping[tuple, tuple] | None = None) -> LimitReadback: ...
    def note_watchdog_armed(self) -> None: ...
    def wait_in_position(self, axes: Sequence[str], timeout_s: float,
                         cancel: threading.Event | None = None) -> None: ...
    def wait_rate_steady(self, axis: str, rate_dps: float, timeout_s: float,
                         tol_dps: float | None = None, settle_s: float = 1.0,
                         cancel: threading.Event | None = None) -> None: ...
    def wait_at_rest(self, axes: Sequence[str], timeout_s: float,
                     cancel: threading.Event | None = None) -> None: ...
    def safe_stop(self, lines: Sequence[str] | None = None) -> SafeStopReport: ...
