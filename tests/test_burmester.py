"""Exact synthesis through five poses (Burmester), against independent truth: four-bars built from
known dyads, a dense brute-force scan of the circle-point error, a published exact linkage, and
constructed degenerate cases (a slider-crank, translations, coincident poses)."""

from __future__ import annotations

import numpy as np
import pytest
from fourbars import TYPES, random_fourbar
from known import KNOWN, sampled_poses

from pipeline.burmester import (
    COINCIDENT_TOL,
    _drivable,
    burmester,
    curves,
    exact_fourbars,
    most_spread,
    subtask,
    swapped,
)
from pipeline.circuits import transmission_angles
from pipeline.errors import InputError
from pipeline.fourbar import FourBar, Grashof, configuration, loops
from pipeline.se2 import apply, rotation
from pipeline.task import builtin_task_path, load_task, task_from_json

#: A known dyad is recovered when circle point, centre and radius are within this of the size.
RECOVER_TOL = 1e-9
#: The brute-force scan: window half-width (in spreads), grid points per side, and the value of the
#: normalised circle-point error below which a refined local minimum is a zero.
SCAN_WINDOW = 3.0
SCAN_GRID = 241
SCAN_ZERO = 1e-7
#: Random five-pose sets for the scan (seeds 100 + k): with 2, 4, 2, 4, 4, 0, 0, 0 real points.
SCAN_SEEDS = (0, 2, 3, 9, 11, 35, 37, 39)


def _found(dyads, m, c, r, size) -> float:
    """The smallest distance (relative to ``size``) of the dyad (m, c, r) from a list of dyads."""
    if not dyads:
        return np.inf
    return min(max(np.linalg.norm(d.circle_point - m), np.linalg.norm(d.centre_point - c),
                   abs(d.radius - r)) for d in dyads) / size


@pytest.mark.parametrize("seed", range(20))
def test_both_dyads_of_a_random_fourbar_are_recovered_from_five_of_its_poses(seed):
    rng = np.random.default_rng(seed)
    fb = random_fourbar(rng, TYPES[seed % len(TYPES)])
    res = burmester(sampled_poses(fb, 5, seed))
    assert 2 <= len(res.dyads) <= 4
    for m, c, r in zip(fb.coupler, fb.ground, (fb.crank, fb.follower), strict=True):
        assert _found(res.dyads, m, c, r, fb.size) <= RECOVER_TOL


