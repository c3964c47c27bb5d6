"""The real NAO over NAOqi (the ``qi`` package from PyPI: ``pip install qi`` or the ``nao`` extra).

``NaoRobot`` is the same ``ControlledRobot`` as the simulation: retargeting, limiting, the stop
to rest and the watchdog happen in the bridge; NAOqi only receives the limited joint setpoints
through ``ALMotion.setAngles`` at ``control_hz`` (non-blocking; NAOqi interpolates between
them) and speech through ``ALTextToSpeech``. ``connect`` wakes the robot up (motors stiff,
standing); ``disconnect`` sends it to ``rest`` (crouched, motors off).

``qi`` is imported lazily, so this module imports without it; tests pass ``session_factory``
returning a fake session whose ``service(name)`` objects record the calls.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import numpy as np

from robot_bridge import kinematics as kin
from robot_bridge.motion import MotionLimits
from robot_bridge.robot import ControlledRobot
from robot_bridge.speech import estimate_duration_s

log = logging.getLogger(__name__)


def _qi_session(url: str) -> Any:
    try:
        import qi
    except ImportError as exc:  # pragma: no cover - depends on the machine
        raise RuntimeError("the NAO adapter needs the 'qi' package: pip install qi") from exc
    session = qi.Session()
    session.connect(url)
    return session


class NaoRobot(ControlledRobot):
    kind = "nao"

    def __init__(
        self,
        *,
        url: str,
        control_hz: float = 25.0,
        fraction_max_speed: float = 0.6,
        limits: MotionLimits | None = None,
        session_factory: Callable[[str], Any] | None = None,
        speak_aloud: bool = True,
    ) -> None:
        # A real arm gets gentler default limits than the simulation.
        super().__init__(
            control_hz=control_hz,
            limits=limits or MotionLimits(max_velocity_rad_s=2.0, max_acceleration_rad_s2=15.0),
            speak_aloud=speak_aloud,
        )
        self.url = url
        # setAngles' speed fraction only caps NAOqi's own interpolation between our setpoints;
        # it must be fast enough not to lag the already-limited stream.
        self.fraction_max_speed = fraction_max_speed
        self._session_factory = session_factory or _qi_session
        self._session: Any = None
        self._motion: Any = None
        self._tts: Any = None
        self._names = list(kin.JOINT_NAMES)

    def _open(self) -> np.ndarray:
        self._session = self._session_factory(self.url)
        self._motion = self._session.service("ALMotion")
        self._tts = self._session.service("ALTextToSpeech")
        self._motion.wakeUp()
        return self._read_joint_positions_rad()

    def _close(self) -> None:
        if self._motion is not None:
            try:
                self._motion.rest()
            except Exception:  # the robot may already be unreachable; nothing more to do
                log.exception("ALMotion.rest failed on disconnect")
        if self._session is not None and hasattr(self._session, "close"):
            self._session.close()
        self._session = self._motion = self._tts = None

    def _send_joint_command(self, positions_rad: np.ndarray, velocities_rad_s: np.ndarray) -> None:
        self._motion.setAngles(
            self._names, [float(x) for x in positions_rad], self.fraction_max_speed
        )

    def _read_joint_positions_rad(self) -> np.ndarray:
        # useSensors=True: the measured angles, not NAOqi's commanded ones.
        return np.asarray(self._motion.getAngles(self._names, True), dtype=np.float64)

    def _say(self, text: str) -> float:
        try:
            self._tts.say(text, _async=True)  # qi: returns a future instead of blocking
        except Exception:
            log.exception("ALTextToSpeech.say failed")
        return estimate_duration_s(text)

    def _stop_speech(self) -> None:
        if self._tts is not None:
            try:
                self._tts.stopAll()
            except Exception:
                log.exception("ALTextToSpeech.stopAll failed")
