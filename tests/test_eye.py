"""Tests of skcornea.eye (validated inputs) and skcornea.cohort_data (the 58-eye cohort)."""

import csv
import dataclasses
import math
import warnings
from importlib import resources

import numpy as np
import pytest

from skcornea.cohort_data import (
    EXAMPLE_EYE_ID,
    cohort_ids,
    example_eye,
    load_cohort,
    load_eye,
    withheld_ids,
)
from skcornea.eye import (
    ElevationGrid,
    Eye,
    HGOMaterial,
    IntraocularPressure,
    Keratometry,
    LasikFlap,
    MapTopography,
    Procedure,
    Refraction,
    ResidualStromalBedWarning,
    SmileCap,
    SummaryTopography,
    TreatmentPlan,
    VolumetricEnergy,
    ZernikeCoefficients,
)


def _csv(name):
    text = resources.files("skcornea").joinpath("data", name).read_text()
    return {r["eye"]: r for r in csv.DictReader(text.splitlines())}


# --------------------------------------------------------------------------- cohort
def test_all_58_rows_load_and_validate():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no eye of the cohort is below the RSB safety limit
        eyes = load_cohort()
    assert len(eyes) == 58 == len(_csv("treatments.csv"))
    assert list(eyes) == list(_csv("treatments.csv"))
    assert all(isinstance(e, Eye) for e in eyes.values())
    counts = {p: sum(e.plan.procedure is p for e in eyes.values()) for p in Procedure}
    assert counts == {Procedure.PRK: 20, Procedure.LASIK: 20, Procedure.SMILE: 18}


def test_cohort_values_match_the_csv_files():
    treat, mat, pre = _csv("treatments.csv"), _csv("materials.csv"), _csv("keratometry_pre.csv")
    for eye_id, e in load_cohort().items():
        t, m, k = treat[eye_id], mat[eye_id], pre[eye_id]
        kr = e.topography.keratometry
        assert kr.km_d == pytest.approx(float(k["pentacam_km_D"]), abs=1e-12)
        assert kr.km_d == pytest.approx(float(t["km_pre_D"]), abs=1e-12)  # files agree
        assert kr.cylinder_d == pytest.approx(float(k["pentacam_cyl_D"]), abs=1e-12)
        assert kr.flat_axis_deg == float(k["pentacam_axis_deg"])
        assert e.topography.cct_um == float(t["cct_um"])
        assert e.iop.value_mmhg == float(m["wiop_mmHg"])
        assert (e.material.c10_kpa, e.material.k1_kpa, e.material.k2) == (
            float(m["c10_kPa"]), float(m["k1_kPa"]), float(m["k2"]))
        r = e.plan.refraction
        assert (r.sphere_d, r.cylinder_d, r.axis_deg) == (
            float(t["sphere_D"]), float(t["cylinder_D"]), float(t["axis_deg"]))
        assert e.plan.cad_um == float(t["cad_um"])
        # RSB = CCT - flap/cap - CAD reproduces the paper's (rounded) RSB column
        assert e.residual_stromal_bed_um == pytest.approx(float(t["rsb_um"]), abs=0.5)
        if e.plan.procedure is Procedure.LASIK:
            assert e.plan.flap.hinge_length_mm == float(t["hinge_length_mm"])
            assert e.plan.flap.hinge_position_deg == float(t["hinge_position_deg"])
        if e.plan.procedure is Procedure.SMILE:
            assert e.plan.cap.incision_length_mm == float(t["incision_length_mm"])
            assert e.plan.cap.thickness_um == float(t["flap_or_cap_thickness_um"])
            assert e.plan.transition_zone_mm == 0.1


def test_postop_attached_for_40_and_withheld_are_none():
    post = _csv("keratometry_post.csv")
    eyes = load_cohort()
    known = [k for k, e in eyes.items() if e.postop_keratometry is not None]
    assert sorted(known) == sorted(post) and len(known) == 40
    assert len(withheld_ids()) == 18 and set(withheld_ids()) == set(eyes) - set(post)
    for eye_id in withheld_ids():
        assert eyes[eye_id].postop_keratometry is None
        assert eyes[eye_id].paper_model_postop is None
    for eye_id, row in post.items():
        k = eyes[eye_id].postop_keratometry
        assert k.km_d == pytest.approx(float(row["pentacam_km_D"]), abs=1e-12)
        assert k.cylinder_d == pytest.approx(float(row["pentacam_cyl_D"]), abs=1e-12)
        assert eyes[eye_id].paper_model_postop.km_d == pytest.approx(float(row["paper_fe_km_D"]))


