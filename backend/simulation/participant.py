"""The simulated participant: how a child answers the robot's behaviors in a DTT trial.

Separate from the session generator so the live console can drive it too: give it the
behavior the robot just delivered and a random generator, and it decides the response
(``correct``, ``incorrect`` or ``none``) and produces the child's joint frames and
recognised phrases with their timing.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from backend.demonstrations.bundle import JointStream, Phrase
from backend.simulation.config import SKILLS, SimulationConfig, response_kind
from backend.simulation.motion import Body, MotionStyle, gesture_frames
from backend.simulation.recorded import recorded_person
from backend.simulation.speech import REWARDS, child_answer, recognise, speech_duration_s
from backend.simulation.streams import render_stream

OUTCOMES = ("correct", "incorrect", "none")
TARGET_GESTURE = {
    "imitation_touch_head": "touch_head",
    "imitation_raise_arms": "raise_arms",
    "imitation_wave": "wave",
    "instruction_wave": "wave",
    "instruction_touch_head": "touch_head",
}
_WRONG_GESTURES = {
    "wave": ("touch_head", "raise_arms", "clap", "raise_one", "partial_wave", "touch_nose"),
    "touch_head": (
        "wave",
        "raise_arms",
        "touch_nose",
        "partial_touch_head",
        "clap",
        "hand_to_mouth",
    ),
    "raise_arms": ("wave", "touch_head", "raise_one", "clap", "point"),
}
FIDGETS = ("scratch", "hand_to_mouth", "swing", "touch_nose")


def behavior_kind(behavior: str) -> str:
    """``sd``, ``prompt`` or ``reward`` for a behavior label as the console may name it
    (``sd``, ``sd_2``, ``prompt``, ``prompt_verbal``, ``error_correction``, ``praise``, ...)."""
    b = behavior.lower()
    if b.startswith(("sd", "s^d", "discriminative")):
        return "sd"
    if b.startswith(("prompt", "error_correction", "correction")):
        return "prompt"
    return "reward"


def person_rng(name: str, population_seed: int) -> np.random.Generator:
    """The generator of a person's fixed traits: the same name gives the same person."""
    return np.random.default_rng([population_seed, zlib.crc32(name.encode())])


@dataclass(frozen=True, eq=False)  # holds arrays: identity, not value, equality
class ParticipantResponse:
    """What the child did after one robot behavior; times in seconds on the session clock.

    ``motion`` holds clean ``(n, 12)`` frames (no sway or tracker noise yet) starting at
    ``motion_start_s``; ``start_s``/``end_s`` span the response itself (``None`` when the
    child did nothing, which still may include fidgeting in ``motion``).
    """

    outcome: str
    start_s: float | None
    end_s: float | None
    phrases: tuple[Phrase, ...] = ()
    motion: np.ndarray | None = field(default=None, repr=False)
    motion_start_s: float | None = None
    gesture: str | None = None
    reward: str | None = None

    @property
    def last_s(self) -> float | None:
        """The end of everything the response holds (phrases, motion), or ``None``."""
        ends = [p.end for p in self.phrases]
        if self.end_s is not None:
            ends.append(self.end_s)
        return max(ends) if ends else None


