"""Day-long records in flat memory: what the recorder keeps does not grow with the record, a long
session is read in blocks, its static segments are reduced to averaged increments that agree
with the full-rate filter, and the report's Allan deviation and interval statistics come out
the same streamed as in memory."""
import dataclasses
import math
from datetime import datetime, timezone

import allantools
import numpy as np
import pytest

import labkit.calib.run as calib_run
import labkit.flows.calibrate as calibrate_flow
from labkit.testing import synth
from labkit.calib.data import Segment, calib_input
from labkit.calib.filter import _KERNEL_ARGS, FilterConfig, calibrate, filter_problem
from labkit.calib.reduce import StaticReducer, reduce_input
from labkit.instruments.acutrol import SENT_KEEP, Acl3000
from labkit.nav import kernels
from labkit.procedure.acquisition import ClockPairs
from labkit.procedure.memtrace import MemoryTrace
from labkit.report.allan_long import (allan_octave, frequency_to_phase, long_allan_set,
                                      oadev_phase, octave_factors)
from labkit.report.build import ReportOptions, build_report, data_quality
from labkit.report.long_record import decimated
from labkit.session.store import LazyImu, SessionStore
from labkit.session.writer import SessionWriter
from labkit.testing import ProtocolScript, StepClock, tcp_reply

START = datetime(2026, 12, 14, 16, 0, tzinfo=timezone.utc)
STATION = ("site: {name: LABSIM, latitude_deg: -23.21132308, longitude_deg: -45.8591761, "
           "height_m: 641.2032368}\nimu: {native_rate_hz: 133.0}\n")
FS = 133.0
TICK_S = 1.0 / FS


def write_static(out, seconds=300.0, seed=4, rate_hz=FS, gap_s=0.0):
    """A static 133 Hz session with injected biases, sample times from a clock model; with
    gap_s, a second static segment starts gap_s after the first ends (the table moving)."""
    data, truth = synth.make_session(seconds, rate_hz, (0.01, -0.02, 0.03), (0.1, -0.2, 0.3),
                                     4.5 / 60, 1.0 / 60, seed=seed)
    w = SessionWriter.create(out, start_utc=START, procedure_name="p", imu_serial=1,
                             mounting_id="M1", procedure_text="steps: []\n", station_yaml=STATION,
                             metadata={"stream_mode": "continuous", "nominal_rate_hz": rate_hz})
    n = len(data.t_s)
    latency = 0.002 + 0.001 * np.random.default_rng(seed).random(n)
    w.append_imu(data.t_s + latency, np.arange(n) % 65536, np.arange(n), data.rate_dps,
                 data.accel_mps2, 30.0 + 0.001 * np.arange(n) / rate_hz)
    t0, t1 = float(data.t_s[0]), float(data.t_s[-1])
    if gap_s:
        mid = 0.5 * (t0 + t1)
        w.add_segment("first", "static", 0, t0, mid - 0.5 * gap_s)
        w.add_segment("second", "static", 1, mid + 0.5 * gap_s, t1)
    else:
        w.add_segment("static", "static", 0, t0, t1)
    w.set_clock_model({"tick_s": 1.0 / rate_hz, "offset_s": 0.0, "applied_to_t_s": True})
    w.close("completed", "done")
    return w.path, truth


# -- the recorder's own memory ------------------------------------------------------------------
def test_clock_pairs_hold_a_fixed_number_and_keep_the_least_latency_read():
    """A day of reads through a capacity of 64 pairs: the bins widen instead of the arrays, each
    kept pair is the earliest-arriving read of its (wider) bin, and the fitted clock is the one a
    keep-everything fit finds (both robust fits of the same lower envelope)."""
    rng = np.random.default_rng(3)
    reads_per_s = 2.0
    n = int(6 * 3600 * reads_per_s)
    c = np.cumsum(rng.integers(50, 80, n))                        # counter at each read's end
    t_emit = 12.5 + TICK_S * c
    t_rx = t_emit + 0.001 + rng.exponential(0.004, n)             # one-sided read latency
    small, big = ClockPairs(capacity=64), ClockPairs(capacity=1 << 20)
    for ci, ti in zip(c.tolist(), t_rx.tolist()):
        small.add(ci, ti)
        big.add(ci, ti)
    assert small.n <= 64 and big.n > 64 * 100
    assert small.bin_s > 100.0                                    # merged many times
    # each kept pair is the least-latency read of a bin of ~1000 reads: among the lowest 1 % of
    # all (a bin's minimum misses that with probability 0.99^1000 = 4e-5)
    lat = t_rx - TICK_S * c
    kept_lat = (small.t_rx_s - TICK_S * small.counter)[small._head:small.n - 1]
    assert np.all(kept_lat <= np.quantile(lat, 0.01))
    a, b = small.fit(), big.fit()
    assert a["applied_to_t_s"] and b["applied_to_t_s"]
    # even reads with 20 ms of latency each would give the tick to 20 ms / 6 h = 1e-6
    assert abs(a["tick_s"] / TICK_S - 1) < 1e-6 and abs(b["tick_s"] / TICK_S - 1) < 1e-6
    assert "per " in a["basis"] and a["basis"] != b["basis"]


