"""The emulated stepper board: every command's behaviour, the safety layers, the status
stream, fault injection, and the board behind a real pty driven through pyserial."""

from __future__ import annotations

import itertools
import time
from collections import deque
from collections.abc import Callable, Iterator

import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from bris.services.sim.wire.pty_device import PtyDevice
from bris.services.sim.wire.stepper_board import (
    AxisConfig,
    AxisMode,
    BoardConfig,
    StepperBoard,
)
from bris.shared.wire import stepper as p

E = p.ErrorCode
A = p.AxisFlag
REPLY_TYPES = {p.MsgType.ACK, p.MsgType.NACK, p.MsgType.HELLO_INFO, p.MsgType.STATUS}
HOMING_SPEED = p.HOMING_SPEED_MAX_UM_S


class Host:
    """A test host over the board's pure interface: whole ms of time, strict decoding."""

    def __init__(self, board: StepperBoard | None = None) -> None:
        self.board = board or StepperBoard()
        self.decoder = p.FrameDecoder()
        self.ms = 0
        self.seq = 0
        #: unsolicited frames received, (seq, message, time in ms)
        self.unsolicited: list[tuple[int, p.BoardMessage, int]] = []

    @property
    def now_s(self) -> float:
        return self.ms / 1000

    def receive(self, data: bytes) -> list[tuple[int, p.BoardMessage]]:
        out = []
        for frame in self.decoder.feed(data):
            assert isinstance(frame, p.Frame), frame
            message = p.decode_board(frame)
            if frame.type in REPLY_TYPES:
                out.append((frame.seq, message))
            else:
                self.unsolicited.append((frame.seq, message, self.ms))
        return out

    def send(self, message: p.Request, seq: int | None = None) -> list[p.BoardMessage]:
        if seq is None:
            self.seq = (self.seq + 1) % 0x100
            seq = self.seq
        replies = self.receive(self.board.feed(message.encode(seq), self.now_s))
        assert all(s == seq for s, _ in replies), replies
        return [m for _, m in replies]

    def request(self, message: p.Request) -> p.BoardMessage:
        (reply,) = self.send(message)
        return reply

    def ok(self, message: p.Request) -> None:
        assert self.request(message) == p.Ack(message.TYPE)

    def refused(self, message: p.Request) -> p.ErrorCode:
        reply = self.request(message)
        assert isinstance(reply, p.Nack), reply
        assert reply.request == message.TYPE
        assert reply.axis == getattr(message, "axis", p.NO_AXIS)
        return reply.error

    def status(self) -> p.Status:
        reply = self.request(p.GetStatus())
        assert isinstance(reply, p.Status)
        return reply

    def axis(self, index: int) -> p.AxisStatus:
        return self.status().axes[index]

    def run(self, seconds: float, step_ms: int = 1) -> None:
        for _ in range(round(seconds * 1000 / step_ms)):
            self.ms += step_ms
            self.receive(self.board.tick(self.now_s))

    def run_until(self, done: Callable[[], bool], seconds: float, step_ms: int = 5) -> None:
        for _ in range(round(seconds * 1000 / step_ms)):
            if done():
                return
            self.run(step_ms / 1000, step_ms)
        raise AssertionError(f"not done within {seconds} s")

    def events(self) -> list[p.Event]:
        return [m for _, m, _ in self.unsolicited if isinstance(m, p.Event)]

    def home(self, axis: int, direction: int = -1, position: int = 0) -> None:
        self.ok(p.Home(axis, direction, HOMING_SPEED, position))
        self.run_until(lambda: bool(self.axis(axis).flags & A.HOMED), 40.0)


@pytest.fixture
def host() -> Host:
    return Host()


@pytest.fixture
def homed() -> Host:
    host = Host()
    host.home(0)
    host.home(1)
    host.unsolicited.clear()
    return host


def moving(host: Host, axis: int) -> bool:
    return bool(host.axis(axis).flags & A.MOVING)


# ----------------------------------------------------------------------------- identity


def test_hello_describes_the_board(host: Host) -> None:
    info = host.request(p.Hello())
    assert isinstance(info, p.HelloInfo)
    assert info.firmware_id == "BRIS-SIM"
    assert info.keepalive_ms == p.KEEPALIVE_DEFAULT_MS
    assert [a.travel_um for a in info.axes] == [300_000, 320_000]
    assert info.axes[0].um_per_microstep == 2.5
    host.ok(p.SetKeepalive(500))
    info = host.request(p.Hello())
    assert isinstance(info, p.HelloInfo) and info.keepalive_ms == 500


def test_power_on_state(host: Host) -> None:
    status = host.status()
    assert status.board_flags == p.BoardFlag(0)
    assert [a.position_um for a in status.axes] == [0, 0]
    assert all(a.flags == A(0) and a.fault is p.Fault.NONE for a in status.axes)


