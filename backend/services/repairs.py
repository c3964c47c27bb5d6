"""Cluster repair (paper §IV-D): a server-side draft of a new model version, edited by operations.

A draft is its base version plus ``ops[:applied]``. The draft's state (each action's skill,
behavior, hidden and deleted flags, and the skill/behavior names) is never stored: it is
recomputed by replaying the operations over the base version's arrays with :func:`apply_ops`,
a pure function, so undo, redo, a reload and a re-base all give the same answer. Each
operation is checked against the state it applies to; a refused one changes nothing.

Concurrency is optimistic: every change names the draft ``revision`` it was made on and is
refused when the draft moved on; a save is refused when the model's line already has a newer
version than the draft's base (someone else saved first). A refused save keeps the draft open.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime
from typing import Annotated, Any, Literal, cast

import numpy as np
from pydantic import BaseModel, Field, TypeAdapter
from sqlalchemy import CursorResult, func, select, update
from sqlalchemy.orm import Session

from backend.db.models import AuditEntry, ModelAction, ModelDraft, ModelVersion, utcnow
from backend.learning.layout import ActionMap, skill_distances
from backend.learning.recordings import (
    PRUNED,
    BehaviorModel,
    prompted_actions,
    rewards_of_actions,
)
from backend.services.audit import record_audit
from backend.services.models import (
    _typical_phrase,
    behavior_model_of,
    get_version,
    store_model,
    version_distance,
    version_summary,
)

NAME_MAX = 200


# --------------------------------------------------------------------------- errors


class RepairNotFoundError(LookupError):
    """An action, behavior, skill or open draft that does not exist (HTTP 404)."""


class RepairConflictError(RuntimeError):
    """The request no longer fits the draft: stale revision, deleted twice, nothing to undo,
    a newer version saved meanwhile (HTTP 409)."""


class RepairInvalidError(ValueError):
    """An operation that cannot mean anything (merge a behavior with itself, split off all of
    a behavior, ...) (HTTP 422)."""


# --------------------------------------------------------------------------- operations


class _Op(BaseModel):
    model_config = {"extra": "forbid"}


class ReassignOp(_Op):
    """Move an action into an existing behavior (of the same or another skill)."""

    type: Literal["reassign"] = "reassign"
    action: int = Field(ge=0)
    behavior: int = Field(ge=0)


class ReassignNewOp(_Op):
    """Move an action into a new behavior of a skill."""

    type: Literal["reassign_new"] = "reassign_new"
    action: int = Field(ge=0)
    skill: int = Field(ge=0)
    name: str | None = Field(default=None, min_length=1, max_length=NAME_MAX)


class HideOp(_Op):
    """Hide an action (kept for policy training, never performed) or show it again."""

    type: Literal["hide"] = "hide"
    action: int = Field(ge=0)
    hidden: bool = True


class DeleteOp(_Op):
    """Delete a spurious action: excluded from the policy and from performance."""

    type: Literal["delete"] = "delete"
    action: int = Field(ge=0)


class RestoreOp(_Op):
    """Bring a deleted action back into its behavior."""

    type: Literal["restore"] = "restore"
    action: int = Field(ge=0)


class MergeOp(_Op):
    """Merge behaviors into the first one named (which keeps its name and skill)."""

    type: Literal["merge"] = "merge"
    behaviors: list[int] = Field(min_length=2, max_length=50)


class SplitOp(_Op):
    """Move some actions of a behavior into a new behavior of the same skill."""

    type: Literal["split"] = "split"
    behavior: int = Field(ge=0)
    actions: list[int] = Field(min_length=1, max_length=10_000)
    name: str | None = Field(default=None, min_length=1, max_length=NAME_MAX)


class RenameBehaviorOp(_Op):
    type: Literal["rename_behavior"] = "rename_behavior"
    behavior: int = Field(ge=0)
    name: str = Field(min_length=1, max_length=NAME_MAX)


class RenameSkillOp(_Op):
    type: Literal["rename_skill"] = "rename_skill"
    skill: int = Field(ge=0)
    name: str = Field(min_length=1, max_length=NAME_MAX)


RepairOp = Annotated[
    ReassignOp
    | ReassignNewOp
    | HideOp
    | DeleteOp
    | RestoreOp
    | MergeOp
    | SplitOp
    | RenameBehaviorOp
    | RenameSkillOp,
    Field(discriminator="type"),
]
_OP_ADAPTER: TypeAdapter[Any] = TypeAdapter(RepairOp)


def parse_op(data: dict[str, Any]) -> Any:
    return _OP_ADAPTER.validate_python(data)


# --------------------------------------------------------------------------- state


@dataclass(frozen=True)
class BaseActions:
    """What a draft reads of its base version: one entry per action (index = action id)."""

    version_id: int
    session: list[str]
    trial: list[int]
    start_s: list[float]
    end_s: list[float]
    phrase: list[str | None]
    skill: np.ndarray
    behavior: np.ndarray
    hidden: np.ndarray
    deleted: np.ndarray
    skill_names: dict[str, str]
    behavior_names: dict[str, str]
    trial_skills: list[list[Any]]

    @property
    def n(self) -> int:
        return len(self.session)


@dataclass
class DraftState:
    """The draft's assignment after some operations (a copy of the base arrays, then edited)."""

    skill: np.ndarray
    behavior: np.ndarray
    hidden: np.ndarray
    deleted: np.ndarray
    skill_names: dict[str, str]
    behavior_names: dict[str, str]
    next_behavior: int
    summaries: list[str] = field(default_factory=list)

    @classmethod
    def of(cls, base: BaseActions) -> DraftState:
        known = [int(b) for b in base.behavior if b != PRUNED]
        known += [int(k) for k in base.behavior_names if k.lstrip("-").isdigit()]
        return cls(
            skill=base.skill.copy(),
            behavior=base.behavior.copy(),
            hidden=base.hidden.copy(),
            deleted=base.deleted.copy(),
            skill_names=dict(base.skill_names),
            behavior_names=dict(base.behavior_names),
            next_behavior=max(known, default=-1) + 1,
        )

    def live(self) -> np.ndarray:
        return ~self.deleted & (self.behavior != PRUNED)

    def skill_of_behavior(self, behavior: int) -> int | None:
        idx = np.flatnonzero((self.behavior == behavior) & ~self.deleted)
        return int(self.skill[idx[0]]) if len(idx) else None

    def skills(self) -> set[int]:
        out = {int(k) for k in self.skill_names if k.lstrip("-").isdigit()}
        out |= {int(s) for s in self.skill[self.live()]}
        out.discard(PRUNED)
        return out


