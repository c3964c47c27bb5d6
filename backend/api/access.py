"""Who may call what: ONE table for the whole app, checked before any handler runs.

ADDING A ROUTE? Add a line for it to ``ACCESS`` below (method + the path template exactly as
the route declares it, e.g. ``"/api/v1/models/{model_id}/suggest"``). A route missing from the
table is refused with 403 for everyone, and tests/test_access_table.py (which walks
``app.routes``) fails until it is listed.

Roles: therapist (repairs models, manages participants), wizard (runs sessions, accepts
suggestions), researcher (reads, evaluates, exports; API tokens for scripts), admin (everything).
"""

from __future__ import annotations

from dataclasses import dataclass

import anyio
from fastapi import HTTPException, WebSocketException, status
from fastapi.routing import iter_route_contexts
from starlette.requests import HTTPConnection
from starlette.routing import Match

from backend.config import Settings
from backend.db.auth_models import ROLES
from backend.db.session import open_session
from backend.services.users import TOKENS, Principal, user_for_session, user_for_token

SESSION_COOKIE = "tlfd_session"
ADMIN, THERAPIST, WIZARD, RESEARCHER = "admin", "therapist", "wizard", "researcher"
READERS = (RESEARCHER, THERAPIST, WIZARD)


@dataclass(frozen=True)
class Access:
    """Who may call one route: nobody needs to log in (public), any logged-in user, or roles."""

    roles: frozenset[str] = frozenset()
    public: bool = False
    signed_in: bool = False

    def allows(self, role: str) -> bool:
        return self.public or self.signed_in or role == ADMIN or role in self.roles

    def describe(self) -> str:
        if self.public:
            return "public"
        if self.signed_in:
            return "any logged-in user"
        return ", ".join(sorted({*self.roles, ADMIN}))


Key = tuple[str, str]


def allow(method: str, path: str, *roles: str) -> tuple[Key, Access]:
    """One table line: these roles (admin always) may call METHOD path."""
    unknown = set(roles) - set(ROLES)
    if unknown:
        raise ValueError(f"unknown roles {sorted(unknown)} for {method} {path}")
    return (method.upper(), path), Access(roles=frozenset(roles))


def public(method: str, path: str) -> tuple[Key, Access]:
    """One table line: anyone, without credentials."""
    return (method.upper(), path), Access(public=True)


def signed_in(method: str, path: str) -> tuple[Key, Access]:
    """One table line: any logged-in user (for things about themselves)."""
    return (method.upper(), path), Access(signed_in=True)


