"""The arm driver as a real process (``bris run arm-driver``, simulator backend).

This process plays the supervisor: it publishes approved velocities, waypoint goals and
e-stops on the launcher's bus and watches the driver's ArmState and Faults. Every wait is
on a condition with a deadline.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.shared.bus import Publisher, QueueReader
from bris.shared.launch import Launcher
from tests.bus_wait import wait_until

pytestmark = pytest.mark.service

SETTINGS = [
    "command_deadline_s=0.1",
    "limits.max_speed_m_s=0.2",
    "sim.max_accel_m_s2=2.0",
    "fault_repeat_s=0.3",
]
APPROACH = np.array([0.50, 0.0, 0.25])  # the default "approach" waypoint


@dataclass
class Arm:
    velocity: Publisher[m.ArmVelocityCommand]
    waypoint: Publisher[m.ArmWaypointGoal]
    estop: Publisher[m.EStop]
    state_queue: QueueReader[m.ArmState]
    fault_queue: QueueReader[m.Fault]
    states: list[m.ArmState] = field(default_factory=list)
    faults: list[m.Fault] = field(default_factory=list)

    def state(self) -> m.ArmState | None:
        self.states += self.state_queue.drain()
        return self.states[-1] if self.states else None

    def wait_state(self, condition: Callable[[m.ArmState], bool], what: str) -> m.ArmState:
        def met() -> bool:
            state = self.state()
            return state is not None and condition(state)

        wait_until(met, what, timeout_s=5.0)
        state = self.state()
        assert state is not None
        return state

    def later(self, steps: int = 10) -> m.ArmState:
        """A state ``steps`` loop periods after the newest one seen now."""
        self.state()
        seen = len(self.states)
        return self.wait_state(lambda s: len(self.states) >= seen + steps, f"{steps} more states")

    def mark(self) -> int:
        self.faults += self.fault_queue.drain()
        return len(self.faults)

    def wait_fault(self, code: str, active: bool, after: int) -> None:
        def seen() -> bool:
            self.faults += self.fault_queue.drain()
            return any(
                f.code == code and f.active is active and f.component == "arm-driver"
                for f in self.faults[after:]
            )

        wait_until(seen, f"Fault {code} active={active}", timeout_s=5.0)

    def send_velocity(self, v: tuple[float, float, float]) -> None:
        self.velocity.send(linear_velocity_m_s=np.array(v), angular_velocity_rad_s=np.zeros(3))

    def drive(self, v: tuple[float, float, float], until: Callable[[m.ArmState], bool]) -> None:
        """Renew an approved velocity at 50 Hz until the state meets ``until``."""

        def renewed() -> bool:
            self.send_velocity(v)
            state = self.state()
            return state is not None and until(state)

        wait_until(renewed, f"the arm to move at {v}", timeout_s=5.0, poll_s=0.02)


def test_velocity_deadline_waypoint_and_estop(launcher: Launcher) -> None:
    bus = launcher.bus
    arm = Arm(
        velocity=bus.publisher(Topics.ARM_VELOCITY_APPROVED),
        waypoint=bus.publisher(Topics.ARM_WAYPOINT_APPROVED),
        estop=launcher.role_bus("console").publisher(Topics.ESTOP),
        state_queue=bus.queue(Topics.ARM_STATE, maxlen=10_000),
        fault_queue=bus.queue(Topics.FAULT, maxlen=10_000),
    )
    launcher.start("arm-driver", SETTINGS)
    launcher.wait_alive(["arm-driver"])
    wait_until(
        lambda: all(p.has_subscribers() for p in (arm.velocity, arm.waypoint, arm.estop)),
        "the driver's subscriptions",
    )
    start = arm.wait_state(lambda s: s.mode is m.ArmMode.IDLE and s.fault is None, "connected")
    x0 = float(start.position_m[0])

    # A fresh approved velocity moves the arm.
    arm.drive((0.05, 0.0, 0.0), lambda s: s.position_m[0] > x0 + 0.01)
    assert arm.state() is not None and arm.states[-1].mode is m.ArmMode.VELOCITY

    # No fresh command within the deadline: zero velocity, reported.
    mark = arm.mark()
    stopped = arm.wait_state(
        lambda s: s.mode is m.ArmMode.IDLE and not np.any(s.linear_velocity_m_s),
        "the deadline stop",
    )
    arm.wait_fault("command_deadline", True, mark)
    x_stop = float(stopped.position_m[0])
    settled = arm.later()
    assert float(settled.position_m[0]) == pytest.approx(x_stop, abs=1e-9)

    # A named waypoint is reached.
    arm.waypoint.send(waypoint="approach", max_speed_m_s=0.2)
    arm.wait_state(lambda s: s.waypoint == "approach", "moving to the waypoint")
    reached = arm.wait_state(
        lambda s: s.mode is m.ArmMode.IDLE and s.waypoint is None, "the waypoint reached"
    )
    np.testing.assert_allclose(reached.position_m, APPROACH, atol=1e-3)

    # E-stop: stops, latches (commands refused, the arm stays), reset lets it move again.
    mark = arm.mark()
    arm.estop.send(engaged=True, reason="test", operator="tester")
    arm.wait_fault("estop_latched", True, mark)
    held = arm.state()
    assert held is not None
    for _ in range(10):
        arm.send_velocity((0.05, 0.0, 0.0))
    arm.wait_fault("command_refused", True, mark)
    latest = arm.later()
    np.testing.assert_allclose(latest.position_m, held.position_m, atol=1e-9)
    assert latest.mode is m.ArmMode.IDLE

    mark = arm.mark()
    arm.estop.send(engaged=False, reason="reset", operator="tester")
    arm.wait_fault("estop_latched", False, mark)
    x1 = float(arm.wait_state(lambda s: True, "after reset").position_m[0])
    arm.drive((-0.05, 0.0, 0.0), lambda s: s.position_m[0] < x1 - 0.005)
    assert launcher.stop("arm-driver") == 0
