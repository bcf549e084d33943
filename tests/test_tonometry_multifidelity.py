"""skcornea.tonometry.multifidelity and the air-puff refinement's orders (issue 8).

The discrepancy model is checked on closed-form stand-ins whose coarse-to-fine discrepancy is
known; the estimator trained with pairs on a toy world whose "fine mesh" differs from the
"coarse" one by a known distortion; no air puff is simulated here.
"""

import numpy as np
import pytest

from skcornea.tonometry.airpuff import refinement_orders
from skcornea.tonometry.estimator import (DEFAULT_POSITIONS_MM, EstimatorOptions,
                                          build_estimator, estimate_from_deformation)
from skcornea.tonometry.multifidelity import (corrected_rom, fit_discrepancy,
                                              loo_discrepancy_residuals, select_discrepancy)
from skcornea.tonometry.observables import AirPuffObservables
from skcornea.tonometry.rom import fit_rom, log_unit_inputs
from skcornea.tonometry.simset import SamplingRanges, latin_hypercube

T_MS = np.arange(140) / 4.33
R = SamplingRanges()


def test_affine_discrepancy_recovered_in_z():
    """z_f = z_c + xi A + b in every component: the degree-1 discrepancy recovers it on unseen
    inputs to round-off and its leave-one-out residuals vanish; a constant (degree 0) cannot."""
    rng = np.random.default_rng(1)
    A, b = 0.05 * rng.normal(size=(7, 4)), np.array([0.05, -0.01, 0.02, 0.0])
    Pp, Pt = latin_hypercube(15, R, 2), latin_hypercube(10, R, 3)

    def zc(P):
        xi = log_unit_inputs(P, R)
        return np.column_stack([np.sin(xi[:, 0]) - xi[:, 3] ** 2, xi[:, 1] * xi[:, 2],
                                np.cos(xi[:, 4]), xi[:, 5] ** 3])

    def zf(P):
        return zc(P) + log_unit_inputs(P, R) @ A + b

    d = fit_discrepancy(Pp, zc(Pp), zf(Pp), R, degree=1, ridge=0.0)
    assert np.abs(d(Pt) - (zf(Pt) - zc(Pt))).max() < 1e-12
    assert np.abs(loo_discrepancy_residuals(Pp, zc(Pp), zf(Pp), R, 1, 0.0)).max() < 1e-12
    res0 = loo_discrepancy_residuals(Pp, zc(Pp), zf(Pp), R, 0, 0.0)
    assert np.abs(res0).max() > 1e-3


def test_corrected_rom_and_selection_on_a_stand_in_with_known_discrepancy():
    """Coarse sequences exp(g(xi)) u of one fixed shape u, g quadratic (the ROM of degree 2 is
    exact); the fine ones exp(g + a.xi + c) u.  The selected discrepancy is degree 1, and the
    corrected ROM reproduces unseen fine sequences to round-off, where the coarse ROM is off by
    the discrepancy."""
    u = np.linalg.qr(np.random.default_rng(0).normal(size=(140 * 9, 1)))[0][:, 0]
    a = np.array([0.04, -0.02, 0.01, 0.03, 0.0, -0.05, 0.02])

    def world(P, fine):
        xi = log_unit_inputs(P, R)
        g = -1 + xi[:, 0] ** 2 - xi[:, 3] + 0.5 * xi[:, 1] * xi[:, 4]
        if fine:
            g = g + xi @ a + 0.06
        return np.exp(g)[:, None] * u

    P, Pp, Pt = latin_hypercube(80, R, 1), latin_hypercube(15, R, 2), latin_hypercube(10, R, 3)
    coarse = fit_rom(P, world(P, False), np.zeros(9), 140, R, degree=2, ridge=0.0)
    disc, table, res, uncorrected = select_discrepancy(
        coarse.basis, Pp, world(Pp, False), world(Pp, True), R, degrees=(0, 1),
        ridges=(0.0, 1e-2))
    assert (disc.degree, disc.ridge) == (1, 0.0)
    assert len(table) == 3  # degree 0 is tried with one ridge only
    assert np.abs(res).max() < 1e-9 and uncorrected.min() > 1e-3
    fine_rom = corrected_rom(coarse, disc)
    err = fine_rom.relative_error(Pt, world(Pt, True))[0]
    err_coarse = coarse.relative_error(Pt, world(Pt, True))[0]
    assert err.max() < 1e-8 and err_coarse.min() > 1e-3
    # the coarse ROM's weights are untouched
    assert coarse.relative_error(Pt, world(Pt, False))[0].max() < 1e-8


