"""The shipped gap model: a correction of the simulated post-operative Km fitted on a cohort
run, so that a new eye is corrected without refitting.

For the effects :math:`k` of the model (the diagnosis' leave-one-patient-out verdict; none
when it is "none of the candidates"), with parameters :math:`\\hat\\theta_k` fitted on the
visible eyes of a run (:func:`skcornea.gap.fit.fit_effect`) and the eye's signatures
:math:`s_k` and second-order coefficients :math:`c_k` (:mod:`skcornea.gap.signatures`),

.. math::

    K^{post}_{m,pred} = K^{post}_{m,sim} + \\sum_k \\left(\\hat\\theta_k s_k
    + c_k \\hat\\theta_k^2\\right),

written ``km_post_pred_D`` next to ``km_post_sim_D`` (:mod:`skcornea.cohort`).  A model with
no effect is the identity (``km_post_pred_D = km_post_sim_D``), and says so.  The diagnosis
scores single effects only, so :func:`fit_model` ships at most one: a joint fit of several
would ship something no held-out score supports.

The model file (JSON, :func:`write_model`) holds the effect names, signature keys, the
parameters with their patient-clustered standard errors, the eyes it was fitted on, the run's
mesh options, the skcornea version, the held-out evidence of the diagnosis (simulation,
selected effect, nomogram, constant offset, same folds) and the empirical nomogram fitted on
the same eyes, flagged as a baseline that ``km_post_pred_D`` does not use.

The package ships :data:`DEFAULT_MODEL` (``skcornea/gap/gap_model.json``); ``"none"``
switches the correction off.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

__all__ = ["MODEL_FORMAT", "FORMAT_VERSION", "DEFAULT_MODEL", "NO_MODEL", "ModelEffect",
           "GapModel", "load_model", "fit_model", "write_model", "eye_signature_keys",
           "predict_from_signatures", "predict_from_surfaces", "predict_from_folder"]

MODEL_FORMAT = "skcornea-gap-model"
FORMAT_VERSION = 1
DEFAULT_MODEL = "default"
"""Name of the model shipped with the package (``skcornea/gap/gap_model.json``)."""
NO_MODEL = "none"
"""The name that switches the correction off (no ``km_post_pred_D``)."""

_PACKAGED = "gap_model.json"


@dataclass(frozen=True)
class ModelEffect:
    """One effect of a gap model.

    Attributes
    ----------
    name, key, kind : str
        Library effect, signature key (with the variant) and kind.
    theta : float
        Fitted parameter (within the prior).
    theta_se : float
        Patient-clustered SE of the unconstrained least-squares estimate (linear part).
    """

    name: str
    key: str
    kind: str
    theta: float
    theta_se: float


@dataclass(frozen=True)
class GapModel:
    """A loaded gap model file (:func:`load_model`).

    Attributes
    ----------
    effects : tuple of ModelEffect
        Empty for the identity.
    model_id : str
        First 16 hex digits of the SHA-256 of the file's content (recorded with every
        prediction, so that a stored prediction of another model is recomputed).
    source : str
        Path of the file.
    content : dict
        The whole file.
    """

    effects: tuple
    model_id: str
    source: str
    content: dict

    @property
    def identity(self):
        return not self.effects

    @property
    def needs_equilibrium(self):
        """Whether an effect needs the converged state (``--gap-signatures``)."""
        return any(e.kind == "equilibrium" for e in self.effects)


def _packaged_path():
    return Path(str(resources.files("skcornea.gap").joinpath(_PACKAGED)))


def load_model(spec=DEFAULT_MODEL):
    """The gap model named by ``spec``.

    Parameters
    ----------
    spec : str, path, GapModel or None
        :data:`DEFAULT_MODEL` (the shipped file), :data:`NO_MODEL` or None (no correction:
        returns None), a path of a model file, or an already loaded model.

    Raises
    ------
    ValueError
        For a missing file or one that is not a gap model (naming the field).
    """
    if spec is None or isinstance(spec, GapModel):
        return spec
    spec = str(spec)
    if spec == NO_MODEL:
        return None
    path = _packaged_path() if spec == DEFAULT_MODEL else Path(spec)
    if not path.is_file():
        raise ValueError(f"gap model = {spec!r}: no such file (give a file written by "
                         f"`skcornea gap fit`, {DEFAULT_MODEL!r} or {NO_MODEL!r})")
    text = path.read_text(encoding="utf-8")
    try:
        content = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"gap model {path}: not JSON ({exc})") from None
    if content.get("format") != MODEL_FORMAT:
        raise ValueError(f"gap model {path}: format = {content.get('format')!r}; expected "
                         f"{MODEL_FORMAT!r}")
    if content.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"gap model {path}: format_version = "
                         f"{content.get('format_version')!r}; this skcornea reads "
                         f"{FORMAT_VERSION}")
    from skcornea.gap.effects import get_effect

    effects = []
    for i, e in enumerate(content.get("effects", [])):
        eff = get_effect(e["name"])
        if e["key"] not in eff.signature_keys():
            raise ValueError(f"gap model {path}: effects[{i}].key = {e['key']!r}; allowed "
                             f"{list(eff.signature_keys())}")
        lo, hi = eff.prior
        if not (np.isfinite(e["theta"]) and lo <= e["theta"] <= hi):
            raise ValueError(f"gap model {path}: effects[{i}].theta = {e['theta']!r}; allowed "
                             f"the prior [{lo}, {hi}] of {eff.name}")
        effects.append(ModelEffect(eff.name, e["key"], eff.kind, float(e["theta"]),
                                   float(e.get("theta_se") or np.nan)))
    digest = hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]
    return GapModel(effects=tuple(effects), model_id=digest, source=str(path), content=content)


# ---------------------------------------------------------------------------------------
# prediction

def model_parameters(model):
    """The model's fitted parameters as JSON values: ``[{"name", "key", "theta"}, ...]``
    (None for no model); two models with equal parameters predict the same correction."""
    if model is None:
        return None
    return [{"name": e.name, "key": e.key, "theta": float(e.theta)} for e in model.effects]


def with_parameters(model, theta):
    """The model with some of its effects' parameters replaced, e.g. refitted in one fold of
    a cross-validation.

    Parameters
    ----------
    model : GapModel
    theta : dict
        Effect name -> new parameter, inside the effect's prior.

    Returns
    -------
    GapModel
        ``content`` updated (``theta``, ``theta_se`` set to NaN: not the fit of the file),
        ``model_id`` the digest of the new content, ``source`` the old one plus the change.

    Raises
    ------
    ValueError
        For an effect the model does not have or a parameter outside its prior.
    """
    from skcornea.gap.effects import get_effect

    names = [e.name for e in model.effects]
    unknown = sorted(set(theta) - set(names))
    if unknown:
        raise ValueError(f"theta: effects {unknown} are not in the gap model ({names})")
    content = json.loads(json.dumps(model.content))
    effects = []
    for e, c in zip(model.effects, content["effects"]):
        if e.name in theta:
            v = float(theta[e.name])
            lo, hi = get_effect(e.name).prior
            if not (np.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"theta[{e.name!r}] = {v!r}: allowed the prior [{lo}, {hi}]")
            e = ModelEffect(e.name, e.key, e.kind, v, float("nan"))
            c["theta"], c["theta_se"] = v, None
        effects.append(e)
    text = json.dumps(content, sort_keys=True)
    change = ", ".join(f"{k} = {float(v):.6g}" for k, v in sorted(theta.items()))
    return GapModel(effects=tuple(effects),
                    model_id=hashlib.sha256(text.encode("utf-8")).hexdigest()[:16],
                    source=f"{model.source} with {change}", content=content)


def eye_signature_keys(model):
    """Signature keys the model needs for one eye."""
    return [e.key for e in model.effects]


def predict_from_signatures(model, signatures):
    """The correction of one eye from its signatures.

    Parameters
    ----------
    model : GapModel
    signatures : dict
        Key -> ``{"km_D": s, "j0_D": ..., "j45_D": ..., "km_curvature_D": c (optional)}``
        (the ``signatures`` of ``signatures.json``).

    Returns
    -------
    dict
        ``model_id``, ``effects`` (names), ``correction_km_D`` [D] (None where a signature is
        missing), ``correction_j_D`` ((J0, J45) [D]: the same parameters times the J
        signatures, first order; None where missing), ``error`` (None, or what is missing).
    """
    out = {"model_id": model.model_id, "effects": [e.name for e in model.effects],
           "correction_km_D": None, "correction_j_D": None, "error": None}
    missing = [e.key for e in model.effects if e.key not in signatures]
    if missing:
        out["error"] = (f"no signature {missing} for this eye"
                        + (" (equilibrium effects need --gap-signatures)"
                           if model.needs_equilibrium else "")
                        + (" (resimulation effects need `skcornea gap signatures`)"
                           if any(e.kind == "resimulation" for e in model.effects) else ""))
        return out
    dk, dj = 0.0, np.zeros(2)
    for e in model.effects:
        s = signatures[e.key]
        dk += e.theta * float(s["km_D"]) + float(s.get("km_curvature_D", 0.0)) * e.theta**2
        dj += e.theta * np.array([s.get("j0_D", np.nan), s.get("j45_D", np.nan)], float)
    out["correction_km_D"] = float(dk)
    if np.all(np.isfinite(dj)):
        out["correction_j_D"] = [float(dj[0]), float(dj[1])]
    return out


def predict_from_surfaces(model, eye_id, procedure, surfaces, signatures=None):
    """The correction of one eye in the simulation's hook: from its full signatures when
    given, else the surface-only ones of the model's effects (cheap: two biconic fits for an
    efficacy effect, plus a few for a surface effect)."""
    from skcornea.gap.effects import STATE_KINDS, get_effect
    from skcornea.gap.signatures import surface_only_signatures

    if signatures is None:
        effects = [get_effect(e.name) for e in model.effects if e.kind not in STATE_KINDS]
        signatures = (surface_only_signatures(eye_id, procedure, surfaces, effects)
                      ["signatures"] if effects else {})
    return predict_from_signatures(model, signatures)


def predict_from_folder(model, eye_dir, eye, stored=None):
    """The correction of one simulated eye from its folder: ``stored`` (the prediction of
    ``summary.json``) when it is of this model, else from ``signatures.json`` or the cached
    surface-only signatures (:func:`skcornea.gap.data.load_run`'s source)."""
    from skcornea.gap.data import _eye_signatures

    if stored and stored.get("model_id") == model.model_id:
        return stored
    if model.identity:
        return predict_from_signatures(model, {})
    try:
        content = _eye_signatures(Path(eye_dir), eye)
    except (OSError, ValueError) as exc:
        content, why = None, f"{type(exc).__name__}: {exc}"
    else:
        why = "no signatures.json or surfaces.npz in the eye folder"
    if content is None:
        out = predict_from_signatures(model, {})
        out["error"] = why
        return out
    return predict_from_signatures(model, content["signatures"])


# ---------------------------------------------------------------------------------------
# fitting

def _summ(m):
    keys = ("n", "patients", "mean", "sd", "se_mean", "ci95", "rmse")
    return {k: m.get(k) for k in keys}


def fit_model(run_dir, data=None, cache=True, resim_dir=None):
    """Fit the gap model of a cohort run folder (the content of the model file).

    The effect is the leave-one-patient-out verdict of the diagnosis
    (:func:`skcornea.gap.report.diagnose_data`); its parameter is refitted on every visible
    eye that has its signatures (the withheld eyes have no measured post-op Km and never
    enter).  The held-out evidence is the diagnosis' own (nothing here is tuned on the
    eyes it is scored on).

    Parameters
    ----------
    run_dir : path
    data : GapData, optional
        Default :func:`skcornea.gap.data.load_run` of ``run_dir``.
    cache : bool
        Write the surface-only signature caches into the run's eye folders.
    resim_dir : path, optional
        A folder of ``skcornea gap signatures --out`` (:func:`skcornea.gap.data.load_run`).
    """
    import skcornea
    from skcornea.gap.cv import coverage
    from skcornea.gap.data import load_run
    from skcornea.gap.effects import get_effect
    from skcornea.gap.fit import fit_effect, fit_nomogram
    from skcornea.gap.report import PAPER_POSTOP_ERROR_D, _jsonable, diagnose_data
    from skcornea.gap.residuals import ols_cluster

    run = Path(run_dir)
    data = load_run(run, cache=cache, resim_dir=resim_dir) if data is None else data
    d = data.subset(data.measured)
    if d.n < 6:
        raise ValueError(f"{run}: {d.n} complete eyes with a measured post-op Km; the fit "
                         "needs at least 6")
    res = diagnose_data(d, schemes=("patient", "procedure", "magnitude"))
    lopo = res["cv"]["patient"]
    verdict = lopo["verdict"]
    effects = []
    fitted_eyes = list(map(str, d.eye))
    if verdict in {r["effect"] for r in lopo["ranking"]}:
        eff = get_effect(verdict)
        m = coverage(d, eff)
        train = d.subset(m)
        f = fit_effect(eff, train)
        s = train.signatures[f.key]
        ols = ols_cluster(-train.residual, s[:, None], train.patient)
        lo, hi = eff.prior
        effects.append({"name": eff.name, "key": f.key, "kind": eff.kind,
                        "parameter": eff.parameter, "unit": eff.unit, "prior": [lo, hi],
                        "theta": f.theta, "theta_se": float(ols.se[0]),
                        "theta_unconstrained": float(ols.coef[0]),
                        "at_prior_bound": f.at_bound,
                        "second_order": bool(np.any(train.curvatures.get(f.key, 0.0))),
                        "n_eyes": int(train.n),
                        "n_patients": int(len(np.unique(train.patient))),
                        "sse_before": f.sse_before, "sse_after": f.sse_after,
                        "astigmatism": ("theta applied to the (J0, J45) signatures: "
                                        "cyl_post_pred_D, axis_post_pred_deg; held out (LOPO,"
                                        " not fitted to them): see held_out.astigmatism")})
        fitted_eyes = list(map(str, train.eye))
    nomo = fit_nomogram(d)
    ms = lopo["models"]
    held = {k: _summ(ms[k]) for k in ("simulation", "selected", "nomogram", "bias") if k in ms}
    if effects and effects[0]["name"] in ms:
        held["shipped_effect"] = _summ(ms[effects[0]["name"]])
        held["shipped_effect_vs_simulation"] = ms[effects[0]["name"]]["vs_simulation"]
        held["shipped_effect_vs_nomogram"] = ms[effects[0]["name"]].get("vs_nomogram")
    if "selected" in ms:
        held["selected_vs_nomogram"] = ms["selected"].get("vs_nomogram")
    held["astigmatism"] = {k: ms[k].get("astigmatism") for k in ("simulation", "selected")
                           if k in ms}
    if effects and effects[0]["name"] in ms:
        held["astigmatism"]["shipped_effect"] = ms[effects[0]["name"]].get("astigmatism")
    other = {}
    for s_name in ("procedure", "magnitude"):
        r = res["cv"][s_name]
        other[s_name] = {"verdict": r["verdict"],
                         **{k: _summ(r["models"][k]) for k in
                            ("simulation", "selected", "nomogram") if k in r["models"]}}
    run_info = {}
    if (run / "run.json").is_file():
        run_info = json.loads((run / "run.json").read_text(encoding="utf-8"))
    procs, counts = np.unique(d.procedure, return_counts=True)
    content = {
        "format": MODEL_FORMAT, "format_version": FORMAT_VERSION,
        "skcornea_version": skcornea.__version__,
        "identity": not effects,
        "description": ("km_post_pred_D = km_post_sim_D + sum(theta * s + c * theta^2) over "
                        "the effects" if effects else
                        "identity: the diagnosis found none of the candidates, "
                        "km_post_pred_D = km_post_sim_D"),
        "effects": effects,
        "selection": {"rule": "leave-one-patient-out verdict of `skcornea gap diagnose` "
                              "(the best effect by held-out MSE reduction whose held-out "
                              "calibration test is significant after Bonferroni); at most one"
                              " effect",
                      "verdict": verdict,
                      "ranking": [{k: r[k] for k in ("effect", "variant", "n", "mse_reduction",
                                                     "se", "calibration_p", "significant",
                                                     "folds_at_prior_bound", "folds")}
                                  for r in lopo["ranking"]]},
        "held_out": {"scheme": "patient", "paper_postop_error_D": list(PAPER_POSTOP_ERROR_D),
                     **held, "other_schemes": other},
        "fitted_on": {"run_dir": str(run), "eyes": fitted_eyes, "n_eyes": len(fitted_eyes),
                      "resim_dir": None if resim_dir is None else str(resim_dir),
                      "visible_eyes": int(d.n),
                      "patients": int(len(np.unique(d.patient))),
                      "procedures": {str(p): int(c) for p, c in zip(procs, counts)},
                      "signature_coverage": res["signature_coverage"],
                      "withheld_eyes": "never used (no measured post-op Km in the package)"},
        "mesh_options": run_info.get("options"),
        "nomogram_baseline": {
            "flag": "empirical baseline, not physics: not used by km_post_pred_D",
            "model": "km_post - km_pre (measured) = a_p + b_p * SE per procedure",
            "coef": {p: {"a_D": a, "b": b} for p, (a, b) in nomo.coef.items()},
            "pooled": {"a_D": nomo.pooled[0], "b": nomo.pooled[1]},
            "fitted_on_eyes": int(d.n)},
    }
    return _jsonable(content)


def write_model(content, path):
    """Write a model file (:func:`fit_model`'s content) atomically; returns the path."""
    from skcornea.io import atomic_write

    atomic_write(Path(path), json.dumps(content, indent=1, sort_keys=False) + "\n")
    return Path(path)
