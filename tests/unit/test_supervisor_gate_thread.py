"""The supervisor's shell on a wall clock: a request is gated the moment it arrives, by the
gate thread, not at the host's next tick (nor after a gap before it)."""

from __future__ import annotations

import numpy as np

from bris.schemas.topics import Topics
from bris.services.supervisor.service import DEFINITION, SupervisorConfig
from bris.shared.bus import Bus, MemoryNetwork, MemoryTransport
from bris.shared.clock import WallClock
from bris.shared.service import ServiceHost
from tests.bus_wait import wait_until


def test_a_request_between_ticks_is_answered_without_a_tick() -> None:
    clock = WallClock()
    network = MemoryNetwork(clock)

    def bus(source: str) -> Bus:
        return Bus(MemoryTransport(network), rig="rig1", source=source, clock=clock)

    config = SupervisorConfig.model_validate(
        {"policy": {"expected_services": ["teleop"], "steering": "baseline"}}
    )
    teleop, observer = bus("teleop"), bus("observer")
    teleop.declare_alive("teleop")
    host = ServiceHost(DEFINITION, config, bus("supervisor"), clock)
    decisions = observer.queue(Topics.DECISION, maxlen=100)
    request = teleop.publisher(Topics.ARM_VELOCITY_REQUEST)
    try:
        host.tick()  # armed (teleop alive); starts the gate thread
        ticks = host.iterations
        for k in range(3):
            sent = request.send(
                linear_velocity_m_s=np.array([0.01, 0.0, 0.0]), angular_velocity_rad_s=np.zeros(3)
            )
            wait_until(
                lambda s=sent: any(d.request_seq == s.header.seq for d in decisions.drain()),
                f"the decision on request {k}",
                5.0,
            )
        assert host.iterations == ticks  # answered with no tick in between
    finally:
        host.close()
        for b in (teleop, observer):
            b.close()
