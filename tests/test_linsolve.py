"""The direct solver: PARDISO through ctypes, analysis reuse, modes, settings, bad input."""

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from skcornea.linsolve import (MKL_DEFAULTS, DirectSolver, LinearSolverError, PardisoSettings,
                               _pardiso_available, pardiso_settings)

needs_pardiso = pytest.mark.skipif(not _pardiso_available(), reason="MKL PARDISO not found")


def laplacian_3d(n):
    """7-point Laplacian on an n^3 grid (SPD), CSR."""
    d = sp.diags([-1.0, 2.0, -1.0], [-1, 0, 1], shape=(n, n))
    eye = sp.identity(n)
    return (sp.kron(sp.kron(d, eye), eye) + sp.kron(sp.kron(eye, d), eye)
            + sp.kron(sp.kron(eye, eye), d)).tocsr()


def spd(n=12, seed=0):
    """An SPD matrix with random values on the Laplacian's pattern (diagonally dominant)."""
    A = laplacian_3d(n)
    rng = np.random.default_rng(seed)
    off = sp.triu(A, 1).tocsr()
    off.data *= rng.uniform(0.5, 1.5, off.nnz)
    S = off + off.T
    diag = np.asarray(abs(S).sum(axis=1)).ravel() + rng.uniform(0.1, 1.0, A.shape[0])
    return (S + sp.diags(diag)).tocsr()


def rel_residual(A, x, b):
    return np.linalg.norm(A @ x - b) / np.linalg.norm(b)


@needs_pardiso
def test_spd_and_unsymmetric_modes_solve_to_round_off():
    A = spd()
    n = A.shape[0]
    b = np.random.default_rng(1).standard_normal(n)
    s = DirectSolver("pardiso")
    s.factorize(A, symmetric=True)
    x = s.solve(b)
    assert s.stats["mtype"] == 2
    r_spd = rel_residual(A, x, b)
    # unsymmetric: the SPD matrix plus a skew part
    skew = sp.triu(A, 1) * 0.3
    N = (A + skew - skew.T).tocsr()
    s.factorize(N, symmetric=False)
    xn = s.solve(b)
    assert s.stats["mtype"] == 11
    r_uns = rel_residual(N, xn, b)
    ref = spla.spsolve(N.tocsc(), b)
    print(f"\nrelative residual: SPD mode {r_spd:.1e}, unsymmetric mode {r_uns:.1e};"
          f" |x - SuperLU| / |x| = {np.linalg.norm(xn - ref) / np.linalg.norm(ref):.1e}")
    assert r_spd < 1e-10 and r_uns < 1e-10
    assert np.linalg.norm(xn - ref) < 1e-10 * np.linalg.norm(ref)
    # several right-hand sides in one call, shape kept
    B = np.random.default_rng(2).standard_normal((n, 3))
    X = s.solve(B)
    assert X.shape == (n, 3)
    assert np.linalg.norm(N @ X - B) < 1e-10 * np.linalg.norm(B)
    s.release()


@needs_pardiso
def test_analysis_reused_only_while_the_pattern_is_identical():
    A = spd(seed=3)
    n = A.shape[0]
    b = np.ones(n)
    s = DirectSolver("pardiso")
    s.factorize(A, symmetric=True)
    # same pattern, other values: no new analysis, and the answer is that of the new matrix
    A2 = A.copy()
    A2.data = A2.data * np.random.default_rng(4).uniform(1.0, 2.0, A2.nnz)
    A2 = ((A2 + A2.T) * 0.5).tocsr()
    A2 = (A2 + sp.diags(np.asarray(abs(A2).sum(axis=1)).ravel())).tocsr()
    assert np.array_equal(A2.indices, A.indices) and np.array_equal(A2.indptr, A.indptr)
    s.factorize(A2, symmetric=True)
    x2 = s.solve(b)
    assert s.counts["analysis"] == 1 and s.counts["factorization"] == 2
    assert rel_residual(A2, x2, b) < 1e-10
    assert rel_residual(A, x2, b) > 1e-3  # not the old factor
    # a changed pattern (one more coupling, far off the diagonal): a new analysis
    C = A2.tolil()
    C[0, n - 1] = C[n - 1, 0] = -0.5
    C[0, 0] += 1.0
    C[n - 1, n - 1] += 1.0
    C = C.tocsr()
    s.factorize(C, symmetric=True)
    xc = s.solve(b)
    assert s.counts["analysis"] == 2
    assert rel_residual(C, xc, b) < 1e-10
    # back to the first pattern: analysed again (only the last pattern of a mode is kept)
    s.factorize(A, symmetric=True)
    assert s.counts["analysis"] == 3
    assert rel_residual(A, s.solve(b), b) < 1e-10
    s.release()


