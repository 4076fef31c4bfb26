"""Model files: round trip, and bad files named by file, line and field."""
import numpy as np
import pytest

from labkit.calib import fullmodel as fm
from labkit.calib.fullmodel_result import FullModel
from labkit.calib.model_file import load_model, save_model
from labkit.core.errors import ConfigError

GOOD = """format: labkit-imu-model-1
serial: 1234
accel:
  bias_mps2: [0.01, -0.02, 0.03]
  scale_factor_ppm: [100, -200, 300]
  nonorthogonality_mrad: [0.1, 0.2, 0.3]
gyro:
  bias_dps: [0.1, 0.2, 0.3]
  scale_factor_ppm: [10, 20, 30]
  misalignment_mrad: [1, 2, 3, 4, 5, 6]
mounting:
  rotation_mrad: [1, 2, 3]
"""


def test_round_trip_keeps_values_and_sigmas(tmp_path):
    rng = np.random.default_rng(1)
    p = rng.normal(0, 1, fm.N_PARAMS) * fm.TYPICAL
    m = FullModel(params=p, estimated=np.arange(fm.N_PARAMS),
                  covariance=np.diag((fm.TYPICAL / 7.0) ** 2), method="batch")
    back = load_model(save_model(m, tmp_path / "unit.yaml", serial=99))
    assert back.params == pytest.approx(p, rel=1e-15, abs=1e-300)
    assert back.sigmas() == pytest.approx(m.sigmas(), rel=1e-15)
    assert "serial 99" in back.notes


def test_a_hand_written_file_reads_in_user_units(tmp_path):
    f = tmp_path / "m.yaml"
    f.write_text(GOOD)
    m = load_model(f)
    assert m.value("accel_scale") == pytest.approx([1e-4, -2e-4, 3e-4])
    assert m.value("gyro_bias") == pytest.approx(np.radians([0.1, 0.2, 0.3]))
    assert m.value("gyro_misalign") == pytest.approx(np.arange(1, 7) * 1e-3)
    assert m.value("accel_quad") == pytest.approx([0, 0, 0])


@pytest.mark.parametrize("old, new, line, field", [
    ("  scale_factor_ppm: [100, -200, 300]", "  scale_factr_ppm: [100, -200, 300]", 5,
     "accel.scale_factr_ppm"),
    ("  misalignment_mrad: [1, 2, 3, 4, 5, 6]", "  misalignment_mrad: [1, 2, 3]", 10,
     "gyro.misalignment_mrad"),
    ("  bias_dps: [0.1, 0.2, 0.3]", "  bias_dps: [0.1, .nan, 0.3]", 8, "gyro.bias_dps"),
    ("format: labkit-imu-model-1", "format: something-else", 1, "format"),
    ("  rotation_mrad: [1, 2, 3]", "  rotation_mrad: [1, 2, x]", 12, "mounting.rotation_mrad"),
])
def test_bad_files_name_file_line_and_field(tmp_path, old, new, line, field):
    f = tmp_path / "bad.yaml"
    f.write_text(GOOD.replace(old, new))
    with pytest.raises(ConfigError) as e:
        load_model(f)
    assert e.value.file == str(f) and e.value.line == line and e.value.field.startswith(field)


def test_bad_sigma_block_is_named(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text(GOOD + "sigma:\n  gyro:\n    bias_dps: [0.1, 0.2]\n")
    with pytest.raises(ConfigError) as e:
        load_model(f)
    assert e.value.line == 15 and e.value.field == "sigma.gyro.bias_dps"


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_model(tmp_path / "none.yaml")
