"""The linear driver's pure core, table-driven: command validation and clamping in metres,
the command deadline, the e-stop latch, status → state, fault conditions and their diffing;
and its protocol client (``serial_io``) against the emulated board through a fake port."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import pytest
import serial
from pydantic import ValidationError

from bris.schemas import messages as m
from bris.schemas.base import Header
from bris.services.linear_driver.core import (
    AXES,
    Activity,
    AxisSettings,
    BoardMismatchError,
    CoreSettings,
    EtAdvanceSettings,
    FaultChange,
    FaultCode,
    FaultCondition,
    FobInsertionSettings,
    LinearCore,
    axis_state,
    diff_faults,
)
from bris.services.linear_driver.serial_io import (
    PortLostError,
    ProtocolMismatchError,
    StepperLink,
    UnresponsiveError,
)
from bris.services.sim.wire.stepper_board import BoardConfig, StepperBoard
from bris.shared.wire import stepper as p

A = p.AxisFlag
FOB, ET = m.AxisId.FOB_INSERTION, m.AxisId.ET_ADVANCE
HOMED = A.HOMED
MS = 1_000_000  # ns
#: the default caps: 20 mm/s, homing 5 mm/s; soft limits [0, 0.28] and [0, 0.30] m.
CAP_UM_S = 20_000
HOMING_UM_S = 5_000
NO_FLAGS = p.BoardFlag(0)


def header(seq: int = 0) -> Header:
    return Header(source="test", seq=seq, stamp_ns=1, mono_ns=1)


def cmd(
    axis: m.AxisId,
    mode: m.AxisMode,
    position_m: float | None = None,
    velocity_m_s: float | None = None,
) -> m.LinearAxisCommand:
    return m.LinearAxisCommand(
        header=header(), axis=axis, mode=mode, position_m=position_m, velocity_m_s=velocity_m_s
    )


def axis_status(
    position_um: int = 100_000,
    flags: p.AxisFlag = HOMED,
    fault: p.Fault = p.Fault.NONE,
    velocity_um_s: int = 0,
) -> p.AxisStatus:
    return p.AxisStatus(position_um, velocity_um_s, flags, fault)


def status(
    fob: p.AxisStatus | None = None,
    et: p.AxisStatus | None = None,
    *,
    board_flags: p.BoardFlag = NO_FLAGS,
    uptime_ms: int = 1000,
    crc: int = 0,
    dropped: int = 0,
) -> p.Status:
    return p.Status(
        uptime_ms, board_flags, crc, dropped, (fob or axis_status(), et or axis_status())
    )


def hello_info() -> p.HelloInfo:
    return StepperBoard().hello_info()


def connected(fob: p.AxisStatus | None = None, et: p.AxisStatus | None = None) -> LinearCore:
    """A core with a session up and the board's first status in."""
    core = LinearCore()
    core.begin_session(hello_info())
    assert core.status(status(fob, et), 0) is None
    core.session_ready()
    return core


# ----------------------------------------------------------------------------- settings


@pytest.mark.parametrize(
    ("fields", "ok"),
    [
        ({}, True),
        ({"min_m": 0.01, "max_m": 0.02}, True),
        ({"min_m": 0.02, "max_m": 0.02}, False),
        ({"min_m": -0.01}, False),
        ({"max_speed_m_s": 0.0}, False),
        ({"homing_speed_m_s": 0.011}, False),  # above the protocol's homing cap
        ({"max_m": float("inf")}, False),
        ({"max_m": 5000.0}, False),  # beyond the wire's i32 micrometres
    ],
)
def test_axis_settings_are_checked(fields: dict[str, float], ok: bool) -> None:
    if ok:
        FobInsertionSettings(**fields)
    else:
        with pytest.raises(ValidationError):
            FobInsertionSettings(**fields)


def test_every_axis_field_has_a_default_so_one_may_be_overridden() -> None:
    assert FobInsertionSettings(homing_speed_m_s=0.01).max_m == 0.28
    assert EtAdvanceSettings().max_m == m.ET_AXIS_MAX_M == 0.30
    with pytest.raises(ValidationError):
        AxisSettings()  # type: ignore[call-arg]


# ----------------------------------------------------------------------------- commands

V, P, H, S = m.AxisMode.VELOCITY, m.AxisMode.POSITION, m.AxisMode.HOME, m.AxisMode.STOP
APPROVED, CLAMPED, REFUSED = m.Verdict.APPROVED, m.Verdict.CLAMPED, m.Verdict.REFUSED
AT_MAX = axis_status(280_000, HOMED | A.AT_SOFT_LIMIT)
AT_MIN = axis_status(0, HOMED | A.AT_SOFT_LIMIT)
UNHOMED = axis_status(0, A(0))
MOVING = axis_status(5_000, HOMED | A.MOVING, velocity_um_s=3_000)
HOMING = axis_status(5_000, A.HOMING | A.MOVING)
STALLED = axis_status(5_000, A(0), p.Fault.STALL)


