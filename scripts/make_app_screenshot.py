"""Write ``docs/img/app.png``: a screenshot of the app on the synthetic rig.

Starts the app in this process on a free port (synthetic rig, the page's defaults), runs a
short optimisation, shows the camera-aided estimate ("smoother + camera"; the smoother without
core.vision), stitches every frame with it (the
"Panorama" tab and the panorama sphere around the rig in the 3D view), moves the timeline to a
camera frame (its outline on the panorama), then photographs the page at 1600x1000 with
headless Chromium (Debian's ``/usr/bin/chromium`` through Playwright; never a downloaded
browser). Usage::

    PYTHONPATH=. python scripts/make_app_screenshot.py [--out docs/img/app.png]
"""

from __future__ import annotations

import argparse
import socket
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(cond, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise SystemExit(f"make_app_screenshot: timed out waiting for {what}")
        time.sleep(0.1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "img" / "app.png"))
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--height", type=int, default=1000)
    args = ap.parse_args(argv)

    import cv2
    import numpy as np
    from playwright.sync_api import sync_playwright

    from app.browser import CHROMIUM_PATH, chromium_available, launch
    from app.server import create_app

    if not chromium_available():
        raise SystemExit(f"make_app_screenshot: chromium not found at {CHROMIUM_PATH}")
    app = create_app(port=_free_port(), background=False)
    st = app.state
    try:
        _wait(lambda: st.optimizer.compile_seconds is not None, 180, "the JIT warm-up")
        st.run_optimizer(150, 0.02)
        _wait(lambda: st.snapshot.status not in ("running", "compiling"), 180, "the optimiser")
        _wait(lambda: st.stitcher is not None, 300, "the synthetic camera")
        _wait(lambda: "smoother" in st.all_estimates(), 120, "the background smoother")
        best = "smoother + camera" if "smoother + camera" in st.estimate_options() else "smoother"
        st.select_estimate(best)
        _wait(lambda: best in st.all_estimates(), 300, f"the {best} estimate")
        st.stitch_all()
        st.set_time(0.62 * st.duration)
        st.stitcher.wait_idle(120)
        with sync_playwright() as p:
            browser = launch(p)
            page = browser.new_page(viewport={"width": args.width, "height": args.height})
            page.goto(app.url)
            page.get_by_label("Learning rate", exact=True).wait_for(timeout=60_000)
            time.sleep(3.0)  # WebGL frames, plots
            # hide the notifications (the software-rendering warning) for the figure
            page.evaluate("""() => document.querySelectorAll('[class*="Notification-root"]')
                .forEach(e => e.style.display = 'none')""")
            # the sphere's texture is sent at most once a second: let the last one arrive
            _wait(lambda: app._sphere_key and app._sphere_key[1] == st.stitcher.progress.version,
                  30, "the panorama sphere")
            time.sleep(3.0)
            png = page.screenshot(timeout=180_000)
            browser.close()
    finally:
        app.stop()
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # PNG, palette-free but downscaled a little to stay well under 1 MB
    scale = 0.8
    small = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".png", small, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise SystemExit("make_app_screenshot: PNG encoding failed")
    out.write_bytes(buf.tobytes())
    print(f"wrote {out} ({len(buf) / 1e3:.0f} kB, {small.shape[1]}x{small.shape[0]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
