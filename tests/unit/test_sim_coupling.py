"""The sim's coupling core: device registers <-> world inputs/outputs, units and frames,
without ptys (a recording fake world, and once the real SimWorld)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from bris.services.sim.rig import AxisFrame, RigCoupling
from bris.services.sim.wire.dynamixel_bus import xm430_bus
from bris.services.sim.wire.serve_stepper import board_config
from bris.services.sim.wire.stepper_board import StepperBoard
from bris.services.sim.wire.xm430 import CURRENT_UNIT_A, TICKS_PER_REV, VELOCITY_UNIT_RAD_S, Servo
from bris.shared.wire import stepper as wire


@dataclass
class FakeWorld:
    goal_a: list[float] = field(default_factory=lambda: [0.0] * 4)
    torque: list[bool] = field(default_factory=lambda: [False] * 4)
    rotor: list[tuple[float, float, float]] = field(default_factory=lambda: [(0.0, 0.0, 0.0)] * 4)
    insertion_goal_m: float = 0.0
    et_goal_m: float = 0.0
    lag_m: float = 0.0  # carriage behind its set point
    stepped: int = 0
    carriage_stalled: bool = False  # the screw pushes with all it has

    def step(self, n: int = 1) -> None:
        self.stepped += n

    def set_goal_current(self, index: int, amps: float) -> None:
        self.goal_a[index] = amps

    def set_torque_enabled(self, index: int, enabled: bool) -> None:
        self.torque[index] = enabled

    def servo_state(self, index: int) -> tuple[float, float, float]:
        return self.rotor[index]

    def set_insertion_target(self, position_m: float) -> None:
        self.insertion_goal_m = position_m

    def set_et_target(self, position_m: float) -> None:
        self.et_goal_m = position_m

    @property
    def insertion_m(self) -> float:
        return self.insertion_goal_m - self.lag_m

    @property
    def insertion_target_m(self) -> float:
        return self.insertion_goal_m

    @property
    def et_position_m(self) -> float:
        return self.et_goal_m


def current_mode_servos() -> list[Servo]:
    servos = list(xm430_bus((1, 2, 3, 4), ideal_response=False).servos)
    for servo in servos:
        servo.set_register("operating_mode", 0)
    return servos


def test_servo_commands_go_in_as_amperes_and_torque_enable() -> None:
    world = FakeWorld()
    servos = current_mode_servos()
    servos[1].set_register("torque_enable", 1)
    servos[1].set_register("goal_current", 100)
    servos[2].set_register("goal_current", 200)  # torque off: no current
    RigCoupling(world).servos_in(servos)
    assert world.torque == [False, True, False, False]
    assert world.goal_a == pytest.approx([0.0, 100 * CURRENT_UNIT_A, 0.0, 0.0])


def test_pull_sign_flips_the_current_in_and_the_state_out() -> None:
    world = FakeWorld()
    servos = current_mode_servos()
    servos[0].set_register("torque_enable", 1)
    servos[0].set_register("goal_current", -50)  # wound in, as this pulley is mounted
    coupling = RigCoupling(world, pull_sign=(-1, 1, 1, 1))
    coupling.servos_in(servos)
    assert world.goal_a[0] == pytest.approx(50 * CURRENT_UNIT_A)
    world.rotor[0] = (math.pi, 2.0, 0.5)
    coupling.servos_out(servos)
    assert servos[0].get("present_position") == -TICKS_PER_REV // 2
    assert servos[0].get("present_velocity") == -round(2.0 / VELOCITY_UNIT_RAD_S)
    assert servos[0].get("present_current") == -round(0.5 / CURRENT_UNIT_A)


def test_servo_state_comes_back_in_register_units() -> None:
    world = FakeWorld()
    servos = current_mode_servos()
    world.rotor = [(2 * math.pi * k, 0.5 * k, 0.1 * k) for k in range(4)]
    RigCoupling(world).servos_out(servos)
    assert [s.get("present_position") for s in servos] == [k * TICKS_PER_REV for k in range(4)]
    assert [s.get("present_current") for s in servos] == [
        round(0.1 * k / CURRENT_UNIT_A) for k in range(4)
    ]
    assert servos[3].get("moving") == 1


def test_watchdog_stopped_servo_and_other_modes_give_no_current() -> None:
    world = FakeWorld()
    servos = current_mode_servos()
    for s in servos:
        s.set_register("torque_enable", 1)
        s.set_register("goal_current", 300)
    servos[0].set_register("operating_mode", 3)  # position mode: not a current command
    servos[1].set_register("bus_watchdog", 1)
    servos[1].note_communication(0.0)
    servos[1].tick(1.0)  # 1 s without a packet: stopped
    RigCoupling(world).servos_in(servos)
    assert world.goal_a[0] == 0.0
    assert world.torque[1] is False and world.goal_a[1] == 0.0
    assert world.goal_a[2] == pytest.approx(300 * CURRENT_UNIT_A)


def test_axis_frame_round_trips() -> None:
    frame = AxisFrame(machine_zero_um=2000.0)
    assert frame.to_world_m(2000.0) == 0.0
    assert frame.to_world_m(12_000.0) == pytest.approx(0.010)
    assert frame.to_machine_um(frame.to_world_m(123_456.0)) == pytest.approx(123_456.0)


def test_board_carriage_goes_in_as_metres_and_the_set_point_comes_back() -> None:
    world = FakeWorld()
    board = StepperBoard(board_config([2000.0, 2000.0]))
    board.set_measured_position(0, 52_000.0)
    board.set_measured_position(1, 7_000.0)
    coupling = RigCoupling(world)
    coupling.axes_in(board)
    assert world.insertion_goal_m == pytest.approx(0.050)
    assert world.et_goal_m == pytest.approx(0.005)
    world.insertion_goal_m = 0.049  # the world's set point could only get this far
    coupling.axes_out(board)
    assert board.position_um(0) == pytest.approx(51_000.0)
    assert board.position_um(1) == pytest.approx(7_000.0)


def test_a_carriage_far_behind_its_set_point_stalls_the_board() -> None:
    world = FakeWorld()
    board = StepperBoard(board_config([2000.0, 2000.0]))
    board.set_measured_position(0, 32_000.0)
    coupling = RigCoupling(world, stall_error_m=0.001)
    world.lag_m = 0.0005  # compliance: within the error, the steps count
    coupling.step(current_mode_servos(), board, 10)
    assert board.position_um(0) == pytest.approx(32_000.0)
    world.lag_m = 0.004  # blocked in contact: the board loses the steps
    coupling.step(current_mode_servos(), board, 10)
    assert board.position_um(0) == pytest.approx(28_000.0)
    assert world.stepped == 20


def test_a_carriage_at_the_screws_force_limit_faults_the_axis_stall() -> None:
    """Lagging in contact below the stall force loses steps quietly (compliance); at the
    screw's force limit the stepper stalls and the board reports it, as StallGuard would."""
    world = FakeWorld()
    board = StepperBoard(board_config([2000.0, 2000.0]))
    board.axes[0].homed = True
    board.set_measured_position(0, 32_000.0)
    coupling = RigCoupling(world, stall_error_m=0.001)
    world.lag_m = 0.004
    coupling.step(current_mode_servos(), board, 10)
    assert board.axes[0].fault is wire.Fault.NONE
    world.carriage_stalled = True
    coupling.step(current_mode_servos(), board, 10)
    assert board.axes[0].fault is wire.Fault.STALL
    assert not board.axes[0].homed
    assert board.status().axes[0].fault is wire.Fault.STALL


