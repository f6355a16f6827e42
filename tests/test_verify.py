"""The physics verdict: verified / defect / inconclusive, checked on linkages with known answers and
against the independent labels of the defect regression corpus (tests/data/defect_corpus.json)."""

from __future__ import annotations

import json
import math
import os
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest

from pipeline.closest import closest_poses
from pipeline.fourbar import FourBar, configuration
from pipeline.metric import Metric
from pipeline.verify import nearest_on_polyline, verify

CORPUS = os.path.join(os.path.dirname(__file__), "data", "defect_corpus.json")
#: Steps per sweep for the corpus run (half the default: the corpus has 268 cases).
CORPUS_STEPS = 1000
#: At most this fraction of the corpus may come back inconclusive.
MAX_INCONCLUSIVE = 0.03

CRANK_ROCKER = FourBar(ground=[[0, 0], [0.3, 0]], coupler=[[0.02, -0.01], [0.36, 0.05]], crank=0.1,
                       follower=0.3)
TRIPLE_ROCKER = FourBar(ground=[[0, 0], [0.3, 0]], coupler=[[0.05, 0.02], [0.3, 0.02]], crank=0.2,
                        follower=0.2)


def _task(poses, ordered=False):
    poses = np.asarray(poses, dtype=float)
    return SimpleNamespace(poses=poses, metric=Metric.default_for(poses), ordered=ordered)


def test_poses_on_one_circuit_are_verified_and_the_json_has_the_interface_keys(tmp_path):
    poses = configuration(CRANK_ROCKER, np.array([0.3, 1.4, 2.9, 4.4, 5.6]), 1.0).pose
    path = tmp_path / "model.xml"
    v = verify(CRANK_ROCKER, _task(poses), mjcf_path=path)
    assert v.verdict == "verified" and v.verified, v.reason
    js = json.loads(json.dumps(v.to_json(), allow_nan=False))  # strict JSON
    for key in ("verdict", "verified", "reason", "per_target", "max_gap", "steps", "circuit_consistent",
                "analytic", "disagreements"):
        assert key in js
    assert js["circuit_consistent"] is True and js["disagreements"] == []
    assert all(r["reached"] and r["distance"] <= r["tolerance"] for r in js["per_target"])
    # the tolerance comes from the measured accuracy: far below the linkage size
    assert v.tolerance < 1e-4 * CRANK_ROCKER.size
    # the MJCF was written and is the model that was simulated
    assert path.read_text() == v.mjcf
    mujoco.MjModel.from_xml_path(str(path))  # what `python -m mujoco.viewer --mjcf=FILE` calls
    assert v.trajectory is not None and v.trajectory.steps == js["steps"]


@pytest.mark.parametrize("factor", [1e-100, 1e-120, 1e-150])
def test_a_linkage_too_small_for_a_model_is_inconclusive(tmp_path, factor):
    """Scaled down far enough, MuJoCo cannot model the linkage: the verdict says so (inconclusive).
    Below about 1e-103 the links' density overflowed in the MJCF builder and the run ended in a
    traceback (OverflowError); there no model is written, above it the one MuJoCo refused is."""
    p = CRANK_ROCKER.params * factor
    tiny = FourBar.from_params(p)
    poses = configuration(tiny, np.array([0.3, 1.4, 2.9]), 1.0).pose
    path = tmp_path / "model.xml"
    v = verify(tiny, _task(poses), mjcf_path=path)
    assert v.verdict == "inconclusive" and "cannot build a model" in v.reason
    assert path.exists() == (factor > 1e-103)
    json.dumps(v.to_json(), allow_nan=False)


#: A non-Grashof linkage whose rocking crank, swept to its dead-point stops, lags there enough that its
#: pose at the simulated crank angle is 1.1e-3 of the size away from the analytic one (found by an
#: audit: verified driven at its other pivot, inconclusive at this one).
ROCKING = FourBar(ground=[[2.426822049829164, -0.2908912576241994],
                          [0.7019796852891779, -0.9658846115164399]],
                  coupler=[[1.8410647440690977, 2.128657509756127], [0.7015323101856098, 0.5276032910127681]],
                  crank=1.5520298607777596, follower=2.2749454239594367)


