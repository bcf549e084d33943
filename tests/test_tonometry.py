"""skcornea.tonometry: Eq. (1), the Newmark integrator, the mass matrix, the load terms, the
observables and a short air-puff run, on coarse meshes of the cohort eye R13.

The IOP sweep against Eq. (1) is ``@pytest.mark.slow`` (``pytest -m slow``) and
:func:`skcornea.tonometry.benchmark_wiop`.
"""

import numpy as np
import pytest

from skcornea import units
from skcornea.cohort_data import load_eye
from skcornea.eyemodel import ModelOptions, build_eye_model
from skcornea.newton import solve
from skcornea.tonometry import dynamics
from skcornea.tonometry.airpuff import (AirPuffOptions, AirPuffProfile, LimbusSupport,
                                        benchmark_wiop, run_airpuff, simulate_airpuff)
from skcornea.tonometry.loads import ElasticSupport, IOPWithOcularRigidity, SurfacePressure
from skcornea.tonometry.observables import (cumulative_work, extract_observables,
                                            work_balance_time)
from skcornea.tonometry.wiop import (MONOTONE_RANGE_MS, TIME_RANGE_MS, WIOP_COEFFICIENTS,
                                     ExtrapolationWarning, time_of_max_velocity, wiop)

COARSE = ModelOptions(element_size_mm=1.5, divisions=1)


@pytest.fixture(scope="module")
def eye_model():
    """R13 on a coarse mesh (measured geometry as the reference)."""
    return build_eye_model(load_eye("R13"), COARSE)


@pytest.fixture(scope="module")
def bare(eye_model):
    """The same model with internal forces only."""
    m = eye_model.model
    return m.subset(m.qv.elements, m.constraints, pressures=[])


# ------------------------------------------------------------------------------------------
# Eq. (1)


def test_wiop_values_inverse_and_range():
    # hand-evaluated quartic at t = 9 ms and 7 ms
    assert wiop(9.0) == pytest.approx(-2.01e-3 * 9**4 + 3.05e-2 * 9**3 + 0.299 * 81 - 3.15 * 9
                                      + 10.95, rel=1e-14)
    assert wiop(9.0) == pytest.approx(15.86589, abs=1e-9)
    assert wiop(7.0) == pytest.approx(9.18649, abs=1e-9)
    assert np.allclose(wiop(np.array([7.0, 9.0])), [9.18649, 15.86589])
    # the validity range is the image of 8-30 mmHg on the monotone branch
    assert wiop(TIME_RANGE_MS[0]) == pytest.approx(8.0, abs=1e-9)
    assert wiop(TIME_RANGE_MS[1]) == pytest.approx(30.0, abs=1e-9)
    assert TIME_RANGE_MS == pytest.approx((6.5432, 12.9462), abs=1e-3)
    for p in (8.0, 10.2, 15.0, 22.0, 30.0):
        assert wiop(time_of_max_velocity(p)) == pytest.approx(p, abs=1e-9)
    for bad in (5.0, 6.5, 13.0, 15.0):
        with pytest.raises(ValueError, match=f"time_max_velocity_ms = {bad:g} ms.*"
                                             r"allowed \[6.543, 12.95\] ms"):
            wiop(bad)
    with pytest.raises(ValueError, match="finite"):
        wiop(float("nan"))
    with pytest.raises(ValueError, match="iop_mmhg = 35 mmHg"):
        time_of_max_velocity(35.0)
    with pytest.warns(ExtrapolationWarning, match="extrapolating"):
        assert wiop(5.0, allow_extrapolation=True) == pytest.approx(5.23125)
    with pytest.raises(ValueError, match="with allow_extrapolation"):
        wiop(15.0, allow_extrapolation=True)  # beyond the maximum of the quartic
    lo, hi = MONOTONE_RANGE_MS
    assert np.polyval(np.polyder(WIOP_COEFFICIENTS), [lo, hi]) == pytest.approx(0, abs=1e-9)


# ------------------------------------------------------------------------------------------
# mass, energy, quasi-static limit


