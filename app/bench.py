"""Benchmarks (`scanguide bench`, `make bench`): ratios measured in one run, printed as JSON.

- controller_step_us: our full control step for the `stratus_line` fixture set (line, two
  directions, plane, joint position and velocity limits), over states recorded from a real run.
- mink_solve_ik_us: `mink.solve_ik` on the same states with the same pose task and mink's
  standard limits (ConfigurationLimit, VelocityLimit), solver daqp through qpsolvers.
  The two are timed interleaved, call by call, so machine noise hits both alike.
- ratio_median: controller median / mink median (target ≤ 1).
- hierarchical_step_us: the same fixture set with two priority levels in conflict: the guide line
  set 1.5 mm below the skin (plane "above", safety), so the line yields every cycle in contact;
  over states recorded from that run. flat_step_us: the same states and fixtures, every one at
  guidance (the former single soft level), timed interleaved with it. hierarchical_ratio_median:
  hierarchical median / controller_step_us median, both measured in this run.
- predicted_step_us: the same step linearised at a predicted q (`app.prediction`, as with
  latency): one more kinematics pass, and the errors measured apart from the rows.
  prediction_ratio_median: its median / controller_step_us median.
- stratus_reconstruction_s (full runs only): `scanguide stratus stratus_line` over the whole
  60 mm sweep (`app.stratus_sa.run.run_stratus`, window 60 mm): pymust channel data at every
  pose (acquire, on two processes) and the synthetic-aperture DAS (beamform), with the pose
  count, scatterers and image grid it used. Target ≤ 10 s (issue 11). What is reused and what is
  skipped is in `app.stratus_sa.reconstruct`'s docstring.
- realtime_factor: simulated time / wall time of a whole headless `stratus_line` run at 500 Hz,
  the median of REALTIME_RUNS runs (3 with --quick), which are in realtime_factor_runs.
- study_runs_per_s: a 100-run study (`app.study`: stratus_line, 2 s of simulated time each, one
  factor of 100 gains) on a process pool of every CPU, from its start to its Parquet file (10
  runs with --quick); `study` has its wall time, workers and runs per second per core.
- realtime_factor_during_reconstruction (full runs only): the same headless `stratus_line`
  steps, flat out, while `shared_jobs()`'s worker process (niced) reconstructs a recorded
  `stratus_line` sweep, timed while the job runs (at most FLAT_OUT_WALL_S); `loop_during_
  reconstruction` has the factor without the job from the same function (`alone`), its ratio,
  the job's seconds (worker start included; a niced worker beside a flat-out loop is slow), and
  the paced 500 Hz loop (`SimulationRunner`, real time)
  before and during a reconstruction of its own live trace: each cycle's lateness (p50, p99,
  max, in ms), the share of cycles that finished after their deadline, and simulated / wall
  time. The live panel's "Reconstruct sweep" is that second case. Its
  `ratio_to_realtime_factor` divides the one timed stretch by realtime_factor (a median of
  runs); `ratio` (against `alone`, timed the same way) is the like-for-like one.
- realtime_factor_by_exercise (full runs only): five more exercises, each the median of
  REALTIME_RUNS whole runs.
"""

from __future__ import annotations

import os
import platform
import time
from typing import Any

import mink
import numpy as np

from .controller import Controller
from .session import Session
from .ultrasound import bench_bmode
from .ur5_kinematics import UR5_JOINT_NAMES

#: Whole runs behind each realtime factor (their median is reported).
REALTIME_RUNS = 5


def _percentiles(samples: list[float]) -> dict[str, float]:
    values = np.asarray(samples) * 1e6
    return {"median": float(np.median(values)), "p99": float(np.percentile(values, 99))}


