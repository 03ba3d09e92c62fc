"""The tendon driver as a real process on the real ``dynamixel-sdk``, against the emulated bus.

The emulated XM430 bus is served on a pty by a thread of this test process, so the test
can reach into it: read the servos' registers, pull the port away, put noise on the line,
corrupt replies, silence the bus, latch an overload. This process publishes approved
commands, e-stops and actions on the launcher's Zenoh like the supervisor would.

Every fault is checked the same way: it is reported on the bus (a Fault message and/or
``state/tendon``), the servos reach the safe state in their own registers, the driver keeps
publishing (nothing hangs), and it recovers once the fault clears. Every wait is on a
condition with a deadline.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.services.sim.wire.dynamixel_bus import xm430_bus
from bris.services.sim.wire.pty_device import PtyDevice
from bris.services.sim.wire.xm430 import HardwareError
from bris.services.tendon_driver.core import WATCHDOG_TRIPPED
from bris.services.tendon_driver.dynamixel_io import PRESENT_BLOCK, STATUS_BLOCK, Address
from bris.services.tendon_driver.service import NAME, TendonDriverConfig
from bris.shared.bench.drivers import RegisterWatch
from bris.shared.launch import Launcher
from tests.bus_wait import wait_until as _wait_until

pytestmark = [pytest.mark.service, pytest.mark.timeout(60)]

IDS = (1, 2, 3, 4)
DEADLINE_S = 0.2  # the command deadline the driver runs with here
#: Generous for a loaded machine: the emulator shares this process's GIL with the test, and
#: a starved emulator would fire a servo's watchdog or miss the SDK's reply timeout.
WATCHDOG_MS = 500
LATENCY_TIMER_MS = 40  # SDK reply timeout 2 × 40 + 2 ms
CONFIG = TendonDriverConfig(command_deadline_s=DEADLINE_S, watchdog_ms=WATCHDOG_MS)
CALIBRATION = CONFIG.calibration()
WATCHDOG_UNITS = WATCHDOG_MS // 20
PULL = (0.05, 0.10, 0.15, 0.50)  # the last is above max_torque_nm: the driver clamps it
PULL_UNITS = CALIBRATION.goal_units(PULL)
OTHER_PULL = (0.12, 0.02, 0.07, 0.01)
OTHER_UNITS = CALIBRATION.goal_units(OTHER_PULL)


def wait_until(condition: Callable[[], object], what: str, timeout_s: float = 5.0) -> None:
    """Polls at 10 ms: each poll of the registers holds the emulator's lock."""
    _wait_until(condition, what, timeout_s, poll_s=0.01)


SYNC_READ, SYNC_WRITE = 0x82, 0x83
HEADER = b"\xff\xff\xfd\x00"


def sync_packets(data: bytes) -> list[tuple[int, int]]:
    """(instruction, start address) of each Protocol 2.0 Sync Read / Write packet in
    ``data`` (the SDK writes a packet in one go)."""
    found = []
    at = data.find(HEADER)
    while at >= 0 and at + 10 <= len(data):
        instruction = data[at + 7]
        if instruction in (SYNC_READ, SYNC_WRITE):
            found.append((instruction, data[at + 8] | data[at + 9] << 8))
        at = data.find(HEADER, at + 1)
    return found


class FaultyBus(RegisterWatch):
    """The emulated bus with two more faults: ``mute`` (the line is cut: the servos hear
    nothing and answer nothing, their clocks run on) and ``corrupt`` (every reply's CRC
    broken; the servos still hear and obey)."""

    mute = False
    corrupt = False

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        #: (instruction, start address) of every Sync Read / Sync Write heard, in order
        self.syncs: collections.deque[tuple[int, int]] = collections.deque(maxlen=100_000)

    def feed(self, data: bytes, now_s: float) -> bytes:
        if self.mute:
            return self.tick(now_s)
        self.syncs.extend(sync_packets(data))
        out = super().feed(data, now_s)
        if self.corrupt and out:
            out = out[:-1] + bytes([out[-1] ^ 0x01])
        return out


