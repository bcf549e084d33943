r"""Recover the unpressurised (stress-free) reference geometry from a measured, loaded one.

The topography is measured on a cornea loaded by the intraocular pressure: the measured nodes
:math:`x_m` are a *deformed* configuration.  The reference :math:`X` is the configuration that,
once pressurised, reproduces them,

.. math::

    r(X) = X + u(X) - x_m = 0, \qquad R\big(u(X); X\big) = 0,

where :math:`R(u; X)` is the reduced equilibrium residual of :class:`skcornea.model.Model` on the
reference coordinates X (:meth:`~skcornea.model.Model.with_reference`).  Two solvers:

:func:`fixed_point`
    The baseline of the paper (Fantaci et al. 2026, Sect. 2.5, citing Ariza-Gracia et al., Ann
    Biomed Eng 2016): :math:`X_{k+1} = X_k - r(X_k)`, one full forward Newton solve per
    iteration (warm-started from the previous displacement).  It converges linearly, with the
    contraction factor :math:`\|\partial u/\partial X\|`: slowly for soft corneas.
:func:`newton_krylov`
    Sensitivity-driven: the inverse-elastostatics problem (Govindjee & Mihalic, CMAME 1996)
    written in the displacement, :math:`X(q) = x_m - (T q + \lambda g)`, so that the geometric
    condition holds by construction and one nonlinear equation is left,

    .. math::

        G(q) = R\big(q;\, X(q)\big) = 0, \qquad
        \frac{\partial G}{\partial q}\, w = K w - S\, T w, \qquad
        S = \frac{\partial R}{\partial X}\Big|_{q},

    with K the forward tangent and S the shape sensitivity of the forward residual.  Newton's
    update solves :math:`(K - S T)\,\Delta q = -G` by GMRES, right-preconditioned with the
    factorised forward tangent (:math:`(I - S T K^{-1}) z = -G`, :math:`\Delta q = K^{-1} z`);
    S v is a central finite difference in the reference coordinates at fixed q, evaluated
    *exactly* for the moved isoparametric mesh by transporting the quadrature data (see
    :func:`transport_quadrature`; no basis is rebuilt).  A line search
    (``InverseOptions.line_search``: by default along the directional derivative
    :math:`\Delta q \cdot G`, as :mod:`skcornea.newton`; or backtracking on :math:`\|G\|`)
    and a load continuation (cut-back of the pressure) globalise it; when no load
    step below ``min_load_step`` converges, :class:`InverseError` says up to which pressure a
    reference was found.

    This is Newton on the coupled system {R(u; X) = 0, X + u = x_m}: each iteration costs one
    forward linearisation (tangent assembly and factorisation), so the forward problem is never
    solved to convergence on intermediate references.

Distances reported at each iteration
------------------------------------
For the fixed point, the exact geometric residual :math:`|r_n(X_k)|` per node n (max and RMS).
For Newton-Krylov, the geometric residual the forward problem on :math:`X_k` would leave, to
first order: :math:`r(X_k) = -T K_k^{-1} G_k + O(|G_k|^2)` (the forward Newton correction at
the iterate, one back-substitution with the factorisation that the next update uses anyway);
the returned displacement includes that correction.

Fibres
------
The fibre directions are given on the *measured* geometry (the model's fibres at its quadrature
points: for instance the nasal-temporal and superior-inferior directions of the paper, Sect.
2.3).  With ``pull_back_fibres`` (default), the fibres of a reference iterate X are those
directions pulled back through the map from X to the measurement,

.. math::

    a_0 = \frac{\hat F^{-1} a}{|\hat F^{-1} a|}, \qquad \hat F = \frac{\partial x_m}{\partial X}
        = I + \nabla_X (x_m - X),

which is the paper's group's :math:`a_0 = F^{-1} a / |F^{-1} a|` (Ariza-Gracia et al. 2016)
with F taken from the reference iterate to the *measured* configuration rather than to the
current forward solution: the two coincide at convergence, and this choice makes the fibres a
function of X alone, so that both solvers solve the same problem and Newton sees a
differentiable residual.  Without it, the model's own fibre specification is re-evaluated at
the reference points (fibres fixed in the reference).

Constrained (limbus) nodes
--------------------------
Their reference follows the constraints, nothing else: u = T q + lambda g, so a
Dirichlet-fixed node keeps its measured position (u = g = 0), and a node sliding along a unit
vector e (the paper's radial limbus condition from the best-fit-sphere centre) has its
reference on the line :math:`X = x_m - e\, q_n`; with the radial direction that line passes
through the sphere centre, so the constraint direction at the reference is the same e.

Units: mm, MPa.
"""

import copy
from dataclasses import dataclass, field
import json
import logging
import time

import numpy as np
import scipy.sparse.linalg as spla

from skcornea.forms.assembly import QuadratureData, gradients_at_points, values_at_points
from skcornea.forms.hgo import FibreField
from skcornea.forms.kinematics import cofactor, deformation_gradient, det3, inverse_transpose
from skcornea.linsolve import DirectSolver, LinearSolverError
from skcornea.newton import NewtonError, NewtonOptions, solve

