"""What the KNN policy reads (paper §IV-E, eq. 2): the participant's state in a trial step and
the trial's state (skill, behavior history), the windows a live console and an evaluation cut
from a recording, and a state-behavior table entry; plus the joint handling they share.

Joints are ``(frames, 12)`` in metres (both wrists, both elbows, x/y/z), lost frames NaN.
Phrases come with their unit sentence embeddings (streaming input embeds them on arrival).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numba
import numpy as np

from backend.learning.distance import ActionSet
from backend.learning.recordings import TrialRecording

END = -2
"""Behavior id of ``End``: the trial is over, the console moves on to the next skill."""

N_CHANNELS = 12
EPS = 1e-9


HistoryMatch = Literal["full", "softened", "none"]
"""Which history a neighbor matched: the full ``{b_1..b_{t-1}}``, the softened ``{b_{t-1}}``,
or none (the skill had no entry with the same last behavior either)."""


class PolicyInputError(ValueError):
    """A state the policy cannot answer (unknown skill, malformed joints, empty history, ...)."""


def behavior_name(behavior: int) -> str | int:
    """JSON rendering of a behavior id: ``"End"`` for :data:`END`, the id otherwise."""
    return "End" if behavior == END else int(behavior)


def as_embedding(vec: Any, where: str) -> np.ndarray:
    e = np.asarray(vec, dtype=np.float64)
    if e.ndim != 1 or e.size == 0:
        raise PolicyInputError(f"{where}: embedding must be a 1-D vector, got shape {e.shape}")
    if not np.isfinite(e).all():
        raise PolicyInputError(f"{where}: embedding holds non-finite values")
    n = float(np.linalg.norm(e))
    if n < 1e-6:
        raise PolicyInputError(f"{where}: embedding is the zero vector")
    return e / n


@dataclass(frozen=True)
class ChildState:
    """What the participant did since the previous robot action began.

    ``joints`` is the participant's tracked upper body over the window, ``(n, 12)`` float64
    in metres (NaN where tracking was lost, ``n`` may be 0), sampled at ``rate_hz``.
    ``phrases`` are ``(text, unit embedding)`` pairs, embedded by the caller as each phrase
    arrives so that a suggestion costs no sentence-transformer call. ``start_s``/``end_s``
    locate the window (session seconds) for provenance.
    """

    joints: np.ndarray
    rate_hz: float
    phrases: tuple[tuple[str, np.ndarray], ...] = ()
    start_s: float | None = None
    end_s: float | None = None

    def __post_init__(self) -> None:
        try:
            j = np.asarray(self.joints, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise PolicyInputError(f"child joints are not numeric: {exc}") from None
        if j.ndim == 1 and j.size == 0:
            j = j.reshape(0, N_CHANNELS)
        if j.ndim != 2 or j.shape[1] != N_CHANNELS:
            raise PolicyInputError(
                f"child joints must have shape (frames, {N_CHANNELS}), got {j.shape}"
            )
        if np.isinf(j).any():
            raise PolicyInputError("child joints hold infinite values (use NaN for lost tracking)")
        if not (
            isinstance(self.rate_hz, (int, float))
            and math.isfinite(self.rate_hz)
            and self.rate_hz > 0
        ):
            raise PolicyInputError(
                f"child joint rate_hz must be a positive number, got {self.rate_hz!r}"
            )
        phrases = []
        for i, p in enumerate(self.phrases):
            if not (isinstance(p, (tuple, list)) and len(p) == 2 and isinstance(p[0], str)):
                raise PolicyInputError(f"child phrase {i} must be a (text, embedding) pair")
            phrases.append((p[0], as_embedding(p[1], f"child phrase {i} ({p[0]!r})")))
        object.__setattr__(self, "joints", j)
        object.__setattr__(self, "phrases", tuple(phrases))

    @property
    def texts(self) -> tuple[str, ...]:
        return tuple(t for t, _ in self.phrases)

    def embedding(self) -> np.ndarray | None:
        """The phrases' meaning as one unit vector (their normalised mean), None if silent."""
        if not self.phrases:
            return None
        m = np.mean([e for _, e in self.phrases], axis=0)
        n = float(np.linalg.norm(m))
        return m / n if n > 1e-9 else self.phrases[-1][1]

    def joint_summary(self) -> dict[str, float | int]:
        """A few numbers a therapist can read: duration, tracking loss, how much the hands moved."""
        cached = self.__dict__.get("_summary")
        if cached is None:
            cached = self._joint_summary()
            object.__setattr__(self, "_summary", cached)  # the state is immutable: compute once
        return dict(cached)

    def _joint_summary(self) -> dict[str, float | int]:
        j = self.joints
        n = len(j)
        lost = float(np.isnan(j).any(axis=1).mean()) if n else 1.0
        out: dict[str, float | int] = {
            "frames": n,
            "duration_s": round(n / self.rate_hz, 3),
            "lost_fraction": round(lost, 3),
        }
        filled = fill_gaps(j)
        if len(filled) >= 2:
            hands = filled[:, [0, 1, 2, 6, 7, 8]].reshape(-1, 2, 3)
            speed = np.linalg.norm(np.diff(hands, axis=0), axis=2).max(axis=1) * self.rate_hz
            rise = (hands[:, :, 2] - hands[0, :, 2]).max()
            reach = np.linalg.norm(hands - hands[0], axis=2).max()
            out |= {
                "mean_hand_speed_m_s": round(float(speed.mean()), 4),
                "max_hand_rise_m": round(float(rise), 4),
                "max_hand_travel_m": round(float(reach), 4),
            }
        return out

    def to_dict(self, *, include_data: bool = False) -> dict[str, Any]:
        out: dict[str, Any] = {
            "start_s": self.start_s,
            "end_s": self.end_s,
            "rate_hz": self.rate_hz,
            "phrases": list(self.texts),
            "joint_summary": self.joint_summary(),
        }
        if include_data:
            out["frames"] = [[None if v != v else v for v in row] for row in self.joints.tolist()]
            out["embeddings"] = [e.tolist() for _, e in self.phrases]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ChildState:
        """Inverse of ``to_dict(include_data=True)``."""
        frames = np.array(
            [[np.nan if v is None else v for v in row] for row in data.get("frames", [])],
            dtype=np.float64,
        ).reshape(-1, N_CHANNELS)
        texts, embs = data.get("phrases", []), data.get("embeddings", [])
        if len(texts) != len(embs):
            raise PolicyInputError(f"{len(texts)} phrases but {len(embs)} embeddings")
        return cls(
            joints=frames,
            rate_hz=float(data["rate_hz"]),
            phrases=tuple(
                (t, np.asarray(e, dtype=np.float64)) for t, e in zip(texts, embs, strict=True)
            ),
            start_s=data.get("start_s"),
            end_s=data.get("end_s"),
        )