@dataclass(frozen=True)
class CommandCase:
    name: str
    command: m.LinearAxisCommand
    verdict: m.Verdict
    #: requests sent for the command itself.
    requests: tuple[p.Request, ...] = ()
    #: what the next tick() sends (velocity renewals).
    tick: tuple[p.Request, ...] = ()
    fob: p.AxisStatus | None = None
    et: p.AxisStatus | None = None
    reason: str = ""


COMMAND_CASES = [
    CommandCase(
        "velocity inside the cap",
        cmd(FOB, V, velocity_m_s=0.005),
        APPROVED,
        tick=(p.SetVelocity(0, 5_000),),
    ),
    CommandCase(
        "velocity above the cap is clamped",
        cmd(FOB, V, velocity_m_s=0.05),
        CLAMPED,
        tick=(p.SetVelocity(0, CAP_UM_S),),
        reason="clamped",
    ),
    CommandCase(
        "negative velocity above the cap is clamped",
        cmd(ET, V, velocity_m_s=-1.0),
        CLAMPED,
        tick=(p.SetVelocity(1, -CAP_UM_S),),
    ),
    CommandCase(
        "velocity out through the max limit is held at 0",
        cmd(FOB, V, velocity_m_s=0.001),
        CLAMPED,
        tick=(p.SetVelocity(0, 0),),
        fob=AT_MAX,
        reason="soft limit",
    ),
    CommandCase(
        "velocity back from the max limit",
        cmd(FOB, V, velocity_m_s=-0.001),
        APPROVED,
        tick=(p.SetVelocity(0, -1_000),),
        fob=AT_MAX,
    ),
    CommandCase(
        "velocity out through the min limit is held at 0",
        cmd(FOB, V, velocity_m_s=-0.001),
        CLAMPED,
        tick=(p.SetVelocity(0, 0),),
        fob=AT_MIN,
    ),
    CommandCase(
        "velocity of an axis not homed",
        cmd(FOB, V, velocity_m_s=0.001),
        REFUSED,
        fob=UNHOMED,
        reason="not homed",
    ),
    CommandCase(
        "velocity while homing (not homed until done)",
        cmd(ET, V, velocity_m_s=0.001),
        REFUSED,
        et=HOMING,
        reason="not homed",
    ),
    CommandCase(
        "velocity of a faulted axis",
        cmd(FOB, V, velocity_m_s=0.001),
        REFUSED,
        fob=STALLED,
        reason="STALL",
    ),
    CommandCase(
        "position inside the limits, at the cap",
        cmd(FOB, P, position_m=0.1),
        APPROVED,
        (p.MoveAbs(0, 100_000, CAP_UM_S),),
    ),
    CommandCase(
        "position exactly on the max limit",
        cmd(ET, P, position_m=0.30),
        APPROVED,
        (p.MoveAbs(1, 300_000, CAP_UM_S),),
    ),
    CommandCase(
        "position beyond the max limit",
        cmd(ET, P, position_m=0.3001),
        REFUSED,
        reason="soft limits",
    ),
    CommandCase("position below the min limit", cmd(FOB, P, position_m=-0.001), REFUSED),
    CommandCase("position far off the wire's range", cmd(FOB, P, position_m=1e12), REFUSED),
    CommandCase(
        "position with a speed limit",
        cmd(FOB, P, position_m=0.05, velocity_m_s=0.004),
        APPROVED,
        (p.MoveAbs(0, 50_000, 4_000),),
    ),
    CommandCase(
        "position with a speed limit above the cap",
        cmd(FOB, P, position_m=0.05, velocity_m_s=0.5),
        CLAMPED,
        (p.MoveAbs(0, 50_000, CAP_UM_S),),
    ),
    CommandCase(
        "position with a zero speed limit",
        cmd(FOB, P, position_m=0.05, velocity_m_s=0.0),
        REFUSED,
        reason="positive",
    ),
    CommandCase(
        "position of an axis not homed", cmd(FOB, P, position_m=0.05), REFUSED, fob=UNHOMED
    ),
    CommandCase(
        "home an axis not homed",
        cmd(FOB, H),
        APPROVED,
        (p.Home(0, -1, HOMING_UM_S, 0),),
        fob=UNHOMED,
    ),
    CommandCase(
        "home slower than the homing cap",
        cmd(ET, H, velocity_m_s=0.002),
        APPROVED,
        (p.Home(1, -1, 2_000, 0),),
    ),
    CommandCase(
        "home faster than the homing cap is clamped",
        cmd(ET, H, velocity_m_s=0.01),
        CLAMPED,
        (p.Home(1, -1, HOMING_UM_S, 0),),
    ),
    CommandCase("home a moving axis", cmd(FOB, H), REFUSED, fob=MOVING, reason="moving"),
    CommandCase(
        "home a faulted axis: RESET first",
        cmd(FOB, H),
        APPROVED,
        (p.Reset(), p.Home(0, -1, HOMING_UM_S, 0)),
        fob=STALLED,
    ),
    CommandCase("stop", cmd(FOB, S), APPROVED, (p.Stop(0),), fob=MOVING),
    CommandCase("stop ET", cmd(ET, S), APPROVED, (p.Stop(1),)),
]