class CommandStream:
    """Approved commands at 50 Hz from a thread, like the supervisor's; pause to go quiet."""

    def __init__(self, launcher: Launcher) -> None:
        self._publisher = launcher.bus.publisher(Topics.TENDON_APPROVED)
        self._torque = np.array(PULL)
        self._running = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="commands", daemon=True)
        self._thread.start()

    def play(self, torque: tuple[float, ...] | None = None) -> None:
        if torque is not None:
            self._torque = np.array(torque)
        self._running.set()

    def pause(self) -> None:
        self._running.clear()

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            if self._running.is_set():
                self._publisher.send(torque_nm=self._torque)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


@dataclass
class Rig:
    launcher: Launcher
    pty: PtyDevice[FaultyBus]
    states: list[m.TendonState]
    faults: list[m.Fault]
    commands: CommandStream
    lock: threading.Lock

    @property
    def device(self) -> FaultyBus:
        return self.pty.device

    def registers(self, name: str) -> tuple[int, ...]:
        with self.pty.exclusive() as bus:
            return tuple(bus.bus.servo(i).get(name) for i in IDS)

    def state(self) -> m.TendonState:
        with self.lock:
            assert self.states, "no tendon state yet"
            return self.states[-1]

    def state_count(self) -> int:
        with self.lock:
            return len(self.states)

    def wait_state(
        self, condition: Callable[[m.TendonState], bool], what: str, timeout_s: float = 5.0
    ) -> m.TendonState:
        def met() -> bool:
            with self.lock:
                return bool(self.states) and condition(self.states[-1])

        wait_until(met, what, timeout_s)
        return self.state()

    def wait_states(self, count: int, timeout_s: float = 5.0) -> None:
        """Until ``count`` more state messages came: proof the driver's loop runs on."""
        target = self.state_count() + count
        wait_until(lambda: self.state_count() >= target, f"{count} more states", timeout_s)

    def wait_registers(self, name: str, values: tuple[int, ...], timeout_s: float = 5.0) -> None:
        wait_until(
            lambda: self.registers(name) == values,
            f"{name} == {values} (now {self.registers(name)})",
            timeout_s,
        )

    def fault_index(self) -> int:
        with self.lock:
            return len(self.faults)

    def wait_fault(
        self,
        code: str,
        active: bool,
        *,
        since: int = 0,
        component: str | None = None,
        timeout_s: float = 5.0,
    ) -> m.Fault:
        def found() -> m.Fault | None:
            with self.lock:
                for fault in self.faults[since:]:
                    if (
                        fault.code == code
                        and fault.active is active
                        and (component is None or fault.component == component)
                    ):
                        return fault
            return None

        wait_until(found, f"fault {code} active={active}", timeout_s)
        fault = found()
        assert fault is not None
        return fault

    def act(
        self, kind: m.DeviceActionKind, targets: tuple[int, ...], done: Callable[[], bool]
    ) -> None:
        """Send an approved action until ``done``: the driver refuses a REBOOT while its bus
        is away (a reconnect on a loaded machine may come at any time)."""
        publisher = self.launcher.bus.publisher(Topics.TENDON_ACTION_APPROVED)
        for _ in range(5):
            self.wait_state(lambda s: s.connected, "connected")
            publisher.send(action=kind, targets=targets, reason="test")
            try:
                wait_until(done, f"{kind.value} {targets} to take effect", 2.0)
                return
            except AssertionError:
                continue
        raise AssertionError(f"{kind.value} {targets} never took effect")

    def connected_following(self, units: tuple[int, ...] = PULL_UNITS) -> None:
        """Connected, torque on, the stream's goals in every servo."""
        self.wait_state(lambda s: s.connected and s.torque_enabled, "connected, torque on")
        self.wait_registers("goal_current", units)


