"""Every input path fuzzed (issue 16): task files (JSON and TOML), four-bar files and report.json,
MCAP logs, and the options of every command. The property (``pipeline.bench.fuzzing``): exit status 0,
1 or 2; no traceback; with ``--json`` strict JSON on stdout; nothing written on exit 2.

The CI profile (``fourbar-fuzz-ci``: fixed seed, :data:`~pipeline.bench.fuzzing.CI_EXAMPLES` inputs per
path) is selected by default; ``FOURBAR_FUZZ_PROFILE=fourbar-fuzz-bench`` runs the long one here too
(``fourbar bench fuzz`` is the usual way). Each bug the fuzzing found is kept below as a regression
example.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib

import pytest

fz = pytest.importorskip("pipeline.bench.fuzzing", exc_type=ImportError)  # needs hypothesis (dev extra)
from hypothesis import given  # noqa: E402
from hypothesis import settings as hsettings  # noqa: E402

PROFILE = os.environ.get("FOURBAR_FUZZ_PROFILE", fz.CI_PROFILE)


@pytest.fixture
def sandbox(tmp_path):
    return str(tmp_path)


@pytest.mark.parametrize("path", sorted(fz.PATHS))
def test_every_generated_input_keeps_the_promises(path, tmp_path):
    seen: list[fz.Result] = []
    fz.explore(path, hsettings.get_profile(PROFILE).max_examples, seen.append, profile=PROFILE,
               sandbox=str(tmp_path), raise_on_problem=True)
    ran = [r for r in seen if not r.skipped]
    assert ran, "every case was skipped"
    assert {r.code for r in ran} <= {0, 1, 2}
    if path != "mcap":  # the generators reach past validation, not only bad input
        assert any(r.code in (0, 1) for r in ran), f"{path}: no input was accepted"


# --- regressions: each bug the fuzzing found -----------------------------------------------------------
def _fourbar(**over):
    return json.dumps({**fz.GOOD_FOURBAR, **over}).encode()


def _log(messages: dict[str, list[bytes]] | None = None, metadata: dict[str, dict[str, str]] | None = None
         ) -> bytes:
    """An intact MCAP file: topic → message payloads (one channel each), and metadata records."""
    import io

    from mcap.writer import Writer

    buf = io.BytesIO()
    w = Writer(buf)
    w.start(profile="", library="test")
    for topic, payloads in (messages or {"/other": []}).items():
        cid = w.register_channel(topic, "json", 0)
        for k, data in enumerate(payloads):
            w.add_message(cid, log_time=k, data=data, publish_time=k)
    for name, values in (metadata or {}).items():
        w.add_metadata(name, values)
    w.finish()
    return buf.getvalue()


def _state(**over) -> bytes:
    d = {"timestamp": {"sec": 0, "nsec": 0}, "step": 1, "time": 0.0, "crank_angle": 0.1,
         "joint_angles": {"crank": 0.1, "coupler": 0.2, "follower": 0.3},
         "coupler_pose": {"x": 1.0, "y": 2.0, "theta": 0.3}, "gap": 0.0, **over}
    return json.dumps(d).encode()


def _case(argv: str, **files: bytes | str | dict) -> fz.Case:
    """A case from a command line and its files (``fb_json=`` names ``fb.json``; dicts as JSON)."""
    def data(v):
        return json.dumps(v).encode() if isinstance(v, dict) else v.encode() if isinstance(v, str) else v

    return fz.Case(tuple(argv.split()), tuple((k.replace("_", "."), data(v)) for k, v in files.items()))


HUGE = 10**400  # an integer beyond any float
#: name → (case, the exit status it must give)
REGRESSIONS = {
    # a four-bar that does not assemble: check --json raised 'Out of range float values' (NaN)
    "check-json-not-assembled": (_case("check hsieh2017-9 --fourbar fb.json --json",
                                       fb_json=_fourbar(ground=[[0, 0], [100, 0]])), 1),
    # a micrometre four-bar: MuJoCo cannot compile the coupler ("inertia must have positive
    # eigenvalues"), a ValueError out of mujoco.MjModel.from_xml_string
    "simulate-micro-four-bar": (_case("check hsieh2017-9 --fourbar fb.json --simulate --json", fb_json={
        "ground": [[-3.333333333333333e-07, -2.2e-06], [1.8999999999999998e-06, 5.70614869911445e-121]],
        "coupler": [[3.6966521158324706e-170, -3.9626317258775764e-07],
                    [8.137215733414384e-07, 1.0283191110399316e-06]],
        "crank": 1.9448273212299774e-06, "follower": 3.6546665794233826e-06}), 1),
    # integers beyond any float: OverflowError in float(v)
    "fourbar-huge-int": (_case("check hsieh2017-9 --fourbar fb.json", fb_json=_fourbar(crank=HUGE)), 2),
    "fourbar-huge-int-point": (_case("check hsieh2017-9 --fourbar fb.toml", fb_toml=fz.toml_text(
        {**fz.GOOD_FOURBAR, "coupler": [[HUGE, 0], [1, 1]]})), 2),
    "task-huge-int": (_case("check t.json --fourbar fourbar.json", fourbar_json=_fourbar(),
                            t_json={"poses": [[HUGE, 0, 0], [1, 0, 0], [0, 1, 0]]}), 2),
    "penalty-huge-int": (_case("run t.json --out out --starts 1", t_json={
        **fz.BASE_TASK, "penalties": {"transmission": {"min_deg": HUGE}}}), 2),
    "weights-huge-int": (_case("check t.json --fourbar fourbar.json", fourbar_json=_fourbar(), t_json={
        **fz.BASE_TASK, "feature_points": [[0, 0], [1, 0], [0, 1]], "feature_weights": [1, HUGE, 1]}), 2),
    # a file shorter than the MCAP footer: OSError (EINVAL) seeking before the start
    "inspect-tiny-file": (_case("inspect log.mcap --json", log_mcap=fz.MCAP_MAGIC + b"\x01"), 2),
    # --plot refused (an intact log without state messages) after --recover had written its file
    "inspect-plot-refused-after-recover": (_case("inspect log.mcap --recover rec.mcap --plot p.png",
                                                 log_mcap=_log()), 2),
    # odd records in a well-formed log: a step beyond int64, a time beyond any float, a message
    # nested deeper than the JSON parser's recursion limit, target poses of strings, a metric of
    # strings: OverflowError, RecursionError and ValueError out of the motion summary
    "inspect-odd-state-and-targets": (_case("inspect log.mcap --json", log_mcap=_log(
        {"/fourbar/state": [_state(step=10**30), _state(time=HUGE), b"[" * 100_000, _state(step=2)],
         "/fourbar/targets": [json.dumps({"poses": [{"position": {"x": "a", "y": 0},
                                                     "orientation": {"z": 0, "w": 1}}]}).encode()]},
        {"fourbar.targets": {"metric_G": json.dumps([["a"] * 3] * 3), "closest": "[" * 100_000}})), 0),
}


@pytest.mark.parametrize("name", sorted(REGRESSIONS))
def test_regression(name, sandbox):
    case, code = REGRESSIONS[name]
    res = fz.run_case(case, sandbox)
    assert not res.problems, res.problems[0]
    assert res.code == code, (res.stdout[-300:], res.stderr[-300:])
    if res.code == 2 and "damaged file" not in res.stderr:
        assert res.stderr.count("\n") == 1 and ": error: " in res.stderr  # one line naming the field


def test_the_harness_sees_each_broken_promise(sandbox, monkeypatch):
    """The harness sees a traceback, a non-strict JSON output and a file left after exit 2 (so the
    property can fail)."""
    import pipeline.cli as cli

    def crash(argv):
        raise ZeroDivisionError("boom")

    def nan_json(argv):
        print(json.dumps({"x": float("nan")}))
        return 1

    def leave_file(argv):
        open("left.txt", "w").close()
        return 2

    kinds = []
    for fake in (crash, nan_json, leave_file):
        monkeypatch.setattr(cli, "main", fake)
        res = fz.run_case(fz.Case(("check", "x", "--json")), sandbox)
        kinds.append(res.problems[0].split(":")[0] if res.problems else None)
    assert kinds == [fz.TRACEBACK, fz.NOT_STRICT, fz.FILES_LEFT]


def test_commands_not_built_yet_are_skipped_with_a_reason(sandbox):
    res = fz.run_case(fz.Case(("no-such-command-yet", "x")), sandbox)
    assert res.skipped and "not in this build" in res.skipped and res.code is None


def test_every_command_of_the_build_has_a_generator():
    assert fz.known_commands() <= set(fz.COMMANDS), "add the new command to fuzzing.COMMANDS"


@hsettings(hsettings.get_profile(PROFILE))
@given(fz.task_docs())
def test_the_toml_writer_reads_back(doc):
    """The fuzzing's TOML writer against the standard library's reader (what it writes is TOML)."""
    def no_none(x):
        if isinstance(x, dict):
            return {str(k): no_none(v) for k, v in x.items() if v is not None}
        if isinstance(x, list):
            return [no_none(v) for v in x if v is not None]
        return x

    back = tomllib.loads(fz.toml_text(doc))
    assert json.dumps(back, sort_keys=True) == json.dumps(no_none(doc), sort_keys=True)


# --- a few real processes -------------------------------------------------------------------------------
def _process(argv, cwd):
    return subprocess.run([sys.executable, "-m", "pipeline", *argv], cwd=cwd, capture_output=True, text=True,
                          timeout=300)


def test_real_process_check_of_a_four_bar_that_does_not_assemble(tmp_path):
    (tmp_path / "fb.json").write_bytes(_fourbar(ground=[[0, 0], [100, 0]]))
    p = _process(["check", "hsieh2017-9", "--fourbar", "fb.json", "--json"], tmp_path)
    assert p.returncode == 1 and "Traceback" not in p.stderr
    out = fz.strict_loads(p.stdout)
    assert out["assembly"]["assembled"] is False and "never meet" in out["assembly"]["reason"]


def test_real_process_run_with_one_start_is_strict_and_complete(tmp_path):
    (tmp_path / "t.json").write_text(json.dumps(fz.BASE_TASK))
    p = _process(["run", "t.json", "--starts", "1", "--json", "--quiet", "--executor", "serial",
                  "--out", "o"], tmp_path)
    assert p.returncode in (0, 1) and "Traceback" not in p.stderr
    report = fz.strict_loads(p.stdout)
    (run_dir,) = (tmp_path / "o").iterdir()
    assert fz.strict_loads((run_dir / "report.json").read_text()) == report
    assert report["assembly"]["assembled"] is True
    assert "assembly" not in report["analysis"], "stored once, at the top level"


def test_real_process_inspect_of_a_truncated_log(tmp_path):
    (tmp_path / "log.mcap").write_bytes(fz.real_log()[: len(fz.real_log()) // 2])
    p = _process(["inspect", "log.mcap", "--json"], tmp_path)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "damaged file" in p.stderr
    assert fz.strict_loads(p.stdout)["intact"] is False


# --- fourbar bench fuzz ---------------------------------------------------------------------------------
def test_bench_fuzz_reports_inputs_and_zero_problems_per_path(capsys, monkeypatch, tmp_path):
    monkeypatch.setenv("FOURBAR_FUZZ_EXAMPLES", "8")
    monkeypatch.chdir(tmp_path)
    from pipeline.cli import main

    assert main(["bench", "fuzz", "--json", "-"]) == 0
    lines = {x["name"]: x for x in fz.strict_loads(capsys.readouterr().out)["benchmarks"]["fuzz"]["lines"]}
    for path in fz.PATHS:
        assert lines[f"fuzz {path}: inputs tried"]["project"] == 8
        assert all(lines[f"fuzz {path}: {k}"]["project"] == 0 for k in fz.PROBLEM_KINDS)


def test_bench_fuzz_without_hypothesis_says_it_needs_the_dev_extra(capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "hypothesis", None)  # import hypothesis → ModuleNotFoundError
    monkeypatch.delitem(sys.modules, "pipeline.bench.fuzzing")
    from pipeline.cli import main

    assert main(["bench", "fuzz"]) == 2
    err = capsys.readouterr().err
    assert "needs hypothesis" in err and ".[dev]" in err and "Traceback" not in err


def test_bench_fuzz_is_not_in_the_default_set():
    from pipeline.bench import BENCHMARKS, ON_REQUEST

    assert "fuzz" in ON_REQUEST and "fuzz" not in BENCHMARKS
