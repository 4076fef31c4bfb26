"""The augmented-state sigma-point filter against the batch estimate on the same record."""
import numpy as np

from labkit.calib import batch, fullmodel as fm, fullmodel_filter
from labkit.sim.imu_errors import ImuErrorModel

from fullmodel_cases import MOUNT_RAD, unit


def test_filter_agrees_with_batch_within_a_fraction_of_a_sigma():
    u = unit(ImuErrorModel(), seed=21)
    b = batch.fit(u.data)
    f = fullmodel_filter.fit(u.data)
    idx = b.estimated
    # Same data, same noise model: the two differ only by the filter's wide prior (2x the
    # data-sheet size, worth < 1 % of the data's information) and its one-pass linearisation;
    # the difference must be far below either sigma, and the sigmas alike.
    d = np.abs(f.params - b.params)[idx] / b.sigmas()[idx]
    assert d.max() < 0.3
    assert np.allclose(f.sigmas()[idx] / b.sigmas()[idx], 1.0, atol=0.05)
    truth = fm.truth_params(u.truth, MOUNT_RAD)
    assert np.abs((f.params - truth)[idx] / f.sigmas()[idx]).max() < 4.5


def test_without_bias_instability_the_filter_has_no_wander_states_and_still_agrees():
    u = unit(ImuErrorModel.white_only(), seed=22)
    noise = batch.NoiseConfig(0.0, 0.0)
    b = batch.fit(u.data, noise=noise)
    f = fullmodel_filter.fit(u.data, noise=noise)
    idx = b.estimated
    # white noise only: block means and segment means carry the same information, so the two
    # estimates differ by the prior and linearisation alone
    assert (np.abs(f.params - b.params)[idx] / b.sigmas()[idx]).max() < 0.1
    assert np.allclose(f.sigmas()[idx] / b.sigmas()[idx], 1.0, atol=0.02)
