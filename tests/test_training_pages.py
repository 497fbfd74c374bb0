"""The training pages' routes: the instructor's table (sortable in a real browser), the trainee's
page, report downloads as PNG and PDF, and progress as JSON; unknown ids are 404s naming them."""

from __future__ import annotations

import io
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest
from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles
from fastapi.testclient import TestClient
from PIL import Image

from app.cli import main
from app.training.store import TrainingStore
from server.http_errors import install_error_handlers
from server.training_pages import LiveAttempt, training_pages_router

BASE_URL = "http://127.0.0.1:8000"
STATIC = Path(__file__).resolve().parents[1] / "static"


def _score(total: float) -> dict[str, Any]:
    return {"exercise": "stratus_line", "total": total, "terms": [], "motion": {}}


def _at_step(store: TrainingStore, trainee_id: int, step: str, total: float) -> int:
    parameters = {"overrides": [], "plan": "stratus", "step": step}
    attempt = store.start_attempt(
        trainee_id, "stratus_line", guided=True, parameters=parameters, seed=0
    )
    return store.finish_attempt(attempt.id, score=_score(total)).id


@pytest.fixture(scope="module")
def db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Ana: one real recorded attempt (1 s of stratus_line) and two at plan steps; Bo: a
    running attempt and one at a step; Cy: none."""
    path = tmp_path_factory.mktemp("pages") / "records.db"
    assert (
        main(["run", "stratus_line", "--seconds", "1", "--trainee", "Ana", "--db", str(path)]) == 0
    )
    with TrainingStore(path) as store:
        _at_step(store, 1, "hard_fixtures", 93.0)
        _at_step(store, 1, "wider_line", 70.0)
        bo = store.add_trainee("Bo").id
        _at_step(store, bo, "hard_fixtures", 50.0)
        _at_step(store, bo, "hard_fixtures", 80.0)
        _at_step(store, bo, "hard_fixtures", 85.0)
        store.add_trainee("Cy")
    return path


@pytest.fixture(scope="module")
def client(db: Path) -> Iterator[TestClient]:
    with TrainingStore(db) as store:
        bo = store.trainee_by_name("Bo").id
        running = store.start_attempt(bo, "stratus_line", guided=False, parameters={}, seed=0)
        live = [LiveAttempt(running.id, bo, "stratus_line", False, 41.5)]
        app = FastAPI()
        install_error_handlers(app)
        app.include_router(training_pages_router(store, live_attempts=lambda: live))
        app.mount("/static", StaticFiles(directory=STATIC), name="static")
        with TestClient(app, base_url=BASE_URL) as test_client:
            yield test_client
        store.abort_attempt(running.id)


@pytest.fixture
def running_id(client: TestClient, db: Path) -> int:
    """The id of Bo's live attempt (the one the client's app reports running)."""
    with TrainingStore(db) as store:
        (running,) = [a for a in store.attempts() if a.outcome == "running"]
    return running.id


def test_the_instructor_page_lists_every_trainee_with_live_status(
    client: TestClient, running_id: int
) -> None:
    response = client.get("/instructor")
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/html")
    page = response.text
    for trainee_id, name in [(1, "Ana"), (2, "Bo"), (3, "Cy")]:
        assert f'<a href="/trainees/{trainee_id}">{name}</a>' in page
    running = running_id
    assert f'<a href="/attempts/{running}/watch">watch live</a>' in page
    assert "running 41.5" in page
    assert f'<a href="/attempts/{running}">stratus_line, unguided, running</a>' in page
    assert '<a href="/attempts/3">stratus_line, guided, finished, 70.0</a>' in page  # Ana's last
    assert "2/7 wider_line" in page and "1/7 hard_fixtures" in page
    script = client.get("/static/sortable.js")
    assert script.status_code == 200 and "javascript" in script.headers["content-type"]
    assert "dataset.sort" in script.text and "table.sortable" in script.text


def test_the_trainee_page_and_its_404(client: TestClient) -> None:
    page = client.get("/trainees/1")
    assert page.status_code == 200 and "<h1>Ana</h1>" in page.text
    assert 'data-step="wider_line" data-state="current"' in page.text
    assert 'href="/training/1">Train</a>' in page.text
    missing = client.get("/trainees/4242")
    assert missing.status_code == 404
    assert missing.headers["content-type"].startswith("text/html")
    assert "unknown trainee id 4242" in missing.text
    assert client.get("/trainees/0").status_code == 422
    assert client.get(f"/trainees/{2**62 + 1}").status_code == 422


def test_reports_download_as_png_and_pdf(client: TestClient) -> None:
    png = client.get("/attempts/1/report.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.headers["content-disposition"] == 'attachment; filename="attempt-1-report.png"'
    width, height = Image.open(io.BytesIO(png.content)).size
    assert height > width > 800  # an A4 page, portrait
    pdf = client.get("/attempts/1/report.pdf")
    assert pdf.status_code == 200 and pdf.headers["content-type"] == "application/pdf"
    assert pdf.headers["content-disposition"] == 'attachment; filename="attempt-1-report.pdf"'
    assert pdf.content.startswith(b"%PDF") and re.search(rb"/Type\s*/Page\b", pdf.content)


@pytest.mark.parametrize("suffix", ["png", "pdf"])
def test_a_report_of_an_unknown_attempt_is_a_json_404_naming_it(
    client: TestClient, suffix: str
) -> None:
    response = client.get(f"/attempts/987654/report.{suffix}")
    assert response.status_code == 404
    assert response.json() == {"detail": "unknown attempt id 987654"}


def test_a_report_of_an_attempt_without_samples_is_a_409(client: TestClient) -> None:
    response = client.get("/attempts/4/report.png")  # Bo's, written without samples
    assert response.status_code == 409
    assert "attempt 4 has 0 samples" in response.json()["detail"]


def test_progress_as_json(client: TestClient) -> None:
    body = client.get("/api/trainees/2/progress").json()
    assert (body["trainee_id"], body["trainee"], body["plan"]) == (2, "Bo", "stratus")
    assert body["current"] == "hard_fixtures" and body["current_index"] == 0
    assert body["complete"] is False
    first = body["steps"][0]
    assert first == {
        "name": "hard_fixtures",
        "exercise": "stratus_line",
        "pass_mark": 90.0,
        "best": 85.0,
        "attempts": 3,
        "state": "current",
    }
    assert [s["state"] for s in body["steps"][1:]] == ["locked"] * 6
    assert [p["score"] for p in body["series"]["stratus_line"]] == [50.0, 80.0, 85.0]
    assert [p["number"] for p in body["series"]["stratus_line"]] == [1, 2, 3]
    ana = client.get("/api/trainees/1/progress").json()
    assert ana["current"] == "wider_line"
    assert len(ana["series"]["stratus_line"]) == 3  # the recorded attempt too
    missing = client.get("/api/trainees/777/progress")
    assert missing.status_code == 404 and missing.json() == {"detail": "unknown trainee id 777"}


def test_the_routes_are_documented(client: TestClient) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    progress = paths["/api/trainees/{trainee_id}/progress"]["get"]
    assert progress["responses"]["200"]["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/ProgressOut"
    }
    assert "404" in progress["responses"]
    png = paths["/attempts/{attempt_id}/report.png"]["get"]["responses"]
    assert "image/png" in png["200"]["content"] and "404" in png
    assert (
        "application/pdf"
        in paths["/attempts/{attempt_id}/report.pdf"]["get"]["responses"]["200"]["content"]
    )
    assert {"/instructor", "/trainees/{trainee_id}"} <= set(paths)


def test_sorting_the_instructor_table_in_a_real_browser(client: TestClient) -> None:
    """Chromium (Debian's) clicks the headers; the page and its script come from the app."""
    from browser_helpers import launch_chromium
    from playwright.sync_api import Route, sync_playwright

    def serve(route: Route) -> None:
        url = urlsplit(route.request.url)
        response = client.get(url.path + (f"?{url.query}" if url.query else ""))
        route.fulfill(
            status=response.status_code,
            headers={"content-type": response.headers["content-type"]},
            body=response.content,
        )

    with sync_playwright() as playwright:
        browser = launch_chromium(playwright)
        try:
            page = browser.new_page()
            page.route(f"{BASE_URL}/**", serve)
            page.goto(f"{BASE_URL}/instructor")

            def names() -> list[str]:
                return page.eval_on_selector_all(
                    "table.instructor tbody tr td:first-child",
                    "cells => cells.map(c => c.innerText)",
                )

            assert names() == ["Ana", "Bo", "Cy"]
            attempts = page.locator("table.instructor th", has_text="attempts")
            attempts.click()  # ascending: Cy 0, Ana 3, Bo 4 (3 + the live one)
            assert names() == ["Cy", "Ana", "Bo"]
            assert attempts.get_attribute("aria-sort") == "ascending"
            attempts.click()
            assert names() == ["Bo", "Ana", "Cy"]
            assert attempts.get_attribute("aria-sort") == "descending"
            # The trend: Cy has none and stays last both ways.
            trend = page.locator("table.instructor th", has_text="trend")
            trend.click()
            assert names()[-1] == "Cy"
            trend.click()
            assert names()[-1] == "Cy"
            page.locator("table.instructor th", has_text="trainee").click()
            assert names() == ["Ana", "Bo", "Cy"]
        finally:
            browser.close()
