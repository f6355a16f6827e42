"""One end-to-end run: synthesis, analysis, MuJoCo verification, MCAP log, figures, report.

:func:`execute` is the library form of ``fourbar run`` (``fourbar batch`` calls it once per task). It
prints nothing and never exits: progress goes through the optional ``progress`` callback (one line of
text per call), bad input raises :class:`pipeline.InputError` before anything is created on disk, and
the outcome of the computation is a status in the report.

The run directory ``<out>/<timestamp>-<task name>/`` is built under a hidden temporary name
(``<out>/.tmp-…``) in the same folder and renamed into place only when every file is written, so a
directory without the ``.tmp-`` prefix is always complete. A run that fails or is interrupted
(``KeyboardInterrupt`` included) removes its temporary folder; a killed process leaves only the
hidden ``.tmp-*`` folder, which never counts as a run.

The figures need the synthesis (the residual), the analysis (the poses, the coupler curve) or the
simulation (the animation): each is sent to :func:`pipeline.executors.side_calls` as soon as its inputs
exist. With local worker processes they are drawn in a process of their own, forked from this process
before its kernels load (it imports matplotlib meanwhile, on the core that the loading leaves idle),
while this process simulates, records and writes the report; the run waits for them before it lists its
files, and a figure that fails fails the run as it would here (the side process is ended before the
temporary folder is removed). With any other executor they are drawn here, in that order, after the
recording. ``timings`` in the report: each stage of this process, ``figures`` the seconds spent drawing
(wherever), ``figures_wait`` what this process waited for them after its own stages (the drawing that
the overlap did not hide), ``total`` the run's wall time from the start of :func:`execute` to the report
written.
"""

from __future__ import annotations

import errno
import os
import re
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np

from . import __version__
from .closest import closest_poses
from .drivable import arc_closest, pivot_fits
from .errors import InputError
from .executors import Executor, InlineCalls, SerialExecutor, SideProcess, side_calls
from .fourbar import FourBar, grashof
from .paths import (
    TEMPORARIES,
    about_storage,
    current_umask,
    make_folder,
    missing_folders,
    output_folder,
    remove_empty,
    signals_deferred,
)
from .penalties import PenaltySettings, default_settings, requirements
from .report import assemble, finite_or_null, write_json
from .synthesis import MAX_STARTS, StartLine, check_callers
from .task import Task, load_task

Progress = Callable[[str], None]

#: Default folder that receives run directories.
DEFAULT_OUT = "runs"
#: Prefix of a run directory under construction (hidden; never a complete run).
TMP_PREFIX = ".tmp-"
#: Default number of starts of the multi-start of ``fourbar run``. With the default penalties 8 starts
#: missed the best defect-free Hsieh linkage for some seeds (position RMS 0.32 against 0.225 for seed
#: 2); 32 found it for every seed tried, and the run stays well inside its 30 s budget (about 8 s).
DEFAULT_STARTS = 32
#: Default seed of the multi-start.
DEFAULT_SEED = 0
#: Figures drawn at once beside local workers (:class:`pipeline.executors.SideProcess` lanes): after
#: the synthesis the workers' cores are free, and the figures (about 0.6 s of drawing in all) are
#: independent of each other.
FIGURE_LANES = 2

#: The files of a complete run directory, by role.
FILES = {
    "task": "task.json",
    "fourbar": "fourbar.json",
    "report": "report.json",
    "mjcf": "model.xml",
    "mcap": "motion.mcap",
    "figure_poses": "poses.png",
    "figure_residual": "residual.png",
    "figure_coupler_curve": "coupler_curve.png",
    "animation": "motion.gif",
    "html": "report.html",
    "log": "run.log",
}
#: The files a run adds for a task with a ``dynamics`` block, by role.
DYNAMICS_FILES = {
    "dynamics_csv": "dynamics.csv",
    "figure_torque": "torque.png",
    "mjcf_dynamics": "dynamics.xml",
}


