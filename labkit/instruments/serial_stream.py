"""What the streaming serial drivers (IMU400CD, NMEA/Ashtech GPS) share: closing the port, the
context manager, one read of what the port holds in clock time, and how the stream hands on a
chunk or fails once."""
from __future__ import annotations

from typing import Any, Callable

from labkit.core.errors import LinkLost
from labkit.instruments.protocols import SerialPort


# Empty reads (each the port's wall timeout) after which the rest of an instant's bytes is given
# up: only a port that closed under the read gets there.
_REST_MISSES_MAX = 50


class SerialStream:
    """Mixin; the driver sets `port`, `clock`, `error`, `_ser`, `_streaming`, `_on_chunk`,
    `_on_error` and defines `stop_stream`. LINK names the link to the clock."""

    LINK = "serial"
    port: str
    clock: Any
    error: Exception | None
    _ser: SerialPort | None
    _streaming: bool
    _on_chunk: Callable[[Any], None] | None
    _on_error: Callable[[Exception], None] | None

    def stop_stream(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        if self._streaming:
            self.stop_stream()
        if self._ser is not None:
            ser, self._ser = self._ser, None
            try:
                ser.close()
            except Exception:
                pass
            self.clock.note_io(self.LINK, closed=True)   # bytes still in flight will not be read

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()

    def open(self) -> None:
        raise NotImplementedError

    def _read_available(self, ser: SerialPort, deadline: float | None, wake,
                        watch: bool = True) -> tuple[bytes, bool]:
        """What the port holds, waiting for its first byte until clock time `deadline` (None:
        until woken), and whether the deadline passed with the line silent (the clock's word,
        not the read's wall timeout); raises what pyserial raises on a closed or vanished
        port. `watch`: the deadline is the link's silence watch (see Clock.waiting), not a
        deadline that holds whatever the line does."""
        with self.clock.waiting(deadline, wake=wake, link=self.LINK if watch else None) as w:
            data = ser.read(ser.in_waiting or 1)
            if data and ser.in_waiting:
                data += ser.read(ser.in_waiting)
        unread = getattr(self.clock, "unread", None)
        if data and unread is not None:      # virtual time: the rest of the instant's bytes
            data += self._read_rest(ser, unread(self.LINK, len(data)))
        return data, (not data and w.silent)

    def _read_rest(self, ser: SerialPort, more: int) -> bytes:
        """`more` bytes the simulators wrote for this instant. A port that closes under the
        read gives up: what was read is kept (the next read sees the error), and what it will
        never deliver is written off, so the clock does not wait for it."""
        rest, misses = b"", 0
        try:
            while more > 0 and misses < _REST_MISSES_MAX:
                got = ser.read(more)
                rest += got
                more -= len(got)
                misses = 0 if got else misses + 1
        except Exception:                    # noqa: BLE001 - pyserial on a vanished port
            pass
        if more > 0:
            self.clock.note_io(self.LINK, rx=more)
        return rest

    def _deliver(self, chunk) -> bool:
        try:
            self._on_chunk(chunk)             # type: ignore[misc]  # set by start_stream
            return True
        except Exception as e:               # the consumer failed: stop, and say so once
            self._fail(e)
            return False

    def _lose(self, why: str) -> None:
        self._fail(LinkLost(f"{self.port}: link lost: {why}"))

    def _fail(self, err: Exception) -> None:
        if self.error is not None:
            return
        self.error = err
        self._stop_threads()
        if self._on_error is not None:
            try:
                self._on_error(err)
            except Exception:
                pass

    def _stop_threads(self) -> None:
        """What a failed stream stops besides its reader (the IMU's poller)."""
