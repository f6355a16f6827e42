"""``fourbar inspect``: the report of an intact log, and damaged logs reported, salvaged and recovered."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader, breakup_chunk

from pipeline.cli import main
from pipeline.fourbar import FourBar
from pipeline.inspection import inspect_mcap
from pipeline.metric import Metric
from pipeline.recording import analytic_trajectory, write_motion
from pipeline.se2 import to_affine

STEPS = 500
SMALL_CHUNK = 16 * 1024
DT = 2e-3
FB = FourBar.from_json({"ground": [[0.0, 0.0], [4.0, 0.5]], "coupler": [[-0.5, 0.3], [2.5, 1.0]],
                        "crank": 1.0, "follower": 3.5})
#: Steps whose logged poses serve as targets (so the nearest logged pose is known exactly).
TARGET_STEPS = [40, 222, 431]
METRIC = Metric.from_points([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    d = tmp_path_factory.mktemp("inspect")
    phi = -1.0 + np.linspace(0.0, 2.0 * np.pi, STEPS)
    traj = analytic_trajectory(FB, phi, timestep=DT, first_step=1)
    gap = traj.gap.copy()
    gap[123] = 3.5e-4  # a known largest gap
    traj = type(traj)(traj.time, traj.crank_angle, traj.joint_angles, traj.coupler_pose, gap, traj.body_pos,
                      traj.body_quat, traj.timestep)
    targets = traj.coupler_pose[TARGET_STEPS] + np.array([0.0, 0.0, 0.0])
    targets[1] += [0.02, 0.0, 0.01]  # not exactly on the path
    path = d / "good.mcap"
    write_motion(path, traj, fourbar=FB, targets=targets, closest=traj.coupler_pose[TARGET_STEPS],
                 mjcf="<mujoco/>", reached=[True, False, True], metric=METRIC, chunk_size=SMALL_CHUNK)
    return path, traj, targets


def run_cli(capsys, *argv):
    rc = main(["inspect", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, out, err


def all_messages(path):
    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        return [(c.topic, m.log_time, m.data) for _s, c, m in r.iter_messages(log_time_order=False)]


def test_intact_file_report_matches_what_was_written(written, capsys):
    path, traj, targets = written
    rc, out, err = run_cli(capsys, path, "--json")
    assert rc == 0 and err == ""
    rep = json.loads(out)
    assert rep["intact"] and rep["problems"] == []
    assert rep["library"].startswith("fourbar ") and rep["profile"] == ""
    assert rep["message_count"] == 2 * STEPS + 3
    counts = {c["topic"]: c["messages"] for c in rep["channels"]}
    assert counts == {"/tf": STEPS, "/fourbar/state": STEPS, "/fourbar/scene": 1, "/fourbar/targets": 1,
                      "/fourbar/closest": 1}
    dt_ns = round(DT * 1e9)
    assert rep["start_ns"] == dt_ns and rep["end_ns"] == STEPS * dt_ns
    state = next(c for c in rep["channels"] if c["topic"] == "/fourbar/state")
    assert state["hz"] == pytest.approx(1.0 / DT)
    assert {s["name"] for s in rep["schemas"]} == {"foxglove.FrameTransforms", "fourbar.State",
                                                    "foxglove.SceneUpdate", "foxglove.PosesInFrame"}
    assert rep["chunks"]["compression"] == {"zstd": rep["chunks"]["count"]} and rep["chunks"]["count"] > 3
    assert rep["index"]["chunk_count"] == rep["chunks"]["count"]
    assert {"fourbar.linkage", "fourbar.targets", "fourbar.trajectory", "fourbar.recording"} <= \
        set(rep["metadata"])
    assert rep["attachments"] == [{"name": "fourbar.xml", "media_type": "application/xml", "bytes": 9,
                                   "log_time": 0}]
    m = rep["motion"]
    assert m["steps"] == STEPS
    assert m["crank_min"] == traj.crank_angle.min() and m["crank_max"] == traj.crank_angle.max()
    assert m["crank_swept"] == pytest.approx(2 * np.pi, rel=1e-12)
    assert m["crank_turns"] == pytest.approx(1.0, rel=1e-12)
    assert m["max_gap"] == 3.5e-4 and m["max_gap_step"] == 124
    assert [t["reached"] for t in m["targets"]] == [True, False, True]
    # the nearest logged pose, recomputed from the file, against a brute-force loop over the steps
    for t, q in zip(m["targets"], targets, strict=True):
        d = [math.sqrt(np.trace((to_affine(p) - to_affine(q)) @ METRIC.G @ (to_affine(p) - to_affine(q)).T))
             for p in traj.coupler_pose]
        k = int(np.argmin(d))
        assert t["nearest_step"] == k + 1 and t["distance"] == pytest.approx(d[k], abs=1e-12)
        assert t["nearest_pose"] == traj.coupler_pose[k].tolist()
    assert [t["nearest_step"] for i, t in enumerate(m["targets"]) if i != 1] == [41, 432]
    assert m["targets"][0]["position_error"] == 0.0


def test_text_report_and_plot(written, capsys, tmp_path):
    path, _traj, _t = written
    png = tmp_path / "motion.png"
    rc, out, err = run_cli(capsys, path, "--plot", png)
    assert rc == 0, err
    assert "intact" in out and "/fourbar/state" in out and "NOT reached" in out and "fourbar.xml" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def chunk_spans(path):
    """(start, end, message_end_time) of every chunk, from the intact file's own index."""
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    return [(ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length, ci.message_end_time)
            for ci in s.chunk_indexes]


