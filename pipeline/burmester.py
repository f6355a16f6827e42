"""Exact synthesis through five poses: the Burmester points and their four-bars (SPEC §6b).

**The equations.** A dyad is a circle point ``m`` (coupler frame), a centre point ``c`` (world) and a
radius ``r``: the images ``w_j = R(θ_j) m + t_j`` of ``m`` under the poses all lie on the circle
``|w_j − c| = r``. Writing points as complex numbers and taking pose 0 as the identity (the world frame
moved by the inverse of pose 0, lengths divided by the spread ``L`` of the positions), pose ``j`` is
``z ↦ E_j z + t_j`` with ``E_j = e^{i(θ_j − θ_0)}``, and ``|w_j − c|² = |w_0 − c|²`` becomes, for
``j = 1 … 4``, the **bilinear** equation

    F_j(c, m) = Re(c̄ (E_j − 1) m) + Re(c̄ t_j) − Re(t̄_j E_j m) − |t_j|²/2 = 0,          (B)

i.e. ``[c; 1]ᵀ M_j [m; 1] = 0`` with a 3×3 matrix ``M_j`` (the classical form: for fixed ``m`` it is
linear in ``c``, the perpendicular bisectors of ``w_0 w_j`` meeting in one point). Four real equations
in four unknowns. For four poses (three equations) ``det[M_1 v, M_2 v, M_3 v] = 0``, ``v = [m; 1]``, is
the circle-point cubic, and the centres of its points the centre-point cubic.

**Elimination.** The bilinear part of ``F_j`` is multiplication by the complex number ``E_j − 1``,
which lives in a 2-dimensional real space, so two independent real combinations of the four equations
have no bilinear part at all: they are *linear* in ``(c, m) ∈ R⁴``. Their solutions form a plane
``(c, m) = x_0 + N y``, ``y = (s, t)``; on it the two remaining combinations are conics in ``y``, and
two conics meet in four points (Bézout): the four Burmester points, real or in complex-conjugate
pairs. The eliminant of the conics in ``t`` (their resultant, computed from the coefficients) is a
quartic in ``s``; its roots are found as the eigenvalues of its companion matrix (``numpy.roots``), the
matching ``t`` from the conics, and every root is polished by Newton's method on the original
equations (B) in ``(c, m)`` (analytic 4×4 Jacobian) to machine precision. A root the polish does not
bring to a real solution with radial error ≤ ``EXACT_TOL · L`` is complex (no real dyad). No sampling.

**Degenerate cases** (named in :attr:`BurmesterResult.status` and :attr:`BurmesterResult.notes`):

* *coincident or nearly coincident poses* (position within ``COINCIDENT_TOL · L`` and angle within
  ``COINCIDENT_TOL`` rad): :class:`pipeline.errors.InputError` naming both pose indices;
* *fewer than four real points*: the others are complex pairs (``complex_count``);
* *points at infinity*: a root of the quartic at infinity (its degree drops) is not a revolute dyad.
  If the circle point stays finite while the centre goes to infinity the dyad is a **slider** (the
  images ``w_j`` are collinear): it is reported in :attr:`BurmesterResult.sliders` with its line, not
  as a revolute dyad. A polished revolute dyad with a radius above ``SLIDER_RADIUS · L`` is reported
  as a slider too (its circle is a line to working precision);
* *two distinct orientations only*: one bilinear combination remains; a quadratic (two points);
* *pure translations* (all orientations equal) or *pure rotations* (all positions equal): the
  equations do not determine isolated dyads (a family or none): status ``"translation"`` or
  ``"degenerate"``, no dyads.

**Four-bars.** Every pair of revolute dyads with distinct circle points and distinct centres is a
four-bar through the five poses; :func:`exact_fourbars` gives each with its Grashof type, its defects
(:func:`pipeline.circuits.analyse`) and drivability with either ground pivot driven, and its residual
over all the task's targets.
"""

from __future__ import annotations

import cmath
import dataclasses
import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .circuits import Analysis, analyse
from .closest import closest_poses
from .drivable import PIVOTS, drivability_by_pivot, swapped
from .errors import InputError
from .fourbar import FourBar, Grashof, grashof
from .metric import Metric
from .penalties import default_settings
from .se2 import Array, apply, wrap
from .task import Task

