"""Every shipped procedure end to end on the simulators, as a technician runs it: `labkit run
NAME` by name from a folder of one's own (the calibration at its end included), then, on the
session it wrote, `labkit calibrate --store` (into a registry), `labkit report`, `labkit
history`, `labkit info`, and `labkit navigate` for the field run. Any traceback, any
"calibration failed" line or an exit status other than the one expected fails the procedure.
One run per procedure, shared by all its checks (test_run_e2e's and the calibration-against-
truth checks included); the procedures run two at a time, in virtual time, so what they
record does not depend on it.

What is run in full, and what is not:
* static_133hz, static_20hz, yaw_rate_6dps, six_position, multi_position, rate_transfer and
  full_cal: the shipped files, every step and every second of them (in virtual time).
* field_gps: the shipped file, every step, on the 114 s test drive tests/scenarios/
  field_short.yaml instead of the built-in 600 s 'short' drive: its records end with the drive
  (until: drive_start, drive_end), so the drive is shorter and the procedure whole. It has no
  table: `labkit calibrate` is held to saying so in one line (exit 2), the report to a note.
* allan_24h: NOT run in full (a day of record). A copy with every duration divided by 100
  (18 s warm-up, 864 s record), named allan_24h_short in its file and so in its session and
  report, runs the same steps through the whole chain; the paths of a record too long to hold
  in memory (the calibration and the report streamed from the file, above
  labkit.calib.run.LONG_RECORD_SAMPLES samples, 4.4 h at 133 Hz) are then run on that recorded
  session in-process with the threshold set below its length. Not run by any test: the day
  itself (11.5 M samples on disk and through the recorder, the Allan deviation past an hour).
"""
from __future__ import annotations

import hashlib
import json
import math
import shutil
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import pytest

from conftest import PROCEDURES, ROOT, run_labkit
from test_run_e2e import check_shipped_session
from labkit.core import earth
from labkit.procedure.resolve import shipped_dir
from labkit.session.store import SessionStore
from labkit.sim.imu_errors import ImuErrorModel, ImuTurnOn, constant_offsets

# The whole chain of the slowest procedures on a loaded two-core machine: a few minutes.
pytestmark = pytest.mark.timeout(1200)

SEED = "7"
# longest first: two at a time, the module ends soonest
TABLE = ["full_cal", "rate_transfer", "multi_position", "six_position", "yaw_rate_6dps",
         "static_133hz", "static_20hz"]
SHIPPED = TABLE + ["allan_24h", "field_gps"]
CHAINED = [n for n in SHIPPED if n != "field_gps"]      # calibrate, report, history apply
FIELD_DRIVE = ROOT / "tests" / "scenarios" / "field_short.yaml"
ALLAN_SHORT = {"duration_s: 1800": "duration_s: 18", "duration_s: 86400": "duration_s: 864",
               "name: allan_24h\n": "name: allan_24h_short\n"}
SERIAL = "10597059"             # the simulated unit's


@dataclass
class Chain:
    name: str
    run: object                                   # subprocess.CompletedProcess
    session: Path | None = None
    steps: dict = field(default_factory=dict)     # command -> CompletedProcess
    registry: str = ""


def clean(proc, status: int = 0) -> str:
    """stdout + stderr of a command that must end with `status`, without a traceback or a
    failed calibration."""
    text = proc.stdout + proc.stderr
    assert "Traceback" not in text, text[-4000:]
    assert "calibration failed" not in text.lower(), text[-4000:]
    assert proc.returncode == status, f"exit {proc.returncode}\n{text[-4000:]}"
    return text


def _target(name: str, work: Path) -> list:
    """What `labkit run` is given for a procedure: its name (the shipped file), with the test
    drive for the field run, or the shortened copy of the day-long record."""
    if name == "field_gps":
        return [name, "--scenario", FIELD_DRIVE]
    if name == "allan_24h":
        text = (shipped_dir() / "allan_24h.yaml").read_text()
        for old, new in ALLAN_SHORT.items():
            assert text.count(old) == 1, old
            text = text.replace(old, new)
        copy = work / "allan_24h_short.yaml"
        copy.write_text("# allan_24h with every duration divided by 100, for the test suite\n"
                        + text)
        return [copy]
    return [name]


