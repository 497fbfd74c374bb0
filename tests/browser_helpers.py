"""Helpers for the real-browser tests: Chromium with software WebGL, viser page probes, gizmo drags.

Coordinates: "world" is viser's (= MuJoCo's) world frame, z up, metres. Screen points are CSS
pixels of the page viewport (what `page.mouse` takes).

The viser client exposes its three.js state on `window.__viserMutable` for end-to-end tests
(scene, camera, canvas, `nodeRefFromName`); the scene root node `""` carries the rotation from
viser's world (z up) to three.js's (y up), so world points go through `root.localToWorld`.
"""

from __future__ import annotations

import contextlib
import io
import math
import socket
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from playwright.sync_api import ConsoleMessage, Frame, Page, sync_playwright
from playwright.sync_api import TimeoutError as PlaywrightTimeoutError

# Chromium, its flags and free ports are shared with the benchmark (server/bench.py).
from server.browser import CHROMIUM, CHROMIUM_ARGS, free_port, launch_chromium  # noqa: E402, F401

VIEWPORT = {"width": 1280, "height": 800}


@contextlib.contextmanager
def open_page(url: str, ready: Callable[[Page], Any]) -> Iterator[Page]:
    """A Chromium page (VIEWPORT, 30 s timeouts) at `url`, once `ready(page)` has returned."""
    with sync_playwright() as playwright:
        browser = launch_chromium(playwright)
        try:
            page = browser.new_page(viewport=VIEWPORT)
            page.set_default_timeout(30_000)
            page.goto(url)
            ready(page)
            yield page
        finally:
            browser.close()


#: Fraction of the gizmo scale at which an arrow is grabbed: on the arrow's cone (0.8..1.0), clear
#: of the rotation arcs, which touch each arrow at 0.65 and of the plane sliders (<0.36).
GRAB_FRACTION = 0.88


# ----- ports -------------------------------------------------------------------------------------


def port_is_free(port: int, host: str = "127.0.0.1") -> bool:
    """Whether a new server could listen on the port now.

    SO_REUSEADDR as every server sets it: connections left in TIME_WAIT don't count, a socket
    still listening does.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
            s.listen(1)
        except OSError:
            return False
        return True


# ----- geometry ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Camera:
    """A pinhole camera in world coordinates; ``fov`` is vertical, in radians (viser's)."""

    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray
    fov: float

    @classmethod
    def of(cls, position: Any, look_at: Any, up: Any, fov: float) -> Camera:
        return cls(
            np.asarray(position, dtype=float),
            np.asarray(look_at, dtype=float),
            np.asarray(up, dtype=float),
            float(fov),
        )


@dataclass(frozen=True)
class Viewport:
    """Where the canvas is on the page, CSS pixels."""

    left: float
    top: float
    width: float
    height: float


def project(camera: Camera, point: Any, viewport: Viewport) -> np.ndarray:
    """Screen pixel ``(x, y)`` of a world point, as three.js's PerspectiveCamera maps it."""
    forward = camera.look_at - camera.position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, camera.up)
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    d = np.asarray(point, dtype=float) - camera.position
    depth = d @ forward
    if depth <= 0:
        raise ValueError(f"point {point} is behind the camera")
    t = math.tan(camera.fov / 2.0)
    ndc_x = (d @ right) / (depth * t * viewport.width / viewport.height)
    ndc_y = (d @ up) / (depth * t)
    return np.array(
        [
            viewport.left + (ndc_x + 1.0) / 2.0 * viewport.width,
            viewport.top + (1.0 - ndc_y) / 2.0 * viewport.height,
        ]
    )


