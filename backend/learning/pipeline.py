"""``learn_behavior_model``: trials in, a :class:`BehaviorModel` out (paper §IV-B and §IV-C).

Segmentation (:mod:`~backend.learning.segmentation`) -> phrase embeddings
(:mod:`~backend.learning.embedding`) -> the action distance D_a of eq. 3-4
(:mod:`~backend.learning.distance`) -> two-stage clustering (:mod:`~backend.learning.clustering`).
Pure computation: the CLI and the REST job call this function and store what it returns.

Two presets (:data:`PRESETS`); any field of :class:`LearningParams` overrides its preset:

``paper``
    the method as written, its open constants set by common rules: Otsu threshold on the
    gestural activity, eq. 4 as published (G a speed in the joints' units, V a count), c and d
    by unit-median scaling, a missing phrase compared as the zero vector, plain D_B, every
    dendrogram cut at the Otsu threshold of its merge heights, one-phrase-per-action splitting
    of recogniser fragments.
``default``
    the same pipeline with what breaks in the paper's method repaired, each repair scale-free:

    * segmentation: held poses count as activity (smoothed posture farther from the
      rest posture than a threshold fitted like the speed one; where a session's rest moves,
      the rest around each frame, ``moving_rest``), thresholds are
      calibrated per session (log-Otsu of speed, floored at ``noise_factor`` times the
      tracker-noise speed estimated from the smoothing residual), recogniser fragments
      less than 0.25 s apart are one phrase where the joined text is at least as typical of
      the phrases said in isolation as its parts (``phrase_join="typical"``: an S^D and its
      prompt said back to back stay two actions; on 21 simulated datasets skill accuracy
      0.953 -> 0.958) and no console button was pressed for the second before it began (a
      prompt or reward press marks a new action), silent motion under 1 s is a fidget;
    * D_a: eq. 4 made unit-free (G = the share of the action's frames spent gesturing, so a
      held pose keeps its weight and millimetres give the same model as metres), the DTW
      term as its rank among all pairs (its tail no longer swamps the phrase term) and
      normalised by ``n + m`` (Sakoe & Chiba), joints relative to the rest
      posture (the trial's where it moves) in units of the demonstrator's forearm
      (:class:`BodyFrame`), a one-arm action compared as if made
      with the right arm (``mirror_one_arm``: people wave with either hand; on 21
      simulated datasets skill accuracy 0.942 -> 0.953, behaviors 0.917 -> 0.929);
    * D_B: the behavior holding the trial's first action (the S^D: a DTT trial opens with
      it) weighs ``opening_weight`` times the others, and every behavior of both trials is
      matched to its best counterpart (``set_distance="chamfer"``) so a trial with one
      generic behavior is not near every other (a hub);
    * cuts: the skill tree is built on where each action's nearest actions in other trials
      lie (``skill_graph="action_knn"``: a skill's gesture or wording comes in several
      styles, so its trials can be far apart on average while each action's nearest
      neighbours are still of its skill; on seven simulated datasets skill accuracy 0.874 ->
      0.914 over the shared-neighbour graph of D_B) and cut at the highest silhouette on
      D_B, cut finer where a merge joined trials that graph, or the one of D_a's gesture
      part alone, holds apart (``gesture_split``: the imitation skills share their words and
      differ only by gesture; skills 0.934 -> 0.964 over 24 training folds of
      ``bench_policy.py``), then a trial both D_B and that graph put nearer another skill
      moves there (``settle_trials``), and two clusters of two wizards' trials that are each
      other's nearest are one skill taught in two styles (``join_wizard_halves``);
      behaviors on D_a; each at
      the highest mean silhouette (none below 0.25); actions whose nearest neighbours lie
      mostly in other skills, spread over at least half of them (praise), form one behavior
      per skill instead of being split by wording (never a trial's opening action); per
      skill, D_a's gesture part is reweighed (x0.1..x1) against its verbal part so the
      trial-opening actions stand apart best (``behavior_modality="opening"``: an imitation
      S^D and its prompt share the gesture and differ in words); a behavior cluster is split along its own
      dendrogram where the split separates trial-opening from never-opening actions
      (Fisher's exact test, p < 0.01): the S^D opens a DTT trial, a prompt never does; a
      skill's silhouette search stops at one more behavior than its richest trial shows in
      stage 1 (``behavior_cap="trial"``): a skill's behaviors are what its trials do, wording
      variants of one behavior are not new behaviors; ``wording_roles``: DTT places each
      role in a trial (the S^D opens it and comes back in an error correction, a consequence
      ends it) and a wizard words each behavior from a few variants, so an action worded
      exactly like an opening of its skill is the skill's one S^D behavior, and actions
      worded like trial endings (in most of their uses) are consequences, clustered apart
      from the skill's prompts (an S^D and a prompt can be worded alike, "who says moo" and
      "the cow says moo", a reward and a prompt too, "here is your song" and "say i want the
      song"); only consequences can be shared praise (prompts worded alike across skills,
      "the answer is sad", are not). With the cap at the richest trial's count (no slack),
      behavior accuracy on nine simulated datasets 0.799 -> 0.874, and 0.845 -> 0.932 given
      the true skills; the unrepaired policy 0.720 -> 0.814 (bench_policy.py).
"""

