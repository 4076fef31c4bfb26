"""Driver commands at the pyserial edge: the bytes written and the canned replies read.

A scripted unit is registered as a pyserial URL handler (`script://NAME`), so the driver opens it
through serial.serial_for_url exactly as it opens a device path, a pty or a socket.
"""
from __future__ import annotations

import sys
import threading
import time
import types

import numpy as np
import pytest
import serial
from serial.serialutil import SerialBase, SerialException

from labkit.core.errors import ImuError, ImuTimeout, LinkLost
from labkit.instruments.imu400 import COMMANDS, Imu400
from labkit.instruments.imu400_codec import counts_from_si, encode_packets
from labkit.core.clock import SimClock

UNITS: dict[str, "ScriptedUnit"] = {}


def serial_reply(sn: int, corrupt: bool = False) -> bytes:
    b = sn.to_bytes(4, "big")
    return b"\xff" + b + bytes([(sum(b) + corrupt) & 0xFF])


def packets(n: int, start_counter: int = 0) -> bytes:
    rate = np.tile([0.5, -0.25, 6.0], (n, 1))
    acc = np.tile([0.0, 0.0, -9.78], (n, 1))
    return encode_packets(counts_from_si(rate, acc, np.full(n, 30.0), start_counter + 55 * np.arange(n)))


class ScriptedUnit:
    """Replies to each command byte from a table; records everything written (and baud rates)."""

    def __init__(self, replies: dict[bytes, bytes] | None = None, on_write=None):
        self.replies = dict(replies or {})
        self.on_write = on_write          # optional hook(port, byte) for stateful scripts
        self.on_open = None               # optional hook(port) run when the host opens the port
        self.written = bytearray()
        self.baud_at_write: list[tuple[bytes, int]] = []
        self.fail_reads = False


class ScriptedPort(SerialBase):
    def open(self):
        name = self.portstr.split("://", 1)[1]
        if name not in UNITS:
            raise SerialException(f"could not open port {self.portstr}: no such script")
        self.unit = UNITS[name]
        self._rx = bytearray()
        self._cv = threading.Condition()
        self.is_open = True
        if self.unit.on_open is not None:
            self.unit.on_open(self)

    def _reconfigure_port(self, *args, **kwargs):
        pass

    def close(self):
        self.is_open = False

    @property
    def in_waiting(self):
        if self.unit.fail_reads:
            raise SerialException("device disconnected")
        return len(self._rx)

    def feed(self, data: bytes):
        with self._cv:
            self._rx += data
            self._cv.notify_all()

    def write(self, data):
        for b in bytes(data):
            c = bytes([b])
            self.unit.written += c
            self.unit.baud_at_write.append((c, self.baudrate))
            if self.unit.on_write is not None:
                self.unit.on_write(self, c)
            elif c in self.unit.replies:
                self.feed(self.unit.replies[c])
        return len(data)

    def read(self, size=1):
        end = time.monotonic() + (self.timeout if self.timeout is not None else 1e9)
        with self._cv:
            while True:
                if self.unit.fail_reads:
                    raise SerialException("device reports readiness to read but returned no data")
                if self._rx:
                    out = bytes(self._rx[:size])
                    del self._rx[:size]
                    return out
                left = end - time.monotonic()
                if left <= 0:
                    return b""
                self._cv.wait(min(left, 0.01))

    def reset_input_buffer(self):
        with self._cv:
            self._rx.clear()

    def reset_output_buffer(self):
        pass

    def flush(self):
        pass


@pytest.fixture(autouse=True)
def scripted_urls(monkeypatch):
    pkg = types.ModuleType("labkit_test_ports")
    pkg.__path__ = []
    mod = types.ModuleType("labkit_test_ports.protocol_script")
    mod.Serial = ScriptedPort
    monkeypatch.setitem(sys.modules, "labkit_test_ports", pkg)
    monkeypatch.setitem(sys.modules, "labkit_test_ports.protocol_script", mod)
    monkeypatch.setattr(serial, "protocol_handler_packages",
                        ["labkit_test_ports"] + serial.protocol_handler_packages)
    UNITS.clear()
    yield
    UNITS.clear()


def make(name="u", replies=None, on_write=None, **kw) -> tuple[Imu400, ScriptedUnit]:
    unit = ScriptedUnit(replies, on_write)
    UNITS[name] = unit
    kw.setdefault("timeout_s", 0.2)
    kw.setdefault("quiet_s", 0.02)
    imu = Imu400(f"script://{name}", **kw)
    imu.open()
    return imu, unit


STANDARD = {b"R": b"H", b"r": b"R", b"c": b"C", b"b": b"B", b"a": b"A",
            b"S": serial_reply(0x00A1B2C3), b"v": b"\xffIMU400CD 1.2" + bytes([sum(b"IMU400CD 1.2") & 0xFF]),
            b"G": packets(1)}


# ---------------------------------------------------------------- one command each

def test_command_table_matches_the_reference():
    assert COMMANDS == {"ping": b"R", "voltage": b"r", "scaled": b"c", "polled": b"P",
                        "continuous": b"C", "get": b"G", "serial": b"S", "version": b"v",
                        "autobaud": b"b", "autobaud_confirm": b"a"}


