"""Live suggestions (paper §IV-E, §V-A): fitted policies per model version, stored suggestions,
the wizard's decisions, and the online-learning layer.

A version's :class:`~backend.learning.policy.KNNPolicy` is fitted once per process (from the
version's actions and the stored recordings of its sessions) and kept in memory; the online
entries stored for that version are replayed into it. Every suggestion is stored with its
evidence; a decision cites a suggestion. An accepted suggestion made on a softened or
uncertain match becomes an online entry (append-only, with provenance, undoable), and
:func:`fold_online_entries` writes a new version whose tables include them.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from sqlalchemy import Table, bindparam, insert, select
from sqlalchemy.orm import Session

from backend.config import Settings
from backend.db.models import Decision, ModelVersion, OnlineEntry, SuggestionRecord, utcnow
from backend.db.session import JSONText, encode_json
from backend.learning.embedding import PhraseEmbedder
from backend.learning.executed import ActionRotation
from backend.learning.policy import KNNPolicy, PolicyParams
from backend.learning.recordings import trial_recordings
from backend.learning.states import (
    END,
    ChildState,
    PolicyInputError,
    PolicyState,
    TableEntry,
    behavior_name,
)
from backend.services.audit import record_audit
from backend.services.embedding import shared_embedder
from backend.services.models import (
    ModelNotFoundError,
    behavior_model_of,
    get_version,
    version_distance,
)
from backend.services.sessions import load_demonstrations

log = logging.getLogger(__name__)


class SuggestionNotFoundError(LookupError):
    def __init__(self, suggestion_id: str) -> None:
        super().__init__(f"no suggestion {suggestion_id!r}")


class DecisionNotFoundError(LookupError):
    def __init__(self, decision_id: int) -> None:
        super().__init__(f"no decision {decision_id}")


class OnlineEntryNotFoundError(LookupError):
    def __init__(self, entry_id: str) -> None:
        super().__init__(f"no online entry {entry_id!r}")


class ModelWithdrawnError(ValueError):
    def __init__(self, model_id: int) -> None:
        super().__init__(
            f"model {model_id} was withdrawn and serves no suggestions; relearn or pick another"
        )


class DecisionConflictError(ValueError):
    """A second decision on a suggestion that is not a correction of the first."""


@dataclass
class FittedPolicy:
    version_id: int
    policy: KNNPolicy
    behaviors_of_skill: dict[int, list[int]]
    rotation: ActionRotation
    lock: threading.Lock
    # A version's names never change (a repair saves a new version), so a suggestion names its
    # behaviors from here instead of loading the whole version row every time.
    skill_names: dict[str, str]
    behavior_names: dict[str, str]


class PolicyRegistry:
    """Fitted policies by model version, fitted on first use (a few seconds) and then cached.

    A version is fitted once even when many requests ask for it at the same moment: the first
    fits, the others wait for it (a fit is seconds of CPU; two at once would only halve each).
    """

    def __init__(self, settings: Settings) -> None:
        self._settings = settings
        self._fitted: dict[int, FittedPolicy] = {}
        self._lock = threading.Lock()
        self._fitting: dict[int, threading.Lock] = {}
        self._warming: threading.Thread | None = None

    @property
    def embedder(self) -> PhraseEmbedder:
        return shared_embedder(self._settings.embedding_model)

    @property
    def warming(self) -> bool:
        """True while the start-up warm-up (:meth:`warm_active`) is still running."""
        return self._warming is not None and self._warming.is_alive()

    def get(self, db: Session, version_id: int) -> FittedPolicy:
        with self._lock:
            hit = self._fitted.get(version_id)
            if hit is not None:
                return hit
            fitting = self._fitting.setdefault(version_id, threading.Lock())
        with fitting:
            with self._lock:
                hit = self._fitted.get(version_id)
            if hit is not None:  # fitted by the request we waited for
                return hit
            row = get_version(db, version_id, with_actions=True)
            if row.status != "ready":
                raise ModelWithdrawnError(version_id)
            fitted = self._fit(db, row)
            with self._lock:
                self._fitting.pop(version_id, None)
                return self._fitted.setdefault(version_id, fitted)

    def _fit(self, db: Session, row: ModelVersion) -> FittedPolicy:
        model, _deleted = behavior_model_of(row)
        demos = load_demonstrations(db, row.session_keys, include_annotations=False)
        trials = [t for d in demos for t in trial_recordings(d)]
        distance = version_distance(row.distance_state, model, embedder=self.embedder)
        params = PolicyParams.from_dict(
            row.policy_params.get("params") if row.policy_params else None
        )
        folded = [
            TableEntry.from_dict(e) for e in (row.policy_params or {}).get("table_entries", [])
        ]
        policy = KNNPolicy().fit(
            model,
            trials,
            distance=distance,
            embedder=self.embedder,
            params=params,
            extra_entries=folded,
        )
        for entry in db.scalars(
            select(OnlineEntry).where(
                OnlineEntry.version_id == row.id, OnlineEntry.undone_at.is_(None)
            )
        ):
            policy._insert(TableEntry.from_dict(entry.entry))  # replay the stored online layer
        rotation = ActionRotation(model, distance=distance, embedder=self.embedder, n=3)
        return FittedPolicy(
            row.id,
            policy,
            dict(policy.behaviors_of_skill_),
            rotation,
            threading.Lock(),
            skill_names=dict(row.skill_names),
            behavior_names=dict(row.behavior_names),
        )

    def warm_active(self) -> threading.Thread:
        """In the background: load the phrase embedder and fit the active model's policy, so
        the first suggestion is as fast as the others (``/api/v1/health`` says ``ready``
        when this is done)."""
        from backend.db.session import session_scope
        from backend.services.models import active_version_id

        def run() -> None:
            try:
                self.embedder.embed(["warm-up"])  # loads the sentence model (torch) once
                with session_scope(self._settings) as db:
                    version = active_version_id(db)
                    if version is not None:
                        self.get(db, version)
            except (
                Exception
            ) as exc:  # a broken model must not stop the service; its requests say why
                log.warning("could not prepare the active model's policy: %s", exc)

        thread = threading.Thread(target=run, name="tlfd-policy-warmup", daemon=True)
        self._warming = thread
        thread.start()
        return thread

    def forget(self, version_id: int) -> None:
        with self._lock:
            self._fitted.pop(version_id, None)


# --------------------------------------------------------------------------- state


def child_state_from_payload(payload: dict[str, Any], *, embedder: Any) -> ChildState:
    """Build the child's state from its wire form; phrases already embedded are cache hits."""
    phrases = payload.get("phrases") or []
    texts = [p["text"] for p in phrases]
    given = [p.get("embedding") for p in phrases]
    missing = [t for t, e in zip(texts, given, strict=True) if e is None]
    computed = dict(zip(missing, embedder.embed(missing), strict=True)) if missing else {}
    pairs = tuple(
        (t, np.asarray(e if e is not None else computed[t], dtype=np.float64))
        for t, e in zip(texts, given, strict=True)
    )
    frames = payload.get("frames") or []
    joints = np.array(
        [[np.nan if v is None else v for v in row] for row in frames], dtype=np.float64
    )
    return ChildState(
        joints=joints.reshape(-1, 12) if joints.size else np.zeros((0, 12)),
        rate_hz=float(payload.get("rate_hz", 20.0)),
        phrases=pairs,
        start_s=payload.get("start_s"),
        end_s=payload.get("end_s"),
    )


