"""Property-based fuzzing of every input path of the ``fourbar`` command (hypothesis strategies and
the property every command must keep).

**The property.** For every generated input, the command run in this process
(:func:`pipeline.cli.main` with stdout and stderr captured, ``SystemExit`` caught) ends with exit
status 0, 1 or 2; nothing raises out of it (no traceback on stderr either); with ``--json`` its stdout
is strict JSON (``NaN``/``Infinity`` rejected, :func:`strict_loads`); and on exit 2 (bad input)
nothing was written: the case folder is exactly as before. The one exit 2 that writes is
``fourbar inspect`` on a damaged log, whose ``--recover``/``--plot`` outputs are the point of it.

**The paths** (:data:`PATHS`): task files as JSON and as TOML (every field of :data:`TASK_FIELDS`),
four-bar files and ``report.json`` given as ``--fourbar`` (:data:`FOURBAR_FIELDS`), MCAP files given
to ``fourbar inspect`` (random bytes, truncated and bit-flipped real logs, and valid files with odd
records written with the ``mcap`` library), and the options of every command of :data:`COMMANDS`
(out-of-range numbers, wrong types, missing files, an output path under a regular file).

**Extending.** A new task field is one line in :data:`TASK_FIELDS`; a new command one line in
:data:`COMMANDS` (its options and values) and, if it loads a task or a four-bar, one line in
:data:`TASK_COMMANDS` / :data:`FOURBAR_COMMANDS`. A command the parser does not know yet (a branch not
merged) is left out of the generated inputs, and listed with the reason (:func:`unavailable`).

**Speed.** Work that only follows validation is cut off by :data:`STOPS`: for ``run`` and ``batch``
the executor (so no synthesis starts in the loop), for ``bench`` the benchmarks, for ``view`` the web
browser; reaching a stop counts as an accepted input (exit 0). The CI profile
(:data:`CI_PROFILE`) keeps the fuzz tests within their time budget; ``fourbar bench fuzz`` runs
:data:`BENCH_EXAMPLES` inputs per path.

This module needs ``hypothesis`` (the ``dev`` extra); :mod:`pipeline.bench.fuzz` says so if missing.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import io
import json
import math
import os
import shutil
import tempfile
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

#: Inputs per path of ``fourbar bench fuzz`` (and of ``--quick``).
BENCH_EXAMPLES = 10_000
QUICK_EXAMPLES = 300
#: Inputs per path in the CI tests (the whole fuzz module stays within its 60 s budget).
CI_EXAMPLES = 100

#: Hypothesis profiles: CI (fixed seed, so a failure reproduces; shrinking on) and the bench
#: (random, generation only: every input counts, none is spent shrinking).
CI_PROFILE = "fourbar-fuzz-ci"
BENCH_PROFILE = "fourbar-fuzz-bench"
_COMMON = settings(deadline=None, database=None, suppress_health_check=list(HealthCheck))
settings.register_profile(CI_PROFILE, _COMMON, max_examples=CI_EXAMPLES, derandomize=True)
settings.register_profile(BENCH_PROFILE, _COMMON, max_examples=BENCH_EXAMPLES, phases=[Phase.generate])

#: Problem kinds counted by the bench (a result's ``problems`` start with one of these).
TRACEBACK = "traceback"
BAD_EXIT = "exit status"
NOT_STRICT = "non-strict JSON"
FILES_LEFT = "files left after exit 2"
PROBLEM_KINDS = (TRACEBACK, BAD_EXIT, NOT_STRICT, FILES_LEFT)


# --- the property --------------------------------------------------------------------------------
def strict_loads(text: str) -> Any:
    """``json.loads`` that rejects the non-standard tokens ``NaN``, ``Infinity``, ``-Infinity``."""
    def reject(name: str) -> Any:
        raise ValueError(f"non-strict JSON token {name}")

    return json.loads(text, parse_constant=reject)


@dataclass(frozen=True)
class Case:
    """One generated input: the files of its folder (relative name → bytes; a name ending in ``/`` is a
    folder) and the command line, run with that folder as the working directory."""

    argv: tuple[str, ...]
    files: tuple[tuple[str, bytes], ...] = ()


@dataclass
class Result:
    """What one case did: exit status, output, and every broken promise (``problems``)."""

    argv: tuple[str, ...]
    code: int | None = None
    stdout: str = ""
    stderr: str = ""
    stopped: str = ""  # the stop reached (work after validation that was cut off)
    skipped: str = ""  # why the case was not run (a command not built yet)
    problems: list[str] = field(default_factory=list)


class Reached(Exception):
    """Raised by a stop (:data:`STOPS`): validation passed and the real work would begin here."""


#: Per command, the functions replaced by a stop while fuzzing (module path, attribute).
STOPS: dict[str, tuple[tuple[str, str], ...]] = {
    "run": (("pipeline.cli.run", "executor_from_args"),),
    "batch": (("pipeline.cli.batch", "executor_from_args"),),
    "bench": (("pipeline.cli.bench", "machine"),),
    "view": (("webbrowser", "open"),),
}
#: Stops used only by the options path (the simulation and the plot have their own paths).
OPTION_STOPS: dict[str, tuple[tuple[str, str], ...]] = {
    "check": (("pipeline.cli.check", "_simulate"),),
    "inspect": (("pipeline.inspection", "plot_motion"),),
}


@contextlib.contextmanager
def _stops(targets: Sequence[tuple[str, str]]) -> Iterator[None]:
    saved = []
    try:
        for mod_name, attr in targets:
            mod = importlib.import_module(mod_name)
            saved.append((mod, attr, getattr(mod, attr)))

            def stop(*_a: Any, _where: str = f"{mod_name}.{attr}", **_k: Any) -> Any:
                raise Reached(_where)

            setattr(mod, attr, stop)
        yield
    finally:
        for mod, attr, old in reversed(saved):
            setattr(mod, attr, old)


@functools.cache
def known_commands() -> frozenset[str]:
    """The subcommands the parser of this build knows."""
    from ..cli import build_parser

    parser = build_parser()
    for action in parser._actions:  # argparse keeps subparsers among the actions
        choices = getattr(action, "choices", None)
        if isinstance(choices, dict):
            return frozenset(choices)
    return frozenset()


def missing_command(argv: Sequence[str]) -> str:
    """Why ``argv`` cannot run in this build (its command does not exist yet), or ``""``."""
    if argv and not argv[0].startswith("-") and argv[0] not in known_commands():
        return f"fourbar {argv[0]} is not in this build (an open issue's command)"
    return ""


def available(argvs: Sequence[Sequence[str]]) -> list[Sequence[str]]:
    """The command lines of ``argvs`` whose command this build has (see :func:`missing_command`)."""
    return [a for a in argvs if not missing_command(a)]


def unavailable() -> dict[str, str]:
    """Commands of :data:`COMMANDS` not in this build, with the reason they are skipped."""
    return {n: missing_command([n]) for n in COMMANDS if missing_command([n])}


def _snapshot(root: str) -> dict[str, tuple[int, int]]:
    out = {}
    for d, dirs, files in os.walk(root):
        for name in dirs + files:
            p = os.path.join(d, name)
            st_ = os.lstat(p)  # a folder counts by its existence (its time changes with its files)
            out[os.path.relpath(p, root)] = (0, 0) if os.path.isdir(p) else (st_.st_size, st_.st_mtime_ns)
    return out


def _json_mode(argv: Sequence[str]) -> bool:
    """Whether stdout must be strict JSON: ``--json`` as a flag, or ``bench --json -`` (not when
    ``--help`` or ``--version`` print their text instead)."""
    if "--json" not in argv or not argv or {"-h", "--help", "--version"} & set(argv):
        return False
    if argv[0] == "bench":
        i = list(argv).index("--json")
        return i + 1 < len(argv) and argv[i + 1] == "-"
    return True


def _written_on_purpose(argv: Sequence[str], stderr: str) -> set[str]:
    """Outputs that exit 2 may leave: ``inspect`` of a damaged log writes ``--recover``/``--plot``."""
    if not argv or argv[0] != "inspect" or "fourbar inspect: damaged file" not in stderr:
        return set()
    a = list(argv)
    return {os.path.normpath(a[i + 1]) for i, t in enumerate(a[:-1]) if t in ("--recover", "--plot")}


def run_case(case: Case, sandbox: str, extra_stops: Sequence[tuple[str, str]] = ()) -> Result:
    """Run ``case`` in a fresh folder under ``sandbox`` and check the property (module doc)."""
    from ..cli import main

    res = Result(argv=case.argv)
    res.skipped = missing_command(case.argv)
    if res.skipped:
        return res
    folder = tempfile.mkdtemp(prefix="case-", dir=sandbox)
    cwd = os.getcwd()
    try:
        for name, data in case.files:
            p = os.path.join(folder, name)
            os.makedirs(os.path.dirname(p) if not name.endswith("/") else p, exist_ok=True)
            if not name.endswith("/"):
                with open(p, "wb") as fh:
                    fh.write(data)
        before = _snapshot(folder)
        out, err = io.StringIO(), io.StringIO()
        stops = [*STOPS.get(case.argv[0] if case.argv else "", ()), *extra_stops]
        os.chdir(folder)
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), _stops(stops):
                try:
                    res.code = main(list(case.argv))
                except SystemExit as e:  # argparse: --help (0) and usage errors (2)
                    res.code = e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
                except Reached as e:
                    res.stopped, res.code = str(e), 0
                except BaseException:  # noqa: BLE001 - this is what the fuzzing looks for
                    res.problems.append(f"{TRACEBACK}: {traceback.format_exc(limit=-3)}")
        finally:
            os.chdir(cwd)
        res.stdout, res.stderr = out.getvalue(), err.getvalue()
        if "Traceback (most recent call last)" in res.stderr:
            res.problems.append(f"{TRACEBACK} on stderr: {res.stderr[-600:]}")
        if res.code is not None and res.code not in (0, 1, 2):
            res.problems.append(f"{BAD_EXIT} {res.code}")
        if _json_mode(case.argv) and not res.stopped and res.code in (0, 1, 2):
            if res.stdout.strip() or res.code in (0, 1):
                try:
                    strict_loads(res.stdout)
                except ValueError as e:
                    res.problems.append(f"{NOT_STRICT}: {e}: {res.stdout[:200]!r}")
        if res.code == 2:
            after = _snapshot(folder)
            allowed = _written_on_purpose(case.argv, res.stderr)
            new = sorted(p for p in after if before.get(p) != after[p] and os.path.normpath(p) not in allowed)
            if new:
                res.problems.append(f"{FILES_LEFT}: {new[:5]}")
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return res


# --- values ----------------------------------------------------------------------------------------
#: Numbers at the edges: zero, signed zero, the magnitude limit and past it, tiny and huge floats.
EDGE_NUMBERS = (0, -0.0, 1, -1, 1e-300, 5e-324, 1e9, 1e9 + 1, -1e9 - 1, 1e15, 1e308, 2**53 + 1, 10**400)
numbers = st.one_of(
    st.floats(-100.0, 100.0),
    st.integers(-20, 20),
    st.sampled_from(EDGE_NUMBERS),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(),
)
#: Any JSON-like value (including NaN and infinity, written as tokens JSON does not allow).
junk = st.recursive(
    st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=12)),
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner,
                                                                        max_size=4)),
    max_leaves=12,
)


def maybe_junk(plausible: st.SearchStrategy[Any]) -> st.SearchStrategy[Any]:
    """Mostly ``plausible``, now and then any JSON-like value."""
    return st.one_of(plausible, plausible, plausible, junk)


def rows(width: int, max_rows: int = 12) -> st.SearchStrategy[Any]:
    """Lists of ``[number × width]`` rows, now and then a row of the wrong width or type."""
    row = st.one_of(st.lists(numbers, min_size=width, max_size=width),
                    st.lists(st.floats(-50, 50), min_size=width, max_size=width),
                    st.lists(numbers, max_size=width + 2), junk)
    return st.lists(row, max_size=max_rows)


point_pair = maybe_junk(st.lists(st.lists(numbers, min_size=2, max_size=2), min_size=2, max_size=2))
length = maybe_junk(st.one_of(st.floats(1e-3, 50.0), numbers))

#: The fields of a four-bar file (SPEC §1): one line per field.
FOURBAR_FIELDS: dict[str, st.SearchStrategy[Any]] = {
    "ground": point_pair,
    "coupler": point_pair,
    "crank": length,
    "follower": length,
}


@st.composite
def geometric_fourbar(draw: Any) -> dict[str, Any]:
    """A well-formed four-bar at any scale that may or may not assemble (lengths over many decades)."""
    scale = draw(st.sampled_from([1e-6, 1e-3, 1.0, 1.0, 1.0, 1e3, 1e6]))
    c = lambda: draw(st.floats(-5.0, 5.0)) * scale  # noqa: E731
    r = lambda: draw(st.floats(1e-3, 8.0)) * scale  # noqa: E731
    return {"ground": [[c(), c()], [c(), c()]], "coupler": [[c(), c()], [c(), c()]], "crank": r(),
            "follower": r()}


fourbar_docs = st.one_of(
    geometric_fourbar(),
    geometric_fourbar(),
    st.fixed_dictionaries({}, optional=FOURBAR_FIELDS),
    junk,
)

penalty_groups = st.dictionaries(
    st.sampled_from(["folding", "transmission", "branch", "crank", "lengths", "enabled", "gain", "typo"]),
    st.one_of(st.booleans(), st.dictionaries(
        st.sampled_from(["delta", "offset", "min_deg", "offset_deg", "weight", "gain", "min", "max",
                         "enabled", "typo"]),
        st.one_of(numbers, st.lists(numbers, max_size=4), st.booleans(), junk), max_size=4), junk),
    max_size=4,
)

#: The fields of a task file: one line per field (``driver`` and ``dynamics`` are the new fields
#: of issues 11 and 15; until they are merged they are rejected as unknown fields, with exit 2).
TASK_FIELDS: dict[str, st.SearchStrategy[Any]] = {
    "name": maybe_junk(st.text(max_size=40)),
    "source": junk,
    "units": maybe_junk(st.sampled_from(["mm", "m", "", "in"])),
    "angle_unit": maybe_junk(st.sampled_from(["deg", "rad", "grad", "DEG"])),
    "ordered": maybe_junk(st.booleans()),
    "poses": st.one_of(st.lists(st.lists(st.floats(-50.0, 50.0), min_size=3, max_size=3), min_size=3,
                                max_size=12), rows(3), junk),
    "feature_points": st.one_of(st.lists(st.lists(st.floats(-5.0, 5.0), min_size=2, max_size=2), min_size=3,
                                         max_size=6), rows(2, 6), junk),
    "feature_weights": maybe_junk(st.lists(numbers, max_size=6)),
    "published_solution": fourbar_docs,
    "penalties": maybe_junk(penalty_groups),
    "notes": junk,
    "feature_points_default": maybe_junk(st.booleans()),
    "driver": maybe_junk(st.sampled_from(["A0", "B0", "either", "C0"])),
    "dynamics": maybe_junk(st.dictionaries(
        st.sampled_from(["mass", "inertia", "speed", "torque", "gravity", "damping", "typo"]),
        st.one_of(numbers, st.lists(numbers, max_size=3), junk), max_size=4)),
}

#: A valid task to start from (the poses of a crank-rocker's coupler, well spread).
BASE_TASK: dict[str, Any] = {
    "name": "fuzz",
    "poses": [[1.2, 2.9, 0.28], [0.2, 2.7, 0.1], [-0.4, 1.9, -0.1], [0.3, 0.9, 0.05], [1.8, 1.4, 0.3]],
}


@st.composite
def task_docs(draw: Any) -> dict[str, Any]:
    """A task document: the base task with some fields replaced, dropped, or a typo added."""
    doc = dict(BASE_TASK)
    for key in draw(st.lists(st.sampled_from(sorted(TASK_FIELDS)), max_size=4, unique=True)):
        doc[key] = draw(TASK_FIELDS[key])
    if draw(st.integers(0, 9)) == 0:
        doc.pop("poses", None)
    if draw(st.integers(0, 9)) == 0:
        doc[draw(st.text(max_size=8))] = draw(junk)
    return doc


def toml_text(value: Any) -> str:
    """``value`` (a JSON-like document) as TOML (inline tables and arrays; ``None`` is left out, as
    TOML has no null). The fuzzing's own writer: the standard library only reads TOML."""
    def q(text: str) -> str:  # a TOML basic string: JSON's escapes, and DEL escaped too
        return json.dumps(text, ensure_ascii=False).replace("\x7f", "\\u007f")

    def v(x: Any) -> str:
        if isinstance(x, bool):
            return "true" if x else "false"
        if isinstance(x, int):
            return str(x)
        if isinstance(x, float):
            return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf") if math.isinf(x) else repr(x)
        if isinstance(x, str):
            return q(x)
        if isinstance(x, list):
            return "[" + ", ".join(v(y) for y in x if y is not None) + "]"
        if isinstance(x, dict):
            return "{" + ", ".join(f"{q(str(k))} = {v(y)}"
                                   for k, y in x.items() if y is not None) + "}"
        return json.dumps(str(x))

    if not isinstance(value, dict):
        return f"value = {v(value)}\n" if value is not None else ""
    return "".join(f"{q(str(k))} = {v(y)}\n"
                   for k, y in value.items() if y is not None)


