r"""Treatment planning over many eyes (issue 10): batch solves and the comparison with the clinic.

:func:`plan_eyes`
    :func:`skcornea.planning.plan_treatment` for a list of eyes into a folder: one
    ``<eye>.json`` per eye, written when the eye is done, and ``plans.csv``.  Resumable: an
    eye whose file records the same request (mesh and model options, planning options, target
    and the gap model's *parameters*) is not solved again; a changed request is solved anew.
    A solve that fails (no convergence, a failed simulation, an unsafe bed) is recorded with
    its message and the batch goes on.

:func:`lopo_comparison`
    Leave one patient out: for every visible eye of a cohort run the gap effect is refitted on
    the other patients' eyes (:func:`lopo_fits`), and the adjustment the planner proposes is
    compared with what the clinic got.  Without plans it is first order (below); with
    ``plans_dir`` (from :func:`plan_lopo`) it also uses each eye's nonlinear planning solve.

:func:`plan_lopo`
    The nonlinear solves of :func:`lopo_comparison`: :func:`plan_eyes` with each eye's fold
    model (:func:`skcornea.gap.model.with_parameters`), then the comparison.

The comparison
--------------
With :math:`\Delta K_{int}` the intended change (:func:`skcornea.planning.intended_change`),
:math:`\Delta K_{meas}` the clinic's (measured post - pre Km) and
:math:`\Delta K_{pred} = \Delta K_{sim} + \hat f_{-p}\, s` the model's with the gap effect
refitted without the eye's patient p, the planner scales the entered correction by

.. math::

    a_1 = \Delta K_{int} / \Delta K_{pred} \quad \text{(first order: model proportional to
    the entered correction)}, \qquad
    a = M_{entered} / M_{planned} \quad \text{(the planning solve)},

while :math:`a^* = \Delta K_{int} / \Delta K_{meas}` would have given the clinic's eye its
intended change.  The clinic's response to a treatment it did not give is not observable; the
comparison assumes the *eye* responds in proportion to the entered correction (a nomogram's
assumption), so the error of the planned treatment is :math:`a\, \Delta K_{meas} -
\Delta K_{int}` against the nominal :math:`\Delta K_{meas} - \Delta K_{int}`.  The planning
solve removes the first of the two proportionality assumptions, not the second.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import time
import warnings
from pathlib import Path

import numpy as np

from skcornea.ablation import CORNEAL_REFRACTIVE_INDEX
from skcornea.eye import Refraction
from skcornea.cohort_data import load_eye
from skcornea.planning import (PlanningError, PlanningOptions, UnsafeTreatmentError,
                               forward_from_run, intended_change, keratometric_ratio,
                               plan_treatment)

__all__ = ["PLAN_COLUMNS", "plan_eyes", "plans_table", "lopo_fits", "lopo_comparison",
           "lopo_table", "plan_lopo"]

#: Columns of ``plans.csv`` (:func:`plan_eyes`).
PLAN_COLUMNS = ("eye", "procedure", "status", "forward_runs", "intended_dkm_D",
                "predicted_dkm_D", "residual_km_D", "within_tolerance", "correction_se_D",
                "entered_se_D", "adjustment_se_D", "nominal_cad_um", "cad_um", "rsb_um",
                "rsb_limit_um", "rsb_unsafe", "pta_percent", "pta_flag", "gap_theta",
                "wall_s", "error")


def _json(value):
    """``value`` as it reads back from a JSON file (tuples become lists, ...)."""
    return json.loads(json.dumps(value))


def _request(eye_id, options, gap_model, planning, target):
    from skcornea.eyemodel import ModelOptions
    from skcornea.gap.model import model_parameters
    from skcornea.planning import _rx_dict

    return _json({"eye": eye_id, "options": (options or ModelOptions()).as_dict(),
                  "planning": dataclasses.asdict(planning),
                  "target": _rx_dict(target or Refraction(0.0, 0.0, 0.0)),
                  "gap_model": model_parameters(gap_model)})


def _row(record):
    """One ``plans.csv`` row of an eye's record."""
    row = {k: "" for k in PLAN_COLUMNS}
    row.update(eye=record["eye"], status=record["status"], error=record.get("error") or "",
               wall_s=f"{record['wall_s']:.1f}")
    gm = record["request"]["gap_model"]
    row["gap_theta"] = "" if gm is None else ";".join(f"{p['name']}={p['theta']:.6g}"
                                                       for p in gm)
    plan = record.get("plan")
    if plan is not None:
        adj, sf = plan["adjusted"], plan["safety"]
        row.update(procedure=plan["procedure"], forward_runs=plan["forward_runs"],
                   intended_dkm_D=f"{plan['intended_change_D']['km']:.4f}",
                   predicted_dkm_D=f"{adj['change_pred_D']['km']:.4f}",
                   residual_km_D=f"{adj['residual_D']['km']:.4f}",
                   within_tolerance=abs(adj["residual_D"]["km"]) <= plan["tolerance_D"],
                   correction_se_D=f"{plan['correction']['se_D']:.3f}",
                   entered_se_D=f"{adj['entered']['se_D']:.3f}",
                   adjustment_se_D=f"{adj['adjustment_se_D']:.3f}",
                   nominal_cad_um=f"{plan['nominal']['cad_um']:.1f}",
                   cad_um=f"{adj['cad_um']:.1f}", rsb_um=f"{sf['rsb_um']:.1f}",
                   rsb_limit_um=f"{sf['rsb_limit_um']:g}", rsb_unsafe=sf["rsb_unsafe"],
                   pta_percent=f"{sf['pta_percent']:.1f}", pta_flag=sf["pta_flag"])
    else:
        row["procedure"] = record.get("procedure", "")
    return row


