"""Bad arguments to the documented Python API raise ``pipeline.InputError`` naming the argument (the
README's promise), never a bare numpy or attribute error, and never a false verdict.

Found by an audit: ``verify(steps=0)`` reported a *defect* (its reach tolerance came from a sweep that
never moved), and ``verify``/``analyse`` let other arguments through to numpy.
"""

from __future__ import annotations

import inspect

import numpy as np
import pytest

import pipeline
from pipeline.circuits import analyse
from pipeline.closest import closest_poses
from pipeline.fourbar import FourBar, configuration
from pipeline.metric import Metric
from pipeline.runner import check_options
from pipeline.synthesis import MAX_STARTS
from pipeline.task import task_from_json
from pipeline.verify import MAX_STEPS, MIN_STEPS, verify

CRANK_ROCKER = FourBar(np.array([[0.0, 0.0], [3.0, 0.5]]), np.array([[0.2, 0.1], [2.4, 0.9]]), 1.0, 2.6)


@pytest.fixture(scope="module")
def task():
    poses = configuration(CRANK_ROCKER, np.linspace(0.2, 2.2, 5), 1.0).pose
    return task_from_json({"name": "t", "ordered": True, "poses": poses.tolist()})


@pytest.mark.parametrize("kwargs, field", [
    ({"steps": 0}, "steps"), ({"steps": 1}, "steps"), ({"steps": -5}, "steps"), ({"steps": 1.5}, "steps"),
    ({"steps": True}, "steps"), ({"steps": MAX_STEPS + 1}, "steps"),
    ({"stop": -1.0}, "stop"), ({"stop": 0.0}, "stop"), ({"stop": 10.0}, "stop"), ({"stop": "x"}, "stop"),
    ({"mjcf_path": "/nonexistent-folder/x/model.xml"}, "mjcf_path"),
])
def test_verify_refuses_bad_sweep_arguments(task, kwargs, field):
    with pytest.raises(pipeline.InputError) as e:
        verify(CRANK_ROCKER, task, **kwargs)
    assert e.value.field == field


def test_verify_refuses_what_is_not_a_task_or_its_closest_poses(task):
    with pytest.raises(pipeline.InputError, match="must be a Task") as e:
        verify(CRANK_ROCKER, None)
    assert e.value.field == "task"
    with pytest.raises(pipeline.InputError) as e:
        verify({"crank": 1}, task)
    assert e.value.field == "fourbar"
    few = closest_poses(CRANK_ROCKER, task.poses[:3], task.metric)
    with pytest.raises(pipeline.InputError, match="5 targets") as e:
        verify(CRANK_ROCKER, task, closest=few)
    assert e.value.field == "closest"


def test_the_shortest_sweep_is_never_a_false_defect(task):
    """Two steps do not reach the targets: the sweep stalls, which is inconclusive, not a defect."""
    assert MIN_STEPS == 2
    v = verify(CRANK_ROCKER, task, steps=MIN_STEPS).to_json()
    assert v["verdict"] in ("inconclusive", "verified"), v["reason"]
    assert verify(CRANK_ROCKER, task).to_json()["verdict"] == "verified"


@pytest.mark.parametrize("which, field", [
    ("no task", "task"), ("a string task", "task"), ("a string closest", "closest"),
    ("negative mu_min", "mu_min"), ("mu_min beyond 90°", "mu_min"),
])
def test_analyse_refuses_bad_arguments(task, which, field):
    args = {"no task": (None,), "a string task": ("x",), "a string closest": (task, "x"),
            "negative mu_min": (task, None, -0.1), "mu_min beyond 90°": (task, None, 2.0)}[which]
    with pytest.raises(pipeline.InputError) as e:
        analyse(CRANK_ROCKER, *args)
    assert e.value.field == field


def test_analyse_refuses_closest_poses_of_other_targets(task):
    few = closest_poses(CRANK_ROCKER, task.poses[:4], task.metric)
    with pytest.raises(pipeline.InputError) as e:
        analyse(CRANK_ROCKER, task, few)
    assert e.value.field == "closest"
    assert analyse(CRANK_ROCKER, task).defects.any is False


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_closest_poses_refuses_non_finite_targets(bad):
    metric = Metric.from_points([[0, 0], [1, 0], [0, 1]])
    with pytest.raises(pipeline.InputError) as e:
        closest_poses(CRANK_ROCKER, [[bad, 0.0, 0.0], [1.0, 1.0, 0.0]], metric)
    assert e.value.field == "poses"


def test_one_bound_on_the_starts_for_the_library_and_the_command(task):
    with pytest.raises(pipeline.InputError) as e:
        pipeline.synthesize(task, starts=MAX_STARTS + 1)
    assert e.value.field == "starts"
    with pytest.raises(pipeline.InputError) as e:
        check_options("runs", MAX_STARTS + 1, 0)
    assert e.value.field == "starts"


def test_the_public_synthesize_documents_the_real_signature():
    """``pipeline.synthesize`` imports the synthesis on its first call; its docstring states the real
    function's signature (checked here, so that the two cannot drift apart)."""
    from pipeline.synthesis import synthesize as real

    doc = " ".join(pipeline.synthesize.__doc__.split())
    for name, p in inspect.signature(real).parameters.items():
        if name == "task":
            continue
        assert f"{name}={p.default!r}" in doc, f"{name}={p.default!r} missing from pipeline.synthesize's doc"
