"""The ``supervisor`` service: every request in, approvals, decisions, phase, safety out.

Callbacks only hand over: requests and e-stops go into bounded inboxes with their receive
times and wake the loop; the streams the gate and the guards read (backbone, assessment,
MPC diagnostics, axis, tendon and arm state) into latest-only slots; liveliness changes
into a queue. The loop (``loop_hz``) does the work in
:class:`~bris.services.supervisor.core.SupervisorCore`:

1. liveliness, e-stops (every one, in order), the streams' newest samples, phase requests;
2. every queued request → a :class:`CommandDecision` on ``cmd/decision`` and, approved or
   clamped, the command on its ``*_APPROVED`` key (this is the only publisher of those);
3. condition transitions and fault changes (``safety/fault``); ``safety/phase`` on each
   change and ``safety/state`` + ``safety/phase`` at ``state_hz``;
4. on a wall clock, a request or an e-stop is handled the moment it arrives, by the gate
   thread (an approval waits neither for the next cycle nor in a gap between two: the
   host's loop sleeps between ticks, and requests that come at a fixed phase to the tick —
   the MPC's, one per backbone — could otherwise wait in that gap every time); the core is
   one object, used under one lock by the tick and the gate thread. In lockstep (a manual
   clock) there is no thread: arrivals wait for the next tick.

The gate rules, the procedure and the fallback: :mod:`bris.services.supervisor.core` and
``docs/safety.md``.
"""

from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Callable
from typing import Any

from pydantic import Field, model_validator

from bris.schemas import messages as m
from bris.schemas.topics import Topic, Topics, liveliness_pattern, service_from_liveliness_key
from bris.services.supervisor.core import (
    Decision,
    FaultEvent,
    Now,
    PhaseChange,
    Request,
    SupervisorCore,
    SupervisorSettings,
)
from bris.shared.bus import LatestReader, Publisher
from bris.shared.clock import Clock, is_lockstep
from bris.shared.service import LoopConfig, Runtime, ServiceDefinition, stop_worker

log = logging.getLogger("bris.supervisor")

NAME = "supervisor"
#: Requests buffered between two handlings (all keys together); more are dropped, counted.
REQUEST_QUEUE = 512
ESTOP_QUEUE = 256
PHASE_QUEUE = 32

REQUEST_TOPIC: dict[Request, Topic[Any]] = {
    Request.TENDON: Topics.TENDON_REQUEST,
    Request.TENDON_ACTION: Topics.TENDON_ACTION_REQUEST,
    Request.LINEAR: Topics.LINEAR_REQUEST,
    Request.ARM_VELOCITY: Topics.ARM_VELOCITY_REQUEST,
    Request.ARM_WAYPOINT: Topics.ARM_WAYPOINT_REQUEST,
}
APPROVED_TOPIC: dict[Request, Topic[Any]] = {
    Request.TENDON: Topics.TENDON_APPROVED,
    Request.TENDON_ACTION: Topics.TENDON_ACTION_APPROVED,
    Request.LINEAR: Topics.LINEAR_APPROVED,
    Request.ARM_VELOCITY: Topics.ARM_VELOCITY_APPROVED,
    Request.ARM_WAYPOINT: Topics.ARM_WAYPOINT_APPROVED,
}


class SupervisorConfig(LoopConfig):
    loop_hz: float = Field(default=50.0, ge=10.0, le=1000.0)
    state_hz: float = Field(default=10.0, gt=0.0, le=100.0, description="safety/state rate")
    policy: SupervisorSettings = Field(default_factory=SupervisorSettings)

    @model_validator(mode="after")
    def _state_rate(self) -> SupervisorConfig:
        if self.state_hz > self.loop_hz:
            raise ValueError("state_hz must not exceed loop_hz")
        return self


class Inbox:
    """Bounded hand-over with receive times; every arrival wakes the loop."""

    def __init__(self, maxlen: int, wake: threading.Event, clock: Clock) -> None:
        self._items: collections.deque[tuple[Now, Any]] = collections.deque(maxlen=maxlen)
        self._lock = threading.Lock()
        self._wake = wake
        self._clock = clock
        self.dropped = 0

    def put(self, item: Any) -> None:
        now = Now(self._clock.monotonic_ns(), self._clock.now_ns())
        with self._lock:
            if len(self._items) == self._items.maxlen:
                self.dropped += 1
            self._items.append((now, item))
        self._wake.set()

    def drain(self) -> list[tuple[Now, Any]]:
        with self._lock:
            items = list(self._items)
            self._items.clear()
        return items


