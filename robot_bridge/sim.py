"""The simulated NAO: the project's URDF in pybullet (headless DIRECT mode), position-controlled.

Physics runs inside the control thread: each control period (default 100 Hz) sends the limited
setpoints to pybullet's joint motors and steps the world ``physics_substeps`` times (default 2,
i.e. 200 Hz physics). The torso is fixed in the world (NAO standing; no balance simulated).
"""

from __future__ import annotations

import threading

import numpy as np
import pybullet

from robot_bridge import kinematics as kin
from robot_bridge.motion import MotionLimits
from robot_bridge.robot import ControlledRobot
from robot_bridge.speech import Speaker

# Generous motor effort: the limiter, not the motor, shapes the motion (NAO's arm joints are
# ~1.5 Nm; 5 Nm lets the simulated arm track the limited setpoints tightly under gravity).
_MOTOR_FORCE_N_M = 5.0


class SimulatedNao(ControlledRobot):
    kind = "sim"

    def __init__(
        self,
        *,
        control_hz: float = 100.0,
        physics_substeps: int = 2,
        limits: MotionLimits | None = None,
        speaker: Speaker | None = None,
        speak_aloud: bool = True,
        T_world_torso_xyz_m: tuple[float, float, float] = (0.0, 0.0, kin.TORSO_HEIGHT_M),
    ) -> None:
        super().__init__(
            control_hz=control_hz, limits=limits, speak_aloud=speak_aloud, catch_up_s=0.25
        )
        self.physics_substeps = physics_substeps
        self.physics_hz = control_hz * physics_substeps
        self.speaker = speaker or Speaker(enabled=speak_aloud)
        self._T_world_torso_xyz_m = T_world_torso_xyz_m
        self._client: int | None = None
        self._body: int | None = None
        self._joint_ids: list[int] = []
        self.physics_steps = 0
        # pybullet is not thread-safe: the control thread and queries share one client.
        self._physics_lock = threading.Lock()

    def _open(self) -> np.ndarray:
        client = pybullet.connect(pybullet.DIRECT)
        pybullet.setGravity(0, 0, -9.81, physicsClientId=client)
        pybullet.setTimeStep(1.0 / self.physics_hz, physicsClientId=client)
        body = pybullet.loadURDF(
            str(kin.urdf_path()),
            basePosition=self._T_world_torso_xyz_m,
            useFixedBase=True,
            physicsClientId=client,
        )
        by_name = {
            pybullet.getJointInfo(body, i, physicsClientId=client)[1].decode(): i
            for i in range(pybullet.getNumJoints(body, physicsClientId=client))
        }
        self._joint_ids = [by_name[n] for n in kin.JOINT_NAMES]
        for jid, q in zip(self._joint_ids, kin.REST_POSITIONS_RAD, strict=True):
            pybullet.resetJointState(body, jid, float(q), physicsClientId=client)
        self._client, self._body = client, body
        return kin.REST_POSITIONS_RAD.copy()

    def _close(self) -> None:
        if self._client is not None:
            pybullet.disconnect(physicsClientId=self._client)
        self._client = self._body = None

    def _send_joint_command(self, positions_rad: np.ndarray, velocities_rad_s: np.ndarray) -> None:
        assert self._client is not None and self._body is not None
        n = len(self._joint_ids)
        with self._physics_lock:
            pybullet.setJointMotorControlArray(
                self._body,
                self._joint_ids,
                pybullet.POSITION_CONTROL,
                targetPositions=positions_rad.tolist(),
                targetVelocities=velocities_rad_s.tolist(),
                forces=[_MOTOR_FORCE_N_M] * n,
                positionGains=[0.6] * n,
                velocityGains=[1.0] * n,
                physicsClientId=self._client,
            )

    def _advance(self, dt_s: float) -> None:
        assert self._client is not None
        with self._physics_lock:
            for _ in range(self.physics_substeps):
                pybullet.stepSimulation(physicsClientId=self._client)
        self.physics_steps += self.physics_substeps

    def _read_joint_positions_rad(self) -> np.ndarray:
        assert self._client is not None and self._body is not None
        with self._physics_lock:
            states = pybullet.getJointStates(
                self._body, self._joint_ids, physicsClientId=self._client
            )
        return np.array([s[0] for s in states])

    def link_positions_world_m(self, link_names: list[str]) -> dict[str, np.ndarray]:
        """World positions of named links (e.g. ``l_gripper``) as pybullet computes them."""
        assert self._client is not None and self._body is not None
        with self._physics_lock:
            by_link = {
                pybullet.getJointInfo(self._body, i, physicsClientId=self._client)[12].decode(): i
                for i in range(pybullet.getNumJoints(self._body, physicsClientId=self._client))
            }
            return {
                name: np.array(
                    pybullet.getLinkState(
                        self._body, by_link[name], computeForwardKinematics=True,
                        physicsClientId=self._client,
                    )[4]
                )
                for name in link_names
            }  # fmt: skip

    def _say(self, text: str) -> float:
        return self.speaker.say(text)

    def _stop_speech(self) -> None:
        self.speaker.stop()
