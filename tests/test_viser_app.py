"""The viser front end against a real viser server and a real SimulationRunner (no mocks)."""

from __future__ import annotations

import asyncio
import math
import socket
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import viser

# `server` is not an installed package (pyproject installs `app*` only): import it from the tree.
ROOT = str(Path(__file__).resolve().parents[1])
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from app.errors import FixtureParameterError  # noqa: E402
from app.runtime import SimulationRunner  # noqa: E402
from server.viser_app import ViserApp, default_camera  # noqa: E402
from server.viser_fixtures import STATE_COLORS, curve_samples  # noqa: E402
from server.viser_gui import readout_markdown  # noqa: E402
from server.viser_scene import HANDLE_NODE  # noqa: E402


def eventually(condition: Callable[[], bool], timeout: float = 3.0) -> None:
    """Poll until the render thread has caught up (it runs at 30 Hz)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.02)
    raise AssertionError("condition not met in time")


@pytest.fixture
def runner() -> Iterator[SimulationRunner]:
    runner = SimulationRunner("stratus_line")
    runner.start()
    yield runner
    runner.stop()


@pytest.fixture
def idle_app(runner: SimulationRunner) -> Iterator[ViserApp]:
    """An app whose threads are not started (so nothing moves the gizmo behind the test)."""
    app = ViserApp(runner, port=0)  # viser 1.1.1 binds port 0 and reports the real port
    yield app
    app.stop()


@pytest.fixture
def app(idle_app: ViserApp) -> ViserApp:
    idle_app.start()
    return idle_app


def test_default_camera_looks_at_the_probe_over_the_phantom(idle_app: ViserApp) -> None:
    camera = default_camera()
    assert camera.look_at == (-0.45, -0.11, 0.10)
    assert camera.up == (0.0, 0.0, 1.0)
    assert 0.3 < math.dist(camera.position, camera.look_at) < 1.5
    assert camera.position[2] > camera.look_at[2]  # from above
    np.testing.assert_allclose(idle_app.server.initial_camera.position, camera.position)
    np.testing.assert_allclose(idle_app.server.initial_camera.look_at, camera.look_at)
    assert idle_app.server.initial_camera.fov == pytest.approx(camera.fov)


def test_root_serves_the_viser_client(app: ViserApp) -> None:
    assert app.url.startswith("http://127.0.0.1:")
    with urllib.request.urlopen(app.url + "/", timeout=5) as response:
        assert response.status == 200
        assert b"<html" in response.read().lower()


def test_scene_has_the_handle_at_the_engine_pose_and_the_fixture_drawings(app: ViserApp) -> None:
    assert app.gizmo.handle.name == HANDLE_NODE
    eventually(lambda: set(app.fixtures.drawings) == {"lateral_line", "beam_axis", "skin"})
    nodes = {d.node for d in app.fixtures.drawings.values()}
    assert nodes == {"/fixtures/lateral_line", "/fixtures/beam_axis", "/fixtures/skin"}
    line = app.fixtures.drawings["lateral_line"]
    np.testing.assert_allclose(line.root.position, [-0.45, -0.11, 0.102])
    # The direction cone follows the probe tip.
    cone = app.fixtures.drawings["beam_axis"]
    eventually(lambda: np.allclose(cone.root.position, app.runner.latest.tip_position, atol=2e-3))
    # Nobody drags: the gizmo follows the engine's handle (the scripted operator moves it).
    eventually(
        lambda: np.allclose(app.gizmo.handle.position, app.runner.latest.handle_position, atol=1e-3)
    )


def test_gui_labels_are_stable(app: ViserApp) -> None:
    panel = app.panel
    assert panel.exercise.label == "Exercise"
    assert set(panel.exercise.options) >= {"stratus_line", "curve_follow", "free"}
    assert panel.reset_button.label == "Reset"
    assert panel.pause_button.label == "Pause"
    assert panel.snap_button.label == "Snap handle to probe"
    assert [b.label for b in panel.checkboxes.values()] == ["lateral_line", "beam_axis", "skin"]
    labels = {s.label for s, _ in panel.sliders.values()}
    assert labels == {
        "lateral_line eps (mm)",
        "lateral_line n",
        "beam_axis eps (deg)",
        "beam_axis n",
    }
    assert panel.sliders[("lateral_line", "eps")][0].value == pytest.approx(0.2)  # mm
    assert panel.controller["gain"][0].label == "gain (1/s)"
    assert [panel.controller[f"w{i}"][0].value for i in range(6)] == [1, 1, 1, 1, 1, 4]


def test_toggle_fixture_reaches_the_engine_and_recolours(app: ViserApp) -> None:
    app.toggle_fixture("lateral_line", False)
    app.runner.wait_for(lambda s: not s.fixture("lateral_line").enabled)
    drawing = app.fixtures.drawings["lateral_line"]
    eventually(lambda: drawing.state == "disabled")
    eventually(lambda: app.panel.checkboxes["lateral_line"].value is False)  # synced
    tube = app.server.scene._handle_from_node_name["/fixtures/lateral_line/tube"]
    assert tuple(tube.color) == STATE_COLORS["disabled"]  # type: ignore[attr-defined]
    app.toggle_fixture("lateral_line", True)
    app.runner.wait_for(lambda s: s.fixture("lateral_line").enabled)


def test_fixture_params_rebuild_the_drawing_and_bad_values_are_reported(app: ViserApp) -> None:
    app.set_fixture_param("lateral_line", "eps", 0.001)
    app.set_fixture_param("lateral_line", "n", 16)
    snap = app.runner.wait_for(lambda s: s.fixture("lateral_line").params["n"] == 16)
    assert snap.fixture("lateral_line").params["eps"] == pytest.approx(0.001)
    tolerance = snap.fixture("lateral_line").tolerance
    eventually(lambda: app.fixtures.drawings["lateral_line"].tolerance == tolerance)
    eventually(lambda: app.panel.sliders[("lateral_line", "eps")][0].value == pytest.approx(1.0))
    with pytest.raises(FixtureParameterError):
        app.set_fixture_param("lateral_line", "eps", -1.0)
    app.panel.guarded(None, lambda: app.set_fixture_param("lateral_line", "eps", -1.0))
    assert app.panel.last_error is not None and "eps" in app.panel.last_error
    eventually(lambda: "last error" in app.panel.readout.content)


def test_controller_commands_reach_the_engine(app: ViserApp) -> None:
    app.set_controller(gain=30.0, max_linear_speed=0.02, weights=[1, 1, 1, 2, 2, 2])
    snap = app.runner.wait_for(lambda s: s.controller["gain"] == 30.0)
    assert snap.controller["max_linear_speed"] == pytest.approx(0.02)
    assert snap.controller["weights"] == [1, 1, 1, 2, 2, 2]
    eventually(lambda: app.panel.controller["max_linear_speed"][0].value == pytest.approx(20.0))
    with pytest.raises(FixtureParameterError):
        app.set_controller(gain=-1.0)


def test_drag_moves_the_probe_and_holds_the_handle(app: ViserApp) -> None:
    start = app.runner.latest
    target = np.add(start.tip_position, (0.0, 0.01, 0.0))  # 10 mm along the line: allowed
    pose = dict(position=tuple(target), wxyz=start.tip_wxyz)
    assert app.drag(client_id=1, phase="start", position=start.handle_position, wxyz=start.tip_wxyz)
    assert app.drag(client_id=1, phase="update", **pose)  # type: ignore[arg-type]
    snap = app.runner.wait_for(lambda s: abs(s.tip_position[1] - target[1]) < 5e-4, timeout=5.0)
    assert snap.handle_holder == "viser-1"
    assert not app.drag(client_id=2, phase="update", **pose)  # type: ignore[arg-type]
    eventually(lambda: "held by viser-1" in app.panel.readout.content)
    app.drag(client_id=1, phase="end", **pose)  # type: ignore[arg-type]
    app.runner.wait_for(lambda s: s.handle_holder is None)
    assert app.drag(client_id=2, phase="update", **pose)  # type: ignore[arg-type]


def test_gizmo_events_go_through_the_relay(idle_app: ViserApp) -> None:
    start = idle_app.runner.latest
    target = np.add(start.tip_position, (0.0, -0.008, 0.0))
    gizmo = idle_app.gizmo
    gizmo.handle.position = target
    gizmo.handle.wxyz = start.tip_wxyz
    for phase in ("start", "update"):
        event = viser.TransformControlsEvent(
            client=None, client_id=7, target=gizmo.handle, phase=phase
        )
        asyncio.run(gizmo.on_event(event))
    idle_app.start()  # The relay thread now forwards the queued samples.
    snap = idle_app.runner.wait_for(lambda s: abs(s.tip_position[1] - target[1]) < 5e-4, 5.0)
    assert snap.handle_holder == "viser-7"


def test_exercise_change_rebuilds_drawings_and_controls(app: ViserApp) -> None:
    app.load_exercise("curve_follow")
    eventually(lambda: set(app.fixtures.drawings) == {"tip_curve", "shaft_curve"}, timeout=5.0)
    eventually(lambda: list(app.panel.checkboxes) == ["tip_curve", "shaft_curve"])
    eventually(lambda: app.panel.exercise.value == "curve_follow")
    assert app.panel.plot.handle is not None
    assert len(app.panel.plot.handle.series) == 4  # time, 2 fixtures, orientation
    assert app.server.scene._handle_from_node_name.get("/fixtures/lateral_line") is None


def test_pause_reset_and_snap(app: ViserApp) -> None:
    assert app.toggle_pause() is True
    app.runner.wait_for(lambda s: s.paused)
    eventually(lambda: app.panel.pause_button.label == "Resume")
    assert app.toggle_pause() is False
    app.runner.wait_for(lambda s: not s.paused and s.time > 0.2)
    app.reset()
    app.runner.wait_for(lambda s: s.time < 0.1)
    seq = app.runner.latest.handle_seq
    app.snap_handle()
    snap = app.runner.wait_for(lambda s: s.handle_seq > seq)
    assert math.dist(snap.handle_position, snap.tip_position) < 1e-3


def test_stop_frees_the_port(runner: SimulationRunner) -> None:
    app = ViserApp(runner, port=0)
    app.start()
    port = app.server.get_port()
    app.stop()
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", port))


def test_curve_samples_pass_through_the_points() -> None:
    points = [[0.0, 0.0, 0.1], [0.01, 0.0, 0.1], [0.02, 0.01, 0.1], [0.03, 0.01, 0.1]]
    params = {"points": points, "degree": 3, "offset": [0.0, 0.0, 0.1]}
    samples = curve_samples(params)
    shifted = np.add(points, [0.0, 0.0, 0.1])
    np.testing.assert_allclose(samples[0], shifted[0], atol=1e-12)
    np.testing.assert_allclose(samples[-1], shifted[-1], atol=1e-12)
    for p in shifted:
        assert np.min(np.linalg.norm(samples - p, axis=1)) < 5e-4


def test_readout_names_units_and_holder(runner: SimulationRunner) -> None:
    text = readout_markdown(runner.latest, last_error="boom")
    for word in ("lateral_line", "beam_axis", "skin", "mm", "°", "µs", "held by", "boom"):
        assert word in text
