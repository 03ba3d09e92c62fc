"""The teleop mapping, pure: one JoystickState (or none) and a time in → requests out.

The paper's assignments (Sec. "Human–robot interface"), config-driven (:class:`Mapping`):

========================  ==================================================================
input                     output
========================  ==================================================================
axes x, y, z ∈ [-1, 1]    arm end-effector velocity [vx, vy, vz] = sign · d(a) · g · v_max
                          (ArmVelocityCommand *request*); d: deadzone with rescaling, g: gain
throttle ∈ [0, 1]         g = floor + (1 − floor) · throttle; the vector's norm ≤ g · v_max;
                          then acceleration limits per component
hat (x right, y up)       ``mpc``: TipReference(mode=velocity) in the FOB camera frame
                          (x right, y down, z forward): up → −y, right → +x, down → +y,
                          left → −x, at ``tip_speed_m_s`` (a diagonal keeps that norm)
                          ``baseline``: TendonCommand *request*, tendons 0..3 = up, right,
                          down, left: the pulled tendon rises ``tendon_rate_nm_s``, its
                          antagonist drops to the pretension at once; centred = hold
forward axis (phase)      what the stick's ``advance_axis`` drives depends on the procedure
                          phase (:data:`STICK_TARGET`): ``arm`` — the arm, as above;
                          ``fob`` (navigation, target reached) — FOB insertion at
                          d(a) · g · ``fob_speed_m_s``: in ``mpc`` mode the
                          forward (z) component of the tip reference, in ``baseline`` a
                          LinearAxisCommand(FOB_INSERTION, velocity) request; ``fob_out``
                          (FOB withdrawal: out through the placed tube, nothing to steer)
                          — that request in either mode, at ``fob_withdrawal_speed_m_s``,
                          and no tip reference (the MPC lets go) or tendons; ``et``
                          (railroading) — ET advance at d(a) · g · ``et_speed_m_s``;
                          ``none`` (FOB held) — nothing. Off ``arm``, the arm gets zeros
retract button (held)     LinearAxisCommand(ET_ADVANCE, velocity, −retract_speed) each step;
                          released → one STOP (a request on an axis lasts while it is sent:
                          the driver's velocity lease)
waypoint buttons          ArmWaypointGoal(name) on the press (edge), once per press
mode button               toggles mpc ↔ baseline on the press (when configured)
no state within deadline  stale: arm velocity 0 at once (limiter bypassed), tip velocity 0,
                          tendons held, an active retraction stopped, no edges
========================  ==================================================================

After a waypoint goal, arm velocity requests pause (so zeros do not pre-empt the move)
until the stick leaves its deadzone again — the operator's take-over — or the input goes
stale (then zeros go out: a vanished joystick stops the arm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from bris.schemas.messages import APPROACH_WAYPOINT, HOME_WAYPOINT, TENDON_COUNT, Phase
from bris.shared.safety import TENDON_MAX_TORQUE_NM

Vec3 = tuple[float, float, float]
Tendons = tuple[float, float, float, float]
SteeringMode = Literal["mpc", "baseline"]
StickTarget = Literal["arm", "fob", "fob_out", "et", "none"]
ZERO3: Vec3 = (0.0, 0.0, 0.0)

#: hat direction → tendon pulled (0..3 = up, right, down, left) and its antagonist
UP, RIGHT, DOWN, LEFT = range(4)
ANTAGONIST = {UP: DOWN, DOWN: UP, RIGHT: LEFT, LEFT: RIGHT}

#: What the stick drives in each procedure phase; an unknown phase (no supervisor yet, or its
#: phase stream stale) drives the arm, the mapping's behaviour before any procedure starts.
STICK_TARGET: dict[Phase, StickTarget] = {
    Phase.IDLE: "arm",
    Phase.APPROACH: "arm",
    Phase.FINE_ALIGNMENT: "arm",
    Phase.NAVIGATION: "fob",
    Phase.TARGET_REACHED: "fob",
    Phase.FOB_HOLD: "none",
    Phase.RAILROADING: "et",
    Phase.FOB_WITHDRAWAL: "fob_out",
    Phase.ARM_RETRACTION: "arm",
    Phase.COMPLETE: "arm",
    Phase.ABORTED: "arm",
}


class Mapping(BaseModel):
    """Everything the mapping depends on (the service's ``mapping.*`` settings)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_speed_m_s: float = Field(default=0.05, gt=0.0, le=0.25, description="at full gain")
    axis_signs: tuple[Literal[-1, 1], Literal[-1, 1], Literal[-1, 1]] = Field(
        default=(1, 1, 1), description="joystick axis → arm base axis sign"
    )
    deadzone: float = Field(default=0.08, ge=0.0, lt=0.5, description="|axis| ignored below")
    throttle_floor: float = Field(default=0.0, ge=0.0, le=1.0, description="gain at throttle 0")
    max_accel_m_s2: float = Field(default=0.25, gt=0.0, le=10.0, description="speeding up")
    max_decel_m_s2: float = Field(default=1.0, gt=0.0, le=20.0, description="slowing down")
    steering: SteeringMode = "mpc"
    tip_speed_m_s: float = Field(default=0.005, gt=0.0, le=0.05, description="hat, mpc mode")
    tip_frame: str = Field(default="fob_camera", min_length=1, max_length=64)
    tendon_rate_nm_s: float = Field(default=0.05, gt=0.0, le=1.0, description="hat, baseline")
    tendon_max_nm: float = Field(
        default=TENDON_MAX_TORQUE_NM, gt=0.0, le=1.0, description="the supervisor's clamp"
    )
    tendon_pretension_nm: float = Field(default=0.0, ge=0.0, le=0.1)
    advance_axis: Literal[0, 1, 2] = Field(
        default=1, description="the stick axis that advances the FOB or the ET tube (phase)"
    )
    advance_sign: Literal[-1, 1] = Field(default=1, description="stick sign that advances")
    fob_speed_m_s: float = Field(default=0.01, gt=0.0, le=0.05, description="FOB at full gain")
    fob_withdrawal_speed_m_s: float = Field(
        default=0.02,
        gt=0.0,
        le=0.05,
        description="FOB at full gain in FOB withdrawal (out through the placed tube: no steering)",
    )
    et_speed_m_s: float = Field(default=0.02, gt=0.0, le=0.05, description="ET at full gain")
    retract_button: int | None = Field(default=0, ge=0, lt=32)
    retract_speed_m_s: float = Field(default=0.005, gt=0.0, le=0.05)
    waypoint_buttons: dict[int, str] = Field(
        default_factory=lambda: {1: HOME_WAYPOINT, 2: APPROACH_WAYPOINT},
        description="button → waypoint name (the arm driver's)",
    )
    mode_button: int | None = Field(default=None, ge=0, lt=32)
    stale_after_s: float = Field(default=0.1, gt=0.0, le=2.0, description="input deadline")

    @model_validator(mode="after")
    def _consistent(self) -> Mapping:
        used = [b for b in (self.retract_button, self.mode_button) if b is not None]
        used += list(self.waypoint_buttons)
        if len(used) != len(set(used)):
            raise ValueError(f"a button has two assignments: {sorted(used)}")
        if any(not 0 <= b < 32 for b in self.waypoint_buttons):
            raise ValueError("waypoint buttons are indices 0..31")
        if any(not 1 <= len(n) <= 64 for n in self.waypoint_buttons.values()):
            raise ValueError("waypoint names are 1..64 characters")
        if self.tendon_pretension_nm > self.tendon_max_nm:
            raise ValueError("tendon_pretension_nm > tendon_max_nm")
        return self


@dataclass(frozen=True)
class Input:
    """The fields of one JoystickState teleop reads."""

    axes: Vec3
    throttle: float
    hat: tuple[int, int]
    buttons: tuple[bool, ...]


@dataclass(frozen=True)
class LinearRequest:
    velocity_m_s: float | None  # None: STOP


@dataclass(frozen=True)
class Output:
    """One step's requests. None: nothing to publish on that stream this step."""

    arm_velocity_m_s: Vec3 | None
    tip_velocity_m_s: Vec3 | None
    tendon_torque_nm: Tendons | None
    et_axis: LinearRequest | None
    waypoints: tuple[str, ...]
    stale: bool
    mode: SteeringMode
    fob_axis: LinearRequest | None = None
    target: StickTarget = "arm"


def deadzone(value: float, width: float) -> float:
    """0 inside ±width; outside, rescaled so the output is continuous and reaches ±1."""
    value = min(1.0, max(-1.0, value))
    magnitude = abs(value)
    if magnitude <= width:
        return 0.0
    return math.copysign((magnitude - width) / (1.0 - width), value)


def gain(throttle: float, floor: float) -> float:
    throttle = min(1.0, max(0.0, throttle))
    return floor + (1.0 - floor) * throttle


def arm_target(mapping: Mapping, axes: Vec3, throttle: float) -> Vec3:
    """The commanded arm velocity before rate limiting."""
    g = gain(throttle, mapping.throttle_floor)
    limit = g * mapping.max_speed_m_s
    v = [
        s * deadzone(a, mapping.deadzone) * limit
        for a, s in zip(axes, mapping.axis_signs, strict=True)
    ]
    norm = math.sqrt(sum(c * c for c in v))
    if norm > limit > 0.0:
        v = [c * limit / norm for c in v]
    return (v[0], v[1], v[2])


def slew(current: float, target: float, accel: float, decel: float, dt: float) -> float:
    """One component toward ``target``: slowing down (toward 0) at most ``decel``·dt, speeding
    up (away from 0) at most ``accel``·dt; a sign change slows to 0 first."""
    if dt <= 0.0 or current == target:
        return current if dt <= 0.0 else target
    if current != 0.0 and (target * current < 0.0 or abs(target) < abs(current)):
        floor = 0.0 if target * current < 0.0 else target  # slow down to here
        step = decel * dt
        if abs(current - floor) <= step:
            leftover = dt - abs(current - floor) / decel
            return slew(floor, target, accel, decel, leftover) if floor != target else floor
        return current - math.copysign(step, current)
    step = accel * dt
    if abs(target - current) <= step:
        return target
    return current + math.copysign(step, target - current)


def tip_velocity(mapping: Mapping, hat: tuple[int, int], forward_m_s: float = 0.0) -> Vec3:
    """Hat (x right+, y up+) → tip velocity in the FOB camera frame (x right, y down, z
    forward); ``forward_m_s`` is the z component (the FOB's advance)."""
    hx, hy = hat
    if hx == 0 and hy == 0:
        return (0.0, 0.0, forward_m_s)
    scale = mapping.tip_speed_m_s / math.hypot(hx, hy)
    return (hx * scale, -hy * scale, forward_m_s)


def advance_speed(mapping: Mapping, axes: Vec3, throttle: float, top_m_s: float) -> float:
    """The advance axis, deadzoned and scaled by the throttle gain, in m/s (+: forward)."""
    a = mapping.advance_sign * deadzone(axes[mapping.advance_axis], mapping.deadzone)
    return a * gain(throttle, mapping.throttle_floor) * top_m_s


def hat_tendons(hat: tuple[int, int]) -> list[int]:
    """The tendons a hat position pulls (a diagonal pulls two)."""
    hx, hy = hat
    pulled = []
    if hy > 0:
        pulled.append(UP)
    elif hy < 0:
        pulled.append(DOWN)
    if hx > 0:
        pulled.append(RIGHT)
    elif hx < 0:
        pulled.append(LEFT)
    return pulled


@dataclass
class TeleopCore:
    """State: the rate-limited arm velocity, the baseline tendon goals, button edges."""

    mapping: Mapping
    mode: SteeringMode = "mpc"
    velocity: Vec3 = ZERO3
    tendons: Tendons = (0.0, 0.0, 0.0, 0.0)
    _last: Input | None = None
    _last_recv_ns: int | None = None
    _last_step_ns: int | None = None
    _buttons: tuple[bool, ...] = ()
    _waypoint_hold: bool = False
    _axis_moving: dict[str, bool] = field(default_factory=dict)
    phase: Phase | None = None

    def __post_init__(self) -> None:
        self.mode = self.mapping.steering
        p = self.mapping.tendon_pretension_nm
        self.tendons = (p, p, p, p)

    # ------------------------------------------------------------------ inputs
    def on_joystick(self, state: Input, recv_ns: int) -> None:
        self._last, self._last_recv_ns = state, recv_ns

    def on_phase(self, phase: Phase | None) -> None:
        """The procedure phase (None: unknown) decides what the stick drives."""
        self.phase = phase

    @property
    def target(self) -> StickTarget:
        return "arm" if self.phase is None else STICK_TARGET[self.phase]

    def set_mode(self, mode: SteeringMode, tendon_torque_nm: Tendons | None = None) -> None:
        """Switch the hat's target. Entering baseline starts from ``tendon_torque_nm`` (the
        tendons' measured torques) so the tip does not snap straight; else the pretension."""
        if mode == self.mode:
            return
        self.mode = mode
        if mode == "baseline":
            p, top = self.mapping.tendon_pretension_nm, self.mapping.tendon_max_nm
            seed = tendon_torque_nm or (p, p, p, p)
            t = [min(top, max(p, x)) for x in seed]
            self.tendons = (t[0], t[1], t[2], t[3])

    # ------------------------------------------------------------------ step
    def step(self, now_ns: int, tendon_seed: Tendons | None = None) -> Output:
        mp = self.mapping
        dt = 0.0 if self._last_step_ns is None else (now_ns - self._last_step_ns) / 1e9
        self._last_step_ns = now_ns
        stale = (
            self._last is None
            or self._last_recv_ns is None
            or now_ns - self._last_recv_ns > round(mp.stale_after_s * 1e9)
        )
        if stale or self._last is None:
            return self._stale_output()
        state = self._last
        pressed = self._edges(state.buttons)
        self._buttons = state.buttons

        if mp.mode_button is not None and mp.mode_button in pressed:
            self.set_mode("baseline" if self.mode == "mpc" else "mpc", tendon_seed)

        stick = self.target
        # arm velocity: deadzone, throttle gain, acceleration limits (zero off the arm)
        target = arm_target(mp, state.axes, state.throttle) if stick == "arm" else ZERO3
        v = tuple(
            slew(c, t, mp.max_accel_m_s2, mp.max_decel_m_s2, dt)
            for c, t in zip(self.velocity, target, strict=True)
        )
        self.velocity = (v[0], v[1], v[2])
        waypoints = tuple(
            mp.waypoint_buttons[b] for b in sorted(pressed & mp.waypoint_buttons.keys())
        )
        if waypoints:
            self._waypoint_hold = True
            self.velocity = ZERO3
        elif self._waypoint_hold and any(deadzone(a, mp.deadzone) != 0.0 for a in state.axes):
            self._waypoint_hold = False
        arm = None if self._waypoint_hold else self.velocity

        # hat → steering; the advance axis → the FOB (as the tip's forward motion in mpc)
        out = stick == "fob_out"
        fob_top = mp.fob_withdrawal_speed_m_s if out else mp.fob_speed_m_s
        fob_m_s = advance_speed(mp, state.axes, state.throttle, fob_top)
        fob_m_s = fob_m_s if stick in ("fob", "fob_out") else 0.0
        tip: Vec3 | None = None
        tendons: Tendons | None = None
        steered = not out  # out through the placed tube: the axis directly, nothing steered
        if steered and self.mode == "mpc":
            tip = tip_velocity(mp, state.hat, fob_m_s)
        elif steered:
            tendons = self._steer_tendons(state.hat, dt)
        fob = self._lease("fob", fob_m_s if out or self.mode == "baseline" else 0.0)

        # the ET tube: advanced by the stick while railroading, retracted while held
        held = mp.retract_button is not None and _button(state.buttons, mp.retract_button)
        et_m_s = advance_speed(mp, state.axes, state.throttle, mp.et_speed_m_s)
        et_m_s = -mp.retract_speed_m_s if held else (et_m_s if stick == "et" else 0.0)
        et = self._lease("et", et_m_s)
        return Output(arm, tip, tendons, et, waypoints, False, self.mode, fob, stick)

    def _lease(self, axis: str, velocity_m_s: float) -> LinearRequest | None:
        """A velocity request every step while the axis should move, one STOP when it stops."""
        moving = velocity_m_s != 0.0
        was_moving = self._axis_moving.get(axis, False)
        self._axis_moving[axis] = moving
        if moving:
            return LinearRequest(velocity_m_s)
        return LinearRequest(None) if was_moving else None

    def _stale_output(self) -> Output:
        self.velocity = ZERO3
        self._waypoint_hold = False
        self._buttons = ()  # a press held across the gap is a new press after it
        et = self._lease("et", 0.0)
        fob = self._lease("fob", 0.0)
        tip = ZERO3 if self.mode == "mpc" else None
        tendons = self.tendons if self.mode == "baseline" else None
        return Output(ZERO3, tip, tendons, et, (), True, self.mode, fob, self.target)

    def _edges(self, buttons: tuple[bool, ...]) -> set[int]:
        return {i for i, b in enumerate(buttons) if b and not _button(self._buttons, i)}

    def _steer_tendons(self, hat: tuple[int, int], dt: float) -> Tendons:
        mp = self.mapping
        t = list(self.tendons)
        for pulled in hat_tendons(hat):
            t[pulled] = min(mp.tendon_max_nm, t[pulled] + mp.tendon_rate_nm_s * dt)
            t[ANTAGONIST[pulled]] = mp.tendon_pretension_nm
        assert len(t) == TENDON_COUNT
        self.tendons = (t[0], t[1], t[2], t[3])
        return self.tendons


def _button(buttons: tuple[bool, ...], index: int) -> bool:
    return 0 <= index < len(buttons) and buttons[index]
