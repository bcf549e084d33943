"""Tests of skcornea.geometry: surfaces, apical SimK, best-fit sphere, limbus extension,
epithelium handling."""

import math

import numpy as np
import pytest

from skcornea.cohort_data import load_cohort, load_eye
from skcornea.eye import (
    ElevationGrid,
    Keratometry,
    MapTopography,
    SummaryTopography,
    ZernikeCoefficients,
)
from skcornea.geometry import (
    BiconicSurface,
    EpitheliumHandling,
    ExtendedSurface,
    GridSurface,
    OffsetSurface,
    TranslatedSurface,
    ZernikeSurface,
    best_fit_sphere,
    biconic_from_keratometry,
    cornea_surfaces,
    fit_conic,
    sample_surface,
)

H_FD = 1e-3  # mm, finite-difference step for apical curvatures


def _apical_hessian(surface, h=H_FD):
    """Hessian of z at the apex by central differences (independent of the surface's code)."""
    f = surface
    z0 = float(f(0.0, 0.0))
    zxx = (float(f(h, 0.0)) - 2 * z0 + float(f(-h, 0.0))) / h**2
    zyy = (float(f(0.0, h)) - 2 * z0 + float(f(0.0, -h))) / h**2
    zxy = (float(f(h, h)) - float(f(h, -h)) - float(f(-h, h)) + float(f(-h, -h))) / (4 * h**2)
    return np.array([[zxx, zxy], [zxy, zyy]])


def _meridian_power_d(surface, angle_deg, h=H_FD):
    """Keratometric power 337.5 * curvature along a meridian, curvature = -z'' at the apex."""
    c, s = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    z = lambda t: float(surface(t * c, t * s))  # noqa: E731
    curvature = -(z(h) - 2 * z(0.0) + z(-h)) / h**2
    return 337.5 * curvature


CASES = [
    Keratometry(42.3, 43.3, 12.2),
    Keratometry(43.0, 45.7, 178.0),
    Keratometry(44.0, 44.25, 95.0),
    Keratometry(40.1, 44.4, 33.3),
    Keratometry(43.8, 43.8, 0.0),
]


@pytest.mark.parametrize("k", CASES, ids=lambda k: f"{k.k1_d}/{k.k2_d}@{k.flat_axis_deg}")
@pytest.mark.parametrize("q", [-0.18, -0.5, 0.2])
def test_biconic_apical_simk_exact(k, q):
    surf = biconic_from_keratometry(k, q)
    # along the principal meridians
    assert _meridian_power_d(surf, k.flat_axis_deg) == pytest.approx(k.k1_d, abs=1e-6)
    assert _meridian_power_d(surf, k.flat_axis_deg + 90.0) == pytest.approx(k.k2_d, abs=1e-6)
    # principal curvatures and axis from the finite-difference Hessian
    w, v = np.linalg.eigh(-_apical_hessian(surf))
    assert 337.5 * w[0] == pytest.approx(k.k1_d, abs=1e-6)
    assert 337.5 * w[1] == pytest.approx(k.k2_d, abs=1e-6)
    if k.cylinder_d >= 0.2:
        axis = math.degrees(math.atan2(v[1, 0], v[0, 0])) % 180.0
        diff = (axis - k.flat_axis_deg + 90.0) % 180.0 - 90.0
        assert abs(diff) < 1e-4
    assert surf.keratometry.k1_d == pytest.approx(k.k1_d, abs=1e-12)


def test_cohort_anterior_simk_exact_and_conventions():
    for eye in load_cohort().values():
        cs = cornea_surfaces(eye.topography)
        k = eye.topography.keratometry
        assert _meridian_power_d(cs.anterior, k.flat_axis_deg) == pytest.approx(k.k1_d, abs=1e-6)
        assert _meridian_power_d(cs.anterior, k.steep_axis_deg) == pytest.approx(k.k2_d, abs=1e-6)
        assert float(cs.anterior(0.0, 0.0)) == 0.0
        pts = sample_surface(cs.anterior, cs.limbus_radius_mm, 6, 12)
        assert np.all(pts[1:, 2] < 0.0)  # z <= 0 away from the apex, +z anterior
        assert cs.thickness_mm(0.0, 0.0) == pytest.approx(eye.topography.cct_mm - 0.050,
                                                          abs=1e-12)


