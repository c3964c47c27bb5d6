"""Live console sessions (paper §III-C recording, §V-A supervised autonomy).

A live session is a row (``live_sessions``) plus what its sources streamed, appended as it
arrives (``live_stream_chunks``, flushed every half second), and an in-memory
:class:`LiveRuntime` that runs the loop:

    new trial -> skill (the wizard's pick, or one of today's skills at random) -> the robot
    performs the skill's S^D -> the response window (``response_window_s`` after the action
    ends) -> the policy suggests (stored with ``live_session_id``) -> the wizard accepts or
    overrides (a stored decision) -> the robot performs the chosen behavior -> ... until
    ``End`` -> next trial.

A suggestion is asked the moment the participant's response gives it something new: each
phrase that arrives in the response window, and each gesture when it ends, yields a stored
suggestion pushed to the console at once as a *provisional* one (``state.pending_final`` false,
phase ``waiting``), superseding the one before it. The response is over when the participant
has been quiet for ``QUIET_S`` (a second phrase or a gesture still counts), or at the window's
deadline: the suggestion becomes *final* (phase ``deciding``) -- the current one, when nothing
was heard or seen since it was asked, else one asked then. The wizard may decide on either;
an accept names the suggestion the console showed, and one superseded before the accept
arrived is refused (nothing recorded), so a decision is never recorded against a suggestion
the wizard did not see. Auto-accept only ever takes a final suggestion.

In Record mode there is no policy: the wizard's stream is the robot's (the robot imitates
it live and says each of the wizard's phrases as it arrives; the bundle's ``robot_phrases``
are those phrases) and the console logs the wizard's toggles. Ending a session writes
everything as a new demonstration bundle in the store (``stored_session_key``), without
annotations.

The loop's state is saved with every transition (``live_sessions.state``), so a reloaded
page, a reconnected WebSocket or a restarted service picks the session up where it was.
Every command carries an id; a command seen before returns its first result, so a console
that resends after a dropped connection never records a decision twice.

The robot is reached through ``app.state.robot`` (:class:`backend.services.robot.RobotLink`).
A robot that is missing, down or refusing never blocks the loop or loses a decision: the
decision is stored first, the command is sent with a timeout, and the failure is shown in the
console (``state.robot``) while the session goes on recording.
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import dataclasses
import logging
import math
import random
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any, TypeGuard

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.config import Settings
from backend.db.live_models import LiveSession, LiveStreamChunk
from backend.db.models import ModelVersion, utcnow
from backend.db.session import session_scope
from backend.demonstrations.bundle import (
    Demonstration,
    Event,
    JointStream,
    Phrase,
    SessionInfo,
)
from backend.learning.recordings import child_utterances
from backend.learning.states import END, PolicyInputError
from backend.live import protocol as wire
from backend.services import policy as policy_service
from backend.services.audit import record_audit
from backend.services.embedding import shared_embedder
from backend.services.models import ModelNotFoundError, active_version_id, get_version
from backend.services.sessions import import_demonstration

log = logging.getLogger(__name__)

RATE_HZ = 20.0  # the grid the stored bundle's streams are written on
FLUSH_S = 0.5  # streamed data reaches the database at least this often
TICK_S = 0.05
PUSH_FRAMES_HZ = 10.0  # the console's skeleton view is decimated to this rate
QUIET_S = 1.0  # the response has ended when the participant was quiet this long
GESTURE_PAUSE_S = 0.2  # hands still this long after moving: the gesture has ended
KEEP_SUPERSEDED = 20  # superseded suggestions remembered, to explain a late accept of one
ROBOT_TIMEOUT_S = 3.0
KEEP_COMMANDS = 500


class LiveSessionNotFoundError(LookupError):
    def __init__(self, live_id: int) -> None:
        super().__init__(f"no live session {live_id}")


class LiveConflictError(ValueError):
    """The command does not fit the session's state (nothing pending, another wizard, ended)."""


class LiveInputError(ValueError):
    """Bad input to a live session (unknown skill, a model that cannot be used, ...)."""


# --------------------------------------------------------------------------- helpers


def grid_frames(
    frames: Sequence[tuple[float, list[float | None] | None]],
    *,
    start_s: float,
    end_s: float,
    rate_hz: float = RATE_HZ,
) -> tuple[float, list[list[float | None] | None]]:
    """Timestamped frames put on a regular grid over ``[start_s, end_s)``: each grid slot takes
    the frame stamped nearest to it (within half a period); a slot no frame reached is ``None``
    (lost tracking, as the bundle format writes it)."""
    t0 = math.floor(start_s * rate_hz) / rate_hz
    n = max(0, math.ceil((end_s - t0) * rate_hz))
    out: list[list[float | None] | None] = [None] * n
    best = [math.inf] * n
    for t, frame in frames:
        i = round((t - t0) * rate_hz)
        if 0 <= i < n:
            err = abs(t - (t0 + i / rate_hz))
            if err < best[i] and err <= 0.5 / rate_hz + 1e-9:
                best[i] = err
                out[i] = frame
    return t0, out


def _stream(t0: float, frames: list[list[float | None] | None], rate_hz: float) -> JointStream:
    if not frames:
        return JointStream.empty(rate_hz)
    arr = np.array(
        [[np.nan] * 12 if f is None else [np.nan if v is None else v for v in f] for f in frames],
        dtype=np.float64,
    )
    lost = np.array([f is None for f in frames], dtype=bool)
    return JointStream(t0, rate_hz, arr, lost)


def _robot_status_dict(robot: Any) -> dict[str, Any]:
    if robot is None:
        return {
            "connected": False,
            "detail": "robot not connected: this service has no robot link (start the bridge)",
        }
    try:
        st = robot.status()
    except Exception as exc:  # a status call must never break the console
        return {"connected": False, "detail": f"robot status failed: {exc}"}
    out = (
        dataclasses.asdict(st)
        if dataclasses.is_dataclass(st) and not isinstance(st, type)
        else dict(st)
    )
    detail = str(out.get("detail") or "")
    if not out.get("connected") and "not connected" not in detail:
        # what the wizard reads first; the bridge's own reason after it
        out["detail"] = "robot not connected" + (f": {detail}" if detail else "")
    return out


def _tracked(values: list[float | None]) -> TypeGuard[list[float]]:
    return all(v is not None for v in values)


def _hands_speed(a: list[float | None], b: list[float | None], dt: float) -> float:
    """The faster hand's speed between two frames (m/s); 0 where a hand was lost."""
    best = 0.0
    for k in (0, 6):
        pa, pb = a[k : k + 3], b[k : k + 3]
        if not (_tracked(pa) and _tracked(pb)):
            continue
        d = math.dist(pa, pb)
        best = max(best, d / dt)
    return best


# --------------------------------------------------------------------------- model facts


@dataclasses.dataclass
class ModelFacts:
    """What the console needs from a model version, computed once per session."""

    version_id: int
    skills: list[dict[str, Any]]  # [{id, name, behaviors: [{id, name}], sd}]
    sd_of_skill: dict[int, int]
    response_window_s: float

    def skill(self, skill_id: int) -> dict[str, Any]:
        for s in self.skills:
            if s["id"] == skill_id:
                return s
        raise LiveInputError(
            f"skill {skill_id} is not a skill of model {self.version_id} "
            f"(choose one of {[s['id'] for s in self.skills]})"
        )

    def behavior_name(self, behavior: int) -> str:
        if behavior == END:
            return "End"
        for s in self.skills:
            for b in s["behaviors"]:
                if b["id"] == behavior:
                    return b["name"]
        return f"behavior {behavior}"


def sd_behaviors(row: ModelVersion) -> dict[int, list[int]]:
    """Per skill, its behaviors ordered by how often they open the skill's trials (the S^D
    first): the first non-deleted action of every trial of the model votes for its behavior."""
    trial_skill = {(s, int(t)): int(k) for s, t, k in row.trial_skills}
    first: dict[tuple[str, int], Any] = {}
    for a in row.actions:
        if a.deleted or a.behavior < 0:
            continue
        key = (a.session_key, a.trial_index)
        if key not in first or a.start_s < first[key].start_s:
            first[key] = a
    votes: dict[int, Counter[int]] = {}
    for key, a in first.items():
        skill = trial_skill.get(key, a.skill)
        if a.skill == skill:
            votes.setdefault(skill, Counter())[a.behavior] += 1
    return {s: [b for b, _ in c.most_common()] for s, c in votes.items()}


