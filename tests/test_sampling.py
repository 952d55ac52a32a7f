"""Samples of the posterior (Appendix C, eq. 39 and perturbation-optimization) and of the
Gibbs prior (eq. 18): covariances converge at the Monte-Carlo rate to the exact ones, and prior
samples have the power spectrum the energy implies."""

import numpy as np
import pytest
import scipy.sparse as sp

from surfkf.errors import InputError
from surfkf.sampling import LDLFactor, sample_posterior, sample_prior

from uncertainty_grids import affine_basis, membrane, sparse_problem, thin_plate


def _cov_error(samples, mean, Z):
    D = samples - mean
    C = D.T @ D / D.shape[0]
    return np.linalg.norm(C - Z)


def _expected_cov_error(Z, N):
    # E |C_N - Z|_F^2 = (|Z|_F^2 + tr(Z)^2) / N for N Gaussian samples with known mean
    return np.sqrt((np.linalg.norm(Z) ** 2 + np.trace(Z) ** 2) / N)


@pytest.mark.parametrize("method", ["cholesky", "perturb"])
@pytest.mark.parametrize("prior", [membrane, thin_plate])
def test_posterior_sample_covariance_converges_like_one_over_sqrt_n(method, prior):
    A, K, G, H, Rinv = sparse_problem(prior, 6, 0.3, 0.5, seed=0)
    Z = np.linalg.inv(A.toarray())
    mean = np.linspace(-1.0, 1.0, 36)
    kw = dict(prior_factor=G, H=H, Rinv=Rinv) if method == "perturb" else {}
    errs = []
    for N in (500, 8000):
        s = sample_posterior(A, mean, N, rng=N, method=method, **kw)
        assert s.shape == (N, 36)
        err = _cov_error(s, mean, Z)
        assert err <= 2.0 * _expected_cov_error(Z, N)
        errs.append(err)
    # 16x the samples: the error shrinks by about 4 (1/sqrt(N)), and at least by 2.5
    assert errs[1] < errs[0] / 2.5
    # and the sample mean converges to the given mean
    s = sample_posterior(A, mean, 4000, rng=3, method=method, **kw)
    assert np.abs(s.mean(axis=0) - mean).max() < 5 * np.sqrt(np.diag(Z).max() / 4000)


def test_cholesky_noise_is_eq39():
    """u = P^T L^-T D^-1/2 z exactly (the LDL^T route of Appendix C)."""
    A, *_ = sparse_problem(thin_plate, 7, 0.3, 0.5, seed=1)
    f = LDLFactor(A)
    z = np.random.default_rng(0).standard_normal((49, 3))
    L = f.L.toarray()
    v = np.linalg.solve(L.T, z / np.sqrt(f.d)[:, None])  # L^T v = D^-1/2 z, factored order
    u = v[f.perm]  # back to the original order
    np.testing.assert_allclose(f.sample_noise(z), u, rtol=1e-9, atol=1e-12)
    P = np.zeros((49, 49))
    P[f.perm, np.arange(49)] = 1.0
    np.testing.assert_allclose(P.T @ (L * f.d) @ L.T @ P, A.toarray(), atol=1e-10)


def test_posterior_samples_of_vector_valued_mean_and_reproducibility():
    A, K, G, H, Rinv = sparse_problem(membrane, 5, 0.4, 0.5, seed=2)
    mean = np.zeros((25, 3))
    a = sample_posterior(A, mean, 4, rng=5)
    b = sample_posterior(A, mean, 4, rng=5)
    assert a.shape == (4, 25, 3) and np.array_equal(a, b)
    assert not np.allclose(a[..., 0], a[..., 1])  # independent noise per coordinate
    with pytest.raises(InputError, match="mean"):
        sample_posterior(A, np.zeros(24), 2, rng=0)
    with pytest.raises(InputError, match="method"):
        sample_posterior(A, np.zeros(25), 2, rng=0, method="gibbs")


