"""H^T R^-1 H accumulated on a fixed pattern (surfkf.normal_equations) and its use by the filter."""

import numpy as np
import pytest
import scipy.sparse as sp

import surfkf.normal_equations as ne
from surfkf.kalman import InformationKalmanFilter
from surfkf.mesh_energy import membrane_energy
from surfkf.shapes import icosphere


def _rows(F, n, m, rng):
    """``m`` rows on random triangles of ``F`` (3 signed entries each)."""
    f = rng.integers(0, F.shape[0], m)
    vals = rng.normal(size=(m, 3))
    return sp.csr_matrix((vals.ravel(), F[f].ravel(), np.arange(0, 3 * m + 1, 3)), shape=(m, n))


def _prior():
    V, F = icosphere(2)
    K = membrane_energy(V, F).tocsr()
    K.sort_indices()
    return F, K


def test_values_on_the_pattern_are_the_sparse_product():
    F, K = _prior()
    n = K.shape[0]
    rng = np.random.default_rng(0)
    H = sp.vstack([_rows(F, n, 500, rng), sp.csr_matrix(([1.0, 2.0], ([0, 0], [5, 5])), shape=(1, n))]).tocsr()
    H.has_canonical_format = False  # row 500 holds column 5 twice: summed, as in the product
    rinv = rng.uniform(0.5, 2.0, H.shape[0])
    W = ne.information_on_pattern(H, rinv, K)
    got = sp.csr_matrix((W, K.indices, K.indptr), shape=K.shape).toarray()
    np.testing.assert_allclose(got, (H.T @ sp.diags(rinv) @ H).toarray(), rtol=1e-13, atol=1e-13)


def test_a_coupling_outside_the_pattern_is_reported_not_dropped():
    F, K = _prior()
    n = K.shape[0]
    far = int(np.flatnonzero(K[0].toarray().ravel() == 0)[0])
    H = sp.csr_matrix(([1.0, 1.0], ([0, 0], [0, far])), shape=(1, n))
    assert ne.information_on_pattern(H, np.ones(1), K) is None
    M = K.copy()
    M.has_sorted_indices = False
    with pytest.raises(ValueError, match="sorted"):
        ne.information_on_pattern(H, np.ones(1), M)


def test_filter_updates_on_the_pattern_equal_those_by_sparse_products(monkeypatch):
    F, K = _prior()
    n = K.shape[0]
    rng = np.random.default_rng(1)
    frames = [(_rows(F, n, 300, rng), rng.uniform(0.5, 2.0, 300), rng.normal(size=300)) for _ in range(3)]

    def run():
        kf = InformationKalmanFilter(K, None, np.zeros(n), S0=1e-3, information="diagonal", method="direct")
        for H, ri, d in frames:
            kf.update(H, ri, d)
        return kf.mean, kf.time_varying_information().diagonal()

    real, used = ne.information_on_pattern, []
    monkeypatch.setattr(ne, "information_on_pattern", lambda *a: used.append(real(*a) is not None) or real(*a))
    on_pattern = run()
    assert used == [True] * 3  # every frame took the compiled path
    monkeypatch.setattr(ne, "information_on_pattern", lambda *a: None)  # the filter falls back
    by_products = run()
    for a, b in zip(on_pattern, by_products):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
