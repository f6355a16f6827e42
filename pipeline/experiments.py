"""Experiments of the defects work: the seed paper's Figure 3, and the accuracy/drivability trade-off.

**Figure 3** (seed paper §5). The built-in task ``figure3-5`` holds five poses sampled from a known
Grashof crank-rocker (its ``published_solution``, :data:`FIGURE3_LINKAGE`): three on one circuit,
two on the other, so that linkage is an exact solution with a circuit defect. The linkage is close to
a change point (``C2 ≈ 4·10⁻⁵``). :func:`figure3`

1. runs a multi-start without penalties and collects the exact solutions it finds (residual below
   ``EXACT_TOL`` of the distance scale): every one of them has a circuit defect;
2. evolves the defect-free start :data:`FIGURE3_START` (the same linkage with a shorter follower,
   which makes it non-Grashof: one circuit, so no circuit defect, and moving pivots shifted by a
   seeded ±0.1) without penalties: it converges to the defective exact solution (residual → 0);
3. evolves the same start with the folding penalty: it stays defect-free (the topology cannot change
   without passing a folding four-bar) and ends with a small non-zero residual.

:func:`plot_figure3` draws both linkages and both residual curves (dotted: without penalty; solid:
with), as in the paper.

**Trade-off** (issue 4). With penalties on (folding, one branch, transmission angle ≥ μ_min),
:func:`transmission_tradeoff` runs the multi-start on a task (default: the Hsieh nine-pose task) for
several μ_min and keeps the best defect-free (feasible) position RMS of each, next to the task's
published linkage; :func:`plot_tradeoff` draws the table as a figure. μ_min = 0 means no transmission
requirement (only the defects count).

Library code: no printing; progress goes through an optional ``progress(str)`` callback.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .circuits import Analysis, analyse
from .evolution import EvolutionResult, evolve
from .fourbar import FourBar, configuration, loops, sample_motion
from .penalties import PenaltySettings
from .se2 import Array
from .task import Task, builtin_task_path, load_task, task_from_json

Progress = Callable[[str], None] | None

#: The generating linkage of the Figure 3 task (a crank-rocker close to a change point).
FIGURE3_LINKAGE = FourBar(
    ground=np.array([[0.0, 0.0], [3.0, 0.0]]),
    coupler=np.array([[0.5, -0.8], [0.5 + 2.6 * math.cos(0.6), -0.8 + 2.6 * math.sin(0.6)]]),
    crank=1.0,
    follower=1.45,
)
#: Where the five poses are sampled: (circuit, loop parameter u) on :data:`FIGURE3_LINKAGE`.
FIGURE3_SAMPLES = ((0, 0.05), (1, 0.2), (0, 0.35), (1, 0.55), (0, 0.7))
#: Seed of the moving-pivot shift of the Figure 3 start.
FIGURE3_START_SEED = 1
#: Residual (fraction of the distance scale) below which a multi-start result counts as exact.
EXACT_TOL = 1e-6
#: Iteration limit of the Figure 3 evolutions.
FIGURE3_ITERATIONS = 300
#: Default multi-start size of the Figure 3 check and of each trade-off point.
FIGURE3_STARTS = 40
TRADEOFF_STARTS = 60
TRADEOFF_MINIMA = (0.0, 10.0, 20.0, 30.0, 40.0)
#: Iteration limit of each trade-off evolution.
TRADEOFF_ITERATIONS = 200
#: Perturbed starts around a neighbouring point's best four-bar, as a fraction of the starts.
CONTINUATION_FRACTION = 0.25


def figure3_start() -> FourBar:
    """The defect-free start of the Figure 3 experiment: :data:`FIGURE3_LINKAGE` with follower 1.2
    (non-Grashof: one circuit) and both moving pivots shifted by a seeded uniform ±0.1."""
    rng = np.random.default_rng(FIGURE3_START_SEED)
    s = FIGURE3_LINKAGE.params.copy()
    s[9] = 1.2
    s[[0, 1, 5, 6]] += rng.uniform(-0.1, 0.1, 4)
    return FourBar.from_params(s)


def figure3_task_json() -> dict[str, Any]:
    """The document of the built-in task ``figure3-5`` (poses sampled from :data:`FIGURE3_LINKAGE`)."""
    lp = loops(FIGURE3_LINKAGE)
    poses = []
    for k, u in FIGURE3_SAMPLES:
        phi, sig = lp[k].crank(np.array([u]))
        poses.append(configuration(FIGURE3_LINKAGE, phi, sig).pose[0].tolist())
    pub = FIGURE3_LINKAGE.to_json()
    pub["note"] = ("the generating linkage: a Grashof crank-rocker close to a change point (C2 ≈ 4e-5); "
                   "poses 0, 2, 4 lie on its circuit 0 and poses 1, 3 on circuit 1, so it is an exact "
                   "solution with a circuit defect")
    return {
        "name": "figure3-5",
        "source": "built for the seed paper's Figure 3 experiment (pipeline/experiments.py, "
                  "figure3_task_json): five poses sampled at loop parameters u of the two circuits "
                  f"of a known crank-rocker, (circuit, u) = {list(map(list, FIGURE3_SAMPLES))}",
        "units": "unspecified length units",
        "angle_unit": "rad",
        "ordered": False,
        "poses": poses,
        "published_solution": pub,
        "penalties": {"folding": True},
        "notes": "The multi-start finds no defect-free exact solution; the evolution from a defect-free "
                 "start converges to the defective exact one without penalties, and stays defect-free "
                 "with a small residual with the folding penalty (see pipeline.experiments.figure3).",
    }


def figure3_task() -> Task:
    """The built-in task ``figure3-5``."""
    return load_task(builtin_task_path("figure3-5"))


@dataclass(frozen=True, eq=False)
class Figure3Result:
    """The three parts of the Figure 3 experiment (module doc)."""

    task: Task
    start: FourBar
    exact: list[Analysis]  # exact multi-start solutions (distinct up to a tolerance)
    starts: int
    plain: EvolutionResult
    penalized: EvolutionResult
    plain_analysis: Analysis
    penalized_analysis: Analysis
    settings: PenaltySettings

    def to_json(self) -> dict[str, Any]:
        def run(r: EvolutionResult, a: Analysis) -> dict[str, Any]:
            return {"status": str(r.status), "message": r.message, "residual": r.residual,
                    "iterations": len(r.history), "fourbar": r.fourbar.to_json(),
                    "defects": a.to_json()["defects"], "grashof": str(a.grashof),
                    "folding": a.to_json()["folding"],
                    "residuals": [h.residual for h in r.history] + [r.residual]}

        return {
            "starts": self.starts,
            "exact_solutions": [{"fourbar": a.fourbar.to_json(), "grashof": str(a.grashof),
                                 "circuit_defect": a.defects.circuit_defect} for a in self.exact],
            "start": self.start.to_json(),
            "without_penalty": run(self.plain, self.plain_analysis),
            "with_folding_penalty": run(self.penalized, self.penalized_analysis),
        }


def _distinct(fbs: Sequence[FourBar], tol: float) -> list[FourBar]:
    out: list[FourBar] = []
    for fb in fbs:
        s = fb.params
        swapped = np.concatenate([s[5:], s[:5]])
        if all(min(np.max(np.abs(s - o.params)), np.max(np.abs(swapped - o.params))) > tol for o in out):
            out.append(fb)
    return out


def figure3(starts: int = FIGURE3_STARTS, seed: int = 0, progress: Progress = None) -> Figure3Result:
    """Run the Figure 3 experiment (module doc)."""
    from .synthesis import synthesize

    task = figure3_task()
    settings = PenaltySettings.from_json(task.penalties)
    dscale = math.sqrt(task.metric.mass) * task.scale
    if progress:
        progress(f"multi-start without penalties, {starts} starts")
    ms = synthesize(task, starts=starts, seed=seed, penalties=PenaltySettings.off(),
                    max_iterations=FIGURE3_ITERATIONS, keep=starts)
    exact_fbs = [c.fourbar for c in ms.all if c.result.residual <= EXACT_TOL * dscale]
    exact = [analyse(fb, task) for fb in _distinct(exact_fbs, 1e-4 * task.scale)]
    start = figure3_start()
    if progress:
        progress("evolution without penalties")
    plain = evolve(start, task.poses, task.metric, penalties=PenaltySettings.off(), scale=task.scale,
                   max_iterations=FIGURE3_ITERATIONS)
    if progress:
        progress("evolution with the folding penalty")
    pen = evolve(start, task.poses, task.metric, penalties=settings, scale=task.scale,
                 max_iterations=FIGURE3_ITERATIONS)
    return Figure3Result(task=task, start=start, exact=exact, starts=starts, plain=plain, penalized=pen,
                         plain_analysis=analyse(plain.fourbar, task, plain.closest),
                         penalized_analysis=analyse(pen.fourbar, task, pen.closest), settings=settings)


# --- plotting -----------------------------------------------------------------------------------
def _draw_linkage(ax: Any, fb: FourBar, targets: Array, closest_pose: Array, title: str) -> None:
    phi, sig, loop, _ = sample_motion(fb, 400)
    cfg = configuration(fb, phi, sig)
    colours = ("tab:blue", "tab:orange")
    for k in range(int(loop.max()) + 1 if len(loop) else 0):
        on = (loop == k) & cfg.valid
        p = cfg.pose[on]
        ax.plot(np.append(p[:, 0], p[:1, 0]), np.append(p[:, 1], p[:1, 1]), "-", lw=0.8,
                color=colours[k % 2], label=f"coupler-origin path, circuit {k}")
    L = 0.15 * float(np.max(np.ptp(targets[:, :2], axis=0)) or 1.0)
    for i, q in enumerate(targets):
        ax.annotate("", xy=(q[0] + L * math.cos(q[2]), q[1] + L * math.sin(q[2])), xytext=(q[0], q[1]),
                    arrowprops={"arrowstyle": "->", "color": "k", "lw": 1.2})
        ax.text(q[0], q[1], f" {i}", fontsize=8)
    for p in closest_pose:
        ax.plot(p[0], p[1], "o", ms=4, mfc="none", color="tab:red")
    A0, B0 = fb.ground
    ax.plot([A0[0], B0[0]], [A0[1], B0[1]], "k^", ms=8)
    ax.set_title(title, fontsize=9)
    ax.set_aspect("equal")
    ax.legend(fontsize=6, loc="best")


def plot_figure3(result: Figure3Result, path: str | os.PathLike[str]) -> str:
    """The Figure 3 figure: the defective exact solution, the penalized one, and both residual
    curves (dotted: without penalty, solid: with the folding penalty). Returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.5))
    q = result.task.poses
    pa, qa = result.plain_analysis, result.penalized_analysis
    _draw_linkage(axes[0], result.plain.fourbar, q, result.plain.closest.pose,
                  f"without penalty: {pa.grashof}, circuit defect {pa.defects.circuit_defect}\n"
                  f"residual {result.plain.residual:.2g}")
    _draw_linkage(axes[1], result.penalized.fourbar, q, result.penalized.closest.pose,
                  f"with folding penalty: {qa.grashof}, circuit defect {qa.defects.circuit_defect}\n"
                  f"residual {result.penalized.residual:.3g}")
    ax = axes[2]
    for r, style, label in ((result.plain, ":", "without penalty (circuit defect)"),
                            (result.penalized, "-", "with folding penalty (defect-free)")):
        res = [h.residual for h in r.history if h.accepted] + [r.residual]
        ax.semilogy(np.arange(len(res)), np.maximum(res, 1e-16), style, color="k", label=label)
    ax.set_xlabel("accepted evolution step")
    ax.set_ylabel("√Σ dist²/n (metric RMS)")
    ax.set_title("residual during the evolution", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return os.fspath(path)


# --- the trade-off --------------------------------------------------------------------------------
@dataclass(frozen=True)
class TradeoffPoint:
    """Best defect-free result for one minimum transmission angle (``fourbar`` None if none)."""

    min_deg: float
    feasible: int
    starts: int
    position_rms: float | None
    metric_rms: float | None
    angle_max_deg: float | None
    transmission_min_deg: float | None
    transmission_max_deg: float | None
    fourbar: dict[str, Any] | None
    defects: dict[str, bool] | None


@dataclass(frozen=True)
class TradeoffResult:
    task: str
    points: list[TradeoffPoint]
    reference: dict[str, Any] | None  # the published linkage's numbers
    settings: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"task": self.task, "settings": self.settings, "reference": self.reference,
                "points": [p.__dict__ for p in self.points]}

    def table(self) -> str:
        """A plain-text table (min μ, feasible starts, position RMS, max angle error, μ range)."""
        rows = [f"{'min μ':>6} {'feasible':>9} {'pos RMS':>9} {'metric RMS':>11} {'max ang°':>9} "
                f"{'μ range°':>14}"]
        for p in self.points:
            rng = ("—" if p.transmission_min_deg is None
                   else f"{p.transmission_min_deg:.1f}–{p.transmission_max_deg:.1f}")
            rows.append(f"{p.min_deg:>6.0f} {p.feasible:>4}/{p.starts:<4} {_fmt(p.position_rms):>9} "
                        f"{_fmt(p.metric_rms):>11} {_fmt(p.angle_max_deg):>9} {rng:>14}")
        if self.reference:
            r = self.reference
            rows.append(f"{'thesis':>6} {'':>9} {_fmt(r['position_rms']):>9} {_fmt(r['metric_rms']):>11} "
                        f"{_fmt(r['angle_max_deg']):>9} "
                        f"{r['transmission_min_deg']:.1f}–{r['transmission_max_deg']:.1f}"
                        f"  defects: {', '.join(k for k, v in r['defects'].items() if v) or 'none'}")
        return "\n".join(rows)


