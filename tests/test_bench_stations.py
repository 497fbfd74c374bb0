"""The trainees-at-once benchmark runs real stations and reports each one's loop (no timing
is asserted: `make bench` prints the figures the README quotes)."""

from server.bench_stations import bench_trainees


def test_the_trainee_benchmark_reports_every_station() -> None:
    result = bench_trainees(trainees=2, seconds=1.0, control_rate=125)
    assert result["trainees"] == 2 and result["control_rate_hz"] == 125
    rows = result["per_trainee"]
    assert len(rows) == 2
    for row in rows:
        # 1 s at 125 Hz: about 125 cycles each, however loaded the machine is.
        assert 30 <= row["cycles"] <= 200, row
        assert 0 <= row["late_share"] <= 1 and row["late_max_ms"] >= row["late_p99_ms"]
        assert 0.2 < row["realtime_factor"] < 1.5, row
    assert result["realtime_factor_min"] == min(r["realtime_factor"] for r in rows)
    assert result["late_share_max"] == max(r["late_share"] for r in rows)