__all__ = [
    "METHODS",
    "LINE_SEARCHES",
    "InverseOptions",
    "InverseIteration",
    "InverseResult",
    "InverseError",
    "pull_back_fibres",
    "transport_quadrature",
    "reference_model",
    "fixed_point",
    "newton_krylov",
    "recover_reference",
    "LIMBUS_CONDITIONS",
    "spherical_cornea_model",
    "benchmark_inverse",
]

log = logging.getLogger(__name__)

METHODS = ("newton-krylov", "fixed-point")
LINE_SEARCHES = ("energy", "residual")
LIMBUS_CONDITIONS = ("sliding", "fixed")

# messages of the mesh checks that reject a reference (skcornea.forms.assembly's inverted-element
# check; scikit-fem's facet mapping, which cannot be inverted on a badly distorted element)
_INADMISSIBLE = ("inverted or degenerate", "Newton iteration didn't converge")


class InverseError(RuntimeError):
    """No reference geometry was found; ``history`` lists the iterations tried."""

    def __init__(self, message, history):
        super().__init__(message)
        self.history = history


@dataclass
class InverseOptions:
    """Options of :func:`fixed_point` and :func:`newton_krylov`.

    Attributes
    ----------
    tolerance_mm : float
        Converged when the largest nodal distance between the pressurised reference and the
        measured mesh is at most this [mm] (default 1e-6 mm = 1 nm).
    max_iterations : int
        Reference updates (fixed point) or Newton iterations per load step (Newton-Krylov).
    pull_back_fibres : bool
        Pull the measured fibre directions back to each reference iterate (module docstring).
    newton : NewtonOptions
        Forward solves of the fixed point (and of nothing else).
    warm_start : bool
        Fixed point: start each forward solve from the previous displacement, at full load
        (a cold start from the unloaded state is the fallback).
    divergence_patience : int
        Give up (fixed point) or cut the load step back (Newton-Krylov) after this many
        consecutive iterations with a growing distance.
    fd_step : float
        Newton-Krylov: size of the central finite difference of the shape sensitivity, as the
        largest reference strain :math:`\\max |s \\nabla_X v|` of the perturbation [-].
    forcing_max : float
        Newton-Krylov: largest GMRES relative tolerance (Eisenstat-Walker forcing term cap).
    gmres_restart, gmres_maxiter : int
        Newton-Krylov: GMRES restart length and restarts.
    line_search : {"energy", "residual"}
        Newton-Krylov: the line search (:func:`_line_search`); default ``"energy"``.
    line_search_max : int
        Newton-Krylov: trial steps of the line search.
    armijo : float
        Newton-Krylov, ``"residual"`` line search: sufficient decrease, accept when
        :math:`\\|G(q + \\alpha \\Delta q)\\| \\le (1 - c\\,\\alpha)\\|G(q)\\|`.
    min_load_step : float
        Newton-Krylov: smallest load-factor increment of the continuation before giving up.
    intermediate_tolerance_mm : float
        Newton-Krylov: tolerance of the load steps below full pressure [mm].
    backend : str
        Linear solver backend (:mod:`skcornea.linsolve`).
    """

    tolerance_mm: float = 1e-6
    max_iterations: int = 40
    pull_back_fibres: bool = True
    newton: NewtonOptions = field(default_factory=NewtonOptions)
    warm_start: bool = True
    divergence_patience: int = 3
    fd_step: float = 1e-6
    forcing_max: float = 1e-2
    gmres_restart: int = 40
    gmres_maxiter: int = 2
    line_search: str = "energy"
    line_search_max: int = 10
    armijo: float = 1e-4
    min_load_step: float = 1e-3
    intermediate_tolerance_mm: float = 1e-4
    backend: str = "auto"

    def __post_init__(self):
        for name in ("tolerance_mm", "fd_step", "forcing_max", "armijo", "min_load_step",
                     "intermediate_tolerance_mm"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"InverseOptions.{name} = {v!r}: must be finite and > 0")
        if self.forcing_max >= 1.0:
            raise ValueError(f"InverseOptions.forcing_max = {self.forcing_max!r}: allowed (0, 1)")
        if self.armijo >= 1.0:
            raise ValueError(f"InverseOptions.armijo = {self.armijo!r}: allowed (0, 1)")
        if self.min_load_step > 1.0:
            raise ValueError(
                f"InverseOptions.min_load_step = {self.min_load_step!r}: allowed (0, 1]")
        for name in ("max_iterations", "divergence_patience", "gmres_restart", "gmres_maxiter",
                     "line_search_max"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"InverseOptions.{name} = {v!r}: must be an integer >= 1")
        if self.line_search not in LINE_SEARCHES:
            raise ValueError(f"InverseOptions.line_search = {self.line_search!r}: allowed"
                             f" {LINE_SEARCHES}")
        if not isinstance(self.newton, NewtonOptions):
            raise TypeError("InverseOptions.newton must be a skcornea.newton.NewtonOptions")


