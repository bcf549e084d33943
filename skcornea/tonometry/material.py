r"""Workflows of the material estimator: train it, benchmark it, apply it to a Corvis file.

- :func:`train_material_estimator`: ROM + network from simulation sets (default: the shipped
  compact training sets :data:`TRAIN_SET_FILES`) and, for the multi-fidelity correction, paired
  coarse/fine sets (:data:`PAIR_SET_FILES`), reproducible from the seed of
  :class:`~skcornea.tonometry.estimator.EstimatorOptions`; ``skcornea tonometry train``.
- :func:`benchmark_material`: on independent simulated test sets (default
  :data:`FINEST_TEST_SET_FILES`, other Latin-hypercube seeds on the finest mesh, used neither for
  the ROM nor for the network): the ROM's held-out sequence error, the MAPE of C10, k1, k2
  (targets of issue 8: 8 %, 30 %, 25 %), the inference time per eye; ``skcornea bench
  material``.
- :func:`estimate_material`: a :class:`~skcornea.tonometry.corvis.CorvisSequence` and a
  topography -> the parameters with their ensemble spread; ``skcornea material estimate``.
"""

import json
from pathlib import Path
import sys
import time
import warnings

import numpy as np

from skcornea.tonometry.estimator import (ESTIMATOR_FILE, MaterialEstimator, build_estimator,
                                          estimate_from_deformation, load_estimator)
from skcornea.tonometry.rom import fit_rom
from skcornea.tonometry.simset import (MATERIAL_NAMES, PARAMETER_NAMES, concat_compact_sets,
                                       load_compact_set)
from skcornea.tonometry.wiop import ExtrapolationWarning

__all__ = ["TRAIN_SET_FILE", "TRAIN_SET_FILES", "TEST_SET_FILE", "MESH_CHECK_FILES",
           "PAIR_SET_FILES", "PAIR_SET_FILES_TO_07", "THIRD_LEVEL_PAIR_SET_FILES",
           "FINE_TEST_SET_FILE", "FINE_TEST_SET_FILES", "FINER_TEST_SET_FILE",
           "FINER_TEST_SET_FILES", "FINEST_CHECK_SET_FILES", "FINEST_TEST_SET_FILES",
           "load_pairs", "generation_seconds",
           "CYLINDER_BIAS_PERCENT_PER_D", "CYLINDER_TOLERANCE_D",
           "train_material_estimator",
           "benchmark_material", "estimate_material", "mape"]

_DATA = Path(__file__).parent / "data"
TRAIN_SET_FILE = _DATA / "airpuff_set_train.npz"
"""The first shipped training simulations (compact form of ``skcornea tonometry simulate-set
--n 100 --seed 1``)."""
TRAIN_SET_FILES = (TRAIN_SET_FILE, _DATA / "airpuff_set_train_s11.npz",
                   _DATA / "airpuff_set_train_s12.npz")
"""The shipped training simulations, pooled: :data:`TRAIN_SET_FILE` and ``--n 100 --seed 11``
and ``--n 100 --seed 12`` (300 on the training mesh)."""
TEST_SET_FILE = _DATA / "airpuff_set_test.npz"
"""The shipped independent test simulations (``--n 25 --seed 2``)."""
MESH_CHECK_FILES = (_DATA / "airpuff_set_meshcheck_coarse.npz",
                    _DATA / "airpuff_set_meshcheck_fine.npz")
"""The same 12 samples (``--n 12 --seed 3``) on the training mesh and on the 1.0 mm / 2-layer
mesh (``--element-size 1.0 --divisions 2``): ``skcornea bench material --test-set`` on each
shows the parameter error the training mesh causes; the first pair of :data:`PAIR_SET_FILES`."""
_FIRST_LEVEL_PAIR_SET_FILES = (
    MESH_CHECK_FILES,
    (_DATA / "airpuff_set_pairs4_coarse.npz", _DATA / "airpuff_set_pairs4_fine.npz"),
    (_DATA / "airpuff_set_pairs6_coarse.npz", _DATA / "airpuff_set_pairs6_fine.npz"))
