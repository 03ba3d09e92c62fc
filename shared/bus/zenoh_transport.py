"""Zenoh 1.x transport. Callbacks only copy bytes out and hand over; no work happens here."""

from __future__ import annotations

import contextlib
import json
import logging
import time
from pathlib import Path
from typing import Any, Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field, model_validator

from bris.shared.bus.transport import (
    QOS_BY_KIND,
    Closeable,
    LivelinessCallback,
    Priority,
    Qos,
    RawSample,
    SampleCallback,
)

log = logging.getLogger(__name__)

_PRIORITY = {
    Priority.REAL_TIME: zenoh.Priority.REAL_TIME,
    Priority.INTERACTIVE_HIGH: zenoh.Priority.INTERACTIVE_HIGH,
    Priority.DATA_HIGH: zenoh.Priority.DATA_HIGH,
    Priority.DATA: zenoh.Priority.DATA,
    Priority.BACKGROUND: zenoh.Priority.BACKGROUND,
}


#: The priorities that carry DROP streams, whose queues ``drop_queue_batches`` sizes (a
#: Priority's value is its name in Zenoh's config).
DROP_PRIORITIES = tuple(
    sorted({q.priority.value for q in QOS_BY_KIND.values() if not q.block_when_congested})
)
#: The deepest transmit queue Zenoh 1.x takes (more, and the link's transport panics).
MAX_QUEUE_BATCHES = 16


#: A session's values for the fields below when neither its settings nor its config_file
#: set them: the embedded, loopback-only peer (no flag at all runs the whole stack so).
EMBEDDED_DEFAULTS: dict[str, Any] = {
    "mode": "peer",
    "listen": ("tcp/127.0.0.1:0",),
    "multicast_scouting": False,
}


class ZenohSettings(BaseModel):
    """How a service joins Zenoh. Without a config_file: the embedded, loopback-only peer.

    With a ``config_file`` (deploy/zenoh/*.json5) the file is the one source: a field left
    unset (None) takes the file's value, and the embedded default only where the file has
    none; a field set here (file, env ``BRIS__ZENOH__*`` or ``--set``) wins over the file.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    mode: Literal["peer", "client", "router"] | None = Field(
        default=None, description="None: the config_file's, else peer"
    )
    connect: tuple[str, ...] = Field(
        default=(), description="endpoints, e.g. tcp/127.0.0.1:7447; empty: the config_file's"
    )
    listen: tuple[str, ...] | None = Field(
        default=None,
        description="endpoints (empty: none); None: the config_file's, else tcp/127.0.0.1:0",
    )
    multicast_scouting: bool | None = Field(
        default=None, description="None: the config_file's, else off"
    )
    drop_wait_us: int | None = Field(
        default=50_000,
        ge=0,
        le=1_000_000,
        description=(
            "how long a DROP-congested sample waits for queue space before it is dropped; "
            "Zenoh's 1 ms default loses samples whenever a loaded host is late to schedule "
            "the transmit task, which the recorder's zero-loss goal cannot afford; the "
            "wait only starts once drop_queue_batches are full "
            "(None: the config_file's, else Zenoh's)"
        ),
    )
    drop_queue_batches: int | None = Field(
        default=MAX_QUEUE_BATCHES,
        ge=1,
        le=MAX_QUEUE_BATCHES,
        description=(
            "batches each link's transmit queue holds for the priorities of DROP streams "
            "(DROP_PRIORITIES); an express sample takes a batch of its own, so "
            "Zenoh's 2 hold two samples and a transmit task a loaded host schedules late "
            "loses the rest (None: the config_file's, else Zenoh's)"
        ),
    )
    config_file: Path | None = Field(
        default=None, description="a full Zenoh JSON5 config (deploy/zenoh/*); fields set win"
    )

    @model_validator(mode="before")
    @classmethod
    def _embedded_without_a_file(cls, data: Any) -> Any:
        # Without a file the fields read what the session gets (settings.mode == "peer"),
        # exactly as before the file-aware defaults.
        if isinstance(data, dict) and data.get("config_file") is None:
            unset = {k: v for k, v in EMBEDDED_DEFAULTS.items() if data.get(k) is None}
            return {**data, **unset}
        return data


def _unset_in(config: zenoh.Config, key: str, pristine: zenoh.Config) -> bool:
    """Whether a loaded config left ``key`` at Zenoh's own default (the file did not set it)."""
    return bool(config.get_json(key) == pristine.get_json(key))


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    if settings.config_file is not None:
        config = zenoh.Config.from_file(str(settings.config_file))
    else:
        config = zenoh.Config()
    pristine = zenoh.Config()
    given: dict[str, Any] = {
        "mode": settings.mode,
        "listen": None if settings.listen is None else list(settings.listen),
        "multicast_scouting": settings.multicast_scouting,
    }
    keys = {
        "mode": "mode",
        "listen": "listen/endpoints",
        "multicast_scouting": "scouting/multicast/enabled",
    }
    for name, key in keys.items():
        value = given[name]
        if value is None and _unset_in(config, key, pristine):
            default = EMBEDDED_DEFAULTS[name]
            value = list(default) if isinstance(default, tuple) else default
        if value is not None:
            config.insert_json5(key, json.dumps(value))
    if settings.connect:
        config.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    if settings.drop_wait_us is not None:
        config.insert_json5(
            "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
            json.dumps(settings.drop_wait_us),
        )
    if settings.drop_queue_batches is not None:
        for priority in DROP_PRIORITIES:
            config.insert_json5(
                f"transport/link/tx/queue/size/{priority}",
                json.dumps(settings.drop_queue_batches),
            )
    return config


