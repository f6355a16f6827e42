"""Executors: the same answers on serial, local processes and Dask; no item lost when a worker dies."""

from __future__ import annotations

import argparse
import functools
import os
import signal
import sys
import time

import numpy as np
import pytest

from pipeline.closest import closest_poses
from pipeline.errors import InputError
from pipeline.executors import (
    PARENT_POLL_S,
    DaskExecutor,
    InlineCalls,
    ProcessExecutor,
    SerialExecutor,
    SideProcess,
    WorkerLost,
    _forks,
    add_executor_arguments,
    executor_from_args,
    get_executor,
    side_calls,
)
from pipeline.fourbar import FourBar
from pipeline.metric import Metric

KNOWN = FourBar.from_json({"ground": [[0.0, 0.0], [4.0, 0.0]], "coupler": [[1.0, 0.5], [3.0, 1.5]],
                           "crank": 1.2, "follower": 3.1})


def seeded_work(seed: int) -> tuple[list[float], list[float]]:
    """A piece of work that carries its own seed: closest poses of a randomly perturbed four-bar."""
    rng = np.random.default_rng(seed)
    fb = FourBar.from_params(KNOWN.params * (1 + 0.05 * rng.standard_normal(10)))
    targets = np.column_stack([rng.uniform(-1, 4, 12), rng.uniform(0, 4, 12), rng.uniform(-np.pi, np.pi, 12)])
    metric = Metric.from_points(np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]))
    c = closest_poses(fb, targets, metric)
    return c.distance.tolist(), c.crank_angle.tolist()


def fails_on_three(x: int) -> int:
    if x == 3:
        raise ArithmeticError("three is not allowed")
    return x + 100


def kills_worker_once(x: int, marker: str) -> int:
    """Kills its own worker process the first time it meets item 2 (the marker file says it did)."""
    if x == 2 and not os.path.exists(marker):
        with open(marker, "w"):
            pass
        os.kill(os.getpid(), signal.SIGKILL)
    return x * x


def always_kills_worker(x: int) -> int:
    if x == 1:
        os.kill(os.getpid(), signal.SIGKILL)
    return x * x


@pytest.fixture(scope="module")
def processes():
    with ProcessExecutor(workers=2) as ex:
        yield ex


@pytest.fixture(scope="module")
def dask_cluster():
    pytest.importorskip("distributed", reason="the dask extra is not installed")
    with DaskExecutor("local", workers=2) as ex:
        yield ex


SEEDS = [11, 12, 13, 14, 15]


def test_processes_give_the_serial_results_exactly(processes):
    assert processes.map(seeded_work, SEEDS) == SerialExecutor().map(seeded_work, SEEDS)


def test_dask_local_cluster_gives_the_serial_results_exactly(dask_cluster):
    assert dask_cluster.map(seeded_work, SEEDS) == SerialExecutor().map(seeded_work, SEEDS)


@pytest.mark.parametrize("which", ["serial", "processes", "dask"])
def test_a_failing_item_is_reported_and_the_others_finish(which, processes, dask_cluster):
    ex = {"serial": SerialExecutor(), "processes": processes, "dask": dask_cluster}[which]
    seen = []
    out = ex.run(fails_on_three, range(6), on_done=lambda i, o: seen.append(i))
    assert [o.value for o in out if o.ok] == [100, 101, 102, 104, 105]
    assert not out[3].ok and "three is not allowed" in out[3].error
    assert isinstance(out[3].exception, ArithmeticError)
    assert sorted(seen) == list(range(6))
    with pytest.raises(ArithmeticError):
        ex.map(fails_on_three, range(6))


def test_processes_retry_the_items_of_a_killed_worker(processes, tmp_path):
    marker = str(tmp_path / "killed")
    out = processes.run(functools.partial(kills_worker_once, marker=marker), range(6))
    assert os.path.exists(marker)  # the worker really died once
    assert [o.value for o in out] == [x * x for x in range(6)]
    assert out[2].attempts == 2
    again = SEEDS[:2]  # the pool works again after the breakage
    assert processes.map(seeded_work, again) == SerialExecutor().map(seeded_work, again)


def test_processes_report_an_item_that_always_kills_its_worker(tmp_path):
    with ProcessExecutor(workers=2, retries=1) as ex:
        out = ex.run(always_kills_worker, range(3))
    assert [o.value for i, o in enumerate(out) if i != 1] == [0, 4]
    assert not out[1].ok and isinstance(out[1].exception, WorkerLost)


