"""Review: the torch (high-D) neighbour search must be as exact as the KD-tree.

TwoNN is translation invariant; the blocked float32 ranking of |a|² + |b|² − 2 a·b is
not, unless the rows are centred first: with a common offset the rounding error of the
ranking outgrows the neighbour distances and wrong candidates reach the exact re-measure.
"""
import numpy as np
import pytest

from ehope.lid.twonn import TwoNN, two_nearest


@pytest.mark.parametrize("offset", [0.0, 30.0, 100.0])
def test_torch_search_is_exact_under_a_common_offset(offset):
    rng = np.random.default_rng(0)
    X = rng.uniform(size=(1000, 5)) @ rng.normal(size=(5, 32)) * 0.05 + offset
    r1k, r2k = two_nearest(X, "kdtree")
    r1t, r2t = two_nearest(X, "torch")
    np.testing.assert_allclose(r1t, r1k, rtol=1e-9)
    np.testing.assert_allclose(r2t, r2k, rtol=1e-9)
    ref = TwoNN(method="kdtree").fit(X)
    ours = TwoNN(method="torch").fit(X)
    assert ours.d_fit == pytest.approx(ref.d_fit, rel=1e-9) and ours.d_mle == pytest.approx(ref.d_mle, rel=1e-9)


def test_estimate_does_not_depend_on_where_the_cloud_sits():
    rng = np.random.default_rng(1)
    X = rng.uniform(size=(800, 4)) @ rng.normal(size=(4, 24)) * 0.05
    a, b = TwoNN(method="torch").fit(X), TwoNN(method="torch").fit(X + 50.0)
    assert b.d_fit == pytest.approx(a.d_fit, rel=1e-6) and b.d_mle == pytest.approx(a.d_mle, rel=1e-6)
