"""Demonstration sessions: import a bundle, list, read, export, delete."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from fastapi import APIRouter, HTTPException, Query, Request, Response, status

from backend.api.deps import ActorDep, DbDep, SettingsDep
from backend.api.schemas import ErrorOut, SessionDetailOut, SessionImported, SessionOut, TrialOut
from backend.demonstrations import BundleTooLargeError, decode_bundle_bytes, encode_bundle
from backend.services import sessions as service

router = APIRouter(prefix="/api/v1/sessions", tags=["sessions"])

_BUNDLE_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "description": "A `tlfd.demonstration/1` bundle, plain JSON or gzip-compressed "
        "(`Content-Encoding: gzip` or `Content-Type: application/gzip`; detected by its magic number).",
        "content": {
            "application/json": {"schema": {"type": "object", "additionalProperties": True}},
            "application/gzip": {"schema": {"type": "string", "format": "binary"}},
        },
    }
}


async def _read_limited(request: Request, max_bytes: int) -> bytes:
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > max_bytes:
        raise BundleTooLargeError(
            "", f"upload of {declared} bytes exceeds the limit of {max_bytes} bytes"
        )
    chunks: list[bytes] = []
    size = 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > max_bytes:  # stop reading: the rest is never held in memory
            raise BundleTooLargeError("", f"upload exceeds the limit of {max_bytes} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=SessionImported,
    summary="Import one demonstration bundle",
    responses={409: {"model": ErrorOut}, 413: {"model": ErrorOut}, 422: {"model": ErrorOut}},
    openapi_extra=_BUNDLE_BODY,
)
async def import_session(
    request: Request,
    db: DbDep,
    settings: SettingsDep,
    actor: ActorDep,
    replace: bool = Query(False, description="Overwrite a stored session with the same id."),
) -> SessionImported:
    body = await _read_limited(request, settings.max_upload_bytes)
    if not body:
        raise HTTPException(422, detail="empty request body: send a tlfd.demonstration/1 bundle")
    demo = decode_bundle_bytes(body, max_bytes=settings.max_upload_bytes)
    stored = service.import_demonstration(db, demo, replace=replace, actor=actor)
    db.commit()
    return SessionImported(
        id=stored.id, n_trials=stored.n_trials, replaced=stored.replaced, sha256=stored.sha256
    )


@router.get("", response_model=list[SessionOut], summary="List stored sessions")
def list_sessions(
    db: DbDep, participant: str | None = Query(None, max_length=64)
) -> list[SessionOut]:
    return [SessionOut(**asdict(s)) for s in service.list_sessions(db, participant=participant)]


@router.get(
    "/{session_id}",
    response_model=SessionDetailOut,
    responses={404: {"model": ErrorOut}},
    summary="One session",
)
def get_session(session_id: str, db: DbDep) -> SessionDetailOut:
    summary = service.get_session_summary(db, session_id)
    trials = service.trials_of(db, session_id)
    return SessionDetailOut(
        **asdict(summary),
        trials=[TrialOut(index=t.index, start_s=t.start_s, end_s=t.end_s) for t in trials],
    )


@router.get(
    "/{session_id}/bundle",
    summary="Export a session as a bundle",
    responses={
        200: {
            "content": {"application/json": {"schema": {"type": "object"}}, "application/gzip": {}}
        },
        404: {"model": ErrorOut},
    },
)
def export_session(
    session_id: str,
    db: DbDep,
    gzip: bool = Query(False, description="Return .json.gz bytes instead of JSON."),
    annotations: bool = Query(
        True, description="Include the session's annotations, where it has them."
    ),
) -> Response:
    demo = service.load_demonstration(db, session_id, include_annotations=annotations)
    if gzip:
        return Response(
            encode_bundle(demo, gzip_level=6),
            media_type="application/gzip",
            headers={"Content-Disposition": f'attachment; filename="{session_id}.json.gz"'},
        )
    return Response(encode_bundle(demo), media_type="application/json")


@router.delete(
    "/{session_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses={404: {"model": ErrorOut}},
    summary="Delete",
)
def delete_session(session_id: str, db: DbDep, actor: ActorDep) -> Response:
    service.delete_session(db, session_id, actor=actor)
    db.commit()
    return Response(status_code=status.HTTP_204_NO_CONTENT)
