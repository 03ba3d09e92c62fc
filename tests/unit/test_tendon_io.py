"""The tendon driver's Sync Read receive never decodes a late reply as the current one."""

from __future__ import annotations

from bris.services.sim.wire.dynamixel_protocol import build_status
from bris.services.tendon_driver.dynamixel_io import LengthCheckedPacketHandler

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