class _Handle:
    def __init__(self, entity: Any) -> None:
        self._entity = entity

    def close(self) -> None:
        if self._entity is not None:
            with contextlib.suppress(zenoh.ZError):  # already gone with its session
                self._entity.undeclare()
            self._entity = None


class _ZenohPublisher:
    def __init__(self, publisher: zenoh.Publisher) -> None:
        self._publisher = publisher

    def put(self, payload: bytes) -> None:
        self._publisher.put(payload)

    def has_subscribers(self) -> bool:
        # zenoh 1.x returns a MatchingStatus object (always truthy; its stub says bool):
        # the answer is its .matching.
        status: Any = self._publisher.matching_status
        return bool(getattr(status, "matching", status))

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._publisher.undeclare()  # type: ignore[no-untyped-call]


def _zenoh_qos(qos: Qos) -> dict[str, Any]:
    return {
        "priority": _PRIORITY[qos.priority],
        "congestion_control": (
            zenoh.CongestionControl.BLOCK
            if qos.block_when_congested
            else zenoh.CongestionControl.DROP
        ),
        "express": qos.express,
    }


class ZenohTransport:
    def __init__(self, settings: ZenohSettings | None = None) -> None:
        zenoh.init_log_from_env_or("error")
        self.settings = settings or ZenohSettings()
        self.session = zenoh.open(zenoh_config(self.settings))

    def publisher(self, key: str, encoding: str, qos: Qos) -> _ZenohPublisher:
        pub = self.session.declare_publisher(
            key, encoding=zenoh.Encoding(encoding), **_zenoh_qos(qos)
        )
        return _ZenohPublisher(pub)

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Closeable:
        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            raw = RawSample(
                key=str(sample.key_expr),
                payload=sample.payload.to_bytes(),
                encoding=str(sample.encoding),
                recv_ns=time.time_ns(),
                recv_mono_ns=time.monotonic_ns(),
            )
            try:
                callback(raw)
            except Exception:  # a receiver bug must not kill Zenoh's dispatch thread
                log.exception("subscriber callback failed on %s", raw.key)

        return _Handle(self.session.declare_subscriber(key_expr, on_sample))

    def put(self, key: str, payload: bytes, encoding: str, qos: Qos) -> None:
        self.session.put(key, payload, encoding=zenoh.Encoding(encoding), **_zenoh_qos(qos))

    def declare_token(self, key: str) -> Closeable:
        return _Handle(self.session.liveliness().declare_token(key))

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Closeable:
        def on_change(sample: zenoh.Sample) -> None:
            try:
                callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness callback failed")

        sub = self.session.liveliness().declare_subscriber(key_expr, on_change, history=True)
        return _Handle(sub)

    def close(self) -> None:
        if not self.session.is_closed():
            self.session.close()  # type: ignore[no-untyped-call]
