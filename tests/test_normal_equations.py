"""H^T R^-1 H accumulated on a fixed pattern (surfkf.normal_equations) and its use by the filter."""

import numpy as np
import pytest
import scipy.sparse as sp

import surfkf.normal_equations as ne
from surfkf.errors import InputError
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


@pytest.mark.parametrize("method, k, rule", [("direct", None, "rowsum"), ("sa", 3, "diagonal"), ("sa", None, "rowsum")])
def test_filter_updates_on_the_pattern_equal_those_by_sparse_products(monkeypatch, method, k, rule):
    # the multigrid path also takes the lumped diagonal for its coarse levels; k columns share H
    F, K = _prior()
    n = K.shape[0]
    rng = np.random.default_rng(1)
    frames = [(_rows(F, n, 300, rng), rng.uniform(0.5, 2.0, 300), rng.normal(size=(300,) if k is None else (300, k)))
              for _ in range(3)]
    u0 = np.zeros(n) if k is None else np.zeros((n, k))

    def run():
        kf = InformationKalmanFilter(K, None, u0, S0=1e-3, information="diagonal", data_information=rule,
                                     method=method, rtol=1e-12)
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
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


def test_a_prior_missing_couplings_gets_them_added_once(monkeypatch):
    # a membrane on a regular grid has exact zeros on the diagonal edges (no stored entry), which
    # the triangles' rows couple: the first frame falls back and widens the pattern, the next
    # ones accumulate in place, with the values of the sparse products
    from surfkf.shapes import grid_patch

    V, F = grid_patch(9, 9, 1.0)
    K = membrane_energy(V, F).tocsr()
    n = K.shape[0]
    rng = np.random.default_rng(3)
    vals = rng.normal(size=3 * len(F))
    vals[::4] = 0.0  # stored zeros (clipped barycentric weights): a product drops their couplings
    every = sp.csr_matrix((vals, F.ravel(), np.arange(0, 3 * len(F) + 1, 3)), shape=(len(F), n))
    frames = [(H, rng.uniform(0.5, 2.0, H.shape[0]), rng.normal(size=H.shape[0]))
              for H in (every, _rows(F, n, 200, rng), _rows(F, n, 200, rng))]  # the first sees every triangle
    real, used = ne.information_on_pattern, []
    monkeypatch.setattr(ne, "information_on_pattern", lambda *a: used.append(real(*a) is not None) or real(*a))
    kf = InformationKalmanFilter(K, None, np.zeros(n), S0=1e-3, information="diagonal", method="direct")
    for H, ri, d in frames:
        kf.update(H, ri, d)
    assert used[0] is False and all(used[1:])
    monkeypatch.setattr(ne, "information_on_pattern", lambda *a: None)
    ref = InformationKalmanFilter(K, None, np.zeros(n), S0=1e-3, information="diagonal", method="direct")
    for H, ri, d in frames:
        ref.update(H, ri, d)
    np.testing.assert_allclose(kf.mean, ref.mean, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(kf.time_varying_information().diagonal(), ref.time_varying_information().diagonal(),
                               rtol=1e-12)


def test_bad_input_is_rejected_before_the_unchecked_loop():
    F, K = _prior()
    n = K.shape[0]
    H = _rows(F, n, 10, np.random.default_rng(2))
    with pytest.raises(InputError, match="rinv"):
        ne.information_on_pattern(H, np.ones(9), K)
    with pytest.raises(InputError, match="pattern"):
        ne.information_on_pattern(H, np.ones(10), K[:-1, :-1].tocsr())
    bad = H.copy()
    bad.indices[0] = n + 5  # past the last column: the loop would read outside the pattern
    with pytest.raises(InputError, match="column indices"):
        ne.information_on_pattern(bad, np.ones(10), K)
    torn = H.copy()
    torn.indptr[2] = torn.indptr[1] - 1  # a negative row length: would end the loop early
    with pytest.raises(InputError, match="row pointers"):
        ne.information_on_pattern(torn, np.ones(10), K)
    with pytest.raises(InputError, match="csr"):
        ne.information_on_pattern(H.tocoo(), np.ones(10), K)
    empty = sp.csr_matrix((0, n))
    np.testing.assert_array_equal(ne.information_on_pattern(empty, np.ones(0), K), np.zeros(K.nnz))
    # a row longer than MAX_ROW is a miss (the caller's products take it), not an allocation
    long = sp.csr_matrix(np.ones((1, n)))
    assert n > ne.MAX_ROW and ne.information_on_pattern(long, np.ones(1), K) is None


def test_a_diagonal_sparse_rinv_is_taken_as_its_weights(monkeypatch):
    F, K = _prior()
    n = K.shape[0]
    rng = np.random.default_rng(4)
    H, ri, d = _rows(F, n, 300, rng), rng.uniform(0.5, 2.0, 300), rng.normal(size=300)
    real, used = ne.information_on_pattern, []
    monkeypatch.setattr(ne, "information_on_pattern", lambda *a: used.append(real(*a) is not None) or real(*a))
    means = []
    for Rinv in (ri, sp.diags(ri).tocsr()):
        kf = InformationKalmanFilter(K, None, np.zeros(n), S0=1e-3, information="diagonal", method="direct")
        kf.update(H, Rinv, d)
        means.append(kf.mean)
    assert used == [True, True]
    np.testing.assert_array_equal(means[0], means[1])


def test_the_system_and_its_row_sums_in_one_pass_equal_the_sparse_sums():
    F, K = _prior()
    n = K.shape[0]
    rng = np.random.default_rng(3)
    Kd = (K + sp.identity(n, format="csr")).tocsr()
    Kd.sort_indices()
    pos = np.flatnonzero(Kd.indices == np.repeat(np.arange(n), np.diff(Kd.indptr)))
    H = _rows(F, n, 400, rng)
    W = ne.information_on_pattern(H, rng.uniform(0.5, 2.0, 400), Kd)
    s = rng.uniform(0.0, 1.0, n)
    A, rowsum = ne.system_on_pattern(Kd.data, Kd.indptr, pos, K.diagonal() + s, W)
    Wm = sp.csr_matrix((W, Kd.indices, Kd.indptr), shape=Kd.shape)
    np.testing.assert_allclose(sp.csr_matrix((A, Kd.indices, Kd.indptr), shape=Kd.shape).toarray(),
                               (K + sp.diags(s) + Wm).toarray(), rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(rowsum, np.asarray(abs(Wm).sum(axis=1)).ravel(), rtol=1e-14)
    with pytest.raises(InputError, match="values"):
        ne.system_on_pattern(Kd.data[:-1], Kd.indptr, pos, s, W)
    with pytest.raises(InputError, match="diag_pos"):
        ne.system_on_pattern(Kd.data, Kd.indptr, pos + Kd.nnz, s, W)



def _face_rows(F, n, m, rng):
    """``m`` rows on random triangles, consecutive rows often on the same one; with each row's face."""
    f = np.repeat(rng.integers(0, F.shape[0], (m + 3) // 4), 4)[:m]
    f[::7] = rng.integers(0, F.shape[0], f[::7].size)  # runs broken up, a face met again later
    vals = rng.normal(size=(m, 3))
    H = sp.csr_matrix((vals.ravel(), F[f].ravel(), np.arange(0, 3 * m + 1, 3)), shape=(m, n))
    return H, f


def test_values_through_element_positions_are_the_sparse_product():
    F, K = _prior()
    n = K.shape[0]
    rng = np.random.default_rng(5)
    H, f = _face_rows(F, n, 600, rng)
    rinv = rng.uniform(0.5, 2.0, H.shape[0])
    pos = ne.element_positions(F, K)
    assert pos.shape == (len(F), 9) and pos.min() >= 0
    W = ne.information_on_elements(H, rinv, f, F.astype(np.int64), pos, K.nnz)
    got = sp.csr_matrix((W, K.indices, K.indptr), shape=K.shape).toarray()
    np.testing.assert_allclose(got, (H.T @ sp.diags(rinv) @ H).toarray(), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(W, ne.information_on_pattern(H, rinv, K), rtol=1e-13, atol=1e-13)


def test_rows_off_their_element_are_reported_and_bad_input_rejected():
    F, K = _prior()
    n = K.shape[0]
    rng = np.random.default_rng(6)
    H, f = _face_rows(F, n, 50, rng)
    E, pos, ri = F.astype(np.int64), ne.element_positions(F, K), np.ones(50)
    swapped = H.copy()
    swapped.indices[[3, 4]] = swapped.indices[[4, 3]]  # row 1's corners in another order
    assert ne.information_on_elements(swapped, ri, f, E, pos, K.nnz) is None
    wrong = f.copy()
    wrong[10] = (wrong[10] + 1) % len(F)
    assert ne.information_on_elements(H, ri, wrong, E, pos, K.nnz) is None
    short = H.copy()
    short.data[0] = 0.0
    short.eliminate_zeros()  # row 0 with 2 entries
    assert ne.information_on_elements(short, ri, f, E, pos, K.nnz) is None
    with pytest.raises(InputError, match="element"):
        ne.information_on_elements(H, ri, f[:-1], E, pos, K.nnz)
    with pytest.raises(InputError, match="element"):
        ne.information_on_elements(H, ri, f + len(F), E, pos, K.nnz)
    with pytest.raises(InputError, match="positions"):
        ne.information_on_elements(H, ri, f, E, pos[:, :4], K.nnz)
    with pytest.raises(InputError, match="E"):
        ne.element_positions(F + n, K)
    # a coupling the pattern lacks is -1, not a neighbour's position
    far = int(np.flatnonzero(K[0].toarray().ravel() == 0)[0])
    p = ne.element_positions(np.array([[0, far]]), K)[0]  # (0, 0), (0, far), (far, 0), (far, far)
    assert p[1] == p[2] == -1 and K.indices[p[0]] == 0 and K.indices[p[3]] == far
    assert p[0] in range(K.indptr[0], K.indptr[1]) and p[3] in range(K.indptr[far], K.indptr[far + 1])


@pytest.mark.parametrize("grid", [False, True])
def test_filter_updates_naming_their_elements_equal_those_without(monkeypatch, grid):
    # on a regular grid the membrane lacks the diagonal edges: the elements widen the pattern once
    from surfkf.shapes import grid_patch

    V, F = grid_patch(9, 9, 1.0) if grid else icosphere(2)
    K = membrane_energy(V, F).tocsr()
    K.sort_indices()
    n = K.shape[0]
    rng = np.random.default_rng(7)
    frames = [(*_face_rows(F, n, 300, rng), rng.uniform(0.5, 2.0, 300), rng.normal(size=300)) for _ in range(3)]
    real, used = ne._information_on_elements, []
    monkeypatch.setattr(ne, "_information_on_elements", lambda *a: used.append(real(*a) is not None) or real(*a))
    out = []
    for named in (True, False):
        kf = InformationKalmanFilter(K, None, np.zeros(n), S0=1e-3, information="diagonal", method="direct",
                                     elements=F if named else None)
        for H, f, ri, d in frames:
            kf.update(H, ri, d, element=f if named else None)
        out.append((kf.mean, kf.time_varying_information().diagonal()))
    assert used == [True] * 3  # every named frame took the element path, none of the others
    for a, b in zip(*out):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
    with pytest.raises(InputError, match="elements"):
        InformationKalmanFilter(K, None, np.zeros(n), elements=F + n)
    with pytest.raises(InputError, match="elements"):
        InformationKalmanFilter(K, None, np.zeros(n), elements=F.astype(float))


def test_element_positions_found_beforehand_are_checked_and_used(monkeypatch):
    from surfkf.kalman import prior_pattern

    F, K = _prior()
    n = K.shape[0]
    rng = np.random.default_rng(8)
    H, f = _face_rows(F, n, 300, rng)
    ri, d = rng.uniform(0.5, 2.0, 300), rng.normal(size=300)
    good = ne.element_positions(F, prior_pattern(2.0 * K))  # another scale, the same pattern
    assert ne.positions_fit(good, F, prior_pattern(K))
    off = good.copy()
    off[5, 4] += 1  # a neighbour's position in the same row
    assert not ne.positions_fit(off, F, prior_pattern(K)) and not ne.positions_fit(good[:, :4], F, prior_pattern(K))
    found = []
    real = ne.element_positions
    monkeypatch.setattr(ne, "element_positions", lambda *a: found.append(1) or real(*a))
    means = []
    for pos in (good, np.roll(good, 1, axis=0), None):  # right, wrong (found again), absent
        kf = InformationKalmanFilter(K, None, np.zeros(n), S0=1e-3, information="diagonal", method="direct",
                                     elements=F, element_positions=pos)
        kf.update(H, ri, d, element=f)
        means.append(kf.mean)
    assert found == [1, 1]  # only the wrong and the absent table were searched for
    np.testing.assert_array_equal(means[0], means[1])
    np.testing.assert_array_equal(means[0], means[2])
    with pytest.raises(InputError, match="element_positions"):
        InformationKalmanFilter(K, None, np.zeros(n), elements=F, element_positions=good[:, :4])
    with pytest.raises(InputError, match="without elements"):
        InformationKalmanFilter(K, None, np.zeros(n), element_positions=good)


def test_int64_indices_take_the_compiled_paths_too():
    F, K = _prior()
    n = K.shape[0]
    rng = np.random.default_rng(9)
    H, f = _face_rows(F, n, 200, rng)
    ri = rng.uniform(0.5, 2.0, 200)
    H64 = H.copy()
    H64.indices, H64.indptr = H.indices.astype(np.int64), H.indptr.astype(np.int64)  # scipy would narrow them
    assert H64.indices.dtype == H64.indptr.dtype == np.int64
    ref = ne.information_on_pattern(H, ri, K)
    np.testing.assert_allclose(ne.information_on_pattern(H64, ri, K), ref, rtol=1e-14, atol=1e-14)
    pos = ne.element_positions(F, K)
    np.testing.assert_allclose(ne.information_on_elements(H64, ri, f, F, pos, K.nnz), ref, rtol=1e-13, atol=1e-13)


def test_element_rows_checked_before_the_unchecked_loop():
    F, K = _prior()
    n = K.shape[0]
    rng = np.random.default_rng(10)
    H, f = _face_rows(F, n, 30, rng)
    ri, pos = np.ones(30), ne.element_positions(F, K)
    for bad in (np.where(np.arange(pos.size).reshape(pos.shape) == 4, -1, pos), pos + K.nnz):
        with pytest.raises(InputError, match="positions"):
            ne.information_on_elements(H, ri, f, F, bad, K.nnz)
    torn = H.copy()
    torn.indptr[-1] = torn.indptr[-2]  # the last row empty: the rows end before 3 m
    assert ne.information_on_elements(torn, ri, f, F, pos, K.nnz) is None
    few = sp.csr_matrix((H.data[:6], H.indices[:6], np.r_[0, 3, np.full(29, 6)]), shape=H.shape)
    assert ne.information_on_elements(few, ri, f, F, pos, K.nnz) is None  # 6 stored entries for 30 rows
    np.testing.assert_array_equal(ne.information_on_elements(sp.csr_matrix((0, n)), np.ones(0), np.zeros(0, int), F,
                                                             pos, K.nnz), np.zeros(K.nnz))
    with pytest.raises(InputError, match="E"):
        ne.element_positions(F.astype(float), K)


def test_elements_too_many_for_the_pattern_leave_the_frames_own_widening_alone():
    # K_s = a diagonal: all triangles at once would more than double the pattern, one frame's do not
    V, F = icosphere(3)
    n = len(V)
    K = 1e-3 * sp.identity(n, format="csr")
    rng = np.random.default_rng(11)
    seen = rng.choice(len(F), 20, replace=False)
    H = sp.csr_matrix((rng.normal(size=60), F[seen].ravel(), np.arange(0, 61, 3)), shape=(20, n))
    kf = InformationKalmanFilter(K, None, np.zeros(n), S0=1e-3, information="diagonal", method="direct", elements=F)
    kf.update(H, np.ones(20), rng.normal(size=20), element=seen)
    assert kf._positions_of_elements() is None  # the element path is off for this pattern
    assert not kf._Kd_fixed and kf._prior_pattern().nnz > n  # the frame's own couplings were added


def test_lumped_information_equals_the_lumps_of_the_product():
    F, K = _prior()
    n = K.shape[0]
    rng = np.random.default_rng(7)
    H = _rows(F, n, 700, rng)
    rinv = rng.uniform(0.5, 2.0, 700)
    W = (H.T @ sp.diags(rinv) @ H).tocsr()
    Ha = abs(H)
    np.testing.assert_allclose(ne.lumped_information(H, rinv, "diagonal"), W.diagonal(), rtol=1e-13)
    # rowsum: of |H|^T R |H|, which is |W|'s when each row's entries share a sign
    np.testing.assert_allclose(ne.lumped_information(H, rinv, "rowsum"),
                               np.asarray((Ha.T @ sp.diags(rinv) @ Ha).sum(axis=1)).ravel(), rtol=1e-13)
    Hp = abs(H).tocsr()
    np.testing.assert_allclose(ne.lumped_information(Hp, rinv), np.asarray(abs(Hp.T @ sp.diags(rinv) @ Hp).sum(axis=1)).ravel(),
                               rtol=1e-13)
    assert not ne.lumped_information(H[:0], rinv[:0]).any()
    with pytest.raises(InputError, match="rule"):
        ne.lumped_information(H, rinv, "trace")
    with pytest.raises(InputError, match="rinv"):
        ne.lumped_information(H, rinv[:-1])
    with pytest.raises(InputError, match="csr"):
        ne.lumped_information(H.tocsc(), rinv)
    bad = H.copy()
    bad.indices[5] = n  # a column past the last node: the loop would write out of bounds
    with pytest.raises(InputError, match="malformed"):
        ne.lumped_information(bad, rinv)
    torn = H.copy()
    torn.indptr[3] = torn.indptr[4] + 1  # a row pointer going back
    with pytest.raises(InputError, match="malformed"):
        ne.lumped_information(torn, rinv)