def json_bytes(doc: Any) -> bytes:
    """``doc`` as JSON, NaN and infinity written as the tokens a strict reader must reject."""
    try:
        return json.dumps(doc, allow_nan=True, ensure_ascii=False).encode("utf-8", "surrogatepass")
    except (ValueError, OverflowError):
        return b"{"


# --- MCAP files ----------------------------------------------------------------------------------------
MCAP_MAGIC = b"\x89MCAP0\r\n"
TOPICS = ("/tf", "/fourbar/state", "/fourbar/scene", "/fourbar/targets", "/fourbar/closest")
METADATA_NAMES = ("fourbar.targets", "fourbar.linkage", "fourbar.trajectory", "fourbar.recording",
                  "fourbar.run", "fourbar.results")
METADATA_KEYS = ("poses", "closest", "reached", "metric_G", "count", "closest_distance", "steps", "max_gap",
                 "complete", "fourbar", "timestep")


@functools.cache
def real_log() -> bytes:
    """A real ``motion.mcap`` (an analytic motion of a crank-rocker, written by
    :func:`pipeline.recording.write_motion`), small chunks so that truncations cut between them."""
    import numpy as np

    from ..fourbar import FourBar
    from ..metric import Metric
    from ..recording import analytic_trajectory, write_motion

    fb = FourBar.from_json({"ground": [[0.0, 0.0], [4.0, 0.5]], "coupler": [[-0.5, 0.3], [2.5, 1.0]],
                            "crank": 1.0, "follower": 3.5})
    traj = analytic_trajectory(fb, np.linspace(-1.0, 5.0, 120), timestep=2e-3, first_step=1)
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "real.mcap")
        write_motion(p, traj, fourbar=fb, targets=traj.coupler_pose[[5, 60, 110]],
                     closest=traj.coupler_pose[[5, 60, 110]], mjcf="<mujoco/>", reached=[True, False, True],
                     metric=Metric.from_points([[0, 0], [1, 0], [0, 1]]), chunk_size=2048)
        with open(p, "rb") as fh:
            return fh.read()


