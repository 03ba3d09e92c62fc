"""The emulated stepper board: the BRIS stepper protocol (``docs/stepper-protocol.md``) over
two lead-screw axes, as a pure core.

It is a ``Device`` for the pty shell (:mod:`bris.services.sim.wire.pty_device`):
``feed(data, now_s) -> bytes`` takes what the host sent and the monotonic time and returns
what the board sends back; ``tick(now_s) -> bytes`` returns what the board sends unprompted
(status stream, events). No I/O, no threads, no clock of its own: time is ``now_s``.

The motion model is the firmware's: an acceleration-limited (trapezoidal) profile per axis,
integrated in fixed steps of ``model_dt_s`` up to ``now_s``, so a run is deterministic for a
given sequence of calls. Positions live in a *machine frame* (µm, where the limit switches
are); the board counts in its own frame, offset by whatever homing established (before
homing the board reads 0 wherever the carriage is at power-on).

Hooks for the physics simulator: :meth:`StepperBoard.command` gives each axis' mode, profile
velocity and target; :meth:`StepperBoard.set_measured_position` sets where the carriage
really is (machine frame), and the board carries on from there.

Fault injection for tests: :meth:`~StepperBoard.inject_stall` (the next motion of an axis
stalls), :meth:`~StepperBoard.inject_fault` (a driver fault now), :meth:`~StepperBoard.set_hung`
(the board stops answering), :meth:`~StepperBoard.inject_garbage` (bytes on the line),
:meth:`~StepperBoard.corrupt_next` (the next frames go out with a bad CRC). Use the latter
rather than the pty shell's ``corrupt_next_reply``, which flips the last byte sent: in this
protocol that is the frame's closing delimiter, so it loses the frame instead of breaking its
CRC.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from enum import Enum
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, model_validator

from bris.shared.wire import stepper as p

#: An arriving profile lands on its target (and stops) once its speed is within this many
#: ``accel * dt``: the last step of the deceleration ramp (the ramp ends at most one ``dv``
#: above zero; the margin covers a measured position set from outside). Faster than that it
#: overshoots and comes back, as an acceleration-limited axis does.
SNAP_ACCEL_STEPS = 1.5
#: Homing backs off the switch at the homing speed divided by this.
HOMING_BACKOFF_DIVISOR = 4
#: Without a switch within this multiple of the travel, homing fails.
HOMING_TRAVEL_FACTOR = 1.25
_U16_MOD = 1 << 16
_U32_MOD = 1 << 32


class AxisConfig(BaseModel):
    """One lead-screw axis: mechanics, hardware caps, power-on motion settings, emulation."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str
    steps_per_rev: int = Field(default=200, ge=1, le=0xFFFF)
    microsteps: int = Field(default=16, ge=1, le=256)
    lead_um: int = Field(default=8000, ge=1, description="travel per screw revolution")
    travel_um: int = Field(ge=1, description="nominal travel between the switches")
    max_speed_um_s: int = Field(default=50_000, ge=1, description="hardware cap")
    max_accel_um_s2: int = Field(default=500_000, ge=1, description="hardware cap")
    speed_um_s: int = Field(default=20_000, ge=1, description="power-on max speed")
    accel_um_s2: int = Field(default=100_000, ge=1, description="power-on acceleration")
    # emulation only: the machine frame (µm)
    min_switch_um: float = Field(default=0.0, description="min limit switch trips at or below")
    max_switch_um: float | None = Field(
        default=None, description="max limit switch trips at or above; None: min + travel"
    )
    start_um: float = Field(default=5_000.0, description="carriage position at power-on")

    @model_validator(mode="after")
    def _consistent(self) -> AxisConfig:
        if self.speed_um_s > self.max_speed_um_s:
            raise ValueError("speed_um_s exceeds max_speed_um_s")
        if self.accel_um_s2 > self.max_accel_um_s2:
            raise ValueError("accel_um_s2 exceeds max_accel_um_s2")
        if not self.min_switch_um < self.max_switch < math.inf:
            raise ValueError("max_switch_um must lie above min_switch_um")
        if not self.min_switch_um <= self.start_um <= self.max_switch:
            raise ValueError("start_um must lie between the switches")
        return self

    @property
    def max_switch(self) -> float:
        if self.max_switch_um is None:
            return self.min_switch_um + self.travel_um
        return self.max_switch_um

    def info(self) -> p.AxisInfo:
        return p.AxisInfo(
            steps_per_rev=self.steps_per_rev,
            microsteps=self.microsteps,
            lead_um=self.lead_um,
            travel_um=self.travel_um,
            max_speed_um_s=self.max_speed_um_s,
            max_accel_um_s2=self.max_accel_um_s2,
        )


