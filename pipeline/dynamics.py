"""What it takes to drive the four-bar: crank torque and pin loads from MuJoCo (SPEC §6c).

Masses (:func:`mass_model`, from a task's ``dynamics`` block, :class:`pipeline.task.DynamicsSpec`).
Every link is a uniform rectangular bar between its two pins, section ``w × t``: length ``L``, mass
``m = ρ w t L``, centre mid-way, moment of inertia ``m (L² + w²) / 12`` about the hinge axis through
the centre (the full 3-D box tensor is written to the model; only its zz entry acts in the plane). The
coupler is the bar A–B plus the payload (mass ``m_p`` at ``payload.center`` of the coupler frame, inertia
``I_p`` about it), combined by the parallel-axis theorem. The model is built in metres
(``task.units`` converts), so every number is SI.

Working range (:func:`working_range`): a crank that turns fully makes one whole turn from the first
target's crank angle; a rocking crank goes from the first to the last target's crank angle on the
branch that holds most closest poses (an ordered task: in the task's order; otherwise the span of
those closest poses; the others are listed in the range's ``note``), never closer to a dead point
than :data:`pipeline.simulate.DEAD_POINT_STOP`. The direction is the one that meets an ordered task's
targets in order (:func:`pipeline.circuits.defects`), otherwise
counter-clockwise. (Issue 11's drivable arc will supply the range; this is the stand-in.)

The drive (:func:`simulate_dynamics`). Constant speed needs a reference that moves *continuously*,
also inside a Runge–Kutta step: rewriting the drive's ``eq_data`` once per step makes a staircase, and
the constraint force read at a step boundary would carry the stair's spring force. So the model gets a
motor: a flywheel body hinged at A0 whose inertia is :data:`MOTOR_INERTIA_RATIO` times the linkage's,
coupled to the crank by the joint equality ``drive`` (``crank − φ0 = motor − φ0``). Both start at the
analytic velocities of the constant-speed motion, so the coupling starts satisfied; the flywheel's
speed then changes by the torque impulse over its inertia (reported: ``speed_drift``). MuJoCo's soft
loop leaves out the curvature term of the constraint acceleration and settles into a small following
error a few time constants after the start, so :data:`PREROLL_STEPS` lead-in steps before the range
are simulated and dropped. The step is the range's duration over at least :data:`MIN_STEPS` (at
most 2 ms, whole nanoseconds); the equalities' time constant is 4 steps (``SOLREF_TIMESTEPS``): the
error against virtual work shrinks with its square (measured 1.3 % at 0.004 s, 0.08 % at 0.001 s on
the thesis' linkage). A rocking crank's range that starts near its dead-point stop leaves room for
fewer lead-in steps, and the start transient there is large (the accelerations grow towards the dead
point): on the Hsieh poses 0–4 in a 20° drivable arc, 39 lead-in steps of 2000 left MuJoCo's torque
60 % off virtual work at the first reported step, 26 % low at the peak. So the sweep is judged: its
torque must agree with virtual work within :data:`VIRTUAL_WORK_TOL` of the peak at every reported
step; a sweep that misses is run again with twice the steps (a shorter step: a shorter time constant,
a smaller following error and more lead-in steps in the same room), at most :data:`MAX_REFINEMENTS`
times (that case: 1.07 % at 4000 steps, 0.43 % at 8000), and one that still misses is ``failed``.
Per step, after
``mj_forward`` and ``mj_rnePostConstraint`` at the step's own state:

* **torque**: the drive row's ``efc_force`` (the generalized force of the joint equality on the crank
  hinge, counter-clockwise positive), reported positive when it drives the crank in its direction of
  motion; **power** ``τ_ccw · ω``;
* **pin forces** (force on the outer link, world x–y, N): A0 and B0 from ``cfrc_int`` of the crank and
  follower bodies (the wrench the ground passes through the hinge to the body's subtree; its force part
  does not depend on the reference point), A from ``cfrc_int`` of the coupler (crank → coupler), B from
  the ``efc_force`` of the ``loop`` connect (follower → coupler at site ``B_coupler``).

Check (:func:`virtual_work_torque`): the analytic inverse dynamics by virtual work,
``τ ω = dT/dt − P_gravity`` (SPEC §6c), with the velocities and accelerations of the closed-form
position solution (:func:`kinematics`). Its largest difference from MuJoCo's torque, over the peak, is
reported as ``virtual_work.max_error_over_peak``.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from .circuits import defects
from .closest import ClosestPoses
from .fourbar import FourBar, configuration, loops
from .mjcf import COUPLER, CRANK, DRIVE, FOLLOWER, LOOP, START, Inertial, build_mjcf, compile_model
from .se2 import Array
from .simulate import DEAD_POINT_STOP, crank_stops
from .trajectory import PINS

#: Fewest steps of a dynamics sweep; the step is at most :data:`MAX_TIMESTEP` (the template's 2 ms).
MIN_STEPS = 2000
MAX_TIMESTEP = 0.002
#: The motor flywheel's inertia over the linkage's (Σ m L² + I of the links and payload about A0 and
#: B0): large enough that the speed does not change (drift about peak torque × duration / inertia).
MOTOR_INERTIA_RATIO = 1e6
#: Steps simulated before the working range and dropped: MuJoCo's soft loop leaves out the curvature
#: term J̇q̇ of its constraint acceleration, so the loop settles into a small following error over a
#: few time constants (SOLREF_TIMESTEPS steps each) after the start; 60 steps are 15 of them.
PREROLL_STEPS = 60
#: MuJoCo's torque agrees with the virtual-work torque at every reported step within this fraction
#: of the peak torque, or the sweep is refined and at last failed (the bound of the issue that asked
#: for the dynamics: 1 % of the peak at every step).
VIRTUAL_WORK_TOL = 0.01
#: Times a sweep that misses :data:`VIRTUAL_WORK_TOL` is run again with twice the steps (so at most
#: 2⁴ = 16 times the first sweep's steps).
MAX_REFINEMENTS = 4
#: No sweep is refined beyond this many steps (each step is kept: about 0.75 kB): a slow crank's first
#: sweep is already long (a whole turn at 0.1 rpm in 2 ms steps is 300 000), and 16 times that took
#: minutes and gigabytes; such a sweep that misses the bound is failed at once.
MAX_REFINED_STEPS = 400_000
#: The peak torque the agreement is measured against is at least this fraction of the linkage's own
#: torque scale (inertia × ω² + weight × size, :attr:`MassModel.torque_scale`): a balanced linkage
#: needs next to no torque, and its rounding noise over its peak says nothing.
TORQUE_SCALE_FLOOR = 1e-3
#: Health: the loop-closure gap must stay below this fraction of the linkage size, else the forces
#: are not those of the linkage (very light links under a heavy payload let MuJoCo's soft loop open).
GAP_LIMIT = 1e-3
#: A working range shorter than this (rad) is no range: nothing to simulate.
MIN_RANGE = 1e-3
#: A speed (rad/s) below this is zero (virtual work divides by ω).
MIN_SPEED = 1e-12
#: The x, y force entries of a spatial force in MuJoCo's ``[rotation(3), translation(3)]`` layout
#: (``cfrc_int``).
FORCE_XY = slice(3, 5)
#: The report keys the sweep measures: ``null`` (every number inside them) in the object of a failed
#: sweep, whose numbers are not the linkage's; its setting (range, steps, masses) and ``reason`` stay.
MEASURED_KEYS = ("torque_peak_Nm", "torque_peak_crank_angle_deg", "torque_max_Nm", "torque_min_Nm",
                 "torque_rms_Nm", "power_peak_W", "power_peak_crank_angle_deg", "power_max_W", "pin_peak_N",
                 "pin_peak_crank_angle_deg", "virtual_work", "health")
#: Columns of ``dynamics.csv``.
CSV_COLUMNS = ("time_s", "crank_angle_deg", "crank_speed_rad_s", "torque_Nm", "power_W", "pin_A0_N",
               "pin_A_N", "pin_B_N", "pin_B0_N")


# --- masses -----------------------------------------------------------------------------------------
def bar_tensor(mass: float, length: float, width: float, thickness: float, angle: float) -> Array:
    """Inertia tensor ``(3, 3)`` about its centre of a uniform box ``length × width × thickness`` whose
    long side lies at ``angle`` in the x–y plane (thickness along z)."""
    d = mass / 12.0 * np.array([width**2 + thickness**2, length**2 + thickness**2, length**2 + width**2])
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return R @ np.diag(d) @ R.T


def _shift(mass: float, offset: Array) -> Array:
    """Parallel-axis term ``m (|d|² E − d dᵀ)`` ``(3, 3)`` for an offset ``(2,)`` in the plane."""
    d = np.array([offset[0], offset[1], 0.0])
    return mass * (float(d @ d) * np.eye(3) - np.outer(d, d))


@dataclass(frozen=True, eq=False)
class MassModel:
    """The four-bar in metres (``fourbar``) and the mass properties of its three moving bodies in the
    MJCF body frames (``inertials``: crank frame at A0 along A0→A; the coupler frame of the task; the
    follower frame at B0 along B0→B), ``gravity (2,)`` m/s² (zeros for none), ``metres`` the task's
    length unit in m. ``links`` is the report's table."""

    fourbar: FourBar
    inertials: dict[str, Inertial]
    gravity: Array
    metres: float
    links: dict[str, dict[str, Any]]

    @property
    def inertia_scale(self) -> float:
        """``Σ (m L² + I_zz)`` over the bodies (kg·m²): the linkage's inertia, for the motor's."""
        L = self.fourbar.size
        return float(sum(b.mass * L * L + b.izz for b in self.inertials.values()))

    def torque_scale(self, omega: float) -> float:
        """N·m: ``inertia_scale · ω² + Σ m · |g| · size``, what driving the linkage at ``omega``
        (rad/s) takes in order of magnitude."""
        weight = sum(b.mass for b in self.inertials.values()) * float(np.hypot(*self.gravity))
        return self.inertia_scale * omega * omega + weight * self.fourbar.size


