"""The typed bus: publish a model, subscribe by type. Transport-agnostic.

Receive path: transport callback → schema check → msgpack decode → pydantic validation →
hand-over (a callback, a latest-only slot, or a bounded queue). A sample that fails any
step is counted by reason and dropped; it never raises into the transport, never reaches
the core.
"""

from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from bris.schemas.base import Header, Message
from bris.schemas.topics import Topic, liveliness_key
from bris.shared import codec
from bris.shared.bus.transport import (
    QOS_BY_KIND,
    Closeable,
    Closer,
    LivelinessCallback,
    Qos,
    RawSample,
    SampleCallback,
    Transport,
)
from bris.shared.clock import Clock, WallClock

M = TypeVar("M", bound=Message)

log = logging.getLogger(__name__)


@dataclass
class StreamCounters:
    """Per-key counters; updated on the transport's thread, read by the service loop."""

    key: str
    direction: str  # "in" or "out"
    count: int = 0
    dropped: int = 0  # valid samples discarded: overwritten before read, or a full queue
    rejected: dict[codec.RejectReason, int] = field(default_factory=dict)
    last_mono_ns: int | None = None

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def reject(self, reason: codec.RejectReason) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1


class Publisher(Generic[M]):
    def __init__(self, bus: Bus, topic: Topic[M], key: str) -> None:
        self.topic = topic
        self.key = key
        self._bus = bus
        self._raw = bus.transport.publisher(key, codec.encoding_for(topic.model), bus.qos(topic))
        #: The memory transport's in-process path: subscribers share the (immutable) message.
        self._put_decoded: Callable[[bytes, object], None] | None = getattr(
            self._raw, "put_decoded", None
        )
        self._seq = 0
        self._lock = threading.Lock()
        self.counters = bus.counters(key, "out")

    def header(self) -> Header:
        """The next header: this publisher's sequence number, stamped now."""
        with self._lock:
            seq, self._seq = self._seq, self._seq + 1
        clock = self._bus.clock
        return Header(
            source=self._bus.source, seq=seq, stamp_ns=clock.now_ns(), mono_ns=clock.monotonic_ns()
        )

    def publish(self, message: M) -> None:
        if type(message) is not self.topic.model:
            raise TypeError(f"{self.key} carries {self.topic.model.__name__}, not {type(message)}")
        payload = codec.encode(message)
        if len(payload) > codec.MAX_PAYLOAD_BYTES:
            raise ValueError(f"{self.key}: {len(payload)} bytes exceeds the payload limit")
        if self._put_decoded is not None:
            self._put_decoded(payload, message)
        else:
            self._raw.put(payload)
        self.counters.count += 1
        self.counters.last_mono_ns = self._bus.clock.monotonic_ns()

    def send(self, **fields: object) -> M:
        """Build the message with the next header, publish it and return it."""
        message = self.topic.model(header=self.header(), **fields)
        self.publish(message)
        return message

    def has_subscribers(self) -> bool:
        return self._raw.has_subscribers()

    def close(self) -> None:
        self._raw.close()


class LatestReader(Generic[M]):
    """A ring of one: the newest valid message, for control loops."""

    def __init__(self, counters: StreamCounters) -> None:
        self._counters = counters
        self._lock = threading.Lock()
        self._message: M | None = None
        self._recv_mono_ns: int | None = None
        self._fresh = False

    def _put(self, message: M, raw: RawSample) -> None:
        with self._lock:
            if self._fresh:
                self._counters.dropped += 1
            self._message, self._recv_mono_ns, self._fresh = message, raw.recv_mono_ns, True

    def get(self) -> M | None:
        """The newest message (read or not)."""
        with self._lock:
            self._fresh = False
            return self._message

    def take(self) -> M | None:
        """The newest message if it arrived since the last read, else None."""
        with self._lock:
            if not self._fresh:
                return None
            self._fresh = False
            return self._message

    def age_ns(self, now_mono_ns: int) -> int | None:
        """Time since the newest message was received (None before the first)."""
        with self._lock:
            return None if self._recv_mono_ns is None else now_mono_ns - self._recv_mono_ns


class QueueReader(Generic[M]):
    """A bounded FIFO; when full the oldest is discarded and counted as dropped."""

    def __init__(self, counters: StreamCounters, maxlen: int) -> None:
        if maxlen < 1:
            raise ValueError("maxlen must be >= 1")
        self._counters = counters
        self._items: collections.deque[M] = collections.deque(maxlen=maxlen)
        self._lock = threading.Lock()
        self._ready = threading.Condition(self._lock)

    def _put(self, message: M, raw: RawSample) -> None:
        with self._lock:
            if len(self._items) == self._items.maxlen:
                self._counters.dropped += 1
            self._items.append(message)
            self._ready.notify()

    def pop(self, timeout_s: float | None = 0.0) -> M | None:
        with self._lock:
            if not self._items and timeout_s != 0.0:
                self._ready.wait(timeout_s)
            return self._items.popleft() if self._items else None

    def drain(self) -> list[M]:
        with self._lock:
            items = list(self._items)
            self._items.clear()
            return items

    def __len__(self) -> int:
        return len(self._items)


