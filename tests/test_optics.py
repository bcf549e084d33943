"""Tests of skcornea.optics: biconic SimK, Zernike maps, sagittal ring keratometry.

Run with ``pytest -s tests/test_optics.py`` to see the figures (K and axis errors, noise)."""

import numpy as np
import pytest

from skcornea import optics
from skcornea.units import radius_mm_to_power_d

K = radius_mm_to_power_d


def grid(half_width_mm=1.7, step_mm=0.05):
    g = np.arange(-half_width_mm, half_width_mm + 1e-9, step_mm)
    x, y = np.meshgrid(g, g)
    return x.ravel(), y.ravel()


# ------------------------------------------------------------------------------- forward model

def test_biconic_sag_sphere_and_conic_closed_forms():
    """Sphere: s = R - sqrt(R^2 - r^2); conic: s = r^2 / (R + sqrt(R^2 - (1+Q) r^2))."""
    r = np.linspace(0.0, 2.0, 21)
    th = 0.7
    x, y = r * np.cos(th), r * np.sin(th)
    np.testing.assert_allclose(optics.biconic_sag(x, y, 7.8, 7.8), 7.8 - np.sqrt(7.8**2 - r**2),
                               rtol=0, atol=1e-13)
    q = -0.25
    np.testing.assert_allclose(optics.biconic_sag(x, y, 7.6, 7.6, q, q, 33.0),
                               r**2 / (7.6 + np.sqrt(7.6**2 - (1 + q) * r**2)), atol=1e-13)
    # along x' the sag is the conic of (Rx, Qx), along y' that of (Ry, Qy)
    a = np.deg2rad(30.0)
    sx = optics.biconic_sag(np.cos(a), np.sin(a), 7.9, 7.5, -0.3, 0.2, 30.0)
    sy = optics.biconic_sag(-np.sin(a), np.cos(a), 7.9, 7.5, -0.3, 0.2, 30.0)
    assert sx == pytest.approx(1 / (7.9 + np.sqrt(7.9**2 - 0.7)), abs=1e-14)
    assert sy == pytest.approx(1 / (7.5 + np.sqrt(7.5**2 - 1.2)), abs=1e-14)


def test_biconic_points_is_convex_toward_plus_z():
    x, y = grid(1.5, 0.5)
    p = optics.biconic_points(x, y, 7.8, 7.6)
    assert p[:, 2].max() == pytest.approx(0.0, abs=1e-15)
    assert (p[np.hypot(x, y) > 0, 2] < 0).all()


# ------------------------------------------------------------------------------- biconic fit

def projected_axis_deg(axis_deg, tilt_deg):
    """The flat meridian of a biconic tilted by R_y(b) R_x(a), seen on the x-y plane."""
    a, b = np.deg2rad(tilt_deg)
    rot_x = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    rot_y = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    t = np.deg2rad(axis_deg)
    d = rot_y @ rot_x @ np.array([np.cos(t), np.sin(t), 0.0])
    return np.rad2deg(np.arctan2(d[1], d[0])) % 180.0


CASES = [
    # rx, ry, qx, qy, flat axis, apex, tilt
    (7.90, 7.60, -0.20, -0.10, 23.0, (0.0, 0.0, 0.0), (0.0, 0.0)),
    (7.90, 7.60, -0.20, -0.10, 23.0, (0.05, -0.03, 0.002), (1.0, -0.7)),
    (7.70, 337.5 / (K(7.70) + 0.25), 0.30, -0.50, 150.0, (0.10, 0.10, 0.0), (2.0, 2.0)),
    (8.10, 7.20, 0.0, 0.0, 91.0, (-0.08, 0.04, -0.001), (-1.5, 0.5)),
    (7.80, 7.80, -0.20, -0.20, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0)),
]


