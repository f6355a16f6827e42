"""``fourbar run`` end to end: the run directory, its files, the report against a re-analysis.

The whole pipeline runs once (module fixture) on a small exact task: five ordered poses sampled on
one circuit of a known crank-rocker whose transmission angle stays within [55°, 98°], so the default
penalties do not fight the exact answer. Every file of the run directory is then checked with an
independent reader (mujoco compiles the MJCF, the mcap reader reads the log, Pillow opens the images)
and the report's numbers are recomputed from ``fourbar.json`` with ``closest_poses`` / ``analyse``.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest
from mcap.reader import make_reader
from PIL import Image

from pipeline.circuits import analyse
from pipeline.cli import main
from pipeline.closest import closest_poses
from pipeline.errors import InputError
from pipeline.executors import SerialExecutor
from pipeline.fourbar import FourBar, configuration, grashof
from pipeline.report import (
    REPORT_KEYS,
    STATUS_DEFECT,
    STATUS_FAILED,
    STATUS_INCONCLUSIVE,
    STATUS_OK,
    assemble,
    dumps,
)
from pipeline.runner import FILES, TMP_PREFIX, execute, safe_name
from pipeline.task import load_fourbar, load_task, task_from_json

#: Agreement of the report with a re-analysis (same code path, rounding only).
REANALYSIS_RTOL = 1e-9
#: An exact task must be refitted to this fraction of its scale.
EXACT_TOL = 1e-6
STARTS = 3
SEED = 7


def known_fourbar() -> FourBar:
    a = np.array([-0.5, -1.0])
    b = a + 3.5 * np.array([np.cos(0.3), np.sin(0.3)])
    return FourBar(np.array([[0.0, 0.0], [4.0, 0.5]]), np.array([a, b]), 1.0, 3.0)


def write_small_task(path: Path, name: str = "small crank-rocker") -> Path:
    fb = known_fourbar()
    phi = np.array([0.0, 1.2, 2.4, 3.6, 4.8]) + 0.3
    poses = configuration(fb, phi, 1.0).pose
    path.write_text(json.dumps({"name": name, "ordered": True, "units": "m", "poses": poses.tolist(),
                                "published_solution": fb.to_json()}))
    return path


def _strict(text: str) -> Any:
    def reject(name: str) -> None:
        raise AssertionError(f"non-standard JSON token {name}")

    return json.loads(text, parse_constant=reject)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One real ``fourbar run --json`` in this process; returns its exit code, stdout, stderr, paths."""
    base = tmp_path_factory.mktemp("run")
    task_path = write_small_task(base / "small.json")
    out = base / "runs"
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = main(["run", str(task_path), "--out", str(out), "--starts", str(STARTS), "--seed", str(SEED),
                     "--json", "--executor", "serial"])
    dirs = sorted(os.listdir(out))
    return {"code": code, "stdout": stdout.getvalue(), "stderr": stderr.getvalue(), "out": out,
            "dirs": dirs, "dir": out / dirs[0], "task_path": task_path}


def test_exit_status_and_directory(run: dict[str, Any]) -> None:
    report = _strict((run["dir"] / "report.json").read_text())
    assert run["code"] == report["exit_code"] == (0 if report["status"] == STATUS_OK else 1)
    assert run["code"] == 0, report["reasons"]  # an exact, drivable task: verified defect-free
    assert len(run["dirs"]) == 1, "one run, one directory, no temporary left behind"
    assert re.fullmatch(r"\d{8}T\d{6}Z-small-crank-rocker", run["dirs"][0])
    assert not any(d.startswith(TMP_PREFIX) for d in run["dirs"])


def test_json_option_prints_the_report_and_only_it(run: dict[str, Any]) -> None:
    report = _strict((run["dir"] / "report.json").read_text())
    assert _strict(run["stdout"]) == report
    assert run["stderr"].strip(), "the progress display goes to stderr"


