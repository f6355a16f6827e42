"""The MCAP log: exact round trip, the official Foxglove schemas, frames, determinism, robustness."""

from __future__ import annotations

import json
import math

import jsonschema
import numpy as np
import pytest
from mcap.decoder import DecoderFactory
from mcap.reader import make_reader

from pipeline.errors import InputError
from pipeline.fourbar import FourBar, configuration
from pipeline.recording import (
    TOPIC_CLOSEST,
    TOPIC_SCENE,
    TOPIC_SCHEMAS,
    TOPIC_STATE,
    TOPIC_TARGETS,
    TOPIC_TF,
    Recorder,
    analytic_trajectory,
    dumps,
    load_schema,
    step_payloads,
    write_motion,
)
from pipeline.trajectory import BODIES, JOINTS, Trajectory

#: Tolerance for frame geometry computed two ways (rounding only).
GEOM_TOL = 1e-12
#: Steps of the test motions; small chunks so the file has many.
STEPS = 400
SMALL_CHUNK = 16 * 1024

# A crank-rocker (crank 1 is the shortest link; 1 + 4 < 3 + 3.5) with an offset coupler point.
FB = FourBar.from_json({"ground": [[0.0, 0.0], [4.0, 0.5]], "coupler": [[-0.5, 0.3], [2.5, 1.0]],
                        "crank": 1.0, "follower": 3.5})


class JsonDecoderFactory(DecoderFactory):
    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


def motion(steps: int = STEPS, first_step: int = 0) -> Trajectory:
    phi = 0.3 + np.linspace(0.0, 2.0 * np.pi, steps) + 1e-3 * np.sin(np.arange(steps))
    return analytic_trajectory(FB, phi, sigma=1.0, timestep=2e-3, first_step=first_step)


def targets_and_closest() -> tuple[np.ndarray, np.ndarray]:
    closest = configuration(FB, np.array([0.5, 2.0, 4.5]), 1.0).pose
    return closest + np.array([0.01, -0.02, 0.03]), closest


def write(path, traj=None, **kw):
    traj = traj if traj is not None else motion()
    tg, cl = targets_and_closest()
    kw.setdefault("chunk_size", SMALL_CHUNK)
    return write_motion(path, traj, fourbar=FB, targets=tg, closest=cl, mjcf="<mujoco model='x'/>",
                        metadata={"seed": 7, "tolerance": 0.1}, results={"status": "verified"},
                        reached=[True, False, True], **kw)


def read_all(path):
    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True, decoder_factories=[JsonDecoderFactory()])
        msgs = [(s.name, c.topic, m, d) for s, c, m, d in r.iter_decoded_messages(log_time_order=False)]
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
        att = {a.name: a for a in r.iter_attachments()}
        summary = r.get_summary()
        header = r.get_header()
    return msgs, meta, att, summary, header


def quat_z(theta: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(0.5 * theta), "w": math.cos(0.5 * theta)}


