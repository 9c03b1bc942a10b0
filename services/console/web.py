"""The console's web server (Starlette on uvicorn): one page, its static files, and
WebSockets for the commands and state (``/ws/control``) and for each camera (``/ws/video/scene``,
``/ws/video/wrist``).

Routes:
- ``GET /`` the page; ``GET /static/...`` its script and style (nothing from the internet);
- ``GET /api/state`` the state as JSON; ``POST /api/command`` one command (what the page falls
  back to when its control socket is down, and what scripts may use);
- ``GET /api/reports`` past sessions' reports; ``GET /reports/<path>`` one of their files.

Every request passes :class:`Guard`: with a token configured it must carry it (``?token=``,
header ``X-DRS-Token`` or the cookie the page sets), and a browser's ``Origin`` must be the
console itself. The e-stop is handled on the event loop at once; other commands (which may wait
on a query) run in worker threads, so nothing queues an e-stop behind them.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from http.cookies import SimpleCookie
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, PlainTextResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Receive, Scope, Send
from starlette.websockets import WebSocket, WebSocketDisconnect

from .core import CommandKind, origin_allowed
from .reports import ReportNotFound, report_file
from .service import ConsoleService
from .video import CAMERAS

log = logging.getLogger(__name__)
STATIC = Path(__file__).resolve().parent / "static"
COOKIE = "drs_console_token"


def _headers(scope: Scope) -> dict[str, str]:
    return {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}


def request_token(scope: Scope) -> str | None:
    """The token a request carries: query ``token``, header ``X-DRS-Token`` or the cookie."""
    query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
    if query.get("token"):
        return query["token"][0]
    headers = _headers(scope)
    if "x-drs-token" in headers:
        return headers["x-drs-token"]
    cookie = SimpleCookie(headers.get("cookie", ""))
    return cookie[COOKIE].value if COOKIE in cookie else None


def origin_of(scope: Scope) -> str:
    """The client's address as ``host:port`` (what the command log records)."""
    client = scope.get("client")
    return f"{client[0]}:{client[1]}" if client else "unknown"


class Guard:
    """ASGI middleware: the token rule and the same-origin rule, for HTTP and WebSockets."""

    def __init__(self, app: ASGIApp, svc: ConsoleService) -> None:
        self.app = app
        self.svc = svc

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = _headers(scope)
        why = ""
        if not self.svc.access.allows(request_token(scope)):
            why = "a valid token is required"
        elif (scope["type"] == "websocket" or scope.get("method") == "POST") and \
                not origin_allowed(headers.get("origin"), headers.get("host")):
            why = f"cross-origin request from {headers.get('origin')!r} refused"
        if not why:
            await self.app(scope, receive, send)
            return
        log.warning("refused %s %s from %s: %s", scope["type"], scope.get("path"), origin_of(scope), why)
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008, "reason": why})
        else:
            await PlainTextResponse(why, status_code=403 if "origin" in why else 401)(scope, receive, send)


def build_app(svc: ConsoleService) -> ASGIApp:
    """The ASGI application of one console service."""

    async def index(request: Request) -> Response:
        resp = FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})
        given = request.query_params.get("token")
        if given and svc.access.required:
            resp.set_cookie(COOKIE, given, httponly=True, samesite="strict")
        return resp

    async def state(_: Request) -> Response:
        return JSONResponse(svc.snapshot())

    async def reports(_: Request) -> Response:
        return JSONResponse(await run_in_threadpool(svc.reports))

    async def report(request: Request) -> Response:
        try:
            path, media = report_file(Path(svc.cfg.reports_dir), request.path_params["path"])
        except ReportNotFound as exc:
            return PlainTextResponse(str(exc), status_code=404)
        return FileResponse(path, media_type=media)

    async def command(request: Request) -> Response:
        try:
            body = await request.json()
        except (json.JSONDecodeError, UnicodeDecodeError):
            return JSONResponse({"ok": False, "error": "the body is not JSON"}, status_code=400)
        reply = await _carry_out(svc, body, origin_of(request.scope))
        return JSONResponse(reply, status_code=200 if reply["ok"] else 400)

    async def control(ws: WebSocket) -> None:
        await _control_socket(svc, ws)

    async def video(ws: WebSocket) -> None:
        await _video_socket(svc, ws)

    routes = [
        Route("/", index),
        Route("/api/state", state),
        Route("/api/reports", reports),
        Route("/api/command", command, methods=["POST"]),
        Route("/reports/{path:path}", report),
        WebSocketRoute("/ws/control", control),
        WebSocketRoute("/ws/video/{camera}", video),
        Mount("/static", StaticFiles(directory=STATIC)),
    ]
    return Guard(Starlette(routes=routes), svc)


