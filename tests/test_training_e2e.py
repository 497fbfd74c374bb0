"""The training side end to end in a real browser (issue 8, item 8).

A real `scanguide serve --db` in a subprocess, headless Chromium (software WebGL) on the trainee
desk (/training), each attempt's own 3-D view (a station process per attempt, opened from the
desk's "open the 3-D view in a new tab" link) with its gizmo dragged by the real mouse, the
reports and the comparison, two trainees at once, and the instructor's read-only watch view.

What the browser did is checked against the record: an attempt's 100 Hz samples hold the handle
pose, and the exercise's scripted hand is a pure function of time (seeded), reproduced here
(`Script`), so "nobody but the script moved this handle" is an exact comparison, and a drag is a
departure from it. Screenshots go to artifacts/browser/training_*.png.
"""

from __future__ import annotations

import base64
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

import httpx
import numpy as np
import pytest
from browser_helpers import (
    Camera,
    ViserPage,
    drag_gizmo_arrow,
    free_port,
    image_stats,
    launch_chromium,
    mesh_world_position_in,
    node_message_type,
    quat_to_matrix,
)
from playwright.sync_api import Browser, Frame, Page, ViewportSize, expect, sync_playwright

from app.operators import Operator
from app.runtime import SimulationRunner
from app.training.curriculum import load_plan
from server.viser_hand import HANDLE_NODE
from server.viser_scene import default_camera

REPO = Path(__file__).resolve().parent.parent
ARTIFACTS = REPO / "artifacts" / "browser"
SCANGUIDE = Path(sys.executable).parent / "scanguide"  # the console script of this venv

EXERCISE = "stratus_line"
PLAN = "stratus"
STEP = "hard_fixtures"  # the plan's first step: line ε 0.2 mm, beam ε 0.003 rad
PROBE_NODE = "/bodies/probe"
SCENE_NODES = (HANDLE_NODE, PROBE_NODE)
PROBE_TIP_OFFSET = 0.12  # [m] probe body origin -> probe_tip site, along the beam (up here)

# stratus_line's lateral line: through this point, along world y.
LINE_POINT = np.array([-0.45, -0.11, 0.102])
LINE_DIRECTION = np.array([0.0, 1.0, 0.0])
LINE_EPS = 0.0002  # [m] the step's line tolerance
ON_LINE_SLACK = 1e-4  # [m] beyond it, for 99 % of the guided samples (the hand 15 mm off)
LINE_MAX = 0.5e-3  # [m] the largest excursion (as the 30 mm drag turns the pull across it)

# The trainee's drags in each attempt of test 1: sideways off the line (elevation, +x), back
# along it (-y), then across to the other side (-x). World directions, metres.
DRAGS = (((1.0, 0.0, 0.0), 0.015), ((0.0, 1.0, 0.0), -0.02), ((1.0, 0.0, 0.0), -0.03))
NET_DRAG = np.sum([np.asarray(d) * s for d, s in DRAGS], axis=0)  # (-0.015, -0.02, 0)
DRAG_SLACK = 0.004  # [m] per component of the net drag (the grab's pixel resolution, 3 drags)

# Smaller than test_browser's: software WebGL draws about twice the frames at 60 % of the pixels
# (and a station's view, a trainee's and an instructor's may be drawn at once); a gizmo arrow
# is still ~90 px long, 1 px ~ 1 mm of drag.
VIEWPORT: ViewportSize = {"width": 960, "height": 600}

SCRIPT_TOLERANCE = 1e-9  # [m]: a sample's handle equals the script's pose at its t


def screenshot(page: Page, name: str) -> bytes:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.evaluate("() => new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r)))")
    return page.screenshot(path=str(ARTIFACTS / f"training_{name}.png"), timeout=60_000)


def distance_to_line(points: Any) -> np.ndarray:
    d = np.asarray(points, dtype=float).reshape(-1, 3) - LINE_POINT
    return np.asarray(np.linalg.norm(d - np.outer(d @ LINE_DIRECTION, LINE_DIRECTION), axis=1))


_T0 = time.monotonic()


def mark(what: str) -> None:
    """A progress line with the time since the module was loaded (shown with ``-s``)."""
    print(f"[{time.monotonic() - _T0:7.1f} s] {what}", flush=True)


