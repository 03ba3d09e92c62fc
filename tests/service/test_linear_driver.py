"""The linear driver as a real process against the emulated stepper board on a pty.

The board runs in this test process (:class:`PtyDevice` behind a stable symlink), so faults
can be injected into it; the driver runs as ``bris run linear-driver`` through the
launcher; this process publishes approved commands and e-stops on the launcher's bus and
watches the driver's state and faults. Each fault test checks that the fault is reported,
that the board ends in its safe state (the axis at rest), that the driver keeps running
(its state stream goes on), and that it recovers once the fault clears — without the axis
moving again until a new command says so. Every wait is on a condition with a deadline.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.services.linear_driver.service import LinearDriverConfig, LinearDriverNode
from bris.services.sim.wire.pty_device import PtyDevice
from bris.services.sim.wire.stepper_board import AxisMode, BoardConfig, StepperBoard
from bris.shared.bus import Bus, MemoryNetwork, MemoryTransport, Publisher, QueueReader
from bris.shared.clock import WallClock
from bris.shared.launch import Launcher
from bris.shared.service import Runtime
from bris.shared.wire import stepper as wire
from tests.bus_wait import wait_until

pytestmark = pytest.mark.service

DRIVER = "linear-driver"
FOB, ET = m.AxisId.FOB_INSERTION, m.AxisId.ET_ADVANCE
INDEX = {FOB: 0, ET: 1}
#: the driver's own loop and the rate an MPC or teleop commands at.
COMMAND_PERIOD_S = 0.02
DRIVER_SETTINGS = [
    "fob_insertion.homing_speed_m_s=0.01",
    "et_advance.homing_speed_m_s=0.01",
    "reconnect_max_s=0.4",
    "line_error_hold_s=0.3",
    "fault_repeat_s=0.5",
]


def figure(name: str, value: float) -> None:
    """A measured figure, printed (``pytest -s`` shows it); not a timed assertion."""
    print(f"\nlinear-driver {name}: {value:.2f}")


@dataclass
class Rig:
    """The board on its pty, the driver process, and this test's ends of the bus."""

    launcher: Launcher
    pty: PtyDevice[StepperBoard]
    commands: Publisher[m.LinearAxisCommand]
    estops: Publisher[m.EStop]
    state_queue: QueueReader[m.LinearAxesState]
    fault_queue: QueueReader[m.Fault]
    states: list[m.LinearAxesState] = field(default_factory=list)
    faults: list[m.Fault] = field(default_factory=list)

    # ---------------------------------------------------------------- observing
    def state(self) -> m.LinearAxesState | None:
        self.states += self.state_queue.drain()
        return self.states[-1] if self.states else None

    def axis(self, axis: m.AxisId) -> m.AxisState | None:
        state = self.state()
        return None if state is None else getattr(state, axis.value)

    def wait_state(
        self, condition: Callable[[m.LinearAxesState], bool], what: str, timeout_s: float = 5.0
    ) -> m.LinearAxesState:
        def met() -> bool:
            state = self.state()
            return state is not None and condition(state)

        wait_until(met, what, timeout_s)
        state = self.state()
        assert state is not None
        return state

    def mark(self) -> int:
        """A point in the fault log: later waits look only at faults after it."""
        self.faults += self.fault_queue.drain()
        return len(self.faults)

    def fault(self, code: str, active: bool, after: int, axis: m.AxisId | None = None) -> bool:
        self.faults += self.fault_queue.drain()
        component = DRIVER if axis is None else f"{DRIVER}/{axis.value}"
        return any(
            f.code == code and f.active is active and f.component == component
            for f in self.faults[after:]
        )

    def wait_fault(
        self,
        code: str,
        active: bool,
        after: int,
        axis: m.AxisId | None = None,
        timeout_s: float = 5.0,
    ) -> None:
        wait_until(
            lambda: self.fault(code, active, after, axis),
            f"Fault {code} active={active} (faults seen: "
            f"{[(f.component, f.code, f.active) for f in self.faults[after:]]})",
            timeout_s,
        )

    def board_axis(self, axis: m.AxisId) -> tuple[AxisMode, float, bool]:
        """(mode, profile velocity µm/s, lease expired) of the emulated axis now."""
        with self.pty.exclusive() as board:
            a = board.axes[INDEX[axis]]
            return a.mode, a.velocity, a.keepalive_expired

    def board_position_um(self, axis: m.AxisId) -> int:
        with self.pty.exclusive() as board:
            return board.status().axes[INDEX[axis]].position_um

    def board_estopped(self) -> bool:
        with self.pty.exclusive() as board:
            return board.estop_latched

    def board_at_rest(self, axis: m.AxisId) -> bool:
        mode, velocity, _ = self.board_axis(axis)
        return mode is AxisMode.IDLE and velocity == 0.0

    # ---------------------------------------------------------------- commanding
    def send(
        self,
        axis: m.AxisId,
        mode: m.AxisMode,
        position_m: float | None = None,
        velocity_m_s: float | None = None,
    ) -> None:
        self.commands.send(axis=axis, mode=mode, position_m=position_m, velocity_m_s=velocity_m_s)

    def drive(
        self,
        axis: m.AxisId,
        velocity_m_s: float,
        until: Callable[[], bool],
        what: str,
        *,
        timeout_s: float = 5.0,
        also: Callable[[], None] | None = None,
    ) -> float:
        """Command a velocity at the control rate until ``until()``; returns the last send."""
        deadline = time.monotonic() + timeout_s
        while True:
            self.send(axis, m.AxisMode.VELOCITY, velocity_m_s=velocity_m_s)
            sent = time.monotonic()
            if also is not None:
                also()
            if until():
                return sent
            if sent > deadline:
                raise AssertionError(f"timed out after {timeout_s} s driving until {what}")
            time.sleep(COMMAND_PERIOD_S)

    def drive_for(self, axis: m.AxisId, velocity_m_s: float, seconds: float) -> None:
        end = time.monotonic() + seconds
        self.drive(axis, velocity_m_s, lambda: time.monotonic() > end, "the end")

    def home(self, *axes: m.AxisId) -> None:
        for axis in axes:
            self.send(axis, m.AxisMode.HOME)
        self.wait_state(
            lambda s: all(
                getattr(s, a.value).homed and not getattr(s, a.value).moving for a in axes
            ),
            f"{[a.value for a in axes]} homed",
        )

    def moving_under_command(self, axis: m.AxisId, velocity_m_s: float = 0.01) -> None:
        """Home ``axis`` and run it at ``velocity_m_s`` (commanded at the control rate)."""
        self.home(axis)
        self.drive(
            axis,
            velocity_m_s,
            lambda: (
                self.board_axis(axis)[0] is AxisMode.VELOCITY
                and self.board_axis(axis)[1] == velocity_m_s * 1e6
            ),
            "the axis at speed",
        )

    def estop(self, engaged: bool) -> None:
        self.estops.send(engaged=engaged, reason="test", operator="operator-b")

    def alive(self) -> bool:
        process = self.launcher.processes[DRIVER]
        return process.poll() is None


