"""Initial four-bars for the evolution (SPEC §4, last point): generated, or a perturbed user start.

**Generated start.** Per dyad: choose a moving pivot ``m`` in the coupler frame; its images
``q_j(m)`` under the target poses are fitted by a circle in the least-squares sense (the algebraic fit
``|w|² + D·w + E = 0``, linear in ``D, E``); the circle's centre is the ground pivot and its radius the
link length. Such a dyad passes near ``q_j(m)`` at every target, so the four-bar made of two of them
assembles near every target. The pivots are drawn by a seeded :class:`numpy.random.Generator`,
uniformly in a disc about the coupler origin of radius ``PIVOT_RADIUS`` times the task scale.

A multi-start must explore, so a start's two dyads are *drawn*, not picked as the best fits
(:func:`candidate_dyads`, :func:`generated_start`). ``CANDIDATES`` pivots are fitted at once and
refined deterministically in two ways: the geometric circle fit for the drawn pivot (the pivot kept),
and the fit with the pivot free too (damped Gauss–Newton), which runs into the few local minima of the
circle-fit error: without the first kind, nearly every candidate ends at the same best dyad and every
seed gives the same start. Admissible candidates closer than ``MIN_LINK`` times the scale (pivot and
centre) to a better one are dropped. The first dyad is drawn with probability
``∝ (e_min / e)^SHARPNESS`` (``e`` the relative fit error, ``e_min`` the best one), the second in the
same way among the candidates whose moving and ground pivots are both at least ``SEPARATION`` times
the scale away from the first's. For exact targets the exact dyads have ``e ≈ 0`` and are drawn
almost surely; for an approximate task the good dyads are drawn often, but not always.

**Exact starts** (tasks of five poses or more, :func:`exact_starts`): the exact dyads through
``EXACT_SUBSETS`` well-spread five-pose subsets (Burmester points, :func:`pipeline.burmester.burmester`;
the subsets drawn from the seed: farthest-point selections in the metric from a drawn first pose, and
one pose drawn from each fifth of the task's sequence) join the pool, ranked by their relative radial
error over all targets (at most ``EXACT_RANK_POSES`` of them, evenly strided); pairs of the
``EXACT_TOP`` best (pivots at least ``EXACT_DISTINCT`` apart, not ``SEPARATION``: an exact four-bar may
have a short link) become four-bars, ranked by their metric RMS over the same targets (closest
poses), and the best pairs (each in both dyad orders, i.e. either ground pivot driven) are starts. For
an exact task the generating four-bar is among them, near-degenerate targets (a short stretch of
motion) included.

**Perturbed start.** Every shape parameter moves by ``fraction · size · u``, ``u`` uniform in
``[−1, 1]`` and ``size`` the four-bar's largest link (lengths kept positive).
"""

from __future__ import annotations

import contextlib

import numpy as np
from numpy.typing import ArrayLike

from .burmester import burmester, most_spread, swapped
from .closest import closest_poses
from .errors import InputError
from .fourbar import FourBar
from .metric import Metric
from .se2 import Array, apply

#: Radius of the disc (about the coupler origin, coupler frame) the moving pivots are drawn from, as a
#: fraction of the task scale.
PIVOT_RADIUS = 1.5
#: Pivots fitted per generated start.
CANDIDATES = 64
#: Sampling weight of a candidate dyad ``(e_min / e)^SHARPNESS`` (``e`` its relative circle-fit
#: error): larger favours the best fits (less exploration).
SHARPNESS = 1.0
#: The sharpness of an *exploring* start (:func:`generated_start` with ``explore=True``): every
#: admissible candidate dyad equally likely. With few targets (five poses) nearly every candidate
#: fits well and the sharp draw gives nearly the same start every time (figure3-5: 32 starts, two
#: distinct optima); exploring starts find the drivable optimum there (metric RMS 0.28 against 0.35).
EXPLORE_SHARPNESS = 0.0
#: The two dyads of a start: moving pivots and ground pivots at least this fraction of the task
#: scale apart.
SEPARATION = 0.1
#: Smallest coupler length (|a − b|) and ground length, and largest radius, as fractions of the
#: task scale.
MIN_LINK = 0.05
MAX_RADIUS = 5.0
#: Damped Gauss–Newton iterations refining each dyad's geometric circle fit (moving pivot included);
#: 0 keeps the randomly chosen pivots as they are.
REFINE_ITERATIONS = 20
#: Initial (relative, Marquardt) damping of that refinement.
REFINE_DAMPING = 1e-3
#: Rounds of candidates drawn before giving up on generating a start.
MAX_ATTEMPTS = 20
#: Default relative perturbation of a user-given start.
PERTURBATION = 0.1
#: Exact starts: five-pose subsets solved, and best exact dyads paired.
EXACT_SUBSETS = 6
EXACT_TOP = 10
#: Exact dyads admitted as starts: radius and pivots within this many task scales. Looser than
#: ``MAX_RADIUS``: targets on a short stretch of motion have a spread far below the link lengths.
EXACT_MAX_RADIUS = 1e3
#: Two exact dyads are one when both pivots are within this many task scales; a pair needs both
#: pivots at least this far apart. Far below ``SEPARATION``: an exact four-bar may have a short
#: ground or coupler link (a double-crank's ground is its shortest link).
EXACT_DISTINCT = 1e-3
#: Exact dyads and pairs are ranked on at most this many targets (evenly strided), so that a task of
#: many thousand poses does not pay a closest-pose search per pair over all of them.
EXACT_RANK_POSES = 256


