"""The Gauss–Newton flow (SPEC §4): analytic rows against finite differences, recovery of known
four-bars from perturbed starts, step-size control, statuses."""

from __future__ import annotations

import numpy as np
import pytest
from known import KNOWN, dense_motion, sampled_poses

from pipeline.closest import closest_poses
from pipeline.evolution import Status, derivative_error, evolve, normal_rows
from pipeline.fourbar import FourBar, Grashof, configuration, loops
from pipeline.metric import Metric
from pipeline.se2 import to_affine
from pipeline.starts import perturbed_start

#: Recovery: metric RMS at most this fraction of the task scale (the issue's bar).
RECOVERY_TOL = 1e-9
#: Analytic rows against central differences (relative to the largest entry).
DERIVATIVE_TOL = 1e-6
#: Orthogonality and orthonormality of the normal bases.
ORTHO_TOL = 1e-6
#: Relative agreement of the objective's gradient with finite differences.
GRADIENT_TOL = 1e-5

HSIEH_LIKE = FourBar(np.array([[6.4, 7.26], [1.3, 11.5]]), np.array([[-0.46, -3.5], [-5.6, -9.0]]),
                     9.8, 7.0)


def _scale(q: np.ndarray) -> float:
    return float(np.max(np.ptp(q[:, :2], axis=0)))


def _noisy(fb: FourBar, n: int, seed: int, noise: float) -> np.ndarray:
    """Poses near the motion (so the closest poses are not the targets)."""
    q = sampled_poses(fb, n, seed)
    rng = np.random.default_rng(seed + 1)
    return q + noise * rng.normal(size=q.shape) * np.array([fb.size, fb.size, 1.0])


@pytest.mark.parametrize("kind", list(KNOWN))
def test_rows_equal_finite_differences_of_the_motion(kind: Grashof) -> None:
    fb = KNOWN[kind]
    q = _noisy(fb, 12, 3, 0.05)
    metric = Metric.default_for(q)
    cl = closest_poses(fb, q, metric)
    assert derivative_error(fb, cl, q, metric, _scale(q)) < DERIVATIVE_TOL


def test_rows_equal_finite_differences_near_a_dead_point() -> None:
    fb = KNOWN[Grashof.NON_GRASHOF]
    lp = loops(fb)[0]
    phi, sigma = lp.crank(np.array([1e-4, 0.5 - 1e-4, 0.25]))
    q = configuration(fb, phi, sigma).pose + np.array([0.01, -0.02, 0.03])
    metric = Metric.default_for(q)
    cl = closest_poses(fb, q, metric)
    assert derivative_error(fb, cl, q, metric, 4.0) < DERIVATIVE_TOL


@pytest.mark.parametrize("kind", list(KNOWN))
def test_normal_bases_are_orthonormal_and_orthogonal_to_the_motion(kind: Grashof) -> None:
    fb = KNOWN[kind]
    q = _noisy(fb, 8, 5, 0.05)
    metric = Metric.default_for(q)
    cl = closest_poses(fb, q, metric)
    _, _, Q = normal_rows(fb, cl.pose, q, metric)
    assert np.allclose(np.swapaxes(Q, 1, 2) @ Q, np.eye(5), atol=ORTHO_TOL)
    # tangent of the motion by central differences along the crank angle (interior targets only)
    eps = 1e-6
    yp = metric.coords(to_affine(configuration(fb, cl.crank_angle + eps, cl.sigma).pose))
    ym = metric.coords(to_affine(configuration(fb, cl.crank_angle - eps, cl.sigma).pose))
    tangent = (yp - ym) / (2 * eps)
    ok = np.all(np.isfinite(tangent), axis=1)
    t = tangent[ok] / np.linalg.norm(tangent[ok], axis=1, keepdims=True)
    assert np.max(np.abs(np.einsum("ni,nik->nk", t, Q[ok]))) < ORTHO_TOL
    # at an exact closest pose, q − p is normal: its component along the tangent vanishes
    diff = metric.coords(to_affine(q)) - metric.coords(to_affine(cl.pose))
    assert np.max(np.abs(np.einsum("ni,ni->n", t, diff[ok]))) < 1e-6 * _scale(q)


