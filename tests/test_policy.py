"""The KNN policy: tables, look-up, certainty, online layer, bad input, performing behaviors."""

from __future__ import annotations

import dataclasses
import json
from collections import Counter

import numpy as np
import pytest

from backend.learning.executed import (
    ActionRotation,
    ExecutedActionMatcher,
    action_from_span,
    behavior_of_executed_action,
    typical_actions,
)
from backend.learning.metrics import majority_labels, true_action_labels, true_actions
from backend.learning.policy import KNNPolicy, PolicyParams
from backend.learning.recordings import Action, BehaviorModel, trial_recordings
from backend.learning.states import END, ChildState, PolicyInputError, PolicyState, TableEntry
from tests.learning_fixtures import make_trial
from tests.policy_fixtures import *  # noqa: F403


def _state_of(entry: TableEntry) -> PolicyState:
    return PolicyState(skill=entry.skill, history=entry.history, child=entry.child)


# --------------------------------------------------------------------------- parameters


def test_presets_resolve_and_round_trip() -> None:
    paper = PolicyParams(preset="paper")
    assert paper.k == 1 and paper.weighting == "uniform" and paper.modality_weights == "fixed"
    default = PolicyParams()
    assert default.preset == "default" and default.k >= 1
    assert PolicyParams.from_dict(paper.to_dict()) == paper
    assert PolicyParams(preset="paper", k=3).k == 3  # explicit values beat the preset
    with pytest.raises(ValueError, match="unknown policy parameters: kk"):
        PolicyParams.from_dict({"kk": 3})
    with pytest.raises(ValueError, match="unknown policy preset"):
        PolicyParams(preset="best")
    with pytest.raises(ValueError, match="k must be a positive integer"):
        PolicyParams(k=0)
    # A value of the wrong kind is refused by name ("False" would read as on).
    with pytest.raises(ValueError, match="role_model must be true or false, got 'False'"):
        PolicyParams.from_dict({"role_model": "False"})
    with pytest.raises(ValueError, match="policy parameter k must be an integer, got '3'"):
        PolicyParams.from_dict({"k": "3"})
    # The knobs that take a number or a word take only their own word.
    with pytest.raises(ValueError, match="history_penalty must be a non-negative number, 'auto'"):
        PolicyParams(history_penalty="0.5")
    with pytest.raises(ValueError, match="history_penalty must be a non-negative number"):
        PolicyParams(history_penalty=-1.0)
    with pytest.raises(ValueError, match="executed_gesture_weight must be a non-negative number"):
        PolicyParams(executed_gesture_weight="heavy")
    assert PolicyParams(history_penalty="auto").history_penalty == "auto"
    assert PolicyParams(executed_gesture_weight=None).executed_gesture_weight is None
    with pytest.raises(ValueError, match="modality_weights must be one of 'fixed', 'per_skill'"):
        PolicyParams(modality_weights="each")
    with pytest.raises(ValueError, match="gesture_weight must be at least 0"):
        PolicyParams(gesture_weight=-2.0)
    with pytest.raises(ValueError, match=r"min_certain_fraction must be in \[0, 1\]"):
        PolicyParams(min_certain_fraction=1.5)


# --------------------------------------------------------------------------- tables


def test_tables_hold_one_entry_per_action_after_the_first_plus_end(
    fitted_policy: KNNPolicy, oracle: BehaviorModel
) -> None:
    per_trial = Counter(a.trial_key for a in oracle.actions)
    for skill in fitted_policy.skills_:
        entries = fitted_policy.table(skill)
        trials = {k for k, s in oracle.trial_skill.items() if s == skill and per_trial[k]}
        # m actions give m - 1 behavior entries and one End entry.
        assert len(entries) == sum(per_trial[k] for k in trials)
        ends = [e for e in entries if e.behavior == END]
        assert len(ends) == len(trials)
        for e in ends:
            acts = oracle.actions_of_trial((e.session_id, e.trial_index))
            assert e.history == tuple(int(oracle.behavior_of_action[i]) for i in acts)
        assert all(len(e.history) >= 1 and e.source == "demonstration" for e in entries)


def test_a_demonstrated_state_gets_its_own_behavior_certainly(fitted_policy: KNNPolicy) -> None:
    skill = max(fitted_policy.skills_, key=lambda s: len(fitted_policy.table(s)))
    entries = fitted_policy.table(skill)
    for entry in entries[:6]:
        s = fitted_policy.suggest(_state_of(entry))
        # Its own entry is at distance 0 (it may tie with a different behavior's twin state).
        assert s.distance == pytest.approx(0.0, abs=1e-9)
        assert s.history_match == "full" and s.certain
        assert s.neighbors[0].distance == pytest.approx(0.0, abs=1e-9)
        own = [n for n in s.neighbors if n.entry_id == entry.entry_id]
        assert own, "the entry itself must be among the neighbors shown"
        assert own[0].session_id == entry.session_id and own[0].trial_index == entry.trial_index


