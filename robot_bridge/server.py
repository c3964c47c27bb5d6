"""The bridge process: a WebSocket server (protocol in ``robot_bridge.protocol``) in front of one
``Robot``, with the viser 3D view beside it.

Start it with ``python -m robot_bridge --port P --viser-port V [--robot sim|nao --nao-url ...]``
or ``serve_bridge(port=P, viser_port=V)``. Both bind 127.0.0.1 only. Once listening the process
prints one line on stdout::

    tlfd-bridge ready ws=ws://127.0.0.1:P viser=http://127.0.0.1:V robot=sim

Watchdog: once a backend has connected, if no message at all arrives for ``watchdog_s``
seconds while the robot is not already stopped, the robot stops (smoothly to rest, latched)
with reason ``watchdog`` and an ``event`` {kind: watchdog}; the backend sends ``resume``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import sys
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import ValidationError
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from robot_bridge import protocol as p
from robot_bridge.robot import (
    Behavior,
    ControlledRobot,
    PerformReport,
    Robot,
    RobotError,
    RobotEvent,
    RobotMode,
    RobotState,
    Utterance,
)

log = logging.getLogger(__name__)

MAX_MESSAGE_BYTES = 32 * 1024 * 1024  # a long trial at 20 Hz is a few MB of JSON
STARTED_WAIT_S = 0.05  # longest a perform's retargeting waits for its first setpoint
PREPARE_WAIT_S = 2.0  # longest a perform waits for its preparation under way


def make_robot(kind: str = "sim", *, nao_url: str | None = None, speak_aloud: bool = True) -> Robot:
    """The robot named by config: ``sim`` (pybullet) or ``nao`` (NAOqi at ``nao_url``)."""
    if kind == "sim":
        from robot_bridge.sim import SimulatedNao

        return SimulatedNao(speak_aloud=speak_aloud)
    if kind == "nao":
        from robot_bridge.nao import NaoRobot

        if not nao_url:
            raise ValueError("--robot nao needs --nao-url (e.g. tcp://192.168.1.10:9559)")
        return NaoRobot(url=nao_url)
    raise ValueError(f"unknown robot kind {kind!r} (expected 'sim' or 'nao')")


def state_message(s: RobotState) -> p.State:
    return p.State(
        t_s=s.t_s,
        mode=s.mode.value,
        joint_names=list(s.joint_names),
        positions_rad=[round(float(x), 5) for x in s.positions_rad],
        commanded_rad=[round(float(x), 5) for x in s.commanded_rad],
        behavior=s.behavior,
        progress=s.progress,
        speaking=s.speaking,
        stopped_reason=s.stopped_reason,
        connected=s.connected,
        realtime_factor=s.realtime_factor,
        control_overruns=s.control_overruns,
        command_to_motion_ms=s.command_to_motion_ms,
        command_to_setpoint_ms=s.command_to_setpoint_ms,
    )


def perform_summary(r: PerformReport) -> p.PerformSummary:
    rt = r.retarget
    return p.PerformSummary(
        behavior=r.behavior,
        duration_s=r.duration_s,
        lead_in_s=r.lead_in_s,
        starts_at_s=r.starts_at_s,
        retarget=p.RetargetSummary(
            n_frames=rt.n_frames,
            n_lost_frames=rt.n_lost_frames,
            n_reach_clamped=rt.n_reach_clamped,
            n_joint_limited=rt.n_joint_limited,
            hand_error_median_m=p.finite_or_none(rt.hand_error_median_m),
            hand_error_p95_m=p.finite_or_none(rt.hand_error_p95_m),
            demonstrator_arm_length_m=rt.scale.arm_length_m,
            scale_to_nao=rt.scale.scale_to_nao,
        ),
    )


def frames_array(frames: list[p.Frame]) -> np.ndarray:
    out = np.full((len(frames), p.N_CHANNELS), np.nan)
    for i, f in enumerate(frames):
        if f is not None:
            out[i] = [np.nan if v is None else v for v in f]
    return out


@dataclass(eq=False)  # hashed by identity: kept in a set
class _Client:
    ws: ServerConnection
    queue: asyncio.Queue[str]


class BridgeServer:
    """Serves one robot to any number of WebSocket clients (normally one: the backend)."""

    def __init__(
        self,
        robot: Robot,
        *,
        watchdog_s: float = 2.0,
        state_hz: float = 20.0,
        viser_url: str | None = None,
        on_participant_frame: Callable[[np.ndarray], None] | None = None,
    ) -> None:
        self.robot = robot
        self.watchdog_s = watchdog_s
        self.state_hz = state_hz
        self.viser_url = viser_url
        self.on_participant_frame = on_participant_frame
        self._clients: set[_Client] = set()
        self._behaviors: dict[str, Behavior] = {}
        self._last_message_s: float | None = None  # None until a backend has talked to us
        self._loop: asyncio.AbstractEventLoop | None = None
        self._last_rate_limited: dict[str, float] = {}
        self._started_waiters: list[asyncio.Future[None]] = []
        # Preparations under way, by behavior name: a perform of one starts moving, then uses
        # the preparation once it is done instead of retargeting a second time.
        self._preparing: dict[str, tuple[Behavior, asyncio.Future[None]]] = {}
        robot.add_listener(self._on_robot_event)

    # --- outgoing ----------------------------------------------------------------------------
    def _broadcast(self, text: str) -> None:
        for c in list(self._clients):
            if c.queue.qsize() > 200:  # a stalled client loses states, not the bridge
                continue
            c.queue.put_nowait(text)

    def _on_robot_event(self, event: RobotEvent) -> None:
        """Called from the robot's control thread."""
        msg = p.Event(
            kind=event.kind, behavior=event.behavior, detail=event.detail, data=event.data
        )
        if self._loop is not None and not self._loop.is_closed():
            with contextlib.suppress(RuntimeError):
                if event.kind == "started":
                    self._loop.call_soon_threadsafe(self._on_started, msg.model_dump_json())
                else:
                    self._loop.call_soon_threadsafe(self._broadcast, msg.model_dump_json())

    def _on_started(self, event_json: str) -> None:
        """A behavior's first setpoint went out: say so with a state now, not up to a state
        period later (accept -> first motion is what the wizard waits for)."""
        self._broadcast(event_json)
        if self._clients:
            self._broadcast(state_message(self.robot.state()).model_dump_json())
        waiters, self._started_waiters = self._started_waiters, []
        for fut in waiters:
            if not fut.done():
                fut.set_result(None)

    async def _sender(self, client: _Client) -> None:
        while True:
            text = await client.queue.get()
            await client.ws.send(text)

    async def _state_pump(self) -> None:
        period = 1.0 / self.state_hz
        while True:
            await asyncio.sleep(period)
            if self._clients:
                self._broadcast(state_message(self.robot.state()).model_dump_json())

    async def _watchdog(self) -> None:
        while True:
            await asyncio.sleep(min(0.1, self.watchdog_s / 4))
            last = self._last_message_s
            if last is None or time.monotonic() - last < self.watchdog_s:
                continue
            mode = self.robot.state().mode
            if mode not in (RobotMode.STOPPED, RobotMode.STOPPING):
                log.warning("watchdog: no message for %.1f s, stopping the robot", self.watchdog_s)
                self.robot.stop(reason="watchdog")
                self._broadcast(
                    p.Event(
                        kind="watchdog",
                        detail=f"no message from the backend for {self.watchdog_s:g} s",
                    ).model_dump_json()
                )
            self._last_message_s = None  # fire once per silence; re-armed by the next message

    # --- incoming ----------------------------------------------------------------------------
    async def _handle(self, msg: Any, received_s: float) -> p.Ack | None:
        if isinstance(msg, p.Follow):
            frame = frames_array([msg.frame])[0]
            if msg.who == "participant":
                if self.on_participant_frame is not None:
                    self.on_participant_frame(frame)
                return None
            t_s = msg.t_s if msg.t_s is not None else time.monotonic()
            try:
                self.robot.follow(frame, t_s=t_s, received_s=received_s)
            except RobotError as exc:
                # A stream gets no acks; report a refusal as an event, at most 1/s per code.
                self._rate_limited_event("error", f"follow refused: {exc}", {"error": exc.code})
            return None
        if isinstance(msg, p.Say):
            try:
                self.robot.say(msg.text)
            except RobotError as exc:
                if msg.id is None:  # fire-and-forget, like a follow frame
                    self._rate_limited_event("error", f"say refused: {exc}", {"error": exc.code})
                    return None
                return p.Ack(id=msg.id, ok=False, error=exc.code, detail=str(exc))
            return None if msg.id is None else p.Ack(id=msg.id, ok=True)
        if isinstance(msg, p.Heartbeat | p.Hello):
            return None
        if isinstance(msg, p.GetState):
            return p.Ack(id=msg.id, ok=True)
        if isinstance(msg, p.Stop):
            self.robot.stop(reason=msg.reason)
            return p.Ack(id=msg.id, ok=True)
        if isinstance(msg, p.Resume):
            self.robot.resume()
            return p.Ack(id=msg.id, ok=True)
        if isinstance(msg, p.Perform):
            return await self._perform(msg, received_s)
        return p.Ack(
            id=getattr(msg, "id", None), ok=False, error="bad_request", detail="unhandled message"
        )

    def _rate_limited_event(self, kind: str, detail: str, data: dict[str, Any]) -> None:
        key = f"{kind}:{data.get('error')}"
        now = time.monotonic()
        if now - self._last_rate_limited.get(key, -1e9) >= 1.0:
            self._last_rate_limited[key] = now
            self._broadcast(p.Event(kind=kind, detail=detail, data=data).model_dump_json())

    def _keep_behavior(self, msg: p.Perform | p.Prepare) -> Behavior:
        joints = msg.joints
        behavior = Behavior(
            name=msg.behavior,
            frames=frames_array(joints.frames)
            if joints is not None
            else np.zeros((0, p.N_CHANNELS)),
            rate_hz=joints.rate_hz if joints is not None else 20.0,
            speech=tuple(Utterance(text=s.text, start_s=s.start_s) for s in msg.speech),
        )
        self._behaviors[msg.behavior] = behavior
        return behavior

    def _register_preparation(self, msg: p.Prepare) -> tuple[Behavior, asyncio.Future[None]]:
        """Known at once (a perform right behind the prepare finds it), retargeted later."""
        behavior = self._keep_behavior(msg)
        done: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._preparing[msg.behavior] = (behavior, done)
        return behavior, done

    async def _prepare(
        self, msg: p.Prepare, behavior: Behavior, done: asyncio.Future[None]
    ) -> p.Ack | None:
        try:
            if not isinstance(self.robot, ControlledRobot):
                return None if msg.id is None else p.Ack(id=msg.id, ok=True)
            # Off the loop: the retargeting takes tens of ms, streams keep flowing.
            await asyncio.to_thread(self.robot.prepare, behavior)
        except RobotError as exc:
            if msg.id is None:
                self._rate_limited_event("error", f"prepare refused: {exc}", {"error": exc.code})
                return None
            return p.Ack(id=msg.id, ok=False, error=exc.code, detail=str(exc))
        finally:
            self._end_preparation(msg.behavior, done)
        return None if msg.id is None else p.Ack(id=msg.id, ok=True)

    def _end_preparation(self, name: str, done: asyncio.Future[None]) -> None:
        if self._preparing.get(name, (None, None))[1] is done:
            del self._preparing[name]
        if not done.done():
            done.set_result(None)

    def _preparation_under_way(self, behavior: Behavior) -> asyncio.Future[None] | None:
        inflight = self._preparing.get(behavior.name)
        if inflight is None:
            return None
        prepared, done = inflight
        same = prepared.rate_hz == behavior.rate_hz and np.array_equal(
            prepared.frames, behavior.frames, equal_nan=True
        )
        return done if same else None

    async def _perform(self, msg: p.Perform, received_s: float) -> p.Ack:
        if msg.joints is None and not msg.speech:
            behavior = self._behaviors.get(msg.behavior)
            if behavior is None:
                return p.Ack(
                    id=msg.id, ok=False, error="unknown_behavior",
                    detail=f"behavior {msg.behavior!r} unknown: send its joints and/or speech",
                )  # fmt: skip
        else:
            behavior = self._keep_behavior(msg)
        try:
            # Retargeting a long trial takes a while: keep the loop serving streams meanwhile.
            if isinstance(self.robot, ControlledRobot):
                # Start moving now, on the loop; retarget the whole (possibly long) trial in a
                # worker thread so the loop keeps serving streams and heartbeats meanwhile.
                inflight = self._preparation_under_way(behavior)
                started = asyncio.get_running_loop().create_future()
                self._started_waiters.append(started)
                try:
                    starting = self.robot.begin_perform(behavior, received_s=received_s)
                    if starting.prepared is None:
                        # Retarget once the first setpoint is out: the worker would hold the
                        # GIL the control thread needs for that tick.
                        with contextlib.suppress(TimeoutError):
                            await asyncio.wait_for(asyncio.shield(started), STARTED_WAIT_S)
                finally:
                    with contextlib.suppress(ValueError):
                        self._started_waiters.remove(started)
                if inflight is not None and starting.prepared is None:
                    # Its preparation (an accept right after the suggestion) finishes sooner
                    # than a second retargeting; the robot is on its way to the first pose.
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(asyncio.shield(inflight), PREPARE_WAIT_S)
                if starting.prepared is not None:  # retargeted already: nothing slow left
                    report = self.robot.finish_perform(starting)
                else:
                    report = await asyncio.to_thread(self.robot.finish_perform, starting)
            else:
                report = await asyncio.to_thread(
                    self.robot.perform, behavior, received_s=received_s
                )
        except RobotError as exc:
            return p.Ack(id=msg.id, ok=False, error=exc.code, detail=str(exc))
        return p.Ack(id=msg.id, ok=True, report=perform_summary(report))

    async def handler(self, ws: ServerConnection) -> None:
        client = _Client(ws=ws, queue=asyncio.Queue())
        background: set[asyncio.Task[None]] = set()
        self._clients.add(client)
        sender = asyncio.create_task(self._sender(client))
        welcome = p.Welcome(
            robot=getattr(self.robot, "kind", "robot"),
            joint_names=list(self.robot.state().joint_names),
            viser_url=self.viser_url,
            watchdog_s=self.watchdog_s,
        )
        client.queue.put_nowait(welcome.model_dump_json())
        try:
            async for raw in ws:
                received_s = time.perf_counter()  # latency is measured from here
                self._last_message_s = time.monotonic()
                try:
                    msg = p.CLIENT_MESSAGE.validate_json(raw)
                except ValidationError as exc:
                    err = exc.errors()[0]
                    where = ".".join(str(x) for x in err.get("loc", ()))
                    client.queue.put_nowait(
                        p.Ack(
                            id=_peek_id(raw),
                            ok=False,
                            error="bad_request",
                            detail=f"{where}: {err.get('msg')}",
                        ).model_dump_json()
                    )
                    continue
                if isinstance(msg, p.Prepare):
                    # Beside the connection's other messages: a perform arriving meanwhile (an
                    # accept right after the suggestion) must not queue behind the retargeting.
                    behavior, done = self._register_preparation(msg)
                    task = asyncio.create_task(
                        self._answer(client, msg, received_s, self._prepare(msg, behavior, done))
                    )
                    background.add(task)
                    task.add_done_callback(background.discard)

                    def ended(  # a def: mypy cannot infer a lambda with default arguments
                        _: asyncio.Task[None],
                        name: str = msg.behavior,
                        done: asyncio.Future[None] = done,
                    ) -> None:
                        self._end_preparation(name, done)

                    # Even if cancelled before it ran, nothing may wait on it any longer.
                    task.add_done_callback(ended)
                    continue
                await self._answer(client, msg, received_s)
        except ConnectionClosed:
            pass
        finally:
            self._clients.discard(client)
            sender.cancel()
            for task in background:
                task.cancel()

    async def _answer(
        self,
        client: _Client,
        msg: Any,
        received_s: float,
        handling: Coroutine[Any, Any, p.Ack | None] | None = None,
    ) -> None:
        try:
            ack = await (handling if handling is not None else self._handle(msg, received_s))
        except Exception as exc:  # never let one bad command kill the connection
            log.exception("command failed")
            ack = p.Ack(id=getattr(msg, "id", None), ok=False, error="internal", detail=str(exc))
        if ack is not None:
            client.queue.put_nowait(ack.model_dump_json())
            if isinstance(msg, p.GetState):
                client.queue.put_nowait(state_message(self.robot.state()).model_dump_json())

    async def run(
        self, *, host: str, port: int, ready: Callable[[int], None] | None = None
    ) -> None:
        self._loop = asyncio.get_running_loop()
        async with serve(
            self.handler, host, port, max_size=MAX_MESSAGE_BYTES, compression=None
        ) as server:
            bound = next(iter(server.sockets)).getsockname()[1]
            tasks = [asyncio.create_task(self._state_pump()), asyncio.create_task(self._watchdog())]
            if ready is not None:
                ready(bound)
            try:
                await asyncio.Future()  # until cancelled
            finally:
                for t in tasks:
                    t.cancel()


