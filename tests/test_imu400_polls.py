"""Polled samples timed from when each G was sent (labkit.instruments.imu400_polls).

The requirement (issue: time matching by physics; docs/imu400.md, "Polled sample times"): a
polled sample's time is its G's send instant plus the unit's response delay, whatever the line,
an adapter or a busy host add to the reply; a reply later than a poll period, or one whose G was
never answered, is put on its own G or marked, never on the next one. The unit's response delay
is undocumented, so the simulator takes it as a parameter (`poll_latch_s`: the unit answers with
its newest sample that long after the G) and these tests sweep it with the reply's latency; the
GPS-IMU offset of a whole field run is tests/test_field_timing.py.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from labkit.core.units import ImuUnit
from labkit.instruments.imu400_polls import (PollMatcher, SendPairs, clock_model_from_polls,
                                             fit_clock_sends)
from labkit.instruments.protocols import PollSends
from labkit.sim.imu_link import ReadPattern
from test_imu400_timing import record

FS = 133.0                     # the unit's native rate
POLL_S = 0.05                  # 20 Hz polls
TICK_S = 1.0 / 7372.8
# The requirement: the GPS-IMU offset within 10 ms at real time on a loaded machine. In virtual
# time the machine adds nothing; the method's own error (the spread of the sample's age, which
# the delay's mean stands for, averaged over the record) must leave that budget to the machine:
# a tenth of it.
METHOD_TOL_S = 1e-3


# ---------------------------------------------------------------- which G a reply answers

def synthetic(n, *, latency=(0.0, 0.0), lag=None, unanswered=(), garbage_after=(), seed=1):
    """n polls of a unit that answers with its newest 133 Hz sample at the G (plus `lag`
    {G: s} for a unit slow to answer one), each reply reaching the host latency after; G's in
    `unanswered` draw no reply; 18 bytes of garbage follow the replies in `garbage_after`.
    Yields one read per arrival: (PollSends of the G's sent by then, offsets, counters, read
    time, the true G of each reply)."""
    rng = np.random.default_rng(seed)
    sent = np.arange(n) * POLL_S + rng.uniform(0, 0.004, n)        # a poller a little late
    lag = lag or {}
    replies = [g for g in range(n) if g not in set(unanswered)]
    t_sample = np.array([math.floor((sent[g] + lag.get(g, 0.0)) * FS) / FS for g in replies])
    arrive = np.maximum.accumulate(np.array([sent[g] + lag.get(g, 0.0) for g in replies])
                                   + rng.uniform(*latency, len(replies)))
    offsets, off = [], 0
    for g in replies:
        offsets.append(off)
        off += 18 + (18 if g in set(garbage_after) else 0)
    counter = np.floor(t_sample / TICK_S).astype(np.int64) + 10_000
    told = 0
    for t in np.unique(arrive):
        i = np.flatnonzero(arrive == t)
        upto = int(np.searchsorted(sent, t, side="right"))
        yield (PollSends(1, told, sent[told:upto], np.zeros(upto - told), -0.5 / FS,
                         1 / (FS * 12 ** 0.5), "test"),
               np.array(offsets)[i], counter[i], float(t), np.array(replies)[i], sent)
        told = upto


def match_all(n, **kw):
    m = PollMatcher(POLL_S)
    got, truth, own_all = [], [], []
    for polls, off, c, t, true_g, sent in synthetic(n, **kw):
        m.add(polls)
        s, own, _ = m.match(off, c, TICK_S, t)
        got.append(s)
        own_all.append(own)
        truth.append(sent[true_g])
    return m, np.concatenate(got), np.concatenate(own_all), np.concatenate(truth)


def test_a_reply_later_than_a_poll_period_is_put_on_its_own_g():
    m, got, own, truth = match_all(400, latency=(0.02, 0.14))
    assert m.stats.late > 100                  # many replies came after the next G went out
    assert own.all() and np.array_equal(got, truth)
    assert m.stats.marked == 0 and m.stats.unanswered == 0


def test_a_g_never_answered_moves_the_count_on_the_counters_word():
    """No byte comes for G 100 and G 250: the bytes alone would put every later reply on the
    G before its own. The counter marks the replies that disagree, then moves the count."""
    m, got, own, truth = match_all(400, latency=(0.0, 0.08), unanswered=(100, 250))
    assert np.array_equal(got[own], truth[own])          # none stamped from another G
    assert m.stats.resyncs == 2 and m.stats.unanswered == 2
    assert m.stats.marked <= 2 * 2                       # the replies before each move
    assert (~own).sum() == m.stats.marked


def test_bytes_that_are_not_the_units_do_not_move_the_count_for_good():
    m, got, own, truth = match_all(300, latency=(0.0, 0.03), garbage_after=(120,))
    assert np.array_equal(got[own], truth[own])
    assert m.stats.resyncs == 1 and (~own).sum() <= 2


def test_a_unit_slow_to_answer_one_g_is_marked_not_moved():
    """One reply 35 ms late from the unit itself (its sample taken late too): out of step with
    its G, so left unstamped; the count does not move and the next replies are their own."""
    m, got, own, truth = match_all(200, lag={80: 0.035, 150: 0.045})
    assert np.array_equal(got[own], truth[own])
    assert (~own).sum() == 2 and m.stats.resyncs == 0


# ---------------------------------------------------------------- the clock through the sends

def pairs(n=2000, delay_s=-0.5 / FS, shift_after=None, seed=2):
    rng = np.random.default_rng(seed)
    sent = np.arange(n) * POLL_S + rng.uniform(0, 0.003, n)
    t_sample = np.floor(sent * FS) / FS
    c = np.floor(t_sample / TICK_S + 1e-9)
    t = sent + delay_s
    if shift_after is not None:
        t[shift_after:] += POLL_S                        # replies put on the next G from here
    return c, t, sent + rng.uniform(0.002, 0.03, n), t_sample


def test_the_line_through_the_sends_gives_the_sample_times():
    c, t, r, truth = pairs()
    fit = fit_clock_sends(c, t, r, period_s=POLL_S, delay_sigma_s=1 / (FS * 12 ** 0.5))
    assert fit.accepted, fit.reason
    err = fit.offset_s + fit.tick_s * c - truth
    assert abs(np.median(err)) < METHOD_TOL_S
    assert abs(np.median(err)) < 2 * fit.uncertainty_s   # the stated 1 sigma covers it
    assert fit.latency_median_s > 0.005                  # the replies' latency, seen above it


def test_a_delay_set_too_late_is_refused():
    """A unit entry's poll_delay_s 40 ms too late puts the samples after their replies came."""
    c, t, r, _ = pairs(delay_s=0.040)
    fit = fit_clock_sends(c, t, r, period_s=POLL_S, delay_sigma_s=0.002)
    assert not fit.accepted and "poll_delay_s" in fit.reason


