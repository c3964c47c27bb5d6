"""Users, password hashing, API tokens and browser sessions. The CLI and the REST API call these.

Passwords are hashed with argon2id (argon2-cffi); API tokens and session cookies are random
(``secrets.token_urlsafe(32)``) and only their sha256 is stored, so a copy of the database
gives no way in.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from sqlalchemy import delete, event, select
from sqlalchemy.orm import Session

from backend.db.auth_models import ROLES, ApiToken, BrowserSession, User
from backend.db.models import utcnow
from backend.services.audit import record_audit

MIN_PASSWORD_LENGTH = 8
_hasher = PasswordHasher()
# Verified against when the username is unknown, so a wrong name costs as long as a wrong password.
_DUMMY_HASH = _hasher.hash(secrets.token_urlsafe(16))


class UserExistsError(ValueError):
    def __init__(self, username: str) -> None:
        super().__init__(f"user {username!r} already exists")


class UserNotFoundError(LookupError):
    def __init__(self, username: str) -> None:
        super().__init__(f"no user {username!r}")


class InvalidUserError(ValueError):
    """A bad role, username or password (too short) when creating a user."""


class TokenNotFoundError(LookupError):
    def __init__(self, token_id: int) -> None:
        super().__init__(f"no API token {token_id}")


@dataclass(frozen=True)
class Principal:
    """The authenticated caller of one request (a plain value, not a live ORM row)."""

    id: int
    username: str
    role: str
    via: str  # "session" (browser cookie) or "token" (bearer)


def _sha256(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def _aware(t: datetime) -> datetime:
    # SQLite hands back naive datetimes for timezone-aware columns; they were stored as UTC.
    return t if t.tzinfo is not None else t.replace(tzinfo=UTC)


class TokenCache:
    """Bearer tokens verified in the last ``ttl_s`` seconds, by (store, sha256 of the token).

    A script or console sends its token on every request, twice a second; looking it up costs
    a worker-thread hop and two queries each time. Only successful lookups are kept. Anything
    this service changes that can refuse a token (revoking it, disabling or re-roling its user)
    empties the cache at the change and again when that change commits; a lookup that read
    the database before the commit is not kept (``generation``). A change made behind the
    service's back (another process writing the table) is seen within ``ttl_s``.
    """

    def __init__(
        self,
        ttl_s: float,
        max_entries: int = 4096,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.ttl_s = ttl_s
        self.clock = clock
        self.max_entries = max_entries
        self._entries: dict[tuple[str, str], tuple[Principal, float]] = {}
        self._lock = threading.Lock()
        self._generation = 0

    @property
    def generation(self) -> int:
        """Read before a database lookup, passed to :meth:`remember` after it."""
        return self._generation

    def lookup(self, store: str, secret: str) -> Principal | None:
        key = (store, _sha256(secret))
        hit = self._entries.get(key)
        if hit is None:
            return None
        if hit[1] <= self.clock():
            with self._lock:
                self._entries.pop(key, None)
            return None
        return hit[0]

    def remember(self, store: str, secret: str, who: Principal, generation: int) -> None:
        with self._lock:
            if generation != self._generation:  # something changed while it was looked up
                return
            if len(self._entries) >= self.max_entries:
                self._entries.clear()
            self._entries[(store, _sha256(secret))] = (who, self.clock() + self.ttl_s)

    def clear(self) -> None:
        with self._lock:
            self._generation += 1
            self._entries.clear()


TOKENS = TokenCache(ttl_s=5.0)


def _tokens_changed(db: Session) -> None:
    """Who some token names, or whether it works, changes in ``db``'s transaction: forget
    every cached token now and once more when the change is committed."""
    TOKENS.clear()
    event.listen(db, "after_commit", lambda _session: TOKENS.clear(), once=True)


def hash_password(password: str) -> str:
    return _hasher.hash(password)


def verify_password(password_hash: str, password: str) -> bool:
    try:
        return _hasher.verify(password_hash, password)
    except (VerificationError, InvalidHashError):
        return False


# --------------------------------------------------------------------------- users


def get_user(db: Session, username: str) -> User:
    user = db.scalar(select(User).where(User.username == username))
    if user is None:
        raise UserNotFoundError(username)
    return user


def list_users(db: Session) -> list[User]:
    return list(db.scalars(select(User).order_by(User.username)))


def create_user(db: Session, username: str, password: str, role: str, *, actor: str) -> User:
    username = username.strip()
    if role not in ROLES:
        raise InvalidUserError(f"role must be one of {', '.join(ROLES)}, not {role!r}")
    if not username or len(username) > 64 or any(c.isspace() for c in username):
        raise InvalidUserError("username must be 1-64 characters without spaces")
    if len(password) < MIN_PASSWORD_LENGTH:
        raise InvalidUserError(f"password must have at least {MIN_PASSWORD_LENGTH} characters")
    if db.scalar(select(User.id).where(User.username == username)) is not None:
        raise UserExistsError(username)
    user = User(username=username, password_hash=hash_password(password), role=role)
    db.add(user)
    db.flush()
    record_audit(
        db,
        actor=actor,
        action="user.create",
        target_type="user",
        target_id=username,
        detail={"role": role},
    )
    return user


def set_password(db: Session, username: str, password: str, *, actor: str) -> User:
    if len(password) < MIN_PASSWORD_LENGTH:
        raise InvalidUserError(f"password must have at least {MIN_PASSWORD_LENGTH} characters")
    user = get_user(db, username)
    user.password_hash = hash_password(password)
    # A new password ends every browser login made with the old one.
    db.execute(delete(BrowserSession).where(BrowserSession.user_id == user.id))
    record_audit(db, actor=actor, action="user.password", target_type="user", target_id=username)
    return user


def update_user(
    db: Session,
    username: str,
    *,
    role: str | None = None,
    disabled: bool | None = None,
    password: str | None = None,
    actor: str,
) -> User:
    """Change a user's role, lock them out (``disabled``: their logins and tokens stop working at
    once) or set a new password. The last enabled admin cannot be demoted or disabled."""
    user = get_user(db, username)
    if role is not None and role not in ROLES:
        raise InvalidUserError(f"role must be one of {', '.join(ROLES)}, not {role!r}")
    losing_admin = (
        user.role == "admin"
        and not user.disabled
        and ((role is not None and role != "admin") or disabled is True)
    )
    if losing_admin:
        admins = db.scalars(
            select(User.id).where(User.role == "admin", User.disabled.is_(False))
        ).all()
        if len(admins) <= 1:
            raise InvalidUserError(f"{username!r} is the last admin: make another admin first")
    changed: dict[str, object] = {}
    if role is not None and role != user.role:
        changed["role"] = role
        user.role = role
    if disabled is not None and disabled != user.disabled:
        changed["disabled"] = disabled
        user.disabled = disabled
    if password is not None:
        set_password(db, username, password, actor=actor)
    if changed:
        _tokens_changed(db)
        record_audit(
            db,
            actor=actor,
            action="user.update",
            target_type="user",
            target_id=username,
            detail=changed,
        )
    return user


def ensure_admin(
    db: Session, password: str | None, *, username: str = "admin", actor: str
) -> tuple[User, str | None]:
    """The local admin for ``tlfd demo``: created with ``password`` (or a random one, returned
    so it can be shown once); an existing admin keeps its password unless another is given."""
    user = db.scalar(select(User).where(User.username == username))
    if user is None:
        shown = password or secrets.token_urlsafe(12)
        return create_user(db, username, shown, "admin", actor=actor), shown
    if password and not verify_password(user.password_hash, password):
        set_password(db, username, password, actor=actor)
    return user, None


def authenticate_password(db: Session, username: str, password: str) -> User | None:
    user = db.scalar(select(User).where(User.username == username))
    if user is None:
        verify_password(_DUMMY_HASH, password)
        return None
    if not verify_password(user.password_hash, password) or user.disabled:
        return None
    if _hasher.check_needs_rehash(user.password_hash):
        user.password_hash = hash_password(password)
    return user


def principal(user: User, via: str) -> Principal:
    return Principal(id=user.id, username=user.username, role=user.role, via=via)


# --------------------------------------------------------------------------- API tokens


def create_token(db: Session, user: User, name: str = "", *, actor: str) -> tuple[ApiToken, str]:
    """A new bearer token: the secret is returned once and never stored."""
    secret = secrets.token_urlsafe(32)
    row = ApiToken(user_id=user.id, name=name, token_hash=_sha256(secret))
    db.add(row)
    db.flush()
    record_audit(
        db,
        actor=actor,
        action="token.create",
        target_type="user",
        target_id=user.username,
        detail={"token_id": row.id, "name": name},
    )
    return row, secret


def list_tokens(db: Session, user_id: int) -> list[ApiToken]:
    return list(
        db.scalars(select(ApiToken).where(ApiToken.user_id == user_id).order_by(ApiToken.id))
    )


def revoke_token(db: Session, token_id: int, *, owner: Principal) -> None:
    """Revoke one of the caller's tokens (an admin may revoke anyone's)."""
    row = db.get(ApiToken, token_id)
    if row is None or (row.user_id != owner.id and owner.role != "admin"):
        raise TokenNotFoundError(token_id)  # someone else's token is not even shown to exist
    row.revoked = True
    _tokens_changed(db)
    record_audit(
        db,
        actor=owner.username,
        action="token.revoke",
        target_type="user",
        target_id=row.user.username,
        detail={"token_id": token_id},
    )


def user_for_token(db: Session, secret: str) -> Principal | None:
    """The token's user, from the database (:data:`TOKENS` keeps what this found)."""
    digest = _sha256(secret)
    row = db.scalar(select(ApiToken).where(ApiToken.token_hash == digest))
    if row is None or row.revoked or row.user.disabled:
        return None
    if not hmac.compare_digest(row.token_hash, digest):
        return None
    now = utcnow()
    # Record use at most once a minute: a script polling a job should not write on every call.
    if row.last_used_at is None or now - _aware(row.last_used_at) > timedelta(minutes=1):
        row.last_used_at = now
    return principal(row.user, "token")


# --------------------------------------------------------------------------- browser sessions


def start_browser_session(db: Session, user: User, *, lifetime: timedelta) -> str:
    """A new login: returns the cookie value; the table keeps its sha256."""
    secret = secrets.token_urlsafe(32)
    now = utcnow()
    db.execute(delete(BrowserSession).where(BrowserSession.expires_at < now))
    db.add(BrowserSession(user_id=user.id, token_hash=_sha256(secret), expires_at=now + lifetime))
    record_audit(
        db, actor=user.username, action="user.login", target_type="user", target_id=user.username
    )
    return secret


def end_browser_session(db: Session, secret: str) -> None:
    db.execute(delete(BrowserSession).where(BrowserSession.token_hash == _sha256(secret)))


def user_for_session(db: Session, secret: str) -> Principal | None:
    digest = _sha256(secret)
    row = db.scalar(select(BrowserSession).where(BrowserSession.token_hash == digest))
    if row is None or not hmac.compare_digest(row.token_hash, digest):
        return None
    if _aware(row.expires_at) <= utcnow() or row.user.disabled:
        return None
    return principal(row.user, "session")
