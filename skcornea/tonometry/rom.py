r"""Proper orthogonal decomposition (POD) of air-puff deformation sequences (first part).

A sequence is the deformation of the anterior profile along the horizontal meridian,
:math:`d_k(x_j) = -(z_k(x_j) - z_0(x_j))` for the frames k and samples j, flattened to one
vector :math:`s \in \mathbb R^{n_f n_x}` (frame-major).  Given snapshots :math:`s_i`
(simulations), the POD basis is the leading right singular vectors of the centred snapshot
matrix,

.. math::

    S - \mathbf 1 \bar s^T = U \Sigma V^T, \qquad
    s \approx \bar s + \sum_{m < r} c_m v_m, \qquad c = V_r^T (s - \bar s),

with r the smallest rank whose modes hold a fraction ``energy`` of
:math:`\sum \sigma_m^2` (the mean squared deviation).  The coefficients c are the network's
inputs (issue 8, item 4-5).

The device sees the anterior edge at fixed image columns, so a sequence is first resampled at
fixed spatial positions x_j along the meridian (:func:`profile_deformation`), and the
snapshots are those resampled deformations.

Amplitude and shape, regression (:class:`SequenceROM`)
------------------------------------------------------
The deformation's size varies by a factor ~3 over the sampled stiffnesses, pressures and
thicknesses, its shape much less.  A sequence is therefore represented by
:math:`z = (\ln\|s\|, c)`, with c the POD coefficients of the *normalised* sequence
:math:`s/\|s\|` (:meth:`SequenceROM.encode`; the POD basis is that of the normalised
snapshots), and :math:`s = e^{z_0} (\bar s + \sum_m c_m v_m)` (:meth:`SequenceROM.decode`).
From the sampled variables p (C10, k1, k2, IOP, Km, CCT, Rp/Ra;
:mod:`~skcornea.tonometry.simset`) to z, a polynomial ridge regression on the logarithms of
the inputs mapped to [0, 1] over their sampling ranges,
:math:`\xi_i = \ln(p_i / lo_i) / \ln(hi_i / lo_i)`:

.. math::

    \hat z(p) = W^T \phi(\xi(p)), \qquad
    W = \arg\min \|\Phi W - Z\|^2 + \lambda m \|W\|^2 \ (\text{no penalty on the constant}),

:math:`\phi` all monomials of total degree <= ``degree``, m the number of samples.
[Choices: the deformation depends on stiffness, pressure and thickness roughly as power laws,
so low-degree polynomials of the logarithms fit, and the amplitude/shape split halved the
cross-validated error on the first 46 simulations of the training set (degree 2:
median 3.7 % against 6.2 %).]

Kriging of the residuals (``kriging=True``): the polynomial leaves a smooth, non-polynomial
part, so each component j of z may add a Gaussian-process (kriging) interpolation of the
trend's residuals :math:`r_j = z_j - W_j^T \phi`,

.. math::

    \hat z_j(p) = W_j^T \phi(\xi) + k_j(\xi, X)\,(K_j + \sigma_j^2 I)^{-1} r_j, \qquad
    k_j(\xi, \xi') = a_j^2\, M_{5/2}\big(\|(\xi - \xi') / \ell_j\|\big),

with X the training inputs, :math:`M_{5/2}` the Matérn kernel of smoothness 5/2 with one
length scale per input (automatic relevance determination), and :math:`a_j, \ell_j,
\sigma_j` maximising the marginal likelihood (Rasmussen & Williams, *Gaussian Processes for
Machine Learning*, MIT Press 2006, Eqs. (2.25), (2.30), (4.17); fitted by scikit-learn's
``GaussianProcessRegressor``, :func:`fit_kriging`).  [Choice: one process per component
because their residuals differ in size and smoothness (one process for all of them, scaled
per component, halved the error where per-component kriging quartered it: 5-fold
cross-validation on 144 training-mesh simulations of the shipped estimator, in a basis of
those alone, median
relative sequence error 1.6 % (degree 2) -> 0.66 % (joint) -> 0.29 % (per component), both
on a degree-1 trend); Matérn 5/2 rather than the squared exponential, which did worse than no
kriging there (4.4 %).]  The trend's degree and penalty and whether to krige are chosen by
cross-validation (:func:`cross_validate_rom`, ``EstimatorOptions.rom_kriging``).

The error on simulations the ROM did not see is
:meth:`SequenceROM.relative_error` (``skcornea bench material`` prints it);
:func:`cross_validate_rom` gives the k-fold error used to choose the degree and the penalty.
"""