@pytest.fixture
def rig(launcher: Launcher, tmp_path: Path) -> Iterator[Rig]:
    lock = threading.Lock()
    states: list[m.TendonState] = []
    faults: list[m.Fault] = []

    def on_state(state: m.TendonState) -> None:
        with lock:
            states.append(state)

    def on_fault(fault: m.Fault) -> None:
        with lock:
            faults.append(fault)

    launcher.bus.subscribe(Topics.TENDON_STATE, on_state)
    launcher.bus.subscribe(Topics.FAULT, on_fault)
    with PtyDevice(FaultyBus(xm430_bus(IDS)), link=tmp_path / "dxl", name="dxl-test") as pty:
        launcher.start(
            NAME,
            [
                f"port={pty.port}",
                f"command_deadline_s={DEADLINE_S}",
                f"watchdog_ms={WATCHDOG_MS}",
                f"latency_timer_ms={LATENCY_TIMER_MS}",
                "reconnect_max_s=0.4",
            ],
        )
        launcher.wait_alive([NAME])
        commands = CommandStream(launcher)
        try:
            yield Rig(launcher, pty, states, faults, commands, lock)
        finally:
            commands.close()
            assert launcher.stop(NAME) == 0, "the driver did not stop cleanly"
            # It leaves the tendons slack and the torque off.
            with pty.exclusive() as bus:
                if not bus.mute and not bus.corrupt:
                    assert [s.get("goal_current") for s in bus.bus.servos] == [0] * 4
                    assert [s.get("torque_enable") for s in bus.bus.servos] == [0] * 4
            assert pty.error is None


def test_start_up_configures_the_servos_then_follows_approved_commands(rig: Rig) -> None:
    state = rig.wait_state(lambda s: s.connected and s.torque_enabled, "connected, torque on")
    assert rig.registers("operating_mode") == (0,) * 4  # current control
    assert rig.registers("current_limit") == (CALIBRATION.current_limit_units,) * 4
    assert rig.registers("bus_watchdog") == (WATCHDOG_UNITS,) * 4
    assert rig.registers("goal_current") == (0,) * 4  # no command yet: slack
    assert state.hardware_error == (0, 0, 0, 0)
    # The mode change reset Goal Current to the Current Limit (factory 1193); the driver
    # zeroed it before any torque came on.
    for servo_id in IDS:
        events = [e for e in rig.device.events if e.servo_id == servo_id]
        on = next(i for i, e in enumerate(events) if e.torque_enable == 1)
        assert max(e.goal_current for e in events[:on]) == 1193
        assert events[on].goal_current == 0

    # A request is not an approval: the driver never reads requests.
    rig.launcher.bus.publisher(Topics.TENDON_REQUEST).send(torque_nm=np.full(4, 0.1))
    rig.wait_states(20)
    assert rig.registers("goal_current") == (0,) * 4

    rig.commands.play(PULL)
    rig.connected_following(PULL_UNITS)
    assert PULL_UNITS[3] == CALIBRATION.goal_units((0, 0, 0, CONFIG.max_torque_nm[3]))[3]
    state = rig.wait_state(
        lambda s: np.allclose(
            s.torque_nm, [CALIBRATION.torque_from_units(u, 0) for u in PULL_UNITS]
        ),
        "torques reported",
    )
    assert state.torque_nm[3] == pytest.approx(CONFIG.max_torque_nm[3], abs=0.004)
    assert np.allclose(state.current_a, np.array(PULL_UNITS) * 0.00269)


def test_a_command_arriving_during_the_cycles_reads_goes_out_between_them(rig: Rig) -> None:
    """The cycle's two Sync Reads (status, then present values) take a while on the line: a
    command that arrives during the first is written before the second, not after both."""
    rig.commands.play(PULL)
    rig.connected_following(PULL_UNITS)
    rig.commands.pause()
    status, present = STATUS_BLOCK[0], PRESENT_BLOCK[0]
    goal = Address.GOAL_CURRENT[0]
    publisher = rig.launcher.bus.publisher(Topics.TENDON_APPROVED)
    rig.device.syncs.clear()
    for k in range(400):  # 2 s at 200 Hz, twice the driver's cycle rate
        publisher.send(torque_nm=np.array(PULL if k % 2 else OTHER_PULL))
        time.sleep(0.005)
    heard = list(rig.device.syncs)
    cycles = sum(1 for s in heard if s == (SYNC_READ, status))
    between = sum(
        1
        for a, b, c in zip(heard, heard[1:], heard[2:], strict=False)
        if a == (SYNC_READ, status) and b == (SYNC_WRITE, goal) and c == (SYNC_READ, present)
    )
    assert cycles >= 50, f"only {cycles} bus cycles in 2 s"
    assert between >= 1, f"no goal written between the reads in {cycles} cycles"


