"""The arm driver applies an e-stop that arrives between its steps at once, not a step later."""

from __future__ import annotations

import threading
from typing import Any

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.services.arm_driver.backend import ArmReading
from bris.services.arm_driver.service import ArmDriverConfig, ArmDriverNode, make_backend
from bris.shared.bus import Bus, MemoryNetwork, MemoryTransport
from bris.shared.clock import ManualClock
from bris.shared.service import Runtime


class Recording:
    """The simulator backend, logging calls; its first reading after ``arm`` is the moment
    an operator hits the e-stop (after the step's own e-stop check)."""

    def __init__(self, inner: Any, on_read: Any) -> None:
        self.inner, self.on_read, self.calls, self.armed = inner, on_read, [], False

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self.inner, name)
        if not callable(attr):
            return attr

        def call(*args: Any, **kwargs: Any) -> Any:
            self.calls.append(name)
            return attr(*args, **kwargs)

        return call

    def read_state(self) -> ArmReading:
        self.calls.append("read_state")
        if self.armed:
            self.armed = False
            self.on_read()
        return self.inner.read_state()  # type: ignore[no-any-return]


def test_an_estop_arriving_mid_step_stops_the_arm_before_the_step_ends() -> None:
    clock = ManualClock()
    network = MemoryNetwork(clock)
    bus = Bus(MemoryTransport(network), rig="rig1", source="arm-driver", clock=clock)
    console = Bus(MemoryTransport(network), rig="rig1", source="console", clock=clock)
    estop = console.publisher(Topics.ESTOP)
    faults: list[m.Fault] = []
    console.subscribe(Topics.FAULT, faults.append)
    config = ArmDriverConfig()
    backend = Recording(
        make_backend(config, clock),
        lambda: estop.send(engaged=True, operator="console", reason="test"),
    )
    node = ArmDriverNode(config, Runtime(bus, clock, threading.Event(), "arm-driver"), backend)
    node.step(clock.monotonic_ns())  # connects
    backend.calls.clear()
    backend.armed = True
    node.step(clock.monotonic_ns())
    assert node.core.estop_latched
    read = backend.calls.index("read_state")
    assert "stop" in backend.calls[read:]  # applied within this step
    assert [f.code for f in faults if f.active] == ["estop_latched"]  # and said so
