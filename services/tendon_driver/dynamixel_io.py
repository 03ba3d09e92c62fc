"""The four tendon servos through the real ``dynamixel-sdk`` (Protocol 2.0), with bounded time.

Every call here either returns within a bound or raises:

- :class:`PortError` when the port itself fails: the SDK lets ``termios.error``, ``OSError``
  and pyserial's ``SerialException`` through (a vanished USB adapter, a closed pty). After
  one the SDK's ``is_using`` flag may be stuck, so the caller closes the port and reopens.
- :class:`CommError` when a transaction fails after its retries (no reply, corrupt reply,
  an error in the status packet).

Time bounds. The SDK's receive loops poll a non-blocking port until the packet timeout,
``tx_time_per_byte · length + 2 · LATENCY_TIMER + 2 ms`` (34 ms plus line time at the
SDK's default 16 ms latency timer). :class:`BoundedPortHandler` keeps that formula but
takes the latency timer from config (set it to the FTDI adapter's ``latency_timer``, 1 ms on
a tuned Jetson, see ``/sys/bus/usb-serial/devices/ttyUSB0/latency_timer``), measures it on
the monotonic clock (the SDK uses wall time, which NTP may step) and gives the port a write
timeout, so a device that stops draining cannot block a write forever (a pty whose reader
stalls does exactly that). Its ``readPort`` waits on the descriptor for a reply's bytes
instead of returning empty at once, so the SDK's receive loop no longer spins a core while
the servos answer (``bris bench drivers``: the driver's CPU 0.31 → 0.13 of a core). The
port is locked (``flock``, pyserial's ``exclusive``): a second driver on the same bus fails
to open instead of interleaving packets.

A late reply is never read as the answer to a later request: the SDK's Sync Read receive
(``readRx``) takes the first packet from the right id whatever its length, so a reply to an
earlier, timed-out Sync Read of another block (the present block's bytes read as the status
block, say) would decode as nonsense hardware-error bits. :class:`LengthCheckedPacketHandler`
skips any reply whose parameter count is not the one requested (counted as stale).

E-stop between packets. ``between`` (a hook of the caller's) runs before every packet the
driver sends (each attempt, each retry), so the caller can put the e-stop's Sync Writes on
the line between two packets of a longer exchange (start-up, a retry loop). ``urgent`` (an
event the caller sets when an e-stop arrives) also cuts the current receive wait short: as
soon as the line time of the replies asked for (``tx_time_per_byte · length``) plus
``reply_margin_ms`` (the servos' turnaround and return delays) has passed, so the e-stop's
packet cannot collide with a reply still on the half-duplex line; the wait for the USB
adapter's latency timer is what is skipped. The cut attempt does not count as a failure or
a retry: the hook runs and the same transaction goes again (a late reply to it is a reply
to the same request).

A Sync Read of four servos is bounded by one packet timeout: once it expires the SDK
reports every remaining servo's reply as timed out. A failed transaction is repeated up to
``retries`` times (counted in :attr:`DynamixelIO.retries`); a status packet's own error
(Access, Data Range, ...) is final, except a CRC error at the servo.

Start-up (:meth:`DynamixelIO.configure`): ping every id and check the model; torque off;
Bus Watchdog written 0 (a fired watchdog keeps the goals read-only); EEPROM (operating
mode, current limit, return delay) written only when it differs and only with the torque
off, each read back; Goal Current written 0 *after* the EEPROM (a change of operating mode
resets Goal Current to the Current Limit, e-Manual "Operating Mode(11)"), read back; Bus
Watchdog set, read back. Torque goes on afterwards through
:meth:`DynamixelIO.enable_torque`, which writes Goal Current 0 and re-arms the watchdog
first, so a servo never starts with a stale goal (a reboot, too, leaves Goal Current at the
Current Limit).
"""

from __future__ import annotations

import contextlib
import logging
import select
import termios
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import dynamixel_sdk as sdk
import serial
from dynamixel_sdk.protocol2_packet_handler import (  # status packet offsets
    PKT_ERROR,
    PKT_ID,
    PKT_LENGTH_H,
    PKT_LENGTH_L,
    PKT_PARAMETER0,
)

from bris.services.tendon_driver.core import (
    MODEL_NUMBER,
    OPERATING_MODE_CURRENT,
    WATCHDOG_TRIPPED,
    ServoReading,
    signed,
)

