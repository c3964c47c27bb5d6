"""Backup and restore: an archive of everything, restored into an empty store, gives back every
row of every table (same ids), the same model trees and the same evaluation figures; restore
refuses a non-empty store and a damaged archive, and changes nothing when it refuses."""

from __future__ import annotations

import json
import uuid
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import create_engine, inspect, select, text
from sqlalchemy.engine import make_url

from backend.config import Settings
from backend.db.live_models import LiveSession, LiveStreamChunk
from backend.db.migrate import upgrade_to_head
from backend.db.models import Job
from backend.db.session import engine_for, session_scope
from backend.demonstrations import parse_bundle
from backend.learning.evaluation import annotated_model, fit_distance
from backend.learning.policy import PolicyParams
from backend.services import backup
from backend.services.embedding import shared_embedder
from backend.services.evaluation import run_evaluation
from backend.services.models import store_model
from backend.services.sessions import content_sha256, import_demonstrations, load_demonstrations
from backend.simulation import simulate_dataset
from backend.simulation.config import SimulationConfig
from tests.conftest import POSTGRES_URL

M = "/api/v1/models"


def _ok(res: Any, code: int = 200) -> Any:
    assert res.status_code == code, res.text
    return res.json() if res.content else None


def _demos() -> list:
    config = SimulationConfig(skills=("emotion_happy", "imitation_wave", "manding"))
    return simulate_dataset(
        n_participants=2, n_sessions=1, n_trials=4, random_state=3, config=config
    )


def seed(settings: Settings, client: Any) -> dict[str, Any]:
    """Put rows in every table: sessions, an oracle model and a repaired version, a draft,
    suggestions, decisions, an online entry, a job, a live session, users and the audit trail."""
    demos = _demos()
    model = annotated_model(demos)
    distance = fit_distance(model, embedder=shared_embedder(settings.embedding_model))
    with session_scope(settings) as db:
        import_demonstrations(db, demos, actor="tests")
        v1 = store_model(
            db,
            model,
            name="oracle",
            preset="default",
            learning_params={},
            session_hashes={d.session.id: content_sha256(d) for d in demos},
            distance_state=distance.to_dict(),
            warnings=[],
            timing_s={},
            actor="tests",
            policy_params={"params": PolicyParams().to_dict()},
        ).id
        job = Job(kind="learn", status="succeeded", params={"preset": "default"})
        job.result = {"model_id": v1}
        db.add(job)
        live = LiveSession(
            mode="record", participant=demos[0].session.participant, controller="tests",
            clock_origin=1.7e9,
        )  # fmt: skip
        db.add(live)
        db.flush()
        db.add(LiveStreamChunk(live_session_id=live.id, source="wizard", payload={"frames": []}))

    # A browser login (the fixture's admin has the password password-<username>).
    login = {"username": "test-admin", "password": "password-test-admin"}
    _ok(client.post("/api/v1/auth/login", json=login))

    # A repair saved as version 2, and an open draft on it.
    view = _ok(client.post(f"{M}/{v1}/drafts"), 201)
    behaviors = [b for s in view["skills"] for b in s["behaviors"]]
    src = next(b for b in behaviors if b["n_actions"] >= 2)
    _ok(
        client.post(
            f"{M}/{v1}/draft/ops",
            json={"revision": 0, "op": {"type": "hide", "action": src["actions"][0]}},
        )
    )
    v2 = _ok(client.post(f"{M}/{v1}/draft/save", json={"revision": 1}), 201)["version"]["id"]
    _ok(client.post(f"{M}/{v2}/drafts"), 201)

    # Suggestions and decisions; an accepted suggestion on an unseen history is taught online.
    tree = _ok(client.get(f"{M}/{v1}"))
    skill = tree["skills"][0]
    other = tree["skills"][-1]["behaviors"][0]["id"]
    first = skill["behaviors"][0]["id"]
    s1 = _ok(client.post(f"{M}/{v1}/suggest", json={"skill": skill["id"], "history": [first]}))
    _ok(client.post(f"{M}/{v1}/decisions", json={"suggestion_id": s1["suggestion_id"]}), 201)
    s2 = _ok(
        client.post(
            f"{M}/{v1}/suggest", json={"skill": skill["id"], "history": [first, other, other]}
        )
    )
    d2 = _ok(client.post(f"{M}/{v1}/decisions", json={"suggestion_id": s2["suggestion_id"]}), 201)
    correction = {"suggestion_id": s2["suggestion_id"], "behavior": "End", "supersedes": d2["id"]}
    _ok(client.post(f"{M}/{v1}/decisions", json=correction), 201)
    return {"demos": demos, "models": [v1, v2]}