@dataclass
class InverseIteration:
    """One reference iterate and the work spent to reach and evaluate it.

    Attributes
    ----------
    iteration : int
        0 for the initial guess (the measured geometry), then one per update.
    load_factor : float
        Fraction of the pressure the iterate is a reference for (1 except in a continuation).
    max_distance_mm, rms_distance_mm : float
        Largest and RMS nodal distance between the pressurised iterate and the measured mesh
        [mm] (Newton-Krylov: the first-order estimate of the module docstring).
    forward_iterations : int
        Forward Newton iterations (tangent assemblies and factorisations) spent.
    krylov_iterations : int
        GMRES iterations (back-substitutions with the forward factorisation) spent.
    residual_evaluations : int
        Forward residual evaluations without tangent (line search, finite differences).
    step_length : float
        Line-search step alpha of the update that produced the iterate (1 for the fixed point).
    relative_residual : float
        Newton-Krylov: :math:`\\|G\\| / \\|G\\|_{ref}` (external load plus reactions); fixed
        point: that of the converged forward solve.
    seconds : float
        Wall time of the iteration.
    """

    iteration: int
    load_factor: float
    max_distance_mm: float
    rms_distance_mm: float
    forward_iterations: int
    krylov_iterations: int = 0
    residual_evaluations: int = 0
    step_length: float = 1.0
    relative_residual: float = float("nan")
    seconds: float = 0.0


@dataclass
class InverseResult:
    """A recovered reference geometry.

    Attributes
    ----------
    method : str
        One of :data:`METHODS`.
    reference_mm : ndarray, shape (3, n_nodes)
        Reference (unpressurised) coordinates of all P2 nodes [mm].
    displacement_mm : ndarray, shape (3 n_nodes,)
        Displacement from the reference to the pressurised state [mm], node n component c at
        ``3 n + c``.
    q : ndarray
        Its reduced unknowns.
    model : skcornea.model.Model
        The model on the reference (with its pulled-back fibres): start every simulation here.
    history : list of InverseIteration
    seconds : float
        Wall time.
    """

    method: str
    reference_mm: np.ndarray
    displacement_mm: np.ndarray
    q: np.ndarray
    model: object
    history: list
    seconds: float

    @property
    def iterations(self):
        """Reference updates performed (the initial guess not counted)."""
        return len(self.history) - 1

    @property
    def forward_iterations(self):
        """Forward Newton iterations (tangent factorisations) spent in all."""
        return sum(h.forward_iterations for h in self.history)

    @property
    def krylov_iterations(self):
        return sum(h.krylov_iterations for h in self.history)

    @property
    def max_distance_mm(self):
        """Largest nodal distance of the last iterate [mm]."""
        return self.history[-1].max_distance_mm


# ------------------------------------------------------------------------------------------
# geometry of a reference iterate


def _nodal(v):
    """Full dof vector (3 n,) -> (3, n) array (C-contiguous, as scikit-fem wants it)."""
    return np.ascontiguousarray(v.reshape(-1, 3).T)


def _flat(x):
    """(3, n) array -> full dof vector (3 n,)."""
    return np.ascontiguousarray(x.T).ravel()


def _distances(r):
    """Max and RMS nodal length of a full dof vector."""
    d = np.linalg.norm(r.reshape(-1, 3), axis=1)
    return float(d.max()), float(np.sqrt(np.mean(d**2)))


def pull_back_fibres(model, measured_mm, fibres):
    r"""Fibres of a reference iterate: measured directions pulled back to it.

    .. math::

        a_0 = \hat F^{-1} a / |\hat F^{-1} a|, \qquad \hat F = I + \nabla_X (x_m - X),

    at the quadrature points of ``model`` (on the reference X), with the measured directions a
    at the same (material) quadrature points (Ariza-Gracia et al., Ann Biomed Eng 2016; see the
    module docstring for the choice of F).

    Parameters
    ----------
    model : skcornea.model.Model
        The model on the reference iterate X.
    measured_mm : ndarray, shape (3, n_nodes)
        Measured node coordinates x_m [mm].
    fibres : FibreField
        Fibre directions on the measured geometry at the model's quadrature points.

    Returns
    -------
    FibreField
        Same weights, pulled-back unit directions.
    """
    d = _flat(np.asarray(measured_mm) - model.mesh.doflocs)
    F = deformation_gradient(gradients_at_points(model.qv, d))
    FiT = inverse_transpose(F)  # F^{-T}_{iJ} = F^{-1}_{Ji}
    a0 = np.einsum("cqiJ,fcqi->fcqJ", FiT, fibres.directions)
    a0 /= np.linalg.norm(a0, axis=-1, keepdims=True)
    return FibreField(a0, fibres.weights)


