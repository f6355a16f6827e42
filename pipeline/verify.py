"""Physics verification of a four-bar for a task (SPEC §7): does the MuJoCo-driven crank meet every
closest pose on the one simulated circuit?

Procedure (``shared/notes/mujoco.md`` §4–6):

1. **Assembly.** The model is drawn at the first target's closest pose (its crank angle φ0 and sign σ0;
   a first target exactly at a dead point, on both branches, takes the branch of the next target on
   its circuit), clamped to the swept range.
2. **Main sweep** (:func:`pipeline.simulate.simulate`): a full turn, or dead point to dead point short
   of the dead-point zone (folding distance ``DEAD_POINT_STOP · size``).
3. **Dead-point zone.** A target whose closest crank angle lies between a stop and its dead point is
   checked by a short extra simulation: assembled on the simulated branch at the stop, the crank is
   driven on to the target's crank angle and held. Near the dead point the soft loop leaves the
   linkage up to ``fuzz`` (the largest crank-chart deviation of that run) from its branch: where the
   two branches' configurations at the target's crank angle are closer than ``JUNCTION_FACTOR · fuzz``
   the target is *at the dead point* (on both branches as far as the run can tell) and is reached
   within ``fuzz``; otherwise only the part of the run still on the simulated branch counts, so a pose
   of the other branch near the dead point is missed by the branch separation.
4. **Accuracy.** The simulated coupler pose is compared at every step with the analytic configuration
   (:func:`pipeline.fourbar.configuration`) at the *simulated* crank angle and sign (for extensions:
   with the nearest pose of the analytic motion, since the crank chart magnifies the gap there). The
   tolerance is ``TOL_FACTOR ×`` the larger of that deviation and the loop gap, plus ``CHORD_FACTOR ×``
   the chord error of the sampled polyline (a bound on the interpolation error).
5. **Reached** means the metric distance from the closest pose to the simulated polyline (segments
   between consecutive steps, in the metric's Euclidean embedding) is within that tolerance. The
   simulated circuit and branch of a target are those of the nearest simulated configuration.
6. **Health.** No MuJoCo warning (BADQACC …), finite state, no change of assembly sign during the
   sweep (a circuit or branch jump), loop gap ≤ ``GAP_FOLD_RATIO`` × the folding margin δ of the swept
   range (else the run cannot tell circuits apart: "near change point"), the deviation small against
   the linkage, and no crank stall (it ends where it was commanded to: a full turn, or back at φ0).
7. **Verdict.** Unhealthy → ``"inconclusive"``; all targets reached (and, for an ordered task, met in
   order along the simulated motion) → ``"verified"``; otherwise ``"defect"``. The analytic labels of
   :func:`pipeline.circuits.defects` are reported beside the simulated ones, with every disagreement.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .circuits import assembly, check_inputs, cyclically_ordered, defects, loop_parameter
from .closest import ClosestPoses, closest_poses
from .errors import InputError
from .fourbar import (
    FourBar,
    circuit_of,
    configuration,
    crank_interval_cosines,
    crank_turns_fully,
    grashof,
    loops,
    sigma_of,
)
from .metric import Metric
from .mjcf import ModelError, build_mjcf, write_mjcf
from .paths import output_file
from .se2 import Array
from .simulate import DEAD_POINT_STOP, DEFAULT_STEPS, crank_stops, simulate
from .trajectory import Trajectory

#: The reach tolerance is this multiple of the measured simulation error (the larger of the deviation
#: from the analytic motion and the loop gap, in metric units) ...
TOL_FACTOR = 10.0
#: ... plus this multiple of the polyline's chord error (a deterministic bound, not a noisy measurement)
CHORD_FACTOR = 2.0
#: ... and never below this fraction of the linkage size (in metric units, ``√M · size``).
TOL_FLOOR = 1e-9
#: Linkage sizes (its longest link, task length units) over which the MuJoCo model behaves alike
#: (measured: the Hsieh thesis linkage scaled to sizes 3e-6 … 3e7 gives the same verdict and its
#: numbers scaled; at 1e-6 or 1e8 its sweep jumps branches: some of MuJoCo's tolerances are absolute).
#: An inconclusive verdict outside says so.
MODEL_SIZES = (3e-6, 3e7)
#: Health: the loop gap must stay below this fraction of the folding margin δ of the swept range.
GAP_FOLD_RATIO = 0.1
#: Health: the simulated coupler poses must stay this close to the analytic motion (nearest pose at
#: any crank angle; metric distance over √M · size).
DEVIATION_LIMIT = 1e-3
#: Health: the crank must end within this angle (rad) of its commanded end (a full turn, or back at
#: the start of a rocking sweep), else it stalled.
STALL_TOL = 1e-2
#: A dead-point-zone target whose two branch configurations are closer than this multiple of the
#: simulation's resolution there is "at the dead point" (branches not distinguishable).
JUNCTION_FACTOR = 2.0
#: Fraction of the main sweep spent holding its last angle, so the drive's lag (about speed × solref)
#: settles before the stall check.
END_DWELL = 0.02
#: Steps of each dead-point-zone extension, and the fraction of them spent holding the target angle.
EXTENSION_STEPS = 200
#: Bounds of a sweep's ``steps`` and ``stop`` (:func:`verify`): a sweep of fewer steps does not move
#: the crank (its tolerance would come from a motion that never happened), one of more would not fit
#: in memory; ``stop`` is a fraction of the linkage's size.
MIN_STEPS = 2
MAX_STEPS = 1_000_000
MAX_STOP = 0.5
EXTENSION_DWELL = 0.3


@dataclass(eq=False)
class Verification:
    """The result of :func:`verify`; :meth:`to_json` gives the ``simulation`` object of
    ``fourbar check --simulate``. ``trajectory`` (main sweep) and ``mjcf`` (model text) are kept for
    the MCAP log."""

    verdict: str
    reason: str
    per_target: list[dict[str, Any]]
    max_gap: float
    steps: int
    circuit_consistent: bool
    health: dict[str, Any]
    tolerance: float
    start: dict[str, Any]
    analytic: dict[str, Any]
    disagreements: list[dict[str, Any]]
    order_consistent: bool | None = None
    trajectory: Trajectory | None = field(default=None, repr=False)
    mjcf: str = field(default="", repr=False)
    extensions: list[Trajectory] = field(default_factory=list, repr=False)

    @property
    def verified(self) -> bool:
        return self.verdict == "verified"

    def to_json(self) -> dict[str, Any]:
        """Plain JSON: ``verdict``, ``verified``, ``reason``, ``per_target``, ``max_gap``, ``steps``,
        ``circuit_consistent``, ``order_consistent``, ``tolerance``, ``health``, ``start``,
        ``analytic``, ``disagreements``."""
        return _plain({
            "verdict": self.verdict,
            "verified": self.verified,
            "reason": self.reason,
            "per_target": self.per_target,
            "max_gap": self.max_gap,
            "steps": self.steps,
            "circuit_consistent": self.circuit_consistent,
            "order_consistent": self.order_consistent,
            "tolerance": self.tolerance,
            "health": self.health,
            "start": self.start,
            "analytic": self.analytic,
            "disagreements": self.disagreements,
        })


def _plain(obj: Any) -> Any:
    """Strict JSON values: non-finite floats become ``None`` (JSON has no NaN or infinity)."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


