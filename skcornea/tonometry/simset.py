r"""A resumable set of simulated Corvis sequences: the training data of the ROM and the network.

Design
------
The sampled variables and their ranges are :class:`SamplingRanges` (defaults below); a seeded
Latin hypercube (:class:`scipy.stats.qmc.LatinHypercube`, one stratum per sample and variable)
places ``n`` samples in the unit cube, mapped linearly onto the ranges:

=================  ==============  ===========================================================
variable           default range   source
=================  ==============  ===========================================================
C10 [kPa]          10-120          issue 8 (the paper's cohort: 14.9-112 kPa, Table 5)
k1 [kPa]           90-130          issue 8 (cohort 92.6-129.9 kPa)
k2 [-]             200-1000        issue 8 (cohort 226-998)
IOP [mmHg]         8-30            issue 8; the group's training IOPs (``shared/FORMULAS.md``)
Km [D]             42-47           the cohort's pre-op Km, 42.2-46.9 D, rounded outwards
CCT [um]           480-610         the cohort's CCT, 483-608 um, rounded outwards
Rp / Ra [-]        0.77-0.85       posterior/anterior apical radius ratio, 0.81 +- 2 SD
                                   (Dubbelman et al. 2002, :mod:`skcornea.eye`)
=================  ==============  ===========================================================

The geometry is a rotationally symmetric summary topography (:class:`skcornea.eye.SummaryTopography`,
cylinder 0, the population asphericities of :mod:`skcornea.eye`) [limitation: no toricity and
no sampled asphericity; the cohort gives neither].

Files
-----
``DIR/design.json``
    The seed, the ranges, the mesh and air-puff options and the sample table.  A second call
    on the same folder must ask for the same design (else :class:`ValueError`).
``DIR/sample_00012.npz``
    One simulated sequence (:func:`load_sample`), written atomically when it is done, so a
    killed run resumes where it stopped; ``sample_00012.failed.json`` records a failure (the
    sample is not retried unless the file is removed).
"""

from dataclasses import asdict, dataclass, fields
import json
import os
from pathlib import Path
import time

import numpy as np

__all__ = ["SamplingRanges", "SimulationSetOptions", "latin_hypercube", "sample_eye",
           "simulate_set", "load_sample", "load_set", "set_status", "PARAMETER_NAMES",
           "MATERIAL_NAMES", "GEOMETRY_NAMES"]

MATERIAL_NAMES = ("c10_kpa", "k1_kpa", "k2")
GEOMETRY_NAMES = ("km_d", "cct_um", "posterior_ratio")
PARAMETER_NAMES = MATERIAL_NAMES + ("iop_mmhg",) + GEOMETRY_NAMES
"""The order of the sampled variables (columns of the design)."""


@dataclass(frozen=True)
class SamplingRanges:
    """Ranges (lo, hi) of the sampled variables (module docstring for the sources).

    Attributes
    ----------
    c10_kpa, k1_kpa : tuple of float
        HGO matrix and fibre parameters [kPa].
    k2 : tuple of float
        HGO fibre nonlinearity [-].
    iop_mmhg : tuple of float
        Initial intraocular pressure [mmHg].
    km_d : tuple of float
        Mean anterior keratometry [D] (apical radius 337.5 / Km mm).
    cct_um : tuple of float
        Central corneal thickness with the epithelium [um].
    posterior_ratio : tuple of float
        Posterior/anterior apical radius ratio [-].
    """

    c10_kpa: tuple = (10.0, 120.0)
    k1_kpa: tuple = (90.0, 130.0)
    k2: tuple = (200.0, 1000.0)
    iop_mmhg: tuple = (8.0, 30.0)
    km_d: tuple = (42.0, 47.0)
    cct_um: tuple = (480.0, 610.0)
    posterior_ratio: tuple = (0.77, 0.85)

    def __post_init__(self):
        for f in fields(self):
            lo, hi = (float(v) for v in getattr(self, f.name))
            if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
                raise ValueError(f"SamplingRanges.{f.name} = {getattr(self, f.name)!r}: need"
                                 " finite lo < hi")
            object.__setattr__(self, f.name, (lo, hi))

    @property
    def bounds(self):
        """(lo, hi) arrays in :data:`PARAMETER_NAMES` order."""
        b = np.array([getattr(self, n) for n in PARAMETER_NAMES])
        return b[:, 0], b[:, 1]

    def to_unit(self, values):
        """Map values (..., 7) linearly onto [0, 1] (0 at lo, 1 at hi)."""
        lo, hi = self.bounds
        return (np.asarray(values, dtype=float) - lo) / (hi - lo)

    def from_unit(self, u):
        """Inverse of :meth:`to_unit`."""
        lo, hi = self.bounds
        return lo + np.asarray(u, dtype=float) * (hi - lo)

    def outside(self, values, names=PARAMETER_NAMES):
        """[(name, value, (lo, hi))] of the values outside their ranges."""
        out = []
        for n, v in zip(names, np.atleast_1d(np.asarray(values, dtype=float))):
            lo, hi = getattr(self, n)
            if not (lo <= v <= hi):
                out.append((n, float(v), (lo, hi)))
        return out


