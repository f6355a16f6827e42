"""``report.json``: the record of one run, assembled from the results of every stage.

The report is plain JSON (``allow_nan=False``): every number is finite or ``null``. A non-finite
value anywhere is numerical trouble, and it shows as a status (``"failed"``) and a reason, never as
a NaN token. The README documents every key; :data:`REPORT_KEYS` lists the top-level ones.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

#: Version of the report layout (bumped when a key changes meaning).
REPORT_SCHEMA = "fourbar.report/1"

#: Overall statuses of a run: the result is verified defect-free (exit 0), or it is not (exit 1).
STATUS_OK = "verified"
STATUS_DEFECT = "defect"
STATUS_INCONCLUSIVE = "inconclusive"
STATUS_FAILED = "failed"
STATUSES = (STATUS_OK, STATUS_DEFECT, STATUS_INCONCLUSIVE, STATUS_FAILED)

#: Top-level keys of a report, in the order they are written.
REPORT_KEYS = ("schema", "version", "status", "exit_code", "reasons", "task", "fourbar", "lengths",
               "grashof", "errors", "assembly", "closest", "defects", "drivable", "requirements", "driver",
               "folding",
               "analysis", "simulation", "synthesis", "published", "timings", "files")

#: Top-level keys written only when the run has them (after ``simulation``): ``dynamics`` for a task
#: with a ``dynamics`` block.
OPTIONAL_KEYS = ("dynamics",)

#: The keys of ``errors``.
ERROR_KEYS = ("metric_rms", "position_rms", "position_max", "angle_rms_deg", "angle_max_deg")


def to_jsonable(obj: Any) -> Any:
    """``obj`` made plain JSON: numpy scalars and arrays to numbers and lists, dataclasses to objects,
    enums to their values, objects with a ``to_json()`` method by it, anything else to its ``str``.
    Non-finite floats are kept (see :func:`non_finite`)."""
    if hasattr(obj, "to_json") and callable(obj.to_json):
        return to_jsonable(obj.to_json())
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return to_jsonable(obj.value)
    if obj is None or isinstance(obj, (str, int, float, bool)):
        return obj
    return str(obj)


def non_finite(obj: Any, path: str = "") -> list[str]:
    """JSON paths (``errors.metric_rms``, ``closest[3].distance``) of the non-finite floats in a plain
    JSON-like object."""
    if isinstance(obj, float):
        return [] if math.isfinite(obj) else [path or "."]
    if isinstance(obj, dict):
        return [p for k, v in obj.items() for p in non_finite(v, f"{path}.{k}" if path else str(k))]
    if isinstance(obj, list):
        return [p for i, v in enumerate(obj) for p in non_finite(v, f"{path}[{i}]")]
    return []


def finite_or_null(obj: Any) -> Any:
    """A plain JSON-like object with every non-finite float replaced by ``None``."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [finite_or_null(v) for v in obj]
    return obj


#: Separators of compact JSON (MCAP messages and metadata values).
COMPACT_SEPARATORS = (",", ":")


def dumps(obj: Any, *, compact: bool = False) -> str:
    """The one strict JSON writer of the package: every ``--json`` output and every JSON file or
    JSON-encoded record goes through it.

    ``obj`` is made plain JSON (:func:`to_jsonable`), every non-finite float becomes ``null``
    (:func:`finite_or_null`: a caller for whom a non-finite number matters records the reason next to
    it, as :func:`assemble` does), and ``allow_nan=False`` is the final guard. Indented by one space,
    or ``compact`` (no spaces). Non-ASCII text is kept as UTF-8.
    """
    plain = finite_or_null(to_jsonable(obj))
    if compact:
        return json.dumps(plain, separators=COMPACT_SEPARATORS, allow_nan=False, ensure_ascii=False)
    return json.dumps(plain, indent=1, allow_nan=False, ensure_ascii=False)


def write_json(path: str | os.PathLike[str], obj: Any) -> None:
    """Write ``obj`` as strict JSON (see :func:`dumps`), whole or not at all, flushed to the disk
    (:func:`pipeline.paths.write_atomically`)."""
    from .paths import write_atomically

    write_atomically(path, dumps(obj) + "\n")


