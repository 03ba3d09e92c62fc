"""The ``linear-driver`` service: the stepper board's two lead-screw axes on the bus.

In: approved axis commands (:data:`Topics.LINEAR_APPROVED`, a bounded queue: the two axes
share the key, so a latest-only slot could lose one axis' command) and the e-stop
(:data:`Topics.ESTOP`, subscribed directly). Out: :class:`LinearAxesState` every loop
(100 Hz by default; the board streams its status at the same rate) and :class:`Fault`
changes (:data:`Topics.FAULT`, active conditions repeated every ``fault_repeat_s``).

The loop, each step: e-stops first; then either the board's frames (status stream,
events) or, while disconnected, a reconnect attempt when its backoff has passed; then the
approved commands (refused while not connected; those that queued up during a reconnect
are refused before the session opens, so nothing from before it is replayed); then the
core's upkeep (velocity lease renewals, deadline stops); then a stream watchdog (no stream
frame for ``stream_timeout_s`` → probe with GET_STATUS; no answer → unresponsive); then
state and faults out. Requests block the loop for one round trip (well under a millisecond
on USB or a pty), or ``reply_timeout_s`` per try when the board does not answer. An e-stop
goes out at once: between steps the loop waits on its arrival (until shortly before the
next step) and sends the ESTOP with its confirmation then; while the link waits for a reply
(a request, its retries, the session's set-up) ESTOP is written between two reads; while
the port is closed the reconnect is brought forward (the session's halt carries the ESTOP).

The session (protocol § 11): open, ``00``, HELLO (version and mechanics checked), STOP all
(and ESTOP if the driver's latch is held), wait for rest, SET_KEEPALIVE, SET_MOTION and
SET_LIMITS per axis, SET_STREAM, GET_STATUS; only then are commands accepted. Any port
error, a board that stops answering, or a board that restarted ends the session: a STOP all
is written blind (a board that still hears us stops; one that does not lets its velocity
lease run out), the port is closed, ``connected=False`` and a Fault are published, and the
driver reconnects with an exponential backoff. Nothing is homed or moved by the driver on
its own, at start-up or after a reconnect (see :mod:`bris.services.linear_driver.core`).
"""

from __future__ import annotations

import collections
import logging
import threading

from pydantic import Field, model_validator

from bris.schemas.messages import AxisId, EStop, LinearAxisCommand, Severity, Verdict
from bris.schemas.topics import Topics
from bris.services.linear_driver.core import (
    BoardMismatchError,
    CoreSettings,
    EtAdvanceSettings,
    FaultChange,
    FaultCode,
    FaultCondition,
    FaultKey,
    FobInsertionSettings,
    LinearCore,
    diff_faults,
)
from bris.services.linear_driver.serial_io import (
    Exchange,
    LinkError,
    PortLostError,
    ProtocolMismatchError,
    StepperLink,
)
from bris.shared.service import ActuatorConfig, Runtime, ServiceDefinition, estop_admitted
from bris.shared.wire import stepper as p

log = logging.getLogger("bris.linear_driver")

#: Approved commands buffered between two steps (both axes share the key).
COMMAND_QUEUE = 64
#: E-stop messages buffered between two steps (never expected to fill).
ESTOP_QUEUE = 256


class LinearDriverConfig(ActuatorConfig):
    loop_hz: float = Field(default=100.0, gt=0.0, le=1000.0)
    port: str = Field(default="/dev/ttyACM0", min_length=1, description="serial device")
    baudrate: int = Field(default=921_600, gt=0, description="ignored by USB CDC")
    reply_timeout_s: float = Field(default=p.REPLY_TIMEOUT_S, gt=0.0, le=1.0)
    max_retries: int = Field(default=p.MAX_RETRIES, ge=0, le=10)
    stream_rate_hz: int = Field(default=100, ge=1, le=p.STREAM_RATE_MAX_HZ)
    stream_timeout_s: float = Field(
        default=0.1, gt=0.0, le=5.0, description="no stream frame this long → probe"
    )
    keepalive_ms: int = Field(
        default=p.KEEPALIVE_DEFAULT_MS,
        ge=p.KEEPALIVE_MIN_MS,
        le=p.KEEPALIVE_MAX_MS,
        description="the board's velocity lease",
    )
    command_deadline_s: float = Field(
        default=0.1, gt=0.0, le=2.0, description="a velocity command's freshness"
    )
    reconnect_initial_s: float = Field(default=0.1, gt=0.0, le=10.0)
    reconnect_max_s: float = Field(default=2.0, gt=0.0, le=60.0)
    settle_timeout_s: float = Field(
        default=2.0, gt=0.0, le=30.0, description="for the axes to come to rest at connect"
    )
    line_error_hold_s: float = Field(default=1.0, gt=0.0, le=60.0)
    fault_repeat_s: float = Field(default=1.0, gt=0.0, le=60.0)
    fob_insertion: FobInsertionSettings = FobInsertionSettings()
    et_advance: EtAdvanceSettings = EtAdvanceSettings()

    @model_validator(mode="after")
    def _consistent(self) -> LinearDriverConfig:
        if self.keepalive_ms / 1000.0 < 3.0 / self.loop_hz:
            raise ValueError("keepalive_ms must cover at least 3 loop periods (renewals)")
        if self.stream_timeout_s < 2.0 / self.stream_rate_hz:
            raise ValueError("stream_timeout_s must cover at least 2 stream periods")
        if self.reconnect_initial_s > self.reconnect_max_s:
            raise ValueError("reconnect_initial_s exceeds reconnect_max_s")
        return self


