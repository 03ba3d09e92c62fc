"""In-process transport: delivery is synchronous, in the publisher's thread, in order.

Several :class:`MemoryTransport` objects on one :class:`MemoryNetwork` behave like separate
Zenoh sessions on one network, so a whole trial can run in one process, in lockstep.
Key matching uses Zenoh's own key-expression rules. As with Zenoh, a callback that raises
is logged and the others (and later samples) are still delivered: a receiver's bug never
propagates into the publisher.
"""

from __future__ import annotations

import itertools
import logging
import threading
from typing import Any

import zenoh

from bris.shared.bus.transport import (
    Closeable,
    Closer,
    LivelinessCallback,
    Qos,
    RawSample,
    SampleCallback,
)
from bris.shared.clock import Clock, WallClock

log = logging.getLogger(__name__)


class MemoryNetwork:
    def __init__(self, clock: Clock | None = None) -> None:
        self.clock = clock or WallClock()
        self._lock = threading.RLock()
        self._ids = itertools.count()
        self._subscribers: dict[int, tuple[zenoh.KeyExpr, SampleCallback]] = {}
        self._tokens: dict[int, str] = {}
        self._watchers: dict[int, tuple[zenoh.KeyExpr, LivelinessCallback]] = {}
        #: key → the callbacks subscribed to it; cleared whenever a subscription changes
        #: (matching every subscriber's key expression on every sample dominated lockstep).
        self._targets: dict[str, list[SampleCallback]] = {}

    def deliver(self, key: str, payload: bytes, encoding: str, message: object = None) -> None:
        sample = RawSample(
            key,
            bytes(payload),
            encoding,
            self.clock.now_ns(),
            self.clock.monotonic_ns(),
            message,
        )
        with self._lock:
            targets = self._targets.get(key)
            if targets is None:
                key_expr = zenoh.KeyExpr(key)
                targets = [
                    cb for expr, cb in self._subscribers.values() if expr.intersects(key_expr)
                ]
                self._targets[key] = targets
        for callback in targets:
            try:
                callback(sample)
            except Exception:  # like Zenoh's dispatch: log, deliver to the rest
                log.exception("subscriber callback failed on %s", key)

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Closeable:
        ident = next(self._ids)
        with self._lock:
            self._subscribers[ident] = (zenoh.KeyExpr(key_expr), callback)
            self._targets.clear()
        return Closer(lambda: self._forget(self._subscribers, ident))

    def has_subscribers(self, key: str) -> bool:
        key_expr = zenoh.KeyExpr(key)
        with self._lock:
            return any(expr.intersects(key_expr) for expr, _ in self._subscribers.values())

    def declare_token(self, key: str) -> Closeable:
        ident = next(self._ids)
        with self._lock:
            self._tokens[ident] = key
        self._notify(key, alive=True)

        def undeclare() -> None:
            with self._lock:
                present = self._tokens.pop(ident, None) is not None
            if present:
                self._notify(key, alive=False)

        return Closer(undeclare)

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Closeable:
        ident = next(self._ids)
        expr = zenoh.KeyExpr(key_expr)
        with self._lock:
            self._watchers[ident] = (expr, callback)
            present = [k for k in self._tokens.values() if expr.intersects(zenoh.KeyExpr(k))]
        for key in present:
            _call_liveliness(callback, key, alive=True)
        return Closer(lambda: self._forget(self._watchers, ident))

    def _notify(self, key: str, *, alive: bool) -> None:
        key_expr = zenoh.KeyExpr(key)
        with self._lock:
            targets = [cb for expr, cb in self._watchers.values() if expr.intersects(key_expr)]
        for callback in targets:
            _call_liveliness(callback, key, alive=alive)

    def _forget(self, table: dict[int, Any], ident: int) -> None:
        with self._lock:
            table.pop(ident, None)
            self._targets.clear()


def _call_liveliness(callback: LivelinessCallback, key: str, *, alive: bool) -> None:
    try:
        callback(key, alive)
    except Exception:
        log.exception("liveliness callback failed on %s", key)


class _MemoryPublisher:
    def __init__(self, network: MemoryNetwork, key: str, encoding: str) -> None:
        self._network, self._key, self._encoding = network, key, encoding

    def put(self, payload: bytes) -> None:
        self._network.deliver(self._key, payload, self._encoding)

    def put_decoded(self, payload: bytes, message: object) -> None:
        """``put``, handing in-process subscribers the message itself (see RawSample)."""
        self._network.deliver(self._key, payload, self._encoding, message)

    def has_subscribers(self) -> bool:
        return self._network.has_subscribers(self._key)

    def close(self) -> None:
        pass


class MemoryTransport:
    """One "session" on a :class:`MemoryNetwork`; closing it drops its declarations."""

    def __init__(self, network: MemoryNetwork | None = None) -> None:
        self.network = network or MemoryNetwork()
        self._owned: list[Closeable] = []

    def publisher(self, key: str, encoding: str, qos: Qos) -> _MemoryPublisher:
        return _MemoryPublisher(self.network, key, encoding)

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Closeable:
        return self._own(self.network.subscribe(key_expr, callback))

    def put(self, key: str, payload: bytes, encoding: str, qos: Qos) -> None:
        self.network.deliver(key, payload, encoding)

    def declare_token(self, key: str) -> Closeable:
        return self._own(self.network.declare_token(key))

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Closeable:
        return self._own(self.network.watch_liveliness(key_expr, callback))

    def _own(self, handle: Closeable) -> Closeable:
        self._owned.append(handle)
        return handle

    def close(self) -> None:
        while self._owned:
            self._owned.pop().close()
