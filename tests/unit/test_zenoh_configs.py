"""The deployed Zenoh configs (deploy/zenoh/): TLS everywhere, a lease that finds a dead host
in under a second, and an access-control table that says who may put what.

Each config is read by Zenoh itself (``zenoh.Config.from_file``), so a key it does not know
fails here. The access control is evaluated the way the router does it for what this file
uses (default deny, allow rules only, subjects by certificate common name, key expressions
by inclusion) and checked against the table of who publishes each topic; the two-host test
(tests/system/test_two_host.py) checks the real router refusing the same puts.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
import zenoh

from bris.schemas.topics import NAME_SLOT, Topics, liveliness_key
from bris.services.registry import SERVICES

ROOT = Path(__file__).resolve().parents[2]
ZENOH_DIR = ROOT / "deploy" / "zenoh"
ROUTER = ZENOH_DIR / "jetson-router.json5"
CLIENTS = [
    ZENOH_DIR / "jetson-client.json5",
    ZENOH_DIR / "workstation-client.json5",
    ZENOH_DIR / "perception-client.json5",  # the perception service's own (deploy/config)
]
#: The clients compose starts at boot, possibly before the router listens: all of them.
BOOT_CLIENTS = CLIENTS
#: The router's environment (compose.yaml's router env_file): its Zenoh runtime threads.
ROUTER_ENV = ROOT / "deploy" / "config" / "router.env"
COMPOSE = ROOT / "compose.yaml"
CERTS_SCRIPT = ROOT / "deploy" / "certs" / "make-test-certs.sh"
RIG = "rig1"
#: A dead host must be found in under this (the issue's goal).
DETECT_WITHIN_MS = 1000

#: Who may put each topic (the services' publishers; the supervisor alone approves).
PUBLISHERS: dict[str, set[str]] = {
    Topics.BACKBONE.path: {"shape-sensing", "sim"},
    Topics.TIP_STATE.path: {"shape-sensing", "sim"},
    Topics.JOYSTICK.path: {"joystick"},
    Topics.TENDON_STATE.path: {"tendon-driver"},
    Topics.LINEAR_STATE.path: {"linear-driver"},
    Topics.ARM_STATE.path: {"arm-driver"},
    Topics.CAMERA_FOB.path: {"camera", "sim"},
    Topics.CAMERA_MOUTHPIECE.path: {"camera", "sim"},
    Topics.TENDON_REQUEST.path: {"teleop", "mpc"},
    Topics.TENDON_ACTION_REQUEST.path: {"teleop"},
    Topics.LINEAR_REQUEST.path: {"teleop", "mpc"},
    Topics.ARM_VELOCITY_REQUEST.path: {"teleop"},
    Topics.ARM_WAYPOINT_REQUEST.path: {"teleop"},
    Topics.TIP_REFERENCE.path: {"teleop"},
    Topics.TENDON_APPROVED.path: {"supervisor"},
    Topics.TENDON_ACTION_APPROVED.path: {"supervisor"},
    Topics.LINEAR_APPROVED.path: {"supervisor"},
    Topics.ARM_VELOCITY_APPROVED.path: {"supervisor"},
    Topics.ARM_WAYPOINT_APPROVED.path: {"supervisor"},
    Topics.DECISION.path: {"supervisor"},
    Topics.ASSESSMENT.path: {"perception"},
    Topics.OVERLAY.path: {"perception"},
    Topics.MPC_DIAGNOSTICS.path: {"mpc"},
    Topics.PHASE.path: {"supervisor"},
    Topics.PHASE_REQUEST.path: {"console"},
    Topics.SAFETY_STATE.path: {"supervisor"},
    Topics.ESTOP.path: {"console", "estop"},
    Topics.FAULT.path: {
        "supervisor",
        "tendon-driver",
        "linear-driver",
        "arm-driver",
        "camera",
        "joystick",
        "shape-sensing",
    },
    Topics.SIM_TRUTH.path: {"sim"},
    Topics.SIM_CONTACTS.path: {"sim"},
}
#: Bus names (health key, liveliness token) of each identity beyond its own name.
INSTANCES = {"camera": {"camera-fob", "camera-mouthpiece"}}
#: Registered services that never join the deployed (TLS) bus: one machine, no router ACL.
SIM_ONLY = {"synthetic", "sim-operator"}


def _load(path: Path) -> dict[str, Any]:
    config = zenoh.Config.from_file(str(path))
    return {
        key: json.loads(config.get_json(key))
        for key in (
            "mode",
            "listen",
            "connect",
            "scouting",
            "transport",
            "access_control",
            "plugins_loading",
            "plugins",
            "adminspace",
        )
    }


def _identities() -> list[str]:
    text = CERTS_SCRIPT.read_text(encoding="utf-8")
    found = re.search(r"identities=\((router[^)]*)\)", text, re.S)
    assert found
    return found.group(1).split()


class Acl:
    """The router's access control for the shapes this config uses."""

    def __init__(self, acl: dict[str, Any]) -> None:
        self.rules = {r["id"]: r for r in acl["rules"]}
        self.subjects = {s["id"]: s for s in acl["subjects"]}
        self.policies = acl["policies"]

    def rules_for(self, cn: str) -> list[dict[str, Any]]:
        out = []
        for policy in self.policies:
            if any(cn in self.subjects[s].get("cert_common_names", []) for s in policy["subjects"]):
                out += [self.rules[r] for r in policy["rules"]]
        return out

    def allows(self, cn: str, message: str, key: str, flow: str = "ingress") -> bool:
        for rule in self.rules_for(cn):
            if message not in rule["messages"] or flow not in rule.get("flows", [flow]):
                continue
            if any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in rule["key_exprs"]):
                return True
        return False


