"""``report.html``: the page's geometry against the four-bar's motion, the page itself in a real headless
browser (Chromium driven by Playwright), ``fourbar view`` and the batch's ``index.html``.

Two real runs (module fixture, few starts): the built-in ``hsieh2017-9`` (a non-Grashof linkage: one
circuit, the crank rocks between two dead points, both assembly signs) and ``figure3-5`` (a
crank-rocker with a circuit defect: two circuits, one per sign, targets on both). In the browser the
page is loaded from file:// and must make no request but its own, log no console error, put the coupler
exactly at each target's closest pose (DOM coordinates against ``report.json``, within
:data:`POSE_TOL` of the linkage's size) both by a click on the target's row and by the crank-angle
slider, advance its frame when played, and draw something.

The browser tests skip only where no Chromium (or no Playwright) can be found, and saying so; with
the environment variable ``CI`` set they fail instead.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fourbars import TYPES, random_fourbar

from pipeline.batch import run_batch
from pipeline.circuits import analyse
from pipeline.cli import main
from pipeline.executors import SerialExecutor
from pipeline.fourbar import FourBar, configuration, loops, pins_of_pose
from pipeline.html import (
    MAX_PAGE_BYTES,
    PAGE_EXTENT,
    PAGE_FILE,
    crank_state,
    driven,
    page_data,
    render,
    slider_range,
    unwrap_into,
    working_range,
    write_index,
    write_page,
)
from pipeline.plots import outline
from pipeline.runner import RunOutcome, execute
from pipeline.se2 import apply, wrap
from pipeline.task import builtin_task_path, load_fourbar, load_task, task_from_json

#: The page must place the coupler within this fraction of the linkage's size of the closest pose.
POSE_TOL = 1e-6
#: Geometry computed here and by the page module agree to rounding (fraction of the size).
ROUND_TOL = 1e-9
#: Starts of the module's runs (a page needs a result, not the best one).
STARTS = 4
TASKS = ("hsieh2017-9", "figure3-5")
#: Chromium's switches for a headless run without any network of its own.
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
#: A screenshot is not blank when it has at least this many distinct colours.
MIN_COLOURS = 50


# --- fixtures ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, RunOutcome]:
    out = tmp_path_factory.mktemp("runs")
    return {name: execute(builtin_task_path(name), out=out, starts=STARTS, seed=0, executor=SerialExecutor())
            for name in TASKS}


def _report(run: RunOutcome) -> dict[str, Any]:
    return json.loads((Path(run.run_dir) / "report.json").read_text(encoding="utf-8"))


def _embedded(text: str) -> dict[str, Any]:
    m = re.search(r'<script type="application/json" id="fourbar-data">(.*?)</script>', text, re.S)
    assert m, "the data block is missing"
    return json.loads(m.group(1))


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def need_browser() -> tuple[str, Any]:
    """Chromium's path and Playwright's ``sync_playwright``; skips the test where either is missing,
    saying which, and fails instead when the environment variable ``CI`` is set."""
    exe = _chromium()
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        sync_playwright = None
    if exe is None or sync_playwright is None:
        why = "no Chromium on PATH" if exe is None else "Playwright is not installed"
        if os.environ.get("CI"):
            pytest.fail(f"the browser tests need Chromium and Playwright under CI: {why}")
        pytest.skip(f"no headless browser here ({why}; apt-get install chromium, pip install playwright)")
    return exe, sync_playwright


def test_no_browser_skips_but_fails_under_ci(monkeypatch):
    monkeypatch.setattr(shutil, "which", lambda name: None)
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match="no Chromium"):
        need_browser()
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="under CI"):
        need_browser()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """A headless Chromium context (fresh profile); skips (fails under CI) where there is none."""
    exe, sync_playwright = need_browser()
    profile = tempfile.mkdtemp(prefix="fourbar-chromium-")
    try:
        with sync_playwright() as p:
            ctx = p.chromium.launch_persistent_context(profile, executable_path=exe, headless=True,
                                                       args=CHROMIUM_ARGS,
                                                       viewport={"width": 1280, "height": 1000})
            try:
                yield ctx
            finally:
                ctx.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)


class Opened:
    """A page loaded from file://, with every console error, page error and request it made."""

    def __init__(self, ctx: Any, path: str | Path) -> None:
        self.url = Path(path).resolve().as_uri()
        self.errors: list[str] = []
        self.requests: list[str] = []
        self.page = ctx.new_page()
        self.page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.on("request", lambda r: self.requests.append(r.url))
        self.page.goto(self.url)
        self.page.wait_for_load_state("load")
        frame = self.page.evaluate(
            "JSON.parse(document.getElementById('fourbar-data').textContent).view.frame")
        self.center, self.scale = np.asarray(frame["center"], dtype=float), float(frame["scale"])

    def world(self, page_xy: np.ndarray) -> np.ndarray:
        """Page-frame coordinates of the drawing (``view.frame``) back in the world."""
        return np.asarray(page_xy, dtype=float) / self.scale + self.center

    def points(self, selector: str) -> np.ndarray:
        """The ``points`` of an SVG element, in world coordinates."""
        text = self.page.get_attribute(selector, "points")
        assert text, f"{selector} has no points"
        return self.world(np.array([[float(v) for v in p.split(",")] for p in text.split()]))

    def end(self, selector: str) -> np.ndarray:
        """The second end (``x2``, ``y2``) of an SVG line, in world coordinates."""
        return self.world(np.array([float(self.page.get_attribute(selector, k)) for k in ("x2", "y2")]))

    def set_crank(self, deg: float, sign: float) -> None:
        self.page.click("#sign-minus" if sign < 0 else "#sign-plus")
        self.page.evaluate("([v]) => { const s = document.getElementById('crank'); s.value = String(v); "
                           "s.dispatchEvent(new Event('input', {bubbles: true})); }", [deg])

    def close(self) -> None:
        self.page.close()


