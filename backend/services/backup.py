"""Backup and restore of the whole store as one archive (``tlfd.backup/1``, docs/backup-format.md).

``create_backup`` writes every table of the ORM metadata row by row (ids, hashes and times
exactly as stored) plus every session as a plain demonstration bundle, from one consistent
snapshot of the database. ``restore_backup`` loads an archive into an EMPTY database in one
transaction, keeping the ids, so model ids, lineages, drafts, suggestions, decisions and the
audit trail refer to the same things as before. Tables are found from ``Base.metadata``, so a
new table is backed up without changes here; a table in the database that the metadata does
not know is refused rather than silently left out.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import os
import re
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any

from sqlalchemy import (
    JSON,
    Boolean,
    Connection,
    DateTime,
    Float,
    Integer,
    LargeBinary,
    String,
    Table,
    func,
    inspect,
    select,
    text,
    update,
)
from sqlalchemy.orm import Session

# Every module that defines tables, so that Base.metadata holds them all.
import backend.db.auth_models
import backend.db.live_models  # noqa: F401
from backend import __version__
from backend.config import Settings
from backend.db.models import Base, TherapySession
from backend.db.session import engine_for
from backend.demonstrations import encode_bundle
from backend.services.sessions import demonstration_from_row

FORMAT = "tlfd.backup/1"
MANIFEST = "manifest.json"
_BATCH = 500
_NOT_FINITE = {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}


class BackupError(ValueError):
    """The archive cannot be written or read (not a tlfd backup, damaged, wrong schema)."""


class RestoreTargetNotEmptyError(ValueError):
    """Restore only writes into an empty database, so nothing stored is ever overwritten."""


@dataclass(frozen=True)
class BackupReport:
    path: str
    format: str
    schema_revision: str | None
    counts: dict[str, int]
    n_sessions: int
    bytes: int


def backup_tables() -> list[Table]:
    """Every table of the store, parents before children (the order restore inserts them)."""
    return list(Base.metadata.sorted_tables)


def column_kind(column: Any) -> str:
    """How a column's values are written in the archive (see docs/backup-format.md)."""
    t = column.type
    for kind, types in (
        ("binary", LargeBinary),
        ("datetime", DateTime),
        ("json", JSON),
        ("boolean", Boolean),
        ("float", Float),
        ("integer", Integer),
        ("string", String),
    ):
        if isinstance(t, types):
            return kind
    raise BackupError(f"column {column.table.name}.{column.name}: no archive encoding for {t!r}")


def _encode(kind: str, value: Any) -> Any:
    if value is None:
        return None
    if kind == "binary":
        return base64.b64encode(value).decode("ascii")
    if kind == "datetime":
        # SQLite hands back naive datetimes; the store writes UTC, so say so in the archive.
        return (value if value.tzinfo else value.replace(tzinfo=UTC)).isoformat()
    if kind == "float" and not math.isfinite(value):
        return "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")
    return value


def _decode(kind: str, value: Any) -> Any:
    if value is None:
        return None
    if kind == "binary":
        return base64.b64decode(value)
    if kind == "datetime":
        return datetime.fromisoformat(value)
    if kind == "float" and isinstance(value, str):
        return _NOT_FINITE[value]
    return value


def _schema_revision(conn: Connection) -> str | None:
    if not inspect(conn).has_table("alembic_version"):
        return None
    return conn.execute(text("SELECT version_num FROM alembic_version")).scalar()


def _check_no_unknown_tables(conn: Connection) -> None:
    known = {t.name for t in backup_tables()} | {"alembic_version"}
    unknown = sorted(set(inspect(conn).get_table_names()) - known)
    if unknown:
        raise BackupError(
            f"the database has tables this version of tlfd does not know ({', '.join(unknown)}); "
            "back it up with the tlfd version that created them"
        )


@contextmanager
def _snapshot(settings: Settings) -> Iterator[Connection]:
    """A read transaction that sees one state of the store, even while the service writes."""
    engine = engine_for(settings.resolved_database_url)
    with engine.connect() as conn:
        if engine.dialect.name == "sqlite":
            # pysqlite opens no transaction for reads; without one each SELECT sees the latest
            # commit. A deferred BEGIN makes the first read fix the snapshot (WAL mode).
            conn.exec_driver_sql("BEGIN")
        else:
            conn.execution_options(isolation_level="REPEATABLE READ")
        try:
            yield conn
        finally:
            conn.rollback()