def _behavior_label(behavior_names: dict[str, str], behavior: int) -> str:
    if behavior == END:
        return "End"
    return behavior_names.get(str(behavior), f"behavior {behavior}")


def _named(fitted: FittedPolicy, suggestion: dict[str, Any]) -> dict[str, Any]:
    """Add readable names beside behavior ids, as a wizard reads them."""

    def name(b: Any) -> str:
        return "End" if b == "End" else _behavior_label(fitted.behavior_names, int(b))

    out = dict(suggestion)
    out["behavior_name"] = name(out["behavior"])
    out["history_names"] = [name(b) for b in out["history"]]
    out["neighbors"] = [{**n, "behavior_name": name(n["behavior"])} for n in out["neighbors"]]
    out["alternatives"] = [
        {
            **a,
            "behavior_name": name(a["behavior"]),
            "neighbor": None
            if a["neighbor"] is None
            else {**a["neighbor"], "behavior_name": name(a["neighbor"]["behavior"])},
        }
        for a in out["alternatives"]
    ]
    out["skill_name"] = fitted.skill_names.get(str(out["skill"]), f"skill {out['skill']}")
    return out


def suggest(
    db: Session,
    registry: PolicyRegistry,
    version_id: int,
    *,
    skill: int,
    history: list[int],
    child: dict[str, Any],
    actor: str,
    live_session_id: int | None = None,
) -> tuple[dict[str, Any], bytes]:
    """Ask the policy for the next behavior and store the suggestion with its evidence.

    Returns the suggestion and its JSON: the stored payload's exact text, which the HTTP route
    sends as its body (encoded once, not again by the web framework)."""
    status = version_status(db, version_id)
    if status is None:
        raise ModelNotFoundError(version_id)
    if status != "ready":  # withdrawn while its policy sat in the cache
        registry.forget(version_id)
        raise ModelWithdrawnError(version_id)
    fitted = registry.get(db, version_id)
    state = PolicyState(
        skill=skill,
        history=tuple(history),
        child=child_state_from_payload(child, embedder=registry.embedder),
    )
    with fitted.lock:
        s = fitted.policy.suggest(state)
    out = _named(fitted, s.to_dict())
    payload = encode_json(out)
    # A Core INSERT with the JSON already encoded by orjson: the ORM's unit of work and
    # json.dumps of ~15 kB of numbers (the state) were most of a suggestion's database time.
    db.execute(
        _INSERT_SUGGESTION,
        {
            "id": s.suggestion_id,
            "version_id": version_id,
            "live_session_id": live_session_id,
            "skill": s.skill,
            "history": list(s.history),
            "behavior": s.behavior,
            "certain": s.certain,
            "distance": float(s.distance),
            "threshold": float(s.threshold),
            "history_match": s.history_match,
            "payload": payload,
            "state": _encoded_state(state.child),
            "created_by": actor,
            "created_at": utcnow(),
        },
    )
    return out, payload.encode()


