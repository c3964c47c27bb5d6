"""``BridgeClient``: the backend's asyncio client for the bridge protocol (``robot_bridge.protocol``).

It keeps one WebSocket open, reconnecting with exponential backoff when the bridge goes away,
sends a heartbeat so the bridge's watchdog stays quiet, and puts a timeout on every call, so a
dead or hung bridge never blocks the caller: commands raise ``BridgeUnavailable`` (not
connected) or ``BridgeTimeout`` (no answer in time); refusals raise ``BridgeCommandError``
with the protocol's error code.

    client = BridgeClient("ws://127.0.0.1:8765", on_event=print)
    await client.start()
    await client.wait_connected(timeout_s=5)
    report = await client.perform("sd/wave", frames=frames, rate_hz=20.0, speech=[("hello", 0.0)])
    await client.follow(frame)               # live teleoperation, no round trip
    await client.say("how am i feeling")     # live speech beside the motion, no round trip
    await client.stop(); await client.resume()
    await client.close()
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import time
from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np
from pydantic import ValidationError
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from robot_bridge import protocol as p

log = logging.getLogger(__name__)


class BridgeError(RuntimeError):
    """Base of the client's errors."""


class BridgeUnavailable(BridgeError):
    """The bridge is not connected (down, restarting, or never started)."""


class BridgeTimeout(BridgeError):
    """The bridge did not answer in time."""


class BridgeCommandError(BridgeError):
    """The bridge refused a command; ``code`` is the protocol error code."""

    def __init__(self, code: str, detail: str) -> None:
        self.code = code
        self.detail = detail
        super().__init__(f"{code}: {detail}")


def _frame_json(frame: Sequence[float | None] | np.ndarray | None) -> p.Frame:
    if frame is None:
        return None
    vals = [float(v) for v in np.asarray(frame, dtype=np.float64).reshape(-1)]
    if all(math.isnan(v) for v in vals):
        return None
    return [None if not math.isfinite(v) else v for v in vals]


def _joint_frames(
    frames: np.ndarray | Sequence[Sequence[float | None] | None] | None,
    *,
    rate_hz: float,
    t0: float,
) -> p.JointFrames | None:
    if frames is None:
        return None
    return p.JointFrames(t0=t0, rate_hz=rate_hz, frames=[_frame_json(f) for f in frames])


def _utterances(speech: Sequence[tuple[str, float]] | Sequence[str]) -> list[p.Speech]:
    return [
        p.Speech(text=s, start_s=0.0) if isinstance(s, str) else p.Speech(text=s[0], start_s=s[1])
        for s in speech
    ]


