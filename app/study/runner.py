"""Run a study: every run headless, on a process pool (default) or on Ray, into one Parquet file.

    rows = run_study(load_study("studies/n_eps.toml"), Path("out"))        # local process pool
    rows = run_study(spec, Path("out"), ray_address="local")               # a local Ray (--ray)
    rows = run_study(spec, Path("out"), ray_address="10.0.0.5:6379")       # a cluster

`DIR/results.parquet` has one row per run: `run_id`, `exercise`, `seed`, `seconds`, one column
per factor (named by its `--set` key), `status` ("ok" or "failed"), `error` (the exception, for a
failed run), `run_wall_s` (wall time of the run, load included), and every number of the run's
summary (`Session.summary`, flattened with dots: `fixtures.lateral_line.error.max` [m],
`solve_time_us.p50` [µs], `realtime_factor`, …), and two of the study's own: how far the tip
stayed from the handle (`tracking.*`, what the fixtures and W took from the operator) and each
tip curve's error by local curvature (`corner.*`). A run is a pure function of its exercise,
factor values, seed and seconds, so the same seeds give the same rows on the pool and on Ray
(wall-clock columns aside: `run_wall_s`, `wall_time_s`, `realtime_factor`, `*_time_us.*`).

Resumable: rows already in the file (by `run_id`) are skipped, failed ones too unless
`retry_failed`. The file is rewritten (atomically: a temporary file, then a rename) every
`FLUSH_S` seconds while the study runs and when it ends or is interrupted, so an interrupted
study loses at most that much work. A failing run is a row with its error, never the study's end.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import multiprocessing
import os
import threading
import time
import traceback
from collections.abc import Callable, Generator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .spec import Run, StudySpec

RESULTS_FILE = "results.parquet"
#: Seconds between rewrites of the results file while a study runs.
FLUSH_S = 5.0
#: Columns that hold wall-clock measurements (they differ between two runs of the same run).
WALL_CLOCK_COLUMNS = ("run_wall_s", "wall_time_s", "realtime_factor")
FACTORS_METADATA = "scanguide.factors"


def is_wall_clock(column: str) -> bool:
    """Whether a column is a wall-clock measurement (differs between runs of the same run)."""
    return column in WALL_CLOCK_COLUMNS or "_time_us." in column


def flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    """Numbers, booleans and strings of a nested dict, keyed by dotted paths."""
    out: dict[str, Any] = {}
    if isinstance(tree, dict):
        for key, value in tree.items():
            out.update(flatten(value, f"{prefix}{key}."))
    elif isinstance(tree, bool | int | float | str) and prefix:
        out[prefix[:-1]] = tree
    return out


#: Curvature bins [1/m] of the corner metrics: radius > 100 mm, 10–100 mm, 1–10 mm, < 1 mm.
CURVATURE_BINS = (0.0, 10.0, 100.0, 1000.0, math.inf)


def _bin_name(lo: float, hi: float) -> str:
    return f"kappa_{lo:g}_{hi:g}".replace("inf", "up")


def tracking_metrics(
    tip: np.ndarray, tip_wxyz: np.ndarray, handle: np.ndarray, handle_wxyz: np.ndarray
) -> dict[str, float]:
    """How far the tip stayed from the operator's handle: what the fixtures (and W) took.

    Returns `tracking.position_m.{mean,max}` and `tracking.rotation_rad.{mean,max}`.
    """
    distance = np.linalg.norm(tip - handle, axis=1)
    dot = np.abs(np.einsum("ij,ij->i", tip_wxyz, handle_wxyz))
    angle = 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))
    return {
        "tracking.position_m.mean": float(distance.mean()),
        "tracking.position_m.max": float(distance.max()),
        "tracking.rotation_rad.mean": float(angle.mean()),
        "tracking.rotation_rad.max": float(angle.max()),
    }


def corner_metrics(session: Any) -> dict[str, float]:
    """Each tip curve fixture's error by the curve's local curvature at the closest point.

    `corner.<fixture>.<bin>.error_max` and `.error_mean` [m] and `.samples`, bins
    `CURVATURE_BINS` [1/m]: the paper's question of whether the error sits at the sharp turns,
    asked of every run.
    """
    from app.fixtures import CurveFixture

    rec = session.recorder
    tip = np.column_stack([rec.column("tip_x"), rec.column("tip_y"), rec.column("tip_z")])
    out: dict[str, float] = {}
    for fixture in session.fixtures:
        if not isinstance(fixture, CurveFixture) or fixture.frame != "probe_tip":
            continue
        u = np.array([fixture.closest(p)[0] for p in tip])
        d1, d2 = fixture.spline(u, nu=1), fixture.spline(u, nu=2)
        speed = np.maximum(np.linalg.norm(d1, axis=1), 1e-12)
        kappa = np.linalg.norm(np.cross(d1, d2), axis=1) / speed**3
        error = rec.column(f"{fixture.name}_error")
        for lo, hi in itertools.pairwise(CURVATURE_BINS):
            inside = (kappa >= lo) & (kappa < hi)
            key = f"corner.{fixture.name}.{_bin_name(lo, hi)}"
            out[f"{key}.samples"] = int(inside.sum())
            out[f"{key}.error_max"] = float(error[inside].max()) if inside.any() else math.nan
            out[f"{key}.error_mean"] = float(error[inside].mean()) if inside.any() else math.nan
    return out


def _row_head(run: Run) -> dict[str, Any]:
    """What every row of a run starts with: its id, exercise, seed, seconds and factors."""
    return {
        "run_id": run.run_id,
        "exercise": run.exercise,
        "seed": run.seed,
        "seconds": run.seconds,
        **dict(run.factors),
    }


def run_one(run: Run) -> dict[str, Any]:
    """Run one study run headless and return its row (never raises on the run's own failure)."""
    from app.session import Session

    row = _row_head(run)
    t0 = time.perf_counter()
    try:
        session = Session.load(run.exercise, overrides=run.overrides, seed=run.seed)
        seconds = session.duration if run.seconds is None else run.seconds
        steps = int(round(seconds / session.sim.control_dt))
        session.recorder.reserve(steps)
        handle, handle_wxyz = np.empty((steps, 3)), np.empty((steps, 4))
        for k in range(steps):
            session.step()
            handle[k], handle_wxyz[k] = session.handle.position, session.handle.wxyz
        summary = session.summary()
        rec = session.recorder
        tip = np.column_stack([rec.column(c) for c in ("tip_x", "tip_y", "tip_z")])
        tip_wxyz = np.column_stack([rec.column(c) for c in ("qw", "qx", "qy", "qz")])
        summary.update(tracking_metrics(tip, tip_wxyz, handle, handle_wxyz))
        summary.update(corner_metrics(session))
    except Exception as error:  # recorded in the row: one bad run never ends the study
        last = traceback.extract_tb(error.__traceback__)[-1]
        row.update(
            status="failed",
            error=f"{type(error).__name__}: {error} ({Path(last.filename).name}:{last.lineno})",
            run_wall_s=time.perf_counter() - t0,
        )
        return row
    metrics = flatten(summary)
    metrics.pop("exercise", None)
    row.update(status="ok", error=None, run_wall_s=time.perf_counter() - t0, **metrics)
    return row


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The rows of a results file ([] if there is none)."""
    if not path.is_file():
        return []
    return pq.read_table(path).to_pylist()


def write_rows(path: Path, rows: Sequence[dict[str, Any]], factors: Sequence[str] = ()) -> None:
    """Write rows to Parquet atomically (columns: the union of the rows' keys, first seen first).

    The factor columns are named in the file's metadata (`scanguide.factors`, JSON), which is
    how `study plot` tells factors from metrics.
    """
    columns: dict[str, None] = {}
    for row in rows:
        columns.update(dict.fromkeys(row))
    table = pa.Table.from_pylist([{c: row.get(c) for c in columns} for row in rows])
    table = table.replace_schema_metadata({FACTORS_METADATA: json.dumps(list(factors))})
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def _failed(run: Run, error: BaseException) -> dict[str, Any]:
    """The row of a run whose worker died (the run itself never raised to us)."""
    return {
        **_row_head(run),
        "status": "failed",
        "error": f"{type(error).__name__}: {error}",
        "run_wall_s": None,
    }


def _pool(todo: Sequence[Run], workers: int) -> Generator[dict[str, Any], None, None]:
    if workers == 1:
        for run in todo:
            yield run_one(run)
        return
    # fork shares the imported engine; a process with other threads (a server) spawns instead.
    fork = threading.active_count() == 1 and "fork" in multiprocessing.get_all_start_methods()
    context = multiprocessing.get_context("fork" if fork else "spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        futures = {pool.submit(run_one, run): run for run in todo}
        for future in as_completed(futures):
            try:
                yield future.result()
            except Exception as error:  # a worker that died: the run is recorded as failed
                yield _failed(futures[future], error)


def _ray(todo: Sequence[Run], address: str, workers: int) -> Generator[dict[str, Any], None, None]:
    import ray

    started = not ray.is_initialized()
    if started:
        if address == "local":
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(run_one)
        pending = {task.remote(run): run for run in todo}
        waiting = list(pending)
        while waiting:
            done, waiting = ray.wait(waiting, num_returns=1)
            try:
                yield ray.get(done[0])
            except Exception as error:  # the task's worker died
                yield _failed(pending[done[0]], error)
    finally:
        if started:
            ray.shutdown()


def run_study(
    spec: StudySpec,
    out_dir: Path,
    *,
    workers: int | None = None,
    ray_address: str | None = None,
    retry_failed: bool = False,
    progress: bool = True,
    on_row: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run the study's missing runs and write `out_dir/results.parquet`; return all its rows.

    Args:
        spec: The study.
        out_dir: Output folder (created); its results file is resumed if present.
        workers: Processes (or Ray CPUs for a local Ray); default every CPU.
        ray_address: None: a local process pool; "local": a Ray started here with `workers`
            CPUs; else the address of a running Ray cluster (`ray start --head`).
        retry_failed: Run again the runs that failed in the file.
        progress: Show a progress bar (tqdm, on stderr): runs done, rate, ETA.
        on_row: Called with each new row (tests, custom logging).
    """
    from tqdm import tqdm

    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / RESULTS_FILE
    rows = read_rows(path)
    if retry_failed:
        rows = [row for row in rows if row.get("status") != "failed"]
    have = {row["run_id"] for row in rows}
    runs = spec.runs()
    todo = [run for run in runs if run.run_id not in have]
    count = workers or os.cpu_count() or 1
    if count < 1:
        raise ValueError(f"workers must be ≥ 1, got {workers}")
    results = (
        _pool(todo, min(count, max(1, len(todo))))
        if ray_address is None
        else _ray(todo, ray_address, count)
    )
    bar = tqdm(
        total=len(runs),
        initial=len(runs) - len(todo),
        unit="run",
        desc=Path(spec.source).stem,
        disable=not progress,
        dynamic_ncols=True,
    )
    last_flush = time.monotonic()
    try:
        with contextlib.closing(results):  # an interrupt shuts the pool (or Ray) down
            for row in results:
                rows.append(row)
                bar.update(1)
                if row.get("status") == "failed":
                    bar.set_postfix_str(f"failed: {sum(r.get('status') == 'failed' for r in rows)}")
                if on_row is not None:
                    on_row(row)
                if time.monotonic() - last_flush > FLUSH_S:
                    write_rows(path, rows, spec.factor_keys)
                    last_flush = time.monotonic()
    finally:
        bar.close()
        if rows:
            write_rows(path, rows, spec.factor_keys)
    return rows
