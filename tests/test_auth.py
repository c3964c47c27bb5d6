"""Logging in (browser cookie), API tokens (bearer), users, and the CLI that makes them."""

from __future__ import annotations

import hashlib
import io
import json
from datetime import timedelta
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from pydantic import SecretStr
from sqlalchemy import select, update

from backend.cli import main
from backend.config import Settings
from backend.db.auth_models import ApiToken, BrowserSession, User
from backend.db.models import AuditEntry, utcnow
from backend.db.session import session_scope
from tests.conftest import make_user


def _login(c: TestClient, username: str, password: str, *, form: bool = False) -> Any:
    body = {"username": username, "password": password}
    if form:
        return c.post("/api/v1/auth/login", data=body)
    return c.post("/api/v1/auth/login", json=body)


def test_login_sets_an_httponly_strict_cookie_and_logout_ends_it(client_as) -> None:
    browser = client_as(None)
    assert browser.get("/api/v1/auth/me").status_code == 401
    r = _login(browser, "test-admin", "password-test-admin")
    assert r.status_code == 200, r.text
    assert r.json() == {"username": "test-admin", "role": "admin", "via": "session"}
    cookie = r.headers["set-cookie"]
    assert cookie.startswith("tlfd_session=")
    assert "HttpOnly" in cookie and "SameSite=strict" in cookie and "Path=/" in cookie
    assert browser.get("/api/v1/auth/me").json()["via"] == "session"
    assert browser.get("/api/v1/sessions").status_code == 200
    assert browser.post("/api/v1/auth/logout").status_code == 204
    assert browser.get("/api/v1/auth/me").status_code == 401


def test_form_login_and_the_old_cookie_is_useless_after_logout(client_as) -> None:
    browser = client_as(None)
    assert _login(browser, "test-admin", "password-test-admin", form=True).status_code == 200
    stolen = browser.cookies["tlfd_session"]
    browser.post("/api/v1/auth/logout")
    replay = TestClient(browser.app, headers={"Cookie": f"tlfd_session={stolen}"})
    assert replay.get("/api/v1/auth/me").status_code == 401


def test_wrong_password_and_unknown_user_get_the_same_401(client_as) -> None:
    browser = client_as(None)
    wrong = _login(browser, "test-admin", "not-the-password")
    nobody = _login(browser, "nobody", "not-the-password")
    assert wrong.status_code == nobody.status_code == 401
    assert wrong.json() == nobody.json() == {"detail": "wrong username or password"}
    assert "tlfd_session" not in browser.cookies
    assert _login(browser, "", "").status_code == 422


def test_passwords_are_argon2_hashes_and_tokens_sha256(client: TestClient, settings) -> None:
    r = client.post("/api/v1/auth/tokens", json={"name": "nightly export"})
    assert r.status_code == 201
    token = r.json()["token"]
    with session_scope(settings) as db:
        user = db.scalar(select(User).where(User.username == "test-admin"))
        assert user is not None
        assert user.password_hash.startswith("$argon2id$")
        assert "password-test-admin" not in user.password_hash
        row = db.get(ApiToken, r.json()["id"])
        assert row is not None
        assert row.token_hash == hashlib.sha256(token.encode()).hexdigest()
        assert token not in json.dumps([row.token_hash, row.name])


def test_a_token_is_shown_once_works_as_bearer_and_can_be_revoked(client_as) -> None:
    researcher = client_as("researcher")
    r = researcher.post("/api/v1/auth/tokens", json={"name": "script"})
    assert r.status_code == 201
    created = r.json()
    listed = researcher.get("/api/v1/auth/tokens").json()
    assert created["id"] in [t["id"] for t in listed]
    assert all("token" not in t for t in listed)  # the secret is never shown again
    script = TestClient(researcher.app, headers={"Authorization": f"Bearer {created['token']}"})
    me = script.get("/api/v1/auth/me").json()
    assert me == {"username": "test-researcher", "role": "researcher", "via": "token"}
    used = [t for t in researcher.get("/api/v1/auth/tokens").json() if t["id"] == created["id"]]
    assert used[0]["last_used_at"] is not None
    # someone else cannot revoke it (and is not told it exists); its owner can
    assert client_as("wizard").delete(f"/api/v1/auth/tokens/{created['id']}").status_code == 404
    assert script.get("/api/v1/auth/me").status_code == 200
    assert researcher.delete(f"/api/v1/auth/tokens/{created['id']}").status_code == 204
    r = script.get("/api/v1/auth/me")
    assert r.status_code == 401
    assert r.headers["www-authenticate"] == "Bearer"


