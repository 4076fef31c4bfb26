"""The IMU400CD emulator: byte-exact replies over a real pty, and its sensor error model."""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest
import serial

from labkit.instruments.imu400_codec import (PACKET_LEN, ImuUnit, decode_buffer, fit_clock_model,
                                             unwrap_counter)
from labkit.core import earth
from labkit.core.clock import SimClock
from labkit.sim.imu400 import ImuSimulator
from labkit.sim.imu_errors import ImuErrorModel, SensorProcess
from labkit.sim.world import HeldGimbal, World

FS = 133.0


def world(speed=20.0, yaw_rate_dps=0.0):
    return World(clock=SimClock(speed=speed),
                 gimbals={"outer": HeldGimbal(rate_dps=yaw_rate_dps), "middle": HeldGimbal(),
                          "inner": HeldGimbal()})


def read_until_quiet(port, quiet_s=0.1, max_s=5.0):
    out, end = bytearray(), time.monotonic() + max_s
    port.timeout = quiet_s
    while time.monotonic() < end:
        b = port.read(port.in_waiting or 1)
        if not b:
            break
        out += b
    return bytes(out)


def read_exact(port, n, max_s=5.0):
    out, end = bytearray(), time.monotonic() + max_s
    port.timeout = 0.05
    while len(out) < n and time.monotonic() < end:
        out += port.read(n - len(out))
    return bytes(out)


def stop_and_read(sim, port, already=b""):
    """Send G, wait until the emulator has stopped, then read every byte it sent."""
    port.write(b"G")
    end = time.monotonic() + 5.0
    while sim.continuous and time.monotonic() < end:
        time.sleep(0.005)
    n = PACKET_LEN * len(sim.truth.packets.arrays()["t_s"]) - len(already)
    return already + read_exact(port, n)


@pytest.fixture
def sim_port():
    w = world()
    sim = ImuSimulator(w, serial_number=0x01020304, firmware="IMU400CD test fw", seed=3)
    path = sim.start()
    port = serial.Serial(path, 38400, timeout=1.0)   # opened like a USB adapter
    yield sim, port, w
    port.close()
    sim.stop()


# ---------------------------------------------------------------- the serial protocol

@pytest.mark.parametrize("cmd, reply", [(b"R", b"H"), (b"r", b"R"), (b"c", b"C"), (b"b", b"B"),
                                        (b"a", b"A")])
def test_single_byte_replies(sim_port, cmd, reply):
    _, port, _ = sim_port
    port.write(cmd + b"R")                      # the reply, then the ping's H, and nothing between
    assert read_exact(port, 2) == reply + b"H"


def test_serial_number_and_version_replies(sim_port):
    _, port, _ = sim_port
    port.write(b"S")
    assert read_exact(port, 6) == b"\xff\x01\x02\x03\x04" + bytes([(1 + 2 + 3 + 4) & 0xFF])
    port.write(b"vR")
    text = b"IMU400CD test fw"
    assert read_exact(port, len(text) + 3) == b"\xff" + text + bytes([sum(text) & 0xFF]) + b"H"


def test_polled_is_silent_and_get_returns_one_packet(sim_port):
    sim, port, _ = sim_port
    port.write(b"PxR")                          # P is silent, an unknown byte is ignored
    assert read_exact(port, 1) == b"H"
    port.write(b"G")
    reply = read_exact(port, PACKET_LEN)
    res = decode_buffer(reply, final=True)
    assert len(reply) == PACKET_LEN and res.stats.good_packets == 1
    log = sim.truth.packets.arrays()
    assert res.samples.counter[0] == log["counter"][-1] and len(log["t_s"]) == 1