def version_status(db: Session, version_id: int) -> str | None:
    """A model version's status, or None if there is none: only the status column, since the
    whole row (tens of kB of JSON) is read once, at fit time, not per suggestion."""
    status = db.execute(_VERSION_STATUS, {"version_id": version_id}).scalar()
    return None if status is None else str(status)


# Built once: building and hashing these statements per request cost more than running them.
_VERSION_STATUS = select(ModelVersion.__table__.c.status).where(
    ModelVersion.__table__.c.id == bindparam("version_id")
)
# A declarative class's __table__ is a Table; SQLAlchemy types it as any FromClause.
_INSERT_SUGGESTION = insert(cast(Table, SuggestionRecord.__table__))


def _encoded_state(child: ChildState) -> JSONText:
    """``child.to_dict(include_data=True)`` as JSON, its arrays written by orjson straight from
    numpy (NaN as null, as ``to_dict`` writes lost tracking) instead of as Python lists first."""
    data = child.to_dict()
    data["frames"] = np.ascontiguousarray(child.joints, dtype=np.float64)
    data["embeddings"] = [np.ascontiguousarray(e, dtype=np.float64) for _, e in child.phrases]
    return encode_json(data, numpy=True)


def get_suggestion(db: Session, suggestion_id: str) -> SuggestionRecord:
    rec = db.get(SuggestionRecord, suggestion_id)
    if rec is None:
        raise SuggestionNotFoundError(suggestion_id)
    return rec


