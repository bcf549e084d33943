"""Corvis ST tonometry: wIOP (the paper's Eq. 1), a dynamic air-puff simulation and the
material estimator (C10, k1, k2 from a Corvis sequence).

Modules
-------
:mod:`~skcornea.tonometry.wiop`
    Eq. (1) with its validity range, and its inverse.
:mod:`~skcornea.tonometry.dynamics`
    Implicit (Newmark) structural dynamics on a :class:`skcornea.model.Model`: consistent
    mass, Rayleigh damping, energies.
:mod:`~skcornea.tonometry.loads`
    Load terms: follower pressure with a space-time profile, the IOP with ocular rigidity, an
    elastic (Winkler) support.
:mod:`~skcornea.tonometry.observables`
    Device observables from an apex signal and the meridian profiles.
:mod:`~skcornea.tonometry.airpuff`
    The Corvis ST air puff on an eye model, :func:`benchmark_wiop` and the refinement check.
:mod:`~skcornea.tonometry.simset`
    A resumable Latin-hypercube set of simulated air puffs.
:mod:`~skcornea.tonometry.rom`
    POD of the deformation sequences and the regression from the parameters to them.
:mod:`~skcornea.tonometry.network`
    The MLP ensemble (torch training, numpy inference).
:mod:`~skcornea.tonometry.estimator`
    ROM + network: (sequence, geometry, IOP) -> (C10, k1, k2) with uncertainty.
:mod:`~skcornea.tonometry.material`
    Train, benchmark, estimate from a Corvis file.
:mod:`~skcornea.tonometry.corvis`
    The Corvis sequence formats (JSON, CSV) and their reader.
"""

from skcornea.tonometry.wiop import time_of_max_velocity, wiop
from skcornea.tonometry.observables import AirPuffObservables, extract_observables
from skcornea.tonometry.airpuff import (AirPuffOptions, AirPuffProfile, AirPuffResult,
                                        LimbusSupport, benchmark_wiop, run_airpuff,
                                        simulate_airpuff)
from skcornea.tonometry.corvis import CorvisSequence, read_sequence
from skcornea.tonometry.estimator import load_estimator
from skcornea.tonometry.material import estimate_material

__all__ = ["wiop", "time_of_max_velocity", "AirPuffObservables", "extract_observables",
           "AirPuffOptions", "AirPuffProfile", "AirPuffResult", "LimbusSupport",
           "benchmark_wiop", "run_airpuff", "simulate_airpuff", "CorvisSequence",
           "read_sequence", "load_estimator", "estimate_material"]