def test_load_eye_and_example():
    assert load_eye("R35").plan.procedure is Procedure.SMILE
    assert load_eye("R62").plan.flap.hinge_length_mm == 3.49
    assert cohort_ids()[0] == "R01" and len(cohort_ids()) == 58
    ex = example_eye()
    assert ex.eye_id == EXAMPLE_EYE_ID == "R13"
    assert ex.plan.procedure is Procedure.PRK and ex.plan.refraction.sphere_d == -4.5
    with pytest.raises(KeyError, match="R99"):
        load_eye("R99")


# --------------------------------------------------------------------------- bad input
def _topo(**kw):
    args = dict(keratometry=Keratometry(43.0, 44.0, 10.0), cct_um=540.0)
    args.update(kw)
    return SummaryTopography(**args)


def _eye(plan=None, topography=None, **kw):
    return Eye("X", topography or _topo(), IntraocularPressure(15.0),
               HGOMaterial(50.0, 120.0, 900.0), plan, **kw)


def _lasik(cad_um=60.0, thickness_um=100.0, **kw):
    flap = LasikFlap(8.5, thickness_um, 4.0, 90.0)
    return TreatmentPlan(Procedure.LASIK, Refraction(-3.0, -0.5, 10.0), cad_um=cad_um,
                         flap=flap, **kw)


BAD = [
    (lambda: _topo(cct_um=300.0), "cct_um", "300"),
    (lambda: _topo(cct_um=760.0), "cct_um", "760"),
    (lambda: _topo(cct_um=float("nan")), "cct_um", "nan"),
    (lambda: Keratometry(-43.0, 44.0, 0.0), "k1_d", "-43"),
    (lambda: Keratometry(43.0, float("inf"), 0.0), "k2_d", "inf"),
    (lambda: Keratometry(44.0, 43.0, 0.0), "k2_d", "43"),
    (lambda: Keratometry(43.0, 44.0, 180.0), "flat_axis_deg", "180"),
    (lambda: Keratometry(43.0, 44.0, -1.0), "flat_axis_deg", "-1"),
    (lambda: Keratometry.from_km_cylinder(43.0, -1.0, 5.0), "cylinder_d", "-1"),
    (lambda: _topo(anterior_q=-3.0), "anterior_q", "-3"),
    (lambda: _topo(posterior_radius_mm=0.0), "posterior_radius_mm", "0"),
    (lambda: _topo(limbus_diameter_mm=20.0), "limbus_diameter_mm", "20"),
    (lambda: Refraction(-3.0, 0.5, 10.0), "cylinder_d", "0.5"),
    (lambda: Refraction(-3.0, -0.5, 180.0), "axis_deg", "180"),
    (lambda: Refraction("-3", -0.5, 0.0), "sphere_d", "-3"),
    (lambda: IntraocularPressure(0.0), "value_mmhg", "0"),
    (lambda: IntraocularPressure(15.0, "tonopen"), "method", "tonopen"),
    (lambda: HGOMaterial(-1.0, 120.0, 900.0), "c10_kpa", "-1"),
    (lambda: HGOMaterial(50.0, 120.0, 0.0), "k2", "0"),
    (lambda: HGOMaterial(50.0, 120.0, 900.0, volumetric=2), "volumetric", "2"),
    (lambda: LasikFlap(8.5, 100.0, 9.0, 90.0), "hinge_length_mm", "9"),
    (lambda: LasikFlap(8.5, 100.0, 4.0, 360.0), "hinge_position_deg", "360"),
    (lambda: LasikFlap(8.5, 300.0, 4.0, 90.0), "thickness_um", "300"),
    (lambda: SmileCap(7.6, 120.0, 30.0, 120.0), "incision_length_mm", "30"),
    (lambda: TreatmentPlan(2, Refraction(-3.0, 0.0, 0.0)), "procedure", "2"),
    (lambda: TreatmentPlan(Procedure.LASIK, Refraction(-3.0, 0.0, 0.0)), "flap", "None"),
    (lambda: TreatmentPlan(Procedure.PRK, Refraction(-3.0, 0.0, 0.0),
                           flap=LasikFlap(8.5, 100.0, 4.0, 90.0)), "flap", "LasikFlap"),
    (lambda: TreatmentPlan(Procedure.SMILE, Refraction(-3.0, 0.0, 0.0)), "cap", "None"),
    (lambda: TreatmentPlan(Procedure.PRK, Refraction(-3.0, 0.0, 0.0), cad_um=-5.0),
     "cad_um", "-5"),
    (lambda: _lasik(optical_zone_mm=9.0), "optical_zone_mm", "9"),
    # optical zone larger than the limbus
    (lambda: _eye(TreatmentPlan(Procedure.PRK, Refraction(-3.0, 0.0, 0.0), 9.5, 1.25, 50.0)),
     "optical_zone_mm", "12"),
    # a flap thicker than the cornea is out of its range (<= 250 um < the minimum CCT 350 um)
    (lambda: LasikFlap(8.5, 600.0, 4.0, 90.0), "thickness_um", "600"),
    (lambda: _eye(TreatmentPlan(Procedure.LASIK, Refraction(-3.0, 0.0, 0.0), cad_um=50.0,
                                flap=LasikFlap(11.0, 100.0, 4.0, 90.0)),
                  _topo(limbus_diameter_mm=10.5)), "diameter_mm", "11"),
    # CAD deeper than the stroma allows
    (lambda: _eye(_lasik(cad_um=290.0), _topo(cct_um=380.0)), "cad_um", "290"),
    # RSB below 200 um
    (lambda: _eye(_lasik(cad_um=250.0)), "cad_um", "250"),
    (lambda: ElevationGrid([0, 1, 2, 3], [-1, 0, 1, 2], np.zeros((4, 4))), "x_mm", "contain 0"),
    (lambda: ZernikeCoefficients((0.0, 1.0), 0.1), "normalization_radius_mm", "0.1"),
    (lambda: MapTopography(_topo(), _topo(), 540.0), "anterior", "SummaryTopography"),
]


