"""Live console sessions: REST for starting, reading and commanding; WebSockets for streams.

* ``POST /api/v1/live`` starts a session (Record or Assist); ``GET /api/v1/live[/{id}]`` reads.
* ``WS /api/v1/live/{id}/stream/{wizard|participant}``: the input streams (frames, phrases,
  events shaped as in the bundle format; see :mod:`backend.live.protocol`); REST twin
  ``POST /api/v1/live/{id}/stream/{source}``.
* ``WS /api/v1/live/{id}/console``: pushes the session's state, phrases and decimated frames;
  takes commands (accept, choose, new trial, prompt level, reward, stop, resume, end,
  correct). REST twin ``POST /api/v1/live/{id}/commands``. A second wizard is refused with
  409 (WebSocket close code 4409) unless it takes over (``?takeover=true`` or
  ``POST /api/v1/live/{id}/takeover``).
* ``GET /api/v1/participants/{code}/datasheet[?format=csv]``: the therapist's data sheet.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
from typing import Any, Literal

from fastapi import APIRouter, Request, WebSocket, WebSocketDisconnect, status
from fastapi.responses import PlainTextResponse
from pydantic import TypeAdapter, ValidationError

from backend.api.deps import ActorDep, DbDep
from backend.api.errors import ApiError, http_error
from backend.api.schemas import ErrorOut
from backend.learning.states import PolicyInputError
from backend.live import protocol as wire
from backend.services import datasheets
from backend.services import live as service
from backend.services.live import LiveHub
from backend.services.policy import DecisionConflictError, DecisionNotFoundError

router = APIRouter(tags=["live"])
ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorOut},
    409: {"model": ErrorOut},
    422: {"model": ErrorOut},
}
_MESSAGES = TypeAdapter(wire.StreamBatch)


def _http(exc: BaseException) -> Exception:
    # The policy's own input errors, as a wizard meets them live.
    if isinstance(exc, PolicyInputError):
        return ApiError(422, str(exc))
    if isinstance(exc, DecisionConflictError):
        return ApiError(409, str(exc))
    if isinstance(exc, DecisionNotFoundError):
        return ApiError(404, str(exc))
    return http_error(exc)


def _hub(app_state: Any) -> LiveHub:
    hub = getattr(app_state, "live", None)
    if hub is None:  # the app factory creates it in its lifespan
        raise ApiError(503, "live sessions are not available in this process")
    return hub


async def _view(hub: LiveHub, live_id: int) -> dict[str, Any]:
    rt = await hub.get(live_id)
    return {**rt.summary(), "state": rt.public_state(), "session_id": _stored_key(rt)}


def _stored_key(rt: service.LiveRuntime) -> str | None:
    for r in reversed(list(rt.state.get("commands", {}).values())):
        if isinstance(r, dict) and r.get("session_id"):
            return r["session_id"]
    return None


@router.post(
    "/api/v1/live",
    status_code=status.HTTP_201_CREATED,
    responses=ERRORS,
    summary="Start a live session (Record: teleoperation; Assist: the policy suggests)",
)
async def start_live(body: wire.LiveSessionIn, request: Request, actor: ActorDep) -> dict[str, Any]:
    hub = _hub(request.app.state)
    try:
        rt = await hub.create(body, actor=actor)
    except Exception as exc:
        raise _http(exc) from exc
    return await _view(hub, rt.id)


@router.get("/api/v1/live", summary="Live sessions, newest first")
def list_live(
    db: DbDep, status: Literal["active", "stopped", "ended"] | None = None
) -> list[dict[str, Any]]:
    return service.list_live_sessions(db, status=status)


@router.get("/api/v1/live/{live_id}", responses=ERRORS, summary="A live session and its state")
async def get_live(live_id: int, request: Request) -> dict[str, Any]:
    hub = _hub(request.app.state)
    try:
        rt = await hub.get(live_id)
    except Exception as exc:
        raise _http(exc) from exc
    if rt.status == "ended":
        from backend.db.session import session_scope

        with session_scope(hub.settings) as db:
            return service.get_live_session(db, live_id)
    return await _view(hub, live_id)


@router.post(
    "/api/v1/live/{live_id}/commands",
    responses=ERRORS,
    summary="A console command (REST twin of the console WebSocket)",
    description="Idempotent by `command_id`: resending a command returns its first result "
    "(`repeated: true`). 409 when another wizard holds the session, when nothing is pending, "
    "or the suggestion is no longer the pending one.",
)
async def command(
    live_id: int, body: wire.CommandIn, request: Request, actor: ActorDep
) -> dict[str, Any]:
    hub = _hub(request.app.state)
    try:
        rt = await hub.get(live_id)
        rt.check_controller(actor)
        return await rt.command(body.command_id, body.command, actor=actor)
    except Exception as exc:
        raise _http(exc) from exc


@router.post(
    "/api/v1/live/{live_id}/takeover",
    responses=ERRORS,
    summary="Take the session over from the wizard holding it",
)
async def takeover(live_id: int, request: Request, actor: ActorDep) -> dict[str, Any]:
    hub = _hub(request.app.state)
    try:
        await hub.takeover(live_id, actor=actor)
    except Exception as exc:
        raise _http(exc) from exc
    return await _view(hub, live_id)


@router.post(
    "/api/v1/live/{live_id}/stream/{source}",
    responses=ERRORS,
    summary="Feed an input stream (REST twin of the stream WebSocket)",
    description="A JSON list of messages, each one of: "
    '`{"type": "frame", "t": 12.35, "frame": [12 numbers or null] | null}`, '
    '`{"type": "phrase", "start": 3.9, "end": 4.4, "text": "sad", "confidence": 0.8}`, '
    '`{"type": "event", "t": 5.1, "event": "prompt_level", "value": 2}` (wizard only). '
    "Times are session seconds (`clock_s`); omit them to stamp the arrival time. "
    f"At most {wire.MAX_BATCH} messages a request.",
)
async def stream_rest(
    live_id: int,
    source: Literal["wizard", "participant"],
    body: wire.StreamBatch,
    request: Request,
) -> dict[str, int]:
    hub = _hub(request.app.state)
    try:
        rt = await hub.get(live_id)
        n = await rt.ingest(source, body)
    except Exception as exc:
        raise _http(exc) from exc
    return {"accepted": n}


@router.post(
    "/api/v1/live/{live_id}/replay",
    responses=ERRORS,
    summary="Replay a stored session's stream as a stand-in live wizard or participant",
)
async def replay(
    live_id: int, body: wire.ReplayIn, request: Request, actor: ActorDep
) -> dict[str, Any]:
    from backend.live.simulated import attach_replay

    hub = _hub(request.app.state)
    try:
        rt = await hub.get(live_id)
        rt.check_controller(actor)
        driver = await attach_replay(
            rt, session_id=body.session_id, source=body.source, speed=body.speed
        )
    except Exception as exc:
        raise _http(exc) from exc
    return {"source": body.source, "frames": len(driver.frames), "phrases": len(driver.phrases)}


@router.get(
    "/api/v1/participants/{code}/datasheet",
    responses={404: {"model": ErrorOut}},
    summary="The therapist's data sheet: per skill trials, correct at first try, prompted, "
    "error corrections, per session (the trend); ?format=csv",
)
def datasheet(code: str, db: DbDep, format: Literal["json", "csv"] = "json") -> Any:
    try:
        sheet = datasheets.datasheet(db, code)
    except Exception as exc:
        raise _http(exc) from exc
    if format == "csv":
        return PlainTextResponse(
            datasheets.datasheet_csv(sheet),
            media_type="text/csv",
            headers={"Content-Disposition": f'attachment; filename="datasheet-{code}.csv"'},
        )
    return sheet


# --------------------------------------------------------------------------- WebSockets


def _ws_user(websocket: WebSocket) -> str:
    return websocket.state.user.username


@router.websocket("/api/v1/live/{live_id}/stream/{source}")
async def stream_ws(websocket: WebSocket, live_id: int, source: str) -> None:
    hub = _hub(websocket.app.state)
    if source not in wire.SOURCES:
        await websocket.close(code=4422, reason=f"source must be one of {wire.SOURCES}")
        return
    try:
        rt = await hub.get(live_id)
    except service.LiveSessionNotFoundError as exc:
        await websocket.close(code=4404, reason=str(exc))
        return
    await websocket.accept()
    try:
        while True:
            text = await websocket.receive_text()
            try:
                data = json.loads(text)
                if isinstance(data, dict) and data.get("type") == "ping":
                    # everything sent before the ping has been taken
                    await websocket.send_json({"type": "pong", "t": data.get("t")})
                    continue
                msgs = _MESSAGES.validate_python(data if isinstance(data, list) else [data])
                await rt.ingest(source, msgs)
            except (ValueError, ValidationError, service.LiveInputError) as exc:
                await websocket.send_json({"type": "error", "detail": str(exc)[:2000]})
            except service.LiveConflictError as exc:
                await websocket.send_json({"type": "error", "detail": str(exc)})
                await websocket.close(code=4409)
                return
    except WebSocketDisconnect:
        return


@router.websocket("/api/v1/live/{live_id}/console")
async def console_ws(websocket: WebSocket, live_id: int, takeover: bool = False) -> None:
    hub = _hub(websocket.app.state)
    user = _ws_user(websocket)
    try:
        rt = await hub.get(live_id)
    except service.LiveSessionNotFoundError as exc:
        await websocket.close(code=4404, reason=str(exc))
        return
    await websocket.accept()
    if rt.status == "ended":
        await websocket.send_json(rt.state_message())
        await websocket.close(code=1000)
        return
    if user != rt.controller:
        if not takeover:
            await websocket.send_json(
                {"type": "error", "status": 409,
                 "detail": f"live session {live_id} is held by {rt.controller}; take it over to run it"}
            )  # fmt: skip
            await websocket.close(code=4409)
            return
        await hub.takeover(live_id, actor=user)
    q = service.ConsoleQueue(user)
    rt.subscribe(q)
    pending: set[asyncio.Task[None]] = set()

    async def run(msg: wire.ConsoleMessage) -> None:
        try:
            rt.check_controller(user)
            result = await rt.command(msg.command_id, msg.command, actor=user)
            q.put({"type": "ack", "command_id": msg.command_id, "ok": True, "result": result})
        except Exception as exc:
            try:
                err = _http(exc)
            except Exception:  # a bug, not bad input: say so, keep the console alive
                err = ApiError(500, f"internal error: {type(exc).__name__}: {exc}")
            q.put(
                {"type": "ack", "command_id": msg.command_id, "ok": False,
                 "status": getattr(err, "status_code", 500), "detail": getattr(err, "detail", str(err))}
            )  # fmt: skip

    async def writer() -> None:
        while True:
            msg = await q.queue.get()
            if msg is None:
                await websocket.close(code=4409)
                return
            await websocket.send_json(msg)

    send = asyncio.create_task(writer())
    try:
        while not send.done():
            recv = asyncio.create_task(websocket.receive_text())
            done, _ = await asyncio.wait({recv, send}, return_when=asyncio.FIRST_COMPLETED)
            if recv not in done:
                recv.cancel()
                break
            try:
                data = json.loads(recv.result())
                if data.get("type") == "ping":
                    q.put({"type": "pong", "t": data.get("t")})
                    continue
                msg = wire.ConsoleMessage.model_validate(data)
            except (ValueError, ValidationError, AttributeError) as exc:
                q.put(
                    {
                        "type": "ack",
                        "command_id": None,
                        "ok": False,
                        "status": 422,
                        "detail": str(exc)[:2000],
                    }
                )
                continue
            # Each command runs on its own, so an emergency stop never queues behind another.
            task = asyncio.create_task(run(msg))
            pending.add(task)
            task.add_done_callback(pending.discard)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        rt.unsubscribe(q)
        send.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await send
        if pending:
            await asyncio.gather(*pending, return_exceptions=True)  # commands are not dropped