def test_a_neighbors_evidence_is_the_same_every_time_it_is_shown(
    fitted_policy: KNNPolicy,
) -> None:
    skill = max(fitted_policy.skills_, key=lambda s: len(fitted_policy.table(s)))
    state = _state_of(fitted_policy.table(skill)[1])
    first = fitted_policy.suggest(state)
    shown = {n.entry_id: dict(n.joint_summary) for n in first.neighbors}
    for n in first.neighbors:  # what a caller does with one suggestion's evidence ...
        n.joint_summary["role"] = "scribbled"
    again = fitted_policy.suggest(state)  # ... never reaches the next suggestion's
    assert {n.entry_id: n.joint_summary for n in again.neighbors} == shown
    # and it is what the entry's own state and the fitted models say
    entries = {e.entry_id: e for e in fitted_policy.table(skill)}
    for n in again.neighbors:
        if n.entry_id in entries:
            summary = n.joint_summary
            assert {k: summary[k] for k in entries[n.entry_id].child.joint_summary()} == (
                entries[n.entry_id].child.joint_summary()
            )


def test_suggestion_lists_alternatives_of_the_skill_and_is_json(fitted_policy: KNNPolicy) -> None:
    skill = fitted_policy.skills_[0]
    entry = fitted_policy.table(skill)[0]
    s = fitted_policy.suggest(_state_of(entry))
    behaviors = set(fitted_policy.behaviors_of_skill_[skill])
    alts = [a.behavior for a in s.alternatives]
    assert s.behavior not in alts
    assert set(alts) | {s.behavior} == behaviors  # every other behavior of the skill, End included
    assert [a.rank for a in s.alternatives] == list(range(1, len(alts) + 1))
    ranked = [a for a in s.alternatives if a.distance is not None]
    keys = [({"full": 0, "softened": 1, "none": 2}[a.history_match], a.distance) for a in ranked]
    assert keys == sorted(keys)
    doc = json.loads(json.dumps(s.to_dict()))
    assert doc["threshold"] == pytest.approx(fitted_policy.threshold_, abs=1e-6)
    assert "End" in [a["behavior"] for a in doc["alternatives"]] + [doc["behavior"]]
    assert {
        "session_id",
        "trial_index",
        "start_s",
        "end_s",
        "phrases",
        "joint_summary",
        "behavior",
        "distance",
        "history_match",
    } <= set(doc["neighbors"][0])


def test_an_unseen_history_still_yields_a_suggestion(fitted_policy: KNNPolicy) -> None:
    skill = max(fitted_policy.skills_, key=lambda s: len(fitted_policy.table(s)))
    entries = fitted_policy.table(skill)
    seen = {e.history for e in entries}
    sd = entries[0].history[0]
    history = (sd,) * 7  # never demonstrated: the S^D seven times
    assert history not in seen
    far = ChildState(
        joints=entries[0].child.joints + 0.3, rate_hz=entries[0].child.rate_hz, phrases=()
    )
    asked = []
    for child in (entries[0].child, far):
        s = fitted_policy.suggest(PolicyState(skill=skill, history=history, child=child))
        asked.append(s)
        assert s.history_match in ("softened", "none")
        assert s.behavior in fitted_policy.behaviors_of_skill_[skill]
        if fitted_policy.params_.certain_history == "full":
            assert not s.certain  # the paper: a softened answer is never certain
        else:  # the default: the state distance alone decides, whatever the match
            assert s.certain == (s.distance <= fitted_policy.threshold_)
        # The nearest neighbor decided it; the others may match the history less well but
        # the child's response better (the response features), never fully.
        assert s.neighbors[0].history_match == s.history_match
        assert all(n.history_match != "full" for n in s.neighbors)
    # The demonstrated state itself is direct evidence, even on a softened history.
    assert asked[0].certain == (fitted_policy.params_.certain_history == "any")


def test_calibration_separates_right_from_wrong(fitted_policy: KNNPolicy) -> None:
    cal = fitted_policy.calibration_
    assert cal["method"].startswith("leave-one-")
    assert cal["n"] > 50
    assert fitted_policy.threshold_ == pytest.approx(cal["threshold"])
    # certain_fraction is reported to 4 decimals
    assert cal["certain_fraction"] >= fitted_policy.params_.min_certain_fraction - 1e-4
    assert cal["accuracy_certain"] > cal["accuracy_uncertain"]


def test_given_threshold_is_used(
    oracle: BehaviorModel, oracle_distance, train_trials, embedder
) -> None:
    p = KNNPolicy().fit(
        oracle,
        train_trials,
        distance=oracle_distance,
        embedder=embedder,
        params=PolicyParams(threshold=0.0),
    )
    assert p.threshold_ == 0.0 and p.calibration_["method"] == "given"
    e = next(e for e in p.table(p.skills_[0]) if e.child.phrases)
    # With threshold 0 even an exact match is certain only at distance 0, far states never.
    far = ChildState(joints=e.child.joints + 0.3, rate_hz=e.child.rate_hz, phrases=())
    assert not p.suggest(PolicyState(skill=e.skill, history=e.history, child=far)).certain


# --------------------------------------------------------------------------- bad input


