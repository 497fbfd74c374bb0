"""The command line, run as a user would: a real subprocess of the installed console script."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCANGUIDE = [sys.executable, "-m", "app.cli"]


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*SCANGUIDE, *args], capture_output=True, text=True, timeout=300)


def test_exercises_lists_every_shipped_exercise() -> None:
    out = _run("exercises")
    assert out.returncode == 0
    names = [line.split()[0] for line in out.stdout.splitlines()]
    assert names == [
        "curve_follow", "curved_sweep", "free", "plane_guard", "rcm_pivot", "stratus_force",
        "stratus_line",
    ]  # fmt: skip


def test_run_writes_trace_and_summary(tmp_path: Path) -> None:
    out = _run(
        "run",
        "stratus_line",
        "--seconds",
        "0.5",
        "--seed",
        "3",
        "--out",
        str(tmp_path),
        "--set",
        "fixtures.lateral_line.eps=0.0005",
    )
    assert out.returncode == 0, out.stderr
    assert "lateral_line" in out.stdout and "real-time factor" in out.stdout
    header, *rows = (tmp_path / "trace.csv").read_text().splitlines()
    columns = header.split(",")
    assert columns[:14] == [
        "t",
        "q1",
        "q2",
        "q3",
        "q4",
        "q5",
        "q6",
        "tip_x",
        "tip_y",
        "tip_z",
        "qw",
        "qx",
        "qy",
        "qz",
    ]
    for name in ("lateral_line", "beam_axis", "skin"):
        assert f"{name}_violation" in columns
    assert "status" in columns
    assert len(rows) == 250  # 0.5 s at 500 Hz
    assert rows[0].split(",")[columns.index("status")] in {"optimal", "relaxed"}
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["fixtures"]["lateral_line"]["tolerance"] == pytest.approx(0.0005 / 0.92388, 1e-4)
    for key in ("mean", "std", "max"):
        assert key in summary["fixtures"]["lateral_line"]["error"]
    assert set(summary["solve_time_us"]) == {"p50", "p90", "p99"}
    assert summary["realtime_factor"] > 0
    assert "orientation_error_rad" in summary


BAD_FILES = {
    "not_toml": ("name = [unclosed", "not valid TOML"),
    "missing_q0": ('name = "x"\n[operator]\ntype = "static"\n', "q0: missing"),
    "bad_eps": (
        'name = "x"\nq0 = [0, -1.5, 2.0, -2.1, -1.57, 0]\n[operator]\ntype = "static"\n'
        '[[fixtures]]\ntype = "line"\nname = "l"\nframe = "probe_tip"\n'
        "point = [0, 0, 0]\ndirection = [0, 1, 0]\neps = -0.001\n",
        "eps",
    ),
    "zero_direction": (
        'name = "x"\nq0 = [0, -1.5, 2.0, -2.1, -1.57, 0]\n[operator]\ntype = "static"\n'
        '[[fixtures]]\ntype = "line"\nname = "l"\nframe = "probe_tip"\n'
        "point = [0, 0, 0]\ndirection = [0, 0, 0]\neps = 0.001\n",
        "direction",
    ),
    "small_n": (
        'name = "x"\nq0 = [0, -1.5, 2.0, -2.1, -1.57, 0]\n[operator]\ntype = "static"\n'
        '[[fixtures]]\ntype = "line"\nname = "l"\nframe = "probe_tip"\n'
        "point = [0, 0, 0]\ndirection = [0, 1, 0]\neps = 0.001\nn = 2\n",
        "n",
    ),
    "unknown_type": (
        'name = "x"\nq0 = [0, -1.5, 2.0, -2.1, -1.57, 0]\n[operator]\ntype = "static"\n'
        '[[fixtures]]\ntype = "wormhole"\nname = "l"\nframe = "probe_tip"\n',
        "wormhole",
    ),
    "unknown_frame": (
        'name = "x"\nq0 = [0, -1.5, 2.0, -2.1, -1.57, 0]\n[operator]\ntype = "static"\n'
        '[[fixtures]]\ntype = "plane"\nname = "p"\nframe = "elbow"\n'
        "point = [0, 0, 0]\nnormal = [0, 0, 1]\n",
        "elbow",
    ),
    "unknown_key": (
        'name = "x"\nq0 = [0, 0, 0, 0, 0, 0]\ncolour = "red"\n[operator]\ntype = "static"\n',
        "colour",
    ),
    "nan_q0": ('name = "x"\nq0 = [0, nan, 0, 0, 0, 0]\n[operator]\ntype = "static"\n', "q0[1]"),
    "bad_operator": (
        'name = "x"\nq0 = [0, 0, 0, 0, 0, 0]\n[operator]\ntype = "waypoints"\nspeed = -1\n'
        "waypoints = []\n",
        "speed",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_malformed_exercise_gives_one_line_error(tmp_path: Path, case: str) -> None:
    text, expected = BAD_FILES[case]
    path = tmp_path / f"{case}.toml"
    path.write_text(text)
    out = _run("run", str(path), "--seconds", "0.01")
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr  # one line, no traceback
    assert lines[0].startswith("scanguide: error: ")
    assert f"{case}.toml" in lines[0]
    assert expected in lines[0]


@pytest.mark.parametrize(
    "args, expected",
    [
        (["run", "no_such_exercise"], "no_such_exercise"),
        (["run", "stratus_line", "--set", "fixtures.nope.eps=1"], "nope"),
        (["run", "stratus_line", "--set", "fixtures.lateral_line.eps=0"], "eps"),
        (["run", "stratus_line", "--set", "noequals"], "key=value"),
    ],
)
def test_bad_arguments_give_one_line_error(args: list[str], expected: str) -> None:
    out = _run(*args)
    assert out.returncode == 2
    assert len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert expected in out.stderr


def test_bad_seconds_is_an_argparse_error() -> None:
    out = _run("run", "free", "--seconds", "nan")
    assert out.returncode == 2
    assert "--seconds" in out.stderr
