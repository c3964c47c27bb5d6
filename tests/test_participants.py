"""Participants' data: export everything about one; delete one and everything derived from them;
the audit trail keeps that a deletion happened, not what was deleted."""

from __future__ import annotations

import copy
import json
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Column, ForeignKey, Integer, String, Table, select
from sqlalchemy.orm import Session

from backend.config import Settings
from backend.db.models import (
    Base,
    Decision,
    Job,
    ModelAction,
    ModelVersion,
    SuggestionRecord,
)
from backend.db.session import engine_for, session_scope

# The participant deleted and their sessions; "-" keeps them from turning up by chance in a
# base64 or hex hash elsewhere in the store.
GONE = ("P-03", "S-0001", "S-0002")


def _bundle(doc: dict[str, Any], session_id: str, participant: str) -> dict[str, Any]:
    out = copy.deepcopy(doc)
    out["session"]["id"] = session_id
    out["session"]["participant"] = participant
    return out


def _action(version: int, ordinal: int, session_key: str) -> ModelAction:
    return ModelAction(
        version_id=version,
        ordinal=ordinal,
        session_key=session_key,
        trial_index=0,
        start_s=1.0,
        end_s=2.0,
        phrase="how am i feeling",
        skill=0,
        behavior=0,
        rate_hz=20.0,
        n_frames=1,
        joints=b"\0" * 48,
    )


def _model(db: Session, name: str, keys: list[str], *, active: bool) -> ModelVersion:
    m = ModelVersion(
        name=name,
        active=active,
        learning_params={"preset": "default", "k": 3},
        session_keys=keys,
        session_hashes={k: f"hash-{k}" for k in keys},
        trial_skills=[[k, 0, 0] for k in keys],
        warnings=[],
    )
    db.add(m)
    db.flush()
    m.lineage_id = m.id
    db.add_all([_action(m.id, i, k) for i, k in enumerate(keys)])
    return m


@pytest.fixture
def stored(client: TestClient, settings: Settings, bundle_doc: dict[str, Any]) -> dict[str, int]:
    """P-03 has sessions S-0001 and S-0002, P-07 has S-0100; model 'both' learned from S-0001
    and S-0100 (served a suggestion citing S-0001, decided on), model 'other' from S-0100."""
    for sid, who in (("S-0001", "P-03"), ("S-0002", "P-03"), ("S-0100", "P-07")):
        assert (
            client.post("/api/v1/sessions", json=_bundle(bundle_doc, sid, who)).status_code == 201
        )
    with session_scope(settings) as db:
        both = _model(db, "both", ["S-0001", "S-0100"], active=True)
        other = _model(db, "other", ["S-0100"], active=False)
        db.add(
            SuggestionRecord(
                id="sg-1",
                version_id=both.id,
                skill=0,
                history=[0],
                behavior=1,
                certain=True,
                distance=0.1,
                threshold=0.5,
                history_match="exact",
                payload={"neighbors": [{"session": "S-0001", "trial": 0}]},
                state={"phrases": []},
            )
        )
        db.flush()
        db.add(Decision(suggestion_id="sg-1", behavior=1, accepted=True, how="accept"))
        db.add(Job(kind="learn", params={"sessions": ["S-0001", "S-0100"]}, status="succeeded"))
        return {"both": both.id, "other": other.id}


@pytest.fixture
def live_tables(settings: Settings) -> Iterator[tuple[Table, Table]]:
    """Stand-ins for tables added later (live sessions and their records), to show that what
    belongs to a participant is read off foreign keys, not a hand-kept list."""
    live = Table(  # names the participant by code, as live sessions do
        "test_live_sessions",
        Base.metadata,
        Column("id", Integer, primary_key=True),
        Column("participant", String(64)),
    )
    records = Table(
        "test_live_records",
        Base.metadata,
        Column("id", Integer, primary_key=True),
        Column("live_session_id", ForeignKey("test_live_sessions.id", ondelete="CASCADE")),
        Column("note", String(100)),
    )
    engine = engine_for(settings.resolved_database_url)
    live.create(engine)
    records.create(engine)
    try:
        yield live, records
    finally:
        records.drop(engine)
        live.drop(engine)
        Base.metadata.remove(records)
        Base.metadata.remove(live)


def test_export_holds_everything_about_one_participant(
    client_as, stored: dict[str, int], bundle_doc: dict[str, Any]
) -> None:
    r = client_as("researcher").get("/api/v1/participants/P-03/export")
    assert r.status_code == 200, r.text
    assert "attachment" in r.headers["content-disposition"]
    doc = r.json()
    assert doc["format"] == "tlfd.participant-export/1" and doc["participant"] == "P-03"
    assert [s["session"]["id"] for s in doc["sessions"]] == ["S-0001", "S-0002"]
    expected = _bundle(bundle_doc, "S-0001", "P-03")
    expected.pop("future_key")
    assert doc["sessions"][0] == expected  # the whole bundle, annotations included
    assert [(m["name"], m["sessions_used"]) for m in doc["models"]] == [("both", ["S-0001"])]
    assert [a["target_id"] for a in doc["audit"]] == ["S-0001", "S-0002"]
    actions = doc["records"]["model_actions"]
    assert [a["session_key"] for a in actions] == ["S-0001"]
    assert "P-07" not in json.dumps(doc) and "S-0100" not in json.dumps(doc)
    assert client_as("researcher").get("/api/v1/participants/NOPE/export").status_code == 404


