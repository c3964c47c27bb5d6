"""Faults: the server process is killed (SIGKILL, no clean-up of any kind) in the middle of a
large import and in the middle of a learning job. After a restart the store holds all of the
import or none of it, never part; no half model is stored; the interrupted job reads
"failed" ("interrupted") and a rerun succeeds.

The server is the real thing (``python -m backend.cli serve`` on 127.0.0.1, a free port),
on SQLite and on PostgreSQL. The kill points are found from the outside, without test hooks
in the service: the bundle is streamed by hand over a socket (so the request is known to be
half sent), and an open write transaction is seen from a second connection to the database.
"""

from __future__ import annotations

import hashlib
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from functools import cache
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import create_engine, func, select, text
from sqlalchemy.pool import NullPool

from backend.config import Settings
from backend.db.auth_models import ApiToken
from backend.db.models import Job, ModelAction, ModelVersion
from backend.db.session import session_scope
from backend.demonstrations import Demonstration, encode_bundle
from backend.services.backup import backup_tables
from backend.services.sessions import (
    content_sha256,
    delete_session,
    import_demonstrations,
    load_demonstration,
    session_ids,
)
from backend.simulation import simulate_dataset
from tests.conftest import make_user

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``tlfd serve`` in a subprocess, on the store of ``settings``; stopped by its own PID."""

    def __init__(self, settings: Settings, log: Path) -> None:
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = {k: v for k, v in os.environ.items() if not k.startswith("TLFD_")}
        env.update(
            TLFD_DATA_DIR=str(settings.data_dir),
            DATABASE_URL=settings.resolved_database_url,
            TLFD_BRIDGE_PORT=str(_free_port()),  # no robot bridge there: the app runs without
            HF_HUB_OFFLINE="1",
        )
        self._log = open(log, "ab")  # noqa: SIM115 - closed in stop()/kill()
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "backend.cli",
                "serve",
                "--host",
                "127.0.0.1",
                "--port",
                str(self.port),
            ],
            env=env,
            cwd=ROOT,
            stdout=self._log,
            stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, f"the server exited: {log.read_text()[-2000:]}"
            try:
                if httpx.get(f"{self.url}/api/v1/health", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                time.sleep(0.2)
        self.kill()
        raise AssertionError("the server did not come up in 90 s")

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=30)
        self._log.close()

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
        self.kill()


@pytest.fixture
def servers(settings: Settings, tmp_path: Path) -> Iterator[Callable[[], Server]]:
    """``servers()`` starts a server on the test's store; every one is stopped at the end."""
    started: list[Server] = []

    def start() -> Server:
        started.append(Server(settings, tmp_path / "server.log"))
        return started[-1]

    yield start
    for s in started:
        s.stop()


def counts(settings: Settings) -> dict[str, int]:
    with session_scope(settings) as db:
        return {t.name: db.scalar(select(func.count()).select_from(t)) for t in backup_tables()}


def _delta(after: dict[str, int], before: dict[str, int]) -> dict[str, int]:
    return {k: after[k] - before[k] for k in after if after[k] != before[k]}


# --------------------------------------------------------------------------- a large import


@cache
def large_session() -> tuple[Demonstration, bytes]:
    """One long simulated session (300 trials): about 19 MB of JSON, thousands of rows."""
    demo = simulate_dataset(n_participants=1, n_sessions=1, n_trials=300, random_state=11)[0]
    return demo, encode_bundle(demo)


@pytest.fixture(scope="module")
def full_import_delta(tmp_path_factory: pytest.TempPathFactory) -> dict[str, int]:
    """What an un-killed import of the large session adds, per table (on a SQLite store)."""
    from backend.db.migrate import upgrade_to_head

    tmp = tmp_path_factory.mktemp("reference")
    ref = Settings(data_dir=tmp, database_url=f"sqlite:///{tmp}/reference.db")
    upgrade_to_head(ref)
    before = counts(ref)
    with session_scope(ref) as db:
        import_demonstrations(db, [large_session()[0]], actor="tests")
    return _delta(counts(ref), before)


