"""``fourbar exact``: the JSON interface, the table, the figure, exit statuses and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.task import builtin_task_path, load_task

SOLUTION_KEYS = {"fourbar", "grashof", "defects", "drivable", "residual"}


def _strict(text: str):
    def bad(name):
        raise AssertionError(f"non-strict JSON token {name}")

    return json.loads(text, parse_constant=bad)


def _write(tmp_path, poses, name="t.json", **extra) -> str:
    p = tmp_path / name
    p.write_text(json.dumps({"name": "t", "poses": np.asarray(poses).tolist(), **extra}))
    return str(p)


def test_figure3_lists_the_generating_fourbar_and_says_it_is_defective(capsys):
    assert main(["exact", "figure3-5", "--json"]) == 0
    out = _strict(capsys.readouterr().out)
    assert set(out) == {"poses_used", "dyads", "solutions"}
    assert out["poses_used"] == [0, 1, 2, 3, 4]
    assert all(d["kind"] == "revolute" for d in out["dyads"]) and len(out["dyads"]) == 2
    pub = load_task(builtin_task_path("figure3-5")).published_solution
    hits = []
    for s in out["solutions"]:
        assert set(s) == SOLUTION_KEYS
        assert set(s["fourbar"]) == {"ground", "coupler", "crank", "follower"}
        g = np.array(s["fourbar"]["ground"])
        if min(np.abs(g - pub.ground).max(), np.abs(g[::-1] - pub.ground).max()) < 1e-9:
            hits.append(s)
    assert len(hits) == 1
    assert hits[0]["defects"]["circuit"] is True and hits[0]["drivable"] is False
    assert hits[0]["residual"] < 1e-12
    assert main(["exact", "figure3-5"]) == 0
    text = capsys.readouterr().out
    assert "DEFECTIVE (circuit defect)" in text and "rocker" in text


def test_more_than_five_poses_warns_and_names_the_five_used(capsys):
    assert main(["exact", "hsieh2017-59", "--json"]) == 0
    cap = capsys.readouterr()
    out = _strict(cap.out)
    warn = [line for line in cap.err.splitlines() if "warning" in line]
    assert len(warn) == 1 and "59 poses" in warn[0] and str(out["poses_used"]) in warn[0]
    assert len(out["poses_used"]) == 5
    assert min(s["residual"] for s in out["solutions"]) < 1e-10  # the generating linkage, all 59 poses
    assert len(out["solutions"]) == 6


def test_no_fourbar_is_exit_1(tmp_path, capsys):
    rng = np.random.default_rng(135)  # five poses without a real Burmester point
    poses = np.column_stack([rng.uniform(-1, 1, (5, 2)), rng.uniform(-1.2, 1.2, 5)])
    assert main(["exact", _write(tmp_path, poses), "--json"]) == 1
    out = _strict(capsys.readouterr().out)
    assert out["solutions"] == [] and out["dyads"] == []


def test_out_writes_the_json_and_the_figure(tmp_path, capsys):
    out = tmp_path / "exact"
    assert main(["exact", "figure3-5", "--json", "--out", str(out)]) == 0
    printed = _strict(capsys.readouterr().out)
    assert _strict((out / "exact.json").read_text()) == printed
    png = (out / "burmester.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert sorted(p.name for p in out.iterdir()) == ["burmester.png", "exact.json"]


def test_out_makes_missing_parents_and_removes_them_when_writing_fails(tmp_path, capsys, monkeypatch):
    """``--out`` makes its parents as ``fourbar run --out`` does (it used to refuse a missing parent),
    and a failed write removes every folder it made."""
    out = tmp_path / "a" / "b" / "exact"
    assert main(["exact", "figure3-5", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["burmester.png", "exact.json"]
    capsys.readouterr()

    import errno

    import pipeline.burmester_plot

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(pipeline.burmester_plot, "plot_burmester", full)
    out = tmp_path / "c" / "d" / "exact"
    assert main(["exact", "figure3-5", "--out", str(out)]) == 2
    assert "No space left" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


def test_bad_penalties_are_refused_before_the_warning_about_the_poses(tmp_path, capsys):
    poses = np.column_stack([np.linspace(0, 1, 7), np.linspace(0, 0.5, 7) ** 2, np.linspace(0, 0.6, 7)])
    assert main(["exact", _write(tmp_path, poses, penalties={"nonsense": 1})]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "penalties" in err[0], err


@pytest.mark.parametrize("case", ["missing", "four", "coincident", "out-is-file"])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, case):
    rng = np.random.default_rng(0)
    poses = np.column_stack([rng.uniform(-1, 1, (5, 2)), rng.uniform(-1, 1, 5)])
    out = tmp_path / "out"
    argv = ["exact", _write(tmp_path, poses), "--out", str(out)]
    if case == "missing":
        argv[1] = str(tmp_path / "nope.json")
    elif case == "four":
        argv[1] = _write(tmp_path, poses[:4], "four.json")
    elif case == "coincident":
        poses[4] = poses[2] + 1e-9
        argv[1] = _write(tmp_path, poses, "co.json")
    else:
        out.write_text("x")
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0]
    needle = {"missing": "task", "four": "five poses", "coincident": "poses 2 and 4",
              "out-is-file": "--out"}[case]
    assert needle in err[0]
    assert (not out.exists()) if case != "out-is-file" else out.read_text() == "x"


def test_help_describes_the_command(capsys):
    with pytest.raises(SystemExit) as e:
        main(["exact", "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert "Burmester" in text and "--out" in text and "--json" in text
