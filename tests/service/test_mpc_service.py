"""The mpc service as a real process: synthetic backbone and tip in, a reference from here,
tendon and insertion requests and diagnostics out; and its fallback without an artifact.
Then its node on an in-memory bus: a period per backbone (the tip sampled with it waited
for), the fallback timer when backbones stop, one period per tick in lockstep."""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.services.mpc.service import DEFINITION, FallbackTimer, MpcServiceConfig
from bris.shared.bus import Bus, MemoryNetwork, MemoryTransport
from bris.shared.clock import Clock, ManualClock, WallClock
from bris.shared.launch import Launcher
from bris.shared.service import ServiceHost
from tests.bus_wait import wait_until

pytestmark = pytest.mark.service

SENSORS = '["sense/backbone", "sense/tip"]'


def _collect_with_reference(launcher: Launcher, want: int, status: m.MpcStatus) -> dict[str, list]:
    bus = launcher.bus
    diagnostics = bus.queue(Topics.MPC_DIAGNOSTICS, maxlen=2000)
    tendons = bus.queue(Topics.TENDON_REQUEST, maxlen=2000)
    linear = bus.queue(Topics.LINEAR_REQUEST, maxlen=2000)
    approved = bus.queue(Topics.TENDON_APPROVED, maxlen=10)
    reference = bus.publisher(Topics.TIP_REFERENCE)
    seen: dict[str, list] = {"diag": [], "tendon": [], "linear": [], "approved": []}

    def enough() -> bool:
        # the operator holds the hat up: a velocity reference in the camera frame
        reference.send(mode="velocity", velocity_m_s=[0.0, -0.005, 0.0], frame_id="fob_camera")
        seen["diag"] += diagnostics.drain()
        seen["tendon"] += tendons.drain()
        seen["linear"] += linear.drain()
        seen["approved"] += approved.drain()
        matching = [d for d in seen["diag"] if d.status is status]
        return len(matching) >= want and len(seen["tendon"]) >= want

    wait_until(
        enough, f"{want} diagnostics with status {status.value}", timeout_s=30.0, poll_s=0.02
    )
    return seen


def test_requests_and_diagnostics_from_a_reference(launcher: Launcher) -> None:
    launcher.start("synthetic", [f"streams={SENSORS}"])
    launcher.start("mpc", ["artifact=random:0"])
    launcher.wait_alive(["synthetic", "mpc"])
    seen = _collect_with_reference(launcher, 20, m.MpcStatus.OK)
    ok = [d for d in seen["diag"] if d.status is m.MpcStatus.OK]
    assert all(d.horizon == 10 and d.iterations >= 0 for d in ok)
    assert all(0.0 < d.solve_time_s < 1.0 for d in ok)
    for request in seen["tendon"]:
        assert isinstance(request, m.TendonCommand)
        assert np.all(request.torque_nm >= 0.0) and np.all(request.torque_nm <= 0.25 + 1e-9)
    insertion = [c for c in seen["linear"] if isinstance(c, m.LinearAxisCommand)]
    assert insertion and all(c.axis is m.AxisId.FOB_INSERTION for c in insertion)
    assert all(
        c.mode is m.AxisMode.VELOCITY and abs(c.velocity_m_s or 0.0) <= 0.01 + 1e-9
        for c in insertion
    )
    assert not seen["approved"], "the mpc publishes requests only"


def test_fallback_when_the_artifact_is_missing(launcher: Launcher, tmp_path: Path) -> None:
    launcher.start("synthetic", [f"streams={SENSORS}"])
    launcher.start("mpc", [f"artifact={tmp_path / 'missing.npz'}"])
    launcher.wait_alive(["synthetic", "mpc"])
    seen = _collect_with_reference(launcher, 10, m.MpcStatus.FALLBACK)
    assert not any(d.status is m.MpcStatus.OK for d in seen["diag"])
    # with nothing sent before, the fallback holds the rest input: pretension, no insertion
    for request in seen["tendon"]:
        np.testing.assert_allclose(request.torque_nm, [0.02] * 4)
    assert all(c.velocity_m_s == 0.0 for c in seen["linear"] if c.mode is m.AxisMode.VELOCITY)
    assert launcher.log_dir is not None
    assert "running in fallback" in (launcher.log_dir / "mpc.log").read_text()


# --- when a period starts: on each backbone, the timer only when they stop -----------------


