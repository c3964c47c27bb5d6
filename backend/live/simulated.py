"""Stand-in live sources: the simulator's participant, and a stored session replayed.

Both are clients of the participant/wizard stream like an external tracker: they hand
:class:`~backend.live.protocol.FrameIn` / :class:`~backend.live.protocol.PhraseIn` messages to
``LiveRuntime.ingest`` in real time (frames at 20 Hz in 100 ms batches, a phrase when its
speech has ended, as a speech recogniser reports it).

**The simulated participant** is ``backend.simulation.SimulatedParticipant`` (the bundled
dataset's child model: correct, incorrect or no response, verbal or gestural, with its
latency). It is told what the robot just performed in the simulator's own vocabulary
(skill label, behavior ``sd``/``prompt``/``praise``/``reward_*``). A learned behavior has no
such label, so the driver takes it from the ground truth of the demonstrations the model was
learned from: each of the model's actions gets the label of the annotated action it overlaps
most, and a behavior (a skill) takes its actions' majority label -- as the spec's evaluation
maps clusters to labels. A model learned from unannotated (real) sessions has no labels, and
the simulated participant refuses to attach rather than guess.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.db.models import Annotation, TherapySession
from backend.db.session import session_scope
from backend.live.protocol import EventIn, FrameIn, PhraseIn
from backend.services.models import get_version
from backend.simulation import SimulatedParticipant, SimulationConfig

if TYPE_CHECKING:
    from backend.services.live import LiveRuntime

log = logging.getLogger(__name__)
STEP_S = 0.1
BLOCK_S = 2.0


@dataclass
class SimulatorLabels:
    """The simulator's labels of a model's skills and behaviors (majority of overlapped truth)."""

    skill: dict[int, str]
    behavior: dict[int, str]


def _overlap(a0: float, a1: float, b0: float, b1: float) -> float:
    return max(0.0, min(a1, b1) - max(a0, b0))


def simulator_labels(db: Session, version_id: int) -> SimulatorLabels:
    row = get_version(db, version_id, with_actions=True)
    truth: dict[str, list[dict[str, Any]]] = {}
    for key, content in db.execute(
        select(TherapySession.session_key, Annotation.content)
        .join(Annotation, Annotation.session_id == TherapySession.id)
        .where(TherapySession.session_key.in_(list(row.session_keys)))
    ):
        truth[key] = list((content or {}).get("actions", []))
    skills: dict[int, Counter[str]] = {}
    behaviors: dict[int, Counter[str]] = {}
    for a in row.actions:
        if a.deleted or a.behavior < 0:
            continue
        best, label = 0.0, None
        for t in truth.get(a.session_key, []):
            o = _overlap(a.start_s, a.end_s, float(t["start"]), float(t["end"]))
            if o > best:
                best, label = o, t
        if label is None:
            continue
        skills.setdefault(a.skill, Counter())[str(label["skill"])] += 1
        behaviors.setdefault(a.behavior, Counter())[str(label["behavior"])] += 1
    if not behaviors:
        raise ValueError(
            f"model {version_id} was learned from sessions without annotations, so the "
            "simulated participant cannot tell what the robot did; attach a real participant stream"
        )
    return SimulatorLabels(
        skill={k: c.most_common(1)[0][0] for k, c in skills.items()},
        behavior={k: c.most_common(1)[0][0] for k, c in behaviors.items()},
    )


class SimulatedParticipantDriver:
    """Streams a simulated child into a live session's participant stream."""

    def __init__(
        self,
        runtime: LiveRuntime,
        labels: SimulatorLabels,
        *,
        seed: int = 0,
        share_correct: float = 0.5,
    ) -> None:
        self.rt = runtime
        self.labels = labels
        cfg = SimulationConfig(share_correct=share_correct)
        self.child = SimulatedParticipant(runtime.participant, config=cfg, population_seed=seed)
        self.rng = np.random.default_rng([seed, runtime.id])
        self.responses: list[Any] = []
        self.phrases: list[Any] = []  # recognised phrases not yet "heard" (their speech ends later)
        self.rendered_to = self.sent_to = runtime.clock()
        self.ahead: list[tuple[float, list[float | None] | None]] = []
        self.dirty_from: float | None = None
        self.last: dict[str, Any] | None = None
        self._task: asyncio.Task[None] | None = None

    def on_robot_action(self, done: dict[str, Any]) -> None:
        skill_id = done.get("skill")  # None: no trial, or a trial without a skill
        skill = None if skill_id is None else self.labels.skill.get(skill_id)
        behavior = self.labels.behavior.get(done["behavior"])
        if skill is None or behavior is None:
            return  # a behavior the simulator has no word for: the child just carries on
        resp = self.child.respond(
            skill=skill, behavior=behavior, after_s=float(done["t_end"]), rng=self.rng
        )
        self.last = {"skill": skill, "behavior": behavior, "outcome": resp.outcome}
        self.responses = self.responses[-20:]  # enough to render what is still moving
        self.responses.append(resp)
        self.phrases.extend(resp.phrases)
        if resp.motion is not None and resp.motion_start_s is not None:
            start = resp.motion_start_s
            self.dirty_from = start if self.dirty_from is None else min(self.dirty_from, start)

    def start(self) -> None:
        self.rt.action_listeners.append(self.on_robot_action)
        self._task = asyncio.create_task(self._run(), name=f"sim-participant-{self.rt.id}")

    async def stop(self) -> None:
        with contextlib.suppress(ValueError):
            self.rt.action_listeners.remove(self.on_robot_action)
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task
            self._task = None

    async def _run(self) -> None:
        while True:
            await asyncio.sleep(STEP_S)
            try:
                await self._step()
            except asyncio.CancelledError:
                raise
            except Exception:  # the stand-in child must not take the session down
                log.exception("simulated participant of live session %s", self.rt.id)

    async def _step(self) -> None:
        if self.rt.status == "ended":
            return
        now = self.rt.clock()
        if now - self.sent_to > 2.0:  # after a pause (a restart), do not stream the past
            self.sent_to = self.rendered_to = now
            self.ahead.clear()
        if self.dirty_from is not None:  # a new response: render again from its start
            keep_to = max(self.sent_to, self.dirty_from)
            self.ahead = [(t, f) for t, f in self.ahead if t < keep_to]
            self.rendered_to = min(self.rendered_to, keep_to)
            self.dirty_from = None
        if self.rendered_to < now + 0.5:
            # Rendered a block ahead (sway and noise are drawn per block), streamed as time passes.
            stream = self.child.track(
                [r for r in self.responses if r.motion is not None],
                start_s=self.rendered_to,
                end_s=self.rendered_to + BLOCK_S,
                rng=self.rng,
            )
            for t, row, lost in zip(
                stream.times_s.tolist(), stream.frames.tolist(), stream.lost.tolist(), strict=True
            ):
                if t >= self.rendered_to - 1e-9:
                    self.ahead.append(
                        (round(t, 4), None if lost else [None if v != v else v for v in row])
                    )
            self.rendered_to = stream.end_s
        msgs: list[Any] = [FrameIn(t=t, frame=f) for t, f in self.ahead if t < now]
        self.ahead = [(t, f) for t, f in self.ahead if t >= now]
        self.sent_to = max(self.sent_to, now)
        heard = [p for p in self.phrases if p.end <= now]
        self.phrases = [p for p in self.phrases if p.end > now]
        for p in heard:
            msgs.append(PhraseIn(start=p.start, end=p.end, text=p.text, confidence=p.confidence))
        if msgs:
            await self.rt.ingest("participant", msgs)