def test_chained_correction_reaches_the_finest_level():
    """Three "meshes" of the stand-in above, each finer one the previous one's sequences times
    exp(a_k . xi + c_k): the estimator corrected through both levels (15 coarse/medium pairs,
    then 12 medium/fine pairs of another design) reproduces unseen fine sequences to
    round-off; corrected through the first level only, it is off by the second discrepancy."""
    u = np.linalg.qr(np.random.default_rng(0).normal(size=(140 * 9, 1)))[0][:, 0]
    a = (np.array([0.04, -0.02, 0.01, 0.03, 0.0, -0.05, 0.02]),
         np.array([-0.01, 0.02, 0.0, 0.01, 0.015, 0.0, -0.02]))
    c = (0.06, 0.02)

    def world(P, level):
        xi = log_unit_inputs(P, R)
        g = -1 + xi[:, 0] ** 2 - xi[:, 3] + 0.5 * xi[:, 1] * xi[:, 4]
        for k in range(level):
            g = g + xi @ a[k] + c[k]
        return np.exp(g)[:, None] * u

    P, Pp, Pq, Pt = (latin_hypercube(n, R, s) for n, s in ((80, 1), (15, 2), (12, 4), (10, 3)))
    opts = EstimatorOptions(n_training=200, n_validation=50, n_members=1, epochs=1,
                            hidden=(4,), rom_degrees=(2,), rom_ridges=(0.0,),
                            discrepancy_ridges=(0.0, 1e-2), cv_folds=3, rom_kriging=(False,),
                            discrepancy_kriging=(False,))  # kriging: test_tonometry_kriging
    one = (Pp, world(Pp, 0), world(Pp, 1))
    two = (Pq, world(Pq, 1), world(Pq, 2))
    chained = build_estimator(P, world(P, 0), np.zeros(9), T_MS, opts, pairs=[one, two])
    first = build_estimator(P, world(P, 0), np.zeros(9), T_MS, opts, pairs=one)
    assert chained.rom.relative_error(Pt, world(Pt, 2))[0].max() < 1e-8
    assert first.rom.relative_error(Pt, world(Pt, 1))[0].max() < 1e-8
    assert first.rom.relative_error(Pt, world(Pt, 2))[0].min() > 1e-3
    mf = chained.info["multi_fidelity"]
    assert mf["n_pairs"] == 27 and [lv["n_pairs"] for lv in mf["levels"]] == [15, 12]
    assert all(lv["discrepancy_degree"] == 1 for lv in mf["levels"])
    # the z range the estimator checks is that of every simulation carried to the fine level:
    # here exactly the fine encodings of all 107 designs
    z = chained.rom.encode(world(np.vstack([P, Pp, Pq]), 2))
    assert np.allclose(chained.coef_min, z.min(axis=0), rtol=1e-9, atol=1e-12)
    assert np.allclose(chained.coef_max, z.max(axis=0), rtol=1e-9, atol=1e-12)


def test_discrepancy_refuses_bad_input():
    P = latin_hypercube(10, R, 1)
    z = np.zeros((10, 3))
    with pytest.raises(ValueError, match="discrepancy degree = 2"):
        fit_discrepancy(P, z, z, R, degree=2)
    with pytest.raises(ValueError, match="5 pairs for 8 coefficients"):
        fit_discrepancy(P[:5], z[:5], z[:5], R, degree=1)
    with pytest.raises(ValueError, match="one coarse and one fine z per row"):
        fit_discrepancy(P, z, z[:9], R)
    with pytest.raises(ValueError, match="ridge = -1"):
        fit_discrepancy(P, z, z, R, ridge=-1.0)
    u = np.linalg.qr(np.random.default_rng(0).normal(size=(140 * 9, 1)))[0][:, 0]
    S = np.tile(u, (40, 1)) * (1 + np.arange(40))[:, None]
    rom = fit_rom(latin_hypercube(40, R, 2), S, np.zeros(9), 140, R, degree=1, max_rank=1)
    with pytest.raises(ValueError, match="discrepancy has 3 components, the ROM 2"):
        corrected_rom(rom, fit_discrepancy(P, z, z, R, degree=0))


