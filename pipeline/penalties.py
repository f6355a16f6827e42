"""Penalty rows for the evolution (SPEC §5, seed paper §5, eq. (4)–(5)).

Every penalty is a smooth quantity ``C(s)`` of the ten shape parameters that must stay at or above a
minimal permissible value δ. With an offset σ > 0, an activator ``α`` shaped like the seed paper's
Figure 2,

    α(C) = 1 for C ≤ δ,   1 − smootherstep((C − δ)/σ) on [δ, δ + σ],   0 above δ + σ,

each active quantity adds one row of the form of eq. (5), ``k α(C) (∇_s C · ṡ − w) = 0``, to the
evolution's least-squares system. The row weight ``k = scale · weight / (|∇_s C| ℓ)`` (``ℓ``
the four-bar's largest link) normalises the gradient, so a row reads
``scale · weight · α · (n · ṡ − d) / ℓ`` with ``n = ∇C/|∇C|``: like a pose row, in metric-distance units
(``scale`` from the caller converts lengths to them). The penalty ``w = |∇C| d`` is positive wherever
``α > 0``: ``d = gain · (δ + σ − C)/|∇C|`` is the parameter distance, to first order, to the edge of the
active zone (for the folding margins, which are squares, it is measured on ``√C``, whose gradient does
not vanish where the four-bar folds). With ``gain = 1`` a full Gauss–Newton step (h = 1) asks C to
leave the zone. Gradients are analytic (tested against finite differences); g and h depend on the
pivots.

The quantities (all dimensionless):

``folding``
    ``C1, C2, C3`` of eq. (4) (C3 typo fixed, see :func:`pipeline.circuits.folding_margins`); C_i = 0
    exactly where the four-bar folds. Keeping them off zero keeps the circuit topology fixed.
``transmission``
    The transmission angle μ_j ∈ [0, π] (at B, between coupler and follower; law of cosines in the
    triangle A, B, B0) at each closest pose, and the two quantities ``μ_j − μ_min ≥ 0`` and
    ``π − μ_min − μ_j ≥ 0`` (radians; δ = 0, σ = the offset). The configuration is held in the better
    conditioned chart (crank angle φ_j, or the follower angle near a crank dead point) and follows the
    closest pose as s changes (:func:`following_quantities`); with φ_j simply held fixed the rows
    point the wrong way near a dead point, where the closest pose slides along the motion. μ (not
    cos μ) is used because the gradient of cos μ vanishes at the dead points.
``crank``
    The crank turns fully (Grashof crank-rocker or double-crank):
    ``(h + ρ2 − g − ρ1)/P ≥ δ`` and ``((g − ρ1)² − (h − ρ2)²)/P² ≥ δ``, ``P = ρ1 + ρ2 + g + h``.
``branch``
    For a rocking crank, ``σ* sin ∠(A→B0, A→B)`` (the signed sine of the angle at the crank pin, whose
    sign is the assembly sign σ) at each closest pose on the main circuit (σ* the branch of most
    targets), following the closest pose like the transmission angle: it is 0 exactly at a crank dead
    point, so keeping it positive keeps every target on one branch (no dead point between
    consecutive targets); a target already on the other branch is pushed towards the dead point and
    over it.
``lengths``
    Bounds on the four link lengths: ``L/L_min − 1 ≥ 0`` and ``1 − L/L_max ≥ 0``.

Settings (the task file's ``"penalties"`` object, or :meth:`PenaltySettings.from_json` from the API;
unknown keys and invalid values raise :class:`InputError` naming the field)::

    {"enabled": true,                                   # false: no rows, everything feasible
     "folding":      {"enabled": true,  "delta": 0.001, "offset": 0.004, "gain": 1, "weight": 1},
     "transmission": {"enabled": false, "min_deg": 30,  "offset_deg": 2, "gain": 1, "weight": 10},
     "crank":        {"enabled": false, "delta": 0.0,   "offset": 0.02,  "gain": 1, "weight": 1},
     "branch":       {"enabled": false, "delta": 0.0,   "offset": 0.02,  "gain": 1, "weight": 1},
     "lengths":      {"enabled": false, "min": null, "max": null, "offset": 0.05, "gain": 1,
                      "weight": 1}}

Every group may also be given as ``true``/``false`` (its defaults, on or off). ``folding.delta`` and
``folding.offset`` may be one number or three (per C_i). Giving a group's parameters without
``"enabled"`` turns it on. ``lengths.min``/``max``: a number (all four links) or an object with keys
``ground``, ``crank``, ``coupler``, ``follower``.

:func:`feasible` judges a result: no circuit, branch or order defect (order only for ordered tasks),
transmission angle within bounds when that penalty is on, crank turning fully when required, link
lengths within bounds when given.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .circuits import defects, transmission_angles
from .closest import ClosestPoses, metric_constants
from .drivable import crank_labels, judge
from .errors import InputError
from .fourbar import DEAD_POINT_TOL, FourBar, crank_turns_fully, loops
from .kernels import kernel
from .metric import Metric
from .se2 import Array

#: Parameter indices in s = (a1, b1, ξ1, η1, ρ1, a2, b2, ξ2, η2, ρ2).
_A1, _B1, _XI1, _ETA1, _RHO1, _A2, _B2, _XI2, _ETA2, _RHO2 = range(10)

#: Defaults per group (documented in the module doc).
DEFAULTS: dict[str, dict[str, Any]] = {
    "folding": {"enabled": True, "delta": 0.001, "offset": 0.004, "gain": 1.0, "weight": 1.0},
    "transmission": {"enabled": False, "min_deg": 30.0, "offset_deg": 2.0, "gain": 1.0, "weight": 10.0},
    "crank": {"enabled": False, "delta": 0.0, "offset": 0.02, "gain": 1.0, "weight": 1.0},
    "branch": {"enabled": False, "delta": 0.0, "offset": 0.02, "gain": 1.0, "weight": 1.0},
    "lengths": {"enabled": False, "min": None, "max": None, "offset": 0.05, "gain": 1.0, "weight": 1.0},
    "drivable": {"enabled": False},
}
LINKS = ("ground", "crank", "coupler", "follower")

#: Relative central-difference step of the quantities that follow the closest poses.
FD_STEP = 1e-6
#: Slack (degrees) allowed on the transmission bounds when judging feasibility (rounding only).
TRANSMISSION_TOL_DEG = 1e-6


def _check_number(v: Any, fld: str, lo: float | None = None, hi: float | None = None,
                  strict_lo: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError(fld, "must be a finite number")
    try:
        x = float(v)
    except OverflowError:  # an integer beyond any float
        x = math.inf
    if not math.isfinite(x):
        raise InputError(fld, "must be a finite number")
    if lo is not None and (x < lo or (strict_lo and x <= lo)):
        raise InputError(fld, f"must be {'>' if strict_lo else '≥'} {lo:g}")
    if hi is not None and x > hi:
        raise InputError(fld, f"must be ≤ {hi:g}")
    return x


def _parse_group(name: str, value: Any) -> dict[str, Any]:
    fld = f"penalties.{name}"
    out = dict(DEFAULTS[name])
    if isinstance(value, bool):
        out["enabled"] = value
        return out
    if not isinstance(value, dict):
        raise InputError(fld, "must be true, false or an object of settings")
    for k in value:
        if k not in out:
            raise InputError(f"{fld}.{k}", f"is not a setting; valid: {', '.join(out)}")
    out["enabled"] = True
    for k, v in value.items():
        f = f"{fld}.{k}"
        if k == "enabled":
            if not isinstance(v, bool):
                raise InputError(f, "must be true or false")
            out[k] = v
        elif k in ("gain", "weight"):
            out[k] = _check_number(v, f, 0.0, strict_lo=True)
        elif name == "folding" and k in ("delta", "offset"):
            vals = v if isinstance(v, list) else [v]
            if len(vals) not in (1, 3):
                raise InputError(f, "must be one number or a list of three (C1, C2, C3)")
            nums = [_check_number(x, f, 0.0, 1.0, strict_lo=(k == "offset")) for x in vals]
            out[k] = nums if len(nums) == 3 else nums[0]
        elif k == "min_deg":
            out[k] = _check_number(v, f, 0.0, 89.0)
        elif k == "offset_deg":
            out[k] = _check_number(v, f, 0.0, 90.0, strict_lo=True)
        elif k in ("min", "max"):
            if v is None:
                out[k] = None
            elif isinstance(v, dict):
                for link in v:
                    if link not in LINKS:
                        raise InputError(f"{f}.{link}", f"is not a link; valid: {', '.join(LINKS)}")
                out[k] = {link: _check_number(x, f"{f}.{link}", 0.0, strict_lo=True) for link, x in v.items()}
            else:
                x = _check_number(v, f, 0.0, strict_lo=True)
                out[k] = {link: x for link in LINKS}
        elif k == "delta":
            out[k] = _check_number(v, f, -1.0, 1.0)
        elif k == "offset":
            out[k] = _check_number(v, f, 0.0, 1.0, strict_lo=True)
    if name == "transmission" and out["min_deg"] + out["offset_deg"] >= 90.0:
        raise InputError(f"{fld}.offset_deg", "min_deg + offset_deg must be below 90")
    if name == "lengths" and out["min"] and out["max"]:
        for link in LINKS:
            lo, hi = out["min"].get(link), out["max"].get(link)
            if lo is not None and hi is not None and lo >= hi:
                raise InputError(f"{fld}.min", f"the {link} minimum must be below its maximum")
    return out


@dataclass(frozen=True)
class PenaltySettings:
    """Which penalties are on, and their parameters (module doc; built by :meth:`from_json`).

    ``options`` is the settings object as given (validated on construction); the resolved groups are
    :attr:`groups`.
    """

    enabled: bool = True
    options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_groups", _resolve(self.options))

    @property
    def groups(self) -> dict[str, dict[str, Any]]:
        """Resolved settings per group (defaults filled in)."""
        return self._groups  # type: ignore[attr-defined,no-any-return]

    def on(self, group: str) -> bool:
        """Whether a group's rows are produced (and its requirement judged by :func:`feasible`)."""
        return self.enabled and bool(self.groups[group]["enabled"])

    def active_groups(self) -> list[str]:
        return [g for g in DEFAULTS if self.on(g)]

    @property
    def drivable(self) -> bool:
        """Drivable mode: the closest poses are assigned on one drivable arc
        (:func:`pipeline.drivable.arc_closest`) instead of the folding, transmission and branch rows."""
        return self.on("drivable")

    def rows_mode(self) -> PenaltySettings:
        """The same requirements as penalty rows at the global closest poses (SPEC §5): drivable mode
        off, folding and branch rows on, the other groups as they are."""
        return PenaltySettings(enabled=self.enabled,
                               options={**self.options, "drivable": False, "folding": True, "branch": True})

    @property
    def transmission_bound(self) -> float:
        """μ_min in radians: the transmission group's ``min_deg`` when it is on, else 0."""
        return math.radians(self.groups["transmission"]["min_deg"]) if self.on("transmission") else 0.0

    @staticmethod
    def off() -> PenaltySettings:
        """No penalty rows; :func:`feasible` accepts everything."""
        return PenaltySettings(enabled=False)

    @staticmethod
    def from_json(obj: dict[str, Any] | None) -> PenaltySettings:
        """From a task file's ``"penalties"`` object (module doc); ``None`` or ``{}``: the defaults."""
        obj = {} if obj is None else obj
        if not isinstance(obj, dict):
            raise InputError("penalties", "must be an object of penalty settings")
        enabled = obj.get("enabled", True)
        if not isinstance(enabled, bool):
            raise InputError("penalties.enabled", "must be true or false")
        return PenaltySettings(enabled=enabled, options={k: v for k, v in obj.items() if k != "enabled"})

    def to_json(self) -> dict[str, Any]:
        """The resolved settings (all groups, defaults filled in)."""
        return {"enabled": self.enabled, **{k: dict(v) for k, v in self.groups.items()}}


