"""Unicycle kinematics, offset points and wheel speeds (eq. 3-6, 21).

Poses are arrays of shape ``(n, 3)``: robot centre ``x, y`` [m] and heading ``theta`` [rad], in
the world frame. Commands are ``(n, 2)``: ``v`` [m/s] and ``omega`` [rad/s]. Wheel speeds are
``(n, 2)``: ``left, right`` [rad/s]. Per-robot parameters (offset, wheel radius, track) are arrays
of shape ``(n,)`` so that a fleet may mix robot models.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def offset_points(poses: Array, offset: Array | float) -> Array:
    """Offset points ``p_i`` at distance ``l`` ahead of each robot centre (eq. 4).

    Args:
        poses: ``(n, 3)`` robot centre poses [m, m, rad].
        offset: ``l`` per robot, ``(n,)`` or scalar [m], > 0.

    Returns:
        ``(n, 2)`` offset points [m].
    """
    th = poses[:, 2]
    return poses[:, :2] + np.asarray(offset, dtype=float).reshape(-1, 1) * np.stack(
        [np.cos(th), np.sin(th)], axis=1
    )


def b_matrices(theta: Array, offset: Array | float) -> Array:
    """``B(theta_i)`` of eq. 5, mapping ``(v_i, omega_i)`` to the offset point velocity.

    Args:
        theta: ``(n,)`` headings [rad].
        offset: ``(n,)`` or scalar ``l`` [m].

    Returns:
        ``(n, 2, 2)`` matrices [-, m].
    """
    c, s = np.cos(theta), np.sin(theta)
    lv = np.broadcast_to(np.asarray(offset, dtype=float), theta.shape)
    out = np.empty((len(theta), 2, 2))
    out[:, 0, 0] = c
    out[:, 0, 1] = -lv * s
    out[:, 1, 0] = s
    out[:, 1, 1] = lv * c
    return out


def block_diag(blocks: Array) -> Array:
    """Block-diagonal matrix from ``(n, r, c)`` blocks, shape ``(n r, n c)``."""
    n, r, c = blocks.shape
    out = np.zeros((n, r, n, c))
    idx = np.arange(n)
    out[idx, :, idx, :] = blocks
    return out.reshape(n * r, n * c)


def jx(poses: Array, offset: Array | float) -> Array:
    """Block-diagonal ``J_x`` of eq. 6: ``v = J_x u`` with ``v`` the stacked offset velocities.

    Returns:
        ``(2n, 2n)`` matrix.
    """
    return block_diag(b_matrices(poses[:, 2], offset))


def wheel_matrix(wheel_radius: Array | float, track: Array | float) -> Array:
    """``(n, 2, 2)`` matrices mapping ``(v, omega)`` to ``(left, right)`` wheel speeds (eq. 21).

    ``omega_l = (v - b omega / 2) / r``, ``omega_r = (v + b omega / 2) / r``.

    Args:
        wheel_radius: ``r`` per robot [m].
        track: ``b``, the distance between the wheels, per robot [m].
    """
    r = np.atleast_1d(np.asarray(wheel_radius, dtype=float))
    b = np.broadcast_to(np.atleast_1d(np.asarray(track, dtype=float)), r.shape)
    out = np.empty((len(r), 2, 2))
    out[:, 0, 0] = 1.0 / r
    out[:, 0, 1] = -0.5 * b / r
    out[:, 1, 0] = 1.0 / r
    out[:, 1, 1] = 0.5 * b / r
    return out


def to_wheels(u: Array, wheel_radius: Array | float, track: Array | float) -> Array:
    """Wheel speeds ``(n, 2)`` [rad/s] from commands ``u`` ``(n, 2)`` [m/s, rad/s] (eq. 21)."""
    return np.einsum("nij,nj->ni", wheel_matrix(wheel_radius, track), u)


def from_wheels(w: Array, wheel_radius: Array | float, track: Array | float) -> Array:
    """Commands ``(n, 2)`` [m/s, rad/s] from wheel speeds ``w`` ``(n, 2)`` [rad/s]."""
    r = np.atleast_1d(np.asarray(wheel_radius, dtype=float))
    b = np.broadcast_to(np.atleast_1d(np.asarray(track, dtype=float)), r.shape)
    v = 0.5 * r * (w[:, 0] + w[:, 1])
    om = r * (w[:, 1] - w[:, 0]) / b
    return np.stack([v, om], axis=1)


def integrate_unicycle(poses: Array, u: Array, dt: float | Array) -> Array:
    """Exact integration of the unicycle (eq. 3) over ``dt`` with constant ``(v, omega)``.

    Arcs of a circle for ``omega != 0``, straight lines otherwise (series expansion near 0).

    Args:
        poses: ``(n, 3)`` [m, m, rad].
        u: ``(n, 2)`` [m/s, rad/s].
        dt: duration [s], one for all or ``(n,)``, one per robot.

    Returns:
        ``(n, 3)`` poses after ``dt``; headings wrapped to ``(-pi, pi]``.
    """
    x, y, th = poses[:, 0], poses[:, 1], poses[:, 2]
    v, om = u[:, 0], u[:, 1]
    dth = om * dt
    small = np.abs(dth) < 1e-6
    # sin(dth)/dth and (1 - cos(dth))/dth, with their series near 0.
    safe = np.where(small, 1.0, dth)
    s1 = np.where(small, 1.0 - dth**2 / 6.0, np.sin(safe) / safe)
    c1 = np.where(small, dth / 2.0 - dth**3 / 24.0, (1.0 - np.cos(safe)) / safe)
    ds = v * dt
    cx, sx = np.cos(th), np.sin(th)
    nx = x + ds * (cx * s1 - sx * c1)
    ny = y + ds * (sx * s1 + cx * c1)
    return np.stack([nx, ny, wrap_angle(th + dth)], axis=1)


def integrate_one(
    x: float, y: float, th: float, v: float, om: float, dt: float
) -> tuple[float, float, float]:
    """:func:`integrate_unicycle` for one pose ``x, y`` [m], ``th`` [rad], in scalars.

    ``v`` [m/s], ``om`` [rad/s] constant over ``dt`` [s]; the heading wrapped to ``(-pi, pi]``.
    The same formulas, in the same order, as the array version (a few microseconds instead of
    a dozen numpy calls, for the loops that integrate a handful of poses: the fake robot, the
    daemon's prediction); with the C library's ``sin`` and ``cos`` behind both, the results
    are the same bits.
    """
    dth = om * dt
    if abs(dth) < 1e-6:  # sin(dth)/dth and (1 - cos(dth))/dth by their series near 0
        s1, c1 = 1.0 - dth**2 / 6.0, dth / 2.0 - dth**3 / 24.0
    else:
        s1, c1 = math.sin(dth) / dth, (1.0 - math.cos(dth)) / dth
    ds = v * dt
    cx, sx = math.cos(th), math.sin(th)
    w = (th + dth + math.pi) % (2.0 * math.pi) - math.pi
    nx, ny = x + ds * (cx * s1 - sx * c1), y + ds * (sx * s1 + cx * c1)
    return nx, ny, math.pi if w == -math.pi else w


def wrap_angle(a: Array | float) -> Array:
    """Wrap angles to ``(-pi, pi]`` [rad]."""
    w = np.mod(np.asarray(a, dtype=float) + np.pi, 2.0 * np.pi) - np.pi
    return np.where(w == -np.pi, np.pi, w)