def test_open_of_a_quiet_unit_writes_nothing():
    imu, unit = make(replies=STANDARD)
    assert unit.written == b""
    imu.close()


@pytest.mark.parametrize("method, sent", [("ping", b"R"), ("set_scaled", b"c"),
                                          ("set_voltage", b"r"), ("set_polled", b"P")])
def test_mode_commands(method, sent):
    imu, unit = make(replies=STANDARD)
    getattr(imu, method)()
    assert unit.written == sent
    imu.close()


def test_voltage_then_scaled_sets_output_mode():
    imu, unit = make(replies=STANDARD)
    imu.set_voltage()
    assert imu.output_mode == "voltage"
    with pytest.raises(ImuError, match="voltage mode"):
        imu.get_packet()
    words = imu.get_packet_counts()
    assert words.shape == (1, 8)
    imu.set_scaled()
    assert imu.output_mode == "scaled" and unit.written == b"rGc"


def test_autobaud_switches_the_host_between_b_and_a():
    imu, unit = make(replies=STANDARD, baudrate=38400)
    imu.autobaud(115200)
    assert unit.written == b"ba"
    assert unit.baud_at_write == [(b"b", 38400), (b"a", 115200)]
    assert imu.baudrate == 115200


def test_read_serial_checks_header_and_checksum():
    imu, unit = make(replies=STANDARD)
    assert imu.read_serial() == 0x00A1B2C3 and unit.written == b"S"
    unit.replies[b"S"] = serial_reply(0x00A1B2C3, corrupt=True)
    with pytest.raises(ImuError, match=r"script://u: reply to 'S' failed its header/checksum"):
        imu.read_serial()
    unit.replies[b"S"] = b"\x00" + serial_reply(7)[1:]
    with pytest.raises(ImuError, match="header/checksum"):
        imu.read_serial()


def test_read_firmware_and_identify():
    imu, unit = make(replies=STANDARD)
    ident = imu.identify()
    assert (ident.serial, ident.firmware) == (0x00A1B2C3, "IMU400CD 1.2")
    assert unit.written == b"Sv"
    unit.replies[b"v"] = b"\xffIMU400CD 1.2\x00"
    with pytest.raises(ImuError, match="reply to 'v' failed its checksum"):
        imu.read_firmware()


def test_firmware_reply_format_is_configuration():
    text = b"IMU400CD 1.2"
    imu, _ = make(replies={b"v": text}, version_lead=None, version_checksum=False)
    assert imu.read_firmware() == "IMU400CD 1.2"


def test_get_packet_decodes_one_packet_and_rejects_a_bad_one():
    imu, unit = make(replies=STANDARD)
    s = imu.get_packet()
    assert unit.written == b"G" and len(s) == 1
    assert s.rate_dps[0] == pytest.approx([0.5, -0.25, 6.0], abs=0.005)
    assert s.accel_mps2[0, 2] == pytest.approx(-9.78, abs=0.001)
    bad = bytearray(packets(1))
    bad[5] ^= 0x10
    unit.replies[b"G"] = bytes(bad)
    with pytest.raises(ImuError, match="reply to 'G' is not a valid packet"):
        imu.get_packet()


# ---------------------------------------------------------------- failures

def test_silent_unit_times_out_naming_port_and_expected_reply():
    imu, _ = make("silent", replies={})
    with pytest.raises(ImuTimeout) as e:
        imu.ping()
    assert str(e.value) == "script://silent: no reply to 'R' (expected 'H') within 0.2 s"
    with pytest.raises(ImuTimeout, match=r"no reply to 'S' \(expected 6 bytes"):
        imu.read_serial()


def test_partial_reply_is_reported():
    imu, _ = make(replies={b"S": b"\xff\x00"})
    with pytest.raises(ImuTimeout, match="got 2 of 6 bytes: ff 00"):
        imu.read_serial()


def test_missing_port_raises_imu_error_naming_it():
    with pytest.raises(ImuError, match="/dev/ttyLABKIT_NONE: cannot open serial port"):
        Imu400("/dev/ttyLABKIT_NONE").open()


def test_wrong_reply_names_what_was_expected():
    imu = Imu400("loop://", timeout_s=0.2, quiet_s=0.02)   # loop:// echoes: 'R' comes back
    imu.open()
    with pytest.raises(ImuError, match=r"loop://: unexpected reply to 'R': got b'R' \(expected 'H'\)"):
        imu.ping()
    imu.close()


def test_commands_need_an_open_port():
    with pytest.raises(ImuError, match="not open"):
        Imu400("script://x").ping()


# ---------------------------------------------------------------- streaming at the edge

