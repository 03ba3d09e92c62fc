"""The linear driver's pure core: what to ask of the stepper board, what to tell the bus.

No serial port, no bus, no clock. Time comes in as ``now_ns`` (monotonic), board traffic as
decoded protocol messages (:mod:`bris.shared.wire.stepper`), commands as
:class:`~bris.schemas.messages.LinearAxisCommand`. What the board should be told comes out
as protocol request objects; the shell sends them, in order, and hands back each reply
(:meth:`LinearCore.reply`) and every board frame received before it, so the core sees the
board's traffic in the order the board sent it.

The contract of the driver, decided here:

- **Units and frames.** Metres on the bus, micrometres on the wire (``um_from_m``, nearest).
  Positions are in the board's frame: 0 is where the min switch releases after homing.
- **Velocity mode is the control interface** (the MPC and teleop command an insertion
  velocity, m/s; issue 6). An approved VELOCITY command holds for ``command_deadline_s``
  from its receipt; while it is fresh the driver renews the board's velocity lease with
  SET_VELOCITY every loop. No fresh approved command within the deadline → STOP (decelerate
  to rest): the safe state, reported as a ``command_deadline`` fault until the next
  command for that axis. The board's lease (``keepalive_ms``) is the second layer, for a
  host that vanishes. Position moves are for homing and set-ups: they carry their own end
  point and run to it without a deadline.
- **Homing only on an approved HOME command.** Never at start-up and never after a
  reconnect: the FOB may be in the patient, and a rig must not move by itself. HOME
  seeks the min switch (direction −1) and sets the release point to 0. HOME on an axis with
  a latched board fault sends RESET first (the fault cleared HOMED, so homing is the
  recovery anyway); note that RESET clears every axis' latched fault on the board, which
  leaves both un-homed, so neither can move before it is homed again.
- **Soft limits from config, enforced here and on the board.** A position target outside
  ``[min_m, max_m]`` is refused; a velocity is clamped to ``max_speed_m_s`` and held at 0
  when it pushes an axis already at a limit further out (the board also decelerates onto
  the limit itself, as SET_LIMITS programs it with the same numbers). Speeds are further
  capped by the board's hardware caps from HELLO_INFO.
- **E-stop** (:data:`Topics.ESTOP`, subscribed directly): ESTOP to the board at once, every
  axis' command dropped, every motion command refused (STOP stays accepted) until an
  ``EStop(engaged=False)`` whose RESET the board acknowledges. A reset asked for while the
  board is not connected is refused (the latch holds). A board that reports its e-stop
  latched when the driver's is not (another session latched it) latches the driver too.
- **Link loss.** Every axis' command is dropped; after a reconnect the session halts every
  axis (STOP all) and reprograms it, and only approved commands received after that move
  anything. Commands received while the board is not connected are refused.
- **Faults** are conditions (:class:`FaultCondition`), published as ``Fault`` with
  ``active=True`` when one appears or changes and ``active=False`` when it clears
  (:func:`diff_faults`). Link-level ones have component ``linear-driver``; an axis'
  ``linear-driver/<axis>``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum

from pydantic import BaseModel, ConfigDict, Field, model_validator

from bris.schemas.messages import (
    ET_AXIS_MAX_M,
    FOB_AXIS_MAX_M,
    AxisId,
    AxisMode,
    AxisState,
    LinearAxisCommand,
    Severity,
    Verdict,
)
from bris.shared.safety import CommandDeadline, EStopLatch
from bris.shared.wire import stepper as p

#: Board axis index → the axis on the bus (protocol § 1: 0 = FOB insertion, 1 = ET advance).
AXES: tuple[AxisId, ...] = (AxisId.FOB_INSERTION, AxisId.ET_ADVANCE)
COMPONENT = "linear-driver"
#: HOME seeks the min switch and calls its release point 0 (protocol § 11).
HOME_DIRECTION = -1
HOME_POSITION_UM = 0
_I32_MAX = 0x7FFF_FFFF
_U32_MOD = 1 << 32
_SWITCHES = p.AxisFlag.MIN_SWITCH | p.AxisFlag.MAX_SWITCH
_AT_LIMIT = p.AxisFlag.AT_SOFT_LIMIT | _SWITCHES


class FaultCode(StrEnum):
    """``Fault.code`` values the driver publishes."""

    PORT_LOST = "port_lost"  # the serial port failed or cannot be opened
    BOARD_UNRESPONSIVE = "board_unresponsive"  # no reply after the retries, or no stream
    PROTOCOL_MISMATCH = "protocol_mismatch"  # the board speaks another protocol version
    BOARD_MISMATCH = "board_mismatch"  # axes, travel or a set-up request do not fit
    BOARD_RESTARTED = "board_restarted"  # its uptime went back: the session is void
    ESTOP_LATCHED = "estop_latched"
    LINE_ERRORS = "line_errors"  # CRC errors or dropped frames, either direction
    AXIS_FAULT = "axis_fault"  # the board latched a fault (stall, driver, homing failed)
    LIMIT_SWITCH = "limit_switch"  # a hard limit switch is active outside homing
    COMMAND_DEADLINE = "command_deadline"  # a velocity command went stale: axis stopped
    COMMAND_REFUSED = "command_refused"  # the last command for the axis was refused


class AxisSettings(BaseModel):
    """One axis' own limits (the driver trusts nobody): metres, in the board's frame."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    min_m: float = Field(default=0.0, ge=0.0, description="soft limit, board frame")
    max_m: float = Field(gt=0.0, description="soft limit, board frame")
    max_speed_m_s: float = Field(default=0.02, gt=0.0, le=1.0, description="velocity cap")
    accel_m_s2: float = Field(default=0.1, gt=0.0, le=10.0)
    homing_speed_m_s: float = Field(default=0.005, gt=0.0, le=p.m_from_um(p.HOMING_SPEED_MAX_UM_S))

    @model_validator(mode="after")
    def _ordered(self) -> AxisSettings:
        if not self.min_m < self.max_m:
            raise ValueError("min_m must lie below max_m")
        if p.um_from_m(self.max_m) > _I32_MAX:
            raise ValueError("max_m does not fit the wire's i32 micrometres")
        return self

    @property
    def min_um(self) -> int:
        return p.um_from_m(self.min_m)

    @property
    def max_um(self) -> int:
        return p.um_from_m(self.max_m)


