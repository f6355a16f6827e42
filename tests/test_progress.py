"""Progress of a run: a line as each start ends (with the best so far), delivered as the starts end on
every executor; the kernels compiled once, in the parent, before any worker; silence with --quiet and
nothing but the report on stdout with --json."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
import time
from multiprocessing import forkserver

import pytest
from test_run import write_small_task

from pipeline import compiled
from pipeline.cli import main
from pipeline.executors import ProcessExecutor, SerialExecutor
from pipeline.synthesis import StartLine, synthesize
from pipeline.task import builtin_task_path, load_task

#: The acceptance bound: a start's line is printed at most this long after the start ended (seconds).
LINE_LATENCY_S = 2.0
STARTS = 6


def _lines(executor) -> tuple[list[tuple[float, str]], object]:
    got: list[tuple[float, str]] = []
    res = synthesize(load_task(builtin_task_path("hsieh2017-9")), starts=STARTS, seed=3, executor=executor,
                     progress=lambda line: got.append((time.time(), line)))
    return got, res


def _check(got: list[tuple[float, str]], res) -> None:
    starts = [(t, ln) for t, ln in got if isinstance(ln, StartLine)]
    assert sorted(ln.candidate.index for _, ln in starts) == list(range(STARTS)), "one line per start"
    assert [ln.done for _, ln in starts] == list(range(1, STARTS + 1))
    for t, ln in starts:
        assert t - ln.candidate.finished <= LINE_LATENCY_S, ln
        assert "best so far" in ln
    # the best so far is the best of the starts ended before the line, and the last one is the result's
    ended = []
    for _, ln in starts:
        ended.append(ln.candidate)
        same = [c.errors.metric_rms for c in ended if c.feasible == ln.best.feasible]
        assert ln.best.errors.metric_rms == min(same)
        assert ln.best.feasible or not any(c.feasible for c in ended)
    assert starts[-1][1].best.fourbar.to_json() == res.fourbar.to_json()
    # the lines come before the ranking's summary line
    assert got.index(starts[-1]) < max(i for i, (_, ln) in enumerate(got) if ln.startswith("best:"))


def test_start_lines_as_the_starts_end_serial():
    _check(*_lines(SerialExecutor()))


def test_start_lines_as_the_starts_end_in_processes():
    # a process has one fork server, started by its first pool: only a fresh one gets the preload
    fresh = getattr(forkserver._forkserver, "_forkserver_pid", None) is None
    with ProcessExecutor(2) as ex:
        got, res = _lines(ex)
        if fresh:  # the workers were forked from a server that had loaded the kernels
            assert all(ex.map(_kernels_loaded, range(2)))
    _check(got, res)
    serial = synthesize(load_task(builtin_task_path("hsieh2017-9")), starts=STARTS, seed=3)
    assert [c.fourbar.to_json() for c in res.all] == [c.fourbar.to_json() for c in serial.all]


def _kernels_loaded(_: int) -> bool:
    return compiled._done is not None


PRELOADED = """
import sys, threading
from pipeline import compiled
from pipeline.executors import ProcessExecutor, _forks

def loaded(_):
    return compiled._done is not None and all(m in sys.modules for m in compiled.WORKER_MODULES)

if __name__ == "__main__":
    if sys.argv[1] == "thread":  # the fork server's workers (pipeline.warm loads them there)
        stop = threading.Event()
        threading.Thread(target=stop.wait, daemon=True).start()
    else:
        compiled.warm_up()
    ex = ProcessExecutor(workers=2)
    compiled.prepare_workers(ex)
    print(_forks(ex._pool), all(ex.map(loaded, range(4))))
    ex.close()