@st.composite
def damaged_logs(draw: Any) -> bytes:
    """The real log truncated, with bytes flipped or spliced."""
    data = bytearray(real_log())
    cut = draw(st.integers(0, len(data)))
    if draw(st.booleans()):
        data = data[:cut]
    for _ in range(draw(st.integers(0, 4))):
        if data:
            i = draw(st.integers(0, len(data) - 1))
            data[i] = draw(st.integers(0, 255))
    if draw(st.integers(0, 4)) == 0:
        data[cut:cut] = draw(st.binary(max_size=64))
    return bytes(data)


def _state_message(draw: Any) -> bytes:
    t = lambda: draw(st.one_of(st.floats(-10, 10), numbers, junk))  # noqa: E731
    d: dict[str, Any] = {"timestamp": {"sec": draw(st.integers(0, 5)), "nsec": 0}, "step": draw(numbers),
                         "time": t(), "crank_angle": t(), "joint_angles": {"crank": t(), "coupler": t(),
                                                                          "follower": t()},
                         "coupler_pose": {"x": t(), "y": t(), "theta": t()}, "gap": t()}
    for k in draw(st.lists(st.sampled_from(sorted(d)), max_size=2)):
        d.pop(k, None)
    return json_bytes(d)


def _poses_message(draw: Any) -> bytes:
    p = lambda: draw(st.one_of(st.floats(-10, 10), junk))  # noqa: E731
    poses = [{"position": {"x": p(), "y": p(), "z": 0.0}, "orientation": {"x": 0, "y": 0, "z": p(),
                                                                          "w": p()}}
             for _ in range(draw(st.integers(0, 4)))]
    return json_bytes(draw(st.sampled_from([{"poses": poses, "frame_id": "world"}, poses, {"poses": 3}])))


