"""compose.yaml: valid Compose, only registered services, only files that exist, safe restarts.

No Docker engine runs here, so the file is checked against the Compose Specification's JSON
Schema (vendored in deploy/compose-spec/, Apache-2.0) and against the repository: every
service it runs is registered and every registered one has a container, every config and
env file it mounts is in the repo, each two-host container carries the certificate of its
own identity, and nothing that can move the rig restarts by itself.
"""

from __future__ import annotations

import functools
import json
import re
from pathlib import Path
from typing import Any

import jsonschema  # type: ignore[import-untyped]
import pytest
import yaml

from bris.services.registry import SERVICES
from tests.env_file import read_env_file

ROOT = Path(__file__).resolve().parents[2]
SCHEMA = ROOT / "deploy" / "compose-spec" / "compose-spec.json"
CERTS_SCRIPT = ROOT / "deploy" / "certs" / "make-test-certs.sh"
#: Generated per host by make-test-certs.sh (or issued by a CA): never in the repository.
CERTS_OUT = "./deploy/certs/out/"
TLS_MOUNT = "/etc/bris/tls"
CLIENT_CONFIG_MOUNT = "/etc/bris/zenoh/client.json5"
NETCHECK_IN_IMAGE = "/opt/bris/deploy/tools/netcheck.py"

#: Passive services that command nothing without a fresh operator action may restart.
MAY_RESTART_ON_FAILURE = {"recorder", "console"}
#: Where DESIGN.md puts each service in the two-host deployment.
WORKSTATION_SERVICES = {"perception", "console"}
#: Registered services that exist only for one machine with the simulator.
SIM_ONLY_SERVICES = {"sim", "sim-operator", "synthetic"}


@functools.cache
def _compose() -> dict[str, Any]:
    data = yaml.safe_load((ROOT / "compose.yaml").read_text(encoding="utf-8"))
    assert isinstance(data, dict)
    return data


def _services() -> dict[str, dict[str, Any]]:
    services: dict[str, dict[str, Any]] = _compose()["services"]
    return services


def _bris(service: dict[str, Any]) -> str | None:
    """The BRIS service a container runs (``bris run NAME``), or None (the router)."""
    command = service.get("command", [])
    return command[1] if command[:1] == ["run"] else None


def _instance(service: dict[str, Any]) -> str | None:
    """Its bus name: ``--set instance=X`` if given, else the service's name."""
    command = service.get("command", [])
    for item in command:
        if isinstance(item, str) and item.startswith("instance="):
            return item.split("=", 1)[1]
    return _bris(service)


def _mounts(service: dict[str, Any]) -> dict[str, str]:
    """Container path → host path, for bind mounts given as strings (``${X:-default}``
    read as its default, whose ``:-`` is no separator)."""
    out = {}
    for volume in service.get("volumes", []):
        parts = _interpolate(volume).split(":")
        out[parts[1]] = parts[0]
    return out


def _default_identities() -> set[str]:
    text = CERTS_SCRIPT.read_text(encoding="utf-8")
    found = re.search(r"identities=\((router[^)]*)\)", text, re.S)
    assert found, "make-test-certs.sh: no default identities=(...) list"
    return set(found.group(1).split())


def test_compose_yaml_is_valid_against_the_compose_specification() -> None:
    schema = json.loads(SCHEMA.read_text(encoding="utf-8"))
    validator_type = jsonschema.validators.validator_for(schema)
    validator_type.check_schema(schema)
    errors = sorted(validator_type(schema).iter_errors(_compose()), key=lambda e: e.json_path)
    assert not errors, "\n".join(f"{e.json_path}: {e.message}" for e in errors[:10])


def test_the_schema_check_catches_a_broken_file() -> None:
    """The vendored schema is the real one: a misspelt key or a bad restart fails it."""
    schema = json.loads(SCHEMA.read_text(encoding="utf-8"))
    validator = jsonschema.validators.validator_for(schema)(schema)
    broken = {"services": {"x": {"image": "a", "restrat": "no"}}}
    assert list(validator.iter_errors(broken))
    assert list(validator.iter_errors({"services": {"x": {"image": "a", "ports": "80"}}}))