@pytest.fixture
def opened(browser: Any) -> Iterator[Any]:
    pages: list[Opened] = []

    def open_(path: str | Path) -> Opened:
        pages.append(Opened(browser, path))
        return pages[-1]

    yield open_
    for p in pages:
        p.close()


def _coupler_of(fb: FourBar, pose: Any) -> np.ndarray:
    """The coupler triangle the page draws: moving pivot a, moving pivot b, coupler origin ``(3, 2)``."""
    a, b = pins_of_pose(fb, np.asarray(pose, dtype=float))
    return np.array([[a.real, a.imag], [b.real, b.imag], list(np.asarray(pose)[:2])])


# --- geometry (no browser) --------------------------------------------------------------------------
@pytest.mark.parametrize("kind", TYPES, ids=str)
def test_crank_state_inverts_the_motion_at_either_pivot(kind):
    rng = np.random.default_rng(3)
    for _ in range(5):
        fb = random_fourbar(rng, kind)
        for lp in loops(fb):
            phi, sig = lp.crank(rng.uniform(0, 1, 40))
            cfg = configuration(fb, phi, sig)
            poses = cfg.pose[cfg.valid]
            ang, sign = crank_state(fb, poses)
            np.testing.assert_allclose(np.cos(ang - phi[cfg.valid]), 1.0, atol=1e-12)
            assert np.all(sign[np.abs(sig[cfg.valid]) > 0] == sig[cfg.valid])
            # driven at B0: the same poses from the other dyad's angle and sign
            dfb = driven(fb, "B0")
            psi, s2 = crank_state(dfb, poses)
            again = configuration(dfb, psi, s2).pose
            scale = fb.size
            np.testing.assert_allclose(again[:, :2], poses[:, :2], atol=1e-7 * scale)
            np.testing.assert_allclose(wrap(again[:, 2] - poses[:, 2]), 0.0, atol=1e-7)
            # B0's crank angle is the angle of B0 → b, measured directly
            b = apply(poses, fb.coupler[1])
            direct = np.arctan2(b[:, 1] - fb.ground[1, 1], b[:, 0] - fb.ground[1, 0])
            np.testing.assert_allclose(wrap(psi - direct), 0.0, atol=1e-12)


@pytest.mark.parametrize("kind", TYPES, ids=str)
def test_slider_range_holds_every_assembling_angle_and_marks_them(kind):
    rng = np.random.default_rng(5)
    for _ in range(6):
        fb = random_fourbar(rng, kind)
        lo, hi, assembles = slider_range(fb, None)
        assert 0 < hi - lo <= 2 * math.pi + 1e-12
        phi = np.linspace(-math.pi, math.pi, 7201)
        ok = configuration(fb, phi, 1.0).valid
        u = unwrap_into(phi, lo)
        assert np.all((u[ok] >= lo - 1e-9) & (u[ok] <= hi + 1e-9)), "an assembling angle is off the slider"
        inside = np.zeros(len(u), dtype=bool)
        for a, b in assembles:
            assert lo - 1e-9 <= a < b <= hi + 1e-9
            inside |= (u >= a) & (u <= b)
        edge = np.min(np.abs(u[:, None] - np.array(assembles).reshape(1, -1)), axis=1) < 1e-6
        assert np.array_equal(inside[~edge], ok[~edge]), "the marked intervals are not where it assembles"


def test_working_range_is_the_drivable_key_or_the_span_of_the_closest_poses():
    rng = np.random.default_rng(11)
    fb = random_fourbar(rng, TYPES[0])  # a crank-rocker: the crank turns fully
    assert loops(fb)[0].kind == "full"
    deg = np.array([170.0, -170.0, 175.0, -178.0])
    angles, circuits = np.radians(deg), np.zeros(4, dtype=int)
    a, b, src = working_range({}, fb, angles, circuits)
    assert src == "closest poses"
    assert math.isclose(b - a, math.radians(20.0)) and math.isclose(math.degrees(wrap(a)), 170.0)
    for key in ({"drivable": None}, {"drivable": {}}, {"drivable": {"working_range_deg": None}}):
        assert working_range(key, fb, angles, circuits)[2] == "closest poses"
    a, b, src = working_range({"drivable": {"working_range_deg": [250.0, 10.0]}}, fb, angles, circuits)
    assert src == "drivable" and math.isclose(a, math.radians(250.0)) and math.isclose(b, math.radians(10.0))
    # a rocking crank: the span inside the crank interval, whatever the wrapping of the angles
    nf = random_fourbar(rng, TYPES[-1])
    lp = loops(nf)[0]
    inside = lp.start + np.array([-0.9, 0.2, 0.5]) * lp.half
    a, b, _ = working_range({}, nf, wrap(inside), np.zeros(3, dtype=int))
    assert math.isclose(b - a, 1.4 * lp.half, rel_tol=1e-12)


def test_page_data_tolerates_a_run_without_a_linkage(runs):
    task = load_task(Path(runs["hsieh2017-9"].run_dir) / "task.json")
    report = {**_report(runs["hsieh2017-9"]), "closest": None, "simulation": None, "status": "failed"}
    view = page_data(report, task, None)
    assert view["fourbar"] is None and view["closest"] == [] and view["frames"] is None
    text = render(report, view)
    assert "failed" in text and _embedded(text)["view"]["fourbar"] is None