@pytest.mark.parametrize("case", COMMAND_CASES, ids=lambda c: c.name)
def test_commands_are_checked_and_clamped(case: CommandCase) -> None:
    core = connected(case.fob, case.et)
    decision = core.command(case.command, 0)
    assert decision.verdict is case.verdict, decision
    assert decision.requests == case.requests
    assert case.reason in decision.reason
    assert tuple(core.tick(MS)) == case.tick
    refused = (core.axis(case.command.axis).component, FaultCode.COMMAND_REFUSED.value)
    assert (refused in core.faults(MS)) is (case.verdict is REFUSED)


@pytest.mark.parametrize(
    ("latched", "connected_", "command", "verdict"),
    [
        (True, True, cmd(FOB, V, velocity_m_s=0.001), REFUSED),
        (True, True, cmd(FOB, P, position_m=0.01), REFUSED),
        (True, True, cmd(FOB, H), REFUSED),
        (True, True, cmd(FOB, S), APPROVED),  # STOP is always accepted
        (False, False, cmd(FOB, V, velocity_m_s=0.001), REFUSED),
        (False, False, cmd(FOB, S), REFUSED),  # nothing to send it to
    ],
)
def test_estop_and_link_state_gate_commands(
    latched: bool, connected_: bool, command: m.LinearAxisCommand, verdict: m.Verdict
) -> None:
    core = connected()
    if latched:
        core.estop(True, "test", 0)
    if not connected_:
        core.link_down(FaultCode.PORT_LOST, "gone")
    assert core.command(command, 0).verdict is verdict


def test_motion_is_refused_from_the_homing_ack_on() -> None:
    core = connected()  # the board still reports HOMED from before the HOME
    core.reply(p.Home(1, -1, 5000, 0), p.Ack(p.MsgType.HOME))
    decision = core.command(cmd(ET, V, velocity_m_s=0.001), 0)
    assert decision.verdict is REFUSED and "homing" in decision.reason


def test_a_refusal_clears_with_the_next_accepted_command() -> None:
    core = connected()
    core.command(cmd(FOB, P, position_m=1.0), 0)
    key = (core.axis(FOB).component, FaultCode.COMMAND_REFUSED.value)
    assert "soft limits" in core.faults(0)[key].message
    core.command(cmd(FOB, P, position_m=0.1), 0)
    assert key not in core.faults(0)


# ----------------------------------------------------------------------------- board replies


@pytest.mark.parametrize(
    ("request_", "reply", "activity", "refused"),
    [
        (p.Home(0, -1, 5000, 0), p.Ack(p.MsgType.HOME), Activity.HOMING, False),
        (p.MoveAbs(0, 1000, 1000), p.Ack(p.MsgType.MOVE_ABS), Activity.POSITION, False),
        (
            p.MoveAbs(0, 1000, 1000),
            p.Nack(p.MsgType.MOVE_ABS, p.ErrorCode.SOFT_LIMIT, 0),
            Activity.IDLE,
            True,
        ),
        (p.Home(0, -1, 5000, 0), p.Nack(p.MsgType.HOME, p.ErrorCode.BUSY, 0), Activity.IDLE, True),
    ],
)
def test_motion_is_followed_from_the_boards_ack(
    request_: p.Request, reply: p.BoardMessage, activity: Activity, refused: bool
) -> None:
    core = connected()
    core.reply(request_, reply)
    assert core.activity(FOB) is activity
    key = (core.axis(FOB).component, FaultCode.COMMAND_REFUSED.value)
    assert (key in core.faults(0)) is refused


def test_a_velocity_the_board_finds_at_its_limit_is_held_not_refused() -> None:
    core = connected()
    core.command(cmd(FOB, V, velocity_m_s=0.002), 0)
    (renewal,) = core.tick(MS)
    core.reply(renewal, p.Nack(p.MsgType.SET_VELOCITY, p.ErrorCode.SOFT_LIMIT, 0))
    assert core.activity(FOB) is Activity.VELOCITY
    assert core.tick(2 * MS) == [p.SetVelocity(0, 0)]
    core.reply(renewal, p.Nack(p.MsgType.SET_VELOCITY, p.ErrorCode.FAULT, 0))
    assert core.activity(FOB) is Activity.IDLE
    assert core.tick(3 * MS) == []


