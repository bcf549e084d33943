r"""What the Corvis ST reports, from a simulated (or any) sequence of corneal profiles.

Conventions (as the device): times in ms from the start of the recording; the apex
deformation is positive inward (towards the eye), :math:`d(t) = -(z_{apex}(t) - z_{apex}(0))`
[mm]; the apex velocity is positive inward [m/s] (1 mm/ms = 1 m/s).

- **time of maximum velocity**: the time of the largest inward apex velocity, refined between
  frames by the vertex of the parabola through the largest sample and its two neighbours
  (the frame interval of 0.231 ms would otherwise quantise wIOP by ~0.8 mmHg); the velocity
  is the central difference of the deformation by default, or a Savitzky-Golay derivative
  (:func:`apex_velocity`, ``velocity_smoothing_frames``) for a noisy measured film;
- **deformation amplitude**: the largest inward apex displacement, and the **highest
  concavity time** at which it occurs (parabolic refinement likewise).  The model has no
  whole-eye motion, so this is also the deflection amplitude;
- **applanation times**: an applanation is where the central anterior profile is flat.
  Here: the second-order coefficient :math:`c_2(t)` of the least-squares parabola
  :math:`z = c_0 + c_1 x + c_2 x^2` through the deformed anterior profile within
  ``fit_half_width_mm`` of the apex changes sign; convex (:math:`c_2 < 0`) to concave is the
  first applanation, concave back to convex the second, the crossing times interpolated
  linearly between frames.  (The device detects the longest flat segment of the edge; both
  are zero-curvature criteria at the apex [definition of this module].)
"""

from dataclasses import dataclass, asdict

import numpy as np
from scipy.spatial import Delaunay
import scipy.sparse as sp

__all__ = ["SurfaceSampler", "AirPuffObservables", "extract_observables", "apex_velocity",
           "peak_time",
           "apex_curvature_coefficient", "cumulative_work", "work_balance_time"]


class SurfaceSampler:
    """Interpolate a surface's displacement at fixed reference (x, y) points.

    Linear interpolation on the Delaunay triangulation of the surface's P2 nodes (vertices and
    edge nodes) projected on the (x, y) plane, built once as a sparse matrix.

    Parameters
    ----------
    reference_mm : ndarray, shape (3, n_nodes)
        Reference coordinates of all nodes.
    nodes : array of int
        The surface's nodes (must project one-to-one on (x, y), as the corneal surfaces do).
    points_xy_mm : ndarray, shape (n_points, 2)
        Where to sample (inside the surface's projection).
    """

    def __init__(self, reference_mm, nodes, points_xy_mm):
        nodes = np.asarray(nodes)
        X = np.asarray(reference_mm, dtype=float)
        pts = np.atleast_2d(np.asarray(points_xy_mm, dtype=float))
        tri = Delaunay(X[:2, nodes].T)
        simplex = tri.find_simplex(pts)
        if np.any(simplex < 0):
            bad = pts[simplex < 0][0]
            raise ValueError(f"sample point ({bad[0]:.4g}, {bad[1]:.4g}) mm is outside the"
                             " surface's projection")
        T = tri.transform[simplex]  # (n, 3, 3)
        b = np.einsum("nij,nj->ni", T[:, :2], pts - T[:, 2])
        bary = np.column_stack([b, 1.0 - b.sum(axis=1)])
        cols = nodes[tri.simplices[simplex]]
        rows = np.repeat(np.arange(len(pts)), 3)
        self.W = sp.csr_matrix((bary.ravel(), (rows, cols.ravel())),
                               shape=(len(pts), X.shape[1]))
        self.reference = self.W @ X.T  # (n, 3)
        self.points_xy_mm = pts

    def displacement(self, u):
        """Interpolated displacement (n_points, 3) of a full dof vector u (3 n + c)."""
        return self.W @ np.asarray(u).reshape(-1, 3)

    def positions(self, u):
        """Interpolated current positions X + u, (n_points, 3) [mm]."""
        return self.reference + self.displacement(u)


@dataclass(frozen=True)
class AirPuffObservables:
    """Device observables of one air-puff sequence (None where the event does not occur).

    Attributes
    ----------
    time_max_velocity_ms : float
        Time of maximum inward apex velocity [ms] (the input of wIOP, Eq. 1).
    max_velocity_m_per_s : float
        That velocity [m/s].
    deformation_amplitude_mm : float
        Largest inward apex displacement [mm].
    highest_concavity_time_ms : float
    first_applanation_time_ms, second_applanation_time_ms : float or None
    first_applanation_velocity_m_per_s, second_applanation_velocity_m_per_s : float or None
        Apex velocity at the applanations (inward positive) [m/s].
    """

    time_max_velocity_ms: float
    max_velocity_m_per_s: float
    deformation_amplitude_mm: float
    highest_concavity_time_ms: float
    first_applanation_time_ms: float = None
    second_applanation_time_ms: float = None
    first_applanation_velocity_m_per_s: float = None
    second_applanation_velocity_m_per_s: float = None

    def to_dict(self):
        return asdict(self)


