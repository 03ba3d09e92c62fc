"""Services in lockstep: the deployed nodes on one in-process network and one manual clock.

A trial runs the very nodes that run as processes (perception, mpc, supervisor, teleop, the
simulated operator, the arm driver, the recorder) through :class:`ServiceHost`, each on its
own :class:`Bus` over a shared :class:`MemoryNetwork` (delivery is synchronous and in
order), and one :class:`ManualClock`. :meth:`LockstepStack.run` ticks whichever node is due
next and jumps the clock to it: faster than real time when the machine allows, and the
same sequence of events for the same seeds, whatever the machine's load.
"""

from __future__ import annotations

import heapq
import itertools
import json
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from bris.services.registry import definition as service_definition
from bris.shared.bus import Bus
from bris.shared.bus.memory import MemoryNetwork, MemoryTransport
from bris.shared.clock import ManualClock
from bris.shared.config import load_config
from bris.shared.service import ServiceDefinition, ServiceHost

#: The wall clock a lockstep run starts at (2026-01-01T00:00:00Z): runs are reproducible.
START_NS = 1_767_225_600_000_000_000


def assignment(key: str, value: Any) -> str:
    """A ``--set`` style assignment whose value is JSON (strings quoted, lists, numbers)."""
    return f"{key}={json.dumps(value)}"


class LockstepStack:
    def __init__(self, rig: str = "rig1") -> None:
        self.rig = rig
        self.clock = ManualClock(START_NS)
        self.network = MemoryNetwork(self.clock)
        self.hosts: dict[str, ServiceHost[Any]] = {}
        self._buses: list[Bus] = []
        self._queue: list[tuple[int, int, str]] = []
        self._order = itertools.count()
        #: The harness's own view of the bus (observers, injected messages).
        self.bus = self.new_bus("trial")

    def new_bus(self, source: str) -> Bus:
        bus = Bus(MemoryTransport(self.network), rig=self.rig, source=source, clock=self.clock)
        self._buses.append(bus)
        return bus

    def add(
        self,
        service: str,
        assignments: Iterable[str] = (),
        *,
        instance: str | None = None,
        definition: ServiceDefinition[Any] | None = None,
    ) -> ServiceHost[Any]:
        """Build a service's node as its process would (config from ``assignments``)."""
        found = definition or service_definition(service)
        named = [f"instance={instance}"] if instance else []
        config = load_config(
            found.config_type, environ={}, assignments=[f"rig={self.rig}", *named, *assignments]
        )
        name = instance or found.name
        if name in self.hosts:
            raise ValueError(f"{name} is already in the stack")
        host: ServiceHost[Any] = ServiceHost(found, config, self.new_bus(name), self.clock)
        self.hosts[name] = host
        heapq.heappush(self._queue, (self.clock.monotonic_ns(), next(self._order), name))
        return host

    def node(self, name: str) -> Any:
        return self.hosts[name].node

    @property
    def time_s(self) -> float:
        return self.clock.monotonic_ns() / 1e9

    def run(self, until: Callable[[], bool], max_s: float) -> bool:
        """Tick nodes in time order until ``until()`` or ``max_s`` more seconds; True if met."""
        deadline_ns = self.clock.monotonic_ns() + round(max_s * 1e9)
        while not until():
            due_ns, order, name = heapq.heappop(self._queue)
            if due_ns > deadline_ns:
                heapq.heappush(self._queue, (due_ns, order, name))
                self.clock.advance_ns(max(0, deadline_ns - self.clock.monotonic_ns()))
                return False
            self.clock.advance_ns(max(0, due_ns - self.clock.monotonic_ns()))
            host = self.hosts[name]
            host.tick()
            heapq.heappush(self._queue, (host.next_step_ns, next(self._order), name))
        return True

    def stop(self, name: str) -> None:
        """Take one node out (a crash, for fault trials): no close, no last health."""
        self.hosts.pop(name).abandon()
        self._queue = [entry for entry in self._queue if entry[2] != name]
        heapq.heapify(self._queue)

    def close(self) -> None:
        for host in self.hosts.values():
            host.close()
        self.hosts.clear()
        for bus in self._buses:
            bus.close()


def stack_of(services: Sequence[tuple[str, Sequence[str]]], rig: str = "rig1") -> LockstepStack:
    stack = LockstepStack(rig)
    for name, assignments in services:
        stack.add(name, assignments)
    return stack
