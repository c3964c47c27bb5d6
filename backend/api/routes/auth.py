"""Logging in (browser session cookie), who you are, API tokens for scripts, and users (admin)."""

from __future__ import annotations

import json
from datetime import timedelta
from typing import Any

from fastapi import APIRouter, HTTPException, Request, Response, status
from pydantic import BaseModel, Field, ValidationError

from backend.api.access import SESSION_COOKIE
from backend.api.deps import ActorDep, CurrentUserDep, DbDep, SettingsDep
from backend.api.schemas import ErrorOut
from backend.db.auth_models import ApiToken, User
from backend.services import users as service

router = APIRouter(prefix="/api/v1/auth", tags=["auth"])
users_router = APIRouter(prefix="/api/v1/users", tags=["users"])


class LoginRequest(BaseModel):
    username: str = Field(min_length=1, max_length=64)
    password: str = Field(min_length=1, max_length=1024)


class Me(BaseModel):
    username: str
    role: str
    via: str = Field(description="'session' (browser cookie) or 'token' (bearer)")


class TokenRequest(BaseModel):
    name: str = Field(default="", max_length=100, description="What the token is for.")


class TokenOut(BaseModel):
    id: int
    name: str
    created_at: str
    last_used_at: str | None
    revoked: bool


class TokenCreated(TokenOut):
    token: str = Field(description="The bearer token. Shown this once; only its hash is kept.")


class UserIn(BaseModel):
    username: str = Field(min_length=1, max_length=64)
    password: str = Field(min_length=service.MIN_PASSWORD_LENGTH, max_length=1024)
    role: str = Field(description="admin, therapist, wizard or researcher")


class UserChange(BaseModel):
    role: str | None = Field(default=None, description="admin, therapist, wizard or researcher")
    disabled: bool | None = Field(
        default=None, description="true: their logins and tokens stop working at once"
    )
    password: str | None = Field(
        default=None, min_length=service.MIN_PASSWORD_LENGTH, max_length=1024
    )


class UserOut(BaseModel):
    username: str
    role: str
    disabled: bool
    created_at: str


_LOGIN_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": LoginRequest.model_json_schema()},
            "application/x-www-form-urlencoded": {"schema": LoginRequest.model_json_schema()},
        },
    }
}
_BAD_LOGIN = "wrong username or password"


async def _login_fields(request: Request) -> LoginRequest:
    kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
    try:
        if kind == "application/json":
            raw: Any = json.loads(await request.body() or b"null")
        else:
            raw = dict(await request.form())
        return LoginRequest.model_validate(raw)
    except (ValueError, ValidationError) as exc:
        raise HTTPException(422, detail="send username and password (JSON or form)") from exc


def _token_out(row: ApiToken) -> dict[str, Any]:
    return {
        "id": row.id,
        "name": row.name,
        "created_at": row.created_at.isoformat(),
        "last_used_at": row.last_used_at.isoformat() if row.last_used_at else None,
        "revoked": row.revoked,
    }


def _user_out(user: User) -> UserOut:
    return UserOut(
        username=user.username,
        role=user.role,
        disabled=user.disabled,
        created_at=user.created_at.isoformat(),
    )


@router.post(
    "/login",
    response_model=Me,
    responses={401: {"model": ErrorOut}, 422: {"model": ErrorOut}},
    summary="Log in: sets an HttpOnly session cookie",
    openapi_extra=_LOGIN_BODY,
)
async def login(request: Request, response: Response, db: DbDep, settings: SettingsDep) -> Me:
    body = await _login_fields(request)
    user = service.authenticate_password(db, body.username, body.password)
    if user is None:
        raise HTTPException(401, detail=_BAD_LOGIN, headers={"WWW-Authenticate": "Bearer"})
    lifetime = timedelta(hours=settings.session_lifetime_hours)
    secret = service.start_browser_session(db, user, lifetime=lifetime)
    db.commit()
    response.set_cookie(
        SESSION_COOKIE,
        secret,
        max_age=int(lifetime.total_seconds()),
        httponly=True,
        samesite="strict",
        secure=settings.cookie_secure,
        path="/",
    )
    return Me(username=user.username, role=user.role, via="session")


@router.post("/logout", status_code=status.HTTP_204_NO_CONTENT, summary="End this browser's login")
def logout(request: Request, db: DbDep) -> Response:
    cookie = request.cookies.get(SESSION_COOKIE)
    if cookie:
        service.end_browser_session(db, cookie)
        db.commit()
    response = Response(status_code=status.HTTP_204_NO_CONTENT)
    response.delete_cookie(SESSION_COOKIE, path="/", httponly=True, samesite="strict")
    return response


@router.get("/me", response_model=Me, summary="Who you are logged in as")
def me(user: CurrentUserDep) -> Me:
    return Me(username=user.username, role=user.role, via=user.via)


@router.get("/tokens", response_model=list[TokenOut], summary="Your API tokens (not their values)")
def list_tokens(user: CurrentUserDep, db: DbDep) -> list[dict[str, Any]]:
    return [_token_out(t) for t in service.list_tokens(db, user.id)]


@router.post(
    "/tokens",
    status_code=status.HTTP_201_CREATED,
    response_model=TokenCreated,
    summary="Create an API token for scripts (send it as Authorization: Bearer <token>)",
)
def create_token(
    user: CurrentUserDep, actor: ActorDep, db: DbDep, body: TokenRequest | None = None
) -> dict[str, Any]:
    row, secret = service.create_token(
        db, db.get_one(User, user.id), (body or TokenRequest()).name, actor=actor
    )
    db.commit()
    return {**_token_out(row), "token": secret}


@router.delete(
    "/tokens/{token_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses={404: {"model": ErrorOut}},
    summary="Revoke one of your API tokens",
)
def revoke_token(token_id: int, user: CurrentUserDep, db: DbDep) -> Response:
    service.revoke_token(db, token_id, owner=user)
    db.commit()
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@users_router.get("", response_model=list[UserOut], summary="All users (admin)")
def list_users(db: DbDep) -> list[UserOut]:
    return [_user_out(u) for u in service.list_users(db)]


@users_router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=UserOut,
    responses={409: {"model": ErrorOut}, 422: {"model": ErrorOut}},
    summary="Create a user with one role (admin)",
)
def create_user(body: UserIn, actor: ActorDep, db: DbDep) -> UserOut:
    user = service.create_user(db, body.username, body.password, body.role, actor=actor)
    db.commit()
    return _user_out(user)


@users_router.patch(
    "/{username}",
    response_model=UserOut,
    responses={404: {"model": ErrorOut}, 422: {"model": ErrorOut}},
    summary="Change a user's role, disable them, or set a new password (admin)",
)
def update_user(username: str, body: UserChange, actor: ActorDep, db: DbDep) -> UserOut:
    user = service.update_user(
        db,
        username,
        role=body.role,
        disabled=body.disabled,
        password=body.password,
        actor=actor,
    )
    db.commit()
    return _user_out(user)