log = logging.getLogger(__name__)

T = TypeVar("T")

#: What the SDK (through pyserial) raises when the port itself goes away.
PORT_ERRORS: tuple[type[BaseException], ...] = (OSError, termios.error, serial.SerialException)

PROTOCOL_VERSION = 2.0
ERROR_NUMBER_MASK = 0x7F  # status error byte without the alert bit
ALERT_BIT = 0x80
#: Receive waits cut short by ``urgent`` in one call before it counts them as attempts.
MAX_INTERRUPTS = 4


class Address:
    """XM430-W210-T control table items the driver uses (address, size)."""

    RETURN_DELAY_TIME = (9, 1)
    OPERATING_MODE = (11, 1)
    CURRENT_LIMIT = (38, 2)
    TORQUE_ENABLE = (64, 1)
    HARDWARE_ERROR_STATUS = (70, 1)
    BUS_WATCHDOG = (98, 1)
    GOAL_CURRENT = (102, 2)
    PRESENT_CURRENT = (126, 2)
    PRESENT_VELOCITY = (128, 4)
    PRESENT_POSITION = (132, 4)


#: Sync read blocks: Torque Enable .. Hardware Error Status, and Present Current .. Position.
STATUS_BLOCK = (64, 7)
PRESENT_BLOCK = (126, 10)


class PortError(Exception):
    """The port failed (vanished, closed, unreadable)."""


class CommError(Exception):
    """A transaction failed after its retries."""

    def __init__(self, what: str, result: int, error: int = 0) -> None:
        self.what = what
        self.result = result
        self.error = error
        super().__init__(f"{what}: {describe(result, error)}")


class StartupError(Exception):
    """The servos answer but are not what the driver expects, or a write did not stick."""


def describe(result: int, error: int = 0) -> str:
    handler = sdk.PacketHandler(PROTOCOL_VERSION)
    text = str(handler.getTxRxResult(result)) if result != sdk.COMM_SUCCESS else "ok"
    if error & ERROR_NUMBER_MASK:
        text += " " + str(handler.getRxPacketError(error))
    return text


class LengthCheckedPacketHandler(sdk.Protocol2PacketHandler):  # type: ignore[misc]
    """Protocol 2.0 whose Sync Read receive accepts only a reply of the requested length
    from the requested id; any other complete packet is stale and skipped (see the module
    notes). The packet timeout still bounds the wait."""

    def __init__(self) -> None:
        super().__init__()
        #: Complete, valid replies skipped because they answered another request.
        self.stale_replies = 0

    def readRx(  # noqa: N802 - SDK name
        self, port: Any, dxl_id: int, length: int
    ) -> tuple[list[int], int, int]:
        while True:
            packet, result = self.rxPacket(port, False)
            if result != sdk.COMM_SUCCESS:
                return [], int(result), 0
            # LENGTH counts the instruction, the error byte and the CRC besides the data.
            data_length = sdk.DXL_MAKEWORD(packet[PKT_LENGTH_L], packet[PKT_LENGTH_H]) - 4
            if packet[PKT_ID] == dxl_id and data_length == length:
                start = PKT_PARAMETER0 + 1
                return list(packet[start : start + length]), int(result), int(packet[PKT_ERROR])
            self.stale_replies += 1