def plan_eyes(eyes, out_dir, options=None, gap_model="default", planning=None, target=None,
              gap_model_of=None, nominal_run=None, progress=None):
    """Plan every eye of ``eyes`` into ``out_dir`` (resumable; module docstring).

    Parameters
    ----------
    eyes : sequence of str
        Cohort eye ids.
    out_dir : path
        Folder of the ``<eye>.json`` records and ``plans.csv`` (created).
    options : ModelOptions, optional
        Mesh and model (default :class:`~skcornea.eyemodel.ModelOptions`).
    gap_model : str, path, GapModel or None
        As :func:`~skcornea.planning.plan_treatment`, for every eye.
    planning : PlanningOptions, optional
    target : Refraction, optional
        Intended post-op refraction of every eye (default plano).
    gap_model_of : callable, optional
        ``eye_id -> gap model`` (overrides ``gap_model``), e.g. a fold's refitted model.
    nominal_run : path, optional
        A cohort run on the same ``options`` whose eyes' nominal treatments are the first
        forward runs (:func:`skcornea.planning.forward_from_run`), so they are not simulated
        again; an eye the run does not have (or has on other options) is simulated.  Only for
        a plano target (the run simulated the eyes' own plans).
    progress : callable, optional
        Called with one line per forward run and one per eye.

    Returns
    -------
    dict
        ``out``, counts (``n``, ``converged``, ``within_tolerance``, ``failed``,
        ``rsb_unsafe``), ``max_abs_residual_D``, ``reused`` (eyes not solved again) and
        ``eyes`` (the ``plans.csv`` rows).  Each ``<eye>.json`` holds ``request``,
        ``status`` (``converged``, ``unsafe``: refused for its bed, or ``failed``), the
        plan or the ``error``, and ``wall_s``.
    """
    from skcornea.gap.model import load_model
    from skcornea.io import atomic_write

    planning = planning or PlanningOptions()
    if not isinstance(planning, PlanningOptions):
        raise ValueError(f"planning = {planning!r}: must be PlanningOptions")
    eyes = list(eyes)
    if not eyes:
        raise ValueError("eyes: empty; give at least one cohort eye id")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    say = progress or (lambda line: None)
    records, reused = [], []
    for k, eye_id in enumerate(eyes, 1):
        gm = load_model(gap_model_of(eye_id) if gap_model_of is not None else gap_model)
        request = _request(eye_id, options, gm, planning, target)
        path = out / f"{eye_id}.json"
        if path.is_file():
            try:
                old = json.loads(path.read_text(encoding="utf-8"))
            except json.JSONDecodeError:
                old = None
            if old is not None and old.get("request") == request:
                records.append(old)
                reused.append(eye_id)
                say(f"[{k}/{len(eyes)}] {eye_id}: {old['status']} (kept from {path})")
                continue
        t0 = time.perf_counter()
        record = {"format": "skcornea-plan", "eye": eye_id,
                  "procedure": load_eye(eye_id).plan.procedure.value, "request": request}
        nominal = None
        if nominal_run is not None and target is None:
            try:
                nominal = forward_from_run(load_eye(eye_id), Path(nominal_run) / "eyes" / eye_id,
                                           options, gm)
                record["nominal_from"] = str(Path(nominal_run) / "eyes" / eye_id)
            except ValueError as exc:
                say(f"[{k}/{len(eyes)}] {eye_id}: the nominal run is simulated ({exc})")
        try:
            with warnings.catch_warnings():
                # the PTA flag is recorded in the plan's safety block
                warnings.simplefilter("ignore", UserWarning)
                record["plan"] = plan_treatment(eye_id, target, options, gm, planning,
                                                progress, nominal=nominal)
            record["status"] = "converged"
        except UnsafeTreatmentError as exc:
            record.update(status="unsafe", error=str(exc))
        except PlanningError as exc:
            record.update(status="failed", error=str(exc))
        record["wall_s"] = time.perf_counter() - t0
        atomic_write(path, json.dumps(record, indent=1))
        records.append(record)
        row = _row(record)
        say(f"[{k}/{len(eyes)}] {eye_id}: {record['status']}"
            + (f", residual {row['residual_km_D']} D in {row['forward_runs']} runs, "
               f"adjustment {row['adjustment_se_D']} D" if record["status"] == "converged"
               else f": {record['error']}") + f", {record['wall_s']:.0f} s")
    rows = [_row(r) for r in records]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=PLAN_COLUMNS)
    w.writeheader()
    w.writerows(rows)
    atomic_write(out / "plans.csv", buf.getvalue())
    conv = [r for r in records if r["status"] == "converged"]
    res = [abs(r["plan"]["adjusted"]["residual_D"]["km"]) for r in conv]
    return {"out": str(out), "n": len(records), "converged": len(conv),
            "within_tolerance": sum(bool(x["within_tolerance"]) for x in rows
                                    if x["status"] == "converged"),
            "failed": sum(r["status"] == "failed" for r in records),
            "refused_unsafe": sum(r["status"] == "unsafe" for r in records),
            "rsb_unsafe": sum(bool(r["plan"]["safety"]["rsb_unsafe"]) for r in conv),
            "max_abs_residual_D": max(res) if res else None,
            "tolerance_D": planning.tolerance_d, "reused": reused, "eyes": rows}


