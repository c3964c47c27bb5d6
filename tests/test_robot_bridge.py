"""The simulated NAO and the bridge: real pybullet stepping, the protocol over a real WebSocket to a
bridge child process, safety (limits, stop, watchdog), bad input, crash and reconnect."""

from __future__ import annotations

import asyncio
import json
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from websockets.asyncio.client import connect

from robot_bridge import kinematics as kin
from robot_bridge import protocol as p
from robot_bridge.client import BridgeClient, BridgeCommandError, BridgeUnavailable
from robot_bridge.motion import JointTrajectory, MotionLimiter, MotionLimits
from robot_bridge.process import BridgeProcess, start_bridge_process
from robot_bridge.retarget import retarget_trajectory
from robot_bridge.robot import Behavior, RobotError, RobotEvent, RobotMode, Utterance
from robot_bridge.sim import SimulatedNao

REPO = Path(__file__).resolve().parents[1]
from tests.shared_data import MSR_PATH  # noqa: E402


def _gesture(label: str) -> np.ndarray:
    doc = json.loads(MSR_PATH.read_text())
    return np.array(
        next(g["frames"] for g in doc["gestures"] if g["label"] == label), dtype=np.float64
    )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def bridge() -> Iterator[BridgeProcess]:
    bp = start_bridge_process(port=0, viser_port=None, audio=False, watchdog_s=1.0, cwd=str(REPO))
    try:
        yield bp
    finally:
        bp.stop()


# --- motion limiting -------------------------------------------------------------------------
def test_limiter_bounds_velocity_and_acceleration_and_settles() -> None:
    limits = MotionLimits(max_velocity_rad_s=2.0, max_acceleration_rad_s2=10.0)
    lim = MotionLimiter(kin.REST_POSITIONS_RAD, limits=limits)
    target = np.clip(kin.REST_POSITIONS_RAD + 1.0, kin.LOWER_RAD, kin.UPPER_RAD)
    dt = 0.01
    pos = [lim.positions_rad.copy()]
    for _ in range(300):
        pos.append(lim.step(target, dt_s=dt))
    v = np.diff(np.array(pos), axis=0) / dt
    a = np.diff(v, axis=0) / dt
    assert np.abs(v).max() <= 2.0 + 1e-9
    assert np.abs(a).max() <= 10.0 + 1e-6
    np.testing.assert_allclose(pos[-1], target, atol=1e-6)  # reached, no overshoot left


# --- the simulator, in process ---------------------------------------------------------------
def _smooth_wave(n: int = 56) -> np.ndarray:
    """A demonstrator's right-hand wave (elbow forward-out, forearm up, swinging), body frame;
    NAO can do it within its joint limits."""
    t = np.arange(n) / 20.0
    frames = np.empty((n, 12))
    frames[:, 0:6] = [0.22, 0.05, -0.6, 0.23, 0.0, -0.27]  # left arm hanging
    swing = 0.4 * np.sin(2 * np.pi * 0.8 * t) * np.clip(t, 0, 1)
    elbow = np.array([-0.34, 0.2, -0.05])
    frames[:, 9:12] = elbow
    frames[:, 6] = elbow[0] - 0.34 * np.sin(swing)
    frames[:, 7] = elbow[1] + 0.15
    frames[:, 8] = elbow[2] + 0.34 * np.cos(swing)
    return frames