def _fd_gradient(surface, x, y, h=1e-6):
    return ((surface(x + h, y) - surface(x - h, y)) / (2 * h),
            (surface(x, y + h) - surface(x, y - h)) / (2 * h))


ZC = ZernikeCoefficients((0.0, 0.3, -0.2, 0.5, 2.0, -1.0, 0.3, 0.2, -0.4, 0.1, 0.0, 0.0, 0.8),
                         normalization_radius_mm=4.0, base_radius_mm=7.8, base_q=-0.2)


def _surfaces_for_gradient_check():
    bic = BiconicSurface(7.5, 7.9, 30.0, -0.3, -0.1)
    zs = ZernikeSurface(ZC)
    return {
        "biconic": bic,
        "zernike": zs,
        "offset": OffsetSurface(bic, 0.05),
        "translated": TranslatedSurface(bic, -0.3),
        "extended": ExtendedSurface(zs, fit_conic(zs, 4.0), 4.0, 1.85),
    }


@pytest.mark.parametrize("name", list(_surfaces_for_gradient_check()))
def test_gradient_and_normal_against_finite_differences(name):
    surf = _surfaces_for_gradient_check()[name]
    rng = np.random.default_rng(1)
    r = rng.uniform(0.0, 5.8, 25)
    t = rng.uniform(0.0, 2 * np.pi, 25)
    x, y = r * np.cos(t), r * np.sin(t)
    gx, gy = surf.gradient(x, y)
    fx, fy = _fd_gradient(surf, x, y)
    np.testing.assert_allclose(gx, fx, atol=2e-8)
    np.testing.assert_allclose(gy, fy, atol=2e-8)
    n = surf.normal(x, y)
    assert n.shape == (25, 3)
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-14)
    assert np.all(n[:, 2] > 0)
    np.testing.assert_allclose(n[:, 0] / n[:, 2], -gx, atol=1e-14)


def test_zernike_polynomials_closed_forms():
    a = 3.0
    x, y = np.array([0.4, -1.1, 2.0]), np.array([1.3, 0.2, -1.5])
    rho, th = np.hypot(x, y) / a, np.arctan2(y, x)
    closed = {  # OSA/ANSI normalised, Thibos et al. 2002
        4: math.sqrt(3) * (2 * rho**2 - 1),
        5: math.sqrt(6) * rho**2 * np.cos(2 * th),
        7: math.sqrt(8) * (3 * rho**3 - 2 * rho) * np.sin(th),
        12: math.sqrt(5) * (6 * rho**4 - 6 * rho**2 + 1),
        14: math.sqrt(10) * rho**4 * np.cos(4 * th),
    }
    for j, expected in closed.items():
        c = [0.0] * (j + 1)
        c[j] = 1000.0  # 1000 um = 1 mm
        surf = ZernikeSurface(ZernikeCoefficients(tuple(c), a))
        np.testing.assert_allclose(surf(x, y), expected, atol=1e-13)


