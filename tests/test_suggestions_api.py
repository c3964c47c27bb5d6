"""REST: live suggestions with evidence, decisions (accept, override, correct), the online layer.

The model is the oracle one (annotated actions and labels, as perfect clusters would give),
stored through the same service as a learned model, so the test exercises the real policy.
"""

from __future__ import annotations

import socket
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import text, update

from backend.config import Settings
from backend.db.models import ModelVersion, SuggestionRecord
from backend.db.session import session_scope
from backend.learning.evaluation import annotated_model, fit_distance
from backend.services.embedding import shared_embedder
from backend.services.models import store_model
from backend.services.sessions import content_sha256, import_demonstrations
from backend.simulation import simulate_dataset


@pytest.fixture(autouse=True)
def _no_bridge(monkeypatch: pytest.MonkeyPatch) -> None:
    """Point the app at a port where no robot bridge listens."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        monkeypatch.setenv("TLFD_BRIDGE_PORT", str(sock.getsockname()[1]))


@pytest.fixture(scope="module")
def demos():  # type: ignore[no-untyped-def]
    return simulate_dataset(n_participants=2, n_sessions=1, random_state=11)


@pytest.fixture
def model_id(settings: Settings, demos) -> int:  # type: ignore[no-untyped-def]
    model = annotated_model(demos)
    distance = fit_distance(model, embedder=shared_embedder(settings.embedding_model))
    with session_scope(settings) as db:
        import_demonstrations(db, demos, actor="tests")
        row = store_model(
            db,
            model,
            name="oracle",
            preset="default",
            learning_params={},
            warnings=[],
            timing_s={},
            session_hashes={d.session.id: content_sha256(d) for d in demos},
            distance_state=distance.to_dict(),
            actor="tests",
            behavior_names={
                str(i): lab for i, lab in enumerate(model.params["oracle"]["behaviors"])
            },
        )
        return row.id


def _first_trial_state(client: TestClient, model_id: int) -> dict[str, Any]:
    tree = client.get(f"/api/v1/models/{model_id}").json()
    skill = tree["skills"][0]
    sd = next(b for b in skill["behaviors"] if b["name"].endswith("/sd"))
    rng = np.random.default_rng(0)
    frames = (
        rng.normal(0, 0.01, (60, 12)) + np.tile([0.2, 0.1, -0.5, 0.2, 0.0, -0.25] * 2, (60, 1))
    ).round(4)
    return {
        "skill": skill["id"],
        "history": [sd["id"]],
        "child": {"rate_hz": 20, "frames": frames.tolist(), "phrases": [{"text": "i don't know"}]},
    }


def test_suggest_returns_evidence_and_is_stored(client: TestClient, model_id: int) -> None:
    body = _first_trial_state(client, model_id)
    r = client.post(f"/api/v1/models/{model_id}/suggest", json=body)
    assert r.status_code == 200, r.text
    s = r.json()
    assert isinstance(s["certain"], bool) and s["threshold"] >= 0 and s["distance"] >= 0
    assert s["history_match"] in ("full", "softened", "none")
    assert s["neighbors"], "a suggestion must cite the demonstrated instances that decided it"
    n = s["neighbors"][0]
    assert {
        "session_id",
        "trial_index",
        "start_s",
        "end_s",
        "phrases",
        "joint_summary",
        "behavior",
        "distance",
    } <= set(n)
    assert (
        n["behavior"] == s["behavior"] or len(s["neighbors"]) > 1
    )  # K>1 votes may outvote the nearest
    ranks = [a["rank"] for a in s["alternatives"]]
    assert ranks == sorted(ranks) and s["behavior"] not in [
        a["behavior"] for a in s["alternatives"]
    ]
    assert s["behavior_name"] and s["skill_name"]

    d = client.post(
        f"/api/v1/models/{model_id}/decisions", json={"suggestion_id": s["suggestion_id"]}
    )
    assert d.status_code == 201 and d.json()["accepted"] is True
    again = client.post(
        f"/api/v1/models/{model_id}/decisions", json={"suggestion_id": s["suggestion_id"]}
    )
    assert again.status_code == 409 and "supersedes" in again.json()["detail"]
    other = s["alternatives"][0]["behavior"]
    fix = client.post(
        f"/api/v1/models/{model_id}/decisions",
        json={
            "suggestion_id": s["suggestion_id"],
            "behavior": other,
            "how": "alternative",
            "supersedes": d.json()["id"],
        },
    )
    assert (
        fix.status_code == 201
        and fix.json()["accepted"] is False
        and fix.json()["supersedes"] == d.json()["id"]
    )
    listed = client.get(f"/api/v1/models/{model_id}/decisions").json()
    assert [x["id"] for x in listed] == [d.json()["id"], fix.json()["id"]]


def test_the_stored_suggestion_is_the_served_one_and_its_state_replays(
    client: TestClient, model_id: int, settings: Settings
) -> None:
    from backend.learning.states import ChildState

    body = _first_trial_state(client, model_id)
    body["child"]["frames"][5] = None  # tracking lost for a frame,
    body["child"]["frames"][6][3] = None  # and for one channel of the next
    r = client.post(f"/api/v1/models/{model_id}/suggest", json=body)
    assert r.status_code == 200, r.text
    served = r.json()
    with session_scope(settings) as db:
        rec = db.get(SuggestionRecord, served["suggestion_id"])
        assert rec is not None and rec.payload == served
        if settings.resolved_database_url.startswith("sqlite"):  # the text, as stored
            raw = db.scalar(text("SELECT payload FROM suggestions WHERE id = :i"), {"i": rec.id})
            assert raw == r.content.decode()  # encoded once, for the store and the reply
        state = ChildState.from_dict(rec.state)
    sent = [[np.nan if v is None else v for v in f or [None] * 12] for f in body["child"]["frames"]]
    np.testing.assert_array_equal(state.joints, np.array(sent))
    assert state.texts == ("i don't know",) and state.rate_hz == 20
    expected = shared_embedder(settings.embedding_model).embed(["i don't know"])[0]
    np.testing.assert_array_equal(state.phrases[0][1], expected)


def test_json_columns_encode_as_before_except_the_pre_encoded_ones() -> None:
    import json

    from backend.db.session import _json_serializer, encode_json

    value = {"a": [1.5, None, "é"], "n": float("nan")}
    assert _json_serializer(value) == json.dumps(value)  # every other column: unchanged
    assert json.loads(encode_json(value)) == {"a": [1.5, None, "é"], "n": None}
    assert _json_serializer(encode_json(value)) == encode_json(value)  # stored as it is
    assert json.loads(encode_json({1: "int keys"})) == {"1": "int keys"}  # json.dumps' way


def test_the_stored_state_is_the_states_own_dict_with_its_data() -> None:
    import json

    from backend.learning.states import ChildState
    from backend.services.policy import _encoded_state

    rng = np.random.default_rng(3)
    joints = rng.normal(size=(30, 12))
    joints[4], joints[7, 3] = np.nan, np.nan  # a lost frame, a lost channel
    emb = rng.normal(size=384)
    for child in (
        ChildState(joints=joints, rate_hz=15.0, phrases=(("sad", emb / np.linalg.norm(emb)),)),
        ChildState(joints=np.zeros((0, 12)), rate_hz=20.0, start_s=1.0, end_s=2.5),
    ):
        expected = json.loads(json.dumps(child.to_dict(include_data=True)))
        assert json.loads(_encoded_state(child)) == expected


def test_suggest_bodies_parse_as_json_loads_reads_them(client: TestClient, model_id: int) -> None:
    import json

    body = _first_trial_state(client, model_id)
    url = f"/api/v1/models/{model_id}/suggest"
    headers = {"Content-Type": "application/json"}
    # NaN is not JSON, but json.loads reads it (and so did this route): still accepted.
    nan = json.dumps({**body, "child": {**body["child"], "start_s": float("nan")}})
    assert "NaN" in nan
    assert client.post(url, content=nan, headers=headers).status_code == 200
    bad = client.post(url, content=b'{"skill": ', headers=headers)
    assert bad.status_code == 422 and bad.json()["detail"] == "body[10]: JSON decode error"


def test_online_layer_learns_lists_undoes_and_folds(client: TestClient, model_id: int) -> None:
    body = _first_trial_state(client, model_id)
    # A history never seen (the S^D three times) still yields a suggestion, on a softened match.
    body["history"] = body["history"] * 3
    s = client.post(f"/api/v1/models/{model_id}/suggest", json=body).json()
    assert s["history_match"] != "full"
    assert s["certain"] is (s["distance"] <= s["threshold"])  # the default: distance decides
    d = client.post(
        f"/api/v1/models/{model_id}/decisions", json={"suggestion_id": s["suggestion_id"]}
    ).json()
    assert d["online_entry"], "an accepted softened suggestion is taught to the table"
    entries = client.get(f"/api/v1/models/{model_id}/online-entries").json()
    assert [e["id"] for e in entries] == [d["online_entry"]] and entries[0]["suggestion_id"] == s[
        "suggestion_id"
    ]
    # The same state again now finds the taught entry under the full history.
    s2 = client.post(f"/api/v1/models/{model_id}/suggest", json=body).json()
    assert s2["history_match"] == "full" and s2["neighbors"][0]["source"] == "online"
    folded = client.post(f"/api/v1/models/{model_id}/fold")
    assert folded.status_code == 201
    new_id = folded.json()["model_id"]
    assert client.get(f"/api/v1/models/{new_id}").json()["parent_id"] == model_id
    assert (
        client.delete(f"/api/v1/models/{model_id}/online-entries/{d['online_entry']}").status_code
        == 204
    )
    assert (
        client.get(f"/api/v1/models/{model_id}/online-entries").json()[0]["undone_at"] is not None
    )
    assert (
        client.delete(f"/api/v1/models/{model_id}/online-entries/{d['online_entry']}").status_code
        == 422
    )
    s3 = client.post(f"/api/v1/models/{new_id}/suggest", json=body).json()
    assert s3["history_match"] == "full"  # the folded version keeps what was taught


def test_next_action_rotates_among_typical_ones(client: TestClient, model_id: int) -> None:
    tree = client.get(f"/api/v1/models/{model_id}").json()
    busiest = max((b for s in tree["skills"] for b in s["behaviors"]), key=lambda b: b["n_actions"])
    assert busiest["n_actions"] >= 3
    url = f"/api/v1/models/{model_id}/behaviors/{busiest['id']}/next-action"
    picked = [client.get(url).json() for _ in range(4)]
    # medoid, 2nd, 3rd most typical, then the medoid again: it doesn't repeat word for word
    assert len({p["id"] for p in picked[:3]}) == 3 and picked[3]["id"] == picked[0]["id"]
    assert all(p["behavior"] == busiest["id"] and not p["hidden"] for p in picked)
    assert len(picked[0]["joints"]) == picked[0]["n_frames"]


def test_bad_input_is_4xx(client: TestClient, model_id: int, settings: Settings) -> None:
    body = _first_trial_state(client, model_id)
    url = f"/api/v1/models/{model_id}/suggest"
    assert client.post("/api/v1/models/9999/suggest", json=body).status_code == 404
    r = client.post(url, json={**body, "skill": 999})
    assert r.status_code == 422 and "skill 999" in r.json()["detail"]
    r = client.post(url, json={**body, "child": {**body["child"], "frames": [[0.1] * 11]}})
    assert r.status_code == 422 and "expected 12 numbers" in r.json()["detail"]
    assert client.post(url, json={**body, "history": []}).status_code == 422
    r = client.post(f"/api/v1/models/{model_id}/decisions", json={"suggestion_id": "nope"})
    assert r.status_code == 404 and "no suggestion" in r.json()["detail"]
    s = client.post(url, json=body).json()
    r = client.post(
        f"/api/v1/models/{model_id}/decisions",
        json={"suggestion_id": s["suggestion_id"], "behavior": 12345},
    )
    assert r.status_code == 422 and "not a behavior of skill" in r.json()["detail"]
    assert client.get(f"/api/v1/models/{model_id}/behaviors/12345/next-action").status_code == 422
    with session_scope(settings) as db:
        db.execute(
            update(ModelVersion).where(ModelVersion.id == model_id).values(status="withdrawn")
        )
    r = client.post(url, json=body)
    assert r.status_code == 409 and "withdrawn" in r.json()["detail"]


def test_robot_calls_without_a_bridge_say_so(client: TestClient, model_id: int) -> None:
    r = client.post("/api/v1/robot/perform", json={"model_id": model_id, "action_id": 0})
    assert r.status_code == 503 and "bridge" in r.json()["detail"]
    assert client.get("/api/v1/robot/status").json()["connected"] is False
    assert client.post("/api/v1/robot/perform", json={"model_id": model_id}).status_code == 422


def test_concurrent_first_suggestions_fit_the_policy_once(
    client: TestClient, model_id: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Consoles that ask at the same moment, before the policy is fitted, wait for one fit
    # (seconds of CPU each) instead of each fitting its own.
    import threading
    import time
    from concurrent.futures import ThreadPoolExecutor

    from backend.services.policy import PolicyRegistry

    fits: list[int] = []
    real_fit = PolicyRegistry._fit

    def slow_fit(self, db, row):  # type: ignore[no-untyped-def]
        fits.append(threading.get_ident())
        time.sleep(0.3)  # long enough for every request to arrive while it runs
        return real_fit(self, db, row)

    monkeypatch.setattr(PolicyRegistry, "_fit", slow_fit)
    body = _first_trial_state(client, model_id)
    with ThreadPoolExecutor(4) as pool:
        answers = list(
            pool.map(
                lambda _: client.post(f"/api/v1/models/{model_id}/suggest", json=body), range(4)
            )
        )
    assert [a.status_code for a in answers] == [200] * 4
    assert len({a.json()["suggestion_id"] for a in answers}) == 4
    assert len(fits) == 1
    assert answers[0].json()["behavior_name"]  # names come from the fitted version


def test_health_says_ready_once_the_warm_up_is_done(
    client: TestClient, model_id: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    import threading

    from backend.services.policy import PolicyRegistry

    release = threading.Event()
    real_get = PolicyRegistry.get

    def held_get(self, db, version_id):  # type: ignore[no-untyped-def]
        release.wait(10)
        return real_get(self, db, version_id)

    assert client.get("/api/v1/health").json()["ready"] is True  # warm-up off in tests
    monkeypatch.setattr(PolicyRegistry, "get", held_get)
    thread = client.app.state.policies.warm_active()  # type: ignore[attr-defined]
    try:
        assert client.get("/api/v1/health").json()["ready"] is False
    finally:
        release.set()
        thread.join(30)
    assert client.get("/api/v1/health").json()["ready"] is True
