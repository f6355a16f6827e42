"""``report.html``: one self-contained, interactive page of a run (no network; it works from file://).

:func:`write_page` turns what a run has — its report (the content of ``report.json``), the task, the
four-bar and the simulated trajectory (the one :mod:`pipeline.recording` writes to ``motion.mcap``) —
into one HTML file. Script, style and SVG are inline (``pipeline/templates/``, filled in with
:class:`string.Template`); the data are embedded as JSON in ``<script type="application/json"
id="fourbar-data">``: the report itself under ``report`` and the geometry the page draws under
``view`` (:func:`page_data`). Text is escaped with :func:`html.escape`; the JSON is escaped so that no
``<``, ``>`` or ``&`` can end its script element.

What the page shows (the static parts are drawn here as SVG, the moving linkage by the page's script):

* the targets (dark) and the closest poses (red) as end-effector outlines, as in ``poses.png``
  (:func:`pipeline.plots.outline`); the coupler curve (path of the coupler origin) of every circuit; the
  ground pivots with the driven one marked; the working range as a shaded sector of the driven link;
* the linkage moving along the simulated MuJoCo motion (play / pause), a crank-angle slider with an
  assembly-sign switch that places the linkage *analytically* (the dyad of
  :func:`pipeline.fourbar.dyad_solve`, ported to the script), and the per-target table: clicking a row
  (or a target) puts the coupler exactly at that target's closest pose (the pose is embedded);
* the verdict and its reasons, the link lengths, Grashof type and folding margins, the residual
  history (a small log-scale chart), and the published linkage beside ours when the task has one;
* for a task with a ``dynamics`` block, the crank torque over the driven range (MuJoCo's, at the
  task's speed) with its peaks, and a cursor on the curve that follows the linkage: wherever the crank
  is put (played, slid or a target clicked), the torque and power it needs there are read out.

The driven pivot is ``report["driver"]["pivot"]`` (``"A0"`` or ``"B0"``; A0 when absent); the working
range is ``report["drivable"]["working_range_deg"]`` (crank angles of the driven link, degrees, from
the first to the last target in the direction of motion) when present, else the shortest span of the
closest poses' crank angles on the first target's circuit. Both keys may be absent.

:func:`write_index` writes the ``index.html`` of a batch: one row per task, linked to its page.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from html import escape
from importlib import resources
from string import Template
from typing import Any

import numpy as np

from .animation import frame_indices
from .closest import closest_poses
from .drivable import PIVOTS, crank_labels, driven
from .fourbar import DEAD_POINT_TOL, FourBar, circuit_of, configuration, loops, pins_of_pose
from .plots import RESIDUAL_FLOOR, coupler_curves, outline
from .report import dumps
from .se2 import Array, apply, wrap
from .task import Task
from .trajectory import Trajectory

#: File name of the page in a run directory, and of a batch's index.
PAGE_FILE = "report.html"
INDEX_FILE = "index.html"
#: The page of a default run must stay below this size (bytes; the acceptance bound of issue 14).
MAX_PAGE_BYTES = 2 * 2**20
#: Frames of the simulated motion embedded in the page (a longer trajectory is subsampled evenly).
MAX_FRAMES = 720
#: Wall-clock seconds the page takes to play the whole embedded motion once.
PLAY_SECONDS = 8.0
#: Margin around the drawing, as a fraction of its extent.
MARGIN = 0.06
#: Size of the ground-pivot triangles and of the joint circles, as fractions of the drawing's extent.
PIVOT_FRACTION = 0.022
JOINT_FRACTION = 0.009
#: Font size of the labels (target numbers, pivot names), as a fraction of the drawing's extent.
LABEL_FRACTION = 0.03
#: At most about this many targets are numbered in the drawing (every k-th of more, and the last);
#: the table numbers them all, from 0 like the report and the reasons.
MAX_LABELS = 30
#: Slack (radians) when mapping an angle into the slider's range, so an end maps onto itself.
ANGLE_SLACK = 1e-9
#: Significant digits of the numbers of the static SVG (the moving parts are written at full
#: precision by the script).
SVG_DIGITS = 9
#: The drawing's extent in the SVG's units: everything is drawn in a page frame, centred on the
#: drawing and scaled to this size (``view["frame"]``), since browsers draw SVG in single precision
#: and a linkage 1e-5 long, or 1e7 from the origin, would lose its shape in world coordinates.
PAGE_EXTENT = 1000.0
#: Size (px) of the residual chart and its inner margin.
CHART_SIZE = (340, 150)
CHART_PAD = (46, 10, 10, 26)  # left, top, right, bottom
#: Samples of the crank torque embedded in the page (a longer sweep is subsampled evenly), the size
#: (px) of its chart and the chart's inner margin.
MAX_TORQUE_SAMPLES = 720
TORQUE_CHART_SIZE = (640, 190)
TORQUE_CHART_PAD = (62, 10, 10, 30)

_TEMPLATES = resources.files(__package__) / "templates"


# --- the geometry -----------------------------------------------------------------------------------
def driver_pivot(report: Mapping[str, Any]) -> str:
    """The driven pivot of a report: ``"B0"`` if ``report["driver"]["pivot"]`` says so, else ``"A0"``."""
    driver = report.get("driver") or {}
    return "B0" if isinstance(driver, Mapping) and driver.get("pivot") == "B0" else "A0"


def crank_state(dfb: FourBar, poses: Array) -> tuple[Array, Array]:
    """Crank angle (radians, wrapped) and assembly sign (±1; +1 at a dead point) of the driven
    four-bar ``dfb`` at coupler poses ``(..., 3)``: :func:`pipeline.drivable.crank_labels`, the sign
    made ±1."""
    phi, sign = crank_labels(dfb, poses)
    return phi, np.where(sign < 0, -1.0, 1.0)


def slider_range(dfb: FourBar, working: tuple[float, float] | None) -> tuple[float, float, list[list[float]]]:
    """The crank-angle range of the slider, ``(lo, hi)`` radians with ``hi − lo ≤ 2π``, and the
    intervals of it where the linkage assembles.

    A crank that turns fully gets the whole circle, cut opposite the middle of the working range; a
    rocking crank gets the circle cut in the middle of the widest crank interval where the linkage
    does not assemble, so every assembling interval (one, or the two of a Grashof rocker) is whole.
    """
    lp = loops(dfb)
    if not lp:
        return -math.pi, math.pi, []
    if lp[0].kind == "full":
        mid = 0.5 * (working[0] + working[1]) if working else 0.0
        lo = float(wrap(mid)) - math.pi
        return lo, lo + 2.0 * math.pi, [[lo, lo + 2.0 * math.pi]]
    pieces = sorted((float(np.mod(lo.start - lo.half, 2 * math.pi)), 2.0 * lo.half) for lo in lp)
    gaps = []  # (width, end of the gap = start of the next piece)
    for k, (start, width) in enumerate(pieces):
        nxt = pieces[(k + 1) % len(pieces)][0] + (2 * math.pi if k + 1 == len(pieces) else 0.0)
        gaps.append((nxt - (start + width), pieces[(k + 1) % len(pieces)][0]))
    lo = max(gaps)[1]
    return lo, lo + 2.0 * math.pi - max(gaps)[0], [[unwrap_into(s, lo), unwrap_into(s, lo) + w]
                                                     for s, w in pieces]


def unwrap_into(angle: Any, lo: float) -> Any:
    """Angles (radians, any shape) shifted by whole turns into ``[lo, lo + 2π)`` (with
    :data:`ANGLE_SLACK` below ``lo``)."""
    return lo + np.mod(np.asarray(angle, dtype=float) - lo + ANGLE_SLACK, 2.0 * np.pi) - ANGLE_SLACK


def working_range(report: Mapping[str, Any], dfb: FourBar, angles: Array, circuits: Array
                  ) -> tuple[float, float, str] | None:
    """The working range ``(from, to, source)`` in crank angles of the driven link (radians,
    ``to − from`` the signed sweep in the direction of motion): ``report["drivable"]
    ["working_range_deg"]`` when present (source ``"drivable"``), else the shortest span of the
    closest poses' crank angles ``angles (n,)`` on the circuit of the first target (``circuits (n,)``,
    indices into :func:`pipeline.fourbar.loops` of ``dfb``; source ``"closest poses"``)."""
    drivable = report.get("drivable") or {}
    given = drivable.get("working_range_deg") if isinstance(drivable, Mapping) else None
    if isinstance(given, Sequence) and len(given) == 2 and all(_finite(v) for v in given):
        a, b = (math.radians(float(v)) for v in given)
        sweep = max(-2.0 * math.pi, min(2.0 * math.pi, b - a))
        return a, a + sweep, "drivable"
    lp = loops(dfb)
    if not len(angles) or not lp:
        return None
    k = int(circuits[0])
    on = np.asarray(angles, dtype=float)[np.asarray(circuits) == k]
    if lp[k].kind == "rock":  # inside the crank interval, unwrapped about its middle
        u = lp[k].start + wrap(on - lp[k].start)
        return float(np.min(u)), float(np.max(u)), "closest poses"
    s = np.sort(np.mod(on, 2.0 * np.pi))  # full turn: the circle less its widest gap between targets
    gaps = np.diff(np.concatenate([s, [s[0] + 2.0 * np.pi]]))
    i = int(np.argmax(gaps))
    start = s[(i + 1) % len(s)]
    return float(start), float(start + 2.0 * np.pi - gaps[i]), "closest poses"


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _poses(rows: Any) -> Array | None:
    """The ``pose`` of each report ``closest`` row as ``(n, 3)``, or None if any is missing."""
    if not rows:
        return None
    try:
        p = np.array([r["pose"] for r in rows], dtype=float).reshape(-1, 3)
    except (KeyError, TypeError, ValueError):
        return None
    return p if np.all(np.isfinite(p)) else None


def _fourbar(fbj: Mapping[str, Any]) -> FourBar:
    """The four-bar of a view's JSON, as the run gave it: not checked again as a user's file would be
    (:meth:`FourBar.from_json` refuses coordinates beyond 1e9, which a synthesized four-bar may reach
    for targets within the bound), nor is the page frame's scaled copy."""
    return FourBar(ground=np.asarray(fbj["ground"], dtype=float),
                   coupler=np.asarray(fbj["coupler"], dtype=float), crank=float(fbj["crank"]),
                   follower=float(fbj["follower"]))


