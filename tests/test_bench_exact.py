"""``fourbar bench exact``: its exact tasks really lie on one drivable arc of their four-bar, and its
baseline finds only exact dyads."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.bench.exact import (
    ARC_MU_DEG,
    KINDS,
    NEAR_SPAN_DEG,
    baseline_dyads,
    exact_task,
    recovered,
)
from pipeline.burmester import burmester
from pipeline.circuits import analyse, transmission_angles
from pipeline.closest import closest_poses
from pipeline.fourbar import grashof
from pipeline.se2 import apply
from pipeline.synthesis import pose_errors


@pytest.mark.parametrize("near", [False, True])
@pytest.mark.parametrize("kind", KINDS)
def test_exact_tasks_are_on_one_drivable_arc_of_their_generating_fourbar(kind, near):
    rng = np.random.default_rng(2 * KINDS.index(kind) + int(near))
    task, fb = exact_task(rng, kind, near)
    assert grashof(fb) == kind and 5 <= len(task.poses) <= 20
    a = analyse(fb, task)
    assert np.max(a.closest.distance) < 1e-9 * fb.size
    assert not a.defects.any
    # one branch (σ constant) and the transmission angle within bounds along the whole stretch
    phi = np.unwrap(a.closest.crank_angle)
    assert len(set(np.sign(a.closest.sigma).tolist())) == 1
    dense = np.linspace(phi[0], phi[-1], 400)
    mu = np.degrees(transmission_angles(fb, dense, a.closest.sigma[0]))
    assert np.all((mu >= ARC_MU_DEG - 1e-6) & (mu <= 180 - ARC_MU_DEG + 1e-6))
    span = np.degrees(abs(phi[-1] - phi[0]))
    assert (NEAR_SPAN_DEG[0] - 0.1 <= span <= NEAR_SPAN_DEG[1] + 0.1) if near else span > NEAR_SPAN_DEG[1]
    assert recovered(fb, pose_errors(task.poses, closest_poses(fb, task.poses, task.metric)))


def test_the_baseline_finds_exact_dyads_only_and_burmester_finds_them_all():
    rng = np.random.default_rng(5)
    task, fb = exact_task(rng, KINDS[0], False)
    q = task.poses[[0, 2, 4, 6, len(task.poses) - 1]] if len(task.poses) >= 7 else task.poses[:5]
    found = baseline_dyads(q, np.random.default_rng(0))
    res = burmester(q)
    for x in found:
        r = np.linalg.norm(apply(q, x[:2]) - x[2:4], axis=1)
        assert np.ptp(r) < 1e-8 * res.scale
        assert min(np.linalg.norm(d.circle_point - x[:2]) for d in res.dyads) < 1e-6 * res.scale
