r"""Simulated keratometry (SimK) and elevation maps of the anterior corneal surface.

Three measurement operators act on points of the anterior surface, given in the package frame
(mm; origin at the anterior apex, +z anterior, +x to the examiner's right, +y superior; axes in
degrees counter-clockwise from +x, TABO, in [0, 180)).  The cornea is convex toward +z, so the
surface height is ``z = -sag`` with ``sag >= 0`` away from the apex.

- :func:`fit_biconic`: SimK as in the paper (Fantaci et al. 2026, Sect. 2.5): the principal
  apical curvatures of a biconic fitted over a central zone (default 3 mm diameter) with apex
  offset and tilt (Janunts, Kannengiesser, Langenbucher, Z Med Phys 2015).  Points may carry
  area weights (for instance the quadrature weights of P2 surface facets times their Jacobians),
  so that an FE surface is fitted without bias from its node density.
- :func:`fit_zernike` / :func:`zernike_eval`: Zernike expansion of an elevation map, OSA/ANSI
  single index and orthonormal normalisation (ANSI Z80.28; Thibos et al., J Refract Surg 2002).
- :func:`sagittal_ring_keratometry`: an operator closer to what a Scheimpflug topographer
  reports: the sagittal (axial) power on a ring of 3 mm diameter, averaged into a mean and a
  second harmonic (flat/steep meridians), so that the difference between the definitions can be
  studied on the same surface.

Keratometric power: :math:`K\,[D] = (n_K - 1)/R\,[m] = 337.5/R\,[mm]` with
:math:`n_K = 1.3375` (paper Eq. 3), :func:`skcornea.units.radius_mm_to_power_d`.
Keratometric astigmatism is reported as a positive magnitude :math:`K_2 - K_1` with the axis of
the flat meridian (Pentacam convention, ``DESIGN.md``).
"""

from dataclasses import dataclass, field
from math import factorial

import numpy as np

from skcornea import eye
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from .units import KERATOMETRIC_INDEX, radius_mm_to_power_d

__all__ = [
    "Keratometry",
    "BiconicFit",
    "biconic_sag",
    "biconic_points",
    "fit_biconic",
    "zernike_nm",
    "zernike_j",
    "zernike_radial",
    "zernike_basis",
    "zernike_basis_gradient",
    "ZernikeFit",
    "fit_zernike",
    "zernike_eval",
    "RingKeratometry",
    "sagittal_ring_keratometry",
]

_RIM_PROBES = 72
_SPACING_POINTS = 12
"""Data points nearest a rim probe whose spacing sets the coverage allowance there."""


# --------------------------------------------------------------------------------------------
# Results shared by the operators
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Keratometry(eye.Keratometry):
    """Keratometric reading of one surface: :class:`skcornea.eye.Keratometry` (K1, K2, flat
    axis, validated) plus the operator that produced it.

    Attributes
    ----------
    method : str
        ``"biconic"`` or ``"sagittal ring"``.
    """

    method: str = "biconic"


def _power_d(r_mm, keratometric_index):
    """K = (n_K - 1)/R[m]; through :func:`radius_mm_to_power_d` for the default n_K."""
    return radius_mm_to_power_d(r_mm) * (keratometric_index - 1.0) / (KERATOMETRIC_INDEX - 1.0)


# --------------------------------------------------------------------------------------------
# Input checks
# --------------------------------------------------------------------------------------------


def _as_points(points, name="points"):
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3) [mm], got shape {p.shape}")
    bad = ~np.isfinite(p).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{name} has {int(bad.sum())} non-finite rows (first: row {i} = {p[i].tolist()}); "
            "all coordinates must be finite"
        )
    return p


def _as_weights(weights, n, name="weights"):
    if weights is None:
        return np.ones(n)
    w = np.asarray(weights, dtype=float)
    if w.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},) to match the points, got {w.shape}")
    if not np.isfinite(w).all():
        raise ValueError(f"{name} has {int((~np.isfinite(w)).sum())} non-finite values: "
                         "allowed finite area weights >= 0")
    if (w < 0).any():
        raise ValueError(f"{name} must be >= 0 (area weights), got min {w.min():g}")
    if not (w > 0).any():
        raise ValueError(f"{name} are all zero")
    return w


def _check_positive(value, name, upper=None):
    v = float(value)
    if not np.isfinite(v) or v <= 0 or (upper is not None and v > upper):
        rng = f"(0, {upper}]" if upper is not None else "> 0"
        raise ValueError(f"{name} = {value!r} is out of range: allowed {rng}")
    return v


