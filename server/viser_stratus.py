"""The STRATUS panel's "Reconstruct sweep": the live sweep's synthetic aperture, in the browser.

Widgets (in the "STRATUS" folder, under its readout): the button, a progress bar (shown while a
reconstruction is queued or runs), a readout (the stage, then the numbers or the error), the
single-pose image and, directly under it, the synthetic-aperture image (same mm axes and dB
scale), and what a good value is (`GOOD_VALUES`).

Threads: the button's callback (viser's pool) only submits (`LiveReconstructions.submit`: the
simulation thread hands over a view of the trace, the worker process reconstructs); a second
click while one runs is refused there and ignored here. The render thread calls `update` at
10 Hz: it alone writes the widgets (progress, images, numbers, the button's state).
"""

from __future__ import annotations

import io
import logging
import threading
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
import viser
from PIL import Image

from app.errors import ScanguideError

from .stratus_live import LiveReconstructions, ReconstructionBusyError

if TYPE_CHECKING:
    from app.stratus_sa.jobs import JobStatus

log = logging.getLogger(__name__)

BUTTON = "Reconstruct sweep"
TRACKING_ERROR_LABEL = "unknown error (µm)"
MAX_PANEL_TRACKING_ERROR_UM = 200.0
#: What the numbers mean and what a good value is. Measured with this button on `stratus_line`
#: (guided, the whole sweep: 67 poses): 0.63 → 0.22 mm; peak ratio 0.57 at 20 µm.
GOOD_VALUES = (
    "**Reconstruct sweep** simulates the channel data (pymust) at the poses recorded so far,"
    " every pitch (0.3 mm) of travel within one aperture (9.6 mm) of the wire, and sums them"
    " where the tracked pose places them.\n\n"
    "- **width gain** = single-pose / synthetic lateral −6 dB width of the wire: higher is"
    " better. A full sweep over the aperture gives ≈ 2.5–3× (0.63 → 0.22 mm, 2.9×, on"
    " stratus_line guided); a sweep that has not yet crossed the wire gives less, or fails.\n"
    "- **peak ratio** = the synthetic peak with the unknown tracking error / without it:"
    " 1 = no unknown error; below 0.5 the unknown error destroys the coherence (20 µm at"
    " 7.6 MHz, λ = 0.2 mm, already gives 0.57). A known deviation from the line costs"
    " nothing: the tracked pose has it.\n"
    "- **side lobes**: the highest level outside the main lobe, in dB below the peak: more"
    " negative is better."
)


def result_markdown(result: Mapping[str, Any]) -> str:
    """The numbers of a finished reconstruction: widths [mm] and their gain, peak ratio,
    side-lobe levels [dB], poses."""
    single, synthetic = result["single"], result["synthetic"]
    w1, w2 = float(single["fwhm_lateral_mm"]), float(synthetic["fwhm_lateral_mm"])
    gain = w1 / w2 if w2 > 0 else float("nan")
    return "\n\n".join(
        (
            f"lateral −6 dB width: single **{w1:.2f} mm** → synthetic **{w2:.2f} mm**"
            f" · width gain **{gain:.1f}×**",
            f"peak ratio: **{float(synthetic['peak_ratio']):.2f}**"
            f" (tracking error {float(result.get('tracking_error_um', 0.0)):g} µm)"
            f" · side lobes {float(synthetic['sidelobe_db']):.1f} dB"
            f" (single {float(single['sidelobe_db']):.1f} dB)",
            f"{int(result['poses'])} poses · axial width {float(single['fwhm_axial_mm']):.2f}"
            f" → {float(synthetic['fwhm_axial_mm']):.2f} mm",
        )
    )


def _pixels(png: bytes) -> np.ndarray:
    with Image.open(io.BytesIO(png)) as image:
        return np.asarray(image.convert("RGB"))


