"""Posterior variance diag(A^-1) (Appendix C): exact against dense inverses, stated errors of the
estimates, and the behaviour the paper's Bayesian reading predicts (holes, overlapping scans)."""

import numpy as np
import pytest
import scipy.sparse as sp

from surfkf import variance as var_mod
from surfkf.errors import InputError
from surfkf.sampling import sqrt_factor
from surfkf.solve import MapSolver
from surfkf.variance import posterior_variance, selinv_available

from uncertainty_grids import membrane, point_data, sparse_problem, thin_plate


def _dense_diag(A):
    return np.diag(np.linalg.inv(A.toarray()))


def _reference_diag(A, n_check):
    """Exact diag(A^-1): everywhere with selinv, else at n_check random vertices (column solves
    with a sparse factor, to keep the test fast without the optional package)."""
    n = A.shape[0]
    if selinv_available():
        return posterior_variance(A, method="exact").variance, np.arange(n)
    idx = np.sort(np.random.default_rng(99).choice(n, n_check, replace=False))
    from surfkf.solve import DirectSolver

    return posterior_variance(A, method="columns", indices=idx, solver=DirectSolver(A)).variance, idx


@pytest.mark.parametrize("prior", [membrane, thin_plate])
@pytest.mark.parametrize("periodic", [False, True])
def test_exact_equals_dense_inverse(prior, periodic):
    A, *_ = sparse_problem(prior, 20, 0.1, 0.1, seed=1, periodic=periodic)
    res = posterior_variance(A, method="exact")
    ref = _dense_diag(A)
    assert res.method == "exact" and res.variance.shape == (400,)
    np.testing.assert_allclose(res.variance, ref, rtol=1e-10)
    assert res.relative_error == 0.0 and not res.std_error.any()


@pytest.mark.skipif(not selinv_available(), reason="selinv not installed")
@pytest.mark.parametrize("prior", [membrane, thin_plate])
def test_exact_selinv_equals_dense_inverse(prior):
    A, *_ = sparse_problem(prior, 30, 0.05, 0.1, seed=2)
    res = posterior_variance(A, method="exact")
    assert res.backend == "selinv"
    np.testing.assert_allclose(res.variance, _dense_diag(A), rtol=1e-10)


def test_exact_without_selinv_falls_back_to_sparse_columns(monkeypatch):
    A, *_ = sparse_problem(thin_plate, 24, 0.05, 0.1, seed=3)
    monkeypatch.setattr(var_mod, "selinv_available", lambda: False)
    monkeypatch.setattr(var_mod, "DENSE_MAX", 100)
    res = posterior_variance(A, method="exact", indices=[0, 5, 300])
    assert res.backend == "direct"
    np.testing.assert_allclose(res.variance, _dense_diag(A)[[0, 5, 300]], rtol=1e-10)
    monkeypatch.setattr(var_mod, "COLUMNS_EXACT_MAX", 100)
    with pytest.raises(var_mod.MissingDependencyError, match="selinv"):
        posterior_variance(A, method="exact")
    # 'auto' falls back cleanly instead of raising: a thin plate without its factor is probed
    # (and the large measured error of probing is reported as a warning)
    with pytest.warns(RuntimeWarning, match="probe"):
        assert posterior_variance(A, rng=0).method == "probe"


def test_columns_with_multigrid_solver():
    A, *_ = sparse_problem(thin_plate, 40, 0.05, 0.1, seed=4)
    idx = np.array([0, 17, 801, 1599])
    solver = MapSolver(A, method="sa", order=2)
    res = posterior_variance(A, method="columns", indices=idx, solver=solver)
    np.testing.assert_allclose(res.variance, _dense_diag(A)[idx], rtol=1e-7)
    assert res.n_solves == 4 and np.array_equal(res.indices, idx)


@pytest.mark.parametrize("prior,n_samples", [(membrane, 16), (thin_plate, 32)])
def test_sample_estimate_within_stated_error(prior, n_samples):
    """64 x 64 grid, 5 % of the nodes observed: the block Rao-Blackwellized Monte-Carlo estimate
    meets the 10 % goal and its stated error describes its actual error."""
    A, K, G, H, Rinv = sparse_problem(prior, 64, 0.05, 0.1, seed=5)
    res = posterior_variance(A, method="samples", n_samples=n_samples, rng=7, prior_factor=G, H=H, Rinv=Rinv)
    exact, idx = _reference_diag(A, n_check=800)
    rel = np.abs(res.variance[idx] - exact) / exact
    assert rel.mean() <= 0.10
    # the stated mean relative error is the actual one within a factor 1.5
    assert res.relative_error / 1.5 <= rel.mean() <= 1.5 * res.relative_error
    # per vertex: |error| <= 2 stated standard errors for most vertices (the Monte-Carlo error is a
    # mean of squared Gaussians, slightly skewed, so a little under the Gaussian 95 %)
    within = np.mean(np.abs(res.variance[idx] - exact) <= 2 * res.std_error[idx])
    assert 0.8 <= within <= 0.99
    assert res.n_solves == n_samples and res.details["mean_patch_size"] > 50


def test_sample_estimate_error_shrinks_with_samples():
    A, K, G, H, Rinv = sparse_problem(membrane, 40, 0.05, 0.1, seed=6)
    exact, idx = _reference_diag(A, n_check=400)
    errs = []
    for ns in (8, 128):
        res = posterior_variance(A, method="samples", n_samples=ns, rng=11, prior_factor=G, H=H, Rinv=Rinv)
        errs.append(np.mean(np.abs(res.variance[idx] - exact) / exact))
    # 16x the samples: about 4x smaller error (allow 2.5x)
    assert errs[1] < errs[0] / 2.5