@pytest.mark.parametrize(
    ("activity_request", "reports", "final"),
    [
        # homing: followed while the board says HOMING, idle once it is done
        (p.Home(0, -1, 5000, 0), [axis_status(10, A.HOMING | A.MOVING)], Activity.HOMING),
        (p.Home(0, -1, 5000, 0), [axis_status(0, A.HOMING), axis_status(0, HOMED)], Activity.IDLE),
        # a position move: idle when it arrives, or when the board halts it
        (p.MoveAbs(0, 9000, 0), [axis_status(100, HOMED | A.MOVING)], Activity.POSITION),
        (p.MoveAbs(0, 9000, 0), [axis_status(9000, HOMED)], Activity.IDLE),
        (p.MoveAbs(0, 9000, 0), [STALLED], Activity.IDLE),
        (p.MoveAbs(0, 9000, 0), [axis_status(100, A.MOVING)], Activity.IDLE),  # lost homing
    ],
)
def test_the_driver_follows_the_boards_report(
    activity_request: p.Request, reports: list[p.AxisStatus], final: Activity
) -> None:
    core = connected()
    core.reply(activity_request, p.Ack(activity_request.TYPE))
    for report in reports:
        core.status(status(report), 0)
    assert core.activity(FOB) is final


# ----------------------------------------------------------------------------- deadline

DEADLINE_MS = 100  # the default command_deadline_s


@pytest.mark.parametrize(
    ("commands_ms", "tick_ms", "expected"),
    [
        ([0], 50, [p.SetVelocity(0, 5000)]),
        ([0], DEADLINE_MS, [p.SetVelocity(0, 5000)]),  # on the deadline: still fresh
        ([0], DEADLINE_MS + 1, [p.Stop(0)]),
        ([0, 80], 150, [p.SetVelocity(0, 5000)]),  # renewed by a fresh command
        ([0, 80], 181, [p.Stop(0)]),
    ],
)
def test_a_stale_velocity_command_stops_the_axis(
    commands_ms: list[int], tick_ms: int, expected: list[p.Request]
) -> None:
    core = connected()
    for t in commands_ms:
        core.command(cmd(FOB, V, velocity_m_s=0.005), t * MS)
    assert core.tick(tick_ms * MS) == expected
    deadline = (core.axis(FOB).component, FaultCode.COMMAND_DEADLINE.value)
    stopped = expected == [p.Stop(0)]
    assert (deadline in core.faults(tick_ms * MS)) is stopped
    if stopped:
        assert core.activity(FOB) is Activity.IDLE
        assert core.tick((tick_ms + 10) * MS) == []  # one STOP, then nothing
        core.command(cmd(FOB, V, velocity_m_s=0.001), (tick_ms + 20) * MS)
        assert deadline not in core.faults((tick_ms + 20) * MS)


def test_position_moves_have_no_deadline() -> None:
    core = connected()
    decision = core.command(cmd(FOB, P, position_m=0.2), 0)
    core.reply(decision.requests[0], p.Ack(p.MsgType.MOVE_ABS))
    assert core.tick(10_000 * MS) == []
    assert core.activity(FOB) is Activity.POSITION


def test_each_axis_has_its_own_deadline() -> None:
    core = connected()
    core.command(cmd(FOB, V, velocity_m_s=0.001), 0)
    core.command(cmd(ET, V, velocity_m_s=-0.002), 60 * MS)
    assert core.tick(120 * MS) == [p.Stop(0), p.SetVelocity(1, -2000)]
    assert core.tick(161 * MS) == [p.Stop(1)]


def test_a_lost_link_drops_every_command_and_nothing_resumes() -> None:
    core = connected()
    core.command(cmd(FOB, V, velocity_m_s=0.005), 0)
    core.link_down(FaultCode.BOARD_UNRESPONSIVE, "no reply")
    assert core.activity(FOB) is Activity.IDLE
    assert core.tick(MS) == []
    halt, _ = core.begin_session(hello_info())
    assert halt == [p.Stop(p.ALL_AXES)]
    core.status(status(), 2 * MS)
    core.session_ready()
    assert core.tick(3 * MS) == []  # the old velocity is gone
    assert core.activity(FOB) is Activity.IDLE


# ----------------------------------------------------------------------------- e-stop

ESTOP_ACK = p.Ack(p.MsgType.ESTOP)
RESET_ACK = p.Ack(p.MsgType.RESET)
LATCHED = p.BoardFlag.ESTOP_LATCHED

EStopStep = Callable[[LinearCore], list[p.Request]]


