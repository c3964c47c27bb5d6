"""The transparent KNN policy (paper §IV-E): which behavior the robot should perform next, and why.

For every target skill the policy keeps a **state-behavior table**: one entry per demonstrated
robot action after the trial's first (the S^D), holding the state that preceded it and the
behavior it belongs to, plus one ``End`` entry after each trial's last action. A state (eq. 2)
is the participant's joints and phrases from the start of the previous action to the moment
the next one began (capped at a response window, as the live console sees it), and the
trial's behavior history ``{b_1, ..., b_{t-1}}``.

To suggest, the policy looks the history up in the skill's table. Among the entries with the
same **full** history it takes the nearest child state(s) by the action metric D_a of eq. 3-4
(:class:`~backend.learning.distance.ActionDistance`, applied to the child's joints and
phrases). The suggestion is **certain** when that distance is below a threshold calibrated on
the training data (see :meth:`KNNPolicy.fit`). Otherwise, or when no entry has the full
history, the history is **softened** to the last behavior ``{b_{t-1}}``; a history never seen
at all still yields the nearest state of the skill. Every suggestion names the neighbors that
decided it and ranks the skill's other behaviors with their own best neighbor, so a therapist
can see why the robot proposes what it proposes.

Two presets:

``paper``
    the policy as published: K=1, the child's raw joints at their own rate, the D_a the
    behaviors were clustered with, softening to ``{b_{t-1}}`` only.
``default``
    the same table and the same metric family, with what the simulated data showed to matter:
    a soft history match (every entry of the skill competes, paying a penalty per step its
    history is softened: same last behavior repeated as often, i.e. the DQN paper's prompt
    count p_t; same last behavior; another), the D_a scales re-fitted on child states with
    silence as far from any phrase as two phrases can be (saying nothing is a response of its
    own), per-skill modality weights and history penalty chosen by leave-one-participant-out
    accuracy (the paper tuned c and d on training data), for skills answered in words the
    child's response before D_a (did the child speak, how near in meaning its words come to
    what the skill's prompt, praise and rewards say, with a weight that outweighs any history
    penalty: right answer, wrong answer and silence decide the wizard's next behavior), and
    the child's joints at 5 Hz (as
    accurate as 10 or 20 Hz here, and 4-16x less DTW work), and executed actions mapped to
    their behavior (the history) by the nearest learned action's phrase first, its gesture
    second (``executed_gesture_weight``: an S^D and a prompt often carry the same modelled
    gesture, and eq. 4's attention then lets the gesture decide), and the response step
    decided by protocol role pooled across skills (``role_model``: after the S^D or a prompt,
    the child's response measured against what its own skill asks, against every skill's
    demonstrations, gives the odds of consequence, S^D again, prompt and ``End``; a skill's
    table holds too few such decisions to learn them alone), and certainty decided by the
    state distance alone on any history match (``certain_history="any"``: with the soft match a
    near neighbor on a softened history is as good evidence as one on the full history; the
    match stays in the suggestion). Forearm-unit joints
    (``scale_joints``: a window's forearm estimate is noisy), mirrored-arm matching
    (``mirror_invariant``), K > 1, local scaling (``local_scaling``) and gesture response
    features (``gesture_features``: the child's motion against the modelled gestures by
    subsequence DTW) are options that did not pay on the simulated data.

Accepted suggestions can be taught live: :meth:`KNNPolicy.add_online_entry` appends an entry
with provenance to an online layer over the fitted tables (listed, undone, and folded into the
next model version by refitting with ``extra_entries``).

Behavior ids are the model's; :data:`END` (-2) is the ``End`` behavior, rendered ``"End"``.
"""

from __future__ import annotations

import itertools
import math
import uuid
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields, replace
from datetime import UTC, datetime
from typing import Any, Literal

import numba
import numpy as np
from scipy.ndimage import median_filter

from backend.learning.distance import ActionDistance, ActionSet
from backend.learning.recordings import (
    PRUNED,
    Action,
    BehaviorModel,
    TrialRecording,
    prompted_actions,
    rewards_of_actions,
)
from backend.learning.segmentation import interpolate_lost

END = -2
"""Behavior id of ``End``: the trial is over, the console moves on to the next skill."""

N_CHANNELS = 12
_EPS = 1e-9

HistoryMatch = Literal["full", "softened", "none"]
"""Which history a neighbor matched: the full ``{b_1..b_{t-1}}``, the softened ``{b_{t-1}}``,
or none (the skill had no entry with the same last behavior either)."""


class PolicyInputError(ValueError):
    """A state the policy cannot answer (unknown skill, malformed joints, empty history, ...)."""


def behavior_name(behavior: int) -> str | int:
    """JSON rendering of a behavior id: ``"End"`` for :data:`END`, the id otherwise."""
    return "End" if behavior == END else int(behavior)


# --------------------------------------------------------------------------- parameters

_PRESETS: dict[str, dict[str, Any]] = {
    "paper": {
        "k": 1,
        "weighting": "uniform",
        "soften_with_count": False,
        "scale_joints": False,
        "mirror_invariant": False,
        "refit_state_metric": False,
        "state_rate_hz": 0.0,
        "state_weighting": "paper",
        "gesture_weight": 1.0,
        "verbal_weight": 1.0,
        "center_joints": False,
        "soften_when_far": True,
        "modality_weights": "fixed",
        "local_scaling": False,
        "missing_phrase_distance": None,
        "history_penalty": None,
        "term_scale": None,
        "response_features": False,
        "gesture_features": False,
        "executed_gesture_weight": None,
        "role_model": False,
        "certain_history": "full",
    },
    "default": {
        "k": 1,
        "weighting": "distance",
        "soften_with_count": True,
        "scale_joints": False,
        "mirror_invariant": False,
        "refit_state_metric": True,
        "state_rate_hz": 5.0,
        "state_weighting": "unit_free",
        "gesture_weight": 1.0,
        "verbal_weight": 1.0,
        "center_joints": False,
        "soften_when_far": True,
        "modality_weights": "per_skill",
        "local_scaling": False,
        "missing_phrase_distance": 2.0,
        "history_penalty": "auto",
        "term_scale": "median",
        "response_features": True,
        "gesture_features": False,
        "executed_gesture_weight": 0.2,
        "role_model": True,
        "certain_history": "any",
    },
}
PRESETS = tuple(_PRESETS)
# The softest history level (see _history_level) a certain suggestion may rest on.
_CERTAIN_LEVEL = {"full": 0, "count": 1, "any": 3}
_NONE_IS_A_VALUE = ("history_penalty", "term_scale", "executed_gesture_weight")
_PENALTIES = (0.1, 0.3, 1.0, 3.0)  # history_penalty="auto" candidates, in D_a units
_WEIGHT_RATIOS = (1 / 30, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0)  # d / c candidates of per-skill attention
# Weight of the response features per kind of skill, in D_a units: for skills answered in words
# a different response (silence against speech, an answer that matches the behaviors' words
# against one that does not) costs as much as the largest history penalty, so the child's
# response dominates the state distance. Skills answered by moving have no such feature yet
# (hand travel alone did not separate right from wrong gestures on the simulated data).
_RESPONSE_WEIGHT = {"verbal": 3.0, "motion": 3.0}


