"""The sim node stamps what it publishes from its own clock (the manual clock in lockstep),
whatever clock the bus it was given carries."""

from __future__ import annotations

import threading
from pathlib import Path

from bris.schemas.topics import Topics
from bris.services.sim.service import SimConfig, SimNode
from bris.shared.bus import Bus, MemoryNetwork, MemoryTransport
from bris.shared.clock import ManualClock, WallClock
from bris.shared.service import Runtime

START_NS = 1_700_000_000_000_000_000


def test_truth_backbone_and_contacts_are_stamped_from_the_nodes_clock(tmp_path: Path) -> None:
    clock = ManualClock(START_NS)
    network = MemoryNetwork(clock)
    # The bus's own clock is the wall clock: the node must not stamp from it.
    bus = Bus(MemoryTransport(network), rig="test", source="sim", clock=WallClock())
    listener = Bus(MemoryTransport(network), rig="test", source="probe", clock=clock)
    truth = listener.queue(Topics.SIM_TRUTH, maxlen=16)
    contacts = listener.queue(Topics.SIM_CONTACTS, maxlen=16)
    backbone = listener.queue(Topics.BACKBONE, maxlen=16)
    config = SimConfig(
        dynamixel_link=tmp_path / "dxl",
        stepper_link=tmp_path / "stepper",
        fob_camera_hz=0.0,
        mouthpiece_camera_hz=0.0,
    )
    node = SimNode(config, Runtime(bus, clock, threading.Event(), "sim"))
    try:
        stamps: list[int] = []
        for _ in range(3):
            clock.advance(0.02)
            node.step(clock.monotonic_ns())
            stamps.append(clock.now_ns())
        got = {
            "truth": [s.header for s in truth.drain()],
            "contacts": [s.header for s in contacts.drain()],
            "backbone": [s.header for s in backbone.drain()],
        }
    finally:
        node.close()
    for stream, headers in got.items():
        assert headers, f"no {stream} published"
        for header in headers:
            assert header.stamp_ns in stamps, stream  # the manual clock's time, not the wall's
            assert header.mono_ns == header.stamp_ns - START_NS, stream
    assert [h.seq for h in got["truth"]] == list(range(len(got["truth"])))
