"""``fourbar check``: the JSON interface, the table, exit statuses and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.fourbar import FourBar, configuration, loops
from pipeline.task import builtin_task_path, read_document

ROW_KEYS = {"pose", "distance", "position_error", "angle_error_deg", "crank_angle_deg", "sigma", "circuit",
            "branch", "transmission_angle_deg"}


def _crank_rocker() -> FourBar:
    return FourBar(np.array([[0.0, 0.0], [3.0, 0.5]]), np.array([[0.2, 0.1], [2.4, 0.9]]), 1.0, 2.6)


def _write_case(tmp_path, circuits: list[int], ordered: bool = True) -> tuple[str, str]:
    fb = _crank_rocker()
    lp = loops(fb)
    poses = []
    for k, u in zip(circuits, np.linspace(0.1, 0.8, len(circuits)), strict=True):
        phi, sig = lp[k].crank(np.array([u]))
        poses.append(configuration(fb, phi, sig).pose[0].tolist())
    task = tmp_path / "task.json"
    task.write_text(json.dumps({"name": "t", "poses": poses, "ordered": ordered}))
    fbp = tmp_path / "fb.json"
    fbp.write_text(json.dumps(fb.to_json()))
    return str(task), str(fbp)


def test_json_output_has_the_documented_keys_and_exit_0_without_defect(tmp_path, capsys):
    task, fb = _write_case(tmp_path, [0, 0, 0, 0])
    assert main(["check", task, "--fourbar", fb, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["grashof"] == "crank-rocker"
    assert set(out["lengths"]) == {"ground", "crank", "coupler", "follower"}
    assert out["defects"]["circuit"] is False and out["defects"]["branch"] is False
    assert out["defects"]["order"] is False
    assert set(out["folding"]) == {"C1", "C2", "C3"}
    assert len(out["closest"]) == 4 and all(set(r) >= ROW_KEYS for r in out["closest"])
    assert max(r["distance"] for r in out["closest"]) < 1e-8


def test_circuit_defect_gives_exit_1_and_names_the_targets(tmp_path, capsys):
    task, fb = _write_case(tmp_path, [0, 1, 0, 1])
    assert main(["check", task, "--fourbar", fb, "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["defects"]["circuit"] is True and out["defects"]["order"] is True
    assert out["defects"]["targets_by_circuit"] == {"0": [0, 2], "1": [1, 3]}
    assert [r["circuit"] for r in out["closest"]] == [0, 1, 0, 1]


def test_table_and_builtin_task_name(tmp_path, capsys):
    pub = read_document(builtin_task_path("hsieh2017-9"))["published_solution"]
    fbp = tmp_path / "thesis.json"
    fbp.write_text(json.dumps({k: pub[k] for k in ("ground", "coupler", "crank", "follower")}))
    code = main(["check", "hsieh2017-9", "--fourbar", str(fbp)])
    text = capsys.readouterr().out
    assert code == 1  # the thesis' linkage puts targets 0 and 8 past the crank's dead points
    assert "non-Grashof" in text and "branch YES" in text and "circuit no" in text


@pytest.mark.parametrize(("argv", "needle"), [
    (["check", "no-such-task", "--fourbar", "x.json"], "task"),
    (["check", "TASK", "--fourbar", "/nonexistent/fb.json"], "fourbar"),
    (["check", "TASK", "--fourbar", "FB", "--mjcf", "m.xml"], "--mjcf"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, argv, needle):
    task, fb = _write_case(tmp_path, [0, 0, 0])
    argv = [task if a == "TASK" else fb if a == "FB" else a for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]


def test_simulate_without_or_with_the_verifier(tmp_path, capsys):
    task, fb = _write_case(tmp_path, [0, 0, 0])
    try:
        import pipeline.verify  # noqa: F401
    except ImportError:
        assert main(["check", task, "--fourbar", fb, "--simulate"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--simulate" in err[0]
        return
    code = main(["check", task, "--fourbar", fb, "--simulate", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert {"verdict", "verified", "reason"} <= set(out["simulation"])
    assert code == (0 if out["simulation"]["verified"] else 1)


def test_the_model_is_not_written_over_an_input_and_a_nan_names_the_four_bar(tmp_path, capsys):
    """``--mjcf`` naming the ``--fourbar`` file would have replaced the four-bar with XML; a NaN in
    the four-bar file was reported as the task's."""
    task, _ = _write_case(tmp_path, [0, 0, 0])
    fb = tmp_path / "fb.json"
    before = fb.read_text()
    code = main(["check", task, "--fourbar", str(fb), "--simulate", "--mjcf", str(fb)])
    err = capsys.readouterr().err.splitlines()
    assert code == 2 and len(err) == 1 and "--mjcf" in err[0] and "--fourbar" in err[0]
    assert fb.read_text() == before
    bad = tmp_path / "nan.json"
    bad.write_text('{"ground": [[0, 0], [NaN, 0]], "coupler": [[0, 0], [1, 0]], "crank": 1, "follower": 1}')
    code = main(["check", task, "--fourbar", str(bad)])
    err = capsys.readouterr().err.splitlines()
    assert code == 2 and err[0].startswith("fourbar check: error: fourbar: contains NaN")