def _fmt(x: float | None) -> str:
    return "—" if x is None else f"{x:.4g}"


def tradeoff_settings(min_deg: float) -> PenaltySettings:
    """The requirements of one trade-off point, under the whole-range rule (SPEC §6): the closest
    poses on one drivable arc, the transmission angle within [``min_deg``, 180° − ``min_deg``]
    everywhere on it (``min_deg = 0``: one branch, no crank dead point between the targets)."""
    opts: dict[str, Any] = {"drivable": True,
                            "transmission": {"enabled": min_deg > 0, "min_deg": float(min_deg)}}
    return PenaltySettings.from_json(opts)


def _summary(a: Analysis) -> dict[str, Any]:
    """Errors, defects and the transmission angle: over the working range when the closest poses lie
    on one drivable arc (the whole-range rule), else at the targets."""
    j = a.to_json()
    mu = (j.get("drivable") or {}).get("transmission_over_range_deg") or j["transmission"]
    return {"position_rms": j["rms"]["position"], "metric_rms": j["rms"]["distance"],
            "angle_max_deg": j["max_angle_error_deg"], "transmission_min_deg": mu["min_deg"],
            "transmission_max_deg": mu["max_deg"],
            "defects": {k: j["defects"][k] for k in ("circuit", "branch", "order")}}


