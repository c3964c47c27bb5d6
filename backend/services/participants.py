"""Participants' data: list by pseudonymous code, export everything about one, delete one with
everything derived from them.

What "about a participant" means is read off the schema, so tables added later are covered
without changes here: every row that references the participant or one of their sessions by a
foreign key (and, recursively, rows owned by those rows), and every row whose ``session_key``
column names one of their sessions. Models learned from their sessions are not deleted but
withdrawn: their rows from those sessions are removed and what remains (the other sessions and
the learning parameters) is what relearning without them needs.
"""

from __future__ import annotations

import base64
from collections.abc import Iterable
from dataclasses import dataclass
from datetime import date, datetime
from typing import Any

from sqlalchemy import Table, delete, func, select, tuple_
from sqlalchemy.orm import Session

from backend.db.models import (
    AuditEntry,
    Base,
    Job,
    ModelAction,
    ModelVersion,
    OnlineEntry,
    Participant,
    SuggestionRecord,
    TherapySession,
    utcnow,
)
from backend.demonstrations import bundle_to_dict
from backend.services.audit import record_audit
from backend.services.sessions import load_demonstration

EXPORT_FORMAT = "tlfd.participant-export/1"
SCRUBBED = "[deleted]"
# Tables whose content the exported bundles already carry, and tables handled explicitly.
_BUNDLE_TABLES = {"sessions", "trials", "joint_streams", "phrases", "events", "annotations"}
# Model versions are withdrawn, not deleted; their actions from the sessions are (session_key).
_NOT_OWNED = {"audit_log", "model_versions", "participants", "wizards"}
# References by value rather than by foreign key: a column of this name holds that column's value.
SOFT_REFS: dict[str, tuple[str, str]] = {
    "participant": ("participants", "code"),
    "participant_code": ("participants", "code"),
    "session_key": ("sessions", "session_key"),
    "stored_session_key": ("sessions", "session_key"),
    "live_session_id": ("live_sessions", "id"),
}


class ParticipantNotFoundError(LookupError):
    def __init__(self, code: str) -> None:
        super().__init__(f"no participant {code!r} is stored")


@dataclass(frozen=True)
class ParticipantSummary:
    code: str
    n_sessions: int
    created_at: str


@dataclass(frozen=True)
class DeletionReport:
    n_sessions: int
    n_records: int
    n_models_withdrawn: int
    withdrawn_model_ids: list[int]


def list_participants(db: Session) -> list[ParticipantSummary]:
    n = func.count(TherapySession.id)
    rows = db.execute(
        select(Participant, n)
        .outerjoin(TherapySession, TherapySession.participant_id == Participant.id)
        .group_by(Participant.id)
        .order_by(Participant.code)
    )
    return [ParticipantSummary(p.code, count, p.created_at.isoformat()) for p, count in rows]


def _participant(db: Session, code: str) -> Participant:
    row = db.scalar(select(Participant).where(Participant.code == code))
    if row is None:
        raise ParticipantNotFoundError(code)
    return row


def _session_keys(db: Session, participant_id: int) -> list[str]:
    return list(
        db.scalars(
            select(TherapySession.session_key)
            .where(TherapySession.participant_id == participant_id)
            .order_by(TherapySession.session_key)
        )
    )


def _pk(table: Table) -> list[Any]:
    return list(table.primary_key.columns)


def owned_rows(db: Session, participant: Participant) -> dict[str, set[tuple]]:
    """Primary keys, per table, of every row that belongs to the participant (see module doc)."""
    tables = [t for t in Base.metadata.sorted_tables if t.name not in _NOT_OWNED]
    found: dict[str, set[tuple]] = {"participants": {(participant.id,)}}
    # Referenced values of the rows found so far, per (table, column): what rows point at.
    values: dict[tuple[str, str], set[Any]] = {
        ("participants", "id"): {participant.id},
        ("participants", "code"): {participant.code},
    }
    changed = True
    while changed:
        changed = False
        for table in tables:
            conds = []
            for fk in table.foreign_keys:
                if fk.ondelete and fk.ondelete.upper() == "SET NULL":
                    continue  # a reference that does not own the row (it survives as NULL)
                ref = values.get((fk.column.table.name, fk.column.name))
                if ref:
                    conds.append(fk.parent.in_(ref))
            for name, target in SOFT_REFS.items():
                if name in table.c and values.get(target):
                    conds.append(table.c[name].in_(values[target]))
            if not conds:
                continue
            wanted = {c.name for c in _pk(table)}
            wanted |= {
                fk.column.name
                for other in Base.metadata.sorted_tables
                for fk in other.foreign_keys
                if fk.column.table is table
            }
            wanted |= {col for t, col in SOFT_REFS.values() if t == table.name and col in table.c}
            cols = [table.c[name] for name in sorted(wanted)]
            pk_names = [c.name for c in _pk(table)]
            for cond in conds:
                for row in db.execute(select(*cols).where(cond)).mappings():
                    key = tuple(row[n] for n in pk_names)
                    if key in found.setdefault(table.name, set()):
                        continue
                    found[table.name].add(key)
                    changed = True
                    for name in wanted:
                        values.setdefault((table.name, name), set()).add(row[name])
    return found


def _where_pk(table: Table, keys: Iterable[tuple]) -> Any:
    cols = _pk(table)
    keys = list(keys)
    if len(cols) == 1:
        return cols[0].in_([k[0] for k in keys])
    return tuple_(*cols).in_(keys)


def _jsonable(value: Any) -> Any:
    if isinstance(value, bytes):
        return {"base64": base64.b64encode(value).decode()}
    if isinstance(value, datetime | date):
        return value.isoformat()
    return value


