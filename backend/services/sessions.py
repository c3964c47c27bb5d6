"""Storing demonstrations: import, export, list, delete. The CLI and the REST API call these.

Each import is one transaction: a bundle is validated whole before anything is written, and a
failure at any point rolls back, so the store never holds part of a bundle.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from sqlalchemy import Select, func, select
from sqlalchemy.orm import Session, selectinload

from backend.db.models import (
    Annotation,
    EventRow,
    JointStreamBlob,
    Participant,
    PhraseRow,
    TherapySession,
    Trial,
    Wizard,
)
from backend.demonstrations import (
    Demonstration,
    Event,
    JointStream,
    Phrase,
    SessionInfo,
    bundle_to_dict,
)
from backend.demonstrations.bundle import N_CHANNELS
from backend.services.audit import record_audit


class SessionExistsError(ValueError):
    """A session with this id is already stored (re-import needs ``replace=True``)."""

    def __init__(self, session_key: str) -> None:
        self.session_key = session_key
        super().__init__(
            f"session {session_key!r} is already stored; re-import with --replace (REST: ?replace=true) to overwrite it"
        )


class SessionNotFoundError(LookupError):
    def __init__(self, session_key: str) -> None:
        self.session_key = session_key
        super().__init__(f"no session {session_key!r} is stored")


@dataclass(frozen=True)
class SessionSummary:
    id: str
    participant: str
    wizard: str
    recorded_at: str | None
    duration_s: float
    n_trials: int
    n_robot_phrases: int
    n_child_phrases: int
    n_events: int
    has_annotations: bool
    imported_at: str


def content_sha256(demo: Demonstration) -> str:
    """Hash of the bundle's canonical JSON (sorted keys): equal content, equal hash."""
    doc = bundle_to_dict(demo)
    return hashlib.sha256(
        json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()
    ).hexdigest()


_Person = TypeVar("_Person", Participant, Wizard)


def _get_or_create(db: Session, model: type[_Person], code: str) -> _Person:
    row = db.scalar(select(model).where(model.code == code))
    if row is None:
        row = model(code=code)
        db.add(row)
        db.flush()
    return row


def _stream_blob(source: str, stream: JointStream) -> JointStreamBlob:
    return JointStreamBlob(
        source=source,
        t0_s=stream.t0,
        rate_hz=stream.rate_hz,
        n_frames=stream.n_frames,
        frames=np.ascontiguousarray(stream.frames, dtype="<f8").tobytes(),
        lost=np.packbits(stream.lost).tobytes(),
    )


def _stream_from_blob(blob: JointStreamBlob) -> JointStream:
    frames = (
        np.frombuffer(blob.frames, dtype="<f8")
        .reshape(blob.n_frames, N_CHANNELS)
        .astype(np.float64)
    )
    lost = np.unpackbits(np.frombuffer(blob.lost, dtype=np.uint8), count=blob.n_frames).astype(bool)
    return JointStream(blob.t0_s, blob.rate_hz, frames, lost)


@dataclass(frozen=True)
class StoredSession:
    id: str
    n_trials: int
    sha256: str
    replaced: bool


def import_demonstration(
    db: Session, demo: Demonstration, *, replace: bool = False, actor: str
) -> StoredSession:
    """Store a validated demonstration. The caller's transaction decides commit or rollback."""
    key = demo.session.id
    existing = db.scalar(select(TherapySession).where(TherapySession.session_key == key))
    if existing is not None:
        if not replace:
            raise SessionExistsError(key)
        db.delete(existing)
        db.flush()
    participant = _get_or_create(db, Participant, demo.session.participant)
    wizard = _get_or_create(db, Wizard, demo.session.wizard)
    row = TherapySession(
        session_key=key,
        participant_id=participant.id,
        wizard_id=wizard.id,
        recorded_at=demo.session.recorded_at,
        notes=demo.session.notes,
        extra=demo.session.extra,
        duration_s=demo.end_s,
        source_sha256=content_sha256(demo),
    )
    row.trials = [Trial(index=t.index, start_s=t.start_s, end_s=t.end_s) for t in demo.trials()]
    row.joint_streams = [
        _stream_blob("robot", demo.robot_joints),
        _stream_blob("child", demo.child_joints),
    ]
    row.phrases = [
        PhraseRow(
            speaker=speaker,
            ordinal=i,
            start_s=p.start,
            end_s=p.end,
            text=p.text,
            confidence=p.confidence,
        )
        for speaker, phrases in (("robot", demo.robot_phrases), ("child", demo.child_phrases))
        for i, p in enumerate(phrases)
    ]
    row.events = [
        EventRow(
            ordinal=i,
            t_s=e.t,
            type=e.type,
            value={"v": e.value} if e.has_value else None,
            extra=e.extra,
        )
        for i, e in enumerate(demo.events)
    ]
    if demo.annotations is not None:
        row.annotation = Annotation(content=demo.annotations)
    db.add(row)
    db.flush()
    record_audit(
        db,
        actor=actor,
        action="session.replace" if existing is not None else "session.import",
        target_type="session",
        target_id=key,
        detail={"trials": len(row.trials), "sha256": row.source_sha256},
    )
    return StoredSession(key, len(row.trials), row.source_sha256, existing is not None)


