"""Exercise files (`scenes/exercises/*.toml`): the single description of a task.

    name = "stratus_line"              # must match the file name
    description = "…"
    scene = "ur5_probe.xml"            # MJCF in scenes/
    q0 = [6 joint angles, rad]         # initial joint pose, UR controller convention
    duration = 8.0                     # s (optional: default = the operator script's duration)
    control_rate = 500.0               # Hz (optional)
    seed = 0                           # optional
    [controller]                       # optional: any ControllerParams field but dt
    [[fixtures]]                       # zero or more: type, name, frame + the fixture's parameters
    [operator]                         # the scripted hand: type = "waypoints" | "static", …
    [force]                            # optional: force-regulated scanning (app/force.py)
    [realism]                          # optional, off by default: encoder_noise [rad], latency [s]
    [stratus]                          # optional: the ideal lateral line for sweep quality

Overrides (`--set key=value`) address keys by dotted path; fixtures by their name:
`duration=5`, `controller.gain=10`, `fixtures.lateral_line.eps=0.001`, `operator.speed=0.02`.
Values are TOML literals (`[0, 1, 0]`, `0.5`, `"z"`); anything that does not parse is a string.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .controller import ControllerParams
from .errors import ExerciseError, ScanguideError, UnknownNameError
from .model import EXERCISES_DIR

_TOP_KEYS = {
    "name",
    "description",
    "scene",
    "q0",
    "duration",
    "control_rate",
    "seed",
    "controller",
    "fixtures",
    "operator",
    "force",
    "realism",
    "stratus",
}
_CONTROLLER_KEYS = {f.name for f in dataclasses.fields(ControllerParams)} - {"dt"}


@dataclass(frozen=True)
class Exercise:
    """A validated exercise: plain data, ready to build a session from."""

    name: str
    description: str
    scene: str
    q0: np.ndarray
    duration: float | None
    control_rate: float
    seed: int
    controller: dict[str, Any]
    fixtures: list[dict[str, Any]]
    operator: dict[str, Any]
    source: str
    force: dict[str, Any] = dataclasses.field(default_factory=dict)
    realism: dict[str, Any] = dataclasses.field(default_factory=dict)
    stratus: dict[str, Any] = dataclasses.field(default_factory=dict)

    def controller_params(self) -> ControllerParams:
        """ControllerParams with this exercise's settings and dt = 1/control_rate."""
        values = dict(self.controller)
        if "weights" in values:
            values["weights"] = tuple(values["weights"])
        return ControllerParams(dt=1.0 / self.control_rate, **values)


def list_exercises() -> list[str]:
    """Names of the shipped exercises."""
    return sorted(p.stem for p in EXERCISES_DIR.glob("*.toml"))


def exercise_path(name_or_path: str | Path) -> Path:
    """Resolve an exercise name (or a path to a .toml file)."""
    path = Path(name_or_path)
    if path.suffix == ".toml":
        if not path.is_file():
            raise UnknownNameError(f"{path}: exercise file not found")
        return path
    candidate = EXERCISES_DIR / f"{name_or_path}.toml"
    if not candidate.is_file():
        raise UnknownNameError(
            f"unknown exercise {str(name_or_path)!r}; known exercises: {list_exercises()}"
        )
    return candidate