@st.composite
def odd_logs(draw: Any) -> bytes:
    """A well-formed MCAP file (written with the ``mcap`` library) whose records are odd: unknown
    encodings, schemas of garbage, state messages with NaN tokens, strings, huge or missing fields,
    times in any order up to 2⁶⁴ − 1, metadata of the wrong shape."""
    from mcap.writer import CompressionType, Writer

    buf = io.BytesIO()
    w = Writer(buf, chunk_size=draw(st.sampled_from([64, 1024, 1 << 20])),
               compression=draw(st.sampled_from(list(CompressionType))), enable_crcs=draw(st.booleans()),
               use_chunking=draw(st.booleans()))
    w.start(profile=draw(st.text(max_size=6)), library=draw(st.text(max_size=6)))
    schema_ids = [0]
    for _ in range(draw(st.integers(0, 3))):
        schema_ids.append(w.register_schema(
            draw(st.one_of(st.sampled_from(["fourbar.State", "foxglove.PosesInFrame"]), st.text(max_size=8))),
            draw(st.sampled_from(["jsonschema", "protobuf", "", "x"])), draw(st.binary(max_size=40))))
    channels = []
    for _ in range(draw(st.integers(0, 4))):
        topic = draw(st.one_of(st.sampled_from(TOPICS), st.text(max_size=8)))
        cid = w.register_channel(topic, draw(st.sampled_from(["json", "cdr", ""])),
                                 draw(st.sampled_from(schema_ids)),
                                 draw(st.dictionaries(st.text(max_size=4), st.text(max_size=4), max_size=2)))
        channels.append((cid, topic))
    time = st.one_of(st.integers(0, 10**6), st.integers(0, 2**64 - 1))
    for _ in range(draw(st.integers(0, 25)) if channels else 0):
        cid, topic = draw(st.sampled_from(channels))
        if topic == "/fourbar/state" and draw(st.integers(0, 3)):
            data = _state_message(draw)
        elif topic in ("/fourbar/targets", "/fourbar/closest") and draw(st.booleans()):
            data = _poses_message(draw)
        else:
            data = draw(st.one_of(st.binary(max_size=40), st.builds(json_bytes, junk)))
        t = draw(time)
        w.add_message(cid, log_time=t, data=data, publish_time=draw(st.one_of(st.just(t), time)),
                      sequence=draw(st.integers(0, 2**32 - 1)))
    for _ in range(draw(st.integers(0, 3))):
        w.add_metadata(draw(st.one_of(st.sampled_from(METADATA_NAMES), st.text(max_size=6))),
                       draw(st.dictionaries(st.one_of(st.sampled_from(METADATA_KEYS), st.text(max_size=4)),
                                            st.one_of(st.builds(lambda x: json_bytes(x).decode(), junk),
                                                      st.text(max_size=10)), max_size=4)))
    for _ in range(draw(st.integers(0, 1))):
        w.add_attachment(draw(time), draw(time), draw(st.text(max_size=8)), draw(st.text(max_size=8)),
                         draw(st.binary(max_size=40)))
    w.finish()
    return buf.getvalue()


