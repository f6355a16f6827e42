"""``fourbar check TASK --fourbar FOURBAR.json [--json] [--simulate] [--mjcf FILE] [--dynamics]``.

The full analysis of a given four-bar against a task (:func:`pipeline.circuits.analyse`): Grashof type,
link lengths, the global closest pose of every target with its circuit, branch, crank and transmission
angle, the circuit / branch / order defects (SPEC §6), the folding margins C1–C3 and whether the closest
poses lie on one drivable arc (transmission bound from the task's penalties, default 30°) with either
ground pivot driven: the better pivot is analysed (or the task's ``driver``), and the other's verdict is
reported too. ``--json`` prints
one JSON object (keys: see :meth:`pipeline.circuits.Analysis.to_json`; with ``--simulate`` also
``simulation``, from :func:`pipeline.verify.verify`, of the four-bar driven at the chosen pivot;
with ``--dynamics`` also ``dynamics``, from :func:`pipeline.dynamics.simulate_dynamics`; always
``requirements``, the task's link-length, crank and transmission requirements,
:func:`pipeline.penalties.requirements`). Exit status 0 when there is no defect, it is drivable and it
meets the task's requirements (and, with ``--simulate``, the simulation verifies it), 1 otherwise, 2 for
bad input.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from ..circuits import analyse, assembly_text, defects
from ..closest import closest_poses
from ..drivable import PIVOTS, arc_closest, driven, fit_summary
from ..errors import InputError
from ..paths import output_file, same_file
from ..penalties import default_settings, requirements
from ..report import dumps
from ..task import load_fourbar, load_task
from .run import number as _f  # (short: the summary formats many numbers)
from .run import range_text, task_path


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "check",
        help="analyse a given four-bar against a task: closest poses, circuits, branches, defects",
        description="Analyse FOURBAR against TASK: Grashof type, closest pose per target (circuit, "
        "branch, crank and transmission angle), circuit/branch/order defects, folding margins C1-C3. "
        "Exit status 0: no defect, a drivable arc for the task and the task's requirements (link-length "
        "bounds, a turning crank) met (and, with --simulate, verified); "
        "1: otherwise; 2: bad input.",
    )
    p.add_argument("task", metavar="TASK", help="a task file (JSON or TOML) or a built-in task name")
    p.add_argument("--fourbar", metavar="FOURBAR.json", required=True,
                   help="the four-bar (JSON form of SPEC §1, or a report.json holding one)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--simulate", action="store_true",
                   help="also simulate the driven four-bar in MuJoCo and verify the closest poses")
    p.add_argument("--mjcf", metavar="FILE", help="with --simulate: write the generated MJCF model here")
    p.add_argument("--dynamics", action="store_true",
                   help="also drive the crank at the task's speed in MuJoCo and report the torque and pin "
                   "loads (the task's dynamics block; its defaults if it has none)")
    return p


def _simulate(fourbar: Any, task: Any, closest: Any, mjcf: str | None) -> dict[str, Any]:
    try:
        from ..verify import verify
    except ImportError as e:
        raise InputError("--simulate", f"the MuJoCo verification is not available ({e})") from None
    return dict(verify(fourbar, task, closest=closest, mjcf_path=mjcf).to_json())


def _dynamics(fourbar: Any, task: Any, closest: Any, mu_min: float) -> dict[str, Any]:
    from ..runner import dynamics_json, dynamics_sweep
    from ..task import dynamics_from_json

    spec = task.dynamics
    if spec is None:  # the defaults, for a task that says its length unit
        try:
            spec = dynamics_from_json({}, task.units)
        except InputError as e:
            raise InputError("--dynamics", f"the task has no dynamics block, and {e}") from None
    return dynamics_json(dynamics_sweep(fourbar, spec, closest, mu_min, task.ordered))


def run(args: argparse.Namespace) -> int:
    if args.mjcf is not None and not args.simulate:
        raise InputError("--mjcf", "only makes sense with --simulate")
    if args.mjcf is not None:
        output_file(args.mjcf, "--mjcf")
        for option, path in (("--fourbar", args.fourbar), ("TASK", task_path(args.task))):
            if same_file(path, args.mjcf):
                raise InputError("--mjcf", f"{args.mjcf} is the {option} file; give another file name")
    task = load_task(task_path(args.task))
    given = load_fourbar(args.fourbar)
    settings = default_settings(task.penalties)
    mu_min = settings.transmission_bound
    # per pivot: the four-bar driven there, its global closest poses and its best drivable arc
    drive = {p: driven(given, p) for p in PIVOTS}
    glob = {p: closest_poses(drive[p], task.poses, task.metric) for p in PIVOTS}
    arc = {p: arc_closest(drive[p], task.poses, task.metric, mu_min, task.ordered, driver="A0")
           for p in PIVOTS}
    fits = {p: fit_summary(arc[p], p, mu_min) for p in PIVOTS}
    # the driven pivot: the task's, or the better one (defect-free at the global closest poses first,
    # then drivable, then the better drivable arc)
    pivot = "A0"
    if task.driver != "either":
        pivot = task.driver
    elif glob["A0"].assembled:
        def key(p: str) -> tuple[bool, bool, float]:
            rms = fits[p]["metric_rms"]
            return (defects(drive[p], glob[p], task.ordered).any, not fits[p]["drivable"],
                    rms if rms is not None else float("inf"))
        pivot = min(PIVOTS, key=key)
    fb, on_arc = drive[pivot], arc[pivot]
    a = analyse(fb, task, glob[pivot], mu_min=mu_min)
    out = a.to_json()
    drv = out.get("drivable") or {}
    other = "B0" if pivot == "A0" else "A0"
    if drv:
        drv["other_pivot"] = fits[other]
        drv["on_arc"] = _on_arc(task, on_arc) if on_arc is not None else None
    out["requirements"] = requirements(fb, a.closest, settings, task.ordered)
    out["driver"] = {"pivot": pivot, "pinned": task.driver != "either", "other_pivot": other,
                     "other_pivot_drivable": fits[other]["drivable"],
                     "note": "the analysis is of the given four-bar with its crank at this pivot"
                             + (" (dyads swapped: its B0 is A0 here)" if pivot == "B0" else "")}
    if args.simulate:
        out["simulation"] = _simulate(fb, task, a.closest, args.mjcf)
    if args.dynamics:
        on = on_arc.on_circuits() if on_arc is not None else a.closest
        out["dynamics"] = _dynamics(fb, task, on, mu_min)
    # drivable: the crank meets the targets on one drivable arc (the poses a run reports)
    drivable = on_arc is not None
    ok = (a.assembled and not a.defects.any and drivable and out["requirements"]["met"]
          and (not args.simulate or bool(out["simulation"].get("verified"))))
    ok = ok and (not args.dynamics or out["dynamics"].get("status") == "ok")
    if args.json:
        print(dumps(out))
    else:
        print(summary(out, task.name))
    return 0 if ok else 1


def _on_arc(task: Any, ac: Any) -> dict[str, Any]:
    """The best assignment of the targets on one drivable arc (:func:`pipeline.drivable.arc_closest`):
    what the driven crank meets, as a run reports it."""
    from ..synthesis import pose_errors

    e = pose_errors(task.poses, ac.closest).to_json()
    return {"errors": e, "working_range_deg": ac.drivability.to_json()["working_range_deg"],
            "transmission_over_range_deg": ac.drivability.to_json()["transmission_over_range_deg"],
            "crank_angle_deg": np.degrees(ac.closest.crank_angle).tolist(),
            "at_end": ac.at_end.tolist()}


def _assembly_line(asm: dict[str, Any] | None) -> str:
    """``"assembles at every target"`` or ``"does not assemble at targets 0–8: <reason>"``."""
    asm = asm or {}
    return assembly_text(asm.get("targets") or [], asm.get("reason") or "")


def summary(out: dict[str, Any], name: str) -> str:
    """A readable table of an analysis (``Analysis.to_json()`` plus an optional ``simulation``)."""
    L = out["lengths"]
    d = out["defects"]
    fo = out["folding"]
    lines = [
        f"task {name}: {len(out['closest'])} targets{' (ordered)' if d['ordered'] else ''}",
        f"four-bar: {out['grashof']}, {out['circuits']} circuit(s), crank "
        f"{'turns fully' if out['crank_turns_fully'] else 'rocks'}; lengths ground {L['ground']:.4g}, "
        f"crank {L['crank']:.4g}, coupler {L['coupler']:.4g}, follower {L['follower']:.4g}",
        f"assembly: {_assembly_line(out.get('assembly'))}",
        f"folding margins C1 {_f(fo['C1'], '.3g')}, C2 {_f(fo['C2'], '.3g')}, C3 {_f(fo['C3'], '.3g')}",
        "",
        f"{'#':>3} {'distance':>10} {'pos err':>10} {'ang err°':>9} {'crank°':>8} {'σ':>3} {'circ':>4} "
        f"{'branch':>6} {'μ°':>7}",
    ]
    for j, r in enumerate(out["closest"]):
        if r["circuit"] is None:
            lines.append(f"{j:>3} {'—':>10} (no closest pose: the four-bar does not assemble here)")
            continue
        br = "dead" if r["branch"] is None else str(r["branch"])
        sig = "0" if r["sigma"] == 0 else ("+" if (r["sigma"] or 0) > 0 else "−")
        lines.append(f"{j:>3} {_f(r['distance'], '10.4g')} {_f(r['position_error'], '10.4g')} "
                     f"{_f(r['angle_error_deg'], '9.3f')} {_f(r['crank_angle_deg'], '8.2f')} {sig:>3} "
                     f"{r['circuit']:>4} {br:>6} {_f(r['transmission_angle_deg'], '7.2f')}")
    rms = out["rms"]
    lines += [
        "",
        f"RMS: metric distance {_f(rms['distance'])}, position {_f(rms['position'])}; max angle error "
        f"{_f(out['max_angle_error_deg'], '.3f')}°; transmission angle "
        f"{_f(out['transmission']['min_deg'], '.1f')}°–{_f(out['transmission']['max_deg'], '.1f')}°",
        ("defects: " + ", ".join(f"{k} {'YES' if d[k] else 'no'}" for k in ("circuit", "branch", "order"))
         + ("" if d["ordered"] else " (unordered task)")) if d["circuit"] is not None
        else "defects: not judged (the four-bar does not assemble at every target)",
        "targets by circuit: " + "; ".join(f"{k}: {v}" for k, v in d["targets_by_circuit"].items()),
    ]
    drv = out.get("drivable") or {}
    dr = out.get("driver") or {}
    if drv:
        bound = drv.get("min_transmission_deg")
        rule = f"μ within [{_f(bound, '.3g')}°, {_f(180 - bound if bound is not None else None, '.3g')}°]"
        arc = drv.get("on_arc")
        lines.append(f"drive: crank at {dr.get('pivot', 'A0')} of the given four-bar; closest poses above "
                     + ("on one drivable arc" if drv.get("drivable") else f"not on one drivable arc "
                        f"({drv.get('reason')})") + f" ({rule})")
        if arc:
            e = arc.get("errors") or {}
            lines.append(f"       driven on its best drivable arc: position RMS {_f(e.get('position_rms'))}, "
                         f"angle max {_f(e.get('angle_max_deg'), '.3g')}°, "
                         f"metric RMS {_f(e.get('metric_rms'))}; "
                         + range_text(arc))
        else:
            lines.append(f"       no drivable arc at all: NOT drivable ({rule})")
        o = drv.get("other_pivot") or {}
        if dr.get("other_pivot_drivable"):
            lines.append(f"       driving {dr.get('other_pivot')} instead: drivable too, metric RMS "
                         f"{_f(o.get('metric_rms'))} on its best drivable arc "
                         f"(here {_f(out['rms']['distance'])})")
        elif dr.get("other_pivot_drivable") is False:
            lines.append(f"       driving {dr.get('other_pivot')} instead: not drivable ({o.get('reason')})")
    req = out.get("requirements")
    if req and req.get("checked"):
        lines.append("requirements (" + ", ".join(req["checked"]) + "): "
                     + ("met" if req["met"] else "NOT met: " + "; ".join(req["details"])))
    sim = out.get("simulation")
    if sim is not None:
        lines.append(f"simulation: {sim.get('verdict')} (verified {sim.get('verified')}); "
                     f"{sim.get('reason', '')}")
    dyn = out.get("dynamics")
    if dyn is not None:
        lines.append(f"dynamics: {dyn.get('status')}; {dyn.get('reason', '')}")
        if dyn.get("status") == "ok":
            pins = dyn["pin_peak_N"]
            lines += [
                f"  torque: peak {_f(dyn['torque_peak_Nm'])} N·m at crank "
                f"{_f(dyn['torque_peak_crank_angle_deg'], '.1f')}°, RMS {_f(dyn['torque_rms_Nm'])} N·m; "
                f"peak power {_f(dyn['power_peak_W'])} W ({dyn['direction']}, {_f(dyn['rpm'], '.4g')} rpm)",
                "  pin loads (peak, N): " + ", ".join(f"{k} {_f(v)}" for k, v in pins.items()),
                "  virtual work: max |τ − τ_vw| / peak "
                f"{_f(dyn['virtual_work']['max_error_over_peak'], '.2e')}",
            ]
    return "\n".join(lines)
