"""Study files: an exercise, factors over `--set` keys, seeds, and the runs they make.

    exercise = "stratus_line"          # a shipped exercise or a .toml path (relative to this file)
    seeds = 2                          # runs per combination, seeds 0..seeds−1 (≥ 1)
    seconds = 2.0                      # simulated time per run [s] (default: the exercise's)
    design = "grid"                    # optional: "grid" (default) or "random"
    samples = 20                       # random design: combinations drawn (≥ 1)
    seed = 0                           # random design: seed of the draws
    [factors]                          # any `--set` key (app.exercise), at least one
    "fixtures.lateral_line.n" = [4, 8]         # levels: a non-empty list of TOML values
    "controller.gain" = [10.0, 20.0]
    "fixtures.lateral_line.eps" = { low = 1e-5, high = 1e-3, log = true }   # random design only

A grid study runs every combination of the listed levels, each with every seed. A random study
draws `samples` combinations: a list factor takes one of its levels, a range factor a value
uniform in [low, high] (log-uniform with `log = true`; integers when both bounds are integers).
Each run has an id made from its exercise, factor values, seed and seconds, so a results file
knows which runs it already holds (resume).

Errors in the study file (unknown table keys, a bad count, an unknown factor key, an empty list)
raise `StudyError` naming the value, before any run: each factor's first level (or low bound) is
loaded into the exercise once, so a typo fails here and not in every run. Any other level that the
exercise rejects (say ε ≤ 0) is a failed run, recorded with its error.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.errors import ScanguideError
from app.exercise import MAX_DURATION_S, exercise_path, load_exercise

#: Most runs one study may make (a guard against a factor grid that explodes).
MAX_RUNS = 100_000
_KEYS = {"exercise", "seeds", "seconds", "design", "samples", "seed", "factors", "description"}


class StudyError(ScanguideError):
    """A study file that cannot be run: the message names the file and the bad value."""


@dataclass(frozen=True)
class Factor:
    """One study factor: a `--set` key and its levels (a list) or range (random design)."""

    key: str
    levels: tuple[Any, ...] = ()
    low: float | None = None
    high: float | None = None
    log: bool = False

    @property
    def is_range(self) -> bool:
        return self.low is not None

    def draw(self, rng: np.random.Generator) -> Any:
        """One random level."""
        if not self.is_range:
            return self.levels[int(rng.integers(len(self.levels)))]
        assert self.low is not None and self.high is not None
        integer = isinstance(self.low, int) and isinstance(self.high, int)
        if self.log:
            value = math.exp(rng.uniform(math.log(self.low), math.log(self.high)))
        else:
            value = rng.uniform(self.low, self.high)
        return int(round(value)) if integer else float(value)


@dataclass(frozen=True)
class Run:
    """One run of a study: the exercise with these `--set` values and this seed."""

    exercise: str
    factors: tuple[tuple[str, Any], ...]
    seed: int
    seconds: float | None

    @property
    def overrides(self) -> list[str]:
        """The `--set key=value` strings of the run."""
        return [f"{key}={toml_literal(value)}" for key, value in self.factors]

    @property
    def run_id(self) -> str:
        """A stable id of what the run computes (exercise, factor values, seed, seconds)."""
        text = json.dumps(
            [self.exercise, [[k, v] for k, v in self.factors], self.seed, self.seconds],
            sort_keys=True,
        )
        return hashlib.sha1(text.encode()).hexdigest()[:16]


def toml_literal(value: Any) -> str:
    """A TOML literal of a level (what `--set` parses back into the same value)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)  # TOML has no surrogate-pair escapes
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_literal(v) for v in value) + "]"
    raise TypeError(f"not a TOML scalar or array: {value!r}")


@dataclass(frozen=True)
class StudySpec:
    """A parsed study file (see the module docstring)."""

    exercise: str
    seeds: int
    seconds: float | None
    factors: tuple[Factor, ...]
    design: str = "grid"
    samples: int = 0
    seed: int = 0
    source: str = "study"

    def runs(self) -> list[Run]:
        """Every run of the study, in a stable order (combination-major, then seed)."""
        if self.design == "grid":
            combos = list(itertools.product(*(f.levels for f in self.factors)))
        else:
            rng = np.random.default_rng(self.seed)
            combos = [tuple(f.draw(rng) for f in self.factors) for _ in range(self.samples)]
        keys = [f.key for f in self.factors]
        return [
            Run(self.exercise, tuple(zip(keys, combo, strict=True)), seed, self.seconds)
            for combo in combos
            for seed in range(self.seeds)
        ]

    @property
    def factor_keys(self) -> list[str]:
        return [f.key for f in self.factors]


