"""Reading and validating task and four-bar files (SPEC §1).

A task is JSON (or TOML)::

    {"name": "...", "angle_unit": "deg" | "rad", "poses": [[x, y, θ], ...], "ordered": true | false,
     "feature_points": [[x, y], ...], "feature_weights": [...], "units": "mm", "source": "...",
     "published_solution": {four-bar}, "penalties": {...}}

Only ``poses`` is required. ``angle_unit`` defaults to ``"rad"``, ``ordered`` to ``false``; without
feature points the metric is :meth:`pipeline.Metric.default_for` the target positions. Every malformed
field raises :class:`pipeline.InputError` naming the field and what would be valid.
"""

from __future__ import annotations

import json
import math
import os
import stat
import tomllib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import InputError
from .fourbar import MAX_MAGNITUDE, FourBar
from .metric import Metric
from .se2 import Array, wrap

#: Accepted values of ``driver``: which ground pivot carries the crank (``"either"``: the synthesis
#: chooses; a four-bar's ``"A0"`` is ``ground[0]``).
DRIVER_CHOICES = ("either", "A0", "B0")
#: Fewest target poses a task may have.
MIN_POSES = 3
#: Two poses closer than this (relative to the spread of the positions, and in radians) are duplicates.
DUPLICATE_TOL = 1e-9
#: Largest task file read.
MAX_FILE_BYTES = 16 * 1024 * 1024
#: The crank speeds a dynamics sweep accepts (rev/min): its steps are at most 2 ms, so a slower
#: crank needs ever more of them (0.1 rev/min: 300,000 a turn), and a faster one than MuJoCo resolves.
MIN_RPM, MAX_RPM = 0.1, 1e5
#: Most poses in a task (a synthesis costs about a millisecond a pose per start).
MAX_POSES = 10_000
#: Longest length-unit string (it labels every figure's axes).
MAX_UNITS_CHARS = 40

TASK_KEYS = {
    "name": "a short name (string)",
    "source": "where the poses come from (string or object)",
    "units": "the length unit (string)",
    "angle_unit": '"deg" or "rad"',
    "ordered": "true if the poses must be met in this order",
    "poses": "a list of [x, y, angle]",
    "feature_points": "a list of [x, y] in the coupler frame",
    "feature_weights": "one weight ≥ 0 per feature point",
    "published_solution": "a four-bar to compare with",
    "penalties": "penalty settings (see the README)",
    "driver": '"A0", "B0" or "either": which ground pivot carries the crank (default "either": searched)',
    "notes": "free text",
    "feature_points_default": "true if the feature points are the default (written by Task.to_json)",
    "dynamics": "masses, speed and gravity for the crank torque and pin loads (see the README)",
}

#: Length units a task may give when it has a ``dynamics`` block, in metres (``units`` is free display
#: text otherwise).
LENGTH_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}

#: Keys of the ``dynamics`` block and of its ``payload`` object, with their defaults (SI units except
#: ``payload.center``, a point of the coupler frame in the task's length unit).
DYNAMICS_DEFAULTS: dict[str, Any] = {
    "rpm": 60.0,
    "density": 2700.0,
    "section": [0.02, 0.005],
    "payload": {"mass": 1.0, "center": [0.0, 0.0], "inertia": 0.001},
    "gravity": [0.0, -9.81],
}


@dataclass(frozen=True)
class DynamicsSpec:
    """A validated ``dynamics`` block (README "Dynamics"): crank speed ``rpm`` (> 0, rev/min; the
    direction comes from the task), link ``density`` (kg/m³, > 0) and rectangular ``section``
    (width, thickness) in m; the payload on the coupler: ``payload_mass`` kg (≥ 0), ``payload_center``
    ``(2,)`` in the coupler frame in the task's length unit, ``payload_inertia`` kg·m² (≥ 0) about its
    centre; ``gravity`` ``(2,)`` m/s² in the world frame, or ``None`` (a horizontal machine);
    ``unit`` the task's length unit and ``metres`` its length in metres."""

    rpm: float
    density: float
    section: tuple[float, float]
    payload_mass: float
    payload_center: tuple[float, float]
    payload_inertia: float
    gravity: tuple[float, float] | None
    unit: str

    @property
    def metres(self) -> float:
        return LENGTH_UNITS[self.unit]

    def to_json(self) -> dict[str, Any]:
        """The block as a task file gives it (every default resolved)."""
        return {
            "rpm": self.rpm,
            "density": self.density,
            "section": list(self.section),
            "payload": {"mass": self.payload_mass, "center": list(self.payload_center),
                        "inertia": self.payload_inertia},
            "gravity": None if self.gravity is None else list(self.gravity),
        }


