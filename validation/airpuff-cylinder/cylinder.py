"""How much does an anterior cylinder the estimator's training set lacks move its estimates?

R13's material, IOP and CCT, its Km (43.80 D) kept, the anterior cylinder K2 - K1 set to
0, 1, 2, 3 D with the flat meridian horizontal (axis 0 deg: with the rule, as in 47 of the 58
cohort eyes), 3 D with it vertical (90 deg), and R13's own (1.10 D at 170.9 deg); one air puff
each on the 1.0 mm / 2-layer mesh (the fine level of the estimator's first correction), then
an estimator (default the shipped one) on each sequence with the eye's IOP, its geometry input
both Km and the imaged meridian's power (``geometry_of``).  R51 (C10 42.5 kPa, k2 252, 2.7 D
at 29.3 deg, CCT 506 um) repeats the check on a softer, thinner eye, and R63 (C10 94.7 kPa,
k2 736, 1.0 D at 170 deg, CCT 541 um) decided the default geometry input (README).  The
sequence is read along the horizontal meridian, as the Corvis images it.

    python validation/airpuff-cylinder/cylinder.py simulate CACHE R13   # (R51, R63) ~1 min a run
    python validation/airpuff-cylinder/cylinder.py report CACHE [ESTIMATOR]  # -> cylinder.json

The runs are stored in CACHE (one .npz each, written atomically), so a killed study resumes.
"""

from dataclasses import replace
import io
import json
from pathlib import Path
import sys
import time
import warnings

import numpy as np

HERE = Path(__file__).parent
VARIANTS = {"R13": [("cyl 0", 0.0, 0.0), ("cyl 1 @ 0", 1.0, 0.0), ("cyl 2 @ 0", 2.0, 0.0),
                    ("cyl 3 @ 0", 3.0, 0.0), ("cyl 3 @ 90", 3.0, 90.0), ("own", None, None)],
            "R51": [("cyl 0", 0.0, 0.0), ("cyl 2 @ 0", 2.0, 0.0), ("cyl 2 @ 90", 2.0, 90.0),
                    ("own", None, None)],
            "R63": [("cyl 0", 0.0, 0.0), ("cyl 2 @ 0", 2.0, 0.0), ("cyl 2 @ 90", 2.0, 90.0),
                    ("own", None, None)]}
MESH = {"element_size_mm": 1.0, "divisions": 2}


def variant_eye(eye_id, cyl_d, axis_deg):
    from skcornea.cohort_data import load_eye
    from skcornea.eye import Keratometry

    eye = load_eye(eye_id)
    if cyl_d is None:
        return eye
    topo = replace(eye.topography, keratometry=Keratometry.from_km_cylinder(
        eye.topography.keratometry.km_d, cyl_d, axis_deg))
    return replace(eye, topography=topo)


def path_of(cache, eye_id, name):
    return Path(cache) / f"{eye_id}_{name.replace(' ', '_').replace('@', 'at')}.npz"


def simulate(cache, eye_id):
    from skcornea.eyemodel import ModelOptions
    from skcornea.io import atomic_write
    from skcornea.tonometry.airpuff import simulate_airpuff
    from skcornea.tonometry.estimator import DEFAULT_POSITIONS_MM
    from skcornea.tonometry.rom import profile_deformation

    Path(cache).mkdir(parents=True, exist_ok=True)
    mo = ModelOptions(element_size_mm=MESH["element_size_mm"], centre_element_size_mm=None,
                      divisions=MESH["divisions"])
    for name, cyl, axis in VARIANTS[eye_id]:
        path = path_of(cache, eye_id, name)
        if path.exists():
            continue
        t = time.perf_counter()
        r = simulate_airpuff(variant_eye(eye_id, cyl, axis), mo)
        seq = profile_deformation(r.anterior_x_mm, r.anterior_z_mm, DEFAULT_POSITIONS_MM)
        buf = io.BytesIO()
        np.savez(buf, seq=seq, seconds=time.perf_counter() - t,
                 obs=json.dumps(r.observables.to_dict()))
        atomic_write(path, buf.getvalue(), "wb")
        print(f"{name}: {time.perf_counter() - t:.0f} s", file=sys.stderr, flush=True)


