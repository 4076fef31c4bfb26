"""A 10-minute record end to end: the recording process's memory, as it sampled it itself into
the end record, stays flat after the first minute; and the shipped day-long procedure checks."""
import pytest

from conftest import PROCEDURES, run_labkit, session_of
from labkit.session.store import SessionStore

SAMPLES_AFTER_FIRST_MINUTE = 9 * 60 * 133        # static_133hz: 30 s warm-up, 600 s record
# A recorder that kept every sample's time, rates and specific forces (7 float64 = 56 bytes)
# would grow by 56 B x 71,820 = 4.0 MB over those samples; the HDF5 chunk cache at its default
# size grew by about 100 B a sample. Measured on this record: 1.2 MB (the allocator and HDF5's
# index settling in), 2.3 MB over 20 minutes, 3 MB over three hours.
GROWTH_BOUND_MB = 3.5


@pytest.mark.slow    # a 10-minute record in virtual time: about 20 s of wall time
def test_recorder_memory_is_flat_over_a_ten_minute_record(tmp_path):
    r = run_labkit("run", PROCEDURES / "static_133hz.yaml", "--out", tmp_path, "--seed", "11",
                   "--no-calibrate", "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    s = SessionStore.open(session_of(r))
    mem = s.end["data_quality"]["memory"]
    assert len(s.imu) > SAMPLES_AFTER_FIRST_MINUTE
    assert 60.0 <= mem["settled_t_s"] < 121.0 and len(mem["t_s"]) >= 10
    assert mem["t_s"][-1] > 600.0                      # sampled to the end of the record
    assert 0.0 <= mem["growth_after_settle_mb"] < GROWTH_BOUND_MB, mem


def test_the_day_long_allan_procedure_checks():
    r = run_labkit("check", "allan_24h")
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout
    assert "IMU continuous at 133 Hz" in out
    assert "record 'static' for 86400 s at 133 Hz (~11491200 samples)" in out
    assert "temperature" in out and "table static at (0, 0, 0) deg" in out
