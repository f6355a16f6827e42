"""Multi-start synthesis: recovery from generated starts, the Hsieh task against the thesis' linkage,
ranking, determinism across executors, options."""

from __future__ import annotations

import numpy as np
import pytest
from known import KNOWN, dense_motion, sampled_poses, task_of

from pipeline import load_task, synthesize
from pipeline.closest import closest_poses
from pipeline.drivable import crank_labels, judge
from pipeline.errors import InputError
from pipeline.evolution import Status
from pipeline.executors import ProcessExecutor, SerialExecutor
from pipeline.fourbar import FourBar, Grashof
from pipeline.penalties import PenaltySettings
from pipeline.se2 import angle_difference
from pipeline.synthesis import DISTINCT_TOL, Errors, pose_errors
from pipeline.task import builtin_task_path

RECOVERY_TOL = 1e-9
#: Generated starts per recovery task (each is local; a few of them find the global fit).
RECOVERY_STARTS = 6
#: The issue's bar on the Hsieh task: position RMS at most this fraction of the thesis linkage's.
HSIEH_FRACTION = 1.0 / 3.0
#: Starts on the Hsieh task: the starts explore (random dyads, good fits drawn more often), so a few
#: of them are needed to hit the best basin.
HSIEH_STARTS = 8


@pytest.fixture(scope="module")
def hsieh():
    return load_task(builtin_task_path("hsieh2017-9"))


@pytest.mark.parametrize(("kind", "n"), [(k, n) for k in KNOWN for n in (5, 9, 20)])
def test_recovery_from_generated_starts(kind: Grashof, n: int) -> None:
    fb = KNOWN[kind]
    task = task_of(sampled_poses(fb, n, seed=n + 1))
    res = synthesize(task, starts=RECOVERY_STARTS, seed=n, penalties=PenaltySettings.off())
    assert res.errors.metric_rms <= RECOVERY_TOL * task.scale
    assert res.status == Status.CONVERGED
    assert all(c.generated for c in res.all)
    if n > 5:  # unique exact four-bar: the recovered motion is the known one
        on = closest_poses(res.fourbar, dense_motion(fb), task.metric)
        assert np.max(on.distance) <= 1e-6 * task.scale


def test_hsieh_best_result_beats_the_thesis_linkage_threefold(hsieh) -> None:
    # the folding penalty alone (one circuit topology), as the seed paper: accuracy first
    res = synthesize(hsieh, starts=HSIEH_STARTS, seed=0, penalties=PenaltySettings.from_json({}))
    thesis = pose_errors(hsieh.poses, closest_poses(hsieh.published_solution, hsieh.poses, hsieh.metric))
    assert res.feasible
    assert res.errors.position_rms <= HSIEH_FRACTION * thesis.position_rms
    assert res.errors.metric_rms < thesis.metric_rms


def test_errors_are_measured_from_the_closest_poses(hsieh) -> None:
    fb = hsieh.published_solution
    cl = closest_poses(fb, hsieh.poses, hsieh.metric)
    e = pose_errors(hsieh.poses, cl)
    d = np.linalg.norm(cl.pose[:, :2] - hsieh.poses[:, :2], axis=1)
    assert e.position_rms == pytest.approx(np.sqrt(np.mean(d**2)))
    assert e.position_max == pytest.approx(np.max(d))
    ang = np.degrees(np.abs(angle_difference(cl.pose[:, 2], hsieh.poses[:, 2])))
    assert e.angle_max_deg == pytest.approx(np.max(ang)) and e.angle_max_deg < 180
    # the metric RMS is the distance of the task's metric (feature points), by its definition
    by_points = hsieh.metric.distance_by_points(cl.pose, hsieh.poses)
    assert e.metric_rms == pytest.approx(np.sqrt(np.mean(by_points**2)), rel=1e-9)
    assert e["metric_rms"] == e.metric_rms and set(e.to_json()) >= {"metric_rms", "angle_max_deg"}
    with pytest.raises(KeyError):
        e["nope"]


