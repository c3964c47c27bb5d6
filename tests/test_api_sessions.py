"""REST: POST/GET/DELETE /api/v1/sessions, with validation errors and size limits."""

from __future__ import annotations

import gzip
import json
from typing import Any

from fastapi.testclient import TestClient


def _post(client: TestClient, doc: Any, **params: Any):  # type: ignore[no-untyped-def]
    return client.post(
        "/api/v1/sessions",
        content=json.dumps(doc),
        params=params,
        headers={"Content-Type": "application/json"},
    )


def test_health_and_openapi(client: TestClient) -> None:
    h = client.get("/api/v1/health").json()
    assert h["status"] == "ok" and h["sessions"] == 0
    schema = client.get("/openapi.json").json()
    assert "/api/v1/sessions" in schema["paths"]
    assert (
        "application/gzip" in schema["paths"]["/api/v1/sessions"]["post"]["requestBody"]["content"]
    )
    assert client.get("/docs").status_code == 200
    page = client.get("/")
    assert page.status_code == 200 and "Repair" in page.text and "Console" in page.text


def test_post_get_export_delete(client: TestClient, bundle_doc: dict[str, Any]) -> None:
    r = _post(client, bundle_doc)
    assert r.status_code == 201, r.text
    assert r.json()["id"] == "S-0001" and r.json()["n_trials"] == 2
    [listed] = client.get("/api/v1/sessions").json()
    assert listed["participant"] == "P03" and listed["has_annotations"] is True
    detail = client.get("/api/v1/sessions/S-0001").json()
    assert [t["start_s"] for t in detail["trials"]] == [0.0, 6.0]
    exported = client.get("/api/v1/sessions/S-0001/bundle").json()
    bundle_doc.pop("future_key")
    assert exported == bundle_doc
    gz = client.get("/api/v1/sessions/S-0001/bundle", params={"gzip": True})
    assert json.loads(gzip.decompress(gz.content)) == bundle_doc
    assert (
        "annotations"
        not in client.get("/api/v1/sessions/S-0001/bundle", params={"annotations": False}).json()
    )
    assert client.delete("/api/v1/sessions/S-0001").status_code == 204
    assert client.get("/api/v1/sessions/S-0001").status_code == 404
    assert client.delete("/api/v1/sessions/S-0001").status_code == 404


def test_gzip_upload(client: TestClient, bundle_doc: dict[str, Any]) -> None:
    r = client.post(
        "/api/v1/sessions",
        content=gzip.compress(json.dumps(bundle_doc).encode()),
        headers={"Content-Type": "application/gzip"},
    )
    assert r.status_code == 201, r.text


def test_invalid_bundle_is_422_with_the_place_and_stores_nothing(
    client: TestClient, bundle_doc: dict[str, Any]
) -> None:
    bundle_doc["robot_joints"]["frames"][100] = [0.0] * 11
    r = _post(client, bundle_doc)
    assert r.status_code == 422
    assert r.json() == {
        "detail": "robot_joints.frames[100]: expected 12 numbers, got 11",
        "path": "robot_joints.frames[100]",
    }
    assert client.get("/api/v1/sessions").json() == []
    r = client.post(
        "/api/v1/sessions", content=b"not json", headers={"Content-Type": "application/json"}
    )
    assert r.status_code == 422 and "not valid JSON" in r.json()["detail"]
    assert client.post("/api/v1/sessions").status_code == 422


def test_duplicate_is_409_and_replace_overwrites(
    client: TestClient, bundle_doc: dict[str, Any]
) -> None:
    assert _post(client, bundle_doc).status_code == 201
    r = _post(client, bundle_doc)
    assert r.status_code == 409 and "already stored" in r.json()["detail"]
    bundle_doc["session"]["notes"] = "again"
    r = _post(client, bundle_doc, replace="true")
    assert r.status_code == 201 and r.json()["replaced"] is True
    assert client.get("/api/v1/sessions/S-0001/bundle").json()["session"]["notes"] == "again"


def test_oversized_upload_is_413(client: TestClient, bundle_doc: dict[str, Any]) -> None:
    client.app.state.settings = client.app.state.settings.model_copy(
        update={"max_upload_bytes": 1000}
    )
    r = _post(client, bundle_doc)
    assert r.status_code == 413 and "limit of 1000 bytes" in r.json()["detail"]
    assert client.get("/api/v1/sessions").json() == []
