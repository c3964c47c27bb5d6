"""The seeded DTT session simulator: protocol, annotations, noise knobs, determinism."""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import replace
from itertools import pairwise

import numpy as np
import pytest

from backend.demonstrations import Demonstration, bundle_to_dict, parse_bundle, read_bundle
from backend.simulation import (
    SKILLS,
    SimulatedParticipant,
    SimulationConfig,
    TrueResponse,
    response_kind,
    simulate_dataset,
    simulate_session,
    write_dataset,
)
from backend.simulation.__main__ import main as cli_main
from backend.simulation.participant import TARGET_GESTURE


@pytest.fixture(scope="module")
def dataset() -> list[Demonstration]:
    return simulate_dataset()


def _trial_actions(demo: Demonstration) -> list[list[dict]]:
    """Annotated actions grouped by the trial (trial_start span) they start in."""
    trials = demo.trials()
    out: list[list[dict]] = [[] for _ in trials]
    for a in demo.annotations["actions"]:
        i = max(k for k, tr in enumerate(trials) if tr.start_s <= a["start"])
        out[i].append(a)
    return out


def _first_outcome(actions: list[dict]) -> str:
    """Read the child's first response off the wizard's reaction to it (the 2nd action)."""
    if len(actions) < 2:
        return "unrewarded"
    b = actions[1]["behavior"]
    if b == "praise" or b.startswith("reward_"):
        return "correct"
    return {"sd": "incorrect", "prompt": "none"}[b]


def test_default_dataset_has_the_papers_size(dataset: list[Demonstration]) -> None:
    assert len(dataset) == 16
    assert sum(len(d.trials()) for d in dataset) == 144
    assert sorted({d.session.participant for d in dataset}) == ["P01", "P02", "P03", "P04"]
    assert [d.session.id for d in dataset[:5]] == [
        "S-P01-1",
        "S-P01-2",
        "S-P01-3",
        "S-P01-4",
        "S-P02-1",
    ]
    assert {d.session.wizard for d in dataset} == {"W1"}
    assert len({d.session.recorded_at for d in dataset}) == 16


def test_same_seed_same_documents_other_seed_differs() -> None:
    a = [
        json.dumps(bundle_to_dict(d))
        for d in simulate_dataset(n_participants=2, n_sessions=2, random_state=5)
    ]
    b = [
        json.dumps(bundle_to_dict(d))
        for d in simulate_dataset(n_participants=2, n_sessions=2, random_state=5)
    ]
    c = [
        json.dumps(bundle_to_dict(d))
        for d in simulate_dataset(n_participants=2, n_sessions=2, random_state=6)
    ]
    assert a == b
    assert a != c
    s1 = simulate_session(session_id="S", participant="P01", wizard="W1", random_state=3)
    s2 = simulate_session(
        session_id="S", participant="P01", wizard="W1", random_state=np.random.default_rng(3)
    )
    assert json.dumps(bundle_to_dict(s1)) == json.dumps(bundle_to_dict(s2))


def test_every_document_round_trips_without_nan(dataset: list[Demonstration]) -> None:
    for demo in dataset:
        doc = bundle_to_dict(demo)
        text = json.dumps(doc, allow_nan=False)  # raises on NaN / Infinity
        back = parse_bundle(json.loads(text))
        assert back.robot_joints.frames.shape == demo.robot_joints.frames.shape
        np.testing.assert_array_equal(
            np.isnan(back.robot_joints.frames), np.isnan(demo.robot_joints.frames)
        )
        np.testing.assert_array_equal(back.child_joints.lost, demo.child_joints.lost)
        assert back.annotations == demo.annotations
        assert [p.text for p in back.robot_phrases] == [p.text for p in demo.robot_phrases]


def test_every_trial_is_annotated_and_skills_are_balanced(dataset: list[Demonstration]) -> None:
    counts: Counter[str] = Counter()
    for demo in dataset:
        trials = demo.annotations["trials"]
        assert [t["index"] for t in trials] == list(range(len(demo.trials())))
        for t in trials:
            assert t["skill"] in SKILLS
            assert t["response"] == response_kind(t["skill"])
            counts[t["skill"]] += 1
        assert len({t["skill"] for t in trials}) == len(trials)  # a varied mix per session
    assert set(counts) == set(SKILLS)
    assert min(counts.values()) >= 8
    kinds = Counter(response_kind(s) for s in SKILLS)
    assert kinds == {"verbal": 7, "gestural": 5}