#: The rig's axes: FOB insertion (axis 0) and ET-tube advancement (axis 1), NEMA 17 on a
#: T8 screw with an 8 mm lead, 16 microsteps (2.5 µm a microstep).
FOB_INSERTION = AxisConfig(name="fob_insertion", travel_um=300_000)
ET_ADVANCE = AxisConfig(name="et_advance", travel_um=320_000)


_U8 = Annotated[int, Field(ge=0, le=0xFF)]


class BoardConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    firmware_id: str = Field(default="BRIS-SIM", pattern=r"^[\x20-\x7e]{1,8}$")
    firmware_version: tuple[_U8, _U8, _U8] = (1, 0, 0)
    axes: tuple[AxisConfig, ...] = Field(
        default=(FOB_INSERTION, ET_ADVANCE), min_length=1, max_length=p.MAX_AXES
    )
    keepalive_ms: int = Field(
        default=p.KEEPALIVE_DEFAULT_MS, ge=p.KEEPALIVE_MIN_MS, le=p.KEEPALIVE_MAX_MS
    )
    model_dt_s: float = Field(default=0.001, gt=0.0, le=0.01)


class AxisMode(Enum):
    IDLE = "idle"
    POSITION = "position"
    VELOCITY = "velocity"
    STOPPING = "stopping"
    HOMING_APPROACH = "homing_approach"
    HOMING_BACKOFF = "homing_backoff"


_HOMING = (AxisMode.HOMING_APPROACH, AxisMode.HOMING_BACKOFF)


@dataclass(frozen=True)
class AxisCommand:
    """What the board is asking of an axis now (machine frame, for the physics simulator)."""

    mode: AxisMode
    velocity_um_s: float
    target_um: float | None


@dataclass
class BoardStats:
    frames_in: int = 0
    duplicates: int = 0
    nacks: Counter[p.ErrorCode] = field(default_factory=Counter)
    frames_out: int = 0
    #: frames ignored while hung.
    ignored: int = 0


@dataclass
class _Axis:
    index: int
    config: AxisConfig
    position: float  # machine frame, µm
    zero: float  # machine position of board position 0
    soft_min: int
    soft_max: int
    max_speed: int
    accel: int
    velocity: float = 0.0
    mode: AxisMode = AxisMode.IDLE
    target: float = 0.0  # machine frame
    cruise: float = 0.0
    homed: bool = False
    fault: p.Fault = p.Fault.NONE
    stall_armed: bool = False
    lease_until_s: float = 0.0
    keepalive_expired: bool = False
    homing_direction: int = 0
    homing_speed: float = 0.0
    homing_position: int = 0
    homing_start: float = 0.0

    @property
    def board_position(self) -> float:
        return self.position - self.zero

    @property
    def reported_position(self) -> int:
        return _clamp_i32(math.floor(self.board_position + 0.5))

    @property
    def min_switch(self) -> bool:
        return self.position <= self.config.min_switch_um

    @property
    def max_switch(self) -> bool:
        return self.position >= self.config.max_switch

    @property
    def idle(self) -> bool:
        return self.mode is AxisMode.IDLE

    def flags(self) -> p.AxisFlag:
        flags = p.AxisFlag(0)
        position = self.reported_position
        for on, bit in (
            (self.homed, p.AxisFlag.HOMED),
            (not self.idle or self.velocity != 0.0, p.AxisFlag.MOVING),
            (self.mode in _HOMING, p.AxisFlag.HOMING),
            (self.mode is AxisMode.VELOCITY, p.AxisFlag.VELOCITY_MODE),
            (self.min_switch, p.AxisFlag.MIN_SWITCH),
            (self.max_switch, p.AxisFlag.MAX_SWITCH),
            (self.homed and not self.soft_min < position < self.soft_max, p.AxisFlag.AT_SOFT_LIMIT),
            (self.keepalive_expired, p.AxisFlag.KEEPALIVE_EXPIRED),
        ):
            if on:
                flags |= bit
        return flags

    def status(self) -> p.AxisStatus:
        return p.AxisStatus(
            position_um=self.reported_position,
            velocity_um_s=_clamp_i32(round(self.velocity)),
            flags=self.flags(),
            fault=self.fault,
        )

    def halt(self) -> None:
        """Stop step generation now, no ramp."""
        self.velocity = 0.0
        self.mode = AxisMode.IDLE