def test_the_model_goes_to_a_new_file_and_a_model_mujoco_refuses_is_a_failed_dynamics(tmp_path, capsys):
    """``--mjcf`` naming a file that does not exist yet (the usual case) writes it; ``--dynamics`` for
    links so thin that MuJoCo refuses their inertia reports a failed dynamics (exit 1), as a run does,
    instead of a ModelError traceback."""
    task, fbp = _write_case(tmp_path, [0, 0, 0])
    model = tmp_path / "new" / "model.xml"
    model.parent.mkdir()
    code = main(["check", task, "--fourbar", fbp, "--simulate", "--mjcf", str(model)])
    capsys.readouterr()
    assert code in (0, 1) and model.read_text().startswith("<mujoco")
    doc = json.loads(open(task).read())
    thin = tmp_path / "thin.json"
    thin.write_text(json.dumps({**doc, "units": "m", "dynamics": {"section": [1e-6, 1e-6]}}))
    code = main(["check", str(thin), "--fourbar", fbp, "--dynamics", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 1 and out["dynamics"]["status"] == "failed" and "\n" not in out["dynamics"]["reason"]


def test_the_model_is_not_written_over_a_built_in_task(tmp_path, capsys):
    """The same-file guard compared ``--mjcf`` with the task's name, not its file: the model could
    replace a built-in task file of the package."""
    from pipeline.task import builtin_task_path

    fb = tmp_path / "fb.json"
    fb.write_text(json.dumps(read_document(builtin_task_path("hsieh2017-9"))["published_solution"]))
    path = builtin_task_path("hsieh2017-9")
    before = open(path).read()
    try:
        code = main(["check", "hsieh2017-9", "--fourbar", str(fb), "--simulate", "--mjcf", path])
        after = open(path).read()
    finally:  # (the package's file put back even when the guard fails)
        with open(path, "w") as fh:
            fh.write(before)
    err = capsys.readouterr().err.splitlines()
    assert code == 2 and "TASK" in err[0] and after == before


def test_an_empty_four_bar_file_says_what_a_four_bar_file_holds(tmp_path, capsys):
    empty = tmp_path / "fb.json"
    empty.write_text("")
    assert main(["check", "hsieh2017-9", "--fourbar", str(empty)]) == 2
    err = capsys.readouterr().err
    assert "fourbar:" in err and "ground, coupler, crank and follower" in err and "'poses'" not in err


def test_a_four_bar_too_small_to_square_is_reported_without_numpy_warnings(tmp_path, capsys):
    """Links of 1e-300 square to zero: the four-bar does not assemble (said so) and its margins are
    dashes; numpy's divide warnings went to stderr beside the report, and 'nan' into the table."""
    import warnings

    fb = tmp_path / "tiny.json"
    fb.write_text(json.dumps({"ground": [[0, 0], [1e-300, 0]], "coupler": [[0, 0], [1e-300, 1e-300]],
                              "crank": 1e-300, "follower": 1e-300}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        code = main(["check", builtin_task_path("hsieh2017-9"), "--fourbar", str(fb)])
    cap = capsys.readouterr()
    assert code == 1 and cap.err == ""
    assert "does not assemble" in cap.out and "C1 —" in cap.out and "nan" not in cap.out
