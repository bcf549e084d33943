"""The gap diagnosis' hook into :func:`skcornea.simulate.simulate_eye`.

:func:`write_eye_outputs` is called by ``simulate_eye`` with the pre-operative and the final
state of one eye, before ``summary.json`` is written (so a resumed cohort run never sees an eye
without them):

- always ``surfaces.npz``: the pre- and post-operative anterior (optical) surfaces as facet
  quadrature points with their current area weights (:func:`skcornea.gap.signatures.save_surfaces`),
  a few hundred kB; enough for the surface, operator and efficacy signatures later;
- with ``signatures=True`` also ``signatures.json``: every library effect's signature,
  including the tangent-linear equilibrium ones that need the converged state
  (:func:`skcornea.gap.signatures.eye_signatures`; a few seconds to a minute per eye);
- with a gap model (:mod:`skcornea.gap.model`), its correction of the post-op Km, which
  ``simulate_eye`` records in ``summary.json`` (``gap.prediction``) and the cohort tables
  turn into ``km_post_pred_D``.

A failure here is logged and recorded in the returned dict, never raised: the diagnosis must
not cost the simulation.
"""

from __future__ import annotations

import logging
import os
import time

__all__ = ["SURFACES_FILE", "SIGNATURES_FILE", "write_eye_outputs"]

log = logging.getLogger(__name__)

SURFACES_FILE = "surfaces.npz"
SIGNATURES_FILE = "signatures.json"


def write_eye_outputs(out_dir, eye, pre_state, post_state, signatures=False,
                      gap_model=None):
    """Write ``surfaces.npz`` (and ``signatures.json``) into ``out_dir``, and the gap model's
    correction of the post-op Km.

    Parameters
    ----------
    out_dir : path
    eye : skcornea.eye.Eye
    pre_state : tuple
        (model, u, surface, elements) of the pre-operative state.
    post_state : tuple
        (model, u, surface, elements) of the final state.
    signatures : bool
        Also compute and write the signatures.
    gap_model : str, path or GapModel, optional
        The gap model whose correction is computed (:func:`skcornea.gap.model.load_model`;
        None or ``"none"``: no correction).  Its surface and efficacy signatures come from
        the surfaces; an equilibrium effect needs ``signatures=True``.

    Returns
    -------
    dict
        ``files`` written, ``seconds``, ``error`` (None when all went well) and
        ``prediction`` (:func:`skcornea.gap.model.predict_from_signatures`, or None).
    """
    from skcornea.gap import signatures as sig
    from skcornea.gap.model import load_model, predict_from_surfaces

    t0 = time.perf_counter()
    files, error, prediction = [], None, None
    try:
        pre = sig.anterior_surface(*pre_state)
        post = sig.anterior_surface(*post_state)
        sig.save_surfaces(os.path.join(out_dir, SURFACES_FILE), pre, post, eye=eye.eye_id,
                          pre_surface=pre_state[2], post_surface=post_state[2])
        files.append(SURFACES_FILE)
        surfaces = {"pre": pre, "post": post}
        content = None
        operated = eye.plan is not None and post_state[0] is not pre_state[0]
        if signatures and operated:
            content = sig.eye_signatures(eye, *post_state, surfaces)
            content["seconds"] = time.perf_counter() - t0
            sig.write_signatures(os.path.join(out_dir, SIGNATURES_FILE), content)
            files.append(SIGNATURES_FILE)
        model = load_model(gap_model)
        if model is not None and operated:
            prediction = predict_from_surfaces(
                model, eye.eye_id, eye.plan.procedure.value, surfaces,
                None if content is None else content["signatures"])
    except Exception as exc:  # noqa: BLE001 -- never fail the simulation
        error = f"{type(exc).__name__}: {exc}"
        log.warning("%s: gap outputs failed: %s", eye.eye_id, error)
    return {"files": files, "seconds": time.perf_counter() - t0, "error": error,
            "prediction": prediction}
