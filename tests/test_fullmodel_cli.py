"""The full error model through the commands a user types: `labkit run` of a short six-position
procedure on the simulators (virtual time), `labkit calibrate --json` scored against the
simulator's truth, `--export-model`, a second run whose station names the model (compensated
samples recorded), `labkit check`'s condition number, the registry and the report section.

Two runs of 169 s of procedure time each, in virtual time (seconds of wall time each, a module
fixture shares them): marked slow, as the other end-to-end runs.
"""
import json
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from labkit.calib import fullmodel as fm
from labkit.calib.full_run import sim_truth_params
from labkit.core.station import load_station
from labkit.procedure.plan import compile_plan
from labkit.procedure.orient import plan_orientations
from labkit.session.compensated import read_compensated
from labkit.session.store import SessionStore
from tests.conftest import ROOT, run_labkit, session_of

pytestmark = pytest.mark.slow

SHORT = ROOT / "tests" / "procedures" / "six_position_short.yaml"
# The simulated unit's error model, set in the station (not the simulator's defaults), so that
# the truth the calibration is scored against is the one the test put in.
SIM_ERRORS = """\
      sim_errors:
        scale_factor_accel: [0.004, -0.0015, 0.001]
        misalignment_accel_rad: [0.0006, -0.0002, 0.0004, 0.0, -0.0005, 0.0003]
        nonlinearity_accel_fs: 0.008
        bias_gyro_dps: [0.2, -0.1, 0.3]
"""


def _station(folder: Path, model: str | None = None) -> Path:
    text = "base: builtin\nimu:\n  units:\n    default:\n" + SIM_ERRORS
    if model is not None:
        text += f"      model: {model}\n"
    path = folder / "station.yaml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    base = tmp_path_factory.mktemp("fullcli")
    (base / "a").mkdir()
    st_a = _station(base / "a")
    run_a = run_labkit("run", SHORT, "--station", st_a, "--out", base / "a" / "sessions",
                       "--seed", 1, "--no-calibrate", "--quiet")
    assert run_a.returncode == 0, run_a.stdout + run_a.stderr
    sess_a = session_of(run_a)
    model = base / "b" / "unit.yaml"
    model.parent.mkdir()
    cal = run_labkit("calibrate", sess_a, "--json", "--export-model", model)
    assert cal.returncode == 0, cal.stderr
    st_b = _station(base / "b", model="unit.yaml")            # relative to the station file
    run_b = run_labkit("run", SHORT, "--station", st_b, "--out", base / "b" / "sessions",
                       "--seed", 2, "--no-calibrate", "--quiet")
    assert run_b.returncode == 0, run_b.stdout + run_b.stderr
    return {"a": sess_a, "b": session_of(run_b), "doc": json.loads(cal.stdout),
            "model": model, "run_b": run_b, "base": base}


def test_the_session_carries_the_truth_the_station_set(lab):
    truth = SessionStore.open(lab["a"]).sim_truth
    assert truth["sensor"]["scale_factor_accel"] == pytest.approx([0.004, -0.0015, 0.001])
    assert truth["errors"]["nonlinearity_accel_fs"] == 0.008
    # k2 = nonlinearity x range / range^2: 0.008 / (4 g), g = the unit's 9.80
    assert truth["sensor"]["quadratic_accel_per_mps2"] == pytest.approx([0.008 / 39.2] * 3)


def test_calibrate_json_keeps_its_keys_and_adds_the_full_model(lab):
    doc = lab["doc"]
    for key in ("accel_bias", "gyro_drift", "n_samples", "duration_s", "record", "config"):
        assert key in doc
    full = doc["full_model"]
    assert full["groups"] == list(fm.STATIC_GROUPS)
    assert full["condition"] == pytest.approx(2.41, abs=0.01)       # labkit check's number too
    assert full["batch"]["method"] == "batch" and full["filter"]["method"] == "filter"
    names = full["batch"]["correlation"]["names"]
    assert len(names) == 27
    corr = np.asarray(full["batch"]["correlation"]["matrix"])
    assert corr.shape == (27, 27) and np.allclose(np.diag(corr), 1.0)


def _batch(doc):
    from labkit.calib.full_run import model_from_doc

    return model_from_doc(doc["full_model"]["batch"]), model_from_doc(doc["full_model"]["filter"])


