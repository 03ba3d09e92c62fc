"""``bris`` subcommands that belong to the supervisor package (see :mod:`bris.shared.cli`).

Only argparse at import time: ``bris --help`` imports every commands module.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bris.shared.lazy import call as _call


def add_commands(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
    bench_sub: argparse._SubParsersAction[argparse.ArgumentParser],
) -> None:
    """Add this package's subcommands to ``bris`` (``sub``) and ``bris bench`` (``bench_sub``)."""
    loop = bench_sub.add_parser(
        "loop",
        help="backbone → approved tendon command in the servo; e-stop → every actuator safe",
        description="Benchmark: the control loop on loopback through the supervisor, and the "
        "e-stop to every actuator's safe state (p50/p99).",
    )
    loop.add_argument("--json", action="store_true", help="one JSON object on stdout")
    loop.add_argument("--seconds", type=float, default=None, help="how long to measure")
    loop.add_argument(
        "--chain",
        choices=("auto", "mpc", "standin"),
        default="auto",
        help="through the real mpc or the stand-in request publisher (auto: mpc if registered)",
    )
    loop.add_argument("--logs", type=Path, default=None, help="keep the services' logs in DIR")
    loop.add_argument(
        "--realtime",
        type=int,
        default=0,
        metavar="PRIORITY",
        help="run the mpc and the supervisor SCHED_FIFO at PRIORITY (needs CAP_SYS_NICE)",
    )
    loop.set_defaults(
        handler=lambda a: _call(
            "bris.services.supervisor.bench:main",
            as_json=a.json,
            seconds=a.seconds,
            chain=a.chain,
            log_dir=a.logs,
            realtime_priority=a.realtime,
        )
    )
    table = sub.add_parser(
        "safety",
        help="the supervisor's procedure and gate tables",
        description="Print the procedure's transitions and the gate table (what each phase "
        "permits).",
    )
    table.add_argument("--json", action="store_true", help="one JSON object on stdout")
    table.set_defaults(
        handler=lambda a: _call("bris.services.supervisor.tables:main", as_json=a.json)
    )