def messages_in_chunk(path, offset):
    """Messages in the chunk at ``offset`` of the intact file, read by the mcap library itself."""
    with open(path, "rb") as f:
        f.seek(offset)
        chunk = next(iter(StreamReader(f, skip_magic=True, emit_chunks=True).records))
        return sum(1 for r in breakup_chunk(chunk) if isinstance(r, Message))


def check_damaged(capsys, damaged, tmp_path, original):
    """Run inspect with --recover on a damaged file: exit 2, one stderr line, no traceback; the recovered
    file is intact and holds exactly the salvaged messages, each identical to one of the original's."""
    rec = tmp_path / "recovered.mcap"
    rc, out, err = run_cli(capsys, damaged, "--json", "--recover", rec)
    assert rc == 2
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1 and "damaged" in err
    rep = json.loads(out)
    assert not rep["intact"] and rep["problems"]
    got = all_messages(rec)
    assert len(got) == rep["recovered"]["messages"]
    orig = set(all_messages(original))
    assert set(got) <= orig
    again, _ = inspect_mcap(rec)
    assert again.intact, again.problems
    return rep, got


@pytest.mark.parametrize("fraction", [0.0, 0.004, 0.25, 0.5, 0.9, 0.999, "magic", "last"])
def test_truncated_files_report_salvage_and_recover(written, capsys, tmp_path, fraction):
    path, _traj, _t = written
    data = path.read_bytes()
    cut = {"magic": len(data) - 8, "last": len(data) - 1}.get(fraction) if isinstance(fraction, str) \
        else int(fraction * len(data))
    damaged = tmp_path / "cut.mcap"
    damaged.write_bytes(data[:cut])
    rep, got = check_damaged(capsys, damaged, tmp_path, path)
    # every message of a chunk that ends before the cut is salvaged (the index of the intact file says
    # which chunks those are)
    whole = [end_t for _s, end, end_t in chunk_spans(path) if end <= cut]
    if whole:
        expect = sum(1 for _t, t, _d in all_messages(path) if t < max(whole))
        assert len(got) >= expect
    if isinstance(fraction, str):  # only the summary/magic was lost: every message survives
        assert len(got) == 2 * STEPS + 3