def test_the_acl_line_log_keeps_only_the_latest_lines():
    pairs = [(f":Mode:Off {1 + k % 3}\n".encode(), tcp_reply("OK")) for k in range(3 * SENT_KEEP)]
    script = ProtocolScript(pairs)
    drv = Acl3000("TCPIP0::127.0.0.1::9878::SOCKET", framing="tcp", clock=StepClock(),
                  resource_manager=script.resource_manager())
    drv.open()
    for k in range(3 * SENT_KEEP):
        drv.send([f":Mode:Off {1 + k % 3}"])
    script.assert_done()
    assert SENT_KEEP <= len(drv.sent) <= 2 * SENT_KEEP
    assert drv.sent[-1] == f":Mode:Off {1 + (3 * SENT_KEEP - 1) % 3}"


def test_memory_trace_is_fixed_in_size_and_counts_growth_after_the_first_minute():
    m = MemoryTrace(every_s=1.0, capacity=16)
    for t in np.arange(0.0, 3600.0, 0.25):
        m.maybe_sample(float(t))
    d = m.to_dict()
    assert len(d["t_s"]) <= 16 and d["every_s"] >= 3600 / 16
    assert 60.0 <= d["settled_t_s"] < 90.0 and d["growth_after_settle_mb"] >= 0.0
    assert d["t_s"] == sorted(d["t_s"])


def test_the_write_chunk_cache_holds_two_of_the_largest_chunk():
    from labkit.session import layout as L
    from labkit.session.writer import WRITE_CHUNK_CACHE_BYTES

    largest = max(t.chunk_rows * np.dtype(c.dtype).itemsize * (c.width or 1)
                  for t in L.TABLES + L.GPS_TABLES for c in t.columns)
    assert 2 * largest <= WRITE_CHUNK_CACHE_BYTES <= 1 << 20


# -- reading a long session -----------------------------------------------------------------------
def test_lazy_imu_reads_what_the_eager_session_holds(tmp_path):
    path, _ = write_static(tmp_path, seconds=60.0)
    eager = SessionStore.open(path).imu
    lazy = SessionStore.open(path, lazy_imu=True).imu
    assert isinstance(lazy, LazyImu) and len(lazy) == len(eager) and lazy.time_basis == eager.time_basis
    blocks = list(lazy.blocks(1000, columns=("rate_dps", "accel_mps2", "temp_c")))
    assert [b.start for b in blocks] == list(range(0, len(eager), 1000))
    for name in ("t_s", "rate_dps", "accel_mps2", "temp_c"):
        assert np.array_equal(np.concatenate([getattr(b, name) for b in blocks]),
                              getattr(eager, name)), name
    assert np.array_equal(lazy.column("accel_mps2", axis=2, start=10, stop=500),
                          eager.accel_mps2[10:500, 2])
    streamed = list(SessionStore.iter_imu(path, 4096))
    assert np.array_equal(np.concatenate([b.t_s for b in streamed]), eager.t_s)


