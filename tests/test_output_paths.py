"""Every option that names an output is checked before anything is written: a file where a folder
should be, a missing folder, a folder where a file should be → exit 2, one line naming the option,
no traceback, nothing created (issue 16: ``fourbar run --out F/sub`` was a NotADirectoryError).

Tests run as root, who may write anywhere, so "unwritable" is made with a regular file standing
where a folder is needed."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.errors import InputError
from pipeline.executors import SerialExecutor
from pipeline.fourbar import FourBar
from pipeline.paths import current_umask, output_file, output_folder
from pipeline.recording import analytic_trajectory, write_motion


def _tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


@pytest.fixture
def place(tmp_path):
    """A folder with a regular file ``F``, a four-bar, and a small MCAP log."""
    (tmp_path / "F").write_text("x")
    fb = FourBar.from_json({"ground": [[0.0, 0.0], [4.0, 0.5]], "coupler": [[-0.5, 0.3], [2.5, 1.0]],
                            "crank": 1.0, "follower": 3.5})
    (tmp_path / "fb.json").write_text(json.dumps(fb.to_json()))
    traj = analytic_trajectory(fb, np.linspace(0.0, 1.0, 20), timestep=1e-3)
    write_motion(tmp_path / "log.mcap", traj, fourbar=fb, targets=traj.coupler_pose[[0, 10, 19]],
                 closest=traj.coupler_pose[[0, 10, 19]])
    return tmp_path


#: (argv with {bad} where the output path goes, the option the error line must name)
CASES = [
    (["run", "hsieh2017-9", "--out", "{bad}", "--starts", "1", "--quiet"], "out"),
    (["batch", "hsieh2017-9", "--out", "{bad}", "--starts", "1", "--quiet"], "out"),
    (["check", "hsieh2017-9", "--fourbar", "fb.json", "--simulate", "--mjcf", "{bad}"], "--mjcf"),
    (["inspect", "log.mcap", "--plot", "{bad}"], "--plot"),
    (["inspect", "log.mcap", "--recover", "{bad}"], "--recover"),
    (["inspect", "log.mcap", "--recover", "ok.mcap", "--plot", "{bad}"], "--plot"),
    (["bench", "closest", "--json", "{bad}"], "--json"),
]
#: Bad output paths (relative to the folder of :func:`place`): under a regular file, in a folder
#: that does not exist (for a file option), a folder where a file is needed.
BAD = {"under-a-file": "F/sub", "deep-under-a-file": "F/a/b.x", "missing-folder": "nowhere/x.out",
       "a-folder": "."}


@pytest.mark.parametrize("bad", sorted(BAD))
@pytest.mark.parametrize("argv, option", CASES, ids=[c[0][0] + "-" + c[1] for c in CASES])
def test_bad_output_path_is_exit_2_one_line_nothing_written(place, capsys, monkeypatch, argv, option, bad):
    monkeypatch.chdir(place)
    path = BAD[bad]
    if argv[0] in ("run", "batch") and bad in ("missing-folder", "a-folder"):
        pytest.skip("a folder option: a missing folder is made, an existing one receives the run")
    before = _tree(place)
    code = main([a.replace("{bad}", path) for a in argv])
    cap = capsys.readouterr()
    assert code == 2, cap.err
    lines = cap.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"fourbar {argv[0]}: error: {option}"), lines
    assert "Traceback" not in cap.err and cap.out == ""
    assert _tree(place) == before, "nothing may be written on exit 2"
    assert (place / "F").read_text() == "x"


def test_the_issue_example_in_a_real_process(place):
    """``fourbar run --out F/sub`` with F a regular file, as a user runs it."""
    p = subprocess.run([sys.executable, "-m", "pipeline", "run", "--out", "F/sub", "--quiet"], cwd=place,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.startswith("fourbar run: error: out: cannot make the folder F/sub")
    assert "is a file, not a folder" in p.stderr and len(p.stderr.splitlines()) == 1


def test_path_checks(tmp_path):
    (tmp_path / "F").write_text("x")
    assert output_folder(tmp_path / "new" / "deeper", "out") == str(tmp_path / "new" / "deeper")
    assert output_file(tmp_path / "F", "--plot") == str(tmp_path / "F")  # replacing a file is fine
    for fn, p in ((output_folder, tmp_path / "F"), (output_folder, tmp_path / "F" / "x"),
                  (output_folder, ""), (output_file, tmp_path), (output_file, tmp_path / "F" / "x"),
                  (output_file, tmp_path / "no" / "x"), (output_file, "")):
        with pytest.raises(InputError):
            fn(p, "opt")
    assert not os.path.exists(tmp_path / "new")


@pytest.mark.parametrize("command", [["run", "hsieh2017-9", "--starts", "1", "--quiet"],
                                     ["exact", "hsieh2017-9"], ["batch", "hsieh2017-9", "--quiet"]])
def test_a_folder_the_checks_pass_but_the_system_refuses_is_exit_2(command, capsys):
    """``/proc`` passes root's access test (``os.access``) and refuses ``mkdir`` (a
    FileNotFoundError traceback out of ``fourbar run --out /proc/x``)."""
    code = main([*command, "--out", "/proc/fourbar-test"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and "Traceback" not in "".join(err)
    # (the batch finds it before it starts anything: one line, no header)
    assert len(err) == 1 if command[0] == "batch" else True
    assert ("out: cannot make files in /proc:" if command[0] == "batch"
            else "out: cannot make a folder in /proc/fourbar-test") in err[-1]


def test_a_full_disk_while_the_run_writes_is_exit_2_and_leaves_nothing(tmp_path, capsys, monkeypatch):
    """A write that fails for lack of space (here the MCAP writer's) ends the run with one line naming
    ``out``, once the temporary folder is removed."""
    import errno

    from pipeline import recording

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(recording, "write_motion", full)
    out = tmp_path / "out"
    code = main(["run", "hsieh2017-9", "--out", str(out), "--starts", "1", "--quiet", "--executor", "serial"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err == [f"fourbar run: error: out: cannot write the run directory in {out}: "
                                 "No space left on device"]
    assert not out.exists()  # (made by the run, removed with it)


@pytest.mark.parametrize("command, folder", [(["exact", "figure3-5"], "burmester.png"),
                                             (["exact", "figure3-5"], "exact.json"),
                                             (["batch", "hsieh2017-9", "--quiet"], "index.html")])
def test_a_folder_where_an_output_file_goes_is_refused_before_anything_runs(command, folder, tmp_path,
                                                                              capsys):
    """``exact`` wrote one of its two files and then raised IsADirectoryError; ``batch`` ran every
    task and then raised writing its index."""
    (tmp_path / "out" / folder).mkdir(parents=True)
    code = main([*command, "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "is a folder" in err[0]
    assert sorted(os.listdir(tmp_path / "out")) == [folder]


@pytest.mark.parametrize("argv", [["exact", "figure3-5", "--out", ""],
                                  ["bench", "--quick", "closest", "--json", ""]])
def test_an_empty_output_path_is_refused(argv, capsys):
    """(``exact --out ""`` and ``bench --json ""`` were taken as no option: exit 0, nothing written.)"""
    assert main(argv) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_an_error_that_is_not_about_the_run_directory_stays_an_error(tmp_path, monkeypatch):
    """Only the disk's errors, or a refused or vanished file of the run directory itself, become
    "cannot write the run directory": a missing file elsewhere (a template, say) is the program's
    fault and must not be dressed as bad input."""
    import errno

    from pipeline import recording
    from pipeline.runner import execute
    from pipeline.task import builtin_task_path

    def missing(*args, **kwargs):
        raise FileNotFoundError(errno.ENOENT, "No such file or directory", "/nowhere/template.json")

    monkeypatch.setattr(recording, "write_motion", missing)
    out = tmp_path / "out"
    with pytest.raises(FileNotFoundError):
        execute(builtin_task_path("hsieh2017-9"), out=out, starts=1, executor=SerialExecutor())
    assert not out.exists()  # (made by the run, removed with it)


# --- what the access test cannot tell, and writes that fail half way ----------------------------------
SYS_FILE = "/sys/fourbar-cannot-write-here.xml"  # root passes os.access there; the write fails


@pytest.mark.skipif(not os.path.isdir("/sys/kernel"), reason="no sysfs here")
def test_a_path_that_passes_the_access_test_but_cannot_be_written_is_refused_first(place, capsys):
    """``check --simulate --mjcf`` and ``bench --json`` into sysfs: exit 2 with one line before any
    work (they printed a PermissionError traceback after the simulation or the benchmark)."""
    with pytest.raises(InputError, match="cannot write") as e:
        output_file(SYS_FILE, "--mjcf")
    assert e.value.field == "--mjcf"
    code = main(["check", "hsieh2017-9", "--fourbar", str(place / "fb.json"), "--simulate",
                 "--mjcf", SYS_FILE])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "--mjcf" in err and "Traceback" not in err
    code = main(["bench", "html", "--json", SYS_FILE])
    err = capsys.readouterr().err
    assert code == 2 and "--json" in err and "running" not in err


def test_the_probe_changes_nothing(tmp_path):
    kept = tmp_path / "kept.txt"
    kept.write_text("old")
    output_file(kept, "--json")
    assert kept.read_text() == "old"
    output_file(tmp_path / "new.txt", "--json")
    assert not (tmp_path / "new.txt").exists()


def test_a_write_that_fails_half_way_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    """A full disk at the flush (ENOSPC from fsync, as a small tmpfs gives it) while writing the MJCF
    model or a JSON file: the file is as it was (here: absent, or the old text) and no temporary
    file is left beside it."""
    import errno

    from pipeline.mjcf import write_mjcf
    from pipeline.report import write_json

    def full(_fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    old = tmp_path / "model.xml"
    old.write_text("<old/>")
    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match="No space"):
        write_mjcf(old, "<mujoco/>" * 1000)
    with pytest.raises(OSError, match="No space"):
        write_json(tmp_path / "report.json", {"a": 1})
    assert old.read_text() == "<old/>"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.xml"]
    monkeypatch.undo()
    write_json(tmp_path / "report.json", {"a": 1})
    assert json.loads((tmp_path / "report.json").read_text()) == {"a": 1}
    assert oct((tmp_path / "report.json").stat().st_mode & 0o777) == oct(0o666 & ~current_umask())


def test_exact_on_a_full_disk_is_exit_2_and_leaves_no_folder(tmp_path, monkeypatch, capsys):
    import errno

    import pipeline.burmester_plot as bp

    def full(*_a, **_k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(bp, "plot_burmester", full)
    out = tmp_path / "ex"
    assert main(["exact", "hsieh2017-59", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    last = err.splitlines()[-1]  # (after the warning that five of the 59 poses are used)
    assert last.startswith("fourbar exact: error: --out") and "No space left" in last
    assert "Traceback" not in err and not out.exists()


def test_an_unforeseen_os_error_is_one_line_and_exit_2(monkeypatch, capsys):
    """An OSError that no check foresaw (a file that vanished mid-command) is one line, exit 2."""
    from pipeline import cli

    def vanished(_args):
        raise FileNotFoundError(2, "No such file or directory", "/somewhere/gone")

    parser = cli.build_parser()
    monkeypatch.setattr(cli, "build_parser", lambda: _Fixed(parser, vanished))
    assert main(["exact", "hsieh2017-59"]) == 2
    err = capsys.readouterr().err
    assert err == "fourbar exact: error: No such file or directory: /somewhere/gone\n"


class _Fixed:
    """A parser whose parsed arguments run ``fn`` (an unforeseen OSError inside a command)."""

    def __init__(self, parser, fn):
        self.parser, self.fn = parser, fn

    def parse_known_args(self, argv):
        args, stray = self.parser.parse_known_args(argv)
        args._run = self.fn
        return args, stray

    def print_help(self):
        self.parser.print_help()


def test_a_whole_write_goes_through_a_link_and_keeps_the_file_s_mode(tmp_path):
    from pipeline.paths import write_atomically

    real = tmp_path / "real.json"
    real.write_text("old")
    os.chmod(real, 0o600)
    link = tmp_path / "link.json"
    link.symlink_to(real)
    write_atomically(link, "new")
    assert link.is_symlink() and os.readlink(link) == str(real)
    assert real.read_text() == "new" and oct(real.stat().st_mode & 0o777) == oct(0o600)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.json", "real.json"]


def test_a_whole_write_to_a_pipe_writes_into_it(tmp_path):
    """A FIFO (or a device) is written in place: renaming over it would put a plain file there."""
    import threading

    from pipeline.paths import write_atomically

    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()))
    reader.start()
    write_atomically(fifo, "through the pipe")
    reader.join(timeout=10)
    assert got == [b"through the pipe"]
    assert stat_is_fifo(fifo)


def stat_is_fifo(p) -> bool:
    import stat

    return stat.S_ISFIFO(os.lstat(p).st_mode)


def test_a_whole_write_of_a_name_near_the_limit(tmp_path):
    from pipeline.paths import write_atomically

    long = tmp_path / ("m" * 250 + ".xml")
    write_atomically(long, "<mujoco/>")
    assert long.read_text() == "<mujoco/>" and len(list(tmp_path.iterdir())) == 1


def test_an_os_error_of_the_program_stays_a_traceback(monkeypatch):
    """A file missing from the package is a fault of the program, not bad input: it is raised."""
    from pipeline import cli
    from pipeline.paths import about_storage

    inside = os.path.join(os.path.dirname(cli.__file__), "..", "templates", "gone.html")
    e = FileNotFoundError(2, "No such file or directory", inside)
    assert not about_storage(e)
    assert about_storage(FileNotFoundError(2, "No such file or directory", "/elsewhere/x.json"))

    def missing(_args):
        raise e

    parser = cli.build_parser()
    monkeypatch.setattr(cli, "build_parser", lambda: _Fixed(parser, missing))
    with pytest.raises(FileNotFoundError):
        main(["exact", "hsieh2017-59"])


def test_signals_are_deferred_while_a_temporary_is_made_and_raised_after():
    """An interrupt while a temporary is being made is raised when the block ends (where the caller's
    clean-up knows the name), not inside it; an ignored signal stays ignored."""
    import signal

    from pipeline.paths import signals_deferred

    seen = []
    with pytest.raises(KeyboardInterrupt):
        with signals_deferred():
            signal.raise_signal(signal.SIGINT)
            seen.append("still inside")
    assert seen == ["still inside"]
    before = signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:
        with signals_deferred():
            signal.raise_signal(signal.SIGHUP)
        assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGHUP, before)


def test_the_folders_a_failed_run_made_are_found_as_makedirs_makes_them(tmp_path, monkeypatch):
    """``x/../y/z`` makes ``x`` too, and a folder made through a link lies where the link points: the
    clean-up removed the normalised names and left ``x`` (or the folder behind the link) behind."""
    from pipeline.paths import make_folder, missing_folders, remove_empty

    monkeypatch.chdir(tmp_path)
    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "real")
    for path in ("x/../y/z", "link/new/deep", str(tmp_path / "a" / "b")):
        made = missing_folders(path)
        make_folder(path, "out")
        remove_empty(made)
    assert sorted(os.listdir(tmp_path)) == ["link", "real"] and os.listdir(tmp_path / "real") == []


def test_a_probe_file_left_by_a_killed_process_does_not_block_the_folder(tmp_path):
    from pipeline.paths import writable_folder

    (tmp_path / f".fourbar-probe-{os.getpid()}-{threading.get_ident()}").write_text("")
    writable_folder(str(tmp_path), "out")  # (a name of its own each time)
    assert len(os.listdir(tmp_path)) == 1