def load_base(db: Session, model_id: int) -> BaseActions:
    """The version's assignment arrays, without the joint blobs (a draft never needs them)."""
    row = get_version(db, model_id)
    cols = (
        ModelAction.ordinal,
        ModelAction.session_key,
        ModelAction.trial_index,
        ModelAction.start_s,
        ModelAction.end_s,
        ModelAction.phrase,
        ModelAction.skill,
        ModelAction.behavior,
        ModelAction.hidden,
        ModelAction.deleted,
    )
    rows = db.execute(
        select(*cols).where(ModelAction.version_id == model_id).order_by(ModelAction.ordinal)
    ).all()
    if [r[0] for r in rows] != list(range(len(rows))):
        raise RepairInvalidError(f"model {model_id} has gaps in its action numbering")
    return BaseActions(
        version_id=row.id,
        session=[r[1] for r in rows],
        trial=[int(r[2]) for r in rows],
        start_s=[float(r[3]) for r in rows],
        end_s=[float(r[4]) for r in rows],
        phrase=[r[5] for r in rows],
        skill=np.array([r[6] for r in rows], dtype=np.int64),
        behavior=np.array([r[7] for r in rows], dtype=np.int64),
        hidden=np.array([r[8] for r in rows], dtype=bool),
        deleted=np.array([r[9] for r in rows], dtype=bool),
        skill_names={str(k): str(v) for k, v in row.skill_names.items()},
        behavior_names={str(k): str(v) for k, v in row.behavior_names.items()},
        trial_skills=list(row.trial_skills),
    )


def _quote(text: str | None) -> str:
    return f"“{text}”" if text else "(gesture only)"


def _check_action(base: BaseActions, action: int) -> None:
    if not 0 <= action < base.n:
        raise RepairNotFoundError(f"there is no action {action} (the model has {base.n} actions)")


def _check_behavior(state: DraftState, behavior: int) -> int:
    skill = state.skill_of_behavior(behavior)
    if skill is None or skill == PRUNED:
        raise RepairNotFoundError(f"there is no behavior {behavior} in this draft")
    return skill


def _check_skill(state: DraftState, skill: int) -> None:
    if skill not in state.skills():
        raise RepairNotFoundError(f"there is no skill {skill} in this draft")


def _bname(state: DraftState, behavior: int) -> str:
    return state.behavior_names.get(str(behavior), f"behavior {behavior}")


def _sname(state: DraftState, skill: int) -> str:
    return state.skill_names.get(str(skill), f"skill {skill}")


def _new_behavior(state: DraftState, name: str | None, phrases: Sequence[str | None]) -> int:
    b = state.next_behavior
    state.next_behavior += 1
    state.behavior_names[str(b)] = name.strip() if name else _typical_phrase(phrases)
    return b


def apply_op(base: BaseActions, state: DraftState, op: Any) -> str:
    """Apply one operation to ``state`` in place (checked first); return what it did, in words."""
    if isinstance(op, ReassignOp | ReassignNewOp | HideOp | DeleteOp | RestoreOp):
        a = op.action
        _check_action(base, a)
        label = f"action {a} ({_quote(base.phrase[a])})"
    if isinstance(op, ReassignOp):
        if state.deleted[a]:
            raise RepairConflictError(f"action {a} is deleted: restore it before moving it")
        skill = _check_behavior(state, op.behavior)
        if state.behavior[a] == op.behavior:
            raise RepairInvalidError(f"action {a} is already in “{_bname(state, op.behavior)}”")
        state.skill[a], state.behavior[a] = skill, op.behavior
        return f"moved {label} to “{_bname(state, op.behavior)}” in “{_sname(state, skill)}”"
    if isinstance(op, ReassignNewOp):
        if state.deleted[a]:
            raise RepairConflictError(f"action {a} is deleted: restore it before moving it")
        _check_skill(state, op.skill)
        b = _new_behavior(state, op.name, [base.phrase[a]])
        state.skill[a], state.behavior[a] = op.skill, b
        return (
            f"moved {label} to a new behavior “{_bname(state, b)}” in “{_sname(state, op.skill)}”"
        )
    if isinstance(op, HideOp):
        if state.deleted[a]:
            raise RepairConflictError(f"action {a} is deleted: restore it first")
        if bool(state.hidden[a]) == op.hidden:
            raise RepairConflictError(f"action {a} is already {'hidden' if op.hidden else 'shown'}")
        state.hidden[a] = op.hidden
        return f"{'hid' if op.hidden else 'showed again'} {label}"
    if isinstance(op, DeleteOp):
        if state.deleted[a]:
            raise RepairConflictError(f"action {a} is already deleted")
        state.deleted[a] = True
        return f"deleted {label}"
    if isinstance(op, RestoreOp):
        if not state.deleted[a]:
            raise RepairConflictError(f"action {a} is not deleted")
        state.deleted[a] = False
        return f"restored {label}"
    if isinstance(op, MergeOp):
        if len(set(op.behaviors)) != len(op.behaviors):
            raise RepairInvalidError("a behavior cannot be merged with itself")
        into, *others = op.behaviors
        skill = _check_behavior(state, into)
        for b in others:
            _check_behavior(state, b)
        names = [f"“{_bname(state, b)}”" for b in others]
        for b in others:
            # deleted members move too, so a later restore lands in the merged behavior
            members = state.behavior == b
            state.skill[members], state.behavior[members] = skill, into
        return f"merged {', '.join(names)} into “{_bname(state, into)}”"
    if isinstance(op, SplitOp):
        skill = _check_behavior(state, op.behavior)
        chosen = sorted(set(op.actions))
        for a in chosen:
            _check_action(base, a)
            if state.behavior[a] != op.behavior or state.deleted[a]:
                raise RepairInvalidError(
                    f"action {a} is not in “{_bname(state, op.behavior)}”: only its own "
                    "actions can be split off"
                )
        n_live = int(np.count_nonzero((state.behavior == op.behavior) & ~state.deleted))
        if len(chosen) >= n_live:
            raise RepairInvalidError(
                "a split must leave at least one action in the behavior (rename it instead)"
            )
        b = _new_behavior(state, op.name, [base.phrase[a] for a in chosen])
        state.skill[chosen], state.behavior[chosen] = skill, b
        return (
            f"split {len(chosen)} action(s) of “{_bname(state, op.behavior)}” into a new "
            f"behavior “{_bname(state, b)}”"
        )
    if isinstance(op, RenameBehaviorOp):
        _check_behavior(state, op.behavior)
        name, old = op.name.strip(), _bname(state, op.behavior)
        if not name:
            raise RepairInvalidError("a name cannot be blank")
        state.behavior_names[str(op.behavior)] = name
        return f"renamed behavior “{old}” to “{name}”"
    if isinstance(op, RenameSkillOp):
        _check_skill(state, op.skill)
        name, old = op.name.strip(), _sname(state, op.skill)
        if not name:
            raise RepairInvalidError("a name cannot be blank")
        state.skill_names[str(op.skill)] = name
        return f"renamed skill “{old}” to “{name}”"
    raise RepairInvalidError(f"unknown operation {op!r}")


