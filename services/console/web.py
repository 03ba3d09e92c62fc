"""The console's web server (aiohttp) on its own thread, and the hand-over to it.

The service loop (or the replay loop) renders a view and hands it to the :class:`Hub`
(latest only); the server's event loop wakes every connected page, which gets the newest
view as JSON and each panel's picture as a binary websocket message when it changed. A slow
page skips frames; nothing queues up behind it.

Operator actions arrive as JSON POSTs and go the other way through an :class:`ActionQueue`
to the loop that owns the core and the bus; the POST answers with what the loop said.

Who may do what (see docs/console.md):

- viewing (the page, the websocket, ``GET /api/*``): anyone who reaches the port;
- e-stop *engage*: any viewer by default (``estop_open``), as a physical e-stop button is:
  stopping must never wait for a login;
- e-stop reset and phase confirmations: only an operator session (a signed cookie from
  ``POST /api/login`` with a name and password whose scrypt hash is in the config).

Every POST must be JSON and, when the browser sends an Origin, from this server's own
origin; the websocket checks the Origin too (no cross-site pages driving or watching).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import json
import logging
import queue
import struct
import threading
import time
import weakref
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from aiohttp import WSMsgType, web

from bris.services.console.auth import (
    DUMMY_HASH,
    NAME_PATTERN,
    LoginLimiter,
    issue_token,
    operator_of,
    verify_password,
)
from bris.services.console.core import Picture

log = logging.getLogger("bris.console.web")

COOKIE = "bris_console_session"
#: Binary websocket message: panel index (1 byte), picture token (uint32, big-endian), bytes.
PICTURE_HEADER = struct.Struct(">BI")
PANELS = ("fob", "mouthpiece")
ACTION_TIMEOUT_S = 2.0
ACTION_QUEUE = 64
MAX_BODY_BYTES = 4096
SECURITY_HEADERS = {
    "Content-Security-Policy": (
        "default-src 'self'; img-src 'self' blob: data:; connect-src 'self'; "
        "style-src 'self'; script-src 'self'; frame-ancestors 'none'"
    ),
    "X-Frame-Options": "DENY",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
}


def static_dir() -> Path:
    return Path(str(resources.files("bris.services.console") / "static"))


# --- loop → server ------------------------------------------------------------------------


class Hub:
    """The newest rendered view and pictures; wakes the server's clients when it changes."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._version = 0
        self._view_json = "{}"
        self._pictures: dict[str, Picture] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._events: weakref.WeakSet[asyncio.Event] = weakref.WeakSet()

    def publish(self, view_json: str, pictures: dict[str, Picture]) -> None:
        """From any thread: replace the newest view (never blocks on a client)."""
        with self._lock:
            self._version += 1
            self._view_json, self._pictures = view_json, dict(pictures)
            loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(self._wake)

    def snapshot(self) -> tuple[int, str, dict[str, Picture]]:
        with self._lock:
            return self._version, self._view_json, self._pictures

    def attach(self, loop: asyncio.AbstractEventLoop) -> None:
        with self._lock:
            self._loop = loop

    def subscribe(self) -> asyncio.Event:
        event = asyncio.Event()
        self._events.add(event)
        event.set()  # the newest view at once
        return event

    def _wake(self) -> None:
        for event in list(self._events):
            event.set()


# --- server → loop ------------------------------------------------------------------------


@dataclass
class Action:
    """One operator request; the loop sets ``result`` to a message or an exception."""

    kind: str
    operator: str
    args: dict[str, Any] = field(default_factory=dict)
    result: concurrent.futures.Future[str] = field(default_factory=concurrent.futures.Future)


class ActionQueue:
    """Bounded: a flood of requests is refused at the door, not queued without end."""

    def __init__(self, maxsize: int = ACTION_QUEUE) -> None:
        self._queue: queue.Queue[Action] = queue.Queue(maxsize)

    def submit(self, action: Action) -> bool:
        try:
            self._queue.put_nowait(action)
        except queue.Full:
            return False
        return True

    def drain(self) -> list[Action]:
        items = []
        while True:
            try:
                items.append(self._queue.get_nowait())
            except queue.Empty:
                return items


# --- the application ----------------------------------------------------------------------


@dataclass(frozen=True)
class WebSettings:
    mode: str  # "live" or "replay"
    operators: dict[str, str]  # name → scrypt hash
    session_secret: bytes
    session_ttl_s: float
    estop_open: bool
    cookie_secure: bool = False
    #: Action kinds this server accepts (live: estop, reset, phase; replay: replay).
    actions: frozenset[str] = frozenset()
    #: Host names the page may be asked for (empty: any). Guards a loopback console against
    #: DNS rebinding: a foreign site's page resolving its own name to 127.0.0.1.
    allowed_hosts: frozenset[str] = frozenset()


LOOPBACK_NAMES = frozenset({"127.0.0.1", "localhost", "::1"})


def hosts_for(bind_host: str, configured: tuple[str, ...] = ()) -> frozenset[str]:
    """The host names to accept: those configured; for a loopback bind, the loopback names."""
    if configured:
        return frozenset(configured)
    if bind_host in LOOPBACK_NAMES or bind_host.startswith("127."):
        return LOOPBACK_NAMES | {bind_host}
    return frozenset()


