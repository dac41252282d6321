"""Reliability of the viser app under load, concurrent actions and failures (issue 6).

The clients here are browser-less: :class:`WireClient` speaks viser's own websocket protocol
(subprotocol ``viser-v<version>``; server frames are zstd-compressed msgpack windows of
messages; client messages are msgpack dicts) over loopback, so it receives everything a tab
receives (GUI, scene, notifications, file downloads) and can change controls, click buttons
and upload files exactly like the page does. Everything binds to 127.0.0.1, every loop is
bounded in count and time, and every client disconnects by itself.

- binding: 127.0.0.1 by default (the listening socket's address in ``/proc/net/tcp``);
  ``--host 0.0.0.0`` only when asked for, with a warning (checked without binding);
- uploads over the wire: above the size limit, hostile pickles and broken files are refused
  with a red notification to the uploading tab; the dataset stays; nothing runs;
- exports: never overwrite; disk full / read-only directory reported, no partial file, no
  temporary file left; the download still reaches the tab that clicked;
- load (``slow``, 60 s): 10 clients connected while the optimizer runs and the timeline
  plays; two of them change the learning rate and scrub concurrently. GUI actions are
  answered within 1 s, memory stays flat, the optimizer's state stays consistent (cost history
  one record per iteration, unit-norm finite estimate, one learning rate everywhere), and
  after the clients leave no thread or file descriptor is left behind.
"""

from __future__ import annotations

import asyncio
import errno
import os
import pickle
import threading
import time
import urllib.request
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest
import viser
import websockets
import zstandard
from viser import _messages as vm

pytest.importorskip("core.optimizer")

from app.server import ImuPanoramaApp, create_app  # noqa: E402

# --------------------------------------------------------------------------------------------
# a browser-less viser client