PAIR_SET_FILES = _FIRST_LEVEL_PAIR_SET_FILES + (
    (_DATA / "airpuff_set_pairs4_fine.npz", _DATA / "airpuff_set_pairs4_fine05.npz"),
    (_DATA / "airpuff_set_pairs6_fine.npz", _DATA / "airpuff_set_pairs6_fine05.npz"))
"""The paired sets of the shipped multi-fidelity estimator, two levels
(:func:`load_pairs`), 1.5:1 -> 1.0:2 -> 0.5:2: ``--n 12 --seed 3``, ``--n 16 --seed 4`` and
``--n 16 --seed 6`` on the training mesh and on the 1.0 mm / 2-layer mesh (44 pairs), then the
first 8 runs of the seed-4 and seed-6 designs on the 1.0 mm / 2-layer and the 0.5 mm / 2-layer
mesh (``--element-size 0.5 --divisions 2 --chunk 8``; 16 pairs).  The second level skips
0.7 mm: that chain was chosen on 0.5:2 runs neither had seen (``docs/tonometry.rst``)."""
PAIR_SET_FILES_TO_07 = _FIRST_LEVEL_PAIR_SET_FILES + (
    (MESH_CHECK_FILES[1], _DATA / "airpuff_set_pairs3_fine07.npz"),
    (_DATA / "airpuff_set_pairs4_fine.npz", _DATA / "airpuff_set_pairs4_fine07.npz"),
    (_DATA / "airpuff_set_pairs6_fine.npz", _DATA / "airpuff_set_pairs6_fine07.npz"))
"""The pairs of the previous shipped estimator (session 7), 1.5:1 -> 1.0:2 -> 0.7:2: the
first level of :data:`PAIR_SET_FILES`, then the seed-3, -4 and -6 designs on the 1.0 mm and
the 0.7 mm / 2-layer mesh (44 pairs)."""
THIRD_LEVEL_PAIR_SET_FILES = (
    (_DATA / "airpuff_set_pairs4_fine07.npz", _DATA / "airpuff_set_pairs4_fine05.npz"),
    (_DATA / "airpuff_set_pairs6_fine07.npz", _DATA / "airpuff_set_pairs6_fine05.npz"))
"""A third correction level after :data:`PAIR_SET_FILES_TO_07`, 0.7 mm / 2 layers -> 0.5 mm /
2 layers: the 0.5:2 runs of :data:`PAIR_SET_FILES` paired with the same runs on 0.7:2 (16
pairs).  Not shipped: with them the generation would take 3.7 h, over the issue's 3 h
(``docs/tonometry.rst``); ``skcornea tonometry train --pairs`` with
:data:`PAIR_SET_FILES_TO_07` and these builds that three-level estimator."""
FINE_TEST_SET_FILE = _DATA / "airpuff_set_test_fine.npz"
"""The independent test set on the 1.0 mm / 2-layer mesh (``--n 20 --seed 5 --element-size
1.0 --divisions 2``; used for nothing else): the first of :data:`FINE_TEST_SET_FILES`."""
FINE_TEST_SET_FILES = (FINE_TEST_SET_FILE, _DATA / "airpuff_set_test_fine_s7.npz",
                       _DATA / "airpuff_set_test_fine_s8.npz")
"""The pooled independent test sets on the 1.0 mm / 2-layer mesh: :data:`FINE_TEST_SET_FILE`
and ``--n 20 --seed 7`` and ``--n 10 --seed 8`` (50 simulations)."""
FINER_TEST_SET_FILE = _DATA / "airpuff_set_test_fine07.npz"
"""The same seed-5 design on the 0.7 mm / 2-layer mesh (``--element-size 0.7 --divisions
2``), the first of :data:`FINER_TEST_SET_FILES`."""
FINER_TEST_SET_FILES = (FINER_TEST_SET_FILE, _DATA / "airpuff_set_test_fine07_s7.npz",
                        _DATA / "airpuff_set_test_fine07_s8.npz")