def test_an_expired_session_and_a_disabled_user_are_refused(client_as, settings) -> None:
    browser = client_as(None)
    make_user(settings, "dana", "therapist")
    assert _login(browser, "dana", "password-dana").status_code == 200
    assert browser.get("/api/v1/auth/me").status_code == 200
    with session_scope(settings) as db:
        db.execute(update(BrowserSession).values(expires_at=utcnow() - timedelta(seconds=1)))
    assert browser.get("/api/v1/auth/me").status_code == 401
    assert _login(browser, "dana", "password-dana").status_code == 200
    with session_scope(settings) as db:
        db.execute(update(User).where(User.username == "dana").values(disabled=True))
    assert browser.get("/api/v1/auth/me").status_code == 401
    assert _login(browser, "dana", "password-dana").status_code == 401


def test_admin_creates_users_others_may_not(client: TestClient, client_as) -> None:
    body = {"username": "sam", "password": "long-enough-pw", "role": "wizard"}
    assert client_as("therapist").post("/api/v1/users", json=body).status_code == 403
    r = client.post("/api/v1/users", json=body)
    assert r.status_code == 201, r.text
    assert r.json()["role"] == "wizard"
    assert client.post("/api/v1/users", json=body).status_code == 409
    bad_role = {**body, "username": "kim", "role": "root"}
    assert client.post("/api/v1/users", json=bad_role).status_code == 422
    short = {**body, "username": "kim", "password": "short"}
    assert client.post("/api/v1/users", json=short).status_code == 422
    assert "sam" in [u["username"] for u in client.get("/api/v1/users").json()]
    assert _login(client_as(None), "sam", "long-enough-pw").json()["role"] == "wizard"


def test_admin_disables_and_changes_users_but_keeps_one_admin(
    client: TestClient, client_as, settings
) -> None:
    wizard = client_as("wizard")
    assert wizard.get("/api/v1/sessions").status_code == 200
    assert wizard.patch("/api/v1/users/test-wizard", json={"role": "admin"}).status_code == 403
    r = client.patch("/api/v1/users/test-wizard", json={"disabled": True})
    assert r.status_code == 200 and r.json()["disabled"] is True
    assert wizard.get("/api/v1/sessions").status_code == 401  # their token stops at once
    client.patch("/api/v1/users/test-wizard", json={"disabled": False, "role": "therapist"})
    assert wizard.get("/api/v1/auth/me").json()["role"] == "therapist"
    r = client.patch("/api/v1/users/test-wizard", json={"password": "a-new-password"})
    assert r.status_code == 200
    assert _login(client_as(None), "test-wizard", "a-new-password").status_code == 200
    assert client.patch("/api/v1/users/nobody", json={"disabled": True}).status_code == 404
    last = client.patch("/api/v1/users/test-admin", json={"role": "wizard"})
    assert last.status_code == 422 and "last admin" in last.json()["detail"]
    assert client.get("/api/v1/auth/me").json()["role"] == "admin"
    changes = client.get("/api/v1/audit", params={"target_id": "test-wizard"}).json()
    assert [e["detail"] for e in changes if e["action"] == "user.update"] == [
        {"role": "therapist", "disabled": False},
        {"disabled": True},
    ]


def test_the_audit_trail_names_the_authenticated_user(
    client_as, settings, bundle_doc: dict[str, Any]
) -> None:
    therapist = client_as("therapist")
    assert therapist.post("/api/v1/sessions", json=bundle_doc).status_code == 201
    with session_scope(settings) as db:
        entry = db.scalar(select(AuditEntry).where(AuditEntry.action == "session.import"))
        assert entry is not None
        assert entry.actor == "test-therapist"


@pytest.fixture
def data_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.delenv("DATABASE_URL", raising=False)
    return tmp_path / "data"