def test_rows_give_the_gradient_of_the_summed_squared_distances() -> None:
    """``∇_s Σ dist²(q_j, motion) = −2 Σ_j A_jᵀ b_j`` (envelope theorem), against finite differences of
    the objective computed with the global closest poses: the flow descends the real objective."""
    fb = HSIEH_LIKE
    from pipeline import load_task
    from pipeline.task import builtin_task_path

    task = load_task(builtin_task_path("hsieh2017-9"))
    cl = closest_poses(fb, task.poses, task.metric)
    A, b, _ = normal_rows(fb, cl.pose, task.poses, task.metric)
    grad = -2.0 * np.einsum("nk,nkl->l", b, A)
    eps = 1e-6
    fd = np.empty(10)
    for k in range(10):
        e = np.eye(10)[k] * eps
        fp = np.sum(closest_poses(FourBar.from_params(fb.params + e), task.poses, task.metric).distance**2)
        fm = np.sum(closest_poses(FourBar.from_params(fb.params - e), task.poses, task.metric).distance**2)
        fd[k] = (fp - fm) / (2 * eps)
    assert np.max(np.abs(grad - fd)) < GRADIENT_TOL * np.max(np.abs(fd))


def test_check_derivatives_records_the_error() -> None:
    fb = KNOWN[Grashof.CRANK_ROCKER]
    q = _noisy(fb, 9, 7, 0.02)
    res = evolve(fb, q, Metric.default_for(q), max_iterations=5, check_derivatives=True)
    assert res.derivative_error is not None and res.derivative_error < DERIVATIVE_TOL
    assert evolve(fb, q, Metric.default_for(q), max_iterations=2).derivative_error is None


#: Perturbed starts per recovery case, and the share of all of them that must recover. The flow is
#: local: a 10 % perturbation (of the linkage's size, so up to 40 % of a short crank) can change the
#: Grashof type, and then the evolution must cross a folding four-bar or ends in another minimum;
#: in a sweep of 90 such starts 83 recovered. Multi-start (test_synthesis) covers the rest.
PERTURBED_SEEDS = (0, 1, 2)
RECOVERY_SHARE = 0.85


def _recovered(res, fb: FourBar, q: np.ndarray, metric: Metric, scale: float) -> bool:
    """The fit is exact and (six or more poses: the four-bar is then unique) the motion is the known
    one: dense poses of the known circuit lie on the recovered motion. Five poses have several exact
    four-bars (pairs of Burmester points), so only the fit is checked there."""
    if not res.residual <= RECOVERY_TOL * scale:
        return False
    if len(q) <= 5:
        return True
    return bool(np.max(closest_poses(res.fourbar, dense_motion(fb), metric).distance) <= 1e-6 * scale)


def test_recovery_from_starts_perturbed_by_ten_percent() -> None:
    outcomes = {}
    for kind, fb in KNOWN.items():
        for n in (5, 9, 20):
            q = sampled_poses(fb, n, seed=n)
            metric = Metric.default_for(q)
            scale = _scale(q)
            for sd in PERTURBED_SEEDS:
                start = perturbed_start(fb, np.random.default_rng(1000 * sd + n), fraction=0.1)
                assert np.max(np.abs(start.params - fb.params)) > 0.05 * fb.size  # really perturbed
                res = evolve(start, q, metric, scale=scale)
                ok = _recovered(res, fb, q, metric, scale)
                assert not ok or res.status == Status.CONVERGED
                outcomes[(str(kind), n, sd)] = ok
    share = np.mean(list(outcomes.values()))
    failed = [k for k, v in outcomes.items() if not v]
    assert share >= RECOVERY_SHARE, failed
    for kind in KNOWN:  # every type and size is recovered from some perturbed start
        for n in (5, 9, 20):
            assert any(outcomes[(str(kind), n, sd)] for sd in PERTURBED_SEEDS), (kind, n)