def _count(source: str, name: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise StudyError(f"{source}: {name} must be an integer ≥ {low}, got {value!r}")
    return value


def _factor(source: str, key: str, value: Any, design: str) -> Factor:
    where = f"{source}: factors.{key!r}"
    if isinstance(value, list):
        if not value:
            raise StudyError(f"{where}: expected a non-empty list of levels, got []")
        for level in value:
            try:
                toml_literal(level)
            except TypeError:
                raise StudyError(f"{where}: level {level!r} is not a TOML value") from None
        return Factor(key, levels=tuple(value))
    if isinstance(value, Mapping):
        if design != "random":
            raise StudyError(f'{where}: a range {{low, high}} needs design = "random"')
        unknown = set(value) - {"low", "high", "log"}
        if unknown:
            raise StudyError(f"{where}: unknown keys {sorted(unknown)}; known: low, high, log")
        low, high, log = value.get("low"), value.get("high"), bool(value.get("log", False))
        for name, bound in (("low", low), ("high", high)):
            if isinstance(bound, bool) or not isinstance(bound, int | float):
                raise StudyError(f"{where}: {name} must be a number, got {bound!r}")
            if not math.isfinite(bound):
                raise StudyError(f"{where}: {name} must be finite, got {bound!r}")
        assert low is not None and high is not None
        if not low < high:
            raise StudyError(f"{where}: need low < high, got low={low!r}, high={high!r}")
        if log and low <= 0:
            raise StudyError(f"{where}: log = true needs low > 0, got {low!r}")
        return Factor(key, low=low, high=high, log=log)
    raise StudyError(f"{where}: expected a list of levels or a {{low, high}} table, got {value!r}")


def parse_study(
    raw: Mapping[str, Any], source: str = "study", base: Path | None = None
) -> StudySpec:
    """Check a study table and return its spec.

    Args:
        raw: The parsed TOML.
        source: Named in errors (the file).
        base: Folder that a relative exercise .toml path is relative to.

    Raises:
        StudyError: Naming the bad key or value.
    """
    unknown = set(raw) - _KEYS
    if unknown:
        raise StudyError(f"{source}: unknown keys {sorted(unknown)}; known: {sorted(_KEYS)}")
    exercise = raw.get("exercise")
    if not isinstance(exercise, str) or not exercise:
        raise StudyError(f"{source}: exercise must name an exercise, got {exercise!r}")
    if exercise.endswith(".toml") and base is not None and not Path(exercise).is_absolute():
        exercise = str((base / exercise).resolve())
    try:
        exercise_path(exercise)
    except ScanguideError as error:
        raise StudyError(f"{source}: exercise: {error}") from None
    seeds = _count(source, "seeds", raw.get("seeds", 1), 1)
    seconds = raw.get("seconds")
    if seconds is not None:
        ok = isinstance(seconds, int | float) and not isinstance(seconds, bool)
        if not (ok and 0 < seconds <= MAX_DURATION_S):
            raise StudyError(
                f"{source}: seconds must be a number in (0, {MAX_DURATION_S:g}] s, got {seconds!r}"
            )
        seconds = float(seconds)
    design = raw.get("design", "grid")
    if design not in ("grid", "random"):
        raise StudyError(f'{source}: design must be "grid" or "random", got {design!r}')
    samples = _count(source, "samples", raw.get("samples", 1), 1) if design == "random" else 0
    seed = _count(source, "seed", raw.get("seed", 0), 0)
    table = raw.get("factors")
    if not isinstance(table, Mapping) or not table:
        raise StudyError(f"{source}: [factors] must hold at least one `--set` key")
    factors = tuple(_factor(source, str(k), v, design) for k, v in table.items())
    spec = StudySpec(exercise, seeds, seconds, factors, design, samples, seed, source)
    count = (
        len(spec.runs())
        if design == "random"
        else seeds * math.prod(len(f.levels) for f in factors)
    )
    if count > MAX_RUNS:
        raise StudyError(f"{source}: {count} runs, more than MAX_RUNS = {MAX_RUNS}")
    # Each key must address the exercise (a typo fails here, not in every run).
    for factor in factors:
        level = factor.levels[0] if not factor.is_range else factor.low
        try:
            load_exercise(exercise, [f"{factor.key}={toml_literal(level)}"])
        except ScanguideError as error:
            raise StudyError(f"{source}: factors.{factor.key!r}: {error}") from None
    return spec


def load_study(path: str | Path) -> StudySpec:
    """Read and check a study file.

    Raises:
        StudyError: Missing file, malformed TOML, or a bad value (named).
    """
    file = Path(path)
    if not file.is_file():
        raise StudyError(f"{file}: study file not found")
    try:
        raw = tomllib.loads(file.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise StudyError(f"{file}: not valid TOML: {error}") from None
    return parse_study(raw, str(file), base=file.parent)
