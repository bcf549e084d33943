r"""The measurements and the treatment plan of one eye, as validated dataclasses.

Everything here speaks the clinic's units, written into the field names: powers in dioptres
(``_d``), lengths in mm (``_mm``) or micrometres (``_um``), pressures in mmHg (``_mmhg``), moduli
in kPa (``_kpa``), angles in degrees (``_deg``).  Conversion to the package's internal units (mm,
MPa) happens once, through :mod:`skcornea.units`, in the ``*_mm`` / ``*_mpa`` properties.

Every constructor validates its values: a bad value raises :class:`ValueError` whose message names
the field, the value and the allowed range.  The ranges are plausibility bounds for a human cornea
(or, where the issue tracker fixes them, those: CCT 350-750 um, axes in [0, 180)).

Conventions (``DESIGN.md``)
---------------------------
- Axes in degrees counter-clockwise from +x (examiner's right), TABO, ``0 <= axis < 180``.
  Positions of a hinge or an incision are directions, ``0 <= position < 360`` (90 = superior).
- Refraction in minus-cylinder form: sphere, cylinder <= 0, axis.
- Keratometry: K1 (flat) <= K2 (steep), with the flat meridian's axis (Pentacam convention);
  K [D] = 337.5 / R [mm].
- CCT is the Pentacam central thickness *including* the epithelium; how the load-bearing
  thickness is derived from it is a choice made in :mod:`skcornea.geometry`.

Population defaults (used only where a measurement is missing, and each one is a field that can
be overridden):

- anterior asphericity Q = -0.18 (p = 0.82) and posterior/anterior radius ratio 0.81 and
  posterior Q = -0.38 (p = 0.62): Dubbelman M, Weeber HA, van der Heijde RGL, Völker-Dieben HJ.
  Radius and asphericity of the posterior corneal surface determined by corrected Scheimpflug
  photography. Acta Ophthalmol Scand 2002;80:379-383 (83 eyes, 16-62 y).
- limbus (white-to-white) diameter 11.7 mm: Rüfer F, Schröder A, Erb C. White-to-white corneal
  diameter: normal values in healthy humans obtained with the Orbscan II topography system.
  Cornea 2005;24:259-261 (11.71 +- 0.42 mm).
"""

from __future__ import annotations

import csv
import math
import numbers
import warnings
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

import numpy as np

from skcornea import units

__all__ = [
    "Procedure",
    "EyeSide",
    "IOPMethod",
    "VolumetricEnergy",
    "ResidualStromalBedWarning",
    "Keratometry",
    "ElevationGrid",
    "ZernikeCoefficients",
    "SummaryTopography",
    "MapTopography",
    "IntraocularPressure",
    "HGOMaterial",
    "Refraction",
    "LasikFlap",
    "SmileCap",
    "TreatmentPlan",
    "Eye",
    "DEFAULT_ANTERIOR_Q",
    "DEFAULT_POSTERIOR_Q",
    "DEFAULT_POSTERIOR_TO_ANTERIOR_RADIUS_RATIO",
    "DEFAULT_LIMBUS_DIAMETER_MM",
    "DEFAULT_BULK_MODULUS_KPA",
    "RSB_WARNING_UM",
    "RSB_ERROR_UM",
]

# --------------------------------------------------------------------------- documented defaults
DEFAULT_ANTERIOR_Q = -0.18
"""Population anterior asphericity Q (p = 1 + Q = 0.82), Dubbelman et al. 2002."""
DEFAULT_POSTERIOR_Q = -0.38
"""Population posterior asphericity Q (p = 0.62), Dubbelman et al. 2002."""
DEFAULT_POSTERIOR_TO_ANTERIOR_RADIUS_RATIO = 0.81
"""Posterior/anterior apical radius ratio 0.81 +- 0.02, Dubbelman et al. 2002 (6.40/7.87 mm)."""
DEFAULT_LIMBUS_DIAMETER_MM = 11.7
"""Population white-to-white diameter 11.71 +- 0.42 mm, Rüfer et al. 2005."""
DEFAULT_BULK_MODULUS_KPA = 5000.0
"""Initial bulk modulus K = 2/D [kPa] of the volumetric energy.  The paper does not give D; 5 MPa
is the project's choice (the default of :meth:`skcornea.forms.hgo.HGOParameters.from_kpa`): with
the cohort's median C10 ~ 55 kPa (shear modulus mu = 2 C10 = 110 kPa) it gives an initial Poisson
ratio (3K - 2mu) / (2(3K + mu)) ~ 0.489, a quasi-incompressible stroma."""
RSB_WARNING_UM = 250.0
"""Residual stromal bed [um] below which a :class:`ResidualStromalBedWarning` is issued (the
common LASIK safety limit, Seiler et al. 1998 / Randleman et al. 2003)."""
RSB_ERROR_UM = 200.0
"""Residual stromal bed [um] below which :class:`Eye` refuses the plan unless
``allow_thin_rsb=True``."""


# --------------------------------------------------------------------------- enums
class Procedure(Enum):
    """Laser refractive procedure."""

    PRK = "PRK"
    """Photorefractive keratectomy: epithelium removed, stroma ablated from the surface."""
    LASIK = "LASIK"
    """Laser in-situ keratomileusis: hinged flap, ablation of the exposed bed."""
    SMILE = "SMILE"
    """Small-incision lenticule extraction: intrastromal lenticule removed through an incision."""