class FobInsertionSettings(AxisSettings):
    """Axis 0. The default soft limit lies inside the board's 300 mm travel."""

    max_m: float = Field(default=FOB_AXIS_MAX_M, gt=0.0, description="soft limit, board frame")


class EtAdvanceSettings(AxisSettings):
    """Axis 1. The default soft limit lies inside the board's 320 mm travel."""

    max_m: float = Field(default=ET_AXIS_MAX_M, gt=0.0, description="soft limit, board frame")


#: The rig's defaults (every field has one, so a config may override any single field).
DEFAULT_AXES: dict[AxisId, AxisSettings] = {
    AxisId.FOB_INSERTION: FobInsertionSettings(),
    AxisId.ET_ADVANCE: EtAdvanceSettings(),
}


@dataclass(frozen=True)
class CoreSettings:
    command_deadline_s: float = 0.1
    #: the board's velocity lease, SET_KEEPALIVE.
    keepalive_ms: int = p.KEEPALIVE_DEFAULT_MS
    stream_rate_hz: int = 100
    #: a line-error warning stays active this long after the last error.
    line_error_hold_s: float = 1.0
    #: an ESTOP the board has lost is sent again at most this often.
    estop_resend_s: float = 0.1


class Activity(StrEnum):
    """What the driver has asked of an axis (not what the board reports)."""

    IDLE = "idle"
    HOMING = "homing"
    POSITION = "position"
    VELOCITY = "velocity"


@dataclass(frozen=True)
class FaultCondition:
    component: str
    code: FaultCode
    severity: Severity
    message: str

    @property
    def key(self) -> tuple[str, str]:
        return (self.component, self.code.value)


