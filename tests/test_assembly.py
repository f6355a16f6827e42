"""A four-bar that does not assemble (anywhere, or at some targets only) is a named state: in
``fourbar check`` (text and ``--json``), ``check --simulate`` and the report; never defects computed
from NaN (issue 16)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.circuits import analyse, assembly, no_motion_reason, target_list
from pipeline.cli import main
from pipeline.closest import ClosestPoses, closest_poses
from pipeline.fourbar import FourBar, configuration, loops
from pipeline.report import assemble, dumps
from pipeline.task import builtin_task_path, load_task

#: Crank angles of the brute-force assembly check.
BRUTE_SAMPLES = 4096
#: Relative margin by which a random four-bar must clear the assembly boundary for the brute force.
BOUNDARY_MARGIN = 1e-3


def strict(text: str):
    def reject(name: str):
        raise AssertionError(f"non-strict JSON token {name}")

    return json.loads(text, parse_constant=reject)


def far_apart() -> FourBar:
    """Crank and follower both of length 1 on pivots 10 apart, coupler 1: never closes."""
    return FourBar(np.array([[0.0, 0.0], [10.0, 0.0]]), np.array([[0.0, 0.0], [1.0, 0.0]]), 1.0, 1.0)


def too_close() -> FourBar:
    """|A − B0| ≤ 1.5 but the coupler and follower (1 and 5) need at least 4: never closes."""
    return FourBar(np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([[0.0, 0.0], [1.0, 0.0]]), 0.5, 5.0)


def crank_rocker() -> FourBar:
    return FourBar(np.array([[0.0, 0.0], [3.0, 0.5]]), np.array([[0.2, 0.1], [2.4, 0.9]]), 1.0, 2.6)


@pytest.fixture
def files(tmp_path):
    fb = tmp_path / "fb.json"
    fb.write_text(json.dumps(far_apart().to_json()))
    rep = tmp_path / "report.json"  # a report.json holding the four-bar is accepted too
    rep.write_text(json.dumps({"schema": "fourbar.report/1", "fourbar": too_close().to_json()}))
    ok = tmp_path / "ok.json"
    ok.write_text(json.dumps(crank_rocker().to_json()))
    return {"fb": str(fb), "report": str(rep), "ok": str(ok)}


def test_target_list_shows_runs_as_ranges():
    assert target_list(range(9)) == "targets 0–8"
    assert target_list([7, 0, 1, 2, 5, 8]) == "targets 0–2, 5, 7–8"
    assert target_list([4]) == "target 4"


@pytest.mark.parametrize("key", ["fb", "report"])
def test_check_json_names_the_state_exit_1_strict(files, capsys, key):
    """The issue's example: exit 1, strict JSON, the reason; defects null, every key still there."""
    code = main(["check", "hsieh2017-9", "--fourbar", files[key], "--json"])
    cap = capsys.readouterr()
    assert code == 1 and "Traceback" not in cap.err
    out = strict(cap.out)
    asm = out["assembly"]
    assert asm["assembled"] is False and asm["anywhere"] is False and asm["targets"] == list(range(9))
    assert "never meet" in asm["reason"] and "|h − ρ2| ≤ |A − B0| ≤ h + ρ2" in asm["reason"]
    assert out["defects"]["circuit"] is None and out["defects"]["branch"] is None
    assert out["defects"]["order"] is None
    assert all(r["circuit"] is None and r["distance"] is None for r in out["closest"])
    main(["check", "hsieh2017-9", "--fourbar", files["ok"], "--json"])
    good = strict(capsys.readouterr().out)
    assert set(out) == set(good) and set(out["defects"]) == set(good["defects"])
    assert set(out["closest"][0]) == set(good["closest"][0])
    assert good["assembly"] == {"assembled": True, "anywhere": True, "targets": [], "reason": None}


def test_the_reason_says_which_side_fails():
    assert "always above h + ρ2 = 2" in no_motion_reason(far_apart())
    assert "always below |h − ρ2| = 4" in no_motion_reason(too_close())


