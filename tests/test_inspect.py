"""``fourbar inspect``: the report of an intact log, and damaged logs reported, salvaged and recovered."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader, breakup_chunk

from pipeline.cli import main
from pipeline.fourbar import FourBar
from pipeline.inspection import PLOT_LIMIT, inspect_mcap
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


# --- odd values in a well-formed log ------------------------------------------------------------------
def write_log(path, messages, metadata=None):
    """A small intact MCAP file: topic → ``(log_time, payload)`` pairs (one channel each), and metadata
    records by name."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        for topic, msgs in messages.items():
            cid = w.register_channel(topic, "json", 0)
            for t, data in msgs:
                w.add_message(cid, log_time=t, data=data, publish_time=t)
        for name, values in (metadata or {}).items():
            w.add_metadata(name, values)
        w.finish()
    return path


def state_msg(**over):
    d = {"step": 1, "time": 0.0, "crank_angle": 0.1, "joint_angles": {"crank": 0.1, "coupler": 0.2,
         "follower": 0.3}, "coupler_pose": {"x": 1.0, "y": 2.0, "theta": 0.3}, "gap": 0.0, **over}
    return json.dumps(d).encode()


def dynamics_msg(**over):
    from pipeline.trajectory import PINS

    d = {"crank_angle": 0.5, "torque": 2.0, "power": 3.0, "pins": {p: {"norm": 1.0} for p in PINS}, **over}
    return json.dumps(d).encode()


def test_dynamics_messages_that_do_not_decode_are_counted_not_fatal(tmp_path, capsys):
    """An integer beyond any float, nesting deeper than the JSON parser's recursion limit, a number
    given as a string: each such /fourbar/dynamics message is undecodable, the rest is summarised."""
    bad = [b'{"crank_angle":1' + b"0" * 400 + b', "torque": 1, "power": 1}', b"[" * 100_000,
           dynamics_msg(torque="nan"), dynamics_msg(power=True)]
    path = write_log(tmp_path / "dyn.mcap", {"/fourbar/dynamics": list(enumerate([dynamics_msg(), *bad]))})
    rc, out, err = run_cli(capsys, path, "--json")
    assert rc == 0 and err == ""
    dyn = json.loads(out)["dynamics"]
    assert dyn["steps"] == 1 and dyn["undecodable"] == len(bad) and dyn["torque_peak_Nm"] == 2.0
    only_bad = write_log(tmp_path / "dyn_bad.mcap", {"/fourbar/dynamics": list(enumerate(bad))})
    rc, out, err = run_cli(capsys, only_bad)
    assert rc == 0 and err == ""
    assert f"dynamics:    none (none of the {len(bad)} /fourbar/dynamics messages decodes" in out


def test_state_fields_must_be_finite_numbers(tmp_path, capsys):
    """Booleans and strings are not numbers, a step is an integer, and a non-finite value (JSON has
    none; ``1e400`` parses as infinity) makes the message undecodable."""
    bad = [state_msg(step=True), state_msg(step="3"), state_msg(step=1.5), state_msg(gap="nan"),
           state_msg(crank_angle="inf"), state_msg(time=False), state_msg(time=7).replace(b"7", b"1e400"),
           state_msg(crank_angle=10**400)]
    good = [state_msg(step=1), state_msg(step=2.0, crank_angle=0.4, gap=1e-6)]
    path = write_log(tmp_path / "types.mcap", {"/fourbar/state": list(enumerate(good + bad))})
    rc, out, err = run_cli(capsys, path, "--json")
    assert rc == 0 and err == ""
    m = json.loads(out)["motion"]
    assert m["steps"] == len(good) and m["undecodable"] == len(bad)
    assert (m["crank_min"], m["crank_max"], m["max_gap"], m["max_gap_step"]) == (0.1, 0.4, 1e-6, 2)