ACCESS: dict[Key, Access] = dict(
    [
        # -- public: liveness, logging in, the console's pages (their data calls are guarded)
        public("GET", "/api/v1/health"),
        public("POST", "/api/v1/auth/login"),
        public("GET", "/"),
        public("GET", "/sessions"),
        public("GET", "/repair"),
        public("GET", "/console"),
        public("GET", "/login"),
        # -- yourself: who you are, logging out, your API tokens
        signed_in("GET", "/api/v1/auth/me"),
        signed_in("POST", "/api/v1/auth/logout"),
        signed_in("GET", "/api/v1/auth/tokens"),
        signed_in("POST", "/api/v1/auth/tokens"),
        signed_in("DELETE", "/api/v1/auth/tokens/{token_id}"),
        # -- users
        allow("GET", "/api/v1/users"),
        allow("POST", "/api/v1/users"),
        allow("PATCH", "/api/v1/users/{username}"),
        # -- sessions: everyone reads; researchers and therapists import and delete
        allow("GET", "/api/v1/sessions", *READERS),
        allow("GET", "/api/v1/sessions/{session_id}", *READERS),
        allow("GET", "/api/v1/sessions/{session_id}/bundle", *READERS),
        allow("POST", "/api/v1/sessions", RESEARCHER, THERAPIST),
        allow("DELETE", "/api/v1/sessions/{session_id}", RESEARCHER, THERAPIST),
        # -- models and jobs: everyone reads; researchers and therapists learn
        allow("GET", "/api/v1/models", *READERS),
        allow("GET", "/api/v1/models/{model_id}", *READERS),
        allow("GET", "/api/v1/models/{model_id}/actions/{action_id}", *READERS),
        allow("GET", "/api/v1/models/{model_id}/skills/{skill}/map", *READERS),
        allow("POST", "/api/v1/models", RESEARCHER, THERAPIST),
        # which version the console (live therapy) uses is the therapist's call
        allow("POST", "/api/v1/models/{model_id}/activate", THERAPIST),
        allow("GET", "/api/v1/jobs", *READERS),
        allow("GET", "/api/v1/jobs/{job_id}", *READERS),
        # -- audit trail (read only: there is no route that edits it)
        allow("GET", "/api/v1/audit", *READERS),
        # -- participants' data
        allow("GET", "/api/v1/participants", *READERS),
        allow("GET", "/api/v1/participants/{code}/export", THERAPIST, RESEARCHER),
        allow("DELETE", "/api/v1/participants/{code}", THERAPIST),
        allow("GET", "/api/v1/models/{model_id}/audit", *READERS),
        # -- repairs (/api/v1/models/{model_id}/draft...): therapist
        allow("POST", "/api/v1/models/{model_id}/drafts", THERAPIST),
        allow("GET", "/api/v1/models/{model_id}/draft", THERAPIST),
        allow("DELETE", "/api/v1/models/{model_id}/draft", THERAPIST),
        allow("POST", "/api/v1/models/{model_id}/draft/ops", THERAPIST),
        allow("POST", "/api/v1/models/{model_id}/draft/undo", THERAPIST),
        allow("POST", "/api/v1/models/{model_id}/draft/redo", THERAPIST),
        allow("POST", "/api/v1/models/{model_id}/draft/save", THERAPIST),
        allow("POST", "/api/v1/models/{model_id}/draft/rebase", THERAPIST),
        allow("POST", "/api/v1/models/{model_id}/draft/impact", THERAPIST),
        allow("GET", "/api/v1/models/{model_id}/draft/impact", THERAPIST),
        # -- suggestions, decisions, live sessions: wizard, therapist
        allow("POST", "/api/v1/models/{model_id}/suggest", WIZARD, THERAPIST),
        allow("POST", "/api/v1/models/{model_id}/decisions", WIZARD, THERAPIST),
        allow("GET", "/api/v1/models/{model_id}/decisions", WIZARD, THERAPIST),
        allow("GET", "/api/v1/models/{model_id}/online-entries", WIZARD, THERAPIST),
        allow("DELETE", "/api/v1/models/{model_id}/online-entries/{entry_id}", WIZARD, THERAPIST),
        allow(
            "GET",
            "/api/v1/models/{model_id}/behaviors/{behavior_id}/next-action",
            WIZARD,
            THERAPIST,
        ),
        # folding live teaching into a new model version changes the model: therapist
        allow("POST", "/api/v1/models/{model_id}/fold", THERAPIST),
        # live console sessions (backend/api/routes/live.py): the wizard runs them; trackers
        # and speech recognisers feed the streams with a wizard's or therapist's token
        allow("POST", "/api/v1/live", WIZARD, THERAPIST),
        allow("GET", "/api/v1/live", WIZARD, THERAPIST),
        allow("GET", "/api/v1/live/{live_id}", WIZARD, THERAPIST),
        allow("POST", "/api/v1/live/{live_id}/commands", WIZARD, THERAPIST),
        allow("POST", "/api/v1/live/{live_id}/takeover", WIZARD, THERAPIST),
        allow("POST", "/api/v1/live/{live_id}/stream/{source}", WIZARD, THERAPIST),
        allow("POST", "/api/v1/live/{live_id}/replay", WIZARD, THERAPIST),
        allow("WS", "/api/v1/live/{live_id}/stream/{source}", WIZARD, THERAPIST),
        allow("WS", "/api/v1/live/{live_id}/console", WIZARD, THERAPIST),
        allow("GET", "/api/v1/participants/{code}/datasheet", *READERS),
        # -- the robot: wizards and therapists drive it; anyone logged in may stop it (safety)
        allow("GET", "/api/v1/robot/status", *READERS),
        # the 3D view (viser on 127.0.0.1) reached through the app, behind the login
        allow("GET", "/robot-view/", *READERS),
        allow("WS", "/robot-view", *READERS),
        allow("POST", "/api/v1/robot/perform", WIZARD, THERAPIST),
        allow("POST", "/api/v1/robot/replay-trial", WIZARD, THERAPIST),
        allow("POST", "/api/v1/robot/resume", WIZARD, THERAPIST),
        signed_in("POST", "/api/v1/robot/stop"),
        # -- evaluation: researcher
        allow("POST", "/api/v1/evaluations", RESEARCHER),
    ]
)

