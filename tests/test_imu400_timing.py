"""Sample times from the unit's counter, against the simulator's truth, over the bench's unknowns:
the counter's tick (down to a wrap every 2 samples), direction and rollover, and the read
pattern (reads of 1-20 samples, latencies up to 100 ms, a USB latency timer).

The requirement (docs/imu400.md): no whole wrap added or lost, and sample times within 1 ms of
the truth once the read latency's floor (a constant no receive time can show: the least latency
any read had) is taken off. The sweeps feed the recorder's unwrapper and clock fit the
simulator's own counter and deliveries (labkit.sim.imu400.counter_values, labkit.sim.imu_link),
read by read, exactly as the reader hands them on; the last tests go the whole way, over the
pseudo-terminal, the lockstep hub and the driver into a session file.
"""
from __future__ import annotations

import math
from datetime import datetime, timezone

import numpy as np
import pytest

from labkit.instruments.imu400 import Imu400
from labkit.instruments.imu400_clock import (FLAG_AMBIGUOUS, CounterUnwrapper,
                                             fit_clock_envelope)
from labkit.procedure.acquisition import ImuAcquisition
from labkit.session.store import SessionStore
from labkit.session.writer import SessionWriter
from labkit.sim.imu400 import ImuSimulator, counter_values
from labkit.sim.imu_errors import ImuErrorModel
from labkit.sim.imu_link import Deliveries, ReadPattern
from labkit.testing import VirtualLab

FS = 133.0
DT = 1.0 / FS
WRAP_TICKS = 65536
TIME_TOL_S = 1e-3                  # the requirement: sample times to 1 ms


def tick_for(wrap_samples: float, rollover: int = WRAP_TICKS) -> float:
    """The tick that makes the counter roll over every wrap_samples samples."""
    return wrap_samples * DT / rollover


def reads(pattern: ReadPattern, n: int, seed: int, lost=()):
    """The simulator's deliveries of n samples: (sample indices, arrival) per read. `lost`:
    sample indices whose packet fails its checksum (its bytes stay in the stream)."""
    arrive = Deliveries(pattern, np.random.SeedSequence(seed), 0.0, FS).stream(np.arange(n))
    cut = np.flatnonzero(np.diff(arrive)) + 1
    gone = set(int(k) for k in lost)
    for a, b in zip(np.concatenate(([0], cut)), np.concatenate((cut, [n]))):
        k = np.array([i for i in range(a, b) if i not in gone], np.int64)
        if k.size:
            yield k, float(arrive[a])


def unwrap_stream(pattern, minutes, wrap_samples, step=1, rollover=WRAP_TICKS, seed=1,
                  lost=()):
    """Every read through the recorder's unwrapper, then its clock fit; the extended counter,
    the fitted sample times, the true ones and the least latency any read had."""
    n = int(minutes * 60 * FS)
    t_true = np.arange(n) * DT
    raw = counter_values(t_true, 0.0, tick_for(wrap_samples, rollover), 12345 % rollover, step,
                         rollover)
    u = CounterUnwrapper(DT, rollover=rollover)
    idx, ext, pc, pt, least = [], [], [], [], math.inf
    for k, t_rx in reads(pattern, n, seed, lost):
        e, _ = u.extend(raw[k], t_rx, offsets=18 * k)
        idx.append(k)
        ext.append(e)
        pc.append(e[-1])
        pt.append(t_rx)
        least = min(least, t_rx - t_true[k[-1]])
    idx, ext = np.concatenate(idx), np.concatenate(ext)
    fit = fit_clock_envelope(np.array(pc, float), np.array(pt))
    return u, fit, ext, fit.offset_s + fit.tick_s * ext.astype(float), t_true[idx], least


PATTERNS = {
    "single samples, 0-5 ms": ReadPattern(1, 1, 0.0, 0.005),
    "bursts 5-15, 10-80 ms": ReadPattern(5, 15, 0.010, 0.080),
    "bursts 1-20, 0-100 ms": ReadPattern(1, 20, 0.0, 0.100),
    "USB timer 16 ms, 0-30 ms": ReadPattern(1, 8, 0.0, 0.030, usb_latency_timer_s=0.016),
}
SWEEP = [(wrap, name) for wrap in (2, 3, 7, 52, 1183) for name in PATTERNS]


