"""The eye model, post-processing, output files and the command line, end to end."""

import json

import meshio
import numpy as np
import pytest
from skfem import MeshTet, MeshTet2

from skcornea import mechanics
from skcornea.cli import main
from skcornea.cohort_data import load_eye
from skcornea.eyemodel import LimbusCondition, ModelOptions, build_eye_model
from skcornea.forms.constraints import build_constraints
from skcornea.forms.hgo import HGOParameters
from skcornea.forms.volumetric import Volumetric
from skcornea.io import write_vtu
from skcornea.model import Model


@pytest.fixture(scope="module")
def r13():
    return build_eye_model(load_eye("R13"), ModelOptions(element_size_mm=1.0, divisions=2))


def test_eye_model_constraints_and_fibres(r13):
    X = r13.mesh.doflocs
    cons = r13.model.constraints
    c = np.asarray(r13.sphere.center_mm)
    # limbus nodes slide along the radius of the best-fit sphere
    for n in r13.limbus_nodes[:50]:
        e = cons.coef[3 * n:3 * n + 3]
        r = X[:, n] - c
        assert np.allclose(e, r / np.linalg.norm(r), atol=1e-12)
    fib = r13.model.fibres
    pts = r13.model.qv.points
    a = fib.directions
    assert np.allclose(np.linalg.norm(a, axis=-1), 1.0)
    # tangent to the anterior surface at the same (x, y)
    nrm = np.asarray(r13.surfaces.anterior.normal(pts[..., 0].ravel(), pts[..., 1].ravel()))
    dots = np.einsum("fni,ni->fn", a.reshape(3, -1, 3), nrm.reshape(-1, 3))
    assert np.abs(dots).max() < 1e-12
    r = np.hypot(pts[..., 0], pts[..., 1])
    w = fib.weights[2]
    assert np.all(w[r < r13.surfaces.limbus_radius_mm - 1.0] == 0.0)
    assert w.max() > 0.9


def test_model_options_validation():
    with pytest.raises(ValueError, match="element_size_mm"):
        ModelOptions(element_size_mm=0.0)
    with pytest.raises(ValueError, match="divisions"):
        ModelOptions(divisions=0)
    with pytest.raises(ValueError):
        ModelOptions(limbus="glued")
    assert ModelOptions(limbus="fixed").limbus is LimbusCondition.FIXED


def test_simk_of_the_meshed_surface_matches_the_measurement(r13):
    k = mechanics.simulated_keratometry(r13.mesh)
    m = r13.eye.topography.keratometry
    print(f"\nSimK of the meshed anterior surface: Km {k.km_d:.4f} D (measured {m.km_d:.4f}),"
          f" cyl {k.cylinder_d:.4f} (measured {m.cylinder_d:.4f}), axis {k.axis_deg:.2f}")
    assert abs(k.km_d - m.km_d) < 0.01
    assert abs(k.cylinder_d - m.cylinder_d) < 0.01


def test_cauchy_stress_and_log_strain_of_homogeneous_stretch():
    m = MeshTet2.from_mesh(MeshTet())
    X = m.doflocs
    lam = np.array([1.1, 0.95, 1.02])
    u = ((np.diag(lam) - np.eye(3)) @ X).T.ravel()
    cons = build_constraints(X.shape[1], fixed_dofs=np.arange(3 * X.shape[1]), fixed_values=u)
    mat = HGOParameters(0.05, 0.0, 1.0, Volumetric.from_bulk_modulus("abaqus", 1.0))
    model = Model(m, mat, cons)
    J = lam.prod()
    # closed form for the decoupled neo-Hookean: sigma_i = 2 c10 / J (lbar_i^2 - I1bar / 3) + U'
    lb = J ** (-1.0 / 3.0) * lam
    s = 2 * 0.05 / J * (lb**2 - (lb**2).sum() / 3) + 0.5 * 1.0 * (J - 1 / J)
    sig = mechanics.cauchy_stress(model, u)
    assert np.allclose(sig, np.diag(s), atol=1e-12)
    eps = mechanics.log_strain(model, u)
    assert np.allclose(eps, np.diag(np.log(lam)), atol=1e-12)
    f = mechanics.element_fields(model, u)
    assert np.allclose(f["max_principal_stress_mpa"], s.max())