def test_full_model_matches_the_injected_truth(lab):
    b, f = _batch(lab["doc"])
    truth = sim_truth_params(SessionStore.open(lab["a"]))
    idx = b.estimated
    for est in (b, f):
        e = (est.params - truth)[idx]
        z = e / est.sigmas()[idx]
        # Each z is N(0, 1) if the estimate's sigma is right: |z| > 4.5 has probability 6.8e-6
        # per parameter, 1.8e-4 for any of the 27.
        assert np.max(np.abs(z)) < 4.5, dict(zip(np.array(fm.NAMES)[idx], np.round(z, 2)))
        # The Mahalanobis distance over all 27 with the full covariance is chi-square with 27
        # degrees of freedom: its 0.999 quantile (55.5) bounds it. (On 20 s records the sigmas
        # run about 15 % optimistic, a median near 35: still 20 under the bound.)
        d2 = e @ np.linalg.solve(est.covariance, e)
        assert d2 < stats.chi2.ppf(0.999, idx.size), d2
    # The quantities set in the station, in their own terms: scale factors to about 250 ppm
    # (1 sigma), so the 4000 / -1500 / 1000 ppm set are told apart from the defaults'
    # 2000 / -3000 / 2500 by more than 4 sigma each.
    s = b.value("accel_scale") * 1e6
    assert np.all(np.abs(s - np.array([4000.0, -1500.0, 1000.0])) < 4.5 * b.sigma("accel_scale")
                  * 1e6), s


def test_the_filter_agrees_with_the_batch_estimate(lab):
    ag = lab["doc"]["full_model"]["agreement"]
    # Both use the same data: their difference is far smaller than either sigma. A |z| of 1
    # (difference = hypot of the sigmas) would mean the two disagree by a whole sigma.
    assert ag["available"] and ag["max_abs_z"] < 1.0, ag


def test_export_model_then_a_run_records_compensated_samples_closer_to_truth(lab):
    assert "compensated samples recorded" in lab["run_b"].stdout
    comp = read_compensated(lab["b"])
    session = SessionStore.open(lab["b"])
    assert len(comp) == len(session.imu)
    prov = comp.provenance
    assert prov["model_file"] == str(lab["model"].resolve())
    import hashlib
    assert prov["model_sha256"] == hashlib.sha256(lab["model"].read_bytes()).hexdigest()
    assert prov["model_serial"] == prov["session_serial"] == session.imu_serial
    # Record means against the table's reference input, raw and compensated.
    from labkit.calib.run import session_input
    data = session_input(session)
    mom = fm.interval_moments(data, None, session.station.mounting)
    ref = fm.predict(np.zeros(fm.N_PARAMS), mom)                  # the error-free unit
    raw = fm.interval_means(data, mom)
    keep = np.isin(session.imu.t_s, data.t_s)
    data.rate_dps, data.accel_mps2 = comp.rate_dps[keep], comp.accel_mps2[keep]
    clean = fm.interval_means(data, mom)
    err_before, err_after = (raw - ref)[:, :3], (clean - ref)[:, :3]
    # What the compensated record means should still be off by, per record and axis (variance):
    # the model's own error at this record, diag(J C J^T) with C the exported estimate's
    # covariance; this record's white noise (PSD / T) and bias wander (Gauss-Markov mean over
    # the record); and the turn-on bias of this power-up against the calibrated one (the
    # simulator's spread, 2e-3 m/s^2 per axis, twice).
    from labkit.calib import batch
    from labkit.calib.full_run import model_from_doc
    model = model_from_doc(lab["doc"]["full_model"]["batch"])
    j = fm.jacobian(model.params, mom, model.estimated).reshape(len(mom), 6, -1)[:, :3]
    var_model = np.einsum("nai,ij,naj->na", j, model.covariance, j)
    psd = np.asarray(lab["doc"]["full_model"]["batch"]["white_psd_si"])[:3]
    gm = batch.NoiseConfig()
    var_gm = np.diag(batch.gm_covariance(mom.t_start_s, mom.t_end_s, gm.accel_bias_instability_mps2,
                                         gm.bias_correlation_time_s))
    var = var_model + psd / mom.duration_s[:, None] + var_gm[:, None] + 2 * 0.002 ** 2
    # Sum of squares over the 18 record-axes in units of their variance: chi-square with 18
    # degrees of freedom (the records' errors are close to independent), 0.999 quantile 42.3.
    q = float(np.sum(err_after ** 2 / var))
    assert q < stats.chi2.ppf(0.999, err_after.size), (q, np.sqrt(var.mean()))
    # Before, the errors set in the station and the bias, about 0.04 m/s^2 RMS; after, about
    # sqrt(mean var) = 6e-3 (9e-3 at the bound above): at least three times smaller.
    before = np.sqrt(np.mean(err_before ** 2))
    after = np.sqrt(np.mean(err_after ** 2))
    assert after < before / 3, (before, after)


def test_check_prints_the_condition_number_as_a_comment(lab):
    out = run_labkit("check", SHORT)
    assert out.returncode == 0, out.stderr
    notes = [ln for ln in out.stdout.splitlines() if ln.startswith("# full model design")]
    assert len(notes) == 1
    station = load_station(None)
    angles, rates, dur = plan_orientations(compile_plan(str(SHORT), station))
    cond = fm.design_condition(angles, rates, fm.STATIC_GROUPS, dur, station.site,
                               station.mounting)
    assert f"condition number {cond:.3g}" in notes[0]
    single = run_labkit("check", ROOT / "tests" / "procedures" / "static_short.yaml")
    assert single.returncode == 0 and "full model design" not in single.stdout


