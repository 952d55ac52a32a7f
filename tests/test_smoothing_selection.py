"""Data-driven smoothing length: Stein's unbiased risk estimate (surfkf.smoothing_selection)."""

import numpy as np
import pytest
import scipy.sparse as sp

from surfkf.errors import InputError
from surfkf.grid_energy import thin_plate_energy_grid
from surfkf.smoothing_selection import RATIO, rademacher, select_smoothing


def _curve_problem(n=400, noise=0.05, seed=0, stated=None, lam0=None):
    """A noisy smooth curve sampled on a periodic 1-D grid: thin-plate smoothing of ``y``.

    Returns the arguments of select_smoothing and the truth.  ``stated`` is the noise level the
    data term is built with (default: the true one).
    """
    rng = np.random.default_rng(seed)
    x = np.arange(n) / n
    truth = np.sin(2 * np.pi * x) + 0.5 * np.sin(6 * np.pi * x + 1.0)
    y = truth + noise * rng.standard_normal(n)
    stated = noise if stated is None else stated
    K = thin_plate_energy_grid((n,), spacing=1.0 / n, periodic=True)
    H = sp.identity(n, format="csr")
    Rinv = np.full(n, 1.0 / stated**2)
    A_d, b_d = sp.diags(Rinv).tocsr(), Rinv * y  # offsets from the zero curve: r = y
    lam0 = 1e-7 / stated**2 if lam0 is None else lam0
    # the residuals of the current estimate, the smoothing at lam0 (as in the fit)
    u0 = sp.linalg.spsolve((lam0 * K + A_d).tocsc(), b_d)
    return dict(A_p1=K, b_p1=np.zeros(n), A_d=A_d, b_d=b_d, H=H, Rinv=Rinv, lam0=lam0, order=2,
                residuals=np.abs(y - u0), sigma=np.full(n, stated)), truth, y


def _true_error(args, truth, factor):
    lam = args["lam0"] * factor**4
    A = (lam * args["A_p1"] + args["A_d"]).tocsc()
    u = sp.linalg.spsolve(A, args["b_d"])
    return float(np.sum((u - truth) ** 2))


def test_rademacher_is_plus_minus_one_and_balanced():
    Z = rademacher((1000, 16), np.random.default_rng(3))
    assert Z.shape == (1000, 16) and Z.dtype == np.float64
    assert set(np.unique(Z)) == {-1.0, 1.0}
    assert abs(Z.mean()) < 0.02


def test_sure_tracks_the_true_error_and_picks_the_oracle_length():
    # SURE is unbiased for the expected error up to a constant: its differences between lengths
    # follow the true error's, and its minimizer is the oracle's (or a neighbour) on the grid.
    args, truth, _ = _curve_problem()
    choice = select_smoothing(**args, max_steps=6)
    errors = np.array([_true_error(args, truth, f) for f in choice.factors])
    oracle = choice.factors[np.argmin(errors)]
    assert abs(np.log(choice.factor / oracle) / np.log(RATIO)) <= 1.0 + 1e-9
    # risk is in whitened units: error / sigma^2; compare the differences from the start
    i0 = int(np.argmin(np.abs(choice.factors - 1.0)))
    d_sure = choice.risk - choice.risk[i0]
    d_true = (errors - errors[i0]) / 0.05**2
    near = np.abs(np.log(choice.factors / choice.factor)) <= np.log(RATIO) * 2 + 1e-9
    assert np.allclose(d_sure[near], d_true[near], atol=0.25 * np.ptp(d_true[near]) + 5.0)
    # and the choice is a real improvement over a badly chosen start
    assert choice.factor > 1.0  # lam0 is far too weak for this noise
    assert _true_error(args, truth, choice.factor) < 0.6 * _true_error(args, truth, 1.0)


def test_too_strong_a_start_is_searched_downward():
    args, truth, _ = _curve_problem(lam0=1e-4 / 0.05**2)
    choice = select_smoothing(**args)
    assert choice.factor < 1.0 and choice.factors.min() < 1.0
    assert _true_error(args, truth, choice.factor) < _true_error(args, truth, 1.0)