def plans_table(result):
    """A text table of :func:`plan_eyes`' rows."""
    lines = [f"{'eye':5} {'proc':5} {'status':9} {'runs':>4} {'intended':>8} {'residual':>8}"
             f" {'entered':>7} {'adjust':>6} {'CAD':>6} {'RSB':>6} {'PTA %':>5}  flags"]
    for r in result["eyes"]:
        if r["status"] != "converged":
            lines.append(f"{r['eye']:5} {r['procedure']:5} {r['status']:9} {r['error'][:90]}")
            continue
        flags = ",".join(n for n, v in (("rsb", r["rsb_unsafe"]), ("pta", r["pta_flag"])) if v)
        lines.append(f"{r['eye']:5} {r['procedure']:5} {r['status']:9} {r['forward_runs']:>4}"
                     f" {float(r['intended_dkm_D']):+8.3f} {float(r['residual_km_D']):+8.3f}"
                     f" {float(r['entered_se_D']):+7.2f} {float(r['adjustment_se_D']):+6.2f}"
                     f" {float(r['cad_um']):6.1f} {float(r['rsb_um']):6.1f}"
                     f" {float(r['pta_percent']):5.1f}  {flags or '-'}")
    mx = result["max_abs_residual_D"]
    lines.append(f"{result['converged']} of {result['n']} converged, "
                 f"{result['within_tolerance']} within {result['tolerance_D']:g} D"
                 + (f" (largest |residual| {mx:.3f} D)" if mx is not None else "")
                 + f"; {result['rsb_unsafe']} with an unsafe bed (returned flagged), "
                 f"{result['refused_unsafe']} refused, {result['failed']} failed")
    return "\n".join(lines)


