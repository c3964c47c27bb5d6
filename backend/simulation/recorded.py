"""Recorded gestures for simulated people: real motion capture in place of keyframed motion.

The keyframed gestures of :mod:`backend.simulation.motion` are what the simulator's author
thought a wave looks like; a file of real recordings (the ``tlfd.gestures/1`` format of
``shared/data/msr-action3d-arm-gestures.json``) is what people actually did. With
``SimulationConfig.recorded_gestures`` set, every gesture that has a recorded class in
:data:`RECORDED_CLASS` (the imitation and instruction targets, the wrong answers a child gives
instead, the wizard's claps) is one of those recordings:

* **One recorded subject per person.** Each simulated person moves as one of the file's
  subjects (:meth:`GestureRecordings.subject_for`): participants and wizards of one population
  get distinct subjects while there are enough, so a held-out participant's gestures come from
  a subject no training participant moved as.
* **Fitted to the person's body.** A take is scaled by the person's forearm over the subject's
  (both in metres), made with the person's arm for one-arm gestures (the recordings are
  right-handed: a left-handed person's are mirrored), stretched in time by the person's speed
  and a per-repetition draw, and eased from and back to the person's own rest pose.
* **Everything else keyframed.** Emotion displays, beats, offers and the small fidgets have no
  recorded class and stay synthetic; the stream's sway and tracker noise are added on top of
  the recording's own jitter as for any motion.
"""

from __future__ import annotations

import json
import re
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from backend.demonstrations.bundle import N_CHANNELS

GESTURES_FORMAT = "tlfd.gestures/1"

RECORDED_CLASS: dict[str, str] = {
    # targets of the gestural skills, and the robot's model of them
    "wave": "high_arm_wave",
    "touch_head": "hammer",
    "raise_arms": "two_hand_wave",
    # a child's wrong answers (near misses first), and the wizard's praise clap
    "partial_wave": "horizontal_arm_wave",
    "partial_touch_head": "hand_catch",
    "raise_one": "high_throw",
    "clap": "hand_clap",
    "point": "draw_x",
}
"""The simulator's gesture names that are drawn from a recorded class (MSR Action3D labels).
The pairing is arbitrary (nobody touched their head in MSR Action3D); what matters is that
each name is one real, distinct gesture class, and that near misses map to classes real
trackers confuse with the target (a horizontal wave for a high wave, a catch for a hammer)."""

_EASE_S = 0.25  # the ease from a person's rest into a take's first frame and back


@dataclass(frozen=True, eq=False)  # holds an array: identity, not value, equality
class RecordedTake:
    """One recorded repetition: ``(n, 12)`` frames (body frame, metres) at ``rate_hz``."""

    label: str
    subject: int
    frames: np.ndarray
    rate_hz: float