"""The pooled independent test sets on the 0.7 mm / 2-layer mesh, the finest level of the
previous shipped estimator: the designs of :data:`FINE_TEST_SET_FILES` (50 simulations; used
for no fit)."""
FINEST_CHECK_SET_FILES = (_DATA / "airpuff_set_test_fine05_s5.npz",
                          _DATA / "airpuff_set_test_fine05_s7.npz")
"""The first 8 runs of the seed-5 and seed-7 test designs on the 0.5 mm / 2-layer mesh
(``--element-size 0.5 --divisions 2 --chunk 8``): the check on which session 7 decided
between its candidates (``docs/tonometry.rst``); part of :data:`FINEST_TEST_SET_FILES`."""
FINEST_TEST_SET_FILES = (_DATA / "airpuff_set_test05_s5.npz", _DATA / "airpuff_set_test05_s7.npz",
                         _DATA / "airpuff_set_test05_s9.npz")
"""The pooled independent test sets on the 0.5 mm / 2-layer mesh, the finest level of the
shipped estimator and the default of ``skcornea bench material``: the seed-5 and seed-7
designs of :data:`FINE_TEST_SET_FILES` and ``--n 12 --seed 9``, all with ``--element-size 0.5
--divisions 2`` (52 simulations; used for no fit; seed-7 runs 9-20 and the seed-9 runs chose
the shipped chain, the others had chosen before between other candidates)."""


def mape(estimate, truth):
    """Mean absolute percentage error per column, 100 mean(|e - t| / |t|)."""
    e, t = np.atleast_2d(estimate), np.atleast_2d(truth)
    return 100.0 * np.mean(np.abs(e - t) / np.abs(t), axis=0)


def _set_paths(paths):
    """A set path or a sequence of them, as a list."""
    return [paths] if isinstance(paths, (str, Path)) else list(paths)


def _load_sets(paths):
    """One pooled :class:`~skcornea.tonometry.simset.CompactSet` of a set path or paths."""
    return concat_compact_sets(load_compact_set(p) for p in _set_paths(paths))


def _per_parameter(values, digits=2):
    """{C10, k1, k2 name: value rounded} of three per-parameter figures."""
    return {n: round(float(v), digits) for n, v in zip(MATERIAL_NAMES, values)}


def load_pairs(pairs):
    """Paired coarse/fine sets as correction levels (parameters, coarse snapshots, fine
    snapshots), chained from the coarsest mesh up.

    Parameters
    ----------
    pairs : sequence of (coarse, fine)
        Compact set files or set folders; each pair holds the same design (seed, n) simulated
        on two meshes.  The pairs of one (coarse mesh, fine mesh) combination form one level;
        the levels must form a chain, each level's coarse mesh the previous one's fine mesh
        (e.g. 1.5:1 -> 1.0:2 and 1.0:2 -> 0.7:2).

    Returns
    -------
    levels : list of tuple of ndarray
        Per level, coarse to fine: the finished samples present in both sets of each of its
        pairs, stacked.
    meshes : list of dict
        The meshes' options, the coarsest first (one more than the levels).
    """
    by_meshes = {}
    for coarse_path, fine_path in pairs:
        c, f = load_compact_set(coarse_path), load_compact_set(fine_path)
        if (c.meta["seed"], c.meta["n"]) != (f.meta["seed"], f.meta["n"]):
            raise ValueError(f"pair {coarse_path}, {fine_path}: designs differ (seed, n ="
                             f" {c.meta['seed']}, {c.meta['n']} vs {f.meta['seed']},"
                             f" {f.meta['n']})")
        if c.meta["options"] == f.meta["options"]:
            raise ValueError(f"pair {coarse_path}, {fine_path}: coarse and fine sets have the"
                             f" same mesh ({c.meta['options']})")
        key = (json.dumps(c.meta["options"], sort_keys=True),
               json.dumps(f.meta["options"], sort_keys=True))
        both = np.intersect1d(c.indices, f.indices)
        ic = np.searchsorted(c.indices, both)
        jf = np.searchsorted(f.indices, both)
        by_meshes.setdefault(key, []).append(
            (c.parameters[ic], c.snapshots[ic], f.snapshots[jf]))
    fines = {fine for _, fine in by_meshes}
    starts = [k for k in by_meshes if k[0] not in fines]
    coarses = [coarse for coarse, _ in by_meshes]
    if len(starts) != 1 or len(set(coarses)) != len(coarses):
        raise ValueError("pairs: the meshes do not form one chain coarse -> fine (each coarse"
                         " mesh once, each later level's coarse mesh the previous fine mesh):"
                         f" {sorted(by_meshes)}")
    chain, key = [], starts[0]
    while key is not None and key not in chain:
        chain.append(key)
        key = next((k for k in by_meshes if k[0] == key[1]), None)
    if key is not None or len(chain) != len(by_meshes):
        raise ValueError("pairs: the meshes do not form one chain coarse -> fine:"
                         f" {sorted(by_meshes)}")
    levels = [tuple(np.vstack(a) for a in zip(*by_meshes[k])) for k in chain]
    meshes = [json.loads(chain[0][0])] + [json.loads(k[1]) for k in chain]
    return levels, meshes


