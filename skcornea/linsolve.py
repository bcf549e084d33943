"""Sparse direct solution of the Newton systems.

Backends
--------
``"pardiso"``
    Intel MKL PARDISO, called through ctypes (pypardiso only locates the MKL library).  The
    symbolic analysis (fill-reducing ordering and symbolic factorisation, phase 11) is kept while
    the sparsity pattern is unchanged, so each Newton iteration pays a numeric factorisation
    (phase 22) and a solve (phase 33) only.  A symmetric matrix is factorised in symmetric
    positive definite mode (mtype 2, upper triangle), which on this machine took half the time
    and memory of the unsymmetric mode (mtype 11); if PARDISO reports the matrix is not positive
    definite the solver falls back to mtype 11.  In that mode PARDISO perturbs pivots below
    1e-13 of the largest instead of failing (MKL's default, iparm[9] = 13), so a singular matrix
    gives a large finite solution, not an error: the models check their rigid-body modes before
    any solve.  Each mode keeps its own analysis, so switching between them does not redo
    one; only the factor of the mode last used is kept in memory.
``"scipy"``
    SciPy's SuperLU, a fallback (15-40x slower on 3D P2 problems).

``"auto"`` takes PARDISO when MKL can be loaded, else SciPy.

PARDISO settings
----------------
:class:`PardisoSettings` starts from MKL's own defaults for the matrix type (``pardisoinit``)
and changes what it lists: zero-based indices (so no phase copies the pattern), the ordering,
and the iterative refinement of the solve phase, which MKL's defaults do at every solve (two
steps, each one more forward/backward substitution and a product with A) and which this
package does only where PARDISO perturbed pivots (never in SPD mode).  An optional
mixed-precision mode factorises in single precision and refines in double.  The settings used by
the solvers that a computation creates (e.g. :func:`skcornea.newton.solve`) can be changed for
a block with :func:`pardiso_settings`.  ``skcornea bench solver`` measures them.
"""

from contextlib import contextmanager
from contextvars import ContextVar
import ctypes
from ctypes.util import find_library
from dataclasses import dataclass
from functools import lru_cache
import glob
import logging
import os
import sys
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = ["DirectSolver", "LinearSolverError", "PardisoSettings", "pardiso_settings",
           "MKL_DEFAULTS", "ORDERINGS", "PRECISIONS"]

log = logging.getLogger(__name__)

BACKENDS = ("auto", "pardiso", "scipy")

ORDERINGS = {"nested-dissection": 2, "minimum-degree": 0, "parallel-nested-dissection": 3}
"""Fill-reducing orderings of PARDISO's analysis and their iparm[1] values: METIS nested
dissection, multiple minimum degree, OpenMP-parallel nested dissection (MKL's default)."""

PRECISIONS = ("double", "mixed")
"""Arithmetic of the PARDISO factorisation (see :class:`PardisoSettings`)."""

MAX_MIXED_STEPS = 30
"""Most refinement steps of one mixed-precision solve (each contracts the residual >= 2x)."""

MTYPE_SPD = 2
MTYPE_UNSYMMETRIC = 11

_PARDISO_ERRORS = {
    -1: "input inconsistent", -2: "not enough memory", -3: "reordering problem",
    -4: "zero pivot (numerical factorisation or iterative refinement problem)",
    -5: "unclassified internal error", -6: "reordering failed", -7: "diagonal matrix is singular",
    -8: "32-bit integer overflow", -9: "not enough memory for out-of-core",
    -10: "cannot open out-of-core files", -11: "out-of-core read/write error",
}


class LinearSolverError(RuntimeError):
    """The linear system could not be factorised or solved."""


class _RefinementStalled(LinearSolverError):
    """The mixed-precision refinement stopped contracting (handled by DirectSolver)."""


