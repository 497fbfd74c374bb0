"""Helpers for the tests that run a real simulation thread (`SimulationRunner`) and its API."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

from fastapi.testclient import TestClient

from app.runtime import SimulationRunner
from app.training.store import TrainingStore
from server.api import create_app

API_BASE = "http://127.0.0.1:8000"


@contextlib.contextmanager
def started(exercise: str) -> Iterator[SimulationRunner]:
    """A started runner of `exercise`, stopped on exit."""
    runner = SimulationRunner(exercise)
    runner.start()
    try:
        yield runner
    finally:
        runner.stop()


@contextlib.contextmanager
def training_client(
    db: Path, headers: dict[str, str]
) -> Iterator[tuple[TestClient, SimulationRunner, TrainingStore]]:
    """(client, runner, store): the API over a started "free" runner and a training store."""
    store = TrainingStore(db)
    try:
        with started("free") as runner:
            app = create_app(runner, store=store)
            with TestClient(app, base_url=API_BASE, headers=headers) as client:
                yield client, runner, store
    finally:
        store.close()