class StratusReconstructionPanel:
    """The button, progress, images and numbers (see the module docstring).

    Args:
        server: The viser server.
        folder: The "STRATUS" folder to add to (its visibility follows the exercise).
        live: The live reconstructions (shared with the HTTP API).
        enabled: Whether this view may start one (False: a watcher's view).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        *,
        folder: Any,
        live: LiveReconstructions,
        enabled: bool = True,
    ) -> None:
        self.live = live
        self.enabled = enabled
        self._lock = threading.Lock()
        self._click_error: str | None = None
        self._shown: tuple[Any, ...] | None = None  # what the widgets show now
        gui = server.gui
        blank = np.zeros((8, 10, 3), dtype=np.uint8)
        with folder:
            self.tracking_error = gui.add_number(
                TRACKING_ERROR_LABEL,
                initial_value=0.0,
                min=0.0,
                max=MAX_PANEL_TRACKING_ERROR_UM,
                step=5.0,
                disabled=not enabled,
                hint="iid unknown pose error per pose and axis: what the beamformer does not know",
            )
            self.button = gui.add_button(BUTTON, icon=viser.Icon.WAVE_SINE, disabled=not enabled)
            self.progress = gui.add_progress_bar(0.0, visible=False, animated=True)
            self.readout = gui.add_markdown("", visible=False)
            self.single = gui.add_image(blank, label="single pose", format="png", visible=False)
            self.synthetic = gui.add_image(
                blank, label="synthetic aperture", format="png", visible=False
            )
            self.help = gui.add_markdown(GOOD_VALUES)
        self.button.on_click(self._on_click)

    def _on_click(self, _: Any) -> None:
        """viser's pool: submit, or ignore a click while one runs (the button is being
        disabled by the render thread)."""
        if not self.enabled:
            return
        sigma = min(max(float(self.tracking_error.value), 0.0), MAX_PANEL_TRACKING_ERROR_UM)
        try:
            job = self.live.submit(tracking_error_um=sigma)
        except ReconstructionBusyError as exc:
            log.info("reconstruct sweep: ignored, %s", exc)
            return
        except (ScanguideError, RuntimeError) as exc:  # no [stratus], a stalled loop
            with self._lock:
                self._click_error = str(exc)
            return
        with self._lock:
            self._click_error = None
        log.info("reconstruct sweep: job %d submitted", job)

    def update(self) -> None:
        """Show the newest live reconstruction (render thread, at 10 Hz)."""
        with self._lock:
            click_error = self._click_error
        latest = self.live.latest()
        if click_error is not None:
            key: tuple[Any, ...] = ("click-error", click_error)
        elif latest is None:
            key = ("none",)
        else:
            job, status = latest
            key = (job, status.state, round(status.progress, 2), status.stage)
        if key == self._shown:
            return
        self._shown = key
        if click_error is not None:
            self._show_error(click_error, busy=False)
        elif latest is not None:
            self._show(*latest)

    def _show_error(self, message: str, *, busy: bool) -> None:
        self.progress.visible = False
        self.single.visible = self.synthetic.visible = False
        self.readout.content = f"**Reconstruction failed:** {message}"
        self.readout.visible = True
        self.button.disabled = busy or not self.enabled

    def _show(self, job: int, status: JobStatus) -> None:
        busy = status.state in ("queued", "running")
        if busy:
            percent = 100.0 * min(max(status.progress, 0.0), 1.0)
            self.progress.value = percent  # type: ignore[misc]  # (viser's setter)
            self.progress.visible = True
            self.readout.content = (
                f"reconstruction {job}: {status.stage} · {100 * status.progress:.0f} %"
            )
            self.readout.visible = True
            self.single.visible = self.synthetic.visible = False
            self.button.disabled = True
            return
        self.button.disabled = not self.enabled
        if status.state == "failed" or status.result is None:
            self._show_error(status.error or "unknown error", busy=False)
            return
        self.progress.value = 100.0  # type: ignore[misc]
        self.progress.visible = False
        self.single.image = _pixels(status.images["single"])
        self.synthetic.image = _pixels(status.images["synthetic"])
        self.single.visible = self.synthetic.visible = True
        self.readout.content = result_markdown(status.result)
        self.readout.visible = True