@dataclass(frozen=True, eq=False)
class Task:
    """A validated task: poses in radians ``(n, 3)``, the metric, and the options as given."""

    name: str
    poses: Array
    metric: Metric
    ordered: bool = False
    units: str = ""
    feature_points_default: bool = True
    penalties: dict[str, Any] = field(default_factory=dict)
    driver: str = "either"
    published_solution: FourBar | None = None
    source: Any = None
    dynamics: DynamicsSpec | None = None

    @property
    def scale(self) -> float:
        """A length scale of the task: the larger side of the targets' bounding box (≥ tiny)."""
        s = float(np.max(np.ptp(self.poses[:, :2], axis=0)))
        return s if s > 0 else 1.0

    def to_json(self) -> dict[str, Any]:
        """The task as run, defaults resolved (angles in radians)."""
        out: dict[str, Any] = {
            "name": self.name,
            "angle_unit": "rad",
            "ordered": self.ordered,
            "units": self.units,
            "poses": self.poses.tolist(),
            "feature_points": self.metric.points.tolist(),
            "feature_weights": self.metric.weights.tolist(),
            "feature_points_default": self.feature_points_default,
            "penalties": self.penalties,
            "driver": self.driver,
        }
        if self.published_solution is not None:
            out["published_solution"] = self.published_solution.to_json()
        if self.source is not None:
            out["source"] = self.source
        if self.dynamics is not None:
            out["dynamics"] = self.dynamics.to_json()
        return out


#: How deep the lists and objects of a task or four-bar file may nest (the formats need 3; a ``source``
#: or ``published`` note may add a few).
MAX_NESTING = 64
#: What a document of each kind holds (the message for an empty file).
EXPECTED = {"task": "a JSON object with a 'poses' list",
            "fourbar": "a JSON object with ground, coupler, crank and follower (or a report.json)"}


