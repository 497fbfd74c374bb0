"""The control panel as a newcomer meets it, in a real Chromium against a real viser server.

The exercise is the default, `stratus_force` (the probe pressed on the gel at 5 N), with the
real image worker: the first view must show a live B-mode. Its `skin_contact`
fixture has ε = 20 µm, below the old sliders' 50 µm floor. Typing goes through viser's own
number box, keystroke by keystroke, as a person types.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from browser_helpers import PAGE_IMAGES_JS, open_page
from playwright.sync_api import Locator, Page

from app.exercise import DEFAULT_EXERCISE
from app.runtime import SimulationRunner, Snapshot
from server.viser_app import ViserApp, running_view

REPO = Path(__file__).resolve().parent.parent
ARTIFACTS = REPO / "artifacts" / "browser"
EXERCISE = DEFAULT_EXERCISE


@pytest.fixture(scope="module")
def app() -> Iterator[ViserApp]:
    with running_view(EXERCISE) as app:
        yield app


@pytest.fixture(scope="module")
def page(app: ViserApp) -> Iterator[Page]:
    def ready(page: Page) -> None:
        page.get_by_text("skin_contact eps (mm)").first.wait_for()

    with open_page(app.url, ready) as page:
        yield page


def number_box(page: Page, label: str) -> Locator:
    """The number box beside a viser slider, found from the slider's label."""
    slider_id = page.locator("label", has_text=label).first.get_attribute("for")
    assert slider_id, label
    return page.locator(f'[id="{slider_id}"] ~ div input').first


def type_into(box: Locator, text: str) -> None:
    """Replace a number box's text key by key (each keystroke reaches the server)."""
    box.click()
    box.press("Control+A")
    box.press("Backspace")
    box.press_sequentially(text, delay=60)


def eps_of(runner: SimulationRunner, name: str) -> float:
    return float(runner.latest.fixture(name).params["eps"])


def wait_eps(runner: SimulationRunner, name: str, value: float, timeout: float = 10.0) -> Snapshot:
    return runner.wait_for(lambda s: s.fixture(name).params["eps"] == value, timeout=timeout)


def test_the_first_view_shows_a_live_bmode_image(app: ViserApp, page: Page) -> None:
    assert EXERCISE == "stratus_force"  # in contact from the start
    deadline = time.monotonic() + 30.0
    spreads: list[float] = []
    while time.monotonic() < deadline:
        spreads = [image["std"] for image in page.evaluate(PAGE_IMAGES_JS)]
        if any(spread > 10 for spread in spreads):
            break
        page.wait_for_timeout(200)
    assert any(spread > 10 for spread in spreads), spreads
    assert page.get_by_text("no contact — no image").count() == 0
    assert app.runner.latest.contact_force > 1.0


def test_the_panel_says_what_the_exercise_is_and_who_drives(app: ViserApp, page: Page) -> None:
    description = "STRATUS sweep in contact"
    page.get_by_text(description).first.wait_for()
    page.get_by_text("How to:").first.wait_for()
    # Right after loading, the exercise's scripted hand drives, and the panel says how to take
    # over.
    app.runner.reset()
    page.get_by_text("The scripted hand is driving").first.wait_for(timeout=10_000)
    page.get_by_text("to take over").first.wait_for()
    page.get_by_role("button", name="Snap handle to probe").click()
    page.get_by_text("The scripted hand is driving").first.wait_for(
        state="detached", timeout=10_000
    )
    assert not app.runner.latest.scripted
    page.get_by_role("checkbox", name="Snap back on release").wait_for()
    assert page.get_by_role("checkbox", name="Snap back on release").is_checked()


def test_skin_contact_eps_is_set_to_20_um_from_the_gui(app: ViserApp, page: Page) -> None:
    runner = app.runner
    box = number_box(page, "skin_contact eps (mm)")
    # The slider reaches from 10 µm to 10x the file's 20 µm, and the file's value is marked.
    slider_id = page.locator("label", has_text="skin_contact eps (mm)").first.get_attribute("for")
    slider = page.locator(f'[id="{slider_id}"] [role="slider"]')
    assert slider.get_attribute("aria-valuemin") == "0.01"
    assert slider.get_attribute("aria-valuemax") == "0.2"
    type_into(box, "0.1")
    wait_eps(runner, "skin_contact", 1e-4)
    type_into(box, "0.02")  # keystrokes "0", "0.", "0.0", "0.02": only the last one is applied
    snapshot = wait_eps(runner, "skin_contact", 2e-5)
    assert snapshot.fixture("skin_contact").params["eps"] == 2e-5  # the file's value, exactly
    rejected = page.get_by_text("Rejected")
    assert rejected.count() == 0, rejected.all_inner_texts()  # no half-typed value was refused
    page.wait_for_function(
        "(el) => el.getAttribute('aria-valuenow') === '0.02'", arg=slider.element_handle()
    )


def test_an_invalid_value_is_refused_with_a_visible_reason(
    app: ViserApp, page: Page, caplog: pytest.LogCaptureFixture
) -> None:
    runner = app.runner
    box = number_box(page, "skin_contact eps (mm)")
    before = eps_of(runner, "skin_contact")
    with caplog.at_level(logging.WARNING, logger="server.viser_gui"):
        type_into(box, "0")
        notice = page.get_by_text("must be a finite number > 0")
        notice.first.wait_for(timeout=10_000)
        page.get_by_text("Rejected").first.wait_for()
        page.screenshot(path=str(ARTIFACTS / "panel_rejected.png"))
        type_into(box, "0.5")  # above the slider's 0.2 mm
        page.get_by_text("outside this slider's range").first.wait_for(timeout=10_000)
    time.sleep(0.5)
    assert eps_of(runner, "skin_contact") == before  # nothing changed
    rejected = [r for r in caplog.records if "rejected" in r.getMessage()]
    assert any("eps" in r.getMessage() for r in rejected), caplog.records
    assert all(r.levelno == logging.WARNING for r in rejected)


def test_readouts_are_rounded_and_plots_have_one_unit_each(app: ViserApp, page: Page) -> None:
    page.get_by_text("position errors (mm)").first.wait_for()
    page.get_by_text("angle errors (°)").first.wait_for()
    page.get_by_text(
        "flagged VIOLATED when its error exceeds its bound by more than"
    ).first.wait_for()
    text = page.locator("body").inner_text()
    assert "µm" in text
    assert "tol 0.000" not in text and "0.00000" not in text
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "panel.png"))