def mass_model(fourbar: FourBar, spec: Any) -> MassModel:
    """Mass properties of ``fourbar`` (task length units) under ``spec`` (a
    :class:`pipeline.task.DynamicsSpec`): bars of ``spec.section`` and ``spec.density`` between the pins,
    the payload on the coupler (module doc)."""
    s = float(spec.metres)
    fb = FourBar(np.asarray(fourbar.ground) * s, np.asarray(fourbar.coupler) * s, fourbar.crank * s,
                 fourbar.follower * s)
    w, t = spec.section
    rho = spec.density
    inertials: dict[str, Inertial] = {}
    links: dict[str, dict[str, Any]] = {}
    for name, length in ((CRANK, fb.crank), (FOLLOWER, fb.follower)):
        m = rho * w * t * length
        tensor = bar_tensor(m, length, w, t, 0.0)
        inertials[name] = Inertial(m, (0.5 * length, 0.0), _tuple(tensor))
        links[name] = {"length_m": length, "mass_kg": m, "center_m": [0.5 * length, 0.0],
                       "inertia_kg_m2": float(tensor[2, 2])}
    a, b = (np.asarray(p, dtype=float) for p in fb.coupler)
    h = fb.coupler_length
    m_bar = rho * w * t * h
    c_bar = 0.5 * (a + b)
    t_bar = bar_tensor(m_bar, h, w, t, math.atan2(b[1] - a[1], b[0] - a[0]))
    m_p = float(spec.payload_mass)
    c_p = np.asarray(spec.payload_center, dtype=float) * s
    i_p = float(spec.payload_inertia)
    t_p = np.diag([0.5 * i_p, 0.5 * i_p, i_p])  # a flat payload: I_xx + I_yy = I_zz
    m_c = m_bar + m_p
    com = (m_bar * c_bar + m_p * c_p) / m_c
    t_c = t_bar + _shift(m_bar, c_bar - com) + t_p + _shift(m_p, c_p - com)
    inertials[COUPLER] = Inertial(m_c, (float(com[0]), float(com[1])), _tuple(t_c))
    links[COUPLER] = {"length_m": h, "mass_kg": m_c, "center_m": com.tolist(),
                      "inertia_kg_m2": float(t_c[2, 2]), "bar_mass_kg": m_bar,
                      "bar_inertia_kg_m2": float(t_bar[2, 2]), "payload_mass_kg": m_p,
                      "payload_center_m": c_p.tolist(), "payload_inertia_kg_m2": i_p,
                      "frame": "the task's coupler frame, in m"}
    g = np.zeros(2) if spec.gravity is None else np.asarray(spec.gravity, dtype=float)
    return MassModel(fourbar=fb, inertials=inertials, gravity=g, metres=s, links=links)


