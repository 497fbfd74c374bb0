"""Tests of the fixture registry and make_fixture (app/fixtures/registry.py)."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from app.errors import FixtureParameterError, UnknownNameError
from app.fixtures import (
    FIXTURE_TYPES,
    CurveFixture,
    DirectionFixture,
    Fixture,
    LineFixture,
    PlaneFixture,
    PointFixture,
    RcmFixture,
    SurfaceFixture,
    SurfaceNormalFixture,
    make_fixture,
)

TOML = """
[[fixtures]]
type = "point"
name = "hold"
frame = "probe_tip"
point = [0.4, 0.0, 0.1]
eps = 0.001
m = 5

[[fixtures]]
type = "direction"
name = "upright"
frame = "probe_tip"
direction = [0, 0, -1]
eps = 0.05
axis = "z"

[[fixtures]]
type = "line"
name = "lateral_line"
frame = "probe_tip"
point = [0.4, 0.0, 0.1]
direction = [1, 0, 0]
eps = 0.001
n = 8

[[fixtures]]
type = "rcm"
name = "pivot"
frame = "probe_shaft"
point = [0.4, 0.0, 0.2]
eps = 0.002

[[fixtures]]
type = "plane"
name = "skin"
frame = "probe_tip"
point = [0, 0, 0.05]
normal = [0, 0, 1]
mode = "above"

[[fixtures]]
type = "plane"
name = "slab"
frame = "probe_tip"
point = [0, 0, 0.05]
normal = [0, 0, 1]
mode = "within"
eps = 0.002
enabled = false

[[fixtures]]
type = "curve"
name = "scan"
frame = "probe_tip"
points = [[0.3, 0, 0.1], [0.35, 0.02, 0.1], [0.4, 0.0, 0.1], [0.45, -0.02, 0.1]]
eps = 0.001
degree = 3
offset = [0, 0, 0.1]

[[fixtures]]
type = "surface"
name = "skin_contact"
frame = "probe_tip"
shape = "cylinder"
point = [0.4, 0.2, -0.1]
direction = [1.0, 0.0, 0.0]
radius = 0.2
eps = 0.00002

[[fixtures]]
type = "surface_normal"
name = "skin_normal"
frame = "probe_tip"
point = [0.4, 0.0, 0.1]
direction = [0.0, 0.0, 1.0]
eps = 0.01
"""


def test_make_fixture_builds_every_type_from_toml() -> None:
    specs = tomllib.loads(TOML)["fixtures"]
    fixtures = [make_fixture(spec) for spec in specs]
    assert [type(f) for f in fixtures] == [
        PointFixture,
        DirectionFixture,
        LineFixture,
        RcmFixture,
        PlaneFixture,
        PlaneFixture,
        CurveFixture,
        SurfaceFixture,
        SurfaceNormalFixture,
    ]
    assert {f.type_name for f in fixtures} == set(FIXTURE_TYPES)
    assert [f.enabled for f in fixtures] == [True] * 5 + [False, True, True, True]
    for f, spec in zip(fixtures, specs, strict=True):
        assert f.name == spec["name"] and f.frame == spec["frame"]
        # Round trip: params() + type/name/frame rebuilds an equal fixture.
        clone = make_fixture({"type": f.type_name, "name": f.name, "frame": f.frame, **f.params()})
        assert clone.params() == f.params()
        H, h = f.rows(np.array([0.41, 0.001, 0.1]), np.eye(3))
        assert H.shape == (f.num_rows, 6) and h.shape == (f.num_rows,)


def test_registry_keys_are_type_names() -> None:
    assert sorted(FIXTURE_TYPES) == [
        "curve", "direction", "line", "plane", "point", "rcm", "surface", "surface_normal"
    ]  # fmt: skip
    for key, cls in FIXTURE_TYPES.items():
        assert cls.type_name == key and issubclass(cls, Fixture)


def test_unknown_type_lists_the_valid_ones() -> None:
    with pytest.raises(UnknownNameError) as info:
        make_fixture({"type": "cylinder", "name": "c", "frame": "probe_tip"})
    msg = str(info.value)
    assert "'cylinder'" in msg
    for name in FIXTURE_TYPES:
        assert name in msg


def test_unknown_key_is_named() -> None:
    spec = {"type": "line", "name": "l", "frame": "probe_tip", "point": [0, 0, 0],
            "direction": [1, 0, 0], "eps": 1e-3, "normal": [0, 0, 1]}  # fmt: skip
    with pytest.raises(FixtureParameterError, match="unknown key 'normal'"):
        make_fixture(spec)


@pytest.mark.parametrize("missing", ["type", "name", "frame", "point", "direction", "eps"])
def test_missing_key_is_named(missing: str) -> None:
    spec: dict[str, object] = {"type": "line", "name": "l", "frame": "probe_tip",
                               "point": [0, 0, 0], "direction": [1, 0, 0], "eps": 1e-3}  # fmt: skip
    del spec[missing]
    with pytest.raises(FixtureParameterError, match=f"missing key '{missing}'"):
        make_fixture(spec)


def test_bad_values_in_spec() -> None:
    base = {"type": "line", "name": "l", "frame": "probe_tip", "point": [0, 0, 0],
            "direction": [1, 0, 0], "eps": 1e-3}  # fmt: skip
    with pytest.raises(FixtureParameterError, match="LineFixture 'l': n "):
        make_fixture({**base, "n": 2})
    with pytest.raises(FixtureParameterError, match="enabled"):
        make_fixture({**base, "enabled": "yes"})
    with pytest.raises(FixtureParameterError, match="name"):
        make_fixture({**base, "name": ""})
    with pytest.raises(FixtureParameterError, match="frame"):
        make_fixture({**base, "frame": 3})
    with pytest.raises(UnknownNameError, match="valid types"):
        make_fixture({**base, "type": 3})
    with pytest.raises(FixtureParameterError):
        make_fixture([("type", "line")])  # type: ignore[arg-type]