def test_every_file_is_there(run: dict[str, Any]) -> None:
    report = _strict((run["dir"] / "report.json").read_text())
    assert report["files"] == FILES
    assert sorted(os.listdir(run["dir"])) == sorted(FILES.values())
    for name in FILES.values():
        assert (run["dir"] / name).stat().st_size > 0, name


def test_report_keys_and_status(run: dict[str, Any]) -> None:
    report = _strict((run["dir"] / "report.json").read_text())
    assert tuple(report) == REPORT_KEYS
    assert set(report["errors"]) >= {"metric_rms", "position_rms", "position_max", "angle_max_deg"}
    assert set(report["defects"]) >= {"circuit", "branch", "order"}
    sim = report["simulation"]
    assert set(sim) >= {"verdict", "verified", "reason", "per_target", "max_gap", "steps",
                        "circuit_consistent"}
    assert len(sim["per_target"]) == 5
    found = [k for k in ("circuit", "branch", "order") if report["defects"][k]]
    verified = sim["verdict"] == "verified" and not found
    assert (report["status"] == STATUS_OK) == verified
    assert (report["reasons"] == []) == verified
    for k in found:
        assert f"{k} defect" in report["reasons"]
    if verified:
        assert all(t["reached"] for t in sim["per_target"])
    assert set(report["timings"]) >= {"synthesis", "simulation", "recording", "figures", "figures_wait",
                                      "total", "html"}
    assert report["synthesis"]["starts"] == STARTS and report["synthesis"]["seed"] == SEED
    assert report["synthesis"]["penalties"]["transmission"]["min_deg"] == 30.0
    assert report["synthesis"]["penalties"]["drivable"]["enabled"] is True
    assert report["drivable"]["drivable"] == (report["status"] != "failed")


def test_task_json_is_the_task_as_run(run: dict[str, Any]) -> None:
    given = load_task(run["task_path"])
    as_run = load_task(run["dir"] / "task.json")
    np.testing.assert_allclose(as_run.poses, given.poses, rtol=0, atol=1e-15)
    np.testing.assert_allclose(as_run.metric.G, given.metric.G, rtol=1e-15)
    assert as_run.ordered and as_run.name == given.name


def test_report_matches_a_reanalysis_of_fourbar_json(run: dict[str, Any]) -> None:
    report = _strict((run["dir"] / "report.json").read_text())
    task = load_task(run["dir"] / "task.json")
    fb = load_fourbar(run["dir"] / "fourbar.json")
    assert FourBar.from_json(report["fourbar"]).params.tolist() == fb.params.tolist()
    cp = closest_poses(fb, task.poses, task.metric)
    # errors recomputed here from the closest poses, independently of the report's code
    pos = np.hypot(*(cp.pose[:, :2] - task.poses[:, :2]).T)
    ang = np.degrees(np.abs((cp.pose[:, 2] - task.poses[:, 2] + np.pi) % (2 * np.pi) - np.pi))
    e = report["errors"]
    scale = task.scale
    for key, value in (("metric_rms", np.sqrt(np.mean(cp.distance**2))), ("position_rms",
                       np.sqrt(np.mean(pos**2))), ("position_max", pos.max()), ("angle_max_deg", ang.max())):
        assert e[key] == pytest.approx(value, rel=REANALYSIS_RTOL, abs=1e-12 * scale), key
    for row, d, p, a in zip(report["closest"], cp.distance, pos, ang, strict=True):
        assert row["distance"] == pytest.approx(d, rel=REANALYSIS_RTOL, abs=1e-12 * scale)
        assert row["position_error"] == pytest.approx(p, rel=REANALYSIS_RTOL, abs=1e-12 * scale)
        assert row["angle_error_deg"] == pytest.approx(a, rel=REANALYSIS_RTOL, abs=1e-9)
    fresh = analyse(fb, task, cp).to_json()
    for k in ("circuit", "branch", "order"):
        assert report["defects"][k] == fresh["defects"][k]
    assert report["grashof"] == fresh["grashof"] == str(grashof(fb))
    assert [r["circuit"] for r in report["closest"]] == [r["circuit"] for r in fresh["closest"]]
    # an exact task is refitted (recovery of a known answer)
    assert e["position_max"] <= EXACT_TOL * scale
    # the published linkage (the exact one here) is measured the same way: zero error, no defect
    pub = report["published"]
    assert pub is not None and pub["errors"]["position_max"] <= 1e-9 * scale
    assert not any(pub["defects"][k] for k in ("circuit", "branch", "order"))


