"""Drivable arcs, the driven pivot, and closest poses assigned on one drivable arc (SPEC §6).

**Driven pivot.** Either ground pivot may carry the crank. :func:`swapped` exchanges the two dyads
(ground pivots, moving pivots, link lengths): the motion is the same, the input link and its dead
points are the other one's. Everything here works on a four-bar whose crank is the link at A0; the
other choice is its :func:`swapped` twin.

**Drivable arc.** With a transmission bound μ_min (radians, ``0 ≤ μ_min < π/2``) the transmission
angle μ (at B, between coupler and follower) stays within ``[μ_min, π − μ_min]`` exactly where the
distance ``e = |A − B0|`` of the crank pin from the follower's ground pivot satisfies
``E_lo ≤ e² ≤ E_hi``, ``E = h² + ρ2² ∓ 2 h ρ2 cos μ_min`` (law of cosines in the triangle A, B, B0).
With ``e² = g² + ρ1² − 2 g ρ1 cos(φ − γ)`` (γ the angle of A0→B0) that is
``c_lo ≤ cos(φ − γ) ≤ c_hi``: the whole circle, one interval or two intervals of crank angle, as for
assembly (:func:`pipeline.fourbar.loops`, which is the case μ_min = 0). On each interval the
assembly sign σ cannot change (it changes only where μ is 0 or π), so each interval and each σ is one
*drivable arc* (:class:`Arc`): a connected piece of one circuit, at fixed assembly, without a crank
dead point, with μ in bounds everywhere on it. Its ends are where ``μ = μ_min`` or ``μ = π − μ_min``
(or the crank's dead points when μ_min = 0). An arc of the whole circle is closed.

A four-bar is *drivable* for a task when its closest poses lie on one drivable arc and, for an ordered
task, are met in order along it in one crank direction (:func:`judge`). The *working range* is the
piece of the arc from the first to the last target (in the direction of motion for an ordered task;
the shortest piece holding every target otherwise); the transmission angle is reported over it.

**Closest poses on an arc** (:func:`arc_closest`). The closest poses are assigned jointly: for each
drivable arc (of either driven pivot) the best poses on it (an unordered task: each target's nearest
pose of the arc; an ordered task: the best assignment in order, by dynamic programming over
``ARC_SAMPLES`` samples of the arc in either direction, O(n·K)); each pose is refined by Newton's method
on the crank angle, bounded by the arc's ends; the arc of least total squared distance wins. A target
whose best pose is an end of the arc is flagged (``at_end``): it moves with that end when the shape
changes (:func:`pipeline.evolution.end_gradient` gives the equation that bounds it, for the
evolution's rows).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .closest import ClosestPoses, metric_constants
from .fourbar import FourBar, circuit_of, crank_interval_cosines, pins_of_pose, sigma_of
from .kernels import kernel
from .metric import Metric
from .se2 import Array

#: Samples of an arc (crank angles, ends included) in the coarse search of :func:`arc_closest`.
ARC_SAMPLES = 256
#: Newton iterations of the bounded refinement of each target's crank angle.
REFINE_ITERATIONS = 10
#: The refinement has converged when a Newton step is shorter than this (radians).
ANGLE_TOL = 1e-13
#: Longest step (radians) of the refinement, and its step where the distance is not convex.
MAX_NEWTON_STEP = 0.2
NONCONVEX_STEP = 0.05
#: A refined crank angle within this (radians) of an end of its arc is at that end.
END_TOL = 1e-12
#: Crank-angle slack (radians) when judging whether a configuration lies on an arc (rounding only).
ARC_TOL = 1e-9
#: Slack (radians) on the transmission bound when judging given configurations (rounding only).
MU_TOL = math.radians(1e-6)
#: The coarse search steps the crank direction by rotation and recomputes it exactly every this many
#: samples.
RECENTRE = 32
#: Cuts tried on a closed arc for an ordered assignment (the working range cannot wrap past a cut).
CLOSED_CUTS = 16
#: Pivot names: the crank is at A0 (``ground[0]``) or at B0 (``ground[1]``).
PIVOTS = ("A0", "B0")


def swapped(fb: FourBar) -> FourBar:
    """The same linkage driven at its other ground pivot: dyads exchanged (B0 becomes A0)."""
    return FourBar(ground=fb.ground[::-1].copy(), coupler=fb.coupler[::-1].copy(), crank=fb.follower,
                   follower=fb.crank)


def driven(fb: FourBar, pivot: str) -> FourBar:
    """``fb`` with its crank at ``pivot`` (``"A0"``: as it is; ``"B0"``: :func:`swapped`)."""
    return fb if pivot == "A0" else swapped(fb)


def crank_labels(fb: FourBar, poses: ArrayLike) -> tuple[Array, Array]:
    """Crank angle φ (of A0→A) and assembly sign σ of coupler poses ``(n, 3)`` of ``fb`` driven at A0
    (σ = 0 exactly at a dead point; NaN angles for non-finite poses)."""
    A, B = pins_of_pose(fb, poses)
    A0 = complex(*fb.ground[0])
    return np.angle(A - A0), sigma_of(fb, A, B)


# --- arcs ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Arc:
    """A drivable arc: crank angles ``φ ∈ [lo, hi]`` (unwrapped, ``lo < hi``) at assembly sign
    ``sigma``; ``closed`` when it is the whole circle (then ``hi = lo + 2π``). ``lo_end``/``hi_end``
    say which equation bounds each end: ``"min"`` (μ = μ_min), ``"max"`` (μ = π − μ_min), ``"dead"``
    (a crank dead point, when μ_min = 0), ``""`` on a closed arc."""

    lo: float
    hi: float
    sigma: float
    closed: bool
    lo_end: str = ""
    hi_end: str = ""

    def contains(self, phi: ArrayLike, tol: float = ARC_TOL) -> tuple[Array, Array]:
        """Whether crank angles ``phi (...)`` lie on the arc's interval, and their unwrapped values
        (``lo ≤ φ' < lo + 2π``)."""
        u = self.lo + np.mod(np.asarray(phi, dtype=float) - self.lo + tol, 2.0 * np.pi) - tol
        return (u <= self.hi + tol) if not self.closed else np.isfinite(u), u

    def to_json(self) -> dict[str, Any]:
        return {"from_deg": math.degrees(self.lo), "to_deg": math.degrees(self.hi), "sigma": self.sigma,
                "closed": self.closed, "ends": [self.lo_end, self.hi_end]}


#: The equation bounding an arc's end, by the code :func:`_arcs_kernel` gives it (:attr:`Arc.lo_end`).
END_KINDS = ("", "min", "max", "dead")
#: Columns of an arc row of the kernels: lo, hi, sigma, closed, lo_end and hi_end codes (END_KINDS).
ARC_COLUMNS = 6


def arcs(fb: FourBar, mu_min: float = 0.0) -> list[Arc]:
    """The drivable arcs of ``fb`` driven at A0 with transmission bound ``mu_min`` (radians; module
    doc): up to four (two intervals × two assembly signs); empty if μ never lies within bounds."""
    rows = np.empty((4, ARC_COLUMNS))
    m = _arcs_kernel(fb.params, float(mu_min), rows)
    return [_arc_of(r) for r in rows[:m]]


def _arc_of(row: Array) -> Arc:
    lo, hi, sigma, closed, ke, kh = row.tolist()
    return Arc(lo, hi, sigma, bool(closed), END_KINDS[int(ke)], END_KINDS[int(kh)])


@kernel
def _arcs_kernel(s: Array, mu_min: float, out: Array) -> int:
    """:func:`arcs` of the four-bar of shape parameters ``s (10,)``: fills rows of ``out (4, 6)``
    (:data:`ARC_COLUMNS`) and returns how many."""
    for v in s:
        if not math.isfinite(v):
            return 0
    r1, r2 = s[4], s[9]
    g = math.hypot(s[7] - s[2], s[8] - s[3])
    h = math.hypot(s[5] - s[0], s[6] - s[1])
    if r1 <= 0.0 or r2 <= 0.0 or g <= 0.0 or h <= 0.0:
        return 0
    gamma = math.atan2(s[8] - s[3], s[7] - s[2])
    c = math.cos(mu_min)
    e_lo, e_hi = h * h + r2 * r2 - 2.0 * h * r2 * c, h * h + r2 * r2 + 2.0 * h * r2 * c
    c_lo = (g * g + r1 * r1 - e_hi) / (2.0 * g * r1)  # cos(φ − γ) = c_lo: e² = E_hi, μ = π − μ_min
    c_hi = (g * g + r1 * r1 - e_lo) / (2.0 * g * r1)  # cos(φ − γ) = c_hi: e² = E_lo, μ = μ_min
    lo_kind, hi_kind = (3.0, 3.0) if mu_min <= 0.0 else (1.0, 2.0)  # at c_hi, at c_lo
    if c_lo > 1.0 or c_hi < -1.0 or c_lo > c_hi:
        return 0
    m = 0
    if c_lo <= -1.0 and c_hi >= 1.0:
        for sg in (1.0, -1.0):
            out[m, 0], out[m, 1], out[m, 2], out[m, 3], out[m, 4], out[m, 5] = (
                gamma, gamma + 2.0 * math.pi, sg, 1.0, 0.0, 0.0)
            m += 1
        return m
    a_hi = math.pi if c_lo <= -1.0 else math.acos(c_lo)  # |φ − γ| ≤ a_hi
    a_lo = 0.0 if c_hi >= 1.0 else math.acos(c_hi)  # |φ − γ| ≥ a_lo
    pieces = np.empty((2, 4))
    n_pieces = 1
    if a_hi >= math.pi:  # one interval about γ + π, bounded by μ = μ_min at both ends
        pieces[0, 0], pieces[0, 1], pieces[0, 2], pieces[0, 3] = (
            gamma + a_lo, gamma + 2.0 * math.pi - a_lo, lo_kind, lo_kind)
    elif a_lo <= 0.0:  # one interval about γ, bounded by μ = π − μ_min at both ends
        pieces[0, 0], pieces[0, 1], pieces[0, 2], pieces[0, 3] = gamma - a_hi, gamma + a_hi, hi_kind, hi_kind
    else:
        pieces[0, 0], pieces[0, 1], pieces[0, 2], pieces[0, 3] = gamma + a_lo, gamma + a_hi, lo_kind, hi_kind
        pieces[1, 0], pieces[1, 1], pieces[1, 2], pieces[1, 3] = gamma - a_hi, gamma - a_lo, hi_kind, lo_kind
        n_pieces = 2
    for i in range(n_pieces):
        if pieces[i, 1] > pieces[i, 0]:
            for sg in (1.0, -1.0):
                out[m, 0], out[m, 1], out[m, 2], out[m, 3], out[m, 4], out[m, 5] = (
                    pieces[i, 0], pieces[i, 1], sg, 0.0, pieces[i, 2], pieces[i, 3])
                m += 1
    return m


def transmission_extremes(fb: FourBar, lo: float, hi: float) -> tuple[float, float]:
    """Smallest and largest transmission angle (radians) over crank angles ``[lo, hi]`` (unwrapped,
    ``lo ≤ hi``); μ depends on φ through ``cos(φ − γ)`` only, so the extremes are at the ends or where
    ``φ − γ`` is a multiple of π."""
    gamma, _, _ = crank_interval_cosines(fb)
    g, r1, h, r2 = fb.ground_length, fb.crank, fb.coupler_length, fb.follower
    k0, k1 = math.ceil((lo - gamma) / math.pi), math.floor((hi - gamma) / math.pi)
    psi = [lo - gamma, hi - gamma] + [k * math.pi for k in range(k0, min(k1, k0 + 2) + 1)]
    e2 = g * g + r1 * r1 - 2.0 * g * r1 * np.cos(np.array(psi))
    mu = np.arccos(np.clip((h * h + r2 * r2 - e2) / (2.0 * h * r2), -1.0, 1.0))
    return float(np.min(mu)), float(np.max(mu))


# --- judging given configurations ------------------------------------------------------------------
@dataclass(frozen=True)
class Drivability:
    """Whether configurations (closest poses) lie on one drivable arc of a four-bar driven at A0.

    ``arc`` the arc (None if not drivable), ``range`` the working range ``(from, to)`` in crank angle
    (radians, unwrapped; in the direction of motion, ``direction`` +1 counter-clockwise, −1
    clockwise), ``transmission`` μ's ``(min, max)`` over it (radians), ``reason`` why not (empty if
    drivable)."""

    drivable: bool
    mu_min: float
    arc: Arc | None = None
    range: tuple[float, float] | None = None
    direction: int = 0
    transmission: tuple[float, float] | None = None
    reason: str = ""

    def to_json(self) -> dict[str, Any]:
        rng = self.range
        mu = self.transmission
        return {
            "drivable": self.drivable,
            "min_transmission_deg": math.degrees(self.mu_min),
            "reason": self.reason,
            "arc": self.arc.to_json() if self.arc else None,
            "working_range_deg": _degrees_from_a_turn(rng) if rng else None,
            "direction": self.direction,
            "transmission_over_range_deg": ({"min_deg": math.degrees(mu[0]), "max_deg": math.degrees(mu[1])}
                                            if mu else None),
        }


def _degrees_from_a_turn(rng: tuple[float, float]) -> list[float]:
    """A working range ``(from, to)`` (radians, unwrapped) in degrees, both shifted by whole turns so
    that ``from`` lies in [−180°, 180°] (``to − from`` is the signed sweep, kept)."""
    a, b = math.degrees(rng[0]), math.degrees(rng[1])
    shift = 360.0 * round(a / 360.0)
    return [a - shift + 0.0, b - shift + 0.0]  # (+ 0.0: no −0.0)


def _order_on_open(u: Array) -> int:
    """+1 if ``u (n,)`` is non-decreasing, −1 if non-increasing, 0 otherwise."""
    d = np.diff(u)
    if np.all(d >= -ARC_TOL):
        return 1
    if np.all(d <= ARC_TOL):
        return -1
    return 0


def _working_range(arc: Arc, u: Array, ordered: bool) -> tuple[tuple[float, float], int] | None:
    """Working range ``((from, to), direction)`` of targets at unwrapped crank angles ``u (n,)`` on
    ``arc``, or None if an ordered task's targets are not met in order."""
    if not arc.closed:
        if ordered:
            direction = _order_on_open(u) if len(u) > 1 else 1
            if direction == 0:
                return None
            return (float(u[0]), float(u[-1])), direction
        return (float(np.min(u)), float(np.max(u))), 1
    two_pi = 2.0 * math.pi
    if ordered:
        for direction in (1, -1):
            steps = np.mod(direction * np.diff(u) + ARC_TOL, two_pi) - ARC_TOL
            if np.sum(steps) <= two_pi - ARC_TOL or len(u) < 2:
                return (float(u[0]), float(u[0] + direction * np.sum(steps))), direction
        return None
    s = np.sort(np.mod(u - arc.lo, two_pi))
    gaps = np.diff(np.concatenate([s, [s[0] + two_pi]]))
    k = int(np.argmax(gaps))  # the working range is the rest of the circle
    start = s[(k + 1) % len(s)]
    return (float(arc.lo + start), float(arc.lo + start + two_pi - gaps[k])), 1


def judge(fb: FourBar, phi: ArrayLike, sigma: ArrayLike, mu_min: float, ordered: bool) -> Drivability:
    """Whether configurations ``(phi, sigma) (n,)`` of ``fb`` (driven at A0) lie on one drivable arc
    with bound ``mu_min`` (radians), in order for an ordered task (module doc)."""
    phi = np.asarray(phi, dtype=float)
    sigma = np.asarray(sigma, dtype=float)
    if len(phi) == 0:
        return Drivability(False, mu_min, reason="no targets")
    if not np.all(np.isfinite(phi)):
        return Drivability(False, mu_min, reason="the four-bar does not assemble at every target")
    arcs_ = arcs(fb, max(mu_min - MU_TOL, 0.0))
    if not arcs_:
        return Drivability(False, mu_min, reason=_no_arc_reason(mu_min))
    best_reason = "the targets do not lie on one drivable arc (another branch, circuit, or a transmission "\
                  "angle out of bounds between them)"
    for arc in arcs_:
        on_sign = np.all((sigma == arc.sigma) | (sigma == 0))
        inside, u = arc.contains(phi)
        if not (on_sign and np.all(inside)):
            continue
        wr = _working_range(arc, u, ordered)
        if wr is None:
            best_reason = "the targets lie on one drivable arc but not in the task's order"
            continue
        (a, b), direction = wr
        mu = transmission_extremes(fb, min(a, b), max(a, b))
        return Drivability(True, mu_min, arc, (a, b), direction, mu)
    return Drivability(False, mu_min, reason=best_reason)


def _no_arc_reason(mu_min: float) -> str:
    if mu_min > 0:
        return (f"the transmission angle is never within [{math.degrees(mu_min):.4g}°, "
                f"{180 - math.degrees(mu_min):.4g}°]: no drivable arc")
    return "the four-bar does not assemble: no drivable arc"


# --- closest poses on an arc -----------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ArcPoses:
    """Closest poses assigned on one drivable arc of ``fourbar`` (driven at A0; ``pivot`` says which
    pivot of the four-bar given to :func:`arc_closest` that is). ``closest`` as from
    :func:`pipeline.closest.closest_poses` (``circuit`` is the arc's index in :func:`arcs`),
    ``at_end (n,)``: −1 at the arc's ``lo`` end, +1 at its ``hi`` end, 0 inside; ``cost`` the sum
    of squared metric distances; ``mu_min`` (radians) and ``ordered`` as given to
    :func:`arc_closest`, ``phi (n,)`` the crank angles unwrapped along the arc."""

    fourbar: FourBar
    pivot: str
    arc: Arc
    closest: ClosestPoses
    at_end: Array
    cost: float
    mu_min: float
    ordered: bool
    phi: Array

    def on_circuits(self) -> ClosestPoses:
        """:attr:`closest` with ``circuit`` the index of the arc's circuit in
        :func:`pipeline.fourbar.loops` of :attr:`fourbar`, what a report calls a circuit (the arc's own
        index is what the synthesis needs, and costs no call of ``loops``)."""
        c = self.closest
        return replace(c, circuit=circuit_of(self.fourbar, c.crank_angle, c.sigma))

    @cached_property
    def drivability(self) -> Drivability:
        """The assignment as :func:`judge` reports it: drivable, its working range and μ over it."""
        (a, b), direction = _working_range_of(self.arc, self.phi, self.ordered)
        return Drivability(True, self.mu_min, self.arc, (a, b), direction,
                           transmission_extremes(self.fourbar, min(a, b), max(a, b)))

    def held(self) -> tuple[Array, list[str]]:
        """The targets held at an end of the arc (indices) and the equation that bounds each end
        (:attr:`Arc.lo_end` or :attr:`Arc.hi_end`, for :func:`pipeline.evolution.end_gradient`)."""
        idx = np.nonzero(self.at_end)[0]
        return idx, [self.arc.lo_end if self.at_end[j] < 0 else self.arc.hi_end for j in idx]


def _working_range_of(arc: Arc, phi: Array, ordered: bool) -> tuple[tuple[float, float], int]:
    wr = _working_range(arc, arc.contains(phi)[1] if arc.closed else phi, ordered)
    return wr if wr is not None else ((float(np.min(phi)), float(np.max(phi))), 1)


def arc_closest(fb: FourBar, targets: ArrayLike, metric: Metric, mu_min: float, ordered: bool, *,
                driver: str = "either", samples: int = ARC_SAMPLES) -> ArcPoses | None:
    """The closest poses of ``fb`` to ``targets (n, 3)`` on one drivable arc (module doc), with the
    crank at ``driver`` (``"A0"``, ``"B0"`` or ``"either"``: both tried, the better wins). Returns
    None when no driven pivot has a drivable arc with bound ``mu_min`` (radians).

    This is the evolution's inner loop (one call per iteration and trial), so it is one kernel call
    (:func:`_arcs_closest_kernel`: the arcs of each pivot, the assignment on each, the poses of the
    best); the working range (:attr:`ArcPoses.drivability`) is worked out only when asked for."""
    q = np.array(targets, dtype=float, order="C").reshape(-1, 3)  # a writable copy: one signature
    n = len(q)
    M, J, cbar = metric_constants(metric)
    first, last = (0, 1) if driver == "either" else ((1, 1) if driver == "B0" else (0, 0))
    out, ends, row = np.empty((n, 6)), np.empty(n, dtype=np.int64), np.empty(ARC_COLUMNS)
    p, k, cost = _arcs_closest_kernel(fb.params, first, last, float(mu_min), M, J, cbar, q, ordered, samples,
                                      CLOSED_CUTS, REFINE_ITERATIONS, END_TOL, out, ends, row)
    if p < 0:
        return None
    arc = _arc_of(row)
    cl = ClosestPoses(pose=out[:, 3:], crank_angle=out[:, 2], sigma=np.full(n, arc.sigma),
                      circuit=np.full(n, k), distance=out[:, 1])
    return ArcPoses(driven(fb, PIVOTS[p]), PIVOTS[p], arc, cl, ends, cost, float(mu_min), ordered, out[:, 0])


# --- the kernel ------------------------------------------------------------------------------------
@kernel
def _frame_at(A0: complex, B0: complex, a: complex, b: complex, r1: float, r2: float, cbar: complex,
              sigma: float, u: complex) -> tuple[complex, complex]:
    """The configuration at crank direction ``u = e^{iφ}`` and sign ``sigma``: the image of the
    feature points' barycenter and the rotation ``e^{iθ}`` (complex numbers)."""
    A = A0 + r1 * u
    v = B0 - A
    e2 = v.real * v.real + v.imag * v.imag
    hh = (b - a).real ** 2 + (b - a).imag ** 2
    x = 0.5 * (hh - r2 * r2 + e2) / e2  # along v, as a fraction of |v|
    y = math.sqrt(max(hh / e2 - x * x, 0.0))
    B = A + v * complex(x, sigma * y)
    rot = (B - A) * (b - a).conjugate() / hh
    return A + rot * (cbar - a), rot


@kernel
def _sq_dist(A0: complex, B0: complex, a: complex, b: complex, r1: float, r2: float, M: float, J: float,
             cbar: complex, sigma: float, phi: float, cq: complex, rq: complex) -> tuple[float, float, float]:
    """Squared metric distance ``f = M |c − c_q|² + J |e^{iθ} − e^{iθ_q}|²`` from the configuration at
    crank angle ``phi`` and sign ``sigma`` to a target (barycenter image ``cq``, rotation ``rq``), and
    its first and second derivatives in ``phi`` along the motion.

    As in :func:`_frame_at`: ``A = A0 + ρ1 e^{iφ}``, ``v = B0 − A``, ``B − A = v z`` with
    ``z = x + iσy``, ``x = (h² − ρ2² + |v|²) / 2|v|²``, ``y = √(h²/|v|² − x²)``; the rotation is
    ``(B − A) k1`` and the barycenter ``A + (B − A) k2`` (``k1 = conj(b − a)/h²``, ``k2 = k1 (c̄ − a)``),
    so every derivative follows from those of ``A`` (``A' = i(A − A0)``, ``A'' = A0 − A``) and of
    ``|v|²`` by the chain rule. Where ``y = 0`` (a dead point: μ = 0 or π) the derivatives are not
    finite."""
    u = complex(math.cos(phi), math.sin(phi))
    A = A0 + r1 * u
    v = B0 - A
    v1 = -1j * r1 * u  # −A'
    v2 = r1 * u  # −A''
    e2 = v.real * v.real + v.imag * v.imag
    e21 = 2.0 * (v.real * v1.real + v.imag * v1.imag)
    e22 = 2.0 * (v1.real * v1.real + v1.imag * v1.imag + v.real * v2.real + v.imag * v2.imag)
    ba = b - a
    hh = ba.real * ba.real + ba.imag * ba.imag
    kk = hh - r2 * r2
    x = 0.5 * (kk + e2) / e2
    inv = 1.0 / e2
    q1 = e21 * inv * inv  # −(1/|v|²)'
    q2 = e22 * inv * inv - 2.0 * e21 * e21 * inv * inv * inv  # −(1/|v|²)''
    x1 = -0.5 * kk * q1
    x2 = -0.5 * kk * q2
    yy = hh * inv - x * x
    y = math.sqrt(max(yy, 0.0))
    yy1 = -hh * q1 - 2.0 * x * x1
    yy2 = -hh * q2 - 2.0 * (x1 * x1 + x * x2)
    y1 = 0.5 * yy1 / y
    y2 = 0.5 * (yy2 - 2.0 * y1 * y1) / y
    z = complex(x, sigma * y)
    z1 = complex(x1, sigma * y1)
    z2 = complex(x2, sigma * y2)
    w = v * z
    w1 = v1 * z + v * z1
    w2 = v2 * z + 2.0 * v1 * z1 + v * z2
    k1 = ba.conjugate() / hh
    k2 = k1 * (cbar - a)
    dr = w * k1 - rq
    r1d, r2d = w1 * k1, w2 * k1
    dc = A + w * k2 - cq
    c1 = -v1 + w1 * k2
    c2 = -v2 + w2 * k2
    f = M * (dc.real * dc.real + dc.imag * dc.imag) + J * (dr.real * dr.real + dr.imag * dr.imag)
    f1 = 2.0 * (M * (dc.real * c1.real + dc.imag * c1.imag) + J * (dr.real * r1d.real + dr.imag * r1d.imag))
    f2 = 2.0 * (M * (c1.real * c1.real + c1.imag * c1.imag + dc.real * c2.real + dc.imag * c2.imag)
                + J * (r1d.real * r1d.real + r1d.imag * r1d.imag + dr.real * r2d.real + dr.imag * r2d.imag))
    return f, f1, f2


@kernel
def _refine_one(A0: complex, B0: complex, a: complex, b: complex, r1: float, r2: float, M: float, J: float,
                cbar: complex, sigma: float, cq: complex, rq: complex, phi: float, lo: float, hi: float,
                iterations: int) -> tuple[float, float]:
    """Newton's method (analytic derivatives, :func:`_sq_dist`) on one target's squared distance
    along the arc, in ``[lo, hi]``; only steps that do not raise it are kept (a step that does is
    tried at a quarter of its length once). Returns the crank angle and the squared distance."""
    f, g, c = _sq_dist(A0, B0, a, b, r1, r2, M, J, cbar, sigma, phi, cq, rq)
    for _ in range(iterations):
        if not math.isfinite(g):  # at a dead point (an end of an arc with μ_min = 0): step inwards
            g = 1.0 if phi >= hi else -1.0
            c = 0.0
        if c > 0.0 and math.isfinite(c):
            d = -g / c
        else:  # not convex here: a short step downhill
            d = -math.copysign(NONCONVEX_STEP, g)
        d = min(max(d, -MAX_NEWTON_STEP), MAX_NEWTON_STEP)
        trial = min(max(phi + d, lo), hi)
        if trial == phi:
            break
        ft, gt, ct = _sq_dist(A0, B0, a, b, r1, r2, M, J, cbar, sigma, trial, cq, rq)
        if not ft <= f:
            trial = min(max(phi + 0.25 * d, lo), hi)  # one shorter try
            ft, gt, ct = _sq_dist(A0, B0, a, b, r1, r2, M, J, cbar, sigma, trial, cq, rq)
            if not ft <= f:
                break
        converged = abs(trial - phi) < ANGLE_TOL
        phi, f, g, c = trial, ft, gt, ct
        if converged:
            break
    return phi, f


@kernel
def _arc_kernel(A0: complex, B0: complex, a: complex, b: complex, r1: float, r2: float, M: float, J: float,
                cbar: complex, lo: float, hi: float, sigma: float, closed: bool, cq: Array, rq: Array,
                ordered: bool, K: int, cuts: int, iterations: int, end_tol: float, phi_out: Array,
                f_out: Array, at_end: Array, D2: Array, back: Array, W: Array) -> float:
    """The best poses on one arc (:func:`arc_closest`) for targets given by their barycenter images
    ``cq (n,)`` and rotations ``rq (n,)``: fills the crank angles ``phi_out (n,)`` (unwrapped,
    monotone along the arc for an ordered task), squared distances ``f_out (n,)`` and end flags
    ``at_end (n,)``; returns the total squared distance. ``D2 (n, K)``, ``back (n, K)`` and
    ``W (5, K)`` are work space (allocated once per call of :func:`_arcs_closest_kernel`)."""
    n = cq.shape[0]
    span = hi - lo
    dphi = span / K if closed else span / (K - 1)
    # the crank pin's angle steps by dphi: e^{iφ} by rotation, recentred on the exact value every
    # RECENTRE samples (the rounding of the coarse search stays below 1e-14)
    step_rot = complex(math.cos(dphi), math.sin(dphi))
    u = complex(math.cos(lo), math.sin(lo))
    cx, cy, rx, ry, cost = W[0], W[1], W[2], W[3], W[4]
    for k in range(K):
        if k % RECENTRE == 0:
            u = complex(math.cos(lo + k * dphi), math.sin(lo + k * dphi))
        c, rot = _frame_at(A0, B0, a, b, r1, r2, cbar, sigma, u)
        u *= step_rot
        cx[k], cy[k], rx[k], ry[k] = c.real, c.imag, rot.real, rot.imag
    for j in range(n):  # (contiguous in k, so that the loop vectorises)
        qx, qy, tx, ty = cq[j].real, cq[j].imag, rq[j].real, rq[j].imag
        row = D2[j]
        for k in range(K):
            dx, dy, ex, ey = cx[k] - qx, cy[k] - qy, rx[k] - tx, ry[k] - ty
            row[k] = M * (dx * dx + dy * dy) + J * (ex * ex + ey * ey)
    d = 1
    blo, bhi = (lo, hi) if not closed else (-np.inf, np.inf)  # every target's bounds on the arc
    for j in range(n):
        kb = 0
        for k in range(1, K):
            if D2[j, k] < D2[j, kb]:
                kb = k
        phi_out[j] = lo + kb * dphi
    in_order = True
    if ordered and n >= 2:  # are the nearest samples already met in order (one direction)?
        in_order = False
        for dd in (1, -1):
            total_step = 0.0
            mono = True
            for j in range(1, n):
                stepj = dd * (phi_out[j] - phi_out[j - 1])
                if closed:
                    stepj = stepj % (2.0 * math.pi)
                elif stepj < 0.0:
                    mono = False
                total_step += stepj
            if mono and total_step < 2.0 * math.pi - 0.5 * dphi:
                in_order, d = True, dd
                if closed:  # unwrapped along the direction of motion
                    for j in range(1, n):
                        gap = (dd * (phi_out[j] - phi_out[j - 1])) % (2.0 * math.pi)
                        phi_out[j] = phi_out[j - 1] + dd * gap
                break
    if not in_order:
        # dynamic programming along the arc from a start sample in a direction: sample indices
        # non-decreasing along the sequence k = 0 … K−1 of angles start + d·k·dphi
        best_total = np.inf
        n_cuts = cuts if closed else 1
        sample = back[0]  # (row 0 of back is never read: work space for the sample indices)
        for ci in range(n_cuts):
            for d in (1, -1):
                if closed:
                    c0 = (ci * K) // n_cuts
                else:
                    c0 = 0 if d == 1 else K - 1
                at = c0  # the sample at step k: (c0 + d·k) mod K, stepped (no division per element)
                for k in range(K):
                    sample[k] = at
                    at += d
                    if at == K:
                        at = 0
                    elif at < 0:
                        at = K - 1
                for k in range(K):
                    cost[k] = D2[0, sample[k]]
                for j in range(1, n):
                    run, arg = np.inf, 0
                    for k in range(K):
                        if cost[k] < run:
                            run, arg = cost[k], k
                        back[j, k] = arg
                        cost[k] = run + D2[j, sample[k]]
                kb = 0
                for k in range(1, K):
                    if cost[k] < cost[kb]:
                        kb = k
                if cost[kb] < best_total:
                    best_total = cost[kb]
                    k = kb
                    base = lo + c0 * dphi
                    for j in range(n - 1, -1, -1):
                        phi_out[j] = base + d * k * dphi
                        if j > 0:
                            k = back[j, k]
        d = 1 if phi_out[n - 1] >= phi_out[0] else -1
    # the refinement keeps the order: each target between its neighbours (Gauss–Seidel sweeps)
    total = 0.0
    for sweep in range(2 if (ordered and n >= 2) else 1):
        order = range(n) if sweep == 0 else range(n - 1, -1, -1)
        for j in order:
            lb, ub = blo, bhi
            if ordered and n >= 2:
                if j > 0:
                    if d == 1:
                        lb = max(lb, phi_out[j - 1])
                    else:
                        ub = min(ub, phi_out[j - 1])
                if j < n - 1:
                    if d == 1:
                        ub = min(ub, phi_out[j + 1])
                    else:
                        lb = max(lb, phi_out[j + 1])
            p, fv = _refine_one(A0, B0, a, b, r1, r2, M, J, cbar, sigma, cq[j], rq[j], phi_out[j], lb, ub,
                                iterations)
            phi_out[j], f_out[j] = p, fv
    for j in range(n):
        total += f_out[j]
        at_end[j] = 0
        if not closed:
            if phi_out[j] <= lo + end_tol:
                at_end[j] = -1
            elif phi_out[j] >= hi - end_tol:
                at_end[j] = 1
    return total


@kernel
def _arcs_closest_kernel(s: Array, first: int, last: int, mu_min: float, M: float, J: float, cbar: complex,
                         q: Array, ordered: bool, K: int, cuts: int, iterations: int, end_tol: float,
                         out: Array, at_end: Array, arc_out: Array) -> tuple[int, int, float]:
    """:func:`arc_closest` of the four-bar of shape parameters ``s (10,)`` driven at the pivots
    ``first … last`` (0: A0, 1: B0, the dyads swapped): :func:`_arc_kernel` on every arc of each, the
    first of least total squared distance kept. Fills, for it, ``out (n, 6)`` (per target: the
    unwrapped crank angle, the distance, the crank angle wrapped to (−π, π], the coupler pose x, y, θ),
    the end flags ``at_end (n,)`` and its row ``arc_out (6,)``; returns ``(pivot, arc index, total
    squared distance)``, pivot −1 when no arc gives a finite total."""
    n = q.shape[0]
    rows = np.empty((4, ARC_COLUMNS))
    sp = np.empty(10)
    kept = np.empty(10)
    phi = np.empty(n)
    f = np.empty(n)
    ends = np.empty(n, dtype=np.int64)
    D2, back, W = np.empty((n, K)), np.empty((n, K), dtype=np.int64), np.empty((5, K))
    cq = np.empty(n, dtype=np.complex128)
    rq = np.empty(n, dtype=np.complex128)
    for j in range(n):
        rq[j] = complex(math.cos(q[j, 2]), math.sin(q[j, 2]))
        cq[j] = complex(q[j, 0], q[j, 1]) + rq[j] * cbar
    best, pb, kb = np.inf, -1, -1
    for p in range(first, last + 1):
        for i in range(10):
            sp[i] = s[i] if p == 0 else s[(i + 5) % 10]
        A0, B0 = complex(sp[2], sp[3]), complex(sp[7], sp[8])
        a, b = complex(sp[0], sp[1]), complex(sp[5], sp[6])
        for k in range(_arcs_kernel(sp, mu_min, rows)):
            lo, hi, sigma, closed = rows[k, 0], rows[k, 1], rows[k, 2], rows[k, 3] != 0.0
            cost = _arc_kernel(A0, B0, a, b, sp[4], sp[9], M, J, cbar, lo, hi, sigma, closed, cq, rq, ordered,
                               K, cuts, iterations, end_tol, phi, f, ends, D2, back, W)
            if math.isfinite(cost) and cost < best:
                best, pb, kb = cost, p, k
                for j in range(n):  # (loops: slice assignments are slow to compile)
                    out[j, 0], out[j, 1], at_end[j] = phi[j], f[j], ends[j]
                for i in range(ARC_COLUMNS):
                    arc_out[i] = rows[k, i]
                for i in range(10):
                    kept[i] = sp[i]
    if pb >= 0:
        A0, B0 = complex(kept[2], kept[3]), complex(kept[7], kept[8])
        a, b = complex(kept[0], kept[1]), complex(kept[5], kept[6])
        for j in range(n):
            t = out[j, 0]
            u = complex(math.cos(t), math.sin(t))
            _, rot = _frame_at(A0, B0, a, b, kept[4], kept[9], cbar, arc_out[2], u)
            pin = A0 + kept[4] * u - rot * a
            out[j, 1] = math.sqrt(max(out[j, 1], 0.0))
            w = (t + math.pi) % (2.0 * math.pi) - math.pi  # as pipeline.se2.wrap
            out[j, 2] = w + 2.0 * math.pi if w <= -math.pi else w
            out[j, 3], out[j, 4], out[j, 5] = pin.real, pin.imag, math.atan2(rot.imag, rot.real)
    return pb, kb, best


# --- choosing the driven pivot ---------------------------------------------------------------------
def _margin(dv: Drivability) -> float:
    """How far the transmission angle stays from the dead points over the working range (radians)."""
    if dv.transmission is None:
        return -math.inf
    lo, hi = dv.transmission
    return min(lo, math.pi - hi)


def drivability_by_pivot(fb: FourBar, poses: ArrayLike, mu_min: float, ordered: bool
                         ) -> dict[str, Drivability]:
    """:func:`judge` of configurations given as coupler poses ``(n, 3)`` with each ground pivot of
    ``fb`` driven (keys ``"A0"``, ``"B0"``: ``ground[0]``, ``ground[1]``)."""
    out = {}
    for pivot in PIVOTS:
        f = driven(fb, pivot)
        phi, sigma = crank_labels(f, poses)
        out[pivot] = judge(f, phi, sigma, mu_min, ordered)
    return out


def best_pivot(by_pivot: dict[str, Drivability], driver: str = "either") -> str:
    """The pivot to drive: a drivable one first, then the larger transmission margin over the
    working range; ``driver`` ``"A0"``/``"B0"`` pins it. Ties keep A0."""
    if driver in PIVOTS:
        return driver
    return min(PIVOTS, key=lambda p: (not by_pivot[p].drivable, -_margin(by_pivot[p])))


def fit_summary(ac: ArcPoses | None, pivot: str, mu_min: float) -> dict[str, Any]:
    """What driving ``pivot`` gives (``ac``: :func:`arc_closest` with that driver, None if it has no
    drivable arc): ``pivot``, ``drivable``, ``metric_rms`` of the best assignment on one drivable arc,
    its ``working_range_deg``, and the ``reason`` when there is none."""
    if ac is None:
        return {"pivot": pivot, "drivable": False, "metric_rms": None, "working_range_deg": None,
                "reason": _no_arc_reason(mu_min)}
    return {"pivot": pivot, "drivable": True, "metric_rms": float(np.sqrt(np.mean(ac.closest.distance ** 2))),
            "working_range_deg": ac.drivability.to_json()["working_range_deg"], "reason": ""}


def pivot_fits(fb: FourBar, targets: ArrayLike, metric: Metric, mu_min: float, ordered: bool,
               pivots: tuple[str, ...] = PIVOTS) -> dict[str, dict[str, Any]]:
    """:func:`fit_summary` of each of ``pivots`` of ``fb`` driven (``"A0"``, ``"B0"``)."""
    return {p: fit_summary(arc_closest(fb, targets, metric, mu_min, ordered, driver=p), p, mu_min)
            for p in pivots}