from dataclasses import dataclass, replace

import numpy as np

__all__ = ["PODBasis", "sequence_vector", "profile_deformation", "pod_basis",
           "polynomial_features", "log_unit_inputs", "ridge_regression", "KRIGING_NU",
           "KRIGING_JITTER", "noise_sd_mm",
           "Kriging", "fit_kriging", "SequenceROM", "encode", "decode", "projection_residual",
           "projection_error", "fit_rom", "cross_validate_rom"]


@dataclass(frozen=True)
class PODBasis:
    """A POD basis.

    Attributes
    ----------
    mean : ndarray (n,)
        Mean snapshot.
    modes : ndarray (r, n)
        Orthonormal modes (rows).
    singular_values : ndarray (n_snapshots,)
        All singular values of the centred snapshots.
    energy : float
        Fraction of the variance the r modes hold.
    """

    mean: np.ndarray
    modes: np.ndarray
    singular_values: np.ndarray
    energy: float

    @property
    def rank(self):
        return self.modes.shape[0]

    def coefficients(self, snapshots):
        """c = V_r^T (s - mean), shape (n_snapshots, r) (or (r,) for one vector)."""
        s = np.asarray(snapshots, dtype=float)
        if s.shape[-1] != self.mean.shape[0]:
            raise ValueError(f"snapshot length {s.shape[-1]} != basis length {self.mean.shape[0]}")
        return (s - self.mean) @ self.modes.T

    def reconstruct(self, coefficients):
        """mean + c V_r."""
        return self.mean + np.asarray(coefficients, dtype=float) @ self.modes


def sequence_vector(anterior_z_mm):
    """The flattened deformation of a profile sequence (n_frames, n_points) -> (n_f n_x,)."""
    z = np.asarray(anterior_z_mm, dtype=float)
    if z.ndim != 2:
        raise ValueError(f"anterior_z_mm must be (n_frames, n_points); got shape {z.shape}")
    return (-(z - z[0])).ravel()


def pod_basis(snapshots, energy=0.999, max_rank=None):
    """POD basis of snapshots (n_snapshots, n) holding a fraction ``energy`` of the variance.

    Parameters
    ----------
    snapshots : array_like (n_snapshots, n)
    energy : float
        In (0, 1].
    max_rank : int, optional
        Cap on the number of modes.

    Returns
    -------
    PODBasis
    """
    S = np.asarray(snapshots, dtype=float)
    if S.ndim != 2 or S.shape[0] < 2:
        raise ValueError(f"snapshots must be (n_snapshots >= 2, n); got shape {S.shape}")
    if not (0 < energy <= 1):
        raise ValueError(f"energy = {energy!r}: allowed (0, 1]")
    mean = S.mean(axis=0)
    _, sig, Vt = np.linalg.svd(S - mean, full_matrices=False)
    total = float(np.sum(sig ** 2))
    if total == 0.0:
        r = 1
    else:
        frac = np.cumsum(sig ** 2) / total
        r = int(np.searchsorted(frac, energy - 1e-15) + 1)
    if max_rank is not None:
        r = min(r, int(max_rank))
    held = float(np.sum(sig[:r] ** 2) / total) if total > 0 else 1.0
    return PODBasis(mean=mean, modes=Vt[:r].copy(), singular_values=sig, energy=held)


def noise_sd_mm(sequence_mm):
    r"""Standard deviation of white measurement noise in a sequence, from its second
    differences in time.

    For independent noise of variance :math:`\sigma^2` on every frame and position,
    :math:`\operatorname{Var}(e_{k+1} - 2 e_k + e_{k-1}) = 6\sigma^2`, so

    .. math::

        \hat\sigma^2 = \frac{1}{6}\,\big\langle (d_{k+1,j} - 2 d_{k,j} + d_{k-1,j})^2
        \big\rangle_{k, j}.

    A smooth signal adds its own second differences; applied to what the POD basis leaves of
    a sequence (its residual) they are negligible: below 0.7 um on every training and test
    simulation, whose residuals are smooth.

    Parameters
    ----------
    sequence_mm : array_like (n_frames, n_x)
        At least 3 frames.
    """
    d = np.asarray(sequence_mm, dtype=float)
    if d.ndim != 2 or d.shape[0] < 3:
        raise ValueError(f"sequence_mm must be (n_frames >= 3, n_x); got shape {d.shape}")
    d2 = d[2:] - 2.0 * d[1:-1] + d[:-2]
    return float(np.sqrt(np.mean(d2 ** 2) / 6.0))