def _chain(name: str, work: Path) -> Chain:
    out = work / "sessions"
    # --quiet: the step lines the console prints as it goes are test_console.py's; the end
    # block (status, table, quality, the calibration, the path) is printed all the same
    run = run_labkit("run", *_target(name, work), "--out", out, "--seed", SEED, "--quiet",
                     timeout=1100, cwd=work)
    c = Chain(name, run, registry=f"sqlite:///{work / 'registry.sqlite'}")
    lines = run.stdout.strip().splitlines()
    if run.returncode != 0 or not lines or not lines[-1].endswith(".h5"):
        return c
    c.session = Path(lines[-1])
    steps = [("info", ["info", c.session]),
             ("calibrate", ["calibrate", c.session, "--store", "--registry", c.registry]),
             ("report", ["report", c.session, "-o", work / "report"])]
    if name == "field_gps":
        steps.append(("navigate", ["navigate", c.session, "-o", work / "navigation"]))
    else:
        steps.append(("history", ["history", SERIAL, "--registry", c.registry]))
    for key, args in steps:
        c.steps[key] = run_labkit(*args, timeout=600, cwd=work)
    return c


@pytest.fixture(scope="module")
def chains(tmp_path_factory):
    """name -> the Future of its Chain, two procedures at a time from the module's start."""
    pool = ThreadPoolExecutor(2)
    futures = {n: pool.submit(_chain, n, tmp_path_factory.mktemp(n)) for n in SHIPPED}
    yield futures
    pool.shutdown(wait=True, cancel_futures=True)


def chain(chains, name: str) -> Chain:
    c = chains[name].result()
    clean(c.run)
    assert c.session is not None and c.session.is_file(), c.run.stdout[-2000:]
    return c


def test_every_shipped_procedure_is_run_here():
    """A procedure added to procedures/ (and so to the package) is added to this chain."""
    assert sorted(p.stem for p in PROCEDURES.glob("*.yaml")) == sorted(SHIPPED)
    assert sorted(p.stem for p in shipped_dir().glob("*.yaml")) == sorted(SHIPPED)
    for p in PROCEDURES.glob("*.yaml"):
        assert (shipped_dir() / p.name).read_bytes() == p.read_bytes(), p.name


# --------------------------------------------------------------------------- labkit run
@pytest.mark.parametrize("name", SHIPPED)
def test_the_run_completes_safe_and_its_calibration_is_stored(chains, name):
    c = chain(chains, name)
    lines = c.run.stdout.strip().splitlines()
    assert lines[0] == "status: completed (all steps done)", lines
    assert lines[1] == ("table: none (a field run: no table was opened or commanded)"
                        if name == "field_gps" else
                        "table safe: all axes off, interlocks open (read back)"), lines
    assert any(ln.startswith("data quality: ") and "0 bad packets" in ln for ln in lines), lines
    s = SessionStore.open(c.session, lazy_imu=True)
    assert s.status == "completed" and s.meta["simulated"] and s.result_problems == ()
    md = s.meta["metadata"]
    if name == "allan_24h":
        assert md["procedure_name"] == "allan_24h_short"       # the copy says it is one
    else:
        shipped = shipped_dir() / f"{name}.yaml"
        assert md["procedure_source"] == "shipped with labkit"
        assert md["procedure_sha256"] == hashlib.sha256(shipped.read_bytes()).hexdigest()
    if name == "field_gps":
        assert s.results == ()
    else:
        # the calibration at the end of the run: printed, and stored whole in the session
        assert "labkit calibration: " in c.run.stdout
        assert [r.name.split("_")[0] for r in s.results] == [
            "fullmodel" if name in ("six_position", "multi_position", "rate_transfer",
                                    "full_cal") else "spkf15"]


# ---------------------------------------------------------- calibrate, report, history, info
@pytest.mark.parametrize("name", CHAINED)
def test_calibrate_prints_the_stored_result_and_registers_it(chains, name):
    c = chain(chains, name)
    r = c.steps["calibrate"]
    clean(r)
    assert "warning" not in r.stderr, r.stderr
    assert r.stdout.startswith(f"{c.session}\nlabkit calibration: "), r.stdout[:400]
    assert f"{c.session}: registered as calibration 1" in r.stdout


def test_calibrate_says_a_field_session_has_nothing_to_calibrate(chains):
    c = chain(chains, "field_gps")
    r = c.steps["calibrate"]
    clean(r, status=2)
    assert r.stdout == "" and r.stderr.count("\n") == 1, r.stderr
    assert r.stderr.startswith(f"labkit calibrate: error: {c.session}: a field session (table: "
                               "none)") and "labkit navigate" in r.stderr