def read_document(path: str | os.PathLike[str], what: str = "task") -> Any:
    """Parse a JSON or TOML file; unreadable, empty or malformed files, and a JSON object with a key
    given twice, raise :class:`InputError`."""
    p = os.fspath(path)
    too_big = InputError(what, f"{p} is larger than {MAX_FILE_BYTES // 2**20} MiB")
    try:
        if os.path.isdir(p):
            raise InputError(what, f"{p} is a directory, not a file")
        mode = os.stat(p).st_mode
        if not (stat.S_ISREG(mode) or stat.S_ISFIFO(mode)):  # (a pipe: `fourbar run <(make-task)`)
            raise InputError(what, f"{p} is a device or a socket; give a file (or a pipe)")
        if stat.S_ISREG(mode) and os.path.getsize(p) > MAX_FILE_BYTES:
            raise too_big
        with open(p, "rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)  # (a file that grows while it is read)
        if len(raw) > MAX_FILE_BYTES:
            raise too_big
    except InputError:
        raise
    except OSError as e:
        raise InputError(what, f"cannot read {p}: {e.strerror or e}") from None
    try:
        text = raw.decode("utf-8-sig")  # (a byte-order mark first, as some editors write, is dropped)
    except UnicodeDecodeError:
        raise InputError(what, f"{p} is not UTF-8 text") from None
    if not text.strip():
        raise InputError(what, f"{p} is empty; expected {EXPECTED.get(what, 'a JSON or TOML document')}")
    too_deep = InputError(what, f"{p} is nested too deeply to read; at most {MAX_NESTING} levels are allowed")
    if p.lower().endswith(".toml"):
        try:
            doc = tomllib.loads(text)
        except RecursionError:
            raise too_deep from None
        except (tomllib.TOMLDecodeError, ValueError) as e:  # ValueError: a huge integer
            raise InputError(what, f"{p} is not valid TOML ({e})") from None
        return _check_text(doc, what)
    try:
        obj = json.loads(text, parse_constant=lambda name: _reject_constant(name, what),
                         object_pairs_hook=lambda pairs: _unique_keys(pairs, what))
    except InputError:
        raise
    except RecursionError:
        raise too_deep from None
    except ValueError as e:  # (JSONDecodeError is a ValueError; so is an integer of more digits than
        # Python converts)
        msg = (f"line {e.lineno} column {e.colno}: {e.msg}" if isinstance(e, json.JSONDecodeError)
               else "an integer of more than 4300 digits")
        raise InputError(what, f"{p} is not valid JSON ({msg})") from None
    return _check_text(obj, what)


def _check_text(obj: Any, what: str) -> Any:
    """``obj`` if every string in it (keys too) is Unicode text that UTF-8 can write (JSON's ``\ud800``
    escapes decode to lone surrogates, which no output file can hold) and it is nested at most
    :data:`MAX_NESTING` levels deep (the run copies the document into its own files)."""
    stack: list[tuple[Any, str, int, str]] = [(obj, what, 0, what)]  # (value, path, depth, top key)
    while stack:
        v, path, depth, top = stack.pop()
        if depth > MAX_NESTING:
            raise InputError(top, f"is nested more than {MAX_NESTING} levels deep; at most {MAX_NESTING} "
                             "are allowed")
        items: Any = v.items() if isinstance(v, dict) else enumerate(v) if isinstance(v, list) else ()
        for k, x in items:
            where = f"{path}.{k}" if isinstance(k, str) else f"{path}[{k}]"
            for t, name in ((k, f"{path} key"), (x, where)):
                if isinstance(t, str):
                    try:
                        t.encode("utf-8")
                    except UnicodeEncodeError:
                        raise InputError(name.removeprefix(f"{what}."), "must be valid Unicode text (it "
                                         "holds a lone surrogate such as \\ud800)") from None
            if isinstance(x, (dict, list)):
                stack.append((x, where, depth + 1, (str(k) if depth == 0 and isinstance(v, dict) else top)))
    return obj


def _unique_keys(pairs: list[tuple[str, Any]], what: str) -> dict[str, Any]:
    """A JSON object whose keys are all different (TOML refuses a repeated key itself; JSON would keep
    the last one silently, so that a typo's twin could pass unnoticed)."""
    seen: set[str] = set()
    for k, _ in pairs:
        if k in seen:
            raise InputError(what, f"the key {k!r} appears twice in one object; give it once")
        seen.add(k)
    return dict(pairs)


def _reject_constant(name: str, what: str) -> float:
    raise InputError(what, f"contains {name}; only finite numbers are allowed")


def load_task(path: str | os.PathLike[str]) -> Task:
    """Read and validate a task file (JSON, or TOML by the ``.toml`` ending)."""
    obj = read_document(path, "task")
    default_name = os.path.splitext(os.path.basename(os.fspath(path)))[0]
    return task_from_json(obj, default_name=default_name)


def task_from_json(obj: Any, default_name: str = "task") -> Task:
    """Validate a parsed task document (see the module doc for the format)."""
    if not isinstance(obj, dict):
        raise InputError("task", "must be a JSON object with a 'poses' list")
    unknown = sorted(set(obj) - set(TASK_KEYS))
    if unknown:
        raise InputError(unknown[0], f"is not a task field; valid fields are {', '.join(TASK_KEYS)}")
    name = obj.get("name", default_name)
    if not isinstance(name, str) or not name.strip() or len(name) > 200 or _has_control(name):
        raise InputError("name", "must be a non-empty string of at most 200 characters, without control "
                         "characters")
    unit = obj.get("angle_unit", "rad")
    if unit not in ("deg", "rad"):
        raise InputError("angle_unit", f'must be "deg" or "rad", not {unit!r}')
    ordered = obj.get("ordered", False)
    if not isinstance(ordered, bool):
        raise InputError("ordered", "must be true or false")
    units = obj.get("units", "")
    if not isinstance(units, str) or len(units) > MAX_UNITS_CHARS or _has_control(units):
        raise InputError("units", f"must be a string of at most {MAX_UNITS_CHARS} characters such as \"mm\", "
                         "without control characters")
    if "poses" not in obj:
        raise InputError("poses", "is missing; give a list of at least 3 poses [x, y, angle]")
    poses = _poses(obj["poses"], unit)
    fp_given = "feature_points" in obj
    if fp_given:
        metric = Metric.from_points(_numbers(obj["feature_points"], "feature_points", 2),
                                    obj.get("feature_weights"))
    elif "feature_weights" in obj:
        raise InputError("feature_weights", "needs feature_points")
    else:
        metric = Metric.default_for(poses)
    pens = obj.get("penalties", {})
    if not isinstance(pens, dict):
        raise InputError("penalties", "must be an object of penalty settings")
    driver = obj.get("driver", "either")
    if driver not in DRIVER_CHOICES:
        valid = ", ".join(f'"{c}"' for c in DRIVER_CHOICES)
        raise InputError("driver", f"must be one of {valid}, not {driver!r}")
    pub = obj.get("published_solution")
    fb = None
    if pub is not None:
        if not isinstance(pub, dict):
            raise InputError("published_solution", "must be a four-bar object")
        fb = FourBar.from_json({k: pub[k] for k in ("ground", "coupler", "crank", "follower") if k in pub},
                               field="published_solution")
    dyn = dynamics_from_json(obj["dynamics"], units) if "dynamics" in obj else None
    return Task(name=name.strip(), poses=poses, metric=metric, ordered=ordered, units=units,
                feature_points_default=_flag(obj, "feature_points_default", not fp_given),
                penalties=dict(pens), driver=driver, published_solution=fb, source=obj.get("source"),
                dynamics=dyn)


def _has_control(text: str) -> bool:
    """Whether ``text`` holds a control character (a tab or newline included): a name and a unit
    label figures and file names, where fonts have no glyph for them."""
    return any(ord(ch) < 32 or 127 <= ord(ch) < 160 for ch in text)


def dynamics_from_json(obj: Any, units: Any) -> DynamicsSpec:
    """Validate a ``dynamics`` block (defaults in :data:`DYNAMICS_DEFAULTS`) for a task whose length
    unit is ``units`` (one of :data:`LENGTH_UNITS`, required here); :class:`InputError` names the
    field."""
    if not isinstance(obj, dict):
        raise InputError("dynamics", "must be an object such as " + json.dumps(DYNAMICS_DEFAULTS))
    _known(obj, DYNAMICS_DEFAULTS, "dynamics")
    if units not in LENGTH_UNITS:
        what = "is missing" if units in ("", None) else f"is {units!r}"
        raise InputError("units", f"{what}; a task with a dynamics block needs its length unit, one of "
                         f"{', '.join(LENGTH_UNITS)}"[:200])
    d = {**DYNAMICS_DEFAULTS, **obj}
    pay = d["payload"]
    if not isinstance(pay, dict):
        raise InputError("dynamics.payload", "must be an object with mass (kg), center ([x, y] in the "
                         "coupler frame) and inertia (kg·m²)")
    _known(pay, DYNAMICS_DEFAULTS["payload"], "dynamics.payload")
    pay = {**DYNAMICS_DEFAULTS["payload"], **pay}
    gravity = d["gravity"]
    rpm = _scalar(d["rpm"], "dynamics.rpm", "rev/min", positive=True)
    if not MIN_RPM <= rpm <= MAX_RPM:  # (a sweep of 2 ms steps: 0.1 rev/min is 300,000 steps a turn)
        raise InputError("dynamics.rpm", f"must be from {MIN_RPM:g} to {MAX_RPM:g} rev/min, not {rpm:g}")
    return DynamicsSpec(
        rpm=rpm,
        density=_scalar(d["density"], "dynamics.density", "kg/m³", positive=True),
        section=_vector(d["section"], "dynamics.section", "[width, thickness] in m", unit="m"),
        payload_mass=_scalar(pay["mass"], "dynamics.payload.mass", "kg"),
        payload_center=_vector(pay["center"], "dynamics.payload.center",
                               f"[x, y] in the coupler frame, {units}"),
        payload_inertia=_scalar(pay["inertia"], "dynamics.payload.inertia", "kg·m²"),
        gravity=None if gravity is None else _vector(gravity, "dynamics.gravity",
                                                     "[gx, gy] in m/s², or null"),
        unit=units)


def _known(obj: dict[str, Any], keys: dict[str, Any], fld: str) -> None:
    unknown = sorted(set(obj) - set(keys))
    if unknown:
        raise InputError(f"{fld}.{unknown[0]}", f"is not a field of {fld}; valid fields are "
                         f"{', '.join(keys)}")


def _scalar(v: Any, fld: str, unit: str, positive: bool = False) -> float:
    want = f"a {'positive' if positive else 'non-negative'} finite number ({unit})"
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError(fld, f"must be {want}, not {v!r}"[:160])
    x = _float(v)
    if not math.isfinite(x) or abs(x) > MAX_MAGNITUDE:
        raise InputError(fld, f"must be {want} of at most {MAX_MAGNITUDE:g}")
    if x < 0 or (positive and x == 0):
        raise InputError(fld, f"must be {want}, not {x!r}")
    return x


def _vector(v: Any, fld: str, what: str, unit: str | None = None) -> tuple[float, float]:
    """Two finite numbers; with ``unit`` both must also be positive (a size in that unit)."""
    if not isinstance(v, list) or len(v) != 2:
        raise InputError(fld, f"must be a list of 2 numbers: {what}")
    if unit is not None:
        x, y = (_scalar(c, fld, unit, positive=True) for c in v)
        return x, y
    for c in v:
        if isinstance(c, bool) or not isinstance(c, (int, float)):
            raise InputError(fld, f"must be a list of 2 numbers: {what}")
        if not math.isfinite(_float(c)) or abs(_float(c)) > MAX_MAGNITUDE:
            raise InputError(fld, f"must be finite numbers of at most {MAX_MAGNITUDE:g}: {what}")
    return float(v[0]), float(v[1])


def _float(v: int | float) -> float:
    """``float(v)``, infinite for an integer beyond any float (refused by the magnitude checks)."""
    try:
        return float(v)
    except OverflowError:
        return math.inf


def _flag(obj: dict[str, Any], fld: str, default: bool) -> bool:
    v = obj.get(fld, default)
    if not isinstance(v, bool):
        raise InputError(fld, "must be true or false")
    return v


def _numbers(value: Any, fld: str, width: int) -> Array:
    if not isinstance(value, list) or not value:
        raise InputError(fld, f"must be a non-empty list of [{', '.join('xyθ'[:width])}] lists")
    for i, row in enumerate(value):
        if not isinstance(row, list) or len(row) != width:
            raise InputError(f"{fld}[{i}]", f"must be a list of {width} numbers")
        for v in row:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise InputError(f"{fld}[{i}]", f"must hold numbers only, not {v!r}"[:120])
            if isinstance(v, int) and abs(v) > MAX_MAGNITUDE:  # also one beyond any float
                raise InputError(f"{fld}[{i}]", f"values must be at most {MAX_MAGNITUDE:g} in magnitude")
            if not math.isfinite(float(v)):
                raise InputError(f"{fld}[{i}]", "must be finite numbers (no NaN or infinity)")
            if abs(float(v)) > MAX_MAGNITUDE:
                raise InputError(f"{fld}[{i}]", f"values must be at most {MAX_MAGNITUDE:g} in magnitude")
    return np.array(value, dtype=float)


def _poses(value: Any, unit: str) -> Array:
    if isinstance(value, list) and len(value) > MAX_POSES:
        raise InputError("poses", f"has {len(value)}; a task has at most {MAX_POSES} poses")
    p = _numbers(value, "poses", 3)
    if len(p) < MIN_POSES:
        raise InputError("poses", f"has {len(p)}; a task needs at least {MIN_POSES} poses")
    if unit == "deg":
        p[:, 2] = np.deg2rad(p[:, 2])
    p[:, 2] = wrap(p[:, 2])
    spread = float(np.max(np.ptp(p[:, :2], axis=0))) or 1.0
    block = 64  # poses compared with all later ones at a time: memory ~ 64 · n, not n²
    for i0 in range(0, len(p), block):
        rows = np.arange(i0, min(i0 + block, len(p)))
        dt = np.max(np.abs(p[None, :, :2] - p[rows, None, :2]), axis=2) / spread
        da = np.abs(wrap(p[None, :, 2] - p[rows, None, 2]))
        same = (dt <= DUPLICATE_TOL) & (da <= DUPLICATE_TOL) & (np.arange(len(p))[None, :] > rows[:, None])
        if np.any(same):
            i, j = np.argwhere(same)[0]  # the first pose with a later duplicate, and its first one
            raise InputError(f"poses[{j}]", f"duplicates poses[{rows[i]}]; every pose must differ")
    return p


def load_fourbar(path: str | os.PathLike[str]) -> FourBar:
    """Read a four-bar file in the JSON form of SPEC §1 (extra keys such as a note are ignored)."""
    obj = read_document(path, "fourbar")
    if isinstance(obj, dict) and isinstance(obj.get("fourbar"), dict):
        obj = obj["fourbar"]  # a report.json or a {"fourbar": …} wrapper
    if isinstance(obj, dict):
        obj = {k: obj[k] for k in ("ground", "coupler", "crank", "follower") if k in obj} or obj
    return FourBar.from_json(obj)


def builtin_task_path(name: str) -> str:
    """Path of a built-in task file in ``pipeline/tasks/`` by name (without ``.json``)."""
    here = os.path.join(os.path.dirname(__file__), "tasks")
    path = os.path.join(here, f"{name}.json")
    if not os.path.exists(path):
        names = sorted(f[:-5] for f in os.listdir(here) if f.endswith(".json"))
        raise InputError("task", f"no built-in task {name!r}; built-in tasks are {', '.join(names)}")
    return path
