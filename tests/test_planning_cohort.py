"""Planning over many eyes (skcornea.planning_cohort) and gap models with replaced parameters.

Every test replaces the simulator by a closed-form response, (1 + f) (e rho M + c M^2) with f
the gap model's efficacy, so that the planning solve has a root by hand.
"""

import csv
import json
import math

import numpy as np
import pytest

from skcornea.cohort import resolve_options
from skcornea.gap.data import patient_of
from skcornea.gap.model import load_model, model_parameters, predict_from_signatures, with_parameters
from skcornea.planning import ForwardResult, PlanningError, _vector, keratometric_ratio
from skcornea.planning_cohort import (lopo_comparison, lopo_table, plan_eyes, plan_lopo,
                                      plans_table)

QUICK = resolve_options(quick=True)
E, C = 0.8, 0.01


class _Fake:
    """A stand-in for :func:`skcornea.planning.forward` that counts its calls."""

    def __init__(self, fail_for=()):
        self.calls = 0
        self.fail_for = set(fail_for)

    def __call__(self, eye, options=None, gap_model="default", work_dir=None):
        self.calls += 1
        if eye.eye_id in self.fail_for:
            raise PlanningError(f"{eye.eye_id}: the simulation failed (manufactured)")
        gm = load_model(gap_model)
        f = sum(e.theta for e in gm.effects) if gm is not None else 0.0
        x = _vector(eye.plan.refraction)
        sim = E * keratometric_ratio() * x + np.array([C * x[0] ** 2, 0.0, 0.0])
        km = eye.topography.keratometry.km_d
        summary = {"rsb": {"stress_increase_percent": 10.0, "strain_increase_percent": 9.0},
                   "steps": [{"removed_volume_mm3": 1.0}], "mesh": {}, "options": {}}
        return ForwardResult(entered=eye.plan.refraction, cad_um=eye.plan.cad_um,
                             km_pre_d=km, km_post_sim_d=km + sim[0],
                             km_post_pred_d=km + (1 + f) * sim[0], change_d=(1 + f) * sim,
                             change_sim_d=sim, cylinder_post_pred_d=0.0,
                             flat_axis_post_pred_deg=0.0, summary=summary, seconds=0.0)


def _root(m_corr, f):
    """The entered M with (1 + f)(E rho M + C M^2) = rho m_corr (the myopic root)."""
    rho = keratometric_ratio()
    a, b, c = (1 + f) * C, (1 + f) * E * rho, -rho * m_corr
    return (-b + math.sqrt(b * b - 4 * a * c)) / (2 * a)


@pytest.fixture
def fake(monkeypatch):
    import skcornea.planning as planning

    f = _Fake()
    monkeypatch.setattr(planning, "forward", f)
    return f


