"""Check a BRIS deployment's Zenoh from the inside: a router, an identity's client, a probe.

    python deploy/tools/netcheck.py router --config deploy/zenoh/jetson-router.json5 \\
        --tls-dir OUT/router --listen tls/0.0.0.0:7447
    python deploy/tools/netcheck.py client --config deploy/zenoh/workstation-client.json5 \\
        --tls-dir OUT/perception --identity perception --try cmd/tendon/approved
    python deploy/tools/netcheck.py health --service tendon-driver     (compose healthcheck)

``router`` runs a Zenoh router in this Python process from a deploy/zenoh config (where no
zenohd is installed, and in tests) and prints, one JSON object a line on stdout, every
sample that entered it on ``--watch`` keys and every liveliness change: what the router
let through its access control, with receive times on this host's monotonic clock.
``client`` joins as one identity: it may hold that identity's liveliness token, publish
airway assessments at a rate, and try puts on keys (``--try``), so an operator can check on
a real rig that the router refuses what it should. ``health`` exits 0 when the named
service's health message arrives in time with a live state, else 1: what compose's
healthcheck runs inside each container.

``router`` and ``client`` run until their stdin closes or SIGTERM, so they die with the
process that started them. Run ``router`` with deploy/config/router.env in its environment
(ZENOH_RUNTIME), as compose runs zenohd. /etc/bris/tls in a config is replaced by ``--tls-dir`` (an
identity folder from deploy/certs/make-test-certs.sh).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import Any

import zenoh

from bris.schemas.messages import Cue, HealthState, ServiceHealth, Zone
from bris.schemas.topics import ROOT, Topics, liveliness_key
from bris.shared import codec
from bris.shared.bus import Bus, ZenohSettings, ZenohTransport
from bris.shared.config import ConfigError, ServiceConfig, load_config

#: Where the deploy/zenoh configs expect an identity's folder (compose mounts it there).
CONTAINER_TLS_DIR = "/etc/bris/tls"
#: The payload of a ``--try`` put: recognisable in a router's log, decodes as no message.
TRY_MARKER = b"netcheck-try"

_out_lock = threading.Lock()


def emit(event: str, **fields: Any) -> None:
    """One JSON object a line on stdout, flushed: the parent reads them as they come."""
    line = json.dumps({"event": event, **fields})
    with _out_lock:
        sys.stdout.write(line + "\n")
        sys.stdout.flush()


def localized_config(config: Path, tls_dir: Path, out_dir: Path) -> Path:
    """A copy of ``config`` whose certificate paths point into ``tls_dir``."""
    text = config.read_text(encoding="utf-8")
    if CONTAINER_TLS_DIR not in text:
        raise SystemExit(f"netcheck: {config} names no {CONTAINER_TLS_DIR}/ paths to replace")
    for name in ("ca.pem", "identity.pem", "identity.key"):
        if not (tls_dir / name).is_file():
            raise SystemExit(f"netcheck: {tls_dir} has no {name} (make-test-certs.sh makes it)")
    out = out_dir / config.name
    out.write_text(text.replace(CONTAINER_TLS_DIR, str(tls_dir.resolve())), encoding="utf-8")
    return out


#: Messages up to this size are logged with their fields (faults, safety state, health).
LOG_FIELDS_MAX_BYTES = 4096


def _message_fields(payload: bytes) -> dict[str, Any]:
    """The sender's header (source, seq, stamps) if the payload is a BRIS message, and the
    other fields of a small one (bytes shown by their length)."""
    try:
        data = codec.unpack(payload)
    except codec.DecodeError:
        return {}
    header = data.get("header") if isinstance(data, dict) else None
    if not isinstance(header, dict):
        return {}
    out: dict[str, Any] = {k: header.get(k) for k in ("source", "seq", "stamp_ns", "mono_ns")}
    if len(payload) <= LOG_FIELDS_MAX_BYTES:
        body = {k: v for k, v in data.items() if k != "header"}
        out["fields"] = json.loads(json.dumps(body, default=lambda v: f"<{len(v)} bytes>"))
    return out


#: Set when stdin closes or on SIGTERM/SIGINT (``install_stop``).
STOP = threading.Event()


def install_stop() -> None:
    """Stop on SIGTERM/SIGINT or when stdin closes (the parent went away). Main thread only."""

    def on_signal(signum: int, frame: FrameType | None) -> None:
        STOP.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    def watch_stdin() -> None:
        sys.stdin.read()
        STOP.set()

    threading.Thread(target=watch_stdin, daemon=True).start()


class Watch:
    """Log every sample on some keys and every liveliness change, as JSON lines."""

    def __init__(self, session: zenoh.Session, keys: Sequence[str]) -> None:
        self._entities: list[Any] = [session.declare_subscriber(k, self._on_sample) for k in keys]
        alive = session.liveliness().declare_subscriber(f"{ROOT}/*/alive/*", self._on_alive)
        self._entities.append(alive)

    @staticmethod
    def _on_sample(sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        emit(
            "put",
            key=str(sample.key_expr),
            recv_mono_ns=time.monotonic_ns(),
            recv_ns=time.time_ns(),
            marker=payload == TRY_MARKER,
            **_message_fields(payload),
        )

    @staticmethod
    def _on_alive(sample: zenoh.Sample) -> None:
        emit(
            "alive",
            key=str(sample.key_expr),
            alive=sample.kind == zenoh.SampleKind.PUT,
            mono_ns=time.monotonic_ns(),
        )

    def close(self) -> None:
        for entity in self._entities:
            entity.undeclare()
        self._entities = []


def run_router(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory(prefix="netcheck-") as tmp:
        config = zenoh.Config.from_file(str(localized_config(args.config, args.tls_dir, Path(tmp))))
        if args.listen:
            config.insert_json5("listen/endpoints", json.dumps(args.listen))
        session = zenoh.open(config)
    try:
        # A subscriber in the router's own session sees what its access control let in.
        watch = Watch(session, args.watch or [f"{ROOT}/**"])
        emit("ready", zid=str(session.info.zid()), listen=args.listen)
        STOP.wait()
        watch.close()
    finally:
        session.close()  # type: ignore[no-untyped-call]
    return 0


def _client_settings(args: argparse.Namespace, tmp: Path) -> ZenohSettings:
    config = localized_config(args.config, args.tls_dir, tmp)
    if args.connect_timeout_ms is not None:
        # Tests of refused peers need not wait out the deployed 30 s of retries.
        loaded = zenoh.Config.from_file(str(config))
        loaded.insert_json5("connect/timeout_ms", json.dumps(args.connect_timeout_ms))
        config.write_text(str(loaded), encoding="utf-8")
    # Mode and listen endpoints come from the client config (the single source).
    return ZenohSettings(connect=tuple(args.connect), config_file=config)


def run_client(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory(prefix="netcheck-") as tmp:
        try:
            transport = ZenohTransport(_client_settings(args, Path(tmp)))
        except zenoh.ZError as exc:
            # Refused (bad certificate, wrong CA) or unreachable: Zenoh's client gives up.
            emit("refused", identity=args.identity, error=str(exc))
            return 3
    bus = Bus(transport, rig=args.rig, source=args.identity)
    try:
        if args.token:
            bus.declare_alive(args.identity)
        for name in args.token_as:  # a token for another service: the router must refuse it
            bus.declare_alive(name)
        watch = Watch(transport.session, args.watch) if args.watch else None
        emit("ready", identity=args.identity, zid=str(transport.session.info.zid()))
        for _ in range(args.repeat):
            for path in args.try_keys:
                transport.session.put(f"{ROOT}/{args.rig}/{path}", TRY_MARKER)
            time.sleep(0.05)
        if args.try_keys:
            emit("tried", identity=args.identity, keys=args.try_keys, repeat=args.repeat)
        if args.assessments_hz > 0:
            _publish_assessments(bus, args.assessments_hz)
        elif args.token or args.token_as or watch is not None:
            STOP.wait()
        if watch is not None:
            watch.close()
    finally:
        bus.close()
    return 0


def _publish_assessments(bus: Bus, rate_hz: float) -> None:
    """A stand-in perception: plausible Zone II assessments at ``rate_hz`` until stopped."""
    publisher = bus.publisher(Topics.ASSESSMENT)
    period_s = 1.0 / rate_hz
    seq = 0
    next_s = time.monotonic()
    while not STOP.is_set():
        publisher.send(
            frame_seq=seq,
            frame_stamp_ns=time.time_ns(),
            carina_distance_m=0.02,
            zone=Zone.II,
            cue=Cue.MAINTAIN,
            lumen_center_px=(128.0, 128.0),
            misalignment_px=(0.0, 0.0),
            confidence=0.9,
            carina_detected=True,
            backend="netcheck",
        )
        seq += 1
        next_s += period_s
        STOP.wait(max(0.0, next_s - time.monotonic()))


def run_health(args: argparse.Namespace) -> int:
    """Healthy = the service's own health message arrives within the wait, not stopping."""
    try:
        config = load_config(ServiceConfig, assignments=args.assignments)
    except ConfigError as exc:
        print(f"netcheck health: {exc}", file=sys.stderr)
        return 2
    name = args.service
    got: list[ServiceHealth] = []
    arrived = threading.Event()
    try:
        transport = ZenohTransport(config.zenoh)
    except zenoh.ZError as exc:
        print(f"netcheck health: cannot reach the bus: {exc}", file=sys.stderr)
        return 1
    bus = Bus(transport, rig=config.rig, source=f"{name}-probe")
    alive = threading.Event()
    try:
        bus.watch_liveliness(
            liveliness_key(config.rig, name), lambda key, up: alive.set() if up else None
        )

        def on_health(message: ServiceHealth) -> None:
            got.append(message)
            arrived.set()

        bus.subscribe(Topics.HEALTH, on_health, name=name)
        arrived.wait(args.wait_s)
    finally:
        bus.close()
    if not got:
        why = "alive but no health message" if alive.is_set() else "not alive"
        print(f"netcheck health: {name}: {why} within {args.wait_s:.1f} s", file=sys.stderr)
        return 1
    state = got[-1].state
    print(f"{name}: {state.value}, up {got[-1].uptime_s:.0f} s", file=sys.stderr)
    return 0 if state in (HealthState.RUNNING, HealthState.DEGRADED) else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="netcheck", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    router = sub.add_parser("router", help="a Zenoh router from a config; logs what enters it")
    router.add_argument("--config", type=Path, required=True, help="deploy/zenoh/*.json5")
    router.add_argument("--tls-dir", type=Path, required=True, help="the router's identity")
    router.add_argument("--listen", action="append", default=[], help="endpoint (repeatable)")
    router.add_argument(
        "--watch", action="append", default=None, help=f"key expression (default {ROOT}/**)"
    )
    router.set_defaults(handler=run_router)

    client = sub.add_parser("client", help="join as one identity; try puts, publish")
    client.add_argument("--config", type=Path, required=True, help="deploy/zenoh/*client.json5")
    client.add_argument("--tls-dir", type=Path, required=True, help="this identity's folder")
    client.add_argument("--identity", required=True, help="the certificate's CN")
    client.add_argument("--connect", action="append", default=[], help="router endpoint")
    client.add_argument("--rig", default="rig1")
    client.add_argument(
        "--connect-timeout-ms", type=int, default=None, help="override the config's connect timeout"
    )
    client.add_argument("--token", action="store_true", help="hold alive/<identity>")
    client.add_argument(
        "--token-as", action="append", default=[], metavar="NAME", help="hold alive/NAME too"
    )
    client.add_argument(
        "--try",
        dest="try_keys",
        action="append",
        default=[],
        metavar="PATH",
        help="put a marker on bris/<rig>/PATH (repeatable)",
    )
    client.add_argument("--repeat", type=int, default=5, help="puts per --try key")
    client.add_argument(
        "--watch",
        action="append",
        default=[],
        metavar="KEYEXPR",
        help="log samples on these keys (what the router forwards to this identity)",
    )
    client.add_argument(
        "--assessments-hz", type=float, default=0.0, help="publish AirwayAssessment at this rate"
    )
    client.set_defaults(handler=run_client)

    health = sub.add_parser("health", help="exit 0 if SERVICE reports healthy (compose)")
    health.add_argument("--service", required=True, help="the service's bus name")
    health.add_argument("--wait-s", type=float, default=3.0, help="health arrives at 1 Hz")
    health.add_argument(
        "--set",
        dest="assignments",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="as for `bris run` (the container's BRIS__* environment applies too)",
    )
    health.set_defaults(handler=run_health)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    zenoh.init_log_from_env_or("error")
    args = build_parser().parse_args(argv)
    if args.command in ("router", "client"):
        install_stop()
    code: int = args.handler(args)
    return code


if __name__ == "__main__":
    sys.exit(main())
