"""Pure core of the tendon driver: units, limits, the command gate and fault bookkeeping.

No bus, no clock, no SDK: times are monotonic nanoseconds passed in, servo values are raw
register values passed in. :mod:`bris.services.tendon_driver.service` wires it to Zenoh and
:mod:`bris.services.tendon_driver.dynamixel_io` to the servos.

Operating mode
    The servos run in **Current Control Mode (operating mode 0)**. The MPC and the baseline
    teleop command tendon *torques*; in mode 0 Goal Current (102) sets the motor current
    directly, so torque follows the command with no position loop in between. Mode 5
    (current-based position) is a *position* controller whose output current is capped by
    Goal Current: good for a compliant joint that holds a pose, wrong for a tendon whose
    pull is the controlled quantity (it would fight the shape controller for position and
    pull only as hard as the position error asks). Mode 0 it is.

Torque constant
    From the XM430-W210-T datasheet (ROBOTIS e-Manual, "Specifications", 12.0 V): stall
    torque 3.0 N·m at stall current 2.3 A, so ``k_t = 3.0 / 2.3 = 1.304 N·m/A`` at the output
    shaft (gear train included). The line through the origin and the stall point lies *above*
    the motor's real torque-current curve (which starts at the no-load current, with a
    steeper slope meeting the same stall point), so at any current below stall the true
    torque is at most ``k_t · I``. Commanding ``I = τ / k_t`` therefore never pulls harder
    than asked, and a torque limit converted with the same ``k_t`` is never exceeded: the
    conservative choice until the rig is calibrated (``torque_constant_nm_per_a`` in config).
    Tension on a tendon is ``torque / pulley_radius_m``.

Registers (XM430-W210-T control table)
    Goal/Present Current 2.69 mA per unit, Current Limit (38) at most 1193 (3.209 A);
    Present Velocity 0.229 rev/min per unit; Present Position 4096 pulses per revolution
    (multi-turn in current mode); Bus Watchdog (98) 20 ms per unit, 1..127.

Direction
    ``pull_sign`` (+1 or -1 per tendon) is the sign of motor current that winds the tendon
    in, as the pulley is mounted. Everything reported (position, velocity, current, torque)
    is in tendon coordinates: positive = pulling / wound in.

Safe states (decided here, applied by the shell)
    ``slack``: Goal Current 0 with torque kept on. In current control zero current is zero
    motor torque: the tendon is slack and the pulley backdrivable. Torque stays on so the
    servo's bus watchdog keeps watching (it only watches while Torque Enable is 1) and so a
    fresh command resumes at once without unlocking anything. This is the state before the
    first command, after the host-side command deadline lapses, while a hardware error is
    latched on any servo or any servo is without torque (after a REBOOT, until an approved
    TORQUE_ON; one slack tendon would leave its antagonist pulling the tip over, so all four
    go slack), and after a reconnect until a fresh command arrives.
    ``estop``: Goal Current 0 *and* torque off on all four (the H-bridges off: nothing a
    stray write does can pull), latched until an explicit ``EStop(engaged=False)``; after a
    reset the torque comes back on with Goal Current 0 and commands resume only with a
    command received after the reset.

A tendon only pulls: goals are clamped to ``[0, max_torque_nm]`` per tendon and then to
the current limit, whatever the approved command says (drivers trust nobody).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum

from bris.schemas.messages import DeviceActionKind, Severity
from bris.shared.safety import CommandDeadline, EStopLatch

# --- the XM430-W210-T -----------------------------------------------------------------------

MODEL_NUMBER = 1030  # XM430-W210
CURRENT_UNIT_A = 0.00269
MAX_CURRENT_LIMIT_UNITS = 1193
VELOCITY_UNIT_RAD_S = 0.229 * 2.0 * math.pi / 60.0
TICKS_PER_REV = 4096
RAD_PER_TICK = 2.0 * math.pi / TICKS_PER_REV
WATCHDOG_UNIT_MS = 20
WATCHDOG_MAX_UNITS = 127
WATCHDOG_TRIPPED = 0xFF  # Bus Watchdog reads -1 once it has fired
OPERATING_MODE_CURRENT = 0

#: Datasheet, 12.0 V: stall torque and stall current.
STALL_TORQUE_NM = 3.0
STALL_CURRENT_A = 2.3
#: k_t from the stall point (see the module notes for why this is the conservative value).
DATASHEET_TORQUE_CONSTANT_NM_PER_A = STALL_TORQUE_NM / STALL_CURRENT_A

#: Hardware Error Status (70) bits, e-Manual names.
HARDWARE_ERROR_BITS: Mapping[int, str] = {
    0: "input_voltage",
    2: "overheating",
    3: "motor_encoder",
    4: "electrical_shock",
    5: "overload",
}


def decode_hardware_error(bits: int) -> tuple[str, ...]:
    """Names of the set bits of Hardware Error Status, lowest bit first (``bitN`` if unnamed)."""
    if not 0 <= bits <= 0xFF:
        raise ValueError(f"hardware error status {bits} is not one byte")
    return tuple(HARDWARE_ERROR_BITS.get(n, f"bit{n}") for n in range(8) if bits >> n & 1)


def watchdog_units(watchdog_ms: int) -> int:
    """Bus Watchdog register value for ``watchdog_ms`` (a multiple of 20 ms, 20..2540)."""
    if watchdog_ms % WATCHDOG_UNIT_MS or not 1 <= watchdog_ms // WATCHDOG_UNIT_MS <= 127:
        raise ValueError(f"bus watchdog {watchdog_ms} ms: use a multiple of 20 in 20..2540")
    return watchdog_ms // WATCHDOG_UNIT_MS


def current_limit_units(current_limit_a: float) -> int:
    """Current Limit register value: the largest whole unit not above ``current_limit_a``."""
    if not 0.0 < current_limit_a <= MAX_CURRENT_LIMIT_UNITS * CURRENT_UNIT_A:
        raise ValueError(f"current limit {current_limit_a} A outside (0, 3.209] A")
    # The small epsilon keeps an exact multiple (0.5380 A = 200 units) from flooring to 199.
    return min(MAX_CURRENT_LIMIT_UNITS, math.floor(current_limit_a / CURRENT_UNIT_A + 1e-9))


def signed(value: int, size: int) -> int:
    """A register's unsigned reading as the signed value of a ``size``-byte item."""
    bits = 8 * size
    value &= (1 << bits) - 1
    return value - (1 << bits) if value >> (bits - 1) else value


