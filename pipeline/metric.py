"""The object-oriented metric on affine displacements (SPEC §2, seed paper §2).

Feature points ``m_1 … m_K`` of the end-effector (coupler frame) with weights ``w_k ≥ 0`` give

    dist²(X, Y) = Σ_k w_k ‖X(m_k) − Y(m_k)‖² = tr(D G Dᵀ),   D = X − Y,
    G = Σ_k w_k [m_k; 1][m_k; 1]ᵀ   (3×3, positive definite unless the points are collinear).

With ``G = L Lᵀ`` (Cholesky), ``X ↦ X L`` is an isometry of GA⁺(2) onto Euclidean R⁶. G depends only on
the total mass, the barycenter and the inertia of the points, and four points of equal mass reproduce it
(:meth:`Metric.four_points`). The metric is left-invariant: a rigid motion of the world frame changes
no distance.

For two poses in SE(2) only the total mass ``M``, the barycenter ``c`` and the polar moment ``J`` about
it matter: ``dist² = M ‖Δ(barycenter in the world)‖² + 2 J (1 − cos Δθ)``. :meth:`Metric.embed` maps
poses to the four coordinates ``(√M c_x, √M c_y, √J cos θ, √J sin θ)`` where that is a plain Euclidean
distance; the closest-pose search works there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike

from .errors import InputError
from .se2 import Array, apply, to_affine

#: Feature points whose weighted scatter about their barycenter has a smallest eigenvalue below this
#: fraction of its largest are rejected as collinear (a test of their shape alone: the same for every
#: scale and placement).
COLLINEAR_TOL = 1e-10
#: Feature points so far from the coupler origin, for their spread, that ``G`` (lengths measured in
#: that spread) has a smallest eigenvalue below this fraction of its largest are rejected (about 3000
#: spreads away): its Cholesky factor would carry few digits of the points' rotation.
CONDITION_TOL = 1e-14

#: Largest feature weight (a weight's square root scales distances: 1e308 overflows their squares).
MAX_WEIGHT = 1e9
#: The largest weight must be at least this: only the weights' ratios shape the metric, and weights
#: near the floating-point floor (5e-324) lose their digits in the moments, which then read as a
#: shape whose rotation cannot be measured.
MIN_WEIGHT = 1e-100

#: The default feature points form a square centred at the coupler origin whose side is this
#: fraction of the spread of the target positions.
DEFAULT_SQUARE_FRACTION = 0.25


def _check_shape(m: Array, w: Array, G: Array) -> None:
    """Raise :class:`InputError` unless the points ``m`` with weights ``w`` span the plane. ``G`` is
    singular exactly when their weighted scatter ``S`` about the barycenter is (``S`` is the Schur
    complement of the total weight in ``G``); ``S`` is tested, not ``G``, whose eigenvalues mix
    lengths² with the weight and so would refuse a set of small points (say 1e-5 wide) that a set of
    the same shape 1 wide passes. ``G`` is then tested in units of the points' spread (its
    conditioning: the barycenter's distance from the coupler origin against the spread)."""
    total = float(np.sum(w))
    collinear = "are collinear (or carry no weight); give at least 3 points not on one line"
    if not total > 0:
        raise InputError("feature_points", collinear)
    c = (w @ m) / total  # the barycenter
    d = m - c
    with np.errstate(over="ignore", invalid="ignore"):
        S = (d * w[:, None]).T @ d
    if not (np.all(np.isfinite(S)) and np.all(np.isfinite(G))):
        raise InputError("feature_points", "are too far apart for their weights (the squares overflow)")
    ev = np.linalg.eigvalsh(S)
    if not ev[-1] > 0 or ev[0] <= COLLINEAR_TOL * ev[-1]:
        raise InputError("feature_points", collinear)
    # the spread of the points themselves (those with weight), unweighted: one heavy point must not
    # shrink it (weights 1, 1, 1e8 on a unit triangle are a well-posed metric)
    held = m[w > 0]
    e = held - held.mean(axis=0)
    spread = math.sqrt(float(np.max(np.linalg.eigvalsh(e.T @ e))) / len(held))
    unit = np.array([1.0, 1.0, spread])  # G in lengths of the spread, times the spread
    evG = np.linalg.eigvalsh(G * unit[:, None] * unit[None, :])
    if not evG[0] > CONDITION_TOL * evG[-1]:
        far = float(np.linalg.norm(c))
        heavy = w[w > 0]
        if far < spread and heavy.max() > heavy.min():  # near the origin: the weights' doing
            raise InputError("feature_weights", f"are too uneven for these points (largest over smallest "
                             f"{heavy.max() / heavy.min():.3g}): the metric cannot measure the rotation; "
                             "give weights nearer each other")
        raise InputError("feature_points", f"lie {far:.3g} from the coupler origin, {far / spread:.3g} "
                         f"times their spread {spread:.3g}: too far for their rotation to be measured; "
                         "give points nearer the coupler frame's origin")


