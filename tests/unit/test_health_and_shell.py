"""Health from stream counters, and the service shell run in lockstep on a memory bus."""

from __future__ import annotations

import itertools
import logging
import os
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest
from pydantic import ValidationError

from bris.schemas import messages as m
from bris.schemas.topics import Topics, liveliness_key, liveliness_pattern
from bris.shared import codec
from bris.shared.bus import Bus, MemoryNetwork, MemoryTransport, QueueReader, StreamCounters
from bris.shared.clock import ManualClock
from bris.shared.config import ServiceConfig
from bris.shared.health import HealthTracker
from bris.shared.service import (
    Runtime,
    ServiceDefinition,
    ServiceHost,
    apply_realtime_priority,
    stop_worker,
)
from tests import bus_samples as samples
from tests.shell_probe_service import NAME, ProbeConfig, ProbeNode

MS = 1_000_000
S = 1_000_000_000
BACKBONE_KEY = Topics.BACKBONE.key("rig1")
HEALTH_KEY = Topics.HEALTH.key("rig1", NAME)

# --- HealthTracker --------------------------------------------------------------------------


def test_stream_rates_over_each_period(manual_clock: ManualClock) -> None:
    tracker = HealthTracker(start_mono_ns=manual_clock.monotonic_ns())
    sensor = StreamCounters("bris/rig1/sense/backbone", "in")
    command = StreamCounters("bris/rig1/cmd/tendon/request", "out")

    sensor.count, command.count = 50, 10
    manual_clock.advance(1.0)
    first = tracker.streams([sensor, command], manual_clock.monotonic_ns())
    assert [(s.direction, s.key, s.count, s.rate_hz) for s in first] == [
        ("in", "bris/rig1/sense/backbone", 50, 50.0),
        ("out", "bris/rig1/cmd/tendon/request", 10, 10.0),
    ]

    sensor.count = 75
    manual_clock.advance(0.5)
    [second_in, second_out] = tracker.streams([sensor, command], manual_clock.monotonic_ns())
    assert second_in.rate_hz == pytest.approx(50.0)  # 25 in half a second
    assert second_out.rate_hz == 0.0  # nothing new
    assert second_in.count == 75  # counts are totals


def test_rejects_and_drops_are_reported_and_degrade_for_one_period(
    manual_clock: ManualClock,
) -> None:
    tracker = HealthTracker(start_mono_ns=manual_clock.monotonic_ns())
    stream = StreamCounters("k", "in", count=3, dropped=2)
    stream.reject(codec.RejectReason.INVALID)
    stream.reject(codec.RejectReason.INVALID)
    stream.reject(codec.RejectReason.OVERSIZE)
    manual_clock.advance(1.0)
    [health] = tracker.streams([stream], manual_clock.monotonic_ns())
    assert (health.rejected, health.dropped) == (3, 2)
    assert tracker.recent_rejects == 3
    assert tracker.state(stopping=False) is m.HealthState.DEGRADED
    manual_clock.advance(1.0)
    [health] = tracker.streams([stream], manual_clock.monotonic_ns())
    assert health.rejected == 3  # still the total
    assert tracker.recent_rejects == 0
    assert tracker.state(stopping=False) is m.HealthState.RUNNING
    assert tracker.state(stopping=True) is m.HealthState.STOPPING


def test_loop_rate_and_uptime(manual_clock: ManualClock) -> None:
    start = manual_clock.monotonic_ns()
    tracker = HealthTracker(start_mono_ns=start)
    assert tracker.loop_rate_hz(0, start) == 0.0  # no time has passed: no division by zero
    manual_clock.advance(2.0)
    assert tracker.loop_rate_hz(100, manual_clock.monotonic_ns()) == pytest.approx(50.0)
    manual_clock.advance(1.0)
    assert tracker.loop_rate_hz(110, manual_clock.monotonic_ns()) == pytest.approx(10.0)
    assert tracker.uptime_s(manual_clock.monotonic_ns()) == pytest.approx(3.0)
    assert tracker.uptime_s(start - 5) == 0.0


def test_a_stream_that_appears_later_is_rated_from_the_start(manual_clock: ManualClock) -> None:
    tracker = HealthTracker(start_mono_ns=manual_clock.monotonic_ns())
    manual_clock.advance(1.0)
    assert tracker.streams([], manual_clock.monotonic_ns()) == ()
    late = StreamCounters("late", "in", count=20)
    manual_clock.advance(1.0)
    [health] = tracker.streams([late], manual_clock.monotonic_ns())
    assert health.rate_hz == pytest.approx(10.0)


# --- ServiceHost in lockstep ----------------------------------------------------------------


@dataclass
class Rig:
    """A host's network, clock, an observer bus and a sender bus."""

    network: MemoryNetwork
    clock: ManualClock
    observer: Bus
    sender: Bus
    health: QueueReader[m.ServiceHealth]

    def bus(self, source: str) -> Bus:
        return Bus(MemoryTransport(self.network), rig="rig1", source=source, clock=self.clock)