def generation_seconds(train_set=None, pairs=None):
    """What generating the simulations of an estimator cost: the per-run seconds each set
    stored when it was simulated (``skcornea tonometry simulate-set``), summed.

    Every file counts once, with all its runs (a set in two pairs, or a pair set with runs a
    level does not use, is counted whole).  The runs were timed single-threaded on the
    machine that made them, with other jobs beside them, so the sum is what one core
    needs, sequentially.

    Parameters
    ----------
    train_set : str, Path or sequence of them, optional
        Default :data:`TRAIN_SET_FILES`.
    pairs : sequence of (coarse, fine), optional
        Default :data:`PAIR_SET_FILES` (``()``: none).

    Returns
    -------
    dict
        ``total_seconds``, ``total_hours`` and per file (name) its mesh, runs and seconds.
    """
    train = _set_paths(train_set or TRAIN_SET_FILES)
    pairs = PAIR_SET_FILES if pairs is None else pairs
    files = list(dict.fromkeys([str(p) for p in train] + [str(p) for pair in pairs for p in pair]))
    rows, total = {}, 0.0
    for f in files:
        c = load_compact_set(f)
        seconds = c.meta.get("seconds")
        if not seconds or len(seconds) != len(c.parameters):
            raise ValueError(f"{f}: the set stores no per-run seconds for its"
                             f" {len(c.parameters)} runs")
        total += float(np.sum(seconds))
        rows[Path(f).name] = {"mesh": c.meta["options"], "runs": int(len(c.parameters)),
                              "seconds": round(float(np.sum(seconds)), 1)}
    return {"total_seconds": round(total, 1), "total_hours": round(total / 3600.0, 3),
            "files": rows}