def bench_controller_vs_mink(*, repeats: int) -> dict[str, Any]:
    session = Session.load("stratus_line")
    states: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for _ in range(int(session.duration / session.sim.control_dt)):
        states.append((session.sim.q, session.handle.position.copy(), session.handle.wxyz.copy()))
        session.step()
    controller = session.controller
    params = controller.params
    configuration = mink.Configuration(session.sim.model)
    task = mink.FrameTask(
        "probe_tip",
        "site",
        position_cost=1.0,
        orientation_cost=1.0,
        gain=min(params.gain * params.dt, 1.0),
    )
    limits = [
        mink.ConfigurationLimit(session.sim.model, gain=params.position_limit_gain),
        mink.VelocityLimit(
            session.sim.model, dict.fromkeys(UR5_JOINT_NAMES, params.joint_speed_limit)
        ),
    ]
    ours: list[float] = []
    theirs: list[float] = []
    predicted: list[float] = []
    rng = np.random.default_rng(0)
    picks = rng.integers(0, len(states) - 1, size=repeats)
    for i in picks:
        q, position, wxyz = states[i]
        # With latency the step linearises at a predicted q: here the next cycle's q.
        t0 = time.perf_counter()
        controller.step(q, position, wxyz, states[i + 1][0])
        t1 = time.perf_counter()
        predicted.append(t1 - t0)
        t0 = time.perf_counter()
        controller.step(q, position, wxyz)
        t1 = time.perf_counter()
        configuration.update(q)
        task.set_target(mink.SE3.from_rotation_and_translation(mink.SO3(wxyz), position))
        mink.solve_ik(
            configuration, [task], params.dt, "daqp", damping=params.damping, limits=limits
        )
        t2 = time.perf_counter()
        ours.append(t1 - t0)
        theirs.append(t2 - t1)
    step = _percentiles(ours)
    ref = _percentiles(theirs)
    return {
        "controller_step_us": step,
        "mink_solve_ik_us": ref,
        "ratio_median": step["median"] / ref["median"],
        "predicted_step_us": _percentiles(predicted),
        "prediction_ratio_median": float(np.median(predicted)) * 1e6 / step["median"],
        "fixture_rows": int(
            sum(len(f.rows(*_pose(controller, f.frame))[1]) for f in controller.fixtures)
        ),
    }


#: The guide line 1.5 mm under the skin: the two priority levels contradict each other.
LINE_BELOW_SKIN = "fixtures.lateral_line.point=[-0.45,-0.11,0.0985]"


def bench_hierarchical(*, repeats: int) -> dict[str, Any]:
    session = Session.load("stratus_line", overrides=[LINE_BELOW_SKIN], seed=3)
    states: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for _ in range(int(session.duration / session.sim.control_dt)):
        states.append((session.sim.q, session.handle.position.copy(), session.handle.wxyz.copy()))
        session.step()
    hierarchical = session.controller
    flat_fixtures = [f.prepared(priority="guidance") for f in hierarchical.fixtures]
    flat = Controller(session.sim.model, params=hierarchical.params, fixtures=flat_fixtures)
    ours: list[float] = []
    single: list[float] = []
    rng = np.random.default_rng(1)
    for i in rng.integers(0, len(states), size=repeats):
        q, position, wxyz = states[i]
        t0 = time.perf_counter()
        hierarchical.step(q, position, wxyz)
        t1 = time.perf_counter()
        flat.step(q, position, wxyz)
        t2 = time.perf_counter()
        ours.append(t1 - t0)
        single.append(t2 - t1)
    return {
        "hierarchical_step_us": _percentiles(ours),
        "flat_step_us": _percentiles(single),
        "priority_levels": sorted({f.priority for f in hierarchical.fixtures}),
    }


def _pose(controller: Any, frame: str) -> tuple[np.ndarray, np.ndarray]:
    data = controller.configuration.data
    sid = controller._site_ids[frame]
    return data.site_xpos[sid], data.site_xmat[sid].reshape(3, 3)


def bench_realtime_runs(name: str, runs: int = REALTIME_RUNS) -> list[float]:
    """Simulated time / wall time of `runs` whole headless runs of an exercise, in order
    (each session loaded untimed; the first run of the process is timed too)."""
    factors = []
    for _ in range(runs):
        session = Session.load(name)
        t0 = time.perf_counter()
        session.run()
        wall = time.perf_counter() - t0
        factors.append(session.duration / wall)
    return factors


def bench_realtime(name: str, runs: int = REALTIME_RUNS) -> float:
    """The median realtime factor of `runs` whole runs (`bench_realtime_runs`): one run
    moves by up to ±30 % with this VM's noise."""
    return float(np.median(bench_realtime_runs(name, runs)))


