"""Every tutorial of the documentation (``docs/tutorials/plot_*.py``) runs, on a coarse mesh.

The scripts are the pages of the docs' tutorial gallery (sphinx-gallery executes them when the
site is built; ``tests/test_docs.py`` builds it without executing them).  Here each one is run
with :func:`runpy.run_path` in a temporary folder, with

- ``SKCORNEA_TUTORIAL_ELEMENT_SIZE_MM``: the in-plane element size the scripts read
  (default here :data:`COARSE_MM`; set it in the environment to run the tests on another mesh),
- ``SKCORNEA_TUTORIAL_OUT``: the temporary folder, where they write their result folders,

and the test checks what it printed and produced against physical ranges (the script's
module-level variables are the results it computed).  LASIK and SMILE solve contact and take
minutes: they are marked slow (``pytest -m slow tests/test_tutorials.py``).  Each test prints
its wall time (``pytest -s``).

LASIK (R62) does not converge on 1.5 mm elements (the contact active set does not settle);
its test uses :data:`LASIK_MM` (1.4 mm: it converges there).
"""

import os
import runpy
import time
from pathlib import Path

import numpy as np
import pytest

TUTORIALS = Path(__file__).resolve().parents[1] / "docs" / "tutorials"
COARSE_MM = float(os.environ.get("SKCORNEA_TUTORIAL_ELEMENT_SIZE_MM", "1.5"))
"""Element size of the tutorial runs [mm] (the coarsest mesh on which PRK and SMILE run)."""
LASIK_MM = min(COARSE_MM, 1.4)
"""LASIK's element size [mm]: 1.5 mm fails (the flap's contact active set does not settle)."""

TESTED = {
    "plot_01_reference_geometry.py",
    "plot_02_prk.py",
    "plot_03_lasik.py",
    "plot_04_smile.py",
    "plot_05_keratometry_alpins.py",
    "plot_06_cohort_report.py",
    "plot_07_gap_diagnosis.py",
    "plot_08_material_estimate.py",
}

if not TUTORIALS.is_dir():  # pragma: no cover - an install without the docs/ tree
    pytest.skip(f"no tutorials at {TUTORIALS}", allow_module_level=True)


def _pyvista():
    try:
        import pyvista  # noqa: F401
    except ImportError:
        return False
    return True


def run_tutorial(name, tmp_path, monkeypatch, capsys, element_size_mm=COARSE_MM):
    """Run one tutorial script; returns (its globals, what it printed, figures shown)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = []
    monkeypatch.setattr(plt, "show", lambda *a, **k: shown.append(len(plt.get_fignums())))
    monkeypatch.setenv("SKCORNEA_TUTORIAL_ELEMENT_SIZE_MM", str(element_size_mm))
    monkeypatch.setenv("SKCORNEA_TUTORIAL_OUT", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    t0 = time.perf_counter()
    try:
        g = runpy.run_path(str(TUTORIALS / name), run_name="__main__")
    finally:
        plt.close("all")
        out = capsys.readouterr().out
    seconds = time.perf_counter() - t0
    with capsys.disabled():
        print(f"\n[{name}: {seconds:.1f} s on {element_size_mm} mm elements]")
    return g, out, shown


def test_every_tutorial_has_a_test():
    scripts = {p.name for p in TUTORIALS.glob("plot_*.py")}
    assert scripts == TESTED, f"untested: {sorted(scripts - TESTED)}, gone: {sorted(TESTED - scripts)}"
    for name in scripts:  # each links to the docs (API or theory pages) and reads the mesh size
        text = (TUTORIALS / name).read_text(encoding="utf-8")
        assert text.startswith('"""') and (":func:" in text or ":mod:" in text), name
        if any(f"{f}(" in text for f in ("simulate_eye", "build_eye_model", "run_cohort")):
            assert "SKCORNEA_TUTORIAL_ELEMENT_SIZE_MM" in text, name