def test_a_rocking_crank_lagging_at_its_dead_point_stop_is_still_healthy():
    """Near a dead point a small crank lag moves the pose far along the motion: the health check
    bounds the distance from the analytic motion (nearest pose, any crank angle), which stays at the
    loop gap's level, not the deviation at the simulated crank angle, which passed the limit."""
    from pipeline.verify import DEVIATION_LIMIT

    poses = configuration(ROCKING, np.radians(np.linspace(119.0, 35.0, 9)), -1.0).pose
    task = _task(poses, ordered=True)
    v = verify(ROCKING, task)
    assert v.verdict == "verified", v.reason
    h = v.to_json()["health"]
    limit = DEVIATION_LIMIT * math.sqrt(task.metric.mass) * ROCKING.size
    assert h["max_deviation"] > limit > 10 * h["max_off_motion"]


def test_a_circuit_defect_is_confirmed():
    p1 = configuration(CRANK_ROCKER, np.array([0.3, 2.0, 4.0]), 1.0).pose
    p2 = configuration(CRANK_ROCKER, np.array([1.0, 3.0]), -1.0).pose
    v = verify(CRANK_ROCKER, _task(np.vstack([p1, p2])))
    assert v.verdict == "defect", v.reason
    assert [r["reached"] for r in v.per_target] == [True, True, True, False, False]
    assert v.analytic["defects"]["circuit"] is True
    assert v.disagreements == []
    assert v.circuit_consistent  # every reached target is on the simulated circuit
    missed = [r["distance"] for r in v.per_target if not r["reached"]]
    assert min(missed) > 1e3 * v.tolerance  # the other circuit is far, not a borderline call


def test_an_ordered_task_met_out_of_order_is_an_order_defect():
    in_order = configuration(CRANK_ROCKER, np.array([0.3, 1.4, 2.9, 4.4, 5.6]), 1.0).pose
    v = verify(CRANK_ROCKER, _task(in_order, ordered=True))
    assert v.verdict == "verified" and v.order_consistent is True
    shuffled = in_order[[0, 2, 1, 3, 4]]
    v = verify(CRANK_ROCKER, _task(shuffled, ordered=True))
    assert v.verdict == "defect" and v.order_consistent is False and "order" in v.reason
    assert v.analytic["defects"]["order"] is True
    assert all(r["reached"] for r in v.per_target)


def test_a_pose_perturbed_off_the_motion_is_not_reached():
    """The notes' trap: a 2 mm perturbation must not count as reached (tolerance from accuracy)."""
    poses = configuration(CRANK_ROCKER, np.array([0.3, 1.4, 2.9]), 1.0).pose
    task = _task(poses)
    cp = closest_poses(CRANK_ROCKER, poses, task.metric)
    # move one closest pose off the motion by 2 mm normal to it: the verifier must see it
    off = cp.pose.copy()
    off[1, :2] += [0.0, 0.002]
    cp2 = type(cp)(pose=off, crank_angle=cp.crank_angle, sigma=cp.sigma, circuit=cp.circuit,
                   distance=cp.distance)
    v = verify(CRANK_ROCKER, task, closest=cp2)
    assert v.verdict == "defect"
    assert [r["reached"] for r in v.per_target] == [True, False, True]


def test_a_branch_defect_of_a_triple_rocker_is_confirmed():
    p1 = configuration(TRIPLE_ROCKER, np.radians([-60.0, 10.0, 90.0]), 1.0).pose
    p2 = configuration(TRIPLE_ROCKER, np.radians([30.0]), -1.0).pose
    v = verify(TRIPLE_ROCKER, _task(np.vstack([p1, p2])))
    assert v.verdict == "defect", v.reason
    assert v.analytic["defects"]["branch"] is True
    assert [r["reached"] for r in v.per_target] == [True, True, True, False]
    assert v.disagreements == []


