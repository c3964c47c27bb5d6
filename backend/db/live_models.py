"""SQL tables of live console sessions (migration 0004): the session row and its stream chunks.

A live session's streamed data is appended as it arrives, in small JSON batches
(``live_stream_chunks``, about one per half second per source), so a crash or a restart loses
at most the last batch. Ending the session turns the chunks into one demonstration bundle in
the store (``stored_session_key``); the chunks stay as the raw record of what arrived.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, DateTime, Float, ForeignKey, Integer, String
from sqlalchemy.orm import Mapped, mapped_column

from backend.db.models import Base, utcnow

LIVE_MODES = ("record", "assist")
LIVE_STATUSES = ("active", "stopped", "ended")


class LiveSession(Base):
    """A session run from the console: recording a demonstration, or assisted by the policy."""

    __tablename__ = "live_sessions"
    id: Mapped[int] = mapped_column(primary_key=True)
    mode: Mapped[str] = mapped_column(String(16), doc="record|assist")
    participant: Mapped[str] = mapped_column(String(64), index=True, doc="participant code")
    model_version_id: Mapped[int | None] = mapped_column(
        Integer, nullable=True, doc="no FK: the session outlives a deleted model"
    )
    skills: Mapped[list[Any]] = mapped_column(JSON, default=list, doc="today's target skill ids")
    status: Mapped[str] = mapped_column(String(16), default="active", doc="active|stopped|ended")
    controller: Mapped[str] = mapped_column(String(64), doc="the wizard holding the session")
    options: Mapped[dict[str, Any]] = mapped_column(
        JSON, default=dict, doc="response window, auto-accept, simulated participant"
    )
    state: Mapped[dict[str, Any]] = mapped_column(
        JSON, default=dict, doc="the live loop's state (trial, pending suggestion, score, trials)"
    )
    clock_origin: Mapped[float] = mapped_column(
        Float, doc="POSIX time of session second 0 (the clock of every stream)"
    )
    created_by: Mapped[str] = mapped_column(String(64), default="")
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    ended_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    stored_session_key: Mapped[str | None] = mapped_column(String(200), nullable=True)


class LiveStreamChunk(Base):
    """A batch of what one source streamed: ``{"frames": [[t, frame]], "phrases": [...],
    "events": [...], "actions": [...]}`` (times in session seconds)."""

    __tablename__ = "live_stream_chunks"
    id: Mapped[int] = mapped_column(primary_key=True)
    live_session_id: Mapped[int] = mapped_column(
        ForeignKey("live_sessions.id", ondelete="CASCADE"), index=True
    )
    source: Mapped[str] = mapped_column(String(16), doc="wizard|participant|robot|console")
    payload: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


__all__ = ["LIVE_MODES", "LIVE_STATUSES", "LiveSession", "LiveStreamChunk"]