def test_history_obeys_the_step_size_control() -> None:
    fb = KNOWN[Grashof.DOUBLE_CRANK]
    q = _noisy(fb, 9, 11, 0.03)
    start = perturbed_start(fb, np.random.default_rng(4), fraction=0.2)
    seen = []
    res = evolve(start, q, Metric.default_for(q), progress=seen.append)
    assert seen == list(res.history) and res.iterations > 1
    for r in res.history:
        assert 0.0 <= r.step <= 1.0  # h capped at the Gauss–Newton step
        if r.accepted:
            assert r.step * r.max_delta <= r.H * (1 + 1e-12)  # no closest pose expected to move > H
    res_seq = res.residuals
    assert np.all(np.diff(res_seq) <= 1e-12 * res_seq[0])  # penalties off: the residual never rises
    assert res.status == Status.CONVERGED and res.residual < res_seq[0]


def test_a_start_that_cannot_assemble_diverges_without_an_exception() -> None:
    q = sampled_poses(KNOWN[Grashof.CRANK_ROCKER], 9, 1)
    metric = Metric.default_for(q)
    far = FourBar(np.array([[0.0, 0.0], [100.0, 0.0]]), np.array([[0.0, 0.0], [1.0, 0.0]]), 1.0, 1.0)
    res = evolve(far, q, metric)
    assert res.status == Status.DIVERGED and res.iterations == 0
    assert not res.closest.assembled and res.residual == np.inf
    nan = FourBar.from_params(np.r_[KNOWN[Grashof.CRANK_ROCKER].params[:9], np.nan])
    assert evolve(nan, q, metric).status == Status.DIVERGED


def test_iteration_limit_and_stationary_stop() -> None:
    fb = KNOWN[Grashof.NON_GRASHOF]
    q = _noisy(fb, 9, 2, 0.05)
    start = perturbed_start(fb, np.random.default_rng(0), fraction=0.1)
    res = evolve(start, q, Metric.default_for(q), max_iterations=1)
    assert res.status == Status.ITERATION_LIMIT and res.iterations == 1
    full = evolve(start, q, Metric.default_for(q))
    # noisy targets: no exact fit, so it stops at a stationary point with a small last step
    assert full.status == Status.CONVERGED and full.residual > 1e-6
    again = evolve(full.fourbar, q, Metric.default_for(q))
    assert again.residual == pytest.approx(full.residual, rel=1e-6)


def test_penalty_rows_slide_the_closest_poses_in_the_task_metric(monkeypatch) -> None:
    """A task with its own feature points (far from the coupler origin, unevenly weighted): the
    transmission rows follow the closest poses in that metric (the gradients of
    :func:`following_quantities` with the task metric), not in the default metric of the closest
    poses, and the evolution hands its metric to every :func:`penalty_rows` call."""
    import pipeline.evolution as evolution
    from pipeline.penalties import PenaltySettings, following_quantities, penalty_rows

    fb = KNOWN[Grashof.CRANK_ROCKER]
    q = _noisy(fb, 6, 7, 0.05)
    metric = Metric.from_points([[6.0, 1.0], [7.0, 3.0], [5.0, 2.5]], [1.0, 4.0, 0.5])
    cl = closest_poses(fb, q, metric)
    settings = PenaltySettings.from_json({"folding": False, "transmission": {"min_deg": 79.0,
                                                                            "offset_deg": 10.0}})
    own = penalty_rows(fb, cl, settings, 1.0, metric=metric)
    default = penalty_rows(fb, cl, settings, 1.0)  # the old call still works
    assert own.names and own.names == default.names
    idx = np.arange(len(q))
    _, dmu, _, _ = following_quantities(fb, cl, idx, metric)
    _, dmu_default, _, _ = following_quantities(fb, cl, idx)
    for rows, grad in ((own, dmu), (default, dmu_default)):
        for i, name in enumerate(rows.names):
            j = int(name[name.index("[") + 1:-1])
            sign = 1.0 if name.startswith("transmission:min") else -1.0
            n = sign * grad[j] / np.linalg.norm(grad[j])
            assert np.allclose(rows.A[i] / np.linalg.norm(rows.A[i]), n, atol=1e-9)
    assert not np.allclose(own.A, default.A, atol=1e-3 * np.abs(own.A).max())  # the metric matters

    seen = []

    def spy(*args, **kwargs):
        seen.append(kwargs.get("metric"))
        return penalty_rows(*args, **kwargs)

    monkeypatch.setattr(evolution, "penalty_rows", spy)
    evolve(fb, q, metric, penalties=settings, max_iterations=3)
    assert len(seen) >= 2 and all(m is metric for m in seen)