def import_demonstrations(
    db: Session, demos: Sequence[Demonstration], *, replace: bool = False, actor: str
) -> list[StoredSession]:
    return [import_demonstration(db, d, replace=replace, actor=actor) for d in demos]


def _session_query(key: str) -> Select[TherapySession]:
    return (
        select(TherapySession)
        .where(TherapySession.session_key == key)
        .options(
            selectinload(TherapySession.joint_streams),
            selectinload(TherapySession.phrases),
            selectinload(TherapySession.events),
            selectinload(TherapySession.annotation),
            selectinload(TherapySession.participant),
            selectinload(TherapySession.wizard),
        )
    )


def demonstration_from_row(row: TherapySession, *, include_annotations: bool) -> Demonstration:
    streams = {b.source: _stream_from_blob(b) for b in row.joint_streams}
    phrases: dict[str, list[Phrase]] = {"robot": [], "child": []}
    for p in row.phrases:
        phrases[p.speaker].append(Phrase(p.start_s, p.end_s, p.text, p.confidence))
    events = [
        Event(
            e.t_s,
            e.type,
            e.value["v"] if e.value is not None else None,
            e.value is not None,
            dict(e.extra or {}),
        )
        for e in row.events
    ]
    return Demonstration(
        session=SessionInfo(
            id=row.session_key,
            participant=row.participant.code,
            wizard=row.wizard.code,
            recorded_at=row.recorded_at,
            notes=row.notes,
            extra=dict(row.extra or {}),
        ),
        robot_joints=streams["robot"],
        child_joints=streams["child"],
        robot_phrases=phrases["robot"],
        child_phrases=phrases["child"],
        events=events,
        annotations=(row.annotation.content if include_annotations and row.annotation else None),
    )


def load_demonstration(
    db: Session, session_key: str, *, include_annotations: bool = True
) -> Demonstration:
    row = db.scalar(_session_query(session_key))
    if row is None:
        raise SessionNotFoundError(session_key)
    return demonstration_from_row(row, include_annotations=include_annotations)


def load_demonstrations(
    db: Session, session_keys: Sequence[str] | None = None, *, include_annotations: bool = False
) -> list[Demonstration]:
    """Load many sessions (all when ``session_keys`` is None), in session-id order."""
    keys = list(session_keys) if session_keys is not None else session_ids(db)
    return [load_demonstration(db, k, include_annotations=include_annotations) for k in keys]


def session_ids(db: Session) -> list[str]:
    return list(db.scalars(select(TherapySession.session_key).order_by(TherapySession.session_key)))


def _summary(row: TherapySession, counts: dict[str, int]) -> SessionSummary:
    return SessionSummary(
        id=row.session_key,
        participant=row.participant.code,
        wizard=row.wizard.code,
        recorded_at=row.recorded_at,
        duration_s=row.duration_s,
        n_trials=len(row.trials),
        n_robot_phrases=counts.get("robot", 0),
        n_child_phrases=counts.get("child", 0),
        n_events=counts.get("events", 0),
        has_annotations=row.annotation is not None,
        imported_at=row.imported_at.isoformat(),
    )


def list_sessions(
    db: Session, *, participant: str | None = None, session_key: str | None = None
) -> list[SessionSummary]:
    stmt = (
        select(TherapySession)
        .options(
            selectinload(TherapySession.trials),
            selectinload(TherapySession.participant),
            selectinload(TherapySession.wizard),
            selectinload(TherapySession.annotation),
        )
        .order_by(TherapySession.session_key)
    )
    if participant is not None:
        stmt = stmt.join(Participant).where(Participant.code == participant)
    if session_key is not None:
        stmt = stmt.where(TherapySession.session_key == session_key)
    rows = list(db.scalars(stmt))
    phrase_counts = db.execute(
        select(PhraseRow.session_id, PhraseRow.speaker, func.count()).group_by(
            PhraseRow.session_id, PhraseRow.speaker
        )
    ).all()
    event_counts = db.execute(
        select(EventRow.session_id, func.count()).group_by(EventRow.session_id)
    ).all()
    counts: dict[int, dict[str, int]] = {}
    for sid, speaker, n in phrase_counts:
        counts.setdefault(sid, {})[speaker] = n
    for sid, n in event_counts:
        counts.setdefault(sid, {})["events"] = n
    return [_summary(r, counts.get(r.id, {})) for r in rows]


def get_session_summary(db: Session, session_key: str) -> SessionSummary:
    found = list_sessions(db, session_key=session_key)
    if not found:
        raise SessionNotFoundError(session_key)
    return found[0]


def delete_session(db: Session, session_key: str, *, actor: str) -> None:
    row = db.scalar(select(TherapySession).where(TherapySession.session_key == session_key))
    if row is None:
        raise SessionNotFoundError(session_key)
    db.delete(row)
    db.flush()
    record_audit(
        db, actor=actor, action="session.delete", target_type="session", target_id=session_key
    )


def trials_of(db: Session, session_key: str) -> list[Trial]:
    row = db.scalar(
        select(TherapySession)
        .where(TherapySession.session_key == session_key)
        .options(selectinload(TherapySession.trials))
    )
    if row is None:
        raise SessionNotFoundError(session_key)
    return list(row.trials)
