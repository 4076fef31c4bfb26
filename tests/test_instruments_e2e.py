"""Both drivers against both simulators over their real transports, sharing one simulated world:
the table turns through pyvisa-py/TCP and the IMU on the pseudo-terminal feels it."""
import numpy as np
import pytest

from labkit.instruments.acutrol import Acl3000
from labkit.instruments.imu400 import Imu400
from labkit.core import earth
from labkit.sim.acutrol import TableSimulator
from labkit.core.clock import SimClock
from labkit.sim.imu400 import ImuSimulator
from labkit.sim.imu_errors import ImuErrorModel
from labkit.sim.world import World
from labkit.testing import TableMoves

AXES = ["outer", "middle", "inner"]
ARW_DPS_RTS = ImuErrorModel.white_only().arw_deg_rthr / 60.0   # deg/sqrt(h) -> deg/sqrt(s)


@pytest.fixture(scope="module")
def lab():
    world = World(clock=SimClock(speed=20))
    table_sim = TableSimulator(world)
    resource = table_sim.start()
    imu_sim = ImuSimulator(world, errors=ImuErrorModel.white_only(), seed=5)
    port = imu_sim.start()
    table = Acl3000(resource, clock=world.clock)
    table.open()
    imu = Imu400(port, clock=world.clock)
    imu.open()
    yield world, table, imu, imu_sim, table_sim
    table.safe_stop()
    imu.close()
    table.close()
    imu_sim.stop()
    table_sim.stop()


def test_move_then_constant_rate_seen_by_the_imu(lab):
    world, table, imu, imu_sim, table_sim = lab
    moves = TableMoves(table)
    moves.start()
    moves.servo(AXES)
    moves.move_to({"outer": 6.0, "middle": 0.0, "inner": 0.0})
    table.wait_in_position(AXES, timeout_s=30)
    pos = table.read().position_deg
    assert abs(pos["outer"] - 6.0) < 1e-3 and abs(pos["middle"]) < 1e-3 and abs(pos["inner"]) < 1e-3

    moves.rate("outer", 6.0)
    peak = 0.0
    t_end = world.clock.now() + 5.0
    while world.clock.now() < t_end:     # the whole spin-up, sampled: it must never overshoot
        peak = max(peak, table.read().rate_dps["outer"])
    table.wait_rate_steady("outer", 6.0, timeout_s=30)
    assert peak <= 6.0 + 1e-6

    chunks = []
    imu.set_scaled()
    imu.start_stream(chunks.append)
    world.clock.sleep(60.0)
    imu.stop_stream()
    rate = np.concatenate([c.samples.rate_dps for c in chunks if len(c.samples)])
    lat = np.deg2rad(world.site.latitude_deg)
    earth_z_dps = np.rad2deg(-earth.OMEGA_IE_RPS * np.sin(lat))  # constant while yaw turns
    expected = 6.0 + earth_z_dps + imu_sim.truth.bias_gyro_dps[2]
    sigma = ARW_DPS_RTS / np.sqrt(len(rate) / imu_sim.output_rate_hz)
    assert abs(rate[:, 2].mean() - expected) < 4 * sigma
    # The table command log shows the demand went through the controller, not around it.
    sent = " ".join(c for _, c in table_sim.command_log).lower()
    assert ":mode:rate 1" in sent
