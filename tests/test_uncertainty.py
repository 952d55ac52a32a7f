"""Uncertainty façade: calibration on data drawn from the model, confidence envelopes, the
standard-deviation picture, and type-II maximum likelihood of the prior weight and noise."""

import os

import numpy as np
import pytest
import scipy.sparse as sp

from surfkf.errors import InputError
from surfkf.uncertainty import (
    confidence_envelope,
    coverage,
    estimate_sigma,
    estimate_smoothness,
    posterior_variance,
    render_std_png,
    sample_prior,
    trace_inverse_product,
)

from uncertainty_grids import affine_basis, membrane, point_data, sparse_problem, thin_plate


@pytest.mark.parametrize("method", ["exact", "samples"])
def test_two_sigma_coverage_on_data_from_the_model(method):
    """True surfaces drawn from the prior, data with known sigma: the true error lies within two
    reported sigma at ~95 % of the nodes (20 replicates x 2304 nodes)."""
    N, lam, sigma = 48, 2.0, 0.3
    rng = np.random.default_rng(12)
    K0, G0 = membrane(N, N)
    n = N * N
    K, G = lam * K0, np.sqrt(lam) * G0
    H = point_data(n, np.sort(rng.choice(n, n // 4, replace=False)))
    Rinv = np.full(H.shape[0], sigma**-2)
    A = (K + H.T @ sp.diags(Rinv) @ H).tocsr()
    res = posterior_variance(A, method=method, rng=3, prior_factor=G, H=H, Rinv=Rinv, n_samples=64)
    std = np.sqrt(res.variance)
    truth = sample_prior(K, 20, rng=rng)
    from surfkf.sampling import LDLFactor

    fac = LDLFactor(A)
    errors = []
    for u in truth:
        d = H @ u + sigma * rng.standard_normal(H.shape[0])
        errors.append(u - fac.solve(H.T @ (Rinv * d)))
    errors = np.array(errors)
    assert 0.93 <= coverage(errors, std[None, :], k=2.0) <= 0.97
    assert 0.65 <= coverage(errors, std[None, :], k=1.0) <= 0.72


def test_coverage_values_and_validation():
    assert coverage([0.5, -1.5, 2.5], [1.0, 1.0, 1.0], k=2.0) == pytest.approx(2 / 3)
    assert coverage([0.5, -1.5, 2.5], 1.0, k=1.0) == pytest.approx(1 / 3)
    with pytest.raises(InputError):
        coverage([1.0, 2.0], [1.0, 0.0])
    with pytest.raises(InputError):
        coverage([1.0, 2.0], [1.0, 1.0, 1.0])


def test_confidence_envelope_along_normals():
    V = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 1.0], [0.0, 1.0, 2.0]])
    normals = np.array([[0.0, 0.0, 2.0], [0.0, 3.0, 0.0], [1.0, 1.0, 0.0]])
    var = np.array([1.0, 4.0, 0.25])
    lo, hi = confidence_envelope(V, normals, var, k=2.0)
    unit = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    np.testing.assert_allclose(hi - V, 2.0 * np.sqrt(var)[:, None] * unit)
    np.testing.assert_allclose(V - lo, hi - V)
    assert np.array_equal(V[0], [0.0, 0.0, 0.0])  # inputs untouched
    with pytest.raises(InputError, match="zero-length"):
        confidence_envelope(V, np.zeros((3, 3)), var)
    with pytest.raises(InputError, match="variance"):
        confidence_envelope(V, normals, -var)


def test_render_std_png_writes_a_picture_atomically(tmp_path):
    from PIL import Image

    N = 12
    yy, xx = np.mgrid[0:N, 0:N]
    V = np.column_stack([xx.ravel(), yy.ravel(), 0.1 * np.sin(xx.ravel())]).astype(float)
    idx = np.arange(N * N).reshape(N, N)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c])])
    std = np.hypot(xx - 6, yy - 6).ravel()
    out = render_std_png(tmp_path / "std.png", V, F, std, title="sigma", size=(4, 3), dpi=50)
    assert out == str(tmp_path / "std.png")
    with Image.open(out) as im:
        assert im.format == "PNG" and im.size == (200, 150)
        pixels = np.asarray(im.convert("RGB"))
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 20  # a coloured surface, not blank
    assert os.listdir(tmp_path) == ["std.png"]  # no temporary file left behind
    with pytest.raises(InputError, match="folder"):
        render_std_png(tmp_path / "missing" / "x.png", V, F, std)


def test_estimate_sigma_is_the_unbiased_formula():
    r = np.array([1.0, -2.0, 2.0, 0.0])
    assert estimate_sigma(r) == pytest.approx(np.sqrt(9.0 / 4))
    assert estimate_sigma(r, dof=1.0) == pytest.approx(np.sqrt(9.0 / 3))
    assert estimate_sigma(r, weights=[4.0, 1.0, 1.0, 1.0]) == pytest.approx(np.sqrt(12.0 / 4))
    with pytest.raises(InputError, match="dof"):
        estimate_sigma(r, dof=4.0)


def test_trace_inverse_product_exact_and_hutchinson():
    A, K, *_ = sparse_problem(thin_plate, 16, 0.2, 0.3, seed=3)
    ref = np.trace(np.linalg.solve(A.toarray(), K.toarray()))
    val, se = trace_inverse_product(A, K, method="exact")
    assert val == pytest.approx(ref, rel=1e-10) and se == 0.0
    est, se = trace_inverse_product(A, K, method="hutchinson", n_probes=200, rng=1)
    assert abs(est - ref) <= 4 * se and se < 0.1 * ref


