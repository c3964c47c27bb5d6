"""Seeded simulation of Wizard-of-Oz DTT sessions in the bundle format, with annotations.

The bundled dataset of the project (``tlfd demo``, the tests) and the participant the live
console can talk to. It follows the paper's protocol (§III-A):

* **Trials.** A session holds ``n_trials`` (9) trials, each teaching one of 12 target skills:
  ``emotion_sad|happy|angry`` (one shared S^D, "how am i feeling", told apart only by the
  robot's body display: sad = hands to face or slumped, held; happy = arms up, bouncing;
  angry = crossed arms, hands on hips or shaking fists), ``manding`` (game, video or song;
  rewarded with a ``reward`` event and "here is your song"), ``imitation_touch_head|
  raise_arms|wave`` ("do this" + the gesture), ``instruction_wave|touch_head`` (words only)
  and ``wh_plane|time|cow``. The wizard toggles ``trial_start``, delivers the S^D, waits a
  3-6 s response window, then: correct -> praise (varied wording, sometimes a clap or a
  thumbs-up) or the named reward; no response -> prompt (the answer said or modelled, with a
  ``prompt_level`` event 1-4, escalating); incorrect -> error correction = the S^D again
  then the prompt, annotated as two actions ``sd`` + ``prompt`` (a learner cannot tell that
  S^D from the first). At most ``max_corrections`` (3) corrections, then the trial ends
  without a reward.
* **Annotations.** ``trials[i]`` = skill + response kind (verbal / gestural); ``actions`` =
  every robot action {start, end, skill, behavior}, its true span being the union of its
  speech and gesture spans. Behaviors: ``sd``, ``prompt``, ``praise``, ``reward_game|video|
  song``. Stray wizard motion between actions (``wizard_fidgets_per_min``) is not an action.
* **Streams.** Robot = the wizard's tracked upper body (hands and elbows, body frame,
  metres): rest with arms hanging, postural sway, minimum-jerk gestures through two-link IK,
  per-person style (arm length, amplitude, speed, handedness) and per-repetition variation;
  ``robot_scale`` gives NAO-sized motion (0.21 m arms). Child = the participant's upper body
  (its own scale): gestural answers, wrong gestures, fidgeting. Each person favours their
  own versions of a gesture (a forearm, overhead, low or wrist wave; top, side or forehead
  head touch) and is seen through a slightly tilted tracker frame. Both streams get jitter
  (``tracker_jitter_m``), bursts of lost frames (``dropout_rate``), partial nulls,
  left/right swap glitches and one-joint outliers.
* **Speech.** Lower-case speech-to-text with word errors (``stt_error_rate``), missed
  utterances and split phrases; the wizard's wording varies per repetition and per wizard
  (``wording="alternative"`` = a wizard who words everything differently).

Person traits come from the name and ``population_seed``; all else from ``random_state``.
``python -m backend.simulation --out DIR`` writes the default dataset.
"""

from backend.simulation.config import SKILLS, SimulationConfig, response_kind
from backend.simulation.participant import OUTCOMES, ParticipantResponse, SimulatedParticipant
from backend.simulation.session import (
    SimulatedWizard,
    TrueResponse,
    simulate_dataset,
    simulate_session,
    write_dataset,
)
from backend.simulation.settling import settle_arms
from backend.simulation.tracking import interpolate_up, lose_tracking

__all__ = [
    "OUTCOMES",
    "SKILLS",
    "ParticipantResponse",
    "SimulatedParticipant",
    "SimulatedWizard",
    "SimulationConfig",
    "TrueResponse",
    "interpolate_up",
    "lose_tracking",
    "response_kind",
    "settle_arms",
    "simulate_dataset",
    "simulate_session",
    "write_dataset",
]
