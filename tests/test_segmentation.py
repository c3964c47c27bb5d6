"""Segmentation of trials into robot actions (paper §IV-B)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from backend.demonstrations.bundle import Event, Phrase
from backend.learning.metrics import iou, match_actions
from backend.learning.recordings import TrialRecording, child_utterances, trial_recordings
from backend.learning.segmentation import (
    SegmentationParams,
    calibrate_sessions,
    interpolate_lost,
    merge_phrases,
    savgol,
    segment_trial,
    trace_trial,
)
from backend.simulation import interpolate_up, settle_arms, simulate_session
from tests.learning_fixtures import REST, bump, make_trial

PAPER = SegmentationParams(
    threshold_rule="otsu", use_posture=False, phrase_merge_gap_s=0.0, min_silent_action_s=0.0
)


def _held(n_move: int, n_hold: int, *, amplitude_m: float) -> np.ndarray:
    """Raise a hand, hold it (a held pose: no speed), lower it."""
    up = amplitude_m * np.sin(np.linspace(0.0, np.pi / 2, n_move)) ** 2
    path = np.concatenate([up, np.full(n_hold, amplitude_m), up[::-1]])
    out = np.zeros((len(path), 12))
    out[:, 8] = path
    return out


def _spans(
    trial: TrialRecording, params: SegmentationParams | None = None
) -> list[tuple[float, float]]:
    return [(a.start_s, a.end_s) for a in segment_trial(trial, params=params)]


@pytest.mark.parametrize("n_frames", [3, 8, 40, 301])
def test_cached_savitzky_golay_equals_scipys(n_frames: int) -> None:
    from scipy.signal import savgol_filter

    rng = np.random.default_rng(n_frames)
    x = rng.normal(size=(n_frames, 14)) * 40.0 + rng.normal(size=14) * 300.0  # joint units
    for window in (3, 5, 9):
        for polyorder in range(1, min(window, 4)):
            for deriv in range(min(polyorder, 2) + 1):
                if window > n_frames:
                    continue
                want = savgol_filter(
                    x, window, polyorder, deriv=deriv, delta=0.04, axis=0, mode="interp"
                )
                got = savgol(x, window=window, polyorder=polyorder, deriv=deriv, delta=0.04)
                np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())


def test_gestures_and_phrases_become_actions_with_one_phrase_each() -> None:
    trial = make_trial(
        duration_s=20.0,
        gestures=[(2.0, bump(40, amplitude_m=0.3)), (12.0, bump(30, amplitude_m=0.25))],
        phrases=[(2.2, 3.4, "do this"), (7.0, 8.0, "good job"), (12.1, 13.0, "like this")],
    )
    acts = segment_trial(trial)
    assert [a.phrase for a in acts] == ["do this", "good job", "like this"]
    truth = [(2.0, 4.0), (7.0, 8.0), (12.0, 13.5)]
    for a, t in zip(acts, truth, strict=True):
        assert iou((a.start_s, a.end_s), t) > 0.8
        assert a.joints.shape[1] == 12 and np.isfinite(a.joints).all()
        assert len(a.joints) == pytest.approx((a.end_s - a.start_s) * 20.0, abs=1.5)


def test_robot_scale_and_human_scale_segment_alike() -> None:
    kw = {
        "duration_s": 16.0,
        "gestures": [(2.0, bump(40, amplitude_m=0.3)), (9.0, bump(30, amplitude_m=0.3))],
        "phrases": [(9.2, 10.0, "wave your hand")],
    }
    human = _spans(make_trial(**kw, jitter_m=0.004))
    robot = _spans(make_trial(**kw, jitter_m=0.004, scale=0.21 / 0.62))
    millimetres = _spans(make_trial(**kw, jitter_m=0.004, scale=1000.0))
    assert len(human) == 2
    for other in (robot, millimetres):
        assert len(other) == len(human)
        for a, b in zip(human, other, strict=True):
            assert iou(a, b) > 0.9


def test_held_pose_is_one_action_by_default_and_split_by_the_papers_speed_rule() -> None:
    trial = make_trial(duration_s=14.0, gestures=[(3.0, _held(12, 50, amplitude_m=0.35))])
    default = _spans(trial)
    assert len(default) == 1 and iou(default[0], (3.0, 6.7)) > 0.8
    # Speed alone sees the raise and the lowering but not the 2.5 s hold between them.
    assert len(_spans(trial, PAPER)) == 2


def test_lost_frames_are_interpolated_not_zeroed() -> None:
    trial = make_trial(duration_s=12.0, gestures=[(3.0, bump(60, amplitude_m=0.3))])
    frames = trial.robot_joints.copy()
    frames[70:80] = np.nan  # a burst of lost tracking mid-gesture
    frames[20, 3] = np.nan  # one lost number at rest
    lossy = TrialRecording(**{**trial.__dict__, "robot_joints": frames})
    filled, ok = interpolate_lost(frames)
    assert ok and np.isfinite(filled).all()
    # Bridged linearly between the last and next tracked frames, not dropped to 0.
    expect = np.interp(np.arange(70, 80), [69, 80], frames[[69, 80], 8])
    np.testing.assert_allclose(filled[70:80, 8], expect)
    assert filled[20, 3] == pytest.approx(0.5 * (frames[19, 3] + frames[21, 3]))
    acts = segment_trial(lossy)
    assert len(acts) == 1 and iou((acts[0].start_s, acts[0].end_s), (3.0, 6.0)) > 0.8


def test_two_phrases_in_one_motion_are_split_and_fragments_are_merged() -> None:
    # One long gesture under two utterances (an S^D and its prompt): two actions.
    trial = make_trial(
        duration_s=14.0,
        gestures=[(2.0, bump(120, amplitude_m=0.3))],
        phrases=[(2.2, 4.0, "how am i feeling"), (5.0, 7.0, "i am sad")],
    )
    acts = segment_trial(trial)
    assert [a.phrase for a in acts] == ["how am i feeling", "i am sad"]
    assert acts[0].end_s <= 5.0 and acts[1].start_s >= 4.0
    # A recogniser split of one utterance (0.1 s pause): one phrase, one action.
    merged = merge_phrases(
        [Phrase(1.0, 1.8, "who flies"), Phrase(1.9, 2.6, "a plane")], max_gap_s=0.25
    )
    assert [(p.start, p.end, p.text) for p in merged] == [(1.0, 2.6, "who flies a plane")]
    split = make_trial(duration_s=6.0, phrases=[(1.0, 1.8, "who flies"), (1.9, 2.6, "a plane")])
    assert [a.phrase for a in segment_trial(split)] == ["who flies a plane"]
    assert len(segment_trial(split, params=PAPER)) == 2


def test_two_phrases_are_cut_where_the_arms_are_back_at_rest_not_at_a_held_pose() -> None:
    # "copy me", then the hand to the head and held there (still, but far from rest), back
    # down, a breath at rest, and the prompt modelled again: the S^D keeps its whole gesture.
    sd = _held(16, 14, amplitude_m=0.35)  # 2.3 s: up 0.8 s, held 0.7 s, down 0.8 s
    prompt = bump(40, amplitude_m=0.3)
    trial = make_trial(
        duration_s=12.0,
        gestures=[(2.4, sd), (4.95, prompt)],
        phrases=[(2.0, 2.6, "copy me"), (5.5, 7.0, "watch me like this")],
    )
    acts = segment_trial(trial)
    assert [a.phrase for a in acts] == ["copy me", "watch me like this"]
    # One region (the breath at rest is shorter than the gaps motion closes over), and the
    # cut after the hand is back down (4.7 s), not while it is held on the head (3.2-3.9 s).
    back_at_rest_s = 2.4 + len(sd) / 20
    assert acts[0].end_s == acts[1].start_s
    assert back_at_rest_s - 0.1 <= acts[0].end_s <= 4.95, acts[0].end_s


def test_fragments_join_only_where_the_joined_text_is_as_typical_as_its_parts() -> None:
    # Typicality as the pipeline measures it: best similarity to an utterance said alone.
    typical = {
        "who flies a plane": 1.0,
        "a pilot flies a plane": 1.0,
        "who flies a plane a pilot flies a plane": 0.8,
        "who flies": 0.7,
        "a plane": 0.6,
        "a": 0.3,
        "who flies a plane a": 0.9,
        "pilot flies a plane": 0.9,
    }

    def joined(*spans: tuple[float, float, str]) -> list[str]:
        phrases = [Phrase(s, e, t) for s, e, t in spans]
        return [
            p.text for p in merge_phrases(phrases, max_gap_s=0.25, typicality=typical.__getitem__)
        ]

    # An S^D then its prompt 0.2 s later: two complete utterances stay two phrases.
    assert joined((1.0, 2.0, "who flies a plane"), (2.2, 3.4, "a pilot flies a plane")) == [
        "who flies a plane",
        "a pilot flies a plane",
    ]
    # A recogniser split: the sentence it came from is more typical than either half.
    assert joined((1.0, 1.8, "who flies"), (1.9, 2.6, "a plane")) == ["who flies a plane"]
    # A run of three: the best join first ("a" + its sentence), then the S^D stays apart.
    assert joined(
        (1.0, 2.0, "who flies a plane"), (2.2, 2.4, "a"), (2.5, 3.4, "pilot flies a plane")
    ) == ["who flies a plane", "a pilot flies a plane"]
    # Without a corpus to compare with, the gap alone joins (one phrase per run).
    assert [
        p.text
        for p in merge_phrases(
            [Phrase(1.0, 2.0, "who flies a plane"), Phrase(2.2, 3.4, "a pilot flies a plane")],
            max_gap_s=0.25,
        )
    ] == ["who flies a plane a pilot flies a plane"]


def test_a_button_pressed_before_a_phrase_starts_a_new_action_however_short_the_pause() -> None:
    # An S^D re-delivered, then the prompt 0.2 s later, its button pressed just before it:
    # the pause alone would join them; the press says the prompt is an action of its own.
    spans = [(1.0, 2.2, "what tells time"), (2.4, 3.4, "say clock")]
    trial = make_trial(duration_s=6.0, phrases=spans)
    press = Event(t=2.3, type="prompt_level", value=2, has_value=True)
    pressed = dataclasses.replace(trial, events=(press,))
    assert [a.phrase for a in segment_trial(trial)] == ["what tells time say clock"]
    assert [a.phrase for a in segment_trial(pressed)] == ["what tells time", "say clock"]
    phrases = [Phrase(s, e, t) for s, e, t in spans]
    assert [p.text for p in merge_phrases(phrases, max_gap_s=0.25, presses_s=[2.3])] == [
        "what tells time",
        "say clock",
    ]
    # A press once the second phrase is under way, or one just after the first began (the
    # button for the S^D itself, pressed late), may be for the utterance going on: no cut.
    for late in (2.6, 1.2):
        assert [p.text for p in merge_phrases(phrases, max_gap_s=0.25, presses_s=[late])] == [
            "what tells time say clock"
        ]
    # A reward press counts as a prompt press does; other events do not.
    reward = Event(t=2.3, type="reward", value="song", has_value=True)
    other = Event(t=2.3, type="note", value="x", has_value=True)
    assert len(segment_trial(dataclasses.replace(trial, events=(reward,)))) == 2
    assert len(segment_trial(dataclasses.replace(trial, events=(other,)))) == 1


def test_a_childs_fragments_are_joined_and_rival_hypotheses_are_not() -> None:
    heard = [
        Phrase(5.0, 5.2, "i", 0.9),
        Phrase(5.3, 5.5, "am", 0.7),  # 0.1 s after "i": the same utterance
        Phrase(5.6, 6.0, "sad", 0.8),
        Phrase(6.5, 6.9, "no"),  # 0.5 s later: a new one
        Phrase(6.8, 7.0, "know"),  # overlaps "no": the recogniser's rival reading, not a half
    ]
    out = child_utterances(list(reversed(heard)))  # time order is the function's business
    assert [(p.start, p.end, p.text, p.confidence) for p in out] == [
        (5.0, 6.0, "i am sad", 0.7),
        (6.5, 6.9, "no", None),
        (6.8, 7.0, "know", None),
    ]
    assert [p.text for p in child_utterances(heard, max_gap_s=0.05)] == [
        "i", "am", "sad", "no", "know"
    ]  # fmt: skip


def test_short_silent_motion_is_not_an_action_but_explicit_threshold_is_honoured() -> None:
    trial = make_trial(
        duration_s=12.0,
        gestures=[(2.0, bump(10, amplitude_m=0.2)), (7.0, bump(40, amplitude_m=0.3))],
        phrases=[(7.2, 8.0, "do this")],
    )
    spans = _spans(trial)
    assert len(spans) == 1 and spans[0][0] >= 6.5  # the 0.5 s fidget at 2 s is dropped
    huge = SegmentationParams(activity_threshold=1e9, posture_threshold=1e9)
    assert _spans(trial, huge) == [(7.2, 8.0)]  # speech only


def test_no_activity_and_all_lost_joints_give_warnings_not_errors() -> None:
    quiet = make_trial(duration_s=8.0)
    tr = trace_trial(quiet)
    assert tr.spans_s == [] and any("no robot activity" in w for w in tr.warnings)
    lost = make_trial(duration_s=8.0, phrases=[(1.0, 2.0, "good job"), (3.0, 3.5, "  ")])
    lost = TrialRecording(
        **{**lost.__dict__, "robot_joints": np.full_like(lost.robot_joints, np.nan)}
    )
    tr = trace_trial(lost)
    assert any("lost for the whole trial" in w for w in tr.warnings)
    assert any("empty robot phrase" in w for w in tr.warnings)
    acts = segment_trial(lost)
    assert [a.phrase for a in acts] == ["good job"] and acts[0].joints.shape == (0, 12)


def test_session_calibration_pools_trials() -> None:
    trials = [
        make_trial(
            duration_s=10.0, gestures=[(2.0, bump(40, amplitude_m=0.3))], trial_index=0, seed=1
        ),
        make_trial(duration_s=10.0, trial_index=1, seed=2),  # a trial of pure rest
    ]
    cal = calibrate_sessions(trials, params=SegmentationParams())["S-test"]
    assert cal.activity_threshold > cal.noise_level > 0
    assert cal.rest_posture is not None and np.allclose(cal.rest_posture, REST, atol=0.01)
    # With the session's threshold, the rest trial stays empty.
    assert segment_trial(trials[1], calibration=cal) == []


def _msr_trial(
    gestures: list[dict], *, rest_s: float, seed: int
) -> tuple[TrialRecording, list[tuple[float, float]]]:
    """Real gestures between rests: hold the gesture's first / last frame (with the recording's own
    jitter) and blend to the next gesture's start during the rest."""
    rng = np.random.default_rng(seed)
    rate = 20.0
    n_rest = round(rest_s * rate)
    chunks, spans, t = [], [], 0.0
    prev_end = gestures[0]["frames"][0]
    for g in gestures:
        f = g["frames"]
        blend = np.linspace(0.0, 1.0, n_rest)[:, None]
        ramp = 0.5 - 0.5 * np.cos(np.pi * blend)  # slow, smooth hand-over between rest postures
        chunks.append(prev_end * (1 - ramp) + f[0] * ramp)
        t += n_rest / rate
        chunks.append(f)
        spans.append((t, t + len(f) / rate))
        t += len(f) / rate
        prev_end = f[-1]
    chunks.append(np.repeat(prev_end[None], n_rest, axis=0))
    frames = np.concatenate(chunks)
    frames = frames + rng.normal(0.0, 0.004, frames.shape)
    trial = make_trial(duration_s=len(frames) / rate, jitter_m=0.0, rest=np.zeros(12))
    return TrialRecording(**{**trial.__dict__, "robot_joints": frames}), spans