def test_bad_input_is_refused_with_a_clear_error(fitted_policy: KNNPolicy) -> None:
    entry = fitted_policy.table(fitted_policy.skills_[0])[0]
    with pytest.raises(PolicyInputError, match="skill 999 is not in the model"):
        fitted_policy.suggest(PolicyState(skill=999, history=entry.history, child=entry.child))
    with pytest.raises(PolicyInputError, match="empty behavior history"):
        fitted_policy.suggest(PolicyState(skill=entry.skill, history=(), child=entry.child))
    with pytest.raises(PolicyInputError, match="not in the model"):
        fitted_policy.suggest(PolicyState(skill=entry.skill, history=(12345,), child=entry.child))
    with pytest.raises(PolicyInputError, match=r"shape \(frames, 12\)"):
        ChildState(joints=np.zeros((10, 11)), rate_hz=20.0)
    with pytest.raises(PolicyInputError, match="infinite"):
        ChildState(joints=np.full((3, 12), np.inf), rate_hz=20.0)
    with pytest.raises(PolicyInputError, match="rate_hz"):
        ChildState(joints=np.zeros((3, 12)), rate_hz=0.0)
    with pytest.raises(PolicyInputError, match="not numeric"):
        ChildState(joints=[["a"] * 12], rate_hz=20.0)
    with pytest.raises(PolicyInputError, match="dimensions"):
        bad = ChildState(joints=np.zeros((3, 12)), rate_hz=20.0, phrases=(("hi", np.ones(7)),))
        fitted_policy.suggest(PolicyState(skill=entry.skill, history=entry.history, child=bad))
    with pytest.raises(PolicyInputError, match="zero vector"):
        ChildState(joints=np.zeros((3, 12)), rate_hz=20.0, phrases=(("hi", np.zeros(384)),))


def test_lost_tracking_and_empty_windows_still_get_answers(fitted_policy: KNNPolicy) -> None:
    entry = fitted_policy.table(fitted_policy.skills_[0])[0]
    lost = ChildState(joints=np.full((40, 12), np.nan), rate_hz=20.0)
    empty = ChildState(joints=np.zeros((0, 12)), rate_hz=20.0, phrases=entry.child.phrases)
    for child in (lost, empty):
        s = fitted_policy.suggest(
            PolicyState(skill=entry.skill, history=entry.history, child=child)
        )
        assert s.behavior in fitted_policy.behaviors_of_skill_[entry.skill]
        assert np.isfinite(s.distance)


# --------------------------------------------------------------------------- online layer


def test_online_entries_are_used_listed_undone_and_folded(
    oracle: BehaviorModel, oracle_distance, train_trials, embedder
) -> None:
    policy = KNNPolicy().fit(oracle, train_trials, distance=oracle_distance, embedder=embedder)
    skill = policy.skills_[0]
    base = policy.table(skill)[0]
    novel = (base.history[0],) * 6  # a history no demonstration had: the S^D six times
    assert novel not in {e.history for e in policy.table(skill)}
    state = PolicyState(skill=skill, history=novel, child=base.child)
    before = policy.suggest(state)
    assert before.history_match != "full"
    taught = next(b for b in policy.behaviors_of_skill_[skill] if b != before.behavior)

    entry = policy.add_online_entry(
        state, taught, suggestion_id=before.suggestion_id, session_id="S-live", trial_index=4
    )
    assert (
        entry.source == "online"
        and entry.suggestion_id == before.suggestion_id
        and entry.created_at
    )
    assert policy.online_entries() == [entry]
    after = policy.suggest(state)
    assert (
        after.behavior == taught
        and after.history_match == "full"
        and after.distance == pytest.approx(0.0, abs=1e-9)
    )
    assert after.neighbors[0].source == "online" and after.neighbors[0].entry_id == entry.entry_id

    # Persisted and folded into the next version by refitting with it.
    restored = TableEntry.from_dict(json.loads(json.dumps(entry.to_dict(include_state=True))))
    assert restored.history == entry.history and restored.behavior == taught
    refit = KNNPolicy().fit(
        oracle, train_trials, distance=oracle_distance, embedder=embedder, extra_entries=[restored]
    )
    assert refit.suggest(state).behavior == taught

    assert policy.remove_online_entry(entry.entry_id) is entry
    assert policy.online_entries() == []
    again = policy.suggest(state)
    assert (again.behavior, again.history_match) == (before.behavior, before.history_match)
    with pytest.raises(PolicyInputError, match="no online entry"):
        policy.remove_online_entry(entry.entry_id)
    with pytest.raises(PolicyInputError, match="is not a behavior of skill"):
        policy.add_online_entry(state, 10**6)


# --------------------------------------------------------------------------- the pooled response role


def test_behavior_roles_follow_the_trial_structure(oracle: BehaviorModel) -> None:
    from tests.policy_fixtures import _policy

    policy = _policy("default")
    names = oracle.params["oracle"]["behaviors"]
    expected = {"sd": "opener", "prompt": "prompt"}  # praise and rewards: consequences
    for skill in policy.skills_:
        roles = policy._role_model.roles[skill]
        assert roles[END] == "End"
        for b in oracle.behaviors_of_skill(skill):
            label = names[b].split("/")[1]
            assert roles[b] == expected.get(label, "consequence"), (names[b], roles[b])


