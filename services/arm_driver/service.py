"""The ``arm-driver`` service: the robot arm on the bus, through one backend interface.

In: approved Cartesian velocities (:data:`Topics.ARM_VELOCITY_APPROVED`, latest-only: a
newer twist supersedes an older one), approved waypoint goals
(:data:`Topics.ARM_WAYPOINT_APPROVED`, a bounded queue) and the e-stop
(:data:`Topics.ESTOP`, subscribed directly). Out: :class:`ArmState` every loop (50 Hz by
default; ``at_waypoint`` names the waypoint the arm is at, see the core) and :class:`Fault`
changes (active ones repeated every ``fault_repeat_s``).

The loop, each step: e-stops first; while disconnected, a connect attempt when its
backoff has passed; a reading; then the commands; then the core's upkeep (deadline,
workspace, arrival); the backend calls; state and faults out. Between steps an e-stop
that arrives wakes the loop and stops the arm at once, not at the next step. A
:class:`BackendError` anywhere ends the connection: the backend is closed,
``fault=disconnected`` is published and the driver reconnects with an exponential backoff.
Nothing moves after a reconnect until a new approved command says so.

``backend = "sim"`` runs :class:`~.sim_backend.KinematicArm` in this process; ``"xarm"``
the UFactory adapter (extra ``arm``) at ``xarm_host``.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import threading
from collections.abc import Sequence
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from bris.schemas.messages import ArmVelocityCommand, ArmWaypointGoal, EStop, Severity
from bris.schemas.topics import Topics
from bris.services.arm_driver.backend import IDENTITY_XYZW, ArmBackend, BackendError, Pose
from bris.services.arm_driver.core import (
    ARRIVE_TOLERANCE_M,
    DEFAULT_WAYPOINTS,
    Action,
    ArmCore,
    ArmLimits,
    FaultChange,
    FaultCode,
    FaultCondition,
    MoveTo,
    SetVelocity,
    Stop,
    Waypoint,
    diff_faults,
)
from bris.services.arm_driver.sim_backend import KinematicArm, KinematicLimits, SimArmBackend
from bris.services.arm_driver.xarm_backend import XArmBackend
from bris.shared.clock import Clock
from bris.shared.service import ActuatorConfig, Runtime, ServiceDefinition, estop_admitted

log = logging.getLogger("bris.arm_driver")

WAYPOINT_QUEUE = 16
ESTOP_QUEUE = 256


class SimSettings(BaseModel):
    """The kinematic simulator's arm (backend = "sim")."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    start_position_m: tuple[float, float, float] = (0.45, 0.0, 0.40)
    start_orientation_xyzw: tuple[float, float, float, float] = IDENTITY_XYZW
    max_accel_m_s2: float = Field(default=0.5, gt=0.0, le=20.0)
    max_angular_speed_rad_s: float = Field(default=0.5, gt=0.0, le=10.0)


def in_stamp_order(
    goals: Sequence[ArmWaypointGoal], velocity: ArmVelocityCommand | None
) -> list[ArmWaypointGoal | ArmVelocityCommand]:
    """This step's approved commands in the order the supervisor sent them (one clock stamps
    both): a velocity sent before a waypoint goal must not pre-empt the move it started
    (teleop's last zero twist before the press can still be waiting), one sent after does
    (the operator's take-over)."""
    pending: list[ArmWaypointGoal | ArmVelocityCommand] = [*goals]
    if velocity is not None:
        pending.append(velocity)
    return sorted(pending, key=lambda message: message.header.stamp_ns)


