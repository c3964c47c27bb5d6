"""Shared data for the policy and evaluation tests: a small simulated dataset, the real
embedding model (loaded once per process), and an oracle model built from the annotations
(the "perfect clusters" / repaired condition).

Import the fixtures into a test module with ``from tests.policy_fixtures import *``. The heavy
objects are cached at module level, so two test modules share one copy.
"""

from __future__ import annotations

import os
from functools import cache
from typing import Any

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from backend.demonstrations.bundle import Demonstration
from backend.learning.distance import ActionDistance
from backend.learning.embedding import PhraseEmbedder
from backend.learning.evaluation import annotated_model, fit_distance
from backend.learning.policy import KNNPolicy, PolicyParams
from backend.learning.recordings import BehaviorModel, TrialRecording, trial_recordings
from backend.simulation import simulate_dataset

TRAIN_PARTICIPANTS = ("P01", "P02")
TEST_PARTICIPANT = "P03"

__all__ = [
    "TEST_PARTICIPANT",
    "TRAIN_PARTICIPANTS",
    "demos",
    "embedder",
    "fitted_policy",
    "oracle",
    "oracle_distance",
    "test_demos",
    "train_demos",
    "train_trials",
]


@cache
def _embedder() -> PhraseEmbedder:
    return PhraseEmbedder()


@cache
def _demos() -> tuple[Demonstration, ...]:
    return tuple(simulate_dataset(n_participants=3, n_sessions=3, n_trials=9, random_state=7))


@cache
def _oracle() -> tuple[BehaviorModel, ActionDistance]:
    train = [d for d in _demos() if d.session.participant in TRAIN_PARTICIPANTS]
    model = annotated_model(train)
    return model, fit_distance(model, embedder=_embedder())


@cache
def _policy(preset: str) -> KNNPolicy:
    model, distance = _oracle()
    trials = [
        t
        for d in _demos()
        if d.session.participant in TRAIN_PARTICIPANTS
        for t in trial_recordings(d)
    ]
    return KNNPolicy().fit(
        model, trials, distance=distance, embedder=_embedder(), params=PolicyParams(preset=preset)
    )


@pytest.fixture(scope="session")
def embedder() -> PhraseEmbedder:
    return _embedder()


@pytest.fixture(scope="session")
def demos() -> tuple[Demonstration, ...]:
    return _demos()


@pytest.fixture(scope="session")
def train_demos() -> list[Demonstration]:
    return [d for d in _demos() if d.session.participant in TRAIN_PARTICIPANTS]


@pytest.fixture(scope="session")
def test_demos() -> list[Demonstration]:
    return [d for d in _demos() if d.session.participant == TEST_PARTICIPANT]


@pytest.fixture(scope="session")
def train_trials(train_demos: list[Demonstration]) -> list[TrialRecording]:
    return [t for d in train_demos for t in trial_recordings(d)]


@pytest.fixture(scope="session")
def oracle() -> BehaviorModel:
    return _oracle()[0]


@pytest.fixture(scope="session")
def oracle_distance() -> ActionDistance:
    return _oracle()[1]


@pytest.fixture(scope="session", params=["default", "paper"])
def fitted_policy(request: Any) -> KNNPolicy:
    """The policy fitted on the oracle model, once per preset."""
    return _policy(request.param)