def test_fallback_timer_waits_longer_after_a_backbone_than_between_its_own_periods() -> None:
    timer = FallbackTimer(period_ns=20, fallback_ns=30)
    assert timer.due_ns(5) == 5  # before any period: at once
    timer.ran(100, by_backbone=True)
    assert timer.due_ns(101) == 130  # a late backbone still starts its own period
    timer.ran(130, by_backbone=False)
    assert timer.due_ns(131) == 150  # the sensor is silent: the loop's own rate


def _node_bus(clock: Clock) -> tuple[Bus, Bus, ServiceHost[MpcServiceConfig]]:
    network = MemoryNetwork(clock)
    host_bus = Bus(MemoryTransport(network), rig="rig1", source="mpc", clock=clock)
    shape = Bus(MemoryTransport(network), rig="rig1", source="shape-sensing", clock=clock)
    config = MpcServiceConfig(artifact="random:0", tip_wait_s=0.01)
    return host_bus, shape, ServiceHost(DEFINITION, config, host_bus, clock)


def _points(k: int) -> np.ndarray:
    points = np.zeros((m.BACKBONE_POINTS, 3))
    points[:, 1] = np.linspace(0.0, 0.1, m.BACKBONE_POINTS)
    points[-1, 0] = 0.001 * k
    return points


def test_each_backbone_starts_one_period_and_the_timer_takes_over_when_they_stop() -> None:
    _, shape, host = _node_bus(WallClock())
    node = host.node
    backbone, tip = shape.publisher(Topics.BACKBONE), shape.publisher(Topics.TIP_STATE)
    try:
        host.tick()  # starts the control thread
        for k in range(1, 6):
            backbone.send(points_m=_points(k))
            tip.send(position_m=_points(k)[-1], velocity_m_s=np.zeros(3))
            wait_until(lambda k=k: node.periods["backbone"] >= k, f"backbone period {k}", 5.0)
        assert node.periods["backbone"] == 5  # one each, none twice
        timer_before = node.periods["timer"]
        wait_until(lambda: node.periods["timer"] >= timer_before + 3, "timer periods", 5.0)
        assert node.periods["backbone"] == 5
        host.tick()  # a tick surfaces no failure
    finally:
        host.close()
    assert not host.node._thread  # closed: the thread was joined


class TipArrivesDuringTheWait(WallClock):
    """A wall clock whose first wait for the tip delivers it (as Zenoh's thread would)."""

    def __init__(self, deliver: Callable[[], None]) -> None:
        self.deliver = deliver
        self.waits = 0

    def wait_event(self, event: threading.Event, monotonic_deadline_ns: int) -> bool:
        self.waits += 1
        self.deliver()
        return event.is_set()


def test_a_backbone_period_waits_for_the_tip_sampled_with_it() -> None:
    holder: dict[str, Any] = {}
    clock = TipArrivesDuringTheWait(lambda: holder["publisher"].publish(holder["tip"]))
    _, shape, host = _node_bus(clock)
    node = host.node
    seen: list[float] = []
    node._core.on_tip = lambda p, v, t: seen.append(float(p[0]))  # type: ignore[method-assign]
    backbone, tip = shape.publisher(Topics.BACKBONE), shape.publisher(Topics.TIP_STATE)
    holder["publisher"] = tip
    try:
        tip.send(position_m=[0.1, 0.0, 0.0], velocity_m_s=np.zeros(3))  # the one before
        backbone.send(points_m=_points(1))
        # the tip sampled with this backbone, stamped now; it "arrives" during the wait
        holder["tip"] = new = m.TipState(
            header=tip.header(), position_m=[0.2, 0.0, 0.0], velocity_m_s=np.zeros(3)
        )
        assert new.header.stamp_ns >= node._backbone_stamp_ns > node._tip_stamp_ns
        node._await_tip()
        assert clock.waits == 1 and node._tip_stamp_ns == new.header.stamp_ns
        node._run_period(by_backbone=True)
        assert seen[-1] == 0.2  # the period read the new tip, not the one before
    finally:
        host.close()


def test_in_lockstep_a_period_runs_on_each_tick_without_a_thread() -> None:
    clock = ManualClock()
    _, shape, host = _node_bus(clock)
    node = host.node
    backbone = shape.publisher(Topics.BACKBONE)
    try:
        for k in range(3):
            backbone.send(points_m=_points(k))
            host.tick()
            clock.advance(0.02)
        host.tick()  # no backbone since: a period all the same
        assert node.periods == {"backbone": 0, "timer": 4}
        assert node._thread is None
    finally:
        host.close()
