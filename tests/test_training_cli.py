"""Headless scripted attempts recorded as a trainee's (`scanguide run … --trainee NAME`), listed,
scored and reported from the command line; bad input is one line and exit 2, and nothing is lost."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.training.store import TrainingStore

SCANGUIDE = [sys.executable, "-m", "app.cli"]


@pytest.fixture(scope="module")
def db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("training") / "records.db"
    assert main(["run", "stratus_line", "--trainee", "Ana", "--db", str(path)]) == 0
    args = ["run", "stratus_line", "--trainee", "Ana", "--unguided", "--db", str(path)]
    assert main(args) == 0
    return path


def test_scripted_attempts_are_recorded_scored_and_listed(
    db: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with TrainingStore(db) as store:
        (ana,) = store.trainees()
        guided, unguided = store.attempts(ana.id)
        assert (guided.guided, unguided.guided) == (True, False)
        assert guided.outcome == unguided.outcome == "finished"
        assert guided.score is not None and unguided.score is not None
        # The guidance shows: the unguided sweep (the hand's pushes unopposed) scores far lower.
        assert guided.score["total"] > 90 > 50 > unguided.score["total"]
        samples = store.samples(guided.id)
        assert 640 <= samples.t.size <= 660  # 6.5 s of stratus_line at 100 Hz
        assert float(samples.t[1] - samples.t[0]) == pytest.approx(0.01)
    capsys.readouterr()
    assert main(["trainees", "--db", str(db)]) == 0
    assert "Ana" in capsys.readouterr().out
    assert main(["attempts", "--trainee", str(ana.id), "--db", str(db)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 and "unguided" in lines[1] and "finished" in lines[0]


def test_report_of_a_stored_attempt(db: Path, tmp_path: Path) -> None:
    assert main(["report", "1", "--out", str(tmp_path / "r"), "--db", str(db)]) == 0
    page = (tmp_path / "r" / "report.html").read_text()
    assert "Ana: stratus_line, guided, attempt 1" in page
    assert page.count("data:image/png;base64,") >= 4


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["attempts", "--trainee", "99"], "unknown trainee id 99"),
        (["report", "99", "--out", "{tmp}/x"], "unknown attempt id 99"),
    ],
)
def test_unknown_ids_are_one_line_and_exit_2(
    db: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    argv = [a.replace("{tmp}", str(tmp_path)) for a in args] + ["--db", str(db)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    with TrainingStore(db) as store:  # nothing lost
        assert len(store.attempts()) == 2


def test_a_corrupt_database_is_one_line_and_left_untouched(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.db"
    bad.write_bytes(b"not a database, just bytes " * 100)
    before = bad.read_bytes()
    assert main(["run", "free", "--seconds", "0.1", "--trainee", "Ana", "--db", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0]
    assert bad.read_bytes() == before


def test_ctrl_c_during_a_recorded_run_keeps_the_attempt_as_aborted(tmp_path: Path) -> None:
    db = tmp_path / "records.db"
    proc = subprocess.Popen(
        [*SCANGUIDE, "run", "stratus_line", "--seconds", "60", "--trainee", "Bo", "--db", str(db)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # wait until samples are on disk
        time.sleep(0.5)
        if db.exists():
            with TrainingStore(db) as store:
                attempts = store.attempts()
                if attempts and store.samples(attempts[0].id).t.size > 100:
                    break
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    with TrainingStore(db) as store:
        (attempt,) = store.attempts()
        assert attempt.outcome == "aborted"
        assert store.samples(attempt.id).t.size > 100  # what was recorded is kept


def test_export_from_the_command_line(
    db: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import pyarrow.parquet as pq

    out = tmp_path / "records"
    assert main(["export", "--format", "parquet", "--out", str(out), "--db", str(db)]) == 0
    attempts = pq.read_table(out / "attempts.parquet").to_pylist()
    assert [a["guided"] for a in attempts] == [True, False]
    assert pq.read_table(out / "samples.parquet").num_rows > 1000
    capsys.readouterr()
    assert (
        main(["export", "--format", "csv", "--out", str(out), "--attempt", "99", "--db", str(db)])
        == 2
    )
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_guided_against_unguided_shows_the_guided_attempts_smaller_path_error(db: Path) -> None:
    from fastapi.testclient import TestClient

    from app.runtime import SimulationRunner
    from app.training.compare import compare
    from server.api import create_app

    with TrainingStore(db) as store:
        comparison = compare(store, 1, "stratus_line")
        assert len(comparison.pairs) == 1
        path = comparison.difference("path_mean")
        assert path.guided[0] < 0.5 < 2.0 < path.unguided[0]  # mm: on the line vs pushed off
        assert path.mean > 1.0 and np.isnan(path.spread)  # one pair: no spread yet
        assert comparison.difference("total").mean < -50  # unguided − guided points
        runner = SimulationRunner("free")
        runner.start()
        try:
            app = create_app(runner, store=store)
            with TestClient(app, base_url="http://127.0.0.1:8000") as client:
                body = client.get("/api/trainees/1/compare", params={"exercise": "stratus_line"})
                assert body.status_code == 200
                (mean,) = [
                    d["mean"] for d in body.json()["differences"] if d["name"] == "path_mean"
                ]
                assert mean == pytest.approx(path.mean)
                page = client.get("/trainees/1/compare/stratus_line")
                assert page.status_code == 200 and "guided against unguided" in page.text
                assert 'href="/trainees/1/compare/stratus_line"' in client.get("/trainees/1").text
                assert client.get("/trainees/9/compare/stratus_line").status_code == 404
        finally:
            runner.stop()


def test_serve_on_a_corrupt_database_is_one_line_exit_2_and_left_untouched(
    tmp_path: Path,
) -> None:
    from browser_helpers import free_port, port_is_free

    bad = tmp_path / "bad.db"
    bad.write_bytes(b"SQLite format 3\x00" + b"\xff" * 4000)  # a header, then garbage
    before = bad.read_bytes()
    view, api = free_port(), free_port()
    while api == view:
        api = free_port()
    result = subprocess.run(
        [*SCANGUIDE, "serve", "--db", str(bad), "--port", str(view), "--api-port", str(api)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2, result.stderr
    err = result.stderr.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and "Traceback" not in result.stderr, err
    assert bad.read_bytes() == before
    assert port_is_free(view) and port_is_free(api)
