"""Wire messages of live sessions (protocol ``tlfd.live/1``), all in one place.

**Input streams** — ``WS /api/v1/live/{id}/stream/{source}``, ``source`` = ``wizard`` (the
wizard's tracked upper body and speech; in Record mode the robot imitates it) or
``participant`` (the child). Any tracker or speech recogniser can feed it; each text message
is one JSON object shaped as in the bundle format, or a JSON list of them (a batch)::

    {"type": "frame", "t": 12.35, "frame": [12 numbers or null, ...] | null}
    {"type": "phrase", "start": 3.9, "end": 4.4, "text": "sad", "confidence": 0.8}
    {"type": "event", "t": 5.1, "event": "prompt_level", "value": 2}     (wizard only)

Times are session seconds (``clock_s`` of ``GET /api/v1/live/{id}`` is the current one);
omit ``t`` (or ``start``/``end``) and the server stamps the arrival time. A frame holds the
bundle's 12 joint channels in metres (``null`` where tracking was lost). The server answers
each message it could not take with ``{"type": "error", "detail": ...}`` and keeps the
connection; ``{"type": "ping"}`` is answered ``{"type": "pong"}`` once everything sent before
it was taken. ``POST /api/v1/live/{id}/stream/{source}`` is the REST twin (a JSON list).

**Console** — ``WS /api/v1/live/{id}/console`` pushes (server to browser)::

    {"type": "state", "session": {...}, "state": {...}}   whenever anything changes
    {"type": "frames", "source": "participant", "frames": [[t, frame], ...]}   (decimated, 10 Hz)
    {"type": "phrase", "source": "participant", "phrase": {...}}
    {"type": "ack", "command_id": ..., "ok": true, "result": {...}}      (or ok false + status, detail)
    {"type": "error", "status": 409, "detail": ...}                     (then closed, code 4409)

and takes :class:`Command` messages (browser to server): ``{"type": "command", "command_id":
"<unique>", "command": {"kind": "accept", "suggestion_id": ...}}``. ``command_id`` makes a
command idempotent: a console that reconnects resends what was not acknowledged, and a command
seen before answers its first result again, so nothing is recorded twice. The REST twin is
``POST /api/v1/live/{id}/commands``.

A suggestion is pushed the moment a participant's phrase arrives in the response window (or
a gesture of theirs ends): ``state.pending`` is a stored suggestion (id, neighbors,
alternatives) with ``state.pending_final`` false while the response may still change it
(phase ``waiting``; a newer one supersedes it, listed in ``state.superseded``); once the
participant has been quiet for 1 s, or at the window's deadline, it is final
(``pending_final`` true, ``final_at``, phase ``deciding``). Either may be accepted; an accept
of a superseded suggestion is refused (409, nothing recorded); auto-accept only takes a final
one.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from backend.demonstrations import N_CHANNELS

PROTOCOL = "tlfd.live/1"
SOURCES = ("wizard", "participant")
REWARDS = ("game", "video", "song")


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid")


class FrameIn(_Message):
    """One tracked frame: the bundle's 12 channels (hands, elbows; metres), null where lost."""

    type: Literal["frame"] = "frame"
    t: float | None = Field(default=None, ge=0, description="session seconds; omit: arrival")
    frame: list[float | None] | None

    @field_validator("frame")
    @classmethod
    def _twelve(cls, v: list[float | None] | None) -> list[float | None] | None:
        if v is not None and len(v) != N_CHANNELS:
            raise ValueError(f"a frame holds {N_CHANNELS} numbers, got {len(v)}")
        if v is not None and any(x is not None and abs(x) > 10 for x in v):
            raise ValueError("joint positions are metres from the shoulders (|x| <= 10)")
        return v


class PhraseIn(_Message):
    """One recognised phrase, as in the bundle's ``*_phrases``."""

    type: Literal["phrase"] = "phrase"
    start: float | None = Field(default=None, ge=0)
    end: float | None = Field(default=None, ge=0)
    text: str = Field(min_length=1, max_length=500)
    confidence: float | None = Field(default=None, ge=0, le=1)


