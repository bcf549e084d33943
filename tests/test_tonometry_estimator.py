"""skcornea.tonometry: the simulation set, the ROM, the network, the Corvis reader and the
material estimator (issue 8, items 4-6).

No air puff is simulated here (the set generator runs on a stand-in simulator); the shipped
estimator and sets are exercised as they are.  The benchmark figures come from
``skcornea bench material``.
"""

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from skcornea.tonometry import simset
from skcornea.tonometry.corvis import (EXAMPLE_SEQUENCE_FILE, CorvisSequence, read_sequence,
                                       write_sequence_json)
from skcornea.tonometry.estimator import (ESTIMATOR_FILE, DEFAULT_POSITIONS_MM, EstimatorOptions,
                                          build_estimator, estimate_from_deformation,
                                          load_estimator, material_from_unit, material_to_unit)
from skcornea.tonometry.network import MLPEnsemble, train_ensemble
from skcornea.tonometry.rom import fit_rom, polynomial_features, profile_deformation
from skcornea.tonometry.simset import (PARAMETER_NAMES, SamplingRanges, latin_hypercube,
                                       sample_eye)
from skcornea.tonometry.wiop import ExtrapolationWarning

T_MS = np.arange(140) / 4.33


# ------------------------------------------------------------------------------------------
# design of the set


def test_latin_hypercube_strata_seed_and_ranges():
    r = SamplingRanges()
    a = latin_hypercube(20, r, seed=3)
    assert a.shape == (20, len(PARAMETER_NAMES))
    assert np.array_equal(a, latin_hypercube(20, r, seed=3))
    assert not np.array_equal(a, latin_hypercube(20, r, seed=4))
    u = r.to_unit(a)
    for j in range(u.shape[1]):  # one sample per stratum [k/n, (k+1)/n) of every variable
        assert sorted(np.floor(u[:, j] * 20).astype(int)) == list(range(20))
    assert np.allclose(r.from_unit(u), a)
    lo, hi = r.bounds
    assert lo[0] == 10.0 and hi[0] == 120.0 and lo[3] == 8.0 and hi[3] == 30.0
    assert r.outside([5.0, 100, 500, 16, 43, 550, 0.81]) == [("c10_kpa", 5.0, (10.0, 120.0))]
    with pytest.raises(ValueError, match=r"SamplingRanges.k2 = \(5, 1\)"):
        SamplingRanges(k2=(5, 1))
    with pytest.raises(ValueError, match="n = 0"):
        latin_hypercube(0)


def test_sample_eye_geometry():
    eye = sample_eye([50.0, 100.0, 400.0, 20.0, 45.0, 530.0, 0.8])
    t = eye.topography
    assert t.keratometry.km_d == 45.0 and t.keratometry.cylinder_d == 0.0
    assert t.posterior_radius_mm == pytest.approx(0.8 * 337.5 / 45.0)
    assert eye.iop.value_mmhg == 20.0 and eye.material.k2 == 400.0


class _FakeResult:
    """What simulate_set reads from an AirPuffResult, from a closed-form 'cornea'."""

    def __init__(self, eye):
        from skcornea.tonometry.observables import extract_observables

        x = np.linspace(-4, 4, 41)
        amp = 0.3 + 20.0 / eye.material.c10_kpa
        d = amp * np.sin(np.pi * np.minimum(T_MS, 30) / 30) ** 2
        self.times_ms = T_MS
        self.anterior_x_mm = np.tile(x, (140, 1))
        self.anterior_z_mm = -x**2 / 15.6 - d[:, None] * np.exp(-x**2 / 4)
        self.posterior_x_mm, self.posterior_z_mm = self.anterior_x_mm, self.anterior_z_mm - 0.5
        self.apex_deformation_mm = d
        self.apex_velocity_m_per_s = np.gradient(d, T_MS)
        self.iop_mmhg = np.full(140, eye.iop.value_mmhg)
        self.observables = extract_observables(T_MS, d)
        self.info = {"n_nodes": 1}


def test_simulate_set_chunks_resumes_and_records_failures(tmp_path, monkeypatch):
    import skcornea.tonometry.airpuff as airpuff

    calls = []

    def fake(eye, model_options=None, profile=None, options=None):
        calls.append(eye.eye_id)
        if eye.eye_id == "sample_00003":
            raise RuntimeError("Newton did not converge")
        return _FakeResult(eye)

    monkeypatch.setattr(airpuff, "simulate_airpuff", fake)
    out = tmp_path / "set"
    r1 = simset.simulate_set(out, 6, chunk=2, seed=7, progress=False)
    assert (r1["done"], r1["remaining"], r1["simulated"]) == (2, 4, 2)
    (out / "sample_00002.tmp.npz").write_bytes(b"killed mid-write")  # not a finished sample
    r2 = simset.simulate_set(out, 6, seed=7, progress=False)
    assert (r2["done"], r2["failed"], r2["remaining"]) == (5, 1, 0)
    assert calls == [f"sample_{i:05d}" for i in range(6)]  # each sample simulated once
    assert "Newton" in json.loads((out / "sample_00003.failed.json").read_text())["error"]
    assert simset.simulate_set(out, 6, seed=7, progress=False)["simulated"] == 0
    with pytest.raises(ValueError, match="different design"):
        simset.simulate_set(out, 6, seed=8, progress=False)
    params, samples = simset.load_set(out)
    design = json.loads((out / "design.json").read_text())
    assert np.allclose(params[0], design["samples"][0])
    assert samples[0]["anterior_z_mm"].shape == (140, 41)
    path = simset.export_compact_set(out, tmp_path / "c.npz", DEFAULT_POSITIONS_MM)
    c = simset.load_compact_set(path)
    assert c.deformation_mm.shape == (5, 140, 21) and c.meta["failed"] == [3]
    j = 10  # x = 0
    assert np.allclose(c.deformation_mm[:, :, j], [s["apex_deformation_mm"] for s in samples],
                       atol=1e-6)