def reference_model(measured, reference_mm, pull_back=True):
    """The measured model moved onto reference coordinates, with its fibres.

    Parameters
    ----------
    measured : skcornea.model.Model
        Model on the measured (loaded) geometry.
    reference_mm : ndarray, shape (3, n_nodes)
    pull_back : bool
        Pull the measured fibres back (:func:`pull_back_fibres`); else re-evaluate the
        model's fibre specification at the reference points.

    Returns
    -------
    skcornea.model.Model or None
        None if an element of the reference is inverted or degenerate.
    """
    spec = measured.fibres if (pull_back and measured.fibres is not None) else None
    try:
        model = measured.with_reference(reference_mm, fibres=spec)
    except Exception as err:  # scikit-fem raises a bare Exception where it cannot invert a map
        if any(text in str(err) for text in _INADMISSIBLE):
            log.debug("inadmissible reference: %s", err)
            return None
        raise
    if spec is not None:
        model.fibres = pull_back_fibres(model, measured.mesh.doflocs, measured.fibres)
    return model


def transport_quadrature(qd, v, s):
    r"""Quadrature data of the mesh moved by :math:`X \to X + s\,v`, without a new basis.

    The isoparametric map of the moved element is :math:`X_s(\xi) = X(\xi) + s\,v(\xi)`, so
    with :math:`G = I + s\,\nabla_X v` at each quadrature point, exactly,

    .. math::

        \nabla_{X_s} N = \nabla_X N\, G^{-1}, \qquad dV_s = \det G\, dV, \qquad
        N_s\, dA_s = (\operatorname{cof} G)\, N\, dA \ \text{(Nanson)}.

    Parameters
    ----------
    qd : QuadratureData
        Volume or facet data (facets carry normals).
    v : ndarray, shape (n_dofs,)
        Nodal perturbation of the reference coordinates (full dof vector) [mm].
    s : float
        Its scale.

    Returns
    -------
    QuadratureData, ndarray
        The moved data and G, shape (n_cells, n_qp, 3, 3).
    """
    G = deformation_gradient(s * gradients_at_points(qd, v))
    J = det3(G)
    GiT = inverse_transpose(G, J)
    dN = np.einsum("cqaK,cqJK->cqaJ", qd.dN, GiT)
    if qd.normals is None:
        normals, dx = None, qd.dx * J
    else:
        cn = np.einsum("cqiJ,cqJ->cqi", cofactor(G), qd.normals)
        area = np.linalg.norm(cn, axis=-1)
        normals, dx = cn / area[..., None], qd.dx * area
    points = qd.points + s * values_at_points(qd, v)
    return QuadratureData(dN, qd.N, dx, qd.dofs, points, normals, qd.elements), G


def _moved(model, v, s, pull_back):
    """A shallow copy of ``model`` on the reference moved by s v (:func:`transport_quadrature`).

    Pulled-back fibres are convected, :math:`a_0 \\to G a_0 / |G a_0|` (the exact pull-back
    through the moved map); otherwise the fibres are kept.
    """
    new = copy.copy(model)
    new.timings = {}
    new.qv, G = transport_quadrature(model.qv, v, s)
    new.qf = [transport_quadrature(qf, v, s)[0] for qf in model.qf]
    if pull_back and model.fibres is not None:
        a = np.einsum("cqiJ,fcqJ->fcqi", G, model.fibres.directions)
        a /= np.linalg.norm(a, axis=-1, keepdims=True)
        new.fibres = FibreField(a, model.fibres.weights)
    return new


def _check_measured(model):
    if not hasattr(model, "with_reference"):
        raise TypeError("the measured model must be a skcornea.model.Model")
    if not model.pressures:
        raise ValueError("the measured model has no pressure load: its reference is itself")


# ------------------------------------------------------------------------------------------
# fixed point


def _forward(model, q0, opts):
    """Forward solve on a reference iterate: warm start at full load, cold start as fallback.

    Returns (NewtonResult, forward iterations spent, failed-warm-start flag).
    """
    spent = 0
    if q0 is not None:
        try:
            res = solve(model, q0=q0, options=opts.newton, start=1.0)
            return res, res.iterations, False
        except NewtonError as err:
            spent = len(err.history)
            log.info("warm-started forward solve failed (%s): restarting from the unloaded state",
                     err)
    res = solve(model, options=opts.newton)
    return res, spent + res.iterations, q0 is not None