@pytest.mark.parametrize("case", CASES)
def test_biconic_fit_recovers_known_parameters(case):
    rx, ry, qx, qy, axis, apex, tilt = case
    x, y = grid()
    fit = optics.fit_biconic(optics.biconic_points(x, y, rx, ry, qx, qy, axis, apex, tilt))
    k1, k2 = K(rx), K(ry)
    dk1, dk2 = fit.k1_d - k1, fit.k2_d - k2
    dax = (fit.flat_axis_deg - projected_axis_deg(axis, tilt) + 90.0) % 180.0 - 90.0
    print(f"\nbiconic recovery cyl={k2 - k1:.3f} D: dK1={dk1:.2e} D dK2={dk2:.2e} D "
          f"dKm={fit.km_d - 0.5 * (k1 + k2):.2e} D daxis={dax:.2e} deg, "
          f"apex={np.round(fit.apex_mm, 6)}, tilt={np.round(fit.tilt_deg, 6)} deg, "
          f"n={fit.n_points}, rms={fit.rms_residual_um:.1e} um")
    assert abs(dk1) < 1e-3 and abs(dk2) < 1e-3
    assert fit.cylinder_d >= 0
    assert 0.0 <= fit.flat_axis_deg < 180.0
    if k2 - k1 >= 0.25 - 1e-12:
        assert abs(dax) < 0.1
        assert fit.qx == pytest.approx(qx, abs=1e-4) and fit.qy == pytest.approx(qy, abs=1e-4)
        np.testing.assert_allclose(fit.apex_mm, apex, atol=1e-6)
        np.testing.assert_allclose(fit.tilt_deg, tilt, atol=1e-4)
    assert fit.rms_residual_um < 1e-6


def test_biconic_fit_rotation_consistency():
    """Rotating the surface about z by g moves the flat axis by g and leaves K unchanged."""
    x, y = grid()
    p = optics.biconic_points(x, y, 7.95, 7.65, -0.15, -0.3, 12.0, (0.03, 0.0, 0.0), (0.5, 0.0))
    ref = optics.fit_biconic(p)
    worst = 0.0
    for g in (37.0, 90.0, 171.0, -64.0):
        c, s = np.cos(np.deg2rad(g)), np.sin(np.deg2rad(g))
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        f = optics.fit_biconic(p @ rot.T)
        dax = (f.flat_axis_deg - (ref.flat_axis_deg + g) + 90.0) % 180.0 - 90.0
        assert abs(dax) < 1e-6
        assert f.k1_d == pytest.approx(ref.k1_d, abs=1e-8)
        assert f.k2_d == pytest.approx(ref.k2_d, abs=1e-8)
        worst = max(worst, abs(dax))
    print(f"\nrotation consistency: worst axis deviation {worst:.1e} deg")


def test_biconic_fit_noise_half_micron():
    """0.5 um RMS height noise on a 0.1 mm grid (about 700 points in the 3 mm zone)."""
    rng = np.random.default_rng(20260101)
    rx, ry, qx, qy, axis = 7.90, 7.60, -0.20, -0.10, 23.0
    k1, k2 = K(rx), K(ry)
    x, y = grid(1.6, 0.1)
    clean = optics.biconic_points(x, y, rx, ry, qx, qy, axis)
    out = {}
    for label, opts in (("full (apex, tilt, Q)", {}), ("apex, Q; no tilt", {"fit_tilt": False})):
        err = []
        for _ in range(20):
            p = clean.copy()
            p[:, 2] += rng.normal(0.0, 0.5e-3, p.shape[0])
            f = optics.fit_biconic(p, **opts)
            err.append([f.k1_d - k1, f.k2_d - k2, f.km_d - 0.5 * (k1 + k2),
                        f.cylinder_d - (k2 - k1),
                        (f.flat_axis_deg - axis + 90.0) % 180.0 - 90.0])
        err = np.array(err)
        rms, bias = np.sqrt((err**2).mean(axis=0)), err.mean(axis=0)
        out[label] = rms
        print(f"\nnoise 0.5 um RMS, {f.n_points} points, fit {label}: RMS error "
              f"K1 {rms[0]:.3f} D, K2 {rms[1]:.3f} D, Km {rms[2]:.3f} D, cyl {rms[3]:.3f} D, "
              f"axis {rms[4]:.2f} deg; mean Km error {bias[2]:+.3f} D")
        assert rms[2] < 0.15 and abs(bias[2]) < 0.06
        assert rms[4] < 1.5
    assert np.isfinite(out["full (apex, tilt, Q)"]).all()


def _perturbed_surface(x, y, eps=3e-4):
    """A biconic plus terms it cannot represent (secondary astigmatism and coma, ~1-2 um)."""
    p = optics.biconic_points(x, y, 7.9, 7.6, -0.2, -0.1, 23.0)
    r2 = x**2 + y**2
    p[:, 2] += eps * (x**2 - y**2) * r2 + 2 * eps * x * r2
    return p


