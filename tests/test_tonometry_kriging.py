"""skcornea.tonometry.rom's kriging of residuals, in the ROM and in the multi-fidelity
discrepancy (issue 8, item 4).

Oracles: the kriging mean and the log marginal likelihood written out in numpy from
Rasmussen & Williams (2006), Eqs. (2.25), (2.30), (4.17), independently of scikit-learn,
which fits the hyperparameters; closed-form stand-ins whose residuals are smooth but not
polynomial.  No air puff is simulated here.
"""

import numpy as np
import pytest

from skcornea.tonometry.estimator import EstimatorOptions, build_estimator, load_estimator
from skcornea.tonometry.multifidelity import corrected_rom, fit_discrepancy
from skcornea.tonometry.rom import (KRIGING_JITTER, cross_validate_rom, encode, fit_kriging,
                                    fit_rom, log_unit_inputs, pod_basis)
from skcornea.tonometry.simset import SamplingRanges, latin_hypercube

T_MS = np.arange(140) / 4.33
R = SamplingRanges()


def _matern52(A, B, length_scales):
    """Matérn 5/2 with unit amplitude, R&W Eq. (4.17) with nu = 5/2."""
    d = np.sqrt((((A[:, None, :] - B[None, :, :]) / length_scales) ** 2).sum(axis=2))
    s = np.sqrt(5.0) * d
    return (1.0 + s + s ** 2 / 3.0) * np.exp(-s)


def _log_marginal_likelihood(X, y, amplitude, length_scales, noise):
    """R&W Eq. (2.30): -y^T K^-1 y / 2 - log|K| / 2 - n log(2 pi) / 2."""
    K = amplitude * _matern52(X, X, length_scales) + (noise + KRIGING_JITTER) * np.eye(len(X))
    L = np.linalg.cholesky(K)
    a = np.linalg.solve(L.T, np.linalg.solve(L, y))
    return -0.5 * y @ a - np.log(np.diag(L)).sum() - 0.5 * len(X) * np.log(2 * np.pi)


def test_kriging_mean_and_likelihood_against_closed_form():
    rng = np.random.default_rng(3)
    X, Xt = rng.uniform(size=(40, 3)), rng.uniform(size=(15, 3))

    def f(x):  # smooth, anisotropic (the third input does not matter), two components
        return np.column_stack([np.sin(3 * x[:, 0]) + x[:, 1] ** 2,
                                0.01 * np.cos(2 * x[:, 1] + x[:, 0])])

    k = fit_kriging(X, f(X))
    assert k.weights.shape == (2, 40) and k.length_scales.shape == (2, 3)
    for j in range(2):
        y = f(X)[:, j]
        sd = y.std()
        # the kriging mean, R&W Eq. (2.25), with the fitted hyperparameters (round-off of an
        # ill-conditioned K where the noise reaches its lower bound)
        K = (k.amplitudes[j] * _matern52(X, X, k.length_scales[j])
             + (k.noise[j] + KRIGING_JITTER) * np.eye(40))
        mean = sd * k.amplitudes[j] * _matern52(Xt, X, k.length_scales[j]) @ np.linalg.solve(
            K, y / sd)
        assert np.abs(k(Xt)[:, j] - mean).max() < 1e-6 * np.abs(y).max()
        # the hyperparameters maximise the likelihood: no step of 20 % in one of them raises it
        theta = (k.amplitudes[j], k.length_scales[j], k.noise[j])
        best = _log_marginal_likelihood(X, y / sd, *theta)
        for i in range(5):
            for step in (1.2, 1 / 1.2):
                a, ls, n = theta[0], theta[1].copy(), theta[2]
                if i == 0:
                    a = a * step
                elif i <= 3:
                    ls[i - 1] *= step
                else:
                    n = n * step
                if not (1e-3 <= a <= 1e3 and ls.min() >= 1e-2 and ls.max() <= 1e3
                        and 1e-8 <= n <= 1.0):  # outside fit_kriging's bounds
                    continue
                assert _log_marginal_likelihood(X, y / sd, a, ls, n) <= best + 1e-6
        # it predicts unseen points of this smooth function closely
        err = np.abs(k(Xt)[:, j] - f(Xt)[:, j]).max() / np.abs(y - y.mean()).max()
        print(f"component {j}: length scales {np.round(k.length_scales[j], 3)}, held-out"
              f" error {err:.1e} of the range")
        assert err < 0.02
    # the irrelevant third input gets the longest length scale
    assert np.argmax(k.length_scales[0]) == 2
    # a refit from the fitted hyperparameters finds the same optimum
    again = fit_kriging(X, f(X), start=k)
    assert np.allclose(again(Xt), k(Xt), rtol=1e-4, atol=1e-6 * np.abs(f(X)).max())


def _sequences(P, u1, u2):
    """exp(g(xi)) (cos th u1 + sin th u2) with g and th smooth, not polynomial."""
    xi = log_unit_inputs(P, R)
    g = -1 + np.sin(3 * xi[:, 0]) - xi[:, 3] + 0.3 * np.cos(2 * xi[:, 1] + xi[:, 4])
    th = 0.3 * np.sin(2 * xi[:, 0] - xi[:, 6])
    return np.exp(g)[:, None] * (np.cos(th)[:, None] * u1 + np.sin(th)[:, None] * u2)


