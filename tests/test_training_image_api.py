"""A STRATUS attempt through the training API over a real 500 Hz simulation thread: finished with
its image terms pending, reconstructed in the worker process while the simulation keeps its
pace, then rescored; the image and the report are served from the records."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from runner_helpers import training_client

from app.runtime import SimulationRunner
from app.session import Session
from app.stratus_sa.jobs import ReconstructionJobs
from app.training.attempts import AttemptRecording, trainee_id_for
from app.training.images import ImageScorer
from app.training.scoring import IMAGE_TERMS
from app.training.store import Attempt, TrainingStore
from server.api_training import training_router
from server.replays import ReplayPool
from server.stations import SharedRunnerHost

HEADERS = {"X-Scanguide-Session": "trainer"}


@pytest.fixture()
def client(tmp_path: Path) -> Iterator[tuple[TestClient, SimulationRunner, TrainingStore]]:
    with training_client(tmp_path / "records.db", HEADERS) as parts:
        yield parts


def test_a_finished_stratus_attempt_is_rescored_with_its_image_off_the_simulation_thread(
    client: tuple[TestClient, SimulationRunner, TrainingStore],
) -> None:
    c, runner, store = client
    ana = c.post("/api/trainees", json={"name": "Ana"}).json()["id"]
    body = {"trainee_id": ana, "exercise": "stratus_line", "guided": True}
    r = c.post("/api/attempts", json=body)
    assert r.status_code == 201, r.text
    attempt = r.json()["id"]
    runner.wait_for(lambda s: s.exercise == "stratus_line", timeout=5.0)
    runner.wait_for(lambda s: s.time > 7.5, timeout=60.0)  # the whole 60 mm sweep
    r = c.post(f"/api/attempts/{attempt}/finish")
    assert r.status_code == 200, r.text
    score = r.json()["score"]
    assert score["pending"] is True and score["image"]["state"] == "pending"
    lines = {t["name"]: t for t in score["terms"]}
    assert all(lines[n]["pending"] and lines[n]["points"] == 0 for n in IMAGE_TERMS)
    page = c.get(f"/attempts/{attempt}")
    assert page.status_code == 200 and "Pending" in page.text and "reload the page" in page.text

    # The simulation keeps running while the worker process reconstructs.
    before, wall0 = runner.latest, time.monotonic()
    deadline = wall0 + 180.0
    state = "pending"
    while state == "pending" and time.monotonic() < deadline:
        image = c.get(f"/api/attempts/{attempt}/image")
        assert image.status_code == 200, image.text
        state = image.json()["state"]
        time.sleep(0.25)
    after, wall = runner.latest, time.monotonic() - wall0
    assert state == "done", image.text
    simulated = after.time - before.time
    lateness = runner.cycle_lateness()
    print(
        f"reconstruction {wall:.1f} s wall: simulated {simulated:.1f} s, overruns "
        f"{after.overruns - before.overruns} of {after.cycles - before.cycles} cycles, "
        f"p99 lateness {np.percentile(lateness, 99) * 1e3:.2f} ms"
    )
    assert simulated > 0.8 * wall  # the simulation kept (close to) real time meanwhile
    done = c.get(f"/api/attempts/{attempt}").json()["score"]
    assert done["pending"] is False and done["image"]["state"] == "done"
    assert done["total"] == pytest.approx(score["total"] + 20.0)  # guided: full image marks
    measures = image.json()["measures"]
    assert measures["width_gain_ratio"] > 0.95 and measures["peak_ratio"] > 0.89
    for name in ("single", "synthetic"):
        png = c.get(f"/api/attempts/{attempt}/image/{name}.png")
        assert png.status_code == 200 and png.headers["content-type"] == "image/png"
        assert png.content.startswith(b"\x89PNG")
    assert c.get(f"/api/attempts/{attempt}/image/other.png").status_code == 422
    page = c.get(f"/attempts/{attempt}").text
    assert 'alt="single pose" src="data:image/png;base64,' in page
    assert 'alt="synthetic aperture" src="data:image/png;base64,' in page
    assert f"{measures['synthetic']['fwhm_lateral_mm']:.3f} mm" in page
    assert "Pending" not in page


def _pending_attempt(store: TrainingStore, name: str) -> Attempt:
    """1.5 s of stratus_line (the probe never reaches the wire), finished with its image
    left pending."""
    session = Session.load("stratus_line")
    recording = AttemptRecording(store, session, trainee_id=trainee_id_for(store, name))
    for _ in range(int(round(1.5 / session.sim.control_dt))):
        session.step()
        recording.after_step()
    return recording.finish(image="later")


def test_pending_images_are_queued_by_a_new_router_and_by_their_report(tmp_path: Path) -> None:
    """Images left pending (the server stopped) are queued when the router is made; one that
    is pending with nothing under way is queued by its report."""
    store = TrainingStore(tmp_path / "records.db")
    before = _pending_attempt(store, "Bo")
    assert store.pending_images() == [before.id]
    jobs = ReconstructionJobs()
    scorer = ImageScorer(store, jobs=jobs)
    runner = SimulationRunner("free")
    app = FastAPI()
    app.include_router(
        training_router(
            SharedRunnerHost(runner, store), store, ReplayPool(store.path), images=scorer
        )
    )
    try:
        scorer.wait(before.id, timeout=120)  # queued by the router: nobody else asked
        image = store.attempt_image(before.id)
        assert image is not None and image.state == "failed" and "of the wire" in image.error
        after = _pending_attempt(store, "Cy")
        with TestClient(app, base_url="http://127.0.0.1:8000") as c:
            assert "Pending" in c.get(f"/attempts/{after.id}").text
            scorer.wait(after.id, timeout=120)
            image_json = c.get(f"/api/attempts/{after.id}/image").json()
            assert image_json["state"] == "failed" and "of the wire" in image_json["error"]
            assert "No image:" in c.get(f"/attempts/{after.id}").text
            assert c.get(f"/api/attempts/{after.id}/image/single.png").status_code == 404
        for attempt in (before, after):
            score = store.attempt(attempt.id).score
            assert score is not None and score["pending"] is False
        assert store.pending_images() == []
    finally:
        jobs.close()
        store.close()
