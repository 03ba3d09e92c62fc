"""One e-stop and one command-deadline contract, checked on all three actuator drivers' cores.

The tendon, linear and arm drivers each keep a :class:`~bris.shared.safety.EStopLatch` and a
:class:`~bris.shared.safety.CommandDeadline` (per device). The same table of steps runs
through a small adapter per driver; the one deliberate difference is the linear driver's
reset, which holds until the stepper board acknowledges its RESET (the board has a latch
of its own), so its adapter confirms the reset as the board would.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import pytest

from bris.schemas import messages as m
from bris.schemas.base import Header
from bris.services.arm_driver.backend import ArmReading, Pose
from bris.services.arm_driver.core import ArmCore, ArmLimits, Waypoint
from bris.services.arm_driver.core import FaultCode as ArmFault
from bris.services.linear_driver.core import Activity, CoreSettings, LinearCore
from bris.services.linear_driver.core import FaultCode as LinearFault
from bris.services.sim.wire.stepper_board import StepperBoard
from bris.services.tendon_driver.core import (
    DATASHEET_TORQUE_CONSTANT_NM_PER_A,
    Calibration,
    CommandGate,
    Mode,
    ServoReading,
)
from bris.shared.wire import stepper as p

MS = 1_000_000
DEADLINE_MS = 100
DEADLINE_S = DEADLINE_MS / 1000


def header() -> Header:
    return Header(source="test", seq=0, stamp_ns=0, mono_ns=0)


class Driver(ABC):
    """A driver core seen through the contract: command, check, e-stop, reset."""

    @abstractmethod
    def command(self, now_ns: int) -> bool:
        """Send one approved motion command; True if taken."""

    @abstractmethod
    def check(self, now_ns: int) -> tuple[bool, bool]:
        """One loop step: (following a command, command_deadline reported)."""

    @abstractmethod
    def engage(self, reason: str) -> None: ...

    @abstractmethod
    def reset(self) -> None: ...

    @property
    @abstractmethod
    def latched(self) -> bool: ...


class Tendon(Driver):
    def __init__(self) -> None:
        cal = Calibration(
            torque_constant_nm_per_a=DATASHEET_TORQUE_CONSTANT_NM_PER_A,
            pulley_radius_m=0.006,
            current_limit_a=0.3,
            max_torque_nm=(0.18,) * 4,
            pull_sign=(1,) * 4,
        )
        self.gate = CommandGate(cal, DEADLINE_MS * MS)
        self.readings = [ServoReading(True, 0, 0, 0, 0)] * 4
        self.gate.decide(0, self.readings)  # connected, idle

    def command(self, now_ns: int) -> bool:
        return self.gate.command([0.1] * 4, now_ns)

    def check(self, now_ns: int) -> tuple[bool, bool]:
        decision = self.gate.decide(now_ns, self.readings)
        following = decision.mode is Mode.ACTIVE and any(decision.goal_units)
        return following, decision.mode is Mode.DEADLINE

    def engage(self, reason: str) -> None:
        self.gate.estop(True, reason, "b")

    def reset(self) -> None:
        self.gate.estop(False, "", "console")

    @property
    def latched(self) -> bool:
        return self.gate.estop_latched


class Linear(Driver):
    def __init__(self) -> None:
        self.core = LinearCore(settings=CoreSettings(command_deadline_s=DEADLINE_S))
        self.core.begin_session(StepperBoard().hello_info())
        homed = p.AxisStatus(100_000, 0, p.AxisFlag.HOMED, p.Fault.NONE)
        assert self.core.status(p.Status(1000, p.BoardFlag(0), 0, 0, (homed, homed)), 0) is None
        self.core.session_ready()

    def command(self, now_ns: int) -> bool:
        command = m.LinearAxisCommand(
            header=header(),
            axis=m.AxisId.FOB_INSERTION,
            mode=m.AxisMode.VELOCITY,
            velocity_m_s=0.005,
        )
        return self.core.command(command, now_ns).verdict is not m.Verdict.REFUSED

    def check(self, now_ns: int) -> tuple[bool, bool]:
        requests = self.core.tick(now_ns)
        following = self.core.activity(m.AxisId.FOB_INSERTION) is Activity.VELOCITY
        assert following == any(isinstance(r, p.SetVelocity) for r in requests)
        key = (self.core.axis(m.AxisId.FOB_INSERTION).component, LinearFault.COMMAND_DEADLINE)
        return following, key in self.core.faults(now_ns)

    def engage(self, reason: str) -> None:
        self.core.estop(True, reason, 0, "b")

    def reset(self) -> None:
        requests = self.core.estop(False, "", 0, "console")
        for request in requests:  # the board acknowledges the RESET: then it takes effect
            assert self.core.estop_latched
            self.core.reply(request, p.Ack(request.TYPE))

    @property
    def latched(self) -> bool:
        return self.core.estop_latched


class Arm(Driver):
    CENTRE = (0.45, 0.0, 0.3)

    def __init__(self) -> None:
        self.core = ArmCore(
            ArmLimits(),
            {"home": Waypoint(position_m=(0.45, 0.0, 0.40))},
            command_deadline_s=DEADLINE_S,
        )
        self.core.link_up()
        self.core.tick(self.reading(), 0)

    def reading(self) -> ArmReading:
        return ArmReading(pose=Pose.of(self.CENTRE), moving=False)

    def command(self, now_ns: int) -> bool:
        command = m.ArmVelocityCommand(
            header=header(),
            linear_velocity_m_s=np.array([0.01, 0.0, 0.0]),
            angular_velocity_rad_s=np.zeros(3),
        )
        return self.core.velocity(command, now_ns).accepted

    def check(self, now_ns: int) -> tuple[bool, bool]:
        self.core.tick(self.reading(), now_ns)
        following = self.core.mode is m.ArmMode.VELOCITY
        return following, ArmFault.COMMAND_DEADLINE in self.core.faults()

    def engage(self, reason: str) -> None:
        self.core.estop(True, reason, "b")

    def reset(self) -> None:
        self.core.estop(False, "", "console")

    @property
    def latched(self) -> bool:
        return self.core.estop_latched


DRIVERS: dict[str, type[Driver]] = {"tendon": Tendon, "linear": Linear, "arm": Arm}


@dataclass(frozen=True)
class Cmd:
    at_ms: int
    taken: bool


@dataclass(frozen=True)
class Check:
    at_ms: int
    following: bool
    deadline_fault: bool


@dataclass(frozen=True)
class Engage:
    reason: str = "pedal"


@dataclass(frozen=True)
class Reset:
    pass


Step = Cmd | Check | Engage | Reset

SCENARIOS: dict[str, list[tuple[Step, bool]]] = {
    # (step, latched after it)
    "a command holds exactly to the deadline, then the safe state, reported until the next": [
        (Cmd(0, True), False),
        (Check(DEADLINE_MS, True, False), False),
        (Check(DEADLINE_MS + 1, False, True), False),
        (Check(DEADLINE_MS + 50, False, True), False),
        (Cmd(DEADLINE_MS + 60, True), False),
        (Check(DEADLINE_MS + 70, True, False), False),
    ],
    "renewed commands keep it going": [
        (Cmd(0, True), False),
        (Cmd(80, True), False),
        (Check(180, True, False), False),
        (Check(181, False, True), False),
    ],
    "e-stop: latched, refused, a repeat keeps it; the reset moves nothing by itself": [
        (Cmd(0, True), False),
        (Engage(), True),
        (Check(10, False, False), True),
        (Cmd(20, False), True),
        (Engage("again"), True),
        (Check(30, False, False), True),
        (Reset(), False),
        (Check(40, False, False), False),  # the command from before the e-stop is gone
        (Cmd(50, True), False),
        (Check(60, True, False), False),
    ],
    "the latch does not release with time": [
        (Engage(), True),
        (Check(60_000, False, False), True),
        (Cmd(60_001, False), True),
        (Check(60_002, False, False), True),
    ],
    "a reset with nothing latched changes nothing": [
        (Reset(), False),
        (Cmd(0, True), False),
        (Check(10, True, False), False),
    ],
    "an e-stop is not a deadline lapse": [
        (Cmd(0, True), False),
        (Engage(), True),
        (Check(500, False, False), True),
        (Reset(), False),
        (Check(600, False, False), False),
    ],
}


@pytest.mark.parametrize("driver", DRIVERS)
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_the_safety_contract(driver: str, scenario: str) -> None:
    d = DRIVERS[driver]()
    for index, (step, latched) in enumerate(SCENARIOS[scenario]):
        where = f"{driver}, step {index}: {step}"
        match step:
            case Cmd(at_ms, taken):
                assert d.command(at_ms * MS) is taken, where
            case Check(at_ms, following, deadline_fault):
                assert d.check(at_ms * MS) == (following, deadline_fault), where
            case Engage(reason):
                d.engage(reason)
            case Reset():
                d.reset()
        assert d.latched is latched, where


def test_the_linear_reset_waits_for_the_board() -> None:
    """The deliberate difference: the board's own latch must be released first."""
    d = Linear()
    d.engage("pedal")
    assert d.core.estop(False, "", 0, "console") == [p.Reset()]
    assert d.latched and not d.command(0)
    d.core.reply(p.Reset(), p.Nack(p.MsgType.RESET, p.ErrorCode.BAD_LENGTH))
    assert d.latched  # refused by the board: still latched
    d.reset()
    assert not d.latched and d.command(0)


@pytest.mark.parametrize("driver", ["linear", "arm"])
def test_a_repeated_engage_reports_the_latest_reason(driver: str) -> None:
    """Linear and arm name the latest e-stop in their fault (the supervisor keeps the first)."""
    d = DRIVERS[driver]()
    d.engage("pedal")
    d.engage("console button")
    if isinstance(d, Linear):
        faults = d.core.faults(0)
        message = faults[("linear-driver", LinearFault.ESTOP_LATCHED)].message
    else:
        assert isinstance(d, Arm)
        message = d.core.faults()[ArmFault.ESTOP_LATCHED].message
    assert "console button" in message and "pedal" not in message