# --- the page of a real run (no browser) -------------------------------------------------------------
@pytest.mark.parametrize("name", TASKS)
def test_every_run_has_a_small_self_contained_page(runs, name):
    run = runs[name]
    report = _report(run)
    page = Path(run.run_dir) / PAGE_FILE
    assert report["files"]["html"] == PAGE_FILE and page.is_file()
    assert report["timings"]["html"] > 0
    assert page.stat().st_size <= MAX_PAGE_BYTES
    text = page.read_text(encoding="utf-8")
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", text), "a link to the network"
    assert "<link" not in text and "@import" not in text and "url(" not in text
    data = _embedded(text)
    # the page embeds the report as it stood before the page was written: the page's own time and the
    # whole run's (which holds the page's) are added to report.json after
    timings = dict(report["timings"])
    timings.pop("html")
    embedded = dict(data["report"]["timings"])
    assert embedded.pop("total") <= timings.pop("total")
    assert {**data["report"], "timings": embedded} == {**report, "timings": timings}, \
        "the page embeds the run's report"
    # the closest poses the page jumps to are the report's, exactly
    assert [c["pose"] for c in data["view"]["closest"]] == [c["pose"] for c in report["closest"]]


def test_the_embedded_json_cannot_end_its_script(runs, tmp_path):
    run = runs["hsieh2017-9"]
    task = load_task(Path(run.run_dir) / "task.json")
    fb = load_fourbar(Path(run.run_dir) / "fourbar.json")
    evil = "</script><script>alert(1)</script> & <!--"
    report = {**_report(run), "task": {**_report(run)["task"], "name": evil}, "reasons": [evil]}
    path = tmp_path / PAGE_FILE
    write_page(path, report, task, fb)
    text = path.read_text(encoding="utf-8")
    assert text.lower().count("</script") == 2, "only the two script elements end a script"
    assert "<!--" not in text
    assert _embedded(text)["report"]["task"]["name"] == evil


def test_published_linkage_is_drawn_beside_ours(runs):
    text = (Path(runs["hsieh2017-9"].run_dir) / PAGE_FILE).read_text(encoding="utf-8")
    assert 'id="pub-scene"' in text and 'id="pub-coupler"' in text
    view = _embedded(text)["view"]
    task = load_task(Path(runs["hsieh2017-9"].run_dir) / "task.json")
    assert view["published"]["fourbar"] == task.published_solution.to_json()
    assert len(view["published"]["closest"]) == len(task.poses)


def test_the_page_marks_the_driven_pivot_and_the_working_range(runs, tmp_path):
    run = runs["hsieh2017-9"]
    task = load_task(Path(run.run_dir) / "task.json")
    fb = load_fourbar(Path(run.run_dir) / "fourbar.json")
    report = _report(run)
    text = (Path(run.run_dir) / PAGE_FILE).read_text(encoding="utf-8")
    assert re.search(r'class="pivot driven" id="pivot-A0"', text) and 'id="working-range"' in text
    report_b0 = {**report, "driver": {"pivot": "B0"}, "drivable": {"working_range_deg": [100.0, 160.0]}}
    view = page_data(report_b0, task, fb)
    assert view["pivot"] == "B0" and view["working"]["source"] == "drivable"
    text = render(report_b0, view)
    assert re.search(r'class="pivot driven" id="pivot-B0"', text)
    d = re.search(r'id="working-range" class="working" d="M([^"]+)"', text).group(1)
    nums = [float(v) for v in re.findall(r"-?[\d.]+(?:e-?\d+)?", d)]
    frame = _embedded(text)["view"]["frame"]  # the drawing is in the page frame
    to_world = lambda xy: np.asarray(xy) / frame["scale"] + frame["center"]  # noqa: E731
    nums = [*to_world(nums[:2]), *to_world(nums[2:4]), *to_world(nums[-2:])]
    B0 = fb.ground[1]
    np.testing.assert_allclose(nums[:2], B0, atol=1e-8 * fb.size)  # the sector is centred on B0 ...
    start, end = np.array(nums[2:4]), np.array(nums[-2:])  # ... from 100° to 160° of B0's link
    for p, ang in ((start, 100.0), (end, 160.0)):
        np.testing.assert_allclose(p, B0 + fb.follower * np.array([math.cos(math.radians(ang)),
                                                                   math.sin(math.radians(ang))]),
                                   atol=1e-8 * fb.size)
    # the arc runs the way of the motion: 60° counter-clockwise (small arc, positive sweep); from 250°
    # back to 10° it is 240° clockwise (large arc, negative sweep)
    for rng_deg, flags in (([100.0, 160.0], "0 1"), ([250.0, 10.0], "1 0")):
        rep = {**report_b0, "drivable": {"working_range_deg": rng_deg}}
        page = render(rep, page_data(rep, task, fb))
        d = re.search(r'id="working-range" class="working" d="([^"]+)"', page)
        assert re.search(rf"A[^ ]+ 0 {flags} ", d.group(1)), d.group(1)
    # a range unwrapped past a turn reads from within ±180°, in the table and the sector's tooltip alike
    rep = {**report_b0, "drivable": {"working_range_deg": [380.0, 700.0]}}
    page = render(rep, page_data(rep, task, fb))
    assert page.count("20.0° → 340.0°") == 2 and "380.0" not in page.split("<script")[0]