def state_rate_hz(states: list[m.LinearAxesState]) -> float:
    """From the driver's own stamps (its monotonic clock), over what was received."""
    stamps = [s.header.mono_ns for s in states if s.header.mono_ns is not None]
    if len(stamps) < 2:
        return 0.0
    return (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9)


@pytest.fixture
def rig(launcher: Launcher, tmp_path: Path) -> Iterator[Rig]:
    axes = tuple(a.model_copy(update={"start_um": 2000.0}) for a in BoardConfig().axes)
    link = tmp_path / "stepper"
    with PtyDevice(StepperBoard(BoardConfig(axes=axes)), link=link, name="stepper") as pty:
        bus = launcher.bus
        rig = Rig(
            launcher=launcher,
            pty=pty,
            commands=bus.publisher(Topics.LINEAR_APPROVED),
            estops=launcher.role_bus("console").publisher(Topics.ESTOP),
            state_queue=bus.queue(Topics.LINEAR_STATE, maxlen=100_000),
            fault_queue=bus.queue(Topics.FAULT, maxlen=10_000),
        )
        launcher.start(DRIVER, [f"port={link}", *DRIVER_SETTINGS])
        launcher.wait_alive([DRIVER])
        wait_until(rig.commands.has_subscribers, "the driver subscribed to commands")
        wait_until(rig.estops.has_subscribers, "the driver subscribed to the e-stop")
        rig.wait_state(lambda s: s.connected, "the driver connected to the board")
        yield rig
        assert rig.alive(), "the driver exited"
        assert launcher.stop(DRIVER) == 0
        assert pty.error is None
        with pty.exclusive() as board:  # the driver's STOP on exit: at rest, or ramping down
            modes = [a.mode for a in board.axes]
        assert all(mode in (AxisMode.IDLE, AxisMode.STOPPING) for mode in modes), modes


