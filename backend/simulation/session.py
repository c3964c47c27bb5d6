"""The session generator: a wizard delivering DTT trials to a :class:`SimulatedParticipant`."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np

from backend.demonstrations.bundle import (
    Demonstration,
    Event,
    JointStream,
    Phrase,
    SessionInfo,
    write_bundle,
)
from backend.simulation.config import NAO_ARM_M, SimulationConfig, response_kind
from backend.simulation.motion import Body, MotionStyle, gesture_frames
from backend.simulation.participant import (
    TARGET_GESTURE,
    ParticipantResponse,
    SimulatedParticipant,
    person_rng,
)
from backend.simulation.recorded import recorded_person
from backend.simulation.speech import WizardVoice, recognise
from backend.simulation.streams import render_stream


@dataclass(frozen=True, eq=False)  # holds arrays: identity, not value, equality
class _Performed:
    """One robot action as the wizard performed it (true spans, before recognition)."""

    skill: str
    behavior: str
    start_s: float
    end_s: float
    text: str | None
    speech: tuple[float, float] | None
    gesture: str | None
    gesture_start_s: float | None
    frames: np.ndarray | None


@dataclass(frozen=True)
class TrueResponse:
    """What the simulated child actually did after an S^D or a prompt: ground truth that a
    recording lacks (the annotations label the robot's actions, not the child's answers), for
    reading a policy's errors by the response it had to read.

    ``behavior_start_s`` is the start of the robot action answered (as its annotation has
    it, ms-rounded); ``outcome`` one of :data:`~backend.simulation.participant.OUTCOMES`;
    ``answer`` what the child did: the gesture's name (right or wrong), ``"words"`` (an
    answer in words, or a refusal in words to a gestural skill; said, if perhaps not
    recognised), ``"fidget"`` (no answer, but moving) or ``"nothing"``.
    """

    session_id: str
    trial_index: int
    behavior: str
    behavior_start_s: float
    outcome: str
    answer: str


def _answer_of(resp: ParticipantResponse) -> str:
    """:attr:`TrueResponse.answer` of a response to an S^D or a prompt."""
    if resp.gesture is not None:
        return resp.gesture
    if resp.outcome != "none":
        return "words"  # an answer in words, or a refusal in words to a gestural skill
    return "fidget" if resp.motion is not None else "nothing"


class SimulatedWizard:
    """The therapist teleoperating the robot: body, voice, and delivery habits (from the name)."""

    def __init__(self, name: str, *, config: SimulationConfig, population_seed: int = 0) -> None:
        self.name = name
        self.config = config
        style = MotionStyle.draw(
            person_rng(f"wizard/{name}/body", population_seed),
            arm_m=config.wizard_arm_m,
            arm_spread=config.arm_spread,
        )
        rng = person_rng(f"wizard/{name}/behavior", population_seed)
        if config.robot_scale:
            # The NAO's own joints: the wizard's motion scaled to its 0.21 m arms.
            style = replace(style, arm_m=NAO_ARM_M * style.arm_m / config.wizard_arm_m)
        self.style = style
        self.body = Body(
            style,
            recorded=recorded_person(
                config.recorded_gestures, role="wizard", name=name, population_seed=population_seed
            ),
        )
        wording = config.wording
        if wording == "mixed":
            wording = "standard" if rng.random() < 0.5 else "alternative"
        self.voice = WizardVoice(wording=wording, rng=rng)
        self.p_sad_face = float(rng.uniform(0.2, 0.8))
        self.angry_weights = rng.dirichlet(np.ones(3))
        self.praise_gesture_rate = float(
            np.clip(rng.normal(config.praise_gesture_rate, 0.08), 0.0, 1.0)
        )
        self.talk_gesture_rate = float(
            np.clip(rng.normal(config.talk_gesture_rate, 0.06), 0.0, 1.0)
        )
        self.prompt_base_level = int(rng.integers(1, 3))
        self.reaction_s = float(rng.uniform(0.6, 1.2))
        self.redisplay_on_prompt = float(rng.uniform(0.3, 0.8))

    def perform(
        self, *, skill: str, behavior: str, start_s: float, rng: np.random.Generator
    ) -> _Performed:
        """One action starting at ``start_s``: what is said and which gesture goes with it."""
        rate = self.config.rate_hz
        text = self.voice.phrase(skill=skill, behavior=behavior, rng=rng)
        speech_s = self.voice.duration_s(text, rng)
        gesture: str | None = None
        lead_s = 0.0  # gesture onset relative to the speech onset
        if behavior == "sd" or (
            behavior == "prompt"
            and skill.startswith("emotion_")
            and rng.random() < self.redisplay_on_prompt
        ):
            if skill.startswith("emotion_"):
                gesture = self._emotion_display(skill, rng)
                lead_s = float(rng.uniform(-0.5, 0.5))
            elif skill.startswith("imitation_"):
                gesture = TARGET_GESTURE[skill]
                lead_s = float(rng.uniform(0.3, 0.9)) * speech_s  # "do this", then the model
            elif skill == "manding" and rng.random() < 0.35:
                gesture = "palms_up"
                lead_s = float(rng.uniform(-0.2, 0.3))
        if behavior == "prompt" and skill in TARGET_GESTURE:
            gesture = TARGET_GESTURE[skill]
            lead_s = float(rng.uniform(-0.6, 0.4))
        elif behavior == "praise" and rng.random() < self.praise_gesture_rate:
            gesture = "clap" if rng.random() < 0.5 else "thumbs_up"
            lead_s = float(rng.uniform(-0.3, 0.3))
        elif behavior.startswith("reward_") and rng.random() < 0.3:
            gesture = "offer"
            lead_s = float(rng.uniform(-0.2, 0.4))
        if gesture is None and rng.random() < self.talk_gesture_rate:
            gesture = "beat"
            lead_s = float(rng.uniform(0.0, 0.4))

        frames = gesture_frames(self.body, gesture, rate_hz=rate, rng=rng) if gesture else None
        speech0 = start_s + max(0.0, -lead_s) if gesture else start_s
        gesture0 = speech0 + lead_s if gesture else None
        end = speech0 + speech_s
        if frames is not None and gesture0 is not None:
            end = max(end, gesture0 + (len(frames) - 1) / rate)
        return _Performed(
            skill,
            behavior,
            start_s,
            end,
            text,
            (speech0, speech0 + speech_s),
            gesture,
            gesture0,
            frames,
        )

    def _emotion_display(self, skill: str, rng: np.random.Generator) -> str:
        if skill == "emotion_sad":
            return "sad_face" if rng.random() < self.p_sad_face else "sad_slump"
        if skill == "emotion_happy":
            return "happy"
        return str(rng.choice(("angry_cross", "angry_hips", "angry_fists"), p=self.angry_weights))


def _rng(random_state: int | np.random.Generator) -> np.random.Generator:
    return (
        random_state
        if isinstance(random_state, np.random.Generator)
        else np.random.default_rng(random_state)
    )


def simulate_session(
    *,
    session_id: str,
    participant: str,
    wizard: str,
    n_trials: int = 9,
    random_state: int | np.random.Generator,
    config: SimulationConfig | None = None,
    recorded_at: str | None = None,
    true_responses: list[TrueResponse] | None = None,
) -> Demonstration:
    """One annotated Wizard-of-Oz DTT session of ``n_trials`` trials.

    Skills are drawn without repetition from ``config.skills`` (cycling when more trials
    than skills are asked for). The participant's and the wizard's fixed traits come from
    their names and ``config.population_seed`` (0 when unset); everything else from
    ``random_state``. ``true_responses``, if given, gets a :class:`TrueResponse` per answer
    the child gave (or did not give) to an S^D or a prompt.
    """
    if n_trials < 1:
        raise ValueError(f"n_trials must be at least 1, got {n_trials}")
    cfg = config or SimulationConfig()
    rng = _rng(random_state)
    skills = _draw_skills(cfg.skills, n_trials, rng)
    return _simulate(
        session_id=session_id,
        participant=participant,
        wizard=wizard,
        skills=skills,
        rng=rng,
        config=cfg,
        recorded_at=recorded_at,
        true_responses=true_responses,
    )


def _draw_skills(pool: Sequence[str], n: int, rng: np.random.Generator) -> list[str]:
    out: list[str] = []
    while len(out) < n:
        out.extend(pool[i] for i in rng.permutation(len(pool)))
    return out[:n]


def _simulate(
    *,
    session_id: str,
    participant: str,
    wizard: str,
    skills: Sequence[str],
    rng: np.random.Generator,
    config: SimulationConfig,
    recorded_at: str | None,
    true_responses: list[TrueResponse] | None = None,
) -> Demonstration:
    cfg = config
    seed = cfg.population_seed or 0
    child = SimulatedParticipant(participant, config=cfg, population_seed=seed)
    wiz = SimulatedWizard(wizard, config=cfg, population_seed=seed)

    performed: list[_Performed] = []
    responses: list[ParticipantResponse] = []
    events: list[Event] = []
    trial_notes: list[dict[str, object]] = []
    t = float(rng.uniform(1.0, 3.0))
    for index, skill in enumerate(skills):
        events.append(Event(round(t, 3), "trial_start"))
        trial_notes.append({"index": index, "skill": skill, "response": response_kind(skill)})
        t += float(rng.uniform(0.3, 1.2))  # the toggle comes slightly before the S^D
        act = wiz.perform(skill=skill, behavior="sd", start_s=t, rng=rng)
        performed.append(act)
        t = act.end_s
        last_behavior = "sd"
        corrections = 0
        while True:
            resp = child.respond(skill=skill, behavior=last_behavior, after_s=t, rng=rng)
            responses.append(resp)
            if true_responses is not None:
                true_responses.append(
                    TrueResponse(
                        session_id=session_id,
                        trial_index=index,
                        behavior=last_behavior,
                        behavior_start_s=round(act.start_s, 3),
                        outcome=resp.outcome,
                        answer=_answer_of(resp),
                    )
                )
            window_s = float(rng.uniform(*cfg.response_window_s))
            if resp.outcome == "none":
                t = t + window_s  # waited the whole response window for nothing
            elif resp.outcome == "correct" and resp.motion is not None and resp.end_s is not None:
                # A right gesture is praised as soon as it is clearly right, not once it ends.
                assert resp.start_s is not None
                done = resp.start_s + float(rng.uniform(0.55, 0.95)) * (resp.end_s - resp.start_s)
                t = max(t, done) + wiz.reaction_s * float(rng.uniform(0.3, 0.8))
            else:
                t = max(resp.last_s or t, t) + wiz.reaction_s * float(rng.uniform(0.6, 1.5))
            if resp.outcome == "correct":
                behavior = f"reward_{resp.reward}" if skill == "manding" else "praise"
                if skill == "manding":
                    events.append(
                        Event(
                            round(t - float(rng.uniform(0.0, 0.3)), 3), "reward", resp.reward, True
                        )
                    )
                act = wiz.perform(skill=skill, behavior=behavior, start_s=t, rng=rng)
                performed.append(act)
                t = act.end_s
                thanks = child.respond(skill=skill, behavior=behavior, after_s=t, rng=rng)
                responses.append(thanks)
                t = max(t, thanks.last_s or t)
                break
            if corrections >= cfg.max_corrections:
                break  # the S^D was given up on: move to the next trial without a reward
            corrections += 1
            level = min(4, wiz.prompt_base_level + corrections - 1)
            if resp.outcome == "incorrect":
                # Error correction: the S^D again, then the prompt straight after. Annotated as
                # two actions ("sd", "prompt"): a learner cannot tell this S^D from the first.
                act = wiz.perform(skill=skill, behavior="sd", start_s=t, rng=rng)
                performed.append(act)
                t = act.end_s + float(rng.uniform(0.25, 0.6))
            events.append(
                Event(round(t - float(rng.uniform(0.05, 0.2)), 3), "prompt_level", level, True)
            )
            act = wiz.perform(skill=skill, behavior="prompt", start_s=t, rng=rng)
            performed.append(act)
            t = act.end_s
            last_behavior = "prompt"
        t += float(rng.uniform(0.8, 2.5))  # the wizard takes a breath before the next toggle
    end_s = t + float(rng.uniform(0.5, 1.5))

    robot = _robot_stream(wiz, performed, end_s=end_s, rng=rng)
    child_stream = child.track(responses, start_s=0.0, end_s=end_s, rng=rng)
    robot_phrases = _robot_phrases(performed, cfg, rng)
    child_phrases = sorted(
        (p for r in responses for p in r.phrases), key=lambda p: (p.start, p.end)
    )
    actions = [
        {
            "start": round(a.start_s, 3),
            "end": round(a.end_s, 3),
            "skill": a.skill,
            "behavior": a.behavior,
        }
        for a in performed
    ]
    return Demonstration(
        session=SessionInfo(
            id=session_id,
            participant=participant,
            wizard=wizard,
            recorded_at=recorded_at,
            notes="simulated by backend.simulation",
        ),
        robot_joints=robot,
        child_joints=child_stream,
        robot_phrases=robot_phrases,
        child_phrases=child_phrases,
        events=sorted(events, key=lambda e: e.t),
        annotations={"trials": trial_notes, "actions": actions},
    )


# --------------------------------------------------------------------------- streams


def _robot_stream(
    wiz: SimulatedWizard, performed: list[_Performed], *, end_s: float, rng: np.random.Generator
) -> JointStream:
    cfg = wiz.config
    rate = cfg.rate_hz
    motions = [
        (a.gesture_start_s, a.frames)
        for a in performed
        if a.frames is not None and a.gesture_start_s is not None
    ]
    # Stray wizard motion (scratching, a nose touch, a beat) only well away from true actions.
    reserved = [(a.start_s - 0.5, a.end_s + 0.5) for a in performed]
    strays = ("scratch", "touch_nose", "beat", "clasp", "hand_on_hip")
    jitter = cfg.tracker_jitter_m * (wiz.style.arm_m / cfg.wizard_arm_m if cfg.robot_scale else 1.0)
    return render_stream(
        wiz.body,
        motions,
        start_s=0.0,
        end_s=end_s,
        rate_hz=rate,
        jitter_m=jitter,
        config=cfg,
        rng=rng,
        reserved=reserved,
        fidget=lambda: gesture_frames(wiz.body, str(rng.choice(strays)), rate_hz=rate, rng=rng),
        fidgets_per_min=cfg.wizard_fidgets_per_min,
    )


def _robot_phrases(
    performed: list[_Performed], cfg: SimulationConfig, rng: np.random.Generator
) -> list[Phrase]:
    out: list[Phrase] = []
    for a in performed:
        if a.text is None or a.speech is None or rng.random() < cfg.stt_drop_rate:
            continue
        s, e = a.speech
        words = a.text.split()
        if len(words) >= 3 and rng.random() < cfg.stt_split_rate:
            # A pause mid-sentence: the recogniser returns two phrases.
            k = int(rng.integers(1, len(words)))
            cut = s + (e - s) * k / len(words)
            out.append(
                recognise(
                    " ".join(words[:k]),
                    start_s=s,
                    end_s=cut - 0.05,
                    error_rate=cfg.stt_error_rate,
                    rng=rng,
                )
            )
            out.append(
                recognise(
                    " ".join(words[k:]),
                    start_s=cut + 0.1,
                    end_s=e,
                    error_rate=cfg.stt_error_rate,
                    rng=rng,
                )
            )
        else:
            out.append(
                recognise(a.text, start_s=s, end_s=e, error_rate=cfg.stt_error_rate, rng=rng)
            )
    return sorted(out, key=lambda p: (p.start, p.end))


# --------------------------------------------------------------------------- datasets


def simulate_dataset(
    *,
    n_participants: int = 4,
    n_sessions: int = 4,
    n_trials: int = 9,
    random_state: int = 0,
    config: SimulationConfig | None = None,
    true_responses: list[TrueResponse] | None = None,
    skills_per_participant: int | None = None,
) -> list[Demonstration]:
    """The bundled dataset: ``n_participants`` x ``n_sessions`` sessions of ``n_trials``.

    Defaults give the paper's size (4 x 4 x 9 = 144 trials). Session ids are
    ``S-P01-1`` ..., participants ``P01`` ..., wizards ``W1`` ... (``config.n_wizards``,
    assigned round-robin over participants). Skills are balanced over the dataset (each
    session a varied mix, every skill about equally often). Deterministic for a seed.
    ``true_responses``: as for :func:`simulate_session`.
    ``skills_per_participant``: each child is taught only their own targets, as in DTT
    practice: that many consecutive skills of a ring over the skills in a random order,
    the ring stepped so the children cover it evenly (12 skills, 4 children, 6 each: every
    skill is taught to two children), balanced within each child's own; ``None``: every
    child every skill.
    """
    if min(n_participants, n_sessions, n_trials) < 1:
        raise ValueError("n_participants, n_sessions and n_trials must be at least 1")
    cfg = config or SimulationConfig()
    n_skills = len(cfg.skills)
    if skills_per_participant is not None and not 1 <= skills_per_participant <= n_skills:
        raise ValueError(f"skills_per_participant must lie in [1, {n_skills}]")
    if cfg.population_seed is None:
        cfg = replace(cfg, population_seed=random_state)
    root = np.random.SeedSequence(random_state)
    schedule_rng = np.random.default_rng(root.spawn(1)[0])
    session_seeds = root.spawn(n_participants * n_sessions + 1)[1:]
    counts = dict.fromkeys(cfg.skills, 0)
    if skills_per_participant is not None:
        ring = [cfg.skills[i] for i in schedule_rng.permutation(n_skills)]
        step = n_skills / n_participants
        targets = [
            [ring[(round(p * step) + k) % n_skills] for k in range(skills_per_participant)]
            for p in range(n_participants)
        ]
    base = datetime(2026, 11, 2, 9, 0, tzinfo=UTC)
    demos: list[Demonstration] = []
    for p in range(n_participants):
        participant = f"P{p + 1:02d}"
        wizard = f"W{p % cfg.n_wizards + 1}"
        if skills_per_participant is not None:
            counts = dict.fromkeys(targets[p], 0)
        for s in range(n_sessions):
            skills = _balanced_skills(counts, n_trials, schedule_rng)
            when = base + timedelta(days=7 * s, hours=p)
            demos.append(
                _simulate(
                    session_id=f"S-{participant}-{s + 1}",
                    participant=participant,
                    wizard=wizard,
                    skills=skills,
                    rng=np.random.default_rng(session_seeds[p * n_sessions + s]),
                    config=cfg,
                    recorded_at=when.strftime("%Y-%m-%dT%H:%M:%SZ"),
                    true_responses=true_responses,
                )
            )
    return demos


def _balanced_skills(counts: dict[str, int], n: int, rng: np.random.Generator) -> list[str]:
    """The ``n`` least used skills so far (ties broken at random), in random order."""
    chosen: list[str] = []
    while len(chosen) < n:
        pool = [s for s in counts if s not in chosen] or list(counts)
        order = sorted(pool, key=lambda s: (counts[s], rng.random()))
        take = order[: n - len(chosen)]
        for s in take:
            counts[s] += 1
        chosen.extend(take)
    return [chosen[i] for i in rng.permutation(len(chosen))]


def write_dataset(
    out_dir: Path, demos: Sequence[Demonstration], *, gzip: bool = False
) -> list[Path]:
    """Write one bundle per session (``<session id>.json`` or ``.json.gz``) into ``out_dir``."""
    out_dir = Path(out_dir)
    suffix = ".json.gz" if gzip else ".json"
    return [write_bundle(d, out_dir / f"{d.session.id}{suffix}") for d in demos]
