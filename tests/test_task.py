"""Task files (SPEC §1): units, defaults, and one InputError naming the field for each malformed one."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.metric import Metric
from pipeline.task import builtin_task_path, load_fourbar, load_task, task_from_json

POSES_DEG = [[0, 0, 0], [1, 0, 90], [1, 1, 180], [0, 1, -90]]


def write(tmp_path, obj, name="t.json"):
    p = tmp_path / name
    p.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return p


def test_degrees_and_radians_give_the_same_task(tmp_path):
    deg = load_task(write(tmp_path, {"angle_unit": "deg", "poses": POSES_DEG}, "d.json"))
    rad_poses = [[x, y, np.deg2rad(a)] for x, y, a in POSES_DEG]
    rad = load_task(write(tmp_path, {"angle_unit": "rad", "poses": rad_poses}, "r.json"))
    assert np.allclose(deg.poses, rad.poses)
    assert np.allclose(deg.poses[:, 2], [0, np.pi / 2, np.pi, -np.pi / 2])


def test_defaults(tmp_path):
    rad_poses = [[x, y, np.deg2rad(a)] for x, y, a in POSES_DEG]
    t = load_task(write(tmp_path, {"poses": rad_poses}, "mytask.json"))
    assert t.name == "mytask"
    assert t.ordered is False
    assert t.feature_points_default
    assert np.allclose(t.poses[:, 2], [0, np.pi / 2, np.pi, -np.pi / 2])  # radians by default
    assert np.allclose(t.metric.G, Metric.default_for(t.poses).G)
    assert t.published_solution is None and t.penalties == {}


def test_feature_points_and_toml(tmp_path):
    toml = (
        'name = "square"\nangle_unit = "deg"\nordered = true\n'
        "poses = [[0, 0, 0], [1, 0, 90], [1, 1, 180]]\n"
        "feature_points = [[0, 0], [1, 0], [0, 1]]\nfeature_weights = [1, 2, 3]\n"
    )
    t = load_task(write(tmp_path, toml, "s.toml"))
    assert t.name == "square" and t.ordered and not t.feature_points_default
    assert np.allclose(t.metric.G, Metric.from_points([[0, 0], [1, 0], [0, 1]], [1, 2, 3]).G)
    assert np.isclose(t.poses[2, 2], np.pi)


def test_builtin_hsieh_task_with_its_published_solution():
    t = load_task(builtin_task_path("hsieh2017-9"))
    assert t.poses.shape == (9, 3) and t.ordered
    fb = t.published_solution
    assert fb is not None and np.isclose(fb.crank, 9.832) and np.isclose(fb.follower, 6.972)
    with pytest.raises(InputError) as e:
        builtin_task_path("no-such-task")
    assert e.value.field == "task"


GOOD = {"poses": [[0, 0, 0], [1, 0, 1], [1, 1, 2]]}


@pytest.mark.parametrize(
    "change, field",
    [
        ({"poses": None}, "poses"),
        ({"poses": []}, "poses"),
        ({"poses": [[0, 0, 0], [1, 0, 1]]}, "poses"),  # too few
        ({"poses": [[0, 0, 0], [1, 0], [1, 1, 2]]}, "poses[1]"),
        ({"poses": [[0, 0, 0], [1, 0, "a"], [1, 1, 2]]}, "poses[1]"),
        ({"poses": [[0, 0, 0], [1, 0, True], [1, 1, 2]]}, "poses[1]"),
        ({"poses": [[0, 0, 0], [1, 0, 1], [1, 1, 1e300]]}, "poses[2]"),
        ({"poses": [[0, 0, 0], [1, 0, 1], [0, 0, 0]]}, "poses[2]"),  # duplicate
        ({"angle_unit": "grad"}, "angle_unit"),
        ({"ordered": "yes"}, "ordered"),
        ({"name": ""}, "name"),
        ({"name": 3}, "name"),
        ({"units": 5}, "units"),
        ({"feature_points": [[0, 0], [1, 1], [2, 2]]}, "feature_points"),
        ({"feature_points": []}, "feature_points"),
        ({"feature_points": [[0, 0], [1, 0], [0, 1]], "feature_weights": [1, 1]}, "feature_weights"),
        ({"feature_weights": [1, 1, 1]}, "feature_weights"),
        ({"penalties": [1]}, "penalties"),
        ({"published_solution": 3}, "published_solution"),
        ({"published_solution": {"ground": [[0, 0], [1, 0]], "coupler": [[0, 0], [1, 0]],
                                 "crank": -1, "follower": 1}}, "published_solution.crank"),
        ({"colour": "red"}, "colour"),
    ],
)
def test_each_malformed_field_is_named(change, field):
    obj = {**GOOD, **change}
    if change.get("poses", 0) is None:
        del obj["poses"]
    with pytest.raises(InputError) as e:
        task_from_json(obj)
    assert e.value.field == field, str(e.value)


@pytest.mark.parametrize(
    "text", ["", "   ", "{", '{"poses": [[0, 0, NaN], [1, 0, 1], [1, 1, 2]]}', "[1, 2]", "\xff\xfe"],
)
def test_unreadable_files_raise_input_error(tmp_path, text):
    p = tmp_path / "bad.json"
    p.write_bytes(text.encode("latin-1"))
    with pytest.raises(InputError):
        load_task(p)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(InputError):
        load_task(tmp_path / "nope.json")
    with pytest.raises(InputError):
        load_task(tmp_path)


def test_load_fourbar_accepts_a_report_wrapper(tmp_path):
    fb = {"ground": [[0, 0], [4, 0]], "coupler": [[0, 0], [3, 1]], "crank": 1.0, "follower": 3.0,
          "note": "extra keys are ignored"}
    a = load_fourbar(write(tmp_path, fb, "a.json"))
    b = load_fourbar(write(tmp_path, {"fourbar": fb}, "b.json"))
    assert np.array_equal(a.params, b.params)
    with pytest.raises(InputError) as e:
        load_fourbar(write(tmp_path, {**fb, "crank": 0}, "c.json"))
    assert e.value.field == "fourbar.crank"
