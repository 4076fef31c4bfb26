"""Convergence against the final sigma band, short records, warm starts."""
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from labkit.calib.data import RecordCompleteness, planned_record_s, record_completeness
from labkit.calib.filter import FilterConfig, calibrate
from labkit.calib.result import CalibResult
from labkit.flows.calibrate import load_warm_start
from labkit.testing.synth import make_session
from labkit.core.errors import SessionError
from labkit.session.store import SegmentRecord

ARW, VRW = 4.5 / 60.0, 1.0 / 60.0
BA, BG = (-0.013, 0.055, -0.011), (0.17, 0.14, 0.35)
WIDE = FilterConfig(accel_bias_sigma0_mps2=0.06, gyro_drift_sigma0_dps=0.5)
APPENDIX_A = FilterConfig(accel_bias_sigma0_mps2=None, gyro_drift_sigma0_dps=None)


def _inside_after(r: CalibResult, t_c: float, scale: float = 1.0) -> bool:
    h = r.history
    t = h["t_s"] - h["t_s"][0]
    est = np.hstack([h["accel_bias_mps2"], h["gyro_drift_dps"]])
    sd = np.hstack([h["accel_bias_sigma_mps2"], h["gyro_drift_sigma_dps"]])
    band = r.convergence["band_sigmas"] * sd[-1] * scale
    return bool(np.all(np.abs(est[t >= t_c] - est[-1]) <= band))


def test_convergence_is_the_time_the_estimates_stay_in_the_final_sigma_band():
    data, _ = make_session(120.0, 20.0, BA, BG, ARW, VRW, seed=1)
    r = calibrate(data, WIDE)
    c = r.convergence
    assert c["reached"] and c["time_s"] == r.convergence_time_s
    assert c["band"] == "the final 1-sigma of this record" and c["band_sigmas"] == 3.0
    assert _inside_after(r, r.convergence_time_s)
    t = r.history["t_s"] - r.history["t_s"][0]
    earlier = t[t < r.convergence_time_s]
    assert earlier.size and not _inside_after(r, earlier[-1])   # one row earlier it was not


def test_a_record_that_ends_before_the_estimates_settle_has_not_converged():
    """The appendix-A prior (0.005 deg/s) holds a 0.35 deg/s drift back for minutes: the
    estimate is still creeping when a 120 s record ends."""
    data, _ = make_session(120.0, 20.0, BA, BG, ARW, VRW, seed=1)
    r = calibrate(data, APPENDIX_A)
    assert r.convergence_time_s is None and not r.convergence["reached"]
    assert "the record ends before" in r.convergence["reason"]
    assert "convergence: not reached (" in r.summary_table()


def test_a_short_record_is_held_to_the_band_of_the_planned_record():
    """Stopped at 60 s of a planned 240 s: the band is the planned record's final sigma,
    sigma(60 s) x sqrt(60 / 240), so the estimates need longer to be inside it."""
    data, _ = make_session(60.0, 20.0, BA, BG, ARW, VRW, seed=2)
    own = calibrate(data, WIDE)
    data.meta["record"] = RecordCompleteness("interrupted", 60.0, 240.0, 0.9, False,
                                             "run interrupted").to_dict()
    short = calibrate(data, WIDE)
    assert "planned 240 s record" in short.convergence["band"]
    np.testing.assert_array_equal(short.accel_bias_mps2, own.accel_bias_mps2)
    assert short.convergence["reached"]              # 41 s against 10 s for this seed
    assert short.convergence_time_s > own.convergence_time_s
    assert _inside_after(short, short.convergence_time_s, scale=0.5)
    assert any(n.startswith("incomplete record: run interrupted") for n in short.notes)
    assert short.record["fraction"] == 0.25


def _session(procedure_text, segments, t_last, status="completed", reason=""):
    return SimpleNamespace(procedure_text=procedure_text, segments=segments, status=status,
                           reason=reason, imu=SimpleNamespace(t_s=np.array([0.0, t_last])))


PROC = """name: p
steps:
  - servo: on
  - imu: {mode: continuous}
  - warmup: {duration_s: 30}
  - record: {duration_s: 600, label: static}
  - record: {duration_s: 60, label: again}
"""


def _seg(label, kind, t0, t1):
    return SegmentRecord(label, kind, 0, t0, t1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def test_record_completeness_counts_what_the_procedure_asked():
    assert planned_record_s(_session(PROC, (), 0.0)) == 660.0
    done = record_completeness(_session(PROC, (_seg("warmup", "warmup", 0, 30),
                                               _seg("static", "static", 30, 630),
                                               _seg("again", "static", 630, 690)), 690.0))
    assert done.complete and done.recorded_s == 660.0 and done.fraction == 1.0
    # Ctrl-C 136 s into the first record: the open segment ends with the last sample
    cut = record_completeness(_session(PROC, (_seg("warmup", "warmup", 0, 30),
                                              _seg("static", "static", 30, math.nan)), 166.0,
                                       status="interrupted", reason="operator stop"))
    assert not cut.complete and cut.recorded_s == 136.0
    assert cut.reason == ("run interrupted (operator stop); 136 s recorded of the 660 s the "
                          "procedure asked (21 %, under 90 %)")
    # completed but short (a record step cut by a check): incomplete by the fraction alone
    short = record_completeness(_session(PROC, (_seg("static", "static", 30, 530),), 530.0))
    assert not short.complete and short.reason.startswith("500 s recorded of the 660 s")
    assert record_completeness(_session(PROC, (_seg("static", "static", 30, 530),), 530.0),
                               min_fraction=0.7).complete
    # an import has no procedure: complete when it closed
    assert record_completeness(_session("import: {}\n", (_seg("x", "static", 0, 10),),
                                        10.0)).complete


def test_warm_start_from_a_result_json(tmp_path):
    data, _ = make_session(60.0, 20.0, BA, BG, ARW, VRW, seed=8)
    cold = calibrate(data, WIDE)
    path = tmp_path / "cold.json"
    path.write_text(json.dumps(cold.to_json_dict("x.h5")))
    prev = load_warm_start(path)
    np.testing.assert_array_equal(prev.accel_bias_mps2, cold.accel_bias_mps2)
    cfg = FilterConfig.warm_start(prev, 2.0, base=WIDE)
    p0 = np.diag(cfg.p0_matrix())
    np.testing.assert_allclose(np.sqrt(p0[9:12]), 2.0 * cold.accel_bias_sigma_mps2)
    again, _ = make_session(60.0, 20.0, BA, BG, ARW, VRW, seed=9)
    warm = calibrate(again, cfg)
    assert warm.convergence["reached"]
    # the combined information is at least that of either record
    assert np.all(warm.gyro_drift_noise_sigma_dps < cold.gyro_drift_noise_sigma_dps)
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    with pytest.raises(SessionError, match="one result object"):
        load_warm_start(bad)
    bad.write_text("{\"accel_bias\": {}}")
    with pytest.raises(SessionError, match="not a labkit calibration result"):
        load_warm_start(bad)
    with pytest.raises(SessionError, match="no such session"):
        load_warm_start(tmp_path / "none.h5")


def test_configs_stored_before_the_convergence_change_still_load():
    d = FilterConfig().to_dict()
    d["convergence_fraction"] = 0.05
    assert FilterConfig.from_dict(d) == FilterConfig()
    with pytest.raises(Exception, match="unknown setting"):
        FilterConfig.from_dict({**d, "typo_sigma": 1})
