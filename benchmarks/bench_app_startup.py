"""Start-up and memory of ``imu-panorama serve`` on the synthetic rig, seen from a browser.

Launches headless Chromium first (its own start-up is not the app's), then starts the real CLI
in a child process on a free port and opens the page in it
(Debian's ``/usr/bin/chromium`` via Playwright) and times what the page shows: the printed URL,
the controls, the dataset, the JIT warm-up ("compiled in"), the synthetic camera, then one Run
of 200 iterations (at the default pace of 20 iterations/s, so about 10 s) plus "Stitch all
frames". Reports the server's resident and peak memory.
Goals: controls and dataset shown within 5 s on a quiet 2-core machine (issue 11); memory
< 1.5 GB.

    PYTHONPATH=. python benchmarks/bench_app_startup.py
    # before/after on a loaded machine: alternate runs of two checkouts, first rows only
    for i in 1 2 3; do for r in /tmp/old .; do
        PYTHONPATH=. python benchmarks/bench_app_startup.py --quick --root $r; done; done
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _mb(pid: int, key: str) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith(key):
            return int(line.split()[1]) / 1024
    return float("nan")


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (robust to the machine's load)."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=ROOT,
                    help="checkout whose app is started (default: this one)")
    ap.add_argument("--quick", action="store_true",
                    help="stop once the dataset is shown (start-up rows only)")
    args = ap.parse_args(argv)
    root = args.root.resolve()
    from playwright.sync_api import sync_playwright

    from app.browser import CHROMIUM_PATH, chromium_available, launch

    if not chromium_available():
        print(f"skipped: chromium not found at {CHROMIUM_PATH}")
        return 0
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, PYTHONPATH=str(root))
    rows: list[tuple[str, float]] = []
    with sync_playwright() as p:
        browser = launch(p)
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.set_default_timeout(180_000)
        page.goto("about:blank")
        t0 = time.monotonic()
        proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli.main", "serve", "--port", str(port)],
            cwd=str(root), env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            url = None
            while url is None:
                line = proc.stdout.readline()
                if not line:
                    raise SystemExit("server exited before printing its URL")
                if "serving on" in line:
                    url = line.split("serving on", 1)[1].strip()
            rows.append(("URL printed", time.monotonic() - t0))
            page.goto(url)
            page.get_by_label("Learning rate", exact=True).wait_for()
            rows.append(("page shows the controls", time.monotonic() - t0))
            page.get_by_text("IMU samples over").wait_for()
            rows.append(("dataset shown", time.monotonic() - t0))
            cpu = _cpu_seconds(proc.pid)
            if args.quick:
                rss = peak = float("nan")
                raise _Done
            page.get_by_text("compiled in").wait_for()
            rows.append(("JIT warm-up done", time.monotonic() - t0))
            page.get_by_text("frames stitched").wait_for()
            rows.append(("synthetic camera attached", time.monotonic() - t0))
            t1 = time.monotonic()
            page.get_by_role("button", name="Run", exact=True).click()
            page.get_by_role("button", name="Stitch all frames", exact=True).click()
            page.get_by_text("done:").wait_for()
            page.get_by_text("626 of 626 frames").wait_for()
            rows.append(("Run (200 it.) + Stitch all, after the clicks", time.monotonic() - t1))
            rss, peak = _mb(proc.pid, "VmRSS"), _mb(proc.pid, "VmHWM")
        except _Done:
            pass
        finally:
            proc.terminate()
            try:  # a SIGTERM during the JAX compile waits for it (see optimizer_worker)
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
            browser.close()
    print(f"{root}: load average: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    for name, sec in rows:
        print(f"{name:48s} {sec:6.2f} s")
    print(f"{'server CPU time until the dataset was shown':48s} {cpu:6.2f} s")
    if not args.quick:
        print(f"{'server memory: resident / peak':48s} {rss:6.0f} / {peak:.0f} MB")
    return 0


class _Done(Exception):
    """--quick: the start-up rows are measured."""


if __name__ == "__main__":
    sys.exit(main())
