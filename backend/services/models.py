"""Learned models: learn from stored sessions, store immutable versions, read them back as trees.

Learning reads the store without annotations (``include_annotations=False``). A version is
written in one transaction with all its actions, so the store never holds half a model.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import select, update
from sqlalchemy.orm import Session, selectinload

from backend.config import Settings
from backend.db.models import ModelAction, ModelVersion
from backend.db.session import session_scope
from backend.learning.distance import ActionDistance
from backend.learning.evaluation import fit_distance
from backend.learning.recordings import (
    PRUNED,
    Action,
    BehaviorModel,
    TrialRecording,
    trial_recordings,
)
from backend.services.audit import record_audit
from backend.services.embedding import shared_embedder
from backend.services.jobs import complete_job
from backend.services.sessions import content_sha256, load_demonstrations, session_ids

ProgressFn = Callable[[str, float], None]


class ModelNotFoundError(LookupError):
    def __init__(self, model_id: int) -> None:
        self.model_id = model_id
        super().__init__(f"no model {model_id}")


class ActionNotFoundError(LookupError):
    def __init__(self, model_id: int, action_id: int) -> None:
        super().__init__(f"model {model_id} has no action {action_id}")


class NothingToLearnError(ValueError):
    """No stored sessions (or none of those named) to learn from."""


@dataclass(frozen=True)
class LearnedVersion:
    id: int
    n_skills: int
    n_behaviors: int
    n_actions: int
    warnings: list[str]
    timing_s: dict[str, float]

    def as_job_result(self) -> dict[str, Any]:
        return {
            "model_id": self.id,
            "n_skills": self.n_skills,
            "n_behaviors": self.n_behaviors,
            "n_actions": self.n_actions,
            "warnings": self.warnings,
            "timing_s": self.timing_s,
        }


def load_trials(
    db: Session, session_keys: Sequence[str] | None
) -> tuple[list[TrialRecording], dict[str, str]]:
    """The stored sessions' trials as learning sees them (no annotations) and their content hashes."""
    demos = load_demonstrations(db, session_keys, include_annotations=False)
    return [t for d in demos for t in trial_recordings(d)], {
        d.session.id: content_sha256(d) for d in demos
    }


def learn_model(
    settings: Settings,
    *,
    session_keys: Sequence[str] | None = None,
    params: dict[str, Any] | None = None,
    name: str = "",
    actor: str,
    progress: ProgressFn | None = None,
    job_id: int | None = None,
) -> LearnedVersion:
    """Learn a model from stored sessions (all of them by default) and store it as version 1 of a
    new line. With ``job_id``, the job is marked succeeded in the same transaction as the model."""
    from backend.learning.pipeline import LearningParams, learn_behavior_model
    from backend.learning.policy import PolicyParams

    with session_scope(settings) as db:
        keys = list(session_keys) if session_keys else session_ids(db)
        if not keys:
            raise NothingToLearnError(
                "no sessions are stored: import demonstrations first (tlfd import / tlfd demo)"
            )
        trials, hashes = load_trials(db, keys)
    learning_params = LearningParams.from_dict(params or {})
    result = learn_behavior_model(
        trials,
        params=learning_params,
        embedder=shared_embedder(settings.embedding_model),
        progress=progress,
    )
    if progress:
        progress("store", 0.0)
    with session_scope(settings) as db:
        row = store_model(
            db,
            result.model,
            name=name,
            preset=learning_params.preset,
            learning_params=learning_params.to_dict(),
            session_hashes=hashes,
            distance_state=result.distance.to_dict(),
            warnings=list(result.warnings),
            timing_s=dict(result.timing_s),
            actor=actor,
            policy_params={"params": PolicyParams(preset=learning_params.preset).to_dict()},
        )
        model = result.model
        learned = LearnedVersion(
            id=row.id,
            n_skills=len(model.skills()),
            n_behaviors=len(model.skill_of_behavior),
            n_actions=len(model.actions),
            warnings=list(result.warnings),
            timing_s=dict(result.timing_s),
        )
        if job_id is not None:
            complete_job(db, job_id, learned.as_job_result())
        return learned


def _typical_phrase(phrases: Sequence[str | None]) -> str:
    said = [p for p in phrases if p]
    if not said:
        return "(gesture only)"
    return Counter(said).most_common(1)[0][0]


def default_names(model: BehaviorModel) -> tuple[dict[str, str], dict[str, str]]:
    """Readable default names: a behavior by its most frequent phrase, a skill by the phrase
    its trials most often open with (the S^D)."""
    behavior_names: dict[str, str] = {}
    for b in sorted(model.skill_of_behavior):
        members = np.flatnonzero(model.behavior_of_action == b)
        behavior_names[str(b)] = _typical_phrase([model.actions[i].phrase for i in members])
    skill_names: dict[str, str] = {}
    for s in model.skills():
        openers = []
        for key, skill in model.trial_skill.items():
            if skill == s:
                idx = [i for i in model.actions_of_trial(key) if model.skill_of_action[i] == s]
                if idx:
                    openers.append(model.actions[idx[0]].phrase)
        skill_names[str(s)] = _typical_phrase(openers)
    return skill_names, behavior_names