def _resolve(options: dict[str, Any]) -> dict[str, dict[str, Any]]:
    if not isinstance(options, dict):
        raise InputError("penalties", "must be an object of penalty settings")
    for k in options:
        if k not in DEFAULTS:
            raise InputError(f"penalties.{k}", f"is not a penalty; valid: enabled, {', '.join(DEFAULTS)}")
    return {name: _parse_group(name, options[name]) if name in options else dict(DEFAULTS[name])
            for name in DEFAULTS}


#: The requirements of a default synthesis (``fourbar run`` and :func:`pipeline.synthesize` alike): the
#: closest poses on one drivable arc (one circuit, one branch, the task's order, no crank dead point)
#: with the transmission angle within [30°, 150°] everywhere on it. A task's own ``penalties`` object
#: overrides these groups one by one (``"enabled": false`` turns everything off: the plain evolution).
MIN_TRANSMISSION_DEG = 30.0
DEFAULT_PENALTIES: dict[str, Any] = {
    "drivable": True,
    "transmission": {"enabled": True, "min_deg": MIN_TRANSMISSION_DEG},
}
#: Today's penalty-row mode (SPEC §5), kept for comparison (``"drivable": false`` in a task, and
#: ``fourbar bench drivable``): folding, branch and transmission rows at the global closest poses.
ROW_PENALTIES: dict[str, Any] = {
    "drivable": False,
    "folding": True,
    "branch": True,
    "transmission": {"enabled": True, "min_deg": MIN_TRANSMISSION_DEG},
}


