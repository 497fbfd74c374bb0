"""Tests of the parameter validation helpers (app/fixtures/validation.py)."""

from __future__ import annotations

import numpy as np
import pytest

from app.errors import FixtureParameterError, UnknownNameError
from app.fixtures.validation import (
    axis_index,
    choice,
    finite_float,
    format_value,
    integer_in_range,
    points3,
    positive_float,
    unit_vector3,
    vector3,
)

OWNER = "LineFixture 'lateral_line'"


def test_positive_float() -> None:
    assert positive_float(OWNER, "eps", 1) == 1.0
    assert positive_float(OWNER, "eps", np.float32(0.5)) == 0.5
    for bad in (0, -0.001, float("nan"), float("inf"), "0.1", None, True, [0.1]):
        with pytest.raises(FixtureParameterError, match=f"^{OWNER}: eps must be"):
            positive_float(OWNER, "eps", bad)
    with pytest.raises(FixtureParameterError, match="< 1.5708"):
        positive_float(OWNER, "eps", 2.0, below=1.5707963)
    msg = "LineFixture 'lateral_line': eps must be a finite number > 0, got -0.001"
    with pytest.raises(FixtureParameterError) as info:
        positive_float(OWNER, "eps", np.float64(-0.001))
    assert str(info.value) == msg
    assert finite_float(OWNER, "x", -2) == -2.0
    with pytest.raises(FixtureParameterError):
        finite_float(OWNER, "x", float("-inf"))


def test_integer_in_range() -> None:
    assert integer_in_range(OWNER, "n", 8, minimum=3) == 8
    assert integer_in_range(OWNER, "n", np.int64(3), minimum=3) == 3
    for bad in (2, 8.0, 7.5, "8", True, None):
        with pytest.raises(FixtureParameterError, match="n must be an integer >= 3"):
            integer_in_range(OWNER, "n", bad, minimum=3)
    with pytest.raises(FixtureParameterError, match="<= 5"):
        integer_in_range(OWNER, "degree", 6, minimum=1, maximum=5)


def test_vectors() -> None:
    v = [0.0, 3.0, 4.0]
    out = unit_vector3(OWNER, "direction", v)
    np.testing.assert_allclose(out, [0, 0.6, 0.8])
    assert v == [0.0, 3.0, 4.0]  # input untouched
    src = np.array([1.0, 2.0, 3.0])
    copy = vector3(OWNER, "point", src)
    copy[0] = 9.0
    assert src[0] == 1.0  # a copy
    for bad in (
        [0, 0, 0],
        [1e-10, 0, 0],
        [1, 0],
        [1, 0, 0, 0],
        [np.nan, 0, 1],
        "xyz",
        None,
        [[1, 0, 0]],
    ):
        with pytest.raises(FixtureParameterError, match="direction must be 3 finite numbers"):
            unit_vector3(OWNER, "direction", bad)
    with pytest.raises(FixtureParameterError, match="point"):
        vector3(OWNER, "point", [1, "a", 2])


def test_points() -> None:
    pts = points3(OWNER, "points", [[0, 0, 0], [1, 0, 0]])
    assert pts.shape == (2, 3)
    for bad in (
        [[0, 0, 0]],
        [[0, 0], [1, 1]],
        [0, 1, 2],
        [[0, 0, 0], [1, 0, np.inf]],
        [[1, 2, 3], [1, 2]],
    ):
        with pytest.raises(FixtureParameterError, match="points must"):
            points3(OWNER, "points", bad)
    with pytest.raises(FixtureParameterError, match=r"points\[1\] == points\[2\]"):
        points3(OWNER, "points", [[0, 0, 0], [1, 0, 0], [1, 0, 0]])


def test_choice_and_axis() -> None:
    assert choice(OWNER, "mode", "above", ("above", "within")) == "above"
    with pytest.raises(FixtureParameterError, match="mode must be one of 'above', 'within'"):
        choice(OWNER, "mode", "below", ("above", "within"))
    assert axis_index(OWNER, "axis", "y") == 1
    with pytest.raises(UnknownNameError, match="valid axes: 'x', 'y', 'z'"):
        axis_index(OWNER, "axis", "q")


def test_format_value_is_short() -> None:
    assert format_value(np.float64(-0.001)) == "-0.001"
    assert format_value(np.zeros(3)) == "[0.0, 0.0, 0.0]"
    assert len(format_value(np.zeros((1000, 3)))) <= 120