def test_dask_retries_the_items_of_a_killed_worker(dask_cluster, tmp_path):
    marker = str(tmp_path / "killed")
    out = dask_cluster.run(functools.partial(kills_worker_once, marker=marker), range(6))
    assert os.path.exists(marker)
    assert [o.value for o in out] == [x * x for x in range(6)]


def test_unpicklable_work_is_refused_with_a_clear_message(processes):
    with pytest.raises(TypeError, match="module-level function"):
        processes.map(lambda x: x, [1, 2])


def test_executor_options_from_the_command_line():
    p = argparse.ArgumentParser()
    add_executor_arguments(p)
    assert isinstance(executor_from_args(p.parse_args([])), ProcessExecutor)  # the default
    assert isinstance(executor_from_args(p.parse_args(["--executor", "serial"])), SerialExecutor)
    d = executor_from_args(p.parse_args(["--scheduler", "tcp://127.0.0.1:8786"]))
    assert isinstance(d, DaskExecutor) and d.scheduler == "tcp://127.0.0.1:8786"
    assert executor_from_args(p.parse_args(["--executor", "dask"])).scheduler == "local"
    with pytest.raises(InputError, match="scheduler"):
        executor_from_args(p.parse_args(["--executor", "serial", "--scheduler", "local"]))
    with pytest.raises(SystemExit):
        p.parse_args(["--executor", "threads"])
    with pytest.raises(InputError, match="executor"):
        get_executor("threads")


def test_an_unreachable_scheduler_is_an_input_error():
    pytest.importorskip("distributed")
    ex = DaskExecutor("tcp://127.0.0.1:9", connect_timeout=0.5)
    with pytest.raises(InputError, match="cannot reach"):
        ex.map(abs, [1])
    with pytest.raises(InputError, match="cannot reach"), ex:  # entering connects: fails before any work
        pytest.fail("entered the context of an unreachable scheduler")


def test_missing_dask_extra_names_the_install_command(monkeypatch):
    import builtins

    real = builtins.__import__

    def no_dask(name, *a, **k):
        if name.split(".")[0] in ("dask", "distributed"):
            raise ImportError(name)
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_dask)
    with pytest.raises(InputError, match=r"pip install -e '\.\[dask\]'"):
        get_executor("dask")


def multistart_key(res):
    """Everything a multi-start decides, per start: the four-bar, the status, the residual history."""
    return [(c.index, c.result.fourbar.to_json(), str(c.status), c.result.residuals.tolist(), c.feasible)
            for c in res.all]


@pytest.fixture(scope="module")
def hsieh_serial():
    from pipeline.synthesis import synthesize
    from pipeline.task import builtin_task_path, load_task

    task = load_task(builtin_task_path("hsieh2017-9"))
    return task, synthesize(task, starts=4, seed=7, executor=SerialExecutor())


@pytest.mark.parametrize("which", ["processes", "dask"])
def test_a_multi_start_gives_exactly_the_serial_four_bars(which, hsieh_serial, processes, dask_cluster):
    from pipeline.synthesis import synthesize

    task, serial = hsieh_serial
    ex = processes if which == "processes" else dask_cluster
    res = synthesize(task, starts=4, seed=7, executor=ex)
    assert res.fourbar.to_json() == serial.fourbar.to_json()
    assert multistart_key(res) == multistart_key(serial)
    other = synthesize(task, starts=4, seed=8, executor=ex)  # the seed matters: a test that can fail
    assert multistart_key(other) != multistart_key(serial)


KILLED_PARENT = """
import os, sys, time
from pipeline.executors import ProcessExecutor

def pid(_):
    time.sleep(0.05)
    return os.getpid()

if __name__ == "__main__":
    ex = ProcessExecutor(workers=2)
    print(" ".join(map(str, sorted(set(ex.map(pid, range(6)))))), flush=True)
    os.kill(os.getpid(), 9)  # no shutdown, no atexit
"""