# --- measurements on a trajectory ----------------------------------------------------------------
def simulated_labels(fourbar: FourBar, traj: Trajectory) -> tuple[Array, Array, Array]:
    """Per step: assembly sign σ (from the simulated pins), circuit and branch (0: σ > 0, 1: σ < 0 on
    a rocking crank; 0 when it turns fully). Shapes ``(T,)``."""
    A0, B0 = (complex(*p) for p in fourbar.ground)
    A = A0 + fourbar.crank * np.exp(1j * traj.joint_angles[:, 0])
    B = B0 + fourbar.follower * np.exp(1j * traj.joint_angles[:, 2])
    sig = sigma_of(fourbar, A, B)
    circ = circuit_of(fourbar, traj.crank_angle, np.where(sig == 0, 1.0, sig))
    branch = np.zeros(len(sig), dtype=int) if crank_turns_fully(fourbar) else np.where(sig < 0, 1, 0)
    return sig, circ, branch


def _size_hint(size: float) -> str:
    """For an inconclusive verdict: a note when the linkage's size is outside :data:`MODEL_SIZES`."""
    lo, hi = MODEL_SIZES
    if lo <= size <= hi:
        return ""
    return (f" (the linkage is {size:.3g} long; MuJoCo models it alike from {lo:g} to {hi:g}: give the "
            "task in length units that bring it into that range)")


