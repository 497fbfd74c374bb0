"""The curve fixture's curvature-aware tube (issue 12 item 4).

The tube's radius is capped at a fraction of the local radius of curvature, taken as the smallest
over ± `lookahead` of arc length. Under the paper's conditions (`lkt2005_curve`: ε = 1 mm, 30 ms
latency, 5 mm/s) it must cut the largest tip error near the sharp turns by ≥ 2× at the same mean
speed. Closed-loop runs measure the simulated tip (MuJoCo, daqp).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.errors import FixtureParameterError
from app.fixtures import CurveFixture
from app.session import Session

MM = 1e-3
#: The lkt2005 curve's two sharp turns (world x, y) [m], and "near" one [m] (tests/test_lkt2005).
TURNS = np.array([[-0.42, -0.15], [-0.47, -0.11]])
NEAR_TURN = 5 * MM
CURVATURE_AWARE = [
    f"fixtures.{name}.curvature_fraction=0.25" for name in ("tip_curve", "shaft_curve")
]


def _arc(radius: float, degrees: float = 120.0, count: int = 40) -> np.ndarray:
    angle = np.radians(np.linspace(0.0, degrees, count))
    return np.column_stack([radius * np.cos(angle), radius * np.sin(angle), np.zeros(count)])


@settings(max_examples=20, deadline=None, derandomize=True)
@given(radius=st.floats(2e-3, 0.2), fraction=st.floats(0.05, 1.0))
def test_tube_radius_is_the_fraction_of_the_radius_of_curvature(radius, fraction):
    """On a circular arc of radius R the tube is min(ε, f·R) away from the ends."""
    eps = 1e-3
    arc = CurveFixture(
        "arc", "probe_tip", points=_arc(radius), eps=eps, curvature_fraction=fraction, lookahead=0
    )
    middle = arc.length / 2
    assert arc.radius_at(middle) == pytest.approx(min(eps, fraction * radius), rel=2e-3)
    plain = CurveFixture("arc", "probe_tip", points=_arc(radius), eps=eps)
    assert plain.radius_at(middle) == eps  # off by default: the paper's constant ε


def test_lookahead_narrows_the_tube_before_a_turn():
    """A straight leg, a tight turn, a straight leg: the tube narrows `lookahead` before it."""
    legs = np.array([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [0.02, 0.002, 0.0], [0.0, 0.002, 0.0]])
    path = np.vstack([np.linspace(legs[i], legs[i + 1], 12, endpoint=False) for i in range(3)])
    curve = CurveFixture(
        "u", "probe_tip", points=path, eps=1e-3, degree=3, curvature_fraction=0.25, lookahead=5e-3
    )
    near = curve.closest(np.array([0.017, 0.0, 0.0]))[0]  # 3 mm before the turn
    far = curve.closest(np.array([0.005, 0.0, 0.0]))[0]  # 15 mm before it
    assert curve.radius_at(near) < 0.5e-3 < curve.radius_at(far)
    on_curve = curve.closest(np.array([0.017, 0.0, 0.0]))[1]
    _, h_near = curve.rows(on_curve, np.eye(3))
    # The rows hold the narrower radius: on the curve, h = −ε(u).
    assert np.allclose(h_near, -curve.radius_at(near), atol=1e-9)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("curvature_fraction", -0.1, "in [0, 1]"),
        ("curvature_fraction", 1.5, "in [0, 1]"),
        ("curvature_fraction", math.nan, "curvature_fraction"),
        ("lookahead", -1e-3, "≥ 0 m"),
    ],
)
def test_bad_curvature_options_are_named(key, value, message):
    with pytest.raises(FixtureParameterError, match="curvature_fraction|lookahead") as info:
        CurveFixture("c", "probe_tip", points=_arc(0.05), eps=1e-3, **{key: value})
    assert message in str(info.value)


def _turn_run(overrides: list[str]) -> dict[str, float]:
    session = Session.load("lkt2005_curve", overrides=overrides)
    session.run(session.duration)
    rec = session.recorder
    tip = np.column_stack([rec.column("tip_x"), rec.column("tip_y"), rec.column("tip_z")])
    error, t = rec.column("tip_curve_error"), rec.column("t")
    near = np.min(np.linalg.norm(tip[:, None, :2] - TURNS[None], axis=2), axis=1) < NEAR_TURN
    moving = t > 1.0
    path = np.linalg.norm(np.diff(tip[moving], axis=0), axis=1).sum()
    return {
        "turn_max": float(error[near & moving].max()),
        "turn_mean": float(error[near & moving].mean()),
        "elsewhere_max": float(error[~near & moving].max()),
        "speed": float(path / (t[moving][-1] - t[moving][0])),
        "end": float(np.linalg.norm(tip[-1, :2] - np.array([-0.42, -0.07]))),
    }


def test_curvature_aware_tube_halves_the_error_at_the_turns():
    """lkt2005_curve, ε = 1 mm, 30 ms latency: max tip error near the turns 0.580 → 0.261 mm
    measured (2.2×), at the same mean tip speed (5.77 → 5.74 mm/s), the whole curve followed."""
    paper = _turn_run([])
    aware = _turn_run(CURVATURE_AWARE)
    print(
        f"\nturn max {paper['turn_max'] / MM:.3f} → {aware['turn_max'] / MM:.3f} mm, mean "
        f"{paper['turn_mean'] / MM:.3f} → {aware['turn_mean'] / MM:.3f} mm; speed "
        f"{paper['speed'] / MM:.2f} → {aware['speed'] / MM:.2f} mm/s"
    )
    assert aware["turn_max"] * 2.0 <= paper["turn_max"]
    assert aware["speed"] == pytest.approx(paper["speed"], rel=0.02)
    assert aware["elsewhere_max"] <= paper["elsewhere_max"] + 0.01 * MM
    assert aware["end"] < 1 * MM and paper["end"] < 1 * MM
