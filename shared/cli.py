"""``bris``: run services, inspect and replay recordings, benchmark, run the demo.

Every subcommand's work lives in its own module, imported only when that subcommand runs,
so ``bris --help`` is fast and a service does not load what it does not use.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from bris.shared.lazy import call as _call

EPILOG = """\
examples:
  bris demo                                   the simulated stack end to end, recorded
  bris run recorder --set output_dir=rec      one service as this process
  bris mcap verify rec/bris_rig1_*.mcap       check a recording
  bris replay rec/file.mcap --rate 2          republish a recording at 2x speed
  bris bench bus --json                       typed vs raw Zenoh latency
"""


#: Packages whose own ``commands`` module adds subcommands (``bris perception eval``,
#: ``bris bench mpc`` ...) next to the code they run; each must import only argparse.
COMMAND_MODULES = (
    "bris.services.perception.commands",
    "bris.services.dynamics.commands",
    "bris.services.mpc.commands",
    "bris.services.supervisor.commands",
    "bris.services.console.commands",
    "bris.services.trials.commands",
)


def _run(args: argparse.Namespace) -> int:
    from bris.services.registry import SERVICES, definition
    from bris.shared.service import run_service

    if args.service not in SERVICES:
        known = ", ".join(sorted(SERVICES))
        print(f"bris run: no service {args.service!r}; choose one of: {known}", file=sys.stderr)
        return 2
    return run_service(definition(args.service), args.service_args)


def _services(args: argparse.Namespace) -> int:
    from bris.services.registry import SERVICES, definition

    rows = {name: definition(name).summary for name in sorted(SERVICES)}
    if args.json:
        print(json.dumps(rows))
    else:
        for name, summary in rows.items():
            print(f"{name:14s} {summary}")
    return 0


def _schemas(args: argparse.Namespace) -> int:
    from bris.schemas.registry import JSON_DIR, stale_json_schemas, write_json_schemas

    if args.action == "generate":
        for path in write_json_schemas():
            print(path, file=sys.stderr)
        return 0
    stale = stale_json_schemas()
    if stale:
        print(
            f"JSON Schemas out of date in {JSON_DIR}: {', '.join(stale)}\n"
            "run `bris schemas generate` and commit the result",
            file=sys.stderr,
        )
        return 1
    print("JSON Schemas match the models", file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bris",
        description="BRIS: robotic assistant for fiberoptic endotracheal intubation.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    run = sub.add_parser(
        "run",
        help="run one service as this process",
        description="Run one service until SIGTERM/SIGINT. `bris services` lists them; "
        "`bris run NAME --help` shows its options.",
    )
    run.add_argument("service", help="service name (see `bris services`)")
    run.add_argument("service_args", nargs=argparse.REMAINDER, help="--config FILE, --set K=V")
    run.set_defaults(handler=_run)

    services = sub.add_parser(
        "services",
        help="list the services",
        description="List the services `bris run NAME` starts, with a summary of each.",
    )
    services.add_argument("--json", action="store_true")
    services.set_defaults(handler=_services)

    demo = sub.add_parser(
        "demo",
        help="the main job: one simulated intubation, every service its own process, recorded",
        description="Start every service as its own process on an embedded Zenoh (loopback) "
        "with the simulator and a simulated operator, run one procedure from approach to arm "
        "retraction, record all traffic, stop cleanly, verify the MCAP and print a summary.",
    )
    demo.add_argument("--duration", type=float, default=720.0, help="seconds at most (default 720)")
    demo.add_argument("--airway", default="standard", help="standard, constrained or a spec file")
    demo.add_argument("--out", type=Path, default=Path("recordings"), help="output directory")
    demo.add_argument("--json", action="store_true", help="print one JSON summary on stdout")
    demo.set_defaults(
        handler=lambda a: _call(
            "bris.shared.demo:main",
            duration_s=a.duration,
            out_dir=a.out,
            as_json=a.json,
            airway=a.airway,
        )
    )

    mcap = sub.add_parser(
        "mcap",
        help="inspect, verify and export recordings",
        description="Inspect, verify and export the MCAP files the recorder writes.",
    )
    mcap_sub = mcap.add_subparsers(dest="mcap_command", metavar="ACTION", required=True)
    info = mcap_sub.add_parser(
        "info",
        help="channels, schemas, counts, time span",
        description="Print a recording's channels, schemas, message counts and time span.",
    )
    info.add_argument("file", type=Path)
    info.add_argument("--json", action="store_true")
    info.set_defaults(
        handler=lambda a: _call("bris.services.recorder.tools:info", path=a.file, as_json=a.json)
    )
    verify = mcap_sub.add_parser(
        "verify",
        help="every message decodes against its schema; gaps and truncation reported",
        description="Exit 0 if the file is sound, 1 if it has problems (listed), 2 if unreadable.",
    )
    verify.add_argument("file", type=Path)
    verify.add_argument("--json", action="store_true")
    verify.set_defaults(
        handler=lambda a: _call("bris.services.recorder.tools:verify", path=a.file, as_json=a.json)
    )
    export = mcap_sub.add_parser(
        "export",
        help="a JSON-encoded copy that Foxglove opens",
        description="Write OUT, a copy of FILE with every message JSON-encoded against its "
        "JSON Schema, which Foxglove opens.",
    )
    export.add_argument("--json", action="store_true", required=True, help="JSON encoding")
    export.add_argument("file", type=Path)
    export.add_argument("out", type=Path)
    export.set_defaults(
        handler=lambda a: _call(
            "bris.services.recorder.tools:export_json", source=a.file, destination=a.out
        )
    )

    replay = sub.add_parser(
        "replay",
        help="republish a recording with its original timing",
        description="Republish every message of an MCAP file on Zenoh, verbatim, keeping the "
        "original inter-message timing (scaled by --rate).",
    )
    replay.add_argument("file", type=Path)
    replay.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1)")
    replay.add_argument(
        "--connect", action="append", default=[], help="Zenoh endpoint to connect to"
    )
    replay.add_argument("--listen", action="append", default=[], help="Zenoh endpoint to listen on")
    replay.set_defaults(
        handler=lambda a: _call(
            "bris.services.recorder.replay:main",
            path=a.file,
            rate=a.rate,
            connect=a.connect,
            listen=a.listen,
        )
    )

    bench = sub.add_parser(
        "bench",
        help="benchmarks that print figures",
        description="Benchmarks that print figures (one JSON object with --json).",
    )
    bench_sub = bench.add_subparsers(dest="bench_command", metavar="NAME", required=True)
    for name, target, help_text in (
        ("bus", "bris.shared.bench.bus:main", "typed vs raw Zenoh latency between processes"),
        ("recorder", "bris.shared.bench.recorder:main", "recorder loss at 10x nominal rates"),
        ("drivers", "bris.shared.bench.drivers:main", "tendon-driver state rate and latency"),
        ("sim", "bris.shared.bench.sim:main", "physics real-time factor and render fps"),
    ):
        b = bench_sub.add_parser(name, help=help_text, description=f"Benchmark: {help_text}.")
        b.add_argument("--json", action="store_true", help="one JSON object on stdout")
        b.add_argument("--seconds", type=float, default=None, help="how long to measure")
        b.set_defaults(
            handler=lambda a, target=target: _call(target, as_json=a.json, seconds=a.seconds)
        )

    for module_name in COMMAND_MODULES:
        importlib.import_module(module_name).add_commands(sub, bench_sub)

    sim = sub.add_parser(
        "sim",
        help="the simulated rig: pictures",
        description="The MuJoCo rig that stands in for the hardware. `snapshot` renders it.",
    )
    sim_sub = sim.add_subparsers(dest="sim_command", metavar="ACTION", required=True)
    snapshot = sim_sub.add_parser(
        "snapshot",
        help="tip-camera RGB and depth at several insertion depths, and a cut-away, as PNG",
        description="Render the FOB tip camera (RGB and depth) at the mouth, the glottis, "
        "mid-trachea, 2 cm above the carina and in a bronchus, the mouthpiece view and a "
        "cut-away of the airway with the FOB, into --out as PNG files.",
    )
    snapshot.add_argument(
        "--airway", default="standard", help="standard, constrained or a spec file (JSON)"
    )
    snapshot.add_argument("--out", type=Path, required=True, help="output directory")
    snapshot.set_defaults(
        handler=lambda a: _call("bris.services.sim.snapshot:main", airway=a.airway, out_dir=a.out)
    )

    schemas = sub.add_parser(
        "schemas",
        help="generate or check the checked-in JSON Schemas",
        description="generate: write the JSON Schema of every message model into "
        "schemas/json/; check: exit 1 if the checked-in ones differ from the models.",
    )
    schemas.add_argument("action", choices=["generate", "check"])
    schemas.set_defaults(handler=_schemas)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    handler: Callable[[argparse.Namespace], int] = args.handler
    return handler(args)


if __name__ == "__main__":
    sys.exit(main())