# --- calibration and limits -----------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Calibration:
    """How tendon torque maps to servo current, and the driver's own hard limits."""

    torque_constant_nm_per_a: float
    pulley_radius_m: float
    current_limit_a: float
    max_torque_nm: tuple[float, ...]
    pull_sign: tuple[int, ...]

    def __post_init__(self) -> None:
        if not (math.isfinite(self.torque_constant_nm_per_a) and self.torque_constant_nm_per_a > 0):
            raise ValueError("torque constant must be a positive number of N·m/A")
        if not (math.isfinite(self.pulley_radius_m) and self.pulley_radius_m > 0):
            raise ValueError("pulley radius must be a positive number of metres")
        current_limit_units(self.current_limit_a)  # raises when out of range
        if len(self.max_torque_nm) != len(self.pull_sign):
            raise ValueError("one max torque and one pull sign per tendon")
        for limit in self.max_torque_nm:
            if not (math.isfinite(limit) and limit >= 0):
                raise ValueError(f"max torque {limit} N·m must be finite and >= 0")
        if any(s not in (-1, 1) for s in self.pull_sign):
            raise ValueError("pull signs are +1 or -1")

    @property
    def tendons(self) -> int:
        return len(self.pull_sign)

    @property
    def current_limit_units(self) -> int:
        return current_limit_units(self.current_limit_a)

    def goal_units(self, torque_nm: Sequence[float]) -> tuple[int, ...]:
        """Goal Current per servo for tendon torques, clamped: a tendon only pulls, never past
        its max torque, never past the current limit. Non-finite input goes to 0."""
        if len(torque_nm) != self.tendons:
            raise ValueError(f"{len(torque_nm)} torques for {self.tendons} tendons")
        limit = self.current_limit_units
        out: list[int] = []
        for torque, max_torque, sign in zip(
            torque_nm, self.max_torque_nm, self.pull_sign, strict=True
        ):
            t = float(torque)
            t = min(max(t, 0.0), max_torque) if math.isfinite(t) else 0.0
            units = min(round(t / self.torque_constant_nm_per_a / CURRENT_UNIT_A), limit)
            out.append(sign * units)
        return tuple(out)

    def torque_from_units(self, goal_units: int, index: int) -> float:
        """The tendon torque a Goal Current register value asks for (inverse of goal_units)."""
        return self.pull_sign[index] * goal_units * CURRENT_UNIT_A * self.torque_constant_nm_per_a

    def tension_n(self, torque_nm: float) -> float:
        return torque_nm / self.pulley_radius_m