# ------------------------------------------------------------------------------------------
# the estimator with pairs on a toy world


def _world(P, fine):
    """Toy sequences (m, 140, 21) of C10, k1, k2, IOP and CCT (not physics); the "fine mesh"
    is 8 % softer and 10 % wider, the coarse-mesh bias of a stiffer discretisation."""
    x = DEFAULT_POSITIONS_MM
    amp = 1.6 * (10.0 / P[:, 0]) ** 0.6 * (16.0 / P[:, 3]) ** 0.5 * (540.0 / P[:, 5])
    width = 1.5 + 0.01 * (P[:, 1] - 90.0) + 0.001 * (P[:, 2] - 200.0)
    if fine:
        amp, width = 1.08 * amp, 1.1 * width
    tail = np.sin(np.pi * np.minimum(T_MS, 30) / 30) ** 2
    return (amp[:, None, None] * tail[None, :, None]
            * np.exp(-(x[None, None, :] / width[:, None, None]) ** 2))


OPTS = EstimatorOptions(n_training=3000, n_validation=300, n_members=2, epochs=40,
                        learning_rate=1e-2, batch_size=128, hidden=(32, 32),
                        rom_degrees=(2,), rom_ridges=(1e-4,), max_rank=6, cv_folds=3)


@pytest.fixture(scope="module")
def toy_pair_estimators():
    P, Pp = latin_hypercube(60, R, 11), latin_hypercube(12, R, 13)
    S = _world(P, False).reshape(60, -1)
    pairs = (Pp, _world(Pp, False).reshape(12, -1), _world(Pp, True).reshape(12, -1))
    single = build_estimator(P, S, DEFAULT_POSITIONS_MM, T_MS, OPTS)
    multi = build_estimator(P, S, DEFAULT_POSITIONS_MM, T_MS, OPTS, pairs=pairs)
    return single, multi, (P, S, pairs)


def test_multi_fidelity_estimator_on_toy_fine_sequences(toy_pair_estimators):
    """On "fine" sequences of unseen eyes, the estimator corrected with 12 pairs recovers C10
    and k2 better than the coarse-only one, about as well as the coarse-only one on its own
    (coarse) sequences; on coarse sequences it is the worse one (it was moved to the fine
    world)."""
    import warnings

    from skcornea.tonometry.wiop import ExtrapolationWarning

    single, multi, _ = toy_pair_estimators
    Pt = latin_hypercube(12, R, 14)

    def mape(est, fine):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ExtrapolationWarning)
            e = np.array([[r["c10_kpa"], r["k2"]] for r in (
                estimate_from_deformation(d, T_MS, p[4], p[5], p[6], iop_mmhg=p[3],
                                          estimator=est)
                for p, d in zip(Pt, _world(Pt, fine)))])
        return 100 * np.mean(np.abs(e / Pt[:, [0, 2]] - 1), axis=0)

    sf, mf_, sc, mc = mape(single, True), mape(multi, True), mape(single, False), \
        mape(multi, False)
    print(f"toy, MAPE C10 / k2: fine sequences single {sf.round(1)}, multi {mf_.round(1)};"
          f" coarse sequences single {sc.round(1)}, multi {mc.round(1)}")
    assert np.all(mf_ < 0.8 * sf) and np.all(mf_ < sc + 3.0) and np.all(mc > sc)
    mf = multi.info["multi_fidelity"]
    assert mf["n_pairs"] == 12 and single.info["multi_fidelity"] is None
    assert len(mf["levels"]) == 1
    assert (mf["levels"][0]["pairs_loo_corrected_relative_error_mean"]
            < 0.2 * mf["levels"][0]["pairs_uncorrected_relative_error_mean"])
    assert multi.rom is not None and multi.rom.weights.shape == single.rom.weights.shape