mcap_files = st.one_of(
    st.binary(max_size=200),
    st.builds(lambda b: MCAP_MAGIC + b, st.binary(max_size=200)),
    damaged_logs(),
    odd_logs(),
    odd_logs(),
)


# --- the command lines -------------------------------------------------------------------------------
#: A good four-bar for the task path (the thesis' linkage of the built-in task), as JSON.
GOOD_FOURBAR = {"ground": [[4.0, 0.9], [15.7, -1.4]], "coupler": [[-2.2, 7.5], [0.6, 6.2]], "crank": 9.8,
                "follower": 7.0}


@functools.cache
def standard_files() -> tuple[tuple[str, bytes], ...]:
    """Files every options case has: a valid task, four-bar and log, a regular file ``F`` (so that
    ``F/sub`` cannot be made, even by root), an empty folder ``D/``, a malformed task."""
    return (("task.json", json_bytes(BASE_TASK)), ("fourbar.json", json_bytes(GOOD_FOURBAR)),
            ("log.mcap", real_log()), ("F", b"x"), ("D/", b""), ("bad.json", b"{\"poses\": [1, 2"),
            ("task.toml", toml_text(BASE_TASK).encode()))


#: Values of options that name a file to read.
in_files = st.sampled_from(["task.json", "task.toml", "fourbar.json", "log.mcap", "bad.json", "missing.json",
                            "D", "F", "F/sub.json", "", "-"])