def test_biconic_fit_area_weights_remove_node_density_bias():
    """A polar sampling (density ~ 1/r) with its cell areas as weights gives the fit of a dense
    uniform sampling; without the weights the centre is over-weighted and the fit is biased."""
    x, y = grid(1.6, 0.02)
    ref = optics.fit_biconic(_perturbed_surface(x, y))
    nr, nth, rmax = 40, 72, 1.6
    dr = rmax / nr
    r, th = np.meshgrid((np.arange(nr) + 0.5) * dr, np.arange(nth) * 2 * np.pi / nth)
    area = (r * dr * 2 * np.pi / nth).ravel()
    p = _perturbed_surface((r * np.cos(th)).ravel(), (r * np.sin(th)).ravel())
    fw = optics.fit_biconic(p, area)
    fu = optics.fit_biconic(p)
    dkm_w, dkm_u = fw.km_d - ref.km_d, fu.km_d - ref.km_d
    dcyl_w, dcyl_u = fw.cylinder_d - ref.cylinder_d, fu.cylinder_d - ref.cylinder_d
    print(f"\narea weights: Km - Km_uniform = {dkm_w:+.4f} D weighted, {dkm_u:+.4f} D unweighted;"
          f" cyl: {dcyl_w:+.4f} D weighted, {dcyl_u:+.4f} D unweighted")
    assert abs(dkm_w) < 0.25 * abs(dkm_u)
    assert abs(dcyl_w) < 0.25 * abs(dcyl_u)
    # weights are relative: scaling them changes nothing
    f2 = optics.fit_biconic(p, 1e3 * area)
    assert f2.km_d == pytest.approx(fw.km_d, abs=1e-5)


def test_biconic_fit_options_hold_parameters():
    x, y = grid(1.6, 0.1)
    p = optics.biconic_points(x, y, 7.8, 7.5, 0.0, 0.0, 60.0)
    f = optics.fit_biconic(p, fit_asphericity=False, fit_apex=False, fit_tilt=False)
    assert (f.qx, f.qy, f.apex_mm, f.tilt_deg) == (0.0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0))
    assert f.k1_d == pytest.approx(K(7.8), abs=1e-6) and f.k2_d == pytest.approx(K(7.5), abs=1e-6)
    assert f.flat_axis_deg == pytest.approx(60.0, abs=1e-6)


def test_biconic_fit_bad_input():
    x, y = grid(1.6, 0.1)
    p = optics.biconic_points(x, y, 7.8, 7.6)
    with pytest.raises(ValueError, match=r"too few points in the 3 mm zone for the biconic fit: "
                       r"got \d+, need at least 30"):
        optics.fit_biconic(optics.biconic_points(*grid(1.6, 0.8), 7.8, 7.6))
    with pytest.raises(ValueError, match=r"min_points = 4: allowed >= 11"):
        optics.fit_biconic(p, min_points=4)
    with pytest.raises(ValueError, match=r"zone_diameter_mm = 20.0 is out of range: allowed \(0, 12"):
        optics.fit_biconic(p, zone_diameter_mm=20.0)
    with pytest.raises(ValueError, match="zone_diameter_mm = 4 is larger than the data"):
        optics.fit_biconic(p, zone_diameter_mm=4.0)
    with pytest.raises(ValueError, match="zone_diameter_mm"):
        optics.fit_biconic(p, zone_diameter_mm=-3.0)
    bad = p.copy()
    bad[5, 2] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        optics.fit_biconic(bad)
    with pytest.raises(ValueError, match="shape"):
        optics.fit_biconic(p[:, :2])
    with pytest.raises(ValueError, match="weights"):
        optics.fit_biconic(p, np.ones(3))
    with pytest.raises(ValueError, match="weights must be >= 0"):
        optics.fit_biconic(p, -np.ones(p.shape[0]))
    with pytest.raises(ValueError, match="convex"):
        optics.fit_biconic(p * np.array([1.0, 1.0, -1.0]))


# ------------------------------------------------------------------------------- Zernike

def test_zernike_osa_ansi_indices():
    expected = [(0, 0), (1, -1), (1, 1), (2, -2), (2, 0), (2, 2), (3, -3), (3, -1), (3, 1),
                (3, 3), (4, -4), (4, -2), (4, 0), (4, 2), (4, 4)]
    assert [optics.zernike_nm(j) for j in range(15)] == expected
    assert [optics.zernike_j(n, m) for n, m in expected] == list(range(15))
    with pytest.raises(ValueError):
        optics.zernike_j(3, 2)