@dataclass(frozen=True)
class PardisoSettings:
    """Settings of the PARDISO backend (the rest are MKL's defaults, ``pardisoinit``).

    Attributes
    ----------
    ordering : str
        Fill-reducing ordering of the symbolic analysis, a key of :data:`ORDERINGS` (iparm[1]).
        Default ``"nested-dissection"`` (METIS); on one thread it gives the same factor as MKL's
        default ``"parallel-nested-dissection"``.  ``"minimum-degree"`` analyses faster but
        filled dome15's factor by 30 % and doubled its factorisation flops.
    refinement_steps : int
        Maximum number of iterative refinement steps of each solve (iparm[7]).  0 (default):
        PARDISO refines (two steps) only after it perturbed pivots of the factorisation, which
        happens in the unsymmetric mode only.  MKL's default is 2 at every solve: on dome15
        (SPD mode) that made the solve phase 2.7 times longer (0.17 of a factorisation against
        0.065, ``skcornea bench solver``) and left the relative linear residual where it was
        (1.8e-12 against 1.7e-12 without).  Newton's convergence is decided on the nonlinear
        residual, and the SPD solves are checked on their linear residual
        (:func:`skcornea.newton.solve`).
    precision : {"double", "mixed"}
        ``"double"`` (default): factorisation and solves in float64.  ``"mixed"``: factorise in
        single precision (iparm[27] = 1) and refine every solve in double precision,
        :math:`x \\leftarrow x + \\tilde A^{-1}(b - A x)` with the single-precision factor
        :math:`\\tilde A` and the float64 residual, until
        :math:`\\|b - A x\\| \\le` ``mixed_rtol`` :math:`\\|b\\|` (Moler, J ACM 14, 1967;
        Higham, Accuracy and Stability of Numerical Algorithms, 2002, ch. 12).  Each step
        contracts the error by about cond(A) times the single-precision unit roundoff (6e-8),
        so it needs cond(A) well below 1e7.  Where a step contracts the residual by less than
        half, the solver factorises the matrix again in double precision and stays there.
    mixed_rtol : float
        Relative linear residual the mixed-precision refinement stops at (default 1e-10).  The
        float64 factorisation reaches 1.7e-12 on dome15; the refinement stalls at about 2e-12
        there (the rounding of the float64 residual), so a tolerance at that level would
        always end in the fallback.
    """

    ordering: str = "nested-dissection"
    refinement_steps: int = 0
    precision: str = "double"
    mixed_rtol: float = 1e-10

    def __post_init__(self):
        if self.ordering not in ORDERINGS:
            raise ValueError(f"PardisoSettings.ordering = {self.ordering!r}: allowed"
                             f" {tuple(ORDERINGS)}")
        if not (isinstance(self.refinement_steps, (int, np.integer))
                and 0 <= self.refinement_steps <= 100):
            raise ValueError(f"PardisoSettings.refinement_steps = {self.refinement_steps!r}:"
                             " must be an integer in [0, 100]")
        if self.precision not in PRECISIONS:
            raise ValueError(f"PardisoSettings.precision = {self.precision!r}: allowed"
                             f" {PRECISIONS}")
        if not (np.isfinite(self.mixed_rtol) and 0.0 < self.mixed_rtol < 1.0):
            raise ValueError(f"PardisoSettings.mixed_rtol = {self.mixed_rtol!r}: must be in"
                             " (0, 1)")

    def iparm(self, mtype):
        """The 64 iparm values for matrix type ``mtype`` (MKL's defaults changed as listed)."""
        iparm = np.zeros(64, dtype=np.int32)
        pt = np.zeros(64, dtype=np.int64)
        _mkl().pardisoinit(pt.ctypes.data_as(ctypes.c_void_p), ctypes.byref(ctypes.c_int32(mtype)),
                           iparm.ctypes.data_as(ctypes.c_void_p))
        iparm[1] = ORDERINGS[self.ordering]
        iparm[7] = self.refinement_steps
        iparm[27] = 1 if self.precision == "mixed" else 0
        iparm[34] = 1  # zero-based ia, ja: the CSR arrays are passed as they are
        return iparm


MKL_DEFAULTS = PardisoSettings(ordering="parallel-nested-dissection", refinement_steps=2)
"""MKL's own defaults (``pardisoinit``), as this package used them before (for comparison)."""

_SETTINGS = ContextVar("skcornea_pardiso_settings", default=PardisoSettings())


@contextmanager
def pardiso_settings(settings):
    """Use ``settings`` in the :class:`DirectSolver` objects created inside the block.

    Computations create their solvers themselves (one per :func:`skcornea.newton.solve`);
    this sets the settings they get without passing them through.  The setting is a context
    variable: it holds in the calling thread (and asyncio task) only.

    Parameters
    ----------
    settings : PardisoSettings
    """
    if not isinstance(settings, PardisoSettings):
        raise TypeError(f"settings must be a PardisoSettings, not {type(settings).__name__}")
    token = _SETTINGS.set(settings)
    try:
        yield settings
    finally:
        _SETTINGS.reset(token)