# -- the reduction ------------------------------------------------------------------------------
def test_the_reducer_is_the_same_whatever_the_block_sizes_and_keeps_the_integral():
    data, _ = synth.make_session(120.0, FS, (0.01, 0, 0), seed=1)
    data.segments = [Segment("a", "static", 0.0, 50.0), Segment("b", "static", 55.0, 120.0)]
    one = reduce_input(data, 0.25)
    r = StaticReducer(data.segments, 0.25, FS)
    rng = np.random.default_rng(0)
    i = 0
    while i < len(data.t_s):
        k = int(rng.integers(1, 700))
        r.add(data.t_s[i:i + k], data.rate_dps[i:i + k], data.accel_mps2[i:i + k])
        i += k
    many = r.result(data.site, FS, {})
    assert np.array_equal(one.t_s, many.t_s) and np.array_equal(one.hold, many.hold)
    assert np.array_equal(one.r_weight, many.r_weight)
    assert np.allclose(one.accel_mps2, many.accel_mps2, rtol=0, atol=1e-12)
    # inside each segment the held means integrate to the full-rate filter's trapezoid integral
    for lo, hi in ((0.0, 50.0), (55.0, 120.0)):
        raw = (data.t_s >= lo) & (data.t_s <= hi)
        rows = one.hold & (one.t_s >= lo) & (one.t_s <= hi)
        dt = np.diff(one.t_s, prepend=np.nan)
        for y_raw, y_red in ((data.accel_mps2, one.accel_mps2), (data.rate_dps, one.rate_dps)):
            held = (y_red[rows] * dt[rows, None]).sum(0)
            assert np.allclose(held, np.trapezoid(y_raw[raw], data.t_s[raw], axis=0),
                               rtol=1e-12, atol=1e-12)
    assert ((one.t_s > 50.0) & (one.t_s < 55.0)).sum() > 600      # the gap passes through
    # every covered sample's update is accounted for once; the gap has none
    covered = ((data.t_s <= 50.0) | (data.t_s >= 55.0)).sum()
    assert one.r_weight.sum() == covered
    assert one.meta["reduction"]["samples_represented"] == len(data.t_s)


def test_the_held_filter_loop_is_the_plain_one_without_holds_and_matches_numpy():
    data, _ = synth.make_session(20.0, FS, (0.01, -0.02, 0.03), (0.1, -0.2, 0.3), seed=2)
    pb = filter_problem(data, FilterConfig())
    args = [pb[k] for k in _KERNEL_ARGS]
    plain = kernels.run_filter(*args)
    held = kernels.run_filter_held(*args, np.zeros(len(pb["t"]), bool), np.ones(len(pb["t"])))
    for a, b in zip(plain, held):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    # the numpy twin on a short averaged record, compared as test_calib_spkf compares them
    short, _ = synth.make_session(10.0, FS, (0.01, -0.02, 0.03), (0.1, -0.2, 0.3), seed=2)
    cfg = FilterConfig(static_average_s=0.25, max_history_rows=50)
    a = calibrate(short, cfg)
    b = calibrate(short, dataclasses.replace(cfg, engine="numpy"))
    sd = np.sqrt(np.diag(b.final_covariance))
    assert np.max(np.abs(a.final_state - b.final_state) / sd) < 1e-7
    assert (np.abs(a.final_covariance - b.final_covariance) / np.outer(sd, sd)).max() < 1e-7
    assert a.n_updates == b.n_updates == 1 + math.ceil((len(short.t_s) - 1) / 33)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_reduced_static_record_agrees_with_the_full_rate_filter(seed):
    """10 min at 133 Hz with injected biases, filtered at full rate and reduced to 0.25 s means.

    Both estimate the truth (4 sigma). Sigmas: the reduction's one loss is the tilt that
    random-walks between two attitude updates; through g it adds to each interval's velocity
    increment g times the integral of the tilt over the interval, of variance between
    (g ARW)^2 T^3 / 12 (the tilt pinned at both ends: a Brownian bridge) and (g ARW)^2 T^3 / 3
    (pinned at the start only). Against the VRW^2 T of the increment itself, the horizontal
    accelerometer biases' variance grows by a fraction between r / 12 and r / 3 with
    r = (g ARW T / VRW)^2 = 0.037 at T = 0.25 s (0.3 % to 1.2 %, sigmas 0.15 % to 0.6 %); the
    vertical bias and the gyro drifts do not see the tilt to first order: 0.2 %. The fraction is
    a T^2 law, checked at T = 0.5 s too. Estimates: if the full-rate filter is efficient (its
    accelerometer sigmas are VRW / sqrt(duration), the bound for a constant in white noise), the
    two estimates differ with variance sigma_r^2 - sigma_f^2 (Hausman); with a floor of
    0.03 sigma_f for what that leaves out (the gyro sigmas are at no known bound; the attitude
    updates are spread differently in time, which moves the gyro estimates by ~0.01 sigma); 4 of those.
    """
    rng = np.random.default_rng(100 + seed)
    ba, bg = synth.random_biases(rng, 0.03, 0.2)
    data, truth = synth.make_session(600.0, FS, ba, bg, seed=seed)
    full = calibrate(data, FilterConfig())
    red = calibrate(data, FilterConfig(static_average_s=0.25))
    half = calibrate(data, FilterConfig(static_average_s=0.5))
    assert red.n_samples == full.n_samples == len(data.t_s)
    assert red.n_updates < full.n_updates / 30
    # The derivation is about the noise: the sigmas without the mounting's share (the simulated
    # records have no mounting error, and the mounting term is the same in both filters).
    for est, sd, est_r, sd_r, true in (
            (full.accel_bias_mps2, full.accel_bias_noise_sigma_mps2, red.accel_bias_mps2,
             red.accel_bias_noise_sigma_mps2, truth.accel_bias_mps2),
            (full.gyro_drift_dps, full.gyro_drift_noise_sigma_dps, red.gyro_drift_dps,
             red.gyro_drift_noise_sigma_dps, truth.gyro_drift_dps)):
        assert np.all(np.abs(est - true) < 4 * sd) and np.all(np.abs(est_r - true) < 4 * sd_r)
        ratio = sd_r / sd
        hausman = np.sqrt(np.maximum(ratio ** 2 - 1, 0.03 ** 2))
        assert np.all(np.abs(est_r - est) < 4 * hausman * sd)
    g, arw, vrw = 9.79, math.radians(4.5 / 60), 1.0 / 60
    for res, T in ((red, 0.25), (half, 0.5)):
        r = (g * arw * T / vrw) ** 2
        excess = (res.accel_bias_noise_sigma_mps2 / full.accel_bias_noise_sigma_mps2) ** 2 - 1
        assert np.all((r / 12 <= excess[:2]) & (excess[:2] <= r / 3)), (T, excess / r)
        others = np.r_[res.accel_bias_noise_sigma_mps2[2] / full.accel_bias_noise_sigma_mps2[2],
                       res.gyro_drift_noise_sigma_dps / full.gyro_drift_noise_sigma_dps]
        assert np.all(np.abs(others - 1) < 0.002 * (T / 0.25) ** 2), (T, others)
    assert any("averaged over 0.25 s" in n for n in red.notes)