def test_continuous_runs_at_133_hz_of_simulated_time_and_G_stops_it(sim_port):
    sim, port, w = sim_port
    t0 = w.clock.now()
    port.write(b"C")
    time.sleep(0.15)                            # 3 s of simulated time
    t1 = w.clock.now()
    raw = stop_and_read(sim, port)
    res = decode_buffer(raw, final=True)
    log = sim.truth.packets.arrays()
    assert res.stats.good_packets == len(log["t_s"]) and res.stats.skipped_bytes == 0
    assert np.allclose(np.diff(log["t_s"]), 1 / FS)
    # every sample instant from the first to the last was sent (spacing above), none from before
    # C; how many a scaled wall clock gets through in 0.15 s depends on the machine's load, so the
    # count is bounded only by the clock time that passed before G was sent
    assert log["t_s"][0] >= t0 - 1 / FS and len(log["t_s"]) >= 1
    assert len(log["t_s"]) <= FS * (w.clock.now() - t0) + 1
    assert t1 >= t0
    assert np.array_equal(res.samples.counter, log["counter"])
    port.write(b"R")
    assert read_exact(port, 1) == b"H"          # and it answers commands again
    assert read_until_quiet(port, 0.05) == b""


def test_voltage_mode_packets_are_unsigned_adc_counts(sim_port):
    _, port, _ = sim_port
    port.write(b"r")
    assert read_exact(port, 1) == b"R"
    time.sleep(0.01)
    port.write(b"G")
    res = decode_buffer(read_exact(port, PACKET_LEN), final=True)
    w = res.counts[0]
    assert np.all(w[:7] < 4096)
    # The emulator's voltage map: 2.5 V + 2 V * a / (range * the unit's 1 g). z feels the Earth
    # model's gravity at the world's site (the one definition), plus the turn-on bias.
    sim, _, w_ = sim_port
    u, m = sim.unit, ImuErrorModel()
    g = earth.gravity_mps2(np.deg2rad(w_.site.latitude_deg), w_.site.height_m)
    counts_per_mps2 = 2.0 / (u.g_range * u.g_mps2) * u.adc_counts / u.adc_vref_v   # ~42
    expected = (2.5 + 2.0 * (-g + sim.truth.bias_accel_mps2[2]) / (u.g_range * u.g_mps2)) \
        * u.adc_counts / u.adc_vref_v
    # One sample's white noise, VRW sqrt(fs) = 0.19 m/s^2 (an upper bound: the 75 Hz output
    # filter only lowers it), 5 sigma; plus, in full, what the default model adds at 1 g that
    # the expectation leaves out: scale factor, the quadratic non-linearity at 1/range of full
    # scale, misalignment (x, y see no g) and the warm-up bias.
    noise = m.vrw_mps_rthr / 60.0 * np.sqrt(FS)
    left_out = (abs(m.scale_factor_accel[2]) * g
                + m.nonlinearity_accel_fs * u.g_range * u.g_mps2 / u.g_range ** 2
                + abs(m.warmup_bias_accel_mps2[2]))
    assert abs(int(w[5]) - expected) < (5 * noise + left_out) * counts_per_mps2 + 0.5


def test_sends_every_sample_at_speed_100():
    w = world(speed=100.0)
    sim = ImuSimulator(w, seed=4)
    port = serial.Serial(sim.start(), timeout=0.05)
    try:
        t0 = w.clock.now()
        port.write(b"C")
        got = bytearray()
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            got += port.read(port.in_waiting or 1)
        t1 = w.clock.now()
        got = stop_and_read(sim, port, bytes(got))
    finally:
        port.close()
        sim.stop()
    res = decode_buffer(bytes(got), final=True)
    log = sim.truth.packets.arrays()
    # At 100x (~13,300 packets a wall second) every sample instant is sent, none skipped to catch
    # up, and every packet written is read and decoded: how many a loaded machine gets through in
    # a wall second is the machine's, not a property of the simulator, and is not counted.
    assert res.stats.good_packets == len(log["t_s"]) > 0 and res.stats.bad_packets == 0
    assert np.allclose(np.diff(log["t_s"]), 1 / FS)
    assert np.array_equal(res.samples.counter, log["counter"])
    assert sim.truth.overrun_bytes == 0 and t1 > t0


def test_power_on_later_means_silence_until_then():
    w = world(speed=20.0)
    sim = ImuSimulator(w, seed=5, power_on_at_s=w.clock.now() + 4.0)    # 0.2 s wall ahead
    port = serial.Serial(sim.start(), timeout=0.05)
    try:
        port.write(b"R")
        assert read_until_quiet(port, 0.05) == b""
        time.sleep(0.25)
        port.write(b"R")
        assert read_exact(port, 1) == b"H"
    finally:
        port.close()
        sim.stop()


