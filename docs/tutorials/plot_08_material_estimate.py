"""
Material parameters from a Corvis ST sequence
=============================================

The Corvis ST films the cornea while an air puff pushes it in.  The paper estimates the stromal
HGO parameters (C10, k1, k2) from that film with a network trained on simulated air puffs;
:mod:`skcornea.tonometry` rebuilds that chain on its own structural air-puff model
(:func:`skcornea.tonometry.airpuff.simulate_airpuff`): a simulation set, a reduced-order
model, and an ensemble of small networks whose weights ship with the package
(:func:`skcornea.tonometry.estimator.load_estimator`).  The user guide is :doc:`/tonometry`.

This tutorial reads the synthetic example sequence that ships with the package (a simulated
eye with known parameters, in the documented JSON format of
:mod:`skcornea.tonometry.corvis`), estimates the parameters with their ensemble spread, and
shows what happens with inputs the estimator was not trained for.  It runs no simulation.
"""

# %%
# The sequence
# ------------
# 140 frames at 4330 frames/s of the inward deformation of the anterior edge along the
# horizontal meridian, at 21 positions from -4 to +4 mm.
from dataclasses import replace
import json
import warnings

import matplotlib.pyplot as plt
import numpy as np

from skcornea.tonometry.corvis import EXAMPLE_SEQUENCE_FILE, read_sequence
from skcornea.tonometry.estimator import load_estimator
from skcornea.tonometry.material import estimate_material
from skcornea.tonometry.wiop import ExtrapolationWarning

seq = read_sequence(EXAMPLE_SEQUENCE_FILE)
truth = json.loads(EXAMPLE_SEQUENCE_FILE.read_text())["truth"]
j0 = int(np.argmin(np.abs(seq.positions_mm)))
print(f"{seq.deformation_mm.shape[0]} frames at {seq.frame_rate_hz:.0f} frames/s,"
      f" {len(seq.positions_mm)} positions; apex deformation amplitude"
      f" {seq.deformation_mm[:, j0].max():.3f} mm")
print("topography in the file:", seq.topography, "; IOP in the file:", seq.iop_mmhg, "mmHg")

fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
ax1.plot(seq.times_ms, seq.deformation_mm[:, j0])
ax1.set(xlabel="time [ms]", ylabel="apex deformation [mm]", title="apex")
for k in (20, 45, 66, 90):
    ax2.plot(seq.positions_mm, -seq.deformation_mm[k], label=f"{seq.times_ms[k]:.1f} ms")
ax2.set(xlabel="x [mm]", ylabel="- deformation [mm]", title="meridian profiles")
ax2.legend(fontsize=8)
fig.tight_layout()
plt.show()

# %%
# The estimate
# ------------
# The IOP is the one the file gives (the simulated 15 mmHg); the geometry is the file's
# topography block.  The estimate is the ensemble mean, the uncertainty its standard deviation.
est = load_estimator()
result = estimate_material(seq, estimator=est)
for name, unit in (("c10_kpa", "kPa"), ("k1_kpa", "kPa"), ("k2", "")):
    print(f"{name:8s} {result[name]:8.1f} +- {result[name + '_std']:6.1f} {unit:3s}"
          f" (simulated: {truth[name]})")
print(f"IOP {result['iop_mmhg']} mmHg ({result['iop_source']}); extrapolating:"
      f" {result['extrapolating'] or 'nothing'}")

# %%
# How good is it on simulations it never saw?
# -------------------------------------------
# ``skcornea bench material`` runs the estimator on an independent simulated test set and
# prints the mean absolute percentage errors.  Its figures when the estimator was trained (the
# shipped one; ``info`` records how it was built):
print({k: est.info[k] for k in ("n_simulations", "pod_rank", "rom_degree", "rom_kriging",
                                "rom_cv_relative_error_median", "training_seconds")})
# %%
# The shipped estimator is multi-fidelity: its ROM, fitted to the coarse-mesh training set, is
# corrected level by level to finer meshes by paired runs, the same eyes simulated on two
# meshes (:mod:`skcornea.tonometry.multifidelity`); the example sequence was simulated on the
# finest of them.
mf = est.info["multi_fidelity"]
for level in mf["levels"]:
    print(f"{level['coarse_mesh']} -> {level['fine_mesh']}: {level['n_pairs']} pairs, their"
          f" sequences {100 * level['pairs_uncorrected_relative_error_mean']:.1f} % apart,"
          f" corrected {100 * level['pairs_loo_corrected_relative_error_mean']:.2f} %"
          " (leave-one-out)")

# %%
# Inputs outside the training ranges
# ----------------------------------
# A CCT of 420 um is outside the sampled 480-610 um: the estimator still answers, but says
# that it extrapolates (an :class:`~skcornea.tonometry.wiop.ExtrapolationWarning`, and the
# name in ``extrapolating``).
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always", ExtrapolationWarning)
    thin = estimate_material(seq, {"km_d": 43.8, "cct_um": 420.0}, estimator=est)
print("extrapolating:", thin["extrapolating"], "--", caught[0].message)

# %%
# A toric cornea
# --------------
# The training eyes have no cylinder.  The geometry input of a toric cornea is by default the
# power of the horizontal meridian the Corvis images; above 1 D of anterior cylinder the
# estimate is flagged too: in the package's cylinder study a dioptre then moves the shipped
# estimator's k2 by up to 4.0 % and C10 by up to 1.4 % (with Km as input, k2 by up to 11.5 %;
# :doc:`/tonometry`, "A cylinder the training eyes lack").
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always", ExtrapolationWarning)
    toric = estimate_material(seq, {"km_d": 43.8, "cct_um": 565.0, "cylinder_d": 2.5,
                                    "flat_axis_deg": 0.0}, estimator=est)
print("extrapolating:", toric["extrapolating"], f"-- C10 {toric['c10_kpa']:.1f} kPa,"
      f" k2 {toric['k2']:.0f}; geometry input {toric['geometry']['km_d']:.2f} D, the imaged"
      " meridian's power (the cylinder itself is not an input of the network)")

# %%
# Without an IOP, wIOP
# --------------------
# With no IOP given, the estimator uses wIOP, the paper's Eq. (1), from the sequence's time of
# maximum apex velocity.  For this *simulated* sequence that is where this package's model is
# known to fall short (``docs/tonometry.rst``): its time of maximum velocity hardly moves with
# the IOP, so Eq. (1) reads another pressure than the simulated 15 mmHg.
no_iop = estimate_material(replace(seq, iop_mmhg=None), estimator=est)
print(f"time of max velocity {no_iop['time_max_velocity_ms']:.2f} ms -> wIOP"
      f" {no_iop['iop_mmhg']:.1f} mmHg (simulated IOP 15); C10 then {no_iop['c10_kpa']:.1f} kPa")