from __future__ import annotations

import inspect
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np

from backend.demonstrations.bundle import Phrase
from backend.learning.clustering import TwoStageClustering
from backend.learning.distance import ActionDistance, ActionSet, active_part
from backend.learning.embedding import PhraseEmbedder
from backend.learning.executed import session_body_frame
from backend.learning.params import check_field_types, check_range
from backend.learning.recordings import (
    PRUNED,
    Action,
    BehaviorModel,
    BodyFrame,
    TrialRecording,
    button_presses_s,
    joined_phrase,
    prompted_actions,
    rewards_of_actions,
)
from backend.learning.refinements import absorb_smallest_clusters, place_by_spoken_answer
from backend.learning.segmentation import (
    SegmentationParams,
    SessionCalibration,
    actions_from_trace,
    calibrate_sessions,
    gesture_share,
    merge_phrases,
    phrase_runs,
    trace_trial,
    usable_phrases,
)
from backend.learning.states import child_state_from_trial, window_texts

PRESETS: dict[str, dict[str, Any]] = {
    "default": {
        # segmentation
        "smooth_window_s": 0.35,
        "smooth_polyorder": 2,
        "activity_threshold": None,
        "threshold_rule": "log_otsu",
        "noise_factor": 4.0,
        "gap_s": 0.4,
        "min_gesture_s": 0.3,
        "min_action_s": 0.2,
        "use_posture": True,
        "posture_threshold": None,
        "moving_rest": True,
        "phrase_merge_gap_s": 0.25,
        "phrase_join": "typical",
        "min_silent_action_s": 1.0,
        # action distance
        "weighting": "unit_free",
        "term_scale": "quantile",
        "dtw_normalization": "sum",
        "gesture_weight": 1.0,
        "verbal_weight": 1.0,
        "missing_phrase_distance": math.sqrt(2.0),
        "normalize_body": True,
        "mirror_one_arm": True,
        "combine": "sum",
        # clustering
        "linkage": "average",
        "action_cut": "log_otsu",
        "skill_cut": "silhouette",
        "behavior_cut": "silhouette",
        "action_threshold": None,
        "skill_threshold": None,
        "behavior_threshold": None,
        "n_skills": None,
        "discriminative": False,
        "min_skill_trials": 2,
        "max_behaviors_per_skill": 12,
        "skill_graph": "action_knn",
        "behavior_graph": "none",
        "opening_weight": 3.0,
        "shared_behaviors": True,
        "set_distance": "chamfer",
        "skill_score": "distances",
        "skill_neighbors": "multiscale",
        "opening_split": True,
        "behavior_cap": "trial",
        "behavior_cap_slack": 0,
        "behavior_modality": "opening",
        "wording_roles": True,
        "skill_cut_tolerance": 0.5,
        "min_skill_share": 0.5,
        "skill_split_ratio": 0.15,
        "gesture_split": True,
        "settle_trials": True,
        "join_wizard_halves": True,
        "prompt_min_silhouette": 0.7,
        "min_silent_behavior_share": 1.0 / 3.0,
        "skill_views": True,
    },
}
PRESETS["paper"] = {
    **PRESETS["default"],
    "threshold_rule": "otsu",
    "use_posture": False,
    "moving_rest": False,
    "phrase_merge_gap_s": 0.0,
    "phrase_join": "gap",
    "min_silent_action_s": 0.0,
    "weighting": "paper",
    "term_scale": "median",
    "dtw_normalization": "min",
    "missing_phrase_distance": 1.0,
    "normalize_body": False,
    "mirror_one_arm": False,
    "action_cut": "otsu",
    "skill_cut": "otsu",
    "behavior_cut": "otsu",
    "discriminative": False,
    "skill_graph": "none",
    "opening_weight": 1.0,
    "shared_behaviors": False,
    "set_distance": "hungarian",
    "skill_score": "distances",
    "skill_neighbors": None,
    "opening_split": False,
    "behavior_cap": "fixed",
    "behavior_cap_slack": 0,
    "behavior_modality": "fixed",
    "wording_roles": False,
    "skill_cut_tolerance": 0.0,
    "min_skill_share": 0.0,
    "skill_split_ratio": 0.0,
    "gesture_split": False,
    "settle_trials": False,
    "join_wizard_halves": False,
    "prompt_min_silhouette": 0.25,
    "min_silent_behavior_share": 0.0,
    "skill_views": False,
}