def fixed_point(measured, options=None):
    r"""Reference geometry by the fixed-point update :math:`X_{k+1} = X_k - (x(X_k) - x_m)`.

    Fantaci et al. 2026, Sect. 2.5 (the in-house algorithm of Ariza-Gracia et al., Ann Biomed
    Eng 2016): each iteration pressurises the current reference with a full forward Newton solve
    (:func:`skcornea.newton.solve`) and moves every node back by its mismatch; fibres are pulled
    back to each iterate (module docstring).  Linear convergence, contraction factor
    :math:`\|\partial u/\partial X\|`.

    Parameters
    ----------
    measured : skcornea.model.Model
        The model on the measured (pressurised) geometry, with its pressure loads, constraints
        and the fibre directions of the measured geometry.
    options : InverseOptions, optional

    Returns
    -------
    InverseResult

    Raises
    ------
    InverseError
        If a forward solve fails (the pressure cannot be carried on an iterate), a reference
        iterate has an inverted element, the residual keeps growing, or ``max_iterations`` is
        reached.
    """
    opts = options or InverseOptions()
    _check_measured(measured)
    t_start = time.perf_counter()
    xm = measured.mesh.doflocs
    X = xm.copy()
    model = reference_model(measured, X, opts.pull_back_fibres)
    q = None
    history = []
    growing = 0
    for k in range(opts.max_iterations + 1):
        t0 = time.perf_counter()
        try:
            res, spent, _ = _forward(model, q, opts)
        except NewtonError as err:
            raise InverseError(
                f"fixed point: the forward solve on reference iterate {k} failed ({err}): the"
                " pressure cannot be carried on that reference, so no reference was found"
                " (pressure beyond what the material can carry, or a diverging iteration)",
                history) from err
        r = _flat(X) + res.u - _flat(xm)
        dmax, drms = _distances(r)
        rel = res.history[-1]["relative_residual"] if res.history else 0.0
        history.append(InverseIteration(
            iteration=k, load_factor=1.0, max_distance_mm=dmax, rms_distance_mm=drms,
            forward_iterations=spent, relative_residual=rel,
            seconds=time.perf_counter() - t0))
        log.info("fixed point it %d: max %.3e mm, rms %.3e mm, %d forward iterations, %.2f s",
                 k, dmax, drms, spent, history[-1].seconds)
        if dmax <= opts.tolerance_mm:
            return InverseResult("fixed-point", X, res.u, res.q, model, history,
                                 time.perf_counter() - t_start)
        if k and dmax > history[-2].max_distance_mm:
            growing += 1
            if growing >= opts.divergence_patience:
                raise InverseError(
                    f"fixed point diverges: the largest nodal distance grew for {growing}"
                    f" iterations, to {dmax:.3e} mm (no reference reachable by this iteration;"
                    " the pressure may exceed what the material can carry)", history)
        else:
            growing = 0
        X = _nodal(_flat(X) - r)
        model = reference_model(measured, X, opts.pull_back_fibres)
        if model is None:
            raise InverseError(
                f"fixed point: reference iterate {k + 1} has an inverted element (the update"
                f" of {dmax:.3e} mm is larger than the elements can take): no reference found",
                history)
        q = res.q if opts.warm_start else None
    raise InverseError(
        f"fixed point did not reach tolerance_mm = {opts.tolerance_mm:g} in"
        f" max_iterations = {opts.max_iterations} (last max distance"
        f" {history[-1].max_distance_mm:.3e} mm)", history)


# ------------------------------------------------------------------------------------------
# Newton-Krylov on the inverse-elastostatics residual


class _StepFailed(Exception):
    """A load step of the Newton-Krylov continuation did not converge."""


class _InverseProblem:
    """G(q) = R(q; x_m - T q - lambda g) at one load factor, with its linearisation."""

    def __init__(self, measured, opts):
        self.measured = measured
        self.opts = opts
        self.xm = _flat(measured.mesh.doflocs)
        self.cons = measured.constraints
        self.solver = DirectSolver(opts.backend)
        self.n_eval = 0

    def reference(self, q, lam):
        return _nodal(self.xm - self.cons.expand(q, lam))

    def state(self, q, lam, want_tangent):
        """(model on X(q), evaluation) or (None, None) where inadmissible."""
        model = reference_model(self.measured, self.reference(q, lam), self.opts.pull_back_fibres)
        if model is None:
            return None, None
        with np.errstate(all="ignore"):
            ev = model.evaluate(q, lam, want_tangent=want_tangent)
        if not np.all(np.isfinite(ev.residual)):
            return None, None
        if not want_tangent:
            self.n_eval += 1
        return model, ev

    def factorize(self, model, K):
        sym = model.is_symmetric(K)
        self.solver.factorize(K, symmetric=sym, upper=model.upper(K) if sym else None)

    def shape_sensitivity(self, model, q, lam, v):
        """S v = dR/dX v at fixed q: central difference on the transported quadrature."""
        gv = np.abs(gradients_at_points(model.qv, v)).max()
        if gv == 0.0:
            return np.zeros(model.n_reduced)
        s = self.opts.fd_step / gv
        out = []
        for sign in (1.0, -1.0):
            moved = _moved(model, v, sign * s, self.opts.pull_back_fibres)
            with np.errstate(all="ignore"):
                out.append(moved.evaluate(q, lam, want_tangent=False).residual)
            self.n_eval += 1
        return (out[0] - out[1]) / (2.0 * s)

    def newton_step(self, model, q, lam, G, rtol):
        """Solve (K - S T) dq = -G by GMRES right-preconditioned with K^{-1} (K factorised)."""
        n = len(G)
        count = [0]

        def matvec(z):
            count[0] += 1
            w = self.solver.solve(np.asarray(z).ravel())
            return z - self.shape_sensitivity(model, q, lam, self.cons.expand(w, 0.0))

        A = spla.LinearOperator((n, n), matvec=matvec, dtype=float)
        z, info = spla.gmres(A, -G, rtol=rtol, atol=0.0, restart=self.opts.gmres_restart,
                             maxiter=self.opts.gmres_maxiter)
        if info != 0:
            # the linearisation is far from its preconditioner K: beyond the load that the
            # current step can take
            raise _StepFailed(f"GMRES did not reach rtol {rtol:.1e} in {count[0]} iterations")
        return self.solver.solve(z), count[0]