# ----------------------------------------------------------------------------- homing


def test_homing_finds_the_switch_and_sets_the_position(host: Host) -> None:
    board = host.board
    start = board.position_um(0)
    host.ok(p.Home(0, -1, HOMING_SPEED, 1000))
    host.run(0.05)
    axis = host.axis(0)
    assert axis.flags & A.HOMING and axis.flags & A.MOVING and not axis.flags & A.HOMED
    assert axis.velocity_um_s < 0
    host.run_until(lambda: bool(host.axis(0).flags & A.HOMED), 2.0)
    axis = host.axis(0)
    assert axis.position_um == 1000
    assert not axis.flags & (A.HOMING | A.MOVING | A.MIN_SWITCH)
    # the carriage is at the switch's release point, just above it
    assert 0.0 < board.position_um(0) - board.config.axes[0].min_switch_um < 10.0
    assert p.Event(p.EventCode.HOMED, 0) in host.events()
    # the other axis did not move
    assert host.axis(1).position_um == 0
    # homing took about the distance at the homing speed
    assert start / HOMING_SPEED < host.now_s < start / HOMING_SPEED + 0.1


def short_axis(**fields: float) -> StepperBoard:
    """A board with one 20 mm axis, so that tests travel far quickly."""
    return StepperBoard(BoardConfig(axes=(AxisConfig(name="x", travel_um=20_000, **fields),)))


def test_homing_towards_the_max_switch() -> None:
    host = Host(short_axis(start_um=15_000))
    host.home(0, direction=+1, position=20_000)
    assert host.axis(0).position_um == 20_000
    assert 0 < host.board.config.axes[0].max_switch - host.board.position_um(0) < 10.0


def test_homing_from_on_the_switch_backs_off() -> None:
    host = Host(short_axis(start_um=0.0))
    assert host.axis(0).flags & A.MIN_SWITCH
    host.home(0)
    assert host.now_s < 0.1
    assert not host.axis(0).flags & A.MIN_SWITCH and host.axis(0).position_um == 0


def test_homing_fails_without_a_switch() -> None:
    axis = AxisConfig(
        name="x", travel_um=10_000, min_switch_um=-20_000, max_switch_um=20_000, start_um=0.0
    )
    host = Host(StepperBoard(BoardConfig(axes=(axis,))))
    host.ok(p.Home(0, -1, HOMING_SPEED, 0))
    host.run_until(lambda: host.axis(0).fault is not p.Fault.NONE, 2.0)
    assert host.axis(0).fault is p.Fault.HOMING_FAILED
    assert not host.axis(0).flags & (A.HOMED | A.MOVING)
    # about 1.25 x travel from the start
    assert host.board.position_um(0) == pytest.approx(-12_500, abs=50)
    assert p.Event(p.EventCode.FAULT, 0, p.Fault.HOMING_FAILED) in host.events()
    assert host.refused(p.Home(0, -1, HOMING_SPEED, 0)) is E.FAULT
    host.ok(p.Reset())
    assert host.axis(0).fault is p.Fault.NONE


def test_homing_parameters_and_busy(host: Host) -> None:
    assert host.refused(p.Home(0, 0, HOMING_SPEED, 0)) is E.OUT_OF_RANGE
    assert host.refused(p.Home(0, 2, HOMING_SPEED, 0)) is E.OUT_OF_RANGE
    assert host.refused(p.Home(0, -1, 0, 0)) is E.OUT_OF_RANGE
    assert host.refused(p.Home(0, -1, HOMING_SPEED + 1, 0)) is E.OUT_OF_RANGE
    assert host.refused(p.Home(2, -1, HOMING_SPEED, 0)) is E.OUT_OF_RANGE
    host.ok(p.Home(0, -1, 1000, 0))
    host.run(0.01)
    assert host.refused(p.Home(0, -1, 1000, 0)) is E.BUSY
    assert host.refused(p.MoveAbs(0, 0)) is E.BUSY
    assert host.refused(p.SetVelocity(0, 100)) is E.BUSY
    assert host.refused(p.SetLimits(0, 0, 1000)) is E.BUSY
    host.ok(p.Stop(0))  # aborts homing
    host.run(0.1)
    assert not host.axis(0).flags & (A.HOMING | A.MOVING | A.HOMED)


def test_motion_before_homing_is_refused(host: Host) -> None:
    assert host.refused(p.MoveAbs(0, 1000)) is E.NOT_HOMED
    assert host.refused(p.MoveRel(1, 1000)) is E.NOT_HOMED
    assert host.refused(p.SetVelocity(0, 1000)) is E.NOT_HOMED
    host.run(0.1)
    assert host.board.position_um(0) == host.board.config.axes[0].start_um


# ----------------------------------------------------------------------------- motion


