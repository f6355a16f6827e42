"""Poses as arrays: the group laws of SE(2) and angle wrapping (property tests, derandomised)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pipeline.se2 import angle_difference, apply, compose, from_affine, inverse, rotation, to_affine, wrap

#: Absolute tolerance for laws that hold exactly in real arithmetic (poses of size ≲ 100).
LAW_TOL = 1e-9

coord = st.floats(-100, 100, allow_nan=False)
angle = st.floats(-50, 50, allow_nan=False)
pose = st.tuples(coord, coord, angle).map(np.array)
SETTINGS = settings(derandomize=True, max_examples=150, deadline=None)


def same_pose(p, q, tol=LAW_TOL):
    p, q = np.asarray(p), np.asarray(q)
    return np.allclose(p[..., :2], q[..., :2], atol=tol) and np.all(
        np.abs(angle_difference(p[..., 2], q[..., 2])) <= tol
    )


@SETTINGS
@given(pose, pose, pose)
def test_composition_is_associative(p, q, r):
    assert same_pose(compose(compose(p, q), r), compose(p, compose(q, r)))


@SETTINGS
@given(pose)
def test_inverse_gives_identity_on_both_sides(p):
    assert same_pose(compose(inverse(p), p), np.zeros(3))
    assert same_pose(compose(p, inverse(p)), np.zeros(3))
    assert same_pose(inverse(inverse(p)), p)


@SETTINGS
@given(pose, pose)
def test_inverse_of_composition_reverses_order(p, q):
    assert same_pose(inverse(compose(p, q)), compose(inverse(q), inverse(p)))


@SETTINGS
@given(pose, pose, st.tuples(coord, coord).map(np.array))
def test_apply_is_a_group_action_and_matches_the_affine_matrix(p, q, m):
    assert np.allclose(apply(compose(p, q), m), apply(p, apply(q, m)), atol=LAW_TOL)
    X = to_affine(p)
    assert np.allclose(X[:, :2] @ m + X[:, 2], apply(p, m), atol=LAW_TOL)
    assert same_pose(from_affine(X), p)


@SETTINGS
@given(arrays(np.float64, st.integers(1, 20), elements=st.floats(-1e4, 1e4, allow_nan=False)))
def test_wrap_lands_in_half_open_interval_and_keeps_the_angle(a):
    w = wrap(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    # same point on the circle: the difference is a multiple of 2π
    k = (a - w) / (2 * np.pi)
    assert np.allclose(k, np.round(k), atol=1e-9 * (1 + np.abs(a).max()))
    assert np.allclose(wrap(w), w, atol=0)


def test_wrap_boundaries():
    assert wrap(np.pi) == np.pi
    assert wrap(-np.pi) == np.pi
    assert wrap(3 * np.pi) == np.pi
    assert wrap(0.0) == 0.0
    assert wrap(np.array([2 * np.pi]))[0] == 0.0


def test_batches_broadcast():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(4, 5, 3))
    q = rng.normal(size=(5, 3))
    r = compose(p, q)
    assert r.shape == (4, 5, 3)
    assert same_pose(r[2, 3], compose(p[2, 3], q[3]))
    R = rotation(np.array([0.3, -1.2]))
    assert R.shape == (2, 2, 2)
    assert np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(2))
    assert np.allclose(np.linalg.det(R), 1.0)