def test_best_fit_sphere_recovers_a_known_sphere():
    rng = np.random.default_rng(7)
    centre, radius = np.array([0.2, -0.1, -7.6]), 7.7
    theta = rng.uniform(0.0, 0.8, 400)  # a cap, like a cornea
    phi = rng.uniform(0.0, 2 * np.pi, 400)
    dirs = np.column_stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                            np.cos(theta)])
    pts = centre + radius * dirs
    s = best_fit_sphere(pts)
    np.testing.assert_allclose(s.center_mm, centre, atol=1e-9)
    assert s.radius_mm == pytest.approx(radius, abs=1e-9)
    assert s.rms_residual_mm < 1e-10
    # with noise the geometric fit stays close; the centre-on-axis variant on an axial sphere
    noisy = pts + rng.normal(0.0, 1e-3, pts.shape)
    assert best_fit_sphere(noisy).radius_mm == pytest.approx(radius, abs=0.02)
    axial = np.array([0.0, 0.0, -7.6]) + radius * dirs
    s_ax = best_fit_sphere(axial, center_on_axis=True)
    assert s_ax.center_mm[:2] == (0.0, 0.0)
    assert s_ax.center_mm[2] == pytest.approx(-7.6, abs=1e-9)
    assert s_ax.radius_mm == pytest.approx(radius, abs=1e-9)
    with pytest.raises(ValueError, match="points"):
        best_fit_sphere(np.zeros((3, 2)))


def test_extension_is_c1_at_the_joint():
    zs = ZernikeSurface(ZC)
    inner = TranslatedSurface(zs, -float(zs(0.0, 0.0)))
    r0, w = 4.0, 1.85
    base = fit_conic(inner, r0)
    ext = ExtendedSurface(inner, base, r0, w)
    t = np.linspace(0.0, 2 * np.pi, 37)
    c, s = np.cos(t), np.sin(t)
    jumps = []
    for eps in (1e-4, 1e-5):
        xo, yo = (r0 + eps) * c, (r0 + eps) * s
        # continuation vs the inner surface just beyond the joint: value O(eps^2), slope O(eps)
        dv = np.abs(ext(xo, yo) - inner(xo, yo))
        gi, ge = np.array(inner.gradient(xo, yo)), np.array(ext.gradient(xo, yo))
        dg = np.abs(ge - gi).max()
        assert dv.max() < 1e-6 * eps
        jumps.append(dg)
        # across the joint, the inside value is the inner surface itself
        xi, yi = (r0 - eps) * c, (r0 - eps) * s
        np.testing.assert_array_equal(ext(xi, yi), inner(xi, yi))
    assert jumps[0] < 1e-3 and jumps[1] < jumps[0] / 5  # slope jump -> 0 linearly: C1
    # the mismatch really is non-trivial (otherwise the test proves nothing)
    assert np.abs(inner(r0 * c, r0 * s) - base(r0 * c, r0 * s)).max() > 1e-3
    # beyond the blend width the radial slope is the base's
    xl, yl = (r0 + w + 0.05) * c, (r0 + w + 0.05) * s
    ge, gb = np.array(ext.gradient(xl, yl)), np.array(base.gradient(xl, yl))
    radial_e, radial_b = ge[0] * c + ge[1] * s, gb[0] * c + gb[1] * s
    np.testing.assert_allclose(radial_e, radial_b, atol=1e-9)


@pytest.mark.parametrize("option, removed_um", [
    (EpitheliumHandling.POSTERIOR_SHIFT, 50.0),
    (EpitheliumHandling.ANTERIOR_OFFSET, 50.0),
    (EpitheliumHandling.NONE, 0.0),
])
def test_central_thickness_is_cct_minus_epithelium(option, removed_um):
    eye = load_eye("R62")
    cs = cornea_surfaces(eye.topography, epithelium=option)
    cct_mm = eye.topography.cct_um * 1e-3
    assert cs.central_thickness_mm == pytest.approx(cct_mm - removed_um * 1e-3, abs=1e-15)
    assert float(cs.anterior(0.0, 0.0)) == pytest.approx(0.0, abs=1e-15)
    assert float(cs.posterior(0.0, 0.0)) == pytest.approx(-cs.central_thickness_mm, abs=1e-15)
    assert cs.thickness_mm(0.0, 0.0) == pytest.approx(cct_mm - removed_um * 1e-3, abs=1e-12)
    assert cs.anterior_is_measured is (option is not EpitheliumHandling.ANTERIOR_OFFSET)