def _tuple(t: Array) -> tuple[tuple[float, float, float], ...]:
    return tuple((float(r[0]), float(r[1]), float(r[2])) for r in t)


# --- the working range --------------------------------------------------------------------------------
@dataclass(frozen=True)
class WorkingRange:
    """Where the crank is driven: from ``start`` to ``end`` (rad, unwrapped; ``end − start`` has the
    sign of ``direction``, +1 counter-clockwise) on assembly sign ``sigma``; ``full`` for a whole turn;
    ``targets`` the targets it covers, ``note`` what was chosen and why."""

    start: float
    end: float
    sigma: float
    direction: int
    full: bool
    targets: list[int]
    note: str

    @property
    def span(self) -> float:
        return abs(self.end - self.start)


def working_range(fourbar: FourBar, closest: ClosestPoses, ordered: bool, *,
                  stop: float = DEAD_POINT_STOP) -> WorkingRange | None:
    """The working range of ``fourbar`` for its closest poses (module doc); ``None`` if it does not
    assemble or the range is shorter than :data:`MIN_RANGE`."""
    lp = loops(fourbar)
    if not lp or not closest.assembled:
        return None
    d = defects(fourbar, closest, ordered)
    phi = np.asarray(closest.crank_angle, dtype=float)
    sig = np.asarray(closest.sigma, dtype=float)
    circ = np.asarray(closest.circuit, dtype=int)
    at_dead = [len(b) == 2 or s == 0 for b, s in zip(d.branches, sig, strict=True)]
    full = lp[0].kind == "full"
    # the branch (rocking crank) or circuit holding the most targets; a tie goes to the first target's
    labels = [(int(circ[j]), 0.0 if full else (1.0 if sig[j] >= 0 else -1.0)) for j in range(len(phi))
              if not at_dead[j]] or [(int(circ[0]), 1.0)]
    best = max(labels, key=lambda lab: (labels.count(lab), -labels.index(lab)))
    ref = next(j for j in range(len(phi)) if int(circ[j]) == best[0] and (full or at_dead[j]
                                                                        or sig[j] * best[1] > 0))
    sigma = (1.0 if sig[ref] >= 0 else -1.0) if full else (best[1] or 1.0)
    members = [j for j in range(len(phi)) if circ[j] == circ[ref]
               and (full or at_dead[j] or sig[j] == sigma)]
    in_order = bool(ordered and d.direction != 0)
    left_out = sorted(set(range(len(phi))) - set(members))
    where = "circuit" if full else "branch"
    note = f"targets {left_out} are not on the driven {where}" if left_out else ""
    if full:
        direction = int(d.direction) if in_order else 1
        start = float(phi[members[0]])
        return WorkingRange(start, start + 2.0 * math.pi * direction, sigma, direction, True, members,
                            note or "a whole turn from the first target")
    stops = crank_stops(fourbar, float(phi[members[0]]), stop=stop)
    if stops is None:
        return None
    lo, hi, _ = stops
    mid = 0.5 * (lo + hi)  # unwrap about the interval's middle (it may span more than π)
    pj = np.array([mid + math.remainder(float(phi[j]) - mid, 2.0 * math.pi) for j in members])
    pj = np.clip(pj, lo, hi)
    if in_order and pj[-1] != pj[0]:
        start, end = float(pj[0]), float(pj[-1])
        how = "from the first to the last target, in the task's order"
    else:
        start, end = float(pj.min()), float(pj.max())
        how = "the span of the closest poses, counter-clockwise"
    if abs(end - start) < MIN_RANGE:
        return None
    return WorkingRange(start, end, sigma, 1 if end > start else -1, False, members,
                        how + (f"; {note}" if note else ""))