@pytest.fixture(scope="module")
def router() -> dict[str, Any]:
    return _load(ROUTER)


@pytest.fixture(scope="module")
def acl(router: dict[str, Any]) -> Acl:
    return Acl(router["access_control"])


def _key(path: str, name: str = "x") -> str:
    return f"bris/{RIG}/{path.replace(NAME_SLOT, name)}"


def test_router_listens_on_mutual_tls_only(router: dict[str, Any]) -> None:
    assert router["mode"] == "router"
    assert router["listen"]["endpoints"], "the router must listen"
    assert all(e.startswith("tls/") for e in router["listen"]["endpoints"])
    link = router["transport"]["link"]
    assert link["protocols"] == ["tls"]
    tls = link["tls"]
    assert tls["enable_mtls"] is True
    for key in ("root_ca_certificate", "listen_certificate", "listen_private_key"):
        assert tls[key].startswith("/etc/bris/tls/"), key
    assert router["scouting"]["multicast"]["enabled"] is False


@pytest.mark.parametrize("path", CLIENTS, ids=lambda p: p.name)
def test_clients_connect_over_mutual_tls_and_verify_the_router(path: Path) -> None:
    client = _load(path)
    assert client["mode"] == "client"
    assert client["connect"]["endpoints"]
    assert all(e.startswith("tls/") for e in client["connect"]["endpoints"])
    tls = client["transport"]["link"]["tls"]
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    assert tls["connect_certificate"] == "/etc/bris/tls/identity.pem"
    assert tls["connect_private_key"] == "/etc/bris/tls/identity.key"
    assert tls["root_ca_certificate"] == "/etc/bris/tls/ca.pem"
    assert client["transport"]["link"]["protocols"] == ["tls"]
    assert client["scouting"]["multicast"]["enabled"] is False


@pytest.mark.parametrize("path", BOOT_CLIENTS, ids=lambda p: p.name)
def test_clients_wait_for_a_late_router_then_fail_loudly(path: Path) -> None:
    connect = _load(path)["connect"]
    assert connect["timeout_ms"] >= 10_000, "a client started before the router gives up"
    assert connect["exit_on_failure"] is True, "a refused client must not run unconnected"
    assert connect["retry"]["period_max_ms"] <= 5000, "slow to reconnect after a router restart"


@pytest.mark.parametrize("path", [ROUTER, *CLIENTS], ids=lambda p: p.name)
def test_a_dead_host_is_detected_in_under_a_second(path: Path) -> None:
    tx = _load(path)["transport"]["link"]["tx"]
    # The link expires after one lease without traffic; keep-alives come lease/keep_alive
    # apart, so several may be lost to jitter before a live link looks dead.
    assert tx["lease"] < DETECT_WITHIN_MS
    assert tx["keep_alive"] >= 3


def test_no_plugin_or_admin_space_can_bypass_access_control(router: dict[str, Any]) -> None:
    # A plugin (the REST API, storages) acts through the router's own session, which the
    # access control does not filter.
    assert router["plugins_loading"]["enabled"] is False
    assert router["plugins"] == {}
    assert router["adminspace"]["enabled"] is False
    assert router["adminspace"]["permissions"]["write"] is False


