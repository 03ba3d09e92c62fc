"""Two hosts on one machine: the Jetson and the GPU workstation as network namespaces.

``ctl`` (the Jetson) holds the Zenoh router, run from deploy/zenoh/jetson-router.json5 with
mutual TLS and access control, the real supervisor and the camera (synthetic frames);
``gpu`` (the workstation) holds the real perception service and a stand-in perception
(deploy/tools/netcheck.py) with the same identity; all are clients of the router across a
veth link with certificates from deploy/certs/make-test-certs.sh. The router process logs
every sample its access control let in and every liveliness change, with receive times on
the shared monotonic clock (one kernel: a sender's header ``mono_ns`` and the router's
receive time compare directly).

Measured and printed (run with ``-s`` to see them): an assessment's one-way latency across
the link (p50/p99, the stand-in at 50 Hz on a quiet machine); a FOB frame at the router →
the real perception's assessment of it back there; after the link is cut, when the router
drops perception's liveliness and when the supervisor's fault and safety state say so,
and the longest gap in the supervisor's 10 Hz state (a router frozen by the dead links'
close, deploy/config/router.env, fails the test).
Asserted: assessments cross the link in order; approved commands, the e-stop, another
service's health and liveliness from the perception identity never reach the router's
subscribers, while the same puts from the supervisor, console and e-stop identities do;
peers with a certificate from another CA, or none, get no session.

Needs root and ``ip netns`` (skipped with the reason otherwise). Namespaces, links and
processes are removed by the fixture's finalizer whatever happens.
BRIS_TWO_HOST_PERCEPTION_SET='weights=PATH;device=cuda' passes settings to perception;
BRIS_TWO_HOST_ROUTER_RUNTIME replaces the router's ZENOH_RUNTIME (deploy/config/router.env;
empty: Zenoh's defaults, with which a cut link can freeze the router for 10 s and the link
cut test fails).
"""

from __future__ import annotations

import itertools
import json
import os
import secrets
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import pytest

from tests.env_file import read_env_file

pytestmark = pytest.mark.system

ROOT = Path(__file__).resolve().parents[2]
NETCHECK = ROOT / "deploy" / "tools" / "netcheck.py"
CERTS_SCRIPT = ROOT / "deploy" / "certs" / "make-test-certs.sh"
ROUTER_CONFIG = ROOT / "deploy" / "zenoh" / "jetson-router.json5"
CLIENT_CONFIG = ROOT / "deploy" / "zenoh" / "workstation-client.json5"
JETSON_CLIENT_CONFIG = ROOT / "deploy" / "zenoh" / "jetson-client.json5"
#: Perception's own client config on the workstation (compose.yaml mounts it).
PERCEPTION_CLIENT_CONFIG = ROOT / "deploy" / "zenoh" / "perception-client.json5"
#: The router's environment as compose gives it (its Zenoh runtime threads: the file says why).
ROUTER_ENV = ROOT / "deploy" / "config" / "router.env"

#: The link between the namespaces: addresses exist only inside them.
CTL_ADDR = "10.87.0.1"
GPU_ADDR = "10.87.0.2"
PORT = 7447
ROUTER_ENDPOINT = f"tls/{CTL_ADDR}:{PORT}"
#: How the Jetson's own services reach it, as deployed (deploy/zenoh/jetson-client.json5).
LOCAL_ROUTER_ENDPOINT = f"tls/127.0.0.1:{PORT}"
RIG = "rig1"

#: What the perception identity must not be able to put (paths under bris/<rig>/).
FORBIDDEN_FOR_PERCEPTION = (
    "cmd/tendon/approved",
    "cmd/tendon/action/approved",
    "cmd/linear/approved",
    "cmd/arm/velocity/approved",
    "cmd/arm/waypoint/approved",
    "safety/estop",
    "safety/state",
    "safety/phase",
    "health/supervisor",
)


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], check=False, capture_output=True, text=True, timeout=10)