def test_pooling_the_response_decision_beats_each_skill_alone() -> None:
    from backend.learning.response import _CONTEXT_WEIGHT, _ROLE_K, ROLES
    from tests.policy_fixtures import _policy

    # Each skill holds a handful of response decisions (after its S^D or a prompt); all skills
    # together tell a right answer from a wrong one and from none far better, the decision of
    # every demonstration made with its participant left out (a new child).
    rm = _policy("default")._role_model
    for kind, examples in rm.examples.items():
        feats, ctx, labels, _ = rm._packed[kind]
        pooled, own = [], []
        for x in examples:
            p, voters = rm.probabilities(x.entry.skill, x.features, x.context, exclude=x.group)
            assert abs(p.sum() - 1.0) < 1e-9
            assert all(examples[o].group != x.group for o, _ in voters)
            pooled.append(ROLES[int(np.argmax(p))] == x.role)
            # The same vote among the skill's own demonstrations only.
            d = np.linalg.norm(feats - x.features, axis=1)
            d = d + _CONTEXT_WEIGHT * np.abs(ctx - x.context).sum(axis=1)
            same = [y.entry.skill == x.entry.skill and y.group != x.group for y in examples]
            d[~np.array(same)] = np.inf
            w = np.zeros(len(ROLES))
            for j in [j for j in np.argsort(d)[:_ROLE_K] if np.isfinite(d[j])]:
                w[labels[j]] += 1.0 / (d[j] + 0.05)
            own.append(w.any() and ROLES[int(np.argmax(w))] == x.role)
        assert len(examples) > 30
        assert np.mean(pooled) > np.mean(own) + 0.1, (kind, np.mean(pooled), np.mean(own))


def test_a_wrong_gesture_is_read_as_wrong_where_few_examples_share_its_context() -> None:
    from backend.learning.response import ROLES, RoleModel

    # Pooled examples after one prompt: right gestures (then a consequence) and wrong ones (the
    # S^D again). After two prompts only three right ones were demonstrated. A wrong gesture
    # there is as far from those as from the wrong ones a context away, so a vote over
    # features and context together took it for right; whether an answer is right is read from
    # the features alone.
    right = [0.0, 1.0, 0.9, 0.9, 0.8, 0.1]
    wrong = [0.0, 1.0, 0.25, 0.25, 0.2, 0.45]
    one_prompt = [1.0, 0.0, 1 / 3, 1 / 4, 0.0]
    two_prompts = [1.0, 0.0, 2 / 3, 2 / 4, 0.0]
    feats = np.array([right] * 10 + [wrong] * 10 + [right] * 3)
    ctx = np.array([one_prompt] * 20 + [two_prompts] * 3)
    labels = np.array([0] * 10 + [1] * 10 + [0] * 3)  # ROLES: consequence, opener
    rm = RoleModel.__new__(RoleModel)
    rm.kinds = {0: "motion"}
    rm._packed = {"motion": (feats, ctx, labels, [f"P{i % 4}" for i in range(len(labels))])}
    p, voters = rm.probabilities(0, np.array(wrong), np.array(two_prompts))
    assert ROLES[int(np.argmax(p))] == "opener" and p[0] < 0.2, p
    assert abs(p.sum() - 1.0) < 1e-9 and voters
    p, _ = rm.probabilities(0, np.array(right), np.array(two_prompts))
    assert ROLES[int(np.argmax(p))] == "consequence"
    # Leaving a participant out leaves out their examples from both votes.
    _, voters = rm.probabilities(0, np.array(wrong), np.array(two_prompts), exclude="P1")
    assert all(o % 4 != 1 for o, _ in voters)


def test_a_refusal_in_words_is_read_as_a_wrong_answer_in_a_context_it_was_not_seen_in() -> None:
    from backend.learning.response import ROLES, RoleModel

    # A gestural skill. After the S^D, children who sat still and silent were prompted; after a
    # prompt, two who refused in words ("no", hands still) got the S^D again. A refusal right
    # after the S^D is nearest the refusals by what the child did, but a context away, and the
    # silent children of its own context outnumber them: said and still is a wrong answer
    # wherever it comes, so a child who spoke is compared with the children who spoke.
    silent = [0.0, 0.02, 0.02, 0.0, 0.02, 1.0]
    refusal = [1.0, 0.02, 0.02, 0.0, 0.02, 1.0]
    after_sd = [0.0, 0.0, 1 / 3, 0.0, 0.0]
    after_prompt = [1.0, 0.0, 1 / 3, 1 / 4, 0.0]
    after_correction_sd = [0.0, 0.0, 2 / 3, 0.0, 0.0]  # the prompt follows whatever the child does
    feats = np.array([silent] * 12 + [refusal] * 2 + [refusal] * 5)
    ctx = np.array([after_sd] * 12 + [after_prompt] * 2 + [after_correction_sd] * 5)
    opener, prompt = ROLES.index("opener"), ROLES.index("prompt")
    labels = np.array([prompt] * 12 + [opener] * 2 + [prompt] * 5)
    rm = RoleModel.__new__(RoleModel)
    rm.kinds = {0: "motion"}
    rm._packed = {"motion": (feats, ctx, labels, [f"P{i % 4}" for i in range(len(labels))])}
    p, voters = rm.probabilities(0, np.array(refusal), np.array(after_sd))
    assert p[opener] > 0.8 and abs(p.sum() - 1.0) < 1e-9, p
    assert {int(labels[o]) for o, _ in voters} >= {opener, prompt}
    # A silent child is still read by the joint vote: no answer, a prompt.
    p, _ = rm.probabilities(0, np.array(silent), np.array(after_sd))
    assert ROLES[int(np.argmax(p))] == "prompt"
    # During an error correction's S^D the prompt comes next, refusal or not.
    p, _ = rm.probabilities(0, np.array(refusal), np.array(after_correction_sd))
    assert ROLES[int(np.argmax(p))] == "prompt"