class _Member:
    """One archive member being written: counts bytes and hashes them on the way."""

    def __init__(self, zf: zipfile.ZipFile, name: str) -> None:
        self.name = name
        self._f: IO[bytes] = zf.open(name, "w", force_zip64=True)
        self._sha = hashlib.sha256()
        self.bytes = 0

    def write(self, data: bytes) -> None:
        self._sha.update(data)
        self.bytes += len(data)
        self._f.write(data)

    def close(self) -> dict[str, Any]:
        self._f.close()
        return {"sha256": self._sha.hexdigest(), "bytes": self.bytes}


def _json_line(obj: Any) -> bytes:
    return (
        json.dumps(obj, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode() + b"\n"
    )


def _bundle_member(row: TherapySession) -> str:
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", row.session_key)[:100]
    return f"sessions/{row.id:06d}-{safe}.json"


def create_backup(settings: Settings, path: str | Path) -> BackupReport:
    """Write the whole store to ``path`` (a zip archive). The file appears only when complete."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    tables_out: dict[str, Any] = {}
    sessions_out: list[dict[str, Any]] = []
    members: dict[str, Any] = {}
    try:
        with (
            _snapshot(settings) as conn,
            zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED, compresslevel=6) as zf,
        ):
            revision = _schema_revision(conn)
            if revision is None:
                raise BackupError(
                    f"no tlfd store at {settings.resolved_database_url} (never migrated)"
                )
            _check_no_unknown_tables(conn)
            for table in backup_tables():
                kinds = {c.name: column_kind(c) for c in table.columns}
                member = _Member(zf, f"tables/{table.name}.jsonl")
                n = 0
                rows = conn.execution_options(yield_per=_BATCH).execute(
                    select(table).order_by(*table.primary_key.columns)
                )
                for row in rows.mappings():
                    member.write(_json_line({k: _encode(kinds[k], v) for k, v in row.items()}))
                    n += 1
                members[member.name] = member.close()
                tables_out[table.name] = {"member": member.name, "rows": n, "columns": kinds}
            # The same sessions as plain bundles: usable with `tlfd import` without restoring.
            with Session(bind=conn) as db:
                for key in db.scalars(
                    select(TherapySession.session_key).order_by(TherapySession.id)
                ).all():
                    row = db.scalar(select(TherapySession).where(TherapySession.session_key == key))
                    assert row is not None
                    demo = demonstration_from_row(row, include_annotations=True)
                    member = _Member(zf, _bundle_member(row))
                    member.write(encode_bundle(demo))
                    members[member.name] = member.close()
                    sessions_out.append({"id": key, "member": member.name})
                    db.expunge_all()  # one session's streams in memory at a time
            manifest: dict[str, Any] = {
                "format": FORMAT,
                "created_at": datetime.now(UTC).isoformat(),
                "tlfd_version": __version__,
                "database": conn.dialect.name,
                "schema_revision": revision,
                "counts": {name: t["rows"] for name, t in tables_out.items()},
                "tables": tables_out,
                "sessions": sessions_out,
                "members": members,
            }
            zf.writestr(MANIFEST, json.dumps(manifest, indent=2, ensure_ascii=False))
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)
    return BackupReport(
        path=str(path),
        format=FORMAT,
        schema_revision=revision,
        counts=manifest["counts"],
        n_sessions=len(sessions_out),
        bytes=path.stat().st_size,
    )


def read_manifest(zf: zipfile.ZipFile) -> dict[str, Any]:
    try:
        manifest = json.loads(zf.read(MANIFEST))
    except KeyError:
        raise BackupError(f"not a tlfd backup: no {MANIFEST} in the archive") from None
    if manifest.get("format") != FORMAT:
        raise BackupError(
            f"not a {FORMAT} archive (format {manifest.get('format')!r}); "
            "a plain bundle is imported with tlfd import"
        )
    return manifest


def _open_archive(path: Path) -> zipfile.ZipFile:
    try:
        return zipfile.ZipFile(path)
    except FileNotFoundError:
        raise BackupError(f"{path}: no such file") from None
    except zipfile.BadZipFile:
        raise BackupError(f"{path}: not a tlfd backup (not a zip archive)") from None


def _checked_lines(zf: zipfile.ZipFile, name: str, expected: dict[str, Any]) -> Iterator[bytes]:
    """The member's lines; raises BackupError at the end if its sha256 is not the manifest's."""
    sha = hashlib.sha256()
    with zf.open(name) as f:
        for line in f:
            sha.update(line)
            yield line
    if sha.hexdigest() != expected["sha256"]:
        raise BackupError(f"{name} is damaged: its sha256 differs from the manifest's")


def verify_backup(path: str | Path) -> dict[str, Any]:
    """Check every member's sha256 against the manifest; the manifest."""
    with _open_archive(Path(path)) as zf:
        manifest = read_manifest(zf)
        for name, expected in manifest["members"].items():
            for _ in _checked_lines(zf, name, expected):
                pass
    return manifest


def _store_counts(conn: Connection) -> dict[str, int]:
    return {
        t.name: conn.execute(select(func.count()).select_from(t)).scalar_one()
        for t in backup_tables()
    }


def _reset_sequences(conn: Connection) -> None:
    """PostgreSQL: the next id of each table continues after the restored ones."""
    for table in backup_tables():
        pk = list(table.primary_key.columns)
        if len(pk) != 1 or not isinstance(pk[0].type, Integer):
            continue
        seq = conn.execute(
            text("SELECT pg_get_serial_sequence(:t, :c)"), {"t": table.name, "c": pk[0].name}
        ).scalar()
        if seq:
            top = conn.execute(select(func.max(pk[0]))).scalar()
            conn.execute(
                text("SELECT setval(:s, :v, :called)"),
                {"s": seq, "v": top or 1, "called": top is not None},
            )


def restore_backup(settings: Settings, path: str | Path) -> BackupReport:
    """Load an archive into the empty database of ``settings`` (migrated first); all or nothing."""
    from backend.db.migrate import upgrade_to_head

    path = Path(path)
    upgrade_to_head(settings)
    engine = engine_for(settings.resolved_database_url)
    with _open_archive(path) as zf:
        manifest = read_manifest(zf)
        with engine.begin() as conn:
            revision = _schema_revision(conn)
            if manifest.get("schema_revision") != revision:
                raise BackupError(
                    f"the archive was written at schema revision {manifest.get('schema_revision')!r} "
                    f"but this database is at {revision!r}; restore it with the matching tlfd version"
                )
            nonempty = {k: v for k, v in _store_counts(conn).items() if v}
            if nonempty:
                listed = ", ".join(f"{k} ({v} rows)" for k, v in sorted(nonempty.items()))
                raise RestoreTargetNotEmptyError(
                    f"the database {engine.url.render_as_string(hide_password=True)} is not empty "
                    f"({listed}); restore only writes into an empty database (a new "
                    "TLFD_DATA_DIR or DATABASE_URL)"
                )
            for table in backup_tables():
                entry = manifest["tables"].get(table.name)
                if entry is None:
                    raise BackupError(f"the archive has no table {table.name!r}")
                kinds = {c.name: column_kind(c) for c in table.columns}
                if entry["columns"] != kinds:
                    raise BackupError(
                        f"table {table.name!r}: the archive's columns differ from this schema's"
                    )
                _restore_table(conn, zf, table, entry, manifest["members"][entry["member"]])
            # The bundles carry nothing restore needs, but a damaged one means a damaged archive.
            for s in manifest["sessions"]:
                for _ in _checked_lines(zf, s["member"], manifest["members"][s["member"]]):
                    pass
            if conn.dialect.name == "postgresql":
                _reset_sequences(conn)
            counts = _store_counts(conn)
            if counts != manifest["counts"]:
                raise BackupError(f"restored row counts {counts} differ from the manifest's")
    return BackupReport(
        path=str(path),
        format=FORMAT,
        schema_revision=manifest.get("schema_revision"),
        counts=counts,
        n_sessions=len(manifest["sessions"]),
        bytes=path.stat().st_size,
    )


def _restore_table(
    conn: Connection, zf: zipfile.ZipFile, table: Table, entry: dict[str, Any], member: dict
) -> None:
    kinds = entry["columns"]
    # A reference to a row of the same table (a model's parent, a decision it supersedes) is
    # set after all the table's rows exist, so row order within the table does not matter.
    self_refs = [fk.parent.name for fk in table.foreign_keys if fk.column.table is table]
    pk = [c.name for c in table.primary_key.columns]
    later: list[dict[str, Any]] = []
    batch: list[dict[str, Any]] = []
    for line in _checked_lines(zf, entry["member"], member):
        row = {k: _decode(kinds[k], v) for k, v in json.loads(line).items()}
        if any(row.get(c) is not None for c in self_refs):
            later.append({**{k: row[k] for k in pk}, **{c: row[c] for c in self_refs}})
            row.update(dict.fromkeys(self_refs))
        batch.append(row)
        if len(batch) >= _BATCH:
            conn.execute(table.insert(), batch)
            batch = []
    if batch:
        conn.execute(table.insert(), batch)
    for ref in later:
        conn.execute(
            update(table)
            .where(*(table.c[k] == ref[k] for k in pk))
            .values({c: ref[c] for c in self_refs})
        )