def _norm(ev):
    return float(np.linalg.norm(ev.residual))


def _line_search(problem, q, dq, lam, G):
    r"""Line search along dq: (alpha, model, evaluation with tangent) or (None, None, None).

    ``"energy"`` (FEBio's, as in :mod:`skcornea.newton`): drive
    :math:`s(\alpha) = \Delta q \cdot G(q + \alpha \Delta q)` towards zero, accept when
    :math:`|s(\alpha)| \le 0.9 |s(0)|`, else secant updates; ``"residual"``: backtracking
    (quadratic interpolation) until :math:`\|G\|` decreases sufficiently (Armijo).  Steps to
    an inadmissible state (inverted reference element, non-finite residual) are halved.
    """
    opts = problem.opts
    g0 = float(np.linalg.norm(G))
    s0 = float(dq @ G)
    alpha = 1.0
    best = None
    for _ in range(opts.line_search_max):
        model, ev = problem.state(q + alpha * dq, lam, want_tangent=alpha == 1.0)
        if model is None:
            alpha *= 0.5
            continue
        if opts.line_search == "energy":
            s = float(dq @ ev.residual)
            if best is None or abs(s) < abs(best[0]):
                best = (s, alpha, model, ev)
            if abs(s) <= 0.9 * abs(s0) or s * s0 > 0:
                break
            alpha = float(np.clip(alpha * s0 / (s0 - s), 0.1 * alpha, 0.9 * alpha))
            continue
        gn = _norm(ev)
        if gn <= (1.0 - opts.armijo * alpha) * g0:
            best = (gn, alpha, model, ev)
            break
        # minimiser of the quadratic through phi(0) = g0^2, phi'(0) = -2 g0^2, phi(alpha)
        denom = gn**2 - g0**2 + 2.0 * g0**2 * alpha
        trial = g0**2 * alpha**2 / denom if denom > 0 else 0.5 * alpha
        alpha = float(np.clip(trial, 0.1 * alpha, 0.5 * alpha))
    if best is None:
        return None, None, None
    _, alpha, model, ev = best
    if ev.tangent is None:
        ev = model.evaluate(q + alpha * dq, lam, want_tangent=True)
    return alpha, model, ev


def _load_step(problem, q, lam, tol, history, clock):
    """Newton-Krylov iterations at load factor lam from q; returns (q, model, correction)."""
    opts = problem.opts
    model, ev = problem.state(q, lam, want_tangent=True)
    if model is None:
        raise _StepFailed("the starting reference is inadmissible")
    krylov = evals = growing = 0
    alpha = 1.0
    g_prev = eta_prev = None
    for k in range(opts.max_iterations + 1):
        try:
            problem.factorize(model, ev.tangent)
            delta = problem.solver.solve(ev.residual)  # -delta: the forward Newton correction
        except LinearSolverError as err:
            raise _StepFailed(f"linear solver: {err}") from err
        dmax, drms = _distances(problem.cons.expand(delta, 0.0))
        g = _norm(ev)
        rel = g / max(ev.reference_norm, 1e-300)
        history.append(InverseIteration(
            iteration=len(history), load_factor=lam, max_distance_mm=dmax,
            rms_distance_mm=drms, forward_iterations=1, krylov_iterations=krylov,
            residual_evaluations=evals, step_length=alpha, relative_residual=rel,
            seconds=time.perf_counter() - clock[0]))
        clock[0] = time.perf_counter()
        log.info("newton-krylov it %d (load %.4g): max %.3e mm, rms %.3e mm, |G|/ref %.2e,"
                 " %d krylov, alpha %.3g, %.2f s", history[-1].iteration, lam, dmax, drms, rel,
                 krylov, alpha, history[-1].seconds)
        if dmax <= tol:
            return q, model, delta
        growing = growing + 1 if k and dmax > history[-2].max_distance_mm else 0
        if growing >= opts.divergence_patience:
            raise _StepFailed(f"the distance grew for {growing} iterations (to {dmax:.3e} mm)")
        if k == opts.max_iterations:
            break
        # Eisenstat-Walker forcing term (choice 2, with the safeguard)
        if g_prev is None:
            eta = opts.forcing_max
        else:
            eta = 0.9 * (g / g_prev) ** 2
            if 0.9 * eta_prev**2 > 0.1:
                eta = max(eta, 0.9 * eta_prev**2)
            eta = min(opts.forcing_max, eta)
        n0 = problem.n_eval
        try:
            dq, krylov = problem.newton_step(model, q, lam, ev.residual, eta)
        except LinearSolverError as err:
            raise _StepFailed(f"linear solver: {err}") from err
        alpha, model_new, ev_new = _line_search(problem, q, dq, lam, ev.residual)
        evals = problem.n_eval - n0
        if alpha is None:
            raise _StepFailed("the line search found no decrease of the residual")
        q = q + alpha * dq
        model, ev = model_new, ev_new
        g_prev, eta_prev = g, eta
    raise _StepFailed(f"no convergence in max_iterations = {opts.max_iterations}")