class EventLog:
    """JSON lines from a process' stdout, collected by a thread; waits are bounded."""

    def __init__(self, stream: IO[bytes]) -> None:
        self.events: list[dict[str, Any]] = []
        self._changed = threading.Condition()
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream: IO[bytes]) -> None:
        for line in stream:
            try:
                event = json.loads(line)
            except json.JSONDecodeError:
                continue
            with self._changed:
                self.events.append(event)
                self._changed.notify_all()

    def mark(self) -> int:
        with self._changed:
            return len(self.events)

    def since(self, start: int) -> list[dict[str, Any]]:
        with self._changed:
            return list(self.events[start:])

    def wait_for(
        self,
        predicate: Callable[[list[dict[str, Any]]], bool],
        what: str,
        timeout_s: float = 15.0,
        start: int = 0,
    ) -> list[dict[str, Any]]:
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while not predicate(self.events[start:]):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
                self._changed.wait(min(remaining, 0.2))
            return list(self.events[start:])


@dataclass
class Proc:
    name: str
    process: subprocess.Popen[bytes]
    log: EventLog
    stderr_path: Path

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")[-3000:]


@dataclass
class TwoHosts:
    ctl: str
    gpu: str
    gpu_link: str
    certs: Path
    rogue_certs: Path
    work: Path
    procs: list[Proc] = field(default_factory=list)
    router: Proc | None = None
    #: Processes several tests use (``_start_long_lived``).
    services: dict[str, Proc] = field(default_factory=dict)
    #: Router events up to here were logged with only the router and the stand-in running.
    quiet_events: int = 0

    def start(
        self, name: str, netns: str, args: list[str], env: dict[str, str] | None = None
    ) -> Proc:
        stderr_path = self.work / f"{name}.log"
        process = subprocess.Popen(
            ["ip", "netns", "exec", netns, sys.executable, str(NETCHECK), *args],
            stdin=subprocess.PIPE,  # closing it stops the process (netcheck's contract)
            stdout=subprocess.PIPE,
            stderr=stderr_path.open("wb"),
            cwd=ROOT,
            env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})},
        )
        assert process.stdout is not None
        proc = Proc(name, process, EventLog(process.stdout), stderr_path)
        self.procs.append(proc)
        return proc

    def client(
        self,
        name: str,
        identity: str,
        *extra: str,
        netns: str | None = None,
        tls_dir: Path | None = None,
        config: Path = CLIENT_CONFIG,
    ) -> Proc:
        return self.start(
            name,
            netns or self.gpu,
            [
                "client",
                "--config",
                str(config),
                "--tls-dir",
                str(tls_dir or self.certs / identity),
                "--identity",
                identity,
                "--connect",
                LOCAL_ROUTER_ENDPOINT if netns == self.ctl else ROUTER_ENDPOINT,
                "--rig",
                RIG,
                *extra,
            ],
        )

    def finish(self, proc: Proc, timeout_s: float = 20.0) -> int:
        """Close its stdin (its cue to stop) and wait; kill if it hangs."""
        if proc.process.stdin is not None and not proc.process.stdin.closed:
            proc.process.stdin.close()
        try:
            return proc.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.process.kill()
            proc.process.wait()
            raise AssertionError(f"{proc.name} did not stop; stderr:\n{proc.stderr()}") from None

    def close(self) -> None:
        for proc in self.procs:
            if proc.process.poll() is None:
                if proc.process.stdin is not None and not proc.process.stdin.closed:
                    proc.process.stdin.close()
                proc.process.terminate()
        for proc in self.procs:
            try:
                proc.process.wait(5)
            except subprocess.TimeoutExpired:
                proc.process.kill()
                proc.process.wait()