def train_material_estimator(train_set=None, out=None, options=None, progress=None,
                             pairs=None):
    """Build the estimator from a simulation set and save it.

    Parameters
    ----------
    train_set : str, Path or sequence of them, optional
        Compact set files or set folders on one mesh, pooled (default
        :data:`TRAIN_SET_FILES`).
    out : str or Path, optional
        Where to write it (default: not written).
    options : EstimatorOptions, optional
    progress : callable, optional
        ``progress(message)``.
    pairs : sequence of (coarse, fine), optional
        Paired sets (:func:`load_pairs`) whose coarsest mesh is the training set's: the ROM is
        corrected to the finest mesh, level by level (multi-fidelity,
        :mod:`~skcornea.tonometry.multifidelity`).

    Returns
    -------
    MaterialEstimator
    """
    s = _load_sets(train_set or TRAIN_SET_FILES)
    pair_arrays = None
    if pairs:
        pair_arrays, meshes = load_pairs(pairs)
        if meshes[0] != s.meta["options"]:
            raise ValueError(f"pairs: their coarsest mesh {meshes[0]} is not the training"
                             f" set's {s.meta['options']}")
    est = build_estimator(s.parameters, s.snapshots, s.positions_mm, s.times_ms, options,
                          progress=progress, pairs=pair_arrays)
    if pairs:
        from dataclasses import replace

        info = dict(est.info)
        mf = dict(info["multi_fidelity"], meshes=meshes, fine_mesh=meshes[-1],
                  pair_sets=[[str(c), str(f)] for c, f in pairs])
        mf["levels"] = [dict(level, coarse_mesh=m0, fine_mesh=m1) for level, m0, m1 in
                        zip(mf["levels"], meshes[:-1], meshes[1:])]
        info["multi_fidelity"] = mf
        est = replace(est, info=info)
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        est.save(out)
    return est