def _lateness(lateness: np.ndarray) -> dict[str, float]:
    """Statistics of cycle lateness [s] (`SimulationRunner.cycle_lateness`), in ms."""
    ms = np.asarray(lateness) * 1e3
    return {
        "p50_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(np.max(ms)),
        "late_share": float(np.mean(ms > 0.0)),
        "cycles": int(ms.size),
    }


#: Wall time [s] of flat-out stepping timed while the worker reconstructs. A niced worker gets
#: little CPU while this process runs flat out on the same cores, so the job then lasts much
#: longer than its `reconstruction_s`: the stepping stops here and the job finishes alone.
FLAT_OUT_WALL_S = 4.0


def _wait(jobs: Any, job: int, states: tuple[str, ...], timeout: float = 300.0) -> Any:
    deadline = time.monotonic() + timeout
    while (status := jobs.status(job)).state not in states:
        if time.monotonic() > deadline:
            raise TimeoutError(f"reconstruction {job} still {status.state} after {timeout} s")
        time.sleep(0.01)
    return status


def _flat_out_while(
    session_name: str, running: Any, *, max_wall: float = FLAT_OUT_WALL_S
) -> tuple[float, float]:
    """(simulated s, wall s) of headless sessions stepped flat out in chunks while `running()`,
    for at most `max_wall` [s] (a finished session is replaced by a fresh one, its loading not
    timed)."""
    session = Session.load(session_name)
    chunk = 100  # cycles between two looks at the job (0.2 s simulated)
    simulated = wall = 0.0
    while running() and wall < max_wall:
        if session.sim.time + chunk * session.sim.control_dt > session.duration:
            session = Session.load(session_name)
        t0 = time.perf_counter()
        for _ in range(chunk):
            session.step()
        wall += time.perf_counter() - t0
        simulated += chunk * session.sim.control_dt
    return simulated, wall


def bench_realtime_during_reconstruction(name: str = "stratus_line") -> dict[str, Any]:
    """The 500 Hz loop while the shared worker reconstructs (see the module docstring)."""
    from .runtime import SimulationRunner
    from .stratus_sa.jobs import ReconstructionRequest, shared_jobs

    session = Session.load(name)
    t0 = time.perf_counter()
    session.run()
    alone = session.duration / (time.perf_counter() - t0)
    request = ReconstructionRequest.from_trace(
        session.recorder.array(),
        session.recorder.columns,
        stratus=session.exercise.stratus,
        R_world_ideal=session.R_world_start,
    )
    jobs = shared_jobs()
    # Flat out: headless steps while the worker reconstructs.
    submitted = time.perf_counter()
    job = jobs.submit(request)
    _wait(jobs, job, ("running", "done", "failed"))
    started = time.perf_counter()

    def running() -> bool:
        status = jobs.status(job)
        return status is not None and status.state == "running"

    simulated, wall = _flat_out_while(name, running)
    status = _wait(jobs, job, ("done", "failed"))
    finished = time.perf_counter()
    if status.state == "failed":
        raise RuntimeError(f"the benchmark's reconstruction failed: {status.error}")
    during = simulated / wall if wall > 0 else float("nan")
    # Paced: the real-time loop, before and while its own live trace is reconstructed.
    runner = SimulationRunner(name)
    runner.start()
    try:
        runner.wait_for(lambda s: s.time > session.duration - 0.5, timeout=60.0)
        before = runner.latest
        idle = runner.cycle_lateness()[-int(2.0 / session.sim.control_dt) :]  # the last 2 s
        recorded = runner.recorded_trace()
        live = jobs.submit(
            ReconstructionRequest.from_trace(
                recorded.trace,
                recorded.columns,
                stratus=dict(recorded.stratus or {}),
                R_world_ideal=recorded.R_world_start,
            )
        )
        t_live = time.perf_counter()
        live_status = _wait(jobs, live, ("done", "failed"))
        live_s = time.perf_counter() - t_live
        after = runner.latest
        busy = runner.cycle_lateness()[-(after.cycles - before.cycles) :]
    finally:
        runner.stop()
    if live_status.state == "failed":
        raise RuntimeError(f"the live reconstruction failed: {live_status.error}")
    paced = (after.time - before.time) / (after.published - before.published)
    return {
        "realtime_factor_during_reconstruction": during,
        "alone": alone,
        "ratio": during / alone,
        "exercise": name,
        "poses": int(status.result["poses"]),
        "job_s": finished - submitted,
        "job_running_s": finished - started,
        "timed_steps_s": wall,
        "paced": {
            "idle": _lateness(idle),
            "during_reconstruction": _lateness(busy),
            "simulated_per_wall_during": paced,
            "reconstruction_s": live_s,
            "poses": int(live_status.result["poses"]),
        },
    }


