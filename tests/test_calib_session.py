"""Session glue of the calibration: configuration from the session, storing and reusing results."""
import math
from datetime import datetime, timezone

import numpy as np
import pytest

from labkit.calib.filter import FilterConfig
from labkit.calib.run import config_for_session, stored_result
from labkit.flows.calibrate import calibrate_session
from labkit.testing.synth import make_session
from labkit.core.errors import SessionError
from labkit.session.store import SessionStore
from labkit.session.writer import SessionWriter

START = datetime(2026, 12, 14, 16, 0, tzinfo=timezone.utc)
STATION = ("site: {name: LABSIM, latitude_deg: -23.21132308, longitude_deg: -45.8591761, "
           "height_m: 641.2032368}\nimu: {native_rate_hz: 133.0}\n")


def write_session(out, mode="continuous", rate_hz=133.0, seconds=30.0, with_segment=True):
    data, truth = make_session(seconds, rate_hz, (0.01, -0.02, 0.03), (0.1, -0.2, 0.3),
                               4.5 / 60, 1.0 / 60, seed=4)
    w = SessionWriter.create(out, start_utc=START, procedure_name="p", imu_serial=1,
                             mounting_id="M1", procedure_text="steps: []\n", station_yaml=STATION,
                             metadata={"stream_mode": mode, "nominal_rate_hz": rate_hz})
    n = len(data.t_s)
    w.append_imu(data.t_s, np.arange(n) % 65536, np.arange(n), data.rate_dps, data.accel_mps2,
                 np.full(n, 30.0))
    if with_segment:
        w.add_segment("static", "static", 0, float(data.t_s[0]), float(data.t_s[-1]))
    w.close("completed", "done")
    return w.path


def test_polled_sessions_get_the_native_stream_noise_per_sample(tmp_path):
    base = FilterConfig()
    cont = config_for_session(SessionStore.open(write_session(tmp_path / "c")))
    assert cont.arw_dps_rthz == base.arw_dps_rthz and cont.vrw_mps_rthz == base.vrw_mps_rthz
    polled = config_for_session(SessionStore.open(write_session(tmp_path / "p", "polled", 20.0)))
    k = math.sqrt(133.0 / 20.0)
    assert polled.arw_dps_rthz == pytest.approx(base.arw_dps_rthz * k)
    assert polled.vrw_mps_rthz == pytest.approx(base.vrw_mps_rthz * k)


def test_calibrating_reads_the_session_and_writes_nothing_unless_asked(tmp_path):
    path = write_session(tmp_path)
    before = path.read_bytes()
    first = calibrate_session(path)
    assert path.read_bytes() == before
    stored = calibrate_session(path, store=True)
    np.testing.assert_array_equal(first.gyro_drift_dps, stored.gyro_drift_dps)
    assert len(SessionStore.open(path).results) == 1


def test_results_are_stored_and_reused_without_growing_the_file(tmp_path):
    path = write_session(tmp_path)
    first = calibrate_session(path, store=True)
    assert len(SessionStore.open(path).results) == 1
    again = calibrate_session(path, store=True)
    assert len(SessionStore.open(path).results) == 1
    np.testing.assert_array_equal(first.gyro_drift_dps, again.gyro_drift_dps)
    loaded = stored_result(SessionStore.open(path))
    np.testing.assert_array_equal(loaded.accel_bias_sigma_mps2, first.accel_bias_sigma_mps2)
    assert len(loaded.history["t_s"]) == len(first.history["t_s"])


def test_a_session_without_a_record_says_so(tmp_path):
    path = write_session(tmp_path, with_segment=False)
    with pytest.raises(SessionError, match="no record segment"):
        calibrate_session(path)