#: Two poses whose positions differ by at most this fraction of the spread ``L`` and whose angles
#: differ by at most this (radians) are (nearly) coincident: the five-pose problem is then a
#: four-pose one with a curve of solutions, and is refused.
COINCIDENT_TOL = 1e-6
#: A singular value of the 2×4 matrix of the rotation terms ``E_j − 1`` at most this (of at most 2)
#: counts as zero: the orientations then take fewer than three distinct values.
RANK_TOL = 1e-9
#: A root of the eliminant whose imaginary part is at most this (relative to ``1 + |root|``) is
#: polished as a real candidate; the polish decides whether it is real.
REAL_CANDIDATE_TOL = 1e-3
#: A root farther than this from the origin (normalised units: task spreads) is at infinity.
AT_INFINITY = 1e8
#: Newton iterations of the polish at most, and its stopping rule (relative step).
NEWTON_ITERATIONS = 12
NEWTON_STEP_TOL = 1e-15
#: A polished dyad is exact when its largest radial error ``| |w_j − c| − r |`` over the five poses is
#: at most this fraction of ``L``.
EXACT_TOL = 1e-8
#: A revolute dyad with a radius above this many spreads is reported as a slider.
SLIDER_RADIUS = 1e6
#: Two polished dyads whose circle points and centres differ by less than this fraction of ``L`` are
#: one (two roots polished to the same point).
DISTINCT_TOL = 1e-7
#: The note of poses with two orientations only (one quadratic; the status ``two-orientations`` when it
#: gives fewer than four dyads).
TWO_ORIENTATIONS = "the poses take two orientations only: one quadratic, at most two points"
#: The (s, t) plane is turned by this fixed angle before eliminating t, so that two intersection
#: points rarely share an s (a double root of the eliminant) for a special reason such as symmetry.
_GENERIC_TURN = 0.5170937


@dataclass(frozen=True)
class Dyad:
    """One real exact RR dyad: ``circle_point (2,)`` in the coupler frame, ``centre_point (2,)`` in the
    world, ``radius``; ``error`` its largest radial error over the poses (length units)."""

    circle_point: Array
    centre_point: Array
    radius: float
    error: float

    def to_json(self) -> dict[str, Any]:
        return {"kind": "revolute", "circle_point": self.circle_point.tolist(),
                "centre_point": self.centre_point.tolist(), "radius": self.radius, "error": self.error}


@dataclass(frozen=True)
class Slider:
    """A dyad whose centre point is at infinity: the images of ``circle_point (2,)`` (coupler frame)
    lie on the world line through ``point (2,)`` with unit ``direction (2,)`` (an RP dyad, not a
    revolute one). ``error``: the largest distance of an image from that line (length units)."""

    circle_point: Array
    point: Array
    direction: Array
    error: float

    def to_json(self) -> dict[str, Any]:
        return {"kind": "slider", "circle_point": self.circle_point.tolist(), "point": self.point.tolist(),
                "direction": self.direction.tolist(), "error": self.error}


@dataclass(frozen=True)
class BurmesterResult:
    """The exact dyads through five poses (module doc).

    ``poses (5, 3)``; ``dyads`` the real revolute dyads (at most four); ``sliders``; ``complex_count``
    the Burmester points that are complex; ``at_infinity`` the roots at infinity; ``status``
    ``"ok"`` (four real points), ``"fewer-real"``, ``"at-infinity"``, ``"two-orientations"``,
    ``"translation"`` or ``"degenerate"``; ``notes`` say why in words; ``scale`` the spread ``L``.
    """

    poses: Array
    dyads: tuple[Dyad, ...]
    sliders: tuple[Slider, ...]
    complex_count: int
    at_infinity: int
    status: str
    notes: tuple[str, ...]
    scale: float

    def to_json(self) -> dict[str, Any]:
        return {"dyads": [d.to_json() for d in self.dyads], "sliders": [s.to_json() for s in self.sliders],
                "complex": self.complex_count, "at_infinity": self.at_infinity, "status": self.status,
                "notes": list(self.notes)}


# --- the equations ------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class _Frame:
    """Poses in the normalised frame of the module doc: pose 0 the identity, lengths over ``scale``.
    ``M (k, 3, 3)`` the matrices of (B) for poses 1 … k."""

    pose0: Array
    scale: float
    M: Array


