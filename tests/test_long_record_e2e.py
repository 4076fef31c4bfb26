"""The shipped day-long procedure checks (a copy with its durations divided by 100 runs the whole
chain, and its long-record paths, in test_shipped_e2e.py; the recorder's memory over the
10-minute record of static_133hz is held flat there too, on the run made there)."""
from conftest import run_labkit


def test_the_day_long_allan_procedure_checks():
    r = run_labkit("check", "allan_24h")
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout
    assert "IMU continuous at 133 Hz" in out
    assert "record 'static' for 86400 s at 133 Hz (~11491200 samples)" in out
    assert "temperature" in out and "table static at (0, 0, 0) deg" in out
