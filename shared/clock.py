"""Clocks: wall and monotonic for running services, manual for tests and lockstep runs."""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    def now_ns(self) -> int:
        """Wall-clock time, ns since the Unix epoch (message stamps)."""
        ...

    def monotonic_ns(self) -> int:
        """Monotonic time, ns (deadlines, rates, latency on one host)."""
        ...

    def sleep_until_ns(self, monotonic_deadline_ns: int, stop: threading.Event) -> bool:
        """Wait until the deadline or until ``stop`` is set; True if stopped."""
        ...

    def wait_event(self, event: threading.Event, monotonic_deadline_ns: int) -> bool:
        """Wait for ``event`` until the deadline; True if it is set. A manual clock does not
        wait: in lockstep every message has arrived (delivery is synchronous)."""
        ...


class WallClock:
    def now_ns(self) -> int:
        return time.time_ns()

    def monotonic_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until_ns(self, monotonic_deadline_ns: int, stop: threading.Event) -> bool:
        remaining_s = (monotonic_deadline_ns - time.monotonic_ns()) / 1e9
        if remaining_s > 0:
            return stop.wait(remaining_s)
        return stop.is_set()

    def wait_event(self, event: threading.Event, monotonic_deadline_ns: int) -> bool:
        remaining_s = (monotonic_deadline_ns - time.monotonic_ns()) / 1e9
        return event.wait(remaining_s) if remaining_s > 0 else event.is_set()


class ManualClock:
    """Time moves only when told to: deterministic lockstep and tests."""

    def __init__(self, start_ns: int = 1_700_000_000_000_000_000) -> None:
        self._wall_ns = start_ns
        self._mono_ns = 0
        self._lock = threading.Lock()

    def now_ns(self) -> int:
        with self._lock:
            return self._wall_ns

    def monotonic_ns(self) -> int:
        with self._lock:
            return self._mono_ns

    def advance(self, seconds: float) -> None:
        self.advance_ns(round(seconds * 1e9))

    def advance_ns(self, delta_ns: int) -> None:
        if delta_ns < 0:
            raise ValueError("a clock does not go back")
        with self._lock:
            self._wall_ns += delta_ns
            self._mono_ns += delta_ns

    def sleep_until_ns(self, monotonic_deadline_ns: int, stop: threading.Event) -> bool:
        """Jumps to the deadline: a lockstep loop runs as fast as the machine allows."""
        with self._lock:
            if monotonic_deadline_ns > self._mono_ns:
                self._wall_ns += monotonic_deadline_ns - self._mono_ns
                self._mono_ns = monotonic_deadline_ns
        return stop.is_set()

    def wait_event(self, event: threading.Event, monotonic_deadline_ns: int) -> bool:
        """No waiting in lockstep: what was delivered has been delivered (synchronously)."""
        return event.is_set()


def is_lockstep(clock: Clock) -> bool:
    """Whether time only moves when told to (lockstep trials, tests): nothing measured on the
    wall clock — a solve's duration, say — may then change what a node does, or a run would
    depend on the machine's load."""
    return isinstance(clock, ManualClock)