# --------------------------------------------------------------------------- against the clinic, first order
def _synthetic_run(path, f_true=0.2, outlier=None):
    """An eyes.csv of 12 eyes (6 patients, PRK/LASIK) whose measured change is exactly
    (1 + f_true) times the simulated one, except patient ``outlier`` (1 + 2 f_true)."""
    cols = ("eye", "procedure", "status", "sphere_D", "cylinder_D", "axis_deg", "se_D",
            "km_pre_sim_D", "km_post_sim_D", "km_pre_meas_D", "km_post_meas_D")
    rows = []
    for k in range(12):
        eye = f"R{k + 1:02d}"
        sph, cyl = -1.0 - 0.5 * k, -0.5
        se = sph + 0.5 * cyl
        d_sim = 0.7 * 0.895 * se * (1.0 + 0.02 * k)
        g = 2 * f_true if patient_of(eye) == outlier else f_true
        rows.append((eye, "PRK" if k % 2 else "LASIK", "complete", sph, cyl, 90.0, se, 43.0,
                     43.0 + d_sim, 43.0, 43.0 + (1.0 + g) * d_sim))
    path.mkdir(parents=True, exist_ok=True)
    with open(path / "eyes.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        w.writerows(rows)
    return path


def test_lopo_comparison_recovers_a_known_efficacy(tmp_path):
    r = lopo_comparison(_synthetic_run(tmp_path / "run"))
    for e in r["eyes"]:
        assert e["f_lopo"] == pytest.approx(0.2, abs=1e-12)
        # planned: a = dK_int / dK_pred and dK_pred = dK_meas here, so the error vanishes
        assert e["error_planned_D"] == pytest.approx(0.0, abs=1e-12)
        d_int = 0.3375 / 0.377 * e["se_D"]
        assert e["error_nominal_D"] == pytest.approx(e["change_meas_D"] - d_int, abs=1e-12)
    assert r["procedures"]["All"]["n"] == 12 and r["procedures"]["All"]["patients"] == 6
    assert "PRK" in lopo_table(r)


def test_lopo_comparison_leaves_the_patient_out(tmp_path):
    r = lopo_comparison(_synthetic_run(tmp_path / "run", f_true=0.1, outlier="P01"))
    by_eye = {e["eye"]: e for e in r["eyes"]}
    # P01 (R01, R02): fitted on the 10 consistent eyes only -> exactly 0.1, and its own
    # (stronger) response is then not planned for
    for eye in ("R01", "R02"):
        assert by_eye[eye]["f_lopo"] == pytest.approx(0.1, abs=1e-12)
        assert abs(by_eye[eye]["error_planned_D"]) > 1e-3
    # the other folds contain P01: their fit lies between 0.1 and 0.2
    assert 0.1 < by_eye["R05"]["f_lopo"] < 0.2
    with pytest.raises(ValueError, match="no eyes.csv"):
        lopo_comparison(tmp_path / "nowhere")


def test_cli_lopo_on_the_committed_run(tmp_path):
    from pathlib import Path

    from skcornea.cli import main

    run = Path(__file__).resolve().parents[1] / "validation" / "cohort-default-mesh"
    if not (run / "eyes.csv").is_file():
        pytest.skip("no validation/cohort-default-mesh/ in this checkout")
    out = tmp_path / "lopo.json"
    assert main(["-q", "plan", "--lopo", str(run), "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    rows = list(csv.DictReader((run / "eyes.csv").open()))
    # the visible eyes (a measured post-op Km) whose simulation completed
    n = sum(1 for e in rows if e["km_post_meas_D"] not in ("", None) and e["status"] == "complete")
    assert 35 <= n <= 40
    assert r["procedures"]["All"]["n"] == n
    r01 = next(e for e in r["eyes"] if e["eye"] == "R01")
    # R01: Km 42.8 -> 41.0 D measured, SE -1.50 D (the cohort tables), by hand
    assert r01["error_nominal_D"] == pytest.approx((41.0 - 42.8) - 0.3375 / 0.377 * -1.5)


# --------------------------------------------------------------------------- gap models
def test_with_parameters_replaces_theta_and_the_id():
    base = load_model("default")
    name = base.effects[0].name
    m = with_parameters(base, {name: 0.1})
    assert m.effects[0].theta == 0.1 and base.effects[0].theta != 0.1
    assert m.model_id != base.model_id and m.content["effects"][0]["theta"] == 0.1
    assert model_parameters(m) == [{"name": name, "key": base.effects[0].key, "theta": 0.1}]
    assert model_parameters(None) is None
    # the prediction is theta times the signature (the model's equation, by hand)
    sig = {base.effects[0].key: {"km_D": -3.0, "j0_D": 0.2, "j45_D": -0.1}}
    p = predict_from_signatures(m, sig)
    assert p["correction_km_D"] == pytest.approx(-0.3)
    assert p["correction_j_D"] == pytest.approx([0.02, -0.01])
    # the same parameters give the same id
    assert with_parameters(base, {name: 0.1}).model_id == m.model_id
    with pytest.raises(ValueError, match="allowed the prior"):
        with_parameters(base, {name: 5.0})
    with pytest.raises(ValueError, match="not in the gap model"):
        with_parameters(base, {"posterior_periphery": 0.0})


# --------------------------------------------------------------------------- batch planning
def test_plan_eyes_solves_records_and_resumes(tmp_path, fake):
    out = tmp_path / "plans"
    r = plan_eyes(["R13", "R01"], out, options=QUICK)
    assert r["n"] == 2 and r["converged"] == 2 and r["within_tolerance"] == 2
    assert r["max_abs_residual_D"] <= 0.05 and r["reused"] == []
    f = load_model("default").effects[0].theta
    for row in r["eyes"]:
        rec = json.loads((out / f"{row['eye']}.json").read_text())
        m_corr = rec["plan"]["correction"]["se_D"]
        got = rec["plan"]["adjusted"]["entered"]["se_D"]
        # the secant solve reaches the closed-form root to the tolerance's image in M
        assert got == pytest.approx(_root(m_corr, f), abs=0.05 / ((1 + f) * E * 0.895))
        assert rec["request"]["gap_model"][0]["theta"] == f
    with open(out / "plans.csv", newline="") as fh:
        assert [x["eye"] for x in csv.DictReader(fh)] == ["R13", "R01"]
    assert "2 of 2 converged" in plans_table(r)
    calls = fake.calls
    again = plan_eyes(["R13", "R01"], out, options=QUICK)
    assert fake.calls == calls and again["reused"] == ["R13", "R01"]
    # another gap model is another request: solved again
    other = plan_eyes(["R13"], out, options=QUICK, gap_model="none")
    assert fake.calls > calls and other["reused"] == []
    assert json.loads((out / "R13.json").read_text())["request"]["gap_model"] is None
    with pytest.raises(ValueError, match="empty"):
        plan_eyes([], out)


def test_plan_eyes_records_a_failure_and_goes_on(tmp_path, monkeypatch):
    import skcornea.planning as planning

    monkeypatch.setattr(planning, "forward", _Fake(fail_for={"R01"}))
    r = plan_eyes(["R01", "R13"], tmp_path, options=QUICK)
    assert (r["converged"], r["failed"]) == (1, 1)
    rec = json.loads((tmp_path / "R01.json").read_text())
    assert rec["status"] == "failed" and "manufactured" in rec["error"]
    assert rec["procedure"] == "PRK" and r["eyes"][0]["procedure"] == "PRK"
    assert "failed" in plans_table(r)


# --------------------------------------------------------------------------- LOPO
def test_plan_lopo_uses_each_folds_model(tmp_path, fake):
    run = _synthetic_run(tmp_path / "run", f_true=0.1, outlier="P01")
    r = plan_lopo(run, tmp_path / "plans", options=QUICK)
    by = {e["eye"]: e for e in r["eyes"]}
    assert r["planning"]["converged"] == 12
    for eye, e in by.items():
        rec = json.loads((tmp_path / "plans" / f"{eye}.json").read_text())
        # the plan was made with this eye's fold refit, not the shipped parameter
        assert rec["request"]["gap_model"][0]["theta"] == pytest.approx(e["f_lopo"], abs=0)
        m_corr = rec["plan"]["correction"]["se_D"]
        a = rec["plan"]["adjusted"]["entered"]["se_D"] / m_corr
        assert e["scale_planner_nonlinear"] == pytest.approx(a, rel=1e-12)
        assert a * m_corr == pytest.approx(_root(m_corr, e["f_lopo"]),
                                           abs=0.05 / ((1 + e["f_lopo"]) * E * 0.895))
        assert e["error_planned_nonlinear_D"] == pytest.approx(
            a * e["change_meas_D"] - e["change_intended_D"], abs=1e-12)
    # patient P01 is left out of its own folds (the other eyes are exactly 1.1 x)
    assert by["R01"]["f_lopo"] == pytest.approx(0.1, abs=1e-12)
    assert by["R05"]["f_lopo"] > 0.1
    assert by["R01"]["same_options_as_run"] is None  # the synthetic run has no eye folders
    s = r["procedures"]["All"]
    assert s["planned_nonlinear"]["n"] == 12 and s["missing_plans"] == 0
    assert "planned, solved" in lopo_table(r)
    calls = fake.calls
    plan_lopo(run, tmp_path / "plans", options=QUICK)
    assert fake.calls == calls  # resumed: every plan kept


def test_lopo_comparison_refuses_plans_of_another_fold(tmp_path, fake):
    run = _synthetic_run(tmp_path / "run", f_true=0.1)
    # plans with the shipped parameter, not the folds' refit (0.1)
    plan_eyes([f"R{k:02d}" for k in range(1, 13)], tmp_path / "plans", options=QUICK)
    with pytest.raises(ValueError, match="plan it again"):
        lopo_comparison(run, plans_dir=tmp_path / "plans")


def test_lopo_comparison_counts_a_missing_plan(tmp_path, monkeypatch):
    import skcornea.planning as planning

    monkeypatch.setattr(planning, "forward", _Fake(fail_for={"R03"}))
    run = _synthetic_run(tmp_path / "run", f_true=0.1)
    r = plan_lopo(run, tmp_path / "plans", options=QUICK)
    e = next(x for x in r["eyes"] if x["eye"] == "R03")
    assert e["scale_planner_nonlinear"] is None and "manufactured" in e["plan_missing"]
    assert r["procedures"]["All"]["missing_plans"] == 1
    assert r["procedures"]["All"]["planned_nonlinear"]["n"] == 11


def test_cli_plan_eyes(tmp_path, fake):
    from skcornea.cli import main

    out = tmp_path / "r.json"
    assert main(["-q", "plan", "--eyes", "R13,R01", "--out", str(tmp_path / "p"), "--quick",
                 "--json", str(out)]) == 0
    assert json.loads(out.read_text())["converged"] == 2
    with pytest.raises(SystemExit, match="not cohort eyes"):
        main(["-q", "plan", "--eyes", "R13,X99", "--out", str(tmp_path / "p")])
    with pytest.raises(SystemExit, match="give --out"):
        main(["-q", "plan", "--eyes", "visible"])
    with pytest.raises(SystemExit, match="goes with --lopo"):
        main(["-q", "plan", "--nonlinear", str(tmp_path / "n")])


def test_plan_lopo_in_pieces(tmp_path, fake):
    run = _synthetic_run(tmp_path / "run", f_true=0.1)
    r = plan_lopo(run, tmp_path / "plans", options=QUICK, eyes=["R04", "R02"])
    assert r["planning"]["reused"] == [] and r["planning"]["n"] == 2
    assert r["procedures"]["All"]["missing_plans"] == 10
    with pytest.raises(ValueError, match="not visible eyes"):
        plan_lopo(run, tmp_path / "plans", options=QUICK, eyes=["R13"])


def test_nominal_run_from_a_cohort_run_is_the_simulation(tmp_path):
    """The first forward run taken from a run's eye folder equals simulating it (R13, quick
    mesh, three PRK simulations of ~4 s), with the gap correction of another model."""
    import dataclasses

    from skcornea.cohort_data import load_eye
    from skcornea.planning import forward, forward_from_run, plan_treatment
    from skcornea.simulate import simulate_eye

    eye = load_eye("R13")
    eye_dir = tmp_path / "run" / "eyes" / "R13"
    simulate_eye(eye, out_dir=str(eye_dir), options=QUICK, pictures=False)
    base = load_model("default")
    other = with_parameters(base, {base.effects[0].name: 0.1})
    got = forward_from_run(eye, eye_dir, QUICK, other)
    want = forward(eye, QUICK, other)
    # two solves of the same problem agree to the Newton tolerance, not bit for bit
    assert got.km_post_sim_d == pytest.approx(want.km_post_sim_d, abs=1e-6)
    assert got.change_d == pytest.approx(want.change_d, abs=1e-6)
    # the stored correction was of the shipped model; this one is 0.1 x the simulated change
    assert got.change_d[0] == pytest.approx(1.1 * got.change_sim_d[0], rel=1e-6)
    with pytest.raises(ValueError, match="other options"):
        forward_from_run(eye, eye_dir, dataclasses.replace(QUICK, divisions=3))
    with pytest.raises(ValueError, match="not 'R01'"):
        forward_from_run(load_eye("R01"), eye_dir, QUICK)
    # a plan started from the run's nominal simulation solves the same treatment
    r = plan_eyes(["R13"], tmp_path / "plans", options=QUICK, gap_model=other,
                  nominal_run=tmp_path / "run")
    rec = json.loads((tmp_path / "plans" / "R13.json").read_text())
    assert r["converged"] == 1 and rec["plan"]["nominal_from_run"] and "nominal_from" in rec
    direct = plan_treatment("R13", options=QUICK, gap_model=other, nominal=want)
    assert rec["plan"]["adjusted"]["entered"]["se_D"] == pytest.approx(
        direct["adjusted"]["entered"]["se_D"], abs=1e-6)
    with pytest.raises(ValueError, match="correction of R13"):
        plan_treatment("R13", options=QUICK, nominal=dataclasses.replace(
            want, entered=load_eye("R01").plan.refraction))


def test_committed_planning_of_the_visible_eyes():
    """validation/planning-quick/: the plans reach the intended change and the comparison of
    docs/planning.rst follows from the committed files (no simulation)."""
    from pathlib import Path

    v = Path(__file__).resolve().parents[1] / "validation" / "planning-quick"
    if not (v / "plans" / "plans.csv").is_file():
        pytest.skip("no validation/planning-quick/ in this checkout")
    with open(v / "plans" / "plans.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    conv = [r for r in rows if r["status"] == "converged"]
    assert len(rows) == 40 and len(conv) == 38
    assert {r["eye"] for r in rows if r["status"] != "converged"} == {"R49", "R68"}
    assert max(abs(float(r["residual_km_D"])) for r in conv) <= 0.05
    with open(v / "default-mesh" / "plans.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))  # the two that fail on the quick mesh
    assert {r["eye"]: r["status"] for r in rows} == {"R49": "converged", "R68": "converged"}
    assert max(abs(float(r["residual_km_D"])) for r in rows) <= 0.05
    r = lopo_comparison(v / "run-quick", plans_dir=v / "plans")
    s = r["procedures"]["All"]
    assert s["n"] == 38 and s["missing_plans"] == 0
    assert s["nominal"]["rms_D"] == pytest.approx(0.51, abs=0.005)
    assert s["planned_nonlinear"]["rms_D"] == pytest.approx(0.92, abs=0.005)