# ---------------------------------------------------------------- the error model

def true_inputs(n, yaw_rate_dps=6.0, fs=FS):
    w = world(yaw_rate_dps=yaw_rate_dps)
    t = np.arange(n) / fs
    om, f = w.imu_inputs(t)
    return t, np.rad2deg(om), f


def test_ideal_model_returns_the_true_inputs():
    t, om, f = true_inputs(500)
    proc = SensorProcess(ImuErrorModel.ideal(), ImuErrorModel.ideal().draw_turn_on(
        np.random.default_rng(0)), FS, 0.0, 1)
    rate, acc, temp = proc.step(t, om, f)
    assert np.allclose(rate, om, atol=1e-12) and np.allclose(acc, f, atol=1e-12)
    lat = np.deg2rad(World().site.latitude_deg)
    assert rate[:, 2] == pytest.approx(6.0 - np.rad2deg(earth.OMEGA_IE_RPS * np.sin(lat)))
    assert np.allclose(temp, 25.0)


def test_white_noise_matches_random_walk_coefficients():
    n = 40000
    m = ImuErrorModel.white_only()
    turn_on = m.draw_turn_on(np.random.default_rng(1))
    t, om, f = true_inputs(n, yaw_rate_dps=0.0)
    rate, acc, _ = SensorProcess(m, turn_on, FS, 0.0, 2).step(t, om, f)
    sig_g = 4.5 / 60 * np.sqrt(FS)              # deg/s per sample from deg/sqrt(h)
    sig_a = 1.0 / 60 * np.sqrt(FS)              # m/s^2 per sample from m/s/sqrt(h)
    tol = 5 / np.sqrt(2 * n)                    # relative sigma of a sample std
    assert np.allclose((rate - om).std(0) / sig_g, 1.0, atol=tol)
    assert np.allclose((acc - f).std(0) / sig_a, 1.0, atol=tol)
    assert np.all(np.abs((rate - om).mean(0) - turn_on.bias_gyro_dps) < 5 * sig_g / np.sqrt(n))
    assert np.all(np.abs((acc - f).mean(0) - turn_on.bias_accel_mps2) < 5 * sig_a / np.sqrt(n))


def test_bandwidth_low_pass_reduces_white_variance_as_a_first_order_filter():
    n, bw = 40000, 25.0
    m = ImuErrorModel.white_only(bandwidth_gyro_hz=bw)
    t, om, f = true_inputs(n, yaw_rate_dps=0.0)
    rate, _, _ = SensorProcess(m, m.draw_turn_on(np.random.default_rng(1)), FS, 0.0, 3).step(t, om, f)
    alpha = 1 - np.exp(-2 * np.pi * bw / FS)
    expected = 4.5 / 60 * np.sqrt(FS) * np.sqrt(alpha / (2 - alpha))   # y = a x + (1-a) y_prev
    # the filtered noise is correlated: allow for ~1/alpha fewer independent samples
    tol = 5 / np.sqrt(2 * n * alpha)
    assert np.allclose((rate - om).std(0) / expected, 1.0, atol=tol)


def test_gauss_markov_bias_instability():
    n, tau, sigma = 200000, 1.0, 0.1
    m = ImuErrorModel.ideal()
    m = replace(m, bias_instability_gyro_dps=sigma, bias_corr_time_s=tau)
    t, om, f = true_inputs(n, yaw_rate_dps=0.0)
    proc = SensorProcess(m, m.draw_turn_on(np.random.default_rng(2)), FS, 0.0, 4)
    g = proc.step(t, om, f)[0] - om
    n_indep = n / (2 * tau * FS)
    assert np.allclose(g.std(0) / sigma, 1.0, atol=5 / np.sqrt(2 * n_indep))
    lag1 = np.array([np.corrcoef(g[:-1, i], g[1:, i])[0, 1] for i in range(3)])
    assert np.allclose(lag1, np.exp(-1 / (tau * FS)), atol=0.01)


