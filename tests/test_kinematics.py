"""Unicycle kinematics, offset points and wheel maps (eq. 3-6, 21)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleetd.kinematics import (
    b_matrices,
    block_diag,
    from_wheels,
    integrate_one,
    integrate_unicycle,
    jx,
    offset_points,
    to_wheels,
    wheel_matrix,
    wrap_angle,
)
from tests.fleets import random_poses


def rk4(poses: np.ndarray, u: np.ndarray, dt: float, steps: int) -> np.ndarray:
    """Fine Runge-Kutta integration of eq. 3 (reference for the exact integrator)."""

    def f(p: np.ndarray) -> np.ndarray:
        return np.column_stack([u[:, 0] * np.cos(p[:, 2]), u[:, 0] * np.sin(p[:, 2]), u[:, 1]])

    p = poses.copy()
    h = dt / steps
    for _ in range(steps):
        k1 = f(p)
        k2 = f(p + 0.5 * h * k1)
        k3 = f(p + 0.5 * h * k2)
        k4 = f(p + h * k3)
        p = p + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return p


def test_offset_points_lie_ahead_of_the_centre() -> None:
    """p_i is at distance l from the centre along the heading (eq. 4)."""
    rng = np.random.default_rng(0)
    poses = random_poses(rng, 6)
    off = rng.uniform(0.1, 0.5, 6)
    p = offset_points(poses, off)
    d = p - poses[:, :2]
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), off, rtol=1e-12)
    np.testing.assert_allclose(np.arctan2(d[:, 1], d[:, 0]), wrap_angle(poses[:, 2]), atol=1e-12)


def test_b_matrix_is_the_derivative_of_the_offset_point() -> None:
    """B(theta) u equals the finite-difference rate of p_i under the unicycle (eq. 5)."""
    rng = np.random.default_rng(1)
    poses = random_poses(rng, 5)
    u = rng.normal(size=(5, 2))
    off = 0.3
    h = 1e-6
    fd = (
        offset_points(integrate_unicycle(poses, u, h), off)
        - offset_points(integrate_unicycle(poses, u, -h), off)
    ) / (2 * h)
    pred = np.einsum("nij,nj->ni", b_matrices(poses[:, 2], off), u)
    np.testing.assert_allclose(fd, pred, atol=1e-7)
    # J_x is the block-diagonal of the B blocks (eq. 6).
    np.testing.assert_allclose(jx(poses, off) @ u.ravel(), pred.ravel(), atol=1e-12)


def test_b_matrix_is_invertible_for_positive_offsets() -> None:
    """The determinant of B is l: the offset makes the map invertible (eq. 5)."""
    th = np.linspace(-3, 3, 7)
    dets = np.linalg.det(b_matrices(th, 0.25))
    np.testing.assert_allclose(dets, 0.25)


def test_block_diag_places_blocks_on_the_diagonal() -> None:
    """block_diag puts block i at rows/cols 2i..2i+1 and zeros elsewhere."""
    blocks = np.arange(12.0).reshape(3, 2, 2)
    m = block_diag(blocks)
    assert m.shape == (6, 6)
    for i in range(3):
        np.testing.assert_array_equal(m[2 * i : 2 * i + 2, 2 * i : 2 * i + 2], blocks[i])
    mask = np.kron(np.eye(3), np.ones((2, 2))) == 0
    assert np.all(m[mask] == 0)


def test_wheel_map_matches_eq21_and_round_trips() -> None:
    """to_wheels is eq. 21, from_wheels its inverse."""
    rng = np.random.default_rng(2)
    r, b = 0.165, 0.555
    u = rng.normal(size=(4, 2))
    w = to_wheels(u, r, b)
    np.testing.assert_allclose(w[:, 0], (u[:, 0] - 0.5 * b * u[:, 1]) / r)
    np.testing.assert_allclose(w[:, 1], (u[:, 0] + 0.5 * b * u[:, 1]) / r)
    np.testing.assert_allclose(from_wheels(w, r, b), u, atol=1e-12)
    mats = wheel_matrix(np.full(4, r), np.full(4, b))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", mats, u), w)


def test_integrate_unicycle_is_exact_for_constant_inputs() -> None:
    """The closed-form arcs match a fine Runge-Kutta integration, also for omega near 0."""
    rng = np.random.default_rng(3)
    poses = random_poses(rng, 6)
    u = rng.normal(size=(6, 2))
    u[0, 1] = 0.0
    u[1, 1] = 1e-9
    ref = rk4(poses, u, 0.5, 500)
    got = integrate_unicycle(poses, u, 0.5)
    np.testing.assert_allclose(got[:, :2], ref[:, :2], atol=1e-10)
    np.testing.assert_allclose(wrap_angle(got[:, 2] - ref[:, 2]), 0.0, atol=1e-9)


def test_integrate_unicycle_composes() -> None:
    """Two half steps equal one full step (exactness, not a first-order scheme)."""
    rng = np.random.default_rng(4)
    poses = random_poses(rng, 5)
    u = rng.normal(size=(5, 2)) * 2
    one = integrate_unicycle(poses, u, 0.2)
    two = integrate_unicycle(integrate_unicycle(poses, u, 0.1), u, 0.1)
    np.testing.assert_allclose(one[:, :2], two[:, :2], atol=1e-12)
    np.testing.assert_allclose(wrap_angle(one[:, 2] - two[:, 2]), 0.0, atol=1e-12)


@pytest.mark.parametrize(
    ("angle", "wrapped"),
    [
        (math.pi, math.pi),
        (-math.pi, math.pi),
        (3 * math.pi, math.pi),
        (0.5, 0.5),
        (-0.5, -0.5),
        (2 * math.pi + 0.25, 0.25),
        (-2 * math.pi - 0.25, -0.25),
    ],
)
def test_wrap_angle_maps_to_half_open_interval(angle: float, wrapped: float) -> None:
    """wrap_angle lands in (-pi, pi], -pi going to +pi."""
    assert float(wrap_angle(angle)) == pytest.approx(wrapped, abs=1e-12)


def test_integrate_unicycle_takes_one_duration_per_robot() -> None:
    """``dt`` as an ``(n,)`` array integrates each robot over its own duration."""
    rng = np.random.default_rng(5)
    poses = rng.normal(0.0, 1.0, (5, 3))
    u = rng.normal(0.0, 1.0, (5, 2))
    u[2, 1] = 0.0  # a straight line among arcs
    dt = np.array([0.0, 0.01, 0.02, 0.5, 1e-9])
    both = integrate_unicycle(poses, u, dt)
    for i in range(5):
        one = integrate_unicycle(poses[i : i + 1], u[i : i + 1], float(dt[i]))
        np.testing.assert_allclose(both[i], one[0], rtol=0.0, atol=1e-15)


def test_integrate_one_is_integrate_unicycle_in_scalars() -> None:
    """integrate_one gives integrate_unicycle's bits: arcs, lines, tiny turns, wrapped headings."""
    rng = np.random.default_rng(24)
    n = 4000
    poses = np.column_stack([rng.uniform(-20, 20, n), rng.uniform(-20, 20, n),
                             rng.uniform(-math.pi, math.pi, n)])
    poses[:50, 2] = math.pi  # on the wrap
    u = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-3, 3, n)])
    u[50:400, 1] = rng.uniform(-1e-5, 1e-5, 350)  # the series near a straight line
    u[400:450, 1] = 0.0
    dt = rng.uniform(0.0, 0.3, n)
    want = integrate_unicycle(poses, u, dt)
    got = np.array([integrate_one(*poses[i], *u[i], dt[i]) for i in range(n)])
    assert got.tobytes() == want.tobytes()
