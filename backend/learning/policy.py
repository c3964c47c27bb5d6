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

Behavior ids are the model's; :data:`~backend.learning.states.END` (-2) is the ``End``
behavior, rendered ``"End"``. What the policy reads (states, table entries) is in
:mod:`backend.learning.states`, how executed actions become the history (and which action
performs a behavior) in :mod:`backend.learning.executed`, and how the child's response is read
in :mod:`backend.learning.response`.
"""

from __future__ import annotations

import copy
import math
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from datetime import UTC, datetime
from typing import Any, cast

import numpy as np

from backend.learning.distance import TERM_SCALES, ActionDistance, ActionSet, mirror_arms
from backend.learning.executed import ExecutedActionMatcher
from backend.learning.params import check_choice, check_field_types, check_range
from backend.learning.recordings import (
    PRUNED,
    BehaviorModel,
    TrialRecording,
    prompted_actions,
    rewards_of_actions,
)
from backend.learning.response import (
    ROLE_WEIGHT,
    ROLES,
    ResponseFeatures,
    RoleModel,
    behavior_gesture_banks,
    behavior_phrase_banks,
)
from backend.learning.states import (
    END,
    EPS,
    N_CHANNELS,
    ChildState,
    HistoryMatch,
    PolicyInputError,
    PolicyState,
    TableEntry,
    behavior_name,
    child_state_from_trial,
    fill_gaps,
    forearm_m,
    one_thread,
    resample,
    round_or_none,
    state_window_s,
    window_texts,
)

# --------------------------------------------------------------------------- parameters


# executed_expected_margin of the default preset (see PolicyParams).
EXPECTED_MARGIN = 1.5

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
        "executed_expected_margin": 1.0,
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
        "executed_expected_margin": EXPECTED_MARGIN,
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


def _negative(value: object) -> bool:
    """A number below zero (or NaN): no weight or penalty may be one."""
    return isinstance(value, (int, float)) and not value >= 0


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
    executed_expected_margin:
        Reading an executed action in a trial's history, the behavior the policy suggested for
        that step is taken when its nearest learned action is within this factor of the
        nearest of all (1: the distance alone decides, as in the paper). A wizard who words
        praise in a way no demonstration did ("high five", "look at you go") is still read
        from what the child had just done, as the suggestion was.
    role_model:
        Decide the response step (after the S^D or a prompt) by protocol role, pooled across
        skills: the child's response measured against what its own skill asks (see
        :class:`RoleModel`) gives the probability of consequence, S^D again, prompt and
        ``End``; every entry's distance grows by ``ROLE_WEIGHT`` times one minus the
        probability of its behavior's role, so the skill's own entries of the likely role
        decide which behavior (which praise, which reward). A skill whose demonstrations
        never showed an error correction still gets its S^D again when the vote asks for it
        (it competes as if it had followed the nearest demonstrated state).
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
    executed_expected_margin: float | None = None
    response_window_s: float = 6.0
    min_certain_fraction: float = 1.0 / 3.0
    n_neighbors_shown: int = 3

    def __post_init__(self) -> None:
        check_field_types(self, what="policy parameter")
        if self.preset not in _PRESETS:
            raise ValueError(f"unknown policy preset {self.preset!r}; known: {', '.join(PRESETS)}")
        for name in _NONE_IS_A_VALUE:
            if getattr(self, name) == "preset":
                setattr(self, name, _PRESETS[self.preset][name])
        for name, value in _PRESETS[self.preset].items():
            if name not in _NONE_IS_A_VALUE and getattr(self, name) is None:
                setattr(self, name, value)
        p = self.history_penalty
        if (isinstance(p, str) and p != "auto") or _negative(p):
            raise ValueError(
                f"history_penalty must be a non-negative number, 'auto' or None, got {p!r}"
            )
        w = self.executed_gesture_weight
        if isinstance(w, str) or _negative(w):
            raise ValueError(
                f"executed_gesture_weight must be a non-negative number or None, got {w!r}"
            )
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
        assert self.state_rate_hz is not None  # every preset sets it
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
        check_choice("modality_weights", self.modality_weights, ("fixed", "per_skill"))
        if self.term_scale is not None:
            check_choice("term_scale", self.term_scale, TERM_SCALES)
        for name in ("gesture_weight", "verbal_weight", "missing_phrase_distance"):
            check_range(name, getattr(self, name))
        check_range("min_certain_fraction", self.min_certain_fraction, hi=1.0)
        check_range("executed_expected_margin", self.executed_expected_margin, lo=1.0)
        check_range("n_neighbors_shown", self.n_neighbors_shown)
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


# --------------------------------------------------------------------------- results


@dataclass
class Neighbor:
    """A table entry that decided (or supports) a suggestion, as the console shows it."""

    entry_id: str
    session_id: str | None
    trial_index: int | None
    start_s: float | None
    end_s: float | None
    phrases: tuple[str, ...]
    joint_summary: dict[str, float | int | str]  # "role" holds a role's name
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
            "distance": round_or_none(self.distance),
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
            "distance": None if self.distance is None else round_or_none(self.distance),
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
            "distance": round_or_none(self.distance),
            "threshold": round_or_none(self.threshold),
            "history_match": self.history_match,
            "neighbors": [n.to_dict() for n in self.neighbors],
            "alternatives": [a.to_dict() for a in self.alternatives],
            "response": self.response,
        }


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
                # The child's other arm is the policy's own choice (mirror_invariant).
                "mirror_one_arm": False,
            }
            if params.missing_phrase_distance is not None:
                cfg["missing_phrase_distance"] = params.missing_phrase_distance
            if params.term_scale is not None:
                cfg["term_scale"] = params.term_scale
            self.metric = ActionDistance(**cfg)
            self.metric.fit(self.prepare(states))
        else:
            self.metric = copy.copy(distance)  # fitted scales shared, arms as the child moved
            self.metric.mirror_one_arm = False

    def _joints(self, child: ChildState) -> np.ndarray:
        j = fill_gaps(child.joints)
        if len(j) == 0:
            return np.zeros((0, N_CHANNELS))
        scale = forearm_m(j) if self.params.scale_joints else 1.0
        if self.params.center_joints:
            j = j - np.median(j[: max(1, round(0.5 * child.rate_hz))], axis=0)
        j = j / scale
        return np.ascontiguousarray(resample(j, child.rate_hz, self.rate_hz))

    def prepare(self, states: Sequence[ChildState]) -> ActionSet:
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
        out = self.metric_for_packing().prepare([self._joints(s) for s in states], embs)
        dim = self.dim or 1
        if out.embeddings.shape[1] != dim:
            out = replace(out, embeddings=np.zeros((len(states), dim)))
        return out

    def metric_for_packing(self) -> ActionDistance:
        # prepare() only needs rate_hz (for the activity G); before the refit the class is enough.
        return getattr(self, "metric", None) or ActionDistance(
            rate_hz=self.rate_hz or 20.0, mirror_one_arm=False
        )

    @staticmethod
    def mirrored(packed: ActionSet) -> ActionSet:
        """``packed`` with every state's arms swapped (:func:`mirror_arms`). Eq. 4's activity
        stays the plain one's: a speed norm over the same channels, swapped and sign-flipped
        (and the per-channel resampling commutes with the swap), so it is not smoothed again."""
        return replace(
            packed,
            segments=tuple(mirror_arms(seg) for seg in packed.segments),
            data=np.ascontiguousarray(mirror_arms(packed.data)),
        )

    def query(self, child: ChildState) -> tuple[ActionSet, ActionSet | None]:
        q = self.prepare([child])
        return q, self.mirrored(q) if self.params.mirror_invariant else None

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


# --------------------------------------------------------------------------- the policy


@dataclass
class _SkillTable:
    entries: list[TableEntry]
    states: ActionSet
    spread: np.ndarray = field(default_factory=lambda: np.ones(0))
    response: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    def keep(self, indices: Sequence[int]) -> None:
        """Keep only the entries at ``indices`` (in that order), with their packed rows."""
        idx = np.asarray(indices, dtype=np.int64)
        self.entries = [self.entries[i] for i in idx]
        self.states = self.states.subset(idx)
        self.spread = self.spread[idx]
        self.response = self.response[idx]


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
        self._entry_summaries: dict[str, dict[str, float | int | str]] = {}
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
        texts = sorted({x for p in pending for x in window_texts(p[0], p[4], p[5])})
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
        # Looked up by entry keys too, which online entries leave None.
        self._participant: dict[tuple[str | None, int | None], str] = {
            t.key: t.participant for t in trials
        }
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
            if np.mean([bool(e.child.phrases) for e in entries if e.skill == s] or [False]) >= 0.3
            else "motion"
            for s in skills
        }
        motion = {s for s, k in self.response_kind_.items() if k == "motion"}
        use_gestures = self.params_.response_features and self.params_.gesture_features
        banks = (
            behavior_phrase_banks(model, skills, embedder)
            if self.params_.response_features or self.params_.role_model
            else {}
        )
        self._response = ResponseFeatures(
            banks if self.params_.response_features else {},
            behavior_gesture_banks(model, skills, motion) if use_gestures else {},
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
            RoleModel(
                tables={s: t.entries for s, t in self._tables.items()},
                group=self._role_group,
                model=model,
                kinds=self.response_kind_,
                phrase_banks=banks,
            )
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
        mirrored = self._metric.mirrored(table.states) if self.params_.mirror_invariant else None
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
        self._parts: dict[
            int, tuple[np.ndarray, np.ndarray, list[Any], str, np.ndarray, np.ndarray]
        ] = {}
        self.modality_weights_: dict[int, tuple[float, float]] = {}
        self.history_penalty_: dict[int, float | None] = {}
        self.response_weight_: dict[int, float] = {}
        gesture_weight, verbal_weight = self.params_.gesture_weight, self.params_.verbal_weight
        assert gesture_weight is not None and verbal_weight is not None  # every preset sets them
        base = (float(gesture_weight), float(verbal_weight))
        for s, table in self._tables.items():
            if not table.entries:
                self.modality_weights_[s] = base
                self.history_penalty_[s] = self._fixed_penalty()
                self.response_weight_[s] = 0.0
                continue
            gpart, vpart = self._table_parts(table)
            rpart = ResponseFeatures.distance(table.response, table.response)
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
                dmat = w[0] * gpart + w[1] * vpart + rw * rpart + ROLE_WEIGHT * opart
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
        return wg * gpart + wv * vpart + rw * rpart + ROLE_WEIGHT * opart

    def _certain_level(self) -> int:
        """The softest history level (see ``_history_level``) a certain suggestion may rest on."""
        assert self.params_.certain_history is not None  # PolicyParams checked it is a level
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
            w = 1.0 if self.params_.weighting == "uniform" else 1.0 / (float(dist[o]) + EPS)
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
        # An entry's evidence depends only on the entry and the fitted models: computed once
        # (a suggestion names ~7 neighbors; recomputing their features was a fifth of it).
        summary = self._entry_summaries.get(entry.entry_id)
        if summary is None:
            summary = dict(entry.child.joint_summary())
            if self.params_.response_features:
                f = self._response(entry.skill, entry.child)
                summary |= self._response.summary(entry.skill, f)
            rm = self._role_model
            if rm is not None:
                summary["role"] = rm.roles[entry.skill].get(entry.behavior, "prompt")
                if rm.context_role(entry.skill, entry.history) is not None:
                    f = rm.features_of(entry.skill, entry, exclude=self._role_group(entry))
                    summary |= rm.summary(entry.skill, f)
            self._entry_summaries[entry.entry_id] = summary
        return Neighbor(
            entry_id=entry.entry_id,
            session_id=entry.session_id,
            trial_index=entry.trial_index,
            start_s=entry.start_s,
            end_s=entry.end_s,
            phrases=entry.child.texts,
            joint_summary=dict(summary),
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
        with one_thread():
            gpart, vpart = self._metric.parts(self._metric.query(state.child), table.states)
        rpart = np.zeros_like(gpart)
        if self.response_weight_.get(state.skill, 0.0) > 0:
            rpart = ResponseFeatures.distance(
                self._response(state.skill, state.child)[None, :], table.response
            )
        opart, response, probs = self._role_evidence(table, state)
        # An entry holding this very state (a demonstration asked again, a state the wizard
        # taught) is direct evidence: other skills' statistics do not overrule it.
        opart[(gpart + vpart + rpart) <= 1e-12] = 0.0
        dist_all = self._combine(state.skill, gpart, vpart, rpart, opart)[0] / table.spread
        levels = self._levels(table, state.history)
        penalty = self.history_penalty_.get(state.skill)
        if penalty is not None:
            out = self._suggest_soft(table, state, dist_all, levels, penalty)
            self._error_correction_unseen_in_skill(table, state, out, dist_all, opart[0], probs)
            out.response = response
            return out
        match, idx = levels[0]
        behavior, dist, _ = self._vote(table, idx, dist_all[idx])
        certain = match == "full" and dist <= self.threshold_
        if not certain and match == "full" and len(levels) > 1 and self.params_.soften_when_far:
            # Too far for the full history: soften, as the paper does (the suggestion stays uncertain).
            match, idx = levels[1]
            behavior, dist, _ = self._vote(table, idx, dist_all[idx])
        assert self.params_.k is not None  # PolicyParams checked it is a positive int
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
    ) -> tuple[np.ndarray, dict[str, Any] | None, np.ndarray | None]:
        """The pooled role model's part of the distance to every entry, what it saw (the
        child's response features, the role probabilities and the pooled examples that voted)
        and the role probabilities (in ``ROLES`` order)."""
        rm = self._role_model
        zero = np.zeros((1, len(table.entries)))
        if rm is None:
            return zero, None, None
        context = rm.context_role(state.skill, state.history)
        if context is None:
            return zero, None, None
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
                    "distance": round_or_none(d),
                }
                for o, d in voters
            ],
        }
        return rm.role_part(state.skill, probs, table.entries)[None, :], evidence, probs

    def _error_correction_unseen_in_skill(
        self,
        table: _SkillTable,
        state: PolicyState,
        out: Suggestion,
        dist_all: np.ndarray,
        opart: np.ndarray,
        probs: np.ndarray | None,
    ) -> None:
        """Suggest the skill's S^D again where the pooled role vote asks for it and the
        skill's own demonstrations never showed it (nobody answered this skill wrongly).

        Error correction is the protocol's, not the skill's: the pooled vote learnt from the
        other skills that a wrong answer is followed by the S^D again, but a skill whose
        table has no such entry could only suggest praise or a prompt. The S^D competes as
        if it had followed the nearest demonstrated state (the state part of the best entry,
        its history penalty, and the S^D's own role part); it wins only where that beats
        every entry. Its certainty follows the threshold like any suggestion's (being built
        on another behavior's state, it is seldom near enough to be certain).
        """
        rm = self._role_model
        if rm is None or probs is None or self.params_.k != 1:
            return
        opener = rm.openers.get(state.skill)
        if opener is None or any(e.behavior == opener for e in table.entries):
            return
        penalty = self.history_penalty_.get(state.skill) or 0.0
        level = np.array([_history_level(state.history, e.history) for e in table.entries])
        state_only = dist_all - ROLE_WEIGHT * opart / table.spread
        best = int(np.argmin(state_only + penalty * level))
        # In the best entry's units (distances are scaled by each entry's spread).
        role = ROLE_WEIGHT * (1.0 - float(probs[ROLES.index("opener")])) / float(table.spread[best])
        if state_only[best] + penalty * level[best] + role >= float(
            np.min(dist_all + penalty * level)
        ):
            return
        out.alternatives = [a for a in out.alternatives if a.behavior != opener]
        shown = out.neighbors[0] if out.neighbors else None
        out.alternatives.insert(
            0, Alternative(out.behavior, 1, out.distance, out.history_match, shown)
        )
        for rank, alt in enumerate(out.alternatives, start=1):
            alt.rank = rank
        out.behavior = opener
        out.distance = float(state_only[best] + role)
        out.history_match = _LEVEL_NAMES[int(level[best])]
        out.certain = bool(level[best] <= self._certain_level() and out.distance <= self.threshold_)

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
        assert self.params_.k is not None  # PolicyParams checked it is a positive int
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
        table.keep([i for i, e in enumerate(table.entries) if e.entry_id != entry_id])
        return entry

    def executed_action_matcher(self) -> ExecutedActionMatcher:
        """The matcher of executed actions to behaviors for the fitted model (cached)."""
        self._check_fitted()
        if self._matcher is None:
            self._matcher = ExecutedActionMatcher(
                self._model,
                distance=self._distance,
                embedder=self._embedder,
                # PolicyParams refused anything but a number or None here.
                gesture_weight=cast(float | None, self.params_.executed_gesture_weight),
                expected_margin=cast(float, self.params_.executed_expected_margin),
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


# --------------------------------------------------------------------------- history levels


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
