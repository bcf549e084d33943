"""Grouped cross-validation of the candidate effects, the baselines and the selection.

Schemes (:data:`SCHEMES`); no patient is ever in the training and the test eyes of one fold
(checked by :func:`folds`):

``patient``
    Leave one patient out (both eyes held out together): the primary scheme.
``procedure``
    Leave one procedure out (train on two procedures, test on the third).
``magnitude``
    Train on |SE| < 4 D, test on |SE| >= 4 D; the < 4 D eye of a patient whose other eye is
    tested is left out of training.

In every fold each model is fitted on the training eyes only (:mod:`skcornea.gap.fit`) and
predicts the held-out eyes:

- ``simulation``: the model as simulated (the "before");
- ``bias``: simulation + constant offset; ``nomogram``: the clinic's empirical regression;
- one model per library effect;
- ``selected``: in each fold the effect with the smallest training sum of squares, so that the
  "after" figure includes the selection (nothing is chosen on the full data).

Held-out comparison (paired, patient clustered)
-----------------------------------------------
For held-out errors :math:`e_{0,i}` (simulation) and :math:`e_{1,i}` (a model), the paired
improvement per eye is :math:`d_i = e_{0,i}^2 - e_{1,i}^2`; its mean is the reduction of the
held-out mean squared error, with the cluster-robust SE of :func:`skcornea.gap.residuals.mean_cluster`
(patients as clusters) and a one-sided t test.  The gap closure is
:math:`1 - \\mathrm{MSE}_1/\\mathrm{MSE}_0`.  Effects are ranked by the MSE reduction.  An
effect is *significant* when its held-out MSE reduction is positive and its held-out
calibration test (:func:`calibration_test`) has a one-sided p below :data:`ALPHA` / m, m the
number of candidate effects (Bonferroni, so that picking the best of m does not inflate the
false-positive rate); otherwise the verdict is "none of the candidates".  Effects whose signatures correlate above :data:`CONFOUND_R` with the best one are
listed as indistinguishable from it on these data.
"""

from __future__ import annotations

import numpy as np

from skcornea.gap.effects import library
from skcornea.gap.fit import fit_bias, fit_effect, fit_nomogram
from skcornea.gap.residuals import mean_cluster

__all__ = ["SCHEMES", "ALPHA", "CONFOUND_R", "folds", "coverage", "cross_validate",
           "astigmatism_errors", "paired",
           "calibration_test", "can_mimic",
           "rank_effects", "diagnose_effects"]

SCHEMES = ("patient", "procedure", "magnitude")
ALPHA = 0.05
CONFOUND_R = 0.95
BASELINES = ("simulation", "bias", "nomogram")


def folds(data, scheme):
    """(train, test) index arrays of ``scheme`` over the eyes of ``data``.

    Raises
    ------
    ValueError
        For an unknown scheme, or (a bug) a patient in both sets of a fold.
    """
    from skcornea.cohort import SE_THRESHOLD_D

    if scheme not in SCHEMES:
        raise ValueError(f"scheme = {scheme!r}; allowed {SCHEMES}")
    idx = np.arange(data.n)
    out = []
    if scheme == "patient":
        for p in np.unique(data.patient):
            m = data.patient == p
            out.append((idx[~m], idx[m]))
    elif scheme == "procedure":
        for p in np.unique(data.procedure):
            m = data.procedure == p
            out.append((idx[~m], idx[m]))
    else:
        high = np.abs(data.se_D) >= SE_THRESHOLD_D
        tested = np.isin(data.patient, data.patient[high])
        out.append((idx[~high & ~tested], idx[high]))
    for tr, te in out:
        shared = set(data.patient[tr]) & set(data.patient[te])
        if shared:
            raise ValueError(f"fold of scheme {scheme!r} shares patients {sorted(shared)}")
    return [(tr, te) for tr, te in out if len(tr) >= 2 and len(te) >= 1]


def coverage(data, effect):
    """Eyes of ``data`` that have every signature of ``effect`` (all its variants), boolean.

    Surface, operator and efficacy signatures come from ``surfaces.npz`` for every simulated
    eye, equilibrium ones only from a ``signatures.json`` (:func:`skcornea.gap.data.load_run`),
    so the effects of one diagnosis may be compared on different eyes.
    """
    keys = [k for k in effect.signature_keys() if k in data.signatures]
    if not keys:
        return np.zeros(data.n, bool)
    return np.all([np.isfinite(data.signatures[k]) for k in keys], axis=0)