#: Values of options that name an output (folder or file): fine ones, and ones that cannot be made.
out_paths = st.sampled_from(["out", "out/deeper", "F", "F/sub", "F/a/b", "D", "D/x.png", "nowhere/x.png",
                             "", ".", "out.json", "out.png", "rec.mcap"])
#: Values of numeric options: in range, out of range, not numbers.
int_texts = st.one_of(st.sampled_from(["1", "2", "0", "-1", "10000", "10001", "1e3", "1.5", "nan", "",
                                       "99999999999999999999", "0x10", " 3", "٣"]),
                      st.integers(-5, 5).map(str), st.text(max_size=4))
any_text = st.text(max_size=10)


@dataclass(frozen=True)
class Command:
    """A command's generator: positional arguments and option → value strategy (``None``: a flag)."""

    positional: Sequence[st.SearchStrategy[str]]
    options: dict[str, st.SearchStrategy[str] | None]


_executor = {"--executor": st.sampled_from(["serial", "processes", "dask", "gpu", ""]),
             "--scheduler": st.sampled_from(["local", "tcp://127.0.0.1:1", "", "x"])}
#: Every command and its options: one line per command.
COMMANDS: dict[str, Command] = {
    "run": Command([st.one_of(in_files, st.sampled_from(["hsieh2017-9", "figure3-5", "no-such-task"]))],
                   {"--out": out_paths, "--starts": int_texts, "--seed": int_texts, "--no-penalties": None,
                    "--json": None, "--quiet": None, **_executor}),
    "check": Command([st.one_of(in_files, st.just("hsieh2017-9"))],
                     {"--fourbar": in_files, "--json": None, "--simulate": None, "--mjcf": out_paths,
                      "--dynamics": None}),  # --dynamics: issue 15 (until merged, argparse refuses it)
    "inspect": Command([in_files], {"--json": None, "--plot": out_paths, "--recover": out_paths}),
    "batch": Command([in_files, in_files], {"--out": out_paths, "--starts": int_texts, "--seed": int_texts,
                                            "--json": None, "--quiet": None, "--no-penalties": None,
                                            **_executor}),
    "bench": Command([st.sampled_from(["closest", "synth", "fuzz", "all", "nope", ""])],
                     {"--quick": None, "--json": st.one_of(out_paths, st.just("-"))}),
    "exact": Command([in_files], {"--json": None, "--out": out_paths}),
    "view": Command([st.sampled_from(["D", "F", "missing", "out", ""])], {"--no-open": None}),
}


