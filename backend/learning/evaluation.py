"""The scripted evaluation of the spec ("Scripted evaluation"): the paper's Table I for any data.

:func:`evaluate` learns a behavior model from the training bundles (annotations ignored), or
takes a given one (for example a repaired model), scores its segmentation and clustering
against the training annotations, builds the KNN policy, and replays every test trial as the
live console would see it:

* the trial's skill is given: the learned skill that holds the most training actions of the
  trial's true skill label (a trial whose skill was never learned scores all its decisions
  wrong, and uncertain: no policy answered them);
* before every true robot action after the first (the S^D), and once more after the last,
  the policy gets the participant's joints and phrases from the start of the previous action
  to the earlier of the next action's start (the trial's end, for ``End``) and 6 s after the
  previous action's end, and the trial's earlier actions, each taken as the behavior of its
  nearest learned action within the skill;
* the model stays fixed (no online learning); after the last action the right answer is
  ``End``; a suggestion is right when the suggested behavior's majority true label (over its
  matched training actions) equals the true label of the action that followed.

Accuracy is split by certainty (as the policy reports it) and by the trial's response kind.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from backend.demonstrations.bundle import Demonstration, bundle_to_dict
from backend.learning.distance import ActionDistance
from backend.learning.executed import action_from_span
from backend.learning.metrics import (
    majority_labels,
    score_clustering,
    true_action_labels,
    true_actions,
)
from backend.learning.policy import KNNPolicy, PolicyParams
from backend.learning.recordings import (
    BehaviorModel,
    TrialRecording,
    prompted_actions,
    rewards_of_actions,
    trial_recordings,
)
from backend.learning.states import (
    END,
    PolicyInputError,
    PolicyState,
    child_state_from_trial,
    state_window_s,
)

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

END_LABEL = "End"
KINDS = ("gestural", "verbal")


class EvaluationInputError(ValueError):
    """Bundles that cannot be scored (no annotations, a model learned from other sessions, ...)."""


def bundle_sha256(demo: Demonstration) -> str:
    """SHA-256 of the bundle's canonical JSON (sorted keys, no whitespace, annotations included)."""
    doc = bundle_to_dict(demo)
    data = json.dumps(doc, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()
    return hashlib.sha256(data).hexdigest()


def check_annotated(demos: Sequence[Demonstration], role: str) -> None:
    """Refuse bundles that cannot be scored: none given, or without annotated trials and actions."""
    if not demos:
        raise EvaluationInputError(f"no {role} bundles given")
    for d in demos:
        ann = d.annotations
        if not ann or not ann.get("actions") or not ann.get("trials"):
            raise EvaluationInputError(
                f"{role} bundle {d.session.id!r} has no annotations (trials and actions): "
                "the scripted evaluation scores against ground truth, so only annotated "
                "(simulated or hand-labelled) bundles can be evaluated"
            )


# --------------------------------------------------------------------------- the oracle model


def annotated_model(demos: Sequence[Demonstration]) -> BehaviorModel:
    """The model a perfect segmentation and repair would give: the annotated actions and labels.

    Actions are the true spans (robot joints interpolated, the phrase that overlaps most);
    skill ids number the true skill labels, behavior ids the ``skill/behavior`` labels (both
    in sorted order). Used for the "repaired" condition and as a test oracle.
    """
    check_annotated(demos, "training")
    skills = sorted({str(t["skill"]) for d in demos for t in _annotations(d)["trials"]})
    labels = sorted(
        {f"{a['skill']}/{a['behavior']}" for d in demos for a in _annotations(d)["actions"]}
    )
    skill_id = {s: i for i, s in enumerate(skills)}
    behavior_id = {lab: i for i, lab in enumerate(labels)}
    actions, skill_of, behavior_of = [], [], []
    trial_skill: dict[tuple[str, int], int] = {}
    for d in demos:
        trials = trial_recordings(d)
        for t in _annotations(d)["trials"]:
            trial_skill[(d.session.id, int(t["index"]))] = skill_id[str(t["skill"])]
        for ta in true_actions(d):
            trial = _trial_of(trials, ta.start_s, ta.end_s)
            if trial is None:
                continue
            actions.append(action_from_span(trial, start_s=ta.start_s, end_s=ta.end_s))
            skill_of.append(skill_id[ta.skill])
            behavior_of.append(behavior_id[ta.label])
    names = {"skills": skills, "behaviors": labels}
    return BehaviorModel(
        actions, np.array(skill_of), np.array(behavior_of), trial_skill, params={"oracle": names}
    )


def _annotations(demo: Demonstration) -> dict[str, Any]:
    """The annotations of a bundle :func:`check_annotated` passed (so it has them)."""
    assert demo.annotations is not None
    return demo.annotations


def _trial_of(
    trials: Sequence[TrialRecording], start_s: float, end_s: float
) -> TrialRecording | None:
    """The trial holding the action's midpoint (actions never straddle a toggle in practice)."""
    mid = 0.5 * (start_s + end_s)
    for t in trials:
        if t.start_s <= mid < t.end_s:
            return t
    return trials[-1] if trials and mid >= trials[-1].start_s else None


def fit_distance(
    model: BehaviorModel, *, embedder: Any, distance: ActionDistance | None = None
) -> ActionDistance:
    """D_a fitted (unit-median scales) on a model's own actions, for a model given without one."""
    metric = distance or ActionDistance()
    texts = sorted({a.phrase for a in model.actions if a.phrase})
    # Keyed by str | None: a silent action's phrase (None) looks up no embedding.
    vecs: dict[str | None, np.ndarray] = (
        dict(zip(texts, embedder.embed(texts), strict=True)) if texts else {}
    )
    return metric.fit(
        metric.prepare(
            [a.joints for a in model.actions], [vecs.get(a.phrase) for a in model.actions]
        )
    )


# --------------------------------------------------------------------------- scoring


class _Tally:
    def __init__(self) -> None:
        self.cells: dict[tuple[str, str], list[bool]] = {}

    def add(self, kind: str | None, certain: bool, right: bool) -> None:
        for k in ("all", kind):
            if k is None:
                continue
            for c in ("all", "certain" if certain else "uncertain"):
                self.cells.setdefault((k, c), []).append(right)

    def block(self) -> dict[str, dict[str, dict[str, Any]]]:
        out: dict[str, dict[str, dict[str, Any]]] = {}
        for k in ("all", *KINDS):
            out[k] = {}
            for c in ("all", "certain", "uncertain"):
                v = self.cells.get((k, c), [])
                out[k][c] = {"accuracy": float(np.mean(v)) if v else None, "n": len(v)}
        return out


def _label(behavior: int, majority: dict[int, str]) -> str | None:
    return END_LABEL if behavior == END else majority.get(behavior)


def evaluate(
    *,
    train: Sequence[Demonstration],
    test: Sequence[Demonstration],
    learning_params: Any = None,
    policy_params: PolicyParams | dict | None = None,
    embedder: Any = None,
    model: BehaviorModel | None = None,
    model_version: str | int | None = None,
    distance: ActionDistance | None = None,
    decisions: Callable[[dict], None] | None = None,
    progress: Callable[[str, float], None] | None = None,
) -> dict:
    """Learn (or take) a model, build the policy, replay the test trials; the spec's JSON object.

    Parameters
    ----------
    train, test:
        Annotated demonstrations; the model is learned from ``train`` (annotations ignored)
        and the policy scored on ``test``.
    learning_params:
        ``pipeline.LearningParams`` for learning (ignored when ``model`` is given).
    policy_params:
        :class:`PolicyParams` (or its dict), e.g. ``PolicyParams(preset="paper", k=1)``.
    embedder:
        Phrase embedder (default: a new :class:`~backend.learning.embedding.PhraseEmbedder`).
    model, model_version:
        Score this model (for example a repaired version) instead of learning one; its actions
        must come from the ``train`` sessions. ``model_version`` goes into ``provenance``.
    distance:
        The D_a to use with a given ``model`` (default: the one stored in ``model.params``,
        else one fitted on the model's actions).
    decisions:
        Called with one JSON-ready dict per scored decision (for ``--decisions FILE``).
    progress:
        Called with ``(stage, fraction done)``.

    Raises
    ------
    EvaluationInputError
        When a bundle has no annotations or ``model`` was learned from other sessions.
    """
    t_start = time.perf_counter()
    check_annotated(train, "training")
    check_annotated(test, "test")
    report = progress or (lambda stage, frac: None)
    params = (
        policy_params
        if isinstance(policy_params, PolicyParams)
        else PolicyParams.from_dict(policy_params)
    )
    if embedder is None:
        from backend.learning.embedding import PhraseEmbedder

        embedder = PhraseEmbedder()
    train_trials = [t for d in train for t in trial_recordings(d)]
    timing: dict[str, float] = {}

    if model is None:
        from backend.learning.pipeline import learn_behavior_model

        report("learning", 0.0)
        learned = learn_behavior_model(
            train_trials,
            params=learning_params,
            embedder=embedder,
            progress=lambda stage, frac: report(f"learning: {stage}", 0.6 * frac),
        )
        model, distance = learned.model, learned.distance
        timing.update({k: float(v) for k, v in learned.timing_s.items() if k != "total"})
        warnings = list(getattr(learned, "warnings", []))
    else:
        sessions = {d.session.id for d in train}
        foreign = sorted({a.session_id for a in model.actions} - sessions)
        if foreign:
            raise EvaluationInputError(
                f"the model's actions come from sessions not among the training bundles: {', '.join(foreign[:5])}"
            )
        t0 = time.perf_counter()
        if distance is None and "distance" in model.params:
            # A stored model carries its fitted metric: score it with the same D_a.
            distance = ActionDistance.from_dict(model.params["distance"])
        if distance is None or not hasattr(distance, "gesture_scale_"):
            distance = fit_distance(model, embedder=embedder, distance=distance)
        timing["distances"] = time.perf_counter() - t0
        warnings = []

    report("policy", 0.6)
    t0 = time.perf_counter()
    policy = KNNPolicy().fit(
        model, train_trials, distance=distance, embedder=embedder, params=params
    )
    timing["policy"] = time.perf_counter() - t0
    timing["total"] = time.perf_counter() - t_start

    scores = score_clustering(train, model)
    labels = true_action_labels(train, model)
    majority = majority_labels(model, labels)
    majority_skill = _skill_of_label(model, labels)

    report("replay", 0.7)
    t0 = time.perf_counter()
    tally = _Tally()
    matcher = policy.executed_action_matcher()
    n_test = len(test)
    for n, demo in enumerate(test):
        _replay(demo, policy, matcher, majority, majority_skill, embedder, tally, decisions)
        report("replay", 0.7 + 0.3 * (n + 1) / n_test)
    timing["replay"] = time.perf_counter() - t0

    out: dict[str, Any] = {
        "segmentation": scores["segmentation"],
        "skills": scores["skills"],
        "behaviors": scores["behaviors"],
        "policy": tally.block(),
        "timing_s": timing,
        "calibration": policy.calibration_,
        "provenance": {
            "preset": params.preset,
            "policy_params": params.to_dict(),
            "learning_params": model.params.get("learning") or _params_dict(learning_params),
            "model_version": model_version
            if model_version is not None
            else model.params.get("version"),
            "threshold": policy.threshold_,
            "train": [{"session": d.session.id, "sha256": bundle_sha256(d)} for d in train],
            "test": [{"session": d.session.id, "sha256": bundle_sha256(d)} for d in test],
        },
    }
    if warnings:
        out["warnings"] = warnings
    return out


def _params_dict(params: Any) -> dict | None:
    if params is None:
        return None
    if hasattr(params, "to_dict"):
        return params.to_dict()
    from dataclasses import asdict, is_dataclass

    # is_dataclass() also passes a dataclass type, which asdict() refuses (as it always has).
    return asdict(cast("DataclassInstance", params)) if is_dataclass(params) else dict(params)


def _skill_of_label(model: BehaviorModel, labels: Sequence[str | None]) -> dict[str, int]:
    """True skill label -> the learned skill holding most of its training actions."""
    counts: dict[str, dict[int, int]] = {}
    for s, lab in zip(model.skill_of_action.tolist(), labels, strict=True):
        if lab is None or s < 0:
            continue
        c = counts.setdefault(lab.split("/", 1)[0], {})
        c[s] = c.get(s, 0) + 1
    return {lab: min(c.items(), key=lambda kv: (-kv[1], kv[0]))[0] for lab, c in counts.items()}


def _replay(
    demo: Demonstration,
    policy: KNNPolicy,
    matcher: Any,
    majority: dict[int, str],
    skill_of_label: dict[str, int],
    embedder: Any,
    tally: _Tally,
    sink: Callable[[dict], None] | None,
) -> None:
    ann = demo.annotations or {}
    trials = trial_recordings(demo)
    matcher.add_sessions(trials)  # the robot's body frame of this session (robot joints only)
    by_index = {t.trial_index: t for t in trials}
    info = {int(t["index"]): t for t in ann.get("trials", [])}
    acts: dict[int, list] = {}
    for ta in true_actions(demo):
        trial = _trial_of(trials, ta.start_s, ta.end_s)
        if trial is not None:
            acts.setdefault(trial.trial_index, []).append(ta)
    texts = sorted(
        {p.text for t in trials for p in t.child_phrases} | {p.text for p in demo.robot_phrases}
    )
    emb = dict(zip(texts, embedder.embed(texts), strict=True)) if texts else {}
    window = policy.params_.response_window_s
    for index, true in sorted(acts.items()):
        trial = by_index[index]
        meta = info.get(index, {})
        label = str(meta.get("skill", true[0].skill))
        kind = meta.get("response")
        skill = skill_of_label.get(label)
        history: list[int] = []
        pressed = prompted_actions(trial, true)  # the wizard's buttons, per action
        rewarded = rewards_of_actions(trial, true)
        expected: int | None = None  # what the policy suggested for the action now read
        for t in range(1, len(true) + 1):
            prev = true[t - 1]
            nxt_start = true[t].start_s if t < len(true) else trial.end_s
            truth = true[t].label if t < len(true) else END_LABEL
            start, end = state_window_s(
                previous_start_s=prev.start_s,
                previous_end_s=prev.end_s,
                next_start_s=nxt_start,
                response_window_s=window,
            )
            record: dict[str, Any] = {
                "session": demo.session.id,
                "participant": demo.session.participant,
                "trial": index,
                "skill_label": label,
                "response": kind,
                "step": t,
                "window_s": [round(start, 3), round(end, 3)],
                "truth": truth,
            }
            if skill is None:
                # The trial's skill was never learned: nothing to suggest from, scored wrong.
                tally.add(kind, False, False)
                record |= {"skill": None, "suggestion": None, "certain": False, "correct": False}
            else:
                executed = action_from_span(trial, start_s=prev.start_s, end_s=prev.end_s)
                history.append(
                    matcher.behavior_of(
                        skill,
                        executed,
                        emb.get(executed.phrase) if executed.phrase else None,
                        opens_trial=t == 1,
                        prompted=pressed[t - 1],
                        reward=rewarded[t - 1],
                        expected=expected,
                    )
                )
                expected = None
                child = child_state_from_trial(trial, start_s=start, end_s=end, embeddings=emb)
                record["child"] = child.to_dict()
                try:
                    s = policy.suggest(
                        PolicyState(skill=skill, history=tuple(history), child=child)
                    )
                except PolicyInputError as exc:
                    tally.add(kind, False, False)
                    record |= {
                        "skill": skill,
                        "suggestion": None,
                        "certain": False,
                        "correct": False,
                        "error": str(exc),
                    }
                else:
                    expected = s.behavior
                    right = _label(s.behavior, majority) == truth
                    tally.add(kind, s.certain, right)
                    record |= {
                        "skill": skill,
                        "history": [majority.get(b, b) for b in history],
                        "suggestion": _label(s.behavior, majority) or s.behavior,
                        "suggested_behavior": "End" if s.behavior == END else s.behavior,
                        "certain": s.certain,
                        "distance": s.distance,
                        "threshold": s.threshold,
                        "history_match": s.history_match,
                        "neighbors": [n.to_dict() for n in s.neighbors],
                        "response_evidence": s.response,
                        "correct": right,
                    }
            if sink is not None:
                sink(record)


# --------------------------------------------------------------------------- Table I


def _pct(cell: dict[str, Any]) -> str:
    return "   -  " if cell["accuracy"] is None else f"{100 * cell['accuracy']:5.1f}%"


def format_table(result: dict, *, title: str | None = None) -> str:
    """The paper's Table I (policy accuracy and instances by skill kind and certainty), plus
    the segmentation and clustering lines, as plain text."""
    pol = result["policy"]
    lines = [title] if title else []
    seg, sk, bh = result["segmentation"], result["skills"], result["behaviors"]
    lines.append(
        f"segmentation  P {seg['precision']:.3f}  R {seg['recall']:.3f}  F1 {seg['f1']:.3f}  "
        f"({seg['found_actions']} found / {seg['true_actions']} true)"
    )
    lines.append(
        f"skills        acc {sk['accuracy']:.3f}  ARI {sk['ari']:.3f}  ({sk['clusters']} clusters / {sk['true_labels']} labels)"
    )
    lines.append(
        f"behaviors     acc {bh['accuracy']:.3f}  ARI {bh['ari']:.3f}  ({bh['clusters']} clusters / {bh['true_labels']} labels)"
    )
    lines.append("Target skills  Prediction   Accuracy   # of Instances")
    for kind, name in (("all", "All"), ("gestural", "Gestural"), ("verbal", "Verbal")):
        for c, cname in (("all", "All"), ("certain", "Certain"), ("uncertain", "Uncertain")):
            cell = pol[kind][c]
            lines.append(
                f"{name if c == 'all' else '':<14} {cname:<11}  {_pct(cell):>7}   {cell['n']:>6}"
            )
    return "\n".join(lines)


def format_tables_side_by_side(results: dict[str, dict]) -> str:
    """Several policy blocks (e.g. ``{"paper": ..., "default": ...}``) as one Table I."""
    names = list(results)
    head = "Target skills  Prediction  " + "".join(f"{n[:22]:>24} {'n':>5}" for n in names)
    lines = [head]
    for kind, kname in (("all", "All"), ("gestural", "Gestural"), ("verbal", "Verbal")):
        for c, cname in (("all", "All"), ("certain", "Certain"), ("uncertain", "Uncertain")):
            row = f"{kname if c == 'all' else '':<14} {cname:<11} "
            for n in names:
                cell = results[n]["policy"][kind][c]
                row += f"{_pct(cell):>24} {cell['n']:>5}"
            lines.append(row)
    return "\n".join(lines)
