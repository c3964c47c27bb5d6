"""The ``Robot`` contract and the joint-controlled base both NAO implementations share.

``Robot`` is what the bridge server drives: connect, disconnect, perform a behavior, follow a
live stream of the wizard's frames, stop (smoothly to rest, latched), resume, state. Events
(speech, clamping, done, stopped, errors) go to listeners.

``ControlledRobot`` implements that contract once, on top of four hardware hooks
(``_open``/``_close``, ``_send_joint_command``, ``_read_joint_positions_rad``, ``_advance``),
with a control thread at ``control_hz`` that passes every command through a
``MotionLimiter``. ``robot_bridge.sim.SimulatedNao`` (pybullet) and ``robot_bridge.nao.NaoRobot``
(NAOqi) fill in the hooks.
"""

from __future__ import annotations

import logging
import threading
import time
from abc import ABC, abstractmethod
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from robot_bridge import kinematics as kin
from robot_bridge.motion import JointTrajectory, MotionLimiter, MotionLimits, lead_in_s
from robot_bridge.retarget import (
    N_CHANNELS,
    BodyScale,
    RetargetReport,
    StreamRetargeter,
    estimate_body_scale,
    lead_in_pose_rad,
    retarget_trajectory,
)

log = logging.getLogger(__name__)

# A joint moved when it is this far from where it was when the command arrived.
MOTION_THRESHOLD_RAD = 1e-3
# Live phrases waiting for the one being said; beyond this the oldest is dropped (a backlog of
# speech lags the session more than a missed phrase does).
LIVE_SPEECH_QUEUE = 4
# Behaviors kept retargeted ahead of their perform (the console prepares its suggestions).
PREPARED_KEEP = 32


class RobotMode(StrEnum):
    IDLE = "idle"  # holding the last pose
    PERFORMING = "performing"
    FOLLOWING = "following"
    STOPPING = "stopping"  # moving to rest
    STOPPED = "stopped"  # at rest, latched until resume()


class RobotError(RuntimeError):
    """A command the robot cannot take (``code``: ``stopped``, ``not_connected``, ...)."""

    def __init__(self, code: str, message: str) -> None:
        self.code = code
        super().__init__(message)


@dataclass(frozen=True)
class Utterance:
    """Speech within a behavior, ``start_s`` after its motion starts."""

    text: str
    start_s: float = 0.0


@dataclass(frozen=True)
class Behavior:
    """A robot action: the demonstrator's frames (``(n, 12)``, body frame, metres, NaN = lost)
    at ``rate_hz`` and the speech to say. A whole trial is one behavior with several utterances.
    """

    name: str
    frames: np.ndarray
    rate_hz: float = 20.0
    speech: tuple[Utterance, ...] = ()


@dataclass(frozen=True)
class PerformReport:
    behavior: str
    n_frames: int
    duration_s: float
    lead_in_s: float
    retarget: RetargetReport
    starts_at_s: float  # robot clock (``RobotState.t_s``) when the trajectory's first frame is due
    positions_rad: np.ndarray  # the retargeted trajectory, ``(n_frames, N_JOINTS)``


@dataclass(frozen=True)
class RobotEvent:
    kind: str  # speech | clamped | done | stopped | resumed | error | watchdog | connection
    behavior: str | None = None
    detail: str = ""
    data: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RobotState:
    t_s: float  # monotonic seconds of the robot's control clock
    mode: RobotMode
    joint_names: tuple[str, ...]
    positions_rad: np.ndarray  # measured
    commanded_rad: np.ndarray  # the limiter's output
    behavior: str | None
    progress: float  # 0..1 through the current behavior
    speaking: str | None
    stopped_reason: str | None
    connected: bool
    realtime_factor: float  # control-clock seconds per wall second over the last ~2 s
    control_overruns: int  # ticks that started more than one period late
    command_to_motion_ms: float | None  # last command received → first measured joint motion
    command_to_setpoint_ms: float | None  # last command received → first limited setpoint


EventListener = Callable[[RobotEvent], None]


@dataclass(frozen=True)
class _Prepared:
    """A behavior retargeted ahead of its perform; used only for exactly these frames."""

    frames: np.ndarray
    rate_hz: float
    scale: BodyScale
    positions_rad: np.ndarray
    report: RetargetReport

    def matches(self, frames: np.ndarray, rate_hz: float) -> bool:
        return (
            self.rate_hz == rate_hz
            and self.frames.shape == frames.shape
            and np.array_equal(self.frames, frames, equal_nan=True)
        )