class EventIn(_Message):
    """A console event (a button on a hardware console, or a foot pedal)."""

    type: Literal["event"] = "event"
    t: float | None = Field(default=None, ge=0)
    event: Literal["trial_start", "prompt_level", "reward"]
    value: int | str | None = None


StreamMessage = Annotated[FrameIn | PhraseIn | EventIn, Field(discriminator="type")]

MAX_BATCH = 5000
"""Messages one stream post or WebSocket text may carry (over four minutes of 20 Hz frames):
a client's bug sending hours at once is refused by name, not taken into memory."""

StreamBatch = Annotated[list[StreamMessage], Field(max_length=MAX_BATCH)]


# --------------------------------------------------------------------------- console commands


class Accept(_Message):
    """Accept the pending suggestion (Enter / space in the console)."""

    kind: Literal["accept"]
    suggestion_id: str = Field(description="the suggestion being accepted (refused if stale)")
    how: Literal["accept", "auto"] = "accept"


class Choose(_Message):
    """Perform another behavior: an alternative (number keys) or one from the search box."""

    kind: Literal["choose"]
    suggestion_id: str
    behavior: int | Literal["End"]
    how: Literal["alternative", "search"] = "alternative"


class NewTrial(_Message):
    """Start a trial; ``skill`` omitted: the console picks one of today's skills at random."""

    kind: Literal["new_trial"]
    skill: int | None = None


class PromptLevel(_Message):
    kind: Literal["prompt_level"]
    level: int = Field(ge=1, le=4)


class Reward(_Message):
    kind: Literal["reward"]
    reward: Literal["game", "video", "song"]


class Perform(_Message):
    """Make the robot perform a behavior outside a suggestion (Record mode, or the S^D again)."""

    kind: Literal["perform"]
    behavior: int


class Stop(_Message):
    """Emergency stop: the robot halts at once and goes to rest; the loop pauses."""

    kind: Literal["stop"]


class Resume(_Message):
    kind: Literal["resume"]


class End(_Message):
    """End the session: the recording is written to the store as a demonstration."""

    kind: Literal["end"]


class Correct(_Message):
    """Correct a decision logged by mistake (a new decision that supersedes it)."""

    kind: Literal["correct"]
    decision_id: int
    behavior: int | Literal["End"]


class Options(_Message):
    """Change the session's options while it runs (auto-accept of certain suggestions)."""

    kind: Literal["options"]
    auto_accept_s: float | None = Field(default=None, ge=0.5, le=60)


Command = Annotated[
    Accept
    | Choose
    | NewTrial
    | PromptLevel
    | Reward
    | Perform
    | Stop
    | Resume
    | End
    | Correct
    | Options,
    Field(discriminator="kind"),
]


class CommandIn(BaseModel):
    """A console command with its idempotency key."""

    command_id: str = Field(min_length=1, max_length=64)
    command: Command


class ConsoleMessage(BaseModel):
    type: Literal["command"]
    command_id: str = Field(min_length=1, max_length=64)
    command: Command


# --------------------------------------------------------------------------- starting sessions


class SimulatedParticipantIn(BaseModel):
    """Attach the simulator's participant (``backend.simulation``) as the participant stream."""

    seed: int = 0
    share_correct: float = Field(0.5, ge=0, le=1)


class LiveSessionIn(BaseModel):
    mode: Literal["record", "assist"] = "assist"
    participant: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    model_id: int | None = Field(
        default=None, description="assist: the model version (default: the active one)"
    )
    skills: list[int] = Field(
        default_factory=list, max_length=50, description="today's target skills (default: all)"
    )
    response_window_s: float | None = Field(
        default=None, gt=0.5, le=30, description="default: the policy's response_window_s"
    )
    auto_accept_s: float | None = Field(
        default=None, ge=0.5, le=60, description="accept certain suggestions after N s (off)"
    )
    simulated_participant: SimulatedParticipantIn | None = None


class ReplayIn(BaseModel):
    """Replay a stored session's stream as a stand-in live source."""

    session_id: str = Field(min_length=1, max_length=200)
    source: Literal["wizard", "participant"]
    speed: float = Field(1.0, gt=0, le=20)


def dump(msg: BaseModel) -> dict[str, Any]:
    return msg.model_dump(mode="json")