def test_response_step_shows_the_pooled_evidence() -> None:
    from tests.policy_fixtures import _policy

    policy = _policy("default")
    rm = policy._role_model
    skill = next(s for s in policy.skills_ if rm.kinds[s] == "motion")
    entry = next(e for e in policy.table(skill) if len(e.history) == 1)
    s = policy.suggest(_state_of(entry))
    doc = json.loads(json.dumps(s.to_dict()))
    response = doc["response"]
    assert response["after"] == "opener"
    assert set(response["roles"]) == {"consequence", "opener", "prompt", "End"}
    assert abs(sum(response["roles"].values()) - 1.0) < 1e-3
    assert {"spoke", "moved", "rewarded_gesture_in_child"} <= set(response["features"])
    assert 0.0 <= response["features"]["still_for_s"] <= 3.0  # seconds, capped at _QUIET_S
    # Demonstrations of other skills vote too, each named so a therapist can open it.
    assert len({x["skill"] for x in response["examples"]}) >= 2
    assert all(
        {"entry_id", "session_id", "role", "distance"} <= set(x) for x in response["examples"]
    )
    # A spoken answer is read by how near it is to the skill's rewarded and wrong answers, and
    # by which of the two it is nearer (the margin means the same in every skill).
    verbal = next(s for s in policy.skills_ if rm.kinds[s] == "verbal")
    spoken = next(e for e in policy.table(verbal) if len(e.history) == 1 and e.child.phrases)
    f = policy.suggest(_state_of(spoken)).to_dict()["response"]["features"]
    assert f["spoke"] == 1.0
    assert f["answer_margin"] == pytest.approx(
        f["rewarded_answer_match"] - f["wrong_answer_match"], abs=2e-3
    )
    assert all("role" in n["joint_summary"] for n in doc["neighbors"])
    # After a consequence the demonstrations (of every skill) say the trial ends.
    after_praise = next(
        e for e in policy.table(skill) if rm.roles[skill].get(e.history[-1]) == "consequence"
    )
    s = policy.suggest(_state_of(after_praise))
    assert s.response is not None and s.response["after"] == "consequence"
    assert max(s.response["roles"], key=s.response["roles"].get) == "End"
    assert s.behavior == END
    # The wizard's give-up point is read from the demonstrations (the simulator's wizard gives
    # up after 3 corrections), and the context says when a history reaches it.
    assert rm.give_up_prompts == 3
    prompt = next(b for b, r in rm.roles[skill].items() if r == "prompt")
    opener = next(b for b, r in rm.roles[skill].items() if r == "opener")
    assert rm.context(skill, (opener, prompt, prompt))[-1] == 0.0
    assert rm.context(skill, (opener, prompt, prompt, prompt))[-1] == 1.0
    # The paper's policy is literal: no pooled role.
    paper = _policy("paper")
    assert paper.suggest(_state_of(paper.table(skill)[0])).response is None
    assert PolicyParams().role_model and not PolicyParams(preset="paper").role_model


def test_a_skill_never_shown_an_error_correction_still_suggests_its_sd_again() -> None:
    import copy

    from tests.policy_fixtures import _policy

    # The pooled role vote learnt from every skill that a wrong answer is followed by the S^D
    # again. A skill whose demonstrations never showed that (nobody answered it wrongly)
    # still suggests its own S^D when the vote asks for it, as if after the nearest state.
    policy = copy.deepcopy(_policy("default"))
    rm = policy._role_model
    corrected = [
        e
        for s in policy.skills_
        for e in policy.table(s)
        if e.behavior == rm.openers[s] and e.source == "demonstration"
    ]
    assert corrected, "the fixture's children answer some skill wrongly"
    asked = next(
        e
        for e in corrected
        if (x := policy.suggest(_state_of(e))).behavior == e.behavior
        and x.response is not None
        and x.response["role"] == "opener"
    )
    table = policy._tables[asked.skill]
    table.keep([i for i, e in enumerate(table.entries) if e.behavior != asked.behavior])
    s = policy.suggest(_state_of(asked))
    assert s.response is not None and s.response["role"] == "opener"
    assert s.behavior == asked.behavior and not s.certain
    # The behavior the table alone would have given is the first alternative, with its
    # neighbor; the S^D has no entry to show, and is not listed again.
    first = s.alternatives[0]
    assert first.rank == 1 and first.neighbor is not None
    assert first.neighbor.behavior == first.behavior != asked.behavior
    assert s.neighbors[0].behavior == first.behavior
    assert asked.behavior not in [a.behavior for a in s.alternatives]
    assert [a.rank for a in s.alternatives] == list(range(1, len(s.alternatives) + 1))


# --------------------------------------------------------------------------- executed actions


