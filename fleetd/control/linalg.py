"""Small dense linear algebra and reductions for the control tick, without numpy's call overhead.

For the matrices of a tick (8 x 8 for four robots, 3 x 3 for a level over the rigid motions)
``numpy.linalg``'s Python wrappers cost more than the LAPACK work: measured on this machine,
``np.linalg.eigh`` of an 8 x 8 took 16.5 us against 6.2 us for the LAPACK gufunc it wraps, and
``np.linalg.solve`` 10.8 us against 3.6 us. These functions call the same gufuncs
(``numpy.linalg._umath_linalg``, the pinned numpy's) on float64 arrays, so the answers are the
same to the last bit (``tests/test_linalg.py``); when the gufuncs are missing (another numpy) or
their answer is not finite, they defer to ``numpy.linalg``, whose errors (``LinAlgError``) they
keep.

The reductions (:func:`vmax`, :func:`vmin`, :func:`all_finite`) exist for the same reason:
``a.max()`` of an 8-element array cost 1.5 us here, Python's ``max`` over ``a.tolist()`` 0.5 us.
A NaN anywhere (or both infinities) makes them return NaN, so that a test ``vmax(x) <= tol`` or
``vmin(x) >= -tol`` fails (the conservative answer) as the numpy comparison would.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fleetd.control.tasks.base import Array

try:  # numpy >= 2: the gufuncs behind numpy.linalg (private, hence the fallback)
    from numpy.linalg import _umath_linalg as _gufuncs

    _EIGH: Any = _gufuncs.eigh_lo
    _SOLVE1: Any = _gufuncs.solve1
    _SOLVE: Any = _gufuncs.solve
    _CHOLESKY: Any = _gufuncs.cholesky_lo
except (ImportError, AttributeError):  # pragma: no cover - another numpy
    _EIGH = _SOLVE1 = _SOLVE = _CHOLESKY = None


def _finite(a: Array) -> bool:
    # sum of a few numbers: NaN or inf anywhere makes it non-finite (inf - inf is NaN)
    s = float(a.sum()) if a.size > 64 else sum(a.tolist() if a.ndim == 1 else a.ravel().tolist())
    return s - s == 0.0


def eigh(a: Array) -> tuple[Array, Array]:
    """Eigenvalues (ascending) and eigenvectors of the symmetric ``a`` (lower triangle read).

    Same as ``np.linalg.eigh(a)`` for a float64 ``(k, k)`` array.

    Raises:
        numpy.linalg.LinAlgError: the eigenvalue computation did not converge.
    """
    if _EIGH is not None:
        with np.errstate(all="ignore"):
            lam, vec = _EIGH(a)
        if _finite(lam):
            return lam, vec
    lam, vec = np.linalg.eigh(a)
    return lam, vec


def solve(a: Array, b: Array) -> Array:
    """``a^-1 b`` for a square float64 ``a`` and ``b`` of shape ``(k,)`` or ``(k, q)``.

    Same as ``np.linalg.solve(a, b)``.

    Raises:
        numpy.linalg.LinAlgError: ``a`` is singular.
    """
    gufunc = _SOLVE1 if b.ndim == 1 else _SOLVE
    if gufunc is not None:
        with np.errstate(all="ignore"):
            x: Array = gufunc(a, b)
        if _finite(x):
            return x
    return np.asarray(np.linalg.solve(a, b), dtype=np.float64)


def cholesky(a: Array) -> Array:
    """Lower Cholesky factor of the symmetric positive definite float64 ``a``.

    Same as ``np.linalg.cholesky(a)``.

    Raises:
        numpy.linalg.LinAlgError: ``a`` is not positive definite.
    """
    if _CHOLESKY is not None:
        with np.errstate(all="ignore"):
            low: Array = _CHOLESKY(a)
        if _finite(low):
            return low
    return np.asarray(np.linalg.cholesky(a), dtype=np.float64)


_SMALL = 256
"""Up to this many elements the reductions go through Python lists."""


def _extreme(a: Array, pick: Any, large: Any) -> float:
    if a.size > _SMALL:
        return float(large(a))
    vals = a.tolist() if a.ndim == 1 else a.ravel().tolist()
    total = sum(vals)
    return float(total) if total != total else float(pick(vals))


def vmax(a: Array) -> float:
    """Largest element of the non-empty array ``a``; NaN when it holds a NaN (or +inf and -inf)."""
    return _extreme(a, max, np.max)


def vmin(a: Array) -> float:
    """Smallest element of the non-empty array ``a``; NaN when it holds a NaN (or +inf and -inf)."""
    return _extreme(a, min, np.min)


def all_finite(a: Array) -> bool:
    """Whether every element of ``a`` is finite (no NaN, no infinity); True when empty."""
    if a.size > _SMALL:
        return bool(np.isfinite(a).all())
    return _finite(a) or bool(np.isfinite(a).all())  # a finite sum can overflow to inf


__all__ = ["all_finite", "cholesky", "eigh", "solve", "vmax", "vmin"]