async def _carry_out(svc: ConsoleService, body: Any, origin: str) -> dict[str, Any]:
    """An e-stop at once on the loop (a publish); anything else in a worker thread."""
    if isinstance(body, dict) and body.get("type") == CommandKind.ESTOP.value:
        return svc.command(body, origin)
    return await run_in_threadpool(svc.command, body, origin)


async def _control_socket(svc: ConsoleService, ws: WebSocket) -> None:
    """Commands in (JSON), replies and the state (``state_hz``) out."""
    await ws.accept()
    origin = origin_of(ws.scope)
    lock = asyncio.Lock()

    async def send(obj: dict[str, Any]) -> None:
        async with lock:
            await ws.send_text(json.dumps(obj, default=str))

    async def push_state() -> None:
        period = 1.0 / svc.cfg.state_hz
        while True:
            await send({"type": "state", **svc.snapshot()})
            await asyncio.sleep(period)

    async def answer(body: Any) -> None:
        reply = await _carry_out(svc, body, origin)
        await send({"type": "reply", "id": body.get("id") if isinstance(body, dict) else None,
                    "command": body.get("type") if isinstance(body, dict) else None, **reply})

    pusher = asyncio.create_task(push_state())
    pending: set[asyncio.Task[None]] = set()
    try:
        while True:
            text = await ws.receive_text()
            try:
                body = json.loads(text)
            except json.JSONDecodeError:
                body = {"type": None}
            task = asyncio.create_task(answer(body))  # never wait here: an e-stop must not queue
            pending.add(task)
            task.add_done_callback(pending.discard)
    except WebSocketDisconnect:
        pass
    finally:
        pusher.cancel()
        for task in list(pending):
            with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, RuntimeError):
                await task
        with contextlib.suppress(asyncio.CancelledError):
            await pusher


async def _video_socket(svc: ConsoleService, ws: WebSocket) -> None:
    """The newest frames of one camera as binary packets; the page acknowledges each drawn frame
    (any text message) and holds at most ``max_in_flight`` unacknowledged, so a slow page gets
    fewer, fresh frames instead of a growing queue of old ones."""
    camera = ws.path_params["camera"]
    if camera not in CAMERAS:
        await ws.close(code=1008, reason=f"no camera {camera!r}")
        return
    await ws.accept()
    loop = asyncio.get_running_loop()
    fresh = asyncio.Event()
    credit = asyncio.Event()
    in_flight = 0

    def notify() -> None:
        loop.call_soon_threadsafe(fresh.set)

    async def acks() -> None:
        nonlocal in_flight
        while True:
            await ws.receive_text()
            in_flight = max(0, in_flight - 1)
            credit.set()

    reader = asyncio.create_task(acks())
    svc.video.listen(camera, notify)
    last_seq = -1
    try:
        while not reader.done():
            if in_flight >= svc.cfg.video.max_in_flight:
                credit.clear()
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(credit.wait(), 1.0)
                continue
            fresh.clear()
            frame = svc.video.latest(camera)
            if frame is None or frame.seq == last_seq:
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(fresh.wait(), 1.0)
                continue
            await ws.send_bytes(frame.packet)
            in_flight += 1
            last_seq = frame.seq
    except (WebSocketDisconnect, RuntimeError, OSError):  # the page went away mid-send
        pass
    finally:
        svc.video.unlisten(camera, notify)
        reader.cancel()
        with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, RuntimeError):
            await reader