# --------------------------------------------------------------------------- against the clinic
def lopo_fits(run_dir, effect="treatment_efficacy", refractive_index=CORNEAL_REFRACTIVE_INDEX):
    r"""The leave-one-patient-out refit of a gap effect for every visible eye of a cohort run.

    Parameters
    ----------
    run_dir : path
        A cohort run folder with ``eyes.csv`` (:mod:`skcornea.cohort`).
    effect : str
        An efficacy effect of :mod:`skcornea.gap.effects` (its signature is the simulated
        change, so ``eyes.csv`` suffices).

    Returns
    -------
    list of dict
        Per eye: ``eye``, ``patient``, ``procedure``, ``se_D``, ``refraction`` (as planned),
        ``f_lopo`` (the effect fitted on the other patients' eyes), ``change_intended_D``,
        ``change_sim_D``, ``change_pred_D`` = sim + f s, ``change_meas_D``.
    """
    from skcornea.gap.data import GapData, patient_of
    from skcornea.gap.effects import get_effect
    from skcornea.gap.fit import fit_effect

    path = Path(run_dir) / "eyes.csv"
    if not path.is_file():
        raise ValueError(f"run_dir = {str(run_dir)!r}: no eyes.csv (a `skcornea cohort run` "
                         "folder)")
    with open(path, newline="", encoding="utf-8") as fh:
        rows = [r for r in csv.DictReader(fh)
                if r.get("status") == "complete" and r.get("km_post_meas_D")]
    if len(rows) < 6:
        raise ValueError(f"{path}: {len(rows)} complete eyes with a measured post-op Km; the "
                         "comparison needs at least 6")
    eff = get_effect(effect)
    if eff.kind != "efficacy":
        raise ValueError(f"effect = {effect!r} is a {eff.kind!r} effect; the comparison "
                         "refits an efficacy effect (its signature is in eyes.csv)")

    def col(name):
        return np.array([float(r[name]) for r in rows])

    km_pre_sim, km_post_sim = col("km_pre_sim_D"), col("km_post_sim_D")
    procedure = [r["procedure"] for r in rows]
    data = GapData(eye=[r["eye"] for r in rows], patient=[patient_of(r["eye"]) for r in rows],
                   procedure=procedure, se_D=col("se_D"),
                   km_pre_sim=km_pre_sim, km_post_sim=km_post_sim,
                   km_post_meas=col("km_post_meas_D"), km_pre_meas=col("km_pre_meas_D"),
                   signatures={eff.name: np.where(np.isin(procedure, eff.procedures),
                                                  km_post_sim - km_pre_sim, 0.0)})
    fits = []
    for i, r in enumerate(rows):
        f = fit_effect(eff, data.subset(data.patient != data.patient[i])).theta
        d_sim = float(km_post_sim[i] - km_pre_sim[i])
        rx = Refraction(float(r["sphere_D"]), float(r["cylinder_D"]), float(r["axis_deg"]))
        fits.append({"eye": r["eye"], "patient": str(data.patient[i]),
                     "procedure": r["procedure"], "se_D": float(data.se_D[i]),
                     "refraction": rx, "effect": eff.name, "f_lopo": float(f),
                     "change_intended_D": float(intended_change(rx, refractive_index)[0]),
                     "change_sim_D": d_sim,
                     "change_pred_D": d_sim + float(f) * float(data.signatures[eff.name][i]),
                     "change_meas_D": float(data.km_post_meas[i] - data.km_pre_meas[i])})
    return fits