# --- in the browser ---------------------------------------------------------------------------------
@pytest.mark.parametrize("name", TASKS)
def test_page_loads_offline_without_errors_and_draws(runs, opened, name, tmp_path):
    page = Path(runs[name].run_dir) / PAGE_FILE
    o = opened(page)
    assert o.errors == []
    assert o.requests == [o.url], "the page must fetch nothing but itself"
    shot = tmp_path / "shot.png"
    o.page.screenshot(path=str(shot), full_page=True)
    from PIL import Image

    img = np.asarray(Image.open(shot).convert("RGB")).astype(np.int64)
    colours = len(np.unique((img[..., 0] << 16) | (img[..., 1] << 8) | img[..., 2]))
    assert colours >= MIN_COLOURS, f"the screenshot looks blank ({colours} colours)"
    assert o.page.get_attribute("#scene .linkage", "visibility") == "visible"
    assert o.page.inner_text("#status") == _report(runs[name])["status"]


@pytest.mark.parametrize("name", TASKS)
def test_clicking_a_row_puts_the_coupler_at_the_closest_pose(runs, opened, name):
    report = _report(runs[name])
    fb = FourBar.from_json(report["fourbar"])
    task = load_task(Path(runs[name].run_dir) / "task.json")
    o = opened(Path(runs[name].run_dir) / PAGE_FILE)
    shape = outline(task)
    for j, c in enumerate(report["closest"]):
        o.page.click(f'#targets tbody tr[data-target="{j}"]')
        assert "selected" in (o.page.get_attribute(f'#targets tbody tr[data-target="{j}"]', "class") or "")
        np.testing.assert_allclose(o.points("#coupler"), _coupler_of(fb, c["pose"]), rtol=0,
                                   atol=POSE_TOL * fb.size)
        np.testing.assert_allclose(o.points("#body"), apply(np.asarray(c["pose"]), shape), rtol=0,
                                   atol=POSE_TOL * fb.size)
        np.testing.assert_allclose(o.end("#link-a"), _coupler_of(fb, c["pose"])[0], rtol=0,
                                   atol=POSE_TOL * fb.size)
    assert o.errors == []


@pytest.mark.parametrize("name", TASKS)
def test_the_slider_puts_the_coupler_at_each_closest_pose(runs, opened, name):
    """The crank angle and assembly sign of ``report.json`` put on the slider give the closest pose
    (the page computes it analytically; no simulated frame is used)."""
    report = _report(runs[name])
    fb = FourBar.from_json(report["fourbar"])
    o = opened(Path(runs[name].run_dir) / PAGE_FILE)
    lo = float(o.page.get_attribute("#crank", "min"))
    worst = 0.0
    for c in report["closest"]:
        deg = lo + (c["crank_angle_deg"] - lo) % 360.0
        o.set_crank(deg, c["sigma"])
        err = np.max(np.abs(o.points("#coupler") - _coupler_of(fb, c["pose"])))
        worst = max(worst, err)
    assert worst <= POSE_TOL * fb.size, f"slider pose off by {worst:.3g}"
    # the other assembly sign at the same angle is another pose (the test can fail)
    c = report["closest"][0]
    o.set_crank(lo + (c["crank_angle_deg"] - lo) % 360.0, -c["sigma"])
    assert np.max(np.abs(o.points("#coupler") - _coupler_of(fb, c["pose"]))) > 100 * POSE_TOL * fb.size
    assert o.errors == []


def test_a_page_driven_at_b0_places_the_closest_poses_too(runs, opened, tmp_path):
    run = runs["figure3-5"]
    task = load_task(Path(run.run_dir) / "task.json")
    fb = load_fourbar(Path(run.run_dir) / "fourbar.json")
    report = {**_report(run), "driver": {"pivot": "B0"}}
    path = tmp_path / PAGE_FILE
    write_page(path, report, task, fb)  # no trajectory: the analytic motion plays
    o = opened(path)
    lo = float(o.page.get_attribute("#crank", "min"))
    A0, B0 = (complex(*p) for p in fb.ground)
    for j, c in enumerate(report["closest"]):
        a, b = pins_of_pose(fb, np.asarray(c["pose"]))
        psi = math.degrees(np.angle(b - B0))  # B0's crank angle and the sign of A about B → A0
        sign = 1.0 if np.imag(np.conj(A0 - b) * (a - b)) >= 0 else -1.0
        o.set_crank(lo + (psi - lo) % 360.0, sign)
        np.testing.assert_allclose(o.points("#coupler"), _coupler_of(fb, c["pose"]), rtol=0,
                                   atol=POSE_TOL * fb.size)
        o.page.click(f'#targets tbody tr[data-target="{j}"]')
        np.testing.assert_allclose(o.points("#coupler"), _coupler_of(fb, c["pose"]), rtol=0,
                                   atol=POSE_TOL * fb.size)
    assert "B0" in o.page.inner_text("#crank-readout")
    assert o.errors == [] and o.requests == [o.url]


