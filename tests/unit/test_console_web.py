"""The console's web layer in-process (aiohttp test server): who may do what, the guards on
every POST, and the websocket's views and pictures."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Awaitable, Callable

from aiohttp import WSMsgType
from aiohttp.test_utils import TestClient, TestServer

from bris.services.console.auth import hash_password
from bris.services.console.core import ActionRefusedError, Picture
from bris.services.console.web import (
    COOKIE,
    PICTURE_HEADER,
    Action,
    ActionQueue,
    ConsoleApp,
    Hub,
    WebSettings,
    hosts_for,
)

PASSWORD = "s3cret-operator"
OPERATORS = {"alice": hash_password(PASSWORD, n=2**4, r=1, p=1)}
JSON = {"Content-Type": "application/json"}

Body = Callable[[TestClient, list[Action]], Awaitable[None]]


def settings(**changes: object) -> WebSettings:
    base: dict[str, object] = {
        "mode": "live",
        "operators": OPERATORS,
        "session_secret": b"x" * 32,
        "session_ttl_s": 60.0,
        "estop_open": True,
        "actions": frozenset({"estop", "reset", "phase"}),
    }
    base.update(changes)
    return WebSettings(**base)  # type: ignore[arg-type]


def run(body: Body, web_settings: WebSettings | None = None, hub: Hub | None = None) -> None:
    """Serve the app and answer its actions as the service loop would."""

    async def main() -> None:
        queue = ActionQueue()
        app = ConsoleApp(web_settings or settings(), hub or Hub(), queue).build()
        seen: list[Action] = []

        async def service_loop() -> None:
            while True:
                for action in queue.drain():
                    seen.append(action)
                    if action.args.get("target") == "railroading":
                        action.result.set_exception(ActionRefusedError("not allowed now"))
                    else:
                        action.result.set_result(f"{action.kind} done")
                await asyncio.sleep(0.005)

        loop_task = asyncio.ensure_future(service_loop())
        async with TestClient(TestServer(app)) as client:
            await body(client, seen)
        loop_task.cancel()

    asyncio.run(main())


async def login(client: TestClient, password: str = PASSWORD) -> int:
    response = await client.post(
        "/api/login", data=json.dumps({"operator": "alice", "password": password}), headers=JSON
    )
    return response.status


def test_page_and_static_files_with_security_headers() -> None:
    async def body(client: TestClient, seen: list[Action]) -> None:
        page = await client.get("/")
        assert page.status == 200
        assert "E-STOP" in await page.text()
        assert "frame-ancestors 'none'" in page.headers["Content-Security-Policy"]
        assert page.headers["X-Frame-Options"] == "DENY"
        script = await client.get("/static/console.js")
        assert script.status == 200 and "WebSocket" in await script.text()
        assert (await client.get("/static/../service.py")).status in (403, 404)

    run(body)


def test_viewer_is_read_only_but_may_engage_the_estop() -> None:
    async def body(client: TestClient, seen: list[Action]) -> None:
        session = await (await client.get("/api/session")).json()
        assert session == {
            "mode": "live",
            "operator": None,
            "login_enabled": True,
            "estop_open": True,
        }
        phase = await client.post("/api/phase", data='{"target": "navigation"}', headers=JSON)
        assert phase.status == 403 and "log in" in (await phase.json())["error"]
        reset = await client.post("/api/estop/reset", data="{}", headers=JSON)
        assert reset.status == 403
        estop = await client.post("/api/estop", data="{}", headers=JSON)
        assert estop.status == 200 and (await estop.json())["message"] == "estop done"
        assert [(a.kind, a.operator) for a in seen] == [("estop", "console-viewer")]

    run(body)


def test_estop_can_require_a_login() -> None:
    async def body(client: TestClient, seen: list[Action]) -> None:
        assert (await client.post("/api/estop", data="{}", headers=JSON)).status == 403
        assert await login(client) == 200
        assert (await client.post("/api/estop", data="{}", headers=JSON)).status == 200
        assert [a.operator for a in seen] == ["alice"]

    run(body, settings(estop_open=False))


def test_operator_session_confirms_phases() -> None:
    async def body(client: TestClient, seen: list[Action]) -> None:
        assert await login(client, "wrong") == 401
        response = await client.post(
            "/api/login",
            data=json.dumps({"operator": "alice", "password": PASSWORD}),
            headers=JSON,
        )
        assert response.status == 200
        set_cookie = response.headers["Set-Cookie"]
        assert set_cookie.startswith(f"{COOKIE}=alice.")
        assert "HttpOnly" in set_cookie and "SameSite=Strict" in set_cookie
        assert PASSWORD not in set_cookie
        session = await (await client.get("/api/session")).json()
        assert session["operator"] == "alice"
        ok = await client.post("/api/phase", data='{"target": "navigation"}', headers=JSON)
        assert ok.status == 200
        refused = await client.post("/api/phase", data='{"target": "railroading"}', headers=JSON)
        assert refused.status == 409 and (await refused.json())["error"] == "not allowed now"
        assert (seen[0].kind, seen[0].operator, seen[0].args) == (
            "phase",
            "alice",
            {"target": "navigation"},
        )
        await client.post("/api/logout", data="{}", headers=JSON)
        after = await client.post("/api/phase", data='{"target": "navigation"}', headers=JSON)
        assert after.status == 403

    run(body)


def test_forged_cookie_is_a_viewer() -> None:
    async def body(client: TestClient, seen: list[Action]) -> None:
        client.session.cookie_jar.update_cookies({COOKIE: "alice.9999999999.forged"})
        session = await (await client.get("/api/session")).json()
        assert session["operator"] is None

    run(body)


def test_failed_logins_are_limited() -> None:
    async def body(client: TestClient, seen: list[Action]) -> None:
        statuses = [await login(client, "wrong") for _ in range(6)]
        assert statuses == [401] * 5 + [429]
        assert await login(client) == 429  # even the right password, for a while

    run(body)


def test_post_guards() -> None:
    async def body(client: TestClient, seen: list[Action]) -> None:
        cross = await client.post(
            "/api/estop", data="{}", headers={**JSON, "Origin": "http://evil.example"}
        )
        assert cross.status == 403
        form = await client.post("/api/estop", data="a=1")
        assert form.status == 415
        same = await client.post(
            "/api/estop", data="{}", headers={**JSON, "Origin": str(client.make_url("/"))[:-1]}
        )
        assert same.status == 200
        junk = await client.post("/api/estop", data="[1, 2]", headers=JSON)
        assert junk.status == 400
        assert len(seen) == 1

    run(body)


def test_replay_server_takes_only_replay_actions() -> None:
    async def body(client: TestClient, seen: list[Action]) -> None:
        assert (await client.post("/api/estop", data="{}", headers=JSON)).status == 403
        assert await login(client) == 403
        ok = await client.post("/api/replay", data='{"action": "play"}', headers=JSON)
        assert ok.status == 200

    run(body, settings(mode="replay", actions=frozenset({"replay"})))


def test_websocket_gets_views_and_changed_pictures_only() -> None:
    hub = Hub()
    jpeg = b"\xff\xd8fake"

    async def body(client: TestClient, seen: list[Action]) -> None:
        assert (await client.get("/ws", headers={"Origin": "http://evil.example"})).status == 403
        hub.publish('{"n": 1}', {"fob": Picture(7, "image/jpeg", jpeg)})
        ws = await client.ws_connect("/ws")
        first = await ws.receive(timeout=5)
        assert first.type == WSMsgType.TEXT and json.loads(first.data) == {"n": 1}
        picture = await ws.receive(timeout=5)
        assert picture.type == WSMsgType.BINARY
        panel, token = PICTURE_HEADER.unpack_from(picture.data)
        assert (panel, token) == (0, 7) and picture.data[PICTURE_HEADER.size :] == jpeg
        # Same picture token: the next view goes out without the picture again.
        hub.publish('{"n": 2}', {"fob": Picture(7, "image/jpeg", jpeg)})
        second = await ws.receive(timeout=5)
        assert json.loads(second.data) == {"n": 2}
        hub.publish('{"n": 3}', {"mouthpiece": Picture(1, "image/jpeg", jpeg)})
        assert json.loads((await ws.receive(timeout=5)).data) == {"n": 3}
        mouth = await ws.receive(timeout=5)
        assert PICTURE_HEADER.unpack_from(mouth.data) == (1, 1)
        await ws.close()
        view = await client.get("/api/view")
        assert await view.json() == {"n": 3}
        assert (await client.get("/api/picture/mouthpiece")).status == 200
        assert (await client.get("/api/picture/fob")).status == 404

    run(body, hub=hub)


def test_hosts_for_a_loopback_bind() -> None:
    assert hosts_for("127.0.0.1") >= {"127.0.0.1", "localhost"}
    assert hosts_for("0.0.0.0") == frozenset()
    assert hosts_for("0.0.0.0", ("console.or.local",)) == {"console.or.local"}


def test_foreign_host_names_are_refused() -> None:
    """DNS rebinding: another site's name resolving to the console's address."""

    async def body(client: TestClient, seen: list[Action]) -> None:
        assert (await client.get("/")).status == 200  # the test client asks for 127.0.0.1
        rebound = await client.get("/api/view", headers={"Host": "evil.example:8080"})
        assert rebound.status == 421
        estop = await client.post("/api/estop", data="{}", headers={**JSON, "Host": "evil.example"})
        assert estop.status == 421 and not seen

    run(body, settings(allowed_hosts=hosts_for("127.0.0.1")))