def test_each_child_can_be_taught_their_own_targets() -> None:
    # DTT practice: every child their own targets. Six of twelve a child, four children:
    # every skill taught to exactly two of them, each child's own balanced.
    demos = simulate_dataset(n_sessions=2, random_state=4, skills_per_participant=6)
    taught: dict[str, Counter[str]] = {}
    for d in demos:
        taught.setdefault(d.session.participant, Counter()).update(
            t["skill"] for t in d.annotations["trials"]
        )
    assert all(len(c) == 6 and max(c.values()) - min(c.values()) <= 1 for c in taught.values())
    children_of = Counter(s for c in taught.values() for s in c)
    assert sorted(children_of) == sorted(SKILLS) and set(children_of.values()) == {2}
    assert len({tuple(sorted(c)) for c in taught.values()}) == 4
    with pytest.raises(ValueError, match="skills_per_participant"):
        simulate_dataset(n_sessions=1, skills_per_participant=13)


def test_share_of_correct_first_responses_is_about_half(dataset: list[Demonstration]) -> None:
    # 144 trials, per-participant p ~ N(0.5, 0.08): sd of the share ~ sqrt(.25/144 + .08^2/4)
    # = 0.058, so +-0.15 is ~2.6 sd; a broken decision rule (all or none correct) fails.
    outcomes = Counter(_first_outcome(acts) for d in dataset for acts in _trial_actions(d))
    assert outcomes["unrewarded"] == 0
    share = outcomes["correct"] / sum(outcomes.values())
    assert 0.35 <= share <= 0.65, outcomes
    assert outcomes["incorrect"] > 0 and outcomes["none"] > 0


def test_participant_decision_rates_follow_the_config() -> None:
    rng = np.random.default_rng(0)
    cfg = SimulationConfig(
        share_correct=0.5, participant_spread=0.0, share_correct_after_prompt=0.8
    )
    child = SimulatedParticipant("P01", config=cfg)
    first = Counter(child.decide(skill="wh_cow", behavior="sd", rng=rng) for _ in range(4000))
    after = Counter(child.decide(skill="wh_cow", behavior="prompt", rng=rng) for _ in range(4000))
    # Binomial sd at n=4000 is <= 0.008; 0.03 is ~4 sd.
    assert abs(first["correct"] / 4000 - 0.5) < 0.03
    assert abs(after["correct"] / 4000 - 0.8) < 0.03


def test_participant_responses_fit_the_skill() -> None:
    rng = np.random.default_rng(1)
    child = SimulatedParticipant("P02")
    verbal = child.respond(
        skill="emotion_sad", behavior="sd", after_s=10.0, rng=rng, outcome="correct"
    )
    assert verbal.motion is None and verbal.start_s is not None and verbal.start_s > 10.0
    assert verbal.phrases and all(p.text == p.text.lower() for p in verbal.phrases)
    wave = child.respond(
        skill="imitation_wave", behavior="sd", after_s=5.0, rng=rng, outcome="correct"
    )
    assert wave.gesture == "wave" and wave.motion is not None and wave.motion.shape[1] == 12
    wrong = child.respond(
        skill="imitation_wave", behavior="sd", after_s=5.0, rng=rng, outcome="incorrect"
    )
    assert wrong.gesture != "wave"
    silent = child.respond(skill="wh_cow", behavior="prompt", after_s=0.0, rng=rng, outcome="none")
    assert silent.phrases == () and silent.start_s is None
    thanks = [
        child.respond(skill="wh_cow", behavior="praise", after_s=0.0, rng=rng) for _ in range(50)
    ]
    assert all(r.outcome == "none" and r.motion is None for r in thanks)
    with pytest.raises(ValueError):
        child.decide(skill="wh_cow", behavior="reward_song", rng=rng)
    with pytest.raises(ValueError):
        child.respond(skill="wh_dog", behavior="sd", after_s=0.0, rng=rng)
    mand = child.respond(skill="manding", behavior="sd", after_s=0.0, rng=rng, outcome="correct")
    assert mand.reward in ("game", "video", "song")
    # Gestures scale with the person: the hand sweeps further than rest by a good margin.
    hands = wave.motion[:, [0, 1, 2, 6, 7, 8]].reshape(-1, 2, 3)  # either arm may wave
    reach = np.linalg.norm(hands - hands[0], axis=2).max()
    assert reach > 0.3 * child.style.arm_m