def apply_ops(base: BaseActions, ops: Sequence[dict[str, Any]]) -> DraftState:
    """The draft state after ``ops`` (stored operation records) over the base: deterministic."""
    state = DraftState.of(base)
    for record in ops:
        state.summaries.append(apply_op(base, state, parse_op(record["op"])))
    return state


# --------------------------------------------------------------------------- summaries


def change_summary(base: BaseActions, state: DraftState, ops: Sequence[dict[str, Any]]) -> dict:
    """What the repair changed, against the base: counts for the page, agreement as in §V-B."""
    both = ~state.deleted & ~base.deleted
    assigned = both & (base.behavior != PRUNED) & (state.behavior != PRUNED)
    n = int(np.count_nonzero(assigned))
    same_skill = int(np.count_nonzero(assigned & (state.skill == base.skill)))
    same_behavior = int(np.count_nonzero(assigned & (state.behavior == base.behavior)))
    kinds = Counter(r["op"]["type"] for r in ops)

    def renamed(names: dict[str, str], old: dict[str, str]) -> int:
        return sum(1 for k, v in names.items() if k in old and old[k] != v)

    return {
        "operations": len(ops),
        "moved": int(np.count_nonzero(both & (state.behavior != base.behavior))),
        "moved_to_other_skill": int(np.count_nonzero(both & (state.skill != base.skill))),
        "hidden": int(np.count_nonzero(~state.deleted & state.hidden & ~base.hidden)),
        "shown_again": int(np.count_nonzero(~state.deleted & ~state.hidden & base.hidden)),
        "deleted": int(np.count_nonzero(state.deleted & ~base.deleted)),
        "restored": int(np.count_nonzero(~state.deleted & base.deleted)),
        "merges": kinds.get("merge", 0),
        "splits": kinds.get("split", 0),
        "new_behaviors": kinds.get("split", 0) + kinds.get("reassign_new", 0),
        "renamed_behaviors": renamed(state.behavior_names, base.behavior_names),
        "renamed_skills": renamed(state.skill_names, base.skill_names),
        # §V-B cluster accuracy: share of (kept) actions whose repaired cluster is the original
        "skill_agreement": round(same_skill / n, 4) if n else None,
        "behavior_agreement": round(same_behavior / n, 4) if n else None,
    }


def _typical(base: BaseActions, state: DraftState, members: Sequence[int]) -> int | None:
    live = [a for a in members if not state.hidden[a]]
    if not live:
        return None
    phrase = _typical_phrase([base.phrase[a] for a in live])
    same = [a for a in live if (base.phrase[a] or "(gesture only)") == phrase] or live
    return same[0]


def draft_tree(base: BaseActions, state: DraftState) -> dict[str, Any]:
    """The draft as skills -> behaviors -> action ids, plus one flat, compact list of actions."""
    by_behavior: dict[int, list[int]] = {}
    skill_of: dict[int, int] = {}
    deleted_ids, pruned_ids = [], []
    for a in range(base.n):
        if state.deleted[a]:
            deleted_ids.append(a)
        elif state.behavior[a] == PRUNED or state.skill[a] == PRUNED:
            pruned_ids.append(a)
        else:
            b = int(state.behavior[a])
            by_behavior.setdefault(b, []).append(a)
            skill_of[b] = int(state.skill[a])
    trials_of_skill = Counter(int(k) for _, _, k in base.trial_skills)
    skills = []
    for s in sorted(state.skills()):
        behaviors: list[dict[str, Any]] = [
            {
                "id": b,
                "name": _bname(state, b),
                "n_actions": len(by_behavior[b]),
                "n_hidden": int(sum(bool(state.hidden[a]) for a in by_behavior[b])),
                "typical_action": _typical(base, state, by_behavior[b]),
                "actions": by_behavior[b],
            }
            for b in sorted(b for b, sk in skill_of.items() if sk == s)
        ]
        largest = max(behaviors, key=lambda x: x["n_actions"], default=None)
        skills.append(
            {
                "id": s,
                "name": _sname(state, s),
                "n_trials": trials_of_skill.get(s, 0),
                "n_actions": sum(x["n_actions"] for x in behaviors),
                "typical_action": largest["typical_action"] if largest else None,
                "behaviors": behaviors,
            }
        )
    actions = [
        {
            "id": a,
            "session": base.session[a],
            "trial": base.trial[a],
            "start_s": round(base.start_s[a], 3),
            "end_s": round(base.end_s[a], 3),
            "phrase": base.phrase[a],
            "skill": int(state.skill[a]),
            "behavior": int(state.behavior[a]),
            "hidden": bool(state.hidden[a]),
            "deleted": bool(state.deleted[a]),
            "moved": bool(state.behavior[a] != base.behavior[a]),
        }
        for a in range(base.n)
    ]
    return {
        "skills": skills,
        "actions": actions,
        "deleted_actions": deleted_ids,
        "pruned_actions": pruned_ids,
    }