def test_round_trip_every_logged_value_is_exact(tmp_path):
    traj = motion(first_step=3)
    path = tmp_path / "m.mcap"
    out = write(path, traj)
    assert out.complete and out.steps == STEPS
    msgs, meta, att, summary, header = read_all(path)
    assert header.library.startswith("fourbar ") and header.profile == ""
    dt_ns = 2_000_000
    state = [(m, d) for _, t, m, d in msgs if t == TOPIC_STATE]
    tf = [(m, d) for _, t, m, d in msgs if t == TOPIC_TF]
    assert len(state) == len(tf) == STEPS
    for k, ((m, d), (mt, dt)) in enumerate(zip(state, tf, strict=True)):
        ns = (3 + k) * dt_ns
        assert m.log_time == m.publish_time == mt.log_time == mt.publish_time == ns
        assert d["timestamp"] == {"sec": ns // 10**9, "nsec": ns % 10**9}
        assert d["step"] == 3 + k and m.sequence == mt.sequence == 3 + k + 1
        assert d["time"] == traj.time[k]
        assert d["crank_angle"] == traj.crank_angle[k]
        assert [d["joint_angles"][j] for j in JOINTS] == traj.joint_angles[k].tolist()
        assert [d["coupler_pose"][c] for c in ("x", "y", "theta")] == traj.coupler_pose[k].tolist()
        assert d["gap"] == traj.gap[k]
        assert [x["child_frame_id"] for x in dt["transforms"]] == list(BODIES)
        for b, x in enumerate(dt["transforms"]):
            assert x["parent_frame_id"] == "world" and x["timestamp"] == d["timestamp"]
            assert [x["translation"][c] for c in "xyz"] == traj.body_pos[k, b].tolist()
            w, qx, qy, qz = traj.body_quat[k, b].tolist()  # MuJoCo order in the trajectory
            assert x["rotation"] == {"x": qx, "y": qy, "z": qz, "w": w}
    # once-only messages at the first step's time
    t0 = 3 * dt_ns
    tg, cl = targets_and_closest()
    for topic, poses in ((TOPIC_TARGETS, tg), (TOPIC_CLOSEST, cl)):
        (m, d), = [(m, d) for _, t, m, d in msgs if t == topic]
        assert m.log_time == t0 and d["frame_id"] == "world"
        assert [[p["position"]["x"], p["position"]["y"]] for p in d["poses"]] == poses[:, :2].tolist()
        for p, th in zip(d["poses"], poses[:, 2], strict=True):
            assert p["orientation"] == pytest.approx(quat_z(th), abs=1e-15)
    # metadata: strings that parse back to the exact values
    assert json.loads(meta["fourbar.targets"]["poses"]) == tg.tolist()
    assert json.loads(meta["fourbar.targets"]["closest"]) == cl.tolist()
    assert json.loads(meta["fourbar.targets"]["reached"]) == [True, False, True]
    assert FourBar.from_json(json.loads(meta["fourbar.linkage"]["fourbar"])).params.tolist() == \
        FB.params.tolist()
    assert float(meta["fourbar.trajectory"]["timestep"]) == 2e-3
    assert float(meta["fourbar.trajectory"]["max_gap"]) == traj.max_gap
    assert meta["fourbar.run"] == {"seed": "7", "tolerance": "0.1"}
    assert meta["fourbar.results"] == {"status": "verified"}
    assert meta["fourbar.recording"]["complete"] == "true"
    assert all(isinstance(v, str) for rec in meta.values() for v in rec.values())
    assert att["fourbar.xml"].data == b"<mujoco model='x'/>"
    assert att["fourbar.xml"].media_type == "application/xml"
    # summary and index: zstd chunks, several of them, statistics that add up
    assert summary.statistics.message_count == len(msgs) == 2 * STEPS + 3
    assert len(summary.chunk_indexes) > 3
    assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}
    assert summary.statistics.message_start_time == t0
    assert summary.statistics.message_end_time == (3 + STEPS - 1) * dt_ns


def test_every_message_validates_against_its_schema(tmp_path):
    path = tmp_path / "m.mcap"
    write(path)
    msgs, *_ = read_all(path)
    validators = {}
    for name, topic, _m, d in msgs:
        assert TOPIC_SCHEMAS[topic] == name
        if name not in validators:
            schema = load_schema(name)
            jsonschema.validators.validator_for(schema).check_schema(schema)
            validators[name] = jsonschema.validators.validator_for(schema)(schema)
        validators[name].validate(d)
    assert set(validators) == set(TOPIC_SCHEMAS.values())
    # the validator does reject a transform with a missing field (the test can fail)
    bad = {"transforms": [{"parent_frame_id": "world", "child_frame_id": "crank"}]}
    with pytest.raises(jsonschema.ValidationError, match="required"):
        validators["foxglove.FrameTransforms"].validate(bad)


def test_scene_lines_are_frame_locked_links_in_their_frames(tmp_path):
    path = tmp_path / "m.mcap"
    write(path)
    msgs, *_ = read_all(path)
    (scene,) = [d for _, t, _m, d in msgs if t == TOPIC_SCENE]
    ents = {e["frame_id"]: e for e in scene["entities"]}
    assert set(ents) == {"world", "crank", "coupler", "follower"}
    assert all(e["frame_locked"] for e in ents.values())

    def pts(frame):
        return [[p["x"], p["y"]] for p in ents[frame]["lines"][0]["points"]]

    assert pts("world") == FB.ground.tolist()
    assert pts("crank") == [[0.0, 0.0], [FB.crank, 0.0]]
    assert pts("follower") == [[0.0, 0.0], [FB.follower, 0.0]]
    assert pts("coupler")[:2] == FB.coupler.tolist()


def _apply(tf, p):
    """Map a point of the child frame into the parent by a Foxglove transform (xyzw, z-rotation)."""
    q = tf["rotation"]
    th = 2.0 * math.atan2(q["z"], q["w"])
    c, s = math.cos(th), math.sin(th)
    assert abs(q["x"]) < GEOM_TOL and abs(q["y"]) < GEOM_TOL
    t = tf["translation"]
    return np.array([c * p[0] - s * p[1] + t["x"], s * p[0] + c * p[1] + t["y"]])