def test_behaviors_per_skill(dataset: list[Demonstration]) -> None:
    seen: dict[str, set[str]] = {}
    for demo in dataset:
        for a in demo.annotations["actions"]:
            seen.setdefault(a["skill"], set()).add(a["behavior"])
    for skill in SKILLS:
        assert {"sd", "prompt"} <= seen[skill], skill
        if skill == "manding":
            assert "praise" not in seen[skill]
            assert seen[skill] & {"reward_game", "reward_video", "reward_song"}
        else:
            assert "praise" in seen[skill]
            assert not any(b.startswith("reward_") for b in seen[skill])


def test_trial_flow_follows_the_protocol(dataset: list[Demonstration]) -> None:
    cfg = SimulationConfig()
    for demo in dataset:
        rewards = [e for e in demo.events if e.type == "reward"]
        for acts, skill in zip(
            _trial_actions(demo), [t["skill"] for t in demo.annotations["trials"]], strict=True
        ):
            behaviors = [a["behavior"] for a in acts]
            assert behaviors[0] == "sd"
            assert all(a["skill"] == skill for a in acts)
            # Corrections: each is "prompt" or "sd"+"prompt"; at most max_corrections.
            assert behaviors.count("prompt") <= cfg.max_corrections
            for i, b in enumerate(behaviors[1:], start=1):
                if b == "sd":
                    assert behaviors[i + 1] == "prompt"
            ends_rewarded = behaviors[-1] == "praise" or behaviors[-1].startswith("reward_")
            assert ends_rewarded or behaviors.count("prompt") == cfg.max_corrections
        mand_rewards = [
            a for a in demo.annotations["actions"] if a["behavior"].startswith("reward_")
        ]
        assert [e.value for e in rewards] == [
            a["behavior"].removeprefix("reward_") for a in mand_rewards
        ]


def test_true_responses_say_what_the_child_did_without_changing_the_sessions() -> None:
    truths: list[TrueResponse] = []
    recorded = simulate_dataset(n_participants=2, n_sessions=2, true_responses=truths)
    # Recording them draws nothing: the sessions are those of a run without the list.
    assert [bundle_to_dict(d) for d in recorded] == [
        bundle_to_dict(d) for d in simulate_dataset(n_participants=2, n_sessions=2)
    ]
    by_start = {
        (demo.session.id, a["start"]): (i, k, acts)
        for demo in recorded
        for i, acts in enumerate(_trial_actions(demo))
        for k, a in enumerate(acts)
    }
    seen = Counter()
    for t in truths:
        trial, k, acts = by_start[(t.session_id, t.behavior_start_s)]
        assert trial == t.trial_index and acts[k]["behavior"] == t.behavior
        following = acts[k + 1]["behavior"] if k + 1 < len(acts) else None
        # The wizard's next action is the protocol's answer to what the child did.
        if t.outcome == "correct":
            assert following == "praise" or following.startswith("reward_")
        elif following is not None:
            assert following == {"incorrect": "sd", "none": "prompt"}[t.outcome]
        skill = acts[0]["skill"]
        kind = response_kind(skill)
        if t.outcome == "none":
            assert t.answer in ("fidget", "nothing")
        elif kind == "verbal":
            assert t.answer == "words"
        elif t.outcome == "correct":
            assert t.answer == TARGET_GESTURE[skill]
        else:  # a wrong gesture, or a refusal in words
            assert t.answer != TARGET_GESTURE[skill]
        seen[(kind, t.outcome, t.answer == "words")] += 1
    # The trial's S^D and every prompt were answered (or not) once; an error correction's
    # S^D has the prompt straight after it, so nothing to answer.
    trials = [acts for demo in recorded for acts in _trial_actions(demo)]
    assert len(truths) == sum(1 + [a["behavior"] for a in acts].count("prompt") for acts in trials)
    assert all(
        by_start[(t.session_id, t.behavior_start_s)][1] == 0 for t in truths if t.behavior == "sd"
    )
    assert seen[("gestural", "correct", False)] and seen[("gestural", "incorrect", False)]
    assert seen[("verbal", "incorrect", True)] and seen[("verbal", "none", False)]


