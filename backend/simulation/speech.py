"""What the wizard and the child say, and how speech-to-text mangles it.

Phrase banks are keyed by ``(skill, behavior)``. Two wording sets exist: ``standard`` (the
wording of the paper's protocol and its common variants) and ``alternative`` (a wizard who
words everything differently: no shared S^D, prompt or praise phrases with ``standard``),
so a learner can be checked on wording it never saw. Each wizard prefers some variants over
others (Dirichlet weights fixed per wizard), and every repetition draws one.
"""

from __future__ import annotations

import numpy as np

from backend.demonstrations.bundle import Phrase

EMOTIONS = ("sad", "happy", "angry")
REWARDS = ("game", "video", "song")
WH_ANSWERS = {"wh_plane": "pilot", "wh_time": "clock", "wh_cow": "cow"}

_PRAISE_STANDARD = (
    "good job", "great job", "awesome", "well done", "you did it", "nice work", "that's right",
    "excellent", "good job buddy", "yes that's right", "you got it", "super",
)  # fmt: skip
_PRAISE_ALTERNATIVE = (
    "fantastic", "perfect", "way to go", "high five", "yay you got it right", "amazing work",
    "brilliant", "that is correct", "super duper", "wonderful", "look at you go",
)  # fmt: skip

_STANDARD: dict[str, dict[str, tuple[str, ...]]] = {
    "emotion": {
        "sd": ("how am i feeling", "how am i feeling right now", "how do i feel", "look at me how am i feeling", "what am i feeling"),
        "prompt": ("say {e}", "i am {e}", "i feel {e}", "i'm {e} say {e}", "{e}"),
    },
    "manding": {
        "sd": ("what do you want", "what would you like", "do you want the game the video or the song", "what do you want to play with", "tell me what you want"),
        "prompt": ("say i want the song", "you can say game video or song", "say i want the game", "tell me game video or song", "do you want the video say video"),
        "reward": ("here is your {r}", "here's the {r}", "okay let's play the {r}", "here you go the {r}", "you got the {r}", "good asking here is your {r}"),
    },
    "imitation": {
        "sd": ("do this", "can you do this", "copy me", "do what i do", "you do this"),
        "prompt": ("like this", "do it like this", "do this like me", "watch me like this"),
    },
    "instruction_wave": {
        "sd": ("wave your hand", "can you wave your hand", "wave hello", "wave at me"),
        "prompt": ("wave your hand like this", "wave like this", "like this wave your hand"),
    },
    "instruction_touch_head": {
        "sd": ("touch your head", "can you touch your head", "put your hand on your head"),
        "prompt": ("touch your head like this", "put your hand on your head like this", "like this touch your head"),
    },
    "wh_plane": {
        "sd": ("who flies a plane", "who flies the airplane", "who is flying a plane"),
        "prompt": ("a pilot", "say pilot", "a pilot flies a plane", "the pilot"),
    },
    "wh_time": {
        "sd": ("what tells time", "what tells us the time", "what do we use to tell time"),
        "prompt": ("a clock", "say clock", "a clock tells time", "the clock"),
    },
    "wh_cow": {
        "sd": ("what says moo", "who says moo", "what animal says moo"),
        "prompt": ("a cow", "say cow", "the cow says moo", "cow"),
    },
}  # fmt: skip

_ALTERNATIVE: dict[str, dict[str, tuple[str, ...]]] = {
    "emotion": {
        "sd": ("tell me what emotion i have", "what emotion is this", "look at my face what do i feel", "guess my feeling", "which feeling am i showing"),
        "prompt": ("the answer is {e}", "try saying {e}", "this is {e} you say {e}", "my feeling is {e}"),
    },
    "manding": {
        "sd": ("pick something you like", "which one do you choose", "game video or song which one", "you can pick a prize"),
        "prompt": ("try saying game video or song", "just pick one game video or song", "you could choose the song", "pick one of them"),
        "reward": ("enjoy your {r}", "{r} time", "okay {r} coming up", "alright one {r} for you", "let's have the {r} now"),
    },
    "imitation": {
        "sd": ("copy what i'm doing", "your turn to copy", "follow me", "try to move like me", "same as me"),
        "prompt": ("watch and copy", "see this do the same", "move the same way", "watch me again"),
    },
    "instruction_wave": {
        "sd": ("show me a wave", "give me a wave", "say hi with your hand"),
        "prompt": ("watch me wave", "a wave goes this way", "move your hand side to side"),
    },
    "instruction_touch_head": {
        "sd": ("put a hand on top of your head", "show me your head", "pat your head"),
        "prompt": ("pat your head this way", "your hand goes on top", "hand on top of the head"),
    },
    "wh_plane": {
        "sd": ("who is the person that drives airplanes", "airplanes are flown by who", "who is in charge of flying airplanes"),
        "prompt": ("that's a pilot", "the answer is pilot", "an airplane pilot"),
    },
    "wh_time": {
        "sd": ("what do we look at to know the time", "which thing shows the hour", "how do we know what time it is"),
        "prompt": ("it's a clock", "we look at a clock", "the answer is clock"),
    },
    "wh_cow": {
        "sd": ("which farm animal goes moo", "moo who makes that sound", "what animal makes the sound moo"),
        "prompt": ("that's a cow", "a cow goes moo", "the answer is cow"),
    },
}  # fmt: skip