def newton_krylov(measured, options=None):
    r"""Reference geometry by Newton-Krylov on the inverse-elastostatics residual.

    Solves :math:`G(q) = R(q; x_m - T q - g) = 0` (module docstring; Govindjee & Mihalic, CMAME
    1996, in displacement form): inexact Newton, the Jacobian-vector product
    :math:`(K - S T) w` with the forward tangent K and the shape sensitivity S (central finite
    difference on the exactly transported quadrature, :func:`transport_quadrature`), GMRES
    right-preconditioned with the factorised K, Eisenstat-Walker forcing, a line search
    (:func:`_line_search`: ``"energy"``, the default, or ``"residual"`` backtracking on
    :math:`\|G\|`), and a continuation in the pressure (halving the load step on
    failure, from the last converged load factor, with a proportional predictor).

    Parameters
    ----------
    measured : skcornea.model.Model
        The model on the measured (pressurised) geometry.
    options : InverseOptions, optional

    Returns
    -------
    InverseResult

    Raises
    ------
    InverseError
        If no load step of at least ``min_load_step`` converges: no stress-free reference with
        admissible (non-inverted) elements carries the pressure beyond the load factor reached.
    """
    opts = options or InverseOptions()
    _check_measured(measured)
    t_start = time.perf_counter()
    problem = _InverseProblem(measured, opts)
    history = []
    lam_done, q_done = 0.0, np.zeros(measured.n_reduced)
    dlam = 1.0
    clock = [t_start]
    while True:
        lam = min(lam_done + dlam, 1.0)
        q = q_done * (lam / lam_done) if lam_done > 0 else q_done.copy()
        tol = opts.tolerance_mm if lam >= 1.0 else max(opts.tolerance_mm,
                                                         opts.intermediate_tolerance_mm)
        try:
            q, model, delta = _load_step(problem, q, lam, tol, history, clock)
        except _StepFailed as err:
            dlam = 0.5 * (lam - lam_done)
            log.info("newton-krylov: load factor %.4g failed (%s): cutting back to %.4g", lam,
                     err, dlam)
            if dlam < opts.min_load_step:
                p = sum(abs(ld.pressure_mpa) for ld in measured.pressures)
                raise InverseError(
                    f"no reference geometry found: the inverse problem converged up to load"
                    f" factor {lam_done:.4g} (pressure {lam_done * p:.4g} of {p:.4g} MPa) and"
                    f" failed beyond it ({err}) with load steps down to min_load_step ="
                    f" {opts.min_load_step:g}: the pressure exceeds what the material can carry"
                    f" on this geometry with an admissible (non-inverted) reference", history
                ) from None
            continue
        if lam >= 1.0:
            break
        lam_done, q_done = lam, q
        dlam = min(2.0 * dlam, 1.0 - lam_done)
    problem.solver.release()
    q_eq = q - delta  # the forward Newton correction on the final reference
    return InverseResult("newton-krylov", problem.reference(q, 1.0),
                         measured.displacement(q_eq, 1.0), q_eq, model, history,
                         time.perf_counter() - t_start)


def recover_reference(measured, method="newton-krylov", options=None):
    """Recover the unpressurised reference of ``measured`` with one of :data:`METHODS`."""
    if method not in METHODS:
        raise ValueError(f"method = {method!r}: allowed {METHODS}")
    return (newton_krylov if method == "newton-krylov" else fixed_point)(measured, options)


# ------------------------------------------------------------------------------------------
# benchmark