def _nonlinear_scale(fit, plans_dir, tol=1e-9):
    """(scale a of the eye's planning solve, its record) from ``plans_dir``; a = None (and a
    reason) when the eye has no converged plan of its fold's model."""
    path = Path(plans_dir) / f"{fit['eye']}.json"
    if not path.is_file():
        return None, f"no plan {path}"
    rec = json.loads(path.read_text(encoding="utf-8"))
    gm = rec["request"]["gap_model"] or []
    theta = {p["name"]: p["theta"] for p in gm}
    if fit["effect"] not in theta or abs(theta[fit["effect"]] - fit["f_lopo"]) > tol:
        raise ValueError(f"{path}: planned with the gap parameters {theta}, the fold's refit "
                         f"is {fit['effect']} = {fit['f_lopo']:.6g}; plan it again "
                         "(planning_cohort.plan_lopo, `skcornea plan --lopo RUN --nonlinear DIR`)")
    if any(abs(v) > 0.0 for v in rec["request"]["target"].values()):
        raise ValueError(f"{path}: planned for the target {rec['request']['target']}; the "
                         "comparison with the clinic is for a plano target")
    if rec["status"] != "converged":
        return None, f"{rec['status']}: {rec.get('error')}"
    plan = rec["plan"]
    return plan["adjusted"]["entered"]["se_D"] / plan["correction"]["se_D"], rec


