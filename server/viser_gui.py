"""The viser control panel: exercise, fixtures, controller, buttons, live readouts and a plot.

Callbacks run on viser's thread pool; they only call the `Commands` (which queue runner
commands) and never touch scene handles. Widgets are created, rebuilt and synced from
snapshots by the render thread only. A programmatic ``handle.value = …`` fires callbacks with
``event.client is None``; those are ignored, so syncing a widget never echoes a command.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any, Protocol

import viser

from app.runtime import FixtureSnapshot, Snapshot

from .viser_fixtures import ErrorPlot, display_unit

log = logging.getLogger(__name__)

WEIGHT_LABELS = ("W x", "W y", "W z", "W rx", "W ry", "W rz")
_SYNC_QUIET = 1.0  # [s]: don't overwrite a widget a browser changed less than this ago

# Controller sliders: key -> (label, min, max, step, display factor from SI).
CONTROLLER_SLIDERS: dict[str, tuple[str, float, float, float, float]] = {
    "gain": ("gain (1/s)", 0.5, 200.0, 0.5, 1.0),
    "max_linear_speed": ("max linear speed (mm/s)", 1.0, 200.0, 1.0, 1e3),
    "max_angular_speed": ("max angular speed (deg/s)", 1.0, 180.0, 1.0, 180.0 / math.pi),
}


class Commands(Protocol):
    """What the panel may ask for (implemented by `ViserApp`, each raising on bad input)."""

    def toggle_fixture(self, name: str, enabled: bool) -> None: ...
    def set_fixture_param(self, name: str, key: str, value: float) -> None: ...
    def set_controller(self, **values: Any) -> None: ...
    def load_exercise(self, name: str) -> None: ...
    def reset(self) -> None: ...
    def toggle_pause(self) -> bool: ...
    def snap_handle(self) -> None: ...


def eps_slider(fixture_type: str) -> tuple[str, float, float, float, float]:
    """(unit, min, max, step, factor from SI) of a fixture's ε slider: mm, or degrees."""
    if fixture_type == "direction":  # 0.001–0.2 rad
        return "deg", 0.06, 11.45, 0.01, 180.0 / math.pi
    return "mm", 0.05, 5.0, 0.01, 1e3  # 0.00005–0.005 m


def fixture_structure(snapshot: Snapshot) -> tuple[Any, ...]:
    """What the fixture controls depend on: a change means rebuild them."""
    return (
        snapshot.exercise,
        tuple(
            (f.name, f.type, tuple(k for k, v in f.params.items() if v is not None))
            for f in snapshot.fixtures
        ),
    )


def _fmt_error(fixture: FixtureSnapshot) -> str:
    unit, factor = display_unit(fixture.type)
    digits = 3 if unit == "mm" else 2
    text = (
        f"{fixture.error * factor:.{digits}f} {unit} (tol {fixture.tolerance * factor:.{digits}f})"
    )
    if fixture.violation > 0.0:
        text += f" **VIOLATED by {fixture.violation * factor:.{digits}f} {unit}**"
    return text


def readout_markdown(snapshot: Snapshot, *, last_error: str | None = None) -> str:
    """Live readout: status, solve time [µs], orientation error [°], handle holder, fixtures."""
    holder = snapshot.handle_holder or "nobody"
    lines = [
        f"**{snapshot.exercise}** · t = {snapshot.time:.2f} s"
        + (" · **paused**" if snapshot.paused else ""),
        "",
        f"status: `{snapshot.status}` · solve time: {snapshot.solve_time * 1e6:.0f} µs",
        "",
        f"orientation error: {math.degrees(snapshot.orientation_error):.2f}°"
        f" · contact: {snapshot.contact_force:.1f} N",
        "",
        f"handle held by {holder}",
        "",
    ]
    for f in snapshot.fixtures:
        state = f"**{f.state}**" if f.state == "violated" else f.state
        lines += [f"`{f.name}` {state}: {_fmt_error(f)}", ""]
    if last_error:
        lines.append(f"last error: {last_error}")
    return "\n".join(lines)


