"""Batch least squares of the full model: exact on noiseless data, calibrated sigmas with noise."""
import numpy as np
import pytest

from labkit.calib import batch, fullmodel as fm
from labkit.sim.imu_errors import ImuErrorModel

from fullmodel_cases import MOUNT_RAD, errors_only, unit

NOISE = batch.NoiseConfig()


def test_noiseless_record_gives_the_parameters_exactly():
    u = unit(errors_only(), seed=2, dwell_s=3.0)
    psd = np.full(6, 1e-6)                     # any positive weights: the data fit exactly
    r = batch.fit(u.data, fm.FULL_GROUPS, batch.NoiseConfig(0.0, 0.0), psd=psd)
    truth = fm.truth_params(u.truth, MOUNT_RAD)
    assert np.abs(r.params - truth).max() < 1e-10
    assert np.all(np.abs(r.params - truth) < 1e-8 * fm.TYPICAL)
    assert r.chi2 < 1e-12


def test_noisy_records_over_seeds_are_within_their_sigmas():
    # 4 units x 39 parameters = 156 z-scores. If the sigmas are right each is N(0, 1):
    # P(any |z| > 4.5) = 156 * 6.8e-6 = 1e-3; the pooled std has a sampling sd of
    # 1 / sqrt(2 * 156) = 0.057, so [0.8, 1.2] is a +-3.5 sd band.
    zs = []
    for seed in range(4):
        u = unit(ImuErrorModel(), seed=10 + seed)
        r = batch.fit(u.data, fm.FULL_GROUPS, NOISE)
        truth = fm.truth_params(u.truth, MOUNT_RAD)
        zs.append((r.params - truth) / r.sigmas())
        assert 0.6 < r.chi2 / r.dof < 1.6      # chi2 of 100 dof: sd 0.14 per dof
    z = np.concatenate(zs)
    assert np.abs(z).max() < 4.5
    assert 0.8 < z.std() < 1.2


def test_white_noise_is_measured_from_the_data():
    u = unit(ImuErrorModel(), seed=5)
    q = batch.white_psd(u.data)
    want = np.array([u.truth["vrw_mps_rthz"] ** 2] * 3
                    + [np.radians(u.truth["arw_dps_rthz"]) ** 2] * 3)
    # ~480 block differences per channel: the variance estimate has a relative sd of
    # sqrt(2 / 480) = 6.5 %; the 75/25 Hz output low-pass lowers 1 s block means by < 2 %.
    assert q / want == pytest.approx(np.ones(6), abs=0.2)


def test_gauss_markov_covariance_matches_a_direct_integral():
    t0, t1, tau, s = np.array([0.0, 5.0, 40.0]), np.array([3.0, 20.0, 41.0]), 7.0, 0.3
    k = batch.gm_covariance(t0, t1, s, tau)
    grid = [np.linspace(a, b, 1601) for a, b in zip(t0, t1)]
    for i in range(3):
        for j in range(3):
            d = np.abs(grid[i][:, None] - grid[j][None, :])
            assert k[i, j] == pytest.approx(s ** 2 * np.exp(-d / tau).mean(), rel=2e-3)


def test_a_static_design_cannot_give_gyro_scale_and_says_which():
    faces = [(0, 0, 0), (0, 90, 0), (0, -90, 0), (0, 0, 90), (0, 0, -90), (0, 0, 180)]
    u = unit(ImuErrorModel(), seed=6, orientations=faces)
    with pytest.raises(fm.FullModelError, match="gyro_(scale|misalign).*not observable"):
        batch.fit(u.data, fm.FULL_GROUPS, NOISE)
    r = batch.fit(u.data, fm.STATIC_GROUPS, NOISE)
    assert set(r.groups) == set(fm.STATIC_GROUPS)
    assert np.all(r.sigmas()[fm.group_slice("gyro_scale")] == 0)


def test_json_keeps_the_bias_keys_of_the_single_position_result():
    u = unit(ImuErrorModel(), seed=7)
    d = batch.fit(u.data, fm.FULL_GROUPS, NOISE).to_json_dict()
    assert d["accel_bias"]["unit"] == "m/s^2" and d["gyro_drift"]["unit"] == "deg/s"
    assert len(d["accel_bias"]["value"]) == 3 and len(d["gyro_drift"]["sigma"]) == 3
    assert d["gyro_scale_factor"]["unit"] == "ppm" and d["gyro_scale_factor"]["estimated"]
    c = np.array(d["correlation"]["matrix"])
    assert c.shape == (fm.N_PARAMS, fm.N_PARAMS) and np.allclose(np.diag(c), 1.0)


def test_gauss_markov_allan_deviation_has_the_bias_instability_shape():
    # AVAR(T) = (Var m1 + Var m2 - 2 Cov(m1, m2)) / 2 for adjacent means: white-like (1/sqrt(T))
    # well below tau, a peak of 0.62 sigma near 1.9 tau, falling as 1/sqrt(T) again far above.
    tau = 100.0
    def adev(T):
        return np.sqrt(np.subtract(*batch.gm_covariance([0, T], [T, 2 * T], 1.0, tau)[0]))

    ts = np.geomspace(1, 5000, 400)
    a = np.array([adev(t) for t in ts])
    assert a.max() == pytest.approx(0.617, abs=0.005)
    assert ts[a.argmax()] / tau == pytest.approx(1.9, abs=0.1)
    assert adev(40000.0) / adev(10000.0) == pytest.approx(0.5, abs=0.01)
