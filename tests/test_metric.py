"""The feature-point metric (SPEC §2): definition, symmetry, left invariance, four-point reduction,
Cholesky isometry, and rejection of degenerate feature points."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from pipeline.errors import InputError
from pipeline.metric import Metric
from pipeline.se2 import compose, to_affine

#: Relative tolerance for identities that hold exactly in real arithmetic.
REL_TOL = 1e-9

SETTINGS = settings(derandomize=True, max_examples=100, deadline=None)
coord = st.floats(-10, 10, allow_nan=False)
pose = st.tuples(coord, coord, st.floats(-7, 7, allow_nan=False)).map(np.array)
point = st.tuples(coord, coord)


@st.composite
def metrics(draw):
    pts = np.array(draw(st.lists(point, min_size=3, max_size=7)))
    w = np.array(draw(st.lists(st.floats(0.1, 5), min_size=len(pts), max_size=len(pts))))
    h = np.c_[pts, np.ones(len(pts))]
    ev = np.linalg.eigvalsh((h * w[:, None]).T @ h)
    assume(ev[0] > 1e-6 * ev[-1])  # clearly not collinear
    return Metric.from_points(pts, w)


def close(a, b, scale):
    return np.all(np.abs(np.asarray(a) - np.asarray(b)) <= REL_TOL * scale)


@SETTINGS
@given(metrics(), pose, pose)
def test_distance_is_the_weighted_feature_point_sum_and_symmetric(m, p, q):
    d = m.distance(p, q)
    scale = 1 + float(m.distance_by_points(p, np.zeros(3)) + m.distance_by_points(q, np.zeros(3)))
    assert close(d, m.distance_by_points(p, q), scale)
    assert close(d, m.distance(q, p), scale)
    assert m.distance(p, p) <= REL_TOL * scale


@SETTINGS
@given(metrics(), pose, pose, pose)
def test_moving_the_world_frame_changes_no_distance(m, p, q, g):
    scale = 1 + float(m.distance_by_points(p, np.zeros(3)) + m.distance_by_points(q, np.zeros(3)))
    scale += float(m.distance_by_points(g, np.zeros(3)))
    assert close(m.distance(compose(g, p), compose(g, q)), m.distance(p, q), 3 * scale)


@SETTINGS
@given(metrics())
def test_four_equal_points_reproduce_the_gram_matrix(m):
    four = m.four_points()
    assert four.shape == (4, 2)
    m4 = Metric.from_points(four, np.full(4, m.mass / 4))
    assert np.allclose(m4.G, m.G, rtol=0, atol=REL_TOL * np.abs(m.G).max())


@SETTINGS
@given(metrics(), pose, pose)
def test_cholesky_coordinates_are_an_isometry(m, p, q):
    L = m.L
    assert np.allclose(L @ L.T, m.G, atol=REL_TOL * np.abs(m.G).max())
    assert np.allclose(L, np.tril(L))
    X, Y = to_affine(p), to_affine(q)
    # also general affine displacements (GA+(2), not only SE(2))
    Z = X + 0.3 * np.array([[1.0, -0.5, 0.2], [0.4, 2.0, -1.0]])
    scale = 1 + np.linalg.norm(m.coords(X)) + np.linalg.norm(m.coords(Y)) + np.linalg.norm(m.coords(Z))
    for A, B in ((X, Y), (X, Z), (Z, Y)):
        assert close(np.linalg.norm(m.coords(A) - m.coords(B)), m.distance_affine(A, B), scale)


@SETTINGS
@given(metrics(), pose, pose)
def test_embedding_is_euclidean_on_se2(m, p, q):
    scale = 1 + np.linalg.norm(m.embed(p)) + np.linalg.norm(m.embed(q))
    assert close(np.linalg.norm(m.embed(p) - m.embed(q)), m.distance(p, q), scale)


def test_mass_barycenter_polar_moment_of_a_known_set():
    m = Metric.from_points([[0, 0], [2, 0], [2, 2], [0, 2]], [1, 1, 1, 1])
    assert m.mass == 4
    assert np.allclose(m.barycenter, [1, 1])
    assert np.isclose(m.polar_moment, 4 * 2.0)
    assert np.isclose(m.scale, np.sqrt(2))
    # a pure rotation by π about the barycenter moves every point by 2·√2
    d = m.distance([0, 0, 0], [2, 2, np.pi])
    assert np.isclose(d, np.sqrt(4 * 8.0))


@pytest.mark.parametrize(
    "points, weights, field",
    [
        ([], None, "feature_points"),
        ([[0, 0], [1, 1], [2, 2]], None, "feature_points"),  # collinear
        ([[0, 0], [1, 1], [3, 3], [-2, -2]], None, "feature_points"),
        ([[1, 2]], None, "feature_points"),
        ([[0, 0], [1, 0], [np.nan, 1]], None, "feature_points"),
        ([[0, 0], [1, 0], [np.inf, 1]], None, "feature_points"),
        ([[0, 0, 0], [1, 0, 0]], None, "feature_points"),
        ("abc", None, "feature_points"),
        ([[0, 0], [1, 0], [0, 1]], [1, 1], "feature_weights"),
        ([[0, 0], [1, 0], [0, 1]], [1, -1, 1], "feature_weights"),
        ([[0, 0], [1, 0], [0, 1]], [1, np.nan, 1], "feature_weights"),
        ([[0, 0], [1, 0], [0, 1]], [0, 0, 1], "feature_points"),  # weight only on one point
        ([[0, 0], [1, 0], [0, 1]], [5e-324] * 3, "feature_weights"),  # (blamed the points before)
        ([[0, 0], [1, 0], [0, 1]], [0, 0, 0], "feature_weights"),
    ],
)
def test_degenerate_feature_points_are_rejected(points, weights, field):
    with pytest.raises(InputError) as e:
        Metric.from_points(points, weights)
    assert e.value.field == field
    assert field in str(e.value)


@pytest.mark.parametrize("unit", [1e-9, 1e-5, 1.0, 1e5, 1e9])
def test_the_shape_test_of_feature_points_does_not_depend_on_the_length_unit(unit):
    """A triangle is accepted and a line refused at every scale; so is the default square of a task
    1e-5 wide (the test on G's own eigenvalues, which mix lengths² with the weight, refused it)."""
    tri = np.array([[0.0, 0.0], [1.0, 0.2], [0.3, 0.8]])
    assert Metric.from_points(tri * unit).mass == 3
    with pytest.raises(InputError, match="collinear"):
        Metric.from_points(np.array([[0.0, 0.0], [1.0, 1.0], [3.0, 3.0 + 1e-12]]) * unit)
    poses = np.array([[0.0, 0.0, 0.0], [8.0, 1.0, 1.0], [3.0, 4.0, 2.0]]) * [unit, unit, 1.0]
    assert np.allclose(np.ptp(Metric.default_for(poses).points, axis=0), 2.0 * unit)
    # points far from the coupler origin for their spread: refused at every scale, saying how far
    with pytest.raises(InputError, match="from the coupler origin"):
        Metric.from_points((tri + 1e4) * unit)
    Metric.from_points((tri + 1e2) * unit)


def test_default_metric_is_a_square_scaled_to_the_targets():
    poses = np.array([[0, 0, 0], [8, 1, 1], [3, 4, 2.0]])
    m = Metric.default_for(poses)
    side = 0.25 * 8
    assert np.allclose(np.ptp(m.points, axis=0), [side, side])
    assert np.allclose(m.barycenter, [0, 0])
    # coincident positions: side a quarter of 1
    m1 = Metric.default_for(np.array([[1, 1, 0], [1, 1, 1], [1, 1, 2.0]]))
    assert np.allclose(np.ptp(m1.points, axis=0), [0.25, 0.25])


def test_one_heavy_weight_does_not_make_the_points_far_from_the_origin() -> None:
    """The spread that the distance from the coupler origin is measured against is the points', not
    their weighted scatter: weights 1, 1, 1e8 on a unit triangle (a point that dominates the metric)
    were refused as lying 20,000 spreads away."""
    m = Metric.from_points([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], [1.0, 1.0, 1e8])
    assert m.mass == pytest.approx(1e8 + 2)