def _circle_error(poses: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Independent of the polynomial: for coupler points ``m (..., 2)``, the smallest singular value
    of the 5×4 matrix ``[|w|², x, y, 1]`` of the images (normalised columns): zero exactly when the
    five images lie on one circle (or line)."""
    w = apply(poses[None, :, :], m.reshape(-1, 1, 2))
    w = w - w.mean(axis=1, keepdims=True)
    s = np.sqrt(np.mean(np.sum(w**2, axis=2), axis=1))[:, None, None]
    w = w / s
    A = np.concatenate([np.sum(w**2, axis=2, keepdims=True), w, np.ones(w.shape[:2] + (1,))], axis=2)
    A = A / np.linalg.norm(A, axis=1, keepdims=True)
    return np.linalg.svd(A, compute_uv=False)[:, -1].reshape(m.shape[:-1])


def _brute_force_count(poses: np.ndarray, scale: float) -> list[np.ndarray]:
    """Zeros of :func:`_circle_error` in the window: discrete local minima of a dense grid, each
    refined by Nelder–Mead (scipy), kept when the error vanishes, duplicates merged."""
    from scipy.optimize import minimize

    g = np.linspace(-SCAN_WINDOW, SCAN_WINDOW, SCAN_GRID) * scale
    X, Y = np.meshgrid(g, g, indexing="ij")
    E = _circle_error(poses, np.stack([X, Y], axis=-1))
    inner = E[1:-1, 1:-1]
    nb = np.stack([E[1 + di:E.shape[0] - 1 + di, 1 + dj:E.shape[1] - 1 + dj]
                   for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0)])
    idx = np.argwhere(inner <= nb.min(axis=0))
    zeros: list[np.ndarray] = []
    h = g[1] - g[0]
    for i, j in idx:
        x0 = np.array([X[i + 1, j + 1], Y[i + 1, j + 1]])
        sol = minimize(lambda x: _circle_error(poses, x[None, :])[0] ** 2, x0, method="Nelder-Mead",
                       options={"xatol": 1e-12 * scale, "fatol": 1e-30, "maxiter": 4000,
                                "initial_simplex": [x0, x0 + [h, 0], x0 + [0, h]]})
        if np.sqrt(sol.fun) <= SCAN_ZERO and np.max(np.abs(sol.x)) < SCAN_WINDOW * scale * 0.97:
            if all(np.linalg.norm(sol.x - z) > 1e-4 * scale for z in zeros):
                zeros.append(sol.x)
    return zeros


def _random_poses(seed: int) -> np.ndarray:
    rng = np.random.default_rng(100 + seed)
    return np.column_stack([rng.uniform(-1, 1, (5, 2)), rng.uniform(-1.2, 1.2, 5)])


@pytest.mark.parametrize("seed", SCAN_SEEDS)
def test_the_number_of_real_dyads_matches_a_brute_force_scan_of_the_coupler_plane(seed):
    """Random five-pose sets (not from a four-bar, so 0, 2 and 4 real points all occur): every zero of
    the circle-point error in the window is a Burmester circle point and vice versa."""
    poses = _random_poses(seed)
    res = burmester(poses)
    zeros = _brute_force_count(poses, res.scale)
    inside = [d for d in res.dyads if np.max(np.abs(d.circle_point)) < SCAN_WINDOW * res.scale * 0.97]
    assert len(zeros) == len(inside), (len(zeros), [d.circle_point for d in res.dyads])
    for z in zeros:
        assert min(np.linalg.norm(d.circle_point - z) for d in inside) < 1e-6 * res.scale
    assert len(res.dyads) + res.complex_count + res.at_infinity == 4


def test_the_scanned_cases_have_zero_two_and_four_real_points():
    assert {len(burmester(_random_poses(s)).dyads) for s in SCAN_SEEDS} == {0, 2, 4}


@pytest.mark.parametrize("seed", range(6))
def test_every_dyad_is_exact_and_every_four_bar_passes_through_the_poses(seed):
    rng = np.random.default_rng(seed)
    poses = np.column_stack([rng.uniform(-1, 1, (5, 2)), rng.uniform(-1.5, 1.5, 5)])
    res = burmester(poses)
    for d in res.dyads:
        r = np.linalg.norm(apply(poses, d.circle_point) - d.centre_point, axis=1)
        assert np.max(np.abs(r - d.radius)) <= 1e-12 * max(d.radius, 1.0) * 10
    task = task_from_json({"name": "t", "poses": poses.tolist()})
    ex = exact_fourbars(task)
    assert len(ex.solutions) == len(res.dyads) * (len(res.dyads) - 1) // 2
    for s in ex.solutions:
        assert s.residual < 1e-9 * res.scale


def test_the_hsieh_linkage_dyads_are_among_the_burmester_dyads_of_its_subsets():
    task = load_task(builtin_task_path("hsieh2017-59"))
    pub = task.published_solution
    assert pub is not None
    rng = np.random.default_rng(7)
    subsets = [most_spread(task.poses, task.metric)]
    subsets += [sorted(rng.choice(len(task.poses), 5, replace=False)) for _ in range(5)]
    subsets += [most_spread(task.poses, task.metric, first=k) for k in (0, 30)]
    for idx in subsets:
        res = burmester(task.poses[idx])
        for m, c, r in zip(pub.coupler, pub.ground, (pub.crank, pub.follower), strict=True):
            assert _found(res.dyads, m, c, r, pub.size) <= 1e-8, idx
        ex = exact_fourbars(task, idx)
        assert min(s.residual for s in ex.solutions) < 1e-10 * task.scale


def test_figure3_generating_fourbar_is_found_and_has_its_circuit_defect():
    task = load_task(builtin_task_path("figure3-5"))
    ex = exact_fourbars(task)
    pub = task.published_solution
    hit = [s for s in ex.solutions
           if min(np.abs(s.fourbar.params - pub.params).max(),
                  np.abs(swapped(s.fourbar).params - pub.params).max()) < 1e-9 * pub.size]
    assert len(hit) == 1
    assert hit[0].analysis.defects.circuit_defect and not hit[0].drivability.drivable


def _slider_crank_poses() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Five poses of a slider-crank: crank pin a on a circle, pin b sliding on the line y = 0.5.
    Returns the poses, the crank dyad's circle point and the slider's circle point."""
    A0, r, h, a, off = np.array([0.3, -0.2]), 1.0, 2.5, np.array([0.4, 0.9]), 0.3
    poses = []
    for phi in np.linspace(0.2, 2.0, 5):
        A = A0 + r * np.array([np.cos(phi), np.sin(phi)])
        B = np.array([A[0] + np.sqrt(h * h - (A[1] - 0.5) ** 2), 0.5])
        th = np.arctan2(B[1] - A[1], B[0] - A[0]) + off
        poses.append([*(A - rotation(th) @ a), th])
    q = np.array(poses)
    B0 = apply(q[0], a) + h * np.array([np.cos(q[0, 2] - off), np.sin(q[0, 2] - off)])
    b = rotation(-q[0, 2]) @ (B0 - q[0, :2])
    return q, a, b


def test_a_slider_is_reported_as_a_slider_not_a_revolute_dyad():
    q, a, b = _slider_crank_poses()
    res = burmester(q)
    assert res.status == "at-infinity" and res.at_infinity == 1
    assert len(res.sliders) == 1
    sl = res.sliders[0]
    assert np.allclose(sl.circle_point, b, atol=1e-9)
    assert abs(sl.direction[1]) < 1e-9  # the line y = 0.5
    assert _found(res.dyads, a, np.array([0.3, -0.2]), 1.0, 2.5) < 1e-9
    assert all(np.linalg.norm(d.circle_point - b) > 1e-3 for d in res.dyads)


def test_degenerate_orientations_translation_and_rotation_are_named():
    rng = np.random.default_rng(3)
    xy = rng.uniform(-1, 1, (5, 2))
    assert burmester(np.column_stack([xy, np.full(5, 0.3)])).status == "translation"
    two = burmester(np.column_stack([xy, [0.3, 0.9, 0.3, 0.9, 0.3]]))
    assert two.status == "two-orientations" and len(two.dyads) <= 2
    for d in two.dyads:
        r = np.linalg.norm(apply(two.poses, d.circle_point) - d.centre_point, axis=1)
        assert np.ptp(r) < 1e-9
    rot = burmester(np.column_stack([np.zeros((5, 2)), [0.1, 0.5, 0.9, 1.3, 2.0]]))
    assert rot.status == "degenerate" and not rot.dyads


@pytest.mark.parametrize("gap", [0.0, 0.1 * COINCIDENT_TOL])
def test_coincident_poses_are_an_input_error_naming_both_indices(gap):
    q = sampled_poses(KNOWN[Grashof.CRANK_ROCKER], 5, 0)
    q[3] = q[1] + gap
    with pytest.raises(InputError) as e:
        burmester(q)
    assert e.value.field == "poses[3]" and "poses 1 and 3" in str(e.value)


@pytest.mark.parametrize("shape", [(4, 3), (5, 2), (6, 3)])
def test_wrong_number_of_poses_is_an_input_error(shape):
    with pytest.raises(InputError):
        burmester(np.zeros(shape) + np.arange(shape[1]))


def test_four_pose_curves_hold_circle_points_and_their_centres_and_the_burmester_points():
    fb = KNOWN[Grashof.NON_GRASHOF]
    q = sampled_poses(fb, 5, 2)
    cv = curves(q[:4], centre=fb.coupler.mean(axis=0))
    assert len(cv.circle_points) > 200
    for m, c in zip(cv.circle_points[::7], cv.centre_points[::7], strict=True):
        r = np.linalg.norm(apply(q[:4], m) - c, axis=1)
        assert np.ptp(r) <= 1e-7 * max(np.max(r), 1.0)
    # the five-pose Burmester points lie on the four-pose circle-point curve (within the sampling)
    step = 2 * 2.5 * burmester(q).scale / 400
    for d in burmester(q).dyads:
        if np.max(np.abs(d.circle_point - fb.coupler.mean(axis=0))) < 2.0 * burmester(q).scale:
            assert np.min(np.linalg.norm(cv.circle_points - d.circle_point, axis=1)) < 2 * step


def _rocker_crank_task() -> tuple[FourBar, object]:
    """A rocker-crank (the follower turns fully) with five poses spread over a full turn of the
    follower: driven at A0 it cannot reach them (the crank rocks through dead points), driven at B0
    it can."""
    fb = KNOWN[Grashof.ROCKER_CRANK]
    lp = loops(fb)[0]
    sw = swapped(fb)
    lps = loops(sw)
    phi, sig = lps[0].crank(np.array([0.05, 0.25, 0.45, 0.65, 0.85]))
    cfg = configuration(sw, phi, sig)
    assert lp.kind == "rock" and lps[0].kind == "full" and np.all(cfg.valid)
    return fb, task_from_json({"name": "rc", "poses": cfg.pose.tolist(), "ordered": True})


@pytest.mark.parametrize("reverse", [False, True])
def test_drivability_judges_each_ground_pivot_and_the_exact_list_puts_the_crank_at_the_driver(
        reverse, monkeypatch):
    fb, task = _rocker_crank_task()
    if reverse:  # the dyads in the other order, so each pair is met both ways round
        import dataclasses

        import pipeline.burmester as bm

        plain = bm.burmester
        monkeypatch.setattr(bm, "burmester",
                            lambda q: dataclasses.replace(plain(q), dyads=plain(q).dyads[::-1]))
    dr = _drivable(fb, task)
    assert dr.drivable and dr.driver == 1 and dr.by_pivot == (False, True)
    dr = _drivable(swapped(fb), task)
    assert dr.drivable and dr.driver == 0
    ex = exact_fourbars(task)
    hit = [s for s in ex.solutions
           if np.abs(s.fourbar.params - swapped(fb).params).max() < 1e-8 * fb.size]
    assert len(hit) == 1 and hit[0].drivability.drivable and hit[0].grashof == Grashof.CRANK_ROCKER
    # a drivable four-bar is listed with its crank at a driving pivot
    assert all(s.drivability.by_pivot[0] == s.drivability.drivable for s in ex.solutions)


def test_most_spread_picks_distinct_far_apart_poses_and_subtask_keeps_the_metric():
    task = load_task(builtin_task_path("hsieh2017-59"))
    idx = most_spread(task.poses, task.metric)
    assert len(set(idx)) == 5 and idx == sorted(idx)
    assert 0 in idx or 58 in idx  # an end of the motion
    sub = subtask(task, idx)
    assert sub.metric is task.metric and np.array_equal(sub.poses, task.poses[idx])
    assert most_spread(task.poses[:4], task.metric) == [0, 1, 2, 3]


def test_the_polish_brings_near_degenerate_dyads_to_machine_precision():
    """Five poses within 8° of crank motion: the eliminant's roots alone are off by up to ~1e-13 of
    the size there; every polished dyad meets its circle to a few rounding errors."""
    rng = np.random.default_rng(1)
    worst = 0.0
    for k in range(60):
        fb = random_fourbar(rng, TYPES[k % len(TYPES)])
        phi, sig = loops(fb)[0].crank(0.1 + np.linspace(0.0, np.radians(8.0) / (2 * np.pi), 5))
        cfg = configuration(fb, phi, sig)
        if not np.all(cfg.valid):
            continue
        res = burmester(cfg.pose)
        for d in res.dyads:
            r = np.linalg.norm(apply(cfg.pose, d.circle_point) - d.centre_point, axis=1)
            worst = max(worst, float(np.max(np.abs(r - d.radius))) / max(d.radius, res.scale))
    assert worst <= 8e-15


def test_drivability_bounds_the_transmission_angle_on_both_sides():
    fb = KNOWN[Grashof.CRANK_ROCKER]  # μ from 51.9° (u = 0) to 93.7° (u = ½) on either circuit
    phi, sig = loops(fb)[0].crank(np.linspace(0.47, 0.53, 5))
    task = task_from_json({"name": "mu", "poses": configuration(fb, phi, sig).pose.tolist()})
    mu = np.degrees(transmission_angles(fb, phi, sig))
    assert 92.0 < mu.max() < 94.0 and mu.min() > 88.0
    assert _drivable(fb, task, min_deg=86.0).by_pivot[0]
    assert not _drivable(fb, task, min_deg=87.0).by_pivot[0]  # 93.7° > 180° − 87°
    assert not _drivable(fb, task, min_deg=89.0).by_pivot[0]  # below 89°