def default_settings(task_penalties: dict[str, Any] | None, enabled: bool = True) -> PenaltySettings:
    """The penalties of a synthesis: :data:`DEFAULT_PENALTIES` overridden group by group by a task's
    ``penalties`` object (one that turns drivable mode off overrides :data:`ROW_PENALTIES` instead: the
    penalty-row mode with its folding, branch and transmission rows), or none at all (``enabled=False``:
    the plain evolution of the seed paper)."""
    if not enabled:
        return PenaltySettings.off()
    given = task_penalties or {}
    settings = PenaltySettings.from_json({**DEFAULT_PENALTIES, **given})
    if settings.enabled and not settings.drivable:
        settings = PenaltySettings.from_json({**ROW_PENALTIES, **given})
    return settings


@dataclass(frozen=True, eq=False)
class PenaltyRows:
    """Rows ``A ṡ ≈ b`` (``A (m, 10)``, ``b (m,)``) with a name per row (the active penalties)."""

    A: Array
    b: Array
    names: list[str]

    @staticmethod
    def empty() -> PenaltyRows:
        return PenaltyRows(np.zeros((0, 10)), np.zeros(0), [])


# --- quantities and their gradients --------------------------------------------------------------
def _length_gradients(fb: FourBar) -> tuple[float, float, Array, Array]:
    """``g, h`` and their gradients ``(10,)`` w.r.t. s."""
    s = fb.params
    dx, dy = s[_XI2] - s[_XI1], s[_ETA2] - s[_ETA1]
    g = math.hypot(dx, dy)
    dg = np.zeros(10)
    dg[[_XI1, _ETA1, _XI2, _ETA2]] = np.array([-dx, -dy, dx, dy]) / g
    ex, ey = s[_A2] - s[_A1], s[_B2] - s[_B1]
    h = math.hypot(ex, ey)
    dh = np.zeros(10)
    dh[[_A1, _B1, _A2, _B2]] = np.array([-ex, -ey, ex, ey]) / h
    return g, h, dg, dh


def _unit(i: int) -> Array:
    e = np.zeros(10)
    e[i] = 1.0
    return e


def _crank_distance(fb: FourBar, phi: Array) -> tuple[Array, Array]:
    """``e_j = |A0 + ρ1 e^{iφ_j} − B0|`` ``(n,)`` and its gradient ``(n, 10)`` at fixed φ_j."""
    s = fb.params
    c, sn = np.cos(phi), np.sin(phi)
    vx = s[_XI1] + s[_RHO1] * c - s[_XI2]
    vy = s[_ETA1] + s[_RHO1] * sn - s[_ETA2]
    e = np.hypot(vx, vy)
    de = np.zeros((len(phi), 10))
    de[:, _XI1], de[:, _ETA1] = vx / e, vy / e
    de[:, _XI2], de[:, _ETA2] = -vx / e, -vy / e
    de[:, _RHO1] = (vx * c + vy * sn) / e
    return e, de


def folding_quantities(fb: FourBar) -> tuple[Array, Array]:
    """``C (3,)`` of eq. (4) and ``∂C/∂s (3, 10)`` (compiled: :func:`_folding_kernel`)."""
    C, dC = np.empty(3), np.empty((3, 10))
    _folding_kernel(fb.params, fb.ground_length, fb.coupler_length, C, dC)
    return C, dC


def cos_transmission(fb: FourBar, phi: Array) -> tuple[Array, Array]:
    """``cos μ_j (n,)`` at fixed crank angles ``phi (n,)`` (law of cosines) and its gradient ``(n, 10)``."""
    phi = np.atleast_1d(np.asarray(phi, dtype=float))
    _, h, _, dh = _length_gradients(fb)
    r2 = fb.follower
    e, de = _crank_distance(fb, phi)
    cm = (h * h + r2 * r2 - e * e) / (2.0 * h * r2)
    dcm = ((1.0 / r2 - cm / h)[:, None] * dh[None, :] + (1.0 / h - cm / r2)[:, None] * _unit(_RHO2)[None, :]
           - (e / (h * r2))[:, None] * de)
    return cm, dcm