def test_simulated_nao_performs_a_gesture_as_the_trajectory_says() -> None:
    frames = _smooth_wave()
    robot = SimulatedNao(speak_aloud=False)
    events: list[tuple[str, str]] = []
    spoken: list[tuple[float, str]] = []

    def listen(e: RobotEvent) -> None:
        events.append((e.kind, e.detail))
        if e.kind == "speech" and e.detail == "start":
            spoken.append((robot.state().t_s, e.data["text"]))

    robot.add_listener(listen)
    robot.connect()
    try:
        # Two utterances, as a replayed trial carries them: each at its offset into the motion.
        speech = (Utterance("look at me", 0.0), Utterance("good looking", 1.5))
        report = robot.perform(Behavior("wave", frames, 20.0, speech))
        traj = JointTrajectory(report.positions_rad, 20.0, start_s=report.starts_at_s)
        # The trajectory is within the joint speed limit, so it can be followed closely.
        assert (
            np.abs(np.diff(report.positions_rad, axis=0)) * 20
        ).max() < MotionLimits().max_velocity_rad_s
        log: list[tuple[float, np.ndarray]] = []
        deadline = time.monotonic() + report.lead_in_s + report.duration_s + 3.0
        while time.monotonic() < deadline and robot.state().mode is RobotMode.PERFORMING:
            s = robot.state()
            log.append((s.t_s, s.positions_rad))
            time.sleep(0.01)
        state = robot.state()
    finally:
        robot.disconnect()
    assert state.mode is RobotMode.IDLE
    assert ("done", "completed") in events
    assert [text for _, text in spoken] == ["look at me", "good looking"]
    for (t, _), u in zip(spoken, speech, strict=True):
        assert report.starts_at_s + u.start_s <= t <= report.starts_at_s + u.start_s + 0.05
    assert robot.physics_steps > 0
    inside = [(t, q) for t, q in log if traj.start_s <= t <= traj.end_s]
    assert len(inside) > 100
    err = np.array([np.abs(q - traj.sample(t)[0]) for t, q in inside])
    arm = np.r_[2:6, 7:11]
    travel = np.ptp(np.array([q for _, q in inside])[:, arm], axis=0).max()
    assert travel > 0.5  # the arm really moved
    # The simulated joints follow the retargeted trajectory (motor lag only).
    assert np.median(err[:, arm]) < 0.02
    assert err[:, arm].max() < 0.1


def test_stop_goes_to_rest_smoothly_and_latches() -> None:
    robot = SimulatedNao(speak_aloud=False)
    robot.connect()
    try:
        pose = np.array([0.3, 0.25, -0.1, 0.25, 0.2, -0.05, -0.3, 0.25, -0.1, -0.25, 0.2, -0.05])
        for i in range(30):
            robot.follow(pose, t_s=i / 20)
            time.sleep(0.02)
        time.sleep(0.5)
        raised = robot.state().positions_rad
        assert np.abs(raised - kin.REST_POSITIONS_RAD).max() > 0.5
        robot.stop(reason="test")
        commanded = []
        for _ in range(300):
            s = robot.state()
            commanded.append((s.t_s, s.commanded_rad))
            if s.mode is RobotMode.STOPPED:
                break
            time.sleep(0.01)
        assert robot.state().mode is RobotMode.STOPPED
        np.testing.assert_allclose(robot.state().positions_rad, kin.REST_POSITIONS_RAD, atol=0.02)
        # Velocity over samples at least two control ticks apart: two state() reads inside one
        # tick can show a new command under the old clock, which is no motion at all.
        kept = [commanded[0]]
        for c in commanded[1:]:
            if c[0] - kept[-1][0] >= 0.02:
                kept.append(c)
        t = np.array([c[0] for c in kept])
        q = np.array([c[1] for c in kept])
        v = np.abs(np.diff(q, axis=0)) / np.diff(t)[:, None]
        assert v.max() <= MotionLimits().max_velocity_rad_s * 1.05
        with pytest.raises(RobotError) as exc:
            robot.follow(pose, t_s=10.0)
        assert exc.value.code == "stopped"
        robot.resume()
        robot.follow(pose, t_s=11.0)
        assert robot.state().mode is RobotMode.FOLLOWING
    finally:
        robot.disconnect()


# --- the bridge process over the protocol ----------------------------------------------------
async def _client(bp: BridgeProcess, **kw: object) -> BridgeClient:
    c = BridgeClient(bp.ws_url, timeout_s=3.0, **kw)  # type: ignore[arg-type]
    await c.start()
    await c.wait_connected(timeout_s=5.0)
    return c