def test_move_abs_follows_a_trapezoid(homed: Host) -> None:
    host = homed
    speed, accel = 20_000, 100_000
    host.ok(p.SetMotion(0, speed, accel))
    start_ms = host.ms
    host.ok(p.MoveAbs(0, 50_000))
    velocities = []
    while moving(host, 0):
        host.run(0.001)
        velocities.append(host.board.command(0).velocity_um_s)
        assert host.ms - start_ms < 5000
    assert host.axis(0).position_um == 50_000
    assert max(velocities) == pytest.approx(speed)
    steps = [b - a for a, b in itertools.pairwise([0.0, *velocities])]
    assert max(abs(s) for s in steps) <= accel * 0.001 * 1.0001  # the final stop too
    # t = d / v + v / a for a trapezoid that reaches cruise
    assert (host.ms - start_ms) / 1000 == pytest.approx(50_000 / speed + speed / accel, abs=0.005)


def test_a_short_move_is_a_triangle_and_speed_is_per_move(homed: Host) -> None:
    host = homed
    host.ok(p.MoveAbs(0, 1000, speed_um_s=5000))
    peak = 0.0
    while moving(host, 0):
        host.run(0.001)
        peak = max(peak, host.board.command(0).velocity_um_s)
    assert host.axis(0).position_um == 1000
    assert peak <= 5000
    assert host.refused(p.MoveAbs(0, 1000, speed_um_s=20_001)) is E.OUT_OF_RANGE


def test_move_rel_adds_to_the_active_target(homed: Host) -> None:
    host = homed
    host.ok(p.MoveRel(1, 10_000))
    host.run(0.05)
    host.ok(p.MoveRel(1, 10_000))  # while still on the way to the first target
    assert host.board.command(1).target_um is not None
    host.run_until(lambda: not moving(host, 1), 5.0)
    assert host.axis(1).position_um == 20_000
    host.ok(p.MoveRel(1, -5000))
    host.run_until(lambda: not moving(host, 1), 5.0)
    assert host.axis(1).position_um == 15_000


def test_a_new_target_while_moving_blends_without_stopping(homed: Host) -> None:
    host = homed
    host.ok(p.MoveAbs(0, 100_000))
    host.run(1.5)
    host.ok(p.MoveAbs(0, 20_000))  # behind the carriage by now: it reverses smoothly
    velocities = [host.board.command(0).velocity_um_s]
    while moving(host, 0):
        host.run(0.001)
        velocities.append(host.board.command(0).velocity_um_s)
    assert host.axis(0).position_um == 20_000
    steps = [b - a for a, b in itertools.pairwise(velocities)]
    assert max(abs(s) for s in steps) <= 100_000 * 0.001 * 1.0001
    assert min(velocities) < -15_000  # it did reverse, at speed


def test_set_motion_ranges_and_busy(homed: Host) -> None:
    host = homed
    caps = host.board.config.axes[0]
    assert host.refused(p.SetMotion(0, 0, 1000)) is E.OUT_OF_RANGE
    assert host.refused(p.SetMotion(0, caps.max_speed_um_s + 1, 1000)) is E.OUT_OF_RANGE
    assert host.refused(p.SetMotion(0, 1000, caps.max_accel_um_s2 + 1)) is E.OUT_OF_RANGE
    host.ok(p.MoveAbs(0, 50_000))
    assert host.refused(p.SetMotion(0, 1000, 1000)) is E.BUSY


def test_stop_decelerates(homed: Host) -> None:
    host = homed
    host.ok(p.SetKeepalive(1000))
    host.ok(p.SetVelocity(0, 20_000))
    host.run(0.3)
    assert host.axis(0).velocity_um_s == 20_000
    host.ok(p.Stop(0))
    host.run(0.1)
    assert host.axis(0).velocity_um_s == pytest.approx(10_000, abs=200)  # 100 mm/s²
    host.run(0.2)
    axis = host.axis(0)
    assert axis.velocity_um_s == 0 and not axis.flags & A.MOVING and axis.flags & A.HOMED
    assert host.refused(p.Stop(7)) is E.OUT_OF_RANGE
    host.ok(p.Stop(p.ALL_AXES))


# ----------------------------------------------------------------------------- limits


def test_soft_limits_refuse_targets_outside(homed: Host) -> None:
    host = homed
    assert host.refused(p.SetLimits(0, 1000, 1000)) is E.OUT_OF_RANGE
    host.ok(p.SetLimits(0, 0, 80_000))
    assert host.refused(p.MoveAbs(0, 80_001)) is E.SOFT_LIMIT
    assert host.refused(p.MoveAbs(0, -1)) is E.SOFT_LIMIT
    assert host.refused(p.MoveRel(0, 90_000)) is E.SOFT_LIMIT
    assert host.refused(p.SetVelocity(0, -1000)) is E.SOFT_LIMIT  # at the min limit now
    assert not moving(host, 0)
    host.ok(p.MoveAbs(0, 80_000))
    host.run_until(lambda: not moving(host, 0), 6.0)
    assert host.axis(0).position_um == 80_000
    assert host.axis(0).flags & A.AT_SOFT_LIMIT