class GestureRecordings:
    """The takes of a ``tlfd.gestures/1`` file, by class and subject."""

    def __init__(self, takes: Sequence[RecordedTake]) -> None:
        if not takes:
            raise ValueError("recorded gestures: the file holds no takes")
        self.subjects: tuple[int, ...] = tuple(sorted({t.subject for t in takes}))
        self._by: dict[tuple[str, int], list[RecordedTake]] = {}
        for t in takes:
            self._by.setdefault((t.label, t.subject), []).append(t)
        # Each subject's forearm (hand to elbow, both arms), the unit their takes are scaled by.
        self.forearm_m: dict[int, float] = {}
        for s in self.subjects:
            f = np.concatenate([t.frames for t in takes if t.subject == s])
            lengths = np.concatenate(
                [
                    np.linalg.norm(f[:, 0:3] - f[:, 3:6], axis=1),
                    np.linalg.norm(f[:, 6:9] - f[:, 9:12], axis=1),
                ]
            )
            self.forearm_m[s] = float(np.nanmedian(lengths))

    @classmethod
    def read(cls, path: str | Path) -> GestureRecordings:
        """Load a ``tlfd.gestures/1`` file; a malformed one is refused naming the take."""
        path = Path(path)
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"recorded gestures {path}: cannot read it: {exc}") from exc
        if not isinstance(doc, dict) or doc.get("format") != GESTURES_FORMAT:
            raise ValueError(f"recorded gestures {path}: format must be {GESTURES_FORMAT!r}")
        takes: list[RecordedTake] = []
        for i, g in enumerate(doc.get("gestures") or []):
            where = f"recorded gestures {path}: gestures[{i}]"
            try:
                frames = np.asarray(g["frames"], dtype=np.float64)
                take = RecordedTake(str(g["label"]), int(g["subject"]), frames, float(g["rate_hz"]))
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(
                    f"{where}: needs label, subject, rate_hz and frames ({exc})"
                ) from exc
            if frames.ndim != 2 or frames.shape[1] != N_CHANNELS or len(frames) < 2:
                raise ValueError(f"{where}: frames must be at least 2 rows of {N_CHANNELS} numbers")
            if not np.isfinite(frames).all() or take.rate_hz <= 0:
                raise ValueError(f"{where}: frames must be finite and rate_hz positive")
            takes.append(take)
        return cls(takes)

    def subject_for(self, role: str, name: str, *, population_seed: int) -> int:
        """The subject a person moves as. The population's subjects (those with takes of every
        class in :data:`RECORDED_CLASS`, when any has them all) are shuffled once; a
        participant numbered k (``P03``: 3) takes the k-th from the front, a wizard numbered k
        the k-th from the back, so a population's people are distinct subjects while there are
        enough. A name without a number is hashed."""
        # Subjects who recorded every class are cast first: borrowing a missing class from
        # another subject would give two people one subject's motion.
        needed = set(RECORDED_CLASS.values())
        complete = [x for x in self.subjects if all((c, x) in self._by for c in needed)]
        order = np.random.default_rng([population_seed, 0x5EC0]).permutation(
            complete or list(self.subjects)
        )
        digits = re.findall(r"\d+", name)
        k = int(digits[-1]) if digits else zlib.crc32(name.encode())
        i = (k - 1) if role == "participant" else -k
        return int(order[i % len(order)])

    def frames(
        self,
        name: str,
        *,
        subject: int,
        rest: np.ndarray,
        forearm_m: float,
        side: int,
        speed: float,
        rate_hz: float,
        rng: np.random.Generator,
    ) -> np.ndarray | None:
        """One repetition of the simulator's gesture ``name`` as ``subject`` recorded it, fitted
        to a person (``rest``: their rest frame, 12 numbers; ``forearm_m``; ``side``: +1 left,
        -1 right arm for one-arm gestures; ``speed``: their tempo). ``None`` when ``name`` has
        no recorded class. First and last frame are the person's rest."""
        label = RECORDED_CLASS.get(name)
        if label is None:
            return None
        takes = self._takes(label, subject)
        if not takes:
            return None
        take = takes[int(rng.integers(len(takes)))]
        f = take.frames * (forearm_m / self.forearm_m[take.subject])
        if side > 0 and _one_armed(f):
            f = _mirrored(f)
        # The person's tempo and this repetition's: the take is resampled onto the stream's rate.
        tempo = speed * float(np.clip(rng.normal(1.0, 0.08), 0.85, 1.2))
        duration_s = (len(f) - 1) / take.rate_hz / tempo
        n = max(2, round(duration_s * rate_hz) + 1)
        src = np.linspace(0.0, len(f) - 1, n)
        f = np.stack(
            [np.interp(src, np.arange(len(f)), f[:, c]) for c in range(N_CHANNELS)], axis=1
        )
        # Ease from the person's rest into the take and back, so the take joins their stream.
        ease = max(1, round(_EASE_S * rate_hz))
        s = np.linspace(0.0, 1.0, ease + 1)[1:, None]
        s = s**3 * (10 - 15 * s + 6 * s * s)
        into = rest + s * (f[0] - rest)
        out = f[-1] + s * (rest - f[-1])
        return np.concatenate([rest[None], into, f[1:-1], out])

    def _takes(self, label: str, subject: int) -> list[RecordedTake]:
        """The subject's takes of ``label``; a subject who never made it borrows the takes of
        the next subject in order who did."""
        i = self.subjects.index(subject)
        for s in self.subjects[i:] + self.subjects[:i]:
            if (label, s) in self._by:
                return self._by[(label, s)]
        return []


@lru_cache(maxsize=4)
def load_recordings(path: str) -> GestureRecordings:
    """The recordings of ``path``, read once per process (every simulated person shares them)."""
    return GestureRecordings.read(path)


def recorded_person(
    path: str | None, *, role: str, name: str, population_seed: int
) -> tuple[GestureRecordings, int] | None:
    """What a :class:`~backend.simulation.motion.Body` needs to move as a recorded subject
    (``role``: ``participant`` or ``wizard``); ``None`` without a recordings file."""
    if path is None:
        return None
    recordings = load_recordings(path)
    return recordings, recordings.subject_for(role, name, population_seed=population_seed)


def _one_armed(frames: np.ndarray) -> bool:
    """One arm travels at least twice as far as the other (the recordings' right arm)."""
    travel = [
        float(np.linalg.norm(np.diff(frames[:, c : c + 3], axis=0), axis=1).sum()) for c in (0, 6)
    ]
    return travel[1] >= 2.0 * travel[0]


def _mirrored(frames: np.ndarray) -> np.ndarray:
    """The same motion made with the other arm: arms swapped, x (to the left) flipped."""
    m = np.concatenate([frames[:, 6:12], frames[:, 0:6]], axis=1)
    m[:, 0::3] *= -1.0
    return m
