"""Driver against the emulator over a real pty, in virtual time: the emulator produces its
samples as the lockstep clock advances, so every count below is exact and load-independent."""
from __future__ import annotations

import contextlib

import numpy as np
import pytest

from labkit.core.errors import LinkLost
from labkit.instruments.imu400 import Imu400
from labkit.instruments.imu400_codec import PACKET_LEN, decode_buffer, unwrap_counter
from labkit.core import earth
from labkit.instruments.imu400_codec import ClockModel
from labkit.procedure.acquisition import ClockPairs
from labkit.sim.imu400 import ImuFaults, ImuSimulator
from labkit.sim.imu_errors import ImuErrorModel
from labkit.sim.world import HeldGimbal
from labkit.testing import VirtualLab

FS = 133.0
ARW_DPS_RTS = 4.5 / 60.0          # deg/sqrt(s)
VRW_MPS2_RTS = 1.0 / 60.0         # m/s/sqrt(s)
K = 4.0                           # sigmas allowed on every statistical check


def make_lab(yaw_rate_dps=6.0) -> VirtualLab:
    return VirtualLab(gimbals={"outer": HeldGimbal(rate_dps=yaw_rate_dps), "middle": HeldGimbal(),
                               "inner": HeldGimbal()})


def chunk_pairs(chunks):
    """(unwrapped counter, receive time) of the last sample of each read: what a clock model
    is fitted to."""
    counter = unwrap_counter(cat(chunks, "counter"))
    ends = np.cumsum([len(c.samples) for c in chunks if len(c.samples)]) - 1
    return counter[ends], np.array([c.t_s for c in chunks if len(c.samples)])


def cat(chunks, name):
    parts = [getattr(c.samples, name) for c in chunks if len(c.samples)]
    return np.concatenate(parts)


@pytest.fixture(scope="module")
def continuous_run():
    """60 s of simulated time (3 s wall) of continuous output while the table turns at 6 deg/s."""
    lab = make_lab()
    sim = ImuSimulator(lab.world, errors=ImuErrorModel.white_only(), seed=21, hub=lab.hub)
    path = sim.start()
    chunks = []
    with Imu400(path, clock=lab.clock) as imu:
        ident = imu.identify()
        imu.set_scaled()
        t0 = lab.clock.now()
        imu.start_stream(chunks.append)
        # Looking once a second, as the engine does: in virtual time the stream's bytes reach
        # the host at the instants its participants wake (a silence watch costs no round).
        for _ in range(60):
            lab.clock.sleep(1.0)
        t1 = lab.clock.now()
        imu.stop_stream()
        pairs = ClockPairs()                 # what the recorder keeps of the reads
        for c, t in zip(*chunk_pairs(chunks)):
            pairs.add(int(c), float(t))
        model = ClockModel.from_dict(pairs.fit())
        stats, error = imu.stats, imu.error
    sim.stop()
    lab.close()
    return dict(sim=sim, world=lab.world, chunks=chunks, ident=ident, t0=t0, t1=t1, model=model,
                stats=stats, error=error)


def test_identify_over_the_pty(continuous_run):
    r = continuous_run
    assert r["ident"].serial == r["sim"].serial_number
    assert r["ident"].firmware == r["sim"].firmware


def test_continuous_sample_count_matches_simulated_duration(continuous_run):
    r = continuous_run
    n = r["stats"].good_packets
    assert r["error"] is None and r["stats"].bad_packets == 0 and r["stats"].skipped_bytes == 0
    assert n == sum(len(c.samples) for c in r["chunks"]) == len(r["sim"].truth.packets.arrays()["t_s"])
    # C at t0, G at t1 in virtual time: every internal sample in between, to the sample
    assert abs(n - FS * (r["t1"] - r["t0"])) <= 1


def test_raw_bytes_are_the_stream_and_decode_to_the_samples(continuous_run):
    r = continuous_run
    raw = b"".join(c.raw for c in r["chunks"])
    res = decode_buffer(raw, final=True)
    assert np.array_equal(res.samples.counter, cat(r["chunks"], "counter"))
    assert np.array_equal(res.samples.rate_dps, cat(r["chunks"], "rate_dps"))


