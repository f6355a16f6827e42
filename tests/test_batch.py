"""``fourbar batch``: every task gets a row, whatever the executor, failures and dead workers included."""

from __future__ import annotations

import functools
import json
import os
import signal

import numpy as np
import pytest

from pipeline.batch import BAD_INPUT, ERROR, INTERRUPTED, LOST, read_csv, run_batch
from pipeline.cli import main
from pipeline.errors import InputError
from pipeline.executors import DaskExecutor, ProcessExecutor, SerialExecutor
from pipeline.runner import RunOutcome
from pipeline.task import Task, load_task


def fake_execute(task, *, out, starts, seed, penalties, executor, progress, kill_marker=None,
                 kill_always=False):
    """A stand-in for :func:`pipeline.runner.execute` that is fast and deterministic: the "error" is the
    mean of the target positions, the status depends on the number of poses. With ``kill_marker`` it
    kills its own worker process the first time it runs the task named ``victim`` (every time with
    ``kill_always``)."""
    t = task if isinstance(task, Task) else load_task(task)  # as the real runner's resolve_task
    if t.name == "boom":
        raise RuntimeError("the run crashed")
    if t.name == "stop":
        raise KeyboardInterrupt  # as Ctrl-C would, in the middle of this task
    if t.name == "victim" and (kill_always or kill_marker and not os.path.exists(kill_marker)):
        if kill_marker:
            with open(kill_marker, "w"):
                pass
        os.kill(os.getpid(), signal.SIGKILL)
    verified = len(t.poses) % 2 == 1
    run_dir = os.path.join(out, f"run-{t.name}")
    os.makedirs(run_dir, exist_ok=True)
    report = {"task": {"name": t.name}, "status": "verified" if verified else "defect",
              "exit_code": 0 if verified else 1, "reasons": [] if verified else ["branch defect"],
              "errors": {"metric_rms": float(np.mean(t.poses[:, 0])) + seed, "position_rms": 1.0,
                         "position_max": 2.0, "angle_max_deg": 3.0},
              "defects": {"circuit": False, "branch": not verified, "order": False},
              "grashof": "crank-rocker", "simulation": {"verdict": "verified" if verified else "defect"}}
    with open(os.path.join(run_dir, "report.json"), "w") as fh:
        json.dump(report, fh)
    return RunOutcome(run_dir=run_dir, report=report, exit_code=report["exit_code"])


def write_task(folder, name, n, shift=0.0):
    rng = np.random.default_rng(n)
    poses = np.column_stack([rng.uniform(0, 5, n) + shift, rng.uniform(0, 5, n), rng.uniform(-1, 1, n)])
    p = folder / f"{name}.json"
    p.write_text(json.dumps({"name": name, "poses": poses.tolist()}))
    return str(p)


@pytest.fixture
def tasks(tmp_path):
    good = [write_task(tmp_path, f"t{k}", n) for k, n in enumerate((3, 4, 5, 7))]
    bad = tmp_path / "bad.json"
    bad.write_text('{"poses": [[0, 0, 0]]}')
    return [good[0], str(bad), good[1], write_task(tmp_path, "boom", 5), good[2], good[3]]


@pytest.fixture(scope="module")
def procs2():
    with ProcessExecutor(workers=2) as ex:  # a broken pool is replaced by the executor itself
        yield ex


@pytest.fixture(scope="module")
def dask2():
    pytest.importorskip("distributed", reason="the dask extra is not installed")
    with DaskExecutor("local", workers=2) as ex:
        yield ex


def key(rows):
    return [(r.task, r.status, r.exit_code, r.metric_rms, r.defects, r.verdict) for r in rows]


def test_a_batch_records_every_task_and_goes_on_after_failures(tasks, tmp_path):
    res = run_batch(tasks, out=str(tmp_path / "runs"), seed=1, executor=SerialExecutor(),
                    execute=fake_execute)
    assert [r.task for r in res.rows] == tasks
    status = [r.status for r in res.rows]
    assert status == ["verified", BAD_INPUT, "defect", ERROR, "verified", "verified"]
    assert "poses" in res.rows[1].reason and res.rows[1].exit_code == 2
    assert "the run crashed" in res.rows[3].reason
    assert res.rows[2].defects == "branch" and res.rows[0].defects == "none"
    assert res.exit_code == 1
    csv_rows = read_csv(res.csv_path)
    assert [c["status"] for c in csv_rows] == status
    assert float(csv_rows[0]["metric_rms"]) == pytest.approx(res.rows[0].metric_rms)
    assert all(os.path.isdir(r.run_dir) for r in res.rows if r.status in ("verified", "defect"))