def test_a_dead_point_pose_is_reached_by_driving_into_the_dead_point_zone():
    dead = math.acos((0.2**2 + 0.3**2 - 0.45**2) / (2 * 0.2 * 0.3))  # e = h + ρ2 = 0.45
    poses = configuration(TRIPLE_ROCKER, np.array([0.2, 1.2, dead]), 1.0).pose
    v = verify(TRIPLE_ROCKER, _task(poses))
    assert v.verdict == "verified", v.reason
    assert v.per_target[2]["dead_point_zone"] and v.start["extensions"] == 1


def test_a_near_change_point_is_swept_short_of_its_fold():
    """Notes §5: the family a=.1, b=.35, d=.3, c=.15+ε folds at θ=0; at ε=1e-6 the soft loop cannot
    tell the circuits apart there, so a sweep through θ=0 was inconclusive. The sweep now stops short
    of the fold (its folding margin the stop's): the targets away from it are verified, and one at the
    fold itself is reached in the fold zone, where the two circuits meet."""
    fb = FourBar(ground=[[0, 0], [0.3, 0]], coupler=[[0, 0], [0.35, 0]], crank=0.1, follower=0.15 + 1e-6)
    poses = configuration(fb, np.array([0.5, 1.5, 2.5, 4.0]), 1.0).pose
    v = verify(fb, _task(poses))
    j = v.to_json()
    assert v.verdict == "verified", v.reason
    assert j["health"]["sign_changes"] == 0 and j["health"]["folding_margin"] >= 0.9 * 2e-3 * fb.size
    at_fold = configuration(fb, np.array([0.5, 1.5, 0.0]), 1.0).pose
    v = verify(fb, _task(at_fold))
    assert v.verdict == "verified", v.reason
    assert v.per_target[2]["dead_point_zone"] and v.start["extensions"] == 1


def test_a_four_bar_that_does_not_assemble_is_inconclusive_not_an_exception():
    fb = FourBar(ground=[[0, 0], [10, 0]], coupler=[[0, 0], [1, 0]], crank=1.0, follower=1.0)
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.1], [0.0, 1.0, 0.2]])
    v = verify(fb, _task(poses))
    assert v.verdict == "inconclusive" and "does not assemble" in v.reason
    json.dumps(v.to_json(), allow_nan=False)


def test_nearest_on_polyline_against_brute_force():
    rng = np.random.default_rng(3)
    pts = np.cumsum(rng.normal(size=(40, 4)), axis=0)
    tg = rng.normal(size=(5, 4)) * 3
    d, _ = nearest_on_polyline(pts, tg)
    s = np.linspace(0, 1, 2001)[:, None]
    dense = np.concatenate([pts[k] + s * (pts[k + 1] - pts[k]) for k in range(len(pts) - 1)])
    brute = np.min(np.linalg.norm(dense[None] - tg[:, None], axis=-1), axis=1)
    assert np.all(d <= brute + 1e-12) and np.all(brute - d < 1e-2)


def test_the_simulated_verdict_agrees_with_the_corpus_labels():
    cases = json.load(open(CORPUS))["cases"]
    inconclusive, wrong = [], []
    for c in cases:
        fb = FourBar.from_json(c["fourbar"])
        v = verify(fb, _task(c["poses"], c["ordered"]), steps=CORPUS_STEPS)
        e = c["expected"]
        expected = "defect" if (e["circuit"] or e["branch"] or e["order"]) else "verified"
        if v.verdict == "inconclusive":
            inconclusive.append(c["name"])
        elif v.verdict != expected:
            wrong.append((c["name"], v.verdict, expected, v.reason))
    assert wrong == []
    assert len(inconclusive) <= MAX_INCONCLUSIVE * len(cases), inconclusive


PARALLELOGRAM = FourBar(ground=[[0, 0], [0.3, 0]], coupler=[[0, 0], [0.3, 0]], crank=0.1, follower=0.1)
KITE = FourBar(ground=[[0, 0], [0.1, 0]], coupler=[[0.0, 0.0], [0.3, 0.0]], crank=0.1, follower=0.3)


@pytest.mark.parametrize("fb, phis", [(PARALLELOGRAM, [0.3, 0.9, 1.6, 2.3, 2.8]),
                                      (PARALLELOGRAM, [-0.4, -1.2, -2.0, -2.7]),
                                      (KITE, [0.5, 1.5, 2.6, 3.6, 4.8, 5.7])])