class SimulatedParticipant:
    """A child (or an adult imitating one) with fixed traits drawn from their name.

    Traits: body and gesture style, a personal share of correct first responses around
    ``config.share_correct``, response latency, how often answers are full sentences, and
    a favourite reward for manding.
    """

    def __init__(
        self, name: str, *, config: SimulationConfig | None = None, population_seed: int = 0
    ) -> None:
        self.name = name
        self.config = config or SimulationConfig()
        cfg = self.config
        # Separate streams for body and behavior, so a change to one leaves the other alone.
        self.style = MotionStyle.draw(
            person_rng(f"participant/{name}/body", population_seed),
            arm_m=cfg.child_arm_m,
            arm_spread=cfg.arm_spread,
        )
        self.body = Body(
            self.style,
            recorded=recorded_person(
                cfg.recorded_gestures,
                role="participant",
                name=name,
                population_seed=population_seed,
            ),
        )
        rng = person_rng(f"participant/{name}/behavior", population_seed)
        self.p_correct = float(
            np.clip(rng.normal(cfg.share_correct, cfg.participant_spread), 0.0, 1.0)
        )
        self.p_incorrect_of_rest = float(
            np.clip(rng.normal(cfg.share_incorrect_of_rest, 0.1), 0.0, 1.0)
        )
        self.p_correct_after_prompt = float(
            np.clip(rng.normal(cfg.share_correct_after_prompt, cfg.participant_spread), 0.0, 1.0)
        )
        self.latency_s = float(rng.uniform(0.7, 1.6))
        self.verbose = float(rng.uniform(0.1, 0.7))
        self.words_per_s = float(rng.uniform(1.8, 3.0))
        self.reward_weights = rng.dirichlet(np.full(len(REWARDS), 1.5))
        self.thanks_rate = float(rng.uniform(0.05, 0.3))
        self.early_rate = float(rng.uniform(0.0, 0.12))

    # -- decisions ---------------------------------------------------------------------

    def decide(self, *, skill: str, behavior: str, rng: np.random.Generator) -> str:
        """The outcome of the answer to ``behavior``: after an S^D the child's first try,
        after a prompt (or error correction) a likelier-correct retry."""
        kind = behavior_kind(behavior)
        if kind == "reward":
            raise ValueError(f"{behavior!r} asks for no answer; decide() is for sd and prompts")
        p = self.p_correct_after_prompt if kind == "prompt" else self.p_correct
        if rng.random() < p:
            return "correct"
        return "incorrect" if rng.random() < self.p_incorrect_of_rest else "none"

    def respond(
        self,
        *,
        skill: str,
        behavior: str,
        after_s: float,
        rng: np.random.Generator,
        outcome: str | None = None,
    ) -> ParticipantResponse:
        """React to the robot behavior that ended at ``after_s``.

        For ``sd`` and ``prompt`` (see :func:`behavior_kind`) the child answers (``outcome``
        forces the decision); after praise or a reward the child may only say thanks
        (outcome ``none``). ``skill`` is one of :data:`~backend.simulation.config.SKILLS`.
        """
        cfg = self.config
        rate = cfg.child_rate_hz or cfg.rate_hz
        if skill not in SKILLS:
            raise ValueError(f"unknown skill {skill!r}; known: {', '.join(SKILLS)}")
        if behavior_kind(behavior) == "reward":
            if rng.random() < self.thanks_rate:
                text = str(rng.choice(("yay", "thank you", "yes", "cool", "thanks")))
                t0 = after_s + float(rng.uniform(0.3, 1.0))
                phrases, _ = self._say(text, t0, rng)
                return ParticipantResponse("none", None, None, phrases)
            return ParticipantResponse("none", None, None)

        outcome = outcome or self.decide(skill=skill, behavior=behavior, rng=rng)
        if outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {OUTCOMES}, got {outcome!r}")
        # The latency must leave the answer inside the wizard's shortest response window.
        onset = after_s + float(
            np.clip(
                rng.lognormal(np.log(self.latency_s), 0.35), 0.3, cfg.response_window_s[0] - 0.4
            )
        )
        if rng.random() < self.early_rate:  # answers before the robot has quite finished
            onset = after_s - float(rng.uniform(0.1, 0.4))

        if outcome == "none":
            if rng.random() < 0.3:  # not answering is not sitting still
                frames = gesture_frames(self.body, str(rng.choice(FIDGETS)), rate_hz=rate, rng=rng)
                return ParticipantResponse("none", None, None, motion=frames, motion_start_s=onset)
            return ParticipantResponse("none", None, None)

        correct = outcome == "correct"
        if response_kind(skill) == "verbal":
            reward = None
            if skill == "manding" and correct:
                reward = str(rng.choice(REWARDS, p=self.reward_weights))
            text = child_answer(
                skill=skill, correct=correct, reward=reward, rng=rng, verbose=self.verbose
            )
            phrases, end = self._say(text, onset, rng)
            return ParticipantResponse(outcome, onset, end, phrases, reward=reward)

        target = TARGET_GESTURE[skill]
        if not correct and rng.random() < 0.12:  # refusing in words instead of moving
            text = str(rng.choice(("no", "i don't want to", "no no")))
            phrases, end = self._say(text, onset, rng)
            return ParticipantResponse(outcome, onset, end, phrases)
        gesture = target if correct else str(rng.choice(_WRONG_GESTURES[target]))
        frames = gesture_frames(self.body, gesture, rate_hz=rate, rng=rng)
        end = onset + len(frames) / rate
        phrases = ()
        if rng.random() < 0.1:
            phrases, _ = self._say(str(rng.choice(("like this", "okay", "look"))), onset + 0.3, rng)
        return ParticipantResponse(outcome, onset, end, phrases, frames, onset, gesture)

    def fidget_frames(self, rng: np.random.Generator) -> np.ndarray:
        """A short idle movement (scratching, hand to mouth, arm swinging), clean frames."""
        rate = self.config.child_rate_hz or self.config.rate_hz
        return gesture_frames(self.body, str(rng.choice(FIDGETS)), rate_hz=rate, rng=rng)

    def track(
        self,
        responses: Sequence[ParticipantResponse],
        *,
        start_s: float,
        end_s: float,
        rng: np.random.Generator,
        fidget: bool = True,
    ) -> JointStream:
        """The child's tracked joints over ``[start_s, end_s)``: rest, the responses' motion,
        fidgeting (``config.child_fidgets_per_min``), sway and tracker noise (the config's
        jitter, gaps and swaps). The session generator renders whole sessions with it; a live
        console can render each response window."""
        cfg = self.config
        motions = [
            (r.motion_start_s, r.motion)
            for r in responses
            if r.motion is not None and r.motion_start_s is not None
        ]
        return render_stream(
            self.body,
            motions,
            start_s=start_s,
            end_s=end_s,
            rate_hz=cfg.child_rate_hz or cfg.rate_hz,
            jitter_m=cfg.tracker_jitter_m,
            config=cfg,
            rng=rng,
            fidget=(lambda: self.fidget_frames(rng)) if fidget else None,
            fidgets_per_min=cfg.child_fidgets_per_min,
        )

    def _say(
        self, text: str, start_s: float, rng: np.random.Generator
    ) -> tuple[tuple[Phrase, ...], float]:
        """The recognised phrase (none if the recogniser missed it) and the true speech end."""
        cfg = self.config
        end = start_s + speech_duration_s(text, words_per_s=self.words_per_s, rng=rng)
        if rng.random() < cfg.stt_drop_rate:
            return (), end
        return (
            recognise(text, start_s=start_s, end_s=end, error_rate=cfg.stt_error_rate, rng=rng),
        ), end
