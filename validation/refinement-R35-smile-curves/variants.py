"""One change at a time on SMILE R35 at h = 1.0 mm, 3 layers (``variants_h1.csv``).

Run from the repository root: ``python validation/refinement-R35-smile-curves/variants.py``.
The committed CSV was made on 2026-12-13 with the code of that day *before* the SMILE curve
refinement became the default, so ``base`` here sets ``curve_element_size_mm=None`` to get the
same mesh; ``base`` .. ``cen035`` ran before the contact hysteresis band and the collapsed-node
change of the mesher, ``ring025`` and ``ring025c035`` after the band.  A rerun with today's code
gives slightly different absolute values; the point is the differences to ``base``.
"""
import csv
import sys
import time
from dataclasses import replace

from skcornea.eyemodel import ModelOptions
from skcornea.simulate import simulate_eye

BASE = ModelOptions(curve_element_size_mm=None)
VARIANTS = {
    "base": {},
    "cap3": {"flap_divisions": 3},
    "lens2": {"lens_divisions": 2},
    "div5": {"divisions": 5},
    "cen035": {"centre_element_size_mm": 0.35},
    "ring025": {"curve_element_size_mm": 0.25},
    "ring025c035": {"curve_element_size_mm": 0.25, "centre_element_size_mm": 0.35},
}

if __name__ == "__main__":
    out = csv.writer(sys.stdout)
    out.writerow(["variant", "km_post_d", "elements", "wall_s"])
    for name, change in VARIANTS.items():
        t0 = time.perf_counter()
        s = simulate_eye("R35", options=replace(BASE, **change), pictures=False)
        out.writerow([name, round(s["steps"][-1]["keratometry"]["km_d"], 5),
                      s["mesh"]["elements"], round(time.perf_counter() - t0)])
