"""The bridge protocol ``tlfd.bridge/1``: JSON messages over one WebSocket, ``ws://127.0.0.1:<port>/``.

Every message is one JSON object with a ``type``. The bridge greets each connection with
``welcome``. Commands carrying an ``id`` are answered by one ``ack`` with the same ``id``
(``ok`` false plus an ``error`` code on refusal); ``follow`` frames are fire-and-forget
(a live stream must not wait for round trips) and ``heartbeat`` is answered by nothing but
keeps the watchdog fed. The bridge pushes ``state`` at a fixed rate (default 20 Hz) and
``event`` messages as things happen. When a ``perform`` has put out its first joint setpoint
(the very next control tick) the bridge pushes ``event`` {kind: started} and a ``state`` at
once, without waiting for the next state period.

Backend → bridge
    ``hello``      {client}                                  optional introduction
    ``perform``    {id, behavior, joints?, speech[], replace} run an action / a whole trial
    ``prepare``    {id?, behavior, joints?, speech[]}         retarget a behavior ahead of its
                                                              ``perform`` (moves nothing); a
                                                              perform of the same name and
                                                              frames then starts at once;
                                                              acked only with an id
    ``follow``     {t_s, frame, who}                          one live 12-channel frame
    ``say``        {id?, text}                                say a phrase now, the motion
                                                              untouched (the wizard's live
                                                              speech); acked only with an id,
                                                              else refusals come as ``event``
                                                              {kind: error}
    ``stop``       {id, reason}                               smooth stop to rest (latched)
    ``resume``     {id}                                       un-latch a stop
    ``heartbeat``  {t_s}                                      watchdog keep-alive
    ``get_state``  {id}                                       answered with ack + state

Bridge → backend
    ``welcome``    {protocol, robot, joint_names, viser_url, watchdog_s}
    ``ack``        {id, ok, error?, detail, report?}
    ``state``      {t_s, mode, positions_rad, ...}
    ``event``      {kind, behavior?, detail, data}   kinds: started, speech, clamped, done,
                                                     stopped, resumed, watchdog, error
                                                     (speech detail: start, end, or dropped
                                                     when live phrases pile up)

``say``, ``prepare`` and the ``started`` event are later additions to ``tlfd.bridge/1``, all
optional: an older bridge refuses the two messages as ``bad_request`` (the backend sends them
without an id, so nothing waits on it and performs work as before), and clients ignore event
kinds they do not know.

Error codes in ``ack.error``: ``bad_request`` (invalid message), ``unknown_behavior``
(``perform`` without ``joints``/``speech`` for a name the bridge has not seen), ``stopped``
(the robot is latched after ``stop`` or the watchdog: send ``resume``), ``not_connected``,
``internal``.

Joint frames use the demonstration format's 12 channels (left hand, left elbow, right hand,
right elbow; x, y, z; metres; demonstrator's body frame: x left, y forward, z up, origin
between the shoulders); ``null`` for a lost number or a lost frame.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, field_validator

PROTOCOL = "tlfd.bridge/1"
N_CHANNELS = 12

Frame = list[float | None] | None


def _check_frame(frame: Frame, where: str) -> Frame:
    if frame is None:
        return None
    if len(frame) != N_CHANNELS:
        raise ValueError(f"{where}: expected {N_CHANNELS} numbers, got {len(frame)}")
    for v in frame:
        if v is not None and not math.isfinite(v):
            raise ValueError(f"{where}: non-finite number (use null for lost tracking)")
    return frame


class _Message(BaseModel):
    model_config = ConfigDict(extra="ignore")


# --- backend → bridge ------------------------------------------------------------------------
class Hello(_Message):
    type: Literal["hello"] = "hello"
    client: str = "backend"
    protocol: str = PROTOCOL


class JointFrames(_Message):
    """A recorded joint stream: frame ``i`` at ``t0 + i / rate_hz`` (seconds)."""

    t0: float = 0.0
    rate_hz: float = Field(default=20.0, gt=0, le=1000)
    frames: list[Frame]

    @field_validator("frames")
    @classmethod
    def _frames(cls, frames: list[Frame]) -> list[Frame]:
        for i, f in enumerate(frames):
            _check_frame(f, f"frames[{i}]")
        return frames


class Speech(_Message):
    text: str
    start_s: float = Field(
        default=0.0, ge=0, description="Seconds after the behavior's motion starts."
    )


class Perform(_Message):
    """Perform an action (or a whole trial: one joint stream, several utterances).

    Without ``joints`` and ``speech`` the bridge replays the last data it received under the
    same ``behavior`` name (``unknown_behavior`` if none).
    """

    type: Literal["perform"] = "perform"
    id: str
    behavior: str
    joints: JointFrames | None = None
    speech: list[Speech] = Field(default_factory=list)


class Prepare(_Message):
    """Retarget a behavior ahead of its ``perform`` and keep it under its name (moves
    nothing): the console prepares what it suggests, so an accept starts without retargeting.
    A later ``perform`` of that name with the same frames (or with none) uses it."""

    type: Literal["prepare"] = "prepare"
    id: str | None = Field(
        default=None, description="With an id the bridge acks; without, no answer."
    )
    behavior: str
    joints: JointFrames | None = None
    speech: list[Speech] = Field(default_factory=list)


class Follow(_Message):
    """One live frame of the wizard (drives the robot) or the participant (shown in the view)."""

    type: Literal["follow"] = "follow"
    t_s: float | None = Field(
        default=None, description="Sender's clock, seconds; used for smoothing."
    )
    frame: Frame
    who: Literal["wizard", "participant"] = "wizard"

    @field_validator("frame")
    @classmethod
    def _frame(cls, frame: Frame) -> Frame:
        return _check_frame(frame, "frame")


class Say(_Message):
    """Say a phrase now, beside whatever moves (teleoperation: the wizard's speech, as it is
    recognised). Motion and mode are untouched; a phrase arriving while another is said
    follows it."""

    type: Literal["say"] = "say"
    id: str | None = Field(
        default=None, description="With an id the bridge acks; without, no answer."
    )
    text: str = Field(min_length=1, max_length=500)


class Stop(_Message):
    type: Literal["stop"] = "stop"
    id: str | None = None
    reason: str = "requested"


class Resume(_Message):
    type: Literal["resume"] = "resume"
    id: str | None = None


class Heartbeat(_Message):
    type: Literal["heartbeat"] = "heartbeat"
    t_s: float | None = None


class GetState(_Message):
    type: Literal["get_state"] = "get_state"
    id: str | None = None


ClientMessage = Annotated[
    Hello | Perform | Prepare | Follow | Say | Stop | Resume | Heartbeat | GetState,
    Field(discriminator="type"),
]
CLIENT_MESSAGE: TypeAdapter[ClientMessage] = TypeAdapter(ClientMessage)


# --- bridge → backend ------------------------------------------------------------------------
class Welcome(_Message):
    type: Literal["welcome"] = "welcome"
    protocol: str = PROTOCOL
    robot: str
    joint_names: list[str]
    viser_url: str | None = None
    watchdog_s: float


class RetargetSummary(_Message):
    n_frames: int
    n_lost_frames: int
    n_reach_clamped: int
    n_joint_limited: int
    hand_error_median_m: float | None
    hand_error_p95_m: float | None
    demonstrator_arm_length_m: float
    scale_to_nao: float


class PerformSummary(_Message):
    behavior: str
    duration_s: float
    lead_in_s: float
    starts_at_s: float
    retarget: RetargetSummary


class Ack(_Message):
    type: Literal["ack"] = "ack"
    id: str | None
    ok: bool
    error: str | None = None
    detail: str = ""
    report: PerformSummary | None = None


class State(_Message):
    type: Literal["state"] = "state"
    t_s: float
    mode: str
    joint_names: list[str]
    positions_rad: list[float]
    commanded_rad: list[float]
    behavior: str | None
    progress: float
    speaking: str | None
    stopped_reason: str | None
    connected: bool
    realtime_factor: float
    control_overruns: int
    command_to_motion_ms: float | None
    command_to_setpoint_ms: float | None


class Event(_Message):
    type: Literal["event"] = "event"
    kind: str
    behavior: str | None = None
    detail: str = ""
    data: dict[str, Any] = Field(default_factory=dict)


ServerMessage = Annotated[Welcome | Ack | State | Event, Field(discriminator="type")]
SERVER_MESSAGE: TypeAdapter[ServerMessage] = TypeAdapter(ServerMessage)


def finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None