def test_mass_matrix_total_is_density_times_volume(bare):
    rho = 1.05e-9
    M = dynamics.mass_matrix(bare, rho, reduced=False)
    volume = float(bare.qv.dx.sum())
    assert 10.0 < volume < 200.0  # mm^3: a cornea
    for c in range(3):
        e = np.zeros(bare.n_dofs)
        e[c::3] = 1.0
        assert e @ (M @ e) == pytest.approx(rho * volume, rel=1e-12)
    # no coupling between components, symmetric, positive definite on a random vector
    ex, ey = np.zeros(bare.n_dofs), np.zeros(bare.n_dofs)
    ex[0::3], ey[1::3] = 1.0, 1.0
    assert abs(ex @ (M @ ey)) < 1e-12 * rho * volume
    assert abs(M - M.T).max() < 1e-12 * abs(M).max()
    v = np.random.default_rng(0).normal(size=bare.n_dofs)
    assert v @ (M @ v) > 0
    Mr = dynamics.mass_matrix(bare, rho)
    assert Mr.shape == (bare.n_reduced, bare.n_reduced)
    with pytest.raises(ValueError, match="density_t_per_mm3 = 1050"):
        dynamics.mass_matrix(bare, 1050.0)


def _inward_velocity(model, speed_mm_per_s):
    X = model.mesh.doflocs
    r2 = (X[0] ** 2 + X[1] ** 2) / np.max(X[0] ** 2 + X[1] ** 2)
    v = np.zeros((X.shape[1], 3))
    v[:, 2] = -speed_mm_per_s * (1.0 - r2) ** 2
    return model.constraints.project(v.ravel())


def test_newmark_conserves_energy_without_damping(bare):
    """Free vibration of the (unloaded) coarse cornea with a neo-Hookean material.

    The trapezoidal rule conserves the energy of a linear system exactly and that of a
    nonlinear one up to O(dt^2).  (With the HGO fibres the energy is only piecewise smooth --
    the fibres switch off in compression, so the stress-free state sits on a kink of the
    stiffness -- and the drift was ~7e-4 over the same steps, amplitude-independent.)
    """
    from skcornea.forms.hgo import HGOParameters
    from skcornea.model import Model

    nh = Model(bare.mesh, HGOParameters.from_kpa(78.0, 0.0, 1.0), bare.constraints)
    M = dynamics.mass_matrix(nh, 1.05e-9)
    v0 = _inward_velocity(nh, 50.0)
    q0 = np.zeros(nh.n_reduced)
    times = np.arange(31) * 2e-5
    energy = []

    def record(k, state, u):
        energy.append(dynamics.kinetic_energy(M, state.v) + dynamics.strain_energy(nh, u))

    res = dynamics.integrate(nh, M, times, q0, v0=v0, record=record, store_states=True)
    E = np.array(energy)
    drift = np.abs(E - E[0]).max() / E[0]
    ke = [dynamics.kinetic_energy(M, s.v) for s in res.states]
    print(f"Newmark (beta=1/4, gamma=1/2), no damping: relative energy drift {drift:.2e}"
          f" over {len(times) - 1} steps; kinetic energy min/max {min(ke) / max(ke):.3f}")
    assert min(ke) < 0.5 * max(ke)  # energy really moves between kinetic and strain
    assert drift < 5e-5
    # with damping the energy decreases
    energy.clear()
    dynamics.integrate(nh, M, times[:16], q0, v0=v0, record=record, store_states=False,
                       damping=dynamics.RayleighDamping.from_damping_ratio(0.2, 500, 5000))
    assert energy[-1] < 0.9 * energy[0]