def decode_frame(raw: bytes) -> list[dict[str, Any]]:
    """Messages of one server frame: [8 B inner size][8 B compressed size][zstd msgpack]..."""
    n_inner = int.from_bytes(raw[:8], "little")
    n_comp = int.from_bytes(raw[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(raw[16:16 + n_comp],
                                                    max_output_size=n_inner)
    return msgspec.msgpack.decode(inner)["messages"]


def encode(msg: vm.Message) -> bytes:
    return msgspec.msgpack.encode(msg.as_serializable_dict())


class WireClient:
    """One tab, without a browser. Use inside a running asyncio loop."""

    def __init__(self, port: int, name: str = "client") -> None:
        self.port, self.name = port, name
        self.ws: Any = None
        self.labels: dict[str, str] = {}  # GUI label -> uuid
        self.values: dict[str, Any] = {}  # uuid -> last value the server sent
        self.value_events: list[tuple[float, str, Any]] = []
        self.notifications: list[dict[str, Any]] = []
        self.downloads: dict[str, dict[str, Any]] = {}
        self.n_messages = 0
        self.n_bytes = 0
        self.replayed = asyncio.Event()
        self._reader: asyncio.Task | None = None

    async def connect(self) -> WireClient:
        self.ws = await websockets.connect(
            f"ws://127.0.0.1:{self.port}", subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None, open_timeout=10)
        self._reader = asyncio.create_task(self._read())
        # a tab counts as connected once it reports its camera (as the page does at once)
        await self.ws.send(encode(vm.ViewerCameraMessage(
            wxyz=(1.0, 0.0, 0.0, 0.0), position=(3.0, 0.0, 2.0), fov=1.0, near=0.01,
            far=100.0, image_height=480, image_width=640, look_at=(0.0, 0.0, 0.0),
            up_direction=(0.0, 0.0, 1.0))))
        await asyncio.wait_for(self.replayed.wait(), 20)
        return self

    async def _read(self) -> None:
        try:
            async for raw in self.ws:
                self.n_bytes += len(raw)
                for m in decode_frame(raw):
                    self._handle(m)
        except websockets.ConnectionClosed:
            pass

    def _handle(self, m: dict[str, Any]) -> None:
        self.n_messages += 1
        kind = m.get("type", "")
        props = m.get("props")
        if isinstance(props, dict) and "label" in props and "uuid" in m:
            self.labels.setdefault(str(props["label"]), m["uuid"])
        if kind == "ReplayDoneMessage":
            self.replayed.set()
        elif kind == "GuiUpdateMessage" and "value" in m.get("updates", {}):
            self.values[m["uuid"]] = m["updates"]["value"]
            self.value_events.append((time.monotonic(), m["uuid"], m["updates"]["value"]))
        elif kind == "NotificationShowMessage":
            self.notifications.append(dict(m["props"], t=time.monotonic()))
        elif kind == "FileTransferStartDownload":
            self.downloads[m["transfer_uuid"]] = {"name": m["filename"], "parts": {},
                                                  "count": m["part_count"],
                                                  "size": m["size_bytes"]}
        elif kind == "FileTransferPart" and m["transfer_uuid"] in self.downloads:
            self.downloads[m["transfer_uuid"]]["parts"][m["part_index"]] = m["content"]

    def uuid_of(self, label: str) -> str:
        return self.labels[label]

    async def set_value(self, label: str, value: Any) -> None:
        await self.ws.send(encode(vm.GuiUpdateMessage(self.uuid_of(label), {"value": value})))

    async def click(self, label: str) -> None:
        await self.set_value(label, True)

    async def upload(self, label: str, filename: str, content: bytes,
                     part: int = 512 * 1024) -> None:
        comp, tid = self.uuid_of(label), str(uuid.uuid4())
        parts = [content[i:i + part] for i in range(0, len(content), part)]
        await self.ws.send(encode(vm.FileTransferStartUpload(comp, tid, filename,
                                                             "application/octet-stream",
                                                             len(parts), len(content))))
        for i, p in enumerate(parts):
            await self.ws.send(encode(vm.FileTransferPart(comp, tid, i, p)))

    def completed_downloads(self) -> list[tuple[str, bytes]]:
        out = []
        for d in self.downloads.values():
            if len(d["parts"]) == d["count"]:
                out.append((d["name"], b"".join(d["parts"][i] for i in range(d["count"]))))
        return out

    async def wait_notification(self, pred: Callable[[dict[str, Any]], bool],
                                timeout: float = 30.0) -> dict[str, Any]:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for n in self.notifications:
                if pred(n):
                    return n
            await asyncio.sleep(0.02)
        raise AssertionError(f"{self.name}: no matching notification; got "
                             f"{[(n['title'], n['body']) for n in self.notifications]}")

    async def close(self) -> None:
        if self.ws is not None:
            await self.ws.close()
        if self._reader is not None:
            await asyncio.wait_for(self._reader, 10)


async def wait_for(pred: Callable[[], bool], timeout: float, step: float = 0.005) -> float:
    """Seconds until ``pred()`` holds (raises after ``timeout``)."""
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"condition not met within {timeout} s")
        await asyncio.sleep(step)
    return time.monotonic() - t0


def run(coro: Any, timeout: float) -> Any:
    return asyncio.run(asyncio.wait_for(coro, timeout))


# --------------------------------------------------------------------------------------------
# process introspection


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def listening_addresses(port: int) -> set[str]:
    """Local addresses (hex, /proc/net/tcp{,6} format) listening on ``port``."""
    out = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            with open(table) as f:
                next(f)
                for line in f:
                    cols = line.split()
                    addr, p = cols[1].rsplit(":", 1)
                    if int(p, 16) == port and cols[3] == "0A":  # LISTEN
                        out.add(addr)
        except OSError:
            pass
    return out


# --------------------------------------------------------------------------------------------
# fixtures


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("exports")


@pytest.fixture(scope="module")
def app(export_dir: Path) -> Any:
    """The default app (synthetic rig with camera) on a free loopback port."""
    a = create_app(None, port=0, export_dir=export_dir, upload_limit=3_000_000,
                   panorama_width=960, background=False)
    a.state.set_pace(None)  # full speed: the load test stresses the optimizer too
    t0 = time.monotonic()
    while (a.state.camera_pending or a.state.stitcher is None) and time.monotonic() - t0 < 120:
        time.sleep(0.2)
    assert a.state.stitcher is not None, "the synthetic camera never arrived"
    yield a
    a.stop()


def _rig_imu_bytes(seed: int = 7, seconds: float = 5.0) -> bytes:
    from core.synthetic import make_rig

    rig = make_rig(seed=seed, duration_s=seconds, with_camera=False)
    return pickle.dumps(np.vstack([rig.raw_imu.ts[None], rig.raw_imu.counts.T]), protocol=2)


# --------------------------------------------------------------------------------------------
# binding


def test_binds_loopback_by_default(app: ImuPanoramaApp) -> None:
    assert app.host == "127.0.0.1" and app.url.startswith("http://127.0.0.1:")
    addrs = listening_addresses(app.port)
    assert addrs == {"0100007F"}, f"listening on {addrs} (expected 127.0.0.1 only)"
    with urllib.request.urlopen(app.url, timeout=5) as r:  # the page is served there
        assert r.status == 200


def test_serve_cli_defaults_to_loopback_and_warns_for_all_interfaces(monkeypatch, capsys):
    """The CLI's default host is 127.0.0.1; ``--host 0.0.0.0`` reaches the server unchanged
    and prints a warning. (The app is replaced by a stub: nothing binds to 0.0.0.0 here.)"""
    import app.server as server_mod
    from app.cli.main import build_parser, main

    args = build_parser("serve").parse_args(["serve"])
    assert args.host == "127.0.0.1"
    seen: dict[str, Any] = {}

    class Stub:
        url = "http://127.0.0.1:1"

        def stop(self) -> None:
            seen["stopped"] = True

    def fake_create_app(data_dir: Any, host: str, port: int, export_dir: Any) -> Stub:
        seen["host"] = host
        return Stub()

    def interrupt(_s: float) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(server_mod, "create_app", fake_create_app)
    monkeypatch.setattr(server_mod.time, "sleep", interrupt)
    assert main(["serve", "--host", "0.0.0.0", "--port", "8765"]) == 0
    out = capsys.readouterr().out
    assert seen == {"host": "0.0.0.0", "stopped": True}
    assert "all interfaces" in out and "warning" in out.lower()
    assert main(["serve", "--port", "8765"]) == 0
    assert seen["host"] == "127.0.0.1"
    assert "all interfaces" not in capsys.readouterr().out


# --------------------------------------------------------------------------------------------
# uploads over the wire


def test_uploads_over_the_limit_hostile_or_broken_are_refused_and_keep_the_dataset(
        app: ImuPanoramaApp, tmp_path: Path) -> None:
    state = app.state
    before = state.dataset
    names = list(state.dataset_names)
    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self) -> Any:
            return (os.system, (f"touch {marker}",))

    good = _rig_imu_bytes()
    cases = {
        "huge.p": (b"\x80\x02" + os.urandom(3_000_100), "limit"),
        "evil.p": (pickle.dumps(Payload(), protocol=2), "refused global"),
        "evil4.p": (pickle.dumps({"vals": Payload(), "ts": np.zeros((1, 3))}, protocol=4),
                    "refused global"),
        "cut.p": (good[: len(good) // 3], "truncated"),
        "noise.p": (os.urandom(20_000), "noise.p: "),
        "empty.p": (b"", "empty"),
    }

    async def scenario() -> None:
        c = await WireClient(app.port, "uploader").connect()
        other = await WireClient(app.port, "bystander").connect()
        try:
            for label in ("Upload IMU", "Upload VICON", "Upload camera"):
                for fname, (blob, expect) in cases.items():
                    t0 = time.monotonic()
                    await c.upload(label, fname, blob)
                    n = await c.wait_notification(
                        lambda n, f=fname, t0=t0: n["t"] >= t0 and f in n["body"])
                    assert n["color"] == "red", n
                    assert expect.lower() in n["body"].lower(), (label, fname, n["body"])
                    assert state.dataset is before, f"{fname} via {label} replaced the dataset"
                    assert state.dataset_names == names
            # only the uploading tab is told
            assert not any("evil.p" in n["body"] for n in other.notifications)
            # and a good upload through the same path works afterwards
            t0 = time.monotonic()
            await c.upload("Upload IMU", "imuRaw7.p", good)
            n = await c.wait_notification(lambda n: n["t"] >= t0 and "imuRaw7.p" in n["body"])
            assert n["color"] != "red", n
            assert state.dataset is not before and state.dataset.name == "upload: imuRaw7.p"
        finally:
            await c.close()
            await other.close()

    try:
        run(scenario(), 240)
        assert not marker.exists()
    finally:
        state.select_dataset(before.name)
    assert state.dataset.name == before.name


def test_uploads_are_refused_by_declared_size_before_viser_buffers_them(
        app: ImuPanoramaApp) -> None:
    """viser buffers every part until the last one: the guard (app.upload_limit) refuses a
    transfer declared above the limit at its first message, drops the parts that follow
    unread, and drops a transfer whose client sends more than it declared."""
    state = app.state
    before = state.dataset
    buffered = app.server.gui._current_file_upload_states
    limit = state.upload_limit
    big = os.urandom(512 * 1024)

    async def scenario() -> None:
        c = await WireClient(app.port, "uploader").connect()
        try:
            comp, tid = c.uuid_of("Upload camera"), str(uuid.uuid4())
            n_parts = 2 * limit // len(big) + 1  # declared (and sent): twice the limit
            t0 = time.monotonic()
            await c.ws.send(encode(vm.FileTransferStartUpload(
                comp, tid, "huge_cam.p", "application/octet-stream", n_parts,
                n_parts * len(big))))
            for i in range(n_parts):
                await c.ws.send(encode(vm.FileTransferPart(comp, tid, i, big)))
                assert tid not in buffered  # nothing of it is kept
            n = await c.wait_notification(lambda n: n["t"] >= t0 and "huge_cam.p" in n["body"])
            assert n["color"] == "red" and "before transfer" in n["body"], n
            # a client that declares a small file and sends more is dropped at the first
            # excess byte
            tid2 = str(uuid.uuid4())
            t0 = time.monotonic()
            await c.ws.send(encode(vm.FileTransferStartUpload(
                comp, tid2, "liar.p", "application/octet-stream", 4, 4 * 1024)))
            await c.ws.send(encode(vm.FileTransferPart(comp, tid2, 0, big)))
            n = await c.wait_notification(lambda n: n["t"] >= t0 and "liar.p" in n["body"])
            assert "more bytes than it declared" in n["body"], n
            assert tid2 not in buffered
            assert state.dataset is before
        finally:
            await c.close()

    run(scenario(), 120)
    assert not buffered


# --------------------------------------------------------------------------------------------
# exports


def _png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_export_never_overwrites_and_failed_writes_leave_nothing(
        app: ImuPanoramaApp, export_dir: Path, monkeypatch) -> None:
    from core import io as core_io
    from core.errors import DataError, OutputExistsError

    state = app.state
    state.stitch_all()
    name, data, path = state.export_panorama("pano-a.png")
    assert path == export_dir / "pano-a.png" and path.read_bytes() == data
    w, h = _png_size(data)
    assert w == 960
    # an existing name is refused; the file stays as it was
    path.write_bytes(b"precious")
    with pytest.raises(OutputExistsError):
        state.export_panorama("pano-a.png")
    assert path.read_bytes() == b"precious"

    listing = sorted(os.listdir(export_dir))

    # disk full: the first write succeeds partly, the next one fails with ENOSPC
    real_write = os.write
    calls = {"n": 0}

    def full_disk(fd: int, buf: Any) -> int:
        calls["n"] += 1
        if calls["n"] == 1:
            return real_write(fd, bytes(buf)[: max(1, len(buf) // 2)])
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(core_io._outputs.os, "write", full_disk)
    with pytest.raises(DataError, match="no space left on device"):
        state.export_panorama("pano-full.png")
    monkeypatch.undo()
    assert calls["n"] >= 2
    assert sorted(os.listdir(export_dir)) == listing, "a partial or temporary file was left"

    # read-only directory (as root chmod does not stop writes: simulate the EROFS)
    def read_only(*_a: Any, **_k: Any) -> Any:
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr(core_io._outputs.tempfile, "mkstemp", read_only)
    with pytest.raises(DataError, match="(?i)read-only"):
        state.export_panorama("pano-ro.png")
    monkeypatch.undo()
    assert sorted(os.listdir(export_dir)) == listing


def test_export_button_over_the_wire_downloads_and_reports_failures(
        app: ImuPanoramaApp, export_dir: Path, monkeypatch) -> None:
    """Click "Export panorama PNG" from a wire client: the PNG arrives as a download to that
    tab and is written once to --export-dir; a second click in the same second is refused
    (never overwritten) with a red notification; a disk-full write is reported the same way
    and leaves no file."""
    from core import io as core_io

    state = app.state
    state.stitch_all()
    names = iter([f"wire-{i}.png" for i in range(10)])
    monkeypatch.setattr(state, "export_filename", lambda: next(names))

    async def scenario() -> None:
        c = await WireClient(app.port, "exporter").connect()
        try:
            t0 = time.monotonic()
            await c.click("Export panorama PNG")
            await wait_for(lambda: len(c.completed_downloads()) == 1, 60)
            fname, png = c.completed_downloads()[0]
            assert fname == "wire-0.png" and _png_size(png)[0] == 960
            assert (export_dir / "wire-0.png").read_bytes() == png
            n = await c.wait_notification(lambda n: n["t"] >= t0 and "wire-0.png" in n["body"])
            assert n["color"] != "red"
            # the same name again (another click within the same second): refused
            monkeypatch.setattr(state, "export_filename", lambda: "wire-0.png")
            t0 = time.monotonic()
            await c.click("Export panorama PNG")
            n = await c.wait_notification(lambda n: n["t"] >= t0 and n["color"] == "red")
            assert "exists" in n["body"] and "refusing to overwrite" in n["body"]
            assert (export_dir / "wire-0.png").read_bytes() == png
            # disk full during the write
            monkeypatch.setattr(state, "export_filename", lambda: "wire-full.png")
            monkeypatch.setattr(core_io._outputs.os, "write", lambda fd, b: (_ for _ in ()).throw(
                OSError(errno.ENOSPC, "No space left on device")))
            t0 = time.monotonic()
            await c.click("Export panorama PNG")
            n = await c.wait_notification(lambda n: n["t"] >= t0 and n["color"] == "red")
            assert "no space left" in n["body"].lower()
            assert not any(p.name.startswith((".wire-full", "wire-full"))
                           for p in export_dir.iterdir())
        finally:
            await c.close()

    run(scenario(), 180)


# --------------------------------------------------------------------------------------------
# load, concurrency, leaks


N_CLIENTS = 10
LOAD_SECONDS = 60.0
TAIL_SECONDS = 15.0


def _check_snapshot(snap: Any, n: int) -> None:
    """One consistent estimate: records from 0 in strictly increasing order (the history is
    decimated past its cap), finite, the trajectory unit norm."""
    its = [r.iteration for r in snap.history]
    assert not its or its[0] == 0, f"cost history does not start at 0: {its[:5]}"
    assert all(b > a for a, b in zip(its[:-1], its[1:], strict=True)), \
        f"cost history out of order: {its[:5]}...{its[-5:]}"
    if snap.history:
        assert snap.iteration == its[-1]
        assert all(np.isfinite(r.total) for r in snap.history)
    if snap.trajectory is not None:
        q = snap.trajectory
        assert q.shape == (n, 4) and np.all(np.isfinite(q))
        assert np.max(np.abs(np.linalg.norm(q, axis=1) - 1.0)) < 1e-6


@pytest.mark.slow
def test_load_ten_clients_for_a_minute_while_optimising_and_playing(app: ImuPanoramaApp) -> None:
    state = app.state
    n = len(state.dataset.samples)
    state.reset_optimizer()
    time.sleep(0.5)
    stats: dict[str, Any] = {"lr_latency": [], "time_latency": [], "relay_latency": [],
                             "http_latency": [], "rss": [], "threads": [], "checks": 0,
                             "iterations": [], "lost_scrubs": 0, "superseded_scrubs": 0,
                             "lost_lr": 0, "superseded_lr": 0}

    async def one_round(seconds: float, actions: bool, tail: float = 0.0
                        ) -> list[WireClient]:
        """``seconds`` with the optimizer running, then ``tail`` seconds with it paused
        (clients, playback and actions go on: memory must then stay flat)."""
        clients = [await WireClient(app.port, f"c{i}").connect() for i in range(N_CLIENTS)]
        a, b, watcher = clients[0], clients[1], clients[2]
        rng = np.random.default_rng(0)
        lrs_a, lrs_b = [0.004, 0.008, 0.012], [0.006, 0.010, 0.014]
        pause_at = time.monotonic() + seconds
        end = pause_at + tail
        last_sample = 0.0
        scrubs: list[tuple[float, str]] = []
        lr_sends: list[tuple[float, str]] = []

        async def actor(c: WireClient, lrs: list[float], offset: float) -> None:
            k = 0
            while time.monotonic() < end - 1.0:
                k += 1
                lr = lrs[k % len(lrs)]
                if state.optimizer.learning_rate != lr:
                    sent = time.monotonic()
                    lr_sends.append((sent, c.name))
                    await c.set_value("Learning rate", lr)
                    try:
                        lat = await wait_for(lambda lr=lr: state.optimizer.learning_rate == lr,
                                             1.0)
                        stats["lr_latency"].append(time.monotonic() - sent)
                        del lat
                    except AssertionError:
                        if any(sent - 0.5 < t1 <= sent + 1.0 and who != c.name
                               for t1, who in lr_sends):
                            stats["superseded_lr"] += 1
                        else:
                            stats["lost_lr"] += 1
                # scrub far from where the player is
                dur = state.duration
                # away from the ends (the player loops at the end)
                target = round(float(2.0 + (state.time + dur / 2 + offset) % (dur - 4.0)), 2)
                sent = time.monotonic()
                scrubs.append((sent, c.name))
                await c.set_value("Time", target)
                try:
                    await wait_for(lambda t=target: abs(state.time - t) < 1.0, 1.0)
                    stats["time_latency"].append(time.monotonic() - sent)
                except AssertionError:
                    # lost, unless the other actor scrubbed at about the same time: the two
                    # connections race and the last one to arrive wins
                    if not any(sent - 0.5 < t1 <= sent + 1.0 and who != c.name
                               for t1, who in scrubs):
                        stats["lost_scrubs"] += 1
                    else:
                        stats["superseded_scrubs"] += 1
                await asyncio.sleep(float(rng.uniform(0.1, 0.4)))

        async def relay_probe() -> None:
            """A changes "Speed"; the watcher tab must see it (server round trip)."""
            speeds = ["2x", "4x", "1x"]
            k = 0
            while time.monotonic() < end - 1.0:
                k += 1
                s = speeds[k % 3]
                uid = a.uuid_of("Speed")
                if watcher.values.get(uid) == s:  # already shown (e.g. left by a past round)
                    s = speeds[(k + 1) % 3]
                sent = time.monotonic()
                await a.set_value("Speed", s)
                await wait_for(lambda s=s, uid=uid: watcher.values.get(uid) == s, 5)
                stats["relay_latency"].append(time.monotonic() - sent)
                t1 = time.monotonic()
                await asyncio.to_thread(
                    lambda: urllib.request.urlopen(app.url, timeout=5).read())
                stats["http_latency"].append(time.monotonic() - t1)
                await asyncio.sleep(1.0)

        tasks = []
        if actions:
            tasks = [asyncio.create_task(actor(a, lrs_a, 0.0)),
                     asyncio.create_task(actor(b, lrs_b, 7.0)),
                     asyncio.create_task(relay_probe())]
        while time.monotonic() < end:
            now = time.monotonic()
            if tail and now >= pause_at and state.optimizer.busy:
                state.pause_optimizer()
                stats["iterations_at_pause"] = state.snapshot.iteration
            snap = state.snapshot
            _check_snapshot(snap, n)
            stats["checks"] += 1
            if now - last_sample >= 1.0:
                last_sample = now
                stats["rss_tail" if tail and now >= pause_at + 1.0 else "rss"].append(
                    rss_mb())
                stats["threads"].append(threading.active_count())
                stats["iterations"].append(snap.iteration)
            await asyncio.sleep(0.1)
        for t in tasks:
            await t
        for c in clients:
            assert c.n_messages > 0
        return clients

    async def close_all(clients: list[WireClient]) -> None:
        for c in clients:
            await c.close()
        await wait_for(lambda: len(app.server.get_clients()) == 0, 10)

    def start_work() -> None:
        state.run_optimizer(10**8, 0.01)
        state.player.set_speed(2.0)
        if not state.player.playing:
            state.player.play()

    def stop_work() -> None:
        state.player.pause()
        state.pause_optimizer()
        time.sleep(1.0)

    # warm-up round: thread pools and caches reach their steady size
    start_work()
    asyncio.run(_round_and_close(one_round, close_all, 8.0))
    stop_work()
    threads0, fds0, rss0 = threading.active_count(), open_fds(), rss_mb()
    names0 = sorted(t.name for t in threading.enumerate())
    stats.update({k: [] for k in ("lr_latency", "time_latency", "relay_latency",
                                  "http_latency", "rss", "rss_tail", "threads",
                                  "iterations")})
    for k in ("lost_scrubs", "superseded_scrubs", "lost_lr", "superseded_lr"):
        stats[k] = 0
    it0 = state.snapshot.iteration

    start_work()
    clients = asyncio.run(_round_and_close(one_round, close_all, LOAD_SECONDS, keep=True,
                                           tail=TAIL_SECONDS))
    stop_work()

    # --- responsiveness
    lat = {k: np.asarray(stats[k]) for k in ("lr_latency", "time_latency", "relay_latency",
                                             "http_latency")}
    summary = {k: (len(v), float(np.median(v)) if v.size else None,
                   float(v.max()) if v.size else None) for k, v in lat.items()}
    print("\nload test:", summary, "lost scrubs", stats["lost_scrubs"], "superseded",
          stats["superseded_scrubs"], "lost lr", stats["lost_lr"], "superseded",
          stats["superseded_lr"],
          "rss", stats["rss"][:1], "->", stats["rss"][-1:], "max", max(stats["rss"]),
          "threads", min(stats["threads"]), max(stats["threads"]),
          "iterations", it0, "->", state.snapshot.iteration,
          "messages per client", [c.n_messages for c in clients],
          "MB per client", [round(c.n_bytes / 1e6, 1) for c in clients])
    for k, v in lat.items():
        assert v.size >= 10, f"too few {k} samples"
        assert v.max() < 1.0, f"{k}: slowest {v.max():.3f} s"
    assert stats["lost_scrubs"] == 0, f"{stats['lost_scrubs']} scrubs were not applied"
    assert stats["lost_lr"] == 0, f"{stats['lost_lr']} learning-rate changes were not applied"
    # --- the optimizer really ran, and kept one consistent state
    assert state.snapshot.iteration > it0 + 100
    assert all(b >= a for a, b in zip(stats["iterations"], stats["iterations"][1:],
                                      strict=False))
    _check_snapshot(state.snapshot, n)
    lr_gui = app.optimizer_panel.gui_learning_rate.value
    lr_worker = state.optimizer.learning_rate
    lr_core = state.optimizer._opt.learning_rate if state.optimizer._opt is not None else lr_worker
    assert lr_gui == lr_worker == lr_core, (lr_gui, lr_worker, lr_core)
    assert state.snapshot.status != "diverged", state.snapshot.message
    # --- memory. While optimising, the cost history grows with the iterations (one record
    # per iteration, kept for the cost plot): bounded by the iteration count, not by time.
    # With the optimizer paused (clients, playback, scrubbing and LR changes going on) the
    # resident size must stay flat.
    rss, tail = np.asarray(stats["rss"]), np.asarray(stats["rss_tail"])
    assert rss.size >= 50 and tail.size >= 10
    iters = stats["iterations_at_pause"] - it0
    growth = float(rss[-5:].mean() - rss[5:10].mean())
    print(f"rss while optimising {rss[5]:.0f} -> {rss[-1]:.0f} MB over {iters} iterations "
          f"({1e3 * growth / max(iters, 1):.2f} MB per 1000); paused tail {tail[0]:.0f} -> "
          f"{tail[-1]:.0f} MB")
    assert growth < 100.0, f"RSS grew by {growth:.0f} MB while optimising"
    assert float(tail.max() - tail[:3].mean()) < 15.0, f"RSS grows with the optimizer " \
        f"paused: {tail.tolist()}"
    # --- nothing left behind by 10 connections
    time.sleep(1.0)
    names1 = sorted(t.name for t in threading.enumerate())
    # viser's callback pool grows on demand up to its fixed size and keeps idle threads:
    # bounded by design; every other thread must be gone with the clients
    pool = [t for t in names1 if t.startswith("ThreadPoolExecutor-")]
    assert len(pool) <= app.server._thread_executor._max_workers
    assert [t for t in names1 if t not in pool] == [t for t in names0 if not t.startswith(
        "ThreadPoolExecutor-")], (names0, names1)
    assert open_fds() <= fds0 + 1, (fds0, open_fds())
    assert len(app.server.get_clients()) == 0
    print(f"threads {threads0} -> {threading.active_count()} ({len(pool)} in viser's pool), "
          f"fds {fds0} -> {open_fds()}, rss {rss0:.0f} -> {rss_mb():.0f} MB")


async def _round_and_close(one_round: Any, close_all: Any, seconds: float,
                           keep: bool = False, tail: float = 0.0) -> list[WireClient]:
    clients = await one_round(seconds, actions=True, tail=tail)
    await close_all(clients)
    return clients if keep else []