def engage(core: LinearCore) -> list[p.Request]:
    return core.estop(True, "operator B", 0)


def release(core: LinearCore) -> list[p.Request]:
    return core.estop(False, "", 0)


def ack(request: p.Request, reply: p.BoardMessage) -> EStopStep:
    def step(core: LinearCore) -> list[p.Request]:
        core.reply(request, reply)
        return []

    return step


def board(flags: p.BoardFlag, now_ms: int = 0) -> EStopStep:
    def step(core: LinearCore) -> list[p.Request]:
        core.status(status(board_flags=flags, uptime_ms=1000 + now_ms), now_ms * MS)
        return []

    return step


def tick(now_ms: int) -> EStopStep:
    return lambda core: core.tick(now_ms * MS)


def link_down(core: LinearCore) -> list[p.Request]:
    core.link_down(FaultCode.PORT_LOST, "gone")
    return []


def new_session(core: LinearCore) -> list[p.Request]:
    halt, _ = core.begin_session(hello_info())
    core.status(status(board_flags=LATCHED if core.estop_latched else p.BoardFlag(0)), 0)
    core.session_ready()
    return halt


ESTOP_CASES: list[tuple[str, list[tuple[EStopStep, list[p.Request], bool]]]] = [
    (
        "engage, then a reset the board acknowledges",
        [
            (engage, [p.Estop()], True),
            (ack(p.Estop(), ESTOP_ACK), [], True),
            (board(LATCHED), [], True),
            (release, [p.Reset()], True),  # latched until the board confirms
            (board(LATCHED), [], True),  # a frame from before the RESET: no re-latch
            (ack(p.Reset(), RESET_ACK), [], False),
            (board(p.BoardFlag(0)), [], False),
        ],
    ),
    (
        "a reset the board refuses leaves the latch",
        [
            (engage, [p.Estop()], True),
            (ack(p.Estop(), ESTOP_ACK), [], True),
            (release, [p.Reset()], True),
            (ack(p.Reset(), p.Nack(p.MsgType.RESET, p.ErrorCode.BAD_LENGTH)), [], True),
        ],
    ),
    (
        "a reset with nothing latched sends nothing",
        [(release, [], False)],
    ),
    (
        "a board that loses its latch gets ESTOP again, at most every 100 ms",
        [
            (engage, [p.Estop()], True),
            (ack(p.Estop(), ESTOP_ACK), [], True),
            (board(p.BoardFlag(0), 10), [], True),
            (tick(50), [], True),  # 50 ms after the last ESTOP
            (tick(100), [p.Estop()], True),
            (tick(300), [], True),  # once per loss
        ],
    ),
    (
        "a board latched by someone else latches the driver",
        [(board(LATCHED), [], True), (tick(10), [], True), (release, [p.Reset()], True)],
    ),
    (
        "engaged while the board is away: ESTOP with the next session's halt",
        [
            (link_down, [], False),
            (engage, [], True),
            (release, [], True),  # a reset the board cannot confirm is refused
            (new_session, [p.Stop(p.ALL_AXES), p.Estop()], True),
        ],
    ),
    (
        "the latch survives a lost link",
        [
            (engage, [p.Estop()], True),
            (link_down, [], True),
            (new_session, [p.Stop(p.ALL_AXES), p.Estop()], True),
        ],
    ),
]


@pytest.mark.parametrize(("name", "steps"), ESTOP_CASES, ids=[c[0] for c in ESTOP_CASES])
def test_the_estop_latch(name: str, steps: list[tuple[EStopStep, list[p.Request], bool]]) -> None:
    core = connected()
    for index, (action, requests, latched) in enumerate(steps):
        assert action(core) == requests, f"step {index}"
        assert core.estop_latched is latched, f"step {index}"
        key = ("linear-driver", FaultCode.ESTOP_LATCHED.value)
        assert (key in core.faults(0)) is latched


def test_engaging_drops_every_command() -> None:
    core = connected()
    core.command(cmd(FOB, V, velocity_m_s=0.005), 0)
    core.command(cmd(ET, V, velocity_m_s=0.005), 0)
    assert core.estop(True, "b", MS) == [p.Estop()]
    assert core.tick(2 * MS) == []


# ----------------------------------------------------------------------------- status → state