def decide(
    db: Session,
    registry: PolicyRegistry,
    version_id: int,
    *,
    suggestion_id: str,
    behavior: int | None,
    how: str,
    actor: str,
    supersedes: int | None = None,
) -> dict[str, Any]:
    """Record the wizard's decision on a suggestion; teach the policy when the paper says so.

    ``behavior`` None means "accept the suggestion". A second decision on the same suggestion
    must name the decision it corrects (``supersedes``).
    """
    rec = get_suggestion(db, suggestion_id)
    if rec.version_id != version_id:
        raise PolicyInputError(
            f"suggestion {suggestion_id!r} was made by model {rec.version_id}, not {version_id}"
        )
    fitted = registry.get(db, version_id)
    chosen = rec.behavior if behavior is None else int(behavior)
    allowed = fitted.behaviors_of_skill.get(rec.skill, [])
    if chosen not in allowed:
        raise PolicyInputError(
            f"behavior {chosen} is not a behavior of skill {rec.skill} (choose one of {[behavior_name(b) for b in allowed]})"
        )
    earlier = list(
        db.scalars(
            select(Decision).where(Decision.suggestion_id == suggestion_id).order_by(Decision.id)
        )
    )
    if earlier and supersedes is None:
        raise DecisionConflictError(
            f"suggestion {suggestion_id!r} already has decision {earlier[-1].id}; "
            "to correct it, send supersedes with that decision's id"
        )
    if supersedes is not None and supersedes not in {d.id for d in earlier}:
        raise DecisionNotFoundError(supersedes)
    accepted = chosen == rec.behavior
    decision = Decision(
        suggestion_id=suggestion_id,
        behavior=chosen,
        accepted=accepted,
        how=how,
        supersedes_id=supersedes,
        created_by=actor,
    )
    db.add(decision)
    db.flush()
    if supersedes is not None:
        _undo_entry_of_decision(db, registry, version_id, supersedes, actor=actor)
    entry_out = None
    # Online learning as in the paper: an accepted suggestion the table did not already hold
    # with confidence (a softened history or an uncertain match) becomes a new table entry.
    if accepted and (rec.history_match != "full" or not rec.certain):
        state = PolicyState(
            skill=rec.skill, history=tuple(rec.history), child=ChildState.from_dict(rec.state)
        )
        with fitted.lock:
            entry = fitted.policy.add_online_entry(
                state, chosen, suggestion_id=suggestion_id, created_at=utcnow().isoformat()
            )
        db.add(
            OnlineEntry(
                id=entry.entry_id,
                version_id=version_id,
                suggestion_id=suggestion_id,
                decision_id=decision.id,
                skill=rec.skill,
                behavior=chosen,
                entry=entry.to_dict(include_state=True),
                created_by=actor,
            )
        )
        decision.online_entry_id = entry.entry_id
        entry_out = entry.entry_id
    record_audit(
        db,
        actor=actor,
        action="decision.accept" if accepted else "decision.override",
        target_type="model",
        target_id=str(version_id),
        detail={
            "suggestion": suggestion_id,
            "decision": decision.id,
            "behavior": chosen,
            "supersedes": supersedes,
        },
    )
    return decision_out(decision, rec, entry_out)


def decision_out(
    d: Decision, rec: SuggestionRecord, online_entry: str | None = None
) -> dict[str, Any]:
    return {
        "id": d.id,
        "suggestion_id": d.suggestion_id,
        "suggested": behavior_name(rec.behavior),
        "behavior": behavior_name(d.behavior),
        "accepted": d.accepted,
        "certain": rec.certain,
        "how": d.how,
        "supersedes": d.supersedes_id,
        "online_entry": online_entry or d.online_entry_id,
        "created_by": d.created_by,
        "created_at": d.created_at.isoformat(),
    }


def list_decisions(
    db: Session, version_id: int, *, live_session_id: int | None = None
) -> list[dict[str, Any]]:
    get_version(db, version_id)
    stmt = (
        select(Decision, SuggestionRecord)
        .join(SuggestionRecord, Decision.suggestion_id == SuggestionRecord.id)
        .where(SuggestionRecord.version_id == version_id)
        .order_by(Decision.id)
    )
    if live_session_id is not None:
        stmt = stmt.where(SuggestionRecord.live_session_id == live_session_id)
    return [decision_out(d, s) for d, s in db.execute(stmt).all()]


def _undo_entry_of_decision(
    db: Session, registry: PolicyRegistry, version_id: int, decision_id: int, *, actor: str
) -> None:
    d = db.get(Decision, decision_id)
    if d is not None and d.online_entry_id:
        entry = db.get(OnlineEntry, d.online_entry_id)
        if entry is not None and entry.undone_at is None:
            undo_online_entry(db, registry, version_id, entry.id, actor=actor)