def test_write_vtu_round_trip(tmp_path, r13):
    u = np.random.default_rng(0).standard_normal(3 * r13.mesh.doflocs.shape[1])
    cells = {"region": np.arange(r13.mesh.t.shape[1], dtype=float)}
    write_vtu(tmp_path / "m.vtu", r13.mesh, displacement=u, cell_data=cells)
    back = meshio.read(tmp_path / "m.vtu")
    assert back.cells[0].type == "tetra10"
    assert back.points.shape == (r13.mesh.doflocs.shape[1], 3)
    assert np.allclose(back.point_data["displacement_mm"], u.reshape(-1, 3))
    assert np.allclose(back.cell_data["region"][0], cells["region"])


def test_cli_simulate_prk_writes_summary_and_round_trips_simk(tmp_path, capsys):
    out = tmp_path / "R13"
    assert main(["-q", "simulate", "--eye", "R13", "--out", str(out), "--element-size", "1.0"]) == 0
    printed = json.loads(capsys.readouterr().out)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["eye"] == printed["eye"] == "R13"
    assert summary["procedure"] == "PRK" and summary["status"] == "complete"
    for f in summary["files"]:
        assert (out / f).exists()
    pngs = [f for f in summary["files"] if f.endswith(".png")]
    # stress and strain of each of the two steps
    assert sorted(f.rsplit("_", 1)[1] for f in pngs) == ["strain.png"] * 2 + ["stress.png"] * 2
    assert all((out / f).stat().st_size > 10_000 for f in pngs)
    pre, post = summary["steps"]
    # the pressurised reference reproduces the measured (meshed) surface's SimK
    d = abs(pre["keratometry"]["km_d"] - summary["keratometry_model_as_meshed"]["km_d"])
    print(f"\nre-pressurised SimK - SimK of the measured mesh: {d:.2e} D;"
          f" reference round trip max distance {pre['reference_max_distance_um']:.2e} um;"
          f" PRK: Km {pre['keratometry']['km_d']:.3f} -> {post['keratometry']['km_d']:.3f} D,"
          f" RSB stress +{summary['rsb']['stress_increase_percent']:.1f} %")
    assert d < 0.005
    assert pre["reference_max_distance_um"] < 0.01
    # myopic PRK flattens the cornea and loads the thinner bed more
    assert post["keratometry"]["km_d"] < pre["keratometry"]["km_d"] - 1.0
    assert summary["rsb"]["stress_increase_percent"] > 0


def test_cli_bench_dome15_prints_figures(capsys):
    assert main(["-q", "bench", "dome15"]) == 0
    r = json.loads(capsys.readouterr().out)
    print(f"\ndome15: apex uz {r['apex_uz_mm']:.6f} mm, {r['newton_iterations']} Newton iterations,"
          f" {r['wall_s']:.1f} s wall ({r['wall_over_peer']:.2f} of the peer's),"
          f" iteration / factorisation {r['iteration_over_factorization']:.2f}")
    assert r["elements"] == 14560 and r["nodes"] == 26118
    assert r["final_relative_residual"] <= 1e-10
    assert r["apex_uz_mm"] > 0
    for key in ("constitutive", "element_matrices", "scatter", "factorization", "solve"):
        assert r["time_split_s"][key] >= 0


def test_step_lines_report_contact_only_for_contact_steps():
    from skcornea.simulate import step_lines

    k = {"km_d": 43.5, "cylinder_d": 0.8, "flat_axis_deg": 10.0}
    summary = {"steps": [
        {"name": "pressurize", "keratometry": k, "newton_iterations": 5, "seconds": 2.0},
        {"name": "cut", "keratometry": dict(k, km_d=40.7), "newton_iterations": 9,
         "seconds": 3.0, "max_penetration_um": 0.02, "contact_pressure_max_mpa": 0.0223}]}
    first, second = step_lines(summary, axis=True)
    assert "Km 43.500 D" in first and "at 10.0 deg" in first and "penetration" not in first
    assert "penetration 0.020 um" in second and "22.30 kPa" in second


def test_cli_simulate_prints_progress_on_stderr_and_only_json_on_stdout(capsys):
    """``skcornea simulate``: one progress line per step on stderr, the summary as the whole
    of stdout (machine-readable)."""
    import json

    from skcornea.cli import main

    assert main(["simulate", "--eye", "R13", "--element-size", "1.5"]) == 0
    out, err = capsys.readouterr()
    summary = json.loads(out)
    assert summary["eye"] == "R13" and summary["status"] == "complete"
    lines = [ln for ln in err.splitlines() if ln.startswith("[R13]")]
    assert len(lines) == 1 + len(summary["steps"])
    assert f"Km {summary['steps'][-1]['keratometry']['km_d']:.3f} D" in lines[-1]
