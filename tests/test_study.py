"""`scanguide study`: study files, runs on a process pool and on Ray, Parquet, resume, failures,
plots (issue 12 items 1–2). Every run is a real headless session (MuJoCo, daqp)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.cli import main
from app.exercise import parse_override
from app.study import (
    RESULTS_FILE,
    Run,
    StudyError,
    is_wall_clock,
    load_study,
    parse_study,
    plot_results,
    read_rows,
    run_one,
    run_study,
    toml_literal,
    unit_of,
    write_rows,
)
from app.study.runner import tracking_metrics

SMALLEST = """\
exercise = "stratus_line"
seeds = 2
seconds = 2.0
[factors]
"fixtures.lateral_line.n" = [4, 8]
"controller.gain" = [10.0, 20.0]
"""


def _file(tmp_path: Path, text: str, name: str = "study.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def smallest(tmp_path_factory):
    """The issue's smallest study, run on a pool of two processes."""
    folder = tmp_path_factory.mktemp("study")
    spec = load_study(_file(folder, SMALLEST))
    rows = run_study(spec, folder / "out", workers=2, progress=False)
    return spec, folder / "out", rows


def _deterministic(row: dict) -> dict:
    return {k: v for k, v in row.items() if not is_wall_clock(k)}


def test_smallest_study_writes_one_row_per_run(smallest):
    spec, out, rows = smallest
    assert len(spec.runs()) == 8 and len(rows) == 8
    table = pq.read_table(out / RESULTS_FILE)
    assert table.num_rows == 8
    columns = set(table.column_names)
    assert {"fixtures.lateral_line.n", "controller.gain", "seed", "run_id", "run_wall_s"} <= columns
    assert {"fixtures.lateral_line.error.max", "solve_time_us.p50", "status", "error"} <= columns
    got = {(r["fixtures.lateral_line.n"], r["controller.gain"], r["seed"]) for r in rows}
    assert got == {(n, g, s) for n in (4, 8) for g in (10.0, 20.0) for s in (0, 1)}
    assert all(r["status"] == "ok" and r["error"] is None for r in rows)
    assert all(r["sim_time_s"] == pytest.approx(2.0, abs=0.01) for r in rows)
    assert all(r["run_wall_s"] > 0 for r in rows)
    # The factor reached the run: the line fixture's polygon side count changes its solve.
    by = {(r["fixtures.lateral_line.n"], r["controller.gain"], r["seed"]): r for r in rows}
    assert by[(4, 10.0, 0)] != by[(8, 10.0, 0)]
    # Seeds differ (the operator's tremor); the same seed is the same run.
    assert (
        by[(4, 10.0, 0)]["fixtures.lateral_line.error.max"]
        != by[(4, 10.0, 1)]["fixtures.lateral_line.error.max"]
    )


def test_resume_skips_runs_already_in_the_file(smallest, tmp_path):
    spec, out, rows = smallest
    folder = tmp_path / "resume"
    folder.mkdir()
    kept = rows[:5]
    write_rows(folder / RESULTS_FILE, kept, spec.factor_keys)
    new: list[dict] = []
    again = run_study(spec, folder, workers=1, progress=False, on_row=new.append)
    assert len(new) == 3 and len(again) == 8
    assert {r["run_id"] for r in new} == {r["run_id"] for r in rows[5:]}
    # Same seeds, same results, whichever process ran them.
    before = {r["run_id"]: _deterministic(r) for r in rows}
    assert all(_deterministic(r) == before[r["run_id"]] for r in new)
    none: list[dict] = []
    run_study(spec, folder, workers=1, progress=False, on_row=none.append)
    assert none == []


def test_ray_gives_the_pool_results(smallest, tmp_path):
    """The same study on a local Ray (num_cpus=2): the same rows, wall-clock columns aside."""
    spec, _, rows = smallest
    ray_rows = run_study(spec, tmp_path / "ray", workers=2, ray_address="local", progress=False)
    assert len(ray_rows) == 8
    pool = {r["run_id"]: _deterministic(r) for r in rows}
    assert {r["run_id"]: _deterministic(r) for r in ray_rows} == pool


