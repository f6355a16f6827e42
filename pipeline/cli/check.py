"""``fourbar check TASK --fourbar FOURBAR.json [--json] [--simulate] [--mjcf FILE]``.

The full analysis of a given four-bar against a task (:func:`pipeline.circuits.analyse`): Grashof type,
link lengths, the global closest pose of every target with its circuit, branch, crank and transmission
angle, the circuit / branch / order defects (SPEC §6) and the folding margins C1–C3. ``--json`` prints
one JSON object (keys: see :meth:`pipeline.circuits.Analysis.to_json`; with ``--simulate`` also
``simulation``, from :func:`pipeline.verify.verify`). Exit status 0 when there is no defect (and, with
``--simulate``, the simulation verifies it), 1 otherwise, 2 for bad input.
"""

from __future__ import annotations

import argparse
import os
from typing import Any

from ..circuits import analyse, assembly_text
from ..errors import InputError
from ..paths import output_file
from ..report import dumps
from ..task import builtin_task_path, load_fourbar, load_task


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "check",
        help="analyse a given four-bar against a task: closest poses, circuits, branches, defects",
        description="Analyse FOURBAR against TASK: Grashof type, closest pose per target (circuit, "
        "branch, crank and transmission angle), circuit/branch/order defects, folding margins C1-C3. "
        "Exit status 0: no defect; 1: a defect (or the simulation does not verify); 2: bad input.",
    )
    p.add_argument("task", metavar="TASK", help="a task file (JSON or TOML) or a built-in task name")
    p.add_argument("--fourbar", metavar="FOURBAR.json", required=True,
                   help="the four-bar (JSON form of SPEC §1, or a report.json holding one)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--simulate", action="store_true",
                   help="also simulate the driven four-bar in MuJoCo and verify the closest poses")
    p.add_argument("--mjcf", metavar="FILE", help="with --simulate: write the generated MJCF model here")
    return p


def _task_path(arg: str) -> str:
    if os.path.lexists(arg) or os.sep in arg or arg.endswith((".json", ".toml")):
        return arg
    try:
        return builtin_task_path(arg)
    except InputError as e:
        raise InputError("task", f"{arg} is neither a file nor a built-in task ({e})") from None


def _simulate(fourbar: Any, task: Any, closest: Any, mjcf: str | None) -> dict[str, Any]:
    try:
        from ..verify import verify
    except ImportError as e:
        raise InputError("--simulate", f"the MuJoCo verification is not available ({e})") from None
    return dict(verify(fourbar, task, closest=closest, mjcf_path=mjcf).to_json())


def run(args: argparse.Namespace) -> int:
    if args.mjcf and not args.simulate:
        raise InputError("--mjcf", "only makes sense with --simulate")
    if args.mjcf:
        output_file(args.mjcf, "--mjcf")
    task = load_task(_task_path(args.task))
    fb = load_fourbar(args.fourbar)
    a = analyse(fb, task)
    out = a.to_json()
    if args.simulate:
        out["simulation"] = _simulate(fb, task, a.closest, args.mjcf)
    ok = a.assembled and not a.defects.any and (not args.simulate
                                                or bool(out["simulation"].get("verified")))
    if args.json:
        print(dumps(out))
    else:
        print(summary(out, task.name))
    return 0 if ok else 1


def _f(x: Any, fmt: str = ".4g") -> str:
    return "—" if x is None else format(x, fmt)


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
    sim = out.get("simulation")
    if sim is not None:
        lines.append(f"simulation: {sim.get('verdict')} (verified {sim.get('verified')}); "
                     f"{sim.get('reason', '')}")
    return "\n".join(lines)
