"""Scripted evaluation (spec: "Scripted evaluation"): learn from training bundles, score on test
bundles, or score a stored (e.g. repaired) model. The CLI and the REST twin call this."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from backend.config import Settings
from backend.demonstrations import Demonstration

ProgressFn = Callable[[str, float], None]


def check_evaluable(train: Sequence[Demonstration], test: Sequence[Demonstration]) -> None:
    """Refuse, before any work, bundles that cannot be scored (no annotations)."""
    from backend.learning.evaluation import check_annotated

    check_annotated(train, "training")
    check_annotated(test, "test")


def run_evaluation(
    settings: Settings,
    *,
    train: Sequence[Demonstration],
    test: Sequence[Demonstration],
    preset: str = "default",
    k: int | None = None,
    threshold: float | None = None,
    learning_overrides: dict[str, Any] | None = None,
    model_id: int | None = None,
    decisions: Callable[[dict], None] | None = None,
    progress: ProgressFn | None = None,
) -> dict[str, Any]:
    """The spec's JSON object (plus ``provenance``) for these bundles."""
    from backend.learning.distance import ActionDistance
    from backend.learning.evaluation import evaluate
    from backend.learning.pipeline import LearningParams
    from backend.learning.policy import PolicyParams
    from backend.services.embedding import shared_embedder

    policy_params = PolicyParams(preset=preset, k=k, threshold=threshold)
    learning_params = LearningParams.from_dict({**(learning_overrides or {}), "preset": preset})
    model = distance = None
    if model_id is not None:
        from backend.db.session import session_scope
        from backend.services.models import behavior_model_of, get_version

        with session_scope(settings) as db:
            row = get_version(db, model_id, with_actions=True)
            model, _ = behavior_model_of(row)
            distance = ActionDistance.from_dict(row.distance_state) if row.distance_state else None
    return evaluate(
        train=train,
        test=test,
        learning_params=learning_params,
        policy_params=policy_params,
        embedder=shared_embedder(settings.embedding_model),
        model=model,
        model_version=model_id,
        distance=distance,
        decisions=decisions,
        progress=progress,
    )