def fit_dyads(poses: ArrayLike, pivots: ArrayLike) -> tuple[Array, Array, Array]:
    """Least-squares circles through the images of coupler-frame ``pivots (k, 2)`` under ``poses
    (n, 3)``.

    Returns ``centres (k, 2)``, ``radii (k,)`` and the RMS radial error ``(k,)`` of each fit (NaN
    radius where the images are collinear or the fit has no real circle).
    """
    q = np.asarray(poses, dtype=float)
    m = np.asarray(pivots, dtype=float)
    w = apply(q[None, :, :], m[:, None, :])  # (k, n, 2) images
    M = np.concatenate([w, np.ones(w.shape[:2] + (1,))], axis=-1)  # D·w + E = −|w|²
    rhs = -(w**2).sum(-1)
    MtM = np.swapaxes(M, -1, -2) @ M
    Mtr = np.einsum("kni,kn->ki", M, rhs)
    with np.errstate(all="ignore"):
        try:
            coef = np.linalg.solve(MtM + 1e-300 * np.eye(3), Mtr[..., None])[..., 0]
        except np.linalg.LinAlgError:  # some pivot's images exactly collinear: its fit is NaN
            coef = np.full(Mtr.shape, np.nan)
            for k in range(len(MtM)):
                with contextlib.suppress(np.linalg.LinAlgError):
                    coef[k] = np.linalg.solve(MtM[k], Mtr[k])
        centres = -0.5 * coef[:, :2]
        r2 = (centres**2).sum(-1) - coef[:, 2]
        radii = np.sqrt(np.where(r2 > 0, r2, np.nan))
        err = _radial_rms(w, centres, radii)
    return centres, radii, err


def _radial_rms(w: Array, centres: Array, radii: Array) -> Array:
    """Per circle ``k``, the RMS over the poses of the radial error ``|w − c| − r`` of its pivot's
    images ``w (k, n, 2)`` (centres ``(k, 2)``, radii ``(k,)``)."""
    return np.sqrt(np.mean((np.linalg.norm(w - centres[:, None, :], axis=-1) - radii[:, None]) ** 2, axis=1))


def refine_dyads(poses: ArrayLike, pivots: ArrayLike, centres: ArrayLike, radii: ArrayLike,
                 iterations: int = REFINE_ITERATIONS, move_pivot: bool = True
                 ) -> tuple[Array, Array, Array, Array]:
    """Damped Gauss–Newton on the geometric circle error of each dyad, batched over ``k`` dyads.

    Minimises ``Σ_j (|q_j(m) − P| − ρ)²`` over the moving pivot ``m`` (kept as given when
    ``move_pivot`` is false), the ground pivot ``P`` and ``ρ`` (``pivots, centres (k, 2)``,
    ``radii (k,)``), from the given values. Returns the refined ``pivots, centres, radii`` and the RMS
    radial error ``(k,)``.
    """
    q = np.asarray(poses, dtype=float)
    x = np.concatenate([np.asarray(pivots, float), np.asarray(centres, float),
                        np.asarray(radii, float)[:, None]], axis=1)  # (k, 5)
    free = np.array([1.0, 1.0, 1.0, 1.0, 1.0] if move_pivot else [0.0, 0.0, 1.0, 1.0, 1.0])
    c, s_ = np.cos(q[:, 2]), np.sin(q[:, 2])
    Rm = np.stack([np.stack([c, -s_], -1), np.stack([s_, c], -1)], -2)  # (n, 2, 2)

    def residual(x: Array) -> tuple[Array, Array, Array]:
        w = np.einsum("nij,kj->kni", Rm, x[:, :2]) + q[None, :, :2]
        d = w - x[:, None, 2:4]
        dist = np.linalg.norm(d, axis=-1)
        return dist - x[:, 4:5], d, dist

    with np.errstate(all="ignore"):
        r, d, dist = residual(x)
        cost = np.sum(r**2, axis=1)
        lam = np.full(len(x), REFINE_DAMPING)
        for _ in range(iterations):
            u = d / dist[..., None]
            J = np.concatenate([np.einsum("kni,nij->knj", u, Rm), -u, -np.ones(r.shape + (1,))], axis=-1)
            J = J * free  # a kept pivot: its columns vanish, and its step is 0 (the unit diagonal below)
            JtJ = np.swapaxes(J, -1, -2) @ J + np.diag(1.0 - free)
            g = np.einsum("kni,kn->ki", J, r)
            damp = lam[:, None, None] * (np.eye(5) * np.diagonal(JtJ, axis1=1, axis2=2)[:, None, :])
            step = -np.linalg.solve(JtJ + damp + 1e-300 * np.eye(5), g[..., None])[..., 0]
            xt = x + step
            rt, dt, distt = residual(xt)
            ct = np.sum(rt**2, axis=1)
            better = np.isfinite(ct) & (ct < cost)
            x = np.where(better[:, None], xt, x)
            r, d, dist = (np.where(better[:, None], rt, r), np.where(better[:, None, None], dt, d),
                          np.where(better[:, None], distt, dist))
            cost = np.where(better, ct, cost)
            lam = np.where(better, lam * 0.3, lam * 10.0)
    return x[:, :2], x[:, 2:4], np.abs(x[:, 4]), np.sqrt(cost / max(len(q), 1))