def test_replies_put_on_the_wrong_g_for_a_stretch_are_refused():
    c, t, r, _ = pairs(shift_after=1000)
    r = np.maximum(r, t + 0.001)
    fit = fit_clock_sends(c, t, r, period_s=POLL_S, delay_sigma_s=0.002)
    assert not fit.accepted
    assert "another G" in fit.reason or "wrong G" in fit.reason


def test_the_pairs_kept_stay_bounded_and_spread_over_the_record():
    p = SendPairs(capacity=64)
    n = 1000
    p.add(np.arange(n), np.arange(n) * 0.05, np.arange(n) * 0.05 + 0.01)
    c, t, r = p.arrays
    assert p.n <= 64 and c[0] == 0 and c[-1] > 0.9 * n
    assert np.ptp(np.diff(c)) == 0                       # evenly spread


def test_the_clock_model_says_its_method_and_uncertainty():
    m = PollMatcher(POLL_S)
    m.add(PollSends(1, 0, np.zeros(0), np.zeros(0), -0.00376, 0.00217, "assumed"))
    p = SendPairs()
    c, t, r, _ = pairs(200)
    p.add(c, t, r)
    doc = clock_model_from_polls(m, p)
    assert doc["method"] == "poll send time" and doc["applied_to_t_s"]
    assert doc["response_delay_s"] == -0.00376 and doc["response_delay_source"] == "assumed"
    assert 0.00217 <= doc["uncertainty_s"] < 0.003
    assert set(doc["polls"]) >= {"sent", "matched", "late", "marked", "unanswered", "resyncs"}