def store_model(
    db: Session,
    model: BehaviorModel,
    *,
    name: str,
    preset: str,
    learning_params: dict[str, Any],
    session_hashes: dict[str, str],
    distance_state: dict[str, Any],
    warnings: list[str],
    timing_s: dict[str, float],
    actor: str,
    parent: ModelVersion | None = None,
    kind: str = "learned",
    deleted: np.ndarray | None = None,
    skill_names: dict[str, str] | None = None,
    behavior_names: dict[str, str] | None = None,
    policy_params: dict[str, Any] | None = None,
) -> ModelVersion:
    """Write a model version and all its actions (inside the caller's transaction)."""
    default_skills, default_behaviors = default_names(model)
    row = ModelVersion(
        name=name or (parent.name if parent else ""),
        kind=kind,
        preset=preset,
        learning_params=learning_params,
        policy_params=policy_params or {},
        session_keys=sorted(session_hashes),
        session_hashes=session_hashes,
        distance_state=distance_state,
        trial_skills=[[k[0], k[1], int(v)] for k, v in sorted(model.trial_skill.items())],
        skill_names={**default_skills, **(skill_names or {})},
        behavior_names={**default_behaviors, **(behavior_names or {})},
        warnings=warnings,
        timing_s=timing_s,
        created_by=actor,
        parent_id=parent.id if parent else None,
        version=(parent.version + 1) if parent else 1,
    )
    hidden = model.hidden if model.hidden is not None else np.zeros(len(model.actions), bool)
    deleted = deleted if deleted is not None else np.zeros(len(model.actions), bool)
    row.actions = [
        ModelAction(
            ordinal=i,
            session_key=a.session_id,
            trial_index=a.trial_index,
            start_s=a.start_s,
            end_s=a.end_s,
            phrase=a.phrase,
            skill=int(model.skill_of_action[i]),
            behavior=int(model.behavior_of_action[i]),
            hidden=bool(hidden[i]),
            deleted=bool(deleted[i]),
            rate_hz=a.rate_hz,
            n_frames=len(a.joints),
            joints=np.ascontiguousarray(a.joints, dtype="<f4").tobytes(),
        )
        for i, a in enumerate(model.actions)
    ]
    db.add(row)
    db.flush()
    row.lineage_id = parent.lineage_id if parent else row.id
    if not db.scalar(
        select(ModelVersion.id).where(ModelVersion.active.is_(True), ModelVersion.id != row.id)
    ):
        row.active = True  # the first model stored is the one the console uses
    record_audit(
        db,
        actor=actor,
        action=f"model.{kind}",
        target_type="model",
        target_id=str(row.id),
        detail={
            "parent": parent.id if parent else None,
            "actions": len(model.actions),
            "preset": preset,
        },
    )
    return row


def get_version(db: Session, model_id: int, *, with_actions: bool = False) -> ModelVersion:
    stmt = select(ModelVersion).where(ModelVersion.id == model_id)
    if with_actions:
        stmt = stmt.options(selectinload(ModelVersion.actions))
    row = db.scalar(stmt)
    if row is None:
        raise ModelNotFoundError(model_id)
    return row


def behavior_model_of(row: ModelVersion) -> tuple[BehaviorModel, np.ndarray]:
    """Rebuild the learning-side model of a stored version, and its ``deleted`` mask."""
    actions = [
        Action(
            session_id=a.session_key,
            trial_index=a.trial_index,
            start_s=a.start_s,
            end_s=a.end_s,
            phrase=a.phrase,
            joints=np.frombuffer(a.joints, dtype="<f4").reshape(a.n_frames, 12).astype(np.float64),
            rate_hz=a.rate_hz,
        )
        for a in row.actions
    ]
    deleted = np.array([a.deleted for a in row.actions], dtype=bool)
    skill = np.array([PRUNED if a.deleted else a.skill for a in row.actions], dtype=np.int64)
    behavior = np.array([PRUNED if a.deleted else a.behavior for a in row.actions], dtype=np.int64)
    model = BehaviorModel(
        actions=actions,
        skill_of_action=skill,
        behavior_of_action=behavior,
        trial_skill={(s, int(t)): int(k) for s, t, k in row.trial_skills},
        hidden=np.array([a.hidden for a in row.actions], dtype=bool),
        params=dict(row.learning_params),
    )
    return model, deleted