def wait_until(what: str, timeout: float, poll: Any, interval: float = 0.1) -> Any:
    """Call ``poll()`` until it returns something truthy; fail after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        value = poll()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout} s")
        time.sleep(interval)


# ----- the server and the script -------------------------------------------------------------


@dataclass
class Server:
    proc: subprocess.Popen[bytes]
    api: httpx.Client
    base_url: str
    log: Path

    def get(self, path: str) -> Any:
        response = self.api.get(path)
        assert response.status_code == 200, (path, response.status_code, response.text)
        return response.json()

    def live(self) -> dict[int, dict[str, Any]]:
        return {a["attempt_id"]: a for a in self.get("/api/live")}

    def samples(self, attempt_id: int) -> dict[str, Any]:
        s = self.get(f"/api/attempts/{attempt_id}/samples")
        return {k: (v if k == "fixture_errors" else np.asarray(v)) for k, v in s.items()}

    def attempt_time(self, attempt_id: int) -> float:
        """The running attempt's simulated time [s] (its samples' clock)."""
        return float(self.live()[attempt_id]["time"])

    def wait_attempt_time(self, attempt_id: int, t: float, timeout: float = 30.0) -> float:
        return float(
            wait_until(
                f"attempt {attempt_id} at t = {t:.1f} s",
                timeout,
                lambda: (now := self.attempt_time(attempt_id)) >= t and now,
                interval=0.2,
            )
        )

    def samples_until(self, attempt_id: int, t: float, timeout: float = 10.0) -> dict[str, Any]:
        """The attempt's samples once they reach ``t`` [s] (written in batches, ≤ 0.5 s late)."""
        found: list[dict[str, Any]] = []

        def reached() -> bool:
            s = self.samples(attempt_id)
            found[:] = [s]
            return bool(s["t"].size) and float(s["t"][-1]) >= t

        wait_until(f"samples of attempt {attempt_id} up to t = {t:.2f} s", timeout, reached)
        return found[0]

    def handle(self, attempt_id: int) -> np.ndarray:
        """The attempt's latest recorded handle position [m]."""
        return np.asarray(self.samples(attempt_id)["handle_position"][-1])

    def wait_dropped(
        self,
        attempt_id: int,
        handle: np.ndarray,
        *,
        within: float,
        window: float = 0.3,
        still: float = 2e-5,
        timeout: float = 30.0,
    ) -> dict[str, Any]:
        """The attempt's samples once its handle is within ``within`` [m] of ``handle`` (where a
        drag should have left it) and its tip and handle have stood still for ``window`` s.

        The record, not the page: a page that draws a frame or two a second can show a probe
        that has not moved between two looks while the simulation has moved on; and the
        position, not stillness alone: on a loaded machine the probe rests between two moves
        of one drag.
        """
        found: list[dict[str, Any]] = []

        def dropped() -> bool:
            s = self.samples(attempt_id)
            found[:] = [s]
            if not s["t"].size or np.linalg.norm(s["handle_position"][-1] - handle) > within:
                return False
            recent = s["t"] > s["t"][-1] - window
            if recent.sum() < window * 80:  # 100 Hz, some to spare
                return False
            tail = np.hstack([s["tip_position"][recent], s["handle_position"][recent]])
            return float(np.ptp(tail, axis=0).max()) < still

        try:
            wait_until(f"attempt {attempt_id}: dropped", timeout, dropped, interval=0.2)
        except AssertionError:
            last = found[0]["handle_position"][-1] if found else None
            raise AssertionError(f"the handle is at {last}, not still near {handle}") from None
        return found[0]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path_factory.mktemp("training_e2e")
    log = tmp / "server.log"
    view_port = free_port()
    api_port = free_port()
    while api_port == view_port:
        api_port = free_port()
    # PYTHONPATH: test this checkout's app/ and server/, whatever an editable install maps.
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
    }
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [str(SCANGUIDE), "serve", "--exercise", EXERCISE, "--db", str(tmp / "training.db")]
            + ["--port", str(view_port), "--api-port", str(api_port)],
            stdout=out,
            stderr=subprocess.STDOUT,
            cwd=REPO,
            env=env,
        )
    base_url = f"http://127.0.0.1:{api_port}"
    api = httpx.Client(
        base_url=base_url, timeout=30.0, headers={"X-Scanguide-Session": "training-e2e"}
    )
    try:

        def healthy() -> bool:
            assert proc.poll() is None, f"scanguide serve exited:\n{log.read_text()}"
            try:
                response = api.get("/api/health")
            except httpx.TransportError:
                return False
            return response.status_code == 200 and response.json()["status"] == "ok"

        wait_until("scanguide serve healthy", 60.0, healthy)
        yield Server(proc, api, base_url, log)
    finally:
        api.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)  # aborts running attempts, stops the stations
            try:
                proc.wait(timeout=30.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        shutil.copyfile(log, ARTIFACTS / "training_server.log")


@dataclass(frozen=True)
class Script:
    """The exercise's scripted hand, reproduced in this process (a pure function of t)."""

    operator: Operator
    duration: float  # [s]: sweep, pushes and hold; then it holds still (with tremor)

    def handle(self, t: np.ndarray) -> np.ndarray:
        return np.array([self.operator.handle_pose(float(ti)).position for ti in t])

    def departure(self, samples: dict[str, Any]) -> np.ndarray:
        """Per sample, how far its handle is from where the script would have put it [m]."""
        return np.asarray(
            np.linalg.norm(samples["handle_position"] - self.handle(samples["t"]), axis=1)
        )


@pytest.fixture(scope="module")
def script() -> Script:
    session = SimulationRunner.new_session(EXERCISE, load_plan(PLAN).step(STEP).overrides)
    assert session.operator is not None
    return Script(session.operator, float(session.duration))


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    with sync_playwright() as playwright:
        chromium = launch_chromium(playwright)
        try:
            yield chromium
        finally:
            chromium.close()


# ----- the trainee desk ----------------------------------------------------------------------


@dataclass
class Running:
    attempt_id: int
    view_url: str
    guided: bool


class Desk:
    """A trainee at /training in a browser context of their own."""

    def __init__(self, browser: Browser, server: Server, name: str) -> None:
        self.server = server
        self.context = browser.new_context(viewport=VIEWPORT)
        self.page = self.context.new_page()
        self.page.set_default_timeout(60_000)
        self.page.goto(f"{server.base_url}/training", wait_until="domcontentloaded")
        self.page.locator("#step option").first.wait_for(state="attached")  # the plan loaded
        self.page.fill("#name", name)
        self.page.click("#enter")
        self.page.locator("#me").wait_for(state="visible")
        assert self.page.text_content("#me-name") == name
        self.page.wait_for_url("**/training?trainee=*")
        self.trainee_id = int(parse_qs(urlsplit(self.page.url).query)["trainee"][0])
        assert self.page.get_attribute("#me-progress", "href") == f"/trainees/{self.trainee_id}"

    def click_start(self, *, guided: bool, step: str = STEP) -> None:
        self.page.select_option("#step", step)
        self.page.set_checked("#guided", guided)
        self.page.click("#start-attempt")

    def wait_running(self, *, guided: bool) -> Running:
        self.page.locator("#running").wait_for(state="visible", timeout=60_000)
        text = self.page.text_content("#attempt-id") or ""
        assert text.isdigit(), text
        mode = self.page.text_content("#attempt-mode")
        assert mode == ("(guided)" if guided else "(unguided)"), mode
        view_url = self.page.get_attribute("#view-link", "href") or ""
        assert view_url.startswith("http://127.0.0.1:"), view_url
        assert self.page.get_attribute("#view", "src") == view_url  # the frame shows it too
        return Running(int(text), view_url, guided)

    def start(self, *, guided: bool, step: str = STEP) -> Running:
        self.click_start(guided=guided, step=step)
        return self.wait_running(guided=guided)

    def open_view(self) -> ViserPage:
        """Click "open the 3-D view in a new tab": the attempt's own viser page."""
        link = self.page.get_by_role("link", name="open the 3-D view in a new tab")
        # Listen to the new page's console from its creation on (viser logs "Connected!"):
        # a listener added after the popup event may come after the page's first messages.
        views: list[ViserPage] = []

        def on_page(page: Page) -> None:
            views.append(ViserPage(page))

        self.context.on("page", on_page)
        try:
            with self.page.expect_popup() as popup:
                link.click()
        finally:
            self.context.remove_listener("page", on_page)
        view = next(v for v in views if v.page == popup.value)
        # The desk stops drawing the view in its frame meanwhile (one live view at a time).
        self.page.locator("#view-away").wait_for(state="visible")
        assert self.page.locator("#view").is_hidden()
        assert self.page.get_attribute("#view", "src") == "about:blank"
        view.page.set_default_timeout(60_000)
        view.wait_connected(required_nodes=SCENE_NODES, timeout=60.0)
        return view

    def finish(self, attempt_id: int) -> str:
        """Back on the desk's tab, press "Finish attempt"; returns the report link's text."""
        self.page.bring_to_front()  # a background tab draws no frames: no click lands there
        # The desk shows the running score (the station rescores its record every 2 s).
        expect(self.page.locator("#running-score")).to_have_text(re.compile(r"^\d+ / 100$"))
        self.page.click("#finish")
        self.page.locator("#running").wait_for(state="hidden", timeout=60_000)
        link = self.page.locator(f'a.report-link[data-attempt="{attempt_id}"]')
        link.wait_for(state="visible")
        # The desk relists every 3 s while an earlier attempt's image terms are pending, so the
        # link may stand there already, from before the finish, saying "running": wait for the
        # list that the finish itself asked for.
        expect(link).not_to_have_text(re.compile(r": running$"), timeout=60_000)
        assert self.page.text_content("#error") == ""
        return link.text_content() or ""

    def open_report(self, attempt_id: int, name: str) -> dict[str, Any]:
        """Click the attempt's report link on the desk, check its plots, and come back."""
        self.page.click(f'a.report-link[data-attempt="{attempt_id}"]')
        self.page.wait_for_url(f"**/attempts/{attempt_id}")
        plots = report_plots(self.page)
        screenshot(self.page, f"report_{name}")
        self.page.go_back()
        self.page.locator(f'a.report-link[data-attempt="{attempt_id}"]').wait_for()
        return plots

    def close(self) -> None:
        self.context.close()


_IMAGES_JS = """() => Array.from(document.querySelectorAll('img')).map((img) => ({
    alt: img.alt, src: img.src, complete: img.complete, width: img.naturalWidth,
    height: img.naturalHeight}))"""


def report_plots(page: Page) -> dict[str, Any]:
    """Every plot of a report page: loaded (naturalWidth > 0) and not blank; by alt text."""
    page.wait_for_function(
        "() => Array.from(document.images).every((img) => img.complete && img.naturalWidth > 0)"
    )
    images = page.evaluate(_IMAGES_JS)
    assert len(images) >= 4, images  # error, force, path and B-mode at least
    out: dict[str, Any] = {}
    for image in images:
        assert image["width"] > 0 and image["height"] > 0, image["alt"]
        head, _, data = image["src"].partition(",")
        assert head == "data:image/png;base64", head  # embedded: nothing fetched
        stats = image_stats(base64.b64decode(data))
        # Axes, lines and text on a background: not one flat colour.
        assert stats["foreground"] > 0.01 and stats["colors"] > 16, (image["alt"], stats)
        out[image["alt"]] = {"size": (image["width"], image["height"]), **stats}
    return out


def term(attempt: dict[str, Any], name: str) -> float:
    return float(next(t["raw"] for t in attempt["score"]["terms"] if t["name"] == name))


def expected_probe_mesh(tip: Any, wxyz: Any = None) -> np.ndarray:
    """Where the probe body's mesh is for a tip pose: PROBE_TIP_OFFSET back along the beam (the
    tip frame's z; straight down when no ``wxyz`` is given)."""
    beam = np.array([0.0, 0.0, -1.0]) if wxyz is None else quat_to_matrix(wxyz)[:, 2]
    return np.asarray(tip, dtype=float) - PROBE_TIP_OFFSET * beam


def wait_page_probe(
    page: Page | Frame, tip: Any, wxyz: Any = None, *, atol: float = 1e-3, timeout: float = 45.0
) -> np.ndarray:
    """Wait until a viser page (or frame) draws the probe where the record has the tip; returns
    the mesh position (world, m)."""
    expected = expected_probe_mesh(tip, wxyz)
    shown: list[np.ndarray] = []

    def there() -> bool:
        mesh = mesh_world_position_in(page, PROBE_NODE)
        if mesh is None:  # (the scene not there yet)
            return False
        shown[:] = [mesh]
        return bool(np.allclose(mesh, expected, atol=atol))

    try:
        wait_until("the page's probe at the recorded tip", timeout, there, interval=0.2)
    except AssertionError:
        raise AssertionError(f"the page shows the probe at {shown}, not {expected}") from None
    return shown[0]


def keep_the_hand_where_released(page: Page) -> None:
    """Untick "Snap back on release" in a view, as a trainee who wants the hand to stay does:
    these drags measure where the hand was left, and what the fixtures did against it."""
    box = page.get_by_role("checkbox", name="Snap back on release")
    box.uncheck()
    assert not box.is_checked()
    page.wait_for_timeout(300)  # (the change travels to the station ahead of any drag)


# ----- 1. one trainee: unguided, then guided, reports, comparison ----------------------------


@dataclass
class Trained:
    desk: Desk
    unguided: dict[str, Any]
    guided: dict[str, Any]


def _attempt_with_drags(server: Server, desk: Desk, script: Script, *, guided: bool) -> int:
    """Start an attempt on the desk, open its view in a tab, make the DRAGS there, close it."""
    running = desk.start(guided=guided)
    attempt_id = running.attempt_id
    mark(f"attempt {running.attempt_id} running")
    view = desk.open_view()
    mark("view connected")
    try:
        keep_the_hand_where_released(view.page)
        _, viewport, _ = view.camera()
        assert (viewport.width, viewport.height) == (VIEWPORT["width"], VIEWPORT["height"])
        # The scripted hand sweeps, pushes and holds; take the handle once it holds still
        # (tremor only), so that the grab does not chase a moving gizmo.
        server.wait_attempt_time(running.attempt_id, script.duration + 0.2)
        camera = Camera.of(*default_camera())
        for direction, distance in DRAGS:
            handle = server.handle(attempt_id)
            drag_gizmo_arrow(view, direction, distance, camera=camera)
            target = handle + np.asarray(direction) * distance
            # The handle got where it was dragged, the probe after it; the page shows it there.
            samples = server.wait_dropped(attempt_id, target, within=0.2 * abs(distance) + 1e-3)
            wait_page_probe(view.page, samples["tip_position"][-1])
        screenshot(view.page, f"view_{'guided' if guided else 'unguided'}_after_drags")
    finally:
        view.page.close()
    mark("dragged")
    return attempt_id


def _check_attempt_record(
    server: Server, script: Script, attempt_id: int, *, guided: bool
) -> dict[str, Any]:
    attempt = server.get(f"/api/attempts/{attempt_id}")
    assert attempt["outcome"] == "finished" and attempt["guided"] is guided
    assert attempt["exercise"] == EXERCISE
    assert attempt["parameters"]["plan"] == PLAN and attempt["parameters"]["step"] == STEP
    assert attempt["score"] is not None and 0 <= attempt["score"]["total"] <= 100
    s = server.samples(attempt_id)
    t, handle, tip = s["t"], s["handle_position"], s["tip_position"]
    assert t.size > 100 and np.all(np.diff(t) > 0)
    # The scripted hand drove the handle until the browser took it, then never again.
    departure = script.departure(s)
    taken = np.flatnonzero(departure > 1e-6)
    assert taken.size, "the handle never left the script: no drag reached the station"
    k0 = int(taken[0])
    assert float(departure[:k0].max(initial=0.0)) < SCRIPT_TOLERANCE
    assert t[k0] > script.duration, (t[k0], script.duration)  # we waited for the hold
    # The browser's hand has no tremor: the handle holds still between the drags, and it is
    # still at the end (the script did not resume after the last release). Last 0.3 s:
    tail = handle[t > t[-1] - 0.3]
    assert tail.shape[0] >= 20 and float(np.ptp(tail, axis=0).max()) < 1e-9, np.ptp(tail, axis=0)
    assert float(departure[-1]) > 0.01
    # The drags moved the handle by what was dragged, in sum (from where it was taken).
    moved = handle[-1] - handle[k0 - 1]
    assert np.allclose(moved, NET_DRAG, atol=DRAG_SLACK), (moved, NET_DRAG)
    # ... and the first one went 15 mm sideways (+x) before the third went back across.
    assert float((handle[k0:, 0] - handle[k0 - 1, 0]).max()) > 0.8 * DRAGS[0][1]
    scored = t >= 0.5  # the exercise's scored window starts at 0.5 s (stratus.start)
    off_line = distance_to_line(tip)
    if guided:  # the fixtures held the tip on the line however far the hand went sideways:
        # at its tolerance while pushed, a brief overshoot when the push turns across the line
        held = off_line[scored]
        assert float(np.quantile(held, 0.99)) <= LINE_EPS + ON_LINE_SLACK, np.quantile(held, 0.99)
        assert float(held.max()) <= LINE_MAX, held.max()
        assert abs(tip[-1, 1] - handle[-1, 1]) < 1e-3  # slid along it with the hand
    else:  # the tip went where the hand went, off the line
        assert float(off_line[k0:].max()) > 0.8 * DRAGS[0][1]
        assert np.allclose(tip[-1], handle[-1], atol=1e-3), (tip[-1], handle[-1])
    return dict(attempt)


@pytest.fixture(scope="module")
def trained(server: Server, browser: Browser, script: Script) -> Iterator[Trained]:
    desk = Desk(browser, server, "Ada Lovelace")
    try:
        screenshot(desk.page, "desk_entered")
        records: dict[bool, dict[str, Any]] = {}
        for guided in (False, True):  # unguided first, as the issue says
            attempt_id = _attempt_with_drags(server, desk, script, guided=guided)
            text = desk.finish(attempt_id)
            mode = "guided" if guided else "unguided"
            assert f"attempt {attempt_id}: {EXERCISE}, {mode}, step {STEP}: " in text, text
            assert text.endswith(" / 100"), text
            records[guided] = _check_attempt_record(server, script, attempt_id, guided=guided)
        screenshot(desk.page, "desk_two_attempts")
        yield Trained(desk, unguided=records[False], guided=records[True])
    finally:
        desk.close()


def test_a_trainee_drags_an_unguided_then_a_guided_attempt_and_both_are_recorded(
    trained: Trained,
) -> None:
    # (the drags and the record are checked in the fixture; here: what the score says)
    unguided, guided = trained.unguided, trained.guided
    assert guided["id"] > unguided["id"]
    path_unguided, path_guided = term(unguided, "path_mean"), term(guided, "path_mean")
    print(
        f"path_mean: unguided {path_unguided * 1e3:.2f} mm, guided {path_guided * 1e3:.3f} mm; "
        f"path_max: unguided {term(unguided, 'path_max') * 1e3:.2f} mm, "
        f"guided {term(guided, 'path_max') * 1e3:.3f} mm; totals "
        f"{unguided['score']['total']:.1f} / {guided['score']['total']:.1f}"
    )
    assert path_guided < path_unguided
    # Guidance kept the tip within the line's tolerance; by hand it was off by millimetres.
    assert path_guided < 0.5e-3 and path_unguided > 2e-3


def test_both_reports_open_from_the_desk_with_their_plots_rendered(trained: Trained) -> None:
    for record, name in ((trained.unguided, "unguided"), (trained.guided, "guided")):
        plots = trained.desk.open_report(record["id"], name)
        assert len(plots) >= 4, plots


def test_the_comparison_shows_the_guided_attempts_smaller_path_error(
    server: Server, trained: Trained
) -> None:
    desk, unguided, guided = trained.desk, trained.unguided, trained.guided
    trainee = desk.trainee_id
    api = server.get(f"/api/trainees/{trainee}/compare?exercise={EXERCISE}")
    assert api["pairs"] == [[guided["id"], unguided["id"]]]
    path = next(d for d in api["differences"] if d["name"] == "path_mean")
    expected = (term(unguided, "path_mean") - term(guided, "path_mean")) * 1e3  # mm
    assert path["unit"] == "mm" and path["mean"] == pytest.approx(expected, rel=1e-9)
    assert path["mean"] > 0  # unguided − guided
    # The page, reached from the trainee's own page ("my progress").
    page = desk.page
    page.click("#me-progress")
    page.wait_for_url(f"**/trainees/{trainee}")
    page.get_by_role("link", name=f"{EXERCISE}: guided against unguided").click()
    page.wait_for_url(f"**/trainees/{trainee}/compare/{EXERCISE}")
    row = page.locator("tr", has=page.locator("td", has_text="path_mean")).first
    cells = [c.strip() for c in row.locator("td").all_text_contents()]
    assert cells[:2] == ["path_mean", "mm"], cells
    assert float(cells[2]) < float(cells[3])  # guided (mean) < unguided (mean), in mm
    # The numbers of the scores, to the page's three significant digits.
    assert cells[2] == f"{term(guided, 'path_mean') * 1e3:.3g}", cells
    assert cells[3] == f"{term(unguided, 'path_mean') * 1e3:.3g}", cells
    assert cells[4] == f"{expected:.3g}", cells
    screenshot(page, "comparison")
    page.go_back()
    page.go_back()
    page.locator("#me").wait_for(state="visible")


# ----- 2. two trainees at once; 3. the instructor watches ------------------------------------


@dataclass
class Pair:
    desks: tuple[Desk, Desk]
    running: list[Running]  # A's and B's attempts, once test 2 has started them


@pytest.fixture(scope="module")
def pair(server: Server, browser: Browser) -> Iterator[Pair]:
    """Two trainees, each at their own desk (a browser context of their own)."""
    desks = (Desk(browser, server, "Bea Lin"), Desk(browser, server, "Cy Moreau"))
    try:
        yield Pair(desks, [])
    finally:
        for desk in desks:
            desk.close()


def running_pair(pair: Pair) -> tuple[Running, Running]:
    assert len(pair.running) == 2, "the two trainees' attempts did not start (see test 2)"
    return pair.running[0], pair.running[1]


def test_two_trainees_at_once_each_drive_their_own_probe(
    server: Server, pair: Pair, script: Script
) -> None:
    # One 3-D view drawn at a time (this machine draws WebGL in software, shared with the
    # stations): each trainee looks at their view in a tab, which blanks the desk's frame.
    desk_a, desk_b = pair.desks
    # B starts, and looks at their own view: B's probe, where B's record has it (B's scripted
    # hand trembles: 0.2 mm RMS). B closes the tab; B's attempt runs on.
    b = desk_b.start(guided=True)
    view_b = desk_b.open_view()
    try:
        samples_b = server.samples_until(b.attempt_id, server.attempt_time(b.attempt_id))
        wait_page_probe(view_b.page, samples_b["tip_position"][-1], atol=2e-3)
        screenshot(view_b.page, "two_trainees_B")
    finally:
        view_b.page.close()
    mark("B's view checked")
    # A starts while B's attempt runs: two stations, two processes, two views on ports of
    # their own.
    a = desk_a.start(guided=True)
    pair.running[:] = [a, b]
    live = server.live()
    assert {a.attempt_id, b.attempt_id} <= set(live), live
    pids = {live[r.attempt_id]["station_pid"] for r in (a, b)}
    assert len(pids) == 2 and server.proc.pid not in pids, pids
    assert live[a.attempt_id]["view_url"] == a.view_url
    assert live[b.attempt_id]["view_url"] == b.view_url
    assert urlsplit(a.view_url).port != urlsplit(b.view_url).port
    assert live[a.attempt_id]["trainee_id"] == desk_a.trainee_id
    assert live[b.attempt_id]["trainee_id"] == desk_b.trainee_id
    # A opens theirs and, once both scripted hands hold still, drags 25 mm back along the line
    # (-y): the script only ever goes +y.
    view_a = desk_a.open_view()
    try:
        keep_the_hand_where_released(view_a.page)
        for r in (a, b):
            server.wait_attempt_time(r.attempt_id, script.duration + 0.2)
        distance = -0.025
        handle = server.handle(a.attempt_id)
        drag_gizmo_arrow(view_a, (0.0, 1.0, 0.0), distance, camera=Camera.of(*default_camera()))
        target = handle + np.array([0.0, distance, 0.0])
        samples_a = server.wait_dropped(a.attempt_id, target, within=0.2 * abs(distance))
        tip_a = samples_a["tip_position"][-1]
        wait_page_probe(view_a.page, tip_a)  # A's page draws A's probe there
        screenshot(view_a.page, "two_trainees_A_after_drag")
    finally:
        view_a.page.close()
    mark("A dragged")
    # A's record: the handle left the script at the drag, and the tip went back 25 mm.
    departure_a = script.departure(samples_a)
    assert float(departure_a[-1]) == pytest.approx(abs(distance), rel=0.2), departure_a[-1]
    moved = tip_a - samples_a["tip_position"][departure_a < 1e-6][-1]
    assert moved[1] == pytest.approx(distance, rel=0.2), moved
    assert float(distance_to_line(tip_a)[0]) <= LINE_MAX  # guided: along the line
    # B's record over the same time and after: nobody but B's script ever moved B's handle.
    samples_b = server.samples_until(b.attempt_id, server.attempt_time(b.attempt_id))
    assert float(script.departure(samples_b).max()) < SCRIPT_TOLERANCE
    tip_b = samples_b["tip_position"][-1]
    assert abs(tip_b[1] - tip_a[1]) > 0.8 * abs(distance)  # two probes, 25 mm apart in y


def test_the_instructor_watches_a_live_attempt_read_only(
    server: Server, browser: Browser, pair: Pair, script: Script
) -> None:
    watched = running_pair(pair)[1]  # Cy's attempt: nobody but its script held its handle
    context = browser.new_context(viewport=VIEWPORT)
    try:
        page = context.new_page()
        page.set_default_timeout(60_000)
        view = ViserPage(page)  # listening from the start: the watch view's console
        page.goto(f"{server.base_url}/instructor", wait_until="domcontentloaded")
        table = page.locator("table").first
        for name in ("Bea Lin", "Cy Moreau"):
            assert table.get_by_role("link", name=name).count() == 1, name
        row = page.locator("tr", has=page.get_by_role("link", name="Cy Moreau"))
        watch = row.get_by_role("link", name="watch live")
        assert watch.get_attribute("href") == f"/attempts/{watched.attempt_id}/watch"
        screenshot(page, "instructor")
        mark("instructor page")
        watch.click()  # 303 to the station's read-only view
        page.wait_for_url(lambda url: urlsplit(url).port != urlsplit(server.base_url).port)
        view_port = urlsplit(page.url).port
        assert view_port not in (urlsplit(r.view_url).port for r in running_pair(pair))
        view.wait_connected(required_nodes=SCENE_NODES, timeout=60.0)
        mark("watch view connected")
        # The probe is drawn; the hand is a frame, not a gizmo (no transform controls at all).
        assert view.mesh_world_position(PROBE_NODE) is not None
        assert node_message_type(view, HANDLE_NODE) == "FrameMessage"
        types = view.page.evaluate(
            "() => Object.values(window.__viserSceneTree.getState()).map((n) => n.message.type)"
        )
        assert "TransformControlsMessage" not in types, types
        # A real drag on the hand's frame: at most the camera turns; the trainee's handle doesn't.
        handle, _ = view.node_world_pose(HANDLE_NODE)
        start = view.project_in_page(handle.tolist())
        camera0, _, _ = view.camera()
        t0 = server.attempt_time(watched.attempt_id)
        view.drag([start + np.array([k * 16.0, k * 6.0]) for k in range(9)])
        page.wait_for_timeout(300)
        camera1, _, _ = view.camera()
        t1 = server.attempt_time(watched.attempt_id) + 0.5
        screenshot(page, "watch_after_drag")
        samples = server.samples_until(watched.attempt_id, t1)
        assert samples["t"][0] < t0 and samples["t"][-1] >= t1
        assert float(script.departure(samples).max()) < SCRIPT_TOLERANCE
        # The mouse did reach the page (it orbited the camera), and nothing else happened.
        assert not np.allclose(camera0.position, camera1.position, atol=1e-4)
        wait_page_probe(page, samples["tip_position"][-1], atol=2e-3)  # it shows the live probe
    finally:
        context.close()


def test_both_trainees_finish_and_see_their_reports(server: Server, pair: Pair) -> None:
    for desk, running in zip(pair.desks, running_pair(pair), strict=True):
        text = desk.finish(running.attempt_id)
        assert text.endswith(" / 100"), text
    assert not ({r.attempt_id for r in pair.running} & set(server.live()))
    for desk, running, name in zip(pair.desks, running_pair(pair), ("A", "B"), strict=True):
        assert server.get(f"/api/attempts/{running.attempt_id}")["outcome"] == "finished"
        desk.open_report(running.attempt_id, f"two_trainees_{name}")


# ----- 4. replay -------------------------------------------------------------------------------

_READOUT = re.compile(
    r"t = (?P<t>[\d.]+) s of (?P<duration>[\d.]+) s · sample (?P<index>\d+)"
    r".*?tip: \((?P<x>-?[\d.]+), (?P<y>-?[\d.]+), (?P<z>-?[\d.]+)\) mm",
    re.DOTALL,
)


def replay_readout(page: Page) -> dict[str, float] | None:
    """The replay panel's readout (t, duration, sample index, tip in mm), as the page shows it."""
    match = _READOUT.search(page.inner_text("body"))
    return None if match is None else {k: float(v) for k, v in match.groupdict().items()}


def test_the_replay_scrubbed_to_the_middle_shows_the_probe_where_the_samples_say(
    server: Server, browser: Browser, trained: Trained
) -> None:
    attempt_id = trained.unguided["id"]  # the drags: the probe goes off the line and back
    samples = server.samples(attempt_id)
    t, tip, wxyz = samples["t"], samples["tip_position"], samples["tip_wxyz"]
    redirect = server.api.get(f"/attempts/{attempt_id}/replay", follow_redirects=False)
    assert redirect.status_code == 303, (redirect.status_code, redirect.text)
    replay_url = redirect.headers["location"]
    assert urlsplit(replay_url).port != urlsplit(server.base_url).port  # a viewer of its own
    context = browser.new_context(viewport=VIEWPORT)
    try:
        page = context.new_page()
        page.set_default_timeout(60_000)
        view = ViserPage(page)
        # Through the server's route, as a person would: 303 to the replay viewer.
        page.goto(f"{server.base_url}/attempts/{attempt_id}/replay", wait_until="domcontentloaded")
        assert urlsplit(page.url).port == urlsplit(replay_url).port
        view.wait_connected(required_nodes=SCENE_NODES, timeout=60.0)
        assert node_message_type(view, HANDLE_NODE) == "FrameMessage"  # a marker, not a gizmo
        # Paused at the start: the probe where the first sample has it.
        start = wait_until("the readout", 20.0, lambda: replay_readout(page))
        assert start["t"] == 0.0 and start["index"] == 0, start
        wait_page_probe(page, tip[0], wxyz[0])
        # The timeline slider, dragged by its thumb to the middle of its track.
        thumb = page.get_by_role("slider").first
        thumb.wait_for()
        assert float(thumb.get_attribute("aria-valuemax") or "nan") == pytest.approx(
            t[-1], abs=0.011
        )
        track = page.locator(".mantine-Slider-root").first
        box, grip = track.bounding_box(), thumb.bounding_box()
        assert box is not None and grip is not None
        x0, y = grip["x"] + grip["width"] / 2, grip["y"] + grip["height"] / 2
        x1 = box["x"] + box["width"] / 2
        page.mouse.move(x0, y)
        page.mouse.down()
        for k in range(1, 7):  # each move re-poses the robot: few, on software WebGL
            page.mouse.move(x0 + (x1 - x0) * k / 6, y)
            page.wait_for_timeout(20)
        page.mouse.up()
        half = float(t[-1]) / 2

        def in_the_middle() -> dict[str, float] | None:
            readout = replay_readout(page)
            return readout if readout and abs(readout["t"] - half) <= 0.1 * half else None

        shown = wait_until(f"the replay at about {half:.2f} s", 20.0, in_the_middle)
        # The frame shown is the sample nearest that time, and the readout has its tip.
        k = int(shown["index"])
        assert k == int(np.argmin(np.abs(t - shown["t"]))) or abs(t[k] - shown["t"]) <= 0.006
        assert np.allclose([shown["x"], shown["y"], shown["z"]], tip[k] * 1e3, atol=0.051)
        # ... and the page draws the probe there (well away from where it started).
        assert float(np.linalg.norm(tip[k] - tip[0])) > 0.005
        mesh = wait_page_probe(page, tip[k], wxyz[k], atol=5e-4)
        screenshot(page, "replay_middle")
        print(
            f"replay: t = {shown['t']:.2f} s of {t[-1]:.2f} s, sample {k}, tip "
            f"{np.round(tip[k] * 1e3, 1)} mm, probe mesh {np.round(mesh * 1e3, 1)} mm"
        )
    finally:
        context.close()
