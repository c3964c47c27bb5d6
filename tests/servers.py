"""What the browser tests share: Debian's Chromium with the flags this machine needs, a free
loopback port, and the service run by uvicorn on 127.0.0.1 over a prepared store (stopped by
its own PID)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from backend.config import Settings

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    return free_ports(1)[0]


def free_ports(n: int) -> list[int]:
    """``n`` distinct free ports on 127.0.0.1: all bound at once, so none is handed out twice
    (ports asked for one after another can repeat, and two servers then fight over one)."""
    with ExitStack() as stack:
        socks = [stack.enter_context(socket.socket()) for _ in range(n)]
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]


def require_chromium() -> None:
    if not Path(CHROMIUM).exists():
        pytest.skip(f"no Chromium at {CHROMIUM}")
    pytest.importorskip("playwright.sync_api")


@contextmanager
def serve(
    settings: Settings, *, env: dict[str, str] | None = None, wait_s: float = 30.0
) -> Iterator[str]:
    """Run the app over ``settings``' store on a free 127.0.0.1 port; yields its base URL."""
    port = free_port()
    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "uvicorn", "backend.api.main:create_app", "--factory"),
            *("--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"),
        ],
        cwd=ROOT,
        env={
            **os.environ,
            "TLFD_DATA_DIR": str(settings.data_dir),
            "DATABASE_URL": settings.database_url or "",
            "HF_HUB_OFFLINE": "1",
            **(env or {}),
        },
    )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{base}/api/v1/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if proc.poll() is not None:
                pytest.fail(f"the server exited with {proc.returncode}")
            time.sleep(0.1)
        yield base
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def console_state(page: Any) -> dict[str, Any]:
    """The Console page's live state (``window.tlfdConsole.state``)."""
    return page.evaluate("window.tlfdConsole.state")


def wait_for_suggestion(page: Any, timeout_s: float = 25.0) -> dict[str, Any]:
    """Wait for a suggestion on the Console page; start the next trial (N) whenever the last
    one ended. Returns the page's state."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        st = console_state(page)
        if st["pending"] is not None and st["phase"] == "deciding":
            return st
        if st["phase"] == "idle" and st["trial"] is None:
            page.keyboard.press("n")
            page.wait_for_function("window.tlfdConsole.state.trial !== null", timeout=10_000)
        page.wait_for_timeout(100)
    raise AssertionError(f"no suggestion in {timeout_s} s: {console_state(page)['phase']}")
