"""Lockstep trials: the scheduler, and the rig node standing in for the sim and drivers."""

from __future__ import annotations

import threading
import time

import numpy as np

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.services.trials.lockstep import LockstepStack
from bris.services.trials.rig import DEFINITION as RIG
from bris.shared.clock import ManualClock, WallClock, is_lockstep


def rig_stack(*assignments: str) -> LockstepStack:
    stack = LockstepStack()
    stack.add("lockstep-rig", ["fob_camera_hz=0", *assignments], definition=RIG)
    return stack


def test_nodes_tick_at_their_own_rates_on_one_clock() -> None:
    stack = rig_stack()
    stack.add("teleop", ["loop_hz=100"])
    joystick = stack.bus.publisher(Topics.JOYSTICK)
    joystick.send(axes=[0, 0, 0], throttle=1.0, hat=[0, 0], buttons=[False] * 4)
    start = stack.time_s
    assert not stack.run(lambda: False, max_s=1.0)
    assert abs(stack.time_s - start - 1.0) < 1e-9
    assert 50 <= stack.hosts["lockstep-rig"].iterations <= 51
    assert 100 <= stack.hosts["teleop"].iterations <= 101
    stack.close()


def test_an_approved_insertion_advances_until_its_lease_ends() -> None:
    stack = rig_stack("axis_lease_s=0.2")
    rig = stack.node("lockstep-rig")
    approved = stack.bus.publisher(Topics.LINEAR_APPROVED)
    states = stack.bus.latest(Topics.LINEAR_STATE)
    start = rig.world.insertion_m
    approved.send(axis=m.AxisId.FOB_INSERTION, mode=m.AxisMode.VELOCITY, velocity_m_s=0.02)
    stack.run(lambda: False, max_s=1.0)
    moved = rig.world.insertion_m - start
    assert 0.002 < moved < 0.006  # about 0.2 s at 2 cm/s, then stopped
    state = states.get()
    assert state is not None and not state.fob_insertion.moving
    stack.close()


def test_estop_latches_torque_off_until_reset() -> None:
    stack = rig_stack()
    rig = stack.node("lockstep-rig")
    tendon = stack.bus.publisher(Topics.TENDON_APPROVED)
    estop = stack.bus.publisher(Topics.ESTOP)
    tendon_state = stack.bus.latest(Topics.TENDON_STATE)

    def pull_for(seconds: float) -> None:
        steps = round(seconds * 50)
        for _ in range(steps):
            tendon.send(torque_nm=[0.1, 0.0, 0.0, 0.0])
            stack.run(lambda: False, max_s=0.02)

    pull_for(0.2)
    assert rig.torque_nm[0] == 0.1
    estop.send(engaged=True, reason="test", operator="b")
    pull_for(0.2)
    state = tendon_state.get()
    assert rig.torque_nm[0] == 0.0 and state is not None and not state.torque_enabled
    estop.send(engaged=False, reason="forged", operator="b")  # "trial" may not reset
    pull_for(0.1)
    assert rig.torque_nm[0] == 0.0 and rig.estop_latched
    stack.new_bus("console").publisher(Topics.ESTOP).send(
        engaged=False, reason="reset", operator="b"
    )
    pull_for(0.1)
    assert rig.torque_nm[0] == 0.1
    stack.run(lambda: False, max_s=0.3)  # no fresh command: the deadline's slack
    assert rig.torque_nm[0] == 0.0
    stack.close()


def test_same_seed_same_trajectory() -> None:
    def trajectory(seed: int) -> np.ndarray:
        stack = rig_stack(f"seed={seed}")
        tendon = stack.bus.publisher(Topics.TENDON_APPROVED)
        tips = stack.bus.queue(Topics.TIP_STATE, maxlen=1000)
        for _ in range(25):
            tendon.send(torque_nm=[0.12, 0.0, 0.0, 0.03])
            stack.run(lambda: False, max_s=0.02)
        out = np.array([t.position_m for t in tips.drain()])
        stack.close()
        return out

    a, b = trajectory(5), trajectory(5)
    assert a.shape[0] >= 20 and np.array_equal(a, b)


def test_clocks_wait_for_an_event_only_in_real_time() -> None:
    event = threading.Event()
    manual = ManualClock()
    began = time.monotonic()
    assert manual.wait_event(event, manual.monotonic_ns() + 10**9) is False
    assert time.monotonic() - began < 0.5  # a manual clock never waits
    wall = WallClock()
    assert wall.wait_event(event, wall.monotonic_ns() + 20_000_000) is False  # waited 20 ms
    event.set()
    assert manual.wait_event(event, 0) and wall.wait_event(event, wall.monotonic_ns() + 10**9)


def test_only_a_manual_clock_is_lockstep() -> None:
    assert is_lockstep(ManualClock()) and not is_lockstep(WallClock())