# --------------------------------------------------------------------------- the cluster map


MAP_NEIGHBORS = 3
"""How many nearest actions each point of a skill's map names."""

MAP_MAX_ACTIONS = 800
"""Most actions one skill's map lays out: D_a between them and the layout are quadratic
(2 s at 500 actions, 13 s at 1500 on 2 cores); a typical skill holds 30-60."""


def skill_map(db: Session, model_id: int, skill: int, *, embedder: Any) -> dict[str, Any]:
    """A picture of one skill's clusters: its actions in the plane, the distances its
    behaviors were cut on (:func:`~backend.learning.layout.skill_distances`) kept as well as
    two dimensions allow (:class:`~backend.learning.layout.ActionMap`).

    The actions are those the skill holds in the open draft (the version's own when none is
    open), hidden ones included, deleted and unassigned ones not. Coordinates are centred and
    scaled into [-1, 1] (one factor for both axes, so distances keep their proportions,
    ``scale`` D_a units to one map unit). Each point names its ``MAP_NEIGHBORS`` nearest
    actions in the skill, with their distances. The points carry no behavior: the page
    colours them from the draft it already has.
    """
    base = load_base(db, model_id)  # without the joint blobs: bad input is refused first
    draft = _open_draft(db, model_id)
    state = apply_ops(base, draft.ops[: draft.applied] if draft is not None else [])
    if skill not in state.skills():
        raise RepairNotFoundError(f"model {model_id} has no skill {skill}")
    members = np.flatnonzero((state.skill == skill) & state.live())
    if len(members) > MAP_MAX_ACTIONS:
        raise RepairInvalidError(
            f"skill {skill} holds {len(members)} actions; a map lays out at most "
            f"{MAP_MAX_ACTIONS}: split the skill first"
        )
    row = get_version(db, model_id, with_actions=True)
    model, _deleted = behavior_model_of(row)
    metric = version_distance(row.distance_state, model, embedder=embedder)
    reweigh = (row.learning_params or {}).get("behavior_modality") == "opening"
    d, gesture_weight = skill_distances(
        model, members, distance=metric, embedder=embedder, reweigh=reweigh
    )
    layout = ActionMap().fit(d)
    # Each action's nearest actions in those distances (not in the flat picture): the page
    # draws them from the selected action, the evidence that ties it to its neighbours.
    k = min(MAP_NEIGHBORS, len(members) - 1)
    off = np.where(np.eye(len(d), dtype=bool), np.inf, d)
    nearest = np.argsort(off, axis=1, kind="stable")[:, : max(k, 0)]
    xy, half = layout.embedding_, 0.0
    if len(xy):  # centre the picture, fit its longer side to [-1, 1]
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        half = float((hi - lo).max()) / 2
        xy = (xy - (lo + hi) / 2) / half if half > 0 else xy - lo
    return {
        "model_id": model_id,
        "skill": skill,
        "method": "metric MDS (SMACOF from the classical layout) of the distances the skill's "
        "behaviors were cut on: D_a, its gesture part reweighed as stage 3 chose"
        if gesture_weight is not None
        else "metric MDS (SMACOF from the classical layout) of D_a between the skill's actions",
        "gesture_weight": gesture_weight,
        "scale": round(half, 4) if half > 0 else None,
        "stress": round(layout.stress_, 4),
        "fit": layout.fit_word_,
        "median_distance": round(float(np.median(d[np.triu_indices(len(d), 1)])), 4)
        if len(d) > 1
        else None,
        "points": [
            {
                "action": int(a),
                "x": round(float(x), 4),
                "y": round(float(y), 4),
                "nearest": [
                    {"action": int(members[j]), "distance": round(float(d[i, j]), 4)}
                    for j in nearest[i]
                ],
            }
            for i, (a, (x, y)) in enumerate(zip(members, xy, strict=True))
        ],
    }


# --------------------------------------------------------------------------- drafts in the store


def _open_draft(db: Session, model_id: int, *, lock: bool = False) -> ModelDraft | None:
    stmt = select(ModelDraft).where(
        ModelDraft.base_version_id == model_id, ModelDraft.status == "open"
    )
    if lock:
        stmt = stmt.with_for_update()
    return db.scalar(stmt.order_by(ModelDraft.id.desc()))


def require_draft(db: Session, model_id: int, *, lock: bool = False) -> ModelDraft:
    draft = _open_draft(db, model_id, lock=lock)
    if draft is None:
        get_version(db, model_id)  # an unknown model is a 404 of its own
        last = db.scalar(
            select(ModelDraft)
            .where(ModelDraft.base_version_id == model_id)
            .order_by(ModelDraft.id.desc())
        )
        if last is not None and last.status == "saved":
            raise RepairConflictError(
                f"the repair of model {model_id} was saved as model {last.saved_version_id}: "
                f"open that version to repair further"
            )
        raise RepairNotFoundError(
            f"model {model_id} has no open repair draft: start one with POST "
            f"/api/v1/models/{model_id}/drafts"
        )
    return draft


def _check_revision(draft: ModelDraft, revision: int) -> None:
    if revision != draft.revision:
        raise RepairConflictError(
            f"the draft changed since you loaded it (it is at revision {draft.revision}, "
            f"you sent {revision}), probably in another window or by another therapist: "
            "reload to see the current draft; nothing was changed"
        )


def newer_version(db: Session, base: ModelVersion) -> ModelVersion | None:
    """The newest version of the base's line saved after it, if any."""
    return db.scalar(
        select(ModelVersion)
        .where(
            ModelVersion.lineage_id == base.lineage_id,
            ModelVersion.version > base.version,
            ModelVersion.id != base.id,
        )
        .order_by(ModelVersion.version.desc(), ModelVersion.id.desc())
    )


def _history(draft: ModelDraft, summaries: Sequence[str]) -> list[dict[str, Any]]:
    out = []
    for i, record in enumerate(draft.ops):
        out.append(
            {
                "index": i,
                "type": record["op"]["type"],
                "op": record["op"],
                "summary": summaries[i] if i < len(summaries) else record.get("summary", ""),
                "by": record.get("by", ""),
                "at": record.get("at", ""),
                "applied": i < draft.applied,
            }
        )
    return out