_RANGES: tuple[tuple[str, float, float], ...] = (
    *(
        (name, 0.0, math.inf)
        for name in (
            "smooth_window_s",
            "smooth_polyorder",
            "activity_threshold",
            "noise_factor",
            "gap_s",
            "min_gesture_s",
            "min_action_s",
            "posture_threshold",
            "phrase_merge_gap_s",
            "min_silent_action_s",
            "gesture_weight",
            "verbal_weight",
            "missing_phrase_distance",
            "action_threshold",
            "skill_threshold",
            "behavior_threshold",
            "opening_weight",
            "behavior_cap_slack",
            "skill_cut_tolerance",
        )
    ),
    *((name, 1, math.inf) for name in ("min_skill_trials", "max_behaviors_per_skill")),
    *(
        (name, 0.0, 1.0)
        for name in ("min_skill_share", "skill_split_ratio", "min_silent_behavior_share")
    ),
    ("prompt_min_silhouette", -1.0, 1.0),  # a silhouette's range
)
"""Where each number may lie (a bad one would fail deep in learning or cluster nonsense)."""


@dataclass
class LearningParams:
    """Every knob of learning. Fields left ``None`` take the value of ``preset``.

    Segmentation: see :class:`~backend.learning.segmentation.SegmentationParams` (seconds,
    joint units per second). Distance: see :class:`~backend.learning.distance.ActionDistance`;
    ``normalize_body`` expresses each session's joints relative to its rest posture (each
    trial's own where it moves, ``moving_rest``) in units of its forearm length. Clustering: see
    :class:`~backend.learning.clustering.TwoStageClustering`.
    ``skill_views`` (needs ``normalize_body``) also finds the skills on two variants of D_a
    and keeps the partition of the three the others agree with most
    (:func:`skill_view_parts`). With a threshold as the skill cut it is off. With the count
    given (``n_skills``), the skills are first found from the data as without it (the
    preset's cut, the variants voting) and kept when they number the count (``"found"``).
    Where they number more, the smallest give their trials to the nearest of the others
    until the count remains (``"joined"``,
    :func:`~backend.learning.refinements.absorb_smallest_clusters`); where fewer, the count is
    the cut, of D_a and of each variant, and they vote again (``"cut"``). The model's
    ``params["skill_count"]`` says which.
    """

    preset: str = "default"
    smooth_window_s: float | None = None
    smooth_polyorder: int | None = None
    activity_threshold: float | None = None
    threshold_rule: str | None = None
    noise_factor: float | None = None
    gap_s: float | None = None
    min_gesture_s: float | None = None
    min_action_s: float | None = None
    use_posture: bool | None = None
    posture_threshold: float | None = None
    moving_rest: bool | None = None
    phrase_merge_gap_s: float | None = None
    phrase_join: str | None = None
    min_silent_action_s: float | None = None
    weighting: str | None = None
    term_scale: str | None = None
    dtw_normalization: str | None = None
    gesture_weight: float | None = None
    verbal_weight: float | None = None
    missing_phrase_distance: float | None = None
    normalize_body: bool | None = None
    mirror_one_arm: bool | None = None
    combine: str | None = None
    linkage: str | None = None
    action_cut: str | None = None
    skill_cut: str | None = None
    behavior_cut: str | None = None
    action_threshold: float | None = None
    skill_threshold: float | None = None
    behavior_threshold: float | None = None
    n_skills: int | None = None
    discriminative: bool | None = None
    min_skill_trials: int | None = None
    max_behaviors_per_skill: int | None = None
    skill_graph: str | None = None
    behavior_graph: str | None = None
    opening_weight: float | None = None
    shared_behaviors: bool | None = None
    set_distance: str | None = None
    skill_score: str | None = None
    skill_neighbors: int | str | None = None
    opening_split: bool | None = None
    behavior_cap: str | None = None
    behavior_cap_slack: int | None = None
    behavior_modality: str | None = None
    wording_roles: bool | None = None
    skill_cut_tolerance: float | None = None
    min_skill_share: float | None = None
    skill_split_ratio: float | None = None
    settle_trials: bool | None = None
    join_wizard_halves: bool | None = None
    gesture_split: bool | None = None
    prompt_min_silhouette: float | None = None
    min_silent_behavior_share: float | None = None
    skill_views: bool | None = None
    random_state: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_field_types(self, what="learning parameter")
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; known: {', '.join(PRESETS)}")
        if self.n_skills is not None and self.skill_cut is None:
            # A therapist who knows how many target skills were taught says so: the skills
            # are those found from the data where they number it, else that count is the cut.
            if self.n_skills < 1:
                raise ValueError(f"n_skills must be at least 1, got {self.n_skills}")
            self.skill_cut = "n_clusters"
        for key, value in PRESETS[self.preset].items():
            if getattr(self, key) is None:
                setattr(self, key, value)
        for name, lo, hi in _RANGES:
            check_range(name, getattr(self, name), lo=lo, hi=hi)
        # Each part checks its own values: a bad one is refused here, not minutes into learning.
        self.segmentation()
        self.action_distance()
        self.clustering()

    def to_dict(self) -> dict[str, Any]:
        """All resolved values, JSON-ready."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LearningParams:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown learning parameters: {', '.join(sorted(unknown))}")
        return cls(**data)

    def segmentation(self) -> SegmentationParams:
        names = {f.name for f in fields(SegmentationParams)}
        return SegmentationParams(**{k: getattr(self, k) for k in names})

    def _kwargs_for(self, target: Callable[..., object]) -> dict[str, Any]:
        """The resolved fields named like parameters of ``target`` (a class: its constructor), by
        name; the parameters with no such field keep ``target``'s defaults."""
        own = {f.name for f in fields(self)}
        return {k: getattr(self, k) for k in inspect.signature(target).parameters if k in own}

    def action_distance(self) -> ActionDistance:
        kw = self._kwargs_for(ActionDistance)
        kw["mirror_one_arm"] = bool(self.mirror_one_arm)
        return ActionDistance(**kw)

    def clustering(self) -> TwoStageClustering:
        return TwoStageClustering(**self._kwargs_for(TwoStageClustering))