def test_results_are_ranked_feasible_first_then_by_residual_and_distinct() -> None:
    fb = KNOWN[Grashof.CRANK_ROCKER]
    task = task_of(sampled_poses(fb, 9, 3) + np.random.default_rng(0).normal(scale=0.02, size=(9, 3)))
    res = synthesize(task, starts=8, seed=1, keep=3, penalties=PenaltySettings.off())
    keys = [(not c.feasible, c.errors.metric_rms) for c in res.candidates]
    assert keys == sorted(keys)
    assert res.fourbar is res.candidates[0].fourbar and isinstance(res.errors, Errors)
    assert res.errors.metric_rms == min(c.errors.metric_rms for c in res.all)
    for i, a in enumerate(res.candidates):
        for b in res.candidates[i + 1:]:
            pa, pb = a.fourbar.params, b.fourbar.params
            gap = min(np.max(np.abs(pa - pb)), np.max(np.abs(pa - np.r_[pb[5:], pb[:5]])))
            assert gap >= DISTINCT_TOL * task.scale
    assert len(res.all) == 8 and len(res.timings["per_start"]) == 8


def test_a_multi_start_explores_and_returns_distinct_results(hsieh) -> None:
    """Different starts begin from different four-bars and end at several distinct local optima."""
    res = synthesize(hsieh, starts=HSIEH_STARTS, seed=0, keep=3)
    starts = {tuple(np.round(c.start.params, 6)) for c in res.all}
    assert len(starts) == HSIEH_STARTS
    assert len(res.candidates) == 3
    for i, a in enumerate(res.candidates):
        for b in res.candidates[i + 1:]:
            pa, pb = a.fourbar.params, b.fourbar.params
            gap = min(np.max(np.abs(pa - pb)), np.max(np.abs(pa - np.r_[pb[5:], pb[:5]])))
            assert gap >= DISTINCT_TOL * hsieh.scale


def test_same_results_on_every_executor(hsieh) -> None:
    a = synthesize(hsieh, starts=2, seed=5, executor=SerialExecutor())
    b = synthesize(hsieh, starts=2, seed=5, executor=ProcessExecutor(workers=2))
    assert [c.fourbar.params.tolist() for c in a.all] == [c.fourbar.params.tolist() for c in b.all]
    c = synthesize(hsieh, starts=2, seed=6)
    assert c.all[0].start.params.tolist() != a.all[0].start.params.tolist()


def test_a_user_start_is_used_first_then_perturbed(hsieh) -> None:
    init = hsieh.published_solution
    res = synthesize(hsieh, starts=3, seed=0, initial=init, penalties=PenaltySettings.off())
    assert np.array_equal(res.all[0].start.params, init.params)
    assert not any(c.generated for c in res.all)
    assert not np.array_equal(res.all[1].start.params, init.params)
    assert res.errors.metric_rms < pose_errors(hsieh.poses, closest_poses(init, hsieh.poses,
                                                                          hsieh.metric)).metric_rms


def test_penalty_settings_default_to_the_tasks_and_can_be_turned_off(hsieh) -> None:
    on = synthesize(hsieh, starts=1, seed=0)
    off = synthesize(hsieh, starts=1, seed=0, penalties=PenaltySettings.off())
    rows = synthesize(hsieh, starts=1, seed=0, penalties=PenaltySettings.from_json({}))
    assert not any(r.penalties for r in off.history)
    # the default is drivable mode: no rows, the closest poses assigned on a drivable arc
    assert not any(p != "polish" for r in on.history for p in r.penalties) and on.feasible
    phi, sigma = crank_labels(on.fourbar, on.closest.pose)
    assert judge(on.fourbar, phi, sigma, np.radians(30.0), hsieh.ordered).drivable
    # the thesis-like optimum is close to folding: the folding penalty is active on the way
    assert any(r.penalties for r in rows.history)


def test_progress_lines_and_derivative_check(hsieh) -> None:
    lines: list[str] = []
    res = synthesize(hsieh, starts=2, seed=0, progress=lines.append, check_derivatives=True)
    assert len(lines) >= 3 and any("best" in ln for ln in lines)
    assert all(c.result.derivative_error < 1e-6 for c in res.all)