def test_every_bris_container_runs_a_registered_service() -> None:
    ran = set()
    for name, service in _services().items():
        bris = _bris(service)
        if bris is not None:
            assert bris in SERVICES, f"{name} runs unknown service {bris}"
            ran.add(bris)
    assert ran == set(SERVICES), f"services without a container: {set(SERVICES) - ran}"


def test_profiles_cover_the_two_hosts_and_the_simulator() -> None:
    services = _services()
    profiles = {p for s in services.values() for p in s.get("profiles", [])}
    assert {"jetson", "workstation", "sim"} <= profiles
    for name, service in services.items():
        assert service.get("profiles"), f"{name} has no profile: it would start everywhere"
    on_host: dict[str, set[str]] = {"jetson": set(), "workstation": set(), "sim": set()}
    for service in services.values():
        for profile in service.get("profiles", []):
            if profile in on_host and _bris(service):
                on_host[profile].add(str(_bris(service)))
    assert on_host["workstation"] <= WORKSTATION_SERVICES
    assert not on_host["jetson"] & WORKSTATION_SERVICES
    assert not (on_host["jetson"] | on_host["workstation"]) & SIM_ONLY_SERVICES
    expected_two_host = set(SERVICES) - SIM_ONLY_SERVICES
    missing = expected_two_host - on_host["jetson"] - on_host["workstation"]
    assert not missing, f"registered services with no place on the two hosts: {missing}"
    assert "router" in services and services["router"]["profiles"] == ["jetson"]


def test_mounted_configs_env_files_and_dockerfiles_exist() -> None:
    for name, service in _services().items():
        for source in _mounts(service).values():
            if source.startswith(CERTS_OUT):
                continue  # generated on each host (next test)
            if source.startswith("./deploy"):
                assert (ROOT / source).is_file(), f"{name} mounts missing {source}"
        env_file = service.get("env_file")
        if env_file:
            assert (ROOT / env_file).is_file(), f"{name}: missing env_file {env_file}"
        build = service.get("build")
        if build:
            dockerfile = ROOT / build["context"] / build["dockerfile"]
            assert dockerfile.is_file(), f"{name}: missing {dockerfile}"
            for line in dockerfile.read_text(encoding="utf-8").splitlines():
                if line.startswith("COPY ") and "--from" not in line:
                    for source in line.split()[1:-1]:
                        assert (ROOT / build["context"] / source).exists(), f"{line!r}"


def test_two_host_containers_carry_their_own_identity_and_tls_client_config() -> None:
    identities = _default_identities()
    for name, service in _services().items():
        profiles = set(service.get("profiles", []))
        if not profiles & {"jetson", "workstation"}:
            assert not any(s.startswith(CERTS_OUT) for s in _mounts(service).values()), name
            continue
        mounts = _mounts(service)
        tls = mounts.get(TLS_MOUNT, "")
        assert tls.startswith(CERTS_OUT), f"{name}: no identity folder mounted at {TLS_MOUNT}"
        identity = tls[len(CERTS_OUT) :].rstrip("/")
        assert identity in identities, f"{name}: {identity} is not an identity the script makes"
        bris = _bris(service)
        assert identity == (bris or "router"), f"{name} holds the identity of {identity}"
        if bris is None:
            continue
        client = mounts.get(CLIENT_CONFIG_MOUNT, "")
        expected = "jetson-client" if "jetson" in profiles else "client"
        assert client.startswith("./deploy/zenoh/") and expected in client, (name, client)
        env = read_env_file(ROOT / service["env_file"])
        assert env.get("BRIS__ZENOH__CONFIG_FILE") == CLIENT_CONFIG_MOUNT, name
        # The mounted client config is the single source of mode, endpoints and TLS: a
        # BRIS__ZENOH__* beside it would silently win over the file.
        assert [k for k in env if k.startswith("BRIS__ZENOH__")] == ["BRIS__ZENOH__CONFIG_FILE"]


def test_nothing_that_can_move_the_rig_restarts_by_itself() -> None:
    """A crashed driver must not come back into motion by itself (see compose.yaml)."""
    for name, service in _services().items():
        restart = service.get("restart")
        assert restart in ("no", "on-failure"), f"{name}: restart {restart!r}"
        if restart != "no":
            assert _bris(service) in MAY_RESTART_ON_FAILURE, f"{name} restarts by itself"


