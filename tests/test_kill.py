"""Killing ``fourbar run`` at random moments never leaves a directory that looks complete.

Each trial starts a real ``fourbar run`` process and sends it SIGKILL or SIGINT after a delay drawn
from a seeded generator (stratified over the whole run: start-up, synthesis, simulation, writing). Then
every folder in the output directory is either

* a complete run (every file of :data:`pipeline.runner.FILES` present and ``report.json`` valid JSON
  with a status), when the signal came after the rename, or
* a hidden ``.tmp-*`` folder, which never counts as a run, and only after SIGKILL: on SIGINT and
  SIGTERM the run removes its temporary folder itself.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_run import write_small_task

from pipeline.runner import FILES, TMP_PREFIX

#: Seed of the kill moments.
SEED = 20261213
#: Trials per signal.
TRIALS = 3
#: Kill moments are drawn from [0, KILL_WINDOW_FACTOR × the duration of a full run], one per slice.
KILL_WINDOW_FACTOR = 1.1
#: Longest a run (or its clean-up after SIGINT) may take before the test gives up.
TIMEOUT_S = 120.0


def _command(task: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "pipeline", "run", str(task), "--out", str(out), "--starts", "2",
            "--quiet", "--executor", "serial"]


def _check(out: Path, *, hidden_allowed: bool) -> tuple[int, int]:
    """Assert the invariant for ``out``; return (complete runs, hidden temporaries)."""
    complete = hidden = 0
    if not out.exists():
        return 0, 0
    for name in os.listdir(out):
        if name.startswith(TMP_PREFIX):
            assert hidden_allowed, f"{name} left behind after a clean interrupt"
            hidden += 1
            continue
        d = out / name
        assert sorted(os.listdir(d)) == sorted(FILES.values()), f"{name} looks like a run but is incomplete"
        report = json.loads((d / "report.json").read_text())
        assert report["status"] in ("verified", "defect", "inconclusive", "failed")
        complete += 1
    return complete, hidden


@pytest.fixture(scope="module")
def task(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_small_task(tmp_path_factory.mktemp("kill") / "small.json")


@pytest.fixture(scope="module")
def full_duration(task: Path, tmp_path_factory: pytest.TempPathFactory) -> float:
    """Wall time of one uninterrupted run (the kill window scales with it)."""
    out = tmp_path_factory.mktemp("full") / "out"
    t = time.perf_counter()
    proc = subprocess.run(_command(task, out), capture_output=True, text=True, timeout=TIMEOUT_S)
    duration = time.perf_counter() - t
    assert proc.returncode in (0, 1), proc.stderr
    assert _check(out, hidden_allowed=False) == (1, 0)
    return duration


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT, signal.SIGTERM],
                         ids=["SIGKILL", "SIGINT", "SIGTERM"])
def test_killed_runs_never_look_complete(sig: signal.Signals, task: Path, full_duration: float,
                                         tmp_path: Path) -> None:
    rng = np.random.default_rng(SEED + int(sig))
    # stratified: trial k falls in the k-th slice of the window, so start-up, synthesis, simulation
    # and the writing of the files all get a trial
    window = KILL_WINDOW_FACTOR * full_duration
    delays = (np.arange(TRIALS) + rng.uniform(0.0, 1.0, TRIALS)) * window / TRIALS
    outcomes = []
    for k, delay in enumerate(delays):
        out = tmp_path / f"out{k}"
        proc = subprocess.Popen(_command(task, out), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            proc.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            proc.send_signal(sig)
        _, err = proc.communicate(timeout=TIMEOUT_S)
        if sig != signal.SIGKILL and proc.returncode not in (0, 1):
            assert b"Traceback" not in err or b"KeyboardInterrupt" in err
        outcomes.append((float(delay), proc.returncode, _check(out, hidden_allowed=sig == signal.SIGKILL)))
    # the trials are not all trivially before start-up or after the end
    assert any(code not in (0, 1) for _, code, _ in outcomes), outcomes


def _descendants(pid: int) -> set[int]:
    out, stack = set(), [pid]
    while stack:
        p = stack.pop()
        try:
            for t in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{t}/children") as fh:
                    kids = [int(c) for c in fh.read().split()]
                out.update(kids)
                stack += kids
        except OSError:
            pass
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_a_terminated_run_ends_its_workers_and_removes_its_folder(sig: signal.Signals, task: Path,
                                                                  tmp_path: Path) -> None:
    """``kill`` (SIGTERM, also what ``timeout`` sends) or a closed terminal (SIGHUP) during the
    multi-start: the same clean-up as Ctrl-C, exit status 128 + the signal, one line on stderr, and
    no process of the run left (the workers were left running, adopted by init)."""
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "pipeline", "run", str(task), "--out", str(out), "--starts", "64", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline, kids = time.monotonic() + TIMEOUT_S, set()
    while proc.poll() is None and time.monotonic() < deadline and len(kids) < 3:  # figures, 2 workers
        time.sleep(0.05)
        kids = _descendants(proc.pid)
    assert len(kids) >= 3, "the run ended before its workers started"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=TIMEOUT_S)
    assert proc.returncode == 128 + sig, err
    assert err.decode().splitlines() == [f"fourbar run: terminated ({sig.name})"]
    assert not out.exists() or not os.listdir(out)
    t = time.monotonic()
    while any(_alive(p) for p in kids) and time.monotonic() - t < 10.0:
        time.sleep(0.1)
    assert not any(_alive(p) for p in kids)


def test_a_run_under_nohup_ignores_a_hangup(task: Path, tmp_path: Path) -> None:
    """``nohup`` ignores SIGHUP before the command starts: the command must leave it ignored (it put
    its own handler in its place, and a closed terminal ended the run)."""
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "pipeline", "run", str(task), "--out", str(out), "--starts", "16", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_IGN))
    deadline = time.monotonic() + TIMEOUT_S
    while proc.poll() is None and time.monotonic() < deadline and len(_descendants(proc.pid)) < 3:
        time.sleep(0.05)
    proc.send_signal(signal.SIGHUP)
    _, err = proc.communicate(timeout=TIMEOUT_S)
    assert proc.returncode in (0, 1), err
    assert _check(out, hidden_allowed=False) == (1, 0)


def test_a_terminated_batch_writes_its_summary_and_exits_with_the_signal(task: Path, tmp_path: Path) -> None:
    """``fourbar batch`` turns an interrupt into rows (the summary is still written); a SIGTERM made it
    exit 130, as for Ctrl-C, instead of 143."""
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "pipeline", "batch", str(task), str(task), str(task), "--out", str(out),
           "--starts", "16", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + TIMEOUT_S
    while proc.poll() is None and time.monotonic() < deadline and len(_descendants(proc.pid)) < 2:
        time.sleep(0.05)
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=TIMEOUT_S)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert b"terminated (SIGTERM)" in err
    assert any(name.endswith(".csv") for name in os.listdir(out))
