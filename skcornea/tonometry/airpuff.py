r"""Dynamic simulation of the Corvis ST air puff on an eye model.

The structural model (no fluid-structure interaction):

- the HGO cornea of :func:`skcornea.eyemodel.build_eye_model` on its unpressurised reference
  (:func:`skcornea.inverse.recover_reference`), pressurised to the IOP: the initial state;
- inertia: consistent P2 mass, corneal density :data:`CORNEA_DENSITY_T_PER_MM3`
  = 1.05e-9 t/mm^3 (1050 kg/m^3) [lit: ~1050 kg/m^3, e.g. Ariza-Gracia et al. 2015];
  the aqueous humour's inertia is *not* modelled [assumption: the group's FSI models
  include the humours as a fluid; here they act only through the IOP];
- damping: Rayleigh, damping ratio :attr:`AirPuffOptions.damping_ratio` (default 0.1 at
  100 Hz and 3 kHz, less in between) [assumption: a structural stand-in for the viscoelasticity
  of the stroma and the damping of the humours];
- the IOP as a follower pressure on the posterior surface rising with the volume the cornea
  displaces into the eye, Friedenwald's ocular rigidity
  :math:`P = P_0 10^{K \Delta V}`, K = :data:`FRIEDENWALD_RIGIDITY_PER_UL` = 0.0215 /uL
  (Friedenwald, Am J Ophthalmol 1937; in vivo measurements give 0.0126 /uL on average,
  Pallikaris et al., IOVS 2005) -- see :class:`skcornea.tonometry.loads.IOPWithOcularRigidity`;
- the limbus: the paper's radial sliding (Sect. 2.5), optionally with an elastic (Winkler)
  support standing in for the sclera, whose presence changes the NCT response (Kling &
  Marcos, IOVS 2013; the paper, Sect. 2.5: "the sclera matters for NCT"), or fully fixed;
  see :class:`LimbusSupport`;
- the air puff: a follower pressure on the anterior surface, :class:`AirPuffProfile`.

Air-puff load [assumptions, from the literature, not fitted to anything here]
-----------------------------------------------------------------------------
:math:`p(r, t) = p_{max}\, s(r)\, \tau(t)`, r the distance from the optical axis in the
reference configuration (the nozzle is aligned with the apex):

- spatial: a Gaussian :math:`s(r) = 2^{-(r/r_{1/2})^2}` with half-pressure radius
  :math:`r_{1/2}` = 1.5 mm, i.e. ~6 % of the peak at r = 3 mm: the shape of the CFD pressure
  profiles on the cornea of a 2.4 mm nozzle 11 mm from the eye (Ariza-Gracia et al., PLoS
  One 2015, Fig. 3b; Muench et al., Exp Mech 2019) [check the width against them];
- temporal: a symmetric bell rising from zero at the onset to its peak at 15 ms and back to
  zero at 30 ms, the duration and peak time of the measured Corvis profiles (Ariza-Gracia et
  al. 2015 Fig. 3a; ``shared/FORMULAS.md``; the CFD jet of Maklad et al. 2020 lasts 30 ms):
  :math:`\tau(t) = (e^{-(t - t_p)^2 / 2\sigma^2} - \epsilon)/(1 - \epsilon)` on
  :math:`|t - t_p| \le T/2`, 0 outside, :math:`\sigma = (T/2)/\sqrt{2 \ln 100}` (the
  Gaussian has fallen to :math:`\epsilon` = 1 % at the ends and is shifted to start at 0);
- peak pressure at the apex :math:`p_{max}` = 100 mmHg (13.3 kPa) [assumption, check: below
  the ~25 kPa nozzle-inlet pressure identified by Muench et al. 2019, and the apex sits inside
  the jet's potential core (11 mm = 4.6 nozzle diameters)];
- onset at the first frame (t = 0) [assumption].

The device records 140 frames at 4330 frames/s (32.3 ms); the integrator's velocity at the
frame times gives the apex velocity; :mod:`skcornea.tonometry.observables` extracts the
device observables.

Energy diagnostic (not a device observable)
-------------------------------------------
Eq. (1) rests on an energy balance on the anterior surface (the paper, Sect. 2.3): the
instant at which the work of the air puff equals the work of the IOP was found, in the group's
FSI simulations, to be the instant of maximum apex velocity.  Each run also records, per
frame, the power of the air pressure on the cornea :math:`\int p_{air}\, v \cdot (-n)\, da`
and the IOP times the volume rate swept inward by the anterior surface
:math:`P \int v \cdot (-n)\, da` (n the outward normal of the anterior surface; both are the
reduced residual of a follower pressure dotted with the reduced velocity), their cumulative
works, and the first time the two works are equal
(:func:`~skcornea.tonometry.observables.work_balance_time`), so that the two instants can be
compared (``docs/tonometry.rst``).
"""

from dataclasses import dataclass, field, replace
from enum import Enum
import io
import json
from pathlib import Path
import sys
import time

import numpy as np

from skcornea import units
from skcornea.tonometry.dynamics import (DynamicOptions, RayleighDamping, integrate,
                                         mass_matrix)
from skcornea.tonometry.loads import ElasticSupport, IOPWithOcularRigidity, SurfacePressure
from skcornea.tonometry.observables import (AirPuffObservables, SurfaceSampler,
                                            cumulative_work, extract_observables,
                                            work_balance_time)