def _mkl_rt_path():
    """Path of MKL's runtime library: ``PYPARDISO_MKL_RT``, ``sys.prefix/lib`` (where pip
    puts it) or the linker's search path; else where pypardiso finds it.

    pypardiso's own search walks ``sys.prefix`` recursively (0.5-1 s in this project's
    virtual environment), so it comes last.
    """
    path = os.environ.get("PYPARDISO_MKL_RT")
    if path:
        return path
    found = sorted(glob.glob(os.path.join(sys.prefix, "lib", "libmkl_rt.so*")), key=len)
    if found:
        return found[0]
    path = find_library("mkl_rt")
    if path:
        return path
    from pypardiso import PyPardisoSolver

    return PyPardisoSolver().libmkl._name


@lru_cache(maxsize=1)
def _mkl():
    """MKL's runtime library with the ``pardiso`` symbol typed.

    A ctypes library object of its own, so that pypardiso's argument types stay untouched.
    """
    lib = ctypes.CDLL(_mkl_rt_path())
    lib.pardiso.restype = None
    lib.pardiso.argtypes = [ctypes.c_void_p] * 16
    lib.pardisoinit.restype = None
    lib.pardisoinit.argtypes = [ctypes.c_void_p] * 3
    return lib


@lru_cache(maxsize=1)
def _pardiso_available():
    try:
        _mkl()
        return True
    except Exception:  # pragma: no cover - depends on the machine
        return False


def _int32_ptr(v):
    return ctypes.byref(ctypes.c_int32(v))