def test_a_failing_run_is_recorded_and_the_study_goes_on(tmp_path):
    eps = '"fixtures.lateral_line.eps" = [0.0002, -1.0]'
    text = SMALLEST.replace('"controller.gain" = [10.0, 20.0]', eps)
    spec = load_study(_file(tmp_path, text.replace("seeds = 2", "seeds = 1")))
    rows = run_study(spec, tmp_path / "out", workers=2, progress=False)
    failed = [r for r in rows if r["status"] == "failed"]
    assert len(rows) == 4 and len(failed) == 2
    assert all(r["fixtures.lateral_line.eps"] == -1.0 for r in failed)
    assert all("eps" in r["error"] and "-1" in r["error"] for r in failed)
    assert all(r["status"] == "ok" for r in rows if r["fixtures.lateral_line.eps"] > 0)
    # --retry-failed runs them again (and they fail again, still recorded).
    new: list[dict] = []
    out = tmp_path / "out"
    run_study(spec, out, workers=1, progress=False, retry_failed=True, on_row=new.append)
    assert len(new) == 2 and all(r["status"] == "failed" for r in new)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("colour = 1\n" + SMALLEST, "unknown keys ['colour']"),
        (SMALLEST.replace("seeds = 2", "seeds = 0"), "seeds must be an integer ≥ 1, got 0"),
        (SMALLEST.replace("[4, 8]", "[]"), "non-empty list of levels"),
        (SMALLEST.replace("lateral_line.n", "nope.n"), "factors.'fixtures.nope.n'"),
        (SMALLEST.replace('"stratus_line"', '"no_such"'), "unknown exercise 'no_such'"),
        (SMALLEST.replace("seconds = 2.0", "seconds = -1"), "seconds must be a number"),
        (SMALLEST.replace("[4, 8]", "{ low = 3, high = 9 }"), 'design = "random"'),
        ('exercise = "stratus_line"\n', "[factors] must hold"),
    ],
)
def test_bad_study_files_are_named(tmp_path, text, message):
    with pytest.raises(StudyError, match="study.toml") as info:
        load_study(_file(tmp_path, text))
    assert message in str(info.value)


def test_malformed_and_missing_files(tmp_path):
    with pytest.raises(StudyError, match="not valid TOML"):
        load_study(_file(tmp_path, "exercise = [\n"))
    with pytest.raises(StudyError, match="study file not found"):
        load_study(tmp_path / "none.toml")


def test_random_design_is_seeded_and_in_range():
    raw = {
        "exercise": "stratus_line",
        "design": "random",
        "samples": 12,
        "seed": 3,
        "seeds": 1,
        "factors": {
            "fixtures.lateral_line.eps": {"low": 1e-5, "high": 1e-3, "log": True},
            "fixtures.lateral_line.n": {"low": 3, "high": 32},
            "controller.gain": [10.0, 20.0],
        },
    }
    runs = parse_study(raw).runs()
    assert runs == parse_study(raw).runs() and len(runs) == 12
    assert runs != parse_study({**raw, "seed": 4}).runs()
    eps = [dict(r.factors)["fixtures.lateral_line.eps"] for r in runs]
    n = [dict(r.factors)["fixtures.lateral_line.n"] for r in runs]
    assert all(1e-5 <= e <= 1e-3 for e in eps)
    assert all(isinstance(k, int) and 3 <= k <= 32 for k in n)
    # Log-uniform: about as many draws below the geometric mean (1e-4) as above it.
    assert 3 <= sum(e < 1e-4 for e in eps) <= 9
    assert len({r.run_id for r in runs}) == 12


@settings(max_examples=80, deadline=None, derandomize=True)
@given(
    st.one_of(
        st.integers(-(10**9), 10**9),
        st.floats(allow_nan=False, allow_infinity=False),
        st.booleans(),
        st.text(st.characters(codec="utf-8", exclude_categories=("Cs", "Cc")), max_size=12),
        st.lists(st.floats(-1e3, 1e3, allow_nan=False), max_size=6),
    )
)
def test_levels_reach_the_run_unchanged(value):
    """A level written as a `--set` literal parses back into the same value."""
    _, parsed = parse_override(f"k={toml_literal(value)}")
    assert parsed == value and type(parsed) is type(value)


