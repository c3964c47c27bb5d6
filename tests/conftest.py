"""Shared fixtures: a migrated store on SQLite (always) and PostgreSQL (where the test runner
started one, see scripts/test.sh), an app client, and hand-written bundles."""

from __future__ import annotations

import copy
import os
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from backend.config import Settings
from backend.db.migrate import upgrade_to_head
from backend.demonstrations import FORMAT, JOINT_CHANNELS

# The learning tests' fixtures, registered before any test module imports their helpers.
pytest_plugins = ("tests.learning_fixtures",)

os.environ.setdefault("HF_HUB_OFFLINE", "1")
# Tests start many short-lived apps: fitting the active policy at each start-up only costs CPU.
os.environ.setdefault("TLFD_WARM_POLICIES", "0")
POSTGRES_URL = os.environ.get("TLFD_TEST_POSTGRES_URL")


@pytest.fixture
def sqlite_settings(tmp_path: Path) -> Settings:
    settings = Settings(
        data_dir=tmp_path / "data", database_url=f"sqlite:///{tmp_path / 'store.db'}"
    )
    upgrade_to_head(settings)
    return settings


@pytest.fixture
def postgres_url() -> Iterator[str]:
    """A fresh, empty PostgreSQL database for one test, dropped afterwards."""
    if not POSTGRES_URL:
        pytest.skip("TLFD_TEST_POSTGRES_URL is not set (scripts/test.sh starts a server)")
    name = f"tlfd_{uuid.uuid4().hex[:12]}"
    admin = create_engine(POSTGRES_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    url = make_url(POSTGRES_URL).set(database=name).render_as_string(hide_password=False)
    try:
        yield url
    finally:
        from backend.db.session import engine_for

        engine_for(url).dispose()
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def settings(request: pytest.FixtureRequest, tmp_path: Path) -> Settings:
    """A migrated store, once on SQLite and once on PostgreSQL."""
    if request.param == "sqlite":
        return request.getfixturevalue("sqlite_settings")
    url = request.getfixturevalue("postgres_url")
    s = Settings(data_dir=tmp_path / "data", database_url=url)
    upgrade_to_head(s)
    return s


def make_user(settings: Settings, username: str, role: str) -> str:
    """Create a user (password ``password-<username>``) and return a new API token for it."""
    from backend.db.session import session_scope
    from backend.services.users import create_token, create_user

    with session_scope(settings) as db:
        user = create_user(db, username, f"password-{username}", role, actor="tests")
        _, token = create_token(db, user, "tests", actor="tests")
    return token


@pytest.fixture
def client(settings: Settings):  # type: ignore[no-untyped-def]
    """The app, authenticated as an admin (user ``test-admin``) by a bearer token."""
    from fastapi.testclient import TestClient

    from backend.api.main import create_app

    token = make_user(settings, "test-admin", "admin")
    with TestClient(create_app(settings), headers={"Authorization": f"Bearer {token}"}) as c:
        yield c


@pytest.fixture
def client_as(client, settings: Settings):  # type: ignore[no-untyped-def]
    """``client_as("wizard")``: a client of the same app as a user ``test-<role>`` with that role
    (``client_as(None)``: no credentials at all)."""
    from fastapi.testclient import TestClient

    made: dict[str | None, TestClient] = {}

    def make(role: str | None) -> TestClient:
        if role not in made:
            headers = {}
            if role is not None:
                headers["Authorization"] = f"Bearer {make_user(settings, f'test-{role}', role)}"
            made[role] = TestClient(client.app, headers=headers)
        return made[role]

    return make


def _frame(i: int, scale: float = 0.3) -> list[float | None]:
    return [round(scale * ((i * 7 + j) % 11) / 11.0 - 0.15, 4) for j in range(12)]


HAND_WRITTEN: dict[str, Any] = {
    "format": FORMAT,
    "session": {
        "id": "S-0001",
        "participant": "P03",
        "wizard": "W1",
        "recorded_at": "2026-12-01T10:00:00Z",
        "notes": "",
    },
    "joint_channels": list(JOINT_CHANNELS),
    "robot_joints": {
        "t0": 0.0,
        "rate_hz": 20.0,
        "frames": [_frame(i) for i in range(60)]
        + [None, None]
        + [[None, *_frame(3)[1:]]]
        + [_frame(i) for i in range(80)],
    },
    "child_joints": {"t0": 0.5, "rate_hz": 15.0, "frames": [_frame(i, 0.2) for i in range(90)]},
    "robot_phrases": [
        {"start": 1.20, "end": 2.35, "text": "how am i feeling", "confidence": 0.91},
        {"start": 5.5, "end": 6.1, "text": "great job"},
    ],
    "child_phrases": [{"start": 3.90, "end": 4.40, "text": "sad", "confidence": 0.80}],
    "events": [
        {"t": 0.00, "type": "trial_start"},
        {"t": 5.10, "type": "prompt_level", "value": 2},
        {"t": 5.2, "type": "wizard_note", "value": None, "by": "W1"},
        {"t": 6.0, "type": "trial_start"},
        {"t": 6.80, "type": "reward", "value": "song"},
    ],
    "annotations": {
        "trials": [
            {"index": 0, "skill": "emotion_sad", "response": "verbal"},
            {"index": 1, "skill": "manding", "response": "verbal"},
        ],
        "actions": [{"start": 1.0, "end": 3.2, "skill": "emotion_sad", "behavior": "sd"}],
    },
    "future_key": {"ignored": True},
}


@pytest.fixture
def bundle_doc() -> dict[str, Any]:
    """A hand-written bundle exercising nulls, partial nulls, unknown events, optional fields."""
    return copy.deepcopy(HAND_WRITTEN)
