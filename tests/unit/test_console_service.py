"""The console's shell on the in-memory bus: streams into the view, actions onto the bus,
config checks. Its web server runs too (port 0), but nothing here talks to it."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import pytest

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.services.console.auth import hash_password
from bris.services.console.service import DEFINITION, ConsoleConfig, ConsoleNode
from bris.services.console.web import Action
from bris.services.synthetic.core import camera_loop
from bris.shared import codec
from bris.shared.bus import Bus, MemoryNetwork, MemoryTransport
from bris.shared.clock import ManualClock
from bris.shared.config import ConfigError, load_config
from bris.shared.service import ServiceHost

JPEG = camera_loop(m.CameraId.FOB, frames=1)[0]


@dataclass
class Rig:
    host: ServiceHost[ConsoleConfig]
    node: ConsoleNode
    sender: Bus
    clock: ManualClock

    def tick(self, seconds: float = 0.02) -> dict[str, Any]:
        self.clock.advance(seconds)
        self.host.tick()
        _, view_json, _ = self.node.hub.snapshot()
        view: dict[str, Any] = json.loads(view_json)
        return view

    def act(self, kind: str, **args: object) -> Action:
        action = Action(kind, "alice", dict(args))
        assert self.node.actions.submit(action)
        self.tick()
        assert action.result.done()
        return action


@pytest.fixture
def rig() -> Iterator[Rig]:
    clock = ManualClock()
    network = MemoryNetwork(clock)
    config = ConsoleConfig(http_port=0, loop_hz=50.0, view_rate_hz=25.0)
    bus = Bus(MemoryTransport(network), rig="rig1", source="console", clock=clock)
    host = ServiceHost(DEFINITION, config, bus, clock)
    sender = Bus(MemoryTransport(network), rig="rig1", source="test", clock=clock)
    assert isinstance(host.node, ConsoleNode)
    try:
        yield Rig(host, host.node, sender, clock)
    finally:
        host.close()
        bus.close()
        sender.close()


def test_streams_reach_the_view_and_pictures_the_hub(rig: Rig) -> None:
    fob = rig.sender.publisher(Topics.CAMERA_FOB)
    fob.send(
        camera=m.CameraId.FOB,
        encoding=m.ImageEncoding.JPEG,
        width_px=640,
        height_px=480,
        data=JPEG,
    )
    rig.sender.publisher(Topics.FAULT).send(
        code="x", severity=m.Severity.ERROR, component="test", message="boom", active=True
    )
    view = rig.tick()
    assert view["fob"]["stream"]["status"] == "live"
    assert view["faults"][0]["code"] == "x"
    _, _, pictures = rig.node.hub.snapshot()
    assert pictures["fob"].data == JPEG
    # Bad bytes on the mouthpiece key: counted by the bus, shown as bad data.
    key = Topics.CAMERA_MOUTHPIECE.key("rig1")
    rig.sender.put_raw(key, b"\xc1", codec.encoding_for(m.ImageFrame), Topics.CAMERA_MOUTHPIECE)
    view = rig.tick()
    assert view["mouthpiece"]["stream"]["bad_data"] is True
    # One second without frames: stale.
    view = rig.tick(1.0)
    assert view["fob"]["stream"]["status"] == "stale"


def test_estop_and_phase_actions_go_on_the_bus(rig: Rig) -> None:
    estops = rig.sender.queue(Topics.ESTOP, maxlen=10)
    requests = rig.sender.queue(Topics.PHASE_REQUEST, maxlen=10)
    assert rig.act("estop").result.result() == "e-stop sent"
    [estop] = estops.drain()
    assert estop.engaged and estop.operator == "alice"
    assert "e-stop" in estop.reason

    refused = rig.act("reset")  # no supervisor says it is latched
    with pytest.raises(ValueError, match="no latched"):
        refused.result.result()
    assert estops.drain() == []

    rig.sender.publisher(Topics.SAFETY_STATE).send(level=m.SafetyLevel.ESTOP, estop_latched=True)
    rig.tick()
    assert rig.act("reset").result.result() == "reset requested"
    [reset] = estops.drain()
    assert not reset.engaged

    rig.sender.publisher(Topics.PHASE).send(
        phase=m.Phase.IDLE, entered_ns=0, allowed_next=(m.Phase.APPROACH,)
    )
    rig.tick()
    with pytest.raises(ValueError, match="unknown phase"):
        rig.act("phase", target="bogus").result.result()
    with pytest.raises(ValueError, match="not an allowed next step"):
        rig.act("phase", target="railroading").result.result()
    assert rig.act("phase", target="approach").result.result() == "approach requested"
    [request] = requests.drain()
    assert request.target is m.Phase.APPROACH and request.operator == "alice"


def test_config_checks_operator_hashes() -> None:
    good = hash_password("pw", n=2**4, r=1, p=1)
    config = load_config(ConsoleConfig, assignments=[f'operators={{"alice": "{good}"}}'])
    assert config.operators == {"alice": good}
    with pytest.raises(ConfigError, match=r"operators\.alice"):
        load_config(ConsoleConfig, assignments=['operators={"alice": "plaintext"}'])
    with pytest.raises(ConfigError, match="operator name"):
        load_config(ConsoleConfig, assignments=[f'operators={{"a b": "{good}"}}'])
    with pytest.raises(ConfigError, match="view_rate_hz"):
        load_config(ConsoleConfig, assignments=["view_rate_hz=100", "loop_hz=50"])