def test_mean_yaw_rate_is_table_rate_plus_earth_rate_plus_bias(continuous_run):
    r = continuous_run
    rate = cat(r["chunks"], "rate_dps")
    lat = np.deg2rad(r["world"].site.latitude_deg)
    earth_z_dps = np.rad2deg(-earth.OMEGA_IE_RPS * np.sin(lat))    # w_ie^b z for z = Down
    expected = 6.0 + earth_z_dps + r["sim"].truth.bias_gyro_dps[2]
    sigma = ARW_DPS_RTS / np.sqrt(len(rate) / FS)                   # white noise over T seconds
    assert abs(rate[:, 2].mean() - expected) < K * sigma
    # x, y: bias only (the Earth-rate projection turns with the table; a whole turn cancels it
    # to within Omega/(2 pi) of a turn, far below sigma)
    b = r["sim"].truth.bias_gyro_dps
    assert np.all(np.abs(rate[:, :2].mean(0) - b[:2]) < K * sigma + 0.1 * np.rad2deg(earth.OMEGA_IE_RPS))


def test_static_accelerations_are_minus_g_plus_bias(continuous_run):
    r = continuous_run
    acc = cat(r["chunks"], "accel_mps2")
    site = r["world"].site
    g = earth.gravity_mps2(np.deg2rad(site.latitude_deg), site.height_m)
    expected = np.array([0.0, 0.0, -g]) + r["sim"].truth.bias_accel_mps2
    sigma = VRW_MPS2_RTS / np.sqrt(len(acc) / FS)
    assert np.all(np.abs(acc.mean(0) - expected) < K * sigma)


def test_clock_model_recovers_the_hidden_tick(continuous_run):
    r = continuous_run
    m = r["model"]
    tick = r["sim"].tick_s
    counter = unwrap_counter(cat(r["chunks"], "counter"))
    span = counter[-1] - counter[0]
    # the earliest-arriving read of each half second ends with a sample that left the unit at
    # most one internal period before it was read (the emulator produces samples as time
    # advances): that latency lies in [0, 1/FS), so the fitted line is within 1/FS of the truth
    # everywhere and its slope error over the span stays below 1/FS
    assert abs(m.tick_s - tick) * span < 1.0 / FS
    assert m.residual_rms_s < 1.0 / FS


def test_polled_at_20_hz():
    lab = make_lab(yaw_rate_dps=0.0)
    sim = ImuSimulator(lab.world, errors=ImuErrorModel.white_only(), seed=22, hub=lab.hub)
    chunks = []
    with Imu400(sim.start(), clock=lab.clock) as imu:
        lab.clock.sleep(0.1)                 # the unit has sampled something to answer with
        one = imu.get_packet()
        assert len(one) == 1 and abs(one.accel_mps2[0, 2] + 9.79) < 1.0
        t0 = lab.clock.now()
        imu.start_stream(chunks.append, mode="polled", rate_hz=20.0)
        lab.clock.sleep(10.0)
        t1 = lab.clock.now()
        imu.stop_stream()
        assert imu.stream_mode == "polled" and imu.error is None
    sim.stop()
    lab.close()
    counter = unwrap_counter(cat(chunks, "counter"))
    n = len(counter)
    assert n == len(sim.truth.packets.arrays()["t_s"]) - 1      # every G answered, once
    # polls at t0, t0 + 0.05, ... up to t1: exactly
    assert abs(n - 20.0 * (t1 - t0)) <= 1
    # each poll returns the newest internal sample: steps are 1/20 s to within one 1/133 s,
    # and the poller keeps a cumulative schedule, so the mean step is 1/20 s
    steps_s = np.diff(counter) * sim.tick_s
    assert np.median(steps_s) == pytest.approx(0.05, abs=1 / FS)
    assert np.mean(steps_s) == pytest.approx(0.05, abs=2 / FS / (n - 1) + 1e-3)
    assert np.all(steps_s >= 0)