def _select_zone(p, w, diameter_mm, center_mm, min_points, coverage_tolerance, what):
    """Points inside the disk of ``diameter_mm`` about ``center_mm`` (x, y), after checking
    that the data reach the zone's rim all round.

    The rim is probed at ``_RIM_PROBES`` points; each must have a data point (in x, y) within
    ``max(coverage_tolerance * radius, 1.5 * spacing)``, with ``spacing`` the local point
    spacing there: the median distance between neighbouring points among the
    ``_SPACING_POINTS`` data points nearest the probe.  So sparse (mesh-node) data that do
    cover the zone pass, data that stop short of the rim do not, and a mesh graded elsewhere
    (finer along a surgical rim) does not change the allowance at the zone's rim."""
    cx, cy = (float(c) for c in center_mm)
    radius = 0.5 * diameter_mm
    xy = p[:, :2] - np.array([cx, cy])
    tree = cKDTree(xy)
    ang = np.arange(_RIM_PROBES) * (2 * np.pi / _RIM_PROBES)
    rim = radius * np.column_stack([np.cos(ang), np.sin(ang)])
    k = min(_SPACING_POINTS, xy.shape[0])
    gap, near = tree.query(rim, k=k)
    gap, near = gap.reshape(len(rim), -1), near.reshape(len(rim), -1)
    if xy.shape[0] >= 2:
        nn = tree.query(xy, k=2)[0][:, 1]
        spacing = np.median(nn[near], axis=1)
    else:
        spacing = np.zeros(len(rim))
    allowed = np.maximum(coverage_tolerance * radius, 1.5 * spacing)
    excess = gap[:, 0] - allowed
    worst = int(np.argmax(excess))
    if excess[worst] > 0:
        raise ValueError(
            f"zone_diameter_mm = {diameter_mm:g} is larger than the data for the {what}: at the "
            f"rim point r = {radius:g} mm, {np.rad2deg(ang[worst]):.0f} deg, the nearest point is "
            f"{gap[worst, 0]:.3f} mm away (allowed {allowed[worst]:.3f} mm: coverage_tolerance = "
            f"{coverage_tolerance:g}, local point spacing {spacing[worst]:.3f} mm)"
        )
    inside = np.hypot(xy[:, 0], xy[:, 1]) <= radius
    n = int(inside.sum())
    if n < min_points:
        raise ValueError(
            f"too few points in the {diameter_mm:g} mm zone for the {what}: got {n}, "
            f"need at least {min_points}"
        )
    return p[inside], w[inside]


# --------------------------------------------------------------------------------------------
# Biconic
# --------------------------------------------------------------------------------------------


def _rotation(tilt_x_rad, tilt_y_rad):
    """R = R_y(tilt_y) R_x(tilt_x): local (surface) frame -> package frame."""
    ca, sa = np.cos(tilt_x_rad), np.sin(tilt_x_rad)
    cb, sb = np.cos(tilt_y_rad), np.sin(tilt_y_rad)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]])
    ry = np.array([[cb, 0.0, sb], [0.0, 1.0, 0.0], [-sb, 0.0, cb]])
    return ry @ rx


def _sag_curv(x, y, cx, cy, qx, qy, axis_rad, clip=False):
    c, s = np.cos(axis_rad), np.sin(axis_rad)
    xp = c * x + s * y
    yp = -s * x + c * y
    arg = 1.0 - (1.0 + qx) * cx**2 * xp**2 - (1.0 + qy) * cy**2 * yp**2
    if clip:
        arg = np.maximum(arg, 1e-12)
    elif (arg < 0).any():
        raise ValueError(
            "biconic sag undefined (1 - (1+Qx) x'^2/Rx^2 - (1+Qy) y'^2/Ry^2 < 0) at "
            f"{int((arg < 0).sum())} points: the points lie beyond the biconic's rim"
        )
    return (cx * xp**2 + cy * yp**2) / (1.0 + np.sqrt(arg))


def biconic_sag(x_mm, y_mm, rx_mm, ry_mm, qx=0.0, qy=0.0, axis_deg=0.0):
    r"""Sag of a biconic about its apex [mm] (positive into the cornea).

    .. math::

        s(x, y) = \frac{x'^2/R_x + y'^2/R_y}
                      {1 + \sqrt{1 - (1+Q_x)\,x'^2/R_x^2 - (1+Q_y)\,y'^2/R_y^2}},
        \quad
        \begin{pmatrix} x' \\ y' \end{pmatrix} =
        \begin{pmatrix} \cos\varphi & \sin\varphi \\ -\sin\varphi & \cos\varphi \end{pmatrix}
        \begin{pmatrix} x \\ y \end{pmatrix},

    with :math:`\varphi` = ``axis_deg`` the direction of x' counter-clockwise from +x
    (Janunts et al., Z Med Phys 2015; ``FORMULAS.md``).  The anterior surface is
    ``z = -biconic_sag(...)``.

    Parameters
    ----------
    x_mm, y_mm : array_like
        Coordinates about the apex [mm].
    rx_mm, ry_mm : float
        Apical radii of curvature along x' and y' [mm], > 0.
    qx, qy : float
        Conic asphericities along x' and y' [-] (0 sphere/circle, < 0 prolate).
    axis_deg : float
        Direction of x' [deg] counter-clockwise from +x.
    """
    rx = _check_positive(rx_mm, "rx_mm")
    ry = _check_positive(ry_mm, "ry_mm")
    x = np.asarray(x_mm, dtype=float)
    y = np.asarray(y_mm, dtype=float)
    return _sag_curv(x, y, 1.0 / rx, 1.0 / ry, float(qx), float(qy), np.deg2rad(axis_deg))