@pytest.mark.parametrize("name", SHIPPED)
def test_report_is_written_with_progress_and_every_calibration(chains, name):
    c = chain(chains, name)
    r = c.steps["report"]
    clean(r)
    report = c.session.parents[1] / "report"
    assert r.stdout.strip() == str(report / "index.html") and (report / "index.html").is_file()
    say = [ln for ln in r.stderr.splitlines() if ln.startswith("report: ")]
    assert say[0].startswith(f"report: [1/1] {c.session.name}: ")
    assert any(ln.startswith("report: drawing ") for ln in say), say
    n = next(ln for ln in say if ln.startswith("report: drawing ")).split()[2]
    assert any(ln.startswith(f"report: figures {n}/{n} drawn") for ln in say), say
    assert say[-1].startswith(f"report: wrote summary.json, summary.csv and index.html into "
                              f"{report}")
    (s,) = json.loads((report / "summary.json").read_text())["sessions"]
    assert s["calibration_error"] is None and s.get("full_model_error") is None, s
    assert not [w for w in s["data_warnings"] if "calibration/" in w], s["data_warnings"]
    if name == "field_gps":
        assert s["calibration"] is None and s["calibration_note"].startswith("a field session")
    else:
        assert s["calibration"]["accel_bias"]["value"] and s["calibration_note"] is None
    assert (name in ("six_position", "multi_position", "rate_transfer", "full_cal")) == \
        (s["full_model"] is not None)


@pytest.mark.parametrize("name", CHAINED)
def test_history_shows_the_registered_calibration(chains, name):
    r = chain(chains, name).steps["history"]
    out = clean(r)
    assert f"IMU SN {SERIAL} " in out and ": 1 current calibration(s)" in out, out[:600]


@pytest.mark.parametrize("name", SHIPPED)
def test_info_reads_the_session_and_its_results(chains, name):
    c = chain(chains, name)
    out = clean(c.steps["info"])
    assert "warning" not in out, out[-2000:]
    assert f"results    {0 if name == 'field_gps' else 1}" in out, out[-1000:]


def test_the_field_run_is_navigated(chains):
    c = chain(chains, "field_gps")
    clean(c.steps["navigate"])
    assert (c.session.parents[1] / "navigation" / "index.html").is_file()


# ------------------------------------------- what test_run_e2e checked, on the same runs
@pytest.mark.parametrize("name", ["static_133hz", "yaw_rate_6dps"])
def test_the_session_is_the_plan_recorded(chains, name):
    """Segments, every sample, clean timing, telemetry rates, the simulator's lines: the
    plan's (static_20hz: test_console.py, on its run from another folder)."""
    check_shipped_session(chain(chains, name).session, name)


SAMPLES_AFTER_FIRST_MINUTE = 9 * 60 * 133        # static_133hz: 30 s warm-up, 600 s record
# A recorder that kept every sample's time, rates and specific forces (7 float64 = 56 bytes)
# would grow by 56 B x 71,820 = 4.0 MB over those samples; the HDF5 chunk cache at its default
# size grew by about 100 B a sample. Measured on this record: 1.2 MB (the allocator and HDF5's
# index settling in), 2.3 MB over 20 minutes, 3 MB over three hours.
GROWTH_BOUND_MB = 3.5


def test_recorder_memory_is_flat_over_a_ten_minute_record(chains):
    """The recording process's memory, as it sampled it itself into the end record, stays
    flat after the first minute of static_133hz's 10-minute record."""
    s = SessionStore.open(chain(chains, "static_133hz").session)
    mem = s.end["data_quality"]["memory"]
    assert len(s.imu) > SAMPLES_AFTER_FIRST_MINUTE
    assert 60.0 <= mem["settled_t_s"] < 121.0 and len(mem["t_s"]) >= 10
    assert mem["t_s"][-1] > 600.0                      # sampled to the end of the record
    assert 0.0 <= mem["growth_after_settle_mb"] < GROWTH_BOUND_MB, mem


# ------------------------------------- the calibration at the end of a run, against the truth
MODEL = ImuErrorModel()   # the simulator's default error model