def test_velocity_command_on_the_board_advances_the_world_axis() -> None:
    """The board's own profile drives the carriage; the world follows it each cycle."""
    world = FakeWorld()
    board = StepperBoard(board_config([2000.0, 2000.0]))
    coupling = RigCoupling(world)
    frames: list[bytes] = []
    now = 0.0
    board.feed(b"", now)
    # Home the FOB axis, then run it at 10 mm/s with a lease, through the real protocol.
    seq = 1
    frames.append(wire.Home(0, -1, 10_000, 0).encode(seq))
    board.feed(frames[-1], now)
    for _ in range(2000):
        now += 0.02
        board.tick(now)
        coupling.step(current_mode_servos(), board, 10)
        if board.axes[0].homed and board.axes[0].mode.value == "idle":
            break
    assert board.axes[0].homed
    start_m = world.insertion_goal_m
    for _ in range(50):  # 1 s, lease renewed every cycle
        seq += 1
        board.feed(wire.SetVelocity(0, 10_000).encode(seq), now)
        now += 0.02
        board.tick(now)
        coupling.step(current_mode_servos(), board, 10)
    advanced = world.insertion_goal_m - start_m
    assert 0.007 < advanced < 0.011
    assert np.isclose(board.position_um(0), AxisFrame().to_machine_um(world.insertion_goal_m))
