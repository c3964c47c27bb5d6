"""Simulated people moving as real recorded subjects (``SimulationConfig.recorded_gestures``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from backend.demonstrations import read_bundle
from backend.learning.metrics import score_clustering
from backend.learning.pipeline import learn_behavior_model
from backend.learning.recordings import trial_recordings
from backend.simulation import SimulatedParticipant, SimulationConfig, simulate_dataset
from backend.simulation.__main__ import main as cli_main
from backend.simulation.motion import LEFT, RIGHT
from backend.simulation.recorded import RECORDED_CLASS, GestureRecordings, load_recordings
from tests.shared_data import MSR_PATH


@pytest.fixture(scope="module")
def recordings() -> GestureRecordings:
    if not MSR_PATH.exists():
        pytest.skip(f"{MSR_PATH} is not available")
    return load_recordings(str(MSR_PATH))


def _cfg(**kw: object) -> SimulationConfig:
    return SimulationConfig(recorded_gestures=str(MSR_PATH), **kw)  # type: ignore[arg-type]


def test_a_populations_people_move_as_distinct_subjects(recordings: GestureRecordings) -> None:
    for seed in range(5):
        cast = [
            recordings.subject_for("participant", f"P0{k}", population_seed=seed)
            for k in range(1, 5)
        ]
        cast += [recordings.subject_for("wizard", f"W{k}", population_seed=seed) for k in (1, 2)]
        assert len(set(cast)) == len(cast), (seed, cast)
        # Every subject cast recorded every class the simulator draws (none borrows motion).
        for s in cast:
            assert all(recordings._by.get((c, s)) for c in RECORDED_CLASS.values())
    same = recordings.subject_for("participant", "P01", population_seed=0)
    assert same == recordings.subject_for("participant", "P01", population_seed=0)


def test_a_take_is_fitted_to_the_persons_body(recordings: GestureRecordings) -> None:
    child = SimulatedParticipant("P02", config=_cfg())
    body = child.body
    assert body.recorded is not None
    rest = body.rest_frames(1)[0]

    def take(name: str, side: int) -> np.ndarray | None:
        return recordings.frames(
            name,
            subject=body.recorded[1] if body.recorded else -1,
            rest=rest,
            forearm_m=body.fore_m,
            side=side,
            speed=1.0,
            rate_hz=20.0,
            rng=np.random.default_rng(0),
        )

    f = take("wave", RIGHT)
    assert f is not None and f.shape[1] == 12
    np.testing.assert_allclose(f[0], rest)  # starts and ends at the person's own rest
    np.testing.assert_allclose(f[-1], rest)
    # The forearm (hand to elbow) is the person's, not the recorded subject's.
    moving = f[len(f) // 4 : 3 * len(f) // 4]
    fore = np.median(np.linalg.norm(moving[:, 6:9] - moving[:, 9:12], axis=1))
    assert fore == pytest.approx(body.fore_m, rel=0.15)
    # A high arm wave: the right hand goes above the shoulders, the left stays low.
    assert moving[:, 8].max() > 0.2 and moving[:, 2].max() < -0.2
    # With the left arm it is the mirror image.
    left = take("wave", LEFT)
    assert left is not None
    mid = left[len(left) // 4 : 3 * len(left) // 4]
    assert mid[:, 2].max() > 0.2 and mid[:, 8].max() < -0.2
    # A gesture without a recorded class is left to the keyframes.
    assert take("sad_face", RIGHT) is None


def test_answers_are_recorded_takes_and_fidgets_stay_keyframed(
    recordings: GestureRecordings,
) -> None:
    rng = np.random.default_rng(3)
    real = SimulatedParticipant("P01", config=_cfg())
    keyed = SimulatedParticipant("P01")
    wave = real.respond(
        skill="imitation_wave", behavior="sd", after_s=0.0, rng=rng, outcome="correct"
    )
    assert wave.gesture == "wave" and wave.motion is not None
    # The recorded wave is the subject's high arm wave: as long as one of their takes
    # (within the person's tempo and the per-repetition stretch), not a keyframed wave.
    subject = real.body.recorded[1] if real.body.recorded else -1
    takes = recordings._takes("high_arm_wave", subject)
    span_s = [(len(t.frames) - 1) / t.rate_hz for t in takes]
    got_s = (len(wave.motion) - 1) / 20.0 - 2 * 0.25
    speed = real.style.speed
    assert min(span_s) / speed / 1.25 <= got_s <= max(span_s) / speed / 0.8
    keyed_wave = keyed.respond(
        skill="imitation_wave",
        behavior="sd",
        after_s=0.0,
        rng=np.random.default_rng(3),
        outcome="correct",
    )
    assert keyed_wave.motion is not None and keyed_wave.motion.shape != wave.motion.shape
    # A fidget has no recorded class: the same keyframes with or without recordings.
    a = real.fidget_frames(np.random.default_rng(9))
    b = keyed.fidget_frames(np.random.default_rng(9))
    np.testing.assert_array_equal(a, b)


def test_a_dataset_with_recorded_gestures_is_a_valid_dataset() -> None:
    if not MSR_PATH.exists():
        pytest.skip(f"{MSR_PATH} is not available")
    demos = simulate_dataset(n_participants=2, n_sessions=1, n_trials=6, config=_cfg())
    plain = simulate_dataset(n_participants=2, n_sessions=1, n_trials=6)
    for d, p in zip(demos, plain, strict=True):
        # Same protocol (the schedule and the speech), other motion.
        assert [t["skill"] for t in d.annotations["trials"]] == [
            t["skill"] for t in p.annotations["trials"]
        ]
        frames = d.robot_joints.frames
        assert np.isfinite(frames[~np.isnan(frames)]).all()
    assert any(
        not np.array_equal(d.child_joints.frames, p.child_joints.frames, equal_nan=True)
        for d, p in zip(demos, plain, strict=True)
    )


def test_a_bad_recordings_file_is_refused_naming_the_take(tmp_path) -> None:
    with pytest.raises(ValueError, match="no such file"):
        SimulationConfig(recorded_gestures=str(tmp_path / "missing.json"))
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match="format must be"):
        GestureRecordings.read(wrong)
    bad = tmp_path / "bad.json"
    row = [0.0] * 12
    bad.write_text(
        json.dumps(
            {
                "format": "tlfd.gestures/1",
                "gestures": [
                    {"label": "wave", "subject": 1, "rate_hz": 20.0, "frames": [row, row]},
                    {"label": "wave", "subject": 1, "rate_hz": 20.0, "frames": [row[:11], row]},
                ],
            }
        )
    )
    with pytest.raises(ValueError, match=r"gestures\[1\]"):
        GestureRecordings.read(bad)
    empty = tmp_path / "empty.json"
    empty.write_text(json.dumps({"format": "tlfd.gestures/1", "gestures": []}))
    with pytest.raises(ValueError, match="no takes"):
        GestureRecordings.read(empty)


def test_the_cli_writes_a_recorded_gesture_dataset(tmp_path) -> None:
    if not MSR_PATH.exists():
        pytest.skip(f"{MSR_PATH} is not available")
    args = ["--out", str(tmp_path), "--participants", "1", "--sessions", "1", "--trials", "2"]
    assert cli_main([*args, "--recorded-gestures", str(MSR_PATH)]) == 0
    (written,) = sorted(tmp_path.iterdir())
    assert len(read_bundle(written).trials()) == 2
    with pytest.raises(SystemExit):  # argparse's error: names the missing file
        cli_main([*args, "--recorded-gestures", str(tmp_path / "missing.json")])


def test_learning_holds_up_on_real_gestures(embedder) -> None:
    """72 trials whose gestural skills are taught and answered with MSR Action3D takes (the
    wizard and each child one recorded subject). Measured when written (seeds 0-5): skills
    0.949-0.992, behaviors 0.930-0.977, segmentation F1 0.972-0.989; seed 2 gave 0.961 /
    0.956 / 0.989."""
    if not MSR_PATH.exists():
        pytest.skip(f"{MSR_PATH} is not available")
    demos = simulate_dataset(n_participants=4, n_sessions=2, random_state=2, config=_cfg())
    trials = [t for d in demos for t in trial_recordings(d)]
    scores = score_clustering(demos, learn_behavior_model(trials, embedder=embedder).model)
    assert scores["segmentation"]["f1"] >= 0.95
    assert scores["skills"]["accuracy"] >= 0.92
    assert scores["behaviors"]["accuracy"] >= 0.9