@dataclass(frozen=True)
class PolicyState:
    """The state of eq. 2: the trial's skill, its behavior history so far, the child's window."""

    skill: int
    history: tuple[int, ...]
    child: ChildState

    def __post_init__(self) -> None:
        object.__setattr__(self, "history", tuple(int(b) for b in self.history))


@dataclass
class TableEntry:
    """One row of a skill's state-behavior table: the state before a behavior, and the behavior.

    ``source`` is ``"demonstration"`` (from a training trial) or ``"online"`` (an accepted
    suggestion taught live); ``session_id``/``trial_index``/``start_s``/``end_s`` say where
    the state was observed, ``created_at`` when the entry was made (ISO 8601, UTC), and
    ``suggestion_id`` which suggestion it confirms (online entries).
    """

    entry_id: str
    skill: int
    history: tuple[int, ...]
    behavior: int
    child: ChildState = field(repr=False)
    source: str = "demonstration"
    session_id: str | None = None
    trial_index: int | None = None
    start_s: float | None = None
    end_s: float | None = None
    created_at: str | None = None
    suggestion_id: str | None = None

    def to_dict(self, *, include_state: bool = False) -> dict[str, Any]:
        """JSON form; ``include_state`` adds the child's frames and embeddings (to persist it)."""
        return {
            "entry_id": self.entry_id,
            "skill": self.skill,
            "history": [behavior_name(b) for b in self.history],
            "behavior": behavior_name(self.behavior),
            "source": self.source,
            "session_id": self.session_id,
            "trial_index": self.trial_index,
            "start_s": self.start_s,
            "end_s": self.end_s,
            "created_at": self.created_at,
            "suggestion_id": self.suggestion_id,
            "child": self.child.to_dict(include_data=include_state),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TableEntry:
        """Inverse of ``to_dict(include_state=True)``."""

        def bid(v: Any) -> int:
            return END if v == "End" else int(v)

        return cls(
            entry_id=str(data["entry_id"]),
            skill=int(data["skill"]),
            history=tuple(bid(b) for b in data["history"]),
            behavior=bid(data["behavior"]),
            child=ChildState.from_dict(data["child"]),
            source=str(data.get("source", "online")),
            session_id=data.get("session_id"),
            trial_index=data.get("trial_index"),
            start_s=data.get("start_s"),
            end_s=data.get("end_s"),
            created_at=data.get("created_at"),
            suggestion_id=data.get("suggestion_id"),
        )


def round_or_none(x: float) -> float | None:
    return None if not math.isfinite(x) else round(float(x), 6)


# --------------------------------------------------------------------------- joint handling


def fill_gaps(frames: np.ndarray) -> np.ndarray:
    """Linear interpolation of NaNs per channel (edges held); ``(0, 12)`` if nothing was tracked."""
    j = np.asarray(frames, dtype=np.float64)
    if len(j) == 0:
        return j.reshape(0, j.shape[1] if j.ndim == 2 else N_CHANNELS)
    bad = np.isnan(j)
    if not bad.any():
        return j
    valid_rows = ~bad.all(axis=1)
    if not valid_rows.any():
        return np.zeros((0, j.shape[1]))
    out = j.copy()
    t = np.arange(len(j))
    for c in range(j.shape[1]):
        ok = ~bad[:, c]
        if ok.all():
            continue
        # A channel lost for the whole window gets the mean of the tracked channels' last value
        # would be arbitrary; zero (the body origin) keeps it finite and equal across states.
        out[:, c] = np.interp(t, t[ok], j[ok, c]) if ok.any() else 0.0
    return out


def resample(frames: np.ndarray, rate_hz: float, target_hz: float | None) -> np.ndarray:
    if target_hz is None or len(frames) < 2 or abs(target_hz - rate_hz) < 1e-9:
        return frames
    n_out = max(1, round(len(frames) * target_hz / rate_hz))
    t_in = np.arange(len(frames)) / rate_hz
    t_out = np.arange(n_out) / target_hz
    return np.column_stack([np.interp(t_out, t_in, frames[:, c]) for c in range(frames.shape[1])])


def forearm_m(frames: np.ndarray) -> float:
    """Median hand-elbow distance over both arms: the person's own length unit."""
    left = np.linalg.norm(frames[:, 0:3] - frames[:, 3:6], axis=1)
    right = np.linalg.norm(frames[:, 6:9] - frames[:, 9:12], axis=1)
    med = float(np.median(np.concatenate([left, right])))
    return med if med > 1e-3 else 1.0


# --------------------------------------------------------------------------- state windows


def state_window_s(
    *,
    previous_start_s: float,
    previous_end_s: float,
    next_start_s: float,
    response_window_s: float = 6.0,
) -> tuple[float, float]:
    """The span of the state before a behavior (spec, "Scripted evaluation").

    From the start of the previous action to the earlier of the next action's start (the
    trial's end, for ``End``) and ``response_window_s`` after the previous action's end.
    """
    end = min(next_start_s, previous_end_s + response_window_s)
    return previous_start_s, max(end, previous_start_s)


def child_state_from_trial(
    trial: TrialRecording, *, start_s: float, end_s: float, embeddings: dict[str, np.ndarray]
) -> ChildState:
    """The participant's joints and phrases over ``[start_s, end_s)`` of a recorded trial.

    Phrases are those that start inside the window; ``embeddings`` maps their text to a unit
    vector (as :class:`~backend.learning.embedding.PhraseEmbedder` returns them).
    """
    rate = trial.child_rate_hz

    def index(t: float) -> int:
        return int(
            min(max(math.ceil((t - trial.child_t0_s) * rate - 1e-9), 0), len(trial.child_joints))
        )

    frames = trial.child_joints[index(start_s) : index(end_s)]
    phrases = tuple(
        (p.text, embeddings[p.text]) for p in trial.child_phrases if start_s <= p.start < end_s
    )
    return ChildState(joints=frames, rate_hz=rate, phrases=phrases, start_s=start_s, end_s=end_s)


def window_texts(trial: TrialRecording, start_s: float, end_s: float) -> list[str]:
    return [p.text for p in trial.child_phrases if start_s <= p.start < end_s]


# --------------------------------------------------------------------------- numerics


@contextmanager
def one_thread() -> Iterator[None]:
    """Run numba kernels on the calling thread: one query's few dozen DTWs finish before a
    parallel region would even get its threads scheduled (0.4 ms against 8 ms measured on a
    busy 2-core machine)."""
    n = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(n)


def positive_median(values: np.ndarray) -> float:
    v = values[np.isfinite(values) & (values > 0)]
    return float(np.median(v)) if len(v) else 1.0


def with_embedding_width(s: ActionSet, dim: int) -> ActionSet:
    """The set with embeddings ``dim`` wide; only a set without phrases may change width."""
    if s.embeddings.shape[1] == dim:
        return s
    if s.has_phrase.any():
        raise PolicyInputError(
            f"phrase embeddings have {s.embeddings.shape[1]} dimensions, expected {dim}"
        )
    return replace(s, embeddings=np.zeros((len(s), dim)))
