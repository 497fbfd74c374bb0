"""The STRATUS panel's "Reconstruct sweep" in a real Chromium against a real viser server: the
guided `stratus_line` sweep, the real worker process, the two images and the widths."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from browser_helpers import open_page
from playwright.sync_api import Page

from server.viser_app import ViserApp, running_view
from server.viser_stratus import BUTTON

REPO = Path(__file__).resolve().parent.parent
ARTIFACTS = REPO / "artifacts" / "browser"
#: stratus_line's hand starts the 60 mm sweep at 0.5 s, at 10 mm/s: by 7.5 s it is over.
SWEPT_S = 7.5

#: Images the page shows, decoded (the B-mode, and once done the two reconstructions).
IMAGES_JS = """() => Array.from(document.querySelectorAll('img'))
    .filter((img) => img.complete && img.naturalWidth > 0 && img.offsetParent !== null)
    .map((img) => [img.naturalWidth, img.naturalHeight])"""


@pytest.fixture(scope="module")
def app() -> Iterator[ViserApp]:
    with running_view("stratus_line") as app:
        yield app


@pytest.fixture(scope="module")
def page(app: ViserApp) -> Iterator[Page]:
    with open_page(app.url, lambda p: p.get_by_role("button", name=BUTTON).wait_for()) as page:
        yield page


def test_reconstruct_sweep_shows_progress_then_both_images_and_the_widths(
    app: ViserApp, page: Page
) -> None:
    app.runner.wait_for(lambda s: s.time > SWEPT_S, timeout=60.0)
    page.get_by_text("width gain = single-pose / synthetic").first.wait_for()
    before = len(page.evaluate(IMAGES_JS))
    button = page.get_by_role("button", name=BUTTON)
    button.click()
    page.get_by_role("progressbar").first.wait_for(state="visible", timeout=30_000)
    assert button.is_disabled()  # no second job while this one runs
    readout = page.get_by_text(re.compile(r"lateral −6 dB width: single .* mm → synthetic"))
    readout.first.wait_for(timeout=240_000)  # a niced worker: slow on a busy machine
    text = readout.first.inner_text()
    single, synthetic = (float(v) for v in re.findall(r"([0-9.]+) mm", text)[:2])
    assert synthetic < single
    page.get_by_text(re.compile(r"width gain [0-9.]+×")).first.wait_for()
    page.get_by_text(re.compile(r"peak ratio: 1\.00")).first.wait_for()
    page.get_by_role("progressbar").first.wait_for(state="hidden")
    page.wait_for_function(f"() => ({IMAGES_JS})().length >= {before + 2}")
    shown = page.evaluate(IMAGES_JS)
    assert len(shown) == before + 2, shown
    page.get_by_text("single pose", exact=True).first.wait_for()
    page.get_by_text("synthetic aperture", exact=True).first.wait_for()
    assert button.is_enabled()
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "stratus_reconstruction.png"), full_page=True)


def test_a_sweep_not_yet_started_shows_why_nothing_was_reconstructed(
    app: ViserApp, page: Page
) -> None:
    app.runner.reset()
    app.runner.pause(True)  # before [stratus].start = 0.5 s: no pose of the sweep yet
    try:
        assert app.runner.latest.time < 0.5
        page.get_by_role("button", name=BUTTON).click()
        page.get_by_text("Reconstruction failed:").first.wait_for(timeout=240_000)
        page.get_by_text("recorded pose(s) from [stratus].start on").first.wait_for()
        # The previous reconstruction's images are hidden.
        page.get_by_text("synthetic aperture", exact=True).first.wait_for(state="hidden")
        page.get_by_text("single pose", exact=True).first.wait_for(state="hidden")
        assert page.get_by_role("button", name=BUTTON).is_enabled()
    finally:
        app.runner.pause(False)