@dataclass(frozen=True)
class SimulationSetOptions:
    """Mesh and time step of the simulation set.

    Attributes
    ----------
    element_size_mm : float
        In-plane element size [mm], uniform (no finer centre).
    divisions : int
        Elements through the stroma.
    substeps : int
        Newmark steps per Corvis frame (0.231 ms).

    Notes
    -----
    The default (1.5 mm, 1 layer, one step per frame) is the coarse level of the refinement
    check :func:`skcornea.tonometry.airpuff.airpuff_refinement` (docs/tonometry.rst gives its
    differences).
    """

    element_size_mm: float = 1.5
    divisions: int = 1
    substeps: int = 1

    def model_options(self):
        from skcornea.eyemodel import ModelOptions

        return ModelOptions(element_size_mm=self.element_size_mm, centre_element_size_mm=None,
                            divisions=int(self.divisions))

    def airpuff_options(self):
        from skcornea.tonometry.airpuff import AirPuffOptions

        return AirPuffOptions(substeps=int(self.substeps))


def latin_hypercube(n, ranges=None, seed=0):
    """A seeded Latin-hypercube design (n, 7) in :data:`PARAMETER_NAMES` order.

    Parameters
    ----------
    n : int
        Number of samples (>= 1).
    ranges : SamplingRanges, optional
    seed : int
    """
    from scipy.stats import qmc

    if int(n) < 1:
        raise ValueError(f"n = {n!r}: must be >= 1")
    ranges = ranges or SamplingRanges()
    u = qmc.LatinHypercube(d=len(PARAMETER_NAMES), seed=int(seed)).random(int(n))
    return ranges.from_unit(u)


def sample_eye(values, eye_id="sample"):
    """The :class:`skcornea.eye.Eye` of one design row (no treatment plan)."""
    from skcornea.eye import (Eye, HGOMaterial, IntraocularPressure, Keratometry,
                              SummaryTopography)
    from skcornea import units

    p = dict(zip(PARAMETER_NAMES, (float(v) for v in values)))
    ra = units.power_d_to_radius_mm(p["km_d"])
    topo = SummaryTopography(keratometry=Keratometry(p["km_d"], p["km_d"], 0.0),
                             cct_um=p["cct_um"], posterior_radius_mm=p["posterior_ratio"] * ra)
    return Eye(eye_id=eye_id, topography=topo, iop=IntraocularPressure(p["iop_mmhg"]),
               material=HGOMaterial(p["c10_kpa"], p["k1_kpa"], p["k2"]))


def _sample_path(out_dir, i):
    return Path(out_dir) / f"sample_{i:05d}.npz"


def _failed_path(out_dir, i):
    return Path(out_dir) / f"sample_{i:05d}.failed.json"


def _write_design(out_dir, n, seed, ranges, options):
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    design = {"format": "skcornea-tonometry-simulation-set", "version": 1, "n": int(n),
              "seed": int(seed), "parameter_names": list(PARAMETER_NAMES),
              "ranges": {k: list(v) for k, v in asdict(ranges).items()},
              "options": asdict(options),
              "samples": latin_hypercube(n, ranges, seed).tolist()}
    path = out / "design.json"
    if path.exists():
        old = json.loads(path.read_text())
        for key in ("n", "seed", "ranges", "options"):
            if old[key] != design[key]:
                raise ValueError(f"{path} holds a different design ({key} = {old[key]!r}, asked"
                                 f" {design[key]!r}); use another folder")
        return old
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(design, indent=1))
    os.replace(tmp, path)
    return design