def test_velocity_stops_on_the_soft_limit(homed: Host) -> None:
    host = homed
    host.ok(p.SetLimits(1, 0, 30_000))
    for _ in range(100):  # renew the lease at 50 Hz until the board refuses: at the limit
        reply = host.request(p.SetVelocity(1, 20_000))
        if reply != p.Ack(p.MsgType.SET_VELOCITY):
            break
        host.run(0.02)
    assert reply == p.Nack(p.MsgType.SET_VELOCITY, E.SOFT_LIMIT, 1)
    assert 1.5 < host.now_s - 1.0 < 2.0  # 30 mm at 20 mm/s, after homing's second or so
    axis = host.axis(1)
    assert axis.position_um == 30_000 and axis.velocity_um_s == 0
    assert axis.flags & A.AT_SOFT_LIMIT and not axis.flags & A.MOVING
    assert host.refused(p.SetVelocity(1, 20_000)) is E.SOFT_LIMIT
    host.ok(p.SetVelocity(1, -20_000))  # away from it is fine


def test_a_limit_switch_stops_the_axis_and_blocks_that_direction() -> None:
    host = Host(short_axis(start_um=1000))
    host.home(0)
    host.ok(p.SetLimits(0, 0, 30_000))  # soft limits wrongly beyond the switch
    host.ok(p.MoveAbs(0, 25_000))
    host.run_until(lambda: not moving(host, 0), 3.0)
    axis = host.axis(0)
    assert axis.flags & A.MAX_SWITCH and axis.flags & A.HOMED
    assert host.board.position_um(0) == host.board.config.axes[0].max_switch
    assert p.Event(p.EventCode.LIMIT_SWITCH, 0, p.SWITCH_MAX) in host.events()
    assert host.refused(p.MoveRel(0, 1000)) is E.LIMIT_HIT
    assert host.refused(p.SetVelocity(0, 1000)) is E.LIMIT_HIT
    host.ok(p.MoveRel(0, -1000))
    host.run_until(lambda: not moving(host, 0), 2.0)
    assert not host.axis(0).flags & A.MAX_SWITCH


# ----------------------------------------------------------------------------- velocity lease


def test_velocity_stops_when_its_lease_expires(homed: Host) -> None:
    host = homed
    host.ok(p.SetVelocity(0, 10_000))
    sent_ms = host.ms
    host.run(0.2)
    assert host.axis(0).flags & A.VELOCITY_MODE
    # status polls prove the link, not the controller: they do not renew the lease
    host.run_until(lambda: p.Event(p.EventCode.KEEPALIVE_EXPIRED, 0) in host.events(), 1.0, 1)
    (expired_ms,) = [
        ms for _, m, ms in host.unsolicited if m == p.Event(p.EventCode.KEEPALIVE_EXPIRED, 0)
    ]
    assert expired_ms - sent_ms == p.KEEPALIVE_DEFAULT_MS
    host.run(0.2)
    axis = host.axis(0)
    assert axis.velocity_um_s == 0 and axis.flags & A.KEEPALIVE_EXPIRED
    assert not axis.flags & (A.MOVING | A.VELOCITY_MODE)
    # it decelerated (10 mm/s at 100 mm/s² = 0.5 mm past the expiry)
    position_at_expiry = 10_000**2 / (2 * 100_000) + 10_000 * (p.KEEPALIVE_DEFAULT_MS / 1000 - 0.1)
    assert axis.position_um == pytest.approx(position_at_expiry + 500, abs=30)
    # the next accepted motion command clears the flag
    host.ok(p.SetVelocity(0, 1000))
    assert not host.axis(0).flags & A.KEEPALIVE_EXPIRED


def test_renewing_the_lease_keeps_the_axis_running(homed: Host) -> None:
    host = homed
    host.ok(p.SetKeepalive(100))
    for _ in range(30):  # 1.2 s, far beyond one 100 ms lease
        host.ok(p.SetVelocity(1, 5000))
        host.run(0.04)
    assert host.axis(1).velocity_um_s == 5000
    assert not host.events()
    host.run(0.15)
    assert host.axis(1).flags & A.KEEPALIVE_EXPIRED
    assert host.refused(p.SetKeepalive(p.KEEPALIVE_MIN_MS - 1)) is E.OUT_OF_RANGE
    assert host.refused(p.SetKeepalive(p.KEEPALIVE_MAX_MS + 1)) is E.OUT_OF_RANGE