def _normalised(poses: Array) -> _Frame:
    q = np.asarray(poses, dtype=float)
    spread = float(np.max(np.ptp(q[:, :2], axis=0)))
    scale = spread if spread > 0 else 1.0
    d = wrap(q[1:, 2] - q[0, 2])
    E = np.exp(1j * d)
    zm1 = 2j * np.sin(0.5 * d) * np.exp(0.5j * d)  # E − 1 without cancellation for small angles
    t = np.exp(-1j * q[0, 2]) * ((q[1:, 0] - q[0, 0]) + 1j * (q[1:, 1] - q[0, 1])) / scale
    k = len(d)
    M = np.zeros((k, 3, 3))
    M[:, 0, 0], M[:, 0, 1] = zm1.real, -zm1.imag
    M[:, 1, 0], M[:, 1, 1] = zm1.imag, zm1.real
    M[:, 0, 2], M[:, 1, 2] = t.real, t.imag
    g = np.conj(E) * t
    M[:, 2, 0], M[:, 2, 1] = -g.real, -g.imag
    M[:, 2, 2] = -0.5 * np.abs(t) ** 2
    return _Frame(pose0=q[0].copy(), scale=scale, M=M)


def _newton(M: Array, x: Array) -> Array:
    """Newton's method on the four equations (B), batched over starting points ``x (p, 4)``."""
    x = np.array(x, dtype=float)
    with np.errstate(all="ignore"):
        for _ in range(NEWTON_ITERATIONS):
            u = np.concatenate([x[:, :2], np.ones((len(x), 1))], axis=1)
            v = np.concatenate([x[:, 2:], np.ones((len(x), 1))], axis=1)
            Mv = np.einsum("kab,pb->pka", M, v)  # ∂F/∂u
            uM = np.einsum("pa,kab->pkb", u, M)  # ∂F/∂v
            F = np.einsum("pka,pa->pk", Mv, u)
            J = np.concatenate([Mv[:, :, :2], uM[:, :, :2]], axis=2)  # (p, 4, 4)
            try:
                step = np.linalg.solve(J, F[..., None])[..., 0]
            except np.linalg.LinAlgError:  # a singular Jacobian (a degenerate start): least squares
                step = np.stack([np.linalg.lstsq(j, f, rcond=None)[0] for j, f in zip(J, F, strict=True)])
            x = x - step
            if np.all(np.abs(step) <= NEWTON_STEP_TOL * (1.0 + np.abs(x))):
                break
    return x


def _poly_mul(a: list[float], b: list[float]) -> list[float]:
    """Product of polynomials given by coefficients, highest power first (plain floats: these are
    three to five numbers, where numpy's per-call overhead would dominate)."""
    out = [0.0] * (len(a) + len(b) - 1)
    for i, x in enumerate(a):
        for j, y in enumerate(b):
            out[i + j] += x * y
    return out


def _poly_sub(a: list[float], b: list[float]) -> list[float]:
    n = max(len(a), len(b))
    a, b = [0.0] * (n - len(a)) + a, [0.0] * (n - len(b)) + b
    return [x - y for x, y in zip(a, b, strict=True)]


def _polyval(c: list[float], x: complex) -> complex:
    v = 0j
    for ci in c:
        v = v * x + ci
    return v


def _conic_at(a: list[list[float]], s: complex, t: complex) -> complex:
    """The conic ``[s, t, 1] a [s, t, 1]ᵀ`` (``a`` 3×3 symmetric, as lists)."""
    return (a[0][0] * s + 2 * a[0][1] * t + 2 * a[0][2]) * s + (a[1][1] * t + 2 * a[1][2]) * t + a[2][2]


def _conic_points(Q1: Array, Q2: Array) -> tuple[Array, int]:
    """The common points of two conics ``Q (3, 3)`` (symmetric, on ``(s, t, 1)``): ``(k, 2)`` complex
    points and the number of intersections at infinity (``4 − k``: the degree the eliminant lost).

    With ``Q_k = a_k t² + β_k(s) t + γ_k(s)`` the resultant in t is
    ``(a1 γ2 − a2 γ1)² − (a1 β2 − a2 β1)(β1 γ2 − β2 γ1)``, a quartic in s; its roots are the
    eigenvalues of its companion matrix, and t is the root of ``Q_1(s, ·)`` (or of the linear
    combination ``a2 Q1 − a1 Q2``) that best satisfies both."""
    c, s = math.cos(_GENERIC_TURN), math.sin(_GENERIC_TURN)
    T = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    A = [T.T @ Q @ T for Q in (Q1, Q2)]
    A = [(a / np.linalg.norm(a)).tolist() for a in A]
    al = [a[1][1] for a in A]
    be = [[2 * a[0][1], 2 * a[1][2]] for a in A]
    ga = [[a[0][0], 2 * a[0][2], a[2][2]] for a in A]
    p = _poly_sub([al[0] * x for x in ga[1]], [al[1] * x for x in ga[0]])  # a1 γ2 − a2 γ1
    q = _poly_sub([al[0] * x for x in be[1]], [al[1] * x for x in be[0]])  # a1 β2 − a2 β1
    r = _poly_sub(_poly_mul(be[0], ga[1]), _poly_mul(be[1], ga[0]))  # β1 γ2 − β2 γ1
    res = _poly_sub(_poly_mul(p, p), _poly_mul(q, r))
    while res and res[0] == 0.0:
        res = res[1:]
    if len(res) < 2:
        return np.zeros((0, 2), complex), 0
    deg = len(res) - 1
    comp = np.zeros((deg, deg))
    comp[0, :] = [-x / res[0] for x in res[1:]]
    comp[np.arange(1, deg), np.arange(deg - 1)] = 1.0
    pts = []
    for sv in np.linalg.eigvals(comp).tolist():
        b1, g1 = be[0][0] * sv + be[0][1], (ga[0][0] * sv + ga[0][1]) * sv + ga[0][2]
        cand = []
        if al[0] != 0.0:
            disc = cmath.sqrt(b1 * b1 - 4 * al[0] * g1)
            cand += [(-b1 + disc) / (2 * al[0]), (-b1 - disc) / (2 * al[0])]
        qv = _polyval(q, sv)
        if qv != 0:
            cand.append(-_polyval(p, sv) / qv)
        if not cand:
            continue
        err = [abs(_conic_at(A[0], sv, t)) + abs(_conic_at(A[1], sv, t)) for t in cand]
        tv = cand[err.index(min(err))]
        pts.append((c * sv - s * tv, s * sv + c * tv))
    return np.array(pts, dtype=complex).reshape(-1, 2), 4 - deg