def test_batches_do_not_change_the_realisation():
    m = ImuErrorModel()
    turn_on = m.draw_turn_on(np.random.default_rng(5))
    t, om, f = true_inputs(1000)
    one = SensorProcess(m, turn_on, FS, 0.0, 6).step(t, om, f)
    p = SensorProcess(m, turn_on, FS, 0.0, 6)
    parts = [p.step(t[a:b], om[a:b], f[a:b]) for a, b in ((0, 1), (1, 333), (333, 1000))]
    for k in range(3):
        assert np.array_equal(one[k], np.concatenate([q[k] for q in parts]))


def test_resolution_and_range():
    m = ImuErrorModel.white_only(resolution_gyro_dps=0.05, resolution_accel_mg=0.6)
    t, om, f = true_inputs(2000)
    om[:10, 0] = 500.0                          # beyond the +-200 deg/s range
    rate, acc, _ = SensorProcess(m, m.draw_turn_on(np.random.default_rng(1)), FS, 0.0, 7).step(t, om, f)
    assert np.allclose(rate[10:] / 0.05, np.rint(rate[10:] / 0.05), atol=1e-9)
    step_a = 0.6e-3 * 9.80
    assert np.allclose(acc / step_a, np.rint(acc / step_a), atol=1e-9)
    assert np.all(rate[:10, 0] == 200.0)


def test_warm_up_transient_settles_with_its_time_constant():
    m = ImuErrorModel.ideal()
    m = replace(m, temp_rise_c=6.0, warmup_tau_s=10.0, warmup_bias_gyro_dps=(0.05, 0.0, 0.0))
    t = np.array([0.0, 10.0, 100.0])
    proc = SensorProcess(m, m.draw_turn_on(np.random.default_rng(0)), FS, 0.0, 8)
    rate, _, temp = proc.step(t, np.zeros((3, 3)), np.zeros((3, 3)))
    assert temp == pytest.approx([25.0, 25.0 + 6.0 * (1 - np.exp(-1)), 31.0], abs=1e-3)
    assert rate[:, 0] == pytest.approx([0.05, 0.05 * np.exp(-1), 0.05 * np.exp(-10)], abs=1e-9)


def test_turn_on_draw_is_seeded_and_spreads_around_the_nominal():
    m = ImuErrorModel()
    a = m.draw_turn_on(np.random.default_rng(11))
    b = m.draw_turn_on(np.random.default_rng(11))
    assert np.array_equal(a.bias_gyro_dps, b.bias_gyro_dps)
    rng = np.random.default_rng(12)
    draws = np.array([m.draw_turn_on(rng).bias_gyro_dps for _ in range(2000)])
    assert np.allclose(draws.mean(0), m.bias_gyro_dps, atol=5 * 0.01 / np.sqrt(2000))
    assert np.allclose(draws.std(0) / 0.01, 1.0, atol=5 / np.sqrt(4000))


def test_simulator_truth_holds_the_realised_turn_on():
    w = world()
    sim = ImuSimulator(w, seed=9)
    sim.start()
    sim.stop()
    expected = ImuErrorModel().draw_turn_on(np.random.default_rng(np.random.SeedSequence(9).spawn(6)[0]))
    assert np.array_equal(sim.truth.bias_gyro_dps, expected.bias_gyro_dps)
    assert np.array_equal(sim.truth.bias_accel_mps2, expected.bias_accel_mps2)
    assert sim.truth.tick_s == sim.tick_s and ImuUnit() == sim.unit


@pytest.mark.parametrize("step", [1, -1])
def test_counter_ticks_at_tick_s_in_either_direction(step):
    w = world(speed=20.0)
    sim = ImuSimulator(w, seed=10, tick_s=2.5e-4, counter_step=step)
    port = serial.Serial(sim.start(), timeout=0.05)
    try:
        port.write(b"C")
        time.sleep(1.0)                          # 20 s simulated: the counter wraps (16.4 s)
        res = decode_buffer(stop_and_read(sim, port), final=True)
    finally:
        port.close()
        sim.stop()
    t = sim.truth.packets.arrays()["t_s"]
    m = fit_clock_model(unwrap_counter(res.samples.counter), t)
    # counter = floor((t - t_on) / tick): residuals are uniform within one tick
    assert m.tick_s == pytest.approx(step * 2.5e-4, rel=1e-4)
    assert m.residual_rms_s < 2.5e-4