@dataclass(frozen=True)
class _Starting:
    """A perform between its two phases."""

    behavior: Behavior
    frames: np.ndarray
    scale: BodyScale
    token: int
    origin_s: float
    lead_in_s: float
    prepared: _Prepared | None = None  # retargeted already: phase 2 has nothing to compute


class Robot(ABC):
    """The contract the bridge drives. Methods are thread-safe and return promptly."""

    kind: str = "abstract"

    @abstractmethod
    def connect(self) -> None: ...

    @abstractmethod
    def disconnect(self) -> None: ...

    @property
    @abstractmethod
    def is_connected(self) -> bool: ...

    @abstractmethod
    def perform(self, behavior: Behavior, *, received_s: float | None = None) -> PerformReport:
        """Start a behavior (replacing what runs); returns once it is retargeted and started.

        ``received_s``: ``time.perf_counter()`` when the command arrived (latency is measured
        from there; default: now)."""

    @abstractmethod
    def follow(self, frame: np.ndarray, *, t_s: float, received_s: float | None = None) -> None:
        """Follow one live 12-channel frame (NaN = lost: that arm holds its pose)."""

    @abstractmethod
    def say(self, text: str) -> None:
        """Say ``text`` now, beside whatever moves: the motion (a behavior, a live follow) is
        left as it is. A phrase arriving while another is said follows it."""

    @abstractmethod
    def stop(self, *, reason: str = "requested") -> None:
        """Go smoothly to the rest pose and stay there until ``resume``."""

    @abstractmethod
    def resume(self) -> None: ...

    @abstractmethod
    def state(self) -> RobotState: ...

    @abstractmethod
    def add_listener(self, listener: EventListener) -> None: ...