def test_check_text_names_the_state_not_defects(files, capsys):
    assert main(["check", "hsieh2017-9", "--fourbar", files["fb"]]) == 1
    text = capsys.readouterr().out
    assert "does not assemble at targets 0–8: the crank circle and the follower circle never meet" in text
    assert "YES" not in text and "defects: not judged" in text


def test_check_simulate_names_the_state(files, capsys):
    assert main(["check", "hsieh2017-9", "--fourbar", files["fb"], "--simulate", "--json"]) == 1
    sim = strict(capsys.readouterr().out)["simulation"]
    assert sim["verified"] is False and "does not assemble at targets 0–8" in sim["reason"]
    assert sim["analytic"]["defects"] == {"circuit": None, "branch": None, "order": None}
    assert sim["analytic"]["assembly"]["assembled"] is False


def test_assembles_only_at_some_targets():
    """A closest-pose result with no finite pose at targets 1 and 3 (numerical trouble of a search):
    those targets are named, the others keep their numbers, the defects are not judged."""
    task = load_task(builtin_task_path("hsieh2017-9"))
    fb = crank_rocker()
    cp = closest_poses(fb, task.poses, task.metric)
    bad = [1, 3]
    pose, phi, sig, circ, dist = (np.array(a, dtype=float) for a in
                                  (cp.pose, cp.crank_angle, cp.sigma, cp.circuit, cp.distance))
    pose[bad], phi[bad], sig[bad], dist[bad] = np.nan, np.nan, np.nan, np.inf
    circ[bad] = -1
    broken = ClosestPoses(pose, phi, sig, circ.astype(int), dist)
    a = analyse(fb, task, broken)
    assert not a.assembled and a.assembly.anywhere and a.assembly.targets == (1, 3)
    out = strict(dumps(a.to_json()))
    assert out["assembly"]["targets"] == [1, 3] and "numerical trouble" in out["assembly"]["reason"]
    assert out["defects"]["circuit"] is None
    assert [r["circuit"] is None for r in out["closest"]] == [j in bad for j in range(9)]
    assert out["closest"][0]["distance"] == pytest.approx(float(cp.distance[0]))
    assert all(j not in bad for v in out["defects"]["targets_by_circuit"].values() for j in v)


def test_report_names_the_state():
    asm = {"assembled": False, "anywhere": False, "targets": [0, 1, 2], "reason": "the circles never meet"}
    r = assemble({"assembled": False, "assembly": asm, "fourbar": far_apart().to_json()})
    assert r["status"] == "failed" and r["assembly"] == asm
    assert r["reasons"][0] == ("the synthesized four-bar does not assemble at targets 0–2: "
                               "the circles never meet")
    strict(dumps(r))


_len = st.floats(0.05, 20.0)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(g=_len, r1=_len, h=_len, r2=_len, gamma=st.floats(-math.pi, math.pi))
def test_assembles_anywhere_agrees_with_brute_force(g, r1, h, r2, gamma):
    """``anywhere`` (from the topology) against a brute-force sweep of the crank: the loop closes at
    some sampled crank angle exactly when the four-bar has a motion."""
    fb = FourBar(np.array([[0.0, 0.0], [g * math.cos(gamma), g * math.sin(gamma)]]),
                 np.array([[0.0, 0.0], [h, 0.0]]), r1, r2)
    A = r1 * np.exp(1j * np.linspace(-math.pi, math.pi, BRUTE_SAMPLES))
    e = np.abs(A - complex(*fb.ground[1]))
    slack = np.minimum(e - abs(h - r2), h + r2 - e)  # ≥ 0 where the loop closes
    scale = g + r1 + h + r2
    if abs(slack.max()) < BOUNDARY_MARGIN * scale:
        return  # on the boundary: the sampling cannot decide
    brute = bool(slack.max() > 0)
    task = load_task(builtin_task_path("hsieh2017-9"))
    asm = assembly(fb, closest_poses(fb, task.poses, task.metric))
    assert asm.anywhere == brute == bool(loops(fb))
    assert asm.assembled == brute
    if not brute:
        assert asm.targets == tuple(range(9)) and "never meet" in asm.reason
        assert not np.any(configuration(fb, np.linspace(-3, 3, 7), 1.0).valid)