def bench_stratus_reconstruction() -> dict[str, Any]:
    """Seconds to reconstruct the guided `stratus_line` sweep's whole 60 mm synthetic aperture."""
    # pymust loads only for this benchmark
    from .stratus_sa.reconstruct import MAX_FREQUENCY_STEP
    from .stratus_sa.run import run_stratus

    workers = min(2, os.cpu_count() or 1)
    result = run_stratus("stratus_line", window_mm=60.0, workers=workers)
    timing = result["timing_s"]
    return {
        "seconds": timing["acquire"] + timing["beamform"],
        "acquire_s": timing["acquire"],
        "beamform_s": timing["beamform"],
        "poses": result["poses"],
        "sweep_mm": result["sweep"]["lateral_extent_mm"],
        "scatterers": result["scatterers"]["count"],
        "grid": [result["grid"]["rows"], result["grid"]["cols"]],
        "grid_spacing_m": result["grid"]["spacing_m"],
        "workers": workers,
        "frequency_step_max": MAX_FREQUENCY_STEP,
        "target_s": 10.0,
    }


def bench_study(*, runs: int) -> dict[str, Any]:
    """Runs per second of a `runs`-run study (stratus_line, 2 s each) on every CPU's process."""
    import tempfile
    from pathlib import Path

    from .study import parse_study, run_study

    gains = [5.0 + 0.25 * i for i in range(runs)]
    spec = parse_study(
        {
            "exercise": "stratus_line",
            "seeds": 1,
            "seconds": 2.0,
            "factors": {"controller.gain": gains},
        },
        "bench study",
    )
    workers = os.cpu_count() or 1
    with tempfile.TemporaryDirectory(prefix="scanguide-bench-study-") as folder:
        t0 = time.perf_counter()
        rows = run_study(spec, Path(folder), workers=workers, progress=False)
        seconds = time.perf_counter() - t0
    failed = sum(row["status"] != "ok" for row in rows)
    return {
        "runs": len(rows),
        "failed": failed,
        "seconds_each": 2.0,
        "workers": workers,
        "wall_s": seconds,
        "runs_per_s": len(rows) / seconds,
        "runs_per_s_per_core": len(rows) / seconds / workers,
    }


def run_benchmarks(*, quick: bool = False) -> dict[str, Any]:
    """Run every benchmark and return one JSON-able dict."""
    result: dict[str, Any] = {
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
        }
    }
    result.update(bench_controller_vs_mink(repeats=300 if quick else 5000))
    result.update(bench_hierarchical(repeats=300 if quick else 5000))
    result["hierarchical_ratio_median"] = (
        result["hierarchical_step_us"]["median"] / result["controller_step_us"]["median"]
    )
    runs = bench_realtime_runs("stratus_line", 3 if quick else REALTIME_RUNS)
    result["realtime_factor"] = float(np.median(runs))
    result["realtime_factor_runs"] = runs
    result["realtime_factor_stratus_force"] = bench_realtime(
        "stratus_force", 3 if quick else REALTIME_RUNS
    )
    result["bmode_300x200_ms"] = bench_bmode(repeats=30 if quick else 300)
    study = bench_study(runs=10 if quick else 100)
    result["study_runs_per_s"] = study.pop("runs_per_s")
    result["study"] = study
    if not quick:
        result["stratus_reconstruction_s"] = bench_stratus_reconstruction()
        loop = bench_realtime_during_reconstruction()
        result["realtime_factor_during_reconstruction"] = loop.pop(
            "realtime_factor_during_reconstruction"
        )
        loop["ratio_to_realtime_factor"] = (
            result["realtime_factor_during_reconstruction"] / result["realtime_factor"]
        )
        result["loop_during_reconstruction"] = loop
        result["realtime_factor_by_exercise"] = {
            name: bench_realtime(name)
            for name in ("curve_follow", "rcm_pivot", "plane_guard", "free", "curved_sweep")
        }
    return result