# --- what the servos said -------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ServoReading:
    """One servo's registers from one sync read, raw (signed where the item is)."""

    torque_enabled: bool
    hardware_error: int
    position_ticks: int
    velocity_units: int
    current_units: int


@dataclass(frozen=True, slots=True)
class TendonReadout:
    """A reading in tendon coordinates and SI units (the TendonState fields)."""

    position_rad: tuple[float, ...]
    velocity_rad_s: tuple[float, ...]
    current_a: tuple[float, ...]
    torque_nm: tuple[float, ...]
    hardware_error: tuple[int, ...]
    torque_enabled: bool


def readout(calibration: Calibration, readings: Sequence[ServoReading]) -> TendonReadout:
    """Convert raw readings; ``torque_enabled`` is True only when every servo has torque."""
    signs = calibration.pull_sign
    kt = calibration.torque_constant_nm_per_a
    pairs = tuple(zip(signs, readings, strict=True))
    current = tuple(s * r.current_units * CURRENT_UNIT_A for s, r in pairs)
    return TendonReadout(
        position_rad=tuple(s * r.position_ticks * RAD_PER_TICK for s, r in pairs),
        velocity_rad_s=tuple(s * r.velocity_units * VELOCITY_UNIT_RAD_S for s, r in pairs),
        current_a=current,
        torque_nm=tuple(c * kt for c in current),
        hardware_error=tuple(r.hardware_error for r in readings),
        torque_enabled=all(r.torque_enabled for r in readings),
    )


# --- the command gate -----------------------------------------------------------------------


class Mode(StrEnum):
    IDLE = "idle"  # connected, no command yet (or none since a reset): slack
    ACTIVE = "active"  # following a fresh approved command
    DEADLINE = "deadline"  # the last command is older than the deadline: slack
    FAULT = "fault"  # a hardware error is latched on some servo: all slack
    TORQUE_OFF = "torque_off"  # some servo has no torque (reboot, TORQUE_OFF): all slack
    ESTOP = "estop"  # latched: goal 0 and torque off
    DISCONNECTED = "disconnected"  # no bus


#: Modes in which an approved command is taken; one arriving in another is discarded.
_ACCEPTING = frozenset({Mode.IDLE, Mode.ACTIVE, Mode.DEADLINE, Mode.TORQUE_OFF})


@dataclass(frozen=True, slots=True)
class Decision:
    mode: Mode
    goal_units: tuple[int, ...]
    torque_on: tuple[bool, ...]  # the torque each servo should have


@dataclass(frozen=True, slots=True)
class ActionResult:
    """What an approved DeviceAction asks of the shell."""

    reboot: tuple[int, ...] = ()  # tendon indices to reboot now
    rejected: tuple[int, ...] = ()  # targets that are not tendons
    note: str = ""


