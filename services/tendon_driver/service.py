"""The ``tendon-driver`` service: approved tendon torques in, tendon state out, on a Dynamixel bus.

Each loop iteration (``loop_hz``, at least 100 Hz):

1. take e-stops (``safety/estop``, subscribed directly, every message in order), approved
   actions (``cmd/tendon/action/approved``) and the newest approved command
   (``cmd/tendon/approved``; requests are never read);
2. decide (:class:`~bris.services.tendon_driver.core.CommandGate`): goals clamped by the
   driver's own limits, the host-side command deadline, the e-stop latch, hardware faults;
3. one Sync Write of Goal Current (it also feeds the servos' bus watchdogs), torque changes
   (e-stop: off at once; on again only with Goal Current 0 written first), reboots;
4. two Sync Reads (Torque Enable .. Hardware Error Status, Present Current .. Position),
   every tenth iteration a third of Bus Watchdog (a fired one is reported and re-armed with
   Goal Current 0); then ``state/tendon`` is published;
5. faults diffed into ``safety/fault`` messages (hardware error bits by name, the command
   deadline, the bus, a fired watchdog);
6. until shortly before the next iteration, a new approved command or an e-stop is written
   the moment it arrives (one Sync Write; ``write_on_arrival``), so command-to-servo
   latency does not wait for the next cycle; one that arrives during the cycle's reads goes
   out between two of their packets.

An e-stop does not wait for the cycle either: while the loop is inside a bus exchange (a
Sync Read, its retries, the start-up after a reconnect) the e-stop's Goal Current 0 and
Torque Enable 0 go out between two packets, and a receive wait in progress is cut short
once the line is quiet (see :mod:`~bris.services.tendon_driver.dynamixel_io`). An e-stop
while the port is closed brings the reconnect forward (start-up begins with torque off).

When the port fails or the bus stops answering (``max_failed_iterations`` in a row) the
driver sends Goal Current 0 as a last try, closes the port, publishes ``connected=False``
and a fault, and reopens with exponential backoff, re-running the whole start-up each
time; a latched hardware error stays reported meanwhile and a REBOOT is refused. The bus
watchdog (``watchdog_ms``) stops the servos if that last write did not get through. On
SIGTERM the tendons are left slack with the torque off. Safe states, the operating mode and
the torque constant: see :mod:`bris.services.tendon_driver.core`.
"""

from __future__ import annotations

import collections
import logging
import threading
from typing import Generic, TypeVar

from pydantic import Field, model_validator

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.services.tendon_driver.core import (
    DATASHEET_TORQUE_CONSTANT_NM_PER_A,
    LINK_COMPONENT,
    WATCHDOG_TRIPPED,
    Calibration,
    CommandGate,
    Decision,
    FaultBook,
    FaultDetail,
    FaultKey,
    FaultReport,
    Mode,
    ServoReading,
    deadline_fault,
    hardware_faults,
    readout,
    tendon_component,
    watchdog_units,
)
from bris.services.tendon_driver.dynamixel_io import (
    CommError,
    DynamixelIO,
    PortError,
    ServoSettings,
    StartupError,
)
from bris.shared.clock import Clock
from bris.shared.safety import TENDON_MAX_TORQUE_NM
from bris.shared.service import ActuatorConfig, Runtime, ServiceDefinition, estop_admitted

log = logging.getLogger(__name__)

NAME = "tendon-driver"
M = TypeVar("M", m.TendonCommand, m.EStop)
#: Sync Writes on arrival between two cycles, at most (a flood cannot saturate the bus).
MAX_ARRIVAL_WRITES = 2
WATCHDOG_CHECK_EVERY = 10  # iterations between Bus Watchdog reads
TORQUE_RETRY_NS = 250_000_000  # between attempts to switch one servo's torque on
#: A servo's turnaround before its status packet, ms (e-Manual: well under this at 0 delay).
REPLY_MARGIN_MS = 1.0
#: Baud rates the XM430 supports (Baud Rate (8) values 0..7).
XM430_BAUDRATES = (9_600, 57_600, 115_200, 1_000_000, 2_000_000, 3_000_000, 4_000_000, 4_500_000)

Tendon4Float = tuple[float, float, float, float]


