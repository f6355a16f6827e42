"""The task's own requirements (link-length bounds, a turning crank, the transmission angle outside
drivable mode) judged on the answer: a run or a check whose four-bar breaks one is not verified.

Before, a run with length bounds no four-bar could meet ranked its starts as infeasible, returned the
best of them and still said ``verified`` with exit status 0 (``synthesis.feasible`` false, no reason).
"""

from __future__ import annotations

import contextlib
import io
import json
import os

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.closest import closest_poses
from pipeline.fourbar import FourBar, configuration, crank_turns_fully
from pipeline.metric import Metric
from pipeline.penalties import REQUIREMENT_GROUPS, PenaltySettings, requirements
from pipeline.report import STATUS_DEFECT, STATUS_OK, assemble


def _crank_rocker() -> FourBar:
    return FourBar(np.array([[0.0, 0.0], [3.0, 0.5]]), np.array([[0.2, 0.1], [2.4, 0.9]]), 1.0, 2.6)


def _task(fb: FourBar, tmp_path, penalties: dict) -> tuple[str, str]:
    poses = configuration(fb, np.linspace(0.2, 2.2, 5), 1.0).pose
    task = tmp_path / "task.json"
    task.write_text(json.dumps({"name": "bounded", "ordered": True, "poses": poses.tolist(),
                                "penalties": penalties}))
    fbp = tmp_path / "fb.json"
    fbp.write_text(json.dumps(fb.to_json()))
    return str(task), str(fbp)


def _closest(fb: FourBar):
    poses = configuration(fb, np.linspace(0.2, 2.2, 5), 1.0).pose
    return closest_poses(fb, poses, Metric.default_for(poses))


def test_lengths_inside_and_outside_their_bounds() -> None:
    fb = _crank_rocker()
    lengths = {"ground": fb.ground_length, "crank": fb.crank, "coupler": fb.coupler_length,
               "follower": fb.follower}
    inside = PenaltySettings.from_json({"lengths": {"min": 0.5, "max": 4.0}})
    r = requirements(fb, None, inside, True)
    assert r == {"met": True, "checked": ["lengths"], "broken": [], "details": []}
    # one link over its own bound: named, with its length and the bound
    tight = PenaltySettings.from_json({"lengths": {"max": {"follower": 2.0}, "min": {"crank": 1.5}}})
    r = requirements(fb, None, tight, True)
    assert not r["met"] and r["broken"] == ["lengths"]
    assert r["details"] == [f"crank {lengths['crank']:.4g} below its minimum 1.5",
                            f"follower {lengths['follower']:.4g} above its maximum 2"]


def test_crank_requirement_judged_from_the_shape() -> None:
    rocker = _crank_rocker()
    assert crank_turns_fully(rocker)
    on = PenaltySettings.from_json({"crank": True})
    assert requirements(rocker, None, on, True)["met"]
    # non-Grashof (s + l = 2 + 3 > p + q = 2.2 + 2.4): the crank rocks
    rocks = FourBar(np.array([[0.0, 0.0], [3.0, 0.0]]), np.array([[0.0, 0.0], [2.2, 0.0]]), 2.0, 2.4)
    assert not crank_turns_fully(rocks)
    r = requirements(rocks, None, on, True)
    assert r["broken"] == ["crank"] and "does not turn fully" in r["details"][0]


def test_transmission_is_the_arcs_in_drivable_mode_and_judged_here_outside_it() -> None:
    fb = _crank_rocker()
    cl = _closest(fb)
    drivable = PenaltySettings.from_json({"drivable": True, "transmission": {"min_deg": 85.0}})
    assert "transmission" not in requirements(fb, cl, drivable, True)["checked"]
    rows = PenaltySettings.from_json({"drivable": False, "transmission": {"min_deg": 85.0}})
    r = requirements(fb, cl, rows, True)
    assert r["checked"] == ["transmission"] and r["broken"] == ["transmission"]
    assert "outside [85°, 95°]" in r["details"][0]
    loose = PenaltySettings.from_json({"drivable": False, "transmission": {"min_deg": 1.0}})
    assert requirements(fb, cl, loose, True)["met"]


def test_nothing_is_checked_with_the_penalties_off() -> None:
    r = requirements(_crank_rocker(), None, PenaltySettings.off(), True)
    assert r == {"met": True, "checked": [], "broken": [], "details": []}
    assert set(REQUIREMENT_GROUPS) == {"transmission", "crank", "lengths"}


def test_a_requirement_not_met_is_a_defect_with_its_reason() -> None:
    base = {"fourbar": _crank_rocker().to_json(), "errors": {"metric_rms": 0.1},
            "closest": [{"distance": 0.1}], "defects": {"circuit": False, "branch": False, "order": False},
            "simulation": {"verdict": "verified", "verified": True, "reason": ""}}
    ok = assemble({**base, "requirements": {"met": True, "checked": ["lengths"], "broken": [],
                                            "details": []}})
    assert (ok["status"], ok["exit_code"]) == (STATUS_OK, 0)
    bad = assemble({**base, "requirements": {"met": False, "checked": ["lengths"], "broken": ["lengths"],
                                             "details": ["crank 31.4 above its maximum 0.01"]}})
    assert (bad["status"], bad["exit_code"]) == (STATUS_DEFECT, 1)
    assert bad["reasons"] == ["requirement not met: crank 31.4 above its maximum 0.01"]


def test_check_exit_1_when_the_given_four_bar_breaks_a_bound(tmp_path, capsys) -> None:
    fb = _crank_rocker()
    task, fbp = _task(fb, tmp_path, {"lengths": {"max": 2.0}})
    assert main(["check", task, "--fourbar", fbp, "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["defects"] == {**out["defects"], "circuit": False, "branch": False}
    assert out["requirements"]["broken"] == ["lengths"]
    assert main(["check", task, "--fourbar", fbp]) == 1
    assert "requirements (lengths): NOT met: ground" in capsys.readouterr().out
    task, fbp = _task(fb, tmp_path, {"lengths": {"max": 4.0}})
    code = main(["check", task, "--fourbar", fbp, "--json"])
    out = json.loads(capsys.readouterr().out)
    assert out["requirements"]["met"] is True
    assert code == (0 if out["drivable"]["drivable"] else 1)


@pytest.mark.parametrize("bound, met", [(1e-3, False), (1e3, True)])
def test_a_run_whose_answer_breaks_the_bounds_is_not_verified(tmp_path, bound, met) -> None:
    task, _ = _task(_crank_rocker(), tmp_path, {"lengths": {"max": bound}})
    out = tmp_path / "runs"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(io.StringIO()):
        code = main(["run", task, "--out", str(out), "--starts", "2", "--json", "--executor", "serial"])
    report = json.loads(stdout.getvalue())
    on_disk = json.loads((out / os.listdir(out)[0] / "report.json").read_text())
    assert report["requirements"] == on_disk["requirements"]
    assert report["requirements"]["met"] is met
    assert report["requirements"]["met"] == report["synthesis"]["feasible"] or not met
    if met:
        assert code == report["exit_code"]
        assert not any(r.startswith("requirement not met") for r in report["reasons"])
    else:
        assert code == 1 and report["status"] == STATUS_DEFECT
        assert report["synthesis"]["feasible"] is False
        said = [r for r in report["reasons"] if r.startswith("requirement not met: ")]
        assert len(said) == 1 and "crank" in said[0] and "above its maximum 0.001" in said[0]