@pytest.mark.parametrize("wrap_samples,pattern", SWEEP)
def test_no_wrap_is_invented_and_times_hold_to_a_millisecond(wrap_samples, pattern):
    """Ten minutes of each counter speed under each read pattern (two of reads of one sample,
    which are ten times as many reads)."""
    minutes = 2 if pattern.startswith("single") else 10
    u, fit, ext, t_fit, t_true, least = unwrap_stream(PATTERNS[pattern], minutes, wrap_samples,
                                                      seed=wrap_samples)
    true_steps = np.diff(np.floor(t_true / tick_for(wrap_samples) + 1e-9))
    assert np.array_equal(np.diff(ext), true_steps), "a whole wrap added or lost"
    assert fit.accepted, fit.reason
    err = t_fit - t_true - least
    assert np.abs(err).max() < TIME_TOL_S
    assert u.stats.conflict_reads == 0


def test_an_hour_of_a_counter_wrapping_every_three_samples_read_in_bursts():
    """The must-show case: a wrap every 3 samples (22.6 ms), reads of 5-15 samples arriving
    10-80 ms after their last: every read fits more than one wrap count (the window of
    latencies is three wraps wide), the bytes and the nominal rate decide, the read is flagged,
    and over 478,800 samples not one wrap is invented."""
    u, fit, ext, t_fit, t_true, least = unwrap_stream(PATTERNS["bursts 5-15, 10-80 ms"], 60, 3,
                                                      seed=2026)
    true_steps = np.diff(np.floor(t_true / tick_for(3) + 1e-9))
    assert np.array_equal(np.diff(ext), true_steps)
    assert u.stats.ambiguous_reads >= 0.99 * u.stats.reads
    assert fit.accepted, fit.reason
    assert np.abs(t_fit - t_true - least).max() < TIME_TOL_S
    assert 0.010 <= least < 0.011          # the floor the times keep: the least latency seen


@pytest.mark.parametrize("step,rollover", [(-1, WRAP_TICKS), (1, 60000), (-1, 50000)])
def test_direction_and_rollover_are_the_units(step, rollover):
    """A counter counting down, or rolling over short of 2^16 (the station's units entry says
    where): its times come out right all the same."""
    u, fit, ext, t_fit, t_true, least = unwrap_stream(PATTERNS["bursts 5-15, 10-80 ms"], 5, 7,
                                                      step=step, rollover=rollover)
    assert fit.accepted, fit.reason
    assert np.abs(t_fit - t_true - least).max() < TIME_TOL_S


def test_packets_lost_to_bad_checksums_leave_their_bytes_and_no_wrap_is_missed():
    """With a wrap every 3 samples, losing 2 consecutive packets spans a whole wrap: only the
    byte gap can tell. Runs of 1 to 4 lost packets, inside reads and across them."""
    rng = np.random.default_rng(7)
    starts = rng.choice(np.arange(100, 40000), 120, replace=False)
    lost = np.concatenate([s + np.arange(rng.integers(1, 5)) for s in starts])
    u, fit, ext, t_fit, t_true, least = unwrap_stream(PATTERNS["bursts 5-15, 10-80 ms"], 5, 3,
                                                      lost=lost)
    assert fit.accepted, fit.reason
    assert np.abs(t_fit - t_true - least).max() < TIME_TOL_S
    assert u.stats.lost_intervals == len(np.unique(lost))