def _clamp_i32(value: int) -> int:
    return max(-(1 << 31), min((1 << 31) - 1, value))


class StepperBoard:
    """The emulated board. See the module docstring and ``docs/stepper-protocol.md``."""

    def __init__(self, config: BoardConfig | None = None) -> None:
        self.config = config or BoardConfig()
        self.axes = [
            _Axis(
                index=i,
                config=c,
                position=c.start_um,
                zero=c.start_um,
                soft_min=0,
                soft_max=c.travel_um,
                max_speed=c.speed_um_s,
                accel=c.accel_um_s2,
            )
            for i, c in enumerate(self.config.axes)
        ]
        self.decoder = p.FrameDecoder()
        self.stats = BoardStats()
        self.estop_latched = False
        self.keepalive_ms = self.config.keepalive_ms
        self.stream_rate_hz = 0
        self._stream_start_s = 0.0
        self._stream_frames = 0
        self._unsolicited_seq = 0
        self._boot_s: float | None = None
        self._steps = 0
        self._now_s = 0.0
        self._events: list[p.Event] = []
        self._last_request: bytes | None = None
        self._last_reply: p.Frame | None = None
        self._hung = False
        self._garbage = b""
        self._corrupt = 0

    # ------------------------------------------------------------------ Device protocol

    def feed(self, data: bytes, now_s: float) -> bytes:
        """Bytes from the host at ``now_s``; returns the bytes the board sends back."""
        self._advance(now_s)
        if self._hung:
            self.stats.ignored += len(self.decoder.feed(data))
            self._events.clear()
            return b""
        out: list[bytes] = [self._take_events()]
        for frame in self.decoder.feed(data):
            out.append(self._answer(frame))
            out.append(self._take_events())
        return self._send(b"".join(out))

    def tick(self, now_s: float) -> bytes:
        """Time passes; returns what the board sends unprompted (events, status stream)."""
        self._advance(now_s)
        if self._hung:
            self._events.clear()
            self._stream_schedule(now_s)
            return b""
        out = [self._take_events()]
        if self._stream_schedule(now_s):
            out.append(self._unsolicited(p.StatusStream(*self._status_fields())))
        return self._send(b"".join(out))

    # ------------------------------------------------------------------ physics hooks

    def command(self, axis: int) -> AxisCommand:
        a = self.axes[axis]
        moving_to = a.mode in (AxisMode.POSITION, AxisMode.VELOCITY)
        return AxisCommand(a.mode, a.velocity, a.target if moving_to else None)

    def position_um(self, axis: int) -> float:
        """The carriage's machine-frame position."""
        return self.axes[axis].position

    def set_measured_position(self, axis: int, position_um: float) -> None:
        """Where the carriage really is (machine frame); the model carries on from here."""
        self.axes[axis].position = position_um

    # ------------------------------------------------------------------ fault injection

    def inject_stall(self, axis: int) -> None:
        """The axis stalls the next time it moves (now, if it is moving)."""
        self.axes[axis].stall_armed = True

    def inject_fault(self, axis: int, fault: p.Fault = p.Fault.DRIVER) -> None:
        """The driver reports a fault now: the axis stops without a ramp and loses homing."""
        self._fault(self.axes[axis], fault)

    def set_hung(self, hung: bool) -> None:
        """A hung board reads nothing and sends nothing; its motion and deadlines go on."""
        self._hung = hung

    def inject_garbage(self, data: bytes) -> None:
        """Bytes sent ahead of the board's next output."""
        self._garbage += data

    def corrupt_next(self, frames: int = 1) -> None:
        """The next ``frames`` frames the board sends carry a wrong CRC."""
        self._corrupt += frames

    # ------------------------------------------------------------------ state

    def status(self) -> p.Status:
        return p.Status(*self._status_fields())

    def _status_fields(
        self,
    ) -> tuple[int, p.BoardFlag, int, int, tuple[p.AxisStatus, ...]]:
        uptime = 0 if self._boot_s is None else int((self._now_s - self._boot_s) * 1000)
        flags = p.BoardFlag.ESTOP_LATCHED if self.estop_latched else p.BoardFlag(0)
        return (
            uptime % _U32_MOD,
            flags,
            self.decoder.stats.crc_errors % _U16_MOD,
            self.decoder.stats.dropped % _U16_MOD,
            tuple(a.status() for a in self.axes),
        )

    def hello_info(self) -> p.HelloInfo:
        return p.HelloInfo(
            firmware_id=self.config.firmware_id,
            firmware_version=self.config.firmware_version,
            keepalive_ms=self.keepalive_ms,
            axes=tuple(c.info() for c in self.config.axes),
        )

    # ------------------------------------------------------------------ output

    def _send(self, data: bytes) -> bytes:
        if self._garbage:
            data, self._garbage = self._garbage + data, b""
        return data

    def _frame_bytes(self, frame: p.Frame) -> bytes:
        self.stats.frames_out += 1
        body = frame.body()
        if self._corrupt:
            self._corrupt -= 1
            body = body[:-1] + bytes((body[-1] ^ 0x01,))
        return p.wrap(body)

    def _reply(self, message: p.BoardMessage, seq: int) -> bytes:
        return self._frame_bytes(message.frame(seq))

    def _unsolicited(self, message: p.BoardMessage) -> bytes:
        seq = self._unsolicited_seq
        self._unsolicited_seq = (seq + 1) % 0x100
        return self._frame_bytes(message.frame(seq))

    def _take_events(self) -> bytes:
        events, self._events = self._events, []
        return b"".join(self._unsolicited(e) for e in events)

    def _nack(self, request: int, error: p.ErrorCode, axis: int, seq: int) -> p.Frame:
        self.stats.nacks[error] += 1
        return p.Nack(request, error, axis).frame(seq)

    # ------------------------------------------------------------------ requests

    def _answer(self, frame: p.Frame | p.CorruptFrame) -> bytes:
        if isinstance(frame, p.CorruptFrame):
            return self._frame_bytes(
                self._nack(frame.type, p.ErrorCode.BAD_CRC, p.NO_AXIS, frame.seq)
            )
        self.stats.frames_in += 1
        if frame.version != p.PROTOCOL_VERSION:
            if frame.type == p.MsgType.ESTOP and not frame.payload:
                self._estop()
                return self._reply(p.Ack(p.MsgType.ESTOP), frame.seq)
            return self._frame_bytes(
                self._nack(frame.type, p.ErrorCode.VERSION_MISMATCH, p.NO_AXIS, frame.seq)
            )
        try:
            request = p.decode_request(frame)
        except p.ProtocolError as exc:
            return self._frame_bytes(self._nack(frame.type, exc.code, p.NO_AXIS, frame.seq))
        body = frame.body()
        if (
            frame.type not in p.SIDE_EFFECT_FREE
            and body == self._last_request
            and self._last_reply is not None
        ):
            self.stats.duplicates += 1
            return self._frame_bytes(self._last_reply)
        reply = self._execute(request, frame.seq)
        if frame.type == p.MsgType.HELLO:
            self._last_request = self._last_reply = None
        elif frame.type not in p.SIDE_EFFECT_FREE:
            self._last_request, self._last_reply = body, reply
        return self._frame_bytes(reply)

    def _execute(self, request: p.Request, seq: int) -> p.Frame:
        """Carry out one request; the reply frame (ACK, NACK or data)."""
        match request:
            case p.Hello():
                return self.hello_info().frame(seq)
            case p.GetStatus():
                return self.status().frame(seq)
        axis = getattr(request, "axis", p.NO_AXIS)
        error = self._refusal(request)
        if error is not None:
            return self._nack(request.TYPE, error, axis, seq)
        self._apply(request)
        return p.Ack(request.TYPE).frame(seq)

    def _refusal(self, request: p.Request) -> p.ErrorCode | None:
        """Why the board refuses ``request``, checked in the documented order; None: accept."""
        match request:
            case p.SetStream(rate_hz=rate):
                return None if rate <= p.STREAM_RATE_MAX_HZ else p.ErrorCode.OUT_OF_RANGE
            case p.SetKeepalive(timeout_ms=ms):
                ok = p.KEEPALIVE_MIN_MS <= ms <= p.KEEPALIVE_MAX_MS
                return None if ok else p.ErrorCode.OUT_OF_RANGE
            case p.Estop() | p.Reset():
                return None
            case p.Stop(axis=axis):
                ok = axis == p.ALL_AXES or axis < len(self.axes)
                return None if ok else p.ErrorCode.OUT_OF_RANGE
        axis_index: int = getattr(request, "axis", p.NO_AXIS)
        if axis_index >= len(self.axes):
            return p.ErrorCode.OUT_OF_RANGE
        a = self.axes[axis_index]
        match request:
            case p.SetLimits(min_um=low, max_um=high):
                if low >= high:
                    return p.ErrorCode.OUT_OF_RANGE
                return None if a.idle else p.ErrorCode.BUSY
            case p.SetMotion(max_speed_um_s=speed, accel_um_s2=accel):
                if not (
                    1 <= speed <= a.config.max_speed_um_s and 1 <= accel <= a.config.max_accel_um_s2
                ):
                    return p.ErrorCode.OUT_OF_RANGE
                return None if a.idle else p.ErrorCode.BUSY
            case p.Home(direction=direction, speed_um_s=speed):
                cap = min(p.HOMING_SPEED_MAX_UM_S, a.config.max_speed_um_s)
                if direction not in (-1, 1) or not 1 <= speed <= cap:
                    return p.ErrorCode.OUT_OF_RANGE
                return self._state_refusal(a, need_idle=True, need_homed=False)
            case p.MoveAbs(target_um=target, speed_um_s=speed):
                return self._move_refusal(a, target, speed)
            case p.MoveRel(delta_um=delta, speed_um_s=speed):
                return self._move_refusal(a, self._rel_base(a) + delta, speed)
            case p.SetVelocity(velocity_um_s=velocity):
                if abs(velocity) > a.max_speed:
                    return p.ErrorCode.OUT_OF_RANGE
                state = self._state_refusal(a, need_idle=False, need_homed=True)
                if state is not None or velocity == 0:
                    return state
                position = a.reported_position
                if (velocity > 0 and position >= a.soft_max) or (
                    velocity < 0 and position <= a.soft_min
                ):
                    return p.ErrorCode.SOFT_LIMIT
                if (velocity > 0 and a.max_switch) or (velocity < 0 and a.min_switch):
                    return p.ErrorCode.LIMIT_HIT
                return None
        raise AssertionError(f"unhandled request {request!r}")  # pragma: no cover

    def _state_refusal(self, a: _Axis, *, need_idle: bool, need_homed: bool) -> p.ErrorCode | None:
        if self.estop_latched:
            return p.ErrorCode.ESTOPPED
        if a.fault is not p.Fault.NONE:
            return p.ErrorCode.FAULT
        if a.mode in _HOMING or (need_idle and not a.idle):
            return p.ErrorCode.BUSY
        if need_homed and not a.homed:
            return p.ErrorCode.NOT_HOMED
        return None

    def _move_refusal(self, a: _Axis, target: int, speed: int) -> p.ErrorCode | None:
        if speed > a.max_speed:
            return p.ErrorCode.OUT_OF_RANGE
        state = self._state_refusal(a, need_idle=False, need_homed=True)
        if state is not None:
            return state
        if not a.soft_min <= target <= a.soft_max:
            return p.ErrorCode.SOFT_LIMIT
        if (target > a.board_position and a.max_switch) or (
            target < a.board_position and a.min_switch
        ):
            return p.ErrorCode.LIMIT_HIT
        return None

    @staticmethod
    def _rel_base(a: _Axis) -> int:
        if a.mode is AxisMode.POSITION:
            return math.floor(a.target - a.zero + 0.5)
        return a.reported_position

    def _apply(self, request: p.Request) -> None:
        """Carry out an accepted request."""
        match request:
            case p.SetStream(rate_hz=rate):
                self.stream_rate_hz = rate
                self._stream_start_s = self._now_s
                self._stream_frames = 0
            case p.SetKeepalive(timeout_ms=ms):
                self.keepalive_ms = ms
            case p.Estop():
                self._estop()
            case p.Reset():
                self.estop_latched = False
                for a in self.axes:
                    a.fault = p.Fault.NONE
                    a.keepalive_expired = False
            case p.Stop(axis=axis):
                for a in self.axes if axis == p.ALL_AXES else [self.axes[axis]]:
                    if not a.idle:
                        a.mode = AxisMode.STOPPING
            case p.SetLimits(axis=axis, min_um=low, max_um=high):
                self.axes[axis].soft_min, self.axes[axis].soft_max = low, high
            case p.SetMotion(axis=axis, max_speed_um_s=speed, accel_um_s2=accel):
                self.axes[axis].max_speed, self.axes[axis].accel = speed, accel
            case p.Home(axis=axis, direction=direction, speed_um_s=speed):
                a = self.axes[axis]
                a.homed = False
                a.keepalive_expired = False
                a.homing_direction = direction
                a.homing_speed = float(speed)
                a.homing_position = request.home_position_um
                a.homing_start = a.position
                on_switch = a.min_switch if direction < 0 else a.max_switch
                a.mode = AxisMode.HOMING_BACKOFF if on_switch else AxisMode.HOMING_APPROACH
            case p.MoveAbs(axis=axis, target_um=target, speed_um_s=speed):
                self._start_move(self.axes[axis], target, speed)
            case p.MoveRel(axis=axis, delta_um=delta, speed_um_s=speed):
                a = self.axes[axis]
                self._start_move(a, self._rel_base(a) + delta, speed)
            case p.SetVelocity(axis=axis, velocity_um_s=velocity):
                a = self.axes[axis]
                a.keepalive_expired = False
                if velocity == 0:
                    if not a.idle:
                        a.mode = AxisMode.STOPPING
                    return
                a.mode = AxisMode.VELOCITY
                a.cruise = float(abs(velocity))
                a.target = a.zero + (a.soft_max if velocity > 0 else a.soft_min)
                a.lease_until_s = self._now_s + self.keepalive_ms / 1000.0

    @staticmethod
    def _start_move(a: _Axis, target: int, speed: int) -> None:
        a.keepalive_expired = False
        a.mode = AxisMode.POSITION
        a.target = a.zero + target
        a.cruise = float(speed or a.max_speed)

    def _estop(self) -> None:
        for a in self.axes:
            if not a.idle or a.velocity != 0.0:
                a.homed = False
            a.halt()
        if not self.estop_latched:
            self.estop_latched = True
            self._events.append(p.Event(p.EventCode.ESTOP_LATCHED))

    def _fault(self, a: _Axis, fault: p.Fault) -> None:
        a.halt()
        a.homed = False
        a.fault = fault
        self._events.append(p.Event(p.EventCode.FAULT, a.index, fault))

    # ------------------------------------------------------------------ motion model

    def _stream_schedule(self, now_s: float) -> bool:
        """Whether a stream frame is due at ``now_s``: frame k is due k periods after
        SET_STREAM; a late tick sends one frame for all those it missed (skips, never bursts)."""
        if not self.stream_rate_hz:
            return False
        periods = math.floor((now_s - self._stream_start_s) * self.stream_rate_hz + 1e-6)
        if periods <= self._stream_frames:
            return False
        self._stream_frames = periods
        return True

    def _advance(self, now_s: float) -> None:
        dt = self.config.model_dt_s
        if self._boot_s is None:
            self._boot_s = now_s
        target_steps = math.floor((now_s - self._boot_s) / dt + 1e-9)
        while self._steps < target_steps:
            self._steps += 1
            t = self._boot_s + self._steps * dt
            for a in self.axes:
                self._step(a, dt, t)
        self._now_s = max(self._now_s, now_s)

    def _step(self, a: _Axis, dt: float, t: float) -> None:
        if a.mode is AxisMode.VELOCITY and t >= a.lease_until_s:
            a.mode = AxisMode.STOPPING
            a.keepalive_expired = True
            self._events.append(p.Event(p.EventCode.KEEPALIVE_EXPIRED, a.index))
        if a.mode is AxisMode.IDLE:
            return
        if a.stall_armed and a.velocity != 0.0:
            a.stall_armed = False
            self._fault(a, p.Fault.STALL)
            return
        dv = a.accel * dt
        if a.mode is AxisMode.STOPPING:
            a.velocity -= math.copysign(min(abs(a.velocity), dv), a.velocity)
            a.position += a.velocity * dt
            if a.velocity == 0.0:
                a.mode = AxisMode.IDLE
        elif a.mode in (AxisMode.POSITION, AxisMode.VELOCITY):
            self._step_to_target(a, dt, dv)
        else:
            self._step_homing(a, dt, dv)
            return
        self._check_switches(a)

    @staticmethod
    def _step_to_target(a: _Axis, dt: float, dv: float) -> None:
        distance = a.target - a.position
        # the fastest speed from which the discrete ramp (v, v - dv, ..., each for dt) stops
        # within the distance left: v^2 / 2a + v dt / 2 = d
        half = dv / 2.0
        stoppable = math.sqrt(half * half + 2.0 * a.accel * abs(distance)) - half
        wanted = math.copysign(min(a.cruise, stoppable), distance)
        velocity = a.velocity + max(-dv, min(dv, wanted - a.velocity))
        arriving = velocity * distance >= 0.0 and abs(velocity) * dt >= abs(distance)
        if arriving and abs(velocity) <= SNAP_ACCEL_STEPS * dv:
            a.position = a.target
            if distance == 0.0 or velocity == 0.0:
                a.halt()  # at rest on the target
            else:
                a.velocity = velocity  # the last step of the ramp; at rest on the next
            return
        a.velocity = velocity
        a.position += velocity * dt

    def _step_homing(self, a: _Axis, dt: float, dv: float) -> None:
        direction = a.homing_direction
        if a.mode is AxisMode.HOMING_APPROACH:
            wanted = direction * a.homing_speed
        else:
            wanted = -direction * a.homing_speed / HOMING_BACKOFF_DIVISOR
        a.velocity += max(-dv, min(dv, wanted - a.velocity))
        a.position += a.velocity * dt
        on_switch = a.min_switch if direction < 0 else a.max_switch
        if a.mode is AxisMode.HOMING_APPROACH:
            if on_switch:
                a.position = a.config.min_switch_um if direction < 0 else a.config.max_switch
                a.velocity = 0.0
                a.mode = AxisMode.HOMING_BACKOFF
            elif abs(a.position - a.homing_start) > HOMING_TRAVEL_FACTOR * a.config.travel_um:
                self._fault(a, p.Fault.HOMING_FAILED)
        elif not on_switch:
            a.halt()
            a.zero = a.position - a.homing_position
            a.homed = True
            self._events.append(p.Event(p.EventCode.HOMED, a.index))

    def _check_switches(self, a: _Axis) -> None:
        """Outside homing, a limit switch in the direction of travel stops the axis dead."""
        for hit, moving_into, edge, detail in (
            (a.min_switch, a.velocity < 0.0, a.config.min_switch_um, p.SWITCH_MIN),
            (a.max_switch, a.velocity > 0.0, a.config.max_switch, p.SWITCH_MAX),
        ):
            if hit and moving_into:
                a.position = edge
                a.halt()
                self._events.append(p.Event(p.EventCode.LIMIT_SWITCH, a.index, detail))