class StreamingScript:
    """C starts a burst of packets written from a thread; G stops it (continuous)."""

    def __init__(self, n_per_burst=7, period_s=0.005, stop_after=None):
        self.n, self.period_s, self.stop_after = n_per_burst, period_s, stop_after
        self.sent = bytearray()
        self.running = threading.Event()
        self.counter = 0

    def __call__(self, port, c):
        if c == b"C":
            self.running.set()
            threading.Thread(target=self._run, args=(port,), daemon=True).start()
        elif c == b"G":
            if self.running.is_set():
                self.running.clear()
            else:
                self._send(port, packets(1, self.counter))

    def _send(self, port, data):
        self.sent += data
        port.feed(data)
        self.counter += 55 * (len(data) // 18)

    def _run(self, port):
        bursts = 0
        while self.running.is_set():
            if self.stop_after is not None and bursts >= self.stop_after:
                return                              # goes silent without being told
            self._send(port, packets(self.n, self.counter))
            bursts += 1
            time.sleep(self.period_s)


def test_continuous_stream_sends_C_then_G_and_hands_raw_bytes_unchanged():
    script = StreamingScript()
    imu, unit = make(on_write=script)
    chunks = []
    imu.start_stream(chunks.append)
    end = time.monotonic() + 60.0         # a few bursts, however slow the machine
    while len(chunks) < 3 and time.monotonic() < end:
        time.sleep(0.01)
    with pytest.raises(ImuError, match="streaming"):
        imu.ping()
    imu.stop_stream()
    assert unit.written == b"CG" and imu.stream_mode == "continuous"
    assert b"".join(c.raw for c in chunks) == bytes(script.sent)
    n = sum(len(c.samples) for c in chunks)
    assert n == len(script.sent) // 18 == imu.stats.good_packets > 0
    assert all(c.t_s >= 0 and c.t_utc_s > 1e9 for c in chunks)
    assert imu.error is None


def test_polled_stream_sends_P_then_G_at_the_clock_rate():
    """One G per 1/20 s of clock time, on one grid. (How many a wall clock gets through depends
    on the machine's load, so only the upper bound is counted here; the count in virtual time is
    test_imu400_e2e's.) At real speed: a thread's wait for the interpreter (up to its 5 ms
    switch interval on a busy machine) is a tenth of a period, not a whole one."""
    clock = SimClock(speed=1)
    script = StreamingScript()
    t_g = []

    def on_write(port, c):
        if c == b"G":
            t_g.append(clock.now())
        script(port, c)

    imu, unit = make(on_write=on_write, clock=clock)
    got = []
    t0 = clock.now()
    imu.start_stream(got.append, mode="polled", rate_hz=20)
    end = time.monotonic() + 60.0         # some polls answered, however slow the machine
    while (len(unit.written) < 4 or sum(len(c.samples) for c in got) < 3) \
            and time.monotonic() < end:
        time.sleep(0.01)
    imu.stop_stream()
    elapsed = clock.now() - t0
    assert unit.written[:1] == b"P" and set(unit.written[1:]) == {ord("G")}
    n_g = len(unit.written) - 1
    assert 2 <= n_g <= 20 * elapsed + 1
    # the polls keep to one 1/20 s grid: a late one is late alone, the next keeps to the grid
    # (a poller that timed each poll from the one before would drift by every lateness). The
    # least late poll is the best estimate of the grid; the first may itself have been late.
    offsets = np.array(t_g) - np.arange(len(t_g)) / 20
    assert (offsets - offsets.min()).max() < 0.5 / 20, offsets
    assert sum(len(c.samples) for c in got) == n_g
    assert imu.stream_mode == "polled"


def test_stream_arguments_are_checked():
    imu, _ = make(replies=STANDARD)
    with pytest.raises(ImuError, match="rate_hz"):
        imu.start_stream(lambda c: None, mode="polled")
    with pytest.raises(ImuError, match="unknown stream mode"):
        imu.start_stream(lambda c: None, mode="burst")


def test_silence_while_streaming_is_link_lost_reported_once():
    script = StreamingScript(stop_after=3)
    imu, _ = make(on_write=script, link_timeout_s=0.15)
    errors = []
    imu.start_stream(lambda c: None, on_error=errors.append)
    t_end = time.monotonic() + 3.0
    while imu.error is None and time.monotonic() < t_end:
        time.sleep(0.01)
    time.sleep(0.2)
    assert isinstance(imu.error, LinkLost) and "script://u" in str(imu.error)
    assert errors == [imu.error]
    imu.stop_stream()


def test_port_failure_while_streaming_is_link_lost():
    script = StreamingScript()
    imu, unit = make(on_write=script, link_timeout_s=5.0)
    errors = []
    imu.start_stream(lambda c: None, on_error=errors.append)
    time.sleep(0.05)
    unit.fail_reads = True
    t_end = time.monotonic() + 3.0
    while imu.error is None and time.monotonic() < t_end:
        time.sleep(0.01)
    assert isinstance(imu.error, LinkLost) and "port error" in str(imu.error)
    assert len(errors) == 1
    imu.stop_stream()


def test_open_stops_a_unit_left_streaming():
    script = StreamingScript()
    unit = ScriptedUnit(on_write=script)
    unit.on_open = lambda port: script(port, b"C")   # streaming before the host says anything
    UNITS["busy"] = unit
    imu = Imu400("script://busy", timeout_s=0.2, quiet_s=0.02)
    imu.open()
    assert unit.written == b"G" and not script.running.is_set()
    imu.close()