class BridgeClient:
    """Reconnecting client. ``status`` is ``connecting`` / ``connected`` / ``disconnected``."""

    def __init__(
        self,
        url: str = "ws://127.0.0.1:8765",
        *,
        timeout_s: float = 3.0,
        heartbeat_s: float = 0.5,
        backoff_initial_s: float = 0.2,
        backoff_max_s: float = 5.0,
        on_state: Callable[[p.State], None] | None = None,
        on_event: Callable[[p.Event], None] | None = None,
        on_status: Callable[[str, str], None] | None = None,
    ) -> None:
        self.url = url
        self.timeout_s = timeout_s
        self.heartbeat_s = heartbeat_s
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.on_state = on_state
        self.on_event = on_event
        self.on_status = on_status
        self.status = "disconnected"
        self.status_detail = ""
        self.welcome: p.Welcome | None = None
        self.last_state: p.State | None = None
        self.reconnects = 0
        self._ws: ClientConnection | None = None
        self._connected = asyncio.Event()
        self._pending: dict[str, asyncio.Future[p.Ack]] = {}
        self._ids = itertools.count(1)
        self._task: asyncio.Task[None] | None = None
        self._closing = False

    # --- lifecycle ---------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    async def start(self) -> None:
        """Start connecting in the background (returns at once)."""
        if self._task is None:
            self._closing = False
            self._task = asyncio.create_task(self._run(), name="bridge-client")

    async def wait_connected(self, *, timeout_s: float | None = None) -> None:
        try:
            await asyncio.wait_for(self._connected.wait(), timeout_s or self.timeout_s)
        except TimeoutError as exc:
            raise BridgeUnavailable(
                f"bridge at {self.url} not reachable: {self.status_detail}"
            ) from exc

    async def close(self) -> None:
        self._closing = True
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task
            self._task = None
        self._set_status("disconnected", "closed")

    async def __aenter__(self) -> BridgeClient:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    def _set_status(self, status: str, detail: str) -> None:
        if status == self.status and detail == self.status_detail:
            return
        self.status, self.status_detail = status, detail
        if self.on_status is not None:
            try:
                self.on_status(status, detail)
            except Exception:
                log.exception("on_status callback failed")

    async def _run(self) -> None:
        backoff = self.backoff_initial_s
        while not self._closing:
            self._set_status("connecting", self.status_detail)
            try:
                async with connect(
                    self.url, open_timeout=self.timeout_s, max_size=None, compression=None,
                    ping_interval=None,
                ) as ws:  # fmt: skip
                    self._ws = ws
                    backoff = self.backoff_initial_s
                    await self._session(ws)
            except asyncio.CancelledError:
                raise
            except (OSError, ConnectionClosed, TimeoutError) as exc:
                self._set_status("disconnected", f"{type(exc).__name__}: {exc}")
            except Exception as exc:
                log.exception("bridge client session failed")
                self._set_status("disconnected", f"{type(exc).__name__}: {exc}")
            finally:
                self._ws = None
                self._connected.clear()
                for fut in self._pending.values():
                    if not fut.done():
                        fut.set_exception(BridgeUnavailable("bridge connection lost"))
                self._pending.clear()
            if self._closing:
                break
            self.reconnects += 1
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, self.backoff_max_s)

    async def _session(self, ws: ClientConnection) -> None:
        await ws.send(p.Hello().model_dump_json())
        heart = asyncio.create_task(self._heartbeat(ws))
        try:
            async for raw in ws:
                try:
                    msg = p.SERVER_MESSAGE.validate_json(raw)
                except ValidationError:  # a newer bridge's message: skip it, keep the link
                    log.warning("unrecognised bridge message: %.200s", raw)
                    continue
                if isinstance(msg, p.Welcome):
                    self.welcome = msg
                    self._connected.set()
                    self._set_status("connected", f"{msg.robot} at {self.url}")
                elif isinstance(msg, p.Ack):
                    fut = self._pending.pop(msg.id or "", None)
                    if fut is not None and not fut.done():
                        fut.set_result(msg)
                elif isinstance(msg, p.State):
                    self.last_state = msg
                    self._callback(self.on_state, msg)
                elif isinstance(msg, p.Event):
                    self._callback(self.on_event, msg)
            self._set_status("disconnected", "bridge closed the connection")
        finally:
            heart.cancel()

    @staticmethod
    def _callback(fn: Callable[[Any], None] | None, msg: Any) -> None:
        if fn is None:
            return
        try:
            fn(msg)
        except Exception:  # the caller's bug must not drop the bridge link
            log.exception("bridge client callback failed")

    async def _heartbeat(self, ws: ClientConnection) -> None:
        with contextlib.suppress(ConnectionClosed):
            while True:
                await ws.send(p.Heartbeat(t_s=time.monotonic()).model_dump_json())
                await asyncio.sleep(self.heartbeat_s)

    # --- calls -------------------------------------------------------------------------------
    async def _send(self, msg: p._Message) -> None:
        ws = self._ws
        if ws is None or not self._connected.is_set():
            raise BridgeUnavailable(f"bridge not connected ({self.status}: {self.status_detail})")
        try:
            # A timeout scope, not wait_for: no extra task, the message leaves in this step.
            async with asyncio.timeout(self.timeout_s):
                await ws.send(msg.model_dump_json())
        except ConnectionClosed as exc:
            raise BridgeUnavailable("bridge connection lost") from exc
        except TimeoutError as exc:
            raise BridgeTimeout("sending to the bridge timed out") from exc

    async def _call(self, msg: Any, *, timeout_s: float | None) -> p.Ack:
        msg.id = f"c{next(self._ids)}"
        fut: asyncio.Future[p.Ack] = asyncio.get_running_loop().create_future()
        self._pending[msg.id] = fut
        try:
            await self._send(msg)
            ack = await asyncio.wait_for(fut, timeout_s or self.timeout_s)
        except TimeoutError as exc:
            raise BridgeTimeout(
                f"no answer to {msg.type} within {timeout_s or self.timeout_s:g} s"
            ) from exc
        finally:
            self._pending.pop(msg.id, None)
        if not ack.ok:
            raise BridgeCommandError(ack.error or "error", ack.detail)
        return ack

    async def perform(
        self,
        behavior: str,
        *,
        frames: np.ndarray | Sequence[Sequence[float | None] | None] | None = None,
        rate_hz: float = 20.0,
        t0: float = 0.0,
        speech: Sequence[tuple[str, float]] | Sequence[str] = (),
        timeout_s: float | None = None,
    ) -> p.PerformSummary:
        """Perform a behavior: ``frames`` ``(n, 12)`` (NaN/None = lost) and/or ``speech``
        (texts, or ``(text, start_s)`` pairs). With neither, replays a behavior the bridge has
        already been sent under this name. Returns once the robot has started it."""
        msg = p.Perform(
            id="",
            behavior=behavior,
            joints=_joint_frames(frames, rate_hz=rate_hz, t0=t0),
            speech=_utterances(speech),
        )
        # Retargeting a whole trial takes longer than a plain command.
        ack = await self._call(msg, timeout_s=timeout_s or max(self.timeout_s, 10.0))
        assert ack.report is not None
        return ack.report

    async def prepare(
        self,
        behavior: str,
        *,
        frames: np.ndarray | Sequence[Sequence[float | None] | None] | None = None,
        rate_hz: float = 20.0,
        speech: Sequence[tuple[str, float]] | Sequence[str] = (),
        wait: bool = False,
        timeout_s: float | None = None,
    ) -> None:
        """Have the bridge retarget a behavior ahead of its ``perform`` with the same name and
        data, which then starts at once. ``wait``: until it is ready (refusals raise);
        otherwise fire-and-forget."""
        msg = p.Prepare(
            behavior=behavior,
            joints=_joint_frames(frames, rate_hz=rate_hz, t0=0.0),
            speech=_utterances(speech),
        )
        if wait:
            await self._call(msg, timeout_s=timeout_s or max(self.timeout_s, 10.0))
        else:
            await self._send(msg)

    async def follow(
        self,
        frame: np.ndarray | Sequence[float | None] | None,
        *,
        t_s: float | None = None,
        who: Literal["wizard", "participant"] = "wizard",
    ) -> None:
        """Send one live frame (fire-and-forget)."""
        await self._send(
            p.Follow(
                t_s=t_s if t_s is not None else time.monotonic(), frame=_frame_json(frame), who=who
            )
        )

    async def say(self, text: str, *, wait: bool = False, timeout_s: float | None = None) -> None:
        """Say ``text`` now, the motion untouched (live speech). ``wait``: until the bridge has
        taken it (refusals raise); otherwise fire-and-forget, like ``follow``."""
        if wait:
            await self._call(p.Say(text=text), timeout_s=timeout_s)
        else:
            await self._send(p.Say(text=text))

    async def stop(self, *, reason: str = "requested", timeout_s: float | None = None) -> None:
        await self._call(p.Stop(reason=reason), timeout_s=timeout_s)

    async def resume(self, *, timeout_s: float | None = None) -> None:
        await self._call(p.Resume(), timeout_s=timeout_s)

    async def state(self, *, timeout_s: float | None = None) -> p.State:
        """A fresh state (the bridge answers ``get_state`` with an ack, then a state)."""
        before = self.last_state
        await self._call(p.GetState(), timeout_s=timeout_s)
        deadline = time.monotonic() + (timeout_s or self.timeout_s)
        while self.last_state is before and time.monotonic() < deadline:
            await asyncio.sleep(0.005)
        if self.last_state is None:
            raise BridgeTimeout("no state received")
        return self.last_state
