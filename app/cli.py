"""Command line: `scanguide exercises | run | stratus | study | serve | bench | trainees |
attempts | report | export`.

Bad files or arguments print one line naming the file, key and problem, and exit with code 2.
Ctrl-C (SIGINT) during `run` stops after the current control step, writes what was recorded so far
(with `--out`; `"interrupted": true` in summary.json), prints one line and exits with code 130
(128 + SIGINT, the shell's convention); a second Ctrl-C stops at once, leaving `--out` as it was.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import FrameType
from typing import Any, NoReturn

from .errors import ExerciseError, ScanguideError

#: Exit codes: 0 success, 2 bad file or argument, 130 interrupted by SIGINT (128 + 2).
EXIT_OK = 0
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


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


class _StopFlag:
    """Set by the first SIGINT; the run loop checks it between control steps."""

    def __init__(self) -> None:
        self.set = False

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        self.set = True
        # A second Ctrl-C raises KeyboardInterrupt at once (main() turns it into one line).
        signal.signal(signal.SIGINT, signal.default_int_handler)


@contextlib.contextmanager
def _stop_on_sigint() -> Iterator[_StopFlag]:
    flag = _StopFlag()
    previous = signal.signal(signal.SIGINT, flag)
    try:
        yield flag
    finally:
        signal.signal(signal.SIGINT, previous)


def _cmd_run(args: argparse.Namespace) -> int:
    from .exercise import MAX_DURATION_S
    from .recording import check_output_dir
    from .session import Session

    out = None if args.out is None else check_output_dir(Path(args.out))
    session = Session.load(args.exercise, overrides=args.set, seed=args.seed)
    seconds = session.duration if args.seconds is None else args.seconds
    if seconds > MAX_DURATION_S:  # only an operator script can get here: the rest is checked
        raise ExerciseError(
            f"{session.exercise.source}: operator: the script lasts {seconds:g} s, more than "
            f"MAX_DURATION_S = {MAX_DURATION_S:g} s; set duration or --seconds"
        )
    steps = int(round(seconds / session.sim.control_dt))
    session.recorder.reserve(steps)
    done = 0
    with contextlib.ExitStack() as training:
        recording = None
        if args.trainee is not None:  # a scripted attempt, recorded as a trainee's
            from .training.attempts import AttemptRecording, trainee_id_for
            from .training.store import TrainingStore, default_db_path

            store = training.enter_context(TrainingStore(Path(args.db or default_db_path())))
            recording = AttemptRecording(
                store,
                session,
                trainee_id=trainee_id_for(store, args.trainee),
                guided=not args.unguided,
                overrides=args.set,
            )
        with _stop_on_sigint() as stop:
            while done < steps and not stop.set:
                session.step()
                if recording is not None:
                    recording.after_step()
                done += 1
            interrupted = stop.set
        if recording is not None:
            attempt = recording.abort() if interrupted else recording.finish()
            total = "" if attempt.score is None else f", score {attempt.score['total']:.1f}"
            print(f"attempt {attempt.id} of trainee {attempt.trainee_id}: {attempt.outcome}{total}")
    summary = session.summary()
    summary["interrupted"] = interrupted
    print(_format_summary(summary))
    if out is not None:
        trace, path = session.write_outputs(out, interrupted=interrupted)
        print(f"wrote {trace} and {path}")
    if interrupted:
        kept = f"; partial results in {out}" if out is not None else ""
        print(
            f"scanguide: interrupted (SIGINT) at t = {session.sim.time:.3f} s after {done} of "
            f"{steps} steps{kept}",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    return EXIT_OK


def _cmd_stratus(args: argparse.Namespace) -> int:
    from .errors import OutputError
    from .stratus_sa.run import run_stratus

    out = Path(args.out).absolute()
    if out.exists() and not out.is_dir():  # checked before the minute of simulation
        raise OutputError(f"--out {out}: exists and is not a directory")
    result = run_stratus(
        args.exercise,
        operator=args.operator,
        tracking_error_um=args.tracking_error_um,
        seed=args.seed,
        spacing_mm=args.spacing_mm,
        window_mm=args.window_mm,
        n_speckle=args.speckle,
        out=out,
        workers=args.workers,
    )
    single, synthetic = result["single"], result["synthetic"]

    def mm(value: float | None) -> str:
        return "n/a" if value is None else f"{value:.3f} mm"

    print(
        f"stratus {result['exercise']} ({result['operator']}, tracking error "
        f"{result['tracking_error_um']:g} µm, seed {result['seed']}): {result['poses']} poses; "
        f"lateral −6 dB width single {mm(single['fwhm_lateral_mm'])}, synthetic "
        f"{mm(synthetic['fwhm_lateral_mm'])}; peak ratio {synthetic['peak_ratio']:.3f}; "
        f"{result['timing_s']['total']:.1f} s"
    )
    if synthetic["cnr_db"] is not None:
        print(
            f"  cyst CNR ({args.speckle} speckle scatterers): single {single['cnr_db']:.1f} dB, "
            f"synthetic {synthetic['cnr_db']:.1f} dB (images in {out / 'cyst'})"
        )
    print(f"wrote {out / 'stratus.json'}, {out / 'single.png'} and {out / 'synthetic.png'}")
    return EXIT_OK


def _cmd_study(args: argparse.Namespace) -> int:
    from .study import RESULTS_FILE, load_study, plot_results, run_study

    if args.target[0] == "plot":
        if len(args.target) != 2:
            raise ExerciseError("study plot: expected one RESULTS.parquet (out/results.parquet)")
        try:
            paths = plot_results(Path(args.target[1]), Path(args.out), metrics=args.metric)
        except ValueError as error:
            raise ExerciseError(f"study plot: {error}") from None
        for path in paths:
            print(f"wrote {path}")
        return EXIT_OK
    if len(args.target) != 1:
        raise ExerciseError(f"study: expected one STUDY.toml or `plot RESULTS`, got {args.target}")
    spec = load_study(args.target[0])
    out = Path(args.out)
    rows = run_study(
        spec,
        out,
        workers=args.workers,
        ray_address=args.ray,
        retry_failed=args.retry_failed,
        progress=not args.quiet,
    )
    mine = {run.run_id for run in spec.runs()}
    done = [row for row in rows if row["run_id"] in mine]
    failed = [row for row in done if row.get("status") == "failed"]
    print(
        f"study {spec.source}: {len(done)} of {len(mine)} runs in {out / RESULTS_FILE}, "
        f"{len(failed)} failed"
    )
    for row in failed[:5]:
        print(f"  failed {row['run_id']} seed {row['seed']}: {row['error']}")
    return EXIT_OK


def _cmd_trainees(args: argparse.Namespace) -> int:
    from .training.store import TrainingStore, default_db_path

    with TrainingStore(Path(args.db or default_db_path())) as store:
        for trainee in store.trainees():
            attempts = store.attempts(trainee.id)
            print(f"{trainee.id:4d}  {trainee.name:30}  {len(attempts)} attempts")
    return EXIT_OK


def _cmd_attempts(args: argparse.Namespace) -> int:
    from .training.store import TrainingStore, default_db_path

    with TrainingStore(Path(args.db or default_db_path())) as store:
        if args.trainee is not None:
            store.trainee(args.trainee)  # an unknown id is one line, exit 2
        for a in store.attempts(args.trainee):
            total = "-" if a.score is None else f"{a.score['total']:.1f}"
            mode = "guided" if a.guided else "unguided"
            print(
                f"{a.id:4d}  trainee {a.trainee_id:<4d} {a.exercise:14} {mode:8} "
                f"{a.outcome:11} score {total}"
            )
    return EXIT_OK


def _cmd_report(args: argparse.Namespace) -> int:
    from .training.attempts import report_data
    from .training.report import write_report
    from .training.store import TrainingStore, default_db_path

    formats = tuple(args.format or ("html",))
    with TrainingStore(Path(args.db or default_db_path())) as store:
        data = report_data(store, args.attempt)
    for path in write_report(data, Path(args.out), formats):
        print(f"wrote {path}")
    return EXIT_OK


def _report_formats(text: str) -> list[str]:
    """``--format html,png,pdf``: a comma-separated list of REPORT_FORMATS."""
    from .training.report import REPORT_FORMATS

    formats = [part.strip() for part in text.split(",")]
    bad = [f for f in formats if f not in REPORT_FORMATS]
    if bad:
        raise argparse.ArgumentTypeError(
            f"unknown report format {bad[0]!r}; valid formats: {', '.join(REPORT_FORMATS)}"
        )
    return formats


def _cmd_export(args: argparse.Namespace) -> int:
    from .training.export import export_records
    from .training.store import TrainingStore, default_db_path

    with TrainingStore(Path(args.db or default_db_path())) as store:
        paths = export_records(
            store,
            Path(args.out),
            fmt=args.format,
            trainee_id=args.trainee,
            attempt_ids=args.attempt,
        )
    for path in paths:
        print(f"wrote {path}")
    return EXIT_OK


def _cmd_serve(args: argparse.Namespace) -> int:
    # Until serve() takes over the signals, SIGTERM stops like Ctrl-C: quietly, exit code 0
    # (the imports below take a second or more).
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        from server.ports import API, VIEW, check_free

        # A taken port fails now, before the engine's and the server's imports (seconds).
        check_free(args.host, args.port, VIEW)
        check_free(args.host, args.api_port, API)
        from .exercise import DEFAULT_EXERCISE, exercise_path

        exercise = DEFAULT_EXERCISE if args.exercise is None else args.exercise
        exercise_path(exercise)  # Unknown names fail here with the one-line error.
        from server.main import serve  # The web adapters live outside the engine.

        serve(
            host=args.host,
            port=args.port,
            api_port=args.api_port,
            exercise=exercise,
            allow_origins=args.allow_origin,
            db=None if args.db is None else Path(args.db),
            station_rate=args.station_rate,
        )
    except KeyboardInterrupt:
        print("scanguide: stopped", flush=True)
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
    from .exercise import MAX_DURATION_S

    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (value >= 0 and value <= MAX_DURATION_S):
        raise argparse.ArgumentTypeError(
            f"must be a finite number in 0..{MAX_DURATION_S:g} s (MAX_DURATION_S), got {text!r}"
        )
    return value


def _finite(text: str, *, unit: str, zero_ok: bool) -> float:
    """A finite number ≥ 0 (zero_ok) or > 0 in `unit`, or an argparse error naming the text."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    low_ok = value >= 0 if zero_ok else value > 0  # NaN fails every comparison
    if not (low_ok and value < float("inf")):
        bound = "≥ 0" if zero_ok else "> 0"
        raise argparse.ArgumentTypeError(f"must be a finite number {bound} {unit}, got {text!r}")
    return value


