"""Headless Chromium settings shared by the browser tests and the screenshot script.

Debian's ``/usr/bin/chromium`` is driven through the ``playwright`` Python package (never a
downloaded browser); SwiftShader gives WebGL without a GPU.
"""

from __future__ import annotations

import os
from typing import Any

#: The browser binary (Debian package ``chromium``); override with ``$IMU_PANORAMA_CHROMIUM``.
CHROMIUM_PATH = os.environ.get("IMU_PANORAMA_CHROMIUM", "/usr/bin/chromium")

CHROMIUM_ARGS: tuple[str, ...] = (
    "--headless=new", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
)


def chromium_available() -> bool:
    return os.path.exists(CHROMIUM_PATH)


def launch(playwright: Any) -> Any:
    """A headless Chromium browser from a ``sync_playwright()`` context."""
    return playwright.chromium.launch(executable_path=CHROMIUM_PATH, args=list(CHROMIUM_ARGS),
                                      headless=True)