def biconic_points(x_local_mm, y_local_mm, rx_mm, ry_mm, qx=0.0, qy=0.0, axis_deg=0.0,
                   apex_mm=(0.0, 0.0, 0.0), tilt_deg=(0.0, 0.0)):
    r"""Points of a biconic placed with an apex offset and a tilt, in the package frame [mm].

    A point of the biconic's own frame, :math:`q = (x_l, y_l, -s(x_l, y_l))`, is placed at

    .. math::  p = a + R_y(\beta) R_x(\alpha)\, q,

    with :math:`a` = ``apex_mm`` and :math:`(\alpha, \beta)` = ``tilt_deg`` (rotations about +x,
    then about +y, right-handed).  This is the forward model of :func:`fit_biconic`.

    Returns
    -------
    ndarray, shape (N, 3)
    """
    xl = np.ravel(np.asarray(x_local_mm, dtype=float))
    yl = np.ravel(np.asarray(y_local_mm, dtype=float))
    zl = -biconic_sag(xl, yl, rx_mm, ry_mm, qx, qy, axis_deg)
    rot = _rotation(*np.deg2rad(np.asarray(tilt_deg, dtype=float)))
    return np.column_stack([xl, yl, zl]) @ rot.T + np.asarray(apex_mm, dtype=float)


@dataclass(frozen=True)
class BiconicFit:
    """Result of :func:`fit_biconic`.

    The biconic's x' axis is its flat meridian: ``rx_mm >= ry_mm``.

    Attributes
    ----------
    rx_mm, ry_mm : float
        Apical radii of the flat (x') and steep (y') meridians [mm].
    qx, qy : float
        Asphericities of the flat and steep meridians [-] (0 where not fitted).
    axis_deg : float
        Direction of the flat meridian x' [deg], TABO, in [0, 180): the biconic's x' axis
        projected on the x-y plane (as the examiner sees it), so that a rotation of the data
        about z by g moves it by exactly g.  Without tilt it is the angle of :func:`biconic_sag`.
    apex_mm : tuple of float
        Fitted apex (x0, y0, z0) [mm].
    tilt_deg : tuple of float
        Fitted tilt (about +x, then about +y) [deg].
    keratometry : Keratometry
        K1 = 337.5/rx, K2 = 337.5/ry, flat axis = ``axis_deg``.
    rms_residual_um : float
        Weighted RMS of the fit residual (height in the biconic's frame) [um].
    n_points : int
        Points inside the zone.
    zone_diameter_mm : float
        Diameter of the fitted zone [mm].
    nfev : int
        Function evaluations of the optimiser.
    """

    rx_mm: float
    ry_mm: float
    qx: float
    qy: float
    axis_deg: float
    apex_mm: tuple
    tilt_deg: tuple
    keratometry: Keratometry
    rms_residual_um: float
    n_points: int
    zone_diameter_mm: float
    nfev: int

    @property
    def k1_d(self):
        """Flat K [D]."""
        return self.keratometry.k1_d

    @property
    def k2_d(self):
        """Steep K [D]."""
        return self.keratometry.k2_d

    @property
    def km_d(self):
        """Mean K [D]."""
        return self.keratometry.km_d

    @property
    def cylinder_d(self):
        """K2 - K1 >= 0 [D]."""
        return self.keratometry.cylinder_d

    @property
    def flat_axis_deg(self):
        """Flat-meridian axis [deg] in [0, 180)."""
        return self.keratometry.flat_axis_deg


def _initial_quadric(p, w):
    """Weighted paraxial fit z = c0 + c1 x + c2 y + c3 x^2 + c4 xy + c5 y^2 -> start values."""
    x, y, z = p.T
    a = np.column_stack([np.ones_like(x), x, y, x * x, x * y, y * y])
    sw = np.sqrt(w)
    c = np.linalg.lstsq(a * sw[:, None], z * sw, rcond=None)[0]
    hess = -np.array([[2 * c[3], c[4]], [c[4], 2 * c[5]]])  # curvature matrix of the sag
    cm = 0.5 * np.trace(hess)
    ca0 = 0.5 * (hess[0, 0] - hess[1, 1])
    ca45 = hess[0, 1]
    try:
        xy0 = np.linalg.solve(-hess, -c[1:3])
    except np.linalg.LinAlgError:
        xy0 = np.zeros(2)
    if not np.all(np.isfinite(xy0)) or np.hypot(*xy0) > 0.5:
        xy0 = np.zeros(2)
    z0 = c[0] + c[1] * xy0[0] + c[2] * xy0[1]
    z0 += c[3] * xy0[0] ** 2 + c[4] * xy0[0] * xy0[1] + c[5] * xy0[1] ** 2
    return cm, ca0, ca45, xy0, z0