def test_quasi_static_limit_reproduces_static_solution(eye_model, bare):
    p = eye_model.eye.iop.value_mpa
    static = solve(eye_model.model).u  # the engine's follower IOP, Newton

    def ramp(t):  # C1 ramp over 40 ms, then held
        s = min(max(t / 0.04, 0.0), 1.0)
        return s * s * (3 - 2 * s)

    load = SurfacePressure(bare, bare.mesh.boundaries["posterior"], p, temporal=ramp)
    M = dynamics.mass_matrix(bare, 1.05e-9)
    times = np.linspace(0.0, 0.05, 26)
    res = dynamics.integrate(bare, M, times, np.zeros(bare.n_reduced), loads=[load],
                             damping=dynamics.RayleighDamping.from_damping_ratio(0.3, 200, 5000))
    u = bare.displacement(res.states[-1].q)
    err = np.abs(u - static).max() / np.abs(static).max()
    mid = bare.displacement(res.states[10].q)
    print(f"quasi-static limit: max |u_dyn - u_static| / max |u_static| = {err:.2e}")
    assert err < 1e-4
    assert np.abs(mid).max() < 0.9 * np.abs(static).max()  # not yet fully loaded at 20 ms


def test_iop_rigidity_tangent_and_support(eye_model, bare):
    """The IOP term's tangent (incl. the rank-one volume coupling) against finite differences;
    the displaced volume of a rigid inward translation; the elastic support."""
    u0 = eye_model.model.displacement(solve(eye_model.model).q)
    iop = IOPWithOcularRigidity(bare, bare.mesh.boundaries["posterior"], units.mmhg_to_mpa(15.0),
                                0.0215, u0)
    q = bare.constraints.project(u0)
    rng = np.random.default_rng(1)
    dq = rng.normal(size=bare.n_reduced) * 1e-3
    c = iop.contribution(bare.displacement(q), 0.0, True)
    K = bare.scatter.matrix(c.matrix)
    Kdq = K @ dq + sum(a * (b @ dq) for a, b in c.low_rank)
    h = 1e-4
    fd = (iop.contribution(bare.displacement(q + h * dq), 0.0, False).residual
          - iop.contribution(bare.displacement(q - h * dq), 0.0, False).residual) / (2 * h)
    assert np.linalg.norm(Kdq - fd) < 1e-6 * np.linalg.norm(fd)
    # without the rank-one term the tangent is measurably wrong (the term matters)
    assert np.linalg.norm(K @ dq - fd) > 1e-3 * np.linalg.norm(fd)
    # Friedenwald: P = P0 10^(K dV)
    assert iop.pressure_mpa(u0) == pytest.approx(units.mmhg_to_mpa(15.0))
    sup = ElasticSupport(bare, bare.mesh.boundaries["limbus"], 0.05, u0)
    assert np.allclose(sup.contribution(u0, 0.0).residual, 0.0)
    r = sup.contribution(bare.displacement(q + dq), 0.0).residual
    assert r @ dq > 0


# ------------------------------------------------------------------------------------------
# observables


def test_observables_on_synthetic_signal():
    """d(t) = A sin^2(pi t / T): v max at T/4, DA = A at T/2; a profile z = -x^2/(2R) -
    d(t) (1 - x^2/s^2) is flat at the apex when d = s^2/(2R)."""
    A, T, R, s = 1.1, 30.0, 7.8, 3.0
    t = np.arange(140) / 4.33  # ms
    d = np.where(t <= T, A * np.sin(np.pi * t / T) ** 2, 0.0)
    v = np.where(t <= T, A * np.pi / T * np.sin(2 * np.pi * t / T), 0.0)  # mm/ms = m/s
    x = np.linspace(-4, 4, 81)
    X = np.tile(x, (len(t), 1))
    Z = -X**2 / (2 * R) - d[:, None] * (1 - X**2 / s**2)
    obs = extract_observables(t, d, v, X, Z, fit_half_width_mm=1.0)
    dstar = s**2 / (2 * R)
    t1 = T / np.pi * np.arcsin(np.sqrt(dstar / A))
    print(f"synthetic: t_maxvel {obs.time_max_velocity_ms:.4f} (exact {T / 4}), A1"
          f" {obs.first_applanation_time_ms:.4f} (exact {t1:.4f}), A2"
          f" {obs.second_applanation_time_ms:.4f} (exact {T - t1:.4f})")
    assert obs.time_max_velocity_ms == pytest.approx(T / 4, abs=2e-3)
    assert obs.max_velocity_m_per_s == pytest.approx(A * np.pi / T, rel=1e-4)
    assert obs.deformation_amplitude_mm == pytest.approx(A, rel=1e-4)
    assert obs.highest_concavity_time_ms == pytest.approx(T / 2, abs=2e-3)
    assert obs.first_applanation_time_ms == pytest.approx(t1, abs=0.02)
    assert obs.second_applanation_time_ms == pytest.approx(T - t1, abs=0.02)
    assert obs.first_applanation_velocity_m_per_s > 0 > obs.second_applanation_velocity_m_per_s
    # velocity by differences when not given: the same time within a small fraction of a frame
    obs2 = extract_observables(t, d)
    assert obs2.time_max_velocity_ms == pytest.approx(T / 4, abs=0.01)
    assert obs2.first_applanation_time_ms is None
    with pytest.raises(ValueError, match="uniformly spaced"):
        extract_observables(np.r_[t[:-1], t[-1] + 1.0], d)