def test_real_msr_gestures_between_rests_are_found(msr_gestures) -> None:
    by_label: dict[str, list[dict]] = {}
    for g in msr_gestures:
        by_label.setdefault(g["label"], []).append(g)
    n_true = n_found = n_match = 0
    for k in range(8):
        picks = [by_label[lab][k] for lab in sorted(by_label)]
        trial, truth = _msr_trial(picks, rest_s=3.0, seed=k)
        params = SegmentationParams(min_silent_action_s=0.0)  # these gestures are silent
        cal = calibrate_sessions([trial], params=params)["S-test"]
        found = [(a.start_s, a.end_s) for a in segment_trial(trial, params=params, calibration=cal)]
        n_true, n_found = n_true + len(truth), n_found + len(found)
        n_match += len(match_actions(found, truth))
    precision, recall = n_match / n_found, n_match / n_true
    f1 = 2 * precision * recall / (precision + recall)
    print(f"MSR between rests: precision {precision:.3f} recall {recall:.3f} F1 {f1:.3f}")
    assert f1 >= 0.90, (precision, recall, f1)  # measured 0.962 (104 gestures)


def _settled_spans(
    trials: list[TrialRecording], params: SegmentationParams
) -> list[list[tuple[float, float]]]:
    cal = calibrate_sessions(trials, params=params)
    return [
        [
            (a.start_s, a.end_s)
            for a in segment_trial(t, params=params, calibration=cal[t.session_id])
        ]
        for t in trials
    ]