@pytest.mark.parametrize(
    ("report", "expected"),
    [
        (
            None,
            m.AxisState(position_m=0, velocity_m_s=0, homed=False, moving=False, at_limit=False),
        ),
        (
            axis_status(120_000, HOMED),
            m.AxisState(position_m=0.12, velocity_m_s=0, homed=True, moving=False, at_limit=False),
        ),
        (
            axis_status(35_000, HOMED | A.MOVING | A.VELOCITY_MODE, velocity_um_s=-1500),
            m.AxisState(
                position_m=0.035, velocity_m_s=-0.0015, homed=True, moving=True, at_limit=False
            ),
        ),
        (
            axis_status(280_000, HOMED | A.AT_SOFT_LIMIT),
            m.AxisState(position_m=0.28, velocity_m_s=0, homed=True, moving=False, at_limit=True),
        ),
        (
            axis_status(-2, A.MIN_SWITCH),
            m.AxisState(position_m=-2e-6, velocity_m_s=0, homed=False, moving=False, at_limit=True),
        ),
        (
            axis_status(5_000, A(0), p.Fault.HOMING_FAILED),
            m.AxisState(
                position_m=0.005,
                velocity_m_s=0,
                homed=False,
                moving=False,
                at_limit=False,
                fault="homing_failed",
            ),
        ),
    ],
)
def test_board_status_to_axis_state(report: p.AxisStatus | None, expected: m.AxisState) -> None:
    assert axis_state(report) == expected


def test_the_core_reports_each_axis_from_its_status() -> None:
    core = connected(axis_status(1000, HOMED), axis_status(2000, A(0)))
    states = core.axis_states()
    assert states[FOB].position_m == 0.001 and states[FOB].homed
    assert states[ET].position_m == 0.002 and not states[ET].homed


# ----------------------------------------------------------------------------- faults


def fc(code: FaultCode, message: str = "x", component: str = "linear-driver") -> FaultCondition:
    return FaultCondition(component, code, m.Severity.WARNING, message)


LOST, NOISE = fc(FaultCode.PORT_LOST), fc(FaultCode.LINE_ERRORS)
FOB_FAULT = fc(FaultCode.AXIS_FAULT, component="linear-driver/fob_insertion")
ET_FAULT = fc(FaultCode.AXIS_FAULT, component="linear-driver/et_advance")


@pytest.mark.parametrize(
    ("before", "after", "changes"),
    [
        ([], [], []),
        ([], [LOST], [FaultChange(LOST, True)]),
        ([LOST], [LOST], []),
        ([LOST], [], [FaultChange(LOST, False)]),
        (
            [LOST],
            [fc(FaultCode.PORT_LOST, "other")],
            [FaultChange(fc(FaultCode.PORT_LOST, "other"), True)],
        ),  # a changed message is raised again
        (
            [LOST],
            [NOISE],
            [FaultChange(NOISE, True), FaultChange(LOST, False)],
        ),
        (
            [fc(FaultCode.AXIS_FAULT, component="linear-driver/et_advance")],
            [fc(FaultCode.AXIS_FAULT, component="linear-driver/fob_insertion")],
            [
                FaultChange(
                    fc(FaultCode.AXIS_FAULT, component="linear-driver/fob_insertion"), True
                ),
                FaultChange(fc(FaultCode.AXIS_FAULT, component="linear-driver/et_advance"), False),
            ],
        ),
    ],
)
def test_fault_diffing(
    before: list[FaultCondition], after: list[FaultCondition], changes: list[FaultChange]
) -> None:
    assert diff_faults({c.key: c for c in before}, {c.key: c for c in after}) == changes


def codes(core: LinearCore, now_ms: int = 0) -> set[tuple[str, str]]:
    return {(component.rsplit("/", 1)[-1], code) for component, code in core.faults(now_ms * MS)}


@pytest.mark.parametrize(
    ("fob", "expected"),
    [
        (axis_status(1000, HOMED), set()),
        (STALLED, {("fob_insertion", "axis_fault")}),
        (axis_status(0, HOMED | A.MIN_SWITCH), {("fob_insertion", "limit_switch")}),
        (axis_status(0, A.MIN_SWITCH), set()),  # before homing a switch may well be active
        (axis_status(0, A.HOMING | A.MIN_SWITCH), set()),
    ],
)
def test_axis_fault_conditions(fob: p.AxisStatus, expected: set[tuple[str, str]]) -> None:
    assert codes(connected(fob)) == expected


def test_line_errors_are_held_for_a_while_after_the_last() -> None:
    core = connected()
    core.status(status(crc=0, dropped=0, uptime_ms=1001), 0)
    assert codes(core) == set()
    core.status(status(crc=1, uptime_ms=1002), 10 * MS)
    assert ("linear-driver", "line_errors") in codes(core, 10)
    assert ("linear-driver", "line_errors") in codes(core, 1000)
    assert codes(core, 1011) == set()
    core.host_line_errors(0, 1100 * MS)  # the host's baseline
    core.host_line_errors(3, 1200 * MS)
    assert ("linear-driver", "line_errors") in codes(core, 1200)


def test_the_first_status_of_a_session_is_the_baseline_of_the_boards_counters() -> None:
    core = LinearCore()
    core.begin_session(hello_info())
    core.status(status(crc=41, dropped=7), 0)
    core.session_ready()
    assert codes(core) == set()