@pytest.mark.parametrize(("opt", "value"), [("starts", 0), ("starts", 2.5), ("seed", -1), ("keep", 0),
                                            ("max_iterations", 0), ("tolerance", -1.0),
                                            ("initial", {"ground": 1})])
def test_bad_options_raise_input_error_naming_the_option(hsieh, opt: str, value) -> None:
    with pytest.raises(InputError) as e:
        synthesize(hsieh, **{opt: value})
    assert e.value.field == opt


def test_a_start_that_cannot_assemble_ranks_last_and_reports_diverged(hsieh) -> None:
    far = FourBar(np.array([[0.0, 0.0], [1000.0, 0.0]]), np.array([[0.0, 0.0], [1.0, 0.0]]), 1.0, 1.0)
    res = synthesize(hsieh, starts=1, initial=far)
    assert res.status == Status.DIVERGED and not res.feasible
    assert not np.isfinite(res.errors.metric_rms)


class _LosesFirstStart(SerialExecutor):
    """Runs every start but reports the first as lost with its worker (as a killed process would)."""

    def run(self, fn, items, on_done=None):  # type: ignore[no-untyped-def]
        from pipeline.executors import Outcome, WorkerLost

        out = super().run(fn, items, on_done)
        out[0] = Outcome(error="WorkerLost: killed", exception=WorkerLost("killed"))
        return out


def test_a_start_whose_worker_died_is_dropped_and_counted(hsieh) -> None:
    full = synthesize(hsieh, starts=3, seed=0)
    res = synthesize(hsieh, starts=3, seed=0, executor=_LosesFirstStart())
    assert res.timings["lost_starts"] == [0]
    assert [c.index for c in res.all] == [c.index for c in full.all][1:]
    assert res.errors.metric_rms >= full.errors.metric_rms - 1e-12


def test_a_singular_end_system_falls_back_to_the_normal_rows(hsieh, monkeypatch) -> None:
    """Where the six equations of a target held at an arc end are singular (``end_rows`` not finite),
    the evolution and the polish use that target's five normal rows: no NaN reaches the least squares
    (scipy's warnings are errors here), and no start diverges (with NaN rows two of these four did)."""
    import warnings

    from pipeline import evolution

    real = evolution.end_rows
    calls = []

    def singular(*args, **kwargs):
        A, b, _ = real(*args, **kwargs)
        calls.append(len(A))
        return np.full_like(A, np.nan), np.full_like(b, np.nan), False

    monkeypatch.setattr(evolution, "end_rows", singular)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        res = synthesize(hsieh, starts=4, seed=0, executor=SerialExecutor())
    assert calls and res.fourbar.is_finite() and np.isfinite(res.errors.metric_rms)
    assert all(c.result.status != "diverged" for c in res.all)


def test_a_polished_start_has_the_status_of_its_polish(hsieh) -> None:
    """The evolution often stalls short of the optimum that the polish then reaches (exactly, on an
    exact task): the start's status is the polish's, not the evolution's ``stalled``."""
    res = synthesize(hsieh, starts=4, seed=0, executor=SerialExecutor())
    polished = [c for c in res.all if c.result.history and c.result.history[-1].penalties == ("polish",)]
    assert polished
    assert all(c.status in ("converged", "iteration_limit") for c in polished)


@pytest.mark.parametrize("kwargs, field", [({"task": None}, "task"), ({"task": "hsieh2017-9"}, "task"),
                                           ({"penalties": True}, "penalties"),
                                           ({"executor": "serial"}, "executor"),
                                           ({"progress": 1}, "progress")])
def test_the_api_names_a_bad_argument(hsieh, kwargs, field) -> None:
    """Objects of the wrong kind failed deep inside (AttributeError, TypeError) instead of naming the
    argument, as the numbers always did."""
    from pipeline.runner import execute

    args = {"task": hsieh, "starts": 1, **kwargs}
    with pytest.raises(InputError) as e:
        synthesize(**args)
    assert e.value.field == field
    bad_run = {"penalties": "no", "executor": "serial", "progress": 5, "out": None}
    for name, value in bad_run.items():
        with pytest.raises(InputError) as e:
            execute(hsieh, starts=1, **{name: value})
        assert e.value.field == name