def test_reference_geometry(tmp_path, monkeypatch, capsys):
    g, out, shown = run_tutorial("plot_01_reference_geometry.py", tmp_path, monkeypatch, capsys)
    km = g["eye"].topography.keratometry.km_d
    # the mesh reads the Pentacam; the pressurised reference reads it again
    assert abs(g["k_mesh"].km_d - km) < 0.01
    assert abs(g["k_pre"].km_d - km) < 0.01
    assert g["ref"].max_distance_mm < 1e-5
    # the IOP changes the curvature: the reference and the naive model (the measured shape
    # pressurised again) read another Km, by more than the 0.01 D tolerance but well below 1 D
    assert 0.01 < abs(g["k_pre"].km_d - g["k_ref"].km_d) < 1.0
    assert 0.01 < abs(g["k_naive"].km_d - km) < 1.0
    # displacements under IOP: tens of micrometres, not millimetres; quadratic convergence
    umax = 1e3 * np.linalg.norm(g["u"], axis=1).max()
    assert 5.0 < umax < 300.0
    dist = [it.max_distance_mm for it in g["ref"].history]
    assert dist[0] > 1e-3 and len(dist) <= 8 and dist[-1] < 1e-2 * dist[-2]
    assert "reference recovered in" in out and "Pentacam" in out
    assert shown == [1]


def _check_surgery(g, out, shown, min_flattening_d, max_flattening_d, contact):
    s = g["summary"]
    out_dir = g["out"]
    assert s["status"] == "complete"
    for f in s["files"]:
        assert (out_dir / f).is_file(), f
    assert sum(f.endswith(".vtu") for f in s["files"]) == len(s["steps"])
    pre = s["steps"][0]["keratometry"]["km_d"]
    post = s["steps"][-1]["keratometry"]["km_d"]
    assert abs(pre - s["keratometry_measured_preop"]["km_d"]) < 0.01
    assert min_flattening_d < pre - post < max_flattening_d
    rsb = s["rsb"]
    for tag in ("preop", "postop"):
        mean_kpa = 1e3 * rsb[tag]["max_principal_stress_mpa"]["mean"]
        assert 1.0 < mean_kpa < 200.0, (tag, mean_kpa)
    assert 0.0 < rsb["stress_increase_percent"] < 200.0
    if contact:
        for step in s["steps"][1:]:
            assert step["max_penetration_um"] <= 0.1
    assert "simulated change of Km" in out or "change of Km" in out
    if _pyvista():
        pngs = [f for f in s["files"] if f.endswith("_stress.png")]
        assert len(pngs) == len(s["steps"])
        assert all((out_dir / f).stat().st_size > 10_000 for f in pngs)
        assert shown and shown[0] == 1
    return pre, post


def test_prk(tmp_path, monkeypatch, capsys):
    g, out, shown = run_tutorial("plot_02_prk.py", tmp_path, monkeypatch, capsys)
    # a -4.5 D myopic correction: the cornea flattens by a few dioptres
    _check_surgery(g, out, shown, 1.5, 6.0, contact=False)
    assert g["on_disk"]["eye"] == "R13"


@pytest.mark.slow
def test_lasik(tmp_path, monkeypatch, capsys):
    g, out, shown = run_tutorial("plot_03_lasik.py", tmp_path, monkeypatch, capsys, LASIK_MM)
    _check_surgery(g, out, shown, 1.0, 6.0, contact=True)
    assert [st["name"] for st in g["summary"]["steps"]][0] == "pressurize"
    assert len(g["summary"]["steps"]) == 3


@pytest.mark.slow
def test_smile(tmp_path, monkeypatch, capsys):
    g, out, shown = run_tutorial("plot_04_smile.py", tmp_path, monkeypatch, capsys)
    _check_surgery(g, out, shown, 0.5, 6.0, contact=True)
    assert "clinical" in out


def test_keratometry_and_alpins(tmp_path, monkeypatch, capsys):
    g, out, shown = run_tutorial("plot_05_keratometry_alpins.py", tmp_path, monkeypatch, capsys)
    exact = g["fit_biconic"](g["pts"])
    assert abs(exact.km_d - 0.5 * (g["exact_k1"] + g["exact_k2"])) < 1e-6
    # the fitted axis is the flat meridian projected on the x-y plane: 1 deg of tilt moves it
    # by a few thousandths of a degree from the biconic's own 20 deg
    assert abs(exact.flat_axis_deg - g["axis"]) < 0.01
    noisy = g["fit_noisy"]
    assert abs(noisy.km_d - exact.km_d) < 0.5 and noisy.rms_residual_um == pytest.approx(0.5, rel=0.2)
    res = g["res"]
    # R04 (PRK) and R51 (LASIK): most of the planned cylinder is corrected, on axis
    for i in (0, 1):
        assert 0.5 < res.ci[i] < 1.5
        assert res.dv_d[i] < res.tia_d[i]
        assert abs(res.ae_deg[i]) < 15.0
    assert out.count("|TIA|") == 3
    assert shown == [1]