def test_multi_fidelity_training_is_reproducible(toy_pair_estimators, tmp_path):
    _, multi, (P, S, pairs) = toy_pair_estimators
    again = build_estimator(P, S, DEFAULT_POSITIONS_MM, T_MS, OPTS, pairs=pairs)
    for m1, m2 in zip(multi.network.members, again.network.members):
        for (W1, b1), (W2, b2) in zip(m1, m2):
            assert np.array_equal(W1, W2) and np.array_equal(b1, b2)
    assert np.array_equal(multi.rom_weights, again.rom_weights)
    from skcornea.tonometry.estimator import load_estimator

    back = load_estimator(multi.save(tmp_path / "mf.npz"))
    assert np.array_equal(back.rom_weights, multi.rom_weights)
    assert back.info["multi_fidelity"]["n_pairs"] == 12
    # a chain of one level is the one-level estimator, bit for bit
    listed = build_estimator(P, S, DEFAULT_POSITIONS_MM, T_MS, OPTS, pairs=[pairs])
    assert np.array_equal(listed.rom_weights, multi.rom_weights)
    for m1, m2 in zip(multi.network.members, listed.network.members):
        for (W1, b1), (W2, b2) in zip(m1, m2):
            assert np.array_equal(W1, W2) and np.array_equal(b1, b2)


def test_load_pairs_checks_designs_and_meshes(tmp_path):
    from skcornea.tonometry.material import load_pairs

    x = DEFAULT_POSITIONS_MM

    def write(name, seed, mesh, n=4, drop=()):
        P = latin_hypercube(n, R, seed)
        keep = [i for i in range(n) if i not in drop]
        meta = {"seed": seed, "n": n, "options": mesh}
        path = tmp_path / name
        np.savez(path, parameters=P[keep], deformation_mm=_world(P[keep], False),
                 positions_mm=x, times_ms=T_MS, indices=np.array(keep),
                 observables="[]", meta=__import__("json").dumps(meta))
        return path

    coarse = {"element_size_mm": 1.5, "divisions": 1, "substeps": 1}
    fine = {"element_size_mm": 1.0, "divisions": 2, "substeps": 1}
    finer = {"element_size_mm": 0.7, "divisions": 2, "substeps": 1}
    [(P, Sc, Sf)], meshes = load_pairs([(write("c.npz", 3, coarse),
                                         write("f.npz", 3, fine, drop=(1,)))])
    assert len(P) == len(Sc) == len(Sf) == 3 and meshes == [coarse, fine]
    assert np.allclose(P, latin_hypercube(4, R, 3)[[0, 2, 3]])
    # a chain, its pairs given in any order: 1.5:1 -> 1.0:2 (seeds 3, 4), 1.0:2 -> 0.7:2 (seed 4)
    levels, meshes = load_pairs([(write("f4.npz", 4, fine), write("g4.npz", 4, finer, n=4)),
                                 (write("c.npz", 3, coarse), write("f.npz", 3, fine)),
                                 (write("c4.npz", 4, coarse), write("f4.npz", 4, fine))])
    assert meshes == [coarse, fine, finer] and [len(lv[0]) for lv in levels] == [8, 4]
    assert np.allclose(levels[1][0], latin_hypercube(4, R, 4))
    with pytest.raises(ValueError, match="designs differ"):
        load_pairs([(write("c.npz", 3, coarse), write("f4.npz", 4, fine))])
    with pytest.raises(ValueError, match="same mesh"):
        load_pairs([(write("c.npz", 3, coarse), write("c2.npz", 3, coarse))])
    with pytest.raises(ValueError, match="do not form one chain"):  # two fine meshes of one
        load_pairs([(write("c.npz", 3, coarse), write("f.npz", 3, fine)),
                    (write("c.npz", 3, coarse), write("g.npz", 3, finer))])
    with pytest.raises(ValueError, match="do not form one chain"):  # a gap: 1.5 -> 1.0, 0.7 -> 0.5
        load_pairs([(write("c.npz", 3, coarse), write("f.npz", 3, fine)),
                    (write("g.npz", 3, finer), write("h.npz", 3, dict(finer, divisions=3)))])


# ------------------------------------------------------------------------------------------
# refinement orders of the air-puff study