def test_work_balance_time_on_synthetic_powers():
    """Air power 3 t^2 mW, IOP power 4 mW (t in ms): W_air = 1e-3 t^3, W_IOP = 4e-3 t mJ, equal
    at t = 2 ms; the IOP's work is ahead before."""
    t = np.arange(140) / 4.33
    # the trapezoidal rule is exact for a linear power
    assert np.allclose(cumulative_work(t, 2.0 * t), 1e-3 * t**2, rtol=0, atol=1e-15)
    w_air, w_iop = cumulative_work(t, 3.0 * t**2), cumulative_work(t, np.full_like(t, 4.0))
    h = t[1] - t[0]  # trapezoidal error of a quadratic: t h^2 f'' / 12 = t h^2 / 2
    assert np.allclose(w_air, 1e-3 * (t**3 + 0.5 * h**2 * t), rtol=1e-12, atol=1e-15)
    tb = work_balance_time(t, w_air, w_iop)
    # second order (trapezoidal rule, linear interpolation): 4 x finer frames, ~16 x closer
    tf = np.arange(560) / (4 * 4.33)
    tbf = work_balance_time(tf, cumulative_work(tf, 3.0 * tf**2),
                            cumulative_work(tf, np.full_like(tf, 4.0)))
    print(f"synthetic work balance: {tb:.5f} ms, 4 x finer {tbf:.5f} ms (exact 2)")
    assert tb == pytest.approx(2.0, abs=0.1 * h)
    assert abs(tbf - 2.0) < abs(tb - 2.0) / 8
    # the air never catches up: no balance
    assert work_balance_time(t, np.zeros_like(t), w_iop) is None
    with pytest.raises(ValueError, match="power has shape"):
        cumulative_work(t, t[:-1])
    with pytest.raises(ValueError, match="same length"):
        work_balance_time(t, w_air[:-1], w_iop[:-1])


def test_air_puff_profile():
    p = AirPuffProfile()
    assert p.temporal(15.0) == pytest.approx(1.0)
    assert p.temporal(0.0) == pytest.approx(0.0, abs=1e-12)
    assert p.temporal(30.0) == pytest.approx(0.0, abs=1e-12)
    assert p.temporal(31.0) == 0.0 and p.temporal(-1.0) == 0.0
    assert p.temporal(10.0) == pytest.approx(p.temporal(20.0))
    assert p.spatial(1.5) == pytest.approx(0.5)
    assert p.pressure_mmhg(0.0, 15.0) == pytest.approx(100.0)
    with pytest.raises(ValueError, match="peak_pressure_mmhg = -5"):
        AirPuffProfile(peak_pressure_mmhg=-5)
    with pytest.raises(ValueError, match="symmetric"):
        AirPuffProfile(peak_time_ms=12.0)


# ------------------------------------------------------------------------------------------
# a short air-puff run


