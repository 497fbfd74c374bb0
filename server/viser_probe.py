"""The probe's live outputs in viser: the B-mode image, the contact force and the STRATUS sweep.

Scene (world frame, metres), nodes under ``/probe_overlay``:

- ``/probe_overlay/bmode``: the B-mode image as a textured plane, 40 mm wide along probe x and
  60 mm deep along probe z, its top edge on the footprint (the ``probe_tip`` site), posed from
  the frame's own tip pose so that image and plane always match; hidden without contact.
- ``/probe_overlay/force``: the contact force, an arrow along probe −z (the force the skin
  pushes the probe back with) ending at the tip, 4 mm per N, green 2–15 N (and below),
  amber 15–20 N, red above 20 N; hidden below 0.05 N.

Image-plane orientation. viser draws an image as a three.js plane in its node's x–y plane,
centred on the node, turned by π about x (``ViserImage`` in viser's ``ThreeAssets.tsx``): image
columns run along node +x (column 0 at −x) and rows along node +y (row 0 at −y), the OpenCV
camera convention. We want columns along probe +x and rows along probe +z, so node x = probe x,
node y = probe z and node z = x × y = −probe y: ``R_probe_plane = Rx(+90°)``,
``q = (cos 45°, sin 45°, 0, 0)``. The node sits at ``p_tip + R_world_probe · (0, 0, 30 mm)``.
(Checked in a headless Chromium screenshot with a test pattern: row 0 at the footprint,
column 0 towards probe −x.)

Panel: folder "Probe" (force readout; the image labelled "B-mode" and a caption, which reads
"no contact — no image" over a dark placeholder without contact) and folder "STRATUS" (shown
only when the exercise has a STRATUS sweep), refreshed at 10 Hz by the render thread.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

import mujoco
import numpy as np
import viser
from PIL import Image, ImageDraw

from app.force import ForceParams
from app.rotations import quat_to_mat
from app.runtime import Snapshot
from app.ultrasound import IMAGE_DEPTH, IMAGE_WIDTH, MIN_CONTACT_FORCE

from .imaging import Frame, ImagingService

Rgb = tuple[int, int, int]

#: Scene nodes.
OVERLAY_NODE = "/probe_overlay"
BMODE_NODE = f"{OVERLAY_NODE}/bmode"
FORCE_NODE = f"{OVERLAY_NODE}/force"

#: Rotation probe -> image-plane node: Rx(+90°) (see the module docstring).
Q_PROBE_PLANE = (math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0)

FORCE_SCALE = 0.004  # [m/N] of arrow length
FORCE_MIN = MIN_CONTACT_FORCE  # [N]: below this, no arrow (and no image)
FORCE_WARNING = ForceParams().warn  # [N]: the arrow turns red above the force law's warning
FORCE_COLORS: dict[str, Rgb] = {
    "ok": (46, 160, 67),
    "high": (245, 166, 35),
    "warning": (220, 38, 38),
}

IMAGE_PERIOD = 1.0 / 15.0  # [s]: at most 15 image updates per second
NO_IMAGE = "no contact — no image"
STRATUS_CAPTION = (
    "coherence = exp(−σ_φ²/2), φ = 4π·δ/λ: the phase spread of the echoes over the sweep "
    "(δ the axial error, λ the wavelength); 1 is a perfectly coherent sweep."
)

_ARROW_EPS = 2e-4  # [m]: arrow end points closer than this to the shown ones are not re-sent


def force_color(force: float) -> Rgb:
    """Arrow colour of a contact force [N]: green up to 15 N, amber to 20 N, red above."""
    if force > FORCE_WARNING:
        return FORCE_COLORS["warning"]
    if force > 15.0:
        return FORCE_COLORS["high"]
    return FORCE_COLORS["ok"]


quat_matrix = quat_to_mat  # the name the views and their tests use


def plane_pose(tip_position: Any, tip_wxyz: Any) -> tuple[np.ndarray, np.ndarray]:
    """World pose ``(position [m], wxyz)`` of the image-plane node for a probe-tip pose."""
    p = np.asarray(tip_position, dtype=float)
    position = p + quat_matrix(tip_wxyz) @ np.array([0.0, 0.0, IMAGE_DEPTH / 2])
    wxyz = np.zeros(4)
    mujoco.mju_mulQuat(wxyz, np.asarray(tip_wxyz, dtype=float), np.asarray(Q_PROBE_PLANE))
    return position, wxyz


def force_arrow(tip_position: Any, tip_wxyz: Any, force: float) -> np.ndarray:
    """Arrow end points ``(1, 2, 3)`` [m]: from inside the skin to the tip, along probe −z."""
    p = np.asarray(tip_position, dtype=float)
    z = quat_matrix(tip_wxyz)[:, 2]
    return np.array([[p + FORCE_SCALE * force * z, p]], dtype=np.float32)


def force_markdown(snapshot: Snapshot) -> str:
    """Contact force [N], the force target [N] if any, and a warning above 20 N."""
    text = f"contact force: **{snapshot.contact_force:.2f} N**"
    if snapshot.force_target is not None:
        text += f" · target {snapshot.force_target:.1f} N"
    if snapshot.force_warning:  # the runtime decides, with the exercise's own threshold
        text += f"\n\n**WARNING: contact force above {FORCE_WARNING:.0f} N**"
    return text


def stratus_markdown(stratus: Mapping[str, Any]) -> str:
    """STRATUS readout: errors now [µm], σ axial [µm], rotation [°], coherence, wavelength."""
    now = stratus["now"]
    return "\n\n".join(
        (
            f"axial error: {now['axial_m'] * 1e6:.1f} µm"
            f" · elevational: {now['elevational_m'] * 1e6:.1f} µm",
            f"σ axial: {stratus['axial_m']['std'] * 1e6:.1f} µm"
            f" · rotation: {math.degrees(now['rotation_rad']):.3f}°"
            f" (max {math.degrees(stratus['rotation_rad']['max']):.3f}°)",
            f"coherence: **{stratus['coherence']:.3f}**"
            f" · λ = {stratus['wavelength_m'] * 1e6:.0f} µm · {stratus['poses']} poses",
        )
    )


def display_shape(shape: tuple[int, int]) -> tuple[int, int]:
    """(rows, cols) of the panel image: the frame's rows, columns at the true 40 : 60 aspect."""
    rows = shape[0]
    return rows, max(1, round(rows * IMAGE_WIDTH / IMAGE_DEPTH))


