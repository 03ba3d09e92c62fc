"""Small pure safety primitives: a latched e-stop, a command deadline, a per-stream
freshness tracker, service presence, and an insertion-jam detector.

Shared by the supervisor and the three actuator drivers (tendon, linear, arm): each driver
keeps its own :class:`EStopLatch` (it hears the e-stop directly, DESIGN "Safety
architecture") and its own :class:`CommandDeadline` per device (a stale approved command →
that device's safe state). No bus, no clock, no threads: times are nanoseconds passed in
(monotonic for receive times and deadlines, wall clock for stamps).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

#: Who may reset a latched e-stop (``header.source`` of the EStop message); anyone engages
#: one. The supervisor and every actuator driver hold to it (their configs default to it).
ESTOP_RESET_SOURCES: tuple[str, ...] = ("console", "estop", "operator")

#: The tendon driver's own cap per tendon (30 N on the 6 mm pulley), N·m: the default of the
#: driver's cap, the supervisor's clamp, teleop's full hat and the lockstep rig (which
#: stands in for the driver in trials).
TENDON_MAX_TORQUE_NM = 0.18


def reset_refused(engaged: bool, source: str, reset_sources: Sequence[str]) -> bool:
    """True for a reset (``engaged`` False) from a source that may not reset."""
    return not engaged and source not in reset_sources


@dataclass
class EStopLatch:
    """Engaged by any ``engage``; released only by an explicit ``reset`` (never by time).

    Who may reset is the caller's policy (:func:`reset_refused` on ``header.source``, in the
    supervisor and every driver); the latch itself only holds the state. ``restate_reason``:
    a repeated engage replaces the reason and operator (the linear and arm drivers report
    the latest e-stop's reason in their fault); by default a repeat keeps the first (the
    supervisor).
    """

    latched: bool = False
    reason: str = ""
    operator: str = ""
    engagements: int = 0
    restate_reason: bool = False

    def engage(self, reason: str, operator: str) -> bool:
        """Latch; True when this changed the state (a repeat keeps the first reason unless
        ``restate_reason``)."""
        if self.latched:
            if self.restate_reason:
                self.reason, self.operator = reason, operator
            return False
        self.latched, self.reason, self.operator = True, reason, operator
        self.engagements += 1
        return True

    def reset(self, operator: str) -> bool:
        """Release; True when this changed the state."""
        if not self.latched:
            return False
        self.latched, self.reason, self.operator = False, "", operator
        return True

    def apply(self, engaged: bool, reason: str, operator: str) -> bool:
        """An EStop message: engaged=True latches, engaged=False asks for the reset."""
        return self.engage(reason, operator) if engaged else self.reset(operator)


@dataclass
class CommandDeadline:
    """How long an approved command holds: ``deadline_ns`` from its receipt, no longer.

    Drivers trust nobody (DESIGN "Safety architecture"): no fresh approved command within
    the deadline → the device's safe state. A command exactly ``deadline_ns`` old still
    holds; one a nanosecond older is stale. ``lapsed`` says that a command in force went
    stale (the ``command_deadline`` fault) and stays set until the next :meth:`start` or an
    explicit :meth:`clear_lapse` (another kind of command, e.g. a waypoint).
    """

    deadline_ns: int
    received_ns: int | None = None
    lapsed: bool = False

    def __post_init__(self) -> None:
        if self.deadline_ns <= 0:
            raise ValueError("the command deadline must be positive")

    @property
    def holding(self) -> bool:
        """A command is in force (received and neither cancelled nor expired)."""
        return self.received_ns is not None

    def start(self, recv_ns: int) -> None:
        """A command received at ``recv_ns`` holds from then on."""
        self.received_ns = recv_ns
        self.lapsed = False

    def cancel(self) -> None:
        """No command in force any more (stopped, pre-empted, e-stop, link loss); a lapse
        already reported stays reported."""
        self.received_ns = None

    def clear_lapse(self) -> None:
        self.lapsed = False

    def age_ns(self, now_ns: int) -> int | None:
        return None if self.received_ns is None else now_ns - self.received_ns

    def fresh(self, now_ns: int) -> bool:
        """A command holds and is at most ``deadline_ns`` old."""
        age = self.age_ns(now_ns)
        return age is not None and age <= self.deadline_ns

    def expire(self, now_ns: int) -> bool:
        """True when a command in force has gone stale: it is cancelled and ``lapsed`` set.
        Nothing in force, or still fresh: False."""
        if self.received_ns is None or self.fresh(now_ns):
            return False
        self.received_ns = None
        self.lapsed = True
        return True


class Arrival:
    """What one observed sample was, for a stream's bookkeeping."""

    ACCEPTED = "accepted"
    DUPLICATE = "duplicate"  # seq not above the last, stamp not newer: a repeat or a replay
    RESTART = "restart"  # seq back to 0, or lower with a newer stamp: restarted; accepted
    TOO_OLD = "too_old"  # stamped longer ago than max_age: delayed or replayed, not fresh