def model_facts(
    db: Session, registry: policy_service.PolicyRegistry, version_id: int
) -> ModelFacts:
    fitted = registry.get(db, version_id)  # fits the policy now, so the first suggestion is fast
    row = get_version(db, version_id, with_actions=True)
    performable = {a.behavior for a in row.actions if not a.deleted and not a.hidden}
    openers = sd_behaviors(row)
    skills, sd_of_skill = [], {}
    for s in sorted(fitted.behaviors_of_skill):
        behaviors = [b for b in fitted.behaviors_of_skill[s] if b != END]
        sd = next((b for b in openers.get(s, []) if b in performable), None)
        if sd is None:
            continue  # a skill whose trials cannot be opened is not offered
        sd_of_skill[s] = sd
        skills.append(
            {
                "id": s,
                "name": row.skill_names.get(str(s), f"skill {s}"),
                "sd": sd,
                "behaviors": [
                    {"id": b, "name": row.behavior_names.get(str(b), f"behavior {b}")}
                    for b in behaviors
                ]
                + [{"id": "End", "name": "End"}],
            }
        )
    params = (row.policy_params or {}).get("params") or {}
    return ModelFacts(version_id, skills, sd_of_skill, float(params.get("response_window_s", 6.0)))


def _version_usable(db: Session, version_id: int) -> str | None:
    """Why the model cannot serve this session any more, or None."""
    status = policy_service.version_status(db, version_id)
    if status is None:
        return f"model {version_id} was deleted during the session"
    if status != "ready":
        return f"model {version_id} was {status} during the session"
    return None


# --------------------------------------------------------------------------- the runtime


class ConsoleQueue:
    """One console connection's outgoing messages (a slow socket never holds up the loop)."""

    def __init__(self, user: str) -> None:
        self.user = user
        self.queue: asyncio.Queue[dict[str, Any] | None] = asyncio.Queue(maxsize=2000)

    def put(self, msg: dict[str, Any] | None) -> None:
        """``None`` tells the console's sender to close the connection."""
        with contextlib.suppress(asyncio.QueueFull):
            self.queue.put_nowait(msg)


def _empty_buffer() -> dict[str, list[Any]]:
    return {"frames": [], "phrases": [], "events": [], "actions": []}


def _new_state() -> dict[str, Any]:
    return {
        "phase": "idle",
        "trial": None,
        "last_action": None,
        "window_start_t": None,
        "deadline_t": None,
        "pending": None,
        "pending_at": None,
        # provisional (the response may still change it) until the response is over
        "pending_final": False,
        "final_at": None,
        "covers_t": None,  # the pending suggestion's state runs to this moment
        "superseded": [],
        "response": None,
        "score": {
            "suggestions": 0,
            "superseded": 0,
            "accepted": 0,
            "overridden": 0,
            "auto": 0,
            "certain": 0,
            "uncertain": 0,
            "certain_accepted": 0,
            "uncertain_accepted": 0,
            "corrected": 0,
        },
        "trials": [],
        "decisions": [],
        "commands": {},
        "notice": None,
        "model_lost": None,
        "trial_count": 0,
    }