def set_status(out_dir):
    """(design, done indices, failed indices) of a simulation-set folder."""
    out = Path(out_dir)
    design = json.loads((out / "design.json").read_text())
    n = design["n"]
    done = [i for i in range(n) if _sample_path(out, i).exists()]
    failed = [i for i in range(n) if _failed_path(out, i).exists()]
    return design, done, failed


def simulate_set(out_dir, n, chunk=None, seed=0, ranges=None, options=None, progress=True,
                 profile=None):
    """Simulate the missing samples of a Latin-hypercube set into ``out_dir`` (resumable).

    Parameters
    ----------
    out_dir : str or Path
    n : int
        Size of the design.
    chunk : int, optional
        Simulate at most this many missing samples, then return (a chunk of a long run).
    seed : int
        Seed of the Latin hypercube.
    ranges : SamplingRanges, optional
    options : SimulationSetOptions, optional
    progress : bool
        A tqdm progress bar on stderr.
    profile : skcornea.tonometry.airpuff.AirPuffProfile, optional
        Default: the documented profile.

    Returns
    -------
    dict
        ``done``, ``failed``, ``remaining`` counts, ``simulated`` in this call and its
        ``seconds`` and ``seconds_per_sample``.
    """
    from tqdm import tqdm

    from skcornea.tonometry.airpuff import simulate_airpuff

    ranges = ranges or SamplingRanges()
    options = options or SimulationSetOptions()
    design = _write_design(out_dir, n, seed, ranges, options)
    _, done, failed = set_status(out_dir)
    todo = [i for i in range(int(n)) if i not in set(done) | set(failed)]
    if chunk is not None:
        todo = todo[:max(int(chunk), 0)]
    mo, ao = options.model_options(), options.airpuff_options()
    t0 = time.perf_counter()
    simulated = 0
    for i in tqdm(todo, desc="air-puff set", unit="sim", disable=not progress):
        values = design["samples"][i]
        t = time.perf_counter()
        try:
            r = simulate_airpuff(sample_eye(values, f"sample_{i:05d}"), mo, profile, ao)
        except Exception as exc:  # noqa: BLE001 -- recorded, the set goes on
            _failed_path(out_dir, i).write_text(json.dumps(
                {"index": i, "values": values, "error": f"{type(exc).__name__}: {exc}"}))
            continue
        path = _sample_path(out_dir, i)
        tmp = path.with_name(path.stem + ".tmp.npz")
        np.savez_compressed(
            tmp, index=i, parameters=np.asarray(values), times_ms=r.times_ms,
            anterior_x_mm=r.anterior_x_mm, anterior_z_mm=r.anterior_z_mm,
            posterior_x_mm=r.posterior_x_mm, posterior_z_mm=r.posterior_z_mm,
            apex_deformation_mm=r.apex_deformation_mm,
            apex_velocity_m_per_s=r.apex_velocity_m_per_s, iop_mmhg=r.iop_mmhg,
            observables=json.dumps(r.observables.to_dict()),
            seconds=time.perf_counter() - t, n_nodes=r.info["n_nodes"])
        os.replace(tmp, path)
        simulated += 1
    _, done, failed = set_status(out_dir)
    seconds = time.perf_counter() - t0
    return {"out": str(out_dir), "n": int(n), "done": len(done), "failed": len(failed),
            "remaining": int(n) - len(done) - len(failed), "simulated": simulated,
            "seconds": round(seconds, 2),
            "seconds_per_sample": round(seconds / simulated, 2) if simulated else None}


def load_sample(path):
    """One sample file as a dict of arrays (``observables``: a dict)."""
    with np.load(path) as z:
        d = {k: z[k] for k in z.files}
    d["observables"] = json.loads(str(d["observables"]))
    return d


def load_set(out_dir):
    """The finished samples of a folder: (parameters (m, 7), list of sample dicts)."""
    _, done, _ = set_status(out_dir)
    samples = [load_sample(_sample_path(out_dir, i)) for i in done]
    params = np.array([s["parameters"] for s in samples]).reshape(-1, len(PARAMETER_NAMES))
    return params, samples