def crank_quantities(fb: FourBar) -> tuple[Array, Array]:
    """``K (2,)`` (both ≥ 0 iff the crank turns fully, module doc) and ``∂K/∂s (2, 10)``."""
    g, h, dg, dh = _length_gradients(fb)
    r1, r2 = fb.crank, fb.follower
    d1, d2 = _unit(_RHO1), _unit(_RHO2)
    P = r1 + r2 + g + h
    dP = d1 + d2 + dg + dh
    n1, dn1 = h + r2 - g - r1, dh + d2 - dg - d1
    n2 = (g - r1) ** 2 - (h - r2) ** 2
    dn2 = 2.0 * (g - r1) * (dg - d1) - 2.0 * (h - r2) * (dh - d2)
    K = np.array([n1 / P, n2 / P**2])
    dK = np.stack([dn1 / P - n1 / P**2 * dP, dn2 / P**2 - 2.0 * n2 / P**3 * dP])
    return K, dK


def dead_point_quantity(fb: FourBar, phi: Array) -> tuple[Array, Array]:
    """``q_j = 1 − (x_j/h)²`` ``(n,)``: sin² of the angle at the crank pin, 0 at a crank dead point
    (negative where the four-bar does not assemble), at fixed crank angles, and ``∂q/∂s (n, 10)``."""
    phi = np.atleast_1d(np.asarray(phi, dtype=float))
    _, h, _, dh = _length_gradients(fb)
    r2 = fb.follower
    e, de = _crank_distance(fb, phi)
    x = (h * h - r2 * r2 + e * e) / (2.0 * e)
    dx = ((h / e)[:, None] * dh[None, :] - (r2 / e)[:, None] * _unit(_RHO2)[None, :]
          + (0.5 - (h * h - r2 * r2) / (2.0 * e * e))[:, None] * de)
    t = x / h
    q = 1.0 - t * t
    dq = (-2.0 * t / h)[:, None] * dx + (2.0 * t * t / h)[:, None] * dh[None, :]
    return q, dq


# --- quantities that follow the closest poses -----------------------------------------------------
def following_quantities(fb: FourBar, closest: ClosestPoses, idx: Array, metric: Metric | None = None
                         ) -> tuple[Array, Array, Array, Array]:
    """The transmission angle ``μ_j ∈ [0, π]`` and the signed crank-pin sine at the closest poses
    ``idx (n,)``, with their gradients ``(n, 10)`` *following the closest pose*: the configuration slides
    along the motion as s changes, to first order as the closest point to the current closest pose ``p_j``,
    ``da_j/ds = −⟨∂p/∂s, ∂p/∂a⟩ / ⟨∂p/∂a, ∂p/∂a⟩`` (a the chart angle: the crank angle φ, side σ, or near a
    crank dead point the follower angle ψ, side τ, whichever is better conditioned, as in
    :mod:`pipeline.closest`; inner products of the metric), so ``dC/ds = ∂C/∂s + ∂C/∂a · da/ds``. Partial
    derivatives by central differences (step ``FD_STEP`` times the four-bar's size in s, ``FD_STEP`` radians
    in a) of the closed-form chart functions: the pose embedded by :meth:`Metric.embed`, the signed
    transmission angle ``arg((A − B)/(B0 − B))`` (μ is its magnitude) and ``sin ∠(A→B0, A→B)`` (σ times the
    dead-point sine), at chart parameters held fixed. ``metric`` defaults to :meth:`Metric.default_for` the
    closest poses (the task's default metric, to first order, when the task gives no feature points).

    μ is not differentiable where it is 0 or π (a crank dead point); elsewhere its gradient is that of
    the signed angle times its sign, which stays finite as the dead point is approached (the gradient
    of cos μ would vanish there, and the row's distance to the bound blow up).

    Compiled (:func:`_following_kernel`, one loop over the targets with the arithmetic of the batched
    numpy form it replaced, operation for operation, so the differences are the same to the last bit).

    Returns ``(mu, d_mu, sin_a, d_sin_a)``."""
    if metric is None:
        metric = Metric.default_for(np.asarray(closest.pose, dtype=float)[np.isfinite(closest.distance)])
    idx = np.asarray(idx, dtype=np.int64).reshape(-1)
    phi = np.asarray(closest.crank_angle, dtype=float)[idx]
    sig = np.asarray(closest.sigma, dtype=float)[idx]
    n = len(idx)
    mu, sa, dmu, dsa = np.empty(n), np.empty(n), np.empty((n, 10)), np.empty((n, 10))
    M, J, cbar = metric_constants(metric)
    sm, sj, bx, by = math.sqrt(M), math.sqrt(J), cbar.real, cbar.imag  # the constants of Metric.embed
    _following_kernel(fb.params, fb.coupler_length, FD_STEP * fb.size, phi, sig, bx, by, sm, sj, mu, dmu,
                      sa, dsa)
    return mu, dmu, sa, dsa


def length_quantities(fb: FourBar, lo: dict[str, float] | None, hi: dict[str, float] | None
                      ) -> tuple[Array, Array, list[str]]:
    """``L/L_min − 1`` and ``1 − L/L_max`` for the bounded links, gradients ``(m, 10)``, names."""
    g, h, dg, dh = _length_gradients(fb)
    vals = {"ground": (g, dg), "crank": (fb.crank, _unit(_RHO1)), "coupler": (h, dh),
            "follower": (fb.follower, _unit(_RHO2))}
    C, dC, names = [], [], []
    for link in LINKS:
        L, dL = vals[link]
        if lo and link in lo:
            C.append(L / lo[link] - 1.0)
            dC.append(dL / lo[link])
            names.append(f"lengths:min:{link}")
        if hi and link in hi:
            C.append(1.0 - L / hi[link])
            dC.append(-dL / hi[link])
            names.append(f"lengths:max:{link}")
    return np.array(C), np.array(dC).reshape(-1, 10), names


# --- the rows ---------------------------------------------------------------------------------
def _smootherstep(t: Array) -> Array:
    t = np.clip(t, 0.0, 1.0)
    return t * t * t * (t * (6.0 * t - 15.0) + 10.0)


