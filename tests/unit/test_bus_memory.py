"""The memory transport's in-process path: shared messages, cached key matching."""

from __future__ import annotations

import numpy as np

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.shared.bus import Bus, MemoryNetwork, MemoryTransport, RawSample
from bris.shared.clock import ManualClock


def buses() -> tuple[Bus, Bus, MemoryNetwork]:
    clock = ManualClock()
    network = MemoryNetwork(clock)
    sender = Bus(MemoryTransport(network), rig="rig1", source="sim", clock=clock)
    receiver = Bus(MemoryTransport(network), rig="rig1", source="mpc", clock=clock)
    return sender, receiver, network


def test_a_typed_subscriber_shares_the_published_message_and_raw_ones_get_bytes() -> None:
    sender, receiver, _ = buses()
    got: list[m.TipState] = []
    raw: list[RawSample] = []
    receiver.subscribe(Topics.TIP_STATE, got.append)
    receiver.subscribe_raw(Topics.TIP_STATE.key("rig1"), raw.append)
    sent = sender.publisher(Topics.TIP_STATE).send(
        position_m=np.array([0.1, 0.2, 0.3]), velocity_m_s=np.zeros(3)
    )
    assert got == [sent] and got[0] is sent  # no decode: the immutable message itself
    assert not got[0].position_m.flags.writeable
    assert raw[0].payload and raw[0].message is sent  # the bytes travel too (the recorder)


def test_a_subscription_made_after_the_first_sample_still_matches() -> None:
    sender, receiver, _ = buses()
    pub = sender.publisher(Topics.TIP_STATE)
    first: list[m.TipState] = []
    later: list[m.TipState] = []
    receiver.subscribe(Topics.TIP_STATE, first.append)
    pub.send(position_m=np.zeros(3), velocity_m_s=np.zeros(3))
    handle = receiver.subscribe(Topics.TIP_STATE, later.append)
    pub.send(position_m=np.ones(3), velocity_m_s=np.zeros(3))
    handle.close()
    pub.send(position_m=np.ones(3), velocity_m_s=np.zeros(3))
    assert (len(first), len(later)) == (3, 1)