def test_gamma_falls_with_the_length_and_is_bounded_by_the_unknowns():
    args, _, _ = _curve_problem()
    choice = select_smoothing(**args, max_steps=6)
    assert np.all(np.diff(choice.gamma) < 0)
    assert np.all((choice.gamma > 0) & (choice.gamma <= 400 * 1.2))


def test_a_misstated_noise_level_does_not_change_the_choice():
    # The penalty uses the noise scale estimated from the residuals, so stating sigma 3x too
    # large (a whitened noise variance of 1/9) gives the same length.
    right, _, _ = _curve_problem()
    wrong, _, _ = _curve_problem(stated=0.15, lam0=right["lam0"] * (0.05 / 0.15) ** 2)
    a = select_smoothing(**right, max_steps=6)
    b = select_smoothing(**wrong, max_steps=6)
    assert a.factor == pytest.approx(b.factor)
    assert b.noise_scale == pytest.approx(a.noise_scale / 3.0, rel=0.1)
    assert a.noise_scale == pytest.approx(1.0, rel=0.15)


def test_the_search_stays_on_the_grid_and_reports_every_length():
    args, _, _ = _curve_problem()
    choice = select_smoothing(**args, max_steps=2)
    assert choice.factor <= RATIO**2 + 1e-12
    assert choice.factors.max() <= RATIO**2 + 1e-12
    assert len(choice.factors) == len(choice.risk) == len(choice.gamma)
    only = select_smoothing(**args, max_steps=0)  # no search: the start
    assert only.factor == 1.0 and np.array_equal(only.factors, [1.0])


def test_lengths_that_cannot_be_factored_are_skipped_and_end_the_search(monkeypatch):
    import surfkf.sampling as sampling

    args, _, _ = _curve_problem()  # its best length is 4x the start (test above)
    real = sampling.LDLFactor
    calls = []

    def fake(A):  # stiffer than 1.41x the start's prior: "not positive definite"
        calls.append(1)
        if A.diagonal().max() > 1.5 * lam_limit:
            raise InputError("A: not positive definite")
        return real(A)

    lam_limit = float((args["lam0"] * RATIO**4 * args["A_p1"] + args["A_d"]).diagonal().max())
    monkeypatch.setattr(sampling, "LDLFactor", fake)
    choice = select_smoothing(**args, max_steps=6)
    assert choice.factor == pytest.approx(RATIO)  # the best of those that factored
    assert choice.factors.max() == pytest.approx(RATIO)
    assert len(calls) == 4  # 0 and 1, then 2 and 3 fail: no further lengths tried


def test_fixed_seed_reproduces_and_the_input_is_not_mutated():
    args, _, _ = _curve_problem()
    before = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in args.items()}
    a = select_smoothing(**args, rng=5)
    b = select_smoothing(**args, rng=5)
    assert np.array_equal(a.risk, b.risk) and a.factor == b.factor
    for k, v in before.items():
        if isinstance(v, np.ndarray):
            assert np.array_equal(args[k], v)


def test_an_unfactorable_start_keeps_the_length():
    n = 50
    A0 = sp.csr_matrix((n, n))  # no prior stiffness, no data: singular at every weight
    choice = select_smoothing(A0, np.zeros(n), A0, np.zeros(n), sp.csr_matrix((0, n)), np.zeros(0), 1.0, 2,
                              np.ones(3), np.ones(3))
    assert choice.factor == 1.0 and choice.lam == 1.0


@pytest.mark.parametrize("bad, match", [
    (dict(lam0=0.0), "lam0"),
    (dict(lam0=np.nan), "lam0"),
    (dict(order=3), "order"),
    (dict(b_d=np.zeros(3)), "inconsistent shapes"),
    (dict(Rinv=np.ones(5)), "inconsistent shapes"),
    (dict(Rinv=-np.ones(40)), "Rinv"),
    (dict(b_d=np.full(40, np.nan)), "finite forces"),
    (dict(sigma=np.ones(3)), "sigma"),
    (dict(max_steps=-1), "max_steps"),
    (dict(max_steps=2.5), "max_steps"),
    (dict(n_probes=0), "n_probes"),
])
def test_bad_arguments_are_rejected(bad, match):
    args, _, _ = _curve_problem(n=40)
    args.update(bad)
    with pytest.raises(InputError, match=match):
        select_smoothing(**args)
