"""The real-NAO adapter against a fake NAOqi session that records every call."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest

from robot_bridge import kinematics as kin
from robot_bridge.nao import NaoRobot
from robot_bridge.robot import Behavior, RobotMode, Utterance
from robot_bridge.server import make_robot


class FakeMotion:
    """ALMotion: joints jump to the last setAngles (a perfectly tracking robot)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple[Any, ...]]] = []
        self.angles = dict(zip(kin.JOINT_NAMES, kin.REST_POSITIONS_RAD.tolist(), strict=True))
        self.lock = threading.Lock()

    def wakeUp(self) -> None:  # NAOqi method names
        self.calls.append(("wakeUp", ()))

    def rest(self) -> None:
        self.calls.append(("rest", ()))

    def setAngles(self, names: list[str], angles: list[float], fraction: float) -> None:
        with self.lock:
            self.calls.append(("setAngles", (list(names), list(angles), fraction)))
            self.angles.update(zip(names, angles, strict=True))

    def getAngles(self, names: list[str], use_sensors: bool) -> list[float]:
        assert use_sensors is True
        with self.lock:
            return [self.angles[n] for n in names]


class FakeTts:
    def __init__(self) -> None:
        self.said: list[str] = []
        self.stopped = 0

    def say(self, text: str, _async: bool = False) -> None:
        assert _async, "speech must not block the control loop"
        self.said.append(text)

    def stopAll(self) -> None:
        self.stopped += 1


class FakeSession:
    def __init__(self) -> None:
        self.motion = FakeMotion()
        self.tts = FakeTts()
        self.url: str | None = None
        self.closed = False

    def service(self, name: str) -> Any:
        return {"ALMotion": self.motion, "ALTextToSpeech": self.tts}[name]

    def close(self) -> None:
        self.closed = True


def _robot() -> tuple[NaoRobot, FakeSession]:
    session = FakeSession()

    def factory(url: str) -> FakeSession:
        session.url = url
        return session

    return NaoRobot(url="tcp://nao.local:9559", session_factory=factory), session


def test_nao_adapter_performs_through_almotion_and_tts() -> None:
    robot, session = _robot()
    robot.connect()
    try:
        assert session.url == "tcp://nao.local:9559"
        assert session.motion.calls[0] == ("wakeUp", ())
        t = np.arange(30) / 20.0
        frames = np.tile(
            [0.22, 0.05, -0.6, 0.23, 0.0, -0.27, -0.3, 0.35, 0.05, -0.34, 0.2, -0.05], (30, 1)
        )
        frames[:, 6] -= 0.2 * np.sin(2 * np.pi * t)
        report = robot.perform(Behavior("sd/wave", frames, 20.0, (Utterance("hello, look at me"),)))
        deadline = time.monotonic() + report.lead_in_s + report.duration_s + 3.0
        while robot.state().mode is RobotMode.PERFORMING and time.monotonic() < deadline:
            time.sleep(0.02)
        assert robot.state().mode is RobotMode.IDLE
        assert session.tts.said == ["hello, look at me"]
        sets = [c[1] for c in session.motion.calls if c[0] == "setAngles"]
        assert len(sets) > 20  # streamed at the control rate
        names, _, fraction = sets[0]
        assert names == list(kin.JOINT_NAMES) and 0 < fraction <= 1
        angles = np.array([s[1] for s in sets])
        assert (angles >= kin.LOWER_RAD - 1e-9).all() and (angles <= kin.UPPER_RAD + 1e-9).all()
        # Consecutive setpoints respect the adapter's velocity limit at its control rate.
        step = np.abs(np.diff(angles, axis=0)).max()
        assert step <= robot.limits.max_velocity_rad_s / robot.control_hz * 1.01
        # The commanded wave reached the robot: the right arm followed the trajectory's end.
        np.testing.assert_allclose(angles[-1], report.positions_rad[-1], atol=0.02)
        assert np.ptp(angles[:, 7:11], axis=0).max() > 0.2
    finally:
        robot.disconnect()
    assert session.motion.calls[-1] == ("rest", ())
    assert session.closed


def test_nao_adapter_stop_cuts_speech_and_goes_to_rest() -> None:
    robot, session = _robot()
    robot.connect()
    try:
        pose = np.array([0.3, 0.25, -0.1, 0.25, 0.2, -0.05, -0.3, 0.25, -0.1, -0.25, 0.2, -0.05])
        for i in range(10):
            robot.follow(pose, t_s=i / 20)
            time.sleep(0.05)
        robot.stop(reason="test")
        assert session.tts.stopped >= 1
        deadline = time.monotonic() + 5.0
        while robot.state().mode is not RobotMode.STOPPED and time.monotonic() < deadline:
            time.sleep(0.05)
        assert robot.state().mode is RobotMode.STOPPED
        last = session.motion.calls[-1]
        assert last[0] == "setAngles"
        np.testing.assert_allclose(last[1][1], kin.REST_POSITIONS_RAD, atol=1e-3)
    finally:
        robot.disconnect()


def test_nao_robot_is_selected_by_config_and_needs_a_url() -> None:
    with pytest.raises(ValueError, match="nao-url"):
        make_robot("nao")
    assert isinstance(make_robot("nao", nao_url="tcp://127.0.0.1:9559"), NaoRobot)
    with pytest.raises(ValueError, match="unknown robot"):
        make_robot("pepper")
