"""Studies: parameter sweeps of headless runs on a process pool or Ray, into Parquet, plotted.

Modules: `spec` (study files, factors, the runs they make), `runner` (run them, resumable, into
results.parquet), `plot` (matplotlib figures of a results file).
"""

from .plot import plot_results, unit_of
from .runner import RESULTS_FILE, flatten, is_wall_clock, read_rows, run_one, run_study, write_rows
from .spec import Factor, Run, StudyError, StudySpec, load_study, parse_study, toml_literal

__all__ = [
    "RESULTS_FILE",
    "Factor",
    "Run",
    "StudyError",
    "StudySpec",
    "flatten",
    "is_wall_clock",
    "load_study",
    "parse_study",
    "plot_results",
    "read_rows",
    "run_one",
    "run_study",
    "toml_literal",
    "unit_of",
    "write_rows",
]
