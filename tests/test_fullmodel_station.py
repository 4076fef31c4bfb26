"""A station's units entry naming a full model file (`model:`) and a simulated unit's error model
(`sim_errors:`): one-line file:line errors, and `labkit import` recording compensated samples."""
import hashlib
import struct

import numpy as np
import pytest

from labkit.calib import fullmodel as fm
from labkit.calib.fullmodel_result import FullModel
from labkit.calib.model_file import save_model
from labkit.calib.unit_model import unit_model
from labkit.procedure.station_units import check_station_units
from labkit.core.errors import ConfigError
from labkit.core.station import load_station, load_station_text
from labkit.session.compensated import read_compensated
from labkit.session.store import SessionStore
from tests.conftest import ROOT, run_labkit

SERIAL = 12345678


def _model(path, serial=SERIAL):
    p = np.zeros(fm.N_PARAMS)
    p[fm.group_slice("accel_bias")] = (0.02, -0.03, 0.01)
    p[fm.group_slice("accel_scale")] = (0.003, -0.002, 0.001)
    p[fm.group_slice("accel_nonorth")] = (1e-3, -2e-3, 5e-4)
    p[fm.group_slice("accel_quad")] = (2e-4, -1e-4, 3e-4)
    p[fm.group_slice("gyro_bias")] = np.deg2rad((0.2, -0.1, 0.3))
    p[fm.group_slice("gyro_scale")] = (0.004, 0.001, -0.002)
    p[fm.group_slice("gyro_misalign")] = (1e-3, 0, -1e-3, 5e-4, 0, 2e-4)
    p[fm.group_slice("gyro_gsens")] = np.full(9, 1e-5)
    p[fm.group_slice("mounting")] = (1e-3, -2e-3, 3e-3)
    idx = np.arange(fm.N_PARAMS)
    save_model(FullModel(params=p, estimated=idx, covariance=np.eye(idx.size) * 1e-12,
                         method="batch"), path, serial=serial)
    return p


def _station(tmp_path, body: str):
    path = tmp_path / "station.yaml"
    path.write_text("imu:\n  units:\n" + body + "base: builtin\n")
    return path


def test_model_path_is_relative_to_the_station_file(tmp_path):
    (tmp_path / "models").mkdir()
    _model(tmp_path / "models" / "unit.yaml")
    st = load_station(_station(tmp_path, f"    {SERIAL}:\n      model: models/unit.yaml\n"))
    assert st.imu.units[SERIAL].model == str((tmp_path / "models" / "unit.yaml").resolve())
    ref = unit_model(st, SERIAL)
    assert ref.sha256 == hashlib.sha256((tmp_path / "models" / "unit.yaml").read_bytes()).hexdigest()
    assert ref.serial == SERIAL and unit_model(st, 999) is None    # no default entry with a model
    # the snapshot a session keeps loads back even where the model file is gone
    (tmp_path / "models" / "unit.yaml").unlink()
    again = load_station_text(st.snapshot_yaml(), "session:meta/station_yaml")
    assert again.imu.units[SERIAL].model == st.imu.units[SERIAL].model


def test_missing_model_file_is_one_error_at_its_line(tmp_path):
    path = _station(tmp_path, "    default:\n      g_mps2: 9.8\n      model: nowhere.yaml\n")
    with pytest.raises(ConfigError) as e:
        load_station(path)
    assert e.value.line == 5 and e.value.field == "imu.units.default.model"
    assert "nowhere.yaml" in str(e.value)


def test_bad_model_file_names_the_model_file_and_line(tmp_path):
    _model(tmp_path / "unit.yaml")
    text = (tmp_path / "unit.yaml").read_text().replace("scale_factor_ppm: [", "scale_factor_ppm: [x, ", 1)
    (tmp_path / "unit.yaml").write_text(text)
    st = load_station(_station(tmp_path, "    default:\n      model: unit.yaml\n"))
    with pytest.raises(ConfigError) as e:
        check_station_units(st)
    assert e.value.file.endswith("unit.yaml") and "scale_factor_ppm" in e.value.field
    line = next(i for i, ln in enumerate(text.splitlines(), 1) if "[x, " in ln)
    assert e.value.line == line


