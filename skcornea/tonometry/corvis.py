r"""Reading a Corvis ST deformation sequence (the estimator's input), two documented formats.

What the estimator needs from the device is the inward deformation of the anterior corneal
edge along the horizontal meridian, per frame, relative to the first frame:
:math:`d_k(x_j) = -(z_k(x_j) - z_0(x_j))` [mm], at fixed image positions :math:`x_j` [mm]
(0 = the apex, + = the examiner's right), for the 140 frames at 4330 frames/s.  (Exporting
the edge profiles from the device's images is not part of this package.)

JSON
----
::

    {"format": "skcornea-corvis-sequence", "version": 1,
     "frame_rate_hz": 4330.0,                 # frames per second
     "positions_mm": [-4.0, -3.6, ..., 4.0],  # increasing, must cover the estimator's +-4 mm
     "deformation_mm": [[...], ...],          # n_frames rows of len(positions_mm) values
     "iop_mmhg": 16.0,                        # optional: a measured IOP (else wIOP, Eq. 1)
     "topography": {"km_d": 43.3, "cct_um": 545, "posterior_radius_mm": 6.3,  # optional;
                    "cylinder_d": 1.1, "flat_axis_deg": 171},  # K2 - K1 and the flat axis
     "note": "..."}                           # optional, free text

CSV
---
Optional metadata lines ``# key = value`` (``iop_mmhg``, ``km_d``, ``cct_um``,
``posterior_radius_mm``, ``cylinder_d``, ``flat_axis_deg``), then a header
``time_ms,<x_1>,<x_2>,...`` whose cells after the first are the positions [mm], then one row
per frame: its time [ms] and the deformations [mm].  The frame rate is the inverse of the
(uniform) time step.

Checks (:func:`read_sequence`): exactly :data:`~skcornea.tonometry.airpuff.CORVIS_FRAMES`
frames, a frame rate within 0.5 % of 4330 frames/s, uniform times, increasing positions,
finite values: otherwise ``ValueError`` naming the field, the value and what is allowed.
Frame 0 is subtracted (the deformation is relative to it).
"""

import csv
from dataclasses import dataclass, field
import io
import json
from pathlib import Path

import numpy as np

from skcornea.tonometry.airpuff import CORVIS_FRAME_RATE_HZ, CORVIS_FRAMES

__all__ = ["CorvisSequence", "read_sequence", "write_sequence_json", "sequence_from_result",
           "EXAMPLE_SEQUENCE_FILE", "FRAME_RATE_TOLERANCE", "TOPOGRAPHY_KEYS"]

TOPOGRAPHY_KEYS = ("km_d", "cct_um", "posterior_radius_mm", "cylinder_d", "flat_axis_deg")
"""The topography fields a sequence file may carry (all optional)."""

FRAME_RATE_TOLERANCE = 0.005
"""Accepted relative deviation of the frame rate from 4330 frames/s."""

EXAMPLE_SEQUENCE_FILE = Path(__file__).parent / "data" / "corvis_example.json"
"""A synthetic sequence: R13's Km and CCT (43.8 D, 565 um), Rp/Ra 0.81, C10 = 60 kPa, k1 = 110 kPa,
k2 = 500, IOP 15 mmHg, simulated on the finest level of the shipped multi-fidelity estimator
(0.5 mm, 2 stromal layers); the parameters are in its ``truth`` block (ignored by the reader).
Made by::

    from skcornea.tonometry.simset import SimulationSetOptions, sample_eye
    from skcornea.tonometry.airpuff import simulate_airpuff
    eye = sample_eye([60.0, 110.0, 500.0, 15.0, 43.8, 565.0, 0.81])  # R13: Km 43.8 D, CCT 565 um
    o = SimulationSetOptions(element_size_mm=0.5, divisions=2)
    r = simulate_airpuff(eye, o.model_options(), None, o.airpuff_options())
    seq = sequence_from_result(r, iop_mmhg=15.0, topography={"km_d": 43.8, "cct_um": 565.0,
                               "posterior_radius_mm": 0.81 * 337.5 / 43.8}, note="...")
    write_sequence_json(EXAMPLE_SEQUENCE_FILE, seq, extra={"truth": {...}})
"""