def lopo_comparison(run_dir, refractive_index=CORNEAL_REFRACTIVE_INDEX,
                    effect="treatment_efficacy", plans_dir=None):
    r"""Leave-one-patient-out comparison of the planner's adjustment with what the clinic
    got (module docstring).

    Parameters
    ----------
    run_dir : path
        A cohort run folder with ``eyes.csv``, e.g. the committed
        ``validation/cohort-default-mesh``.
    refractive_index : float
        Of the intended change (:func:`skcornea.planning.intended_change`).
    effect : str
        The efficacy effect refitted per fold (the shipped model's by default).
    plans_dir : path, optional
        A folder of :func:`plan_lopo` (the planning solve of each eye with its fold's model):
        adds the nonlinear scale ``scale_planner_nonlinear`` and ``error_planned_nonlinear_D``
        per eye and their statistics.  A plan of another fold's parameters is an error.

    Returns
    -------
    dict
        ``eyes`` (per eye) and ``procedures`` (per procedure and overall: n, mean, SD and RMS
        of the errors, correlation of the planner's scale with the ideal one).
    """
    fits = lopo_fits(run_dir, effect, refractive_index)
    eyes = []
    for fit in fits:
        d_int, d_pred, d_meas = (fit["change_intended_D"], fit["change_pred_D"],
                                 fit["change_meas_D"])
        a = d_int / d_pred
        e = {k: v for k, v in fit.items() if k not in ("refraction", "effect")}
        e.update(scale_planner=float(a), scale_clinic_ideal=d_int / d_meas,
                 adjustment_se_D=float((a - 1.0) * fit["se_D"]),
                 error_nominal_D=d_meas - d_int, error_planned_D=a * d_meas - d_int)
        if plans_dir is not None:
            a_nl, rec = _nonlinear_scale(fit, plans_dir)
            e["scale_planner_nonlinear"] = a_nl
            if a_nl is None:
                e["plan_missing"] = rec
            else:
                plan = rec["plan"]
                e.update(error_planned_nonlinear_D=a_nl * d_meas - d_int,
                         adjustment_se_nonlinear_D=plan["adjusted"]["adjustment_se_D"],
                         plan_forward_runs=plan["forward_runs"],
                         plan_rsb_unsafe=bool(plan["safety"]["rsb_unsafe"]),
                         # the plan's own nominal run against the run's (same model: ~0)
                         plan_nominal_change_sim_D=plan["nominal"]["change_sim_D"]["km"])
        eyes.append(e)

    def summary(v):
        v = np.asarray(v, dtype=float)
        return {"n": int(len(v)), "mean_D": float(v.mean()),
                "sd_D": float(v.std(ddof=1)) if len(v) > 1 else None,
                "rms_D": float(np.sqrt(np.mean(v * v)))}

    def stats(sel):
        a = np.array([e["scale_planner"] for e in sel])
        a_star = np.array([e["scale_clinic_ideal"] for e in sel])
        out = {"n": len(sel), "patients": len({e["patient"] for e in sel}),
               "nominal": summary([e["error_nominal_D"] for e in sel]),
               "planned": summary([e["error_planned_D"] for e in sel]),
               "corr_scale_planner_vs_ideal": (float(np.corrcoef(a, a_star)[0, 1])
                                               if len(sel) > 2 else None),
               "clinic_change_over_intended_mean": float(np.mean(
                   [e["change_meas_D"] / e["change_intended_D"] for e in sel])),
               "pred_change_over_intended_mean": float(np.mean(
                   [e["change_pred_D"] / e["change_intended_D"] for e in sel]))}
        nl = [e for e in sel if e.get("scale_planner_nonlinear") is not None]
        if plans_dir is not None:
            out["planned_nonlinear"] = summary([e["error_planned_nonlinear_D"] for e in nl]) \
                if nl else {"n": 0}
            # the nominal errors of the same eyes, for a like-for-like comparison
            out["nominal_of_planned"] = summary([e["error_nominal_D"] for e in nl]) \
                if nl else {"n": 0}
            out["missing_plans"] = len(sel) - len(nl)
            out["rsb_unsafe_plans"] = sum(e["plan_rsb_unsafe"] for e in nl)
            if len(nl) > 2:
                b = np.array([e["scale_planner_nonlinear"] for e in nl])
                out["corr_scale_nonlinear_vs_ideal"] = float(np.corrcoef(
                    b, [e["scale_clinic_ideal"] for e in nl])[0, 1])
                out["scale_nonlinear_minus_first_order_mean"] = float(np.mean(
                    b - np.array([e["scale_planner"] for e in nl])))
        return out

    procs = {p: stats([e for e in eyes if e["procedure"] == p])
             for p in ("PRK", "LASIK", "SMILE") if any(e["procedure"] == p for e in eyes)}
    procs["All"] = stats(eyes)
    return {"run_dir": str(run_dir), "effect": effect,
            "rho": keratometric_ratio(refractive_index),
            "scheme": "leave one patient out (the effect refitted without the eye's patient)",
            "assumption": "the eye responds in proportion to the entered correction"
                          + ("" if plans_dir else "; so does the model (first order)"),
            "plans_dir": None if plans_dir is None else str(plans_dir),
            "eyes": eyes, "procedures": procs}


