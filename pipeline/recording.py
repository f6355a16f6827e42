"""The simulated motion as an MCAP log that Foxglove and standard MCAP tools read (SPEC §8).

One context manager, :class:`Recorder`, owns the file and always finishes it (summary, indexes,
footer), also when the code inside the ``with`` block raises; it closes the open chunk every
``flush_every`` steps, so a hard kill loses at most that many steps. :func:`write_motion` writes a
whole :class:`~pipeline.trajectory.Trajectory` through it.

File layout (JSON messages, ``jsonschema`` schemas, zstd chunks, summary and all indexes):

========================  =========================  ==================================================
topic                     schema                     content
========================  =========================  ==================================================
``/tf``                   ``foxglove.FrameTransforms``  per step: ``world → crank, coupler, follower``
``/fourbar/state``        ``fourbar.State``          per step: crank angle, joint angles, coupler pose,
                                                     loop gap (chartable in the plot panel)
``/fourbar/scene``        ``foxglove.SceneUpdate``   once: the links as frame-locked lines
``/fourbar/targets``      ``foxglove.PosesInFrame``  once: the target poses (world)
``/fourbar/closest``      ``foxglove.PosesInFrame``  once: the closest poses of the four-bar's motion
``/fourbar/dynamics``     ``fourbar.Dynamics``       only with dynamics, per step of the dynamics sweep
                                                     (its own simulation, time from 0): crank angle and
                                                     speed, torque, power, pin forces (SI units)
========================  =========================  ==================================================

Metadata records (string values; numbers as ``repr``, structures as JSON): ``fourbar.linkage``,
``fourbar.trajectory``, ``fourbar.targets`` (poses, closest poses, reached flags and the tolerance each
was judged with, metric), ``fourbar.run``
(the run's parameters), ``fourbar.results`` and ``fourbar.recording`` (complete or not, steps written).
The MJCF is the attachment ``fourbar.xml``.

Body frames (an assumption shared with :mod:`pipeline.simulate`, which records ``body_pos`` and
``body_quat``): the ``crank`` frame has its origin at A0 and its x axis along A0→A (the crank pin is at
``(ρ1, 0)``); the ``coupler`` frame is the task's coupler frame (its origin is the pose reference point;
the pins are at ``a`` and ``b``); the ``follower`` frame has its origin at B0 and its x axis along B0→B
(the pin is at ``(ρ2, 0)``). The linkage lies in the world x–y plane (Foxglove is z-up: seen from above).

Times. Step ``k`` is the integer ``n_k = round(time[k] / timestep)``; its log time, publish time and
``timestamp`` field are all ``n_k · dt_ns`` with ``dt_ns = round(timestep · 1e9)``: integer
nanoseconds of simulation time, never a float. The once-only messages carry the first step's time.
The dynamics steps keep their own clock (step ``k`` at ``k · dt_ns`` of the dynamics sweep) and are
merged with the motion's steps by log time: the file is in log-time order, as streaming readers and
``mcap doctor`` expect. Files are byte-for-byte deterministic (no wall clock anywhere).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from functools import cache
from itertools import islice
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np
from mcap.writer import CompressionType, Writer
from numpy.typing import ArrayLike

from . import __version__
from .errors import InputError
from .fourbar import FourBar, configuration, grashof
from .report import dumps as strict_dumps
from .se2 import Array
from .trajectory import BODIES, JOINTS, PINS, Trajectory

#: Schema files shipped in ``pipeline/schemas/`` (official Foxglove ones, plus ours).
SCHEMA_DIR = Path(__file__).with_name("schemas")

TOPIC_TF = "/tf"
TOPIC_STATE = "/fourbar/state"
TOPIC_SCENE = "/fourbar/scene"
TOPIC_TARGETS = "/fourbar/targets"
TOPIC_CLOSEST = "/fourbar/closest"

#: Schema name of each topic.
TOPIC_SCHEMAS = {
    TOPIC_TF: "foxglove.FrameTransforms",
    TOPIC_STATE: "fourbar.State",
    TOPIC_SCENE: "foxglove.SceneUpdate",
    TOPIC_TARGETS: "foxglove.PosesInFrame",
    TOPIC_CLOSEST: "foxglove.PosesInFrame",
}

#: Channels registered only when they are written (a file without dynamics has no such channel).
TOPIC_DYNAMICS = "/fourbar/dynamics"
OPTIONAL_TOPIC_SCHEMAS = {TOPIC_DYNAMICS: "fourbar.Dynamics"}
#: Units of the dynamics channel's fields (its channel metadata).
DYNAMICS_UNITS = {"time": "s", "crank_angle": "rad", "crank_speed": "rad/s", "torque": "N·m",
                  "power": "W", "pins": "N"}

WORLD_FRAME = "world"
LIBRARY = f"fourbar {__version__}"
MJCF_ATTACHMENT = "fourbar.xml"

#: Chunk size in bytes (uncompressed). Small chunks compress as well as large ones here and bound the
#: loss to a damaged chunk (``notes/mcap.md``: 64 KiB–4 MiB changed the file size by under 10%).
CHUNK_SIZE = 128 * 1024
#: Steps between checkpoints (the open chunk is closed and the file flushed).
FLUSH_EVERY = 1000
#: Relative tolerance for the timestep being a whole number of nanoseconds.
TIMESTEP_NS_TOL = 1e-6

#: Line thickness and pin-sphere diameter as fractions of the four-bar's largest link.
LINE_THICKNESS = 0.02
PIN_SIZE = 0.05
#: Colours (r, g, b, a) of the links in the scene.
COLORS = {
    "ground": (0.45, 0.45, 0.45, 1.0),
    "crank": (0.85, 0.33, 0.10, 1.0),
    "coupler": (0.00, 0.45, 0.74, 1.0),
    "follower": (0.47, 0.67, 0.19, 1.0),
}

def dumps(obj: Any) -> bytes:
    """Compact strict JSON bytes (:func:`pipeline.report.dumps`: a non-finite number, which Foxglove
    could not parse, is ``null``)."""
    return strict_dumps(obj, compact=True).encode()


def step_payloads(step: int, ns: int, time: float, crank_angle: float, joint_angles: Sequence[float],
                  coupler_pose: Sequence[float], gap: float, body_pos: Sequence[Sequence[float]],
                  body_quat_xyzw: Sequence[Sequence[float]]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The ``/tf`` and ``/fourbar/state`` messages of one step as dicts (the reference form;
    :meth:`Recorder.log_step` writes the same bytes as :func:`dumps` of these, from templates)."""
    ts = stamp(ns)
    tfs = [{"timestamp": ts, "parent_frame_id": WORLD_FRAME, "child_frame_id": body,
            "translation": {"x": p[0], "y": p[1], "z": p[2]},
            "rotation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}}
           for body, p, q in zip(BODIES, body_pos, body_quat_xyzw, strict=True)]
    state = {"timestamp": ts, "step": int(step), "time": time, "crank_angle": crank_angle,
             "joint_angles": dict(zip(JOINTS, joint_angles, strict=True)),
             "coupler_pose": {"x": coupler_pose[0], "y": coupler_pose[1], "theta": coupler_pose[2]},
             "gap": gap}
    return {"transforms": tfs}, state


def _template(payload: dict[str, Any]) -> str:
    """A %-format template of :func:`dumps` of ``payload``: ints become ``%d``, floats ``%r`` (the
    shortest round-trip repr, exactly what :mod:`json` writes for a finite float)."""
    def walk(o: Any) -> Any:
        if isinstance(o, dict):
            return {k: walk(v) for k, v in o.items()}
        if isinstance(o, list):
            return [walk(v) for v in o]
        if isinstance(o, bool) or not isinstance(o, (int, float)):
            return o
        return "\0d" if isinstance(o, int) else "\0r"

    text = strict_dumps(walk(payload), compact=True).replace("%", "%%")
    return text.replace('"\\u0000d"', "%d").replace('"\\u0000r"', "%r")


@cache
def schema_bytes(name: str) -> bytes:
    """The JSON Schema of ``name`` (e.g. ``"foxglove.SceneUpdate"``) as shipped, in bytes."""
    return (SCHEMA_DIR / f"{name}.json").read_bytes()


def load_schema(name: str) -> dict[str, Any]:
    """The JSON Schema of ``name`` as a dict."""
    return json.loads(schema_bytes(name))


def stamp(ns: int) -> dict[str, int]:
    """A Foxglove ``time`` ``{sec, nsec}`` from integer nanoseconds."""
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def timestep_ns(timestep: float) -> int:
    """The timestep in integer nanoseconds; :class:`InputError` unless it is a positive whole number."""
    if not (isinstance(timestep, (int, float)) and math.isfinite(timestep) and timestep > 0):
        raise InputError("trajectory.timestep", f"must be a positive number of seconds, got {timestep!r}")
    ns = round(timestep * 1e9)
    if ns < 1 or abs(ns - timestep * 1e9) > TIMESTEP_NS_TOL * timestep * 1e9:
        raise InputError("trajectory.timestep", f"{timestep!r} s is not a whole number of nanoseconds")
    return ns


def step_indices(time: ArrayLike, timestep: float) -> np.ndarray:
    """Integer step numbers ``round(time / timestep)`` ``(T,)`` int64, checked strictly increasing and
    non-negative."""
    t = np.asarray(time, dtype=float)
    if not np.all(np.isfinite(t)):
        raise InputError("trajectory.time", "must be finite")
    n = np.rint(t / timestep).astype(np.int64)
    if len(n) and (n[0] < 0 or np.any(np.diff(n) <= 0)):
        raise InputError("trajectory.time", "must be non-negative and increase by at least one timestep "
                         "per recorded step")
    return n


def _quat_z(theta: ArrayLike) -> Array:
    """Rotations about z by ``theta (...)`` as Foxglove quaternions ``(..., 4)`` (x, y, z, w)."""
    t = np.asarray(theta, dtype=float)
    z = np.zeros_like(t)
    return np.stack([z, z, np.sin(0.5 * t), np.cos(0.5 * t)], axis=-1)


def foxglove_pose(x: float, y: float, theta: float) -> dict[str, Any]:
    """A ``foxglove.Pose`` of a planar pose (z = 0, rotation about z)."""
    q = _quat_z(theta).tolist()
    return {"position": {"x": float(x), "y": float(y), "z": 0.0},
            "orientation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}}


def _color(name: str) -> dict[str, float]:
    r, g, b, a = COLORS[name]
    return {"r": r, "g": g, "b": b, "a": a}


def _point(p: Sequence[float]) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "z": 0.0}


def link_entities(fb: FourBar, ns: int) -> list[dict[str, Any]]:
    """The links as ``foxglove.SceneEntity`` dicts at time ``ns``: the ground in ``world`` and each
    moving link, frame-locked, in its own body frame (module doc), every required field present."""
    size = fb.size
    origin = (0.0, 0.0)
    shapes: dict[str, tuple[str, int, list[tuple[float, float]]]] = {
        # name: (frame, line type, points); types 0 LINE_STRIP, 1 LINE_LOOP
        "ground": (WORLD_FRAME, 0, [tuple(fb.ground[0]), tuple(fb.ground[1])]),
        "crank": ("crank", 0, [origin, (fb.crank, 0.0)]),
        "coupler": ("coupler", 1, [tuple(fb.coupler[0]), tuple(fb.coupler[1]), origin]),
        "follower": ("follower", 0, [origin, (fb.follower, 0.0)]),
    }
    identity = foxglove_pose(0.0, 0.0, 0.0)
    entities = []
    for name, (frame, kind, pts) in shapes.items():
        pins = pts[:2]
        entities.append({
            "timestamp": stamp(ns),
            "frame_id": frame,
            "id": f"link/{name}",
            "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": True,
            "metadata": [{"key": "link", "value": name}],
            "arrows": [], "cubes": [], "cylinders": [], "triangles": [], "texts": [], "models": [],
            "spheres": [{"pose": foxglove_pose(p[0], p[1], 0.0),
                         "size": {"x": PIN_SIZE * size, "y": PIN_SIZE * size, "z": PIN_SIZE * size},
                         "color": _color(name)} for p in pins],
            "lines": [{
                "type": kind,
                "pose": identity,
                "thickness": LINE_THICKNESS * size,
                "scale_invariant": False,
                "points": [_point(p) for p in pts],
                "color": _color(name),
                "colors": [],
                "indices": [],
            }],
        })
    return entities


def _as_poses(poses: Any, field: str) -> Array:
    """Poses ``(n, 3)`` from an array or an object with a ``pose`` attribute (ClosestPoses)."""
    arr = np.asarray(getattr(poses, "pose", poses), dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(field, f"must be poses of shape (n, 3), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(field, "must be finite (no NaN or infinity)")
    return arr


def metadata_value(v: Any) -> str:
    """A metadata value as a string: strings unchanged, floats as their exact ``repr``, everything
    else as JSON (numpy arrays as lists)."""
    if isinstance(v, str):
        return v
    if isinstance(v, np.ndarray):
        v = v.tolist()
    elif isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float):
        return repr(v)
    return strict_dumps(v, compact=True)


@dataclass(frozen=True)
class RecordingSummary:
    """What :func:`write_motion` wrote: steps written of those given, why it stopped early (or ``""``),
    file size in bytes."""

    path: Path
    steps: int
    steps_given: int
    stopped: str
    bytes: int

    @property
    def complete(self) -> bool:
        return self.steps == self.steps_given and not self.stopped


_TF_TEMPLATE, _STATE_TEMPLATE = (_template(p) for p in step_payloads(
    0, 0, 0.0, 0.0, [0.0] * 3, [0.0] * 3, 0.0, [[0.0] * 3] * 3, [[0.0] * 4] * 3))


class Recorder:
    """Context manager writing one MCAP file; ``__exit__`` always finishes and closes it.

    >>> with Recorder(path) as rec:                       # doctest: +SKIP
    ...     rec.log_scene(fb, t0); rec.log_poses(TOPIC_TARGETS, targets, t0)
    ...     for k in range(T): rec.log_step(...)
    ...     rec.add_metadata("fourbar.run", {...}); rec.add_attachment("fourbar.xml", "application/xml", xml)

    On exit a ``fourbar.recording`` metadata record says whether the block completed, how many steps
    were logged, and the exception if one ended it (the exception still propagates).
    """

    def __init__(self, path: str | Path, *, chunk_size: int = CHUNK_SIZE, flush_every: int = FLUSH_EVERY,
                 compression: CompressionType = CompressionType.ZSTD, library: str = LIBRARY) -> None:
        if flush_every < 1:
            raise InputError("flush_every", "must be a positive number of steps")
        self.path = Path(path)
        self.chunk_size = chunk_size
        self.flush_every = flush_every
        self.compression = compression
        self.library = library
        self.steps = 0
        self.stopped = ""
        self._fh: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}

    # --- lifetime --------------------------------------------------------------------------------
    def __enter__(self) -> Recorder:
        self._fh = open(self.path, "wb")  # noqa: SIM115 (closed in __exit__)
        try:
            self._writer = Writer(self._fh, chunk_size=self.chunk_size, compression=self.compression,
                                  enable_crcs=True, enable_data_crcs=True)
            self._writer.start(profile="", library=self.library)
            for topic, schema in TOPIC_SCHEMAS.items():
                self._register(topic, schema)
        except BaseException:
            self._fh.close()
            raise
        return self

    def _register(self, topic: str, schema: str, metadata: dict[str, str] | None = None) -> None:
        """The channel of ``topic`` (JSON messages of ``schema``, registered once for all its topics)."""
        if schema not in self._schemas:
            self._schemas[schema] = self.writer.register_schema(schema, "jsonschema", schema_bytes(schema))
        self._channels[topic] = self.writer.register_channel(topic, "json", self._schemas[schema],
                                                             metadata=metadata or {})

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        w, fh = self._writer, self._fh
        if fh is None:
            return
        try:
            if w is not None:
                if exc is not None and not self.stopped:
                    self.stopped = f"{type(exc).__name__}: {exc}"
                w.add_metadata("fourbar.recording", {
                    "complete": "false" if self.stopped else "true",
                    "steps": str(self.steps),
                    "stopped": self.stopped,
                })
                w.finish()
        finally:
            fh.close()
            self._fh = self._writer = None

    @property
    def writer(self) -> Writer:
        if self._writer is None:
            raise RuntimeError("Recorder is not open: use it as a context manager")
        return self._writer

    # --- messages --------------------------------------------------------------------------------
    def _log(self, topic: str, ns: int, payload: dict[str, Any], sequence: int = 0) -> None:
        self.writer.add_message(self._channels[topic], log_time=ns, data=dumps(payload), publish_time=ns,
                                sequence=sequence)

    def log_scene(self, fb: FourBar, ns: int) -> None:
        """The link geometry (``foxglove.SceneUpdate``) at time ``ns``."""
        self._log(TOPIC_SCENE, ns, {"deletions": [], "entities": link_entities(fb, ns)})

    def log_poses(self, topic: str, poses: ArrayLike, ns: int) -> None:
        """Planar poses ``(n, 3)`` in ``world`` as one ``foxglove.PosesInFrame`` at time ``ns``."""
        p = np.asarray(poses, dtype=float).reshape(-1, 3)
        self._log(topic, ns, {"timestamp": stamp(ns), "frame_id": WORLD_FRAME,
                              "poses": [foxglove_pose(*row) for row in p.tolist()]})

    def log_step(self, step: int, ns: int, time: float, crank_angle: float, joint_angles: Sequence[float],
                 coupler_pose: Sequence[float], gap: float, body_pos: Sequence[Sequence[float]],
                 body_quat_xyzw: Sequence[Sequence[float]]) -> None:
        """One step: the body frames on ``/tf`` and the state on ``/fourbar/state``, both at ``ns``.

        ``joint_angles (3,)`` in :data:`~pipeline.trajectory.JOINTS` order, ``coupler_pose (3,)``,
        ``body_pos (3, 3)`` and ``body_quat_xyzw (3, 4)`` (Foxglove order x, y, z, w) in
        :data:`~pipeline.trajectory.BODIES` order. Plain Python floats are fastest.
        """
        seq = (step + 1) & 0xFFFFFFFF  # uint32, non-zero and increasing per channel
        sec, nsec = divmod(int(ns), 1_000_000_000)
        tf_vals = [float(v) for p, q in zip(body_pos, body_quat_xyzw, strict=True) for v in (*p, *q)]
        st_vals = [float(time), float(crank_angle), *map(float, joint_angles), *map(float, coupler_pose),
                   float(gap)]
        if len(tf_vals) != 3 * 7 or len(st_vals) != 9:
            raise InputError("log_step", "needs 3 body positions (x, y, z), 3 quaternions (x, y, z, w), "
                             "3 joint angles and a pose (x, y, θ)")
        if not all(map(math.isfinite, tf_vals)) or not all(map(math.isfinite, st_vals)):
            raise InputError("log_step", f"step {step} has a non-finite value (JSON has no NaN)")
        w = self.writer
        w.add_message(self._channels[TOPIC_TF], log_time=ns, publish_time=ns, sequence=seq,
                      data=(_TF_TEMPLATE % (sec, nsec, *tf_vals[0:7], sec, nsec, *tf_vals[7:14], sec, nsec,
                                            *tf_vals[14:21])).encode())
        w.add_message(self._channels[TOPIC_STATE], log_time=ns, publish_time=ns, sequence=seq,
                      data=(_STATE_TEMPLATE % (sec, nsec, int(step), *st_vals)).encode())
        self.steps += 1
        if self.steps % self.flush_every == 0:
            self.writer.flush()

    def log_dynamics(self, step: int, ns: int, time: float, crank_angle: float, crank_speed: float,
                     torque: float, power: float, pin_forces: Sequence[Sequence[float]]) -> None:
        """One step of the dynamics sweep on ``/fourbar/dynamics`` at ``ns`` (registered on first use,
        with :data:`DYNAMICS_UNITS` as channel metadata): ``pin_forces (4, 2)`` N for the pins A0, A, B,
        B0. A non-finite value is written as ``null`` (:func:`dumps`); :func:`_dynamics_rows` ends the
        log before the first step that has one."""
        topic = TOPIC_DYNAMICS
        if topic not in self._channels:
            self._register(topic, OPTIONAL_TOPIC_SCHEMAS[topic], metadata=dict(DYNAMICS_UNITS))
        pins = {}
        for name, f in zip(PINS, pin_forces, strict=True):
            x, y = float(f[0]), float(f[1])
            pins[name] = {"x": x, "y": y, "norm": math.hypot(x, y)}
        payload = {"timestamp": stamp(ns), "step": int(step), "time": float(time),
                   "crank_angle": float(crank_angle), "crank_speed": float(crank_speed),
                   "torque": float(torque), "power": float(power), "pins": pins}
        self.writer.add_message(self._channels[topic], log_time=ns, publish_time=ns,
                                sequence=(step + 1) & 0xFFFFFFFF, data=dumps(payload))

    def checkpoint(self) -> None:
        """Close the open chunk and flush the file (what is written survives a crash)."""
        self.writer.flush()

    # --- records outside the chunks --------------------------------------------------------------
    def add_metadata(self, name: str, values: Mapping[str, Any]) -> None:
        """A metadata record; values are stringified by :func:`metadata_value`."""
        self.writer.add_metadata(name, {str(k): metadata_value(v) for k, v in values.items()})

    def add_attachment(self, name: str, media_type: str, data: bytes | str, ns: int = 0) -> None:
        """An attachment (create and log time ``ns``, default 0: deterministic)."""
        raw = data.encode() if isinstance(data, str) else bytes(data)
        self.writer.add_attachment(create_time=ns, log_time=ns, name=name, media_type=media_type, data=raw)


def _finite_prefix(traj: Trajectory) -> tuple[int, str]:
    """Number of leading steps whose logged values are all finite, and what stopped there (or "")."""
    arrays = {
        "crank_angle": traj.crank_angle, "joint_angles": traj.joint_angles,
        "coupler_pose": traj.coupler_pose, "gap": traj.gap, "body_pos": traj.body_pos,
        "body_quat": traj.body_quat, "time": traj.time,
    }
    k, names = _finite_steps(arrays, traj.steps)
    if k == traj.steps:
        return k, ""
    return k, f"non-finite {', '.join(names)} at step index {k}: the log ends before it"


def _finite_steps(arrays: Mapping[str, Any], steps: int) -> tuple[int, list[str]]:
    """Number of leading steps (the first axis of every array) whose values are all finite, and the
    names of the arrays with a non-finite value at the first step that has one."""
    if steps == 0:
        return 0, []
    bad = np.zeros(steps, dtype=bool)
    first_field = {}
    for name, a in arrays.items():
        a = np.asarray(a, dtype=float).reshape(steps, -1)
        nf = ~np.all(np.isfinite(a), axis=1)
        if nf.any():
            first_field[name] = int(np.argmax(nf))
        bad |= nf
    if not bad.any():
        return steps, []
    k = int(np.argmax(bad))
    return k, [n for n, i in first_field.items() if i == k]


def _check_shapes(traj: Trajectory) -> None:
    T = traj.steps
    want = {"crank_angle": (T,), "joint_angles": (T, 3), "coupler_pose": (T, 3), "gap": (T,),
            "body_pos": (T, 3, 3), "body_quat": (T, 3, 4)}
    for name, shape in want.items():
        got = np.shape(getattr(traj, name))
        if got != shape:
            raise InputError(f"trajectory.{name}", f"must have shape {shape} for {T} steps, got {got}")


def write_motion(
    path: str | Path,
    trajectory: Trajectory,
    *,
    fourbar: FourBar,
    targets: ArrayLike,
    closest: Any,
    mjcf: str | bytes | None = None,
    metadata: Mapping[str, Any] | None = None,
    results: Mapping[str, Any] | None = None,
    reached: Iterable[bool] | None = None,
    tolerance: ArrayLike | None = None,
    metric: Any = None,
    chunk_size: int = CHUNK_SIZE,
    flush_every: int = FLUSH_EVERY,
    dynamics: Any = None,
) -> RecordingSummary:
    """Write a simulated motion to the MCAP file ``path`` (layout in the module doc).

    ``targets (n, 3)`` target poses; ``closest`` the closest poses ``(n, 3)`` or a
    :class:`~pipeline.closest.ClosestPoses` (its crank angles, signs, circuits and distances are recorded
    too); ``reached (n,)`` per-target flags from the verifier, if any, and ``tolerance (n,)`` the metric
    distance within which each was judged reached (recorded as ``reach_tolerance``, a non-finite one or
    ``None`` as ``null``, so that ``fourbar inspect`` can say whether the logged motion shows the verdict
    with the run's own measure; it needs ``metric``, the tolerance's units); ``metric`` a
    :class:`~pipeline.metric.Metric` (its ``G`` is recorded, so ``fourbar inspect`` measures the nearest
    logged pose in it); ``metadata`` the run's parameters (record ``fourbar.run``); ``results`` its
    results (``fourbar.results``); ``mjcf`` the model (attachment ``fourbar.xml``); ``dynamics`` a
    :class:`pipeline.dynamics.DynamicsResult` (``time``, ``crank_angle``, ``crank_speed``, ``torque``,
    ``power``, ``pin_forces (T, 4, 2)``, ``timestep``, ``to_json()``): its steps go to
    ``/fourbar/dynamics`` (up to the first non-finite one) and its summary to the metadata record
    ``fourbar.dynamics``.

    Steps are logged up to the first one with a non-finite value (JSON has no NaN); the summary's
    ``stopped`` says so. The file is finished in every case.
    """
    # every argument checked before the file is opened: an error raised inside the block would leave a
    # finished file of a motion that was never written
    _check_shapes(trajectory)
    dt_ns = timestep_ns(trajectory.timestep)
    steps = step_indices(trajectory.time, trajectory.timestep)
    if len(steps) and int(steps[-1]) * dt_ns >= 2**63:  # MCAP times are uint64 nanoseconds
        raise InputError("trajectory.timestep", f"{trajectory.timestep!r} s puts the last step beyond the "
                         "2^63 ns (292 years) of a log time")
    if not isinstance(fourbar, FourBar):
        raise InputError("fourbar", f"must be a FourBar, not {type(fourbar).__name__}")
    if metric is not None and np.shape(getattr(metric, "G", metric)) != (3, 3):
        raise InputError("metric", "must be a Metric (or its 3×3 matrix G)")
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise InputError("chunk_size", f"must be a positive number of bytes, not {chunk_size!r}")
    tgt = _as_poses(targets, "targets")
    cls = _as_poses(closest, "closest")
    if len(cls) != len(tgt):
        raise InputError("closest", f"needs one pose per target ({len(tgt)}), got {len(cls)}")
    reached_list = None
    if reached is not None:
        try:
            reached_list = [bool(r) for r in reached]
        except TypeError:
            raise InputError("reached", f"must be one flag per target, not {reached!r}"[:160]) from None
        if len(reached_list) != len(tgt):
            raise InputError("reached", f"needs one flag per target ({len(tgt)}), got {len(reached_list)}")
    tol_list = None
    if tolerance is not None:
        try:
            tol_arr = np.asarray(tolerance, dtype=float)  # (None: NaN)
        except (TypeError, ValueError, OverflowError):
            raise InputError("tolerance", f"must be one number per target, not {tolerance!r}"[:160]) from None
        if tol_arr.shape != (len(tgt),) or np.any(tol_arr < 0):
            raise InputError("tolerance", f"needs one distance ≥ 0 per target ({len(tgt)})")
        if metric is None:
            raise InputError("tolerance", "is a distance in the metric: give the metric too")
        tol_list = [v if math.isfinite(v) else None for v in tol_arr.tolist()]
    n_ok, stopped = _finite_prefix(trajectory)
    ns = steps * dt_ns
    t0 = int(ns[0]) if len(ns) else 0

    # Plain Python values once (tolist is exact and far faster than per-element float()).
    body_quat_xyzw = np.asarray(trajectory.body_quat, dtype=float)[:, :, [1, 2, 3, 0]]
    cols = (steps.tolist(), ns.tolist(), np.asarray(trajectory.time, dtype=float).tolist(),
            np.asarray(trajectory.crank_angle, dtype=float).tolist(),
            np.asarray(trajectory.joint_angles, dtype=float).tolist(),
            np.asarray(trajectory.coupler_pose, dtype=float).tolist(),
            np.asarray(trajectory.gap, dtype=float).tolist(),
            np.asarray(trajectory.body_pos, dtype=float).tolist(), body_quat_xyzw.tolist())

    with Recorder(path, chunk_size=chunk_size, flush_every=flush_every) as rec:
        rec.add_metadata("fourbar.linkage", {
            "fourbar": fourbar.to_json(), "params": fourbar.params, "lengths": fourbar.lengths,
            "grashof": str(grashof(fourbar)), "bodies": list(BODIES), "joints": list(JOINTS),
            "frames": "crank: origin A0, x along A0->A; coupler: the task's coupler frame; "
                      "follower: origin B0, x along B0->B",
        })
        target_rec: dict[str, Any] = {"poses": tgt, "closest": cls, "count": len(tgt),
                                      "angle_unit": "rad"}
        for attr in ("crank_angle", "sigma", "circuit", "distance"):
            if hasattr(closest, attr):
                vals = np.asarray(getattr(closest, attr), dtype=float)
                whole = attr in ("sigma", "circuit")  # (labels: written as integers)
                target_rec[f"closest_{attr}"] = [(int(v) if whole else v) if math.isfinite(v) else None
                                                 for v in vals.tolist()]
        if reached_list is not None:
            target_rec["reached"] = reached_list
        if tol_list is not None:
            target_rec["reach_tolerance"] = tol_list
        if metric is not None:
            target_rec["metric_G"] = np.asarray(getattr(metric, "G", metric), dtype=float)
        rec.add_metadata("fourbar.targets", target_rec)
        rec.add_metadata("fourbar.trajectory", {
            "steps": trajectory.steps, "timestep": float(trajectory.timestep), "timestep_ns": dt_ns,
            "max_gap": trajectory.max_gap if n_ok == trajectory.steps else "nan",
            "warnings": dict(trajectory.warnings), "info": dict(trajectory.info),
        })
        if metadata:
            rec.add_metadata("fourbar.run", metadata)
        if results:
            rec.add_metadata("fourbar.results", results)
        if mjcf is not None:
            rec.add_attachment(MJCF_ATTACHMENT, "application/xml", mjcf)
        # the dynamics sweep's steps (their own clock from 0) merged with the motion's by log time, so
        # that the file is in log-time order for streaming readers (a message at the same time as a
        # step follows it); the once-only messages come first, at the earlier of the two clocks' starts
        pending = _dynamics_rows(rec, dynamics) if dynamics is not None else []
        t_once = min(t0, pending[0][1]) if pending else t0
        rec.log_scene(fourbar, t_once)
        rec.log_poses(TOPIC_TARGETS, tgt, t_once)
        rec.log_poses(TOPIC_CLOSEST, cls, t_once)
        rec.checkpoint()  # schemas, channels and the once-only messages in their own first chunk
        log_step, log_dynamics, j = rec.log_step, rec.log_dynamics, 0
        for k, (step, t_ns, time, phi, q, pose, gap, pos, quat) in enumerate(zip(*cols, strict=True)):
            if k >= n_ok:
                break
            while j < len(pending) and pending[j][1] < t_ns:
                log_dynamics(*pending[j])
                j += 1
            log_step(step, t_ns, time, phi, q, pose, gap, pos, quat)
        for row in pending[j:]:
            log_dynamics(*row)
        rec.stopped = stopped
    return RecordingSummary(path=Path(path), steps=rec.steps, steps_given=trajectory.steps, stopped=stopped,
                            bytes=Path(path).stat().st_size)


def _dynamics_rows(rec: Recorder, dyn: Any) -> list[tuple[Any, ...]]:
    """The dynamics sweep's summary as the metadata record ``fourbar.dynamics``, and its steps as the
    arguments of :meth:`Recorder.log_dynamics` (its own clock: step k at ``k · dt_ns``), up to the first
    non-finite one."""
    dt_ns = timestep_ns(float(dyn.timestep))
    cols = [np.asarray(getattr(dyn, k), dtype=float) for k in ("time", "crank_angle", "crank_speed",
                                                                "torque", "power")]
    forces = np.asarray(dyn.pin_forces, dtype=float)
    n, _ = _finite_steps({"columns": np.column_stack(cols), "pin_forces": forces}, len(forces))
    rec.add_metadata("fourbar.dynamics", {"summary": dyn.to_json(), "steps": n,
                                          "timestep_ns": dt_ns, "units": DYNAMICS_UNITS})
    rows = zip(*(c.tolist() for c in cols), forces.tolist(), strict=True)
    return [(k, k * dt_ns, *row) for k, row in enumerate(islice(rows, n))]


def analytic_trajectory(fb: FourBar, crank_angles: ArrayLike, sigma: float = 1.0, timestep: float = 1e-3,
                        first_step: int = 0) -> Trajectory:
    """The exact (kinematic) motion at crank angles ``(T,)`` on assembly sign ``sigma`` as a
    :class:`Trajectory` in the body-frame and joint conventions of :mod:`pipeline.mjcf` (coupler joint
    = θ − φ, wrapped; follower joint = ψ, the angle of B0→B): step ``k`` at time
    ``(first_step + k) · timestep``, ``gap`` the closure residual ``| |B − B0| − ρ2 |`` of the analytic
    solution (rounding level). A test and benchmark input; MuJoCo's comes from :mod:`pipeline.simulate`.
    Raises :class:`InputError` where the four-bar does not assemble."""
    phi = np.asarray(crank_angles, dtype=float).reshape(-1)
    c = configuration(fb, phi, sigma)
    if not np.all(c.valid):
        k = int(np.argmin(c.valid))
        raise InputError("crank_angles", f"the four-bar does not assemble at crank angle {phi[k]!r}")
    A0, B0 = fb.ground[0], fb.ground[1]
    B0c = B0[0] + 1j * B0[1]
    psi = np.angle(c.B - B0c)
    T = len(phi)
    zeros = np.zeros(T)
    body_pos = np.stack([
        np.stack([np.full(T, A0[0]), np.full(T, A0[1]), zeros], -1),
        np.stack([c.pose[:, 0], c.pose[:, 1], zeros], -1),
        np.stack([np.full(T, B0[0]), np.full(T, B0[1]), zeros], -1),
    ], axis=1)
    quat = _quat_z(np.stack([phi, c.pose[:, 2], psi], axis=1))[..., [3, 0, 1, 2]]  # MuJoCo w, x, y, z
    gap = np.abs(np.abs(c.B - B0c) - fb.follower)
    return Trajectory(
        time=(first_step + np.arange(T)) * timestep,
        crank_angle=phi,
        joint_angles=np.stack([phi, np.angle(np.exp(1j * (c.pose[:, 2] - phi))), psi], axis=1),
        coupler_pose=c.pose,
        gap=gap,
        body_pos=body_pos,
        body_quat=quat,
        timestep=timestep,
        info={"source": "analytic", "sigma": float(sigma)},
    )