WORDINGS = ("standard", "alternative")


def _family(skill: str) -> str:
    if skill.startswith("emotion_"):
        return "emotion"
    if skill.startswith("imitation_"):
        return "imitation"
    return skill


def skill_fill(skill: str) -> dict[str, str]:
    """Placeholders of a skill's phrases (``{e}`` the emotion)."""
    return {"e": skill.removeprefix("emotion_")} if skill.startswith("emotion_") else {}


def wizard_variants(*, skill: str, behavior: str, wording: str) -> tuple[str, ...]:
    """All phrase variants a wizard with this wording uses for a skill's behavior."""
    if wording not in WORDINGS:
        raise ValueError(f"unknown wording {wording!r}; known: {', '.join(WORDINGS)}")
    bank = _STANDARD if wording == "standard" else _ALTERNATIVE
    if behavior == "praise":
        return _PRAISE_STANDARD if wording == "standard" else _PRAISE_ALTERNATIVE
    kind = "reward" if behavior.startswith("reward_") else behavior
    return bank[_family(skill)][kind]


class WizardVoice:
    """One wizard's phrase preferences: fixed Dirichlet weights over each variant list."""

    def __init__(
        self, *, wording: str, rng: np.random.Generator, concentration: float = 1.0
    ) -> None:
        self.wording = wording
        self._rng_seed = int(rng.integers(0, 2**31))
        self._concentration = concentration
        self._weights: dict[tuple[str, str], np.ndarray] = {}
        self.words_per_s = float(rng.uniform(2.4, 3.6))

    def _weights_for(self, key: tuple[str, str], n: int) -> np.ndarray:
        if key not in self._weights:
            # Seeded by the key so a wizard's preferences don't depend on which skill came first.
            seed = [self._rng_seed, *[ord(c) for c in "/".join(key)]]
            self._weights[key] = np.random.default_rng(seed).dirichlet(
                np.full(n, self._concentration)
            )
        return self._weights[key]

    def phrase(self, *, skill: str, behavior: str, rng: np.random.Generator) -> str:
        variants = wizard_variants(skill=skill, behavior=behavior, wording=self.wording)
        fam = "praise" if behavior == "praise" else _family(skill)
        kind = "reward" if behavior.startswith("reward_") else behavior
        w = self._weights_for((fam, kind), len(variants))
        text = variants[int(rng.choice(len(variants), p=w))]
        fill = skill_fill(skill)
        if behavior.startswith("reward_"):
            fill["r"] = behavior.removeprefix("reward_")
        return text.format(**fill)

    def duration_s(self, text: str, rng: np.random.Generator) -> float:
        return speech_duration_s(text, words_per_s=self.words_per_s, rng=rng)


def speech_duration_s(text: str, *, words_per_s: float, rng: np.random.Generator) -> float:
    n_words = len(text.split())
    return float(0.25 + n_words / words_per_s * rng.uniform(0.85, 1.2))


# --------------------------------------------------------------------------- the child's words