def _token_used_at(settings: Settings, token: str) -> Any:
    digest = hashlib.sha256(token.encode()).hexdigest()  # tokens are stored as their sha256
    with session_scope(settings) as db:
        return db.scalar(select(ApiToken.last_used_at).where(ApiToken.token_hash == digest))


def start_upload(server: Server, token: str, settings: Settings, body: bytes) -> socket.socket:
    """Send the request head of a bundle upload, and return once the server has checked the
    token (its last use is written before the handler runs): the handler is reading the body."""
    used = _token_used_at(settings, token)
    assert used is None, "needs a token not used yet (a token's first use is recorded at once)"
    sock = socket.create_connection(("127.0.0.1", server.port))
    head = (
        f"POST /api/v1/sessions HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n"
        f"Authorization: Bearer {token}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(body)}\r\n\r\n"
    )
    sock.sendall(head.encode() + body[:65536])
    deadline = time.monotonic() + 30
    while _token_used_at(settings, token) == used:
        assert time.monotonic() < deadline, "the server never authenticated the upload"
        time.sleep(0.02)
    return sock


def write_transaction_open(settings: Settings) -> bool:
    """Whether some connection holds an open transaction that has written (seen from outside)."""
    url = settings.resolved_database_url
    if url.startswith("sqlite"):
        con = sqlite3.connect(url.removeprefix("sqlite:///"), timeout=0, isolation_level=None)
        try:
            con.execute("BEGIN IMMEDIATE")  # fails at once while another writer holds the lock
            con.execute("ROLLBACK")
            return False
        except sqlite3.OperationalError as exc:
            assert "locked" in str(exc), exc
            return True
        finally:
            con.close()
    engine = create_engine(url, poolclass=NullPool)
    try:
        with engine.connect() as conn:
            n = conn.execute(
                text(
                    "SELECT count(*) FROM pg_stat_activity WHERE datname = current_database() "
                    "AND pid <> pg_backend_pid() AND backend_xid IS NOT NULL"
                )
            ).scalar()
        return bool(n)
    finally:
        engine.dispose()


def _send_all_slowly(sock: socket.socket, body: bytes, start: int) -> None:
    view = memoryview(body)
    for i in range(start, len(body), 1 << 20):
        sock.sendall(view[i : i + (1 << 20)])