def test_command_deadline_leaves_the_tendons_slack_with_torque_on(rig: Rig) -> None:
    rig.commands.play(PULL)
    rig.connected_following()
    since = rig.fault_index()
    rig.commands.pause()
    started = time.monotonic()
    rig.wait_registers("goal_current", (0,) * 4, timeout_s=2.0)
    # Not before the deadline (each servo's goal held the command until then).
    assert time.monotonic() - started >= DEADLINE_S * 0.5
    fault = rig.wait_fault("command_deadline", True, since=since)
    assert fault.severity is m.Severity.WARNING
    # The documented slack state: goal 0, torque kept on, the bus watchdog still armed.
    assert rig.registers("torque_enable") == (1,) * 4
    assert rig.registers("bus_watchdog") == (WATCHDOG_UNITS,) * 4
    rig.wait_states(10)
    assert rig.registers("goal_current") == (0,) * 4
    # A fresh command resumes at once, and the fault clears.
    rig.commands.play(OTHER_PULL)
    rig.wait_registers("goal_current", OTHER_UNITS)
    rig.wait_fault("command_deadline", False, since=since)


def test_estop_latches_goal_zero_and_torque_off_until_reset(rig: Rig) -> None:
    rig.commands.play(PULL)
    rig.connected_following()
    estop = rig.launcher.role_bus("console").publisher(Topics.ESTOP)
    wait_until(estop.has_subscribers, "the driver subscribed to the console's e-stop")
    estop.send(engaged=True, reason="test", operator="operator-b")
    rig.wait_registers("torque_enable", (0,) * 4, timeout_s=2.0)
    assert rig.registers("goal_current") == (0,) * 4
    rig.wait_state(lambda s: s.connected and not s.torque_enabled, "torque off reported")
    # Latched: approved commands keep coming and change nothing.
    for _ in range(3):
        rig.wait_states(10)
        assert rig.registers("goal_current") == (0,) * 4
        assert rig.registers("torque_enable") == (0,) * 4
    # A reset from a source that may not reset (here the launcher's) leaves the latch.
    rig.launcher.bus.publisher(Topics.ESTOP).send(engaged=False, reason="forged", operator="x")
    for _ in range(3):
        rig.wait_states(10)
        assert rig.registers("torque_enable") == (0,) * 4
    estop.send(engaged=False, reason="reset", operator="operator-b")
    rig.wait_registers("torque_enable", (1,) * 4)
    rig.commands.play(OTHER_PULL)  # a command after the reset moves again
    rig.wait_registers("goal_current", OTHER_UNITS)


def test_port_vanishes_and_comes_back(rig: Rig) -> None:
    rig.commands.play(PULL)
    rig.connected_following()
    since = rig.fault_index()
    rig.pty.disconnect()
    rig.wait_state(lambda s: not s.connected, "connected=False")
    rig.wait_fault("port_lost", True, since=since)
    rig.wait_states(10)  # the driver keeps its loop (and its reconnect attempts) going

    # The servos stay powered while the USB link is gone: their bus watchdog stops them.
    def stopped() -> bool:
        with rig.pty.exclusive() as bus:
            bus.tick(time.monotonic())
        return rig.registers("bus_watchdog") == (WATCHDOG_TRIPPED,) * 4

    wait_until(stopped, "the bus watchdog to stop every servo", 3.0)
    assert rig.registers("goal_current") == (0,) * 4

    rig.pty.reconnect()
    rig.wait_fault("port_lost", False, since=since)
    rig.wait_fault("bus_watchdog_expired", True, since=since)  # found at start-up, re-armed
    rig.connected_following()
    assert rig.registers("bus_watchdog") == (WATCHDOG_UNITS,) * 4


def retried_since(before: int, state: m.TendonState) -> bool:
    return state.comm_retries > before