def test_rom_kriging_beats_the_polynomial_on_a_non_polynomial_world():
    rng = np.random.default_rng(0)
    u1, u2 = np.linalg.qr(rng.normal(size=(140 * 9, 2)))[0].T
    P, Pt = latin_hypercube(120, R, 1), latin_hypercube(20, R, 2)
    S = _sequences(P, u1, u2)
    trend = fit_rom(P, S, np.zeros(9), 140, R, degree=1, ridge=1e-6)
    kriged = fit_rom(P, S, np.zeros(9), 140, R, degree=1, ridge=1e-6, kriging=True)
    e_trend = trend.relative_error(Pt, _sequences(Pt, u1, u2))[0]
    e_krig = kriged.relative_error(Pt, _sequences(Pt, u1, u2))[0]
    print(f"held-out relative error: degree 1 {np.median(e_trend):.2e}, degree 1 + kriging"
          f" {np.median(e_krig):.2e} (median)")
    assert np.median(e_krig) < 0.1 * np.median(e_trend)
    assert len(kriged.kriging) == 1 and trend.kriging == ()
    # the cross-validation sees the same ordering
    basis = pod_basis(S / np.linalg.norm(S, axis=1)[:, None], max_rank=12)
    cv_trend = cross_validate_rom(P, S, basis, 1, 1e-6, 4, 0, R)[1]
    cv_krig = cross_validate_rom(P, S, basis, 1, 1e-6, 4, 0, R, kriging=True)[1]
    assert np.median(cv_krig) < 0.2 * np.median(cv_trend)


def test_kriged_discrepancy_chains_saves_and_loads(tmp_path):
    """A fine "mesh" whose discrepancy is smooth but not affine: the estimator's ROM with
    kriging in the ROM and in the discrepancy equals the coarse ROM plus the discrepancy fitted
    separately, keeps both kriging terms through save/load, and is closer to unseen fine
    sequences than the affine discrepancy."""
    rng = np.random.default_rng(1)
    u1, u2 = np.linalg.qr(rng.normal(size=(140 * 9, 2)))[0].T

    def fine(P):
        xi = log_unit_inputs(P, R)
        return _sequences(P, u1, u2) * np.exp(0.05 * np.sin(3 * xi[:, 0] + 2 * xi[:, 3])
                                              )[:, None]

    P, Pp, Pt = latin_hypercube(100, R, 1), latin_hypercube(30, R, 2), latin_hypercube(15, R, 3)
    opts = EstimatorOptions(n_training=200, n_validation=50, n_members=1, epochs=1,
                            hidden=(4,), rom_degrees=(1,), rom_ridges=(1e-6,),
                            rom_kriging=(True,), discrepancy_degrees=(0,),
                            discrepancy_kriging=(True,), cv_folds=3, pairs_in_rom=False)
    pairs = (Pp, _sequences(Pp, u1, u2), fine(Pp))
    est = build_estimator(P, _sequences(P, u1, u2), np.zeros(9), T_MS, opts, pairs=pairs)
    assert est.info["rom_kriging"] and est.info["multi_fidelity"]["levels"][0][
        "discrepancy_kriging"]
    coarse = fit_rom(P, _sequences(P, u1, u2), np.zeros(9), 140, R, degree=1, ridge=1e-6,
                     basis=est.basis, kriging=True)
    disc = fit_discrepancy(Pp, encode(est.basis, pairs[1]), encode(est.basis, pairs[2]), R,
                           degree=0, ridge=1e-4, kriging=True)
    assert len(est.rom.kriging) == 2
    assert np.allclose(est.rom.representation(Pt), coarse.representation(Pt) + disc(Pt),
                       rtol=1e-10, atol=1e-12)
    assert np.allclose(corrected_rom(coarse, disc).representation(Pt),
                       est.rom.representation(Pt), rtol=1e-10, atol=1e-12)
    back = load_estimator(est.save(tmp_path / "k.npz"))
    assert np.array_equal(back.rom.representation(Pt), est.rom.representation(Pt))
    # against the true discrepancy of unseen designs, in z
    true = encode(est.basis, fine(Pt)) - encode(est.basis, _sequences(Pt, u1, u2))
    affine = fit_discrepancy(Pp, encode(est.basis, pairs[1]), encode(est.basis, pairs[2]), R,
                             degree=1, ridge=1e-4)
    e_krig = np.linalg.norm(disc(Pt) - true, axis=1) / np.linalg.norm(true, axis=1)
    e_aff = np.linalg.norm(affine(Pt) - true, axis=1) / np.linalg.norm(true, axis=1)
    print(f"unseen discrepancies: affine {np.median(e_aff):.2e}, constant + kriging"
          f" {np.median(e_krig):.2e} (median relative error in z)")
    assert np.median(e_krig) < 0.5 * np.median(e_aff)


def test_kriging_refuses_mismatched_input():
    with pytest.raises(ValueError, match="residuals have 19 rows, the inputs 20"):
        fit_kriging(np.zeros((20, 3)), np.zeros((19, 2)))