class LiveRuntime:
    """The running loop of one live session (one per session per process)."""

    def __init__(self, hub: LiveHub, row: LiveSession, facts: ModelFacts | None) -> None:
        self.hub = hub
        self.id = row.id
        self.mode = row.mode
        self.participant = row.participant
        self.version_id = row.model_version_id
        self.skills = list(row.skills)
        self.options = dict(row.options)
        self.status = row.status
        self.controller = row.controller
        self.clock_origin = row.clock_origin
        self.created_at = row.created_at.isoformat()
        self.state: dict[str, Any] = copy.deepcopy(row.state) or _new_state()
        self.facts = facts
        self.buffers: dict[str, dict[str, list[Any]]] = {}
        self._buffers_lock = threading.Lock()
        self.lock = asyncio.Lock()
        self.consoles: list[ConsoleQueue] = []
        self.window_frames: list[tuple[float, list[float | None] | None]] = []
        self.window_phrases: list[dict[str, Any]] = []
        self._last_flush = time.monotonic()
        self._push_frames: dict[str, list[Any]] = {}
        self._last_push = 0.0
        self._active_since: float | None = None
        self._moving: list[tuple[float, list[float | None]]] = []
        self._robot_status: dict[str, Any] = _robot_status_dict(hub.robot)
        self._robot_checked = 0.0
        self._task: asyncio.Task[None] | None = None
        self.drivers: list[Any] = []  # simulated participant / replays, stopped with the session
        self.action_listeners: list[Callable[[dict[str, Any]], None]] = []
        self._rng = random.Random(row.id)
        self._sources_seen: dict[str, float] = {}
        self._received: dict[str, int] = {}
        self._prefetched: dict[int, dict[str, Any]] = {}
        self._wake = asyncio.Event()  # new response input: suggest now, not at the next tick
        self._gesture_last_t: float | None = None  # the last moving frame of a gesture
        self._asked_heard_t = -math.inf  # the response input the last provisional ask covered

    @property
    def model_version_id(self) -> int:
        """``version_id`` where it must be set: :meth:`LiveHub.create` gives every assist
        session its model, and only an assist session suggests, performs behaviors or records
        decisions (a record session has no suggestion to decide on, nor a decision to correct)."""
        assert self.version_id is not None, f"live session {self.id} has no model"
        return self.version_id

    # -- clock and summary ---------------------------------------------------------------

    def clock(self) -> float:
        return max(0.0, time.time() - self.clock_origin)

    @property
    def window_s(self) -> float:
        given = self.options.get("response_window_s")
        if given:
            return float(given)
        return self.facts.response_window_s if self.facts else 6.0

    def summary(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "mode": self.mode,
            "participant": self.participant,
            "model_id": self.version_id,
            "skills": self.skills,
            "status": self.status,
            "controller": self.controller,
            "options": self.options,
            "created_at": self.created_at,
            "clock_s": round(self.clock(), 3),
            "response_window_s": self.window_s,
            "model": None if self.facts is None else {"skills": self.facts.skills},
        }

    def public_state(self) -> dict[str, Any]:
        out = {k: v for k, v in self.state.items() if k != "commands"}
        out["robot"] = self._robot_status
        # per stream: seconds since it was last heard, and how many messages it sent
        out["sources"] = {
            s: {"silent_s": round(self.clock() - t, 1), "messages": self._received.get(s, 0)}
            for s, t in self._sources_seen.items()
        }
        return out

    def state_message(self) -> dict[str, Any]:
        return {"type": "state", "session": self.summary(), "state": self.public_state()}

    # -- consoles ------------------------------------------------------------------------

    def subscribe(self, q: ConsoleQueue) -> None:
        self.consoles.append(q)
        q.put(self.state_message())

    def unsubscribe(self, q: ConsoleQueue) -> None:
        with contextlib.suppress(ValueError):
            self.consoles.remove(q)

    def broadcast(self, msg: dict[str, Any]) -> None:
        for q in list(self.consoles):
            q.put(msg)

    def push_state(self) -> None:
        self.broadcast(self.state_message())

    # -- persistence ---------------------------------------------------------------------

    def _append(self, source: str, kind: str, item: Any) -> None:
        # The loop appends while a worker thread may be flushing: swap and append never interleave.
        with self._buffers_lock:
            self.buffers.setdefault(source, _empty_buffer())[kind].append(item)

    def _write(self, db: Session, *, flush_streams: bool = True) -> None:
        """Save the loop's state (and the streamed buffers) in the caller's transaction."""
        row = db.get(LiveSession, self.id)
        if row is None:
            raise LiveSessionNotFoundError(self.id)
        commands = self.state.get("commands", {})
        if len(commands) > KEEP_COMMANDS:  # the oldest ids are long past any resend
            self.state["commands"] = dict(list(commands.items())[-KEEP_COMMANDS:])
        row.state = copy.deepcopy(self.state)
        row.status = self.status
        row.controller = self.controller
        row.options = dict(self.options)
        if flush_streams:
            self._flush_into(db)

    def _flush_into(self, db: Session) -> None:
        with self._buffers_lock:
            buffers, self.buffers = self.buffers, {}
        for source, buf in buffers.items():
            if any(buf.values()):
                db.add(LiveStreamChunk(live_session_id=self.id, source=source, payload=buf))
        self._last_flush = time.monotonic()

    def _save_sync(self, flush_streams: bool = True) -> None:
        with session_scope(self.hub.settings) as db:
            self._write(db, flush_streams=flush_streams)

    async def save(self) -> None:
        await asyncio.to_thread(self._save_sync)

    async def flush(self) -> None:
        if not any(any(b.values()) for b in self.buffers.values()):
            self._last_flush = time.monotonic()
            return

        def run() -> None:
            with session_scope(self.hub.settings) as db:
                self._flush_into(db)

        await asyncio.to_thread(run)

    # -- streams -------------------------------------------------------------------------

    async def ingest(self, source: str, messages: Sequence[Any]) -> int:
        """Take messages of an input stream (``wizard`` or ``participant``); returns how many."""
        if source not in wire.SOURCES:
            raise LiveInputError(f"unknown source {source!r}; one of {wire.SOURCES}")
        if self.status == "ended":
            raise LiveConflictError(f"live session {self.id} has ended")
        now = self.clock()
        self._sources_seen[source] = now
        self._received[source] = self._received.get(source, 0) + len(messages)
        for m in messages:
            if isinstance(m, wire.FrameIn):
                t = now if m.t is None else m.t
                self._append(source, "frames", [round(t, 4), m.frame])
                self._push_frames.setdefault(source, []).append([round(t, 3), m.frame])
                if source == "participant":
                    self._on_child_frame(t, m.frame)
                elif self.mode == "record" and self.status == "active":
                    # teleoperation: the robot imitates the wizard's tracked body
                    robot = self.hub.robot
                    if robot is not None:
                        with contextlib.suppress(Exception):
                            await asyncio.wait_for(
                                robot.follow_frame(frame=m.frame, t_s=t), ROBOT_TIMEOUT_S
                            )
            elif isinstance(m, wire.PhraseIn):
                if source == "wizard" and self.mode == "record" and self.status == "active":
                    # teleoperation: the robot says the wizard's phrase, its arms still following
                    robot = self.hub.robot
                    if robot is not None:
                        with contextlib.suppress(Exception):
                            await asyncio.wait_for(robot.say_phrase(text=m.text), ROBOT_TIMEOUT_S)
                end = now if m.end is None else m.end
                start = m.start if m.start is not None else max(0.0, end - 0.5)
                phrase = {
                    "start": round(start, 3),
                    "end": round(max(end, start), 3),
                    "text": m.text,
                }
                if m.confidence is not None:
                    phrase["confidence"] = m.confidence
                self._append(source, "phrases", phrase)
                if source == "participant":
                    await self.hear(phrase, timed=m.start is not None)
                    self._active_since = self._active_since or start
                    self._mark_response(end, heard=True)
                self.broadcast({"type": "phrase", "source": source, "phrase": phrase})
            elif isinstance(m, wire.EventIn):
                if source != "wizard":
                    raise LiveInputError("only the wizard's stream carries console events")
                await self._event_from_stream(m)
        return len(messages)

    async def _event_from_stream(self, m: wire.EventIn) -> None:
        cmd: Any
        if m.event == "trial_start":
            cmd = wire.NewTrial(
                kind="new_trial", skill=m.value if isinstance(m.value, int) else None
            )
        elif m.event == "prompt_level":
            cmd = wire.PromptLevel(kind="prompt_level", level=int(m.value or 1))
        else:
            # validated as a console command is: a reward not in wire.REWARDS is refused
            cmd = wire.Reward.model_validate({"kind": "reward", "reward": str(m.value)})
        await self.command(None, cmd, actor=self.controller, t=m.t)

    def _on_child_frame(self, t: float, frame: list[float | None] | None) -> None:
        self.window_frames.append((t, frame))
        if frame is None:
            return
        # Motion over a quarter second (not frame to frame: tracker jitter would dominate).
        self._moving.append((t, frame))
        while self._moving and self._moving[0][0] < t - 0.25:
            self._moving.pop(0)
        t_old, f_old = self._moving[0]
        if t - t_old >= 0.15 and _hands_speed(f_old, frame, t - t_old) > 0.3:
            self._active_since = self._active_since or t
            self._gesture_last_t = t
            self._mark_response(t)
        elif self._gesture_last_t is not None and t - self._gesture_last_t >= GESTURE_PAUSE_S:
            ended, self._gesture_last_t = self._gesture_last_t, None
            self._mark_response(ended, heard=True)

    def _mark_response(self, t: float, *, heard: bool = False) -> None:
        """Extend the participant's response to ``t``; ``heard``: a phrase arrived or a gesture
        ended, which the loop answers at once with a provisional suggestion."""
        st = self.state
        last = st.get("last_action")
        if st["phase"] != "waiting" or last is None or t < last["t_end"] - 0.5:
            return
        resp = st.get("response") or {"first_t": round(t, 3)}
        resp["last_t"] = round(max(t, resp.get("last_t", t)), 3)
        if heard:
            # never later than now: a suggestion asked now covers it (a future stamp would
            # ask again at every tick)
            at = round(min(t, self.clock()), 3)
            resp["heard_t"] = max(at, resp.get("heard_t", at))
            self._wake.set()
        st["response"] = resp

    async def hear(self, phrase: dict[str, Any], *, timed: bool = True) -> None:
        """Add a participant's phrase to the response window, embedded as it arrives (cached by
        text) so a suggestion needs no model call. A fragment of the utterance before it (a
        recogniser reporting word by word) is joined to it by :func:`child_utterances`, the
        rule a recording is read by, and the joined text embedded. An untimed phrase
        (``timed`` False: its start is a guess) is never joined."""
        last = self.window_phrases[-1] if timed and self.window_phrases else None
        one = child_utterances([_phrase_of(last), _phrase_of(phrase)]) if last else []
        if len(one) == 1:  # the one rule recordings are read by
            heard = {"start": one[0].start, "end": one[0].end, "text": one[0].text}
        else:
            heard, last = phrase, None
        emb = await asyncio.to_thread(self.hub.embedder.embed, [heard["text"]])
        # swapped in only now: a suggestion asked meanwhile still sees the fragment
        if last is not None and self.window_phrases and self.window_phrases[-1] is last:
            self.window_phrases.pop()
        self.window_phrases.append({**heard, "embedding": emb[0].tolist()})

    def _child_payload(self, start: float, end: float) -> dict[str, Any]:
        frames = [(t, f) for t, f in self.window_frames if start <= t < end]
        t0, grid = grid_frames(frames, start_s=start, end_s=end)
        return {
            "rate_hz": RATE_HZ,
            "frames": [[None] * 12 if f is None else f for f in grid],
            "phrases": [
                {
                    "text": p["text"],
                    "start": p["start"],
                    "end": p["end"],
                    "embedding": p["embedding"],
                }
                for p in self.window_phrases
                if start - 0.25 <= p["start"] < end
            ],
            "start_s": round(t0, 3),
            "end_s": round(end, 3),
        }

    # -- the loop ------------------------------------------------------------------------

    def start(self) -> None:
        if self._task is None:
            self._task = asyncio.create_task(self._run(), name=f"live-{self.id}")

    async def shutdown(self) -> None:
        for d in self.drivers:
            await d.stop()
        self.drivers.clear()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task
            self._task = None
        with contextlib.suppress(Exception):
            await self.save()
        for q in list(self.consoles):
            q.put({"type": "closed", "detail": "the service is shutting down"})

    async def _run(self) -> None:
        while True:
            try:
                await self._tick()
            except asyncio.CancelledError:
                raise
            except Exception:  # one bad tick must not end a therapy session
                log.exception("live session %s: tick failed", self.id)
            # A phrase or a gesture's end wakes the loop at once (the suggestion that uses it
            # is asked now); otherwise it runs at the next tick or when the window closes.
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(self._until_due()):
                    await self._wake.wait()
            self._wake.clear()

    def _provisional_due(self) -> bool:
        """Something new was heard or seen since the current suggestion was asked."""
        resp = self.state.get("response")
        heard = None if resp is None else resp.get("heard_t")
        if heard is None:
            return False
        covered = self.state.get("covers_t")
        return heard > max(-math.inf if covered is None else covered, self._asked_heard_t)

    def _until_due(self) -> float:
        """Seconds to the next tick: TICK_S, or less when the response window closes sooner
        (the participant quiet for QUIET_S, or the deadline), so the suggestion becomes final
        at that moment rather than up to a tick later; 0 when a provisional one is due."""
        st = self.state
        last = st.get("last_action")
        if self.status != "active" or self.mode != "assist":
            return TICK_S
        if st.get("phase") != "waiting" or last is None:
            return TICK_S
        if self._provisional_due():
            return 0.0
        due = [st["deadline_t"]] if st.get("deadline_t") is not None else []
        resp = st.get("response")
        if resp is not None:
            due.append(max(resp["last_t"] + QUIET_S, last["t_end"]))
        remaining = min(due, default=0.0) - self.clock()
        # Already due and the tick that just ran did not suggest: back to the plain tick.
        return TICK_S if remaining <= 0 else min(TICK_S, remaining + 0.001)

    async def _tick(self) -> None:
        # The loop first: a suggestion that is due is not held up by a flush of the streams.
        if self.status == "active" and self.mode == "assist":
            await self._advance()
        now_m = time.monotonic()
        if now_m - self._last_flush >= FLUSH_S:
            await self.flush()
        if now_m - self._last_push >= 1.0 / PUSH_FRAMES_HZ and self._push_frames:
            for source, frames in self._push_frames.items():
                step = max(
                    1, round(len(frames) / max(1.0, (now_m - self._last_push) * PUSH_FRAMES_HZ))
                )
                self.broadcast({"type": "frames", "source": source, "frames": frames[::step]})
            self._push_frames = {}
            self._last_push = now_m
        if now_m - self._robot_checked >= 1.0:
            self._robot_checked = now_m
            st = _robot_status_dict(self.hub.robot)
            if st.get("connected") != self._robot_status.get("connected"):
                self._robot_status = st
                self.push_state()
            else:
                self._robot_status = st

    async def _advance(self) -> None:
        """One step of the assisted loop: a provisional or final suggestion, or auto-accept."""
        async with self.lock:
            if self.status != "active":
                return
            st = self.state
            now = self.clock()
            if st["phase"] == "waiting" and st["last_action"] is not None:
                last = st["last_action"]
                resp = st.get("response")
                ended = (
                    resp is not None and now - resp["last_t"] >= QUIET_S and now >= last["t_end"]
                )
                if ended or (st["deadline_t"] is not None and now >= st["deadline_t"]):
                    await self._finalize(now)
                elif self._provisional_due():
                    assert resp is not None  # _provisional_due() is False without a response
                    self._asked_heard_t = resp["heard_t"]
                    await self._suggest(now, final=False)
            elif st["phase"] == "deciding" and st["pending"] is not None:
                auto = self.options.get("auto_accept_s")
                final_at = st.get("final_at")
                if final_at is None:  # a state saved before suggestions could be provisional
                    final_at = st["pending_at"]
                # Only a final suggestion: a provisional one may still change under the timer.
                if (
                    auto
                    and st.get("pending_final", True)
                    and st["pending"]["certain"]
                    and now - final_at >= float(auto)
                ):
                    sid = st["pending"]["suggestion_id"]
                    try:
                        await self._decide(
                            f"auto-{sid}",
                            wire.Accept(kind="accept", suggestion_id=sid, how="auto"),
                            actor=self.controller,
                            t_received=time.perf_counter(),
                        )
                    finally:
                        self.push_state()

    async def _finalize(self, now: float) -> None:
        """The response is over: the current suggestion is final if nothing was heard or seen
        since it was asked (the same stored suggestion, so the wizard's view does not change);
        otherwise one is asked from the whole window."""
        st = self.state
        resp, covered = st.get("response"), st.get("covers_t")
        if (
            st.get("pending") is not None
            and resp is not None
            and covered is not None
            and resp["last_t"] <= covered
        ):
            st["phase"] = "deciding"
            st["pending_final"] = True
            st["final_at"] = round(self.clock(), 3)
            st["deadline_t"] = None
            await self.save()
            self.push_state()
            return
        await self._suggest(now, final=True)

    async def _suggest(self, now: float, *, final: bool) -> None:
        st = self.state
        trial, last = st["trial"], st["last_action"]
        start = st["window_start_t"]
        end = min(now, last["t_end"] + self.window_s)
        child = self._child_payload(start, end)
        actor = self.controller
        previous = st.get("pending")

        def run() -> dict[str, Any]:
            with session_scope(self.hub.settings) as db:
                why = _version_usable(db, self.model_version_id)
                if why:
                    raise LiveInputError(why)
                out, _ = policy_service.suggest(
                    db,
                    self.hub.policies,
                    self.model_version_id,
                    skill=trial["skill"],
                    history=trial["history"],
                    child=child,
                    actor=actor,
                    live_session_id=self.id,
                )
                if out["behavior"] != "End":  # ready to go the moment it is accepted
                    b = int(out["behavior"])
                    self._prefetched = {b: self._prefetched.get(b) or self._fetch_action(db, b)}
                else:
                    self._prefetched = {}
                if previous is not None:
                    # kept so that a late accept of it is refused with the reason
                    st.setdefault("superseded", []).append(
                        {
                            "suggestion_id": previous["suggestion_id"],
                            "behavior_name": previous["behavior_name"],
                            "by": out["suggestion_id"],
                        }
                    )
                    st["superseded"] = st["superseded"][-KEEP_SUPERSEDED:]
                    st["score"]["superseded"] = st["score"].get("superseded", 0) + 1
                st["pending"] = out
                st["pending_at"] = round(self.clock(), 3)
                st["covers_t"] = child["end_s"]
                st["pending_final"] = final
                st["final_at"] = st["pending_at"] if final else None
                if final:
                    st["phase"] = "deciding"
                    st["deadline_t"] = None
                st["score"]["suggestions"] += 1
                st["notice"] = None
                self._write(db)
                return out

        try:
            await asyncio.to_thread(run)
        except (LiveInputError, ModelNotFoundError, policy_service.ModelWithdrawnError) as exc:
            self._lose_model(str(exc))
            await self.save()
        except PolicyInputError as exc:
            st["notice"] = f"the policy could not answer: {exc}; pick a behavior yourself"
            if final:
                st["phase"] = "deciding"
                st["pending"] = None
                st["deadline_t"] = None
            # a provisional ask that failed leaves the window open: the final one asks again
            await self.save()
        # The bridge gets the suggested action before the console shows it: the head start
        # lets its retargeting finish before an accept can arrive. (A provisional suggestion
        # of the behavior already prepared is not sent again.)
        before = None if previous is None else previous.get("behavior")
        if st.get("pending") is not None and st["pending"].get("behavior") != before:
            await self._prepare_robot()
        self.push_state()

    def _clear_pending(self) -> None:
        st = self.state
        st["pending"] = None
        st["pending_final"] = False
        st["final_at"] = None
        st["covers_t"] = None

    def _lose_model(self, why: str) -> None:
        st = self.state
        st["model_lost"] = why
        st["notice"] = (
            f"{why}: no more suggestions or robot behaviors in this session; "
            "the session is still recording: log prompts and rewards, then end it"
        )
        st["phase"] = "idle"
        self._clear_pending()
        st["deadline_t"] = None

    # -- robot ---------------------------------------------------------------------------

    async def _robot(self, name: str, **kwargs: Any) -> tuple[dict[str, Any] | None, str | None]:
        robot = self.hub.robot
        if robot is None:
            return None, "robot not connected: this service has no robot link (start the bridge)"
        try:
            # A timeout scope, not wait_for: no extra task, so the command is sent within the
            # caller's own step (an accept's perform goes out before the decision is written).
            async with asyncio.timeout(ROBOT_TIMEOUT_S):
                out = await getattr(robot, name)(**kwargs)
        except TimeoutError:
            return None, f"the robot did not answer {name} within {ROBOT_TIMEOUT_S:g} s"
        except Exception as exc:  # RobotUnavailableError, RobotCommandError: shown, not raised
            return None, str(exc) or type(exc).__name__
        return (out if isinstance(out, dict) else {}), None

    def _fetch_action(self, db: Session, behavior: int) -> dict[str, Any]:
        return policy_service.action_to_perform(
            db,
            self.hub.policies,
            self.model_version_id,
            behavior,
        )

    def _label(self, behavior: int) -> str:
        trial = self.state["trial"]
        skill = trial["skill_name"] if trial else "skill"
        return f"{skill}/{self.facts.behavior_name(behavior) if self.facts else behavior}"

    async def _prepare_robot(self) -> None:
        """The suggested action goes to the bridge now, so an accept starts it without the
        bridge retargeting it first (fire-and-forget; a robot link without it is fine)."""
        prepare = getattr(self.hub.robot, "prepare_action", None)
        if prepare is None:
            return
        for behavior, action in list(self._prefetched.items()):
            with contextlib.suppress(Exception):
                async with asyncio.timeout(ROBOT_TIMEOUT_S):
                    await prepare(
                        joints=action["joints"],
                        rate_hz=action["rate_hz"],
                        phrase=action.get("phrase"),
                        label=self._label(behavior),
                    )

    async def _perform(
        self, action: dict[str, Any], behavior: int, *, t_received: float | None = None
    ) -> None:
        """Send the action to the robot, then log it (the robot stream of the bundle)."""
        st = self.state
        trial = st["trial"]
        label = self._label(behavior)
        t_start = self.clock()
        sent = time.perf_counter()
        report, err = await self._robot(
            "perform_action",
            joints=action["joints"],
            rate_hz=action["rate_hz"],
            phrase=action.get("phrase"),
            label=label,
        )
        acked = time.perf_counter()
        duration = action["n_frames"] / action["rate_hz"] if action["rate_hz"] else 0.0
        done = {
            "t_start": round(t_start, 3),
            "t_end": round(t_start + duration, 3),
            "behavior": behavior,
            "behavior_name": self.facts.behavior_name(behavior) if self.facts else str(behavior),
            "action_id": action["id"],
            "phrase": action.get("phrase"),
            "label": label,
            "robot_ok": err is None,
            "robot_error": err,
            "latency_ms": {
                "to_command": None if t_received is None else round((sent - t_received) * 1000, 2),
                "to_ack": None if t_received is None else round((acked - t_received) * 1000, 2),
            },
        }
        if err is not None:
            self._robot_status = {**self._robot_status, "connected": False, "detail": err}
        elif report is not None:
            self._robot_status = _robot_status_dict(self.hub.robot)
        self._append(
            "robot",
            "actions",
            {
                "t": done["t_start"],
                "rate_hz": action["rate_hz"],
                "frames": action["joints"],
                "phrase": action.get("phrase"),
                "behavior": behavior,
                "skill": trial["skill"] if trial else None,
                "label": label,
                "robot_ok": err is None,
            },
        )
        st["last_action"] = done
        # The next state runs from this action's start (eq. 2), capped by the response window.
        st["window_start_t"] = done["t_start"]
        st["deadline_t"] = round(done["t_end"] + self.window_s, 3)
        st["response"] = None
        self._clear_pending()
        self._active_since = None
        self._gesture_last_t = None
        self.window_frames = [(t, f) for t, f in self.window_frames if t >= done["t_start"] - 1.0]
        self.window_phrases = [p for p in self.window_phrases if p["end"] >= done["t_start"] - 1.0]
        for listener in list(self.action_listeners):
            with contextlib.suppress(Exception):
                listener(done | {"skill": trial["skill"] if trial else None})

    # -- commands ------------------------------------------------------------------------

    def check_controller(self, actor: str) -> None:
        if actor != self.controller:
            raise LiveConflictError(
                f"live session {self.id} is held by {self.controller}; "
                "take it over explicitly (POST .../takeover) to run it"
            )

    async def command(
        self,
        command_id: str | None,
        cmd: Any,
        *,
        actor: str,
        t: float | None = None,
        t_received: float | None = None,
    ) -> dict[str, Any]:
        """Run one console command; a command id seen before returns its first result."""
        t_received = t_received or time.perf_counter()
        halted: tuple[Any, str | None] | None = None
        if cmd.kind == "stop" and not (command_id and command_id in self.state["commands"]):
            # The emergency stop goes to the robot at once, not after whatever holds the lock.
            halted = await self._robot("stop")
        async with self.lock:
            if command_id is not None and command_id in self.state["commands"]:
                return {**self.state["commands"][command_id], "repeated": True}
            if self.status == "ended":
                raise LiveConflictError(f"live session {self.id} has ended")
            kind = cmd.kind
            if kind in ("accept", "choose"):
                result = await self._decide(command_id, cmd, actor=actor, t_received=t_received)
            elif kind == "new_trial":
                result = await self._new_trial(command_id, cmd, t=t)
            elif kind in ("prompt_level", "reward"):
                result = await self._button(command_id, cmd, t=t)
            elif kind == "perform":
                result = await self._perform_command(command_id, cmd, t_received=t_received)
            elif kind == "stop":
                result = await self._stop(command_id, halted)
            elif kind == "resume":
                result = await self._resume(command_id)
            elif kind == "end":
                result = await self._end(command_id, actor=actor)
            elif kind == "correct":
                result = await self._correct(command_id, cmd, actor=actor)
            elif kind == "options":
                self.options["auto_accept_s"] = cmd.auto_accept_s
                result = self._remember(command_id, {"options": self.options})
                await self.save()
            else:  # pragma: no cover - the protocol's union is closed
                raise LiveInputError(f"unknown command {kind!r}")
        self.push_state()
        return result

    def _remember(self, command_id: str | None, result: dict[str, Any]) -> dict[str, Any]:
        if command_id is not None:
            self.state["commands"][command_id] = result
        return result

    def _event(self, t: float, type_: str, value: Any = None, **extra: Any) -> dict[str, Any]:
        ev: dict[str, Any] = {"t": round(t, 3), "type": type_}
        if value is not None:
            ev["value"] = value
        ev.update(extra)
        self._append("console", "events", ev)
        return ev

    def _require_active(self) -> None:
        if self.status == "stopped":
            raise LiveConflictError(
                "the robot is on emergency stop: resume (or end the session) first"
            )

    def _close_trial(self, outcome: str) -> None:
        st = self.state
        trial = st["trial"]
        if trial is None:
            return
        trial["end_t"] = round(self.clock(), 3)
        trial["outcome"] = outcome
        st["trials"].append(trial)
        st["trial"] = None
        self._clear_pending()
        st["deadline_t"] = None
        st["response"] = None
        st["phase"] = "idle"

    async def _new_trial(
        self, command_id: str | None, cmd: wire.NewTrial, *, t: float | None
    ) -> dict[str, Any]:
        self._require_active()
        st = self.state
        if st["trial"] is not None:
            self._close_trial("interrupted")  # the new-trial toggle may come at any moment
        now = self.clock() if t is None else t
        skill: dict[str, Any] | None = None
        if self.mode == "assist" and not st.get("model_lost"):
            assert self.facts is not None
            if cmd.skill is not None:
                skill = self.facts.skill(cmd.skill)
            else:
                choices = [
                    s for s in self.facts.skills if not self.skills or s["id"] in self.skills
                ]
                skill = self._rng.choice(choices)
        index = st["trial_count"]
        st["trial_count"] += 1
        self._event(now, "trial_start")
        st["trial"] = {
            "index": index,
            "skill": skill["id"] if skill else None,
            "skill_name": skill["name"] if skill else None,
            "start_t": round(now, 3),
            "sd_behavior": skill["sd"] if skill else None,
            "history": [],
            "history_names": [],
            "prompt_levels": [],
            "rewards": [],
            "decisions": [],
            "stops": 0,
        }
        self._clear_pending()
        st["response"] = None
        if skill is None:
            st["phase"] = "recording"
            self._remember(command_id, {"trial": index})
            await self.save()
            return {"trial": index}
        # Log the trial before the robot moves, so a crash while performing loses nothing.
        sd = int(skill["sd"])
        st["phase"] = "performing"

        def fetch() -> dict[str, Any]:
            with session_scope(self.hub.settings) as db:
                why = _version_usable(db, self.model_version_id)
                if why:
                    raise LiveInputError(why)
                action = self._fetch_action(db, sd)
                self._write(db)
                return action

        try:
            action = await asyncio.to_thread(fetch)
        except (LiveInputError, ModelNotFoundError, policy_service.ModelWithdrawnError) as exc:
            self._lose_model(str(exc))
            self._remember(command_id, {"trial": index, "notice": st["notice"]})
            await self.save()
            return {"trial": index, "notice": st["notice"]}
        await self._perform(action, sd)
        st["trial"]["history"].append(sd)
        assert self.facts is not None  # the skill (so its S^D) was taken from the model's facts
        st["trial"]["history_names"].append(self.facts.behavior_name(sd))
        st["phase"] = "waiting"
        result = {"trial": index, "skill": skill["id"], "behavior": sd}
        self._remember(command_id, result)
        await self.save()
        return result

    async def _button(self, command_id: str | None, cmd: Any, *, t: float | None) -> dict[str, Any]:
        now = self.clock() if t is None else t
        st = self.state
        if cmd.kind == "prompt_level":
            ev = self._event(now, "prompt_level", int(cmd.level))
            if st["trial"] is not None:
                st["trial"]["prompt_levels"].append(int(cmd.level))
        else:
            ev = self._event(now, "reward", str(cmd.reward))
            if st["trial"] is not None:
                st["trial"]["rewards"].append(str(cmd.reward))
            if self.mode == "record":
                pass  # in Record mode the wizard delivers the reward through the rig
        result = {"event": ev}
        self._remember(command_id, result)
        await self.save()
        return result

    def _pending_for(self, suggestion_id: str) -> dict[str, Any]:
        st = self.state
        pending = st.get("pending")
        if pending is None:
            why = st.get("notice") or f"the console is {st['phase']}"
            raise LiveConflictError(f"no suggestion is pending ({why})")
        if pending["suggestion_id"] != suggestion_id:
            old = next(
                (x for x in st.get("superseded", []) if x["suggestion_id"] == suggestion_id), None
            )
            if old is not None:
                # Refused, not recorded against either: the wizard decided on evidence the
                # participant's response has since changed, and has not seen the new one.
                raise LiveConflictError(
                    f"suggestion {suggestion_id!r} ({old['behavior_name']}) was updated by the "
                    f"participant's response before your decision arrived; nothing was recorded. "
                    f"The current suggestion is {pending['behavior_name']} "
                    f"({pending['suggestion_id']!r}): decide on it"
                )
            raise LiveConflictError(
                f"suggestion {suggestion_id!r} is no longer pending "
                f"(the pending one is {pending['suggestion_id']!r})"
            )
        return pending

    async def _decide(
        self, command_id: str | None, cmd: Any, *, actor: str, t_received: float
    ) -> dict[str, Any]:
        self._require_active()
        st = self.state
        pending = self._pending_for(cmd.suggestion_id)
        if cmd.kind == "accept":
            behavior: int | None = None
            chosen = END if pending["behavior"] == "End" else int(pending["behavior"])
            how = cmd.how
        else:
            chosen = END if cmd.behavior == "End" else int(cmd.behavior)
            behavior = chosen
            how = cmd.how
        trial = st["trial"]
        # A suggestion is only pending while the model is usable: a session whose model could
        # not be loaded lost it (_lose_model clears the pending one) and suggests no more.
        facts = self.facts
        assert facts is not None
        allowed = {b["id"] for b in facts.skill(trial["skill"])["behaviors"]}
        if ("End" if chosen == END else chosen) not in allowed:
            raise LiveInputError(
                f"behavior {chosen} is not a behavior of skill {trial['skill_name']} "
                f"(choose one of {sorted(allowed, key=str)})"
            )
        was_final = bool(st.get("pending_final"))
        st["pending"] = None  # taken: a second accept of it is refused, not queued
        action = self._prefetched.pop(chosen, None)
        self._prefetched.clear()
        if action is None and chosen != END:
            action = await asyncio.to_thread(self._fetch_action_sync, chosen)

        def record() -> dict[str, Any]:
            with session_scope(self.hub.settings) as db:
                decision = policy_service.decide(
                    db,
                    self.hub.policies,
                    self.model_version_id,
                    suggestion_id=cmd.suggestion_id,
                    behavior=behavior,
                    how=how,
                    actor=actor,
                )
                self._note_decision(decision, pending, chosen, final=was_final)
                result = {"decision": decision}
                self._remember(command_id, result)
                st["phase"] = "idle" if chosen == END else "performing"
                if chosen == END:
                    self._close_trial("ended")
                self._write(db)  # the decision and the loop's state in one transaction
                return result

        # The robot starts while the decision is written: an accept reaches the robot in
        # milliseconds, not after a database round trip (bench_console.py measures it).
        performing = (
            asyncio.create_task(self._perform(action, chosen, t_received=t_received))
            if action is not None
            else None
        )
        # One loop step for the perform to put its command on the wire before the write's
        # thread starts competing with the loop for the GIL.
        await asyncio.sleep(0)
        try:
            result = await asyncio.to_thread(record)
        except (ModelNotFoundError, policy_service.ModelWithdrawnError) as exc:
            if performing is not None:
                await performing
            self._lose_model(str(exc))
            await self.save()
            raise LiveConflictError(st["notice"]) from exc
        except Exception:
            st["pending"] = pending  # nothing was recorded: the suggestion is still open
            if performing is not None:
                await performing
            raise
        if performing is not None:
            await performing
            trial["history"].append(chosen)
            trial["history_names"].append(facts.behavior_name(chosen))
            st["phase"] = "waiting"
            await self.save()
        return result

    def _fetch_action_sync(self, behavior: int) -> dict[str, Any]:
        with session_scope(self.hub.settings) as db:
            return self._fetch_action(db, behavior)

    def _note_decision(
        self, decision: dict[str, Any], pending: dict[str, Any], chosen: int, *, final: bool
    ) -> None:
        st = self.state
        score = st["score"]
        certain = bool(pending["certain"])
        accepted = bool(decision["accepted"])
        score["accepted" if accepted else "overridden"] += 1
        score["certain" if certain else "uncertain"] += 1
        if accepted:
            score["certain_accepted" if certain else "uncertain_accepted"] += 1
        if decision["how"] == "auto":
            score["auto"] += 1
        trial = st["trial"]
        entry = {
            "id": decision["id"],
            "suggestion_id": decision["suggestion_id"],
            "trial": trial["index"] if trial else None,
            "skill": trial["skill"] if trial else None,
            "suggested": pending["behavior"],
            "suggested_name": pending["behavior_name"],
            "behavior": decision["behavior"],
            "behavior_name": self.facts.behavior_name(chosen) if self.facts else str(chosen),
            "accepted": accepted,
            "certain": certain,
            "how": decision["how"],
            "final": final,  # False: decided while the participant's response could change it
            "supersedes": None,
            "superseded_by": None,
            "t": round(self.clock(), 3),
        }
        st["decisions"].append(entry)
        if trial is not None:
            trial["decisions"].append(decision["id"])
        self._event(
            self.clock(),
            "decision",
            "accept" if accepted else "override",
            decision=decision["id"],
            suggestion=decision["suggestion_id"],
            behavior=decision["behavior"],
        )

    async def _perform_command(
        self, command_id: str | None, cmd: wire.Perform, *, t_received: float
    ) -> dict[str, Any]:
        """A behavior performed by the wizard without a suggestion (recorded, not a decision)."""
        self._require_active()
        st = self.state
        if self.mode != "assist" or self.facts is None or st.get("model_lost"):
            raise LiveConflictError("this session has no model to perform behaviors from")
        if st["trial"] is None:
            raise LiveConflictError("start a trial first (new trial)")
        if st["pending"] is not None:
            raise LiveConflictError("a suggestion is pending: accept it or choose another behavior")
        behavior = int(cmd.behavior)

        def fetch() -> dict[str, Any]:
            with session_scope(self.hub.settings) as db:
                return self._fetch_action(db, behavior)

        action = await asyncio.to_thread(fetch)
        await self._perform(action, behavior, t_received=t_received)
        st["trial"]["history"].append(behavior)
        st["trial"]["history_names"].append(self.facts.behavior_name(behavior))
        st["phase"] = "waiting"
        result = {"behavior": behavior}
        self._remember(command_id, result)
        await self.save()
        return result

    async def _stop(
        self, command_id: str | None, halted: tuple[Any, str | None] | None
    ) -> dict[str, Any]:
        _, err = halted if halted is not None else await self._robot("stop")
        st = self.state
        self.status = "stopped"
        st["stopped_phase"] = st["phase"]
        if st["trial"] is not None:
            st["trial"]["stops"] += 1
        self._event(self.clock(), "emergency_stop", robot_halted=err is None)
        st["notice"] = "emergency stop: the robot halted" + (f" (robot: {err})" if err else "")
        result = {"status": "stopped", "robot_error": err}
        self._remember(command_id, result)
        await self.save()
        return result

    async def _resume(self, command_id: str | None) -> dict[str, Any]:
        if self.status != "stopped":
            raise LiveConflictError("the session is not stopped")
        _, err = await self._robot("resume")
        st = self.state
        self.status = "active"
        self._event(self.clock(), "resume")
        if st["phase"] == "waiting":  # a fresh response window after the pause
            st["deadline_t"] = round(self.clock() + self.window_s, 3)
            st["response"] = None
            self._gesture_last_t = None
        st["notice"] = None if err is None else f"resumed; robot: {err}"
        result = {"status": "active", "robot_error": err}
        self._remember(command_id, result)
        await self.save()
        return result

    async def _correct(
        self, command_id: str | None, cmd: wire.Correct, *, actor: str
    ) -> dict[str, Any]:
        st = self.state
        entry = next((d for d in st["decisions"] if d["id"] == cmd.decision_id), None)
        if entry is None:
            raise LiveConflictError(f"decision {cmd.decision_id} is not a decision of this session")
        if entry["superseded_by"] is not None:
            raise LiveConflictError(
                f"decision {cmd.decision_id} was already corrected by decision {entry['superseded_by']}"
            )
        behavior = END if cmd.behavior == "End" else int(cmd.behavior)

        def run() -> dict[str, Any]:
            with session_scope(self.hub.settings) as db:
                decision = policy_service.decide(
                    db,
                    self.hub.policies,
                    self.model_version_id,
                    suggestion_id=entry["suggestion_id"],
                    behavior=behavior,
                    how="search",
                    actor=actor,
                    supersedes=cmd.decision_id,
                )
                entry["superseded_by"] = decision["id"]
                st["decisions"].append(
                    {
                        **entry,
                        "id": decision["id"],
                        "behavior": decision["behavior"],
                        "behavior_name": self.facts.behavior_name(behavior) if self.facts else "",
                        "accepted": decision["accepted"],
                        "how": "correction",
                        "supersedes": cmd.decision_id,
                        "superseded_by": None,
                        "t": round(self.clock(), 3),
                    }
                )
                st["score"]["corrected"] += 1
                self._event(
                    self.clock(), "decision", "correct", decision=decision["id"],
                    supersedes=cmd.decision_id, behavior=decision["behavior"],
                )  # fmt: skip
                result = {"decision": decision}
                self._remember(command_id, result)
                self._write(db)
                return result

        return await asyncio.to_thread(run)

    async def _end(self, command_id: str | None, *, actor: str) -> dict[str, Any]:
        st = self.state
        if st["trial"] is not None:
            self._close_trial("session ended")
        for d in self.drivers:
            await d.stop()
        self.drivers.clear()
        before = (st["phase"], self.status)
        self._event(self.clock(), "session_end")
        st["phase"] = "ended"
        self.status = "ended"

        def run() -> dict[str, Any]:
            with session_scope(self.hub.settings) as db:
                self._write(db)
                db.flush()
                demo = build_demonstration(db, self.id)
                stored = import_demonstration(db, demo, actor=actor)
                row = db.get(LiveSession, self.id)
                assert row is not None
                row.stored_session_key = stored.id
                row.ended_at = utcnow()
                result = {"status": "ended", "session_id": stored.id, "trials": stored.n_trials}
                self._remember(command_id, result)
                row.state = copy.deepcopy(self.state)
                record_audit(
                    db, actor=actor, action="live.end", target_type="session",
                    target_id=stored.id, detail={"live_session": self.id, "mode": self.mode},
                )  # fmt: skip
                return result

        try:
            result = await asyncio.to_thread(run)
        except Exception:
            st["phase"], self.status = before  # nothing was stored: the session goes on
            raise
        self.hub.forget(self.id)
        return result