# ----------------------------------------------------------------------------- session


def test_a_session_halts_then_programs_the_board() -> None:
    core = LinearCore(settings=CoreSettings(keepalive_ms=200, stream_rate_hz=100))
    halt, configure = core.begin_session(hello_info())
    assert halt == [p.Stop(p.ALL_AXES)]
    assert configure == [
        p.SetKeepalive(200),
        p.SetMotion(0, 20_000, 100_000),
        p.SetMotion(1, 20_000, 100_000),
        p.SetLimits(0, 0, 280_000),
        p.SetLimits(1, 0, 300_000),
        p.SetStream(100),
    ]
    assert not core.connected


def test_speeds_are_capped_by_the_boards_hardware() -> None:
    fast = FobInsertionSettings(max_speed_m_s=0.5, accel_m_s2=5.0)
    core = LinearCore({FOB: fast, ET: EtAdvanceSettings()})
    _, configure = core.begin_session(hello_info())  # caps 50 mm/s, 500 mm/s²
    assert p.SetMotion(0, 50_000, 500_000) in configure


SHORT_AXIS = BoardConfig().axes[0].model_copy(update={"travel_um": 200_000})


@pytest.mark.parametrize(
    ("board_config", "problem"),
    [
        (BoardConfig(axes=BoardConfig().axes[:1]), "1 axes"),
        (
            BoardConfig(
                axes=(BoardConfig().axes[0].model_copy(update={"travel_um": 200_000}),) * 2
            ),
            "beyond the board's travel",
        ),
    ],
)
def test_a_board_that_does_not_fit_is_refused(board_config: BoardConfig, problem: str) -> None:
    core = LinearCore()
    info = StepperBoard(board_config).hello_info()
    assert any(problem in text for text in core.check_board(info))
    with pytest.raises(BoardMismatchError, match=problem):
        core.begin_session(info)


@pytest.mark.parametrize(
    ("first_ms", "then_ms", "void"),
    [
        (1000, 1010, False),
        (1000, 1000, False),
        (5000, 10, True),  # restarted
        (2**32 - 5, 3, False),  # the board's clock wrapped after 49.7 days
    ],
)
def test_a_board_whose_uptime_goes_back_restarted(first_ms: int, then_ms: int, void: bool) -> None:
    core = LinearCore()
    core.begin_session(hello_info())
    assert core.status(status(uptime_ms=first_ms), 0) is None
    reason = core.status(status(uptime_ms=then_ms), MS)
    assert (reason is not None) is void


# ----------------------------------------------------------------------------- the link


@dataclass
class FakeTime:
    now_s: float = 100.0

    def __call__(self) -> float:
        return self.now_s


@dataclass
class BoardPort:
    """pyserial's surface that the link uses, in front of the pure board; time is fake.

    A read with nothing waiting lets ``timeout`` pass (the board ticks meanwhile), so a
    timed-out request costs no real time."""

    board: StepperBoard
    time: FakeTime
    timeout: float = 0.0
    corrupt_writes: int = 0
    fail: bool = False
    written: list[bytes] = field(default_factory=list)
    _buffer: bytearray = field(default_factory=bytearray)

    def _check(self) -> None:
        if self.fail:
            raise serial.SerialException("device disconnected")

    @property
    def in_waiting(self) -> int:
        self._check()
        return len(self._buffer)

    def read(self, size: int = 1) -> bytes:
        self._check()
        if not self._buffer:
            self.time.now_s += self.timeout
            self._buffer += self.board.tick(self.time.now_s)
        data = bytes(self._buffer[:size])
        del self._buffer[:size]
        return data

    def write(self, data: bytes) -> int:
        self._check()
        self.written.append(data)
        if self.corrupt_writes and len(data) > 4:
            self.corrupt_writes -= 1  # one bit of the CRC: still COBS, but a bad frame
            data = data[:-2] + bytes((data[-2] ^ (0x02 if data[-2] == 0x01 else 0x01),)) + data[-1:]
        self._buffer += self.board.feed(data, self.time.now_s)
        return len(data)

    def advance(self, seconds: float, step_s: float = 0.001) -> None:
        end = self.time.now_s + seconds
        while self.time.now_s < end:
            self.time.now_s = min(end, self.time.now_s + step_s)
            self._buffer += self.board.tick(self.time.now_s)

    def reset_input_buffer(self) -> None:
        self._buffer.clear()

    def close(self) -> None:
        pass


def open_link(
    board: StepperBoard | None = None, between: Callable[[], None] | None = None
) -> tuple[StepperLink, BoardPort]:
    clock = FakeTime()
    port = BoardPort(board or StepperBoard(), clock)

    def factory(path: str, **kwargs: object) -> BoardPort:
        timeout = kwargs["timeout"]
        assert isinstance(timeout, float)
        port.timeout = timeout
        return port

    link = StepperLink("/dev/fake", clock=clock, serial_factory=factory, between=between)
    link.open()
    return link, port