FaultKey = tuple[str, str]


@dataclass(frozen=True)
class FaultChange:
    condition: FaultCondition
    active: bool


def diff_faults(
    before: Mapping[FaultKey, FaultCondition], after: Mapping[FaultKey, FaultCondition]
) -> list[FaultChange]:
    """What to publish: conditions new or changed (active) and conditions gone (cleared)."""
    changes = [
        FaultChange(after[key], True) for key in sorted(after) if before.get(key) != after[key]
    ]
    changes += [FaultChange(before[key], False) for key in sorted(before) if key not in after]
    return changes


@dataclass(frozen=True)
class Decision:
    """What the driver did with one approved command, and what to send for it."""

    verdict: Verdict
    reason: str
    requests: tuple[p.Request, ...] = ()


class BoardMismatchError(ValueError):
    """The board does not fit this driver's configuration: no motion until it does."""


def axis_state(status: p.AxisStatus | None) -> AxisState:
    """One axis of ``LinearAxesState`` from the board's STATUS (zeros before the first)."""
    if status is None:
        return AxisState(
            position_m=0.0, velocity_m_s=0.0, homed=False, moving=False, at_limit=False
        )
    return AxisState(
        position_m=p.m_from_um(status.position_um),
        velocity_m_s=p.m_from_um(status.velocity_um_s),
        homed=bool(status.flags & p.AxisFlag.HOMED),
        moving=bool(status.flags & p.AxisFlag.MOVING),
        at_limit=bool(status.flags & _AT_LIMIT),
        fault=None if status.fault is p.Fault.NONE else status.fault.name.lower(),
    )


@dataclass
class _Axis:
    index: int
    name: AxisId
    settings: AxisSettings
    speed_cap_um_s: int
    accel_um_s2: int
    homing_um_s: int
    #: the velocity command's freshness: held only while ``activity`` is VELOCITY.
    command: CommandDeadline
    activity: Activity = Activity.IDLE
    #: the velocity in force (clamped to the cap), renewed while fresh.
    velocity_um_s: int = 0
    status: p.AxisStatus | None = None
    refused: str | None = None

    @property
    def component(self) -> str:
        return f"{COMPONENT}/{self.name.value}"

    def drop_command(self) -> None:
        self.activity = Activity.IDLE
        self.velocity_um_s = 0
        self.command.cancel()


@dataclass
class _Counters:
    """Line-error counters, as last seen (None: no baseline yet this session)."""

    board: tuple[int, int] | None = None
    host: int | None = None
    last_error_ns: int | None = None
    last_uptime_ms: int | None = None


def _speed_um(settings_m_s: float) -> int:
    return max(1, p.um_from_m(settings_m_s))