__all__ = ["CORNEA_DENSITY_T_PER_MM3", "FRIEDENWALD_RIGIDITY_PER_UL", "CORVIS_FRAME_RATE_HZ",
           "CORVIS_FRAMES", "LimbusSupport", "AirPuffProfile", "AirPuffOptions", "AirPuffResult",
           "scleral_support_stiffness", "run_airpuff", "simulate_airpuff", "benchmark_wiop",
           "airpuff_refinement", "refinement_orders", "REFINEMENT_QUANTITIES"]

CORNEA_DENSITY_T_PER_MM3 = 1.05e-9
"""Corneal density 1050 kg/m^3 in t/mm^3."""

FRIEDENWALD_RIGIDITY_PER_UL = 0.0215
"""Friedenwald's coefficient of ocular rigidity K [1/uL] (log10 P per uL injected)."""

CORVIS_FRAME_RATE_HZ = 4330.0
CORVIS_FRAMES = 140


class LimbusSupport(Enum):
    """Boundary condition of the limbus face during the air puff."""

    SLIDING = "sliding"
    """The paper's condition: nodes slide freely along the radius of the best-fit sphere."""
    ELASTIC = "elastic"
    """Radial sliding resisted by a Winkler support (the sclera), unstressed at the IOP."""
    FIXED = "fixed"
    """All displacements fixed."""


def scleral_support_stiffness(young_modulus_mpa=3.0, thickness_mm=0.6, radius_mm=12.0,
                              poisson=0.49):
    r"""Winkler stiffness [MPa/mm] of the limbus support from a spherical scleral shell.

    A thin spherical shell of radius R, thickness t, Young's modulus E and Poisson's ratio nu
    expands by :math:`w = p R^2 (1 - \nu) / (2 E t)` under a pressure p, so the pressure per
    unit radial displacement is :math:`k = 2 E t / ((1 - \nu) R^2)`.  Defaults: E = 3 MPa
    (the order of the in vivo scleral tangent modulus at physiological IOP), t = 0.6 mm
    (limbal/anterior sclera, Olsen et al. 1998), R = 12 mm: k = 0.049 MPa/mm.  A crude stand-in
    for the sclera [assumption: it stiffens the limbus by the order of magnitude of the
    globe's expansion stiffness, not a model of the sclera's bending].
    """
    for name, v in (("young_modulus_mpa", young_modulus_mpa), ("thickness_mm", thickness_mm),
                    ("radius_mm", radius_mm)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} = {v!r}: must be finite and > 0")
    if not (0 <= poisson < 0.5):
        raise ValueError(f"poisson = {poisson!r}: allowed [0, 0.5)")
    return 2.0 * young_modulus_mpa * thickness_mm / ((1.0 - poisson) * radius_mm ** 2)


@dataclass(frozen=True)
class AirPuffProfile:
    """Spatial and temporal air-pressure profile on the anterior surface (module docstring).

    Attributes
    ----------
    peak_pressure_mmhg : float
        Pressure at the apex at the peak [mmHg], in (0, 300].
    half_pressure_radius_mm : float
        Radius where the pressure is half the apex value [mm], in [0.3, 5].
    peak_time_ms : float
        Time of the peak after the start of the recording [ms].
    duration_ms : float
        Duration of the pulse [ms], in [5, 40].
    onset_ms : float
        Start of the pulse [ms]; the peak is at ``onset_ms + duration_ms / 2`` unless
        ``peak_time_ms`` is given (it must then lie inside the pulse).
    """

    peak_pressure_mmhg: float = 100.0
    half_pressure_radius_mm: float = 1.5
    peak_time_ms: float = 15.0
    duration_ms: float = 30.0
    onset_ms: float = 0.0
    tail_fraction: float = field(default=0.01, repr=False)

    def __post_init__(self):
        v = self.peak_pressure_mmhg
        if not (np.isfinite(v) and 0.0 < v <= 300.0):
            raise ValueError(f"AirPuffProfile.peak_pressure_mmhg = {v!r}: allowed (0, 300] mmHg")
        for name, lo, hi, unit in (("half_pressure_radius_mm", 0.3, 5.0, "mm"),
                                   ("duration_ms", 5.0, 40.0, "ms"),
                                   ("onset_ms", -10.0, 20.0, "ms")):
            v = getattr(self, name)
            if not (np.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"AirPuffProfile.{name} = {v!r}: allowed [{lo}, {hi}] {unit}")
        if abs((self.peak_time_ms - self.onset_ms) - 0.5 * self.duration_ms) > 1e-9:
            raise ValueError(f"AirPuffProfile: peak_time_ms = {self.peak_time_ms} must be"
                             f" onset_ms + duration_ms / 2 = {self.onset_ms + 0.5 * self.duration_ms}"
                             " (the profile is symmetric)")

    @property
    def sigma_ms(self):
        """Standard deviation of the temporal Gaussian [ms]."""
        return 0.5 * self.duration_ms / np.sqrt(2.0 * np.log(1.0 / self.tail_fraction))

    def spatial(self, r_mm):
        """s(r) = 2^(-(r / r_half)^2), 1 on the axis."""
        r = np.asarray(r_mm, dtype=float)
        return np.exp2(-(r / self.half_pressure_radius_mm) ** 2)

    def temporal(self, t_ms):
        """tau(t) in [0, 1]: 0 outside the pulse, 1 at the peak."""
        t = np.asarray(t_ms, dtype=float)
        g = np.exp(-0.5 * ((t - self.peak_time_ms) / self.sigma_ms) ** 2)
        eps = self.tail_fraction
        inside = np.abs(t - self.peak_time_ms) <= 0.5 * self.duration_ms
        out = np.where(inside, (g - eps) / (1.0 - eps), 0.0)
        return float(out) if out.ndim == 0 else out

    def pressure_mmhg(self, r_mm, t_ms):
        """p(r, t) [mmHg]."""
        return self.peak_pressure_mmhg * self.spatial(r_mm) * self.temporal(t_ms)


