"""``bris bench console``: what the console costs and how late the page sees a frame.

- ``render``: one full view (both cameras, guidance, phase, safety, backbone, 10 faults,
  services) built by the core and serialised to JSON, as the loop does at 30 Hz;
- ``websocket``: the web server on its own thread (as in the service) and one page on a
  loopback websocket; views with a camera picture (the synthetic FOB JPEG) handed to the
  hub at 30 Hz; latency from the hand-over to the page receiving the picture, and how many
  the page got.
"""

from __future__ import annotations

import asyncio
import json
import statistics
import sys
import threading
import time
from typing import Any

import numpy as np

from bris.schemas import messages as m
from bris.schemas.base import Header
from bris.services.console.core import NS_PER_S, ConsoleCore, ConsoleLimits, Picture, Stream
from bris.services.console.web import (
    PICTURE_HEADER,
    ActionQueue,
    ConsoleApp,
    Hub,
    WebServer,
    WebSettings,
)
from bris.services.synthetic.core import camera_loop

RATE_HZ = 30.0


def _percentiles(samples_us: list[float]) -> dict[str, float]:
    if not samples_us:
        return {"n": 0}
    ordered = sorted(samples_us)
    p99 = ordered[min(len(ordered) - 1, round(0.99 * (len(ordered) - 1)))]
    return {
        "n": len(ordered),
        "p50_us": round(statistics.median(ordered), 1),
        "p99_us": round(p99, 1),
    }


def full_core(jpeg: bytes) -> ConsoleCore:
    core = ConsoleCore(ConsoleLimits())
    h = Header(source="bench", seq=0, stamp_ns=0)

    def image(camera: m.CameraId) -> m.ImageFrame:
        return m.ImageFrame(
            header=h,
            camera=camera,
            encoding=m.ImageEncoding.JPEG,
            width_px=640,
            height_px=480,
            data=jpeg,
        )

    core.put(Stream.FOB, image(m.CameraId.FOB), 0)
    core.put(Stream.MOUTHPIECE, image(m.CameraId.MOUTHPIECE), 0)
    core.put(
        Stream.ASSESSMENT,
        m.AirwayAssessment(
            header=h,
            frame_seq=0,
            frame_stamp_ns=0,
            carina_distance_m=0.02,
            zone=m.Zone.II,
            cue=m.Cue.MAINTAIN,
            lumen_center_px=np.array([330.0, 250.0]),
            misalignment_px=np.array([10.0, 10.0]),
            confidence=0.9,
            carina_detected=True,
            backend="bench",
        ),
        0,
    )
    core.put(
        Stream.PHASE,
        m.ProcedurePhase(
            header=h,
            phase=m.Phase.NAVIGATION,
            entered_ns=0,
            allowed_next=(m.Phase.TARGET_REACHED, m.Phase.ABORTED),
        ),
        0,
    )
    core.put(
        Stream.SAFETY, m.SafetyState(header=h, level=m.SafetyLevel.ARMED, estop_latched=False), 0
    )
    points = np.zeros((m.BACKBONE_POINTS, 3))
    points[:, 2] = np.linspace(0.0, 0.12, m.BACKBONE_POINTS)
    core.put(Stream.BACKBONE, m.Backbone(header=h, points_m=points), 0)
    for i in range(10):
        core.put_fault(
            m.Fault(
                header=h,
                code=f"fault_{i}",
                severity=m.Severity.WARNING,
                component="bench",
                message="a fault",
                active=True,
            ),
            0,
        )
    for name in ("camera", "perception", "supervisor", "arm-driver", "console"):
        core.put_alive(name, True)
    return core


def bench_render(core: ConsoleCore, seconds: float) -> tuple[dict[str, float], int]:
    samples: list[float] = []
    size = 0
    deadline = time.perf_counter() + seconds
    now = 0
    while time.perf_counter() < deadline:
        now += NS_PER_S // 100
        t0 = time.perf_counter_ns()
        text = core.render(now % NS_PER_S).view.model_dump_json()
        samples.append((time.perf_counter_ns() - t0) / 1e3)
        size = len(text)
    return _percentiles(samples), size


def bench_websocket(jpeg: bytes, seconds: float) -> dict[str, Any]:
    import aiohttp

    hub = Hub()
    settings = WebSettings(
        mode="live", operators={}, session_secret=b"bench", session_ttl_s=1.0, estop_open=False
    )
    server = WebServer(ConsoleApp(settings, hub, ActionQueue()).build(), hub, "127.0.0.1", 0)
    port = server.start()
    sent: dict[int, int] = {}
    latencies: list[float] = []
    done = threading.Event()

    def publisher() -> None:
        token = 0
        period = 1.0 / RATE_HZ
        next_t = time.perf_counter()
        while not done.is_set():
            token += 1
            sent[token] = time.perf_counter_ns()
            hub.publish(json.dumps({"token": token}), {"fob": Picture(token, "image/jpeg", jpeg)})
            next_t += period
            time.sleep(max(0.0, next_t - time.perf_counter()))

    async def page() -> None:
        async with (
            aiohttp.ClientSession() as session,
            session.ws_connect(f"http://127.0.0.1:{port}/ws") as ws,
        ):
            thread = threading.Thread(target=publisher, daemon=True)
            thread.start()
            end = time.perf_counter() + seconds
            while time.perf_counter() < end:
                try:
                    message = await ws.receive(timeout=1.0)
                except TimeoutError:
                    continue
                if message.type == aiohttp.WSMsgType.BINARY:
                    _, token = PICTURE_HEADER.unpack_from(message.data)
                    if token in sent:
                        latencies.append((time.perf_counter_ns() - sent[token]) / 1e3)
            done.set()
            thread.join(2.0)

    try:
        asyncio.run(page())
    finally:
        server.stop()
    return {
        "published": len(sent),
        "received": len(latencies),
        "picture_bytes": len(jpeg),
        "latency": _percentiles(latencies),
    }


def main(as_json: bool, seconds: float | None) -> int:
    seconds = seconds or 5.0
    jpeg = camera_loop(m.CameraId.FOB, frames=1)[0]
    print(f"bench console: render for {seconds / 2:.1f} s", file=sys.stderr)
    render, view_bytes = bench_render(full_core(jpeg), seconds / 2)
    print(f"bench console: websocket at {RATE_HZ:.0f} Hz for {seconds:.1f} s", file=sys.stderr)
    socket = bench_websocket(jpeg, seconds)
    result = {"render": {**render, "view_bytes": view_bytes}, "websocket": socket}
    if as_json:
        print(json.dumps(result))
    else:
        r, w = result["render"], socket["latency"]
        print(f"render + JSON: p50 {r.get('p50_us')} µs, p99 {r.get('p99_us')} µs, {view_bytes} B")
        print(
            f"websocket: {socket['received']}/{socket['published']} pictures, "
            f"hand-over → page p50 {w.get('p50_us')} µs, p99 {w.get('p99_us')} µs"
        )
    return 0