@dataclass(frozen=True, eq=False)
class Metric:
    """A feature-point metric: its Gram matrix ``G`` (3×3) and the points that defined it."""

    G: Array
    points: Array
    weights: Array

    @staticmethod
    def from_points(points: ArrayLike, weights: ArrayLike | None = None) -> Metric:
        """The metric of feature points ``(K, 2)`` (coupler frame) with optional weights ``(K,)``.

        Raises :class:`InputError` for an empty, non-finite or collinear set, or negative weights.
        """
        try:
            m = np.asarray(points, dtype=float)
        except OverflowError:  # an integer beyond any float
            raise InputError("feature_points", "must be finite numbers (no NaN or infinity)") from None
        except (TypeError, ValueError):
            raise InputError("feature_points", "must be a list of [x, y] pairs of numbers") from None
        if m.ndim != 2 or m.shape[1] != 2:
            raise InputError("feature_points", "must be a list of [x, y] pairs")
        if len(m) == 0:
            raise InputError("feature_points", "is empty; give at least 3 non-collinear points")
        if not np.all(np.isfinite(m)):
            raise InputError("feature_points", "must be finite numbers (no NaN or infinity)")
        if weights is None:
            w = np.ones(len(m))
        else:
            if not isinstance(weights, (list, tuple, np.ndarray)) or any(
                    isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.number))
                    for v in weights):
                raise InputError("feature_weights", "must be a list of numbers, one per feature point")
            try:
                w = np.asarray(weights, dtype=float).reshape(-1)
            except OverflowError:  # an integer beyond any float
                raise InputError("feature_weights", "must be finite and ≥ 0") from None
            except (TypeError, ValueError):
                raise InputError("feature_weights", "must be a list of numbers") from None
            if w.shape != (len(m),):
                raise InputError("feature_weights", f"needs one weight per feature point ({len(m)})")
            if not np.all(np.isfinite(w)) or np.any(w < 0) or np.any(w > MAX_WEIGHT):
                raise InputError("feature_weights", f"must be finite, ≥ 0 and at most {MAX_WEIGHT:g}")
            if len(w) and not np.max(w) >= MIN_WEIGHT:
                raise InputError("feature_weights", f"are all below {MIN_WEIGHT:g}; only their ratios "
                                 "matter: give weights of a usual size (1 for an even weighting)")
        h = np.concatenate([m, np.ones((len(m), 1))], axis=1)
        with np.errstate(over="ignore", invalid="ignore"):  # (overflow is refused by the check)
            G = (h * w[:, None]).T @ h
        _check_shape(m, w, G)
        return Metric(G=G, points=m, weights=w)

    @staticmethod
    def default_for(poses: ArrayLike) -> Metric:
        """The documented default when a task gives no feature points.

        A square centred at the coupler origin, side ``DEFAULT_SQUARE_FRACTION`` times the spread of
        the target positions (the larger side of their bounding box; 1 if they all coincide).
        """
        p = np.asarray(poses, dtype=float)
        spread = float(np.max(np.ptp(p[:, :2], axis=0))) if len(p) else 0.0
        half = 0.5 * DEFAULT_SQUARE_FRACTION * (spread if spread > 0 else 1.0)
        square = half * np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
        try:
            return Metric.from_points(square)
        except InputError:  # a square whose moments underflow: the poses are what is wrong
            raise InputError("poses", f"spread only {spread:.3g}: too little for a metric; give the "
                             "positions in a smaller length unit (or feature_points)") from None

    # --- derived quantities (never stored twice) -------------------------------------------------
    @cached_property
    def L(self) -> Array:
        """Lower Cholesky factor, ``G = L Lᵀ``; ``X ↦ X L`` is an isometry onto R⁶ (made once, as
        every closest pose's coordinates use it; not to be written to)."""
        return np.linalg.cholesky(self.G)

    @property
    def mass(self) -> float:
        """Total weight ``M = Σ w_k``."""
        return float(self.G[2, 2])

    @property
    def barycenter(self) -> Array:
        """Barycenter of the feature points in the coupler frame, ``(2,)``."""
        return self.G[:2, 2] / self.G[2, 2]

    @property
    def polar_moment(self) -> float:
        """Polar moment ``J = Σ w_k ‖m_k − c‖²`` about the barycenter."""
        c = self.barycenter
        return float(np.trace(self.G[:2, :2]) - self.mass * c @ c)

    @property
    def scale(self) -> float:
        """A length: the radius of gyration of the feature points about their barycenter."""
        return float(np.sqrt(self.polar_moment / self.mass))

    def four_points(self) -> Array:
        """Four points of equal mass ``M/4`` with the same Gram matrix, ``(4, 2)``."""
        c = self.barycenter
        cov = self.G[:2, :2] / self.mass - np.outer(c, c)
        lam, V = np.linalg.eigh(cov)
        r = np.sqrt(2.0 * np.clip(lam, 0.0, None))
        d = (V * r).T
        return np.array([c + d[0], c - d[0], c + d[1], c - d[1]])

    # --- distances -------------------------------------------------------------------------------
    def coords(self, X: ArrayLike) -> Array:
        """Affine displacements ``(..., 2, 3)`` → Euclidean coordinates ``(..., 6)`` (``vec(X L)``)."""
        X = np.asarray(X, dtype=float)
        return (X @ self.L).reshape(*X.shape[:-2], 6)

    def distance_affine(self, X: ArrayLike, Y: ArrayLike) -> Array:
        """``dist(X, Y)`` for affine displacements ``(..., 2, 3)`` (broadcast): ``√tr(D G Dᵀ)``."""
        D = np.asarray(X, dtype=float) - np.asarray(Y, dtype=float)
        return np.sqrt(np.maximum(np.einsum("...ij,jk,...ik->...", D, self.G, D), 0.0))

    def distance(self, p: ArrayLike, q: ArrayLike) -> Array:
        """``dist`` between poses ``(..., 3)`` (broadcast)."""
        return self.distance_affine(to_affine(p), to_affine(q))

    def distance_by_points(self, p: ArrayLike, q: ArrayLike) -> Array:
        """The defining sum ``√Σ w_k ‖p(m_k) − q(m_k)‖²`` (a slow reference for tests)."""
        p, q = np.asarray(p, dtype=float), np.asarray(q, dtype=float)
        d = apply(p[..., None, :], self.points) - apply(q[..., None, :], self.points)
        return np.sqrt(np.einsum("...k,...k->...", (d**2).sum(-1), self.weights))

    def embed(self, poses: ArrayLike) -> Array:
        """Poses ``(..., 3)`` → ``(..., 4)`` where the metric is Euclidean on SE(2) (module doc)."""
        p = np.asarray(poses, dtype=float)
        c = apply(p, self.barycenter)
        sm, sj = np.sqrt(self.mass), np.sqrt(self.polar_moment)
        return np.concatenate(
            [sm * c, sj * np.cos(p[..., 2:3]), sj * np.sin(p[..., 2:3])], axis=-1
        )
