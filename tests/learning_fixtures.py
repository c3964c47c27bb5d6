"""Fixtures and builders shared by the learning tests (import the fixtures you use by name)."""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence

import numpy as np
import pytest

from backend.demonstrations.bundle import Phrase
from backend.learning.embedding import PhraseEmbedder
from backend.learning.recordings import TrialRecording

os.environ.setdefault("HF_HUB_OFFLINE", "1")
from tests.shared_data import MSR_PATH

REST = np.array([0.2, 0.05, -0.55, 0.22, -0.02, -0.25, -0.2, 0.05, -0.55, -0.22, -0.02, -0.25])


@pytest.fixture(scope="session")
def embedder() -> PhraseEmbedder:
    """The real all-MiniLM-L6-v2 embedder, loaded once per test session."""
    emb = PhraseEmbedder()
    emb.embed(["warm up"])
    return emb


@pytest.fixture(scope="session")
def msr_gestures() -> list[dict]:
    if not MSR_PATH.exists():
        pytest.skip(f"{MSR_PATH} is not available")
    doc = json.loads(MSR_PATH.read_text())
    for g in doc["gestures"]:
        g["frames"] = np.asarray(g["frames"], dtype=np.float64)
    return doc["gestures"]


def bump(n: int, *, amplitude_m: float, channel: int = 8) -> np.ndarray:
    """A smooth there-and-back excursion of one channel over ``n`` frames (a raise of the hand)."""
    out = np.zeros((n, 12))
    out[:, channel] = amplitude_m * np.sin(np.linspace(0.0, np.pi, n)) ** 2
    return out


def make_trial(
    *,
    duration_s: float,
    gestures: Sequence[tuple[float, np.ndarray]] = (),
    phrases: Sequence[tuple[float, float, str]] = (),
    rate_hz: float = 20.0,
    jitter_m: float = 0.003,
    scale: float = 1.0,
    session_id: str = "S-test",
    trial_index: int = 0,
    seed: int = 0,
    rest: np.ndarray = REST,
) -> TrialRecording:
    """A synthetic trial: rest posture with tracker jitter, ``gestures`` added at their start
    times (offsets from rest, in metres before ``scale``), and robot ``phrases``."""
    rng = np.random.default_rng(seed)
    n = round(duration_s * rate_hz)
    frames = np.tile(rest, (n, 1))
    for start_s, offsets in gestures:
        i0 = round(start_s * rate_hz)
        i1 = min(n, i0 + len(offsets))
        frames[i0:i1] += offsets[: i1 - i0]
    frames = (frames + rng.normal(0.0, jitter_m, frames.shape)) * scale
    empty = np.zeros((0, 12))
    return TrialRecording(
        session_id=session_id,
        participant="P-test",
        trial_index=trial_index,
        start_s=0.0,
        end_s=duration_s,
        robot_joints=frames,
        robot_t0_s=0.0,
        robot_rate_hz=rate_hz,
        child_joints=empty,
        child_t0_s=0.0,
        child_rate_hz=rate_hz,
        robot_phrases=tuple(Phrase(s, e, t) for s, e, t in phrases),
    )


def word_by_word(phrases: Sequence[Phrase], *, gap_s: float) -> list[Phrase]:
    """``phrases`` as a recogniser that reports every word as its own phrase, ``gap_s`` apart
    (less where a phrase is too short for it), spread over each phrase's span."""
    words = []
    for p in phrases:
        w = p.text.split()
        gap = min(gap_s, 0.5 * (p.end - p.start) / max(len(w) - 1, 1))
        each = (p.end - p.start - gap * (len(w) - 1)) / len(w)
        words += [
            dataclasses.replace(
                p, start=p.start + k * (each + gap), end=p.start + k * (each + gap) + each, text=t
            )
            for k, t in enumerate(w)
        ]
    return words
