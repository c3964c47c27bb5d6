"""The robot's 3D view (viser's web client) reached through the app, behind its login.

The bridge's viser server listens on 127.0.0.1 only. This route serves viser's client page at
``/robot-view/`` and relays its WebSocket (the client connects to the page's own URL), so a
browser on another machine sees the robot only after logging in to the console.
"""

from __future__ import annotations

import asyncio
import contextlib

import httpx
import websockets
from fastapi import APIRouter, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import HTMLResponse
from websockets.exceptions import ConnectionClosed
from websockets.typing import Subprotocol

from backend.config import Settings

router = APIRouter(tags=["robot"])


def _viser_port(settings: Settings) -> int:
    return int(settings.viser_port)


@router.get(
    "/robot-view/", response_class=HTMLResponse, summary="The simulated robot's 3D view (viser)"
)
async def robot_view_page(request: Request) -> HTMLResponse:
    url = f"http://127.0.0.1:{_viser_port(request.app.state.settings)}/"
    try:
        async with httpx.AsyncClient(timeout=5) as client:
            upstream = await client.get(url)
    except httpx.HTTPError as exc:
        raise HTTPException(
            503, detail=f"the robot's 3D view is not running ({exc}); start it with tlfd bridge"
        ) from exc
    if upstream.status_code != 200:
        raise HTTPException(502, detail=f"the robot's 3D view answered {upstream.status_code}")
    return HTMLResponse(upstream.text)


@router.websocket("/robot-view")
async def robot_view_socket(websocket: WebSocket) -> None:
    settings = websocket.app.state.settings
    offered = [
        Subprotocol(p.strip())
        for p in websocket.headers.get("sec-websocket-protocol", "").split(",")
        if p.strip()
    ]
    try:
        upstream = await websockets.connect(
            f"ws://127.0.0.1:{_viser_port(settings)}",
            subprotocols=offered or None,
            max_size=50 * 1024 * 1024,
            compression=None,
            open_timeout=5,
        )
    except (OSError, TimeoutError, websockets.InvalidHandshake):
        await websocket.close(code=1011, reason="the robot's 3D view is not running")
        return
    await websocket.accept(subprotocol=upstream.subprotocol)

    async def browser_to_view() -> None:
        while True:
            msg = await websocket.receive()
            if msg["type"] == "websocket.disconnect":
                return
            data = msg.get("bytes")
            await upstream.send(data if data is not None else msg.get("text") or "")

    async def view_to_browser() -> None:
        async for data in upstream:
            if isinstance(data, bytes):
                await websocket.send_bytes(data)
            else:
                await websocket.send_text(data)

    tasks = [asyncio.create_task(browser_to_view()), asyncio.create_task(view_to_browser())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        with contextlib.suppress(Exception):
            await upstream.close()
        with contextlib.suppress(WebSocketDisconnect, RuntimeError, ConnectionClosed):
            await websocket.close()