def test_processes_and_dask_give_the_serial_rows(tasks, tmp_path, procs2, dask2):
    serial = run_batch(tasks, out=str(tmp_path / "s"), executor=SerialExecutor(), execute=fake_execute)
    procs = run_batch(tasks, out=str(tmp_path / "p"), executor=procs2, execute=fake_execute)
    dask = run_batch(tasks, out=str(tmp_path / "d"), executor=dask2, execute=fake_execute)
    assert key(procs.rows) == key(serial.rows) == key(dask.rows)


@pytest.mark.parametrize("which", ["processes", "dask"])
def test_a_worker_killed_mid_batch_loses_no_task(which, tasks, tmp_path, request):
    victim = write_task(tmp_path, "victim", 9)
    marker = str(tmp_path / f"killed-{which}")
    batch = tasks[:3] + [victim] + tasks[3:]
    ex = request.getfixturevalue("procs2" if which == "processes" else "dask2")
    res = run_batch(batch, out=str(tmp_path / which), executor=ex,
                    execute=functools.partial(fake_execute, kill_marker=marker))
    assert os.path.exists(marker)  # a worker really died mid-batch
    assert [r.task for r in res.rows] == batch
    assert res.rows[3].status == "verified"  # its task was retried on a fresh worker
    assert key(res.rows[:3] + res.rows[4:]) == key(
        run_batch(tasks, out=str(tmp_path / "again"), executor=SerialExecutor(), execute=fake_execute).rows)


def test_a_task_that_always_kills_its_worker_is_reported_lost(tasks, tmp_path):
    victim = write_task(tmp_path, "victim", 9)
    with ProcessExecutor(workers=2, retries=1) as ex:
        res = run_batch([victim, tasks[0]], out=str(tmp_path / "r"), executor=ex,
                        execute=functools.partial(fake_execute, kill_always=True))
    assert [r.status for r in res.rows] == [LOST, "verified"]
    assert "died" in res.rows[0].reason and res.exit_code == 1


def test_a_remote_cluster_sends_the_run_directories_back(tasks, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, processes=False, dashboard_address=":0") as cluster:
        ex = DaskExecutor(cluster.scheduler_address)  # an address: treated as a remote cluster
        with ex:
            res = run_batch(tasks[:3], out=str(tmp_path / "runs"), executor=ex, execute=fake_execute)
    done = [r for r in res.rows if r.run_dir]
    assert [r.status for r in res.rows] == ["verified", BAD_INPUT, "defect"] and len(done) == 2
    for r in done:
        assert os.path.dirname(r.run_dir) == str(tmp_path / "runs")
        assert json.loads(open(os.path.join(r.run_dir, "report.json")).read())["status"] == r.status
    assert not [f for f in os.listdir(tmp_path / "runs") if f.startswith(".tmp-")]


def sampled_task(folder, name, params_scale):
    """A small ordered task sampled from a known crank-rocker (scaled), so it has an exact answer."""
    from pipeline.fourbar import FourBar, configuration, loops

    fb = FourBar.from_json({"ground": [[0.0, 0.0], [4.0, 0.0]], "coupler": [[1.0, 0.5], [3.0, 1.5]],
                            "crank": 1.2, "follower": 3.1})
    fb = FourBar.from_params(fb.params * params_scale)
    phi, sig = loops(fb)[0].crank(np.linspace(0.0, 1.0, 5, endpoint=False))
    p = folder / f"{name}.json"
    p.write_text(json.dumps({"name": name, "ordered": True,
                             "poses": configuration(fb, phi, sig).pose.tolist()}))
    return str(p)