def list_online_entries(db: Session, version_id: int) -> list[dict[str, Any]]:
    get_version(db, version_id)
    rows = db.scalars(
        select(OnlineEntry)
        .where(OnlineEntry.version_id == version_id)
        .order_by(OnlineEntry.created_at)
    )
    return [
        {
            "id": e.id,
            "skill": e.skill,
            "behavior": behavior_name(e.behavior),
            "history": e.entry.get("history", []),
            "suggestion_id": e.suggestion_id,
            "decision_id": e.decision_id,
            "created_by": e.created_by,
            "created_at": e.created_at.isoformat(),
            "undone_at": e.undone_at.isoformat() if e.undone_at else None,
            "undone_by": e.undone_by,
            "folded_into": e.folded_into_version_id,
            "child": {
                k: v
                for k, v in e.entry.get("child", {}).items()
                if k not in ("frames", "embeddings")
            },
        }
        for e in rows
    ]


def undo_online_entry(
    db: Session, registry: PolicyRegistry, version_id: int, entry_id: str, *, actor: str
) -> None:
    entry = db.get(OnlineEntry, entry_id)
    if entry is None or entry.version_id != version_id:
        raise OnlineEntryNotFoundError(entry_id)
    if entry.undone_at is not None:
        raise PolicyInputError(f"online entry {entry_id!r} was already undone")
    entry.undone_at = utcnow()
    entry.undone_by = actor
    fitted = registry.get(db, version_id)
    with fitted.lock:
        fitted.policy.remove_online_entry(entry_id)
    record_audit(
        db,
        actor=actor,
        action="online_entry.undo",
        target_type="model",
        target_id=str(version_id),
        detail={"entry": entry_id},
    )


def fold_online_entries(
    db: Session, registry: PolicyRegistry, version_id: int, *, actor: str
) -> int:
    """Write a new version whose policy tables include this version's live online entries."""
    from backend.services.models import store_model

    row = get_version(db, version_id, with_actions=True)
    live = list(
        db.scalars(
            select(OnlineEntry).where(
                OnlineEntry.version_id == version_id, OnlineEntry.undone_at.is_(None)
            )
        )
    )
    if not live:
        raise PolicyInputError(f"model {version_id} has no online entries to fold in")
    model, deleted = behavior_model_of(row)
    # Keep the stored assignments of deleted actions (they stay deleted in the new version).
    model.skill_of_action = np.array([a.skill for a in row.actions], dtype=np.int64)
    model.behavior_of_action = np.array([a.behavior for a in row.actions], dtype=np.int64)
    carried = list((row.policy_params or {}).get("table_entries", []))
    new = store_model(
        db,
        model,
        name=row.name,
        preset=row.preset,
        learning_params=row.learning_params,
        session_hashes=row.session_hashes,
        distance_state=row.distance_state,
        warnings=row.warnings,
        timing_s=row.timing_s,
        actor=actor,
        parent=row,
        kind="folded",
        deleted=deleted,
        skill_names=row.skill_names,
        behavior_names=row.behavior_names,
        policy_params={
            **(row.policy_params or {}),
            "table_entries": carried + [e.entry for e in live],
        },
    )
    for e in live:
        e.folded_into_version_id = new.id
    record_audit(
        db,
        actor=actor,
        action="model.fold",
        target_type="model",
        target_id=str(new.id),
        detail={"from": version_id, "entries": len(live)},
    )
    return new.id


def action_to_perform(
    db: Session, registry: PolicyRegistry, version_id: int, behavior: int
) -> dict[str, Any]:
    """The action the robot performs for a behavior: the typical ones in rotation, never a hidden one."""
    from backend.services.models import model_action

    fitted = registry.get(db, version_id)
    if not any(behavior in bs for bs in fitted.behaviors_of_skill.values()) or behavior == END:
        raise PolicyInputError(f"model {version_id} has no behavior {behavior}")
    with fitted.lock:
        index = fitted.rotation.next(behavior)
    if index is None:
        raise PolicyInputError(
            f"behavior {behavior} has no performable action (all hidden or deleted)"
        )
    return model_action(db, version_id, index)
