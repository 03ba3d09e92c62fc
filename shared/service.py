"""The service shell: wires a pure core to the bus, the clock and the process.

A service is a :class:`ServiceDefinition`: a name, a config type and a ``build`` function
that returns a :class:`Node` (``step(now)`` + ``close()``). :class:`ServiceHost` runs a node
on any bus and clock (in-process lockstep, tests); :func:`run_service` runs it as a process
on Zenoh: config from file + env + ``--set``, a liveliness token, health at 1 Hz, and a
clean shutdown on SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Generic, Protocol, TypeVar

from pydantic import Field

from bris.schemas.messages import EStop
from bris.schemas.topics import Topics
from bris.shared.bus import Bus, ZenohTransport
from bris.shared.clock import Clock, WallClock
from bris.shared.config import ConfigError, ServiceConfig, load_config
from bris.shared.health import HealthTracker
from bris.shared.safety import ESTOP_RESET_SOURCES, reset_refused

C = TypeVar("C", bound="LoopConfig")

log = logging.getLogger("bris.service")


class LoopConfig(ServiceConfig):
    loop_hz: float = Field(default=50.0, gt=0.0, le=10_000.0, description="step() rate")


class ActuatorConfig(LoopConfig):
    """An actuator driver's: it hears the e-stop itself and honours a reset only from these."""

    estop_reset_sources: tuple[str, ...] = Field(
        default=ESTOP_RESET_SOURCES, min_length=1, description="header.source that may reset"
    )


def estop_admitted(message: EStop, reset_sources: Sequence[str]) -> bool:
    """False (and logged) for a reset from a source that may not reset; the latch holds."""
    if reset_refused(message.engaged, message.header.source, reset_sources):
        log.warning(
            "e-stop reset from %r (operator %r) ignored: not an e-stop reset source",
            message.header.source,
            message.operator,
        )
        return False
    return True


def stop_worker(
    thread: threading.Thread | None,
    closing: threading.Event,
    wake: threading.Event,
    what: str,
    timeout_s: float = 2.0,
) -> None:
    """Stop a node's worker thread from its ``close``: flag it, wake it, join it for at most
    ``timeout_s`` (a hung worker must not hold the process' exit), and say if it hung."""
    if thread is None:
        return
    closing.set()
    wake.set()
    thread.join(timeout=timeout_s)
    if thread.is_alive():
        log.warning("%s did not stop within %.0f s", what, timeout_s)


class Node(Protocol):
    def step(self, now_mono_ns: int) -> None:
        """One iteration of the service's loop; must not block for long."""
        ...

    def close(self) -> None: ...


@dataclass
class Runtime:
    """What a node's ``build`` gets: the bus, the clock, and the stop flag."""

    bus: Bus
    clock: Clock
    stop: threading.Event
    service: str


@dataclass(frozen=True)
class ServiceDefinition(Generic[C]):
    name: str
    summary: str
    config_type: type[C]
    build: Callable[[C, Runtime], Node]