def test_log_times_beyond_int64_are_reported_in_seconds(tmp_path, capsys):
    """An MCAP log time is a u64: 2**63 and 2**64 - 1 are valid and reported as they are."""
    last = 2**64 - 1
    msgs = [(0, state_msg(step=1)), (2**63, state_msg(step=2)),
            (last, state_msg(step=3, coupler_pose={"x": 5.0, "y": 5.0, "theta": 0.0}))]
    path = write_log(tmp_path / "late.mcap", {"/fourbar/state": msgs},
                     {"fourbar.targets": {"poses": json.dumps([[5.0, 5.0, 0.0]])}})
    rc, out, err = run_cli(capsys, path, "--json")
    assert rc == 0 and err == ""
    rep = json.loads(out)
    m = rep["motion"]
    assert rep["end_ns"] == last and m["steps"] == 3 and m["undecodable"] == 0
    assert m["time_range"] == [0.0, last * 1e-9]
    assert m["targets"][0]["nearest_step"] == 3 and m["targets"][0]["nearest_time"] == last * 1e-9


def test_nearest_poses_of_many_targets_in_bounded_memory(tmp_path, monkeypatch):
    """Targets × steps pairs are compared a block at a time: 1500 × 1500 (all at once, the metric's
    differences alone are 108 MB) stay within a few MB, with the same results as all at once."""
    import tracemalloc

    import pipeline.inspection as inspection

    n = 1500
    rng = np.random.default_rng(7)
    poses = rng.uniform(-1.0, 1.0, (n, 3))
    msgs = [(k, state_msg(step=k, coupler_pose={"x": x, "y": y, "theta": th}))
            for k, (x, y, th) in enumerate(poses.tolist())]
    targets = poses[::-1] + rng.normal(0.0, 1e-3, (n, 3))
    path = write_log(tmp_path / "many.mcap", {"/fourbar/state": msgs}, {"fourbar.targets": {
        "poses": json.dumps(targets.tolist()), "metric_G": json.dumps(np.diag([1.0, 2.0, 0.5]).tolist())}})
    c = inspection.scan(path)
    tracemalloc.start()
    try:
        blocked = inspection.motion_summary(c)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 32 * 2**20, f"{peak / 2**20:.0f} MB"
    assert [t.nearest_step for t in blocked.targets] == list(range(n - 1, -1, -1))
    monkeypatch.setattr(inspection, "NEAREST_BLOCK", n * n)
    assert inspection.motion_summary(c) == blocked


def test_a_plot_may_not_overwrite_the_input_or_the_recovered_file(written, capsys, tmp_path):
    """``--plot`` and ``--recover`` naming one file wrote the recovered MCAP and then the PNG over it
    (exit 0); ``--plot`` naming the input (an MCAP file called .png) replaced the log with its plot."""
    import shutil

    path, _traj, _t = written
    same = tmp_path / "same.png"
    rc, out, err = run_cli(capsys, path, "--recover", same, "--plot", same)
    assert rc == 2 and out == "" and err.count("\n") == 1 and "--recover" in err and not same.exists()
    log = tmp_path / "log.png"
    shutil.copy(path, log)
    rc, out, err = run_cli(capsys, log, "--plot", tmp_path / "." / "log.png")
    assert rc == 2 and "input" in err and log.read_bytes() == open(path, "rb").read()


def test_plot_of_another_format_is_refused_before_anything_is_written(written, capsys, tmp_path):
    path, _traj, _t = written
    rec, plot = tmp_path / "rec.mcap", tmp_path / "plot.txt"
    rc, out, err = run_cli(capsys, path, "--recover", rec, "--plot", plot)
    assert rc == 2 and out == "" and err.count("\n") == 1 and "--plot" in err and ".png" in err
    assert not rec.exists() and not plot.exists()


@pytest.mark.parametrize("kind", ["empty", "directory", "symlink loop", "dangling symlink"])
def test_paths_that_are_not_a_file_are_refused(tmp_path, capsys, kind):
    loop, dangling = tmp_path / "loop.mcap", tmp_path / "dangling.mcap"
    loop.symlink_to(loop)
    dangling.symlink_to(tmp_path / "missing.mcap")
    arg, says = {"empty": ("", "the path is empty"), "directory": (tmp_path, "is a directory"),
                 "symlink loop": (loop, "is a symlink loop"),
                 "dangling symlink": (dangling, "does not exist")}[kind]
    rc, out, err = run_cli(capsys, arg)
    assert rc == 2 and out == "" and err.count("\n") == 1 and "FILE: " in err and says in err