class _PardisoHandle:
    """One PARDISO instance: the analysis, factorisation and solves of one sparsity pattern.

    The one place of the package that calls MKL's ``pardiso`` (C interface, 32-bit integers).
    The pattern (zero-based ``indptr``, ``indices`` as int32) is copied once, at the analysis;
    the factorisation passes the matrix values without a copy where they are contiguous
    float64, and the solve writes into a new array.

    Parameters
    ----------
    A : scipy.sparse.csr_matrix
        Square, canonical (sorted indices, no duplicates); for ``mtype`` 2 the upper triangle
        with every diagonal entry stored.
    mtype : int
        PARDISO matrix type (2: SPD, 11: real unsymmetric).
    settings : PardisoSettings
    """

    def __init__(self, A, mtype, settings):
        n = A.shape[0]
        if A.nnz >= 2**31:
            raise LinearSolverError(f"PARDISO (32-bit indices): {A.nnz} non-zeros >= 2**31")
        self.n = n
        self.mtype = mtype
        self.indptr = np.ascontiguousarray(A.indptr, dtype=np.int32)
        self.indices = np.ascontiguousarray(A.indices, dtype=np.int32)
        self.iparm = settings.iparm(mtype)
        self.mixed = settings.precision == "mixed"
        self.mixed_rtol = settings.mixed_rtol
        self.matrix = None  # the float64 matrix of the last factorisation (mixed precision)
        self.mixed_steps = 0
        self.pt = np.zeros(64, dtype=np.int64)
        self.perm = np.zeros(1, dtype=np.int32)
        self.data = None
        self.analysed = False
        lengths = np.diff(self.indptr)
        if np.any(lengths == 0):
            raise LinearSolverError(f"row {int(np.argmin(lengths))} of the matrix is empty"
                                    " (singular matrix)")
        if mtype == MTYPE_SPD and not np.all(self.indices[self.indptr[:-1]] == np.arange(n)):
            row = int(np.argmin(self.indices[self.indptr[:-1]] == np.arange(n)))
            raise LinearSolverError(f"SPD mode needs the upper triangle with every diagonal"
                                    f" entry stored; row {row} has none")

    def same_pattern(self, A):
        return (A.shape[0] == self.n and np.array_equal(A.indptr, self.indptr)
                and np.array_equal(A.indices, self.indices))

    def _call(self, phase, data, b=None, x=None, nrhs=1):
        err = ctypes.c_int32(0)
        vp = ctypes.c_void_p
        dummy = self.perm  # b and x are not read in phases 11, 22, -1
        _mkl().pardiso(
            self.pt.ctypes.data_as(vp), _int32_ptr(1), _int32_ptr(1), _int32_ptr(self.mtype),
            _int32_ptr(phase), _int32_ptr(self.n), data.ctypes.data_as(vp),
            self.indptr.ctypes.data_as(vp), self.indices.ctypes.data_as(vp),
            self.perm.ctypes.data_as(vp), _int32_ptr(nrhs), self.iparm.ctypes.data_as(vp),
            _int32_ptr(0), (dummy if b is None else b).ctypes.data_as(vp),
            (dummy if x is None else x).ctypes.data_as(vp), ctypes.byref(err),
        )
        if err.value != 0:
            what = _PARDISO_ERRORS.get(err.value, "unknown error")
            raise LinearSolverError(f"PARDISO (mtype {self.mtype}, phase {phase}) failed:"
                                    f" error {err.value}, {what}")

    def analyse(self, data):
        """Symbolic analysis (phase 11); the unsymmetric mode's matching and scaling read the
        values ``data`` (float64, converted to the factor's precision)."""
        self.analysed = True  # also where a failed analysis left memory to release
        self._call(11, data.astype(np.float32) if self.mixed else data)

    def factorize(self, data):
        """Numeric factorisation of the values ``data`` (contiguous float64, pattern order)."""
        if self.mixed:
            self.matrix = sp.csr_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))
            data = data.astype(np.float32)
        self.data = data  # also where a failed factorisation left memory to release
        self._call(22, data)

    def _substitute(self, b):
        """Forward and backward substitution with the factor (phase 33), in its precision."""
        b = np.asfortranarray(b, dtype=self.data.dtype)
        x = np.zeros_like(b, order="F")
        self._call(33, self.data, b, x, nrhs=1 if b.ndim == 1 else b.shape[1])
        return x

    def _product(self, x):
        """A x in float64 (A symmetric from its upper triangle in SPD mode)."""
        M = self.matrix
        y = M @ x
        if self.mtype == MTYPE_SPD:
            diag = M.data[self.indptr[:-1]]
            y += M.T @ x - (diag * x.T).T
        return y

    def solve(self, b):
        """Solve with the factorisation; ``b`` of shape (n,) or (n, k), float64."""
        if not self.mixed:
            return self._substitute(b)
        b = np.asarray(b, dtype=np.float64)
        bnorm = np.linalg.norm(b, axis=0)
        x = np.zeros_like(b)
        r = b
        previous = np.inf
        self.mixed_steps = 0
        for _ in range(MAX_MIXED_STEPS):
            x = x + self._substitute(r).astype(np.float64)
            self.mixed_steps += 1
            r = b - self._product(x)
            rel = float(np.max(np.linalg.norm(r, axis=0) / np.where(bnorm > 0, bnorm, 1.0)))
            if rel <= self.mixed_rtol:
                return x
            if not np.isfinite(rel) or rel > 0.5 * previous:
                break
            previous = rel
        raise _RefinementStalled(f"mixed-precision refinement stalled at relative residual"
                                 f" {rel:.1e} after {self.mixed_steps} steps")

    @property
    def stats(self):
        """PARDISO's reports: factor non-zeros, factorisation Mflop, refinement steps done in
        the last solve and perturbed pivots of the last factorisation (iparm[17], [18], [6],
        [13])."""
        return {"factor_nonzeros": int(self.iparm[17]), "factorization_mflop": int(self.iparm[18]),
                "refinement_steps_done": int(self.iparm[6]),
                "perturbed_pivots": int(self.iparm[13]),
                "precision": "mixed" if self.mixed else "double",
                "mixed_refinement_steps": self.mixed_steps}

    def release_factor(self):
        """Release the numeric factor (phase 0); the analysis is kept."""
        if self.data is not None:
            self._call(0, self.data)
            self.data = None
            self.matrix = None

    def free(self):
        """Release all of PARDISO's memory of this instance (phase -1)."""
        if self.analysed:
            self.analysed = False
            self._call(-1, np.zeros(1))
        self.data = None


def _canonical(A):
    """A as CSR with sorted indices and no duplicates (a copy only when it is not)."""
    A = A.tocsr() if sp.issparse(A) else sp.csr_matrix(A)
    if not A.has_canonical_format:
        A = A.copy()
        A.sum_duplicates()
    return A


