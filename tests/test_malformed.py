"""Bad input to ``fourbar run``: every malformed task file or option gives exit status 2, exactly one
line on stderr that names the problem, no traceback, and nothing created on disk.

The corpus is ``tests/data/malformed/``; ``EXPECTED.json`` maps each file to a piece of text its
error line must contain (the field, or the kind of problem). Unreadable files, directories and missing
paths are made in the tests (tests run as root, which reads a ``chmod 000`` file anyway, so that file
also holds bytes that are not UTF-8: it is bad input either way).
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.errors import InputError

DATA = Path(__file__).parent / "data" / "malformed"
EXPECTED: dict[str, str] = json.loads((DATA / "EXPECTED.json").read_text())
#: Fewest malformed files the corpus must hold (issue 7).
MIN_CORPUS = 40


def _bad_run(capsys: pytest.CaptureFixture[str], tmp_path: Path, task: str, *options: str) -> str:
    """Run ``fourbar run TASK --out OUT`` in-process; assert the bad-input contract; return the line."""
    out = tmp_path / "out"
    code = main(["run", task, "--out", str(out), "--quiet", "--executor", "serial", *options])
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert code == 2, captured.err
    assert len(lines) == 1, lines
    assert lines[0].startswith("fourbar run: error: ")
    assert "Traceback" not in captured.err
    assert captured.out == ""
    assert not out.exists(), "bad input must not create the output folder"
    return lines[0]


def test_corpus_is_large_and_complete() -> None:
    files = {p.name for p in DATA.iterdir() if p.name != "EXPECTED.json"}
    assert len(files) >= MIN_CORPUS
    assert files == set(EXPECTED), "every corpus file needs an expected message, and back"


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_malformed_task_file(name: str, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    line = _bad_run(capsys, tmp_path, str(DATA / name))
    assert EXPECTED[name].lower() in line.lower()


def test_unreadable_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    p = tmp_path / "locked.json"
    p.write_bytes(b'{"name": "caf\xe9", "poses": [[0, 0, 0], [1, 0.5, 0.3], [2, 0.8, 0.6]]}')
    p.chmod(0)
    try:
        line = _bad_run(capsys, tmp_path, str(p))
    finally:
        p.chmod(0o600)
    assert "permission denied" in line.lower() or "utf-8" in line.lower()


def test_directory_as_task(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    d = tmp_path / "folder.json"
    d.mkdir()
    assert "directory" in _bad_run(capsys, tmp_path, str(d))


def test_a_device_as_task_is_refused_without_reading_and_a_pipe_is_read_to_the_limit(
        capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """``/dev/zero`` would never end; a pipe (``fourbar run <(make-task)``) is read, up to the size
    limit of a task file however much its writer sends."""
    import os
    import threading

    from pipeline.task import MAX_FILE_BYTES, read_document

    assert "is a device or a socket" in _bad_run(capsys, tmp_path, "/dev/zero")
    fifo = tmp_path / "task.json"
    os.mkfifo(fifo)

    def send(data: bytes) -> None:
        with open(fifo, "wb") as fh, contextlib.suppress(BrokenPipeError):
            fh.write(data)

    writer = threading.Thread(target=send, args=(b'{"poses": [[0, 0, 0], [1, 0.5, 0.3], [2, 0.8, 0.6]]}',))
    writer.start()
    assert read_document(fifo)["poses"][2] == [2, 0.8, 0.6]
    writer.join()
    writer = threading.Thread(target=send, args=(b" " * (MAX_FILE_BYTES + 10),))
    writer.start()
    with pytest.raises(InputError, match="larger than"):
        read_document(fifo)
    writer.join()


def test_a_late_duplicate_among_many_poses_is_named(capsys: pytest.CaptureFixture[str],
                                                     tmp_path: Path) -> None:
    poses = [[i * 0.01, (i * 37 % 101) * 0.01, 0.001 * i] for i in range(3000)]
    poses.append(list(poses[1234]))
    task = tmp_path / "many.json"
    task.write_text(json.dumps({"poses": poses}))
    assert "poses[3000]: duplicates poses[1234]" in _bad_run(capsys, tmp_path, str(task))


def test_missing_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert "no such file" in _bad_run(capsys, tmp_path, str(tmp_path / "nowhere.json")).lower()


def test_unknown_builtin_name(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    line = _bad_run(capsys, tmp_path, "no-such-builtin-task")
    assert "no-such-builtin-task" in line and "hsieh2017-9" in line  # names the valid choices


@pytest.mark.parametrize("options, field", [
    (("--starts", "0"), "starts"),
    (("--starts", "-3"), "starts"),
    (("--seed", "-1"), "seed"),
])
def test_bad_options(options: tuple[str, ...], field: str, capsys: pytest.CaptureFixture[str],
                     tmp_path: Path) -> None:
    assert field in _bad_run(capsys, tmp_path, "hsieh2017-9", *options)


def test_out_is_a_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    code = main(["run", "hsieh2017-9", "--out", str(f), "--quiet"])
    captured = capsys.readouterr()
    assert code == 2 and len(captured.err.splitlines()) == 1 and "out" in captured.err
    assert f.read_text() == "x"


@pytest.mark.parametrize("name", ["pose_nan_token.json", "empty.json"])
def test_command_line_process(name: str, tmp_path: Path) -> None:
    """The real console entry point (a fresh process): same contract, nothing on stdout."""
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "pipeline", "run", str(DATA / name), "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert len(proc.stderr.splitlines()) == 1 and EXPECTED[name].lower() in proc.stderr.lower()
    assert "Traceback" not in proc.stderr
    assert not out.exists()


@pytest.mark.parametrize(("depth", "suffix", "words"), [
    (600, ".json", "source: is nested more than"), (5000, ".json", "nested too deeply to read"),
    (5000, ".toml", "nested too deeply to read"), (65, ".json", "source: is nested more than"),
])
def test_a_document_nested_too_deeply_is_refused(depth: int, suffix: str, words: str,
                                                 capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """A ``source`` note nested 600 levels deep passed the checks and then ended the run in a
    RecursionError as the run copied the task into ``task.json``; deeper ones were called invalid JSON."""
    poses = [[0, 0, 0], [1, 0.2, 0.1], [2, 0.5, 0.3], [2.5, 1.0, 0.6], [2.6, 1.6, 0.9]]
    path = tmp_path / f"deep{suffix}"
    if suffix == ".json":
        path.write_text(json.dumps({"name": "deep", "poses": poses})[:-1]
                        + ', "source": ' + "[" * depth + "]" * depth + "}")
    else:
        nest = "[" * depth + "]" * depth
        path.write_text(f'name = "deep"\nposes = {json.dumps(poses)}\nsource = {nest}\n')
    assert words in _bad_run(capsys, tmp_path, str(path))


def test_a_document_nested_as_deep_as_allowed_is_read(tmp_path: Path) -> None:
    from pipeline.task import MAX_NESTING, load_task

    poses = [[0, 0, 0], [1, 0.2, 0.1], [2, 0.5, 0.3]]
    path = tmp_path / "deep.json"
    nest = json.loads("[" * MAX_NESTING + "]" * MAX_NESTING)
    path.write_text(json.dumps({"name": "deep", "poses": poses, "source": nest}))
    assert load_task(path).name == "deep"


@pytest.mark.parametrize("argv", [["run", "--starts", "abc"], ["batch"], ["frob"], ["check", "t.json"],
                                  ["run", "--no-such-option"], ["run", "x.json", "a\nb"]])
def test_a_bad_command_line_is_one_line_and_exit_2(argv: list[str],
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """argparse's own errors printed the usage block above the error: one line now, as for every
    other bad input, naming where the options are described."""
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and len(err.splitlines()) == 1, err
    assert "error:" in err and "--help" in err and "Traceback" not in err
    if argv[0] == "run":  # (a stray argument of a command points at the command's own help)
        assert "see fourbar run --help" in err


@pytest.mark.parametrize("suffix", [".json", ".toml"])
def test_a_byte_order_mark_before_the_document_is_read_past(suffix: str, tmp_path: Path) -> None:
    """Some editors start UTF-8 files with a byte-order mark: it was refused, JSON's message even
    telling the user to decode with utf-8-sig. A mark alone is an empty file."""
    from pipeline.task import load_task

    path = tmp_path / f"bom{suffix}"
    body = ('{"name": "bom", "poses": [[0, 0, 0], [1, 0.2, 0.1], [2, 0.5, 0.3]]}' if suffix == ".json"
            else 'name = "bom"\nposes = [[0, 0, 0], [1, 0.2, 0.1], [2, 0.5, 0.3]]\n')
    path.write_bytes(b"\xef\xbb\xbf" + body.encode())
    assert load_task(path).name == "bom"
    path.write_bytes(b"\xef\xbb\xbf\n")
    with pytest.raises(InputError, match="is empty"):
        load_task(path)


def test_a_file_name_with_a_line_break_keeps_the_error_on_one_line(capsys: pytest.CaptureFixture[str],
                                                                    tmp_path: Path) -> None:
    line = _bad_run(capsys, tmp_path, str(tmp_path / "two\nlines.json"))
    assert "two\\nlines.json" in line