def _models_using(db: Session, session_keys: list[str]) -> list[ModelVersion]:
    theirs = set(session_keys)
    return [
        m
        for m in db.scalars(select(ModelVersion).order_by(ModelVersion.id))
        if theirs & set(m.session_keys or [])
    ]


def export_participant(db: Session, code: str, *, actor: str) -> dict[str, Any]:
    """Everything stored about one participant, as one JSON-ready document. Who exported it
    is audited (the entry names the participant until they are deleted)."""
    participant = _participant(db, code)
    keys = _session_keys(db, participant.id)
    found = owned_rows(db, participant)
    records: dict[str, list[dict[str, Any]]] = {}
    for table in Base.metadata.sorted_tables:
        if table.name in _BUNDLE_TABLES or table.name == "participants":
            continue
        pks = found.get(table.name)
        if pks:
            rows = db.execute(select(table).where(_where_pk(table, pks))).mappings()
            records[table.name] = [{k: _jsonable(v) for k, v in r.items()} for r in rows]
    named = {code, *keys}
    audit = [
        {
            "id": e.id,
            "at": e.at.isoformat(),
            "actor": e.actor,
            "action": e.action,
            "target_type": e.target_type,
            "target_id": e.target_id,
            "detail": e.detail,
        }
        for e in db.scalars(
            select(AuditEntry).where(AuditEntry.target_id.in_(named)).order_by(AuditEntry.id)
        )
    ]
    record_audit(
        db,
        actor=actor,
        action="participant.export",
        target_type="participant",
        target_id=code,
        detail={"n_sessions": len(keys)},
    )
    return {
        "format": EXPORT_FORMAT,
        "participant": code,
        "created_at": participant.created_at.isoformat(),
        "exported_at": utcnow().isoformat(),
        "sessions": [
            bundle_to_dict(load_demonstration(db, k, include_annotations=True)) for k in keys
        ],
        "records": records,
        "models": [
            {
                "id": m.id,
                "name": m.name,
                "status": m.status,
                "created_at": m.created_at.isoformat(),
                "sessions_used": sorted(set(keys) & set(m.session_keys or [])),
            }
            for m in _models_using(db, keys)
        ],
        "audit": audit,
    }


def scrub(value: Any, names: list[str]) -> Any:
    """``value`` with every occurrence of any of ``names`` (longest first) replaced."""
    if isinstance(value, str):
        for name in names:
            value = value.replace(name, SCRUBBED)
        return value
    if isinstance(value, list):
        return [scrub(v, names) for v in value]
    if isinstance(value, dict):
        return {scrub(k, names): scrub(v, names) for k, v in value.items()}
    return value


def _withdraw(db: Session, model: ModelVersion, session_keys: list[str]) -> None:
    theirs = set(session_keys)
    model.status = "withdrawn"
    model.active = False
    model.session_keys = [k for k in model.session_keys if k not in theirs]
    model.session_hashes = {k: v for k, v in model.session_hashes.items() if k not in theirs}
    model.trial_skills = [t for t in model.trial_skills if not (t and t[0] in theirs)]
    model.warnings = [
        *model.warnings,
        "withdrawn: learned in part from a deleted participant; relearn from session_keys",
    ]
    db.execute(
        delete(ModelAction).where(
            ModelAction.version_id == model.id, ModelAction.session_key.in_(session_keys)
        )
    )


def _scrub_rows(db: Session, names: list[str]) -> None:
    """Remove the participant's code and session ids from what stays: the audit trail, jobs'
    parameters and results, suggestions and online entries that cite their sessions."""
    fields: list[tuple[type[Base], tuple[str, ...]]] = [
        (AuditEntry, ("target_id", "detail")),
        (Job, ("params", "result", "error")),
        (SuggestionRecord, ("payload", "state")),
        (OnlineEntry, ("entry",)),
    ]
    for model, attrs in fields:
        for row in db.scalars(select(model)).yield_per(500):
            for attr in attrs:
                old = getattr(row, attr)
                new = scrub(old, names)
                if new != old:
                    setattr(row, attr, new)


def delete_participant(db: Session, code: str, *, actor: str) -> DeletionReport:
    """Delete a participant, their sessions and every record derived from them; withdraw the
    models learned from them. The audit trail records that a deletion happened, with counts."""
    participant = _participant(db, code)
    keys = _session_keys(db, participant.id)
    found = owned_rows(db, participant)
    models = _models_using(db, keys)
    for model in models:
        _withdraw(db, model, keys)
        record_audit(
            db,
            actor=actor,
            action="model.withdraw",
            target_type="model",
            target_id=str(model.id),
            detail={"reason": "learned in part from a deleted participant"},
        )
    db.flush()
    # Children before parents, so it does not matter which foreign keys cascade.
    for table in reversed(Base.metadata.sorted_tables):
        pks = found.get(table.name)
        if pks:
            db.execute(delete(table).where(_where_pk(table, pks)))
    db.expunge_all()  # rows deleted underneath the ORM must not be flushed back
    names = sorted({code, *keys}, key=len, reverse=True)
    _scrub_rows(db, names)
    n_records = sum(len(v) for t, v in found.items() if t not in _BUNDLE_TABLES | {"participants"})
    record_audit(
        db,
        actor=actor,
        action="participant.delete",
        target_type="participant",
        target_id=SCRUBBED,
        detail={
            "n_sessions": len(keys),
            "n_records": n_records,
            "n_models_withdrawn": len(models),
        },
    )
    return DeletionReport(len(keys), n_records, len(models), [m.id for m in models])