def draft_view(db: Session, draft: ModelDraft, *, base: BaseActions | None = None) -> dict:
    """Everything the Repair page shows of a draft: state, tree, changes, history, staleness."""
    row = get_version(db, draft.base_version_id)
    base = base or load_base(db, draft.base_version_id)
    applied = draft.ops[: draft.applied]
    state = apply_ops(base, applied)
    newer = newer_version(db, row)
    history = _history(draft, state.summaries)
    return {
        "draft": {
            "id": draft.id,
            "base_version_id": draft.base_version_id,
            "status": draft.status,
            "revision": draft.revision,
            "applied": draft.applied,
            "n_ops": len(draft.ops),
            "can_undo": draft.applied > 0,
            "can_redo": draft.applied < len(draft.ops),
            "undo_label": history[draft.applied - 1]["summary"] if draft.applied > 0 else None,
            "redo_label": history[draft.applied]["summary"]
            if draft.applied < len(draft.ops)
            else None,
            "created_by": draft.created_by,
            "created_at": draft.created_at.isoformat(),
            "stale": newer is not None,
            "newer_version": version_summary(newer) if newer is not None else None,
        },
        "model": version_summary(row),
        "changes": change_summary(base, state, applied),
        "history": history,
        **draft_tree(base, state),
    }


def _lock_version(db: Session, model_id: int) -> None:
    """Row lock on the version (PostgreSQL; SQLite serialises writers by itself)."""
    db.execute(select(ModelVersion.id).where(ModelVersion.id == model_id).with_for_update())


def start_draft(db: Session, model_id: int, *, actor: str) -> tuple[ModelDraft, bool]:
    """Resume the open draft on this version, or start one. Returns (draft, created)."""
    _lock_version(db, model_id)  # two first visits at once start one draft, not two
    row = get_version(db, model_id)
    draft = _open_draft(db, model_id)
    if draft is not None:
        return draft, False
    if row.status != "ready":
        raise RepairConflictError(f"model {model_id} is {row.status} and cannot be repaired")
    draft = ModelDraft(base_version_id=model_id, created_by=actor, ops=[], applied=0, revision=0)
    db.add(draft)
    db.flush()
    record_audit(
        db,
        actor=actor,
        action="repair.start",
        target_type="model",
        target_id=str(model_id),
        detail={"draft": draft.id, "summary": f"started repair draft {draft.id}"},
    )
    return draft, True


def _commit_change(
    db: Session, draft: ModelDraft, *, revision: int, ops: list[dict[str, Any]], applied: int
) -> None:
    """Compare-and-set on the revision, so two concurrent writers cannot both win."""
    # SQLAlchemy types execute() as Result; an UPDATE's result is a CursorResult (rowcount).
    res = cast(
        CursorResult[Any],
        db.execute(
            update(ModelDraft)
            .where(
                ModelDraft.id == draft.id,
                ModelDraft.revision == revision,
                ModelDraft.status == "open",
            )
            .values(ops=ops, applied=applied, revision=revision + 1, updated_at=utcnow())
            .execution_options(synchronize_session=False)
        ),
    )
    if res.rowcount != 1:
        raise RepairConflictError(
            "the draft changed while your change was being made: reload; nothing was changed"
        )
    db.refresh(draft)


def apply_draft_op(
    db: Session, model_id: int, op: Any, *, revision: int, actor: str
) -> dict[str, Any]:
    """Check ``op`` against the draft's current state and append it (dropping any undone tail)."""
    draft = require_draft(db, model_id, lock=True)
    _check_revision(draft, revision)
    base = load_base(db, model_id)
    state = apply_ops(base, draft.ops[: draft.applied])
    summary = apply_op(base, state, op)
    record = {
        "op": op.model_dump(exclude_none=True),
        "by": actor,
        "at": utcnow().isoformat(),
        "summary": summary,
    }
    ops = [*draft.ops[: draft.applied], record]
    _commit_change(db, draft, revision=revision, ops=ops, applied=len(ops))
    record_audit(
        db,
        actor=actor,
        action=f"repair.{op.type}",
        target_type="model",
        target_id=str(model_id),
        detail={
            "draft": draft.id,
            "revision": draft.revision,
            "op": record["op"],
            "summary": summary,
        },
    )
    return draft_view(db, draft, base=base)


def move_pointer(
    db: Session, model_id: int, *, step: Literal[-1, 1], revision: int, actor: str
) -> dict[str, Any]:
    """Undo (``step=-1``) or redo (``step=1``) one operation."""
    draft = require_draft(db, model_id, lock=True)
    _check_revision(draft, revision)
    target = draft.applied + step
    if target < 0:
        raise RepairConflictError("there is nothing to undo")
    if target > len(draft.ops):
        raise RepairConflictError("there is nothing to redo")
    record = draft.ops[min(draft.applied, target)]
    _commit_change(db, draft, revision=revision, ops=list(draft.ops), applied=target)
    word = "undo" if step < 0 else "redo"
    record_audit(
        db,
        actor=actor,
        action=f"repair.{word}",
        target_type="model",
        target_id=str(model_id),
        detail={
            "draft": draft.id,
            "revision": draft.revision,
            "op": record["op"],
            "summary": f"{word}: {record.get('summary', record['op']['type'])}",
        },
    )
    return draft_view(db, draft)


def discard_draft(db: Session, model_id: int, *, revision: int | None, actor: str) -> None:
    draft = require_draft(db, model_id, lock=True)
    if revision is not None:
        _check_revision(draft, revision)
    draft.status = "discarded"
    record_audit(
        db,
        actor=actor,
        action="repair.discard",
        target_type="model",
        target_id=str(model_id),
        detail={
            "draft": draft.id,
            "operations": draft.applied,
            "summary": f"discarded repair draft {draft.id} ({draft.applied} operation(s))",
        },
    )


