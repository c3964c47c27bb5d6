"""Every route of the app is in the access table, and authorization runs before any handler:
401 without credentials, 403 for a role the table does not name. Generated from app.routes, so a
new route cannot be forgotten (add it to backend/api/access.py)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from fastapi import FastAPI, WebSocket
from fastapi.routing import APIRoute, APIWebSocketRoute, RouteContext, iter_route_contexts
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from backend.api.access import ACCESS, UNGUARDED_PUBLIC, Access
from backend.db.auth_models import ROLES

NON_ADMIN = [r for r in ROLES if r != "admin"]


Route = RouteContext  # one endpoint, with its full path (include_router prefixes applied)


def api_routes(app: FastAPI) -> Iterator[tuple[str, Route]]:
    """Every (method, route) the app serves through FastAPI, included routers expanded."""
    for ctx in iter_route_contexts(app.routes):
        if isinstance(ctx.original_route, APIRoute):
            for method in sorted(ctx.methods or ()):
                yield method, ctx
        elif isinstance(ctx.original_route, APIWebSocketRoute):
            yield "WS", ctx


def url_of(route: Route) -> str:
    """The route's path with every parameter filled with 1 (valid for int and str params)."""
    url = route.path_format
    for name in route.param_convertors:
        url = url.replace("{" + name + "}", "1")
    return url


def call(c: TestClient, method: str, route: Route) -> int:
    """The status the app answers. A websocket refused by authorization is closed with 1008
    and the refusal as reason: reported here as 401 or 403 like HTTP (101 when accepted)."""
    if method != "WS":
        return c.request(method, url_of(route)).status_code
    try:
        with c.websocket_connect(url_of(route)):
            return 101
    except WebSocketDisconnect as exc:
        reason = exc.reason if isinstance(exc.reason, str) else ""
        if exc.code == 1008 and reason.startswith("log in"):
            return 401
        if exc.code == 1008 and (" is for: " in reason or "not in the access table" in reason):
            return 403
        return exc.code


def test_every_route_is_in_the_access_table(client: TestClient) -> None:
    routes = list(api_routes(client.app))
    assert len(routes) > 20  # the walk found the app's routes, not an empty list
    missing = [f"{m} {r.path}" for m, r in routes if (m, r.path) not in ACCESS]
    assert missing == [], "add these to ACCESS in backend/api/access.py"


def test_routes_outside_the_api_router_are_only_known_public_ones(client: TestClient) -> None:
    # Mounts and plain Starlette routes never run the app's dependencies: only docs and static.
    others = {
        ctx.path
        for ctx in iter_route_contexts(client.app.routes)
        if not isinstance(ctx.original_route, APIRoute | APIWebSocketRoute)
    }
    assert others <= UNGUARDED_PUBLIC, others - UNGUARDED_PUBLIC
    assert "/static" in others


def _guarded(client: TestClient) -> list[tuple[str, Route, Access]]:
    out = []
    for method, route in api_routes(client.app):
        rule = ACCESS[(method, route.path)]
        if not rule.public:
            out.append((method, route, rule))
    return out


def test_no_credentials_is_401_on_every_non_public_route(client: TestClient, client_as) -> None:
    anonymous = client_as(None)
    bogus = TestClient(client.app, headers={"Authorization": "Bearer not-a-token"})
    guarded = _guarded(client)
    assert guarded
    for method, route, _rule in guarded:
        if method == "WS":
            assert call(anonymous, method, route) == 401, route.path
            continue
        r = anonymous.request(method, url_of(route))
        assert r.status_code == 401, (method, route.path, r.text)
        assert r.headers["www-authenticate"] == "Bearer"
        assert bogus.request(method, url_of(route)).status_code == 401, (method, route.path)


def test_a_role_the_table_does_not_name_is_403(client: TestClient, client_as) -> None:
    checked = 0
    for method, route, rule in _guarded(client):
        for role in NON_ADMIN:
            if rule.allows(role):
                continue
            status = call(client_as(role), method, route)
            assert status == 403, (role, method, route.path)
            checked += 1
    assert checked > 10


def test_allowed_roles_get_past_authorization_on_reads(client: TestClient, client_as) -> None:
    # Reads only: a write would run the handler (learning, the robot) with an empty body.
    for method, route, rule in _guarded(client):
        if method != "GET":
            continue
        for role in ROLES:
            if rule.allows(role):
                status = call(client if role == "admin" else client_as(role), method, route)
                assert status not in (401, 403), (role, method, route.path, status)


def test_public_routes_need_no_credentials(client: TestClient, client_as) -> None:
    anonymous = client_as(None)
    public = [(m, r) for m, r in api_routes(client.app) if ACCESS[(m, r.path)].public]
    assert ("GET", "/api/v1/health") in {(m, r.path) for m, r in public}
    for method, route in public:
        assert call(anonymous, method, route) not in (401, 403), route.path
    for path in ("/docs", "/openapi.json", "/static/style.css", "/login"):
        assert anonymous.get(path).status_code == 200, path


def test_a_route_missing_from_the_table_is_refused_even_to_an_admin(
    client: TestClient, client_as
) -> None:
    client.app.add_api_route("/api/v1/not-listed", lambda: {"ran": True}, methods=["GET"])
    r = client.get("/api/v1/not-listed")
    assert r.status_code == 403
    assert "route not in the access table" in r.json()["detail"]
    assert client_as(None).get("/api/v1/not-listed").status_code == 403


def test_websocket_routes_are_authorized_too(
    client: TestClient, client_as, monkeypatch: pytest.MonkeyPatch
) -> None:
    async def echo(websocket: WebSocket) -> None:
        await websocket.accept()
        await websocket.send_text(websocket.state.user.username)
        await websocket.close()

    client.app.add_api_websocket_route("/api/v1/test-ws", echo)
    (route,) = [r for _, r in api_routes(client.app) if r.path == "/api/v1/test-ws"]
    monkeypatch.setitem(ACCESS, ("WS", "/api/v1/test-ws"), Access(roles=frozenset({"wizard"})))
    assert call(client_as(None), "WS", route) == 401
    assert call(client_as("researcher"), "WS", route) == 403
    assert call(client_as("wizard"), "WS", route) == 101
    with client_as("wizard").websocket_connect("/api/v1/test-ws") as ws:
        assert ws.receive_text() == "test-wizard"


def test_the_403_names_the_roles_that_may(client_as) -> None:
    r = client_as("wizard").delete("/api/v1/participants/x")
    assert r.status_code == 403
    assert "admin, therapist" in r.json()["detail"]