def test_store_registers_the_full_model_parameters(lab, tmp_path):
    url = f"sqlite:///{tmp_path / 'reg.sqlite'}"
    out = run_labkit("calibrate", lab["a"], "--store", "--registry", url)
    assert out.returncode == 0, out.stderr
    # six positions: the 15-state filter cannot pass a vertical axis, the biases are the batch
    # fit's, which has no convergence to speak of
    assert lab["doc"]["n_states"] == 0
    assert "biases of the full model" in out.stdout and "convergence:" not in out.stdout
    import sqlalchemy
    eng = sqlalchemy.create_engine(url)
    with eng.connect() as c:
        rows = dict(c.execute(sqlalchemy.text(
            "select name, value from estimate where name like 'full.%'")).all())
    assert len(rows) == 27
    assert rows["full.accel_scale_factor_x"] == pytest.approx(
        lab["doc"]["full_model"]["batch"]["accel_scale_factor"]["value"][0])


def test_report_has_a_full_model_section(lab, tmp_path):
    out = run_labkit("report", lab["a"], lab["b"], "-o", tmp_path / "rep")
    assert out.returncode == 0, out.stderr
    doc = json.loads((tmp_path / "rep" / "summary.json").read_text())
    unit = doc["full_model"]["units"][0]
    assert len(unit["sessions"]) == 2 and len(unit["rows"]) == 27
    scale_x = next(r for r in unit["rows"] if r["name"] == "accel_scale.x")
    assert scale_x["cells"][0]["truth"] == pytest.approx(4000.0, rel=0.01)   # the station's
    for s in doc["sessions"]:
        res = s["full_model_residuals"]
        assert len(res["records"]) == 6
        assert all(a < b for a, b in zip(res["rms_after"], res["rms_before"]))
        assert (tmp_path / "rep" / "plots" / s["plots"]["full_model"]["png"]).exists()
    html = (tmp_path / "rep" / "index.html").read_text()
    assert 'id="full-model"' in html and "residuals per position and per rate" in html


def test_single_orientation_session_behaves_as_before(tmp_path):
    out = run_labkit("run", ROOT / "tests" / "procedures" / "static_short.yaml", "--out", tmp_path,
                     "--seed", 5, "--quiet", "--no-calibrate")
    assert out.returncode == 0, out.stderr
    path = session_of(out)
    cal = run_labkit("calibrate", path, "--json")
    assert cal.returncode == 0, cal.stderr
    doc = json.loads(cal.stdout)
    assert "full_model" not in doc and doc["n_states"] == 15
    refused = run_labkit("calibrate", path, "--export-model", tmp_path / "m.yaml")
    assert refused.returncode == 2
    assert "no full model for this session" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1


@pytest.mark.e2e
def test_a_single_position_bias_is_apparent_unless_the_units_model_is_applied(lab, tmp_path):
    """One orientation, z down: the 15-state filter's z bias holds what the z accelerometer's
    scale factor and quadratic term do at 1 g (the station set them), about 0.01 m/s^2 here,
    three sigmas of a 30 s record, and says it is apparent. With the station naming the unit's
    model (exported above), the same result also gives the bias with the model taken off:
    the term it takes off is what the apparent bias was off by, and what is left lies within
    its sigma of the truth."""
    station = lab["base"] / "b" / "station.yaml"
    run = run_labkit("run", ROOT / "tests" / "procedures" / "static_short.yaml", "--station",
                     station, "--out", tmp_path, "--seed", 3, "--no-calibrate", "--quiet")
    assert run.returncode == 0, run.stdout + run.stderr
    path = session_of(run)
    cal = run_labkit("calibrate", path, "--json")
    assert cal.returncode == 0, cal.stderr
    doc = json.loads(cal.stdout)
    assert doc["bias_kind"].startswith("apparent bias (includes scale factor x g")
    truth = SessionStore.open(path).sim_truth["sensor"]["bias_accel_mps2"][2]
    apparent, sigma = doc["accel_bias"]["value"][2], doc["accel_bias"]["sigma"][2]
    applied = doc["model_applied"]["accel_bias"]
    term = applied["model_term"][2]
    assert abs(term) > 2 * sigma
    assert abs(apparent - truth - term) < 3.5 * sigma
    assert abs(applied["value"][2] - truth) < 3.5 * applied["sigma"][2]
    assert doc["model_applied"]["model_file"] == str(lab["model"].resolve())
    text = run_labkit("calibrate", path)
    assert "apparent bias (includes scale factor x g and misalignment x g); +- is 1 sigma" \
        in text.stdout and "bias with the unit's full model applied" in text.stdout
