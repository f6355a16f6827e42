"""``fourbar bench synth`` in a shortened form: every line is there with its numbers, and the
differential-evolution baseline searches a box that holds both the thesis linkage and ours."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import load_task, synthesize
from pipeline.bench import synth
from pipeline.task import builtin_task_path


def test_the_search_box_of_the_baseline_holds_the_known_answers() -> None:
    task = load_task(builtin_task_path(synth.TASK))
    lo, hi = np.array(synth.de_bounds(task)).T
    ours = synthesize(task).fourbar  # the default multi-start (one random start may end anywhere)
    for fb in (task.published_solution, ours):
        p = fb.params
        assert np.all(p >= lo) and np.all(p <= hi), fb.to_json()


def test_the_baseline_objective_is_the_summed_squared_closest_distance() -> None:
    task = load_task(builtin_task_path(synth.TASK))
    obj = synth._Objective(task)
    from pipeline.closest import closest_poses

    fb = task.published_solution
    d = closest_poses(fb, task.poses, task.metric).distance
    assert obj(fb.params) == pytest.approx(np.sum(d**2))
    assert obj.rms_at(np.inf) == pytest.approx(np.sqrt(np.mean(d**2)))
    bad = fb.params.copy()
    bad[4] = -1.0
    assert obj(bad) == obj.big


def test_quick_run_reports_every_line(monkeypatch) -> None:
    monkeypatch.setattr(synth, "DE_BUDGET_QUICK", 0.5)
    monkeypatch.setattr(synth, "REPEATS_QUICK", 1)
    lines = synth.run(quick=True)
    names = [x.name for x in lines]
    assert any(n.startswith("one start") and x.unit == "ms" for n, x in zip(names, lines, strict=True))
    race = next(x for x in lines if x.name.startswith("time to metric RMS"))
    assert race.baseline is not None and race.ratio is not None and race.ratio > 0
    if race.baseline >= 0.5:  # DE did not get there within its budget: a lower bound, said so
        assert "lower bound" in race.note
    thesis = next(x for x in lines if x.name.startswith("position RMS"))
    assert thesis.ratio >= synth.THESIS_BAR and "met" in thesis.note