def test_zero_velocity_decelerates_and_ends_velocity_mode(homed: Host) -> None:
    host = homed
    host.ok(p.SetVelocity(0, 10_000))
    host.run(0.1)
    host.ok(p.SetVelocity(0, 0))
    assert not host.axis(0).flags & A.VELOCITY_MODE
    host.run(0.2)
    assert not moving(host, 0)
    assert not host.events()  # stopped by the host, not by the lease
    assert host.refused(p.SetVelocity(0, 20_001)) is E.OUT_OF_RANGE


# ----------------------------------------------------------------------------- e-stop


def test_estop_stops_everything_at_once_and_latches(homed: Host) -> None:
    host = homed
    host.ok(p.SetVelocity(0, 20_000))
    host.run(0.2)
    position = host.board.position_um(0)
    host.ok(p.Estop())
    status = host.status()
    assert status.board_flags & p.BoardFlag.ESTOP_LATCHED
    assert status.axes[0].velocity_um_s == 0 and not status.axes[0].flags & A.MOVING
    assert not status.axes[0].flags & A.HOMED  # it was moving: steps may be lost
    assert status.axes[1].flags & A.HOMED  # it was at rest
    host.run(0.1)
    assert host.board.position_um(0) == position
    assert host.events() == [p.Event(p.EventCode.ESTOP_LATCHED)]
    for request in (
        p.Home(0, -1, HOMING_SPEED, 0),
        p.MoveAbs(1, 1000),
        p.MoveRel(1, 1000),
        p.SetVelocity(1, 1000),
    ):
        assert host.refused(request) is E.ESTOPPED
    host.ok(p.Stop())
    host.ok(p.Estop())  # again: accepted, no second event
    host.ok(p.SetLimits(1, 0, 100_000))
    assert len(host.events()) == 1
    host.ok(p.Reset())
    assert not host.status().board_flags & p.BoardFlag.ESTOP_LATCHED
    assert host.refused(p.MoveAbs(0, 1000)) is E.NOT_HOMED
    host.ok(p.MoveAbs(1, 1000))


# ----------------------------------------------------------------------------- status stream


def test_status_stream_rate_and_counter(host: Host) -> None:
    host.ok(p.SetStream(100))
    host.run(1.0)
    frames = [(s, m, ms) for s, m, ms in host.unsolicited if isinstance(m, p.StatusStream)]
    assert len(frames) == 100
    assert [s for s, _, _ in frames] == list(range(100))
    gaps = {b - a for (_, _, a), (_, _, b) in itertools.pairwise(frames)}
    assert gaps == {10}
    assert frames[-1][1].uptime_ms == 1000
    host.ok(p.SetStream(0))
    host.run(0.2)
    assert len(host.unsolicited) == 100
    assert host.refused(p.SetStream(p.STREAM_RATE_MAX_HZ + 1)) is E.OUT_OF_RANGE
    host.ok(p.SetStream(p.STREAM_RATE_MAX_HZ))
    host.run(0.5)
    assert len(host.unsolicited) == 200


def test_a_late_tick_skips_stream_frames_rather_than_bursting(host: Host) -> None:
    host.ok(p.SetStream(100))
    host.run(1.0, step_ms=50)
    assert len(host.unsolicited) == 20
    host.run(1.0, step_ms=5)
    assert len(host.unsolicited) == 120


def test_stream_and_events_share_one_counter(host: Host) -> None:
    host.ok(p.SetStream(50))
    host.ok(p.Home(0, -1, HOMING_SPEED, 0))
    host.run(1.0)
    seqs = [s for s, _, _ in host.unsolicited]
    assert seqs == list(range(len(seqs)))
    assert any(isinstance(m, p.Event) for _, m, _ in host.unsolicited)


# ----------------------------------------------------------------------------- the link


def test_a_corrupted_frame_is_nacked_and_the_next_one_answered(host: Host) -> None:
    body = bytearray(p.MoveAbs(0, 1000).frame(9).body())
    body[4] ^= 0x40
    replies = host.receive(host.board.feed(p.wrap(bytes(body)) + p.Hello().encode(10), 0.0))
    assert replies[0] == (9, p.Nack(p.MsgType.MOVE_ABS, E.BAD_CRC, p.NO_AXIS))
    assert replies[1][0] == 10 and isinstance(replies[1][1], p.HelloInfo)
    host.board.feed(b"\x00\x07\x01\x02\x00noise", 0.0)
    status = host.status()
    assert (status.rx_crc_errors, status.rx_dropped) == (1, 2)