class ControlledRobot(Robot):
    """``Robot`` on top of joint-position hooks, with a limited, real-time control loop."""

    def __init__(
        self,
        *,
        control_hz: float = 100.0,
        limits: MotionLimits | None = None,
        follow_hold_s: float = 5.0,
        speak_aloud: bool = True,
        catch_up_s: float = 0.0,
    ) -> None:
        self.control_hz = control_hz
        # How far behind the wall clock the loop may fall and still catch up by ticking
        # back-to-back (simulation); beyond it (or always, for hardware) it resynchronises.
        self.catch_up_s = max(catch_up_s, 1.0 / control_hz)
        self.limits = limits or MotionLimits()
        self.follow_hold_s = follow_hold_s
        self.speak_aloud = speak_aloud
        self._lock = threading.RLock()
        self._listeners: list[EventListener] = []
        self._limiter = MotionLimiter(kin.REST_POSITIONS_RAD, limits=self.limits)
        self._mode = RobotMode.IDLE
        self._target = kin.REST_POSITIONS_RAD.copy()
        self._target_velocity = np.zeros(kin.N_JOINTS)
        self._trajectory: JointTrajectory | None = None
        self._behavior: Behavior | None = None
        self._pending_speech: list[Utterance] = []
        self._speech_origin_s = 0.0
        self._perform_token = 0
        self._preparing = False  # a perform is retargeting: not done yet
        self._speaking: str | None = None
        self._speaking_until_s = 0.0
        self._live_speech: deque[str] = deque()
        self._stopped_reason: str | None = None
        self._stream = StreamRetargeter()
        self._last_follow_s = 0.0
        self._last_clamp_event_s = -1e9
        self._measured = kin.REST_POSITIONS_RAD.copy()
        self._clock_s = 0.0
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._overruns = 0
        self._rt_window: list[tuple[float, float]] = []
        # Latency probe: (received wall time, measured pose then, setpoint seen?)
        self._probe: tuple[float, np.ndarray, bool] | None = None
        self._cmd_to_motion_ms: float | None = None
        self._cmd_to_setpoint_ms: float | None = None
        # A perform cuts the control loop's wait short: its first setpoint goes out at once,
        # on the loop's schedule (that tick is early, the next one on time: no clock drift).
        self._wake = threading.Event()
        # (behavior, received wall time) of a perform whose first setpoint is still to go out:
        # that tick emits ``started`` so the bridge can push a state without waiting its period.
        self._announce: tuple[str, float] | None = None
        self._prepared: OrderedDict[str, _Prepared] = OrderedDict()

    # --- hooks -------------------------------------------------------------------------------
    @abstractmethod
    def _open(self) -> np.ndarray:
        """Connect to the hardware/simulation; return the current joint positions."""

    @abstractmethod
    def _close(self) -> None: ...

    @abstractmethod
    def _send_joint_command(self, positions_rad: np.ndarray, velocities_rad_s: np.ndarray) -> None:
        """Command limited joint positions (``kin.JOINT_NAMES`` order)."""

    @abstractmethod
    def _read_joint_positions_rad(self) -> np.ndarray: ...

    def _advance(self, dt_s: float) -> None:
        """Advance the world by one control period (a simulation steps; hardware does not)."""

    def _say(self, text: str) -> float:
        """Start saying ``text``; return its expected duration in seconds."""
        from robot_bridge.speech import estimate_duration_s

        return estimate_duration_s(text)

    def _stop_speech(self) -> None:
        """Cut current speech short (stop)."""

    # --- contract ----------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self._running.is_set()

    def add_listener(self, listener: EventListener) -> None:
        self._listeners.append(listener)

    def _emit(self, event: RobotEvent) -> None:
        for listener in list(self._listeners):
            try:
                listener(event)
            except Exception:  # a broken listener must not stop the control loop
                log.exception("robot event listener failed")

    def connect(self) -> None:
        if self._running.is_set():
            return
        # Warm up the retargeting path (first numpy/scipy calls are slow) so the first command
        # is as prompt as every later one.
        warm = np.tile(
            [0.2, 0.1, -0.5, 0.2, 0.0, -0.25, -0.2, 0.1, -0.5, -0.2, 0.0, -0.25], (40, 1)
        )
        retarget_trajectory(warm, rate_hz=20.0)
        StreamRetargeter().update(warm[0], t_s=0.0)
        q = np.asarray(self._open(), dtype=np.float64)
        with self._lock:
            self._measured = q.copy()
            self._limiter.reset(q)
            self._target = q.copy()
        self._running.set()
        self._thread = threading.Thread(target=self._loop, name=f"{self.kind}-control", daemon=True)
        self._thread.start()

    def disconnect(self) -> None:
        if not self._running.is_set():
            return
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._stop_speech()
        self._close()

    def _require_active(self) -> None:
        if not self._running.is_set():
            raise RobotError("not_connected", "robot is not connected")
        if self._mode in (RobotMode.STOPPED, RobotMode.STOPPING):
            raise RobotError(
                "stopped",
                f"robot is stopped ({self._stopped_reason or 'stop'}); send resume first",
            )

    def _start_probe(self, received: float) -> None:
        self._probe = (received, self._measured.copy(), False)

    def perform(self, behavior: Behavior, *, received_s: float | None = None) -> PerformReport:
        return self.finish_perform(self.begin_perform(behavior, received_s=received_s))

    def prepare(self, behavior: Behavior) -> RetargetReport:
        """Retarget ``behavior`` ahead of its perform (moves nothing; tens of ms, call it off
        the control path). A later perform with the same name and frames starts from it."""
        frames = np.asarray(behavior.frames, dtype=np.float64).reshape(-1, N_CHANNELS)
        if behavior.rate_hz <= 0:
            raise RobotError("bad_request", "rate_hz must be positive")
        scale = estimate_body_scale(frames)
        positions, report = retarget_trajectory(frames, rate_hz=behavior.rate_hz, scale=scale)
        with self._lock:
            self._prepared[behavior.name] = _Prepared(
                frames.copy(), behavior.rate_hz, scale, positions, report
            )
            self._prepared.move_to_end(behavior.name)
            while len(self._prepared) > PREPARED_KEEP:
                self._prepared.popitem(last=False)
        return report

    def _prepared_for(self, behavior: Behavior, frames: np.ndarray) -> _Prepared | None:
        with self._lock:
            prepared = self._prepared.get(behavior.name)
        if prepared is not None and prepared.matches(frames, behavior.rate_hz):
            return prepared
        return None  # never prepared, or the same name with other data: retarget afresh

    def begin_perform(self, behavior: Behavior, *, received_s: float | None = None) -> _Starting:
        """Phase 1 of ``perform`` (a few ms; well under one with a prepared behavior): start
        moving towards the first pose. The server calls it on its event loop, then
        ``finish_perform`` (in a worker thread unless the behavior was prepared)."""
        received = time.perf_counter() if received_s is None else received_s
        frames = np.asarray(behavior.frames, dtype=np.float64).reshape(-1, N_CHANNELS)
        if behavior.rate_hz <= 0:
            raise RobotError("bad_request", "rate_hz must be positive")
        prepared = self._prepared_for(behavior, frames)
        first_pose = None
        if prepared is not None:
            scale = prepared.scale
            if np.isfinite(frames).any():
                first_pose = prepared.positions_rad[0]  # where its trajectory starts
        else:
            scale = estimate_body_scale(frames)
            # Start moving towards (about) the first pose at once; the whole trajectory (tens
            # to hundreds of ms for a long trial) is retargeted while the robot is on its way.
            first_pose = lead_in_pose_rad(frames, scale=scale)
        with self._lock:
            self._require_active()
            if self._mode is RobotMode.PERFORMING and self._behavior is not None:
                self._emit(RobotEvent("done", self._behavior.name, "interrupted"))
            self._perform_token += 1
            token = self._perform_token
            self._trajectory = None
            self._behavior = behavior
            self._pending_speech = []
            self._preparing = True
            self._mode = RobotMode.PERFORMING
            lead = 0.0
            if first_pose is not None:
                self._target = first_pose
                self._target_velocity = np.zeros(kin.N_JOINTS)
                lead = lead_in_s(self._limiter.positions_rad, first_pose, limits=self.limits)
            origin = self._clock_s + lead
            self._start_probe(received)
            self._announce = (behavior.name, received)
        self._wake.set()
        return _Starting(behavior, frames, scale, token, origin, lead, prepared)

    def finish_perform(self, starting: _Starting) -> PerformReport:
        """Phase 2 of ``perform``: retarget the whole trajectory (unless it was prepared) and
        hand it to the control loop."""
        behavior, frames, scale, token = (
            starting.behavior,
            starting.frames,
            starting.scale,
            starting.token,
        )
        origin, lead = starting.origin_s, starting.lead_in_s
        # Prepared at the start, or since (a preparation under way when the perform came).
        prepared = starting.prepared or self._prepared_for(behavior, frames)
        if prepared is not None:
            positions, report = prepared.positions_rad, prepared.report
        else:
            positions, report = retarget_trajectory(frames, rate_hz=behavior.rate_hz, scale=scale)
        with self._lock:
            if token != self._perform_token or self._mode is not RobotMode.PERFORMING:
                raise RobotError("interrupted", "behavior was replaced or stopped while starting")
            origin = max(origin, self._clock_s)
            if starting.prepared is None and len(positions):
                # The lead-in aimed at an approximation: give the arm time to reach the exact
                # first pose before the trajectory's clock starts.
                origin = max(
                    origin,
                    self._clock_s
                    + lead_in_s(self._limiter.positions_rad, positions[0], limits=self.limits),
                )
            traj = (
                JointTrajectory(positions, behavior.rate_hz, start_s=origin)
                if len(positions)
                else None
            )
            self._trajectory = traj
            self._pending_speech = sorted(behavior.speech, key=lambda u: u.start_s)
            self._speech_origin_s = origin
            self._preparing = False
        if report.n_reach_clamped or report.n_lost_frames:
            self._emit(
                RobotEvent(
                    "clamped",
                    behavior.name,
                    f"{report.n_reach_clamped} arm-frames out of reach (clamped), "
                    f"{report.n_lost_frames} frames with lost tracking (held)",
                    {"reach_clamped": report.n_reach_clamped, "lost": report.n_lost_frames},
                )
            )
        return PerformReport(
            behavior=behavior.name,
            n_frames=len(frames),
            duration_s=traj.duration_s if traj is not None else 0.0,
            lead_in_s=lead,
            retarget=report,
            starts_at_s=origin,
            positions_rad=positions,
        )

    def follow(self, frame: np.ndarray, *, t_s: float, received_s: float | None = None) -> None:
        received = time.perf_counter() if received_s is None else received_s
        frame = np.asarray(frame, dtype=np.float64).reshape(N_CHANNELS)
        with self._lock:
            self._require_active()
            if self._mode is not RobotMode.FOLLOWING:
                if self._mode is RobotMode.PERFORMING and self._behavior is not None:
                    self._emit(
                        RobotEvent("done", self._behavior.name, "interrupted by teleoperation")
                    )
                self._stream.reset()
                self._preparing = False
                self._trajectory = None
                self._behavior = None
                self._mode = RobotMode.FOLLOWING
            result = self._stream.update(frame, t_s=t_s)
            self._target = result.positions_rad
            self._target_velocity = np.zeros(kin.N_JOINTS)
            self._last_follow_s = self._clock_s
            if any(result.arms_tracked):
                self._start_probe(received)
            now = self._clock_s
        if (
            result.reach_clamped or not all(result.arms_tracked)
        ) and now - self._last_clamp_event_s > 1.0:
            self._last_clamp_event_s = now
            self._emit(
                RobotEvent(
                    "clamped",
                    None,
                    "target out of reach (clamped)"
                    if result.reach_clamped
                    else "tracking lost (holding pose)",
                    {
                        "reach_clamped": result.reach_clamped,
                        "arms_tracked": list(result.arms_tracked),
                    },
                )
            )

    def say(self, text: str) -> None:
        text = text.strip()
        if not text:
            raise RobotError("bad_request", "nothing to say")
        dropped = None
        with self._lock:
            self._require_active()
            if len(self._live_speech) >= LIVE_SPEECH_QUEUE:
                dropped = self._live_speech.popleft()
            # Only the speech queue changes: mode, target and the follow stream stay as they are.
            self._live_speech.append(text)
        if dropped is not None:
            self._emit(RobotEvent("speech", None, "dropped", {"text": dropped, "state": "dropped"}))

    def stop(self, *, reason: str = "requested") -> None:
        with self._lock:
            if self._mode in (RobotMode.STOPPED, RobotMode.STOPPING):
                return
            behavior = self._behavior.name if self._behavior is not None else None
            self._mode = RobotMode.STOPPING
            self._preparing = False
            self._stopped_reason = reason
            self._trajectory = None
            self._behavior = None
            self._pending_speech = []
            self._live_speech.clear()
            self._target = kin.REST_POSITIONS_RAD.copy()
            self._target_velocity = np.zeros(kin.N_JOINTS)
            self._speaking = None
        self._stop_speech()
        self._emit(RobotEvent("stopped", behavior, reason))

    def resume(self) -> None:
        with self._lock:
            if self._mode not in (RobotMode.STOPPED, RobotMode.STOPPING):
                return
            self._mode = RobotMode.IDLE
            self._stopped_reason = None
            self._target = self._limiter.positions_rad.copy()
        self._emit(RobotEvent("resumed"))

    def set_body_scale(self, scale: BodyScale | None) -> None:
        """Fix the teleoperation body scale (None: estimate it from the stream)."""
        with self._lock:
            self._stream = StreamRetargeter(scale=scale)

    def state(self) -> RobotState:
        with self._lock:
            progress = 0.0
            if self._trajectory is not None and self._mode is RobotMode.PERFORMING:
                span = max(self._trajectory.end_s - self._trajectory.start_s, 1e-9)
                progress = float(np.clip((self._clock_s - self._trajectory.start_s) / span, 0, 1))
            rt = 0.0
            if len(self._rt_window) >= 2:
                (w0, c0), (w1, c1) = self._rt_window[0], self._rt_window[-1]
                rt = (c1 - c0) / (w1 - w0) if w1 > w0 else 0.0
            return RobotState(
                t_s=self._clock_s,
                mode=self._mode,
                joint_names=kin.JOINT_NAMES,
                positions_rad=self._measured.copy(),
                commanded_rad=self._limiter.positions_rad.copy(),
                behavior=self._behavior.name if self._behavior is not None else None,
                progress=progress,
                speaking=self._speaking,
                stopped_reason=self._stopped_reason,
                connected=self._running.is_set(),
                realtime_factor=rt,
                control_overruns=self._overruns,
                command_to_motion_ms=self._cmd_to_motion_ms,
                command_to_setpoint_ms=self._cmd_to_setpoint_ms,
            )

    # --- control loop ------------------------------------------------------------------------
    def _loop(self) -> None:
        dt = 1.0 / self.control_hz
        next_t = time.perf_counter()
        while self._running.is_set():
            try:
                self._tick(dt)
            except Exception as exc:  # report, go limp-safe (hold), keep the loop alive
                log.exception("control tick failed")
                self._emit(RobotEvent("error", None, f"control loop: {exc}"))
                time.sleep(0.05)
            next_t += dt
            behind = time.perf_counter() - next_t
            if behind > self.catch_up_s:
                self._overruns += 1
                next_t = time.perf_counter()  # too far behind: resynchronise, lose that time
            elif behind < 0 and self._wake.wait(-behind):
                self._wake.clear()  # a perform arrived: tick now, the schedule stays
            # else: behind by less than catch_up_s: tick again at once to catch up (a starved
            # simulation keeps its clock on the wall clock)

    def _tick(self, dt: float) -> None:
        events: list[RobotEvent] = []
        speak: list[str] = []
        with self._lock:
            t = self._clock_s
            target, ff = self._target, self._target_velocity
            if self._mode is RobotMode.PERFORMING and not self._preparing:
                assert self._behavior is not None
                if self._trajectory is not None:
                    target, ff = self._trajectory.sample(t)
                while (
                    self._pending_speech
                    and t >= self._speech_origin_s + self._pending_speech[0].start_s
                ):
                    speak.append(self._pending_speech.pop(0).text)
                # Done once the limited motion has caught up with the last frame (it lags when
                # the recording is faster than the limits), or 2 s after the recording ends.
                motion_done = self._trajectory is None or (
                    t >= self._trajectory.end_s
                    and (
                        np.abs(self._limiter.positions_rad - target).max() < 0.01
                        or t >= self._trajectory.end_s + 2.0
                    )
                )
                if (
                    motion_done
                    and not self._pending_speech
                    and self._speaking is None
                    and not speak
                ):
                    events.append(RobotEvent("done", self._behavior.name, "completed"))
                    self._target = target
                    self._target_velocity = np.zeros(kin.N_JOINTS)
                    self._mode = RobotMode.IDLE
                    self._trajectory = None
                    self._behavior = None
            elif self._mode is RobotMode.FOLLOWING and t - self._last_follow_s > self.follow_hold_s:
                self._mode = RobotMode.IDLE  # the stream ended; keep holding the pose
            if self._live_speech and self._speaking is None and not speak:
                speak.append(self._live_speech.popleft())  # live phrases queue, never overlap
            cmd = self._limiter.step(target, dt_s=dt, target_velocity_rad_s=ff)
            announce, self._announce = self._announce, None
            if announce is not None and self._mode is not RobotMode.PERFORMING:
                announce = None  # stopped or replaced by a follow before it started
            velocities = self._limiter.velocities_rad_s.copy()
            if self._mode is RobotMode.STOPPING:
                settled = (
                    np.abs(cmd - kin.REST_POSITIONS_RAD).max() < 1e-3
                    and np.abs(velocities).max() < 1e-2
                )
                if settled:
                    self._mode = RobotMode.STOPPED
            if self._speaking is not None and t >= self._speaking_until_s:
                events.append(
                    RobotEvent("speech", None, "end", {"text": self._speaking, "state": "end"})
                )
                self._speaking = None
        self._send_joint_command(cmd, velocities)
        self._advance(dt)
        measured = np.asarray(self._read_joint_positions_rad(), dtype=np.float64)
        wall = time.perf_counter()
        for text in speak:
            duration = self._say(text) if self.speak_aloud else self._estimate(text)
            with self._lock:
                self._speaking = text
                self._speaking_until_s = self._clock_s + dt + duration
            events.append(
                RobotEvent(
                    "speech",
                    None,
                    "start",
                    {"text": text, "state": "start", "duration_s": duration},
                )
            )
        with self._lock:
            self._measured = measured
            self._clock_s += dt
            probe = self._probe
            if probe is not None:
                t_recv, q0, seen = probe
                if not seen and np.abs(cmd - q0).max() > MOTION_THRESHOLD_RAD:
                    self._cmd_to_setpoint_ms = (wall - t_recv) * 1e3
                    seen = True
                    self._probe = (t_recv, q0, True)
                if np.abs(measured - q0).max() > MOTION_THRESHOLD_RAD:
                    self._cmd_to_motion_ms = (wall - t_recv) * 1e3
                    self._probe = None
                elif wall - t_recv > 2.0:
                    self._probe = None  # the command did not move anything (already there)
            self._rt_window.append((wall, self._clock_s))
            while len(self._rt_window) > 2 and wall - self._rt_window[0][0] > 2.0:
                self._rt_window.pop(0)
        if announce is not None:
            # After the clock and measurements moved on: a state read now shows this setpoint.
            events.insert(
                0,
                RobotEvent(
                    "started",
                    announce[0],
                    "first setpoint out",
                    {"command_to_setpoint_ms": round((wall - announce[1]) * 1e3, 2)},
                ),
            )
        for event in events:
            self._emit(event)

    @staticmethod
    def _estimate(text: str) -> float:
        from robot_bridge.speech import estimate_duration_s

        return estimate_duration_s(text)
