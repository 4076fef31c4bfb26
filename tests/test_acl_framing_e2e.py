"""The real driver, through pyvisa-py (`TCPIP0::127.0.0.1::<port>::SOCKET`), against the simulator
in every reply framing it offers: the driver is given no hint of which one it meets."""
import socket
import threading

import pytest

from labkit.core.errors import AclError, TableError
from labkit.instruments import acl_commands as acl
from labkit.instruments.acutrol import Acl3000
from labkit.instruments.protocols import AxisState
from labkit.sim.acutrol import GPIB_TERMINATORS, TCP_TERMINATORS, TableSimulator
from labkit.sim.world import World


from labkit.testing import StepClock  # noqa: E402

SteppedClock = StepClock

def exercise(drv):
    assert "ACL3000" in drv.identify()
    assert drv.query_axes() == [1, 2, 3]
    drv.send(acl.commands_start([1, 2, 3]))             # commands: OK (tcp) or the queue (gpib)
    with pytest.raises(AclError) as e:                  # an error reply in the same framing
        drv.send(acl.commands_servo([9], True))
    assert e.value.code == -224 and "not present" in e.value.text
    drv.send(acl.commands_servo([1], True))
    assert drv.axis_states()["outer"] == AxisState("off", "close")
    assert drv.read().position_deg == {"outer": 0.0, "middle": 0.0, "inner": 0.0}
    assert drv.query(":Util:Lock?;:Q:Sys?") == "ON;3,1,2,3"


@pytest.mark.parametrize("byteorder", ["little", "big"])
@pytest.mark.parametrize("terminator", list(TCP_TERMINATORS))
def test_tcp_framing_variants_round_trip(terminator, byteorder):
    with TableSimulator(World(clock=SteppedClock()), terminator=terminator, byteorder=byteorder) as sim:
        with Acl3000(sim.resource, framing="tcp") as drv:   # configured little: the reader adapts
            exercise(drv)
            assert drv.framing_seen.byteorder == byteorder
            assert drv.framing_seen.trailer == (b"\x00" if terminator == "nul_uncounted" else b"")


@pytest.mark.parametrize("terminator", list(GPIB_TERMINATORS))
def test_gpib_framing_variants_round_trip(terminator):
    with TableSimulator(World(clock=SteppedClock()), framing="gpib", terminator=terminator) as sim:
        with Acl3000(sim.resource, framing="gpib") as drv:
            exercise(drv)


def test_simulator_variants_on_the_wire():
    """The bytes each option puts on the socket (what the driver tests above rely on)."""
    with TableSimulator(World(clock=SteppedClock()), terminator="nul_uncounted", byteorder="big") as sim, \
            socket.create_connection(("127.0.0.1", sim.port), timeout=2.0) as s:
        s.sendall(b":Q:Sys?\n")
        assert s.recv(16, socket.MSG_WAITALL) == b"\x00\x00\x00\x00\x00\x00\x00\x073,1,2,3\x00"
    with TableSimulator(World(clock=SteppedClock()), terminator="crlf") as sim, \
            socket.create_connection(("127.0.0.1", sim.port), timeout=2.0) as s:
        s.sendall(b":Q:Sys?\n")
        assert s.recv(17, socket.MSG_WAITALL) == b"\x00\x00\x00\x00\x09\x00\x00\x003,1,2,3\r\n"
    with pytest.raises(ValueError, match="terminator"):
        TableSimulator(World(clock=SteppedClock()), framing="gpib", terminator="nul_counted")


def test_driver_refuses_an_implausible_header_from_a_real_socket():
    """A peer that answers without the header: the error carries the raw bytes."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    port = srv.getsockname()[1]

    def serve():
        conn, _ = srv.accept()
        with conn:
            conn.recv(64)
            conn.sendall(b"3,1,2,3\n")
    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        with Acl3000(f"TCPIP0::127.0.0.1::{port}::SOCKET", timeout_s=1.0) as drv:
            with pytest.raises(TableError) as e:
                drv.query_axes()
        assert "no plausible" in str(e.value) and "raw bytes b'3,1,2,3\\n'" in str(e.value)
    finally:
        th.join(2.0)
        srv.close()
