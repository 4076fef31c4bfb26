"""What the streaming serial drivers (IMU400CD, NMEA/Ashtech GPS) share: closing the port, the
context manager, one read of what the port holds in clock time, and how the stream hands on a
chunk or fails once."""
from __future__ import annotations

from typing import Any, Callable

from labkit.core.errors import LinkLost
from labkit.instruments.protocols import SerialPort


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

    def _read_available(self, ser: SerialPort, deadline: float | None, wake) -> bytes:
        """What the port holds, waiting for its first byte until clock time `deadline` (None:
        until woken); raises what pyserial raises on a closed or vanished port."""
        with self.clock.waiting(deadline, wake=wake):
            data = ser.read(ser.in_waiting or 1)
            if data and ser.in_waiting:
                data += ser.read(ser.in_waiting)
        return data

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
