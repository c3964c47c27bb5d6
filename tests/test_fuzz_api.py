"""Fuzzing: schemathesis generates requests from the app's own OpenAPI schema, for every
operation in it, and checks that none gets a server error and every response matches the
schema. In-process (ASGI) on a migrated SQLite store with 2 small simulated sessions and an
oracle model, as an admin with a bearer token.

Every operation of the schema is fuzzed (59 today, about 3,000 requests over schemathesis's
example, coverage and fuzzing phases); nothing is excluded. The operations that start jobs
(POST /api/v1/models, /api/v1/evaluations, /draft/impact) run on the 2 small sessions, with
at most 2 jobs waiting at a time (the rest get 429), so the run stays within a few minutes. The WebSocket routes are not in the OpenAPI
schema (tests/test_live.py covers them). Without a robot bridge, the robot operations and the
robot's 3D view answer 503 saying the robot (view) is not running, the documented answer of a
service whose robot is away; that is the only 5xx accepted, and only from them.
"""

from __future__ import annotations

import functools
import os
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.python.asgi import shutdown_lifespans
from schemathesis.specs.openapi.checks import response_schema_conformance
from sqlalchemy import select, update

import backend.api.main as app_module
from backend.config import Settings
from backend.db.auth_models import ApiToken, User
from backend.db.migrate import upgrade_to_head
from backend.db.session import session_scope
from backend.learning.evaluation import annotated_model, fit_distance
from backend.learning.policy import PolicyParams
from backend.services.embedding import shared_embedder
from backend.services.jobs import JobRunner
from backend.services.models import store_model
from backend.services.sessions import content_sha256, import_demonstrations
from backend.simulation import simulate_dataset
from tests.conftest import make_user

pytestmark = pytest.mark.slow
os.environ.setdefault("HF_HUB_OFFLINE", "1")
ADMIN = "fuzz-admin"
EXAMPLES = 25  # per operation, in the fuzzing phase: the whole run takes 1-2 minutes here
ROBOT_PATHS = ("/api/v1/robot/", "/robot-view")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Fuzzed:
    def __init__(self, app: Any, settings: Settings, token: str) -> None:
        self.app, self.settings, self.token = app, settings, token

    def keep_admin(self) -> None:
        """A fuzzed DELETE /auth/tokens/{id} or PATCH /users/{name} may revoke, disable or
        demote the fuzzer's own credentials: put them back so every later operation is still
        exercised as an admin rather than refused with 401/403."""
        with session_scope(self.settings) as db:
            user = db.scalar(select(User).where(User.username == ADMIN))
            assert user is not None
            if user.disabled or user.role != "admin":
                user.disabled, user.role = False, "admin"
            db.execute(update(ApiToken).where(ApiToken.user_id == user.id).values(revoked=False))


@pytest.fixture
def fuzzed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Fuzzed]:
    store = Settings(
        data_dir=tmp_path / "data",
        database_url=f"sqlite:///{tmp_path / 'fuzz.db'}",
        bridge_port=_free_port(),  # nothing listens there: the app runs without a robot
    )
    upgrade_to_head(store)
    demos = simulate_dataset(n_participants=1, n_sessions=2, random_state=2)
    model = annotated_model(demos)
    distance = fit_distance(model, embedder=shared_embedder(store.embedding_model))
    with session_scope(store) as db:
        import_demonstrations(db, demos, actor="tests")
        store_model(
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
        )
    token = make_user(store, ADMIN, "admin")
    # The job limit: at most 2 jobs waiting (the app's default is 8), so fuzzed learning and
    # evaluation requests cannot pile up CPU-bound work behind the run.
    monkeypatch.setattr(app_module, "JobRunner", functools.partial(JobRunner, max_pending=2))
    app = app_module.create_app(store)
    yield Fuzzed(app, store, token)
    shutdown_lifespans()  # the app's lifespan, which schemathesis started once for the run


@pytest.fixture
def api_schema(fuzzed: Fuzzed) -> Any:
    return schemathesis.openapi.from_asgi("/openapi.json", fuzzed.app)


schema = schemathesis.pytest.from_fixture("api_schema")


@schema.parametrize()
@settings(
    max_examples=EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
def test_no_server_errors_and_responses_match_the_schema(case: Any, fuzzed: Fuzzed) -> None:
    fuzzed.keep_admin()
    response = case.call(headers={"Authorization": f"Bearer {fuzzed.token}"})
    if response.status_code == 503 and case.path.startswith(ROBOT_PATHS):
        assert "robot" in response.text.lower(), response.text  # not connected, and says so
        case.validate_response(response, checks=[response_schema_conformance])
        return
    case.validate_response(response, checks=[not_a_server_error, response_schema_conformance])
