"""Live console sessions over the API and the WebSockets: a whole assisted session with the
simulated participant, decisions recorded once, reconnects, two wizards, bad input, the robot
bridge down, a model withdrawn mid-session, a restart, the streams, the stored bundle."""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url
from starlette.websockets import WebSocketDisconnect

from backend.api.main import create_app
from backend.config import Settings
from backend.db.session import session_scope
from backend.demonstrations import parse_bundle
from backend.learning.recordings import trial_recordings
from backend.live.protocol import MAX_BATCH
from backend.live.sandbox import SandboxModel, cached_oracle_model, store_sandbox
from tests.conftest import POSTGRES_URL, make_user

WINDOW_S = 2.0  # a short response window keeps the suite quick


class InProcessFakeRobot:
    """Test double of ``backend.services.robot.RobotLink``: records what it was told to do."""

    def __init__(self) -> None:
        self.performed: list[dict[str, Any]] = []
        self.prepared: list[dict[str, Any]] = []
        self.stops = 0
        self.resumes = 0

    async def perform_action(self, *, joints, rate_hz, phrase, label):  # type: ignore[no-untyped-def]
        self.performed.append(
            {"t": time.perf_counter(), "n": len(joints), "phrase": phrase, "label": label,
             "joints": joints, "rate_hz": rate_hz}
        )  # fmt: skip
        return {"accepted": True}

    async def prepare_action(self, *, joints, rate_hz, phrase, label):  # type: ignore[no-untyped-def]
        self.prepared.append(
            {"joints": joints, "rate_hz": rate_hz, "phrase": phrase, "label": label}
        )

    async def follow_frame(self, *, frame, t_s):  # type: ignore[no-untyped-def]
        self.performed.append({"follow": frame, "t_s": t_s})

    async def say_phrase(self, *, text):  # type: ignore[no-untyped-def]
        self.performed.append({"say": text})

    async def stop(self) -> None:
        self.stops += 1

    async def resume(self) -> None:
        self.resumes += 1

    def status(self) -> dict[str, Any]:
        return {"connected": True, "detail": "in-process fake", "mode": "idle"}


@pytest.fixture(scope="module")
def prepared() -> SandboxModel:
    return cached_oracle_model()