def _trial_skills(
    base: BaseActions, state: DraftState, original: list[list[Any]]
) -> dict[tuple[str, int], int]:
    """Trials whose actions changed skill take the skill most of their kept actions now have."""
    out = {(str(s), int(t)): int(k) for s, t, k in original}
    changed = {
        (base.session[a], base.trial[a]) for a in np.flatnonzero(state.skill != base.skill).tolist()
    }
    live = state.live()
    for key in changed:
        idx = [a for a in range(base.n) if (base.session[a], base.trial[a]) == key and live[a]]
        if not idx:
            continue
        counts = Counter(int(state.skill[a]) for a in idx).most_common()
        top = [s for s, c in counts if c == counts[0][1]]
        out[key] = out[key] if out.get(key) in top else min(top)
    return out


def save_draft(
    db: Session, model_id: int, *, revision: int, actor: str, name: str | None = None
) -> ModelVersion:
    """Materialise the draft as a new version (parent = base, kind ``repaired``)."""
    _lock_version(db, model_id)  # saves on one base run one at a time (PostgreSQL)
    draft = require_draft(db, model_id, lock=True)
    _check_revision(draft, revision)
    # claim the draft first: of two concurrent saves of it only one gets past this
    _commit_change(db, draft, revision=revision, ops=list(draft.ops), applied=draft.applied)
    row = get_version(db, model_id, with_actions=True)
    newer = newer_version(db, row)
    if newer is not None:
        raise RepairConflictError(
            f"model {row.name or row.id} already has a newer version {newer.version} "
            f"(model {newer.id}, saved by {newer.created_by or 'someone'} at "
            f"{_when(newer.created_at)}) made after this draft's base: your draft is kept; "
            f"re-base it onto version {newer.version} or discard it"
        )
    if draft.applied == 0:
        raise RepairInvalidError("the draft has no changes to save")
    base = load_base(db, model_id)
    state = apply_ops(base, draft.ops[: draft.applied])
    model, _ = behavior_model_of(row)
    model.skill_of_action = state.skill.copy()
    model.behavior_of_action = state.behavior.copy()
    model.hidden = state.hidden.copy()
    model.trial_skill = _trial_skills(base, state, row.trial_skills)
    present = {str(int(b)) for b in state.behavior if b != PRUNED}
    changes = change_summary(base, state, draft.ops[: draft.applied])
    new = store_model(
        db,
        model,
        name=(name or "").strip() or row.name,
        preset=row.preset,
        learning_params=dict(row.learning_params),
        session_hashes=dict(row.session_hashes),
        distance_state=dict(row.distance_state),
        warnings=list(row.warnings),
        timing_s=dict(row.timing_s),
        actor=actor,
        parent=row,
        kind="repaired",
        deleted=state.deleted.copy(),
        skill_names={k: v for k, v in state.skill_names.items()},
        behavior_names={k: v for k, v in state.behavior_names.items() if k in present},
        # the policy's settings and any folded live teaching carry over to the repaired version
        policy_params=dict(row.policy_params or {}),
    )
    # the names of behaviors a merge emptied are not carried into the new version
    new.behavior_names = {k: v for k, v in new.behavior_names.items() if k in present}
    draft.status = "saved"
    draft.saved_version_id = new.id
    record_audit(
        db,
        actor=actor,
        action="repair.save",
        target_type="model",
        target_id=str(model_id),
        detail={
            "draft": draft.id,
            "saved_version": new.id,
            "changes": changes,
            "summary": f"saved the repair as version {new.version} (model {new.id})",
        },
    )
    db.flush()
    return new


def rebase_draft(db: Session, model_id: int, *, revision: int, actor: str) -> dict[str, Any]:
    """Replay the draft's operations onto the newest version of its line; keep those that still
    apply, report those that do not. The old draft is closed, the new one is open."""
    draft = require_draft(db, model_id, lock=True)
    _check_revision(draft, revision)
    row = get_version(db, model_id)
    newer = newer_version(db, row)
    if newer is None:
        raise RepairConflictError("the draft's base is the newest version: nothing to re-base onto")
    waiting = _open_draft(db, newer.id, lock=True)
    if waiting is not None and waiting.ops:
        raise RepairConflictError(
            f"version {newer.version} (model {newer.id}) already has an open draft with changes "
            f"by {waiting.created_by or 'someone'}: open it there, or discard it first"
        )
    if waiting is not None:  # an empty draft (opened just by looking) holds nothing to lose
        waiting.status = "discarded"
    base = load_base(db, newer.id)
    state = DraftState.of(base)
    kept, skipped = [], []
    for record in draft.ops[: draft.applied]:
        try:
            apply_op(base, state, parse_op(record["op"]))
            kept.append(record)
        except (RepairNotFoundError, RepairConflictError, RepairInvalidError) as exc:
            skipped.append({"op": record["op"], "reason": str(exc)})
    draft.status = "discarded"
    new = ModelDraft(
        base_version_id=newer.id, created_by=actor, ops=kept, applied=len(kept), revision=0
    )
    db.add(new)
    db.flush()
    record_audit(
        db,
        actor=actor,
        action="repair.rebase",
        target_type="model",
        target_id=str(newer.id),
        detail={
            "from_draft": draft.id,
            "from_model": model_id,
            "draft": new.id,
            "kept": len(kept),
            "skipped": skipped,
            "summary": f"re-based repair draft {draft.id} from model {model_id}: "
            f"{len(kept)} operation(s) kept, {len(skipped)} no longer applied",
        },
    )
    return {**draft_view(db, new, base=base), "skipped": skipped}


def _when(at: datetime) -> str:
    return at.strftime("%Y-%m-%d %H:%M UTC")


# --------------------------------------------------------------------------- audit trail


def audit_trail(db: Session, model_id: int, *, limit: int = 500) -> list[dict[str, Any]]:
    """Who did what, when, to every version of this model's line (newest first)."""
    row = get_version(db, model_id)
    ids = [
        str(i)
        for i in db.scalars(
            select(ModelVersion.id).where(
                func.coalesce(ModelVersion.lineage_id, ModelVersion.id)
                == (row.lineage_id or row.id)
            )
        )
    ]
    entries = db.scalars(
        select(AuditEntry)
        .where(AuditEntry.target_type == "model", AuditEntry.target_id.in_(ids))
        .order_by(AuditEntry.id.desc())
        .limit(limit)
    )
    return [
        {
            "id": e.id,
            "at": e.at.isoformat(),
            "actor": e.actor,
            "action": e.action,
            "model_id": int(e.target_id),
            "summary": (e.detail or {}).get("summary") or e.action,
            "detail": e.detail,
        }
        for e in entries
    ]


