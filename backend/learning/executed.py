"""Executed robot actions, both ways (paper §IV-E).

Reading: which learned behavior an executed robot action was, so a trial's behavior history
can be built from what the robot did (:class:`ExecutedActionMatcher`: the nearest learned
action of the skill, words first, with the wizard's buttons as constraints and, in a near-tie,
the behavior the policy suggested for that step). Performing:
which learned action to execute for a behavior (:func:`typical_actions`, the medoid first, and
:class:`ActionRotation` among the typical ones so praise does not repeat word for word).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np

from backend.learning.distance import ActionDistance, ActionSet
from backend.learning.params import check_range
from backend.learning.recordings import (
    PRUNED,
    Action,
    BehaviorModel,
    BodyFrame,
    TrialRecording,
)
from backend.learning.segmentation import SessionCalibration, action_joints, interpolate_lost
from backend.learning.states import (
    N_CHANNELS,
    PolicyInputError,
    as_embedding,
    fill_gaps,
    forearm_m,
    one_thread,
    positive_median,
    with_embedding_width,
)


def action_from_span(trial: TrialRecording, *, start_s: float, end_s: float) -> Action:
    """The robot action over ``[start_s, end_s)`` of a trial, cut as segmentation cuts actions.

    Lost frames are interpolated over the whole trial first; the phrase is the robot phrase
    that overlaps the span most (None if none does).
    """
    joints, tracked = interpolate_lost(trial.robot_joints)
    seg = action_joints(trial, joints if tracked else joints[:0], start_s=start_s, end_s=end_s)

    def overlap(p: Any) -> float:
        return max(0.0, min(p.end, end_s) - max(p.start, start_s))

    inside = [p for p in trial.robot_phrases if p.text.strip() and overlap(p) > 0]
    phrase = max(inside, key=overlap).text if inside else None
    return Action(
        trial.session_id,
        trial.trial_index,
        float(start_s),
        float(end_s),
        phrase,
        seg,
        trial.robot_rate_hz,
    )


def model_body_frames(model: BehaviorModel) -> dict[str, BodyFrame]:
    """The body frames the learner expressed each training session's joints in (none: raw)."""
    frames = model.params.get("body_frame") or {}
    return {sid: BodyFrame.from_dict(v) for sid, v in frames.items()}


def session_body_frame(joints: np.ndarray, calibration: SessionCalibration | None) -> BodyFrame:
    """A session's body frame from its robot joints ``(n, 12)`` and its segmentation
    calibration: the calibration's rest postures (the session's, each trial's own where it
    moves), else the median posture, and the median forearm (:func:`forearm_m`)."""
    if calibration is None or calibration.rest_posture is None:
        return BodyFrame(np.median(joints, axis=0), forearm_m(joints))
    return BodyFrame(
        np.asarray(calibration.rest_posture), forearm_m(joints), dict(calibration.trial_rest)
    )


def session_body_frames(
    model: BehaviorModel, trials: Sequence[TrialRecording]
) -> dict[str, BodyFrame]:
    """Body frames of new sessions (the robot's joints only), computed as the learner does
    (:func:`session_body_frame` over all of a session's tracked frames). Empty when the
    model compares raw joints."""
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
        if tracked:
            out[sid] = session_body_frame(np.concatenate(tracked), calib.get(sid))
    return out


def trial_openings(model: BehaviorModel) -> np.ndarray:
    """Per learned action: it opened its trial (the earliest of its trial's actions; DTT: the
    S^D)."""
    first: dict[tuple[str, int], int] = {}
    for i, a in enumerate(model.actions):
        j = first.get(a.trial_key)
        if j is None or a.start_s < model.actions[j].start_s:
            first[a.trial_key] = i
    opens = np.zeros(len(model.actions), dtype=bool)
    opens[list(first.values())] = True
    return opens