class TendonDriverConfig(ActuatorConfig):
    loop_hz: float = Field(default=100.0, ge=100.0, le=1000.0, description="bus cycles per second")
    port: str = Field(default="/dev/ttyUSB0", min_length=1, description="serial device")
    baudrate: int = Field(default=1_000_000, description="bus baud rate (the servos' setting)")
    ids: tuple[int, int, int, int] = Field(
        default=(1, 2, 3, 4), description="servo ids of tendons 0..3 (up, right, down, left)"
    )
    torque_constant_nm_per_a: float = Field(
        default=DATASHEET_TORQUE_CONSTANT_NM_PER_A,
        gt=0.0,
        le=10.0,
        description="output torque per ampere; datasheet 3.0 N·m / 2.3 A at 12 V",
    )
    pulley_radius_m: float = Field(
        default=0.006, gt=0.0, le=0.1, description="tension = τ / r (the sim's pulley: 6 mm)"
    )
    current_limit_a: float = Field(
        default=0.3,
        gt=0.0,
        le=3.209,
        description="Current Limit (38) written to EEPROM: the servo's own backstop",
    )
    max_torque_nm: Tendon4Float = Field(
        default=(TENDON_MAX_TORQUE_NM,) * 4,
        description="driver's own cap per tendon, N·m (0.18 N·m = 30 N at r = 6 mm)",
    )
    pull_sign: tuple[int, int, int, int] = Field(
        default=(1, 1, 1, 1), description="sign of motor current that pulls each tendon"
    )
    command_deadline_s: float = Field(
        default=0.1, gt=0.0, le=5.0, description="no fresh approved command → tendons slack"
    )
    watchdog_ms: int = Field(
        default=100, ge=20, le=2540, description="Bus Watchdog (98), a multiple of 20 ms"
    )
    return_delay_us: int = Field(
        default=0, ge=0, le=508, description="Return Delay Time (9), a multiple of 2 µs"
    )
    latency_timer_ms: float = Field(
        default=16.0, ge=0.0, le=100.0, description="USB adapter latency, for SDK timeouts"
    )
    retries: int = Field(default=1, ge=0, le=5, description="repeats of a failed transaction")
    max_failed_iterations: int = Field(
        default=3, ge=1, le=100, description="failed cycles in a row before the bus is lost"
    )
    write_on_arrival: bool = Field(
        default=True,
        description="write a new approved command (or an e-stop) at once between cycles",
    )
    reboot_grace_s: float = Field(
        default=1.0, ge=0.0, le=10.0, description="failed cycles tolerated after a REBOOT"
    )
    reconnect_min_s: float = Field(default=0.05, gt=0.0, le=10.0)
    reconnect_max_s: float = Field(default=1.0, gt=0.0, le=60.0)

    @model_validator(mode="after")
    def _consistent(self) -> TendonDriverConfig:
        if len(set(self.ids)) != len(self.ids) or not all(0 <= i <= 252 for i in self.ids):
            raise ValueError(f"ids {self.ids}: four distinct ids in 0..252")
        if self.baudrate not in XM430_BAUDRATES:
            raise ValueError(f"baudrate {self.baudrate} is not an XM430 rate {XM430_BAUDRATES}")
        watchdog_units(self.watchdog_ms)  # multiple of 20
        if self.watchdog_ms / 1e3 < 3.0 / self.loop_hz:
            raise ValueError("watchdog_ms must cover at least three loop periods")
        if self.return_delay_us % 2:
            raise ValueError("return_delay_us is a multiple of 2")
        if self.command_deadline_s < 2.0 / self.loop_hz:
            raise ValueError("command_deadline_s must cover at least two loop periods")
        if self.reconnect_max_s < self.reconnect_min_s:
            raise ValueError("reconnect_max_s < reconnect_min_s")
        self.calibration()  # raises on a bad combination
        for index, limit in enumerate(self.max_torque_nm):
            needed_a = limit / self.torque_constant_nm_per_a
            if needed_a > self.current_limit_a:
                raise ValueError(
                    f"max_torque_nm[{index}] = {limit} needs {needed_a:.3f} A, above "
                    f"current_limit_a = {self.current_limit_a}"
                )
        return self

    def calibration(self) -> Calibration:
        return Calibration(
            torque_constant_nm_per_a=self.torque_constant_nm_per_a,
            pulley_radius_m=self.pulley_radius_m,
            current_limit_a=self.current_limit_a,
            max_torque_nm=tuple(self.max_torque_nm),
            pull_sign=tuple(self.pull_sign),
        )

    def servo_settings(self) -> ServoSettings:
        return ServoSettings(
            current_limit_units=self.calibration().current_limit_units,
            watchdog_units=watchdog_units(self.watchdog_ms),
            return_delay_units=self.return_delay_us // 2,
        )


