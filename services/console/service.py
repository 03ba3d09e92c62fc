"""The ``console`` service: the operator's web page, live from the bus.

In (all latest-only, or small bounded queues for events): both cameras and perception's
overlay, the airway assessment, the procedure phase, the safety state, the backbone,
faults, every service's health and liveliness, and e-stops from anyone. Out: the e-stop
(:data:`Topics.ESTOP`, engage from any viewer unless ``estop_open`` is off; reset by an
operator) and phase confirmations (:data:`Topics.PHASE_REQUEST`, operators only).

The loop (``loop_hz``) moves what the callbacks handed over into the pure
:class:`~.core.ConsoleCore`, carries out queued operator actions, and at ``view_rate_hz``
hands the rendered view to the web server (:mod:`.web`), which pushes it to every page.
"""

from __future__ import annotations

import collections
import logging
import secrets
from typing import Any

from pydantic import Field, SecretStr, field_validator, model_validator

from bris.schemas.messages import Phase
from bris.schemas.topics import Topic, Topics, liveliness_pattern, service_from_liveliness_key
from bris.services.console.auth import NAME_PATTERN, AuthError, check_hash_format
from bris.services.console.core import ActionRefusedError, ConsoleCore, ConsoleLimits, Stream
from bris.services.console.web import (
    Action,
    ActionQueue,
    ConsoleApp,
    Hub,
    WebServer,
    WebSettings,
    hosts_for,
)
from bris.shared.bus import LatestReader
from bris.shared.service import LoopConfig, Runtime, ServiceDefinition

log = logging.getLogger("bris.console")

FAULT_QUEUE = 1024
HEALTH_QUEUE = 256
ESTOP_QUEUE = 64
LIVELINESS_QUEUE = 256

#: The topic behind each panel's slot.
STREAM_TOPIC: dict[Stream, Topic[Any]] = {
    Stream.FOB: Topics.CAMERA_FOB,
    Stream.OVERLAY: Topics.OVERLAY,
    Stream.MOUTHPIECE: Topics.CAMERA_MOUTHPIECE,
    Stream.ASSESSMENT: Topics.ASSESSMENT,
    Stream.PHASE: Topics.PHASE,
    Stream.SAFETY: Topics.SAFETY_STATE,
    Stream.BACKBONE: Topics.BACKBONE,
}


class ConsoleConfig(LoopConfig):
    loop_hz: float = Field(default=60.0, gt=0.0, le=1000.0)
    http_host: str = Field(default="127.0.0.1", min_length=1, description="address to serve on")
    http_port: int = Field(default=8080, ge=0, le=65535, description="0: any free port")
    view_rate_hz: float = Field(default=30.0, gt=0.0, le=120.0, description="page update rate")
    limits: ConsoleLimits = ConsoleLimits()
    operators: dict[str, str] = Field(
        default_factory=dict,
        description="operator name → scrypt hash (`bris console hash-password`); "
        "none: the console is read-only but for the e-stop",
    )
    session_secret: SecretStr | None = Field(
        default=None, description="signs session cookies; default: random per start"
    )
    session_ttl_s: float = Field(default=8 * 3600.0, gt=0.0, le=7 * 24 * 3600.0)
    estop_open: bool = Field(
        default=True, description="any viewer may engage the e-stop, as with a physical one"
    )
    cookie_secure: bool = Field(default=False, description="set behind an HTTPS proxy")
    allowed_hosts: tuple[str, ...] = Field(
        default=(),
        description="host names the page answers to; default: the loopback names when "
        "bound to loopback, any otherwise",
    )

    @field_validator("operators")
    @classmethod
    def _hashes(cls, value: dict[str, str]) -> dict[str, str]:
        for name, stored in value.items():
            if not NAME_PATTERN.match(name):
                raise ValueError(f"operator name {name!r}: letters, digits, _ . - only")
            try:
                check_hash_format(stored)
            except AuthError as exc:
                raise ValueError(f"operators.{name}: {exc}") from None
        return value

    @model_validator(mode="after")
    def _consistent(self) -> ConsoleConfig:
        if self.view_rate_hz > self.loop_hz:
            raise ValueError("view_rate_hz cannot exceed loop_hz")
        return self


def web_settings(config: ConsoleConfig) -> WebSettings:
    secret = (
        config.session_secret.get_secret_value().encode()
        if config.session_secret is not None
        else secrets.token_bytes(32)
    )
    return WebSettings(
        mode="live",
        operators=dict(config.operators),
        session_secret=secret,
        session_ttl_s=config.session_ttl_s,
        estop_open=config.estop_open,
        cookie_secure=config.cookie_secure,
        actions=frozenset({"estop", "reset", "phase"}),
        allowed_hosts=hosts_for(config.http_host, config.allowed_hosts),
    )