def test_a_rest_posture_that_moves_is_followed() -> None:
    demo = simulate_session(session_id="S-1", participant="P01", wizard="W1", random_state=3)
    trials = trial_recordings(demo)
    steady = calibrate_sessions(trials, params=SegmentationParams())["S-1"]
    # One rest for the whole session (the simulator's): nothing is followed.
    assert steady.rest_track == {} and steady.trial_rest == {}
    settled = trial_recordings(settle_arms(demo, sd_m=0.05, random_state=0))
    moved = calibrate_sessions(settled, params=SegmentationParams())["S-1"]
    assert len(moved.rest_track) == len(moved.trial_rest) == len(trials)
    for t, s in zip(trials, settled, strict=True):
        # Each trial's rest moved with its arms; the rest around each frame too.
        shift = np.nanmedian(s.robot_joints - t.robot_joints, axis=0)
        np.testing.assert_allclose(
            moved.trial_rest[t.trial_index] - steady.rest_posture, shift, atol=0.01
        )
        np.testing.assert_allclose(
            moved.rest_track[t.trial_index].mean(axis=0) - steady.rest_posture, shift, atol=0.01
        )
    want = _flat(_settled_spans(trials, SegmentationParams()))
    followed = _f1(_flat(_settled_spans(settled, SegmentationParams())), want)
    # One rest for the session: a trial whose hands settled elsewhere looks like a held pose,
    # or the threshold widens until held poses look like rest.
    fixed = SegmentationParams(moving_rest=False)
    assert calibrate_sessions(settled, params=fixed)["S-1"].posture_threshold > (
        1.2 * steady.posture_threshold
    )
    one_rest = _f1(_flat(_settled_spans(settled, fixed)), want)
    assert followed >= 0.98 and one_rest < followed, (followed, one_rest)


