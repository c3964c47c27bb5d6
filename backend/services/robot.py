"""The backend's link to the robot bridge (``robot_bridge``, protocol ``tlfd.bridge/1``).

One :class:`RobotLink` per service process (``app.state.robot``) keeps a reconnecting
:class:`~robot_bridge.client.BridgeClient` to the bridge at ``Settings.bridge_url``. Every call
has a timeout, and a bridge that is not running raises :class:`RobotUnavailableError` with a
message the console shows: the robot never hangs a request.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

from backend.config import Settings
from robot_bridge.client import BridgeClient, BridgeCommandError, BridgeError


class RobotUnavailableError(RuntimeError):
    """The bridge is not running or not answering (the console says so and goes on recording)."""


class RobotCommandError(ValueError):
    """The bridge refused a command (robot latched after a stop, bad data, ...)."""


@dataclass
class RobotStatus:
    connected: bool
    status: str
    detail: str
    robot: str | None
    view_url: str | None
    mode: str | None
    reconnects: int


class RobotLink:
    """Async facade over the bridge client, with the calls the console and the pages need."""

    def __init__(self, settings: Settings) -> None:
        self._client = BridgeClient(settings.bridge_url, timeout_s=settings.bridge_timeout_s)

    async def start(self) -> None:
        await self._client.start()

    async def close(self) -> None:
        await self._client.close()

    def _require(self) -> None:
        if not self._client.connected:
            raise RobotUnavailableError(
                f"the robot bridge is not connected ({self._client.status}: {self._client.status_detail or 'not started'}); "
                "start it with `tlfd bridge` (tlfd demo starts one)"
            )

    async def _guard(self, coro: Any) -> Any:
        try:
            return await coro
        except BridgeCommandError as exc:
            raise RobotCommandError(f"the robot refused: {exc.code}: {exc.detail}") from exc
        except BridgeError as exc:
            raise RobotUnavailableError(f"the robot bridge did not answer: {exc}") from exc

    async def perform_action(
        self,
        *,
        joints: list[list[float | None] | None] | None,
        rate_hz: float,
        phrase: str | None,
        label: str,
    ) -> dict[str, Any]:
        """Perform one action (its joint trajectory and phrase); returns once the robot started it."""
        self._require()
        report = await self._guard(
            self._client.perform(
                label, frames=joints, rate_hz=rate_hz, speech=[phrase] if phrase else []
            )
        )
        return report.model_dump()

    async def perform_trial(
        self,
        *,
        joints: list[list[float | None] | None],
        rate_hz: float,
        speech: list[tuple[str, float]],
        label: str,
    ) -> dict[str, Any]:
        """Replay a whole trial: one joint stream and its utterances at their offsets (seconds)."""
        self._require()
        report = await self._guard(
            self._client.perform(label, frames=joints, rate_hz=rate_hz, speech=speech)
        )
        return report.model_dump()

    async def follow_frame(
        self, *, frame: list[float | None] | None, t_s: float, who: str = "wizard"
    ) -> None:
        """Teleoperation: one live frame (fire-and-forget; silently dropped while disconnected)."""
        if self._client.connected:
            with contextlib.suppress(BridgeError):
                await self._client.follow(frame, t_s=t_s, who=who)

    async def stop(self) -> None:
        self._require()
        await self._guard(self._client.stop(reason="emergency stop from the console"))

    async def resume(self) -> None:
        self._require()
        await self._guard(self._client.resume())

    def status(self) -> RobotStatus:
        c = self._client
        welcome = c.welcome
        return RobotStatus(
            connected=c.connected,
            status=c.status,
            detail=c.status_detail,
            robot=welcome.robot if welcome else None,
            view_url=welcome.viser_url if welcome else None,
            mode=c.last_state.mode if c.last_state is not None else None,
            reconnects=c.reconnects,
        )


def _die_with_parent() -> None:
    # Linux: the bridge gets SIGTERM when the service process dies, however it dies.
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def start_bridge_process(settings: Settings, *, wait_s: float = 30.0) -> subprocess.Popen[str]:
    """Start the simulated NAO bridge as a child process (for `tlfd demo`) and wait until it is ready."""
    cmd = [
        sys.executable, "-m", "robot_bridge", "--port", str(settings.bridge_port),
        "--viser-port", str(settings.viser_port), "--robot", settings.robot,
    ]  # fmt: skip
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, text=True, start_new_session=True, preexec_fn=_die_with_parent
    )
    deadline = time.monotonic() + wait_s
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            if proc.poll() is not None:
                raise RobotUnavailableError(
                    f"the robot bridge exited with status {proc.returncode}"
                )
            continue
        if line.startswith("tlfd-bridge ready"):
            # Keep draining its output so a chatty bridge never blocks on a full pipe.
            threading.Thread(target=proc.stdout.read, daemon=True).start()
            return proc
    stop_bridge_process(proc)
    raise RobotUnavailableError(f"the robot bridge did not start within {wait_s:g} s")


def stop_bridge_process(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
