"""The sensor model's first-order recursion against scipy's general filter (the oracle), across
the block boundaries of its matrix form and at the ends of its range of decay."""
import numpy as np
import pytest
from scipy.signal import lfilter

from labkit.sim.recursion import first_order


@pytest.mark.parametrize("b, c", [(0.3, 0.7), (1e-3, 0.99999), (0.5, 0.0), (2.0, 1.0)])
@pytest.mark.parametrize("n", [1, 13, 31, 32, 33, 100])
def test_matches_the_general_filter(b, c, n):
    rng = np.random.default_rng(n)
    x, y0 = rng.standard_normal((n, 3)), rng.standard_normal(3)
    ref, _ = lfilter([b], [1.0, -c], x, axis=0, zi=(c * y0)[None, :])
    np.testing.assert_allclose(first_order(b, c, x, y0), ref, rtol=1e-12, atol=1e-12)


def test_a_growing_recursion_is_refused():
    with pytest.raises(ValueError):
        first_order(1.0, 1.5, np.zeros((2, 3)), np.zeros(3))
