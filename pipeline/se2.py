"""Planar poses as plain arrays (SPEC §1).

A pose is ``(x, y, θ)`` with θ in radians, counter-clockwise: it maps a point ``m`` of the coupler frame
to ``R(θ) m + (x, y)``. As an affine displacement it is the 2×3 matrix ``X = [R | t]``, a point of
GA⁺(2) ≅ R⁶. All functions take leading batch dimensions.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: A numpy array: float64 for poses, angles and lengths; complex128 for points written as x + iy.
Array = NDArray[Any]


def wrap(angle: ArrayLike) -> Array:
    """Wrap angles (any shape, radians) to the interval (−π, π]."""
    a = np.asarray(angle, dtype=float)
    w = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    return np.where(w <= -np.pi, w + 2.0 * np.pi, w)


def rotation(theta: ArrayLike) -> Array:
    """Rotation matrices, ``theta : (...)`` → ``(..., 2, 2)``."""
    t = np.asarray(theta, dtype=float)
    R = np.empty((*t.shape, 2, 2))
    R[..., 0, 0] = R[..., 1, 1] = np.cos(t)
    R[..., 1, 0] = np.sin(t)
    R[..., 0, 1] = -R[..., 1, 0]
    return R


def to_affine(poses: ArrayLike) -> Array:
    """Poses ``(..., 3)`` → affine displacements ``(..., 2, 3)`` = ``[R(θ) | t]``."""
    p = np.asarray(poses, dtype=float)
    X = np.empty((*p.shape[:-1], 2, 3))
    X[..., :2] = rotation(p[..., 2])
    X[..., :, 2] = p[..., :2]
    return X


def from_affine(X: ArrayLike) -> Array:
    """Affine displacements ``(..., 2, 3)`` that lie in SE(2) → poses ``(..., 3)``."""
    X = np.asarray(X, dtype=float)
    theta = np.arctan2(X[..., 1, 0], X[..., 0, 0])
    return np.concatenate([X[..., :, 2], theta[..., None]], axis=-1)


def compose(p: ArrayLike, q: ArrayLike) -> Array:
    """The pose ``p ∘ q`` (apply q, then p); ``(..., 3)`` each, broadcast."""
    p, q = np.asarray(p, dtype=float), np.asarray(q, dtype=float)
    t = apply(p, q[..., :2])
    return np.concatenate([t, wrap(p[..., 2] + q[..., 2])[..., None]], axis=-1)


def inverse(p: ArrayLike) -> Array:
    """The inverse pose: ``compose(inverse(p), p)`` is the identity. ``(..., 3)``."""
    p = np.asarray(p, dtype=float)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    x = -(c * p[..., 0] + s * p[..., 1])
    y = -(-s * p[..., 0] + c * p[..., 1])
    return np.stack([x, y, wrap(-p[..., 2])], axis=-1)


def apply(p: ArrayLike, points: ArrayLike) -> Array:
    """Map coupler-frame points ``(..., 2)`` to the world by poses ``(..., 3)`` (broadcast)."""
    p, m = np.asarray(p, dtype=float), np.asarray(points, dtype=float)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    x = c * m[..., 0] - s * m[..., 1] + p[..., 0]
    y = s * m[..., 0] + c * m[..., 1] + p[..., 1]
    return np.stack([x, y], axis=-1)


def angle_difference(a: ArrayLike, b: ArrayLike) -> Array:
    """``a − b`` wrapped to (−π, π]."""
    return wrap(np.asarray(a, dtype=float) - np.asarray(b, dtype=float))