def test_the_link_opens_a_session_with_a_flush_and_numbers_requests() -> None:
    link, port = open_link()
    assert port.written == [b"\x00"]
    first = link.request(p.Hello())
    assert isinstance(first.reply, p.HelloInfo) and first.attempts == 1
    second = link.request(p.GetStatus())
    assert isinstance(second.reply, p.Status)
    assert [p.FrameDecoder().feed(w)[0].seq for w in port.written[1:]] == [1, 2]


def test_a_corrupted_reply_is_asked_again_and_the_duplicate_filter_saves_the_motion() -> None:
    link, port = open_link()
    link.request(p.Home(0, -1, 10_000, 0))
    port.advance(1.0)
    assert port.board.status().axes[0].flags & HOMED
    port.board.corrupt_next(1)
    exchange = link.request(p.MoveRel(0, 1000, 0))
    assert exchange.reply == p.Ack(p.MsgType.MOVE_REL) and exchange.attempts == 2
    assert link.stats.corrupt_frames == 1 and link.stats.retransmits == 1
    assert port.board.stats.duplicates == 1  # answered from the cache, not moved twice
    port.advance(1.0)
    assert port.board.status().axes[0].position_um == 1000


def test_a_request_damaged_on_the_way_is_nacked_and_sent_again() -> None:
    link, port = open_link()
    port.corrupt_writes = 1
    exchange = link.request(p.SetStream(0))
    assert exchange.reply == p.Ack(p.MsgType.SET_STREAM) and exchange.attempts == 2
    assert link.stats.crc_nacks == 1


def test_garbage_before_a_reply_costs_nothing_but_a_count() -> None:
    link, port = open_link()
    port.board.inject_garbage(b"GARBAGE\x13\x37")
    exchange = link.request(p.GetStatus())
    assert isinstance(exchange.reply, p.Status) and exchange.attempts == 1
    assert link.line_errors == 1


def test_a_hung_board_is_unresponsive_after_the_retries() -> None:
    link, port = open_link()
    port.board.set_hung(True)
    started = port.time.now_s
    with pytest.raises(UnresponsiveError, match="4 tries"):
        link.request(p.GetStatus())
    assert link.stats.timeouts == 4 and link.stats.retransmits == 3
    assert port.time.now_s - started == pytest.approx(4 * p.REPLY_TIMEOUT_S, abs=0.01)


def test_an_estop_goes_out_while_a_request_waits() -> None:
    calls: list[int] = []

    def between() -> None:
        calls.append(1)
        if len(calls) == 3:
            port.board.set_hung(False)
            link.send_unacked(p.Estop())

    link, port = open_link(between=between)
    port.board.set_hung(True)
    exchange = link.request(p.GetStatus())
    assert isinstance(exchange.reply, p.Status)
    assert exchange.reply.board_flags & p.BoardFlag.ESTOP_LATCHED
    assert link.stats.stale_replies == 1  # the ESTOP's own ACK


def test_board_frames_before_a_reply_come_with_it_in_order() -> None:
    link, port = open_link()
    link.request(p.SetStream(200))
    port.advance(0.0251)  # five stream frames wait on the line
    exchange = link.request(p.GetStatus())
    assert [type(f) for f in exchange.before] == [p.StatusStream] * 5
    assert link.poll() == []
    port.advance(0.005)
    assert [type(f) for f in link.poll()] == [p.StatusStream]
    assert link.stats.unsolicited_lost == 0


def test_a_board_of_another_version_is_a_protocol_mismatch() -> None:
    link, port = open_link()
    nack = p.Nack(p.MsgType.HELLO, p.ErrorCode.VERSION_MISMATCH).encode(1, version=2)
    port.board.set_hung(True)
    port._buffer += nack
    with pytest.raises(ProtocolMismatchError, match="version 2"):
        link.request(p.Hello())


@pytest.mark.parametrize("during", ["open", "write", "read"])
def test_port_errors_are_port_lost(during: str) -> None:
    if during == "open":

        def failing(path: str, **kwargs: object) -> BoardPort:
            raise serial.SerialException("could not open port")

        link = StepperLink("/dev/none", serial_factory=failing)
        with pytest.raises(PortLostError, match="cannot open"):
            link.open()
        assert not link.is_open
        return
    link, port = open_link()
    port.fail = True
    with pytest.raises(PortLostError):
        if during == "write":
            link.request(p.GetStatus())
        else:
            link.poll()


def test_axis_indices_are_the_protocols() -> None:
    assert AXES == (FOB, ET)
