"""The training API over a real simulation thread and a real SQLite file: trainees, attempts
recorded live at 100 Hz, finished and scored, their samples and pages; bad input is a 4xx and
nothing is lost. And a `kill -9` of a real `scanguide serve` mid-attempt loses at most 1 s."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from browser_helpers import free_port
from fastapi.testclient import TestClient
from runner_helpers import training_client

from app.runtime import SimulationRunner
from app.training.store import TrainingStore

HEADERS = {"X-Scanguide-Session": "trainer"}
REPO = Path(__file__).resolve().parent.parent
SCANGUIDE = Path(sys.executable).parent / "scanguide"


@pytest.fixture()
def client(tmp_path: Path) -> Iterator[tuple[TestClient, SimulationRunner, TrainingStore]]:
    with training_client(tmp_path / "records.db", HEADERS) as parts:
        yield parts


def test_a_trainees_attempt_is_recorded_live_finished_and_scored(
    client: tuple[TestClient, SimulationRunner, TrainingStore],
) -> None:
    c, runner, store = client
    r = c.post("/api/trainees", json={"name": "Ana"})
    assert r.status_code == 201 and r.json()["name"] == "Ana"
    ana = r.json()["id"]
    assert [t["name"] for t in c.get("/api/trainees").json()] == ["Ana"]
    r = c.post(
        "/api/attempts", json={"trainee_id": ana, "exercise": "stratus_line", "guided": True}
    )
    assert r.status_code == 201, r.text
    attempt = r.json()
    assert attempt["outcome"] == "running" and attempt["exercise"] == "stratus_line"
    runner.wait_for(lambda s: s.exercise == "stratus_line", timeout=5.0)
    # One attempt at a time in this simulation.
    again = {"trainee_id": ana, "exercise": "free", "guided": False}
    assert c.post("/api/attempts", json=again).status_code == 409
    c.patch("/api/fixtures/skin", json={"enabled": False})  # an event during the attempt
    c.patch("/api/fixtures/skin", json={"enabled": True})
    runner.wait_for(lambda s: s.time > 2.0, timeout=20.0)
    r = c.post(f"/api/attempts/{attempt['id']}/finish")
    assert r.status_code == 200, r.text
    done = r.json()
    assert done["outcome"] == "finished" and 0 <= done["score"]["total"] <= 100
    assert {t["name"] for t in done["score"]["terms"]} >= {"path_mean", "coverage"}
    assert c.post(f"/api/attempts/{attempt['id']}/finish").status_code == 409  # twice
    samples = c.get(f"/api/attempts/{attempt['id']}/samples").json()
    n = len(samples["t"])
    assert n >= 150 and abs(samples["t"][1] - samples["t"][0] - 0.01) < 1e-9  # 100 Hz
    assert len(samples["tip_position"]) == n and len(samples["fixture_errors"]["lateral_line"]) == n
    kinds = [e.kind for e in store.events(attempt["id"])]
    assert kinds == ["fixture_toggled", "fixture_toggled"]
    page = c.get(f"/attempts/{attempt['id']}")
    assert page.status_code == 200 and page.text.count("data:image/png;base64,") >= 4
    trainee_page = c.get(f"/trainees/{ana}")
    assert (
        trainee_page.status_code == 200 and f'href="/attempts/{attempt["id"]}"' in trainee_page.text
    )


def test_bad_input_is_a_4xx_and_changes_nothing(
    client: tuple[TestClient, SimulationRunner, TrainingStore],
) -> None:
    c, runner, store = client
    ana = c.post("/api/trainees", json={"name": "Ana"}).json()["id"]
    for body in ({"name": ""}, {"name": 5}, {"name": "x" * 101}, {"name": "Ana"}):
        r = c.post("/api/trainees", json=body)
        assert r.status_code == 422, (body, r.text)
    cases = [
        ({"trainee_id": 999, "exercise": "free", "guided": True}, 404),
        ({"trainee_id": ana, "exercise": "nope", "guided": True}, 422),
        ({"trainee_id": ana, "exercise": "free", "guided": "yes"}, 422),
        ({"trainee_id": "1", "exercise": "free", "guided": True}, 422),
    ]
    for body, code in cases:
        r = c.post("/api/attempts", json=body)
        assert r.status_code == code, (body, r.text)
    for path in ("/api/attempts/999", "/api/attempts/999/samples", "/attempts/999", "/trainees/9"):
        assert c.get(path).status_code == 404, path
    assert c.post("/api/attempts/999/finish").status_code == 404
    assert store.attempts() == [] and len(store.trainees()) == 1
    assert runner.recorder is None


def _serve(db: Path) -> tuple[subprocess.Popen[bytes], httpx.Client]:
    view_port, api_port = free_port(), free_port()
    while api_port == view_port:
        api_port = free_port()
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [str(SCANGUIDE), "serve", "--port", str(view_port), "--api-port", str(api_port)]
        + ["--db", str(db), "--exercise", "free"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )
    api = httpx.Client(base_url=f"http://127.0.0.1:{api_port}", headers=HEADERS, timeout=30)
    deadline = time.monotonic() + 60
    while True:
        assert proc.poll() is None and time.monotonic() < deadline, "serve did not start"
        try:
            if api.get("/api/state").status_code == 200:
                return proc, api
        except httpx.TransportError:
            time.sleep(0.2)


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat[stat.rfind(")") + 2] not in "ZX"


def _running_attempt(api: httpx.Client, seconds: float) -> tuple[int, dict[str, object]]:
    """Start an attempt in a station; after ``seconds`` of it, its live record."""
    ana = api.post("/api/trainees", json={"name": "Ana"}).json()["id"]
    body = {"trainee_id": ana, "exercise": "stratus_line", "guided": True}
    started = api.post("/api/attempts", json=body)
    assert started.status_code == 201, started.text
    attempt = int(started.json()["id"])
    time.sleep(seconds)
    live = {a["attempt_id"]: a for a in api.get("/api/live").json()}
    return attempt, live[attempt]


@pytest.mark.parametrize("victim", ["server", "station"])
def test_kill_9_mid_attempt_loses_at_most_a_second(tmp_path: Path, victim: str) -> None:
    """kill -9 of `scanguide serve`, or of the station process recording the attempt: the
    file stays sound, the attempt is marked interrupted, ≤ 1 s of samples is lost, and no
    station outlives its server."""
    db = tmp_path / "records.db"
    proc, api = _serve(db)
    station = 0
    try:
        attempt, live = _running_attempt(api, 3.0)
        station = int(live["station_pid"])  # type: ignore[call-overload]
        sim_time = float(live["time"])  # type: ignore[arg-type]
        assert station != proc.pid and _alive(station)
        os.kill(proc.pid if victim == "server" else station, signal.SIGKILL)
        if victim == "station":  # the server notices and marks it
            deadline = time.monotonic() + 10
            while api.get(f"/api/attempts/{attempt}").json()["outcome"] == "running":
                assert time.monotonic() < deadline, "the dead station's attempt stays running"
                time.sleep(0.1)
            finish = api.post(f"/api/attempts/{attempt}/finish")
            assert finish.status_code == 409, finish.text  # interrupted: nothing to finish
    finally:
        api.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(20)
    deadline = time.monotonic() + 15
    while station and _alive(station):  # a killed server's station sees its pipe close
        assert time.monotonic() < deadline, "the station outlived its server"
        time.sleep(0.1)
    with sqlite3.connect(db) as raw:
        assert raw.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    with TrainingStore(db) as store:
        record = store.attempt(attempt)
        assert record.outcome == "interrupted"
        samples = store.samples(attempt)
        assert sim_time > 2.0
        lost = sim_time - float(samples.t[-1])
        assert lost <= 1.0, (sim_time, float(samples.t[-1]))
        print(f"kill -9 of the {victim}: {samples.t.size} samples kept, {lost:.3f} s lost")


def test_a_failing_recorder_is_dropped_and_the_loop_goes_on() -> None:
    class Broken:
        aborted = False

        def after_step(self) -> None:
            raise OSError("disk gone")

        def event(self, kind: str, detail: object = None) -> None:
            pass

        def abort(self) -> None:
            Broken.aborted = True

    runner = SimulationRunner("free")
    runner.start()
    try:
        runner.run_session(runner.new_session("free"), Broken())
        seq = runner.latest.seq
        runner.wait_for(lambda s: s.seq > seq + 50, timeout=5.0)  # still cycling
        assert runner.recorder is None and runner.running
        deadline = time.monotonic() + 2.0
        while not Broken.aborted and time.monotonic() < deadline:
            time.sleep(0.01)
        assert Broken.aborted
    finally:
        runner.stop()


def test_plan_steps_live_attempts_and_a_replay(
    client: tuple[TestClient, SimulationRunner, TrainingStore],
) -> None:
    c, runner, store = client
    plan = c.get("/api/plan").json()
    assert plan["name"] == "stratus" and plan["steps"][0]["name"] == "hard_fixtures"
    ana = c.post("/api/trainees", json={"name": "Ana"}).json()["id"]
    bad = [
        ({"step": "nope", "exercise": "stratus_line"}, "unknown step 'nope'"),
        ({"step": "contact_guided", "exercise": "stratus_line"}, "attempt at 'stratus_force'"),
    ]
    for extra, message in bad:
        r = c.post("/api/attempts", json={"trainee_id": ana, "guided": True, **extra})
        assert r.status_code == 422 and message in r.text, r.text
    assert store.attempts() == []
    body = {"trainee_id": ana, "exercise": "stratus_line", "guided": True, "step": "wider_line"}
    r = c.post("/api/attempts", json=body)
    assert r.status_code == 201, r.text
    attempt = r.json()
    assert attempt["parameters"]["step"] == "wider_line"
    assert "fixtures.lateral_line.eps=0.001" in attempt["parameters"]["overrides"]
    runner.wait_for(  # (snapshots of the exercise before may still be published first)
        lambda s: (
            s.exercise == "stratus_line"
            and s.fixture("lateral_line").params["eps"] == pytest.approx(0.001)
        )
    )
    deadline = time.monotonic() + 10
    while True:  # the running score appears once samples are stored
        live = c.get("/api/live").json()
        assert [a["attempt_id"] for a in live] == [attempt["id"]]
        if live[0]["running_score"] is not None:
            break
        assert time.monotonic() < deadline, live
        time.sleep(0.2)
    assert 0 <= live[0]["running_score"] <= 100 and live[0]["time"] > 0
    # One shared simulation has no read-only view: the watch page says so.
    watch = c.get(f"/attempts/{attempt['id']}/watch", follow_redirects=False)
    assert watch.status_code == 409 and "shared simulation" in watch.text
    time.sleep(1.0)
    assert c.post(f"/api/attempts/{attempt['id']}/finish").status_code == 200
    mine = c.get(f"/api/trainees/{ana}/attempts").json()
    assert [a["id"] for a in mine] == [attempt["id"]] and mine[0]["outcome"] == "finished"
    assert c.get("/api/live").json() == []
    # The replay: its own process and viewer, which serves the viser client.
    r = c.get(f"/attempts/{attempt['id']}/replay", follow_redirects=False)
    assert r.status_code == 303, r.text
    url = r.headers["location"]
    assert httpx.get(url, timeout=10).status_code == 200
    again = c.get(f"/attempts/{attempt['id']}/replay", follow_redirects=False)
    assert again.headers["location"] == url  # one replay per attempt, reused
    assert c.get("/attempts/999/replay").status_code == 404
    empty = store.start_attempt(ana, "free", guided=True, parameters={}, seed=1)
    store.abort_attempt(empty.id)
    r = c.get(f"/attempts/{empty.id}/replay")
    assert r.status_code == 409 and "0 samples" in r.text
    r = c.get(f"/attempts/{empty.id}")
    assert r.status_code == 409  # no report of nothing
    assert c.get(f"/api/trainees/{9}/attempts").status_code == 404