def test_a_retransmitted_request_is_not_executed_twice(homed: Host) -> None:
    host = homed
    first = host.send(p.MoveRel(0, 1000), seq=40)
    again = host.send(p.MoveRel(0, 1000), seq=40)  # the host lost the ACK: same bytes
    assert first == again == [p.Ack(p.MsgType.MOVE_REL)]
    assert host.board.stats.duplicates == 1
    host.run_until(lambda: not moving(host, 0), 2.0)
    assert host.axis(0).position_um == 1000
    host.send(p.MoveRel(0, 1000), seq=41)  # a new request
    host.run_until(lambda: not moving(host, 0), 2.0)
    assert host.axis(0).position_um == 2000
    host.request(p.Hello())  # a new session clears the filter
    host.send(p.MoveRel(0, 1000), seq=41)
    host.run_until(lambda: not moving(host, 0), 2.0)
    assert host.axis(0).position_um == 3000


def test_a_reply_lost_to_corruption_is_resent_on_retransmission(homed: Host) -> None:
    host = homed
    host.board.corrupt_next()
    frames = host.decoder.feed(host.board.feed(p.MoveRel(1, 2000).encode(77), host.now_s))
    assert [type(f) for f in frames] == [p.CorruptFrame]
    assert host.send(p.MoveRel(1, 2000), seq=77) == [p.Ack(p.MsgType.MOVE_REL)]
    host.run_until(lambda: not moving(host, 1), 2.0)
    assert host.axis(1).position_um == 2000


def test_garbage_from_the_board_is_dropped_by_the_host(host: Host) -> None:
    host.board.inject_garbage(b"\xff\xfe\x13\x37" * 10)
    assert isinstance(host.request(p.Hello()), p.HelloInfo)
    assert host.decoder.stats.dropped == 1


def test_a_hung_board_answers_nothing_but_its_lease_still_stops_the_axis(homed: Host) -> None:
    host = homed
    host.ok(p.SetStream(100))
    host.ok(p.SetVelocity(0, 10_000))
    host.board.set_hung(True)
    host.unsolicited.clear()
    assert host.send(p.GetStatus()) == []
    host.run(1.0)
    assert host.unsolicited == []
    assert host.board.command(0).mode is AxisMode.IDLE
    host.board.set_hung(False)
    axis = host.axis(0)
    assert axis.flags & A.KEEPALIVE_EXPIRED and axis.velocity_um_s == 0
    host.run(0.05)
    assert host.unsolicited


def test_version_mismatch_is_refused_but_estop_is_obeyed(homed: Host) -> None:
    host = homed
    out = host.board.feed(p.Frame(2, 5, p.MsgType.MOVE_ABS, p.MoveAbs(0, 1).payload()).encode(), 0)
    (frame,) = p.FrameDecoder().feed(out)
    assert isinstance(frame, p.Frame) and frame.version == p.PROTOCOL_VERSION
    assert p.decode(frame) == p.Nack(p.MsgType.MOVE_ABS, E.VERSION_MISMATCH, p.NO_AXIS)
    host.board.feed(p.Frame(9, 6, p.MsgType.ESTOP).encode(), 0)
    assert host.status().board_flags & p.BoardFlag.ESTOP_LATCHED


def test_board_frames_sent_to_the_board_are_unknown_commands(host: Host) -> None:
    out = host.board.feed(p.Ack(p.MsgType.HOME).encode(3), 0.0)
    (frame,) = p.FrameDecoder().feed(out)
    assert isinstance(frame, p.Frame)
    assert p.decode(frame) == p.Nack(p.MsgType.ACK, E.UNKNOWN_COMMAND, p.NO_AXIS)


# ----------------------------------------------------------------------------- faults


def test_a_stall_faults_the_axis_until_reset(homed: Host) -> None:
    host = homed
    host.board.inject_stall(0)
    host.run(0.1)
    assert host.axis(0).fault is p.Fault.NONE  # armed: it stalls when it moves
    host.ok(p.MoveAbs(0, 50_000))
    host.run(0.05)
    axis = host.axis(0)
    assert axis.fault is p.Fault.STALL
    assert not axis.flags & (A.HOMED | A.MOVING)
    assert p.Event(p.EventCode.FAULT, 0, p.Fault.STALL) in host.events()
    assert host.refused(p.MoveAbs(0, 0)) is E.FAULT
    assert host.refused(p.Home(0, -1, HOMING_SPEED, 0)) is E.FAULT
    host.ok(p.MoveAbs(1, 1000))  # the other axis is unaffected
    host.ok(p.Reset())
    assert host.axis(0).fault is p.Fault.NONE
    assert host.refused(p.MoveAbs(0, 0)) is E.NOT_HOMED
    host.home(0)
    host.ok(p.MoveAbs(0, 1000))


def test_a_driver_fault_stops_the_axis_at_once(homed: Host) -> None:
    host = homed
    host.ok(p.SetVelocity(1, 10_000))
    host.run(0.1)
    host.board.inject_fault(1, p.Fault.DRIVER)
    axis = host.axis(1)
    assert axis.fault is p.Fault.DRIVER and axis.velocity_um_s == 0
    assert host.refused(p.SetVelocity(1, 10_000)) is E.FAULT