@pytest.mark.skipif(not MSR_PATH.exists(), reason="shared MSR gestures not available")
def test_bridge_performs_a_behavior_and_joint_states_follow(bridge: BridgeProcess) -> None:
    frames = _gesture("high_arm_wave")
    frames[10:14] = np.nan  # lost tracking inside the action: skipped, held
    expected, _ = retarget_trajectory(frames, rate_hz=20.0)

    async def run() -> tuple[p.PerformSummary, list[p.State], list[p.Event]]:
        states: list[p.State] = []
        events: list[p.Event] = []
        c = await _client(bridge, on_state=states.append, on_event=events.append)
        try:
            assert c.welcome is not None and c.welcome.robot == "sim"
            assert c.welcome.joint_names == list(kin.JOINT_NAMES)
            report = await c.perform(
                "sd/wave", frames=frames, rate_hz=20.0, speech=[("hi there", 0.2)]
            )
            for _ in range(200):
                if any(e.kind == "done" and e.behavior == "sd/wave" for e in events):
                    break
                await asyncio.sleep(0.05)
            return report, states, events
        finally:
            await c.close()

    report, states, events = asyncio.run(run())
    assert report.retarget.n_lost_frames == 4
    assert report.retarget.n_frames == len(frames)
    assert 0.2 < report.retarget.scale_to_nao < 0.6
    kinds = [(e.kind, e.detail) for e in events]
    assert ("speech", "start") in kinds and ("done", "completed") in kinds
    traj = JointTrajectory(expected, 20.0, start_s=report.starts_at_s)
    inside = [
        s for s in states if traj.start_s + 0.3 <= s.t_s <= traj.end_s and s.mode == "performing"
    ]
    assert len(inside) > 30  # ~20 Hz of states over the action
    err = np.array([np.abs(np.array(s.positions_rad) - traj.sample(s.t_s)[0]) for s in inside])
    arm = np.r_[2:6, 7:11]
    assert np.ptp(np.array([s.positions_rad for s in inside])[:, arm], axis=0).max() > 0.5
    assert np.median(err[:, arm]) < 0.05
    assert all(0.9 < s.realtime_factor < 1.1 for s in states[-10:])  # real time while serving


def test_bridge_refuses_bad_input_without_hanging(bridge: BridgeProcess) -> None:
    async def run() -> None:
        c = await _client(bridge)
        try:
            with pytest.raises(BridgeCommandError) as exc:
                await c.perform("never-sent")
            assert exc.value.code == "unknown_behavior"
            # A frame of 11 numbers: refused with the place named.
            async with connect(bridge.ws_url) as ws:
                await ws.recv()  # welcome
                bad = {
                    "type": "perform",
                    "id": "x1",
                    "behavior": "b",
                    "joints": {"rate_hz": 20, "frames": [[0.0] * 11]},
                }
                await ws.send(json.dumps(bad))
                ack = None
                while ack is None:
                    msg = json.loads(await asyncio.wait_for(ws.recv(), 3.0))
                    if msg["type"] == "ack":
                        ack = msg
                assert ack["id"] == "x1" and not ack["ok"] and ack["error"] == "bad_request"
                assert "frames" in ack["detail"]
                await ws.send("{not json")
                msg = json.loads(await asyncio.wait_for(ws.recv(), 3.0))
                while msg["type"] != "ack":
                    msg = json.loads(await asyncio.wait_for(ws.recv(), 3.0))
                assert msg["error"] == "bad_request"
            # A behavior with speech only is fine, and the name is then known for replay.
            r = await c.perform("praise/good", speech=["good job"])
            assert r.duration_s == 0.0
            r2 = await c.perform("praise/good")
            assert r2.behavior == "praise/good"
        finally:
            await c.close()

    asyncio.run(run())