def _make_namespaces(tag: str) -> tuple[str, str, str]:
    ctl, gpu = f"bris-ctl-{tag}", f"bris-gpu-{tag}"
    ctl_link, gpu_link = f"bc{tag}", f"bg{tag}"  # interface names: 15 characters at most
    steps = [
        ("netns", "add", ctl),
        ("netns", "add", gpu),
        ("link", "add", ctl_link, "type", "veth", "peer", "name", gpu_link),
        ("link", "set", ctl_link, "netns", ctl),
        ("link", "set", gpu_link, "netns", gpu),
        ("-n", ctl, "addr", "add", f"{CTL_ADDR}/30", "dev", ctl_link),
        ("-n", gpu, "addr", "add", f"{GPU_ADDR}/30", "dev", gpu_link),
        ("-n", ctl, "link", "set", "lo", "up"),
        ("-n", gpu, "link", "set", "lo", "up"),
        ("-n", ctl, "link", "set", ctl_link, "up"),
        ("-n", gpu, "link", "set", gpu_link, "up"),
    ]
    for step in steps:
        result = _ip(*step)
        if result.returncode != 0:
            raise RuntimeError(f"ip {' '.join(step)}: {result.stderr.strip()}")
    return ctl, gpu, gpu_link


def _remove_namespaces(tag: str) -> None:
    # Deleting a namespace deletes the veth end inside it, and with it the peer.
    for ns in (f"bris-ctl-{tag}", f"bris-gpu-{tag}"):
        _ip("netns", "del", ns)
    _ip("link", "del", f"bc{tag}")  # only if it never moved into its namespace


def _router_env() -> dict[str, str]:
    """deploy/config/router.env; BRIS_TWO_HOST_ROUTER_RUNTIME replaces its ZENOH_RUNTIME
    (empty: Zenoh's default threads) to compare a router without the fix."""
    env = read_env_file(ROUTER_ENV)
    runtime = os.environ.get("BRIS_TWO_HOST_ROUTER_RUNTIME")
    if runtime is not None:
        env["ZENOH_RUNTIME"] = runtime or "()"  # Zenoh rejects an empty value
    return env


def _namespaces_unavailable() -> str | None:
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"bris-probe-{secrets.token_hex(3)}"
    result = _ip("netns", "add", probe)
    _ip("netns", "del", probe)
    if result.returncode != 0:
        return f"this machine forbids network namespaces: {result.stderr.strip()}"
    return None


@pytest.fixture(scope="module")
def hosts(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TwoHosts]:
    reason = _namespaces_unavailable()
    if reason:
        pytest.skip(reason)
    work = tmp_path_factory.mktemp("two-host")
    certs, rogue = work / "certs", work / "rogue"
    env = {**os.environ, "ROUTER_SANS": f"IP:{CTL_ADDR},DNS:localhost,IP:127.0.0.1"}
    needed = ("router", "perception", "supervisor", "console", "estop", "camera")
    for out, identities in ((certs, needed), (rogue, ("perception",))):
        made = subprocess.run(
            ["bash", str(CERTS_SCRIPT), str(out), *identities],
            check=False,
            capture_output=True,
            text=True,
            env=env,
            timeout=60,
        )
        assert made.returncode == 0, made.stderr
    tag = secrets.token_hex(4)
    try:
        ctl, gpu, gpu_link = _make_namespaces(tag)
        rig = TwoHosts(ctl, gpu, gpu_link, certs, rogue, work)
        try:
            rig.router = rig.start(
                "router",
                ctl,
                [
                    "router",
                    "--config",
                    str(ROUTER_CONFIG),
                    "--tls-dir",
                    str(certs / "router"),
                    "--listen",
                    f"tls/0.0.0.0:{PORT}",
                ],
                env=_router_env(),
            )
            rig.router.log.wait_for(
                lambda evs: any(e["event"] == "ready" for e in evs), "the router to listen"
            )
            _start_long_lived(rig)
            yield rig
        finally:
            rig.close()
    finally:
        _remove_namespaces(tag)


def _router(hosts: TwoHosts) -> Proc:
    assert hosts.router is not None
    return hosts.router


def _puts(events: list[dict[str, Any]], path: str, *, marker: bool | None = None) -> list[Any]:
    key = f"bris/{RIG}/{path}"
    return [
        e
        for e in events
        if e["event"] == "put" and e["key"] == key and (marker is None or e["marker"] is marker)
    ]


def _alive(events: list[dict[str, Any]], name: str, alive: bool) -> list[dict[str, Any]]:
    key = f"bris/{RIG}/alive/{name}"
    return [e for e in events if e["event"] == "alive" and e["key"] == key and e["alive"] is alive]