def cross_validate(data, scheme="patient", effects=None):
    """Held-out predictions of every model under ``scheme``.

    Each effect is fitted and tested on the eyes that have its signatures
    (:func:`coverage`), inside the same patient-grouped folds as the baselines; ``selected``
    chooses, in each fold, among the effects that cover every eye (so that the training sums
    of squares it compares are over the same eyes).

    Parameters
    ----------
    data : GapData
        Eyes with a measured post-op Km (others are dropped).
    effects : sequence of Effect, optional
        Candidates (default: the library effects whose signatures ``data`` has).

    Returns
    -------
    dict
        ``tested`` (bool mask over the measured eyes), ``pred`` (model -> held-out predicted
        Km, NaN where not tested or without the effect's signatures), ``thetas`` (effect ->
        list of (theta, key) per fold), ``selected`` (effect chosen per fold),
        ``coverage`` (effect -> bool mask of its eyes), ``candidates`` (the effects
        ``selected`` chooses from), ``data`` (the measured eyes), ``pred_j`` (simulation,
        effects, selected -> held-out post-op power vector (J0, J45), shape (n, 2): the
        Km-fitted parameter applied to the J signatures).
    """
    d = data.subset(data.measured)
    effects = _effects(d, effects)
    n = d.n
    names = list(BASELINES) + [e.name for e in effects] + ["selected"]
    pred = {k: np.full(n, np.nan) for k in names}
    pred_j = {k: np.full((n, 2), np.nan) for k in names if k not in ("bias", "nomogram")}
    thetas = {e.name: [] for e in effects}
    bounds = {e.name: 0 for e in effects}
    cover = {e.name: coverage(d, e) for e in effects}
    candidates = [e.name for e in effects if cover[e.name].all()]
    chosen = []
    tested = np.zeros(n, bool)
    for tr, te in folds(d, scheme):
        train, test = d.subset(tr), d.subset(te)
        tested[te] = True
        pred["simulation"][te] = test.km_post_sim
        pred_j["simulation"][te] = test.j_post_sim
        pred["bias"][te] = fit_bias(train).predict(test)
        pred["nomogram"][te] = fit_nomogram(train).predict(test)
        best = None
        for e in effects:
            m = cover[e.name]
            tr_e, te_e = tr[m[tr]], te[m[te]]
            if len(tr_e) < 2 or len(te_e) == 0:
                continue
            f = fit_effect(e, d.subset(tr_e))
            thetas[e.name].append((f.theta, f.key))
            bounds[e.name] += int(f.at_bound)
            pred[e.name][te_e] = f.predict(d.subset(te_e))
            pred_j[e.name][te_e] = f.predict_j(d.subset(te_e))
            if e.name in candidates and (best is None or f.sse_after < best[0].sse_after):
                best = (f, e)
        if best is not None:
            pred["selected"][te] = best[0].predict(test)
            pred_j["selected"][te] = best[0].predict_j(test)
            chosen.append(best[1].name)
    return {"scheme": scheme, "tested": tested, "pred": pred, "pred_j": pred_j,
            "thetas": thetas,
            "selected": chosen, "data": d, "effects": [e.name for e in effects],
            "at_bound": bounds, "coverage": cover, "candidates": candidates}


def _effects(d, effects):
    lib = library() if effects is None else effects
    return [e for e in lib if any(k in d.signatures and np.isfinite(d.signatures[k]).any()
                                  for k in e.signature_keys())]


def _mean_cluster(y, clusters):
    """:func:`mean_cluster`, or NaN SE with fewer than 2 clusters (too few to cluster)."""
    if len(np.unique(clusters)) < 2 or len(y) < 2:
        nan = float("nan")
        return {"mean": float(np.mean(y)), "se": nan, "t": nan, "p": nan, "dof": 0,
                "ci95": (nan, nan)}
    return mean_cluster(y, clusters)


def _summ(e, clusters):
    m = _mean_cluster(e, clusters)
    return {"mean": m["mean"], "sd": float(np.std(e, ddof=1)) if len(e) > 1 else float("nan"),
            "se_mean": m["se"],
            "ci95": list(m["ci95"]), "rmse": float(np.sqrt(np.mean(e**2))),
            "mse": float(np.mean(e**2))}