@pytest.mark.parametrize("kind", TYPES, ids=str)
def test_the_slider_and_rows_are_exact_for_every_grashof_type(opened, tmp_path, kind):
    """A four-bar of each Grashof type (one or two circuits; a crank that turns fully or rocks on one
    or two intervals), targets near its motion on every circuit, the report's ``closest`` from
    :func:`pipeline.circuits.analyse`: the slider at each closest pose's crank angle and sign, and a
    click on its row, both give that pose."""
    rng = np.random.default_rng(17)
    fb = random_fourbar(rng, kind)
    poses = []
    for lp in loops(fb):
        phi, sig = lp.crank(np.array([0.1, 0.35, 0.6, 0.85]))
        cfg = configuration(fb, phi, sig)
        poses += cfg.pose[cfg.valid].tolist()
    targets = np.asarray(poses) + rng.normal(scale=0.01 * fb.size, size=(len(poses), 3))
    task = task_from_json({"name": f"random {kind}", "poses": targets.tolist()})
    a = analyse(fb, task).to_json()
    report = {"task": {"name": task.name}, "status": "inconclusive", "reasons": ["not simulated"],
              "fourbar": fb.to_json(), "closest": a["closest"], "defects": a["defects"],
              "grashof": a["grashof"], "lengths": a["lengths"], "folding": a["folding"]}
    path = tmp_path / PAGE_FILE
    write_page(path, report, task, fb)
    o = opened(path)
    lo = float(o.page.get_attribute("#crank", "min"))
    hi = float(o.page.get_attribute("#crank", "max"))
    assert hi - lo <= 360.0 + 1e-9
    for j, c in enumerate(a["closest"]):
        deg = lo + (c["crank_angle_deg"] - lo) % 360.0
        assert deg <= hi + 1e-6, "a closest pose is off the slider"
        o.set_crank(deg, c["sigma"])
        np.testing.assert_allclose(o.points("#coupler"), _coupler_of(fb, c["pose"]), rtol=0,
                                   atol=POSE_TOL * fb.size)
        o.page.click(f'#targets tbody tr[data-target="{j}"]')
        np.testing.assert_allclose(o.points("#coupler"), _coupler_of(fb, c["pose"]), rtol=0,
                                   atol=POSE_TOL * fb.size)
    assert o.errors == [] and o.requests == [o.url]


@pytest.mark.parametrize("name", TASKS)
def test_play_advances_the_frame_and_pause_stops_it(runs, opened, name):
    o = opened(Path(runs[name].run_dir) / PAGE_FILE)
    first = o.points("#coupler")
    o.page.click("#play")
    o.page.wait_for_function("Number(document.getElementById('scene').getAttribute('data-frame')) > 2")
    o.page.click("#play")  # pause
    k = int(o.page.get_attribute("#scene", "data-frame"))
    moved = o.points("#coupler")
    assert np.max(np.abs(moved - first)) > 0, "playing did not move the linkage"
    o.page.wait_for_timeout(300)
    assert int(o.page.get_attribute("#scene", "data-frame")) == k, "pause did not stop"
    # the frame shown is the simulated pose of that frame
    view = _embedded((Path(runs[name].run_dir) / PAGE_FILE).read_text(encoding="utf-8"))["view"]
    fb = FourBar.from_json(view["fourbar"])
    assert view["frames"]["source"] == "MuJoCo"
    np.testing.assert_allclose(moved, _coupler_of(fb, view["frames"]["pose"][k]), rtol=0,
                               atol=1e-12 * fb.size)
    assert o.errors == []


def test_hovering_a_target_highlights_its_row(runs, opened):
    o = opened(Path(runs["hsieh2017-9"].run_dir) / PAGE_FILE)
    o.page.hover('#scene polygon.target[data-target="4"]')
    assert "hover" in (o.page.get_attribute('#targets tbody tr[data-target="4"]', "class") or "")
    assert "hover" not in (o.page.get_attribute('#targets tbody tr[data-target="3"]', "class") or "")
    o.page.click('#scene polygon.target[data-target="4"]')
    assert "selected" in (o.page.get_attribute('#targets tbody tr[data-target="4"]', "class") or "")


def test_a_page_without_a_linkage_has_no_error(runs, opened, tmp_path):
    task = load_task(Path(runs["hsieh2017-9"].run_dir) / "task.json")
    report = {**_report(runs["hsieh2017-9"]), "closest": None, "simulation": None, "status": "failed",
              "reasons": ["the synthesized four-bar does not assemble"]}
    path = tmp_path / PAGE_FILE
    write_page(path, report, task, None)
    o = opened(path)
    assert o.errors == [] and o.requests == [o.url]
    assert o.page.is_disabled("#play") and o.page.is_disabled("#crank")


# --- fourbar view, batch index -----------------------------------------------------------------------
def _cli(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


def test_view_prints_or_opens_the_page(runs, monkeypatch):
    run_dir = Path(runs["hsieh2017-9"].run_dir)
    page = (run_dir / PAGE_FILE).resolve()
    for arg in (run_dir, run_dir / "report.json", page):
        assert _cli(["view", str(arg), "--no-open"]) == (0, f"{page}\n", "")
    opened_urls: list[str] = []
    monkeypatch.setattr("webbrowser.open", lambda url: opened_urls.append(url) or True)
    assert _cli(["view", str(run_dir)]) == (0, "", "")
    assert opened_urls == [page.as_uri()]


def test_view_bad_paths_exit_2_with_one_line(tmp_path):
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "report.json").write_text("{}")
    (tmp_path / "notes.txt").write_text("x")
    for arg, field in ((tmp_path / "missing", "does not exist"), (tmp_path / "old", "has no report.html"),
                       (tmp_path / "old" / "report.json", "has no report.html"),
                       (tmp_path / "notes.txt", "neither a run directory")):
        code, out, err = _cli(["view", str(arg), "--no-open"])
        assert code == 2 and out == "" and len(err.strip().splitlines()) == 1 and field in err, err


def _fake_execute(task, *, out, starts, seed, penalties, executor, progress):
    """A fast stand-in for the runner that writes a run directory with a page."""
    t = task if not isinstance(task, str) else load_task(task)
    run_dir = Path(out) / f"run-{t.name}"
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / PAGE_FILE).write_text("<!DOCTYPE html><title>x</title>")
    report = {"task": {"name": t.name}, "status": "defect", "exit_code": 1, "reasons": ["branch defect"],
              "errors": {"position_rms": 0.5, "position_max": 1.0, "angle_max_deg": 2.0, "metric_rms": 0.4},
              "defects": {"circuit": False, "branch": True, "order": False}, "grashof": "crank-rocker",
              "simulation": {"verdict": "defect"}}
    return RunOutcome(run_dir=str(run_dir), report=report, exit_code=1)