def fit_biconic(points, weights=None, *, zone_diameter_mm=3.0, zone_center_mm=(0.0, 0.0),
                fit_asphericity=True, fit_apex=True, fit_tilt=True, min_points=None,
                coverage_tolerance=0.05, keratometric_index=KERATOMETRIC_INDEX):
    r"""Simulated keratometry: biconic fit of anterior-surface points within a central zone.

    Minimises the (area-weighted) height residual in the biconic's own frame,

    .. math::

        \min \sum_i w_i \left[ q_{z,i} + s(q_{x,i}, q_{y,i}) \right]^2, \qquad
        q_i = R(\alpha, \beta)^T (p_i - a),

    over the apical curvatures, the axis, the asphericities, the apex :math:`a` and the tilt
    :math:`(\alpha, \beta)` (Janunts et al., Z Med Phys 2015; see :func:`biconic_sag` and
    :func:`biconic_points` for the model).  The principal curvatures are parametrised in
    double-angle form, :math:`c_{s,f} = c_m \pm \sqrt{c_0^2 + c_{45}^2}`,
    :math:`\varphi_s = \tfrac12 \operatorname{atan2}(c_{45}, c_0)`, so that the fit is smooth
    through a spherical surface.  :func:`scipy.optimize.least_squares` (trust-region reflective)
    solves it from a paraxial quadric fit.

    Then :math:`K_1 = 337.5/R_x` (flat), :math:`K_2 = 337.5/R_y` (steep),
    :math:`K_m = (K_1 + K_2)/2`, cylinder :math:`K_2 - K_1 \ge 0` with the flat axis
    (paper Eq. 3; ``FORMULAS.md``).

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Anterior-surface points [mm] in the package frame (apex near the origin, z <= 0 away
        from it).
    weights : array_like, shape (N,), optional
        Area weights (e.g. facet quadrature weights times Jacobians) [mm^2]; default all 1.
        Only their ratios matter.
    zone_diameter_mm : float
        Diameter of the fitted zone, centred on ``zone_center_mm`` [mm]; default 3 mm
        (paper Sect. 2.5, the clinical keratometric zone).
    zone_center_mm : tuple of float
        (x, y) centre of the zone [mm]; default the origin (the measured apex).
    fit_asphericity, fit_apex, fit_tilt : bool
        Free Qx, Qy / apex offset (x0, y0, z0) / tilt; default all free as in Janunts et al.
        With ``fit_apex=False`` the apex is held at the origin, with ``fit_tilt=False`` the
        biconic's axis is +z, with ``fit_asphericity=False`` Qx = Qy = 0.
    min_points : int, optional
        Least number of points inside the zone; default 3 x the number of free parameters.
    coverage_tolerance : float
        Every point of the zone's rim must have a data point within
        ``max(coverage_tolerance * radius, 1.5 * median point spacing)`` [mm], or the zone is
        declared larger than the data; default 0.05.
    keratometric_index : float
        n_K in K = (n_K - 1)/R; default 1.3375 (paper Eq. 3).

    Returns
    -------
    BiconicFit

    Raises
    ------
    ValueError
        Non-finite points or weights, a zone larger than the data, too few points in the zone,
        or a fit that does not describe a convex cornea.
    """
    p = _as_points(points)
    w = _as_weights(weights, p.shape[0])
    dz = _check_positive(zone_diameter_mm, "zone_diameter_mm", upper=12.0)
    if not (0.0 <= coverage_tolerance < 1.0):
        raise ValueError(f"coverage_tolerance = {coverage_tolerance!r}: allowed [0, 1)")
    n_free = 3 + 2 * bool(fit_asphericity) + 3 * bool(fit_apex) + 2 * bool(fit_tilt)
    if min_points is None:
        min_points = 3 * n_free
    if int(min_points) < n_free + 1:
        raise ValueError(
            f"min_points = {min_points!r}: allowed >= {n_free + 1} (free parameters + 1)")
    p, w = _select_zone(p, w, dz, zone_center_mm, int(min_points), coverage_tolerance,
                        "biconic fit")
    w = w / w.mean()
    sw = np.sqrt(w)

    cm0, ca00, ca450, xy0, z00 = _initial_quadric(p, w)
    if not cm0 > 0:
        raise ValueError(
            f"the points in the zone are not convex toward +z (paraxial mean curvature "
            f"{cm0:.4g} 1/mm): the anterior surface must have z = -sag"
        )

    names = ["cm", "ca0", "ca45"]
    x0 = [cm0, ca00, ca450]
    lo = [1.0 / 50.0, -0.3, -0.3]
    hi = [1.0 / 2.0, 0.3, 0.3]
    if fit_asphericity:
        names += ["qx", "qy"]
        x0 += [0.0, 0.0]
        lo += [-20.0, -20.0]
        hi += [20.0, 20.0]
    if fit_apex:
        names += ["x0", "y0", "z0"]
        x0 += [xy0[0], xy0[1], z00]
        lo += [-2.0, -2.0, -2.0]
        hi += [2.0, 2.0, 2.0]
    if fit_tilt:
        names += ["tx", "ty"]
        x0 += [0.0, 0.0]
        lo += [-0.7, -0.7]
        hi += [0.7, 0.7]
    x0 = np.clip(np.asarray(x0, dtype=float), lo, hi)
    index = {n: i for i, n in enumerate(names)}

    def unpack(v):
        h = np.hypot(v[1], v[2])
        cs, cf = v[0] + h, v[0] - h
        phi_s = 0.5 * np.arctan2(v[2], v[1])
        qs = qf = 0.0
        if fit_asphericity:
            # qx/qy in the optimiser follow the steep/flat curvature directions
            qs, qf = v[index["qx"]], v[index["qy"]]
        apex = np.array([v[index["x0"]], v[index["y0"]], v[index["z0"]]]) if fit_apex \
            else np.zeros(3)
        tilt = np.array([v[index["tx"]], v[index["ty"]]]) if fit_tilt else np.zeros(2)
        return cs, cf, phi_s, qs, qf, apex, tilt

    def residual(v):
        cs, cf, phi_s, qs, qf, apex, tilt = unpack(v)
        q = (p - apex) @ _rotation(*tilt)
        return sw * (q[:, 2] + _sag_curv(q[:, 0], q[:, 1], cs, cf, qs, qf, phi_s, clip=True))

    sol = least_squares(residual, x0, bounds=(lo, hi), method="trf", x_scale="jac",
                        ftol=1e-14, xtol=1e-14, gtol=1e-14, max_nfev=2000)
    cs, cf, phi_s, qs, qf, apex, tilt = unpack(sol.x)
    if not cf > 0:
        raise ValueError(f"biconic fit gave a non-convex flat meridian (curvature {cf:.4g} 1/mm)")
    rx, ry = 1.0 / cf, 1.0 / cs
    # flat meridian of the biconic's own frame, projected on the x-y plane (examiner's view)
    d = _rotation(*tilt) @ np.array([-np.sin(phi_s), np.cos(phi_s), 0.0])
    flat_axis = np.rad2deg(np.arctan2(d[1], d[0])) % 180.0
    if flat_axis >= 180.0 - 1e-12:
        flat_axis = 0.0
    kera = Keratometry(k1_d=float(_power_d(rx, keratometric_index)),
                       k2_d=float(_power_d(ry, keratometric_index)),
                       flat_axis_deg=float(flat_axis), method="biconic")
    rms = float(np.sqrt(np.mean(sol.fun**2)))
    return BiconicFit(
        rx_mm=float(rx), ry_mm=float(ry), qx=float(qf), qy=float(qs), axis_deg=float(flat_axis),
        apex_mm=tuple(float(a) for a in apex), tilt_deg=tuple(float(t) for t in np.rad2deg(tilt)),
        keratometry=kera, rms_residual_um=1e3 * rms, n_points=int(p.shape[0]),
        zone_diameter_mm=dz, nfev=int(sol.nfev),
    )