def overall_status(*, assembled: bool, defects: Mapping[str, Any] | None,
                   simulation: Mapping[str, Any] | None, trouble: list[str],
                   drivable: Mapping[str, Any] | None = None, assembly: str = "",
                   requirements: Mapping[str, Any] | None = None,
                   dynamics: Mapping[str, Any] | None = None) -> tuple[str, list[str]]:
    """The run's status and the reasons behind it.

    ``verified`` needs: a four-bar that assembles, finite numbers everywhere, no circuit, branch or
    order defect, the closest poses on one drivable arc (when ``drivable`` is given: the report's
    ``drivable`` object), every requirement of the task's penalties met (when ``requirements`` is
    given: :func:`pipeline.penalties.requirements`), a simulation verdict of ``verified`` and, for a
    task that asked for its dynamics (``dynamics``: the report's ``dynamics`` object, ``None`` without
    a ``dynamics`` block), a sweep of status ``ok``.
    Otherwise the first failing condition decides: ``failed`` (the four-bar does not assemble,
    ``assembly`` saying where and why, or numerical trouble), ``defect`` (a defect found by the
    analysis or confirmed by the simulation, or a requirement not met), or ``inconclusive`` (the
    simulation could not decide, or the dynamics sweep failed: the task's torque is not known).
    """
    reasons: list[str] = []
    if not assembled:
        reasons.append(f"the synthesized four-bar {assembly}" if assembly
                       else "the synthesized four-bar does not assemble")
    reasons += [f"non-finite value at {p}" for p in trouble]
    if reasons:
        return STATUS_FAILED, reasons
    found = [k for k in ("circuit", "branch", "order") if defects and defects.get(k)]
    reasons += [f"{k} defect" for k in found]
    if drivable is not None and not drivable.get("drivable"):
        found.append("drivable")
        reasons.append("not drivable" + (f": {drivable['reason']}" if drivable.get("reason") else ""))
    if requirements is not None and requirements.get("met") is False:
        found.append("requirements")
        reasons.append("requirement not met: " + "; ".join(requirements.get("details") or ["(unstated)"]))
    sim_verdict = (simulation or {}).get("verdict")
    if simulation is None:
        reasons.append("not simulated")
    elif sim_verdict != "verified":
        why = simulation.get("reason") or ""
        reasons.append(f"simulation {sim_verdict}" + (f": {why}" if why else ""))
    if dynamics is not None and dynamics.get("status") != "ok":
        reasons.append(f"dynamics {dynamics.get('status')}: {dynamics.get('reason') or '(unstated)'}")
    if found or sim_verdict == "defect":
        return STATUS_DEFECT, reasons
    if reasons:
        return STATUS_INCONCLUSIVE, reasons
    return STATUS_OK, []


def _assembly_text(asm: Mapping[str, Any]) -> str:
    """``"does not assemble at targets 0–8: <reason>"`` from a report's ``assembly`` (or "")."""
    if not asm or asm.get("assembled") is not False:
        return ""
    from .circuits import assembly_text

    return assembly_text(asm.get("targets") or [], asm.get("reason") or "")


def assemble(parts: Mapping[str, Any]) -> dict[str, Any]:
    """The report from its parts (any subset of :data:`REPORT_KEYS`; ``status``, ``exit_code`` and
    ``reasons`` are derived here).

    Every value is made plain JSON; non-finite floats become ``null`` and make the status
    ``failed``, with the path of each in ``reasons``.
    """
    body = {k: to_jsonable(parts.get(k)) for k in REPORT_KEYS if k not in ("status", "exit_code",
                                                                             "reasons")}
    body["schema"] = REPORT_SCHEMA
    # a run that could not simulate or analyse has null there: that is a reason, not trouble
    trouble = non_finite({k: body[k] for k in ("fourbar", "errors", "closest", "simulation")})
    asm = body.get("assembly") or {}
    assembled = bool(parts.get("assembled", True)) and asm.get("assembled", True) is not False
    status, reasons = overall_status(assembled=assembled, defects=body.get("defects"),
                                     simulation=body.get("simulation"), trouble=trouble,
                                     drivable=body.get("drivable"), assembly=_assembly_text(asm),
                                     requirements=body.get("requirements"),
                                     dynamics=to_jsonable(parts.get("dynamics")))
    body = finite_or_null(body)
    body["status"] = status
    body["exit_code"] = 0 if status == STATUS_OK else 1
    body["reasons"] = reasons
    keys = list(REPORT_KEYS)
    for k in OPTIONAL_KEYS:
        if parts.get(k) is not None:
            keys.insert(keys.index("simulation") + 1, k)
            body[k] = finite_or_null(to_jsonable(parts[k]))
    return {k: body.get(k) for k in keys}