def benchmark_material(estimator=None, train_set=None, test_set=None, retrain=False,
                       stream=None, repeats=200, pairs=None, noise_um=0.0, noise_seed=0):
    """Held-out ROM error and parameter MAPE on independent simulations; prints JSON.

    Besides the MAPE of the estimates, it prints that of a guess without information (the
    centre of each output range: 34.6 kPa, 110 kPa, 600 for the default ranges), so that a
    target met by the narrowness of a range is not taken for skill, that of the network fed
    with the ROM's own sequences of the test parameters (its error where the ROM is exact),
    and how often each extrapolation check fired on the (in-range) test sequences.  Its
    ``generation_hours`` is :func:`generation_seconds` of ``train_set`` and the pair sets the
    estimator names (the issue's budget: 3 h).

    Parameters
    ----------
    estimator : str, Path or MaterialEstimator, optional
        Default: the shipped one.
    train_set : str, Path or sequence of them, optional
        Default: the shipped training sets, :data:`TRAIN_SET_FILES`.
    test_set : str, Path or sequence of them, optional
        Compact test sets, pooled (:func:`~skcornea.tonometry.simset.concat_compact_sets`);
        default the shipped ones on the finest level, :data:`FINEST_TEST_SET_FILES`
        (:data:`FINER_TEST_SET_FILES` are the 0.7 mm level's, :data:`FINE_TEST_SET_FILES`
        the 1.0 mm level's, :data:`TEST_SET_FILE` the training mesh's).
    retrain : bool
        Rebuild the estimator from ``train_set`` (and ``pairs``) first (and time it).
    stream : file-like, optional
    repeats : int
        Repetitions of the per-eye inference timing.
    pairs : sequence of (coarse, fine), optional
        With ``retrain``: the paired sets of :func:`train_material_estimator`.
    noise_um : float
        Standard deviation [um] of Gaussian noise added, independently per frame and
        position, to the test sequences before they are estimated (a stand-in for the edge
        detection's error on a real film; 0: none).  The ROM's figures stay those of the
        noise-free sequences.
    noise_seed : int
        Seed of that noise.

    Returns
    -------
    dict
    """
    if not (np.isfinite(noise_um) and 0.0 <= noise_um <= 100.0):
        raise ValueError(f"noise_um = {noise_um!r}: allowed 0 to 100 um")
    train = _load_sets(train_set or TRAIN_SET_FILES)
    test = _load_sets(FINEST_TEST_SET_FILES if test_set is None else test_set)
    measured = test.deformation_mm
    if noise_um > 0:
        measured = measured + np.random.default_rng(noise_seed).normal(
            scale=1e-3 * noise_um, size=measured.shape)
    if retrain:
        est = train_material_estimator(train_set, options=None, pairs=pairs)
    elif estimator is None or isinstance(estimator, (str, Path)):
        est = load_estimator(estimator)
    else:
        est = estimator
    if not np.allclose(test.positions_mm, est.positions_mm):
        raise ValueError("the test set's positions differ from the estimator's")
    rom = est.rom
    if rom is None:  # an estimator file without its ROM: refit it on the training set
        rom = fit_rom(train.parameters, train.snapshots, train.positions_mm,
                      len(train.times_ms), est.ranges, degree=est.info["rom_degree"],
                      ridge=est.info["rom_ridge"], basis=est.basis)
    rom_err, proj_err = rom.relative_error(test.parameters, test.snapshots)
    idx_mat = [PARAMETER_NAMES.index(n) for n in MATERIAL_NAMES]
    truth = test.parameters[:, idx_mat]
    estimates, stds, flagged = [], [], {}
    for p, d in zip(test.parameters, measured):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ExtrapolationWarning)
            r = estimate_from_deformation(d, test.times_ms, p[4], p[5], p[6], iop_mmhg=p[3],
                                          estimator=est)
        for name in r["extrapolating"]:
            flagged[name] = flagged.get(name, 0) + 1
        estimates.append([r[n] for n in MATERIAL_NAMES])
        stds.append([r[n + "_std"] for n in MATERIAL_NAMES])
    estimates, stds = np.array(estimates), np.array(stds)
    err = mape(estimates, truth)
    rel = estimates / truth - 1.0
    # the ROM's own z of the test parameters through the network: the error the network alone
    # makes where the ROM is exact
    c_rom = rom.representation(test.parameters)
    m_rom, _, _ = est.predict(c_rom, test.parameters[:, 3:])
    err_rom_inputs = mape(m_rom, truth)
    # a baseline without information: the centre of the output ranges (in the network's own
    # output scaling: geometric for C10), whatever the sequence
    from skcornea.tonometry.estimator import material_from_unit

    centre = material_from_unit(np.full((1, 3), 0.5), est.ranges)
    err_prior = mape(np.repeat(centre, len(truth), axis=0), truth)
    d0, p0 = test.deformation_mm[0], test.parameters[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ExtrapolationWarning)
        t0 = time.perf_counter()
        for _ in range(int(repeats)):
            estimate_from_deformation(d0, test.times_ms, p0[4], p0[5], p0[6], iop_mmhg=p0[3],
                                      estimator=est)
        t_inf = (time.perf_counter() - t0) / int(repeats)
    inside = np.abs(estimates - truth) <= 2 * stds
    targets = {"c10_kpa": 8.0, "k1_kpa": 30.0, "k2": 25.0}
    mf = est.info.get("multi_fidelity")
    try:  # the pair files the estimator names, else the shipped files of those names
        generation = generation_seconds(train_set, [
            [p if Path(p).exists() else _DATA / Path(p).name for p in pair]
            for pair in (mf or {}).get("pair_sets", [])])["total_hours"]
    except (OSError, ValueError) as exc:
        generation = f"unknown ({exc})"
    out = {"estimator": ("multi-fidelity" if mf else "single-fidelity")
           + ("" if isinstance(estimator, MaterialEstimator) or retrain
              else f" ({estimator or ESTIMATOR_FILE})"),
           "n_train_simulations": int(est.info.get("n_simulations", len(train.parameters))),
           "n_fine_pairs": mf["n_pairs"] if mf else 0,
           "n_test_simulations": int(len(test.parameters)),
           "train_mesh": train.meta["options"], "test_mesh": test.meta["options"],
           "fine_mesh": mf.get("fine_mesh") if mf else None,
           "test_seed": test.meta["seed"],
           "train_seed": train.meta["seed"],
           "rom": {"pod_rank": int(rom.basis.rank),
                   "held_out_relative_error_median": round(float(np.median(rom_err)), 5),
                   "held_out_relative_error_max": round(float(rom_err.max()), 5),
                   "projection_error_median": round(float(np.median(proj_err)), 5)},
           "mape_percent": _per_parameter(err),
           "rms_relative_error_percent": _per_parameter(
               100 * np.sqrt(np.mean(rel ** 2, axis=0))),
           "mape_standard_error_percent": _per_parameter(
               100 * np.std(np.abs(rel), axis=0, ddof=1) / np.sqrt(len(truth))),
           "mean_signed_error_percent": _per_parameter(100 * rel.mean(axis=0)),
           "mean_signed_error_standard_error_percent": _per_parameter(
               100 * np.std(rel, axis=0, ddof=1) / np.sqrt(len(truth))),
           "targets_percent": targets,
           "met": {n: bool(v <= targets[n]) for n, v in zip(MATERIAL_NAMES, err)},
           "mape_percent_range_centre_baseline": _per_parameter(err_prior),
           "mape_percent_on_rom_sequences": _per_parameter(err_rom_inputs),
           "within_2_std_fraction": _per_parameter(inside.mean(axis=0), 3),
           "extrapolation_flags_on_test_set": flagged,
           "inference_ms_per_eye": round(1e3 * t_inf, 3),
           "training_seconds": est.info.get("training_seconds"),
           "generation_hours": generation,
           "rom_build_seconds": est.info.get("rom_seconds"),
           "retrained": bool(retrain),
           "noise_um": float(noise_um),
           "iop_input": "the imposed IOP (Eq. (1) taken as exact)"}
    print(json.dumps(out, indent=2), file=stream or sys.stdout)
    return out


