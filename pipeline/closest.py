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
``g = 0``; every derivative of ``f`` and ``g`` is a real or imaginary part of the six terms
``α e^{iφ}, …, γ' e^{i(ψ−φ)}``, so they are analytic and cheap.

1. **Coarse search.** Every circuit is sampled uniformly in its loop parameter (see
   :mod:`pipeline.fourbar`; on a rocking crank the samples cluster at the dead points, where the two
   σ-branches join, so each loop is one closed sequence). The samples (``e^{iφ}``, ``e^{iψ}`` by the
   dyad, and the target-free term ``Re(γ e^{i(ψ−φ)})``) are computed once per call; ``f`` along them is
   then four products per sample and target, and the lowest discrete local minima of each target's
   closed sequences become candidates.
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

**Implementation.** Steps 1–4 run in one numba kernel (:func:`_kernel`), a loop over the targets with
scalar arithmetic and no allocation inside it; the samples are made once per call. Vectorised numpy
spent most of its time in the per-call overhead of its ~100 small array operations (about 55 µs a pose
on the Hsieh task); the kernel with its Python call takes about 5 µs a pose. The kernel is compiled on
the first call of a process (about 5 s) and cached on disk (``__pycache__`` next to this module, or
``NUMBA_CACHE_DIR``; numba recompiles when this file changes), so a later process, a worker among them,
loads it in about 0.4 s. Module constants are frozen into the compiled code. Inputs are copied to
C-ordered float arrays, so that every call uses the one compiled signature. Floating-point semantics are
strict IEEE (no fastmath, numpy's error model: a division by zero gives inf or NaN); a degenerate
(folded) configuration gives NaN, which the safeguard discards.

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

from .errors import InputError
from .fourbar import FourBar, Loop, configuration, loops
from .kernels import kernel
from .metric import Metric
from .se2 import Array, to_affine

#: Samples per circuit in the coarse search.
DEFAULT_SAMPLES = 384
#: Samples per circuit of the dense fallback for targets the kernel leaves without a finite pose.
FALLBACK_SAMPLES = 20_000
#: Lowest discrete local minima refined per target.
DEFAULT_CANDIDATES = 3
#: Newton iterations at most (quadratic convergence from a sample; it stops early when converged).
NEWTON_ITERATIONS = 5
#: Largest Newton step in either angle (radians), in the first ``CLAMPED_STEPS`` steps (later ones are
#: small wherever Newton converges; a diverging candidate is discarded by the final check).
MAX_STEP = 0.3
CLAMPED_STEPS = 2
#: Newton stops when the step's root mean square over the two angles is below this (radians):
#: convergence is quadratic, so the error left after such a step is of the order of its square.
STEP_TOL = 1e-8
#: A refined point is on the motion if ``| |B − A|² − h² | ≤ ON_MOTION_TOL · h²``.
ON_MOTION_TOL = 1e-10
#: The warm start's follower direction ``(B − B0)/|B − B0|`` divides by at least this.
_TINY = 1e-300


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


_METRIC_CACHE: weakref.WeakKeyDictionary[Metric, tuple[float, float, complex]] = weakref.WeakKeyDictionary()
#: Warm-start arrays when there is none: ``(0, 3)`` poses and ``(0,)`` crank angles.
_NO_POSE = np.zeros((0, 3))
_NO_ANGLE = np.zeros(0)


def metric_constants(metric: Metric) -> tuple[float, float, complex]:
    """``(M, J, c̄)``: mass, polar moment and barycenter (as x + iy) of the feature points."""
    got = _METRIC_CACHE.get(metric)
    if got is None:
        c = metric.barycenter
        got = (metric.mass, metric.polar_moment, complex(c[0], c[1]))
        _METRIC_CACHE[metric] = got
    return got


@lru_cache(maxsize=16)
def _unit_circle(samples: int) -> Array:
    """``(2, samples)``: ``cos 2πu`` and ``sin 2πu`` at ``u = k / samples``."""
    u = 2.0 * np.pi * np.arange(samples) / samples
    return np.array([np.cos(u), np.sin(u)])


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
    targets) adds its poses as candidates; with ``global_search=False`` only those are refined (the
    global search runs anyway when there is no usable warm start).
    A four-bar that does not assemble gives ``distance = inf`` and NaN poses. Targets that are not
    finite numbers raise :class:`InputError`.
    """
    if not isinstance(fourbar, FourBar) or not isinstance(metric, Metric):
        raise InputError("fourbar" if not isinstance(fourbar, FourBar) else "metric",
                         "must be a FourBar and a Metric (see pipeline.load_fourbar, Metric.from_points)")
    try:
        q = np.array(poses, dtype=float, order="C")  # a fresh copy: one kernel signature
    except (TypeError, ValueError):
        raise InputError("poses", "must be numbers: one pose [x, y, θ] or a list of them") from None
    if q.ndim not in (1, 2) or q.shape[-1] != 3:
        raise InputError("poses", f"must be one pose [x, y, θ] or a list of them, not shape {q.shape}")
    q = q.reshape(-1, 3)
    if not np.all(np.isfinite(q)):
        raise InputError("poses", "must be finite numbers (no NaN or infinity)")
    lp = loops(fourbar)
    if not lp or len(q) == 0:
        return _empty(len(q))
    M, J, cbar = metric_constants(metric)
    if warm_start is not None and len(warm_start.crank_angle) == len(q):
        warm_pose = np.array(warm_start.pose, dtype=float, order="C")
        warm_angle = np.array(warm_start.crank_angle, dtype=float, order="C")
        coarse = global_search
    else:
        warm_pose, warm_angle, coarse = _NO_POSE, _NO_ANGLE, True
    first, second = lp[0], lp[-1]
    # the outputs are made here: a kernel's returned arrays cost ~1 µs each to box
    n = len(q)
    pose, rows, circuit = np.empty((n, 3)), np.empty((3, n)), np.empty(n, dtype=np.int64)
    _kernel(fourbar.ground, fourbar.coupler, fourbar.crank, fourbar.follower, M, J, cbar,
            first.kind == "full", len(lp), first.start, first.half, second.start, second.half,
            q, warm_pose, warm_angle, coarse, _unit_circle(samples), candidates, iterations,
            pose, rows, circuit)
    phi, sigma, dist = rows[0], rows[1], rows[2]  # (indexing is faster than unpacking)
    bad = ~np.isfinite(dist)
    if np.any(bad):  # a degenerate motion (e.g. the crank pin through B0): the densest samples decide
        _fallback(fourbar, lp, q, metric, np.nonzero(bad)[0], pose, phi, sigma, circuit, dist)
    return ClosestPoses(pose=pose, crank_angle=phi, sigma=sigma, circuit=circuit, distance=dist)


def _fallback(fourbar: FourBar, lp: list[Loop], q: Array, metric: Metric, idx: Array, pose: Array, phi: Array,
              sigma: Array, circuit: Array, dist: Array) -> None:
    """The nearest of ``FALLBACK_SAMPLES`` assembled samples per circuit, for the targets ``idx`` that
    the kernel left without a finite closest pose (every candidate NaN: a folded four-bar whose crank
    pin passes through B0, where the dyad divides by zero). Fills the output rows in place."""
    u = np.arange(FALLBACK_SAMPLES) / FALLBACK_SAMPLES
    Yq = metric.coords(to_affine(q[idx])).reshape(len(idx), 6)
    for k, lo in enumerate(lp):
        ph, sg = lo.crank(u)
        cfg = configuration(fourbar, ph, sg)
        ok = cfg.valid & np.all(np.isfinite(cfg.pose), axis=1)
        if not np.any(ok):
            continue
        P, PH, SG = cfg.pose[ok], ph[ok], sg[ok]  # the assembled samples
        Y = metric.coords(to_affine(P)).reshape(-1, 6)
        D2 = np.sum((Yq[:, None, :] - Y[None]) ** 2, axis=-1)
        j = np.argmin(D2, axis=1)
        d = np.sqrt(D2[np.arange(len(idx)), j])
        for target, dj, jj in zip(idx, d, j, strict=True):
            if not dj < dist[target]:
                continue
            pose[target] = P[jj]
            phi[target], sigma[target], circuit[target], dist[target] = PH[jj], SG[jj], k, dj


# --- the kernel -----------------------------------------------------------------------------------
@kernel
def _kernel(ground: Array, coupler: Array, r1: float, r2: float, M: float, J: float, cbar: complex,
            full: bool, n_loops: int, start0: float, half0: float, start1: float, half1: float,
            q: Array, warm_pose: Array, warm_angle: Array, coarse: bool, circle: Array, candidates: int,
            iterations: int, pose: Array, rows: Array, circuit: Array) -> None:
    """:func:`closest_poses` for targets ``q (n, 3)``, ``n ≥ 1``, on a four-bar that assembles.

    The four-bar: ``ground (2, 2)`` (A0, B0), ``coupler (2, 2)`` (a, b), crank ``r1`` and follower
    ``r2``; the metric: mass ``M``, polar moment ``J``, barycenter ``cbar``. Its loops
    (:func:`pipeline.fourbar.loops`): all full (then ``start0`` is the crank angle at u = 0, both loops)
    or ``n_loops`` rocking ones of midpoints ``start0``, ``start1`` and half widths ``half0``, ``half1``.
    ``warm_pose (n or 0, 3)`` and ``warm_angle (n or 0,)``: a previous result to start from as well;
    ``coarse``: whether to search the samples (``circle (2, S)``: ``cos, sin`` of ``2πk/S``) for the
    ``candidates`` lowest local minima. Fills ``pose (n, 3)``, ``rows (3, n)`` (crank angle, σ,
    distance) and ``circuit (n,)``.
    """
    n = q.shape[0]
    A0, B0 = complex(ground[0, 0], ground[0, 1]), complex(ground[1, 0], ground[1, 1])
    a, b = complex(coupler[0, 0], coupler[0, 1]), complex(coupler[1, 0], coupler[1, 1])
    hh = abs(b - a) ** 2
    ba = abs(b - a)
    # the quadratic form: c = (1 − w) A + w B, e^{iθ} = k0 (B − A)
    k0 = 1.0 / (b - a)
    w = k0 * (cbar - a)
    C0 = (1.0 - w) * A0 + w * B0
    R0 = k0 * (B0 - A0)
    D0 = B0 - A0
    gamma = r1 * r2 * (M * (1.0 - w).conjugate() * w - J * abs(k0) ** 2)
    ga, gb, gc = -r1 * D0.conjugate(), r2 * D0.conjugate(), -r1 * r2  # α', β', γ'
    g0h = 0.5 * (abs(D0) ** 2 + r1 * r1 + r2 * r2 - hh)
    sm, sj = math.sqrt(M), math.sqrt(J)
    # the residual of the embedding, (√M (c − c_q), √J (e^{iθ} − e^{iθq})) = L0 + P (e^{iφ}, e^{iψ})
    p00, p01 = sm * (1.0 - w) * r1, sm * w * r2
    p10, p11 = -sj * k0 * r1, sj * k0 * r2

    # the samples of all loops, loop after loop: e^{iφ} = (epr, epi), e^{iψ} = (esr, esi), Re(γ e^{i(ψ−φ)})
    S = circle.shape[1]
    ns = n_loops * S if coarse else 0
    epr, epi, esr, esi, gre = np.empty(ns), np.empty(ns), np.empty(ns), np.empty(ns), np.empty(ns)
    for lo in range(n_loops if coarse else 0):
        base = lo * S
        if full:  # both loops: the same crank angles, opposite signs
            c0, s0 = math.cos(start0), math.sin(start0)
            for j in range(S):
                epr[base + j] = c0 * circle[0, j] - s0 * circle[1, j]
                epi[base + j] = s0 * circle[0, j] + c0 * circle[1, j]
        else:  # φ = m − w cos 2πu: the second half of each loop mirrors the first
            mid, half = (start0, half0) if lo == 0 else (start1, half1)
            for j in range(S // 2 + 1):
                ph = mid - half * circle[0, j]
                epr[base + j], epi[base + j] = math.cos(ph), math.sin(ph)
            for j in range(S // 2 + 1, S):
                epr[base + j], epi[base + j] = epr[base + S - j], epi[base + S - j]
        for j in range(S):
            sig = (1.0 if lo == 0 else -1.0) if full else (1.0 if 2 * j <= S else -1.0)
            # the dyad: B − A = v (X + iσY), v = B0 − A, X = (h² − ρ2² + |v|²)/(2|v|²),
            # Y = √(h²/|v|² − X²); the loops assemble everywhere, so Y² < 0 is rounding at a dead point
            k = base + j
            vr, vi = D0.real - r1 * epr[k], D0.imag - r1 * epi[k]
            inv = 1.0 / (vr * vr + vi * vi)
            X = (0.5 * (hh - r2 * r2)) * inv + 0.5
            Y = sig * math.sqrt(max(hh * inv - X * X, 0.0))
            esr[k] = (vr * (X - 1.0) - vi * Y) / r2  # (B − B0)/ρ2
            esi[k] = (vr * Y + vi * (X - 1.0)) / r2
            gre[k] = (gamma.real * (esr[k] * epr[k] + esi[k] * epi[k])
                      - gamma.imag * (esi[k] * epr[k] - esr[k] * epi[k]))

    kc = min(candidates, ns)
    nw = 1 if warm_pose.shape[0] == n else 0
    fvals = np.empty(ns)
    pick = np.empty(kc, dtype=np.int64)  # the lowest local minima found, best first
    pval = np.empty(kc)
    start = np.empty((kc + nw, 4))  # candidates: e^{iφ}, e^{iψ} as (cos, sin) pairs
    phi_out, sigma_out, dist = rows[0], rows[1], rows[2]
    for t in range(n):
        rq = complex(math.cos(q[t, 2]), math.sin(q[t, 2]))
        cq = complex(q[t, 0], q[t, 1]) + rq * cbar
        L00, L01 = sm * (C0 - cq), sj * (R0 - rq)
        alpha = p00 * L00.conjugate() + p10 * L01.conjugate()
        beta = p01 * L00.conjugate() + p11 * L01.conjugate()

        # 1. the lowest discrete local minima of f − f0 along each closed loop (ties: the first sample)
        for k in range(ns):
            fvals[k] = (alpha.real * epr[k] - alpha.imag * epi[k] + beta.real * esr[k] - beta.imag * esi[k]
                        + gre[k])
        found = 0
        for lo in range(n_loops if kc > 0 else 0):
            base = lo * S
            for j in range(S):
                v = fvals[base + j]
                prev = fvals[base + j - 1] if j > 0 else fvals[base + S - 1]
                nxt = fvals[base + j + 1] if j < S - 1 else fvals[base]
                if not (v <= prev and v <= nxt):
                    continue
                if found == kc and not v < pval[kc - 1]:
                    continue
                m = found if found < kc else kc - 1
                while m > 0 and pval[m - 1] > v:
                    pval[m], pick[m] = pval[m - 1], pick[m - 1]
                    m -= 1
                pval[m], pick[m] = v, base + j
                found = min(found + 1, kc)
        for c in range(found):
            k = pick[c]
            start[c, 0], start[c, 1], start[c, 2], start[c, 3] = epr[k], epi[k], esr[k], esi[k]
        nc = found
        if nw:  # the previous crank angle and the follower direction of the previous pose
            x, y, th, ph = warm_pose[t, 0], warm_pose[t, 1], warm_pose[t, 2], warm_angle[t]
            if not (math.isfinite(x) and math.isfinite(ph)):
                x, y, th, ph = 0.0, 0.0, 0.0, 0.0
            B = complex(x, y) + complex(math.cos(th), math.sin(th)) * b - B0
            B = B / max(abs(B), _TINY)
            start[nc, 0], start[nc, 1] = math.cos(ph), math.sin(ph)
            start[nc, 2], start[nc, 3] = B.real, B.imag
            nc += 1

        # 2.–3. refine every candidate, then keep the best refined point or start that is on the motion
        best, best_ep, best_d = math.inf, complex(0.0, 0.0), complex(0.0, 0.0)
        for c in range(2 * nc):
            if c < nc:
                ph, ps = _newton(math.atan2(start[c, 1], start[c, 0]), math.atan2(start[c, 3], start[c, 2]),
                                 alpha, beta, gamma, ga, gb, gc, g0h, iterations)
                ep, es = complex(math.cos(ph), math.sin(ph)), complex(math.cos(ps), math.sin(ps))
            else:
                s = c - nc
                ep, es = complex(start[s, 0], start[s, 1]), complex(start[s, 2], start[s, 3])
            d = D0 - r1 * ep + r2 * es  # B − A
            if not abs(abs(d) ** 2 - hh) <= ON_MOTION_TOL * hh:
                continue  # left the motion (or NaN)
            e0, e1 = L00 + p00 * ep + p01 * es, L01 + p10 * ep + p11 * es
            f = e0.real * e0.real + e0.imag * e0.imag + e1.real * e1.real + e1.imag * e1.imag
            if f < best:
                best, best_ep, best_d = f, ep, d

        # 4. the pose of the best point
        if best == math.inf:  # no candidate on the motion (cannot happen for a sample; kept as a status)
            pose[t, 0] = pose[t, 1] = pose[t, 2] = phi_out[t] = sigma_out[t] = math.nan
            circuit[t], dist[t] = -1, math.inf
            continue
        A = A0 + r1 * best_ep
        rot = best_d * ((k0 * ba) / abs(best_d))  # e^{iθ} = (B − A)/(b − a), unit
        tr = A - rot * a
        pose[t, 0], pose[t, 1], pose[t, 2] = tr.real, tr.imag, math.atan2(rot.imag, rot.real)
        ph = math.atan2(best_ep.imag, best_ep.real)
        cr = ((B0 - A).conjugate() * best_d).imag
        sg = 1.0 if cr > 0.0 else (-1.0 if cr < 0.0 else 0.0)
        phi_out[t], sigma_out[t], dist[t] = ph, sg, math.sqrt(best)
        if full:
            circuit[t] = 0 if sg >= 0.0 else 1
        elif n_loops == 1:
            circuit[t] = 0
        else:  # as pipeline.fourbar.circuit_of
            off = abs(math.atan2(math.sin(ph - start0), math.cos(ph - start0)))
            circuit[t] = 0 if off <= half0 + 1e-9 else 1


@kernel
def _newton(ph: float, ps: float, alpha: complex, beta: complex, gamma: complex, ga: complex, gb: complex,
            gc: float, g0h: float, iterations: int) -> tuple[float, float]:
    """Newton's method on ``(G, H) = 0`` in both angles at once (module doc) from ``(φ, ψ)``, with
    ``f̃ = (f − f0)/2 = Re(α e^{iφ} + β e^{iψ} + γ e^{i(ψ−φ)})``, ``G = g/2 = g0h + Re(α' e^{iφ} + …)``
    (``ga, gb, gc`` = α', β', γ') and ``H = f̃φ Gψ − f̃ψ Gφ``. The first steps are clamped to ``MAX_STEP``
    (a singular Jacobian gives a bounded step); the caller checks the result against its start."""
    tol2 = 2.0 * STEP_TOL * STEP_TOL
    for it in range(iterations):
        ep, es = complex(math.cos(ph), math.sin(ph)), complex(math.cos(ps), math.sin(ps))
        eps = es * ep.conjugate()
        ta, tb, tc = alpha * ep, beta * es, gamma * eps
        ua, ub, uc = ga * ep, gb * es, gc * eps
        # derivatives: ∂φ e^{iφ} = i e^{iφ}, ∂φ e^{i(ψ−φ)} = −i e^{i(ψ−φ)}, and Re(i z) = −Im z
        f_p, f_s = tc.imag - ta.imag, -tb.imag - tc.imag
        f_pp, f_ss, f_ps = -ta.real - tc.real, -tb.real - tc.real, tc.real
        G = g0h + ua.real + ub.real + uc.real
        G_p, G_s = uc.imag - ua.imag, -ub.imag - uc.imag
        G_pp, G_ss, G_ps = -ua.real - uc.real, -ub.real - uc.real, uc.real
        H = f_p * G_s - f_s * G_p
        H_p = f_pp * G_s + f_p * G_ps - f_ps * G_p - f_s * G_pp
        H_s = f_ps * G_s + f_p * G_ss - f_ss * G_p - f_s * G_ps
        det = G_p * H_s - G_s * H_p
        dph, dps = (G_s * H - G * H_s) / det, (G * H_p - G_p * H) / det
        if it < CLAMPED_STEPS:  # NaN (singular) → a bounded step
            dph = -MAX_STEP if not dph >= -MAX_STEP else min(dph, MAX_STEP)
            dps = -MAX_STEP if not dps >= -MAX_STEP else min(dps, MAX_STEP)
        ph += dph
        ps += dps
        if it >= 1 and dph * dph + dps * dps <= tol2:
            break
    return ph, ps