def activator(C: Array, delta: Array, offset: Array) -> Array:
    """α (paper Fig. 2): 1 at and below δ, smoothly (C²) to 0 at δ + σ."""
    return 1.0 - _smootherstep((np.asarray(C) - delta) / offset)


def penalty_value(C: Array, delta: Array, offset: Array, gain: float) -> Array:
    """w (paper Fig. 2): ``gain · (δ + σ − C)``, positive wherever α > 0."""
    return gain * np.maximum(np.asarray(delta) + offset - np.asarray(C), 0.0)


def _rows(C: Array, dC: Array, delta: Any, offset: Any, group: dict[str, Any],
          names: list[str] | Callable[[int], str], weight: float, size: float, power: int = 1
          ) -> tuple[list[Array], list[Array], list[str]]:
    """The active rows of quantities ``C (m,)`` with gradients ``dC (m, 10)`` (module doc, "Rows"),
    by :func:`_rows_kernel`; ``names`` lists the quantities' names, or gives the name of quantity
    ``i`` (so that only active rows are named).

    ``power = 2``: C is a square (the folding margins); the distance to the target is measured on
    ``√C``, whose gradient does not vanish at the zero set."""
    C = np.ascontiguousarray(C, dtype=float).reshape(-1)
    m = len(C)
    dC = np.ascontiguousarray(dC, dtype=float).reshape(m, 10)
    delta = np.full(m, float(delta)) if isinstance(delta, (int, float)) else \
        np.ascontiguousarray(np.broadcast_to(np.asarray(delta, dtype=float), (m,)))
    offset = np.full(m, float(offset)) if isinstance(offset, (int, float)) else \
        np.ascontiguousarray(np.broadcast_to(np.asarray(offset, dtype=float), (m,)))
    A, b, keep = np.empty((m, 10)), np.empty(m), np.empty(m, dtype=np.int64)
    k = _rows_kernel(C, dC, delta, offset, float(group["gain"]), weight * group["weight"], float(size),
                     power == 2, A, b, keep)
    if k == 0:
        return [], [], []
    name = names.__getitem__ if isinstance(names, list) else names
    return [A[:k]], [b[:k]], [name(int(i)) for i in keep[:k]]


def penalty_rows(fourbar: FourBar, closest: ClosestPoses, settings: PenaltySettings,
                 scale: float, *, metric: Metric | None = None) -> PenaltyRows:
    """The active penalty rows ``A (m, 10)``, ``b (m,)`` for ``fourbar`` at its closest poses.

    ``scale``: the weight that makes a row comparable with the pose rows (which are in
    metric-distance units). ``metric``: the task's metric, in which the transmission and branch rows
    let the closest poses slide along the motion (:func:`following_quantities`; default
    :meth:`Metric.default_for` the closest poses, right only for a task without feature points).
    Row names say which penalty (``folding:C1``, ``transmission:min[3]``, ``transmission:max[3]``,
    ``crank:K1``, ``branch[2]``, ``lengths:max:coupler``).
    """
    if not settings.enabled:
        return PenaltyRows.empty()
    gr = settings.groups
    As: list[Array] = []
    bs: list[Array] = []
    names: list[str] = []

    def add(parts: tuple[list[Array], list[Array], list[str]]) -> None:
        As.extend(parts[0])
        bs.extend(parts[1])
        names.extend(parts[2])

    on = {g: settings.on(g) for g in ("folding", "transmission", "crank", "branch", "lengths")}
    if settings.drivable:  # the arc keeps circuit, branch and transmission by construction
        on["folding"] = on["transmission"] = on["branch"] = False
    if not any(on.values()):  # (drivable mode's default: nothing to add, in every iteration)
        return PenaltyRows.empty()
    size = fourbar.size
    phi = np.asarray(closest.crank_angle, dtype=float)
    idx = np.nonzero(np.isfinite(phi))[0]
    lp = loops(fourbar) if on["branch"] and len(idx) else []
    branch = bool(lp) and lp[0].kind != "full"  # a rocking crank (not crank_turns_fully, assembles)
    # the per-target quantities do not depend on which targets are asked for: computed once for both
    follow = None
    if (on["transmission"] or branch) and len(idx):
        follow = following_quantities(fourbar, closest, idx, metric)
    if on["folding"]:
        C, dC = folding_quantities(fourbar)
        g = gr["folding"]
        add(_rows(C, dC, g["delta"], g["offset"], g, ["folding:C1", "folding:C2", "folding:C3"], scale,
                   size, power=2))
    if on["transmission"] and follow is not None:
        g = gr["transmission"]
        mu0, off = math.radians(g["min_deg"]), math.radians(g["offset_deg"])
        mu, dmu = follow[0], follow[1]
        C = np.concatenate([mu - mu0, math.pi - mu0 - mu])
        dC = np.concatenate([dmu, -dmu])
        nt = len(idx)
        add(_rows(C, dC, 0.0, off, g,
                  lambda i: f"transmission:min[{idx[i]}]" if i < nt else f"transmission:max[{idx[i - nt]}]",
                  scale, size))
    if on["crank"]:
        g = gr["crank"]
        K, dK = crank_quantities(fourbar)
        add(_rows(K, dK, g["delta"], g["offset"], g, ["crank:K1", "crank:K2"], scale, size))
    if branch and follow is not None:
        g = gr["branch"]
        circ = np.asarray(closest.circuit)[idx]
        main = np.bincount(circ[circ >= 0]).argmax() if np.any(circ >= 0) else -1
        on_main = circ == main
        sel = idx[on_main]
        sig = np.asarray(closest.sigma, dtype=float)[sel]
        ref = 1.0 if np.sum(sig > 0) >= np.sum(sig < 0) else -1.0
        sa, dsa = follow[2][on_main], follow[3][on_main]
        add(_rows(ref * sa, ref * dsa, g["delta"], g["offset"], g, lambda i: f"branch[{sel[i]}]",
                  scale, size))
    if on["lengths"]:
        g = gr["lengths"]
        C, dC, nm = length_quantities(fourbar, g["min"], g["max"])
        if len(C):
            add(_rows(C, dC, 0.0, g["offset"], g, nm, scale, size))
    if not As:
        return PenaltyRows.empty()
    if len(As) == 1:
        return PenaltyRows(As[0], bs[0], names)
    return PenaltyRows(np.concatenate(As, axis=0), np.concatenate(bs), names)