def _check_frames(path, fb, tol):
    """The pins of each link drawn in its body frame land where the analytic four-bar puts them."""
    msgs, *_ = read_all(path)
    state = [d for _, t, _m, d in msgs if t == TOPIC_STATE]
    tfs = [d for _, t, _m, d in msgs if t == TOPIC_TF]
    assert state
    for d, tf in zip(state, tfs, strict=True):
        cfg = configuration(fb, d["crank_angle"], 1.0)
        A, B = np.array([cfg.A.real, cfg.A.imag]), np.array([cfg.B.real, cfg.B.imag])
        x = {t["child_frame_id"]: t for t in tf["transforms"]}
        assert np.allclose(_apply(x["crank"], (fb.crank, 0.0)), A, atol=tol)
        assert np.allclose(_apply(x["coupler"], fb.coupler[0]), A, atol=tol)
        assert np.allclose(_apply(x["coupler"], fb.coupler[1]), B, atol=tol)
        assert np.allclose(_apply(x["follower"], (fb.follower, 0.0)), B, atol=tol)


def test_body_frames_put_the_pins_on_the_analytic_four_bar(tmp_path):
    path = tmp_path / "m.mcap"
    write(path)
    _check_frames(path, FB, GEOM_TOL)


def test_mujoco_trajectory_round_trip_and_frames(tmp_path):
    from pipeline import simulate
    from pipeline.mjcf import build_mjcf

    xml = build_mjcf(FB, 0.3, 1.0)
    traj = simulate.simulate(FB, 0.3, 1.0, steps=300, xml=xml)
    path = tmp_path / "sim.mcap"
    tg, cl = targets_and_closest()
    out = write_motion(path, traj, fourbar=FB, targets=tg, closest=cl, mjcf=xml, chunk_size=SMALL_CHUNK)
    assert out.complete and out.steps == traj.steps
    msgs, meta, att, *_ = read_all(path)
    state = [(m, d) for _, t, m, d in msgs if t == TOPIC_STATE]
    dt_ns = round(traj.timestep * 1e9)
    assert [m.log_time for m, _ in state] == [k * dt_ns for k in range(traj.steps)]
    assert np.array_equal([d["crank_angle"] for _, d in state], traj.crank_angle)
    assert np.array_equal([d["gap"] for _, d in state], traj.gap)
    assert att["fourbar.xml"].data.decode() == xml
    # MuJoCo's frames agree with the analytic linkage to the simulation's accuracy
    _check_frames(path, FB, 1e-4 * FB.size)


def test_files_are_byte_for_byte_deterministic(tmp_path):
    write(tmp_path / "a.mcap")
    write(tmp_path / "b.mcap")
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()


def test_recorder_finishes_the_file_when_the_block_raises(tmp_path):
    path = tmp_path / "crash.mcap"
    traj = motion(50)
    with pytest.raises(RuntimeError, match="boom"), Recorder(path, flush_every=10) as rec:
        for k in range(30):
            rec.log_step(k, k * 1000, float(traj.time[k]), float(traj.crank_angle[k]),
                         traj.joint_angles[k].tolist(), traj.coupler_pose[k].tolist(), float(traj.gap[k]),
                         traj.body_pos[k].tolist(), traj.body_quat[k][:, [1, 2, 3, 0]].tolist())
        raise RuntimeError("boom")
    msgs, meta, _att, summary, _h = read_all(path)  # the indexed reader opens it
    assert summary is not None and summary.statistics.message_count == 60
    assert meta["fourbar.recording"]["complete"] == "false"
    assert meta["fourbar.recording"]["steps"] == "30"
    assert "boom" in meta["fourbar.recording"]["stopped"]


def test_non_finite_step_ends_the_log_there_with_a_status(tmp_path):
    traj = motion(60)
    gap = traj.gap.copy()
    gap[41] = np.nan
    bad = Trajectory(traj.time, traj.crank_angle, traj.joint_angles, traj.coupler_pose, gap, traj.body_pos,
                     traj.body_quat, traj.timestep)
    out = write(tmp_path / "nan.mcap", bad)
    assert out.steps == 41 and not out.complete and "gap" in out.stopped
    msgs, meta, *_ = read_all(tmp_path / "nan.mcap")
    assert sum(1 for _, t, *_ in msgs if t == TOPIC_STATE) == 41
    assert meta["fourbar.recording"]["complete"] == "false"