def _executed_accuracy(oracle, matcher, embedder, demos) -> float:
    from backend.learning.evaluation import _trial_of
    from backend.learning.metrics import true_actions
    from backend.learning.recordings import trial_recordings

    names = oracle.params["oracle"]
    skill_id = {s: i for i, s in enumerate(names["skills"])}
    right = total = 0
    for demo in demos:
        trials = trial_recordings(demo)
        for ta in true_actions(demo):
            if ta.skill not in skill_id:
                continue
            a = action_from_span(
                _trial_of(trials, ta.start_s, ta.end_s), start_s=ta.start_s, end_s=ta.end_s
            )
            e = embedder.embed([a.phrase])[0] if a.phrase else None
            right += names["behaviors"][matcher.behavior_of(skill_id[ta.skill], a, e)] == ta.label
            total += 1
    assert total > 50
    return right / total


def test_default_maps_executed_actions_by_phrase_first(
    oracle: BehaviorModel, oracle_distance, embedder, test_demos
) -> None:
    # An S^D and its prompt often carry the same modelled gesture (imitation, a redisplayed
    # emotion), so under eq. 4's attention the gesture decides and a prompt reads as an S^D:
    # the history the policy looks up is then wrong. Words first fixes most of that.
    by_d_a = ExecutedActionMatcher(oracle, distance=oracle_distance, embedder=embedder)
    phrase_first = ExecutedActionMatcher(
        oracle, distance=oracle_distance, embedder=embedder, gesture_weight=0.2
    )
    acc_d_a = _executed_accuracy(oracle, by_d_a, embedder, test_demos)
    acc_phrase = _executed_accuracy(oracle, phrase_first, embedder, test_demos)
    assert acc_phrase >= 0.92 and acc_phrase > acc_d_a + 0.03, (acc_phrase, acc_d_a)
    assert PolicyParams().executed_gesture_weight == 0.2
    assert PolicyParams(preset="paper").executed_gesture_weight is None  # the paper: D_a
    assert PolicyParams(executed_gesture_weight=None).executed_gesture_weight is None


def test_matcher_reads_a_trial_opener_as_an_sd_and_a_pressed_action_as_a_prompt(
    oracle: BehaviorModel, oracle_distance, embedder
) -> None:
    # A wizard who words the S^D like the demonstrations' prompts (or a prompt like their
    # S^D) is read by position and by the prompt button, not by the words alone.
    names = oracle.params["oracle"]["behaviors"]
    kind = np.array(
        [names[int(b)].split("/")[-1] if b >= 0 else "" for b in oracle.behavior_of_action]
    )
    skill = int(oracle.skill_of_action[np.flatnonzero(kind == "prompt")[0]])
    mine = oracle.skill_of_action == skill
    prompt = int(np.flatnonzero(mine & (kind == "prompt"))[0])
    sd = int(np.flatnonzero(mine & (kind == "sd"))[0])

    def query(i: int, matcher: ExecutedActionMatcher, **kw: bool) -> str:
        a = oracle.actions[i]
        e = embedder.embed([a.phrase])[0] if a.phrase else None
        j, _ = matcher.nearest(skill, a.joints, e, session_id=a.session_id, **kw)
        return str(kind[j])

    plain = ExecutedActionMatcher(oracle, distance=oracle_distance, embedder=embedder)
    assert query(prompt, plain) == "prompt"  # its own nearest member
    assert query(prompt, plain, opens_trial=True) == "sd"  # a trial opens with its S^D
    pressed = ExecutedActionMatcher(
        oracle, distance=oracle_distance, embedder=embedder, prompted=kind == "prompt"
    )
    assert query(sd, pressed, prompted=True) == "prompt"
    assert query(prompt, pressed, prompted=False) != "prompt"  # like with like
    # Constraints that leave no candidate together: the earlier (the trial opener) holds.
    a = oracle.actions[prompt]
    e = embedder.embed([a.phrase])[0] if a.phrase else None
    j, dist = pressed.nearest(
        skill, a.joints, e, session_id=a.session_id, opens_trial=True, prompted=True
    )
    assert kind[j] == "sd" and np.isfinite(dist)
    # A wizard who never presses the button is matched as before.
    none = ExecutedActionMatcher(
        oracle, distance=oracle_distance, embedder=embedder, prompted=np.zeros(len(kind), bool)
    )
    assert query(prompt, none, prompted=True) == "prompt" and query(sd, none) == "sd"
    # The reward button names the reward: one word apart in speech, told apart by the press.
    kinds = kind.astype(str)
    given = np.where(
        np.char.startswith(kinds, "reward_"), np.char.replace(kinds, "reward_", ""), ""
    )
    first, other = sorted({str(g) for g in given if g})[:2]
    one = int(np.flatnonzero(given == first)[0])
    skill = int(oracle.skill_of_action[one])
    rewarded = ExecutedActionMatcher(
        oracle, distance=oracle_distance, embedder=embedder, rewards=[r or None for r in given]
    )
    assert query(one, rewarded) == f"reward_{first}"
    assert query(one, rewarded, reward=other) == f"reward_{other}"


