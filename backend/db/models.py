"""SQL tables of the store. Alembic owns the schema (``migrations/``); the app never calls
``create_all``.

Joint streams are stored as one compact blob per stream (little-endian float64, NaN where a
number was lost, plus a bit mask of frames that were ``null`` whole), not a row per frame.
Annotations live in their own table so that learning, which reads sessions through
``backend.services.sessions.load_demonstration(..., include_annotations=False)``, never sees them.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship


def utcnow() -> datetime:
    return datetime.now(UTC)


class Base(DeclarativeBase):
    pass


class Participant(Base):
    """A child (or an adult standing in for one), known only by a pseudonymous code."""

    __tablename__ = "participants"
    id: Mapped[int] = mapped_column(primary_key=True)
    code: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    sessions: Mapped[list[TherapySession]] = relationship(back_populates="participant")


class Wizard(Base):
    """The operator who teleoperated the robot."""

    __tablename__ = "wizards"
    id: Mapped[int] = mapped_column(primary_key=True)
    code: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class TherapySession(Base):
    """One recorded Wizard-of-Oz session (one bundle)."""

    __tablename__ = "sessions"
    id: Mapped[int] = mapped_column(primary_key=True)
    session_key: Mapped[str] = mapped_column(
        String(200), unique=True, doc="The bundle's session.id"
    )
    participant_id: Mapped[int] = mapped_column(
        ForeignKey("participants.id", ondelete="RESTRICT"), index=True
    )
    wizard_id: Mapped[int] = mapped_column(
        ForeignKey("wizards.id", ondelete="RESTRICT"), index=True
    )
    recorded_at: Mapped[str | None] = mapped_column(String(64), nullable=True)
    notes: Mapped[str] = mapped_column(Text, default="")
    extra: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    duration_s: Mapped[float] = mapped_column(Float)
    source_sha256: Mapped[str] = mapped_column(String(64))
    imported_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    participant: Mapped[Participant] = relationship(back_populates="sessions")
    wizard: Mapped[Wizard] = relationship()
    trials: Mapped[list[Trial]] = relationship(
        back_populates="session",
        cascade="all, delete-orphan",
        order_by="Trial.index",
        passive_deletes=True,
    )
    joint_streams: Mapped[list[JointStreamBlob]] = relationship(
        cascade="all, delete-orphan", passive_deletes=True
    )
    phrases: Mapped[list[PhraseRow]] = relationship(
        cascade="all, delete-orphan", order_by="PhraseRow.ordinal", passive_deletes=True
    )
    events: Mapped[list[EventRow]] = relationship(
        cascade="all, delete-orphan", order_by="EventRow.ordinal", passive_deletes=True
    )
    annotation: Mapped[Annotation | None] = relationship(
        cascade="all, delete-orphan", passive_deletes=True
    )


class Trial(Base):
    """The span between consecutive ``trial_start`` events (the last ends with the session)."""

    __tablename__ = "trials"
    __table_args__ = (UniqueConstraint("session_id", "index"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(
        ForeignKey("sessions.id", ondelete="CASCADE"), index=True
    )
    index: Mapped[int] = mapped_column(Integer)
    start_s: Mapped[float] = mapped_column(Float)
    end_s: Mapped[float] = mapped_column(Float)
    session: Mapped[TherapySession] = relationship(back_populates="trials")


class JointStreamBlob(Base):
    """A whole 12-channel joint stream as one blob: ``frames`` float64 LE (n*12), ``lost`` packed bits."""

    __tablename__ = "joint_streams"
    __table_args__ = (UniqueConstraint("session_id", "source"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(
        ForeignKey("sessions.id", ondelete="CASCADE"), index=True
    )
    source: Mapped[str] = mapped_column(String(16), doc="'robot' or 'child'")
    t0_s: Mapped[float] = mapped_column(Float)
    rate_hz: Mapped[float] = mapped_column(Float)
    n_frames: Mapped[int] = mapped_column(Integer)
    frames: Mapped[bytes] = mapped_column(LargeBinary)
    lost: Mapped[bytes] = mapped_column(LargeBinary)


class PhraseRow(Base):
    __tablename__ = "phrases"
    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(
        ForeignKey("sessions.id", ondelete="CASCADE"), index=True
    )
    speaker: Mapped[str] = mapped_column(String(16), doc="'robot' or 'child'")
    ordinal: Mapped[int] = mapped_column(Integer)
    start_s: Mapped[float] = mapped_column(Float)
    end_s: Mapped[float] = mapped_column(Float)
    text: Mapped[str] = mapped_column(Text)
    confidence: Mapped[float | None] = mapped_column(Float, nullable=True)


class EventRow(Base):
    __tablename__ = "events"
    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(
        ForeignKey("sessions.id", ondelete="CASCADE"), index=True
    )
    ordinal: Mapped[int] = mapped_column(Integer)
    t_s: Mapped[float] = mapped_column(Float)
    type: Mapped[str] = mapped_column(String(64))
    # The event's value wrapped as {"v": value} so a JSON null value and a missing value differ.
    value: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    extra: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)


class Annotation(Base):
    """Ground truth of a session, kept apart from what learning reads."""

    __tablename__ = "annotations"
    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(
        ForeignKey("sessions.id", ondelete="CASCADE"), unique=True
    )
    content: Mapped[dict[str, Any]] = mapped_column(JSON)


class Job(Base):
    """A long-running piece of work (learning, evaluation, import) with pollable progress."""

    __tablename__ = "jobs"
    id: Mapped[int] = mapped_column(primary_key=True)
    kind: Mapped[str] = mapped_column(String(32))
    status: Mapped[str] = mapped_column(
        String(16), default="queued", doc="queued|running|succeeded|failed"
    )
    stage: Mapped[str] = mapped_column(String(64), default="")
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_by: Mapped[str] = mapped_column(String(64), default="")
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(
        DateTime(timezone=True), default=utcnow, onupdate=utcnow
    )


class AuditEntry(Base):
    """Append-only: who did what to which session or model, and when."""

    __tablename__ = "audit_log"
    id: Mapped[int] = mapped_column(primary_key=True)
    at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    actor: Mapped[str] = mapped_column(String(64))
    action: Mapped[str] = mapped_column(String(64))
    target_type: Mapped[str] = mapped_column(String(32))
    target_id: Mapped[str] = mapped_column(String(200))
    detail: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)


class ModelVersion(Base):
    """An immutable learned model: skills -> behaviors -> actions, with what it was learned from.

    A repair never edits a stored version: it saves a new one whose ``parent_id`` is the
    version it started from. ``lineage_id`` is the id of the first version of the line.
    """

    __tablename__ = "model_versions"
    id: Mapped[int] = mapped_column(primary_key=True)
    lineage_id: Mapped[int | None] = mapped_column(Integer, nullable=True, index=True)
    version: Mapped[int] = mapped_column(Integer, default=1)
    parent_id: Mapped[int | None] = mapped_column(
        ForeignKey("model_versions.id", ondelete="SET NULL"), nullable=True
    )
    name: Mapped[str] = mapped_column(String(200), default="")
    kind: Mapped[str] = mapped_column(String(16), default="learned", doc="learned|repaired|folded")
    status: Mapped[str] = mapped_column(String(16), default="ready", doc="ready|withdrawn")
    active: Mapped[bool] = mapped_column(Boolean, default=False, doc="the version the console uses")
    preset: Mapped[str] = mapped_column(String(32), default="default")
    learning_params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    policy_params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    session_keys: Mapped[list[Any]] = mapped_column(JSON, default=list)
    session_hashes: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    distance_state: Mapped[dict[str, Any]] = mapped_column(
        JSON, default=dict, doc="fitted D_a (ActionDistance)"
    )
    trial_skills: Mapped[list[Any]] = mapped_column(
        JSON, default=list, doc="[[session, trial, skill], ...]"
    )
    skill_names: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    behavior_names: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    warnings: Mapped[list[Any]] = mapped_column(JSON, default=list)
    timing_s: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_by: Mapped[str] = mapped_column(String(64), default="")
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    actions: Mapped[list[ModelAction]] = relationship(
        cascade="all, delete-orphan", order_by="ModelAction.ordinal", passive_deletes=True
    )


class ModelAction(Base):
    """One segmented action of a model version and its assignment (skill, behavior, hidden, deleted)."""

    __tablename__ = "model_actions"
    __table_args__ = (UniqueConstraint("version_id", "ordinal"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    version_id: Mapped[int] = mapped_column(
        ForeignKey("model_versions.id", ondelete="CASCADE"), index=True
    )
    ordinal: Mapped[int] = mapped_column(Integer)
    session_key: Mapped[str] = mapped_column(String(200), index=True)
    trial_index: Mapped[int] = mapped_column(Integer)
    start_s: Mapped[float] = mapped_column(Float)
    end_s: Mapped[float] = mapped_column(Float)
    phrase: Mapped[str | None] = mapped_column(Text, nullable=True)
    skill: Mapped[int] = mapped_column(Integer)
    behavior: Mapped[int] = mapped_column(Integer)
    hidden: Mapped[bool] = mapped_column(Boolean, default=False)
    deleted: Mapped[bool] = mapped_column(Boolean, default=False)
    rate_hz: Mapped[float] = mapped_column(Float)
    n_frames: Mapped[int] = mapped_column(Integer)
    joints: Mapped[bytes] = mapped_column(
        LargeBinary, doc="float32 LE (n_frames, 12), gaps interpolated"
    )


class ModelDraft(Base):
    """A therapist's repair in progress on one model version, kept server-side.

    The draft is the base version plus ``ops[:applied]`` (an operation log): undo and redo move
    ``applied``; a new operation drops the undone tail. ``revision`` increases with every
    change, so a client editing a draft it last saw at an older revision is refused. Saving
    materialises a new :class:`ModelVersion` whose parent is ``base_version_id``.
    """

    __tablename__ = "model_drafts"
    id: Mapped[int] = mapped_column(primary_key=True)
    base_version_id: Mapped[int] = mapped_column(
        ForeignKey("model_versions.id", ondelete="CASCADE"), index=True
    )
    status: Mapped[str] = mapped_column(String(16), default="open", doc="open|saved|discarded")
    revision: Mapped[int] = mapped_column(Integer, default=0)
    ops: Mapped[list[Any]] = mapped_column(JSON, default=list)
    applied: Mapped[int] = mapped_column(Integer, default=0)
    saved_version_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    created_by: Mapped[str] = mapped_column(String(64), default="")
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(
        DateTime(timezone=True), default=utcnow, onupdate=utcnow
    )


class SuggestionRecord(Base):
    """A suggestion the policy made (paper §IV-E), kept with its evidence so a decision can cite it."""

    __tablename__ = "suggestions"
    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    version_id: Mapped[int] = mapped_column(
        ForeignKey("model_versions.id", ondelete="CASCADE"), index=True
    )
    live_session_id: Mapped[int | None] = mapped_column(Integer, nullable=True, index=True)
    skill: Mapped[int] = mapped_column(Integer)
    history: Mapped[list[Any]] = mapped_column(JSON, default=list)
    behavior: Mapped[int] = mapped_column(Integer, doc="suggested behavior id; -2 = End")
    certain: Mapped[bool] = mapped_column(Boolean)
    distance: Mapped[float] = mapped_column(Float)
    threshold: Mapped[float] = mapped_column(Float)
    history_match: Mapped[str] = mapped_column(String(16))
    payload: Mapped[dict[str, Any]] = mapped_column(
        JSON, doc="the suggestion as served (neighbors, alternatives)"
    )
    state: Mapped[dict[str, Any]] = mapped_column(
        JSON, doc="the child state it answered, with its data"
    )
    created_by: Mapped[str] = mapped_column(String(64), default="")
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Decision(Base):
    """The wizard's answer to a suggestion: accepted, or overridden with another behavior.

    A decision logged by mistake is corrected by a later decision that ``supersedes`` it;
    nothing is overwritten.
    """

    __tablename__ = "decisions"
    id: Mapped[int] = mapped_column(primary_key=True)
    suggestion_id: Mapped[str] = mapped_column(
        ForeignKey("suggestions.id", ondelete="CASCADE"), index=True
    )
    behavior: Mapped[int] = mapped_column(Integer)
    accepted: Mapped[bool] = mapped_column(Boolean)
    how: Mapped[str] = mapped_column(String(16), doc="accept|alternative|search|auto")
    supersedes_id: Mapped[int | None] = mapped_column(
        ForeignKey("decisions.id", ondelete="SET NULL"), nullable=True
    )
    online_entry_id: Mapped[str | None] = mapped_column(String(64), nullable=True)
    created_by: Mapped[str] = mapped_column(String(64), default="")
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class OnlineEntry(Base):
    """An accepted suggestion taught to the policy live: an append-only layer over a version.

    Undoing marks ``undone_at``; folding into the next version sets ``folded_into_version_id``.
    """

    __tablename__ = "online_entries"
    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    version_id: Mapped[int] = mapped_column(
        ForeignKey("model_versions.id", ondelete="CASCADE"), index=True
    )
    suggestion_id: Mapped[str | None] = mapped_column(String(64), nullable=True)
    decision_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    skill: Mapped[int] = mapped_column(Integer)
    behavior: Mapped[int] = mapped_column(Integer)
    entry: Mapped[dict[str, Any]] = mapped_column(
        JSON, doc="the policy's TableEntry with its state"
    )
    created_by: Mapped[str] = mapped_column(String(64), default="")
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    undone_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    undone_by: Mapped[str | None] = mapped_column(String(64), nullable=True)
    folded_into_version_id: Mapped[int | None] = mapped_column(Integer, nullable=True)


__all__ = [
    "Annotation",
    "AuditEntry",
    "Base",
    "Decision",
    "EventRow",
    "Job",
    "JointStreamBlob",
    "ModelAction",
    "ModelDraft",
    "ModelVersion",
    "OnlineEntry",
    "Participant",
    "PhraseRow",
    "SuggestionRecord",
    "TherapySession",
    "Trial",
    "Wizard",
    "utcnow",
]