# --------------------------------------------------------------------------- the bundle


def _chunks(db: Session, live_id: int) -> list[LiveStreamChunk]:
    return list(
        db.scalars(
            select(LiveStreamChunk)
            .where(LiveStreamChunk.live_session_id == live_id)
            .order_by(LiveStreamChunk.id)
        )
    )


def _robot_stream_of_actions(
    actions: list[dict[str, Any]], stops: list[float], end_s: float
) -> tuple[float, list[list[float | None] | None]]:
    """What the robot was made to do: each performed action's trajectory from the moment it
    was sent, cut by the next action or an emergency stop, the last posture held between."""
    if not actions:
        return 0.0, []
    n = math.ceil(end_s * RATE_HZ) + 1
    out: list[list[float | None] | None] = [None] * n
    actions = sorted(actions, key=lambda a: a["t"])
    hold: list[float | None] | None = next((f for f in actions[0]["frames"] if f), None)
    i = 0  # the next grid slot to fill
    for k, a in enumerate(actions):
        i0 = min(n, max(i, round(a["t"] * RATE_HZ)))
        while i < i0:
            out[i] = hold
            i += 1
        cut = actions[k + 1]["t"] if k + 1 < len(actions) else end_s
        cut = min([cut, *[s for s in stops if s >= a["t"]]])
        i1 = min(n, max(i0, round(cut * RATE_HZ)))
        rate = float(a["rate_hz"]) or RATE_HZ
        frames = a["frames"]
        while i < i1:
            j = int((i - i0) * rate / RATE_HZ)
            if j >= len(frames):
                break
            out[i] = frames[j]
            hold = frames[j] if frames[j] is not None else hold
            i += 1
    while i < n:
        out[i] = hold
        i += 1
    return 0.0, out


