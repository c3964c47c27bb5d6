"""Cluster repair through the REST API: drafts, every operation, undo/redo, bad input, two
therapists on one model, save as a new version, the audit trail and the impact job."""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest
from sqlalchemy import select

from backend.config import Settings
from backend.db.models import ModelVersion
from backend.db.session import session_scope
from backend.demonstrations import Demonstration
from backend.learning.metrics import true_actions
from backend.learning.policy import PolicyParams
from backend.learning.recordings import Action, BehaviorModel, trial_recordings
from backend.services import repairs
from backend.services.models import store_model
from backend.services.sessions import content_sha256, import_demonstrations
from backend.simulation import simulate_dataset
from backend.simulation.config import SimulationConfig

M = "/api/v1/models"


def _fill(frames: np.ndarray) -> np.ndarray:
    """Interpolate lost numbers channel by channel (as learning does for action segments)."""
    out = frames.astype(np.float64).copy()
    t = np.arange(len(out))
    for j in range(out.shape[1]):
        ok = np.isfinite(out[:, j])
        out[:, j] = np.interp(t, t[ok], out[ok, j]) if ok.any() else 0.0
    return out


def oracle_model(demos: Sequence[Demonstration]) -> tuple[BehaviorModel, dict, dict]:
    """The true actions of annotated demonstrations as a model: skill and behavior from their
    labels, joints cut from the robot stream, the robot phrase that overlaps most."""
    skills = sorted({str(t["skill"]) for d in demos for t in d.annotations["trials"]})
    labels = sorted({f"{a.skill}/{a.behavior}" for d in demos for a in true_actions(d)})
    actions, skill_of, behavior_of, trial_skill = [], [], [], {}
    for d in demos:
        trials = trial_recordings(d)
        for t in d.annotations["trials"]:
            trial_skill[(d.session.id, int(t["index"]))] = skills.index(str(t["skill"]))
        for ta in true_actions(d):
            mid = 0.5 * (ta.start_s + ta.end_s)
            trial = next(t for t in reversed(trials) if t.start_s <= mid)

            def overlap(p: Any, ta: Any = ta) -> float:
                return min(p.end, ta.end_s) - max(p.start, ta.start_s)

            said = [p for p in d.robot_phrases if overlap(p) > 0]
            actions.append(
                Action(
                    session_id=d.session.id,
                    trial_index=trial.trial_index,
                    start_s=ta.start_s,
                    end_s=ta.end_s,
                    phrase=max(said, key=overlap).text if said else None,
                    joints=_fill(d.robot_joints.window(ta.start_s, ta.end_s)),
                    rate_hz=d.robot_joints.rate_hz,
                )
            )
            skill_of.append(skills.index(ta.skill))
            behavior_of.append(labels.index(ta.label))
    names_s = {str(i): s for i, s in enumerate(skills)}
    names_b = {str(i): lab.split("/", 1)[1] for i, lab in enumerate(labels)}
    model = BehaviorModel(actions, np.array(skill_of), np.array(behavior_of), trial_skill)
    return model, names_s, names_b


def store_oracle(
    settings: Settings, demos: Sequence[Demonstration], *, policy_preset: str = "default"
) -> int:
    """Import the demonstrations and store their oracle model as version 1; its id."""
    model, names_s, names_b = oracle_model(demos)
    with session_scope(settings) as db:
        import_demonstrations(db, demos, actor="tests")
        row = store_model(
            db,
            model,
            name="oracle",
            preset="default",
            learning_params={},
            session_hashes={d.session.id: content_sha256(d) for d in demos},
            distance_state={},
            warnings=[],
            timing_s={},
            actor="tests",
            skill_names=names_s,
            behavior_names=names_b,
            # as learn_model stores them
            policy_params={"params": PolicyParams(preset=policy_preset).to_dict()},
        )
        return row.id