def test_phrases_and_events_sorted_with_the_event_kinds(dataset: list[Demonstration]) -> None:
    types: Counter[str] = Counter()
    for demo in dataset:
        for phrases in (demo.robot_phrases, demo.child_phrases):
            starts = [p.start for p in phrases]
            assert starts == sorted(starts)
            assert all(p.end >= p.start and p.text == p.text.lower() for p in phrases)
        ts = [e.t for e in demo.events]
        assert ts == sorted(ts)
        types.update(e.type for e in demo.events)
        assert demo.events[0].type == "trial_start"
        levels = [e.value for e in demo.events if e.type == "prompt_level"]
        assert all(isinstance(v, int) and 1 <= v <= 4 for v in levels)
    assert types["trial_start"] == 144
    assert types["prompt_level"] > 0 and types["reward"] > 0


def test_action_spans_lie_inside_trials_and_do_not_overlap(dataset: list[Demonstration]) -> None:
    for demo in dataset:
        trials = demo.trials()
        for acts, tr in zip(_trial_actions(demo), trials, strict=True):
            for a in acts:
                assert tr.start_s < a["start"] < a["end"] <= tr.end_s
                assert 0.3 <= a["end"] - a["start"] <= 8.0
            for prev, nxt in pairwise(acts):
                assert prev["end"] < nxt["start"]
            assert 5.0 <= tr.end_s - tr.start_s <= 80.0


def test_wording_varies_and_alternative_wording_shares_nothing() -> None:
    std = simulate_dataset(
        n_participants=2, n_sessions=2, config=SimulationConfig(stt_error_rate=0.0)
    )
    alt = simulate_dataset(
        n_participants=2,
        n_sessions=2,
        config=SimulationConfig(stt_error_rate=0.0, wording="alternative"),
    )

    def texts(ds: list[Demonstration], behavior: str) -> set[str]:
        out = set()
        for d in ds:
            for a in d.annotations["actions"]:
                if a["behavior"] == behavior:
                    out |= {
                        p.text for p in d.robot_phrases if a["start"] - 0.3 <= p.start < a["end"]
                    }
        return out

    assert len(texts(std, "praise")) >= 4
    assert len(texts(std, "sd")) >= 10
    assert not texts(std, "sd") & texts(alt, "sd")
    assert not texts(std, "praise") & texts(alt, "praise")


def test_speech_to_text_errors_follow_the_rate() -> None:
    clean = simulate_dataset(
        n_participants=2,
        n_sessions=2,
        config=SimulationConfig(stt_error_rate=0.0, stt_drop_rate=0.0, stt_split_rate=0.0),
    )
    noisy = simulate_dataset(
        n_participants=2,
        n_sessions=4,
        config=SimulationConfig(stt_error_rate=0.6, stt_drop_rate=0.0, stt_split_rate=0.0),
    )
    from backend.simulation.speech import WORDINGS, wizard_variants

    allowed = set()
    for skill in SKILLS:
        for behavior in ("sd", "prompt", "praise", "reward_game", "reward_video", "reward_song"):
            if behavior.startswith("reward_") and skill != "manding":
                continue
            for wording in WORDINGS:
                fill = {"e": skill.removeprefix("emotion_"), "r": behavior.removeprefix("reward_")}
                allowed |= {
                    v.format(**fill)
                    for v in wizard_variants(skill=skill, behavior=behavior, wording=wording)
                }

    def mangled(ds: list[Demonstration]) -> float:
        phrases = [p for d in ds for p in d.robot_phrases]
        return sum(p.text not in allowed for p in phrases) / len(phrases)

    assert mangled(clean) == 0.0
    # ~240 phrases: binomial sd ~0.03. Some errors happen to leave another valid variant (a
    # dropped "right" in "yes that's right"), so the share sits a little under 0.6.
    assert 0.45 <= mangled(noisy) <= 0.7