def dump(settings: Settings) -> dict[str, list[dict[str, Any]]]:
    """Every row of every table, as the archive encodes it (ids included)."""
    out = {}
    with engine_for(settings.resolved_database_url).connect() as conn:
        for table in backup.backup_tables():
            kinds = {c.name: backup.column_kind(c) for c in table.columns}
            rows = conn.execute(select(table).order_by(*table.primary_key.columns)).mappings()
            out[table.name] = [{k: backup._encode(kinds[k], v) for k, v in r.items()} for r in rows]
    return out


@pytest.fixture
def other_postgres() -> Iterator[str]:
    """A second fresh PostgreSQL database (``postgres_url`` is the one ``settings`` uses)."""
    name = f"tlfd_r{uuid.uuid4().hex[:12]}"
    admin = create_engine(POSTGRES_URL or "", isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    url = make_url(POSTGRES_URL or "").set(database=name).render_as_string(hide_password=False)
    try:
        yield url
    finally:
        engine_for(url).dispose()
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


def fresh_store(settings: Settings, tmp_path: Path, request: pytest.FixtureRequest) -> Settings:
    """An empty migrated store on the same kind of database as ``settings``."""
    if settings.resolved_database_url.startswith("sqlite"):
        url = f"sqlite:///{tmp_path / 'restored.db'}"
    else:
        url = request.getfixturevalue("other_postgres")
    target = Settings(data_dir=tmp_path / "restored", database_url=url)
    upgrade_to_head(target)
    return target


def _scores(settings: Settings, model_id: int, keys: list[str]) -> dict[str, Any]:
    with session_scope(settings) as db:
        demos = load_demonstrations(db, keys, include_annotations=True)
    result = run_evaluation(settings, train=demos, test=demos, model_id=model_id)
    result.pop("timing_s")
    return json.loads(json.dumps(result, default=str))


def test_every_table_of_the_schema_is_in_the_orm_metadata(settings: Settings) -> None:
    # The backup walks Base.metadata; a table made by a migration but missing from the
    # metadata would be refused by `tlfd backup`, so the two must agree.
    with engine_for(settings.resolved_database_url).connect() as conn:
        in_db = set(inspect(conn).get_table_names()) - {"alembic_version"}
    assert in_db == {t.name for t in backup.backup_tables()}


def test_backup_restore_gives_back_everything(
    settings: Settings, client: Any, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    seeded = seed(settings, client)
    before = dump(settings)
    empty = sorted(name for name, rows in before.items() if not rows)
    assert not empty, f"the seed leaves tables empty, so their round trip is untested: {empty}"

    archive = tmp_path / "store.tlfd.zip"
    report = backup.create_backup(settings, archive)
    assert report.counts == {name: len(rows) for name, rows in before.items()}
    manifest = backup.verify_backup(archive)
    assert manifest["format"] == "tlfd.backup/1" and set(manifest["tables"]) == set(before)

    # The archive's sessions are plain bundles, equal to the stored sessions.
    with zipfile.ZipFile(archive) as zf:
        bundles = {
            s["id"]: parse_bundle(json.loads(zf.read(s["member"]))) for s in manifest["sessions"]
        }
    assert {k: content_sha256(d) for k, d in bundles.items()} == {
        d.session.id: content_sha256(d) for d in seeded["demos"]
    }

    target = fresh_store(settings, tmp_path, request)
    restored = backup.restore_backup(target, archive)
    assert restored.counts == report.counts
    assert dump(target) == before  # every row of every table, same ids

    # The same model trees over the API: the restored users table even accepts the same token.
    from fastapi.testclient import TestClient

    from backend.api.main import create_app

    with TestClient(create_app(target), headers=dict(client.headers)) as other:
        for mid in seeded["models"]:
            assert _ok(other.get(f"{M}/{mid}")) == _ok(client.get(f"{M}/{mid}"))
        assert _ok(other.get(f"{M}/{seeded['models'][0]}/decisions")) == _ok(
            client.get(f"{M}/{seeded['models'][0]}/decisions")
        )
        # New rows continue after the restored ids (PostgreSQL sequences were moved on).
        again = _ok(other.post(f"{M}/{seeded['models'][1]}/drafts"))  # the open draft
        assert again["draft"]["id"] == before["model_drafts"][-1]["id"]
        new_user = {"username": "after-restore", "role": "wizard", "password": "a-long-password"}
        _ok(other.post("/api/v1/users", json=new_user), 201)
    ids = {u["username"]: u["id"] for u in dump(target)["users"]}
    assert ids["after-restore"] == max(u["id"] for u in before["users"]) + 1

    # The same evaluation figures from both stores, for the learned and the repaired version.
    keys = sorted(d.session.id for d in seeded["demos"])
    for mid in seeded["models"]:
        assert _scores(target, mid, keys) == _scores(settings, mid, keys)


@pytest.mark.skipif(not POSTGRES_URL, reason="TLFD_TEST_POSTGRES_URL is not set")
@pytest.mark.postgres
def test_a_sqlite_backup_restores_into_postgresql(
    sqlite_settings: Settings, tmp_path: Path, postgres_url: str
) -> None:
    demos = _demos()
    with session_scope(sqlite_settings) as db:
        import_demonstrations(db, demos, actor="tests")
    archive = backup.create_backup(sqlite_settings, tmp_path / "b.zip").path
    target = Settings(data_dir=tmp_path / "pg", database_url=postgres_url)
    upgrade_to_head(target)
    backup.restore_backup(target, archive)
    a, b = dump(sqlite_settings), dump(target)
    assert a == b  # datetimes are written as UTC with their offset, whatever the database


def test_backup_refuses_a_table_it_does_not_know(sqlite_settings: Settings, tmp_path: Path) -> None:
    with engine_for(sqlite_settings.resolved_database_url).begin() as conn:
        conn.execute(text("CREATE TABLE notes_by_hand (id INTEGER PRIMARY KEY, body TEXT)"))
    with pytest.raises(backup.BackupError, match=r"does not know \(notes_by_hand\)"):
        backup.create_backup(sqlite_settings, tmp_path / "b.zip")
    assert not list(tmp_path.glob("b.zip*"))  # no archive, not even a partial one


def test_restore_refuses_a_store_that_is_not_empty(settings: Settings, tmp_path: Path) -> None:
    with session_scope(settings) as db:
        import_demonstrations(db, _demos()[:1], actor="tests")
    archive = tmp_path / "b.zip"
    backup.create_backup(settings, archive)
    before = dump(settings)
    with pytest.raises(
        backup.RestoreTargetNotEmptyError, match=r"not empty \(.*sessions \(1 rows\)"
    ):
        backup.restore_backup(settings, archive)
    assert dump(settings) == before


def test_a_damaged_archive_is_refused_and_restores_nothing(
    sqlite_settings: Settings, tmp_path: Path
) -> None:
    with session_scope(sqlite_settings) as db:
        import_demonstrations(db, _demos(), actor="tests")
    good = tmp_path / "good.zip"
    backup.create_backup(sqlite_settings, good)
    # Rewrite one table member with one value changed, keeping the manifest (and its sha256).
    bad = tmp_path / "bad.zip"
    with zipfile.ZipFile(good) as src, zipfile.ZipFile(bad, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "tables/phrases.jsonl":
                data = data.replace(b'"text":"', b'"text":"X', 1)
            dst.writestr(item, data)
    target = Settings(data_dir=tmp_path / "t", database_url=f"sqlite:///{tmp_path / 't.db'}")
    upgrade_to_head(target)
    with pytest.raises(backup.BackupError, match=r"phrases\.jsonl is damaged"):
        backup.restore_backup(target, bad)
    assert all(not rows for rows in dump(target).values())  # all or nothing
    with pytest.raises(backup.BackupError, match="not a tlfd backup"):
        backup.restore_backup(target, next(iter(tmp_path.glob("*.db"))))


def test_tlfd_backup_restore_and_export_all_on_the_command_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from backend.cli import main
    from backend.demonstrations import read_bundle

    monkeypatch.delenv("DATABASE_URL", raising=False)
    monkeypatch.setenv("TLFD_DATA_DIR", str(tmp_path / "unused"))  # main() sets it; undone after
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    bundles = tmp_path / "bundles"
    sim = ["simulate", "--out", str(bundles), "--participants", "1", "--sessions", "2"]
    assert main([*sim, "--trials", "3"]) == 0
    assert main(["import", *map(str, sorted(bundles.iterdir())), "--data-dir", a]) == 0
    archive = str(tmp_path / "a.tlfd.zip")
    capsys.readouterr()
    assert main(["backup", archive, "--data-dir", a, "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["n_sessions"] == 2 and report["counts"]["sessions"] == 2

    assert main(["restore", archive, "--data-dir", b, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["counts"] == report["counts"]
    listed = []
    for where in (a, b):
        assert main(["list", "--data-dir", where, "--json"]) == 0
        listed.append(json.loads(capsys.readouterr().out))
    assert listed[0] == listed[1] and len(listed[0]) == 2  # import times included
    assert main(["restore", archive, "--data-dir", b]) == 1
    assert "is not empty" in capsys.readouterr().err
    assert main(["backup", str(tmp_path / "x.zip"), "--data-dir", str(tmp_path / "none")]) == 1
    assert "no tlfd store" in capsys.readouterr().err

    # `tlfd export --all` still writes plain bundles, one per session, equal to the originals.
    out = tmp_path / "export"
    assert main(["export", "--all", "--out", str(out), "--data-dir", b, "--json"]) == 0
    written = sorted(Path(p) for p in json.loads(capsys.readouterr().out))
    assert [p.name for p in written] == [p.name for p in sorted(bundles.iterdir())]
    for mine, original in zip(written, sorted(bundles.iterdir()), strict=True):
        assert not zipfile.is_zipfile(mine)
        assert content_sha256(read_bundle(mine)) == content_sha256(read_bundle(original))
