"""The store, on SQLite and PostgreSQL: migrations, round trips, all-or-nothing imports."""

from __future__ import annotations

from typing import Any

import pytest
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import func, inspect, select

from backend.config import Settings
from backend.db import models
from backend.db.migrate import alembic_config
from backend.db.session import engine_for, session_scope
from backend.demonstrations import bundle_to_dict, parse_bundle
from backend.services import sessions as service

TABLES = (
    "sessions",
    "trials",
    "joint_streams",
    "phrases",
    "events",
    "annotations",
    "participants",
    "wizards",
    "audit_log",
)


def _counts(settings: Settings) -> dict[str, int]:
    with session_scope(settings) as db:
        return {
            name: db.scalar(select(func.count()).select_from(models.Base.metadata.tables[name]))
            or 0
            for name in TABLES
        }


def _without_unknown(doc: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in doc.items() if k != "future_key"}


def test_migrations_reach_head_on_empty_database(settings: Settings) -> None:
    engine = engine_for(settings.resolved_database_url)
    head = ScriptDirectory.from_config(
        alembic_config(settings.resolved_database_url)
    ).get_current_head()
    with engine.connect() as conn:
        assert MigrationContext.configure(conn).get_current_revision() == head
    assert set(TABLES) <= set(inspect(engine).get_table_names())


def test_import_export_round_trip(settings: Settings, bundle_doc: dict[str, Any]) -> None:
    with session_scope(settings) as db:
        stored = service.import_demonstration(db, parse_bundle(bundle_doc), actor="tester")
    assert stored.n_trials == 2 and not stored.replaced
    with session_scope(settings) as db:
        back = service.load_demonstration(db, "S-0001")
        assert bundle_to_dict(back) == _without_unknown(bundle_doc)
        learning_view = service.load_demonstration(db, "S-0001", include_annotations=False)
        assert learning_view.annotations is None
        [summary] = service.list_sessions(db)
        assert (
            summary.n_trials,
            summary.n_robot_phrases,
            summary.n_child_phrases,
            summary.n_events,
        ) == (2, 2, 1, 5)


def test_reimport_is_refused_unless_replace(settings: Settings, bundle_doc: dict[str, Any]) -> None:
    with session_scope(settings) as db:
        service.import_demonstration(db, parse_bundle(bundle_doc), actor="tester")
    before = _counts(settings)
    with (
        pytest.raises(service.SessionExistsError, match="already stored"),
        session_scope(settings) as db,
    ):
        service.import_demonstration(db, parse_bundle(bundle_doc), actor="tester")
    assert _counts(settings) == before
    bundle_doc["session"]["notes"] = "second take"
    with session_scope(settings) as db:
        stored = service.import_demonstration(
            db, parse_bundle(bundle_doc), replace=True, actor="tester"
        )
    assert stored.replaced
    after = _counts(settings)
    assert after["sessions"] == 1 and after["phrases"] == before["phrases"]
    assert after["audit_log"] == before["audit_log"] + 1
    with session_scope(settings) as db:
        assert service.load_demonstration(db, "S-0001").session.notes == "second take"


def test_failure_mid_import_leaves_nothing(
    settings: Settings, bundle_doc: dict[str, Any], monkeypatch
) -> None:
    with session_scope(settings) as db:
        service.import_demonstration(db, parse_bundle(bundle_doc), actor="tester")
    before = _counts(settings)
    second = parse_bundle(
        {**bundle_doc, "session": {**bundle_doc["session"], "id": "S-0002", "participant": "P09"}}
    )

    def explode(*_a: Any, **_k: Any) -> None:
        raise RuntimeError("disk full")

    # The audit entry is written last, after every row of the bundle: failing there must undo them all.
    monkeypatch.setattr(service, "record_audit", explode)
    with pytest.raises(RuntimeError), session_scope(settings) as db:
        service.import_demonstrations(db, [second], actor="tester")
    assert _counts(settings) == before


def test_delete_removes_everything_of_the_session(
    settings: Settings, bundle_doc: dict[str, Any]
) -> None:
    with session_scope(settings) as db:
        service.import_demonstration(db, parse_bundle(bundle_doc), actor="tester")
    with session_scope(settings) as db:
        service.delete_session(db, "S-0001", actor="tester")
    counts = _counts(settings)
    assert all(
        counts[t] == 0
        for t in ("sessions", "trials", "joint_streams", "phrases", "events", "annotations")
    )
    with pytest.raises(service.SessionNotFoundError), session_scope(settings) as db:
        service.delete_session(db, "S-0001", actor="tester")


def test_the_service_checkpoints_the_sqlite_log_off_the_request_path(
    settings: Settings, bundle_doc: dict[str, Any]
) -> None:
    # SQLite would checkpoint inside whichever commit takes its log past 1000 pages (a live
    # suggestion request paid 12-20 ms for it): the service does it from a thread of its own.
    import time

    from fastapi.testclient import TestClient

    from backend.api.main import create_app
    from backend.db.session import WalCheckpointer

    sqlite = settings.resolved_database_url.startswith("sqlite")
    with TestClient(create_app(settings)) as client:
        ck = client.app.state.wal_checkpointer  # type: ignore[attr-defined]
        assert ck.running == sqlite  # PostgreSQL checkpoints its own log
    assert not ck.running  # stopped with the service
    if not sqlite:
        return
    ck = WalCheckpointer(settings, interval_s=0.05).start()
    try:
        with session_scope(settings) as db:
            service.import_demonstration(db, parse_bundle(bundle_doc), actor="tests")
        before = ck.checkpoints
        deadline = time.monotonic() + 30
        # Until a checkpoint after the import has copied every page of the log to the store.
        while not (
            ck.checkpoints > before and ck.last and ck.last[1] > 0 and ck.last[1] == ck.last[2]
        ):
            assert time.monotonic() < deadline, ck.last
            time.sleep(0.05)
    finally:
        ck.stop()
    assert not ck.running and ck.checkpoints >= 1
    with session_scope(settings) as db:  # what was stored is all there
        assert service.list_sessions(db)
