"""The refinement-study arithmetic against manufactured sequences with a known order."""

import math

import numpy as np
import pytest

from skcornea.refinement import MeshLevel, observed_order, parse_levels, richardson


@pytest.mark.parametrize("p", [1.0, 2.2, 3.0])
@pytest.mark.parametrize("sizes", [(1.5, 1.0, 0.75), (1.2, 0.6, 0.3)])
def test_order_and_limit_of_a_manufactured_sequence(p, sizes):
    k_inf, c = 41.0573, -0.37
    values = [k_inf + c * h**p for h in sizes]
    q = observed_order(sizes, values)
    ext = richardson(sizes, values, q)
    print(f"sizes {sizes}, p = {p}: observed {q:.10f}, limit error {ext - k_inf:.2e} D")
    assert q == pytest.approx(p, abs=1e-8)
    assert ext == pytest.approx(k_inf, abs=1e-9)


def test_non_monotone_convergence_has_no_order():
    assert math.isnan(observed_order((1.5, 1.0, 0.75), (40.0, 40.1, 40.05)))
    assert math.isnan(observed_order((1.5, 1.0, 0.75), (40.0, 40.0, 40.05)))


def test_bad_input():
    with pytest.raises(ValueError, match="strictly decreasing"):
        observed_order((1.0, 1.5, 0.75), (1, 2, 3))
    with pytest.raises(ValueError, match="element_size_mm = 0.01"):
        MeshLevel(0.01, 3)
    with pytest.raises(ValueError, match="divisions = 2.5"):
        MeshLevel(1.0, 2.5)
    with pytest.raises(ValueError, match="'h:divisions'"):
        parse_levels("1.0,0.5:3")
    assert parse_levels("1.5:2,1:3") == (MeshLevel(1.5, 2), MeshLevel(1.0, 3))
    lv = MeshLevel(1.0, 3).options()
    assert (lv.element_size_mm, lv.centre_element_size_mm, lv.divisions) == (1.0, 0.5, 3)
    assert np.isclose(lv.centre_diameter_mm, 9.5)
    # the grading of the base options scales with h
    from skcornea.eyemodel import ModelOptions
    base = ModelOptions(element_size_mm=1.0, centre_element_size_mm=0.5,
                        curve_element_size_mm=0.25, curve_band_mm=0.4)
    lv = MeshLevel(1.5, 2).options(base)
    assert (lv.element_size_mm, lv.centre_element_size_mm, lv.curve_element_size_mm,
            lv.curve_band_mm, lv.divisions) == (1.5, 0.75, 0.375, pytest.approx(0.6), 2)
    assert ModelOptions(centre_element_size_mm=None).with_element_size(2.0) \
        .centre_element_size_mm is None
    with pytest.raises(ValueError, match="element_size_mm"):
        base.with_element_size(0.0)


def test_cli_refinement_and_eyes_plumbing(monkeypatch, tmp_path, capsys):
    """The bench commands call the study and the simulator and print their JSON (the
    simulator is replaced by a manufactured Km sequence of order 2 here)."""
    import json

    import skcornea.simulate
    from skcornea.cli import main

    def fake(eye, out_dir=None, options=None, element_size_mm=None, pictures=True, **kw):
        h = element_size_mm or (options.element_size_mm if options is not None else 1.0)
        km = 40.0 + 0.1 * h**2
        return {"eye": eye, "procedure": "PRK", "mesh": {"elements": int(1000 / h**2), "nodes": 1},
                "wall_s": 1.0, "rsb": {"stress_increase_percent": 5.0},
                "steps": [{"name": "pressurize", "seconds": 0.5, "newton_iterations": 3,
                           "keratometry": {"km_d": 43.0, "cylinder_d": 0.0}},
                          {"name": "remove", "seconds": 0.5, "newton_iterations": 2,
                           "keratometry": {"km_d": km, "cylinder_d": 0.0}}]}

    monkeypatch.setattr(skcornea.simulate, "simulate_eye", fake)
    assert main(["-q", "bench", "refinement", "--eyes", "R13", "--out", str(tmp_path)]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["km_post_observed_order"] == pytest.approx(2.0, abs=1e-8)
    assert r["km_post_extrapolated_d"] == pytest.approx(40.0, abs=1e-10)
    assert (tmp_path / "R13" / "level_1_3.json").is_file()
    # resumed from the per-level files: the same result without simulating
    monkeypatch.setattr(skcornea.simulate, "simulate_eye", None)
    assert main(["-q", "bench", "refinement", "--eyes", "R13", "--out", str(tmp_path)]) == 0
    assert json.loads(capsys.readouterr().out)["km_post_extrapolated_d"] == pytest.approx(40.0)
    monkeypatch.setattr(skcornea.simulate, "simulate_eye", fake)
    assert main(["-q", "bench", "eyes", "--eyes", "R13,R62"]) == 0
    e = json.loads(capsys.readouterr().out)
    assert [x["eye"] for x in e["eyes"]] == ["R13", "R62"] and e["total_s"] == 2.0