class _TypedFeed:
    """One decoded stream: transport samples in, validated messages to every reader."""

    def __init__(self, model: type[Message], counters: StreamCounters) -> None:
        self.model = model
        self.counters = counters
        self.schema_id = model.schema_id()
        self.readers: list[Callable[[Any, RawSample], None]] = []
        self.subscription: Closeable | None = None

    def on_raw(self, raw: RawSample) -> None:
        if codec.schema_id_of(raw.encoding) != self.schema_id:
            self.counters.reject(codec.RejectReason.UNKNOWN_SCHEMA)
            return
        message = raw.message
        if type(message) is not self.model:
            try:
                message = codec.decode(self.model, raw.payload)
            except codec.DecodeError as exc:
                self.counters.reject(exc.reason)
                return
        self.counters.count += 1
        self.counters.last_mono_ns = raw.recv_mono_ns
        for deliver in list(self.readers):
            try:
                deliver(message, raw)
            except Exception:  # one reader's bug must not starve the others
                log.exception("subscriber callback failed on %s", raw.key)

    def close(self) -> None:
        if self.subscription is not None:
            self.subscription.close()
            self.subscription = None


class Bus:
    """Typed publish/subscribe for one service (``source``) of one rig."""

    def __init__(
        self, transport: Transport, *, rig: str, source: str, clock: Clock | None = None
    ) -> None:
        self.transport = transport
        self.rig = rig
        self.source = source
        self.clock: Clock = clock or WallClock()
        self._streams: dict[tuple[str, str], StreamCounters] = {}
        self._handles: list[Closeable] = []
        self._feeds: dict[str, _TypedFeed] = {}
        self._lock = threading.Lock()

    # -- bookkeeping ---------------------------------------------------------------------

    def counters(self, key: str, direction: str) -> StreamCounters:
        with self._lock:
            found = self._streams.get((key, direction))
            if found is None:
                found = self._streams[(key, direction)] = StreamCounters(key, direction)
            return found

    def streams(self) -> list[StreamCounters]:
        with self._lock:
            return list(self._streams.values())

    @staticmethod
    def qos(topic: Topic[M]) -> Qos:
        return QOS_BY_KIND[topic.kind]

    def _own(self, handle: Closeable) -> Closeable:
        self._handles.append(handle)
        return handle

    # -- publishing ----------------------------------------------------------------------

    def publisher(self, topic: Topic[M], name: str | None = None) -> Publisher[M]:
        pub = Publisher(self, topic, topic.key(self.rig, name))
        self._own(pub)
        return pub

    def put_raw(self, key: str, payload: bytes, encoding: str, topic: Topic[M]) -> None:
        """Bytes as they are (replay, fault injection), with the QoS of ``topic``."""
        self.transport.put(key, payload, encoding, self.qos(topic))

    # -- subscribing ---------------------------------------------------------------------

    def subscribe(
        self, topic: Topic[M], callback: Callable[[M], None], name: str | None = None
    ) -> Closeable:
        return self._subscribe_typed(topic, lambda message, raw: callback(message), name)

    def latest(self, topic: Topic[M], name: str | None = None) -> LatestReader[M]:
        reader: LatestReader[M] = LatestReader(self._in_counters(topic, name))
        self._subscribe_typed(topic, reader._put, name)
        return reader

    def queue(self, topic: Topic[M], maxlen: int, name: str | None = None) -> QueueReader[M]:
        reader: QueueReader[M] = QueueReader(self._in_counters(topic, name), maxlen)
        self._subscribe_typed(topic, reader._put, name)
        return reader

    def subscribe_raw(self, key_expr: str, callback: SampleCallback) -> Closeable:
        """Undecoded samples (the recorder): bytes, encoding and receive times."""
        return self._own(self.transport.subscribe(key_expr, callback))

    def _in_key(self, topic: Topic[M], name: str | None) -> str:
        return topic.key(self.rig, name) if name is not None else topic.key_pattern(self.rig)

    def _in_counters(self, topic: Topic[M], name: str | None) -> StreamCounters:
        return self.counters(self._in_key(topic, name), "in")

    def _subscribe_typed(
        self,
        topic: Topic[M],
        deliver: Callable[[M, RawSample], None],
        name: str | None,
    ) -> Closeable:
        """Several readers of one key share one transport subscription: each sample is
        decoded, validated and counted once, then handed to every reader."""
        key_expr = self._in_key(topic, name)
        counters = self.counters(key_expr, "in")  # takes the lock itself
        with self._lock:
            feed = self._feeds.get(key_expr)
            if feed is None:
                feed = _TypedFeed(topic.model, counters)
                self._feeds[key_expr] = feed
                feed.subscription = self.transport.subscribe(key_expr, feed.on_raw)
            elif feed.model is not topic.model:
                raise TypeError(f"{key_expr} is already read as {feed.model.__name__}")
            feed.readers.append(deliver)

        def unsubscribe() -> None:
            with self._lock:
                feed.readers.remove(deliver)
                if feed.readers:
                    return
                del self._feeds[key_expr]
            feed.close()

        return self._own(Closer(unsubscribe))

    # -- liveliness ----------------------------------------------------------------------

    def declare_alive(self, service: str | None = None) -> Closeable:
        key = liveliness_key(self.rig, service or self.source)
        return self._own(self.transport.declare_token(key))

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Closeable:
        return self._own(self.transport.watch_liveliness(key_expr, callback))

    def close(self) -> None:
        """Undeclares everything this bus declared, then closes the transport."""
        while self._handles:
            self._handles.pop().close()
        self.transport.close()
