"""Circuits, branches and order of a four-bar's motion, and its defects for a task (SPEC §5–6).

Definitions (with respect to the crank, the link at A0; see :mod:`pipeline.fourbar` for the loops):

* **Circuit**: a connected component of the motion, one :class:`pipeline.fourbar.Loop` of
  :func:`pipeline.fourbar.loops`. Grashof four-bars have two, non-Grashof ones one.
* **Branch**: the part of a circuit between two crank dead points (coupler and follower collinear,
  transmission angle 0° or 180°). On a *rocking* loop the two branches are its two σ-segments:
  branch 0 is σ = +1 (loop parameter ``u ∈ [0, ½]``), branch 1 is σ = −1 (``u ∈ [½, 1]``). A pose at a
  dead point (``|sin ∠B0AB| ≤ DEAD_POINT_SIN_TOL``, i.e. σ = 0) belongs to both. A fully turning crank
  has one branch per circuit (branch 0).
* **Loop parameter** ``u ∈ [0, 1)``: the position along the circuit in the direction of motion. On a
  rocking loop the crank goes back and forth, so the motion is ordered by ``u``, not by φ.

Defects, judged at the closest poses (SPEC §6):

* *circuit defect*: the closest poses lie on more than one circuit;
* *branch defect*: one circuit, but no single branch contains them all (a crank drive cannot pass a
  dead point, so it cannot visit them all);
* *order defect* (ordered tasks only): moving along the circuit one way (either way) does not meet
  them in the task's order within one cycle, i.e. their loop parameters are not cyclically monotone.
  On a rocking crank the motion along the circuit is the loop parameter u (through both branches and
  the dead points between them), not the crank angle φ, which goes back and forth; within one branch
  u and φ move together. Whether a crank drive can pass the dead points is the branch defect.
  A task whose poses are on several circuits cannot be met in order at all: it has an order defect
  too. Unordered tasks never have one.

Folding margins (SPEC §5, eq. (4) with the C3 typo fixed): ``C1 = (ρ1+ρ2−g−h)²/S``,
``C2 = (ρ1−ρ2+g−h)²/S``, ``C3 = (ρ1−ρ2−g+h)²/S``, ``S = (ρ1+ρ2+g+h)²``; one of them is 0 exactly when
the four-bar folds (change point).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .closest import ClosestPoses, closest_poses
from .drivable import Drivability, crank_labels, judge
from .errors import InputError
from .fourbar import (
    FourBar,
    Grashof,
    Loop,
    configuration,
    grashof,
    grashof_margin,
    loops,
)
from .se2 import Array, wrap

#: A configuration with ``|sin ∠B0AB|`` (the angle at the crank pin between A→B0 and A→B) at most
#: this is at a crank dead point and belongs to both branches of its rocking circuit.
DEAD_POINT_SIN_TOL = 1e-6

#: Loop-parameter differences within this of 0 (mod 1) count as equal when checking the order.
ORDER_TOL = 1e-9


# --- folding margins --------------------------------------------------------------------------
def folding_margins(fb: FourBar) -> Array:
    """``(C1, C2, C3)`` of eq. (4) of the seed paper (C3 typo fixed), shape ``(3,)``."""
    g, h, r1, r2 = fb.ground_length, fb.coupler_length, fb.crank, fb.follower
    S = (r1 + r2 + g + h) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):  # (links too short to square: NaN margins)
        return np.array([(r1 + r2 - g - h) ** 2, (r1 - r2 + g - h) ** 2, (r1 - r2 - g + h) ** 2]) / S


# --- assembly ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Assembly:
    """Whether a four-bar assembles at the closest poses of a task's targets.

    ``assembled``: it does at every target (only then are the defects computed); ``anywhere``: it has a
    motion at all; ``targets``: indices of the targets where it does not (no finite closest pose);
    ``reason``: why, one sentence (empty when assembled).
    """

    assembled: bool
    anywhere: bool
    targets: tuple[int, ...]
    reason: str

    def describe(self) -> str:
        """``"does not assemble at targets 0–8: <reason>"`` (or ``"assembles at every target"``)."""
        return assembly_text(self.targets, self.reason)

    def to_json(self) -> dict[str, Any]:
        return {"assembled": self.assembled, "anywhere": self.anywhere, "targets": list(self.targets),
                "reason": self.reason or None}


def assembly_text(targets: Any, reason: str) -> str:
    """``"does not assemble at targets 0–8: <reason>"`` for the targets ``(k,)`` not met, or
    ``"assembles at every target"`` when there are none."""
    if not len(targets):
        return "assembles at every target"
    return f"does not assemble at {target_list(targets)}: {reason}"


def target_list(targets: Any) -> str:
    """``"targets 0–3, 5, 7–8"`` (or ``"target 4"``): indices ``(k,)`` with runs shown as ranges."""
    idx = sorted({int(t) for t in targets})
    runs: list[str] = []
    k = 0
    while k < len(idx):
        j = k
        while j + 1 < len(idx) and idx[j + 1] == idx[j] + 1:
            j += 1
        runs.append(str(idx[k]) if j == k else f"{idx[k]}–{idx[j]}")
        k = j + 1
    return ("target " if len(idx) == 1 else "targets ") + ", ".join(runs)


def no_motion_reason(fb: FourBar) -> str:
    """Why ``fb`` has no motion at all (law of cosines, SPEC §1): the distance ``e = |A − B0|`` from the
    crank pin to the follower pivot ranges over ``[|g − ρ1|, g + ρ1]`` as the crank turns, and the
    coupler and follower close the loop only where ``|h − ρ2| ≤ e ≤ h + ρ2``."""
    g, r1, h, r2 = fb.ground_length, fb.crank, fb.coupler_length, fb.follower
    e_min, e_max = abs(g - r1), g + r1
    lo, hi = abs(h - r2), h + r2
    if not all(np.isfinite([g, r1, h, r2])):
        return "a link length is not a finite number"
    if e_min > hi:
        side = f"always above h + ρ2 = {hi:.6g}"
    elif e_max < lo:
        side = f"always below |h − ρ2| = {lo:.6g}"
    else:  # not reached: loops() finds a motion exactly when the two ranges overlap
        side = f"outside [{lo:.6g}, {hi:.6g}]"
    return (f"the crank circle and the follower circle never meet: |h − ρ2| ≤ |A − B0| ≤ h + ρ2 fails "
            f"for every crank angle (|A − B0| ranges over [{e_min:.6g}, {e_max:.6g}], {side})")


def assembly(fb: FourBar, closest: ClosestPoses) -> Assembly:
    """Where ``fb`` assembles at its closest poses ``closest`` (one per target): nowhere if it has no
    motion at all (:func:`no_motion_reason`), else not at the targets whose closest pose is not a
    finite configuration on one of its circuits (numerical trouble of the search)."""
    n = len(np.asarray(closest.distance))
    if not loops(fb):
        return Assembly(False, False, tuple(range(n)), no_motion_reason(fb))
    rows = np.column_stack([np.asarray(closest.pose, dtype=float).reshape(n, 3),
                            np.asarray(closest.crank_angle, dtype=float).reshape(n, 1),
                            np.asarray(closest.distance, dtype=float).reshape(n, 1)])
    bad = ~np.all(np.isfinite(rows), axis=1) | (np.asarray(closest.circuit).reshape(n) < 0)
    if not bad.any():
        return Assembly(True, True, (), "")
    return Assembly(False, True, tuple(int(j) for j in np.flatnonzero(bad)),
                    "no finite closest pose on its motion was found there (numerical trouble)")


# --- per-configuration labels -----------------------------------------------------------------
def dead_point_sine(fb: FourBar, phi: ArrayLike, sigma: ArrayLike) -> Array:
    """``|sin ∠B0AB|`` at configurations ``(phi, sigma) (...)``: 0 exactly at a crank dead point;
    NaN where the four-bar does not assemble."""
    cfg = configuration(fb, phi, sigma)
    B0 = complex(*fb.ground[1])
    v = B0 - cfg.A
    w = cfg.B - cfg.A
    return np.abs(np.imag(np.conj(v) * w)) / (np.abs(v) * np.abs(w))


def loop_parameter(lo: Loop, phi: ArrayLike, sigma: ArrayLike) -> Array:
    """The parameter ``u ∈ [0, 1)`` on loop ``lo`` of configurations ``(phi, sigma) (...)``
    (the inverse of :meth:`Loop.crank`; σ = 0 on a rocking loop means a dead point)."""
    phi, sigma = np.broadcast_arrays(np.asarray(phi, dtype=float), np.asarray(sigma, dtype=float))
    if lo.kind == "full":
        return np.mod(wrap(phi - lo.start) / (2.0 * np.pi), 1.0)
    if lo.half > 0.0:
        c = np.clip(-wrap(phi - lo.start) / lo.half, -1.0, 1.0)
    else:  # a loop of one crank angle (the linkage assembles at a single, folded configuration)
        c = np.where(np.isnan(phi), np.nan, 1.0)
    u = np.arccos(c) / (2.0 * np.pi)  # in [0, ½]: the σ = +1 half
    return np.where(sigma < 0, np.mod(1.0 - u, 1.0), u)


def branch_sets(fb: FourBar, phi: ArrayLike, sigma: ArrayLike) -> list[frozenset[int]]:
    """The branches (of its own circuit) each configuration ``(n,)`` belongs to: ``{0}`` or ``{1}``,
    both at a crank dead point of a rocking loop, ``{0}`` when the crank turns fully, empty where the
    four-bar does not assemble."""
    phi = np.atleast_1d(np.asarray(phi, dtype=float))
    sigma = np.atleast_1d(np.asarray(sigma, dtype=float))
    lp = loops(fb)
    if not lp:
        return [frozenset() for _ in phi]
    if lp[0].kind == "full":
        return [frozenset({0}) if np.isfinite(p) else frozenset() for p in phi]
    sd = dead_point_sine(fb, phi, np.where(sigma == 0, 1.0, sigma))
    out: list[frozenset[int]] = []
    for p, s, d in zip(phi, sigma, sd, strict=True):
        if not np.isfinite(p):
            out.append(frozenset())
        elif s == 0 or d <= DEAD_POINT_SIN_TOL:
            out.append(frozenset({0, 1}))
        else:
            out.append(frozenset({0 if s > 0 else 1}))
    return out


def cyclically_ordered(u: ArrayLike) -> tuple[bool, int]:
    """Whether loop parameters ``u (n,)`` are met in this order moving one way round the loop within
    one cycle; returns ``(ordered, direction)`` with direction +1 (increasing u), −1, or 0 if neither."""
    u = np.asarray(u, dtype=float)
    if len(u) < 2:
        return True, 1
    for direction in (1, -1):
        d = np.mod(direction * np.diff(u), 1.0)
        d = np.where(d > 1.0 - ORDER_TOL, 0.0, d)
        if d.sum() <= 1.0 + ORDER_TOL:
            return True, direction
    return False, 0


# --- defects ----------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Defects:
    """Defect verdicts at closest poses, with the numbers behind them.

    ``circuit (n,)`` loop index per target (−1: not assembled); ``branches`` the branch set per target;
    ``u (n,)`` loop parameter per target; ``dead_point_sine (n,)``; ``direction`` the direction of
    motion that meets an ordered task in order (+1 increasing u, −1 decreasing, 0 none or unordered).
    """

    circuit_defect: bool
    branch_defect: bool
    order_defect: bool
    circuit: Array
    branches: list[frozenset[int]]
    u: Array
    dead_point_sine: Array
    direction: int
    ordered: bool

    @property
    def any(self) -> bool:
        return self.circuit_defect or self.branch_defect or self.order_defect

    def targets_by_circuit(self) -> dict[int, list[int]]:
        out: dict[int, list[int]] = {}
        for j, c in enumerate(self.circuit.tolist()):
            out.setdefault(int(c), []).append(j)
        return out

    def targets_by_branch(self) -> dict[str, list[int]]:
        """Target indices per ``"circuit:branch"`` (a dead-point target is listed under both)."""
        out: dict[str, list[int]] = {}
        for j, (c, bs) in enumerate(zip(self.circuit.tolist(), self.branches, strict=True)):
            for b in sorted(bs):
                out.setdefault(f"{int(c)}:{b}", []).append(j)
        return out


def defects(fb: FourBar, closest: ClosestPoses, ordered: bool) -> Defects:
    """Circuit, branch and order defects of ``fb`` at its closest poses (module doc).

    A four-bar that does not assemble has every defect (no target can be met)."""
    phi = np.asarray(closest.crank_angle, dtype=float)
    sigma = np.asarray(closest.sigma, dtype=float)
    circ = np.asarray(closest.circuit, dtype=int)
    n = len(phi)
    lp = loops(fb)
    if not lp or np.any(circ < 0):
        nan = np.full(n, np.nan)
        return Defects(True, True, ordered, circ, [frozenset() for _ in range(n)], nan, nan, 0, ordered)
    bsets = branch_sets(fb, phi, sigma)
    sd = dead_point_sine(fb, phi, np.where(sigma == 0, 1.0, sigma))
    u = np.empty(n)
    for k, lo in enumerate(lp):
        on = circ == k
        u[on] = loop_parameter(lo, phi[on], sigma[on])
        if lo.kind == "rock":  # dead points sit exactly at u = 0 or ½
            dead = on & (np.array([len(b) == 2 for b in bsets]))
            u[dead] = np.where(wrap(phi[dead] - lo.start) < 0, 0.0, 0.5)
    circuit_defect = len(set(circ.tolist())) > 1
    branch_defect = False
    if not circuit_defect and n:
        common = frozenset.intersection(*bsets)
        branch_defect = not common
    direction = 0
    order_defect = False
    if ordered:
        if circuit_defect:
            order_defect = True
        else:
            ok, direction = cyclically_ordered(u)
            order_defect = not ok
    return Defects(circuit_defect, branch_defect, order_defect, circ, bsets, u, sd, direction, ordered)


# --- transmission -------------------------------------------------------------------------------
def transmission_angles(fb: FourBar, phi: ArrayLike, sigma: ArrayLike) -> Array:
    """Transmission angle μ ∈ [0, π] (radians) at configurations ``(phi, sigma) (...)``: the angle at B
    between coupler (B→A) and follower (B→B0), by the law of cosines (independent of σ); NaN where
    the four-bar does not assemble."""
    phi = np.asarray(phi, dtype=float)
    A0, B0 = fb.ground
    A = A0 + fb.crank * np.stack([np.cos(phi), np.sin(phi)], axis=-1)
    e2 = np.sum((A - B0) ** 2, axis=-1)
    h, r2 = fb.coupler_length, fb.follower
    c = (h * h + r2 * r2 - e2) / (2.0 * h * r2)
    ok = np.abs(c) <= 1.0 + 1e-12
    return np.where(ok, np.arccos(np.clip(c, -1.0, 1.0)), np.nan)


# --- the full analysis --------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Analysis:
    """Everything ``fourbar check`` reports about a four-bar against a task (see :meth:`to_json`)."""

    fourbar: FourBar
    grashof: Grashof
    grashof_margin: float
    targets: Array  # (n, 3)
    closest: ClosestPoses
    defects: Defects
    transmission: Array  # (n,) radians
    folding: Array  # (3,)
    n_circuits: int
    crank_turns_fully: bool
    drivability: Drivability | None = None  # of the closest poses, the crank at A0
    assembly: Assembly | None = None  # None: computed from ``closest`` (see :func:`assembly`)

    def __post_init__(self) -> None:
        if self.assembly is None:
            object.__setattr__(self, "assembly", assembly(self.fourbar, self.closest))

    @property
    def assembled(self) -> bool:
        """Whether the four-bar assembles at every target (only then are defects computed)."""
        return bool(self.assembly is not None and self.assembly.assembled)

    @property
    def position_error(self) -> Array:
        """``(n,)``: distance between the coupler origins of target and closest pose."""
        return np.hypot(*(self.closest.pose[:, :2] - self.targets[:, :2]).T)

    @property
    def angle_error(self) -> Array:
        """``(n,)``: |Δθ| in radians, wrapped."""
        return np.abs(wrap(self.closest.pose[:, 2] - self.targets[:, 2]))

    def to_json(self) -> dict[str, Any]:
        """The ``fourbar check --json`` object (the key names are an interface, see the README):

        ``grashof``, ``grashof_margin``, ``crank_turns_fully``, ``circuits``, ``lengths``,
        ``closest`` (per target: ``target``, ``pose``, ``distance``, ``position_error``,
        ``angle_error_deg``, ``crank_angle_deg``, ``sigma``, ``circuit``, ``branch`` (0/1, null at a
        dead point), ``branches``, ``loop_parameter``, ``dead_point_sine``, ``transmission_angle_deg``),
        ``defects`` (``circuit``, ``branch``, ``order``, ``ordered``, ``targets_by_circuit``,
        ``targets_by_branch``, ``direction``), ``folding`` (``C1``, ``C2``, ``C3``),
        ``transmission`` (``min_deg``, ``max_deg``), ``rms`` (``distance``, ``position``),
        ``max_angle_error_deg``, ``assembly`` (:meth:`Assembly.to_json`).

        Where the four-bar does not assemble (:attr:`assembly`), the numbers that cannot be computed
        are ``null``: the defects (never judged from NaN), and per target that is not met its circuit.
        """
        d = self.defects
        asm = self.assembly
        assert asm is not None
        missing = set(asm.targets)
        pe, ae = self.position_error, self.angle_error
        rows = []
        for j in range(len(self.targets)):
            bs = sorted(d.branches[j])
            rows.append({
                "target": self.targets[j].tolist(),
                "pose": self.closest.pose[j].tolist(),
                "distance": _num(self.closest.distance[j]),
                "position_error": _num(pe[j]),
                "angle_error_deg": _num(np.degrees(ae[j])),
                "crank_angle_deg": _num(np.degrees(self.closest.crank_angle[j])),
                "sigma": _num(self.closest.sigma[j]),
                "circuit": None if j in missing else int(d.circuit[j]),
                "branch": bs[0] if len(bs) == 1 else None,
                "branches": bs,
                "loop_parameter": _num(d.u[j]),
                "dead_point_sine": _num(d.dead_point_sine[j]),
                "transmission_angle_deg": _num(np.degrees(self.transmission[j])),
            })
        mu = np.degrees(self.transmission)
        finite = mu[np.isfinite(mu)]
        return {
            "grashof": str(self.grashof),
            "grashof_margin": self.grashof_margin,
            "crank_turns_fully": self.crank_turns_fully,
            "circuits": self.n_circuits,
            "lengths": self.fourbar.lengths,
            "closest": rows,
            "defects": {
                "circuit": d.circuit_defect if asm.assembled else None,
                "branch": d.branch_defect if asm.assembled else None,
                "order": d.order_defect if asm.assembled else None,
                "ordered": d.ordered,
                "direction": d.direction,
                "targets_by_circuit": {str(k): [j for j in v if j not in missing]
                                       for k, v in d.targets_by_circuit().items() if k >= 0},
                "targets_by_branch": d.targets_by_branch(),
            },
            "folding": dict(zip(("C1", "C2", "C3"), self.folding.tolist(), strict=True)),
            "transmission": {
                "min_deg": float(finite.min()) if len(finite) else None,
                "max_deg": float(finite.max()) if len(finite) else None,
            },
            "rms": {
                "distance": _num(np.sqrt(np.mean(self.closest.distance ** 2))),
                "position": _num(np.sqrt(np.mean(pe ** 2))),
            },
            "max_angle_error_deg": _num(np.degrees(np.max(ae))) if len(ae) else None,
            "drivable": self.drivable_json(),
            "assembly": asm.to_json(),
        }

    def drivable_json(self) -> dict[str, Any] | None:
        """The ``drivable`` object: the judgement with the crank at A0 (:func:`pipeline.drivable.judge`:
        ``drivable``, ``reason``, ``arc``, ``working_range_deg``, ``direction``,
        ``transmission_over_range_deg``, ``min_transmission_deg``) and ``driver`` (``"A0"``). ``fourbar
        run`` and ``fourbar check`` add ``other_pivot`` (:func:`pipeline.drivable.fit_summary`)."""
        if self.drivability is None:
            return None
        return {**self.drivability.to_json(), "driver": "A0"}


def _num(x: Any) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


def check_inputs(fourbar: Any, task: Any, closest: Any) -> None:
    """Raise :class:`InputError` unless ``fourbar`` is a :class:`FourBar`, ``task`` has the ``poses``
    ``(n, 3)`` and ``metric`` of a :class:`pipeline.task.Task`, and ``closest`` is ``None`` or the
    :class:`ClosestPoses` of those ``n`` targets (what :func:`analyse` and
    :func:`pipeline.verify.verify` take)."""
    from .metric import Metric

    if not isinstance(fourbar, FourBar):
        raise InputError("fourbar", "must be a FourBar (see pipeline.load_fourbar), not "
                                    f"{type(fourbar).__name__}")
    poses = getattr(task, "poses", None)
    if not isinstance(getattr(task, "metric", None), Metric) or not isinstance(poses, np.ndarray) \
            or poses.ndim != 2 or poses.shape[1] != 3:
        raise InputError("task", f"must be a Task (see pipeline.load_task), not {type(task).__name__}")
    if closest is not None and (not isinstance(closest, ClosestPoses)
                                or np.shape(closest.pose) != poses.shape):
        raise InputError("closest", f"must be the ClosestPoses of the task's {len(poses)} targets "
                                    "(see pipeline.closest_poses), or None")


def analyse(fourbar: FourBar, task: Any, closest: ClosestPoses | None = None, mu_min: float = 0.0
            ) -> Analysis:
    """The full analysis of ``fourbar`` against ``task`` (a :class:`pipeline.task.Task`): Grashof type,
    closest poses (computed globally unless given), defects, transmission angles, folding margins, and
    whether the closest poses lie on one drivable arc with transmission bound ``mu_min`` (radians),
    the crank at A0 (:func:`pipeline.drivable.judge`). Arguments of another kind raise
    :class:`InputError` (:func:`check_inputs`)."""
    check_inputs(fourbar, task, closest)
    if isinstance(mu_min, bool) or not isinstance(mu_min, (int, float)) or not 0.0 <= mu_min < math.pi / 2:
        raise InputError("mu_min", f"must be an angle in radians from 0 to below π/2, not {mu_min!r}")
    if closest is None:
        closest = closest_poses(fourbar, task.poses, task.metric)
    d = defects(fourbar, closest, bool(task.ordered))
    drv = (judge(fourbar, *crank_labels(fourbar, closest.pose), mu_min, bool(task.ordered))
           if closest.assembled else None)
    lp = loops(fourbar)
    return Analysis(
        fourbar=fourbar,
        grashof=grashof(fourbar),
        grashof_margin=grashof_margin(fourbar),
        targets=np.asarray(task.poses, dtype=float),
        closest=closest,
        defects=d,
        transmission=transmission_angles(fourbar, closest.crank_angle, closest.sigma),
        folding=folding_margins(fourbar),
        n_circuits=len(lp),
        crank_turns_fully=bool(lp) and lp[0].kind == "full",
        drivability=drv,
    )