# ----------------------------------------------------------------------------- robustness

small = st.integers(-3, 3)
axis_ids = st.sampled_from([0, 1, 2, p.ALL_AXES])
speeds = st.sampled_from([0, 1, 5000, HOMING_SPEED, 20_000, 60_000, 0xFFFF_FFFF])
positions = st.sampled_from([-(1 << 31), -1, 0, 1, 1000, 30_000, 300_000, (1 << 31) - 1])
requests: st.SearchStrategy[p.Request] = st.one_of(
    st.just(p.Hello()),
    st.just(p.GetStatus()),
    st.builds(p.SetStream, st.sampled_from([0, 1, 100, 200, 201])),
    st.builds(p.SetKeepalive, st.sampled_from([0, 20, 250, 5000, 5001])),
    st.just(p.Estop()),
    st.just(p.Reset()),
    st.builds(p.Home, axis_ids, small, speeds, positions),
    st.builds(p.MoveAbs, axis_ids, positions, speeds),
    st.builds(p.MoveRel, axis_ids, positions, speeds),
    st.builds(p.SetVelocity, axis_ids, st.sampled_from([-60_000, -1000, 0, 1000, 20_000])),
    st.builds(p.Stop, axis_ids),
    st.builds(p.SetLimits, axis_ids, positions, positions),
    st.builds(p.SetMotion, axis_ids, speeds, speeds),
)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(requests, st.integers(0, 400)), max_size=25))
def test_any_request_sequence_gets_one_reply_each(steps: list[tuple[p.Request, int]]) -> None:
    host = Host()
    for request, wait_ms in steps:
        reply = host.request(request)  # exactly one, with the request's seq (Host checks)
        if isinstance(request, (p.Hello, p.GetStatus)):
            assert (
                type(reply)
                is {p.MsgType.HELLO: p.HelloInfo, p.MsgType.GET_STATUS: p.Status}[request.TYPE]
            )
        else:
            assert isinstance(reply, (p.Ack, p.Nack)) and reply.request == request.TYPE
        host.run(wait_ms / 1000, step_ms=20)
        for axis in host.status().axes:
            assert axis.flags & A.MOVING or axis.velocity_um_s == 0
            if axis.fault is not p.Fault.NONE:
                assert not axis.flags & A.HOMED


@settings(max_examples=60, deadline=None)
@given(st.binary(max_size=300))
def test_noise_never_breaks_the_board(noise: bytes) -> None:
    host = Host()
    host.receive(host.board.feed(noise, 0.0))  # whatever it answers decodes
    assert isinstance(host.request(p.Hello()), p.HelloInfo)


# ----------------------------------------------------------------------------- physics hooks


def test_the_physics_hook(homed: Host) -> None:
    host = homed
    host.ok(p.MoveAbs(0, 40_000))
    host.run(0.2)
    command = host.board.command(0)
    assert command.mode is AxisMode.POSITION and command.velocity_um_s > 0
    zero = host.board.position_um(0) - host.axis(0).position_um
    assert command.target_um == pytest.approx(zero + 40_000, abs=1)
    # the carriage is held back (contact): the measured position wins, the move goes on
    host.board.set_measured_position(0, zero + 1000)
    assert host.axis(0).position_um == 1000
    host.run_until(lambda: not moving(host, 0), 5.0)
    assert host.axis(0).position_um == 40_000
    assert host.board.command(0) == type(command)(AxisMode.IDLE, 0.0, None)


def test_config_is_validated() -> None:
    with pytest.raises(ValidationError, match="speed_um_s"):
        AxisConfig(name="x", travel_um=1000, speed_um_s=10**6)
    with pytest.raises(ValidationError, match="start_um"):
        AxisConfig(name="x", travel_um=1000, start_um=2000)
    with pytest.raises(ValidationError, match="keepalive_ms"):
        BoardConfig(keepalive_ms=5)


def test_the_motion_model_is_deterministic() -> None:
    def trace() -> list[float]:
        host = Host()
        host.home(0)
        host.ok(p.MoveAbs(0, 12_345))
        host.run(0.3, step_ms=3)
        return [host.board.position_um(0), host.board.command(0).velocity_um_s]

    assert trace() == trace()


# ----------------------------------------------------------------------------- over a pty


@pytest.fixture
def pty_board() -> Iterator[PtyDevice[StepperBoard]]:
    """The board behind a pseudo-terminal (the sim's own pty shell), ticked every 2 ms."""
    axes = tuple(a.model_copy(update={"start_um": 2000.0}) for a in BoardConfig().axes)
    with PtyDevice(StepperBoard(BoardConfig(axes=axes)), name="stepper-test") as pty:
        yield pty