@pytest.mark.parametrize("make, field, value", BAD, ids=[f"{b[1]}={b[2]}" for b in BAD])
def test_bad_inputs_raise_naming_the_field(make, field, value):
    with pytest.raises(ValueError) as info:
        make()
    msg = str(info.value)
    assert field in msg and value in msg


def test_range_is_in_the_message():
    with pytest.raises(ValueError, match=r"cct_um = 300.0 is outside the allowed range "
                                         r"\[350, 750\] um"):
        _topo(cct_um=300.0)


def test_thin_rsb_warns_and_can_be_allowed():
    with pytest.warns(ResidualStromalBedWarning, match="250 um safety limit"):
        e = _eye(_lasik(cad_um=210.0))  # RSB = 540 - 100 - 210 = 230 um
    assert e.residual_stromal_bed_um == pytest.approx(230.0)
    with pytest.warns(ResidualStromalBedWarning):
        e = _eye(_lasik(cad_um=250.0), allow_thin_rsb=True)  # 190 um, accepted on request
    assert e.residual_stromal_bed_um == pytest.approx(190.0)
    with pytest.raises(ValueError, match="cad_um"):
        _eye(_lasik(cad_um=290.0), _topo(cct_um=380.0), allow_thin_rsb=True)  # RSB < 0


def test_enums_accept_values_and_replace_revalidates():
    plan = TreatmentPlan("SMILE", Refraction(-4.0, -0.5, 0.0), 6.5, 0.1, 100.0,
                         cap=SmileCap(7.6, 120.0, 2.0, 120.0))
    assert plan.procedure is Procedure.SMILE
    assert HGOMaterial(50.0, 120.0, 900.0, volumetric="abaqus").volumetric is VolumetricEnergy.ABAQUS
    with pytest.raises(ValueError, match="cct_um"):
        dataclasses.replace(_topo(), cct_um=100.0)