@pytest.mark.parametrize("wrap_samples,latency_max_s", [(1183, None), (52, 0.1)])
def test_a_long_silence_is_counted_from_the_receive_times(wrap_samples, latency_max_s):
    """Bytes lost whole (an overrun: the host did not read for 3 s) leave no gap to count: the
    receive time alone says how many wraps the step spans. With 8.9 s wraps and the default
    latency bound; and with 0.39 s wraps on a bench whose latency bound is known to be 0.1 s,
    where the window the receive times leave (the bound plus a quarter of it) is narrower than
    a wrap, so that every read's count is fixed by its receive time, the bytes only agreeing."""
    pattern = PATTERNS["bursts 5-15, 10-80 ms"]
    n = int(120 * FS)
    t_true = np.arange(n) * DT
    raw = counter_values(t_true, 0.0, tick_for(wrap_samples), 0)
    u = CounterUnwrapper(DT, **({} if latency_max_s is None else
                                {"latency_max_s": latency_max_s}))
    out, off = [], 0
    for k, t_rx in reads(pattern, n, 3):
        if 8000 <= k[0] < 8400:                  # 3 s of reads never arrive
            continue
        e, _ = u.extend(raw[k], t_rx, offsets=off + 18 * np.arange(k.size))
        off += 18 * k.size
        out.append((k, e))
    k = np.concatenate([a for a, _ in out])
    e = np.concatenate([b for _, b in out])
    assert np.array_equal(np.diff(e), np.diff(np.floor(t_true[k] / tick_for(wrap_samples)
                                                       + 1e-9)))
    if latency_max_s is not None:
        assert u.stats.ambiguous_reads == 0
        assert u.stats.conflict_reads >= 1         # the overrun: the bytes said one interval


def test_a_miscounted_counter_is_refused_and_says_why():
    """A whole wrap miscounted half way through an 8.9 s-wrap counter: no line lies within
    read latency of both halves, so the clock model is refused (the recorder then keeps the
    host's receive times) and the reason names the counter."""
    c = np.arange(0, 2000) * 55.4 * 10.0             # one read a 1/13 s, a few ms late
    t = c * tick_for(1183) + 0.003 + np.random.default_rng(1).uniform(0, 0.02, c.size)
    c[1000:] += WRAP_TICKS
    fit = fit_clock_envelope(c, t)
    assert not fit.accepted
    assert "counter was miscounted" in fit.reason


def test_a_restarted_unit_refuses_the_clock():
    """The unit restarted half way (its counter began again): the reads after it would have
    come before their samples, or the one line through both halves runs at a tick the byte
    count does not allow."""
    tick = tick_for(1183)
    c = np.arange(400) * 554.0
    t = c * tick + 0.005
    back = c.copy()
    back[200:] -= 150000.0                           # counted back: reads before their samples
    fit = fit_clock_envelope(back, t, nominal_tick_s=tick)
    assert not fit.accepted and "miscounted" in fit.reason
    jump = c.copy()
    jump[200:] += 3.0e5                              # counted on, once, far: another slope fits
    fit = fit_clock_envelope(jump, t, nominal_tick_s=tick)
    assert not fit.accepted and "off the" in fit.reason and "miscounted" in fit.reason
    assert fit_clock_envelope(c, t, nominal_tick_s=tick).accepted


# -- the whole way: pty, lockstep hub, driver, recorder, session --------------------------------

def record(tmp_path, minutes, *, wrap_samples=None, pattern, mode="continuous", rate_hz=FS,
           seed=5, unit=None, **sim_kw):
    """minutes of the simulated unit through the real stack into a session; the session and
    the simulator's truth. unit: the driver's units entry; sim_kw: the simulator's own."""
    lab = VirtualLab()
    if wrap_samples is not None:
        sim_kw["tick_s"] = tick_for(wrap_samples)
    sim = ImuSimulator(lab.world, errors=ImuErrorModel.white_only(), seed=seed, hub=lab.hub,
                       read_pattern=pattern, **sim_kw)
    path = sim.start()
    w = SessionWriter.create(tmp_path, start_utc=datetime.now(timezone.utc), procedure_name="t",
                             imu_serial=None, mounting_id="m", clock=lab.clock,
                             metadata={"stream_mode": mode, "nominal_rate_hz": rate_hz},
                             procedure_text="x", station_yaml="")
    try:
        with Imu400(path, clock=lab.clock, **({} if unit is None else {"unit": unit})) as imu:
            imu.set_scaled()
            t0 = lab.clock.now()
            rec = ImuAcquisition(w, lab.clock, t0, rate_hz, stats=lambda: imu.stats)
            imu.start_stream(rec, mode=mode, rate_hz=None if mode == "continuous" else rate_hz)
            for _ in range(int(minutes * 60)):
                lab.clock.sleep(1.0)        # the engine's looks: the deliveries come between
            imu.stop_stream()
            model = rec.close()
        w.set_clock_model(model)
        w.close("completed")
    finally:
        sim.stop()
        lab.close()
    truth = sim.truth.packets.arrays()
    return SessionStore.open(w.path), truth, t0


