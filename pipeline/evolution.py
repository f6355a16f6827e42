"""The Gauss–Newton flow of the seed paper for one start (SPEC §4, seed paper §3–4, eq. (1)–(3)).

The shape ``s = (a1, b1, ξ1, η1, ρ1, a2, b2, ξ2, η2, ρ2)`` evolves so that the closest poses ``p_j`` of
the motion move towards the targets ``q_j``. Everything is measured in the metric's Euclidean
coordinates of GA⁺(2) ≅ R⁶, ``Y = X L`` (``X`` the 2×3 affine matrix, ``G = L Lᵀ``).

The motion is the zero set of five constraints on ``X``:

* ``F1 = a11 − a22``, ``F2 = a12 + a21``, ``F3 = a11² + a21² − 1`` (SE(2) inside GA⁺(2));
* ``F4 = |X m1 − P1|² − ρ1²``, ``F5 = |X m2 − P2|² − ρ2²`` with ``m_i = [a_i, b_i, 1]`` and ``P_i`` the
  ground pivots (the circle constraints).

At ``p_j`` the gradients of ``F1 … F5`` (with respect to ``Y``) span the five-dimensional normal space:
``N_j (6×5)``. Differentiating ``F(p_j(t), s(t)) ≡ 0`` gives ``N_jᵀ ṗ_j = −F_s,j ṡ`` (eq. (1)), with
``F_s,j = ∂F/∂s (5×10)`` (its SE(2) rows are zero). With ``N_j = Q_j R_j`` (reduced QR, ``Q_j`` an
orthonormal basis ``b_jk`` of the normal space) the conditions ``⟨ṗ_j, b_jk⟩ = ⟨q_j − p_j, b_jk⟩``
(eq. (2), (3)) are the rows

    A_j ṡ ≈ b_j,   A_j = −R_j⁻ᵀ F_s,j = Q_jᵀ J_j,   b_j = Q_jᵀ (q_j − p_j),

(``J_j = ∂p_j/∂s`` at a fixed curve parameter). Minimising ``Σ_j ‖A_j ṡ − b_j‖²`` is minimising
``Σ_j ‖P_N,j (q_j − p_j) − P_N,j J_j ṡ‖²``: independent of the basis, and an explicit Euler step of
length 1 is a Gauss–Newton step for ``Σ_j dist²(q_j, motion)``. Penalty rows from
:func:`pipeline.penalties.penalty_rows` (seed paper eq. (5)) are stacked under the pose rows.

**Step-size control** (seed paper §4). The expected displacement of closest pose ``j`` is
``δ_j = ‖P_N,j J_j ṡ‖ = ‖A_j ṡ‖``; the step is ``h = H · min_j δ_j⁻¹``, so no closest pose is expected to
move further than ``H``. Choices made here where the paper is silent:

* ``h`` is capped at 1 (the Gauss–Newton step; a longer step would overshoot the linearisation);
* ``H`` is decreased to ``max_j δ_j`` once ``max_j δ_j < H`` (so a good configuration is not pushed away
  by an old, larger allowance);
* safeguard: a step whose four-bar does not assemble, has a non-positive length, or raises the merit
  ``Σ_j dist²(q_j, p_j) + Σ (penalty right-hand sides)²`` is rejected and ``H`` halved (the closest
  poses are recomputed for the trial, so every step costs one closest-pose call); after a rejection
  the next direction is damped (Levenberg–Marquardt, see ``MIN_DAMPING``), since an ill-conditioned
  Gauss–Newton direction can fail at any length; ``H`` is doubled again after a short step that
  delivered the decrease the linearisation predicted (``GROW_RATIO``).

**Stopping** (a :class:`Status`, never an exception for numerical trouble):

* ``converged`` — the metric RMS is below ``tolerance`` (an exact fit), or the full Gauss–Newton
  step would move no closest pose further than ``STEP_TOL`` (it is still taken), or full steps no
  longer lower the merit (``DECREASE_TOL``, or less than ``STALL_DECREASE`` over ``STALL_WINDOW``
  iterations), or — with active penalty rows — rejections have shrunk ``H`` below ``STEP_TOL``: the
  rows of eq. (5) are not the gradient of any merit in the activator's transition zone, so at the
  balance of targets and penalties the flow still asks for a step that the merit refuses;
* ``stalled`` — the merit stopped falling while steps were still short or damped, or ``H`` fell
  below ``MIN_H`` without an acceptable step;
* ``diverged`` — the start does not assemble or has a non-positive or non-finite length, the rows or
  the step are not finite, or even the shortest steps break the four-bar (not assembling, a
  non-positive length, or larger than ``MAX_SIZE_FACTOR`` times the task);
* ``iteration_limit`` — ``max_iterations`` iterations (closest-pose computations) were spent.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import ArrayLike

from .closest import ClosestPoses, closest_poses
from .drivable import END_KINDS, ArcPoses, arc_closest
from .fourbar import FourBar, dyad_solve
from .kernels import kernel
from .metric import Metric
from .penalties import PenaltyRows, PenaltySettings, penalty_rows
from .se2 import Array, to_affine

#: Default iteration limit (one closest-pose computation per iteration).
MAX_ITERATIONS = 100
#: Converged when the metric RMS falls below this fraction of the distance scale (an exact fit).
RESIDUAL_TOL = 1e-13
#: Converged when the full Gauss–Newton step is expected to move no closest pose further than this
#: fraction of the distance scale (a stationary point of the least-squares problem). That last step
#: is still tried (and kept if it lowers the residual): for an exact fit it squares the residual.
STEP_TOL = 1e-8
#: Converged when an accepted full step lowers the RMS by less than this relative amount.
DECREASE_TOL = 1e-10
#: Initial allowance ``H`` as a fraction of the distance scale.
INITIAL_H = 0.1
#: After an accepted short step (h < 1) whose actual decrease is at least this fraction of the decrease
#: the linearisation predicted, and which did not follow a rejection, ``H`` is doubled (the allowance
#: recovers after a rejection).
GROW_RATIO = 0.75
#: Safeguard against a bad Gauss–Newton direction (ill-conditioned rows): after a rejected step, or an
#: accepted one that gave less than ``POOR_RATIO`` of the predicted decrease, the next one is damped
#: à la Levenberg–Marquardt, ``μ`` times the diagonal of ``AᵀA`` (Marquardt's
#: scaling, so parameter units do not matter), ``μ`` starting at ``MIN_DAMPING`` and multiplied by
#: ``DAMPING_FACTOR`` each time, divided by it after a step that delivered ``GROW_RATIO`` of the
#: prediction, and dropped below ``MIN_DAMPING``.
MIN_DAMPING = 1e-4
POOR_RATIO = 0.25
DAMPING_FACTOR = 10.0
#: Stalled when the merit fell by less than ``STALL_DECREASE`` (relative) over ``STALL_WINDOW``
#: iterations: a crawl towards a folding four-bar or along a kink of the closest-pose distance.
STALL_WINDOW = 10
STALL_DECREASE = 1e-3
#: ``H`` is multiplied by this after a second rejection in a row (the first halves it).
SHRINK = 0.1
#: ``H`` is halved after a rejected step; below this fraction of the distance scale the run has stalled.
MIN_H = 1e-12
#: A four-bar larger than this multiple of the task scale has diverged (it runs off to a line).
MAX_SIZE_FACTOR = 1e3
#: Residual evaluations of the trust-region polish on a drivable arc (:func:`polish`), and the residual
#: (in distance scales, per coordinate) that stands for a shape without a drivable arc there.
POLISH_EVALUATIONS = 200
POLISH_PENALTY = 10.0
#: Its relative tolerances (cost, step, gradient): tight, so that an exact fit is polished to
#: rounding (scipy's default 1e-8 stops exact tasks at about 1e-5 of the size).
POLISH_TOL = 1e-15
#: Relative finite-difference step of the derivative check (central differences).
FD_STEP = 1e-6


class Status(StrEnum):
    """How an evolution ended."""

    CONVERGED = "converged"
    ITERATION_LIMIT = "iteration_limit"
    STALLED = "stalled"
    DIVERGED = "diverged"


@dataclass(frozen=True)
class IterationRecord:
    """One iteration: the metric RMS at its start, the step ``h`` taken (0 if rejected), the allowance
    ``H`` used, ``max_delta = max_j δ_j`` of the full Gauss–Newton step, whether the step was accepted,
    and the names of the active penalty rows."""

    iteration: int
    residual: float
    step: float
    H: float
    max_delta: float
    accepted: bool
    penalties: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class EvolutionResult:
    """The end of one evolution: the four-bar, its closest poses, the status, the per-iteration
    history, the final metric RMS ``residual``, a ``message`` saying why it stopped, and (when asked
    for) ``derivative_error``, the largest relative difference between the analytic rows and finite
    differences (at the start and at the end)."""

    fourbar: FourBar
    closest: ClosestPoses
    status: Status
    history: tuple[IterationRecord, ...]
    residual: float
    message: str = ""
    derivative_error: float | None = None

    @property
    def iterations(self) -> int:
        return len(self.history)

    @property
    def residuals(self) -> Array:
        """The metric RMS at every iterate, ``(iterations + 1,)`` (rejected trials repeat a value)."""
        return np.array([r.residual for r in self.history] + [self.residual])


# --- the rows of eq. (3) -------------------------------------------------------------------------
def normal_rows(fourbar: FourBar, closest_pose: ArrayLike, targets: ArrayLike, metric: Metric
                ) -> tuple[Array, Array, Array]:
    """The least-squares rows of eq. (3) for every target (module doc).

    ``closest_pose, targets : (n, 3)``. Returns ``A (n, 5, 10)``, ``b (n, 5)`` and the orthonormal
    normal bases ``Q (n, 6, 5)`` in the metric's Euclidean coordinates.
    """
    L = metric.L
    return _rows(fourbar, to_affine(closest_pose), metric.coords(to_affine(targets)), L,
                 np.linalg.inv(L).T)


def _rows(fourbar: FourBar, X: Array, Yq: Array, L: Array, Linv_T: Array) -> tuple[Array, Array, Array]:
    """:func:`normal_rows` with the closest poses as affine matrices ``X (n, 2, 3)``, the targets'
    coordinates ``Yq (n, 6)`` and the metric's factors precomputed. Compiled: :func:`_rows_kernel`
    (per target: the gradients, ``N_j``, its Householder QR with LAPACK's signs, ``R_jᵀ`` solved by
    substitution)."""
    n = len(X)
    A, b, Q = np.empty((n, 5, 10)), np.empty((n, 5)), np.empty((n, 6, 5))
    _rows_kernel(fourbar.params, np.ascontiguousarray(X, dtype=float), np.ascontiguousarray(Yq, dtype=float),
                 np.ascontiguousarray(L, dtype=float), np.ascontiguousarray(Linv_T, dtype=float), A, b, Q)
    return A, b, Q


@kernel
def end_gradient(s: Array, X: Array, code: int, cos_mu: float, gX: Array, gs: Array) -> None:
    """The sixth constraint that fixes a configuration at an end of a drivable arc, at one affine pose
    ``X (2, 3)`` of the four-bar of shape parameters ``s (10,)`` (driven at A0): its gradient with
    respect to ``X`` (into ``gX (2, 3)``) and to ``s`` (into ``gs (10,)``). ``code`` is the index of
    the end's kind in :data:`END_KINDS`, ``cos_mu = cos μ_min``.

    ``"min"``/``"max"``: ``F6 = |A − B0|² − (h² + ρ2² ∓ 2 h ρ2 cos μ_min)`` (μ = μ_min or
    π − μ_min); ``"dead"``: ``F6 = (B0 − A) × (B − A)`` (A, B0 and B collinear: a crank dead point,
    where the first form is stationary along the motion). ``A = X m1``, ``B = X m2`` with
    ``m_i = [a_i, b_i, 1]``."""
    for r in range(2):  # (loops: slice assignments are slow to compile)
        for c in range(3):
            gX[r, c] = 0.0
    for c in range(10):
        gs[c] = 0.0
    m1 = (s[0], s[1], 1.0)
    m2 = (s[5], s[6], 1.0)
    ax = X[0, 0] * s[0] + X[0, 1] * s[1] + X[0, 2]
    ay = X[1, 0] * s[0] + X[1, 1] * s[1] + X[1, 2]
    if code == 3:  # dead point: (B0 − A) × (B − A)
        bx = X[0, 0] * s[5] + X[0, 1] * s[6] + X[0, 2]
        by = X[1, 0] * s[5] + X[1, 1] * s[6] + X[1, 2]
        u0, u1 = s[7] - ax, s[8] - ay
        w0, w1 = bx - ax, by - ay
        gA = (u1 - w1, -(u0 - w0))  # ∂/∂A, with ∂(v × b)/∂v = (b_y, −b_x)
        gB = (-u1, u0)
        for r in range(2):
            for c in range(3):
                gX[r, c] = gA[r] * m1[c] + gB[r] * m2[c]
        for col in range(2):
            gs[col] = gA[0] * X[0, col] + gA[1] * X[1, col]
            gs[5 + col] = gB[0] * X[0, col] + gB[1] * X[1, col]
        gs[7], gs[8] = w1, -w0
        return
    sign = -1.0 if code == 1 else 1.0
    e = (ax - s[7], ay - s[8])
    for r in range(2):
        for c in range(3):
            gX[r, c] = 2.0 * e[r] * m1[c]
    for col in range(2):
        gs[col] = 2.0 * (e[0] * X[0, col] + e[1] * X[1, col])
    gs[7], gs[8] = -2.0 * e[0], -2.0 * e[1]
    dx, dy = s[0] - s[5], s[1] - s[6]
    h, r2 = math.hypot(dx, dy), s[9]
    de_dh = 2.0 * h + sign * 2.0 * r2 * cos_mu
    de_dr2 = 2.0 * r2 + sign * 2.0 * h * cos_mu
    gs[0] -= de_dh * dx / h  # ∂h/∂(a1, b1) = −∂h/∂(a2, b2)
    gs[1] -= de_dh * dy / h
    gs[5] += de_dh * dx / h
    gs[6] += de_dh * dy / h
    gs[9] -= de_dr2


def end_rows(fourbar: FourBar, X: Array, kinds: list[str], Yq: Array, L: Array, Linv_T: Array,
             mu_min: float) -> tuple[Array, Array, bool]:
    """Rows for targets matched at an end of their drivable arc (:mod:`pipeline.drivable`).

    There the closest pose cannot slide along the motion: it is the configuration fixed by the five
    constraints and the sixth equation that bounds the arc (:func:`end_gradient`,
    ``kinds`` per target). Differentiating all six, ``N6 ṗ = −F_s ṡ`` with ``N6 (6×6)`` their gradients
    in the metric's coordinates, so ``J = −N6⁻¹ F_s`` is the whole motion of the pose and the rows are
    ``J ṡ ≈ q − p`` in all six coordinates. ``X (m, 2, 3)`` closest poses, ``Yq (m, 6)`` targets.
    Returns ``A (m, 6, 10)``, ``b (m, 6)`` (not finite where ``N6`` is singular) and whether every
    number of them is finite (found by the kernel as it writes them: the evolution's inner loop need
    not look again). Compiled: :func:`_end_rows_kernel`.
    """
    m = len(X)
    A, b = np.empty((m, 6, 10)), np.empty((m, 6))
    codes = np.array([END_KINDS.index(k) for k in kinds], dtype=np.int64)
    c = np.ascontiguousarray
    finite = _end_rows_kernel(fourbar.params, c(X, dtype=float), codes, c(Yq, dtype=float).reshape(m, 6),
                              c(L, dtype=float), c(Linv_T, dtype=float), math.cos(mu_min), A, b)
    return A, b, bool(finite)


@kernel
def _end_rows_kernel(s: Array, X: Array, codes: Array, Yq: Array, L: Array, Linv_T: Array, cos_mu: float,
                     A: Array, b: Array) -> bool:
    """:func:`end_rows`: fills ``A (m, 6, 10)`` and ``b (m, 6)``, and returns whether all of them is
    finite; ``N6 A_j = −F_s`` is solved by Gaussian elimination with partial pivoting."""
    finite = True
    dX, Fs = np.empty((5, 2, 3)), np.empty((5, 10))
    gX, gs = np.empty((2, 3)), np.empty(10)
    N, F = np.empty((6, 6)), np.empty((6, 10))
    for j in range(X.shape[0]):
        _gradients_kernel(s, X[j], dX, Fs)
        end_gradient(s, X[j], codes[j], cos_mu, gX, gs)
        for i in range(6):  # N[i] = vec(∂F_i/∂X L⁻ᵀ): the gradient in Y = X L
            for r in range(2):
                for c in range(3):
                    acc = 0.0
                    for k in range(3):
                        acc += (dX[i, r, k] if i < 5 else gX[r, k]) * Linv_T[k, c]
                    N[i, 3 * r + c] = acc
            for c in range(10):
                F[i, c] = -(Fs[i, c] if i < 5 else gs[c])
        _equilibrate(N, F)
        for k in range(6):
            p = k
            for r in range(k + 1, 6):
                if abs(N[r, k]) > abs(N[p, k]):
                    p = r
            if p != k:
                for c in range(6):
                    N[k, c], N[p, c] = N[p, c], N[k, c]
                for c in range(10):
                    F[k, c], F[p, c] = F[p, c], F[k, c]
            for r in range(k + 1, 6):
                f = N[r, k] / N[k, k]
                for c in range(k, 6):
                    N[r, c] -= f * N[k, c]
                for c in range(10):
                    F[r, c] -= f * F[k, c]
        for k in range(5, -1, -1):
            for c in range(10):
                acc = F[k, c]
                for i in range(k + 1, 6):
                    acc -= N[k, i] * A[j, i, c]
                A[j, k, c] = acc / N[k, k]
                finite = finite and math.isfinite(A[j, k, c])
        for r in range(2):
            for c in range(3):
                b[j, 3 * r + c] = Yq[j, 3 * r + c] - (X[j, r, 0] * L[0, c] + X[j, r, 1] * L[1, c]
                                                      + X[j, r, 2] * L[2, c])
                finite = finite and math.isfinite(b[j, 3 * r + c])
    return finite


#: Rows of ``N6`` whose largest entries differ by more than this factor are scaled before the
#: elimination (:func:`_equilibrate`).
ROW_SCALE_RATIO = 2.0**36


@kernel
def _equilibrate(N: Array, F: Array) -> None:
    """Scale each equation of ``N x = F`` (a row of both) by a power of two to a largest entry of
    ``N`` in [1/2, 1) when the rows' largest entries differ by more than :data:`ROW_SCALE_RATIO`. The
    rows of the pin constraints grow as the linkage's length² and the rotation rows do not: for a
    linkage 1e6 long the first swamp the second in the elimination (zero pivots, non-finite rows).
    Scaling by powers of two is exact; systems that are not so badly scaled are left as they are, so
    that their elimination and its rounding are unchanged."""
    big = np.zeros(N.shape[0])  # each row's largest entry
    for i in range(N.shape[0]):
        for c in range(N.shape[1]):
            big[i] = max(big[i], abs(N[i, c]))
    lo, hi = big.min(), big.max()
    if not (lo > 0.0 and hi < math.inf and hi > ROW_SCALE_RATIO * lo):
        return
    for i in range(N.shape[0]):
        f = math.ldexp(1.0, -math.frexp(big[i])[1])
        for c in range(N.shape[1]):
            N[i, c] *= f
        for c in range(F.shape[1]):
            F[i, c] *= f


@kernel
def _gradients_kernel(s: Array, X: Array, dX: Array, Fs: Array) -> None:
    """Gradients of ``F1 … F5`` at one affine displacement ``X (2, 3)``: fills ``dX (5, 2, 3)``
    and ``Fs (5, 10)``."""
    for i in range(5):  # (loops: slice assignments are slow to compile)
        for c in range(10):
            Fs[i, c] = 0.0
        for r in range(2):
            for c in range(3):
                dX[i, r, c] = 0.0
    dX[0, 0, 0], dX[0, 1, 1] = 1.0, -1.0
    dX[1, 0, 1], dX[1, 1, 0] = 1.0, 1.0
    dX[2, 0, 0], dX[2, 1, 0] = 2.0 * X[0, 0], 2.0 * X[1, 0]
    for i in range(2):
        o = 5 * i
        m0, m1 = s[o], s[o + 1]
        e0 = X[0, 0] * m0 + X[0, 1] * m1 + X[0, 2] - s[o + 2]  # pin minus ground pivot
        e1 = X[1, 0] * m0 + X[1, 1] * m1 + X[1, 2] - s[o + 3]
        for r, e in ((0, e0), (1, e1)):
            dX[3 + i, r, 0] = 2.0 * e * m0
            dX[3 + i, r, 1] = 2.0 * e * m1
            dX[3 + i, r, 2] = 2.0 * e
        Fs[3 + i, o] = 2.0 * (e0 * X[0, 0] + e1 * X[1, 0])
        Fs[3 + i, o + 1] = 2.0 * (e0 * X[0, 1] + e1 * X[1, 1])
        Fs[3 + i, o + 2] = -2.0 * e0
        Fs[3 + i, o + 3] = -2.0 * e1
        Fs[3 + i, o + 4] = -2.0 * s[o + 4]


@kernel
def _rows_kernel(s: Array, X: Array, Yq: Array, L: Array, Linv_T: Array, A: Array, b: Array, Q: Array
                 ) -> None:
    """:func:`_rows`: fills ``A (n, 5, 10)``, ``b (n, 5)``, ``Q (n, 6, 5)``."""
    dX, Fs = np.empty((5, 2, 3)), np.empty((5, 10))
    N, R, V = np.empty((6, 5)), np.zeros((5, 5)), np.zeros((6, 5))
    tau, diff = np.empty(5), np.empty(6)
    for j in range(X.shape[0]):
        _gradients_kernel(s, X[j], dX, Fs)
        for i in range(5):  # N[:, i] = vec(dX_i L⁻ᵀ): the gradient in Y = X L
            for r in range(2):
                for c in range(3):
                    N[3 * r + c, i] = dX[i, r, 0] * Linv_T[0, c] + dX[i, r, 1] * Linv_T[1, c] \
                        + dX[i, r, 2] * Linv_T[2, c]
        # Householder QR, R's diagonal signs as LAPACK's dgeqrf (β = −sign(α) ‖x‖)
        for k in range(5):
            alpha = N[k, k]
            xn = 0.0
            for r in range(k + 1, 6):
                xn += N[r, k] * N[r, k]
            xn = math.sqrt(xn)
            V[k, k] = 1.0
            if xn == 0.0:
                tau[k], beta = 0.0, alpha
                for r in range(k + 1, 6):
                    V[r, k] = 0.0
            else:
                beta = -math.copysign(math.hypot(alpha, xn), alpha)
                tau[k] = (beta - alpha) / beta
                for r in range(k + 1, 6):
                    V[r, k] = N[r, k] / (alpha - beta)
            R[k, k] = beta
            for c in range(k + 1, 5):
                w = N[k, c]
                for r in range(k + 1, 6):
                    w += V[r, k] * N[r, c]
                w *= tau[k]
                N[k, c] -= w
                for r in range(k + 1, 6):
                    N[r, c] -= w * V[r, k]
                R[k, c] = N[k, c]
        # Q = H_0 … H_4 I[:, :5]
        Qj = Q[j]
        for r in range(6):
            for c in range(5):
                Qj[r, c] = 1.0 if r == c else 0.0
        for k in range(4, -1, -1):
            for c in range(k, 5):
                w = 0.0
                for r in range(k, 6):
                    w += V[r, k] * Qj[r, c]
                w *= tau[k]
                for r in range(k, 6):
                    Qj[r, c] -= w * V[r, k]
        # A = −R⁻ᵀ F_s (forward substitution with the lower triangular Rᵀ)
        for c in range(10):
            for i in range(5):
                acc = Fs[i, c]
                for k in range(i):
                    acc -= R[k, i] * A[j, k, c]
                A[j, i, c] = acc / R[i, i]
        for i in range(5):
            for c in range(10):
                A[j, i, c] = -A[j, i, c]
        # b = Qᵀ (q − p) in the metric's coordinates
        for r in range(2):
            for c in range(3):
                diff[3 * r + c] = Yq[j, 3 * r + c] - (X[j, r, 0] * L[0, c] + X[j, r, 1] * L[1, c]
                                                      + X[j, r, 2] * L[2, c])
        for i in range(5):
            acc = 0.0
            for r in range(6):
                acc += Qj[r, i] * diff[r]
            b[j, i] = acc


def motion_jacobian_fd(fourbar: FourBar, closest: ClosestPoses, metric: Metric, step: float) -> Array:
    """``J_j = ∂p_j/∂s`` at a fixed curve parameter by central differences, ``(n, 6, 10)`` in the
    metric's Euclidean coordinates; an independent check of the analytic rows (``A_j = Q_jᵀ J_j``).

    The curve parameter is the crank angle, or the follower angle near a crank dead point (where a
    fixed crank angle is a singular parameter; both are singular together only when it folds). The
    perturbed poses come straight from :func:`pipeline.fourbar.dyad_solve`.
    """
    s = fourbar.params
    A0, B0 = _complex(fourbar.ground[0]), _complex(fourbar.ground[1])
    A = A0 + fourbar.crank * np.exp(1j * closest.crank_angle)
    rot = np.exp(1j * closest.pose[:, 2])
    B = closest.pose[:, 0] + 1j * closest.pose[:, 1] + rot * _complex(fourbar.coupler[1])
    sin_mu = np.abs((np.conj(B - A) * (B - B0)).imag) / fourbar.follower
    sin_la = np.abs((np.conj(A - B) * (A - A0)).imag) / fourbar.crank
    by_crank = sin_mu >= sin_la
    angle = np.where(by_crank, closest.crank_angle, np.angle(B - B0))
    side = np.where(by_crank, np.sign((np.conj(B0 - A) * (B - A)).imag),
                    np.sign((np.conj(A0 - B) * (A - B)).imag))
    J = np.empty((len(A), 6, 10))
    for k in range(10):
        ys = []
        for sgn in (1.0, -1.0):
            fb = FourBar.from_params(s + sgn * step * np.eye(10)[k])
            P1, P2 = _complex(fb.ground[0]), _complex(fb.ground[1])
            a, b = _complex(fb.coupler[0]), _complex(fb.coupler[1])
            h = fb.coupler_length
            drv, oth, _ = dyad_solve(np.where(by_crank, P1, P2), np.where(by_crank, fb.crank, fb.follower),
                                     np.where(by_crank, P2, P1), np.where(by_crank, fb.follower, fb.crank),
                                     h, angle, side)
            pa, pb = np.where(by_crank, drv, oth), np.where(by_crank, oth, drv)
            r = (pb - pa) * np.conj(b - a) / h**2
            t = pa - r * a
            pose = np.stack([t.real, t.imag, np.angle(r)], axis=-1)
            ys.append(metric.coords(to_affine(pose)))
        J[:, :, k] = (ys[0] - ys[1]) / (2.0 * step)
    return J


def derivative_error(fourbar: FourBar, closest: ClosestPoses, targets: ArrayLike, metric: Metric,
                     scale: float) -> float:
    """Largest difference between the analytic rows ``A_j`` and ``Q_jᵀ J_j`` with ``J_j`` from finite
    differences (:func:`motion_jacobian_fd`), relative to the largest entry of ``A``."""
    A, _, Q = normal_rows(fourbar, closest.pose, targets, metric)
    J = motion_jacobian_fd(fourbar, closest, metric, FD_STEP * scale)
    err = np.abs(A - np.swapaxes(Q, -1, -2) @ J)
    return float(np.max(err) / max(float(np.max(np.abs(A))), np.finfo(float).tiny))


def _complex(p: ArrayLike) -> Array:
    p = np.asarray(p, dtype=float)
    return p[..., 0] + 1j * p[..., 1]


# --- the flow ------------------------------------------------------------------------------------
def _rms(d: Array) -> float:
    return float(np.sqrt(np.mean(np.square(d)))) if len(d) else 0.0


def _merit(cl: ClosestPoses, pen: PenaltyRows) -> float:
    """What a step must not increase: the squared pose distances plus the squared right-hand sides
    of the active penalty rows (the residual of the linear system at ``ṡ = 0``)."""
    return float(np.sum(np.square(cl.distance)) + np.sum(np.square(pen.b)))


def _valid(fb: FourBar, limit: float) -> bool:
    s = fb.params
    return bool(np.all(np.isfinite(s)) and fb.crank > 0 and fb.follower > 0 and fb.coupler_length > 0
                and fb.ground_length > 0 and np.max(np.abs(s)) < limit)


def evolve(
    fourbar: FourBar,
    targets: ArrayLike,
    metric: Metric,
    *,
    penalties: PenaltySettings | None = None,
    scale: float | None = None,
    max_iterations: int = MAX_ITERATIONS,
    tolerance: float = RESIDUAL_TOL,
    initial_H: float = INITIAL_H,
    check_derivatives: bool = False,
    progress: Callable[[IterationRecord], None] | None = None,
    global_search: bool = True,
    safeguard: bool = True,
    ordered: bool = False,
    driver: str = "either",
) -> EvolutionResult:
    """Evolve ``fourbar`` towards the targets ``(n, 3)`` by the Gauss–Newton flow (module doc).

    ``scale`` is the task's length scale (default: the larger side of the targets' bounding box); the
    *distance scale* ``√M · scale`` (``M`` the metric's mass) converts it to metric units, and
    ``tolerance`` (converged when the metric RMS is below ``tolerance`` times the distance scale) and
    ``initial_H`` are fractions of it. ``penalties`` (default off) are passed to
    :func:`pipeline.penalties.penalty_rows` with the distance scale as the row weight. ``progress``
    is called with every :class:`IterationRecord`. ``global_search=False`` lets the closest poses only
    follow the previous ones (faster, but a closer branch can be missed). ``safeguard=False`` accepts
    every step whose four-bar assembles (the plain flow of the paper, no merit test, no damping).

    With ``penalties.drivable`` (the default of a synthesis, :data:`pipeline.penalties.DEFAULT_PENALTIES`)
    the closest poses are assigned jointly on one drivable arc (:func:`pipeline.drivable.arc_closest`,
    with the transmission bound of the settings and the task's ``ordered``), so every iterate is
    drivable by construction; ``driver`` (``"either"``, ``"A0"``, ``"B0"``) says which pivot may carry
    the crank, and the result comes back with the crank at A0 (the dyads swapped if B0 won). A target
    held at an end of its arc moves with that end (:func:`end_rows`).
    """
    q, scale, dscale, L, Linv_T, Yq, limit = _problem(targets, metric, scale)
    settings = penalties if penalties is not None else PenaltySettings.off()
    history: list[IterationRecord] = []

    def finish(fb: FourBar, cl: ClosestPoses, status: Status, msg: str, derr: float | None = None
               ) -> EvolutionResult:
        return EvolutionResult(fourbar=fb, closest=cl, status=status, history=tuple(history),
                               residual=_rms(cl.distance), message=msg, derivative_error=derr)

    arc_mode = settings.drivable
    mu_min = settings.transmission_bound
    def locate(f: FourBar, warm: ClosestPoses | None, drv: str
               ) -> tuple[FourBar, ClosestPoses, ArcPoses | None] | None:
        """The closest poses of ``f`` (on one drivable arc in arc mode, where ``f`` comes back
        driven at the chosen pivot, with the arc assignment); None if there are none."""
        if arc_mode:
            ac = arc_closest(f, q, metric, mu_min, ordered, driver=drv)
            return None if ac is None else (ac.fourbar, ac.closest, ac)
        c = (closest_poses(f, q, metric) if warm is None
             else closest_poses(f, q, metric, warm_start=warm, global_search=global_search))
        return (f, c, None) if c.assembled else None

    def pose_rows(f: FourBar, c: ClosestPoses, ac: ArcPoses | None) -> tuple[Array, Array, Array]:
        """The pose rows ``A (R, 10)``, ``b (R,)`` and the target of each row ``(R,)``: eq. (3)'s
        five normal rows per target, six full rows for a target held at an end of its arc."""
        X = to_affine(c.pose)
        A5, b5, _ = _rows(f, X, Yq, L, Linv_T)
        n = len(q)
        if ac is None or not np.any(ac.at_end):
            return A5.reshape(-1, 10), b5.reshape(-1), np.repeat(np.arange(n), 5)
        held, kinds = ac.held()
        inner = np.nonzero(ac.at_end == 0)[0]
        A6, b6, finite = end_rows(f, X[held], kinds, Yq[held], L, Linv_T, mu_min)
        if not finite:
            ok = np.all(np.isfinite(A6), axis=(1, 2)) & np.all(np.isfinite(b6), axis=1)
            # a singular end system: the target keeps its five normal rows
            inner = np.sort(np.concatenate([inner, held[~ok]]))
            held, A6, b6 = held[ok], A6[ok], b6[ok]
        return (np.concatenate([A5[inner].reshape(-1, 10), A6.reshape(-1, 10)]),
                np.concatenate([b5[inner].reshape(-1), b6.reshape(-1)]),
                np.concatenate([np.repeat(inner, 5), np.repeat(held, 6)]))

    # a pinned driver is the start's pivot; once the four-bar comes back driven at it, it is A0
    follow = "either" if driver == "either" else "A0"
    fb = fourbar
    if not _valid(fb, limit):
        cl = closest_poses(fb, q, metric) if fb.crank > 0 and fb.follower > 0 else _nowhere(len(q))
        return finish(fb, cl, Status.DIVERGED, "the start has a non-positive or non-finite length")
    got = locate(fb, None, driver)
    if got is None:
        cl = closest_poses(fb, q, metric)
        why = "the start has no drivable arc" if arc_mode and cl.assembled else "the start does not assemble"
        return finish(fb, cl, Status.DIVERGED, why)
    fb, cl, arc = got
    derr = derivative_error(fb, cl, q, metric, scale) if check_derivatives else None
    res = _rms(cl.distance)
    pen = penalty_rows(fb, cl, settings, dscale, metric=metric)
    merit = _merit(cl, pen)
    H = initial_H * dscale
    mu = 0.0  # Levenberg–Marquardt damping of the safeguard (0: the plain Gauss–Newton flow)
    rejected = False  # was the previous step rejected?
    merits = [merit]
    status, msg = Status.ITERATION_LIMIT, f"stopped after {max_iterations} iterations"
    for it in range(max_iterations):
        if res <= tolerance * dscale and not pen.names:
            status, msg = Status.CONVERGED, "the residual vanished"
            break
        A, b, row_target = pose_rows(fb, cl, arc)
        A_all = np.concatenate([A, pen.A])
        b_all = np.concatenate([b, pen.b])
        if not (np.all(np.isfinite(A_all)) and np.all(np.isfinite(b_all))):
            status, msg = Status.DIVERGED, "the rows are not finite (a folding four-bar?)"
            break
        A_solve, b_solve = A_all, b_all
        if mu > 0.0:
            col = np.sqrt(mu * np.maximum(np.sum(A_all**2, axis=0), np.finfo(float).tiny))
            A_solve = np.concatenate([A_all, np.diag(col)])
            b_solve = np.concatenate([b_all, np.zeros(10)])
        sdot = np.linalg.lstsq(A_solve, b_solve, rcond=None)[0]
        delta = np.sqrt(np.bincount(row_target, weights=(A @ sdot) ** 2, minlength=len(q)))
        max_delta = float(np.max(delta))
        if not np.isfinite(max_delta):
            status, msg = Status.DIVERGED, "the step is not finite"
            break
        if max_delta == 0.0:
            status, msg = Status.CONVERGED, "stationary: the Gauss–Newton step vanished"
            break
        last = max_delta <= STEP_TOL * dscale  # try this small step, then stop either way
        if max_delta < H:
            H = max_delta  # the paper's decrease of H
        h = min(1.0, H / max_delta)
        trial = FourBar.from_params(fb.params + h * sdot)
        accepted = False
        broke = True  # the trial four-bar does not assemble or has an invalid length
        if _valid(trial, limit):
            got = locate(trial, cl, follow)
            if got is not None:
                trial, cl_t, arc_t = got
                broke = False
                pen_t = penalty_rows(trial, cl_t, settings, dscale, metric=metric)
                merit_t = _merit(cl_t, pen_t)
                accepted = bool(np.isfinite(merit_t) and (merit_t <= merit or not safeguard))
        rec = IterationRecord(iteration=it, residual=res, step=h if accepted else 0.0, H=H,
                              max_delta=max_delta, accepted=accepted, penalties=tuple(pen.names))
        history.append(rec)
        if progress is not None:
            progress(rec)
        if accepted:
            decrease = (merit - merit_t) / merit if merit > 0 else 0.0
            pred = float(np.sum(b_all**2) - np.sum((b_all - h * (A_all @ sdot)) ** 2))
            ratio = (merit - merit_t) / pred if pred > 0 else 0.0
            if h < 1.0 and not rejected and ratio > GROW_RATIO:
                H *= 2.0
            if ratio < POOR_RATIO:  # the linearisation failed even on this short step: damp
                mu = max(mu * DAMPING_FACTOR, MIN_DAMPING)
            elif ratio > GROW_RATIO:
                mu = mu / DAMPING_FACTOR if mu > MIN_DAMPING else 0.0
            fb, cl, pen, merit, res = trial, cl_t, pen_t, merit_t, _rms(cl_t.distance)
            arc = arc_t
            if h == 1.0 and mu == 0.0 and decrease < DECREASE_TOL:
                status, msg = Status.CONVERGED, "stationary: a full step no longer lowers the residual"
                break
        else:
            H *= SHRINK if rejected else 0.5
            mu = max(mu * DAMPING_FACTOR, MIN_DAMPING)
        rejected = not accepted
        if last:
            status, msg = Status.CONVERGED, "stationary: the Gauss–Newton step is below the tolerance"
            break
        merits.append(merit)
        if len(merits) > STALL_WINDOW and merits[-1 - STALL_WINDOW] - merit < STALL_DECREASE * merit:
            if accepted and h == 1.0:  # full (possibly damped) Gauss–Newton steps on a plateau
                status, msg = Status.CONVERGED, "stationary: the residual no longer falls"
            else:
                status = Status.STALLED
                msg = f"the merit fell by less than {STALL_DECREASE:g} in {STALL_WINDOW} iterations"
            break
        if not accepted and pen.names and H < STEP_TOL * dscale:
            # the rows of eq. (5) are not the gradient of a merit function in the activator's
            # transition zone, so near the balance of targets and penalties steps stop paying off
            status, msg = Status.CONVERGED, "balanced against the penalties: no step longer than H pays"
            break
        if not accepted and H < MIN_H * dscale:
            if broke:
                status, msg = Status.DIVERGED, "every step, however short, breaks the four-bar"
            else:
                status, msg = Status.STALLED, "no step lowers the residual"
            break
    if check_derivatives:
        derr = max(derr or 0.0, derivative_error(fb, cl, q, metric, scale))
    return finish(fb, cl, status, msg, derr)


def _problem(targets: ArrayLike, metric: Metric, scale: float | None
             ) -> tuple[Array, float, float, Array, Array, Array, float]:
    """What :func:`evolve` and :func:`polish` work with: the targets ``q (n, 3)``, the length scale
    (``scale``, default the spread of the targets' positions, 1 if none), the distance scale
    ``√M · scale``, the metric's factor ``L`` and ``L⁻ᵀ``, the targets' coordinates ``Yq (n, 6)``,
    and the size beyond which a four-bar has diverged (:data:`MAX_SIZE_FACTOR`)."""
    q = np.asarray(targets, dtype=float).reshape(-1, 3)
    if scale is None:
        spread = float(np.max(np.ptp(q[:, :2], axis=0))) if len(q) else 0.0
        scale = spread if spread > 0 else 1.0
    L = metric.L
    limit = MAX_SIZE_FACTOR * (scale + float(np.max(np.abs(q[:, :2]))))
    return (q, scale, float(np.sqrt(metric.mass) * scale), L, np.linalg.inv(L).T,
            metric.coords(to_affine(q)), limit)


def _nowhere(n: int) -> ClosestPoses:
    nan = np.full(n, np.nan)
    return ClosestPoses(np.full((n, 3), np.nan), nan, nan.copy(), np.full(n, -1), np.full(n, np.inf))


# --- the polish on a drivable arc ------------------------------------------------------------------
def polish(result: EvolutionResult, targets: ArrayLike, metric: Metric, penalties: PenaltySettings,
           *, ordered: bool, scale: float | None = None, max_evaluations: int = POLISH_EVALUATIONS
           ) -> EvolutionResult:
    """A trust-region least-squares polish of an evolution's end on its drivable arc (drivable mode).

    Near an end of a drivable arc that is about to vanish or merge with another (``cos(φ − γ)`` at its
    bound close to ±1), the end moves like a square root of the shape change, and the flow's
    displacement-based allowance ``H`` keeps halving while full steps overshoot: the evolution stops
    short of the local optimum (figure3-5: metric RMS 0.45 where 0.28 is a few steps away). The polish
    minimises the same objective ``Σ_j dist²(q_j, p_j)`` with the closest poses ``p_j`` on one drivable
    arc (:func:`pipeline.drivable.arc_closest`, crank at A0) by scipy's trust-region reflective method
    (``least_squares(method="trf")``), with the analytic Jacobian of the rows (interior targets:
    ``−Q_j A_j``, the normal components of eq. (3); targets held at an arc end: ``−J`` of
    :func:`end_rows`). It is kept only if it lowers the residual; the history gains one record, and
    the status becomes the polish's (``converged`` when scipy met a tolerance, ``iteration_limit`` when
    it used up its evaluations): the evolution's ``stalled`` no longer describes a start that the
    polish finished.
    Skipped (the result returned as it is) outside drivable mode, with other penalty groups on (their
    rows are not residuals), or when the result is exact already.
    """
    from scipy.optimize import least_squares

    fb0, cl0 = result.fourbar, result.closest
    extra = [g for g in ("crank", "lengths") if penalties.on(g)]
    if not penalties.drivable or extra or not (cl0.assembled and fb0.is_finite()):
        return result
    q, scale, dscale, L, Linv_T, Yq, limit = _problem(targets, metric, scale)
    if result.residual <= RESIDUAL_TOL * dscale:
        return result
    mu_min = penalties.transmission_bound
    big = np.full(Yq.size, POLISH_PENALTY * dscale)
    cache: dict[bytes, ArcPoses | None] = {}

    def locate(s: Array) -> ArcPoses | None:
        key = s.tobytes()
        if key not in cache:
            fb = FourBar.from_params(s)
            cache.clear()
            cache[key] = (arc_closest(fb, q, metric, mu_min, ordered, driver="A0")
                          if _valid(fb, limit) else None)
        return cache[key]

    def fun(s: Array) -> Array:
        ac = locate(s)
        if ac is None:
            return big
        return (Yq - metric.coords(to_affine(ac.closest.pose))).reshape(-1)

    def jac(s: Array) -> Array:
        ac = locate(s)
        if ac is None:
            return np.zeros((Yq.size, 10))
        fb = ac.fourbar  # (the four-bar of s: arc_closest driven at A0 keeps it)
        X = to_affine(ac.closest.pose)
        A5, _, Q = _rows(fb, X, Yq, L, Linv_T)
        J = -np.einsum("nik,nkl->nil", Q, A5)  # (n, 6, 10): the normal part of −∂p/∂s
        held, kinds = ac.held()
        if len(held):
            A6, _, finite = end_rows(fb, X[held], kinds, Yq[held], L, Linv_T, mu_min)
            if finite:
                J[held] = -A6
            else:  # a singular end system: that target keeps the normal rows
                ok = np.all(np.isfinite(A6), axis=(1, 2))
                J[held[ok]] = -A6[ok]
        return J.reshape(-1, 10)

    try:
        ls = least_squares(fun, fb0.params, jac=jac, method="trf", x_scale="jac", max_nfev=max_evaluations,
                           ftol=POLISH_TOL, xtol=POLISH_TOL, gtol=POLISH_TOL)
    except (ValueError, np.linalg.LinAlgError):  # a non-finite Jacobian or residual: keep the result
        return result
    ac = locate(ls.x)
    if ac is None or not np.all(np.isfinite(ac.closest.distance)):
        return result
    res = _rms(ac.closest.distance)
    if not res < result.residual:
        return result
    rec = IterationRecord(iteration=len(result.history), residual=result.residual, step=1.0, H=0.0,
                          max_delta=0.0, accepted=True, penalties=("polish",))
    # the start's status is the polish's now: its tolerances met, or its evaluations used up
    status = (result.status if result.status == Status.DIVERGED  # (never feasible: kept so)
              else Status.CONVERGED if ls.status > 0 else Status.ITERATION_LIMIT)
    return EvolutionResult(fourbar=ac.fourbar, closest=ac.closest, status=status,
                           history=result.history + (rec,), residual=res,
                           message=f"{result.message}; polished on the drivable arc (trust-region "
                                   f"least squares, {ls.nfev} evaluations): metric RMS "
                                   f"{result.residual:.6g} → {res:.6g}",
                           derivative_error=result.derivative_error)