def test_a_near_tie_is_read_as_the_suggested_behavior(
    oracle: BehaviorModel, oracle_distance, embedder, test_demos
) -> None:
    # Held-out executed actions whose two nearest behaviors are within 1.5x of each other:
    # with the second one expected (the policy suggested it) and a margin above their ratio
    # it is read as the second; with a margin below it, or nothing expected, as the nearest.
    from backend.learning.evaluation import _trial_of

    skill_id = {s: i for i, s in enumerate(oracle.params["oracle"]["skills"])}

    def matcher(margin: float) -> ExecutedActionMatcher:
        m = ExecutedActionMatcher(
            oracle,
            distance=oracle_distance,
            embedder=embedder,
            gesture_weight=0.2,
            expected_margin=margin,
        )
        m.add_sessions(trials)
        return m

    ties = 0
    for demo in test_demos:
        trials = trial_recordings(demo)
        plain = matcher(1.0)
        for ta in true_actions(demo):
            if ta.skill not in skill_id:
                continue
            skill = skill_id[ta.skill]
            a = action_from_span(
                _trial_of(trials, ta.start_s, ta.end_s), start_s=ta.start_s, end_s=ta.end_s
            )
            e = embedder.embed([a.phrase])[0] if a.phrase else None
            idx, d = plain.member_distances(skill, a.joints, e, session_id=a.session_id)
            nearest_of: dict[int, float] = {}
            for i, di in zip(idx, d, strict=True):
                b = int(oracle.behavior_of_action[i])
                nearest_of[b] = min(nearest_of.get(b, np.inf), float(di))
            ranked = sorted(nearest_of, key=nearest_of.__getitem__)
            if len(ranked) < 2:
                continue
            first, second = nearest_of[ranked[0]], nearest_of[ranked[1]]
            if not 0 < first < second <= 1.5 * first:
                continue
            ties += 1
            ratio = second / first
            wide, narrow = matcher(ratio * 1.01), matcher(ratio * 0.99)
            assert wide.behavior_of(skill, a, e, expected=ranked[1]) == ranked[1]
            assert narrow.behavior_of(skill, a, e, expected=ranked[1]) == ranked[0]
            assert wide.behavior_of(skill, a, e, expected=None) == ranked[0]
            # The paper's reading (margin 1): the distance alone, whatever is expected.
            assert plain.behavior_of(skill, a, e, expected=ranked[1]) == ranked[0]
    assert ties >= 3, ties
    assert PolicyParams().executed_expected_margin == 1.5
    assert PolicyParams(preset="paper").executed_expected_margin == 1.0
    with pytest.raises(ValueError, match="executed_expected_margin must be at least 1"):
        PolicyParams(executed_expected_margin=0.9)


def test_the_prompt_button_marks_the_action_it_was_pressed_for() -> None:
    from backend.demonstrations.bundle import Event
    from backend.learning.recordings import prompted_actions

    trial = make_trial(duration_s=12.0)
    trial = dataclasses.replace(
        trial, events=(Event(t=3.9, type="prompt_level", value=2, has_value=True),)
    )
    acts = [
        Action("S-test", 0, 1.0, 2.0, "how am i feeling", np.zeros((0, 12))),
        Action("S-test", 0, 4.0, 5.0, "how am i feeling", np.zeros((0, 12))),
        Action("S-test", 0, 5.5, 6.5, "say sad", np.zeros((0, 12))),
    ]
    # The first action starting from 0.5 s before the press on: here the re-worded prompt.
    assert prompted_actions(trial, acts) == [False, True, False]
    assert prompted_actions(dataclasses.replace(trial, events=()), acts) == [False] * 3


def test_fitted_matcher_follows_the_preset(fitted_policy: KNNPolicy) -> None:
    m = fitted_policy.executed_action_matcher()
    assert m.gesture_weight == fitted_policy.params_.executed_gesture_weight


def test_gesture_features_tell_the_modelled_gesture_from_rest() -> None:
    from backend.learning.response import _GestureBank, _subsequence_dtw

    rate = 20.0
    t = np.arange(0, 2.0, 1 / rate)
    rest = np.tile(np.array([0.2, 0.0, -0.5, 0.2, 0.0, -0.25] * 2), (len(t), 1))
    wave = rest.copy()  # the right hand goes up and sways side to side
    lift = np.clip(t / 0.5, 0, 1)
    wave[:, 8] += 0.6 * lift
    wave[:, 6] += 0.15 * lift * np.sin(2 * np.pi * 2 * t)
    from backend.learning.response import _body_relative

    template = _body_relative(wave, rate)
    active = np.flatnonzero(np.abs(template).max(axis=1) > 0.5)
    bank = _GestureBank({7: [np.ascontiguousarray(template[active[0] : active[-1] + 1])]})
    # The same gesture, later in a longer window and made with the other hand (mirrored).
    pad = np.tile(rest[0], (30, 1))
    other_hand = np.concatenate([pad, wave, pad])
    other_hand = np.concatenate([other_hand[:, 6:], other_hand[:, :6]], axis=1)
    other_hand[:, 0::3] *= -1
    still = np.tile(rest[0], (len(other_hand), 1))
    f_wave = bank.features(ChildState(joints=other_hand, rate_hz=rate))
    f_still = bank.features(ChildState(joints=still, rate_hz=rate))
    assert f_wave[1] > 0.7 and f_still[1] < 0.05  # similarity to the modelled gesture
    assert f_wave[0] > f_still[0]  # moved
    seg = np.ascontiguousarray(template[active[0] : active[-1] + 1])
    assert _subsequence_dtw(seg, np.ascontiguousarray(np.vstack([template * 0, template]))) < 1e-6