@st.composite
def command_lines(draw: Any) -> Case:
    """A command of :data:`COMMANDS` with a random selection of its options (values in and out of
    range), now and then a stray token, in the folder of :func:`standard_files`."""
    name = draw(st.sampled_from([a[0] for a in available([[n] for n in sorted(COMMANDS)])]))
    cmd = COMMANDS[name]
    argv = [name, *(draw(s) for s in cmd.positional)]
    for opt in draw(st.lists(st.sampled_from(sorted(cmd.options)), max_size=4, unique=True)):
        argv.append(opt)
        value = cmd.options[opt]
        if value is not None and draw(st.integers(0, 15)):
            argv.append(draw(value))
    if draw(st.integers(0, 9)) == 0:
        argv.insert(draw(st.integers(1, len(argv))), draw(st.one_of(any_text, st.just("--help"))))
    if name == "view" and "--no-open" not in argv:
        argv.append("--no-open")
    return Case(tuple(argv), standard_files())


#: Command lines that load a task file ``{task}``: one line per command.
TASK_COMMANDS: tuple[tuple[str, ...], ...] = (
    ("check", "{task}", "--fourbar", "fourbar.json", "--json"),
    ("check", "{task}", "--fourbar", "fourbar.json"),
    ("run", "{task}", "--out", "out", "--starts", "1", "--quiet", "--executor", "serial"),
    ("exact", "{task}", "--json"),
)
#: Command lines that load a four-bar file ``{fourbar}`` (the ``--simulate`` ones are drawn rarely).
FOURBAR_COMMANDS: tuple[tuple[str, ...], ...] = (
    ("check", "hsieh2017-9", "--fourbar", "{fourbar}", "--json"),
    ("check", "task.json", "--fourbar", "{fourbar}", "--json"),
    ("check", "hsieh2017-9", "--fourbar", "{fourbar}"),
)
FOURBAR_SIMULATE: tuple[str, ...] = ("check", "hsieh2017-9", "--fourbar", "{fourbar}", "--simulate", "--json")
#: One case in this many of the four-bar and MCAP paths also simulates / plots (slower).
RARE = 40


