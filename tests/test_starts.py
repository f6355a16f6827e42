"""Initial four-bars (SPEC §4, last point): circle fits per dyad, generated and perturbed starts."""

from __future__ import annotations

import numpy as np
import pytest
from known import KNOWN, sampled_poses

from pipeline.closest import closest_poses
from pipeline.fourbar import Grashof
from pipeline.metric import Metric
from pipeline.se2 import apply
from pipeline.starts import (
    SEPARATION,
    candidate_dyads,
    fit_dyads,
    generated_start,
    perturbed_start,
    refine_dyads,
)
from pipeline.task import builtin_task_path, load_task

#: Exact data: fitted circles reproduce the known dyad to this relative precision.
FIT_TOL = 1e-9


@pytest.mark.parametrize("kind", list(KNOWN))
def test_the_circle_through_a_true_pivot_is_the_known_crank_and_follower(kind: Grashof) -> None:
    fb = KNOWN[kind]
    q = sampled_poses(fb, 9, 1)
    centres, radii, err = fit_dyads(q, fb.coupler)
    assert np.allclose(centres, fb.ground, atol=FIT_TOL * fb.size)
    assert np.allclose(radii, [fb.crank, fb.follower], rtol=FIT_TOL)
    assert np.all(err < FIT_TOL * fb.size)


def test_circle_fit_is_least_squares_for_noisy_images() -> None:
    """Against an independent fit: scipy's least squares on the geometric error, started from the
    algebraic fit; the refinement must reach the same (geometric) optimum for a fixed pivot."""
    from scipy.optimize import least_squares

    fb = KNOWN[Grashof.CRANK_ROCKER]
    rng = np.random.default_rng(3)
    q = sampled_poses(fb, 12, 2) + rng.normal(scale=0.01, size=(12, 3))
    m = np.array([[0.3, -0.2]])
    c0, r0, _ = fit_dyads(q, m)
    w = apply(q, m[0])
    sol = least_squares(lambda x: np.linalg.norm(w - x[:2], axis=1) - x[2], np.r_[c0[0], r0[0]])
    # the algebraic fit is close to the geometric one
    assert np.linalg.norm(c0[0] - sol.x[:2]) < 0.05 * fb.size
    # with the pivot kept, the refinement is that geometric fit
    m_kept, c1, r1, err1 = refine_dyads(q, m, c0, r0, move_pivot=False)
    assert np.array_equal(m_kept, m)
    assert np.allclose(np.r_[c1[0], r1[0]], sol.x, atol=1e-8 * fb.size)
    assert err1[0] == pytest.approx(np.sqrt(np.mean(sol.fun**2)), rel=1e-8)
    # refining with the pivot free too can only lower the geometric error
    _, _, _, err = refine_dyads(q, m, c0, r0)
    assert err[0] <= np.sqrt(np.mean(sol.fun**2)) + 1e-12


@pytest.mark.parametrize("kind", list(KNOWN))
def test_refinement_finds_the_known_dyad_from_a_nearby_pivot(kind: Grashof) -> None:
    fb = KNOWN[kind]
    q = sampled_poses(fb, 12, 4)
    piv = fb.coupler + 0.05 * fb.size * np.array([[1.0, -0.5], [-0.7, 0.4]])
    c, r, _ = fit_dyads(q, piv)
    piv2, c2, r2, err = refine_dyads(q, piv, c, r, iterations=30)
    assert np.allclose(piv2, fb.coupler, atol=1e-6 * fb.size)
    assert np.allclose(c2, fb.ground, atol=1e-6 * fb.size)
    assert np.all(err < 1e-8 * fb.size)