@pytest.mark.parametrize("kind", ["fifo", "character device"])
def test_special_files_are_refused_without_reading_them(tmp_path, kind):
    """A fifo would block the read for ever and ``/dev/zero`` would fill the memory: both are refused
    before reading (run as a process with a time and a memory limit, so that a regression fails)."""
    import resource

    if kind == "fifo":
        arg = tmp_path / "log.mcap"
        os.mkfifo(arg)
    else:
        arg = "/dev/zero"
        if not os.path.exists(arg):
            pytest.skip("no /dev/zero")

    def limit_memory():
        resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))

    p = subprocess.run([sys.executable, "-m", "pipeline", "inspect", str(arg)], capture_output=True,
                       text=True, timeout=60, preexec_fn=limit_memory)
    assert p.returncode == 2 and p.stdout == "" and "Traceback" not in p.stderr
    assert p.stderr == f"fourbar inspect: error: FILE: {str(arg)!r} is a {kind}; give a regular .mcap file\n"


# --- what the run recorded against what the log shows ---------------------------------------------
#: The reach tolerance recorded with ``tolerant``: the closest poses are logged poses (distance 0).
TOLERANCE = 1e-6


@pytest.fixture(scope="module")
def tolerant(tmp_path_factory, written):
    """The ``written`` log again, with the run's reach tolerance recorded."""
    _path, traj, targets = written
    path = tmp_path_factory.mktemp("tolerant") / "tol.mcap"
    write_motion(path, traj, fourbar=FB, targets=targets, closest=traj.coupler_pose[TARGET_STEPS],
                 reached=[True, False, True], tolerance=[TOLERANCE] * 3, metric=METRIC,
                 chunk_size=SMALL_CHUNK)
    return path


def surviving_states(path):
    """The ``/fourbar/state`` messages of a possibly truncated file, read by the mcap library's stream
    reader up to where it fails: ``(step, log_time, pose)`` in log-time order."""
    from mcap.exceptions import McapError
    from mcap.records import Channel

    topics, rows = {}, []
    with open(path, "rb") as f:
        try:
            for r in StreamReader(f).records:
                if isinstance(r, Channel):
                    topics[r.id] = r.topic
                elif isinstance(r, Message) and topics.get(r.channel_id) == "/fourbar/state":
                    d = json.loads(r.data)
                    p = d["coupler_pose"]
                    rows.append((d["step"], r.log_time, [p["x"], p["y"], p["theta"]]))
        except (McapError, EOFError, ValueError):
            pass  # the truncation
    return sorted(rows, key=lambda r: r[1])


def distance_to_polyline(states, pose):
    """Brute force: the metric distance (the verifier's embedding) from ``pose`` to every logged pose
    and every segment between consecutive steps, and the longest such segment."""
    best, longest = math.inf, 0.0
    q = METRIC.embed(pose)
    for i, (step, _t, p) in enumerate(states):
        a = METRIC.embed(p)
        best = min(best, float(np.linalg.norm(q - a)))
        if i + 1 < len(states) and states[i + 1][0] == step + 1:
            d = METRIC.embed(states[i + 1][2]) - a
            longest = max(longest, float(np.linalg.norm(d)))
            u = min(max(float(np.dot(q - a, d) / np.dot(d, d)), 0.0), 1.0)
            best = min(best, float(np.linalg.norm(q - a - u * d)))
    return best, longest