def test_keratometry_and_units():
    k = Keratometry.from_km_cylinder(43.5, 1.0, 170.0)
    assert (k.k1_d, k.k2_d, k.km_d, k.cylinder_d) == (43.0, 44.0, 43.5, 1.0)
    assert k.steep_axis_deg == 80.0
    assert k.flat_radius_mm == pytest.approx(337.5 / 43.0)
    t = _topo()
    assert t.cct_mm == pytest.approx(0.54)
    # population posterior: 0.81 x the anterior radius of the mean power
    assert t.posterior_flat_radius_mm_resolved == pytest.approx(0.81 * 337.5 / 43.5)
    assert t.posterior_flat_axis_deg_resolved == 10.0
    assert IntraocularPressure(15.0).value_mpa == pytest.approx(15.0 * 1.33322e-4)


def test_hgo_material_to_forms():
    forms_hgo = pytest.importorskip("skcornea.forms.hgo")
    p = HGOMaterial(78.0, 116.04, 344.52).to_forms()
    assert isinstance(p, forms_hgo.HGOParameters)
    assert p.c10 == pytest.approx(0.078) and p.k1 == pytest.approx(0.11604)
    assert p.volumetric.bulk_modulus == pytest.approx(5.0)


def test_elevation_grid_csv_round_trip(tmp_path):
    x = np.linspace(-4.0, 4.0, 9)
    xx, yy = np.meshgrid(x, x)
    z = -(xx**2 + yy**2) / 15.6
    z[np.hypot(xx, yy) > 3.0] = np.nan
    g = ElevationGrid(x, x, z)
    assert g.finite_diameter_mm == pytest.approx(2.0 * math.sqrt(3.0**2 + 1.0**2))
    assert g.trusted_diameter_mm == g.finite_diameter_mm
    path = tmp_path / "ant.csv"
    g.to_csv(path)
    h = ElevationGrid.from_csv(path)
    np.testing.assert_array_equal(h.x_mm, g.x_mm)
    np.testing.assert_array_equal(h.y_mm, g.y_mm)
    np.testing.assert_array_equal(np.isnan(h.z_mm), np.isnan(g.z_mm))
    np.testing.assert_allclose(h.z_mm[~np.isnan(h.z_mm)], g.z_mm[~np.isnan(g.z_mm)], rtol=0,
                               atol=0)


def test_computed_ablation_depth_must_fit_the_bed():
    """Without a planned CAD the procedure uses the theoretical profile: its depth is checked."""
    from skcornea.procedures.profiles import ablation_depth

    plan = TreatmentPlan(Procedure.LASIK, Refraction(-12.0, 0.0, 0.0), cad_um=None,
                         flap=LasikFlap(8.5, 160.0, 4.0, 90.0))
    eye = _eye(plan, _topo(cct_um=480.0))  # accepted: the depth is not known yet
    with pytest.raises(ValueError) as info:
        ablation_depth(eye)
    msg = str(info.value)
    print(msg)
    assert "cad_um = None" in msg and "computed central ablation depth" in msg
    assert "below 200 um" in msg or "deeper than the stroma" in msg
    # a mild correction on the same eye fits
    mild = _eye(TreatmentPlan(Procedure.LASIK, Refraction(-2.0, 0.0, 0.0), cad_um=None,
                              flap=LasikFlap(8.5, 110.0, 4.0, 90.0)), _topo(cct_um=540.0))
    assert ablation_depth(mild).central_depth_um > 20.0


@pytest.mark.parametrize("meridian_deg", [0.0, 30.0, 90.0, 135.0])
def test_meridian_power_is_the_biconic_normal_curvature(meridian_deg):
    """The power of a meridian equals 337.5 x the normal curvature at the apex of the biconic
    the keratometry builds, along that meridian (second difference of the sag: an
    independent oracle); and K1, K2 at the flat and steep axes."""
    from skcornea.geometry import biconic_from_keratometry

    k = Keratometry(42.3, 45.0, 29.3)
    surf = biconic_from_keratometry(k, -0.18)
    c, s = np.cos(np.radians(meridian_deg)), np.sin(np.radians(meridian_deg))
    h = 1e-3
    curvature = -(surf(h * c, h * s) - 2 * surf(0.0, 0.0) + surf(-h * c, -h * s)) / h ** 2
    assert k.meridian_power_d(meridian_deg) == pytest.approx(337.5 * curvature, rel=1e-6)
    assert k.meridian_power_d(29.3) == pytest.approx(42.3)
    assert k.meridian_power_d(119.3) == pytest.approx(45.0)
