"""Contaminated-Gaussian sensors (eq. 35): density, EM weights as a majorizer, parameter EM, robust fits."""

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.stats import multivariate_normal, norm

from surfkf.errors import InputError
from surfkf.measurements import spring_terms
from surfkf.prior import offset_prior, prior_stiffness, smoothness_weight
from surfkf.robust import (
    CHI_MEDIAN,
    SIGMA2_MIN_FACTOR,
    ContaminatedGaussian,
    estimate_parameters,
    incidence_sigma,
    range_sigma,
    robust_energy,
    robust_terms,
)
from scipy.sparse.linalg import spsolve
from surfkf.surface import TriMesh
from surfkf.templates import icosphere

SIGMA = 5e-4
CENTER = np.array([0.02, -0.01, 0.5])
RADIUS = 0.1


def _scan_sphere(n_inliers, outlier_fraction, seed):
    """Six range sensors around a sphere; along-ray noise; outliers in the box and along rays.

    Returns points, outlier mask.  Half the outliers are uniform in the data's bounding box grown
    by 10 % per side, half are returns moved along their own ray by up to +-5 cm (multipath /
    mixed pixels), which puts many of them close to the surface.
    """
    rng = np.random.default_rng(seed)
    dist = 0.5
    per = n_inliers // 6
    P, O = [], []
    for axis in np.vstack([np.eye(3), -np.eye(3)]):
        o = CENTER + dist * axis
        u = rng.standard_normal((5 * per, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        u = u[u @ axis > RADIUS / dist + 0.02][:per]  # visible from o
        x = CENTER + RADIUS * u
        ray = (x - o) / np.linalg.norm(x - o, axis=1, keepdims=True)
        P.append(x + SIGMA * rng.standard_normal((per, 1)) * ray)
        O.append(np.repeat(o[None], per, axis=0))
    P, O = np.vstack(P), np.vstack(O)
    n_out = int(round(outlier_fraction * len(P) / (1.0 - outlier_fraction)))
    lo, hi = P.min(axis=0), P.max(axis=0)
    box = lo - 0.1 * (hi - lo) + rng.random((n_out - n_out // 2, 3)) * 1.2 * (hi - lo)
    idx = rng.choice(len(P), n_out // 2, replace=False)
    ray = (P[idx] - O[idx]) / np.linalg.norm(P[idx] - O[idx], axis=1, keepdims=True)
    along = P[idx] + (rng.random((len(idx), 1)) - 0.5) * 0.1 * ray
    Q = np.vstack([P, box, along])
    return Q, np.r_[np.zeros(len(P), bool), np.ones(n_out, bool)]


def _template(P, level):
    c = np.median(P, axis=0)
    V, F = icosphere(level, 1.1 * float(np.median(np.linalg.norm(P - c, axis=1))), c)
    return TriMesh(V, F)


def _fit(P, template, data_term, iterations, lam_iterations):
    """A local copy of fit_surface's loop: attach, (robust) springs, thin plate, direct solve.

    ``data_term(mesh, att, N, it) -> (Measurement, true data energy, stiffness per point)``.  The
    prior weight follows the data information density (sum of stiffnesses per area) for the
    first ``lam_iterations`` iterations and is frozen afterwards.  Returns the mesh and the true
    total energy before every step.
    """
    mesh = template
    K = prior_stiffness(template, "thin-plate")
    energies = []
    for it in range(iterations):
        N = mesh.vertex_normals
        att = mesh.closest_points(P)
        meas, E_data, stiffness = data_term(mesh, att, N, it)
        if it < lam_iterations:
            lam = smoothness_weight(stiffness.sum() / mesh.face_areas.sum(), template.mean_edge_length, "thin-plate")
        Ap, bp, Ep = offset_prior(K, mesh.V, N, lam)
        Ad, bd = meas.normal_equations()
        A = (Ap + Ad).tocsr()
        A = A + sp.identity(A.shape[0]) * (1e-12 * A.diagonal().mean())
        delta = spsolve(A.tocsc(), bp + bd)
        energies.append(Ep + E_data)
        mesh = mesh.with_vertices(mesh.V + delta[:, None] * N)
    return mesh, np.array(energies)


def _gaussian_term(P):
    def term(mesh, att, N, it):
        meas = spring_terms(mesh, P, SIGMA, att, N)
        return meas, meas.energy(), np.full(len(P), SIGMA**-2)

    return term


def _robust_term(P, anneal_iterations, state):
    """Graduated non-convexity: the lower bound of the EM noise scale halves every iteration
    from the residuals' MAD scale down to 1; afterwards the model is frozen (monotone MM)."""
    extent = float(np.linalg.norm(P.max(axis=0) - P.min(axis=0)))

    def term(mesh, att, N, it):
        r = np.linalg.norm(P - att.points, axis=1)
        if it == 0:
            state["start"] = float(np.median(r / SIGMA) / 0.6745)
        if it < anneal_iterations:
            lo = min(20.0, max(1.0, state["start"] * 0.5**it))
            state["model"] = estimate_parameters(r, SIGMA, extent=extent, scale_bounds=(lo, 20.0)).model
        meas, st = robust_terms(mesh, P, state["model"], att, N)
        state["stats"] = st
        return meas, st.energy, st.stiffness

    return term


def _radial_error(mesh):
    return float(np.sqrt(np.mean((np.linalg.norm(mesh.V - CENTER, axis=1) - RADIUS) ** 2)))


# ---------------------------------------------------------------------------------------------


def test_density_matches_slow_reference():
    rng = np.random.default_rng(0)
    s1 = rng.uniform(1e-3, 2e-3, 7)
    r = rng.uniform(0, 0.02, 7)
    for dim in (1, 3):
        model = ContaminatedGaussian(s1, 0.05, 0.1, dim)
        ref = []
        for ri, si in zip(r, s1):
            x = np.zeros(dim)
            x[0] = ri
            p1 = multivariate_normal(np.zeros(dim), si**2 * np.eye(dim)).pdf(x)
            p2 = multivariate_normal(np.zeros(dim), 0.05**2 * np.eye(dim)).pdf(x)
            ref.append((0.9 * p1, 0.1 * p2))
        ref = np.array(ref)
        assert np.allclose(model.energy(r), -np.log(ref.sum(axis=1)), rtol=1e-12, atol=1e-12)
        assert np.allclose(model.responsibilities(r), ref[:, 0] / ref.sum(axis=1), rtol=1e-10, atol=1e-15)
    # The paper's normalization (eq. 35) is the dim=1 density.
    m = ContaminatedGaussian(1e-3, 1e-2, 0.07)
    assert m.energy(np.array([2e-3]))[0] == pytest.approx(
        -np.log(0.93 * norm.pdf(2e-3, scale=1e-3) + 0.07 * norm.pdf(2e-3, scale=1e-2)), rel=1e-13)


def test_weights_limits_and_gaussian_special_case():
    m = ContaminatedGaussian(1e-3, 0.1, 0.05)
    w = m.responsibilities(np.array([0.0, 1e-3, 1.0]))
    assert w[0] > 0.99 and w[2] < 1e-100
    k = m.stiffness(np.array([0.0, 1.0]))
    assert k[0] == pytest.approx(w[0] / 1e-6 + (1 - w[0]) / 1e-2, rel=1e-12)
    assert k[1] == pytest.approx(1 / 0.1**2, rel=1e-12)
    # epsilon = 0 is the plain spring: w = 1, energy r^2 / 2 sigma^2 + log(sqrt(2 pi) sigma).
    g = ContaminatedGaussian(1e-3, epsilon=0.0)
    r = np.array([0.0, 5e-3, 0.3])
    assert np.all(g.responsibilities(r) == 1.0)
    assert np.allclose(g.energy(r), r**2 / 2e-6 + np.log(np.sqrt(2 * np.pi) * 1e-3), rtol=1e-13)
    assert g.sigma2 == pytest.approx(100 * 1e-3)


def test_majorizer_is_a_tangent_upper_bound():
    """E(r) <= 1/2 k(r0) r^2 + c(r0), equality and equal slope at r0: the EM step is MM."""
    m = ContaminatedGaussian(np.full(1, 1e-3), 5e-2, 0.2, 1)
    r = np.linspace(0, 0.2, 4001)
    for r0 in (0.0, 5e-4, 2e-3, 3.5e-3, 1e-2, 0.15):
        k, c = m.majorizer(np.array([r0]))
        bound = 0.5 * k * r**2 + c
        E = ContaminatedGaussian(1e-3, 5e-2, 0.2).energy(r)
        assert np.all(E <= bound + 1e-12 * np.abs(bound))
        assert (0.5 * k * r0**2 + c)[0] == pytest.approx(m.energy(np.array([r0]))[0], abs=1e-12)
        if r0 > 0:
            h = 1e-8
            slope = (m.energy(np.array([r0 + h])) - m.energy(np.array([r0 - h])))[0] / (2 * h)
            assert slope == pytest.approx(k[0] * r0, rel=1e-5)


def test_parameter_em_recovers_mixture_and_increases_likelihood():
    rng = np.random.default_rng(3)
    n = 40000
    out = rng.random(n) < 0.2
    sig = rng.uniform(0.5e-3, 1.5e-3, n)  # per-point nominal noise
    r = np.where(out, rng.uniform(0, 0.1, n), np.abs(rng.standard_normal(n)) * 1.3 * sig)
    est = estimate_parameters(r, sig)
    assert est.converged
    assert est.scale == pytest.approx(1.3, rel=0.03)
    # Outliers closer than a few sigma are indistinguishable from inliers: epsilon is a bit low.
    assert 0.18 < est.model.epsilon < 0.21
    assert est.model.sigma2 == pytest.approx(0.1 / np.sqrt(3), rel=0.05)  # RMS of U(0, 0.1)
    assert np.all(np.diff(est.log_likelihood) >= -1e-9 * abs(est.log_likelihood[-1]))
    # No sigma given: the MAD scale seeds the EM; same answer for the inlier width.
    est2 = estimate_parameters(np.abs(rng.standard_normal(n)) * 2e-3 * np.where(rng.random(n) < 0.1, 30, 1))
    assert est2.model.sigma1 == pytest.approx(2e-3, rel=0.03)
    assert est2.model.epsilon == pytest.approx(0.1, abs=0.01)
    # Clean data: epsilon goes to (near) its lower bound.
    est3 = estimate_parameters(np.abs(rng.standard_normal(n)) * 1e-3, 1e-3)
    assert est3.model.epsilon < 0.01 and est3.scale == pytest.approx(1.0, abs=0.02)
    fixed = estimate_parameters(r, sig, sigma2=0.2, fit_epsilon=False, epsilon=0.1)
    assert fixed.model.sigma2 == 0.2 and fixed.model.epsilon == 0.1
    auto = ContaminatedGaussian.auto(r, sig)
    assert np.allclose(auto.sigma1, est.model.sigma1)
    # the compiled EM sizes its record by max_iterations: a negative or non-integer count is refused
    assert len(estimate_parameters(r[:100], sig[:100], max_iterations=0).log_likelihood) == 1
    for bad in (-1, -2, 2.5, True, "3"):
        with pytest.raises(InputError, match="max_iterations"):
            estimate_parameters(r[:100], sig[:100], max_iterations=bad)
    with pytest.raises(InputError, match="tol"):
        estimate_parameters(r[:100], sig[:100], tol=-1.0)


def _reference_em(r, base, scale, eps, s2, dim, fit_scale, fit_epsilon, fit_s2, sb, eb, s2_lo, upper, iterations):
    """The EM of ``estimate_parameters`` as whole-array numpy steps (its form before it was compiled)."""
    def log_components(s1):
        lp = lambda s: -0.5 * r**2 / s**2 - dim * np.log(s) - 0.5 * dim * np.log(2 * np.pi)
        return lp(s1) + np.log1p(-eps), lp(s2) + np.log(eps)

    a, b = log_components(scale * base)
    ll = [np.logaddexp(a, b).sum()]
    for _ in range(iterations):
        w = 1.0 / (1.0 + np.exp(b - a))
        sw = w.sum()
        if fit_scale:
            scale = np.clip(np.sqrt(np.sum(w * r**2 / base**2) / (dim * sw)), *sb)
        if fit_epsilon:
            eps = np.clip(1.0 - sw / r.size, *eb)
        if fit_s2:
            lo = s2_lo(scale)
            s2 = np.clip(np.sqrt(np.sum((1.0 - w) * r**2) / (dim * (r.size - sw))), lo, max(lo, upper))
        a, b = log_components(scale * base)
        ll.append(np.logaddexp(a, b).sum())
    return scale, eps, s2, np.array(ll)


@pytest.mark.parametrize("dim,fit_scale,fit_epsilon,sigma2", [(1, True, True, None), (3, True, False, None),
                                                             (2, False, True, None), (1, True, True, 0.05)])
def test_compiled_em_equals_the_numpy_iteration(dim, fit_scale, fit_epsilon, sigma2):
    rng = np.random.default_rng(dim)
    n = 3000
    sig = rng.uniform(0.5e-3, 1.5e-3, n)
    chi = np.linalg.norm(rng.standard_normal((n, dim)), axis=1)  # residual lengths of dim components
    r = np.where(rng.random(n) < 0.15, rng.uniform(0, 0.02, n), chi * 1.2 * sig)
    est = estimate_parameters(r, sig, dim=dim, fit_scale=fit_scale, fit_epsilon=fit_epsilon, sigma2=sigma2,
                              epsilon=0.05)
    assert est.converged and est.iterations >= 3
    scale0 = float(np.clip(np.median(r / sig) / CHI_MEDIAN[dim], 1.0, 20.0)) if fit_scale else 1.0
    lo = lambda s: max(SIGMA2_MIN_FACTOR * s * np.median(sig), 2.0 * s * sig.max())
    s20 = sigma2 if sigma2 is not None else float(np.clip(np.sqrt(np.mean(r**2) / dim), lo(scale0), max(lo(scale0), r.max())))
    scale, eps, s2, ll = _reference_em(r, sig, scale0, 0.05, s20, dim, fit_scale, fit_epsilon, sigma2 is None,
                                       (1.0, 20.0), (1e-3, 0.5), lo, r.max(), est.iterations)
    assert est.scale == pytest.approx(scale, rel=1e-12)
    assert est.model.epsilon == pytest.approx(eps, rel=1e-12)
    assert est.model.sigma2 == pytest.approx(s2, rel=1e-12)
    np.testing.assert_allclose(est.log_likelihood, ll, rtol=1e-12)


def test_robust_terms_are_reweighted_springs_and_invariant():
    V, F = icosphere(2, RADIUS, CENTER)
    mesh = TriMesh(V, F)
    P, _ = _scan_sphere(600, 0.2, seed=1)
    model = ContaminatedGaussian(SIGMA, 0.03, 0.2)
    meas, st = robust_terms(mesh, P, model)
    ref = spring_terms(mesh, P, 1.0 / np.sqrt(st.stiffness))
    assert (abs(meas.H - ref.H)).max() == 0 and np.allclose(meas.Rinv, ref.Rinv) and np.allclose(meas.r, ref.r)
    assert meas.energy() + st.constant == pytest.approx(st.energy, rel=1e-12)
    assert robust_energy(mesh, P, model) == pytest.approx(st.energy, rel=1e-12)
    assert np.allclose(st.energies, model.energy(mesh.distances(P)))
    # Point-to-plane rows: the residual is the normal distance, same reweighting.
    pm, ps = robust_terms(mesh, P, model, kind="point-to-plane")
    att = mesh.closest_points(P)
    hn = np.abs(np.einsum("ij,ij->i", att.normals, P - att.points))
    assert np.allclose(ps.residuals, hn) and np.allclose(pm.Rinv, model.stiffness(hn))
    assert pm.m == len(P) and pm.energy() + ps.constant == pytest.approx(ps.energy, rel=1e-12)
    A, b = meas.normal_equations()
    # float32 input is computed in float64: identical to the rounded points given as float64,
    # and close to the unrounded answer (rounding moves points by ~3e-8 m << sigma).
    P32 = P.astype(np.float32)
    m32, s32 = robust_terms(mesh, P32, model)
    m64, s64 = robust_terms(mesh, P32.astype(np.float64), model)
    assert abs(m32.H - m64.H).max() == 0 and np.array_equal(m32.r, m64.r) and s32.energy == s64.energy
    A32, _ = m32.normal_equations()
    assert abs(A32 - A).max() <= 1e-4 * abs(A).max() and s32.energy == pytest.approx(st.energy, rel=1e-6)
    # A permutation of the points gives the same normal equations.
    perm = np.random.default_rng(0).permutation(len(P))
    m2, s2 = robust_terms(mesh, P[perm], model)
    A2, b2 = m2.normal_equations()
    assert abs(A2 - A).max() <= 1e-12 * abs(A).max()
    assert np.abs(b2 - b).max() <= 1e-12 * np.abs(b).max()
    assert s2.energy == pytest.approx(st.energy, rel=1e-12)
    assert np.allclose(s2.responsibilities, st.responsibilities[perm], rtol=1e-12, atol=0)


def test_em_steps_never_increase_the_true_energy():
    """Frozen model: every solve with the EM stiffnesses lowers prior + sum -log p(dist)."""
    P, _ = _scan_sphere(3000, 0.2, seed=4)
    model = ContaminatedGaussian(SIGMA, 0.03, 0.2)
    tmpl = _template(P, 3)

    def term(mesh, att, N, it):
        meas, st = robust_terms(mesh, P, model, att, N)
        # Majorization in the offsets: random steps never beat the bound.
        if it == 2:
            rng = np.random.default_rng(it)
            for scale in (1e-4, 1e-3):
                d = scale * rng.standard_normal(mesh.n_vertices)
                moved = mesh.with_vertices(mesh.V + d[:, None] * N)
                assert robust_energy(moved, P, model) <= meas.energy(d) + st.constant + 1e-9 * abs(st.energy)
        return meas, st.energy, st.stiffness

    _, E = _fit(P, tmpl, term, iterations=10, lam_iterations=1)
    assert np.all(np.diff(E) <= 1e-10 * np.abs(E[1:]))
    assert E[-1] < E[0]


def test_robust_fit_with_20_percent_gross_outliers():
    P, out = _scan_sphere(15000, 0.2, seed=1)
    assert out.mean() == pytest.approx(0.2, abs=1e-3)
    clean = P[~out]
    tmpl = _template(clean, 4)  # 2562 vertices, ~6 inliers per vertex
    e_clean = _radial_error(_fit(clean, tmpl, _gaussian_term(clean), 10, 3)[0])
    e_gauss = _radial_error(_fit(P, tmpl, _gaussian_term(P), 10, 3)[0])
    state = {}
    mesh, E = _fit(P, tmpl, _robust_term(P, 8, state), 14, 8)
    e_robust = _radial_error(mesh)
    assert e_clean < 1.5e-4  # well below the 0.5 mm noise
    assert e_robust <= 1.25 * e_clean
    assert e_gauss > 10 * e_clean  # the plain spring fit is visibly wrong (mm)
    # Frozen phase: monotone.
    # (to the float32 precision of the closest-point queries)
    assert np.all(np.diff(E[8:]) <= 1e-9 * np.abs(E[9:]))
    w = state["stats"].responsibilities
    assert np.mean(w[out] < 0.1) > 0.85  # outliers near the surface remain plausible
    assert np.median(w[~out]) > 0.98 and np.mean(w[~out] > 0.5) > 0.99
    assert state["model"].epsilon == pytest.approx(0.2, abs=0.03)


def test_range_and_incidence_sigma():
    P = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [3.0, 4.0, 0.0]])
    s = range_sigma(P, np.zeros(3), 1e-3, ref_range=1.0)
    assert np.allclose(s, [1e-3, 4e-3, 25e-3])
    assert np.allclose(range_sigma(P, np.zeros(3), 1e-3, ref_range=2.0, power=1.0), [0.5e-3, 1e-3, 2.5e-3])
    assert np.allclose(range_sigma(P, P + [0, 0, 1.0], 2e-3, power=0.0), 2e-3)
    n = np.array([[0, 0, 1.0], [0, 1.0, 1.0], [1.0, 0, 0]])
    v = np.array([[0, 0, -2.0], [0, 0, 1.0], [0, 1.0, 0]])
    assert np.allclose(incidence_sigma(n, v, 1e-3, max_factor=10), [1e-3, np.sqrt(2) * 1e-3, 1e-2])
    assert np.allclose(incidence_sigma(n, v, s, max_factor=10), s * [1, np.sqrt(2), 10])


def test_rejects_bad_input():
    with pytest.raises(InputError, match="sigma2"):
        ContaminatedGaussian(1e-3, 1e-4)
    with pytest.raises(InputError, match="epsilon"):
        ContaminatedGaussian(1e-3, epsilon=1.0)
    with pytest.raises(InputError, match="sigma1"):
        ContaminatedGaussian(-1.0)
    with pytest.raises(InputError, match="dim"):
        ContaminatedGaussian(1e-3, dim=4)
    m = ContaminatedGaussian(np.full(3, 1e-3))
    with pytest.raises(InputError, match="residuals"):
        m.energy(np.zeros(4))
    with pytest.raises(InputError, match="residuals"):
        estimate_parameters(np.array([1.0, np.nan, 2.0]))
    with pytest.raises(InputError, match="scale_bounds"):
        estimate_parameters(np.ones(5), 1.0, scale_bounds=(2.0, 1.0))
    with pytest.raises(InputError, match="origin"):
        range_sigma(np.ones((2, 3)), np.ones(2), 1e-3)
    with pytest.raises(InputError, match="origin"):
        range_sigma(np.ones((2, 3)), np.ones(3), 1e-3)
    with pytest.raises(InputError, match="max_factor"):
        incidence_sigma(np.ones((2, 3)), np.ones((2, 3)), 1e-3, max_factor=0.5)
    V, F = icosphere(1, 1.0)
    with pytest.raises(InputError, match="model"):
        robust_terms(TriMesh(V, F), np.zeros((3, 3)), 1e-3)
    with pytest.raises(InputError, match="kind"):
        robust_terms(TriMesh(V, F), np.zeros((3, 3)), m, kind="glue")


def test_chi_median_table_equals_the_chi_distribution_median():
    from scipy.special import gammaincinv
    from scipy.stats import chi

    from surfkf.robust import CHI_MEDIAN

    for dim, med in CHI_MEDIAN.items():
        assert med == pytest.approx(np.sqrt(2 * gammaincinv(dim / 2, 0.5)), rel=1e-14)
        assert chi(dim).cdf(med) == pytest.approx(0.5, abs=1e-13)
