"""The coupling of the emulated devices to the physics: device registers <-> world inputs and
outputs, with the units and frames between them. Pure: no threads, no ptys, no clock.

- Servos (XM430, Dynamixel bus): each servo's motor command (:meth:`Servo.command`) goes in
  as the world's goal current and torque enable (0 A when the servo is not in a current
  mode, torque off when the bus watchdog stopped it); after the physics the world's rotor
  position, velocity and current come back as the servo's present values
  (:meth:`Servo.apply_physics_si`). ``pull_sign`` is the sign of motor current that winds
  each tendon in, as the pulleys are mounted (the tendon driver's setting of the same name
  must agree); the world's own convention is + = wound in.
- Lead-screw axes (stepper board): a stepper is open loop, so the board's own motion model
  (its trapezoidal profile, homing included) is the step generator: its carriage position
  (machine frame, µm) goes in as the world's lead-screw goal, in metres past the world's
  zero (``machine_zero_um`` is the machine position of world 0). After the physics the
  carriage set point comes back as the board's measured position - unless the carriage
  lags its set point by more than ``stall_error_m`` (the screw's force limit is reached in
  contact), when the carriage's real position comes back instead and the board loses those
  steps, as a stalled stepper does. If the world says the screw pushes with all it has
  (``carriage_stalled``: the stepper's pull-out thrust), the board also reports it as its
  driver would (StallGuard): the axis faults STALL, stops and loses homing until a RESET.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

from bris.services.sim.wire.stepper_board import StepperBoard
from bris.services.sim.wire.xm430 import Servo
from bris.shared.wire import stepper as p

UM_PER_M = 1e6
FOB_AXIS, ET_AXIS = 0, 1


class RigWorld(Protocol):
    """The parts of :class:`bris.services.sim.world.SimWorld` the coupling uses."""

    def step(self, n: int = 1) -> None: ...

    def set_goal_current(self, index: int, amps: float) -> None: ...

    def set_torque_enabled(self, index: int, enabled: bool) -> None: ...

    def servo_state(self, index: int) -> tuple[float, float, float]: ...

    def set_insertion_target(self, position_m: float) -> None: ...

    def set_et_target(self, position_m: float) -> None: ...

    @property
    def insertion_m(self) -> float: ...

    @property
    def insertion_target_m(self) -> float: ...

    @property
    def et_position_m(self) -> float: ...


@dataclass(frozen=True)
class AxisFrame:
    """Machine frame (µm) of a board axis <-> world metres."""

    machine_zero_um: float = 2000.0

    def to_world_m(self, machine_um: float) -> float:
        return (machine_um - self.machine_zero_um) / UM_PER_M

    def to_machine_um(self, world_m: float) -> float:
        return world_m * UM_PER_M + self.machine_zero_um


@dataclass
class RigCoupling:
    """Copies device commands into the world, steps it, copies its state back."""

    world: RigWorld
    pull_sign: tuple[int, ...] = (1, 1, 1, 1)
    fob_frame: AxisFrame = AxisFrame()
    et_frame: AxisFrame = AxisFrame()
    stall_error_m: float = 0.001

    def __post_init__(self) -> None:
        if any(s not in (-1, 1) for s in self.pull_sign):
            raise ValueError("pull signs are +1 or -1")

    # ---------------------------------------------------------------- servos
    def servos_in(self, servos: Sequence[Servo]) -> None:
        """Each servo's commanded current and torque enable into the world."""
        self._check(servos)
        for i, servo in enumerate(servos):
            command = servo.command()
            self.world.set_torque_enabled(i, command.torque_on and not command.stopped)
            self.world.set_goal_current(i, self.pull_sign[i] * command.goal_current_a)

    def servos_out(self, servos: Sequence[Servo]) -> None:
        """The world's rotor states into each servo's present values."""
        self._check(servos)
        for i, servo in enumerate(servos):
            position, velocity, current = self.world.servo_state(i)
            sign = self.pull_sign[i]
            servo.apply_physics_si(sign * position, sign * velocity, sign * current)

    def _check(self, servos: Sequence[Servo]) -> None:
        if len(servos) != len(self.pull_sign):
            raise ValueError(f"expected {len(self.pull_sign)} servos, got {len(servos)}")

    # ---------------------------------------------------------------- axes
    def axes_in(self, board: StepperBoard) -> None:
        """The board's carriage positions into the world's lead-screw goals."""
        self.world.set_insertion_target(self.fob_frame.to_world_m(board.position_um(FOB_AXIS)))
        if len(board.axes) > ET_AXIS:
            self.world.set_et_target(self.et_frame.to_world_m(board.position_um(ET_AXIS)))

    def axes_out(self, board: StepperBoard) -> None:
        """Where the carriages are into the board (see the module notes on a stall)."""
        measured = self.world.insertion_target_m
        actual = self.world.insertion_m
        if abs(actual - measured) > self.stall_error_m:
            measured = actual
            axis = board.axes[FOB_AXIS]
            if getattr(self.world, "carriage_stalled", False) and axis.fault is p.Fault.NONE:
                board.inject_fault(FOB_AXIS, p.Fault.STALL)
        board.set_measured_position(FOB_AXIS, self.fob_frame.to_machine_um(measured))
        if len(board.axes) > ET_AXIS:
            board.set_measured_position(
                ET_AXIS, self.et_frame.to_machine_um(self.world.et_position_m)
            )

    # ---------------------------------------------------------------- one cycle
    def step(self, servos: Sequence[Servo], board: StepperBoard, substeps: int) -> None:
        """Devices in, ``substeps`` physics steps, devices out. The caller holds the
        devices' locks."""
        self.servos_in(servos)
        self.axes_in(board)
        self.world.step(substeps)
        self.servos_out(servos)
        self.axes_out(board)