def test_null_frames_follow_the_dropout_rate(dataset: list[Demonstration]) -> None:
    lost = np.concatenate(
        [d.robot_joints.lost for d in dataset] + [d.child_joints.lost for d in dataset]
    )
    assert abs(lost.mean() - 0.02) < 0.006
    frames = np.concatenate([d.robot_joints.frames for d in dataset])
    partial = np.isnan(frames).any(axis=1) & ~np.isnan(frames).all(axis=1)
    assert 0.005 < partial.mean() < 0.02
    clean = simulate_dataset(
        n_participants=1,
        n_sessions=2,
        config=SimulationConfig(dropout_rate=0.0, partial_null_rate=0.0),
    )
    assert not any(
        np.isnan(d.robot_joints.frames).any() or np.isnan(d.child_joints.frames).any()
        for d in clean
    )
    heavy = simulate_dataset(
        n_participants=1, n_sessions=2, config=SimulationConfig(dropout_rate=0.15)
    )
    assert abs(np.concatenate([d.robot_joints.lost for d in heavy]).mean() - 0.15) < 0.03


def _median_forearm_m(ds: list[Demonstration]) -> float:
    f = np.concatenate([d.robot_joints.frames for d in ds])
    return float(np.nanmedian(np.linalg.norm(f[:, 6:9] - f[:, 9:12], axis=1)))


def _top_hand_z_m(ds: list[Demonstration]) -> float:
    return float(np.nanmax(np.concatenate([d.robot_joints.frames[:, [2, 8]] for d in ds])))


def test_robot_scale_shrinks_the_arm_reach() -> None:
    cfg = SimulationConfig(swaps_per_min=0.0)
    human = simulate_dataset(n_participants=1, n_sessions=2, config=cfg)
    robot = simulate_dataset(n_participants=1, n_sessions=2, config=replace(cfg, robot_scale=True))
    h, r = _median_forearm_m(human), _median_forearm_m(robot)
    assert 0.25 < h < 0.4  # adult forearm + hand
    assert 0.08 < r < 0.14  # NAO
    # Gestures shrink with the arm: hands rise far less above the shoulders.
    assert _top_hand_z_m(robot) < 0.5 * _top_hand_z_m(human)
    # Child arms are not affected.
    assert (
        abs(
            np.nanmedian(human[0].child_joints.frames[:, 2])
            - np.nanmedian(robot[0].child_joints.frames[:, 2])
        )
        < 1e-9
    )


def test_rest_pose_and_gestures_look_human(dataset: list[Demonstration]) -> None:
    f = dataset[0].robot_joints.frames
    # At rest the hands hang about half a metre below the shoulders.
    assert -0.7 < np.nanmedian(f[:, 2]) < -0.45 and -0.7 < np.nanmedian(f[:, 8]) < -0.45
    assert np.nanmedian(f[:, 0]) > 0 > np.nanmedian(f[:, 6])  # left arm at +x
    # Gesture content, checked without tracker gaps and glitches (those are tested above).
    clean_cfg = SimulationConfig(
        dropout_rate=0.0, partial_null_rate=0.0, swaps_per_min=0.0, outliers_per_min=0.0
    )
    clean = simulate_dataset(n_participants=2, n_sessions=4, config=clean_cfg)
    n_checked = Counter()
    for d in clean:
        for a in d.annotations["actions"]:
            hands_z = d.robot_joints.window(a["start"], a["end"])[:, [2, 8]]
            if a["skill"] == "imitation_raise_arms" and a["behavior"] in ("sd", "prompt"):
                # The modelled gesture: both hands well above the shoulders.
                assert hands_z.min(axis=1).max() > 0.15
                n_checked["raise"] += 1
            if a["skill"].startswith("instruction_") and a["behavior"] == "sd":
                # Words only (at most a small beat gesture): hands stay below the chest.
                assert hands_z.max() < -0.2
                n_checked["instruction"] += 1
            if a["skill"] == "emotion_happy" and a["behavior"] == "sd":
                assert hands_z.min(axis=1).max() > 0.1  # arms up
                n_checked["happy"] += 1
    assert min(n_checked.values()) >= 3 and len(n_checked) == 3