def _usable(fb: FourBar | None) -> FourBar | None:
    return fb if fb is not None and fb.is_finite() and fb.ground_length > 0 and fb.coupler_length > 0 \
        else None


def page_data(report: Mapping[str, Any], task: Task, fourbar: FourBar | None,
              trajectory: Trajectory | None = None, dynamics: Any = None) -> dict[str, Any]:
    """The ``view`` object of the page: everything it draws, plain JSON (module doc).

    ``fourbar`` (``pivot``, ``size``, the four-bar), ``outline (k, 2)``, ``targets (n, 3)``,
    ``closest`` (per target: ``pose``, the crank angle ``angle`` of the driven link in the slider's
    range, radians, and the assembly sign ``sign``), ``slider`` (``lo``, ``hi``, ``assembles``),
    ``working`` (``from``, ``to``, ``source``), ``frames`` (``pose``, ``angle``, ``sign``, ``step``,
    ``time`` in seconds, ``source``: the simulated motion, or the analytic one without a simulation,
    whose ``time`` is empty),
    ``published`` (``fourbar``, ``closest``: poses) and ``dynamics`` (:func:`torque_data` of a
    :class:`pipeline.dynamics.DynamicsResult`) — the last five ``None`` when there is nothing.
    """
    fb = _usable(fourbar)
    pivot = driver_pivot(report)
    view: dict[str, Any] = {
        "pivot": pivot, "fourbar": fb.to_json() if fb else None, "size": fb.size if fb else task.scale,
        "outline": outline(task).tolist(), "targets": task.poses.tolist(), "closest": [],
        "slider": None, "working": None, "frames": None, "published": None,
        "dead_point_tol": DEAD_POINT_TOL, "play_seconds": PLAY_SECONDS, "units": task.units,
        "dynamics": torque_data(dynamics) if fb is not None and pivot == "A0" else None,
    }
    if fb is None:
        return view
    dfb = driven(fb, pivot)
    cpose = _poses(report.get("closest"))
    if cpose is not None and len(cpose) == len(task.poses):
        angle, sign = crank_state(dfb, cpose)
        circuits = circuit_of(dfb, angle, sign)
        work = working_range(report, dfb, angle, circuits)
    else:
        cpose, angle, sign, circuits, work = None, np.zeros(0), np.zeros(0), np.zeros(0, dtype=int), None
    lo, hi, assembles = slider_range(dfb, work[:2] if work else None)
    view["slider"] = {"lo": lo, "hi": hi, "assembles": assembles}
    if work:
        view["working"] = {"from": work[0], "to": work[1], "source": work[2]}
    if cpose is not None:
        view["closest"] = [{"pose": p.tolist(), "angle": float(a), "sign": float(s)}
                           for p, a, s in zip(cpose, unwrap_into(angle, lo), sign, strict=True)]
    view["frames"] = _frames(dfb, trajectory, lo, int(circuits[0]) if len(circuits) else None)
    pub = _usable(task.published_solution)
    if pub is not None:
        cp = closest_poses(pub, task.poses, task.metric)
        view["published"] = {"fourbar": pub.to_json(),
                             "closest": cp.pose.tolist() if cp.assembled else None}
    return view


