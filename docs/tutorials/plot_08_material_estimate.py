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
print({k: est.info[k] for k in ("n_simulations", "pod_rank", "rom_degree",
                                "rom_cv_relative_error_median", "training_seconds")})
# %%
# The shipped estimator is multi-fidelity: its ROM, fitted to the coarse-mesh training set, is
# corrected to the 1.0 mm / 2-layer mesh by paired runs (:mod:`skcornea.tonometry.multifidelity`);
# the example sequence was simulated on that finer mesh.
mf = est.info["multi_fidelity"]
print(f"{mf['n_pairs']} pairs, fine mesh {mf['fine_mesh']}; coarse vs fine sequences"
      f" {100 * mf['pairs_uncorrected_relative_error_mean']:.1f} % apart, corrected"
      f" {100 * mf['pairs_loo_corrected_relative_error_mean']:.1f} % (leave-one-out)")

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
# Without an IOP, wIOP
# --------------------
# With no IOP given, the estimator uses wIOP, the paper's Eq. (1), from the sequence's time of
# maximum apex velocity.  For this *simulated* sequence that is where this package's model is
# known to fall short (``docs/tonometry.rst``): its time of maximum velocity hardly moves with
# the IOP, so Eq. (1) reads another pressure than the simulated 15 mmHg.
no_iop = estimate_material(replace(seq, iop_mmhg=None), estimator=est)
print(f"time of max velocity {no_iop['time_max_velocity_ms']:.2f} ms -> wIOP"
      f" {no_iop['iop_mmhg']:.1f} mmHg (simulated IOP 15); C10 then {no_iop['c10_kpa']:.1f} kPa")