@dataclass
class PolicyParams:
    """Options of :class:`KNNPolicy`. Fields left ``None`` take the preset's value.

    Parameters
    ----------
    preset:
        ``"default"`` or ``"paper"`` (the published policy).
    k:
        Neighbors that vote among the entries of the matched history (paper: 1).
    threshold:
        D_a below which a full-history suggestion is certain; ``None`` calibrates it in
        :meth:`KNNPolicy.fit`.
    weighting:
        ``"uniform"`` votes or ``"distance"`` (inverse-distance) votes among the K neighbors.
    soften_with_count:
        Soften the history first to ``({b_{t-1}}, t)`` (last behavior and number of actions
        so far), then to ``{b_{t-1}}``.
    scale_joints:
        Measure the child's joints in units of the child's median forearm length.
    mirror_invariant:
        Compare child gestures also with the arms mirrored (left-handed children), keeping the
        nearer.
    refit_state_metric:
        Re-fit D_a's unit-median scales on the table's child states instead of using the
        robot actions' scales.
    state_rate_hz:
        Resample the child's joints to this rate for the state distance (0: keep their rate).
    state_weighting, gesture_weight, verbal_weight:
        ``weighting``, ``gesture_weight`` (c) and ``verbal_weight`` (d) of the re-fitted state
        metric (see :class:`~backend.learning.distance.ActionDistance`).
    center_joints:
        Measure the child's joints relative to the window's first posture (so a child's own
        way of standing does not count as a response).
    modality_weights:
        ``"fixed"`` (``gesture_weight``, ``verbal_weight`` everywhere) or ``"per_skill"``: each
        skill's own weights, chosen by leave-one-participant-out accuracy on its table.
    local_scaling:
        Measure the distance to each entry in units of its spread (the distance to its nearest
        same-behavior twin from another participant): right answers must match tightly,
        wrong answers, which vary, loosely.
    history_penalty:
        ``None`` (the paper): hard history levels, full first, softened when none is near.
        A number: every entry of the skill competes, its distance increased by this much per
        level its history is softened (same last behavior repeated as often; same last
        behavior; another). ``"auto"``: chosen per skill by leave-one-participant-out accuracy.
    term_scale:
        ``term_scale`` of the re-fitted state metric (``"median"``: each term in units of its
        median, so distances keep their meaning; ``None``: the action metric's).
    missing_phrase_distance:
        Verbal distance between a state where the child spoke and one where it did not, in the
        re-fitted state metric (2 = the farthest two unit vectors can be: saying nothing is a
        response of its own); ``None`` keeps the action metric's.
    response_features:
        Compare states also on what the child's response was relative to the skill's own
        behaviors, before D_a: did the child speak, did the child move (hand travel in forearm
        units), and how near the child's phrases come in meaning to each behavior's phrases
        (the prompt says the answer, the S^D asks for it, a reward names what was asked for).
        Their weight is chosen per skill by leave-one-participant-out accuracy.
    gesture_features:
        With ``response_features``, for skills answered by moving: how far the child's hands
        went and how near the child's best-matching stretch of motion comes to each
        behavior's modelled gesture (subsequence DTW, body-relative in forearm units, either
        hand), so a right gesture, a wrong one and none are told apart.
    soften_when_far:
        When the nearest full-history entry is beyond the threshold, answer from the softened
        history (the paper) rather than from the full-history vote.
    response_window_s:
        A state lasts at most this long after the previous action's end (the console's
        response window).
    certain_history:
        The softest history match a certain suggestion may rest on: ``"full"`` (the paper:
        a softened answer is never certain), ``"count"`` (also the same last behavior given
        as often, the DQN paper's prompt count) or ``"any"`` (the state distance alone
        decides; the history match stays in the suggestion for the wizard to see). It applies
        with a history penalty; with hard history levels (``history_penalty=None``) only a
        full-history answer is certain, as in the paper. With a penalty the entries of every
        level already compete, so a near neighbor on a softened history is as strong evidence
        as one on the full history: on held-out simulated participants it separated right
        from wrong answers better than the history level did (see DEVELOPERS.md).
    min_certain_fraction:
        Calibration keeps at least this share of calibration decisions certain.
    n_neighbors_shown:
        Neighbors listed in a suggestion (at least ``k``).
    executed_gesture_weight:
        How an executed robot action is mapped to its behavior (the history): ``None`` (the
        paper) by D_a to the nearest learned action; a number: by the phrase distance plus
        this weight times the gesture distance (both in units of their median within the
        skill), so the words decide and the gesture breaks near-ties.
    role_model:
        Decide the response step (after the S^D or a prompt) by protocol role, pooled across
        skills: the child's response measured against what its own skill asks (see
        :class:`_RoleModel`) gives the probability of consequence, S^D again, prompt and
        ``End``; every entry's distance grows by ``_ROLE_WEIGHT`` times one minus the
        probability of its behavior's role, so the skill's own entries of the likely role
        decide which behavior (which praise, which reward).
    """

    preset: str = "default"
    k: int | None = None
    threshold: float | None = None
    weighting: str | None = None
    soften_with_count: bool | None = None
    scale_joints: bool | None = None
    mirror_invariant: bool | None = None
    refit_state_metric: bool | None = None
    state_rate_hz: float | None = None
    state_weighting: str | None = None
    gesture_weight: float | None = None
    verbal_weight: float | None = None
    center_joints: bool | None = None
    soften_when_far: bool | None = None
    modality_weights: str | None = None
    local_scaling: bool | None = None
    missing_phrase_distance: float | None = None
    response_features: bool | None = None
    gesture_features: bool | None = None
    role_model: bool | None = None
    certain_history: str | None = None
    history_penalty: float | str | None = field(default="preset")
    term_scale: str | None = field(default="preset")
    executed_gesture_weight: float | str | None = field(default="preset")
    response_window_s: float = 6.0
    min_certain_fraction: float = 1.0 / 3.0
    n_neighbors_shown: int = 3

    def __post_init__(self) -> None:
        if self.preset not in _PRESETS:
            raise ValueError(f"unknown policy preset {self.preset!r}; known: {', '.join(PRESETS)}")
        for name in _NONE_IS_A_VALUE:
            if getattr(self, name) == "preset":
                setattr(self, name, _PRESETS[self.preset][name])
        for name, value in _PRESETS[self.preset].items():
            if name not in _NONE_IS_A_VALUE and getattr(self, name) is None:
                setattr(self, name, value)
        if not isinstance(self.k, int) or self.k < 1:
            raise ValueError(f"k must be a positive integer, got {self.k!r}")
        if self.weighting not in ("uniform", "distance"):
            raise ValueError(f"weighting must be 'uniform' or 'distance', got {self.weighting!r}")
        if self.threshold is not None and not (
            math.isfinite(self.threshold) and self.threshold >= 0
        ):
            raise ValueError(
                f"threshold must be a non-negative number or None, got {self.threshold!r}"
            )
        if self.state_rate_hz < 0:
            raise ValueError(
                f"state_rate_hz must be positive (or 0 to keep), got {self.state_rate_hz!r}"
            )
        if self.state_weighting not in ("unit_free", "paper"):
            raise ValueError(
                f"state_weighting must be 'unit_free' or 'paper', got {self.state_weighting!r}"
            )
        if self.certain_history not in _CERTAIN_LEVEL:
            raise ValueError(
                f"certain_history must be one of {', '.join(_CERTAIN_LEVEL)}, "
                f"got {self.certain_history!r}"
            )
        if self.response_window_s <= 0:
            raise ValueError(f"response_window_s must be positive, got {self.response_window_s!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> PolicyParams:
        """Build from a dict (unknown keys refused, so a typo in a request is not ignored)."""
        data = dict(data or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown policy parameters: {', '.join(unknown)}")
        return cls(**data)


# --------------------------------------------------------------------------- states


def _as_embedding(vec: Any, where: str) -> np.ndarray:
    e = np.asarray(vec, dtype=np.float64)
    if e.ndim != 1 or e.size == 0:
        raise PolicyInputError(f"{where}: embedding must be a 1-D vector, got shape {e.shape}")
    if not np.isfinite(e).all():
        raise PolicyInputError(f"{where}: embedding holds non-finite values")
    n = float(np.linalg.norm(e))
    if n < 1e-6:
        raise PolicyInputError(f"{where}: embedding is the zero vector")
    return e / n


@dataclass(frozen=True)
class ChildState:
    """What the participant did since the previous robot action began.

    ``joints`` is the participant's tracked upper body over the window, ``(n, 12)`` float64
    in metres (NaN where tracking was lost, ``n`` may be 0), sampled at ``rate_hz``.
    ``phrases`` are ``(text, unit embedding)`` pairs, embedded by the caller as each phrase
    arrives so that a suggestion costs no sentence-transformer call. ``start_s``/``end_s``
    locate the window (session seconds) for provenance.
    """

    joints: np.ndarray
    rate_hz: float
    phrases: tuple[tuple[str, np.ndarray], ...] = ()
    start_s: float | None = None
    end_s: float | None = None

    def __post_init__(self) -> None:
        try:
            j = np.asarray(self.joints, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise PolicyInputError(f"child joints are not numeric: {exc}") from None
        if j.ndim == 1 and j.size == 0:
            j = j.reshape(0, N_CHANNELS)
        if j.ndim != 2 or j.shape[1] != N_CHANNELS:
            raise PolicyInputError(
                f"child joints must have shape (frames, {N_CHANNELS}), got {j.shape}"
            )
        if np.isinf(j).any():
            raise PolicyInputError("child joints hold infinite values (use NaN for lost tracking)")
        if not (
            isinstance(self.rate_hz, (int, float))
            and math.isfinite(self.rate_hz)
            and self.rate_hz > 0
        ):
            raise PolicyInputError(
                f"child joint rate_hz must be a positive number, got {self.rate_hz!r}"
            )
        phrases = []
        for i, p in enumerate(self.phrases):
            if not (isinstance(p, (tuple, list)) and len(p) == 2 and isinstance(p[0], str)):
                raise PolicyInputError(f"child phrase {i} must be a (text, embedding) pair")
            phrases.append((p[0], _as_embedding(p[1], f"child phrase {i} ({p[0]!r})")))
        object.__setattr__(self, "joints", j)
        object.__setattr__(self, "phrases", tuple(phrases))

    @property
    def texts(self) -> tuple[str, ...]:
        return tuple(t for t, _ in self.phrases)

    def embedding(self) -> np.ndarray | None:
        """The phrases' meaning as one unit vector (their normalised mean), None if silent."""
        if not self.phrases:
            return None
        m = np.mean([e for _, e in self.phrases], axis=0)
        n = float(np.linalg.norm(m))
        return m / n if n > 1e-9 else self.phrases[-1][1]

    def joint_summary(self) -> dict[str, float | int]:
        """A few numbers a therapist can read: duration, tracking loss, how much the hands moved."""
        cached = self.__dict__.get("_summary")
        if cached is None:
            cached = self._joint_summary()
            object.__setattr__(self, "_summary", cached)  # the state is immutable: compute once
        return dict(cached)

    def _joint_summary(self) -> dict[str, float | int]:
        j = self.joints
        n = len(j)
        lost = float(np.isnan(j).any(axis=1).mean()) if n else 1.0
        out: dict[str, float | int] = {
            "frames": n,
            "duration_s": round(n / self.rate_hz, 3),
            "lost_fraction": round(lost, 3),
        }
        filled = _fill_gaps(j)
        if len(filled) >= 2:
            hands = filled[:, [0, 1, 2, 6, 7, 8]].reshape(-1, 2, 3)
            speed = np.linalg.norm(np.diff(hands, axis=0), axis=2).max(axis=1) * self.rate_hz
            rise = (hands[:, :, 2] - hands[0, :, 2]).max()
            reach = np.linalg.norm(hands - hands[0], axis=2).max()
            out |= {
                "mean_hand_speed_m_s": round(float(speed.mean()), 4),
                "max_hand_rise_m": round(float(rise), 4),
                "max_hand_travel_m": round(float(reach), 4),
            }
        return out

    def to_dict(self, *, include_data: bool = False) -> dict[str, Any]:
        out: dict[str, Any] = {
            "start_s": self.start_s,
            "end_s": self.end_s,
            "rate_hz": self.rate_hz,
            "phrases": list(self.texts),
            "joint_summary": self.joint_summary(),
        }
        if include_data:
            out["frames"] = [[None if v != v else v for v in row] for row in self.joints.tolist()]
            out["embeddings"] = [e.tolist() for _, e in self.phrases]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ChildState:
        """Inverse of ``to_dict(include_data=True)``."""
        frames = np.array(
            [[np.nan if v is None else v for v in row] for row in data.get("frames", [])],
            dtype=np.float64,
        ).reshape(-1, N_CHANNELS)
        texts, embs = data.get("phrases", []), data.get("embeddings", [])
        if len(texts) != len(embs):
            raise PolicyInputError(f"{len(texts)} phrases but {len(embs)} embeddings")
        return cls(
            joints=frames,
            rate_hz=float(data["rate_hz"]),
            phrases=tuple(
                (t, np.asarray(e, dtype=np.float64)) for t, e in zip(texts, embs, strict=True)
            ),
            start_s=data.get("start_s"),
            end_s=data.get("end_s"),
        )


@dataclass(frozen=True)
class PolicyState:
    """The state of eq. 2: the trial's skill, its behavior history so far, the child's window."""

    skill: int
    history: tuple[int, ...]
    child: ChildState

    def __post_init__(self) -> None:
        object.__setattr__(self, "history", tuple(int(b) for b in self.history))


# --------------------------------------------------------------------------- results


@dataclass
class TableEntry:
    """One row of a skill's state-behavior table: the state before a behavior, and the behavior.

    ``source`` is ``"demonstration"`` (from a training trial) or ``"online"`` (an accepted
    suggestion taught live); ``session_id``/``trial_index``/``start_s``/``end_s`` say where
    the state was observed, ``created_at`` when the entry was made (ISO 8601, UTC), and
    ``suggestion_id`` which suggestion it confirms (online entries).
    """

    entry_id: str
    skill: int
    history: tuple[int, ...]
    behavior: int
    child: ChildState = field(repr=False)
    source: str = "demonstration"
    session_id: str | None = None
    trial_index: int | None = None
    start_s: float | None = None
    end_s: float | None = None
    created_at: str | None = None
    suggestion_id: str | None = None

    def to_dict(self, *, include_state: bool = False) -> dict[str, Any]:
        """JSON form; ``include_state`` adds the child's frames and embeddings (to persist it)."""
        return {
            "entry_id": self.entry_id,
            "skill": self.skill,
            "history": [behavior_name(b) for b in self.history],
            "behavior": behavior_name(self.behavior),
            "source": self.source,
            "session_id": self.session_id,
            "trial_index": self.trial_index,
            "start_s": self.start_s,
            "end_s": self.end_s,
            "created_at": self.created_at,
            "suggestion_id": self.suggestion_id,
            "child": self.child.to_dict(include_data=include_state),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TableEntry:
        """Inverse of ``to_dict(include_state=True)``."""

        def bid(v: Any) -> int:
            return END if v == "End" else int(v)

        return cls(
            entry_id=str(data["entry_id"]),
            skill=int(data["skill"]),
            history=tuple(bid(b) for b in data["history"]),
            behavior=bid(data["behavior"]),
            child=ChildState.from_dict(data["child"]),
            source=str(data.get("source", "online")),
            session_id=data.get("session_id"),
            trial_index=data.get("trial_index"),
            start_s=data.get("start_s"),
            end_s=data.get("end_s"),
            created_at=data.get("created_at"),
            suggestion_id=data.get("suggestion_id"),
        )


@dataclass
class Neighbor:
    """A table entry that decided (or supports) a suggestion, as the console shows it."""

    entry_id: str
    session_id: str | None
    trial_index: int | None
    start_s: float | None
    end_s: float | None
    phrases: tuple[str, ...]
    joint_summary: dict[str, float | int]
    behavior: int
    distance: float
    history_match: HistoryMatch
    source: str = "demonstration"

    def to_dict(self) -> dict[str, Any]:
        return {
            "entry_id": self.entry_id,
            "session_id": self.session_id,
            "trial_index": self.trial_index,
            "start_s": self.start_s,
            "end_s": self.end_s,
            "phrases": list(self.phrases),
            "joint_summary": self.joint_summary,
            "behavior": behavior_name(self.behavior),
            "distance": _round(self.distance),
            "history_match": self.history_match,
            "source": self.source,
        }


@dataclass
class Alternative:
    """Another behavior of the skill, ranked (1 = the next best), with its own best neighbor."""

    behavior: int
    rank: int
    distance: float | None
    history_match: HistoryMatch | None
    neighbor: Neighbor | None

    def to_dict(self) -> dict[str, Any]:
        return {
            "behavior": behavior_name(self.behavior),
            "rank": self.rank,
            "distance": None if self.distance is None else _round(self.distance),
            "history_match": self.history_match,
            "neighbor": None if self.neighbor is None else self.neighbor.to_dict(),
        }


@dataclass
class Suggestion:
    """The policy's answer: what to do next, how sure it is, and the evidence."""

    suggestion_id: str
    skill: int
    history: tuple[int, ...]
    behavior: int
    certain: bool
    distance: float
    threshold: float
    history_match: HistoryMatch
    neighbors: list[Neighbor]
    alternatives: list[Alternative]
    response: dict[str, Any] | None = None
    """The pooled response decision (``role_model``): the child's response features, the role
    probabilities and the other skills' demonstrations that gave them; None when not used."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "suggestion_id": self.suggestion_id,
            "skill": self.skill,
            "history": [behavior_name(b) for b in self.history],
            "behavior": behavior_name(self.behavior),
            "certain": self.certain,
            "distance": _round(self.distance),
            "threshold": _round(self.threshold),
            "history_match": self.history_match,
            "neighbors": [n.to_dict() for n in self.neighbors],
            "alternatives": [a.to_dict() for a in self.alternatives],
            "response": self.response,
        }


def _round(x: float) -> float | None:
    return None if not math.isfinite(x) else round(float(x), 6)


# --------------------------------------------------------------------------- joint handling


def _fill_gaps(frames: np.ndarray) -> np.ndarray:
    """Linear interpolation of NaNs per channel (edges held); ``(0, 12)`` if nothing was tracked."""
    j = np.asarray(frames, dtype=np.float64)
    if len(j) == 0:
        return j.reshape(0, j.shape[1] if j.ndim == 2 else N_CHANNELS)
    bad = np.isnan(j)
    if not bad.any():
        return j
    valid_rows = ~bad.all(axis=1)
    if not valid_rows.any():
        return np.zeros((0, j.shape[1]))
    out = j.copy()
    t = np.arange(len(j))
    for c in range(j.shape[1]):
        ok = ~bad[:, c]
        if ok.all():
            continue
        # A channel lost for the whole window gets the mean of the tracked channels' last value
        # would be arbitrary; zero (the body origin) keeps it finite and equal across states.
        out[:, c] = np.interp(t, t[ok], j[ok, c]) if ok.any() else 0.0
    return out


def _resample(frames: np.ndarray, rate_hz: float, target_hz: float | None) -> np.ndarray:
    if target_hz is None or len(frames) < 2 or abs(target_hz - rate_hz) < 1e-9:
        return frames
    n_out = max(1, round(len(frames) * target_hz / rate_hz))
    t_in = np.arange(len(frames)) / rate_hz
    t_out = np.arange(n_out) / target_hz
    return np.column_stack([np.interp(t_out, t_in, frames[:, c]) for c in range(frames.shape[1])])


def _forearm_m(frames: np.ndarray) -> float:
    """Median hand-elbow distance over both arms: the person's own length unit."""
    left = np.linalg.norm(frames[:, 0:3] - frames[:, 3:6], axis=1)
    right = np.linalg.norm(frames[:, 6:9] - frames[:, 9:12], axis=1)
    med = float(np.median(np.concatenate([left, right])))
    return med if med > 1e-3 else 1.0


def _mirror(frames: np.ndarray) -> np.ndarray:
    """Swap the arms and flip x: the same gesture made with the other hand."""
    m = np.concatenate([frames[:, 6:12], frames[:, 0:6]], axis=1).copy()
    m[:, 0::3] *= -1.0
    return m


# --------------------------------------------------------------------------- the state metric


class _StateMetric:
    """D_a (eq. 3-4) on child states, with the preset's state-specific features."""

    def __init__(
        self,
        distance: ActionDistance,
        params: PolicyParams,
        states: Sequence[ChildState],
        *,
        dim: int | None,
    ) -> None:
        self.params = params
        self.rate_hz = params.state_rate_hz or None
        self.dim = dim
        if params.refit_state_metric:
            cfg = distance.get_params() | {
                "rate_hz": self.rate_hz or distance.rate_hz,
                "weighting": params.state_weighting,
                "gesture_weight": params.gesture_weight,
                "verbal_weight": params.verbal_weight,
            }
            if params.missing_phrase_distance is not None:
                cfg["missing_phrase_distance"] = params.missing_phrase_distance
            if params.term_scale is not None:
                cfg["term_scale"] = params.term_scale
            self.metric = ActionDistance(**cfg)
            self.metric.fit(self.prepare(states))
        else:
            self.metric = distance

    def _joints(self, child: ChildState, *, mirrored: bool = False) -> np.ndarray:
        j = _fill_gaps(child.joints)
        if len(j) == 0:
            return np.zeros((0, N_CHANNELS))
        scale = _forearm_m(j) if self.params.scale_joints else 1.0
        if self.params.center_joints:
            j = j - np.median(j[: max(1, round(0.5 * child.rate_hz))], axis=0)
        j = j / scale
        if mirrored:
            j = _mirror(j)
        return np.ascontiguousarray(_resample(j, child.rate_hz, self.rate_hz))

    def prepare(self, states: Sequence[ChildState], *, mirrored: bool = False) -> ActionSet:
        """Pack states for D_a, every set with the same embedding width (silent sets included)."""
        embs = [s.embedding() for s in states]
        for e in embs:
            if e is None:
                continue
            if self.dim is None:
                self.dim = int(e.shape[0])
            elif e.shape[0] != self.dim:
                raise PolicyInputError(
                    f"phrase embedding has {e.shape[0]} dimensions, the policy's have {self.dim}"
                )
        out = self.metric_for_packing().prepare(
            [self._joints(s, mirrored=mirrored) for s in states], embs
        )
        dim = self.dim or 1
        if out.embeddings.shape[1] != dim:
            out = replace(out, embeddings=np.zeros((len(states), dim)))
        return out

    def metric_for_packing(self) -> ActionDistance:
        # prepare() only needs rate_hz (for the activity G); before the refit the class is enough.
        return getattr(self, "metric", None) or ActionDistance(rate_hz=self.rate_hz or 20.0)

    def query(self, child: ChildState) -> tuple[ActionSet, ActionSet | None]:
        q = self.prepare([child])
        m = self.prepare([child], mirrored=True) if self.params.mirror_invariant else None
        return q, m

    def parts(
        self, query: tuple[ActionSet, ActionSet | None], table: ActionSet
    ) -> tuple[np.ndarray, np.ndarray]:
        """The two terms of D_a, ``alpha * gesture`` and ``beta * verbal``, query x table.

        The gesture part is the nearer of the plain and the mirrored query (handedness).
        """
        shape = (len(query[0]), len(table))
        if len(table) == 0 or len(query[0]) == 0:
            return np.zeros(shape), np.zeros(shape)
        gest, verbal, alpha, beta = self.metric.terms(query[0], table)
        g = alpha * gest
        if query[1] is not None:
            gest_m, _, alpha_m, _ = self.metric.terms(query[1], table)
            g = np.minimum(g, alpha_m * gest_m)
        return g, beta * verbal


# --------------------------------------------------------------------------- state windows


def state_window_s(
    *,
    previous_start_s: float,
    previous_end_s: float,
    next_start_s: float,
    response_window_s: float = 6.0,
) -> tuple[float, float]:
    """The span of the state before a behavior (spec, "Scripted evaluation").

    From the start of the previous action to the earlier of the next action's start (the
    trial's end, for ``End``) and ``response_window_s`` after the previous action's end.
    """
    end = min(next_start_s, previous_end_s + response_window_s)
    return previous_start_s, max(end, previous_start_s)


def child_state_from_trial(
    trial: TrialRecording, *, start_s: float, end_s: float, embeddings: dict[str, np.ndarray]
) -> ChildState:
    """The participant's joints and phrases over ``[start_s, end_s)`` of a recorded trial.

    Phrases are those that start inside the window; ``embeddings`` maps their text to a unit
    vector (as :class:`~backend.learning.embedding.PhraseEmbedder` returns them).
    """
    rate = trial.child_rate_hz

    def index(t: float) -> int:
        return int(
            min(max(math.ceil((t - trial.child_t0_s) * rate - 1e-9), 0), len(trial.child_joints))
        )

    frames = trial.child_joints[index(start_s) : index(end_s)]
    phrases = tuple(
        (p.text, embeddings[p.text]) for p in trial.child_phrases if start_s <= p.start < end_s
    )
    return ChildState(joints=frames, rate_hz=rate, phrases=phrases, start_s=start_s, end_s=end_s)


def _window_texts(trial: TrialRecording, start_s: float, end_s: float) -> list[str]:
    return [p.text for p in trial.child_phrases if start_s <= p.start < end_s]


# --------------------------------------------------------------------------- executed actions


def action_from_span(trial: TrialRecording, *, start_s: float, end_s: float) -> Action:
    """The robot action over ``[start_s, end_s)`` of a trial, cut as segmentation cuts actions.

    Lost frames are interpolated over the whole trial first; the phrase is the robot phrase
    that overlaps the span most (None if none does).
    """
    joints, tracked = interpolate_lost(trial.robot_joints)
    rate = trial.robot_rate_hz
    if tracked and len(joints):
        i0 = int(np.clip(np.ceil((start_s - trial.robot_t0_s) * rate - 1e-9), 0, len(joints) - 1))
        i1 = int(np.clip(np.ceil((end_s - trial.robot_t0_s) * rate - 1e-9), i0 + 1, len(joints)))
        seg = joints[i0:i1].copy()
    else:
        seg = np.zeros((0, N_CHANNELS))

    def overlap(p: Any) -> float:
        return max(0.0, min(p.end, end_s) - max(p.start, start_s))

    inside = [p for p in trial.robot_phrases if p.text.strip() and overlap(p) > 0]
    phrase = max(inside, key=overlap).text if inside else None
    return Action(
        trial.session_id, trial.trial_index, float(start_s), float(end_s), phrase, seg, rate
    )


BodyFrame = tuple[np.ndarray, float]
"""A session's (rest posture ``(12,)``, forearm length): the learner's joint units."""


def model_body_frames(model: BehaviorModel) -> dict[str, BodyFrame]:
    """The body frames the learner expressed each training session's joints in (none: raw)."""
    frames = model.params.get("body_frame") or {}
    return {
        sid: (np.asarray(v["rest"], dtype=np.float64), float(v["forearm"]))
        for sid, v in frames.items()
    }


def session_body_frames(
    model: BehaviorModel, trials: Sequence[TrialRecording]
) -> dict[str, BodyFrame]:
    """Body frames of new sessions (the robot's joints only), computed as the learner does.

    Empty when the model compares raw joints. The rest posture comes from the segmentation's
    session calibration, the forearm from the median hand-elbow distance of the session.
    """
    if not model_body_frames(model):
        return {}
    from backend.learning.pipeline import LearningParams
    from backend.learning.segmentation import calibrate_sessions

    learning = LearningParams.from_dict(model.params.get("learning") or {})
    calib = calibrate_sessions(trials, params=learning.segmentation())
    out: dict[str, BodyFrame] = {}
    for sid in {t.session_id for t in trials}:
        chunks = [interpolate_lost(t.robot_joints) for t in trials if t.session_id == sid]
        tracked = [j for j, ok in chunks if ok and len(j)]
        if not tracked:
            continue
        j = np.concatenate(tracked)
        rest = (
            calib[sid].rest_posture
            if sid in calib and calib[sid].rest_posture is not None
            else None
        )
        out[sid] = (np.median(j, axis=0) if rest is None else np.asarray(rest), _forearm_m(j))
    return out


class ExecutedActionMatcher:
    """Which learned behavior an executed robot action was: that of its nearest learned action.

    The nearest member of the skill (not the nearest behavior by mean distance): a behavior
    such as praise holds many wordings, and an executed action is one of them. Pruned actions
    are left out, hidden ones kept (hiding only stops the robot from performing them).

    When the learner compared joints in a body frame (rest posture, forearm units), executed
    actions are put in the frame of their session: the model's own sessions are known, others
    are added with :meth:`add_sessions` (from the robot's joints of those sessions).
    """

    def __init__(
        self,
        model: BehaviorModel,
        *,
        distance: ActionDistance,
        embedder: Any,
        gesture_weight: float | None = None,
        prompted: np.ndarray | None = None,
        rewards: Sequence[str | None] | None = None,
    ) -> None:
        self.model = model
        self.distance = distance
        self.embedder = embedder
        self.gesture_weight = gesture_weight
        # Per learned action: the wizard's prompt button was pressed for it.
        self.prompted = (
            np.zeros(len(model.actions), dtype=bool)
            if prompted is None
            else np.asarray(prompted, dtype=bool)
        )
        # Per learned action: it opened its trial (the first of its trial's actions).
        first: dict[tuple[str, int], int] = {}
        for i, a in enumerate(model.actions):
            j = first.get(a.trial_key)
            if j is None or a.start_s < model.actions[j].start_s:
                first[a.trial_key] = i
        self.opens = np.zeros(len(model.actions), dtype=bool)
        self.opens[list(first.values())] = True
        # Per learned action: the reward the wizard's reward button named for it ("": none).
        self.rewards = np.array(
            [r or "" for r in rewards] if rewards is not None else [""] * len(model.actions),
            dtype=object,
        )
        self.frames: dict[str, BodyFrame] = model_body_frames(model)
        self._normalize = bool(self.frames)
        self._sets: dict[int, tuple[np.ndarray, ActionSet]] = {}
        self._scales: dict[int, tuple[float, float]] = {}

    def add_sessions(self, trials: Sequence[TrialRecording]) -> None:
        """Learn the body frame of sessions the model was not learned from."""
        new = [t for t in trials if t.session_id not in self.frames]
        if new and self._normalize:
            self.frames.update(session_body_frames(self.model, new))

    def joints_for_distance(self, joints: np.ndarray, session_id: str | None) -> np.ndarray:
        """Joints in the units the model's D_a was fitted in."""
        if not self._normalize or len(joints) == 0:
            return joints
        if session_id not in self.frames:
            raise PolicyInputError(
                f"no body frame for session {session_id!r}: call add_sessions() with its trials first"
            )
        rest, fore = self.frames[session_id]
        return (joints - rest) / fore

    def _skill_set(self, skill: int) -> tuple[np.ndarray, ActionSet]:
        if skill not in self._sets:
            m = self.model
            idx = np.flatnonzero((m.skill_of_action == skill) & (m.behavior_of_action != PRUNED))
            if len(idx) == 0:
                raise PolicyInputError(
                    f"skill {skill} is not in the model (it has no learned actions)"
                )
            acts = [m.actions[i] for i in idx]
            self._sets[skill] = (idx, _pack_actions(acts, self))
        return self._sets[skill]

    def _term_scales(self, skill: int, table: ActionSet) -> tuple[float, float]:
        """Median gesture and phrase terms among the skill's own learned actions (the units in
        which the phrase-first distance adds them)."""
        if skill not in self._scales:
            with _one_thread():
                gest, verbal, _, _ = self.distance.terms(table)
            off = ~np.eye(len(table), dtype=bool)
            both_j = table.has_joints[:, None] & table.has_joints[None, :] & off
            both_p = table.has_phrase[:, None] & table.has_phrase[None, :] & off
            self._scales[skill] = (_pos_median(gest[both_j]), _pos_median(verbal[both_p]))
        return self._scales[skill]

    def _distances(self, skill: int, query: ActionSet, table: ActionSet) -> np.ndarray:
        if self.gesture_weight is None:  # the paper: D_a, the metric the behaviors came from
            return self.distance.pairwise(query, table)[0]
        # Phrase first: the words tell an executed S^D from a prompt (both may carry the same
        # modelled gesture, and eq. 4's attention then lets the gesture decide); the gesture,
        # in units of its own median, still separates the same words with and without motion.
        g_med, v_med = self._term_scales(skill, table)
        gest, verbal, _, _ = self.distance.terms(query, table)
        return verbal[0] / v_med + self.gesture_weight * gest[0] / g_med

    def nearest(
        self,
        skill: int,
        joints: np.ndarray,
        phrase_embedding: np.ndarray | None,
        *,
        session_id: str | None = None,
        opens_trial: bool = False,
        prompted: bool = False,
        reward: str | None = None,
    ) -> tuple[int, float]:
        """(index into ``model.actions``, D_a) of the nearest learned action of ``skill``.

        ``joints`` ``(n, 12)`` in metres as recorded (lost frames may be NaN); ``session_id``
        names the session whose body frame applies (needed when the model uses one).
        ``opens_trial``: the action opened its trial, so it is the skill's S^D (DTT: a trial
        opens with it, and the console delivers it when the skill is chosen): only learned
        actions that opened their trials are candidates. Without it, a wizard who words the
        S^D like the demonstrations' prompts ("same as me" / "watch me like this") would
        have it read as a prompt from the trial's first step on. ``prompted``: the wizard's
        prompt button was pressed for it: only learned actions it was pressed for are
        candidates (when the skill has any), for the same reason ("watch and copy" is worded
        like the S^D "copy me"). ``reward``: the reward the wizard's reward button named for it:
        only learned actions that gave the same reward are candidates (when the skill has any;
        "here is your song" and "here is your video" are one word apart).
        """
        idx, table = self._skill_set(skill)
        j = np.asarray(joints, dtype=np.float64)
        if j.ndim != 2 or (len(j) and j.shape[1] != N_CHANNELS):
            raise PolicyInputError(
                f"executed action joints must have shape (frames, {N_CHANNELS}), got {j.shape}"
            )
        if np.isinf(j).any():
            raise PolicyInputError("executed action joints hold infinite values")
        j = _fill_gaps(j) if len(j) else np.zeros((0, N_CHANNELS))
        j = self.joints_for_distance(j, session_id)
        e = None if phrase_embedding is None else _as_embedding(phrase_embedding, "executed action")
        dim = table.embeddings.shape[1]
        if e is not None and dim != e.shape[0]:
            if table.has_phrase.any():
                raise PolicyInputError(
                    f"phrase embedding has {e.shape[0]} dimensions, the model's {dim}"
                )
            dim = e.shape[0]
            table = _with_width(table, dim)
        with _one_thread():
            d = self._distances(skill, _with_width(self.distance.prepare([j], [e]), dim), table)
        pressed = self.prompted[idx]
        for wanted in (
            self.opens[idx] if opens_trial else None,
            # Like with like: a pressed action is one of the pressed ones, an unpressed one of
            # the unpressed (when the skill has both: a wizard who never presses is unaffected).
            pressed == prompted if pressed.any() and not pressed.all() else None,
            self.rewards[idx] == reward if reward else None,
        ):
            # Each constraint applies only if it leaves a candidate the others left.
            if wanted is not None and (wanted & np.isfinite(d)).any():
                d = np.where(wanted, d, np.inf)
        k = int(np.argmin(d))
        return int(idx[k]), float(d[k])

    def behavior_of(
        self,
        skill: int,
        action: Action,
        phrase_embedding: np.ndarray | None,
        *,
        opens_trial: bool = False,
        prompted: bool = False,
        reward: str | None = None,
    ) -> int:
        """The behavior of the learned action nearest to an executed :class:`Action`
        (``opens_trial``, ``prompted``, ``reward``: see :meth:`nearest`)."""
        i, _ = self.nearest(
            skill,
            action.joints,
            phrase_embedding,
            session_id=action.session_id,
            opens_trial=opens_trial,
            prompted=prompted,
            reward=reward,
        )
        return int(self.model.behavior_of_action[i])


def behavior_of_executed_action(
    model: BehaviorModel,
    *,
    skill: int,
    joints: np.ndarray,
    phrase_embedding: np.ndarray | None,
    distance: ActionDistance,
    embedder: Any,
    matcher: ExecutedActionMatcher | None = None,
    session_id: str | None = None,
) -> int:
    """Map an executed or observed robot action (joints ``(n, 12)``, phrase embedding or None)
    to the behavior of its nearest learned action within ``skill``.

    Pass a ``matcher`` (:class:`ExecutedActionMatcher`) to reuse the packed actions across
    calls; otherwise they are packed for this call.
    """
    m = matcher or ExecutedActionMatcher(model, distance=distance, embedder=embedder)
    i, _ = m.nearest(skill, joints, phrase_embedding, session_id=session_id)
    return int(model.behavior_of_action[i])


def _pack_actions(acts: Sequence[Action], matcher: ExecutedActionMatcher) -> ActionSet:
    """Learned actions packed for D_a, in the model's joint units."""
    texts = sorted({a.phrase for a in acts if a.phrase})
    vecs = dict(zip(texts, matcher.embedder.embed(texts), strict=True)) if texts else {}
    joints = [matcher.joints_for_distance(a.joints, a.session_id) for a in acts]
    return matcher.distance.prepare(joints, [vecs.get(a.phrase) for a in acts])


# --------------------------------------------------------------------------- performing behaviors


def typical_actions(
    model: BehaviorModel, behavior: int, *, distance: ActionDistance, embedder: Any, n: int = 1
) -> list[int]:
    """The ``n`` most typical performable actions of a behavior, medoid first.

    Typical = lowest mean D_a to the behavior's other actions (highest average similarity).
    Hidden and pruned actions are never performed, so they are left out. Returns indices into
    ``model.actions``; empty if the behavior has no performable action.
    """
    if n < 1:
        raise PolicyInputError(f"n must be at least 1, got {n}")
    idx = np.flatnonzero((model.behavior_of_action == behavior) & ~model.hidden)
    if len(idx) == 0:
        return []
    if len(idx) == 1:
        return [int(idx[0])]
    acts = [model.actions[i] for i in idx]
    d = distance.pairwise(
        _pack_actions(acts, ExecutedActionMatcher(model, distance=distance, embedder=embedder))
    )
    mean = d.sum(axis=1) / (len(idx) - 1)
    order = np.argsort(mean, kind="stable")[:n]
    return [int(idx[o]) for o in order]


class ActionRotation:
    """Rotate among a behavior's typical actions so that praise doesn't repeat word for word.

    ``next(behavior)`` returns the medoid first, then the next most typical, and so on,
    cycling through the ``n`` most typical actions.
    """

    def __init__(
        self, model: BehaviorModel, *, distance: ActionDistance, embedder: Any, n: int = 3
    ) -> None:
        self.model = model
        self.distance = distance
        self.embedder = embedder
        self.n = n
        self._cycles: dict[int, Any] = {}

    def next(self, behavior: int) -> int | None:
        """Index into ``model.actions`` of the action to perform, None if none is performable."""
        if behavior not in self._cycles:
            pool = typical_actions(
                self.model, behavior, distance=self.distance, embedder=self.embedder, n=self.n
            )
            self._cycles[behavior] = itertools.cycle(pool) if pool else None
        cycle = self._cycles[behavior]
        return None if cycle is None else int(next(cycle))

    def reset(self) -> None:
        self._cycles.clear()


# --------------------------------------------------------------------------- the policy


@dataclass
class _SkillTable:
    entries: list[TableEntry]
    states: ActionSet
    spread: np.ndarray = field(default_factory=lambda: np.ones(0))
    response: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))


class _ResponseFeatures:
    """What the child's response was, relative to the skill's own behaviors (no labels needed).

    ``[spoke, match, match_b...]``: whether the child said anything, the best cosine
    similarity between one of the child's phrases and one of the phrases of the skill's
    behaviors other than the trial opener, and that similarity per such behavior (0 when
    silent; the per-behavior part tells "the song" from "the video" when each has a reward). The prompt says the answer ("say sad", "a pilot"),
    praise repeats it, a reward names what was asked for ("here is the song"): a right answer
    is near one of them, a wrong one is not, and silence is far from both. Meaning, not
    strings: a wizard who words the prompt differently still means the same answer.
    """

    def __init__(
        self,
        banks: dict[int, tuple[np.ndarray, np.ndarray]],
        gestures: dict[int, _GestureBank] | None = None,
    ) -> None:
        self.banks = banks
        self.gestures = gestures or {}

    def width(self, skill: int) -> int:
        if skill in self.gestures:
            return 2 + len(self.gestures[skill].behaviors)
        bank = self.banks.get(skill)
        return 2 + (len(np.unique(bank[1])) if bank is not None else 0)

    def __call__(self, skill: int, child: ChildState) -> np.ndarray:
        f = np.zeros(self.width(skill))
        gestures = self.gestures.get(skill)
        if gestures is not None:
            # Skills answered by moving: did the child speak (a refusal in words), how far the
            # hands went (nothing vs something), and how close the child's best-matching stretch
            # of motion comes to each behavior's modelled gesture (the prompt shows the answer:
            # a right gesture is near it, a wrong one is not).
            f[0] = float(bool(child.phrases))
            f[1:] = gestures.features(child)
            return f
        if child.phrases:
            f[0] = 1.0
            bank = self.banks.get(skill)
            q = np.stack([e for _, e in child.phrases])
            if bank is not None and len(bank[0]) and bank[0].shape[1] == q.shape[1]:
                sims = np.maximum((q @ bank[0].T).max(axis=0), 0.0)
                f[1] = float(sims.max())
                for k, b in enumerate(np.unique(bank[1])):
                    f[2 + k] = float(sims[bank[1] == b].max())
        return f

    def many(self, skill: int, children: Sequence[ChildState]) -> np.ndarray:
        if not children:
            return np.zeros((0, self.width(skill)))
        return np.stack([self(skill, c) for c in children])

    @staticmethod
    def distance(query: np.ndarray, table: np.ndarray) -> np.ndarray:
        """Euclidean distance between feature rows, ``(q, n)``."""
        if table.size == 0 or query.size == 0:
            return np.zeros((len(query), len(table)))
        d = query[:, None, :] - table[None, :, :]
        return np.sqrt((d * d).sum(axis=2))

    def summary(self, skill: int, f: np.ndarray) -> dict[str, float | int]:
        """The features as the console shows them next to a neighbor."""
        out: dict[str, float | int] = {"spoke": int(f[0] > 0.5)}
        gestures = self.gestures.get(skill)
        if gestures is not None:
            out["moved"] = round(float(f[1]), 3)
            if len(f) > 2:
                out["gesture_match"] = round(float(f[2:].max()), 3)
            for b, v in zip(gestures.behaviors, f[2:], strict=True):
                out[f"gesture_match_{b}"] = round(float(v), 3)
        elif f[0] > 0.5:
            out["answer_match"] = round(float(f[1]), 3)
        return out


_GESTURE_HZ = 5.0  # gesture comparisons at 5 Hz: the state metric's rate, cheap sDTW
_ACTIVE_FOREARMS = 0.5  # a hand this far from its rest (in forearms) is gesturing
_MAX_TEMPLATES = 12  # modelled gestures kept per behavior (bounds a suggestion's cost)


def _body_relative(joints: np.ndarray, rate_hz: float) -> np.ndarray:
    """Joints at 5 Hz relative to the posture the span starts in, in forearm units: a gesture
    of an adult wizard and a child, each measured in its own body, become comparable."""
    j = _fill_gaps(joints)
    if len(j) == 0:
        return np.zeros((0, N_CHANNELS))
    # A running median over ~0.45 s removes the tracker's short glitches (arms swapped or a
    # joint jumping for a few frames), which would otherwise read as a large, fast motion.
    width = 2 * max(1, round(0.225 * rate_hz)) + 1
    if len(j) >= width:
        j = median_filter(j, size=(width, 1), mode="nearest")
    rest = np.median(j[: max(1, round(0.5 * rate_hz))], axis=0)
    j = (j - rest) / _forearm_m(j)
    return np.ascontiguousarray(_resample(j, rate_hz, _GESTURE_HZ))


def _hand_travel(rel: np.ndarray) -> np.ndarray:
    """Per frame, the farther hand's distance from its rest (forearm units)."""
    if len(rel) == 0:
        return np.zeros(0)
    return np.maximum(np.linalg.norm(rel[:, 0:3], axis=1), np.linalg.norm(rel[:, 6:9], axis=1))


@numba.njit(cache=True)
def _subsequence_dtw(template: np.ndarray, series: np.ndarray) -> float:
    """Cost per template frame of the best alignment of the whole ``template`` to any stretch
    of ``series`` (free start and end in the series): where in the window the child made the
    gesture does not matter, nor what else the child did before or after."""
    m, n = template.shape[0], series.shape[0]
    prev = np.zeros(n + 1)
    cur = np.empty(n + 1)
    for i in range(m):
        cur[0] = np.inf
        for j in range(n):
            c = 0.0
            for k in range(template.shape[1]):
                d = template[i, k] - series[j, k]
                c += d * d
            c = math.sqrt(c)
            best = prev[j + 1]
            if prev[j] < best:
                best = prev[j]
            if cur[j] < best:
                best = cur[j]
            cur[j + 1] = c + best  # row 0 adds to prev = 0: the template may start anywhere
        prev, cur = cur, prev
    best = np.inf
    for j in range(1, n + 1):
        if prev[j] < best:
            best = prev[j]
    return best / m


class _GestureBank:
    """A skill's modelled gestures: per behavior other than the trial opener, the active part
    of its robot actions' motion (body-relative, forearm units). Mirrored child motion is
    compared too: a child facing the robot may answer with the other hand."""

    def __init__(self, templates: dict[int, list[np.ndarray]]) -> None:
        self.behaviors = sorted(templates)
        self.templates = [templates[b] for b in self.behaviors]
        # A template's cost against a child who stays at rest: the mean reach of its frames.
        self.rest_cost = [
            np.array([float(np.linalg.norm(t, axis=1).mean()) for t in ts]) for ts in self.templates
        ]

    def features(self, child: ChildState) -> np.ndarray:
        """``[moved, similarity per behavior]``: how far the hands went (in two forearms, capped
        at 1) and, per behavior, the share of its modelled gesture the child reproduced (1 -
        subsequence-DTW cost / the cost of staying at rest: 1 the same motion, 0 none)."""
        rel = _body_relative(child.joints, child.rate_hz)
        travel = _hand_travel(rel)
        moved = min(float(travel.max()) / 2.0, 1.0) if len(travel) else 0.0
        sims = np.zeros(len(self.behaviors))
        if len(rel) >= 2:
            views = (rel, np.ascontiguousarray(_mirror(rel)))
            for k, (temps, rest) in enumerate(zip(self.templates, self.rest_cost, strict=True)):
                best = max(
                    1.0 - min(_subsequence_dtw(t, v) for v in views) / max(r, _EPS)
                    for t, r in zip(temps, rest, strict=True)
                )
                sims[k] = max(best, 0.0)
        return np.concatenate([[moved], sims])


def _behavior_gesture_banks(
    model: BehaviorModel, skills: Sequence[int], motion_skills: set[int]
) -> dict[int, _GestureBank]:
    """Per skill answered by moving, the modelled gestures of its non-opener behaviors."""
    out: dict[int, _GestureBank] = {}
    for s in skills:
        if s not in motion_skills:
            continue
        opener = _opener(model, s)
        templates: dict[int, list[tuple[float, np.ndarray]]] = {}
        for i in np.flatnonzero(model.skill_of_action == s):
            b = int(model.behavior_of_action[i])
            if b in (PRUNED, opener):
                continue
            a = model.actions[i]
            rel = _body_relative(a.joints, a.rate_hz)
            active = np.flatnonzero(_hand_travel(rel) > _ACTIVE_FOREARMS)
            if len(active) < 2:
                continue  # said without a gesture: nothing to imitate
            part = np.ascontiguousarray(rel[active[0] : active[-1] + 1])
            templates.setdefault(b, []).append((float(len(active)), part))
        kept = {
            b: [t for _, t in sorted(ts, key=lambda x: -x[0])[:_MAX_TEMPLATES]]
            for b, ts in templates.items()
        }
        out[s] = _GestureBank(kept)
    return out


def _opener(model: BehaviorModel, skill: int) -> int | None:
    """The behavior most of the skill's trials start with (the S^D)."""
    firsts = [
        int(model.behavior_of_action[ix[0]])
        for key, sk in model.trial_skill.items()
        if sk == skill and (ix := model.actions_of_trial(key))
    ]
    return max(set(firsts), key=firsts.count) if firsts else None


def _behavior_phrase_banks(
    model: BehaviorModel, skills: Sequence[int], embedder: Any
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per skill, the distinct phrases of its behaviors other than the trial opener (the
    behavior most of its trials start with), as unit vectors ``(n, dim)`` with each phrase's
    behavior ``(n,)``."""
    texts_of: dict[int, list[tuple[str, int]]] = {}
    for s in skills:
        firsts = [
            int(model.behavior_of_action[ix[0]])
            for key, sk in model.trial_skill.items()
            if sk == s and (ix := model.actions_of_trial(key))
        ]
        opener = max(set(firsts), key=firsts.count) if firsts else None
        idx = np.flatnonzero(
            (model.skill_of_action == s)
            & (model.behavior_of_action != PRUNED)
            & (model.behavior_of_action != (PRUNED if opener is None else opener))
        )
        texts = sorted(
            {
                (model.actions[i].phrase, int(model.behavior_of_action[i]))
                for i in idx
                if model.actions[i].phrase
            }
        )
        if texts:
            texts_of[s] = texts
    every = sorted({t for ts in texts_of.values() for t, _ in ts})
    if not every:
        return {}
    vecs = np.asarray(embedder.embed(every), dtype=np.float64)
    vecs = vecs / np.maximum(np.linalg.norm(vecs, axis=1, keepdims=True), 1e-9)
    row = {t: i for i, t in enumerate(every)}
    return {
        s: (vecs[[row[t] for t, _ in ts]], np.array([b for _, b in ts]))
        for s, ts in texts_of.items()
    }


# --------------------------------------------------------------------------- the response role

ROLES = ("consequence", "opener", "prompt", "End")
"""Protocol roles of a skill's behaviors (DTT): the S^D the trial opens with (given again as an
error correction), a prompt, a consequence (praise, a reward: the trial then ends), ``End``."""
_ROLE_INDEX = {r: i for i, r in enumerate(ROLES)}
_ROLE_K = 7  # pooled neighbors that vote on the role
_ROLE_WEIGHT = 3.0  # D_a units: as much as the largest history penalty, so the role decides
_CONTEXT_WEIGHT = 2.0  # a pooled example after another role (or count) is this much farther
_QUIET_S = 3.0
"""Seconds without movement after which a child has not answered (the short end of DTT's
3-5 s response window): a wizard praises a right gesture while it is made, corrects a wrong
one right after it, and prompts only once the window has passed in stillness."""
_ROLE_FEATURES = {
    "motion": ("spoke", "moved", "rewarded_gesture_in_child", "child_gesture_in_rewarded",
               "modelled_gesture_in_child", "still_for"),
    "verbal": ("spoke", "rewarded_answer_match", "wrong_answer_match", "behavior_phrase_match"),
}  # fmt: skip


def behavior_roles(entries: Sequence[TableEntry], opener: int | None) -> dict[int, str]:
    """Each behavior's role from the demonstrated trial structure (no labels): the opener is the
    behavior trials start with; a behavior mostly followed by ``End`` is a consequence; any other
    (followed by more robot behavior) is a prompt."""
    followers: dict[int, list[int]] = {}
    for e in entries:
        followers.setdefault(e.history[-1], []).append(e.behavior)
    roles: dict[int, str] = {END: "End"}
    for b, nxt in followers.items():
        if b == opener:
            roles[b] = "opener"
        else:
            roles[b] = "consequence" if np.mean([n == END for n in nxt]) >= 0.5 else "prompt"
    return roles


@dataclass
class _RoleExample:
    """A pooled demonstration of the response decision: features relative to its own skill."""

    entry: TableEntry
    features: np.ndarray
    context: np.ndarray
    role: str
    group: Any


class _RoleModel:
    """The response decision pooled across skills: after the S^D or a prompt, did the child answer
    as the skill asks (consequence), answer wrongly (the S^D again: error correction), not answer
    (a prompt), or is it time to give up (``End``)?

    Each skill's table holds a handful of such decisions; all skills' together hold enough to tell
    a right answer from a wrong one and from none. The child's response is measured relative to
    what its own skill asks, so the measure means the same in every skill:

    * answered by moving: did the child speak, how far the hands went, how near the child's
      motion comes to the correct answers demonstrated in the skill (children whose response the
      wizard rewarded) and to the robot's own modelled gestures (subsequence DTW, body-relative),
      and how long the hands have been still (a wrong gesture is corrected right after it, a
      missing answer only once the response window has passed);
    * answered in words: did the child speak, how near in meaning to the skill's rewarded answers,
      to its wrong answers (answered by the S^D again), and to the skill's prompt and consequence
      phrases (the prompt says the answer, praise repeats it).

    The context is the history's protocol role (the last behavior's role, how often it was
    repeated, how many prompts were given: the DQN paper's p_t; whether as many prompts were
    given as the demonstrated trials that were given up had: the wizard's own give-up point).
    After a consequence the same
    pooled vote says what the demonstrations did next (the trial ended), so one skill's sparse
    table cannot make a nearer state of another history win there. A pooled weighted KNN maps
    (features, context) to role probabilities; demonstrations are scored with their own
    participant left out, as a new participant would be.
    """

    def __init__(
        self,
        policy: KNNPolicy,
        tables: dict[int, _SkillTable],
        model: BehaviorModel,
        kinds: dict[int, str],
        phrase_banks: dict[int, tuple[np.ndarray, np.ndarray]],
    ) -> None:
        self.kinds = kinds
        self.phrase_banks = phrase_banks
        self.roles: dict[int, dict[int, str]] = {}
        self._correct: dict[int, list[tuple[Any, np.ndarray, np.ndarray | None]]] = {}
        self._wrong_phrases: dict[int, list[tuple[Any, np.ndarray]]] = {}
        self._correct_phrases: dict[int, list[tuple[Any, np.ndarray]]] = {}
        self._modelled: dict[int, list[np.ndarray]] = {}
        group = policy._role_group
        for s, table in tables.items():
            self.roles[s] = behavior_roles(table.entries, _opener(model, s))
            cor, cor_p, wrong_p = [], [], []
            for e in table.entries:
                if self.context_role(s, e.history) not in ("opener", "prompt"):
                    continue  # the child's answers are those to the S^D and prompts
                role = self.roles[s].get(e.behavior, "prompt")
                g = group(e)
                if role == "consequence":
                    if kinds[s] == "motion":
                        rel = _body_relative(e.child.joints, e.child.rate_hz)
                        cor.append((g, rel, _active_part(rel)))
                    cor_p += [(g, v) for _, v in e.child.phrases]
                elif role == "opener":
                    wrong_p += [(g, v) for _, v in e.child.phrases]
            self._correct[s] = cor
            self._correct_phrases[s] = cor_p
            self._wrong_phrases[s] = wrong_p
            if kinds[s] == "motion":
                self._modelled[s] = _modelled_gestures(model, s, self.roles[s])
        # The wizard's give-up point: the prompts a trial had when it ended without a
        # consequence (most often), pooled over skills; None if no trial was given up.
        given_up = [
            sum(self.roles[s].get(b) == "prompt" for b in e.history)
            for s, table in tables.items()
            for e in table.entries
            if e.behavior == END and self.roles[s].get(e.history[-1]) != "consequence"
        ]
        self.give_up_prompts = max(set(given_up), key=given_up.count) if given_up else None
        self.examples: dict[str, list[_RoleExample]] = {"motion": [], "verbal": []}
        self._features_of: dict[str, np.ndarray] = {}
        for s, table in tables.items():
            for e in table.entries:
                if e.source == "demonstration" and self.context_role(s, e.history) is not None:
                    g = group(e)
                    self.examples[kinds[s]].append(
                        _RoleExample(
                            e,
                            self.features(s, e.child, exclude=g),
                            self.context(s, e.history),
                            self.roles[s].get(e.behavior, "prompt"),
                            g,
                        )
                    )
        self._packed = {
            k: (
                np.stack([x.features for x in ex]) if ex else np.zeros((0, 1)),
                np.stack([x.context for x in ex]) if ex else np.zeros((0, 5)),
                np.array([_ROLE_INDEX[x.role] for x in ex], dtype=np.int64),
                [x.group for x in ex],
            )
            for k, ex in self.examples.items()
        }
        self._features_of = {
            x.entry.entry_id: x.features for ex in self.examples.values() for x in ex
        }

    # -- what the history says

    def context_role(self, skill: int, history: tuple[int, ...]) -> str | None:
        """The last behavior's role when the protocol decides what follows: after the S^D or a
        prompt the child's response does; after a consequence, the trial (almost always) ends."""
        role = self.roles.get(skill, {}).get(history[-1])
        return role if role in ("opener", "prompt", "consequence") else None

    def context(self, skill: int, history: tuple[int, ...]) -> np.ndarray:
        roles = self.roles[skill]
        last = history[-1]
        n_prompts = sum(roles.get(b) == "prompt" for b in history)
        return np.array(
            [
                float(roles.get(last) == "prompt"),
                float(roles.get(last) == "consequence"),
                float(min(history.count(last), 3)) / 3.0,
                float(min(n_prompts, 4)) / 4.0,
                float(self.give_up_prompts is not None and n_prompts >= self.give_up_prompts),
            ]
        )

    # -- what the child did, relative to the skill

    def features(self, skill: int, child: ChildState, *, exclude: Any = None) -> np.ndarray:
        spoke = float(bool(child.phrases))
        if self.kinds[skill] == "motion":
            rel = _body_relative(child.joints, child.rate_hz)
            travel = _hand_travel(rel)
            moved = min(float(travel.max()) / 2.0, 1.0) if len(travel) else 0.0
            act = _active_part(rel)
            cor = [(r, a) for g, r, a in self._correct.get(skill, []) if g != exclude]
            # Both ways: the child's motion holds a rewarded answer, and a rewarded answer's
            # window holds the child's active motion (a longer motion than the answer misses).
            to_cor = max((_gesture_similarity(a, rel) for _, a in cor), default=0.0)
            from_cor = (
                max((_gesture_similarity(act, r) for r, _ in cor), default=0.0)
                if act is not None
                else 0.0
            )
            to_model = max(
                (_gesture_similarity(t, rel) for t in self._modelled.get(skill, [])), default=0.0
            )
            return np.array([spoke, moved, to_cor, from_cor, to_model, _still_share(rel)])
        f = np.zeros(4)
        f[0] = spoke
        if child.phrases:
            q = np.stack([v for _, v in child.phrases])

            def best(bank: list[tuple[Any, np.ndarray]]) -> float:
                vs = [v for g, v in bank if g != exclude]
                if not vs or vs[0].shape[0] != q.shape[1]:
                    return 0.0
                return float(max(0.0, (q @ np.stack(vs).T).max()))

            f[1] = best(self._correct_phrases.get(skill, []))
            f[2] = best(self._wrong_phrases.get(skill, []))
            bank = self.phrase_banks.get(skill)
            if bank is not None and len(bank[0]) and bank[0].shape[1] == q.shape[1]:
                f[3] = float(max(0.0, (q @ bank[0].T).max()))
        return f

    def features_of(self, skill: int, entry: TableEntry, *, exclude: Any = None) -> np.ndarray:
        """An entry's features (its participant left out, as computed at fit time)."""
        f = self._features_of.get(entry.entry_id)
        return f if f is not None else self.features(skill, entry.child, exclude=exclude)

    # -- the pooled decision

    def probabilities(
        self,
        skill: int,
        features: np.ndarray,
        context: np.ndarray,
        *,
        exclude: Any = None,
    ) -> tuple[np.ndarray, list[tuple[int, float]]]:
        """Role probabilities (``ROLES`` order) and the pooled examples that voted (index into
        ``examples[kind]``, distance)."""
        feats, ctx, labels, groups = self._packed[self.kinds[skill]]
        p = np.full(len(ROLES), 1.0 / len(ROLES))
        if len(labels) == 0:
            return p, []
        d = np.sqrt(((feats - features) ** 2).sum(axis=1))
        d = d + _CONTEXT_WEIGHT * np.abs(ctx - context).sum(axis=1)
        if exclude is not None:
            d = np.where(np.array([g == exclude for g in groups]), np.inf, d)
        order = [int(o) for o in np.argsort(d, kind="stable")[:_ROLE_K] if np.isfinite(d[o])]
        if not order:
            return p, []
        w = np.zeros(len(ROLES))
        for o in order:
            w[labels[o]] += 1.0 / (float(d[o]) + 0.05)
        return w / w.sum(), [(o, float(d[o])) for o in order]

    def summary(self, skill: int, f: np.ndarray) -> dict[str, float | int]:
        """The features by name, as the console shows them (stillness in seconds)."""
        names = _ROLE_FEATURES[self.kinds[skill]]
        out = {n: round(float(v), 3) for n, v in zip(names, f, strict=True)}
        if "still_for" in out:
            out["still_for_s"] = round(out.pop("still_for") * _QUIET_S, 2)
        return out

    def role_part(self, skill: int, probs: np.ndarray, entries: Sequence[TableEntry]) -> np.ndarray:
        """Per table entry, 1 - the probability of its behavior's role (0: the role fits)."""
        roles = self.roles[skill]
        return np.array(
            [1.0 - probs[_ROLE_INDEX[roles.get(e.behavior, "prompt")]] for e in entries]
        )


def _still_share(rel: np.ndarray) -> float:
    """How long the hands have been still at the window's end (since the last frame a hand was
    away from rest, or the whole window), as a share of :data:`_QUIET_S` (capped at 1)."""
    active = np.flatnonzero(_hand_travel(rel) > _ACTIVE_FOREARMS)
    still = len(rel) - 1 - int(active[-1]) if len(active) else len(rel)
    return min(still / _GESTURE_HZ / _QUIET_S, 1.0)


def _active_part(rel: np.ndarray) -> np.ndarray | None:
    """The stretch of a body-relative window where a hand is away from rest (None: at rest)."""
    active = np.flatnonzero(_hand_travel(rel) > _ACTIVE_FOREARMS)
    if len(active) < 2:
        return None
    return np.ascontiguousarray(rel[active[0] : active[-1] + 1])


def _gesture_similarity(template: np.ndarray | None, rel: np.ndarray) -> float:
    """Share of ``template`` the motion ``rel`` reproduces somewhere (either hand): 1 - its
    subsequence-DTW cost over the cost of staying at rest, floored at 0."""
    if template is None or len(rel) < 2:
        return 0.0
    rest = float(np.linalg.norm(template, axis=1).mean())
    cost = min(_subsequence_dtw(template, v) for v in (rel, np.ascontiguousarray(_mirror(rel))))
    return max(0.0, 1.0 - cost / max(rest, _EPS))


def _modelled_gestures(model: BehaviorModel, skill: int, roles: dict[int, str]) -> list[np.ndarray]:
    """The robot's gestures in the skill's S^D and prompts (what the child is asked to do)."""
    found: list[tuple[int, np.ndarray]] = []
    for i in np.flatnonzero(model.skill_of_action == skill):
        if roles.get(int(model.behavior_of_action[i])) not in ("opener", "prompt"):
            continue
        a = model.actions[i]
        part = _active_part(_body_relative(a.joints, a.rate_hz))
        if part is not None:
            found.append((len(part), part))
    found.sort(key=lambda x: -x[0])
    return [p for _, p in found[:_MAX_TEMPLATES]]


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


class KNNPolicy:
    """The state-behavior tables of every skill, and the KNN look-up over them.

    Fitted attributes
    -----------------
    params_:
        The resolved :class:`PolicyParams`.
    threshold_:
        The certainty threshold in D_a units (given, or calibrated).
    calibration_:
        How the threshold was found and how well it separated right from wrong calibration
        decisions (see :meth:`fit`).
    skills_:
        Skill ids with a table.
    behaviors_of_skill_:
        The model's behaviors of each skill (the alternatives a suggestion ranks), plus ``END``.
    n_entries_:
        Demonstration entries per skill.
    """

    def __init__(self) -> None:
        self._online: dict[str, TableEntry] = {}

    # ------------------------------------------------------------------ fitting

    def fit(
        self,
        model: BehaviorModel,
        trials: Sequence[TrialRecording],
        *,
        distance: ActionDistance,
        embedder: Any,
        params: PolicyParams | None = None,
        extra_entries: Iterable[TableEntry] = (),
    ) -> KNNPolicy:
        """Build each skill's state-behavior table (with ``End``) and calibrate the threshold.

        ``model`` supplies the actions (their spans) and their behaviors, ``trials`` the
        recordings the actions came from (for the child's states), ``distance`` the fitted D_a,
        ``embedder`` the phrase embedder (anything with ``embed(texts) -> (n, dim)`` unit
        vectors). ``extra_entries`` folds earlier online entries into the tables (they keep
        their provenance).

        Calibration (``params.threshold is None``): every demonstration entry is asked of the
        policy with the entries of its own participant left out (its own session when the
        skill holds one participant, its own trial when it holds one session). Each answer
        decided by a full-history neighbor gives a pair (its distance, right or wrong); an
        answer decided on a softened history is never certain. The threshold is
        the distance that best separates right from wrong answers (Youden's J: share of right
        answers below it minus share of wrong answers below it), among thresholds that keep
        at least ``min_certain_fraction`` of the answers certain. With no wrong answer it is
        the 90th percentile of the distances; with no answer at all it is 0 (nothing is
        certain without evidence). The same leave-one-participant-out answers choose each
        skill's modality weights and history penalty first (``modality_weights="per_skill"``,
        ``history_penalty="auto"``): the combination with the most right answers.
        """
        self.params_ = params if params is not None else PolicyParams()
        self._distance = distance
        self._model = model
        self._embedder = embedder
        self._matcher: ExecutedActionMatcher | None = None
        by_key = {t.key: t for t in trials}
        # Which learned actions the wizard's prompt button was pressed for, and which reward
        # the reward button named (the executed-action matcher matches like with like).
        self._prompted = np.zeros(len(model.actions), dtype=bool)
        self._rewards: list[str | None] = [None] * len(model.actions)
        for key, trial in by_key.items():
            idx = model.actions_of_trial(key)
            acts = [model.actions[i] for i in idx]
            self._prompted[idx] = prompted_actions(trial, acts)
            for i, r in zip(idx, rewards_of_actions(trial, acts), strict=True):
                self._rewards[i] = r
        entries: list[TableEntry] = []
        pending: list[tuple[TrialRecording, int, tuple[int, ...], int, float, float]] = []
        for key, skill in sorted(model.trial_skill.items()):
            if skill == PRUNED:
                continue
            idx = [i for i in model.actions_of_trial(key) if model.behavior_of_action[i] != PRUNED]
            if not idx:
                continue
            if key not in by_key:
                raise ValueError(
                    f"the model has actions of trial {key} but no recording of it was given"
                )
            trial = by_key[key]
            acts = [model.actions[i] for i in idx]
            behaviors = [int(model.behavior_of_action[i]) for i in idx]
            for t in range(1, len(acts) + 1):
                nxt = acts[t].start_s if t < len(acts) else trial.end_s
                start, end = state_window_s(
                    previous_start_s=acts[t - 1].start_s,
                    previous_end_s=acts[t - 1].end_s,
                    next_start_s=nxt,
                    response_window_s=self.params_.response_window_s,
                )
                behavior = behaviors[t] if t < len(acts) else END
                pending.append((trial, int(skill), tuple(behaviors[:t]), behavior, start, end))
        texts = sorted({x for p in pending for x in _window_texts(p[0], p[4], p[5])})
        vectors = embedder.embed(texts) if texts else np.zeros((0, 1))
        emb = {t: np.asarray(v, dtype=np.float64) for t, v in zip(texts, vectors, strict=True)}
        for n, (trial, skill, history, behavior, start, end) in enumerate(pending):
            entries.append(
                TableEntry(
                    entry_id=f"d{n}",
                    skill=skill,
                    history=history,
                    behavior=behavior,
                    child=child_state_from_trial(trial, start_s=start, end_s=end, embeddings=emb),
                    source="demonstration",
                    session_id=trial.session_id,
                    trial_index=trial.trial_index,
                    start_s=start,
                    end_s=end,
                )
            )
        self._participant = {t.key: t.participant for t in trials}
        self._demo_entries = entries
        self._online = {}
        folded = list(extra_entries)
        dim = next((e.shape[0] for e in emb.values()), None) or getattr(embedder, "dim", None)
        self._metric = _StateMetric(distance, self.params_, [e.child for e in entries], dim=dim)

        skills = model.skills()
        self.skills_ = skills
        self.behaviors_of_skill_ = {s: [*model.behaviors_of_skill(s), END] for s in skills}
        # Answered in words or by moving: whether children spoke in at least 30% of the
        # skill's states (the annotations' response kind is never read).
        self.response_kind_ = {
            s: "verbal"
            if np.mean([bool(e.child.phrases) for e in entries if e.skill == s] or [0.0]) >= 0.3
            else "motion"
            for s in skills
        }
        motion = {s for s, k in self.response_kind_.items() if k == "motion"}
        use_gestures = self.params_.response_features and self.params_.gesture_features
        banks = (
            _behavior_phrase_banks(model, skills, embedder)
            if self.params_.response_features or self.params_.role_model
            else {}
        )
        self._response = _ResponseFeatures(
            banks if self.params_.response_features else {},
            _behavior_gesture_banks(model, skills, motion) if use_gestures else {},
        )
        self._tables: dict[int, _SkillTable] = {}
        for s in skills:
            rows = [e for e in entries if e.skill == s]
            self._tables[s] = _SkillTable(
                rows,
                self._metric.prepare([e.child for e in rows]),
                response=self._response.many(s, [e.child for e in rows]),
            )
        self.n_entries_ = {s: len(self._tables[s].entries) for s in skills}
        self._all_behaviors = {
            b for bs in self.behaviors_of_skill_.values() for b in bs if b != END
        }
        for e in folded:
            self._insert(e)
        # The response decision pooled across skills, left out per participant over all skills.
        self._role_grouping = self._calibration_groups(entries)[0]
        self._role_model = (
            _RoleModel(self, self._tables, model, self.response_kind_, banks)
            if self.params_.role_model
            else None
        )
        self._fit_weights()
        if self.params_.threshold is not None:
            self.threshold_ = float(self.params_.threshold)
            self.calibration_ = {"method": "given", "threshold": self.threshold_}
        else:
            self.threshold_, self.calibration_ = self._calibrate()
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "threshold_"):
            raise RuntimeError("KNNPolicy is not fitted: call fit() first")

    # ------------------------------------------------------------------ calibration

    def _table_parts(self, table: _SkillTable) -> tuple[np.ndarray, np.ndarray]:
        children = [e.child for e in table.entries]
        mirrored = (
            self._metric.prepare(children, mirrored=True) if self.params_.mirror_invariant else None
        )
        return self._metric.parts((table.states, mirrored), table.states)

    def _loo_decisions(
        self,
        table: _SkillTable,
        dmat: np.ndarray,
        groups: list[Any],
        *,
        penalty: float | None = None,
    ) -> tuple[list[float], list[bool]]:
        """Each demonstration entry answered from the entries of other groups.

        Hard history (``penalty`` None): from the entries with the same full history. Soft
        history: from all entries, each distance plus ``penalty`` times its history level;
        an answer decided on a history softer than ``certain_history`` allows is returned
        with an infinite distance (it is never certain, so it does not move the threshold).
        """
        levels = self._level_matrix(table)
        other = np.array([[gi != gj for gj in groups] for gi in groups], dtype=bool)
        dists, right = [], []
        for i, e in enumerate(table.entries):
            if e.source != "demonstration":
                continue
            if penalty is None:
                cand = np.flatnonzero(other[i] & (levels[i] == 0))
                if len(cand) == 0:
                    continue
                behavior, dist, _ = self._vote(table, cand, dmat[i, cand])
            else:
                cand = np.flatnonzero(other[i])
                if len(cand) == 0:
                    continue
                behavior, dist, level = self._soft_vote(
                    table, cand, dmat[i, cand], levels[i, cand], penalty
                )
                if level > self._certain_level():
                    right.append(behavior == e.behavior)
                    dists.append(np.inf)
                    continue
            dists.append(dist)
            right.append(behavior == e.behavior)
        return dists, right

    def _level_matrix(self, table: _SkillTable) -> np.ndarray:
        hist = [e.history for e in table.entries]
        return np.array([[_history_level(hq, he) for he in hist] for hq in hist], dtype=np.int64)

    def _soft_vote(
        self,
        table: _SkillTable,
        idx: np.ndarray,
        dist: np.ndarray,
        level: np.ndarray,
        penalty: float,
    ) -> tuple[int, float, int]:
        """K nearest by state distance plus ``penalty`` per history level; returns the behavior,
        the state distance and the history level of its nearest supporting neighbor."""
        total = dist + penalty * level
        behavior, _, order = self._vote(table, idx, total)
        best = next(o for o in order if table.entries[idx[o]].behavior == behavior)
        return behavior, float(dist[best]), int(level[best])

    def _fit_weights(self) -> None:
        """Per skill, the modality weights (c, d) with the best leave-one-group-out accuracy.

        The paper tuned c and d on a small subset of the training data; here they are chosen
        per skill from a short grid of ratios d/c (``c + d = 2``, so distances stay in the
        same units for one pooled threshold). Ties keep the ratio nearest 1.

        With ``response_features``, the response features join D_a with a fixed weight per
        kind of skill (answered in words in at least 30% of its table's states, or not; see
        ``_RESPONSE_WEIGHT``), and (c, d) and the penalty are chosen with them in. Choosing
        that weight by leave-one-participant-out too was tried: on two training participants
        per fold it preferred no features where held-out participants, another seed and an
        unseen wording all gained from them.
        """
        self._parts: dict[int, tuple[np.ndarray, np.ndarray, list[Any], str, np.ndarray]] = {}
        self.modality_weights_: dict[int, tuple[float, float]] = {}
        self.history_penalty_: dict[int, float | None] = {}
        self.response_weight_: dict[int, float] = {}
        base = (float(self.params_.gesture_weight), float(self.params_.verbal_weight))
        for s, table in self._tables.items():
            if not table.entries:
                self.modality_weights_[s] = base
                self.history_penalty_[s] = self._fixed_penalty()
                self.response_weight_[s] = 0.0
                continue
            gpart, vpart = self._table_parts(table)
            rpart = _ResponseFeatures.distance(table.response, table.response)
            opart = self._role_matrix(s, table)
            how, groups = self._calibration_groups(table.entries)
            self._parts[s] = (gpart, vpart, groups, how, rpart, opart)
            kind = self.response_kind_[s]
            rw = _RESPONSE_WEIGHT[kind] if self.params_.response_features else 0.0
            if kind == "motion" and not self.params_.gesture_features:
                rw = 0.0
            self.response_weight_[s] = rw
            best, best_w, best_p = -1.0, base, self._fixed_penalty()
            ratios = sorted(_WEIGHT_RATIOS, key=lambda r: abs(math.log(r)))
            if self.params_.modality_weights != "per_skill":
                ratios = [base[1] / base[0]]
            for ratio in ratios:
                w = (2.0 / (1.0 + ratio), 2.0 * ratio / (1.0 + ratio))
                if self.params_.modality_weights != "per_skill":
                    w = base
                dmat = w[0] * gpart + w[1] * vpart + rw * rpart + _ROLE_WEIGHT * opart
                for pen in self._penalty_grid():
                    _, right = self._loo_decisions(table, dmat, groups, penalty=pen)
                    acc = float(np.mean(right)) if right else 0.0
                    if acc > best + 1e-9:
                        best, best_w, best_p = acc, w, pen
            self.history_penalty_[s] = best_p
            self.modality_weights_[s] = best_w
        for s, table in self._tables.items():
            if s in self._parts:
                gpart, vpart, groups, _, rpart, opart = self._parts[s]
                self._scaled(table, self._combine(s, gpart, vpart, rpart, opart), groups)

    def _combine(
        self, s: int, gpart: np.ndarray, vpart: np.ndarray, rpart: np.ndarray, opart: np.ndarray
    ) -> np.ndarray:
        wg, wv = self.modality_weights_[s]
        rw = self.response_weight_.get(s, 0.0)
        return wg * gpart + wv * vpart + rw * rpart + _ROLE_WEIGHT * opart

    def _certain_level(self) -> int:
        """The softest history level (see ``_history_level``) a certain suggestion may rest on."""
        return _CERTAIN_LEVEL[self.params_.certain_history]

    def _role_group(self, e: TableEntry) -> Any:
        """The group an entry is left out with in the pooled role model (its participant)."""
        key = (e.session_id, e.trial_index)
        if self._role_grouping == "participant":
            return self._participant.get(key, e.session_id)
        return e.session_id if self._role_grouping == "session" else key

    def _role_matrix(self, s: int, table: _SkillTable) -> np.ndarray:
        """Role parts of the leave-one-participant-out decisions: row i is entry i's query."""
        n = len(table.entries)
        out = np.zeros((n, n))
        rm = self._role_model
        if rm is None:
            return out
        for i, e in enumerate(table.entries):
            if rm.context_role(s, e.history) is None:
                continue
            g = self._role_group(e)
            f = rm.features_of(s, e, exclude=g)
            p, _ = rm.probabilities(s, f, rm.context(s, e.history), exclude=g)
            out[i] = rm.role_part(s, p, table.entries)
        return out

    def _fixed_penalty(self) -> float | None:
        p = self.params_.history_penalty
        return None if p is None or p == "auto" else float(p)

    def _penalty_grid(self) -> list[float | None]:
        return (
            list(_PENALTIES) if self.params_.history_penalty == "auto" else [self._fixed_penalty()]
        )

    def _scaled(self, table: _SkillTable, dmat: np.ndarray, groups: list[Any]) -> np.ndarray:
        """Distances in units of each entry's spread (local scaling), when the preset asks.

        An entry's spread is the distance to the nearest entry of another group with the same
        behavior: a behavior demonstrated in tightly alike states (the right answer) then has
        to be matched tightly, while one that follows varied states (wrong answers) matches
        loosely. Entries without such a twin take the median spread.
        """
        n = len(table.entries)
        if not self.params_.local_scaling or n < 2:
            table.spread = np.ones(n)
            return dmat
        spread = np.full(n, np.nan)
        behaviors = np.array([e.behavior for e in table.entries])
        g = np.array([hash(x) for x in groups])
        for i in range(n):
            twin = (behaviors == behaviors[i]) & (g != g[i])
            if twin.any():
                spread[i] = dmat[i, twin].min()
        ok = np.isfinite(spread) & (spread > 0)
        floor = float(np.quantile(spread[ok], 0.1)) if ok.any() else 1.0
        fill = float(np.median(spread[ok])) if ok.any() else 1.0
        spread = np.where(np.isfinite(spread), np.maximum(spread, floor), fill)
        table.spread = spread
        return dmat / spread[None, :]

    def _calibrate(self) -> tuple[float, dict[str, Any]]:
        dists, right = [], []
        groups_used: set[str] = set()
        for s, table in self._tables.items():
            if s not in self._parts or sum(e.source == "demonstration" for e in table.entries) < 2:
                continue
            gpart, vpart, groups, how, rpart, opart = self._parts[s]
            groups_used.add(how)
            dmat = self._combine(s, gpart, vpart, rpart, opart) / table.spread[None, :]
            d_s, r_s = self._loo_decisions(table, dmat, groups, penalty=self.history_penalty_[s])
            dists += d_s
            right += r_s
        d = np.asarray(dists)
        r = np.asarray(right, dtype=bool)
        info: dict[str, Any] = {
            "method": "leave-one-" + "/".join(sorted(groups_used)) + "-out"
            if groups_used
            else "none",
            "n": len(d),
            "n_right": int(r.sum()),
        }
        if len(d) == 0:
            info |= {"threshold": 0.0, "rule": "no calibration decisions: nothing is certain"}
            return 0.0, info
        finite = d[np.isfinite(d)]
        if len(finite) == 0:
            info |= {
                "threshold": 0.0,
                "rule": "no full-history calibration decisions: nothing is certain",
            }
            return 0.0, info
        if r.all() or not r.any():
            thr = float(np.quantile(finite, 0.9))
            info["rule"] = (
                "all calibration decisions "
                + ("right" if r.all() else "wrong")
                + ": 90th percentile"
            )
        else:
            cands = np.unique(finite)
            best, thr = -np.inf, float(cands[-1])
            min_frac = self.params_.min_certain_fraction
            for c in cands:
                below = d <= c
                if below.mean() + 1e-12 < min_frac:
                    continue
                j = below[r].mean() - below[~r].mean()
                if j > best + 1e-12:
                    best, thr = j, float(c)
            info["rule"] = "Youden's J over calibration decisions"
            info["youden_j"] = round(float(best), 4)
        below = d <= thr
        info |= {
            "threshold": thr,
            "certain_fraction": round(float(below.mean()), 4),
            "accuracy_certain": round(float(r[below].mean()), 4) if below.any() else None,
            "accuracy_uncertain": round(float(r[~below].mean()), 4) if (~below).any() else None,
        }
        return thr, info

    def _calibration_groups(self, entries: Sequence[TableEntry]) -> tuple[str, list[Any]]:
        """Leave out the entry's participant; its session or trial if the table has only one."""
        parts = [
            self._participant.get((e.session_id, e.trial_index), e.session_id) for e in entries
        ]
        if len(set(parts)) >= 2:
            return "participant", parts
        sessions = [e.session_id for e in entries]
        if len(set(sessions)) >= 2:
            return "session", sessions
        return "trial", [(e.session_id, e.trial_index) for e in entries]

    # ------------------------------------------------------------------ voting

    def _vote(
        self, table: _SkillTable, idx: np.ndarray, dist: np.ndarray
    ) -> tuple[int, float, np.ndarray]:
        """Behavior of the K nearest of ``idx``; returns (behavior, its nearest distance, order used)."""
        order = np.argsort(dist, kind="stable")[: self.params_.k]
        if self.params_.k == 1 or len(order) == 1:
            return table.entries[idx[order[0]]].behavior, float(dist[order[0]]), order
        scores: dict[int, float] = {}
        nearest: dict[int, float] = {}
        for o in order:
            b = table.entries[idx[o]].behavior
            w = 1.0 if self.params_.weighting == "uniform" else 1.0 / (float(dist[o]) + _EPS)
            scores[b] = scores.get(b, 0.0) + w
            nearest.setdefault(b, float(dist[o]))
        # Ties go to the behavior of the nearest neighbor.
        best = max(scores, key=lambda b: (scores[b], -nearest[b]))
        return best, nearest[best], order

    # ------------------------------------------------------------------ suggesting

    def _validate(self, state: PolicyState) -> _SkillTable:
        self._check_fitted()
        if not isinstance(state, PolicyState):
            raise PolicyInputError(f"expected a PolicyState, got {type(state).__name__}")
        if state.skill not in self._tables:
            known = ", ".join(str(s) for s in self.skills_) or "none"
            raise PolicyInputError(f"skill {state.skill} is not in the model (skills: {known})")
        if not state.history:
            raise PolicyInputError(
                "empty behavior history: the trial's first action (the S^D) is chosen with the skill, "
                "so a suggestion needs at least one executed behavior"
            )
        bad = [b for b in state.history if b not in self._all_behaviors]
        if bad:
            raise PolicyInputError(f"history holds behaviors that are not in the model: {bad}")
        return self._tables[state.skill]

    def _levels(
        self, table: _SkillTable, history: tuple[int, ...]
    ) -> list[tuple[HistoryMatch, np.ndarray]]:
        """Candidate entries per softening level, most specific first (empty levels skipped)."""
        hist = [e.history for e in table.entries]
        last = history[-1]
        count = history.count(last)
        levels: list[tuple[HistoryMatch, list[int]]] = [
            ("full", [i for i, h in enumerate(hist) if h == history])
        ]
        if self.params_.soften_with_count:
            levels.append(
                # The DQN paper's p_t: how often the last behavior (a prompt, say) was repeated.
                (
                    "softened",
                    [i for i, h in enumerate(hist) if h[-1] == last and h.count(last) == count],
                )
            )
        levels.append(("softened", [i for i, h in enumerate(hist) if h[-1] == last]))
        levels.append(("none", list(range(len(hist)))))
        return [(name, np.asarray(ix, dtype=np.int64)) for name, ix in levels if ix]

    def _neighbor(self, entry: TableEntry, dist: float, match: HistoryMatch) -> Neighbor:
        summary = entry.child.joint_summary()
        if self.params_.response_features:
            summary |= self._response.summary(entry.skill, self._response(entry.skill, entry.child))
        rm = self._role_model
        if rm is not None:
            summary["role"] = rm.roles[entry.skill].get(entry.behavior, "prompt")
            if rm.context_role(entry.skill, entry.history) is not None:
                f = rm.features_of(entry.skill, entry, exclude=self._role_group(entry))
                summary |= rm.summary(entry.skill, f)
        return Neighbor(
            entry_id=entry.entry_id,
            session_id=entry.session_id,
            trial_index=entry.trial_index,
            start_s=entry.start_s,
            end_s=entry.end_s,
            phrases=entry.child.texts,
            joint_summary=summary,
            behavior=entry.behavior,
            distance=dist,
            history_match=match,
            source=entry.source,
        )

    def suggest(self, state: PolicyState) -> Suggestion:
        """The behavior to perform in ``state`` (or ``END``), with certainty, neighbors and alternatives."""
        table = self._validate(state)
        if not table.entries:
            raise PolicyInputError(
                f"skill {state.skill} has no table entries (no demonstrated trial)"
            )
        with _one_thread():
            gpart, vpart = self._metric.parts(self._metric.query(state.child), table.states)
        rpart = np.zeros_like(gpart)
        if self.response_weight_.get(state.skill, 0.0) > 0:
            rpart = _ResponseFeatures.distance(
                self._response(state.skill, state.child)[None, :], table.response
            )
        opart, response = self._role_evidence(table, state)
        # An entry holding this very state (a demonstration asked again, a state the wizard
        # taught) is direct evidence: other skills' statistics do not overrule it.
        opart[(gpart + vpart + rpart) <= 1e-12] = 0.0
        dist_all = self._combine(state.skill, gpart, vpart, rpart, opart)[0] / table.spread
        levels = self._levels(table, state.history)
        penalty = self.history_penalty_.get(state.skill)
        if penalty is not None:
            out = self._suggest_soft(table, state, dist_all, levels, penalty)
            out.response = response
            return out
        match, idx = levels[0]
        behavior, dist, _ = self._vote(table, idx, dist_all[idx])
        certain = match == "full" and dist <= self.threshold_
        if not certain and match == "full" and len(levels) > 1 and self.params_.soften_when_far:
            # Too far for the full history: soften, as the paper does (the suggestion stays uncertain).
            match, idx = levels[1]
            behavior, dist, _ = self._vote(table, idx, dist_all[idx])
        n_show = max(self.params_.n_neighbors_shown, self.params_.k)
        shown = np.argsort(dist_all[idx], kind="stable")[:n_show]
        neighbors = [
            self._neighbor(table.entries[idx[o]], float(dist_all[idx[o]]), match) for o in shown
        ]
        alternatives = self._alternatives(table, state, behavior, dist_all, levels)
        return Suggestion(
            suggestion_id=uuid.uuid4().hex,
            skill=state.skill,
            history=state.history,
            behavior=behavior,
            certain=bool(certain),
            distance=dist,
            threshold=self.threshold_,
            history_match=match,
            neighbors=neighbors,
            alternatives=alternatives,
            response=response,
        )

    def _role_evidence(
        self, table: _SkillTable, state: PolicyState
    ) -> tuple[np.ndarray, dict[str, Any] | None]:
        """The pooled role model's part of the distance to every entry, and what it saw: the
        child's response features, the role probabilities and the pooled examples that voted."""
        rm = self._role_model
        zero = np.zeros((1, len(table.entries)))
        if rm is None:
            return zero, None
        context = rm.context_role(state.skill, state.history)
        if context is None:
            return zero, None
        f = rm.features(state.skill, state.child)
        probs, voters = rm.probabilities(state.skill, f, rm.context(state.skill, state.history))
        kind = rm.kinds[state.skill]
        examples = rm.examples[kind]
        evidence = {
            "after": context,
            "features": rm.summary(state.skill, f),
            "roles": {r: round(float(p), 4) for r, p in zip(ROLES, probs, strict=True)},
            "role": ROLES[int(np.argmax(probs))],
            "examples": [
                {
                    "entry_id": examples[o].entry.entry_id,
                    "skill": examples[o].entry.skill,
                    "session_id": examples[o].entry.session_id,
                    "trial_index": examples[o].entry.trial_index,
                    "behavior": behavior_name(examples[o].entry.behavior),
                    "role": examples[o].role,
                    "distance": _round(d),
                }
                for o, d in voters
            ],
        }
        return rm.role_part(state.skill, probs, table.entries)[None, :], evidence

    def _suggest_soft(
        self,
        table: _SkillTable,
        state: PolicyState,
        dist_all: np.ndarray,
        levels: list[tuple[HistoryMatch, np.ndarray]],
        penalty: float,
    ) -> Suggestion:
        """All entries compete; each pays ``penalty`` per step its history is softened."""
        level = np.array([_history_level(state.history, e.history) for e in table.entries])
        idx = np.arange(len(table.entries))
        behavior, dist, lv = self._soft_vote(table, idx, dist_all, level, penalty)
        total = dist_all + penalty * level
        n_show = max(self.params_.n_neighbors_shown, self.params_.k)
        shown = np.argsort(total, kind="stable")[:n_show]
        neighbors = [
            self._neighbor(table.entries[o], float(dist_all[o]), _LEVEL_NAMES[int(level[o])])
            for o in shown
        ]
        return Suggestion(
            suggestion_id=uuid.uuid4().hex,
            skill=state.skill,
            history=state.history,
            behavior=behavior,
            certain=bool(lv <= self._certain_level() and dist <= self.threshold_),
            distance=dist,
            threshold=self.threshold_,
            history_match=_LEVEL_NAMES[lv],
            neighbors=neighbors,
            alternatives=self._alternatives(table, state, behavior, dist_all, levels),
        )

    def _alternatives(
        self,
        table: _SkillTable,
        state: PolicyState,
        chosen: int,
        dist_all: np.ndarray,
        levels: list[tuple[HistoryMatch, np.ndarray]],
    ) -> list[Alternative]:
        rank_of_level = {"full": 0, "softened": 1, "none": 2}
        best: dict[int, tuple[int, float, int, HistoryMatch]] = {}
        for name, idx in levels:
            for i in idx:
                b = table.entries[i].behavior
                key = (rank_of_level[name], float(dist_all[i]))
                if b != chosen and (b not in best or key < best[b][:2]):
                    best[b] = (key[0], key[1], int(i), name)
        found = sorted(best.items(), key=lambda kv: kv[1][:2])
        out = [
            Alternative(
                behavior=b,
                rank=r + 1,
                distance=d,
                history_match=m,
                neighbor=self._neighbor(table.entries[i], d, m),
            )
            for r, (b, (_, d, i, m)) in enumerate(found)
        ]
        rest = [b for b in self.behaviors_of_skill_[state.skill] if b != chosen and b not in best]
        out += [Alternative(b, len(out) + 1 + n, None, None, None) for n, b in enumerate(rest)]
        return out

    # ------------------------------------------------------------------ online learning

    def _insert(self, entry: TableEntry) -> None:
        table = self._tables[entry.skill]
        table.entries.append(entry)
        # Re-pack the skill's states (tens of entries): cheaper than it sounds, and ActionSet
        # stays the distance module's own business.
        table.states = self._metric.prepare([e.child for e in table.entries])
        table.response = np.vstack(
            [table.response, self._response(entry.skill, entry.child)[None, :]]
        )
        # A taught entry has no demonstrated twin yet: it takes its behavior's typical spread.
        same = [
            sp
            for e, sp in zip(table.entries, table.spread, strict=False)
            if e.behavior == entry.behavior
        ]
        known = table.spread[: len(table.entries) - 1]
        fill = float(np.median(same)) if same else (float(np.median(known)) if len(known) else 1.0)
        table.spread = np.append(known, fill)
        if entry.source == "online":
            self._online[entry.entry_id] = entry

    def add_online_entry(
        self,
        state: PolicyState,
        behavior: int,
        *,
        suggestion_id: str | None = None,
        session_id: str | None = None,
        trial_index: int | None = None,
        created_at: str | None = None,
    ) -> TableEntry:
        """Teach the policy that ``behavior`` was right in ``state`` (an accepted suggestion).

        The entry lands in an append-only online layer over the fitted tables; it takes part
        in every later suggestion, can be listed (:meth:`online_entries`) and undone
        (:meth:`remove_online_entry`), and is folded into the next model version by passing
        it to :meth:`fit` as ``extra_entries``.
        """
        self._validate(state)
        if behavior not in self.behaviors_of_skill_[state.skill]:
            raise PolicyInputError(f"behavior {behavior} is not a behavior of skill {state.skill}")
        entry = TableEntry(
            entry_id=f"o{uuid.uuid4().hex[:12]}",
            skill=state.skill,
            history=state.history,
            behavior=int(behavior),
            child=state.child,
            source="online",
            session_id=session_id,
            trial_index=trial_index,
            start_s=state.child.start_s,
            end_s=state.child.end_s,
            created_at=created_at or _now(),
            suggestion_id=suggestion_id,
        )
        self._insert(entry)
        return entry

    def remove_online_entry(self, entry_id: str) -> TableEntry:
        """Undo an online entry; demonstration entries cannot be removed (refit a repaired model)."""
        self._check_fitted()
        if entry_id not in self._online:
            raise PolicyInputError(f"no online entry {entry_id!r}")
        entry = self._online.pop(entry_id)
        table = self._tables[entry.skill]
        keep = [i for i, e in enumerate(table.entries) if e.entry_id != entry_id]
        table.entries = [table.entries[i] for i in keep]
        table.states = table.states.subset(keep)
        table.spread = table.spread[keep]
        table.response = table.response[keep]
        return entry

    def executed_action_matcher(self) -> ExecutedActionMatcher:
        """The matcher of executed actions to behaviors for the fitted model (cached)."""
        self._check_fitted()
        if self._matcher is None:
            self._matcher = ExecutedActionMatcher(
                self._model,
                distance=self._distance,
                embedder=self._embedder,
                gesture_weight=self.params_.executed_gesture_weight,
                prompted=self._prompted,
                rewards=self._rewards,
            )
        return self._matcher

    def online_entries(self) -> list[TableEntry]:
        """The online layer, oldest first."""
        return list(self._online.values())

    def table(self, skill: int) -> list[TableEntry]:
        """A skill's table (demonstration entries, then online ones), for display."""
        self._check_fitted()
        if skill not in self._tables:
            raise PolicyInputError(f"skill {skill} is not in the model")
        return list(self._tables[skill].entries)


@contextmanager
def _one_thread() -> Iterator[None]:
    """Run numba kernels on the calling thread: one query's few dozen DTWs finish before a
    parallel region would even get its threads scheduled (0.4 ms against 8 ms measured on a
    busy 2-core machine)."""
    n = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(n)


_LEVEL_NAMES: dict[int, HistoryMatch] = {0: "full", 1: "softened", 2: "softened", 3: "none"}


def _history_level(query: tuple[int, ...], entry: tuple[int, ...]) -> int:
    """0: the same full history; 1: the same last behavior, repeated as often (the DQN paper's
    prompt count); 2: the same last behavior; 3: another last behavior."""
    if entry == query:
        return 0
    last = query[-1]
    if entry[-1] != last:
        return 3
    return 1 if entry.count(last) == query.count(last) else 2


def _pos_median(values: np.ndarray) -> float:
    v = values[np.isfinite(values) & (values > 0)]
    return float(np.median(v)) if len(v) else 1.0


def _with_width(s: ActionSet, dim: int) -> ActionSet:
    """The set with embeddings ``dim`` wide; only a set without phrases may change width."""
    if s.embeddings.shape[1] == dim:
        return s
    if s.has_phrase.any():
        raise PolicyInputError(
            f"phrase embeddings have {s.embeddings.shape[1]} dimensions, expected {dim}"
        )
    return replace(s, embeddings=np.zeros((len(s), dim)))