@pytest.mark.parametrize("recorded", [True, False])
def test_a_truncated_log_does_not_show_what_it_lost(written, request, capsys, tmp_path, recorded):
    """Cut before the last target's step, the log still reads "reached" for it from the metadata, but
    says that the part that survived does not come near it (by the recorded tolerance, or without one
    by the longest logged step); the recovered file says the same and that it was salvaged."""
    path = request.getfixturevalue("tolerant") if recorded else written[0]
    _p, traj, _targets = written
    closest = traj.coupler_pose[TARGET_STEPS]
    rc, out, _err = run_cli(capsys, path, "--json")  # intact: the log shows every target it reached
    rep = json.loads(out)
    assert rc == 0 and rep["status"] == "intact" and rep["salvage"] is None
    assert rep["motion"]["reached_not_in_log"] == []
    assert [t["in_log"] for t in rep["motion"]["targets"]][::2] == [True, True]

    # cut inside the chunk that holds the last target's step (logged steps count from 1)
    last_ns = (TARGET_STEPS[2] + 1) * round(DT * 1e9)
    start = next(s for s, _e, end_ns in chunk_spans(path) if end_ns >= last_ns)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:start + 100])
    states = surviving_states(cut)
    assert TARGET_STEPS[1] + 1 < states[-1][0] < TARGET_STEPS[2] + 1  # between targets 1 and 2
    rc, out, _err = run_cli(capsys, cut, "--json")
    rep = json.loads(out)
    assert rc == 2 and rep["status"] == "damaged"
    m = rep["motion"]
    assert m["steps"] == len(states)
    assert [t["reached"] for t in m["targets"]] == [True, False, True]  # what the run recorded
    for t, q in zip(m["targets"], closest, strict=True):
        d, longest = distance_to_polyline(states, q)
        assert t["log_distance"] == pytest.approx(d, abs=1e-9)
        tol = TOLERANCE if recorded else longest
        assert t["log_tolerance"] == pytest.approx(tol, rel=1e-9)
        assert t["log_tolerance_source"] == ("recorded" if recorded else "logged step")
        assert t["in_log"] == (d <= tol)
    assert [t["in_log"] for t in m["targets"]] == [True, True, False]
    assert m["reached_not_in_log"] == [2]

    rc, out, _err = run_cli(capsys, cut)
    assert "target(s) recorded as reached are not within the part of the log that survived: 2" in out
    line = next(s for s in out.splitlines() if s.strip().startswith("[2]"))
    assert "recorded as reached; NOT within the part of the log that survived" in line
    assert next(s for s in out.splitlines() if s.strip().startswith("[1]")).strip().startswith(
        "[1] recorded as NOT reached")

    rec = tmp_path / "rec.mcap"
    run_cli(capsys, cut, "--recover", rec)
    rc, out, _err = run_cli(capsys, rec, "--json")
    again = json.loads(out)
    assert rc == 0 and again["intact"] and again["status"] == "recovered"
    assert again["salvage"]["source"] == "cut.mcap" and again["salvage"]["messages"] == again["message_count"]
    assert again["salvage"]["problems"] == rep["problems"]
    assert again["motion"]["reached_not_in_log"] == [2]
    rc, out, _err = run_cli(capsys, rec)
    assert "status:      intact, RECOVERED from a damaged log" in out and "salvaged:  from cut.mcap" in out
    assert "NOT within the part of the log that survived" in out


def test_reach_tolerance_is_checked_when_written(written, tmp_path):
    from pipeline.errors import InputError

    _p, traj, targets = written
    kw = {"fourbar": FB, "targets": targets, "closest": traj.coupler_pose[TARGET_STEPS]}
    for bad, says in [({"tolerance": [1.0, 2.0], "metric": METRIC}, "per target"),
                      ({"tolerance": [1.0, -1.0, 1.0], "metric": METRIC}, "≥ 0"),
                      ({"tolerance": [1.0] * 3}, "metric")]:
        with pytest.raises(InputError, match=says):
            write_motion(tmp_path / "x.mcap", traj, **kw, **bad)
    assert not (tmp_path / "x.mcap").exists()
    write_motion(tmp_path / "y.mcap", traj, **kw, metric=METRIC, tolerance=[1.0, math.inf, None])
    meta = {m.name: m.metadata for m in make_reader(open(tmp_path / "y.mcap", "rb")).iter_metadata()}
    assert json.loads(meta["fourbar.targets"]["reach_tolerance"]) == [1.0, None, None]


# --- nothing half-written --------------------------------------------------------------------------
def folder_listing(folder):
    return sorted(os.listdir(folder))