def test_simulate_set_cli(tmp_path, monkeypatch, capsys):
    import skcornea.tonometry.airpuff as airpuff
    from skcornea.cli import main

    monkeypatch.setattr(airpuff, "simulate_airpuff", lambda eye, *a, **k: _FakeResult(eye))
    assert main(["-q", "tonometry", "simulate-set", "--out", str(tmp_path / "s"), "--n", "3",
                 "--chunk", "2"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["done"] == 2 and out["remaining"] == 1


# ------------------------------------------------------------------------------------------
# ROM


def test_profile_deformation_at_fixed_positions():
    """A profile translated sideways by s and sunk by d: at fixed x the deformation is
    -(z(x - s) - z(x)) + d, not the material points' d."""
    x = np.linspace(-4.5, 4.5, 91)
    z0 = -x**2 / 15.6
    s, d = 0.2, 0.05
    X = np.vstack([x, x + s])
    Z = np.vstack([z0, z0 - d])
    xs = np.array([-3.0, 0.0, 2.0])
    out = profile_deformation(X, Z, xs)
    exact = d + ((xs - s) ** 2 - xs**2) / 15.6
    assert np.allclose(out[0], 0.0)
    assert np.allclose(out[1], exact, atol=2e-4)  # linear interpolation on a 0.1 mm grid
    with pytest.raises(ValueError, match="common x range"):
        profile_deformation(X, Z, [4.6])  # beyond frame 0 (common range [-4.3, 4.5])


def test_rom_amplitude_and_shape():
    """Sequences s = exp(g(xi)) (cos th(xi) u1 + sin th(xi) u2), xi the unit-scaled logarithms
    of the inputs, g cubic: with a fixed shape (th = 0) the ROM reproduces unseen sequences to
    round-off; with a shape turning with the inputs, degree 3 beats degree 1 by far."""
    r = SamplingRanges()
    lo, hi = r.bounds
    rng = np.random.default_rng(0)
    n_x = 9
    u1, u2 = np.linalg.qr(rng.normal(size=(140 * n_x, 2)))[0].T
    xs = np.linspace(-4, 4, n_x)

    def world(P, turn):
        xi = np.log(P / lo) / np.log(hi / lo)
        g = -1 + xi[:, 0] ** 3 - xi[:, 3] + xi[:, 1] * xi[:, 4] + 0.5 * xi[:, 2] ** 2 * xi[:, 5]
        th = turn * (xi[:, 0] - xi[:, 6])
        return np.exp(g)[:, None] * (np.cos(th)[:, None] * u1 + np.sin(th)[:, None] * u2)

    P, Pt = latin_hypercube(150, r, seed=1), latin_hypercube(10, r, seed=2)
    assert polynomial_features(np.zeros((1, 7)), 3).shape[1] == math.comb(10, 3)
    rom = fit_rom(P, world(P, 0.0), xs, 140, r, degree=3, ridge=0.0)
    err, proj = rom.relative_error(Pt, world(Pt, 0.0))
    assert err.max() < 1e-8 and proj.max() < 1e-12
    z = rom.encode(world(Pt, 0.0))
    assert np.allclose(rom.decode(z), world(Pt, 0.0), rtol=1e-12, atol=0)
    e3 = fit_rom(P, world(P, 0.3), xs, 140, r, degree=3, ridge=0.0).relative_error(
        Pt, world(Pt, 0.3))[0]
    e1 = fit_rom(P, world(P, 0.3), xs, 140, r, degree=1, ridge=0.0).relative_error(
        Pt, world(Pt, 0.3))[0]
    print(f"turning shape: held-out error degree 3 {e3.max():.2e}, degree 1 {e1.max():.2e}")
    assert e3.max() < 0.1 * e1.max()
    with pytest.raises(ValueError, match="degree = 7"):
        fit_rom(P, world(P, 0.0), xs, 140, r, degree=7)
    with pytest.raises(ValueError, match="identically zero"):
        rom.encode(np.zeros(140 * n_x))


# ------------------------------------------------------------------------------------------
# network


def _toy(n, seed):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, size=(n, 3))
    y = np.column_stack([0.5 + 0.4 * np.sin(x[:, 0]) * x[:, 1], 0.5 + 0.3 * x[:, 2] ** 2])
    return x, y


def test_network_numpy_forward_matches_torch_and_training_is_reproducible():
    import torch

    x, y = _toy(512, 0)
    kw = dict(n_members=2, hidden=(16,), epochs=100, batch_size=128, learning_rate=1e-2, seed=5)
    net, hist = train_ensemble(x, y, x_valid=_toy(128, 1)[0], y_valid=_toy(128, 1)[1], **kw)
    net2, _ = train_ensemble(x, y, **kw)
    for m1, m2 in zip(net.members, net2.members):
        for (W1, b1), (W2, b2) in zip(m1, m2):
            assert np.array_equal(W1, W2) and np.array_equal(b1, b2)
    # the numpy forward pass against torch's own layers with the same weights
    (W0, b0), (W1, b1) = net.members[0]
    with torch.no_grad():
        ref = torch.sigmoid(torch.tanh(torch.as_tensor(x) @ torch.as_tensor(W0).T
                                       + torch.as_tensor(b0)) @ torch.as_tensor(W1).T
                            + torch.as_tensor(b1)).numpy()
    assert np.abs(net.member_outputs(x)[0] - ref).max() < 1e-12
    # it learned something: validation MSE well below the variance of the targets
    assert max(hist["valid_mse"]) < 0.2 * float(np.var(_toy(128, 1)[1], axis=0).sum())
    back = MLPEnsemble.from_arrays(net.to_arrays())
    assert np.array_equal(back.member_outputs(x), net.member_outputs(x))
    with pytest.raises(ValueError, match=r"targets y must lie in \[0, 1\]"):
        train_ensemble(x, y + 1.0)
    with pytest.raises(ValueError, match="the network takes 3"):
        net.member_outputs(np.zeros((1, 4)))


def test_material_unit_mapping_roundtrip():
    r = SamplingRanges()
    m = np.array([[10.0, 90.0, 200.0], [120.0, 130.0, 1000.0], [math.sqrt(1200), 110, 600]])
    u = material_to_unit(m, r)
    assert np.allclose(u, [[0, 0, 0], [1, 1, 1], [0.5, 0.5, 0.5]])
    assert np.allclose(material_from_unit(u, r), m)


# ------------------------------------------------------------------------------------------
# estimator on a synthetic world (sequences a closed-form function of the parameters)


def _world(P):
    """Deformation sequences (m, 140, 21) whose amplitude and width depend on C10, k1, k2,
    IOP and CCT (a smooth, invertible toy map; not physics)."""
    x = DEFAULT_POSITIONS_MM
    amp = 1.6 * (10.0 / P[:, 0]) ** 0.6 * (16.0 / P[:, 3]) ** 0.5 * (540.0 / P[:, 5])
    width = 1.5 + 0.01 * (P[:, 1] - 90.0) + 0.001 * (P[:, 2] - 200.0)
    tail = np.sin(np.pi * np.minimum(T_MS, 30) / 30) ** 2
    return (amp[:, None, None] * tail[None, :, None]
            * np.exp(-(x[None, None, :] / width[:, None, None]) ** 2))


@pytest.fixture(scope="module")
def toy_estimator():
    P = latin_hypercube(60, seed=11)
    D = _world(P)
    opts = EstimatorOptions(n_training=3000, n_validation=300, n_members=2, epochs=40,
                            learning_rate=1e-2, batch_size=128, hidden=(32, 32),
                            rom_degrees=(2, 3), rom_ridges=(1e-4,), max_rank=6, cv_folds=3)
    return build_estimator(P, D.reshape(60, -1), DEFAULT_POSITIONS_MM, T_MS, opts)


def test_estimator_on_toy_world_saves_loads_and_estimates(toy_estimator, tmp_path):
    est = toy_estimator
    assert est.info["pod_rank"] >= 1 and est.info["training_seconds"] > 0
    path = est.save(tmp_path / "e.npz")
    back = load_estimator(path)
    Pt = latin_hypercube(12, seed=12)
    Dt = _world(Pt)
    errs = []
    for p, d in zip(Pt, Dt):
        a = estimate_from_deformation(d, T_MS, *p[4:], iop_mmhg=p[3], estimator=est)
        b = estimate_from_deformation(d, T_MS, *p[4:], iop_mmhg=p[3], estimator=back)
        assert a["c10_kpa"] == pytest.approx(b["c10_kpa"], rel=1e-5)  # float32 POD modes
        assert 10.0 <= a["c10_kpa"] <= 120.0 and 90.0 <= a["k1_kpa"] <= 130.0
        assert a["extrapolating"] == [] and a["iop_source"] == "given"
        errs.append(abs(a["c10_kpa"] - p[0]) / p[0])
    # C10 drives the amplitude: it is recovered (a wrong input order or scaling would not)
    assert np.mean(errs) < 0.15


def test_estimator_warns_and_refuses(toy_estimator):
    est = toy_estimator
    p = latin_hypercube(1, seed=13)[0]
    d = _world(p[None])[0]
    with pytest.warns(ExtrapolationWarning, match="km_d = 49 is outside the training range"
                                                  r" \[42, 47\]: extrapolating"):
        r = estimate_from_deformation(d, T_MS, 49.0, p[5], p[6], iop_mmhg=p[3], estimator=est)
    assert r["extrapolating"] == ["km_d"]
    with pytest.warns(ExtrapolationWarning, match="unlike the training sequences"):
        r = estimate_from_deformation(d[:, ::-1] * np.linspace(0.2, 2, 21), T_MS, *p[4:],
                                      iop_mmhg=p[3], estimator=est)
    assert "sequence_shape" in r["extrapolating"]
    with pytest.raises(ValueError, match=r"shape \(140, 20\); the estimator takes \(140 frames,"
                                         " 21 positions\\)"):
        estimate_from_deformation(d[:, :20], T_MS, *p[4:], iop_mmhg=p[3], estimator=est)
    # no IOP: wIOP from the time of maximum velocity (7.5 ms here: inside Eq. (1)'s range)
    r = estimate_from_deformation(d, T_MS, *p[4:], estimator=est)
    assert r["iop_source"] == "wIOP, Eq. (1)"
    assert r["time_max_velocity_ms"] == pytest.approx(7.5, abs=0.02)
    late = _world(p[None])[0][np.clip(np.arange(140) - 30, 0, None)]  # 7 ms later: 14.4 ms
    with pytest.raises(ValueError, match="time_max_velocity_ms = 14.4.*outside the validity"):
        estimate_from_deformation(late, T_MS, *p[4:], estimator=est)


def test_geometry_input_of_a_toric_cornea(toy_estimator):
    """The imaged meridian's power and radius ratio against Km's, by hand; a dict topography
    with a cylinder gives what the SummaryTopography gives; without cylinder the two choices
    agree exactly."""
    from skcornea.eye import Keratometry, SummaryTopography
    from skcornea.tonometry.estimator import geometry_of
    from skcornea.tonometry.material import estimate_material

    topo = SummaryTopography(Keratometry(42.5, 45.5, 30.0), 540.0, posterior_radius_mm=6.4)
    k0 = 42.5 + 3.0 * np.sin(np.radians(30.0)) ** 2  # 43.25 D along 0-180 deg
    assert geometry_of(topo, "imaged_meridian") == pytest.approx((k0, 540.0, 6.4 / (337.5 / k0)))
    assert geometry_of(topo, "mean") == pytest.approx((44.0, 540.0, 6.4 / (337.5 / 44.0)))
    assert geometry_of(topo) == geometry_of(topo, "imaged_meridian")  # the default
    with pytest.raises(ValueError, match="'steepest' is not a valid KeratometryInput"):
        geometry_of(topo, "steepest")
    p = latin_hypercube(1, seed=13)[0]
    seq = CorvisSequence(T_MS, DEFAULT_POSITIONS_MM, _world(p[None])[0], p[3], {}, "")
    with pytest.warns(ExtrapolationWarning, match="cylinder_d = 3 D exceeds 1 D"):
        a = estimate_material(seq, topo, estimator=toy_estimator, keratometry="imaged_meridian")
    with pytest.warns(ExtrapolationWarning, match="cylinder_d = 3 D"):
        b = estimate_material(seq, {"km_d": 44.0, "cct_um": 540.0, "posterior_radius_mm": 6.4,
                                    "cylinder_d": 3.0, "flat_axis_deg": 30.0},
                              estimator=toy_estimator, keratometry="imaged_meridian")
    assert a["c10_kpa"] == b["c10_kpa"] and a["geometry"] == b["geometry"]
    assert a["geometry"]["km_d"] == pytest.approx(k0) and a["extrapolating"] == ["cylinder_d"]
    assert a["geometry"]["topography_km_d"] == pytest.approx(44.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ExtrapolationWarning)  # 3 D is allowed with 3.5
        estimate_material(seq, topo, estimator=toy_estimator, cylinder_tolerance_d=3.5)
    plain = {"km_d": 44.0, "cct_um": 540.0}
    m = estimate_material(seq, plain, estimator=toy_estimator, keratometry="mean")
    i = estimate_material(seq, plain, estimator=toy_estimator)
    assert m["c10_kpa"] == i["c10_kpa"] and m["geometry"]["posterior_ratio"] == pytest.approx(
        i["geometry"]["posterior_ratio"])


# ------------------------------------------------------------------------------------------
# Corvis reader


def _sequence(n_frames=140, rate=4330.0):
    x = np.linspace(-5, 5, 26)
    t = 1e3 * np.arange(n_frames) / rate
    d = np.outer(np.sin(np.pi * np.minimum(t, 30) / 30) ** 2, np.exp(-x**2 / 4))
    return t, x, d


def test_corvis_json_and_csv_roundtrip(tmp_path):
    t, x, d = _sequence()
    seq = CorvisSequence(t, x, d, 15.0, {"km_d": 43.0, "cct_um": 540.0}, "synthetic")
    path = write_sequence_json(tmp_path / "s.json", seq)
    back = read_sequence(path)
    assert np.allclose(back.deformation_mm, d, atol=1e-6) and back.iop_mmhg == 15.0
    assert back.topography == {"km_d": 43.0, "cct_um": 540.0}
    assert back.frame_rate_hz == pytest.approx(4330.0, rel=1e-9)
    lines = ["# iop_mmhg = 14", "# km_d = 44.5", "# cct_um = 520",
             "time_ms," + ",".join(f"{v:.3f}" for v in x)]
    lines += [f"{ti:.6f}," + ",".join(f"{v:.6f}" for v in row) for ti, row in zip(t, d)]
    (tmp_path / "s.csv").write_text("\n".join(lines) + "\n")
    c = read_sequence(tmp_path / "s.csv")
    assert np.allclose(c.deformation_mm, d, atol=1e-6) and c.iop_mmhg == 14.0
    assert c.topography == {"km_d": 44.5, "cct_um": 520.0}
    r = c.resampled(DEFAULT_POSITIONS_MM)
    assert r.shape == (140, 21)
    assert np.allclose(r[:, 10], d[:, np.argmin(np.abs(x))], atol=1e-6)


def test_corvis_bad_input(tmp_path):
    t, x, d = _sequence(139)
    with pytest.raises(ValueError, match="139 frames: the Corvis ST records 140"):
        CorvisSequence(t, x, d)
    t, x, d = _sequence(140, rate=4000.0)
    with pytest.raises(ValueError, match="frame_rate_hz = 4000: the Corvis ST records 4330"):
        CorvisSequence(t, x, d)
    t, x, d = _sequence()
    with pytest.raises(ValueError, match=r"deformation_mm has shape \(140, 25\)"):
        CorvisSequence(t, x, d[:, 1:])
    d2 = d.copy()
    d2[5, 5] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        CorvisSequence(t, x, d2)
    narrow = CorvisSequence(t, x / 2, d)
    with pytest.raises(ValueError, match=r"cover \[-2.5, 2.5\] mm; the estimator needs \[-4, 4\]"):
        narrow.resampled(DEFAULT_POSITIONS_MM)
    (tmp_path / "a.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match="format = 'other'"):
        read_sequence(tmp_path / "a.json")
    (tmp_path / "a.txt").write_text("")
    with pytest.raises(ValueError, match="unknown extension"):
        read_sequence(tmp_path / "a.txt")


# ------------------------------------------------------------------------------------------
# the shipped estimator, sets and example


def test_shipped_estimator_on_the_shipped_example(capsys):
    from skcornea.cli import main

    est = load_estimator()
    assert ESTIMATOR_FILE.stat().st_size < 1_000_000
    seq = read_sequence(EXAMPLE_SEQUENCE_FILE)
    truth = json.loads(EXAMPLE_SEQUENCE_FILE.read_text())["truth"]
    assert main(["material", "estimate", str(EXAMPLE_SEQUENCE_FILE)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["iop_source"] == "given" and out["iop_mmhg"] == pytest.approx(truth["iop_mmhg"])
    for name, (lo, hi) in (("c10_kpa", (10, 120)), ("k1_kpa", (90, 130)), ("k2", (200, 1000))):
        assert lo <= out[name] <= hi and out[name + "_std"] >= 0
    assert out["extrapolating"] == []
    assert seq.deformation_mm.shape[0] == 140 and est.positions_mm.shape == (21,)
    # a geometry outside the training ranges is warned about, not silently used
    with pytest.warns(ExtrapolationWarning, match="cct_um = 400"):
        main(["material", "estimate", str(EXAMPLE_SEQUENCE_FILE), "--km", "44", "--cct", "400"])
    capsys.readouterr()
    # a cylinder from the command line: the imaged meridian by default, warned above 1 D;
    # Km on request, warned above 0.25 D
    with pytest.warns(ExtrapolationWarning, match="cylinder_d = 2.5 D exceeds 1 D"):
        main(["material", "estimate", str(EXAMPLE_SEQUENCE_FILE), "--km", "43.8", "--cct",
              "565", "--cylinder", "2.5", "--axis", "0"])
    toric = json.loads(capsys.readouterr().out)
    assert toric["extrapolating"] == ["cylinder_d"]
    assert toric["geometry"]["km_d"] == pytest.approx(42.55)  # K1 along the flat horizontal
    assert toric["geometry"]["keratometry"] == "imaged_meridian"
    with pytest.warns(ExtrapolationWarning, match="cylinder_d = 0.5 D exceeds 0.25 D.*'mean'"):
        main(["material", "estimate", str(EXAMPLE_SEQUENCE_FILE), "--km", "43.8", "--cct",
              "565", "--cylinder", "0.5", "--keratometry", "mean"])
    assert json.loads(capsys.readouterr().out)["geometry"]["km_d"] == pytest.approx(43.8)


def test_shape_check_tolerates_white_noise_not_a_foreign_shape():
    """The POD shape check with measurement noise: the noise estimate recovers the SD of white
    noise added to a simulated sequence; noise alone (10 um) is not flagged, a shape unlike the
    training eyes' (the profile read 0.2 mm off the apex, an asymmetry rotationally symmetric
    eyes lack) is, with or without the noise; on pure noise the excess has the chi-square SD
    sqrt(2 (n - r)) sigma^2 the margin assumes."""
    from skcornea.tonometry.estimator import shape_check_excess
    from skcornea.tonometry.material import FINEST_TEST_SET_FILES
    from skcornea.tonometry.rom import noise_sd_mm, projection_residual

    est = load_estimator()
    test = simset.load_compact_set(FINEST_TEST_SET_FILES[0])
    d, p = test.deformation_mm[0].astype(float), test.parameters[0]
    rng = np.random.default_rng(4)
    noisy = d + rng.normal(scale=0.010, size=d.shape)
    residual = projection_residual(est.basis, noisy.ravel())
    assert noise_sd_mm(residual.reshape(d.shape)) == pytest.approx(0.010, rel=0.05)
    assert noise_sd_mm(d) < 0.002  # the smooth sequence itself: its second differences

    def flags(seq):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ExtrapolationWarning)
            r = estimate_from_deformation(seq, test.times_ms, p[4], p[5], p[6], iop_mmhg=p[3],
                                          estimator=est)
        return r

    clean, with_noise = flags(d), flags(noisy)
    assert "sequence_shape" not in clean["extrapolating"] + with_noise["extrapolating"]
    assert with_noise["noise_sd_um"] == pytest.approx(10.0, rel=0.05)
    assert with_noise["pod_projection_error"] > 2 * est.max_projection_error  # the old check
    x = est.positions_mm
    off = np.array([np.interp(x - 0.2, x, row) for row in d])
    assert "sequence_shape" in flags(off)["extrapolating"]
    assert "sequence_shape" in flags(off + (noisy - d))["extrapolating"]
    n, r = d.size, est.basis.rank
    V = est.basis.modes
    excess = []
    for _ in range(400):
        e = rng.normal(size=n)
        res = e - V.T @ (V @ e)
        excess.append(shape_check_excess(res, noise_sd_mm(res.reshape(d.shape)), r, 1.0, 0.0)
                      + 4 * np.sqrt(2 * (n - r)) * noise_sd_mm(res.reshape(d.shape)) ** 2)
    assert np.std(excess) == pytest.approx(np.sqrt(2 * (n - r)), rel=0.15)
    assert abs(np.mean(excess)) < 0.25 * np.sqrt(2 * (n - r))


def test_benchmark_with_measurement_noise():
    """bench material's noise: none gives the noise-free figures, a seed repeats itself, and
    20 um of noise makes the estimates worse, without shape flags."""
    import io

    from skcornea.tonometry.material import benchmark_material

    kw = dict(stream=io.StringIO(), repeats=1)
    clean = benchmark_material(**kw)
    assert benchmark_material(noise_um=0.0, **kw)["mape_percent"] == clean["mape_percent"]
    a = benchmark_material(noise_um=20.0, noise_seed=3, **kw)
    assert benchmark_material(noise_um=20.0, noise_seed=3, **kw)["mape_percent"] == a[
        "mape_percent"]
    assert a["noise_um"] == 20.0 and "sequence_shape" not in a["extrapolation_flags_on_test_set"]
    assert all(a["mape_percent"][n] > clean["mape_percent"][n] for n in a["mape_percent"])
    with pytest.raises(ValueError, match="noise_um = -1.0: allowed 0 to 100 um"):
        benchmark_material(noise_um=-1.0, **kw)


def test_benchmark_on_the_shipped_sets():
    """The benchmark's plumbing on the shipped sets; its baseline recomputed by hand, and the
    estimator beats the uninformed guess on C10 and k2 (the figures are `bench material`'s)."""
    import io

    from skcornea.tonometry.material import FINEST_TEST_SET_FILES, benchmark_material

    out = benchmark_material(stream=io.StringIO(), repeats=3)
    test = simset.concat_compact_sets(simset.load_compact_set(p) for p in FINEST_TEST_SET_FILES)
    assert len(test.parameters) == 52 and test.meta["seed"] == [5, 7, 9]
    assert out["test_mesh"] == {"element_size_mm": 0.5, "divisions": 2, "substeps": 1}
    assert out["fine_mesh"] == out["test_mesh"]
    c10, k1, k2 = test.parameters[:, 0], test.parameters[:, 1], test.parameters[:, 2]
    base = out["mape_percent_range_centre_baseline"]
    assert base["c10_kpa"] == pytest.approx(100 * np.mean(np.abs(math.sqrt(1200) - c10) / c10),
                                            abs=0.01)
    assert base["k1_kpa"] == pytest.approx(100 * np.mean(np.abs(110 - k1) / k1), abs=0.01)
    assert base["k2"] == pytest.approx(100 * np.mean(np.abs(600 - k2) / k2), abs=0.01)
    assert out["n_test_simulations"] == len(test.parameters)
    assert out["train_seed"] == [1, 11, 12] and not set(out["train_seed"]) & set(out["test_seed"])
    m = out["mape_percent"]
    assert m["c10_kpa"] < 0.5 * base["c10_kpa"] and m["k2"] < 0.75 * base["k2"]
    assert 0 < out["rom"]["held_out_relative_error_median"] < 0.1
    assert all(abs(out["mean_signed_error_percent"][n]) <= m[n] + 0.01 for n in m)
    # the pair sets the estimator names are found in a fresh checkout by their names
    from dataclasses import replace

    from skcornea.tonometry.material import generation_seconds

    assert out["generation_hours"] == generation_seconds()["total_hours"]
    est = load_estimator()
    mf = dict(est.info["multi_fidelity"])
    mf["pair_sets"] = [["/elsewhere/" + Path(p).name for p in pair] for pair in mf["pair_sets"]]
    moved = replace(est, info=dict(est.info, multi_fidelity=mf))
    assert benchmark_material(moved, stream=io.StringIO(), repeats=1)["generation_hours"] == (
        out["generation_hours"])


def test_bench_material_cli_writes_json(tmp_path, capsys):
    from skcornea.cli import main
    from skcornea.tonometry.material import TEST_SET_FILE

    path = tmp_path / "b.json"
    assert main(["bench", "material", "--test-set", str(TEST_SET_FILE), "--json",
                 str(path)]) == 0
    printed = json.loads(capsys.readouterr().out)
    written = json.loads(path.read_text())
    assert isinstance(written, list) and len(written) == 1
    assert written[0]["mape_percent"] == printed["mape_percent"]
    assert written[0]["test_seed"] == 2 and written[0]["n_test_simulations"] == 25


def test_shipped_estimator_is_corrected_to_the_fine_mesh():
    """The shipped estimator is the multi-fidelity one, corrected in two levels (coarse training
    set -> the 1.0 mm / 2-layer mesh -> the 0.5 mm / 2-layer mesh): its shape check accepts the
    finest level's test sequences (the coarse-only estimator flagged every 1.0 mm one), and its
    corrected ROM is nearer them than the 1.0 mm ones and those nearer than the training mesh's
    test sequences."""
    import io

    from skcornea.tonometry.material import (FINE_TEST_SET_FILE, FINEST_TEST_SET_FILES,
                                             PAIR_SET_FILES, TEST_SET_FILE,
                                             benchmark_material, load_pairs)

    est = load_estimator()
    mf = est.info["multi_fidelity"]
    levels, meshes = load_pairs(PAIR_SET_FILES)
    assert mf["n_pairs"] == sum(len(lv[0]) for lv in levels) and mf["meshes"] == meshes
    assert mf["fine_mesh"] == meshes[-1] and len(mf["levels"]) == len(levels) == 2
    assert [m["element_size_mm"] for m in meshes] == [1.5, 1.0, 0.5]
    out = {name: benchmark_material(test_set=path, stream=io.StringIO(), repeats=1)
           for name, path in (("0.5", FINEST_TEST_SET_FILES[0]), ("1.0", FINE_TEST_SET_FILE),
                              ("1.5", TEST_SET_FILE))}
    assert out["0.5"]["extrapolation_flags_on_test_set"].get("sequence_shape", 0) <= 2
    rom = [out[k]["rom"]["held_out_relative_error_median"] for k in ("0.5", "1.0", "1.5")]
    assert rom[0] < rom[1] < rom[2]


def test_shipped_sets_are_distinct_designs_and_the_third_level_chains():
    """The training sets (seeds 1, 11, 12), the pair designs (3, 4, 6) and the test designs
    (2, 5, 7, 8, 9) share no sampled point; the 0.5:2 runs of the shipped second level are the
    first 8 of the seed-4 and seed-6 pair designs, and the previous chain's 0.7:2 level with
    the same runs as a third level chains as well."""
    from skcornea.tonometry.material import (FINE_TEST_SET_FILES, FINEST_TEST_SET_FILES,
                                             PAIR_SET_FILES, PAIR_SET_FILES_TO_07,
                                             TEST_SET_FILE, THIRD_LEVEL_PAIR_SET_FILES,
                                             TRAIN_SET_FILES, load_pairs)

    train = [simset.load_compact_set(p) for p in TRAIN_SET_FILES]
    assert [t.meta["seed"] for t in train] == [1, 11, 12]
    assert all(t.meta["options"] == train[0].meta["options"] for t in train)
    others = [simset.load_compact_set(p) for pair in PAIR_SET_FILES for p in pair]
    others += [simset.load_compact_set(p) for p in
               (TEST_SET_FILE,) + FINE_TEST_SET_FILES + FINEST_TEST_SET_FILES]
    rows = {tuple(r) for t in train for r in t.parameters}
    assert len(rows) == 300
    assert not rows & {tuple(r) for o in others for r in o.parameters}
    assert [t.meta["seed"] for t in map(simset.load_compact_set, FINEST_TEST_SET_FILES)] == [
        5, 7, 9]
    levels, meshes = load_pairs(PAIR_SET_FILES)
    assert [m["element_size_mm"] for m in meshes] == [1.5, 1.0, 0.5]
    assert [len(lv[0]) for lv in levels] == [44, 16]
    levels, meshes = load_pairs(PAIR_SET_FILES_TO_07 + THIRD_LEVEL_PAIR_SET_FILES)
    assert [m["element_size_mm"] for m in meshes] == [1.5, 1.0, 0.7, 0.5]
    assert [len(lv[0]) for lv in levels] == [44, 44, 16]
    for (fine07, fine05), (fine10, shipped05) in zip(THIRD_LEVEL_PAIR_SET_FILES,
                                                     PAIR_SET_FILES[3:]):
        a, b = simset.load_compact_set(fine07), simset.load_compact_set(fine05)
        assert fine05 == shipped05 and list(b.indices) == list(range(8))
        assert np.array_equal(b.parameters, a.parameters[:8])
        assert np.array_equal(b.parameters, simset.load_compact_set(fine10).parameters[:8])


@pytest.mark.slow
def test_shipped_estimator_is_reproducible(tmp_path):
    """`skcornea tonometry train` on the shipped set and pairs, default options and seed,
    rebuilds the shipped weights (about a minute)."""
    from skcornea.tonometry.material import PAIR_SET_FILES, train_material_estimator

    est = train_material_estimator(out=tmp_path / "e.npz", pairs=PAIR_SET_FILES)
    shipped = load_estimator()
    for m1, m2 in zip(est.network.members, shipped.network.members):
        for (W1, b1), (W2, b2) in zip(m1, m2):
            assert np.allclose(W1, W2, rtol=1e-9, atol=1e-12)
            assert np.allclose(b1, b2, rtol=1e-9, atol=1e-12)
    assert np.allclose(est.residual_std_unit, shipped.residual_std_unit, rtol=1e-9)


def test_concat_compact_sets_pools_and_checks():
    from skcornea.tonometry.material import FINE_TEST_SET_FILES, TEST_SET_FILE

    a, b = (simset.load_compact_set(p) for p in FINE_TEST_SET_FILES[:2])
    c = simset.concat_compact_sets([a, b])
    assert len(c.parameters) == len(a.parameters) + len(b.parameters) == c.meta["n"]
    assert np.array_equal(c.deformation_mm[len(a.parameters):], b.deformation_mm)
    assert c.meta["seed"] == [a.meta["seed"], b.meta["seed"]] and len(c.observables) == 40
    assert simset.concat_compact_sets([a]) is a
    with pytest.raises(ValueError, match="options"):
        simset.concat_compact_sets([a, simset.load_compact_set(TEST_SET_FILE)])
    with pytest.raises(ValueError, match="empty"):
        simset.concat_compact_sets([])


def _validation_study(folder, script, committed):
    """(folder path, imported script module) of a study in validation/; skips the test in a
    checkout without it (an installed package)."""
    import importlib.util

    v = Path(__file__).resolve().parents[1] / "validation" / folder
    if not (v / committed).exists():
        pytest.skip(f"no validation/{folder}/ in this checkout")
    spec = importlib.util.spec_from_file_location(Path(script).stem, v / script)
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    return v, study


def test_committed_cylinder_study_is_recomputed(tmp_path, capsys):
    """validation/airpuff-cylinder/: the committed table is recomputed from the committed runs
    with the shipped estimator, and what the docs, CYLINDER_BIAS_PERCENT_PER_D,
    CYLINDER_TOLERANCE_D and DEFAULT_KERATOMETRY draw from it holds: per geometry input, the
    tolerance is the largest cylinder (in 0.25 D steps) at which the largest per-dioptre bias
    of C10 and of k2 stays under half the estimator's RMS error on its test sets; the default
    input is the one with the larger tolerance on R63 alone (the rule fixed before R63 was
    simulated) and on all three eyes (session 8's), although session 6's rule on R51 (which
    kept Km then) still fails."""
    import io

    from skcornea.tonometry.estimator import DEFAULT_KERATOMETRY
    from skcornea.tonometry.material import (CYLINDER_BIAS_PERCENT_PER_D, CYLINDER_TOLERANCE_D,
                                             benchmark_material)

    v, study = _validation_study("airpuff-cylinder", "cylinder.py", "cylinder.json")
    out = study.report(v / "runs", None, tmp_path / "c.json")
    assert json.loads((tmp_path / "c.json").read_text()) == json.loads(
        (v / "cylinder.json").read_text())
    toric = [r for r in out["rows"] if r["cylinder_d"] > 0]
    rms = benchmark_material(stream=io.StringIO(), repeats=1)["rms_relative_error_percent"]

    def per_dioptre(choice, rows):
        return {n: max(abs(r[choice][n + "_change_percent"]) / r["cylinder_d"] for r in rows)
                for n in ("c10_kpa", "k2")}

    def tolerance(bias):
        return math.floor(4 * min(0.5 * rms[n] / bias[n] for n in bias)) / 4

    for choice in ("mean", "imaged_meridian"):
        bias = per_dioptre(choice, toric)
        assert bias == pytest.approx(CYLINDER_BIAS_PERCENT_PER_D[choice], abs=0.01)
        assert CYLINDER_TOLERANCE_D[choice] == tolerance(bias)
    # session 6's rule (the meridian only if it reduces both biases in every R51 variant)
    # fails on C10, as with that session's estimator
    r51 = [r for r in toric if r["eye"] == "R51"]
    assert len(r51) == 3 and any(
        abs(r["imaged_meridian"]["c10_kpa_change_percent"])
        >= abs(r["mean"]["c10_kpa_change_percent"]) for r in r51)
    # session 7's rule, written before R63 was simulated: the default is the input with the
    # larger tolerance on R63 alone
    r63 = [r for r in toric if r["eye"] == "R63"]
    assert len(r63) == 3
    tol63 = {c: tolerance(per_dioptre(c, r63)) for c in ("mean", "imaged_meridian")}
    print("tolerance on R63 alone [D]:", tol63)
    assert DEFAULT_KERATOMETRY.value == max(tol63, key=tol63.get)
    # session 8's rule for the chain that skips 0.7:2 (written before its cylinder figures):
    # the input with the larger tolerance on all three eyes, the imaged meridian on a tie
    larger = max(CYLINDER_TOLERANCE_D.values())
    assert DEFAULT_KERATOMETRY.value == ("imaged_meridian"
                                         if CYLINDER_TOLERANCE_D["imaged_meridian"] == larger
                                         else "mean")


def test_finest_check_sets_are_the_test_designs_one_level_finer():
    """FINEST_TEST_SET_FILES: the seed-5 and seed-7 0.7:2 test designs on 0.5:2 (same sampled
    variables, so that their estimates compare pairwise) and a seed-9 design;
    FINEST_CHECK_SET_FILES are the first 8 runs of the first two."""
    from skcornea.tonometry.material import (FINER_TEST_SET_FILES, FINEST_CHECK_SET_FILES,
                                             FINEST_TEST_SET_FILES)

    for fine05, fine07 in zip(FINEST_TEST_SET_FILES, FINER_TEST_SET_FILES[:2]):
        a, b = simset.load_compact_set(fine05), simset.load_compact_set(fine07)
        assert a.meta["options"] == {"element_size_mm": 0.5, "divisions": 2, "substeps": 1}
        assert (a.meta["seed"], a.meta["n"]) == (b.meta["seed"], b.meta["n"])
        assert list(a.indices) == list(range(20)) and not a.meta["failed"]
        assert np.array_equal(a.parameters, b.parameters)
        assert not np.allclose(a.snapshots, b.snapshots, rtol=1e-3)
    for check, full in zip(FINEST_CHECK_SET_FILES, FINEST_TEST_SET_FILES):
        a, b = simset.load_compact_set(check), simset.load_compact_set(full)
        assert list(a.indices) == list(range(8))
        assert np.array_equal(a.deformation_mm, b.deformation_mm[:8])
    s9 = simset.load_compact_set(FINEST_TEST_SET_FILES[2])
    assert (s9.meta["seed"], len(s9.parameters)) == (9, 12)


def test_generation_seconds_counts_each_set_once(tmp_path):
    """generation_seconds sums the per-run seconds the sets stored, each file once; the
    shipped estimator's sets stay within the issue's 3 h; a set without its timings is an
    error naming the file."""
    from skcornea.tonometry.material import (PAIR_SET_FILES, TRAIN_SET_FILES,
                                             generation_seconds)

    train_only = generation_seconds(pairs=())
    by_hand = sum(sum(simset.load_compact_set(p).meta["seconds"]) for p in TRAIN_SET_FILES)
    assert train_only["total_seconds"] == pytest.approx(by_hand, abs=0.1)
    assert len(train_only["files"]) == 3
    shipped = generation_seconds()
    assert generation_seconds(pairs=PAIR_SET_FILES + PAIR_SET_FILES) == shipped
    n_files = len({str(p) for pr in PAIR_SET_FILES for p in pr}) + 3
    assert len(shipped["files"]) == n_files
    assert train_only["total_seconds"] < shipped["total_seconds"] < 3 * 3600
    print("generation of the shipped sets [h]:", shipped["total_hours"])
    with np.load(TRAIN_SET_FILES[0]) as z:
        arrays = dict(z)
    meta = json.loads(str(arrays["meta"]))
    del meta["seconds"]
    arrays["meta"] = json.dumps(meta)
    np.savez_compressed(tmp_path / "untimed.npz", **arrays)
    with pytest.raises(ValueError, match="untimed.npz: the set stores no per-run seconds"):
        generation_seconds(tmp_path / "untimed.npz", pairs=())


def _zernike_map(surface, radius_mm=4.0, n_max=8):
    """ZernikeCoefficients of a surface, fitted to its points through its apex."""
    from skcornea.eye import ZernikeCoefficients
    from skcornea.geometry import sample_surface
    from skcornea.optics import fit_zernike

    pts = sample_surface(surface, radius_mm, n_rings=24, n_per_ring=72)
    pts[:, 2] -= surface(0.0, 0.0)
    fit = fit_zernike(pts, radius_mm, n_max=n_max)
    return ZernikeCoefficients(tuple(1e3 * fit.coefficients_mm), radius_mm)


def test_map_topography_is_read_through_its_central_biconic_fits(toy_estimator):
    """A MapTopography whose Zernike maps are those of known toric conics gives back their
    K1, K2, axis, asphericities and posterior radii (summary_topography), and the estimator
    reads it as it reads the summary values; a zone beyond the maps' trusted zone is refused."""
    from skcornea.eye import Keratometry, MapTopography, SummaryTopography
    from skcornea.geometry import BiconicSurface, biconic_from_keratometry, summary_topography
    from skcornea.tonometry.material import estimate_material

    k = Keratometry(43.0, 45.0, 30.0)
    anterior = biconic_from_keratometry(k, -0.18)
    posterior = BiconicSurface(6.40, 6.20, 30.0, -0.38, -0.38)
    topo = MapTopography(_zernike_map(anterior), _zernike_map(posterior), cct_um=540.0)
    s = summary_topography(topo)
    assert (s.keratometry.k1_d, s.keratometry.k2_d) == pytest.approx((43.0, 45.0), abs=0.01)
    assert s.keratometry.flat_axis_deg == pytest.approx(30.0, abs=0.1)
    assert (s.anterior_q, s.posterior_q) == pytest.approx((-0.18, -0.38), abs=0.02)
    assert s.posterior_radius_mm == pytest.approx(6.40, abs=0.005)
    assert s.posterior_toricity_mm == pytest.approx(0.20, abs=0.005)
    assert s.posterior_flat_axis_deg == pytest.approx(30.0, abs=0.5)
    assert s.cct_um == 540.0 and summary_topography(s) is s
    p = latin_hypercube(1, seed=13)[0]
    seq = CorvisSequence(T_MS, DEFAULT_POSITIONS_MM, _world(p[None])[0], p[3], {}, "")
    exact = SummaryTopography(k, 540.0, posterior_radius_mm=6.40)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ExtrapolationWarning)  # 2 D of cylinder
        a = estimate_material(seq, topo, estimator=toy_estimator)
        b = estimate_material(seq, exact, estimator=toy_estimator)
    assert a["extrapolating"] == b["extrapolating"] == ["cylinder_d"]
    assert a["geometry"]["km_d"] == pytest.approx(b["geometry"]["km_d"], abs=0.01)
    assert a["geometry"]["posterior_ratio"] == pytest.approx(b["geometry"]["posterior_ratio"],
                                                             abs=1e-3)
    assert a["c10_kpa"] == pytest.approx(b["c10_kpa"], rel=1e-3)
    with pytest.raises(ValueError, match="zone_diameter_mm = 7 exceeds the posterior map's"
                       " trusted_diameter_mm = 6"):
        summary_topography(MapTopography(topo.anterior, _zernike_map(posterior, 3.0), 540.0),
                           zone_diameter_mm=7.0)
    with pytest.raises(ValueError, match=r"zone_diameter_mm = 0.0 is outside the allowed range"):
        summary_topography(topo, zone_diameter_mm=0.0)


def test_material_estimate_cli_reads_elevation_maps(tmp_path, capsys):
    """`material estimate --anterior-map --posterior-map --cct`: elevation grids (CSV) of a
    known toric cornea give the estimate of its summary values; incomplete or mixed geometry
    options are refused."""
    from skcornea.cli import main
    from skcornea.eye import ElevationGrid, Keratometry
    from skcornea.geometry import BiconicSurface, biconic_from_keratometry

    x = np.linspace(-4.0, 4.0, 81)
    xx, yy = np.meshgrid(x, x)
    paths = []
    for name, surface in (("a", biconic_from_keratometry(Keratometry(43.2, 44.0, 10.0), -0.18)),
                          ("p", BiconicSurface(6.45, 6.45, 0.0, -0.38, -0.38))):
        paths.append(str(tmp_path / f"{name}.csv"))
        ElevationGrid(x, x, surface(xx, yy)).to_csv(paths[-1])
    seq = str(EXAMPLE_SEQUENCE_FILE)
    assert main(["material", "estimate", seq, "--anterior-map", paths[0], "--posterior-map",
                 paths[1], "--cct", "565"]) == 0
    by_map = json.loads(capsys.readouterr().out)
    assert main(["material", "estimate", seq, "--km", "43.6", "--cylinder", "0.8", "--axis", "10",
                 "--posterior-radius", "6.45", "--cct", "565"]) == 0
    by_values = json.loads(capsys.readouterr().out)
    assert by_map["geometry"]["cylinder_d"] == pytest.approx(0.8, abs=1e-3)
    assert by_map["geometry"]["flat_axis_deg"] == pytest.approx(10.0, abs=0.01)
    assert by_map["geometry"]["km_d"] == pytest.approx(by_values["geometry"]["km_d"], abs=1e-3)
    assert by_map["c10_kpa"] == pytest.approx(by_values["c10_kpa"], rel=1e-4)
    with pytest.raises(ValueError, match="--anterior-map and --posterior-map go together"):
        main(["material", "estimate", seq, "--anterior-map", paths[0], "--cct", "565"])
    with pytest.raises(ValueError, match="not several"):
        main(["material", "estimate", seq, "--anterior-map", paths[0], "--posterior-map",
              paths[1], "--cct", "565", "--km", "43.6"])


def test_committed_six_run_refinement_is_recomputed(tmp_path):
    """validation/airpuff-refinement/: the six 0.35:2 runs against their 0.7:2 and 0.5:2
    counterparts give the committed table, and the rule fixed before the runs (both criteria on
    at least 5 of 6) holds."""
    import io

    v, study = _validation_study("airpuff-refinement", "six_runs.py", "six_runs.json")
    out = study.report(tmp_path / "s.json", stream=io.StringIO())
    assert json.loads((tmp_path / "s.json").read_text()) == json.loads(
        (v / "six_runs.json").read_text())
    assert len(out["rows"]) == 6 and out["n_meeting"] >= 5
    assert all(2.0 < r["order"] < 5.0 for r in out["rows"])


def test_material_estimate_velocity_smoothing(capsys):
    """--velocity-smoothing changes the time of maximum velocity (and so wIOP), not the
    material estimate when the IOP is given; an even frame count is refused."""
    from skcornea.cli import main

    seq = str(EXAMPLE_SEQUENCE_FILE)
    assert main(["material", "estimate", seq]) == 0
    plain = json.loads(capsys.readouterr().out)
    assert main(["material", "estimate", seq, "--velocity-smoothing", "21"]) == 0
    smooth = json.loads(capsys.readouterr().out)
    assert smooth["c10_kpa"] == plain["c10_kpa"] and smooth["iop_source"] == "given"
    assert 0 < abs(smooth["time_max_velocity_ms"] - plain["time_max_velocity_ms"]) < 0.3
    with pytest.raises(ValueError, match="velocity_smoothing_frames = 20"):
        main(["material", "estimate", seq, "--velocity-smoothing", "20"])
