"""One mesh level finer than the shipped estimator's: six test designs on 0.35:2.

The first 3 runs of the seed-5 and seed-7 test designs (``skcornea tonometry simulate-set --n 20
--seed 5 --element-size 0.35 --divisions 2 --chunk 3``, likewise seed 7; compact form here,
``test05_s*_h035.npz``), with the same designs on 0.7:2 and 0.5:2 (the package's
``FINER_TEST_SET_FILES`` and ``FINEST_TEST_SET_FILES``).  Per run: the sequence change 0.5:2 ->
0.35:2, the observed in-plane order from the three levels, the distance of 0.5:2 to the
Richardson-extrapolated sequence, and the shipped estimator's C10 from the 0.5:2 and the 0.35:2
sequence.  The rule fixed before the runs (``validation/tonometry-decisions/session8.md``): the
estimator's mesh counts as converged enough iff the distance is below 0.57 % (the ROM's median
held-out error) and the C10 change below 2.71 % (its C10 MAPE) on at least 5 of the 6.

    python validation/airpuff-refinement/six_runs.py [OUT.json]

The ``bench_*.json`` files are ``skcornea bench airpuff`` results on R13 and R51 (in-plane
1.0:2 -> 0.35:2, layers 0.5:2 -> 0.5:3, one and two steps per frame on 0.5:2), with the shipped
estimator's estimates (``docs/tonometry.rst``, "Cost of one air puff and the refinement check").
"""

import json
from pathlib import Path
import sys
import warnings

import numpy as np

HERE = Path(__file__).parent
ROM_THRESHOLD = 0.0057
C10_THRESHOLD_PERCENT = 2.71
SIZES_MM = (0.7, 0.5, 0.35)


def report(out_json=None, stream=sys.stdout):
    from skcornea.refinement import observed_order
    from skcornea.tonometry import material
    from skcornea.tonometry.estimator import estimate_from_deformation, load_estimator
    from skcornea.tonometry.simset import load_compact_set
    from skcornea.tonometry.wiop import ExtrapolationWarning

    est = load_estimator()
    rows = []
    for seed, f07, f05 in ((5, material.FINER_TEST_SET_FILES[0], material.FINEST_TEST_SET_FILES[0]),
                           (7, material.FINER_TEST_SET_FILES[1], material.FINEST_TEST_SET_FILES[1])):
        sets = [load_compact_set(f) for f in (f07, f05, HERE / f"test05_s{seed}_h035.npz")]
        for j, index in enumerate(sets[2].indices):
            k = [int(np.flatnonzero(c.indices == index)[0]) for c in sets[:2]] + [j]
            p = sets[2].parameters[j]
            assert all(np.array_equal(c.parameters[i], p) for c, i in zip(sets, k))
            s1, s2, s3 = (np.asarray(c.deformation_mm[i], dtype=float).ravel()
                          for c, i in zip(sets, k))
            d12, d23 = np.linalg.norm(s1 - s2), np.linalg.norm(s2 - s3)
            order = observed_order(SIZES_MM, (d12 + d23, d23, 0.0))
            h2, h3 = SIZES_MM[1:]
            limit = s3 + (s3 - s2) * h3**order / (h2**order - h3**order)
            c10 = []
            for c, i in zip(sets[1:], k[1:]):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", ExtrapolationWarning)
                    r = estimate_from_deformation(c.deformation_mm[i], c.times_ms, p[4], p[5],
                                                  p[6], iop_mmhg=p[3], estimator=est)
                c10.append(round(float(r["c10_kpa"]), 2))
            row = {"seed": seed, "run": int(index) + 1, "c10_kpa": round(float(p[0]), 1),
                   "k2": round(float(p[2])), "iop_mmhg": round(float(p[3]), 1),
                   "cct_um": round(float(p[5])),
                   "sequence_change_percent": round(100 * d23 / np.linalg.norm(s3), 3),
                   "order": round(float(order), 2),
                   "cosine": round(float((s1 - s2) @ (s2 - s3) / d12 / d23), 2),
                   "distance_05_to_limit_percent": round(
                       100 * float(np.linalg.norm(s2 - limit) / np.linalg.norm(limit)), 3),
                   "c10_estimate_05_035_kpa": c10,
                   "c10_change_percent": round(100 * (c10[1] / c10[0] - 1), 2)}
            row["meets"] = bool(row["distance_05_to_limit_percent"] < 100 * ROM_THRESHOLD
                                and abs(row["c10_change_percent"]) < C10_THRESHOLD_PERCENT)
            rows.append(row)
            print(f"seed {seed} run {row['run']}: sequence 0.5->0.35"
                  f" {row['sequence_change_percent']:.2f} %, order {row['order']:.2f},"
                  f" 0.5:2 to the limit {row['distance_05_to_limit_percent']:.2f} %, C10"
                  f" {c10[0]:.2f} -> {c10[1]:.2f} ({row['c10_change_percent']:+.2f} %)"
                  f" {'meets' if row['meets'] else 'FAILS'}", file=stream)
    out = {"rows": rows, "n_meeting": sum(r["meets"] for r in rows),
           "c10_change_mean_percent": round(float(np.mean(
               [r["c10_change_percent"] for r in rows])), 2)}
    print(f"{out['n_meeting']} of {len(rows)} meet both criteria; mean C10 change"
          f" {out['c10_change_mean_percent']:+.2f} %", file=stream)
    if out_json:
        Path(out_json).write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    report(sys.argv[1] if len(sys.argv) > 1 else None)