@dataclass(frozen=True)
class AirPuffOptions:
    """Options of the air-puff simulation.

    Attributes
    ----------
    density_t_per_mm3 : float
        Corneal density [t/mm^3].
    frame_rate_hz : float
        Frames per second of the output (Corvis ST: 4330).
    n_frames : int
        Number of frames (Corvis ST: 140); the first is t = 0.
    substeps : int
        Time steps per frame interval.
    damping_ratio : float
        Rayleigh damping ratio at ``damping_band_hz`` (less in between).
    damping_band_hz : tuple of float
        The two frequencies [Hz] of the Rayleigh fit.
    ocular_rigidity_per_ul : float
        Friedenwald's K [1/uL]; 0 keeps the IOP constant.
    limbus_support : LimbusSupport
    sclera_stiffness_mpa_per_mm : float
        Winkler stiffness of the ELASTIC support (:func:`scleral_support_stiffness`).
    profile_half_width_mm : float
        Half-width of the sampled horizontal meridian [mm] (clipped inside the limbus).
    profile_points : int
        Samples along the meridian (odd, so that one is at the apex).
    fit_half_width_mm : float
        Window of the applanation criterion (:mod:`~skcornea.tonometry.observables`).
    recover_reference : bool
        Start from the recovered unpressurised reference (:func:`simulate_airpuff`); False:
        the measured geometry is the reference and the IOP deforms it [approximation].
    dynamics : DynamicOptions
    """

    density_t_per_mm3: float = CORNEA_DENSITY_T_PER_MM3
    frame_rate_hz: float = CORVIS_FRAME_RATE_HZ
    n_frames: int = CORVIS_FRAMES
    substeps: int = 1
    damping_ratio: float = 0.1
    damping_band_hz: tuple = (100.0, 3000.0)
    ocular_rigidity_per_ul: float = FRIEDENWALD_RIGIDITY_PER_UL
    limbus_support: LimbusSupport = LimbusSupport.ELASTIC
    sclera_stiffness_mpa_per_mm: float = field(default_factory=scleral_support_stiffness)
    profile_half_width_mm: float = 4.0
    profile_points: int = 81
    fit_half_width_mm: float = 1.0
    recover_reference: bool = True
    dynamics: DynamicOptions = field(default_factory=DynamicOptions)

    def __post_init__(self):
        object.__setattr__(self, "limbus_support", LimbusSupport(self.limbus_support))
        if not (100.0 <= self.frame_rate_hz <= 1e6):
            raise ValueError(f"frame_rate_hz = {self.frame_rate_hz!r}: allowed [100, 1e6]")
        if not (3 <= int(self.n_frames) <= 10000):
            raise ValueError(f"n_frames = {self.n_frames!r}: allowed 3..10000")
        if not (1 <= int(self.substeps) <= 64):
            raise ValueError(f"substeps = {self.substeps!r}: allowed 1..64")
        if not (0.0 <= self.damping_ratio < 1.0):
            raise ValueError(f"damping_ratio = {self.damping_ratio!r}: allowed [0, 1)")
        if not (self.profile_points >= 5 and self.profile_points % 2 == 1):
            raise ValueError(f"profile_points = {self.profile_points!r}: must be odd and >= 5")
        if not (self.sclera_stiffness_mpa_per_mm >= 0):
            raise ValueError(f"sclera_stiffness_mpa_per_mm = {self.sclera_stiffness_mpa_per_mm!r}:"
                             " must be >= 0")

    @property
    def times_s(self):
        return np.arange(int(self.n_frames)) / self.frame_rate_hz