# --- analytic kinematics and inverse dynamics ------------------------------------------------------------
def _cross(p: Array, q: Array) -> Array:
    return np.imag(np.conj(p) * q)


@dataclass(frozen=True, eq=False)
class Kinematics:
    """The constant-speed motion at crank angles ``phi (T,)`` (complex numbers are world x + iy):
    pins ``A``, ``B``; link angles ``angle (T, 3)`` (crank φ, coupler θ, follower ψ), their rates
    ``rate (T, 3)`` and accelerations ``accel (T, 3)``; centres of mass ``com``, their velocities
    ``com_vel`` and accelerations ``com_acc`` (each ``(T, 3)`` complex, links in the order crank,
    coupler, follower)."""

    phi: Array
    A: Array
    B: Array
    angle: Array
    rate: Array
    accel: Array
    com: Array
    com_vel: Array
    com_acc: Array


def kinematics(mm: MassModel, phi: Array, sigma: float, omega: float) -> Kinematics:
    """Velocity and acceleration analysis at crank angles ``phi (T,)``, sign ``sigma``, crank speed
    ``omega`` (rad/s, counter-clockwise positive; crank acceleration 0), by differentiating the loop
    closure ``(A − A0) + (B − A) = (B0 + (B − B0))`` of the closed-form solution
    (:func:`pipeline.fourbar.configuration`) once and twice in time."""
    fb = mm.fourbar
    phi = np.asarray(phi, dtype=float)
    cfg = configuration(fb, phi, sigma)
    A0, B0 = complex(*fb.ground[0]), complex(*fb.ground[1])
    uA, uc, uf = cfg.A - A0, cfg.B - cfg.A, cfg.B - B0
    w1 = np.full(phi.shape, float(omega))
    den = _cross(uc, uf)
    # ω_c uc − ω_f uf = −ω uA, the velocity of the loop; then the accelerations likewise
    rv = -w1 * uA
    wc, wf = _cross(rv, uf) / den, _cross(rv, uc) / den
    ra = -1j * (w1**2 * uA + wc**2 * uc - wf**2 * uf)
    ac, af = _cross(ra, uf) / den, _cross(ra, uc) / den
    theta = cfg.pose[..., 2]
    ang = np.stack([phi, theta, np.angle(uf)], axis=-1)
    rate = np.stack([w1, wc, wf], axis=-1)
    acc = np.stack([np.zeros_like(phi), ac, af], axis=-1)
    c = {k: complex(*v.center) for k, v in mm.inertials.items()}
    a_pin = complex(*fb.coupler[0])
    # centres: crank A0 + e^{iφ} c; coupler A + e^{iθ}(c − a); follower B0 + e^{iψ} c
    r_cr = np.exp(1j * phi) * c[CRANK]
    r_co = np.exp(1j * theta) * (c[COUPLER] - a_pin)
    r_fo = np.exp(1j * ang[..., 2]) * c[FOLLOWER]
    vA, aA = 1j * w1 * uA, -(w1**2) * uA
    com = np.stack([A0 + r_cr, cfg.A + r_co, B0 + r_fo], axis=-1)
    vel = np.stack([1j * w1 * r_cr, vA + 1j * wc * r_co, 1j * wf * r_fo], axis=-1)
    accel = np.stack([-(w1**2) * r_cr, aA + (1j * ac - wc**2) * r_co, (1j * af - wf**2) * r_fo], axis=-1)
    return Kinematics(phi, cfg.A, cfg.B, ang, rate, acc, com, vel, accel)