def _frames(dfb: FourBar, traj: Trajectory | None, lo: float, circuit: int | None) -> dict[str, Any] | None:
    """The embedded motion: up to :data:`MAX_FRAMES` steps of the simulated trajectory, or (no
    simulation) the analytic motion of ``circuit`` (the first target's; index into
    :func:`pipeline.fourbar.loops` of the driven four-bar ``dfb``); angles unwrapped from ``lo``."""
    if traj is not None and traj.steps:
        poses = np.asarray(traj.coupler_pose, dtype=float).reshape(-1, 3)
        time = np.asarray(traj.time, dtype=float)
        ok = np.all(np.isfinite(poses), axis=1) & np.isfinite(time)
        steps = np.flatnonzero(ok)
        idx = steps[frame_indices(len(steps), MAX_FRAMES)]
        poses, time, source = poses[idx], time[idx], "MuJoCo"
    else:
        lp = loops(dfb)
        if circuit is None or not 0 <= circuit < len(lp):
            return None
        phi, sig = lp[circuit].crank(np.arange(MAX_FRAMES) / MAX_FRAMES)
        cfg = configuration(dfb, phi, sig)
        poses, idx = cfg.pose[cfg.valid], np.flatnonzero(cfg.valid)
        time, source = np.zeros(0), "analytic (not simulated)"
    if not len(poses):
        return None
    angle, sign = crank_state(dfb, poses)
    return {"pose": poses.tolist(), "time": time.tolist(), "angle": unwrap_into(angle, lo).tolist(),
            "sign": sign.tolist(), "step": idx.tolist(), "source": source,
            "steps": int(traj.steps) if traj is not None else 0}


# --- static SVG -------------------------------------------------------------------------------------
def _n(v: float) -> str:
    return format(float(v), f".{SVG_DIGITS}g")


def _pts(xy: Array) -> str:
    return " ".join(f"{_n(x)},{_n(y)}" for x, y in np.asarray(xy, dtype=float).reshape(-1, 2))


def _path(xy: Array) -> str:
    """An SVG path through the points ``(m, 2)``, broken where a point is NaN."""
    parts, pen = [], "M"
    for x, y in np.asarray(xy, dtype=float).reshape(-1, 2):
        if not (math.isfinite(x) and math.isfinite(y)):
            pen = "M"
            continue
        parts.append(f"{pen}{_n(x)},{_n(y)}")
        pen = "L"
    return " ".join(parts)


def _bounds(view: Mapping[str, Any], curves: Sequence[Array]) -> tuple[Array, Array]:
    """Lower-left and upper-right corners ``(2,)`` of everything drawn: the outlines of the targets
    and closest poses, the ground pivots of both linkages, the moving pivots along the frames, and
    the coupler ``curves``."""
    shape = np.asarray(view["outline"], dtype=float)
    poses = [np.asarray(view["targets"], dtype=float)]
    if view["closest"]:
        poses.append(np.array([c["pose"] for c in view["closest"]]))
    pts = [apply(p[:, None, :], shape).reshape(-1, 2) for p in poses] + [c.reshape(-1, 2) for c in curves]
    linkages = [view.get("fourbar"), (view.get("published") or {}).get("fourbar")]
    pts += [np.asarray(f["ground"], dtype=float) for f in linkages if f]
    if view.get("frames") and view.get("fourbar"):
        A, B = pins_of_pose(_fourbar(view["fourbar"]), np.asarray(view["frames"]["pose"]))
        pts += [np.column_stack([A.real, A.imag]), np.column_stack([B.real, B.imag])]
    allp = np.concatenate(pts)
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    return allp.min(axis=0), allp.max(axis=0)


