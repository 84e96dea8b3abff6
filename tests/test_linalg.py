"""fleetd.control.linalg: the same answers and errors as numpy.linalg, without its overhead."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from fleetd.control import linalg


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(7)


@pytest.mark.parametrize("k", [2, 3, 8, 20])
def test_eigh_is_numpys(rng: np.random.Generator, k: int) -> None:
    a = rng.normal(size=(k, k))
    sym = a.T.dot(a)
    lam, vec = linalg.eigh(sym)
    ref_lam, ref_vec = np.linalg.eigh(sym)
    assert np.array_equal(lam, ref_lam)
    assert np.array_equal(vec, ref_vec)


@pytest.mark.parametrize("k", [3, 8, 14])
def test_solve_and_cholesky_are_numpys(rng: np.random.Generator, k: int) -> None:
    a = rng.normal(size=(k, k))
    spd = a.T.dot(a) + np.eye(k)
    b = rng.normal(size=k)
    many = rng.normal(size=(k, 3))
    assert np.array_equal(linalg.solve(a, b), np.linalg.solve(a, b))
    assert np.array_equal(linalg.solve(a, many), np.linalg.solve(a, many))
    assert np.array_equal(linalg.cholesky(spd), np.linalg.cholesky(spd))


def test_errors_are_numpys_and_silent() -> None:
    singular = np.array([[1.0, 2.0], [2.0, 4.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no RuntimeWarning from the raw gufunc
        with pytest.raises(np.linalg.LinAlgError):
            linalg.solve(singular, np.ones(2))
        with pytest.raises(np.linalg.LinAlgError):
            linalg.cholesky(-np.eye(3))
        with pytest.raises(np.linalg.LinAlgError):
            linalg.eigh(np.full((3, 3), np.nan))


def test_reductions_match_numpy(rng: np.random.Generator) -> None:
    for size in (1, 2, 8, 50, 300):  # both the list path and the numpy path (> 256)
        a = rng.normal(size=size)
        assert linalg.vmax(a) == a.max()
        assert linalg.vmin(a) == a.min()
        assert linalg.all_finite(a)
        m = a.reshape(1, -1)
        assert linalg.vmax(m) == a.max() and linalg.vmin(m) == a.min()


@pytest.mark.parametrize("size", [4, 300])
def test_a_nan_fails_every_comparison(size: int) -> None:
    for where in (0, size // 2, size - 1):  # wherever the NaN sits (Python's max is order-bound)
        a = np.zeros(size)
        a[where] = np.nan
        assert not linalg.vmax(a) <= 1.0
        assert not linalg.vmin(a) >= -1.0
        assert not linalg.all_finite(a)


def test_all_finite_edge_cases() -> None:
    assert linalg.all_finite(np.array([1e308, 1e308]))  # the sum overflows, the values do not
    assert not linalg.all_finite(np.array([1.0, math.inf]))
    assert not linalg.all_finite(np.array([math.inf, -math.inf]))
    assert linalg.all_finite(np.zeros((0, 2)))
    both = np.array([math.inf, -math.inf, 0.0])
    assert not linalg.vmax(both) <= 1.0