@needs_pardiso
def test_not_positive_definite_falls_back_and_keeps_both_analyses():
    A = spd(n=8, seed=5)
    n = A.shape[0]
    b = np.random.default_rng(6).standard_normal(n)
    indefinite = (A - sp.diags(np.full(n, 1.5 * abs(A).sum(axis=1).max()))).tocsr()
    s = DirectSolver("pardiso")
    s.factorize(indefinite, symmetric=True)
    assert s.stats["mtype"] == 11
    assert rel_residual(indefinite, s.solve(b), b) < 1e-10
    assert s.counts["analysis"] == 2  # the SPD try and the unsymmetric mode
    # the next positive definite matrix of the same pattern reuses the SPD analysis
    s.factorize(A, symmetric=True)
    assert s.stats["mtype"] == 2 and s.counts["analysis"] == 2
    assert rel_residual(A, s.solve(b), b) < 1e-10
    # and the unsymmetric mode's analysis is still there
    s.factorize(indefinite, symmetric=False)
    assert s.counts["analysis"] == 2
    assert rel_residual(indefinite, s.solve(b), b) < 1e-10
    s.release()


@needs_pardiso
def test_iterative_refinement_setting():
    """The default does no refinement in SPD mode; MKL's defaults refine at every solve."""
    A = spd(seed=7)
    b = np.random.default_rng(8).standard_normal(A.shape[0])
    done = {}
    for name, settings in (("default", PardisoSettings()), ("mkl", MKL_DEFAULTS)):
        s = DirectSolver("pardiso", settings=settings)
        s.factorize(A, symmetric=True)
        x = s.solve(b)
        done[name] = s.stats["refinement_steps_done"]
        assert rel_residual(A, x, b) < 1e-10
        s.release()
    print(f"\nrefinement steps done: {done}")
    assert done["default"] == 0 and done["mkl"] >= 1


@needs_pardiso
def test_settings_context_and_orderings_give_the_same_answer():
    A = spd(seed=9)
    b = np.ones(A.shape[0])
    xs = []
    for ordering in ("nested-dissection", "minimum-degree"):
        with pardiso_settings(PardisoSettings(ordering=ordering)):
            s = DirectSolver("pardiso")
        assert s.settings.ordering == ordering
        s.factorize(A, symmetric=True)
        xs.append(s.solve(b))
        s.release()
    assert DirectSolver("pardiso").settings == PardisoSettings()  # reset after the block
    assert np.linalg.norm(xs[0] - xs[1]) < 1e-10 * np.linalg.norm(xs[0])


@needs_pardiso
def test_unsorted_indices_are_accepted():
    A = spd(n=6, seed=10)
    b = np.arange(A.shape[0], dtype=float) + 1.0
    # reverse the column order inside every row
    rows = [slice(A.indptr[i], A.indptr[i + 1]) for i in range(A.shape[0])]
    indices = np.concatenate([A.indices[r][::-1] for r in rows])
    data = np.concatenate([A.data[r][::-1] for r in rows])
    U = sp.csr_matrix((data, indices, A.indptr.copy()), shape=A.shape)
    assert not U.has_sorted_indices
    s = DirectSolver("pardiso")
    s.factorize(U, symmetric=False)
    assert rel_residual(A, s.solve(b), b) < 1e-10


def test_scipy_backend_and_solver_errors():
    A = spd(n=6, seed=11)
    b = np.ones(A.shape[0])
    s = DirectSolver("scipy")
    with pytest.raises(LinearSolverError, match="before a successful factorize"):
        s.solve(b)
    s.factorize(A)
    assert rel_residual(A, s.solve(b), b) < 1e-10