def true_times(s, truth, t0):
    first = int(np.flatnonzero(truth["counter"] == s.imu.counter[0])[0])
    return truth["t_s"][first:first + len(s.imu.t_s)] - t0, truth["arrive_s"] - truth["t_s"]


@pytest.fixture(scope="module")
def bursts(tmp_path_factory):
    return record(tmp_path_factory.mktemp("bursts"), 4, wrap_samples=3,
                  pattern=ReadPattern(5, 15, 0.010, 0.080))


@pytest.mark.e2e
def test_over_the_real_stack_no_wrap_is_invented_and_times_hold(bursts):
    s, truth, t0 = bursts
    t_true, latency = true_times(s, truth, t0)
    assert s.imu.time_basis == "counter clock model"
    steps = np.diff(s.imu.counter_ext)
    assert set(np.unique(steps)) <= {21845, 21846}      # 3 samples a wrap: 65536 / 3 ticks
    err = s.imu.t_s - t_true - latency.min()
    assert np.abs(err).max() < TIME_TOL_S
    assert s.timing["gaps"] == 0 and s.timing["backward"] == 0


@pytest.mark.e2e
def test_the_session_records_how_each_sample_was_timed(bursts):
    s, truth, t0 = bursts
    flags = s.imu.time_flag
    assert len(flags) == len(s.imu.t_s) and np.mean(flags == FLAG_AMBIGUOUS) > 0.99
    assert s.clock_model["applied_to_t_s"]
    t_true, latency = true_times(s, truth, t0)
    err = np.abs(s.imu.t_s - t_true - latency.min()).max()
    # the stated uncertainty is the order of the error beyond the latency floor
    assert err <= 3.0 * s.clock_model["uncertainty_s"]
    assert s.clock_model["unwrap"]["ambiguous_reads"] > 0
    assert s.timing["ambiguous_reads"] == s.clock_model["unwrap"]["ambiguous_reads"]


@pytest.mark.e2e
def test_one_seed_gives_the_same_deliveries(tmp_path):
    a, ta, _ = record(tmp_path / "a", 0.25, wrap_samples=7, pattern=ReadPattern(1, 20, 0, 0.1))
    b, tb, _ = record(tmp_path / "b", 0.25, wrap_samples=7, pattern=ReadPattern(1, 20, 0, 0.1))
    assert np.array_equal(ta["arrive_s"], tb["arrive_s"])
    assert np.array_equal(a.imu.counter_ext, b.imu.counter_ext)
    assert np.array_equal(a.imu.t_s, b.imu.t_s)


@pytest.mark.e2e
def test_a_polled_unit_is_timed_from_its_counter(tmp_path):
    """20 Hz polls answered 10-30 ms late: a packet the framing holds back (a 0xFF inside it)
    comes out of the next read, and its time is that of the read that brought it."""
    s, truth, t0 = record(tmp_path, 1, wrap_samples=30, mode="polled", rate_hz=20.0,
                          pattern=ReadPattern(0, 0, 0.010, 0.030))
    t_true, latency = true_times(s, truth, t0)
    assert s.imu.time_basis == "counter clock model"
    # a polled sample is the unit's latest: up to one native period older than the poll
    err = s.imu.t_s - t_true - latency.min()
    assert np.ptp(err) < TIME_TOL_S + DT


@pytest.mark.e2e
def test_a_polled_counter_too_fast_to_learn_is_refused_for_the_host_times(tmp_path):
    """A wrap every 3 native samples polled at 20 Hz: each poll spans 2.2 wraps, which no
    receive time can count without the tick. The clock model is refused, the session keeps the
    host's times and says why in its clock model and its log."""
    s, truth, t0 = record(tmp_path, 0.5, wrap_samples=3, mode="polled", rate_hz=20.0,
                          pattern=ReadPattern(0, 0, 0.010, 0.030))
    assert s.imu.time_basis == "host receive time"
    assert "counter_tick_s" in s.clock_model["refused"]
    assert any("clock model refused" in e.message and e.level == "warning" for e in s.events)