def test_which_surface_moves():
    topo = load_eye("R62").topography
    measured = cornea_surfaces(topo, EpitheliumHandling.NONE)
    shifted = cornea_surfaces(topo, EpitheliumHandling.POSTERIOR_SHIFT)
    offset = cornea_surfaces(topo, EpitheliumHandling.ANTERIOR_OFFSET)
    x, y = np.array([0.0, 1.0, 3.0, 5.0]), np.array([0.0, -2.0, 1.0, 2.5])
    # POSTERIOR_SHIFT: anterior untouched, posterior moved by +50 um along z
    np.testing.assert_array_equal(shifted.anterior(x, y), measured.anterior(x, y))
    np.testing.assert_allclose(shifted.posterior(x, y) - measured.posterior(x, y), 0.05,
                               atol=1e-14)
    # ANTERIOR_OFFSET: anterior is the 50 um parallel surface (steeper), posterior as measured
    np.testing.assert_allclose(offset.posterior(x, y), shifted.posterior(x, y), atol=1e-14)
    k = topo.keratometry
    k_flat_offset = _meridian_power_d(offset.anterior, k.flat_axis_deg)
    assert k_flat_offset == pytest.approx(337.5 / (k.flat_radius_mm - 0.05), abs=1e-5)
    with pytest.raises(ValueError, match="epithelium"):
        cornea_surfaces(topo, epithelium="stroma")
    with pytest.raises(ValueError, match="epithelium_thickness_um"):
        cornea_surfaces(topo, epithelium_thickness_um=-5.0)


def test_offset_of_a_sphere_is_the_concentric_sphere():
    off = OffsetSurface(BiconicSurface(7.8, 7.8), 0.05)
    ref = BiconicSurface(7.75, 7.75, apex_z_mm=-0.05)
    x, y = np.linspace(-5.0, 5.0, 11), np.linspace(4.0, -4.0, 11)
    np.testing.assert_allclose(off(x, y), ref(x, y), atol=1e-12)


def test_summary_posterior_defaults_and_errors():
    topo = SummaryTopography(Keratometry(43.0, 44.0, 10.0), 540.0)
    cs = cornea_surfaces(topo)
    # population posterior: R = 0.81 * 337.5 / Km, Q = -0.38
    r_post = 0.81 * 337.5 / 43.5
    assert -_apical_hessian(cs.posterior)[0, 0] == pytest.approx(1.0 / r_post, rel=1e-6)
    assert np.all(cs.thickness_mm(*sample_surface(cs.anterior, 5.85, 6, 12)[:, :2].T) >= 0.49)
    with pytest.raises(ValueError, match="anterior_q"):
        cornea_surfaces(SummaryTopography(Keratometry(60.0, 62.0, 10.0), 540.0, anterior_q=0.9))
    with pytest.raises(ValueError, match="crosses"):
        cornea_surfaces(SummaryTopography(Keratometry(55.0, 56.0, 10.0), 540.0,
                                          posterior_radius_mm=9.0))


def _biconic_grid(surf, step=0.2, radius=4.0):
    x = np.arange(-5.0, 5.0 + 1e-9, step)
    xx, yy = np.meshgrid(x, x)
    z = surf(xx, yy) + 0.37  # an arbitrary height offset: only the shape matters
    z[np.hypot(xx, yy) > radius] = np.nan
    return ElevationGrid(x, x, z)