def test_model_of_another_unit_is_refused(tmp_path):
    _model(tmp_path / "unit.yaml", serial=SERIAL)
    st = load_station(_station(tmp_path, "    default:\n      model: unit.yaml\n"))
    with pytest.raises(ConfigError) as e:
        unit_model(st, 4242)
    assert e.value.line == 4 and "unit 12345678" in str(e.value) and "4242" in str(e.value)


def test_sim_errors_are_checked_at_the_station_line(tmp_path):
    st = load_station(_station(tmp_path, "    default:\n      sim_errors:\n"
                                         "        scale_factor_accel: [0.1, 0.2]\n"))
    with pytest.raises(ConfigError) as e:
        check_station_units(st)
    assert e.value.line == 4 and "needs 3 numbers" in str(e.value)
    st = load_station(_station(tmp_path, "    default:\n      sim_errors: {scale_factr: 1}\n"))
    with pytest.raises(ConfigError, match="unknown field 'scale_factr'"):
        check_station_units(st)


def test_run_refuses_a_bad_model_before_anything_starts(tmp_path):
    (tmp_path / "unit.yaml").write_text("format: labkit-imu-model-1\n")
    st = _station(tmp_path, "    default:\n      model: unit.yaml\n")
    out = run_labkit("run", ROOT / "tests" / "procedures" / "static_short.yaml",
                     "--station", st, "--out", tmp_path / "s")
    assert out.returncode == 2
    err = out.stderr.strip().splitlines()
    assert len(err) == 1 and "unit.yaml:1" in err[0], out.stderr
    assert not (tmp_path / "s").exists() or not list((tmp_path / "s").glob("*.h5"))


def _packet(words) -> bytes:
    body = struct.pack(">6h2H", *words)
    return b"\xff" + body + bytes([sum(body) % 256])


def test_import_records_compensated_samples_that_invert_the_model(tmp_path):
    p = _model(tmp_path / "unit.yaml")
    st = _station(tmp_path, f"    {SERIAL}:\n      model: unit.yaml\n")
    rng = np.random.default_rng(3)
    n = 400
    words = np.column_stack([rng.integers(-3000, 3000, (n, 3)),
                             rng.integers(-3000, 3000, (n, 3)),
                             np.full(n, 1400), (np.arange(n) * 75) % 65536])
    raw = tmp_path / "cap.bin"
    raw.write_bytes(b"".join(_packet(w) for w in words))
    out = run_labkit("import", raw, "--mode", "continuous", "--rate-hz", 133, "--station", st,
                     "--serial", SERIAL, "--out", tmp_path / "out")
    assert out.returncode == 0, out.stderr
    assert "compensated samples recorded" in out.stderr
    path = out.stdout.strip().splitlines()[-1]
    comp = read_compensated(path)
    imu = SessionStore.open(path).imu
    assert comp.provenance["model_serial"] == comp.provenance["session_serial"] == SERIAL
    # Forward model from the body frame (labkit.calib.fullmodel, no mounting): the raw samples
    k_a, k_g = fm.body_matrices(p)
    u_a = comp.accel_mps2 @ k_a.T
    y_a = u_a + p[fm.group_slice("accel_quad")] * u_a ** 2 + p[fm.group_slice("accel_bias")]
    u_g = np.deg2rad(comp.rate_dps) @ k_g.T
    y_g = (u_g + p[fm.group_slice("gyro_quad")] * u_g ** 2 + p[fm.group_slice("gyro_bias")]
           + comp.accel_mps2 @ fm.gsens_matrix(p).T)
    np.testing.assert_allclose(y_a, imu.accel_mps2, atol=1e-9)
    np.testing.assert_allclose(np.rad2deg(y_g), imu.rate_dps, atol=1e-9)
    # and the compensation changed them by the model's size, not by nothing
    assert np.max(np.abs(comp.accel_mps2 - imu.accel_mps2)) > 0.01