@pytest.mark.parametrize("kind", list(KNOWN))
def test_a_generated_start_assembles_near_every_target(kind: Grashof) -> None:
    q = sampled_poses(KNOWN[kind], 9, 6)
    metric = Metric.default_for(q)
    scale = float(np.max(np.ptp(q[:, :2], axis=0)))
    for seed in range(4):
        fb = generated_start(q, scale, np.random.default_rng(seed))
        assert fb.is_finite() and fb.coupler_length > 0 and fb.ground_length > 0
        cl = closest_poses(fb, q, metric)
        assert cl.assembled
        # every target has a pose of the start's motion within a fraction of the task's distance scale
        assert np.max(cl.distance) < 0.5 * np.sqrt(metric.mass) * scale


def test_generated_starts_depend_only_on_the_seed() -> None:
    q = sampled_poses(KNOWN[Grashof.NON_GRASHOF], 9, 6)
    a = generated_start(q, 3.0, np.random.default_rng(7))
    b = generated_start(q, 3.0, np.random.default_rng(7))
    c = generated_start(q, 3.0, np.random.default_rng(8))
    assert np.array_equal(a.params, b.params)
    assert not np.array_equal(a.params, c.params)


def test_generated_starts_explore_on_an_approximate_task() -> None:
    """The Hsieh task (no exact four-bar): every seed draws its own start, the first dyads differ
    from seed to seed (not always the best circle fit), the two dyads of a start are apart, and the
    best fits are drawn more often than the average candidate."""
    task = load_task(builtin_task_path("hsieh2017-9"))
    P, C, R, rel = candidate_dyads(task.poses, task.scale, np.random.default_rng(0))
    assert len(P) > 10 and np.all(np.diff(rel) >= 0)  # many distinct candidates, best first
    starts = [generated_start(task.poses, task.scale, np.random.default_rng(seed)) for seed in range(12)]
    firsts = {tuple(np.round(fb.coupler[0], 6)) for fb in starts}
    assert len(firsts) >= 6
    assert len({tuple(np.round(fb.params, 6)) for fb in starts}) == len(starts)
    for fb in starts:
        assert np.linalg.norm(fb.coupler[0] - fb.coupler[1]) >= SEPARATION * task.scale
        assert np.linalg.norm(fb.ground[0] - fb.ground[1]) >= SEPARATION * task.scale
    # the best candidate dyad (the thesis-like crank) is in many starts, but not in all
    best = P[0]
    with_best = sum(np.min(np.linalg.norm(fb.coupler - best, axis=1)) < 1e-3 * task.scale for fb in starts)
    assert 2 <= with_best < len(starts)


def test_a_perturbed_start_moves_each_parameter_by_at_most_the_fraction() -> None:
    fb = KNOWN[Grashof.DOUBLE_CRANK]
    rng = np.random.default_rng(0)
    for _ in range(20):
        p = perturbed_start(fb, rng, fraction=0.1)
        d = np.abs(p.params - fb.params)
        assert np.max(d) <= 0.1 * fb.size + 1e-12 and np.max(d) > 0
        assert p.crank > 0 and p.follower > 0


def test_poses_translating_along_a_line_fit_no_circle_and_still_give_a_start() -> None:
    """A pure translation along a line: every pivot's images are collinear, and for some pivots the
    circle fit's normal equations are exactly singular (numpy raised LinAlgError out of the
    synthesis); those fits are NaN, a pivot with a real circle beside them keeps its fit, and a start
    is still generated."""
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [2.0, 2.0, 0.0]])
    _, radii, _ = fit_dyads(poses, np.array([[0.0, 0.0]]))  # images (0, 0), (1, 1), (2, 2)
    assert np.isnan(radii[0])
    turning = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.5], [0.0, 0.0, 1.2]])  # about the origin
    centres, radii, _ = fit_dyads(turning, np.array([[0.0, 0.0], [1.0, 0.0]]))  # a fixed point, a circle
    assert np.isnan(radii[0]) and radii[1] == pytest.approx(1.0) and np.allclose(centres[1], 0.0, atol=1e-12)
    start = generated_start(poses, 2.0, np.random.default_rng(0))
    assert start.is_finite()