def _null_and_particular(L: Array, rhs: Array) -> tuple[Array, Array, int]:
    """``L x = rhs`` (``L (k, 4)``): the minimal-norm solution, an orthonormal basis ``(4, 4 − rank)``
    of the null space, and the rank."""
    U, S, Vt = np.linalg.svd(L)
    rank = int(np.sum(S > RANK_TOL * max(float(S[0]) if len(S) else 0.0, 1.0)))
    x0 = Vt[:rank].T @ ((U[:, :rank].T @ rhs) / S[:rank])
    return x0, Vt[rank:].T, rank


def _candidates(frame: _Frame) -> tuple[Array, int, str, list[str], Array | None]:
    """Candidate solutions ``(p, 4)`` complex of (B), roots at infinity, status, notes and the slider
    normal direction (normalised frame) when the linear combinations allow one."""
    M = frame.M
    Z = np.stack([M[:, 0, 0], M[:, 1, 0]])  # (2, 4): Re, Im of E_j − 1
    _, S, Vt = np.linalg.svd(Z)
    r = int(np.sum(S > RANK_TOL))
    W = np.einsum("kj,jab->kab", Vt, M)  # recombined equations; rows ≥ r have no bilinear part
    W[r:, :2, :2] = 0.0
    if r == 0:
        return np.zeros((0, 4), complex), 0, "translation", [
            "the poses have one orientation (pure translations): every circle point or none has a "
            "centre point, there are no isolated dyads"], None
    lin = W[r:]
    L = np.concatenate([lin[:, :2, 2], lin[:, 2, :2]], axis=1)  # (4 − r, 4) on (c, m)
    x0, Nn, rank = _null_and_particular(L, -lin[:, 2, 2])
    if rank < 4 - r:
        return np.zeros((0, 4), complex), 0, "degenerate", [
            "the poses do not determine isolated dyads (e.g. all positions equal: pure rotations); "
            "the exact dyads form a family or do not exist"], None
    slider_normal = None
    Cpart = L[:, :2]
    if r == 2 and abs(np.linalg.det(Cpart)) <= RANK_TOL * max(float(np.linalg.norm(Cpart)) ** 2, 1e-300):
        row = Cpart[np.argmax(np.linalg.norm(Cpart, axis=1))]
        slider_normal = np.array([-row[1], row[0]]) / max(float(np.linalg.norm(row)), 1e-300)
    U = np.zeros((3, r + 1))
    V = np.zeros((3, r + 1))
    U[:2, :r], U[:2, r], U[2, r] = Nn[:2], x0[:2], 1.0
    V[:2, :r], V[:2, r], V[2, r] = Nn[2:], x0[2:], 1.0
    Q = [0.5 * ((U.T @ W[k] @ V) + (U.T @ W[k] @ V).T) for k in range(r)]
    notes: list[str] = []
    if r == 2:
        y, missing = _conic_points(Q[0], Q[1])
    else:
        notes.append(TWO_ORIENTATIONS)
        coef = np.array([Q[0][0, 0], 2 * Q[0][0, 1], Q[0][1, 1]])
        roots = np.roots(coef) if np.any(coef) else np.zeros(0)
        y, missing = roots.reshape(-1, 1).astype(complex), 2 - len(roots)
    far = np.linalg.norm(y, axis=1) > AT_INFINITY if len(y) else np.zeros(0, bool)
    x = x0[None, :] + y[~far] @ Nn.T
    return x, missing + int(np.sum(far)), "ok", notes, slider_normal