"""


@pytest.mark.parametrize(("how", "forked"), [("fork", "True"), ("thread", "False")])
def test_workers_start_with_the_kernels_and_the_modules_of_a_start_loaded(tmp_path, how, forked):
    """Forked from the parent, or from the fork server when a thread runs: either way every worker has
    the kernels and :data:`pipeline.compiled.WORKER_MODULES` before its first call (loaded once, not
    by each worker)."""
    script = tmp_path / "preloaded.py"
    script.write_text(PRELOADED)
    p = subprocess.run([sys.executable, str(script), how], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == [forked, "True"]


def _cli(args: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(args)
    return code, out.getvalue(), err.getvalue()


def test_quiet_prints_nothing_and_json_only_the_report(tmp_path):
    task = write_small_task(tmp_path / "small.json")
    code, out, err = _cli(["run", str(task), "--out", str(tmp_path / "q"), "--starts", "3", "--quiet",
                           "--executor", "serial"])
    assert code == 0 and out == "" and err == ""
    code, out, err = _cli(["run", str(task), "--out", str(tmp_path / "j"), "--starts", "3", "--json",
                           "--executor", "serial"])
    assert code == 0 and json.loads(out)["status"]
    assert len([ln for ln in err.splitlines() if ln.strip().startswith("start ")]) == 3
    assert "best so far" in err


def test_the_command_with_local_workers_is_silent_when_quiet_and_its_json_complete(tmp_path):
    """The whole ``fourbar`` process (workers, the figures' process, the exit that skips the
    interpreter's teardown): with --quiet nothing on either stream, with --json the whole report on
    stdout, flushed before the exit."""
    task = write_small_task(tmp_path / "small.json")
    base = [sys.executable, "-m", "pipeline", "run", str(task), "--starts", "3", "--executor", "processes"]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # stdout buffered, as usual
    quiet = subprocess.run([*base, "--out", str(tmp_path / "q"), "--quiet"], capture_output=True, text=True,
                           timeout=300, env=env)
    assert (quiet.returncode, quiet.stdout, quiet.stderr) == (0, "", "")
    out = tmp_path / "j"
    done = subprocess.run([*base, "--out", str(out), "--json"], capture_output=True, text=True, timeout=300,
                          env=env)
    assert done.returncode == 0, done.stderr
    (run_dir,) = os.listdir(out)
    assert done.stdout.endswith("}\n"), "the whole line, its end too"
    assert json.loads(done.stdout) == json.loads((out / run_dir / "report.json").read_text())
    assert "figures drawn" in done.stderr and "Traceback" not in done.stderr


@pytest.mark.slow
def test_a_cold_cache_is_compiled_once_and_said_so(tmp_path):
    """numba's JIT and a fresh numba cache folder: the first warm-up says it compiles and how long it
    took (the rows' kernels in a second process meanwhile); the next process loads them silently."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"), "FOURBAR_KERNELS": "jit"}
    code = ("from pipeline import compiled, closest, drivable; compiled.warm_up(print); "
            "poses = [closest._kernel, drivable._arcs_closest_kernel, drivable._arcs_kernel]; "
            "here = {k.__name__ for k in compiled.KERNELS if sum(k.stats.cache_misses.values())}; "
            "print('cached', compiled.cached(), 'compiled here', compiled.compiled_signatures(), "
            "'rows here', sorted(here - {k.__name__ for k in poses}), 'poses here', len(here))")
    first = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert "compiling the numerical kernels" in first.stdout
    assert "compiled the numerical kernels in" in first.stdout
    # the parent compiled the closest poses' kernels only (global, the arcs, the assignment on them);
    # the helper process compiled the rows' kernels
    assert "rows here [] poses here 3" in first.stdout
    second = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert second.stdout.strip() == "cached True compiled here 0 rows here [] poses here 0"


@pytest.mark.slow
def test_a_cold_run_compiles_nothing_after_its_warm_up(tmp_path):
    """The default run on worker processes with numba's JIT from a fresh numba cache: every kernel is
    compiled in the warm-up, before the workers start, and nothing after it (no worker compiles, no
    second signature from an array that lost its read-only flag on the way back from a worker)."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"), "NUMBA_DEBUG_CACHE": "1",
           "FOURBAR_KERNELS": "jit"}
    p = subprocess.run([sys.executable, "-m", "pipeline", "run", "--out", str(tmp_path / "out"),
                        "--executor", "processes"], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                       text=True)  # numba's log (stdout) and the progress (stderr) in the order written
    out = p.stdout
    assert p.returncode in (0, 1), out[-2000:]
    assert "compiled the numerical kernels in" in out
    after = out.split("compiled the numerical kernels in", 1)[1]
    assert "data saved" in out.split("compiled the numerical kernels in", 1)[0]  # (the log is on)
    assert "data saved" not in after, [ln for ln in after.splitlines() if "data saved" in ln]