def _wander_sigma(sigma, tau_s, t_s):
    """1-sigma of the mean of a first-order Gauss-Markov process over a record of t_s."""
    r = tau_s / t_s
    return sigma * math.sqrt(2.0 * r * (1.0 - r * (1.0 - math.exp(-1.0 / r))))


def _calibrated(chains, name) -> dict:
    from labkit.calib.run import stored_result

    s = SessionStore.open(chain(chains, name).session)
    rec = [g for g in s.segments if g.kind != "warmup"][-1]
    return dict(name=name, result=stored_result(s).to_json_dict(), truth=s.sim_truth,
                duration_s=rec.t_end_s - rec.t_start_s, lat=math.radians(s.site.latitude_deg),
                height_m=s.site.height_m)


def _expected(c):
    """The constant offsets the record's reference motion exposes, from the realised errors."""
    if c["name"] == "yaw_rate_6dps":
        # Yaw turns about z: gravity and the vertical Earth rate stay put in the IMU frame, the
        # horizontal Earth rate averages out over whole turns.
        ez_dps = math.degrees(-earth.OMEGA_IE_RPS * math.sin(c["lat"]))
        omega = np.array([0.0, 0.0, 6.0 + ez_dps])
        g = earth.gravity_mps2(c["lat"], c["height_m"])
        t = c["truth"]["imu"]["turn_on"]
        turn_on = ImuTurnOn(**{k: np.asarray(v, float) for k, v in t.items()})
        gyro, accel = constant_offsets(MODEL, turn_on, omega, np.array([0, 0, -g]))
        return np.asarray(accel), np.asarray(gyro)
    z = c["truth"]["static_zero"]
    return np.asarray(z["accel_bias_mps2"]), np.asarray(z["gyro_drift_dps"])


@pytest.mark.parametrize("name", ["static_133hz", "static_20hz", "yaw_rate_6dps"])
def test_estimates_within_3_sigma_of_the_injected_truth(chains, name):
    c = _calibrated(chains, name)
    res = c["result"]
    accel_true, gyro_true = _expected(c)
    # The simulator's bias also wanders in-run (Gauss-Markov); the filter estimates what the
    # record saw, so the truth itself is uncertain by the spread of that wander's mean.
    wa = _wander_sigma(MODEL.bias_instability_accel_mps2, MODEL.bias_corr_time_s, c["duration_s"])
    wg = _wander_sigma(MODEL.bias_instability_gyro_dps, MODEL.bias_corr_time_s, c["duration_s"])
    sa = np.hypot(res["accel_bias"]["sigma"], wa)
    sg = np.hypot(res["gyro_drift"]["sigma"], wg)
    da = np.asarray(res["accel_bias"]["value"]) - accel_true
    dg = np.asarray(res["gyro_drift"]["value"]) - gyro_true
    assert np.all(np.abs(da) < 3 * sa), (da / sa)
    assert np.all(np.abs(dg) < 3 * sg), (dg / sg)
    # and the answer is not the prior: the estimate moved far from zero where the truth is far
    assert abs(res["gyro_drift"]["value"][2]) > 10 * res["gyro_drift"]["sigma"][2]


def test_yaw_rate_session_converges_within_a_minute(chains):
    t = _calibrated(chains, "yaw_rate_6dps")["result"]["convergence_time_s"]
    assert t is not None and t < 60.0