def lopo_table(result):
    """A text table of :func:`lopo_comparison` per procedure."""
    nonlinear = result.get("plans_dir") is not None
    head = (f"{'':6} {'n':>3} {'clinic error (nominal)':>24} {'planned, first order':>24}"
            + (f" {'planned, solved':>24}" if nonlinear else "")
            + f" {'corr(a, a*)':>11} {'meas/int':>8} {'pred/int':>8}")
    unit = (f"{'':6} {'':>3} {'mean +- SD, RMS [D]':>24} {'mean +- SD, RMS [D]':>24}"
            + (f" {'mean +- SD, RMS [D] (n)':>24}" if nonlinear else ""))

    def cell(s):
        if not s.get("n"):
            return f"{'-':>24}"
        sd = "-" if s["sd_D"] is None else f"{s['sd_D']:.2f}"
        return f"{s['mean_D']:+8.2f} +- {sd}, {s['rms_D']:.2f}"

    lines = [head, unit]
    for p, s in result["procedures"].items():
        c = s["corr_scale_planner_vs_ideal"]
        nl = ""
        if nonlinear:
            nl = f" {cell(s['planned_nonlinear'])} ({s['planned_nonlinear']['n']})"
        lines.append(f"{p:6} {s['n']:3d} {cell(s['nominal'])}   {cell(s['planned'])}{nl}"
                     f"   {'' if c is None else f'{c:+.2f}':>9}"
                     f" {s['clinic_change_over_intended_mean']:8.2f}"
                     f" {s['pred_change_over_intended_mean']:8.2f}")
    return "\n".join(lines)


def plan_lopo(run_dir, out_dir, options=None, planning=None, effect="treatment_efficacy",
              base_model="default", eyes=None, progress=None):
    """The planning solve of every visible eye of a cohort run with its fold's gap model,
    then :func:`lopo_comparison` with those plans (resumable through :func:`plan_eyes`).

    Each eye's first forward run (its nominal treatment) is the run's own simulation when
    the run has the eye on ``options`` (``nominal_run`` of :func:`plan_eyes`).

    Parameters
    ----------
    run_dir : path
        The cohort run whose ``eyes.csv`` the folds are fitted on.  Its mesh and model
        should be ``options`` (each eye's ``eyes/<eye>/summary.json`` records them; a
        mismatch is reported per eye as ``same_options_as_run``, None without the file).
    out_dir : path
        Folder of the plans (:func:`plan_eyes`).
    options : ModelOptions, optional
    planning : PlanningOptions, optional
    effect : str
        The efficacy effect refitted per fold; ``base_model`` must contain it.
    base_model : str, path or GapModel
        The gap model whose ``effect`` parameter is replaced per fold (default the shipped).
    eyes : sequence of str, optional
        The visible eyes to plan now, in this order (default all, in the run's order): a
        long comparison can be done in pieces; an eye without a plan counts as missing.

    Returns
    -------
    dict
        :func:`lopo_comparison`'s result plus ``planning`` (:func:`plan_eyes`' summary).
    """
    from skcornea.eyemodel import ModelOptions
    from skcornea.gap.model import load_model, with_parameters

    base = load_model(base_model)
    if base is None or effect not in [e.name for e in base.effects]:
        raise ValueError(f"base_model = {base_model!r}: has no effect {effect!r} to refit")
    fits = {f["eye"]: f for f in lopo_fits(run_dir, effect)}
    eyes = list(fits) if eyes is None else list(eyes)
    unknown = [e for e in eyes if e not in fits]
    if unknown:
        raise ValueError(f"eyes: {unknown} are not visible eyes of {run_dir} (complete, with a "
                         "measured post-op Km)")
    summary = plan_eyes(eyes, out_dir, options=options, planning=planning, nominal_run=run_dir,
                        gap_model_of=lambda eye: with_parameters(base, {
                            effect: fits[eye]["f_lopo"]}),
                        progress=progress)
    result = lopo_comparison(run_dir, effect=effect, plans_dir=out_dir)
    want = _json((options or ModelOptions()).as_dict())
    for e in result["eyes"]:
        path = Path(run_dir) / "eyes" / e["eye"] / "summary.json"
        e["same_options_as_run"] = (
            json.loads(path.read_text(encoding="utf-8")).get("options") == want
            if path.is_file() else None)
    result["planning"] = {k: v for k, v in summary.items() if k != "eyes"}
    return result
