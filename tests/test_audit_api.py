"""The audit trail over the API: who did what to which session or model, newest first, filtered;
read only (no route edits or deletes an entry)."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from fastapi.testclient import TestClient

from tests.test_access_table import api_routes


def test_the_trail_says_who_did_what_to_which_target(
    client: TestClient, client_as, bundle_doc: dict[str, Any]
) -> None:
    therapist = client_as("therapist")
    assert therapist.post("/api/v1/sessions", json=bundle_doc).status_code == 201
    bundle_doc["session"]["notes"] = "again"
    assert therapist.post("/api/v1/sessions?replace=true", json=bundle_doc).status_code == 201
    assert client_as("researcher").delete("/api/v1/sessions/S-0001").status_code == 204

    reader = client_as("wizard")
    trail = reader.get("/api/v1/audit", params={"target_type": "session"}).json()
    assert [(e["action"], e["actor"], e["target_id"]) for e in trail] == [
        ("session.delete", "test-researcher", "S-0001"),
        ("session.replace", "test-therapist", "S-0001"),
        ("session.import", "test-therapist", "S-0001"),
    ]
    times = [datetime.fromisoformat(e["at"]) for e in trail]
    assert times == sorted(times, reverse=True)
    assert trail[2]["detail"]["trials"] == 2
    assert reader.get("/api/v1/audit", params={"target_id": "nope"}).json() == []
    assert len(reader.get("/api/v1/audit", params={"limit": 1}).json()) == 1
    assert reader.get("/api/v1/audit", params={"limit": 0}).status_code == 422
    # the trail also records who made users and tokens (the test users, made by "tests")
    users = client.get("/api/v1/audit", params={"target_type": "user"}).json()
    assert {"user.create", "token.create"} <= {e["action"] for e in users}


def test_no_route_can_change_the_trail(client: TestClient) -> None:
    audit_routes = {(m, r.path) for m, r in api_routes(client.app) if "/audit" in r.path}
    assert ("GET", "/api/v1/audit") in audit_routes
    assert {m for m, _ in audit_routes} == {"GET"}
    for method in ("POST", "PUT", "PATCH", "DELETE"):
        assert client.request(method, "/api/v1/audit").status_code == 405