class CommandGate:
    """Turns approved commands, e-stops and actions into goals and torque wishes.

    The shell calls, each loop iteration: :meth:`estop` for every e-stop message,
    :meth:`action` for every approved action, :meth:`command` for a new approved command
    (with its receive time), then :meth:`decide` with the latest readings (``None`` while
    there is no bus).
    """

    def __init__(self, calibration: Calibration, deadline_ns: int) -> None:
        self.calibration = calibration
        #: The goal's freshness (raises on a deadline that is not positive).
        self.deadline = CommandDeadline(deadline_ns)
        self.latch = EStopLatch()
        self.mode = Mode.DISCONNECTED
        self._goal: tuple[int, ...] | None = None
        n = calibration.tendons
        #: Torque wanted per servo by actions (a reboot leaves a servo off until TORQUE_ON).
        self.torque_wanted: list[bool] = [True] * n

    @property
    def deadline_ns(self) -> int:
        return self.deadline.deadline_ns

    @property
    def estop_latched(self) -> bool:
        return self.latch.latched

    @property
    def has_command(self) -> bool:
        return self._goal is not None

    def _drop_goal(self) -> None:
        self._goal = None
        self.deadline.cancel()

    def estop(self, engaged: bool, reason: str = "", operator: str = "") -> bool:
        """An EStop message; True when the latch changed. The reset takes effect at once
        (torque back on with Goal Current 0 at the next decision): unlike the stepper
        board, a servo has no e-stop latch of its own to confirm a reset."""
        if engaged:
            changed = self.latch.engage(reason, operator)
            self._drop_goal()
            return changed
        if not self.latch.reset(operator):
            return False
        self._drop_goal()  # only a command received after the reset moves anything
        if self.mode is Mode.ESTOP:
            self.mode = Mode.IDLE
        return True

    def command(self, torque_nm: Sequence[float], recv_ns: int) -> bool:
        """Take an approved command; False if discarded (e-stop, fault, no bus)."""
        if self.latch.latched or self.mode not in _ACCEPTING:
            return False
        self._goal = self.calibration.goal_units(torque_nm)
        self.deadline.start(recv_ns)
        return True

    def action(self, kind: DeviceActionKind, targets: Sequence[int]) -> ActionResult:
        n = self.calibration.tendons
        valid = tuple(sorted({t for t in targets if 0 <= t < n}))
        rejected = tuple(sorted({t for t in targets if not 0 <= t < n}))
        if kind is DeviceActionKind.REBOOT:
            for t in valid:
                self.torque_wanted[t] = False  # a rebooted servo comes back torque-off
            return ActionResult(reboot=valid, rejected=rejected)
        if kind is DeviceActionKind.TORQUE_ON:
            for t in valid:
                self.torque_wanted[t] = True
            return ActionResult(rejected=rejected)
        if kind is DeviceActionKind.TORQUE_OFF:
            for t in valid:
                self.torque_wanted[t] = False
            return ActionResult(rejected=rejected)
        return ActionResult(
            rejected=rejected,
            note="an XM430 hardware error clears only by REBOOT; nothing to clear",
        )

    def decide(self, now_ns: int, readings: Sequence[ServoReading] | None) -> Decision:
        n = self.calibration.tendons
        zeros = (0,) * n
        wanted = tuple(self.torque_wanted)
        if self.latch.latched:
            return self._set(Mode.ESTOP, zeros, (False,) * n)
        if readings is None:
            self._drop_goal()
            return self._set(Mode.DISCONNECTED, zeros, wanted)
        if len(readings) != n:
            raise ValueError(f"{len(readings)} readings for {n} servos")
        healthy = tuple(r.hardware_error == 0 for r in readings)
        torque = tuple(w and h for w, h in zip(wanted, healthy, strict=True))
        if not all(healthy):
            self._drop_goal()
            return self._set(Mode.FAULT, zeros, torque)
        if self._goal is None:
            return self._set(Mode.IDLE, zeros, torque)
        # A stale goal is kept, not expired: the mode says DEADLINE (slack) on every decision
        # until a fresh command replaces it (the deadline fault follows the mode).
        if not self.deadline.fresh(now_ns):
            return self._set(Mode.DEADLINE, zeros, torque)
        if not all(t and r.torque_enabled for t, r in zip(torque, readings, strict=True)):
            # Tendons work in antagonistic pairs: one without torque and its opposite
            # pulling would bend the tip unopposed, so none pulls.
            return self._set(Mode.TORQUE_OFF, zeros, torque)
        return self._set(Mode.ACTIVE, self._goal, torque)

    def _set(self, mode: Mode, goals: tuple[int, ...], torque: tuple[bool, ...]) -> Decision:
        self.mode = mode
        return Decision(mode, goals, torque)