def test_ldl_rejects_indefinite_and_singular():
    K, _ = membrane(5, 5)
    with pytest.raises(InputError):
        LDLFactor(K)  # singular: constants are free
    with pytest.raises(InputError):
        LDLFactor((K - 0.5 * sp.eye(25)).tocsr())


def _prior_cov_error(samples, Kplus):
    C = samples.T @ samples / samples.shape[0]
    return np.linalg.norm(C - Kplus), _expected_cov_error(Kplus, samples.shape[0])


@pytest.mark.parametrize("method", ["cholesky", "perturb"])
def test_prior_samples_are_exact_pseudo_inverse_gaussians(method):
    K, G = membrane(5, 5)
    Kplus = np.linalg.pinv(K.toarray())
    s = sample_prior(K, 8000, rng=1, method=method, prior_factor=G)
    np.testing.assert_allclose(s.mean(axis=1), 0.0, atol=1e-10)  # zero-mean: null component removed
    err, expected = _prior_cov_error(s, Kplus)
    assert err <= 2.0 * expected

    Kt, Gt = thin_plate(6, 6)
    Q = affine_basis(6, 6)
    s = sample_prior(Kt, 8000, rng=2, method=method, prior_factor=Gt, null_space=Q)
    assert np.abs(s @ Q).max() < 1e-8 * np.abs(s).max() * 36  # no affine component
    err, expected = _prior_cov_error(s, np.linalg.pinv(Kt.toarray()))
    assert err <= 2.0 * expected


def test_prior_needs_complete_null_space():
    Kt, _ = thin_plate(6, 6)
    with pytest.raises(InputError, match="null_space"):
        sample_prior(Kt, 2, rng=0)  # affine fields are free too
    K, _ = membrane(5, 5)
    with pytest.raises(InputError, match="null space"):
        sample_prior(K, 2, rng=0, null_space=np.arange(25.0))


def _spectrum_slope(samples, N):
    """Log-log slope of the radially averaged power spectrum over 2 <= |k| <= N/8 (grid units)."""
    P = np.mean(np.abs(np.fft.fft2(samples.reshape(-1, N, N))) ** 2, axis=0)
    k = np.fft.fftfreq(N) * N
    kr = np.hypot(*np.meshgrid(k, k, indexing="ij"))
    radii = np.arange(2, N // 8 + 1)
    power = [P[(kr >= r - 0.5) & (kr < r + 0.5)].mean() for r in radii]
    return np.polyfit(np.log(radii), np.log(power), 1)[0]


@pytest.mark.parametrize("prior,slope", [(membrane, -2.0), (thin_plate, -4.0)])
@pytest.mark.parametrize("method", ["fft", "cholesky"])
def test_prior_power_spectrum(prior, slope, method):
    """Membrane priors are Brownian surfaces (power ~ 1/|k|^2), thin plates ~ 1/|k|^4."""
    N = 128
    K, G = prior(N, N, periodic=True)
    s = sample_prior(K, 8, rng=4, method=method, grid_shape=(N, N) if method == "fft" else None)
    assert s.shape == (8, N * N)
    assert abs(_spectrum_slope(s, N) - slope) <= 0.3


def test_fft_matches_sparse_prior_and_checks_periodicity():
    K, _ = membrane(8, 8, periodic=True)
    s = sample_prior(K, 8000, rng=6, method="fft", grid_shape=(8, 8))
    err, expected = _prior_cov_error(s, np.linalg.pinv(K.toarray()))
    assert err <= 2.0 * expected
    Kopen, _ = membrane(8, 8)
    with pytest.raises(InputError, match="circulant"):
        sample_prior(Kopen, 2, rng=0, method="fft", grid_shape=(8, 8))
    with pytest.raises(InputError, match="grid_shape"):
        sample_prior(K, 2, rng=0, method="fft", grid_shape=(4, 8))