# Routes FastAPI/Starlette serve outside the API router, which app dependencies never see:
# they must stay harmless to show to anyone (tests/test_access_table.py checks this list).
UNGUARDED_PUBLIC = frozenset(
    {"/docs", "/docs/oauth2-redirect", "/redoc", "/openapi.json", "/static"}
)


def _refuse(conn: HTTPConnection, code: int, detail: str) -> Exception:
    if conn.scope["type"] == "websocket":
        return WebSocketException(code=status.WS_1008_POLICY_VIOLATION, reason=detail)
    headers = {"WWW-Authenticate": "Bearer"} if code == status.HTTP_401_UNAUTHORIZED else None
    return HTTPException(status_code=code, detail=detail, headers=headers)


def _credentials(conn: HTTPConnection) -> tuple[str, str] | None:
    header = conn.headers.get("authorization")
    if header:
        scheme, _, value = header.partition(" ")
        return ("token", value.strip()) if scheme.lower() == "bearer" else ("invalid", "")
    cookie = conn.cookies.get(SESSION_COOKIE)
    return ("session", cookie) if cookie else None


async def authenticate(conn: HTTPConnection) -> Principal | None:
    """The caller named by a bearer token or a session cookie, or None.

    A bearer token verified in the last few seconds is answered from memory
    (:data:`~backend.services.users.TOKENS`), without a database query or a thread hop;
    session cookies are checked in the database every time.
    """
    creds = _credentials(conn)
    if creds is None or not creds[1]:
        return None
    kind, secret = creds
    settings: Settings = conn.app.state.settings
    store = settings.resolved_database_url
    if kind == "token":
        hit = TOKENS.lookup(store, secret)
        if hit is not None:
            return hit
    generation = TOKENS.generation  # before the lookup reads the database
    who = await anyio.to_thread.run_sync(_authenticate_in_db, settings, kind, secret)
    if kind == "token" and who is not None:
        TOKENS.remember(store, secret, who, generation)
    return who


def _authenticate_in_db(settings: Settings, kind: str, secret: str) -> Principal | None:
    with open_session(settings) as db:
        who = user_for_token(db, secret) if kind == "token" else user_for_session(db, secret)
        db.commit()  # a token's last_used_at
    return who


def route_template(conn: HTTPConnection) -> str | None:
    """The matched route's full path template, include_router prefixes applied (None for a
    route without a path, which no ACCESS rule matches).

    ``scope["route"]`` is the route as declared, without the prefix it was included with;
    FastAPI's public ``iter_route_contexts`` knows the full path of each inclusion.
    """
    route = conn.scope.get("route")
    # Walking the route table costs ~0.05 ms a request: a route included once keeps its answer
    # (per app, by identity: routes compare equal by path and are not hashable).
    known: dict[int, str | None] | None = getattr(conn.app.state, "route_templates", None)
    if known is None:
        known = conn.app.state.route_templates = {}
    path = known.get(id(route))
    if path is not None:
        return path
    found = [c for c in iter_route_contexts(conn.app.routes) if c.original_route is route]
    if len(found) == 1:
        known[id(route)] = found[0].path
    elif len(found) > 1:  # the same route included twice: the inclusion this request matched
        found = [c for c in found if c.matches(conn.scope)[0] == Match.FULL]
    return found[0].path if found else getattr(route, "path", conn.url.path)


async def authorize(conn: HTTPConnection) -> None:
    """App-wide dependency: look the matched route up in ACCESS, authenticate, check the role.

    ``async``: FastAPI would run a plain function on a worker thread, a hop there and back on
    every request; only a database lookup (:func:`authenticate`) leaves the event loop."""
    path = route_template(conn)
    method = "WS" if conn.scope["type"] == "websocket" else conn.scope["method"].upper()
    rule = ACCESS.get(("GET" if method == "HEAD" else method, path)) if path is not None else None
    if rule is None:
        raise _refuse(
            conn, status.HTTP_403_FORBIDDEN, f"route not in the access table: {method} {path}"
        )
    if rule.public:
        return
    who = await authenticate(conn)
    if who is None:
        raise _refuse(
            conn, status.HTTP_401_UNAUTHORIZED, "log in or send Authorization: Bearer <token>"
        )
    if not rule.allows(who.role):
        raise _refuse(
            conn,
            status.HTTP_403_FORBIDDEN,
            f"{method} {path} is for: {rule.describe()} (you are {who.username}, {who.role})",
        )
    conn.state.user = who