class EyeSide(Enum):
    """Which eye (oculus dexter / sinister)."""

    OD = "OD"
    OS = "OS"


class IOPMethod(Enum):
    """How the intraocular pressure was obtained."""

    WIOP = "wIOP"
    """The paper's Eq. (1) from the Corvis ST time of maximum apex velocity."""
    BIOP = "bIOP"
    """Corvis ST biomechanically corrected IOP."""
    GAT = "GAT"
    """Goldmann applanation tonometry."""
    OTHER = "other"


class VolumetricEnergy(Enum):
    """Volumetric part U(J) of the HGO energy; values are the names used by
    :mod:`skcornea.forms.volumetric`."""

    LOG = "log"
    """U = (1/D) (ln J)^2, the paper's Eq. (2)."""
    ABAQUS = "abaqus"
    """U = (1/D) ((J^2 - 1)/2 - ln J), Abaqus' and FEBio's default."""


class ResidualStromalBedWarning(UserWarning):
    """The planned residual stromal bed is below the safety limit :data:`RSB_WARNING_UM`."""


# --------------------------------------------------------------------------- validation helpers
def _range_text(lo, hi, lo_open, hi_open, unit):
    left = "(" if lo_open else "["
    right = ")" if hi_open else "]"
    lo_s = "-inf" if lo is None else f"{lo:g}"
    hi_s = "inf" if hi is None else f"{hi:g}"
    return f"{left}{lo_s}, {hi_s}{right}" + (f" {unit}" if unit else "")


def _real(owner, name, value, lo=None, hi=None, *, lo_open=False, hi_open=False, unit=""):
    """Return ``float(value)`` or raise ValueError naming ``owner.name``, value and range."""
    allowed = _range_text(lo, hi, lo_open, hi_open, unit)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{owner}.{name} = {value!r}: must be a real number in {allowed}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{owner}.{name} = {value!r}: must be finite, allowed range {allowed}")
    bad = (
        (lo is not None and (v < lo or (lo_open and v == lo)))
        or (hi is not None and (v > hi or (hi_open and v == hi)))
    )
    if bad:
        raise ValueError(f"{owner}.{name} = {value!r} is outside the allowed range {allowed}")
    return v


def _set_real(obj, name, *args, **kwargs):
    object.__setattr__(obj, name, _real(type(obj).__name__, name, getattr(obj, name), *args, **kwargs))


def _set_axis(obj, name):
    """Axis in degrees, 0 <= axis < 180."""
    _set_real(obj, name, 0.0, 180.0, hi_open=True, unit="deg")


def _set_position(obj, name):
    """Direction in degrees, 0 <= position < 360."""
    _set_real(obj, name, 0.0, 360.0, hi_open=True, unit="deg")


def _check_type(obj, name, types, allow_none=False):
    value = getattr(obj, name)
    if value is None and allow_none:
        return
    if not isinstance(value, types):
        names = types.__name__ if isinstance(types, type) else " | ".join(t.__name__ for t in types)
        raise ValueError(
            f"{type(obj).__name__}.{name} = {value!r}: must be {names}"
            + (" or None" if allow_none else "")
        )


def _enum(obj, name, enum_cls, allow_none=False):
    """Accept an enum member or its value (e.g. "LASIK"); store the member."""
    value = getattr(obj, name)
    if value is None and allow_none:
        return
    if isinstance(value, enum_cls):
        return
    try:
        member = enum_cls(value)
    except ValueError:
        allowed = ", ".join(repr(m.value) for m in enum_cls)
        raise ValueError(
            f"{type(obj).__name__}.{name} = {value!r}: must be a {enum_cls.__name__} ({allowed})"
        ) from None
    object.__setattr__(obj, name, member)