@dataclass(frozen=True)
class CorvisSequence:
    """A deformation sequence (module docstring).

    Attributes
    ----------
    times_ms : ndarray (n_frames,)
    positions_mm : ndarray (n_x,)
    deformation_mm : ndarray (n_frames, n_x)
    iop_mmhg : float or None
    topography : dict
        Optional ``km_d``, ``cct_um``, ``posterior_radius_mm``, ``cylinder_d`` (anterior
        K2 - K1 [D]), ``flat_axis_deg``.
    note : str
    """

    times_ms: np.ndarray
    positions_mm: np.ndarray
    deformation_mm: np.ndarray
    iop_mmhg: float = None
    topography: dict = field(default_factory=dict)
    note: str = ""

    def __post_init__(self):
        t = np.asarray(self.times_ms, dtype=float)
        x = np.asarray(self.positions_mm, dtype=float)
        d = np.asarray(self.deformation_mm, dtype=float)
        if t.ndim != 1 or len(t) != CORVIS_FRAMES:
            raise ValueError(f"the sequence has {t.size} frames: the Corvis ST records"
                             f" {CORVIS_FRAMES}")
        dt = np.diff(t)
        if np.any(dt <= 0) or np.ptp(dt) > 1e-3 * dt.mean():
            raise ValueError("times_ms must increase uniformly (one frame interval)")
        rate = 1e3 / dt.mean()
        if abs(rate / CORVIS_FRAME_RATE_HZ - 1.0) > FRAME_RATE_TOLERANCE:
            raise ValueError(f"frame_rate_hz = {rate:.6g}: the Corvis ST records"
                             f" {CORVIS_FRAME_RATE_HZ:g} frames/s (allowed within"
                             f" {100 * FRAME_RATE_TOLERANCE:g} %)")
        if x.ndim != 1 or len(x) < 3 or np.any(np.diff(x) <= 0):
            raise ValueError(f"positions_mm must be >= 3 increasing values; got {x.tolist()}")
        if d.shape != (len(t), len(x)):
            raise ValueError(f"deformation_mm has shape {d.shape}; expected (n_frames ="
                             f" {len(t)}, n_positions = {len(x)})")
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(x)) and np.all(np.isfinite(t))):
            raise ValueError("the sequence holds non-finite values")
        if self.iop_mmhg is not None and not (np.isfinite(self.iop_mmhg) and self.iop_mmhg > 0):
            raise ValueError(f"iop_mmhg = {self.iop_mmhg!r}: must be finite and > 0")
        object.__setattr__(self, "times_ms", t - t[0])
        object.__setattr__(self, "positions_mm", x)
        object.__setattr__(self, "deformation_mm", d - d[0])

    @property
    def frame_rate_hz(self):
        return 1e3 / np.diff(self.times_ms).mean()

    def resampled(self, positions_mm):
        """Deformation (n_frames, len(positions_mm)), linear interpolation in x.

        Raises ``ValueError`` if the positions leave the sequence's x range.
        """
        xs = np.asarray(positions_mm, dtype=float)
        lo, hi = self.positions_mm[0], self.positions_mm[-1]
        if xs.min() < lo - 1e-9 or xs.max() > hi + 1e-9:
            raise ValueError(f"positions_mm cover [{lo:.4g}, {hi:.4g}] mm; the estimator needs"
                             f" [{xs.min():.4g}, {xs.max():.4g}] mm")
        return np.array([np.interp(xs, self.positions_mm, row) for row in self.deformation_mm])


def _topography(meta, source):
    topo = {}
    for key in TOPOGRAPHY_KEYS:
        if meta.get(key) is not None:
            try:
                topo[key] = float(meta[key])
            except (TypeError, ValueError):
                raise ValueError(f"{source}: {key} = {meta[key]!r} is not a number") from None
    return topo