def _flat(spans: list[list[tuple[float, float]]]) -> list[tuple[float, float]]:
    return [s for trial in spans for s in trial]


def _f1(found: list[tuple[float, float]], true: list[tuple[float, float]]) -> float:
    return 2 * len(match_actions(found, true)) / (len(found) + len(true))


def test_a_rest_that_moves_at_random_moments_is_followed_too() -> None:
    demo = simulate_session(session_id="S-1", participant="P01", wizard="W1", random_state=4)
    trials = trial_recordings(demo)
    moved = trial_recordings(settle_arms(demo, sd_m=0.03, at="random", random_state=2))
    assert calibrate_sessions(moved, params=SegmentationParams())["S-1"].rest_track
    want = _flat(_settled_spans(trials, SegmentationParams()))
    got = _flat(_settled_spans(moved, SegmentationParams()))
    # Segmentation stays close (measured 0.944; with one rest 1.0 here, 0.94-1.0 either way
    # over three sessions and two draws): a settling next to an action can still lengthen it,
    # or a settling followed a moment late read as a held pose.
    assert _f1(got, want) >= 0.92


def test_a_fast_robot_stream_is_learned_at_20_hz() -> None:
    from backend.learning.recordings import ANALYSIS_RATE_HZ, analysis_stream

    demo = simulate_session(session_id="S-1", participant="P01", wizard="W1", random_state=5)
    assert analysis_stream(demo.robot_joints) is demo.robot_joints  # 20 Hz stays as it is
    up = interpolate_up(demo, rate_hz=120.0)
    back = analysis_stream(up.robot_joints)
    assert back.rate_hz == ANALYSIS_RATE_HZ and back.n_frames == demo.robot_joints.n_frames
    np.testing.assert_array_equal(back.lost, demo.robot_joints.lost)
    np.testing.assert_allclose(back.frames, demo.robot_joints.frames, atol=1e-9)
    # Interpolated frames are not each a new measurement: the tracker's noise is no longer
    # white, and at its own rate the noise model read it 4x too low and the whole trial as
    # motion (segmentation F1 0.81 on seed 0's 16 sessions). At 20 Hz, the same actions.
    trials = trial_recordings(demo)
    assert {t.robot_rate_hz for t in trial_recordings(up)} == {ANALYSIS_RATE_HZ}
    want = _flat(_settled_spans(trials, SegmentationParams()))
    got = _flat(_settled_spans(trial_recordings(up), SegmentationParams()))
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_the_speed_threshold_is_read_from_measured_frames_only() -> None:
    from backend.simulation import lose_tracking

    params = SegmentationParams()
    demo = simulate_session(session_id="S-1", participant="P01", wizard="W1", random_state=8)
    gone = lose_tracking(demo, bursts=9, burst_s=2.0, random_state=0)
    whole = calibrate_sessions(trial_recordings(demo), params=params)["S-1"]
    gaps = calibrate_sessions(trial_recordings(gone), params=params)["S-1"]
    # Across a gap the interpolated joints have no residual and move at a constant speed or
    # not at all: counted, they read the noise 23 % low and put the log-speed Otsu cut at 0,
    # so the threshold was the noise floor alone. Measured: cut 0.341, floor 0.263, both
    # the same with 18 s lost.
    assert whole.activity_threshold > 1.2 * params.noise_factor * whole.noise_level
    assert gaps.noise_level == pytest.approx(whole.noise_level, rel=0.02)
    assert gaps.activity_threshold == pytest.approx(whole.activity_threshold, rel=0.02)
