"""The supervisor as a real process: arming on liveliness, phases, the gate, the e-stop latch.

This process plays the other services: a bus per role (``teleop``, ``console``, ``mallory``)
on the launcher's Zenoh, each publishing under its own source name, with liveliness tokens
where the supervisor expects a service.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from bris.schemas import messages as m
from bris.schemas.base import Message
from bris.schemas.topics import Topic, Topics
from bris.shared.bus import Bus
from bris.shared.launch import Launcher
from tests.bus_wait import wait_until

pytestmark = [pytest.mark.service, pytest.mark.timeout(60)]


@dataclass
class Listen:
    """Everything received on some topics, for waiting on."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    seen: dict[str, list[Any]] = field(default_factory=dict)

    def on(self, bus: Bus, topic: Topic[Any]) -> None:
        self.seen[topic.path] = []

        def keep(msg: Message) -> None:
            with self.lock:
                self.seen[topic.path].append(msg)

        bus.subscribe(topic, keep)

    def mark(self, topic: Topic[Any]) -> int:
        """How many have come so far: wait(..., after=mark) looks only at later ones."""
        with self.lock:
            return len(self.seen[topic.path])

    def find(self, topic: Topic[Any], match: Callable[[Any], bool], after: int = 0) -> Any:
        with self.lock:
            later = self.seen[topic.path][after:]
            return next((x for x in reversed(later) if match(x)), None)

    def wait(
        self, topic: Topic[Any], match: Callable[[Any], bool], what: str, after: int = 0
    ) -> Any:
        wait_until(lambda: self.find(topic, match, after) is not None, what, 15.0)
        return self.find(topic, match, after)


@pytest.fixture
def roles(launcher: Launcher) -> dict[str, Bus]:
    return {name: launcher.role_bus(name) for name in ("teleop", "console", "mallory")}


def test_arms_on_liveliness_gates_requests_and_latches_the_estop(
    launcher: Launcher, roles: dict[str, Bus]
) -> None:
    listen = Listen()
    for topic in (
        Topics.SAFETY_STATE,
        Topics.PHASE,
        Topics.DECISION,
        Topics.ARM_VELOCITY_APPROVED,
        Topics.FAULT,
    ):
        listen.on(launcher.bus, topic)
    launcher.start(
        "supervisor",
        [f"policy.expected_services={json.dumps(['teleop'])}", "policy.steering=baseline"],
    )
    launcher.wait_alive(["supervisor"])
    state = listen.wait(Topics.SAFETY_STATE, lambda s: True, "a safety state")
    assert state.level is m.SafetyLevel.DISARMED and state.missing_services == ("teleop",)

    teleop, console, mallory = roles["teleop"], roles["console"], roles["mallory"]
    arm = teleop.publisher(Topics.ARM_VELOCITY_REQUEST)
    phase = console.publisher(Topics.PHASE_REQUEST)

    def move(speed: float, bus_pub: Any = arm) -> m.ArmVelocityCommand:
        sent: m.ArmVelocityCommand = bus_pub.send(
            linear_velocity_m_s=np.array([speed, 0.0, 0.0]), angular_velocity_rad_s=np.zeros(3)
        )
        return sent

    def decision_for(sent: Message) -> m.CommandDecision:
        return listen.wait(
            Topics.DECISION,
            lambda d: (
                d.request_seq == sent.header.seq
                and d.request_source == sent.header.source
                and d.request_key.endswith(("arm/velocity/request", "phase/request"))
            ),
            f"the decision on {sent.header.source} #{sent.header.seq}",
        )

    wait_until(arm.has_subscribers, "the supervisor subscribed to requests")
    refused = decision_for(move(0.01))
    assert refused.verdict is m.Verdict.REFUSED and "disarmed" in refused.reason

    teleop.declare_alive("teleop")
    listen.wait(Topics.SAFETY_STATE, lambda s: s.level is m.SafetyLevel.ARMED, "armed")
    sent = phase.send(target=m.Phase.APPROACH, operator="operator-a")
    assert decision_for(sent).verdict is m.Verdict.APPROVED
    entered = listen.wait(Topics.PHASE, lambda p: p.phase is m.Phase.APPROACH, "approach")
    assert (
        m.Phase.FINE_ALIGNMENT in entered.allowed_next and m.Phase.ABORTED in entered.allowed_next
    )

    clamped = move(0.2)
    assert decision_for(clamped).verdict is m.Verdict.CLAMPED
    approved = listen.wait(Topics.ARM_VELOCITY_APPROVED, lambda a: True, "an approval")
    assert approved.header.source == "supervisor"
    assert np.allclose(approved.linear_velocity_m_s, [0.05, 0.0, 0.0])

    forged = move(0.01, mallory.publisher(Topics.ARM_VELOCITY_REQUEST))
    verdict = decision_for(forged)
    assert verdict.verdict is m.Verdict.REFUSED and "not allowed" in verdict.reason
    listen.wait(Topics.FAULT, lambda f: f.code == "forged_source" and f.active, "forged fault")

    bad = phase.send(target=m.Phase.RAILROADING, operator="operator-a")
    assert decision_for(bad).verdict is m.Verdict.REFUSED

    estop = console.publisher(Topics.ESTOP)
    estop.send(engaged=True, reason="test", operator="operator-b")
    listen.wait(Topics.SAFETY_STATE, lambda s: s.estop_latched, "e-stop latched")
    held = decision_for(move(0.01))
    assert held.verdict is m.Verdict.REFUSED and held.reason == "e-stop latched"
    teleop.publisher(Topics.ESTOP).send(engaged=False, reason="not mine", operator="x")
    listen.wait(Topics.FAULT, lambda f: f.code == "estop_reset_refused", "reset refused")
    assert decision_for(move(0.01)).verdict is m.Verdict.REFUSED  # still latched
    mark = listen.mark(Topics.SAFETY_STATE)  # states from before the e-stop do not count
    estop.send(engaged=False, reason="clear", operator="operator-b")
    listen.wait(
        Topics.SAFETY_STATE, lambda s: s.level is m.SafetyLevel.ARMED, "re-armed", after=mark
    )
    assert decision_for(move(0.01)).verdict is m.Verdict.APPROVED
    assert launcher.stop("supervisor") == 0