def test_a_change_point_linkage_is_verified_on_its_side_of_the_folds(fb, phis):
    """A parallelogram (a curvilinear translation: every coupler angle the same) and a kite turn
    fully through change points, where their two circuits touch. Swept through a fold, MuJoCo's soft
    loop may take either circuit: those runs were inconclusive whatever the targets. The sweep now
    stops short of the folds, like a rocking crank short of its dead points, and targets between two
    folds are verified."""
    poses = configuration(fb, np.array(phis), 1.0).pose
    v = verify(fb, _task(poses, ordered=True))
    assert v.verdict == "verified", v.reason
    j = v.to_json()
    assert j["health"]["sign_changes"] == 0


@pytest.mark.parametrize("phis, beyond", [([0.5, 1.5, 2.5, 3.5, 4.5], [3, 4]), ([0.5, 1.5, -0.5], [2]),
                                          ([2.0, 2.8, 3.3, 4.0], [2, 3])])
def test_targets_beyond_a_fold_are_inconclusive_not_verified_or_defect(phis, beyond):
    """A parallelogram folds at crank angles 0 and π (on the ground line). Targets past a fold from
    the first one are on the analytic circuit, but there the two circuits touch and the motion may go
    on along either: the simulation cannot say, so it is inconclusive, naming them (driving into the
    fold zone gave a false "verified" with a tolerance of 13 % of the size, or a defect)."""
    poses = configuration(PARALLELOGRAM, np.array(phis), 1.0).pose
    v = verify(PARALLELOGRAM, _task(poses, ordered=True))
    assert v.verdict == "inconclusive" and f"targets {beyond} lie beyond a fold" in v.reason


def test_an_inconclusive_verdict_outside_the_models_sizes_says_to_change_the_units():
    """A linkage 1e-7 long is below what MuJoCo models (its geoms' ends too close): the reason says
    how to fix it (other length units), not only what went wrong."""
    from pipeline.verify import MODEL_SIZES

    tiny = FourBar.from_params(CRANK_ROCKER.params * 1e-7 / CRANK_ROCKER.size)
    assert not MODEL_SIZES[0] <= tiny.size <= MODEL_SIZES[1]
    v = verify(tiny, _task(configuration(tiny, np.array([0.3, 1.4, 2.9, 4.4]), 1.0).pose))
    assert v.verdict == "inconclusive" and "length units" in v.reason, v.reason
    bad = verify(CRANK_ROCKER, _task(configuration(CRANK_ROCKER, np.array([0.3, 1.4, 2.9]), 1.0).pose),
                 steps=3)  # (inconclusive within the sizes: no such note)
    assert "length units" not in bad.reason


@pytest.mark.parametrize("lag", [0.05, 0.3])
def test_a_crank_lag_does_not_widen_the_tolerance_over_another_circuit(monkeypatch, lag):
    """The health check bounds the distance from the motion, which a crank lag along the motion does
    not change; the tolerance came from the deviation at the simulated angle, which the lag inflates,
    and with no bound on it the closest poses on the other circuit counted as reached ("verified").
    A lag added to the simulated crank angles (zero at both ends: no stall) keeps the defect found."""
    import dataclasses

    import pipeline.verify as verify_module

    real = verify_module.simulate

    def lagging(*args, **kwargs):
        t = real(*args, **kwargs)
        k = np.arange(len(t.crank_angle))
        bump = lag * np.sin(np.pi * k / max(len(k) - 1, 1))
        return dataclasses.replace(t, crank_angle=t.crank_angle + bump)

    monkeypatch.setattr(verify_module, "simulate", lagging)
    p1 = configuration(CRANK_ROCKER, np.array([0.3, 2.0, 4.0]), 1.0).pose
    p2 = configuration(CRANK_ROCKER, np.array([1.0, 3.0]), -1.0).pose
    v = verify(CRANK_ROCKER, _task(np.vstack([p1, p2])))
    assert v.verdict == "defect", v.reason
    assert not v.per_target[3]["reached"] and not v.per_target[4]["reached"]