def test_write_dataset_and_cli(tmp_path) -> None:
    demos = simulate_dataset(n_participants=1, n_sessions=2, n_trials=3, random_state=2)
    paths = write_dataset(tmp_path / "plain", demos)
    assert [p.name for p in paths] == ["S-P01-1.json", "S-P01-2.json"]
    assert read_bundle(paths[0]).annotations == demos[0].annotations
    gz = write_dataset(tmp_path / "gz", demos, gzip=True)
    assert gz[0].name.endswith(".json.gz") and gz[0].read_bytes()[:2] == b"\x1f\x8b"
    assert (
        cli_main(
            [
                "--out",
                str(tmp_path / "cli"),
                "--participants",
                "1",
                "--sessions",
                "1",
                "--trials",
                "2",
            ]
        )
        == 0
    )
    (written,) = sorted((tmp_path / "cli").iterdir())
    assert len(read_bundle(written).trials()) == 2


def test_config_rejects_nonsense() -> None:
    with pytest.raises(ValueError):
        SimulationConfig(skills=("emotion_bored",))
    with pytest.raises(ValueError):
        SimulationConfig(dropout_rate=0.9)
    with pytest.raises(ValueError):
        SimulationConfig(wording="shakespeare")
    only = simulate_session(
        session_id="S",
        participant="P01",
        wizard="W1",
        random_state=0,
        n_trials=4,
        config=SimulationConfig(skills=("wh_cow", "manding")),
    )
    assert {t["skill"] for t in only.annotations["trials"]} == {"wh_cow", "manding"}


def test_streams_may_have_different_rates_and_wizards_rotate() -> None:
    cfg = SimulationConfig(child_rate_hz=15.0, n_wizards=2, wording="mixed")
    demos = simulate_dataset(n_participants=3, n_sessions=1, n_trials=3, config=cfg)
    assert [d.session.wizard for d in demos] == ["W1", "W2", "W1"]
    for d in demos:
        assert d.robot_joints.rate_hz == 20.0 and d.child_joints.rate_hz == 15.0
        assert abs(d.robot_joints.end_s - d.child_joints.end_s) < 0.1
        parse_bundle(bundle_to_dict(d))


def test_participant_renders_a_live_response_window() -> None:
    cfg = SimulationConfig(dropout_rate=0.0, partial_null_rate=0.0, swaps_per_min=0.0)
    child = SimulatedParticipant("P03", config=cfg)
    rng = np.random.default_rng(4)
    resp = child.respond(
        skill="imitation_raise_arms", behavior="prompt", after_s=100.0, rng=rng, outcome="correct"
    )
    stream = child.track([resp], start_s=100.0, end_s=106.0, rng=rng, fidget=False)
    assert stream.t0 == 100.0 and stream.n_frames == 120
    z = stream.frames[:, [2, 8]].max(axis=1)
    onset = stream.index_at(resp.start_s)
    # Still at rest before the answer; both hands well above the shoulders during it.
    assert z[: max(1, onset - 1)].max() < -0.3 * child.style.arm_m
    assert z[onset:].max() > 0.4 * child.style.arm_m


def test_tracking_is_lost_where_asked(dataset: list[Demonstration]) -> None:
    from backend.simulation import lose_tracking

    demo = dataset[0]
    stream = demo.robot_joints
    t = stream.t0 + np.arange(stream.n_frames) / stream.rate_hz
    starts = sorted(e.t for e in demo.events if e.type == "trial_start")
    trials = np.searchsorted(starts, t, side="right") - 1
    gone = lose_tracking(demo, whole_trials=2, random_state=0).robot_joints
    new = gone.lost & ~stream.lost
    # Two whole trials, every frame of each, and nothing else; the lost frames are NaN.
    hit = np.isin(trials, np.unique(trials[new]))
    assert len(np.unique(trials[new])) == 2
    assert gone.lost[hit].all() and not new[~hit].any()
    assert np.isnan(gone.frames[gone.lost]).all()
    burst = lose_tracking(demo, bursts=3, burst_s=2.0, random_state=1).robot_joints
    extra = (burst.lost & ~stream.lost).sum() / stream.rate_hz
    assert 2.0 <= extra <= 6.0 + 3 / stream.rate_hz  # three 2 s stretches, maybe overlapping
    assert demo.robot_phrases == lose_tracking(demo, bursts=1, random_state=0).robot_phrases
    with pytest.raises(ValueError, match="burst_s"):
        lose_tracking(demo, bursts=1, burst_s=0.0, random_state=0)
