"""Debian's Chromium, headless with software WebGL: shared by the browser tests and the bench.

Playwright's own browser builds cannot be downloaded here, so it drives `/usr/bin/chromium`.
"""

from __future__ import annotations

import glob
import os
import socket

from playwright.sync_api import Browser, Playwright

CHROMIUM = "/usr/bin/chromium"

# Keep the browser off the network and from throttling a page it thinks is in the background.
BASE_ARGS = [
    "--no-sandbox",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
    "--disable-renderer-backgrounding",
    "--disable-background-timer-throttling",
]
# WebGL without a GPU. Mesa's llvmpipe through ANGLE's EGL backend (surfaceless, headless) is
# ~10x faster here than SwiftShader: with viser's scene redrawn at the server's rate, SwiftShader
# keeps the GPU process saturated and each input event or screenshot waits seconds for a frame.
LLVMPIPE_ARGS = ["--use-gl=angle", "--use-angle=gl-egl", "--ignore-gpu-blocklist"]
SWIFTSHADER_ARGS = [
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
]


def _has_llvmpipe() -> bool:
    # libgl1-mesa-dri (a Recommends of Debian's chromium) and libegl-mesa0.
    return bool(glob.glob("/usr/lib/*/dri/swrast_dri.so")) and bool(
        glob.glob("/usr/lib/*/libEGL_mesa.so.0")
    )


# SCANGUIDE_BROWSER_GL=swiftshader|llvmpipe forces one (to compare, or if one misrenders).
GL = os.environ.get("SCANGUIDE_BROWSER_GL") or ("llvmpipe" if _has_llvmpipe() else "swiftshader")
CHROMIUM_ARGS = BASE_ARGS + (LLVMPIPE_ARGS if GL == "llvmpipe" else SWIFTSHADER_ARGS)


def launch_chromium(playwright: Playwright) -> Browser:
    """Headless Chromium with the flags above."""
    return playwright.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
