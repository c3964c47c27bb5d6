"""Reading the child's response relative to its own skill, for the KNN policy's default preset.

What the wizard does next after the S^D or a prompt depends on the child's response: a right
answer is praised or rewarded, a wrong one corrected, silence prompted. Two readers:
:class:`ResponseFeatures` (per skill: did the child speak or move, how near its words or its
motion come to each behavior's phrases or modelled gestures) and :class:`RoleModel` (pooled
over skills: the odds of each protocol role, consequence, S^D again, prompt and ``End``,
from the child's response measured against what its own skill asks).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
from scipy.ndimage import median_filter

from backend.learning.distance import active_part, hand_reach, mirror_arms
from backend.learning.recordings import PRUNED, BehaviorModel
from backend.learning.states import (
    END,
    EPS,
    N_CHANNELS,
    ChildState,
    TableEntry,
    fill_gaps,
    forearm_m,
    resample,
)

# --------------------------------------------------------------------------- features per skill


class ResponseFeatures:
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


# --------------------------------------------------------------------------- gestures, body-relative


_GESTURE_HZ = 5.0  # gesture comparisons at 5 Hz: the state metric's rate, cheap sDTW

_ACTIVE_FOREARMS = 0.5  # a hand this far from its rest (in forearms) is gesturing

_MAX_TEMPLATES = 12  # modelled gestures kept per behavior (bounds a suggestion's cost)


def _body_relative(joints: np.ndarray, rate_hz: float) -> np.ndarray:
    """Joints at 5 Hz relative to the posture the span starts in, in forearm units: a gesture
    of an adult wizard and a child, each measured in its own body, become comparable."""
    j = fill_gaps(joints)
    if len(j) == 0:
        return np.zeros((0, N_CHANNELS))
    # A running median over ~0.45 s removes the tracker's short glitches (arms swapped or a
    # joint jumping for a few frames), which would otherwise read as a large, fast motion.
    width = 2 * max(1, round(0.225 * rate_hz)) + 1
    if len(j) >= width:
        j = median_filter(j, size=(width, 1), mode="nearest")
    rest = np.median(j[: max(1, round(0.5 * rate_hz))], axis=0)
    j = (j - rest) / forearm_m(j)
    return np.ascontiguousarray(resample(j, rate_hz, _GESTURE_HZ))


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
        travel = hand_reach(rel)
        moved = min(float(travel.max()) / 2.0, 1.0) if len(travel) else 0.0
        sims = np.zeros(len(self.behaviors))
        if len(rel) >= 2:
            views = (rel, np.ascontiguousarray(mirror_arms(rel)))
            for k, (temps, rest) in enumerate(zip(self.templates, self.rest_cost, strict=True)):
                best = max(
                    1.0 - min(_subsequence_dtw(t, v) for v in views) / max(r, EPS)
                    for t, r in zip(temps, rest, strict=True)
                )
                sims[k] = max(best, 0.0)
        return np.concatenate([[moved], sims])


def behavior_gesture_banks(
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
            part = active_part(rel, reach=_ACTIVE_FOREARMS)
            if part is None:
                continue  # said without a gesture: nothing to imitate
            n_away = int((hand_reach(part) > _ACTIVE_FOREARMS).sum())
            templates.setdefault(b, []).append((float(n_away), part))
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


def behavior_phrase_banks(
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
                (phrase, int(model.behavior_of_action[i]))
                for i in idx
                if (phrase := model.actions[i].phrase)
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


# --------------------------------------------------------------------------- the pooled response role


ROLES = ("consequence", "opener", "prompt", "End")
"""Protocol roles of a skill's behaviors (DTT): the S^D the trial opens with (given again as an
error correction), a prompt, a consequence (praise, a reward: the trial then ends), ``End``."""


_ROLE_INDEX = {r: i for i, r in enumerate(ROLES)}

_ROLE_K = 7  # pooled neighbors that vote on the role

ROLE_WEIGHT = 3.0  # D_a units: as much as the largest history penalty, so the role decides

# A pooled example after another role (or prompt count) is this much farther: the protocol
# context all but stratifies the vote, as what a right answer looks like (and how often one
# comes) changes with the prompts already given.
_CONTEXT_WEIGHT = 4.0

_AFTER_PROMPT = 0  # the context's entry saying the last behavior was a prompt
_AFTER_CONSEQUENCE = 1  # the context's entry saying the last behavior was a consequence
_REPEATS = 2  # the context's entry for how often the last behavior was given (/ 3)

_QUIET_S = 3.0
"""Seconds without movement after which a child has not answered (the short end of DTT's
3-5 s response window): a wizard praises a right gesture while it is made, corrects a wrong
one right after it, and prompts only once the window has passed in stillness."""


_ROLE_FEATURES = {
    "motion": ("spoke", "moved", "rewarded_gesture_in_child", "child_gesture_in_rewarded",
               "modelled_gesture_in_child", "still_for"),
    "verbal": ("spoke", "rewarded_answer_match", "wrong_answer_match", "behavior_phrase_match",
               "answer_margin"),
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


class RoleModel:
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
      to its wrong answers (answered by the S^D again), to the skill's prompt and consequence
      phrases (the prompt says the answer, praise repeats it), and by how much the words are
      nearer the rewarded answers than the wrong ones (the margin: how alike one skill's
      answers are worded differs from skill to skill, so a similarity of 0.4 is a wrong answer
      in one and a right one in another, while the margin compares within the skill's words).

    The context is the history's protocol role (the last behavior's role, how often it was
    repeated, how many prompts were given: the DQN paper's p_t; whether as many prompts were
    given as the demonstrated trials that were given up had: the wizard's own give-up point).
    After a consequence the same
    pooled vote says what the demonstrations did next (the trial ended), so one skill's sparse
    table cannot make a nearer state of another history win there. A pooled weighted KNN maps
    (features, context) to role probabilities (for answers by moving, rightness from the
    features alone: :meth:`probabilities`); demonstrations are scored with their own
    participant left out, as a new participant would be.
    """

    def __init__(
        self,
        *,
        tables: dict[int, list[TableEntry]],
        group: Callable[[TableEntry], Any],
        model: BehaviorModel,
        kinds: dict[int, str],
        phrase_banks: dict[int, tuple[np.ndarray, np.ndarray]],
    ) -> None:
        """``tables``: each skill's table entries; ``group``: the group an entry is left out
        with (its participant), so demonstrations are scored as a new participant would be."""
        self.kinds = kinds
        self.phrase_banks = phrase_banks
        self.roles: dict[int, dict[int, str]] = {}
        self.openers: dict[int, int | None] = {s: _opener(model, s) for s in tables}
        # Per skill, each rewarded answer: (group, its motion and mirror, its active part,
        # that part's rest cost); per skill, each modelled gesture and its rest cost.
        self._correct: dict[
            int, list[tuple[Any, tuple[np.ndarray, np.ndarray], np.ndarray | None, float]]
        ] = {}
        self._wrong_phrases: dict[int, list[tuple[Any, np.ndarray]]] = {}
        self._correct_phrases: dict[int, list[tuple[Any, np.ndarray]]] = {}
        self._modelled: dict[int, list[tuple[np.ndarray, float]]] = {}
        for s, entries in tables.items():
            self.roles[s] = behavior_roles(entries, self.openers[s])
            cor, cor_p, wrong_p = [], [], []
            for e in entries:
                if self.context_role(s, e.history) not in ("opener", "prompt"):
                    continue  # the child's answers are those to the S^D and prompts
                role = self.roles[s].get(e.behavior, "prompt")
                g = group(e)
                if role == "consequence":
                    if kinds[s] == "motion":
                        rel = _body_relative(e.child.joints, e.child.rate_hz)
                        act = active_part(rel, reach=_ACTIVE_FOREARMS)
                        cor.append((g, _with_mirror(rel), act, _rest_cost(act)))
                    cor_p += [(g, v) for _, v in e.child.phrases]
                elif role == "opener":
                    wrong_p += [(g, v) for _, v in e.child.phrases]
            self._correct[s] = cor
            self._correct_phrases[s] = cor_p
            self._wrong_phrases[s] = wrong_p
            if kinds[s] == "motion":
                self._modelled[s] = [
                    (t, _rest_cost(t)) for t in _modelled_gestures(model, s, self.roles[s])
                ]
        # The wizard's give-up point: the prompts a trial had when it ended without a
        # consequence (most often), pooled over skills; None if no trial was given up.
        given_up = [
            sum(self.roles[s].get(b) == "prompt" for b in e.history)
            for s, entries in tables.items()
            for e in entries
            if e.behavior == END and self.roles[s].get(e.history[-1]) != "consequence"
        ]
        self.give_up_prompts = max(set(given_up), key=given_up.count) if given_up else None
        self.examples: dict[str, list[_RoleExample]] = {"motion": [], "verbal": []}
        self._features_of: dict[str, np.ndarray] = {}
        for s, entries in tables.items():
            for e in entries:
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
                float(roles.get(last) == "prompt"),  # _AFTER_PROMPT
                float(roles.get(last) == "consequence"),  # _AFTER_CONSEQUENCE
                float(min(history.count(last), 3)) / 3.0,  # _REPEATS
                float(min(n_prompts, 4)) / 4.0,
                float(self.give_up_prompts is not None and n_prompts >= self.give_up_prompts),
            ]
        )

    # -- what the child did, relative to the skill

    def features(self, skill: int, child: ChildState, *, exclude: Any = None) -> np.ndarray:
        spoke = float(bool(child.phrases))
        if self.kinds[skill] == "motion":
            rel = _body_relative(child.joints, child.rate_hz)
            travel = hand_reach(rel)
            moved = min(float(travel.max()) / 2.0, 1.0) if len(travel) else 0.0
            act = active_part(rel, reach=_ACTIVE_FOREARMS)
            views = _with_mirror(rel)
            cor = [(r, a, ar) for g, r, a, ar in self._correct.get(skill, []) if g != exclude]
            # Both ways: the child's motion holds a rewarded answer, and a rewarded answer's
            # window holds the child's active motion (a longer motion than the answer misses).
            to_cor = max((_gesture_similarity(a, views, ar) for _, a, ar in cor), default=0.0)
            act_rest = _rest_cost(act)
            from_cor = (
                max((_gesture_similarity(act, r, act_rest) for r, _, _ in cor), default=0.0)
                if act is not None
                else 0.0
            )
            to_model = max(
                (_gesture_similarity(t, views, tr) for t, tr in self._modelled.get(skill, [])),
                default=0.0,
            )
            return np.array([spoke, moved, to_cor, from_cor, to_model, _still_share(rel)])
        f = np.zeros(5)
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
            f[4] = f[1] - f[2]  # the margin: nearer the rewarded or the wrong answers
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
        ``examples[kind]``, distance).

        A weighted KNN over the features and the context (:data:`_CONTEXT_WEIGHT`). For skills
        answered by moving, after the S^D or a prompt, the vote is split in two: whether the
        answer was right (a consequence follows) is read from the features alone, over the
        examples of every response context; what the wizard did about a wrong or missing answer
        (the S^D again, a prompt, ``End``) from the features and the context, over those
        examples only. A wrong gesture then counts as wrong after two prompts too, where few
        examples share the context and the joint vote fell back to right answers from nearby
        contexts (DEVELOPERS.md; answers in words keep the joint vote, which did better there).
        Where the answer decides, a child who spoke has the S^D again against a prompt read
        from the features alone too, over the examples of children who spoke.
        """
        feats, ctx, labels, groups = self._packed[self.kinds[skill]]
        uniform = np.full(len(ROLES), 1.0 / len(ROLES))
        if len(labels) == 0:
            return uniform, []
        d_features = np.sqrt(((feats - features) ** 2).sum(axis=1))
        d_context = _CONTEXT_WEIGHT * np.abs(ctx - context).sum(axis=1)
        usable = np.ones(len(labels), dtype=bool)
        if exclude is not None:
            usable = np.array([g != exclude for g in groups], dtype=bool)
        if self.kinds[skill] != "motion" or context[_AFTER_CONSEQUENCE] != 0.0:
            w, voters = _weighted_vote(np.where(usable, d_features + d_context, np.inf), labels)
            return (w / w.sum(), voters) if voters else (uniform, [])
        cons = _ROLE_INDEX["consequence"]
        answers = usable & (ctx[:, _AFTER_CONSEQUENCE] == 0.0)  # after the S^D or a prompt
        right, right_voters = _weighted_vote(np.where(answers, d_features, np.inf), labels)
        if not right_voters:
            return uniform, []
        p_right = float(right[cons] / right.sum())
        other, other_voters = _weighted_vote(
            np.where(answers & (labels != cons), d_features + d_context, np.inf), labels
        )
        if other.sum() > 0:
            probs = (1.0 - p_right) * other / other.sum()
        else:
            probs = np.full(len(ROLES), (1.0 - p_right) / (len(ROLES) - 1))
        probs[cons] = p_right
        if features[0] > 0.5 and _answer_decides(context[None, :])[0]:
            # A child who spoke (a refusal in words, or words with a gesture): a wrong answer
            # or none is read from the features alone, against children who spoke too. The
            # few refusals demonstrated sit in other contexts than the many silent children
            # of the same one, who outvoted them in the joint vote.
            op, pr = _ROLE_INDEX["opener"], _ROLE_INDEX["prompt"]
            spoke = answers & np.isin(labels, (op, pr)) & _answer_decides(ctx) & (feats[:, 0] > 0.5)
            split, split_voters = _weighted_vote(np.where(spoke, d_features, np.inf), labels)
            if split[op] + split[pr] > 0:
                either = probs[op] + probs[pr]
                probs[op], probs[pr] = either * split[[op, pr]] / (split[op] + split[pr])
                other_voters = other_voters + split_voters
        nearest: dict[int, float] = {}
        for o, dist in right_voters + other_voters:
            nearest[o] = min(dist, nearest.get(o, np.inf))
        return probs, sorted(nearest.items(), key=lambda x: x[1])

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


def _answer_decides(contexts: np.ndarray) -> np.ndarray:
    """Per context row: the child's answer decides what the wizard does next (after a prompt,
    or after the S^D given once; after an error correction's S^D the prompt follows anyway)."""
    last_once = contexts[:, _REPEATS] <= 1.0 / 3.0 + 1e-9
    return (contexts[:, _AFTER_CONSEQUENCE] == 0.0) & (
        (contexts[:, _AFTER_PROMPT] == 1.0) | last_once
    )