def profile_deformation(anterior_x_mm, anterior_z_mm, positions_mm):
    """Inward deformation of the anterior profile at fixed positions, per frame.

    :math:`d_k(x_j) = -(z_k(x_j) - z_0(x_j))`, each frame's deformed profile (x_k, z_k)
    interpolated linearly at the fixed positions x_j (as the device's fixed image columns).

    Parameters
    ----------
    anterior_x_mm, anterior_z_mm : array_like (n_frames, n_points)
        Deformed profile per frame (x increasing along each row).
    positions_mm : array_like (n_x,)
        Inside every frame's x range.

    Returns
    -------
    ndarray (n_frames, n_x)
    """
    X = np.asarray(anterior_x_mm, dtype=float)
    Z = np.asarray(anterior_z_mm, dtype=float)
    xs = np.asarray(positions_mm, dtype=float)
    if X.shape != Z.shape or X.ndim != 2:
        raise ValueError(f"profiles must be (n_frames, n_points) of equal shapes; got {X.shape}"
                         f" and {Z.shape}")
    if xs.min() < X[:, 0].max() or xs.max() > X[:, -1].min():
        raise ValueError(f"positions [{xs.min():.3g}, {xs.max():.3g}] mm leave the profiles'"
                         f" common x range [{X[:, 0].max():.3g}, {X[:, -1].min():.3g}] mm")
    z = np.array([np.interp(xs, X[k], Z[k]) for k in range(X.shape[0])])
    return -(z - z[0])


def polynomial_features(xi, degree):
    """All monomials of total degree <= ``degree`` of the columns of xi (m, d), constant first."""
    from itertools import combinations_with_replacement

    xi = np.atleast_2d(np.asarray(xi, dtype=float))
    cols = [np.ones(xi.shape[0])]
    for deg in range(1, int(degree) + 1):
        for idx in combinations_with_replacement(range(xi.shape[1]), deg):
            cols.append(np.prod(xi[:, idx], axis=1))
    return np.column_stack(cols)


KRIGING_NU = 2.5
"""Smoothness of the Matérn kernel of :class:`Kriging` (module docstring)."""
KRIGING_JITTER = 1e-10
"""Added to the diagonal of the scaled kernel matrix besides the fitted noise (scikit-learn's
``alpha``), for a stable Cholesky factorisation where the noise reaches its lower bound."""


@dataclass(frozen=True)
class Kriging:
    r"""Kriging (Gaussian-process) interpolation of residuals, one process per component
    (module docstring): the predictive mean :math:`a_j^2 M_{5/2}(\xi, X; \ell_j)\,
    (K_j + \sigma_j^2 I)^{-1} r_j = M_{5/2}(\xi, X; \ell_j)\, w_j`, with
    :math:`K_j = a_j^2 M_{5/2}(X, X; \ell_j)`.

    Attributes
    ----------
    inputs : ndarray (m, d)
        Training inputs X (unit-scaled, :func:`log_unit_inputs`).
    length_scales : ndarray (k, d)
        :math:`\ell_j` of each component's kernel.
    weights : ndarray (k, m)
        :math:`w_j = a_j^2 (K_j + \sigma_j^2 I)^{-1} r_j` per component.
    amplitudes, noise : ndarray (k,)
        :math:`a_j^2` and :math:`\sigma_j^2` relative to the variance of the component's
        residuals (the fit's scaling; a start for refits, :func:`fit_kriging`).
    """

    inputs: np.ndarray
    length_scales: np.ndarray
    weights: np.ndarray
    amplitudes: np.ndarray
    noise: np.ndarray

    def __call__(self, xi):
        """Predicted residuals (m', k) at inputs xi (m', d)."""
        from sklearn.gaussian_process.kernels import Matern

        xi = np.atleast_2d(np.asarray(xi, dtype=float))
        return np.column_stack([Matern(length_scale=ls, nu=KRIGING_NU)(xi, self.inputs) @ w
                                for ls, w in zip(self.length_scales, self.weights)])