def _fill(template: Sequence[str], **names: str) -> tuple[str, ...]:
    return tuple(t.format(**names) if t.startswith("{") else t for t in template)


@st.composite
def task_cases(draw: Any, toml: bool = False) -> Case:
    doc = draw(task_docs())
    if toml:
        name, data = "t.toml", draw(st.one_of(st.just(toml_text(doc)), st.text(max_size=60))).encode(
            "utf-8", "surrogatepass")
    else:
        name, data = "t.json", json_bytes(doc)
    argv = _fill(draw(st.sampled_from(available(TASK_COMMANDS))), task=name)
    return Case(argv, (("fourbar.json", json_bytes(GOOD_FOURBAR)), (name, data)))


@st.composite
def fourbar_cases(draw: Any) -> Case:
    doc = draw(fourbar_docs)
    form = draw(st.sampled_from(["plain", "plain", "report", "wrapped", "toml"]))
    if form == "report":  # a report.json of a run, as fourbar check accepts it
        doc = {"schema": "fourbar.report/1", "status": "verified", "fourbar": doc, "closest": draw(junk)}
    elif form == "wrapped":
        doc = {"fourbar": doc, "note": draw(junk)}
    name = {"report": "report.json", "toml": "fb.toml"}.get(form, "fb.json")
    data = toml_text(doc).encode("utf-8", "surrogatepass") if form == "toml" else json_bytes(doc)
    template = FOURBAR_SIMULATE if draw(st.integers(0, RARE - 1)) == 0 else \
        draw(st.sampled_from(available(FOURBAR_COMMANDS)))
    return Case(_fill(template, fourbar=name), (("task.json", json_bytes(BASE_TASK)), (name, data)))


@st.composite
def mcap_cases(draw: Any) -> Case:
    argv = ["inspect", "log.mcap"]
    if draw(st.booleans()):
        argv.append("--json")
    if draw(st.integers(0, 3)) == 0:
        argv += ["--recover", draw(st.sampled_from(["rec.mcap", "F/rec.mcap"]))]
    if draw(st.integers(0, RARE - 1)) == 0:
        argv += ["--plot", "plot.png"]
    return Case(tuple(argv), (("log.mcap", draw(mcap_files)), ("F", b"x")))


@dataclass(frozen=True)
class FuzzPath:
    """One input path: its cases, and stops that only this path uses."""

    cases: st.SearchStrategy[Case]
    stops: tuple[tuple[str, str], ...] = ()


#: Every input path fuzzed, by the name the bench reports.
PATHS: dict[str, FuzzPath] = {
    "task.json": FuzzPath(task_cases()),
    "task.toml": FuzzPath(task_cases(toml=True)),
    "fourbar": FuzzPath(fourbar_cases()),
    "mcap": FuzzPath(mcap_cases()),
    "options": FuzzPath(command_lines()),
}


def _options_stops(case: Case) -> tuple[tuple[str, str], ...]:
    return OPTION_STOPS.get(case.argv[0], ()) if case.argv else ()


def explore(path: str, examples: int, on_result: Callable[[Result], None], *, profile: str = BENCH_PROFILE,
            sandbox: str | None = None, raise_on_problem: bool = False) -> None:
    """Run ``examples`` generated cases of ``path`` (a key of :data:`PATHS`) and hand each result to
    ``on_result``; with ``raise_on_problem`` the first broken promise fails (and hypothesis shrinks
    it to a minimal example when the profile allows)."""
    spec = PATHS[path]
    with contextlib.ExitStack() as stack:
        root = sandbox or stack.enter_context(tempfile.TemporaryDirectory(prefix="fourbar-fuzz-"))

        @settings(settings.get_profile(profile), max_examples=examples)
        @given(spec.cases)
        def prop(case: Case) -> None:
            extra = spec.stops + (_options_stops(case) if path == "options" else ())
            res = run_case(case, root, extra)
            on_result(res)
            if raise_on_problem and res.problems:
                raise AssertionError(f"fourbar {' '.join(case.argv)}: {res.problems[0]}")

        prop()
