"""What the API documents and tells a browser: typed OpenAPI responses (the same JSON as
before), a description on every operation, the reason of a body that is not JSON, and links
built on the host the browser used (a server bound to 0.0.0.0 is not reachable at 0.0.0.0)."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from runner_helpers import started

from app.runtime import SimulationRunner
from app.training.store import Attempt, TrainingStore
from server.api import create_app, snapshot_json
from server.pages import for_browser
from server.schemas import StateOut
from server.security import AccessPolicy
from server.stations import LiveInfo

API_BASE = "http://127.0.0.1:8000"
HEADERS = {"X-Scanguide-Session": "docs-test"}
REMOTE = {"Host": "192.168.1.20:8000"}


@pytest.fixture(scope="module")
def runner() -> Iterator[SimulationRunner]:
    with started("stratus_line") as runner:
        yield runner


@pytest.fixture(scope="module")
def client(runner: SimulationRunner) -> Iterator[TestClient]:
    app = create_app(runner, viser_url="http://127.0.0.1:8080")
    with TestClient(app, base_url=API_BASE, headers=HEADERS) as client:
        yield client


# ----- typed OpenAPI responses ----------------------------------------------------------------

#: Operations whose 200 answer is a named, typed schema, and that schema's name.
TYPED = {
    ("get", "/api/state"): "StateOut",
    ("get", "/api/exercises"): "ExercisesOut",
    ("post", "/api/exercise"): "StateOut",
    ("post", "/api/reset"): "StateOut",
    ("patch", "/api/fixtures/{fixture_id}"): "FixtureOut",
    ("post", "/api/handle/take"): "HolderOut",
    ("post", "/api/handle/release"): "HolderOut",
    ("post", "/api/handle"): "HandleSeqOut",
    ("post", "/api/handle/snap"): "HandleSeqOut",
    ("patch", "/api/controller"): "ControllerOut",
    ("post", "/api/pause"): "PauseOut",
}


def _resolve(openapi: dict[str, Any], schema: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in schema:
        schema = openapi["components"]["schemas"][schema["$ref"].rsplit("/", 1)[1]]
    return schema


def test_state_exercises_fixtures_handle_and_controller_answers_are_typed(
    client: TestClient,
) -> None:
    openapi = client.get("/openapi.json").json()
    for (method, path), name in TYPED.items():
        schema = openapi["paths"][path][method]["responses"]["200"]["content"]["application/json"]
        ref = schema["schema"]["$ref"]
        assert ref == f"#/components/schemas/{name}", (method, path, ref)
        properties = _resolve(openapi, schema["schema"])["properties"]
        assert properties and all(
            "type" in p or "$ref" in p or "anyOf" in p or "allOf" in p for p in properties.values()
        ), (path, properties)
    state = openapi["components"]["schemas"]["StateOut"]["properties"]
    handle = _resolve(openapi, state["handle"])["properties"]
    assert handle["scripted"]["type"] == "boolean"
    assert _resolve(openapi, state["tip"])["properties"]["wxyz"]["maxItems"] == 4
    fixture = openapi["components"]["schemas"]["FixtureOut"]["properties"]
    assert set(fixture["state"]["enum"]) == {"satisfied", "active", "violated", "disabled"}
    # Units are in the descriptions.
    force = _resolve(openapi, state["force"])["properties"]
    assert "N" in force["contact_n"]["description"].split()
    assert "µs" in state["solve_time_us"]["description"]
    assert "rad" in state["orientation_error_rad"]["description"]
    assert (
        "m/s"
        in openapi["components"]["schemas"]["ControllerOut"]["properties"]["max_linear_speed"][
            "description"
        ]
    )


def test_every_operation_has_a_summary_and_a_description(tmp_path: Path) -> None:
    runner = SimulationRunner("free")  # (not started: the schema alone)
    store = TrainingStore(tmp_path / "records.db")
    try:
        openapi = create_app(runner, store=store).openapi()
    finally:
        store.close()
    operations = [
        (method, path, op)
        for path, item in openapi["paths"].items()
        for method, op in item.items()
        if method in {"get", "post", "put", "patch", "delete"}
    ]
    assert len(operations) > 25
    missing = [(m, p) for m, p, op in operations if not op.get("description", "").strip()]
    assert missing == []
    assert all(op.get("summary") for _, _, op in operations)
    # The training records' answers are typed too.
    for path, name in {
        "/api/attempts/{attempt_id}/samples": "SamplesOut",
        "/api/trainees/{trainee_id}/compare": "ComparisonOut",
        "/api/attempts/{attempt_id}": "AttemptOut",
    }.items():
        content = openapi["paths"][path]["get"]["responses"]["200"]["content"]
        assert content["application/json"]["schema"]["$ref"].endswith(f"/{name}"), path


def _shape(value: Any) -> Any:
    """The JSON's shape: keys (recursively) and the kinds of its leaves (ints and floats alike)."""
    if isinstance(value, dict):
        return {k: _shape(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_shape(v) for v in value]
    if isinstance(value, bool) or value is None:
        return type(value).__name__
    if isinstance(value, int | float):
        return "number"
    return type(value).__name__


def test_the_answers_are_the_snapshot_json_unchanged(
    client: TestClient, runner: SimulationRunner
) -> None:
    runner.wait_for(lambda s: s.time > 0.05, timeout=5.0)
    # The model keeps every key and value of the snapshot's JSON (what the stream sends).
    snapshot = runner.latest
    expected = json.loads(json.dumps(snapshot_json(snapshot)))
    assert StateOut.model_validate(snapshot_json(snapshot)).model_dump(mode="json") == expected
    # And the route answers the same shape (the state itself moves on every 2 ms).
    answer = client.get("/api/state").json()
    assert _shape(answer) == _shape(expected)
    assert answer["handle"]["scripted"] is True and answer["fixtures"][0]["id"] == "lateral_line"
    controller = client.patch("/api/controller", json={"gain": 20.0}).json()
    assert controller == dict(runner.latest.controller)
    fixture = client.patch("/api/fixtures/skin", json={"enabled": True}).json()
    assert set(fixture) == set(snapshot_json(runner.latest)["fixtures"][2])
    exercises = client.get("/api/exercises").json()
    assert set(exercises) == {"current", "exercises"}
    assert set(exercises["exercises"][0]) == {"name", "description"}
    assert client.post("/api/handle/take").json() == {"holder": "api-docs-test"}
    assert client.post("/api/handle/release").json() == {"holder": None}
    assert set(client.post("/api/handle/snap").json()) == {"handle_seq"}
    assert client.post("/api/pause", json={"paused": False}).json() == {"paused": False}


# ----- a body that is not JSON keeps its reason -----------------------------------------------

BAD_JSON = [
    ('{"paused": true,}', "Expecting property name enclosed in double quotes", 1, 17),
    ("{", "Expecting property name enclosed in double quotes", 1, 2),
    ('{"paused": tru}', "Expecting value", 1, 12),
    ('{"paused": true}\n{"paused": false}', "Extra data", 2, 1),
    ('{"paused"\n  true}', "Expecting ':' delimiter", 2, 3),
    ("[1, 2", "Expecting ',' delimiter", 1, 6),
    ('{"paused": "no end}', "Unterminated string starting at", 1, 12),
]


@pytest.mark.parametrize(("body", "reason", "line", "column"), BAD_JSON)
def test_bad_json_says_the_decoders_reason_where_and_echoes_the_text(
    client: TestClient, body: str, reason: str, line: int, column: int
) -> None:
    response = client.post("/api/pause", content=body, headers={"Content-Type": "application/json"})
    assert response.status_code == 422
    (item,) = response.json()["detail"]
    assert item["type"] == "json_invalid" and item["loc"] == ["body"]
    assert item["ctx"]["error"] == reason
    assert (item["ctx"]["line"], item["ctx"]["column"]) == (line, column)
    assert reason in item["msg"] and f"line {line}, column {column}" in item["msg"]
    assert item["input"] == body  # the text itself, not FastAPI's {}
    assert "JSON decode error" not in response.text


def test_a_long_bad_body_is_echoed_around_the_error_and_a_deep_one_is_a_422_too(
    client: TestClient,
) -> None:
    body = '{"paused": "' + "a" * 5000 + '" x}'
    (item,) = client.post(
        "/api/pause", content=body, headers={"Content-Type": "application/json"}
    ).json()["detail"]
    assert item["ctx"]["error"] == "Expecting ',' delimiter" and item["ctx"]["column"] == 5015
    assert item["input"].startswith("…") and item["input"].endswith('" x}')
    assert len(item["input"]) <= 201
    deep = client.post(
        "/api/pause", content="[" * 50_000, headers={"Content-Type": "application/json"}
    )
    assert deep.status_code == 422, deep.text  # (FastAPI: a bare 400 "error parsing the body")
    assert deep.json()["detail"][0]["type"] == "json_invalid"
    assert "too deeply" in deep.json()["detail"][0]["msg"]


# ----- links on the host the browser used -----------------------------------------------------


def test_for_browser_keeps_scheme_port_path_and_query() -> None:
    remote = "192.168.1.20:8000"
    assert for_browser("http://0.0.0.0:8080", remote) == "http://192.168.1.20:8080"
    assert (
        for_browser("http://0.0.0.0:8091/?token=t", remote) == "http://192.168.1.20:8091/?token=t"
    )
    assert for_browser("https://0.0.0.0:8443/x#y", "[fe80::1]:8000") == "https://[fe80::1]:8443/x#y"
    assert for_browser("http://:::8080", "10.0.0.5") == "http://10.0.0.5:8080"  # bound to ::
    assert for_browser("http://0.0.0.0:8080", None) == "http://0.0.0.0:8080"  # no Host
    assert for_browser(None, remote) is None


class _FakeStations:
    """An AttemptHost whose attempts 'run' in stations bound to 0.0.0.0 (nothing runs)."""

    def __init__(self, store: TrainingStore) -> None:
        self.store = store
        self.running: dict[int, int] = {}

    def start(
        self,
        trainee_id: int,
        exercise: str,
        *,
        guided: bool,
        overrides: Sequence[str] = (),
        plan_step: tuple[str, str] | None = None,
    ) -> tuple[int, str | None]:
        attempt = self.store.start_attempt(
            trainee_id, exercise, guided=guided, parameters={}, seed=1
        )
        self.running[attempt.id] = trainee_id
        return attempt.id, f"http://0.0.0.0:{9000 + attempt.id}/?token=secret"

    def finish(self, attempt_id: int) -> Attempt:
        raise NotImplementedError

    def watch_url(self, attempt_id: int) -> str:
        return f"http://0.0.0.0:{9500 + attempt_id}/?token=secret"

    def live(self) -> list[LiveInfo]:
        return [
            LiveInfo(
                a, t, "stratus_line", True, None, f"http://0.0.0.0:{9000 + a}/?token=secret", 0.0, 1
            )
            for a, t in self.running.items()
        ]

    def close(self) -> None:
        pass


@pytest.fixture()
def remote(tmp_path: Path, runner: SimulationRunner) -> Iterator[TestClient]:
    """The app as `scanguide serve --host 0.0.0.0` builds it (no token, to keep it short)."""
    store = TrainingStore(tmp_path / "records.db")
    access = AccessPolicy("0.0.0.0", ports=[8000, 8080], token=None)
    app = create_app(
        runner,
        viser_url="http://0.0.0.0:8080",
        access=access,
        store=store,
        attempts=_FakeStations(store),
    )
    try:
        with TestClient(app, base_url=API_BASE, headers=HEADERS) as client:
            yield client
    finally:
        store.close()


def test_the_landing_page_links_the_view_on_the_browsers_host(remote: TestClient) -> None:
    page = remote.get("/", headers=REMOTE)
    assert page.status_code == 200
    assert 'href="http://192.168.1.20:8080"' in page.text and "0.0.0.0" not in page.text
    assert 'href="http://127.0.0.1:8080"' in remote.get("/").text  # (Host: 127.0.0.1:8000)
    health = remote.get("/api/health", headers=REMOTE).json()
    assert "0.0.0.0" not in str(health)


def test_attempt_view_urls_and_the_watch_redirect_use_the_browsers_host(
    remote: TestClient,
) -> None:
    ana = remote.post("/api/trainees", json={"name": "Ana"}, headers=REMOTE).json()["id"]
    body = {"trainee_id": ana, "exercise": "stratus_line", "guided": True}
    attempt = remote.post("/api/attempts", json=body, headers=REMOTE)
    assert attempt.status_code == 201, attempt.text
    attempt_id = attempt.json()["id"]
    assert attempt.json()["view_url"] == f"http://192.168.1.20:{9000 + attempt_id}/?token=secret"
    (live,) = remote.get("/api/live", headers=REMOTE).json()
    assert live["view_url"] == f"http://192.168.1.20:{9000 + attempt_id}/?token=secret"
    watch = remote.get(f"/attempts/{attempt_id}/watch", headers=REMOTE, follow_redirects=False)
    assert watch.status_code == 303
    assert watch.headers["location"] == f"http://192.168.1.20:{9500 + attempt_id}/?token=secret"
    # From the machine itself: its own loopback address.
    local = remote.get(f"/attempts/{attempt_id}/watch", follow_redirects=False)
    assert local.headers["location"].startswith("http://127.0.0.1:")


def test_the_state_still_answers_fast_with_its_response_model(client: TestClient) -> None:
    client.get("/api/state")
    t0 = time.perf_counter()
    for _ in range(50):
        assert client.get("/api/state").status_code == 200
    per_request = (time.perf_counter() - t0) / 50
    print(f"\nGET /api/state: {per_request * 1e3:.2f} ms per request (TestClient)")
    assert per_request < 0.05
