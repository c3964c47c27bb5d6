"""Segmentation and clustering scores, exactly as the spec's "Scripted evaluation" defines them.

* A found action **matches** a true action when their spans overlap with IoU >= 0.5,
  one-to-one, best overlap first, within one session (:func:`match_actions`).
* Segmentation precision / recall / F1 count matches over the given bundles.
* Skill / behavior **accuracy**: the best one-to-one mapping of clusters to true labels
  (Hungarian assignment on the contingency table); the share of **all** true actions whose
  matched found action lies in the cluster mapped to the action's own label. Unmatched true
  actions and pruned actions count as wrong (:func:`clustering_accuracy`).
* **ARI** over the matched actions, pruned ones as singletons (:func:`adjusted_rand`).

Evaluation reads ``Demonstration.annotations``; learning never does.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np
from scipy.optimize import linear_sum_assignment
from sklearn.metrics import adjusted_rand_score

from backend.demonstrations.bundle import Demonstration
from backend.learning.recordings import PRUNED, BehaviorModel


def iou(a: tuple[float, float], b: tuple[float, float]) -> float:
    """Intersection over union of two time spans (0 when either is empty and they do not meet)."""
    inter = max(0.0, min(a[1], b[1]) - max(a[0], b[0]))
    union = max(a[1], b[1]) - min(a[0], b[0])
    return inter / union if union > 0 else float(a == b)


def match_actions(
    found: Sequence[tuple[float, float]],
    true: Sequence[tuple[float, float]],
    *,
    min_iou: float = 0.5,
) -> list[tuple[int, int]]:
    """One-to-one matches ``(found index, true index)`` with IoU >= ``min_iou``, best overlap first.

    Call it within one session (or trial): spans are compared by time only.
    """
    pairs = []
    for i, f in enumerate(found):
        for j, t in enumerate(true):
            # tuple(): a span given as a list must still equal its tuple twin in iou's tie case.
            v = iou(cast(tuple[float, float], tuple(f)), cast(tuple[float, float], tuple(t)))
            if v >= min_iou:
                pairs.append((v, i, j))
    # Best overlap first; ties broken by position so the result is deterministic.
    pairs.sort(key=lambda p: (-p[0], p[1], p[2]))
    used_f, used_t, out = set(), set(), []
    for _, i, j in pairs:
        if i not in used_f and j not in used_t:
            used_f.add(i)
            used_t.add(j)
            out.append((i, j))
    return sorted(out, key=lambda p: p[1])


@dataclass(frozen=True)
class TrueAction:
    """One annotated robot action of a demonstration."""

    session_id: str
    start_s: float
    end_s: float
    skill: str
    behavior: str

    @property
    def label(self) -> str:
        """The behavior label the spec scores: ``skill/behavior``."""
        return f"{self.skill}/{self.behavior}"


def true_actions(demo: Demonstration) -> list[TrueAction]:
    """The annotated robot actions of ``demo`` in time order (empty when it has no annotations)."""
    ann = demo.annotations or {}
    acts = [
        TrueAction(
            demo.session.id, float(a["start"]), float(a["end"]), str(a["skill"]), str(a["behavior"])
        )
        for a in ann.get("actions", [])
    ]
    return sorted(acts, key=lambda a: (a.start_s, a.end_s))


@dataclass
class ActionMatching:
    """True actions of some demonstrations matched to a model's learned actions.

    ``found_of_true[k]`` is the index into ``model.actions`` matched to ``true[k]`` (-1: none);
    ``n_found`` counts the model's actions from these demonstrations' sessions.
    """

    true: list[TrueAction]
    found_of_true: np.ndarray
    n_found: int

    @property
    def n_matched(self) -> int:
        return int((self.found_of_true >= 0).sum())


def match_model_actions(demos: Sequence[Demonstration], model: BehaviorModel) -> ActionMatching:
    """Match every annotated action of ``demos`` to the model's actions of the same session."""
    by_session: dict[str, list[int]] = {}
    for i, a in enumerate(model.actions):
        by_session.setdefault(a.session_id, []).append(i)
    true: list[TrueAction] = []
    found_of_true: list[int] = []
    n_found = 0
    for demo in demos:
        ts = true_actions(demo)
        idx = by_session.get(demo.session.id, [])
        n_found += len(idx)
        spans = [(model.actions[i].start_s, model.actions[i].end_s) for i in idx]
        m = dict((j, i) for i, j in match_actions(spans, [(t.start_s, t.end_s) for t in ts]))
        true.extend(ts)
        found_of_true.extend(idx[m[j]] if j in m else -1 for j in range(len(ts)))
    return ActionMatching(true, np.asarray(found_of_true, dtype=np.int64), n_found)