@dataclass
class AirPuffResult:
    """A simulated Corvis sequence.

    Attributes
    ----------
    times_ms : ndarray (n_frames,)
    apex_deformation_mm : ndarray (n_frames,)
        Inward apex displacement from the first frame [mm].
    apex_velocity_m_per_s : ndarray (n_frames,)
        Inward apex velocity [m/s].
    anterior_x_mm, anterior_z_mm, posterior_x_mm, posterior_z_mm : ndarray (n_frames, n_points)
        Deformed profiles along the horizontal meridian (y = 0 in the reference) [mm].
    iop_mmhg : ndarray (n_frames,)
        IOP with the ocular rigidity.
    displaced_volume_ul : ndarray (n_frames,)
    air_pressure_apex_mmhg : ndarray (n_frames,)
    observables : AirPuffObservables
    info : dict
        Mesh size, steps, splits, Newton iterations, timings.
    air_work_mj : ndarray (n_frames,)
        Cumulative work of the air pressure on the cornea [mJ] (module docstring).
    iop_work_mj : ndarray (n_frames,)
        Cumulative work of the IOP over the volume swept inward by the anterior surface [mJ].
    anterior_swept_volume_ul : ndarray (n_frames,)
        Volume swept inward by the anterior surface since the first frame [uL] (the cone
        formula of :class:`~skcornea.tonometry.loads.IOPWithOcularRigidity`; exact while the
        limbus ring does not move).
    time_work_balance_ms : float or None
        First time the two works are equal (:func:`~skcornea.tonometry.observables.
        work_balance_time`): the instant Eq. (1) identifies with the maximum apex velocity.
    """

    times_ms: np.ndarray
    apex_deformation_mm: np.ndarray
    apex_velocity_m_per_s: np.ndarray
    anterior_x_mm: np.ndarray
    anterior_z_mm: np.ndarray
    posterior_x_mm: np.ndarray
    posterior_z_mm: np.ndarray
    iop_mmhg: np.ndarray
    displaced_volume_ul: np.ndarray
    air_pressure_apex_mmhg: np.ndarray
    observables: AirPuffObservables
    info: dict
    air_work_mj: np.ndarray = None
    iop_work_mj: np.ndarray = None
    anterior_swept_volume_ul: np.ndarray = None
    time_work_balance_ms: float = None


def _surface_nodes(mesh, name):
    from skcornea.eyemodel import surface_nodes

    return surface_nodes(mesh, name)


def run_airpuff(model, q0, iop_mmhg, profile=None, options=None):
    """Simulate the air puff from the pressurised state ``q0`` of ``model``.

    Parameters
    ----------
    model : skcornea.model.Model
        The cornea on its reference, with boundaries 'anterior', 'posterior', 'limbus' and
        the constraints of the limbus (its own pressure loads are ignored: the IOP is rebuilt
        with the ocular rigidity).
    q0 : ndarray
        Reduced displacement of the equilibrium at ``iop_mmhg`` (the initial state, at rest).
    iop_mmhg : float
        IOP at the initial state [mmHg].
    profile : AirPuffProfile, optional
    options : AirPuffOptions, optional
        Its ``limbus_support`` must agree with the model's constraints (FIXED needs fixed
        limbus dofs; :func:`simulate_airpuff` builds the model accordingly).

    Returns
    -------
    AirPuffResult
    """
    profile = profile or AirPuffProfile()
    opts = options or AirPuffOptions()
    t_start = time.perf_counter()
    dyn = model.subset(model.qv.elements, model.constraints, pressures=[])
    mesh = dyn.mesh
    for name in ("anterior", "posterior", "limbus"):
        if name not in mesh.boundaries:
            raise ValueError(f"the mesh has no {name!r} boundary")
    u0 = dyn.displacement(q0)
    iop = IOPWithOcularRigidity(dyn, mesh.boundaries["posterior"], units.mmhg_to_mpa(iop_mmhg),
                                opts.ocular_rigidity_per_ul, u0)
    air = SurfacePressure(
        dyn, mesh.boundaries["anterior"], units.mmhg_to_mpa(profile.peak_pressure_mmhg),
        spatial=lambda X: profile.spatial(np.hypot(X[:, 0], X[:, 1])),
        temporal=lambda t: profile.temporal(1e3 * t), name="air puff")
    # energy diagnostic: a unit pressure's power is the inward volume rate of the anterior
    flux = SurfacePressure(dyn, mesh.boundaries["anterior"], 1.0, name="unit pressure")
    swept = IOPWithOcularRigidity(dyn, mesh.boundaries["anterior"], 1.0, 0.0, u0)
    loads = [iop, air]
    if opts.limbus_support is LimbusSupport.ELASTIC and opts.sclera_stiffness_mpa_per_mm > 0:
        loads.append(ElasticSupport(dyn, mesh.boundaries["limbus"],
                                    opts.sclera_stiffness_mpa_per_mm, u0))
    mass = mass_matrix(dyn, opts.density_t_per_mm3)
    damping = RayleighDamping.from_damping_ratio(opts.damping_ratio, *opts.damping_band_hz) \
        if opts.damping_ratio > 0 else RayleighDamping()
    # samplers along the horizontal meridian
    X = mesh.doflocs
    ant, post = _surface_nodes(mesh, "anterior"), _surface_nodes(mesh, "posterior")
    r_post = np.hypot(*X[:2, post]).max()
    half = min(opts.profile_half_width_mm, 0.98 * r_post)
    xs = np.linspace(-half, half, int(opts.profile_points))
    pts = np.column_stack([xs, np.zeros_like(xs)])
    s_ant = SurfaceSampler(X, ant, pts)
    s_post = SurfaceSampler(X, post, pts)
    j0 = len(xs) // 2
    n = int(opts.n_frames)
    out = {k: np.empty(n) for k in ("apex_z", "apex_vz", "iop", "dv", "pair", "p_air",
                                    "p_iop", "v_ant")}
    prof = {k: np.empty((n, len(xs))) for k in ("ax", "az", "px", "pz")}
    cons = dyn.constraints

    def record(k, state, u):
        pa = s_ant.positions(u)
        pp = s_post.positions(u)
        prof["ax"][k], prof["az"][k] = pa[:, 0], pa[:, 2]
        prof["px"][k], prof["pz"][k] = pp[:, 0], pp[:, 2]
        out["apex_z"][k] = pa[j0, 2]
        out["apex_vz"][k] = s_ant.displacement(cons.expand(state.v, 0.0))[j0, 2]
        p_iop = iop.pressure_mpa(u)
        out["iop"][k] = p_iop / units.MMHG_TO_MPA
        out["dv"][k] = iop.displaced_volume_ul(u)
        out["pair"][k] = profile.pressure_mmhg(0.0, 1e3 * state.t)
        out["p_air"][k] = air.power(u, state.v, state.t)
        out["p_iop"][k] = p_iop * flux.power(u, state.v, state.t)
        out["v_ant"][k] = -swept.displaced_volume_ul(u)  # the volume grows as the cornea bulges

    res = integrate(dyn, mass, opts.times_s, q0, loads=loads, damping=damping,
                    options=opts.dynamics, substeps=int(opts.substeps), store_states=False,
                    record=record)
    times_ms = 1e3 * opts.times_s
    deformation = -(out["apex_z"] - out["apex_z"][0])
    velocity = -1e-3 * out["apex_vz"]  # mm/s -> m/s, inward positive
    obs = extract_observables(times_ms, deformation, velocity, prof["ax"], prof["az"],
                              opts.fit_half_width_mm)
    w_air = cumulative_work(times_ms, out["p_air"])
    w_iop = cumulative_work(times_ms, out["p_iop"])
    info = {"n_nodes": int(X.shape[1]), "n_elements": int(dyn.qv.n_cells),
            "n_reduced": int(dyn.n_reduced), "steps": res.steps, "splits": res.splits,
            "newton_iterations": res.iterations, "seconds": time.perf_counter() - t_start,
            "damping": {"alpha_per_s": damping.alpha_per_s, "beta_s": damping.beta_s},
            "limbus_support": opts.limbus_support.value,
            "sclera_stiffness_mpa_per_mm": opts.sclera_stiffness_mpa_per_mm
            if opts.limbus_support is LimbusSupport.ELASTIC else None,
            "solver_timings": res.timings}
    return AirPuffResult(times_ms=times_ms, apex_deformation_mm=deformation,
                         apex_velocity_m_per_s=velocity, anterior_x_mm=prof["ax"],
                         anterior_z_mm=prof["az"], posterior_x_mm=prof["px"],
                         posterior_z_mm=prof["pz"], iop_mmhg=out["iop"],
                         displaced_volume_ul=out["dv"], air_pressure_apex_mmhg=out["pair"],
                         observables=obs, info=info, air_work_mj=w_air, iop_work_mj=w_iop,
                         anterior_swept_volume_ul=out["v_ant"],
                         time_work_balance_ms=work_balance_time(times_ms, w_air, w_iop))


