"""Command line: `scanguide exercises | run | serve | bench`.

Bad files or arguments print one line naming the file, key and problem, and exit with code 2.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .errors import ScanguideError


def _format_summary(summary: dict[str, Any]) -> str:
    lines = [
        f"exercise {summary['exercise']}: {summary['steps']} steps, "
        f"{summary.get('sim_time_s', 0):.2f} s simulated, real-time factor "
        f"{summary.get('realtime_factor', 0):.1f}"
    ]
    for name, info in summary.get("fixtures", {}).items():
        err = info["error"]
        lines.append(
            f"  {name:>14}: error mean {err['mean'] * 1e3:.4f} ± {err['std'] * 1e3:.4f}, "
            f"max {err['max'] * 1e3:.4f} (×1e-3 m or rad), "
            f"tolerance {info['tolerance'] * 1e3:.4f}, "
            f"violated {info['violated_fraction'] * 100:.1f} % of steps"
        )
    if "orientation_error_rad" in summary:
        o = summary["orientation_error_rad"]
        lines.append(
            f"  orientation error vs start: mean {o['mean']:.5f} rad, max {o['max']:.5f} rad"
        )
        s = summary["solve_time_us"]
        lines.append(f"  daqp solve time: p50 {s['p50']:.1f} µs, p99 {s['p99']:.1f} µs")
        lines.append(f"  solver status: {summary['status_counts']}")
    return "\n".join(lines)


def _cmd_exercises(args: argparse.Namespace) -> int:
    from .exercise import list_exercises, load_exercise

    for name in list_exercises():
        print(f"{name:14} {load_exercise(name).description}")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from .session import Session

    session = Session.load(args.exercise, overrides=args.set, seed=args.seed)
    session.run(args.seconds)
    summary = session.summary()
    print(_format_summary(summary))
    if args.out is not None:
        trace, path = session.write_outputs(Path(args.out))
        print(f"wrote {trace} and {path}")
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    from .exercise import exercise_path

    exercise_path(args.exercise)  # Unknown names fail here with the one-line error.
    from server.main import serve  # The web adapters live outside the engine.

    serve(host=args.host, port=args.port, api_port=args.api_port, exercise=args.exercise)
    return 0


def _port(text: str) -> int:
    value = int(text)
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"must be a port number in 1..65535, got {text!r}")
    return value


def _cmd_bench(args: argparse.Namespace) -> int:
    from .bench import run_benchmarks

    # stdout carries the JSON alone: whatever the parts print (viser's banner) goes to stderr.
    with contextlib.redirect_stdout(sys.stderr):
        result = run_benchmarks(quick=args.quick)
        from server.bench import run_server_benchmarks  # The web adapters live outside app/.

        result.update(run_server_benchmarks(quick=args.quick))
    print(json.dumps(result, indent=2))
    return 0


def _seconds(text: str) -> float:
    value = float(text)
    if not (value >= 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number ≥ 0, got {text!r}")
    return value


def _seed(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer ≥ 0, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scanguide", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("exercises", help="list the exercises").set_defaults(func=_cmd_exercises)
    run = sub.add_parser("run", help="run an exercise headless and print its summary")
    run.add_argument("exercise", help="exercise name (see `scanguide exercises`) or a .toml path")
    run.add_argument("--seconds", type=_seconds, default=None, help="simulated seconds")
    run.add_argument("--seed", type=_seed, default=None, help="operator seed (tremor)")
    run.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a key of the exercise, e.g. fixtures.lateral_line.eps=0.001",
    )
    run.add_argument(
        "--out", default=None, metavar="DIR", help="write DIR/trace.csv and DIR/summary.json"
    )
    run.set_defaults(func=_cmd_run)
    serve = sub.add_parser("serve", help="run the browser teleoperation server")
    serve.add_argument("--host", default="127.0.0.1", help="bind address (default: loopback only)")
    serve.add_argument("--port", type=_port, default=8080, help="viser 3-D view port")
    serve.add_argument("--api-port", type=_port, default=8000, help="HTTP API and pages port")
    serve.add_argument("--exercise", default="stratus_line", help="exercise to load first")
    serve.set_defaults(func=_cmd_serve)
    bench = sub.add_parser("bench", help="run the benchmarks and print JSON")
    bench.add_argument("--quick", action="store_true", help="fewer samples (for smoke tests)")
    bench.set_defaults(func=_cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except ScanguideError as exc:
        print(f"scanguide: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"scanguide: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