@dataclass
class LearningResult:
    """What :func:`learn_behavior_model` returns.

    ``model.params`` holds the resolved parameters, the fitted constants (segmentation
    thresholds per session, D_a scales, cut heights) and the sessions learned from.
    ``warnings`` has one line per problematic trial, naming it. ``timing_s`` has the keys
    ``segment``, ``embed``, ``distances``, ``clustering`` and ``total`` (seconds).
    ``distances`` is D_a, ``distance_parts`` its gesture and verbal parts (they sum to it
    when ``combine="sum"``), ``trial_of_action`` the trial index of each action and
    ``rewards`` the reward the wizard's button named for it, ``prompted`` whether the prompt
    button was pressed for it, ``wizards`` who demonstrated each trial, ``skill_partitions``
    the skills found on D_a's variants (``skill_views``; cut at the count where the count
    was the cut): what
    :meth:`TwoStageClustering.fit` was given, so clustering can be re-run without D_a.
    """

    model: BehaviorModel
    warnings: list[str]
    timing_s: dict[str, float]
    distance: ActionDistance
    distances: np.ndarray | None = None
    clustering: TwoStageClustering | None = None
    distance_parts: tuple[np.ndarray, np.ndarray] | None = None
    trial_of_action: np.ndarray | None = None
    rewards: list[str | None] | None = None
    prompted: list[bool] | None = None
    wizards: list[str] | None = None
    skill_partitions: list[np.ndarray] | None = None


SKILL_VIEWS = ("either", "active")
"""The variants of D_a :func:`skill_view_parts` yields, in order."""
ACTIVE_REACH_FOREARMS = 0.5
"""A hand this far from its rest posture (in forearms) is gesturing, for :func:`skill_view_parts`."""
ACTIVE_PAD_FRAMES = 2
"""Frames kept either side of the active part (the start and end of the reach)."""
ONE_SKILL_WARNING_TRIALS = 4
"""From this many trials on, learning them all as one skill is worth a warning."""