# ------------------------------------------- the day-long record's paths, on its short copy
def test_the_long_record_paths_run_on_the_shortened_day_long_record(chains, tmp_path,
                                                                     monkeypatch):
    """allan_24h's own code paths: with the long-record threshold below this copy's length,
    the calibration reduces the static record to averaged increments streamed from the file,
    and the report streams its data quality and Allan deviation, as for the day."""
    from labkit.calib import run as calib_run
    from labkit.flows import calibrate as calibrate_flow
    from labkit.report.build import ReportOptions, build_report
    from labkit.session.store import LazyImu

    path = chain(chains, "allan_24h").session
    n = len(SessionStore.open(path, lazy_imu=True).imu)
    monkeypatch.setattr(calib_run, "LONG_RECORD_SAMPLES", n // 4)
    assert isinstance(calibrate_flow.open_for_calibration(path).imu, LazyImu)
    res = calibrate_flow.calibrate_session(path, reuse=False)
    assert res.config["static_average_s"] == calib_run.STATIC_AVERAGE_S
    stored = calib_run.stored_result(SessionStore.open(path))   # the run's, from every sample
    assert np.all(np.abs(res.gyro_drift_dps - stored.gyro_drift_dps)
                  < 3 * np.hypot(res.gyro_drift_sigma_dps, stored.gyro_drift_sigma_dps))
    build_report([path], tmp_path / "report", options=ReportOptions(progress=False, workers=1))
    (s,) = json.loads((tmp_path / "report" / "summary.json").read_text())["sessions"]
    assert s["quality"]["ok"] and s["calibration"]["config"]["static_average_s"] == \
        calib_run.STATIC_AVERAGE_S and "not computed for a record" in s["integration_error"]


# ---------------------------------------------- results half written, calibrations that fail
def test_a_result_an_older_labkit_half_wrote_is_left_out_by_every_reader(chains, tmp_path):
    """What an older labkit left when HDF5 refused its full model's document (a group with
    params_si and nothing else), here the newest result of its kind: calibrate, info, report
    and the registry go on with the whole one, each saying which session and group it left
    out."""
    src = chain(chains, "rate_transfer").session
    path = tmp_path / src.name
    shutil.copyfile(src, path)
    with h5py.File(path, "r+") as f:
        f.create_dataset("calibration/fullmodel_29991231T000000000000Z/params_si",
                         data=np.zeros(39))
    left_out = f"{path}: calibration/fullmodel_29991231T000000000000Z: written only in part"
    registry = f"sqlite:///{tmp_path / 'registry.sqlite'}"
    r = run_labkit("calibrate", path, "--store", "--registry", registry, cwd=tmp_path)
    clean(r)
    assert f"labkit calibrate: warning: {left_out}" in r.stderr
    assert "full model: auto: 48 table states" in r.stdout and "registered as calibration 1" \
        in r.stdout
    out = clean(run_labkit("info", path, cwd=tmp_path))
    assert f"warning: {left_out}" in out and "results    1" in out
    r = run_labkit("report", path, "-o", tmp_path / "report", cwd=tmp_path)
    clean(r)
    assert f"report: warning: {left_out}" in r.stderr
    (s,) = json.loads((tmp_path / "report" / "summary.json").read_text())["sessions"]
    assert s["full_model"] is not None and any(w.startswith(left_out) for w in s["data_warnings"])


def _refused_session(out: Path) -> Path:
    """A static record the table's own telemetry shows turning: the data checks refuse it."""
    from datetime import datetime, timezone

    from labkit.session.writer import SessionWriter

    w = SessionWriter.create(out, start_utc=datetime(2026, 12, 14, tzinfo=timezone.utc),
                             procedure_name="moved", imu_serial=12345678, mounting_id="M1",
                             metadata={"stream_mode": "continuous", "nominal_rate_hz": 133.0},
                             procedure_text="steps: []\n", station_yaml=(
                                 ROOT / "labkit" / "data" / "default_station.yaml").read_text())
    rng, n = np.random.default_rng(1), 1330
    w.append_imu(np.arange(n) / 133.0, np.arange(n) % 65536, np.arange(n),
                 rng.normal(0, 0.01, (n, 3)), rng.normal(0, 0.01, (n, 3)) + [0, 0, -9.78],
                 np.full(n, 30.0))
    w.append_telemetry(np.arange(100) / 10.0, np.zeros((100, 3)), np.tile([5.0, 0, 0], (100, 1)))
    w.add_segment("level", "static", 0, 1.0, 9.0, attitude_deg=(0, 0, 0))
    w.close("completed", "all steps done")
    return w.path


def test_a_failed_calibration_is_one_error_line_and_exit_status_4(tmp_path, capsys):
    """A session labkit reads but cannot calibrate: exit 4 (EXIT_CALIBRATION_FAILED) and one
    error line naming it; one it cannot read at all stays exit 2."""
    from labkit import cli
    from labkit.core.status import EXIT_CALIBRATION_FAILED

    path = _refused_session(tmp_path)
    assert cli.main(["calibrate", str(path), "--store"]) == EXIT_CALIBRATION_FAILED == 4
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"labkit calibrate: error: {path}: every record "
                                               "refused by the data checks: record 'level' "
                                               "refused: the table telemetry shows it moving")
    assert SessionStore.open(path).results == ()
    assert cli.main(["calibrate", str(tmp_path / "none.h5")]) == 2