def test_garbage_and_crc_errors_are_retried_and_counted(rig: Rig) -> None:
    rig.commands.play(PULL)
    rig.connected_following()
    for _ in range(3):
        before = rig.state().comm_retries
        rig.pty.corrupt_next_reply()
        rig.wait_state(partial(retried_since, before), "a retry counted")
    garbage_before = rig.device.bus.garbage_bytes
    rig.pty.inject_garbage(b"\x00\xff\xfd\x13\x37", "to_device")
    rig.pty.inject_garbage(b"\xff\xff\xfd\x00\x01\x09\x00\x55garbage", "to_host")
    rig.pty.inject_garbage(bytes(range(64)), "to_host")
    rig.wait_states(20)
    assert rig.device.bus.garbage_bytes > garbage_before
    rig.commands.play(OTHER_PULL)
    rig.wait_registers("goal_current", OTHER_UNITS)

    # Every reply corrupt: the bus is given up on (a fault, connected=False), and the last
    # Goal Current 0 the driver sends still reaches the servos (they hear, they do not answer).
    since = rig.fault_index()
    rig.device.corrupt = True
    rig.wait_fault("bus_not_answering", True, since=since)
    rig.wait_state(lambda s: not s.connected, "connected=False")
    rig.wait_registers("goal_current", (0,) * 4)
    # ... the driver's own write, not (only) the watchdogs: some servo got goal 0 while its
    # watchdog still runs (the reconnect's pings keep feeding the first id's).
    goals, watchdogs = rig.registers("goal_current"), rig.registers("bus_watchdog")
    assert any(g == 0 and w == WATCHDOG_UNITS for g, w in zip(goals, watchdogs, strict=True))
    rig.wait_states(5)
    rig.device.corrupt = False
    rig.wait_fault("bus_not_answering", False, since=since)
    rig.connected_following(OTHER_UNITS)


def test_bus_that_stops_answering_is_reported_and_recovered(rig: Rig) -> None:
    rig.commands.play(PULL)
    rig.connected_following()
    since = rig.fault_index()
    rig.device.mute = True
    rig.wait_fault("bus_not_answering", True, since=since)
    rig.wait_state(lambda s: not s.connected, "connected=False")
    rig.wait_states(5)  # bounded SDK timeouts: the loop goes on
    # Nothing reaches the servos; their watchdog stops them.
    rig.wait_registers("bus_watchdog", (WATCHDOG_TRIPPED,) * 4)
    assert rig.registers("goal_current") == (0,) * 4
    rig.device.mute = False
    rig.wait_fault("bus_not_answering", False, since=since)
    rig.wait_fault("bus_watchdog_expired", True, since=since)
    rig.connected_following()
    assert rig.registers("bus_watchdog") == (WATCHDOG_UNITS,) * 4


def test_overload_is_reported_and_cleared_only_by_an_approved_reboot(rig: Rig) -> None:
    rig.commands.play(PULL)
    rig.connected_following()
    since = rig.fault_index()
    with rig.pty.exclusive() as bus:
        bus.bus.servo(2).inject_hardware_error(HardwareError.OVERLOAD)
    fault = rig.wait_fault("hardware_overload", True, since=since, component="tendon1")
    assert fault.severity is m.Severity.ERROR
    state = rig.wait_state(lambda s: s.hardware_error[1] == 0x20, "overload in the state")
    assert state.hardware_error == (0, 0x20, 0, 0)
    # All four slack (one tendon down: its antagonist must not pull alone); the overloaded
    # servo shut itself down, the others keep their torque.
    rig.wait_registers("goal_current", (0,) * 4)
    assert rig.registers("torque_enable") == (1, 0, 1, 1)

    # A reboot *request* is not an approval: nothing happens.
    rig.launcher.bus.publisher(Topics.TENDON_ACTION_REQUEST).send(
        action=m.DeviceActionKind.REBOOT, targets=(1,), reason="request only"
    )
    rig.wait_states(20)
    assert rig.registers("hardware_error_status")[1] == 0x20
    assert rig.registers("goal_current") == (0,) * 4

    rig.act(
        m.DeviceActionKind.REBOOT,
        (1,),
        lambda: rig.registers("hardware_error_status") == (0,) * 4,
    )
    rig.wait_fault("hardware_overload", False, since=since, component="tendon1")
    # Back torque-off (DeviceActionKind.REBOOT), and nothing pulls until TORQUE_ON.
    rig.wait_states(10)
    assert rig.registers("torque_enable") == (1, 0, 1, 1)
    assert rig.registers("goal_current") == (0,) * 4
    rig.act(m.DeviceActionKind.TORQUE_ON, (1,), lambda: rig.registers("torque_enable")[1] == 1)
    rig.connected_following()