def test_access_control_is_on_and_denies_by_default(router: dict[str, Any]) -> None:
    acl = router["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    # Allow rules only: then no rule order or deny precedence can open a hole.
    assert {r["permission"] for r in acl["rules"]} == {"allow"}


def test_subjects_are_exactly_the_identities_the_ca_issues(acl: Acl) -> None:
    issued = set(_identities()) - {"router"}
    named = {cn for s in acl.subjects.values() for cn in s.get("cert_common_names", [])}
    assert named == issued
    for subject in acl.subjects.values():
        others = {k: v for k, v in subject.items() if k not in ("id", "cert_common_names")}
        assert not any(others.values()), f"{subject['id']} also matched by {others}"


def test_only_the_supervisor_puts_approved_commands(acl: Acl) -> None:
    approved = [t.path for t in Topics.all() if t.path.endswith("/approved")]
    assert len(approved) == 5
    for path in approved:
        allowed = {cn for cn in _identities() if acl.allows(cn, "put", _key(path))}
        assert allowed == {"supervisor"}, path


def test_only_the_console_and_the_estop_device_put_the_estop(acl: Acl) -> None:
    allowed = {cn for cn in _identities() if acl.allows(cn, "put", _key(Topics.ESTOP.path))}
    assert allowed == {"console", "estop"}


def test_perception_puts_only_perception_keys_its_health_and_liveliness(acl: Acl) -> None:
    for topic in Topics.all():
        allowed = acl.allows("perception", "put", _key(topic.path, "perception"))
        expected = topic.path.startswith("perception/") or topic is Topics.HEALTH
        assert allowed == expected, topic.path
    assert not acl.allows("perception", "put", _key(Topics.HEALTH.path, "supervisor"))
    assert acl.allows("perception", "liveliness_token", liveliness_key(RIG, "perception"))
    assert not acl.allows("perception", "liveliness_token", liveliness_key(RIG, "supervisor"))
    assert not acl.allows("perception", "delete", _key(Topics.ASSESSMENT.path))


def test_each_topic_is_put_by_exactly_its_publishers(acl: Acl) -> None:
    topics = {t.path for t in Topics.all()} - {Topics.HEALTH.path}
    assert topics == set(PUBLISHERS), "a new topic: say who publishes it (here and the ACL)"
    for path, publishers in PUBLISHERS.items():
        allowed = {cn for cn in _identities() if acl.allows(cn, "put", _key(path))}
        assert allowed == publishers, path


def test_every_identity_puts_only_its_own_health_and_liveliness(acl: Acl) -> None:
    identities = set(_identities()) - {"router"}
    names = {cn: INSTANCES.get(cn, {cn}) for cn in identities}
    for cn in identities:
        for other, other_names in names.items():
            for name in other_names:
                own = other == cn
                assert acl.allows(cn, "put", _key(Topics.HEALTH.path, name)) == own, (cn, name)
                token = liveliness_key(RIG, name)
                assert acl.allows(cn, "liveliness_token", token) == own, (cn, name)


def test_every_registered_deployed_service_has_an_identity() -> None:
    assert set(SERVICES) - SIM_ONLY <= set(_identities())


def test_everyone_may_subscribe_and_receive_but_nobody_else_gets_in(acl: Acl) -> None:
    for cn in _identities():
        if cn == "router":
            continue
        assert acl.allows(cn, "declare_subscriber", "bris/**")
        assert acl.allows(cn, "put", _key(Topics.ASSESSMENT.path), flow="egress")
        assert acl.allows(cn, "liveliness_token", liveliness_key(RIG, "x"), flow="egress")
    stranger = "someone-else"
    assert not acl.rules_for(stranger)
    assert not acl.allows(stranger, "declare_subscriber", "bris/**")


def _runtime_workers(spec: str, runtime: str) -> int:
    """worker_threads of one runtime in a ZENOH_RUNTIME value (RON), else Zenoh's default."""
    default = {"rx": 2, "tx": 1}[runtime]
    found = re.search(rf"\b{runtime}\s*:\s*\(([^)]*)\)", spec)
    if not found:
        return default
    workers = re.search(r"worker_threads\s*:\s*(\d+)", found.group(1))
    return int(workers.group(1)) if workers else default


def test_a_dead_workstation_cannot_freeze_the_router() -> None:
    """Zenoh 1.10 closes a dead TLS link with a 10 s SO_LINGER on a receive worker (see
    deploy/config/router.env): the router needs more workers than the workstation has
    sessions, or one cable pull stops everything it takes in for 10 s."""
    import yaml

    env = dict(
        line.split("=", 1)
        for line in ROUTER_ENV.read_text(encoding="utf-8").splitlines()
        if line.strip() and not line.startswith("#")
    )
    spec = env["ZENOH_RUNTIME"]
    compose = yaml.safe_load(COMPOSE.read_text(encoding="utf-8"))
    services = compose["services"]
    assert services["router"].get("env_file") == "deploy/config/router.env"
    workstation = [n for n, s in services.items() if "workstation" in s.get("profiles", [])]
    assert workstation, "no workstation containers in compose.yaml"
    # Each dying session may hold one worker; one must stay free for everyone else, and the
    # two-host test adds a stand-in perception and probes beside the workstation's services.
    assert _runtime_workers(spec, "rx") > len(workstation) + 2
    assert _runtime_workers(spec, "tx") > len(workstation)


def test_the_runtime_spec_parser() -> None:
    assert _runtime_workers("(rx: (worker_threads: 8), tx: (worker_threads: 4))", "rx") == 8
    assert _runtime_workers("(rx: (worker_threads: 8), tx: (worker_threads: 4))", "tx") == 4
    assert _runtime_workers("(app: (worker_threads: 3))", "rx") == 2