def test_teleoperation_follows_within_latency_and_stop_resume(bridge: BridgeProcess) -> None:
    frames = _gesture("two_hand_wave") if MSR_PATH.exists() else None

    async def run() -> None:
        states: list[p.State] = []
        c = await _client(bridge, on_state=states.append)
        try:
            await c.resume()
            latencies = []
            stream = frames if frames is not None else np.zeros((40, 12))
            for k in range(2):
                # From a settled pose, one new frame: received → first joint motion.
                await asyncio.sleep(0.7)
                await c.follow(stream[0] if k % 2 == 0 else stream[len(stream) // 2])
                await asyncio.sleep(0.3)
                s = await c.state()
                latencies.append(s.command_to_motion_ms)
            assert all(lat is not None and lat <= 50.0 for lat in latencies), latencies
            t0 = time.monotonic()
            for i, f in enumerate(stream[:40]):  # a 20 Hz live stream with a tracking gap
                await c.follow(None if 20 <= i < 26 else f)
                await asyncio.sleep(max(0.0, t0 + (i + 1) / 20 - time.monotonic()))
            s = await c.state()
            assert s.mode == "following"
            assert 0.9 < s.realtime_factor < 1.1
            await c.stop()
            for _ in range(60):
                s = await c.state()
                if s.mode == "stopped":
                    break
                await asyncio.sleep(0.05)
            assert s.mode == "stopped"
            np.testing.assert_allclose(s.positions_rad, kin.REST_POSITIONS_RAD, atol=0.02)
            with pytest.raises(BridgeCommandError) as exc:
                await c.perform("b", speech=["x"])
            assert exc.value.code == "stopped"
            await c.resume()
            await c.perform("b", speech=["x"])
        finally:
            await c.close()

    asyncio.run(run())


def test_robot_says_live_phrases_in_turn_while_following() -> None:
    robot = SimulatedNao(speak_aloud=False)
    spoken: list[str] = []
    robot.add_listener(
        lambda e: (
            spoken.append(e.data["text"]) if (e.kind, e.detail) == ("speech", "start") else None
        )
    )
    robot.connect()
    try:
        stream = _smooth_wave()
        robot.follow(stream[0], t_s=0.0)
        robot.say("look at me")
        robot.say("good")  # arrives while the first is said: waits for it, is not dropped
        modes, speaking = set(), set()
        for i, f in enumerate(np.tile(stream, (2, 1))[1:]):
            robot.follow(f, t_s=(i + 1) / 20)
            s = robot.state()
            modes.add(s.mode)
            speaking.add(s.speaking)
            time.sleep(0.05)
    finally:
        robot.disconnect()
    assert spoken == ["look at me", "good"]
    assert {"look at me", "good"} <= speaking
    assert modes == {RobotMode.FOLLOWING}  # speech never took the arms off the stream


def test_bridge_says_a_phrase_while_the_joints_keep_following(bridge: BridgeProcess) -> None:
    stream = np.tile(_smooth_wave(), (2, 1))  # 5.6 s of a swinging right arm at 20 Hz
    phrase = "how am i feeling"

    async def run() -> tuple[list[p.State], list[p.Event], float, float]:
        states: list[p.State] = []
        events: list[p.Event] = []
        c = await _client(bridge, on_state=states.append, on_event=events.append)
        try:
            await c.resume()
            t0 = time.monotonic()
            said_at = ended_at = 0.0
            for i, f in enumerate(stream):
                await c.follow(f)
                if i == 20:
                    await c.say(phrase, wait=True)  # acked: the bridge took it
                    said_at = states[-1].t_s
                await asyncio.sleep(max(0.0, t0 + (i + 1) / 20 - time.monotonic()))
            ended_at = states[-1].t_s
            await c.stop()
            with pytest.raises(BridgeCommandError) as exc:
                await c.say("anyone there", wait=True)
            assert exc.value.code == "stopped"  # a stopped robot stays silent too
            await c.resume()
            return states, events, said_at, ended_at
        finally:
            await c.close()

    states, events, said_at, ended_at = asyncio.run(run())
    starts = [e for e in events if e.kind == "speech" and e.detail == "start"]
    assert [e.data["text"] for e in starts] == [phrase]
    during = [s for s in states if s.speaking == phrase]
    assert len(during) >= 10  # ~1.4 s of speech at 20 Hz of states
    assert all(s.mode == "following" for s in states if said_at <= s.t_s <= ended_at)
    # The arm kept swinging with the stream while the phrase was said, not frozen or reset.
    arm = np.r_[7:11]
    q = np.array([s.commanded_rad for s in during])[:, arm]
    assert np.ptp(q, axis=0).max() > 0.3
    assert not any(e.kind == "done" for e in events)  # nothing was interrupted


def test_a_prepared_behavior_starts_from_its_preparation_and_only_for_the_same_frames() -> None:
    frames = _smooth_wave()
    robot = SimulatedNao(speak_aloud=False)
    robot.connect()
    try:
        robot.prepare(Behavior("sd/wave", frames, 20.0))
        starting = robot.begin_perform(Behavior("sd/wave", frames.copy(), 20.0))
        assert starting.prepared is not None
        report = robot.finish_perform(starting)
        expected, _ = retarget_trajectory(frames, rate_hz=20.0)
        np.testing.assert_array_equal(report.positions_rad, expected)
        # Same name, other data: retargeted afresh, never the stale preparation.
        other = frames.copy()
        other[:, 8] += 0.05
        starting = robot.begin_perform(Behavior("sd/wave", other, 20.0))
        assert starting.prepared is None
        report = robot.finish_perform(starting)
        np.testing.assert_array_equal(
            report.positions_rad, retarget_trajectory(other, rate_hz=20.0)[0]
        )
        assert not np.array_equal(report.positions_rad, expected)
    finally:
        robot.disconnect()


def test_a_perform_is_broadcast_when_it_starts_not_at_the_next_state_period() -> None:
    # 2 Hz of periodic states: only the bridge's push at the start can explain a moved state
    # within 150 ms of the command.
    bp = start_bridge_process(
        port=0, viser_port=None, audio=False, extra_args=("--state-hz", "2"), cwd=str(REPO)
    )
    frames = _smooth_wave()

    async def run() -> tuple[list[float], list[float], list[p.Event]]:
        moved: list[float] = []
        seen: list[tuple[float, p.State]] = []
        events: list[p.Event] = []
        c = await _client(
            bp,
            on_state=lambda s: seen.append((time.perf_counter(), s)),
            on_event=events.append,
        )
        prepared: list[float] = []
        try:
            for k in range(4):
                await asyncio.sleep(0.6)
                before = (await c.state()).commanded_rad
                f = frames[::-1] if k % 2 else frames
                if k >= 2:  # the console prepares what it suggests
                    await c.prepare(f"b{k}", frames=f, rate_hz=20.0, wait=True)
                n0 = len(seen)
                t0 = time.perf_counter()
                await c.perform(f"b{k}", frames=f, rate_hz=20.0)
                for _ in range(200):
                    hit = [
                        t
                        for t, s in seen[n0:]
                        if np.abs(np.subtract(s.commanded_rad, before)).max() > 1e-4
                    ]
                    if hit:
                        break
                    await asyncio.sleep(0.002)
                (prepared if k >= 2 else moved).append(hit[0] - t0)
            # A perform by name right behind its prepare (no ack awaited) finds it.
            await c.prepare("by-name", frames=frames, rate_hz=20.0)
            assert (await c.perform("by-name")).retarget.n_frames == len(frames)
            return moved, prepared, events
        finally:
            await c.close()

    try:
        moved, prepared, events = asyncio.run(run())
    finally:
        bp.stop()
    assert all(dt < 0.15 for dt in moved + prepared), (moved, prepared)
    started = [e for e in events if e.kind == "started"]
    assert [e.behavior for e in started] == ["b0", "b1", "b2", "b3", "by-name"]
    assert all(e.data["command_to_setpoint_ms"] < 100 for e in started)


def test_watchdog_stops_the_robot_when_the_backend_goes_silent(bridge: BridgeProcess) -> None:
    pose = [0.3, 0.25, -0.1, 0.25, 0.2, -0.05, -0.3, 0.25, -0.1, -0.25, 0.2, -0.05]

    async def run() -> None:
        # A raw connection without heartbeats plays the backend that hangs.
        async with connect(bridge.ws_url) as ws:
            await ws.send(json.dumps({"type": "resume", "id": "r"}))
            for _ in range(10):
                await ws.send(json.dumps({"type": "follow", "frame": pose}))
                await asyncio.sleep(0.05)
            t_silent = time.monotonic()
            watchdog_at = None
            while time.monotonic() - t_silent < 4.0 and watchdog_at is None:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 3.0))
                if msg["type"] == "event" and msg["kind"] == "watchdog":
                    watchdog_at = time.monotonic() - t_silent
            assert watchdog_at is not None and 0.8 <= watchdog_at <= 1.6
            mode = None
            deadline = time.monotonic() + 4.0
            while mode != "stopped" and time.monotonic() < deadline:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 3.0))
                if msg["type"] == "state":
                    mode = msg["mode"]
            assert mode == "stopped"
            await ws.send(json.dumps({"type": "resume", "id": "r2"}))

    asyncio.run(run())