def test_cohort_report(tmp_path, monkeypatch, capsys):
    g, out, shown = run_tutorial("plot_06_cohort_report.py", tmp_path, monkeypatch, capsys)
    run_dir = tmp_path / "cohort"
    assert g["run"].failed == () and set(g["run"].computed) == {"R01", "R04"}
    for name in ("eyes.csv", "steps.csv", "run.json", "report.md", "report.json"):
        assert (run_dir / name).is_file(), name
    for f in g["FIGURES"].values():
        assert (run_dir / "figures" / f).stat().st_size > 5_000, f
    rows = g["read_table"](run_dir, "eyes")
    for row in rows:
        assert row["status"] == "complete"
        assert abs(row["err_pre_sim_D"]) < 0.01
        assert row["km_post_sim_D"] < row["km_pre_sim_D"] - 0.5
        assert abs(row["err_post_sim_D"]) < 3.0
    text = g["text"]
    assert "**all pass**" in text and "## Alpins vector analysis" in text
    assert "Post-operative keratometry" in out
    assert shown == [1]


def test_gap_diagnosis(tmp_path, monkeypatch, capsys):
    g, out, shown = run_tutorial("plot_07_gap_diagnosis.py", tmp_path, monkeypatch, capsys)
    data, truth = g["data"], g["truth"]
    # the synthetic outcome is the simulation plus the hidden effect plus noise: the hidden
    # efficacy (delivered change larger than simulated, on myopic corrections) makes the
    # simulation too steep, more so above 4 D
    assert data.n == 40 and np.all(truth <= data.km_post_sim + 1e-12)
    assert np.std(data.km_post_meas - truth) < 0.3
    strata = {(s["factor"], s["level"]): s for s in g["w"]["strata"]["km_D"]}
    assert strata[("all", "all")]["mean"] > 0
    assert strata[("correction", ">= 4 D")]["mean"] > strata[("correction", "< 4 D")]["mean"]
    ranked = g["ranked"]
    # found blind, and the held-out error shrinks; the baselines are reported beside it
    assert ranked["ranking"][0]["effect"] == "treatment_efficacy"
    assert ranked["verdict"] == "treatment_efficacy"
    ms = ranked["models"]
    assert ms["selected"]["rmse"] < ms["simulation"]["rmse"]
    assert {"nomogram", "bias"} <= set(ms)
    # the benchmark: every scenario scored, the null one with few false positives
    rows = {r["scenario"]: r for r in g["bench"]["rows"]}
    assert set(rows) == {s.name for s in g["SCENARIOS"]}
    assert rows["treatment_efficacy"]["detection_rate"] >= 0.5
    assert rows["null"]["false_positive_rate"] <= 0.3
    # diagnose_data is what `skcornea gap diagnose` reports: all three schemes
    assert set(g["res"]["cv"]) == {"patient", "procedure", "magnitude"}
    assert "verdict: treatment_efficacy" in out and "synthetic twin benchmark" in out
    assert shown == [1]


def test_material_estimate(tmp_path, monkeypatch, capsys):
    g, out, shown = run_tutorial("plot_08_material_estimate.py", tmp_path, monkeypatch, capsys)
    r, truth = g["result"], g["truth"]
    # the shipped estimator on the shipped synthetic sequence: inside the ranges, with a spread
    for name, (lo, hi) in (("c10_kpa", (10, 120)), ("k1_kpa", (90, 130)), ("k2", (200, 1000))):
        assert lo <= r[name] <= hi and r[name + "_std"] > 0
    assert r["iop_source"] == "given" and r["iop_mmhg"] == truth["iop_mmhg"]
    assert r["extrapolating"] == []
    # C10 drives the deformation: recovered within the benchmark's spread (not exactly)
    assert abs(r["c10_kpa"] - truth["c10_kpa"]) / truth["c10_kpa"] < 0.3
    assert g["thin"]["extrapolating"] == ["cct_um"]
    assert g["no_iop"]["iop_source"] == "wIOP, Eq. (1)"
    assert "extrapolating" in out and shown == [1]
