"""Engines and sessions. One engine per database URL per process."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path
from typing import Any

import orjson
from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine.interfaces import DBAPIConnection
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import ConnectionPoolEntry

from backend.config import Settings, get_settings


class JSONText(str):
    """A JSON column's value already encoded (:func:`encode_json`): stored as it is."""


def encode_json(value: Any, *, numpy: bool = False) -> JSONText:
    """``value`` as JSON text for a JSON column, encoded by orjson: ~10x faster than json.dumps
    on a suggestion's numbers (the live path stores one per request). NaN becomes null (valid
    JSON on both engines); what orjson cannot encode goes through json.dumps as usual.
    ``numpy``: float64 arrays in ``value`` are written as nested lists."""
    try:
        return JSONText(
            orjson.dumps(value, option=orjson.OPT_SERIALIZE_NUMPY if numpy else None).decode()
        )
    except TypeError:
        if numpy:
            raise  # json.dumps cannot write arrays either
        return JSONText(json.dumps(value))


def _json_serializer(value: Any) -> str:
    # Every other JSON value is encoded exactly as SQLAlchemy's default (json.dumps) does.
    return value if isinstance(value, JSONText) else json.dumps(value)


@lru_cache(maxsize=8)
def engine_for(url: str) -> Engine:
    if url.startswith("sqlite"):
        path = url.split("///", 1)[-1]
        if path and path != ":memory:":
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            url,
            connect_args={"check_same_thread": False, "timeout": 30},
            json_serializer=_json_serializer,
        )

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn: DBAPIConnection, _record: ConnectionPoolEntry) -> None:
            cur = dbapi_conn.cursor()
            # WAL: readers don't block the writer; foreign keys so ON DELETE CASCADE works.
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.close()

        return engine
    return create_engine(
        url,
        pool_pre_ping=True,
        pool_size=10,
        max_overflow=20,
        json_serializer=_json_serializer,  # psycopg calls it for every JSON parameter
    )


@lru_cache(maxsize=8)
def _sessionmaker(url: str) -> sessionmaker[Session]:
    return sessionmaker(bind=engine_for(url), expire_on_commit=False)


def open_session(settings: Settings | None = None) -> Session:
    return _sessionmaker((settings or get_settings()).resolved_database_url)()


@contextmanager
def session_scope(settings: Settings | None = None) -> Iterator[Session]:
    """A unit of work: commits on success, rolls back on any error."""
    db = open_session(settings)
    try:
        yield db
        db.commit()
    except BaseException:
        db.rollback()
        raise
    finally:
        db.close()