def version_distance(
    distance_state: dict[str, Any] | None, model: BehaviorModel, *, embedder: Any
) -> ActionDistance:
    """A version's fitted D_a; a model stored without one (an annotated oracle) gets D_a
    fitted on its own actions."""
    if distance_state:
        return ActionDistance.from_dict(distance_state)
    return fit_distance(model, embedder=embedder)


def version_summary(row: ModelVersion) -> dict[str, Any]:
    return {
        "id": row.id,
        "lineage_id": row.lineage_id,
        "version": row.version,
        "parent_id": row.parent_id,
        "name": row.name,
        "kind": row.kind,
        "status": row.status,
        "active": row.active,
        "preset": row.preset,
        "params": row.learning_params,
        "sessions": row.session_keys,
        "n_skills": len(row.skill_names),
        "n_behaviors": len(row.behavior_names),
        "warnings": row.warnings,
        "timing_s": row.timing_s,
        "created_by": row.created_by,
        "created_at": row.created_at.isoformat(),
    }


def list_versions(db: Session) -> list[dict[str, Any]]:
    return [version_summary(r) for r in db.scalars(select(ModelVersion).order_by(ModelVersion.id))]


def _action_out(a: ModelAction) -> dict[str, Any]:
    return {
        "id": a.ordinal,
        "session": a.session_key,
        "trial": a.trial_index,
        "start_s": a.start_s,
        "end_s": a.end_s,
        "phrase": a.phrase,
        "hidden": a.hidden,
        "deleted": a.deleted,
        "n_frames": a.n_frames,
    }


def model_tree(db: Session, model_id: int) -> dict[str, Any]:
    """The model as target skills -> behaviors -> actions, each named, sized, with its typical action."""
    row = get_version(db, model_id, with_actions=True)
    by_behavior: dict[int, list[ModelAction]] = {}
    skill_of_behavior: dict[int, int] = {}
    pruned: list[dict[str, Any]] = []
    for a in row.actions:
        if a.behavior == PRUNED or a.skill == PRUNED:
            pruned.append(_action_out(a))
            continue
        by_behavior.setdefault(a.behavior, []).append(a)
        skill_of_behavior[a.behavior] = a.skill
    skills: dict[int, list[int]] = {}
    for b, s in skill_of_behavior.items():
        skills.setdefault(s, []).append(b)
    trials_of_skill = Counter(int(k) for _, _, k in row.trial_skills)

    def typical(members: list[ModelAction]) -> int | None:
        live = [a for a in members if not a.hidden and not a.deleted]
        if not live:
            return None
        phrase = _typical_phrase([a.phrase for a in live])
        same = [a for a in live if (a.phrase or "(gesture only)") == phrase] or live
        return same[0].ordinal

    out_skills = []
    for s in sorted(skills):
        behaviors = []
        for b in sorted(skills[s], key=lambda b: -len(by_behavior[b])):
            members = by_behavior[b]
            behaviors.append(
                {
                    "id": b,
                    "name": row.behavior_names.get(str(b), f"behavior {b}"),
                    "n_actions": sum(not a.deleted for a in members),
                    "typical_action": typical(members),
                    "actions": [_action_out(a) for a in members],
                }
            )
        out_skills.append(
            {
                "id": s,
                "name": row.skill_names.get(str(s), f"skill {s}"),
                "n_trials": trials_of_skill.get(s, 0),
                "n_actions": sum(b["n_actions"] for b in behaviors),
                "typical_action": behaviors[0]["typical_action"] if behaviors else None,
                "behaviors": behaviors,
            }
        )
    return {**version_summary(row), "skills": out_skills, "pruned_actions": pruned}


def model_action(db: Session, model_id: int, action_id: int) -> dict[str, Any]:
    """One action with its joint segment (metres, demonstrator's body frame)."""
    a = db.scalar(
        select(ModelAction).where(
            ModelAction.version_id == model_id, ModelAction.ordinal == action_id
        )
    )
    if a is None:
        get_version(db, model_id)  # no such model says so; the row (tens of kB) only then
        raise ActionNotFoundError(model_id, action_id)
    joints = np.frombuffer(a.joints, dtype="<f4").reshape(a.n_frames, 12)
    return {
        **_action_out(a),
        "skill": a.skill,
        "behavior": a.behavior,
        "rate_hz": a.rate_hz,
        "joints": joints.round(4).tolist(),
    }


def activate_version(db: Session, model_id: int, *, actor: str) -> None:
    """Make this version the one the console uses."""
    row = get_version(db, model_id)
    if row.status != "ready":
        raise ValueError(f"model {model_id} is {row.status} and cannot be used")
    db.execute(update(ModelVersion).where(ModelVersion.active.is_(True)).values(active=False))
    row.active = True
    record_audit(
        db, actor=actor, action="model.activate", target_type="model", target_id=str(model_id)
    )


def active_version_id(db: Session) -> int | None:
    return db.scalar(select(ModelVersion.id).where(ModelVersion.active.is_(True)))