class ConsoleNode:
    def __init__(self, config: ConsoleConfig, runtime: Runtime) -> None:
        self._config = config
        bus = runtime.bus
        self._core = ConsoleCore(config.limits, mode="live")
        self._readers: dict[Stream, LatestReader[Any]] = {
            stream: bus.latest(topic) for stream, topic in STREAM_TOPIC.items()
        }
        self._counters = {
            stream: bus.counters(topic.key(bus.rig), "in") for stream, topic in STREAM_TOPIC.items()
        }
        self._faults = bus.queue(Topics.FAULT, maxlen=FAULT_QUEUE)
        self._health = bus.queue(Topics.HEALTH, maxlen=HEALTH_QUEUE)
        self._estops_seen = bus.queue(Topics.ESTOP, maxlen=ESTOP_QUEUE)
        self._alive: collections.deque[tuple[str, bool]] = collections.deque(
            maxlen=LIVELINESS_QUEUE
        )
        bus.watch_liveliness(
            liveliness_pattern(bus.rig), lambda key, alive: self._alive.append((key, alive))
        )
        self._estop = bus.publisher(Topics.ESTOP)
        self._phase_request = bus.publisher(Topics.PHASE_REQUEST)
        self._view_period_ns = round(1e9 / config.view_rate_hz)
        self._next_view_ns = runtime.clock.monotonic_ns()
        self._hub = Hub()
        self._actions = ActionQueue()
        app = ConsoleApp(web_settings(config), self._hub, self._actions).build()
        self._server = WebServer(app, self._hub, config.http_host, config.http_port)
        self.port = self._server.start()
        log.info("console on http://%s:%d/", config.http_host, self.port)

    @property
    def core(self) -> ConsoleCore:
        return self._core

    @property
    def hub(self) -> Hub:
        return self._hub

    @property
    def actions(self) -> ActionQueue:
        return self._actions

    def step(self, now_mono_ns: int) -> None:
        now = now_mono_ns
        core = self._core
        for stream, reader in self._readers.items():
            message = reader.take()
            if message is not None:
                age = reader.age_ns(now) or 0
                core.put(stream, message, now - age)
            core.set_rejected(stream, self._counters[stream].rejected_total, now)
        # Events carry no receive time through a queue; the loop runs at ~60 Hz, so "now"
        # is within a period of it.
        for fault in self._faults.drain():
            core.put_fault(fault, now)
        for health in self._health.drain():
            core.put_health(health, now)
        for estop in self._estops_seen.drain():
            core.put_estop(estop, now)
        while self._alive:
            key, alive = self._alive.popleft()
            core.put_alive(service_from_liveliness_key(key), alive)
        for action in self._actions.drain():
            self._perform(action, now)
        if now >= self._next_view_ns:
            self._next_view_ns = max(self._next_view_ns + self._view_period_ns, now)
            rendered = core.render(now)
            self._hub.publish(rendered.view.model_dump_json(), rendered.pictures)

    def _perform(self, action: Action, now: int) -> None:
        core = self._core
        try:
            if action.kind == "estop":
                self._estop.send(**core.press_estop(action.operator, now))
                log.warning("e-stop engaged from the console by %s", action.operator)
                result = "e-stop sent"
            elif action.kind == "reset":
                self._estop.send(**core.request_reset(action.operator, now))
                log.info("e-stop reset requested by %s", action.operator)
                result = "reset requested"
            elif action.kind == "phase":
                target = action.args.get("target")
                try:
                    phase = Phase(str(target))
                except ValueError:
                    raise ActionRefusedError(f"unknown phase {target!r}") from None
                self._phase_request.send(**core.request_phase(phase, action.operator, now))
                log.info("phase %s confirmed by %s", phase.value, action.operator)
                result = f"{phase.value} requested"
            else:
                raise ActionRefusedError(f"unknown action {action.kind!r}")
        except ActionRefusedError as exc:
            action.result.set_exception(exc)
        except Exception as exc:  # a publish that failed: the page must hear it did
            log.exception("console action %s failed", action.kind)
            action.result.set_exception(ActionRefusedError(f"{action.kind} failed: {exc}"))
        else:
            action.result.set_result(result)

    def close(self) -> None:
        self._server.stop()


DEFINITION = ServiceDefinition(
    name="console",
    summary="the operator's web page: FOB view with guidance, phase, faults, health, e-stop",
    config_type=ConsoleConfig,
    build=ConsoleNode,
)
