"""Deleting a participant also removes their live-console records (sessions, streamed chunks,
the suggestions and decisions made in them)."""

from __future__ import annotations

from sqlalchemy import func, select

from backend.config import Settings
from backend.db.live_models import LiveSession, LiveStreamChunk
from backend.db.session import session_scope
from backend.services.participants import delete_participant
from backend.services.sessions import import_demonstrations
from backend.simulation import simulate_dataset


def test_delete_participant_removes_live_records(sqlite_settings: Settings) -> None:
    demos = simulate_dataset(n_participants=2, n_sessions=1, random_state=4)
    gone, kept = demos[0].session.participant, demos[1].session.participant
    with session_scope(sqlite_settings) as db:
        import_demonstrations(db, demos, actor="tests")
        for code in (gone, kept):
            live = LiveSession(
                mode="record",
                participant=code,
                controller="w1",
                skills=[],
                options={},
                state={},
                clock_origin=0.0,
            )
            db.add(live)
            db.flush()
            db.add(
                LiveStreamChunk(
                    live_session_id=live.id, source="participant", payload={"frames": [[0.1] * 12]}
                )
            )
    with session_scope(sqlite_settings) as db:
        delete_participant(db, gone, actor="tests")
    with session_scope(sqlite_settings) as db:
        left = list(db.scalars(select(LiveSession.participant)))
        assert left == [kept]
        assert db.scalar(select(func.count()).select_from(LiveStreamChunk)) == 1