def virtual_work_torque(mm: MassModel, phi: Array, sigma: float, omega: float) -> Array:
    """The crank torque ``(T,)`` (N·m, counter-clockwise positive) that turns the crank at constant
    speed ``omega`` at crank angles ``phi (T,)``, by virtual work (SPEC §6c):
    ``τ ω = dT/dt − P_g``, ``dT/dt = Σ m v·a + I ω̇ ω``, ``P_g = Σ m g·v``."""
    if abs(omega) < MIN_SPEED:
        raise ValueError("virtual work needs a non-zero crank speed")
    k = kinematics(mm, phi, sigma, omega)
    m = np.array([mm.inertials[n].mass for n in (CRANK, COUPLER, FOLLOWER)])
    izz = np.array([mm.inertials[n].izz for n in (CRANK, COUPLER, FOLLOWER)])
    g = complex(*mm.gravity)
    dT = np.sum(m * np.real(np.conj(k.com_vel) * k.com_acc) + izz * k.rate * k.accel, axis=-1)
    pg = np.sum(m * np.real(np.conj(g) * k.com_vel), axis=-1)
    return (dT - pg) / omega


# --- the MuJoCo sweep -----------------------------------------------------------------------------------
@dataclass(eq=False)
class DynamicsResult:
    """Per step ``k`` (``T`` rows): ``time (T,)`` s, ``crank_angle (T,)`` rad (unwrapped, world angle
    of A0→A), ``crank_speed (T,)`` rad/s (counter-clockwise positive), ``torque (T,)`` N·m (positive
    when it drives the crank in its direction of motion), ``power (T,)`` W, ``pin_forces (T, 4, 2)`` N
    (on the outer link, world x–y, pins :data:`PINS`), ``virtual_work (T,)`` the analytic torque at
    the simulated crank angles (same sign convention); the setting (``range``, ``mass``, ``omega``,
    ``rpm``, ``timestep``), MuJoCo's ``warnings``, the loop ``gap (T,)`` m, ``status`` (``"ok"`` or
    ``"failed"``) and ``reason``."""

    time: Array
    crank_angle: Array
    crank_speed: Array
    torque: Array
    power: Array
    pin_forces: Array
    virtual_work: Array
    gap: Array
    range: WorkingRange
    mass: MassModel
    omega: float
    rpm: float
    timestep: float
    lead_in: int = 0
    warnings: dict[str, int] = field(default_factory=dict)
    status: str = "ok"
    reason: str = ""
    mjcf: str = field(default="", repr=False)

    @property
    def steps(self) -> int:
        return int(len(self.time))

    @property
    def pin_loads(self) -> Array:
        """``(T, 4)`` magnitudes of the pin forces, N."""
        return np.linalg.norm(self.pin_forces, axis=-1)

    def to_json(self) -> dict[str, Any]:
        """The report's ``dynamics`` object (README): peaks and where, RMS, the masses used, the
        agreement with virtual work, health. Non-finite numbers become ``None``, and so does every
        number of :data:`MEASURED_KEYS` of a failed sweep (but MuJoCo's ``health.warnings``, the
        diagnosis)."""
        deg = _wrap_deg(self.crank_angle)

        def peak(x: Array) -> tuple[float | None, float | None]:
            if not len(x) or not np.any(np.isfinite(x)):
                return None, None
            k = int(np.nanargmax(np.abs(x)))
            return float(x[k]), float(deg[k])

        tq, tq_at = peak(self.torque)
        pw, pw_at = peak(self.power)
        loads = self.pin_loads
        pins = {p: peak(loads[:, i]) for i, p in enumerate(PINS)}
        err = np.abs(self.torque - self.virtual_work)
        ref = float(np.nanmax(np.abs(self.torque))) if np.any(np.isfinite(self.torque)) else math.nan
        err_max = _nanfn(np.nanmax, err)
        r = self.range
        out = {
            "status": self.status,
            "reason": self.reason,
            "units": {"torque": "N·m", "power": "W", "force": "N", "angle": "deg", "speed": "rad/s",
                      "mass": "kg", "length": "m", "inertia": "kg·m²", "time": "s"},
            "rpm": self.rpm,
            "crank_speed_rad_s": self.omega,
            "direction": "counter-clockwise" if r.direction > 0 else "clockwise",
            "working_range": {"start_deg": _wrap_deg(r.start), "end_deg": _wrap_deg(r.end),
                              "swept_deg": math.degrees(r.span), "full_turn": r.full,
                              "sigma": r.sigma, "targets": r.targets, "note": r.note},
            "steps": self.steps,
            "lead_in_steps": self.lead_in,
            "timestep_s": self.timestep,
            "duration_s": float(self.time[-1] - self.time[0]) if self.steps else 0.0,
            "torque_peak_Nm": tq,
            "torque_peak_crank_angle_deg": tq_at,
            "torque_max_Nm": _nanfn(np.nanmax, self.torque),
            "torque_min_Nm": _nanfn(np.nanmin, self.torque),
            "torque_rms_Nm": _nanfn(lambda x: np.sqrt(np.nanmean(x * x)), self.torque),
            "power_peak_W": pw,
            "power_peak_crank_angle_deg": pw_at,
            "power_max_W": _nanfn(np.nanmax, self.power),
            "pin_peak_N": {p: v[0] for p, v in pins.items()},
            "pin_peak_crank_angle_deg": {p: v[1] for p, v in pins.items()},
            "links": self.mass.links,
            "gravity_m_s2": self.mass.gravity.tolist(),
            "virtual_work": {
                "max_error_Nm": err_max,
                "max_error_over_peak": err_max / ref if err_max is not None and ref > 0 else None,
            },
            "health": {"warnings": dict(self.warnings), "max_gap_m": _nanfn(np.nanmax, self.gap),
                       "speed_drift_rad_s": _nanfn(lambda x: np.nanmax(np.abs(x - self.omega)),
                                                   self.crank_speed)},
        }
        if self.status != "ok":
            out.update({k: _nulls(out[k]) for k in MEASURED_KEYS})
            out["health"]["warnings"] = dict(self.warnings)
        return _finite(out)

    def write_csv(self, path: str | os.PathLike[str]) -> None:
        """``dynamics.csv``: one row per step, columns :data:`CSV_COLUMNS` (angles wrapped to
        (−180°, 180°], pin loads as magnitudes; a non-finite value is written empty)."""
        loads = self.pin_loads
        cols = np.column_stack([self.time, _wrap_deg(self.crank_angle), self.crank_speed, self.torque,
                                self.power, loads])
        with open(os.fspath(path), "w", encoding="utf-8", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(CSV_COLUMNS)
            for row in cols.tolist():
                w.writerow(["" if not math.isfinite(v) else repr(v) for v in row])


def _wrap_deg(x: Any) -> Any:
    """Degrees wrapped to (−180, 180] (arrays or floats)."""
    d = np.degrees(np.angle(np.exp(1j * np.asarray(x, dtype=float))))
    d = np.where(d == -180.0, 180.0, d)
    return float(d) if np.ndim(d) == 0 else d


def _nanfn(fn: Callable[[Array], Any], x: Array) -> float | None:
    x = np.asarray(x, dtype=float)
    if not len(x) or not np.any(np.isfinite(x)):
        return None
    return float(fn(x[np.isfinite(x)]))


def _nulls(obj: Any) -> Any:
    """``obj`` with every value ``None`` (a dict keeps its keys, so the object keeps its shape)."""
    return {k: _nulls(v) for k, v in obj.items()} if isinstance(obj, dict) else None


def _finite(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def simulate_dynamics(fourbar: FourBar, spec: Any, closest: ClosestPoses, *, ordered: bool = False,
                      min_steps: int = MIN_STEPS, stop: float = DEAD_POINT_STOP,
                      working: WorkingRange | None = None,
                      progress: Callable[[str], None] | None = None) -> DynamicsResult | None:
    """Drive ``fourbar`` (task length units) at the constant speed of ``spec`` (a
    :class:`pipeline.task.DynamicsSpec`) through its working range for the closest poses ``closest``
    (``ordered``: the task's order sets the direction) in MuJoCo, and read the torque and pin forces
    at every step (module doc). ``None`` when there is no working range (the four-bar does not
    assemble, or the closest poses span no crank angle). ``working`` replaces :func:`working_range`
    (e.g. the working range of a drivable arc: its ends must stay clear of the crank's dead points).
    A sweep whose torque misses virtual work by more than :data:`VIRTUAL_WORK_TOL` of its peak is run
    again with twice the steps, at most :data:`MAX_REFINEMENTS` times and to :data:`MAX_REFINED_STEPS`
    steps; one that still misses is ``failed`` (module doc)."""
    wr = working if working is not None else working_range(fourbar, closest, ordered, stop=stop)
    if wr is None or wr.span < MIN_RANGE:
        return None
    mm = mass_model(fourbar, spec)
    omega = wr.direction * float(spec.rpm) * 2.0 * math.pi / 60.0
    first = max(int(min_steps), math.ceil(wr.span / abs(omega) / MAX_TIMESTEP))
    steps = first
    while True:
        res = _sweep(fourbar, spec, wr, mm, omega, steps, stop, progress)
        miss = _disagreement(res) if res.status == "ok" else None
        if miss is None or steps >= first << MAX_REFINEMENTS or 2 * steps > MAX_REFINED_STEPS:
            break
        if progress is not None:
            progress(f"dynamics: the torque is {miss[0]:.3g} of its peak off virtual work at {steps} steps "
                     f"(bound {VIRTUAL_WORK_TOL:g}); again with {2 * steps}")
        steps *= 2
    if miss is not None:
        res.status = "failed"
        res.reason = (f"MuJoCo's torque is {miss[0]:.3g} of its peak off the virtual-work torque at crank "
                      f"{miss[1]:.1f}° (bound {VIRTUAL_WORK_TOL:g}) even at {steps} steps ({res.lead_in} "
                      f"lead-in): MuJoCo's start transient or following error, not the linkage's torque")
    elif res.status == "ok" and steps > first:
        res.reason += (f"; refined from {first} steps, which missed virtual work by more than "
                       f"{VIRTUAL_WORK_TOL:g} of the peak")
    return res


def _disagreement(res: DynamicsResult) -> tuple[float, float] | None:
    """``(error over the peak, crank angle in degrees)`` at the step where MuJoCo's torque is furthest
    from the virtual-work torque, when that misses :data:`VIRTUAL_WORK_TOL` of the peak (at least
    :data:`TORQUE_SCALE_FLOOR` of the linkage's torque scale); ``None`` when it agrees."""
    err = np.abs(res.torque - res.virtual_work)
    peak = max(float(np.max(np.abs(res.torque))), TORQUE_SCALE_FLOOR * res.mass.torque_scale(res.omega))
    k = int(np.argmax(err))  # (a NaN, where virtual work has no answer, is a miss)
    if err[k] <= VIRTUAL_WORK_TOL * peak:
        return None
    return float(err[k] / peak), float(_wrap_deg(res.crank_angle[k]))


def _sweep(fourbar: FourBar, spec: Any, wr: WorkingRange, mm: MassModel, omega: float, steps: int,
           stop: float, progress: Callable[[str], None] | None) -> DynamicsResult:
    """One MuJoCo sweep of :func:`simulate_dynamics` over ``wr`` in ``steps`` steps at ``omega`` (rad/s,
    signed), after its lead-in; ``status`` ``"failed"`` on MuJoCo warnings, non-finite numbers or an
    open loop (the agreement with virtual work is judged by the caller)."""
    duration = wr.span / abs(omega)
    dt = max(round(duration / steps * 1e9), 1) * 1e-9  # whole nanoseconds (the MCAP log's clock)
    pre = _preroll(fourbar, wr, abs(omega) * dt, stop)
    phi_sim = wr.start - wr.direction * pre * abs(omega) * dt
    rate = kinematics(mm, np.array([phi_sim]), wr.sigma, omega).rate[0]
    # the joints' speeds at the start (the coupler joint is relative to the crank), in the keyframe so
    # that the file opened alone moves as simulated here
    qvel = (omega, rate[1] - omega, rate[2], omega)
    xml = build_mjcf(mm.fourbar, phi_sim, wr.sigma, inertials=mm.inertials, gravity=mm.gravity,
                     motor_inertia=MOTOR_INERTIA_RATIO * mm.inertia_scale, timestep=dt, qvel=qvel)
    model = compile_model(xml)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key(START).id)  # the speeds too (the text round-trips)
    if progress is not None:
        progress(f"dynamics: {steps} steps of {dt * 1e3:.4g} ms at {spec.rpm:g} rpm "
                 f"{'counter-clockwise' if omega > 0 else 'clockwise'}, {math.degrees(wr.span):.1f}° "
                 f"(after {pre} lead-in steps)")

    n = pre + steps + 1
    rows = {"time": np.empty(n), "phi": np.empty(n), "omega": np.empty(n), "drive": np.empty(n),
            "loop": np.empty((n, 2)), "cfrc": np.empty((n, 3, 2)), "gap": np.empty(n)}
    bodies = [model.body(b).id for b in (CRANK, COUPLER, FOLLOWER)]
    crank_q, crank_v = model.joint(CRANK).qposadr[0], model.joint(CRANK).dofadr[0]
    s1, s2 = model.site("B_coupler").id, model.site("B_follower").id
    mujoco.mj_forward(model, data)
    drive_row, loop_rows = _rows(model, data)
    forward, post, check, rk4 = (mujoco.mj_forward, mujoco.mj_rnePostConstraint, mujoco.mj_checkAcc,
                                 mujoco.mj_RungeKutta)
    v_qpos, v_qvel, v_force, v_cfrc, v_site = (data.qpos, data.qvel, data.efc_force, data.cfrc_int,
                                               data.site_xpos)
    report_every = max(1, steps // 4)
    messages: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(messages.append)
    try:
        for k in range(n):
            if k:
                forward(model, data)
            post(model, data)
            rows["time"][k] = data.time
            rows["phi"][k] = v_qpos[crank_q]
            rows["omega"][k] = v_qvel[crank_v]
            rows["drive"][k] = v_force[drive_row]
            rows["loop"][k] = v_force[loop_rows][:2]
            rows["cfrc"][k] = v_cfrc[bodies, FORCE_XY]
            rows["gap"][k] = np.linalg.norm(v_site[s1] - v_site[s2])
            if k < n - 1:
                check(model, data)
                rk4(model, data, 4)
            if progress is not None and k and k % report_every == 0:
                progress(f"dynamics: step {k}/{steps}")
    finally:
        mujoco.set_mju_user_warning(previous)
    warnings = {name.removeprefix("mjWARN_"): int(data.warning[int(w)].number)
                for name, w in mujoco.mjtWarning.__members__.items()
                if name != "mjNWARNING" and int(data.warning[int(w)].number)}

    rows = {k: v[pre:] for k, v in rows.items()}  # the lead-in is not part of the working range
    tau_ccw = rows["drive"]
    pins = np.stack([rows["cfrc"][:, 0], rows["cfrc"][:, 1], rows["loop"], rows["cfrc"][:, 2]], axis=1)
    vw = virtual_work_torque(mm, rows["phi"], wr.sigma, omega)
    status, reason = "ok", f"{steps} steps, {math.degrees(wr.span):.1f}° at {spec.rpm:g} rpm"
    if pre < PREROLL_STEPS:
        reason += (f"; only {pre} lead-in steps (the range starts near a dead-point stop): the first "
                   "steps may carry MuJoCo's start transient, within the bound on virtual work")
    finite = all(np.all(np.isfinite(x)) for x in (tau_ccw, pins, rows["phi"], rows["omega"]))
    gap_max = float(np.max(rows["gap"])) if finite else math.inf
    if warnings or not finite:
        status = "failed"
        reason = f"MuJoCo warnings {warnings}" if warnings else "non-finite state or force"
        if messages:
            reason += f": {messages[0]}"
    elif not gap_max <= GAP_LIMIT * mm.fourbar.size:
        status = "failed"
        reason = (f"loop gap {gap_max:.3g} m > {GAP_LIMIT:g} × the linkage size: MuJoCo's soft loop does "
                  f"not hold (links far lighter than the payload, or too fast)")
    return DynamicsResult(
        time=rows["time"] - rows["time"][0], crank_angle=rows["phi"], crank_speed=rows["omega"],
        torque=tau_ccw * wr.direction, power=tau_ccw * rows["omega"], pin_forces=pins,
        virtual_work=vw * wr.direction, gap=rows["gap"], range=wr, mass=mm, omega=omega,
        rpm=float(spec.rpm), timestep=dt, lead_in=pre,
        warnings=warnings, status=status, reason=reason, mjcf=xml)


def _preroll(fourbar: FourBar, wr: WorkingRange, step_angle: float, stop: float) -> int:
    """Lead-in steps before the working range: :data:`PREROLL_STEPS`, fewer where a rocking crank's
    stop short of its dead point comes first."""
    lp = loops(fourbar)
    if wr.full or step_angle <= 0 or (lp and lp[0].kind == "full"):  # no dead point on the way in
        return PREROLL_STEPS
    stops = crank_stops(fourbar, wr.start, stop=stop)
    if stops is None:
        return 0
    lo, hi, _ = stops
    room = wr.start - lo if wr.direction > 0 else hi - wr.start
    return int(min(PREROLL_STEPS, max(math.floor(room / step_angle), 0)))


def _rows(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[int, np.ndarray]:
    """The constraint rows of the drive (one) and of the loop connect (x, y, z), found by the
    equalities' ids (the rows stay put: no contacts or limits in the model)."""
    eq = int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)
    types, ids = data.efc_type[: data.nefc], data.efc_id[: data.nefc]
    drive = np.nonzero((types == eq) & (ids == model.equality(DRIVE).id))[0]
    loop = np.nonzero((types == eq) & (ids == model.equality(LOOP).id))[0]
    if len(drive) != 1 or len(loop) != 3:
        raise RuntimeError(f"unexpected constraint rows: drive {drive}, loop {loop}")
    return int(drive[0]), loop



def arc_working_range(fourbar: FourBar, closest: ClosestPoses, mu_min: float, ordered: bool
                      ) -> WorkingRange | None:
    """The working range of a drivable arc (:func:`pipeline.drivable.judge` of the closest poses,
    crank at A0): from the first to the last target along the arc, in the direction of motion; None
    when the closest poses are not on one drivable arc or the arc is a whole turn (then the crank is
    driven through the whole turn, :func:`working_range`)."""
    from .drivable import crank_labels, judge

    if not closest.assembled:
        return None
    phi, sigma = crank_labels(fourbar, closest.pose)
    dv = judge(fourbar, phi, sigma, mu_min, ordered)
    if not dv.drivable or dv.arc is None or dv.arc.closed or dv.range is None:
        return None
    a, b = dv.range
    if not ordered:  # the crank runs counter-clockwise through an unordered task's range
        a, b = min(a, b), max(a, b)
    direction = 1 if b >= a else -1
    return WorkingRange(a, b, dv.arc.sigma, direction, False, list(range(len(phi))),
                        "the working range of the drivable arc: first to last target, no dead point")
