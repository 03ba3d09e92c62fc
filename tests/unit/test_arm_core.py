"""The arm driver's core: limits, deadline, waypoints, e-stop latch, faults (table-driven)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from bris.schemas.base import Header
from bris.schemas.messages import ArmMode, ArmState, ArmVelocityCommand, ArmWaypointGoal
from bris.services.arm_driver.backend import ArmReading, ControllerError, Pose
from bris.services.arm_driver.core import (
    ArmCore,
    ArmLimits,
    FaultCode,
    MoveTo,
    SetVelocity,
    Stop,
    Waypoint,
    diff_faults,
)
from bris.services.arm_driver.service import in_stamp_order

MS = 1_000_000
LIMITS = ArmLimits(
    max_speed_m_s=0.05,
    max_angular_speed_rad_s=0.3,
    workspace_min_m=(0.2, -0.3, 0.05),
    workspace_max_m=(0.7, 0.3, 0.6),
    lookahead_s=0.05,
)
WAYPOINTS = {"home": Waypoint(position_m=(0.45, 0.0, 0.40))}
CENTRE = (0.45, 0.0, 0.3)


def header() -> Header:
    return Header(source="test", seq=0, stamp_ns=0, mono_ns=0)


def velocity(
    v: tuple[float, float, float], w: tuple[float, float, float] = (0, 0, 0)
) -> ArmVelocityCommand:
    return ArmVelocityCommand(
        header=header(), linear_velocity_m_s=np.array(v), angular_velocity_rad_s=np.array(w)
    )


def goal(name: str, speed: float | None = None) -> ArmWaypointGoal:
    return ArmWaypointGoal(header=header(), waypoint=name, max_speed_m_s=speed)


def reading(
    at: tuple[float, float, float] = CENTRE,
    moving: bool = False,
    error: ControllerError | None = None,
) -> ArmReading:
    return ArmReading(pose=Pose.of(at), moving=moving, error=error)


def ready_core(at: tuple[float, float, float] = CENTRE) -> ArmCore:
    core = ArmCore(LIMITS, WAYPOINTS, command_deadline_s=0.1)
    core.link_up()
    assert core.tick(reading(at), 0) == []
    return core


@pytest.mark.parametrize(
    ("at", "v", "w", "sent_v", "sent_w", "limited"),
    [
        # inside, slow: passed through
        (CENTRE, (0.01, 0.0, -0.02), (0, 0, 0.1), (0.01, 0.0, -0.02), (0, 0, 0.1), False),
        # too fast: scaled to the speed cap, direction kept
        (CENTRE, (0.3, 0.4, 0.0), (0, 0, 0), (0.03, 0.04, 0.0), (0, 0, 0), False),
        # angular cap
        (CENTRE, (0, 0, 0), (0.0, 0.0, -3.0), (0, 0, 0), (0.0, 0.0, -0.3), False),
        # on the +x face pushing out: x zeroed, y kept
        ((0.699, 0.0, 0.3), (0.04, 0.01, 0.0), (0, 0, 0), (0.0, 0.01, 0.0), (0, 0, 0), True),
        # on the +x face moving back in: allowed
        ((0.699, 0.0, 0.3), (-0.04, 0.0, 0.0), (0, 0, 0), (-0.04, 0.0, 0.0), (0, 0, 0), False),
        # below the floor pushing down: z zeroed
        ((0.45, 0.0, 0.04), (0.0, 0.0, -0.01), (0, 0, 0), (0.0, 0.0, 0.0), (0, 0, 0), True),
    ],
)
def test_velocity_is_clamped_to_the_drivers_own_limits(
    *,
    at: tuple[float, float, float],
    v: tuple[float, float, float],
    w: tuple[float, float, float],
    sent_v: tuple[float, float, float],
    sent_w: tuple[float, float, float],
    limited: bool,
) -> None:
    core = ready_core(at)
    decision = core.velocity(velocity(v, w), 0)
    assert decision.accepted
    (action,) = decision.actions
    assert isinstance(action, SetVelocity)
    np.testing.assert_allclose(action.v_m_s, sent_v, atol=1e-12)
    np.testing.assert_allclose(action.w_rad_s, sent_w, atol=1e-12)
    assert (FaultCode.WORKSPACE_LIMIT in core.faults()) is limited
    assert core.mode is ArmMode.VELOCITY


def test_deadline_zeroes_the_velocity_and_reports_until_the_next_command() -> None:
    core = ready_core()
    core.velocity(velocity((0.02, 0.0, 0.0)), 0)
    assert core.tick(reading(moving=True), 100 * MS) == []  # exactly at the deadline: fresh
    assert core.tick(reading(moving=True), 101 * MS) == [SetVelocity((0, 0, 0), (0, 0, 0))]
    assert core.mode is ArmMode.IDLE
    assert FaultCode.COMMAND_DEADLINE in core.faults()
    assert core.tick(reading(), 150 * MS) == []  # stopped once, not every step
    core.velocity(velocity((0.02, 0.0, 0.0)), 200 * MS)
    assert FaultCode.COMMAND_DEADLINE not in core.faults()


def test_workspace_is_re_applied_as_the_arm_moves() -> None:
    core = ready_core((0.60, 0.0, 0.3))
    core.velocity(velocity((0.04, 0.0, 0.0)), 0)
    assert core.tick(reading((0.65, 0.0, 0.3)), 10 * MS) == []  # unchanged: nothing resent
    (action,) = core.tick(reading((0.699, 0.0, 0.3)), 20 * MS)
    assert action == SetVelocity((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


@pytest.mark.parametrize(
    ("name", "speed", "accepted", "sent_speed"),
    [
        ("home", None, True, 0.05),
        ("home", 0.01, True, 0.01),
        ("home", 1.0, True, 0.05),  # capped by the driver's limit
        ("nowhere", None, False, None),
    ],
)
def test_waypoints(
    name: str, speed: float | None, accepted: bool, sent_speed: float | None
) -> None:
    core = ready_core()
    decision = core.waypoint(goal(name, speed))
    assert decision.accepted is accepted
    if accepted:
        (action,) = decision.actions
        assert isinstance(action, MoveTo)
        assert action.pose.position_m == (0.45, 0.0, 0.40)
        assert action.max_speed_m_s == sent_speed
        assert core.state_fields()["waypoint"] == "home"
        assert core.mode is ArmMode.WAYPOINT
    else:
        assert "unknown waypoint" in decision.reason
        assert FaultCode.COMMAND_REFUSED in core.faults()


def test_waypoint_arrival_and_no_deadline_while_moving() -> None:
    core = ready_core()
    core.waypoint(goal("home"))
    assert core.tick(reading((0.45, 0.0, 0.35), moving=True), 5_000 * MS) == []
    assert core.mode is ArmMode.WAYPOINT  # long moves carry their own end point
    core.tick(reading((0.45, 0.0, 0.3995), moving=False), 6_000 * MS)
    assert core.mode is ArmMode.IDLE
    assert core.state_fields()["waypoint"] is None


def test_at_waypoint_is_set_on_arrival_and_cleared_when_the_arm_moves_away() -> None:
    two = {**WAYPOINTS, "approach": Waypoint(position_m=(0.50, 0.0, 0.25))}
    core = ArmCore(LIMITS, two, command_deadline_s=0.1, arrive_tolerance_m=0.002)
    core.link_up()
    core.tick(reading(CENTRE), 0)
    assert core.state_fields()["at_waypoint"] is None  # between the two
    core.waypoint(goal("home"))
    core.tick(reading((0.45, 0.0, 0.35), moving=True), 10 * MS)
    assert core.state_fields()["at_waypoint"] is None  # on its way
    core.tick(reading((0.45, 0.0, 0.399), moving=True), 20 * MS)
    assert core.state_fields()["at_waypoint"] is None  # there, but not stopped yet
    core.tick(reading((0.45, 0.0, 0.3985)), 30 * MS)  # 1.5 mm off, stopped: arrived
    fields = core.state_fields()
    assert fields["at_waypoint"] == "home" and fields["waypoint"] is None
    assert ArmState(header=header(), **fields).at_waypoint == "home"  # a valid message
    # teleop's zero velocities while the stick rests keep it there
    core.velocity(velocity((0.0, 0.0, 0.0)), 40 * MS)
    core.tick(reading((0.45, 0.0, 0.3985)), 50 * MS)
    assert core.state_fields()["at_waypoint"] == "home"
    # a twist sent: cleared at once, before the reading shows the arm moving
    core.velocity(velocity((0.01, 0.0, 0.0)), 60 * MS)
    assert core.state_fields()["at_waypoint"] is None
    core.tick(reading((0.4505, 0.0, 0.3985), moving=True), 70 * MS)
    assert core.state_fields()["at_waypoint"] is None
    # the deadline stops it beyond the tolerance: at none
    core.tick(reading((0.46, 0.0, 0.3985)), 300 * MS)
    assert core.mode is ArmMode.IDLE
    assert core.state_fields()["at_waypoint"] is None
    # a move to the other waypoint: not "home" while it starts, "approach" once there
    core.tick(reading((0.45, 0.0, 0.40)), 310 * MS)
    assert core.state_fields()["at_waypoint"] == "home"
    core.waypoint(goal("approach"))
    assert core.state_fields()["at_waypoint"] is None  # the move is under way
    core.tick(reading((0.50, 0.0, 0.25)), 400 * MS)
    assert core.state_fields()["at_waypoint"] == "approach"
    # a controller error or a lost link: at none
    core.tick(reading((0.50, 0.0, 0.25), error=ControllerError(1, "x")), 410 * MS)
    assert core.state_fields()["at_waypoint"] is None
    core.tick(reading((0.50, 0.0, 0.25)), 420 * MS)
    assert core.state_fields()["at_waypoint"] == "approach"
    core.link_down()
    assert core.state_fields()["at_waypoint"] is None


def test_at_waypoint_uses_the_configured_tolerance_and_needs_the_arm_stopped() -> None:
    core = ArmCore(LIMITS, WAYPOINTS, command_deadline_s=0.1, arrive_tolerance_m=0.002)
    core.link_up()
    core.tick(reading((0.45, 0.0, 0.4025)), 0)
    assert core.state_fields()["at_waypoint"] is None  # 2.5 mm off
    core.tick(reading((0.45, 0.0, 0.4015)), 10 * MS)
    assert core.state_fields()["at_waypoint"] == "home"
    core.tick(reading((0.45, 0.0, 0.4015), moving=True), 20 * MS)  # pushed, say: not stopped
    assert core.mode is ArmMode.IDLE and core.state_fields()["at_waypoint"] is None


def test_estop_stops_latches_and_resets_without_moving() -> None:
    core = ready_core()
    core.velocity(velocity((0.02, 0.0, 0.0)), 0)
    assert core.estop(True, "test") == [Stop()]
    assert core.mode is ArmMode.IDLE
    for decision in (core.velocity(velocity((0.01, 0, 0)), 1), core.waypoint(goal("home"))):
        assert not decision.accepted and decision.reason == "e-stop latched"
        assert decision.actions == ()
    assert FaultCode.ESTOP_LATCHED in core.faults()
    assert core.estop(False, "reset") == []  # the reset moves nothing
    assert FaultCode.ESTOP_LATCHED not in core.faults()
    assert core.velocity(velocity((0.01, 0, 0)), 2).accepted


def test_controller_error_stops_refuses_and_recovers_to_idle() -> None:
    core = ready_core()
    core.velocity(velocity((0.02, 0.0, 0.0)), 0)
    error = ControllerError(31, "collision")
    assert core.tick(reading(error=error), 10 * MS) == [Stop()]
    assert core.state_fields()["mode"] is ArmMode.FAULT
    assert core.faults()[FaultCode.CONTROLLER_ERROR].message == "collision"
    assert not core.velocity(velocity((0.01, 0, 0)), 20 * MS).accepted
    assert core.tick(reading(), 30 * MS) == []
    assert core.mode is ArmMode.IDLE  # nothing resumes by itself
    assert FaultCode.CONTROLLER_ERROR not in core.faults()


def test_disconnected_refuses_and_reports() -> None:
    core = ArmCore(LIMITS, WAYPOINTS, command_deadline_s=0.1)
    assert not core.velocity(velocity((0.01, 0, 0)), 0).accepted
    assert FaultCode.DISCONNECTED in core.faults()
    assert core.state_fields()["mode"] is ArmMode.FAULT


def test_waypoint_outside_the_workspace_is_a_config_error() -> None:
    with pytest.raises(ValueError, match="outside"):
        ArmCore(LIMITS, {"far": Waypoint(position_m=(2.0, 0.0, 0.3))}, command_deadline_s=0.1)
    with pytest.raises(ValueError, match="unit quaternion"):
        Waypoint(position_m=(0.4, 0.0, 0.3), orientation_xyzw=(0.0, 0.0, 0.0, 2.0))


def test_diff_faults() -> None:
    core = ready_core()
    before = core.faults()
    core.estop(True, "x")
    changes = diff_faults(before, core.faults())
    assert [(c.condition.code, c.active) for c in changes] == [(FaultCode.ESTOP_LATCHED, True)]
    after = core.faults()
    core.estop(False, "y")
    changes = diff_faults(after, core.faults())
    assert [(c.condition.code, c.active) for c in changes] == [(FaultCode.ESTOP_LATCHED, False)]


def test_a_zero_twist_sent_before_a_waypoint_does_not_pre_empt_its_move() -> None:
    """One driver step can hold teleop's last zero twist (sent before the press) and the
    waypoint goal: in the supervisor's order, the move stands; a twist after it takes over."""

    def stamped(message: Any, stamp_ns: int) -> Any:
        return message.model_copy(
            update={"header": header().model_copy(update={"stamp_ns": stamp_ns})}
        )

    move = stamped(goal("home"), 200)
    before, after = stamped(velocity((0, 0, 0)), 100), stamped(velocity((0, 0, 0)), 300)
    assert in_stamp_order([move], before) == [before, move]
    assert in_stamp_order([move], after) == [move, after]
    assert in_stamp_order([], None) == []
    for late, target in ((before, "home"), (after, None)):
        core = ready_core()
        for message in in_stamp_order([move], late):
            if isinstance(message, ArmWaypointGoal):
                core.waypoint(message)
            else:
                core.velocity(message, 0)
        assert core.target == target  # the move stands; a later twist took over