class ServiceHost(Generic[C]):
    """Runs one node on a given bus and clock; the same in a process and in lockstep."""

    def __init__(
        self,
        definition: ServiceDefinition[C],
        config: C,
        bus: Bus,
        clock: Clock,
        stop: threading.Event | None = None,
    ) -> None:
        self.definition = definition
        self.config = config
        self.bus = bus
        self.clock = clock
        self.stop = stop or threading.Event()
        self.period_ns = round(1e9 / config.loop_hz)
        self.health_period_ns = round(config.health_period_s * 1e9)
        self.iterations = 0
        self.deadline_misses = 0
        now = clock.monotonic_ns()
        self._tracker = HealthTracker(start_mono_ns=now)
        self.name = config.instance or definition.name
        self._health = bus.publisher(Topics.HEALTH, name=self.name)
        self.node = definition.build(config, Runtime(bus, clock, self.stop, self.name))
        # Alive only once built: a launcher waiting on liveliness then finds the node ready.
        self._alive = bus.declare_alive(self.name)
        now = clock.monotonic_ns()
        self._next_step_ns = now
        self._next_health_ns = now

    def tick(self) -> None:
        """One loop iteration: step the node, publish health when due."""
        now = self.clock.monotonic_ns()
        self.node.step(now)
        self.iterations += 1
        if now >= self._next_health_ns:
            self.publish_health(stopping=False)
            self._next_health_ns = now + self.health_period_ns
        self._next_step_ns += self.period_ns
        after = self.clock.monotonic_ns()
        if after > self._next_step_ns:
            # Overran the period: count it and re-phase rather than burst to catch up.
            self.deadline_misses += 1
            self._next_step_ns = after

    @property
    def next_step_ns(self) -> int:
        """When the next :meth:`tick` is due, on the host's monotonic clock."""
        return self._next_step_ns

    def abandon(self) -> None:
        """Drop the node as a crash would: its liveliness goes, no last health, no close."""
        self._alive.close()

    def run(self) -> None:
        while not self.stop.is_set():
            self.tick()
            self.clock.sleep_until_ns(self._next_step_ns, self.stop)

    def publish_health(self, *, stopping: bool) -> None:
        now = self.clock.monotonic_ns()
        streams = self._tracker.streams(self.bus.streams(), now)
        self._health.send(
            service=self.name,
            state=self._tracker.state(stopping=stopping),
            uptime_s=self._tracker.uptime_s(now),
            loop_rate_hz=self._tracker.loop_rate_hz(self.iterations, now),
            deadline_misses=self.deadline_misses,
            streams=streams,
        )

    def close(self) -> None:
        try:
            self.publish_health(stopping=True)
        finally:
            self.node.close()
            self._alive.close()


def configure_logging(level: str, service: str) -> None:
    logging.basicConfig(
        stream=sys.stderr,
        level=level,
        format=f"%(asctime)s {service} %(levelname)s %(name)s: %(message)s",
        force=True,
    )


def config_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, help="config file (.toml, .yaml or .json)")
    parser.add_argument(
        "--set",
        dest="assignments",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override one field, e.g. --set rig=rig2 --set zenoh.mode=client (repeatable)",
    )


def run_service(definition: ServiceDefinition[C], argv: Sequence[str] | None = None) -> int:
    """Run a service as this process until SIGTERM/SIGINT. Returns the exit code."""
    parser = argparse.ArgumentParser(
        prog=f"bris run {definition.name}", description=definition.summary
    )
    config_arguments(parser)
    args = parser.parse_args(argv)
    try:
        config = load_config(definition.config_type, file=args.config, assignments=args.assignments)
    except ConfigError as exc:
        print(f"bris run {definition.name}: {exc}", file=sys.stderr)
        return 2
    configure_logging(config.log_level, config.instance or definition.name)
    return run_with_config(definition, config)


def apply_realtime_priority(priority: int) -> bool:
    """SCHED_FIFO at ``priority`` for this thread and every thread it starts after (0: leave
    the scheduler alone). A wake-up then preempts the host's ordinary processes at once, so
    a command's hop does not wait for a core (docs/safety.md). False, with a warning, where
    the process may not (no CAP_SYS_NICE, or not Linux): it runs on as before. Not for a
    process that busy-waits (the Dynamixel SDK polls its port: the tendon driver)."""
    if priority <= 0:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        log.warning("real-time priority %d not applied: %s", priority, exc)
        return False
    log.info("running SCHED_FIFO at priority %d", priority)
    return True


def run_with_config(definition: ServiceDefinition[C], config: C) -> int:
    # Signals first: a SIGTERM while Zenoh is still opening must also stop cleanly.
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    # before Zenoh opens: its threads, started later, inherit the policy
    apply_realtime_priority(config.realtime_priority)
    clock = WallClock()
    source = config.instance or definition.name
    bus = Bus(ZenohTransport(config.zenoh), rig=config.rig, source=source, clock=clock)
    host: ServiceHost[C] | None = None
    try:
        host = ServiceHost(definition, config, bus, clock, stop)
        log.info("running on rig %s at %.1f Hz", config.rig, config.loop_hz)
        host.run()
        return 0
    finally:
        if host is not None:
            host.close()
        bus.close()
        log.info("stopped")