def test_workers_exit_when_their_parent_is_killed(tmp_path):
    import subprocess
    import sys
    import time

    script = tmp_path / "parent.py"
    script.write_text(KILLED_PARENT)
    p = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert p.returncode == -signal.SIGKILL
    workers = [int(x) for x in p.stdout.split()]
    assert workers

    def alive(pid):
        try:
            with open(f"/proc/{pid}/stat") as fh:
                return fh.read().split()[2] != "Z"
        except FileNotFoundError:
            return False

    deadline = time.monotonic() + 10 * PARENT_POLL_S + 5
    while any(alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(alive(w) for w in workers)


def _pid(_: int) -> int:
    return os.getpid()


FORKED = """
import os
from pipeline.executors import ProcessExecutor, _forks, fork_is_safe

def pid(_):
    return os.getppid()

if __name__ == "__main__":
    assert fork_is_safe()
    with ProcessExecutor(workers=2) as ex:
        ex.fork = True
        ex.start()
        print(_forks(ex._pool), set(ex.map(pid, range(4))) == {os.getpid()})
"""


def test_workers_fork_this_process_only_while_no_other_thread_runs(tmp_path):
    import subprocess
    import sys
    import threading

    from pipeline.executors import fork_is_safe

    script = tmp_path / "forked.py"
    script.write_text(FORKED)
    p = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["True", "True"]  # forked: the workers' parent is this process
    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        assert not fork_is_safe()
        with ProcessExecutor(workers=2) as ex:
            ex.fork = True
            ex.start()
            assert not _forks(ex._pool)  # the fork server's children instead
            assert [seeded_work(s) for s in SEEDS] == ex.map(seeded_work, SEEDS)
            assert os.getpid() not in ex.map(_pid, range(4))
    finally:
        stop.set()
        t.join()


INTERRUPTED_START = """
import sys
from concurrent.futures import process
from pipeline.executors import ProcessExecutor

def interrupted(self, *args):
    raise KeyboardInterrupt  # as a Ctrl-C or a kill would, between the fork and the thread's start

if __name__ == "__main__":
    setattr(process._ExecutorManagerThread, sys.argv[1], interrupted)
    ex = ProcessExecutor(workers=2)
    ex.fork = True
    try:
        ex.start()
    except KeyboardInterrupt:
        pass
    workers = list(ex._pool._processes.values())
    ex.close()
    print(len(workers), all(not w.is_alive() for w in workers))
"""


@pytest.mark.parametrize("where", ["__init__", "start"])
def test_a_pool_interrupted_as_it_starts_ends_its_workers_and_lets_the_process_exit(where, tmp_path):
    """A signal raised in the pool's first ``submit`` after its workers are forked, before its
    manager thread exists or before it runs: ``shutdown`` returned (or raised RuntimeError) with the
    workers waiting on its queue, and the exit waited on them for ever (a terminated run that never
    ended)."""
    import subprocess
    import sys

    script = tmp_path / "interrupted.py"
    script.write_text(INTERRUPTED_START)
    p = subprocess.run([sys.executable, str(script), where], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["2", "True"]


BLOCKED = """
import os, sys
from pipeline.executors import ProcessExecutor, _forks, side_calls

def blocked(_=None):
    with open("/proc/self/status") as fh:
        return next(int(line.split()[1], 16) for line in fh if line.startswith("SigBlk:"))

if __name__ == "__main__":
    ex = ProcessExecutor(workers=1)
    ex.fork = sys.argv[1] == "fork"
    with ex:
        ex.start()
        forked = _forks(ex._pool)
        workers = ex.map(blocked, range(2))
        with side_calls(ex) as side:
            side.submit(blocked)
            side_mask = side.results()
    print(forked, blocked(), *workers, *side_mask)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("how", ["fork", "forkserver"])
def test_no_process_started_here_holds_back_signals(how, tmp_path):
    """The signals held while this process forks are held there only: a fork server started inside
    the hold kept them blocked for good, with every worker it forked, and ``terminate()`` no longer
    ended those workers (the test suite hung on its Dask cluster)."""
    import subprocess

    script = tmp_path / "blocked.py"
    script.write_text(BLOCKED)
    p = subprocess.run([sys.executable, str(script), how], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    forked, *masks = p.stdout.split()
    assert forked == str(how == "fork")
    held = sum(1 << (s - 1) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP))
    assert all(int(m) & held == 0 for m in masks), f"blocked masks {masks} (here, workers, side)"


SIGNAL_IN_THE_HOOKS = """
import os, signal, sys, time
# runs first in the child, while the signals held over the fork are blocked: a SIGTERM pending there
os.register_at_fork(after_in_child=lambda: os.kill(os.getpid(), signal.SIGTERM))
from pipeline import cli, executors

with cli._terminating_as_interrupts(), executors._signals_held():
    pid = os.fork()
    if pid == 0:
        time.sleep(2.0)
        os._exit(0)
_, status = os.waitpid(pid, 0)
print(os.WTERMSIG(status) if os.WIFSIGNALED(status) else f"exit {os.WEXITSTATUS(status)}")
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="forks")
def test_a_signal_held_over_a_fork_ends_the_child_with_the_default_handler(tmp_path):
    """A SIGTERM that reaches a child while the signals of the fork are held is delivered once the
    command's handler is reset there: the child ends. (Delivered before, to the inherited handler, it
    raised inside the at-fork hooks, which ignore exceptions, and the child lived on.)"""
    import subprocess

    script = tmp_path / "hooks.py"
    script.write_text(SIGNAL_IN_THE_HOOKS)
    p = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == str(int(signal.SIGTERM)), p.stderr


SIDE_INTERRUPTED = """
import multiprocessing.process as mp, os, signal, sys
from pipeline.executors import ProcessExecutor, side_calls

start = mp.BaseProcess.start
def start_then_interrupt(self):  # a Ctrl-C while the side process starts, held over its fork
    start(self)
    os.kill(os.getpid(), signal.SIGINT)
mp.BaseProcess.start = start_then_interrupt

ex = ProcessExecutor(workers=1)
side = side_calls(ex)
try:
    side.start(fork=True)
except KeyboardInterrupt:
    pass
recorded = side._process is not None
side.close(stop=True)
print(recorded, side._process is None)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="forks")
def test_a_side_process_interrupted_as_it_starts_is_ended(tmp_path):
    """The interrupt held over the side process's fork is raised after the fork: the process is
    recorded by then, so that ``close`` ends it (it was not, and the exit waited on it for ever)."""
    import subprocess

    script = tmp_path / "side_interrupted.py"
    script.write_text(SIDE_INTERRUPTED)
    p = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["True", "True"]


# --- side calls: work beside the pool, in order ------------------------------------------------------
def write_after(path: str, text: str, delay: float) -> str:
    time.sleep(delay)
    with open(path, "w") as fh:
        fh.write(text)
    return text


def side_pid() -> int:
    return os.getpid()


def kill_self() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def test_side_calls_are_a_process_beside_local_workers_and_inline_elsewhere(processes):
    assert isinstance(side_calls(processes), SideProcess)
    assert type(side_calls(SerialExecutor())) is InlineCalls


def test_a_side_process_runs_its_calls_in_order_in_another_process(processes, tmp_path):
    with side_calls(processes, prepare=side_pid) as side:
        side.start()
        side.submit(seeded_work, 11)
        side.submit(write_after, str(tmp_path / "a"), "first", 0.2)
        side.submit(write_after, str(tmp_path / "a"), "second", 0.0)
        side.submit(side_pid)
        *values, pid = side.results()
    assert values == [seeded_work(11), "first", "second"]
    assert (tmp_path / "a").read_text() == "second", "the calls ran in the order they were sent"
    assert pid != os.getpid()
    assert side.seconds >= 0.2
    inline = InlineCalls()
    inline.submit(seeded_work, 11)
    assert inline.results() == [seeded_work(11)]


SIDE_FORKED = """
import os, threading
from pipeline.executors import ProcessExecutor, side_calls

def parent():
    return os.getppid()

if __name__ == "__main__":
    ex = ProcessExecutor(workers=1)  # (ex.fork false: its workers would start from the fork server)
    with side_calls(ex) as side:
        started = side.start_forked()
        side.submit(parent)
        print(started, side.results() == [os.getpid()], side.start_forked())
    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    with side_calls(ex) as side:
        started = side.start_forked()
        idle = side._process is None
        side.submit(parent)
        print(started, idle, side.results() != [os.getpid()])
    stop.set()
    t.join()
"""


def test_a_side_process_forks_early_from_here_only_while_no_other_thread_runs(tmp_path):
    import subprocess

    script = tmp_path / "side.py"
    script.write_text(SIDE_FORKED)
    p = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    forked, threaded = p.stdout.splitlines()
    assert forked == "True True True", "forked from this process (not a fork server), started once"
    assert threaded == "False True True", "a thread runs: left to the first call, through the fork server"


def test_a_failed_side_call_raises_its_own_exception_with_the_remote_traceback(processes):
    with side_calls(processes) as side:
        side.submit(fails_on_three, 1)
        side.submit(fails_on_three, 3)
        with pytest.raises(ArithmeticError, match="three is not allowed") as info:
            side.results()
    assert "fails_on_three" in str(info.value.__cause__), "the side process's traceback is the cause"


def test_a_dead_side_process_is_a_lost_worker(processes):
    with side_calls(processes) as side:
        side.submit(kill_self)
        with pytest.raises(WorkerLost, match="side process died"):
            side.results()


def test_a_side_process_stopped_while_busy_writes_nothing_more(processes, tmp_path):
    late = tmp_path / "late"
    with pytest.raises(KeyboardInterrupt), side_calls(processes) as side:
        side.submit(write_after, str(late), "too late", 1.0)
        raise KeyboardInterrupt  # the run fails while the side call still runs: it is stopped at once
    time.sleep(1.5)
    assert not late.exists()


# --- lanes: side calls at once, in processes forked from the side process after its prepare ----------
def wait_for(path: str, timeout: float) -> bool:
    """Wait until ``path`` exists (another call creates it): true if it did within ``timeout``."""
    end = time.time() + timeout
    while time.time() < end:
        if os.path.exists(path):
            return True
        time.sleep(0.01)
    return False


def prepared_pid() -> int:
    """The pid of the process whose prepare ran (inherited by the lanes forked after it)."""
    return _PREPARED[0]


_PREPARED: list[int] = [0]


def remember_pid() -> None:
    _PREPARED[0] = os.getpid()


def fail_prepare() -> None:
    raise ArithmeticError("prepare failed")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="lanes fork (Linux)")
def test_lanes_run_their_calls_at_once_and_answer_in_submission_order(processes, tmp_path):
    flag = str(tmp_path / "flag")
    with side_calls(processes, prepare=remember_pid, lanes=2) as side:
        side.submit(wait_for, flag, 30.0)  # lane 0: waits for lane 1's file
        side.submit(write_after, flag, "made", 0.0)  # lane 1
        side.submit(side_pid)  # lane 0
        side.submit(side_pid)  # lane 1
        side.submit(prepared_pid)  # lane 0
        side.submit(prepared_pid)  # lane 1
        found, made, pid0, pid1, prep0, prep1 = side.results()
    assert found is True and made == "made", "the first call could only end once the second had run"
    assert len({pid0, pid1, os.getpid()}) == 3, "two lanes, in two processes other than this one"
    assert prep0 == prep1 == pid0, "the prepare ran once, in the first lane's process, before the fork"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="lanes fork (Linux)")
def test_a_dead_lane_is_a_lost_worker_and_a_failed_prepare_fails_every_lane(processes):
    with side_calls(processes, lanes=2) as side:
        side.submit(side_pid)
        side.submit(kill_self)
        with pytest.raises(WorkerLost, match="lane 1"):
            side.results()
    with side_calls(processes, prepare=fail_prepare, lanes=2) as side:
        for _ in range(2):
            side.submit(side_pid)
            with pytest.raises(ArithmeticError, match="prepare failed"):
                side.results()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="lanes fork (Linux)")
def test_lanes_stopped_while_busy_write_nothing_more(processes, tmp_path):
    late = [tmp_path / "late0", tmp_path / "late1"]
    pids = []
    with pytest.raises(KeyboardInterrupt), side_calls(processes, lanes=2) as side:
        side.submit(side_pid)
        side.submit(side_pid)
        pids = side.results()
        side.submit(write_after, str(late[0]), "too late", 1.0)
        side.submit(write_after, str(late[1]), "too late", 1.0)
        raise KeyboardInterrupt
    time.sleep(1.5)
    assert not any(p.exists() for p in late)
    for pid in pids:  # both lanes are gone (the second killed by the kernel with its parent)
        assert _state(pid) in ("gone", "Z"), f"lane process {pid} is {_state(pid)}"


def _state(pid: int) -> str:
    """A process's state letter from /proc (``Z``: dead, not yet reaped by whoever adopted it), or
    ``gone``."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return "gone"


def _stopped_child(folder: str, swallowed: bool) -> None:
    """In a child process: a task under ended_cleanly with a temporary folder of its own, struck by
    SIGTERM; with ``swallowed`` the task's code swallows whatever the signal raises (as C code on the
    way can)."""
    import signal as sig

    from pipeline import executors
    from pipeline.paths import TEMPORARIES

    with executors.ended_cleanly():
        os.makedirs(os.path.join(folder, "half-made"))
        TEMPORARIES.add(folder)
        try:
            os.kill(os.getpid(), sig.SIGTERM)
            time.sleep(5)
        except BaseException:  # noqa: BLE001, S110 - the point of the test
            if not swallowed:
                raise
        time.sleep(5)
    os._exit(0)  # (reached only if the stop was lost)


@pytest.mark.parametrize("swallowed", [False, True])
def test_a_stopped_task_cleans_up_and_ends_its_worker(tmp_path, swallowed):
    """SIGTERM during a task under ended_cleanly removes the task's temporaries and ends the process
    with 128 + SIGTERM, in the handler itself: also when the task's code would swallow an exception
    raised there (an exception from a handler was once lost inside an import, and the worker ran on
    with its temporary folder)."""
    import multiprocessing

    folder = tmp_path / ".tmp-run"
    p = multiprocessing.get_context("fork").Process(target=_stopped_child, args=(str(folder), swallowed))
    p.start()
    p.join(timeout=30)
    assert p.exitcode == 128 + signal.SIGTERM
    assert not folder.exists()