def simulate_airpuff(eye, model_options=None, profile=None, options=None):
    """Air-puff simulation of ``eye``: build, recover the reference, pressurise, puff.

    Parameters
    ----------
    eye : skcornea.eye.Eye
        Geometry, material and IOP (``eye.iop``: the initial IOP).
    model_options : skcornea.eyemodel.ModelOptions, optional
        Mesh and modelling choices (its ``limbus`` is set from ``options.limbus_support``).
    profile : AirPuffProfile, optional
    options : AirPuffOptions, optional

    Returns
    -------
    AirPuffResult
    """
    from skcornea.eyemodel import LimbusCondition, ModelOptions, build_eye_model
    from skcornea.inverse import recover_reference
    from skcornea.newton import solve

    opts = options or AirPuffOptions()
    mo = model_options or ModelOptions()
    cond = LimbusCondition.FIXED if opts.limbus_support is LimbusSupport.FIXED \
        else LimbusCondition.RADIAL
    mo = replace(mo, limbus=cond)
    t0 = time.perf_counter()
    em = build_eye_model(eye, mo)
    if opts.recover_reference:
        ref = recover_reference(em.model)
        model, q0 = ref.model, ref.q
    else:
        model = em.model
        q0 = solve(model).q
    t_setup = time.perf_counter() - t0
    result = run_airpuff(model, q0, eye.iop.value_mmhg, profile, opts)
    result.info["setup_seconds"] = t_setup
    return result


# ------------------------------------------------------------------------------------------
# benchmark: the check of Eq. (1)


def _coarse_options():
    from skcornea.eyemodel import ModelOptions

    return ModelOptions(element_size_mm=1.0, divisions=2)


