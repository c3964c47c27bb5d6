"""The Console page in headless Chromium (Playwright) against a real server on 127.0.0.1:
a whole assisted session with the simulated participant, run from the keyboard (N, Enter, a
number key, Esc, R), a dropped WebSocket and a page reload on the way; then the recorded
session and the decisions over the API. (The README's picture of the console, with the robot
connected, comes from tests/test_robot_view.py.)"""

from __future__ import annotations

import contextlib
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from backend.config import Settings
from backend.demonstrations import parse_bundle
from backend.live.sandbox import store_sandbox
from tests.conftest import make_user
from tests.servers import (
    CHROMIUM,
    CHROMIUM_ARGS,
    console_state,
    free_port,
    require_chromium,
    serve,
    wait_for_suggestion,
)

pytestmark = pytest.mark.browser

SCREENSHOT = Path(tempfile.gettempdir()) / "tlfd-console.png"  # the console mid-session


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """The sandbox store (simulated sessions + their annotated model), a wizard, and uvicorn
    serving it on 127.0.0.1 (no robot bridge: the console must say so and still record)."""
    require_chromium()
    tmp = tmp_path_factory.mktemp("console-browser")
    settings = Settings(data_dir=tmp / "data", database_url=f"sqlite:///{tmp / 'store.db'}")
    model_id = store_sandbox(settings)
    token = make_user(settings, "wendy", "wizard")
    # nothing listens on that bridge port: the robot is "down"
    with serve(settings, env={"TLFD_BRIDGE_PORT": str(free_port())}) as base:
        api = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=30)
        yield {"base": base, "api": api, "model": model_id}
        api.close()


def _decided(page: Any, n: int) -> None:
    page.wait_for_function(f"window.tlfdConsole.state.decisions.length >= {n}", timeout=10_000)


def _signed_in_console(p: Any, base: str) -> tuple[Any, Any, list[str]]:
    """Chromium on the console page, signed in as the wizard, its skills loaded: (browser,
    page, the page's uncaught errors as they happen)."""
    browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{base}/login?next=/console")
    page.fill("#login-user", "wendy")
    page.fill("#login-password", "password-wendy")
    page.keyboard.press("Enter")
    page.wait_for_selector("#cs-skills input")  # the model's skills have loaded
    return browser, page, errors


def test_console_session_keyboard_only(server: dict[str, Any]) -> None:
    from playwright.sync_api import TimeoutError as PlaywrightTimeout
    from playwright.sync_api import sync_playwright

    base, api = server["base"], server["api"]
    with sync_playwright() as p:
        browser, page, errors = _signed_in_console(p, base)

        # choose participant, model, today's skills; a simulated participant; start
        page.fill("#cs-participant", "P01")
        page.check("#cs-sim")
        page.fill("#cs-window", "2")
        assert page.locator("#cs-skills input:checked").count() == 3
        page.locator("#cs-start").focus()
        page.keyboard.press("Enter")
        page.wait_for_url("**/console?live=*", timeout=30_000)
        live_id = int(page.url.rsplit("=", 1)[1])
        page.wait_for_selector(".conn.open")
        # the bridge is not running: said plainly, and the session goes on
        banner = page.locator("#cs-robot-banner")

        page.keyboard.press("n")
        st = wait_for_suggestion(page)
        assert banner.is_visible() and "Robot not connected" in banner.inner_text()
        card = page.locator("#cs-suggestion")
        assert "CERTAIN" in page.locator("#cs-certainty").inner_text()
        assert page.locator("#cs-evidence .neighbor").count() >= 1
        assert page.locator("#cs-evidence .neighbor").first.inner_text().count("Wizard then") == 1
        assert st["pending"]["behavior_name"] in card.inner_text()
        # after the S^D, how the pooled vote read the participant's response, in words
        reading = st["pending"]["response"]
        assert reading is not None and reading["after"] == "opener"
        top = max(reading["roles"], key=reading["roles"].get)
        words = {"consequence": "a right answer", "opener": "a wrong answer", "prompt": "no answer"}
        shown = page.locator("#cs-reading").inner_text()
        assert "Response read as" in shown and words[top] in shown, shown
        assert f"{len(reading['examples'])} demonstrations of" in shown, shown

        # accept with Enter
        page.keyboard.press("Enter")
        _decided(page, 1)

        # override with a number key (alternative 1)
        st = wait_for_suggestion(page)
        alt = st["pending"]["alternatives"][0]
        page.keyboard.press("1")
        _decided(page, 2)
        last = console_state(page)["decisions"][-1]
        assert last["accepted"] is False and last["how"] == "alternative"
        assert last["behavior"] == alt["behavior"]

        # a dropped WebSocket reconnects; the next accept is recorded once
        st = wait_for_suggestion(page)
        page.evaluate("window.tlfdConsole.socket.drop()")
        page.keyboard.press("Enter")  # sent while reconnecting: goes out on reconnect
        page.wait_for_selector(".conn.open")
        _decided(page, 3)

        # a screenshot: a pending suggestion with its evidence
        wait_for_suggestion(page)
        replay = page.locator("#cs-evidence .neighbor button").first
        with contextlib.suppress(
            PlaywrightTimeout
        ):  # only dresses the picture: evidence re-renders
            replay.click(timeout=5000)
            page.wait_for_timeout(600)
        SCREENSHOT.parent.mkdir(exist_ok=True)
        page.screenshot(path=str(SCREENSHOT))

        # a reload resumes the live session, pending suggestion and all
        pending_id = console_state(page)["pending"]["suggestion_id"]
        page.reload()
        page.wait_for_selector(".conn.open")
        page.wait_for_function("window.tlfdConsole.state.decisions.length >= 3")
        assert console_state(page)["pending"]["suggestion_id"] == pending_id

        # emergency stop (Esc), then resume (R)
        page.keyboard.press("Escape")
        page.wait_for_selector(".console.stopped")
        assert api.get(f"/api/v1/live/{live_id}").json()["status"] == "stopped"
        page.keyboard.press("r")
        page.wait_for_function("!document.querySelector('.console.stopped')")
        assert api.get(f"/api/v1/live/{live_id}").json()["status"] == "active"

        # end the session (two presses of the button): the data sheet of the child
        page.click("#cs-end")
        page.click("#cs-end")
        page.wait_for_selector("#cs-datasheet table")
        assert "Export CSV" in page.locator("#cs-datasheet").inner_text()
        assert not errors, errors
        browser.close()

    # what was recorded, over the API
    live = api.get(f"/api/v1/live/{live_id}").json()
    assert live["status"] == "ended" and live["session_id"]
    decisions = api.get(
        f"/api/v1/models/{server['model']}/decisions", params={"live_session_id": live_id}
    ).json()
    assert len(decisions) == 3 and len({d["suggestion_id"] for d in decisions}) == 3
    assert [d["accepted"] for d in decisions] == [True, False, True]
    assert live["state"]["score"]["accepted"] == 2 and live["state"]["score"]["overridden"] == 1
    doc = api.get(f"/api/v1/sessions/{live['session_id']}/bundle").json()
    demo = parse_bundle(doc)
    kinds = [e.type for e in demo.events]
    assert "trial_start" in kinds and "emergency_stop" in kinds and "annotations" not in doc
    assert demo.child_joints.n_frames > 0 and demo.robot_joints.n_frames > 0