def test_mjcf_compiles_and_starts_closed(run: dict[str, Any]) -> None:
    model = mujoco.MjModel.from_xml_path(str(run["dir"] / "model.xml"))
    assert model.neq >= 1 and model.njnt >= 3
    data = mujoco.MjData(model)
    if model.nkey:
        mujoco.mj_resetDataKeyframe(model, data, 0)
    mujoco.mj_forward(model, data)
    assert model.joint("crank").id >= 0


def test_mcap_reads_back(run: dict[str, Any]) -> None:
    report = _strict((run["dir"] / "report.json").read_text())
    with open(run["dir"] / "motion.mcap", "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None
        topics = {c.topic: cid for cid, c in summary.channels.items()}
        assert {"/tf", "/fourbar/state", "/fourbar/targets"} <= set(topics)
        counts = summary.statistics.channel_message_counts
        assert counts[topics["/fourbar/state"]] == report["simulation"]["steps"] + 1 or \
            counts[topics["/fourbar/state"]] == report["simulation"]["steps"]
        states = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/fourbar/state"])]
        attachments = list(reader.iter_attachments())
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert meta["fourbar.run"]["units"] == "m"  # (what the positions are in: Foxglove reads metres)
    assert len(states) == counts[topics["/fourbar/state"]]
    assert all(np.isfinite(s["crank_angle"]) for s in states)
    xml = (run["dir"] / "model.xml").read_text()
    assert any(a.data.decode() == xml for a in attachments), "the MJCF travels with the log"


def test_figures_open(run: dict[str, Any]) -> None:
    for role in ("figure_poses", "figure_residual", "figure_coupler_curve"):
        with Image.open(run["dir"] / FILES[role]) as im:
            assert im.format == "PNG" and min(im.size) > 100
    with Image.open(run["dir"] / "motion.gif") as im:
        assert im.format == "GIF" and im.n_frames > 10


def test_log_tells_the_story(run: dict[str, Any]) -> None:
    log = (run["dir"] / "run.log").read_text()
    report = _strict((run["dir"] / "report.json").read_text())
    assert "synthesis" in log and "simulation" in log and f"status {report['status']}" in log


# --- failure paths (cheap: no synthesis) -------------------------------------------------------
def test_interrupt_leaves_nothing(tmp_path: Path) -> None:
    task = write_small_task(tmp_path / "t.json")

    def interrupt(line: str) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        execute(task, out=tmp_path / "out", progress=interrupt)
    assert not (tmp_path / "out").exists()  # (made by the run, removed with it)


def test_a_failed_run_keeps_the_folders_it_did_not_make(tmp_path: Path) -> None:
    """Only the folders the run made are removed with it: an ``--out`` that existed stays, with what
    it holds."""
    out = tmp_path / "out"
    (out / "earlier").mkdir(parents=True)

    def interrupt(line: str) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        execute(write_small_task(tmp_path / "t.json"), out=out / "new" / "deeper", progress=interrupt)
    assert os.listdir(out) == ["earlier"]


def test_failure_in_a_stage_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import pipeline.synthesis

    def broken(*args: Any, **kwargs: Any) -> None:
        raise RuntimeError("stage failed")

    monkeypatch.setattr(pipeline.synthesis, "synthesize", broken)
    with pytest.raises(RuntimeError, match="stage failed"):
        execute(write_small_task(tmp_path / "t.json"), out=tmp_path / "out")
    assert not (tmp_path / "out").exists()  # (made by the run, removed with it)


# --- the figures drawn beside the simulation (local worker processes) ---------------------------------
BESIDE = """
import importlib, json, sys
from pipeline.executors import ProcessExecutor
from pipeline.runner import execute

task, out, preload = sys.argv[1], sys.argv[2], tuple(sys.argv[3:])
for m in preload:  # here too: the figures' process may be forked from this one
    importlib.import_module(m)
with ProcessExecutor(workers=2, preload=preload) as ex:
    try:
        outcome = execute(task, out=out, starts=STARTS, seed=SEED, executor=ex)
    except RuntimeError as e:
        print(json.dumps({"error": f"{type(e).__name__}: {e}"}))
    else:
        print(json.dumps({"run_dir": outcome.run_dir, "imported": sorted(
            m for m in ("matplotlib", "PIL", "playwright") if m in sys.modules)}))
"""


def _beside(task: Path, out: Path, *preload: str) -> dict[str, Any]:
    """A run on two local worker processes in a process of its own (so that its fork server is new and
    gets ``preload``, and the process its workers are forked from has imported it); what it printed."""
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent),
                                                         os.environ.get("PYTHONPATH", "")])}
    code = BESIDE.replace("STARTS", str(STARTS)).replace("SEED", str(SEED))
    done = subprocess.run([sys.executable, "-c", code, str(task), str(out), *preload], env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return dict(json.loads(done.stdout))


def _without_times(report: Any) -> Any:
    """A report without what depends on the machine's speed: timings, each start's seconds."""
    if isinstance(report, dict):
        return {k: _without_times(v) for k, v in report.items() if k not in ("timings", "seconds")}
    if isinstance(report, list):
        return [_without_times(v) for v in report]
    return report


def test_figures_drawn_beside_the_simulation_are_those_drawn_here(run: dict[str, Any],
                                                                  tmp_path: Path) -> None:
    beside = _beside(run["task_path"], tmp_path / "out")
    assert beside["imported"] == [], "the run's own process drew nothing: matplotlib loaded elsewhere"
    here, there = run["dir"], Path(beside["run_dir"])
    assert sorted(os.listdir(there)) == sorted(os.listdir(here))
    for name in ("figure_poses", "figure_residual", "figure_coupler_curve", "animation", "mcap", "mjcf",
                 "fourbar", "task"):
        assert (there / FILES[name]).read_bytes() == (here / FILES[name]).read_bytes(), name
    report = _strict((there / FILES["report"]).read_text())
    assert _without_times(report) == _without_times(_strict((here / FILES["report"]).read_text()))
    # timings: this process's stages follow one another within the total; the drawing ran beside them
    t = report["timings"]
    stages = ("load", "compile", "synthesis", "analysis", "simulation", "recording", "figures_wait", "html")
    assert t["total"] >= sum(t[s] for s in stages)
    assert t["figures"] > 0 and t["figures_wait"] >= 0


def test_a_figure_that_fails_beside_fails_the_run_and_leaves_nothing(run: dict[str, Any],
                                                                      tmp_path: Path) -> None:
    out = tmp_path / "out"
    beside = _beside(run["task_path"], out, "broken_figures")
    assert beside == {"error": "RuntimeError: the coupler curve broke"}
    assert not out.exists(), "no run directory, no temporary folder, no folder made for them"


def test_bad_options_raise_before_anything_exists(tmp_path: Path) -> None:
    task = write_small_task(tmp_path / "t.json")
    for kwargs in ({"starts": 0}, {"seed": -1}, {"starts": True}, {"seed": 1.5}):
        with pytest.raises(InputError):
            execute(task, out=tmp_path / "out", **kwargs)
    assert not (tmp_path / "out").exists()


def test_safe_name() -> None:
    assert safe_name("small crank-rocker") == "small-crank-rocker"
    assert safe_name("s_1e+06") == "s_1e+06"  # not s_1e-06, the opposite exponent
    assert safe_name("../../etc/passwd") == "etc-passwd"
    assert safe_name("Ω") == "task"
    assert len(safe_name("x" * 500)) == 60


# --- report assembly ----------------------------------------------------------------------------
def _parts(**over: Any) -> dict[str, Any]:
    parts: dict[str, Any] = {
        "fourbar": known_fourbar().to_json(),
        "errors": {"metric_rms": 0.1, "position_rms": 0.1, "position_max": 0.2, "angle_max_deg": 1.0},
        "closest": [{"distance": 0.1}],
        "defects": {"circuit": False, "branch": False, "order": False},
        "simulation": {"verdict": "verified", "verified": True, "reason": ""},
    }
    parts.update(over)
    return parts


def test_report_verified() -> None:
    r = assemble(_parts())
    assert (r["status"], r["exit_code"], r["reasons"]) == (STATUS_OK, 0, [])


def test_report_defect_is_exit_1_with_reason() -> None:
    r = assemble(_parts(defects={"circuit": True, "branch": False, "order": False}))
    assert r["status"] == STATUS_DEFECT and r["exit_code"] == 1 and "circuit defect" in r["reasons"]
    r = assemble(_parts(simulation={"verdict": "inconclusive", "reason": "near a change point"}))
    assert r["exit_code"] == 1 and any("near a change point" in x for x in r["reasons"])


def test_a_failed_dynamics_sweep_is_not_verified() -> None:
    """A task that asked for its torque and did not get it is inconclusive (exit 1), its reason the
    sweep's; an ok sweep, or a task without a dynamics block (no object), stays verified."""
    failed = {"status": "failed", "reason": "MuJoCo warnings {'BADQACC': 1}", "torque_peak_Nm": None}
    r = assemble(_parts(dynamics=failed))
    assert (r["status"], r["exit_code"]) == (STATUS_INCONCLUSIVE, 1)
    assert r["reasons"] == ["dynamics failed: MuJoCo warnings {'BADQACC': 1}"]
    assert r["dynamics"] == failed
    assert assemble(_parts(dynamics={"status": "ok", "reason": "2000 steps"}))["status"] == STATUS_OK
    assert assemble(_parts(dynamics=None))["status"] == STATUS_OK
    # a defect still decides first; the dynamics reason is kept beside it
    r = assemble(_parts(dynamics=failed, defects={"circuit": True, "branch": False, "order": False}))
    assert r["status"] == STATUS_DEFECT and r["reasons"][-1].startswith("dynamics failed: ")


def test_report_never_holds_nan() -> None:
    r = assemble(_parts(errors={"metric_rms": float("nan"), "position_rms": np.float64("inf")},
                        closest=[{"distance": np.nan}]))
    assert r["status"] == STATUS_FAILED and r["exit_code"] == 1
    assert "non-finite value at errors.metric_rms" in r["reasons"]
    assert "non-finite value at closest[0].distance" in r["reasons"]
    text = dumps(r)  # allow_nan=False would raise on a NaN
    assert _strict(text)["errors"]["metric_rms"] is None


def test_report_not_assembled_is_failed() -> None:
    r = assemble(_parts(assembled=False, simulation=None))
    assert r["status"] == STATUS_FAILED and "does not assemble" in r["reasons"][0]


def test_numerical_trouble_is_a_status_not_an_exception(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """A multi-start whose best four-bar went non-finite still finishes: status failed, exit 1,
    strict JSON with nulls, and a complete (if short) run directory."""
    import pipeline.synthesis
    from pipeline.closest import ClosestPoses

    class Diverged:
        fourbar = FourBar(np.full((2, 2), np.nan), np.array([[0.0, 0.0], [1.0, 0.0]]), np.nan, 1.0)
        closest = ClosestPoses(np.full((5, 3), np.nan), np.full(5, np.nan), np.full(5, np.nan),
                               np.full(5, -1), np.full(5, np.inf))
        status = "diverged"
        history = ()
        candidates = ()
        feasible = False

    monkeypatch.setattr(pipeline.synthesis, "synthesize", lambda *a, **k: Diverged())
    outcome = execute(write_small_task(tmp_path / "t.json"), out=tmp_path / "out")
    assert outcome.exit_code == 1
    report = _strict(Path(outcome.run_dir, "report.json").read_text())
    assert report["status"] == STATUS_FAILED and report["simulation"] is None
    assert report["errors"]["metric_rms"] is None
    assert "does not assemble" in report["reasons"][0]
    assert set(report["files"].values()) == set(os.listdir(outcome.run_dir))


def test_publish_never_overwrites(tmp_path: Path) -> None:
    """Two runs of one task in the same second get distinct names; an existing run is untouched."""
    from pipeline.runner import _publish

    out = tmp_path / "out"
    (out / "20261213T000000Z-t").mkdir(parents=True)
    (out / "20261213T000000Z-t" / "report.json").write_text("{}")
    names = []
    for _ in range(2):
        tmp = out / f"{TMP_PREFIX}x"
        tmp.mkdir()
        (tmp / "report.json").write_text('{"new": true}')
        names.append(os.path.basename(_publish(str(tmp), str(out), "20261213T000000Z-t")))
    assert names == ["20261213T000000Z-t-2", "20261213T000000Z-t-3"]
    assert (out / "20261213T000000Z-t" / "report.json").read_text() == "{}"
    assert not any(n.startswith(TMP_PREFIX) for n in os.listdir(out))


def test_summary_names_errors_with_units_type_defects_verdict_and_files(run: dict[str, Any]) -> None:
    from pipeline.cli.run import summary

    report = _strict((run["dir"] / "report.json").read_text())
    text = "\n".join(summary(report, str(run["dir"])))
    assert "(m)" in text and "position RMS" in text and "angle max" in text
    assert report["grashof"] in text and "defects: none" in text
    assert f"simulation  {report['simulation']['verdict']}" in text
    assert str(run["dir"]) in text and "motion.mcap" in text


def test_a_four_bar_beyond_the_input_bound_is_a_result_not_bad_input(tmp_path) -> None:
    """Targets within the 1e9 bound of a task file can give a four-bar beyond it (here 3e11): the run
    ends with its status; the page read the four-bar back as a user's file and ended the run as bad
    input (exit 2) after every stage had run."""
    poses = [[1.88e8, 1.21e8, -51.6], [1.33e8, 1.81e8, 0.0], [6.3e7, 1.98e8, 40.1], [-4e6, 1.71e8, 86.0],
             [-2.7e7, 1.03e8, 120.0]]
    task = task_from_json({"name": "huge", "angle_unit": "deg", "poses": poses})
    outcome = execute(task, out=tmp_path / "runs", starts=4, seed=0, executor=SerialExecutor())
    fb = outcome.report["fourbar"]
    assert max(abs(v) for p in fb["ground"] + fb["coupler"] for v in p) > 1e9  # (the case in point)
    assert outcome.report["status"] in ("verified", "defect", "inconclusive")
    assert (Path(outcome.run_dir) / "report.html").stat().st_size > 0


def test_a_linkage_mujoco_cannot_model_still_gets_its_animation(tmp_path) -> None:
    """Targets 1e-7 apart: MuJoCo refuses the model (no trajectory), and the animation falls back to
    the analytic motion of the first target's circuit, found from its crank angle: the closest poses'
    ``circuit`` numbers the drivable arcs, and indexing the loops with it raised IndexError."""
    task = task_from_json({"name": "tiny", "poses": [[0, 0, 0], [1e-7, 0, 0.3], [2e-7, 0.5e-7, 0.6],
                                                     [1e-7, 2e-7, 0.9]]})
    outcome = execute(task, out=tmp_path / "runs", starts=4, seed=0, executor=SerialExecutor())
    assert outcome.report["status"] == "inconclusive"
    assert "MuJoCo cannot build a model" in outcome.report["simulation"]["reason"]
    with Image.open(Path(outcome.run_dir) / "motion.gif") as gif:
        assert gif.n_frames > 1