def _kill_mid_body(server: Server, sock: socket.socket, body: bytes, settings: Settings) -> None:
    # Half the body, in pieces with pauses (the handler is waiting for the rest), then kill.
    view = memoryview(body)
    for i in range(65536, len(body) // 2, 1 << 20):
        sock.sendall(view[i : i + (1 << 20)])
        time.sleep(0.01)
    time.sleep(0.3)
    server.kill()


def _kill_after_body(server: Server, sock: socket.socket, body: bytes, settings: Settings) -> None:
    _send_all_slowly(sock, body, 65536)
    server.kill()


def _kill_in_transaction(
    server: Server, sock: socket.socket, body: bytes, settings: Settings
) -> None:
    _send_all_slowly(sock, body, 65536)
    deadline = time.monotonic() + 60
    while not write_transaction_open(settings):
        assert time.monotonic() < deadline, "the import never opened a write transaction"
        assert server.proc.poll() is None
        time.sleep(0.005)
    server.kill()


KILLS: dict[str, Callable[[Server, socket.socket, bytes, Settings], None]] = {
    "mid-body": _kill_mid_body,
    "after-body": _kill_after_body,
    "in-transaction": _kill_in_transaction,
}


def _forget(settings: Settings, session_key: str) -> None:
    """Delete the session if an earlier round stored it whole, so each round starts without it."""
    with session_scope(settings) as db:
        if session_key in session_ids(db):
            delete_session(db, session_key, actor="tests")


def test_an_import_killed_midway_is_all_or_nothing(
    settings: Settings, servers: Callable[[], Server], full_import_delta: dict[str, int]
) -> None:
    demo, body = large_session()
    full = full_import_delta
    assert full["sessions"] == 1 and full["events"] > 500 and full["phrases"] > 1000
    # One fresh token per upload: its first use tells that the handler has started.
    tokens = {name: make_user(settings, f"uploader-{name}", "admin") for name in KILLS}
    outcomes = {}
    server = servers()
    for name, kill in KILLS.items():
        _forget(settings, demo.session.id)
        before = counts(settings)
        sock = start_upload(server, tokens[name], settings, body)
        try:
            kill(server, sock, body, settings)
        finally:
            sock.close()
        server = servers()  # the restart (SQLite recovers its WAL here)
        killed = _delta(counts(settings), before)
        outcomes[name] = "none" if killed == {} else "all" if killed == full else killed
        assert outcomes[name] in ("none", "all"), f"killed {name}: part of the import: {killed}"
    print(f"outcome of each kill: {outcomes}")
    # Killed while the import's transaction was open (and before the body was whole): nothing.
    assert outcomes["in-transaction"] == "none" and outcomes["mid-body"] == "none", outcomes

    # The restarted server imports the same bundle completely (the un-killed reference).
    _forget(settings, demo.session.id)
    before = counts(settings)
    res = httpx.post(
        f"{server.url}/api/v1/sessions",
        content=body,
        headers={
            "Authorization": f"Bearer {tokens['mid-body']}",
            "Content-Type": "application/json",
        },
        timeout=300,
    )
    assert res.status_code == 201, res.text
    assert _delta(counts(settings), before) == full
    with session_scope(settings) as db:
        stored = load_demonstration(db, demo.session.id, include_annotations=True)
    assert content_sha256(stored) == content_sha256(demo)


# --------------------------------------------------------------------------- a learning job


def _job(server: Server, token: str, job_id: int) -> dict[str, Any]:
    res = httpx.get(
        f"{server.url}/api/v1/jobs/{job_id}",
        headers={"Authorization": f"Bearer {token}"},
        timeout=10,
    )
    assert res.status_code == 200, res.text
    return res.json()


def _learn(server: Server, token: str) -> int:
    res = httpx.post(
        f"{server.url}/api/v1/models",
        json={"name": "fault test"},
        headers={"Authorization": f"Bearer {token}"},
        timeout=30,
    )
    assert res.status_code == 202, res.text
    return res.json()["job_id"]


def test_a_learning_job_killed_midway_fails_leaves_no_model_and_reruns(
    settings: Settings, servers: Callable[[], Server]
) -> None:
    token = make_user(settings, "fault-admin", "admin")
    with session_scope(settings) as db:
        demos = simulate_dataset(n_participants=2, n_sessions=2, n_trials=9, random_state=4)
        import_demonstrations(db, demos, actor="tests")

    server = servers()
    job_id = _learn(server, token)
    deadline = time.monotonic() + 120
    while True:
        job = _job(server, token, job_id)
        assert job["status"] in ("queued", "running"), job
        if job["status"] == "running" and job["progress"] > 0:
            break
        assert time.monotonic() < deadline, f"the job never made progress: {job}"
        time.sleep(0.05)
    server.kill()

    with session_scope(settings) as db:
        assert db.scalar(select(func.count()).select_from(ModelVersion)) == 0
        assert db.scalar(select(func.count()).select_from(ModelAction)) == 0
        assert db.get(Job, job_id).status == "running"  # as the dead process left it

    server = servers()
    job = _job(server, token, job_id)
    assert job["status"] == "failed" and "interrupted" in job["error"], job

    rerun = _learn(server, token)
    deadline = time.monotonic() + 300
    while (job := _job(server, token, rerun))["status"] in ("queued", "running"):
        assert time.monotonic() < deadline, f"the rerun did not finish: {job}"
        time.sleep(0.5)
    assert job["status"] == "succeeded", job
    result = job["result"]
    with session_scope(settings) as db:
        assert list(db.scalars(select(ModelVersion.id))) == [result["model_id"]]
        n_actions = db.scalar(
            select(func.count())
            .select_from(ModelAction)
            .where(ModelAction.version_id == result["model_id"])
        )
    assert n_actions == result["n_actions"] > 0
    tree = httpx.get(
        f"{server.url}/api/v1/models/{result['model_id']}",
        headers={"Authorization": f"Bearer {token}"},
        timeout=30,
    ).json()
    assert len(tree["skills"]) == result["n_skills"]