def _world_dyads(frame: _Frame, x: Array, poses: Array) -> tuple[list[Dyad], list[Slider]]:
    """Polished normalised solutions ``x (p, 4)`` → dyads in the task's frames (radial errors over
    ``poses``)."""
    L = frame.scale
    e0 = complex(math.cos(frame.pose0[2]), math.sin(frame.pose0[2]))
    t0 = complex(frame.pose0[0], frame.pose0[1])
    dyads: list[Dyad] = []
    sliders: list[Slider] = []
    m_all = x[:, 2:] * L
    cz = t0 + e0 * (x[:, 0] + 1j * x[:, 1]) * L
    c_all = np.stack([cz.real, cz.imag], axis=1)
    w_all = apply(poses[None, :, :], m_all[:, None, :])  # (p, n, 2)
    dist_all = np.linalg.norm(w_all - c_all[:, None, :], axis=2)
    for m, c, w, dist in zip(m_all, c_all, w_all, dist_all, strict=True):
        radius = float(dist[0])
        if radius > SLIDER_RADIUS * L:
            sliders.append(_slider_from(m, w, c))
            continue
        err = float(np.max(np.abs(dist - radius)))
        if not err <= EXACT_TOL * L:
            continue
        if any(math.dist(d.circle_point, m) < DISTINCT_TOL * L
               and math.dist(d.centre_point, c) < DISTINCT_TOL * L for d in dyads):
            continue
        dyads.append(Dyad(circle_point=m, centre_point=c, radius=radius, error=err))
    return dyads, sliders


def _slider_from(m: Array, w: Array, towards: Array) -> Slider:
    """The line of a slider: through the first image, normal to the direction of the (far) centre."""
    n = towards - w[0]
    n = n / np.linalg.norm(n)
    d = np.array([-n[1], n[0]])
    err = float(np.max(np.abs((w - w[0]) @ n)))
    return Slider(circle_point=m, point=w[0].copy(), direction=d, error=err)


def _exact_slider(frame: _Frame, normal: Array, poses: Array) -> Slider | None:
    """The slider with centre at infinity in direction ``normal`` (normalised frame), if the poses
    admit one: ``nᵀ (M_j[:2, :2] m + M_j[:2, 2]) = 0`` for every j, linear in m."""
    M = frame.M
    A = np.einsum("a,kab->kb", normal, M[:, :2, :2])
    b = -np.einsum("a,ka->k", normal, M[:, :2, 2])
    m_n, *_ = np.linalg.lstsq(A, b, rcond=None)
    m = m_n * frame.scale
    w = apply(poses, m)
    e0 = complex(math.cos(frame.pose0[2]), math.sin(frame.pose0[2]))
    nz = e0 * complex(*normal)
    n = np.array([nz.real, nz.imag])
    err = float(np.max(np.abs((w - w[0]) @ n)))
    if not err <= EXACT_TOL * frame.scale:
        return None
    return Slider(circle_point=m, point=w[0].copy(), direction=np.array([-n[1], n[0]]), error=err)