class PreemptedError(Exception):
    """An e-stop was written in the middle of a bus cycle: the cycle ends there."""


class Inbox(Generic[M]):
    """Hand-over from the bus callback: the newest ``maxlen`` messages with their receive
    times; every arrival wakes the loop."""

    def __init__(self, maxlen: int, wake: threading.Event, clock: Clock) -> None:
        self._items: collections.deque[tuple[int, M]] = collections.deque(maxlen=maxlen)
        self._lock = threading.Lock()
        self._wake = wake
        self._clock = clock

    def put(self, message: M) -> None:
        with self._lock:
            self._items.append((self._clock.monotonic_ns(), message))
        self._wake.set()

    def pending(self) -> bool:
        with self._lock:
            return bool(self._items)

    def drain(self) -> list[tuple[int, M]]:
        with self._lock:
            items = list(self._items)
            self._items.clear()
        return items


class TendonDriverNode:
    def __init__(self, config: TendonDriverConfig, runtime: Runtime) -> None:
        self.config = config
        self._calibration = config.calibration()
        self._settings = config.servo_settings()
        self._gate = CommandGate(self._calibration, round(config.command_deadline_s * 1e9))
        self._faults = FaultBook()
        #: an engaged e-stop arrived (Zenoh's thread): the bus I/O lets it through at once
        self._urgent = threading.Event()
        self._io = DynamixelIO(
            config.port,
            config.baudrate,
            config.ids,
            latency_timer_ms=config.latency_timer_ms,
            retries=config.retries,
            between=self._between_packets,
            urgent=self._urgent,
            # turnaround plus every servo's return delay before its reply of a Sync Read
            reply_margin_ms=REPLY_MARGIN_MS + len(config.ids) * config.return_delay_us / 1e3,
        )
        bus = runtime.bus
        self._clock = runtime.clock
        self._stop = runtime.stop
        self._period_ns = round(1e9 / config.loop_hz)
        self._wake = threading.Event()
        self._commands: Inbox[m.TendonCommand] = Inbox(1, self._wake, runtime.clock)
        self._estops: Inbox[m.EStop] = Inbox(64, self._wake, runtime.clock)
        bus.subscribe(Topics.TENDON_APPROVED, self._commands.put)
        bus.subscribe(Topics.ESTOP, self._on_estop)
        self._actions = bus.queue(Topics.TENDON_ACTION_APPROVED, maxlen=16)
        self._state = bus.publisher(Topics.TENDON_STATE)
        self._fault_pub = bus.publisher(Topics.FAULT)
        n = len(config.ids)
        self._readings: tuple[ServoReading, ...] | None = None
        self._last_position: tuple[float, ...] = (0.0,) * n
        self._last_errors: tuple[int, ...] = (0,) * n
        self._link_fault: tuple[FaultKey, FaultDetail] | None = None
        self._failed_iterations = 0
        self._backoff_s = config.reconnect_min_s
        self._next_connect_ns = 0
        self._iteration = 0
        self._torque_attempt_ns: dict[int, int] = {}
        self._reboot_grace_until_ns = 0
        self._decision: Decision | None = None
        self._in_cycle = False
        cal = self._calibration
        log.info(
            "tendon caps %s N·m = %s N at r = %.4f m (k_t %.4f N·m/A, current limit %.3f A = %d)",
            list(cal.max_torque_nm),
            [round(cal.tension_n(t), 1) for t in cal.max_torque_nm],
            cal.pulley_radius_m,
            cal.torque_constant_nm_per_a,
            cal.current_limit_a,
            cal.current_limit_units,
        )

    # ---------------------------------------------------------------- loop
    def step(self, now_mono_ns: int) -> None:
        self._iteration += 1
        self._wake.clear()
        self._take_inputs()
        reboot = self._take_actions()
        try:
            if self._io.is_open:
                self._cycle(now_mono_ns, reboot)
            else:
                self._decision = self._gate.decide(now_mono_ns, None)
                if now_mono_ns >= self._next_connect_ns:
                    self._connect(now_mono_ns)
                if not self._io.is_open:
                    self._publish_disconnected()
        except PortError as exc:
            self._lose(now_mono_ns, "port_lost", str(exc))
        self._publish_faults(now_mono_ns)
        if self.config.write_on_arrival:
            self._serve_arrivals(now_mono_ns + self._period_ns - self._period_ns // 10)

    def _serve_arrivals(self, until_ns: int) -> None:
        """Until shortly before the next cycle: a new approved command or an e-stop goes to
        the servos at once (one Sync Write) instead of waiting for the next cycle. Reads,
        torque-on and everything else stay in the cycle."""
        writes = 0
        while writes < MAX_ARRIVAL_WRITES and self._io.is_open and not self._stop.is_set():
            remaining_ns = until_ns - self._clock.monotonic_ns()
            if remaining_ns <= 0 or not self._wake.wait(remaining_ns / 1e9):
                return
            self._wake.clear()
            self._take_inputs()
            now_ns = self._clock.monotonic_ns()
            decision = self._gate.decide(now_ns, self._readings)
            self._decision = decision
            try:
                self._io.write_goals(decision.goal_units)
                if decision.mode is Mode.ESTOP:
                    self._io.write_torque([(i, False) for i in self._io.ids])
            except CommError as exc:
                log.warning("write on arrival failed: %s", exc)
                return
            except PortError as exc:
                self._lose(now_ns, "port_lost", str(exc))
                return
            writes += 1

    def _on_estop(self, message: m.EStop) -> None:
        """Zenoh's thread: hand over; an engage also interrupts the bus I/O."""
        if not estop_admitted(message, self.config.estop_reset_sources):
            return
        self._estops.put(message)
        if message.engaged:
            self._urgent.set()

    def _between_packets(self) -> None:
        """Runs before each packet the I/O sends (and after a receive wait an e-stop cut
        short): an engaged e-stop goes to the servos now, not after the exchange; inside a
        cycle, so does a new approved command (``write_on_arrival``) that came in during its
        reads, instead of waiting for the cycle's end."""
        if not self._urgent.is_set():
            if self._in_cycle and self.config.write_on_arrival and self._commands.pending():
                self._write_arrived_command()
            return
        self._urgent.clear()
        self._take_estops()
        decision = self._gate.decide(self._clock.monotonic_ns(), self._readings)
        if decision.mode is not Mode.ESTOP:
            return
        self._decision = decision
        self._io.write_goals(decision.goal_units)
        self._io.write_torque([(i, False) for i in self._io.ids])
        log.warning("e-stop during a bus exchange: goal 0 and torque off written at once")
        if self._in_cycle:
            raise PreemptedError  # the rest of this cycle was decided before the e-stop

    def _write_arrived_command(self) -> None:
        """A command that arrived mid-cycle: one Sync Write of its goals between two packets
        (torque changes stay in the cycle)."""
        self._take_commands()
        decision = self._gate.decide(self._clock.monotonic_ns(), self._readings)
        self._decision = decision
        self._io.write_goals(decision.goal_units)

    def _take_estops(self) -> None:
        for _, estop in self._estops.drain():
            if self._gate.estop(estop.engaged, estop.reason, estop.operator):
                log.warning(
                    "e-stop %s by %s: %s",
                    "engaged" if estop.engaged else "reset",
                    estop.operator,
                    estop.reason,
                )
                if estop.engaged and not self._io.is_open:
                    self._next_connect_ns = 0  # start-up turns the torque off: try now

    def _take_inputs(self) -> None:
        self._urgent.clear()  # the e-stops are taken here
        self._take_estops()
        self._take_commands()

    def _take_commands(self) -> None:
        for recv_ns, command in self._commands.drain():
            self._gate.command(command.torque_nm.tolist(), recv_ns)

    def _take_actions(self) -> tuple[int, ...]:
        """Approved actions into the gate; returns the tendons to reboot this cycle."""
        reboot: tuple[int, ...] = ()
        for action in self._actions.drain():
            if action.action is m.DeviceActionKind.REBOOT and self._readings is None:
                self._faults.pulse(
                    FaultKey("action_ignored", LINK_COMPONENT),
                    FaultDetail(
                        m.Severity.WARNING,
                        f"reboot {list(action.targets)} refused: the bus is not connected",
                    ),
                )
                continue
            result = self._gate.action(action.action, action.targets)
            log.info("approved %s for %s (%s)", action.action.value, action.targets, action.reason)
            reboot += result.reboot
            if result.rejected or result.note:
                rejected = f"no tendon {list(result.rejected)}; " if result.rejected else ""
                self._faults.pulse(
                    FaultKey("action_ignored", LINK_COMPONENT),
                    FaultDetail(
                        m.Severity.INFO,
                        f"{action.action.value} {list(action.targets)}: {rejected}{result.note}",
                    ),
                )
        return reboot

    def _cycle(self, now_ns: int, reboot: tuple[int, ...]) -> None:
        self._in_cycle = True
        try:
            self._cycle_inner(now_ns, reboot)
        except PreemptedError:
            log.info("bus cycle cut short by an e-stop")
        finally:
            self._in_cycle = False

    def _cycle_inner(self, now_ns: int, reboot: tuple[int, ...]) -> None:
        io = self._io
        decision = self._gate.decide(now_ns, self._readings)
        self._decision = decision
        try:
            io.write_goals(decision.goal_units)
            self._apply_torque(now_ns, decision)
            for index in reboot:
                self._reboot(now_ns, index)
            readings = io.read_state()
            if self._iteration % WATCHDOG_CHECK_EVERY == 0:
                self._check_watchdogs(io.read_watchdogs())
            if decision.mode is Mode.ESTOP and any(r.torque_enabled for r in readings):
                # The torque-off write did not land (or raced this read): say it again now.
                io.write_goals([0] * len(readings))
                io.write_torque([(i, False) for i in io.ids])
        except (CommError, StartupError) as exc:
            if now_ns < self._reboot_grace_until_ns:
                log.info("bus cycle failed while a servo reboots: %s", exc)
                return
            self._failed_iterations += 1
            log.warning("bus cycle failed (%d in a row): %s", self._failed_iterations, exc)
            if self._failed_iterations >= self.config.max_failed_iterations:
                self._lose(now_ns, "bus_not_answering", str(exc))
            return
        self._failed_iterations = 0
        self._readings = readings
        self._publish_state(readings)

    def _apply_torque(self, now_ns: int, decision: Decision) -> None:
        """Torque off at once where it must go; on (Goal Current 0 first) where it may."""
        readings = self._readings
        if readings is None:
            return
        io = self._io
        off = [
            (servo_id, False)
            for servo_id, want, r in zip(io.ids, decision.torque_on, readings, strict=True)
            if r.torque_enabled and not want
        ]
        if off:
            io.write_torque(off)
        for servo_id, want, r in zip(io.ids, decision.torque_on, readings, strict=True):
            if not want or r.torque_enabled or r.hardware_error:
                continue
            last = self._torque_attempt_ns.get(servo_id)
            if last is not None and now_ns - last < TORQUE_RETRY_NS:
                continue
            self._torque_attempt_ns[servo_id] = now_ns
            try:
                io.enable_torque(servo_id, self._settings.watchdog_units)
                log.info("id %d: torque on", servo_id)
            except (CommError, StartupError) as exc:
                log.warning("id %d: torque on failed: %s", servo_id, exc)

    def _reboot(self, now_ns: int, index: int) -> None:
        """REBOOT one servo. It comes back torque-off with Goal Current = Current Limit; the
        next Sync Write zeroes the goal and torque returns only through TORQUE_ON (with Goal
        Current 0 written first). A real servo takes a moment to boot: failed cycles within
        ``reboot_grace_s`` do not count towards losing the bus."""
        servo_id = self._io.ids[index]
        self._reboot_grace_until_ns = now_ns + round(self.config.reboot_grace_s * 1e9)
        try:
            self._io.reboot(servo_id)
            log.info("id %d (tendon %d) rebooted: torque off until TORQUE_ON", servo_id, index)
        except CommError as exc:
            self._faults.pulse(
                FaultKey("reboot_failed", tendon_component(index)),
                FaultDetail(m.Severity.ERROR, f"servo id {servo_id}: {exc}"),
            )

    def _check_watchdogs(self, values: tuple[int, ...]) -> None:
        for index, (servo_id, value) in enumerate(zip(self._io.ids, values, strict=True)):
            if value != WATCHDOG_TRIPPED:
                continue
            self._faults.pulse(
                FaultKey("bus_watchdog_expired", tendon_component(index)),
                FaultDetail(
                    m.Severity.WARNING,
                    f"servo id {servo_id}: bus watchdog fired (no packet for "
                    f"{self.config.watchdog_ms} ms); re-armed with goal 0",
                ),
            )
            self._io.rearm(servo_id, self._settings.watchdog_units)

    # ---------------------------------------------------------------- connection
    def _connect(self, now_ns: int) -> None:
        io = self._io
        try:
            io.open()
            report = io.configure(self._settings)
            readings = io.read_state()
        except (PortError, CommError, StartupError) as exc:
            io.close()
            code = "startup_failed"
            if isinstance(exc, PortError):
                code = "port_lost"
            elif isinstance(exc, CommError):
                code = "bus_not_answering"
            self._set_link_fault(code, f"{self.config.port}: {exc}")
            self._next_connect_ns = now_ns + round(self._backoff_s * 1e9)
            self._backoff_s = min(self._backoff_s * 2.0, self.config.reconnect_max_s)
            return
        log.info(
            "connected on %s: models %s, EEPROM written for ids %s, watchdog had fired on %s",
            self.config.port,
            report.models,
            list(report.eeprom_written),
            list(report.watchdog_had_fired),
        )
        for servo_id in report.watchdog_had_fired:
            index = io.ids.index(servo_id)
            self._faults.pulse(
                FaultKey("bus_watchdog_expired", tendon_component(index)),
                FaultDetail(
                    m.Severity.WARNING,
                    f"servo id {servo_id}: the bus watchdog stopped it while the bus was away; "
                    "re-armed with goal 0",
                ),
            )
        self._link_fault = None
        self._backoff_s = self.config.reconnect_min_s
        self._failed_iterations = 0
        self._torque_attempt_ns.clear()
        self._readings = readings
        self._decision = self._gate.decide(now_ns, readings)
        try:
            self._apply_torque(now_ns, self._decision)
        except CommError as exc:
            log.warning("torque after start-up: %s", exc)
        self._publish_state(readings)

    def _lose(self, now_ns: int, code: str, message: str) -> None:
        log.error("bus lost (%s): %s", code, message)
        self._io.best_effort_slack()
        self._io.close()
        self._readings = None
        self._decision = self._gate.decide(now_ns, None)
        self._failed_iterations = 0
        self._set_link_fault(code, message)
        self._next_connect_ns = now_ns + round(self._backoff_s * 1e9)
        self._publish_disconnected()

    def _set_link_fault(self, code: str, message: str) -> None:
        key = FaultKey(code, LINK_COMPONENT)
        if self._link_fault is None or self._link_fault[0] != key:
            self._link_fault = (key, FaultDetail(m.Severity.ERROR, message[:1024]))

    # ---------------------------------------------------------------- publishing
    def _publish_state(self, readings: tuple[ServoReading, ...]) -> None:
        out = readout(self._calibration, readings)
        self._last_position = out.position_rad
        self._last_errors = out.hardware_error
        self._state.send(
            position_rad=out.position_rad,
            velocity_rad_s=out.velocity_rad_s,
            current_a=out.current_a,
            torque_nm=out.torque_nm,
            hardware_error=out.hardware_error,
            torque_enabled=out.torque_enabled,
            connected=True,
            comm_retries=self._io.retries,
        )

    def _publish_disconnected(self) -> None:
        """Last known positions, nothing else claimed."""
        zeros = (0.0,) * len(self._last_position)
        self._state.send(
            position_rad=self._last_position,
            velocity_rad_s=zeros,
            current_a=zeros,
            torque_nm=zeros,
            hardware_error=self._last_errors,
            torque_enabled=False,
            connected=False,
            comm_retries=self._io.retries,
        )

    def _publish_faults(self, now_ns: int) -> None:
        active: dict[FaultKey, FaultDetail] = {}
        active.update(hardware_faults(self._last_errors, self._io.ids))
        if self._decision is not None:
            active.update(deadline_fault(self._decision, self._gate.deadline_ns))
        if self._link_fault is not None:
            active[self._link_fault[0]] = self._link_fault[1]
        for report in self._faults.update(now_ns, active):
            self._send_fault(report)

    def _send_fault(self, report: FaultReport) -> None:
        log.log(
            logging.WARNING if report.active else logging.INFO,
            "fault %s %s/%s: %s",
            "active" if report.active else "cleared",
            report.component,
            report.code,
            report.message,
        )
        self._fault_pub.send(
            code=report.code,
            severity=report.severity,
            component=report.component,
            message=report.message,
            active=report.active,
        )

    def close(self) -> None:
        """Leave the tendons slack and the torque off, then let the port go."""
        self._io.best_effort_slack(torque_off=True)
        self._io.close()


DEFINITION = ServiceDefinition(
    name=NAME,
    summary="four XM430-W210-T tendon servos in current control: approved torques in, "
    "tendon state out",
    config_type=TendonDriverConfig,
    build=TendonDriverNode,
)