class SerialHost:
    """A minimal client over pyserial, the way the linear driver will talk."""

    def __init__(self, port: serial.Serial) -> None:
        self.port = port
        self.decoder = p.FrameDecoder()
        self.seq = 0
        self.stream: list[p.StatusStream] = []
        self.pending: deque[p.Frame | p.CorruptFrame] = deque()

    def read_frames(
        self, until: Callable[[p.Frame | p.CorruptFrame], bool], timeout: float
    ) -> p.Frame | p.CorruptFrame:
        """The first frame received that ``until`` accepts; stream frames are kept."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if not self.pending:
                self.pending.extend(self.decoder.feed(self.port.read(self.port.in_waiting or 1)))
            while self.pending:
                frame = self.pending.popleft()
                if isinstance(frame, p.Frame) and frame.type == p.MsgType.STATUS_STREAM:
                    message = p.decode_board(frame)
                    assert isinstance(message, p.StatusStream)
                    self.stream.append(message)
                if until(frame):
                    return frame
        raise AssertionError("no reply")

    def request(self, message: p.Request) -> p.BoardMessage:
        self.seq = (self.seq + 1) % 0x100
        seq = self.seq
        self.port.write(message.encode(seq))
        frame = self.read_frames(lambda f: f.seq == seq and f.type in REPLY_TYPES, 1.0)
        assert isinstance(frame, p.Frame)
        return p.decode_board(frame)

    def status(self) -> p.Status:
        reply = self.request(p.GetStatus())
        assert isinstance(reply, p.Status)
        return reply


def test_the_board_over_a_pty_with_pyserial(pty_board: PtyDevice[StepperBoard]) -> None:
    with serial.Serial(pty_board.port, baudrate=921_600, timeout=0.01) as port:
        host = SerialHost(port)
        port.write(b"\x00")
        info = host.request(p.Hello())
        assert isinstance(info, p.HelloInfo) and len(info.axes) == 2
        assert host.request(p.MoveAbs(0, 1000)) == p.Nack(p.MsgType.MOVE_ABS, E.NOT_HOMED, 0)
        assert host.request(p.SetStream(100)) == p.Ack(p.MsgType.SET_STREAM)
        assert host.request(p.Home(0, -1, HOMING_SPEED, 0)) == p.Ack(p.MsgType.HOME)
        host.read_frames(
            lambda f: isinstance(f, p.Frame) and p.decode(f) == p.Event(p.EventCode.HOMED, 0), 2.0
        )
        assert host.request(p.MoveAbs(0, 3000)) == p.Ack(p.MsgType.MOVE_ABS)
        # a corrupted request: NACK BAD_CRC, and the link goes on
        body = bytearray(p.MoveAbs(0, 5000).frame(200).body())
        body[5] ^= 0x01
        port.write(b"garbage" + p.wrap(bytes(body)))
        nack = host.read_frames(lambda f: f.type == p.MsgType.NACK, 1.0)
        assert isinstance(nack, p.Frame)
        assert p.decode(nack) == p.Nack(p.MsgType.MOVE_ABS, E.BAD_CRC, p.NO_AXIS)
        host.stream.clear()
        started = time.monotonic()
        while time.monotonic() - started < 3.0:
            status = host.status()
            if not status.axes[0].flags & A.MOVING:
                break
        elapsed = time.monotonic() - started
        assert status.axes[0].position_um == 3000 and status.axes[0].flags & A.HOMED
        assert status.rx_crc_errors == 1 and status.rx_dropped == 1
        # the stream ran alongside the requests at about its rate (loose: a loaded machine)
        assert 0.2 * 100 * elapsed - 2 <= len(host.stream) <= 100 * elapsed + 3
        # a reply the board sends damaged: the host sees a CRC error and retransmits
        with pty_board.exclusive() as board:
            board.corrupt_next()
        port.write(p.MoveRel(1, 0).encode(201))
        bad = host.read_frames(lambda f: isinstance(f, p.CorruptFrame), 1.0)
        assert bad.seq == 201
        port.write(p.MoveRel(1, 0).encode(201))
        again = host.read_frames(lambda f: f.seq == 201 and f.type in REPLY_TYPES, 1.0)
        assert isinstance(again, p.Frame)
        assert p.decode(again) == p.Nack(p.MsgType.MOVE_REL, E.NOT_HOMED, 1)
    # the port vanishes and comes back: the board keeps its state
    pty_board.disconnect()
    pty_board.reconnect()
    with serial.Serial(pty_board.port, baudrate=921_600, timeout=0.01) as port:
        host = SerialHost(port)
        port.write(b"\x00")
        assert isinstance(host.request(p.Hello()), p.HelloInfo)
        assert host.status().axes[0].position_um == 3000
    assert pty_board.error is None