def peak_time(times, values):
    """Time and value of the maximum of uniformly sampled ``values``, refined by a parabola.

    The vertex of the parabola through the largest sample and its neighbours (the sample
    itself at either end of the series).
    """
    t = np.asarray(times, dtype=float)
    y = np.asarray(values, dtype=float)
    k = int(np.argmax(y))
    if k == 0 or k == len(y) - 1:
        return float(t[k]), float(y[k])
    y0, y1, y2 = y[k - 1], y[k], y[k + 1]
    den = y0 - 2.0 * y1 + y2
    if den >= 0:
        return float(t[k]), float(y1)
    delta = 0.5 * (y0 - y2) / den
    h = 0.5 * (t[k + 1] - t[k - 1])
    return float(t[k] + delta * h), float(y1 - 0.25 * (y0 - y2) * delta)


def _crossings(times, c):
    """Times where c crosses zero upwards and downwards (linear interpolation)."""
    up, down = [], []
    for k in range(len(c) - 1):
        a, b = c[k], c[k + 1]
        if a < 0 <= b or a <= 0 < b:
            s = a / (a - b) if a != b else 0.0
            up.append(times[k] + s * (times[k + 1] - times[k]))
        elif a > 0 >= b or a >= 0 > b:
            s = a / (a - b) if a != b else 0.0
            down.append(times[k] + s * (times[k + 1] - times[k]))
    return up, down


def cumulative_work(times_ms, power):
    """Cumulative work [mJ] of a power [mW = N mm/s] sampled at ``times_ms`` (trapezoidal
    rule), 0 at the first time."""
    t = 1e-3 * np.asarray(times_ms, dtype=float)
    p = np.asarray(power, dtype=float)
    if p.shape != t.shape:
        raise ValueError(f"power has shape {p.shape}, expected {t.shape} (one value per time)")
    return np.concatenate([[0.0], np.cumsum(0.5 * (p[1:] + p[:-1]) * np.diff(t))])


def work_balance_time(times_ms, air_work_mj, iop_work_mj):
    r"""First time after the start at which the air's work catches up with the IOP's.

    The energetic criterion behind Eq. (1) (the paper, Sect. 2.3, after its ref. [25], most
    likely the group's "Non-contact tonometry: predicting intraocular pressure using a
    material-corneal thickness-independent methodology", Front Bioeng Biotechnol 12:1406870,
    2024; the paper's text has no reference list): on the anterior surface, the work of the air
    puff :math:`W_{air}(t) = \int_0^t \int p_{air}\, v_n\, da\, dt'` and the work of the IOP
    :math:`W_{IOP}(t) = \int_0^t P\, \dot V_{ant}\, dt'` (P the IOP, :math:`\dot V_{ant}` the
    volume rate swept inward by the anterior surface) intersect at the "equilibrium" instant,
    which the group's FSI simulations identified with the time of maximum apex velocity.  The
    IOP does more work at first (the air pressure is low when the motion starts), so the
    difference :math:`W_{air} - W_{IOP}` first falls below zero; the returned time is its
    first upward zero crossing after the first sample (linear interpolation between samples).

    Parameters
    ----------
    times_ms : array_like (n,)
    air_work_mj, iop_work_mj : array_like (n,)
        Cumulative works [mJ] (:func:`cumulative_work`), 0 at the first time.

    Returns
    -------
    float or None
        The crossing time [ms]; None if the difference never crosses zero upwards.
    """
    t = np.asarray(times_ms, dtype=float)
    d = np.asarray(air_work_mj, dtype=float) - np.asarray(iop_work_mj, dtype=float)
    if d.shape != t.shape or t.ndim != 1 or len(t) < 3:
        raise ValueError(f"times_ms and the works must be 1-D of the same length >= 3 (got"
                         f" {t.shape} and {d.shape})")
    up, _ = _crossings(t[1:], d[1:])
    return float(up[0]) if up else None


def apex_curvature_coefficient(x_mm, z_mm, apex_x_mm=0.0, fit_half_width_mm=1.0):
    """c2 of the least-squares parabola z = c0 + c1 x + c2 x^2 within the fit window."""
    x = np.asarray(x_mm, dtype=float) - apex_x_mm
    m = np.abs(x) <= fit_half_width_mm
    if m.sum() < 3:
        raise ValueError(f"fewer than 3 profile points within fit_half_width_mm ="
                         f" {fit_half_width_mm} mm of the apex")
    A = np.column_stack([np.ones(m.sum()), x[m], x[m] ** 2])
    return float(np.linalg.lstsq(A, np.asarray(z_mm, dtype=float)[m], rcond=None)[0][2])