def _scene(prefix: str, view: Mapping[str, Any], fbj: Mapping[str, Any] | None, closest: Array | None,
           curves: Sequence[Array], box: tuple[Array, Array], pivot: str, caption: str) -> str:
    """One drawing: targets, closest poses, coupler curves, pivots, working range and the (initially
    hidden) moving linkage whose elements the script updates (ids prefixed with ``prefix``)."""
    lo, hi = box
    extent = float(max(hi - lo)) or 1.0
    lo, hi = lo - MARGIN * extent, hi + MARGIN * extent
    w, h = hi - lo
    shape = np.asarray(view["outline"], dtype=float)
    out = [f'<svg class="scene" id="{prefix}scene" viewBox="{_n(lo[0])} {_n(-hi[1])} {_n(w)} {_n(h)}" '
           f'role="img" aria-label="{escape(caption)}" data-frame="-1">',
           '<g transform="scale(1,-1)">']
    for k, c in enumerate(curves):
        out.append(f'<path class="curve curve-{k % 2}" d="{_path(c)}"><title>coupler curve, circuit {k}'
                   '</title></path>')
    work = view.get("working") if prefix == "" else None
    if fbj and work:
        out.append(_sector(fbj, pivot, work))
    for j, q in enumerate(np.asarray(view["targets"], dtype=float)):
        out.append(f'<polygon class="target" data-target="{j}" points="{_pts(apply(q, shape))}">'
                   f'<title>target {j}</title></polygon>')
    if closest is not None:
        for j, p in enumerate(closest):
            out.append(f'<polygon class="closest" data-target="{j}" points="{_pts(apply(p, shape))}">'
                       f'<title>closest pose {j}</title></polygon>')
    font = _n(LABEL_FRACTION * extent)
    labelled = np.asarray(view["targets"], dtype=float)
    every = max(1, math.ceil(len(labelled) / MAX_LABELS))  # (many targets: every k-th is numbered)
    for j, q in enumerate(labelled):
        if j % every and j != len(labelled) - 1:
            continue
        out.append(f'<text class="label" data-target="{j}" transform="translate({_n(q[0])},{_n(q[1])}) '
                   f'scale(1,-1)" font-size="{font}" dx="0.4em">{j}</text>')
    if fbj:
        ground = np.asarray(fbj["ground"], dtype=float)
        r = JOINT_FRACTION * extent
        out += ['<g class="linkage" visibility="hidden">',
                f'<polygon id="{prefix}body" class="body"/>',
                f'<line id="{prefix}link-a" class="link{" driven" if pivot == "A0" else ""}"/>',
                f'<line id="{prefix}link-b" class="link{" driven" if pivot == "B0" else ""}"/>',
                f'<polygon id="{prefix}coupler" class="coupler"/>',
                f'<circle id="{prefix}pin-a" class="pin" r="{_n(r)}"/>',
                f'<circle id="{prefix}pin-b" class="pin" r="{_n(r)}"/>', '</g>',
                f'<line class="ground" x1="{_n(ground[0, 0])}" y1="{_n(ground[0, 1])}" '
                f'x2="{_n(ground[1, 0])}" y2="{_n(ground[1, 1])}"/>']
        s = PIVOT_FRACTION * extent
        for name, (x, y) in zip(PIVOTS, ground, strict=True):
            tri = np.array([[x, y], [x - s, y - 1.6 * s], [x + s, y - 1.6 * s]])
            is_driven = name == pivot
            out.append(f'<polygon class="pivot{" driven" if is_driven else ""}" id="{prefix}pivot-{name}" '
                       f'points="{_pts(tri)}"><title>{name}{" (driven)" if is_driven else ""}</title>'
                       '</polygon>')
            if is_driven:
                out.append(f'<circle class="motor" cx="{_n(x)}" cy="{_n(y)}" r="{_n(2.2 * s)}"/>')
            out.append(f'<text class="pivot-label" transform="translate({_n(x)},{_n(y - 2.6 * s)}) '
                       f'scale(1,-1)" font-size="{font}" text-anchor="middle" dy="0.8em">'
                       f'{name}{" driven" if is_driven else ""}</text>')
    out += ["</g>", "</svg>"]
    return "\n".join(out)


def _sector(fbj: Mapping[str, Any], pivot: str, work: Mapping[str, Any]) -> str:
    """The working range as a sector of the driven link's circle (SVG arc, world coordinates)."""
    fb = _fourbar(fbj)
    k = PIVOTS.index(pivot)
    c = fb.ground[k]
    r = fb.crank if k == 0 else fb.follower
    a, b = float(work["from"]), float(work["to"])
    sweep = b - a
    title = f"<title>working range: crank {_range_text(a, b)} ({escape(str(work['source']))})</title>"
    if abs(sweep) >= 2.0 * math.pi - ANGLE_SLACK:
        return (f'<circle id="working-range" class="working" cx="{_n(c[0])}" cy="{_n(c[1])}" r="{_n(r)}">'
                f"{title}</circle>")
    p0 = c + r * np.array([math.cos(a), math.sin(a)])
    p1 = c + r * np.array([math.cos(b), math.sin(b)])
    large = 1 if abs(sweep) > math.pi else 0
    flag = 1 if sweep > 0 else 0
    d = (f"M{_n(c[0])},{_n(c[1])} L{_n(p0[0])},{_n(p0[1])} A{_n(r)},{_n(r)} 0 {large} {flag} "
         f"{_n(p1[0])},{_n(p1[1])} Z")
    return f'<path id="working-range" class="working" d="{d}">{title}</path>'


def residual_chart(history: Any) -> str:
    """The metric RMS per iteration of the best start (``report["synthesis"]["history"]``) as a
    small log-scale SVG line chart; an empty string without a history."""
    vals = [r.get("residual") for r in history or [] if isinstance(r, Mapping)]
    y = np.array([v if _finite(v) else np.nan for v in vals], dtype=float)
    if not len(y) or not np.any(np.isfinite(y)):
        return ""
    ly = np.log10(np.maximum(y, RESIDUAL_FLOOR))
    lo, hi = float(np.nanmin(ly)), float(np.nanmax(ly))
    lo, hi = (lo - 0.5, hi + 0.5) if hi - lo < 1e-9 else (lo, hi)
    W, H = CHART_SIZE
    left, top, right, bottom = CHART_PAD
    xs = left + (W - left - right) * (np.arange(len(y)) / max(len(y) - 1, 1))
    ys = top + (H - top - bottom) * (hi - ly) / (hi - lo)
    pts = " ".join(f"{x:.1f},{v:.1f}" for x, v in zip(xs, ys, strict=True) if math.isfinite(v))
    return (f'<svg id="residual-chart" viewBox="0 0 {W} {H}" width="{W}" height="{H}" role="img" '
            'aria-label="metric RMS against iteration, log scale">'
            f'<rect class="frame" x="{left}" y="{top}" width="{W - left - right}" '
            f'height="{H - top - bottom}"/>'
            f'<polyline class="residual" points="{pts}"/>'
            f'<text x="{left - 4}" y="{top + 8}" text-anchor="end">{10 ** hi:.2g}</text>'
            f'<text x="{left - 4}" y="{H - bottom}" text-anchor="end">{10 ** lo:.2g}</text>'
            f'<text x="{left}" y="{H - 8}">0</text>'
            f'<text x="{W - right}" y="{H - 8}" text-anchor="end">{len(y) - 1}</text>'
            f'<text x="{(W + left) / 2}" y="{H - 8}" text-anchor="middle">iteration</text></svg>')