# --------------------------------------------------------------------------- topography
@dataclass(frozen=True)
class Keratometry:
    r"""Simulated keratometry (SimK) of a corneal surface.

    Parameters
    ----------
    k1_d : float
        Flat principal power K1 [D], in [30, 70].
    k2_d : float
        Steep principal power K2 [D], ``k1_d <= k2_d <= 70``.
    flat_axis_deg : float
        Axis of the flat meridian (where K1 is measured) [deg], in [0, 180).

    Notes
    -----
    K [D] = 337.5 / R [mm] (keratometric index 1.3375, the paper's Eq. 3); Km = (K1 + K2)/2 and
    the cylinder K2 - K1 >= 0 lies along the flat axis (Pentacam convention).
    """

    k1_d: float
    k2_d: float
    flat_axis_deg: float

    def __post_init__(self):
        _set_real(self, "k1_d", 30.0, 70.0, unit="D")
        _set_real(self, "k2_d", 30.0, 70.0, unit="D")
        if self.k2_d < self.k1_d:
            raise ValueError(
                f"Keratometry.k2_d = {self.k2_d!r} must be >= k1_d = {self.k1_d!r} "
                "(K1 is the flat, K2 the steep meridian)"
            )
        _set_axis(self, "flat_axis_deg")

    @classmethod
    def from_km_cylinder(cls, km_d, cylinder_d, flat_axis_deg):
        """From mean power Km [D], cylinder K2 - K1 >= 0 [D] and the flat axis [deg]."""
        km = _real("Keratometry", "km_d", km_d, 30.0, 70.0, unit="D")
        cyl = _real("Keratometry", "cylinder_d", cylinder_d, 0.0, 20.0, unit="D")
        return cls(km - 0.5 * cyl, km + 0.5 * cyl, flat_axis_deg)

    @property
    def km_d(self):
        """Mean power Km = (K1 + K2)/2 [D]."""
        return 0.5 * (self.k1_d + self.k2_d)

    @property
    def cylinder_d(self):
        """Keratometric cylinder K2 - K1 >= 0 [D], along :attr:`flat_axis_deg`."""
        return self.k2_d - self.k1_d

    def meridian_power_d(self, meridian_deg):
        r"""Power of the meridian at ``meridian_deg`` [D], the sphero-cylinder's meridional
        power (textbook; e.g. Keating, *Geometric, Physical, and Visual Optics*):

        .. math:: K(\theta) = K_1 + (K_2 - K_1) \sin^2(\theta - \alpha_{flat}).
        """
        return self.k1_d + self.cylinder_d * np.sin(np.radians(meridian_deg
                                                               - self.flat_axis_deg)) ** 2

    @property
    def steep_axis_deg(self):
        """Axis of the steep meridian [deg], in [0, 180)."""
        return (self.flat_axis_deg + 90.0) % 180.0

    @property
    def flat_radius_mm(self):
        """Apical radius of the flat meridian, 337.5 / K1 [mm]."""
        return units.power_d_to_radius_mm(self.k1_d)

    @property
    def steep_radius_mm(self):
        """Apical radius of the steep meridian, 337.5 / K2 [mm]."""
        return units.power_d_to_radius_mm(self.k2_d)


