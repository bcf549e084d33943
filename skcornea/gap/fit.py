"""Fits of the gap diagnosis: one effect's parameter, and the empirical baselines.

Every fit here is made on training eyes only (:mod:`skcornea.gap.cv` calls them inside the
folds) and returns an object that predicts the post-operative Km of other eyes.

Effect fit
----------
With the simulated post-op Km :math:`K_i`, the measured :math:`M_i`, the residual
:math:`r_i = K_i - M_i` and an effect's signature :math:`s_i` (and second-order coefficient
:math:`c_i`, 0 for linear effects; :mod:`skcornea.gap.signatures`), the corrected prediction is
:math:`K_i + s_i\\theta + c_i\\theta^2`, and

.. math::

    \\hat\\theta = \\arg\\min_{\\theta \\in [\\theta_{lo}, \\theta_{hi}]}
    \\sum_{i \\in train} (r_i + s_i\\theta + c_i\\theta^2)^2,

closed form :math:`\\hat\\theta = \\operatorname{clip}(-\\sum r_i s_i / \\sum s_i^2)` when all
:math:`c_i = 0` (bounded least squares of one parameter), else a bounded scalar minimisation.
Effects with variants (a shape parameter on a grid) are fitted for each variant and the one
with the smallest training sum of squares is kept.  The prior range is the effect's
(:mod:`skcornea.gap.effects`): a parameter that would need to leave it is clipped, and the
effect then does not explain the gap.  No intercept: a physics effect has to explain the bias
itself.

Empirical baselines
-------------------
``bias``
    The simulation plus a constant offset fitted on the training eyes (a global calibration).
``nomogram``
    No simulation at all: per procedure, the measured keratometric change regressed on the
    planned spherical equivalent, :math:`M_i - M_i^{pre} = a_p + b_p SE_i`, as a clinic's
    nomogram would (pooled over procedures for a procedure absent from the training eyes).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar

__all__ = ["EffectFit", "fit_effect", "BiasFit", "fit_bias", "NomogramFit", "fit_nomogram"]


@dataclass(frozen=True)
class EffectFit:
    """A fitted effect: name, signature key (variant), theta, training SSE before/after."""

    effect: str
    key: str
    theta: float
    at_bound: bool
    sse_before: float
    sse_after: float
    n_train: int

    def correction(self, data):
        """s theta + c theta^2 for the eyes of ``data`` [D] (0 where the signature is NaN)."""
        s = np.nan_to_num(data.signatures[self.key])
        c = np.nan_to_num(data.curvatures.get(self.key, np.zeros(data.n)))
        return s * self.theta + c * self.theta**2

    def predict(self, data):
        """Corrected post-op Km [D]."""
        return data.km_post_sim + self.correction(data)

    def predict_j(self, data):
        """Corrected post-op keratometric power vector (J0, J45) [D], shape (n, 2): the
        parameter fitted on Km applied to the effect's J signatures (first order; NaN where
        they are missing)."""
        s = data.signatures_j.get(self.key)
        if s is None:
            return np.full((data.n, 2), np.nan)
        return data.j_post_sim + self.theta * s


def _fit_one(r, s, c, lo, hi):
    ok = np.isfinite(s) & np.isfinite(r)
    r, s, c = r[ok], s[ok], np.nan_to_num(c[ok])
    if not ok.any() or np.dot(s, s) == 0.0 and not np.any(c):
        return 0.0, float(np.dot(r, r))

    def sse(t):
        e = r + s * t + c * t * t
        return float(np.dot(e, e))

    if not np.any(c):
        t = float(np.clip(-np.dot(r, s) / np.dot(s, s), lo, hi))
    else:
        res = minimize_scalar(sse, bounds=(lo, hi), method="bounded",
                              options={"xatol": 1e-6 * (hi - lo)})
        cand = [res.x, lo, hi, 0.0]
        t = float(min(cand, key=sse))
    return t, sse(t)


def fit_effect(effect, data):
    """Fit ``effect`` (an :class:`~skcornea.gap.effects.Effect`) on ``data`` (training eyes
    with measured post-op Km); the best variant by training SSE.

    Raises
    ------
    ValueError
        When ``data`` has none of the effect's signature keys, or eyes without a measured
        post-op Km.
    """
    if not np.all(data.measured):
        raise ValueError("fit_effect: every training eye needs a measured post-op Km")
    keys = [k for k in effect.signature_keys() if k in data.signatures]
    if not keys:
        raise ValueError(f"effect {effect.name!r}: no signature {effect.signature_keys()} in "
                         f"the data (have {sorted(data.signatures)})")
    r = data.residual
    lo, hi = effect.prior
    best = None
    for k in keys:
        c = data.curvatures.get(k, np.zeros(data.n))
        t, sse = _fit_one(r, data.signatures[k], c, lo, hi)
        if best is None or sse < best[2] - 1e-15:
            best = (k, t, sse)
    k, t, sse = best
    at_bound = bool(np.isclose(t, lo) or np.isclose(t, hi)) and t != 0.0
    return EffectFit(effect=effect.name, key=k, theta=t, at_bound=at_bound,
                     sse_before=float(np.dot(r, r)), sse_after=sse, n_train=int(data.n))


@dataclass(frozen=True)
class BiasFit:
    """Constant offset of the simulation."""

    offset: float

    def predict(self, data):
        return data.km_post_sim - self.offset


def fit_bias(data):
    """The mean residual of the training eyes."""
    return BiasFit(offset=float(np.mean(data.residual)))


@dataclass(frozen=True)
class NomogramFit:
    """Per-procedure linear regression of the keratometric change on SE."""

    coef: dict
    pooled: tuple

    def predict(self, data):
        """Predicted post-op Km [D] = measured pre-op Km + a_p + b_p SE."""
        out = np.empty(data.n)
        for i in range(data.n):
            a, b = self.coef.get(str(data.procedure[i]), self.pooled)
            out[i] = data.km_pre_meas[i] + a + b * data.se_D[i]
        return out


def _line(x, y):
    if len(x) >= 3 and np.ptp(x) > 0:
        b, a = np.polyfit(x, y, 1)
        return float(a), float(b)
    return float(np.mean(y)), 0.0


def fit_nomogram(data):
    """Fit :class:`NomogramFit` on training eyes (``data.km_pre_meas`` needed)."""
    if not np.all(np.isfinite(data.km_pre_meas)):
        raise ValueError("fit_nomogram: the measured pre-op Km is missing for some eyes")
    dk = data.km_post_meas - data.km_pre_meas
    coef = {}
    for p in np.unique(data.procedure):
        m = data.procedure == p
        coef[str(p)] = _line(data.se_D[m], dk[m])
    return NomogramFit(coef=coef, pooled=_line(data.se_D, dk))