def astigmatism_errors(data, tested, pred_j, sim_j):
    r"""Held-out errors of a predicted post-op power vector against the measured one.

    Magnitudes of the vector differences in cylinder units, :math:`2|J_{pred} - J_{meas}|`
    for the post-op keratometric astigmatism and :math:`2|SIA_{pred} - SIA_{meas}|` for the
    surgically induced astigmatism (:math:`SIA = J_{post} - J_{pre}`, the simulated pre-op
    vector for the prediction), with their RMS and the paired comparison (:func:`paired`)
    against the simulation on the same eyes.  None with fewer than 2 eyes with all vectors.
    """
    ok = (tested & np.isfinite(pred_j).all(1) & np.isfinite(sim_j).all(1)
          & np.isfinite(data.j_post_meas).all(1) & np.isfinite(data.j_pre_meas).all(1)
          & np.isfinite(data.j_pre_sim).all(1))
    if ok.sum() < 2:
        return None
    cl = data.patient[ok]
    sia_meas = data.j_post_meas[ok] - data.j_pre_meas[ok]

    def mag(v):
        return 2.0 * np.hypot(v[:, 0], v[:, 1])

    post0, post1 = (mag(p[ok] - data.j_post_meas[ok]) for p in (sim_j, pred_j))
    sia0, sia1 = (mag(p[ok] - data.j_pre_sim[ok] - sia_meas) for p in (sim_j, pred_j))
    return {"n": int(ok.sum()),
            "post_vector_rmse_D": float(np.sqrt(np.mean(post1**2))),
            "post_vs_simulation": paired(post0, post1, cl),
            "sia_vector_rmse_D": float(np.sqrt(np.mean(sia1**2))),
            "sia_vs_simulation": paired(sia0, sia1, cl)}


def paired(e0, e1, clusters):
    """Paired held-out comparison of errors e1 against e0 (module docstring)."""
    from scipy import stats

    d = e0**2 - e1**2
    if np.allclose(d, 0.0):
        return {"mse_reduction": 0.0, "se": 0.0, "p_one_sided": 1.0, "closure": 0.0,
                "closure_ci95": [0.0, 0.0]}
    m = _mean_cluster(d, clusters)
    p1 = float(stats.t.sf(m["t"], m["dof"])) if np.isfinite(m["t"]) else 1.0
    mse0 = float(np.mean(e0**2))
    return {"mse_reduction": m["mean"], "se": m["se"], "p_one_sided": p1,
            "closure": m["mean"] / mse0 if mse0 > 0 else 0.0,
            "closure_ci95": [v / mse0 if mse0 > 0 else 0.0 for v in m["ci95"]]}


def calibration_test(e0, correction, clusters):
    r"""Held-out calibration test of a correction.

    Regress the held-out error of the simulation on the held-out (out-of-fold) correction,
    :math:`e_{0,i} = -\beta\,\hat\Delta_i + \eta_i` (no intercept), with the
    cluster-robust SE; one-sided test of :math:`\beta > 0`.  Under the null (no effect) the
    out-of-fold :math:`\hat\Delta_i` is fitted without eye i's patient and is independent of
    :math:`e_{0,i}`, so the test is valid; it is far more powerful than the paired test of the
    squared errors, which :func:`rank_effects` reports as the size of the improvement.
    """
    from scipy import stats

    c = np.asarray(correction, float)
    if not np.any(c) or len(np.unique(clusters)) < 2:
        return {"slope": 0.0, "se": float("nan"), "p_one_sided": 1.0}
    from skcornea.gap.residuals import ols_cluster

    f = ols_cluster(np.asarray(e0, float), -c[:, None], clusters)
    p1 = float(stats.t.sf(f.t[0], f.dof)) if np.isfinite(f.t[0]) else 1.0
    return {"slope": float(f.coef[0]), "se": float(f.se[0]), "p_one_sided": p1}


def can_mimic(r, theta, prior):
    """Whether an effect whose signature correlates with another's by ``r`` can reproduce that
    effect's correction at ``theta`` inside its own ``prior``: the parameter it would need has
    the sign of ``r * theta``, which the prior must allow."""
    need = np.sign(r) * np.sign(theta)
    if need == 0:
        return False
    return bool(prior[1] > 0) if need > 0 else bool(prior[0] < 0)