def _peek_id(raw: str | bytes) -> str | None:
    import json

    with contextlib.suppress(Exception):
        doc = json.loads(raw)
        if isinstance(doc, dict) and isinstance(doc.get("id"), str):
            return doc["id"]
    return None


async def run_bridge(
    *,
    host: str = "127.0.0.1",
    port: int,
    viser_port: int | None,
    robot: str = "sim",
    nao_url: str | None = None,
    watchdog_s: float = 2.0,
    state_hz: float = 20.0,
    speak_aloud: bool = True,
    ready: Callable[[int, int | None], None] | None = None,
) -> None:
    """Run the bridge until cancelled (see ``serve_bridge``)."""
    if host not in ("127.0.0.1", "localhost", "::1"):
        raise ValueError("the bridge binds the loopback interface only")
    the_robot = make_robot(robot, nao_url=nao_url, speak_aloud=speak_aloud)
    the_robot.connect()
    view = None
    viser_url = None
    try:
        if viser_port is not None:
            from robot_bridge.viewer import SceneView

            view = SceneView(robot=the_robot, host=host, port=viser_port)
            viser_url = f"http://{host}:{view.port}"
        server = BridgeServer(
            the_robot,
            watchdog_s=watchdog_s,
            state_hz=state_hz,
            viser_url=viser_url,
            on_participant_frame=view.show_participant if view is not None else None,
        )
        await server.run(
            host=host,
            port=port,
            ready=(lambda bound: ready(bound, view.port if view is not None else None))
            if ready
            else None,
        )
    finally:
        if view is not None:
            view.close()
        the_robot.disconnect()


def serve_bridge(
    *,
    host: str = "127.0.0.1",
    port: int,
    viser_port: int | None,
    robot: str = "sim",
    nao_url: str | None = None,
    watchdog_s: float = 2.0,
    state_hz: float = 20.0,
    speak_aloud: bool = True,
) -> None:
    """Run the bridge in this process until SIGINT/SIGTERM. ``port=0`` picks a free port (the
    ready line on stdout names it)."""

    def ready(ws_port: int, v_port: int | None) -> None:
        viser = f"http://{host}:{v_port}" if v_port is not None else "none"
        print(f"tlfd-bridge ready ws=ws://{host}:{ws_port} viser={viser} robot={robot}", flush=True)

    async def main() -> None:
        task = asyncio.create_task(
            run_bridge(
                host=host, port=port, viser_port=viser_port, robot=robot, nao_url=nao_url,
                watchdog_s=watchdog_s, state_hz=state_hz, speak_aloud=speak_aloud, ready=ready,
            )
        )  # fmt: skip
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError):
                loop.add_signal_handler(sig, task.cancel)
        with contextlib.suppress(asyncio.CancelledError):
            await task

    asyncio.run(main())
    sys.stdout.flush()
