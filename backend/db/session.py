"""Engines and sessions. One engine per database URL per process."""

from __future__ import annotations

import json
import logging
import threading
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

log = logging.getLogger(__name__)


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


class WalCheckpointer:
    """Checkpoints an SQLite store's write-ahead log from a thread of its own.

    SQLite checkpoints inside whichever commit takes the log past 1000 pages (~4 MB): in the
    web service, the suggestion request that stored about every hundredth suggestion paid
    12-20 ms for it (once 160 ms), the live path's tail. A passive checkpoint every
    ``interval_s`` keeps the log short, so the automatic one (still on, as a safety net)
    does not come due; passive, it waits for no reader and no writer. PostgreSQL needs
    none: :meth:`start` does nothing there.
    """

    def __init__(self, settings: Settings, *, interval_s: float = 1.0) -> None:
        self._url = settings.resolved_database_url
        self.interval_s = interval_s
        self.checkpoints = 0  # passive checkpoints run so far
        self.last: tuple[int, int, int] | None = None  # (busy, log pages, checkpointed pages)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> WalCheckpointer:
        if self._url.startswith("sqlite") and not self.running:
            self._stop.clear()
            self._thread = threading.Thread(
                target=self._run, name="tlfd-wal-checkpoint", daemon=True
            )
            self._thread.start()
        return self

    def checkpoint(self) -> tuple[int, int, int]:
        """One passive checkpoint now: (busy, pages in the log, pages checkpointed)."""
        with engine_for(self._url).connect() as conn:
            busy, pages, done = conn.exec_driver_sql("PRAGMA wal_checkpoint(PASSIVE)").one()
        self.last = (int(busy), int(pages), int(done))
        self.checkpoints += 1  # after ``last``: a reader seeing the count sees its result
        return self.last

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.checkpoint()
            except Exception as exc:  # the store may be briefly locked or gone; try again
                log.warning("WAL checkpoint failed: %s", exc)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None