def test_zernike_explicit_terms():
    """ANSI Z80.28 table: Z1 = 2 rho sin, Z4 = sqrt3 (2 rho^2 - 1), Z5 = sqrt6 rho^2 cos 2,
    Z7 = sqrt8 (3 rho^3 - 2 rho) sin, Z12 = sqrt5 (6 rho^4 - 6 rho^2 + 1)."""
    rng = np.random.default_rng(1)
    rho, th = np.sqrt(rng.random(50)), 2 * np.pi * rng.random(50)
    a = 2.5
    z = optics.zernike_basis(a * rho * np.cos(th), a * rho * np.sin(th), a, 4)
    np.testing.assert_allclose(z[:, 1], 2 * rho * np.sin(th), atol=1e-12)
    np.testing.assert_allclose(z[:, 4], np.sqrt(3) * (2 * rho**2 - 1), atol=1e-12)
    np.testing.assert_allclose(z[:, 5], np.sqrt(6) * rho**2 * np.cos(2 * th), atol=1e-12)
    np.testing.assert_allclose(z[:, 7], np.sqrt(8) * (3 * rho**3 - 2 * rho) * np.sin(th),
                               atol=1e-12)
    np.testing.assert_allclose(z[:, 12], np.sqrt(5) * (6 * rho**4 - 6 * rho**2 + 1), atol=1e-12)


def test_zernike_orthonormal_on_the_disk():
    """(1/pi) int Z_j Z_k dA = delta_jk by Gauss-Legendre in r and the trapezoid rule in theta."""
    n_max = 8
    xg, wg = np.polynomial.legendre.leggauss(20)
    r, wr = 0.5 * (xg + 1), 0.5 * wg
    th = np.arange(40) * 2 * np.pi / 40
    rr, tt = np.meshgrid(r, th)
    w = (wr[None, :] * rr * (2 * np.pi / 40)).ravel()
    z = optics.zernike_basis((rr * np.cos(tt)).ravel(), (rr * np.sin(tt)).ravel(), 1.0, n_max)
    gram = (z * w[:, None]).T @ z / np.pi
    np.testing.assert_allclose(gram, np.eye(z.shape[1]), atol=1e-12)