@dataclass(frozen=True)
class RunOutcome:
    """Where the run went (``run_dir``), its report (the content of ``report.json``) and the exit
    status it deserves: 0 verified defect-free, 1 finished but not (``report["reasons"]`` says why)."""

    run_dir: str
    report: dict[str, Any]
    exit_code: int


# --- input -------------------------------------------------------------------------------------------
def resolve_task(task: Task | str | os.PathLike[str]) -> Task:
    """A :class:`Task` as given, or loaded and validated from a path (raises :class:`InputError`)."""
    if isinstance(task, Task):
        return task
    if isinstance(task, (str, os.PathLike)):
        return load_task(task)
    raise InputError("task", f"must be a Task or the path of a task file, not {type(task).__name__}")


def penalty_settings(task: Task, enabled: bool = True) -> PenaltySettings:
    """The penalties of a run (:func:`pipeline.penalties.default_settings`, shared with
    :func:`pipeline.synthesize`): :data:`pipeline.penalties.DEFAULT_PENALTIES` overridden by the
    task's ``penalties`` object, or none at all (``enabled=False``: the plain evolution)."""
    return default_settings(task.penalties, enabled)


def check_options(out: str | os.PathLike[str], starts: int | None, seed: int) -> str:
    """Validate the options of :func:`execute` (raises :class:`InputError`); returns ``out`` as a str."""
    if starts is not None and (isinstance(starts, bool) or not isinstance(starts, (int, np.integer))
                               or not 1 <= starts <= MAX_STARTS):
        raise InputError("starts", f"must be a whole number from 1 to {MAX_STARTS}, not {starts!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError("seed", f"must be a whole number ≥ 0, not {seed!r}")
    return output_folder(out, "out")


def safe_name(name: str) -> str:
    """A task name made safe for a folder name (letters, digits, ``.``, ``_``, ``+``, ``-``; at most
    60; ``s_1e+06`` stays itself)."""
    s = re.sub(r"[^A-Za-z0-9._+-]+", "-", name).strip("-.") or "task"
    return s[:60]


# --- the run -----------------------------------------------------------------------------------------
class _Log:
    """``run.log`` in the run directory, each line also sent to the progress callback. The first line
    of an ended start calls ``on_first_start`` (once): the multi-start's workers are running then, and
    this process mostly waits for them."""

    def __init__(self, path: str, progress: Progress | None, t0: float) -> None:
        self._fh = open(path, "w", encoding="utf-8")  # noqa: SIM115 (closed in close())
        self._progress = progress
        self._t0 = t0
        self.on_first_start: Callable[[], None] | None = None

    def __call__(self, line: str) -> None:
        if self.on_first_start is not None and isinstance(line, StartLine):
            hook, self.on_first_start = self.on_first_start, None
            hook()
        self._fh.write(f"[{time.perf_counter() - self._t0:8.3f} s] {line}\n")
        self._fh.flush()
        if self._progress is not None:
            self._progress(line)

    def close(self) -> None:
        self._fh.close()


def execute(task: Task | str | os.PathLike[str], *, out: str | os.PathLike[str] = DEFAULT_OUT,
            starts: int | None = None, seed: int = DEFAULT_SEED, penalties: bool = True,
            executor: Executor | None = None, progress: Progress | None = None) -> RunOutcome:
    """Run the whole pipeline on ``task`` and write its run directory under ``out``.

    ``starts`` (default :data:`DEFAULT_STARTS`) generated starts with ``seed``; ``penalties=False``
    turns every penalty off; ``executor`` runs the starts (default: the synthesis' own choice);
    ``progress(line)`` receives one line per step. Raises :class:`InputError` for bad input, before
    anything is written, and for a run directory that cannot be written (a full disk), once its
    temporary folder is removed.
    """
    t0 = time.perf_counter()
    check_callers(executor=executor, progress=progress)
    if not isinstance(penalties, bool):
        raise InputError("penalties", f"must be true or false, not {penalties!r}")
    if not isinstance(out, (str, os.PathLike)):
        raise InputError("out", f"must be a folder's path, not {out!r}")
    task = resolve_task(task)
    out = check_options(out, starts, seed)
    n_starts = DEFAULT_STARTS if starts is None else int(starts)
    settings = penalty_settings(task, penalties)
    t_load = time.perf_counter() - t0

    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    final_base = f"{stamp}-{safe_name(task.name)}"
    tmp = ""
    log = None
    made = missing_folders(out)  # (removed again if the run fails: nothing is left of it)
    try:
        with signals_deferred():  # (an interrupt lands after tmp is known to the clean-up below)
            tmp = make_folder(out, "out", temporary=f"{TMP_PREFIX}{final_base}-")
            TEMPORARIES.add(tmp)
        log = _Log(os.path.join(tmp, FILES["log"]), progress, t0)
        log(f"fourbar {__version__}: task {task.name!r}, {len(task.poses)} poses"
            f"{' (ordered)' if task.ordered else ''}, {n_starts} starts, seed {seed}, penalties "
            f"{'on' if settings.enabled else 'off'}")
        report = _run(task, tmp, n_starts=n_starts, seed=seed, settings=settings, executor=executor,
                      log=log, t0=t0, t_load=t_load)
        log(f"status {report['status']}" + (f": {'; '.join(report['reasons'])}" if report["reasons"]
                                            else ""))
        log.close()
        log = None
        run_dir = _publish(tmp, out, final_base)
        TEMPORARIES.discard(tmp)
    except BaseException as e:
        with signals_deferred():  # (a second Ctrl-C must not cut the clean-up short)
            if log is not None:
                log.close()
            if tmp:
                shutil.rmtree(tmp, ignore_errors=True)
                TEMPORARIES.discard(tmp)
            remove_empty(made)
        if isinstance(e, OSError) and about_storage(e, inside=tmp):  # the disk, not the program
            raise InputError("out", f"cannot write the run directory in {out}: {e.strerror}") from None
        raise
    return RunOutcome(run_dir=run_dir, report=report, exit_code=int(report["exit_code"]))


def _publish(tmp: str, out: str, base: str) -> str:
    """Rename the finished temporary folder to ``out/base`` (``base-2``, … if taken), with the
    permissions of a folder made normally (``mkdtemp`` makes it private)."""
    os.chmod(tmp, 0o777 & ~current_umask())
    for k in range(1, 1000):
        dest = os.path.join(out, base if k == 1 else f"{base}-{k}")
        if os.path.lexists(dest):
            continue
        try:
            os.rename(tmp, dest)
        except OSError as e:
            if e.errno in (errno.EEXIST, errno.ENOTEMPTY):
                continue
            raise
        _fsync_dir(out)
        return dest
    raise FileExistsError(f"no free run directory name for {base} in {out}")


def _fsync_dir(path: str) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _run(task: Task, tmp: str, *, n_starts: int, seed: int, settings: PenaltySettings,
         executor: Executor | None, log: _Log, t0: float, t_load: float) -> dict[str, Any]:
    """The stages and the figures (module doc of :mod:`pipeline.runner`); returns the report."""
    from .plots import warm_up

    # the figures are drawn beside the stages that follow the synthesis: in a process of their own next
    # to local worker processes (which imports matplotlib while the kernels load here), else here
    with side_calls(executor or SerialExecutor(), prepare=warm_up, lanes=FIGURE_LANES) as figures:
        if not isinstance(figures, SideProcess):  # (a figures' process starts before the kernels load)
            log.on_first_start = _prepare_outputs
        return _stages(task, tmp, n_starts=n_starts, seed=seed, settings=settings, executor=executor,
                       log=log, t0=t0, t_load=t_load, figures=figures)


def _prepare_outputs() -> None:
    """While the multi-start runs, when the figures are drawn here: import in a thread what the stages
    after the synthesis load (matplotlib, MuJoCo, the MCAP writer, the page), so that they load while
    this process waits for the workers. (Beside a figures' process this process imports them after
    the synthesis: the two workers and that process keep both cores busy in both phases, so that
    importing during the multi-start only takes the time from the workers: measured, no gain.)"""
    threading.Thread(target=_import_outputs, name="fourbar-import-outputs", daemon=True).start()


def _import_outputs() -> None:
    """Import the modules of the stages after the synthesis (:func:`_prepare_outputs`). Only a head
    start: a failure is left to the stage that imports the module itself (an import that this thread
    waits for can fail because Ctrl-C interrupted it in the main thread)."""
    try:
        from . import html, recording, verify  # noqa: F401
        from .plots import pyplot

        pyplot()
    except Exception:  # noqa: BLE001, S110 - see above
        pass


def _stages(task: Task, tmp: str, *, n_starts: int, seed: int, settings: PenaltySettings,
            executor: Executor | None, log: _Log, t0: float, t_load: float,
            figures: InlineCalls) -> dict[str, Any]:
    """The stages, each writing its files into ``tmp``, and the figures sent to ``figures`` as soon as
    their inputs exist; returns the report (also written)."""
    from . import animation, circuits, compiled, plots, synthesis

    timings: dict[str, float] = {"load": t_load}
    path = lambda role: os.path.join(tmp, FILES[role])  # noqa: E731
    write_json(path("task"), task.to_json())

    # 0. the figures' process, forked first (it loads matplotlib while the other core would be idle);
    # the compiled kernels, compiled or loaded here before any worker process starts; then the
    # workers, forked with them loaded
    t = time.perf_counter()
    if isinstance(figures, SideProcess):
        figures.start_forked()
    compiled.warm_up(log)
    if executor is not None:
        compiled.prepare_workers(executor, side=figures)
    timings["compile"] = time.perf_counter() - t

    # 1. multi-start evolution
    t = time.perf_counter()
    kwargs: dict[str, Any] = {"starts": n_starts, "seed": seed, "penalties": settings, "progress": log}
    if executor is not None:
        kwargs["executor"] = executor
    result = synthesis.synthesize(task, **kwargs)
    timings["synthesis"] = time.perf_counter() - t
    fb: FourBar = result.fourbar
    log(f"synthesis: {result.status} in {timings['synthesis']:.2f} s")

    # 2. analysis at the closest poses of the best four-bar
    t = time.perf_counter()
    mu_min = settings.transmission_bound
    if fb.is_finite():
        warm = result.closest if result.closest.assembled else None
        # drivable mode: the closest poses are those on the four-bar's best drivable arc (its crank at
        # A0, as the synthesis returns it); else the global ones of the paper
        on_arc = (arc_closest(fb, task.poses, task.metric, mu_min, task.ordered, driver="A0")
                  if settings.drivable else None)
        closest = on_arc.on_circuits() if on_arc is not None else closest_poses(fb, task.poses, task.metric,
                                                                                warm_start=warm)
    else:  # numerical trouble: reported as the status "failed", never raised
        closest = result.closest
    assembled = bool(closest.assembled and fb.is_finite())
    assembly = (circuits.assembly(fb, closest) if fb.is_finite() else
                circuits.Assembly(False, False, tuple(range(len(task.poses))),
                                  "the synthesized four-bar has non-finite parameters"))
    analysis = circuits.analyse(fb, task, closest, mu_min=mu_min).to_json() if assembled else None
    errors = synthesis.pose_errors(task.poses, closest).to_json()
    # the task's requirements beyond the defects and the arc (link lengths, a turning crank): the
    # synthesis ranks the starts that meet them first, and a result that meets none is not verified
    required = requirements(fb, closest, settings, task.ordered) if fb.is_finite() else None
    timings["analysis"] = time.perf_counter() - t
    write_json(path("fourbar"), finite_or_null(fb.to_json()))

    # 5a. the figures of the synthesis and the analysis (drawn while the next stages run)
    figures.submit(plots.plot_residual, path("figure_residual"), plots.residual_curve(result),
                   title=f"{task.name}: residual of the best start")
    if assembled:
        figures.submit(plots.plot_poses, path("figure_poses"), fb, task, closest)
        figures.submit(plots.plot_coupler_curve, path("figure_coupler_curve"), fb, task, closest)

    # 3. MJCF + MuJoCo sweep + verification, 4. MCAP log
    verification = None
    simulation = None
    dyn = None
    if assembled:
        t = time.perf_counter()
        verification = _simulate(fb, task, closest, path("mjcf"), log)
        simulation = verification.to_json()
        timings["simulation"] = time.perf_counter() - t
        # 5b. the animation of the simulated motion
        gif = figures.submit(animation.write_gif, path("animation"), fb, _motion(fb, closest, verification),
                             task.poses, title=task.name)
        if task.dynamics is not None:
            t = time.perf_counter()
            dyn = _dynamics(fb, task, closest, tmp, log, mu_min, figures)
            timings["dynamics"] = time.perf_counter() - t
        if verification.trajectory is not None:  # None: MuJoCo could not model it (the verdict says)
            t = time.perf_counter()
            _record(path("mcap"), task, fb, closest, verification, analysis, errors, seed, n_starts,
                    settings, _measured(dyn))
            timings["recording"] = time.perf_counter() - t
            log(f"wrote {FILES['mcap']} in {timings['recording']:.2f} s")

    # the other pivot (B0 of the reported four-bar): its best drivable arc, for the report
    other = (pivot_fits(fb, task.poses, task.metric, mu_min, task.ordered, ("B0",))["B0"]
             if analysis is not None else None)
    drivable = ({**analysis["drivable"], "other_pivot": other} if analysis and analysis["drivable"]
                else {"drivable": False, "reason": "the four-bar does not assemble"})
    published = _published(task)

    # 5. the figures and the animation, drawn by now (or here, now): what is left is waited for
    t = time.perf_counter()
    drawn = figures.results()
    timings["figures_wait"] = time.perf_counter() - t
    timings["figures"] = figures.seconds
    if assembled:
        log(f"figures drawn ({drawn[gif]} animation frames)")
    timings["total"] = time.perf_counter() - t0
    parts: dict[str, Any] = {
        "version": __version__,
        "assembled": assembled,
        "task": {"name": task.name, "poses": int(len(task.poses)), "ordered": task.ordered,
                 "units": task.units, "feature_points_default": task.feature_points_default},
        "fourbar": fb.to_json(),
        "lengths": fb.lengths,
        "grashof": str(grashof(fb)) if fb.is_finite() else None,
        "errors": errors,
        "assembly": assembly.to_json(),
        "closest": analysis["closest"] if analysis else None,
        "defects": analysis["defects"] if analysis else None,
        "drivable": drivable,
        "requirements": required,
        "driver": _driver(fb, task, other),
        "folding": analysis["folding"] if analysis else None,
        "analysis": {k: v for k, v in analysis.items() if k not in ("closest", "defects", "folding",
                                                                     "grashof", "lengths", "drivable",
                                                                     "assembly")}
        if analysis else None,
        "simulation": simulation,
        "dynamics": None if task.dynamics is None else dynamics_json(dyn),
        "synthesis": _synthesis_summary(result, n_starts, seed, settings),
        "published": published,
        "timings": timings,
        "files": {role: name for role, name in FILES.items()
                  if role in ("report", "log", "html") or os.path.exists(path(role))},
    }
    parts["files"].update({role: name for role, name in DYNAMICS_FILES.items()
                           if os.path.exists(os.path.join(tmp, name))})
    report = assemble(parts)
    # 6. the interactive page (it embeds the report; its own time is added to the report after)
    t = time.perf_counter()
    from .html import write_page

    write_page(path("html"), report, task, fb, getattr(verification, "trajectory", None),
               _measured(dyn))
    report["timings"]["html"] = time.perf_counter() - t
    log(f"wrote {FILES['html']} in {report['timings']['html']:.2f} s")
    report["timings"]["total"] = time.perf_counter() - t0  # the whole run's wall time, the page's too
    write_json(path("report"), report)
    return report


def _driver(fb: FourBar, task: Task, other: dict[str, Any] | None) -> dict[str, Any]:
    """Which ground pivot carries the crank: always A0 (``fourbar.ground[0]``) of the reported
    four-bar (the synthesis swaps the dyads when the other pivot is the better one to drive), where it
    is, whether the task pinned it, and whether driving the other pivot (``other``, its
    :func:`pipeline.drivable.fit_summary`) would be drivable too."""
    return {"pivot": "A0", "position": fb.ground[0].tolist(), "other_position": fb.ground[1].tolist(),
            "pinned": task.driver != "either", "task_driver": task.driver,
            "other_pivot_drivable": (other or {}).get("drivable")}


def _synthesis_summary(result: Any, n_starts: int, seed: int, settings: PenaltySettings) -> dict[str, Any]:
    history = getattr(result, "history", None)
    hist = None
    if history is not None:
        hist = history.to_json() if hasattr(history, "to_json") else history
    candidates = getattr(result, "candidates", None) or []
    return {
        "status": str(result.status),
        "feasible": bool(getattr(result, "feasible", True)),
        "starts": n_starts,
        "seed": seed,
        "penalties": settings.to_json(),
        "history": hist,
        "candidates": [_candidate(c) for c in candidates],
        "timings": getattr(result, "timings", None),
    }


def _candidate(c: Any) -> Any:
    if hasattr(c, "to_json"):
        return c.to_json()
    out: dict[str, Any] = {}
    for k in ("status", "errors", "feasible", "seed", "start"):
        if hasattr(c, k):
            out[k] = getattr(c, k)
    if hasattr(c, "fourbar"):
        out["fourbar"] = c.fourbar.to_json()
    return out


def _simulate(fb: FourBar, task: Task, closest: Any, mjcf_path: str, log: _Log) -> Any:
    from . import verify

    log("simulating the driven crank in MuJoCo …")
    v = verify.verify(fb, task, closest=closest, mjcf_path=mjcf_path, progress=log)
    sim = v.to_json()
    log(f"simulation: {sim.get('steps')} steps, max loop gap {sim.get('max_gap', float('nan')):.3g}, "
        f"verdict {sim.get('verdict')}")
    return v


def _dynamics(fb: FourBar, task: Task, closest: Any, tmp: str, log: _Log, mu_min: float,
              figures: InlineCalls) -> Any:
    """The dynamics sweep (:mod:`pipeline.dynamics`) and its files: ``dynamics.csv``, ``dynamics.xml``
    and ``torque.png`` (sent to ``figures``, like the run's other figures). ``None`` when there is no
    working range, a failed ``dynamics`` object when the sweep raised. A failed sweep writes only
    ``dynamics.xml``: the model is what to open to see why, its numbers are not the linkage's."""
    from . import mjcf, plots

    assert task.dynamics is not None

    log("dynamics: driving the crank at constant speed in MuJoCo …")
    dyn = dynamics_sweep(fb, task.dynamics, closest, mu_min, task.ordered, progress=log)
    if isinstance(dyn, dict):
        log(f"dynamics: failed ({dyn['reason']})")
        return dyn
    if dyn is None:
        log("dynamics: no working range")
        return None
    mjcf.write_mjcf(os.path.join(tmp, DYNAMICS_FILES["mjcf_dynamics"]), dyn.mjcf)
    if dyn.status != "ok":
        log(f"dynamics: failed ({dyn.reason})")
        return dyn
    dyn.write_csv(os.path.join(tmp, DYNAMICS_FILES["dynamics_csv"]))
    figures.submit(plots.plot_torque, os.path.join(tmp, DYNAMICS_FILES["figure_torque"]), dyn,
                   title=f"{task.name}: crank torque and power at {task.dynamics.rpm:g} rpm")
    s = dyn.to_json()
    log(f"dynamics: ok; peak torque {s['torque_peak_Nm']} N·m, peak power {s['power_peak_W']} W")
    return dyn


def _measured(dyn: Any) -> Any:
    """The dynamics sweep's result when its numbers are the linkage's (status ``ok``), for the MCAP log
    and the page; ``None`` for a failed sweep (its steps would be junk) or none."""
    return dyn if getattr(dyn, "status", None) == "ok" else None


def dynamics_sweep(fb: FourBar, spec: Any, closest: Any, mu_min: float, ordered: bool,
                   progress: Callable[[str], None] | None = None) -> Any:
    """The dynamics sweep (:func:`pipeline.dynamics.simulate_dynamics`) of ``fb`` over the working
    range of the drivable arc of ``closest``: its result, ``None`` without a working range, or a failed
    ``dynamics`` object when the sweep raised (numerical trouble, a model MuJoCo refuses: a status,
    never a crash), its reason on one line (MuJoCo's errors span lines)."""
    from . import dynamics

    try:
        wr = dynamics.arc_working_range(fb, closest, mu_min, ordered)
        return dynamics.simulate_dynamics(fb, spec, closest, ordered=ordered, working=wr, progress=progress)
    except (RuntimeError, ValueError) as e:
        return {"status": "failed", "reason": " ".join(f"{type(e).__name__}: {e}".split())}


def dynamics_json(dyn: Any) -> dict[str, Any]:
    """The report's ``dynamics`` object: the result's, or a failed status saying why there is none."""
    if isinstance(dyn, dict):
        return dyn
    if dyn is None:
        return {"status": "failed", "reason": "no working range: the four-bar does not assemble or its "
                "closest poses span no crank angle"}
    return dict(dyn.to_json())


def _record(mcap_path: str, task: Task, fb: FourBar, closest: Any, verification: Any,
            analysis: dict[str, Any] | None, errors: dict[str, float], seed: int, n_starts: int,
            settings: PenaltySettings, dynamics: Any = None) -> None:
    from . import recording

    sim = verification.to_json()
    per_target = sim.get("per_target") or []
    whole = len(per_target) == len(task.poses)
    reached = [bool(t.get("reached")) for t in per_target] if whole else None
    tolerance = [t.get("tolerance") for t in per_target] if whole else None
    recording.write_motion(
        mcap_path, verification.trajectory, fourbar=fb, targets=task.poses, closest=closest,
        mjcf=getattr(verification, "mjcf", None), reached=reached, tolerance=tolerance, metric=task.metric,
        metadata={"task": task.name, "units": task.units, "starts": n_starts, "seed": seed,
                  "penalties": settings.to_json(), "version": __version__},
        results={"errors": errors, "defects": (analysis or {}).get("defects"),
                 "verdict": sim.get("verdict"), "max_gap": sim.get("max_gap")},
        dynamics=dynamics)


def _motion(fb: FourBar, closest: Any, verification: Any) -> Any:
    """The coupler poses ``(T, 3)`` the animation shows: the simulated trajectory, or without one the
    analytic motion of the circuit of the first target."""
    traj = getattr(verification, "trajectory", None)
    if traj is not None and traj.steps:
        return traj.coupler_pose
    from .fourbar import configuration, loops

    lp = loops(fb)
    k = int(closest.circuit[0]) if len(closest.circuit) else -1  # (indices into lp: see _stages)
    if not 0 <= k < len(lp):
        return closest.pose  # no motion to show: the closest poses, as they are
    phi, sig = lp[k].crank(np.linspace(0.0, 1.0, 200, endpoint=False))
    return configuration(fb, phi, sig).pose


def _published(task: Task) -> dict[str, Any] | None:
    """The published linkage of the task measured the same way (closest poses, same metric)."""
    from .synthesis import pose_errors

    fb = task.published_solution
    if fb is None:
        return None
    cp = closest_poses(fb, task.poses, task.metric)
    from .circuits import assembly

    out: dict[str, Any] = {"fourbar": fb.to_json(), "grashof": str(grashof(fb)),
                           "errors": pose_errors(task.poses, cp).to_json() if cp.assembled else None,
                           "assembly": assembly(fb, cp).to_json()}
    if cp.assembled:
        from . import circuits

        a = circuits.analyse(fb, task, cp).to_json()
        out["defects"] = a.get("defects")
        out["transmission_angle_deg"] = [c.get("transmission_angle_deg") for c in a.get("closest", [])]
    return out