# --------------------------------------------------------------------------------------------
# Zernike polynomials, OSA/ANSI
# --------------------------------------------------------------------------------------------


def zernike_nm(j):
    """OSA/ANSI single index j >= 0 -> (n, m): j = (n (n + 2) + m)/2 (ANSI Z80.28)."""
    j = int(j)
    if j < 0:
        raise ValueError(f"Zernike index j = {j}: allowed j >= 0")
    n = int(np.ceil((-3.0 + np.sqrt(9.0 + 8.0 * j)) / 2.0))
    m = 2 * j - n * (n + 2)
    return n, m


def zernike_j(n, m):
    """(n, m) -> OSA/ANSI single index j = (n (n + 2) + m)/2; |m| <= n, n - |m| even."""
    n, m = int(n), int(m)
    if n < 0 or abs(m) > n or (n - abs(m)) % 2:
        raise ValueError(f"Zernike (n, m) = ({n}, {m}): need n >= 0, |m| <= n, n - |m| even")
    return (n * (n + 2) + m) // 2


def _radial_coefficients(n, m):
    """[(coefficient, power)] of R_n^|m|(rho)."""
    m = abs(m)
    out = []
    for s in range((n - m) // 2 + 1):
        c = (-1) ** s * factorial(n - s) / (
            factorial(s) * factorial((n + m) // 2 - s) * factorial((n - m) // 2 - s))
        out.append((float(c), n - 2 * s))
    return out


def zernike_radial(n, m, rho):
    r"""Radial polynomial

    .. math:: R_n^{|m|}(\rho) = \sum_{s=0}^{(n-|m|)/2} \frac{(-1)^s (n-s)!}
              {s!\,((n+|m|)/2 - s)!\,((n-|m|)/2 - s)!}\,\rho^{n-2s}.
    """
    zernike_j(n, m)
    rho = np.asarray(rho, dtype=float)
    return sum(c * rho**k for c, k in _radial_coefficients(n, m))


def _n_terms(n_max):
    n_max = int(n_max)
    if n_max < 0 or n_max > 20:
        raise ValueError(f"n_max = {n_max}: allowed 0..20")
    return (n_max + 1) * (n_max + 2) // 2


def _polar(x, y, radius_mm, center_mm):
    a = _check_positive(radius_mm, "radius_mm")
    u = (np.asarray(x, dtype=float) - center_mm[0]) / a
    v = (np.asarray(y, dtype=float) - center_mm[1]) / a
    return np.hypot(u, v), np.arctan2(v, u), a


def _norm(n, m):
    return np.sqrt((2.0 - (m == 0)) * (n + 1.0))


def zernike_basis(x_mm, y_mm, radius_mm, n_max, center_mm=(0.0, 0.0)):
    r"""Orthonormal Zernike polynomials in OSA/ANSI order, columns j = 0 .. J-1.

    .. math::

        Z_j(\rho, \theta) = N_n^m R_n^{|m|}(\rho)
            \begin{cases} \cos(m\theta) & m \ge 0 \\ \sin(|m|\theta) & m < 0 \end{cases},
        \qquad N_n^m = \sqrt{(2 - \delta_{m0})(n + 1)},

    with :math:`\rho = r/a` (``radius_mm``) and :math:`\theta` counter-clockwise from +x
    (examiner's right), so that :math:`\frac{1}{\pi}\int_{\rho\le1} Z_j Z_k\,dA = \delta_{jk}`
    (ANSI Z80.28-2004; Thibos et al., J Refract Surg 2002).  A coefficient is then the RMS of
    its term over the disk, in the unit of the data.

    Returns
    -------
    ndarray, shape (N, J), J = (n_max + 1)(n_max + 2)/2
    """
    nt = _n_terms(n_max)
    rho, th, _ = _polar(np.ravel(x_mm), np.ravel(y_mm), radius_mm, center_mm)
    out = np.empty((rho.size, nt))
    for j in range(nt):
        n, m = zernike_nm(j)
        ang = np.cos(m * th) if m >= 0 else np.sin(-m * th)
        out[:, j] = _norm(n, m) * zernike_radial(n, m, rho) * ang
    return out


def zernike_basis_gradient(x_mm, y_mm, radius_mm, n_max, center_mm=(0.0, 0.0)):
    r"""Cartesian derivatives :math:`(\partial Z_j/\partial x, \partial Z_j/\partial y)`
    [1/mm] of :func:`zernike_basis`, analytic:
    :math:`\partial_x = a^{-1}(\cos\theta\,\partial_\rho - \rho^{-1}\sin\theta\,\partial_\theta)`,
    :math:`\partial_y = a^{-1}(\sin\theta\,\partial_\rho + \rho^{-1}\cos\theta\,\partial_\theta)`.

    Returns
    -------
    (ndarray, ndarray), each of shape (N, J)
    """
    nt = _n_terms(n_max)
    rho, th, a = _polar(np.ravel(x_mm), np.ravel(y_mm), radius_mm, center_mm)
    gx = np.empty((rho.size, nt))
    gy = np.empty((rho.size, nt))
    ct, st = np.cos(th), np.sin(th)
    for j in range(nt):
        n, m = zernike_nm(j)
        coef = _radial_coefficients(n, m)
        d_rho = sum(c * k * rho ** (k - 1) for c, k in coef if k >= 1) + 0.0 * rho
        if m == 0:
            ang, d_ang, r_over_rho = np.ones_like(th), np.zeros_like(th), np.zeros_like(rho)
        else:
            am = abs(m)
            ang = np.cos(am * th) if m > 0 else np.sin(am * th)
            d_ang = -am * np.sin(am * th) if m > 0 else am * np.cos(am * th)
            r_over_rho = sum(c * rho ** (k - 1) for c, k in coef)  # k >= |m| >= 1
        nn = _norm(n, m)
        gx[:, j] = nn * (d_rho * ct * ang - r_over_rho * st * d_ang) / a
        gy[:, j] = nn * (d_rho * st * ang + r_over_rho * ct * d_ang) / a
    return gx, gy


@dataclass(frozen=True)
class ZernikeFit:
    """Zernike expansion of an elevation map (:func:`fit_zernike`).

    Attributes
    ----------
    coefficients_mm : ndarray, shape (J,)
        Coefficients c_j [mm] in OSA/ANSI order, orthonormal basis (:func:`zernike_basis`): each
        is the RMS height of its term over the disk.
    radius_mm : float
        Normalisation radius a [mm].
    n_max : int
        Highest radial order.
    center_mm : tuple of float
        (x, y) centre of the disk [mm].
    rms_residual_um : float
        Weighted RMS of the fit residual [um].
    n_points : int
        Points inside the disk.
    """

    coefficients_mm: np.ndarray = field(repr=False)
    radius_mm: float
    n_max: int
    center_mm: tuple
    rms_residual_um: float
    n_points: int

    def z_mm(self, x_mm, y_mm):
        """Height z(x, y) [mm] of the expansion (see :func:`zernike_eval`)."""
        return zernike_eval(self.coefficients_mm, x_mm, y_mm, self.radius_mm, self.center_mm)

    def gradient(self, x_mm, y_mm):
        """(dz/dx, dz/dy) [-] of the expansion."""
        gx, gy = zernike_basis_gradient(x_mm, y_mm, self.radius_mm, self.n_max, self.center_mm)
        shape = np.shape(x_mm)
        c = self.coefficients_mm
        return (gx @ c).reshape(shape), (gy @ c).reshape(shape)


def fit_zernike(points, radius_mm, n_max=6, weights=None, *, center_mm=(0.0, 0.0),
                min_points=None, coverage_tolerance=0.05):
    r"""Weighted least-squares Zernike fit of the heights z of points within a disk.

    .. math:: \min_c \sum_i w_i \Big(z_i - \sum_j c_j Z_j(x_i, y_i)\Big)^2

    with :math:`Z_j` of :func:`zernike_basis` (OSA/ANSI order, orthonormal on the disk of radius
    ``radius_mm`` about ``center_mm``).

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Surface points [mm]; only those with r <= radius_mm are used.
    radius_mm : float
        Normalisation radius a [mm].
    n_max : int
        Highest radial order (J = (n_max+1)(n_max+2)/2 terms); default 6.
    weights : array_like, shape (N,), optional
        Area weights; default all 1.
    center_mm : tuple of float
        (x, y) centre of the disk [mm].
    min_points : int, optional
        Least number of points in the disk; default 2 J.
    coverage_tolerance : float
        See :func:`fit_biconic`.

    Returns
    -------
    ZernikeFit
    """
    p = _as_points(points)
    w = _as_weights(weights, p.shape[0])
    a = _check_positive(radius_mm, "radius_mm")
    nt = _n_terms(n_max)
    if min_points is None:
        min_points = 2 * nt
    if int(min_points) < nt:
        raise ValueError(f"min_points = {min_points!r}: allowed >= {nt} (the number of terms)")
    center = tuple(float(c) for c in center_mm)
    p, w = _select_zone(p, w, 2 * a, center, int(min_points), coverage_tolerance,
                        "Zernike fit")
    basis = zernike_basis(p[:, 0], p[:, 1], a, n_max, center)
    sw = np.sqrt(w / w.mean())
    coef = np.linalg.lstsq(basis * sw[:, None], p[:, 2] * sw, rcond=None)[0]
    res = sw * (p[:, 2] - basis @ coef)
    return ZernikeFit(coefficients_mm=coef, radius_mm=a, n_max=int(n_max), center_mm=center,
                      rms_residual_um=float(1e3 * np.sqrt(np.mean(res**2))),
                      n_points=int(p.shape[0]))


def zernike_eval(coefficients, x_mm, y_mm, radius_mm, center_mm=(0.0, 0.0)):
    r"""Evaluate :math:`z = \sum_j c_j Z_j(x, y)` (OSA/ANSI order, :func:`zernike_basis`).

    ``len(coefficients)`` must be a triangular number (n_max + 1)(n_max + 2)/2.
    """
    c = np.asarray(coefficients, dtype=float)
    if c.ndim != 1 or not np.isfinite(c).all():
        raise ValueError("coefficients must be a finite 1-D array")
    n_max = int(round((-3.0 + np.sqrt(1.0 + 8.0 * c.size)) / 2.0))
    if _n_terms(n_max) != c.size:
        raise ValueError(
            f"len(coefficients) = {c.size} is not (n_max+1)(n_max+2)/2 for an integer n_max")
    shape = np.shape(x_mm)
    return (zernike_basis(x_mm, y_mm, radius_mm, n_max, center_mm) @ c).reshape(shape)


# --------------------------------------------------------------------------------------------
# Sagittal (axial) power on a ring: a Pentacam-like operator
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RingKeratometry:
    """Result of :func:`sagittal_ring_keratometry`.

    Attributes
    ----------
    keratometry : Keratometry
        K1 = Km - C/2, K2 = Km + C/2 and the flat axis from the ring's second harmonic.
    ring_diameter_mm : float
        Diameter of the ring [mm].
    meridian_deg : ndarray
        Meridians sampled [deg].
    sagittal_power_d : ndarray
        Sagittal power on the ring at each meridian [D].
    surface : ZernikeFit
        The smooth surface (Zernike expansion) on which the slopes were taken.
    """

    keratometry: Keratometry
    ring_diameter_mm: float
    meridian_deg: np.ndarray = field(repr=False)
    sagittal_power_d: np.ndarray = field(repr=False)
    surface: ZernikeFit = field(repr=False)


def sagittal_ring_keratometry(points, weights=None, *, ring_diameter_mm=3.0, fit_diameter_mm=4.0,
                              n_max=8, n_meridians=360, keratometric_index=KERATOMETRIC_INDEX,
                              coverage_tolerance=0.05):
    r"""Pentacam-like keratometry: sagittal power averaged on a ring about the z axis.

    The surface is first smoothed by a Zernike fit (:func:`fit_zernike`, ``n_max``) over a disk
    of ``fit_diameter_mm`` about the origin.  At a point of the ring (radius r, meridian
    :math:`\theta`) the sagittal (axial) radius is the distance, along the surface normal in the
    meridional plane, to the z axis:

    .. math::

        R_s(\theta) = \frac{r \sqrt{1 + s^2}}{-s}, \qquad
        s = \frac{\partial z}{\partial r} = z_x \cos\theta + z_y \sin\theta,

    (the azimuthal slope is left out, as in an axial map), and the sagittal power is
    :math:`P(\theta) = (n_K - 1)/R_s(\theta)`.  On a sphere :math:`R_s = R`; on a conic
    :math:`R_s = \sqrt{R^2 - Q r^2}`.  The ring is then summarised by its mean and second
    harmonic:

    .. math::

        P(\theta) \approx K_m + \tfrac{C}{2}\cos 2(\theta - \theta_s), \qquad
        K_{1,2} = K_m \mp \tfrac{C}{2}, \quad \text{flat axis} = \theta_s + 90^\circ.

    This is a model of the "sagittal curvature on the 3 mm ring" reading, not the
    manufacturer's (undisclosed) algorithm; note that it averages the ring, whereas the
    biconic SimK (:func:`fit_biconic`) reports apical curvatures.

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Anterior-surface points [mm], package frame.
    weights : array_like, shape (N,), optional
        Area weights for the Zernike fit.
    ring_diameter_mm : float
        Diameter of the ring [mm]; default 3 mm.
    fit_diameter_mm : float
        Diameter of the Zernike fit disk [mm], >= ``ring_diameter_mm``; default 4 mm, so that
        the ring is not at the edge of the fit.
    n_max : int
        Radial order of the smoothing Zernike fit; default 8.
    n_meridians : int
        Meridians sampled on the ring (uniformly); default 360.
    keratometric_index : float
        n_K; default 1.3375.
    coverage_tolerance : float
        See :func:`fit_biconic`.

    Returns
    -------
    RingKeratometry
    """
    dr = _check_positive(ring_diameter_mm, "ring_diameter_mm", upper=12.0)
    df = _check_positive(fit_diameter_mm, "fit_diameter_mm", upper=12.0)
    if df < dr:
        raise ValueError(
            f"fit_diameter_mm = {df:g} must be >= ring_diameter_mm = {dr:g}")
    if int(n_meridians) < 8:
        raise ValueError(f"n_meridians = {n_meridians!r}: allowed >= 8")
    surf = fit_zernike(points, 0.5 * df, n_max, weights, coverage_tolerance=coverage_tolerance)
    th = np.arange(int(n_meridians)) * (2 * np.pi / int(n_meridians))
    r = 0.5 * dr
    gx, gy = surf.gradient(r * np.cos(th), r * np.sin(th))
    s = gx * np.cos(th) + gy * np.sin(th)
    if not (s < 0).all():
        raise ValueError(
            "the surface is not convex toward +z on the ring (radial slope >= 0 at "
            f"{int((s >= 0).sum())} meridians): the anterior surface must have z = -sag")
    rs = r * np.sqrt(1.0 + s**2) / (-s)
    power = _power_d(rs, keratometric_index)
    km = power.mean()
    a2 = 2.0 * np.mean(power * np.cos(2 * th))
    b2 = 2.0 * np.mean(power * np.sin(2 * th))
    cyl = 2.0 * np.hypot(a2, b2)
    steep = (0.5 * np.rad2deg(np.arctan2(b2, a2))) % 180.0
    kera = Keratometry(k1_d=float(km - 0.5 * cyl), k2_d=float(km + 0.5 * cyl),
                       flat_axis_deg=float((steep + 90.0) % 180.0), method="sagittal ring")
    return RingKeratometry(keratometry=kera, ring_diameter_mm=dr, meridian_deg=np.rad2deg(th),
                           sagittal_power_d=power, surface=surf)