def test_every_bris_container_has_a_healthcheck_on_its_own_health_key() -> None:
    for name, service in _services().items():
        if _bris(service) is None:
            continue
        test = service.get("healthcheck", {}).get("test", [])
        assert test[:3] == ["CMD", "python3", NETCHECK_IN_IMAGE], f"{name}: {test}"
        assert test[3:] == ["health", "--service", _instance(service)], f"{name}: {test}"


@pytest.mark.parametrize("profile", ["jetson", "workstation"])
def test_devices_are_mapped_only_on_the_jetson(profile: str) -> None:
    for name, service in _services().items():
        if profile in service.get("profiles", []) and service.get("devices"):
            assert profile == "jetson", f"{name} maps devices on the {profile}"
    drivers = {_bris(s): s for s in _services().values() if "jetson" in s.get("profiles", [])}
    for needs_device in ("tendon-driver", "linear-driver", "joystick", "camera"):
        assert drivers[needs_device].get("devices"), f"{needs_device} without its device"


def test_dependencies_and_named_volumes_resolve_within_each_profile() -> None:
    """What `docker compose config` would refuse and the schema cannot see."""
    compose = _compose()
    services = _services()
    declared_volumes = set(compose.get("volumes", {}))
    for name, service in services.items():
        for dependency in service.get("depends_on", {}):
            assert dependency in services, f"{name} depends on unknown {dependency}"
            shared = set(service["profiles"]) & set(services[dependency]["profiles"])
            assert shared == set(service["profiles"]), f"{name}: {dependency} not in its profiles"
        for source in _mounts(service).values():
            named = not source.startswith(("/", ".", "$"))
            assert not named or source in declared_volumes, f"{name}: undeclared volume {source}"
        if service.get("network_mode") == "host":
            assert "ports" not in service, f"{name}: ports mean nothing with host networking"


def _interpolate(text: str) -> str:
    """Compose's ``${NAME:-default}`` with nothing set: the default."""
    return re.sub(r"\$\{\w+(?::-([^}]*))?\}", lambda m: m.group(1) or "", text)


def test_every_container_command_is_a_valid_configuration_of_its_service() -> None:
    """Its env file, the config file it mounts and its --set values, as `bris run` reads
    them: a misspelt field or a value out of range fails here, not on the rig."""
    from bris.services.registry import definition
    from bris.shared.config import ConfigError, load_config

    for name, service in _services().items():
        bris = _bris(service)
        if bris is None:
            continue
        args = [_interpolate(a) for a in service["command"][2:]]
        assignments = [args[i + 1] for i, a in enumerate(args) if a == "--set"]
        config_file = None
        if "--config" in args:
            inside = args[args.index("--config") + 1]
            source = _mounts(service).get(inside)
            assert source is not None, f"{name}: --config {inside} is not mounted"
            config_file = ROOT / source
        environ = read_env_file(ROOT / service["env_file"])
        try:
            load_config(
                definition(bris).config_type,
                file=config_file,
                environ=environ,
                assignments=assignments,
            )
        except ConfigError as exc:
            raise AssertionError(f"{name}: {exc}") from None


def test_perception_runs_its_own_configs_and_reads_weights_from_a_read_only_mount() -> None:
    """The workstation's perception container: its engineer's config and Zenoh client file,
    and the Depth Anything weights folder that config names (docs/perception.md) mounted
    read-only, so nothing in the container can alter or replace the model."""
    import tomllib

    service = _services()["perception"]
    command = service["command"]
    inside = command[command.index("--config") + 1]
    mounts = _mounts(service)
    assert mounts[inside] == "./deploy/config/perception-workstation.toml"
    assert mounts[CLIENT_CONFIG_MOUNT] == "./deploy/zenoh/perception-client.json5"
    config = tomllib.loads((ROOT / mounts[inside]).read_text(encoding="utf-8"))
    weights = config["weights"]
    volumes = [_interpolate(v).split(":") for v in service["volumes"]]  # with the modes
    holding = [v for v in volumes if weights.startswith(v[1].rstrip("/") + "/")]
    assert holding, f"nothing mounted over the weights folder {weights}"
    assert holding[0][2:] == ["ro"], f"weights mount {':'.join(holding[0])} is writable"
    assert config["zenoh"] == {"config_file": CLIENT_CONFIG_MOUNT}, "the client file is the source"
