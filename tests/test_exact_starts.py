"""Starts from exact five-pose dyads (pipeline.starts.exact_starts) and their place in the multi-start."""

from __future__ import annotations

import numpy as np
import pytest
from known import KNOWN, sampled_poses, task_of

from pipeline.burmester import swapped
from pipeline.closest import closest_poses
from pipeline.fourbar import FourBar, Grashof, configuration, grashof, loops
from pipeline.penalties import PenaltySettings
from pipeline.starts import exact_starts
from pipeline.synthesis import make_starts, synthesize
from pipeline.task import builtin_task_path, load_task

#: An exact task is recovered when every closest pose is within this of the size.
RECOVER_TOL = 1e-9


def _rms(fb, task) -> float:
    return float(np.sqrt(np.mean(closest_poses(fb, task.poses, task.metric).distance ** 2)))


@pytest.mark.parametrize("kind", list(KNOWN))
def test_the_best_exact_start_of_an_exact_task_is_its_generating_fourbar(kind):
    fb = KNOWN[kind]
    task = task_of(sampled_poses(fb, 9, 4))
    got = exact_starts(task.poses, task.metric, task.scale, np.random.default_rng(0), 4)
    assert len(got) == 4
    assert _rms(got[0], task) <= RECOVER_TOL * fb.size
    # each pair comes in both dyad orders (either ground pivot driven)
    assert np.allclose(got[1].params, swapped(got[0]).params)
    assert any(min(np.abs(g.params - fb.params).max(), np.abs(g.params - swapped(fb).params).max())
               <= 1e-8 * fb.size for g in got[:2])


def test_exact_starts_need_five_poses_and_follow_the_seed():
    fb = KNOWN[Grashof.CRANK_ROCKER]
    q = sampled_poses(fb, 12, 1)
    task = task_of(q)
    assert exact_starts(q[:4], task.metric, task.scale, np.random.default_rng(0), 4) == []
    a = exact_starts(q, task.metric, task.scale, np.random.default_rng(3), 6)
    b = exact_starts(q, task.metric, task.scale, np.random.default_rng(3), 6)
    assert [x.params.tolist() for x in a] == [x.params.tolist() for x in b]
    starts = make_starts(task, 8, 0)
    assert len(starts) == 8 and all(gen for _, gen in starts)
    assert _rms(starts[0][0], task) <= RECOVER_TOL * fb.size
    assert [s.params.tolist() for s, _ in starts] == [s.params.tolist() for s, _ in make_starts(task, 8, 0)]


def test_the_workers_draw_the_starts_of_make_starts():
    """Each start is drawn by the process that evolves it (its plan carries its seed): the same
    four-bars as :func:`make_starts` draws in one process, and the same count of redraws."""
    from pipeline.drivable import arcs
    from pipeline.executors import ProcessExecutor
    from pipeline.penalties import default_settings

    task = load_task(builtin_task_path("hsieh2017-9"))
    settings = default_settings({})
    rejected: list[int] = []
    drawn = make_starts(task, 6, 5, mu_min=settings.transmission_bound, rejected=rejected)
    assert all(arcs(fb, settings.transmission_bound) or arcs(swapped(fb), settings.transmission_bound)
               for fb, _ in drawn)
    with ProcessExecutor(2) as ex:
        res = synthesize(task, starts=6, seed=5, executor=ex, max_iterations=3)
    # the rows-first starts (odd index) record the four-bar the arc phase began from
    assert [c.start.params.tolist() for c in res.all[::2]] == [fb.params.tolist() for fb, _ in drawn[::2]]
    assert res.timings["rejected_starts"] == rejected[0]


def test_a_near_degenerate_exact_task_is_recovered_by_the_multi_start():
    """Nine poses within 4° of crank motion (the evolution alone used to stall near a slider-like
    dyad here): the exact starts bring the multi-start to the exact four-bar."""
    fb = KNOWN[Grashof.NON_GRASHOF]
    lo = loops(fb)[0]
    phi0 = lo.start - 0.3 * lo.half
    phi = phi0 + np.radians(np.linspace(0.0, 4.0, 9))
    cfg = configuration(fb, phi, np.ones(9))
    assert np.all(cfg.valid)
    task = task_of(cfg.pose)
    res = synthesize(task, starts=4, seed=0, penalties=PenaltySettings.off())
    assert res.errors.position_max <= 1e-6 * fb.size and res.errors.angle_max_deg <= np.degrees(1e-6)


def test_the_hsieh_59_pose_task_is_solved_exactly():
    task = load_task(builtin_task_path("hsieh2017-59"))
    res = synthesize(task, starts=2, seed=0, penalties=PenaltySettings.off())
    assert res.errors.position_max <= 1e-9 * task.scale


def test_an_exact_fourbar_with_a_short_ground_link_is_a_start():
    """A double-crank whose ground link is 3 % of the task scale (below the random starts'
    separation of the two dyads)."""
    fb = FourBar(np.array([[1.0, 2.0], [1.2, 2.05]]), np.array([[-1.0, 0.5], [2.0, -0.5]]), 3.0, 3.5)
    assert grashof(fb) == Grashof.DOUBLE_CRANK
    task = task_of(sampled_poses(fb, 9, 2))
    assert fb.ground_length < 0.05 * task.scale
    got = exact_starts(task.poses, task.metric, task.scale, np.random.default_rng(0), 2)
    assert got and _rms(got[0], task) <= RECOVER_TOL * fb.size