# ---------------------------------------------------------------- over the real stack

def record_polled(tmp_path, seconds, *, latch_s=0.0, pattern=ReadPattern(), unit=ImuUnit()):
    """seconds of 20 Hz polls of the simulated unit through the pty, the driver and the
    recorder into a session, in virtual time; the session, the simulator's truth, t0."""
    return record(tmp_path, seconds / 60, pattern=pattern, mode="polled", rate_hz=20.0, seed=3,
                  unit=unit, poll_latch_s=latch_s)


def time_error(s, truth, t0) -> np.ndarray:
    """Session time minus the true sample instant, by counter (a sample read twice: once)."""
    true_by_counter = dict(zip(truth["counter"].tolist(), truth["t_s"].tolist()))
    t_true = np.array([true_by_counter[int(c)] for c in s.imu.counter]) - t0
    return np.asarray(s.imu.t_s) - t_true


# (the unit's latch, the reply's latency, whether the units entry gives the unit's delay)
SWEEP = {
    "at once, newest sample": (0.0, ReadPattern(), False),
    "replies 10-30 ms late": (0.0, ReadPattern(0, 0, 0.010, 0.030), False),
    "replies 20-90 ms late (past the next G)": (0.0, ReadPattern(0, 0, 0.020, 0.090), False),
    "a fresh sample 4 ms after the G, entry says so": (0.004, ReadPattern(0, 0, 0.0, 0.02), True),
    "a fresh sample 12 ms after the G, unknown": (0.012, ReadPattern(0, 0, 0.0, 0.06), False),
}


@pytest.mark.e2e
@pytest.mark.parametrize("case", list(SWEEP))
def test_polled_sample_times_are_the_g_send_instant_plus_the_units_delay(tmp_path, case):
    latch, pattern, known = SWEEP[case]
    unit_mean_delay = latch - 0.5 / FS          # the newest sample at the latch: half a period
    unit = ImuUnit(poll_delay_s=unit_mean_delay) if known else ImuUnit()
    s, truth, t0 = record_polled(tmp_path, 30, latch_s=latch, pattern=pattern, unit=unit)
    cm = s.clock_model
    assert cm["method"] == "poll send time" and cm["applied_to_t_s"], cm.get("refused")
    assert s.imu.time_basis == "counter clock model"
    # what the model says: the times are off by what the entry gets wrong of the unit's delay
    predicted = cm["response_delay_s"] - unit_mean_delay
    err = time_error(s, truth, t0)
    assert abs(np.median(err) - predicted) < METHOD_TOL_S
    # every reply on its own G, none marked, whatever its latency
    polls = cm["polls"]
    assert polls["marked"] == 0 and polls["unanswered"] == 0
    assert polls["matched"] == len(s.imu.t_s)
    if pattern.latency_min_s > POLL_S - pattern.latency_max_s:
        assert polls["late"] > 0
    # the host time of each sample is its G's send instant plus the delay: within one native
    # period (the sample's age) of the truth, plus the entry's error
    t_host_err = np.asarray(s.imu.t_host_s) - (np.asarray(s.imu.t_s) - err)
    assert np.all(np.abs(t_host_err - predicted) <= 1.0 / FS + 1e-6)