def skill_view_parts(
    metric: ActionDistance,
    packed: ActionSet,
    terms: tuple[np.ndarray, np.ndarray],
    alpha: np.ndarray,
    verbal_part: np.ndarray,
    joints: Sequence[np.ndarray],
    embeddings: Sequence[np.ndarray | None],
    *,
    gesture_share: Sequence[float] | None,
    params: LearningParams,
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """The gesture and verbal parts of two variants of D_a, one at a time, to find the skills on.

    Where the skills are told apart by one gesture (an imitation skill's wave against its
    sibling's head touch, in the same words), D_a's balance of its two terms decides the
    skill tree, and no one balance suits every wizard. Two variants that shift it in
    different ways:

    * ``either``: the same terms weighed with G counting a gesture in either action
      (:meth:`ActionDistance.weights`, ``pair_activity="either"``): a gesture against no
      gesture weighs as much as two gestures do.
    * ``active``: the gesture term on each action's active part only (the frames a hand is
      :data:`ACTIVE_REACH_FOREARMS` from rest, :data:`ACTIVE_PAD_FRAMES` either side; the
      median posture when the hands stay at rest), fitted on its own scales: the rest around
      a short gesture, said with a long sentence, no longer dilutes it.

    ``joints`` are body-relative (``normalize_body``), ``terms`` the gesture and verbal terms
    of ``packed`` (:meth:`ActionDistance.scaled_terms`), ``alpha`` and ``verbal_part`` D_a's
    gesture weight and verbal part.
    """
    gest, verbal = terms
    either_gesture, either_verbal = metric.weights(packed, pair_activity="either")
    either_gesture *= gest  # in place: at 10x the data each matrix is 170 MB
    either_verbal *= verbal
    for matrix in (either_gesture, either_verbal):
        np.fill_diagonal(matrix, 0.0)
    yield either_gesture, either_verbal
    del either_gesture, either_verbal, matrix
    trimmed = []
    for j in joints:
        part = active_part(j, reach=ACTIVE_REACH_FOREARMS, pad_frames=ACTIVE_PAD_FRAMES)
        if part is None and len(j):
            # The hands stayed at rest: the posture held is all there is to compare, and one
            # frame keeps this DTW pass short (most actions are speech alone).
            part = np.median(j, axis=0, keepdims=True)
        trimmed.append(j if part is None else part)
    active = params.action_distance()
    packed_active = active.prepare(trimmed, embeddings, gesture_share=gesture_share)
    active.fit(packed_active, activity_scale=metric.activity_scale_)
    # Only the joints differ: the phrases, and so the verbal part, and eq. 4's weights
    # (gesture shares, phrases) are D_a's own.
    gesture_part = active.gesture_term(packed_active)
    gesture_part *= alpha
    np.fill_diagonal(gesture_part, 0.0)
    yield gesture_part, verbal_part


def body_frame(
    actions: Sequence[Action], calibration: dict[str, SessionCalibration]
) -> dict[str, BodyFrame]:
    """Per session: the :class:`BodyFrame` to express its actions' joints in
    (:func:`~backend.learning.executed.session_body_frame` over the frames of its actions).

    The forearm is a rigid segment, so its tracked length is a robust body scale; the rest
    postures come from the segmentation's session calibration.
    """
    frames: dict[str, list[np.ndarray]] = {}
    for a in actions:
        if len(a.joints):
            frames.setdefault(a.session_id, []).append(a.joints)
    return {
        sid: session_body_frame(np.concatenate(chunks), calibration.get(sid))
        for sid, chunks in frames.items()
    }


FRAGMENTED_SHARE = 0.5
"""Share of phrases within ``phrase_merge_gap_s`` of another above which the phrases are taken
for a recogniser's fragments, joined by the gap alone (see :func:`utterance_typicality`). The
simulator's datasets: 1-5.7 % (all 56 of ``clustering_sweep.py``); seed 0 with every phrase
cut into words 0.1 s apart: 97 % (joined by typicality there, each word stayed an action:
segmentation F1 0.264)."""


def utterance_typicality(
    phrases_of: Sequence[Sequence[Phrase]],
    *,
    max_gap_s: float,
    embedder: PhraseEmbedder,
    presses_of: Sequence[Sequence[float]],
) -> Callable[[str], float] | None:
    """``typicality(text)``: the best cosine similarity of ``text`` to a phrase said in isolation.

    A phrase with no other phrase within ``max_gap_s`` of it is a complete utterance; a
    recogniser fragment never is (its other half is that close). ``presses_of`` (per trial,
    the console's button presses) break runs where :func:`phrase_runs` does. Demonstrations
    repeat their utterances, so a complete one has a near twin among the isolated phrases
    and a fragment does not. ``None`` when nothing is that close or nothing is isolated
    (joins fall back to the gap alone), and when more than :data:`FRAGMENTED_SHARE` of the
    phrases have a neighbour that close: the recogniser then cuts every utterance (word by
    word), and the isolated phrases are not a sample of complete ones. Every candidate join is
    embedded in one batch up front.
    """
    runs = [
        r
        for ph, pr in zip(phrases_of, presses_of, strict=True)
        for r in phrase_runs(ph, max_gap_s=max_gap_s, presses_s=pr)
    ]
    in_runs = sum(len(r) for r in runs if len(r) > 1)
    if in_runs > FRAGMENTED_SHARE * sum(len(r) for r in runs):
        return None  # a recogniser that cuts everything (word by word): no complete utterances
    isolated = sorted({r[0].text for r in runs if len(r) == 1})
    candidates = sorted(
        {
            joined_phrase(r[i:j]).text
            for r in runs
            if len(r) > 1
            for i in range(len(r))
            for j in range(i + 1, len(r) + 1)
        }
    )
    if not isolated or not candidates:
        return None
    reference = embedder.embed(isolated)
    embedder.embed(candidates)

    def typicality(text: str) -> float:
        return float((reference @ embedder.embed([text])[0]).max())

    return typicality


def learn_behavior_model(
    trials: Sequence[TrialRecording],
    *,
    params: LearningParams | None = None,
    embedder: PhraseEmbedder | None = None,
    progress: Callable[[str, float], None] | None = None,
) -> LearningResult:
    """Learn skills and behaviors from trials (annotations are never seen).

    ``progress(stage, fraction)`` is called with stages ``segment``, ``embed``, ``distances``,
    ``clustering`` and fractions in [0, 1] (1.0 at the end of each stage).
    """
    params = params or LearningParams()
    embedder = embedder or PhraseEmbedder()
    report = progress or (lambda stage, frac: None)
    timing: dict[str, float] = {}
    warnings: list[str] = []
    t_start = time.perf_counter()

    # Segmentation, with thresholds calibrated per session.
    t0 = time.perf_counter()
    seg_params = params.segmentation()
    calib = calibrate_sessions(trials, params=seg_params)
    phrases_of = [usable_phrases(trial, warnings) for trial in trials]
    presses_of = [button_presses_s(trial) for trial in trials]
    if seg_params.phrase_merge_gap_s > 0:
        typicality = (
            utterance_typicality(
                phrases_of,
                max_gap_s=seg_params.phrase_merge_gap_s,
                embedder=embedder,
                presses_of=presses_of,
            )
            if seg_params.phrase_join == "typical"
            else None
        )
        phrases_of = [
            merge_phrases(
                ph, max_gap_s=seg_params.phrase_merge_gap_s, typicality=typicality, presses_s=pr
            )
            for ph, pr in zip(phrases_of, presses_of, strict=True)
        ]
    actions: list[Action] = []
    trial_of_action: list[int] = []
    rewards: list[str | None] = []
    prompted: list[bool] = []
    shares: list[float] = []
    for k, trial in enumerate(trials):
        trace = trace_trial(
            trial, params=seg_params, calibration=calib.get(trial.session_id), phrases=phrases_of[k]
        )
        acts = actions_from_trace(trial, trace)
        shares.extend(gesture_share(trace, a.start_s, a.end_s) for a in acts)
        warnings.extend(trace.warnings)
        if len(acts) == 1:
            warnings.append(f"trial {trial.session_id}#{trial.trial_index}: only one action found")
        actions.extend(acts)
        trial_of_action.extend([k] * len(acts))
        rewards.extend(rewards_of_actions(trial, acts))
        prompted.extend(prompted_actions(trial, acts))
        if k % 16 == 0 or k == len(trials) - 1:
            report("segment", (k + 1) / max(len(trials), 1))
    report("segment", 1.0)
    timing["segment"] = time.perf_counter() - t0
    owner = np.asarray(trial_of_action, dtype=np.int64)  # each action's trial index

    # Phrase embeddings, cached by text.
    t0 = time.perf_counter()
    texts = sorted({a.phrase for a in actions if a.phrase})
    table = dict(zip(texts, embedder.embed(texts), strict=True)) if texts else {}
    embeddings = [table[a.phrase] if a.phrase else None for a in actions]
    report("embed", 1.0)
    timing["embed"] = time.perf_counter() - t0

    # D_a between all actions.
    t0 = time.perf_counter()
    scale = body_frame(actions, calib) if params.normalize_body else {}
    joints = [
        scale[a.session_id].express(a.joints, a.trial_index)
        if len(a.joints) and a.session_id in scale
        else a.joints
        for a in actions
    ]
    metric = params.action_distance()
    g_shares = shares if params.weighting == "unit_free" else None  # eq. 4's G, unit-free
    wizards = [t.wizard for t in trials]
    skill_partitions: list[np.ndarray] = []
    count_partitions: list[np.ndarray] = []  # the same variants cut at a given count
    # A count the therapist gave (n_skills) is first checked against the skills found from
    # the data (the preset's own cut, D_a's variants voting): where they agree, those are
    # kept; otherwise the count is the cut, of D_a and of each variant, and they vote again.
    found = params
    if params.skill_views and params.skill_cut == "n_clusters" and params.n_skills is not None:
        found = replace(params, n_skills=None, skill_cut=PRESETS[params.preset]["skill_cut"])
    report("distances", 0.0)
    if actions:
        packed = metric.prepare(joints, embeddings, gesture_share=g_shares)
        metric.fit(packed)
        # D_a's two parts (eq. 3), kept apart for stage 3's per-skill modality weighting.
        gest, verbal = metric.scaled_terms(packed)
        alpha, beta = metric.weights(packed)
        parts = (alpha * gest, beta * verbal)
        del beta
        for part in parts:
            np.fill_diagonal(part, 0.0)
        distances = metric.combine_parts(*parts)
        # The variants vote on where to cut; an explicit cut (a skill count) leaves no vote.
        if (
            found.skill_views
            and found.normalize_body
            and found.skill_cut not in ("n_clusters", "threshold")
        ):
            report("distances", 0.5)
            view_clustering = found.clustering()
            count_clustering = params.clustering() if found is not params else None
            for view in skill_view_parts(
                metric,
                packed,
                (gest, verbal),
                alpha,
                parts[1],
                joints,
                embeddings,
                gesture_share=g_shares,
                params=params,
            ):
                combined = metric.combine_parts(*view)
                for clustering, partitions in (
                    (view_clustering, skill_partitions),
                    (count_clustering, count_partitions),
                ):
                    if clustering is not None:
                        partitions.append(
                            clustering.skill_partition(
                                combined,
                                owner,
                                gesture_part=view[0] if params.combine == "sum" else None,
                                wizards=wizards,
                            )
                        )
                del combined
        del gest, verbal, alpha
    else:
        metric.fit(metric.prepare([], []))
        distances = np.zeros((0, 0))
        parts = (distances, distances)
    report("distances", 1.0)
    timing["distances"] = time.perf_counter() - t0

    # Two-stage clustering.
    t0 = time.perf_counter()

    def cluster(
        p: LearningParams, partitions: list[np.ndarray], given: np.ndarray | None = None
    ) -> TwoStageClustering:
        return p.clustering().fit(
            distances,
            owner,
            modality_terms=parts if params.combine == "sum" else None,
            phrases=[a.phrase for a in actions],
            rewards=rewards,
            prompted=prompted,
            wizards=wizards,
            skill_partitions=partitions,
            trial_skills=given,
        )

    clus = cluster(found, skill_partitions)
    partition = clus.skill_partition_ if skill_partitions else 0  # where the skills came from
    count_source = None
    if found is not params:
        n_given = int(params.n_skills or 0)
        n_found = len({int(s) for s in clus.trial_skill_ if s >= 0})
        if n_found == n_given:
            count_source = "found"
        elif n_found > n_given:
            # More found than taught: the extra clusters are mostly fragments split off a
            # skill, the smallest; they give their trials to the nearest skills, and the
            # others stay as found (cutting the tree at the count merges whole skills).
            count_source = "joined"
            live = np.array([len(t.actions) > 0 for t in clus.trial_behaviors_], dtype=bool)
            joined = np.full(len(live), -1, dtype=np.int64)
            joined[live] = absorb_smallest_clusters(
                clus.trial_skill_[live],
                clus.skill_graph_distances_[np.ix_(live, live)],
                n_clusters=n_given,
            )
            clus, skill_partitions = cluster(params, [], joined), []
        else:
            count_source = "cut"
            clus, skill_partitions = cluster(params, count_partitions), count_partitions
            partition = clus.skill_partition_ if skill_partitions else 0
        if count_source != "found":
            # Worth a look: where the data and the therapist disagree, a skill may be split
            # or two merged.
            how = (
                f"the smallest {n_found - n_given} gave their trials to the nearest skills"
                if count_source == "joined"
                else "the count was the cut"
            )
            warnings.append(
                f"the data alone found {n_found} skill{'' if n_found == 1 else 's'}, not the "
                f"{n_given} given: {how}"
            )
    own_actions = [np.flatnonzero(owner == k) for k in range(len(trials))]
    # A trial of consequences alone: its S^D (no gesture) went unrecorded.
    consequence = clus.closing_worded_ & ~clus.opening_worded_
    praise_only = np.array(
        [
            k < len(clus.trial_skill_)
            and clus.trial_skill_[k] >= 0
            and len(own) > 0
            and bool(consequence[own].all())
            for k, own in enumerate(own_actions)
        ],
        dtype=bool,
    )
    placed = _place_praise_only_trials(
        clus, praise_only, consequence, trials, actions, own_actions, distances, embedder
    )
    report("clustering", 1.0)
    timing["clustering"] = time.perf_counter() - t0

    trial_skill: dict[tuple[str, int], int] = {}
    k_clustered = len(clus.trial_skill_)
    for k, trial in enumerate(trials):
        s = int(clus.trial_skill_[k]) if k < k_clustered else PRUNED
        trial_skill[trial.key] = s if s >= 0 else PRUNED
        own = own_actions[k]
        if s < 0 and len(own):
            warnings.append(
                f"trial {trial.session_id}#{trial.trial_index}: its skill cluster was too small and was pruned"
            )
        if praise_only[k]:
            # The S^D names the skill; praise is shared by all. A dropped S^D (the recogniser
            # missed it, and it had no gesture) leaves the skill to the child's answer, if
            # spoken, or else to the praise: a guess.
            said = ", ".join(f"'{actions[i].phrase}'" for i in own if actions[i].phrase)
            how = (
                f"by the participant's answer before them ({placed[k]})"
                if k in placed
                else "by them alone"
            )
            warnings.append(
                f"trial {trial.session_id}#{trial.trial_index}: it holds only consequences "
                f"({said}), no S^D or prompt: its skill was placed {how}, check it"
            )
    skill_of_action = np.where(clus.skill_of_action_ >= 0, clus.skill_of_action_, PRUNED)
    behavior_of_action = np.where(clus.behavior_of_action_ >= 0, clus.behavior_of_action_, PRUNED)
    n_live = len({int(t) for t in trial_of_action})  # trials with actions
    kept = [s for s in trial_skill.values() if s != PRUNED]
    if (
        params.n_skills is None
        and clus.skill_cut == "silhouette"
        and len(set(kept)) == 1
        and len(kept) >= ONE_SKILL_WARNING_TRIALS
    ):
        # The silhouette cannot score singletons: one session of distinct skills, each
        # taught once, looks like no structure at all and comes out as a single skill.
        # First in the list: it concerns the whole model (the Repair page shows the first).
        which = f"all {n_live}" if len(kept) == n_live else f"{len(kept)} of the {n_live}"
        warnings.insert(
            0,
            f"{which} trials were learned as one skill: no split of them into skills was "
            "substantial. If they teach several skills, demonstrate each in at least two "
            "trials (more sessions), or give the number of skills taught (n_skills)",
        )

    timing["total"] = time.perf_counter() - t_start
    model = BehaviorModel(
        actions=actions,
        skill_of_action=skill_of_action,
        behavior_of_action=behavior_of_action,
        trial_skill=trial_skill,
        params={
            "learning": params.to_dict(),
            "distance": metric.to_dict(),
            "segmentation": {
                sid: {
                    "activity_threshold": _finite(c.activity_threshold),
                    "posture_threshold": None
                    if c.posture_threshold is None
                    else _finite(c.posture_threshold),
                }
                for sid, c in calib.items()
            },
            "body_frame": {sid: frame.to_dict() for sid, frame in scale.items()},
            "same_behavior_threshold": _finite(clus.same_behavior_threshold_),
            # Which D_a the skills came from (skill_views): its own or a variant's.
            "skill_partition": ("D_a", *SKILL_VIEWS)[partition],
            "sessions": sorted({t.session_id for t in trials}),
            "n_trials": len(trials),
            # With a count given: the skills found from the data had it ("found"), their
            # smallest were joined to the others down to it ("joined"), or the count was the
            # cut ("cut"); None when no count was given.
            "skill_count": count_source,
        },
    )
    return LearningResult(
        model,
        warnings,
        timing,
        metric,
        distances,
        clus,
        distance_parts=parts,
        trial_of_action=owner,
        rewards=rewards,
        prompted=prompted,
        wizards=wizards,
        skill_partitions=skill_partitions,
    )


def _place_praise_only_trials(
    clus: TwoStageClustering,
    praise_only: np.ndarray,
    consequence: np.ndarray,
    trials: Sequence[TrialRecording],
    actions: Sequence[Action],
    own_actions: Sequence[np.ndarray],
    distances: np.ndarray,
    embedder: PhraseEmbedder,
) -> dict[int, str]:
    """Move each ``praise_only`` trial (its actions all ``consequence``) to the skill its
    child's rewarded spoken answer names (:func:`~backend.learning.clustering.
    place_by_spoken_answer`), editing ``clus``'s trial and action labels; each action takes
    the behavior of the nearest (D_a) consequence of its new skill. Returns the moved
    trials' indices and the answers heard."""
    if not praise_only.any():
        return {}
    spans: list[tuple[float, float] | None] = []
    for k, o in enumerate(own_actions):
        if praise_only[k]:  # the answer came before the first (and only) consequences
            spans.append((trials[k].start_s, actions[o[0]].start_s))
        elif len(o) >= 2 and consequence[o[-1]]:  # the answer the final consequence rewarded
            spans.append((actions[o[-2]].end_s, actions[o[-1]].start_s))
        else:
            spans.append(None)
    texts = sorted(
        {
            t
            for trial, span in zip(trials, spans, strict=True)
            if span
            for t in window_texts(trial, *span)
        }
    )
    meaning = dict(zip(texts, embedder.embed(texts), strict=True)) if texts else {}
    answers = [
        None
        if span is None
        else child_state_from_trial(trial, start_s=span[0], end_s=span[1], embeddings=meaning)
        for trial, span in zip(trials, spans, strict=True)
    ]
    # Trials after the last one with actions have no entry in the clustering's labels.
    ts = np.full(len(trials), -1, dtype=np.int64)
    ts[: len(clus.trial_skill_)] = clus.trial_skill_
    new = place_by_spoken_answer(
        ts, [None if a is None else a.embedding() for a in answers], praise_only
    )
    moved: dict[int, str] = {}
    for k in np.flatnonzero(new != ts).tolist():
        s = int(new[k])
        pool = np.flatnonzero(
            (clus.skill_of_action_ == s) & consequence & (clus.behavior_of_action_ >= 0)
        )
        if len(pool) == 0:
            continue
        for i in own_actions[k]:
            if clus.behavior_of_action_[i] < 0:
                continue
            clus.skill_of_action_[i] = s
            clus.behavior_of_action_[i] = clus.behavior_of_action_[
                pool[np.argmin(distances[i, pool])]
            ]
        clus.trial_skill_[k] = s
        heard = answers[k]
        moved[int(k)] = ", ".join(f"'{t}'" for t in heard.texts) if heard is not None else ""
    return moved


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None