def deviation(fourbar: FourBar, metric: Metric, traj: Trajectory, sigma: Array) -> Array:
    """Metric distance ``(T,)`` of each simulated coupler pose from the analytic configuration at the
    simulated crank angle and sign; NaN where the analytic linkage does not assemble there."""
    cfg = configuration(fourbar, traj.crank_angle, sigma)
    return np.linalg.norm(metric.embed(traj.coupler_pose) - metric.embed(cfg.pose), axis=-1)


def chord_error(fourbar: FourBar, metric: Metric, crank: Array, sigma: float) -> float:
    """Largest distance between the analytic motion at the midpoints of consecutive crank angles
    ``crank (T,)`` and the straight segments between the analytic poses at those angles (metric
    embedding): the error of treating the sampled motion as a polyline."""
    if len(crank) < 2:
        return 0.0
    mid = 0.5 * (crank[1:] + crank[:-1])
    y = metric.embed(configuration(fourbar, crank, sigma).pose)
    ym = metric.embed(configuration(fourbar, mid, sigma).pose)
    err = np.linalg.norm(ym - 0.5 * (y[1:] + y[:-1]), axis=-1)
    return float(np.nanmax(err)) if np.any(np.isfinite(err)) else 0.0


def nearest_on_polyline(points: Array, targets: Array) -> tuple[Array, Array]:
    """Distance from each target ``(n, D)`` to the polyline through ``points (T, D)``, and the index of
    the nearer end of the nearest segment. Returns ``(distance (n,), index (n,))``."""
    if len(points) == 1:
        d = np.linalg.norm(targets - points[0], axis=-1)
        return d, np.zeros(len(targets), dtype=int)
    P, D = points[:-1], np.diff(points, axis=0)  # (S, D)
    dd = np.maximum((D * D).sum(-1), 1e-300)
    rel = targets[:, None, :] - P[None]  # (n, S, D)
    t = np.clip((rel * D[None]).sum(-1) / dd, 0.0, 1.0)
    dist = np.linalg.norm(rel - t[..., None] * D[None], axis=-1)
    seg = np.argmin(dist, axis=1)
    rows = np.arange(len(targets))
    return dist[rows, seg], seg + (t[rows, seg] > 0.5)


def folding_distance(fourbar: FourBar, crank: Array) -> Array:
    """``min(e − |h − ρ2|, h + ρ2 − e)`` with ``e = |A(φ) − B0|`` at crank angles ``(T,)``: the loop
    violation needed to cross to the other assembly (notes §1, §5)."""
    A0, B0 = (complex(*p) for p in fourbar.ground)
    e = np.abs(A0 + fourbar.crank * np.exp(1j * np.asarray(crank)) - B0)
    h, r2 = fourbar.coupler_length, fourbar.follower
    return np.minimum(e - abs(h - r2), h + r2 - e)


#: A target this far (rad) past the fold point itself still counts as at the fold.
FOLD_SLACK = 1e-9


def _beyond_fold(fourbar: FourBar, lo: float, hi: float, phi: float) -> bool:
    """For a crank that turns fully and is swept between the stops ``[lo, hi]`` short of its folds
    (:func:`pipeline.simulate.crank_stops`): whether crank angle ``phi`` (outside them, unwrapped about
    them) lies past the fold beyond the nearer stop. The folds are at ``γ + kπ`` (``γ`` the direction
    of B0 from A0), where ``|A − B0|`` is extreme; a target between a stop and its fold is in the fold
    zone, reached by driving on into it as into a dead-point zone."""
    gamma = crank_interval_cosines(fourbar)[0]
    if phi > hi:
        return phi > gamma + math.ceil((hi - gamma) / math.pi) * math.pi + FOLD_SLACK
    return phi < gamma + math.floor((lo - gamma) / math.pi) * math.pi - FOLD_SLACK