CYLINDER_BIAS_PERCENT_PER_D = {
    "mean": {"c10_kpa": 1.68, "k2": 11.46},
    "imaged_meridian": {"c10_kpa": 1.38, "k2": 3.99},
}
"""Largest change of the shipped estimator's C10 and k2 per dioptre of anterior cylinder
[%/D], per geometry input (:class:`~skcornea.tonometry.estimator.KeratometryInput` values),
over the toric variants of ``validation/airpuff-cylinder`` (R13, R51, R63; each against the
same eye without cylinder); a test recomputes them from the committed runs.  The training eyes
are rotationally symmetric, so these are extrapolation biases."""

CYLINDER_TOLERANCE_D = {"mean": 0.25, "imaged_meridian": 1.0}
"""Anterior cylinder [D] above which :func:`estimate_material` warns that it extrapolates, per
geometry input: the largest cylinder, in 0.25 D steps, at which both biases of
:data:`CYLINDER_BIAS_PERCENT_PER_D` stay under half the shipped estimator's RMS errors on its
test runs (C10 3.7 %, k2 8.6 %); a test recomputes the rule.  With Km as input a toric eye's
k2 is biased by up to ~11 % per dioptre; the imaged meridian's power (the default, the input
with the larger tolerance, :data:`~skcornea.tonometry.estimator.DEFAULT_KERATOMETRY`) cuts
that to ~4 % per dioptre at a C10 bias of up to 1.4 % per dioptre."""