class DirectSolver:
    """Factorise-and-solve with reuse of the symbolic analysis.

    Parameters
    ----------
    backend : {"auto", "pardiso", "scipy"}
    settings : PardisoSettings, optional
        PARDISO settings (default: those of :func:`pardiso_settings`, else
        ``PardisoSettings()``).

    Attributes
    ----------
    timings, counts : dict
        Seconds spent in and number of calls of the ``analysis``, ``factorization`` and
        ``solve`` phases.
    stats : dict
        PARDISO's reports on the last factorisation and solve (see ``_PardisoHandle.stats``),
        with the matrix type ``mtype``; empty for SciPy.
    """

    def __init__(self, backend="auto", settings=None):
        if backend not in BACKENDS:
            raise ValueError(f"backend = {backend!r}: allowed {BACKENDS}")
        if settings is not None and not isinstance(settings, PardisoSettings):
            raise TypeError(f"settings must be a PardisoSettings, not {type(settings).__name__}")
        if backend == "auto":
            backend = "pardiso" if _pardiso_available() else "scipy"
        self.backend = backend
        self.settings = _SETTINGS.get() if settings is None else settings
        self.timings = {"analysis": 0.0, "factorization": 0.0, "solve": 0.0}
        self.counts = {"analysis": 0, "factorization": 0, "solve": 0}
        self._handles = {}  # mtype -> _PardisoHandle
        self._active = None
        self._lu = None

    @property
    def stats(self):
        if self._active is None:
            return {}
        return {"mtype": self._active.mtype, **self._active.stats}

    # --- PARDISO -------------------------------------------------------------------------
    def _pardiso_factorize(self, A, mtype):
        A = _canonical(A)
        data = np.ascontiguousarray(A.data, dtype=np.float64)
        h = self._handles.get(mtype)
        if h is None or not h.same_pattern(A):
            self._free(mtype)
            t0 = time.perf_counter()
            try:
                h = _PardisoHandle(A, mtype, self.settings)
                self._handles[mtype] = h
                h.analyse(data)
            except LinearSolverError:
                self._free(mtype)
                raise
            self.timings["analysis"] += time.perf_counter() - t0
            self.counts["analysis"] += 1
        if self._active is h:
            self._active = None
        t0 = time.perf_counter()
        # a failed factorisation (not positive definite) keeps the analysis for the next matrix
        h.factorize(data)
        self.timings["factorization"] += time.perf_counter() - t0
        self.counts["factorization"] += 1
        self._active = h
        for other in self._handles.values():
            if other is not h:
                other.release_factor()  # one factor in memory at a time

    def _to_double_precision(self):
        """Factorise the active matrix again in double precision, and the next ones too."""
        from dataclasses import replace

        h = self._active
        A, mtype = h.matrix, h.mtype
        self.settings = replace(self.settings, precision="double")
        self._free(mtype)
        self._pardiso_factorize(A, mtype)

    def _free(self, mtype):
        h = self._handles.pop(mtype, None)
        if self._active is h:
            self._active = None
        if h is not None:
            try:
                h.free()
            except LinearSolverError:  # pragma: no cover - nothing more can be done
                log.warning("PARDISO could not release its memory (mtype %d)", mtype)

    # --- public API ----------------------------------------------------------------------
    def factorize(self, A, symmetric=False, upper=None):
        """Factorise A (CSR).

        Parameters
        ----------
        A : scipy.sparse.csr_matrix
            The full matrix.
        symmetric : bool
            A is known to be symmetric: use the SPD mode of PARDISO (with fallback).
        upper : scipy.sparse.csr_matrix, optional
            The upper triangle of A (avoids recomputing it), used when ``symmetric``.
        """
        if self.backend == "pardiso":
            if symmetric:
                U = upper if upper is not None else sp.triu(A, format="csr")
                try:
                    self._pardiso_factorize(U, MTYPE_SPD)
                    return
                except LinearSolverError as err:
                    log.info("SPD factorisation failed (%s): falling back to mtype 11", err)
            self._pardiso_factorize(A, MTYPE_UNSYMMETRIC)
            return
        t0 = time.perf_counter()
        try:
            self._lu = spla.splu(A.tocsc())
        except RuntimeError as err:
            raise LinearSolverError(f"SuperLU failed: {err}") from err
        self.timings["factorization"] += time.perf_counter() - t0
        self.counts["factorization"] += 1

    def solve(self, b):
        """Solve with the last factorisation; ``b`` of shape (n,) or (n, k)."""
        t0 = time.perf_counter()
        if self.backend == "pardiso":
            if self._active is None:
                raise LinearSolverError("solve called before a successful factorize")
            try:
                x = self._active.solve(b)
            except _RefinementStalled as err:
                log.warning("%s: factorising in double precision from now on", err)
                self._to_double_precision()
                x = self._active.solve(b)
        else:
            if self._lu is None:
                raise LinearSolverError("solve called before a successful factorize")
            x = self._lu.solve(np.asarray(b, dtype=np.float64))
        self.timings["solve"] += time.perf_counter() - t0
        self.counts["solve"] += 1
        if not np.all(np.isfinite(x)):
            raise LinearSolverError("the solution of the linear system is not finite (singular matrix?)")
        return x

    def release(self):
        """Free the solver's internal memory (the analyses too)."""
        for mtype in list(self._handles):
            self._free(mtype)
        self._lu = None

    def __del__(self):  # pragma: no cover
        try:
            self.release()
        except Exception:
            pass