def quat_to_matrix(wxyz: Sequence[float]) -> np.ndarray:
    w, x, y, z = np.asarray(wxyz, dtype=float) / np.linalg.norm(wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


# ----- the viser page ----------------------------------------------------------------------------

_CAMERA_JS = """() => {
  const m = window.__viserMutable;
  const root = m.nodeRefFromName[''];
  const cam = m.camera;
  const V = cam.position.constructor;
  const toWorld = (v) => root.worldToLocal(v).toArray();
  const eye = cam.getWorldPosition(new V());
  const ahead = cam.getWorldDirection(new V()).add(eye);
  const up = new V(0, 1, 0).applyQuaternion(cam.quaternion).add(eye);
  const eyeW = toWorld(eye.clone());
  const sub = (a, b) => a.map((x, i) => x - b[i]);
  const rect = m.canvas.getBoundingClientRect();
  return {
    position: eyeW,
    forward: sub(toWorld(ahead), eyeW),
    up: sub(toWorld(up), eyeW),
    fov: cam.fov * Math.PI / 180,
    aspect: cam.aspect,
    rect: [rect.left, rect.top, rect.width, rect.height],
  };
}"""


class ViserPage:
    """A Playwright page on a viser server, with probes into the client's scene."""

    def __init__(self, page: Page) -> None:
        self.page = page
        self.console: list[str] = []
        page.on("console", self._on_console)

    def _on_console(self, message: ConsoleMessage) -> None:
        self.console.append(message.text)

    def open(self, url: str, *, required_nodes: Sequence[str], timeout: float = 30.0) -> None:
        """Load the page and wait until the websocket is up and the nodes are in the scene."""
        self.page.goto(url, wait_until="domcontentloaded", timeout=timeout * 1e3)
        self.wait_connected(required_nodes=required_nodes, timeout=timeout)

    def wait_connected(self, *, required_nodes: Sequence[str], timeout: float = 30.0) -> None:
        # The worker logs "Connected! ws://..." when its websocket opens; the scene nodes only
        # exist once the server's scene has been replayed over it, so both together mean "live".
        deadline = time.monotonic() + timeout
        while not any(line.startswith("Connected!") for line in self.console):
            if time.monotonic() > deadline:
                raise AssertionError(f"viser never connected; console: {self.console[-20:]}")
            self.page.wait_for_timeout(50)
        remaining = max(deadline - time.monotonic(), 0.1)
        self.page.wait_for_function(
            """(names) => {
              const m = window.__viserMutable;
              return !!(m && m.scene && m.camera && m.canvas && m.nodeRefFromName['']
                && names.every((n) => m.nodeRefFromName[n] !== undefined));
            }""",
            arg=list(required_nodes),
            timeout=remaining * 1e3,
        )

    def wait_lit(self, timeout: float = 30.0) -> None:
        """Wait for the scene's environment map: until it's decoded the view renders washed out."""
        try:
            self.page.wait_for_function(
                "() => !!window.__viserMutable.scene.environment", timeout=timeout * 1e3
            )
        except PlaywrightTimeoutError:
            raise AssertionError(f"no environment map in the scene after {timeout} s") from None

    def node_names(self) -> list[str]:
        return list(self.page.evaluate("() => Object.keys(window.__viserMutable.nodeRefFromName)"))

    def node_world_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """World position [m] and rotation matrix of a scene node, as the browser has it."""
        result = self.page.evaluate(
            """(name) => {
              const m = window.__viserMutable;
              const root = m.nodeRefFromName[''];
              const node = m.nodeRefFromName[name];
              node.updateWorldMatrix(true, false);
              const rel = root.matrixWorld.clone().invert().multiply(node.matrixWorld);
              return rel.elements;
            }""",
            name,
        )
        matrix = np.asarray(result, dtype=float).reshape(4, 4).T  # three.js is column-major.
        return matrix[:3, 3].copy(), matrix[:3, :3].copy()

    def mesh_world_position(self, name: str) -> np.ndarray | None:
        """World position [m] of the first mesh (instance 0 if instanced) under a scene node."""
        return mesh_world_position_in(self.page, name)

    def node_props(self, name: str) -> dict[str, Any]:
        """The props of a scene node's creation message (e.g. a transform control's scale)."""
        return dict(
            self.page.evaluate(
                "(name) => window.__viserSceneTree.getState()[name].message.props", name
            )
        )

    def camera(self) -> tuple[Camera, Viewport, float]:
        """The browser's camera (world), the canvas placement, and the camera's aspect ratio."""
        c = self.page.evaluate(_CAMERA_JS)
        position = np.asarray(c["position"], dtype=float)
        camera = Camera.of(position, position + np.asarray(c["forward"]), c["up"], c["fov"])
        return camera, Viewport(*c["rect"]), float(c["aspect"])

    def project_in_page(self, point: Sequence[float]) -> np.ndarray:
        """Screen pixel of a world point by the browser's own camera (three.js `project`)."""
        xy = self.page.evaluate(
            """([x, y, z]) => {
              const m = window.__viserMutable;
              const root = m.nodeRefFromName[''];
              const v = root.localToWorld(new m.camera.position.constructor(x, y, z));
              v.project(m.camera);
              const r = m.canvas.getBoundingClientRect();
              return [r.left + (v.x + 1) / 2 * r.width, r.top + (1 - v.y) / 2 * r.height];
            }""",
            [float(v) for v in point],
        )
        return np.asarray(xy, dtype=float)

    def render_count(self) -> int:
        """How many frames three.js has rendered (its `renderer.info.render.frame`)."""
        return int(self.page.evaluate("() => window.__viserTestpoints.rendererInfo.render.frame"))

    def drag(
        self,
        path: Sequence[np.ndarray],
        *,
        step_ms: int = 25,
        while_held: Callable[[], None] | None = None,
    ) -> None:
        """Press the left button at ``path[0]``, move through the rest, release at the end
        (after ``while_held()`` returns, with the mouse still and its button down)."""
        mouse = self.page.mouse
        x0, y0 = path[0]
        mouse.move(float(x0), float(y0))
        self.page.wait_for_timeout(step_ms)  # Hover first: R3F raycasts on pointer move.
        mouse.down()
        for x, y in path[1:]:
            self.page.wait_for_timeout(step_ms)
            mouse.move(float(x), float(y))
        self.page.wait_for_timeout(step_ms)
        if while_held is not None:
            while_held()
        mouse.up()


@dataclass(frozen=True)
class GizmoAxis:
    """One translation arrow of the transform gizmo: its index and world direction."""

    index: int
    direction: np.ndarray


def arrow_towards(
    rotation: np.ndarray, world_direction: Sequence[float]
) -> tuple[GizmoAxis, float]:
    """The gizmo arrow most aligned with a world direction, and the sign to move along it."""
    d = np.asarray(world_direction, dtype=float)
    d /= np.linalg.norm(d)
    dots = rotation.T @ d
    i = int(np.argmax(np.abs(dots)))
    return GizmoAxis(i, rotation[:, i].copy()), float(np.sign(dots[i]))


def arrow_drag_path(
    camera: Camera,
    viewport: Viewport,
    origin: np.ndarray,
    axis: GizmoAxis,
    distance: float,
    *,
    scale: float,
    steps: int = 24,
) -> list[np.ndarray]:
    """Screen path that grabs an arrow near its tip and drags it ``distance`` [m] along its axis.

    The points are projected from world points on the arrow's line, so each pointer ray meets the
    drag line where intended whatever the perspective (drei's AxisArrow takes the ray's closest
    approach to the line through the grabbed point).
    """
    grab = origin + axis.direction * scale * GRAB_FRACTION
    return [
        project(camera, grab + axis.direction * distance * k / steps, viewport)
        for k in range(steps + 1)
    ]


# ----- screenshots -------------------------------------------------------------------------------


def image_stats(png: bytes, box: tuple[int, int, int, int] | None = None) -> dict[str, float]:
    """Pixel statistics of a PNG (optionally a ``(left, top, right, bottom)`` crop).

    ``foreground``: fraction of pixels more than 24 (of 255, any channel) from the most common
    colour (the background); ``std``: the grey level's standard deviation.
    """
    from PIL import Image  # Pillow comes with viser (imageio).

    image = Image.open(io.BytesIO(png)).convert("RGB")
    if box is not None:
        image = image.crop(box)
    pixels = np.asarray(image, dtype=np.int16).reshape(-1, 3)
    colors, counts = np.unique(pixels, axis=0, return_counts=True)
    background = colors[int(np.argmax(counts))]
    far = np.max(np.abs(pixels - background), axis=1) > 24
    return {
        "foreground": float(np.mean(far)),
        "std": float(np.std(pixels.mean(axis=1))),
        "colors": float(len(colors)),
    }


# ----- helpers shared by the training end-to-end tests ---------------------------------------


def node_message_type(view: ViserPage, name: str) -> str:
    """The type of a scene node's creation message, e.g. ``"FrameMessage"`` or
    ``"TransformControlsMessage"`` (a draggable gizmo)."""
    return str(
        view.page.evaluate("(name) => window.__viserSceneTree.getState()[name].message.type", name)
    )


def drag_gizmo_arrow(
    view: ViserPage,
    world_direction: Sequence[float],
    distance: float,
    *,
    camera: Camera,
    node: str = "/handle",
    steps: int = 8,
    while_held: Callable[[], None] | None = None,
) -> list[np.ndarray]:
    """Drag the arrow of the transform gizmo ``node`` closest to a world direction by
    ``distance`` [m], with the real mouse; returns the screen path.

    ``steps`` mouse moves after the press (each waits for the renderer: few, where software
    WebGL draws a few frames a second). ``camera`` is the camera the view was set up with
    (viser's initial camera): the path is
    projected with it, after checking that the browser's camera is still there (no orbit crept
    in) and that our projection and three.js's agree on the grab point.

    Raises:
        AssertionError: The camera moved, no arrow is along the direction, or the projections
            disagree.
    """
    shown, viewport, aspect = view.camera()
    if not np.allclose(shown.position, camera.position, atol=1e-6):
        raise AssertionError(f"the view's camera moved: {shown.position} != {camera.position}")
    if abs(aspect - viewport.width / viewport.height) > 1e-6:
        raise AssertionError(f"camera aspect {aspect} != canvas {viewport}")
    position, rotation = view.node_world_pose(node)
    scale = float(view.node_props(node)["scale"])
    axis, sign = arrow_towards(rotation, world_direction)
    d = np.asarray(world_direction, dtype=float)
    if abs(axis.direction @ d) < 0.99 * np.linalg.norm(d):
        raise AssertionError(f"no gizmo arrow along {world_direction}: {rotation}")
    path = arrow_drag_path(
        camera, viewport, position, axis, sign * distance, scale=scale, steps=steps
    )
    grab = position + axis.direction * scale * GRAB_FRACTION
    in_page = view.project_in_page(grab.tolist())
    if not np.allclose(path[0], in_page, atol=0.5):
        raise AssertionError(f"projections disagree: {path[0]} != {in_page}")
    view.drag(path, while_held=while_held)
    return path


def mesh_world_position_in(target: Page | Frame, name: str) -> np.ndarray | None:
    """World position [m] of the first mesh (instance 0 if instanced) under a scene node, in
    any viser page or frame (e.g. a view in an iframe); None while it is not there."""
    result = target.evaluate(
        """(name) => {
          const m = window.__viserMutable;
          const root = m && m.nodeRefFromName[''];
          const node = m && m.nodeRefFromName[name];
          if (!root || !node) return null;
          let found = null;
          node.traverse((o) => {
            if (found !== null || !(o.isMesh || o.isInstancedMesh)) return;
            const M = o.matrixWorld.clone();
            if (o.isInstancedMesh) { o.getMatrixAt(0, M); M.premultiply(o.matrixWorld); }
            M.premultiply(root.matrixWorld.clone().invert());
            found = [M.elements[12], M.elements[13], M.elements[14]];
          });
          return found;
        }""",
        name,
    )
    return None if result is None else np.asarray(result, dtype=float)


# Every loaded image of the page, with the grey-level spread of its pixels (read in the page:
# viser's blob: URLs are revoked as soon as the next frame replaces them).
PAGE_IMAGES_JS = """() => Array.from(document.querySelectorAll('img'))
    .filter((img) => img.complete && img.naturalWidth > 0)
    .map((img) => {
        const canvas = document.createElement('canvas');
        canvas.width = img.naturalWidth; canvas.height = img.naturalHeight;
        const context = canvas.getContext('2d');
        context.drawImage(img, 0, 0);
        const data = context.getImageData(0, 0, canvas.width, canvas.height).data;
        let sum = 0, sum2 = 0, n = data.length / 4;
        for (let i = 0; i < data.length; i += 4) { sum += data[i]; sum2 += data[i] * data[i]; }
        const mean = sum / n;
        return { src: img.src, std: Math.sqrt(Math.max(sum2 / n - mean * mean, 0)) };
    })"""
