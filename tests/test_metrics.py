"""The spec's matching and clustering metrics (Scripted evaluation)."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from backend.demonstrations.bundle import Demonstration, Event, JointStream, SessionInfo
from backend.learning.metrics import (
    adjusted_rand,
    clustering_accuracy,
    majority_labels,
    match_actions,
    score_clustering,
    true_action_labels,
)
from backend.learning.recordings import PRUNED, Action, BehaviorModel


def test_match_is_one_to_one_best_overlap_first_with_iou_threshold() -> None:
    true = [(0.0, 2.0), (2.0, 4.0)]
    # Found 0 overlaps true 0 (IoU 0.8) and true 1 a little; found 1 overlaps true 0 more weakly
    # (IoU 0.6) and true 1 not enough: best first gives f0-t0 only; f2 matches t1.
    found = [(0.0, 1.6), (0.2, 1.4), (2.2, 4.0)]
    assert match_actions(found, true) == [(0, 0), (2, 1)]
    assert match_actions([(0.0, 1.0)], [(0.0, 2.0)]) == [(0, 0)]  # IoU exactly 0.5 matches
    assert match_actions([(0.0, 0.9)], [(0.0, 2.0)]) == []
    assert match_actions([(0.0, 0.9)], [(0.0, 2.0)], min_iou=0.4) == [(0, 0)]


def test_accuracy_maps_clusters_one_to_one_and_counts_splits_and_drops_as_wrong() -> None:
    labels = ["a", "a", "a", "a", "b", "b"]
    assert clustering_accuracy(labels, [0, 0, 0, 0, 1, 1]) == 1.0
    assert clustering_accuracy(labels, [7, 7, 7, 7, 3, 3]) == 1.0  # ids are arbitrary
    # Splitting "a" in two costs its smaller half, as a merge would.
    assert clustering_accuracy(labels, [0, 0, 2, 2, 1, 1]) == pytest.approx(4 / 6)
    assert clustering_accuracy(labels, [0, 0, 0, 0, 0, 0]) == pytest.approx(4 / 6)
    # Unmatched (-1) and pruned true actions are wrong, and still count in the denominator.
    assert clustering_accuracy(labels, [0, 0, 0, -1, 1, PRUNED]) == pytest.approx(4 / 6)


def test_ari_treats_dropped_actions_as_singletons() -> None:
    labels = ["a", "a", "b", "b", "b"]
    got = adjusted_rand(labels, [0, 0, 1, 1, PRUNED])
    assert got == pytest.approx(adjusted_rand_score(labels, [0, 0, 1, 1, 9]))
    two_dropped = adjusted_rand(labels, [0, 0, 1, PRUNED, PRUNED])
    assert two_dropped == pytest.approx(adjusted_rand_score(labels, [0, 0, 1, 8, 9]))


def _demo(session_id: str, actions: list[tuple[float, float, str, str]]) -> Demonstration:
    return Demonstration(
        session=SessionInfo(session_id, "P1", "W1"),
        robot_joints=JointStream.empty(),
        child_joints=JointStream.empty(),
        robot_phrases=[],
        child_phrases=[],
        events=[Event(0.0, "trial_start")],
        annotations={
            "trials": [{"index": 0, "skill": actions[0][2], "response": "verbal"}],
            "actions": [
                {"start": s, "end": e, "skill": k, "behavior": b} for s, e, k, b in actions
            ],
        },
    )


def _action(session_id: str, start: float, end: float) -> Action:
    return Action(session_id, 0, start, end, None, np.zeros((0, 12)))


def test_score_clustering_blocks_follow_the_spec() -> None:
    demos = [
        _demo("S1", [(0, 2, "wh", "sd"), (3, 4, "wh", "praise"), (5, 6, "wh", "sd")]),
        _demo("S2", [(0, 2, "emo", "sd"), (3, 4, "emo", "praise")]),
    ]
    actions = [
        _action("S1", 0.1, 2.0),  # matches wh/sd
        _action("S1", 3.0, 4.1),  # matches wh/praise
        _action("S1", 5.0, 5.3),  # too short for IoU 0.5: wh/sd unmatched, this one spurious
        _action("S2", 0.0, 2.0),  # emo/sd
        _action("S2", 3.0, 4.0),  # emo/praise, pruned
    ]
    model = BehaviorModel(
        actions=actions,
        skill_of_action=[0, 0, 0, 1, PRUNED],
        behavior_of_action=[0, 1, 0, 2, PRUNED],
        trial_skill={("S1", 0): 0, ("S2", 0): 1},
    )
    out = score_clustering(demos, model)
    assert out["segmentation"] == {
        "precision": 4 / 5,
        "recall": 4 / 5,
        "f1": pytest.approx(0.8),
        "true_actions": 5,
        "found_actions": 5,
    }
    # Skills: 3 of 5 true actions right (wh x2, emo sd); unmatched and pruned are wrong.
    assert out["skills"]["accuracy"] == pytest.approx(3 / 5)
    assert out["skills"]["clusters"] == 2 and out["skills"]["true_labels"] == 2
    assert out["behaviors"]["accuracy"] == pytest.approx(3 / 5)
    assert out["behaviors"]["clusters"] == 3 and out["behaviors"]["true_labels"] == 4
    assert out["behaviors"]["ari"] == pytest.approx(
        adjusted_rand_score(["wh/sd", "wh/praise", "emo/sd", "emo/praise"], [0, 1, 2, 9])
    )
    assert set(out) == {"segmentation", "skills", "behaviors"}
    assert set(out["skills"]) == {"accuracy", "ari", "clusters", "true_labels"}

    labels = true_action_labels(demos, model)
    assert labels == ["wh/sd", "wh/praise", None, "emo/sd", "emo/praise"]
    assert majority_labels(model, labels) == {0: "wh/sd", 1: "wh/praise", 2: "emo/sd"}
    assert majority_labels(model, labels, level="skill") == {0: "wh", 1: "emo"}