def candidate_dyads(poses: ArrayLike, scale: float, rng: np.random.Generator,
                    count: int = CANDIDATES) -> tuple[Array, Array, Array, Array]:
    """Distinct admissible dyads for a start (module doc), best relative fit first.

    ``count`` random moving pivots, each fitted with its pivot kept and with it free. Returns
    ``pivots, centres (k, 2)``, ``radii (k,)`` and the relative fit errors ``(k,)`` (RMS radial error
    over the radius); ``k`` may be 0.
    """
    q = np.asarray(poses, dtype=float)
    r = PIVOT_RADIUS * scale * np.sqrt(rng.uniform(size=count))
    t = rng.uniform(0.0, 2.0 * np.pi, size=count)
    piv = np.stack([r * np.cos(t), r * np.sin(t)], axis=1)
    centres, radii, _ = fit_dyads(q, piv)
    ok = np.isfinite(radii)
    fits = [refine_dyads(q, piv[ok], centres[ok], radii[ok], iterations=REFINE_ITERATIONS, move_pivot=mp)
            for mp in (False, True)]
    P, C, R, E = (np.concatenate(parts) for parts in zip(*fits, strict=True))
    idx = _ranked(P, C, R, E, scale)
    keep: list[int] = []
    for i in idx:  # best first: drop a dyad close to a better one
        if not keep or np.all((np.linalg.norm(P[keep] - P[i], axis=1) >= MIN_LINK * scale)
                              | (np.linalg.norm(C[keep] - C[i], axis=1) >= MIN_LINK * scale)):
            keep.append(int(i))
    k = np.array(keep, dtype=int)
    return P[k], C[k], R[k], E[k] / R[k]


def _draw(rel: Array, rng: np.random.Generator, sharpness: float = SHARPNESS) -> int:
    """An index drawn with probability ``∝ (min rel / rel)^sharpness`` (``rel (k,)``, k ≥ 1)."""
    w = (np.maximum(np.min(rel), np.finfo(float).tiny) / np.maximum(rel, np.finfo(float).tiny)) ** sharpness
    return int(rng.choice(len(rel), p=w / np.sum(w)))


def generated_start(poses: ArrayLike, scale: float, rng: np.random.Generator, explore: bool = False
                    ) -> FourBar:
    """A random four-bar that assembles near every target (module doc); ``poses (n, 3)``, ``scale``
    the task's length scale. Two dyads drawn among :func:`candidate_dyads`, good fits more often
    (every candidate equally often with ``explore``, :data:`EXPLORE_SHARPNESS`)."""
    q = np.asarray(poses, dtype=float)
    sharpness = EXPLORE_SHARPNESS if explore else SHARPNESS
    for _ in range(MAX_ATTEMPTS):
        P, C, R, rel = candidate_dyads(q, scale, rng)
        if len(P) < 2:
            continue
        i = _draw(rel, rng, sharpness)
        apart = np.nonzero((np.linalg.norm(P - P[i], axis=1) >= SEPARATION * scale)
                           & (np.linalg.norm(C - C[i], axis=1) >= SEPARATION * scale))[0]
        if len(apart) == 0:
            continue
        j = apart[_draw(rel[apart], rng, sharpness)]
        return FourBar(ground=np.array([C[i], C[j]]), coupler=np.array([P[i], P[j]]), crank=R[i],
                       follower=R[j])
    # pathological targets (all images collinear): a plain square-ish four-bar about the targets
    c = q[:, :2].mean(axis=0)
    return FourBar(ground=np.array([c - [scale, 0.0], c + [scale, 0.0]]),
                   coupler=np.array([[-0.5 * scale, 0.0], [0.5 * scale, 0.0]]), crank=scale, follower=scale)