@pytest.mark.parametrize("failure", ["full disk", "interrupt"])
def test_recover_that_fails_leaves_no_file(written, capsys, tmp_path, monkeypatch, failure):
    """A full disk (ENOSPC at the end, with most of the file already written) or Ctrl-C half way
    leaves neither a truncated OUT.mcap (which inspect would call damaged) nor a temporary; a file
    already there is left as it was."""
    import errno

    import pipeline.inspection as inspection

    path, _traj, _t = written
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    kept = out_dir / "kept.mcap"
    kept.write_bytes(b"earlier")
    Writer = inspection.Writer

    class Failing(Writer):
        added = 0

        def add_message(self, *a, **k):
            self.added += 1
            if failure == "interrupt" and self.added > STEPS:
                raise KeyboardInterrupt
            return super().add_message(*a, **k)

        def finish(self):
            super().finish()
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(inspection, "Writer", Failing)
    for target in (out_dir / "new.mcap", kept):
        rc, _out, err = run_cli(capsys, path, "--recover", target)
        if failure == "full disk":
            assert rc == 2 and err.count("\n") == 1 and "No space left on device" in err
        else:
            assert rc == 130 and "interrupted" in err
        assert folder_listing(out_dir) == ["kept.mcap"] and kept.read_bytes() == b"earlier"
    monkeypatch.setattr(inspection, "Writer", Writer)
    rc, _out, _err = run_cli(capsys, path, "--recover", kept)  # and once it can be written, it is
    assert rc == 0 and folder_listing(out_dir) == ["kept.mcap"] and inspect_mcap(kept)[0].intact


def test_plot_that_fails_leaves_no_file(written, capsys, tmp_path, monkeypatch):
    import errno

    from matplotlib.figure import Figure

    path, _traj, _t = written
    save = Figure.savefig

    def full_disk(self, fname, **kw):
        save(self, fname, **kw)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(Figure, "savefig", full_disk)
    rc, _out, err = run_cli(capsys, path, "--plot", tmp_path / "motion.png")
    assert rc == 2 and "--plot" in err and "No space left on device" in err
    assert folder_listing(tmp_path) == []


def test_a_chunk_cut_off_by_the_end_of_the_file_is_counted_lost(written, capsys, tmp_path):
    """A cut inside a chunk: that chunk is one of ``chunks.lost`` (with its compression and message
    times from the fields that survived, checked against the intact file's index), and the file
    recovered from it says one chunk was lost (it said 0 above the line naming the cut chunk)."""
    path, _traj, _t = written
    data = path.read_bytes()
    start, end, end_t = chunk_spans(path)[1]
    damaged = tmp_path / "cut.mcap"
    damaged.write_bytes(data[:(start + end) // 2])
    rep, _got = check_damaged(capsys, damaged, tmp_path, path)
    assert rep["chunks"]["lost"] == 1 and rep["chunks"]["count"] == 2
    with open(path, "rb") as f:
        ci = make_reader(f).get_summary().chunk_indexes[1]
    assert rep["chunks"]["compression"] == {ci.compression or "none": 2}
    _rep, contents = inspect_mcap(tmp_path / "recovered.mcap")
    salvage = next(md for md in contents.metadata if md.name == "fourbar.salvage")
    assert salvage.metadata["lost_chunks"] == "1"


@pytest.mark.parametrize("far", [1e100, 1e308])
def test_a_plot_leaves_out_and_names_what_lies_beyond_its_range(far, capsys, tmp_path, monkeypatch):
    """Targets (and a path step) recorded at ±1e308 are finite, but matplotlib's axis limits overflow
    there and it refused to draw (a traceback from ``--plot``); now the rest is drawn and the title
    names the targets left out."""
    path = write_log(tmp_path / "far.mcap", {"/fourbar/state": [
        (k + 1, state_msg(step=k, time=0.001 * k, crank_angle=0.01 * k,
                          coupler_pose={"x": far if k == 3 else 1.0 + k, "y": 2.0, "theta": 0.3}))
        for k in range(20)]}, metadata={"fourbar.targets": {
            "poses": json.dumps([[far, far, 0.0], [2.0, 2.0, 0.1], [-far, far, 0.0]]), "count": "3",
            "reached": "[true, true, false]"}})
    import matplotlib.axes

    titles = []
    real = matplotlib.axes.Axes.set_title
    monkeypatch.setattr(matplotlib.axes.Axes, "set_title",
                        lambda ax, label, *a, **k: (titles.append(label), real(ax, label, *a, **k))[1])
    png = tmp_path / "far.png"
    rc, _out, err = run_cli(capsys, path, "--plot", png)
    assert rc == 0, err
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert any("targets 0, 2)" in t for t in titles) == (far > PLOT_LIMIT), titles