def test_faults_corrupted_and_dropped_bytes_against_truth():
    lab = make_lab(yaw_rate_dps=0.0)
    faults = ImuFaults(corrupt_byte_rate=2e-3, drop_byte_rate=1e-3)
    sim = ImuSimulator(lab.world, errors=ImuErrorModel.white_only(), seed=23, faults=faults,
                       hub=lab.hub)
    chunks = []
    with Imu400(sim.start(), clock=lab.clock) as imu:
        imu.start_stream(chunks.append)
        lab.clock.sleep(20.0)
        imu.stop_stream()
        stats = imu.stats
    sim.stop()
    lab.close()
    log = sim.truth.packets.arrays()
    raw = b"".join(c.raw for c in chunks)
    lens = PACKET_LEN - log["dropped_bytes"].astype(int)
    starts = np.concatenate(([0], np.cumsum(lens)[:-1]))
    assert starts[-1] + lens[-1] == len(raw)
    intact = (log["corrupted_bytes"] == 0) & (log["dropped_bytes"] == 0)
    res = decode_buffer(raw, final=True)
    out = set(res.offsets.tolist())
    assert res.stats == stats and stats.bad_packets > 0
    # G1: every emitted packet is a valid window; a damaged packet is never emitted as itself
    arr = np.frombuffer(raw, np.uint8)
    win = np.lib.stride_tricks.sliding_window_view(arr, PACKET_LEN)
    valid = set(np.flatnonzero((win[:, 0] == 0xFF)
                               & ((win[:, 1:17].sum(1) & 0xFF) == win[:, 17])).tolist())
    assert out <= valid
    damaged_sum_changed = ~intact & (log["dropped_bytes"] == 0)
    assert not out & set(starts[damaged_sum_changed & (log["corrupted_bytes"] == 1)].tolist())
    # G3: intact packets followed by intact packets are recovered unless a chain-confirmed
    # false window overlaps them
    good = set(starts[intact].tolist())
    for i in np.flatnonzero(intact[:-1] & intact[1:]):
        s = int(starts[i])
        if s not in out:
            assert any(v not in good and abs(v - s) < PACKET_LEN and v + PACKET_LEN in valid
                       for v in valid)
    assert len(out & good) >= intact.sum() - 2
    decoded_counters = cat(chunks, "counter")
    assert np.isin(decoded_counters, log["counter"]).mean() > 0.99


@contextlib.contextmanager
def streaming(seed, link_timeout_s):
    """A unit streaming on a still table, in virtual time: (lab, sim, imu, chunks, errors)."""
    lab = make_lab(yaw_rate_dps=0.0)
    sim = ImuSimulator(lab.world, seed=seed, hub=lab.hub)
    errors, chunks = [], []
    imu = Imu400(sim.start(), clock=lab.clock, link_timeout_s=link_timeout_s)
    try:
        imu.open()
        imu.start_stream(chunks.append, on_error=errors.append)
        yield lab, sim, imu, chunks, errors
        imu.stop_stream()
    finally:
        imu.close()
        sim.stop()
        lab.close()


@pytest.mark.parametrize("fault", ["link_loss_at_s", "close_port_at_s"])
def test_link_loss_sets_error_and_calls_on_error_once(fault):
    with streaming(24, 0.3) as (lab, sim, imu, chunks, errors):
        t_fault = lab.clock.now() + 4.0
        sim.faults = ImuFaults(**{fault: t_fault})
        lab.clock.sleep(3.9)
        assert imu.error is None
        lab.clock.sleep(1.0)                 # the reader's deadline passes 0.3 s after the fault
        assert isinstance(imu.error, LinkLost) and imu.port in str(imu.error)
        assert errors == [imu.error]
        n = sum(len(c.samples) for c in chunks)
        assert abs(n - FS * 4.0) <= 2        # every sample up to the fault, none after


def test_a_talking_stream_costs_no_round_of_its_own_and_silence_is_seen_on_time():
    """The reader's 0.25 s silence watch stops the clock only when the line will be quiet: a
    host that looks once a second gets one read of the whole second per look (not four rounds a
    second), and a line silenced by a fault is called lost exactly the link timeout after it."""
    with streaming(25, 0.25) as (lab, sim, imu, chunks, errors):
        ticks0 = lab.hub.ticks
        for _ in range(10):
            lab.clock.sleep(1.0)
        assert imu.error is None
        # one round per look, give or take the first sample instant; a watch that cost a round
        # would make it 4 per second
        assert lab.hub.ticks - ticks0 <= 12, lab.hub.ticks - ticks0
        reads = [c for c in chunks if len(c.samples)]
        assert all(abs(len(c.samples) - FS) <= 1 for c in reads[1:]), [len(c.samples) for c in reads]
        t_fault = lab.clock.now() + 0.4
        sim.faults = ImuFaults(link_loss_at_s=t_fault)
        lab.clock.sleep(0.4 + 0.24)
        assert imu.error is None
        lab.clock.sleep(0.02)                # the watch expires 0.25 s after the last byte
        assert isinstance(imu.error, LinkLost) and errors == [imu.error]
        # the last read is at the fault's own instant
        assert chunks[-1].t_s == pytest.approx(t_fault, abs=1e-9)