@dataclass
class LinearCore:
    """The driver's state machine over both axes. See the module docstring."""

    axes_settings: Mapping[AxisId, AxisSettings] = field(default_factory=lambda: DEFAULT_AXES)
    settings: CoreSettings = field(default_factory=CoreSettings)

    def __post_init__(self) -> None:
        missing = set(AXES) - set(self.axes_settings)
        if missing:
            raise ValueError(f"no settings for {sorted(missing)}")
        self._axes = [self._make_axis(i, name, None) for i, name in enumerate(AXES)]
        self.connected = False
        #: A repeated engage names its own reason in the fault (as the arm driver's does).
        self.latch = EStopLatch(restate_reason=True)
        self._estop_confirmed = False
        self._estop_resend = False
        self._reset_pending = False
        self._last_estop_ns: int | None = None
        self.link_fault: FaultCondition | None = None
        self.board_flags = p.BoardFlag(0)
        self._counters = _Counters()

    def _make_axis(self, index: int, name: AxisId, info: p.AxisInfo | None) -> _Axis:
        s = self.axes_settings[name]
        speed = _speed_um(s.max_speed_m_s)
        accel = _speed_um(s.accel_m_s2)
        homing = _speed_um(s.homing_speed_m_s)
        if info is not None:
            speed = min(speed, info.max_speed_um_s)
            accel = min(accel, info.max_accel_um_s2)
            homing = min(homing, info.max_speed_um_s)
        deadline = CommandDeadline(round(self.settings.command_deadline_s * 1e9))
        return _Axis(index, name, s, speed, accel, homing, deadline)

    # ------------------------------------------------------------------ views

    @property
    def estop_latched(self) -> bool:
        return self.latch.latched

    @property
    def estop_reason(self) -> str:
        return self.latch.reason

    def axis(self, name: AxisId) -> _Axis:
        return self._axes[AXES.index(name)]

    def activity(self, name: AxisId) -> Activity:
        return self.axis(name).activity

    def axis_states(self) -> dict[AxisId, AxisState]:
        return {a.name: axis_state(a.status) for a in self._axes}

    def faults(self, now_ns: int) -> dict[FaultKey, FaultCondition]:
        """Every condition active now."""
        found: list[FaultCondition] = []
        if self.link_fault is not None:
            found.append(self.link_fault)
        if self.estop_latched:
            found.append(
                FaultCondition(
                    COMPONENT,
                    FaultCode.ESTOP_LATCHED,
                    Severity.WARNING,
                    f"e-stop latched ({self.estop_reason}): motion refused until a reset",
                )
            )
        last_error = self._counters.last_error_ns
        hold_ns = round(self.settings.line_error_hold_s * 1e9)
        if last_error is not None and now_ns - last_error < hold_ns:
            found.append(
                FaultCondition(
                    COMPONENT,
                    FaultCode.LINE_ERRORS,
                    Severity.WARNING,
                    "CRC errors or dropped frames on the serial line",
                )
            )
        for a in self._axes:
            found += self._axis_faults(a)
        return {c.key: c for c in found}

    @staticmethod
    def _axis_faults(a: _Axis) -> list[FaultCondition]:
        out = []
        s = a.status
        if s is not None and s.fault is not p.Fault.NONE:
            out.append(
                FaultCondition(
                    a.component,
                    FaultCode.AXIS_FAULT,
                    Severity.ERROR,
                    f"{a.name.value}: board fault {s.fault.name}; the axis stopped and lost "
                    "homing (HOME to recover)",
                )
            )
        if (
            s is not None
            and s.flags & _SWITCHES
            and s.flags & p.AxisFlag.HOMED
            and not s.flags & p.AxisFlag.HOMING
        ):
            which = "min" if s.flags & p.AxisFlag.MIN_SWITCH else "max"
            out.append(
                FaultCondition(
                    a.component,
                    FaultCode.LIMIT_SWITCH,
                    Severity.WARNING,
                    f"{a.name.value}: {which} limit switch active outside homing",
                )
            )
        if a.command.lapsed:
            message = (
                f"{a.name.value}: no approved velocity command for "
                f"{a.command.deadline_ns / 1e6:.0f} ms: stopped"
            )
            out.append(
                FaultCondition(a.component, FaultCode.COMMAND_DEADLINE, Severity.WARNING, message)
            )
        if a.refused is not None:
            out.append(
                FaultCondition(a.component, FaultCode.COMMAND_REFUSED, Severity.WARNING, a.refused)
            )
        return out

    # ------------------------------------------------------------------ session

    def check_board(self, info: p.HelloInfo) -> list[str]:
        """What about this board does not fit the configuration (empty: it fits)."""
        if len(info.axes) < len(AXES):
            return [f"the board has {len(info.axes)} axes; the driver needs {len(AXES)}"]
        problems = []
        for index, name in enumerate(AXES):
            s, board = self.axes_settings[name], info.axes[index]
            if s.max_um > board.travel_um:
                problems.append(
                    f"{name.value}: soft limit max_m={s.max_m} beyond the board's travel "
                    f"{p.m_from_um(board.travel_um)} m"
                )
        return problems

    def begin_session(self, info: p.HelloInfo) -> tuple[list[p.Request], list[p.Request]]:
        """After a good HELLO: (halt, configure) requests, in order.

        ``halt`` stops every axis (nothing resumes by itself) and re-latches the e-stop if
        the driver holds it; ``configure`` (only at rest: wait for it between the two)
        programs the lease, speed caps, soft limits and the stream.
        """
        problems = self.check_board(info)
        if problems:
            raise BoardMismatchError("; ".join(problems))
        self._axes = [self._make_axis(i, name, info.axes[i]) for i, name in enumerate(AXES)]
        self._counters = _Counters()
        self._estop_confirmed = self._estop_resend = self._reset_pending = False
        halt: list[p.Request] = [p.Stop(p.ALL_AXES)]
        if self.estop_latched:
            halt.append(p.Estop())
        configure: list[p.Request] = [p.SetKeepalive(self.settings.keepalive_ms)]
        configure += [p.SetMotion(a.index, a.speed_cap_um_s, a.accel_um_s2) for a in self._axes]
        configure += [
            p.SetLimits(a.index, a.settings.min_um, a.settings.max_um) for a in self._axes
        ]
        configure.append(p.SetStream(self.settings.stream_rate_hz))
        return halt, configure

    def session_ready(self) -> None:
        """The board is configured: commands are accepted from now on."""
        self.connected = True
        self.link_fault = None

    def link_down(self, code: FaultCode, message: str) -> None:
        """The session ended (port lost, unresponsive, mismatch): every command dropped."""
        self.connected = False
        self.link_fault = FaultCondition(COMPONENT, code, Severity.ERROR, message)
        for a in self._axes:
            a.drop_command()
        self._estop_confirmed = self._estop_resend = self._reset_pending = False

    # ------------------------------------------------------------------ inputs

    def estop(self, engaged: bool, reason: str, now_ns: int, operator: str = "") -> list[p.Request]:
        """An ``EStop`` from the bus: latch (ESTOP now) or ask for a reset (RESET).

        Unlike the tendon and arm drivers, a reset takes effect only once the board has
        acknowledged its RESET (:meth:`reply`): the board holds an e-stop latch of its own,
        and the driver's must not read released while the board's is not.
        """
        if engaged:
            self.latch.engage(reason or "e-stop", operator)
            self._reset_pending = False
            for a in self._axes:
                a.drop_command()
            if not self.connected:
                return []
            self._last_estop_ns = now_ns
            return [p.Estop()]
        if not self.latch.latched or not self.connected:
            return []  # nothing to reset, or the board cannot confirm it: the latch holds
        self._reset_pending = True
        return [p.Reset()]

    def command(self, command: LinearAxisCommand, now_ns: int) -> Decision:
        """An approved command: checked against this driver's own limits and state."""
        a = self.axis(command.axis)
        decision = self._decide(a, command, now_ns)
        if decision.verdict is Verdict.REFUSED:
            a.refused = f"{command.mode.value} refused: {decision.reason}"
        else:
            a.refused = None
            a.command.clear_lapse()
        return decision

    def _decide(self, a: _Axis, command: LinearAxisCommand, now_ns: int) -> Decision:
        def refuse(reason: str) -> Decision:
            return Decision(Verdict.REFUSED, reason)

        if not self.connected or a.status is None:
            return refuse("the board is not connected")
        if command.mode is AxisMode.STOP:
            a.drop_command()
            return Decision(Verdict.APPROVED, "stop", (p.Stop(a.index),))
        if self.latch.latched:
            return refuse("the e-stop is latched")
        status = a.status
        faulted = status.fault is not p.Fault.NONE
        if command.mode is AxisMode.HOME:
            return self._home(a, command, faulted)
        if faulted:
            return refuse(f"board fault {status.fault.name}: HOME to recover")
        if not status.flags & p.AxisFlag.HOMED:
            return refuse("the axis is not homed: HOME first")
        if a.activity is Activity.HOMING or status.flags & p.AxisFlag.HOMING:
            return refuse("homing in progress")
        if command.mode is AxisMode.POSITION:
            return self._position(a, command)
        return self._velocity(a, command, now_ns)

    def _home(self, a: _Axis, command: LinearAxisCommand, faulted: bool) -> Decision:
        assert a.status is not None
        if a.status.flags & p.AxisFlag.MOVING and not faulted:
            return Decision(Verdict.REFUSED, "the axis is moving: STOP it first")
        speed, verdict, reason = a.homing_um_s, Verdict.APPROVED, "homing"
        if command.velocity_m_s is not None:
            asked = _finite_um(abs(command.velocity_m_s))
            if asked is None or asked < 1:
                return Decision(Verdict.REFUSED, "a homing speed must be positive")
            if asked > speed:
                verdict, reason = Verdict.CLAMPED, f"homing speed clamped to {speed} µm/s"
            else:
                speed = asked
        home = p.Home(a.index, HOME_DIRECTION, speed, HOME_POSITION_UM)
        a.drop_command()  # HOMING from the board's ACK on (reply())
        return Decision(verdict, reason, ((p.Reset(), home) if faulted else (home,)))

    def _position(self, a: _Axis, command: LinearAxisCommand) -> Decision:
        assert command.position_m is not None
        s = a.settings
        target = _finite_um(command.position_m)
        if target is None or not s.min_um <= target <= s.max_um:
            return Decision(
                Verdict.REFUSED,
                f"target {command.position_m} m outside the soft limits [{s.min_m}, {s.max_m}] m",
            )
        speed, verdict, reason = a.speed_cap_um_s, Verdict.APPROVED, "move"
        if command.velocity_m_s is not None:
            asked = _finite_um(abs(command.velocity_m_s))
            if asked is None or asked < 1:
                return Decision(Verdict.REFUSED, "a speed limit must be positive")
            if asked > speed:
                verdict, reason = Verdict.CLAMPED, f"speed clamped to {speed} µm/s"
            else:
                speed = asked
        a.drop_command()  # POSITION from the board's ACK on (reply())
        return Decision(verdict, reason, (p.MoveAbs(a.index, target, speed),))

    def _velocity(self, a: _Axis, command: LinearAxisCommand, now_ns: int) -> Decision:
        assert command.velocity_m_s is not None
        asked = _finite_um(command.velocity_m_s)
        if asked is None:
            return Decision(Verdict.REFUSED, "velocity is not finite")
        cap = a.speed_cap_um_s
        velocity = max(-cap, min(cap, asked))
        verdict, reason = Verdict.APPROVED, "velocity"
        if velocity != asked:
            verdict, reason = Verdict.CLAMPED, f"velocity clamped to ±{cap} µm/s"
        if self._limited(a, velocity) != velocity:
            verdict, reason = Verdict.CLAMPED, "at the soft limit: held at 0"
        a.activity = Activity.VELOCITY
        a.velocity_um_s = velocity
        a.command.start(now_ns)
        return Decision(verdict, reason)  # SET_VELOCITY goes out from tick(), every loop

    @staticmethod
    def _limited(a: _Axis, velocity_um_s: int) -> int:
        """0 where the velocity pushes an axis already at a soft limit further out."""
        if a.status is None:
            return 0
        position = a.status.position_um
        if (velocity_um_s > 0 and position >= a.settings.max_um) or (
            velocity_um_s < 0 and position <= a.settings.min_um
        ):
            return 0
        return velocity_um_s

    def reply(self, request: p.Request, reply: p.BoardMessage) -> None:
        """The board's answer to a request the shell sent (after every frame before it)."""
        nack = reply if isinstance(reply, p.Nack) else None
        match request:
            case p.Estop():
                self._estop_confirmed = nack is None
            case p.Reset():
                if nack is None and self._reset_pending:
                    self.latch.reset("board")  # confirmed: the board's latch is released
                    self._estop_confirmed = False
                self._reset_pending = False
            case p.Home() | p.MoveAbs() | p.MoveRel() | p.SetVelocity():
                if request.axis >= len(self._axes):
                    return
                a = self._axes[request.axis]
                if nack is None:
                    # Followed from the ACK on: every frame before it predates the motion.
                    if isinstance(request, p.Home):
                        a.activity = Activity.HOMING
                    elif isinstance(request, p.MoveAbs | p.MoveRel):
                        a.activity = Activity.POSITION
                    return
                if isinstance(request, p.SetVelocity) and nack.error in (
                    p.ErrorCode.SOFT_LIMIT,
                    p.ErrorCode.LIMIT_HIT,
                ):
                    a.velocity_um_s = 0  # at the limit: hold until a new command
                    return
                a.drop_command()
                a.refused = f"the board refused {request.TYPE.name}: {nack.error.name}"
            case _:
                pass

    def status(self, status: p.Status, now_ns: int) -> str | None:
        """A STATUS or STATUS_STREAM; returns why the session is void (the board restarted)."""
        counters = self._counters
        if counters.last_uptime_ms is not None:
            delta = (status.uptime_ms - counters.last_uptime_ms) % _U32_MOD
            if delta > _U32_MOD // 2:
                return "the board restarted (its uptime went back)"
        counters.last_uptime_ms = status.uptime_ms
        board_errors = (status.rx_crc_errors, status.rx_dropped)
        if counters.board is not None and board_errors != counters.board:
            counters.last_error_ns = now_ns
        counters.board = board_errors
        self.board_flags = status.board_flags
        latched = bool(status.board_flags & p.BoardFlag.ESTOP_LATCHED)
        if latched and not self.latch.latched:
            self.latch.engage("the board reports its e-stop latched", "board")
            self._estop_confirmed = True
            for a in self._axes:
                a.drop_command()
        elif not latched and self.latch.latched and self._estop_confirmed:
            self._estop_resend = True  # the board lost the latch (it must have restarted)
        for a, s in zip(self._axes, status.axes, strict=False):
            a.status = s
            self._follow(a, s)
        return None

    @staticmethod
    def _follow(a: _Axis, s: p.AxisStatus) -> None:
        """The driver's idea of the axis follows the board's report."""
        homed = bool(s.flags & p.AxisFlag.HOMED)
        if s.fault is not p.Fault.NONE:
            a.drop_command()  # the board stopped it dead
        elif a.activity is Activity.HOMING:
            if not s.flags & p.AxisFlag.HOMING:
                a.drop_command()  # homed, aborted or failed: the status says which
        elif a.activity in (Activity.POSITION, Activity.VELOCITY) and not homed:
            a.drop_command()  # lost its reference (e-stop while moving)
        elif a.activity is Activity.POSITION and not s.flags & p.AxisFlag.MOVING:
            a.drop_command()  # arrived

    def host_line_errors(self, total: int, now_ns: int) -> None:
        """The host decoder's CRC errors + dropped frames, cumulative this session."""
        counters = self._counters
        if counters.host is not None and total != counters.host:
            counters.last_error_ns = now_ns
        counters.host = total

    def tick(self, now_ns: int) -> list[p.Request]:
        """Once a loop, after the commands: lease renewals, deadline stops, e-stop upkeep."""
        out: list[p.Request] = []
        resend_ns = round(self.settings.estop_resend_s * 1e9)
        if (
            self.connected
            and self.latch.latched
            and self._estop_resend
            and (self._last_estop_ns is None or now_ns - self._last_estop_ns >= resend_ns)
        ):
            self._estop_resend = False
            self._last_estop_ns = now_ns
            out.append(p.Estop())
        for a in self._axes:
            if a.activity is not Activity.VELOCITY:
                continue
            # VELOCITY always holds a command (started and cancelled with the activity).
            if a.command.expire(now_ns):
                a.drop_command()
                if self.connected:
                    out.append(p.Stop(a.index))
            elif self.connected:
                out.append(p.SetVelocity(a.index, self._limited(a, a.velocity_um_s)))
        return out


def _finite_um(metres: float) -> int | None:
    """Metres (or m/s) to whole micrometres within the wire's i32; None when not finite."""
    if not math.isfinite(metres):
        return None
    return max(-_I32_MAX, min(_I32_MAX, p.um_from_m(metres)))
