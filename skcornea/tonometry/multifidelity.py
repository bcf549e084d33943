r"""Multi-fidelity ROM: a cheap coarse-mesh ROM corrected by a few paired fine-mesh runs.

The ROM of :mod:`~skcornea.tonometry.rom` is fitted to many air puffs on a coarse mesh; its
representation :math:`z = (\ln\|s\|, c)` of a sequence differs from that of the same eye on a
finer mesh by the coarse mesh's discretisation error.  Following the additive discrepancy
model of Kennedy & O'Hagan (Biometrika 87, 2000, 1-13; here with their scale factor
:math:`\rho = 1`),

.. math::

    z_f(p) = z_c(p) + \delta(p), \qquad
    \hat\delta(p) = W_\delta^T \phi_q(\xi(p)) \; [+\ \kappa_\delta(\xi(p))],

with :math:`z_c, z_f` the encodings (:func:`~skcornea.tonometry.rom.encode`, one basis for
both) of the coarse and fine simulations of the same sampled variables p, :math:`\phi_q` the
monomials of total degree q <= 1 of the ROM's inputs :math:`\xi(p)`
(:func:`~skcornea.tonometry.rom.log_unit_inputs`) and :math:`W_\delta` a ridge regression
(:func:`~skcornea.tonometry.rom.ridge_regression`) on the pairs' differences
:math:`z_f - z_c` [choice: few pairs (tens) against 8 coefficients per component at degree 1;
the degree and the penalty are chosen by leave-one-out cross-validation over the pairs,
:func:`select_discrepancy`], optionally plus :math:`\kappa_\delta`, the kriging of the
polynomial's residuals over the pairs (:func:`~skcornea.tonometry.rom.fit_kriging`; whether
to add it is one more leave-one-out choice) [on the shipped estimator's 44 pairs of the first
level, leave-one-out mean relative sequence error 0.94 % for the affine discrepancy, 0.43 %
for a constant one with kriging; 0.33 % and 0.30 % on the second level].  The corrected ROM
(:func:`corrected_rom`) predicts

.. math::

    \hat z_f(p) = \hat z_c(p) + \hat\delta(p) = (W_c + W_\delta)^T \phi(\xi(p))
    + \kappa_c(\xi(p)) \; [+\ \kappa_\delta(\xi(p))],

the coarse ROM's weights plus the discrepancy's, padded with zeros to the coarse degree (the
monomials of degree <= q come first in :func:`~skcornea.tonometry.rom.polynomial_features`),
and the kriging terms of both (:attr:`~skcornea.tonometry.rom.SequenceROM.kriging`).
Its error on a fine simulation is that of the coarse ROM plus that of :math:`\hat\delta`;
:func:`~skcornea.tonometry.estimator.build_estimator` adds the two cross-validated errors in
quadrature as the noise of the ROM-generated training set.

Levels chain: with pairs between meshes :math:`m_0 \to m_1` and :math:`m_1 \to m_2`,
:func:`~skcornea.tonometry.estimator.build_estimator` applies :func:`corrected_rom` once per
level, :math:`\hat z_{m_2} = \hat z_{m_0} + \hat\delta_{01} + \hat\delta_{12}` (the recursive
form of the model, Le Gratiet & Garnier, Int J Uncertain Quantif 4, 2014, 365-386, with unit
scale factors), each discrepancy selected on its own level's pairs.

The basis must represent the fine sequences as well as the coarse ones: the fine shapes have a
part outside the POD modes of the coarse set alone (projection error ~1 % against ~0.1 %), so
:func:`~skcornea.tonometry.estimator.build_estimator` takes the POD of the coarse training
sequences and the fine pair sequences together (``EstimatorOptions.pairs_in_basis``).
"""

from dataclasses import dataclass, replace
from itertools import product

import numpy as np

from skcornea.tonometry.rom import (Kriging, SequenceROM, decode, encode, fit_kriging,
                                    log_unit_inputs, polynomial_features, ridge_regression)

__all__ = ["Discrepancy", "fit_discrepancy", "loo_discrepancy_residuals", "select_discrepancy",
           "corrected_rom"]


