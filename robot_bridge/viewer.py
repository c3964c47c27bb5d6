"""The 3D view: viser's bundled web client showing the NAO URDF as the robot moves, a speech
bubble above its head, and optionally the participant's tracked skeleton facing it.

World frame: z up, the robot's torso at ``(0, 0, TORSO_HEIGHT_M)`` looking along +x; the
participant's skeleton stands ``participant_distance_m`` in front, facing the robot, drawn at
``participant_scale`` of its tracked size so both fit the view.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import viser
import yourdfpy
from viser.extras import ViserUrdf

from robot_bridge import kinematics as kin
from robot_bridge.retarget import DEFAULT_BODY_SCALE, BodyScale, estimate_body_scale
from robot_bridge.robot import Robot, RobotEvent

log = logging.getLogger(__name__)


class SceneView:
    """Serves the scene on ``http://host:port`` and mirrors ``robot`` at ``update_hz``."""

    def __init__(
        self,
        *,
        robot: Robot,
        host: str = "127.0.0.1",
        port: int = 8081,
        update_hz: float = 30.0,
        participant_distance_m: float = 0.9,
        participant_scale: float = 0.5,
    ) -> None:
        self.robot = robot
        self.server = viser.ViserServer(
            host=host, port=port, label="tlfd robot bridge", verbose=False
        )
        self.port = self.server.get_port()
        # Frame the robot and the participant's spot from the front-left, at a child's eye level.
        self.server.initial_camera.position = (1.25, -0.85, 0.75)
        self.server.initial_camera.look_at = (0.35, 0.0, 0.35)
        scene = self.server.scene
        scene.add_grid("/ground", width=2.0, height=2.0, cell_size=0.1, position=(0.3, 0.0, 0.0))
        self._root = scene.add_frame(
            "/nao", show_axes=False, position=(0.0, 0.0, kin.TORSO_HEIGHT_M)
        )
        self.urdf = ViserUrdf(
            self.server, yourdfpy.URDF.load(str(kin.urdf_path())), root_node_name="/nao"
        )
        names = list(self.urdf.get_actuated_joint_names())
        self._cfg_index = np.array([kin.JOINT_NAMES.index(n) for n in names])
        # The bubble is a fresh label per utterance (re-texting a hidden label does not
        # re-render in viser's client), removed when the utterance ends.
        self._speech: viser.LabelHandle | None = None
        self._name = scene.add_label(
            "/nao/name", f"NAO ({getattr(robot, 'kind', 'robot')})", position=(0.0, 0.0, -0.36),
            anchor="top-center", font_screen_scale=0.8,
        )  # fmt: skip
        self._participant_origin = np.array([participant_distance_m, 0.0, kin.TORSO_HEIGHT_M])
        self._participant_scale = participant_scale
        self._participant = scene.add_line_segments(
            "/participant/skeleton", np.zeros((6, 2, 3)), (60, 140, 230), thickness=0.012,
            visible=False,
        )  # fmt: skip
        self._participant_frames: list[np.ndarray] = []
        self._participant_body: BodyScale = DEFAULT_BODY_SCALE
        self._participant_seen_s = 0.0
        self._lock = threading.Lock()
        self.updates = 0
        robot.add_listener(self._on_event)
        self._running = True
        self._thread = threading.Thread(
            target=self._loop, args=(update_hz,), name="viser-view", daemon=True
        )
        self._thread.start()

    def _on_event(self, event: RobotEvent) -> None:
        if event.kind == "speech" and event.data.get("state") == "start":
            self.show_speech(str(event.data.get("text", "")))
        elif event.kind in ("speech", "stopped"):
            self.show_speech(None)

    @property
    def speech_text(self) -> str | None:
        """The bubble's text, None when no bubble is shown."""
        return self._speech.text if self._speech is not None else None

    def show_speech(self, text: str | None) -> None:
        with self._lock:
            if self._speech is not None:
                self._speech.remove()
                self._speech = None
            if text:
                self._speech = self.server.scene.add_label(
                    "/nao/speech", f"“{text}”", position=(0.0, 0.0, 0.32), anchor="bottom-center",
                    font_screen_scale=1.4,
                )  # fmt: skip

    def show_participant(self, frame: np.ndarray) -> None:
        """Draw one 12-channel participant frame (NaN arms are hidden)."""
        frame = np.asarray(frame, dtype=np.float64).reshape(12)
        with self._lock:
            if np.isfinite(frame).all():
                self._participant_frames.append(frame)
                if len(self._participant_frames) % 40 == 5:
                    self._participant_body = estimate_body_scale(
                        np.array(self._participant_frames[-400:])
                    )
            body = self._participant_body
            self._participant_seen_s = time.monotonic()
        a = body.half_shoulder_width_m
        pts_body = {
            "ls": np.array([a, 0.0, 0.0]), "rs": np.array([-a, 0.0, 0.0]),
            "le": frame[3:6], "lh": frame[0:3], "re": frame[9:12], "rh": frame[6:9],
            "pelvis": np.array([0.0, 0.0, -1.6 * body.upper_arm_m]),
        }  # fmt: skip
        # Facing the robot: the participant's forward is world -x, their left is world -y.
        to_world = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        segs = []
        for a_name, b_name in (
            ("ls", "rs"),
            ("ls", "le"),
            ("le", "lh"),
            ("rs", "re"),
            ("re", "rh"),
        ):
            pa, pb = pts_body[a_name], pts_body[b_name]
            if not (np.isfinite(pa).all() and np.isfinite(pb).all()):
                pa = pb = np.zeros(3)  # a lost arm collapses to a point at the origin
            segs.append([pa, pb])
        segs.append([np.zeros(3), pts_body["pelvis"]])
        pts = np.array(segs) @ to_world.T * self._participant_scale + self._participant_origin
        self._participant.points = pts
        self._participant.visible = True

    def _loop(self, update_hz: float) -> None:
        period = 1.0 / update_hz
        while self._running:
            t0 = time.perf_counter()
            try:
                q = self.robot.state().positions_rad
                self.urdf.update_cfg(q[self._cfg_index])
                self.updates += 1
                if self._participant.visible and time.monotonic() - self._participant_seen_s > 3.0:
                    self._participant.visible = False
            except Exception:  # the view must never take the bridge down
                log.exception("view update failed")
            time.sleep(max(0.0, period - (time.perf_counter() - t0)))

    def close(self) -> None:
        self._running = False
        self._thread.join(timeout=1.0)
        self.server.stop()