class BoundedPortHandler(sdk.PortHandler):  # type: ignore[misc]
    """The SDK's port handler with a configurable latency timer, a monotonic clock and a
    write timeout (see the module notes)."""

    def __init__(
        self,
        port_name: str,
        latency_timer_ms: float,
        write_timeout_s: float,
        *,
        urgent: threading.Event | None = None,
        reply_margin_ms: float = 1.0,
    ) -> None:
        super().__init__(port_name)
        self.latency_timer_ms = latency_timer_ms
        self.write_timeout_s = write_timeout_s
        self.urgent = urgent
        self.reply_margin_ms = reply_margin_ms
        #: the replies' line time plus the margin: after it the line is quiet
        self.line_time_ms = 0.0
        #: a receive wait was cut short by ``urgent`` (the caller resets it)
        self.interrupted = False
        #: longest single wait for a reply's bytes (``readPort``): how late ``urgent`` is seen
        self.wait_slice_s = 0.0005

    def setPacketTimeout(self, packet_length: int) -> None:  # noqa: N802 - SDK name
        self.packet_start_time = self.getCurrentTime()
        self.line_time_ms = self.tx_time_per_byte * packet_length + self.reply_margin_ms
        self.packet_timeout = (
            self.tx_time_per_byte * packet_length + self.latency_timer_ms * 2.0 + 2.0
        )

    def setPacketTimeoutMillis(self, msec: float) -> None:  # noqa: N802 - SDK name
        self.packet_start_time = self.getCurrentTime()
        self.line_time_ms = msec
        self.packet_timeout = msec

    def isPacketTimeout(self) -> bool:  # noqa: N802 - SDK name
        urgent = self.urgent
        if (
            urgent is not None
            and urgent.is_set()
            and self.getTimeSinceStart() > min(self.line_time_ms, self.packet_timeout)
        ):
            self.interrupted = True
            self.packet_timeout = 0
            return True
        return bool(super().isPacketTimeout())

    def getCurrentTime(self) -> float:  # noqa: N802 - SDK name
        return time.monotonic_ns() / 1e6

    def readPort(self, length: int) -> bytes:  # noqa: N802 - SDK name
        """What the port holds, up to ``length`` bytes; if nothing yet, wait for bytes first.

        The SDK's receive loops call this back to back until their packet timeout, on a
        port opened non-blocking: a read returning nothing at once spins a core for the
        whole wait for a reply (on a 2-core machine, CPU the MPC and the supervisor need).
        So an empty read waits on the descriptor (``select``) until bytes come, to the
        packet's deadline at most, in slices of ``wait_slice_s`` so that an ``urgent`` set
        meanwhile is seen within one; once ``urgent`` is set, no longer than the replies'
        line time (the cut ``isPacketTimeout`` makes)."""
        data = bytes(self.ser.read(length))
        if data or not self.is_open:
            return data
        since_ms = self.getTimeSinceStart()
        until_ms = self.packet_timeout
        urgent = self.urgent
        if urgent is not None and urgent.is_set():
            until_ms = min(until_ms, self.line_time_ms)
        wait_s = min((until_ms - since_ms) / 1e3, self.wait_slice_s)
        if wait_s <= 0.0:
            return data
        try:
            select.select([self.ser.fileno()], [], [], wait_s)
        except (OSError, ValueError, AttributeError):  # no descriptor: poll as the SDK does
            return data
        return bytes(self.ser.read(length))

    def setupPort(self, cflag_baud: int) -> bool:  # noqa: N802 - SDK name
        ok = bool(super().setupPort(cflag_baud))
        try:
            self.ser.write_timeout = self.write_timeout_s
            # One driver per bus: a second process on the same port would interleave packets.
            self.ser.exclusive = True
        except BaseException:
            self.ser.close()
            self.is_open = False
            raise
        return ok


@dataclass(frozen=True, slots=True)
class ServoSettings:
    """What start-up writes into every servo."""

    current_limit_units: int
    watchdog_units: int
    return_delay_units: int  # 2 µs per unit


@dataclass(frozen=True, slots=True)
class StartupReport:
    """What start-up found: which servos had to be reconfigured, whose watchdog had fired."""

    models: tuple[int, ...]
    eeprom_written: tuple[int, ...]  # ids whose EEPROM was written
    watchdog_had_fired: tuple[int, ...]  # ids found with Bus Watchdog = -1
    hardware_error: tuple[int, ...]  # per servo, as found