def test_view_opens_a_batch_index_and_points_at_run_directories(runs, tmp_path):
    out = Path(runs["hsieh2017-9"].run_dir).parent  # the folder that holds the module's runs
    code, _, err = _cli(["view", str(out), "--no-open"])
    assert code == 2 and "it holds run directories" in err and len(err.strip().splitlines()) == 1
    write_index(out / "index.html", [])
    assert _cli(["view", str(out), "--no-open"]) == (0, f"{(out / 'index.html').resolve()}\n", "")
    # the index itself, as the top-level help names it (it was refused: "neither a run directory …")
    index = (out / "index.html").resolve()
    assert _cli(["view", str(out / "index.html"), "--no-open"]) == (0, f"{index}\n", "")


def test_batch_writes_an_index_linking_every_run(tmp_path):
    tasks = []
    for k, name in enumerate(("one", "two")):
        p = tmp_path / f"{name}.json"
        p.write_text(json.dumps({"name": name, "poses": [[0, 0, 0], [1, k, 0.2], [2, 1, 0.4]]}))
        tasks.append(str(p))
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    out = tmp_path / "out"
    result = run_batch([*tasks, str(bad)], out=str(out), executor=SerialExecutor(), execute=_fake_execute)
    index = Path(result.index_path)
    assert index == out / "index.html" and result.to_json()["index"] == str(index)
    text = index.read_text(encoding="utf-8")
    links = re.findall(r'<a href="([^"]+)">([^<]+)</a>', text)
    assert sorted(name for _, name in links) == ["one", "two"]
    for href, _ in links:
        assert not os.path.isabs(href) and (out / href).is_file()
    assert text.count("<tr>") == 1 + 3, "a header and one row per task, the bad one included"
    assert "bad input" in text and "branch defect" in text


def test_a_second_batch_into_the_folder_keeps_the_first_one_s_runs_in_the_index(tmp_path):
    """The index lists the latest batch first, then every earlier batch of the folder (from its CSV),
    each task still linked to its run's page (a second batch used to replace the index and hide the
    first's runs)."""
    import time

    out = tmp_path / "out"
    names = (("one", "two"), ("three",))
    for batch in names:
        tasks = []
        for k, name in enumerate(batch):
            p = tmp_path / f"{name}.json"
            p.write_text(json.dumps({"name": name, "poses": [[0, 0, 0], [1, k, 0.2], [2, 1, 0.4]]}))
            tasks.append(str(p))
        result = run_batch(tasks, out=str(out), executor=SerialExecutor(), execute=_fake_execute)
        time.sleep(1.1)  # (the CSV's name holds the second)
    text = Path(result.index_path).read_text(encoding="utf-8")
    links = re.findall(r'<a href="([^"]+)">([^<]+)</a>', text)
    assert [name for _, name in links] == ["three", "one", "two"]
    assert all((out / href).is_file() for href, _ in links)
    assert text.count("<h2>batch ") == 1 and "1 earlier batch(es)" in text
    assert 'id="runs"' in text and 'id="runs-1"' in text


def test_write_index_escapes_and_skips_missing_pages(tmp_path):
    path = write_index(tmp_path / "index.html", [{"name": "<b>x</b>", "status": "error", "run_dir": "",
                                                  "reason": "a & b"}])
    text = Path(path).read_text(encoding="utf-8")
    assert "&lt;b&gt;x&lt;/b&gt;" in text and "a &amp; b" in text and "<a href" not in text


@pytest.mark.parametrize("scale, offset", [(1e-5, 0.0), (1.0, 1e7), (1e4, -3e6), (1e7, 0.0)],
                         ids=["tiny", "far", "huge", "beyond-1e9"])
def test_a_linkage_of_any_size_and_place_is_drawn_in_the_page_frame(runs, opened, tmp_path, scale, offset):
    """The Hsieh run moved and scaled (a linkage 1e-5 wide, one 1e7 from the origin: map coordinates):
    the SVG's numbers stay near the page frame's 1000 (browsers draw in single precision: the tiny
    drawing was empty, the far one a staircase), and the moving coupler is still exactly at each
    target's closest pose. A synthesized four-bar beyond the 1e9 of a user's file is drawn too (the
    page re-read it as a file: the run ended as bad input)."""
    run = runs["hsieh2017-9"]
    report = _report(run)
    task = load_task(Path(run.run_dir) / "task.json")
    fb = FourBar.from_json(report["fourbar"])
    move = lambda p: np.column_stack([np.asarray(p)[:, :2] * scale + offset, np.asarray(p)[:, 2]])  # noqa: E731
    fb2 = FourBar(ground=fb.ground * scale + offset, coupler=fb.coupler * scale, crank=fb.crank * scale,
                  follower=fb.follower * scale)
    doc = task.to_json()
    doc.pop("published_solution", None)
    task2 = task_from_json({**doc, "poses": move(task.poses).tolist(),
                            "feature_points": (task.metric.points * scale).tolist()})
    report2 = {**report, "fourbar": fb2.to_json(), "published": None,
               "closest": [{**c, "pose": move([c["pose"]])[0].tolist()} for c in report["closest"]]}
    text = render(report2, page_data(report2, task2, fb2))
    svg = "".join(re.findall(r'<svg class="scene".*?</svg>', text, flags=re.S))
    attrs = re.findall(r'(?:points|d|x1|y1|x2|y2|cx|cy|r|viewBox|font-size)="([^"]+)"', svg)
    numbers = [float(v) for a in attrs for v in re.findall(r"-?[\d.]+(?:e[-+]?\d+)?", a)]
    assert numbers and max(abs(v) for v in numbers) < 3 * PAGE_EXTENT
    width = max(float(v) for v in re.search(r'viewBox="[^ ]+ [^ ]+ ([^ ]+) ([^"]+)"', svg).groups())
    assert PAGE_EXTENT <= width <= 1.2 * PAGE_EXTENT  # the drawing spans the frame, at every scale
    page = tmp_path / PAGE_FILE
    page.write_text(text, encoding="utf-8")
    o = opened(page)
    for j, c in enumerate(report2["closest"]):
        o.page.click(f'#targets tbody tr[data-target="{j}"]')
        np.testing.assert_allclose(o.points("#coupler"), _coupler_of(fb2, c["pose"]), rtol=0,
                                   atol=POSE_TOL * fb2.size)
    assert o.errors == []


