"""The scripted evaluation: the spec's JSON object, the replay, provenance and refusals."""

from __future__ import annotations

import copy
import dataclasses
import json
from typing import Any

import numpy as np
import pytest

from backend.demonstrations.bundle import Demonstration
from backend.learning.evaluation import (
    EvaluationInputError,
    annotated_model,
    bundle_sha256,
    evaluate,
    format_table,
)
from backend.learning.metrics import true_actions
from backend.learning.policy import PolicyParams
from backend.learning.recordings import BehaviorModel
from tests.learning_fixtures import word_by_word
from tests.policy_fixtures import *  # noqa: F403

CELLS = ("all", "certain", "uncertain")
KINDS = ("all", "gestural", "verbal")


@pytest.fixture(scope="module")
def oracle_run(train_demos, test_demos, oracle, embedder) -> tuple[dict, list[dict]]:
    records: list[dict] = []
    result = evaluate(
        train=train_demos,
        test=test_demos,
        model=oracle,
        model_version="oracle-1",
        embedder=embedder,
        decisions=records.append,
    )
    return result, records


def test_result_has_the_spec_shape(oracle_run) -> None:
    result, _ = oracle_run
    assert set(result["segmentation"]) == {
        "precision",
        "recall",
        "f1",
        "true_actions",
        "found_actions",
    }
    assert set(result["skills"]) == {"accuracy", "ari", "clusters", "true_labels"}
    assert set(result["behaviors"]) == {"accuracy", "ari", "clusters", "true_labels"}
    # The oracle is the annotation itself: perfect segmentation and clustering.
    assert result["segmentation"]["f1"] == pytest.approx(1.0)
    assert result["skills"]["accuracy"] == pytest.approx(1.0)
    assert result["behaviors"]["accuracy"] == pytest.approx(1.0)
    pol = result["policy"]
    assert set(pol) == set(KINDS)
    for kind in KINDS:
        assert set(pol[kind]) == set(CELLS)
        assert pol[kind]["all"]["n"] == pol[kind]["certain"]["n"] + pol[kind]["uncertain"]["n"]
        for c in CELLS:
            cell = pol[kind][c]
            assert set(cell) == {"accuracy", "n"}
            assert (cell["accuracy"] is None) == (cell["n"] == 0)
    assert pol["all"]["all"]["n"] == pol["gestural"]["all"]["n"] + pol["verbal"]["all"]["n"]
    assert result["timing_s"]["total"] > 0
    json.dumps(result, allow_nan=False)  # plain JSON, as --json prints it


def test_every_test_action_after_the_first_and_end_is_scored(oracle_run, test_demos) -> None:
    result, records = oracle_run
    # A trial with m true actions gives m decisions (m - 1 actions after the S^D, plus End).
    n_true = sum(len(true_actions(d)) for d in test_demos)
    assert result["policy"]["all"]["all"]["n"] == n_true == len(records)
    ends = [r for r in records if r["truth"] == "End"]
    assert len(ends) == sum(len(d.annotations["trials"]) for d in test_demos)
    for r in records:
        assert {"session", "trial", "window_s", "truth", "suggestion", "certain", "correct"} <= set(
            r
        )
        start, end = r["window_s"]
        assert end >= start
    right = np.mean([r["correct"] for r in records])
    assert right == pytest.approx(result["policy"]["all"]["all"]["accuracy"])
    certain = [r["correct"] for r in records if r["certain"]]
    assert len(certain) == result["policy"]["all"]["certain"]["n"]


def test_response_steps_carry_the_pooled_evidence(oracle_run) -> None:
    # For error analysis: after the S^D or a prompt, the decision line holds what the pooled
    # response vote read from the child and how it voted.
    _, records = oracle_run
    steps = [r for r in records if r.get("response_evidence")]
    assert steps and {r["response_evidence"]["after"] for r in steps} >= {"opener"}
    for r in steps:
        roles = r["response_evidence"]["roles"]
        assert abs(sum(roles.values()) - 1.0) < 1e-3
        assert r["response_evidence"]["features"] and r["response_evidence"]["examples"]
    json.dumps(steps, allow_nan=False)


def test_state_windows_follow_the_spec(oracle_run, test_demos) -> None:
    _, records = oracle_run
    demo = test_demos[0]
    acts = true_actions(demo)
    first = [r for r in records if r["session"] == demo.session.id and r["trial"] == 0]
    trial_acts = [a for a in acts if a.start_s < demo.trials()[1].start_s]
    for r, prev, nxt in zip(first, trial_acts, [*trial_acts[1:], None], strict=True):
        end = demo.trials()[0].end_s if nxt is None else nxt.start_s
        assert r["window_s"][0] == pytest.approx(prev.start_s, abs=1e-3)
        assert r["window_s"][1] == pytest.approx(min(end, prev.end_s + 6.0), abs=1e-3)


def test_a_childs_words_reported_one_by_one_are_read_as_the_utterance(
    oracle_run, train_demos, test_demos, oracle, embedder
) -> None:
    # A word-level recogniser's "i", "am", "sad" (0.1 s apart) is one utterance: the states
    # read it as "i am sad", not as the mean of three words' meanings (seed 0, P04 held out:
    # policy 0.846 before joining, 0.872 as recognised and now).
    _, records = oracle_run
    demo = test_demos[0]
    words = dataclasses.replace(demo, child_phrases=word_by_word(demo.child_phrases, gap_s=0.1))
    assert len(words.child_phrases) > len(demo.child_phrases)
    cut: list[dict] = []
    evaluate(train=train_demos, test=[words], model=oracle, embedder=embedder, decisions=cut.append)
    whole = [r for r in records if r["session"] == demo.session.id]
    keys = ("trial", "window_s", "suggestion", "certain", "distance")
    assert [[r.get(k) for k in keys] for r in cut] == [[r.get(k) for k in keys] for r in whole]