def torque_data(dynamics: Any) -> dict[str, Any] | None:
    """The crank torque of a :class:`pipeline.dynamics.DynamicsResult` for the page, or ``None`` (no
    result, a failed one, no finite sample): up to :data:`MAX_TORQUE_SAMPLES` steps, evenly, with
    ``angle`` (rad, unwrapped world angle of A0→A, as the sweep drove it), ``torque`` (N·m), ``power``
    (W), the assembly sign ``sigma`` of the sweep, ``tolerance`` (rad: how far from the nearest sample
    the crank may be for the cursor to show, twice the largest gap between samples), ``rpm``, and the
    chart's pixel coordinates ``x``, ``y`` of each sample (:func:`torque_chart`)."""
    if dynamics is None or getattr(dynamics, "status", None) != "ok":
        return None
    angle = np.asarray(dynamics.crank_angle, dtype=float).reshape(-1)
    torque = np.asarray(dynamics.torque, dtype=float).reshape(-1)
    power = np.asarray(dynamics.power, dtype=float).reshape(-1)
    ok = np.flatnonzero(np.isfinite(angle) & np.isfinite(torque) & np.isfinite(power))
    if not len(ok):
        return None
    idx = ok[frame_indices(len(ok), MAX_TORQUE_SAMPLES)]
    a, t = angle[idx], torque[idx]
    gap = float(np.max(np.abs(np.diff(a)))) if len(a) > 1 else 0.0
    x, y = _torque_pixels(np.degrees(a), t)
    return {"angle": a.tolist(), "torque": t.tolist(), "power": power[idx].tolist(),
            "sigma": float(dynamics.range.sigma), "tolerance": 2.0 * gap + 1e-9, "rpm": float(dynamics.rpm),
            "x": np.round(x, 2).tolist(), "y": np.round(y, 2).tolist()}


def _torque_limits(deg: Array, torque: Array) -> tuple[float, float, float, float]:
    """The chart's crank-angle span (degrees) and torque span (N·m, zero included, 6 % margin)."""
    a0, a1 = float(np.min(deg)), float(np.max(deg))
    if a1 - a0 < 1e-9:
        a0, a1 = a0 - 1.0, a1 + 1.0
    t0, t1 = min(float(np.min(torque)), 0.0), max(float(np.max(torque)), 0.0)
    pad = 0.06 * (t1 - t0) if t1 > t0 else 1.0
    return a0, a1, t0 - pad, t1 + pad


def _torque_pixels(deg: Array, torque: Array) -> tuple[Array, Array]:
    W, H = TORQUE_CHART_SIZE
    left, top, right, bottom = TORQUE_CHART_PAD
    a0, a1, t0, t1 = _torque_limits(deg, torque)
    return (left + (W - left - right) * (deg - a0) / (a1 - a0),
            top + (H - top - bottom) * (t1 - torque) / (t1 - t0))


def torque_chart(data: Mapping[str, Any]) -> str:
    """The crank torque against the crank angle (:func:`torque_data`) as an SVG line chart, with the
    zero line and a hidden cursor (``#torque-cursor``, ``#torque-dot``) that the page's script moves."""
    W, H = TORQUE_CHART_SIZE
    left, top, right, bottom = TORQUE_CHART_PAD
    deg, torque = np.degrees(np.asarray(data["angle"])), np.asarray(data["torque"])
    a0, a1, t0, t1 = _torque_limits(deg, torque)
    y_zero = top + (H - top - bottom) * t1 / (t1 - t0)
    pts = " ".join(f"{x:.2f},{y:.2f}" for x, y in zip(data["x"], data["y"], strict=True))
    return (f'<svg id="torque-chart" viewBox="0 0 {W} {H}" width="{W}" height="{H}" role="img" '
            'aria-label="crank torque in newton metres against the crank angle in degrees">'
            f'<rect class="frame" x="{left}" y="{top}" width="{W - left - right}" '
            f'height="{H - top - bottom}"/>'
            f'<line class="zero" x1="{left}" y1="{y_zero:.2f}" x2="{W - right}" y2="{y_zero:.2f}"/>'
            f'<polyline class="torque" points="{pts}"/>'
            f'<g id="torque-marker" visibility="hidden"><line id="torque-cursor" class="cursor" x1="0" '
            f'y1="{top}" x2="0" y2="{H - bottom}"/><circle id="torque-dot" r="3.5" cx="0" cy="0"/></g>'
            f'<text x="{left - 4}" y="{top + 8}" text-anchor="end">{t1:.3g} N·m</text>'
            f'<text x="{left - 4}" y="{H - bottom}" text-anchor="end">{t0:.3g} N·m</text>'
            + (f'<text x="{left - 4}" y="{y_zero + 3:.2f}" text-anchor="end">0</text>'
               if top + 14 < y_zero < H - bottom - 12 else "")
            + f'<text x="{left}" y="{H - 10}">{a0:.1f}°</text>'
            f'<text x="{W - right}" y="{H - 10}" text-anchor="end">{a1:.1f}°</text>'
            f'<text x="{(W + left) / 2}" y="{H - 10}" text-anchor="middle">crank angle at A0 (world, '
            'continuous over the sweep)</text></svg>')


def _dynamics_section(report: Mapping[str, Any], view: Mapping[str, Any]) -> str:
    """The page's torque section: the chart and the report's peaks; the reason when the sweep
    failed; nothing for a task without a ``dynamics`` block."""
    dyn = report.get("dynamics")
    if not isinstance(dyn, Mapping):
        return ""
    data = view.get("dynamics")
    if dyn.get("status") != "ok":
        why = escape(str(dyn.get("reason") or "(unstated)"))
        return f'<section id="dynamics"><h2>Crank torque</h2><p>not computed: {why}</p></section>'
    if not data:  # (a page of a four-bar driven at B0: the sweep's angles are A0's)
        return ('<section id="dynamics"><h2>Crank torque</h2><p>the chart follows a crank driven at A0; '
                "the sweep's numbers are in report.json and dynamics.csv</p></section>")
    pins = dyn.get("pin_peak_N") or {}
    vw = dyn.get("virtual_work") or {}
    pairs = [("peak torque", f'{_fmt(dyn.get("torque_peak_Nm"), ".4g", " N·m")} at '
                             f'{_fmt(dyn.get("torque_peak_crank_angle_deg"), ".1f", "°")}'),
             ("RMS torque", _fmt(dyn.get("torque_rms_Nm"), ".4g", " N·m")),
             ("peak power", f'{_fmt(dyn.get("power_peak_W"), ".4g", " W")} at '
                            f'{_fmt(dyn.get("power_peak_crank_angle_deg"), ".1f", "°")}'),
             ("peak pin loads", ", ".join(f"{escape(k)} {_fmt(v, '.4g', ' N')}" for k, v in pins.items())),
             ("against virtual work", f'largest difference {_fmt(vw.get("max_error_over_peak"), ".2%")} '
                                      "of the peak")]
    rpm = _fmt(dyn.get("rpm"), ".4g")
    return (f'<section id="dynamics"><h2>Crank torque at {rpm} rpm (MuJoCo, constant crank speed)</h2>'
            f"{torque_chart(data)}"
            '<p class="readout" id="torque-readout">put the crank on the driven range to read its torque</p>'
            f"{_kv(pairs)}</section>")