@pytest.fixture
def rig(memory_network: MemoryNetwork, manual_clock: ManualClock) -> Iterator[Rig]:
    observer = Bus(
        MemoryTransport(memory_network), rig="rig1", source="observer", clock=manual_clock
    )
    sender = Bus(MemoryTransport(memory_network), rig="rig1", source="sensor", clock=manual_clock)
    health = observer.queue(Topics.HEALTH, maxlen=1000, name=NAME)
    try:
        yield Rig(memory_network, manual_clock, observer, sender, health)
    finally:
        observer.close()
        sender.close()


def make_host(
    rig: Rig,
    on_step: Callable[[ProbeNode, int], None] | None = None,
    **config: float | str,
) -> ServiceHost[ProbeConfig]:
    nodes: list[ProbeNode] = []

    def build(cfg: ProbeConfig, runtime: Runtime) -> ProbeNode:
        node = ProbeNode(cfg, runtime, None if on_step is None else lambda now: on_step(node, now))
        nodes.append(node)
        return node

    definition = ServiceDefinition(NAME, "probe", ProbeConfig, build)
    return ServiceHost(definition, ProbeConfig(**config), rig.bus(NAME), rig.clock)


def stop_after(
    steps: int, then: Callable[[ProbeNode, int], None] | None = None
) -> Callable[[ProbeNode, int], None]:
    def on_step(node: ProbeNode, now: int) -> None:
        if then is not None:
            then(node, now)
        if len(node.steps) >= steps:
            node.runtime.stop.set()

    return on_step


def probe(host: ServiceHost[ProbeConfig]) -> ProbeNode:
    assert isinstance(host.node, ProbeNode)
    return host.node


def test_host_ticks_the_node_at_loop_hz(rig: Rig) -> None:
    start = rig.clock.monotonic_ns()
    host = make_host(rig, stop_after(100), loop_hz=50.0)
    host.run()
    node = probe(host)
    assert host.iterations == 100
    assert len(node.steps) == 100
    assert {b - a for a, b in itertools.pairwise(node.steps)} == {20 * MS}
    assert node.steps[0] == start
    assert host.deadline_misses == 0
    host.close()


def test_host_publishes_health_at_its_period_with_streams(rig: Rig) -> None:
    feed = rig.sender.publisher(Topics.BACKBONE)
    bad_at_step = 60  # 1.18 s in: counted in the health at 2 s

    def on_step(node: ProbeNode, now: int) -> None:
        feed.send(points_m=samples.backbone_points())
        if len(node.steps) == bad_at_step:
            rig.sender.put_raw(
                BACKBONE_KEY,
                samples.backbone_with_nan(),
                codec.encoding_for(m.Backbone),
                Topics.BACKBONE,
            )

    host = make_host(rig, stop_after(200, on_step), loop_hz=50.0, health_period_s=1.0)
    host.run()  # 4 s of manual time, in no time
    health = rig.health.drain()
    assert [h.header.stamp_ns - health[0].header.stamp_ns for h in health] == [0, S, 2 * S, 3 * S]
    assert [h.state for h in health] == [
        m.HealthState.RUNNING,
        m.HealthState.RUNNING,
        m.HealthState.DEGRADED,  # the period with the bad sample
        m.HealthState.RUNNING,
    ]
    assert [h.header.seq for h in health] == [0, 1, 2, 3]
    at_1s = health[1]
    assert at_1s.service == NAME
    assert at_1s.loop_rate_hz == pytest.approx(50.0)
    assert at_1s.uptime_s == pytest.approx(1.0)
    assert at_1s.deadline_misses == 0
    streams = {(s.key, s.direction): s for s in at_1s.streams}
    assert set(streams) == {(BACKBONE_KEY, "in"), (HEALTH_KEY, "out")}
    backbone = streams[(BACKBONE_KEY, "in")]
    assert backbone.count == 51  # one a step, the health published after the step
    assert backbone.rate_hz == pytest.approx(50.0)
    assert (backbone.rejected, backbone.dropped) == (0, 0)
    assert streams[(HEALTH_KEY, "out")].count == 1
    at_2s = {s.key: s for s in health[2].streams}[BACKBONE_KEY]
    at_3s = {s.key: s for s in health[3].streams}[BACKBONE_KEY]
    assert (at_2s.rejected, at_3s.rejected) == (1, 1)
    assert at_3s.count == 151
    # Fed at the end of each step, taken at the start of the next: every one but the last.
    assert probe(host).received == 199
    host.close()


def test_liveliness_declared_and_withdrawn_on_close(rig: Rig) -> None:
    alive: list[tuple[str, bool]] = []
    rig.observer.watch_liveliness(liveliness_pattern("rig1"), lambda k, a: alive.append((k, a)))
    host = make_host(rig)
    assert alive == [(liveliness_key("rig1", NAME), True)]
    host.close()
    assert alive == [(liveliness_key("rig1", NAME), True), (liveliness_key("rig1", NAME), False)]
    assert probe(host).closed


