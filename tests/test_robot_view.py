"""The robot's 3D view is reached through the app (behind the login), not on viser's own port."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import viser
from fastapi.testclient import TestClient

from backend.config import Settings
from robot_bridge.process import BridgeProcess, start_bridge_process
from tests.servers import CHROMIUM, CHROMIUM_ARGS, free_port, wait_for_suggestion


@pytest.fixture(scope="module")
def bridge() -> Iterator[BridgeProcess]:
    proc = start_bridge_process(port=0, viser_port=0, audio=False)
    try:
        yield proc
    finally:
        proc.stop()


def test_view_page_and_socket_through_the_app(
    sqlite_settings: Settings, bridge: BridgeProcess
) -> None:
    from backend.api.main import create_app
    from tests.conftest import make_user

    assert bridge.viser_url is not None
    viser_port = int(bridge.viser_url.rsplit(":", 1)[1].strip("/"))
    settings = sqlite_settings.model_copy(update={"viser_port": viser_port})
    token = make_user(settings, "viewer", "researcher")
    app = create_app(settings)
    with TestClient(app) as anonymous:
        assert anonymous.get("/robot-view/").status_code == 401
    with TestClient(app, headers={"Authorization": f"Bearer {token}"}) as client:
        page = client.get("/robot-view/")
        assert page.status_code == 200 and "<html" in page.text.lower()
        protocol = f"viser-v{viser.__version__}"
        with client.websocket_connect("/robot-view", subprotocols=[protocol]) as ws:
            assert ws.accepted_subprotocol == protocol
            first = ws.receive()  # viser greets a new client with the scene
            assert first.get("bytes") or first.get("text")


def test_view_not_running_is_503(sqlite_settings: Settings) -> None:
    from backend.api.main import create_app
    from tests.conftest import make_user

    settings = sqlite_settings.model_copy(update={"viser_port": 1})
    token = make_user(settings, "viewer2", "wizard")
    with TestClient(create_app(settings), headers={"Authorization": f"Bearer {token}"}) as client:
        r = client.get("/robot-view/")
        assert r.status_code == 503 and "not running" in r.json()["detail"]


def _orange_pixels(png: bytes) -> int:
    """Pixels of the URDF's orange (the NAO's shoulders and hands) in a screenshot."""
    import io

    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return int(((r > 180) & (g > 90) & (g < 180) & (b < 90)).sum())


@pytest.mark.browser
@pytest.mark.slow
def test_console_drives_the_simulated_robot_and_shows_it(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """`tlfd demo` (service + simulated NAO): an assisted session on the Console page with the
    robot connected, a suggestion accepted and performed, and the robot panel showing viser's
    scene. Saves the README's picture when TLFD_CONSOLE_SCREENSHOT names a path."""
    import os
    import signal
    import subprocess
    import sys
    import time

    import httpx
    from playwright.sync_api import sync_playwright

    port = free_port()
    env = {
        **os.environ,
        "TLFD_DATA_DIR": str(tmp_path / "data"),
        "TLFD_BRIDGE_PORT": str(free_port()),
        "TLFD_VISER_PORT": str(free_port()),
        "TLFD_ADMIN_PASSWORD": "view-password",
    }
    env.pop("DATABASE_URL", None)
    proc = subprocess.Popen(
        [sys.executable, "-m", "backend.cli", "demo", "--host", "127.0.0.1", "--port", str(port)],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    base = f"http://127.0.0.1:{port}"

    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            try:
                httpx.get(f"{base}/api/v1/health", timeout=2)
                break
            except httpx.HTTPError:
                time.sleep(0.3)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(f"{base}/login?next=/console")
            page.fill("#login-user", "admin")
            page.fill("#login-password", "view-password")
            page.keyboard.press("Enter")
            page.wait_for_url(f"{base}/console*")
            # The demo learned its model before serving: its skills are there to choose.
            page.wait_for_selector("#cs-skills input", timeout=10_000)
            page.fill("#cs-participant", "P01")
            page.check("#cs-sim")
            page.fill("#cs-window", "2")
            page.click("#cs-start")
            page.wait_for_url("**/console?live=*", timeout=30_000)
            page.wait_for_selector(".conn.open")
            wait_for_suggestion(page, 30.0)
            page.wait_for_function("window.tlfdConsole.state.robot?.connected === true")
            assert page.locator(".robot-badge").inner_text() == "robot ● on"
            assert not page.locator("#cs-robot-banner").is_visible()
            page.keyboard.press("Enter")  # accept: the robot performs the behavior
            page.wait_for_function("window.tlfdConsole.state.decisions.length >= 1")
            st = wait_for_suggestion(page, 30.0)
            assert st["last_action"] is not None and not st["last_action"].get("robot_error")
            page.locator(".robot-view summary").click()
            frame = page.frame_locator("iframe.robot-view-frame")
            frame.locator("canvas").first.wait_for(timeout=30_000)  # viser's three.js scene
            frame.get_by_text("/nao", exact=True).wait_for(timeout=20_000)  # the scene tree
            # The NAO is drawn in the panel (its orange shoulders and hands; software WebGL
            # takes a few seconds after the scene tree).
            panel = page.locator("iframe.robot-view-frame")
            deadline = time.monotonic() + 40
            while (n_orange := _orange_pixels(panel.screenshot())) < 50:
                assert time.monotonic() < deadline, f"no robot drawn ({n_orange} orange pixels)"
                page.wait_for_timeout(1000)
            shot = os.environ.get("TLFD_CONSOLE_SCREENSHOT")
            if shot:  # the README's picture: a pending suggestion, its evidence, the robot
                view = next(f for f in page.frames if "/robot-view" in f.url)
                # viser's notice that WebGL runs in software (headless Chromium) is not news
                view.add_style_tag(content=".mantine-Notifications-root { display: none }")
                page.wait_for_timeout(500)
                page.screenshot(path=shot, full_page=True)
            browser.close()
    finally:
        os.kill(proc.pid, signal.SIGTERM)
        proc.wait(timeout=20)
