"""The simulator's knobs: one frozen dataclass, defaults matching the paper's recordings."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

SKILLS: tuple[str, ...] = (
    "emotion_sad", "emotion_happy", "emotion_angry", "manding",
    "imitation_touch_head", "imitation_raise_arms", "imitation_wave",
    "instruction_wave", "instruction_touch_head",
    "wh_plane", "wh_time", "wh_cow",
)  # fmt: skip
VERBAL_SKILLS = frozenset(s for s in SKILLS if s.startswith(("emotion_", "wh_")) or s == "manding")

NAO_ARM_M = 0.21  # NAO shoulder-to-hand (upper arm 105 mm + forearm and hand ~110 mm)


def response_kind(skill: str) -> str:
    """``verbal`` or ``gestural``: what kind of answer the skill asks of the child."""
    return "verbal" if skill in VERBAL_SKILLS else "gestural"


@dataclass(frozen=True)
class SimulationConfig:
    """Knobs of the session simulator. Lengths in metres, times in seconds, rates per frame.

    Person traits (arm length, gesture style, wording preferences) are drawn from the
    person's name and ``population_seed``, so "P01" is the same child in every session;
    everything else comes from the session's ``random_state``.
    """

    rate_hz: float = 20.0
    child_rate_hz: float | None = None  # None: same as rate_hz
    wizard_arm_m: float = 0.62
    child_arm_m: float = 0.57  # the paper's "children" were adults imitating children
    arm_spread: float = 0.06  # relative per-person spread of arm length
    robot_scale: bool = False  # robot stream as NAO-sized motion (~0.21 m arms)
    tracker_jitter_m: float = 0.006  # per-axis sd; idle MSR Action3D hands jitter about so
    dropout_rate: float = 0.02  # share of frames lost whole (in bursts)
    partial_null_rate: float = 0.01  # share of frames with one joint lost
    dropout_burst_s: float = 0.5  # mean length of a lost run
    swaps_per_min: float = 0.4  # left/right or hand/elbow swap glitches
    outliers_per_min: float = 2.0  # one-joint jumps of 5-15 cm for a frame or two
    stt_error_rate: float = 0.1  # share of phrases with word errors (paper: ~10% hidden)
    stt_drop_rate: float = 0.01  # share of utterances the recogniser misses entirely
    stt_split_rate: float = 0.02  # share of utterances recognised as two phrases
    share_correct: float = 0.5  # first responses that are correct (paper: half)
    share_incorrect_of_rest: float = 0.6  # of the non-correct: incorrect vs no response
    share_correct_after_prompt: float = 0.65
    participant_spread: float = 0.05  # per-participant spread (the paper's actors kept to ~half)
    wording: str = "standard"  # "standard", "alternative" (different words), or "mixed"
    skills: tuple[str, ...] = SKILLS
    n_wizards: int = 1  # the paper had one wizard; more gives W1, W2, ... over participants
    response_window_s: tuple[float, float] = (3.0, 6.0)
    praise_gesture_rate: float = 0.3  # praise with a clap or thumbs-up
    talk_gesture_rate: float = 0.2  # speech-only actions with a small beat gesture
    wizard_fidgets_per_min: float = 0.8  # stray wizard motion between actions (not actions)
    child_fidgets_per_min: float = 2.0
    max_corrections: int = 3  # prompts / error corrections before the trial is given up
    population_seed: int | None = None  # None: 0 in simulate_session, the seed in simulate_dataset
    # A tlfd.gestures/1 file (e.g. shared/data/msr-action3d-arm-gestures.json): the gestures
    # it has a class for are real recordings (backend.simulation.recorded); None: keyframed.
    recorded_gestures: str | None = None

    def __post_init__(self) -> None:
        unknown = [s for s in self.skills if s not in SKILLS]
        if unknown or not self.skills:
            raise ValueError(
                f"skills must be a non-empty subset of {SKILLS}, got unknown {unknown}"
            )
        if self.wording not in ("standard", "alternative", "mixed"):
            raise ValueError(
                f"wording must be 'standard', 'alternative' or 'mixed', got {self.wording!r}"
            )
        for name in ("dropout_rate", "partial_null_rate"):
            if not 0.0 <= getattr(self, name) <= 0.5:
                raise ValueError(f"{name} must lie in [0, 0.5]")
        for name in (
            "stt_error_rate",
            "stt_drop_rate",
            "stt_split_rate",
            "share_correct",
            "share_incorrect_of_rest",
            "share_correct_after_prompt",
        ):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1]")
        if self.rate_hz <= 0 or (self.child_rate_hz is not None and self.child_rate_hz <= 0):
            raise ValueError("rates must be positive")
        if self.n_wizards < 1 or self.max_corrections < 1:
            raise ValueError("n_wizards and max_corrections must be at least 1")
        if self.recorded_gestures is not None and not Path(self.recorded_gestures).is_file():
            raise ValueError(f"recorded_gestures: no such file {self.recorded_gestures!r}")
        lo, hi = self.response_window_s
        if not 0.5 <= lo <= hi:
            raise ValueError("response_window_s must be (lo, hi) with 0.5 <= lo <= hi")