def test_delete_removes_everything_derived_and_withdraws_models(
    client: TestClient, client_as, settings: Settings, stored: dict[str, int], live_tables
) -> None:
    live, records = live_tables
    with session_scope(settings) as db:
        db.execute(live.insert().values(id=1, participant="P-03"))
        db.execute(live.insert().values(id=2, participant="P-07"))
        db.execute(records.insert().values(id=1, live_session_id=1, note="child said hi"))
        db.execute(records.insert().values(id=2, live_session_id=2, note="someone else"))
    exported = client_as("therapist").get("/api/v1/participants/P-03/export").json()
    assert [r["note"] for r in exported["records"]["test_live_records"]] == ["child said hi"]
    assert client_as("researcher").delete("/api/v1/participants/P-03").status_code == 403
    n_audit_before = len(client.get("/api/v1/audit", params={"limit": 1000}).json())
    r = client_as("therapist").delete("/api/v1/participants/P-03")
    assert r.status_code == 200, r.text
    report = r.json()
    assert report["n_sessions"] == 2 and report["n_models_withdrawn"] == 1
    assert report["withdrawn_model_ids"] == [stored["both"]]

    # their sessions and live records are gone; the other participant's are untouched
    assert [s["id"] for s in client.get("/api/v1/sessions").json()] == ["S-0100"]
    assert [p["code"] for p in client.get("/api/v1/participants").json()] == ["P-07"]
    with session_scope(settings) as db:
        assert db.execute(select(live.c.id)).scalars().all() == [2]
        assert db.execute(select(records.c.note)).scalars().all() == ["someone else"]
        both = db.get_one(ModelVersion, stored["both"])
        other = db.get_one(ModelVersion, stored["other"])
        # withdrawn, not in use, and what is left is the recipe to relearn without them
        assert (both.status, both.active) == ("withdrawn", False)
        assert both.session_keys == ["S-0100"] and list(both.session_hashes) == ["S-0100"]
        assert both.trial_skills == [["S-0100", 0, 0]]
        assert both.learning_params == {"preset": "default", "k": 3}
        kept = db.scalars(select(ModelAction.session_key).where(ModelAction.version_id == both.id))
        assert list(kept) == ["S-0100"]
        assert (other.status, other.session_keys) == ("ready", ["S-0100"])
        assert db.scalar(select(Decision.id)) is not None  # decided in someone else's session

    # the trail keeps that a deletion happened (and that models were withdrawn), with counts
    trail = client.get("/api/v1/audit", params={"limit": 1000}).json()
    deletion = [e for e in trail if e["action"] == "participant.delete"]
    assert len(deletion) == 1
    assert deletion[0]["actor"] == "test-therapist"
    assert deletion[0]["detail"] == {"n_sessions": 2, "n_records": 3, "n_models_withdrawn": 1}
    assert [e["target_id"] for e in trail if e["action"] == "model.withdraw"] == [
        str(stored["both"])
    ]
    assert len(trail) == n_audit_before + 2  # nothing removed from the trail, two entries added
    # ... but not what was deleted: neither in the trail nor anywhere else in the store
    assert not [g for g in GONE if g in json.dumps(trail)]
    with session_scope(settings) as db:
        everything = json.dumps(
            {
                t.name: [list(map(repr, row)) for row in db.execute(select(t))]
                for t in Base.metadata.sorted_tables
            }
        )
    assert not [g for g in GONE if g in everything]
    assert "S-0100" in everything and "P-07" in everything  # the check does see the store
    assert client_as("therapist").delete("/api/v1/participants/P-03").status_code == 404
    assert client_as("therapist").get("/api/v1/participants/P-07/export").status_code == 200


def test_participants_list_counts_sessions(client_as, stored: dict[str, int]) -> None:
    rows = client_as("wizard").get("/api/v1/participants").json()
    assert [(p["code"], p["n_sessions"]) for p in rows] == [("P-03", 2), ("P-07", 1)]


def test_exporting_is_itself_audited(client_as, stored: dict[str, int]) -> None:
    client_as("researcher").get("/api/v1/participants/P-07/export")
    (entry,) = (
        client_as("researcher").get("/api/v1/audit", params={"target_type": "participant"}).json()
    )
    assert (entry["action"], entry["actor"], entry["target_id"]) == (
        "participant.export",
        "test-researcher",
        "P-07",
    )


def test_cli_lists_exports_and_deletes_a_participant(
    tmp_path, bundle_doc: dict[str, Any], capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    from backend.cli import main

    monkeypatch.delenv("DATABASE_URL", raising=False)
    args = ["--data-dir", str(tmp_path / "data")]
    f = tmp_path / "s.json"
    f.write_text(json.dumps(bundle_doc))
    assert main(["import", str(f), *args]) == 0
    capsys.readouterr()
    assert main(["participants", "list", "--json", *args]) == 0
    out = capsys.readouterr().out
    assert [(p["code"], p["n_sessions"]) for p in json.loads(out)] == [("P03", 1)]
    exported = tmp_path / "p03.json"
    assert main(["participants", "export", "P03", "--out", str(exported), *args]) == 0
    assert [s["session"]["id"] for s in json.loads(exported.read_text())["sessions"]] == ["S-0001"]
    assert main(["participants", "delete", "P03", *args]) == 1  # needs --yes
    assert "pass --yes" in capsys.readouterr().err
    assert main(["participants", "delete", "P03", "--yes", "--json", *args]) == 0
    assert json.loads(capsys.readouterr().out)["n_sessions"] == 1
    assert main(["participants", "delete", "P03", "--yes", *args]) == 1
    assert "no participant 'P03'" in capsys.readouterr().err
    assert main(["list", "--json", *args]) == 0
    assert json.loads(capsys.readouterr().out) == []