def placeholder(shape: tuple[int, int]) -> np.ndarray:
    """Dark gray uint8 image (rows, cols) that says there is no image."""
    image = Image.new("L", (shape[1], shape[0]), 24)
    ImageDraw.Draw(image).text((shape[1] // 2, shape[0] // 2), "no contact", fill=140, anchor="mm")
    return np.asarray(image)


class ProbeView:
    """Image plane, force arrow and their panel readouts (only the render thread calls it).

    Args:
        server: The viser server.
        imaging: Source of B-mode frames (None: the image stays a placeholder).
        snapshot: The state to build from.
        order: Panel position of the "Probe" folder ("STRATUS" follows it).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        *,
        imaging: ImagingService | None,
        snapshot: Snapshot,
        order: float,
    ) -> None:
        self.imaging = imaging
        shape = imaging.imager.shape if imaging is not None else (256, 256)
        self._display = display_shape(shape)
        self._placeholder = placeholder(self._display)
        self._frame_seq = -1
        self._image_time = -math.inf
        #: The newest frame shown (None before the first).
        self.shown: Frame | None = None

        scene, gui = server.scene, server.gui
        scene.add_frame(OVERLAY_NODE, show_axes=False)
        self.plane = scene.add_image(
            BMODE_NODE,
            np.zeros(shape, dtype=np.uint8),
            IMAGE_WIDTH,
            IMAGE_DEPTH,
            format="jpeg",
            cast_shadow=False,
            receive_shadow=False,
            visible=False,
        )
        self.arrow = scene.add_arrows(
            FORCE_NODE,
            force_arrow(snapshot.tip_position, snapshot.tip_wxyz, 1.0),
            FORCE_COLORS["ok"],
            shaft_radius=0.0012,
            head_radius=0.003,
            head_length=0.003,
            visible=False,
        )
        self._arrow_color = FORCE_COLORS["ok"]

        with gui.add_folder("Probe", order=order) as self.folder:
            self.force_readout = gui.add_markdown(force_markdown(snapshot))
            self.image = gui.add_image(self._placeholder, label="B-mode", format="jpeg")
            self.caption = gui.add_markdown(NO_IMAGE)
        with gui.add_folder("STRATUS", order=order + 0.1) as self.stratus_folder:
            self.stratus_readout = gui.add_markdown(
                stratus_markdown(snapshot.stratus) if snapshot.stratus is not None else ""
            )
            gui.add_markdown(STRATUS_CAPTION)
        self.stratus_folder.visible = snapshot.stratus is not None

    def update(self, snapshot: Snapshot, *, slow: bool) -> None:
        """Arrow from the snapshot; image at ≤ 15 Hz from the newest frame; readouts if slow."""
        self._show_force(snapshot)
        now = time.perf_counter()
        if self.imaging is not None and now - self._image_time >= IMAGE_PERIOD:
            frame = self.imaging.latest
            if frame is not None and frame.seq != self._frame_seq:
                self._image_time = now
                self.show_frame(frame)
        if slow:
            self._sync_readouts(snapshot)

    @property
    def live(self) -> bool:
        """Whether the panel shows a live frame (False: the placeholder)."""
        return self.shown is not None and self.shown.pixels is not None

    def show_frame(self, frame: Frame) -> None:
        """Put one B-mode frame in the panel and on the plane (at the frame's own tip pose)."""
        was_live = self.live
        self._frame_seq = frame.seq
        if frame.pixels is None:
            if was_live:
                self.plane.visible = False
                self.image.image = self._placeholder
                self.caption.content = NO_IMAGE
            self.shown = frame
            return
        position, wxyz = plane_pose(frame.tip_position, frame.tip_wxyz)
        self.plane.position = position
        self.plane.wxyz = wxyz
        self.plane.image = frame.pixels
        rows, cols = self._display
        shown = Image.fromarray(frame.pixels).resize((cols, rows), Image.Resampling.BILINEAR)
        self.image.image = np.asarray(shown)
        if not was_live:
            self.plane.visible = True
            self.caption.content = (
                f"{IMAGE_WIDTH * 1e3:.0f} mm wide × {IMAGE_DEPTH * 1e3:.0f} mm deep,"
                " footprint at the top"
            )
        # Last: a reader that sees this frame also sees the plane and image it produced.
        self.shown = frame

    def _show_force(self, snapshot: Snapshot) -> None:
        force = snapshot.contact_force
        if force < FORCE_MIN:
            if self.arrow.visible:
                self.arrow.visible = False
            return
        points = force_arrow(snapshot.tip_position, snapshot.tip_wxyz, force)
        if np.max(np.abs(points - self.arrow.points)) > _ARROW_EPS:
            self.arrow.points = points
        color = force_color(force)
        if color != self._arrow_color:
            self._arrow_color = color
            self.arrow.colors = np.array(color, dtype=np.uint8)
        if not self.arrow.visible:
            self.arrow.visible = True

    def _sync_readouts(self, snapshot: Snapshot) -> None:
        text = force_markdown(snapshot)
        if self.force_readout.content != text:
            self.force_readout.content = text
        stratus = snapshot.stratus
        if (stratus is not None) != self.stratus_folder.visible:
            self.stratus_folder.visible = stratus is not None
        if stratus is not None:
            text = stratus_markdown(stratus)
            if self.stratus_readout.content != text:
                self.stratus_readout.content = text