def clustering_accuracy(true_labels: Sequence[str], clusters: Sequence[int] | np.ndarray) -> float:
    """Share of all true actions whose cluster is the one mapped (one-to-one) to their label.

    ``clusters[k]`` is the cluster of true action ``k``'s matched found action, or a negative
    value (``PRUNED`` or -1) when it has none or was pruned: those count as wrong.
    """
    n = len(true_labels)
    if n == 0:
        return float("nan")
    ids = np.asarray(clusters, dtype=np.int64)
    ok = ids >= 0
    if not ok.any():
        return 0.0
    labels = sorted(set(true_labels))
    lab_idx = {lab: i for i, lab in enumerate(labels)}
    cl = sorted(set(ids[ok].tolist()))
    cl_idx = {c: i for i, c in enumerate(cl)}
    table = np.zeros((len(cl), len(labels)), dtype=np.int64)
    for lab, c in zip(true_labels, ids.tolist(), strict=True):
        if c >= 0:
            table[cl_idx[c], lab_idx[lab]] += 1
    rows, cols = linear_sum_assignment(table, maximize=True)
    return float(table[rows, cols].sum() / n)


def adjusted_rand(true_labels: Sequence[str], clusters: Sequence[int] | np.ndarray) -> float:
    """ARI over the given (matched) actions; negative clusters (pruned) become singletons."""
    ids = np.asarray(clusters, dtype=np.int64)
    if len(ids) == 0:
        return float("nan")
    out = ids.copy()
    dropped = np.flatnonzero(out < 0)
    out[dropped] = out.max(initial=0) + 1 + np.arange(len(dropped))
    return float(adjusted_rand_score(list(true_labels), out))


def _prf(n_match: int, n_found: int, n_true: int) -> dict:
    p = n_match / n_found if n_found else 0.0
    r = n_match / n_true if n_true else 0.0
    f = 2 * p * r / (p + r) if p + r else 0.0
    return {"precision": p, "recall": r, "f1": f, "true_actions": n_true, "found_actions": n_found}


def score_clustering(demos: Sequence[Demonstration], model: BehaviorModel) -> dict:
    """The spec's ``segmentation``, ``skills`` and ``behaviors`` blocks for ``model`` on ``demos``."""
    m = match_model_actions(demos, model)
    matched = m.found_of_true >= 0
    skill_of = np.where(matched, model.skill_of_action[np.maximum(m.found_of_true, 0)], -1)
    behavior_of = np.where(matched, model.behavior_of_action[np.maximum(m.found_of_true, 0)], -1)
    skills = [t.skill for t in m.true]
    labels = [t.label for t in m.true]
    sel = np.flatnonzero(matched)
    out = {"segmentation": _prf(m.n_matched, m.n_found, len(m.true))}
    out["skills"] = {
        "accuracy": clustering_accuracy(skills, skill_of),
        "ari": adjusted_rand([skills[k] for k in sel], skill_of[sel]),
        "clusters": len(model.skills()),
        "true_labels": len(set(skills)),
    }
    out["behaviors"] = {
        "accuracy": clustering_accuracy(labels, behavior_of),
        "ari": adjusted_rand([labels[k] for k in sel], behavior_of[sel]),
        "clusters": len(model.skill_of_behavior),
        "true_labels": len(set(labels)),
    }
    return out


def true_action_labels(demos: Sequence[Demonstration], model: BehaviorModel) -> list[str | None]:
    """Per learned action (index into ``model.actions``): the ``skill/behavior`` label of the true
    action it matches, or ``None`` when it matches none (a spurious or fragmented segment)."""
    m = match_model_actions(demos, model)
    out: list[str | None] = [None] * len(model.actions)
    for t, i in zip(m.true, m.found_of_true.tolist(), strict=True):
        if i >= 0:
            out[i] = t.label
    return out


def majority_labels(
    model: BehaviorModel, action_labels: Sequence[str | None], *, level: str = "behavior"
) -> dict[int, str]:
    """Per learned behavior (``level="behavior"``) or skill (``"skill"``): its majority true label
    over its matched actions (``skill/behavior``; for skills, the skill part). Clusters with no
    matched action are left out. Ties go to the label that sorts first."""
    ids = model.behavior_of_action if level == "behavior" else model.skill_of_action
    counts: dict[int, Counter] = {}
    for c, lab in zip(ids.tolist(), action_labels, strict=True):
        if c == PRUNED or lab is None:
            continue
        counts.setdefault(c, Counter())[lab if level == "behavior" else lab.split("/", 1)[0]] += 1
    return {c: min(cnt.items(), key=lambda kv: (-kv[1], kv[0]))[0] for c, cnt in counts.items()}