class DynamixelIO:
    """The bus of ``ids``: open/close, start-up, the loop's sync reads and writes."""

    def __init__(
        self,
        port: str,
        baudrate: int,
        ids: Sequence[int],
        *,
        latency_timer_ms: float = 16.0,
        write_timeout_s: float = 0.1,
        retries: int = 2,
        between: Callable[[], None] | None = None,
        urgent: threading.Event | None = None,
        reply_margin_ms: float = 1.0,
    ) -> None:
        self.port_name = port
        self.between = between
        self.urgent = urgent
        self.reply_margin_ms = reply_margin_ms
        self._in_between = False
        #: receive waits cut short by ``urgent``, since this object was made
        self.interrupts = 0
        self.baudrate = baudrate
        self.ids = tuple(ids)
        self.latency_timer_ms = latency_timer_ms
        self.write_timeout_s = write_timeout_s
        self.max_retries = retries
        #: Transactions repeated after a failure, since this object was made.
        self.retries = 0
        self._port: BoundedPortHandler | None = None
        self._packet = LengthCheckedPacketHandler()
        self._status: Any = None
        self._present: Any = None
        self._watchdog: Any = None
        self._goal: Any = None
        self._torque: Any = None

    @property
    def stale_replies(self) -> int:
        """Late replies skipped since this object was made (see the module notes)."""
        return int(self._packet.stale_replies)

    # ---------------------------------------------------------------- port
    @property
    def is_open(self) -> bool:
        return self._port is not None

    def open(self) -> None:
        """Open the port; :class:`PortError` if it cannot be."""
        self.close()
        port = BoundedPortHandler(
            self.port_name,
            self.latency_timer_ms,
            self.write_timeout_s,
            urgent=self.urgent,
            reply_margin_ms=self.reply_margin_ms,
        )
        try:
            if not port.openPort() or not port.setBaudRate(self.baudrate):
                raise PortError(f"cannot open {self.port_name} at {self.baudrate} baud")
        except PORT_ERRORS as exc:
            raise PortError(f"cannot open {self.port_name}: {exc}") from exc
        self._port = port
        self._status = sdk.GroupSyncRead(port, self._packet, *STATUS_BLOCK)
        self._present = sdk.GroupSyncRead(port, self._packet, *PRESENT_BLOCK)
        self._watchdog = sdk.GroupSyncRead(port, self._packet, *Address.BUS_WATCHDOG)
        for servo_id in self.ids:
            self._status.addParam(servo_id)
            self._present.addParam(servo_id)
            self._watchdog.addParam(servo_id)
        self._goal = sdk.GroupSyncWrite(port, self._packet, *Address.GOAL_CURRENT)
        self._torque = sdk.GroupSyncWrite(port, self._packet, *Address.TORQUE_ENABLE)

    def close(self) -> None:
        port, self._port = self._port, None
        if port is not None and port.ser is not None:
            with contextlib.suppress(*PORT_ERRORS, AttributeError, TypeError):
                port.closePort()

    def _require(self) -> BoundedPortHandler:
        if self._port is None:
            raise PortError(f"{self.port_name} is not open")
        return self._port

    def _between(self) -> None:
        """The caller's hook, before a packet goes out (never from within itself)."""
        if self.between is None or self._in_between:
            return
        self._in_between = True
        try:
            self.between()
        finally:
            self._in_between = False

    def _guard(self, call: Callable[[], T]) -> T:
        """Run an SDK call (the ``between`` hook first); a port failure becomes
        :class:`PortError`."""
        self._require()
        self._between()
        port = self._require()  # the hook may have lost the port
        port.is_using = False  # single-threaded: a stuck flag only follows an exception
        port.interrupted = False
        try:
            return call()
        except PORT_ERRORS as exc:
            raise PortError(f"{self.port_name}: {type(exc).__name__}: {exc}") from exc

    def _was_interrupted(self) -> bool:
        port = self._port
        if port is None or not port.interrupted:
            return False
        port.interrupted = False
        self.interrupts += 1
        return True

    def _retrying(self, what: str, attempt: Callable[[], tuple[int, int, T]]) -> T:
        """Up to 1 + retries attempts of (result, error, value); errors in the status byte
        other than CRC are final (retrying a refused write gets the same answer). An attempt
        whose wait ``urgent`` cut short is repeated without counting (up to
        ``MAX_INTERRUPTS``), the hook first."""
        result, error = sdk.COMM_TX_FAIL, 0
        n = interrupts = 0
        while n < 1 + self.max_retries:
            result, error, value = self._guard(attempt)
            if result != sdk.COMM_SUCCESS and self._was_interrupted():
                interrupts += 1
                if interrupts <= MAX_INTERRUPTS:
                    continue
            if result == sdk.COMM_SUCCESS:
                number = error & ERROR_NUMBER_MASK
                if number == 0:
                    return value
                if number != 3:  # CRC error at the servo: the instruction was garbled
                    break
            n += 1
            if n < 1 + self.max_retries:
                self.retries += 1
        raise CommError(what, result, error)

    # ---------------------------------------------------------------- single transactions
    def ping(self, servo_id: int) -> int:
        port = self._require()

        def attempt() -> tuple[int, int, int]:
            model, result, error = self._packet.ping(port, servo_id)
            return result, error & ERROR_NUMBER_MASK, int(model)

        return self._retrying(f"ping id {servo_id}", attempt)

    def read(self, servo_id: int, item: tuple[int, int]) -> int:
        """An item's unsigned value."""
        port = self._require()
        address, size = item
        readers = {
            1: self._packet.read1ByteTxRx,
            2: self._packet.read2ByteTxRx,
            4: self._packet.read4ByteTxRx,
        }

        def attempt() -> tuple[int, int, int]:
            value, result, error = readers[size](port, servo_id, address)
            return result, error & ERROR_NUMBER_MASK, int(value)

        return self._retrying(f"read {address} of id {servo_id}", attempt)

    def write(
        self, servo_id: int, item: tuple[int, int], value: int, *, verify: bool = True
    ) -> None:
        """Write an item (and read it back); :class:`CommError` or :class:`StartupError`."""
        port = self._require()
        address, size = item
        writers = {
            1: self._packet.write1ByteTxRx,
            2: self._packet.write2ByteTxRx,
            4: self._packet.write4ByteTxRx,
        }
        raw = value & ((1 << (8 * size)) - 1)

        def attempt() -> tuple[int, int, None]:
            result, error = writers[size](port, servo_id, address, raw)
            return result, error & ERROR_NUMBER_MASK, None

        self._retrying(f"write {value} to {address} of id {servo_id}", attempt)
        if verify:
            back = self.read(servo_id, item)
            if back != raw:
                raise StartupError(
                    f"id {servo_id}: wrote {value} to address {address}, read back {back}"
                )

    def reboot(self, servo_id: int) -> None:
        port = self._require()

        def attempt() -> tuple[int, int, None]:
            result, error = self._packet.reboot(port, servo_id)
            return result, error & ERROR_NUMBER_MASK, None

        self._retrying(f"reboot id {servo_id}", attempt)

    # ---------------------------------------------------------------- start-up
    def configure(self, settings: ServoSettings) -> StartupReport:
        """Everything before torque on (see the module notes). Leaves every servo torque-off."""
        models = tuple(self._model(i) for i in self.ids)
        for servo_id in self.ids:
            self.write(servo_id, Address.TORQUE_ENABLE, 0)
        fired = tuple(i for i in self.ids if self.read(i, Address.BUS_WATCHDOG) == WATCHDOG_TRIPPED)
        for servo_id in self.ids:
            # A fired watchdog keeps the goals read-only until it is written 0.
            self.write(servo_id, Address.BUS_WATCHDOG, 0)
        written: list[int] = []
        for servo_id in self.ids:
            changed = self._ensure(servo_id, Address.OPERATING_MODE, OPERATING_MODE_CURRENT)
            changed |= self._ensure(servo_id, Address.CURRENT_LIMIT, settings.current_limit_units)
            changed |= self._ensure(
                servo_id, Address.RETURN_DELAY_TIME, settings.return_delay_units
            )
            if changed:
                written.append(servo_id)
        for servo_id in self.ids:
            # After a mode change Goal Current equals the Current Limit: zero it before any
            # torque comes on.
            self.write(servo_id, Address.GOAL_CURRENT, 0)
            self.write(servo_id, Address.BUS_WATCHDOG, settings.watchdog_units)
        errors = tuple(self.read(i, Address.HARDWARE_ERROR_STATUS) for i in self.ids)
        return StartupReport(models, tuple(written), fired, errors)

    def _model(self, servo_id: int) -> int:
        """The model a ping reports; asked twice before it counts as wrong (a late status
        packet from before a reconnect can pass for the ping's answer: same id, no check of
        what it answers)."""
        model = self.ping(servo_id)
        if model != MODEL_NUMBER:
            model = self.ping(servo_id)
        if model != MODEL_NUMBER:
            raise StartupError(f"id {servo_id} is model {model}, not an XM430-W210 (1030)")
        return model

    def _ensure(self, servo_id: int, item: tuple[int, int], value: int) -> bool:
        """Write an EEPROM item only if it differs (EEPROM wears); True if written."""
        if self.read(servo_id, item) == value:
            return False
        log.info("id %d: writing %d to EEPROM address %d", servo_id, value, item[0])
        self.write(servo_id, item, value)
        return True

    def rearm(self, servo_id: int, watchdog_units: int) -> None:
        """Bus Watchdog 0 (clears a fired one and unlocks the goals), Goal Current 0, then the
        watchdog armed again; each read back."""
        self.write(servo_id, Address.BUS_WATCHDOG, 0)
        self.write(servo_id, Address.GOAL_CURRENT, 0)
        self.write(servo_id, Address.BUS_WATCHDOG, watchdog_units)

    def enable_torque(self, servo_id: int, watchdog_units: int) -> None:
        """Goal Current 0 and the watchdog armed (re-armed if it fired), then Torque Enable 1.
        A rebooted servo comes back with Goal Current = Current Limit: this zeroes it first."""
        if self.read(servo_id, Address.BUS_WATCHDOG) != watchdog_units:
            self.rearm(servo_id, watchdog_units)
        else:
            self.write(servo_id, Address.GOAL_CURRENT, 0)
        self.write(servo_id, Address.TORQUE_ENABLE, 1)

    # ---------------------------------------------------------------- the loop
    def write_goals(self, goal_units: Sequence[int]) -> None:
        """One Sync Write of Goal Current to every servo (broadcast: no reply, no retry)."""
        self._sync_write(self._goal, goal_units, 2)

    def write_torque(self, enabled: Sequence[tuple[int, bool]]) -> None:
        """One Sync Write of Torque Enable to the (id, on) pairs given."""
        group = self._torque
        self._require()
        group.clearParam()
        for servo_id, on in enabled:
            group.addParam(servo_id, [1 if on else 0])
        self._guard(group.txPacket)
        group.clearParam()

    def _sync_write(self, group: Any, values: Sequence[int], size: int) -> None:
        self._require()
        group.clearParam()
        for servo_id, value in zip(self.ids, values, strict=True):
            raw = value & ((1 << (8 * size)) - 1)
            group.addParam(servo_id, [(raw >> (8 * k)) & 0xFF for k in range(size)])
        result = self._guard(group.txPacket)
        if result != sdk.COMM_SUCCESS:
            raise CommError("sync write", int(result))

    def _sync_read(self, what: str, group: Any) -> None:
        def attempt() -> tuple[int, int, None]:
            return int(group.txRxPacket()), 0, None

        self._retrying(what, attempt)

    def read_state(self) -> tuple[ServoReading, ...]:
        """Two Sync Reads: Torque Enable .. Hardware Error, then Present Current .. Position."""
        self._sync_read("sync read status", self._status)
        self._sync_read("sync read present", self._present)
        out: list[ServoReading] = []
        status, present = self._status, self._present
        try:
            for servo_id in self.ids:
                out.append(
                    ServoReading(
                        torque_enabled=status.getData(servo_id, *Address.TORQUE_ENABLE) == 1,
                        hardware_error=int(
                            status.getData(servo_id, *Address.HARDWARE_ERROR_STATUS)
                        ),
                        current_units=signed(
                            present.getData(servo_id, *Address.PRESENT_CURRENT), 2
                        ),
                        velocity_units=signed(
                            present.getData(servo_id, *Address.PRESENT_VELOCITY), 4
                        ),
                        position_ticks=signed(
                            present.getData(servo_id, *Address.PRESENT_POSITION), 4
                        ),
                    )
                )
        except IndexError:  # a cut-short reply: the SDK indexes past the data it got
            raise CommError("sync read state (incomplete reply)", sdk.COMM_RX_CORRUPT) from None
        return tuple(out)

    def read_watchdogs(self) -> tuple[int, ...]:
        """Bus Watchdog of every servo (0xFF: it fired)."""
        self._sync_read("sync read watchdog", self._watchdog)
        try:
            return tuple(int(self._watchdog.getData(i, *Address.BUS_WATCHDOG)) for i in self.ids)
        except IndexError:  # a cut-short reply, as in read_state
            raise CommError("sync read watchdog (incomplete reply)", sdk.COMM_RX_CORRUPT) from None

    def best_effort_slack(self, torque_off: bool = False) -> None:
        """Goal Current 0 to every servo (and torque off), ignoring every failure: the last
        thing tried before giving up on the bus or closing."""
        if self._port is None:
            return
        with contextlib.suppress(PortError, CommError, *PORT_ERRORS):
            self.write_goals([0] * len(self.ids))
        if torque_off:
            with contextlib.suppress(PortError, CommError, *PORT_ERRORS):
                self.write_torque([(i, False) for i in self.ids])