def child_answer(
    *, skill: str, correct: bool, reward: str | None, rng: np.random.Generator, verbose: float
) -> str:
    """A child's verbal answer to a verbal skill. ``verbose`` in [0, 1]: share of full sentences."""
    sentence = rng.random() < verbose
    if skill.startswith("emotion_"):
        target = skill.removeprefix("emotion_")
        if correct:
            forms: tuple[str, ...] = (
                ("you are {e}", "you're {e}", "you feel {e}", "{e} face")
                if sentence
                else ("{e}", "{e}", "is {e}")
            )
            return str(rng.choice(forms)).format(e=target)
        wrong = [e for e in EMOTIONS if e != target] + ["tired", "scared", "i don't know", "hungry"]
        w = str(rng.choice(wrong))
        return f"you are {w}" if sentence and w != "i don't know" else w
    if skill == "manding":
        if correct:
            assert reward is not None
            forms = (
                ("i want the {r}", "the {r} please", "i want {r}", "can i have the {r}")
                if sentence
                else ("{r}", "{r} please", "the {r}")
            )
            return str(rng.choice(forms)).format(r=reward)
        return str(
            rng.choice(
                ("no", "i don't want", "a car", "ice cream", "i don't know", "nothing", "go home")
            )
        )
    if skill in WH_ANSWERS:
        answer = WH_ANSWERS[skill]
        if correct:
            forms = (
                (f"a {answer}", f"the {answer}", f"it's a {answer}")
                if sentence
                else (answer, f"a {answer}")
            )
            if skill == "wh_time" and rng.random() < 0.2:
                return "a watch"
            return str(rng.choice(forms))
        wrong_answers = {
            "wh_plane": ("a bird", "a doctor", "a teacher", "superman", "a driver"),
            "wh_time": ("a book", "a spoon", "the sun", "a car", "a tree"),
            "wh_cow": ("a dog", "a cat", "a duck", "a pig", "a horse"),
        }[skill]
        return str(rng.choice((*wrong_answers, "i don't know")))
    raise ValueError(f"{skill!r} has no verbal answer")


# --------------------------------------------------------------------------- speech-to-text

# Plausible confusions of a cloud recogniser on pitch-shifted, child-like speech.
_CONFUSIONS = {
    "feeling": ("filling", "feelin", "healing"), "sad": ("said", "set", "sat"),
    "happy": ("happen", "hoppy"), "angry": ("hungry", "agree"), "song": ("son", "soon", "some"),
    "game": ("gain", "came", "gave"), "video": ("videos", "radio"), "plane": ("plain", "play"),
    "pilot": ("pilate", "pirate"), "clock": ("clark", "block", "lock"), "cow": ("how", "cal", "now"),
    "moo": ("move", "mu", "new"), "job": ("jog", "john"), "head": ("had", "hat", "bed"),
    "wave": ("wait", "weave", "way"), "hand": ("and", "han"), "time": ("tie", "tom"),
    "great": ("grade", "gray"), "awesome": ("possum", "always"), "touch": ("such", "dutch"),
    "copy": ("coffee", "poppy"), "this": ("these", "is"), "want": ("won't", "wanna"),
    "flies": ("fries", "lies"), "tells": ("tails", "tell"), "right": ("write", "ride"),
}  # fmt: skip
_FILLER_WORDS = ("the", "a", "uh", "and", "oh", "it")


def recognise(
    text: str,
    *,
    start_s: float,
    end_s: float,
    error_rate: float,
    rng: np.random.Generator,
    confidence: bool = True,
) -> Phrase:
    """Speech-to-text of one utterance: lower case, maybe with word errors and timing noise.

    With probability ``error_rate`` the phrase gets one or two word errors (substitution by
    a confusable or random word, a dropped word, an inserted filler). Confidence is lower for
    mangled phrases, as recognisers report, but overlaps with clean ones.
    """
    words = text.lower().split()
    errors = 0
    if rng.random() < error_rate and words:
        errors = 1 + int(rng.random() < 0.3)
        for _ in range(errors):
            if not words:
                break
            i = int(rng.integers(0, len(words)))
            r = rng.random()
            if r < 0.55 and words[i] in _CONFUSIONS:
                words[i] = str(rng.choice(_CONFUSIONS[words[i]]))
            elif r < 0.75 and len(words) > 1:
                del words[i]
            elif r < 0.9:
                words.insert(i, str(rng.choice(_FILLER_WORDS)))
            else:
                words[i] = str(rng.choice(("what", "you", "to", "do", "i", "me", "so", "no", "go")))
    conf = None
    if confidence:
        conf = float(np.clip(rng.normal(0.9 if errors == 0 else 0.7, 0.07), 0.3, 0.99))
    # Recogniser timestamps are off by tens of milliseconds, the end more than the start.
    s = start_s + float(rng.normal(0.03, 0.03))
    e = max(s + 0.15, end_s + float(rng.normal(0.05, 0.06)))
    return Phrase(
        start=round(s, 3),
        end=round(e, 3),
        text=" ".join(words) or text.lower(),
        confidence=None if conf is None else round(conf, 3),
    )