def test_map_topography_grid_and_zernike():
    ant = BiconicSurface(7.9, 7.6, 20.0, -0.2, -0.2)
    post = BiconicSurface(6.4, 6.3, 20.0, -0.35, -0.35)
    grid = _biconic_grid(ant)
    gs = GridSurface(grid)
    x, y = np.array([0.0, 1.03, -2.51, 3.3]), np.array([0.0, -0.77, 1.9, 0.4])
    np.testing.assert_allclose(gs(x, y) - 0.37, ant(x, y), atol=2e-6)
    topo = MapTopography(grid, _biconic_grid(post), 520.0)
    cs = cornea_surfaces(topo)
    assert cs.join_radius_mm == pytest.approx(0.5 * grid.finite_diameter_mm)
    np.testing.assert_allclose(cs.anterior(x, y), ant(x, y), atol=2e-6)
    assert cs.thickness_mm(0.0, 0.0) == pytest.approx(0.470, abs=1e-12)
    # Zernike maps work the same way and the continuation reaches the limbus
    ztopo = MapTopography(ZC, ZernikeCoefficients((0.0, 0.0, 0.0, 0.0, 1.0), 4.0, 6.4, -0.3),
                          540.0)
    zcs = cornea_surfaces(ztopo)
    assert zcs.join_radius_mm == 4.0
    assert zcs.thickness_mm(0.0, 0.0) == pytest.approx(0.490, abs=1e-12)
    assert np.all(np.isfinite(zcs.limbus_points(72)))


def test_normal_thickness_of_concentric_spheres():
    """Concentric spheres R 7.8 / 7.3 mm: the normal thickness is 0.5 mm everywhere, while the
    axial one grows to the limbus (the oracle is the geometry, not the code)."""
    from skcornea.geometry import CorneaSurfaces

    ant = BiconicSurface(7.8, 7.8)
    post = BiconicSurface(7.3, 7.3, apex_z_mm=-0.5)  # centre at z = -7.8 too
    cs = CorneaSurfaces(ant, post, 5.85, 0.5, EpitheliumHandling.NONE, 0.0, True)
    r = np.linspace(0.0, 5.85, 12)
    np.testing.assert_allclose(cs.normal_thickness_mm(r, 0.3 * r), 0.5, atol=1e-12)
    assert cs.limbal_thickness_mm() == pytest.approx(0.5, abs=1e-12)
    axial = float(cs.thickness_mm(5.85, 0.0))
    assert axial == pytest.approx(math.sqrt(7.8**2 - 5.85**2) - math.sqrt(7.3**2 - 5.85**2)
                                 , abs=1e-12)
    print(f"\nconcentric spheres at the limbus: normal 0.5 mm, axial {axial:.4f} mm")


# the documented decision on the limbal thickness of the population-default posterior
# (docs/geometry.rst, "Limbal thickness"): thickness variation T(r) = T_c (1 + TV r^2) of
# peripheral pachymetry, TV = 0.0088 +- 0.0020 mm^-2 (80 eyes; normal interval 0.0048-0.0128)
TV_MEAN, TV_HIGH = 0.0088, 0.0128


def test_default_limbal_thickness_against_the_thickness_variation_model():
    """The decision's claim: with the Dubbelman conics continued to the limbus, the measured
    normal thickness at the limbus (epithelium included) is above the population mean of the
    thickness-variation model, by less than 20 %, for every cohort eye."""
    ratios, upper = [], 0
    for eye in load_cohort().values():
        topo = eye.topography
        cs = cornea_surfaces(topo, epithelium=EpitheliumHandling.NONE)
        r = cs.limbus_radius_mm
        mean = topo.cct_mm * (1.0 + TV_MEAN * r**2)
        ratios.append(cs.limbal_thickness_mm() / mean)
        upper += cs.limbal_thickness_mm() > topo.cct_mm * (1.0 + TV_HIGH * r**2)
    ratios = np.array(ratios)
    print(f"\nlimbal normal thickness / TV-model mean: {ratios.min():.3f}-{ratios.max():.3f} "
          f"(median {np.median(ratios):.3f}); {upper} of {ratios.size} eyes above the normal "
          "interval")
    assert np.all(ratios > 1.0) and np.all(ratios < 1.2)