def spherical_cornea_model(c10_kpa, k1_kpa, k2, iop_mmhg, element_size_mm=0.8,
                           limbus="sliding", anterior_radius_mm=7.8, posterior_radius_mm=6.5,
                           cct_mm=0.5, limbus_diameter_mm=11.5, bulk_modulus_mpa=5.0):
    """The benchmark cornea, as measured: spherical surfaces, HGO, IOP on the posterior face.

    Anterior sphere of radius ``anterior_radius_mm`` through the origin, posterior sphere of
    radius ``posterior_radius_mm`` through (0, 0, -cct), layered P2 mesh
    (:func:`skcornea.meshes.create_cornea_mesh`) out to the limbus cylinder; two fibre families
    along x (nasal-temporal) and y (superior-inferior) on this measured geometry (the paper's
    Sect. 2.3, without the limbal circumferential family); IOP as a follower pressure on the
    posterior face; limbus nodes either ``"sliding"`` along the radial direction from the
    centre of the best-fit sphere of the anterior nodes (the paper's Sect. 2.5) or
    ``"fixed"``.

    Returns
    -------
    skcornea.model.Model
    """
    from skfem import Basis, ElementTetP2

    from skcornea import units
    from skcornea.forms.constraints import build_constraints
    from skcornea.forms.hgo import HGOParameters
    from skcornea.geometry import best_fit_sphere
    from skcornea.meshes import create_cornea_mesh
    from skcornea.model import Model, PressureLoad

    if limbus not in LIMBUS_CONDITIONS:
        raise ValueError(f"limbus = {limbus!r}: allowed {LIMBUS_CONDITIONS}")
    ra, rp, t = float(anterior_radius_mm), float(posterior_radius_mm), float(cct_mm)

    def anterior(x, y):
        return np.sqrt(ra**2 - x**2 - y**2) - ra

    def posterior(x, y):
        return np.sqrt(rp**2 - x**2 - y**2) - rp - t

    def fibres(X):
        a = np.zeros((2, len(X), 3))
        a[0, :, 0] = 1.0
        a[1, :, 1] = 1.0
        return a

    mesh = create_cornea_mesh(anterior, posterior, limbus_diameter_mm, element_size_mm)
    basis = Basis(mesh, ElementTetP2())
    rim = np.unique(basis.get_dofs("limbus").flatten())
    n = mesh.doflocs.shape[1]
    if limbus == "fixed":
        cons = build_constraints(n, fixed_dofs=(3 * rim[:, None] + np.arange(3)).ravel())
    else:
        front = np.unique(basis.get_dofs("anterior").flatten())
        centre = np.asarray(best_fit_sphere(mesh.doflocs[:, front].T).center_mm)
        e = mesh.doflocs[:, rim].T - centre
        cons = build_constraints(n, directions=(rim, e / np.linalg.norm(e, axis=1,
                                                                          keepdims=True)))
    material = HGOParameters.from_kpa(c10_kpa, k1_kpa, k2, bulk_modulus_mpa=bulk_modulus_mpa)
    load = PressureLoad(mesh.boundaries["posterior"], units.mmhg_to_mpa(iop_mmhg), name="IOP")
    return Model(mesh, material, cons, [load], fibres=fibres)


def benchmark_inverse(eye_ids=("R17", "R38"), element_size_mm=0.8, limbus="sliding",
                      tolerance_mm=1e-6, iop_mmhg=None, stream=None):
    """Forward Newton iterations of both solvers on the softest and stiffest cohort eyes.

    For each eye, the cohort's C10, k1, k2 and wIOP (``materials.csv``; R17: C10 = 14.9 kPa,
    R38: 112 kPa) on :func:`spherical_cornea_model`; both solvers to ``tolerance_mm``.  Prints
    one JSON object (and returns it as a dict): per eye, forward iterations, reference updates,
    Krylov iterations, final max distance [mm], wall time [s] of each solver, and the ratio
    of forward iterations Newton-Krylov / fixed point.

    Parameters
    ----------
    eye_ids : sequence of str
    element_size_mm : float
    limbus : {"sliding", "fixed"}
    tolerance_mm : float
    iop_mmhg : float, optional
        Override the cohort's wIOP.
    stream : file-like, optional
        Where to print (default stdout).
    """
    from skcornea.cohort_data import load_eye

    out = {"element_size_mm": element_size_mm, "limbus": limbus, "tolerance_mm": tolerance_mm,
           "eyes": {}}
    opts = InverseOptions(tolerance_mm=tolerance_mm)
    for eye_id in eye_ids:
        eye = load_eye(eye_id)
        mat = eye.material
        iop = eye.iop.value_mmhg if iop_mmhg is None else iop_mmhg
        model = spherical_cornea_model(mat.c10_kpa, mat.k1_kpa, mat.k2, iop, element_size_mm,
                                       limbus, bulk_modulus_mpa=mat.bulk_modulus_kpa * 1e-3)
        entry = {"c10_kpa": mat.c10_kpa, "k1_kpa": mat.k1_kpa, "k2": mat.k2, "iop_mmhg": iop,
                 "n_nodes": model.mesh.doflocs.shape[1]}
        for method in METHODS:
            res = recover_reference(model, method, opts)
            entry[method] = {
                "forward_iterations": res.forward_iterations,
                "reference_updates": res.iterations,
                "krylov_iterations": res.krylov_iterations,
                "max_distance_mm": res.max_distance_mm,
                "seconds": round(res.seconds, 3),
            }
        entry["forward_iteration_ratio"] = (entry["newton-krylov"]["forward_iterations"]
                                            / entry["fixed-point"]["forward_iterations"])
        out["eyes"][eye_id] = entry
    print(json.dumps(out, indent=2), file=stream)
    return out
