"""Gap diagnosis (issue 11): statistics against hand computations, grouped folds, fits that
recover planted values, signatures against exact and finite-difference oracles, and the quick
synthetic benchmark."""

import json

import numpy as np
import pytest

from skcornea.gap import cv, fit, residuals, signatures, synthetic
from skcornea.gap.data import GapData, patient_of
from skcornea.gap.effects import LIBRARY, Effect, get_effect, library


# ---------------------------------------------------------------------------- helpers

def _toy(n_patients=20, seed=0, theta=0.0, key="treatment_efficacy", noise=0.1):
    """A GapData of 2 eyes per patient with one planted effect."""
    rng = np.random.default_rng(seed)
    n = 2 * n_patients
    eye = [f"R{i + 1:02d}" for i in range(n)]
    proc = np.array(["PRK", "LASIK", "SMILE"])[np.arange(n) // 2 % 3]
    se = -rng.uniform(1.0, 6.0, n)
    km_pre = rng.normal(43.5, 1.2, n)
    km_post = km_pre + 0.8 * se
    sig = {key: 0.8 * se * (1.0 + 0.3 * rng.standard_normal(n)),
           "other": rng.normal(0.0, 0.5, n)}
    meas = km_post + theta * sig[key] + rng.normal(0, noise, n)
    return GapData(eye=eye, patient=[patient_of(e) for e in eye], procedure=proc, se_D=se,
                   km_pre_sim=km_pre, km_post_sim=km_post, km_post_meas=meas,
                   signatures=sig, curvatures={k: np.zeros(n) for k in sig})


# ---------------------------------------------------------------------------- statistics

def test_patient_ids_pair_fellow_eyes():
    assert patient_of("R13") == patient_of("R14") == "P07"
    assert patient_of("R01") != patient_of("R03")
    with pytest.raises(ValueError, match="eye_id"):
        patient_of("X1")


def test_cluster_robust_se_of_mean_matches_hand_computation():
    rng = np.random.default_rng(1)
    y = rng.normal(size=30)
    cl = np.repeat(np.arange(12), [3, 2, 2, 3, 1, 4, 2, 3, 2, 3, 2, 3])
    # hand: V = G/(G-1) * (n-1)/(n-1) * sum_g (sum_{i in g} e_i)^2 / n^2
    e = y - y.mean()
    G, n = 12, 30
    s = sum(e[cl == g].sum() ** 2 for g in range(G))
    se_hand = np.sqrt(G / (G - 1) * s / n**2)
    m = residuals.mean_cluster(y, cl)
    assert m["se"] == pytest.approx(se_hand, rel=1e-12)
    assert m["dof"] == G - 1


def test_cluster_robust_regression_singletons_equal_hc1():
    """With one observation per cluster CR1 is White's HC1: n/(n-k) (X'X)^-1 X' diag(e^2) X
    (X'X)^-1, written out with explicit loops."""
    rng = np.random.default_rng(2)
    n = 25
    X = np.column_stack([np.ones(n), rng.normal(size=n), rng.uniform(size=n)])
    y = X @ [0.3, -1.0, 2.0] + rng.normal(size=n) * (1 + X[:, 2])
    f = residuals.ols_cluster(y, X, np.arange(n))
    A = np.zeros((3, 3))
    B = np.zeros((3, 3))
    for i in range(n):
        A += np.outer(X[i], X[i])
    Ai = np.linalg.inv(A)
    beta = Ai @ sum(X[i] * y[i] for i in range(n))
    for i in range(n):
        e = y[i] - X[i] @ beta
        B += e * e * np.outer(X[i], X[i])
    V = n / (n - 3) * Ai @ B @ Ai
    np.testing.assert_allclose(f.coef, beta, rtol=1e-10)
    np.testing.assert_allclose(f.se, np.sqrt(np.diag(V)), rtol=1e-10)


def test_clustered_se_grows_with_within_patient_correlation():
    """Fellow eyes sharing a random effect: the naive SE underestimates the spread of the mean
    over replicates, the clustered SE does not (Monte Carlo)."""
    rng = np.random.default_rng(3)
    cl = np.repeat(np.arange(20), 2)
    means, ses, naive = [], [], []
    for _ in range(400):
        y = rng.normal(0, 0.3, 20)[cl] + rng.normal(0, 0.1, 40)
        m = residuals.mean_cluster(y, cl)
        means.append(m["mean"])
        ses.append(m["se"])
        naive.append(np.std(y, ddof=1) / np.sqrt(40))
    true_sd = np.std(means)
    assert np.mean(ses) == pytest.approx(true_sd, rel=0.15)
    assert np.mean(naive) < 0.8 * true_sd


def test_limits_of_agreement_constant_bias_and_bad_input():
    rng = np.random.default_rng(4)
    meas = rng.uniform(38, 46, 400)
    sim = meas + 0.4 + rng.normal(0, 0.3, 400)
    loa = residuals.limits_of_agreement(sim, meas)
    assert loa["bias"][0] + loa["bias"][1] * 42 == pytest.approx(0.4, abs=0.05)
    # E|r| = sigma sqrt(2/pi): the SD line gives back sigma = 0.3
    sd = np.sqrt(np.pi / 2) * (loa["sd_line"][0] + loa["sd_line"][1] * 42)
    assert sd == pytest.approx(0.3, rel=0.1)
    with pytest.raises(ValueError, match="clusters"):
        residuals.ols_cluster(np.ones(4), np.ones((4, 1)), np.zeros(4))


def test_holm_adjustment_by_hand():
    p = np.array([0.01, 0.04, 0.03, np.nan])
    np.testing.assert_allclose(residuals._holm(p)[:3], [0.03, 0.06, 0.06])


def test_where_strata_flag_a_planted_procedure_bias():
    d = _toy(seed=5)
    d.km_post_meas[d.procedure == "SMILE"] -= 0.5
    w = residuals.where(d)
    smile = next(s for s in w["strata"]["km_D"] if s["factor"] == "procedure"
                 and s["level"] == "SMILE")
    prk = next(s for s in w["strata"]["km_D"] if s["factor"] == "procedure"
               and s["level"] == "PRK")
    assert smile["significant"] and smile["mean"] == pytest.approx(0.5, abs=0.1)
    assert not prk["significant"]


# ---------------------------------------------------------------------------- folds and fits

@pytest.mark.parametrize("scheme", cv.SCHEMES)
def test_folds_never_split_a_patient(scheme):
    d = _toy(seed=6)
    fo = cv.folds(d, scheme)
    assert fo
    for tr, te in fo:
        assert not set(d.patient[tr]) & set(d.patient[te])
        if scheme == "magnitude":
            assert np.all(np.abs(d.se_D[te]) >= 4.0) and np.all(np.abs(d.se_D[tr]) < 4.0)
    if scheme == "patient":
        te_all = np.concatenate([te for _, te in fo])
        assert sorted(te_all) == list(range(d.n))


def test_fit_recovers_planted_parameter_and_respects_the_prior():
    d = _toy(seed=7, theta=0.12, noise=0.02)
    eff = get_effect("treatment_efficacy")
    f = fit.fit_effect(eff, d)
    assert f.theta == pytest.approx(0.12, abs=0.01)
    big = _toy(seed=7, theta=0.6, noise=0.02)  # outside the prior [-0.25, 0.25]
    assert fit.fit_effect(eff, big).theta == pytest.approx(eff.prior[1])
    with pytest.raises(ValueError, match="no signature"):
        fit.fit_effect(get_effect("iop_change"), d)


def test_quadratic_signature_fit_recovers_planted_value():
    d = _toy(seed=8, noise=0.0)
    s = d.signatures["treatment_efficacy"]
    d.curvatures["treatment_efficacy"] = 0.7 * s
    d.km_post_meas = d.km_post_sim + 0.2 * s + 0.04 * 0.7 * s
    f = fit.fit_effect(get_effect("treatment_efficacy"), d)
    assert f.theta == pytest.approx(0.2, abs=1e-4)


def test_nomogram_baseline_is_exact_on_linear_data():
    d = _toy(seed=9)
    d.km_post_meas = d.km_pre_meas + np.where(d.procedure == "SMILE", 0.2, -0.1) + 0.9 * d.se_D
    nomo = fit.fit_nomogram(d)
    np.testing.assert_allclose(nomo.predict(d), d.km_post_meas, atol=1e-9)


def test_cross_validation_finds_planted_effect_and_not_noise():
    d = _toy(seed=10, theta=0.15, noise=0.1)
    effs = [get_effect("treatment_efficacy"),
            Effect("other", "efficacy", "f", "-", (-1.0, 1.0), "a decoy", "none")]
    res = cv.rank_effects(cv.cross_validate(d, "patient", effs))
    assert res["verdict"] == "treatment_efficacy"
    assert res["models"]["treatment_efficacy"]["vs_simulation"]["closure"] > 0.5
    null = _toy(seed=11, theta=0.0, noise=0.1)
    res0 = cv.rank_effects(cv.cross_validate(null, "patient", effs))
    assert res0["verdict"] == "none of the candidates"


def test_each_effect_is_scored_on_the_eyes_that_have_its_signature():
    """An effect whose signature exists for only some eyes (equilibrium effects without a
    signatures.json) is fitted and scored on those eyes alone, exactly as a diagnosis of that
    subset would; the baselines and the effects with every eye keep all eyes, and
    ``selected`` chooses only among the latter."""
    d = _toy(seed=12, theta=0.15, noise=0.1)
    has = np.isin(d.patient, np.unique(d.patient)[::2])  # half of the patients
    d.signatures["other"][~has] = np.nan
    effs = [get_effect("treatment_efficacy"),
            Effect("other", "efficacy", "f", "-", (-1.0, 1.0), "partial", "none")]
    raw = cv.cross_validate(d, "patient", effs)
    assert raw["candidates"] == ["treatment_efficacy"]
    assert np.all(np.isnan(raw["pred"]["other"][~has]))
    assert set(raw["selected"]) == {"treatment_efficacy"}
    res = cv.rank_effects(raw)
    ms = res["models"]
    assert ms["simulation"]["n"] == ms["treatment_efficacy"]["n"] == d.n
    assert ms["other"]["n"] == int(has.sum())
    # the oracle: the old behaviour (only the eyes with every signature) on the subset
    sub = cv.rank_effects(cv.cross_validate(d.subset(has), "patient", effs))
    np.testing.assert_allclose(
        raw["pred"]["other"][has],
        cv.cross_validate(d.subset(has), "patient", effs)["pred"]["other"], rtol=0, atol=0)
    for key in ("mean", "sd", "rmse"):
        assert ms["other"][key] == pytest.approx(sub["models"]["other"][key], rel=1e-12)
    assert (ms["other"]["vs_simulation"]["mse_reduction"]
            == pytest.approx(sub["models"]["other"]["vs_simulation"]["mse_reduction"], rel=1e-12))
    rk = {r["effect"]: r for r in res["ranking"]}
    assert rk["other"]["n"] == int(has.sum()) and not rk["other"]["all_eyes"]
    assert rk["treatment_efficacy"]["all_eyes"]


def test_astigmatism_of_the_km_fitted_effect_against_hand_computation():
    """The parameter fitted on Km, applied to the J signatures: with outcomes made exactly by
    the effect (Km and J), the held-out vector error vanishes; the simulation's error is
    2 theta |s_J| by hand."""
    theta = 0.15
    d = _toy(seed=13, theta=0.0, noise=0.0)
    rng = np.random.default_rng(13)
    sj = rng.normal(0.0, 0.2, (d.n, 2))
    d.km_post_meas = d.km_post_sim + theta * d.signatures["treatment_efficacy"]
    d.j_pre_sim = rng.normal(0.0, 0.3, (d.n, 2))
    d.j_pre_meas = d.j_pre_sim.copy()
    d.j_post_sim = d.j_pre_sim + rng.normal(0.0, 0.1, (d.n, 2))
    d.j_post_meas = d.j_post_sim + theta * sj
    d.signatures_j = {"treatment_efficacy": sj}
    res = cv.rank_effects(cv.cross_validate(d, "patient", [get_effect("treatment_efficacy")]))
    a0 = res["models"]["simulation"]["astigmatism"]
    a1 = res["models"]["treatment_efficacy"]["astigmatism"]
    hand = np.sqrt(np.mean((2 * theta * np.hypot(sj[:, 0], sj[:, 1]))**2))
    assert a0["post_vector_rmse_D"] == pytest.approx(hand, rel=1e-12)
    assert a0["sia_vector_rmse_D"] == pytest.approx(hand, rel=1e-12)
    assert a1["post_vector_rmse_D"] < 1e-9 and a1["n"] == d.n
    assert a1["post_vs_simulation"]["closure"] == pytest.approx(1.0, abs=1e-9)
    # without J signatures there is no astigmatism prediction (and no error)
    d.signatures_j = {}
    res = cv.rank_effects(cv.cross_validate(d, "patient", [get_effect("treatment_efficacy")]))
    assert res["models"]["treatment_efficacy"]["astigmatism"] is None


def test_corrected_cylinder_adds_power_vectors():
    from skcornea.cohort import _corrected_cylinder

    # 1 D with the flat meridian at 0 deg: J0 = -0.5; adding dJ0 = +0.5 cancels it
    c, _ = _corrected_cylinder(1.0, 0.0, (0.5, 0.0))
    assert c == pytest.approx(0.0, abs=1e-12)
    # adding dJ45 = -0.5 to nothing: 1 D, flat meridian at 45 deg
    c, a = _corrected_cylinder(0.0, 0.0, (0.0, -0.5))
    assert (c, a) == (pytest.approx(1.0), pytest.approx(45.0))


def test_effect_library_validation():
    assert len({e.name for e in LIBRARY}) == len(LIBRARY)
    for e in LIBRARY:
        assert e.prior[0] <= 0.0 <= e.prior[1] and e.source and e.description
    with pytest.raises(ValueError, match="kind"):
        Effect("x", "magic", "t", "-", (0, 1), "", "")
    with pytest.raises(ValueError, match="prior"):
        Effect("x", "surface", "t", "-", (0.1, 1), "", "")
    with pytest.raises(ValueError, match="unknown effect"):
        library(["nope"])


# ---------------------------------------------------------------------------- signatures

def _sphere_points(radius, half_width=5.0, step=0.1):
    g = np.arange(-half_width, half_width + step / 2, step)
    X, Y = np.meshgrid(g, g)
    r2 = X**2 + Y**2
    keep = r2 <= half_width**2
    x, y = X[keep], Y[keep]
    z = -(radius - np.sqrt(radius**2 - (x**2 + y**2)))
    return np.column_stack([x, y, z]), np.full(len(x), step * step)


def test_surface_signatures_on_spheres_against_closed_forms():
    """Pre-op sphere R 7.8, post-op sphere R 8.3 (a pure curvature change).

    - efficacy: s = K_post - K_pre exactly;
    - smoothing: G_sigma * dz - dz of a paraboloid is a constant, so s ~ 0;
    - hyperplasia: e = -G_sigma * dz ~ -dz + const, so s ~ -(K_post - K_pre);
    - keratometry operator: both surfaces are spheres, ring = biconic, s ~ 0.
    """
    pre, post = _sphere_points(7.8), _sphere_points(8.3)
    surf = {"pre": pre, "post": post}
    k_pre = signatures.keratometry(*pre)
    k_post = signatures.keratometry(*post)
    assert k_pre[0] == pytest.approx(337.5 / 7.8, abs=1e-3)
    dk = k_post[0] - k_pre[0]
    eff = signatures.efficacy_signatures("PRK", k_pre, k_post)
    assert eff["treatment_efficacy"]["km_D"] == pytest.approx(dk, abs=1e-12)
    assert eff["smile_nomogram"]["km_D"] == 0.0
    sig = signatures.surface_signatures(surf, library(
        ["epithelial_smoothing", "epithelial_hyperplasia", "keratometry_operator"]))
    assert abs(sig["epithelial_smoothing@0.3"]["km_D"]) < 0.02 * abs(dk)
    assert sig["epithelial_hyperplasia@0.3"]["km_D"] == pytest.approx(-dk, rel=0.03)
    assert abs(sig["keratometry_operator"]["km_D"]) < 0.01


def test_surfaces_round_trip(tmp_path):
    pre, post = _sphere_points(7.8, step=0.5), _sphere_points(8.0, step=0.5)
    p = signatures.save_surfaces(tmp_path / "surfaces.npz", pre, post, eye="R01")
    s = signatures.load_surfaces(p)
    np.testing.assert_array_equal(s["post"][0], post[0])
    assert s["meta"]["eye"] == "R01"


def test_surface_signatures_cache_follows_the_surfaces(tmp_path, monkeypatch):
    """The per-eye cache of the surface-only signatures is reused while surfaces.npz is
    unchanged, recomputed when it changes, and skipped (not fatal) in a folder that cannot be
    written."""
    from skcornea.cohort_data import load_eye
    from skcornea.gap import data as gdata

    eye = load_eye("R27")
    d = tmp_path / "R27"
    d.mkdir()
    pre = _sphere_points(7.8, step=0.25)
    signatures.save_surfaces(d / "surfaces.npz", pre, _sphere_points(8.3, step=0.25))
    first = gdata._eye_signatures(d, eye)
    cache = d / gdata.SURFACE_CACHE_FILE
    assert cache.is_file()
    assert "stromal_softening@0.1" not in first["signatures"]  # needs the mechanics
    dk = first["km_post_sim_D"] - first["km_pre_sim_D"]
    assert first["signatures"]["treatment_efficacy"]["km_D"] == pytest.approx(dk, abs=1e-12)
    assert first["signatures"]["smile_nomogram"]["km_D"] == pytest.approx(dk, abs=1e-12)  # SMILE

    calls = []
    real = signatures.surface_only_signatures
    monkeypatch.setattr(signatures, "surface_only_signatures",
                        lambda *a, **k: calls.append(1) or real(*a, **k))
    assert gdata._eye_signatures(d, eye) == first and not calls  # from the cache
    signatures.save_surfaces(d / "surfaces.npz", pre, _sphere_points(8.0, step=0.25))
    second = gdata._eye_signatures(d, eye)
    assert calls == [1]  # the eye was re-simulated: recomputed
    assert second["km_post_sim_D"] == pytest.approx(337.5 / 8.0, abs=2e-3)

    def refuse(*a, **k):
        raise PermissionError("read-only run folder")

    cache.unlink()
    monkeypatch.setattr(signatures, "write_signatures", refuse)
    assert gdata._eye_signatures(d, eye)["signatures"] == second["signatures"]
    assert not cache.exists()


@pytest.fixture(scope="module")
def dome_state():
    """A coarse HGO dome under 15 mmHg (the dome15 case on an h = 1.2 mesh)."""
    from skcornea.bench import _limbus_nodes, xy_fibres
    from skcornea.forms.constraints import build_constraints
    from skcornea.forms.hgo import HGOParameters
    from skcornea.forms.volumetric import Volumetric
    from skcornea.meshes.dome import dome_mesh
    from skcornea.model import Model, PressureLoad
    from skcornea.newton import NewtonOptions, solve
    from skcornea.units import mmhg_to_mpa

    mesh = dome_mesh(1.2)
    limbus = _limbus_nodes(mesh)
    cons = build_constraints(mesh.doflocs.shape[1],
                             fixed_dofs=(3 * limbus[:, None] + np.arange(3)).ravel())
    mat = HGOParameters(0.060, 0.125, 900.0, Volumetric.from_bulk_modulus("abaqus", 5.0))
    model = Model(mesh, mat, cons, [PressureLoad(mesh.boundaries["posterior"],
                                                 mmhg_to_mpa(15.0), "IOP")],
                  fibres=xy_fibres)
    if hasattr(model, "kernel"):
        model.kernel = "numpy"  # the reference implementation
    res = solve(model, options=NewtonOptions())
    return model, res.u


def _resolved_dk(model, u, perturb, theta):
    from skcornea.newton import NewtonOptions, solve

    r = solve(perturb(theta), q0=model.constraints.project(u), options=NewtonOptions(), start=1.0)
    zone = signatures.zone_mask(signatures.anterior_surface(model, u, "anterior")[0])
    return signatures._post_k(model, r.u, "anterior", None, zone)[0]


def test_tangent_linear_iop_signature_matches_finite_difference_resolve(dome_state):
    model, u = dome_state
    eff = get_effect("iop_change")
    lin = signatures.tangent_linear(model, u, "anterior", None,
                                    lambda t: signatures.perturbed_model(eff, None, model, t),
                                    eff.step)["km_D"]
    h = 0.25
    fd = (_resolved_dk(model, u, lambda t: signatures.perturbed_model(eff, None, model, t), h)
          - _resolved_dk(model, u, lambda t: signatures.perturbed_model(eff, None, model, t), -h)
          ) / (2 * h)
    print(f"dome IOP signature: tangent-linear {lin:.5f} D/mmHg, FD re-solve {fd:.5f} D/mmHg")
    assert lin > 0  # more pressure, steeper (bulging) dome
    assert lin == pytest.approx(fd, rel=0.01)


def test_tangent_linear_softening_matches_finite_difference_resolve(dome_state):
    """Energy of the anterior half of the dome scaled by (1 - s)."""
    model, u = dome_state
    cen = model.qv.points.mean(axis=1)
    top = cen[:, 2] > np.median(cen[:, 2])
    scale_of = lambda s: np.where(top, 1.0 - s, 1.0)  # noqa: E731

    def perturb(s):
        return signatures._scaled_model(model, scale_of(s))

    # the scaled model's residual derivative is minus the internal force of the scaled cells
    q = model.constraints.project(u)
    r0 = model.evaluate(q, 1.0, want_tangent=False).residual
    r1 = perturb(0.1).evaluate(q, 1.0, want_tangent=False).residual
    assert np.linalg.norm(r1 - r0) > 0
    lin = signatures.tangent_linear(model, u, "anterior", None, perturb, 0.05)["km_D"]
    h = 0.02
    fd = (_resolved_dk(model, u, perturb, h) - _resolved_dk(model, u, perturb, -h)) / (2 * h)
    print(f"dome softening signature: tangent-linear {lin:.5f} D, FD re-solve {fd:.5f} D")
    assert lin == pytest.approx(fd, rel=0.01)


# ---------------------------------------------------------------------------- benchmark

def test_quick_synthetic_benchmark_detects_and_rejects():
    res = synthetic.run_benchmark(replicates=10, seed=synthetic.DEFAULT_SEED)
    print(synthetic.format_table(res))
    rows = {r["scenario"]: r for r in res["rows"]}
    # efficacy and epithelial smoothing are nearly collinear on the surrogate (r >= 0.95):
    # found as one of the two in >= 90 %
    assert rows["treatment_efficacy"]["detection_or_confounded_rate"] >= 0.9
    assert abs(rows["treatment_efficacy"]["theta_error_median"]) < 0.05
    for sc in synthetic.SCENARIOS:  # every hidden effect is found far more often than chance
        if sc.effect is not None:
            assert rows[sc.name]["detection_or_confounded_rate"] >= 0.5, sc.name
    assert rows["null"]["false_positive_rate"] <= 0.1
    assert rows["out_of_library"]["unexplained_rate"] >= 0.9
    json.dumps(res)  # machine readable


# ---------------------------------------------------------------------------- run folders, CLI

def _fake_run(tmp_path, n_eyes=16, theta=0.1, seed=12):
    """A run folder with eyes.json and per-eye signatures.json (synthetic values), for the
    visible cohort eyes of the first patients."""
    from skcornea.cohort_data import load_cohort

    rng = np.random.default_rng(seed)
    cohort = load_cohort()
    cohort = list(cohort.values()) if isinstance(cohort, dict) else list(cohort)
    eyes = [e for e in cohort if e.postop_keratometry is not None][:n_eyes]
    rows = []
    for e in eyes:
        se = e.plan.refraction.sphere_d + 0.5 * e.plan.refraction.cylinder_d
        pre = e.topography.keratometry.km_d
        post = pre + 0.8 * se
        sig = {"treatment_efficacy": {"km_D": 0.8 * se, "j0_D": 0.0, "j45_D": 0.0},
               "iop_change": {"km_D": 0.03 + 0.01 * rng.standard_normal(), "j0_D": 0.0,
                              "j45_D": 0.0}}
        d = tmp_path / "eyes" / e.eye_id
        d.mkdir(parents=True)
        (d / "signatures.json").write_text(json.dumps({"eye": e.eye_id, "signatures": sig}))
        rows.append({"eye": e.eye_id, "procedure": e.plan.procedure.value, "status": "complete",
                     "se_D": se, "km_pre_sim_D": pre, "km_post_sim_D": post,
                     "km_pre_meas_D": pre,
                     "km_post_meas_D": post + theta * 0.8 * se + rng.normal(0, 0.1),
                     "cyl_pre_sim_D": 1.0, "axis_pre_sim_deg": 10.0, "cyl_post_sim_D": 0.3,
                     "axis_post_sim_deg": 20.0, "cyl_pre_meas_D": 1.0, "axis_pre_meas_deg": 10.0,
                     "cyl_post_meas_D": 0.4, "axis_post_meas_deg": 25.0,
                     "c10_kPa": e.material.c10_kpa, "wiop_mmHg": e.iop.value_mmhg})
    (tmp_path / "eyes.json").write_text(json.dumps({"rows": rows}))
    return tmp_path


def test_load_run_reads_tables_and_signatures(tmp_path):
    from skcornea.gap.data import load_run

    d = load_run(_fake_run(tmp_path))
    assert d.n == 16 and np.all(d.measured)
    assert set(d.signatures) == {"treatment_efficacy", "iop_change"}
    assert d.patient[0] == patient_of(d.eye[0])
    assert np.all(d.covariates["cad_um"] > 0)


def test_cli_gap_diagnose_writes_report(tmp_path, capsys):
    from skcornea.cli import main

    run = _fake_run(tmp_path / "run")
    for p in sorted((run / "eyes").glob("*/signatures.json"))[:4]:  # as without the mechanics
        content = json.loads(p.read_text())
        del content["signatures"]["iop_change"]
        p.write_text(json.dumps(content))
    assert main(["-q", "gap", "diagnose", str(run), "--out", str(tmp_path / "rep")]) == 0
    out = json.loads(capsys.readouterr().out)
    for f in out["files"]:
        assert (tmp_path / "rep" / f).is_file()
    assert out["n_measured"] == 16
    assert out["signature_coverage"]["iop_change"]["n"] == 12
    assert out["signature_coverage"]["treatment_efficacy"]["n"] == 16
    assert out["cv"]["patient"]["models"]["iop_change"]["n"] == 12
    assert out["cv"]["patient"]["verdict"] == "treatment_efficacy"
    text = (tmp_path / "rep" / "gap_report.md").read_text()
    assert "nomogram" in text and "+0.40 +- 0.30" in text


def test_cli_gap_benchmark_json(tmp_path, capsys):
    from skcornea.cli import main

    assert main(["-q", "gap", "benchmark", "--replicates", "2", "--out", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {r["scenario"] for r in out["rows"]} == {s.name for s in synthetic.SCENARIOS}
    assert (tmp_path / "benchmark.json").is_file()


@pytest.mark.slow
def test_simulate_eye_writes_signatures(tmp_path):
    from skcornea.simulate import simulate_eye

    s = simulate_eye("R01", out_dir=str(tmp_path), element_size_mm=1.2, pictures=False,
                     gap_signatures=True)
    assert "surfaces.npz" in s["files"] and "signatures.json" in s["files"]
    assert s["gap"]["error"] is None
    sig = signatures.read_signatures(tmp_path / "signatures.json")["signatures"]
    assert {k for e in LIBRARY for k in e.signature_keys()} <= set(sig)


@pytest.mark.slow
def test_linearisation_matches_resimulation_on_a_cohort_eye():
    """R17 (PRK, sphere -5.75 D, CAD 88 um), h = 1.2 mm: tangent-linear IOP and softening signatures
    against nonlinear re-solves of the post-op state (the issue's condition for using the
    linearisation); small parameters agree within 5 % (+ 1e-4 D), the prior bound shows the
    genuine nonlinearity."""
    from dataclasses import replace

    from skcornea.cohort_data import load_eye
    from skcornea.eyemodel import ModelOptions, build_eye_model
    from skcornea.procedures import procedure_module
    from skcornea.procedures.steps import SurgeryState

    eye = load_eye("R17")
    opts = replace(ModelOptions(), element_size_mm=1.2, centre_element_size_mm=0.6,
                   centre_diameter_mm=9.5)
    mod = procedure_module(eye.plan.procedure)
    state = SurgeryState(eye_model=build_eye_model(eye, opts,
                                                   mesher=lambda s, o: mod.mesh(eye, s, o)))
    for step in mod.STEPS:
        state = step(state)
    for name, small, bound in (("iop_change", 0.25, 3.0), ("stromal_softening", 0.02, 0.5)):
        eff = get_effect(name)
        v_small = signatures.verify_equilibrium_signature(
            state.model, state.u, state.surface, eff, small, state.active)
        v_bound = signatures.verify_equilibrium_signature(
            state.model, state.u, state.surface, eff, bound, state.active)
        print(f"R17 {name}: theta {small}: linear {v_small['dkm_linear_D']:+.5f} D, re-solve"
              f" {v_small['dkm_resolved_D']:+.5f} D; theta {bound}: linear"
              f" {v_bound['dkm_linear_D']:+.5f} D, re-solve {v_bound['dkm_resolved_D']:+.5f} D")
        assert abs(v_small["dkm_linear_D"] - v_small["dkm_resolved_D"]) < (
            0.05 * abs(v_small["dkm_resolved_D"]) + 1e-4)


def test_can_mimic_respects_prior_sign():
    assert cv.can_mimic(-1.0, 0.2, (0.0, 0.3)) is False  # would need a negative b
    assert cv.can_mimic(-1.0, -0.2, (0.0, 0.3)) is True
    assert cv.can_mimic(0.99, 0.1, (-0.2, 0.2)) is True
    assert cv.can_mimic(0.99, 0.0, (-0.2, 0.2)) is False


def test_surrogate_laws_round_trip():
    """Laws estimated from the surrogate cohort give back the laws it was built from."""
    laws = synthetic.laws_from_data(synthetic.surrogate_data())
    for p in ("PRK", "SMILE"):
        ref = synthetic.SURROGATE_LAWS[p]
        for k, v in ref["ratio"].items():
            assert laws[p]["ratio"][k] == pytest.approx(v, abs=1e-3), (p, k)
        assert laws[p]["delta_per_se"][0] == pytest.approx(ref["delta_per_se"][0], abs=1e-3)
        assert laws[p]["softening_per_dk"] == pytest.approx(ref["softening_per_dk"], abs=1e-3)
        assert laws[p]["iop_change"] == pytest.approx(ref["iop_change"], abs=1e-3)


# ---------------------------------------------------------------------------- the shipped model

def test_fit_model_recovers_planted_efficacy_and_records_its_provenance(tmp_path):
    from skcornea.cohort_data import load_eye
    from skcornea.gap import model as gm
    from skcornea.gap.data import load_run

    run = _fake_run(tmp_path / "run", n_eyes=30, theta=0.1, seed=3)
    content = gm.fit_model(run)
    assert content["selection"]["verdict"] == "treatment_efficacy" and not content["identity"]
    (e,) = content["effects"]
    assert e["name"] == e["key"] == "treatment_efficacy" and not e["at_prior_bound"]
    # the unconstrained least-squares estimate by hand: theta = -sum(r s) / sum(s^2)
    d = load_run(run)
    s, r = d.signatures["treatment_efficacy"], d.residual
    assert e["theta_unconstrained"] == pytest.approx(-np.dot(r, s) / np.dot(s, s), rel=1e-12)
    assert e["theta"] == pytest.approx(e["theta_unconstrained"], rel=1e-12)  # inside the prior
    assert abs(e["theta"] - 0.1) < 3 * e["theta_se"] and 0 < e["theta_se"] < 0.05
    assert content["fitted_on"]["n_eyes"] == 30
    assert all(load_eye(x).postop_keratometry is not None for x in content["fitted_on"]["eyes"])
    assert "not used" in content["nomogram_baseline"]["flag"]
    ho = content["held_out"]
    assert ho["selected"]["rmse"] < ho["simulation"]["rmse"] and ho["nomogram"]["n"] == 30
    path = gm.write_model(content, tmp_path / "model.json")
    m = gm.load_model(path)
    assert [x.name for x in m.effects] == ["treatment_efficacy"] and not m.needs_equilibrium
    p = gm.predict_from_signatures(m, {"treatment_efficacy": {"km_D": -2.0}})
    assert p["correction_km_D"] == pytest.approx(-2.0 * e["theta"], rel=1e-12)
    p = gm.predict_from_signatures(m, {"treatment_efficacy": {"km_D": -2.0,
                                                              "km_curvature_D": 0.5}})
    assert p["correction_km_D"] == pytest.approx(-2.0 * e["theta"] + 0.5 * e["theta"]**2)
    assert gm.predict_from_signatures(m, {})["correction_km_D"] is None


def test_fit_model_is_the_identity_without_a_significant_effect(tmp_path, capsys):
    from skcornea.cli import main
    from skcornea.gap import model as gm

    run = _fake_run(tmp_path / "run", n_eyes=20, theta=0.0, seed=5)
    assert main(["-q", "gap", "fit", str(run), "--out", str(tmp_path / "m.json")]) == 0
    content = json.loads(capsys.readouterr().out)
    assert content["selection"]["verdict"] == "none of the candidates"
    assert content["identity"] and content["effects"] == []
    m = gm.load_model(tmp_path / "m.json")
    assert m.identity
    assert gm.predict_from_signatures(m, {})["correction_km_D"] == 0.0


def test_load_model_rejects_bad_files(tmp_path):
    from skcornea.gap import model as gm

    assert gm.load_model("none") is None and gm.load_model(None) is None
    good = {"format": gm.MODEL_FORMAT, "format_version": gm.FORMAT_VERSION,
            "effects": [{"name": "treatment_efficacy", "key": "treatment_efficacy",
                         "theta": 0.1, "theta_se": 0.02}]}
    p = tmp_path / "m.json"
    p.write_text(json.dumps(good))
    assert gm.load_model(p).effects[0].theta == 0.1
    for change, needle in (({"format": "other"}, "format"),
                           ({"format_version": 99}, "format_version"),
                           ({"effects": [{**good["effects"][0], "theta": 0.4}]}, "theta = 0.4"),
                           ({"effects": [{**good["effects"][0], "key": "x@1"}]}, "key")):
        p.write_text(json.dumps({**good, **change}))
        with pytest.raises(ValueError, match=needle):
            gm.load_model(p)
    with pytest.raises(ValueError, match="no such file"):
        gm.load_model(tmp_path / "missing.json")


def test_shipped_model_is_fitted_on_visible_eyes_and_packaged():
    import tomllib
    from pathlib import Path

    from skcornea.cohort_data import load_eye
    from skcornea.gap.model import load_model

    m = load_model("default")
    c = m.content
    eyes = c["fitted_on"]["eyes"]
    assert eyes and all(load_eye(e).postop_keratometry is not None for e in eyes)
    assert c["mesh_options"] and c["skcornea_version"]
    assert c["identity"] == (not m.effects)
    for e in m.effects:
        assert e.key in get_effect(e.name).signature_keys()
    assert {"simulation", "nomogram"} <= set(c["held_out"])
    root = Path(__file__).resolve().parents[1]
    data = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "gap_model.json" in data["package-data"]["skcornea.gap"]


def test_cohort_run_writes_km_post_pred_and_report_recomputes_it(tmp_path, capsys):
    """One quick PRK eye through the cohort worker with an efficacy model file: km_post_pred_D
    = km_post_sim_D + theta (K_post - K_pre); `cohort report` post hoc with 'none' leaves it
    empty and with the shipped model recomputes it from the eye folder."""
    import csv

    from skcornea.cli import main
    from skcornea.cohort import run_cohort
    from skcornea.gap import model as gm

    def row(path):
        with open(path, newline="") as fh:
            return next(r for r in csv.DictReader(fh) if r["eye"] == "R01")

    other = tmp_path / "other.json"
    other.write_text(json.dumps({"format": gm.MODEL_FORMAT, "format_version": gm.FORMAT_VERSION,
                                 "effects": [{"name": "treatment_efficacy",
                                              "key": "treatment_efficacy", "theta": -0.1}]}))
    out = tmp_path / "run"
    run_cohort(["R01"], out, quick=True, workers=1, progress=False, gap_model=str(other))
    r = row(out / "eyes.csv")
    sim, pre = float(r["km_post_sim_D"]), float(r["km_pre_sim_D"])
    summary = json.loads((out / "eyes" / "R01" / "summary.json").read_text())
    assert summary["gap"]["prediction"]["model_id"] == gm.load_model(other).model_id
    assert r["gap_model"] == gm.load_model(other).model_id
    assert float(r["km_post_pred_D"]) == pytest.approx(sim - 0.1 * (sim - pre), abs=1e-9)
    assert summary["gap"]["km_post_pred_D"] == pytest.approx(float(r["km_post_pred_D"]))
    # the cylinder: J_pred = J_post - 0.1 (J_post - J_pre), by hand with the power vectors
    from skcornea.alpins import keratometric_vector

    jv = [keratometric_vector(float(r[f"cyl_{t}_sim_D"]), float(r[f"axis_{t}_sim_deg"]) % 180)
          for t in ("pre", "post")]
    j0 = jv[1].j0_d - 0.1 * (jv[1].j0_d - jv[0].j0_d)
    j45 = jv[1].j45_d - 0.1 * (jv[1].j45_d - jv[0].j45_d)
    assert float(r["cyl_post_pred_D"]) == pytest.approx(2 * np.hypot(j0, j45), abs=1e-6)
    assert float(r["err_post_pred_D"]) == pytest.approx(
        float(r["km_post_pred_D"]) - float(r["km_post_meas_D"]), abs=1e-12)

    assert main(["-q", "cohort", "report", str(out), "--gap-model", "none"]) == 0
    r = row(out / "eyes.csv")
    assert r["km_post_pred_D"] == r["gap_model"] == "" and r["km_post_sim_D"]
    assert main(["-q", "cohort", "report", str(out)]) == 0  # the shipped model, post hoc
    capsys.readouterr()
    shipped = gm.load_model("default")
    r = row(out / "eyes.csv")
    assert r["gap_model"] == shipped.model_id
    if all(e.name == "treatment_efficacy" for e in shipped.effects):  # also the identity
        theta = sum(e.theta for e in shipped.effects)
        assert float(r["km_post_pred_D"]) == pytest.approx(sim + theta * (sim - pre), abs=1e-9)
    assert "Post-op Km with the gap model" in (out / "report.md").read_text()