def _tracking_error_um(text: str) -> float:
    return _finite(text, unit="µm", zero_ok=True)


def _positive_mm(text: str) -> float:
    return _finite(text, unit="mm", zero_ok=False)


def _integer(text: str, *, low: int) -> int:
    """An integer ≥ low, or an argparse error naming the text."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer ≥ {low}, got {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"must be an integer ≥ {low}, got {text!r}")
    return value


def _seed(text: str) -> int:
    return _integer(text, low=0)


def _positive_int(text: str) -> int:
    return _integer(text, low=1)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (`scanguide: error: …`, exit 2), like the engine's."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"scanguide: error: {self.prog}: {message}\n")


def _db_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--db",
        default=None,
        metavar="PATH",
        help="training records (SQLite; default $XDG_DATA_HOME/scanguide/scanguide.db)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="scanguide", description=__doc__)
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
    run.add_argument(
        "--trainee", default=None, metavar="NAME", help="record the run as this trainee's attempt"
    )
    run.add_argument(
        "--unguided", action="store_true", help="with --trainee: every fixture off (still scored)"
    )
    _db_option(run)
    run.set_defaults(func=_cmd_run)
    stratus = sub.add_parser(
        "stratus",
        help="sweep a STRATUS exercise and reconstruct its synthetic aperture (pymust)",
    )
    stratus.add_argument("exercise", help="exercise with a [stratus] table, e.g. stratus_line")
    stratus.add_argument(
        "--operator",
        choices=("guided", "freehand"),
        default="guided",
        help="guided: the exercise as it is; freehand: its sweep by an unguided hand (tremor, "
        "drift, rotational wander) with the guidance fixtures off (default guided)",
    )
    stratus.add_argument(
        "--tracking-error-um",
        type=_tracking_error_um,
        default=0.0,
        metavar="X",
        help="iid isotropic tracking error σ per pose [µm] (default 0)",
    )
    stratus.add_argument(
        "--seed", type=_seed, default=0, help="seed of the operator and the tracking error"
    )
    stratus.add_argument(
        "--spacing-mm",
        type=_positive_mm,
        default=None,
        metavar="S",
        help="pose spacing along the travel [mm] (default one element pitch, 0.3 mm)",
    )
    stratus.add_argument(
        "--window-mm",
        type=_positive_mm,
        default=None,
        metavar="W",
        help="reconstruct the poses within W mm of the wire along the sweep (default one active "
        "aperture, 9.6 mm; 60 for the whole sweep)",
    )
    stratus.add_argument(
        "--workers",
        type=_positive_int,
        default=None,
        metavar="N",
        help="processes simulating the poses (default: every CPU from 100 poses on, else 1)",
    )
    stratus.add_argument(
        "--speckle",
        type=_seed,
        default=0,
        metavar="N",
        help="speckle scatterers around cyst_deep for the cyst CNR (default 0: no CNR, fast; "
        "≈ 3 ms per scatterer per pose)",
    )
    stratus.add_argument(
        "--out",
        required=True,
        metavar="DIR",
        help="write DIR/stratus.json, DIR/single.png, DIR/synthetic.png",
    )
    stratus.set_defaults(func=_cmd_stratus)
    study = sub.add_parser(
        "study",
        help="run a parameter study (STUDY.toml) into DIR/results.parquet, or plot one",
        description="scanguide study STUDY.toml --out DIR: run every run of the study on a "
        "process pool (or Ray) into DIR/results.parquet, skipping runs already there. "
        "scanguide study plot RESULTS.parquet --out DIR: a figure per metric and factor.",
    )
    study.add_argument("target", nargs="+", metavar="STUDY.toml | plot RESULTS.parquet")
    study.add_argument("--out", required=True, metavar="DIR", help="results (or figures) folder")
    study.add_argument(
        "--workers",
        type=_positive_int,
        default=None,
        metavar="N",
        help="processes (or local Ray CPUs; default every CPU)",
    )
    study.add_argument(
        "--ray",
        nargs="?",
        const="local",
        default=None,
        metavar="ADDRESS",
        help="run on Ray: a local Ray (no ADDRESS) or a running cluster (`ray start --head`)",
    )
    study.add_argument(
        "--retry-failed", action="store_true", help="run again the runs that failed before"
    )
    study.add_argument("--quiet", action="store_true", help="no progress bar")
    study.add_argument(
        "--metric",
        action="append",
        default=None,
        metavar="M",
        help="plot: a metric column (repeatable; default each fixture's max error, the solve "
        "time's median and the real-time factor)",
    )
    study.set_defaults(func=_cmd_study)
    trainees = sub.add_parser("trainees", help="list the trainees of the training records")
    _db_option(trainees)
    trainees.set_defaults(func=_cmd_trainees)
    attempts = sub.add_parser("attempts", help="list recorded attempts and their scores")
    attempts.add_argument("--trainee", type=_seed, default=None, metavar="ID", help="only theirs")
    _db_option(attempts)
    attempts.set_defaults(func=_cmd_attempts)
    report = sub.add_parser("report", help="write an attempt's report (HTML page, PNG or PDF)")
    report.add_argument("attempt", type=_seed, metavar="ATTEMPT", help="attempt id")
    report.add_argument("--out", required=True, metavar="DIR", help="folder to write into")
    report.add_argument(
        "--format",
        type=_report_formats,
        action="extend",
        default=None,
        metavar="FORMATS",
        help="html (page and figures), png or pdf (one A4 page); a comma list or repeated "
        "(default html)",
    )
    _db_option(report)
    report.set_defaults(func=_cmd_report)
    export = sub.add_parser("export", help="export the training records as CSV or Parquet")
    export.add_argument(
        "--format", required=True, choices=("csv", "parquet"), help="file format of the tables"
    )
    export.add_argument(
        "--out", required=True, metavar="DIR", help="folder for trainees, attempts, samples"
    )
    export.add_argument("--trainee", type=_seed, default=None, metavar="ID", help="only theirs")
    export.add_argument(
        "--attempt",
        type=_seed,
        action="extend",
        nargs="+",
        default=None,
        metavar="ID",
        help="only these attempts (repeatable)",
    )
    _db_option(export)
    export.set_defaults(func=_cmd_export)
    serve = sub.add_parser("serve", help="run the browser teleoperation server")
    serve.add_argument("--host", default="127.0.0.1", help="bind address (default: loopback only)")
    serve.add_argument("--port", type=_port, default=8080, help="viser 3-D view port")
    serve.add_argument("--api-port", type=_port, default=8000, help="HTTP API and pages port")
    serve.add_argument(
        "--exercise",
        default=None,  # app.exercise.DEFAULT_EXERCISE, resolved in _cmd_serve (import cost)
        help="exercise to load first (default: stratus_force, in contact: a live image)",
    )
    serve.add_argument(
        "--allow-origin",
        action="append",
        default=[],
        metavar="ORIGIN",
        help="also accept browser requests from this origin, e.g. http://dash.local:3000",
    )
    serve.add_argument(
        "--station-rate",
        type=int,
        choices=(125, 250, 500),
        default=None,
        metavar="HZ",
        help="control rate of every training attempt (125, 250 or 500 Hz; default: the "
        "exercise's own). On 2 cores, 4 trainees at once hold real time at 125 Hz",
    )
    _db_option(serve)
    serve.set_defaults(func=_cmd_serve)
    bench = sub.add_parser("bench", help="run the benchmarks and print JSON")
    bench.add_argument("--quick", action="store_true", help="fewer samples (for smoke tests)")
    bench.set_defaults(func=_cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a bad argument (2, one line already printed)
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    try:
        return int(args.func(args))
    except ScanguideError as exc:
        print(f"scanguide: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        print(f"scanguide: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("scanguide: interrupted (SIGINT)", file=sys.stderr)
        return EXIT_INTERRUPTED


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


if __name__ == "__main__":
    sys.exit(main())
