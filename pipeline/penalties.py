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
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .circuits import defects, transmission_angles
from .closest import ClosestPoses
from .errors import InputError
from .fourbar import FourBar, configuration, crank_turns_fully, dyad_solve, loops
from .metric import Metric
from .se2 import Array, wrap

#: Parameter indices in s = (a1, b1, ξ1, η1, ρ1, a2, b2, ξ2, η2, ρ2).
_A1, _B1, _XI1, _ETA1, _RHO1, _A2, _B2, _XI2, _ETA2, _RHO2 = range(10)

#: Defaults per group (documented in the module doc).
DEFAULTS: dict[str, dict[str, Any]] = {
    "folding": {"enabled": True, "delta": 0.001, "offset": 0.004, "gain": 1.0, "weight": 1.0},
    "transmission": {"enabled": False, "min_deg": 30.0, "offset_deg": 2.0, "gain": 1.0, "weight": 10.0},
    "crank": {"enabled": False, "delta": 0.0, "offset": 0.02, "gain": 1.0, "weight": 1.0},
    "branch": {"enabled": False, "delta": 0.0, "offset": 0.02, "gain": 1.0, "weight": 1.0},
    "lengths": {"enabled": False, "min": None, "max": None, "offset": 0.05, "gain": 1.0, "weight": 1.0},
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
    """``C (3,)`` of eq. (4) and ``∂C/∂s (3, 10)``."""
    g, h, dg, dh = _length_gradients(fb)
    r1, r2 = fb.crank, fb.follower
    d1, d2 = _unit(_RHO1), _unit(_RHO2)
    N = np.array([r1 + r2 - g - h, r1 - r2 + g - h, r1 - r2 - g + h])
    dN = np.stack([d1 + d2 - dg - dh, d1 - d2 + dg - dh, d1 - d2 - dg + dh])
    P = r1 + r2 + g + h
    dP = d1 + d2 + dg + dh
    C = N**2 / P**2
    dC = (2.0 * N / P**2)[:, None] * dN - (2.0 * N**2 / P**3)[:, None] * dP[None, :]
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
@dataclass(frozen=True, eq=False)
class _Chart:
    """Per target, the chart the configuration is held in: the crank angle φ (``crank`` True, side σ)
    or, near a crank dead point, the follower angle ψ (side τ), whichever is better conditioned (as in
    :mod:`pipeline.closest`)."""

    crank: Array
    angle: Array
    side: Array


def closest_chart(fb: FourBar, closest: ClosestPoses, idx: Array) -> _Chart:
    """The chart of each closest pose ``idx (n,)``."""
    phi = np.asarray(closest.crank_angle, dtype=float)[idx]
    sig = np.asarray(closest.sigma, dtype=float)[idx]
    cfg = configuration(fb, phi, np.where(sig == 0, 1.0, sig))
    A0, B0 = complex(*fb.ground[0]), complex(*fb.ground[1])
    A, B = cfg.A, cfg.B
    sin_mu = np.abs(np.imag(np.conj(B - A) * (B - B0))) / fb.follower
    sin_la = np.abs(np.imag(np.conj(A - B) * (A - A0))) / fb.crank
    crank = ~(sin_mu < sin_la)
    tau = np.sign(np.imag(np.conj(A0 - B) * (A - B)))
    return _Chart(crank=crank, angle=np.where(crank, phi, np.angle(B - B0)),
                  side=np.where(crank, np.where(sig == 0, 1.0, sig), np.where(tau == 0, 1.0, tau)))


def _chart_values(s: Array, ch: _Chart, metric: Metric) -> tuple[Array, Array, Array]:
    """At chart parameters held fixed, for shape vectors ``s (..., 10)``: the embedded pose
    ``(..., n, 4)`` (:meth:`Metric.embed`), the signed transmission angle ``arg((A − B)/(B0 − B))``
    (μ is its magnitude) and the signed sine of the angle at the crank pin
    ``sin ∠(A→B0, A→B)`` (σ times the dead-point sine), each ``(..., n)``."""
    s = np.asarray(s, dtype=float)[..., None, :]
    A0 = s[..., _XI1] + 1j * s[..., _ETA1]
    B0 = s[..., _XI2] + 1j * s[..., _ETA2]
    a = s[..., _A1] + 1j * s[..., _B1]
    b = s[..., _A2] + 1j * s[..., _B2]
    r1, r2 = s[..., _RHO1], s[..., _RHO2]
    h = np.abs(b - a)
    P, Q = np.where(ch.crank, A0, B0), np.where(ch.crank, B0, A0)
    rp, rq = np.where(ch.crank, r1, r2), np.where(ch.crank, r2, r1)
    driven, other, _ = dyad_solve(P, rp, Q, rq, h, ch.angle, ch.side)
    A = np.where(ch.crank, driven, other)
    B = np.where(ch.crank, other, driven)
    rot = (B - A) * np.conj(b - a) / h**2
    t = A - rot * a
    pose = np.stack([t.real, t.imag, np.angle(rot)], axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):  # NaN where it does not assemble
        mu_s = np.angle((A - B) / (B0 - B))
        sin_a = np.imag(np.conj(B0 - A) * (B - A)) / (np.abs(B0 - A) * h)
    return metric.embed(pose), mu_s, sin_a


def following_quantities(fb: FourBar, closest: ClosestPoses, idx: Array, metric: Metric | None = None
                         ) -> tuple[Array, Array, Array, Array]:
    """The transmission angle ``μ_j ∈ [0, π]`` and the signed crank-pin sine at the closest poses
    ``idx (n,)``, with their
    gradients ``(n, 10)`` *following the closest pose*: the configuration slides along the motion as s
    changes, to first order as the closest point to the current closest pose ``p_j``,
    ``da_j/ds = −⟨∂p/∂s, ∂p/∂a⟩ / ⟨∂p/∂a, ∂p/∂a⟩`` (a the chart angle, inner products of the metric),
    so ``dC/ds = ∂C/∂s + ∂C/∂a · da/ds``. Partial derivatives by central differences (step
    ``FD_STEP`` times the four-bar's size in s, ``FD_STEP`` radians in a) of the closed-form chart
    functions. ``metric`` defaults to :meth:`Metric.default_for` the closest poses (the task's default
    metric, to first order, when the task gives no feature points).

    μ is not differentiable where it is 0 or π (a crank dead point); elsewhere its gradient is that of
    the signed angle times its sign, which stays finite as the dead point is approached (the gradient
    of cos μ would vanish there, and the row's distance to the bound blow up).

    Returns ``(mu, d_mu, sin_a, d_sin_a)``."""
    idx = np.asarray(idx, dtype=int)
    ch = closest_chart(fb, closest, idx)
    if metric is None:
        metric = Metric.default_for(np.asarray(closest.pose, dtype=float)[np.isfinite(closest.distance)])
    s0 = fb.params
    es = FD_STEP * fb.size
    steps = np.concatenate([np.eye(10), -np.eye(10)]) * es
    Y, cm, sa = _chart_values(np.concatenate([s0[None, :], s0 + steps]), ch, metric)
    Ys = (Y[1:11] - Y[11:]) / (2 * es)  # (10, n, 4)
    cms = wrap(cm[1:11] - cm[11:]) / (2 * es)
    sas = (sa[1:11] - sa[11:]) / (2 * es)
    plus = _Chart(ch.crank, ch.angle + FD_STEP, ch.side)
    minus = _Chart(ch.crank, ch.angle - FD_STEP, ch.side)
    Yp, cmp_, sap = _chart_values(s0[None, :], plus, metric)
    Ym, cmm, sam = _chart_values(s0[None, :], minus, metric)
    Ya = (Yp - Ym)[0] / (2 * FD_STEP)  # (n, 4)
    da = -np.einsum("lnk,nk->nl", Ys, Ya) / np.maximum(np.sum(Ya * Ya, axis=1), np.finfo(float).tiny)[:, None]
    dcm = cms.T + (wrap(cmp_ - cmm)[0] / (2 * FD_STEP))[:, None] * da
    dsa = sas.T + ((sap - sam)[0] / (2 * FD_STEP))[:, None] * da
    sign = np.where(cm[0] < 0, -1.0, 1.0)
    return np.abs(cm[0]), sign[:, None] * dcm, sa[0], dsa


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


def _rows(C: Array, dC: Array, delta: Any, offset: Any, group: dict[str, Any], names: list[str],
          weight: float, size: float, power: int = 1) -> tuple[list[Array], list[Array], list[str]]:
    """The active rows of quantities ``C (m,)`` with gradients ``dC (m, 10)`` (module doc, "Rows").

    ``power = 2``: C is a square (the folding margins); the distance to the target is measured on
    ``√C``, whose gradient does not vanish at the zero set."""
    C = np.asarray(C, dtype=float)
    delta = np.broadcast_to(np.asarray(delta, dtype=float), C.shape)
    offset = np.broadcast_to(np.asarray(offset, dtype=float), C.shape)
    ok = np.isfinite(C) & np.all(np.isfinite(dC), axis=1)
    act = ok & (C < delta + offset)
    if not np.any(act):
        return [], [], []
    C, dC, delta, offset = C[act], dC[act], delta[act], offset[act]
    a = activator(C, delta, offset)
    target = delta + offset
    if power == 2:
        r = np.sqrt(np.maximum(C, 0.0))
        dr = dC / (2.0 * np.maximum(r, np.finfo(float).tiny))[:, None]
        gap = np.sqrt(np.maximum(target, 0.0)) - r
    else:
        dr, gap = dC, target - C
    norm = np.linalg.norm(dr, axis=1)
    good = norm > 0
    if not np.any(good):
        return [], [], []
    n = dr[good] / norm[good, None]
    d = group["gain"] * gap[good] / norm[good]  # the parameter distance to the edge of the zone
    k = weight * group["weight"] * a[good] / size
    nm = [x for x, on in zip(names, act, strict=True) if on]
    return [k[:, None] * n], [k * d], [x for x, g in zip(nm, good, strict=True) if g]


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

    size = fourbar.size
    phi = np.asarray(closest.crank_angle, dtype=float)
    fin = np.isfinite(phi)
    idx = np.nonzero(fin)[0]
    if settings.on("folding"):
        C, dC = folding_quantities(fourbar)
        g = gr["folding"]
        add(_rows(C, dC, g["delta"], g["offset"], g, ["folding:C1", "folding:C2", "folding:C3"], scale,
                   size, power=2))
    if settings.on("transmission") and len(idx):
        g = gr["transmission"]
        mu0, off = math.radians(g["min_deg"]), math.radians(g["offset_deg"])
        mu, dmu, _, _ = following_quantities(fourbar, closest, idx, metric)
        C = np.concatenate([mu - mu0, math.pi - mu0 - mu])
        dC = np.concatenate([dmu, -dmu])
        nm = [f"transmission:min[{j}]" for j in idx] + [f"transmission:max[{j}]" for j in idx]
        add(_rows(C, dC, 0.0, off, g, nm, scale, size))
    if settings.on("crank"):
        g = gr["crank"]
        K, dK = crank_quantities(fourbar)
        add(_rows(K, dK, g["delta"], g["offset"], g, ["crank:K1", "crank:K2"], scale, size))
    if settings.on("branch") and len(idx) and not crank_turns_fully(fourbar) and loops(fourbar):
        g = gr["branch"]
        circ = np.asarray(closest.circuit)[idx]
        main = np.bincount(circ[circ >= 0]).argmax() if np.any(circ >= 0) else -1
        sel = idx[circ == main]
        sig = np.asarray(closest.sigma, dtype=float)[sel]
        ref = 1.0 if np.sum(sig > 0) >= np.sum(sig < 0) else -1.0
        _, _, sa, dsa = following_quantities(fourbar, closest, sel, metric)
        add(_rows(ref * sa, ref * dsa, g["delta"], g["offset"], g, [f"branch[{j}]" for j in sel],
                  scale, size))
    if settings.on("lengths"):
        g = gr["lengths"]
        C, dC, nm = length_quantities(fourbar, g["min"], g["max"])
        if len(C):
            add(_rows(C, dC, 0.0, g["offset"], g, nm, scale, size))
    if not As:
        return PenaltyRows.empty()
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
    d = defects(fourbar, closest, ordered)
    if d.circuit_defect:
        out.append("circuit")
    if d.branch_defect:
        out.append("branch")
    if d.order_defect:
        out.append("order")
    gr = settings.groups
    if settings.on("transmission"):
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