def read_sequence(path):
    """Read a :class:`CorvisSequence` from a ``.json`` or ``.csv`` file (module docstring)."""
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    if path.suffix.lower() == ".json":
        data = json.loads(text)
        if data.get("format") != "skcornea-corvis-sequence":
            raise ValueError(f"{path}: format = {data.get('format')!r}, expected"
                             " 'skcornea-corvis-sequence'")
        for key in ("frame_rate_hz", "positions_mm", "deformation_mm"):
            if key not in data:
                raise ValueError(f"{path}: missing field {key!r}")
        rate = float(data["frame_rate_hz"])
        if not (np.isfinite(rate) and rate > 0):
            raise ValueError(f"{path}: frame_rate_hz = {rate!r}: must be > 0")
        d = np.asarray(data["deformation_mm"], dtype=float)
        times = 1e3 * np.arange(d.shape[0]) / rate
        if abs(rate / CORVIS_FRAME_RATE_HZ - 1.0) > FRAME_RATE_TOLERANCE:
            raise ValueError(f"{path}: frame_rate_hz = {rate:g}: the Corvis ST records"
                             f" {CORVIS_FRAME_RATE_HZ:g} frames/s")
        topo = _topography(data.get("topography") or {}, path)
        return CorvisSequence(times, data["positions_mm"], d, data.get("iop_mmhg"), topo,
                              str(data.get("note", "")))
    if path.suffix.lower() == ".csv":
        meta, rows = {}, []
        for line in text.splitlines():
            s = line.strip()
            if s.startswith("#"):
                if "=" in s:
                    k, v = s[1:].split("=", 1)
                    meta[k.strip()] = v.strip()
            elif s:
                rows.append(s)
        table = list(csv.reader(io.StringIO("\n".join(rows))))
        if not table or table[0][0].strip() != "time_ms":
            raise ValueError(f"{path}: the header must start with 'time_ms'")
        try:
            x = [float(v) for v in table[0][1:]]
            body = np.array([[float(v) for v in r] for r in table[1:]])
        except ValueError as exc:
            raise ValueError(f"{path}: non-numeric cell ({exc})") from None
        if body.ndim != 2 or body.shape[1] != len(x) + 1:
            raise ValueError(f"{path}: every row needs time_ms and {len(x)} deformations")
        iop = meta.get("iop_mmhg")
        return CorvisSequence(body[:, 0], x, body[:, 1:], None if iop is None else float(iop),
                              _topography(meta, path), meta.get("note", ""))
    raise ValueError(f"{path}: unknown extension {path.suffix!r} (allowed: .json, .csv)")


def write_sequence_json(path, sequence, extra=None):
    """Write a :class:`CorvisSequence` in the JSON format (6 decimals, um/1000 resolution);
    ``extra``: more top-level fields (ignored by the reader)."""
    data = {"format": "skcornea-corvis-sequence", "version": 1,
            "frame_rate_hz": round(float(sequence.frame_rate_hz), 6),
            "positions_mm": [round(float(v), 6) for v in sequence.positions_mm],
            "deformation_mm": [[round(float(v), 6) for v in row]
                               for row in sequence.deformation_mm]}
    if sequence.iop_mmhg is not None:
        data["iop_mmhg"] = float(sequence.iop_mmhg)
    if sequence.topography:
        data["topography"] = sequence.topography
    if sequence.note:
        data["note"] = sequence.note
    data.update(extra or {})
    Path(path).write_text(json.dumps(data) + "\n", encoding="utf-8")
    return path


def sequence_from_result(result, positions_mm=None, iop_mmhg=None, topography=None, note=""):
    """The device-format :class:`CorvisSequence` of a simulated
    :class:`~skcornea.tonometry.airpuff.AirPuffResult` (anterior deformation at fixed
    positions, default the estimator's)."""
    from skcornea.tonometry.estimator import DEFAULT_POSITIONS_MM
    from skcornea.tonometry.rom import profile_deformation

    xs = DEFAULT_POSITIONS_MM if positions_mm is None else np.asarray(positions_mm, dtype=float)
    d = profile_deformation(result.anterior_x_mm, result.anterior_z_mm, xs)
    return CorvisSequence(result.times_ms, xs, d, iop_mmhg, dict(topography or {}), note)