def _phrase_of(p: dict[str, Any]) -> Phrase:
    return Phrase(float(p["start"]), float(p["end"]), str(p["text"]))


def _phrase_of_action(a: dict[str, Any]) -> Phrase | None:
    text = a.get("phrase")
    if not text:
        return None
    duration = len(a["frames"]) / (float(a["rate_hz"]) or RATE_HZ)
    spoken = 0.3 + 0.35 * len(text.split())  # about a NAO's speaking rate
    return Phrase(
        a["t"], round(a["t"] + max(0.3, min(duration, spoken) if duration else spoken), 3), text
    )


def build_demonstration(db: Session, live_id: int) -> Demonstration:
    """The live session as a demonstration bundle: robot and child streams on a 20 Hz grid,
    phrases, console events; no annotations (a live session has no ground truth)."""
    row = db.get(LiveSession, live_id)
    if row is None:
        raise LiveSessionNotFoundError(live_id)
    frames: dict[str, list[tuple[float, Any]]] = {"wizard": [], "participant": []}
    phrases: dict[str, list[Phrase]] = {"wizard": [], "participant": []}
    events: list[dict[str, Any]] = []
    actions: list[dict[str, Any]] = []
    for c in _chunks(db, live_id):
        p = c.payload
        if c.source in frames:
            frames[c.source].extend((float(t), f) for t, f in p.get("frames", []))
            phrases[c.source].extend(
                Phrase(float(x["start"]), float(x["end"]), x["text"], x.get("confidence"))
                for x in p.get("phrases", [])
            )
        events.extend(p.get("events", []))
        actions.extend(p.get("actions", []))
    ends = [0.0]
    ends += [t for fs in frames.values() for t, _ in fs[-1:]]
    ends += [x.end for ps in phrases.values() for x in ps]
    ends += [e["t"] for e in events]
    ends += [a["t"] + len(a["frames"]) / (float(a["rate_hz"]) or RATE_HZ) for a in actions]
    end_s = max(ends) + 1.0 / RATE_HZ

    def tracked(fs: list[tuple[float, Any]]) -> tuple[float, list[Any]]:
        # a tracked stream spans its own frames: no invented gap before or after them
        if not fs:
            return 0.0, []
        ts = [t for t, _ in fs]
        return grid_frames(fs, start_s=min(ts), end_s=max(ts) + 0.5 / RATE_HZ)

    child_t0, child = tracked(frames["participant"])
    if row.mode == "record":
        robot_t0, robot = tracked(frames["wizard"])
        robot_phrases = sorted(phrases["wizard"], key=lambda x: x.start)
    else:
        stops = [float(e["t"]) for e in events if e["type"] == "emergency_stop"]
        robot_t0, robot = _robot_stream_of_actions(actions, stops, end_s)
        robot_phrases = [
            p for p in map(_phrase_of_action, sorted(actions, key=lambda a: a["t"])) if p
        ]
    robot_action_events = [
        {"t": a["t"], "type": "robot_action", "value": a["label"], "behavior": a["behavior"],
         "skill": a["skill"], "robot_ok": a["robot_ok"]}
        for a in actions
    ]  # fmt: skip
    out_events = []
    for e in sorted([*events, *robot_action_events], key=lambda e: e["t"]):
        extra = {k: v for k, v in e.items() if k not in ("t", "type", "value")}
        out_events.append(Event(float(e["t"]), e["type"], e.get("value"), "value" in e, extra))
    key = f"LIVE-{row.id}-{row.participant}-{row.created_at.strftime('%Y%m%d')}"
    return Demonstration(
        session=SessionInfo(
            id=key,
            participant=row.participant,
            wizard=row.controller,
            recorded_at=row.created_at.isoformat(),
            notes=f"live {row.mode} session {row.id}"
            + (f" with model {row.model_version_id}" if row.model_version_id else ""),
        ),
        robot_joints=_stream(robot_t0, robot, RATE_HZ),
        child_joints=_stream(child_t0, child, RATE_HZ),
        robot_phrases=robot_phrases,
        child_phrases=sorted(phrases["participant"], key=lambda x: x.start),
        events=out_events,
        annotations=None,
    )