class ControlPanel:
    """Widgets of the panel; labels are stable (browser tests find them by their text).

    Labels: dropdown "Exercise"; buttons "Reset", "Pause" (reads "Resume" while paused),
    "Snap handle to probe"; folder "Fixtures" with a checkbox per fixture labelled with its
    name and sliders "<name> eps (mm)" / "<name> eps (deg)", "<name> n"; folder "Controller"
    with "gain (1/s)", "max linear speed (mm/s)", "max angular speed (deg/s)", "W x" … "W rz".

    Args:
        server: The viser server.
        commands: Where widget changes go.
        snapshot: The state to build from.
        rate_hz: Render rate, for the plot's history length, [Hz].
        locked: Widgets shown but disabled: "exercise" and "reset" (an attempt is one run of
            one exercise), or "all" (a watcher's read-only view). The commands refuse them too.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        *,
        commands: Commands,
        snapshot: Snapshot,
        rate_hz: float,
        locked: frozenset[str] = frozenset(),
    ) -> None:
        self._server, self._commands = server, commands
        self._locked_all = "all" in locked
        self.last_error: str | None = None
        self._touched: dict[int, float] = {}  # id(widget) -> time.monotonic() of browser input
        gui = server.gui
        self.exercise = gui.add_dropdown(
            "Exercise", snapshot.exercises, initial_value=snapshot.exercise, order=0
        )
        self._on(self.exercise, lambda: commands.load_exercise(self.exercise.value))
        self.reset_button = gui.add_button("Reset", order=1)
        self.pause_button = gui.add_button("Pause", order=2)
        self.snap_button = gui.add_button("Snap handle to probe", order=3)
        self._on_click(self.reset_button, commands.reset)
        self._on_click(self.pause_button, commands.toggle_pause)
        self._on_click(self.snap_button, commands.snap_handle)
        self.readout = gui.add_markdown(readout_markdown(snapshot), order=4)
        self.plot = ErrorPlot(server, order=5, rate_hz=rate_hz)
        self.fixtures_folder: viser.GuiFolderHandle | None = None
        self.checkboxes: dict[str, viser.GuiCheckboxHandle] = {}
        #: (fixture, param) -> (slider, factor from SI)
        self.sliders: dict[tuple[str, str], tuple[viser.GuiSliderHandle[Any], float]] = {}
        self.controller: dict[str, tuple[viser.GuiSliderHandle[Any], float]] = {}
        with gui.add_folder("Controller", order=7):
            for key, (label, lo, hi, step, factor) in CONTROLLER_SLIDERS.items():
                value = _clamp(float(snapshot.controller[key]) * factor, lo, hi)
                slider = gui.add_slider(label, min=lo, max=hi, step=step, initial_value=value)
                self.controller[key] = (slider, factor)
                self._on(slider, self._controller_setter(key, slider, factor))
            weights = list(snapshot.controller["weights"])
            for i, label in enumerate(WEIGHT_LABELS):
                value = _clamp(float(weights[i]), 0.0, 20.0)
                slider = gui.add_slider(label, min=0.0, max=20.0, step=0.1, initial_value=value)
                self.controller[f"w{i}"] = (slider, 1.0)
                self._on(slider, self._set_weights)
        self.structure: tuple[Any, ...] = ()
        self.rebuild_fixtures(snapshot)
        if self._locked_all:
            self._disable(self.pause_button, self.snap_button, *self._sliders(self.controller))
        if self._locked_all or "exercise" in locked:
            self._disable(self.exercise)
        if self._locked_all or "reset" in locked:
            self._disable(self.reset_button)

    @staticmethod
    def _disable(*widgets: Any) -> None:
        for widget in widgets:
            widget.disabled = True

    @staticmethod
    def _sliders(table: dict[Any, tuple[viser.GuiSliderHandle[Any], float]]) -> list[Any]:
        return [slider for slider, _ in table.values()]

    # ----- callbacks (thread pool) ---------------------------------------------------------

    def guarded(self, client: viser.ClientHandle | None, action: Callable[[], object]) -> None:
        """Run a command; on error keep it in `last_error` and notify the client (if any)."""
        try:
            action()
        except Exception as exc:  # The GUI boundary: show the error, keep the server up.
            self.last_error = f"{type(exc).__name__}: {exc}"
            log.info("GUI command failed: %s", self.last_error)
            if client is not None:
                client.add_notification("Rejected", str(exc), color="red", auto_close_seconds=6.0)

    def _on(self, handle: Any, action: Callable[[], object]) -> None:
        def callback(event: viser.GuiEvent[Any]) -> None:
            if event.client is not None:  # None: our own sync from a snapshot.
                self._touched[id(handle)] = time.monotonic()
                self.guarded(event.client, action)

        handle.on_update(callback)

    def _on_click(self, button: viser.GuiButtonHandle, action: Callable[[], object]) -> None:
        @button.on_click
        def _(event: viser.GuiEvent[viser.GuiButtonHandle]) -> None:
            self.guarded(event.client, action)

    def _controller_setter(
        self, key: str, slider: viser.GuiSliderHandle[Any], factor: float
    ) -> Callable[[], None]:
        return lambda: self._commands.set_controller(**{key: float(slider.value) / factor})

    def _set_weights(self) -> None:
        weights = [float(self.controller[f"w{i}"][0].value) for i in range(6)]
        self._commands.set_controller(weights=weights)

    # ----- render thread -------------------------------------------------------------------

    def rebuild_fixtures(self, snapshot: Snapshot) -> None:
        """(Re)create the per-fixture controls and the plot series for the snapshot's fixtures."""
        if self.fixtures_folder is not None:
            self.fixtures_folder.remove()
        self.checkboxes.clear()
        self.sliders.clear()
        gui = self._server.gui
        with gui.add_folder("Fixtures", order=6) as self.fixtures_folder:
            if not snapshot.fixtures:
                gui.add_markdown("no fixtures in this exercise")
            for f in snapshot.fixtures:
                box = gui.add_checkbox(f.name, f.enabled, hint=f"{f.type} fixture on {f.frame}")
                self.checkboxes[f.name] = box
                self._on(box, self._toggler(f.name, box))
                self._add_param_sliders(f)
        if self._locked_all:
            self._disable(*self.checkboxes.values(), *self._sliders(self.sliders))
        self.plot.rebuild(snapshot)
        self.structure = fixture_structure(snapshot)

    def _add_param_sliders(self, f: FixtureSnapshot) -> None:
        gui = self._server.gui
        if f.params.get("eps") is not None:
            unit, lo, hi, step, factor = eps_slider(f.type)
            value = _clamp(float(f.params["eps"]) * factor, lo, hi)
            slider = gui.add_slider(
                f"{f.name} eps ({unit})", min=lo, max=hi, step=step, initial_value=value
            )
            self.sliders[(f.name, "eps")] = (slider, factor)
            self._on(slider, self._param_setter(f.name, "eps", slider, factor))
        if f.params.get("n") is not None:
            value_n = int(_clamp(int(f.params["n"]), 3, 32))
            slider_n = gui.add_slider(f"{f.name} n", min=3, max=32, step=1, initial_value=value_n)
            self.sliders[(f.name, "n")] = (slider_n, 1.0)
            self._on(slider_n, self._param_setter(f.name, "n", slider_n, 1.0))

    def _toggler(self, name: str, box: viser.GuiCheckboxHandle) -> Callable[[], None]:
        return lambda: self._commands.toggle_fixture(name, bool(box.value))

    def _param_setter(
        self, name: str, key: str, slider: viser.GuiSliderHandle[Any], factor: float
    ) -> Callable[[], None]:
        if key == "n":
            return lambda: self._commands.set_fixture_param(name, key, int(slider.value))
        return lambda: self._commands.set_fixture_param(name, key, float(slider.value) / factor)

    def sync(self, snapshot: Snapshot) -> None:
        """Show the snapshot's values in widgets nobody touched in the last second."""
        if snapshot.exercise in self.exercise.options:
            self._set_quietly(self.exercise, snapshot.exercise)
        label = "Resume" if snapshot.paused else "Pause"
        if self.pause_button.label != label:
            self.pause_button.label = label
        for f in snapshot.fixtures:
            if f.name in self.checkboxes:
                self._set_quietly(self.checkboxes[f.name], f.enabled)
            for key in ("eps", "n"):
                if (f.name, key) in self.sliders and f.params.get(key) is not None:
                    self._sync_slider(*self.sliders[(f.name, key)], float(f.params[key]))
        for key in CONTROLLER_SLIDERS:
            self._sync_slider(*self.controller[key], float(snapshot.controller[key]))
        for i, w in enumerate(snapshot.controller["weights"]):
            self._sync_slider(*self.controller[f"w{i}"], float(w))
        text = readout_markdown(snapshot, last_error=self.last_error)
        if self.readout.content != text:
            self.readout.content = text
        self.plot.push()

    def _set_quietly(self, handle: Any, value: object) -> None:
        touched = self._touched.get(id(handle), 0.0)
        if handle.value != value and time.monotonic() - touched > _SYNC_QUIET:
            handle.value = value

    def _sync_slider(
        self, slider: viser.GuiSliderHandle[Any], factor: float, si_value: float
    ) -> None:
        shown = _clamp(si_value * factor, float(slider.min), float(slider.max))
        if isinstance(slider.value, int):
            shown = round(shown)
        if abs(float(slider.value) - shown) > 0.5 * float(slider.step):
            self._set_quietly(slider, shown)


def _clamp(value: float, lo: float, hi: float) -> float:
    return min(max(value, lo), hi)