@needs_pardiso
def test_pardiso_bad_input_is_a_clear_error():
    s = DirectSolver("pardiso")
    with pytest.raises(LinearSolverError, match="before a successful factorize"):
        s.solve(np.ones(3))
    A = sp.csr_matrix(np.diag([1.0, 0.0, 2.0]))  # row 1 stores nothing
    A.eliminate_zeros()
    with pytest.raises(LinearSolverError, match="row 1 of the matrix is empty"):
        s.factorize(A, symmetric=False)
    # singular but structurally complete: the unsymmetric mode perturbs the zero pivot instead
    # of failing (the model's rigid-body check is the guard); it reports the perturbation
    Z = sp.csr_matrix(np.array([[1.0, 1.0], [1.0, 1.0]]))
    s.factorize(Z, symmetric=False)
    assert s.stats["perturbed_pivots"] >= 1


@needs_pardiso
def test_mixed_precision_refines_to_its_tolerance():
    A = spd(seed=12)
    n = A.shape[0]
    skew = sp.triu(A, 1) * 0.3
    N = (A + skew - skew.T).tocsr()
    B = np.random.default_rng(13).standard_normal((n, 2))
    settings = PardisoSettings(precision="mixed", mixed_rtol=1e-12)
    for M, sym in ((A, True), (N, False)):
        s = DirectSolver("pardiso", settings=settings)
        s.factorize(M, symmetric=sym)
        x = s.solve(B[:, 0])
        X = s.solve(B)
        st = s.stats
        print(f"\nmixed precision, mtype {st['mtype']}: {st['mixed_refinement_steps']} steps,"
              f" relative residual {rel_residual(M, x, B[:, 0]):.1e}")
        assert st["precision"] == "mixed" and st["mtype"] == (2 if sym else 11)
        assert 2 <= st["mixed_refinement_steps"] < 10  # a single-precision factor needs steps
        assert rel_residual(M, x, B[:, 0]) <= 1e-12
        assert np.all(np.linalg.norm(M @ X - B, axis=0) <= 1e-12 * np.linalg.norm(B, axis=0))
        s.release()


@needs_pardiso
def test_mixed_precision_falls_back_to_double_when_ill_conditioned(caplog):
    """cond(A) = 1e9: single precision cannot refine; the solver factorises in float64."""
    n = 40
    rng = np.random.default_rng(14)
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    A = sp.csr_matrix((Q * np.logspace(0, -9, n)) @ Q.T)
    A = ((A + A.T) * 0.5).tocsr()
    b = rng.standard_normal(n)
    s = DirectSolver("pardiso", settings=PardisoSettings(precision="mixed"))
    s.factorize(A, symmetric=True)
    with caplog.at_level("WARNING", logger="skcornea.linsolve"):
        x = s.solve(b)
    assert "double precision from now on" in caplog.text
    assert s.stats["precision"] == "double" and s.settings.precision == "double"
    assert rel_residual(A, x, b) < 1e-6
    s.factorize(A, symmetric=True)  # the next factorisation stays in double precision
    assert s.stats["precision"] == "double"


def test_settings_validation():
    with pytest.raises(ValueError, match="ordering = 'amd'"):
        PardisoSettings(ordering="amd")
    with pytest.raises(ValueError, match=r"refinement_steps = -1: must be an integer in \[0, 100\]"):
        PardisoSettings(refinement_steps=-1)
    with pytest.raises(ValueError, match="precision = 'half'"):
        PardisoSettings(precision="half")
    with pytest.raises(ValueError, match=r"mixed_rtol = 0.0: must be in \(0, 1\)"):
        PardisoSettings(mixed_rtol=0.0)
    with pytest.raises(TypeError, match="settings must be a PardisoSettings"):
        DirectSolver("scipy", settings={"ordering": "metis"})
    with pytest.raises(TypeError, match="settings must be a PardisoSettings"):
        with pardiso_settings("fast"):
            pass
    with pytest.raises(ValueError, match="backend = 'mumps'"):
        DirectSolver("mumps")