# --- the crank torque of a task with a dynamics block -------------------------------------------------
@pytest.fixture(scope="module")
def dynamics_run(tmp_path_factory: pytest.TempPathFactory) -> RunOutcome:
    """A real run of the Hsieh task (in millimetres) with the default dynamics block at 60 rpm."""
    base = tmp_path_factory.mktemp("dynamics")
    obj = json.loads(Path(builtin_task_path("hsieh2017-9")).read_text(encoding="utf-8"))
    obj.update(units="mm", dynamics={"rpm": 60})
    path = base / "task.json"
    path.write_text(json.dumps(obj), encoding="utf-8")
    return execute(path, out=base / "runs", starts=STARTS, seed=0, executor=SerialExecutor())


def _csv_torque(run: RunOutcome) -> tuple[np.ndarray, np.ndarray]:
    """Crank angle (degrees, wrapped, as written) and torque of every step of ``dynamics.csv``."""
    import csv

    with open(Path(run.run_dir) / "dynamics.csv", encoding="utf-8", newline="") as fh:
        rows = list(csv.DictReader(fh))
    return (np.array([float(r["crank_angle_deg"]) for r in rows]),
            np.array([float(r["torque_Nm"]) for r in rows]))


def test_torque_data_is_the_sweep_subsampled_and_none_without_one():
    from pipeline.html import MAX_TORQUE_SAMPLES, TORQUE_CHART_PAD, TORQUE_CHART_SIZE, torque_data

    assert torque_data(None) is None
    fake = type("R", (), {})()
    fake.status, fake.rpm = "failed", 60.0
    assert torque_data(fake) is None
    n = 2001
    fake.status = "ok"
    fake.crank_angle = np.linspace(0.3, 0.3 + 2 * np.pi, n)
    fake.torque = np.sin(fake.crank_angle) - 0.2
    fake.power = 2 * np.pi * fake.torque
    fake.torque[7] = np.nan  # a non-finite step is left out
    fake.range = type("W", (), {"sigma": -1.0})()
    d = torque_data(fake)
    assert d is not None and len(d["angle"]) == MAX_TORQUE_SAMPLES
    assert d["sigma"] == -1.0 and all(np.isfinite(d["torque"]))
    assert d["angle"][0] == fake.crank_angle[0] and d["angle"][-1] == fake.crank_angle[-1]
    step = np.max(np.diff(d["angle"]))
    assert math.isclose(d["tolerance"], 2 * step + 1e-9, rel_tol=1e-12)
    W, H = TORQUE_CHART_SIZE
    left, top, right, bottom = TORQUE_CHART_PAD
    assert left <= min(d["x"]) and max(d["x"]) <= W - right
    assert top <= min(d["y"]) and max(d["y"]) <= H - bottom
    # larger torque is higher on the chart (smaller y)
    k_max, k_min = int(np.argmax(d["torque"])), int(np.argmin(d["torque"]))
    assert d["y"][k_max] < d["y"][k_min]


def test_the_page_of_a_dynamics_run_plots_its_torque(dynamics_run, runs):
    report = _report(dynamics_run)
    assert report["dynamics"]["status"] == "ok"
    text = (Path(dynamics_run.run_dir) / PAGE_FILE).read_text(encoding="utf-8")
    view = _embedded(text)["view"]
    deg, torque = _csv_torque(dynamics_run)
    d = view["dynamics"]
    assert len(d["angle"]) == min(len(deg), 720)
    # the embedded samples are the CSV's steps (wrapped the same way), torque to the bit
    wrapped = np.degrees(np.angle(np.exp(1j * np.asarray(d["angle"]))))
    idx = [int(np.argmin(np.abs(deg - w))) for w in wrapped]
    np.testing.assert_allclose(deg[idx], wrapped, atol=1e-9)
    np.testing.assert_array_equal(torque[idx], d["torque"])
    assert 'id="torque-chart"' in text and 'id="dynamics"' in text
    pts = re.search(r'<polyline class="torque" points="([^"]*)"', text).group(1).split()
    assert len(pts) == len(d["angle"])
    assert f'{report["dynamics"]["torque_peak_Nm"]:.4g} N·m' in text
    # a run without a dynamics block has no torque section
    plain = (Path(runs["hsieh2017-9"].run_dir) / PAGE_FILE).read_text(encoding="utf-8")
    assert 'id="dynamics"' not in plain and _embedded(plain)["view"]["dynamics"] is None


def test_a_failed_sweep_shows_its_reason(dynamics_run):
    report = {**_report(dynamics_run), "dynamics": {"status": "failed", "reason": "MuJoCo <refused>"}}
    task = load_task(Path(dynamics_run.run_dir) / "task.json")
    text = render(report, page_data(report, task, FourBar.from_json(report["fourbar"])))
    assert "not computed: MuJoCo &lt;refused&gt;" in text and 'id="torque-chart"' not in text


