"""The planar four-bar: its ten shape parameters, lengths, Grashof type and motion (SPEC §1, §6).

Ground pivots ``A0 = (ξ1, η1)``, ``B0 = (ξ2, η2)`` in the world; moving pivots ``a = (a1, b1)``,
``b = (a2, b2)`` in the coupler frame; crank ``ρ1 = |A0 A|`` (the driven link) and follower
``ρ2 = |B0 B|``. The shape vector of the seed paper is
``s = (a1, b1, ξ1, η1, ρ1, a2, b2, ξ2, η2, ρ2)``.

Motion. For a crank angle φ (the absolute angle of A0→A) the crank pin is ``A = A0 + ρ1 e^{iφ}``; the
follower pin ``B`` is one of the two intersections of the circle about ``A`` of radius ``h = |a − b|``
and the circle about ``B0`` of radius ``ρ2``. The assembly sign ``σ = ±1`` is the side of the line
A→B0 on which B lies (``σ = sign(cross(B0 − A, B − A))``). The coupler pose maps ``a ↦ A``, ``b ↦ B``.

Topology (SPEC §6). The crank angles at which the linkage assembles are those with
``|h − ρ2| ≤ |A(φ) − B0| ≤ h + ρ2``: the whole circle, one interval, or two intervals symmetric about
the direction of A0→B0. The motion's connected components (circuits) are then

* the whole circle: two closed loops, one for each σ (the crank turns fully on either circuit);
* one interval: one loop, σ = +1 from one dead point to the other and σ = −1 back (non-Grashof);
* two intervals: two loops, one per interval, each made of both σ-branches (Grashof, crank rocks).

Each loop has a parameter ``u ∈ [0, 1)``. On a rocking loop ``φ = m − r cos 2πu``, so samples that are
uniform in ``u`` cluster at the dead points, where the motion moves fastest per unit of crank angle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .errors import InputError
from .se2 import Array, wrap

#: ``h2`` (squared height of the follower pin over the line A→B0) above ``−DEAD_POINT_TOL · h²`` is
#: taken as assembled, with the height clamped to zero: it absorbs the rounding at an exact dead point.
DEAD_POINT_TOL = 1e-12

#: Relative tolerance on ``(p + q) − (s + l)`` below which a four-bar is classed as a change point.
CHANGE_POINT_TOL = 1e-9

PARAM_NAMES = ("a1", "b1", "xi1", "eta1", "rho1", "a2", "b2", "xi2", "eta2", "rho2")

#: Largest magnitude accepted for any coordinate or length of a four-bar file.
MAX_MAGNITUDE = 1e9


class Grashof(StrEnum):
    """Grashof type of a four-bar with respect to its crank (the link at A0)."""

    CRANK_ROCKER = "crank-rocker"
    DOUBLE_CRANK = "double-crank"
    DOUBLE_ROCKER = "double-rocker"
    ROCKER_CRANK = "rocker-crank"
    NON_GRASHOF = "non-Grashof"
    CHANGE_POINT = "change-point"


@dataclass(frozen=True, eq=False)
class FourBar:
    """A four-bar in the canonical form of SPEC §1 (arrays are copied and made read-only)."""

    ground: Array  # (2, 2): A0, B0 in the world
    coupler: Array  # (2, 2): a, b in the coupler frame
    crank: float  # ρ1
    follower: float  # ρ2

    def __post_init__(self) -> None:
        for name in ("ground", "coupler"):
            arr = np.array(getattr(self, name), dtype=float)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "crank", float(self.crank))
        object.__setattr__(self, "follower", float(self.follower))

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state.pop("_params", None)  # made again when asked for (read-only, as the kernels expect)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        for name in ("ground", "coupler"):  # read-only again (pickle does not keep the flag)
            self.__dict__[name].setflags(write=False)

    # --- construction ----------------------------------------------------------------------------
    @staticmethod
    def from_json(obj: Any, field: str = "fourbar") -> FourBar:
        """Read ``{"ground": [[ξ1, η1], [ξ2, η2]], "coupler": [[a1, b1], [a2, b2]], "crank": ρ1,
        "follower": ρ2}``; raises :class:`InputError` naming the bad field."""
        if not isinstance(obj, dict):
            raise InputError(field, "must be an object with keys ground, coupler, crank, follower")
        missing = [k for k in ("ground", "coupler", "crank", "follower") if k not in obj]
        if missing:
            raise InputError(f"{field}.{missing[0]}", "is missing (a four-bar needs ground, coupler, "
                             "crank and follower)")
        pts = {k: _point_pair(obj[k], f"{field}.{k}") for k in ("ground", "coupler")}
        lens = {k: _length(obj[k], f"{field}.{k}") for k in ("crank", "follower")}
        fb = FourBar(pts["ground"], pts["coupler"], lens["crank"], lens["follower"])
        if fb.ground_length <= 0:
            raise InputError(f"{field}.ground", "the two ground pivots coincide; they must differ")
        if fb.coupler_length <= 0:
            raise InputError(f"{field}.coupler", "the two moving pivots coincide; they must differ")
        return fb

    def to_json(self) -> dict[str, Any]:
        """The JSON form of SPEC §1 (plain floats, full precision)."""
        return {
            "ground": self.ground.tolist(),
            "coupler": self.coupler.tolist(),
            "crank": self.crank,
            "follower": self.follower,
        }

    @staticmethod
    def from_params(s: ArrayLike) -> FourBar:
        """From the seed paper's ten shape parameters ``s = (a1, b1, ξ1, η1, ρ1, a2, b2, ξ2, η2, ρ2)``."""
        s = np.asarray(s, dtype=float)
        return FourBar(
            ground=np.array([[s[2], s[3]], [s[7], s[8]]]),
            coupler=np.array([[s[0], s[1]], [s[5], s[6]]]),
            crank=s[4],
            follower=s[9],
        )

    @property
    def params(self) -> Array:
        """The ten shape parameters ``(10,)`` in the seed paper's order (read-only; made once, as the
        evolution reads them in every iteration)."""
        s = self.__dict__.get("_params")
        if s is None:
            (xi1, eta1), (xi2, eta2) = self.ground.tolist()
            (a1, b1), (a2, b2) = self.coupler.tolist()
            s = np.array([a1, b1, xi1, eta1, self.crank, a2, b2, xi2, eta2, self.follower])
            s.setflags(write=False)
            self.__dict__["_params"] = s
        return s

    # --- derived lengths -------------------------------------------------------------------------
    @property
    def ground_length(self) -> float:
        """``g = |A0 B0|``."""
        (x1, y1), (x2, y2) = self.ground.tolist()
        return math.hypot(x2 - x1, y2 - y1)

    @property
    def coupler_length(self) -> float:
        """``h = |a − b|``."""
        (x1, y1), (x2, y2) = self.coupler.tolist()
        return math.hypot(x2 - x1, y2 - y1)

    @property
    def lengths(self) -> dict[str, float]:
        """Link lengths by name: ground g, crank ρ1, coupler h, follower ρ2."""
        return {
            "ground": self.ground_length,
            "crank": self.crank,
            "coupler": self.coupler_length,
            "follower": self.follower,
        }

    @property
    def size(self) -> float:
        """A length scale of the linkage: the largest link length."""
        return max(self.lengths.values())

    def is_finite(self) -> bool:
        """All parameters finite, both lengths positive."""
        return bool(np.all(np.isfinite(self.params)) and self.crank > 0 and self.follower > 0)