def test_short_air_puff_run_produces_all_observables(eye_model):
    m = eye_model.model
    q0 = solve(m).q  # measured geometry as the reference (fast)
    opts = AirPuffOptions(n_frames=33, frame_rate_hz=1000.0, profile_points=41)
    r = run_airpuff(m, q0, eye_model.eye.iop.value_mmhg, options=opts)
    o = r.observables
    print("short run:", {k: (round(v, 4) if v is not None else None)
                         for k, v in o.to_dict().items()}, f"{r.info['seconds']:.1f} s")
    assert r.anterior_z_mm.shape == (33, 41) and r.posterior_x_mm.shape == (33, 41)
    assert r.times_ms[-1] == pytest.approx(32.0)
    for name, value in o.to_dict().items():
        assert value is not None and np.isfinite(value), name
    assert 0.2 < o.deformation_amplitude_mm < 3.0
    assert o.max_velocity_m_per_s > 0
    assert o.first_applanation_time_ms < o.highest_concavity_time_ms < o.second_applanation_time_ms
    assert 0 < o.time_max_velocity_ms < o.highest_concavity_time_ms
    assert r.iop_mmhg.max() > r.iop_mmhg[0] * 1.05  # ocular rigidity raised the IOP
    assert r.iop_mmhg[0] == pytest.approx(eye_model.eye.iop.value_mmhg)
    assert abs(r.apex_deformation_mm[-1]) < 0.05 * o.deformation_amplitude_mm  # recovered
    # the posterior surface follows the anterior one at the apex
    j = r.anterior_x_mm.shape[1] // 2
    cct = r.anterior_z_mm[:, j] - r.posterior_z_mm[:, j]
    assert np.ptp(cct) < 0.2 * cct[0]
    assert r.info["limbus_support"] == LimbusSupport.ELASTIC.value
    # energy diagnostic (its quadrature is checked in test_energy_diagnostic_fixed_limbus)
    k = int(np.argmax(r.iop_work_mj))
    assert r.air_work_mj[k] > 0 and r.iop_work_mj[k] > 0
    assert 0 < r.time_work_balance_ms < o.highest_concavity_time_ms
    j = int(np.searchsorted(r.times_ms, r.time_work_balance_ms))
    assert r.air_work_mj[j - 1] < r.iop_work_mj[j - 1] and r.air_work_mj[j] >= r.iop_work_mj[j]


def test_energy_diagnostic_fixed_limbus():
    """The IOP's work from the flux of the anterior velocity against an independent quadrature,
    sum of P dV over the volume swept by the anterior surface (cone formula, exact while the
    limbus ring does not move, so on a fixed limbus)."""
    opts = AirPuffOptions(n_frames=17, frame_rate_hz=500.0, profile_points=41,
                          limbus_support=LimbusSupport.FIXED, recover_reference=False)
    r = simulate_airpuff(load_eye("R13"), COARSE, options=opts)
    dv = np.diff(r.anterior_swept_volume_ul)
    p = units.mmhg_to_mpa(r.iop_mmhg)
    w_volume = np.concatenate([[0.0], np.cumsum(0.5 * (p[1:] + p[:-1]) * dv)])
    k = int(np.argmax(r.iop_work_mj))
    print(f"IOP work at frame {k}: flux {r.iop_work_mj[k]:.6e}, volume {w_volume[k]:.6e} mJ;"
          f" work balance {r.time_work_balance_ms:.3f} ms, {r.info['seconds']:.1f} s")
    assert r.iop_work_mj[k] == pytest.approx(w_volume[k], rel=5e-3)
    # the loading phase, where the work balance lies (2 ms frames are too coarse for the
    # quicker recovery)
    assert np.allclose(r.iop_work_mj[:k + 1], w_volume[:k + 1], rtol=0, atol=5e-3 * w_volume[k])
    # the anterior and posterior surfaces sweep nearly the same volume (thin shell, fixed rim)
    assert r.anterior_swept_volume_ul.max() == pytest.approx(r.displaced_volume_ul.max(),
                                                             rel=0.03)


# ------------------------------------------------------------------------------------------
# the check of Eq. (1) (slow)


@pytest.mark.slow
def test_benchmark_wiop_sweep():
    out = benchmark_wiop(iops_mmhg=(8.0, 16.0, 30.0), c10_kpa=(30.0, 110.0))
    assert len(out["iop_sweep"]) == 3 and len(out["material_sweep"]) == 2
    ts = [e["time_max_velocity_ms"] for e in out["iop_sweep"]]
    assert ts == sorted(ts)  # later maximum velocity at higher IOP
    tw = [e["time_work_balance_ms"] for e in out["iop_sweep"]]
    assert None not in tw and tw == sorted(tw)  # and a later work balance