def test_cli_adds_users_and_prints_a_working_token_once(
    data_dir: Path, capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    args = ["--data-dir", str(data_dir)]
    assert (
        main(["users", "add", "ria", "--role", "researcher", "--password", "pw-of-ria!", *args])
        == 0
    )
    assert "created researcher 'ria'" in capsys.readouterr().out
    assert main(["users", "add", "ria", "--role", "researcher", "--password", "x" * 9, *args]) == 1
    assert "already exists" in capsys.readouterr().err
    monkeypatch.setattr("sys.stdin", io.StringIO("pw-from-stdin\n"))
    assert main(["users", "add", "tom", "--role", "therapist", *args]) == 0
    capsys.readouterr()
    assert main(["token", "create", "--user", "ria", *args]) == 0
    out = capsys.readouterr()
    token = out.out.strip()
    assert "shown once" in out.err and len(token) >= 40
    assert main(["token", "create", "--user", "nobody", *args]) == 1

    from backend.api.main import create_app

    settings = Settings(data_dir=data_dir)
    with TestClient(create_app(settings), headers={"Authorization": f"Bearer {token}"}) as c:
        assert c.get("/api/v1/auth/me").json()["username"] == "ria"
        assert _login(TestClient(c.app), "tom", "pw-from-stdin").status_code == 200


def test_the_demo_admin_gets_a_random_password_once(data_dir: Path) -> None:
    from backend.cli import ensure_local_admin
    from backend.db.migrate import upgrade_to_head
    from backend.services.users import authenticate_password

    settings = Settings(data_dir=data_dir)
    upgrade_to_head(settings)
    first = ensure_local_admin(settings)
    prefix = "log in at http://127.0.0.1:8000/login as 'admin' with password "
    assert first.startswith(prefix), first
    password = first.removeprefix(prefix).split()[0]
    again = ensure_local_admin(settings)
    assert password not in again and "shown when it was created" in again
    with session_scope(settings) as db:
        user = authenticate_password(db, "admin", password)
        assert user is not None and user.role == "admin"
    chosen = settings.model_copy(update={"admin_password": SecretStr("chosen-password")})
    assert "TLFD_ADMIN_PASSWORD" in ensure_local_admin(chosen)
    with session_scope(settings) as db:
        assert authenticate_password(db, "admin", "chosen-password") is not None
        assert authenticate_password(db, "admin", password) is None


def test_a_token_is_looked_up_once_then_answered_from_memory(
    client_as, settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    import backend.api.access as access
    from backend.services import users

    lookups: list[str] = []
    real = access.user_for_token

    def counted(db: Any, secret: str) -> Any:
        lookups.append(secret)
        return real(db, secret)

    monkeypatch.setattr(access, "user_for_token", counted)
    researcher = client_as("researcher")
    for _ in range(3):
        assert researcher.get("/api/v1/auth/me").status_code == 200
    assert len(lookups) == 1
    # What the service does not change itself (here: the table edited directly) is seen once
    # the cached answer is older than the cache's TTL.
    with session_scope(settings) as db:
        db.execute(update(ApiToken).values(revoked=True))
    later = users.TOKENS.clock() + users.TOKENS.ttl_s + 1
    monkeypatch.setattr(users.TOKENS, "clock", lambda: later)
    assert researcher.get("/api/v1/auth/me").status_code == 401
    assert len(lookups) == 2


def test_a_cached_token_is_refused_at_once_when_revoked_or_its_user_changes(
    client: TestClient, client_as
) -> None:
    researcher = client_as("researcher")
    created = researcher.post("/api/v1/auth/tokens", json={"name": "script"}).json()
    script = TestClient(researcher.app, headers={"Authorization": f"Bearer {created['token']}"})
    assert script.get("/api/v1/auth/me").status_code == 200  # now cached
    assert researcher.delete(f"/api/v1/auth/tokens/{created['id']}").status_code == 204
    assert script.get("/api/v1/auth/me").status_code == 401

    assert researcher.get("/api/v1/auth/me").json()["role"] == "researcher"  # cached
    client.patch("/api/v1/users/test-researcher", json={"role": "therapist"})
    assert researcher.get("/api/v1/auth/me").json()["role"] == "therapist"
    client.patch("/api/v1/users/test-researcher", json={"disabled": True})
    assert researcher.get("/api/v1/auth/me").status_code == 401


def test_a_lookup_that_read_the_table_before_a_revocation_committed_is_not_kept() -> None:
    from backend.services.users import Principal, TokenCache

    cache = TokenCache(ttl_s=60)
    who = Principal(id=1, username="ria", role="researcher", via="token")
    started = cache.generation  # a request starts looking the token up ...
    cache.clear()  # ... a revocation commits meanwhile ...
    cache.remember("store", "secret", who, started)  # ... and the stale answer comes back
    assert cache.lookup("store", "secret") is None
    cache.remember("store", "secret", who, cache.generation)
    assert cache.lookup("store", "secret") == who
    assert cache.lookup("another store", "secret") is None