def test_trace_with_selected_inverse_matches_dense():
    pytest.importorskip("selinv")
    from surfkf.uncertainty import _trace_selinv

    A, K, *_ = sparse_problem(thin_plate, 20, 0.2, 0.3, seed=4)
    ref = np.trace(np.linalg.solve(A.toarray(), K.toarray()))
    assert _trace_selinv(A, K) == pytest.approx(ref, rel=1e-10)


def _log_evidence(K0, H, d, lam, sigma, n0):
    """Reference: log p(d | lambda, sigma) up to a constant (flat prior on K0's null space),
    from its definition with log det A from a sparse LDL^T factor (no traces involved)."""
    from surfkf.sampling import LDLFactor

    n, m = K0.shape[0], H.shape[0]
    A = (lam * K0 + (H.T @ H) / sigma**2).tocsr()
    f = LDLFactor(A)
    mu = f.solve(H.T @ d / sigma**2)
    r = d - H @ mu
    return (n - n0) / 2 * np.log(lam) - m * np.log(sigma) - 0.5 * np.log(f.d).sum() - 0.5 * (
        lam * mu @ (K0 @ mu) + r @ r / sigma**2
    )


@pytest.mark.parametrize("prior,n0,lam", [(membrane, 1, 4.0), (thin_plate, 3, 20.0)])
def test_type2_ml_recovers_prior_weight_and_noise(prior, n0, lam):
    N, sigma = 32, 0.2
    rng = np.random.default_rng(5)
    K0, _ = prior(N, N)
    n = N * N
    null = "zero-mean" if n0 == 1 else affine_basis(N, N)
    u = sample_prior(lam * K0, 1, rng=rng, null_space=null)[0]
    H = sp.vstack([point_data(n, np.arange(n)), point_data(n, np.arange(n))]).tocsr()  # two scans
    d = H @ u + sigma * rng.standard_normal(2 * n)
    est = estimate_smoothness(K0, H, d, null_dim=n0)
    assert est.converged and est.evaluations < 40
    assert abs(est.lam / lam - 1) < 0.25
    assert abs(est.sigma / sigma - 1) < 0.08
    # MacKay's fixed point holds at the solution
    assert est.lam == pytest.approx((est.gamma - n0) / (est.mean @ (K0 @ est.mean)), rel=1e-5)
    # the Hutchinson route (data-side probes) agrees with the exact traces
    hut = estimate_smoothness(K0, H, d, null_dim=n0, trace="hutchinson", n_probes=32, rng=0)
    assert hut.lam == pytest.approx(est.lam, rel=0.05) and hut.sigma == pytest.approx(est.sigma, rel=0.01)


def test_type2_ml_is_the_maximum_of_the_dense_evidence():
    """Slow reference: the estimate is a stationary point (maximum) of the exact log evidence."""
    N = 14
    rng = np.random.default_rng(7)
    K0, _ = membrane(N, N)
    n = N * N
    H = point_data(n, np.sort(rng.choice(n, n // 2, replace=False)))
    u = sample_prior(3.0 * K0, 1, rng=rng)[0]
    d = H @ u + 0.3 * rng.standard_normal(H.shape[0])
    est = estimate_smoothness(K0, H, d, null_dim=1, lam=0.1, sigma=2.0)
    best = _log_evidence(K0, H, d, est.lam, est.sigma, 1)
    for dl, ds in [(1.05, 1.0), (0.95, 1.0), (1.0, 1.03), (1.0, 0.97), (1.03, 1.03)]:
        assert _log_evidence(K0, H, d, est.lam * dl, est.sigma * ds, 1) < best
    h = 1e-4
    grad = [
        (_log_evidence(K0, H, d, est.lam * np.exp(h), est.sigma, 1) - _log_evidence(K0, H, d, est.lam * np.exp(-h), est.sigma, 1)) / (2 * h),
        (_log_evidence(K0, H, d, est.lam, est.sigma * np.exp(h), 1) - _log_evidence(K0, H, d, est.lam, est.sigma * np.exp(-h), 1)) / (2 * h),
    ]
    assert np.abs(grad).max() < 1e-3
    # with the noise known, only lambda is estimated
    fixed = estimate_smoothness(K0, H, d, null_dim=1, sigma=0.3, estimate_noise=False)
    g = (_log_evidence(K0, H, d, fixed.lam * np.exp(h), 0.3, 1) - _log_evidence(K0, H, d, fixed.lam * np.exp(-h), 0.3, 1)) / (2 * h)
    assert fixed.sigma == 0.3 and abs(g) < 1e-3


def test_estimate_smoothness_validation():
    K0, _ = membrane(5, 5)
    H = point_data(25, np.arange(25))
    with pytest.raises(InputError, match="d"):
        estimate_smoothness(K0, H, np.zeros(24))
    with pytest.raises(InputError, match="null_dim"):
        estimate_smoothness(K0, H, np.arange(25.0), null_dim=-1)
    with pytest.raises(InputError, match="trace"):
        estimate_smoothness(K0, H, np.arange(25.0), trace="magic")