def _standin(events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Assessments from netcheck's stand-in (not from the real perception service)."""
    return [e for e in events if (e.get("fields") or {}).get("backend") == "netcheck"]


def _service_assessments(events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Assessments from the real perception service (same identity as the stand-in)."""
    return [
        e
        for e in _puts(events, "perception/assessment", marker=False)
        if (e.get("fields") or {}).get("backend") not in (None, "netcheck")
    ]


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def test_assessments_cross_the_link_and_their_latency(hosts: TwoHosts) -> None:
    """The stand-in perception's assessments (50 Hz), logged before anything else ran."""
    events = _router(hosts).log.since(0)[: hosts.quiet_events]
    samples = _standin(_puts(events, "perception/assessment", marker=False))
    assert len(samples) >= LATENCY_SAMPLES
    assert {s["source"] for s in samples} == {"perception"}
    seqs = [s["seq"] for s in samples]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs), "reordered or duplicated"
    latency_ms = [(s["recv_mono_ns"] - s["mono_ns"]) / 1e6 for s in samples]
    assert all(x > 0.0 for x in latency_ms), "a receive before its send: clocks not shared?"
    p50, p99 = _percentile(latency_ms, 0.50), _percentile(latency_ms, 0.99)
    print(
        f"\ntwo-host assessment latency over TLS across the veth link: n={len(samples)}, "
        f"p50={p50:.3f} ms, p99={p99:.3f} ms, max={max(latency_ms):.3f} ms"
    )


def test_perception_identity_cannot_put_commands_estop_or_others_keys(hosts: TwoHosts) -> None:
    router = _router(hosts)
    start = router.log.mark()
    tries = [arg for path in FORBIDDEN_FOR_PERCEPTION for arg in ("--try", path)]
    # The allowed key last: the puts share one priority queue and link, so once its markers
    # are in, every forbidden put before them has been decided on.
    # The spoofed token (alive/tendon-driver) is declared before the first put, and the last
    # of the allowed markers arrives over 200 ms after it (netcheck spaces its rounds).
    forger = hosts.client(
        "perception-forger",
        "perception",
        *tries,
        "--try",
        "perception/assessment",
        "--token-as",
        "tendon-driver",  # a driver's liveliness (no real one runs here to confuse it with)
    )
    repeat = 5
    events = router.log.wait_for(
        lambda evs: len(_puts(evs, "perception/assessment", marker=True)) >= repeat,
        "the perception identity's allowed puts",
        start=start,
    )
    forger.log.wait_for(lambda evs: any(e["event"] == "tried" for e in evs), "the forger's tries")
    for path in FORBIDDEN_FOR_PERCEPTION:
        # Only the forger's marker counts: the supervisor itself puts safety/state meanwhile.
        let_in = _puts(events, path, marker=True)
        assert not let_in, f"the router let the perception identity put {path}"
    assert not _alive(router.log.since(start), "tendon-driver", True), "spoofed token let in"
    assert hosts.finish(forger) == 0, forger.stderr()


def test_only_the_authorised_identities_put_approved_and_estop(hosts: TwoHosts) -> None:
    """The positive side of the same rules, so a deny-everything router cannot pass."""
    router = _router(hosts)
    start = router.log.mark()
    jetson = {"netns": hosts.ctl, "config": JETSON_CLIENT_CONFIG}
    allowed = {
        "supervisor": ("cmd/tendon/approved", "cmd/tendon/action/approved", "safety/state"),
        "console": ("safety/estop", "safety/phase/request"),
        "estop": ("safety/estop",),
    }
    procs = []
    for identity, paths in allowed.items():
        tries = [arg for path in paths for arg in ("--try", path)]
        where: dict[str, Any] = jetson if identity != "console" else {}
        procs.append(hosts.client(f"{identity}-puts", identity, *tries, "--repeat", "1", **where))
    for proc in procs:
        assert hosts.finish(proc) == 0, proc.stderr()
    expected = {p: 0 for paths in allowed.values() for p in paths}
    for paths in allowed.values():
        for p in paths:
            expected[p] += 1
    router.log.wait_for(
        lambda evs: all(len(_puts(evs, p, marker=True)) >= n for p, n in expected.items()),
        "the supervisor's, console's and e-stop's puts",
        start=start,
    )


def test_a_peer_without_a_valid_certificate_is_refused(hosts: TwoHosts) -> None:
    """A certificate from another CA (CN=perception all the same), and none at all."""
    router = _router(hosts)
    start = router.log.mark()
    # CN=perception signed by a stranger; it trusts the real CA, so what fails is the
    # router refusing the client, not the client refusing the router.
    stranger = hosts.work / "rogue-perception"
    shutil.copytree(hosts.rogue_certs / "perception", stranger, dirs_exist_ok=True)
    shutil.copy(hosts.certs / "ca" / "ca.pem", stranger / "ca.pem")
    no_mtls = hosts.work / "no-mtls-client.json5"
    text = CLIENT_CONFIG.read_text(encoding="utf-8")
    assert "enable_mtls: true" in text
    no_mtls.write_text(text.replace("enable_mtls: true", "enable_mtls: false"))
    cases = {
        "certificate-from-another-ca": {"tls_dir": stranger},
        "no-client-certificate": {"config": no_mtls},
    }
    rogues = {
        how: hosts.client(
            f"rogue-{how}",
            "perception",
            "--try",
            "perception/assessment",
            "--token-as",
            "rogue",
            "--connect-timeout-ms",
            "1000",  # the deployed 30 s of retries would all be refused the same way
            **where,  # type: ignore[arg-type]
        )
        for how, where in cases.items()
    }
    for how, rogue in rogues.items():
        code = hosts.finish(rogue)
        assert code == 3, f"{how}: expected a refused session, got {code}:\n{rogue.stderr()}"
        assert any(e["event"] == "refused" for e in rogue.log.since(0)), how
    after = router.log.since(start)
    assert not _puts(after, "perception/assessment", marker=True)
    assert not _alive(after, "rogue", True)


def _start_service(
    hosts: TwoHosts, netns: str, identity: str, service: str, *settings: str, name: str = ""
) -> Proc:
    """A real BRIS service (``bris run``) in a namespace: a TLS client of the router with
    the identity's certificate, through the host's client config as deployed."""
    jetson = netns == hosts.ctl
    template = (
        JETSON_CLIENT_CONFIG
        if jetson
        else PERCEPTION_CLIENT_CONFIG
        if service == "perception"
        else CLIENT_CONFIG
    )
    config = hosts.work / f"{name or service}-client.json5"
    text = template.read_text(encoding="utf-8")
    config.write_text(text.replace("/etc/bris/tls", str(hosts.certs / identity)))
    endpoint = LOCAL_ROUTER_ENDPOINT if jetson else ROUTER_ENDPOINT
    assignments = [
        f"rig={RIG}",
        f"zenoh.connect={json.dumps([endpoint])}",
        f"zenoh.config_file={config}",
        *settings,
    ]
    stderr_path = hosts.work / f"{name or service}.log"
    command = ["ip", "netns", "exec", netns, sys.executable, "-m", "bris.shared.cli", "run"]
    process = subprocess.Popen(
        [*command, service, *[a for item in assignments for a in ("--set", item)]],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=stderr_path.open("wb"),
        cwd=ROOT,
    )
    assert process.stdout is not None
    proc = Proc(name or service, process, EventLog(process.stdout), stderr_path)
    hosts.procs.append(proc)
    return proc


def _start_supervisor(hosts: TwoHosts) -> Proc:
    """The real supervisor on the Jetson side, expecting perception only: it arms once
    perception is alive."""
    return _start_service(
        hosts, hosts.ctl, "supervisor", "supervisor", 'policy.expected_services=["perception"]'
    )


def _from_supervisor(event: dict[str, Any], path: str) -> dict[str, Any] | None:
    """The fields of a supervisor's message on bris/<rig>/path, else None."""
    if event["event"] != "put" or event["key"] != f"bris/{RIG}/{path}":
        return None
    if event.get("source") != "supervisor":
        return None
    fields: dict[str, Any] = event.get("fields") or {}
    return fields


def _supervisor_armed(event: dict[str, Any]) -> bool:
    state = _from_supervisor(event, "safety/state")
    return state is not None and state.get("level") == "armed"


def _supervisor_says_perception_lost(event: dict[str, Any], only: str | None = None) -> bool:
    state = _from_supervisor(event, "safety/state")
    if state is not None and only in (None, "safety/state"):
        return "perception" in state.get("missing_services", ())
    fault = _from_supervisor(event, "safety/fault")
    if fault is not None and only in (None, "safety/fault"):
        return fault.get("component") == "perception" and fault.get("active") is True
    return False


#: Stand-in assessments measured on a quiet machine, before the other services start.
LATENCY_SAMPLES = 150


def _start_long_lived(hosts: TwoHosts) -> None:
    """What several tests use. First the stand-in perception on the workstation side (its
    identity and token, assessments at 50 Hz) alone, for the latency figure on a quiet
    machine; then, while the access-control tests run, the real services: the supervisor
    and the camera (synthetic frames) on the Jetson side, perception on the workstation's."""
    from bris.services.registry import SERVICES

    hosts.services["standin"] = hosts.client(
        "perception-standin", "perception", "--token", "--assessments-hz", "50"
    )
    router = _router(hosts)
    router.log.wait_for(
        lambda evs: len(_standin(_puts(evs, "perception/assessment"))) >= LATENCY_SAMPLES,
        f"{LATENCY_SAMPLES} stand-in assessments at the router",
        60.0,
    )
    hosts.quiet_events = router.log.mark()
    if "supervisor" in SERVICES:
        hosts.services["supervisor"] = _start_supervisor(hosts)
        _start_health_probes(hosts)
    if "perception" in SERVICES:
        hosts.services["camera-fob"] = _start_service(
            hosts,
            hosts.ctl,
            "camera",
            "camera",
            "instance=camera-fob",
            "camera=fob",
            "source=synthetic",
            name="camera-fob",
        )
        # e.g. BRIS_TWO_HOST_PERCEPTION_SET='backend=depth-anything-small;device=cuda'
        extra = [s for s in os.environ.get("BRIS_TWO_HOST_PERCEPTION_SET", "").split(";") if s]
        hosts.services["perception"] = _start_service(
            hosts, hosts.gpu, "perception", "perception", *extra
        )


def test_the_perception_service_assesses_jetson_frames_across_the_link(hosts: TwoHosts) -> None:
    """The real services: the camera (synthetic frames) on the Jetson side, perception on
    the workstation side, each with its own identity; the figure is a FOB frame's stamp on
    the Jetson to its assessment back at the Jetson's router (inference included)."""
    if "perception" not in hosts.services:
        pytest.fail("no perception service registered")
    router = _router(hosts)
    start = 0  # they started with the router
    camera, perception = hosts.services["camera-fob"], hosts.services["perception"]
    wanted = 30

    def enough(evs: list[dict[str, Any]]) -> bool:
        if perception.process.poll() is not None:
            return True  # gone: reported below
        return len(_service_assessments(evs)) >= wanted

    events = router.log.wait_for(enough, f"{wanted} assessments from the service", 120.0, start)
    if perception.process.poll() is not None:
        log = perception.stderr()
        if "BackendUnavailableError" in log:
            pytest.skip(f"perception's default backend is not available here: {log[-300:]}")
        raise AssertionError(f"perception exited {perception.process.returncode}:\n{log}")
    assessments = _service_assessments(events)[:wanted]
    frames = {(f["seq"], f["stamp_ns"]): f for f in _puts(events, "camera/fob")}
    assert frames and {f.get("source") for f in frames.values()} == {"camera-fob"}
    matched = [
        (frames[key], e)
        for e in assessments
        if (key := (e["fields"]["frame_seq"], e["fields"]["frame_stamp_ns"])) in frames
    ]
    assert len(matched) == len(assessments), "an assessment of a frame the router never saw"
    # Both arrivals on the router's clock: the frame out to the workstation, inference, the
    # assessment back.
    round_trip_ms = [(a["recv_mono_ns"] - f["recv_mono_ns"]) / 1e6 for f, a in matched]
    link_ms = [(e["recv_mono_ns"] - e["mono_ns"]) / 1e6 for e in assessments]
    assert all(x > 0 for x in round_trip_ms) and all(x > 0 for x in link_ms)
    print(
        f"\nreal perception across the link: n={len(assessments)}; a FOB frame at the Jetson's "
        f"router → its assessment back there: p50={_percentile(round_trip_ms, 0.5):.1f} ms, "
        f"p99={_percentile(round_trip_ms, 0.99):.1f} ms; assessment publish → router: "
        f"p50={_percentile(link_ms, 0.5):.2f} ms, p99={_percentile(link_ms, 0.99):.2f} ms"
    )
    # Both keep running: the link cut below takes perception away with the stand-in.
    assert camera.process.poll() is None, camera.stderr()


#: Health probes (compose's healthcheck) started with the supervisor: name → wait.
PROBES = {"supervisor": "30", "no-such-service": "1.5"}  # health comes at 1 Hz


def _start_health_probes(hosts: TwoHosts) -> None:
    """What compose's healthcheck runs in the supervisor's container, with its identity and
    client config (written by _start_service), started now and read by a test later."""
    config = hosts.work / "supervisor-client.json5"
    settings = [
        f"rig={RIG}",
        f"zenoh.connect={json.dumps([LOCAL_ROUTER_ENDPOINT])}",
        f"zenoh.config_file={config}",
    ]
    assignments = [a for item in settings for a in ("--set", item)]
    for name, wait in PROBES.items():
        hosts.start(
            f"probe-{name}",
            hosts.ctl,
            ["health", "--service", name, "--wait-s", wait, *assignments],
        )


def test_the_compose_healthcheck_probe_over_tls(hosts: TwoHosts) -> None:
    """Healthy for the running supervisor, unhealthy for a service that is not there."""
    if "supervisor" not in hosts.services:
        pytest.fail("no supervisor service registered")
    probes = {p.name: p for p in hosts.procs if p.name.startswith("probe-")}
    codes = {name: hosts.finish(probes[f"probe-{name}"], 60.0) for name in PROBES}
    assert codes["supervisor"] == 0, probes["probe-supervisor"].stderr()
    assert codes["no-such-service"] == 1, probes["probe-no-such-service"].stderr()


#: How long the link cut's consequences may take to reach the router's listener: ten leases
#: (500 ms) for the router to drop perception and the supervisor to react, yet below Zenoh's
#: 10 s TLS linger, so a router frozen by a dead link's close (deploy/config/router.env)
#: fails here instead of passing late. The measured times are printed.
REACTION_WAIT_S = 5.0
#: After the cut, the supervisor's state must still arrive later than this: four leases past
#: the router closing the dead links (about one lease after the cut).
STILL_ROUTING_AFTER_S = 2.5


def _traffic(events: list[dict[str, Any]], cut_ns: int) -> str:
    """What a router log holds, for a failure message: per key and source the count and
    the last arrival relative to the cut, and every liveliness change."""
    seen: dict[tuple[str, str], tuple[int, float]] = {}
    lines = []
    for e in events:
        t_ms = (e.get("recv_mono_ns", e.get("mono_ns", cut_ns)) - cut_ns) / 1e6
        if e["event"] == "put":
            k = (e["key"].removeprefix(f"bris/{RIG}/"), str(e.get("source")))
            seen[k] = (seen.get(k, (0, 0.0))[0] + 1, t_ms)
        elif e["event"] == "alive":
            lines.append(
                f"{e['key'].rsplit('/', 1)[-1]} {'up' if e['alive'] else 'down'} {t_ms:+.0f} ms"
            )
    lines += [f"{key}@{src} n={n} last {t:+.0f} ms" for (key, src), (n, t) in sorted(seen.items())]
    return "; ".join(lines)


def test_cutting_the_link_drops_perception_and_the_supervisor_reacts(hosts: TwoHosts) -> None:
    """Runs last in this module: the link stays cut. The supervisor expects perception only,
    so it arms once perception is there; cutting the link must take perception away."""
    router = _router(hosts)
    supervisor = hosts.services.get("supervisor")

    def ready(evs: list[dict[str, Any]]) -> bool:
        if supervisor is None:
            return bool(_alive(evs, "perception", True))
        if supervisor.process.poll() is not None:
            raise AssertionError(f"the supervisor exited:\n{supervisor.stderr()}")
        states = [f for e in evs if (f := _from_supervisor(e, "safety/state")) is not None]
        return (
            bool(states)
            and states[-1].get("level") == "armed"
            and not states[-1].get("missing_services")
        )

    def still_routing(evs: list[dict[str, Any]]) -> bool:
        """The supervisor's 10 Hz state still reaches the router well after the dead links
        were closed: a router frozen by their close (deploy/config/router.env) takes in
        nothing for 10 s, and the reaction alone may slip in just before it freezes."""
        after_ns = cut_ns + round(STILL_ROUTING_AFTER_S * 1e9)
        return any(
            _from_supervisor(e, "safety/state") is not None and e["recv_mono_ns"] > after_ns
            for e in evs
        )

    def reacted(evs: list[dict[str, Any]]) -> bool:
        if not _alive(evs, "perception", False):
            return False
        if supervisor is None:
            return True
        said = all(
            any(_supervisor_says_perception_lost(e, path) for e in evs)
            for path in ("safety/fault", "safety/state")
        )
        return said and still_routing(evs)

    with_supervisor = " (and the supervisor armed with it)" if supervisor else ""
    router.log.wait_for(ready, f"perception alive{with_supervisor}", 60.0)
    cut_index = router.log.mark()
    cut_ns = time.monotonic_ns()
    result = _ip("-n", hosts.gpu, "link", "set", hosts.gpu_link, "down")
    assert result.returncode == 0, result.stderr
    try:
        events = router.log.wait_for(
            reacted, f"perception's loss seen{with_supervisor}", REACTION_WAIT_S, cut_index
        )
    except AssertionError as exc:
        before = router.log.since(0)[:cut_index]
        after = router.log.since(cut_index)
        raise AssertionError(
            f"{exc}\nrouter events before the cut ({len(before)}): {_traffic(before, cut_ns)}"
            f"\nafter ({len(after)}): {_traffic(after, cut_ns)}"
            f"\nsupervisor log:\n{supervisor.stderr() if supervisor else ''}"
        ) from None
    gone = _alive(events, "perception", False)[0]
    detection_ms = (gone["mono_ns"] - cut_ns) / 1e6
    assert detection_ms > 0
    figures = f"router dropped perception's liveliness after {detection_ms:.0f} ms"
    if supervisor is not None:
        fault = next(e for e in events if _supervisor_says_perception_lost(e, "safety/fault"))
        state = next(e for e in events if _supervisor_says_perception_lost(e, "safety/state"))
        fields = state.get("fields") or {}
        figures += (
            f"; the supervisor's fault {fault['fields'].get('code')}/perception reached the "
            f"router {(fault['recv_mono_ns'] - cut_ns) / 1e6:.0f} ms after the cut, its safety "
            f"state {(state['recv_mono_ns'] - cut_ns) / 1e6:.0f} ms after (level="
            f"{fields.get('level')}, missing={fields.get('missing_services')})"
        )
        states = [cut_ns] + [
            e["recv_mono_ns"] for e in events if _from_supervisor(e, "safety/state") is not None
        ]
        gap_ms = max(b - a for a, b in itertools.pairwise(states)) / 1e6
        figures += f"; longest gap in its 10 Hz state at the router after the cut {gap_ms:.0f} ms"
    else:
        figures += " (no supervisor registered: liveliness only)"
    print(f"\nlink cut (lease 500 ms, 4 keep-alives per lease): {figures}")
    if os.environ.get("BRIS_TWO_HOST_TRAFFIC"):
        print(f"router traffic before the cut: {_traffic(router.log.since(0)[:cut_index], cut_ns)}")
        print(f"after: {_traffic(router.log.since(cut_index), cut_ns)}")