def real_key(rows):
    """What a real run decides: status, errors, defects, verdict, and the four-bar it wrote."""
    out = []
    for r in rows:
        fb = json.loads(open(os.path.join(r.run_dir, "fourbar.json")).read()) if r.run_dir else None
        out.append((r.task, r.status, r.metric_rms, r.position_max, r.defects, r.verdict, fb))
    return out


def execute_without_figures(task, **kwargs):
    """The real :func:`pipeline.runner.execute`, minus the figures and the animation (they are the
    runner's own business and tested there; drawn six times here they would cost most of the time)."""
    from pipeline import runner

    draw = getattr(runner, "_figures", None)
    runner._figures = lambda *a, **k: None
    try:
        return runner.execute(task, **kwargs)
    finally:  # in this process too (serial): leave the runner as it was for every other test
        if draw is None:
            del runner._figures
        else:
            runner._figures = draw


def test_a_real_batch_gives_the_same_rows_and_four_bars_on_every_executor(tmp_path, procs2, dask2):
    tasks = [sampled_task(tmp_path, "small-a", 1.0), sampled_task(tmp_path, "small-b", 1.5)]
    opts = {"starts": 2, "execute": execute_without_figures}
    serial = run_batch(tasks, out=str(tmp_path / "s"), executor=SerialExecutor(), **opts)
    assert all(r.run_dir and r.metric_rms is not None for r in serial.rows)
    procs = run_batch(tasks, out=str(tmp_path / "p"), executor=procs2, **opts)
    dask = run_batch(tasks, out=str(tmp_path / "d"), executor=dask2, **opts)
    assert real_key(procs.rows) == real_key(serial.rows) == real_key(dask.rows)


def test_an_interrupted_batch_still_writes_its_summary(tasks, tmp_path):
    batch = [tasks[0], write_task(tmp_path, "stop", 3), tasks[2]]
    res = run_batch(batch, out=str(tmp_path / "runs"), executor=SerialExecutor(), execute=fake_execute)
    assert res.interrupted and res.exit_code == 1
    assert [r.status for r in res.rows] == ["verified", INTERRUPTED, INTERRUPTED]
    assert [c["status"] for c in read_csv(res.csv_path)] == ["verified", INTERRUPTED, INTERRUPTED]


def test_bad_batch_arguments_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="starts"):
        run_batch(["x.json"], out=str(tmp_path), starts=0, execute=fake_execute)
    with pytest.raises(InputError, match="TASK"):
        run_batch([], out=str(tmp_path), execute=fake_execute)


@pytest.mark.parametrize("where", ["proc", "index-linked-nowhere"])
def test_an_output_folder_that_cannot_be_written_is_refused_before_any_task_runs(tmp_path, where):
    """``/proc`` passes root's access test, and an index.html linked into a missing folder cannot be
    written: both ran every task first and then failed without the index (a half-written batch)."""
    ran = []

    def counting(*args, **kwargs):
        ran.append(args)
        return fake_execute(*args, **kwargs)

    if where == "proc":
        out = "/proc"
        if not os.path.isdir(out):
            pytest.skip("no /proc here")
    else:
        out = str(tmp_path / "out")
        os.makedirs(out)
        os.symlink(str(tmp_path / "missing" / "index.html"), os.path.join(out, "index.html"))
    with pytest.raises(InputError, match="out"):
        run_batch(["x.json"], out=out, executor=SerialExecutor(), execute=counting)
    assert ran == []
    if where != "proc":
        assert os.listdir(out) == ["index.html"]


def test_cli_bad_arguments_exit_2_and_run_nothing(tmp_path, capsys):
    out = tmp_path / "runs"
    assert main(["batch", "a.json", "--out", str(out), "--starts", "0"]) == 2
    err = capsys.readouterr().err
    assert "starts" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    assert main(["batch", "a.json", "--executor", "serial", "--scheduler", "local", "--out", str(out)]) == 2