def test_console_marks_a_provisional_suggestion(server: dict[str, Any]) -> None:
    """A participant's phrase shows a suggestion at once, marked provisional; once the response
    is over the same suggestion reads final; a reload on the way shows it as it was."""
    from playwright.sync_api import sync_playwright

    base, api = server["base"], server["api"]
    live = api.post("/api/v1/live", json={"participant": "P02", "response_window_s": 10.0}).json()
    lid = live["id"]
    cow = next(s["id"] for s in live["model"]["skills"] if s["name"] == "wh_cow")
    with sync_playwright() as p:
        browser, page, errors = _signed_in_console(p, base)
        page.goto(f"{base}/console?live={lid}")
        page.wait_for_selector(".conn.open")
        r = api.post(
            f"/api/v1/live/{lid}/commands",
            json={"command_id": f"nt-{lid}", "command": {"kind": "new_trial", "skill": cow}},
        )
        assert r.status_code == 200, r.text
        view = api.get(f"/api/v1/live/{lid}").json()
        time.sleep(max(0.0, view["state"]["last_action"]["t_end"] - view["clock_s"]) + 0.1)
        card = page.locator("#cs-suggestion")
        assert "Waiting for the participant" in card.inner_text()

        api.post(f"/api/v1/live/{lid}/stream/participant", json=[{"type": "phrase", "text": "cow"}])
        page.wait_for_selector("#cs-suggestion.provisional", timeout=5000)
        assert "updating as the participant responds" in page.locator("#cs-finality").inner_text()
        shown = console_state(page)["pending"]["suggestion_id"]
        assert card.get_attribute("data-suggestion") == shown
        assert "final ~1 s after they stop" in page.locator("#cs-countdown").inner_text()

        page.reload()  # a reload shows the current suggestion, still provisional
        page.wait_for_selector(".conn.open")
        page.wait_for_selector("#cs-suggestion[data-suggestion]", timeout=5000)
        if console_state(page)["phase"] == "waiting":
            assert "provisional" in card.get_attribute("class").split()
        assert card.get_attribute("data-suggestion") == shown

        page.wait_for_selector("#cs-suggestion.final", timeout=5000)
        assert "FINAL" in page.locator("#cs-finality").inner_text()
        assert card.get_attribute("data-suggestion") == shown  # the same suggestion, now final
        page.keyboard.press("Enter")
        _decided(page, 1)
        assert console_state(page)["decisions"][-1]["suggestion_id"] == shown
        assert not errors, errors
        browser.close()
    api.post(
        f"/api/v1/live/{lid}/commands",
        json={"command_id": f"end-{lid}", "command": {"kind": "end"}},
    )
