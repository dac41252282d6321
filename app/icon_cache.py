"""Read viser's button icons from one open zip file instead of reopening it per icon.

viser (1.1) looks an icon up by opening its 1.9 MB zip of 4,285 Tabler icons and parsing the
whole directory again for every new icon name (``viser._icons.svg_from_icon``): 10-30 ms per
icon on a quiet machine, 0.1-0.3 s on a loaded one, for the ~10 icons of the app's first page.
:func:`use_one_icon_zip` points viser's GUI modules at a lookup that opens the zip once.
Anything unexpected falls back to viser's own function.
"""

from __future__ import annotations

import functools
import threading
import zipfile
from typing import Any

_lock = threading.Lock()
_installed = False


def use_one_icon_zip() -> None:
    """Make viser's icon lookups share one open zip (idempotent, thread-safe)."""
    global _installed
    with _lock:
        if _installed:
            return
        _installed = True
        from viser import _gui_api, _gui_handles, _icons

        original = _icons.svg_from_icon
        zf: dict[str, Any] = {}

        @functools.lru_cache(maxsize=256)
        def svg_from_icon(icon_name: str) -> str:
            try:
                with _lock:
                    if "zip" not in zf:
                        zf["zip"] = zipfile.ZipFile(_icons.ICONS_DIR / "tabler-icons.zip")
                    return zf["zip"].read(f"{icon_name}.svg").decode("utf-8")
            except Exception:  # a layout this does not know: viser's own lookup
                return original(icon_name)

        for mod in (_gui_api, _gui_handles):
            if getattr(mod, "svg_from_icon", None) is original:
                mod.svg_from_icon = svg_from_icon
