"""POST /api/stratus/reconstruct over a real simulation thread and the real worker process."""

import time
from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient
from runner_helpers import started

from app.runtime import SimulationRunner
from server.api import create_app

API_BASE = "http://127.0.0.1:8000"  # the default policy's own origin
HEADERS = {"X-Scanguide-Session": "test"}
#: stratus_line's hand starts the 60 mm sweep at 0.5 s, at 10 mm/s: by 7.5 s it is over.
SWEPT_S = 7.5


@pytest.fixture(scope="module")
def runner() -> Iterator[SimulationRunner]:
    with started("stratus_line") as runner:
        yield runner


@pytest.fixture(scope="module")
def client(runner: SimulationRunner) -> Iterator[TestClient]:
    with TestClient(create_app(runner), base_url=API_BASE, headers=HEADERS) as client:
        yield client


def _finished(client: TestClient, job: int, timeout: float = 240.0) -> dict:  # type: ignore[type-arg]
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        answer = client.get(f"/api/stratus/reconstruct/{job}")
        assert answer.status_code == 200, answer.text
        status = answer.json()
        assert 0.0 <= status["progress"] <= 1.0
        if status["state"] in ("done", "failed"):
            return status  # type: ignore[no-any-return]
        time.sleep(0.2)
    raise AssertionError(f"reconstruction {job} did not finish in {timeout} s: {status}")


def test_the_swept_line_reconstructs_narrower_than_one_pose(
    runner: SimulationRunner, client: TestClient
) -> None:
    runner.wait_for(lambda s: s.time > SWEPT_S, timeout=60.0)
    answer = client.post("/api/stratus/reconstruct", json={"tracking_error_um": 0, "seed": 1})
    assert answer.status_code == 202, answer.text
    job = answer.json()["job"]
    # One at a time: a second request while it runs is refused, naming the job.
    again = client.post("/api/stratus/reconstruct")
    assert again.status_code == 409 and str(job) in again.json()["detail"]
    status = _finished(client, job)
    assert status["state"] == "done", status["error"]
    result = status["result"]
    assert result["poses"] >= 20
    single, synthetic = result["single"], result["synthetic"]
    assert synthetic["fwhm_lateral_mm"] < single["fwhm_lateral_mm"]
    assert synthetic["peak_ratio"] == pytest.approx(1.0)  # no unknown error asked for
    assert sorted(status["images"]) == ["single", "synthetic"]
    for name in ("single", "synthetic"):
        image = client.get(f"/api/stratus/reconstruct/{job}/{name}.png")
        assert image.status_code == 200
        assert image.headers["content-type"] == "image/png"
        assert image.content.startswith(b"\x89PNG")
    missing = client.get(f"/api/stratus/reconstruct/{job}/reference.png")
    assert missing.status_code == 404 and "single, synthetic" in missing.json()["detail"]


def test_unknown_jobs_and_bad_options_are_refused_by_name(client: TestClient) -> None:
    unknown = client.get("/api/stratus/reconstruct/987654")
    assert unknown.status_code == 404 and "987654" in unknown.json()["detail"]
    assert client.get("/api/stratus/reconstruct/987654/single.png").status_code == 404
    for bad in (-1.0, "20", True):
        answer = client.post("/api/stratus/reconstruct", json={"tracking_error_um": bad})
        assert answer.status_code == 422, (bad, answer.text)
        assert answer.json()["detail"][0]["loc"] == ["body", "tracking_error_um"]
    nan = client.post(
        "/api/stratus/reconstruct",
        content=b'{"tracking_error_um": NaN}',
        headers={"content-type": "application/json"},
    )
    assert nan.status_code == 422 and "tracking_error_um" in nan.text
    seed = client.post("/api/stratus/reconstruct", json={"seed": -3})
    assert seed.status_code == 422 and seed.json()["detail"][0]["loc"] == ["body", "seed"]
    extra = client.post("/api/stratus/reconstruct", json={"sigma": 3})
    assert extra.status_code == 422 and "sigma" in extra.text


def test_without_a_session_header_nothing_is_submitted(client: TestClient) -> None:
    answer = client.post("/api/stratus/reconstruct", headers={"X-Scanguide-Session": ""}, json={})
    assert answer.status_code in (400, 403), answer.text


def test_an_exercise_without_stratus_is_a_conflict() -> None:
    runner = SimulationRunner("free")
    runner.start()
    try:
        with TestClient(create_app(runner), base_url=API_BASE, headers=HEADERS) as client:
            answer = client.post("/api/stratus/reconstruct")
        assert answer.status_code == 409
        assert "no [stratus] table" in answer.json()["detail"] and "free" in answer.json()["detail"]
    finally:
        runner.stop()


def test_a_sweep_not_yet_started_fails_with_its_pose_count() -> None:
    runner = SimulationRunner("stratus_line")
    runner.start()
    try:
        runner.pause(True)  # before [stratus].start = 0.5 s: no pose of the sweep yet
        with TestClient(create_app(runner), base_url=API_BASE, headers=HEADERS) as client:
            job = client.post("/api/stratus/reconstruct").json()["job"]
            status = _finished(client, job)
            assert status["state"] == "failed" and status["result"] is None
            assert "recorded pose(s) from [stratus].start on" in status["error"]
            image = client.get(f"/api/stratus/reconstruct/{job}/synthetic.png")
            assert image.status_code == 404 and "failed" in image.json()["detail"]
    finally:
        runner.stop()