def fit_kriging(inputs, residuals, start=None):
    """Fit :class:`Kriging` to residuals (m, k) at inputs (m, d), one process per column.

    Each column is scaled to unit standard deviation and fitted by scikit-learn's
    ``GaussianProcessRegressor`` with the kernel ``ConstantKernel * Matern(nu=2.5,
    length_scale per input) + WhiteKernel`` (the white part is the noise sigma^2 and does not
    enter the prediction), hyperparameters by maximum marginal likelihood (L-BFGS-B) from one
    start, deterministic: unit amplitude and length scales and noise 1e-3, or those of
    ``start``.  Length scales are bounded to [1e-2, 1e3] (inputs in [0, 1]); a bound reached
    only means that input does not matter to that component.

    Parameters
    ----------
    inputs : array_like (m, d)
    residuals : array_like (m, k)
    start : Kriging, optional
        Start the optimisation from its hyperparameters (a refit on a subset, as in
        cross-validation: the same optimum is found in far fewer iterations).
    """
    import warnings

    from sklearn.exceptions import ConvergenceWarning
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

    X = np.atleast_2d(np.asarray(inputs, dtype=float))
    R = np.asarray(residuals, dtype=float)
    if len(R) != len(X):
        raise ValueError(f"residuals have {len(R)} rows, the inputs {len(X)}: need one row of"
                         " residuals per input")
    R = R.reshape(len(X), -1)
    bounds = {"amplitude": (1e-3, 1e3), "length": (1e-2, 1e3), "noise": (1e-8, 1.0)}
    scales, weights, amplitudes, noise = [], [], [], []
    for j, r in enumerate(R.T):
        a0, l0, n0 = ((1.0, np.ones(X.shape[1]), 1e-3) if start is None else
                      (start.amplitudes[j], start.length_scales[j], start.noise[j]))
        sd = float(r.std())
        if sd == 0.0:
            scales.append(np.asarray(l0, dtype=float))
            weights.append(np.zeros(len(X)))
            amplitudes.append(a0)
            noise.append(n0)
            continue
        kernel = (ConstantKernel(np.clip(a0, *bounds["amplitude"]), bounds["amplitude"])
                  * Matern(np.clip(l0, *bounds["length"]), bounds["length"], nu=KRIGING_NU)
                  + WhiteKernel(np.clip(n0, *bounds["noise"]), bounds["noise"]))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            gp = GaussianProcessRegressor(kernel, alpha=KRIGING_JITTER, optimizer="fmin_l_bfgs_b",
                                          n_restarts_optimizer=0).fit(X, r / sd)
        amplitude = gp.kernel_.k1.k1.constant_value
        scales.append(np.atleast_1d(gp.kernel_.k1.k2.length_scale).astype(float)
                      * np.ones(X.shape[1]))
        weights.append(sd * amplitude * gp.alpha_)
        amplitudes.append(amplitude)
        noise.append(gp.kernel_.k2.noise_level)
    return Kriging(inputs=X.copy(), length_scales=np.array(scales), weights=np.array(weights),
                   amplitudes=np.array(amplitudes, dtype=float),
                   noise=np.array(noise, dtype=float))