def test_the_torque_cursor_follows_the_crank(dynamics_run, opened):
    """At each target's closest pose (a click on its row) the page reads out the torque that
    ``dynamics.csv`` has at that crank angle (interpolated between the steps; the page takes its
    nearest embedded sample), and hides the cursor on the other assembly sign."""
    report = _report(dynamics_run)
    deg, torque = _csv_torque(dynamics_run)
    order = np.argsort(deg)
    peak = float(np.max(np.abs(torque)))
    o = opened(Path(dynamics_run.run_dir) / PAGE_FILE)
    lo = float(o.page.get_attribute("#crank", "min"))
    for j, c in enumerate(report["closest"]):
        o.page.click(f'#targets tbody tr[data-target="{j}"]')
        assert o.page.get_attribute("#torque-marker", "visibility") == "visible"
        text = o.page.inner_text("#torque-readout")
        shown = float(re.search(r"torque (\S+) N·m", text).group(1))
        expect = float(np.interp(c["crank_angle_deg"], deg[order], torque[order]))
        assert abs(shown - expect) <= 0.03 * peak, (j, text, expect)
    # the other assembly sign is not the swept motion: no torque there
    c = report["closest"][0]
    o.set_crank(lo + (c["crank_angle_deg"] - lo) % 360.0, -c["sigma"])
    assert o.page.get_attribute("#torque-marker", "visibility") == "hidden"
    assert "the other assembly sign" in o.page.inner_text("#torque-readout")
    # playing moves the cursor along the curve
    o.page.click("#play")
    first = o.page.get_attribute("#torque-marker", "data-sample")
    o.page.wait_for_function(
        "(s) => document.getElementById('torque-marker').getAttribute('data-sample') !== s", arg=first,
        timeout=5000)
    o.page.click("#play")
    assert o.errors == []


@pytest.mark.parametrize("width", [375, 920, 1280])
def test_the_page_fits_its_window_and_its_panels_do_not_overlap(runs, dynamics_run, opened, width):
    """A phone-wide window showed the page 640 px wide (the one-column grid grew to the targets
    table), and from 901 to 1100 px the targets table ran under the Linkage panel: now the page is
    as wide as the window, a wide table scrolls inside its own panel, and no two panels overlap."""
    for run in (runs["hsieh2017-9"], dynamics_run):
        o = opened(Path(run.run_dir) / PAGE_FILE)
        o.page.set_viewport_size({"width": width, "height": 900})
        assert o.page.evaluate("document.documentElement.scrollWidth") <= width
        boxes = o.page.evaluate("""() => Array.from(document.querySelectorAll('main > section')).map(s => {
            const r = s.getBoundingClientRect(); return [s.id, r.left, r.top, r.right, r.bottom]; })""")
        for i, (a, *ra) in enumerate(boxes):
            assert ra[2] <= width + 0.5, (a, ra)
            for b, *rb in boxes[i + 1:]:
                apart = (ra[2] <= rb[0] + 0.5 or rb[2] <= ra[0] + 0.5
                         or ra[3] <= rb[1] + 0.5 or rb[3] <= ra[1] + 0.5)
                assert apart, (width, a, ra, b, rb)
        # what a panel cannot show it scrolls: its content never spills over the panel's edge
        spill = o.page.evaluate("""() => Array.from(document.querySelectorAll('main > section')).filter(s => {
            const r = s.getBoundingClientRect();
            return Array.from(s.querySelectorAll('table, svg')).some(t => {
              const q = t.getBoundingClientRect();
              return getComputedStyle(s).overflowX === 'visible' && q.right > r.right + 0.5; });
          }).map(s => s.id)""")
        assert spill == [], (width, spill)
        assert o.errors == []


def test_space_on_a_target_row_selects_it_without_scrolling_the_page(runs, opened):
    o = opened(Path(runs["hsieh2017-9"].run_dir) / PAGE_FILE)
    row = o.page.locator('#targets tbody tr[data-target="2"]')
    row.focus()
    before = o.page.evaluate("window.scrollY")
    o.page.keyboard.press(" ")
    assert o.page.evaluate("window.scrollY") == before
    assert "target 2" in o.page.inner_text("#frame-readout")
    assert row.inner_text().split()[0] == "2"  # (numbered from 0, as the report and its reasons are)


def test_play_keeps_the_pace_of_its_seconds_whatever_the_display_rate(runs, opened):
    """Each tick advanced by whole frames and dropped the rest of a frame, so at 60 Hz the 720 frames
    took 12 s where the page means 8 (:data:`pipeline.html.PLAY_SECONDS`), and another display rate
    gave another pace; the remainder now carries over."""
    from pipeline.html import PLAY_SECONDS

    o = opened(Path(runs["hsieh2017-9"].run_dir) / PAGE_FILE)
    n = o.page.evaluate("JSON.parse(document.getElementById('fourbar-data').textContent)"
                        ".view.frames.pose.length")
    o.page.click("#play")
    o.page.wait_for_function("Number(document.getElementById('scene').getAttribute('data-frame')) > 0")
    k0, t0 = o.page.evaluate("[Number(document.getElementById('scene').getAttribute('data-frame')), "
                             "performance.now()]")
    o.page.wait_for_timeout(3000)
    k1, t1 = o.page.evaluate("[Number(document.getElementById('scene').getAttribute('data-frame')), "
                             "performance.now()]")
    o.page.click("#play")
    expected = (t1 - t0) / 1000.0 * n / PLAY_SECONDS
    advanced = (k1 - k0) % n
    # (the old pace was 2/3 of this at 60 Hz; the slack absorbs a stall of about half a second)
    assert abs(advanced - expected) <= 0.15 * expected + 15, (advanced, expected)