def test_client_survives_a_bridge_crash_and_reconnects() -> None:
    port = _free_port()
    first = start_bridge_process(port=port, viser_port=None, audio=False, cwd=str(REPO))
    second: BridgeProcess | None = None
    statuses: list[str] = []
    try:

        async def run() -> None:
            nonlocal second
            c = BridgeClient(
                f"ws://127.0.0.1:{port}",
                timeout_s=1.0,
                backoff_max_s=0.5,
                on_status=lambda s, d: statuses.append(s),
            )
            await c.start()
            await c.wait_connected(timeout_s=5.0)
            first.proc.kill()  # a crash, not a clean shutdown
            first.proc.wait(timeout=5)
            for _ in range(40):
                if not c.connected:
                    break
                await asyncio.sleep(0.05)
            assert not c.connected
            t = time.monotonic()
            with pytest.raises(BridgeUnavailable):
                await c.perform("b", speech=["x"])
            assert time.monotonic() - t < 0.5  # never a hung caller
            second = await asyncio.to_thread(
                start_bridge_process, port=port, viser_port=None, audio=False, cwd=str(REPO)
            )
            await c.wait_connected(timeout_s=5.0)
            r = await c.perform("b", speech=["back"])
            assert r.behavior == "b"
            assert c.reconnects >= 1
            await c.close()

        asyncio.run(run())
    finally:
        first.stop()
        if second is not None:
            second.stop()
    assert "disconnected" in statuses and statuses.count("connected") >= 2