def test_a_long_session_is_streamed_reduced_and_the_same_as_in_memory(tmp_path, monkeypatch):
    """The streamed path (a LazyImu through StaticReducer in blocks) gives the numbers the
    in-memory reduction of the same samples gives; the configuration says it was reduced."""
    path, truth = write_static(tmp_path, seconds=300.0, gap_s=20.0)
    eager = SessionStore.open(path)
    cfg = FilterConfig(static_average_s=calib_run.STATIC_AVERAGE_S)
    ref = calibrate(calib_input(eager), cfg)
    monkeypatch.setattr(calib_run, "LONG_RECORD_SAMPLES", 10_000)
    monkeypatch.setattr("labkit.session.store.IMU_BLOCK_SAMPLES", 4099)
    session = calibrate_flow.open_for_calibration(path)
    assert isinstance(session.imu, LazyImu)
    assert calib_run.config_for_session(session).static_average_s == calib_run.STATIC_AVERAGE_S
    res = calibrate_flow.calibrate_session(path, reuse=False)
    assert res.config["static_average_s"] == calib_run.STATIC_AVERAGE_S
    assert res.n_samples == ref.n_samples
    np.testing.assert_allclose(res.accel_bias_mps2, ref.accel_bias_mps2, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.gyro_drift_dps, ref.gyro_drift_dps, rtol=0, atol=1e-9)
    assert np.all(np.abs(res.accel_bias_mps2 - truth.accel_bias_mps2) < 4 * res.accel_bias_sigma_mps2)


def test_free_integration_is_not_compared_over_a_long_record(tmp_path, monkeypatch):
    from labkit.core.errors import SessionError

    path, _ = write_static(tmp_path, seconds=60.0)
    monkeypatch.setattr(calib_run, "LONG_RECORD_SAMPLES", 1000)
    with pytest.raises(SessionError, match=r"h; the free-integration comparison is for records up"):
        calibrate_flow.compare_integration_session(path)


def test_a_session_below_the_threshold_is_read_as_before(tmp_path):
    path, _ = write_static(tmp_path, seconds=30.0)
    s = calibrate_flow.open_for_calibration(path)
    assert isinstance(s.imu.t_s, np.ndarray) and not isinstance(s.imu, LazyImu)
    assert calib_run.config_for_session(s).static_average_s is None


