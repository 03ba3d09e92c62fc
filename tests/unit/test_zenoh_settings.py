"""ZenohSettings → the Zenoh config a session opens with: a config_file is the one source.

Without a file the session is the embedded, loopback-only peer (what every test and
``bris demo`` relies on); with one, a field left unset takes the file's value and the
embedded default only where the file has none; a field that is set wins.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import zenoh

from bris.shared.bus.transport import QOS_BY_KIND
from bris.shared.bus.zenoh_transport import (
    EMBEDDED_DEFAULTS,
    MAX_QUEUE_BATCHES,
    ZenohSettings,
    zenoh_config,
)
from bris.shared.config import ServiceConfig, load_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"


def _get(config: zenoh.Config, key: str) -> Any:
    return json.loads(config.get_json(key))


def _write(path: Path, body: dict[str, Any]) -> Path:
    path.write_text(json.dumps(body), encoding="utf-8")
    return path


def test_without_a_file_the_embedded_loopback_peer() -> None:
    settings = ZenohSettings()
    # The fields read what the session gets, as before the file-aware defaults.
    assert settings.mode == "peer"
    assert settings.listen == ("tcp/127.0.0.1:0",)
    assert settings.multicast_scouting is False
    config = zenoh_config(settings)
    assert _get(config, "mode") == "peer"
    assert _get(config, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert _get(config, "scouting/multicast/enabled") is False
    assert _get(config, "transport/link/tx/queue/congestion_control/drop/wait_before_drop") == (
        50_000
    )


def test_drop_streams_get_deep_transmit_queues_and_commands_keep_zenohs() -> None:
    """An express sample is a batch of its own: Zenoh's 2 batches hold two samples, and a
    transmit task a loaded host schedules late drops the rest (bris bench recorder)."""
    config = zenoh_config(ZenohSettings())
    sizes = _get(config, "transport/link/tx/queue/size")
    pristine = _get(zenoh.Config(), "transport/link/tx/queue/size")
    drop = {q.priority.value for q in QOS_BY_KIND.values() if not q.block_when_congested}
    assert drop == {"data_high", "data", "background"}
    for priority, batches in sizes.items():
        want = MAX_QUEUE_BATCHES if priority in drop else pristine[priority]
        assert batches == want, priority
    assert (
        _get(zenoh_config(ZenohSettings(drop_queue_batches=4)), "transport/link/tx/queue/size")[
            "data_high"
        ]
        == 4
    )
    with pytest.raises(ValueError):
        ZenohSettings(drop_queue_batches=MAX_QUEUE_BATCHES + 1)  # a transport panic in Zenoh


def test_a_file_sets_the_queues_when_the_field_is_unset(tmp_path: Path) -> None:
    path = _write(
        tmp_path / "q.json5", {"transport": {"link": {"tx": {"queue": {"size": {"data": 3}}}}}}
    )
    config = zenoh_config(ZenohSettings(config_file=path, drop_queue_batches=None))
    assert _get(config, "transport/link/tx/queue/size/data") == 3


def test_without_a_file_given_fields_win() -> None:
    settings = ZenohSettings(mode="client", connect=("tcp/127.0.0.1:7447",), listen=())
    config = zenoh_config(settings)
    assert _get(config, "mode") == "client"
    assert _get(config, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _get(config, "listen/endpoints") == []


def test_a_client_file_is_the_single_source(tmp_path: Path) -> None:
    """What the env files used to patch with BRIS__ZENOH__MODE=client and LISTEN=[]."""
    path = _write(
        tmp_path / "client.json5",
        {
            "mode": "client",
            "connect": {"endpoints": ["tcp/10.0.0.1:7447"]},
            "listen": {"endpoints": []},
            "scouting": {"multicast": {"enabled": True}},
        },
    )
    settings = ZenohSettings(config_file=path)
    assert settings.mode is None and settings.listen is None  # unset: the file's
    config = zenoh_config(settings)
    assert _get(config, "mode") == "client"
    assert _get(config, "listen/endpoints") == []
    assert _get(config, "connect/endpoints") == ["tcp/10.0.0.1:7447"]
    assert _get(config, "scouting/multicast/enabled") is True


def test_a_file_without_those_keys_gets_the_embedded_defaults(tmp_path: Path) -> None:
    """A file that only tunes queues (as tests/service/recorder_publisher.py writes) still
    opens the loopback-only peer, not Zenoh's listen-on-every-interface default."""
    path = _write(tmp_path / "queues.json5", {"transport": {"link": {"tx": {"lease": 900}}}})
    config = zenoh_config(ZenohSettings(config_file=path))
    assert _get(config, "mode") == EMBEDDED_DEFAULTS["mode"]
    assert _get(config, "listen/endpoints") == list(EMBEDDED_DEFAULTS["listen"])
    assert _get(config, "scouting/multicast/enabled") is EMBEDDED_DEFAULTS["multicast_scouting"]
    assert _get(config, "transport/link/tx/lease") == 900


def test_fields_set_win_over_the_file(tmp_path: Path) -> None:
    path = _write(
        tmp_path / "client.json5",
        {"mode": "client", "listen": {"endpoints": []}, "connect": {"endpoints": ["tcp/a:1"]}},
    )
    settings = ZenohSettings(
        config_file=path,
        mode="peer",
        listen=("tcp/127.0.0.1:7000",),
        connect=("tcp/b:2",),
        multicast_scouting=False,
    )
    config = zenoh_config(settings)
    assert _get(config, "mode") == "peer"
    assert _get(config, "listen/endpoints") == ["tcp/127.0.0.1:7000"]
    assert _get(config, "connect/endpoints") == ["tcp/b:2"]
    assert _get(config, "scouting/multicast/enabled") is False


@pytest.mark.parametrize(
    "name", ["jetson-client.json5", "workstation-client.json5", "perception-client.json5"]
)
def test_the_deployed_client_files_through_the_env_alone(name: str) -> None:
    """As a container loads it: only BRIS__ZENOH__CONFIG_FILE (and CONNECT) in its env."""
    environ = {
        "BRIS__ZENOH__CONFIG_FILE": str(DEPLOY / name),
        "BRIS__ZENOH__CONNECT": '["tls/127.0.0.1:7447"]',
    }
    settings = load_config(ServiceConfig, environ=environ).zenoh
    config = zenoh_config(settings)
    assert _get(config, "mode") == "client"
    assert _get(config, "listen/endpoints") == []
    assert _get(config, "connect/endpoints") == ["tls/127.0.0.1:7447"]
    assert _get(config, "scouting/multicast/enabled") is False