def synthetic_model(n_actions: int, *, n_skills: int = 8, per_skill: int = 6, seed: int = 0):
    """A model of ``n_actions`` actions with random arm trajectories (no sessions behind it)."""
    rng = np.random.default_rng(seed)
    phrases = ["how am i feeling", "great job", "you do this", "touch your head", None, "wave"]
    actions, skill_of, behavior_of, trial_skill = [], [], [], {}
    for i in range(n_actions):
        s = i % n_skills
        b = s * per_skill + (i // n_skills) % per_skill
        session, trial = f"S-SYN-{i // 400:02d}", (i % 400) // 10
        trial_skill[(session, trial)] = s
        n = int(rng.integers(20, 60))
        joints = np.cumsum(rng.normal(0, 0.01, (n, 12)), axis=0) + rng.normal(0, 0.2, 12)
        actions.append(
            Action(session, trial, i * 1.5, i * 1.5 + n / 20, phrases[b % len(phrases)], joints)
        )
        skill_of.append(s)
        behavior_of.append(b)
    return BehaviorModel(actions, np.array(skill_of), np.array(behavior_of), trial_skill)


def store_synthetic(settings: Settings, n_actions: int) -> int:
    with session_scope(settings) as db:
        row = store_model(
            db,
            synthetic_model(n_actions),
            name=f"synthetic {n_actions}",
            preset="default",
            learning_params={},
            session_hashes={},
            distance_state={},
            warnings=[],
            timing_s={},
            actor="tests",
        )
        return row.id


@pytest.fixture(scope="module")
def demos() -> list[Demonstration]:
    # three skills, so the two participants share skills and each can be held out of the other
    config = SimulationConfig(skills=("emotion_happy", "imitation_wave", "manding"))
    return simulate_dataset(
        n_participants=2, n_sessions=1, n_trials=4, random_state=1, config=config
    )


@pytest.fixture
def model_id(settings: Settings, demos: list[Demonstration]) -> int:
    return store_oracle(settings, demos)


def _ok(res: Any, code: int = 200) -> dict:
    assert res.status_code == code, res.text
    return res.json() if res.content else {}


def _op(client: Any, mid: int, rev: int, op: dict, code: int = 200) -> dict:
    return _ok(client.post(f"{M}/{mid}/draft/ops", json={"revision": rev, "op": op}), code)


def _where(view: dict, action: int) -> tuple[int, int] | None:
    for s in view["skills"]:
        for b in s["behaviors"]:
            if action in b["actions"]:
                return s["id"], b["id"]
    return None


def _behaviors(view: dict) -> dict[int, dict]:
    return {b["id"]: {**b, "skill": s["id"]} for s in view["skills"] for b in s["behaviors"]}


def test_repair_operations_undo_redo_save_and_audit(
    client: Any, model_id: int, settings: Settings
) -> None:
    before = _ok(client.get(f"{M}/{model_id}"))
    view = _ok(client.post(f"{M}/{model_id}/drafts"), 201)
    assert _ok(client.post(f"{M}/{model_id}/drafts"))["draft"]["id"] == view["draft"]["id"]
    assert view["draft"] | {"revision": 0, "can_undo": False, "can_redo": False} == view["draft"]
    behaviors = _behaviors(view)
    assert len(behaviors) >= 4 and len(view["actions"]) == sum(
        b["n_actions"] for b in behaviors.values()
    )
    # a behavior with several actions, and a target behavior in another skill
    src = next(b for b in behaviors.values() if b["n_actions"] >= 3)
    dst = next(b for b in behaviors.values() if b["skill"] != src["skill"] and b["n_actions"] >= 2)
    a0, a1, a2 = src["actions"][:3]

    view = _op(client, model_id, 0, {"type": "reassign", "action": a0, "behavior": dst["id"]})
    assert _where(view, a0) == (dst["skill"], dst["id"])
    assert view["actions"][a0]["moved"] and view["changes"]["moved"] == 1
    assert view["changes"]["moved_to_other_skill"] == 1
    view = _op(client, model_id, 1, {"type": "hide", "action": a1})
    assert view["actions"][a1]["hidden"] and view["changes"]["hidden"] == 1
    view = _op(client, model_id, 2, {"type": "delete", "action": a2})
    assert _where(view, a2) is None and a2 in view["deleted_actions"]
    assert view["changes"] | {"deleted": 1} == view["changes"]
    # undo the delete, redo it, and a reload shows the same draft
    view = _ok(client.post(f"{M}/{model_id}/draft/undo", json={"revision": 3}))
    assert _where(view, a2) == (src["skill"], src["id"]) and view["draft"]["can_redo"]
    view = _ok(client.post(f"{M}/{model_id}/draft/redo", headers={"If-Match": '"4"'}))
    assert a2 in view["deleted_actions"] and view["draft"]["revision"] == 5
    reloaded = _ok(client.get(f"{M}/{model_id}/draft"))
    assert {k: reloaded[k] for k in ("skills", "actions", "changes")} == {
        k: view[k] for k in ("skills", "actions", "changes")
    }
    view = _op(
        client, model_id, 5, {"type": "rename_behavior", "behavior": src["id"], "name": " Cheer "}
    )
    assert _behaviors(view)[src["id"]]["name"] == "Cheer"
    view = _op(
        client, model_id, 6, {"type": "rename_skill", "skill": src["skill"], "name": "Greetings"}
    )
    assert next(s for s in view["skills"] if s["id"] == src["skill"])["name"] == "Greetings"
    # split two actions off dst, then merge them back; a new behavior for one action
    rest = [a for a in _behaviors(view)[dst["id"]]["actions"] if a != a0]
    view = _op(
        client, model_id, 7, {"type": "split", "behavior": dst["id"], "actions": [a0, rest[0]]}
    )
    new = _where(view, a0)[1]
    assert new not in behaviors and _where(view, rest[0])[1] == new
    view = _op(client, model_id, 8, {"type": "merge", "behaviors": [dst["id"], new]})
    assert new not in _behaviors(view) and _where(view, a0)[1] == dst["id"]
    view = _op(
        client,
        model_id,
        9,
        {"type": "reassign_new", "action": a1, "skill": dst["skill"], "name": "Odd one"},
    )
    odd = _where(view, a1)
    assert odd[0] == dst["skill"] and _behaviors(view)[odd[1]]["name"] == "Odd one"
    assert view["changes"]["merges"] == 1 and view["changes"]["splits"] == 1
    assert len(view["history"]) == 8 and all(h["applied"] for h in view["history"])

    # nothing is stored until the save
    assert _ok(client.get(f"{M}/{model_id}")) == before
    saved = _ok(
        client.post(f"{M}/{model_id}/draft/save", json={"revision": 10, "name": "fixed"}), 201
    )
    new_id = saved["version"]["id"]
    assert (
        saved["version"] | {"parent_id": model_id, "kind": "repaired", "version": 2}
        == saved["version"]
    )
    tree = _ok(client.get(f"{M}/{new_id}"))
    by_id = {
        a["id"]: (s["id"], b["id"], a)
        for s in tree["skills"]
        for b in s["behaviors"]
        for a in b["actions"]
    }
    assert by_id[a0][:2] == (dst["skill"], dst["id"])
    assert by_id[a1][2]["hidden"] and by_id[a1][1] == odd[1]
    assert by_id[a2][2]["deleted"]
    assert next(s for s in tree["skills"] if s["id"] == src["skill"])["name"] == "Greetings"
    with session_scope(settings) as db:
        old_row, new_row = repairs.get_version(db, model_id), repairs.get_version(db, new_id)
        assert new_row.policy_params == old_row.policy_params and new_row.policy_params["params"]
    # the draft is closed; its base is unchanged; the new version becomes the console's
    assert client.get(f"{M}/{model_id}/draft").status_code == 409
    assert _ok(client.get(f"{M}/{model_id}")) == before
    assert client.post(f"{M}/{new_id}/activate").status_code == 204
    assert next(m for m in _ok(client.get(M)) if m["id"] == new_id)["active"]

    trail = _ok(client.get(f"{M}/{new_id}/audit"))
    actions = [e["action"] for e in trail]
    for expected in (
        "repair.start",
        "repair.reassign",
        "repair.hide",
        "repair.delete",
        "repair.undo",
        "repair.redo",
        "repair.merge",
        "repair.split",
        "repair.save",
        "model.repaired",
        "model.activate",
    ):
        assert expected in actions, expected
    assert {e["actor"] for e in trail if e["action"].startswith("repair.")} == {"test-admin"}
    assert trail[0]["at"] >= trail[-1]["at"]


def test_learning_with_a_bad_parameter_is_refused_by_name(client: Any) -> None:
    before = _ok(client.get(M))
    for params, words in (
        ({"settle_trials": "False"}, "settle_trials must be true or false, got 'False'"),
        ({"n_skills": "12"}, "n_skills must be an integer"),
        ({"cut": 3}, "unknown learning parameters: cut"),
        ({"skill_cut": "threshold"}, "skill_cut='threshold' needs skill_threshold"),
    ):
        res = client.post(M, json={"params": params})
        assert res.status_code == 422, res.text
        assert words in str(res.json()["detail"]), res.text
    assert _ok(client.get(M)) == before  # no job ran, no model was stored


def test_bad_input_is_refused_and_changes_nothing(client: Any, model_id: int) -> None:
    before = _ok(client.get(f"{M}/{model_id}"))
    # no draft yet
    assert client.get(f"{M}/{model_id}/draft").status_code == 404
    assert client.post(f"{M}/99999/drafts").status_code == 404
    view = _ok(client.post(f"{M}/{model_id}/drafts"), 201)
    b = _behaviors(view)
    first, second = list(b)[:2]
    a = b[first]["actions"][0]
    bad = [
        ({"type": "reassign", "action": a, "behavior": 9999}, 404, "no behavior 9999"),
        ({"type": "reassign", "action": 99999, "behavior": first}, 404, "no action 99999"),
        ({"type": "reassign", "action": a, "behavior": first}, 422, "already in"),
        ({"type": "reassign_new", "action": a, "skill": 999}, 404, "no skill 999"),
        ({"type": "restore", "action": a}, 409, "not deleted"),
        ({"type": "hide", "action": a, "hidden": False}, 409, "already shown"),
        ({"type": "merge", "behaviors": [first, first]}, 422, "itself"),
        ({"type": "merge", "behaviors": [first, 4242]}, 404, "no behavior 4242"),
        ({"type": "split", "behavior": first, "actions": b[first]["actions"]}, 422, "at least one"),
        ({"type": "split", "behavior": first, "actions": [b[second]["actions"][0]]}, 422, "not in"),
        ({"type": "rename_skill", "skill": 0, "name": ""}, 422, ""),
        ({"type": "rename_behavior", "behavior": first, "name": "   "}, 422, "blank"),
        ({"type": "explode", "action": a}, 422, ""),
    ]
    for op, code, words in bad:
        res = client.post(f"{M}/{model_id}/draft/ops", json={"revision": 0, "op": op})
        assert res.status_code == code, (op, res.text)
        assert words in str(res.json()["detail"]), (op, res.text)
    assert client.post(f"{M}/{model_id}/draft/undo", json={"revision": 0}).json()["detail"] == (
        "there is nothing to undo"
    )
    assert client.post(f"{M}/{model_id}/draft/redo", json={"revision": 0}).status_code == 409
    assert client.post(f"{M}/{model_id}/draft/save", json={"revision": 0}).status_code == 422
    # a revision is required, and If-Match must be a number
    assert client.post(f"{M}/{model_id}/draft/ops", json={"op": bad[0][0]}).status_code == 428
    res = client.post(f"{M}/{model_id}/draft/undo", headers={"If-Match": "soon"})
    assert res.status_code == 422
    # delete twice: the second is refused, the first stays
    _op(client, model_id, 0, {"type": "delete", "action": a})
    res = client.post(
        f"{M}/{model_id}/draft/ops", json={"revision": 1, "op": {"type": "delete", "action": a}}
    )
    assert res.status_code == 409 and "already deleted" in res.json()["detail"]
    res = client.post(
        f"{M}/{model_id}/draft/ops",
        json={"revision": 1, "op": {"type": "reassign", "action": a, "behavior": second}},
    )
    assert res.status_code == 409 and "restore it" in res.json()["detail"]
    view = _ok(client.get(f"{M}/{model_id}/draft"))
    assert view["draft"]["revision"] == 1 and view["draft"]["n_ops"] == 1
    assert _ok(client.get(f"{M}/{model_id}")) == before
    # discard: the stored model is unchanged and a new draft starts clean
    assert client.delete(f"{M}/{model_id}/draft", headers={"If-Match": "0"}).status_code == 409
    assert client.delete(f"{M}/{model_id}/draft", headers={"If-Match": "1"}).status_code == 204
    assert _ok(client.post(f"{M}/{model_id}/drafts"), 201)["changes"]["operations"] == 0
    assert _ok(client.get(f"{M}/{model_id}")) == before


def test_two_therapists_on_one_model(client: Any, model_id: int) -> None:
    view = _ok(client.post(f"{M}/{model_id}/drafts"), 201)
    b = _behaviors(view)
    first = next(x for x in b if b[x]["n_actions"] >= 2)
    second = next(x for x in b if x != first)
    a, c = b[first]["actions"][:2]
    # both load revision 0 of the shared draft; the second change on revision 0 is refused
    _op(client, model_id, 0, {"type": "hide", "action": a})
    res = client.post(
        f"{M}/{model_id}/draft/ops", json={"revision": 0, "op": {"type": "delete", "action": c}}
    )
    assert res.status_code == 409 and "reload" in res.json()["detail"]
    assert client.post(f"{M}/{model_id}/draft/save", json={"revision": 0}).status_code == 409
    # therapist A saves version 2
    v2 = _ok(client.post(f"{M}/{model_id}/draft/save", json={"revision": 1}), 201)["version"]
    # therapist B had another draft of version 1 open in another window: it is refused...
    view = _ok(client.post(f"{M}/{model_id}/drafts"), 201)
    assert view["draft"]["stale"] and view["draft"]["newer_version"]["id"] == v2["id"]
    _op(client, model_id, 0, {"type": "reassign", "action": c, "behavior": second})
    _op(client, model_id, 1, {"type": "hide", "action": a})  # A hid it already: skipped on re-base
    res = client.post(f"{M}/{model_id}/draft/save", json={"revision": 2})
    assert res.status_code == 409 and "newer version 2" in res.json()["detail"]
    assert "draft is kept" in res.json()["detail"]
    # ...nothing is lost: the draft is still open, and re-basing carries the move onto v2
    assert _ok(client.get(f"{M}/{model_id}/draft"))["draft"]["n_ops"] == 2
    # a draft with changes on v2 blocks the re-base; an empty one (someone only looked) does not
    _ok(client.post(f"{M}/{v2['id']}/drafts"), 201)
    _op(client, v2["id"], 0, {"type": "delete", "action": c})
    res = client.post(f"{M}/{model_id}/draft/rebase", json={"revision": 2})
    assert res.status_code == 409 and "open draft with changes" in res.json()["detail"]
    assert client.delete(f"{M}/{v2['id']}/draft").status_code == 204
    _ok(client.post(f"{M}/{v2['id']}/drafts"), 201)
    rebased = _ok(client.post(f"{M}/{model_id}/draft/rebase", json={"revision": 2}))
    assert rebased["draft"]["base_version_id"] == v2["id"] and rebased["draft"]["n_ops"] == 1
    assert [s["op"]["type"] for s in rebased["skipped"]] == ["hide"]
    assert _where(rebased, c)[1] == second and rebased["actions"][a]["hidden"]
    v3 = _ok(client.post(f"{M}/{v2['id']}/draft/save", json={"revision": 0}), 201)["version"]
    assert (v3["version"], v3["parent_id"]) == (3, v2["id"])


def test_apply_ops_is_a_pure_replay(settings: Settings, model_id: int) -> None:
    with session_scope(settings) as db:
        base = repairs.load_base(db, model_id)
    b0 = int(base.behavior[0])
    other = int(next(b for b in base.behavior if b != b0))
    ops = [
        {"op": {"type": "reassign", "action": 0, "behavior": other}},
        {"op": {"type": "split", "behavior": other, "actions": [0]}},
        {"op": {"type": "hide", "action": 1, "hidden": True}},
    ]
    s1, s2 = repairs.apply_ops(base, ops), repairs.apply_ops(base, ops)
    assert np.array_equal(s1.behavior, s2.behavior) and s1.behavior_names == s2.behavior_names
    assert s1.behavior[0] == s1.next_behavior - 1 and s1.hidden[1]
    assert base.behavior[0] == b0 and not base.hidden[1]  # the base arrays are never edited


@pytest.mark.parametrize("settings", ["sqlite"], indirect=True)
def test_large_model_draft_stays_fast(settings: Settings) -> None:
    mid = store_synthetic(settings, 4000)
    from fastapi.testclient import TestClient

    from backend.api.main import create_app
    from tests.conftest import make_user

    token = make_user(settings, "test-therapist", "therapist")
    with TestClient(create_app(settings), headers={"Authorization": f"Bearer {token}"}) as c:
        t0 = time.perf_counter()
        view = _ok(c.post(f"{M}/{mid}/drafts"), 201)
        t_start = time.perf_counter() - t0
        t0 = time.perf_counter()
        view = _op(
            c,
            mid,
            0,
            {"type": "reassign", "action": 5, "behavior": view["skills"][0]["behaviors"][0]["id"]},
        )
        t_op = time.perf_counter() - t0
        print(f"4000 actions: start draft {t_start:.3f}s, one op {t_op:.3f}s")
        assert len(view["actions"]) == 4000 and view["changes"]["moved"] == 1
        # the audit trail names the logged-in therapist
        assert _ok(c.get(f"{M}/{mid}/audit"))[0]["actor"] == "test-therapist"


@pytest.mark.parametrize("settings", ["sqlite"], indirect=True)
def test_impact_before_and_after(
    client: Any, settings: Settings, demos: list[Demonstration]
) -> None:
    # the paper's policy (fixed modality weights) keeps this test quick
    model_id = store_oracle(settings, demos, policy_preset="paper")
    view = _ok(client.post(f"{M}/{model_id}/drafts"), 201)
    assert _ok(client.get(f"{M}/{model_id}/draft/impact"))["status"] == "not_measured"

    def measure(revision: int) -> dict:
        job = _ok(client.post(f"{M}/{model_id}/draft/impact"), 202)
        for _ in range(600):
            state = _ok(client.get(f"/api/v1/jobs/{job['job_id']}"))
            if state["status"] in ("succeeded", "failed"):
                break
            time.sleep(0.1)
        assert state["status"] == "succeeded", state
        got = _ok(client.get(f"{M}/{model_id}/draft/impact"))
        assert got["status"] == "succeeded" and got["result"]["revision"] == revision
        return got["result"]

    # with no repair the raw and the repaired policy are the same policy
    same = measure(0)
    print("first impact", same["seconds"])
    assert same["clusters"]["before"] == same["clusters"]["after"]
    assert same["clusters"]["before"]["all"]["n"] > 0
    assert same["clusters"]["before"]["all"]["accuracy"] > 0
    assert same["annotations"]["before"] == same["annotations"]["after"]
    # merge two behaviors of one skill: the repaired truth changes, both are scored on it
    b = _behaviors(view)
    pair = next(
        (x, y)
        for x in b.values()
        for y in b.values()
        if x["id"] < y["id"] and x["skill"] == y["skill"]
    )
    _op(client, model_id, 0, {"type": "merge", "behaviors": [pair[0]["id"], pair[1]["id"]]})
    after = measure(1)
    assert after["changes"]["moved"] == pair[1]["n_actions"]
    assert after["clusters"]["after"]["all"]["n"] == same["clusters"]["after"]["all"]["n"]
    print("impact", after["clusters"], after["annotations"], after["seconds"])


def test_two_saves_at_once_make_one_version(settings: Settings, model_id: int) -> None:
    with session_scope(settings) as db:
        repairs.start_draft(db, model_id, actor="a")
        base = repairs.load_base(db, model_id)
        op = repairs.parse_op({"type": "delete", "action": int(np.flatnonzero(~base.deleted)[0])})
        repairs.apply_draft_op(db, model_id, op, revision=0, actor="a")
    barrier = threading.Barrier(2)
    outcome: list[str] = []

    def save(who: str) -> None:
        try:
            with session_scope(settings) as db:
                barrier.wait()
                repairs.save_draft(db, model_id, revision=1, actor=who)
            outcome.append("saved")
        except repairs.RepairConflictError:
            outcome.append("refused")

    threads = [threading.Thread(target=save, args=(w,)) for w in ("a", "b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert sorted(outcome) == ["refused", "saved"]
    with session_scope(settings) as db:
        versions = db.scalars(
            select(ModelVersion.version).where(ModelVersion.lineage_id == model_id)
        ).all()
    assert sorted(versions) == [1, 2]


def test_a_skills_map_lays_out_its_actions_and_follows_the_draft(
    client: Any, model_id: int, client_as: Any
) -> None:
    tree = _ok(client.get(f"{M}/{model_id}"))
    by_skill = {s["id"]: s for s in _ok(client.post(f"{M}/{model_id}/drafts"), 201)["skills"]}
    assert set(by_skill) == {s["id"] for s in tree["skills"]}
    src_skill, dst_skill = sorted(by_skill)[:2]
    maps = {s: _ok(client.get(f"{M}/{model_id}/skills/{s}/map")) for s in by_skill}
    behavior_of: dict[int, int] = {}
    for s, m in maps.items():
        members = {a for b in by_skill[s]["behaviors"] for a in b["actions"]}
        assert {p["action"] for p in m["points"]} == members
        xy = np.array([[p["x"], p["y"]] for p in m["points"]])
        assert np.isfinite(xy).all() and np.ptp(xy, axis=0).max() == pytest.approx(2.0, abs=1e-3)
        assert np.abs(xy.max(axis=0) + xy.min(axis=0)).max() < 1e-3  # centred
        assert 0 <= m["stress"] < 0.5 and m["median_distance"] > 0
        assert m["fit"] in ("excellent", "good", "fair", "poor")
        assert m["gesture_weight"] is None  # an oracle model was cut on no learned weights
        behavior_of |= {a: b["id"] for b in by_skill[s]["behaviors"] for a in b["actions"]}
        for p in m["points"]:  # its nearest actions, in the same skill, nearest first
            near = p["nearest"]
            assert len(near) == min(3, len(members) - 1)
            assert {n["action"] for n in near} <= members - {p["action"]}
            assert [n["distance"] for n in near] == sorted(n["distance"] for n in near)
    # The picture shows the clusters: (true) behaviors sit apart from one another.
    within, across = [], []
    for m in maps.values():
        pts = m["points"]
        for i, p in enumerate(pts):
            for q in pts[i + 1 :]:
                gap = float(np.hypot(p["x"] - q["x"], p["y"] - q["y"]))
                same = behavior_of[p["action"]] == behavior_of[q["action"]]
                (within if same else across).append(gap)
    assert np.median(within) < 0.6 * np.median(across)

    # An action moved to another skill's behavior leaves this skill's map for that one's.
    moved = by_skill[src_skill]["behaviors"][0]["actions"][0]
    target = by_skill[dst_skill]["behaviors"][0]["id"]
    _op(client, model_id, 0, {"type": "reassign", "action": moved, "behavior": target})
    src_now = _ok(client.get(f"{M}/{model_id}/skills/{src_skill}/map"))
    dst_now = _ok(client.get(f"{M}/{model_id}/skills/{dst_skill}/map"))
    assert moved not in {p["action"] for p in src_now["points"]}
    assert moved in {p["action"] for p in dst_now["points"]}
    # a therapist's reader (the read-only page) may look; unknown skills and models are 404s
    assert client_as("wizard").get(f"{M}/{model_id}/skills/{src_skill}/map").status_code == 200
    res = client.get(f"{M}/{model_id}/skills/999/map")
    assert res.status_code == 404 and "skill 999" in res.json()["detail"]
    assert client.get(f"{M}/9999/skills/0/map").status_code == 404