@dataclass(frozen=True)
class SequenceROM:
    """Amplitude/shape representation of sequences and the regression from the sampled
    variables to it (module docstring).

    Attributes
    ----------
    basis : PODBasis
        POD basis of the normalised sequences s / ||s||.
    positions_mm : ndarray (n_x,)
        Meridian positions of the sequences.
    n_frames : int
    ranges : skcornea.tonometry.simset.SamplingRanges
    degree : int
    ridge : float
    weights : ndarray (n_features, 1 + rank)
        Polynomial regression (the trend) of z = (ln ||s||, c).
    kriging : tuple of Kriging
        Kriging terms added to the trend (module docstring): () for the trend alone, one for
        the kriging of its residuals, and one more per multi-fidelity correction that krigs its
        own (:func:`~skcornea.tonometry.multifidelity.corrected_rom`).
    """

    basis: PODBasis
    positions_mm: np.ndarray
    n_frames: int
    ranges: object
    degree: int
    ridge: float
    weights: np.ndarray
    kriging: tuple = ()

    def inputs(self, parameters):
        """xi in [0, 1]^7 of parameters (m, 7): logarithms, unit-scaled over the ranges."""
        return log_unit_inputs(parameters, self.ranges)

    def encode(self, snapshots):
        """z = (ln ||s||, POD coefficients of s / ||s||), shape (m, 1 + rank)."""
        return encode(self.basis, snapshots)

    def decode(self, z):
        """Sequence vectors from z (m, 1 + rank)."""
        return decode(self.basis, z)

    def representation(self, parameters):
        """Predicted z (m, 1 + rank)."""
        xi = self.inputs(parameters)
        return polynomial_features(xi, self.degree) @ self.weights + sum(
            k(xi) for k in self.kriging)

    def sequences(self, parameters):
        """Predicted sequence vectors (m, n_frames n_x)."""
        return self.decode(self.representation(parameters))

    def relative_error(self, parameters, snapshots):
        """Per-sequence ||s_ROM - s|| / ||s||, and the same of the POD projection
        decode(encode(s)) (the part of the error the basis alone makes,
        :func:`projection_error`)."""
        S = np.atleast_2d(np.asarray(snapshots, dtype=float))
        rom = np.linalg.norm(self.sequences(parameters) - S, axis=1) / np.linalg.norm(S, axis=1)
        return rom, projection_error(self.basis, S)


def log_unit_inputs(parameters, ranges):
    """xi = ln(p / lo) / ln(hi / lo) of parameters (m, 7) over ``ranges`` (module docstring)."""
    p = np.atleast_2d(np.asarray(parameters, dtype=float))
    if np.any(p <= 0):
        raise ValueError("the ROM's inputs must be > 0 (it regresses on their logarithms)")
    lo, hi = ranges.bounds
    return np.log(p / lo) / np.log(hi / lo)


def ridge_regression(features, targets, ridge):
    r"""W = argmin ||Phi W - Z||^2 + ridge m ||W||^2, the constant (first column) unpenalised.

    Parameters
    ----------
    features : array_like (m, n_features)
        :func:`polynomial_features`, constant first.
    targets : array_like (m, k)
    ridge : float
        Penalty per sample (>= 0).
    """
    Phi = np.asarray(features, dtype=float)
    Z = np.asarray(targets, dtype=float)
    if not (np.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"ridge = {ridge!r}: must be finite and >= 0")
    pen = np.full(Phi.shape[1], ridge * Phi.shape[0])
    pen[0] = 0.0
    return np.linalg.solve(Phi.T @ Phi + np.diag(pen), Phi.T @ Z)


def encode(basis, snapshots):
    """(ln ||s||, basis coefficients of s / ||s||) of sequence vectors (m, n) or (n,)."""
    S = np.asarray(snapshots, dtype=float)
    one = S.ndim == 1
    S = np.atleast_2d(S)
    norm = np.linalg.norm(S, axis=1)
    if np.any(norm <= 0):
        raise ValueError("a sequence is identically zero (no deformation)")
    z = np.column_stack([np.log(norm), basis.coefficients(S / norm[:, None])])
    return z[0] if one else z


def decode(basis, z):
    """Inverse of :func:`encode` (up to the basis' truncation)."""
    z = np.asarray(z, dtype=float)
    one = z.ndim == 1
    z = np.atleast_2d(z)
    s = np.exp(z[:, :1]) * basis.reconstruct(z[:, 1:])
    return s[0] if one else s


def projection_residual(basis, snapshots):
    """decode(encode(s)) - s of sequence vectors (m, n) or (n,): what the basis cannot
    represent of them."""
    S = np.asarray(snapshots, dtype=float)
    return decode(basis, encode(basis, S)) - S


def projection_error(basis, snapshots):
    """||decode(encode(s)) - s|| / ||s|| per sequence vector (m, n) -> (m,)."""
    S = np.atleast_2d(np.asarray(snapshots, dtype=float))
    return np.linalg.norm(projection_residual(basis, S), axis=1) / np.linalg.norm(S, axis=1)