def test_cli_prints_the_table_and_exits_1_when_a_task_fails(tmp_path, capsys):
    bad = tmp_path / "few.json"
    bad.write_text('{"name": "few", "poses": [[0, 0, 0], [1, 0, 0]]}')
    out = tmp_path / "runs"
    missing = str(tmp_path / "nowhere.json")
    assert main(["batch", str(bad), missing, "--executor", "serial", "--out", str(out)]) == 1
    text = capsys.readouterr().out
    assert "bad input" in text and "has 2; a task needs at least 3 poses" in text
    assert "0/2 verified" in text
    (csv_file,) = out.glob("batch-*.csv")
    assert [r["status"] for r in read_csv(str(csv_file))] == [BAD_INPUT, BAD_INPUT]
    assert main(["batch", str(bad), "--executor", "serial", "--out", str(out), "--json"]) == 1
    doc = json.loads(capsys.readouterr().out)
    assert doc["exit_code"] == 1 and doc["rows"][0]["status"] == BAD_INPUT


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_an_interrupted_batch_ends_its_running_tasks_at_once(tmp_path, sig, code):
    """Ctrl-C or SIGTERM while the workers run real tasks: the command ends within seconds, no task
    finishes a run directory after the signal (its row says interrupted), no temporary folder and no
    process is left. (Before, the pool was shut down gracefully: the running and the queued tasks
    ran to the end, several seconds, and left complete run directories the summary called
    interrupted.)"""
    import subprocess
    import sys
    import time

    out = tmp_path / "runs"
    cmd = [sys.executable, "-m", "pipeline", "batch", *["hsieh2017-59"] * 4, "--starts", "32",
           "--executor", "processes", "--out", str(out)]
    mark = f"fourbar-test-{os.getpid()}-{sig}"  # in the environment of every process the batch starts
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "FOURBAR_TEST_MARK": mark})
    deadline = time.monotonic() + 60
    while not (out.is_dir() and any(n.startswith(".tmp-") for n in os.listdir(out))):  # a task runs
        assert p.poll() is None and time.monotonic() < deadline, "no task started"
        time.sleep(0.02)
    t = time.monotonic()
    p.send_signal(sig)
    _, err = p.communicate(timeout=30)
    took = time.monotonic() - t
    assert p.returncode == code, err
    # (well under one task's ~6 s, even on a loaded machine; the stronger checks follow: no run
    # finished after the signal, nothing temporary and no process left)
    assert took < 15.0, f"the batch took {took:.1f} s to end"
    time.sleep(1.0)  # a worker left alive would still be writing
    names = os.listdir(out)
    assert not [n for n in names if n.startswith(".tmp-")], names
    rows = read_csv(next(str(out / n) for n in names if n.endswith(".csv")))
    finished = {r["run_dir"] for r in rows if r["status"] != INTERRUPTED}
    dirs = {str(out / n) for n in names if os.path.isdir(out / n)}
    assert dirs == finished, "a run directory the summary does not list as finished"
    assert _marked(mark) == [], "a process the batch started is still alive"


def _marked(mark: str) -> list[int]:
    """Live processes whose environment holds ``FOURBAR_TEST_MARK=mark`` (the workers are children of
    the fork server, not of the batch, so they are found by what they inherited)."""
    found = []
    for pid in (int(n) for n in os.listdir("/proc") if n.isdigit()):
        try:
            with open(f"/proc/{pid}/environ", "rb") as fh:
                env = fh.read().split(b"\0")
            with open(f"/proc/{pid}/stat", "rb") as fh:
                zombie = fh.read().rsplit(b")", 1)[1].split()[0] == b"Z"
        except OSError:
            continue
        if f"FOURBAR_TEST_MARK={mark}".encode() in env and not zombie:
            found.append(pid)
    return found


def test_marked_processes_are_found_by_their_environment():
    """The check of the test above can fail: a process left with the mark is found."""
    import subprocess
    import time

    mark = f"fourbar-test-{os.getpid()}-probe"
    p = subprocess.Popen(["sleep", "30"], env={**os.environ, "FOURBAR_TEST_MARK": mark})
    try:
        deadline = time.monotonic() + 10  # (until its exec is done, /proc shows the parent's environment)
        while _marked(mark) != [p.pid] and time.monotonic() < deadline:
            time.sleep(0.01)
        assert _marked(mark) == [p.pid]
    finally:
        p.kill()
        p.wait()
    assert _marked(mark) == []