def _obs(v):
    names = AirPuffObservables.__dataclass_fields__
    return AirPuffObservables(**{k: v for k in names})


def test_refinement_orders_of_known_convergence():
    """Runs whose error is C h^2 in-plane and C' t^1 through the thickness (t ~ 1 / layers):
    the orders, the Richardson limits and the levels' distances to the limit come back."""
    s0 = np.linspace(0.1, 1.0, 30)

    def run(e):
        return {"seq": s0 * (1 + e), "obs": _obs(2.0 + e)}

    lv = [(1.5, 2), (1.0, 2), (0.7, 2)]
    out = refinement_orders(lv, [run(0.04 * h ** 2) for h, _ in lv])
    assert out["refined"] == "in-plane"
    assert abs(out["sequence_order"] - 2) < 1e-6
    assert np.allclose(out["sequence_relative_error_to_extrapolation"],
                       [0.04 * h ** 2 for h, _ in lv], atol=1e-5)
    assert abs(out["deformation_amplitude_mm"]["order"] - 2) < 1e-3
    assert abs(out["time_max_velocity_ms"]["extrapolated"] - 2.0) < 1e-4
    lv = [(1.0, 1), (1.0, 2), (1.0, 3)]
    out = refinement_orders(lv, [run(0.03 / n) for _, n in lv])
    assert out["refined"] == "through-thickness" and abs(out["sequence_order"] - 1) < 1e-6
    # both directions at once: no single size, no order
    assert refinement_orders([(1.5, 1), (1.0, 2), (0.7, 3)], [run(0.0)] * 3) is None
    # non-monotone: no order, no extrapolation
    out = refinement_orders([(1.5, 2), (1.0, 2), (0.7, 2)],
                            [run(0.01), run(-0.01), run(0.005)])
    assert out["deformation_amplitude_mm"] == {"order": None, "extrapolated": None}


def test_airpuff_refinement_caches_runs_and_reports_orders(tmp_path, monkeypatch):
    """The refinement study on a stand-in simulator whose sequence error is C h^2: the in-plane
    series reports order 2, a second call with the same cache simulates nothing, and a series
    sharing levels runs only its new ones."""
    import io

    import skcornea.tonometry.airpuff as airpuff
    from skcornea.tonometry.observables import extract_observables

    calls = []

    class Fake:
        def __init__(self, h, div):
            x = np.linspace(-5, 5, 41)
            d = (1 + 0.02 * h ** 2 + 0.01 / div) * np.sin(np.pi * np.minimum(T_MS, 30) / 30) ** 2
            self.anterior_x_mm = np.tile(x, (140, 1))
            self.anterior_z_mm = -x ** 2 / 15.6 - d[:, None] * np.exp(-x ** 2 / 4)
            self.observables = extract_observables(T_MS, d)
            self.info = {"n_nodes": int(100 / h ** 2) * div}

    def fake(eye, model_options=None, profile=None, options=None):
        calls.append((model_options.element_size_mm, model_options.divisions, options.substeps))
        return Fake(model_options.element_size_mm, model_options.divisions)

    monkeypatch.setattr(airpuff, "simulate_airpuff", fake)
    kw = dict(eye_id="R13", substeps=(1,), estimate=False, cache_dir=tmp_path,
              stream=io.StringIO())
    out = airpuff.airpuff_refinement(levels="1.5:2,1.0:2,0.7:2", **kw)
    assert calls == [(1.5, 2, 1), (1.0, 2, 1), (0.7, 2, 1)]
    (orders,) = out["observed_orders"]
    assert orders["refined"] == "in-plane" and abs(orders["sequence_order"] - 2) < 1e-3
    assert [d["meshes"] for d in out["successive_differences"]] == ["1.5:2 - 1:2", "1:2 - 0.7:2"]
    again = airpuff.airpuff_refinement(levels="1.5:2,1.0:2,0.7:2", **kw)
    assert len(calls) == 3 and again["observed_orders"] == out["observed_orders"]
    airpuff.airpuff_refinement(levels="1.0:1,1.0:2,1.0:3", **kw)
    assert calls[3:] == [(1.0, 1, 1), (1.0, 3, 1)]