def test_still_for_measures_the_stillness_at_the_window_end() -> None:
    """A child who answered and stopped 1 s ago, one still gesturing, one who never moved."""
    from backend.learning.response import _QUIET_S, _body_relative, _still_share

    rate = 20.0
    rest = np.tile(np.array([0.2, 0.0, -0.5, 0.2, 0.0, -0.25] * 2), (100, 1))  # 5 s
    raised = rest.copy()
    raised[20:80, 8] += 0.6  # the right hand up from 1 s to 4 s, then down again

    def still(j: np.ndarray) -> float:
        return _still_share(_body_relative(j, rate)) * _QUIET_S

    assert still(raised) == pytest.approx(1.0, abs=0.3)  # stopped ~1 s before the end
    assert still(raised[:70]) < 0.3  # the window ends while the hand is up
    assert still(rest) == pytest.approx(_QUIET_S)  # never moved: capped at the quiet span
    assert still(np.zeros((0, 12))) == pytest.approx(0.0)  # nothing tracked: no evidence


def test_executed_actions_map_to_their_behavior(
    oracle: BehaviorModel, oracle_distance, embedder, test_demos, train_demos
) -> None:
    from backend.learning.evaluation import _trial_of
    from backend.learning.metrics import true_actions
    from backend.learning.recordings import trial_recordings

    matcher = ExecutedActionMatcher(oracle, distance=oracle_distance, embedder=embedder)
    # A learned action is its own nearest member.
    for i in range(0, len(oracle.actions), 17):
        a = oracle.actions[i]
        e = embedder.embed([a.phrase])[0] if a.phrase else None
        assert matcher.nearest(int(oracle.skill_of_action[i]), a.joints, e)[1] == pytest.approx(
            0.0, abs=1e-9
        )
    # Held-out participant's actions, by the same wizard: nearly all map to their true label.
    names = oracle.params["oracle"]
    skill_id = {s: i for i, s in enumerate(names["skills"])}
    right = total = 0
    for demo in test_demos:
        trials = trial_recordings(demo)
        for ta in true_actions(demo):
            if ta.skill not in skill_id:
                continue
            a = action_from_span(
                _trial_of(trials, ta.start_s, ta.end_s), start_s=ta.start_s, end_s=ta.end_s
            )
            e = embedder.embed([a.phrase])[0] if a.phrase else None
            b = behavior_of_executed_action(
                oracle,
                skill=skill_id[ta.skill],
                joints=a.joints,
                phrase_embedding=e,
                distance=oracle_distance,
                embedder=embedder,
                matcher=matcher,
            )
            right += names["behaviors"][b] == ta.label
            total += 1
    assert total > 50 and right / total > 0.85
    with pytest.raises(PolicyInputError, match="not in the model"):
        matcher.nearest(999, np.zeros((5, 12)), None)
    with pytest.raises(PolicyInputError, match="shape"):
        matcher.nearest(0, np.zeros((5, 3)), None)


def test_typical_actions_are_medoid_first_and_never_hidden(
    oracle: BehaviorModel, oracle_distance, embedder
) -> None:
    behavior = Counter(oracle.behavior_of_action.tolist()).most_common(1)[0][0]
    idx = np.flatnonzero(oracle.behavior_of_action == behavior)
    acts = [oracle.actions[i] for i in idx]
    vec = {a.phrase: embedder.embed([a.phrase])[0] for a in acts if a.phrase}
    d = oracle_distance.pairwise(
        oracle_distance.prepare([a.joints for a in acts], [vec.get(a.phrase) for a in acts])
    )
    medoid = int(idx[np.argmin(d.sum(axis=1))])
    top = typical_actions(oracle, behavior, distance=oracle_distance, embedder=embedder, n=3)
    assert top[0] == medoid and len(set(top)) == 3

    hidden = BehaviorModel(
        oracle.actions,
        oracle.skill_of_action,
        oracle.behavior_of_action,
        oracle.trial_skill,
        hidden=np.isin(np.arange(len(oracle.actions)), [medoid]),
    )
    top_h = typical_actions(hidden, behavior, distance=oracle_distance, embedder=embedder, n=3)
    assert medoid not in top_h and top_h[0] != medoid

    rot = ActionRotation(oracle, distance=oracle_distance, embedder=embedder, n=3)
    picks = [rot.next(behavior) for _ in range(6)]
    assert picks[:3] == top and picks[3:] == top  # the medoid, then the next typical ones, cycling
    assert rot.next(10**6) is None


def test_replay_uses_majority_labels(oracle: BehaviorModel, train_demos) -> None:
    # On the oracle every behavior's majority label is its own label.
    labels = true_action_labels(train_demos, oracle)
    majority = majority_labels(oracle, labels)
    names = oracle.params["oracle"]["behaviors"]
    assert all(names[b] == lab for b, lab in majority.items())