def _point_pair(value: Any, field: str) -> Array:
    try:
        arr = np.asarray(value, dtype=float)
    except OverflowError:  # an integer beyond any float
        raise InputError(field, f"coordinates must be at most {MAX_MAGNITUDE:g} in magnitude") from None
    except (TypeError, ValueError):
        raise InputError(field, "must be two [x, y] points of numbers") from None
    if arr.shape != (2, 2) or not _numbers_only(value):
        raise InputError(field, "must be two [x, y] points of numbers, e.g. [[0, 0], [1, 0]]")
    if not np.all(np.isfinite(arr)):
        raise InputError(field, "must be finite numbers (no NaN or infinity)")
    if np.any(np.abs(arr) > MAX_MAGNITUDE):
        raise InputError(field, f"coordinates must be at most {MAX_MAGNITUDE:g} in magnitude")
    return arr


def _length(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(field, "must be a positive number")
    if isinstance(value, int) and abs(value) > MAX_MAGNITUDE:  # also one beyond any float
        raise InputError(field, f"must be at most {MAX_MAGNITUDE:g}")
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise InputError(field, "must be a positive finite number")
    if v > MAX_MAGNITUDE:
        raise InputError(field, f"must be at most {MAX_MAGNITUDE:g}")
    return v


def _numbers_only(value: Any) -> bool:
    """Whether ``value`` (nested lists, tuples or a numeric array) holds only numbers: no booleans and
    no strings, which ``np.asarray(…, dtype=float)`` would turn into numbers ("6.4" into 6.4)."""
    if isinstance(value, np.ndarray):
        return value.dtype.kind in "iuf"
    if isinstance(value, (list, tuple)):
        return all(_numbers_only(x) for x in value)
    number = isinstance(value, (int, float, np.integer, np.floating))
    return number and not isinstance(value, (bool, np.bool_))


# --- Grashof classification ---------------------------------------------------------------------
def grashof(fb: FourBar) -> Grashof:
    """Grashof type with respect to the crank (SPEC §6)."""
    lens = fb.lengths
    v = sorted(lens.values())
    margin = (v[1] + v[2]) - (v[0] + v[3])
    if abs(margin) <= CHANGE_POINT_TOL * sum(v):
        return Grashof.CHANGE_POINT
    if margin < 0:
        return Grashof.NON_GRASHOF
    shortest = min(lens, key=lambda k: lens[k])
    return {
        "crank": Grashof.CRANK_ROCKER,
        "ground": Grashof.DOUBLE_CRANK,
        "coupler": Grashof.DOUBLE_ROCKER,
        "follower": Grashof.ROCKER_CRANK,
    }[shortest]


def grashof_margin(fb: FourBar) -> float:
    """``(p + q) − (s + l)``: positive for Grashof, negative for non-Grashof, 0 at a change point."""
    v = sorted(fb.lengths.values())
    return (v[1] + v[2]) - (v[0] + v[3])


# --- assembly -----------------------------------------------------------------------------------
def _c(p: ArrayLike) -> complex | Array:
    p = np.asarray(p, dtype=float)
    return p[..., 0] + 1j * p[..., 1]


@dataclass(frozen=True, eq=False)
class Configuration:
    """Batched configurations of a four-bar (all arrays share the batch shape of the crank angles).

    ``A``, ``B`` are the crank and follower pins as complex numbers (x + iy); ``pose`` is ``(..., 3)``;
    ``valid`` says where the linkage assembles (elsewhere the other fields are NaN).
    """

    phi: Array
    sigma: Array
    A: Array
    B: Array
    pose: Array
    valid: Array


def dyad_solve(
    P0: ArrayLike, r: ArrayLike, Q0: ArrayLike, rho: ArrayLike, h: ArrayLike, angle: ArrayLike,
    sign: ArrayLike,
) -> tuple[Array, Array, Array]:
    """The pin positions of a four-bar driven at pivot ``P0`` (all complex, broadcast).

    The driver pin is ``A = P0 + r e^{i angle}``; the other pin ``B`` is at distance ``h`` from A and
    ``rho`` from ``Q0``, on the side ``sign`` of the line A→Q0. Returns ``(A, B, valid)``; B is NaN
    where the circles do not meet (also where A lies on ``Q0``: there no circle of B is defined).
    """
    P0, Q0 = np.asarray(P0, dtype=complex), np.asarray(Q0, dtype=complex)
    r, rho = np.asarray(r, dtype=float), np.asarray(rho, dtype=float)
    A = P0 + r * np.exp(1j * np.asarray(angle, dtype=float))
    v = Q0 - A
    e = np.abs(v)
    h = np.asarray(h, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # e = 0: NaN, not a warning
        u = v / e
        x = (h * h - rho * rho + e * e) / (2.0 * e)
        h2 = h * h - x * x
        valid = h2 >= -DEAD_POINT_TOL * h * h
        height = np.sqrt(np.where(valid, np.maximum(h2, 0.0), np.nan))
        B = A + u * (x + 1j * np.asarray(sign, dtype=float) * height)
    return A, B, valid


def configuration(fb: FourBar, phi: ArrayLike, sigma: ArrayLike) -> Configuration:
    """Configurations at crank angles ``phi (...)`` and assembly signs ``sigma (...)`` (broadcast)."""
    phi, sigma = np.broadcast_arrays(np.asarray(phi, dtype=float), np.asarray(sigma, dtype=float))
    A0, B0 = _c(fb.ground[0]), _c(fb.ground[1])
    a, b = _c(fb.coupler[0]), _c(fb.coupler[1])
    A, B, valid = dyad_solve(A0, fb.crank, B0, fb.follower, fb.coupler_length, phi, sigma)
    with np.errstate(invalid="ignore", divide="ignore"):  # (a coupler too short to square: NaN poses)
        rot = (B - A) * np.conj(b - a) / fb.coupler_length**2  # e^{iθ}
    t = A - rot * a
    pose = np.stack([t.real, t.imag, np.angle(rot)], axis=-1)
    return Configuration(phi=phi, sigma=sigma, A=A, B=B, pose=pose, valid=valid)


def transmission_angle(fb: FourBar, A: ArrayLike, B: ArrayLike) -> Array:
    """The transmission angle μ ∈ [0, π] at B between coupler (B→A) and follower (B→B0), radians."""
    B0 = _c(fb.ground[1])
    return np.abs(np.angle((np.asarray(A) - B) / (B0 - np.asarray(B))))



def sigma_of(fb: FourBar, A: ArrayLike, B: ArrayLike) -> Array:
    """Assembly sign ``sign(cross(B0 − A, B − A))`` (0 exactly at a dead point)."""
    B0 = _c(fb.ground[1])
    A, B = np.asarray(A), np.asarray(B)
    return np.sign(np.imag(np.conj(B0 - A) * (B - A)))


def pins_of_pose(fb: FourBar, pose: ArrayLike) -> tuple[Array, Array]:
    """World positions (complex) of the moving pivots a, b under coupler poses ``(..., 3)``."""
    p = np.asarray(pose, dtype=float)
    rot = np.exp(1j * p[..., 2])
    t = p[..., 0] + 1j * p[..., 1]
    return t + rot * _c(fb.coupler[0]), t + rot * _c(fb.coupler[1])


# --- topology -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Loop:
    """One circuit of the motion in the crank chart, with parameter ``u ∈ [0, 1)``.

    ``kind == "full"``: the crank turns fully, ``φ = start + 2πu`` on the fixed sign ``sigma``.
    ``kind == "rock"``: ``φ = mid − half cos 2πu``, σ = +1 for ``u ∈ [0, ½]`` and −1 after; the dead
    points are at ``u = 0`` and ``u = ½``.
    """

    kind: str
    start: float  # "full": the angle at u = 0; "rock": the midpoint of the interval
    half: float  # "rock": half the width of the crank interval
    sigma: float  # "full": the assembly sign of the loop

    def crank(self, u: ArrayLike) -> tuple[Array, Array]:
        """Crank angle and assembly sign at loop parameters ``u (...)``."""
        u = np.asarray(u, dtype=float)
        if self.kind == "full":
            return wrap(self.start + 2.0 * np.pi * u), np.full(u.shape, self.sigma)
        phi = wrap(self.start - self.half * np.cos(2.0 * np.pi * u))
        return phi, np.where(np.mod(u, 1.0) <= 0.5, 1.0, -1.0)

    @property
    def dead_points(self) -> tuple[float, ...]:
        """The crank's dead-point angles on this loop (none when it turns fully)."""
        if self.kind == "full":
            return ()
        return (float(wrap(self.start - self.half)), float(wrap(self.start + self.half)))


def crank_interval_cosines(fb: FourBar) -> tuple[float, float, float]:
    """``(γ, c_lo, c_hi)``: the linkage assembles where ``c_lo ≤ cos(φ − γ) ≤ c_hi``, γ the angle of
    A0→B0 (law of cosines on the triangle A0, A, B0)."""
    g, r1, h, r2 = fb.ground_length, fb.crank, fb.coupler_length, fb.follower
    (x1, y1), (x2, y2) = fb.ground.tolist()
    gamma = math.atan2(y2 - y1, x2 - x1)
    if not 0.0 < 2 * g * r1 < math.inf:  # lengths whose products under- or overflow: in units of the
        unit = max(g, r1, h, r2)  # longest link (the same cosines)
        g, r1, h, r2 = g / unit, r1 / unit, h / unit, r2 / unit
    e_lo, e_hi = abs(h - r2), h + r2
    if g * r1 == 0.0:  # coincident ground pivots: |A − B0| = ρ1 at every crank angle
        return (gamma, -2.0, 2.0) if e_lo <= r1 <= e_hi else (gamma, 2.0, -2.0)
    c_hi = (g * g + r1 * r1 - e_lo * e_lo) / (2 * g * r1)
    c_lo = (g * g + r1 * r1 - e_hi * e_hi) / (2 * g * r1)
    return gamma, c_lo, c_hi


def loops(fb: FourBar) -> list[Loop]:
    """The circuits of the motion (module doc); empty if the linkage never assembles."""
    gamma, c_lo, c_hi = crank_interval_cosines(fb)
    if c_lo > 1.0 or c_hi < -1.0 or c_lo > c_hi:
        return []
    if c_lo <= -1.0 and c_hi >= 1.0:
        return [Loop("full", gamma, math.pi, 1.0), Loop("full", gamma, math.pi, -1.0)]
    a_hi = math.pi if c_lo <= -1.0 else math.acos(c_lo)  # |φ − γ| ≤ a_hi
    a_lo = 0.0 if c_hi >= 1.0 else math.acos(c_hi)  # |φ − γ| ≥ a_lo
    if a_hi >= math.pi:  # one interval around γ + π
        return [Loop("rock", gamma + math.pi, math.pi - a_lo, 0.0)]
    if a_lo <= 0.0:  # one interval around γ
        return [Loop("rock", gamma, a_hi, 0.0)]
    mid, half = 0.5 * (a_lo + a_hi), 0.5 * (a_hi - a_lo)
    return [Loop("rock", gamma + mid, half, 0.0), Loop("rock", gamma - mid, half, 0.0)]


def crank_turns_fully(fb: FourBar) -> bool:
    """True when the crank can make full turns (both circuits are then full loops)."""
    lp = loops(fb)
    return bool(lp) and lp[0].kind == "full"


def circuit_of(fb: FourBar, phi: ArrayLike, sigma: ArrayLike) -> Array:
    """Index of the loop (circuit) of configurations ``(phi, sigma)`` in :func:`loops`; −1 where the
    four-bar does not assemble at all."""
    phi, sigma = np.broadcast_arrays(np.asarray(phi, dtype=float), np.asarray(sigma, dtype=float))
    lp = loops(fb)
    if not lp:
        return np.full(phi.shape, -1, dtype=int)
    if lp[0].kind == "full":
        return np.where(sigma >= 0, 0, 1)
    if len(lp) == 1:
        return np.zeros(phi.shape, dtype=int)
    return np.where(np.abs(wrap(phi - lp[0].start)) <= lp[0].half + 1e-9, 0, 1)


def sample_motion(fb: FourBar, n: int) -> tuple[Array, Array, Array, Array]:
    """``n`` samples per circuit, uniform in each loop's parameter.

    Returns ``(phi, sigma, loop, u)``, each of shape ``(len(loops) * n,)``, loop by loop.
    """
    lp = loops(fb)
    u = np.arange(n) / n
    phis, sigmas = zip(*(lo.crank(u) for lo in lp), strict=True) if lp else ((), ())
    phi = np.concatenate(phis) if lp else np.zeros(0)
    sigma = np.concatenate(sigmas) if lp else np.zeros(0)
    loop = np.repeat(np.arange(len(lp)), n)
    return phi, sigma, loop, np.tile(u, len(lp))