def feasible(fourbar: FourBar, closest: ClosestPoses, settings: PenaltySettings,
             ordered: bool) -> bool:
    """Whether a result meets every requirement the settings impose: no circuit, branch or order
    defect (order for ordered tasks), transmission angle within ``[μ_min, 180° − μ_min]`` at every
    closest pose when that penalty is on, a fully turning crank when ``crank`` is on, link lengths
    within bounds when ``lengths`` is on. With penalties off everything is feasible. Used to rank
    multi-start results."""
    return not violations(fourbar, closest, settings, ordered)


def violations(fourbar: FourBar, closest: ClosestPoses, settings: PenaltySettings,
               ordered: bool) -> list[str]:
    """The requirements :func:`feasible` finds broken, by name (empty when feasible)."""
    if not settings.enabled:
        return []
    if not closest.assembled:
        return ["assembly"]
    out = []
    gr = settings.groups
    if settings.drivable:
        phi, sigma = crank_labels(fourbar, closest.pose)
        if not judge(fourbar, phi, sigma, settings.transmission_bound, ordered).drivable:
            out.append("drivable")
    else:
        d = defects(fourbar, closest, ordered)
        if d.circuit_defect:
            out.append("circuit")
        if d.branch_defect:
            out.append("branch")
        if d.order_defect:
            out.append("order")
    if settings.on("transmission") and not settings.drivable:
        mu = np.degrees(transmission_angles(fourbar, closest.crank_angle, closest.sigma))
        lo = gr["transmission"]["min_deg"] - TRANSMISSION_TOL_DEG
        if not np.all((mu >= lo) & (mu <= 180.0 - lo)):
            out.append("transmission")
    if settings.on("crank") and not crank_turns_fully(fourbar):
        out.append("crank")
    if settings.on("lengths"):
        C, _, _ = length_quantities(fourbar, gr["lengths"]["min"], gr["lengths"]["max"])
        if np.any(C < 0):
            out.append("lengths")
    return out


#: The requirements that :func:`requirements` judges: those of the settings beyond the defects and
#: the drivable arc, which a run's report and ``fourbar check`` judge on their own.
REQUIREMENT_GROUPS = ("transmission", "crank", "lengths")


def requirements(fourbar: FourBar, closest: ClosestPoses | None, settings: PenaltySettings,
                 ordered: bool) -> dict[str, Any]:
    """The task's own requirements on a four-bar, beyond the defects and the drivable arc: the link
    lengths within the ``lengths`` bounds, a fully turning crank when ``crank`` is on, and (outside
    drivable mode, where the arc keeps it) the transmission angle within ``[μ_min, 180° − μ_min]`` at
    every closest pose when ``transmission`` is on.

    Returns ``{"met", "checked", "broken", "details"}``: whether every checked requirement is met,
    the groups checked and those broken (names of :data:`REQUIREMENT_GROUPS`), and one sentence per
    broken bound (``"crank 31.4 above its maximum 0.01"``). The transmission needs the closest poses
    (``closest`` assembled); the lengths and the crank are judged from the shape alone. With the
    penalties off nothing is checked."""
    checked = [g for g in REQUIREMENT_GROUPS if settings.on(g)
               and not (g == "transmission" and settings.drivable)]
    broken: list[str] = []
    details: list[str] = []
    if "lengths" in checked:
        lo, hi = settings.groups["lengths"]["min"] or {}, settings.groups["lengths"]["max"] or {}
        values = dict(zip(LINKS, (fourbar.ground_length, fourbar.crank, fourbar.coupler_length,
                                  fourbar.follower), strict=True))
        for link in LINKS:
            L = float(values[link])
            if link in lo and not L >= lo[link]:
                details.append(f"{link} {L:.4g} below its minimum {lo[link]:.4g}")
            if link in hi and not L <= hi[link]:
                details.append(f"{link} {L:.4g} above its maximum {hi[link]:.4g}")
        if details:
            broken.append("lengths")
    if "crank" in checked and not crank_turns_fully(fourbar):
        broken.append("crank")
        details.append("the crank does not turn fully (the crank requirement is on)")
    if "transmission" in checked:
        lo_deg = settings.groups["transmission"]["min_deg"]
        if closest is None or not closest.assembled:
            broken.append("transmission")
            details.append("the transmission angle cannot be judged: the four-bar does not assemble at "
                           "every target")
        else:
            mu = np.degrees(transmission_angles(fourbar, closest.crank_angle, closest.sigma))
            tol = lo_deg - TRANSMISSION_TOL_DEG
            if not np.all((mu >= tol) & (mu <= 180.0 - tol)):
                broken.append("transmission")
                details.append(f"transmission angle {np.min(mu):.4g}°–{np.max(mu):.4g}° at the closest "
                               f"poses, outside [{lo_deg:.4g}°, {180.0 - lo_deg:.4g}°]")
    return {"met": not broken, "checked": checked, "broken": broken, "details": details}



# --- compiled kernels ----------------------------------------------------------------------------
# Scalar loops with no allocation, compiled by numba and cached on disk like pipeline.closest's kernel.
# Each repeats the arithmetic of the batched numpy form it replaced operation for operation
# (complex numbers as real pairs, numpy's complex division and remainder), so that the central
# differences of following_quantities, where rounding is amplified by 1/step, agree to the last bit.
_TINY = float(np.finfo(float).tiny)
_TWO_PI = 2.0 * np.pi