def test_plot_draws_each_metric_against_each_factor(smallest, tmp_path):
    _, out, _ = smallest
    paths = plot_results(out / RESULTS_FILE, tmp_path / "fig")
    names = {p.name for p in paths}
    assert "fixtures.lateral_line.error.max__vs__fixtures.lateral_line.n.png" in names
    assert "solve_time_us.p50__vs__controller.gain.png" in names
    assert all(p.read_bytes()[:4] == b"\x89PNG" and p.stat().st_size > 10_000 for p in paths)
    with pytest.raises(ValueError, match="unknown metric 'nope'"):
        plot_results(out / RESULTS_FILE, tmp_path / "fig", metrics=["nope"])
    assert unit_of("fixtures.lateral_line.error.max") == (1e3, "mm")
    assert unit_of("solve_time_us.p50") == (1.0, "µs")
    assert unit_of("orientation_error_rad.max") == (pytest.approx(180 / math.pi), "°")
    assert unit_of("force_n.max") == (1.0, "N")


def test_cli_runs_resumes_and_plots(tmp_path, capsys):
    study = _file(tmp_path, SMALLEST.replace("seeds = 2", "seeds = 1").replace("[4, 8]", "[4]"))
    out = tmp_path / "out"
    assert main(["study", str(study), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    assert "2 of 2 runs" in capsys.readouterr().out
    assert len(read_rows(out / RESULTS_FILE)) == 2
    assert main(["study", str(study), "--out", str(out), "--quiet"]) == 0  # resumed: nothing new
    assert main(["study", "plot", str(out / RESULTS_FILE), "--out", str(tmp_path / "f")]) == 0
    assert "wrote" in capsys.readouterr().out
    assert main(["study", str(tmp_path / "none.toml"), "--out", str(out)]) == 2
    assert "study file not found" in capsys.readouterr().err
    assert main(["study", "plot", str(tmp_path / "none.parquet"), "--out", str(out)]) == 2


def test_tracking_metrics_measure_what_the_tip_gave_up():
    rng = np.random.default_rng(0)
    tip = rng.normal(size=(50, 3))
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    same = tracking_metrics(tip, q, tip.copy(), -q)  # −q is the same rotation
    assert same["tracking.position_m.max"] == 0.0 and same["tracking.rotation_rad.max"] < 1e-6
    turned = np.tile([np.cos(0.05), 0.0, 0.0, np.sin(0.05)], (50, 1))
    moved = tracking_metrics(tip, np.tile([1.0, 0, 0, 0], (50, 1)), tip + [0.0, 0.002, 0.0], turned)
    assert moved["tracking.position_m.mean"] == pytest.approx(0.002)
    assert moved["tracking.rotation_rad.max"] == pytest.approx(0.1)


def test_corner_metrics_bin_the_curve_error_by_curvature():
    """A curve_follow run: every sample lands in one curvature bin, and the error is largest on
    average where the curve turns sharpest, as the paper reports (the max is the tube's 0.2 mm in
    every bin: the hand pulls the tip to the tube's wall everywhere)."""
    row = run_one(Run("curve_follow", (("operator.speed", 0.02),), 0, None))
    assert row["status"] == "ok"
    bins = [k for k in row if k.startswith("corner.tip_curve.") and k.endswith(".samples")]
    assert len(bins) == 4 and sum(row[k] for k in bins) == row["steps"]
    sharp = row["corner.tip_curve.kappa_100_1000.error_mean"]
    straight = row["corner.tip_curve.kappa_0_10.error_mean"]
    assert row["corner.tip_curve.kappa_100_1000.samples"] > 0
    assert sharp > 1.2 * straight  # 0.196 against 0.134 mm measured
    assert "corner.shaft_curve.kappa_0_10.samples" not in row  # the shaft's pose is not traced