def apex_velocity(times_ms, apex_deformation_mm, smoothing_frames=0):
    r"""Inward apex velocity [m/s] of a sampled deformation [mm] at uniform times [ms].

    ``smoothing_frames = 0`` (default): central differences (one-sided at the ends,
    ``numpy.gradient``), exact for quadratics and free of bias on a smooth simulated sequence.
    An odd ``smoothing_frames`` N >= 5: the derivative of the least-squares quadratic over N
    frames centred on each frame (Savitzky & Golay, Anal Chem 36, 1964;
    ``scipy.signal.savgol_filter`` with ``polyorder=2, deriv=1``; the ends fitted on the first
    and last N frames).  Its centre weights are :math:`k / \sum k^2` (k = -(N-1)/2 ..
    (N-1)/2), so away from the ends white noise of SD :math:`\sigma` on the deformation
    reaches the velocity with SD :math:`\sigma \sqrt{12 / (N (N^2 - 1))} / \Delta t`,
    against :math:`\sigma / (\sqrt 2 \Delta t)` for central differences:
    :math:`\sqrt{N (N^2 - 1) / 24}` times less (2.2 for N = 5, 19.6 for N = 21), at a bias that
    grows with N where the deformation's third derivative is large.  Which filter the Corvis
    ST itself applies is not known to this package.
    """
    from scipy.signal import savgol_filter

    t = np.asarray(times_ms, dtype=float)
    d = np.asarray(apex_deformation_mm, dtype=float)
    n = int(smoothing_frames)
    if n != smoothing_frames or n < 0 or (n and (n < 5 or n % 2 == 0 or n > len(t))):
        raise ValueError(f"velocity_smoothing_frames = {smoothing_frames!r}: allowed 0 (central"
                         f" differences) or an odd number of frames from 5 to {len(t)}")
    if n == 0:
        return np.gradient(d, t)
    return savgol_filter(d, n, 2, deriv=1, delta=float(np.mean(np.diff(t))), mode="interp")


def extract_observables(times_ms, apex_deformation_mm, apex_velocity_m_per_s=None,
                        profile_x_mm=None, profile_z_mm=None, fit_half_width_mm=1.0,
                        velocity_smoothing_frames=0):
    """Device observables from an apex signal and (optionally) the anterior profiles.

    Parameters
    ----------
    times_ms : array_like, shape (n_frames,)
        Uniform frame times [ms].
    apex_deformation_mm : array_like, shape (n_frames,)
        Inward apex displacement [mm] (0 at the first frame).
    apex_velocity_m_per_s : array_like, optional
        Inward apex velocity [m/s]; default: :func:`apex_velocity` of the deformation.
    profile_x_mm, profile_z_mm : array_like, shape (n_frames, n_points), optional
        Deformed anterior profile along the horizontal meridian, per frame; without them the
        applanation times are None.
    fit_half_width_mm : float
        Half-width of the parabola fit of the applanation criterion [mm].
    velocity_smoothing_frames : int
        :func:`apex_velocity`'s ``smoothing_frames`` (default 0: central differences).

    Returns
    -------
    AirPuffObservables
    """
    t = np.asarray(times_ms, dtype=float)
    d = np.asarray(apex_deformation_mm, dtype=float)
    if t.ndim != 1 or len(t) < 3 or d.shape != t.shape:
        raise ValueError(f"times_ms and apex_deformation_mm must be 1-D of the same length >= 3"
                         f" (got {t.shape} and {d.shape})")
    dt = np.diff(t)
    if np.any(dt <= 0) or np.ptp(dt) > 1e-6 * dt.mean():
        raise ValueError("times_ms must be uniformly spaced and increasing")
    v = apex_velocity(t, d, velocity_smoothing_frames) if apex_velocity_m_per_s is None else (
        np.asarray(apex_velocity_m_per_s, dtype=float))
    if v.shape != t.shape:
        raise ValueError(f"apex_velocity_m_per_s has shape {v.shape}, expected {t.shape}")
    t_v, v_max = peak_time(t, v)
    t_hc, da = peak_time(t, d)
    a1 = a2 = v1 = v2 = None
    if profile_x_mm is not None and profile_z_mm is not None:
        X = np.asarray(profile_x_mm, dtype=float)
        Z = np.asarray(profile_z_mm, dtype=float)
        if X.shape != Z.shape or X.shape[0] != len(t):
            raise ValueError(f"profiles must have shape (n_frames = {len(t)}, n_points); got"
                             f" {X.shape} and {Z.shape}")
        j0 = int(np.argmin(np.abs(X[0])))  # the sample at the apex
        c2 = np.array([apex_curvature_coefficient(X[k], Z[k], X[k, j0], fit_half_width_mm)
                       for k in range(len(t))])
        up, down = _crossings(t, c2)
        if up:
            a1 = float(up[0])
            v1 = float(np.interp(a1, t, v))
            later = [s for s in down if s > a1]
            if later:
                a2 = float(later[0])
                v2 = float(np.interp(a2, t, v))
    return AirPuffObservables(
        time_max_velocity_ms=t_v, max_velocity_m_per_s=v_max, deformation_amplitude_mm=da,
        highest_concavity_time_ms=t_hc, first_applanation_time_ms=a1,
        second_applanation_time_ms=a2, first_applanation_velocity_m_per_s=v1,
        second_applanation_velocity_m_per_s=v2)