def estimate_material(sequence, topography=None, iop_mmhg=None, estimator=None,
                      allow_extrapolation=False, keratometry=None,
                      cylinder_tolerance_d=None, velocity_smoothing_frames=0):
    """Parameters of one eye from a Corvis sequence.

    Parameters
    ----------
    sequence : CorvisSequence
    topography : skcornea.eye.SummaryTopography, skcornea.eye.MapTopography or dict, optional
        A topography (a map is read through its central biconic fits,
        :func:`skcornea.geometry.summary_topography`), or a dict with ``km_d``, ``cct_um`` and
        optionally
        ``posterior_radius_mm`` (default: Dubbelman's ratio 0.81 times 337.5 / Km),
        ``cylinder_d`` (anterior K2 - K1 [D], default 0) and ``flat_axis_deg`` (default 0);
        default: the sequence's own.
    iop_mmhg : float, optional
        Default: the sequence's ``iop_mmhg``, else wIOP from Eq. (1).
    estimator : MaterialEstimator, optional
    allow_extrapolation : bool
        Accept a time of maximum velocity outside Eq. (1)'s validity range (warned).
    keratometry : {"imaged_meridian", "mean"}, optional
        The geometry input of a toric cornea
        (:class:`~skcornea.tonometry.estimator.KeratometryInput`): the power of the imaged
        horizontal meridian or Km; default
        :data:`~skcornea.tonometry.estimator.DEFAULT_KERATOMETRY` (the meridian).
    cylinder_tolerance_d : float, optional
        A larger anterior cylinder [D] is warned about (an
        :class:`~skcornea.tonometry.wiop.ExtrapolationWarning`, and ``cylinder_d`` in
        ``extrapolating``); default :data:`CYLINDER_TOLERANCE_D` of the ``keratometry``
        input.
    velocity_smoothing_frames : int
        The apex velocity's differentiation for wIOP
        (:func:`~skcornea.tonometry.estimator.estimate_from_deformation`; default 0, central
        differences).

    Returns
    -------
    dict
        :func:`~skcornea.tonometry.estimator.estimate_from_deformation`'s result, its
        ``geometry`` (whose ``km_d`` is the power the estimator was given) with the
        topography's ``topography_km_d``, ``cylinder_d`` and ``flat_axis_deg`` and the
        ``keratometry`` input used.
    """
    from skcornea.eye import Keratometry, MapTopography, SummaryTopography
    from skcornea.geometry import summary_topography
    from skcornea.tonometry.estimator import DEFAULT_KERATOMETRY, KeratometryInput, geometry_of

    est = estimator or load_estimator()
    topo = topography if topography is not None else sequence.topography
    if isinstance(topo, MapTopography):
        topo = summary_topography(topo)
    elif not isinstance(topo, SummaryTopography):
        missing = [k for k in ("km_d", "cct_um") if k not in (topo or {})]
        if missing:
            raise ValueError(f"the topography lacks {', '.join(missing)} (give --eye or --km and"
                             " --cct, or a 'topography' block in the sequence file)")
        topo = SummaryTopography(
            keratometry=Keratometry.from_km_cylinder(float(topo["km_d"]),
                                                     float(topo.get("cylinder_d", 0.0)),
                                                     float(topo.get("flat_axis_deg", 0.0))),
            cct_um=float(topo["cct_um"]), posterior_radius_mm=topo.get("posterior_radius_mm"))
    choice = KeratometryInput(DEFAULT_KERATOMETRY if keratometry is None else keratometry)
    k_d, cct, ratio = geometry_of(topo, choice)
    if iop_mmhg is None:
        iop_mmhg = sequence.iop_mmhg
    d = sequence.resampled(est.positions_mm)
    out = estimate_from_deformation(d, sequence.times_ms, k_d, cct, ratio, iop_mmhg, est,
                                    allow_extrapolation, velocity_smoothing_frames)
    cyl = topo.keratometry.cylinder_d
    tolerance = (CYLINDER_TOLERANCE_D[choice.value] if cylinder_tolerance_d is None
                 else float(cylinder_tolerance_d))
    if cyl > tolerance:
        out["extrapolating"].append("cylinder_d")
        bias = CYLINDER_BIAS_PERCENT_PER_D[choice.value]
        warnings.warn(f"cylinder_d = {cyl:.3g} D exceeds {tolerance:g} D: the training eyes"
                      f" have no cylinder (with the {choice.value!r} keratometry input, per"
                      f" dioptre it moves C10 by up to {bias['c10_kpa']:g} % and k2 by up to"
                      f" {bias['k2']:g} %, validation/airpuff-cylinder): extrapolating",
                      ExtrapolationWarning, stacklevel=2)
    out["geometry"] |= {"keratometry": choice.value,
                        "topography_km_d": float(topo.keratometry.km_d),
                        "cylinder_d": float(topo.keratometry.cylinder_d),
                        "flat_axis_deg": float(topo.keratometry.flat_axis_deg)}
    return out