# --- HTML -------------------------------------------------------------------------------------------
def _fmt(v: Any, spec: str = ".4g", unit: str = "") -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if _finite(v):
        return escape(format(v, spec) + unit)
    return "—" if v is None else escape(str(v))


def _table(head: Sequence[str], rows: Sequence[Sequence[str]], *, attrs: Sequence[str] | None = None,
           table_id: str = "") -> str:
    """An HTML table; cells are HTML already (escape before); ``attrs`` per row (e.g. data-target)."""
    h = "".join(f"<th>{c}</th>" for c in head)
    body = "".join(f"<tr{(' ' + attrs[i]) if attrs else ''}>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>"
                   for i, r in enumerate(rows))
    ident = f' id="{table_id}"' if table_id else ""
    return f"<table{ident}><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _kv(pairs: Sequence[tuple[str, str]]) -> str:
    return "<dl>" + "".join(f"<dt>{k}</dt><dd>{v}</dd>" for k, v in pairs) + "</dl>"


def _target_rows(report: Mapping[str, Any], view: Mapping[str, Any]) -> tuple[list[list[str]], list[str]]:
    """Rows of the per-target table; the crank angle is the driven link's (degrees, wrapped)."""
    closest = report.get("closest") or []
    driven_angle = [math.degrees(float(wrap(c["angle"]))) for c in view["closest"]]
    per = ((report.get("simulation") or {}).get("per_target")) or []
    rows, attrs = [], []
    for j, c in enumerate(closest):
        s = per[j] if j < len(per) and isinstance(per[j], Mapping) else {}
        reached = s.get("reached")
        mark = "—" if reached is None else ('<span class="ok">yes</span>' if reached
                                            else '<span class="bad">no</span>')
        branch = c.get("branch")
        branch_txt = _fmt(branch) if branch is not None else ("dead point " + escape(str(c.get("branches")))
                                                               if c.get("branches") else "—")
        rows.append([str(j), _fmt(c.get("position_error"), ".3g"), _fmt(c.get("angle_error_deg"),
                     ".3g", "°"), _fmt(c.get("transmission_angle_deg"), ".1f", "°"),
                     _fmt(driven_angle[j] if j < len(driven_angle) else None, ".2f", "°"),
                     _fmt(c.get("circuit")), branch_txt, mark,
                     _fmt(s.get("distance"), ".2g")])
        attrs.append(f'data-target="{j}" tabindex="0"')
    return rows, attrs


def _errors_rows(report: Mapping[str, Any]) -> list[tuple[str, str, str]]:
    """(quantity, this run, published) rows."""
    ours = report.get("errors") or {}
    pub = report.get("published") or {}
    perr = pub.get("errors") or {}
    d_ours, d_pub = report.get("defects"), pub.get("defects")

    def defects(d: Any) -> str:
        if not isinstance(d, Mapping):
            return "—"
        found = [k for k in ("circuit", "branch", "order") if d.get(k)]
        return escape(", ".join(found) or "none")

    mu_pub = [v for v in pub.get("transmission_angle_deg") or [] if _finite(v)]
    mu = (report.get("analysis") or {}).get("transmission") or {}
    numbers = [("position RMS", "position_rms", ""), ("position max", "position_max", ""),
               ("angle max", "angle_max_deg", "°"), ("metric RMS", "metric_rms", "")]
    rows = [(label, _fmt(ours.get(key), ".3g", u), _fmt(perr.get(key), ".3g", u)) for label, key, u
            in numbers]
    return rows + [
        ("Grashof type", _fmt(report.get("grashof")), _fmt(pub.get("grashof"))),
        ("transmission at the targets",
         f"{_fmt(mu.get('min_deg'), '.0f', '°')}–{_fmt(mu.get('max_deg'), '.0f', '°')}"
         if _finite(mu.get("min_deg")) and _finite(mu.get("max_deg")) else "—",
         f"{_fmt(min(mu_pub), '.0f', '°')}–{_fmt(max(mu_pub), '.0f', '°')}" if mu_pub else "—"),
        ("defects", defects(d_ours), defects(d_pub)),
    ]


def _slider_bands(view: Mapping[str, Any]) -> str:
    """Bands under the slider: where the linkage assembles, and the working range."""
    sl = view.get("slider")
    if not sl:
        return ""
    lo, hi = sl["lo"], sl["hi"]
    span = (hi - lo) or 1.0

    def band(a: float, b: float, cls: str, title: str) -> str:
        a, b = max(lo, min(a, b)), min(hi, max(a, b))
        if b <= a:
            return ""
        return (f'<span class="{cls}" style="left:{100 * (a - lo) / span:.3f}%;'
                f'width:{100 * (b - a) / span:.3f}%" title="{escape(title)}"></span>')

    out = [band(a, b, "assembles", "the linkage assembles") for a, b in sl["assembles"]]
    w = view.get("working")
    if w:
        a = float(unwrap_into(min(w["from"], w["to"]), lo))
        width = abs(w["to"] - w["from"])
        out += [band(a, a + width, "work", "working range"),
                band(a - 2 * math.pi, a + width - 2 * math.pi, "work", "working range")]
    return "".join(out)


def _template(name: str) -> str:
    return (_TEMPLATES / name).read_text(encoding="utf-8")