class SessionFailedError(LinkError):
    """The board answered but the session could not be set up (or became void)."""

    def __init__(self, code: FaultCode, message: str) -> None:
        super().__init__(message)
        self.code = code


def _fault_code(exc: LinkError) -> FaultCode:
    if isinstance(exc, SessionFailedError):
        return exc.code
    if isinstance(exc, PortLostError):
        return FaultCode.PORT_LOST
    if isinstance(exc, ProtocolMismatchError):
        return FaultCode.PROTOCOL_MISMATCH
    return FaultCode.BOARD_UNRESPONSIVE


class LinearDriverNode:
    def __init__(self, config: LinearDriverConfig, runtime: Runtime) -> None:
        self._config = config
        self._clock = runtime.clock
        self._stop = runtime.stop
        self._core = LinearCore(
            {AxisId.FOB_INSERTION: config.fob_insertion, AxisId.ET_ADVANCE: config.et_advance},
            CoreSettings(
                command_deadline_s=config.command_deadline_s,
                keepalive_ms=config.keepalive_ms,
                stream_rate_hz=config.stream_rate_hz,
                line_error_hold_s=config.line_error_hold_s,
            ),
        )
        self._link = StepperLink(
            config.port,
            baudrate=config.baudrate,
            reply_timeout_s=config.reply_timeout_s,
            max_retries=config.max_retries,
            between=self._urgent,
        )
        bus = runtime.bus
        self._state = bus.publisher(Topics.LINEAR_STATE)
        self._faults = bus.publisher(Topics.FAULT)
        self._commands = bus.queue(Topics.LINEAR_APPROVED, maxlen=COMMAND_QUEUE)
        self._estops: collections.deque[EStop] = collections.deque(maxlen=ESTOP_QUEUE)
        self._estop_now = threading.Event()  # an engage to put on the line at once
        self._estop_in = threading.Event()  # any e-stop message: wakes the loop
        self._period_ns = round(1e9 / config.loop_hz)
        bus.subscribe(Topics.ESTOP, self._on_estop)
        now = self._clock.monotonic_ns()
        self._next_connect_ns = now
        self._backoff_s = config.reconnect_initial_s
        self._last_stream_ns = now
        self._published: dict[FaultKey, FaultCondition] = {}
        self._next_repeat_ns = now

    @property
    def core(self) -> LinearCore:
        return self._core

    # ------------------------------------------------------------------ hand-over

    def _on_estop(self, message: EStop) -> None:
        """Zenoh's thread: hand over, and flag an engage for the link's waits."""
        if not estop_admitted(message, self._config.estop_reset_sources):
            return
        self._estops.append(message)
        if message.engaged:
            self._estop_now.set()
        self._estop_in.set()

    def _urgent(self) -> None:
        """Runs while the link waits for bytes: an e-stop goes out before the reply."""
        if self._estop_now.is_set():
            self._estop_now.clear()
            log.warning("e-stop during a request: ESTOP written at once")
            self._link.send_unacked(p.Estop())

    # ------------------------------------------------------------------ loop

    def step(self, now_mono_ns: int) -> None:
        now = now_mono_ns
        try:
            self._handle_estops(now)
            if self._core.connected:
                self._absorb(self._link.poll())
            elif now >= self._next_connect_ns:
                self._connect(now)
            self._handle_commands(now)  # refused while not connected
            requests = self._core.tick(now)
            if self._core.connected:
                for request in requests:
                    self._send(request)
                self._watch_stream()
        except LinkError as exc:
            self._lost(exc, now)
        self._publish(now)
        self._serve_estops(now + self._period_ns - self._period_ns // 10)

    def _serve_estops(self, until_ns: int) -> None:
        """Until shortly before the next step: an e-stop is handled the moment it arrives
        (in lockstep the clock does not wait: it is handled at the next step)."""
        while not self._stop.is_set():
            if not self._clock.wait_event(self._estop_in, until_ns):
                return
            now = self._clock.monotonic_ns()
            try:
                self._handle_estops(now)
                latched_away = not self._core.connected and self._core.estop_latched
                if latched_away and now >= self._next_connect_ns:
                    self._connect(now)
            except LinkError as exc:
                self._lost(exc, now)
            self._publish(now)

    def _handle_estops(self, now: int) -> None:
        self._estop_in.clear()
        while self._estops:
            message = self._estops.popleft()
            if message.engaged:
                self._estop_now.clear()  # handled here, with confirmation
                log.warning("e-stop engaged by %s: %s", message.operator, message.reason)
            else:
                log.info("e-stop reset asked by %s", message.operator)
            reason = f"{message.reason} (by {message.operator})"
            for request in self._core.estop(message.engaged, reason, now, message.operator):
                self._send(request)
            if message.engaged and not self._core.connected:
                self._next_connect_ns = now  # the session's halt carries the ESTOP: now

    def _handle_commands(self, now: int) -> None:
        for command in self._commands.drain():
            self._command(command, now)

    def _command(self, command: LinearAxisCommand, now: int) -> None:
        decision = self._core.command(command, now)
        if decision.verdict is Verdict.REFUSED:
            log.debug("%s %s refused: %s", command.axis, command.mode, decision.reason)
        for request in decision.requests:
            self._send(request)

    def _send(self, request: p.Request) -> Exchange:
        exchange = self._link.request(request)
        self._absorb(exchange.before)
        if isinstance(exchange.reply, p.Status):
            self._on_status(exchange.reply)
        self._core.reply(request, exchange.reply)
        if isinstance(exchange.reply, p.Nack):
            log.debug("%s refused by the board: %s", request, exchange.reply.error.name)
        return exchange

    def _absorb(self, messages: list[p.BoardMessage] | tuple[p.BoardMessage, ...]) -> None:
        for message in messages:
            if isinstance(message, p.StatusStream):
                self._last_stream_ns = self._clock.monotonic_ns()
                self._on_status(message)
            elif isinstance(message, p.Event):
                log.info(
                    "board event %s axis %s detail %s",
                    message.event.name,
                    message.axis,
                    message.detail,
                )
        self._core.host_line_errors(self._link.line_errors, self._clock.monotonic_ns())

    def _on_status(self, status: p.Status) -> None:
        void = self._core.status(status, self._clock.monotonic_ns())
        if void is not None:
            raise SessionFailedError(FaultCode.BOARD_RESTARTED, void)

    def _watch_stream(self) -> None:
        silent_ns = self._clock.monotonic_ns() - self._last_stream_ns
        if silent_ns <= self._config.stream_timeout_s * 1e9:
            return
        log.warning("no status stream for %.0f ms: probing the board", silent_ns / 1e6)
        self._send(p.GetStatus())  # UnresponsiveError if it does not answer either
        self._send(p.SetStream(self._config.stream_rate_hz))
        self._last_stream_ns = self._clock.monotonic_ns()

    # ------------------------------------------------------------------ session

    def _connect(self, now: int) -> None:
        log.info("connecting to the stepper board on %s", self._config.port)
        try:
            self._link.open()
            # A probe: one try, so a board that does not answer blocks the loop one timeout.
            info = self._link.request(p.Hello(), retries=0).reply
            if not isinstance(info, p.HelloInfo):
                raise ProtocolMismatchError(f"HELLO answered with {type(info).__name__}")
            try:
                halt, configure = self._core.begin_session(info)
            except BoardMismatchError as exc:
                raise SessionFailedError(FaultCode.BOARD_MISMATCH, str(exc)) from None
            for request in halt:
                self._send(request)
            self._settle()
            for request in configure:
                reply = self._send(request).reply
                if isinstance(reply, p.Nack):
                    raise SessionFailedError(
                        FaultCode.BOARD_MISMATCH,
                        f"the board refused {request}: {reply.error.name}",
                    )
            self._send(p.GetStatus())
        except LinkError as exc:
            self._lost(exc, now)
            return
        self._handle_commands(now)  # what queued up while away is refused, not replayed
        self._core.session_ready()
        self._backoff_s = self._config.reconnect_initial_s
        self._last_stream_ns = self._clock.monotonic_ns()
        log.info(
            "connected: %s %s, %d axes, lease %d ms",
            info.firmware_id,
            ".".join(str(v) for v in info.firmware_version),
            len(info.axes),
            self._config.keepalive_ms,
        )

    def _settle(self) -> None:
        """Wait (bounded) for every axis to come to rest after the session's STOP all."""
        deadline_ns = self._clock.monotonic_ns() + round(self._config.settle_timeout_s * 1e9)
        while True:
            reply = self._send(p.GetStatus()).reply
            if isinstance(reply, p.Status) and not any(
                a.flags & p.AxisFlag.MOVING for a in reply.axes
            ):
                return
            if self._clock.monotonic_ns() > deadline_ns or self._stop.wait(0.01):
                raise SessionFailedError(
                    FaultCode.BOARD_UNRESPONSIVE,
                    f"the axes did not come to rest within {self._config.settle_timeout_s} s",
                )

    def _lost(self, exc: LinkError, now: int) -> None:
        code = _fault_code(exc)
        was_connected = self._core.connected
        if self._link.is_open and not isinstance(exc, PortLostError):
            # Blind: a board that hears us but whose replies are lost stops too.
            try:
                if self._core.estop_latched:
                    self._link.send_unacked(p.Estop())
                self._link.send_unacked(p.Stop(p.ALL_AXES))
            except LinkError:
                pass
        self._link.close()
        self._core.link_down(code, str(exc))
        if code in (FaultCode.PROTOCOL_MISMATCH, FaultCode.BOARD_MISMATCH):
            delay = self._config.reconnect_max_s  # someone must change the board or config
        elif was_connected:
            delay = 0.0  # a glitch: try again at once, then back off
        else:
            delay = self._backoff_s
            self._backoff_s = min(2.0 * self._backoff_s, self._config.reconnect_max_s)
        self._next_connect_ns = now + round(delay * 1e9)
        level = logging.WARNING if was_connected else logging.DEBUG
        log.log(level, "%s: %s (next try in %.2f s)", code.value, exc, delay)
        if was_connected:
            log.info("link statistics: %s", self._link.stats)

    # ------------------------------------------------------------------ out

    def _publish(self, now: int) -> None:
        states = self._core.axis_states()
        self._state.send(
            fob_insertion=states[AxisId.FOB_INSERTION],
            et_advance=states[AxisId.ET_ADVANCE],
            connected=self._core.connected,
        )
        faults = self._core.faults(now)
        changes = diff_faults(self._published, faults)
        self._published = faults
        for change in changes:
            c = change.condition
            serious = c.severity in (Severity.ERROR, Severity.CRITICAL)
            log.log(
                logging.ERROR if serious and change.active else logging.INFO,
                "fault %s %s/%s: %s",
                "raised" if change.active else "cleared",
                c.component,
                c.code.value,
                c.message,
            )
        if now >= self._next_repeat_ns:
            # Active conditions again, for a subscriber that joined late.
            self._next_repeat_ns = now + round(self._config.fault_repeat_s * 1e9)
            changed = {c.condition.key for c in changes}
            changes += [FaultChange(c, True) for k, c in faults.items() if k not in changed]
        for change in changes:
            c = change.condition
            self._faults.send(
                code=c.code.value,
                severity=c.severity,
                component=c.component,
                message=c.message,
                active=change.active,
            )

    def close(self) -> None:
        """Leave the axes at rest: STOP all and the stream off, then the port closed."""
        if self._link.is_open:
            try:
                self._link.request(p.Stop(p.ALL_AXES), retries=1)
                self._link.request(p.SetStream(0), retries=0)
            except LinkError as exc:
                log.warning("closing: %s", exc)
        self._link.close()


DEFINITION = ServiceDefinition(
    name="linear-driver",
    summary="the stepper board's lead-screw axes (FOB insertion, ET advance) over serial",
    config_type=LinearDriverConfig,
    build=LinearDriverNode,
)