# --- the verification --------------------------------------------------------------------------
def _start(fourbar: FourBar, closest: ClosestPoses, at_dead: list[bool], stop: float
           ) -> tuple[float, float, int]:
    """Start crank angle, sign and circuit: the first target's, clamped to the stops of a rocking
    crank. A first target at a dead point (``at_dead[0]``: on both branches) takes the branch of the
    next target on its circuit that is not."""
    phi0 = float(closest.crank_angle[0])
    circ0 = int(closest.circuit[0])
    sig0 = float(closest.sigma[0])
    if at_dead[0] or sig0 == 0:
        for j in range(1, len(closest.sigma)):
            if int(closest.circuit[j]) == circ0 and closest.sigma[j] != 0 and not at_dead[j]:
                sig0 = float(closest.sigma[j])
                break
    stops = crank_stops(fourbar, phi0, stop=stop)
    if stops is not None:
        lo, hi, phi0 = stops
        phi0 = min(max(phi0, lo), hi)
    return phi0, (1.0 if sig0 >= 0 else -1.0), circ0


def verify(
    fourbar: FourBar,
    task: Any,
    *,
    closest: ClosestPoses | None = None,
    mjcf_path: str | os.PathLike[str] | None = None,
    steps: int = DEFAULT_STEPS,
    stop: float = DEAD_POINT_STOP,
    progress: Callable[[str], None] | None = None,
) -> Verification:
    """Verify ``fourbar`` against ``task`` (a :class:`pipeline.task.Task`: ``poses``, ``metric``,
    ``ordered``) by a MuJoCo sweep of its crank (module doc). ``closest`` defaults to
    :func:`pipeline.closest.closest_poses`; ``mjcf_path`` receives the model text; ``steps`` (from
    :data:`MIN_STEPS` to :data:`MAX_STEPS`) and ``stop`` (a fraction of the linkage's size, below
    :data:`MAX_STOP`) shape the sweep (:func:`pipeline.simulate.simulate`). Arguments of another kind
    raise :class:`InputError` naming the argument."""
    check_inputs(fourbar, task, closest)
    if (isinstance(steps, bool) or not isinstance(steps, (int, np.integer))
            or not MIN_STEPS <= steps <= MAX_STEPS):
        raise InputError("steps", f"must be a whole number from {MIN_STEPS} to {MAX_STEPS}, not {steps!r}")
    if isinstance(stop, bool) or not isinstance(stop, (int, float)) or not 0.0 < stop < MAX_STOP:
        raise InputError("stop", f"must be a number above 0 and below {MAX_STOP:g}, not {stop!r}")
    if mjcf_path is not None:
        output_file(mjcf_path, "mjcf_path")
    metric: Metric = task.metric
    poses = np.asarray(task.poses, dtype=float)
    ordered = bool(getattr(task, "ordered", False))
    if closest is None:
        closest = closest_poses(fourbar, poses, metric)
    analytic = defects(fourbar, closest, ordered)
    asm = assembly(fourbar, closest)
    n = len(poses)
    size_m = math.sqrt(metric.mass) * fourbar.size  # a length in metric units
    if not asm.assembled or not fourbar.is_finite():
        # nothing to simulate; the analytic labels cannot be judged either (never from NaN)
        analytic_json: dict[str, Any] = {
            "grashof": str(grashof(fourbar)), "circuit": [None] * n, "branches": [[]] * n,
            "defects": {"circuit": None, "branch": None, "order": None},
            "verdict": "not assembled", "assembly": asm.to_json()}
        return Verification("inconclusive", f"the four-bar {asm.describe()}; nothing to simulate",
                            [], 0.0, 0, False, {"assembles": False}, 0.0, {}, analytic_json, [])
    analytic_json = {
        "grashof": str(grashof(fourbar)),
        "circuit": [int(c) for c in analytic.circuit],
        "branches": [sorted(b) for b in analytic.branches],
        "defects": {"circuit": analytic.circuit_defect, "branch": analytic.branch_defect,
                    "order": analytic.order_defect},
        "verdict": "defect" if analytic.any else "verified",
    }

    phi0, sig0, circ0 = _start(fourbar, closest, [len(b) == 2 for b in analytic.branches], stop)
    if progress is not None:
        progress(f"verify: building the model at crank angle {math.degrees(phi0):.3f}°, σ = {sig0:+.0f}")
    try:
        xml = build_mjcf(fourbar, phi0, sig0, feature_points=metric.points)
        if mjcf_path is not None:
            write_mjcf(mjcf_path, xml)
        traj = simulate(fourbar, phi0, sig0, steps=steps, xml=xml, stop=stop, dwell=END_DWELL,
                        progress=progress)
    except ModelError as e:  # a degenerate four-bar MuJoCo cannot model: nothing was simulated
        why = " ".join(str(e).split())[:300]
        return Verification("inconclusive", f"MuJoCo cannot build a model of this four-bar ({why})"
                            + _size_hint(fourbar.size),
                            [], 0.0, 0, False, {"model": False, "problems": [why]}, 0.0, {}, analytic_json,
                            [])
    full = crank_turns_fully(fourbar)

    sig, circ, branch = simulated_labels(fourbar, traj)
    sig_ref = np.where(sig == 0, sig0, sig)
    dev = deviation(fourbar, metric, traj, sig_ref)
    chord = chord_error(fourbar, metric, traj.crank_angle, sig0)
    finite = bool(np.all(np.isfinite(traj.coupler_pose)) and np.all(np.isfinite(traj.gap)))
    dev_max = float(np.nanmax(dev)) if np.any(np.isfinite(dev)) else math.inf
    # the health check's measure: the distance from the analytic motion (its nearest pose, at any crank
    # angle). Near a dead point the pose is a steep function of the crank angle, and the deviation at
    # the simulated angle magnifies the loop's small crank lag into a pose error the motion does not
    # have: a rocking crank swept to its dead-point stop deviated 1.1e-3 of the size there (over the
    # limit, inconclusive) while on the motion to 1.7e-5. The reach tolerance keeps the deviation, up
    # to that limit (below).
    off = closest_poses(fourbar, traj.coupler_pose, metric).distance if finite else dev
    off_max = float(np.nanmax(off)) if np.any(np.isfinite(off)) else math.inf
    sqrt_m = math.sqrt(metric.mass)

    def tolerance(dev_max: float, gap_max: float, chord: float) -> float:
        return TOL_FACTOR * max(dev_max, sqrt_m * gap_max) + CHORD_FACTOR * chord + TOL_FLOOR * size_m

    # the deviation at the simulated angle counts up to the health limit: a lag beyond it is a lag along
    # the motion (health bounds the distance from it), and left unbounded it would widen the tolerance
    # until closest poses on another circuit counted as reached
    tol = tolerance(min(dev_max, DEVIATION_LIMIT * size_m), traj.max_gap, chord)
    delta = float(np.min(folding_distance(fourbar, traj.crank_angle)))
    flips = int(np.count_nonzero(np.diff(np.sign(sig_ref)) != 0))
    target_end = float(traj.info["waypoints"][-1])
    stalled = abs(float(traj.crank_angle[-1]) - target_end) > STALL_TOL
    problems = []
    if traj.warnings:
        problems.append(f"MuJoCo warnings {traj.warnings}")
    if not finite:
        problems.append("non-finite state")
    if flips:
        problems.append(f"the assembly sign changed {flips} times during the sweep (circuit or branch jump)")
    if traj.max_gap > GAP_FOLD_RATIO * delta:
        problems.append(f"near change point: loop gap {traj.max_gap:.3g} > {GAP_FOLD_RATIO:g} × folding "
                        f"margin {delta:.3g}, the run cannot tell the circuits apart")
    if not off_max <= DEVIATION_LIMIT * size_m:
        problems.append(f"the simulated motion is {off_max:.3g} off the analytic one")
    if stalled:
        problems.append(f"crank stall: ended at {math.degrees(traj.crank_angle[-1]):.2f}°, commanded "
                        f"{math.degrees(target_end):.2f}°")
    health = {
        "warnings": dict(traj.warnings),
        "finite": finite,
        "sign_changes": flips,
        "max_gap": traj.max_gap,
        "folding_margin": delta,
        "gap_over_margin": traj.max_gap / delta if delta > 0 else math.inf,
        "max_deviation": dev_max,
        "max_off_motion": off_max,
        "chord_error": chord,
        "max_lag": traj.info["max_lag"],
        "stalled": stalled,
        "crank_turns_fully": full,
        "problems": problems,
    }

    # nearest simulated configuration of every closest pose
    y = metric.embed(closest.pose)
    ys = metric.embed(traj.coupler_pose)
    dist, idx = nearest_on_polyline(ys, y)
    stops = crank_stops(fourbar, phi0, stop=stop)  # (None: a full turn clear of any fold)
    extensions: list[Trajectory] = []
    rows: list[dict[str, Any]] = []
    sim_u = np.full(n, np.nan)
    sim_circ = circ[idx].copy()
    sim_branch = branch[idx].copy()
    sim_sig = sig_ref[idx].copy()
    tol_j = np.full(n, tol)
    zone = np.zeros(n, dtype=bool)
    junction = np.zeros(n, dtype=bool)
    source: list[tuple[str, int, float, float]] = [  # (trajectory, step, time, crank angle)
        ("main", int(k), float(traj.time[k]), float(traj.crank_angle[k])) for k in idx]
    across: list[int] = []  # targets beyond a fold of a crank that turns fully (a change point)
    for j in range(n):
        if stops is None or int(closest.circuit[j]) != circ0:
            continue
        lo, hi, _ = stops
        mid = 0.5 * (lo + hi)  # unwrap about the interval's middle (it may span more than π)
        pj = mid + math.remainder(float(closest.crank_angle[j]) - mid, 2.0 * math.pi)
        if lo <= pj <= hi:
            continue
        if full and _beyond_fold(fourbar, lo, hi, pj):
            across.append(j)  # past the point where the circuits touch: either may follow
            continue
        zone[j] = True  # in a dead-point (or fold) zone of the simulated circuit: drive on into it
        s0 = hi if pj > hi else lo
        ext = simulate(fourbar, s0, sig0, steps=EXTENSION_STEPS, stop=stop, waypoints=[s0, pj],
                       dwell=EXTENSION_DWELL)
        extensions.append(ext)
        esig, ecirc, ebranch = simulated_labels(fourbar, ext)
        eref = np.where(esig == 0, sig0, esig)
        # near a dead point the pose is a steep function of the crank angle, so the deviation at the
        # simulated crank angle magnifies the loop gap; the distance to the analytic motion (nearest
        # point, any crank angle) is the accuracy that matters for "reached"
        edev = closest_poses(fourbar, ext.coupler_pose, metric).distance
        etol = tolerance(float(np.nanmax(edev)) if np.any(np.isfinite(edev)) else math.inf, ext.max_gap,
                         chord_error(fourbar, metric, ext.crank_angle, sig0))
        if ext.warnings or not np.all(np.isfinite(ext.coupler_pose)):
            problems.append(f"dead-point extension for target {j}: warnings {ext.warnings}")
        # At the dead point the two branches meet, and near it the soft loop leaves the linkage up to
        # the gap-magnified crank-chart deviation `fuzz` from its own branch's configuration at the
        # simulated crank angle (it does not settle there: the loop Jacobian is singular). Where the
        # two branches' configurations at the target's crank angle are closer than JUNCTION_FACTOR ×
        # fuzz, the run cannot tell them apart: the target is "at the dead point", reached within fuzz.
        e_emb = metric.embed(ext.coupler_pose)
        own = metric.embed(configuration(fourbar, ext.crank_angle, sig0).pose)
        other = metric.embed(configuration(fourbar, ext.crank_angle, -sig0).pose)
        d_own = np.linalg.norm(e_emb - own, axis=-1)
        d_other = np.linalg.norm(e_emb - other, axis=-1)
        fuzz = float(np.nanmax(d_own)) if np.any(np.isfinite(d_own)) else math.inf
        both = metric.embed(configuration(fourbar, np.array([pj, pj]), np.array([sig0, -sig0])).pose)
        separation = float(np.linalg.norm(both[0] - both[1]))
        at_dead = not separation > JUNCTION_FACTOR * fuzz
        if at_dead:
            etol = max(etol, fuzz)
        junction[j] = at_dead
        # Otherwise only the part still on the simulated branch counts (which branch it continues on
        # after the dead point is random, notes P12): a step has left the branch when it is nearer the
        # other branch's configuration at its crank angle than its own, the two farther apart than
        # the tolerance.
        left = (d_other < d_own) & (np.linalg.norm(own - other, axis=-1) > etol)
        flip = np.nonzero(left)[0]
        keep = int(flip[0]) if len(flip) else ext.steps
        ed, ei = nearest_on_polyline(e_emb[:max(keep, 1)], y[j:j + 1])
        if ed[0] < dist[j]:
            dist[j] = ed[0]
            k = int(ei[0])
            sim_circ[j], sim_branch[j], sim_sig[j] = ecirc[k], ebranch[k], eref[k]
            tol_j[j] = max(etol, tol)
            source[j] = (f"extension {len(extensions) - 1}", k, float(ext.time[k]), float(ext.crank_angle[k]))
            sim_u[j] = _loop_u(fourbar, float(ext.crank_angle[k]), float(eref[k]))
    if across:
        problems.append(f"targets {across} lie beyond a fold (change point) of the crank's turn, where "
                        "the two circuits touch and the motion may go on along either: the simulation "
                        "cannot say which the linkage would take")
    reached = dist <= tol_j
    for j in range(n):
        k = int(idx[j])
        if not zone[j] or np.isnan(sim_u[j]):
            sim_u[j] = _loop_u(fourbar, float(traj.crank_angle[k]), float(sig_ref[k]))
        bs = sorted(analytic.branches[j])
        expected = int(analytic.circuit[j]) == circ0 and (full or (0 if sig0 > 0 else 1) in bs)
        rows.append({
            "target": j,
            "reached": bool(reached[j]),
            "distance": float(dist[j]),
            "tolerance": float(tol_j[j]),
            "trajectory": source[j][0],
            "step": source[j][1],
            "time": source[j][2],
            "crank_angle_deg": math.degrees(source[j][3]),
            "circuit": int(sim_circ[j]),
            "branch": int(sim_branch[j]),
            "sigma": float(sim_sig[j]),
            "dead_point_zone": bool(zone[j]),
            "at_dead_point": bool(junction[j]),
            "analytic_circuit": int(analytic.circuit[j]),
            "analytic_branches": bs,
            "analytic_reachable": bool(expected),
        })
    disagreements = [
        {"target": r["target"], "simulated_reached": r["reached"],
         "analytic_reachable": r["analytic_reachable"],
         "simulated_circuit": r["circuit"], "analytic_circuit": r["analytic_circuit"],
         "distance": r["distance"], "tolerance": r["tolerance"]}
        for r in rows if r["reached"] != r["analytic_reachable"]
        or (r["reached"] and r["circuit"] != r["analytic_circuit"])
    ]
    circuit_consistent = bool(all(r["circuit"] == circ0 for r in rows if r["reached"])
                              and np.all(circ == circ0))
    order_ok: bool | None = None
    if ordered and bool(np.all(reached)):
        order_ok = cyclically_ordered(sim_u)[0]

    missed = [j for j in range(n) if not reached[j]]
    if problems:
        verdict, reason = "inconclusive", "; ".join(problems) + _size_hint(fourbar.size)
    elif missed:
        worst = ", ".join(f"{j} ({dist[j]:.3g} > {tol_j[j]:.3g})" for j in missed[:6])
        verdict = "defect"
        where = "circuit" if full else "branch"
        reason = (f"{len(missed)} of {n} targets not reached on the simulated {where} "
                  f"(circuit {circ0}{'' if full else f', σ = {sig0:+.0f}'}): {worst}")
    elif order_ok is False:
        verdict, reason = "defect", "all targets reached, but not in the task's order along the motion"
    else:
        verdict = "verified"
        reason = (f"all {n} targets reached on circuit {circ0} within {float(np.max(tol_j)):.3g}; "
                  f"max gap {traj.max_gap:.3g}, folding margin {delta:.3g}")
    start = {"crank_angle": phi0, "crank_angle_deg": math.degrees(phi0), "sigma": sig0, "circuit": circ0,
             "waypoints_deg": [math.degrees(w) for w in traj.info["waypoints"]],
             "extensions": len(extensions)}
    return Verification(
        verdict=verdict, reason=reason, per_target=rows, max_gap=traj.max_gap, steps=traj.steps,
        circuit_consistent=circuit_consistent, health=health, tolerance=tol, start=start,
        analytic=analytic_json, disagreements=disagreements, order_consistent=order_ok,
        trajectory=traj, mjcf=xml, extensions=extensions,
    )


def _loop_u(fourbar: FourBar, crank: float, sigma: float) -> float:
    """Loop parameter of a simulated configuration on its circuit (for the order check)."""
    lp = loops(fourbar)
    c = int(circuit_of(fourbar, crank, sigma))
    if c < 0:
        return math.nan
    return float(loop_parameter(lp[c], crank, sigma))