def test_flipped_bytes_in_a_chunk_lose_only_that_chunk(written, capsys, tmp_path):
    path, _traj, _t = written
    spans = chunk_spans(path)
    start, end, _ = spans[len(spans) // 2]
    data = bytearray(path.read_bytes())
    for i in range(8):
        data[(start + end) // 2 + i] ^= 0xFF
    damaged = tmp_path / "flip.mcap"
    damaged.write_bytes(bytes(data))
    rep, got = check_damaged(capsys, damaged, tmp_path, path)
    assert rep["chunks"]["lost"] == 1
    assert len(got) == 2 * STEPS + 3 - messages_in_chunk(path, start)


@pytest.mark.parametrize("where", ["chunk_length", "chunk_compression", "magic", "summary", "message_index"])
def test_flipped_bytes_elsewhere_are_detected_and_recovered(written, capsys, tmp_path, where):
    path, _traj, _t = written
    data = bytearray(path.read_bytes())
    spans = chunk_spans(path)
    start, end, _ = spans[2]
    pos = {"chunk_length": start + 3, "chunk_compression": start + 9 + 30, "magic": 2,
           "summary": len(data) - 200, "message_index": end + 30}[where]
    data[pos] ^= 0x5A
    damaged = tmp_path / "flip.mcap"
    damaged.write_bytes(bytes(data))
    rep, got = check_damaged(capsys, damaged, tmp_path, path)
    # a broken chunk header loses that chunk, and only it (the scan resynchronises on the next one); a
    # corrupt record length is repaired from the chunk's own fields; damage outside chunks loses nothing
    lost = messages_in_chunk(path, start) if where == "chunk_compression" else 0
    assert len(got) == 2 * STEPS + 3 - lost


def test_not_an_mcap_file_and_missing_file(tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_text("hello, this is not an MCAP file\n" * 20)
    rc, out, err = run_cli(capsys, junk)
    assert rc == 2 and "Traceback" not in err and "magic" in err
    assert "DAMAGED" in out and "library:     —" in out and "None" not in out
    assert "the file holds no /fourbar/state messages" in out
    rc, out, err = run_cli(capsys, tmp_path / "missing.mcap")
    assert rc == 2 and err.count("\n") == 1 and "does not exist" in err


def test_cli_process_exits_2_without_traceback_on_a_truncated_file(written, tmp_path):
    path, _traj, _t = written
    damaged = tmp_path / "half.mcap"
    damaged.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    p = subprocess.run([sys.executable, "-m", "pipeline", "inspect", str(damaged)], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "damaged" in p.stderr
    assert "motion:" in p.stdout


def test_foreign_mcap_with_lz4_and_nan_state_is_reported_without_crashing(tmp_path, capsys):
    from mcap.writer import CompressionType, Writer

    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.LZ4)
        w.start(profile="x", library="other")
        sid = w.register_schema("fourbar.State", "jsonschema", b"{}")
        cid = w.register_channel("/fourbar/state", "json", sid)
        other = w.register_channel("/other", "json", 0)
        w.add_message(cid, 1, b'{"step":0,"time":0,"crank_angle":NaN}', 1)
        w.add_message(other, 2, b"[1,2]", 2)
        w.finish()
    rc, out, err = run_cli(capsys, path, "--json")
    rep = json.loads(out)
    assert rc == 0 and rep["intact"] and rep["library"] == "other"
    assert rep["chunks"]["compression"] == {"lz4": 1} and rep["message_count"] == 2
    assert rep["motion"] is None  # the one state message is not valid JSON (NaN): nothing to summarise
    rc, out, err = run_cli(capsys, path)  # the text says why there is no motion
    assert rc == 0 and "none of the 1 /fourbar/state messages decodes" in out
    rc, out, err = run_cli(capsys, path, "--plot", tmp_path / "motion.png")
    assert rc == 2 and err.count("\n") == 1 and "--plot" in err and "none of the 1" in err
    assert not (tmp_path / "motion.png").exists()
    rc, out, err = run_cli(capsys, path, "--recover", tmp_path / "no" / "such" / "dir.mcap")
    assert rc == 2 and err.count("\n") == 1 and "--recover" in err