class ArmDriverConfig(ActuatorConfig):
    loop_hz: float = Field(default=50.0, gt=0.0, le=500.0, description="ArmState rate")
    backend: Literal["sim", "xarm"] = "sim"
    xarm_host: str = Field(default="192.168.1.200", min_length=1)
    xarm_velocity_duration_s: float = Field(
        default=0.2, gt=0.0, le=2.0, description="the controller zeroes a velocity this late"
    )
    command_deadline_s: float = Field(default=0.1, gt=0.0, le=2.0)
    arrive_tolerance_m: float = Field(
        default=ARRIVE_TOLERANCE_M,
        gt=0.0,
        le=0.05,
        description="at a waypoint: this close to it, stopped (arrival; ArmState.at_waypoint)",
    )
    limits: ArmLimits = ArmLimits()
    waypoints: dict[str, Waypoint] = Field(default_factory=lambda: dict(DEFAULT_WAYPOINTS))
    sim: SimSettings = SimSettings()
    reconnect_initial_s: float = Field(default=0.1, gt=0.0, le=10.0)
    reconnect_max_s: float = Field(default=2.0, gt=0.0, le=60.0)
    fault_repeat_s: float = Field(default=1.0, gt=0.0, le=60.0)

    @model_validator(mode="after")
    def _consistent(self) -> ArmDriverConfig:
        if self.command_deadline_s < 2.0 / self.loop_hz:
            raise ValueError("command_deadline_s must cover at least 2 loop periods")
        if self.reconnect_initial_s > self.reconnect_max_s:
            raise ValueError("reconnect_initial_s exceeds reconnect_max_s")
        for name, waypoint in self.waypoints.items():
            if not self.limits.inside(np.array(waypoint.position_m)):
                raise ValueError(f"waypoint {name!r} lies outside limits' workspace box")
        return self


def make_backend(config: ArmDriverConfig, clock: Clock) -> ArmBackend:
    if config.backend == "xarm":
        return XArmBackend(
            config.xarm_host,
            clock.monotonic_ns,
            velocity_duration_s=config.xarm_velocity_duration_s,
        )
    sim = config.sim
    model = KinematicArm(
        Pose.of(sim.start_position_m, sim.start_orientation_xyzw),
        KinematicLimits(
            max_accel_m_s2=sim.max_accel_m_s2,
            max_angular_speed_rad_s=sim.max_angular_speed_rad_s,
        ),
    )
    return SimArmBackend(model, clock.monotonic_ns)