def parse_override(text: str) -> tuple[list[str], Any]:
    """Split `a.b.c=value` into its key path and parsed TOML value."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ExerciseError(f"--set {text!r}: expected key=value")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key.strip().split("."), value


def apply_overrides(raw: dict[str, Any], overrides: Sequence[str], source: str) -> dict[str, Any]:
    """A copy of the raw exercise table with `key=value` overrides applied."""
    data = copy.deepcopy(raw)
    for text in overrides:
        path, value = parse_override(text)
        node: Any = data
        if path[0] == "fixtures":
            fixtures = data.get("fixtures", [])
            by_name = {f.get("name"): f for f in fixtures if isinstance(f, dict)}
            if len(path) < 3 or path[1] not in by_name:
                raise ExerciseError(
                    f"{source}: --set {text}: expected fixtures.NAME.KEY with NAME one of "
                    f"{sorted(str(n) for n in by_name)}"
                )
            node, path = by_name[path[1]], path[2:]
        for part in path[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ExerciseError(f"{source}: --set {text}: {part!r} is not a table")
        node[path[-1]] = value
    return data


def _number(source: str, key: str, value: Any, *, positive: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ExerciseError(f"{source}: {key}: expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise ExerciseError(f"{source}: {key}: must be > 0, got {value!r}")
    return float(value)


def validate(raw: Mapping[str, Any], source: str) -> Exercise:
    """Check an exercise table and return it as an `Exercise` (raises ExerciseError)."""
    unknown = sorted(set(raw) - _TOP_KEYS)
    if unknown:
        raise ExerciseError(f"{source}: {unknown[0]}: unknown key; valid keys: {sorted(_TOP_KEYS)}")
    for key in ("name", "q0", "operator"):
        if key not in raw:
            raise ExerciseError(f"{source}: {key}: missing")
    name = raw["name"]
    if not isinstance(name, str) or not name:
        raise ExerciseError(f"{source}: name: expected a non-empty string, got {name!r}")
    q0_raw = raw["q0"]
    if not isinstance(q0_raw, list) or len(q0_raw) != 6:
        raise ExerciseError(f"{source}: q0: expected 6 joint angles in rad, got {q0_raw!r}")
    q0 = np.array([_number(source, f"q0[{i}]", v, positive=False) for i, v in enumerate(q0_raw)])
    duration = raw.get("duration")
    if duration is not None:
        duration = _number(source, "duration", duration)
    control_rate = _number(source, "control_rate", raw.get("control_rate", 500.0))
    seed = raw.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ExerciseError(f"{source}: seed: expected an integer ≥ 0, got {seed!r}")
    controller = raw.get("controller", {})
    if not isinstance(controller, dict):
        raise ExerciseError(f"{source}: controller: expected a table, got {controller!r}")
    for key, value in controller.items():
        if key not in _CONTROLLER_KEYS:
            raise ExerciseError(
                f"{source}: controller.{key}: unknown key; valid keys: {sorted(_CONTROLLER_KEYS)}"
            )
        if key == "weights":
            if not isinstance(value, list) or len(value) != 6:
                raise ExerciseError(
                    f"{source}: controller.weights: expected 6 numbers, got {value!r}"
                )
            for i, w in enumerate(value):
                if _number(source, f"controller.weights[{i}]", w, positive=False) < 0:
                    raise ExerciseError(
                        f"{source}: controller.weights[{i}]: must be ≥ 0, got {w!r}"
                    )
        else:
            _number(source, f"controller.{key}", value)
    fixtures = raw.get("fixtures", [])
    if not isinstance(fixtures, list) or not all(isinstance(f, dict) for f in fixtures):
        raise ExerciseError(f"{source}: fixtures: expected an array of tables")
    names = [f.get("name") for f in fixtures]
    for i, fixture_name in enumerate(names):
        if not isinstance(fixture_name, str) or not fixture_name:
            raise ExerciseError(f"{source}: fixtures[{i}].name: missing or not a string")
        if names.count(fixture_name) > 1:
            raise ExerciseError(f"{source}: fixtures[{i}].name: duplicate name {fixture_name!r}")
    operator = raw["operator"]
    if not isinstance(operator, dict):
        raise ExerciseError(f"{source}: operator: expected a table, got {operator!r}")
    force = raw.get("force", {})
    if not isinstance(force, dict):
        raise ExerciseError(f"{source}: force: expected a table, got {force!r}")
    realism = raw.get("realism", {})
    if not isinstance(realism, dict):
        raise ExerciseError(f"{source}: realism: expected a table, got {realism!r}")
    for key, value in realism.items():
        if key not in ("encoder_noise", "latency"):
            raise ExerciseError(
                f"{source}: realism.{key}: unknown key; valid keys: ['encoder_noise', 'latency']"
            )
        if _number(source, f"realism.{key}", value, positive=False) < 0:
            raise ExerciseError(f"{source}: realism.{key}: must be ≥ 0, got {value!r}")
    stratus = raw.get("stratus", {})
    if not isinstance(stratus, dict):
        raise ExerciseError(f"{source}: stratus: expected a table, got {stratus!r}")
    description = raw.get("description", "")
    scene = raw.get("scene", "ur5_probe.xml")
    if not isinstance(scene, str):
        raise ExerciseError(f"{source}: scene: expected a file name, got {scene!r}")
    return Exercise(
        name=name,
        description=str(description),
        scene=scene,
        q0=q0,
        duration=duration,
        control_rate=control_rate,
        seed=seed,
        controller=dict(controller),
        fixtures=[dict(f) for f in fixtures],
        operator=dict(operator),
        source=source,
        force=dict(force),
        realism=dict(realism),
        stratus=dict(stratus),
    )


def load_exercise(name_or_path: str | Path, overrides: Sequence[str] = ()) -> Exercise:
    """Read, override and validate an exercise file.

    Raises:
        UnknownNameError: No such exercise.
        ExerciseError: The file is malformed; the message names the file, the key and the problem.
    """
    path = exercise_path(name_or_path)
    source = path.name
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ExerciseError(f"{source}: not valid TOML: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ExerciseError(f"{source}: cannot read: {exc}") from None
    raw = apply_overrides(raw, overrides, source)
    try:
        return validate(raw, source)
    except ScanguideError:
        raise
    except (TypeError, ValueError) as exc:  # Defensive: a shape we did not foresee.
        raise ExerciseError(f"{source}: {exc}") from None
