"""The two dense LAPACK calls of a large design, called so that they release the GIL.

NumPy's ``eigvals`` and SciPy's ``schur`` hold Python's global lock for the whole LAPACK
call (measured: two threads computing 450 × 450 eigenvalues took as long as one after the
other), so :mod:`dcmg.design.parallel` could not run them side by side. These call the same
routines of SciPy's LAPACK (``scipy.linalg.cython_lapack``: DGEEV for eigenvalues; DGEES
and DTRSEN for the ordered real Schur form) through ``ctypes``, which releases the lock
for the duration of a foreign call. The routines and their arguments are those SciPy's own
wrappers use, so the results agree with ``scipy.linalg`` to rounding (tests compare them).
"""

from __future__ import annotations

import ctypes

import numpy as np
import scipy.linalg.cython_lapack as _cython_lapack

from dcmg.physics.model import FloatArray

_P = ctypes.c_void_p
_capsule_name = ctypes.pythonapi.PyCapsule_GetName
_capsule_name.restype, _capsule_name.argtypes = ctypes.c_char_p, [ctypes.py_object]
_capsule_pointer = ctypes.pythonapi.PyCapsule_GetPointer
_capsule_pointer.restype, _capsule_pointer.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]


def _routine(name: str, n_args: int):
    """SciPy's LAPACK routine ``name`` as a ctypes function of ``n_args`` pointers."""
    capsule = _cython_lapack.__pyx_capi__[name]
    address = _capsule_pointer(capsule, _capsule_name(capsule))
    return ctypes.CFUNCTYPE(None, *([_P] * n_args))(address)


_dgeev = _routine("dgeev", 14)
_dgees = _routine("dgees", 15)
_dtrsen = _routine("dtrsen", 18)


class LapackError(np.linalg.LinAlgError):
    """A LAPACK routine returned INFO ≠ 0 (the QR algorithm did not converge, or the
    reordering of a Schur form failed)."""


def _int(value: int = 0) -> ctypes.c_int:
    return ctypes.c_int(value)


def _ref(x) -> _P:
    return ctypes.cast(ctypes.byref(x), _P)


def _ptr(a: np.ndarray) -> _P:
    return _P(a.ctypes.data)


def _square_finite(M: FloatArray, what: str) -> np.ndarray:
    """A Fortran-ordered copy of ``M``, which must be a finite real square matrix."""
    a = np.array(M, dtype=float, order="F", copy=True)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"{what}: expected a square matrix, found shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise LapackError(f"{what}: expected finite entries, found {int(np.sum(~np.isfinite(a)))} NaN or inf")
    return a


def eigenvalues(M: FloatArray) -> np.ndarray:
    """The eigenvalues of the real square matrix ``M`` (``numpy.linalg.eigvals``), GIL released."""
    a = _square_finite(M, "eigenvalues")
    n = a.shape[0]
    if n == 0:
        return np.zeros(0, dtype=complex)
    wr, wi = np.empty(n), np.empty(n)
    none = np.empty(1)
    N, ld, one = ctypes.c_char(b"N"), _int(n), _int(1)
    query, lwork, info = np.empty(1), _int(-1), _int()

    def call(work: np.ndarray) -> None:
        _dgeev(_ref(N), _ref(N), _ref(ld), _ptr(a), _ref(ld), _ptr(wr), _ptr(wi),
               _ptr(none), _ref(one), _ptr(none), _ref(one), _ptr(work), _ref(lwork), _ref(info))  # fmt: skip

    call(query)
    lwork.value = max(1, int(query[0]))
    call(np.empty(lwork.value))
    if info.value != 0:
        raise LapackError(f"DGEEV: INFO = {info.value} (expected 0) on a {n} × {n} matrix")
    return wr + 1j * wi


def schur_stable_first(H: FloatArray) -> tuple[FloatArray, FloatArray, int]:
    """(T, Z, k): the real Schur form H = Z T Zᵀ with the k eigenvalues of negative real
    part first (``scipy.linalg.schur(H, sort="lhp")``: DGEES, then DTRSEN and the recount
    DGEES does when it sorts), GIL released. Raises :class:`LapackError` where SciPy raises."""
    t = _square_finite(H, "Schur form")
    n = t.shape[0]
    if n == 0:
        return np.zeros((0, 0)), np.zeros((0, 0)), 0
    z = np.empty((n, n), order="F")
    wr, wi = np.empty(n), np.empty(n)
    V, N, ld, sdim, info = ctypes.c_char(b"V"), ctypes.c_char(b"N"), _int(n), _int(), _int()
    bwork = np.empty(1, dtype=np.intc)
    query, lwork = np.empty(1), _int(-1)

    def gees(work: np.ndarray) -> None:
        _dgees(_ref(V), _ref(N), None, _ref(ld), _ptr(t), _ref(ld), _ref(sdim), _ptr(wr), _ptr(wi),
               _ptr(z), _ref(ld), _ptr(work), _ref(lwork), _ptr(bwork), _ref(info))  # fmt: skip

    gees(query)
    lwork.value = max(1, int(query[0]))
    gees(np.empty(lwork.value))
    if info.value != 0:
        raise LapackError(f"DGEES: INFO = {info.value} (expected 0) on a {n} × {n} matrix")
    select = np.ascontiguousarray(wr < 0.0, dtype=np.intc)
    m, s, sep = _int(), ctypes.c_double(), ctypes.c_double()
    iwork, liwork = np.empty(1, dtype=np.intc), _int(1)
    query, lwork = np.empty(1), _int(-1)

    def trsen(work: np.ndarray) -> None:
        _dtrsen(_ref(N), _ref(V), _ptr(select), _ref(ld), _ptr(t), _ref(ld), _ptr(z), _ref(ld),
                _ptr(wr), _ptr(wi), _ref(m), _ref(s), _ref(sep), _ptr(work), _ref(lwork),
                _ptr(iwork), _ref(liwork), _ref(info))  # fmt: skip

    trsen(query)
    lwork.value = max(1, int(query[0]))
    trsen(np.empty(lwork.value))
    if info.value != 0:
        raise LapackError(f"DTRSEN: INFO = {info.value} (expected 0) reordering a {n} × {n} Schur form")
    # as DGEES does after DTRSEN: the reordered eigenvalues, selected again, must lead
    # (rounding can move one across the imaginary axis; DGEES's INFO = N + 2, where SciPy raises)
    again = wr < 0.0
    k = int(np.count_nonzero(again))
    if not np.all(again[:k]):
        raise LapackError(
            f"DGEES: the reordered Schur form of a {n} × {n} matrix does not lead with its {k} "
            "eigenvalues of negative real part (rounding moved one across the imaginary axis)"
        )
    return np.ascontiguousarray(t), np.ascontiguousarray(z), k