# --------------------------------------------------------------------------- impact

IMPACT_JOB = "repair_impact"
# (model, store, held-out group, annotated) -> the raw model's policy and its annotation score
_BEFORE_CACHE: dict[tuple[Any, ...], tuple[Any, dict | None]] = {}


class ImpactUnavailableError(RuntimeError):
    """The impact cannot be measured: fewer than two stored sessions to hold out (HTTP 409)."""


def repaired_model(row: ModelVersion, base: BaseActions, state: DraftState) -> BehaviorModel:
    """The learning-side model of the draft: deleted actions PRUNED, as a saved version reads."""
    model, _ = behavior_model_of(row)
    model.skill_of_action = np.where(state.deleted, PRUNED, state.skill)
    model.behavior_of_action = np.where(state.deleted, PRUNED, state.behavior)
    model.hidden = state.hidden.copy()
    model.trial_skill = _trial_skills(base, state, row.trial_skills)
    return model


def _restrict(model: BehaviorModel, sessions: set[str]) -> BehaviorModel:
    idx = [i for i, a in enumerate(model.actions) if a.session_id in sessions]
    assert model.hidden is not None  # BehaviorModel.__post_init__ fills it in
    return BehaviorModel(
        [model.actions[i] for i in idx],
        model.skill_of_action[idx],
        model.behavior_of_action[idx],
        {k: v for k, v in model.trial_skill.items() if k[0] in sessions},
        hidden=model.hidden[idx],
        params=dict(model.params),
    )


def _majority_map(raw: BehaviorModel, repaired: BehaviorModel) -> dict[int, int]:
    """Each raw behavior -> the repaired behavior holding most of its actions (merges, moves)."""
    votes: dict[int, Counter[int]] = {}
    for b0, b1 in zip(
        raw.behavior_of_action.tolist(), repaired.behavior_of_action.tolist(), strict=True
    ):
        if b0 != PRUNED and b1 != PRUNED:
            votes.setdefault(b0, Counter())[b1] += 1
    return {b: min(c.items(), key=lambda kv: (-kv[1], kv[0]))[0] for b, c in votes.items()}


def _fold_groups(trials: Sequence[Any]) -> tuple[str, dict[str, str]]:
    """Hold out one participant at a time (one session, if there is a single participant)."""
    part = {t.session_id: t.participant for t in trials}
    if len(set(part.values())) >= 2:
        return "participant", part
    return "session", {s: s for s in part}


def _replay_clusters(
    policy: Any,
    cond: BehaviorModel,
    truth: BehaviorModel,
    to_truth: dict[int, int] | None,
    trials: Sequence[Any],
    embedder: Any,
    tally: dict[str, list[bool]],
) -> None:
    """The paper's measure on held-out trials: the policy of ``cond`` suggests each next
    behavior; it is right when (mapped to the repaired clusters) it is the repaired behavior."""
    from backend.learning.states import (
        END,
        PolicyInputError,
        PolicyState,
        child_state_from_trial,
        state_window_s,
    )

    texts = sorted({p.text for t in trials for p in t.child_phrases})
    emb = dict(zip(texts, embedder.embed(texts), strict=True)) if texts else {}
    matcher = policy.executed_action_matcher()
    window = policy.params_.response_window_s
    known = {b for bs in policy.behaviors_of_skill_.values() for b in bs}
    for trial in trials:
        idx = [
            i for i in truth.actions_of_trial(trial.key) if truth.behavior_of_action[i] != PRUNED
        ]
        skill = cond.trial_skill.get(trial.key, PRUNED)
        if not idx:
            continue
        history: list[int] = []
        acts = [truth.actions[i] for i in idx]
        pressed = prompted_actions(trial, acts)
        rewarded = rewards_of_actions(trial, acts)
        expected: int | None = None  # what the policy suggested for the action now read
        for t in range(1, len(idx) + 1):
            prev = truth.actions[idx[t - 1]]
            nxt = truth.actions[idx[t]].start_s if t < len(idx) else trial.end_s
            want = int(truth.behavior_of_action[idx[t]]) if t < len(idx) else END
            right, certain = False, False
            if skill != PRUNED and skill in policy.skills_:
                b = int(cond.behavior_of_action[idx[t - 1]])
                if b == PRUNED or b not in known:
                    b = matcher.behavior_of(
                        skill,
                        prev,
                        None,
                        opens_trial=t == 1,
                        prompted=pressed[t - 1],
                        reward=rewarded[t - 1],
                        expected=expected,
                    )
                history.append(b)
                expected = None
                start, end = state_window_s(
                    previous_start_s=prev.start_s,
                    previous_end_s=prev.end_s,
                    next_start_s=nxt,
                    response_window_s=window,
                )
                child = child_state_from_trial(trial, start_s=start, end_s=end, embeddings=emb)
                try:
                    s = policy.suggest(
                        PolicyState(skill=skill, history=tuple(history), child=child)
                    )
                except PolicyInputError:
                    pass
                else:
                    expected = s.behavior
                    got = (
                        s.behavior
                        if s.behavior == END or to_truth is None
                        else to_truth.get(s.behavior)
                    )
                    right, certain = got == want, bool(s.certain)
            tally["all"].append(right)
            tally["certain" if certain else "uncertain"].append(right)


def _cells(tally: dict[str, list[bool]]) -> dict[str, Any]:
    return {
        k: {"accuracy": round(float(np.mean(v)), 4) if v else None, "n": len(v)}
        for k, v in tally.items()
    }


def _fit_and_score(
    model: BehaviorModel, fold: tuple[Any, ...], tools: tuple[Any, ...]
) -> tuple[Any, dict | None]:
    """The policy of ``model`` on one fold's training sessions, and (annotated data) the
    scripted evaluation's accuracy on the held-out sessions."""
    from backend.learning.policy import KNNPolicy

    train_s, train_trials, train_demos, test_demos, annotated = fold
    distance, embedder, params = tools
    sub = _restrict(model, train_s)
    if not sub.skills():
        return None, None
    policy = KNNPolicy().fit(sub, train_trials, distance=distance, embedder=embedder, params=params)
    if not annotated:
        return policy, None
    from backend.learning.evaluation import evaluate

    scored = evaluate(
        train=train_demos,
        test=test_demos,
        model=sub,
        distance=distance,
        policy_params=params,
        embedder=embedder,
    )
    return policy, scored["policy"]["all"]