# ----------------------------------------------------------------------------- motion


def test_homing_then_position_moves_land_and_soft_limits_hold(rig: Rig) -> None:
    with rig.pty.exclusive() as board:
        assert all(not a.homed for a in board.axes)  # nothing homed by itself at start-up
    rig.home(FOB, ET)
    rig.send(FOB, m.AxisMode.POSITION, position_m=0.012)
    rig.send(ET, m.AxisMode.POSITION, position_m=0.004, velocity_m_s=0.005)

    def arrived(state: m.LinearAxesState) -> bool:
        fob, et = state.fob_insertion, state.et_advance
        return (
            not fob.moving
            and not et.moving
            and abs(fob.position_m - 0.012) <= 2.5e-6  # a microstep
            and abs(et.position_m - 0.004) <= 2.5e-6
        )

    rig.wait_state(arrived, "both axes on their targets")
    with rig.pty.exclusive() as board:
        assert board.status().axes[0].position_um == 12_000
        assert board.status().axes[1].position_um == 4_000
    # outside the soft limits: refused by the driver itself, and nothing moves
    mark = rig.mark()
    rig.send(FOB, m.AxisMode.POSITION, position_m=0.3)
    rig.wait_fault("command_refused", True, mark, FOB)
    assert rig.board_at_rest(FOB)
    with rig.pty.exclusive() as board:
        assert board.stats.nacks[wire.ErrorCode.SOFT_LIMIT] == 0  # the board was never asked
        assert board.status().axes[0].position_um == 12_000
    # the next good command clears the refusal
    rig.send(FOB, m.AxisMode.POSITION, position_m=0.0)
    rig.wait_fault("command_refused", False, mark, FOB)
    rig.wait_state(lambda s: s.fob_insertion.position_m == 0.0 and not s.fob_insertion.moving, "0")
    rate = state_rate_hz(rig.states)
    figure("state_rate_hz", rate)
    assert rate >= 50.0, f"state at {rate:.1f} Hz"


def test_a_velocity_move_stops_when_its_commands_stop(rig: Rig) -> None:
    rig.moving_under_command(FOB, 0.01)
    mark = rig.mark()
    last_sent = time.monotonic()
    wait_until(lambda: rig.board_axis(FOB)[0] is not AxisMode.VELOCITY, "the deadline stop", 2.0)
    figure("deadline_stop_after_last_command_ms", (time.monotonic() - last_sent) * 1e3)
    wait_until(lambda: rig.board_at_rest(FOB), "the axis at rest")
    # the driver's deadline stopped it, before the board's own lease ran out
    assert rig.board_axis(FOB)[2] is False
    rig.wait_fault("command_deadline", True, mark, FOB)
    state = rig.wait_state(lambda s: not s.fob_insertion.moving, "state: at rest")
    assert state.fob_insertion.position_m > 0.0 and state.fob_insertion.homed
    # a fresh command moves it again and clears the warning
    rig.drive(FOB, -0.005, lambda: rig.board_axis(FOB)[0] is AxisMode.VELOCITY, "moving again")
    rig.wait_fault("command_deadline", False, mark, FOB)


def test_the_estop_latches_until_a_reset(rig: Rig) -> None:
    rig.moving_under_command(FOB, 0.01)
    mark = rig.mark()
    rig.estop(True)
    sent = time.monotonic()
    wait_until(rig.board_estopped, "the board e-stopped", 2.0, poll_s=0.0005)
    figure("estop_to_board_ms", (time.monotonic() - sent) * 1e3)
    assert rig.board_at_rest(FOB)  # an e-stop stops without a ramp
    rig.wait_fault("estop_latched", True, mark)
    # latched: motion commands do nothing
    rig.drive_for(FOB, 0.01, 0.2)
    rig.send(FOB, m.AxisMode.HOME)
    assert rig.board_at_rest(FOB)
    rig.wait_fault("command_refused", True, mark, FOB)
    assert rig.board_estopped()
    # reset: the latch clears; the axis lost its reference (it was moving) and homes again
    rig.estop(False)
    wait_until(lambda: not rig.board_estopped(), "the board reset", 2.0)
    rig.wait_fault("estop_latched", False, mark)
    rig.wait_state(lambda s: not s.fob_insertion.homed, "FOB not homed after the e-stop")
    rig.home(FOB)
    rig.drive(FOB, 0.005, lambda: rig.board_axis(FOB)[0] is AxisMode.VELOCITY, "moving again")