@dataclass(frozen=True)
class Discrepancy:
    """Additive correction of the representation z from the coarse to the fine mesh.

    Attributes
    ----------
    ranges : skcornea.tonometry.simset.SamplingRanges
        Of the inputs xi.
    degree : int
        Total degree q of the polynomial (0: a constant shift; 1: affine in xi).
    ridge : float
        Ridge penalty per sample of the non-constant terms.
    weights : ndarray (n_features(q), 1 + rank)
    kriging : Kriging, optional
        Kriging of the polynomial's residuals over the pairs (module docstring); None: the
        polynomial alone.
    """

    ranges: object
    degree: int
    ridge: float
    weights: np.ndarray
    kriging: Kriging = None

    def __call__(self, parameters):
        """The predicted z_f - z_c (m, 1 + rank) at the sampled variables (m, 7)."""
        xi = log_unit_inputs(parameters, self.ranges)
        d = polynomial_features(xi, self.degree) @ self.weights
        return d if self.kriging is None else d + self.kriging(xi)


def _check_pairs(parameters, z_coarse, z_fine):
    P = np.atleast_2d(np.asarray(parameters, dtype=float))
    zc = np.atleast_2d(np.asarray(z_coarse, dtype=float))
    zf = np.atleast_2d(np.asarray(z_fine, dtype=float))
    if not (len(P) == len(zc) == len(zf)) or zc.shape != zf.shape:
        raise ValueError(f"pairs: {len(P)} parameter rows, coarse z {zc.shape}, fine z"
                         f" {zf.shape}; need one coarse and one fine z per row")
    return P, zc, zf


def fit_discrepancy(parameters, z_coarse, z_fine, ranges, degree=1, ridge=1e-2, kriging=False,
                    kriging_start=None):
    """Fit :class:`Discrepancy` to paired encodings (module docstring).

    Parameters
    ----------
    parameters : array_like (m, 7)
        Sampled variables of the pairs.
    z_coarse, z_fine : array_like (m, 1 + rank)
        Encodings of the coarse and fine simulations in one basis.
    ranges : SamplingRanges
    degree : int
        0 or 1.
    ridge : float
        >= 0.
    kriging : bool
        Add the kriging of the polynomial's residuals
        (:func:`~skcornea.tonometry.rom.fit_kriging`).
    kriging_start : Kriging, optional
        Start of its hyperparameter optimisation.
    """
    P, zc, zf = _check_pairs(parameters, z_coarse, z_fine)
    if int(degree) not in (0, 1):
        raise ValueError(f"discrepancy degree = {degree!r}: allowed 0 or 1")
    xi = log_unit_inputs(P, ranges)
    Phi = polynomial_features(xi, int(degree))
    if len(P) < Phi.shape[1]:
        raise ValueError(f"{len(P)} pairs for {Phi.shape[1]} coefficients per component at"
                         f" degree {degree}: need at least as many pairs")
    W = ridge_regression(Phi, zf - zc, ridge)
    return Discrepancy(ranges=ranges, degree=int(degree), ridge=float(ridge), weights=W,
                       kriging=fit_kriging(xi, zf - zc - Phi @ W, kriging_start) if kriging
                       else None)


def loo_discrepancy_residuals(parameters, z_coarse, z_fine, ranges, degree, ridge,
                              kriging=False):
    """Leave-one-out residuals z_c + delta_(-i)(p_i) - z_f of each pair (m, 1 + rank).

    With ``kriging``, each fit's hyperparameters are optimised starting from those fitted to
    all pairs (as in :func:`~skcornea.tonometry.rom.cross_validate_rom`)."""
    P, zc, zf = _check_pairs(parameters, z_coarse, z_fine)
    res = np.zeros_like(zf)
    start = (fit_discrepancy(P, zc, zf, ranges, degree, ridge, True).kriging if kriging
             else None)
    for i in range(len(P)):
        keep = np.arange(len(P)) != i
        d = fit_discrepancy(P[keep], zc[keep], zf[keep], ranges, degree, ridge, kriging,
                            start)
        res[i] = zc[i] + d(P[i:i + 1])[0] - zf[i]
    return res