def _curves(view: Mapping[str, Any]) -> tuple[list[Array], list[Array]]:
    """The coupler curves (world) of this run's four-bar and of the published one."""
    fbj, pub = view.get("fourbar"), view.get("published")
    return (coupler_curves(_fourbar(fbj)) if fbj else [],
            coupler_curves(_fourbar(pub["fourbar"])) if pub else [])


def page_frame(box: tuple[Array, Array]) -> dict[str, Any]:
    """The page frame of a drawing whose world box is ``box``: a point ``p`` is drawn at
    ``(p − center) · scale`` (:data:`PAGE_EXTENT` across; the script maps its points the same way)."""
    lo, hi = box
    extent = float(max(hi - lo)) or 1.0
    return {"center": (0.5 * (lo + hi)).tolist(), "scale": PAGE_EXTENT / extent}


def _in_frame(frame: Mapping[str, Any], xy: Any) -> Array:
    """Points ``(..., 2)`` (or poses ``(..., 3)``: their angles kept) in the page frame."""
    a = np.array(xy, dtype=float)
    a[..., :2] = (a[..., :2] - np.asarray(frame["center"])) * frame["scale"]
    return a


def _fourbar_in_frame(frame: Mapping[str, Any], fbj: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """A four-bar's JSON in the page frame: its ground pivots moved, every length scaled (the coupler
    pins are in the coupler frame: scaled only)."""
    if not fbj:
        return None
    k = float(frame["scale"])
    return {"ground": _in_frame(frame, fbj["ground"]).tolist(),
            "coupler": (np.asarray(fbj["coupler"], dtype=float) * k).tolist(),
            "crank": float(fbj["crank"]) * k, "follower": float(fbj["follower"]) * k}


def _figures(view: Mapping[str, Any], curves: Sequence[Array], pub_curves: Sequence[Array],
             world_box: tuple[Array, Array]) -> str:
    """The drawing of this run and, when the task has one, of the published linkage, on one scale, in
    the page frame ``view["frame"]`` (made from ``world_box``, :func:`_bounds` of both)."""
    frame = view["frame"]
    k = float(frame["scale"])
    pv = {**view, "outline": (np.asarray(view["outline"], dtype=float) * k).tolist(),
          "targets": _in_frame(frame, view["targets"]).tolist()}
    box = (_in_frame(frame, world_box[0]), _in_frame(frame, world_box[1]))
    fbj = _fourbar_in_frame(frame, view.get("fourbar"))
    closest = _in_frame(frame, [c["pose"] for c in view["closest"]]) if view["closest"] else None
    on_page = [_in_frame(frame, c) for c in curves]
    out = [("this run", _scene("", pv, fbj, closest, on_page, box, view["pivot"], "this run"))]
    pub = view.get("published")
    if pub:
        pcl = _in_frame(frame, pub["closest"]) if pub.get("closest") else None
        out.append(("published linkage (as in the task)",
                    _scene("pub-", pv, _fourbar_in_frame(frame, pub["fourbar"]), pcl,
                           [_in_frame(frame, c) for c in pub_curves], box, "A0", "published linkage")))
    return "\n".join(f"<figure><figcaption>{cap}</figcaption>{svg}</figure>" for cap, svg in out)


def _verdict(report: Mapping[str, Any]) -> str:
    """The status, its reasons and the simulation's verdict."""
    status = escape(str(report.get("status") or "unknown"))
    reasons = report.get("reasons") or []
    sim = report.get("simulation") or {}
    out = f'<p class="status status-{status}" id="status">{status}</p>'
    if reasons:
        out += '<ul id="reasons">' + "".join(f"<li>{escape(str(r))}</li>" for r in reasons) + "</ul>"
    else:
        out += ('<p id="reasons">verified defect-free: every closest pose is met by the driven crank in '
                'MuJoCo.</p>')
    if sim:
        return out + (f'<p class="sim">MuJoCo: <b>{escape(str(sim.get("verdict")))}</b> — '
                      f'{escape(str(sim.get("reason") or ""))}</p>')
    return out + "<p>not simulated</p>"


def _linkage(report: Mapping[str, Any], view: Mapping[str, Any]) -> str:
    """Link lengths (the driven one marked), Grashof type and margin, folding margins, working range."""
    lengths = report.get("lengths") or {}
    folding = report.get("folding") or {}
    driven_link = "crank" if view["pivot"] == "A0" else "follower"
    pairs = [(escape(k) + (" (driven)" if k == driven_link else ""), _fmt(lengths.get(k), ".4g"))
             for k in ("ground", "crank", "coupler", "follower")]
    margin = (report.get("analysis") or {}).get("grashof_margin")
    pairs += [("Grashof type", _fmt(report.get("grashof"))),
              ("Grashof margin (p+q)−(s+l)", _fmt(margin, ".3g")),
              ("driven pivot", escape(view["pivot"])),
              ("folding margins C1, C2, C3", ", ".join(_fmt(folding.get(k), ".3g") for k in ("C1", "C2",
                                                                                             "C3")))]
    w = view.get("working")
    if w:
        pairs.append(("working range", f'{_range_text(w["from"], w["to"])} ({escape(w["source"])})'))
    return _kv(pairs)


def _range_text(a: float, b: float) -> str:
    """A working range ``(from, to)`` (radians) as ``"20.0° → 340.0°"``: ``from`` within ±180°, the
    sweep kept, no ``-0.0``."""
    start = math.degrees(float(wrap(a)))
    end = start + math.degrees(b - a)
    return f"{round(start, 1) + 0.0:.1f}° → {round(end, 1) + 0.0:.1f}°"


def _motion_caption(view: Mapping[str, Any]) -> str:
    frames = view.get("frames")
    if not frames:
        return "no motion"
    of = f" of {frames['steps']} steps" if frames.get("steps") else ""
    return escape(f"{frames['source']}: {len(frames['pose'])} frames{of}")


def embedded_json(obj: Any) -> str:
    """Strict JSON text that is safe inside a ``<script>`` element: ``<``, ``>`` and ``&`` are
    written as ``\\u`` escapes, so no text of the data can close the element or open a comment."""
    text = dumps(obj, compact=True)
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def render(report: Mapping[str, Any], view: Mapping[str, Any]) -> str:
    """The page's HTML text from the report and its :func:`page_data` (to which it adds the page frame
    of the drawing, :func:`page_frame`, for the script)."""
    curves, pub_curves = _curves(view)
    box = _bounds(view, [*curves, *pub_curves])
    view = {**view, "frame": page_frame(box)}
    task = report.get("task") or {}
    name = str(task.get("name") or "run")
    units = f" ({escape(str(task['units']))})" if task.get("units") else ""
    rows, attrs = _target_rows(report, view)
    head = ["target", f"position error{units}", "angle error", "transmission angle",
            f"crank angle at {view['pivot']}", "circuit", "branch", "reached in MuJoCo",
            "distance to the simulated motion"]
    targets = (_table(head, rows, attrs=attrs, table_id="targets") if rows
               else "<p>no closest poses (the four-bar does not assemble)</p>")
    has_pub = bool(report.get("published"))
    comparison = _table(["", "this run", "published"] if has_pub else ["", "this run"],
                        [list(r) if has_pub else list(r[:2]) for r in _errors_rows(report)])
    synthesis = report.get("synthesis") or {}
    files = (report.get("files") or {}).values()
    slider = view.get("slider") or {"lo": -math.pi, "hi": math.pi}
    body = Template(_template("body.html")).substitute(
        name=escape(name), units=units, verdict=_verdict(report),
        figures=_figures(view, curves, pub_curves, box), targets=targets,
        linkage=_linkage(report, view), comparison=comparison,
        chart=residual_chart(synthesis.get("history")) or "<p>no history</p>",
        dynamics=_dynamics_section(report, view),
        synthesis=escape(f"{synthesis.get('status', '—')}, {synthesis.get('starts', '—')} starts, seed "
                         f"{synthesis.get('seed', '—')}"),
        slider_lo=repr(math.degrees(slider["lo"])), slider_hi=repr(math.degrees(slider["hi"])),
        bands=_slider_bands(view), motion=_motion_caption(view),
        files=" · ".join(f'<a href="{escape(str(f))}">{escape(str(f))}</a>' for f in files),
        footer=escape(f"fourbar {report.get('version', '')} · run time "
                      f"{_fmt((report.get('timings') or {}).get('total'), '.1f', ' s')}"),
        disabled="" if view.get("fourbar") and view["closest"] else "disabled")
    data = embedded_json({"report": report, "view": view})
    tail = (f'<script type="application/json" id="fourbar-data">{data}</script>\n'
            f"<script>\n{_template('report.js')}</script>")
    return _page(f"fourbar · {name} · {report.get('status') or 'unknown'}", body, tail)


def _page(title: str, body: str, tail: str = "") -> str:
    """A whole HTML document: ``title`` (plain text), ``body`` and ``tail`` (HTML), the inline style."""
    return Template(_template("page.html")).substitute(title=escape(title), style=_template("report.css"),
                                                      body=body, tail=tail)


def write_page(path: str | os.PathLike[str], report: Mapping[str, Any], task: Task, fourbar: FourBar | None,
               trajectory: Trajectory | None = None, dynamics: Any = None) -> int:
    """Write the page of a run to ``path`` (UTF-8); returns its size in bytes. ``dynamics``: the run's
    :class:`pipeline.dynamics.DynamicsResult`, whose torque the page plots."""
    text = render(report, page_data(report, task, fourbar, trajectory, dynamics))
    raw = text.encode("utf-8")
    with open(path, "wb") as fh:
        fh.write(raw)
    return len(raw)


# --- a batch's index ---------------------------------------------------------------------------------
def write_index(path: str | os.PathLike[str], rows: Sequence[Mapping[str, Any]], *,
                title: str = "fourbar batch",
                earlier: Sequence[tuple[str, Sequence[Mapping[str, Any]]]] = ()) -> str:
    """The ``index.html`` of a batch: one row per task (``rows``: the fields of
    :class:`pipeline.batch.BatchRow`), its name linked to ``run_dir/report.html`` (relative to the
    index's folder) when the run directory has one; then ``earlier`` batches into the same folder,
    each ``(title, rows)``, newest first (a second batch no longer hides the first's runs). Written
    whole or not at all. Returns ``path``."""
    base = os.path.dirname(os.path.abspath(path))
    sections = [f'<section id="batch">{_batch_table(rows, base, "runs")}</section>']
    for k, (heading, old) in enumerate(earlier):
        sections.append(f'<section class="earlier"><h2>{escape(heading)}</h2>'
                        f"{_batch_table(old, base, f'runs-{k + 1}')}</section>")
    more = f"; {len(earlier)} earlier batch(es) in this folder below" if earlier else ""
    text = _page(title, f"<header><h1>{escape(title)}</h1><p>{len(rows)} runs; click a task for its "
                        f"report{more}.</p></header>\n<main>{''.join(sections)}</main>")
    from .paths import write_atomically

    write_atomically(path, text)
    return os.fspath(path)


def _batch_table(rows: Sequence[Mapping[str, Any]], base: str, table_id: str) -> str:
    head = ["task", "status", "position RMS (task units)", "position max (task units)", "angle max",
            "Grashof", "defects", "MuJoCo verdict", "seconds", "reason"]
    body = []
    for r in rows:
        name = escape(str(r.get("name") or r.get("task") or ""))
        run_dir = str(r.get("run_dir") or "")
        page = os.path.join(run_dir, PAGE_FILE) if run_dir else ""
        if page and os.path.exists(page):
            rel = os.path.relpath(os.path.abspath(page), base).replace(os.sep, "/")
            name = f'<a href="{escape(rel)}">{name}</a>'
        st = escape(str(r.get("status") or ""))
        css = "-".join(st.split())  # ("bad input": one class name)
        body.append([name, f'<span class="status status-{css}">{st}</span>',
                     _fmt(r.get("position_rms"), ".3g"), _fmt(r.get("position_max"), ".3g"),
                     _fmt(r.get("angle_max_deg"), ".3g", "°"), _fmt(r.get("grashof") or None),
                     _fmt(r.get("defects") or None), _fmt(r.get("verdict") or None),
                     _fmt(r.get("seconds"), ".1f"), _fmt(r.get("reason") or None)])
    return _table(head, body, table_id=table_id)