# ----------------------------------------------------------------------------- faults


def test_the_port_vanishes_and_comes_back(rig: Rig) -> None:
    rig.home(ET)
    rig.send(ET, m.AxisMode.POSITION, position_m=0.2, velocity_m_s=0.005)  # a long set-up move
    rig.moving_under_command(FOB, 0.01)
    assert rig.board_axis(ET)[0] is AxisMode.POSITION
    mark = rig.mark()
    rig.pty.disconnect()
    rig.wait_fault("port_lost", True, mark)
    rig.wait_state(lambda s: not s.connected, "connected=False")

    def board_runs_on() -> bool:
        # Nobody ticks the board while its pty is away; time goes on for the real one.
        with rig.pty.exclusive() as board:
            board.tick(time.monotonic())
        return rig.board_at_rest(FOB)

    wait_until(board_runs_on, "the lease stopped the orphaned axis", 3.0)
    assert rig.board_axis(FOB)[2] is True  # the board's own layer did it
    assert rig.board_axis(ET)[0] is AxisMode.POSITION  # a position move carries on to its end
    count = len(rig.states)
    rig.wait_state(lambda s: len(rig.states) > count + 10, "state goes on while disconnected")
    rig.pty.reconnect()
    rig.wait_fault("port_lost", False, mark, timeout_s=5.0)
    rig.wait_state(lambda s: s.connected, "connected again")
    # the new session halted everything, cleanly; nothing resumes by itself
    assert not rig.fault("board_unresponsive", True, mark)
    assert rig.board_at_rest(ET)
    stopped_at = rig.board_position_um(FOB), rig.board_position_um(ET)
    wait_until(lambda: len(rig.state_queue) > 20, "a few loops after the reconnect")
    assert rig.board_at_rest(FOB) and rig.board_at_rest(ET)
    assert (rig.board_position_um(FOB), rig.board_position_um(ET)) == stopped_at
    rig.drive(FOB, -0.005, lambda: rig.board_axis(FOB)[0] is AxisMode.VELOCITY, "moving again")


def test_garbage_on_the_line_is_reported_and_survived(rig: Rig) -> None:
    rig.moving_under_command(FOB, 0.01)
    mark = rig.mark()
    start = len(rig.states)

    def noise() -> None:
        rig.pty.inject_garbage(b"GARBAGE\x00\x13\x37\xff\x00", "to_host")
        rig.pty.inject_garbage(b"\xaa\x55 noise", "to_device")

    rig.drive(FOB, 0.01, lambda: rig.fault("line_errors", True, mark), "line_errors", also=noise)
    # COBS resynchronises at the next delimiter: no frame was lost, motion went on
    rig.drive_for(FOB, 0.01, 0.1)
    assert rig.board_axis(FOB)[0] is AxisMode.VELOCITY
    rig.state()
    assert all(s.connected for s in rig.states[start:])
    with rig.pty.exclusive() as board:
        assert board.decoder.stats.dropped > 0  # the board saw the noise too
    rig.drive(FOB, 0.01, lambda: rig.fault("line_errors", False, mark), "line_errors cleared")
    rig.send(FOB, m.AxisMode.STOP)
    wait_until(lambda: rig.board_at_rest(FOB), "stopped")


def test_corrupted_frames_are_retried_and_a_corrupt_link_is_left_safe(rig: Rig) -> None:
    rig.moving_under_command(FOB, 0.01)
    mark = rig.mark()
    start = len(rig.states)
    # a few bad CRCs: retransmitted, reported, no harm done
    with rig.pty.exclusive() as board:
        board.corrupt_next(3)
    rig.drive(FOB, 0.01, lambda: rig.fault("line_errors", True, mark), "line_errors")
    rig.drive_for(FOB, 0.01, 0.1)
    assert rig.board_axis(FOB)[0] is AxisMode.VELOCITY
    rig.state()
    assert all(s.connected for s in rig.states[start:])
    # every frame the board sends is bad for a while: the driver gives up on the link, and
    # its blind STOP (the board still hears it) brings the axis to rest
    with rig.pty.exclusive() as board:
        board.corrupt_next(80)
    rig.drive(FOB, 0.01, lambda: rig.fault("board_unresponsive", True, mark), "board_unresponsive")
    wait_until(lambda: rig.board_at_rest(FOB), "the axis at rest")
    assert rig.board_axis(FOB)[2] is False  # stopped by the driver, not by the lease
    # once the frames are good again the driver reconnects by itself
    rig.wait_fault("board_unresponsive", False, mark, timeout_s=10.0)
    rig.wait_state(lambda s: s.connected, "connected again")
    assert rig.board_at_rest(FOB)
    rig.drive(FOB, -0.005, lambda: rig.board_axis(FOB)[0] is AxisMode.VELOCITY, "moving again")