def select_discrepancy(basis, parameters, coarse_snapshots, fine_snapshots, ranges,
                       degrees=(0, 1), ridges=(1e-4, 1e-2, 1e-1), kriging=(False,)):
    """The discrepancy of the candidate (degree, ridge, kriging) with the smallest mean
    leave-one-out relative sequence error over the pairs, fitted on all of them.

    Parameters
    ----------
    basis : PODBasis
        Of normalised sequences, for both meshes.
    parameters : array_like (m, 7)
    coarse_snapshots, fine_snapshots : array_like (m, n)
        Sequence vectors of the same samples on the coarse and the fine mesh.
    ranges : SamplingRanges
    degrees, ridges, kriging : sequences
        Candidates (kriging: of bool); degree 0 and the kriged candidates are tried with the
        first ridge only (a constant has nothing to penalise; the kriging fits its own noise).

    Returns
    -------
    discrepancy : Discrepancy
    table : list of dict
        Per candidate: the leave-one-out relative sequence error (mean, median, max) of the
        corrected coarse sequence decode(z_c + delta) against the fine one.
    residuals : ndarray (m, 1 + rank)
        The chosen candidate's leave-one-out residuals in z.
    uncorrected : ndarray (m,)
        ||s_c - s_f|| / ||s_f|| of each pair (no correction).
    """
    P = np.atleast_2d(np.asarray(parameters, dtype=float))
    Sc = np.atleast_2d(np.asarray(coarse_snapshots, dtype=float))
    Sf = np.atleast_2d(np.asarray(fine_snapshots, dtype=float))
    if Sc.shape != Sf.shape:
        raise ValueError(f"coarse snapshots {Sc.shape} and fine snapshots {Sf.shape} differ")
    zc, zf = encode(basis, Sc), encode(basis, Sf)
    norm = np.linalg.norm(Sf, axis=1)
    table, best = [], None
    for krige, degree, ridge in product(kriging, degrees, ridges):
        if (int(degree) == 0 or krige) and ridge != ridges[0]:
            continue  # degree 0 has nothing to penalise; the kriging fits its own noise
        res = loo_discrepancy_residuals(P, zc, zf, ranges, degree, ridge, bool(krige))
        err = np.linalg.norm(decode(basis, zf + res) - Sf, axis=1) / norm
        table.append({"degree": int(degree), "ridge": float(ridge), "kriging": bool(krige),
                      "loo_relative_error_mean": float(err.mean()),
                      "loo_relative_error_median": float(np.median(err)),
                      "loo_relative_error_max": float(err.max())})
        if best is None or err.mean() < best[0]:
            best = (float(err.mean()), int(degree), float(ridge), bool(krige), res)
    _, degree, ridge, krige, res = best
    uncorrected = np.linalg.norm(Sc - Sf, axis=1) / norm
    return (fit_discrepancy(P, zc, zf, ranges, degree, ridge, krige), table, res,
            uncorrected)


def corrected_rom(rom, discrepancy):
    """The :class:`~skcornea.tonometry.rom.SequenceROM` predicting z_c + delta (module
    docstring): the discrepancy's weights added to the first rows of the ROM's, its kriging
    (if any) appended to the ROM's kriging terms."""
    if not isinstance(rom, SequenceROM):
        raise TypeError(f"rom must be a SequenceROM, got {type(rom).__name__}")
    if discrepancy.degree > rom.degree:
        raise ValueError(f"discrepancy degree {discrepancy.degree} > ROM degree {rom.degree}")
    if discrepancy.weights.shape[1] != rom.weights.shape[1]:
        raise ValueError(f"discrepancy has {discrepancy.weights.shape[1]} components, the ROM"
                         f" {rom.weights.shape[1]}: not the same basis")
    if discrepancy.ranges != rom.ranges:
        raise ValueError("the discrepancy and the ROM map their inputs over different ranges")
    W = rom.weights.copy()
    W[:discrepancy.weights.shape[0]] += discrepancy.weights
    extra = () if discrepancy.kriging is None else (discrepancy.kriging,)
    return replace(rom, weights=W, kriging=tuple(rom.kriging) + extra)
