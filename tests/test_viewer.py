"""`rvggt view` in a real headless browser: the demo's output is served, Chromium
(Debian's package, driven over the DevTools protocol) opens it, the canvas shows the
cloud, and moving the frame slider (keyboard on the slider, as a user would) changes
what is drawn. Skipped only where Chromium is not installed, never under CI=true."""

import asyncio
import base64
import json
import os
import queue
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.request

import cv2
import numpy as np
import pytest

pytestmark = pytest.mark.slow

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    if CHROMIUM is None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail("chromium is not installed (.ci/run installs Debian's chromium)")
        pytest.skip("chromium is not installed (apt install chromium)")
    port = _free_port()
    proc = subprocess.Popen(
        [
            CHROMIUM,
            "--headless=new",
            "--no-sandbox",
            "--disable-gpu",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--window-size=900,700",
            f"--remote-debugging-port={port}",
            f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}",
            "about:blank",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 30
    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
                pages = [p for p in json.loads(r.read()) if p["type"] == "page"]
            if pages:
                break
        except OSError:
            pass
        if time.time() > deadline:
            proc.kill()
            pytest.fail("chromium did not start")
        time.sleep(0.3)
    yield pages[0]["webSocketDebuggerUrl"]
    proc.terminate()
    proc.wait(timeout=10)


class Page:
    """A minimal DevTools-protocol client of one page."""

    def __init__(self, ws):
        self.ws, self.next_id = ws, 0

    async def call(self, method: str, **params):
        self.next_id += 1
        await self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            msg = json.loads(await asyncio.wait_for(self.ws.recv(), timeout=60))
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(msg["error"])
                return msg.get("result", {})

    async def screenshot(self) -> np.ndarray:
        """The 3D canvas alone: every DOM element over it (viser's panel, its notifications,
        such as the software-WebGL warning that comes and goes) is hidden for the shot, so
        the pixels counted are what WebGL drew."""
        await self.js(
            "(() => { const s = document.createElement('style'); s.id = 'canvas-only'; "
            "s.textContent = '* { visibility: hidden !important } canvas { visibility: visible !important }'; "
            "document.head.appendChild(s); })()"
        )
        try:
            data = (await self.call("Page.captureScreenshot", format="png"))["data"]
        finally:
            await self.js("document.getElementById('canvas-only')?.remove()")
        return cv2.imdecode(np.frombuffer(base64.b64decode(data), np.uint8), cv2.IMREAD_COLOR)

    async def js(self, expression: str):
        return (await self.call("Runtime.evaluate", expression=expression, returnByValue=True))["result"].get("value")


def _scene_pixels(shot: np.ndarray) -> np.ndarray:
    """Pixels of the canvas that differ from its background: the most common exact colour
    (a cleared canvas is one flat colour; splats, shaded and overlapping, are not), so a
    cloud that fills most of the view is still counted."""
    colours, counts = np.unique(shot.reshape(-1, 3), axis=0, return_counts=True)
    background = colours[np.argmax(counts)].astype(int)
    return np.abs(shot.astype(int) - background).sum(-1) > 60


def _changed_pixels(first: np.ndarray, second: np.ndarray) -> int:
    """How many pixels of the canvas differ between two screenshots."""
    return int((np.abs(first.astype(int) - second.astype(int)).sum(-1) > 60).sum())


def test_viewer_shows_the_cloud_and_the_frame_slider_changes_it(browser, tmp_path):
    import websockets

    from rvggt_jax.cli import main

    demo = tmp_path / "demo"
    # In this process (`rvggt view` is the real process here), 12 frames. The viewer draws
    # 20,000 of their points, its budget spread over the frames: software WebGL takes
    # seconds a redraw of the whole cloud (some 57,000 points) on 2 loaded cores.
    assert main(["demo", "--out", str(demo), "--frames", "12"]) == 0
    port = _free_port()
    viewer = subprocess.Popen(
        [sys.executable, "-m", "rvggt_jax.cli", "view", str(demo), "--port", str(port), "--max-points", "20000"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        seen, ready = [], queue.Queue()

        def read():  # viser prints its own banner first
            for line in viewer.stdout:
                seen.append(line)
                if line.startswith("viewer: "):
                    ready.put(line)

        threading.Thread(target=read, daemon=True).start()
        try:
            url = ready.get(timeout=120).split()[1]
        except queue.Empty:
            pytest.fail("rvggt view printed no URL:\n" + "".join(seen)[-2000:])
        assert url.startswith("http://127.0.0.1:")

        async def drive():
            async with websockets.connect(browser, max_size=2**26) as ws:
                page = Page(ws)
                await page.call("Page.enable")
                await page.call("Page.navigate", url=url)
                start, first, previous = time.time(), None, -1
                while time.time() - start < 90:  # wait until the whole scene has arrived and rendered
                    await asyncio.sleep(1.5)
                    shot = await page.screenshot()
                    count = int(_scene_pixels(shot).sum())
                    if count > 2000 and abs(count - previous) <= 0.01 * count:
                        first = shot
                        break
                    previous = count
                assert first is not None, "the viewer never drew the whole scene"  # (> 2000 pixels, settled)
                # The frame slider is the first slider of the panel: focus its thumb and
                # press Home (frame 0), as a keyboard user would.
                focused = await page.js(
                    "(() => { const s = document.querySelector('[role=slider]'); if (!s) return false; "
                    "s.focus(); return true; })()"
                )
                assert focused, "no slider found in the viewer's panel"
                for kind in ("rawKeyDown", "keyUp"):
                    await page.call(
                        "Input.dispatchKeyEvent", type=kind, key="Home", code="Home", windowsVirtualKeyCode=36
                    )
                # The slider's callback runs in the viewer's process and the browser then redraws
                # (software GL): on a loaded machine that takes seconds. Wait until the drawing has
                # changed and settled, with a deadline; the assertions below judge what it became.
                start, second, previous = time.time(), first, int(_scene_pixels(first).sum())
                while time.time() - start < 60:
                    await asyncio.sleep(1.5)
                    shot = await page.screenshot()
                    count = int(_scene_pixels(shot).sum())
                    settled = abs(count - previous) <= 0.01 * max(count, 1)
                    second, previous = shot, count
                    if settled and _changed_pixels(first, shot) > 500:
                        break
                value = await page.js("document.querySelector('[role=slider]').getAttribute('aria-valuenow')")
                return first, second, value

        first, second, value = asyncio.run(drive())
        assert value == "0", value  # the key press moved the frame slider to frame 0
        cv2.imwrite(str(tmp_path / "viewer.png"), first)
        cv2.imwrite(str(tmp_path / "viewer_frame0.png"), second)
        drawn, after = _scene_pixels(first), _scene_pixels(second)
        assert drawn.mean() > 0.05, drawn.mean()  # the starting view is framed on the cloud, not a speck
        ys, xs = np.nonzero(drawn)
        assert ys.std() > 10 and xs.std() > 10  # spread over the canvas, not a single blob of UI
        changed = _changed_pixels(first, second)
        assert changed > 500, changed  # frame 0 alone is drawn differently from all 12 frames
        assert after.sum() < drawn.sum(), (after.sum(), drawn.sum())  # and with fewer points
    finally:
        viewer.terminate()
        viewer.wait(timeout=20)
