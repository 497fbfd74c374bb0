"""The benchmark harness runs and reports every key the README quotes (no timing asserted)."""

from app.bench import run_benchmarks


def test_quick_benchmark_reports_its_keys() -> None:
    result = run_benchmarks(quick=True)
    for key in ("controller_step_us", "mink_solve_ik_us"):
        assert set(result[key]) == {"median", "p99"}
        assert 0 < result[key]["median"] <= result[key]["p99"]
    assert (
        result["ratio_median"]
        == result["controller_step_us"]["median"] / result["mink_solve_ik_us"]["median"]
    )
    assert result["fixture_rows"] == 18  # line 8 + direction 9 + plane 1
    assert result["realtime_factor"] > 0
    runs = result["realtime_factor_runs"]
    assert len(runs) == 3 and result["realtime_factor"] == sorted(runs)[1]  # their median
    assert result["study_runs_per_s"] > 0
    assert result["study"]["runs"] == 10 and result["study"]["failed"] == 0