@kernel
def _cdiv(nr: float, ni: float, dr: float, di: float) -> tuple[float, float]:
    """``(nr + i ni)/(dr + i di)`` as numpy divides complex numbers (Smith's method)."""
    if abs(dr) >= abs(di):
        if dr == 0.0 and di == 0.0:
            return nr / abs(dr), ni / abs(dr)
        rat = di / dr
        scl = 1.0 / (dr + di * rat)
        return (nr + ni * rat) * scl, (ni - nr * rat) * scl
    rat = dr / di
    scl = 1.0 / (di + dr * rat)
    return (nr * rat + ni) * scl, (ni * rat - nr) * scl


@kernel
def _wrap(a: float) -> float:
    """:func:`pipeline.se2.wrap` of one angle (numpy's floating remainder)."""
    w = (a + np.pi) % _TWO_PI - np.pi  # fmod, moved to [0, 2π) as numpy's remainder does
    return w + _TWO_PI if w <= -np.pi else w


@kernel
def _dyad(p0r: float, p0i: float, r: float, q0r: float, q0i: float, rho: float, h: float, ca: float,
          sa: float, sign: float) -> tuple[float, float, float, float]:
    """:func:`pipeline.fourbar.dyad_solve` of one configuration, the driver at angle ``a`` given as
    ``ca = cos a``, ``sa = sin a``: ``(Ar, Ai, Br, Bi)`` (B NaN where the circles do not meet)."""
    ar = p0r + r * ca
    ai = p0i + r * sa
    vr, vi = q0r - ar, q0i - ai
    e = math.hypot(vr, vi)
    ur, ui = _cdiv(vr, vi, e, 0.0)
    x = (h * h - rho * rho + e * e) / (2.0 * e)
    h2 = h * h - x * x
    height = math.sqrt(max(h2, 0.0)) if h2 >= -DEAD_POINT_TOL * h * h else np.nan
    wi = sign * height
    return ar, ai, ar + (ur * x - ui * wi), ai + (ur * wi + ui * x)


@kernel
def _chart_eval(s: Array, crank: bool, ca: float, sa: float, side: float, bx: float, by: float, sm: float,
                sj: float, Y: Array) -> tuple[float, float]:
    """At a chart angle held fixed (``ca, sa``: its cosine and sine), for the shape vector ``s (10,)``:
    the embedded pose into
    ``Y (4,)`` (:meth:`Metric.embed`); returns the signed transmission angle ``arg((A − B)/(B0 − B))``
    and the signed crank-pin sine ``sin ∠(A→B0, A→B)`` (NaN where it does not assemble)."""
    a0r, a0i, b0r, b0i = s[_XI1], s[_ETA1], s[_XI2], s[_ETA2]
    car, cai = s[_A2] - s[_A1], s[_B2] - s[_B1]  # b − a
    h = math.hypot(car, cai)
    if crank:
        dr_, di_, or_, oi_ = _dyad(a0r, a0i, s[_RHO1], b0r, b0i, s[_RHO2], h, ca, sa, side)
        Ar, Ai, Br, Bi = dr_, di_, or_, oi_
    else:
        dr_, di_, or_, oi_ = _dyad(b0r, b0i, s[_RHO2], a0r, a0i, s[_RHO1], h, ca, sa, side)
        Ar, Ai, Br, Bi = or_, oi_, dr_, di_
    dr, di = Br - Ar, Bi - Ai
    pr, pi = dr * car - di * (-cai), dr * (-cai) + di * car  # (B − A) conj(b − a)
    rr, ri = _cdiv(pr, pi, h * h, 0.0)
    tr = Ar - (rr * s[_A1] - ri * s[_B1])
    ti = Ai - (rr * s[_B1] + ri * s[_A1])
    th = math.atan2(ri, rr)
    c, sn = math.cos(th), math.sin(th)
    Y[0] = sm * (c * bx - sn * by + tr)
    Y[1] = sm * (sn * bx + c * by + ti)
    Y[2] = sj * c
    Y[3] = sj * sn
    mr, mi = _cdiv(Ar - Br, Ai - Bi, b0r - Br, b0i - Bi)
    c1r, c1i = b0r - Ar, b0i - Ai
    sin_a = (c1r * (Bi - Ai) + (-c1i) * (Br - Ar)) / (math.hypot(c1r, c1i) * h)
    return math.atan2(mi, mr), sin_a


