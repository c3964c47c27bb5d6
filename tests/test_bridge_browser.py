"""The bridge's viser 3D view in headless Chromium: the scene loads and the robot moves in it."""

from __future__ import annotations

import asyncio
import io
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from robot_bridge.client import BridgeClient
from robot_bridge.process import start_bridge_process

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
]  # fmt: skip

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(shutil.which(CHROMIUM) is None, reason="Debian chromium not installed"),
]


def _robot_pixels(png: bytes) -> tuple[int, np.ndarray]:
    """Count of the URDF's orange (shoulders, hands) pixels, and the image."""
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    orange = (r > 180) & (g > 90) & (g < 180) & (b < 90)
    return int(orange.sum()), img


def test_viser_view_shows_the_robot_and_follows_it() -> None:
    pytest.importorskip("PIL")
    from playwright.sync_api import sync_playwright

    bp = start_bridge_process(port=0, viser_port=0, audio=False, cwd=str(REPO))
    try:
        assert bp.viser_url is not None and bp.viser_url.startswith("http://127.0.0.1:")
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            try:
                page = browser.new_page(viewport={"width": 640, "height": 480})
                page.goto(bp.viser_url)
                page.wait_for_selector("canvas", timeout=20_000)
                # The scene tree (sent by the bridge over viser's websocket) lists our nodes.
                page.get_by_text("/nao", exact=True).wait_for(timeout=20_000)
                page.get_by_text("/ground", exact=True).wait_for(timeout=20_000)
                time.sleep(1.5)  # meshes arrive after the tree
                n_before, before = _robot_pixels(page.screenshot())
                assert n_before > 50, "the robot's orange parts are not rendered"

                def drive() -> None:
                    async def run() -> None:
                        c = BridgeClient(bp.ws_url)
                        await c.start()
                        await c.wait_connected(timeout_s=5.0)
                        pose = [
                            0.3,
                            0.25,
                            0.1,
                            0.25,
                            0.2,
                            -0.05,
                            -0.3,
                            0.25,
                            0.1,
                            -0.25,
                            0.2,
                            -0.05,
                        ]
                        for i in range(30):  # both arms up and forward
                            await c.follow(pose, t_s=i / 20)
                            await asyncio.sleep(0.05)
                        await c.close()

                    asyncio.run(run())

                t = threading.Thread(target=drive)
                t.start()
                t.join(timeout=20)
                time.sleep(1.0)
                n_after, after = _robot_pixels(page.screenshot())
                assert n_after > 50
                changed = np.abs(after - before).sum(axis=2) > 60
                assert changed.sum() > 300, "the view did not follow the robot's motion"
            finally:
                browser.close()
    finally:
        bp.stop()
