r"""Anterior and posterior corneal surfaces as vectorised callables z(x, y).

Conventions (``DESIGN.md``): lengths in mm; origin at the anterior apex of the model, +z anterior
(so z <= 0 on the anterior surface away from the apex), +x examiner's right, +y superior, axes in
degrees counter-clockwise from +x.  Every surface is a graph z = f(x, y) over the (x, y) plane and
offers

- ``surface(x, y)`` -> z [mm] (numpy broadcasting),
- ``surface.gradient(x, y)`` -> (dz/dx, dz/dy),
- ``surface.normal(x, y)`` -> unit normal (..., 3) pointing anterior (+z component > 0),

so a mesher only needs the callable, and a form the normal.

Surfaces
--------
:class:`BiconicSurface` (toric conic, from summary keratometry), :class:`ZernikeSurface`,
:class:`GridSurface` (elevation maps), :class:`ExtendedSurface` (C1 continuation from the measured
zone to the limbus), :class:`OffsetSurface` (parallel surface along the normal),
:class:`TranslatedSurface`.  :func:`cornea_surfaces` assembles the model's pair from an eye's
topography with an explicit epithelium option (:class:`EpitheliumHandling`).
:func:`summary_topography` reduces a map topography to summary values (biconic fits of both
surfaces over a central zone).  :func:`best_fit_sphere` fits a sphere to points (the paper's
limbus boundary condition is radial in the spherical system centred on the best-fit sphere of
the cornea).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from scipy.interpolate import RectBivariateSpline
from scipy.optimize import least_squares

from skcornea import optics, units
from skcornea.eye import (
    ElevationGrid,
    Keratometry,
    MapTopography,
    SummaryTopography,
    ZernikeCoefficients,
)

__all__ = [
    "Surface",
    "BiconicSurface",
    "ZernikeSurface",
    "GridSurface",
    "ExtendedSurface",
    "OffsetSurface",
    "TranslatedSurface",
    "biconic_from_keratometry",
    "fit_conic",
    "Sphere",
    "best_fit_sphere",
    "sample_surface",
    "EpitheliumHandling",
    "CorneaSurfaces",
    "cornea_surfaces",
    "summary_topography",
    "DEFAULT_EPITHELIUM_THICKNESS_UM",
]

DEFAULT_EPITHELIUM_THICKNESS_UM = 50.0
"""Average epithelial thickness removed from the measured CCT to get the load-bearing thickness
(the paper, Sect. 2.3: "reducing the measured CCT by 50 um")."""


def _xy(x, y):
    x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
    return x, y


# --------------------------------------------------------------------------- base class
class Surface(ABC):
    """A surface z = f(x, y) [mm] with its gradient and anterior-pointing unit normal."""

    @abstractmethod
    def __call__(self, x, y):
        """Height z [mm] at (x, y) [mm], broadcast."""

    @abstractmethod
    def gradient(self, x, y):
        """(dz/dx, dz/dy) at (x, y), broadcast."""

    def normal(self, x, y):
        r"""Unit normal pointing anterior, :math:`n = (-z_x, -z_y, 1)/\sqrt{1 + z_x^2 + z_y^2}`.

        Returns an array of shape ``broadcast(x, y).shape + (3,)``.
        """
        zx, zy = self.gradient(x, y)
        n = np.stack([-zx, -zy, np.ones_like(zx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)


# --------------------------------------------------------------------------- biconic
@dataclass(frozen=True)
class BiconicSurface(Surface):
    r"""Biconic (toric conic) surface with its apex at (0, 0, ``apex_z_mm``), opening towards -z.

    .. math::
        z = z_0 - \frac{x'^2/R_f + y'^2/R_s}
                      {1 + \sqrt{1 - (1+Q_f)\,x'^2/R_f^2 - (1+Q_s)\,y'^2/R_s^2}},\quad
        x' = x\cos\varphi + y\sin\varphi,\; y' = -x\sin\varphi + y\cos\varphi

    (the biconic of ``FORMULAS.md``, e.g. Janunts et al., Z Med Phys 2015) with phi the flat axis.
    Its apical normal curvatures are exactly 1/R_f along the flat meridian (angle phi) and 1/R_s
    along the steep one, so K1 = 337.5/R_f and K2 = 337.5/R_s [D].  Outside the domain of the
    square root (beyond the conic's equator) it returns NaN.

    Parameters
    ----------
    flat_radius_mm, steep_radius_mm : float
        Apical radii [mm] of the flat and steep principal meridians (> 0).
    flat_axis_deg : float
        Angle phi of the flat meridian [deg], counter-clockwise from +x.
    flat_q, steep_q : float
        Asphericities Q along the two meridians (Q = 0 circle, Q < 0 prolate).
    apex_z_mm : float
        Height of the apex [mm].
    """

    flat_radius_mm: float
    steep_radius_mm: float
    flat_axis_deg: float = 0.0
    flat_q: float = 0.0
    steep_q: float = 0.0
    apex_z_mm: float = 0.0

    def __post_init__(self):
        for name in ("flat_radius_mm", "steep_radius_mm"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"BiconicSurface.{name} = {v!r}: must be finite and > 0 mm")
        for name in ("flat_axis_deg", "flat_q", "steep_q", "apex_z_mm"):
            v = getattr(self, name)
            if not np.isfinite(v):
                raise ValueError(f"BiconicSurface.{name} = {v!r}: must be finite")

    def _local(self, x, y):
        phi = math.radians(self.flat_axis_deg)
        c, s = math.cos(phi), math.sin(phi)
        return c, s, x * c + y * s, -x * s + y * c

    def _sag_and_derivatives(self, xp, yp):
        rf, rs = self.flat_radius_mm, self.steep_radius_mm
        num = xp**2 / rf + yp**2 / rs
        arg = 1.0 - (1.0 + self.flat_q) * xp**2 / rf**2 - (1.0 + self.steep_q) * yp**2 / rs**2
        with np.errstate(invalid="ignore"):
            root = np.sqrt(np.where(arg >= 0.0, arg, np.nan))
        den = 1.0 + root
        sag = num / den
        # d(sag)/dx' = (num_x' den - num den_x') / den^2, den_x' = -arg_x' / (2 root)
        with np.errstate(invalid="ignore", divide="ignore"):
            dnum_x, dnum_y = 2.0 * xp / rf, 2.0 * yp / rs
            dden_x = -(1.0 + self.flat_q) * xp / (rf**2 * root)
            dden_y = -(1.0 + self.steep_q) * yp / (rs**2 * root)
            sx = (dnum_x * den - num * dden_x) / den**2
            sy = (dnum_y * den - num * dden_y) / den**2
        return sag, sx, sy

    def __call__(self, x, y):
        x, y = _xy(x, y)
        _, _, xp, yp = self._local(x, y)
        sag, _, _ = self._sag_and_derivatives(xp, yp)
        return self.apex_z_mm - sag

    def gradient(self, x, y):
        x, y = _xy(x, y)
        c, s, xp, yp = self._local(x, y)
        _, sx, sy = self._sag_and_derivatives(xp, yp)
        # z = z0 - sag; chain rule through the rotation
        return -(sx * c - sy * s), -(sx * s + sy * c)

    @property
    def keratometry(self):
        """Apical SimK of the surface, K = 337.5 / R (a :class:`~skcornea.eye.Keratometry`)."""
        r_flat, r_steep = self.flat_radius_mm, self.steep_radius_mm
        axis = self.flat_axis_deg % 180.0
        if r_steep > r_flat:
            r_flat, r_steep, axis = r_steep, r_flat, (axis + 90.0) % 180.0
        return Keratometry(units.radius_mm_to_power_d(r_flat),
                           units.radius_mm_to_power_d(r_steep), axis)


def biconic_from_keratometry(keratometry, q, apex_z_mm=0.0):
    """The biconic whose apical curvatures are exactly the given SimK.

    Parameters
    ----------
    keratometry : skcornea.eye.Keratometry
        K1 (flat), K2 (steep) [D] and the flat axis [deg]; R = 337.5 / K [mm].
    q : float
        Asphericity Q of both meridians.
    apex_z_mm : float
        Apex height [mm].
    """
    return BiconicSurface(
        flat_radius_mm=keratometry.flat_radius_mm,
        steep_radius_mm=keratometry.steep_radius_mm,
        flat_axis_deg=keratometry.flat_axis_deg,
        flat_q=q,
        steep_q=q,
        apex_z_mm=apex_z_mm,
    )


def fit_conic(surface, radius_mm, n_rings=12, n_per_ring=36):
    r"""Rotationally symmetric conic through the surface's value at the origin, least squares.

    With apex height z0 = surface(0, 0) and sag s = z0 - z, a conic of revolution satisfies
    :math:`r^2 = 2 R s - (1 + Q) s^2`, linear in (R, 1 + Q); solved by least squares over
    :func:`sample_surface` points within ``radius_mm``.  Used as the base shape of the limbus
    extension of map-based surfaces.

    Returns
    -------
    BiconicSurface
        With equal radii and asphericities, apex at (0, 0, z0).
    """
    pts = sample_surface(surface, radius_mm, n_rings, n_per_ring)
    z0 = float(surface(0.0, 0.0))
    r2 = pts[:, 0] ** 2 + pts[:, 1] ** 2
    s = z0 - pts[:, 2]
    a = np.column_stack([2.0 * s, -(s**2)])
    (radius, p), *_ = np.linalg.lstsq(a, r2, rcond=None)
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"fit_conic: no conic fits the surface within {radius_mm} mm "
                         f"(R = {radius!r})")
    return BiconicSurface(radius, radius, 0.0, p - 1.0, p - 1.0, apex_z_mm=z0)


# --------------------------------------------------------------------------- Zernike
@dataclass(frozen=True, eq=False)
class ZernikeSurface(Surface):
    r"""Surface from :class:`~skcornea.eye.ZernikeCoefficients`:
    :math:`z = z_\mathrm{base}(x, y) + 10^{-3}\sum_j c_j Z_j(x/a, y/a)` [mm].

    The polynomials and their Cartesian gradients are those of :mod:`skcornea.optics`
    (:func:`~skcornea.optics.zernike_basis`, :func:`~skcornea.optics.zernike_basis_gradient`,
    OSA/ANSI order and normalisation).  Valid within the normalisation radius a; use
    :class:`ExtendedSurface` beyond it.
    """

    coefficients: ZernikeCoefficients
    _c_um: np.ndarray = field(init=False, repr=False)
    _n_max: int = field(init=False, repr=False)
    _base: BiconicSurface | None = field(init=False, repr=False)

    def __post_init__(self):
        if not isinstance(self.coefficients, ZernikeCoefficients):
            raise ValueError(f"ZernikeSurface.coefficients = {self.coefficients!r}: must be "
                             "ZernikeCoefficients")
        c = np.asarray(self.coefficients.coefficients_um, dtype=float)
        n_max = optics.zernike_nm(len(c) - 1)[0]
        n_terms = (n_max + 1) * (n_max + 2) // 2
        object.__setattr__(self, "_c_um", np.concatenate([c, np.zeros(n_terms - len(c))]))
        object.__setattr__(self, "_n_max", n_max)
        r = self.coefficients.base_radius_mm
        q = self.coefficients.base_q
        object.__setattr__(self, "_base", None if r is None else BiconicSurface(r, r, 0.0, q, q))

    def __call__(self, x, y):
        x, y = _xy(x, y)
        a = self.coefficients.normalization_radius_mm
        z = 1e-3 * (optics.zernike_basis(x, y, a, self._n_max) @ self._c_um).reshape(x.shape)
        return z if self._base is None else z + self._base(x, y)

    def gradient(self, x, y):
        x, y = _xy(x, y)
        a = self.coefficients.normalization_radius_mm
        bx, by = optics.zernike_basis_gradient(x, y, a, self._n_max)
        zx = 1e-3 * (bx @ self._c_um).reshape(x.shape)
        zy = 1e-3 * (by @ self._c_um).reshape(x.shape)
        if self._base is not None:
            gx, gy = self._base.gradient(x, y)
            zx, zy = zx + gx, zy + gy
        return zx, zy


# --------------------------------------------------------------------------- grid
@dataclass(frozen=True, eq=False)
class GridSurface(Surface):
    r"""Bicubic interpolating spline of an :class:`~skcornea.eye.ElevationGrid`.

    Unmeasured (NaN) nodes are filled with the least-squares polynomial
    :math:`\sum_{a + b \le p} c_{ab}\, x^a y^b` (degree p = ``fill_degree``) of the measured ones
    before the spline is built (:class:`scipy.interpolate.RectBivariateSpline`, kx = ky = 3,
    s = 0).  The fill only keeps the interpolating spline from ringing near the edge of the
    trusted zone (beyond which :class:`ExtendedSurface` takes over): the nodes just outside the
    edge, which matter most, are the polynomial's mildest extrapolation.
    """

    grid: ElevationGrid
    fill_degree: int = 6
    _spline: RectBivariateSpline = field(init=False, repr=False)

    def __post_init__(self):
        if not isinstance(self.grid, ElevationGrid):
            raise ValueError(f"GridSurface.grid = {self.grid!r}: must be an ElevationGrid")
        g = self.grid
        xx, yy = np.meshgrid(g.x_mm, g.y_mm)
        z = g.z_mm.copy()
        bad = ~np.isfinite(z)
        if bad.any():
            ok = ~bad
            powers = [(i, k - i) for k in range(self.fill_degree + 1) for i in range(k + 1)]
            scale = max(np.abs(g.x_mm).max(), np.abs(g.y_mm).max())

            def design(xs, ys):
                return np.column_stack([(xs / scale) ** i * (ys / scale) ** j for i, j in powers])

            coef, *_ = np.linalg.lstsq(design(xx[ok], yy[ok]), z[ok], rcond=None)
            z[bad] = design(xx[bad], yy[bad]) @ coef
        # first spline coordinate is y (rows), second is x (columns)
        object.__setattr__(self, "_spline", RectBivariateSpline(g.y_mm, g.x_mm, z, kx=3, ky=3))

    def __call__(self, x, y):
        x, y = _xy(x, y)
        return self._spline.ev(y, x)

    def gradient(self, x, y):
        x, y = _xy(x, y)
        return self._spline.ev(y, x, dx=0, dy=1), self._spline.ev(y, x, dx=1, dy=0)


# --------------------------------------------------------------------------- transforms
@dataclass(frozen=True, eq=False)
class TranslatedSurface(Surface):
    """``base`` moved along z by ``dz_mm``: z = base(x, y) + dz."""

    base: Surface
    dz_mm: float

    def __call__(self, x, y):
        return self.base(x, y) + self.dz_mm

    def gradient(self, x, y):
        return self.base.gradient(x, y)


@dataclass(frozen=True, eq=False)
class OffsetSurface(Surface):
    r"""Parallel surface at normal distance ``distance_mm`` below ``base`` (towards -z):
    the points :math:`\mathbf p(u, v) - d\,\mathbf n(u, v)` with n the anterior unit normal.

    For a query (x, y) the foot (u, v) solves :math:`(u, v) = (x, y) + d\,(n_x, n_y)(u, v)`, by
    fixed-point iteration (a contraction while d times the curvature is << 1; 1e-13 mm).  A
    parallel surface shares the normal of its base at corresponding points, so
    :math:`z_x = -n_x/n_z`, :math:`z_y = -n_y/n_z` there.  With d = 50 um this is a stromal surface
    under a uniform epithelium; on a sphere of radius R it is the sphere of radius R - d.
    """

    base: Surface
    distance_mm: float
    tolerance_mm: float = 1e-13
    max_iterations: int = 100

    def _foot(self, x, y):
        x, y = _xy(x, y)
        u, v = x.copy(), y.copy()
        d = self.distance_mm
        for _ in range(self.max_iterations):
            n = self.base.normal(u, v)
            u_new, v_new = x + d * n[..., 0], y + d * n[..., 1]
            step = max(float(np.max(np.abs(u_new - u), initial=0.0)),
                       float(np.max(np.abs(v_new - v), initial=0.0)))
            u, v = u_new, v_new
            if step < self.tolerance_mm:
                return u, v, self.base.normal(u, v)
        raise RuntimeError(f"OffsetSurface: the foot iteration did not converge (step {step:g} "
                           f"mm); distance_mm = {d!r} too large for the base curvature?")

    def __call__(self, x, y):
        u, v, n = self._foot(x, y)
        return self.base(u, v) - self.distance_mm * n[..., 2]

    def gradient(self, x, y):
        _, _, n = self._foot(x, y)
        return -n[..., 0] / n[..., 2], -n[..., 1] / n[..., 2]


@dataclass(frozen=True, eq=False)
class ExtendedSurface(Surface):
    r"""C1 continuation of a measured surface from the edge of its trusted zone to the limbus.

    Inside the join radius :math:`r_0` the surface is ``inner``.  Outside, with
    :math:`d = \mathrm{inner} - \mathrm{base}` evaluated on the join circle at the same polar angle
    theta, :math:`d_0(\theta) = d(r_0, \theta)`, :math:`d_0'(\theta) = \partial_r d(r_0, \theta)`,

    .. math::
        z(r, \theta) = \mathrm{base}(r, \theta) + d_0(\theta) + d_0'(\theta)\, b(r - r_0),\qquad
        b(s) = \tilde s - \frac{\tilde s^2}{2w},\quad \tilde s = \min(s, w),

    so value and gradient (radial and tangential) match ``inner`` at :math:`r_0` and the radial
    slope mismatch fades out over the blend width w, beyond which the surface is ``base`` plus a
    constant offset along each radius.  The shape towards the limbus is thus the base shape
    (e.g. the conic fitted to the measured zone, :func:`fit_conic`).  The theta-derivative of
    :math:`d_0'` in the gradient is a central difference of step ``fd_step_rad``.

    Parameters
    ----------
    inner : Surface
        The measured surface, trusted for r <= join_radius_mm.
    base : Surface
        The shape continued beyond the join.
    join_radius_mm : float
        r0 [mm], the radius of the trusted zone.
    blend_width_mm : float
        w [mm] (> 0); :func:`cornea_surfaces` uses limbus radius - r0.
    fd_step_rad : float
        Angular step of the central difference [rad].
    """

    inner: Surface
    base: Surface
    join_radius_mm: float
    blend_width_mm: float
    fd_step_rad: float = 1e-5

    def __post_init__(self):
        for name in ("join_radius_mm", "blend_width_mm", "fd_step_rad"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"ExtendedSurface.{name} = {v!r}: must be finite and > 0")

    def _mismatch_on_circle(self, theta):
        """d0, (d_x, d_y) of d = inner - base at the join circle point of angle theta."""
        r0 = self.join_radius_mm
        qx, qy = r0 * np.cos(theta), r0 * np.sin(theta)
        d0 = self.inner(qx, qy) - self.base(qx, qy)
        ix, iy = self.inner.gradient(qx, qy)
        bx, by = self.base.gradient(qx, qy)
        return d0, ix - bx, iy - by

    def _radial_slope(self, theta):
        _, gx, gy = self._mismatch_on_circle(theta)
        return gx * np.cos(theta) + gy * np.sin(theta)

    def _blend(self, r):
        w = self.blend_width_mm
        s = np.minimum(r - self.join_radius_mm, w)
        return s - s**2 / (2.0 * w), 1.0 - s / w

    def __call__(self, x, y):
        x, y = _xy(x, y)
        r = np.hypot(x, y)
        out = r > self.join_radius_mm
        z = np.empty(x.shape)
        z[~out] = self.inner(x[~out], y[~out])
        if out.any():
            xo, yo, ro = x[out], y[out], r[out]
            theta = np.arctan2(yo, xo)
            d0, gx, gy = self._mismatch_on_circle(theta)
            slope = gx * np.cos(theta) + gy * np.sin(theta)
            b, _ = self._blend(ro)
            z[out] = self.base(xo, yo) + d0 + slope * b
        return z

    def gradient(self, x, y):
        x, y = _xy(x, y)
        r = np.hypot(x, y)
        out = r > self.join_radius_mm
        zx, zy = np.empty(x.shape), np.empty(x.shape)
        ix, iy = self.inner.gradient(x[~out], y[~out])
        zx[~out], zy[~out] = ix, iy
        if out.any():
            xo, yo, ro = x[out], y[out], r[out]
            theta = np.arctan2(yo, xo)
            c, s = np.cos(theta), np.sin(theta)
            _, gx, gy = self._mismatch_on_circle(theta)
            slope = gx * c + gy * s
            h = self.fd_step_rad
            dslope = (self._radial_slope(theta + h) - self._radial_slope(theta - h)) / (2.0 * h)
            b, db = self._blend(ro)
            dh_dr = slope * db
            dd0_dtheta = self.join_radius_mm * (-gx * s + gy * c)
            dh_dtheta = dd0_dtheta + dslope * b
            bx, by = self.base.gradient(xo, yo)
            zx[out] = bx + dh_dr * c - dh_dtheta * s / ro
            zy[out] = by + dh_dr * s + dh_dtheta * c / ro
        return zx, zy


# --------------------------------------------------------------------------- sampling, sphere
def sample_surface(surface, radius_mm, n_rings=12, n_per_ring=36):
    """Points (N, 3) of a surface on concentric rings out to ``radius_mm`` plus the centre.

    Ring k (1..n_rings) has radius k radius_mm / n_rings and ``n_per_ring`` equally spaced
    angles.
    """
    rr = np.repeat(np.arange(1, n_rings + 1) * radius_mm / n_rings, n_per_ring)
    tt = np.tile(np.arange(n_per_ring) * 2.0 * np.pi / n_per_ring, n_rings)
    x = np.concatenate([[0.0], rr * np.cos(tt)])
    y = np.concatenate([[0.0], rr * np.sin(tt)])
    return np.column_stack([x, y, surface(x, y)])


@dataclass(frozen=True)
class Sphere:
    """A sphere: centre [mm] (3,), radius [mm] and the RMS of the geometric residuals
    |p - c| - R of the points it was fitted to [mm]."""

    center_mm: tuple
    radius_mm: float
    rms_residual_mm: float


def best_fit_sphere(points, center_on_axis=False):
    r"""Least-squares sphere through a point set.

    First the algebraic fit :math:`|\mathbf p|^2 = 2\,\mathbf c\cdot\mathbf p + (R^2 - |\mathbf c|^2)`
    (linear in c and the constant), then the geometric fit minimising
    :math:`\sum_i (|\mathbf p_i - \mathbf c| - R)^2` (:func:`scipy.optimize.least_squares`, started
    from the algebraic one).

    Parameters
    ----------
    points : array (N, 3)
        Points [mm]; at least 4 (2 with ``center_on_axis``) not on one plane.
    center_on_axis : bool
        Constrain the centre to the z axis, c = (0, 0, c_z) (a rotationally symmetric cornea).

    Returns
    -------
    Sphere
    """
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
        raise ValueError(f"best_fit_sphere: points must be a finite (N, 3) array, got shape "
                         f"{p.shape}")
    need = 2 if center_on_axis else 4
    if p.shape[0] < need:
        raise ValueError(f"best_fit_sphere: needs at least {need} points, got {p.shape[0]}")
    b = np.sum(p**2, axis=1)
    if center_on_axis:
        a = np.column_stack([2.0 * p[:, 2], np.ones(len(p))])
        (cz, k), *_ = np.linalg.lstsq(a, b, rcond=None)
        c0 = np.array([cz])
        r0 = math.sqrt(max(k + cz**2, 0.0))
    else:
        a = np.column_stack([2.0 * p, np.ones(len(p))])
        sol, *_ = np.linalg.lstsq(a, b, rcond=None)
        c0 = sol[:3]
        r0 = math.sqrt(max(sol[3] + c0 @ c0, 0.0))

    def centre(v):
        return np.array([0.0, 0.0, v[0]]) if center_on_axis else v[:3]

    def residual(v):
        return np.linalg.norm(p - centre(v), axis=1) - v[-1]

    def jacobian(v):
        diff = p - centre(v)
        dist = np.linalg.norm(diff, axis=1, keepdims=True)
        dc = -diff / dist
        cols = dc[:, 2:3] if center_on_axis else dc
        return np.column_stack([cols, -np.ones(len(p))])

    fit = least_squares(residual, np.concatenate([c0, [r0]]), jac=jacobian, xtol=1e-15,
                        ftol=1e-15, gtol=1e-15)
    c = centre(fit.x)
    rms = float(np.sqrt(np.mean(residual(fit.x) ** 2)))
    return Sphere(tuple(float(v) for v in c), float(abs(fit.x[-1])), rms)


# --------------------------------------------------------------------------- the cornea
class EpitheliumHandling(Enum):
    """How the model's load-bearing cornea (CCT - epithelium thick) is cut from the measured one.

    In all options the model's anterior apex is the origin and its posterior surface passes
    through z = -(load-bearing CCT) on the axis.
    """

    POSTERIOR_SHIFT = "posterior_shift"
    """The anterior surface is the measured (epithelial) one; the posterior surface, with its
    measured shape, moves anteriorly by the epithelial thickness.  The model's SimK is the
    measured SimK.  Default: our reading of the paper, whose pre-op model SimK matches Pentacam
    within +0.10 D, which an anterior offset (next option, ~ +0.28 D) would not give."""
    ANTERIOR_OFFSET = "anterior_offset"
    """The anterior surface moves: it becomes the measured one offset inward along its normal by
    the epithelial thickness (the stromal surface under a uniform epithelium,
    :class:`OffsetSurface`); the posterior keeps its measured place relative to it; the model is
    then translated so the stromal apex is the origin.  Steeper than measured by about
    337.5 d / R^2 D."""
    NONE = "none"
    """No epithelium removed: the full measured CCT is load-bearing."""


@dataclass(frozen=True, eq=False)
class CorneaSurfaces:
    """The model's two surfaces and how they were made.

    Attributes
    ----------
    anterior, posterior : Surface
        z(x, y) [mm]; ``anterior(0, 0) == 0``, ``posterior(0, 0) == -central_thickness_mm``.
    limbus_radius_mm : float
        Radius of the limbus circle r = limbus_radius_mm bounding the model in (x, y).
    central_thickness_mm : float
        Load-bearing central thickness [mm] (CCT - epithelium, or CCT with ``NONE``).
    epithelium : EpitheliumHandling
        Which surface moved.
    epithelium_thickness_um : float
        The thickness removed [um] (0 with ``NONE``).
    anterior_is_measured : bool
        Whether ``anterior`` is the measured (Pentacam) surface, i.e. the surface on which a
        SimK comparable with the clinic's is computed.
    join_radius_mm : float or None
        Radius beyond which the surfaces are an :class:`ExtendedSurface` continuation
        (map topography); None when the surfaces are analytic out to the limbus (summary values).
    """

    anterior: Surface
    posterior: Surface
    limbus_radius_mm: float
    central_thickness_mm: float
    epithelium: EpitheliumHandling
    epithelium_thickness_um: float
    anterior_is_measured: bool
    join_radius_mm: float | None = None

    def thickness_mm(self, x, y):
        """Axial (z-direction) thickness anterior(x, y) - posterior(x, y) [mm]."""
        return self.anterior(x, y) - self.posterior(x, y)

    def normal_thickness_mm(self, x, y, iterations=60):
        r"""Thickness along the anterior normal [mm], as pachymetry measures it.

        From the anterior point :math:`\mathbf p = (x, y, z_a(x, y))` along the inward normal
        :math:`-\mathbf n`, the distance s to the posterior surface:
        :math:`p_z - s n_z = z_p(p_x - s n_x, p_y - s n_y)`, solved by bisection on
        [0, axial thickness] (the normal is tilted, so the posterior is met before the axial
        depth on a cornea thickening towards the periphery; 60 halvings, ~1e-18 mm).  On the
        steep periphery the axial thickness is about the normal one over the cosine of the
        surface slope (1.5x at the limbus of an average cornea), so only this one compares
        with peripheral pachymetry.
        """
        x, y = _xy(x, y)
        n = self.anterior.normal(x, y)
        px, py, pz = x, y, self.anterior(x, y)

        def gap(t):
            return (pz - t * n[..., 2]) - self.posterior(px - t * n[..., 0], py - t * n[..., 1])

        lo = np.zeros(x.shape)
        hi = np.asarray(self.thickness_mm(x, y), dtype=float).copy()
        if not np.all(gap(hi) <= 0.0):
            hi = np.where(gap(hi) <= 0.0, hi, 2.0 * hi)  # a thinning periphery
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            inside = gap(mid) > 0.0
            lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
        return 0.5 * (lo + hi)

    def limbal_thickness_mm(self, n=72):
        """Mean :meth:`normal_thickness_mm` over ``n`` points of the limbus circle [mm]."""
        t = np.arange(n) * 2.0 * np.pi / n
        r = self.limbus_radius_mm
        return float(np.mean(self.normal_thickness_mm(r * np.cos(t), r * np.sin(t))))

    def limbus_points(self, n=360):
        """Points (2 n, 3) [mm] on the anterior and posterior limbus circles."""
        t = np.arange(n) * 2.0 * np.pi / n
        x, y = self.limbus_radius_mm * np.cos(t), self.limbus_radius_mm * np.sin(t)
        return np.vstack([np.column_stack([x, y, self.anterior(x, y)]),
                          np.column_stack([x, y, self.posterior(x, y)])])


def _map_surface(data, limbus_radius_mm, label):
    """Measured map surface through the origin, extended C1 to the limbus."""
    raw = GridSurface(data) if isinstance(data, ElevationGrid) else ZernikeSurface(data)
    surf = TranslatedSurface(raw, -float(raw(0.0, 0.0)))
    r0 = 0.5 * data.trusted_diameter_mm
    if r0 >= limbus_radius_mm:
        return surf, None
    base = fit_conic(surf, r0)
    if not np.all(np.isfinite(base(limbus_radius_mm * np.array([1.0, -1.0]), 0.0))):
        raise ValueError(
            f"MapTopography.{label}: the conic fitted to the measured zone (R = "
            f"{base.flat_radius_mm:.3f} mm, Q = {base.flat_q:.3f}) does not reach the limbus "
            f"radius {limbus_radius_mm} mm"
        )
    return ExtendedSurface(surf, base, r0, limbus_radius_mm - r0), r0


def cornea_surfaces(
    topography,
    epithelium=EpitheliumHandling.POSTERIOR_SHIFT,
    epithelium_thickness_um=DEFAULT_EPITHELIUM_THICKNESS_UM,
    limbus_diameter_mm=None,
):
    """The model's anterior and posterior surfaces from an eye's topography.

    Parameters
    ----------
    topography : SummaryTopography or MapTopography
        ``eye.topography``.
    epithelium : EpitheliumHandling
        Which surface moves to make the load-bearing thickness CCT - epithelium (default
        :attr:`EpitheliumHandling.POSTERIOR_SHIFT`, anterior kept as measured).
    epithelium_thickness_um : float
        Epithelial thickness removed [um], in [0, 100]; default
        :data:`DEFAULT_EPITHELIUM_THICKNESS_UM` = 50 (the paper).  Ignored with ``NONE``.
    limbus_diameter_mm : float or None
        Overrides ``topography.limbus_diameter_mm``.

    Returns
    -------
    CorneaSurfaces

    Notes
    -----
    Summary values: the anterior surface is the biconic of :func:`biconic_from_keratometry`
    (K1, K2, flat axis exact at the apex, the topography's anterior Q for both meridians); the
    posterior is the biconic of the topography's posterior radii, axis and Q (population
    defaults, see :class:`~skcornea.eye.SummaryTopography`).  Both conics continue unchanged to
    the limbus.  Maps: each surface is the map (spline or Zernike) translated through its apex
    position, trusted within its measured zone and continued to the limbus by
    :class:`ExtendedSurface` on the conic fitted to that zone.

    Raises
    ------
    ValueError
        If a conic does not reach the limbus (asphericity too positive), if the surfaces touch or
        cross inside the limbus, or if a parameter is out of range.
    """
    if not isinstance(topography, (SummaryTopography, MapTopography)):
        raise ValueError(f"cornea_surfaces: topography = {topography!r} must be a "
                         "SummaryTopography or a MapTopography")
    if not isinstance(epithelium, EpitheliumHandling):
        try:
            epithelium = EpitheliumHandling(epithelium)
        except ValueError:
            allowed = ", ".join(repr(e.value) for e in EpitheliumHandling)
            raise ValueError(f"cornea_surfaces: epithelium = {epithelium!r}: must be an "
                             f"EpitheliumHandling ({allowed})") from None
    t_epi = float(epithelium_thickness_um)
    if not (np.isfinite(t_epi) and 0.0 <= t_epi <= 100.0):
        raise ValueError(f"cornea_surfaces: epithelium_thickness_um = {epithelium_thickness_um!r}"
                         " is outside the allowed range [0, 100] um")
    if epithelium is EpitheliumHandling.NONE:
        t_epi = 0.0
    d_limbus = topography.limbus_diameter_mm if limbus_diameter_mm is None else limbus_diameter_mm
    if not (np.isfinite(d_limbus) and 9.0 <= d_limbus <= 14.0):
        raise ValueError(f"cornea_surfaces: limbus_diameter_mm = {d_limbus!r} is outside the "
                         "allowed range [9, 14] mm")
    r_limbus = 0.5 * float(d_limbus)
    cct_lb = topography.cct_mm - units.um_to_mm(t_epi)

    join = None
    if isinstance(topography, SummaryTopography):
        anterior = biconic_from_keratometry(topography.keratometry, topography.anterior_q)
        posterior = BiconicSurface(
            topography.posterior_flat_radius_mm_resolved,
            topography.posterior_steep_radius_mm_resolved,
            topography.posterior_flat_axis_deg_resolved,
            topography.posterior_q,
            topography.posterior_q,
        )
        for surf, label in ((anterior, "anterior_q"), (posterior, "posterior_q")):
            t = np.linspace(0.0, np.pi, 181)
            z = surf(r_limbus * np.cos(t), r_limbus * np.sin(t))
            if not np.all(np.isfinite(z)):
                raise ValueError(
                    f"SummaryTopography.{label} = {getattr(topography, label)!r}: the conic "
                    f"does not reach the limbus radius {r_limbus} mm (too oblate)"
                )
    else:
        anterior, ja = _map_surface(topography.anterior, r_limbus, "anterior")
        posterior, jp = _map_surface(topography.posterior, r_limbus, "posterior")
        joins = [j for j in (ja, jp) if j is not None]
        join = min(joins) if joins else None

    measured = epithelium is not EpitheliumHandling.ANTERIOR_OFFSET
    if not measured:
        offset = OffsetSurface(anterior, units.um_to_mm(t_epi))
        anterior = TranslatedSurface(offset, -float(offset(0.0, 0.0)))
    posterior = TranslatedSurface(posterior, -cct_lb - float(posterior(0.0, 0.0)))

    result = CorneaSurfaces(anterior, posterior, r_limbus, cct_lb, epithelium, t_epi, measured,
                            join)
    pts = sample_surface(anterior, r_limbus, n_rings=8, n_per_ring=24)
    thick = result.thickness_mm(pts[:, 0], pts[:, 1])
    if not np.all(np.isfinite(thick)) or thick.min() <= 0.0:
        raise ValueError(
            f"cornea_surfaces: the posterior surface touches or crosses the anterior inside the "
            f"limbus (min axial thickness {np.nanmin(thick):.4f} mm); check the posterior radius "
            "and asphericity"
        )
    return result


def summary_topography(topography, zone_diameter_mm=3.0):
    """The summary values of a topography: biconic fits of its two surfaces over a central zone.

    A :class:`~skcornea.eye.SummaryTopography` is returned unchanged.  For a
    :class:`~skcornea.eye.MapTopography` each measured surface (through its apex, as
    :func:`cornea_surfaces` builds it, without epithelium handling) is sampled within the zone
    (:func:`sample_surface`: 12 rings of 36 points) and fitted by
    :func:`skcornea.optics.fit_biconic` (apical radii, axis, asphericities, apex and tilt free;
    Janunts et al. 2015):

    - keratometry: the anterior fit's K1 = 337.5 / R_flat, K2 = 337.5 / R_steep and flat axis;
    - ``anterior_q``, ``posterior_q``: the mean of each fit's two asphericities;
    - ``posterior_radius_mm``: the posterior fit's flat apical radius,
      ``posterior_toricity_mm`` its flat minus steep radius, ``posterior_flat_axis_deg`` its
      flat axis;
    - ``cct_um`` and ``limbus_diameter_mm``: the map topography's.

    This is what a consumer of summary values (e.g. the tonometry estimator,
    :func:`skcornea.tonometry.estimator.geometry_of`) reads of a measured map; the maps'
    higher-order shape beyond a biconic is not kept.

    Parameters
    ----------
    topography : SummaryTopography or MapTopography
    zone_diameter_mm : float
        Diameter of the fitted central zone [mm], in (0, 8]; default 3 mm (the keratometric
        zone of the paper's SimK, Sect. 2.5).  It must lie within both maps' trusted zones.

    Returns
    -------
    SummaryTopography
    """
    if isinstance(topography, SummaryTopography):
        return topography
    if not isinstance(topography, MapTopography):
        raise ValueError(f"summary_topography: topography = {topography!r} must be a "
                         "SummaryTopography or a MapTopography")
    d = float(zone_diameter_mm)
    if not (np.isfinite(d) and 0.0 < d <= 8.0):
        raise ValueError(f"summary_topography: zone_diameter_mm = {zone_diameter_mm!r} is "
                         "outside the allowed range (0, 8] mm")
    for label in ("anterior", "posterior"):
        trusted = getattr(topography, label).trusted_diameter_mm
        if d > trusted:
            raise ValueError(f"summary_topography: zone_diameter_mm = {d:g} exceeds the "
                             f"{label} map's trusted_diameter_mm = {trusted:g}")
    surfaces = cornea_surfaces(topography, epithelium=EpitheliumHandling.NONE)
    anterior = optics.fit_biconic(sample_surface(surfaces.anterior, 0.5 * d),
                                  zone_diameter_mm=d)
    points = sample_surface(surfaces.posterior, 0.5 * d)
    points[:, 2] += surfaces.central_thickness_mm  # its apex at the origin, as fit_biconic expects
    posterior = optics.fit_biconic(points, zone_diameter_mm=d)
    return SummaryTopography(
        keratometry=Keratometry(anterior.k1_d, anterior.k2_d, anterior.flat_axis_deg),
        cct_um=topography.cct_um,
        anterior_q=0.5 * (anterior.qx + anterior.qy),
        posterior_radius_mm=posterior.rx_mm,
        posterior_q=0.5 * (posterior.qx + posterior.qy),
        posterior_toricity_mm=posterior.rx_mm - posterior.ry_mm,
        posterior_flat_axis_deg=posterior.axis_deg,
        limbus_diameter_mm=topography.limbus_diameter_mm,
    )