def test_oracle_policy_is_accurate_and_its_certainty_means_something(oracle_run) -> None:
    result, _ = oracle_run
    pol = result["policy"]["all"]
    # Held-out participant, perfect clusters: the policy must be well above chance (4-5
    # behaviors per skill) and its certain answers must be the more reliable ones.
    assert pol["all"]["accuracy"] >= 0.7
    assert pol["certain"]["n"] >= pol["all"]["n"] / 3
    assert pol["certain"]["accuracy"] > pol["uncertain"]["accuracy"]


def test_provenance_names_params_and_input_hashes(oracle_run, train_demos, test_demos) -> None:
    result, _ = oracle_run
    prov = result["provenance"]
    assert prov["preset"] == "default" and prov["model_version"] == "oracle-1"
    assert prov["policy_params"] == PolicyParams().to_dict()
    assert [t["sha256"] for t in prov["test"]] == [bundle_sha256(d) for d in test_demos]
    assert len({t["sha256"] for t in prov["train"]}) == len(train_demos)
    changed = copy.deepcopy(test_demos[0])
    changed.child_phrases[0] = type(changed.child_phrases[0])(0.0, 0.1, "changed")
    assert bundle_sha256(changed) != bundle_sha256(test_demos[0])


def test_paper_preset_and_overrides_are_applied(train_demos, test_demos, oracle, embedder) -> None:
    result = evaluate(
        train=train_demos,
        test=test_demos[:1],
        model=oracle,
        embedder=embedder,
        policy_params={"preset": "paper", "threshold": 0.0},
    )
    prov = result["provenance"]
    assert prov["preset"] == "paper" and prov["policy_params"]["k"] == 1
    assert prov["threshold"] == 0.0
    assert (
        result["policy"]["all"]["certain"]["n"] == 0
    )  # nothing is within distance 0 of a held-out state
    table = format_table(result)
    for word in ("Gestural", "Verbal", "Certain", "Uncertain", "segmentation"):
        assert word in table


def test_unlearned_skills_score_wrong(train_demos, test_demos, embedder) -> None:
    # Drop one skill from training: its test trials cannot be answered and count as wrong.
    dropped = test_demos[0].annotations["trials"][0]["skill"]
    model = annotated_model(train_demos)
    names = model.params["oracle"]["skills"]
    keep = np.array([names[s] != dropped for s in model.skill_of_action])
    idx = np.flatnonzero(keep)
    pruned = BehaviorModel(
        [model.actions[i] for i in idx],
        model.skill_of_action[idx],
        model.behavior_of_action[idx],
        {k: s for k, s in model.trial_skill.items() if names[s] != dropped},
    )
    records: list[dict] = []
    evaluate(
        train=train_demos,
        test=test_demos,
        model=pruned,
        embedder=embedder,
        decisions=records.append,
    )
    lost = [r for r in records if r["skill_label"] == dropped]
    assert lost and all(not r["correct"] and not r["certain"] and r["skill"] is None for r in lost)


def test_bundles_without_annotations_are_refused(train_demos, test_demos, oracle) -> None:
    bare = Demonstration(**{**test_demos[0].__dict__, "annotations": None})
    with pytest.raises(
        EvaluationInputError, match=rf"test bundle '{bare.session.id}' has no annotations"
    ):
        evaluate(train=train_demos, test=[bare], model=oracle)
    with pytest.raises(EvaluationInputError, match=r"training bundle .* has no annotations"):
        evaluate(
            train=[
                *train_demos[:1],
                Demonstration(**{**train_demos[1].__dict__, "annotations": None}),
            ],
            test=test_demos,
            model=oracle,
        )
    with pytest.raises(EvaluationInputError, match="no test bundles"):
        evaluate(train=train_demos, test=[], model=oracle)


def test_a_model_from_other_sessions_is_refused(train_demos, test_demos, oracle) -> None:
    with pytest.raises(EvaluationInputError, match="sessions not among the training bundles"):
        evaluate(train=train_demos[:1], test=test_demos, model=oracle)


def test_each_executed_action_is_read_with_the_suggestion_made_for_it(
    train_demos, test_demos, oracle, embedder, monkeypatch
) -> None:
    # The history's reading of action t-1 may lean on what the policy suggested at step t-1
    # (PolicyParams.executed_expected_margin), never on anything later.
    from backend.learning.executed import ExecutedActionMatcher
    from backend.learning.states import END

    seen: list[int | None] = []
    read = ExecutedActionMatcher.behavior_of

    def spy(self: ExecutedActionMatcher, *args: Any, **kw: Any) -> int:
        seen.append(kw.get("expected"))
        return read(self, *args, **kw)

    monkeypatch.setattr(ExecutedActionMatcher, "behavior_of", spy)
    records: list[dict] = []
    evaluate(
        train=train_demos,
        test=test_demos,
        model=oracle,
        embedder=embedder,
        decisions=records.append,
    )
    assert len(seen) == len(records) > 20
    for rec, prev, expected in zip(records, [None, *records[:-1]], seen, strict=True):
        if rec["step"] == 1:
            assert expected is None  # the trial's opener: nothing was suggested for it
        else:
            b = prev["suggested_behavior"]
            assert expected == (END if b == "End" else b)