def _weighted_vote(
    distances: np.ndarray, labels: np.ndarray
) -> tuple[np.ndarray, list[tuple[int, float]]]:
    """Per role, the summed 1 / (d + 0.05) of the :data:`_ROLE_K` nearest finite examples, and
    those examples (index, distance)."""
    order = [
        int(o) for o in np.argsort(distances, kind="stable")[:_ROLE_K] if np.isfinite(distances[o])
    ]
    w = np.zeros(len(ROLES))
    for o in order:
        w[labels[o]] += 1.0 / (float(distances[o]) + 0.05)
    return w, [(o, float(distances[o])) for o in order]


def _still_share(rel: np.ndarray) -> float:
    """How long the hands have been still at the window's end (since the last frame a hand was
    away from rest, or the whole window), as a share of :data:`_QUIET_S` (capped at 1)."""
    active = np.flatnonzero(hand_reach(rel) > _ACTIVE_FOREARMS)
    still = len(rel) - 1 - int(active[-1]) if len(active) else len(rel)
    return min(still / _GESTURE_HZ / _QUIET_S, 1.0)


def _with_mirror(rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A motion and the same motion made with the other hand (a child facing the robot may
    answer with either), made once for every template it is compared with."""
    return rel, np.ascontiguousarray(mirror_arms(rel))


def _rest_cost(template: np.ndarray | None) -> float:
    """What matching ``template`` costs a child who stays at rest: its frames' mean reach."""
    return 0.0 if template is None else float(np.linalg.norm(template, axis=1).mean())


def _gesture_similarity(
    template: np.ndarray | None, views: tuple[np.ndarray, np.ndarray], rest: float
) -> float:
    """Share of ``template`` the motion reproduces somewhere (``views``: the motion and its
    mirror, :func:`_with_mirror`): 1 - its subsequence-DTW cost over ``rest``
    (:func:`_rest_cost` of the template), floored at 0."""
    if template is None or len(views[0]) < 2:
        return 0.0
    cost = min(_subsequence_dtw(template, v) for v in views)
    return max(0.0, 1.0 - cost / max(rest, EPS))


def _modelled_gestures(model: BehaviorModel, skill: int, roles: dict[int, str]) -> list[np.ndarray]:
    """The robot's gestures in the skill's S^D and prompts (what the child is asked to do)."""
    found: list[tuple[int, np.ndarray]] = []
    for i in np.flatnonzero(model.skill_of_action == skill):
        if roles.get(int(model.behavior_of_action[i])) not in ("opener", "prompt"):
            continue
        a = model.actions[i]
        part = active_part(_body_relative(a.joints, a.rate_hz), reach=_ACTIVE_FOREARMS)
        if part is not None:
            found.append((len(part), part))
    found.sort(key=lambda x: -x[0])
    return [p for _, p in found[:_MAX_TEMPLATES]]
