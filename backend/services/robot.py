"""The backend's link to the robot bridge (``robot_bridge``, protocol ``tlfd.bridge/1``).

One :class:`RobotLink` per service process (``app.state.robot``) keeps a reconnecting
:class:`~robot_bridge.client.BridgeClient` to the bridge at ``Settings.bridge_url``. Every call
has a timeout, and a bridge that is not running raises :class:`RobotUnavailableError` with a
message the console shows: the robot never hangs a request.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any, Literal

from backend.config import Settings
from robot_bridge.client import BridgeClient, BridgeCommandError, BridgeError
from robot_bridge.process import BridgeProcess
from robot_bridge.process import start_bridge_process as start_robot_bridge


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

    async def prepare_action(
        self,
        *,
        joints: list[list[float | None] | None] | None,
        rate_hz: float,
        phrase: str | None,
        label: str,
    ) -> None:
        """Have the bridge retarget an action ahead of its ``perform_action`` with the same
        arguments (a suggestion before its accept), which then starts without retargeting.
        Fire-and-forget: silently dropped while disconnected (the perform still works)."""
        if self._client.connected:
            with contextlib.suppress(BridgeError):
                await self._client.prepare(
                    label, frames=joints, rate_hz=rate_hz, speech=[phrase] if phrase else []
                )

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
        self,
        *,
        frame: list[float | None] | None,
        t_s: float,
        who: Literal["wizard", "participant"] = "wizard",
    ) -> None:
        """Teleoperation: one live frame (fire-and-forget; silently dropped while disconnected)."""
        if self._client.connected:
            with contextlib.suppress(BridgeError):
                await self._client.follow(frame, t_s=t_s, who=who)

    async def say_phrase(self, *, text: str) -> None:
        """Teleoperation: say the wizard's phrase now, beside the live motion (fire-and-forget;
        silently dropped while disconnected, like ``follow_frame``)."""
        if self._client.connected:
            with contextlib.suppress(BridgeError):
                await self._client.say(text)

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


def start_bridge_process(settings: Settings) -> BridgeProcess:
    """Start the configured robot bridge as a child of the service (for `tlfd demo`)."""
    try:
        return start_robot_bridge(
            port=settings.bridge_port,
            viser_port=settings.viser_port,
            robot=settings.robot,
            die_with_parent=True,
        )
    except RuntimeError as exc:
        raise RobotUnavailableError(f"the robot bridge did not start: {exc}") from exc


def stop_bridge_process(bridge: BridgeProcess) -> None:
    bridge.stop()