def transmission_tradeoff(task: Task | None = None, minima: Sequence[float] = TRADEOFF_MINIMA,
                          starts: int = TRADEOFF_STARTS, seed: int = 1, executor: Any = None,
                          continuation: bool = True, progress: Progress = None) -> TradeoffResult:
    """Best defect-free position RMS for each minimum transmission angle (module doc).

    Each point runs ``starts`` generated starts. With ``continuation`` the neighbouring points also
    seed each other (``CONTINUATION_FRACTION`` of ``starts`` perturbations of the neighbour's best
    four-bar, see :func:`pipeline.synthesis.synthesize` with ``initial``): upwards from the next lower
    μ_min, then downwards from the next higher one (a result for a higher bound is feasible for a lower
    one, so the downward pass can only improve)."""
    from .synthesis import synthesize

    task = task or load_task(builtin_task_path("hsieh2017-9"))
    order = sorted(float(m) for m in minima)
    best: dict[float, Any] = {}
    count: dict[float, int] = {}
    runs: dict[float, int] = {}

    def consider(mu: float, result: Any) -> None:
        feas = [c for c in result.all if c.feasible]
        count[mu] = count.get(mu, 0) + len(feas)
        runs[mu] = runs.get(mu, 0) + len(result.all)
        for c in feas:
            if mu not in best or c.errors.position_rms < best[mu].errors.position_rms:
                best[mu] = c

    def run(mu: float, n: int, initial: FourBar | None) -> Any:
        return synthesize(task, starts=n, seed=seed, penalties=tradeoff_settings(mu), executor=executor,
                          max_iterations=TRADEOFF_ITERATIONS, keep=1, initial=initial)

    n_cont = max(2, int(round(CONTINUATION_FRACTION * starts)))
    for k, mu in enumerate(order):
        consider(mu, run(mu, starts, None))
        if continuation and k > 0 and order[k - 1] in best:
            consider(mu, run(mu, n_cont, best[order[k - 1]].fourbar))
        if progress:
            rms = f"{best[mu].errors.position_rms:.4g}" if mu in best else "—"
            progress(f"min transmission {mu:g}°: {count.get(mu, 0)} of {runs[mu]} defect-free; best "
                     f"position RMS {rms}")
    if continuation:
        for k in range(len(order) - 2, -1, -1):
            mu, up = order[k], order[k + 1]
            if up in best:
                consider(mu, run(mu, n_cont, best[up].fourbar))
                if progress:
                    progress(f"min transmission {mu:g}° (from {up:g}°): best position RMS "
                             f"{best[mu].errors.position_rms:.4g}")
    points = []
    for mu in order:
        if mu not in best:
            points.append(TradeoffPoint(mu, 0, runs[mu], None, None, None, None, None, None, None))
            continue
        c = best[mu]
        s = _summary(analyse(c.fourbar, task, c.closest, mu_min=math.radians(mu)))
        points.append(TradeoffPoint(min_deg=mu, feasible=count[mu], starts=runs[mu],
                                    position_rms=s["position_rms"], metric_rms=s["metric_rms"],
                                    angle_max_deg=s["angle_max_deg"],
                                    transmission_min_deg=s["transmission_min_deg"],
                                    transmission_max_deg=s["transmission_max_deg"],
                                    fourbar=c.fourbar.to_json(), defects=s["defects"]))
    ref = _summary(analyse(task.published_solution, task)) if task.published_solution is not None else None
    return TradeoffResult(task=task.name, points=points, reference=ref,
                          settings={str(m): tradeoff_settings(m).to_json() for m in order})