def measure_impact(
    settings: Any,
    *,
    model_id: int,
    draft_id: int,
    revision: int,
    progress: Any = None,
) -> dict[str, Any]:
    """Policy accuracy before and after the repair, each trial replayed with its participant held
    out of the policy's table (as the policy's own calibration does):

    * ``clusters``: the paper's measure (§V-B), the repaired clusters as the truth;
    * ``annotations``: the scripted evaluation against the sessions' annotations, when every
      session has them.
    """
    from backend.db.session import session_scope
    from backend.learning.policy import PolicyParams
    from backend.services.embedding import shared_embedder
    from backend.services.sessions import load_demonstrations

    report = progress or (lambda stage, frac: None)
    t_start = time.perf_counter()
    with session_scope(settings) as db:
        draft = db.get(ModelDraft, draft_id)
        if draft is None or draft.base_version_id != model_id:
            raise RepairNotFoundError(f"no draft {draft_id} on model {model_id}")
        if draft.revision != revision:
            raise RepairConflictError(
                "the draft changed before its impact was measured: measure again"
            )
        row = get_version(db, model_id, with_actions=True)
        base = load_base(db, model_id)
        state = apply_ops(base, draft.ops[: draft.applied])
        changes = change_summary(base, state, draft.ops[: draft.applied])
        raw, _ = behavior_model_of(row)
        fixed = repaired_model(row, base, state)
        demos = load_demonstrations(db, row.session_keys, include_annotations=True)
        distance_state, policy_params = dict(row.distance_state), dict(row.policy_params)
    from backend.learning.recordings import trial_recordings

    trials = [t for d in demos for t in trial_recordings(d)]
    how, group = _fold_groups(trials)
    folds = sorted(set(group.values()))
    if len(folds) < 2:
        raise ImpactUnavailableError(
            "the impact needs at least two stored sessions, so each can be replayed with the "
            "other's demonstrations"
        )
    embedder = shared_embedder(settings.embedding_model)
    params = PolicyParams.from_dict((policy_params or {}).get("params") or None)
    distance = version_distance(distance_state, raw, embedder=embedder)
    to_repaired = _majority_map(raw, fixed)
    tallies: dict[str, dict[str, list[bool]]] = {
        c: {"all": [], "certain": [], "uncertain": []} for c in ("before", "after")
    }
    annotated = all(
        (d.annotations or {}).get("actions") and (d.annotations or {}).get("trials") for d in demos
    )
    ann_results: dict[str, list[dict]] = {"before": [], "after": []}
    # an unchanged clustering (only names or hidden flags edited) trains the very same policy
    same = np.array_equal(raw.behavior_of_action, fixed.behavior_of_action) and np.array_equal(
        raw.skill_of_action, fixed.skill_of_action
    )
    steps, step = 2 * len(folds), 0
    for fold in folds:
        train_s = {s for s, g in group.items() if g != fold}
        test_trials = [t for t in trials if group[t.session_id] == fold]
        train_trials = [t for t in trials if t.session_id in train_s]
        train_demos = [d for d in demos if d.session.id in train_s]
        test_demos = [d for d in demos if group[d.session.id] == fold]

        fold_data = (train_s, train_trials, train_demos, test_demos, annotated)
        tools = (distance, embedder, params)

        # the raw model's side does not depend on the draft: fitted once per process
        key = (model_id, settings.resolved_database_url, fold, annotated)
        if key not in _BEFORE_CACHE:
            _BEFORE_CACHE[key] = _fit_and_score(raw, fold_data, tools)
            while len(_BEFORE_CACHE) > 16:
                _BEFORE_CACHE.pop(next(iter(_BEFORE_CACHE)))
        for cond in ("before", "after"):
            report(f"replay: {cond} the repair, {how} {fold} held out", step / steps)
            step += 1
            policy, ann = (
                _BEFORE_CACHE[key]
                if cond == "before" or same
                else _fit_and_score(fixed, fold_data, tools)
            )
            if policy is None:
                continue
            model, mapping = (raw, to_repaired) if cond == "before" else (fixed, None)
            _replay_clusters(policy, model, fixed, mapping, test_trials, embedder, tallies[cond])
            if ann is not None:
                ann_results[cond].append(ann)
    report("done", 1.0)

    def pooled(blocks: list[dict]) -> dict[str, Any] | None:
        if not blocks:
            return None
        out = {}
        for c in ("all", "certain", "uncertain"):
            n = sum(b[c]["n"] for b in blocks)
            right = sum((b[c]["accuracy"] or 0.0) * b[c]["n"] for b in blocks)
            out[c] = {"accuracy": round(right / n, 4) if n else None, "n": n}
        return out

    return {
        "model_id": model_id,
        "draft_id": draft_id,
        "revision": revision,
        "held_out": how,
        "changes": changes,
        "clusters": {c: _cells(tallies[c]) for c in ("before", "after")},
        "annotations": {c: pooled(ann_results[c]) for c in ("before", "after")}
        if annotated
        else None,
        "annotations_note": None
        if annotated
        else "the stored sessions have no annotations to score against",
        "seconds": round(time.perf_counter() - t_start, 2),
    }


def latest_impact(db: Session, draft: ModelDraft) -> dict[str, Any]:
    """The newest impact job of this draft's current revision: its status and result."""
    from backend.db.models import Job

    for job in db.scalars(
        select(Job).where(Job.kind == IMPACT_JOB).order_by(Job.id.desc()).limit(200)
    ):
        p = job.params or {}
        if p.get("draft_id") == draft.id and p.get("revision") == draft.revision:
            return {
                "status": job.status,
                "job_id": job.id,
                "stage": job.stage,
                "progress": job.progress,
                "result": job.result,
                "error": job.error,
            }
    return {"status": "not_measured", "job_id": None, "result": None, "error": None}
