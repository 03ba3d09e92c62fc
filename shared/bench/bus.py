"""``bris bench bus``: a backbone message, publish → callback in another process, on loopback.

Typed (pydantic model → msgpack → Zenoh → decode + validate) against raw Zenoh bytes of
the same size with the same QoS, interleaved in one run so both see the same machine.
Goal (DESIGN.md budgets): ``ratio_p99`` = typed p99 / raw p99 ≤ 2.0.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Callable

import numpy as np

from bris.schemas.messages import BACKBONE_POINTS
from bris.schemas.topics import Topics, bench_key, liveliness_key
from bris.shared import codec
from bris.shared.bench.bus_receiver import RAW_NAME, STAMP
from bris.shared.bench.stats import percentile_us
from bris.shared.bus import Bus, ZenohSettings, ZenohTransport
from bris.shared.launch import LOOPBACK, free_tcp_port
from bris.shared.output import print_figures

RIG = "bench"
PAIRS_PER_S = 200  # one typed + one raw sample per tick: 4x the backbone's 50 Hz
WARMUP = 100  # samples of each kind left out of the figures (connection set-up, caches)
DEFAULT_SECONDS = 10.0


def _wait(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"bench bus: timed out waiting for {what}")
        time.sleep(0.01)


def run(seconds: float) -> dict[str, float | int]:
    count = WARMUP + max(100, int(seconds * PAIRS_PER_S))
    endpoint = f"tcp/{LOOPBACK}:{free_tcp_port()}"
    bus = Bus(ZenohTransport(ZenohSettings(listen=(endpoint,))), rig=RIG, source="bench-tx")
    receiver = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bris.shared.bench.bus_receiver",
            "--connect",
            endpoint,
            "--count",
            str(count),
            "--rig",
            RIG,
        ],
        stdout=subprocess.PIPE,
    )
    try:
        alive = threading.Event()

        def on_liveliness(key: str, up: bool) -> None:
            if up:
                alive.set()

        bus.watch_liveliness(liveliness_key(RIG, "bench-rx"), on_liveliness)
        typed = bus.publisher(Topics.BACKBONE)
        raw = bus.transport.publisher(
            bench_key(RIG, RAW_NAME), "zenoh/bytes", Bus.qos(Topics.BACKBONE)
        )
        _wait(lambda: alive.is_set() and typed.has_subscribers(), 20.0, "the receiver")
        _wait(raw.has_subscribers, 20.0, "the raw subscriber")
        points = np.random.default_rng(0).normal(0.0, 0.05, (BACKBONE_POINTS, 3))
        payload_size = len(codec.encode(typed.topic.model(header=typed.header(), points_m=points)))
        padding = bytes(payload_size - STAMP.size)
        period_s = 1.0 / PAIRS_PER_S
        next_tick = time.monotonic()
        for _ in range(count):
            typed.send(points_m=points)
            raw.put(STAMP.pack(time.monotonic_ns()) + padding)
            next_tick += period_s
            time.sleep(max(0.0, next_tick - time.monotonic()))
        out, _ = receiver.communicate(timeout=60)
    finally:
        if receiver.poll() is None:
            receiver.kill()
        bus.close()
    result = json.loads(out)
    typed_ns, raw_ns = result["typed_ns"][WARMUP:], result["raw_ns"][WARMUP:]
    typed_p99, raw_p99 = percentile_us(typed_ns, 99), percentile_us(raw_ns, 99)
    return {
        "payload_bytes": payload_size,
        "samples": min(len(typed_ns), len(raw_ns)),
        "typed_p50_us": round(percentile_us(typed_ns, 50), 1),
        "typed_p99_us": round(typed_p99, 1),
        "raw_p50_us": round(percentile_us(raw_ns, 50), 1),
        "raw_p99_us": round(raw_p99, 1),
        "ratio_p99": round(typed_p99 / raw_p99, 3),
        "complete": bool(result["complete"]),
    }


def main(as_json: bool, seconds: float | None) -> int:
    seconds = DEFAULT_SECONDS if seconds is None else seconds
    if seconds <= 0:
        print("bris bench bus: --seconds must be > 0", file=sys.stderr)
        return 2
    print(
        f"bris bench bus: {seconds:.0f} s of typed+raw pairs at {PAIRS_PER_S} Hz", file=sys.stderr
    )
    figures = run(seconds)
    print_figures(figures, as_json)
    return 0