def perturbed_start(fourbar: FourBar, rng: np.random.Generator, fraction: float = PERTURBATION
                    ) -> FourBar:
    """``fourbar`` with every shape parameter moved by up to ``fraction`` of its size (module doc)."""
    s = fourbar.params + fraction * fourbar.size * rng.uniform(-1.0, 1.0, size=10)
    s[[4, 9]] = np.abs(s[[4, 9]])
    return FourBar.from_params(s)


def _ranked(piv: Array, centres: Array, radii: Array, err: Array, scale: float,
            max_radius: float = MAX_RADIUS) -> Array:
    """Indices of the admissible dyads (finite, radius and pivot within ``max_radius`` task scales,
    radius above ``MIN_LINK``), best relative fit first; ``piv, centres (k, 2)``, ``radii, err (k,)``."""
    ok = (np.isfinite(radii) & np.isfinite(err) & (radii > MIN_LINK * scale) & (radii < max_radius * scale)
          & (np.linalg.norm(piv, axis=1) < max_radius * scale))
    idx = np.nonzero(ok)[0]
    return idx[np.argsort(err[idx] / radii[idx], kind="stable")]


def _subsets(poses: Array, metric: Metric, rng: np.random.Generator) -> list[list[int]]:
    """``EXACT_SUBSETS`` distinct well-spread five-pose subsets of ``poses (n, 3)`` (module doc)."""
    n = len(poses)
    out: list[list[int]] = [most_spread(poses, metric)]
    for k in range(1, EXACT_SUBSETS):
        if k % 2:
            cut = np.linspace(0, n, 6).astype(int)
            idx = sorted(int(rng.integers(cut[i], max(cut[i + 1], cut[i] + 1))) for i in range(5))
        else:
            idx = most_spread(poses, metric, first=int(rng.integers(n)))
        if len(set(idx)) == 5 and idx not in out:
            out.append(idx)
    return out


def exact_starts(poses: ArrayLike, metric: Metric, scale: float, rng: np.random.Generator, count: int
                 ) -> list[FourBar]:
    """Up to ``count`` four-bars from exact dyads through five-pose subsets of ``poses (n, 3)``, best
    first (module doc); empty for fewer than five poses."""
    q = np.asarray(poses, dtype=float)
    if len(q) < 5 or count < 1:
        return []
    P, C, R = [], [], []
    for idx in _subsets(q, metric, rng):
        try:
            res = burmester(q[idx])
        except InputError:  # (nearly) coincident poses in this subset
            continue
        for d in res.dyads:
            P.append(d.circle_point)
            C.append(d.centre_point)
            R.append(d.radius)
    if len(P) < 2:
        return []
    piv, cen, rad = np.array(P), np.array(C), np.array(R)
    q = q[np.unique(np.linspace(0, len(q) - 1, min(len(q), EXACT_RANK_POSES)).round().astype(int))]
    err = _radial_rms(apply(q[None, :, :], piv[:, None, :]), cen, rad)
    best: list[int] = []
    for i in _ranked(piv, cen, rad, err, scale, EXACT_MAX_RADIUS):
        if all(np.linalg.norm(piv[i] - piv[j]) > EXACT_DISTINCT * scale or np.linalg.norm(cen[i] - cen[j])
               > EXACT_DISTINCT * scale for j in best):
            best.append(int(i))
        if len(best) == EXACT_TOP:
            break
    pairs = []
    for a, i in enumerate(best):
        for j in best[a + 1:]:
            if (np.linalg.norm(piv[i] - piv[j]) < EXACT_DISTINCT * scale
                    or np.linalg.norm(cen[i] - cen[j]) < EXACT_DISTINCT * scale):
                continue
            fb = FourBar(ground=np.array([cen[i], cen[j]]), coupler=np.array([piv[i], piv[j]]),
                         crank=rad[i], follower=rad[j])
            dist = closest_poses(fb, q, metric).distance
            pairs.append((float(np.sqrt(np.mean(dist**2))) if np.all(np.isfinite(dist)) else np.inf, fb))
    pairs.sort(key=lambda p: p[0])
    out: list[FourBar] = []
    for _, fb in pairs:
        out += [fb, swapped(fb)]
    return out[:count]