@dataclass
class StreamTracker:
    """Freshness of one stream from header seq + stamp and the receive time.

    Liveliness proves a process is connected, not that its loop runs; this proves the
    stream moves: a sample counts only if its sequence number rose (a stuck publisher
    repeating itself is stale; a lower seq with a newer stamp is a restart) and its stamp
    is recent (``max_age_ns``: a delayed or
    replayed sample is stale); the stream is fresh while the newest such sample was
    received within ``deadline_ns``. Gaps in seq are counted (lost samples).
    """

    name: str
    deadline_ns: int
    max_age_ns: int | None = None
    last_seq: int | None = None
    last_recv_ns: int | None = None
    last_stamp_ns: int | None = None
    accepted: int = 0
    gaps: int = 0
    lost: int = 0
    duplicates: int = 0
    too_old: int = 0
    restarts: int = 0
    _source: str | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.deadline_ns <= 0:
            raise ValueError(f"stream {self.name}: deadline must be positive")
        if self.max_age_ns is not None and self.max_age_ns <= 0:
            raise ValueError(f"stream {self.name}: max age must be positive")

    def observe(
        self, seq: int, stamp_ns: int, recv_mono_ns: int, recv_wall_ns: int, source: str = ""
    ) -> str:
        """One sample's header; returns an :class:`Arrival` value."""
        if self.max_age_ns is not None and recv_wall_ns - stamp_ns > self.max_age_ns:
            self.too_old += 1
            return Arrival.TOO_OLD
        kind = Arrival.ACCEPTED
        if self.last_seq is not None and source == self._source:
            if seq <= self.last_seq:
                # A restarted publisher counts from 0 again with fresh stamps (its first
                # samples may be lost); a repeat or a replay carries an old stamp.
                last_stamp = self.last_stamp_ns or 0
                if seq != 0 and stamp_ns <= last_stamp:
                    self.duplicates += 1
                    return Arrival.DUPLICATE
                self.restarts += 1
                kind = Arrival.RESTART
            elif seq > self.last_seq + 1:
                self.gaps += 1
                self.lost += seq - self.last_seq - 1
        self._source = source
        self.last_seq, self.last_stamp_ns, self.last_recv_ns = seq, stamp_ns, recv_mono_ns
        self.accepted += 1
        return kind

    def age_ns(self, now_mono_ns: int) -> int | None:
        return None if self.last_recv_ns is None else now_mono_ns - self.last_recv_ns

    def fresh(self, now_mono_ns: int) -> bool:
        age = self.age_ns(now_mono_ns)
        return age is not None and age <= self.deadline_ns

    def state(self, now_mono_ns: int) -> str:
        """``fresh``, ``stale`` or ``missing`` (never seen)."""
        if self.last_recv_ns is None:
            return "missing"
        return "fresh" if self.fresh(now_mono_ns) else "stale"


@dataclass
class Presence:
    """Liveliness of the expected services: armed once all were present at the same time."""

    expected: frozenset[str]
    alive: set[str] = field(default_factory=set)
    armed_once: bool = False

    def update(self, service: str, alive: bool) -> None:
        (self.alive.add if alive else self.alive.discard)(service)
        if not self.missing():
            self.armed_once = True

    def missing(self) -> tuple[str, ...]:
        return tuple(sorted(self.expected - self.alive))


@dataclass
class InsertionJam:
    """The FOB tip not following the insertion axis: the shaft buckling behind a caught tip.

    Fed the insertion axis position and the tip position (the shape sensor's distal point)
    together. Over each ``window_m`` of axis advance the tip must move at least
    ``min_ratio`` as far (its straight-line displacement; steering only adds to it); if it
    does not, the insertion is jammed until the axis has been withdrawn ``release_m`` below
    where the jam was found. A withdrawal restarts the window.
    """

    window_m: float
    min_ratio: float
    release_m: float
    jammed_at_m: float | None = None
    #: axis position and tip position where the current window started
    _axis0_m: float | None = None
    _tip0_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def jammed(self) -> bool:
        return self.jammed_at_m is not None

    def update(self, axis_m: float, tip_m: Sequence[float]) -> bool:
        """One paired sample; True while jammed."""
        tip = (float(tip_m[0]), float(tip_m[1]), float(tip_m[2]))
        if self.jammed_at_m is not None:
            if axis_m <= self.jammed_at_m - self.release_m:
                self.jammed_at_m = None
                self._axis0_m, self._tip0_m = axis_m, tip
            return self.jammed
        if self._axis0_m is None or axis_m < self._axis0_m:
            self._axis0_m, self._tip0_m = axis_m, tip
            return False
        advanced = axis_m - self._axis0_m
        if advanced >= self.window_m:
            moved = math.dist(tip, self._tip0_m)
            if moved < self.min_ratio * advanced:
                self.jammed_at_m = axis_m
            self._axis0_m, self._tip0_m = axis_m, tip
        return self.jammed