@pytest.mark.parametrize("change, field", [
    ({"gap": np.zeros(5)}, "trajectory.gap"),
    ({"timestep": 1e-10 / 3}, "trajectory.timestep"),
    ({"time": np.zeros(STEPS)}, "trajectory.time"),
])
def test_bad_trajectories_raise_input_errors_naming_the_field(tmp_path, change, field):
    traj = motion()
    fields = {k: getattr(traj, k) for k in ("time", "crank_angle", "joint_angles", "coupler_pose", "gap",
                                            "body_pos", "body_quat", "timestep")}
    fields.update(change)
    with pytest.raises(InputError) as e:
        write(tmp_path / "x.mcap", Trajectory(**fields))
    assert e.value.field == field


def test_closest_needs_one_pose_per_target(tmp_path):
    tg, cl = targets_and_closest()
    with pytest.raises(InputError, match="one pose per target"):
        write_motion(tmp_path / "x.mcap", motion(10), fourbar=FB, targets=tg, closest=cl[:2])


def test_step_templates_write_exactly_the_json_of_the_reference_dicts(tmp_path):
    rng = np.random.default_rng(5)
    vals = [-0.0, 0.0, 1.0, -1e-300, 5e-324, 1.7976931348623157e308, 0.1 + 0.2, -123456.789, 1e16, 2.5e-7]
    path = tmp_path / "t.mcap"
    rows = []
    with Recorder(path) as rec:
        for k in range(20):
            v = rng.choice(vals, size=26).tolist()
            args = (k, 10**9 * k + 7, v[0], v[1], v[2:5], v[5:8], abs(v[8]),
                    [v[9:12], v[12:15], v[15:18]], [v[18:22], v[22:26], [0.0, 0.0, 0.0, 1.0]])
            rec.log_step(*args)
            rows.append(args)
        with pytest.raises(InputError, match="non-finite"):
            rec.log_step(20, 0, 0.0, float("nan"), [0.0] * 3, [0.0] * 3, 0.0, [[0.0] * 3] * 3,
                         [[0.0] * 4] * 3)
    with open(path, "rb") as f:
        got = [(c.topic, m.data) for _s, c, m in make_reader(f).iter_messages(log_time_order=False)]
    want = []
    for args in rows:
        tf, st = step_payloads(*args)
        want += [(TOPIC_TF, dumps(tf)), (TOPIC_STATE, dumps(st))]
    assert got == want


@pytest.mark.parametrize("bad, field", [({"fourbar": None}, "fourbar"), ({"metric": "x"}, "metric"),
                                        ({"chunk_size": 0}, "chunk_size"), ({"reached": 5}, "reached"),
                                        ({"timestep": 1e9}, "trajectory.timestep")])
def test_bad_arguments_raise_before_the_file_is_opened(tmp_path, bad, field):
    """These raised AttributeError, TypeError or struct.error from inside the writing, after the file
    had been made: a finished file (or a truncated one) of a motion that was never written."""
    traj = motion(50)
    if "timestep" in bad:  # steps 1e9 s apart: beyond MCAP's uint64 nanoseconds
        traj = analytic_trajectory(FB, np.linspace(0.0, 1.0, 50), timestep=bad.pop("timestep"))
    tg, cl = targets_and_closest()
    kw = {"fourbar": FB, "targets": tg, "closest": cl, **bad}
    with pytest.raises(InputError) as e:
        write_motion(tmp_path / "m.mcap", traj, **kw)
    assert e.value.field == field
    assert not (tmp_path / "m.mcap").exists()


def test_a_motion_starting_late_with_a_dynamics_sweep_stays_in_log_time_order(tmp_path):
    """The once-only messages (scene, targets, closest poses) were written at the motion's first step,
    and a dynamics sweep's steps (its own clock from 0) after them: a motion that starts after 0
    broke the file's log-time order, which streaming readers rely on."""
    import types

    traj = motion(steps=200, first_step=50)  # the motion starts at 0.1 s
    n = 100
    dyn = types.SimpleNamespace(time=np.arange(n) * 1e-3, crank_angle=np.zeros(n), crank_speed=np.ones(n),
                                torque=np.zeros(n), power=np.zeros(n), pin_forces=np.zeros((n, 4, 2)),
                                timestep=1e-3, to_json=lambda: {"status": "ok"})
    tg, cl = targets_and_closest()
    path = tmp_path / "late.mcap"
    write_motion(path, traj, fourbar=FB, targets=tg, closest=cl, dynamics=dyn)
    with open(path, "rb") as fh:
        times = [m.log_time for _s, _c, m in make_reader(fh).iter_messages(log_time_order=False)]
    assert times == sorted(times) and times[0] == 0