# -- the report's numbers, streamed ---------------------------------------------------------------
def test_compiled_overlapping_deviation_is_allantools_oadev():
    rng = np.random.default_rng(5)
    y = rng.standard_normal(50_000) + np.cumsum(rng.standard_normal(50_000)) * 1e-3
    m = octave_factors(len(y), FS)
    tau, ad, _, ns = allantools.oadev(y, rate=FS, data_type="freq", taus=m / FS)
    phase = frequency_to_phase(y, FS)
    assert np.array_equal(phase, allantools.frequency2phase(y, FS))
    dev, n = oadev_phase(phase, m, FS)
    assert np.allclose(tau, m[:len(tau)] / FS)
    assert np.allclose(dev[:len(ad)], ad, rtol=1e-12, atol=0) and np.array_equal(n[:len(ns)], ns)
    assert 1 in m and round(FS) in m and m.max() <= len(y) // 4


def test_white_noise_deviation_at_octave_taus_is_sigma_over_root_m():
    """For white rate noise sigma(tau = m tau0) = s / sqrt(m). Where the record holds at least
    100 clusters the noise type read from the local slope is reliable, and so is the 1-sigma
    confidence interval (Greenhall's EDF): the exact value lies within 4 of its half-widths."""
    rng = np.random.default_rng(9)
    s, n = 0.1, 400_000
    c = allan_octave(s * rng.standard_normal(n), FS, sensor="gyro", axis="x", unit="deg/s")
    expected = s / np.sqrt(c.tau_s * FS)
    many = c.tau_s * FS <= n / 100
    assert many.sum() >= 12
    half = np.where(c.adev > expected, c.adev - c.lo, c.hi - c.adev)[many]
    assert np.all(np.abs(c.adev - expected)[many] < 4 * half)
    assert abs(c.coefficients["angle_random_walk_dps_rtHz"] / (s / math.sqrt(FS)) - 1) < 0.02


def test_long_allan_set_and_interval_statistics_match_the_in_memory_ones(tmp_path):
    path, _ = write_static(tmp_path, seconds=120.0)
    eager = SessionStore.open(path)
    lazy = SessionStore.open(path, lazy_imu=True)
    streamed = long_allan_set(lazy.imu, 0, len(lazy.imu), path)
    for sensor, col in (("gyro", "rate_dps"), ("accel", "accel_mps2")):
        for i, cv in enumerate(streamed[sensor]):
            ref = allan_octave(getattr(eager.imu, col)[:, i], streamed["rate_hz"], sensor=sensor,
                               axis=cv.axis, unit=cv.unit)
            assert np.array_equal(cv.tau_s, ref.tau_s) and np.allclose(cv.adev, ref.adev, rtol=1e-12)
    opts = ReportOptions(progress=False)
    a = data_quality(eager.imu, eager.quality, eager.clock_model, FS, "completed", opts)
    b = data_quality(lazy.imu, lazy.quality, lazy.clock_model, FS, "completed", opts)
    assert a.keys() == b.keys()
    for k, v in a.items():
        if isinstance(v, float):
            assert math.isclose(v, b[k], rel_tol=1e-9, abs_tol=1e-12), k
        else:
            assert v == b[k], k
    t, temp = decimated(lazy.imu, "temp_c", 100)
    assert len(t) <= 100 and np.all(np.diff(t) > 0)
    k = math.ceil(len(eager.imu) / 100)                   # consecutive runs of k samples
    assert math.isclose(temp[0], eager.imu.temp_c[:k].mean(), rel_tol=1e-12)
    assert np.allclose(temp, 30.0 + 0.001 * t, rtol=0, atol=1e-9)     # the written linear trend


def test_report_of_a_long_session_streams_it(tmp_path, monkeypatch):
    path, _ = write_static(tmp_path / "s", seconds=200.0)
    monkeypatch.setattr(calib_run, "LONG_RECORD_SAMPLES", 10_000)
    index = build_report([path], tmp_path / "rep", options=ReportOptions(progress=False, workers=1))
    import json
    doc = json.loads((tmp_path / "rep" / "summary.json").read_text())
    s = doc["sessions"][0]
    assert s["calibration"]["config"]["static_average_s"] == calib_run.STATIC_AVERAGE_S
    assert "not computed for a record" in s["integration_error"]
    taus = s["allan"]["gyro"][0]["tau_s"]
    assert np.allclose(np.diff(np.log2([t for t in taus if abs(t - 1.0) > 1e-9])), 1.0)
    assert s["quality"]["ok"] and index.endswith("index.html")