def check_poses(poses: ArrayLike, count: int | None = 5, field: str = "poses") -> Array:
    """Validate ``poses (n, 3)`` for exact synthesis: finite, ``count`` of them (if given), none two
    (nearly) coincident; raises :class:`InputError` naming the pose indices."""
    q = np.asarray(poses, dtype=float)
    if q.ndim != 2 or q.shape[1] != 3 or (count is not None and len(q) != count):
        want = f"{count} poses" if count is not None else "poses"
        raise InputError(field, f"must be {want} [x, y, θ] (shape ({count or 'n'}, 3)), not shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise InputError(field, "must be finite numbers")
    spread = float(np.max(np.ptp(q[:, :2], axis=0)))
    L = spread if spread > 0 else 1.0
    near = ((np.linalg.norm(q[:, None, :2] - q[None, :, :2], axis=2) <= COINCIDENT_TOL * L)
            & (np.abs(wrap(q[:, None, 2] - q[None, :, 2])) <= COINCIDENT_TOL))
    pairs = np.argwhere(np.triu(near, 1))
    if len(pairs):
        i, j = (int(v) for v in pairs[0])
        raise InputError(f"{field}[{j}]", f"poses {i} and {j} coincide (within {COINCIDENT_TOL:g} of "
                         "the spread and in angle); exact synthesis needs distinct poses")
    return q


def burmester(poses: ArrayLike) -> BurmesterResult:
    """All real exact dyads through five poses ``(5, 3)`` (x, y, θ in radians): module doc.

    Raises :class:`InputError` for a wrong shape, non-finite or (nearly) coincident poses."""
    q = check_poses(poses, 5)
    frame = _normalised(q)
    x, infinite, status, notes, normal = _candidates(frame)
    real = np.abs(x.imag).max(axis=1) <= REAL_CANDIDATE_TOL * (1.0 + np.abs(x).max(axis=1)) if len(x) \
        else np.zeros(0, bool)
    polished = _newton(frame.M, x[real].real) if np.any(real) else np.zeros((0, 4))
    dyads, sliders = _world_dyads(frame, polished, q)
    if normal is not None:
        sl = _exact_slider(frame, normal, q)
        if sl is not None:
            sliders.append(sl)
    found = len(x) + infinite
    n_complex = max(len(x) - len(dyads) - len(sliders), 0) if status == "ok" else 0
    if status == "ok":
        if infinite or sliders:
            status = "at-infinity"
            notes.append(f"{infinite} of the {found} Burmester points at infinity"
                         + (f"; {len(sliders)} slider(s) (centre point at infinity), not revolute dyads"
                            if sliders else ""))
        if len(dyads) < 4 and TWO_ORIENTATIONS in notes:
            status = "two-orientations"
        elif len(dyads) < 4:
            if status == "ok":
                status = "fewer-real"
            notes.append(f"{len(dyads)} real revolute dyad(s); {n_complex} Burmester point(s) complex")
    return BurmesterResult(poses=q, dyads=tuple(dyads), sliders=tuple(sliders), complex_count=n_complex,
                           at_infinity=infinite, status=status, notes=tuple(notes), scale=frame.scale)


# --- four poses: the curves ---------------------------------------------------------------------
@dataclass(frozen=True)
class Curves:
    """The circle-point curve (``circle_points (k, 2)``, coupler frame) of four poses and the
    centre-point curve (``centre_points (k, 2)``, world), sampled: row i of one is the centre or
    circle point of row i of the other."""

    circle_points: Array
    centre_points: Array


#: Sample lines per direction of the curves' window, and the window's half-width in spreads.
CURVE_LINES = 400
CURVE_WINDOW = 2.5


def curves(poses: ArrayLike, lines: int = CURVE_LINES, half_width: float | None = None,
           centre: ArrayLike | None = None) -> Curves:
    """The circle-point and centre-point cubics of four poses ``(4, 3)`` as sampled points.

    The circle-point cubic ``det[M_1 v, M_2 v, M_3 v] = 0`` is cut by ``lines`` vertical and
    ``lines`` horizontal lines over a square window (``half_width``, length units, default
    ``CURVE_WINDOW`` spreads of the positions, about ``centre``, coupler frame; default the coupler
    origin): on each line it is a cubic in one variable (its
    coefficients from four values, its roots from the companion matrices). The centre of each circle
    point is the null vector of ``[M_j v]`` (points with the centre at infinity are dropped)."""
    q = check_poses(poses, 4)
    frame = _normalised(q)
    M = frame.M
    c0 = np.zeros(2) if centre is None else np.asarray(centre, float) / frame.scale
    window = CURVE_WINDOW if half_width is None else float(half_width) / frame.scale
    grid = np.linspace(-window, window, lines)
    nodes = np.array([-1.0, -1 / 3, 1 / 3, 1.0]) * window
    V = np.vander(nodes, 4)
    pts = []
    for axis in (0, 1):
        fixed = c0[axis] + grid
        var = c0[1 - axis] + nodes
        m = np.zeros((lines, 4, 2))
        m[:, :, axis] = fixed[:, None]
        m[:, :, 1 - axis] = var[None, :]
        v = np.concatenate([m, np.ones((lines, 4, 1))], axis=2)
        rows = np.einsum("kab,lnb->lnka", M, v)  # (lines, 4 nodes, 3 eqs, 3)
        det = np.linalg.det(rows)
        coef = np.linalg.solve(V, det.T).T  # (lines, 4): cubic in (var − c0) … highest first
        lead = coef[:, 0]
        ok = np.abs(lead) > 1e-14 * np.max(np.abs(coef), axis=1)
        comp = np.zeros((lines, 3, 3))
        comp[:, 0, :] = -coef[:, 1:] / np.where(ok, lead, 1.0)[:, None]
        comp[:, 1, 0] = comp[:, 2, 1] = 1.0
        roots = np.linalg.eigvals(comp[ok])
        real = np.abs(roots.imag) <= 1e-9 * (1 + np.abs(roots))
        fx = np.repeat(fixed[ok][:, None], 3, axis=1)[real]
        vx = roots.real[real] + c0[1 - axis]
        inside = np.abs(vx - c0[1 - axis]) <= window
        p = np.zeros((int(inside.sum()), 2))
        p[:, axis], p[:, 1 - axis] = fx[inside], vx[inside]
        pts.append(p)
    m_n = np.concatenate(pts)
    v = np.concatenate([m_n, np.ones((len(m_n), 1))], axis=1)
    rows = np.einsum("kab,pb->pka", M, v)  # (p, 3, 3): rows M_j v
    _, _, Vt = np.linalg.svd(rows)
    u = Vt[:, -1, :]
    finite = np.abs(u[:, 2]) > 1e-9 * np.linalg.norm(u, axis=1)
    c_n = u[finite, :2] / u[finite, 2:3]
    m = m_n[finite] * frame.scale
    e0 = complex(math.cos(frame.pose0[2]), math.sin(frame.pose0[2]))
    cz = complex(frame.pose0[0], frame.pose0[1]) + e0 * (c_n[:, 0] + 1j * c_n[:, 1]) * frame.scale
    return Curves(circle_points=m, centre_points=np.stack([cz.real, cz.imag], axis=1))


# --- the four-bars ------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class PivotDrivability:
    """Drivability of a four-bar for the five poses with each ground pivot driven: ``by_pivot[k]``
    (pivot ``ground[k]`` driven) and its reason; ``driver`` the first pivot that drives it or None."""

    by_pivot: tuple[bool, bool]
    reasons: tuple[str, str]

    @property
    def drivable(self) -> bool:
        return any(self.by_pivot)

    @property
    def driver(self) -> int | None:
        return next((k for k in (0, 1) if self.by_pivot[k]), None)


def _drivable(fourbar: FourBar, task: Task, analysis: Analysis | None = None,
              min_deg: float | None = None) -> PivotDrivability:
    """Drivability of ``fourbar`` for ``task`` with either ground pivot driven (SPEC §6, the
    whole-range rule of :func:`pipeline.drivable.judge`): with pivot k driven (k = 1:
    :func:`pipeline.drivable.swapped`) it is drivable when the closest poses lie on one drivable arc,
    the transmission angle within ``[min_deg, 180° − min_deg]`` everywhere between the first and the
    last target (default: the task's bound, :func:`pipeline.penalties.default_settings`, 30° unless it
    says otherwise), in order for an ordered task."""
    a0 = analysis if analysis is not None else analyse(fourbar, task)
    mu = (math.radians(min_deg) if min_deg is not None
          else default_settings(task.penalties).transmission_bound)
    if not a0.closest.assembled:
        why = "the four-bar does not assemble at every target"
        return PivotDrivability(by_pivot=(False, False), reasons=(why, why))
    by = drivability_by_pivot(fourbar, a0.closest.pose, mu, bool(task.ordered))
    r = [(by[p].drivable, by[p].reason or _range_text(by[p])) for p in PIVOTS]
    return PivotDrivability(by_pivot=(r[0][0], r[1][0]), reasons=(r[0][1], r[1][1]))


def _range_text(dv: Any) -> str:
    lo, hi = (math.degrees(x) for x in dv.transmission)
    return f"one drivable arc, transmission angle {lo:.1f}°–{hi:.1f}° over the working range"


@dataclass(frozen=True, eq=False)
class ExactFourBar:
    """One four-bar through the five poses: ``pair`` the indices of its two dyads (crank dyad first),
    the four-bar (crank at its driver when exactly one pivot drives it), Grashof type, the analysis at
    the five poses, drivability, and ``residual`` the metric RMS over all the task's targets."""

    pair: tuple[int, int]
    fourbar: FourBar
    grashof: Grashof
    analysis: Analysis
    drivability: PivotDrivability
    residual: float
    residual_other: float | None

    def to_json(self) -> dict[str, Any]:
        """The ``fourbar exact --json`` solution object (README)."""
        return {"fourbar": self.fourbar.to_json(), "grashof": str(self.grashof),
                "defects": {k: v for k, v in self.analysis.to_json()["defects"].items()},
                "drivable": self.drivability.drivable, "residual": _finite(self.residual)}


@dataclass(frozen=True, eq=False)
class ExactSynthesis:
    """The result of :func:`exact_fourbars`: ``indices`` of the five poses used, the
    :class:`BurmesterResult`, and every four-bar from pairs of its dyads."""

    indices: tuple[int, ...]
    burmester: BurmesterResult
    solutions: tuple[ExactFourBar, ...]

    def to_json(self) -> dict[str, Any]:
        return {"poses_used": list(self.indices), "dyads": [d.to_json() for d in self.burmester.dyads]
                + [s.to_json() for s in self.burmester.sliders],
                "solutions": [s.to_json() for s in self.solutions]}


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def most_spread(poses: ArrayLike, metric: Metric, count: int = 5, first: int | None = None) -> list[int]:
    """``count`` indices of well-spread poses ``(n, 3)`` (sorted): farthest-point selection in the
    task's metric, from ``first`` (default: the pose farthest from pose 0, one end of a long chord).
    ``O(count · n)``: no matrix of all distances."""
    q = np.asarray(poses, dtype=float)
    n = len(q)
    if n <= count:
        return list(range(n))
    if first is None:
        first = int(np.argmax(metric.distance(q, q[0])))
    chosen = [int(first)]
    best = metric.distance(q, q[first])
    while len(chosen) < count:
        best[chosen] = -1.0
        k = int(np.argmax(best))
        chosen.append(k)
        best = np.minimum(best, metric.distance(q, q[k]))
    return sorted(chosen)


def subtask(task: Task, indices: ArrayLike) -> Task:
    """The task restricted to the poses ``indices`` (same metric, order and settings)."""
    idx = [int(i) for i in np.asarray(indices).ravel()]
    return dataclasses.replace(task, poses=task.poses[idx])


def fourbars_of(dyads: tuple[Dyad, ...] | list[Dyad], scale: float) -> list[tuple[tuple[int, int], FourBar]]:
    """Every four-bar from pairs of dyads (i < j, crank = dyad i) whose circle points and centres
    differ by more than ``DISTINCT_TOL · scale``."""
    out = []
    for i, j in itertools.combinations(range(len(dyads)), 2):
        a, b = dyads[i], dyads[j]
        if (np.linalg.norm(a.circle_point - b.circle_point) <= DISTINCT_TOL * scale
                or np.linalg.norm(a.centre_point - b.centre_point) <= DISTINCT_TOL * scale):
            continue
        out.append(((i, j), FourBar(ground=np.array([a.centre_point, b.centre_point]),
                                    coupler=np.array([a.circle_point, b.circle_point]),
                                    crank=a.radius, follower=b.radius)))
    return out


def exact_fourbars(task: Task, indices: ArrayLike | None = None) -> ExactSynthesis:
    """Every four-bar through five poses of ``task`` (``indices``; default all five of a five-pose
    task, or :func:`most_spread` of a larger one), with Grashof type, defects and drivability at the
    five poses (the crank put at the driving pivot when only the other dyad's drives it) and the
    residual over all targets (metric RMS of the closest-pose distances)."""
    if indices is None:
        indices = most_spread(task.poses, task.metric) if len(task.poses) > 5 else range(len(task.poses))
    idx = tuple(int(i) for i in np.asarray(indices).ravel())
    if len(idx) != 5 or len(set(idx)) != 5 or not all(0 <= i < len(task.poses) for i in idx):
        raise InputError("poses", f"exact synthesis needs five distinct poses of the task, not {list(idx)}")
    sub = subtask(task, sorted(idx))
    res = burmester(sub.poses)
    others = [k for k in range(len(task.poses)) if k not in idx]
    sols = []
    for pair, fb in fourbars_of(res.dyads, res.scale):
        a = analyse(fb, sub)
        dr = _drivable(fb, sub, a)
        if dr.driver == 1 and not dr.by_pivot[0]:
            fb, pair = swapped(fb), (pair[1], pair[0])
            a = analyse(fb, sub)
            dr = PivotDrivability(by_pivot=(True, False), reasons=(dr.reasons[1], dr.reasons[0]))
        # over every target: the analysis' closest poses already when the five are the whole task
        d = (closest_poses(fb, task.poses, task.metric) if others else a.closest).distance
        rms = float(np.sqrt(np.mean(d**2)))
        rest = float(np.sqrt(np.mean(d[others] ** 2))) if others else None
        sols.append(ExactFourBar(pair=pair, fourbar=fb, grashof=grashof(fb), analysis=a, drivability=dr,
                                 residual=rms, residual_other=rest))
    return ExactSynthesis(indices=tuple(sorted(idx)), burmester=res, solutions=tuple(sols))