# ------------------------------------------------------------------------------------------
# POD (first part of the reduced-order model)


def test_pod_basis_recovers_low_rank_sequences():
    from skcornea.tonometry.rom import pod_basis, sequence_vector

    rng = np.random.default_rng(3)
    t = np.arange(140) / 4.33
    x = np.linspace(-4, 4, 41)
    shapes = [np.outer(np.sin(np.pi * t / 30) ** 2 * (t <= 30), np.exp(-x**2 / s))
              for s in (2.0, 4.0, 8.0)]
    # sequences in a 3-dimensional affine family (plus a base profile that cancels)
    snaps = []
    for _ in range(12):
        a = rng.uniform(0.5, 1.5, size=3)
        d = sum(ai * sh for ai, sh in zip(a, shapes))
        snaps.append(sequence_vector(-(d - 0.1 * x**2)))
    S = np.array(snaps)
    basis = pod_basis(S, energy=0.999999)
    assert basis.rank == 3
    c = basis.coefficients(S)
    assert np.abs(basis.reconstruct(c) - S).max() < 1e-10
    assert np.allclose(basis.modes @ basis.modes.T, np.eye(3), atol=1e-12)
    # fewer modes lose what the dropped modes held
    b2 = pod_basis(S, max_rank=2)
    err = np.sum((b2.reconstruct(b2.coefficients(S)) - S) ** 2)
    assert err == pytest.approx(basis.singular_values[2] ** 2, rel=1e-8)
    with pytest.raises(ValueError, match="snapshot length"):
        basis.coefficients(np.zeros(10))


def test_apex_velocity_savitzky_golay():
    """apex_velocity: central differences by default; the Savitzky-Golay quadratic is exact on
    a quadratic, reduces white noise by sqrt(N (N^2 - 1) / 24) against central differences
    (the variance of its centre weights k / sum k^2), and on a noisy raised-cosine push
    (velocity maximum at T / 2 exactly) finds the time of maximum velocity closer than central
    differences; bad frame counts are refused."""
    from skcornea.tonometry.observables import apex_velocity, extract_observables

    t = np.arange(140) / 4.33  # ms, the Corvis frame rate
    quadratic = -0.05 * t**2 + 0.3 * t
    assert np.allclose(apex_velocity(t, quadratic, 21), -0.1 * t + 0.3, atol=1e-10)
    assert np.array_equal(apex_velocity(t, quadratic), np.gradient(quadratic, t))
    rng = np.random.default_rng(0)
    noise = rng.normal(scale=1e-3, size=(400, len(t)))
    inner = slice(15, -15)
    for n in (5, 21):
        sd_sg = np.std([apex_velocity(t, e, n)[inner] for e in noise])
        sd_cd = np.std([apex_velocity(t, e)[inner] for e in noise])
        assert sd_cd / sd_sg == pytest.approx(np.sqrt(n * (n * n - 1) / 24), rel=0.05), n
    T = 20.0
    push = 1.0 * (1 - np.cos(np.pi * np.clip(t, 0, T) / T)) / 2  # max velocity at T / 2
    err = {0: [], 21: []}
    for e in noise[:100] * 2.0:  # 2 um of white noise
        for n in err:
            err[n].append(extract_observables(t, push + e, velocity_smoothing_frames=n)
                          .time_max_velocity_ms - T / 2)
    rms = {n: float(np.sqrt(np.mean(np.square(v)))) for n, v in err.items()}
    print("time of max velocity, RMS error with 2 um of noise [ms]:", rms)
    assert rms[21] < 0.5 * rms[0]
    clean = extract_observables(t, push, velocity_smoothing_frames=21).time_max_velocity_ms
    assert abs(clean - T / 2) < 0.05
    for bad in (4, 6, -1, 141, 2.5):
        with pytest.raises(ValueError, match="velocity_smoothing_frames = .*allowed 0"):
            apex_velocity(t, push, bad)