@pytest.fixture(
    scope="module", params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]
)
def store(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory, prepared: SandboxModel
) -> Iterator[Settings]:
    tmp = tmp_path_factory.mktemp(f"live-{request.param}")
    if request.param == "sqlite":
        settings = Settings(data_dir=tmp, database_url=f"sqlite:///{tmp / 'store.db'}")
        store_sandbox(settings, prepared)
        yield settings
        return
    if not POSTGRES_URL:
        pytest.skip("TLFD_TEST_POSTGRES_URL is not set")
    name = f"tlfd_live_{uuid.uuid4().hex[:10]}"
    admin = create_engine(POSTGRES_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    url = make_url(POSTGRES_URL).set(database=name).render_as_string(hide_password=False)
    settings = Settings(data_dir=tmp, database_url=url)
    try:
        store_sandbox(settings, prepared)
        yield settings
    finally:
        from backend.db.session import engine_for

        engine_for(url).dispose()
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.fixture(scope="module")
def tokens(store: Settings) -> dict[str, str]:
    return {
        "wizard": make_user(store, f"wiz-{uuid.uuid4().hex[:6]}", "wizard"),
        "other": make_user(store, f"wiz-{uuid.uuid4().hex[:6]}", "wizard"),
        "therapist": make_user(store, f"ther-{uuid.uuid4().hex[:6]}", "therapist"),
    }


@pytest.fixture(scope="module")
def app_client(store: Settings, tokens: dict[str, str]) -> Iterator[TestClient]:
    with TestClient(create_app(store), headers=auth(tokens["wizard"])) as c:
        yield c


def logic_only(store: Settings) -> None:
    """Tests of the loop's logic run on SQLite only; what the store must hold (a whole
    session, the streams and the stored bundle) runs on both stores."""
    if not store.resolved_database_url.startswith("sqlite"):
        pytest.skip("store-independent: run on SQLite")


def auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def cmd(
    c: TestClient,
    live_id: int,
    command: dict[str, Any],
    *,
    command_id: str | None = None,
    **kw: Any,
):  # type: ignore[no-untyped-def]
    return c.post(
        f"/api/v1/live/{live_id}/commands",
        json={"command_id": command_id or uuid.uuid4().hex, "command": command},
        **kw,
    )


def wait_live(
    c: TestClient, live_id: int, pred: Callable[[dict[str, Any]], bool], timeout: float = 20.0
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        view = c.get(f"/api/v1/live/{live_id}").json()
        if pred(view):
            return view
        if time.monotonic() > deadline:
            raise AssertionError(
                f"timed out; last state: {view['state']['phase']} {view['state'].get('notice')}"
            )
        time.sleep(0.05)


def pending(view: dict[str, Any]) -> bool:
    return view["state"]["phase"] == "deciding" and view["state"]["pending"] is not None


def ws_wait(
    ws: Any, pred: Callable[[dict[str, Any]], bool], timeout: float = 20.0
) -> dict[str, Any]:
    """The next pushed message that satisfies ``pred`` (frames keep arriving at 10 Hz)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = ws.receive_json()
        if pred(msg):
            return msg
    raise AssertionError("no such message in time")


def start(c: TestClient, **body: Any) -> dict[str, Any]:
    r = c.post(
        "/api/v1/live",
        json={"participant": "P01", "response_window_s": WINDOW_S,
              "simulated_participant": {"seed": 3}, **body},
    )  # fmt: skip
    assert r.status_code == 201, r.text
    return r.json()


def test_whole_assisted_session(app_client: TestClient, store: Settings) -> None:
    c = app_client
    live = start(c)
    lid, model_id = live["id"], live["model_id"]
    assert live["mode"] == "assist" and live["state"]["phase"] == "idle"
    assert {s["name"] for s in live["model"]["skills"]} == {"wh_cow", "imitation_wave", "manding"}

    # accepting with nothing pending: a clear 409, nothing recorded
    r = cmd(c, lid, {"kind": "accept", "suggestion_id": "nope"})
    assert r.status_code == 409 and "no suggestion is pending" in r.json()["detail"]

    decided: list[int] = []
    with c.websocket_connect(f"/api/v1/live/{lid}/console") as ws:
        first = ws.receive_json()
        assert first["type"] == "state" and first["session"]["id"] == lid
        ws.send_json({"type": "command", "command_id": "trial-1", "command": {"kind": "new_trial"}})
        # the robot delivered the S^D (the skill's most frequent opener), the window counts down
        seen: list[dict[str, Any]] = []
        ack = ws_wait(ws, lambda m: seen.append(m) or m["type"] == "ack")
        assert ack["ok"], ack
        waiting = [
            m["state"] for m in seen if m["type"] == "state" and m["state"]["phase"] == "waiting"
        ]
        assert waiting, "the console was shown the response window"
        st = waiting[0]
        assert st["trial"]["history"] == [st["trial"]["sd_behavior"]]
        assert st["deadline_t"] > st["last_action"]["t_end"]
        # the simulated participant streams frames through the participant stream
        frames = ws_wait(ws, lambda m: m["type"] == "frames" and m["source"] == "participant")
        assert len(frames["frames"][0][1]) == 12 or frames["frames"][0][1] is None

        sugg = ws_wait(ws, lambda m: m["type"] == "state" and m["state"]["pending"] is not None)
        p = sugg["state"]["pending"]
        assert {"certain", "distance", "threshold", "neighbors", "alternatives"} <= set(p)
        assert p["neighbors"] and p["neighbors"][0]["session_id"]
        # accept (Enter in the console); resent with the same id: recorded once
        msg = {"type": "command", "command_id": "acc-1",
               "command": {"kind": "accept", "suggestion_id": p["suggestion_id"]}}  # fmt: skip
        ws.send_json(msg)
        a1 = ws_wait(ws, lambda m: m["type"] == "ack" and m["command_id"] == "acc-1")
        ws.send_json(msg)
        a2 = ws_wait(ws, lambda m: m["type"] == "ack" and m["command_id"] == "acc-1")
        assert a1["ok"] and a2["ok"] and a2["result"].get("repeated")
        assert a1["result"]["decision"]["id"] == a2["result"]["decision"]["id"]
        decided.append(a1["result"]["decision"]["id"])

    # the dropped console reconnects: the session and its pending suggestion are still there
    view = wait_live(c, lid, lambda v: pending(v) or v["state"]["phase"] == "idle")
    if view["state"]["phase"] == "idle":  # the accepted behavior was End: next trial
        assert cmd(c, lid, {"kind": "new_trial"}).status_code == 200
        view = wait_live(c, lid, pending)
    with c.websocket_connect(f"/api/v1/live/{lid}/console") as ws:
        again = ws.receive_json()
        assert (
            again["state"]["pending"]["suggestion_id"] == view["state"]["pending"]["suggestion_id"]
        )
        p = again["state"]["pending"]
        # override with an alternative (a number key in the console)
        alt = p["alternatives"][0]["behavior"]
        ws.send_json({"type": "command", "command_id": "alt-1",
                      "command": {"kind": "choose", "suggestion_id": p["suggestion_id"],
                                  "behavior": alt, "how": "alternative"}})  # fmt: skip
        ack = ws_wait(ws, lambda m: m["type"] == "ack" and m["command_id"] == "alt-1")
        assert ack["ok"], ack
        assert ack["result"]["decision"]["accepted"] is False
        decided.append(ack["result"]["decision"]["id"])
        # the stale suggestion cannot be decided again
        ws.send_json({"type": "command", "command_id": "stale",
                      "command": {"kind": "accept", "suggestion_id": p["suggestion_id"]}})  # fmt: skip
        stale = ws_wait(ws, lambda m: m["type"] == "ack" and m["command_id"] == "stale")
        assert not stale["ok"] and stale["status"] == 409

    # emergency stop, then resume; prompts and rewards are logged
    r = cmd(c, lid, {"kind": "stop"})
    assert r.status_code == 200 and r.json()["status"] == "stopped"
    assert wait_live(c, lid, lambda v: v["status"] == "stopped")["state"]["notice"].startswith(
        "emergency stop"
    )
    r = cmd(c, lid, {"kind": "new_trial"})
    assert r.status_code == 409 and "emergency stop" in r.json()["detail"]
    assert cmd(c, lid, {"kind": "resume"}).status_code == 200
    assert cmd(c, lid, {"kind": "prompt_level", "level": 2}).status_code == 200
    assert cmd(c, lid, {"kind": "reward", "reward": "song"}).status_code == 200

    # one more accepted suggestion, then correct it (a decision logged by mistake)
    if (
        wait_live(c, lid, lambda v: pending(v) or v["state"]["phase"] == "idle")["state"]["phase"]
        == "idle"
    ):
        assert (
            cmd(
                c, lid, {"kind": "new_trial", "skill": live["model"]["skills"][0]["id"]}
            ).status_code
            == 200
        )
    view = wait_live(c, lid, pending)
    p = view["state"]["pending"]
    r = cmd(c, lid, {"kind": "accept", "suggestion_id": p["suggestion_id"]})
    assert r.status_code == 200, r.text
    wrong = r.json()["decision"]["id"]
    decided.append(wrong)
    other = next(a["behavior"] for a in p["alternatives"])
    r = cmd(c, lid, {"kind": "correct", "decision_id": wrong, "behavior": other})
    assert r.status_code == 200, r.text
    fixed = r.json()["decision"]
    assert fixed["supersedes"] == wrong
    r = cmd(c, lid, {"kind": "correct", "decision_id": wrong, "behavior": other})
    assert r.status_code == 409  # corrected once; correct the correction instead

    score = c.get(f"/api/v1/live/{lid}").json()["state"]["score"]
    assert score["accepted"] + score["overridden"] == 3 and score["corrected"] == 1

    r = cmd(c, lid, {"kind": "end"}, command_id="end-1")
    assert r.status_code == 200, r.text
    key = r.json()["session_id"]
    assert cmd(c, lid, {"kind": "end"}, command_id="end-1").json()["session_id"] == key
    assert cmd(c, lid, {"kind": "end"}).status_code == 409  # ended: nothing more recorded

    # decisions over the API: each once, the correction superseding its decision
    ds = c.get(f"/api/v1/models/{model_id}/decisions", params={"live_session_id": lid}).json()
    assert [d["id"] for d in ds] == [*decided, fixed["id"]]
    assert ds[-1]["supersedes"] == wrong

    # the stored session: a valid bundle, no annotations, both streams and the console events
    r = c.get(f"/api/v1/sessions/{key}/bundle")
    assert r.status_code == 200
    doc = r.json()
    demo = parse_bundle(doc)
    assert "annotations" not in doc and demo.annotations is None
    assert demo.session.participant == "P01"
    assert demo.child_joints.n_frames > 100 and demo.robot_joints.n_frames > 100
    assert demo.robot_phrases, "the robot's performed phrases"
    kinds = [e.type for e in demo.events]
    assert kinds.count("trial_start") >= 1
    assert {"prompt_level", "reward", "emergency_stop", "resume", "robot_action"} <= set(kinds)
    assert len(demo.trials()) == kinds.count("trial_start")

    # the therapist's data sheet: JSON and CSV
    sheet = c.get("/api/v1/participants/P01/datasheet").json()
    assert sheet["sessions"][-1]["live_session"] == lid
    assert sum(s["trials"] for s in sheet["sessions"][-1]["skills"]) == kinds.count("trial_start")
    csv_text = c.get("/api/v1/participants/P01/datasheet", params={"format": "csv"}).text
    assert csv_text.splitlines()[0].startswith("participant,live_session,date,mode,skill,trials")
    assert f"P01,{lid}," in csv_text


def test_two_wizards(app_client: TestClient, tokens: dict[str, str], store: Settings) -> None:
    logic_only(store)
    c = app_client
    live = start(c, participant="P02", simulated_participant=None)
    lid = live["id"]
    other = auth(tokens["other"])
    r = cmd(c, lid, {"kind": "new_trial"}, headers=other)
    assert r.status_code == 409 and "held by" in r.json()["detail"]
    with c.websocket_connect(f"/api/v1/live/{lid}/console", headers=other) as ws:
        msg = ws.receive_json()
        assert msg["type"] == "error" and msg["status"] == 409
    with c.websocket_connect(f"/api/v1/live/{lid}/console") as mine:
        assert mine.receive_json()["type"] == "state"
        # an explicit takeover: the first wizard's console is told and closed
        r = c.post(f"/api/v1/live/{lid}/takeover", headers=other)
        assert r.status_code == 200 and r.json()["controller"] != live["controller"]
        told = ws_wait(mine, lambda m: m["type"] == "error")
        assert "took over" in told["detail"]
    assert cmd(c, lid, {"kind": "new_trial"}).status_code == 409
    assert cmd(c, lid, {"kind": "end"}, headers=other).status_code == 200


def test_robot_not_running_is_shown_and_the_session_still_records(
    app_client: TestClient, store: Settings
) -> None:
    logic_only(store)
    c = app_client
    live = start(c, participant="P03")
    lid = live["id"]
    assert live["state"]["robot"]["connected"] is False
    assert "not connected" in live["state"]["robot"]["detail"]
    assert cmd(c, lid, {"kind": "new_trial"}).status_code == 200
    view = wait_live(c, lid, pending)
    last = view["state"]["last_action"]
    assert last["robot_ok"] is False and "not connected" in last["robot_error"]
    r = cmd(c, lid, {"kind": "accept", "suggestion_id": view["state"]["pending"]["suggestion_id"]})
    assert r.status_code == 200  # the decision is kept although the robot could not act
    r = cmd(c, lid, {"kind": "stop"})
    assert r.status_code == 200 and "not connected" in r.json()["robot_error"]
    key = cmd(c, lid, {"kind": "end"}).json()["session_id"]
    assert c.get(f"/api/v1/sessions/{key}").status_code == 200


def test_accept_reaches_the_robot_fast(app_client: TestClient, store: Settings) -> None:
    logic_only(store)
    c = app_client
    robot = InProcessFakeRobot()
    state = c.app.state  # type: ignore[attr-defined]
    real, state.robot = state.robot, robot
    try:
        lid = start(c, participant="P04")["id"]
        assert cmd(c, lid, {"kind": "new_trial"}).status_code == 200
        assert (
            robot.performed and robot.performed[0]["n"] > 0 and "/" in robot.performed[0]["label"]
        )
        view = wait_live(c, lid, pending)
        suggested = view["state"]["pending"]["behavior"]
        # The suggested action went to the robot to prepare before the console showed it.
        assert len(robot.prepared) == (0 if suggested == "End" else 1)
        r = cmd(
            c, lid, {"kind": "accept", "suggestion_id": view["state"]["pending"]["suggestion_id"]}
        )
        assert r.status_code == 200
        view = c.get(f"/api/v1/live/{lid}").json()
        if view["state"]["trial"] is not None:  # not End: the robot was sent the behavior
            lat = view["state"]["last_action"]["latency_ms"]
            assert lat["to_command"] is not None and lat["to_command"] < 100
            assert len(robot.performed) == 2
            done = robot.performed[1]
            # ... exactly what is then performed, so the bridge can use its preparation
            assert robot.prepared[0] == {
                k: done[k] for k in ("joints", "rate_hz", "phrase", "label")
            }
        assert cmd(c, lid, {"kind": "stop"}).json()["robot_error"] is None and robot.stops == 1
        assert cmd(c, lid, {"kind": "resume"}).status_code == 200 and robot.resumes == 1
        cmd(c, lid, {"kind": "end"})
    finally:
        state.robot = real


def test_model_withdrawn_mid_session(app_client: TestClient, store: Settings) -> None:
    logic_only(store)
    from backend.db.models import ModelVersion

    c = app_client
    live = start(c, participant="P05", simulated_participant=None)
    lid, model_id = live["id"], live["model_id"]
    with session_scope(store) as db:
        db.get(ModelVersion, model_id).status = "withdrawn"
    try:
        r = cmd(c, lid, {"kind": "new_trial"})
        assert r.status_code == 200 and "withdrawn" in r.json()["notice"]
        view = c.get(f"/api/v1/live/{lid}").json()
        assert "still recording" in view["state"]["notice"]
        assert cmd(c, lid, {"kind": "prompt_level", "level": 1}).status_code == 200
        r = cmd(c, lid, {"kind": "end"})
        assert r.status_code == 200
        demo = parse_bundle(c.get(f"/api/v1/sessions/{r.json()['session_id']}/bundle").json())
        assert [e.type for e in demo.events][:2] == ["trial_start", "prompt_level"]
        r = c.post("/api/v1/live", json={"participant": "P05", "model_id": model_id})
        assert r.status_code == 422 and "withdrawn" in r.json()["detail"]
    finally:
        with session_scope(store) as db:
            db.get(ModelVersion, model_id).status = "ready"


def test_streams_and_record_mode(app_client: TestClient) -> None:
    c = app_client
    r = c.post("/api/v1/live", json={"mode": "record", "participant": "P06"})
    assert r.status_code == 201, r.text
    lid = r.json()["id"]
    with c.websocket_connect(f"/api/v1/live/{lid}/stream/wizard") as wiz:
        wiz.send_json({"type": "frame", "t": 0.5, "frame": [0.1] * 11})
        assert "12 numbers" in wiz.receive_json()["detail"]
        wiz.send_json({"type": "event", "t": 0.6, "event": "trial_start"})
        wiz.send_json(
            [
                {"type": "frame", "t": 0.6 + i / 20, "frame": [0.1 + i / 1000] * 12}
                for i in range(40)
            ]
        )
        wiz.send_json({"type": "phrase", "start": 0.7, "end": 1.4, "text": "how am i feeling"})
        wiz.send_json({"type": "event", "t": 2.0, "event": "prompt_level", "value": 3})
        wiz.send_json({"type": "event", "t": 2.5, "event": "reward", "value": "video"})
        wiz.send_json({"type": "ping"})
        assert wiz.receive_json()["type"] == "pong"
    with c.websocket_connect(f"/api/v1/live/{lid}/stream/participant") as child:
        child.send_json(
            [
                {"type": "frame", "t": 1.0 + i / 20, "frame": None if i % 10 == 0 else [0.2] * 12}
                for i in range(30)
            ]
        )
        child.send_json(
            {"type": "phrase", "start": 1.8, "end": 2.1, "text": "sad", "confidence": 0.8}
        )
        child.send_json({"type": "event", "t": 2.2, "event": "reward", "value": "game"})
        assert "only the wizard" in child.receive_json()["detail"]
    r = c.post(
        f"/api/v1/live/{lid}/stream/participant", json=[{"type": "phrase", "text": "i am sad"}]
    )
    assert r.status_code == 200 and r.json() == {"accepted": 1}
    # A batch over the limit is refused whole, on either path, and nothing of it is taken.
    too_many = [{"type": "frame", "frame": [0.2] * 12}] * (MAX_BATCH + 1)
    r = c.post(f"/api/v1/live/{lid}/stream/participant", json=too_many)
    assert r.status_code == 422 and str(MAX_BATCH) in r.text, r.text
    with c.websocket_connect(f"/api/v1/live/{lid}/stream/participant") as child:
        child.send_json(too_many)
        assert str(MAX_BATCH) in child.receive_json()["detail"]
    # 1 + 40 + 1 + 1 + 1 wizard messages taken, 30 + 1 + 1 (refused) + 1 participant ones
    wait_live(
        c,
        lid,
        lambda v: (
            v["state"]["sources"].get("wizard", {}).get("messages") == 44
            and v["state"]["sources"].get("participant", {}).get("messages") == 33
        ),
    )
    key = cmd(c, lid, {"kind": "end"}).json()["session_id"]
    demo = parse_bundle(c.get(f"/api/v1/sessions/{key}/bundle").json())
    assert demo.robot_joints.n_frames == 40 and demo.robot_joints.rate_hz == 20.0
    assert abs(demo.robot_joints.t0 - 0.6) < 1e-6
    assert [p.text for p in demo.robot_phrases] == ["how am i feeling"]
    assert sorted(p.text for p in demo.child_phrases) == ["i am sad", "sad"]
    assert int(demo.child_joints.lost.sum()) == 3
    ev = [
        (e.type, e.value)
        for e in demo.events
        if e.type in ("trial_start", "prompt_level", "reward")
    ]
    assert ev == [("trial_start", None), ("prompt_level", 3), ("reward", "video")]

    # the stored session replayed as a stand-in live participant and wizard
    lid2 = c.post("/api/v1/live", json={"mode": "record", "participant": "P06"}).json()["id"]
    for source in ("participant", "wizard"):
        r = c.post(
            f"/api/v1/live/{lid2}/replay", json={"session_id": key, "source": source, "speed": 1}
        )
        assert r.status_code == 200, r.text
    assert r.json()["frames"] == 40
    view = wait_live(
        c,
        lid2,
        lambda v: (
            v["state"]["sources"].get("participant", {}).get("messages", 0) >= 32
            and v["state"]["sources"].get("wizard", {}).get("messages", 0) >= 41
        ),
    )
    assert view["state"]["trial"] is not None  # the replayed wizard toggled a trial
    demo2 = parse_bundle(
        c.get(
            f"/api/v1/sessions/{cmd(c, lid2, {'kind': 'end'}).json()['session_id']}/bundle"
        ).json()
    )
    assert demo2.child_joints.n_frames == demo.child_joints.n_frames
    assert [p.text for p in demo2.robot_phrases] == ["how am i feeling"]


def test_record_mode_robot_says_the_wizards_phrases_while_following(
    app_client: TestClient, store: Settings
) -> None:
    logic_only(store)
    c = app_client
    robot = InProcessFakeRobot()
    state = c.app.state  # type: ignore[attr-defined]
    real, state.robot = state.robot, robot
    try:
        lid = c.post("/api/v1/live", json={"mode": "record", "participant": "P07"}).json()["id"]
        with c.websocket_connect(f"/api/v1/live/{lid}/stream/wizard") as wiz:
            wiz.send_json({"type": "event", "t": 0.2, "event": "trial_start"})
            for i in range(20):
                wiz.send_json({"type": "frame", "t": 0.3 + i / 20, "frame": [0.1 + i / 500] * 12})
                if i == 10:
                    wiz.send_json(
                        {"type": "phrase", "start": 0.4, "end": 0.8, "text": "touch your nose"}
                    )
            wiz.send_json({"type": "ping"})
            assert wiz.receive_json()["type"] == "pong"
        with c.websocket_connect(f"/api/v1/live/{lid}/stream/participant") as child:
            child.send_json({"type": "phrase", "start": 1.0, "end": 1.3, "text": "nose"})
            child.send_json({"type": "ping"})
            assert child.receive_json()["type"] == "pong"
        key = cmd(c, lid, {"kind": "end"}).json()["session_id"]
    finally:
        state.robot = real
    told = [("say", x["say"]) if "say" in x else ("follow", x["t_s"]) for x in robot.performed]
    # said once, in stream order, and the follow frames went on around it
    assert [x for x in told if x[0] == "say"] == [("say", "touch your nose")]
    at = told.index(("say", "touch your nose"))
    assert [k for k, _ in told[:at]].count("follow") == 11
    assert [k for k, _ in told[at + 1 :]].count("follow") == 9
    demo = parse_bundle(c.get(f"/api/v1/sessions/{key}/bundle").json())
    assert [(p.start, p.end, p.text) for p in demo.robot_phrases] == [(0.4, 0.8, "touch your nose")]
    assert [p.text for p in demo.child_phrases] == ["nose"]  # the child's words are not said


def test_restart_resumes_the_session(
    store: Settings, tokens: dict[str, str], app_client: TestClient
) -> None:
    logic_only(store)
    h = auth(tokens["therapist"])
    with TestClient(create_app(store), headers=h) as c:
        lid = start(c, participant="P07")["id"]
        assert cmd(c, lid, {"kind": "new_trial"}, command_id="nt-restart").status_code == 200
        before = wait_live(c, lid, pending)["state"]
    # a new process on the same store: the session, its trial and its pending suggestion
    with TestClient(create_app(store), headers=h) as c:
        after = c.get(f"/api/v1/live/{lid}").json()
        assert after["status"] == "active"
        assert after["state"]["trial"]["history"] == before["trial"]["history"]
        assert after["state"]["pending"]["suggestion_id"] == before["pending"]["suggestion_id"]
        again = cmd(c, lid, {"kind": "new_trial"}, command_id="nt-restart")
        assert again.json().get("repeated") is True  # a resent command is not run twice
        r = cmd(c, lid, {"kind": "accept", "suggestion_id": before["pending"]["suggestion_id"]})
        assert r.status_code == 200, r.text
        assert cmd(c, lid, {"kind": "end"}).status_code == 200


def test_bad_input(app_client: TestClient, tokens: dict[str, str], store: Settings) -> None:
    logic_only(store)
    c = app_client
    assert c.get("/api/v1/live/999999").status_code == 404
    r = c.post("/api/v1/live", json={"participant": "P01", "skills": [424242]})
    assert r.status_code == 422 and "not skills of model" in r.json()["detail"]
    r = c.post(
        "/api/v1/live", json={"mode": "record", "participant": "P01", "simulated_participant": {}}
    )
    assert r.status_code == 422
    r = c.post(
        "/api/v1/live", json={"participant": "P01"}, headers={"Authorization": "Bearer nope"}
    )
    assert r.status_code == 401
    with (
        pytest.raises(WebSocketDisconnect) as refused,
        c.websocket_connect("/api/v1/live/1/console", headers={"Authorization": "Bearer nope"}),
    ):
        pass
    assert refused.value.code == 1008


def test_the_loop_wakes_when_the_response_window_closes_not_a_tick_later() -> None:
    # The suggestion is asked the moment the participant has been quiet for QUIET_S (or the
    # deadline passes), not at the next 50 ms tick after it.
    from types import SimpleNamespace

    from backend.services.live import QUIET_S, TICK_S, LiveRuntime

    now = 10.0
    waiting = {
        "phase": "waiting",
        "last_action": {"t_start": 7.0, "t_end": 8.0},
        "deadline_t": 20.0,
        "response": {"first_t": 8.5, "last_t": now - QUIET_S + 0.02},
    }

    def until_due(state: dict[str, Any], status: str = "active") -> float:
        rt = SimpleNamespace(
            state=state, status=status, mode="assist", clock=lambda: now, _asked_heard_t=-1.0
        )
        rt._provisional_due = lambda: LiveRuntime._provisional_due(rt)  # type: ignore[arg-type]
        return LiveRuntime._until_due(rt)  # type: ignore[arg-type]

    assert until_due(waiting) == pytest.approx(0.021, abs=1e-6)
    assert until_due({**waiting, "response": None, "deadline_t": now + 0.01}) == pytest.approx(
        0.011, abs=1e-6
    )
    assert until_due({**waiting, "response": None}) == TICK_S  # the deadline is far
    # already due (the tick that just ran decided not to suggest) or not waiting: plain ticks
    assert until_due({**waiting, "response": {"first_t": 8.5, "last_t": 8.6}}) == TICK_S
    assert until_due({**waiting, "phase": "deciding"}) == TICK_S
    assert until_due(waiting, status="stopped") == TICK_S
    # a phrase heard after the current suggestion's state: a provisional one is due at once
    heard = {**waiting, "response": {**waiting["response"], "heard_t": 9.5}, "covers_t": 9.0}
    assert until_due(heard) == 0.0
    assert until_due({**heard, "covers_t": 9.5}) == pytest.approx(0.021, abs=1e-6)


# --------------------------------------------------------------------------- provisional suggestions


def _open_window(c: TestClient, lid: int, ws: Any, skill: int) -> dict[str, Any]:
    """Start a trial of ``skill`` and return once the robot's S^D has ended (the response
    window is open and a participant's phrase counts)."""
    ws.send_json(
        {"type": "command", "command_id": uuid.uuid4().hex,
         "command": {"kind": "new_trial", "skill": skill}}
    )  # fmt: skip
    st = ws_wait(ws, lambda m: m["type"] == "state" and m["state"]["phase"] == "waiting")["state"]
    clock = c.get(f"/api/v1/live/{lid}").json()["clock_s"]
    time.sleep(max(0.0, st["last_action"]["t_end"] - clock) + 0.1)
    return st


def _skill_id(live: dict[str, Any], name: str) -> int:
    return next(s["id"] for s in live["model"]["skills"] if s["name"] == name)


@contextmanager
def _response_window(
    c: TestClient, *, skill: str = "wh_cow", **body: Any
) -> Iterator[tuple[dict[str, Any], Any, Any]]:
    """A live session with P08 and no simulated participant (the test speaks for the child),
    its console and participant sockets open, and a trial of ``skill`` in its response window:
    yields (the session, the console socket, the participant socket)."""
    live = start(c, participant="P08", simulated_participant=None, response_window_s=10.0, **body)
    lid = live["id"]
    with (
        c.websocket_connect(f"/api/v1/live/{lid}/console") as ws,
        c.websocket_connect(f"/api/v1/live/{lid}/stream/participant") as child,
    ):
        ws.receive_json()
        _open_window(c, lid, ws, _skill_id(live, skill))
        yield live, ws, child


def _stored_phrases(store: Settings, suggestion_id: str) -> list[str]:
    from backend.db.models import SuggestionRecord

    with session_scope(store) as db:
        return list(db.get(SuggestionRecord, suggestion_id).state["phrases"])


def _suggestion_ids(store: Settings, lid: int) -> list[str]:
    from sqlalchemy import select

    from backend.db.models import SuggestionRecord

    with session_scope(store) as db:
        return list(
            db.scalars(select(SuggestionRecord.id).where(SuggestionRecord.live_session_id == lid))
        )


def test_a_phrase_yields_a_provisional_suggestion_at_once(
    app_client: TestClient, store: Settings
) -> None:
    # Issue #4: a participant's phrase in the response window -> a stored suggestion using it,
    # pushed to the console at once (not QUIET_S later); it is provisional until the response
    # is over, a second phrase supersedes it, and a late accept of the superseded one is
    # refused with nothing recorded.
    from backend.services.live import QUIET_S

    logic_only(store)
    c = app_client
    with _response_window(c) as (live, ws, child):
        lid, model_id = live["id"], live["model_id"]
        t0 = time.perf_counter()
        child.send_json({"type": "phrase", "text": "moo"})
        first = ws_wait(ws, lambda m: m["type"] == "state" and m["state"]["pending"] is not None)
        took = time.perf_counter() - t0
        st = first["state"]
        a = st["pending"]
        assert took < QUIET_S / 2, f"the first suggestion took {took * 1000:.0f} ms"
        assert st["phase"] == "waiting" and st["pending_final"] is False
        assert "moo" in _stored_phrases(store, a["suggestion_id"])
        assert a["neighbors"] and a["alternatives"]  # a whole suggestion, as a final one

        # a reconnecting console is shown the current (provisional) suggestion
        with c.websocket_connect(f"/api/v1/live/{lid}/console") as again:
            shown = again.receive_json()["state"]
            assert shown["pending"]["suggestion_id"] == a["suggestion_id"]
            assert shown["pending_final"] is False

        # the participant goes on: a new suggestion supersedes the first one
        child.send_json({"type": "phrase", "text": "cow"})
        second = ws_wait(
            ws,
            lambda m: (
                m["type"] == "state"
                and m["state"]["pending"] is not None
                and m["state"]["pending"]["suggestion_id"] != a["suggestion_id"]
            ),
        )["state"]
        b = second["pending"]
        assert second["pending_final"] is False
        assert {"moo", "cow"} <= set(_stored_phrases(store, b["suggestion_id"]))
        assert second["superseded"][-1] == {
            "suggestion_id": a["suggestion_id"],
            "behavior_name": a["behavior_name"],
            "by": b["suggestion_id"],
        }

        # the wizard's accept of what the console showed before the update: refused, clearly
        ws.send_json({"type": "command", "command_id": "late-accept",
                      "command": {"kind": "accept", "suggestion_id": a["suggestion_id"]}})  # fmt: skip
        late = ws_wait(ws, lambda m: m["type"] == "ack" and m["command_id"] == "late-accept")
        assert not late["ok"] and late["status"] == 409
        assert "updated by the participant's response" in late["detail"]
        assert "nothing was recorded" in late["detail"] and b["suggestion_id"] in late["detail"]

        # quiet for QUIET_S: the same stored suggestion becomes final (the console's view of it
        # does not change), no suggestion asked again
        final = ws_wait(ws, lambda m: m["type"] == "state" and m["state"]["pending_final"])
        assert final["state"]["phase"] == "deciding"
        assert final["state"]["pending"]["suggestion_id"] == b["suggestion_id"]
        assert final["state"]["final_at"] - second["pending_at"] >= QUIET_S - 0.05
        assert sorted(_suggestion_ids(store, lid)) == sorted(
            [a["suggestion_id"], b["suggestion_id"]]
        )

        # the accept of the current one is recorded once, against exactly that suggestion
        msg = {"type": "command", "command_id": "accept-b",
               "command": {"kind": "accept", "suggestion_id": b["suggestion_id"]}}  # fmt: skip
        ws.send_json(msg)
        ok = ws_wait(ws, lambda m: m["type"] == "ack" and m["command_id"] == "accept-b")
        ws.send_json(msg)
        rep = ws_wait(ws, lambda m: m["type"] == "ack" and m["command_id"] == "accept-b")
        assert ok["ok"] and rep["ok"] and rep["result"].get("repeated")
    ds = c.get(f"/api/v1/models/{model_id}/decisions", params={"live_session_id": lid}).json()
    assert [(d["suggestion_id"], d["accepted"]) for d in ds] == [(b["suggestion_id"], True)]
    view = c.get(f"/api/v1/live/{lid}").json()["state"]
    assert view["decisions"][-1]["final"] is True
    assert view["score"]["superseded"] == 1 and view["score"]["suggestions"] == 2
    assert cmd(c, lid, {"kind": "end"}).status_code == 200


def test_a_provisional_suggestion_can_be_decided_before_it_is_final(
    app_client: TestClient, store: Settings
) -> None:
    logic_only(store)
    c = app_client
    with _response_window(c) as (live, ws, child):
        lid, model_id = live["id"], live["model_id"]
        child.send_json({"type": "phrase", "text": "cow"})
        st = ws_wait(ws, lambda m: m["type"] == "state" and m["state"]["pending"] is not None)
        p = st["state"]["pending"]
        assert st["state"]["pending_final"] is False
    r = cmd(c, lid, {"kind": "accept", "suggestion_id": p["suggestion_id"]})
    assert r.status_code == 200, r.text
    ds = c.get(f"/api/v1/models/{model_id}/decisions", params={"live_session_id": lid}).json()
    assert [d["suggestion_id"] for d in ds] == [p["suggestion_id"]]
    view = c.get(f"/api/v1/live/{lid}").json()["state"]
    assert view["decisions"][-1]["final"] is False  # the log says it was decided early
    assert cmd(c, lid, {"kind": "end"}).status_code == 200


def test_a_childs_words_arriving_one_by_one_are_heard_as_one_utterance(
    app_client: TestClient, store: Settings
) -> None:
    # A word-level recogniser: "how", "now", "brown", "cow" 0.1 s apart are one utterance, so
    # the suggestion is asked with "how now brown cow" embedded whole (as a recording of it
    # is read offline: backend.learning.recordings.child_utterances), not with four words.
    logic_only(store)
    c = app_client
    with _response_window(c) as (live, ws, child):
        lid = live["id"]
        end = None
        for word in ("how", "now", "brown", "cow"):
            now = c.get(f"/api/v1/live/{lid}").json()["clock_s"]
            start = now - 0.1 if end is None else end + 0.1  # 0.1 s after the word before
            end = max(now, start + 0.05)
            child.send_json({"type": "phrase", "start": start, "end": end, "text": word})
            time.sleep(0.15)
        st = ws_wait(
            ws,
            lambda m: (
                m["type"] == "state"
                and m["state"]["pending"] is not None
                and "cow"
                in " ".join(_stored_phrases(store, m["state"]["pending"]["suggestion_id"]))
            ),
        )["state"]
        assert _stored_phrases(store, st["pending"]["suggestion_id"]) == ["how now brown cow"]
    key = cmd(c, lid, {"kind": "end"}).json()["session_id"]
    # the stored recording keeps what the recogniser reported; reading it joins them again
    demo = parse_bundle(c.get(f"/api/v1/sessions/{key}/bundle").json())
    assert [p.text for p in demo.child_phrases] == ["how", "now", "brown", "cow"]
    heard = [p.text for t in trial_recordings(demo) for p in t.child_phrases]
    assert heard == ["how now brown cow"]


def test_auto_accept_never_takes_a_provisional_suggestion(
    app_client: TestClient, store: Settings
) -> None:
    from backend.services.live import QUIET_S

    logic_only(store)
    c = app_client
    shown: list[dict[str, Any]] = []
    with _response_window(c, auto_accept_s=0.5) as (live, ws, child):
        lid, model_id = live["id"], live["model_id"]
        # The participant keeps talking for 4 x the auto-accept delay: each phrase gives a
        # certain suggestion, none of them final, so none is taken.
        talk_until = time.monotonic() + 2.0
        while time.monotonic() < talk_until:
            child.send_json({"type": "phrase", "text": "cow"})
            time.sleep(0.3)
            child.send_json({"type": "ping"})
            assert child.receive_json()["type"] == "pong"
        view = c.get(f"/api/v1/live/{lid}").json()["state"]
        assert view["pending"] is not None and view["pending"]["certain"]
        assert view["pending_final"] is False and view["decisions"] == []
        # quiet: final, then taken by auto-accept auto_accept_s later
        done = ws_wait(
            ws,
            lambda m: shown.append(m) or (m["type"] == "state" and bool(m["state"]["decisions"])),
        )["state"]
    finals = [
        m["state"]["pending"]["suggestion_id"]
        for m in shown
        if m["type"] == "state" and m["state"]["pending"] and m["state"]["pending_final"]
    ]
    decision = done["decisions"][-1]
    assert decision["how"] == "auto" and decision["final"] is True
    assert decision["suggestion_id"] == finals[-1]
    ds = c.get(f"/api/v1/models/{model_id}/decisions", params={"live_session_id": lid}).json()
    assert [(d["suggestion_id"], d["how"]) for d in ds] == [(finals[-1], "auto")]
    final_at = next(
        m["state"]["final_at"]
        for m in shown
        if m["type"] == "state" and m["state"]["pending_final"] and m["state"]["pending"]
    )
    assert decision["t"] - final_at >= 0.5 - 0.05  # the delay runs from when it became final
    assert final_at - view["covers_t"] >= QUIET_S - 0.3
    assert cmd(c, lid, {"kind": "end"}).status_code == 200


def test_a_gesture_ending_yields_a_provisional_suggestion() -> None:
    # The runtime tracks motion: when the hands have been still GESTURE_PAUSE_S after moving,
    # the gesture has ended and the loop is woken to ask a suggestion using it.
    import asyncio
    from types import SimpleNamespace

    from backend.services.live import GESTURE_PAUSE_S, LiveRuntime

    async def run() -> tuple[bool, dict[str, Any]]:
        rt = SimpleNamespace(
            state={"phase": "waiting", "last_action": {"t_end": 1.0}, "response": None},
            window_frames=[], _moving=[], _active_since=None, _gesture_last_t=None,
            _wake=asyncio.Event(), clock=lambda: 10.0,
        )  # fmt: skip
        rt._mark_response = lambda t, heard=False: LiveRuntime._mark_response(rt, t, heard=heard)  # type: ignore[arg-type]
        still = [0.0] * 12
        t = 2.0
        for i in range(30):  # the right hand sweeps 1 m/s for 0.5 s, then stays still
            moved = min(i, 10) * 0.05
            LiveRuntime._on_child_frame(rt, t, [moved, *still[1:]])  # type: ignore[arg-type]
            if i == 12:
                assert not rt._wake.is_set(), "no suggestion while the gesture goes on"
            t += 0.05
        return rt._wake.is_set(), rt.state["response"]

    woke, resp = asyncio.run(run())
    assert woke and resp["heard_t"] is not None
    assert resp["heard_t"] <= resp["last_t"] + 1e-9 < resp["heard_t"] + GESTURE_PAUSE_S