# --- faults ---------------------------------------------------------------------------------

LINK_COMPONENT = "dynamixel-bus"


@dataclass(frozen=True, slots=True, order=True)
class FaultKey:
    code: str
    component: str


@dataclass(frozen=True, slots=True)
class FaultDetail:
    severity: Severity
    message: str


@dataclass(frozen=True, slots=True)
class FaultReport:
    """One Fault message to publish."""

    code: str
    component: str
    severity: Severity
    message: str
    active: bool


def tendon_component(index: int) -> str:
    return f"tendon{index}"


def hardware_faults(errors: Sequence[int], ids: Sequence[int]) -> dict[FaultKey, FaultDetail]:
    """One active fault per set Hardware Error Status bit per servo. While the bus is away
    the shell passes the last known status: a lost bus does not clear a latched error."""
    out: dict[FaultKey, FaultDetail] = {}
    for index, (bits, servo_id) in enumerate(zip(errors, ids, strict=True)):
        for name in decode_hardware_error(bits):
            out[FaultKey(f"hardware_{name}", tendon_component(index))] = FaultDetail(
                Severity.ERROR,
                f"servo id {servo_id}: hardware error '{name}' latched (status 0x{bits:02x}); "
                "torque shut down, an approved REBOOT clears it",
            )
    return out


def deadline_fault(decision: Decision, deadline_ns: int) -> dict[FaultKey, FaultDetail]:
    if decision.mode is not Mode.DEADLINE:
        return {}
    return {
        FaultKey("command_deadline", LINK_COMPONENT): FaultDetail(
            Severity.WARNING,
            f"no approved tendon command for {deadline_ns / 1e9:.3f} s: tendons slack",
        )
    }


@dataclass
class FaultBook:
    """Diffs the set of active faults into Fault messages.

    A fault is published ``active=True`` when it appears, again every ``repeat_ns`` while it
    stays (so a late subscriber learns of it) and ``active=False`` once when it clears. A
    :meth:`pulse` is a fault that happened and was already handled: it is published active,
    then cleared at the next update.
    """

    repeat_ns: int = 1_000_000_000
    _active: dict[FaultKey, FaultDetail] = field(default_factory=dict)
    _last_sent_ns: dict[FaultKey, int] = field(default_factory=dict)
    _pulses: dict[FaultKey, FaultDetail] = field(default_factory=dict)

    def pulse(self, key: FaultKey, detail: FaultDetail) -> None:
        self._pulses[key] = detail

    @property
    def active(self) -> dict[FaultKey, FaultDetail]:
        return dict(self._active)

    def update(self, now_ns: int, active: Mapping[FaultKey, FaultDetail]) -> list[FaultReport]:
        current = dict(active)
        reports: list[FaultReport] = []
        for key in sorted(set(self._active) - set(current)):
            gone = self._active[key]
            reports.append(FaultReport(key.code, key.component, gone.severity, gone.message, False))
            self._last_sent_ns.pop(key, None)
        for key in sorted(current):
            detail = current[key]
            last = self._last_sent_ns.get(key)
            changed = self._active.get(key) != detail
            if last is None or changed or now_ns - last >= self.repeat_ns:
                reports.append(
                    FaultReport(key.code, key.component, detail.severity, detail.message, True)
                )
                self._last_sent_ns[key] = now_ns
        pulses, self._pulses = self._pulses, {}
        for key, detail in sorted(pulses.items()):
            if key in current:
                continue  # it is a standing fault already
            reports.append(
                FaultReport(key.code, key.component, detail.severity, detail.message, True)
            )
            current[key] = detail  # cleared at the next update
            self._last_sent_ns[key] = now_ns
        self._active = current
        return reports