@kernel
def _following_kernel(s0: Array, h: float, es: float, phi: Array, sig: Array, bx: float, by: float,
                      sm: float, sj: float, mu: Array, dmu: Array, sa: Array, dsa: Array) -> None:
    """:func:`following_quantities` for the closest poses at crank angles ``phi (n,)`` and signs
    ``sig (n,)`` of the four-bar ``s0 (10,)`` (coupler length ``h``; shape step ``es``); the metric's
    embedding constants ``bx, by`` (barycenter), ``sm = √M``, ``sj = √J``. Fills ``mu, sa (n,)`` and
    ``dmu, dsa (n, 10)``."""
    a0r, a0i, b0r, b0i = s0[_XI1], s0[_ETA1], s0[_XI2], s0[_ETA2]
    r1, r2 = s0[_RHO1], s0[_RHO2]
    s = s0.copy()
    Yr, cv, sv = np.empty((23, 4)), np.empty(23), np.empty(23)
    Ys = np.empty((10, 4))
    cms, sas, da = np.empty(10), np.empty(10), np.empty(10)
    two_es, two_fd = 2 * es, 2 * FD_STEP
    for j in range(len(phi)):
        # the chart of the closest pose: the crank angle, or the follower angle near a dead point
        sg = 1.0 if sig[j] == 0 else sig[j]
        Ar, Ai, Br, Bi = _dyad(a0r, a0i, r1, b0r, b0i, r2, h, math.cos(phi[j]), math.sin(phi[j]), sg)
        sin_mu = abs((Br - Ar) * (Bi - b0i) + (-(Bi - Ai)) * (Br - b0r)) / r2
        sin_la = abs((Ar - Br) * (Ai - a0i) + (-(Ai - Bi)) * (Ar - a0r)) / r1
        crank = not (sin_mu < sin_la)
        if crank:
            angle, side = phi[j], sg
        else:
            tau = np.sign((a0r - Br) * (Ai - Bi) + (-(a0i - Bi)) * (Ar - Br))
            angle, side = math.atan2(Bi - b0i, Br - b0r), (1.0 if tau == 0 else tau)
        ca, sa_ = math.cos(angle), math.sin(angle)
        ap, am = angle + FD_STEP, angle - FD_STEP
        cap, sap, cam, sam = math.cos(ap), math.sin(ap), math.cos(am), math.sin(am)
        # 23 evaluations at one call site (compiles once): s0 ± es e_k, then s0, then the angle ± FD_STEP
        for r in range(23):
            k = r // 2
            c_, s__ = ca, sa_
            if r < 20:
                s[k] = s0[k] + (es if r % 2 == 0 else -es)
            elif r == 21:
                c_, s__ = cap, sap
            elif r == 22:
                c_, s__ = cam, sam
            cr, sr = _chart_eval(s, crank, c_, s__, side, bx, by, sm, sj, Yr[r])
            cv[r], sv[r] = cr, sr
            if r < 20:
                s[k] = s0[k]
        for k in range(10):
            for i in range(4):
                Ys[k, i] = (Yr[2 * k, i] - Yr[2 * k + 1, i]) / two_es
            cms[k] = _wrap(cv[2 * k] - cv[2 * k + 1]) / two_es
            sas[k] = (sv[2 * k] - sv[2 * k + 1]) / two_es
        c0, s_0 = cv[20], sv[20]
        cp, sp, cm, sm_ = cv[21], sv[21], cv[22], sv[22]
        Yp, Ym = Yr[21], Yr[22]
        yy = 0.0
        for i in range(4):
            Ym[i] = (Yp[i] - Ym[i]) / two_fd  # Ya
            yy += Ym[i] * Ym[i]
        yy = max(yy, _TINY)
        for k in range(10):
            dot = 0.0
            for i in range(4):
                dot += Ys[k, i] * Ym[i]
            da[k] = -dot / yy
        dc_a = _wrap(cp - cm) / two_fd
        ds_a = (sp - sm_) / two_fd
        sgn = -1.0 if c0 < 0 else 1.0
        mu[j] = abs(c0)
        sa[j] = s_0
        for k in range(10):
            dmu[j, k] = sgn * (cms[k] + dc_a * da[k])
            dsa[j, k] = sas[k] + ds_a * da[k]


@kernel
def _folding_kernel(s: Array, g: float, h: float, C: Array, dC: Array) -> None:
    """:func:`folding_quantities`: ``C (3,)``, ``dC (3, 10)`` of ``s (10,)`` with ground length ``g``
    and coupler length ``h``."""
    r1, r2 = s[_RHO1], s[_RHO2]
    dg, dh = np.zeros(10), np.zeros(10)
    dx, dy = s[_XI2] - s[_XI1], s[_ETA2] - s[_ETA1]
    dg[_XI1], dg[_ETA1], dg[_XI2], dg[_ETA2] = -dx / g, -dy / g, dx / g, dy / g
    ex, ey = s[_A2] - s[_A1], s[_B2] - s[_B1]
    dh[_A1], dh[_B1], dh[_A2], dh[_B2] = -ex / h, -ey / h, ex / h, ey / h
    N = (r1 + r2 - g - h, r1 - r2 + g - h, r1 - r2 - g + h)
    sg = ((1.0, 1.0, -1.0, -1.0), (1.0, -1.0, 1.0, -1.0), (1.0, -1.0, -1.0, 1.0))  # ρ1, ρ2, g, h
    P = r1 + r2 + g + h
    P2, P3 = P**2, math.pow(P, 3.0)
    for i in range(3):
        c1, c2 = 2.0 * N[i] / P2, 2.0 * N[i] ** 2 / P3
        C[i] = N[i] ** 2 / P2
        for k in range(10):
            d1 = 1.0 if k == _RHO1 else 0.0
            d2 = 1.0 if k == _RHO2 else 0.0
            dN = sg[i][0] * d1 + sg[i][1] * d2 + sg[i][2] * dg[k] + sg[i][3] * dh[k]
            dP = d1 + d2 + dg[k] + dh[k]
            dC[i, k] = c1 * dN - c2 * dP


@kernel
def _rows_kernel(C: Array, dC: Array, delta: Array, offset: Array, gain: float, weight: float, size: float,
                 square: bool, A: Array, b: Array, keep: Array) -> int:
    """:func:`_rows`: writes the active rows into ``A (m, 10)``, ``b (m,)`` and their quantities'
    indices into ``keep (m,)``; returns how many. ``square``: C is a square (measured on √C)."""
    k = 0
    dr = np.empty(10)
    for i in range(len(C)):
        ok = np.isfinite(C[i])
        for j in range(10):
            ok = ok and np.isfinite(dC[i, j])
        target = delta[i] + offset[i]
        if not (ok and C[i] < target):
            continue
        t = min(max((C[i] - delta[i]) / offset[i], 0.0), 1.0)
        act = 1.0 - t * t * t * (t * (6.0 * t - 15.0) + 10.0)
        if square:
            r = math.sqrt(max(C[i], 0.0))
            den = 2.0 * max(r, _TINY)
            for j in range(10):
                dr[j] = dC[i, j] / den
            gap = math.sqrt(max(target, 0.0)) - r
        else:
            for j in range(10):
                dr[j] = dC[i, j]
            gap = target - C[i]
        # numpy's pairwise sum of ten squares (eight partial sums, then the rest)
        p = np.empty(8)
        for j in range(8):
            p[j] = dr[j] * dr[j]
        ss = ((p[0] + p[1]) + (p[2] + p[3])) + ((p[4] + p[5]) + (p[6] + p[7]))
        ss += dr[8] * dr[8]
        ss += dr[9] * dr[9]
        norm = math.sqrt(ss)
        if not norm > 0:
            continue
        w = weight * act / size
        for j in range(10):
            A[k, j] = w * (dr[j] / norm)
        b[k] = w * (gain * gap / norm)
        keep[k] = i
        k += 1
    return k