def export_compact_set(out_dir, path, positions_mm):
    """Write the finished samples of a set folder as one compact file (the shipped form).

    The anterior deformation at fixed ``positions_mm`` per frame
    (:func:`skcornea.tonometry.rom.profile_deformation`, float32), the sampled variables, the
    frame times, the observables and the design's metadata.
    """
    from skcornea.tonometry.rom import profile_deformation

    design, _, failed = set_status(out_dir)
    params, samples = load_set(out_dir)
    d = np.array([profile_deformation(s["anterior_x_mm"], s["anterior_z_mm"], positions_mm)
                  for s in samples], dtype=np.float32)
    meta = {k: design[k] for k in ("format", "version", "n", "seed", "parameter_names", "ranges",
                                   "options")}
    meta["failed"] = failed
    meta["seconds"] = [float(s["seconds"]) for s in samples]
    np.savez_compressed(path, parameters=params, deformation_mm=d,
                        positions_mm=np.asarray(positions_mm, dtype=float),
                        times_ms=samples[0]["times_ms"],
                        indices=np.array([int(s["index"]) for s in samples]),
                        observables=json.dumps([s["observables"] for s in samples]),
                        meta=json.dumps(meta))
    return path


@dataclass(frozen=True)
class CompactSet:
    """A simulation set in compact form (:func:`export_compact_set`).

    Attributes
    ----------
    parameters : ndarray (m, 7)
    deformation_mm : ndarray (m, n_frames, n_x)
    positions_mm : ndarray (n_x,)
    times_ms : ndarray (n_frames,)
    observables : list of dict
    meta : dict
    indices : ndarray (m,) of int
        The samples' indices in the design.
    """

    parameters: np.ndarray
    deformation_mm: np.ndarray
    positions_mm: np.ndarray
    times_ms: np.ndarray
    observables: list
    meta: dict
    indices: np.ndarray = None

    @property
    def snapshots(self):
        """Sequence vectors (m, n_frames n_x)."""
        return self.deformation_mm.reshape(self.deformation_mm.shape[0], -1).astype(float)


def concat_compact_sets(sets):
    """One :class:`CompactSet` of several (e.g. test sets of different seeds, pooled).

    Parameters
    ----------
    sets : sequence of CompactSet
        On the same positions, times and mesh options.

    Returns
    -------
    CompactSet
        ``meta``: ``seed`` (the list of the parts' seeds), ``n`` (the total), ``options`` and
        ``parts`` (each part's meta); ``indices`` as in the parts.

    Raises
    ------
    ValueError
        No sets, or parts that differ in positions, times or mesh options (naming them).
    """
    sets = list(sets)
    if not sets:
        raise ValueError("sets: empty; give at least one compact set")
    first = sets[0]
    for k, s in enumerate(sets[1:], 1):
        for name in ("positions_mm", "times_ms"):
            a, b = getattr(first, name), getattr(s, name)
            if a.shape != b.shape or not np.allclose(a, b):
                raise ValueError(f"sets[{k}].{name} differ from sets[0]'s")
        if s.meta.get("options") != first.meta.get("options"):
            raise ValueError(f"sets[{k}] was simulated with options {s.meta.get('options')}, "
                             f"sets[0] with {first.meta.get('options')}")
    if len(sets) == 1:
        return first
    meta = {"seed": [s.meta.get("seed") for s in sets],
            "n": int(sum(len(s.parameters) for s in sets)),
            "options": first.meta.get("options"), "parts": [s.meta for s in sets]}
    return CompactSet(parameters=np.vstack([s.parameters for s in sets]),
                      deformation_mm=np.concatenate([s.deformation_mm for s in sets]),
                      positions_mm=first.positions_mm, times_ms=first.times_ms,
                      observables=[o for s in sets for o in s.observables], meta=meta,
                      indices=np.concatenate([s.indices for s in sets]))


def load_compact_set(path):
    """Read a :class:`CompactSet`; ``path`` may be a compact file or a set folder (then the
    finished samples on the default positions of the shipped estimator)."""
    path = Path(path)
    if path.is_dir():
        from skcornea.tonometry.estimator import DEFAULT_POSITIONS_MM

        tmp = path / "compact.npz"
        export_compact_set(path, tmp, DEFAULT_POSITIONS_MM)
        path = tmp
    with np.load(path) as z:
        return CompactSet(parameters=z["parameters"], deformation_mm=z["deformation_mm"],
                          positions_mm=z["positions_mm"], times_ms=z["times_ms"],
                          observables=json.loads(str(z["observables"])),
                          meta=json.loads(str(z["meta"])),
                          indices=z["indices"] if "indices" in z.files
                          else np.arange(len(z["parameters"])))
