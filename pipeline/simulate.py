"""MuJoCo drives the crank of a four-bar through its range and records the motion (SPEC §7).

The sweep (``shared/notes/mujoco.md`` §3–4, §6):

* A crank that turns fully makes one turn, φ0 → φ0 + 2π. A rocking crank goes from φ0 to its upper
  dead point, back to the lower one and back to φ0, stopping short of each dead point where the
  *folding distance* ``min(e − |h − ρ2|, h + ρ2 − e)`` (e = |A − B0|) has fallen to
  ``DEAD_POINT_STOP · size``: the crank cannot pass a dead point, and the branch it would continue on
  after reaching it is random (pitfall P12), so it never touches it.
* The drive is the joint equality ``drive`` whose ``polycoef[0]`` is rewritten before every step
  (the most accurate drive measured), following a smooth trapezoidal profile per segment (velocity
  ramps of ``RAMP_FRACTION`` with continuous acceleration): never a setpoint step. ``eq_data`` is reset
  here (pitfall P6), the state starts from the keyframe (P2), positions are read after
  ``mj_kinematics`` (P7), and MuJoCo's warning counters are returned (P10: BADQACC auto-resets);
  its warning texts go to ``info["messages"]``, not to stdout.

State is read through named bindings (``data.joint("crank")``, ``data.site("B_coupler")``, …).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator

import mujoco
import numpy as np
from numpy.typing import ArrayLike

from .errors import InputError
from .fourbar import FourBar, crank_interval_cosines, crank_turns_fully, loops
from .mjcf import COUPLER, CRANK, DRIVE, FOLLOWER, START, build_mjcf, compile_model
from .se2 import Array
from .trajectory import BODIES, Trajectory

#: Steps of a sweep by default (4 s at the template's 2 ms).
DEFAULT_STEPS = 2000
#: A rocking crank stops where the folding distance is this fraction of the linkage size.
DEAD_POINT_STOP = 2e-3
#: A crank angle this far (rad) outside its interval still counts as in it (rounding at a dead point).
INTERVAL_SLACK = 1e-6
#: The model's start crank angle and the sweep's first angle must agree to this (rad).
START_MISMATCH_TOL = 1e-9
#: Fraction of each segment spent accelerating (and as much decelerating).
RAMP_FRACTION = 0.15


def _profile(tau: Array, f: float = RAMP_FRACTION) -> Array:
    """Normalised position ``s(τ)`` of a smooth trapezoidal velocity profile, ``τ, s ∈ [0, 1]``.

    Velocity ``∝ g``: g rises as smoothstep ``3u² − 2u³`` over ``τ ∈ [0, f]``, stays 1, falls
    symmetrically over ``[1 − f, 1]``; acceleration is continuous and zero at both ends.
    """
    tau = np.clip(np.asarray(tau, dtype=float), 0.0, 1.0)
    area = 1.0 - f

    def ramp(u: Array) -> Array:  # ∫_0^u (3v² − 2v³) dv
        return u**3 - 0.5 * u**4

    up = f * ramp(np.minimum(tau, f) / f)
    mid = np.clip(tau - f, 0.0, 1.0 - 2.0 * f)
    down_u = np.clip((tau - (1.0 - f)) / f, 0.0, 1.0)
    # the falling ramp: f ∫_0^u g(1 − v) dv = f (R(1) − R(1 − u))
    down = f * (0.5 - ramp(1.0 - down_u))
    return (up + mid + down) / area


def sweep_waypoints(fourbar: FourBar, crank_angle: float, *, stop: float = DEAD_POINT_STOP) -> Array:
    """Crank angles (unwrapped, radians) the sweep passes through in order, ``(k,)``.

    Full turn: ``[φ0, φ0 + 2π]``. Rocking: ``[φ0, φ_hi, φ_lo, φ0]`` with φ_hi, φ_lo the stops short of
    the dead points of the interval that holds φ0 (module doc); so too for a full turn that passes a
    fold (change point), between the stops short of it (:func:`crank_stops`). Empty if the four-bar
    does not move.
    """
    lp = loops(fourbar)
    if not lp:
        return np.zeros(0)
    if lp[0].kind == "full" and crank_stops(fourbar, crank_angle, stop=stop) is None:
        return np.array([crank_angle, crank_angle + 2.0 * math.pi])
    lo_hi = crank_stops(fourbar, crank_angle, stop=stop)
    if lo_hi is None:
        return np.zeros(0)
    lo, hi, phi0 = lo_hi
    return np.array([phi0, max(hi, phi0), min(lo, phi0), phi0])


def crank_stops(fourbar: FourBar, crank_angle: float, *, stop: float = DEAD_POINT_STOP
                ) -> tuple[float, float, float] | None:
    """``(φ_lo, φ_hi, φ0)`` for a rocking crank: the stop angles short of the dead points of the
    crank interval holding φ0 (within ``INTERVAL_SLACK``), unwrapped around φ0; for a crank that turns
    fully past a change point (or within the stop of one: a parallelogram, a kite), the stops short of
    its folds (:func:`_fold_stops`). ``None`` if the crank turns fully and never comes that near a
    fold, or φ0 is in no interval."""
    lp = loops(fourbar)
    gamma, c_lo, c_hi = crank_interval_cosines(fourbar)
    g, r1 = fourbar.ground_length, fourbar.crank
    h, r2 = fourbar.coupler_length, fourbar.follower
    dist = stop * fourbar.size
    if lp and lp[0].kind == "full":
        return _fold_stops(fourbar, crank_angle, gamma, dist)
    if not lp or lp[0].kind != "rock":
        return None
    # the interval holding φ0, or the nearest one (a closest pose may sit a rounding error past a
    # dead point)
    lo_ = min(lp, key=lambda x: abs(math.remainder(crank_angle - x.start, 2.0 * math.pi)) - x.half)
    off = math.remainder(crank_angle - lo_.start, 2.0 * math.pi)
    if abs(off) > lo_.half + INTERVAL_SLACK:
        return None
    mid = crank_angle - off
    # the dead points are where e = h + r2 (extended) or e = |h − r2| (folded); the folding
    # distance falls to `dist` at e = h + r2 − dist, or e = |h − r2| + dist
    ends = []
    for sgn in (-1.0, 1.0):
        edge = mid + sgn * lo_.half  # the dead point
        e_dead = math.sqrt(max(g * g + r1 * r1 - 2 * g * r1 * math.cos(edge - gamma), 0.0))
        e_stop = e_dead - dist if abs(e_dead - (h + r2)) < abs(e_dead - abs(h - r2)) else e_dead + dist
        c = (g * g + r1 * r1 - e_stop * e_stop) / (2 * g * r1)
        c = min(max(c, -1.0), 1.0)
        # the crank angle nearest the dead point, inside the interval, with cos(φ − γ) = c
        base = math.acos(c)
        cands = [gamma + base, gamma - base]
        cands = [mid + math.remainder(x - mid, 2.0 * math.pi) for x in cands]
        inside = [x for x in cands if abs(x - mid) <= lo_.half + 1e-12]
        x = min(inside or cands, key=lambda v: abs(v - edge))
        # never past the midpoint (a very short interval)
        ends.append(x if sgn * (x - mid) > 0 else mid)
    return ends[0], ends[1], crank_angle


def _fold_stops(fourbar: FourBar, crank_angle: float, gamma: float, dist: float
                ) -> tuple[float, float, float] | None:
    """For a crank that turns fully: the stops short of the folds (change points) around φ0, as for a
    rocking crank's dead points. The motion folds where ``e = |A − B0|`` reaches ``|h − ρ2|`` or
    ``h + ρ2``; ``e`` grows with ``|φ − γ|`` (``γ`` the direction of B0 from A0) from ``|g − ρ1|`` to
    ``g + ρ1``, so the crank keeps ``dist`` of folding distance where ``β_lo ≤ |φ − γ| ≤ β_hi``
    (``cos β = (g² + ρ1² − e_stop²) / 2gρ1``). Through a fold MuJoCo's soft loop may take either
    circuit (they touch there), so a sweep through it cannot tell them apart. ``None`` where the
    motion never comes within ``dist`` of a fold."""
    g, r1 = fourbar.ground_length, fourbar.crank
    h, r2 = fourbar.coupler_length, fourbar.follower

    def angle_at(e: float) -> float:
        return math.acos(min(max((g * g + r1 * r1 - e * e) / (2.0 * g * r1), -1.0), 1.0))

    b_lo = angle_at(abs(h - r2) + dist) if abs(g - r1) - abs(h - r2) < dist else 0.0
    b_hi = angle_at(h + r2 - dist) if (h + r2) - (g + r1) < dist else math.pi
    if b_lo <= 0.0 and b_hi >= math.pi or not b_lo < b_hi:
        return None
    off = math.remainder(crank_angle - gamma, 2.0 * math.pi)  # φ0 from γ, in (−π, π]
    if b_hi >= math.pi:  # one fold, at γ: the interval is the rest of the circle
        lo, hi = b_lo, 2.0 * math.pi - b_lo
        off = off % (2.0 * math.pi)
    elif b_lo <= 0.0:  # one fold, at γ + π
        lo, hi = -b_hi, b_hi
    else:  # two folds: the side of γ that holds φ0
        lo, hi = (b_lo, b_hi) if off >= 0.0 else (-b_hi, -b_lo)
    base = crank_angle - off  # γ on φ0's own turn
    return base + lo, base + hi, crank_angle


def command(waypoints: Array, steps: int, timestep: float, dwell: float = 0.0) -> tuple[Array, Array]:
    """The crank command at every step: ``(time (steps + 1,), angle (steps + 1,))``.

    Each segment between waypoints gets a number of steps proportional to its angle and the smooth
    trapezoidal profile of :func:`_profile`; the last ``dwell`` fraction of the steps holds the final
    angle (so the crank's lag behind the command settles).
    """
    seg = np.abs(np.diff(waypoints))
    t = np.arange(steps + 1) * timestep
    total = float(seg.sum())
    if total <= 0.0 or steps <= 0:
        return t, np.full(steps + 1, float(waypoints[0]) if len(waypoints) else 0.0)
    moving = (1.0 - min(max(dwell, 0.0), 0.9)) * steps * timestep
    bounds = np.concatenate([[0.0], np.cumsum(seg) / total]) * moving
    angle = np.full(steps + 1, float(waypoints[-1]))
    for k in range(len(seg)):
        t0, t1 = bounds[k], bounds[k + 1]
        sel = (t >= t0) & (t <= t1)
        if t1 > t0:
            s = _profile((t[sel] - t0) / (t1 - t0))
            angle[sel] = waypoints[k] + (waypoints[k + 1] - waypoints[k]) * s
    return t, angle


@contextlib.contextmanager
def _collect_warnings(messages: list[str]) -> Iterator[None]:
    """Route MuJoCo's warning texts into ``messages`` instead of stdout and ``MUJOCO_LOG.TXT``
    (library code never prints); the previous handler is restored afterwards."""
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(messages.append)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)


def _warnings(data: mujoco.MjData) -> dict[str, int]:
    """MuJoCo's warning counters that fired, by name (``BADQACC``, ``CNSTRFULL`` …)."""
    out: dict[str, int] = {}
    for name, w in mujoco.mjtWarning.__members__.items():
        if name == "mjNWARNING":
            continue
        n = int(data.warning[int(w)].number)
        if n:
            out[name.removeprefix("mjWARN_")] = n
    return out


def simulate(
    fourbar: FourBar,
    crank_angle: float,
    sigma: float,
    *,
    steps: int = DEFAULT_STEPS,
    xml: str | None = None,
    stop: float = DEAD_POINT_STOP,
    waypoints: ArrayLike | None = None,
    dwell: float = 0.0,
    integrator: str | None = None,
    progress: Callable[[str], None] | None = None,
) -> Trajectory:
    """Drive the crank of ``fourbar`` through its range, starting assembled at ``(crank_angle, sigma)``.

    ``xml``: the model text (default :func:`pipeline.mjcf.build_mjcf` of the same assembly). Records
    ``steps + 1`` rows (the start, then after every step): see :class:`Trajectory`. The crank angle
    is unwrapped (continuous). ``waypoints (k,)`` replaces the sweep of :func:`sweep_waypoints` (its
    first entry should be ``crank_angle``); the last ``dwell`` fraction of the steps holds the last
    waypoint. ``integrator`` (``"RK4"``, ``"implicitfast"``, …) overrides the template's. ``info``
    (plain JSON values) holds the waypoints, the crank's largest and final lag behind the command, the
    sweep kind and MuJoCo's warning texts.
    """
    if xml is None:
        xml = build_mjcf(fourbar, crank_angle, sigma)
    model = compile_model(xml)
    if integrator is not None:
        names = {k.removeprefix("mjINT_").lower(): v for k, v in mujoco.mjtIntegrator.__members__.items()}
        if integrator.lower() not in names:
            raise InputError("integrator", f"unknown integrator {integrator!r}; choose from "
                             f"{', '.join(names)}")
        model.opt.integrator = names[integrator.lower()]
    data = mujoco.MjData(model)
    dt = float(model.opt.timestep)
    if waypoints is None:
        waypoints = sweep_waypoints(fourbar, crank_angle, stop=stop)
    waypoints = np.asarray(waypoints, dtype=float)
    if len(waypoints) == 0:
        waypoints = np.array([crank_angle, crank_angle])
    t_cmd, theta_cmd = command(waypoints, steps, dt, dwell)

    mujoco.mj_resetDataKeyframe(model, data, model.key(START).id)
    drive = model.equality(DRIVE).data  # view of eq_data: polycoef, a model field (pitfall P6)
    q0 = float(model.qpos0[model.joint(CRANK).qposadr[0]])  # the joint equality is relative to qpos0
    drive[:] = 0.0
    start = float(data.joint(CRANK).qpos[0])
    if abs(start - float(waypoints[0])) > START_MISMATCH_TOL:
        # the command would begin with a setpoint step (notes P6, P9)
        raise InputError("xml", f"the model starts at crank angle {start!r}, not at the sweep's first "
                         f"angle {float(waypoints[0])!r}; build it for the same assembly")
    drive[0] = start - q0
    mujoco.mj_forward(model, data)

    # rows are whole-array copies (cheap); the columns are picked afterwards by the ids that the
    # named bindings give, so no index is written by hand
    n = steps + 1
    qpos = np.empty((n, model.nq))
    xpos = np.empty((n, model.nbody, 3))
    xquat = np.empty((n, model.nbody, 4))
    sites = np.empty((n, model.nsite, 3))
    times = np.empty(n)
    # the views stay valid for the life of `data`; fetching them once saves a binding call per step
    v_qpos, v_xpos, v_xquat, v_site = data.qpos, data.xpos, data.xquat, data.site_xpos
    qpos[0], xpos[0], xquat[0], sites[0] = v_qpos, v_xpos, v_xquat, v_site
    times[0] = data.time
    report_every = max(1, steps // 4)
    reference = (theta_cmd - q0).tolist()
    step, kinematics = mujoco.mj_step, mujoco.mj_kinematics
    messages: list[str] = []
    with _collect_warnings(messages):
        for k in range(1, n):
            drive[0] = reference[k]
            step(model, data)
            kinematics(model, data)  # xpos is otherwise from the pre-step qpos (P7)
            qpos[k] = v_qpos
            xpos[k] = v_xpos
            xquat[k] = v_xquat
            sites[k] = v_site
            times[k] = data.time  # (an auto-reset on BADQACC would show here as well)
            if progress is not None and k % report_every == 0:
                progress(f"simulate: step {k}/{steps}")
    drive[0] = 0.0

    q = qpos[:, [int(model.joint(name).qposadr[0]) for name in (CRANK, COUPLER, FOLLOWER)]]
    body_ids = [model.body(name).id for name in BODIES]
    pos, quat = xpos[:, body_ids], xquat[:, body_ids]
    bc, bf = sites[:, model.site("B_coupler").id], sites[:, model.site("B_follower").id]
    coupler = BODIES.index(COUPLER)
    cq = quat[:, coupler]
    pose = np.column_stack([pos[:, coupler, 0], pos[:, coupler, 1],
                            2.0 * np.arctan2(cq[:, 3], cq[:, 0])])
    pose[:, 2] = np.angle(np.exp(1j * pose[:, 2]))
    lag = theta_cmd - q[:, 0]
    info = {
        "kind": "full" if crank_turns_fully(fourbar) else "rock",
        "waypoints": waypoints.tolist(),
        "max_lag": float(np.max(np.abs(lag))),
        "final_lag": float(abs(lag[-1])),
        "dead_point_stop": stop,
        "integrator": mujoco.mjtIntegrator(int(model.opt.integrator)).name,
        "duration": float(t_cmd[-1]),
        "messages": messages[:20],
    }
    return Trajectory(
        time=times,
        crank_angle=q[:, 0].copy(),
        joint_angles=q,
        coupler_pose=pose,
        gap=np.linalg.norm(bc - bf, axis=1),
        body_pos=pos,
        body_quat=quat,
        timestep=dt,
        warnings=_warnings(data),
        info=info,
    )