async def attach_simulated_participant(
    runtime: LiveRuntime, *, seed: int = 0, share_correct: float = 0.5
) -> SimulatedParticipantDriver:
    version_id = runtime.version_id
    if version_id is None:
        raise ValueError("the simulated participant needs an Assist session (a model)")

    def labels() -> SimulatorLabels:
        with session_scope(runtime.hub.settings) as db:
            return simulator_labels(db, version_id)

    driver = SimulatedParticipantDriver(
        runtime, await asyncio.to_thread(labels), seed=seed, share_correct=share_correct
    )
    driver.start()
    runtime.drivers.append(driver)
    return driver


class ReplayDriver:
    """Replays a stored session's stream (child -> participant, robot -> wizard) in real time."""

    def __init__(
        self,
        runtime: LiveRuntime,
        *,
        source: str,
        frames: Sequence[tuple[float, list[float | None] | None]],
        phrases: Sequence[Any],
        events: Sequence[Any],
        speed: float = 1.0,
    ) -> None:
        self.rt = runtime
        self.source = source
        self.speed = speed
        first = min([t for t, _ in frames[:1]] + [p.start for p in phrases[:1]] + [0.0])
        # on the session's 20 Hz grid, so a replayed stream is stored frame for frame
        self.offset = math.ceil((runtime.clock() - first / speed) * 20.0) / 20.0
        self.frames = list(frames)
        self.phrases = sorted(phrases, key=lambda p: p.end)
        self.events = [e for e in events if e.type in ("trial_start", "prompt_level", "reward")]
        self._task: asyncio.Task[None] | None = None

    def _at(self, t: float) -> float:
        return round(self.offset + t / self.speed, 4)

    def start(self) -> None:
        self._task = asyncio.create_task(self._run(), name=f"replay-{self.rt.id}-{self.source}")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task
            self._task = None

    async def _run(self) -> None:
        fi = pi = ei = 0
        while fi < len(self.frames) or pi < len(self.phrases) or ei < len(self.events):
            await asyncio.sleep(STEP_S)
            if self.rt.status == "ended":
                return
            now = self.rt.clock()
            msgs: list[Any] = []
            while fi < len(self.frames) and self._at(self.frames[fi][0]) <= now:
                t, f = self.frames[fi]
                msgs.append(FrameIn(t=self._at(t), frame=f))
                fi += 1
            while pi < len(self.phrases) and self._at(self.phrases[pi].end) <= now:
                p = self.phrases[pi]
                msgs.append(
                    PhraseIn(
                        start=self._at(p.start),
                        end=self._at(p.end),
                        text=p.text,
                        confidence=p.confidence,
                    )
                )
                pi += 1
            while (
                self.source == "wizard"
                and ei < len(self.events)
                and self._at(self.events[ei].t) <= now
            ):
                e = self.events[ei]
                msgs.append(EventIn(t=self._at(e.t), event=e.type, value=e.value))
                ei += 1
            if msgs:
                try:
                    await self.rt.ingest(self.source, msgs)
                except Exception:
                    log.exception("replay into live session %s", self.rt.id)
                    return


async def attach_replay(
    runtime: LiveRuntime, *, session_id: str, source: str, speed: float
) -> ReplayDriver:
    """Replay a stored session: its child stream as the participant, its robot stream as the wizard."""
    from backend.services.sessions import load_demonstration

    def load() -> Any:
        with session_scope(runtime.hub.settings) as db:
            return load_demonstration(db, session_id, include_annotations=False)

    demo = await asyncio.to_thread(load)
    stream = demo.child_joints if source == "participant" else demo.robot_joints
    phrases = demo.child_phrases if source == "participant" else demo.robot_phrases
    frames = [
        (float(t), None if lost else [None if v != v else float(v) for v in row])
        for t, row, lost in zip(
            stream.times_s.tolist(), stream.frames.tolist(), stream.lost.tolist(), strict=True
        )
    ]
    driver = ReplayDriver(
        runtime, source=source, frames=frames, phrases=phrases, events=demo.events, speed=speed
    )
    driver.start()
    runtime.drivers.append(driver)
    return driver