def plot_tradeoff(result: TradeoffResult, path: str | os.PathLike[str]) -> str:
    """Best defect-free position RMS against the minimum transmission angle, with the published
    linkage (its own worst transmission angle, and its defects) for comparison. Returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    pts = [p for p in result.points if p.position_rms is not None]
    rms = [float(p.position_rms) for p in pts if p.position_rms is not None]  # all of pts (typed for mypy)
    ax.plot([p.min_deg for p in pts], rms, "o-", color="tab:blue",
            label="best drivable result (μ in bounds over the whole working range)")
    for p in pts:
        ax.annotate(f"{p.position_rms:.3g}", (p.min_deg, p.position_rms), textcoords="offset points",
                    xytext=(4, 6), fontsize=8)
    if result.reference:
        r = result.reference
        worst = min(r["transmission_min_deg"], 180.0 - r["transmission_max_deg"])
        bad = ", ".join(k for k, v in r["defects"].items() if v) or "none"
        ax.plot([worst], [r["position_rms"]], "s", color="tab:red",
                label=f"thesis linkage (worst μ {worst:.1f}°, defects: {bad})")
    ax.set_xlabel("minimum transmission angle μ_min (°), μ in [μ_min, 180° − μ_min]")
    ax.set_ylabel("position RMS at the closest poses")
    ax.set_title(f"{result.task}: accuracy against drivability", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return os.fspath(path)


def write_all(out_dir: str | os.PathLike[str], *, figure3_starts: int = FIGURE3_STARTS,
              tradeoff_starts: int = TRADEOFF_STARTS, executor: Any = None,
              progress: Progress = None) -> dict[str, str]:
    """Run both experiments and write their figures and JSON into ``out_dir``; returns the paths."""
    from .report import write_json

    os.makedirs(out_dir, exist_ok=True)
    f3 = figure3(starts=figure3_starts, progress=progress)
    paths = {"figure3": plot_figure3(f3, os.path.join(out_dir, "figure3.png"))}
    p = os.path.join(out_dir, "figure3.json")
    write_json(p, f3.to_json())
    paths["figure3_json"] = p
    tr = transmission_tradeoff(starts=tradeoff_starts, executor=executor, progress=progress)
    paths["tradeoff"] = plot_tradeoff(tr, os.path.join(out_dir, "tradeoff.png"))
    p = os.path.join(out_dir, "tradeoff.json")
    write_json(p, tr.to_json())
    paths["tradeoff_json"] = p
    p = os.path.join(out_dir, "tradeoff.txt")
    with open(p, "w") as fh:
        fh.write(tr.table() + "\n")
    paths["tradeoff_table"] = p
    return paths


def _write_task_file() -> str:
    """Regenerate ``pipeline/tasks/figure3-5.json`` from :func:`figure3_task_json` (developer aid)."""
    from .report import write_json

    doc = figure3_task_json()
    task_from_json(doc)  # validate
    path = os.path.join(os.path.dirname(__file__), "tasks", "figure3-5.json")
    write_json(path, doc)
    return path


if __name__ == "__main__":  # script entry: python -m pipeline.experiments OUT_DIR
    import sys

    if len(sys.argv) > 1 and sys.argv[1] == "--write-task":
        print(_write_task_file())
    else:
        for k, v in write_all(sys.argv[1] if len(sys.argv) > 1 else "runs/experiments",
                              progress=lambda s: print(s, file=sys.stderr, flush=True)).items():
            print(k, v)