def test_zernike_round_trip_and_gradient():
    rng = np.random.default_rng(7)
    a, n_max = 2.0, 6
    c = rng.normal(0.0, 1e-3, (n_max + 1) * (n_max + 2) // 2)
    x, y = grid(2.1, 0.05)
    z = optics.zernike_eval(c, x, y, a)
    fit = optics.fit_zernike(np.column_stack([x, y, z]), a, n_max)
    print(f"\nZernike round trip: max |dc| = {np.abs(fit.coefficients_mm - c).max():.1e} mm")
    np.testing.assert_allclose(fit.coefficients_mm, c, atol=1e-14)
    assert fit.rms_residual_um < 1e-9
    xs, ys = rng.uniform(-1.3, 1.3, 30), rng.uniform(-1.3, 1.3, 30)
    gx, gy = fit.gradient(xs, ys)
    h = 1e-6
    np.testing.assert_allclose(gx, (fit.z_mm(xs + h, ys) - fit.z_mm(xs - h, ys)) / (2 * h),
                               atol=1e-8)
    np.testing.assert_allclose(gy, (fit.z_mm(xs, ys + h) - fit.z_mm(xs, ys - h)) / (2 * h),
                               atol=1e-8)


def test_zernike_bad_input():
    x, y = grid(1.0, 0.1)
    p = np.column_stack([x, y, 0 * x])
    with pytest.raises(ValueError, match="larger than the data"):
        optics.fit_zernike(p, 2.0)
    with pytest.raises(ValueError, match="n_max"):
        optics.fit_zernike(p, 1.0, n_max=40)
    with pytest.raises(ValueError, match="radius_mm"):
        optics.fit_zernike(p, 0.0)
    with pytest.raises(ValueError, match="coefficients"):
        optics.zernike_eval(np.ones(4), x, y, 1.0)
    # too few points in the zone: the count and the minimum (the number of terms, n_max = 6: 28)
    sparse = np.column_stack([*grid(1.0, 0.4), np.zeros(grid(1.0, 0.4)[0].size)])
    with pytest.raises(ValueError, match=r"too few points in the 2 mm zone for the Zernike fit: "
                       r"got \d+, need at least 56"):
        optics.fit_zernike(sparse, 1.0)
    with pytest.raises(ValueError, match=r"min_points = 3: allowed >= 28"):
        optics.fit_zernike(p, 1.0, min_points=3)
    bad = p.copy()
    bad[0, 0] = np.inf
    with pytest.raises(ValueError, match="points has 1 non-finite rows"):
        optics.fit_zernike(bad, 1.0)
    w = np.ones(p.shape[0])
    w[3] = np.nan
    with pytest.raises(ValueError, match="weights has 1 non-finite values: allowed finite"):
        optics.fit_zernike(p, 1.0, weights=w)


# ------------------------------------------------------------------------------- sagittal ring

def test_sagittal_ring_sphere_conic_and_biconic():
    x, y = grid(2.2, 0.05)
    sph = optics.sagittal_ring_keratometry(optics.biconic_points(x, y, 7.8, 7.8))
    assert sph.keratometry.km_d == pytest.approx(K(7.8), abs=1e-5)
    assert sph.keratometry.cylinder_d < 1e-5
    # conic: sagittal radius sqrt(R^2 - Q r^2) at r = 1.5 mm
    q = -0.2
    con = optics.sagittal_ring_keratometry(optics.biconic_points(x, y, 7.8, 7.8, q, q))
    assert con.keratometry.km_d == pytest.approx(K(np.sqrt(7.8**2 - q * 1.5**2)), abs=1e-5)
    # biconic: the ring's harmonic phase is the biconic's axis (D2 symmetry)
    pb = optics.biconic_points(x, y, 7.9, 7.6, -0.2, -0.2, 23.0)
    ring = optics.sagittal_ring_keratometry(pb).keratometry
    bic = optics.fit_biconic(pb)
    assert ring.flat_axis_deg == pytest.approx(23.0, abs=1e-3)
    print(f"\nsame surface (R 7.9/7.6, Q -0.2): biconic SimK Km {bic.km_d:.3f} cyl "
          f"{bic.cylinder_d:.3f} D; sagittal 3 mm ring Km {ring.km_d:.3f} cyl "
          f"{ring.cylinder_d:.3f} D (difference Km {ring.km_d - bic.km_d:+.3f} D)")
    assert ring.km_d < bic.km_d  # prolate: the ring is flatter than the apex
    assert ring.cylinder_d == pytest.approx(bic.cylinder_d, abs=0.1)


def test_sagittal_ring_bad_input():
    x, y = grid(1.6, 0.05)
    p = optics.biconic_points(x, y, 7.8, 7.8)
    with pytest.raises(ValueError, match="larger than the data"):
        optics.sagittal_ring_keratometry(p)  # default fit disk 4 mm > data
    with pytest.raises(ValueError, match="fit_diameter_mm"):
        optics.sagittal_ring_keratometry(p, fit_diameter_mm=2.0)
    with pytest.raises(ValueError, match=r"ring_diameter_mm = 0.0 is out of range: allowed \(0, 12"):
        optics.sagittal_ring_keratometry(p, ring_diameter_mm=0.0, fit_diameter_mm=3.0)
    bad = p.copy()
    bad[7, 2] = np.nan
    with pytest.raises(ValueError, match="points has 1 non-finite rows"):
        optics.sagittal_ring_keratometry(bad, fit_diameter_mm=3.0)
    r = optics.sagittal_ring_keratometry(p, fit_diameter_mm=3.0)
    assert r.keratometry.km_d == pytest.approx(K(7.8), abs=1e-4)


def test_zone_coverage_uses_the_local_point_spacing():
    """A mesh graded elsewhere (a dense ring at r = 3.2-3.6 mm, as along a SMILE cap rim) must
    not shrink the coverage allowance at the 3 mm zone's rim, where the data are coarse; data
    that stop short of the rim still fail."""
    rng = np.random.default_rng(7)
    x, y = grid(2.0, 0.13)
    coarse = np.column_stack([x.ravel(), y.ravel()]) + 0.03 * rng.standard_normal((x.size, 2))
    r = rng.uniform(3.2, 3.6, 6000)
    t = rng.uniform(0, 2 * np.pi, 6000)
    ring = np.column_stack([r * np.cos(t), r * np.sin(t)])
    xy = np.vstack([coarse, ring])
    p = optics.biconic_points(xy[:, 0], xy[:, 1], 7.8, 7.6)
    f = optics.fit_biconic(p)
    print(f"\ncoarse zone + dense ring: K1 {f.k1_d:.4f} D, K2 {f.k2_d:.4f} D")
    assert f.k1_d == pytest.approx(337.5 / 7.8, abs=1e-6)
    short = np.hypot(xy[:, 0], xy[:, 1])
    keep = (short < 1.25) | (short > 3.0)
    with pytest.raises(ValueError, match="larger than the data"):
        optics.fit_biconic(p[keep])