class ConsoleApp:
    def __init__(self, settings: WebSettings, hub: Hub, actions: ActionQueue) -> None:
        self.settings = settings
        self.hub = hub
        self.actions = actions
        self.limiter = LoginLimiter()
        self._sockets: weakref.WeakSet[web.WebSocketResponse] = weakref.WeakSet()

    def build(self) -> web.Application:
        app = web.Application(middlewares=[self._guard], client_max_size=MAX_BODY_BYTES)
        app.router.add_get("/", self._index)
        app.router.add_static("/static/", static_dir(), follow_symlinks=False)
        app.router.add_get("/favicon.ico", self._no_icon)
        app.router.add_get("/ws", self._websocket)
        app.router.add_get("/api/session", self._session)
        app.router.add_get("/api/view", self._view)
        app.router.add_get("/api/picture/{panel}", self._picture)
        app.router.add_post("/api/login", self._login)
        app.router.add_post("/api/logout", self._logout)
        app.router.add_post("/api/estop", self._action_handler("estop"))
        app.router.add_post("/api/estop/reset", self._action_handler("reset"))
        app.router.add_post("/api/phase", self._action_handler("phase"))
        app.router.add_post("/api/replay", self._action_handler("replay"))
        app.on_startup.append(self._attach)
        app.on_shutdown.append(self._close_sockets)
        return app

    async def _attach(self, app: web.Application) -> None:
        self.hub.attach(asyncio.get_running_loop())

    # -- guards ----------------------------------------------------------------------------

    @staticmethod
    def _same_origin(request: web.Request) -> bool:
        origin = request.headers.get("Origin")
        if origin is None:
            return True  # not a browser's cross-site request (curl, tests)
        return urlsplit(origin).netloc == request.host

    @web.middleware
    async def _guard(
        self, request: web.Request, handler: Callable[[web.Request], Awaitable[web.StreamResponse]]
    ) -> web.StreamResponse:
        allowed = self.settings.allowed_hosts
        if allowed and urlsplit(f"//{request.host}").hostname not in allowed:
            return _error(421, f"this console answers to {', '.join(sorted(allowed))} only")
        if request.method == "POST":
            if not self._same_origin(request):
                return _error(403, "cross-origin request refused")
            if request.content_type != "application/json":
                return _error(415, "send JSON (Content-Type: application/json)")
        response = await handler(request)
        if not response.prepared:
            response.headers.update(SECURITY_HEADERS)
            if request.path.startswith("/api/"):
                response.headers["Cache-Control"] = "no-store"
        return response

    def operator(self, request: web.Request) -> str | None:
        name = operator_of(self.settings.session_secret, request.cookies.get(COOKIE), time.time())
        return name if name in self.settings.operators else None

    # -- pages and data ----------------------------------------------------------------------

    async def _index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(static_dir() / "index.html")

    async def _no_icon(self, request: web.Request) -> web.Response:
        return web.Response(status=204)

    async def _session(self, request: web.Request) -> web.Response:
        return web.json_response(
            {
                "mode": self.settings.mode,
                "operator": self.operator(request),
                "login_enabled": bool(self.settings.operators) and self.settings.mode == "live",
                "estop_open": self.settings.estop_open,
            }
        )

    async def _view(self, request: web.Request) -> web.Response:
        _, view_json, _ = self.hub.snapshot()
        return web.Response(text=view_json, content_type="application/json")

    async def _picture(self, request: web.Request) -> web.Response:
        _, _, pictures = self.hub.snapshot()
        picture = pictures.get(request.match_info["panel"])
        if picture is None:
            return _error(404, "no picture on that panel")
        return web.Response(body=picture.data, content_type=picture.mime)

    async def _websocket(self, request: web.Request) -> web.StreamResponse:
        if not self._same_origin(request):
            return _error(403, "cross-origin websocket refused")
        ws = web.WebSocketResponse(heartbeat=5.0, compress=False)
        await ws.prepare(request)
        self._sockets.add(ws)
        sender = asyncio.ensure_future(self._send_views(ws))
        try:
            async for message in ws:  # the page sends nothing; this notices it leaving
                if message.type == WSMsgType.ERROR:
                    break
        finally:
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await sender
        return ws

    async def _send_views(self, ws: web.WebSocketResponse) -> None:
        event = self.hub.subscribe()
        sent_version = -1
        sent_tokens: dict[str, int] = {}
        with contextlib.suppress(ConnectionError, RuntimeError):
            while not ws.closed:
                await event.wait()
                event.clear()
                version, view_json, pictures = self.hub.snapshot()
                if version == sent_version:
                    continue
                sent_version = version
                await ws.send_str(view_json)
                for index, panel in enumerate(PANELS):
                    picture = pictures.get(panel)
                    if picture is not None and sent_tokens.get(panel) != picture.token:
                        sent_tokens[panel] = picture.token
                        header = PICTURE_HEADER.pack(index, picture.token & 0xFFFFFFFF)
                        await ws.send_bytes(header + picture.data)

    async def _close_sockets(self, app: web.Application) -> None:
        for ws in list(self._sockets):
            await ws.close(code=1001, message=b"server shutting down")

    # -- sessions --------------------------------------------------------------------------

    async def _login(self, request: web.Request) -> web.Response:
        if self.settings.mode != "live" or not self.settings.operators:
            return _error(403, "operator login is not enabled on this console")
        client = request.remote or "?"
        now = time.time()
        if not self.limiter.allowed(client, now):
            return _error(429, "too many failed logins; wait a minute")
        body = await _json_body(request)
        if body is None:
            return _error(400, "send {operator, password}")
        name, password = body.get("operator"), body.get("password")
        if not isinstance(name, str) or not isinstance(password, str):
            return _error(400, "send {operator, password} as strings")
        stored = self.settings.operators.get(name)
        # Hash even for an unknown name, so the answer's timing does not tell names apart.
        known = stored is not None and NAME_PATTERN.match(name) is not None
        ok = await asyncio.get_running_loop().run_in_executor(
            None, verify_password, password, stored if known and stored else DUMMY_HASH
        )
        if not (known and ok):
            self.limiter.failed(client, now)
            log.warning("failed console login for %r from %s", name, client)
            return _error(401, "wrong operator name or password")
        self.limiter.succeeded(client)
        token = issue_token(self.settings.session_secret, name, now, self.settings.session_ttl_s)
        response = web.json_response({"operator": name})
        response.set_cookie(
            COOKIE,
            token,
            max_age=round(self.settings.session_ttl_s),
            httponly=True,
            samesite="Strict",
            secure=self.settings.cookie_secure,
            path="/",
        )
        log.info("operator %s logged in from %s", name, client)
        return response

    async def _logout(self, request: web.Request) -> web.Response:
        response = web.json_response({"operator": None})
        response.del_cookie(COOKIE, path="/")
        return response

    # -- actions ---------------------------------------------------------------------------

    def _action_handler(self, kind: str) -> Callable[[web.Request], Awaitable[web.Response]]:
        async def handle(request: web.Request) -> web.Response:
            return await self._action(kind, request)

        return handle

    async def _action(self, kind: str, request: web.Request) -> web.Response:
        if kind not in self.settings.actions:
            return _error(403, f"{kind}: not available on this console ({self.settings.mode})")
        operator = self.operator(request)
        open_estop = kind == "estop" and self.settings.estop_open
        if operator is None and not open_estop and kind != "replay":
            return _error(403, "log in as an operator first")
        body = await _json_body(request)
        if body is None:
            return _error(400, "send a JSON object")
        action = Action(kind, operator or "console-viewer", body)
        if not self.actions.submit(action):
            return _error(503, "too many requests pending")
        try:
            message = await asyncio.wait_for(asyncio.wrap_future(action.result), ACTION_TIMEOUT_S)
        except TimeoutError:
            return _error(504, "the console's loop did not answer")
        except ValueError as exc:  # ActionRefusedError and bad arguments
            return _error(409, str(exc))
        return web.json_response({"ok": True, "message": message})


