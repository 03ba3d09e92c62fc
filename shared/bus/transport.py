"""What a typed bus needs from a transport: raw keyed bytes with an encoding, liveliness.

Two transports implement it: Zenoh (:mod:`bris.shared.bus.zenoh_transport`) and an
in-memory one for lockstep runs and tests (:mod:`bris.shared.bus.memory`). Both pass the
same contract tests (``tests/unit/test_bus_contract.py``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import NamedTuple, Protocol

from bris.schemas.topics import Kind


class Priority(StrEnum):
    REAL_TIME = "real_time"
    INTERACTIVE_HIGH = "interactive_high"
    DATA_HIGH = "data_high"
    DATA = "data"
    BACKGROUND = "background"


@dataclass(frozen=True)
class Qos:
    priority: Priority
    block_when_congested: bool
    express: bool


#: QoS by kind of stream, named once (DESIGN.md "Messages").
QOS_BY_KIND: dict[Kind, Qos] = {
    Kind.COMMAND: Qos(Priority.REAL_TIME, block_when_congested=True, express=True),
    Kind.SAFETY: Qos(Priority.REAL_TIME, block_when_congested=True, express=True),
    Kind.SENSOR: Qos(Priority.DATA_HIGH, block_when_congested=False, express=True),
    Kind.IMAGE: Qos(Priority.DATA, block_when_congested=False, express=False),
    Kind.STATE: Qos(Priority.DATA_HIGH, block_when_congested=False, express=False),
    Kind.DIAGNOSTIC: Qos(Priority.BACKGROUND, block_when_congested=False, express=False),
    Kind.TRUTH: Qos(Priority.DATA, block_when_congested=False, express=False),
}


class RawSample(NamedTuple):
    key: str
    payload: bytes
    encoding: str
    recv_ns: int  # wall clock at reception
    recv_mono_ns: int  # monotonic clock at reception
    #: In one process only (the memory transport): the message the payload encodes, which
    #: a typed subscriber of that model takes instead of decoding (messages are immutable:
    #: frozen, with private read-only arrays). Never set by Zenoh.
    message: object | None = None


class Closeable(Protocol):
    def close(self) -> None: ...


class Closer:
    """A handle that runs its action once, on the first close()."""

    def __init__(self, action: Callable[[], None]) -> None:
        self._action: Callable[[], None] | None = action

    def close(self) -> None:
        if self._action is not None:
            action, self._action = self._action, None
            action()


class RawPublisher(Protocol):
    def put(self, payload: bytes) -> None: ...

    def has_subscribers(self) -> bool: ...

    def close(self) -> None: ...


SampleCallback = Callable[[RawSample], None]
#: Called with the liveliness key and whether its token appeared (True) or vanished.
LivelinessCallback = Callable[[str, bool], None]


class Transport(Protocol):
    def publisher(self, key: str, encoding: str, qos: Qos) -> RawPublisher: ...

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Closeable: ...

    def put(self, key: str, payload: bytes, encoding: str, qos: Qos) -> None: ...

    def declare_token(self, key: str) -> Closeable: ...

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Closeable:
        """Reports tokens already present, then every change."""
        ...

    def close(self) -> None: ...