# --------------------------------------------------------------------------- the hub


class LiveHub:
    """The live sessions of this process (``app.state.live``)."""

    def __init__(self, settings: Settings, app_state: Any) -> None:
        self.settings = settings
        self._app_state = app_state
        self._runtimes: dict[int, LiveRuntime] = {}
        self._lock = asyncio.Lock()
        self._own_policies: policy_service.PolicyRegistry | None = None

    @property
    def robot(self) -> Any:
        return getattr(self._app_state, "robot", None)

    @property
    def policies(self) -> policy_service.PolicyRegistry:
        # The app's registry (shared with the suggestion routes); an own one if it has none.
        shared = getattr(self._app_state, "policies", None)
        if shared is not None:
            return shared
        if self._own_policies is None:
            self._own_policies = policy_service.PolicyRegistry(self.settings)
        return self._own_policies

    @property
    def embedder(self) -> Any:
        return shared_embedder(self.settings.embedding_model)

    def forget(self, live_id: int) -> None:
        rt = self._runtimes.pop(live_id, None)
        if rt is not None and rt._task is not None:
            rt._task.cancel()

    async def shutdown(self) -> None:
        for rt in list(self._runtimes.values()):
            await rt.shutdown()
        self._runtimes.clear()

    async def create(self, body: wire.LiveSessionIn, *, actor: str) -> LiveRuntime:
        def run() -> tuple[int, ModelFacts | None]:
            with session_scope(self.settings) as db:
                facts = None
                version = body.model_id
                if body.mode == "assist":
                    version = version or active_version_id(db)
                    if version is None:
                        raise LiveInputError(
                            "no model to assist with: learn one first (tlfd learn), or choose Record"
                        )
                    why = _version_usable(db, version)
                    if why:
                        raise LiveInputError(why.replace(" during the session", ""))
                    facts = model_facts(db, self.policies, version)
                    known = {s["id"] for s in facts.skills}
                    unknown = sorted(set(body.skills) - known)
                    if unknown:
                        raise LiveInputError(
                            f"skills {unknown} are not skills of model {version} (known: {sorted(known)})"
                        )
                    if not facts.skills:
                        raise LiveInputError(
                            f"model {version} has no skill whose S^D can be performed"
                        )
                elif body.simulated_participant is not None:
                    raise LiveInputError(
                        "the simulated participant answers the robot's behaviors: use Assist mode"
                    )
                options = {
                    "response_window_s": body.response_window_s,
                    "auto_accept_s": body.auto_accept_s,
                    "simulated_participant": None
                    if body.simulated_participant is None
                    else body.simulated_participant.model_dump(),
                }
                row = LiveSession(
                    mode=body.mode,
                    participant=body.participant,
                    model_version_id=version if body.mode == "assist" else None,
                    skills=list(body.skills),
                    status="active",
                    controller=actor,
                    options=options,
                    state=_new_state(),
                    clock_origin=time.time(),
                    created_by=actor,
                )
                db.add(row)
                db.flush()
                record_audit(
                    db, actor=actor, action="live.start", target_type="live_session",
                    target_id=str(row.id), detail={"mode": body.mode, "model": version},
                )  # fmt: skip
                return row.id, facts

        live_id, facts = await asyncio.to_thread(run)
        rt = await self.get(live_id, facts=facts)
        return rt

    async def get(self, live_id: int, *, facts: ModelFacts | None = None) -> LiveRuntime:
        """The session's runtime, rebuilt from the database after a restart."""
        rt = self._runtimes.get(live_id)
        if rt is not None:
            return rt
        async with self._lock:
            rt = self._runtimes.get(live_id)
            if rt is not None:
                return rt

            def load() -> tuple[LiveSession, ModelFacts | None, list[LiveStreamChunk]]:
                with session_scope(self.settings) as db:
                    row = db.get(LiveSession, live_id)
                    if row is None:
                        raise LiveSessionNotFoundError(live_id)
                    f = facts
                    version_id = row.model_version_id  # set for every assist session (create)
                    if (
                        f is None
                        and row.mode == "assist"
                        and row.status != "ended"
                        and version_id is not None
                    ):
                        try:
                            f = model_facts(db, self.policies, version_id)
                        except (ModelNotFoundError, policy_service.ModelWithdrawnError):
                            f = None
                    chunks = _chunks(db, live_id) if row.status != "ended" else []
                    db.expunge_all()
                    return row, f, chunks

            row, f, chunks = await asyncio.to_thread(load)
            rt = LiveRuntime(self, row, f)
            if row.mode == "assist" and f is None and row.status != "ended":
                rt._lose_model(f"model {row.model_version_id} can no longer be used")
            if row.status == "ended":
                return rt  # a read-only view; not kept, not started
            await self._restore_window(rt, chunks)
            self._runtimes[live_id] = rt
            rt.start()
            sim = row.options.get("simulated_participant")
            if sim is not None:
                from backend.live.simulated import attach_simulated_participant

                await attach_simulated_participant(rt, **sim)
            return rt

    async def _restore_window(self, rt: LiveRuntime, chunks: list[LiveStreamChunk]) -> None:
        """After a restart: the participant's window since the last robot action, from the chunks."""
        start = rt.state.get("window_start_t")
        if start is None:
            return
        for c in chunks:
            if c.source != "participant":
                continue
            for t, f in c.payload.get("frames", []):
                if t >= start - 1.0:
                    rt.window_frames.append((float(t), f))
            for p in c.payload.get("phrases", []):
                if p["end"] >= start - 1.0:
                    await rt.hear(p)

    async def takeover(self, live_id: int, *, actor: str) -> LiveRuntime:
        rt = await self.get(live_id)
        if rt.status == "ended":
            raise LiveConflictError(f"live session {live_id} has ended")
        async with rt.lock:
            previous = rt.controller
            rt.controller = actor
            for q in list(rt.consoles):
                if q.user != actor:
                    q.put(
                        {"type": "error", "status": 409,
                         "detail": f"{actor} took over live session {live_id} from {previous}"}
                    )  # fmt: skip
                    q.put(None)

            def run() -> None:
                with session_scope(self.settings) as db:
                    rt._write(db)
                    record_audit(
                        db, actor=actor, action="live.takeover", target_type="live_session",
                        target_id=str(live_id), detail={"from": previous},
                    )  # fmt: skip

            await asyncio.to_thread(run)
        rt.push_state()
        return rt


# --------------------------------------------------------------------------- reading


def _row_summary(row: LiveSession) -> dict[str, Any]:
    return {
        "id": row.id,
        "mode": row.mode,
        "participant": row.participant,
        "model_id": row.model_version_id,
        "skills": row.skills,
        "status": row.status,
        "controller": row.controller,
        "created_at": row.created_at.isoformat(),
        "ended_at": row.ended_at.isoformat() if row.ended_at else None,
        "session_id": row.stored_session_key,
        "score": (row.state or {}).get("score"),
        "trials": len((row.state or {}).get("trials", [])),
    }


def list_live_sessions(db: Session, *, status: str | None = None) -> list[dict[str, Any]]:
    stmt = select(LiveSession).order_by(LiveSession.id.desc())
    if status:
        stmt = stmt.where(LiveSession.status == status)
    return [_row_summary(r) for r in db.scalars(stmt)]


def get_live_session(db: Session, live_id: int) -> dict[str, Any]:
    row = db.get(LiveSession, live_id)
    if row is None:
        raise LiveSessionNotFoundError(live_id)
    state = {k: v for k, v in (row.state or {}).items() if k != "commands"}
    return {**_row_summary(row), "options": row.options, "state": state}
