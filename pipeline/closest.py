"""The global closest pose of a four-bar's motion to target poses (SPEC §3, seed paper §4).

For a target ``q`` the closest pose is ``p = argmin dist(q, ·)`` over the *whole* motion: every circuit
and both assembly branches. The seed paper used a local constrained optimiser (1–2 ms a point, "no
guarantee that we really end up in the global minimum"). Here it is global and batched.

**The torus form.** Write the crank pin ``A = A0 + ρ1 e^{iφ}`` and the follower pin
``B = B0 + ρ2 e^{iψ}`` (complex numbers). The coupler pose is fixed by the two pins: its rotation is
``e^{iθ} = (B − A)/(b − a)`` and the barycenter of the feature points is ``c = (1 − w) A + w B`` with
``w = (c̄ − a)/(b − a)``, ``c̄`` the barycenter in the coupler frame. The metric (SPEC §2; on SE(2) only
the mass M, barycenter and polar moment J matter) is then a Hermitian quadratic form in ``(A, B)``, so
on the torus ``(φ, ψ)``

    f = dist² = f0 + 2 Re(α e^{iφ} + β e^{iψ} + γ e^{i(ψ−φ)}),
    g = |B − A|² − h² = g0 + 2 Re(α' e^{iφ} + β' e^{iψ} + γ' e^{i(ψ−φ)}),

with α, β depending on the target and γ, α', β', γ' on the four-bar only. The motion is the curve
``g = 0``; every derivative of ``f`` and ``g`` is a fixed linear combination of the six products
``α e^{iφ}, …, γ' e^{i(ψ−φ)}``, so all of them come out of one small matrix product.

1. **Coarse search.** Every circuit is sampled uniformly in its loop parameter (see
   :mod:`pipeline.fourbar`; on a rocking crank the samples cluster at the dead points, where the two
   σ-branches join, so each loop is one closed sequence). ``f`` at all target–sample pairs is one
   matrix product (up to a per-target constant); the lowest discrete local minima of each target's
   sequence become candidates.
2. **Refinement.** Newton's method on the two equations ``g = 0`` and ``∂f/∂φ ∂g/∂ψ − ∂f/∂ψ ∂g/∂φ = 0``
   (the gradient of ``f`` normal to the curve) in the two angles at once. Unlike a chart of the motion
   by the crank or the follower angle, this has no singularity at the dead points of either link: its
   Jacobian is regular at every non-degenerate closest pose of a four-bar that does not fold.
3. **Safeguard.** The distance is then computed directly (``M|c − c_q|² + J|e^{iθ} − e^{iθ_q}|²``,
   without cancellation) at the refined and at the starting sample of every candidate; a refined point
   that left the motion, or did worse than its sample, is discarded, and the best survivor per target
   is the answer.
4. **Warm start.** A previous result adds its poses as extra candidates, so the evolution never loses a
   minimum it was tracking; ``global_search=False`` refines only those.

The result reports, per target, the pose, crank angle φ, assembly sign σ, circuit (loop index) and the
metric distance.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike

from .fourbar import FourBar, Loop, loops
from .metric import Metric
from .se2 import Array

#: Samples per circuit in the coarse search.
DEFAULT_SAMPLES = 384
#: Lowest discrete local minima refined per target.
DEFAULT_CANDIDATES = 3
#: Newton iterations at most (quadratic convergence from a sample; it stops early when converged).
NEWTON_ITERATIONS = 5
#: Largest Newton step in either angle (radians), in the first ``CLAMPED_STEPS`` steps (later ones are
#: small wherever Newton converges; a diverging candidate is discarded by the final check).
MAX_STEP = 0.3
CLAMPED_STEPS = 2
#: Newton stops when the steps' root mean square is below this (radians): convergence is quadratic,
#: so the error left after such a step is of the order of its square.
STEP_TOL = 1e-8
#: A refined point is on the motion if ``| |B − A|² − h² | ≤ ON_MOTION_TOL · h²``.
ON_MOTION_TOL = 1e-10


@dataclass(frozen=True, eq=False)
class ClosestPoses:
    """Closest poses, one row per target (all angles in radians).

    ``pose (n, 3)``, ``crank_angle (n,)``, ``sigma (n,)`` (±1; 0 exactly at a dead point),
    ``circuit (n,)`` (index into :func:`pipeline.fourbar.loops`; −1 if the four-bar does not assemble),
    ``distance (n,)`` (metric distance to the target; ``inf`` if it does not assemble).
    """

    pose: Array
    crank_angle: Array
    sigma: Array
    circuit: Array
    distance: Array

    @property
    def assembled(self) -> bool:
        """Whether the four-bar has any motion at all."""
        return bool(np.all(np.isfinite(self.distance)))


# --- constant tables ------------------------------------------------------------------------------
# Rows of the derivative table D = Re(W @ T), T = (αEp, βEs, γEps, α'Ep, β'Es, γ'Eps) with
# Ep = e^{iφ}, Es = e^{iψ}, Eps = e^{i(ψ−φ)}; f̃ = (f − f0)/2 and G = g/2 − g0/2:
# f̃φ, f̃ψ, f̃φφ, f̃ψψ, f̃φψ, G, Gφ, Gψ, Gφφ, Gψψ, Gφψ.
# The seventh column adds the constant g0/2 to G; the eighth makes a row of ones (D[11] = 1), so that
# G, Gφ, Gψ are "products" too.
_W = np.array(
    [
        [1j, 0, -1j, 0, 0, 0, 0, 0],
        [0, 1j, 1j, 0, 0, 0, 0, 0],
        [-1, 0, -1, 0, 0, 0, 0, 0],
        [0, -1, -1, 0, 0, 0, 0, 0],
        [0, 0, 1, 0, 0, 0, 0, 0],
        [0, 0, 0, 1, 1, 1, 1, 0],
        [0, 0, 0, 1j, 0, -1j, 0, 0],
        [0, 0, 0, 0, 1j, 1j, 0, 0],
        [0, 0, 0, -1, 0, -1, 0, 0],
        [0, 0, 0, 0, -1, -1, 0, 0],
        [0, 0, 0, 0, 0, 1, 0, 0],
        [0, 0, 0, 0, 0, 0, 0, 1],
    ],
    dtype=complex,
)
# Z = (G, Gφ, Gψ, H, Hφ, Hψ) with H = f̃φ Gψ − f̃ψ Gφ (the gradient of f across the curve) and its two
# derivatives: one matrix applied to thirteen products of rows of D.
_PP = np.array([[5, 6, 7, 0, 1, 2, 0, 4, 1, 4, 0, 3, 1], [11, 11, 11, 7, 6, 7, 10, 6, 8, 7, 9, 6, 10]])
_SH = np.zeros((6, 13))
_SH[0, 0] = _SH[1, 1] = _SH[2, 2] = 1.0
_SH[3, 3:5] = 1, -1  # H
_SH[4, 5:9] = 1, 1, -1, -1  # Hφ
_SH[5, 9:13] = 1, 1, -1, -1  # Hψ
# Newton on (G, H): det = Gφ Hψ − Gψ Hφ and the steps Δφ = (Gψ H − G Hψ)/det,
# Δψ = (G Hφ − Gφ H)/det: six products of rows of Z, differences of consecutive pairs.
_QQ = np.array([[1, 2, 2, 0, 0, 1], [5, 4, 3, 5, 4, 3]])


#: Rows of X = (Ep, Es, Eps, 1) taken to form T: (Ep, Es, Eps) for f̃, again for G, the constant, 1.
_I8 = np.array([0, 1, 2, 0, 1, 2, 3, 3])


@lru_cache(maxsize=16)
def _grid(samples: int, n_loops: int) -> tuple[Array, Array, Array, Array, Array]:
    """Sample tables for ``u = k / samples`` on loops extended by one sample at either end (the last
    sample before the first and the first after the last, so that every sample's neighbours on its
    closed loop are plain slices): ``e^{2πiu}``; ``−cos 2πu`` on the half ``u ≤ ½`` and the index map
    that mirrors it onto the extended loop (``cos`` is symmetric about ½); ``i σ`` on a rocking loop
    (σ = +1 for ``u ≤ ½``, −1 after); and the map from interior sample to extended index over all loops."""
    u = np.arange(samples) / samples
    ext = (np.arange(samples + 2) - 1) % samples
    mirror = np.minimum(ext, samples - ext)
    interior = np.arange(n_loops * samples)
    to_ext = interior + 2 * (interior // samples) + 1
    return (np.exp(2j * np.pi * u[ext]), -np.cos(2.0 * np.pi * u[: samples // 2 + 1]), mirror,
            1j * np.where(u[ext] <= 0.5, 1.0, -1.0), to_ext)


@lru_cache(maxsize=64)
def _row_starts(n: int, m: int) -> Array:
    """``[0, m, 2m, …]``: flat index of the first element of each of ``n`` rows of length ``m``."""
    return np.arange(0, n * m, m)


_METRIC_CACHE: weakref.WeakKeyDictionary[Metric, tuple[float, float, complex]] = weakref.WeakKeyDictionary()


def _metric_constants(metric: Metric) -> tuple[float, float, complex]:
    """``(M, J, c̄)``: mass, polar moment and barycenter (as x + iy) of the feature points."""
    got = _METRIC_CACHE.get(metric)
    if got is None:
        c = metric.barycenter
        got = (metric.mass, metric.polar_moment, complex(c[0], c[1]))
        _METRIC_CACHE[metric] = got
    return got


def _empty(n: int) -> ClosestPoses:
    nan = np.full(n, np.nan)
    return ClosestPoses(np.full((n, 3), np.nan), nan, nan.copy(), np.full(n, -1), np.full(n, np.inf))


def closest_poses(
    fourbar: FourBar,
    poses: ArrayLike,
    metric: Metric,
    *,
    samples: int = DEFAULT_SAMPLES,
    candidates: int = DEFAULT_CANDIDATES,
    warm_start: ClosestPoses | None = None,
    global_search: bool = True,
    iterations: int = NEWTON_ITERATIONS,
) -> ClosestPoses:
    """Closest poses of the motion of ``fourbar`` to target ``poses (n, 3)`` in ``metric``.

    Global over all circuits and branches (module doc). ``warm_start`` (a previous result for the same
    targets) adds its poses as candidates; with ``global_search=False`` only those are refined.
    A four-bar that does not assemble gives ``distance = inf`` and NaN poses.
    """
    q = np.asarray(poses, dtype=float).reshape(-1, 3)
    lp = loops(fourbar)
    if not lp or len(q) == 0:
        return _empty(len(q))
    with np.errstate(divide="ignore", invalid="ignore"):  # a degenerate (folded) configuration gives NaN
        return _closest(fourbar, lp, q, metric, samples, candidates, warm_start, global_search, iterations)


def _closest(fourbar: FourBar, lp: list[Loop], q: Array, metric: Metric, samples: int, candidates: int,
             warm_start: ClosestPoses | None, global_search: bool, iterations: int) -> ClosestPoses:
    """:func:`closest_poses` for targets ``q (n, 3)``, ``n ≥ 1``; ``lp`` the (non-empty) loops."""
    n = len(q)
    (x1, y1), (x2, y2) = fourbar.ground.tolist()
    (u1, v1), (u2, v2) = fourbar.coupler.tolist()
    A0, B0, a, b = complex(x1, y1), complex(x2, y2), complex(u1, v1), complex(u2, v2)
    r1, r2 = fourbar.crank, fourbar.follower
    hh = abs(b - a) ** 2
    M, J, cbar = _metric_constants(metric)

    # the quadratic form: c = (1 − w) A + w B, e^{iθ} = k0 (B − A)
    k0 = 1.0 / (b - a)
    vca = cbar - a
    w = k0 * vca
    C0 = (1.0 - w) * A0 + w * B0
    R0 = k0 * (B0 - A0)
    D0c = (B0 - A0).conjugate()
    gamma = r1 * r2 * (M * (1.0 - w).conjugate() * w - J * abs(k0) ** 2)
    g0h = 0.5 * (abs(B0 - A0) ** 2 + r1 * r1 + r2 * r2 - hh)
    rq = np.exp(1j * q[:, 2])
    cq = np.ascontiguousarray(q[:, :2]).view(complex)[:, 0] + rq * cbar
    # residual of the embedding: (√M (c − c_q), √J (e^{iθ} − e^{iθq})) = L0 + P (Ep, Es); and B − A
    sm, sj = math.sqrt(M), math.sqrt(J)
    L0 = np.array([sm * (C0 - cq), sj * (R0 - rq)])  # (2, n)
    P = np.array([[sm * (1.0 - w) * r1, sm * w * r2, 0.0], [-sj * k0 * r1, sj * k0 * r2, 0.0],
                  [-r1, r2, B0 - A0]])
    # coefficients (8, n): α, β = conj(L0)·P (per target), γ, α', β', γ', g0/2 (the four-bar only), 1
    coef = np.empty((8, n), dtype=complex)
    coef[:2] = P[:2, :2].T @ L0.conj()
    coef[2:] = np.array([[gamma], [-r1 * D0c], [r2 * D0c], [-r1 * r2], [g0h], [1.0]])

    # each start: (e^{iφ}, e^{iψ}) (2, n, k) to fall back on, and (φ, ψ) to refine
    starts: list[tuple[Array, Array]] = []
    if global_search or warm_start is None:
        starts.append(_coarse(lp, samples, candidates, A0, B0, r1, r2, hh, coef[:3]))
    if warm_start is not None and len(warm_start.crank_angle) == n:
        starts.append(_warm(warm_start, A0, B0, b))
    if len(starts) > 1:
        E0, ang0 = (np.concatenate([st[i] for st in starts], axis=2) for i in (0, 1))
    else:
        E0, ang0 = starts[0]
    k = E0.shape[2]
    nk = n * k
    ang = _newton(ang0.reshape(2, nk), np.repeat(coef, k, axis=1), iterations)

    # the distance without cancellation, at the refined points and at their starts (on the motion)
    E = np.empty((3, n, 2 * k), dtype=complex)  # e^{iφ}, e^{iψ}, 1: refined points, then their starts
    Ev = E.view(float).reshape(3, n, 2 * k, 2)
    np.cos(ang.reshape(2, n, k), out=Ev[:2, :, :k, 0])
    np.sin(ang.reshape(2, n, k), out=Ev[:2, :, :k, 1])
    E[:2, :, k:] = E0
    E[2] = 1.0
    R = (P @ E.reshape(3, 2 * nk)).reshape(3, n, 2 * k)  # residual rows, then B − A
    R[:2] += L0[:, :, None]
    sq = np.abs(R) ** 2
    f = sq[0] + sq[1]
    f[~(np.abs(sq[2] - hh) <= ON_MOTION_TOL * hh)] = np.inf  # left the motion (or NaN)
    col = np.arange(0, 2 * nk, 2 * k) + f.argmin(axis=1)
    Ep, d, dist2 = E[0].take(col), R[2].take(col), f.take(col)
    A = A0 + r1 * Ep
    rot = d * ((k0 * abs(b - a)) / np.abs(d))  # e^{iθ} = (B − A)/(b − a), unit
    t = A - rot * a
    pose = np.empty((n, 3))
    pose[:, 0], pose[:, 1], pose[:, 2] = t.real, t.imag, np.angle(rot)
    phi = np.angle(Ep)
    sigma = np.sign(((B0 - A).conj() * d).imag)
    found = dist2 < np.inf
    if not found.all():  # no candidate on the motion (cannot happen for a sample; kept as a status)
        pose[~found], phi[~found], sigma[~found] = np.nan, np.nan, np.nan
    return ClosestPoses(pose=pose, crank_angle=phi, sigma=sigma, circuit=_circuit(lp, phi, sigma),
                        distance=np.sqrt(dist2))


def _coarse(lp: list[Loop], samples: int, candidates: int, A0: complex, B0: complex, r1: float, r2: float,
            hh: float, abg: Array) -> tuple[Array, Array]:
    """Candidates at the lowest discrete local minima of ``f`` along every loop, sampled uniformly in
    its parameter (``abg (3, n)`` holds α, β, γ): ``(e^{iφ}, e^{iψ})`` of the samples and ``(φ, ψ)``,
    each ``(2, n, k)``."""
    L, S = len(lp), samples
    e_u, mcos_half, mirror, isig_rock, to_ext = _grid(S, L)
    if lp[0].kind == "full":  # both loops: the same crank angles, opposite signs
        Ep1 = complex(math.cos(lp[0].start), math.sin(lp[0].start)) * e_u
        Ep = np.concatenate([Ep1, Ep1])
        isig = np.concatenate([np.full(S + 2, 1j), np.full(S + 2, -1j)])
    else:  # φ = m − w cos 2πu: the second half of each loop mirrors the first
        phs = [lo.start + lo.half * mcos_half for lo in lp]
        ph = np.concatenate(phs) if L > 1 else phs[0]
        Eh = np.empty(ph.shape, dtype=complex)  # e^{iφ}, by cos and sin (cheaper than a complex exp)
        Ehv = Eh.view(float).reshape(-1, 2)
        np.cos(ph, out=Ehv[:, 0])
        np.sin(ph, out=Ehv[:, 1])
        Ep = Eh.reshape(L, -1).take(mirror, axis=1).ravel()
        isig = np.concatenate([isig_rock] * L) if L > 1 else isig_rock
    # the dyad: B − A = v (X + iσY), v = B0 − A, X = (h² − ρ2² + |v|²)/(2|v|²), Y = √(h²/|v|² − X²);
    # the loops assemble everywhere by construction, so Y² < 0 is rounding at a dead point
    v = (B0 - A0) - r1 * Ep
    inv = 1.0 / (v.real * v.real + v.imag * v.imag)
    X = (0.5 * (hh - r2 * r2)) * inv + 0.5
    Y = np.sqrt(np.maximum(hh * inv - X * X, 0.0))
    Es = (v * (1.0 / r2)) * ((X - 1.0) + isig * Y)  # (B − B0)/ρ2
    # f − f0 (per target) = 2 Re(α Ep + β Es + γ Eps); discrete local minima along each closed loop
    D = (abg.T @ np.array([Ep, Es, Es * Ep.conj()])).real.reshape(-1, L, S + 2)  # (n, loops, samples + 2)
    Dc = D[:, :, 1:-1]
    n = D.shape[0]
    Dm = np.where(Dc <= np.minimum(D[:, :, :-2], D[:, :, 2:]), Dc, np.inf).reshape(n, L * S)
    # the k lowest by repeated argmin (struck out in place); spare candidates repeat the best one
    base = _row_starts(n, L * S)
    flat = Dm.ravel()
    picks, values = [], []
    for j in range(min(candidates, L * S)):
        idx = base + Dm.argmin(axis=1)
        picks.append(idx)
        values.append(flat.take(idx))
        if j + 1 < candidates:
            flat[idx] = np.inf
    pick = np.array(picks).T - base[:, None]  # (n, k)
    if len(picks) > 1:
        pick = np.where(np.array(values).T < np.inf, pick, pick[:, :1])
    ext = to_ext.take(pick)
    E0 = np.array([Ep.take(ext), Es.take(ext)])
    return E0, np.angle(E0)


def _warm(prev: ClosestPoses, A0: complex, B0: complex, b: complex) -> tuple[Array, Array]:
    """Candidates ``(2, n, 1)`` (``e^{iφ}, e^{iψ}``) at a previous result's crank angle and the follower
    angle of its pose."""
    p = prev.pose
    ok = np.isfinite(p[:, 0]) & np.isfinite(prev.crank_angle)
    p = np.where(ok[:, None], p, 0.0)
    B = p[:, 0] + 1j * p[:, 1] + np.exp(1j * p[:, 2]) * b - B0
    E = np.array([np.exp(1j * np.where(ok, prev.crank_angle, 0.0)), B / np.maximum(np.abs(B), 1e-300)])
    return E[:, :, None], np.angle(E)[:, :, None]


def _newton(ang: Array, coef: Array, iterations: int) -> Array:
    """Newton's method on ``(G, H) = 0`` in both angles at once (module doc); ``ang (2, m)`` holds
    φ, ψ; ``coef (8, m)`` the coefficients α, β, γ, α', β', γ', g0/2 of f̃ and G, and 1. The first steps are
    clamped to ``MAX_STEP`` (a singular Jacobian gives a bounded step); every result is checked against
    its start by the caller."""
    m = ang.shape[1]
    a4 = np.zeros((4, m))  # φ, ψ, ψ − φ, 0: the iterate is a4[:2]
    a4[:2] = ang
    X = np.empty((4, m), dtype=complex)  # e^{i a4}: Ep, Es, Eps, 1
    Xv = X.view(float).reshape(4, m, 2)
    tol2 = STEP_TOL * STEP_TOL * 2 * m
    for it in range(iterations):
        np.subtract(a4[1], a4[0], out=a4[2])
        np.cos(a4, out=Xv[..., 0])
        np.sin(a4, out=Xv[..., 1])
        D = (_W @ (coef * X.take(_I8, axis=0))).real
        F = D.take(_PP, axis=0)
        Z = _SH @ (F[0] * F[1])  # G, Gφ, Gψ, H, Hφ, Hψ
        Q = Z.take(_QQ, axis=0)
        Q = (Q[0] * Q[1]).reshape(3, 2, m)
        S = Q[:, 0] - Q[:, 1]  # det, det·Δφ, det·Δψ
        step = S[1:] / S[0]
        if it < CLAMPED_STEPS:
            step = np.fmin(np.fmax(step, -MAX_STEP), MAX_STEP)  # NaN (singular) → a bounded step
        a4[:2] += step
        if it >= 1:
            s = step.ravel()
            if s @ s <= tol2:
                break
    return a4[:2]

def _circuit(lp: list[Loop], phi: Array, sigma: Array) -> Array:
    """Loop index of configurations ``(phi, sigma)`` (as :func:`pipeline.fourbar.circuit_of`)."""
    if lp[0].kind == "full":
        return np.where(sigma >= 0, 0, 1)
    if len(lp) == 1:
        return np.zeros(phi.shape, dtype=int)
    off = np.abs(np.angle(np.exp(1j * (phi - lp[0].start))))
    return np.where(off <= lp[0].half + 1e-9, 0, 1)