class ExecutedActionMatcher:
    """Which learned behavior an executed robot action was: that of its nearest learned action.

    The nearest member of the skill (not the nearest behavior by mean distance): a behavior
    such as praise holds many wordings, and an executed action is one of them. Where words no
    demonstration used leave two behaviors about as near (``expected_margin``), the one the
    policy suggested for that step is read (see :meth:`nearest`). Pruned actions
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
        expected_margin: float = 1.0,
    ) -> None:
        check_range("expected_margin", expected_margin, lo=1.0)
        self.model = model
        self.distance = distance
        self.embedder = embedder
        self.gesture_weight = gesture_weight
        self.expected_margin = expected_margin
        # Per learned action: the wizard's prompt button was pressed for it.
        self.prompted = (
            np.zeros(len(model.actions), dtype=bool)
            if prompted is None
            else np.asarray(prompted, dtype=bool)
        )
        self.opens = trial_openings(model)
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

    def joints_for_distance(
        self, joints: np.ndarray, session_id: str | None, trial_index: int | None = None
    ) -> np.ndarray:
        """Joints of trial ``trial_index`` of a session in the units the model's D_a was fitted
        in (``trial_index`` None: relative to the session's rest)."""
        if not self._normalize or len(joints) == 0:
            return joints
        if session_id not in self.frames:
            raise PolicyInputError(
                f"no body frame for session {session_id!r}: call add_sessions() with its trials first"
            )
        return self.frames[session_id].express(joints, trial_index)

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
            with one_thread():
                gest, verbal, _, _ = self.distance.terms(table)
            off = ~np.eye(len(table), dtype=bool)
            both_j = table.has_joints[:, None] & table.has_joints[None, :] & off
            both_p = table.has_phrase[:, None] & table.has_phrase[None, :] & off
            self._scales[skill] = (positive_median(gest[both_j]), positive_median(verbal[both_p]))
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

    def member_distances(
        self,
        skill: int,
        joints: np.ndarray,
        phrase_embedding: np.ndarray | None,
        *,
        session_id: str | None = None,
        trial_index: int | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(indices into ``model.actions``, distances) of every learned action of ``skill``
        from an executed action, by the matcher's distance, before :meth:`nearest`'s
        constraints (arguments as there)."""
        idx, table = self._skill_set(skill)
        j = np.asarray(joints, dtype=np.float64)
        if j.ndim != 2 or (len(j) and j.shape[1] != N_CHANNELS):
            raise PolicyInputError(
                f"executed action joints must have shape (frames, {N_CHANNELS}), got {j.shape}"
            )
        if np.isinf(j).any():
            raise PolicyInputError("executed action joints hold infinite values")
        j = fill_gaps(j) if len(j) else np.zeros((0, N_CHANNELS))
        j = self.joints_for_distance(j, session_id, trial_index)
        e = None if phrase_embedding is None else as_embedding(phrase_embedding, "executed action")
        dim = table.embeddings.shape[1]
        if e is not None and dim != e.shape[0]:
            if table.has_phrase.any():
                raise PolicyInputError(
                    f"phrase embedding has {e.shape[0]} dimensions, the model's {dim}"
                )
            dim = e.shape[0]
            table = with_embedding_width(table, dim)
        with one_thread():
            d = self._distances(
                skill, with_embedding_width(self.distance.prepare([j], [e]), dim), table
            )
        return idx, d

    def nearest(
        self,
        skill: int,
        joints: np.ndarray,
        phrase_embedding: np.ndarray | None,
        *,
        session_id: str | None = None,
        trial_index: int | None = None,
        opens_trial: bool = False,
        prompted: bool = False,
        reward: str | None = None,
        expected: int | None = None,
    ) -> tuple[int, float]:
        """(index into ``model.actions``, distance) of the nearest learned action of ``skill``:
        D_a with the paper's matcher (``gesture_weight`` None), else the phrase-first distance.

        ``joints`` ``(n, 12)`` in metres as recorded (lost frames may be NaN); ``session_id``
        names the session whose body frame applies (needed when the model uses one),
        ``trial_index`` the trial whose own rest posture applies (None: the session's).
        ``opens_trial``: the action opened its trial, so it is the skill's S^D (DTT: a trial
        opens with it, and the console delivers it when the skill is chosen): only learned
        actions that opened their trials are candidates. Without it, a wizard who words the
        S^D like the demonstrations' prompts ("same as me" / "watch me like this") would
        have it read as a prompt from the trial's first step on. ``prompted``: the wizard's
        prompt button was pressed for it: only learned actions it was pressed for are
        candidates (when the skill has any), for the same reason ("watch and copy" is worded
        like the S^D "copy me"). ``reward``: the reward the wizard's reward button named for it:
        only learned actions that gave the same reward are candidates (when the skill has any;
        "here is your song" and "here is your video" are one word apart). ``expected``: the
        behavior the policy suggested for this step: its nearest learned action is taken when
        it is within ``expected_margin`` times the nearest one's distance (a near-tie in the
        words is read as what the child's response called for).
        """
        idx, d = self.member_distances(
            skill, joints, phrase_embedding, session_id=session_id, trial_index=trial_index
        )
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
        if expected is not None and self.expected_margin > 1.0:
            own = np.flatnonzero((self.model.behavior_of_action[idx] == expected) & np.isfinite(d))
            if len(own):
                j = int(own[np.argmin(d[own])])
                if d[j] <= self.expected_margin * d[k]:
                    k = j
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
        expected: int | None = None,
    ) -> int:
        """The behavior of the learned action nearest to an executed :class:`Action`
        (``opens_trial``, ``prompted``, ``reward``, ``expected``: see :meth:`nearest`)."""
        i, _ = self.nearest(
            skill,
            action.joints,
            phrase_embedding,
            session_id=action.session_id,
            trial_index=action.trial_index,
            opens_trial=opens_trial,
            prompted=prompted,
            reward=reward,
            expected=expected,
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
    # Keyed by str | None: a silent action's phrase (None) looks up no embedding.
    vecs: dict[str | None, np.ndarray] = (
        dict(zip(texts, matcher.embedder.embed(texts), strict=True)) if texts else {}
    )
    joints = [matcher.joints_for_distance(a.joints, a.session_id, a.trial_index) for a in acts]
    return matcher.distance.prepare(joints, [vecs.get(a.phrase) for a in acts])


def action_distances(
    model: BehaviorModel,
    indices: Sequence[int] | np.ndarray,
    *,
    distance: ActionDistance,
    embedder: Any,
) -> np.ndarray:
    """D_a (eq. 3) between the model's actions ``indices``, in the model's joint units:
    ``(len(indices), len(indices))``."""
    parts = action_distance_parts(model, indices, distance=distance, embedder=embedder)
    return distance.combine_parts(*parts)


def action_distance_parts(
    model: BehaviorModel,
    indices: Sequence[int] | np.ndarray,
    *,
    distance: ActionDistance,
    embedder: Any,
) -> tuple[np.ndarray, np.ndarray]:
    """D_a's two weighted parts (``alpha * gesture``, ``beta * verbal``, eq. 3-4) between the
    model's actions ``indices``, diagonals zero; ``distance.combine_parts`` of them is D_a."""
    acts = [model.actions[int(i)] for i in indices]
    if not acts:
        return np.zeros((0, 0)), np.zeros((0, 0))
    matcher = ExecutedActionMatcher(model, distance=distance, embedder=embedder)
    gest, verbal, alpha, beta = distance.terms(_pack_actions(acts, matcher))
    parts = (alpha * gest, beta * verbal)
    for part in parts:
        np.fill_diagonal(part, 0.0)
    return parts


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
    assert model.hidden is not None  # BehaviorModel.__post_init__ fills it
    idx = np.flatnonzero((model.behavior_of_action == behavior) & ~model.hidden)
    if len(idx) == 0:
        return []
    if len(idx) == 1:
        return [int(idx[0])]
    d = action_distances(model, idx, distance=distance, embedder=embedder)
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