def benchmark_wiop(iops_mmhg=(8.0, 12.0, 16.0, 22.0, 30.0), c10_kpa=(30.0, 78.0, 110.0),
                   material_iop_mmhg=16.0, eye_id="R13", model_options=None, profile=None,
                   options=None, stream=None):
    """Simulated time of maximum apex velocity vs IOP, converted with Eq. (1); material check.

    For each imposed IOP (the cohort eye's geometry and material), the simulated time of
    maximum inward apex velocity, the wIOP it gives through Eq. (1) (extrapolated on its
    monotone branch, flagged, when outside the validity range) and the deviation wIOP - IOP;
    then, at ``material_iop_mmhg``, the same time for several C10 (k1, k2 of the eye).  The
    same for the work-balance time (module docstring, "Energy diagnostic"): the instant that
    Eq. (1)'s derivation identifies with the maximum velocity, reported under ``*_work_balance``
    keys; the issue's check is on the time of maximum velocity.  The air-puff profile is the
    documented one, *not* tuned to match Eq. (1).  Prints one JSON object and returns it as a
    dict.

    Parameters
    ----------
    iops_mmhg : sequence of float
    c10_kpa : sequence of float
    material_iop_mmhg : float
    eye_id : str
    model_options : skcornea.eyemodel.ModelOptions, optional
        Default: 1.0 mm elements (with ModelOptions' default finer central zone), 2 through
        the thickness: 9145 nodes for R13, 230-420 s per run on the shared 2-core machine.
    profile : AirPuffProfile, optional
    options : AirPuffOptions, optional
    stream : file-like, optional
    """
    import warnings

    from skcornea.cohort_data import load_eye
    from skcornea.eye import IntraocularPressure
    from skcornea.tonometry.wiop import MONOTONE_RANGE_MS, TIME_RANGE_MS, wiop

    eye = load_eye(eye_id)
    mo = model_options or _coarse_options()
    profile = profile or AirPuffProfile()
    opts = options or AirPuffOptions()

    def eq1(t, entry, suffix=""):
        if t is None:
            entry["wiop" + suffix + "_mmhg"] = None
        elif TIME_RANGE_MS[0] <= t <= TIME_RANGE_MS[1]:
            entry["wiop" + suffix + "_mmhg"] = round(wiop(t), 3)
        elif MONOTONE_RANGE_MS[0] <= t <= MONOTONE_RANGE_MS[1]:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                entry["wiop" + suffix + "_mmhg"] = round(wiop(t, allow_extrapolation=True), 3)
            entry["extrapolated" + suffix] = True
        else:
            entry["wiop" + suffix + "_mmhg"] = None
            entry["outside_eq1" + suffix] = True

    def run(e):
        r = simulate_airpuff(e, mo, profile, opts)
        o = r.observables
        t = o.time_max_velocity_ms
        tw = r.time_work_balance_ms
        entry = {"time_max_velocity_ms": round(t, 4),
                 "time_work_balance_ms": None if tw is None else round(tw, 4),
                 "max_velocity_m_per_s": round(o.max_velocity_m_per_s, 4),
                 "deformation_amplitude_mm": round(o.deformation_amplitude_mm, 4),
                 "highest_concavity_time_ms": round(o.highest_concavity_time_ms, 3),
                 "first_applanation_time_ms": None if o.first_applanation_time_ms is None
                 else round(o.first_applanation_time_ms, 3),
                 "second_applanation_time_ms": None if o.second_applanation_time_ms is None
                 else round(o.second_applanation_time_ms, 3),
                 "max_iop_mmhg": round(float(r.iop_mmhg.max()), 3),
                 "seconds": round(r.info["seconds"] + r.info["setup_seconds"], 2)}
        eq1(t, entry)
        eq1(tw, entry, "_work_balance")
        return entry, r

    out = {"eye": eye_id, "profile": profile.__dict__,
           "options": {"limbus_support": opts.limbus_support.value,
                       "sclera_stiffness_mpa_per_mm": opts.sclera_stiffness_mpa_per_mm,
                       "ocular_rigidity_per_ul": opts.ocular_rigidity_per_ul,
                       "damping_ratio": opts.damping_ratio, "substeps": opts.substeps},
           "mesh": {"element_size_mm": mo.element_size_mm,
                    "centre_element_size_mm": mo.centre_element_size_mm,
                    "divisions": mo.divisions},
           "iop_sweep": [], "material_sweep": []}
    for p in iops_mmhg:
        e = replace(eye, iop=IntraocularPressure(float(p)))
        entry, r = run(e)
        entry["iop_mmhg"] = float(p)
        for suffix in ("", "_work_balance"):
            if entry.get("wiop" + suffix + "_mmhg") is not None:
                entry["deviation" + suffix + "_mmhg"] = round(
                    entry["wiop" + suffix + "_mmhg"] - float(p), 3)
        out.setdefault("mesh_nodes", r.info["n_nodes"])
        out["iop_sweep"].append(entry)
    for suffix in ("", "_work_balance"):
        devs = [abs(e["deviation" + suffix + "_mmhg"]) for e in out["iop_sweep"]
                if "deviation" + suffix + "_mmhg" in e]
        out["max_abs_deviation" + suffix + "_mmhg"] = max(devs) if devs else None
        out["within_1_mmhg" + suffix] = (bool(devs) and max(devs) <= 1.0
                                         and len(devs) == len(iops_mmhg))
    ts = [e["time_max_velocity_ms"] for e in out["iop_sweep"]]
    if len(ts) > 1:
        out["slope_time_max_velocity_ms_per_mmhg"] = round(float(np.polyfit(
            [float(p) for p in iops_mmhg], ts, 1)[0]), 4)
    for c in c10_kpa:
        e = replace(eye, iop=IntraocularPressure(float(material_iop_mmhg)),
                    material=replace(eye.material, c10_kpa=float(c)))
        entry, _ = run(e)
        entry["c10_kpa"] = float(c)
        entry["iop_mmhg"] = float(material_iop_mmhg)
        out["material_sweep"].append(entry)
    ts = [e["time_max_velocity_ms"] for e in out["material_sweep"]]
    if ts:
        out["material_time_spread_ms"] = round(max(ts) - min(ts), 4)
    ts = [e["time_work_balance_ms"] for e in out["material_sweep"]]
    if ts and None not in ts:
        out["material_time_spread_work_balance_ms"] = round(max(ts) - min(ts), 4)
    print(json.dumps(out, indent=2), file=stream or sys.stdout)
    return out