def _error(status: int, why: str) -> web.Response:
    response = web.json_response({"ok": False, "error": why}, status=status)
    response.headers.update(SECURITY_HEADERS)
    return response


async def _json_body(request: web.Request) -> dict[str, Any] | None:
    try:
        body = await request.json()
    except (json.JSONDecodeError, UnicodeDecodeError, web.HTTPException):
        return None
    return body if isinstance(body, dict) else None


# --- the server thread --------------------------------------------------------------------


class WebServer:
    """Serves an application on ``host:port`` from a thread of its own."""

    def __init__(self, app: web.Application, hub: Hub, host: str, port: int) -> None:
        self._app = app
        self._hub = hub
        self._host = host
        self._port = port
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._runner: web.AppRunner | None = None
        self.port: int | None = None
        self._thread = threading.Thread(target=self._run, name="console-web", daemon=True)

    def start(self, timeout_s: float = 10.0) -> int:
        """Start serving; returns the port (useful with port 0). Raises if it cannot bind."""
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise RuntimeError("the console's web server did not start")
        if self._error is not None:
            raise RuntimeError(f"cannot serve on {self._host}:{self._port}: {self._error}")
        assert self.port is not None
        return self.port

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._serve())
        except BaseException as exc:  # reported to start(); the thread ends
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        self._loop.run_forever()
        self._loop.run_until_complete(self._cleanup())
        self._loop.close()

    async def _serve(self) -> None:
        self._runner = web.AppRunner(self._app, shutdown_timeout=1.0, access_log=None)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self._host, self._port)
        await site.start()
        server = site._server
        sockets = getattr(server, "sockets", None) or []
        self.port = sockets[0].getsockname()[1] if sockets else self._port

    async def _cleanup(self) -> None:
        if self._runner is not None:
            await self._runner.cleanup()

    def stop(self, timeout_s: float = 5.0) -> None:
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.warning("the web server thread did not stop in %.0f s", timeout_s)