def test_probe_is_accurate_when_correlations_are_short_and_states_its_error():
    """Probing is exact up to A^-1's couplings within a colour: with data at every node the
    posterior correlation length is short and a distance-k colouring suffices."""
    K, G = membrane(40, 40)
    n = K.shape[0]
    A = (K + 4.0 * sp.eye(n)).tocsr()
    exact = _dense_diag(A)
    res = posterior_variance(A, method="probe", n_probes=40, rng=0)
    rel = np.abs(res.variance - exact) / exact
    assert res.details["n_colours"] <= 40 and res.n_solves == res.details["n_colours"] + 16
    assert rel.mean() < 0.02
    check = res.details["check_indices"]
    assert res.relative_error == pytest.approx(rel[check].mean(), rel=1e-6)


def test_variance_grows_in_holes_and_shrinks_where_scans_overlap():
    N = 32
    K, _ = membrane(N, N)
    n = N * N
    yy, xx = np.mgrid[0:N, 0:N]
    hole = ((xx - 8) ** 2 + (yy - 16) ** 2 <= 16).ravel()
    scan1 = np.flatnonzero((xx < 24).ravel() & ~hole)  # left 3/4, with a hole
    scan2 = np.flatnonzero((xx >= 16).ravel())  # right half: overlaps scan1 on 16 <= x < 24
    H = sp.vstack([point_data(n, scan1), point_data(n, scan2)]).tocsr()
    A = (K + 100.0 * (H.T @ H)).tocsr()
    v = posterior_variance(A, method="exact").variance.reshape(N, N)
    single = v[4:28, 4:12][~hole.reshape(N, N)[4:28, 4:12]].mean()  # scan 1 only, away from the hole
    overlap = v[4:28, 18:22].mean()
    assert v.ravel()[hole].mean() > 3 * single  # no data: much larger variance
    assert v[16, 8] == v.max()  # largest at the centre of the hole
    # two independent measurements of equal sigma: variance about halved
    assert 0.4 < overlap / single < 0.65


def test_auto_choice_and_indices():
    A, K, G, H, Rinv = sparse_problem(membrane, 20, 0.1, 0.1, seed=8)
    res = posterior_variance(A, indices=[3, 1, 3])
    assert res.method == "exact"
    np.testing.assert_allclose(res.variance, _dense_diag(A)[[3, 1, 3]], rtol=1e-10)


def test_input_validation():
    A, K, G, H, Rinv = sparse_problem(thin_plate, 12, 0.2, 0.1, seed=9)
    with pytest.raises(InputError, match="symmetric"):
        posterior_variance(sp.triu(A).tocsr())
    with pytest.raises(InputError, match="indices"):
        posterior_variance(A, indices=[0, 144])
    with pytest.raises(InputError, match="method"):
        posterior_variance(A, method="magic")
    with pytest.raises(InputError, match="n_samples"):
        posterior_variance(A, method="samples", n_samples=0)
    # a thin plate is not diagonally dominant: samples need its factor
    with pytest.raises(InputError, match="prior_factor"):
        posterior_variance(A, method="samples", rng=0)
    with pytest.raises(InputError, match="positive definite"):
        posterior_variance(K, method="exact")  # singular prior without data
    before = A.copy()
    posterior_variance(A, method="samples", rng=0, prior_factor=G, H=H, Rinv=Rinv, n_samples=4)
    assert abs(A - before).max() == 0 and np.array_equal(A.indices, before.indices)


def test_sqrt_factor_reproduces_A():
    A, K, G, H, Rinv = sparse_problem(thin_plate, 10, 0.3, 0.2, seed=10)
    W = sqrt_factor(A, prior_factor=G, H=H, Rinv=Rinv)
    assert abs(W.T @ W - A).max() < 1e-10
    # a membrane system is an M-matrix: its square root is found without any factor given
    Am, *_ = sparse_problem(membrane, 10, 0.3, 0.2, seed=10)
    Wm = sqrt_factor(Am)
    assert abs(Wm.T @ Wm - Am).max() < 1e-10
    # extra information on top of G and H (a filter's S) is split exactly as well
    extra = sp.diags(np.linspace(0.0, 2.0, 100)) + 0.1 * (sp.eye(100, k=1) + sp.eye(100, k=-1))
    S = (A + extra + 0.2 * sp.eye(100)).tocsr()
    Ws = sqrt_factor(S, prior_factor=G, H=H, Rinv=Rinv)
    assert abs(Ws.T @ Ws - S).max() < 1e-10
    with pytest.raises(InputError, match="diagonally dominant"):
        sqrt_factor(A)


def test_sample_estimate_on_an_irregular_mesh_needs_no_factor():
    """Patches are built from A's graph alone: an irregular Delaunay mesh with a graph-Laplacian
    (membrane-type, an M-matrix) prior, whose square root is found automatically."""
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(13)
    P = rng.random((2000, 2))
    tri = Delaunay(P).simplices
    i = np.concatenate([tri[:, 0], tri[:, 1], tri[:, 2]])
    j = np.concatenate([tri[:, 1], tri[:, 2], tri[:, 0]])
    W = sp.csr_matrix((np.ones(i.size), (i, j)), shape=(2000, 2000))
    W = ((W + W.T) > 0).astype(float)
    L = (sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W).tocsr()
    obs = rng.choice(2000, 200, replace=False)
    A = (L + sp.diags(np.bincount(obs, minlength=2000) * 25.0)).tocsr()
    res = posterior_variance(A, method="samples", n_samples=32, rng=1)
    exact = posterior_variance(A, method="exact").variance  # checked against dense inverses above
    rel = np.abs(res.variance - exact) / exact
    assert rel.mean() <= 0.05
    assert res.relative_error / 1.5 <= rel.mean() <= 1.5 * res.relative_error