def fit_rom(parameters, snapshots, positions_mm, n_frames, ranges=None, energy=0.99999,
            max_rank=12, degree=2, ridge=1e-4, basis=None, kriging=False, kriging_start=None):
    """Fit a :class:`SequenceROM` to simulated sequences.

    Parameters
    ----------
    parameters : array_like (m, 7)
        Sampled variables, :data:`skcornea.tonometry.simset.PARAMETER_NAMES` order.
    snapshots : array_like (m, n_frames n_x)
        Sequence vectors on ``positions_mm`` (:func:`profile_deformation`, flattened).
    positions_mm : array_like (n_x,)
    n_frames : int
    ranges : SamplingRanges, optional
    energy, max_rank
        Of :func:`pod_basis` of the normalised snapshots.
    degree : int
        Total degree of the polynomial regression (1..4).
    ridge : float
        Ridge penalty lambda (>= 0) on the non-constant terms, per sample (the penalty is
        ``ridge * m``).
    basis : PODBasis, optional
        Use this basis of normalised sequences (e.g. a larger set's, for cross-validation on
        fixed modes) instead of the POD of ``snapshots``.
    kriging : bool
        Add the kriging of the trend's residuals (:func:`fit_kriging`, module docstring).
    kriging_start : Kriging, optional
        Start of its hyperparameter optimisation (:func:`fit_kriging`).

    Returns
    -------
    SequenceROM
    """
    from skcornea.tonometry.simset import SamplingRanges

    P = np.atleast_2d(np.asarray(parameters, dtype=float))
    S = np.asarray(snapshots, dtype=float)
    if P.shape[0] != S.shape[0]:
        raise ValueError(f"{P.shape[0]} parameter rows but {S.shape[0]} snapshots")
    if not (1 <= int(degree) <= 4):
        raise ValueError(f"degree = {degree!r}: allowed 1..4")
    if basis is None:
        basis = pod_basis(S / np.linalg.norm(S, axis=1)[:, None], energy=energy,
                          max_rank=max_rank)
    rom = SequenceROM(basis=basis, positions_mm=np.asarray(positions_mm, dtype=float),
                      n_frames=int(n_frames), ranges=ranges or SamplingRanges(),
                      degree=int(degree), ridge=float(ridge), weights=np.zeros(0))
    xi, Z = rom.inputs(P), rom.encode(S)
    Phi = polynomial_features(xi, degree)
    W = ridge_regression(Phi, Z, ridge)
    return replace(rom, weights=W, kriging=(fit_kriging(xi, Z - Phi @ W, kriging_start),)
                   if kriging else ())


def cross_validate_rom(parameters, snapshots, basis, degree, ridge, folds=5, seed=0,
                       ranges=None, kriging=False):
    """k-fold cross-validation of the regression on fixed POD modes.

    The modes are the whole set's (so that the coefficients of different folds are
    comparable); each fold's regression is fitted without it and predicts it.  With
    ``kriging``, each fold's hyperparameters are optimised again starting from those fitted to
    the whole set (:func:`fit_kriging`'s ``start``: the held-out samples inform the start, not
    the fold's optimum; it makes the folds several times faster).

    Returns
    -------
    representation_errors : ndarray (m, 1 + rank)
        Predicted minus encoded z of each sample, predicted without its fold.
    sequence_errors : ndarray (m,)
        ||s_ROM - s|| / ||s|| per sample, likewise.
    """
    P = np.atleast_2d(np.asarray(parameters, dtype=float))
    S = np.asarray(snapshots, dtype=float)
    if not (2 <= int(folds) <= len(P)):
        raise ValueError(f"folds = {folds!r}: allowed 2..{len(P)} (the number of samples)")
    parts = np.array_split(np.random.default_rng(seed).permutation(len(P)), int(folds))
    Z = encode(basis, S)
    res = np.zeros_like(Z)
    err = np.zeros(len(P))
    positions = np.zeros(1)
    start = (fit_rom(P, S, positions, 1, ranges, degree=degree, ridge=ridge, basis=basis,
                     kriging=True).kriging[0] if kriging else None)
    for f in parts:
        keep = np.setdiff1d(np.arange(len(P)), f)
        rom = fit_rom(P[keep], S[keep], positions, 1, ranges, degree=degree, ridge=ridge,
                      basis=basis, kriging=kriging, kriging_start=start)
        z = rom.representation(P[f])
        res[f] = z - Z[f]
        err[f] = np.linalg.norm(decode(basis, z) - S[f], axis=1) / np.linalg.norm(S[f], axis=1)
    return res, err