def report(cache, estimator=None, out_path=None):
    """Estimates of every stored run, both geometry inputs; writes ``out_path`` (default
    ``cylinder.json`` here) and prints the table."""
    from skcornea.tonometry.airpuff import AirPuffOptions
    from skcornea.tonometry.estimator import estimate_from_deformation, geometry_of, load_estimator

    est = load_estimator(estimator)
    times = 1e3 * AirPuffOptions().times_s
    rules = {name: (lambda topo, name=name: geometry_of(topo, name))
             for name in ("mean", "imaged_meridian")}
    rows = []
    for eye_id, variants in VARIANTS.items():
        base = None
        for name, cyl, axis in variants:
            path = path_of(cache, eye_id, name)
            if not path.exists():
                print(f"{eye_id} {name}: not simulated yet", file=sys.stderr)
                continue
            with np.load(path) as z:
                seq, obs, secs = z["seq"], json.loads(str(z["obs"])), float(z["seconds"])
            eye = variant_eye(eye_id, cyl, axis)
            k = eye.topography.keratometry
            row = {"eye": eye_id, "variant": name, "cylinder_d": round(k.k2_d - k.k1_d, 3),
                   "flat_axis_deg": k.flat_axis_deg, "seconds": round(secs, 1),
                   "deformation_amplitude_mm": round(obs["deformation_amplitude_mm"], 4),
                   "time_max_velocity_ms": round(obs["time_max_velocity_ms"], 3),
                   "truth": {"c10_kpa": eye.material.c10_kpa, "k1_kpa": eye.material.k1_kpa,
                             "k2": eye.material.k2, "iop_mmhg": eye.iop.value_mmhg}}
            if base is None:
                base = (seq, row)
            row["sequence_change_vs_cyl0"] = round(float(np.linalg.norm(seq - base[0])
                                                         / np.linalg.norm(base[0])), 5)
            for rule, geometry in rules.items():
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    g = geometry(eye.topography)
                    e = estimate_from_deformation(seq, times, *g, iop_mmhg=eye.iop.value_mmhg,
                                                  estimator=est)
                r = {"geometry": [round(v, 4) for v in g]}
                r |= {n: round(e[n], 2) for n in ("c10_kpa", "k1_kpa", "k2")}
                r |= {n + "_std": round(e[n + "_std"], 2) for n in ("c10_kpa", "k1_kpa", "k2")}
                b = base[1].get(rule, r)
                r |= {f"{n}_change_percent": round(100 * (r[n] / b[n] - 1), 2)
                      for n in ("c10_kpa", "k1_kpa", "k2")}
                row[rule] = r
            rows.append(row)
    out = {"mesh": MESH, "estimator": str(estimator or "shipped"), "estimator_fine_mesh":
           (est.info.get("multi_fidelity") or {}).get("fine_mesh"), "rows": rows}
    Path(out_path or HERE / "cylinder.json").write_text(json.dumps(out, indent=2) + "\n")
    print("eye  variant     cyl   axis   seq.chg   | Km: C10 (chg %)  k2 (chg %)"
          "        | imaged meridian: C10 (chg %)  k2 (chg %)")
    for r in rows:
        m, i = r["mean"], r["imaged_meridian"]
        print(f"{r['eye']}  {r['variant']:10s} {r['cylinder_d']:4.2f} {r['flat_axis_deg']:6.1f}"
              f"  {100 * r['sequence_change_vs_cyl0']:5.2f} %  |"
              f" {m['c10_kpa']:6.2f} ({m['c10_kpa_change_percent']:+6.2f})"
              f" {m['k2']:6.1f} ({m['k2_change_percent']:+6.2f})  |"
              f" {i['c10_kpa']:6.2f} ({i['c10_kpa_change_percent']:+6.2f})"
              f" {i['k2']:6.1f} ({i['k2_change_percent']:+6.2f})")
    return out


if __name__ == "__main__":
    {"simulate": simulate, "report": report}[sys.argv[1]](*sys.argv[2:])