@dataclass(frozen=True, eq=False)
class ElevationGrid:
    r"""A corneal surface as heights on a rectangular grid.

    Parameters
    ----------
    x_mm : array (nx,)
        Strictly increasing x coordinates [mm] (+x examiner's right).
    y_mm : array (ny,)
        Strictly increasing y coordinates [mm] (+y superior).
    z_mm : array (ny, nx)
        Height ``z_mm[i, j]`` of the surface at ``(x_mm[j], y_mm[i])`` [mm], +z anterior, NaN
        where the device did not measure.  Only the shape matters: the geometry translates the
        surface so that it passes through its apex position (see :mod:`skcornea.geometry`).
    measured_diameter_mm : float or None
        Diameter of the centred disk that is trusted [mm]; beyond it the geometry extends the
        surface smoothly to the limbus.  None: the largest centred disk whose grid nodes are all
        finite (:attr:`finite_diameter_mm`).

    Notes
    -----
    CSV format (:meth:`from_csv`, :meth:`to_csv`): comma-separated, first row ``y_mm\x_mm``
    followed by the x coordinates [mm]; every further row a y coordinate [mm] followed by the
    heights z [mm] at that y; empty cells or ``nan`` where not measured.  The grid must contain
    x = 0 and y = 0 within its range (the map is centred on the corneal apex).  Converters from
    device exports (e.g. Pentacam elevation relative to a BFS in um) are not written yet.
    """

    x_mm: np.ndarray
    y_mm: np.ndarray
    z_mm: np.ndarray
    measured_diameter_mm: float | None = None

    def __post_init__(self):
        name = type(self).__name__
        x = np.array(self.x_mm, dtype=float)
        y = np.array(self.y_mm, dtype=float)
        z = np.array(self.z_mm, dtype=float)
        for label, arr in (("x_mm", x), ("y_mm", y)):
            if arr.ndim != 1 or arr.size < 4 or not np.all(np.isfinite(arr)):
                raise ValueError(f"{name}.{label}: must be a finite 1-D array of >= 4 values")
            if not np.all(np.diff(arr) > 0):
                raise ValueError(f"{name}.{label}: must be strictly increasing")
            if not (arr[0] < 0.0 < arr[-1]):
                raise ValueError(
                    f"{name}.{label} spans [{arr[0]:g}, {arr[-1]:g}] mm: must contain 0 inside"
                )
        if z.shape != (y.size, x.size):
            raise ValueError(f"{name}.z_mm has shape {z.shape}: must be (len(y_mm), len(x_mm)) "
                             f"= {(y.size, x.size)}")
        if np.any(np.isinf(z)):
            raise ValueError(f"{name}.z_mm: contains inf (use NaN for unmeasured points)")
        for arr in (x, y, z):
            arr.setflags(write=False)
        object.__setattr__(self, "x_mm", x)
        object.__setattr__(self, "y_mm", y)
        object.__setattr__(self, "z_mm", z)
        d_fin = self.finite_diameter_mm
        if d_fin <= 0:
            raise ValueError(f"{name}.z_mm: no finite heights around the centre")
        if self.measured_diameter_mm is not None:
            _set_real(self, "measured_diameter_mm", 0.0, d_fin, lo_open=True, unit="mm")

    @property
    def finite_diameter_mm(self):
        """Diameter [mm] of the largest centred disk in which every grid node is finite (bounded
        by the grid's extent)."""
        xx, yy = np.meshgrid(self.x_mm, self.y_mm)
        r = np.hypot(xx, yy)
        extent = min(-self.x_mm[0], self.x_mm[-1], -self.y_mm[0], self.y_mm[-1])
        bad = ~np.isfinite(self.z_mm)
        r_bad = r[bad].min() if bad.any() else np.inf
        return 2.0 * float(min(extent, r_bad))

    @property
    def trusted_diameter_mm(self):
        """:attr:`measured_diameter_mm` or, when None, :attr:`finite_diameter_mm`."""
        if self.measured_diameter_mm is None:
            return self.finite_diameter_mm
        return self.measured_diameter_mm

    @classmethod
    def from_csv(cls, path, measured_diameter_mm=None):
        """Read the CSV grid format described in the class notes."""
        with open(Path(path), newline="") as fh:
            rows = [r for r in csv.reader(fh) if r and any(c.strip() for c in r)]
        if len(rows) < 2:
            raise ValueError(f"ElevationGrid CSV {path}: needs a header row and data rows")

        def num(cell):
            cell = cell.strip()
            return float("nan") if cell == "" or cell.lower() == "nan" else float(cell)

        x = [float(c) for c in rows[0][1:]]
        y, z = [], []
        for r in rows[1:]:
            if len(r) != len(x) + 1:
                raise ValueError(
                    f"ElevationGrid CSV {path}: row y={r[0]} has {len(r) - 1} values, "
                    f"expected {len(x)}"
                )
            y.append(float(r[0]))
            z.append([num(c) for c in r[1:]])
        y = np.asarray(y)
        z = np.asarray(z)
        order = np.argsort(y)
        return cls(np.asarray(x), y[order], z[order], measured_diameter_mm)

    def to_csv(self, path):
        """Write the grid in the CSV format of :meth:`from_csv`."""
        with open(Path(path), "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["y_mm\\x_mm"] + [repr(float(v)) for v in self.x_mm])
            for yi, row in zip(self.y_mm, self.z_mm):
                w.writerow([repr(float(yi))] + ["" if not np.isfinite(v) else repr(float(v))
                                                 for v in row])


@dataclass(frozen=True)
class ZernikeCoefficients:
    r"""A corneal surface as Zernike coefficients (an input container).

    Parameters
    ----------
    coefficients_um : tuple of float
        Coefficients c_j [um] in OSA/ANSI single-index order j = (n (n + 2) + m) / 2
        (Thibos et al., J Refract Surg 2002;18:S652-S660), with the standard normalisation
        :math:`Z_n^m = N_n^m R_n^{|m|}(\rho) \cos(m\theta)` (m >= 0),
        :math:`N_n^m R_n^{|m|}(\rho) \sin(|m|\theta)` (m < 0),
        :math:`N_n^m = \sqrt{2(n+1)/(1+\delta_{m0})}`; theta counter-clockwise from +x.
    normalization_radius_mm : float
        Radius a [mm] of the unit disk, rho = r / a; also the radius of the trusted zone.
    base_radius_mm : float or None
        Apical radius [mm] of the base conic the coefficients are an elevation from (e.g. a
        best-fit sphere); None: the coefficients describe the whole height.
    base_q : float
        Asphericity of the base conic (0: sphere).

    Notes
    -----
    The surface is :math:`z(x, y) = z_\mathrm{base}(x, y) + 10^{-3} \sum_j c_j Z_j(x/a, y/a)` [mm],
    with elevation positive anterior (+z, towards the examiner, as in Pentacam's elevation maps);
    the geometry translates it to pass through its apex position.
    """

    coefficients_um: tuple
    normalization_radius_mm: float
    base_radius_mm: float | None = None
    base_q: float = 0.0

    def __post_init__(self):
        name = type(self).__name__
        try:
            c = tuple(float(v) for v in self.coefficients_um)
        except (TypeError, ValueError):
            raise ValueError(f"{name}.coefficients_um = {self.coefficients_um!r}: must be a "
                             "sequence of real numbers") from None
        if len(c) == 0 or not all(math.isfinite(v) for v in c):
            raise ValueError(f"{name}.coefficients_um: must be a non-empty sequence of finite "
                             "numbers")
        object.__setattr__(self, "coefficients_um", c)
        _set_real(self, "normalization_radius_mm", 0.5, 7.0, unit="mm")
        if self.base_radius_mm is not None:
            _set_real(self, "base_radius_mm", 4.0, 12.0, unit="mm")
        _set_real(self, "base_q", -2.0, 1.0)

    @property
    def trusted_diameter_mm(self):
        """Diameter of the zone the coefficients were fitted on, 2 a [mm]."""
        return 2.0 * self.normalization_radius_mm


@dataclass(frozen=True)
class SummaryTopography:
    r"""Topography given as summary values (what the cohort provides).

    Parameters
    ----------
    keratometry : Keratometry
        Anterior SimK (K1, K2, flat axis); the anterior surface is a biconic whose apical
        curvatures reproduce it exactly.
    cct_um : float
        Central corneal thickness including the epithelium [um], in [350, 750].
    anterior_q : float
        Anterior asphericity Q, in [-1.5, 1]; default :data:`DEFAULT_ANTERIOR_Q` (population).
    posterior_radius_mm : float or None
        Posterior apical radius of the flat meridian [mm], in [4, 9]; None: the population
        ratio :data:`DEFAULT_POSTERIOR_TO_ANTERIOR_RADIUS_RATIO` times the anterior radius of the
        mean power, 337.5 / Km.
    posterior_q : float
        Posterior asphericity Q, in [-2, 1]; default :data:`DEFAULT_POSTERIOR_Q` (population).
    posterior_toricity_mm : float
        Posterior flat minus steep apical radius [mm], in [0, 1.5]; default 0 (rotationally
        symmetric: the cohort has no posterior data).
    posterior_flat_axis_deg : float or None
        Axis of the posterior flat meridian [deg]; None: the anterior flat axis (the axes of both
        surfaces are practically the same, Dubbelman & van der Heijde, IOVS 2004;45:E-2870).
    limbus_diameter_mm : float
        Limbus (white-to-white) diameter [mm], in [9, 14]; default
        :data:`DEFAULT_LIMBUS_DIAMETER_MM` (population).
    """

    keratometry: Keratometry
    cct_um: float
    anterior_q: float = DEFAULT_ANTERIOR_Q
    posterior_radius_mm: float | None = None
    posterior_q: float = DEFAULT_POSTERIOR_Q
    posterior_toricity_mm: float = 0.0
    posterior_flat_axis_deg: float | None = None
    limbus_diameter_mm: float = DEFAULT_LIMBUS_DIAMETER_MM

    def __post_init__(self):
        _check_type(self, "keratometry", Keratometry)
        _set_real(self, "cct_um", 350.0, 750.0, unit="um")
        _set_real(self, "anterior_q", -1.5, 1.0)
        if self.posterior_radius_mm is not None:
            _set_real(self, "posterior_radius_mm", 4.0, 9.0, unit="mm")
        _set_real(self, "posterior_q", -2.0, 1.0)
        _set_real(self, "posterior_toricity_mm", 0.0, 1.5, unit="mm")
        if self.posterior_flat_axis_deg is not None:
            _set_axis(self, "posterior_flat_axis_deg")
        _set_real(self, "limbus_diameter_mm", 9.0, 14.0, unit="mm")
        if self.posterior_steep_radius_mm_resolved <= 0.5 * self.posterior_flat_radius_mm_resolved:
            raise ValueError(
                f"SummaryTopography.posterior_toricity_mm = {self.posterior_toricity_mm!r} "
                "leaves a posterior steep radius below half the flat one"
            )

    @property
    def cct_mm(self):
        """Central corneal thickness including the epithelium [mm]."""
        return units.um_to_mm(self.cct_um)

    @property
    def posterior_flat_radius_mm_resolved(self):
        """Posterior flat apical radius [mm]: the given one or the population default."""
        if self.posterior_radius_mm is not None:
            return self.posterior_radius_mm
        r_mean_ant = units.power_d_to_radius_mm(self.keratometry.km_d)
        return DEFAULT_POSTERIOR_TO_ANTERIOR_RADIUS_RATIO * r_mean_ant

    @property
    def posterior_steep_radius_mm_resolved(self):
        """Posterior steep apical radius [mm] = flat radius - toricity."""
        return self.posterior_flat_radius_mm_resolved - self.posterior_toricity_mm

    @property
    def posterior_flat_axis_deg_resolved(self):
        """Posterior flat axis [deg]: the given one or the anterior flat axis."""
        if self.posterior_flat_axis_deg is not None:
            return self.posterior_flat_axis_deg
        return self.keratometry.flat_axis_deg


@dataclass(frozen=True)
class MapTopography:
    """Topography given as anterior and posterior elevation maps.

    Parameters
    ----------
    anterior, posterior : ElevationGrid or ZernikeCoefficients
        The two surfaces.  Each map gives a shape only; the geometry places the anterior apex at
        the origin and the posterior centre at z = -CCT (less the epithelium option).
    cct_um : float
        Central corneal thickness including the epithelium [um], in [350, 750].
    keratometry : Keratometry or None
        The device's reported anterior SimK, kept for comparison (not used to build surfaces).
    limbus_diameter_mm : float
        Limbus diameter [mm], in [9, 14]; must exceed both maps' trusted zones.
    """

    anterior: ElevationGrid | ZernikeCoefficients
    posterior: ElevationGrid | ZernikeCoefficients
    cct_um: float
    keratometry: Keratometry | None = None
    limbus_diameter_mm: float = DEFAULT_LIMBUS_DIAMETER_MM

    def __post_init__(self):
        _check_type(self, "anterior", (ElevationGrid, ZernikeCoefficients))
        _check_type(self, "posterior", (ElevationGrid, ZernikeCoefficients))
        _set_real(self, "cct_um", 350.0, 750.0, unit="um")
        _check_type(self, "keratometry", Keratometry, allow_none=True)
        _set_real(self, "limbus_diameter_mm", 9.0, 14.0, unit="mm")

    @property
    def cct_mm(self):
        """Central corneal thickness including the epithelium [mm]."""
        return units.um_to_mm(self.cct_um)


# --------------------------------------------------------------------------- pressure, material
@dataclass(frozen=True)
class IntraocularPressure:
    """Intraocular pressure.

    Parameters
    ----------
    value_mmhg : float
        IOP [mmHg], in [4, 70].
    method : IOPMethod
        How it was obtained (default :attr:`IOPMethod.WIOP`, the paper's Eq. 1).
    """

    value_mmhg: float
    method: IOPMethod = IOPMethod.WIOP

    def __post_init__(self):
        _set_real(self, "value_mmhg", 4.0, 70.0, unit="mmHg")
        _enum(self, "method", IOPMethod)

    @property
    def value_mpa(self):
        """IOP [MPa]."""
        return units.mmhg_to_mpa(self.value_mmhg)


@dataclass(frozen=True)
class HGOMaterial:
    r"""Holzapfel-Gasser-Ogden parameters of the stroma (the paper's Eq. 2), clinical units.

    .. math:: \psi = C_{10}(\bar I_1 - 3) + \frac{k_1}{2k_2}\sum_{i=4,6}
              \left(e^{k_2(\bar I_i - 1)^2} - 1\right) + U(J)

    Parameters
    ----------
    c10_kpa : float
        Matrix parameter C10 [kPa], in (0, 1000].
    k1_kpa : float
        Fibre stiffness k1 [kPa], in [0, 10000].
    k2 : float
        Fibre nonlinearity k2 [-], in (0, 5000].
    volumetric : VolumetricEnergy
        Form of U(J); default :attr:`VolumetricEnergy.LOG`, the paper's Eq. (2).
    bulk_modulus_kpa : float
        Initial bulk modulus K = 2/D [kPa], in (0, 1e7]; default
        :data:`DEFAULT_BULK_MODULUS_KPA` (a project choice, the paper gives no D).
    """

    c10_kpa: float
    k1_kpa: float
    k2: float
    volumetric: VolumetricEnergy = VolumetricEnergy.LOG
    bulk_modulus_kpa: float = DEFAULT_BULK_MODULUS_KPA

    def __post_init__(self):
        _set_real(self, "c10_kpa", 0.0, 1000.0, lo_open=True, unit="kPa")
        _set_real(self, "k1_kpa", 0.0, 10000.0, unit="kPa")
        _set_real(self, "k2", 0.0, 5000.0, lo_open=True)
        _enum(self, "volumetric", VolumetricEnergy)
        _set_real(self, "bulk_modulus_kpa", 0.0, 1.0e7, lo_open=True, unit="kPa")

    @property
    def d_per_mpa(self):
        """Compressibility D = 2/K [1/MPa]."""
        return 2.0 / units.kpa_to_mpa(self.bulk_modulus_kpa)

    def to_forms(self):
        """The same parameters in MPa as :class:`skcornea.forms.hgo.HGOParameters`."""
        from skcornea.forms.hgo import HGOParameters

        return HGOParameters.from_kpa(
            self.c10_kpa, self.k1_kpa, self.k2, volumetric=self.volumetric.value,
            bulk_modulus_mpa=units.kpa_to_mpa(self.bulk_modulus_kpa),
        )


# --------------------------------------------------------------------------- treatment plan
@dataclass(frozen=True)
class Refraction:
    """Manifest refraction to correct, minus-cylinder form (S + C x axis).

    Parameters
    ----------
    sphere_d : float
        Sphere [D], in [-20, 10].
    cylinder_d : float
        Cylinder [D], in [-10, 0] (minus-cylinder form).
    axis_deg : float
        Cylinder axis [deg], in [0, 180).
    """

    sphere_d: float
    cylinder_d: float
    axis_deg: float

    def __post_init__(self):
        _set_real(self, "sphere_d", -20.0, 10.0, unit="D")
        _set_real(self, "cylinder_d", -10.0, 0.0, unit="D")
        _set_axis(self, "axis_deg")

    @property
    def spherical_equivalent_d(self):
        """SE = sphere + cylinder / 2 [D]."""
        return self.sphere_d + 0.5 * self.cylinder_d


@dataclass(frozen=True)
class LasikFlap:
    """LASIK flap.

    Parameters
    ----------
    diameter_mm : float
        Flap diameter [mm], in [6, 11].
    thickness_um : float
        Flap thickness [um], in [50, 250], measured from the anterior (epithelial) surface.
    hinge_length_mm : float
        Chord length of the uncut hinge [mm], in (0, diameter_mm).
    hinge_position_deg : float
        Direction of the hinge's midpoint from the centre [deg], in [0, 360) (90 = superior).
    """

    diameter_mm: float
    thickness_um: float
    hinge_length_mm: float
    hinge_position_deg: float

    def __post_init__(self):
        _set_real(self, "diameter_mm", 6.0, 11.0, unit="mm")
        _set_real(self, "thickness_um", 50.0, 250.0, unit="um")
        _set_real(self, "hinge_length_mm", 0.0, self.diameter_mm, lo_open=True, hi_open=True,
                  unit="mm")
        _set_position(self, "hinge_position_deg")


@dataclass(frozen=True)
class SmileCap:
    """SMILE cap, incision and lenticule settings.

    Parameters
    ----------
    diameter_mm : float
        Cap diameter [mm], in [5, 10].
    thickness_um : float
        Cap thickness [um], in [50, 250], from the anterior (epithelial) surface.
    incision_length_mm : float
        Arc length of the incision along the cap edge [mm], in (0, pi diameter_mm).
    incision_position_deg : float
        Direction of the incision's midpoint [deg], in [0, 360).
    lenticule_base_thickness_um : float
        Minimum lenticule thickness added to prevent rupture [um], in [0, 50]; default 15
        (the paper, after its ref. [31]).
    target_increase_fraction : float
        Fraction added to the dioptric target (nomogram), in [0, 0.5]; default 0.10 (the paper).
    """

    diameter_mm: float
    thickness_um: float
    incision_length_mm: float
    incision_position_deg: float
    lenticule_base_thickness_um: float = 15.0
    target_increase_fraction: float = 0.10

    def __post_init__(self):
        _set_real(self, "diameter_mm", 5.0, 10.0, unit="mm")
        _set_real(self, "thickness_um", 50.0, 250.0, unit="um")
        _set_real(self, "incision_length_mm", 0.0, math.pi * self.diameter_mm, lo_open=True,
                  hi_open=True, unit="mm")
        _set_position(self, "incision_position_deg")
        _set_real(self, "lenticule_base_thickness_um", 0.0, 50.0, unit="um")
        _set_real(self, "target_increase_fraction", 0.0, 0.5)


@dataclass(frozen=True)
class TreatmentPlan:
    """The surgical plan.

    Parameters
    ----------
    procedure : Procedure
        PRK, LASIK or SMILE (a member, or its name as a string).
    refraction : Refraction
        The refraction to correct.
    optical_zone_mm : float
        Optical zone diameter [mm], in [3, 10] (6.5 mm for the whole cohort).
    transition_zone_mm : float
        Radial width of the transition (blend) ring on each side of the optical zone [mm], in
        [0, 3]; the ablated (or lenticule) diameter is ``optical_zone_mm + 2 transition_zone_mm``.
        The paper gives "1.25" for PRK/LASIK (WaveLight EX500, 6.5 + 2 x 1.25 = 9.0 mm total
        ablation zone) and "0.1" for SMILE; reading it as a per-side width is our interpretation.
    cad_um : float or None
        Planned central ablation depth (SMILE: lenticule central thickness) [um], in (0, 300];
        None when the plan does not state it (the ablation module must then compute it).
    flap : LasikFlap or None
        Required for LASIK, None otherwise.
    cap : SmileCap or None
        Required for SMILE, None otherwise.
    """

    procedure: Procedure
    refraction: Refraction
    optical_zone_mm: float = 6.5
    transition_zone_mm: float = 1.25
    cad_um: float | None = None
    flap: LasikFlap | None = None
    cap: SmileCap | None = None

    def __post_init__(self):
        _enum(self, "procedure", Procedure)
        _check_type(self, "refraction", Refraction)
        _set_real(self, "optical_zone_mm", 3.0, 10.0, unit="mm")
        _set_real(self, "transition_zone_mm", 0.0, 3.0, unit="mm")
        if self.cad_um is not None:
            _set_real(self, "cad_um", 0.0, 300.0, lo_open=True, unit="um")
        _check_type(self, "flap", LasikFlap, allow_none=True)
        _check_type(self, "cap", SmileCap, allow_none=True)
        p = self.procedure
        if p is Procedure.LASIK and self.flap is None:
            raise ValueError("TreatmentPlan.flap = None: a LASIK plan needs a LasikFlap")
        if p is not Procedure.LASIK and self.flap is not None:
            raise ValueError(f"TreatmentPlan.flap = {self.flap!r}: only LASIK has a flap "
                             f"(procedure = {p.value})")
        if p is Procedure.SMILE and self.cap is None:
            raise ValueError("TreatmentPlan.cap = None: a SMILE plan needs a SmileCap")
        if p is not Procedure.SMILE and self.cap is not None:
            raise ValueError(f"TreatmentPlan.cap = {self.cap!r}: only SMILE has a cap "
                             f"(procedure = {p.value})")
        if self.flap is not None and self.optical_zone_mm >= self.flap.diameter_mm:
            raise ValueError(
                f"TreatmentPlan.optical_zone_mm = {self.optical_zone_mm!r} must be smaller than "
                f"the flap diameter {self.flap.diameter_mm!r} mm"
            )
        if self.cap is not None and self.ablation_diameter_mm >= self.cap.diameter_mm:
            raise ValueError(
                f"TreatmentPlan.optical_zone_mm + 2 transition_zone_mm = "
                f"{self.ablation_diameter_mm!r} mm: the lenticule must be smaller than the cap "
                f"diameter {self.cap.diameter_mm!r} mm"
            )

    @property
    def ablation_diameter_mm(self):
        """Total treated diameter, optical zone + 2 x transition width [mm]."""
        return self.optical_zone_mm + 2.0 * self.transition_zone_mm

    @property
    def interface_thickness_um(self):
        """Flap or cap thickness [um]; 0 for PRK."""
        if self.flap is not None:
            return self.flap.thickness_um
        if self.cap is not None:
            return self.cap.thickness_um
        return 0.0


# --------------------------------------------------------------------------- the eye
@dataclass(frozen=True)
class Eye:
    """One eye: its measurements, material, pressure and (optionally) its treatment plan.

    Parameters
    ----------
    eye_id : str
        Identifier (cohort ids are "R01" ... "R68").
    topography : SummaryTopography or MapTopography
        Pre-operative corneal shape and thickness.
    iop : IntraocularPressure
        Intraocular pressure.
    material : HGOMaterial
        Stromal HGO parameters.
    plan : TreatmentPlan or None
        The surgery, or None for an unoperated eye.
    side : EyeSide or None
        OD / OS; None where not reported (the cohort's paper does not report it).
    postop_keratometry : Keratometry or None
        Measured post-operative Pentacam SimK where known; None where not measured or withheld.
    paper_model_preop, paper_model_postop : Keratometry or None
        The paper's FE model SimK before / after surgery (its Tables 10-11), for comparison.
    allow_thin_rsb : bool
        Accept a residual stromal bed below :data:`RSB_ERROR_UM` (still warned).

    Notes
    -----
    The residual stromal bed is RSB = CCT - (flap or cap thickness) - CAD, with CCT including the
    epithelium: this reproduces the RSB column of the paper's Tables 2-4 for every cohort eye.
    Below :data:`RSB_WARNING_UM` a :class:`ResidualStromalBedWarning` is issued; below
    :data:`RSB_ERROR_UM` a ValueError unless ``allow_thin_rsb``; an RSB <= 0 (CAD deeper than the
    stroma under the flap/cap allows) is always an error.  The ablation zone must fit inside the
    limbus.
    """

    eye_id: str
    topography: SummaryTopography | MapTopography
    iop: IntraocularPressure
    material: HGOMaterial
    plan: TreatmentPlan | None = None
    side: EyeSide | None = None
    postop_keratometry: Keratometry | None = None
    paper_model_preop: Keratometry | None = None
    paper_model_postop: Keratometry | None = None
    allow_thin_rsb: bool = field(default=False, repr=False)

    def __post_init__(self):
        if not isinstance(self.eye_id, str) or not self.eye_id:
            raise ValueError(f"Eye.eye_id = {self.eye_id!r}: must be a non-empty string")
        _check_type(self, "topography", (SummaryTopography, MapTopography))
        _check_type(self, "iop", IntraocularPressure)
        _check_type(self, "material", HGOMaterial)
        _check_type(self, "plan", TreatmentPlan, allow_none=True)
        _enum(self, "side", EyeSide, allow_none=True)
        for name in ("postop_keratometry", "paper_model_preop", "paper_model_postop"):
            _check_type(self, name, Keratometry, allow_none=True)
        if self.plan is not None:
            self._check_plan_fits()

    def _check_plan_fits(self):
        plan, topo = self.plan, self.topography
        if plan.ablation_diameter_mm >= topo.limbus_diameter_mm:
            raise ValueError(
                f"TreatmentPlan.optical_zone_mm + 2 transition_zone_mm = "
                f"{plan.ablation_diameter_mm!r} mm is not inside the limbus "
                f"(limbus_diameter_mm = {topo.limbus_diameter_mm!r})"
            )
        for cut in (plan.flap, plan.cap):
            if cut is None:
                continue
            if cut.diameter_mm >= topo.limbus_diameter_mm:
                raise ValueError(
                    f"{type(cut).__name__}.diameter_mm = {cut.diameter_mm!r} mm is not inside "
                    f"the limbus (limbus_diameter_mm = {topo.limbus_diameter_mm!r})"
                )
        if plan.cad_um is not None:
            self.check_residual_bed(plan.cad_um, f"TreatmentPlan.cad_um = {plan.cad_um!r} um")

    def check_residual_bed(self, depth_um, what):
        """Check the bed left by a central ablation (lenticule) depth ``depth_um`` [um].

        ``what`` names the depth in the messages (the plan's CAD, or the depth an ablation
        profile computed where the plan gives none).  RSB = CCT - flap/cap - depth must be
        > 0, >= :data:`RSB_ERROR_UM` unless ``allow_thin_rsb``, and a
        :class:`ResidualStromalBedWarning` is issued below :data:`RSB_WARNING_UM`.
        """
        plan, topo = self.plan, self.topography
        rsb = topo.cct_um - plan.interface_thickness_um - float(depth_um)
        if rsb <= 0.0:
            raise ValueError(
                f"{what} is deeper than the stroma allows: "
                f"cct_um {topo.cct_um!r} - flap/cap {plan.interface_thickness_um!r} um leaves "
                f"an RSB of {rsb:.1f} um (must be > 0)"
            )
        if rsb < RSB_ERROR_UM and not self.allow_thin_rsb:
            raise ValueError(
                f"{what} leaves a residual stromal bed of "
                f"{rsb:.1f} um, below {RSB_ERROR_UM:g} um (pass allow_thin_rsb=True to accept)"
            )
        if rsb < RSB_WARNING_UM:
            warnings.warn(
                f"Eye {self.eye_id}: residual stromal bed {rsb:.1f} um is below the "
                f"{RSB_WARNING_UM:g} um safety limit",
                ResidualStromalBedWarning,
                stacklevel=4,
            )
        return rsb

    @property
    def residual_stromal_bed_um(self):
        """RSB = CCT - flap/cap thickness - CAD [um]; None without a plan or a CAD."""
        if self.plan is None or self.plan.cad_um is None:
            return None
        return self.topography.cct_um - self.plan.interface_thickness_um - self.plan.cad_um