def test_a_hung_board(rig: Rig) -> None:
    rig.moving_under_command(FOB, 0.01)
    mark = rig.mark()
    with rig.pty.exclusive() as board:
        board.set_hung(True)
    hung_at = time.monotonic()
    rig.wait_fault("board_unresponsive", True, mark)
    figure("hung_board_detected_ms", (time.monotonic() - hung_at) * 1e3)
    rig.wait_state(lambda s: not s.connected, "connected=False")
    # the board's lease stops the axis the driver can no longer reach
    wait_until(lambda: rig.board_at_rest(FOB), "the lease stopped the axis", 3.0)
    assert rig.board_axis(FOB)[2] is True
    count = len(rig.states)
    rig.wait_state(lambda s: len(rig.states) > count + 10, "state goes on while it retries")
    with rig.pty.exclusive() as board:
        board.set_hung(False)
    rig.wait_fault("board_unresponsive", False, mark)
    rig.wait_state(lambda s: s.connected, "connected again")
    assert rig.board_at_rest(FOB)
    rig.drive(FOB, -0.005, lambda: rig.board_axis(FOB)[0] is AxisMode.VELOCITY, "moving again")


def test_a_stalled_axis(rig: Rig) -> None:
    rig.home(FOB)
    mark = rig.mark()
    with rig.pty.exclusive() as board:
        board.inject_stall(INDEX[FOB])
    rig.drive(FOB, 0.01, lambda: rig.fault("axis_fault", True, mark, FOB), "axis_fault")
    assert rig.board_at_rest(FOB)  # the board stopped it dead
    state = rig.wait_state(lambda s: s.fob_insertion.fault == "stall", "state: fault stall")
    assert not state.fob_insertion.homed and state.connected
    # refused until recovered: commanding does not move it
    rig.drive_for(FOB, 0.01, 0.1)
    assert rig.board_at_rest(FOB)
    rig.wait_fault("command_refused", True, mark, FOB)
    # recovery: HOME clears the board's fault (RESET) and homes again
    rig.home(FOB)
    rig.wait_fault("axis_fault", False, mark, FOB)
    fob = rig.axis(FOB)
    assert fob is not None and fob.fault is None and fob.homed
    rig.drive(FOB, 0.005, lambda: rig.board_axis(FOB)[0] is AxisMode.VELOCITY, "moving again")


# ----------------------------------------------------------------------------- e-stop wake


class EStopDuringTheWait(WallClock):
    """A wall clock whose first wait between steps delivers an e-stop (as Zenoh's thread
    would): the loop must send it then, not at its next step."""

    def __init__(self) -> None:
        self.deliver: Callable[[], None] | None = None

    def wait_event(self, event: threading.Event, monotonic_deadline_ns: int) -> bool:
        if self.deliver is not None:
            deliver, self.deliver = self.deliver, None
            deliver()
        return super().wait_event(event, monotonic_deadline_ns)


def test_an_estop_between_steps_reaches_the_board_before_the_next_step(tmp_path: Path) -> None:
    clock = EStopDuringTheWait()
    network = MemoryNetwork(clock)
    bus = Bus(MemoryTransport(network), rig="rig1", source=DRIVER, clock=clock)
    console = Bus(MemoryTransport(network), rig="rig1", source="console", clock=clock)
    estop = console.publisher(Topics.ESTOP)
    link = tmp_path / "stepper"
    with PtyDevice(StepperBoard(), link=link, name="stepper-wake") as pty:
        config = LinearDriverConfig(port=str(link))
        node = LinearDriverNode(config, Runtime(bus, clock, threading.Event(), DRIVER))
        try:
            node.step(clock.monotonic_ns())  # connects; no e-stop yet
            assert node.core.connected and not pty.device.estop_latched
            clock.deliver = lambda: estop.send(engaged=True, reason="test", operator="b")
            node.step(clock.monotonic_ns())  # the e-stop comes while the step waits
            with pty.exclusive() as board:
                assert board.estop_latched  # sent and latched within that step
            assert node.core.estop_latched
        finally:
            node.close()
            bus.close()
            console.close()
