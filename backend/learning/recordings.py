"""What learning reads and what it produces: plain dataclasses over numpy arrays.

This module is the contract between the learning code (segmentation, clustering, policy),
the evaluation, and the services that load recordings from the store and save models. It
imports nothing of the database or the web. Learning never sees annotations: a
:class:`TrialRecording` has no field for them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from backend.demonstrations.bundle import Demonstration, Event, JointStream, Phrase


@dataclass(frozen=True)
class TrialRecording:
    """Everything the rig captured during one trial (paper eq. 1: j_R, j_C, v_R, v_C, r).

    Joint arrays are the frames of the session's streams that fall in ``[start_s, end_s)``:
    ``(n, 12)`` float64 in metres, NaN where tracking was lost (not yet interpolated).
    Phrases and events are those that start inside the trial; times stay session-relative.
    """

    session_id: str
    participant: str
    trial_index: int
    start_s: float
    end_s: float
    robot_joints: np.ndarray
    robot_t0_s: float
    robot_rate_hz: float
    child_joints: np.ndarray
    child_t0_s: float
    child_rate_hz: float
    robot_phrases: tuple[Phrase, ...] = ()
    child_phrases: tuple[Phrase, ...] = ()
    events: tuple[Event, ...] = ()
    wizard: str = ""  # who demonstrated it ("": not recorded)

    @property
    def key(self) -> tuple[str, int]:
        return (self.session_id, self.trial_index)

    def robot_times_s(self) -> np.ndarray:
        return self.robot_t0_s + np.arange(len(self.robot_joints)) / self.robot_rate_hz


def _slice(stream: JointStream, start_s: float, end_s: float) -> tuple[np.ndarray, float]:
    i0, i1 = stream.index_at(start_s), stream.index_at(end_s)
    return stream.frames[i0:i1], stream.t0 + i0 / stream.rate_hz


ANALYSIS_RATE_HZ = 20.0
"""The robot joints' rate for learning, the paper's 20 Hz: a faster stream is resampled to it
(:func:`analysis_stream`). The segmentation's noise model takes tracker noise to be white
from frame to frame; a faster rig's noise is not (a tracker's own smoothing, or frames
interpolated up from a slower sensor), and with the noise read too low the whole trial
read as motion (seed 0 interpolated to 120 Hz: segmentation F1 0.983 -> 0.808). DTW also costs
the square of the rate. Slower streams keep their rate."""


def analysis_stream(stream: JointStream) -> JointStream:
    """``stream`` at :data:`ANALYSIS_RATE_HZ` if it is faster (:meth:`JointStream.resampled`:
    linear interpolation, gaps kept for the segmentation to interpolate), else as it is."""
    if stream.rate_hz <= ANALYSIS_RATE_HZ * (1.0 + 1e-9) or stream.n_frames < 2:
        return stream
    return stream.resampled(ANALYSIS_RATE_HZ)


def joined_phrase(parts: Sequence[Phrase]) -> Phrase:
    """One continuous phrase from consecutive fragments: their span, texts and lowest confidence."""
    confs = [p.confidence for p in parts]
    conf = None if any(c is None for c in confs) else min(c for c in confs if c is not None)
    return Phrase(parts[0].start, max(p.end for p in parts), " ".join(p.text for p in parts), conf)


CHILD_PHRASE_GAP_S = 0.25
"""A participant's phrases less than this apart are one utterance (:func:`child_utterances`).
The policy reads a state's phrases by meaning, and a recogniser that reports word by word
would hand it "i", "am", "sad": their mean embedding is not that of "i am sad" (seed 0, P04
held out, words 0.1 s apart: policy 0.872 -> 0.846). The simulator's children never pause
less than 1 s between phrases (seeds 0 and 5: 296 phrases), so nothing there is joined."""


def child_utterances(
    phrases: Sequence[Phrase], *, max_gap_s: float = CHILD_PHRASE_GAP_S
) -> list[Phrase]:
    """The participant's phrases in time order, each joined to the one before it if it starts
    less than ``max_gap_s`` after that one ends (fragments follow each other; phrases that
    overlap are a recogniser's rival hypotheses, not halves, and stay apart).

    The live intake joins the same way as each phrase arrives (``services/live.py``), so a
    live state and a recorded one read the same utterance."""
    runs: list[list[Phrase]] = []
    for p in sorted(phrases, key=lambda p: p.start):
        if runs and 0.0 <= p.start - runs[-1][-1].end < max_gap_s:
            runs[-1].append(p)
        else:
            runs.append([p])
    return [joined_phrase(r) if len(r) > 1 else r[0] for r in runs]


def trial_recordings(demo: Demonstration) -> list[TrialRecording]:
    """Split a demonstration into its trials (on ``trial_start`` events), annotations left out.

    The robot joints are at most :data:`ANALYSIS_RATE_HZ` (:func:`analysis_stream`); the
    participant's phrase fragments are joined (:func:`child_utterances`)."""
    out = []
    robot = analysis_stream(demo.robot_joints)
    child_phrases = child_utterances(demo.child_phrases)
    for span in demo.trials():
        rj, rt0 = _slice(robot, span.start_s, span.end_s)
        cj, ct0 = _slice(demo.child_joints, span.start_s, span.end_s)
        last = span.index == len(demo.trials()) - 1

        def inside(t: float, span=span, last=last) -> bool:
            return span.start_s <= t < span.end_s or (last and t == span.end_s)

        out.append(
            TrialRecording(
                session_id=demo.session.id,
                participant=demo.session.participant,
                trial_index=span.index,
                start_s=span.start_s,
                end_s=span.end_s,
                robot_joints=rj,
                robot_t0_s=rt0,
                robot_rate_hz=robot.rate_hz,
                child_joints=cj,
                child_t0_s=ct0,
                child_rate_hz=demo.child_joints.rate_hz,
                robot_phrases=tuple(p for p in demo.robot_phrases if inside(p.start)),
                child_phrases=tuple(p for p in child_phrases if inside(p.start)),
                events=tuple(e for e in demo.events if inside(e.t)),
                wizard=demo.session.wizard,
            )
        )
    return out


@dataclass(frozen=True)
class Action:
    """A segmented robot action: a span of one trial with at most one robot phrase.

    ``joints`` is the robot's joint segment over the span, gaps interpolated, ``(n, 12)``.
    """

    session_id: str
    trial_index: int
    start_s: float
    end_s: float
    phrase: str | None
    joints: np.ndarray = field(repr=False, compare=False)
    rate_hz: float = 20.0

    @property
    def trial_key(self) -> tuple[str, int]:
        return (self.session_id, self.trial_index)


@dataclass(frozen=True)
class BodyFrame:
    """The units a session's robot joints are compared in (D_a): relative to the rest posture,
    in forearm lengths (a rigid segment, so a robust body scale whatever the person's size).

    ``rest`` ``(12,)`` in metres is the session's; ``trial_rest`` holds the rest postures of
    trials measured on their own (people settle their hands differently from one trial to
    the next), by trial index.
    """

    rest: np.ndarray
    forearm: float
    trial_rest: dict[int, np.ndarray] = field(default_factory=dict)

    def express(self, joints: np.ndarray, trial_index: int | None = None) -> np.ndarray:
        """``joints`` ``(n, 12)`` of trial ``trial_index`` (None: the session's rest) in these units."""
        rest = self.rest if trial_index is None else self.trial_rest.get(trial_index, self.rest)
        return (joints - rest) / self.forearm

    def to_dict(self) -> dict:
        return {
            "rest": self.rest.tolist(),
            "forearm": self.forearm,
            "trial_rest": {str(k): r.tolist() for k, r in sorted(self.trial_rest.items())},
        }

    @classmethod
    def from_dict(cls, data: dict) -> BodyFrame:
        """From :meth:`to_dict` (models stored before trials had their own rest have none)."""
        return cls(
            np.asarray(data["rest"], dtype=np.float64),
            float(data["forearm"]),
            {
                int(k): np.asarray(r, dtype=np.float64)
                for k, r in (data.get("trial_rest") or {}).items()
            },
        )


REWARD_LEAD_S = 0.5
"""How long a robot action may already have been going when the wizard's button is pressed for it."""
REWARD_WINDOW_S = 3.0
"""How long after the wizard's button is pressed the robot action it is for may start."""
BUTTON_EVENTS = ("prompt_level", "reward")
"""Event types of the console's per-action buttons: each press is for one robot action."""


class _Timed(Protocol):
    """Anything with a start time (a learned :class:`Action`, an annotated action)."""

    @property
    def start_s(self) -> float: ...


def pressed_for(t_s: float, starts_s: Sequence[float]) -> int | None:
    """Which of some things starting at ``starts_s`` (time order) a console button pressed at
    ``t_s`` was for: the first starting from ``REWARD_LEAD_S`` before the press to
    ``REWARD_WINDOW_S`` after it."""
    for i, s in enumerate(starts_s):
        if t_s - REWARD_LEAD_S <= s <= t_s + REWARD_WINDOW_S:
            return i
    return None


def button_presses_s(trial: TrialRecording) -> list[float]:
    """Times of the trial's per-action button presses (:data:`BUTTON_EVENTS`), in time order."""
    return sorted(e.t for e in trial.events if e.type in BUTTON_EVENTS)


def rewards_of_actions(trial: TrialRecording, actions: Sequence[_Timed]) -> list[str | None]:
    """Per action of ``trial`` (time order), the reward the wizard's ``reward`` button named for
    it (:func:`pressed_for`; None for the other actions)."""
    out: list[str | None] = [None] * len(actions)
    starts = [a.start_s for a in actions]
    for e in trial.events:
        if e.type != "reward" or not e.has_value or e.value is None:
            continue
        i = pressed_for(e.t, starts)
        if i is not None:
            out[i] = str(e.value)
    return out


def prompted_actions(trial: TrialRecording, actions: Sequence[_Timed]) -> list[bool]:
    """Per action of ``trial`` (time order): the wizard's ``prompt_level`` button was pressed
    for it (:func:`pressed_for`), so it is a prompt whatever its words."""
    out = [False] * len(actions)
    starts = [a.start_s for a in actions]
    for e in trial.events:
        if e.type == "prompt_level":
            i = pressed_for(e.t, starts)
            if i is not None:
                out[i] = True
    return out


PRUNED = -1  # label of an action that clustering dropped (a tiny skill cluster) or a repair deleted


@dataclass
class BehaviorModel:
    """The learned structure T = {t_i}, t_i = {B_i}: per action, its skill and its behavior.

    ``skill_of_action[i]`` and ``behavior_of_action[i]`` are integer ids (``PRUNED`` for dropped
    actions); behavior ids are global (unique across skills) and each behavior lies in one
    skill (``skill_of_behavior``). ``hidden[i]`` marks actions kept for the policy but never
    performed. ``trial_skill`` maps each trial key to its skill id (``PRUNED`` if dropped).
    A repair edits a copy of these arrays; the actions themselves never change.
    """

    actions: list[Action]
    skill_of_action: np.ndarray
    behavior_of_action: np.ndarray
    trial_skill: dict[tuple[str, int], int]
    hidden: np.ndarray | None = None
    params: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.actions)
        self.skill_of_action = np.asarray(self.skill_of_action, dtype=np.int64).reshape(n)
        self.behavior_of_action = np.asarray(self.behavior_of_action, dtype=np.int64).reshape(n)
        self.hidden = (
            np.zeros(n, dtype=bool) if self.hidden is None else np.asarray(self.hidden, dtype=bool)
        )

    @property
    def skill_of_behavior(self) -> dict[int, int]:
        out: dict[int, int] = {}
        for s, b in zip(
            self.skill_of_action.tolist(), self.behavior_of_action.tolist(), strict=True
        ):
            if b != PRUNED:
                out[b] = s
        return out

    def skills(self) -> list[int]:
        return sorted({int(s) for s in self.skill_of_action if s != PRUNED})

    def behaviors_of_skill(self, skill: int) -> list[int]:
        return sorted({b for b, s in self.skill_of_behavior.items() if s == skill})

    def actions_of_trial(self, key: tuple[str, int]) -> list[int]:
        """Indices of the trial's actions in time order."""
        idx = [i for i, a in enumerate(self.actions) if a.trial_key == key]
        return sorted(idx, key=lambda i: self.actions[i].start_s)
