"""The tendon driver's bus I/O: a late reply is never decoded as the current one, and an
e-stop goes out between packets, cutting a receive wait short."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from bris.services.sim.wire.dynamixel_bus import xm430_bus
from bris.services.sim.wire.dynamixel_protocol import build_status
from bris.services.sim.wire.pty_device import PtyDevice
from bris.services.tendon_driver.dynamixel_io import (
    STATUS_BLOCK,
    BoundedPortHandler,
    CommError,
    DynamixelIO,
    LengthCheckedPacketHandler,
)

STATUS_BLOCK_BYTES = 7  # Torque Enable .. Hardware Error Status
PRESENT_BLOCK_BYTES = 10  # Present Current .. Present Position


class FakePort:
    """Bytes waiting on the line; the packet timeout has passed once they are all read."""

    def __init__(self, data: bytes) -> None:
        self._data = bytearray(data)
        self.is_using = True

    def readPort(self, length: int) -> list[int]:  # noqa: N802 - SDK name
        chunk, self._data = self._data[:length], self._data[length:]
        return list(chunk)

    def isPacketTimeout(self) -> bool:  # noqa: N802 - SDK name
        return not self._data


def test_a_late_reply_of_another_block_is_skipped_not_decoded() -> None:
    late_present = build_status(1, 0, bytes(range(0xA0, 0xA0 + PRESENT_BLOCK_BYTES)))
    status = build_status(1, 0, bytes([1, 0, 0, 0, 0, 0, 0]))
    handler = LengthCheckedPacketHandler()
    data, result, error = handler.readRx(FakePort(late_present + status), 1, STATUS_BLOCK_BYTES)
    assert (result, error) == (0, 0)
    assert data == [1, 0, 0, 0, 0, 0, 0]  # hardware error (last byte) 0, not 0xA6
    assert handler.stale_replies == 1


def test_another_ids_reply_is_skipped_and_the_error_byte_kept() -> None:
    other = build_status(2, 0, bytes(STATUS_BLOCK_BYTES))
    mine = build_status(1, 0x80, bytes([1, 0, 0, 0, 0, 0, 0x20]))  # alert: overload
    handler = LengthCheckedPacketHandler()
    data, result, error = handler.readRx(FakePort(other + mine), 1, STATUS_BLOCK_BYTES)
    assert result == 0 and error == 0x80 and data[-1] == 0x20
    assert handler.stale_replies == 1


def test_only_stale_replies_time_out_with_no_data() -> None:
    late = build_status(1, 0, bytes(PRESENT_BLOCK_BYTES))
    handler = LengthCheckedPacketHandler()
    data, result, _ = handler.readRx(FakePort(late), 1, STATUS_BLOCK_BYTES)
    assert data == [] and result != 0
    assert handler.stale_replies == 1


# --- an e-stop between packets ------------------------------------------------------------

SYNC_READ = 0x82
SYNC_WRITE = 0x83


class EStopMidRead:
    """The emulated bus, but the first Sync Read is not answered: it "arrives" an e-stop
    instead (sets ``urgent``), as if the operator pressed it while the driver waited."""

    def __init__(self, urgent: threading.Event) -> None:
        self.bus = xm430_bus()
        self.urgent = urgent
        #: (instruction, first parameter byte) of every packet the servos heard
        self.heard: list[tuple[int, int]] = []
        self._muted_once = False

    def feed(self, data: bytes, now_s: float) -> bytes:
        packets = [
            (data[i + 7], data[i + 8]) for i in range(len(data) - 8) if data[i : i + 4] == HEADER
        ]
        self.heard += packets
        out = self.bus.feed(data, now_s)
        if not self._muted_once and any(inst == SYNC_READ for inst, _ in packets):
            self._muted_once = True
            self.urgent.set()
            return b""
        return out

    def tick(self, now_s: float) -> bytes:
        return self.bus.tick(now_s)


HEADER = b"\xff\xff\xfd\x00"


def test_an_estop_cuts_a_receive_wait_short_and_goes_out_between_packets(
    tmp_path: Path,
) -> None:
    urgent = threading.Event()
    device = EStopMidRead(urgent)
    written: list[str] = []

    def between() -> None:  # what the driver's shell does: the e-stop's two Sync Writes
        if urgent.is_set():
            urgent.clear()
            io.write_goals([0, 0, 0, 0])
            io.write_torque([(i, False) for i in io.ids])
            written.append("estop")

    with PtyDevice(device, link=tmp_path / "dxl", name="dxl-estop") as pty:
        # a long latency timer: the reply timeout (2 × 200 + 2 ms) cannot come first
        io = DynamixelIO(
            pty.port,
            1_000_000,
            (1, 2, 3, 4),
            latency_timer_ms=200.0,
            retries=0,
            between=between,
            urgent=urgent,
        )
        io.open()
        try:
            io.write_torque([(i, True) for i in io.ids])
            device.heard.clear()
            readings = io.read_state()  # no retries: only the cut wait is repeated
        finally:
            io.close()
    assert written == ["estop"]
    assert io.interrupts == 1 and io.retries == 0
    assert len(readings) == 4 and not any(r.torque_enabled for r in readings)
    # the Sync Read, the e-stop's Goal Current (102) and Torque Enable (64), the Sync Read again
    # (from the first Sync Read on: the torque-on write before it may be heard after the
    # ``clear`` above, the device runs on its own thread)
    heard = [p for p in device.heard if p[0] in (SYNC_READ, SYNC_WRITE)]
    first_read = heard.index((SYNC_READ, STATUS_BLOCK[0]))
    assert heard[first_read : first_read + 4] == [
        (SYNC_READ, STATUS_BLOCK[0]),
        (SYNC_WRITE, 102),
        (SYNC_WRITE, 64),
        (SYNC_READ, STATUS_BLOCK[0]),
    ]


def test_without_an_estop_a_missing_reply_still_fails_after_its_retries(tmp_path: Path) -> None:
    class Silent:
        def feed(self, data: bytes, now_s: float) -> bytes:
            return b""

        def tick(self, now_s: float) -> bytes:
            return b""

    calls: list[int] = []
    with PtyDevice(Silent(), link=tmp_path / "dxl", name="dxl-silent") as pty:
        io = DynamixelIO(
            pty.port,
            1_000_000,
            (1,),
            latency_timer_ms=1.0,
            retries=1,
            between=lambda: calls.append(1),
            urgent=threading.Event(),
        )
        io.open()
        try:
            with pytest.raises(CommError):
                io.ping(1)
        finally:
            io.close()
    assert io.retries == 1 and io.interrupts == 0
    assert len(calls) == 2  # the hook ran before each attempt


@pytest.fixture
def pty_port() -> Iterator[tuple[int, BoundedPortHandler]]:
    """A bare pty: the port handler on its slave end, the test writing to its master."""
    master, slave = os.openpty()
    port = BoundedPortHandler(os.ttyname(slave), latency_timer_ms=16.0, write_timeout_s=0.1)
    assert port.openPort() and port.setBaudRate(1_000_000)
    try:
        yield master, port
    finally:
        port.closePort()
        os.close(master)
        os.close(slave)


def test_an_empty_read_waits_for_the_reply_instead_of_returning_at_once(
    pty_port: tuple[int, BoundedPortHandler],
) -> None:
    master, port = pty_port
    port.wait_slice_s = 1.0  # one wait covers the reply's arrival
    port.setPacketTimeoutMillis(2000.0)
    timer = threading.Timer(0.05, os.write, (master, b"\xff\xff\xfd"))
    timer.start()
    began = time.monotonic()
    data = port.readPort(11)
    timer.join()
    assert data == b"\xff\xff\xfd"  # the SDK's own readPort would have returned b"" at once
    assert 0.04 <= time.monotonic() - began < 0.9  # woken by the bytes, not by the slice


def test_the_wait_ends_at_the_packet_deadline_and_at_once_on_an_urgent_estop(
    pty_port: tuple[int, BoundedPortHandler],
) -> None:
    _, port = pty_port
    port.wait_slice_s = 1.0
    port.setPacketTimeoutMillis(30.0)
    began = time.monotonic()
    assert port.readPort(11) == b""
    assert 0.02 <= time.monotonic() - began < 0.5  # the 30 ms deadline, not the 1 s slice
    port.urgent = threading.Event()
    port.urgent.set()
    port.latency_timer_ms = 200.0
    port.setPacketTimeout(11)  # a 402 ms timeout; the replies' line time ≈ 1 ms
    time.sleep(0.005)  # past the line time
    began = time.monotonic()
    assert port.readPort(11) == b""
    assert time.monotonic() - began < 0.2  # not the 0.4 s to the deadline