def test_overrunning_steps_count_deadline_misses_and_rephase(rig: Rig) -> None:
    def overrun_every_other(node: ProbeNode, now: int) -> None:
        if len(node.steps) % 2 == 0:
            rig.clock.advance_ns(30 * MS)  # a 30 ms step in a 20 ms period

    host = make_host(rig, stop_after(10, overrun_every_other), loop_hz=50.0)
    host.run()
    node = probe(host)
    assert host.deadline_misses == 5
    gaps = [b - a for a, b in itertools.pairwise(node.steps)]
    # Re-phased from the end of the overrun, no burst to catch up: 20 ms, then 30 ms.
    assert gaps == [20 * MS, 30 * MS] * 4 + [20 * MS]
    host.publish_health(stopping=False)
    assert rig.health.drain()[-1].deadline_misses == 5
    host.close()


def test_close_publishes_a_final_stopping_health(rig: Rig) -> None:
    host = make_host(rig, stop_after(3))
    host.run()
    assert [h.state for h in rig.health.drain()] == [m.HealthState.RUNNING]
    host.close()
    [final] = rig.health.drain()
    assert final.state is m.HealthState.STOPPING
    assert final.service == NAME
    assert probe(host).closed


def test_the_node_gets_the_bus_clock_and_name(rig: Rig) -> None:
    host = make_host(rig)
    runtime = probe(host).runtime
    assert runtime.service == NAME
    assert runtime.clock is rig.clock
    assert runtime.stop is host.stop
    assert runtime.bus.source == NAME
    host.close()


def test_an_instance_name_names_liveliness_health_and_the_runtime(rig: Rig) -> None:
    """One service run twice (camera-fob, camera-mouthpiece) stays two on the bus."""
    alive: list[tuple[str, bool]] = []
    rig.observer.watch_liveliness(liveliness_pattern("rig1"), lambda k, a: alive.append((k, a)))
    health = rig.observer.queue(Topics.HEALTH, maxlen=10, name="probe-b")
    host = make_host(rig, instance="probe-b")
    host.tick()
    assert alive == [(liveliness_key("rig1", "probe-b"), True)]
    report = health.pop()
    assert report is not None and report.service == "probe-b"
    assert probe(host).runtime.service == "probe-b"
    host.close()


def test_realtime_priority_0_leaves_the_scheduler_alone() -> None:
    before = os.sched_getscheduler(0)
    assert not apply_realtime_priority(0)
    assert os.sched_getscheduler(0) == before


def test_realtime_priority_makes_the_calling_thread_fifo_or_says_why_not(
    caplog: pytest.LogCaptureFixture,
) -> None:
    # in a thread of its own: on Linux the policy is per thread, so the test process stays
    seen: list[tuple[bool, int]] = []

    def apply() -> None:
        seen.append((apply_realtime_priority(5), os.sched_getscheduler(0)))

    worker = threading.Thread(target=apply)
    worker.start()
    worker.join()
    applied, policy = seen[0]
    if applied:
        assert policy == os.SCHED_FIFO
    else:  # an unprivileged run: a warning, and the thread scheduled as before
        assert policy == os.SCHED_OTHER
        assert "real-time priority 5 not applied" in caplog.text
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_a_refused_realtime_priority_is_a_warning_not_a_failure(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    def refuse(pid: int, policy: int, param: object) -> None:
        raise PermissionError("Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    assert not apply_realtime_priority(10)
    assert "not applied: Operation not permitted" in caplog.text


def test_realtime_priority_is_validated() -> None:
    with pytest.raises(ValidationError):
        ServiceConfig(realtime_priority=99)
    assert ServiceConfig(realtime_priority=20).realtime_priority == 20


def test_stop_worker_wakes_and_joins_a_worker_and_bounds_a_hung_one(
    caplog: pytest.LogCaptureFixture,
) -> None:
    closing, wake = threading.Event(), threading.Event()

    def worker() -> None:
        while not closing.is_set():
            wake.wait(10.0)  # would sleep 10 s without the wake
            wake.clear()

    thread = threading.Thread(target=worker)
    thread.start()
    began = time.monotonic()
    stop_worker(thread, closing, wake, "the test worker")
    assert not thread.is_alive() and time.monotonic() - began < 5.0
    release = threading.Event()
    hung = threading.Thread(target=release.wait, daemon=True)
    hung.start()
    with caplog.at_level(logging.WARNING, logger="bris.service"):
        stop_worker(hung, threading.Event(), threading.Event(), "the hung worker", 0.05)
    assert hung.is_alive() and "the hung worker did not stop" in caplog.text
    release.set()
    stop_worker(None, closing, wake, "nothing")  # no thread: nothing to do