class ArmDriverNode:
    def __init__(
        self, config: ArmDriverConfig, runtime: Runtime, backend: ArmBackend | None = None
    ) -> None:
        self._config = config
        self._clock = runtime.clock
        self._backend = backend or make_backend(config, runtime.clock)
        self._core = ArmCore(
            config.limits,
            config.waypoints,
            command_deadline_s=config.command_deadline_s,
            arrive_tolerance_m=config.arrive_tolerance_m,
        )
        bus = runtime.bus
        self._state = bus.publisher(Topics.ARM_STATE)
        self._faults = bus.publisher(Topics.FAULT)
        self._velocity = bus.latest(Topics.ARM_VELOCITY_APPROVED)
        self._waypoints = bus.queue(Topics.ARM_WAYPOINT_APPROVED, maxlen=WAYPOINT_QUEUE)
        self._estops: collections.deque[EStop] = collections.deque(maxlen=ESTOP_QUEUE)
        self._estop_arrived = threading.Event()
        bus.subscribe(Topics.ESTOP, self._on_estop)
        self._period_ns = round(1e9 / config.loop_hz)
        now = self._clock.monotonic_ns()
        self._next_connect_ns = now
        self._backoff_s = config.reconnect_initial_s
        self._published: dict[FaultCode, FaultCondition] = {}
        self._next_repeat_ns = now

    @property
    def core(self) -> ArmCore:
        return self._core

    def step(self, now_mono_ns: int) -> None:
        now = now_mono_ns
        core = self._core
        try:
            self._handle_estops()
            if not core.connected:
                if now < self._next_connect_ns:
                    self._discard_commands()
                    self._publish(now)
                    return
                self._connect(now)
            actions: list[Action] = core.tick(self._backend.read_state(), now)
            self._apply(actions)
            for message in in_stamp_order(self._waypoints.drain(), self._velocity.take()):
                if isinstance(message, ArmWaypointGoal):
                    decision = core.waypoint(message)
                    if not decision.accepted:
                        log.info("waypoint %s refused: %s", message.waypoint, decision.reason)
                else:
                    decision = core.velocity(message, now)
                    if not decision.accepted:
                        log.debug("velocity refused: %s", decision.reason)
                self._apply(decision.actions)
        except BackendError as exc:
            self._lost(exc, now)
        self._publish(now)
        self._serve_estops(now + self._period_ns - self._period_ns // 10)

    def _on_estop(self, message: EStop) -> None:
        """The bus's thread: hand over and wake the loop."""
        if not estop_admitted(message, self._config.estop_reset_sources):
            return
        self._estops.append(message)
        self._estop_arrived.set()

    def _serve_estops(self, until_ns: int) -> None:
        """Until shortly before the next step, an arriving e-stop is applied at once (the
        e-stop budget is shorter than a loop period). A manual clock does not wait."""
        while self._clock.wait_event(self._estop_arrived, until_ns):
            now = self._clock.monotonic_ns()
            try:
                self._handle_estops()
            except BackendError as exc:
                self._lost(exc, now)
            self._publish(now)

    def _discard_commands(self) -> None:
        """While disconnected nothing is queued for later: a stale command never replays."""
        self._velocity.take()
        for goal in self._waypoints.drain():
            self._core.waypoint(goal)  # refused: not connected

    def _handle_estops(self) -> None:
        self._estop_arrived.clear()
        while self._estops:
            message = self._estops.popleft()
            reason = f"{message.reason} (by {message.operator})"
            if message.engaged:
                log.warning("e-stop engaged: %s", reason)
            else:
                log.info("e-stop reset: %s", reason)
            self._apply(self._core.estop(message.engaged, reason))

    def _apply(self, actions: list[Action] | tuple[Action, ...]) -> None:
        for action in actions:
            if isinstance(action, SetVelocity):
                self._backend.set_cartesian_velocity(action.v_m_s, action.w_rad_s)
            elif isinstance(action, MoveTo):
                self._backend.move_to_pose(action.pose, action.max_speed_m_s)
            elif isinstance(action, Stop):
                self._backend.stop()

    def _connect(self, now: int) -> None:
        log.info("connecting to the arm (%s backend)", self._config.backend)
        self._backend.connect()
        self._backend.stop()  # whatever it was doing before, it starts at rest
        self._core.link_up()
        self._backoff_s = self._config.reconnect_initial_s
        log.info("arm connected")

    def _lost(self, exc: BackendError, now: int) -> None:
        was = self._core.connected
        with contextlib.suppress(BackendError):
            self._backend.close()
        self._core.link_down()
        self._next_connect_ns = now + round(self._backoff_s * 1e9)
        log.log(
            logging.WARNING if was else logging.DEBUG,
            "arm link: %s (next try in %.2f s)",
            exc,
            self._backoff_s,
        )
        self._backoff_s = min(2.0 * self._backoff_s, self._config.reconnect_max_s)

    def _publish(self, now: int) -> None:
        self._state.send(**self._core.state_fields())
        faults = self._core.faults()
        changes = diff_faults(self._published, faults)
        self._published = faults
        if now >= self._next_repeat_ns:
            self._next_repeat_ns = now + round(self._config.fault_repeat_s * 1e9)
            changed = {c.condition.code for c in changes}
            changes += [FaultChange(c, True) for k, c in faults.items() if k not in changed]
        for change in changes:
            c = change.condition
            serious = c.severity in (Severity.ERROR, Severity.CRITICAL)
            log.log(
                logging.WARNING if serious and change.active else logging.DEBUG,
                "fault %s %s: %s",
                "active" if change.active else "cleared",
                c.code.value,
                c.message,
            )
            self._faults.send(
                code=c.code.value,
                severity=c.severity,
                component=c.component,
                message=c.message,
                active=change.active,
            )

    def close(self) -> None:
        try:
            if self._core.connected:
                self._backend.stop()
        except BackendError as exc:
            log.warning("closing: %s", exc)
        finally:
            try:
                self._backend.close()
            except BackendError as exc:
                log.warning("closing: %s", exc)


DEFINITION = ServiceDefinition(
    name="arm-driver",
    summary="the robot arm: Cartesian velocity, named waypoints and state (sim or xArm)",
    config_type=ArmDriverConfig,
    build=ArmDriverNode,
)