class SupervisorNode:
    def __init__(self, config: SupervisorConfig, runtime: Runtime) -> None:
        self.config = config
        bus, clock = runtime.bus, runtime.clock
        self._clock = clock
        self._stop = runtime.stop
        self._period_ns = round(1e9 / config.loop_hz)
        # Serving arrivals between cycles waits on real time: only on a wall clock. In
        # lockstep (a manual clock, synchronous delivery) arrivals wait for the next tick.
        self._state_period_ns = round(1e9 / config.state_hz)
        self._core = SupervisorCore(config.policy, self._now())
        self._wake = threading.Event()
        #: the core and the publishers, between the tick and the gate thread
        self._lock = threading.Lock()
        self._gate_thread: threading.Thread | None = None
        self._threaded = not is_lockstep(clock)
        self._closing = threading.Event()
        self._failure: BaseException | None = None
        self._alive: collections.deque[tuple[str, bool]] = collections.deque(maxlen=1024)
        self._alive_lock = threading.Lock()
        self._estops = Inbox(ESTOP_QUEUE, self._wake, clock)
        self._requests = Inbox(REQUEST_QUEUE, self._wake, clock)
        self._phase_requests = Inbox(PHASE_QUEUE, self._wake, clock)
        self._backbone = bus.latest(Topics.BACKBONE)
        self._assessment = bus.latest(Topics.ASSESSMENT)
        self._mpc = bus.latest(Topics.MPC_DIAGNOSTICS)
        self._linear = bus.latest(Topics.LINEAR_STATE)
        self._tendon_state = bus.latest(Topics.TENDON_STATE)
        self._arm_state = bus.latest(Topics.ARM_STATE)
        self._approved: dict[Request, Publisher[Any]] = {
            r: bus.publisher(t) for r, t in APPROVED_TOPIC.items()
        }
        self._request_keys = {r: t.key(bus.rig) for r, t in REQUEST_TOPIC.items()}
        self._phase_request_key = Topics.PHASE_REQUEST.key(bus.rig)
        self._decision = bus.publisher(Topics.DECISION)
        self._phase = bus.publisher(Topics.PHASE)
        self._state = bus.publisher(Topics.SAFETY_STATE)
        self._fault = bus.publisher(Topics.FAULT)
        bus.subscribe(Topics.ESTOP, self._estops.put)
        bus.subscribe(Topics.PHASE_REQUEST, self._phase_requests.put)
        for request, topic in REQUEST_TOPIC.items():
            bus.subscribe(topic, self._handover(request))
        bus.watch_liveliness(liveliness_pattern(bus.rig), self._on_liveliness)
        self._next_state_ns = 0
        self._last_level: m.SafetyLevel | None = None
        log.info(
            "expecting %s; steering by %s",
            ", ".join(config.policy.expected_services),
            config.policy.steering,
        )

    def _now(self) -> Now:
        return Now(self._clock.monotonic_ns(), self._clock.now_ns())

    def _handover(self, request: Request) -> Callable[[Any], None]:
        def put(msg: Any) -> None:
            self._requests.put((request, msg))

        return put

    def _on_liveliness(self, key: str, alive: bool) -> None:
        with self._alive_lock:
            self._alive.append((service_from_liveliness_key(key), alive))
        self._wake.set()

    # ---------------------------------------------------------------- loop
    def step(self, now_mono_ns: int) -> None:
        if not self._threaded:
            self._wake.clear()
            self._tick(now_mono_ns)
            self._serve_arrivals(now_mono_ns + self._period_ns - self._period_ns // 10)
            return
        if self._failure is not None:
            raise RuntimeError("the supervisor's gate thread failed") from self._failure
        with self._lock:
            self._tick(now_mono_ns)
        if self._gate_thread is None:
            self._gate_thread = threading.Thread(target=self._gate, name="supervisor-gate")
            self._gate_thread.start()

    def _gate(self) -> None:
        """The gate thread: requests and e-stops the moment they arrive."""
        try:
            while not (self._stop.is_set() or self._closing.is_set()):
                if not self._wake.wait(self._period_ns / 1e9):
                    continue
                self._wake.clear()
                with self._lock:
                    self._arrivals()
        except BaseException as exc:  # the next tick raises it: the process fails as before
            log.exception("the supervisor's gate thread failed")
            self._failure = exc

    def _tick(self, now_mono_ns: int) -> None:
        now = self._now()
        with self._alive_lock:
            changes = list(self._alive)
            self._alive.clear()
        for service, alive in changes:
            if service != NAME:
                self._core.on_alive(service, alive)
        self._take_estops()
        self._take_streams(now)
        for recv, msg in self._phase_requests.drain():
            self._phase_request(msg, recv)
        self._take_requests()
        transitions, faults = self._core.step(self._now())
        self._publish(transitions, faults)
        if now.mono_ns >= self._next_state_ns:
            self._publish_state()
            self._next_state_ns = now.mono_ns + self._state_period_ns

    def _serve_arrivals(self, until_ns: int) -> None:
        """Lockstep: until shortly before the next cycle, requests and e-stops at once (the
        clock does not wait: everything delivered has been taken already)."""
        while not self._stop.is_set():
            if not self._clock.wait_event(self._wake, until_ns):
                return
            self._wake.clear()
            self._arrivals()

    def _arrivals(self) -> None:
        self._take_estops()
        self._take_streams(self._now())
        self._take_requests()

    def _take_estops(self) -> None:
        for recv, msg in self._estops.drain():
            if self._core.on_estop(msg, recv):
                log.warning(
                    "e-stop %s by %s (%s): %s",
                    "engaged" if msg.engaged else "reset",
                    msg.operator,
                    msg.header.source,
                    msg.reason,
                )
                self._publish_state()

    def _take_streams(self, now: Now) -> None:
        core = self._core
        if (backbone := self._backbone.take()) is not None:
            core.on_backbone(backbone, self._received(self._backbone, now))
        if (assessment := self._assessment.take()) is not None:
            core.on_assessment(assessment, self._received(self._assessment, now))
        if (mpc := self._mpc.take()) is not None:
            core.on_mpc_diagnostics(mpc, self._received(self._mpc, now))
        if (linear := self._linear.take()) is not None:
            core.on_linear_state(linear, self._received(self._linear, now))
        if (tendon := self._tendon_state.take()) is not None:
            core.on_tendon_state(tendon, self._received(self._tendon_state, now))
        if (arm := self._arm_state.take()) is not None:
            core.on_arm_state(arm, self._received(self._arm_state, now))

    @staticmethod
    def _received(reader: LatestReader[Any], now: Now) -> Now:
        age = reader.age_ns(now.mono_ns) or 0
        return Now(now.mono_ns - age, now.wall_ns - age)

    def _take_requests(self) -> None:
        for recv, (request, msg) in self._requests.drain():
            self._answer(self._core.on_request(request, msg, recv))

    def _answer(self, decision: Decision) -> None:
        if decision.fields is not None:
            self._approved[decision.request].send(**decision.fields)
        self._decision.send(
            request_key=self._request_keys[decision.request],
            request_source=decision.source,
            request_seq=decision.seq,
            verdict=decision.verdict,
            reason=decision.reason,
        )
        if decision.verdict is m.Verdict.REFUSED:
            log.debug(
                "refused %s from %s: %s", decision.request.value, decision.source, decision.reason
            )

    def _phase_request(self, msg: m.PhaseRequest, recv: Now) -> None:
        verdict = self._core.on_phase_request(msg, recv)
        (log.info if verdict.accepted else log.warning)(
            "phase request %s by %s: %s", msg.target.value, msg.operator, verdict.reason
        )
        self._decision.send(
            request_key=self._phase_request_key,
            request_source=msg.header.source,
            request_seq=msg.header.seq,
            verdict=m.Verdict.APPROVED if verdict.accepted else m.Verdict.REFUSED,
            reason=verdict.reason[:1024],
        )

    # ---------------------------------------------------------------- outputs
    def _publish(self, transitions: list[PhaseChange], faults: list[FaultEvent]) -> None:
        for change in transitions:
            log.info("phase %s (%s)", change.phase.value, change.reason)
            self._send_phase(change)
        for fault in faults:
            log.log(
                logging.WARNING if fault.active else logging.INFO,
                "fault %s %s/%s: %s",
                "active" if fault.active else "cleared",
                fault.component,
                fault.code,
                fault.message,
            )
            self._fault.send(
                code=fault.code,
                severity=fault.severity,
                component=fault.component,
                message=fault.message[:1024],
                active=fault.active,
            )

    def _send_phase(self, change: PhaseChange) -> None:
        self._phase.send(
            phase=change.phase,
            entered_ns=change.entered_ns,
            allowed_next=change.allowed_next,
            reason=change.reason[:1024],
        )

    def _publish_state(self) -> None:
        now = self._now()
        fields = self._core.safety_state(now)
        if fields["level"] != self._last_level:
            log.info("safety level %s", fields["level"].value)
            self._last_level = fields["level"]
        self._state.send(**fields)
        self._send_phase(self._core.phase_message())

    def close(self) -> None:
        thread, self._gate_thread = self._gate_thread, None
        stop_worker(thread, self._closing, self._wake, "the supervisor's gate thread")


DEFINITION = ServiceDefinition(
    name=NAME,
    summary="the procedure state machine; approves, clamps or refuses every command request",
    config_type=SupervisorConfig,
    build=SupervisorNode,
)