# ------------------------------------------------------------------------------------------
# cost and refinement check of the observables the material estimator uses


REFINEMENT_QUANTITIES = ("deformation_amplitude_mm", "time_max_velocity_ms",
                         "first_applanation_time_ms", "second_applanation_time_ms")
"""The scalar observables compared by :func:`airpuff_refinement`."""


def _refinement_run(eye, eye_id, h, div, sub, profile, cache_dir, xs):
    """One air puff of the refinement study, read from ``cache_dir`` when it was run before."""
    from skcornea.eyemodel import ModelOptions
    from skcornea.io import atomic_write
    from skcornea.tonometry.rom import profile_deformation

    path = None
    key = repr(profile or AirPuffProfile())
    if cache_dir is not None:
        path = Path(cache_dir) / f"airpuff_{eye_id}_{h:g}_{div}_{sub}.npz"
        if path.exists():
            with np.load(path) as z:
                if str(z["profile"]) != key or not np.allclose(z["positions_mm"], xs):
                    raise ValueError(f"{path} was run with another air-puff profile or other"
                                     " positions; use another --cache folder")
                return {"element_size_mm": h, "divisions": div, "substeps": sub,
                        "nodes": int(z["nodes"]), "seconds": float(z["seconds"]),
                        "seq": z["seq"], "obs": AirPuffObservables(**json.loads(str(z["obs"])))}
    mo = ModelOptions(element_size_mm=h, centre_element_size_mm=None, divisions=div)
    t = time.perf_counter()
    r = simulate_airpuff(eye, mo, profile, AirPuffOptions(substeps=sub))
    run = {"element_size_mm": h, "divisions": div, "substeps": sub, "nodes": r.info["n_nodes"],
           "seconds": round(time.perf_counter() - t, 2),
           "seq": profile_deformation(r.anterior_x_mm, r.anterior_z_mm, xs), "obs": r.observables}
    if path is not None:
        buf = io.BytesIO()
        np.savez(buf, seq=run["seq"], positions_mm=xs, nodes=run["nodes"],
                 seconds=run["seconds"], profile=key, obs=json.dumps(run["obs"].to_dict()))
        atomic_write(path, buf.getvalue(), "wb")
    return run


def refinement_orders(levels, runs):
    r"""Observed orders of three successive mesh levels refined in one direction only.

    Parameters
    ----------
    levels : sequence of 3 (h, divisions)
        In-plane element size [mm] and stromal layers, coarse to fine, with either h or the
        layers constant (the size that changes is h, or the layer thickness ~ 1 / divisions).
    runs : sequence of 3 dict
        ``seq`` (the deformation sequence) and ``obs``
        (:class:`~skcornea.tonometry.observables.AirPuffObservables`) per level.

    Returns
    -------
    dict or None
        None where both h and the layers change.  Otherwise ``refined`` ("in-plane" or
        "through-thickness"), the observed order of the sequence, from the ratio of the norms
        of its successive differences :math:`\|s_1 - s_2\| / \|s_2 - s_3\|`
        (:func:`skcornea.refinement.observed_order` with values
        :math:`(\|s_1 - s_2\| + \|s_2 - s_3\|, \|s_2 - s_3\|, 0)`: the norms stand for
        signed differences, assuming the difference keeps its direction), the relative
        distance of each level's sequence to the Richardson extrapolation
        :math:`s_\infty = s_3 + (s_3 - s_2) h_3^p / (h_2^p - h_3^p)`
        (:func:`skcornea.refinement.richardson`, componentwise), and the observed order and
        extrapolation of each scalar of :data:`REFINEMENT_QUANTITIES` (nan / None where its
        convergence is not monotone).
    """
    from skcornea.refinement import observed_order, richardson

    (h1, n1), (h2, n2), (h3, n3) = levels
    if n1 == n2 == n3 and h1 > h2 > h3:
        sizes, refined = (h1, h2, h3), "in-plane"
    elif h1 == h2 == h3 and n1 < n2 < n3:
        sizes, refined = (1.0 / n1, 1.0 / n2, 1.0 / n3), "through-thickness"
    else:
        return None
    s1, s2, s3 = (np.asarray(r["seq"], dtype=float) for r in runs)
    d12, d23 = float(np.linalg.norm(s1 - s2)), float(np.linalg.norm(s2 - s3))
    p = observed_order(sizes, (d12 + d23, d23, 0.0))
    out = {"levels": [f"{h:g}:{n}" for h, n in levels], "refined": refined,
           "sequence_order": None if np.isnan(p) else round(p, 3)}
    if not np.isnan(p):
        s_inf = s3 + (s3 - s2) * sizes[2] ** p / (sizes[1] ** p - sizes[2] ** p)
        out["sequence_relative_error_to_extrapolation"] = [
            round(float(np.linalg.norm(s - s_inf) / np.linalg.norm(s_inf)), 5)
            for s in (s1, s2, s3)]
    for name in REFINEMENT_QUANTITIES:
        vals = [getattr(r["obs"], name) for r in runs]
        if any(v is None for v in vals):
            continue
        q = observed_order(sizes, vals)
        out[name] = {"order": None if np.isnan(q) else round(q, 3),
                     "extrapolated": None if np.isnan(q)
                     else round(richardson(sizes, vals, q), 4)}
    return out


