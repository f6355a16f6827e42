"""The global closest pose of a four-bar's motion to target poses (SPEC §3, seed paper §4).

For a target ``q`` the closest pose is ``p = argmin dist(q, ·)`` over the *whole* motion: every circuit
and both assembly branches. The seed paper used a local constrained optimiser (1–2 ms a point, "no
guarantee that we really end up in the global minimum"). Here it is global and batched:

1. **Coarse search.** Every circuit is sampled uniformly in its loop parameter (see
   :mod:`pipeline.fourbar`: on a rocking crank the samples cluster at the dead points, where the two
   σ-branches join, so each loop is one closed sequence). In the metric's Euclidean embedding of SE(2)
   (:meth:`Metric.embed`) all target–sample distances are one matrix product. The lowest discrete
   local minima of each target's distance sequence become candidates.
2. **Refinement.** Each candidate is refined by safeguarded Newton iterations on ``f(angle) = dist²``
   in a chart of the motion: driven by the crank angle φ, or by the follower angle ψ where the crank
   chart is ill-conditioned (near a crank dead point the follower angle is a smooth parameter, and
   the two charts are singular together only at a folding four-bar). Derivatives are analytic
   (implicit differentiation of the circle constraints, first and second order).
3. **Warm start.** A previous result adds its crank angles as extra candidates, so the evolution never
   loses a minimum it was tracking; ``global_search=False`` refines only those.

The result reports, per target, the pose, crank angle φ, assembly sign σ, circuit (loop index), the
metric distance, and the loop parameter.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike

from .fourbar import FourBar, circuit_of, dyad_solve, loops
from .metric import Metric
from .se2 import Array

#: Samples per circuit in the coarse search.
DEFAULT_SAMPLES = 128
#: Lowest discrete local minima refined per target.
DEFAULT_CANDIDATES = 3
#: Newton iterations (quadratic convergence from a sample spacing; extra ones cost little).
NEWTON_ITERATIONS = 4
#: Largest Newton step in a chart angle (radians).
MAX_STEP = 0.3
#: Step halvings tried when a Newton step leaves the motion or increases the distance.
HALVINGS = 4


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


def _c(p: ArrayLike) -> Array:
    p = np.asarray(p, dtype=float)
    return p[..., 0] + 1j * p[..., 1]


@dataclass(frozen=True, eq=False)
class _Chart:
    """A dyad chart, per candidate: the linkage driven at pivot ``P0`` by the angle of its pin
    ``A = P0 + r e^{i angle}``; the other pin B lies at ``|B − Q0| = rho``, on side ``sign``.

    Constants are folded for speed: ``k1 = h² − rho²``, ``cw = conj(w)/h²`` with ``w`` the coupler
    vector from the driven moving pivot to the other one, ``vc`` the barycenter of the feature points
    relative to the driven moving pivot (coupler frame).
    """

    P0: Array
    r: Array
    Q0: Array
    k1: Array
    sign: Array
    cw: Array
    vc: Array


class _Objective:
    """``f = M|c − c_q|² + J|e^{iθ} − e^{iθ_q}|²``, c the coupler barycenter (see the metric doc)."""

    def __init__(self, metric: Metric, targets: Array) -> None:
        self.M = metric.mass
        self.J = metric.polar_moment
        self.cbar = complex(*metric.barycenter)
        self.rot_q = np.exp(1j * targets[:, 2])
        self.c_q = targets[:, 0] + 1j * targets[:, 1] + self.rot_q * self.cbar


def _pins(ch: _Chart, hh: float, ang: Array) -> tuple[Array, Array, Array, Array]:
    """Crank pin A, coupler vector d = B − A, rotation e^{iθ} and the validity mask."""
    A = ch.P0 + ch.r * np.exp(1j * ang)
    v = ch.Q0 - A
    e = np.abs(v)
    x = (ch.k1 + e * e) / (2.0 * e)
    h2 = hh - x * x
    d = (v / e) * (x + 1j * ch.sign * np.sqrt(np.maximum(h2, 0.0)))
    return A, d, d * ch.cw, h2 >= 0.0


def _value(ch: _Chart, hh: float, ang: Array, obj: _Objective, tq: Array, rq: Array) -> Array:
    """``f = dist²`` along the chart (``inf`` where it does not assemble)."""
    A, _, rot, valid = _pins(ch, hh, ang)
    delta = A + rot * ch.vc - tq
    dr = rot - rq  # |dr|² = 2(1 − cos Δθ), without the cancellation
    f = obj.M * np.abs(delta) ** 2 + obj.J * np.abs(dr) ** 2
    return np.where(valid, f, np.inf)


def _derivatives(ch: _Chart, hh: float, ang: Array, obj: _Objective, tq: Array, rq: Array
                 ) -> tuple[Array, Array, Array]:
    """``f, f', f''`` along the chart angle, by implicit differentiation of the circle constraints.

    With ``Ar = A − P0``: ``A' = i Ar``, ``A'' = −Ar``; the other pin moves on its circle,
    ``B' = ψ' i bq`` (``bq = B − Q0``) with ``ψ' = Re(d̄ A')/k``, ``k = Im(b̄q d)``, from
    ``d·d' = 0``; differentiating once more gives ψ''. The coupler angle has ``θ' = Im(d̄ d')/h²``.
    """
    A, d, rot, valid = _pins(ch, hh, ang)
    rvc = rot * ch.vc
    delta = A + rvc - tq
    z = rot * np.conj(rq)  # e^{i(θ − θq)}
    dr = rot - rq
    f = np.where(valid, obj.M * np.abs(delta) ** 2 + obj.J * np.abs(dr) ** 2, np.inf)
    Ar = A - ch.P0
    A1 = 1j * Ar
    bq = A + d - ch.Q0
    cd = np.conj(d)
    k = (np.conj(bq) * d).imag
    psi1 = (cd * A1).real / k
    d1 = psi1 * 1j * bq - A1
    th1 = (cd * d1).imag / hh
    psi2 = (psi1 * psi1 * (cd * bq).real - (cd * Ar).real - np.abs(d1) ** 2) / k
    d2 = (psi2 * 1j - psi1 * psi1) * bq + Ar
    th2 = (cd * d2).imag / hh
    c1 = A1 + 1j * th1 * rvc
    c2 = (1j * th2 - th1 * th1) * rvc - Ar
    cdel = np.conj(delta)
    f1 = 2.0 * (obj.M * (cdel * c1).real + obj.J * th1 * z.imag)
    f2 = 2.0 * (obj.M * (np.abs(c1) ** 2 + (cdel * c2).real)
                + obj.J * (th2 * z.imag + th1 * th1 * z.real))
    return f, f1, f2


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
    targets) adds its crank angles as candidates; with ``global_search=False`` only those are refined.
    A four-bar that does not assemble gives ``distance = inf`` and NaN poses.
    """
    q = np.asarray(poses, dtype=float).reshape(-1, 3)
    n = len(q)
    lp = loops(fourbar)
    if not lp or n == 0:
        nan = np.full(n, np.nan)
        return ClosestPoses(np.full((n, 3), np.nan), nan, nan.copy(), np.full(n, -1),
                            np.full(n, np.inf))
    A0, B0 = _c(fourbar.ground[0]), _c(fourbar.ground[1])
    a, b = _c(fourbar.coupler[0]), _c(fourbar.coupler[1])
    h = fourbar.coupler_length
    obj = _Objective(metric, q)

    hh = h * h
    cbar = obj.cbar
    sm, sj = np.sqrt(obj.M), np.sqrt(obj.J)
    starts_phi: list[Array] = []
    starts_sig: list[Array] = []
    if global_search or warm_start is None:
        # coarse search: every circuit sampled uniformly in its loop parameter u
        u = np.arange(samples) / samples
        kinds = np.array([lo.kind == "full" for lo in lp])
        start = np.array([lo.start for lo in lp])[:, None]
        half = np.array([lo.half for lo in lp])[:, None]
        fixed = np.array([lo.sigma for lo in lp])[:, None]
        phi_s = np.where(kinds[:, None], start + 2.0 * np.pi * u, start - half * np.cos(2.0 * np.pi * u))
        sig_s = np.where(kinds[:, None], fixed, np.where(u <= 0.5, 1.0, -1.0))
        A, B, valid = dyad_solve(A0, fourbar.crank, B0, fourbar.follower, h, phi_s.ravel(),
                                 sig_s.ravel())
        rot = (B - A) * (np.conj(b - a) / hh)
        c = A + rot * (cbar - a)
        Ys = np.stack([sm * c.real, sm * c.imag, sj * rot.real, sj * rot.imag], axis=1)
        Yq = np.stack([sm * obj.c_q.real, sm * obj.c_q.imag, sj * obj.rot_q.real,
                       sj * obj.rot_q.imag], axis=1)
        D = (Yq * Yq).sum(1)[:, None] + (Ys * Ys).sum(1)[None, :] - 2.0 * (Yq @ Ys.T)
        D = np.where(valid, D, np.inf)  # (n, samples · loops): distances²
        prev, nxt = _neighbours(len(lp), samples)
        Dp, Dn = D[:, prev], D[:, nxt]
        Dm = np.where((D <= Dp) & (D < Dn), D, np.inf)
        M = D.shape[1]
        k = min(candidates, M)
        pick = np.argpartition(Dm, k - 1, axis=1)[:, :k] if k < M else np.tile(np.arange(M), (n, 1))
        ok = np.isfinite(np.take_along_axis(Dm, pick, 1))
        pick = np.where(ok, pick, np.argmin(D, axis=1)[:, None])  # fewer than k local minima
        # parabolic interpolation of the samples around each minimum, in u
        d0 = np.take_along_axis(D, pick, 1)
        dp, dn = np.take_along_axis(Dp, pick, 1), np.take_along_axis(Dn, pick, 1)
        curv = dp - 2.0 * d0 + dn
        off = np.where(np.isfinite(curv) & (curv > 0), 0.5 * (dp - dn) / np.where(curv > 0, curv, 1.0), 0.0)
        loop_i, ui = np.divmod(pick, samples)
        uu = (ui + np.clip(off, -0.5, 0.5)) / samples
        full = kinds[loop_i]
        st, hf = start[loop_i, 0], half[loop_i, 0]
        starts_phi.append(np.where(full, st + 2.0 * np.pi * uu, st - hf * np.cos(2.0 * np.pi * uu)))
        starts_sig.append(np.where(full, fixed[loop_i, 0], np.where(np.mod(uu, 1.0) <= 0.5, 1.0, -1.0)))
    if warm_start is not None and len(warm_start.crank_angle) == n:
        wp, ws = warm_start.crank_angle, warm_start.sigma
        good = np.isfinite(wp)
        fallback_phi = starts_phi[0][:, 0] if starts_phi else np.zeros(n)
        fallback_sig = starts_sig[0][:, 0] if starts_sig else np.ones(n)
        starts_phi.append(np.where(good, wp, fallback_phi)[:, None])
        starts_sig.append(np.where(good & (ws != 0), ws, fallback_sig)[:, None])
    phi0 = np.concatenate(starts_phi, axis=1)
    kc = phi0.shape[1]
    phi0 = phi0.ravel()
    sig0 = np.concatenate(starts_sig, axis=1).ravel()
    tq = np.repeat(obj.c_q, kc)
    rq = np.repeat(obj.rot_q, kc)

    # the better-conditioned chart for each candidate: the crank angle, or the follower angle
    # near a crank dead point (|sin μ| small); both are singular together only when it folds
    A, B, _ = dyad_solve(A0, fourbar.crank, B0, fourbar.follower, h, phi0, sig0)
    sin_mu = np.abs((np.conj(B - A) * (B - B0)).imag) / fourbar.follower
    sin_la = np.abs((np.conj(A - B) * (A - A0)).imag) / fourbar.crank
    crank = ~(sin_mu < sin_la)
    tau = np.sign((np.conj(A0 - B) * (A - B)).imag)
    ch = _Chart(
        P0=np.where(crank, A0, B0),
        r=np.where(crank, fourbar.crank, fourbar.follower),
        Q0=np.where(crank, B0, A0),
        k1=np.where(crank, hh - fourbar.follower**2, hh - fourbar.crank**2),
        sign=np.where(crank, sig0, np.where(tau == 0, 1.0, tau)),
        cw=np.where(crank, np.conj(b - a), np.conj(a - b)) / hh,
        vc=np.where(crank, cbar - a, cbar - b),
    )
    ang = np.where(crank, phi0, np.angle(B - B0))
    ang, f = _newton(ch, hh, ang, obj, tq, rq, iterations)

    # the best candidate per target
    f = f.reshape(n, kc)
    best = np.argmin(f, axis=1)
    sel = np.arange(n) * kc + best
    Ap, d, rot, _ = _pins(_Chart(*(np.asarray(x)[sel] for x in (
        ch.P0, ch.r, ch.Q0, ch.k1, ch.sign, ch.cw, ch.vc))), hh, ang[sel])
    on_crank = crank[sel]
    A = np.where(on_crank, Ap, Ap + d)
    B = np.where(on_crank, Ap + d, Ap)
    rot = (B - A) * np.conj(b - a) / hh
    t = A - rot * a
    pose = np.stack([t.real, t.imag, np.angle(rot)], axis=-1)
    phi = np.angle(A - A0)
    sigma = np.sign((np.conj(B0 - A) * (B - A)).imag)
    dist = np.sqrt(np.maximum(f[np.arange(n), best], 0.0))
    return ClosestPoses(pose=pose, crank_angle=phi, sigma=sigma,
                        circuit=circuit_of(fourbar, phi, sigma), distance=dist)


@lru_cache(maxsize=64)
def _neighbours(n_loops: int, samples: int) -> tuple[Array, Array]:
    """Indices of the previous and next sample on the same (closed) loop."""
    idx = np.arange(n_loops * samples)
    base = (idx // samples) * samples
    return base + (idx - base - 1) % samples, base + (idx - base + 1) % samples


def _newton(ch: _Chart, hh: float, ang: Array, obj: _Objective, tq: Array, rq: Array,
            iterations: int) -> tuple[Array, Array]:
    """Safeguarded Newton on ``f'(angle) = 0``.

    Steps are clamped to ``MAX_STEP``; a step that leaves the motion or raises ``f`` is rejected and
    the candidate's trust factor halved (restored on the next accepted step).
    """
    f, f1, f2 = _derivatives(ch, hh, ang, obj, tq, rq)
    trust = np.ones_like(ang)
    for _ in range(iterations):
        newton = -f1 / np.where(f2 > 0, f2, np.inf)
        step = np.where(f2 > 0, newton, -np.sign(f1) * MAX_STEP)
        step = np.clip(step, -MAX_STEP, MAX_STEP) * trust
        if not np.any(np.abs(step) > 1e-14):
            break
        ft, f1t, f2t = _derivatives(ch, hh, ang + step, obj, tq, rq)
        accept = ft <= f
        ang = np.where(accept, ang + step, ang)
        f = np.where(accept, ft, f)
        f1 = np.where(accept, f1t, f1)
        f2 = np.where(accept, f2t, f2)
        trust = np.where(accept, 1.0, 0.5 * trust)
    return ang, f