def rank_effects(cvr, alpha=ALPHA):
    """Summaries, paired comparisons, ranking and verdict of one :func:`cross_validate`."""
    d = cvr["data"]
    t = cvr["tested"]
    if t.sum() < 2 or len(np.unique(d.patient[t])) < 2:
        return {"scheme": cvr["scheme"], "n_tested": int(t.sum()),
                "patients_tested": int(len(np.unique(d.patient[t]))), "models": {},
                "ranking": [], "verdict": "not enough held-out eyes for this scheme",
                "confounded_with_best": [], "selected_per_fold": cvr["selected"],
                "selected_beats_nomogram": None, "bonferroni_m": len(cvr["effects"]),
                "alpha": alpha}
    meas = d.km_post_meas
    e_all = {k: v - meas for k, v in cvr["pred"].items()}
    e0_all = e_all["simulation"]
    models = {}
    for k, e in e_all.items():
        ok = t & np.isfinite(e)
        if ok.sum() < 2:
            continue
        cl = d.patient[ok]
        models[k] = {**_summ(e[ok], cl), "n": int(ok.sum()),
                     "patients": int(len(np.unique(cl))),
                     "vs_simulation": paired(e0_all[ok], e[ok], cl)}
        if "nomogram" in e_all and k != "nomogram":
            models[k]["vs_nomogram"] = paired(e_all["nomogram"][ok], e[ok], cl)
    for k, v in (cvr.get("pred_j") or {}).items():
        if k in models:
            models[k]["astigmatism"] = astigmatism_errors(d, t, v, cvr["pred_j"]["simulation"])
    m = max(len(cvr["effects"]), 1)
    candidates = cvr.get("candidates", cvr["effects"])
    ranking = []
    for name in cvr["effects"]:
        if name not in models:
            continue
        ok = t & np.isfinite(e_all[name])
        ps = models[name]["vs_simulation"]
        cal = calibration_test(e0_all[ok], cvr["pred"][name][ok] - cvr["pred"]["simulation"][ok],
                               d.patient[ok])
        models[name]["calibration"] = cal
        th = [x[0] for x in cvr["thetas"][name]]
        keys = [x[1] for x in cvr["thetas"][name]]
        ranking.append({"effect": name, "mse_reduction": ps["mse_reduction"], "se": ps["se"],
                        "p_one_sided": ps["p_one_sided"], "closure": ps["closure"],
                        "calibration_slope": cal["slope"], "calibration_p": cal["p_one_sided"],
                        "significant": bool(cal["p_one_sided"] < alpha / m
                                            and ps["mse_reduction"] > 0),
                        "theta_median": float(np.median(th)), "theta_range": [min(th), max(th)],
                        "variant": max(set(keys), key=keys.count),
                        "folds_at_prior_bound": int(cvr["at_bound"][name]),
                        "folds": len(th), "n": models[name]["n"],
                        "patients": models[name]["patients"],
                        "all_eyes": name in candidates})
    ranking.sort(key=lambda r: -r["mse_reduction"])
    best = ranking[0] if ranking else None
    verdict = best["effect"] if best and best["significant"] else "none of the candidates"
    conf = []
    if best:
        from skcornea.gap.effects import get_effect

        s0 = d.signatures.get(best["variant"])
        for r in ranking[1:]:
            s1 = d.signatures.get(r["variant"])
            if s0 is None or s1 is None:
                continue
            ok = np.isfinite(s0) & np.isfinite(s1)
            if ok.sum() > 2 and np.std(s0[ok]) > 0 and np.std(s1[ok]) > 0:
                rr = float(np.corrcoef(s0[ok], s1[ok])[0, 1])
                if abs(rr) >= CONFOUND_R and can_mimic(rr, best["theta_median"],
                                                      get_effect(r["effect"]).prior):
                    conf.append({"effect": r["effect"], "signature_r": rr})
    beats = None
    if "selected" in models and "vs_nomogram" in models["selected"]:
        pn = models["selected"]["vs_nomogram"]
        beats = bool(pn["mse_reduction"] > 0 and pn["p_one_sided"] < alpha)
    return {"scheme": cvr["scheme"], "n_tested": int(t.sum()),
            "patients_tested": int(len(np.unique(d.patient[t]))), "models": models,
            "ranking": ranking,
            "verdict": verdict, "confounded_with_best": conf,
            "selected_per_fold": cvr["selected"], "selected_beats_nomogram": beats,
            "bonferroni_m": m, "alpha": alpha}


def diagnose_effects(data, schemes=SCHEMES, effects=None, alpha=ALPHA):
    """:func:`rank_effects` of :func:`cross_validate` for each scheme."""
    return {s: rank_effects(cross_validate(data, s, effects), alpha) for s in schemes}