def airpuff_refinement(eye_id="R13", levels="1.5:1,1.5:2,1.0:2", substeps=(1, 2),
                       positions_mm=None, profile=None, estimate=True, stream=None,
                       cache_dir=None):
    """Cost of one air puff per mesh, and the differences of the estimator's observables.

    Runs the cohort eye (its own material and IOP) on uniform meshes ``levels`` (coarse to
    fine, "h:divisions"), and on the coarsest with each number of Newmark ``substeps`` per
    frame.  Compares each level with the next and with the finest (and the coarsest mesh's
    time steps with the most substeps): the relative L2 difference of the anterior
    deformation sequence at the estimator's positions (this bounds the change of its POD
    coefficients, the modes being orthonormal), and the changes of the deformation amplitude,
    the time of maximum velocity and the applanation times.  Where three successive levels
    refine in one direction only (in-plane size or stromal layers), their observed orders and
    Richardson extrapolations (:func:`refinement_orders`).  With ``estimate``, the shipped
    material estimator is applied to every run's sequence, with the eye's IOP: the change of
    its estimates between meshes is the parameter error a mesh causes.  With ``cache_dir``,
    each run is stored there (``airpuff_<eye>_<h>_<layers>_<substeps>.npz``) and read back
    by later calls, so that several series sharing levels are run once and a killed study
    resumes.  Prints one JSON object and returns it.
    """
    import warnings

    from skcornea.cohort_data import load_eye
    from skcornea.refinement import parse_levels
    from skcornea.tonometry.estimator import DEFAULT_POSITIONS_MM

    xs = DEFAULT_POSITIONS_MM if positions_mm is None else np.asarray(positions_mm, dtype=float)
    eye = load_eye(eye_id)
    parsed = [(lv.element_size_mm, int(lv.divisions)) for lv in parse_levels(levels)]
    runs = [(h, div, 1) for h, div in parsed]
    runs += [(parsed[0][0], parsed[0][1], int(s)) for s in substeps if int(s) != 1]
    results = [_refinement_run(eye, eye_id, h, div, sub, profile, cache_dir, xs)
               for h, div, sub in runs]

    def diff(a, b):
        da, db = a["obs"], b["obs"]

        def d(name):
            va, vb = getattr(da, name), getattr(db, name)
            return None if va is None or vb is None else round(va - vb, 4)

        return {"sequence_relative_l2": round(float(np.linalg.norm(a["seq"] - b["seq"])
                                                    / np.linalg.norm(b["seq"])), 5)} | {
            name: d(name) for name in REFINEMENT_QUANTITIES}

    def tag(r):
        return f"{r['element_size_mm']:g}:{r['divisions']}"

    n_mesh = len(parsed)
    finest = results[n_mesh - 1]
    out = {"eye": eye_id, "runs": [], "mesh_differences_to_finest": [],
           "successive_differences": [], "observed_orders": [], "time_step_differences": []}
    estimator = None
    if estimate:
        from skcornea.tonometry.estimator import (estimate_from_deformation, geometry_of,
                                                  load_estimator)

        estimator = load_estimator()
        out["truth"] = {"c10_kpa": eye.material.c10_kpa, "k1_kpa": eye.material.k1_kpa,
                        "k2": eye.material.k2, "iop_mmhg": eye.iop.value_mmhg}
    for r in results:
        row = ({k: r[k] for k in ("element_size_mm", "divisions", "substeps", "nodes",
                                  "seconds")}
               | {k: (None if v is None else round(v, 4))
                  for k, v in r["obs"].to_dict().items()})
        if estimator is not None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                e = estimate_from_deformation(r["seq"], 1e3 * AirPuffOptions().times_s,
                                              *geometry_of(eye.topography),
                                              iop_mmhg=eye.iop.value_mmhg, estimator=estimator)
            row["estimate"] = {k: round(e[k], 2) for k in ("c10_kpa", "k1_kpa", "k2")}
            row["estimate_extrapolating"] = e["extrapolating"]
        out["runs"].append(row)
    for r in results[:n_mesh - 1]:
        out["mesh_differences_to_finest"].append({"mesh": tag(r)} | diff(r, finest))
    for a, b in zip(results[:n_mesh - 1], results[1:n_mesh]):
        out["successive_differences"].append({"meshes": f"{tag(a)} - {tag(b)}"} | diff(a, b))
    for i in range(n_mesh - 2):
        orders = refinement_orders(parsed[i:i + 3], results[i:i + 3])
        if orders is not None:
            out["observed_orders"].append(orders)
    if len(results) > n_mesh:
        most = results[-1]
        for r in [results[0]] + results[n_mesh:-1]:
            out["time_step_differences"].append(
                {"substeps": f"{r['substeps']} vs {most['substeps']}"} | diff(r, most))
    print(json.dumps(out, indent=2), file=stream or sys.stdout)
    return out
