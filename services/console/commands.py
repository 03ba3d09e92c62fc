"""``bris`` subcommands that belong to the console package (see :mod:`bris.shared.cli`).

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
    console = sub.add_parser(
        "console",
        help="the operator console: replay a recording in it, make operator passwords",
        description="The operator console's tools. The live console is a service: "
        "`bris run console --set http_port=8080`.",
    )
    console_sub = console.add_subparsers(dest="console_command", metavar="ACTION", required=True)

    replay = console_sub.add_parser(
        "replay",
        help="the console page driven by an MCAP recording, with a timeline to scrub",
        description="Serve the console page driven by FILE (an MCAP the recorder wrote) "
        "instead of the bus: play, pause, change speed and scrub on the timeline. "
        "Read-only: nothing is published.",
    )
    replay.add_argument("file", type=Path)
    replay.add_argument("--host", default="127.0.0.1", help="address to serve on")
    replay.add_argument("--port", type=int, default=8081, help="port (0: any free one)")
    replay.add_argument("--rate", type=float, default=1.0, help="playback speed (0.1 … 8)")
    replay.add_argument("--play", action="store_true", help="start playing at once")
    replay.set_defaults(
        handler=lambda a: _call(
            "bris.services.console.replay:main",
            path=a.file,
            host=a.host,
            port=a.port,
            rate=a.rate,
            play=a.play,
        )
    )

    shot = console_sub.add_parser(
        "screenshot",
        help="the console page at one instant of a recording, as a PNG",
        description="Serve FILE (an MCAP) as `bris console replay` does, open the page in "
        "headless Chromium, move the timeline to --at (a fraction of the recording) and save "
        "the page as --out.",
    )
    shot.add_argument("file", type=Path)
    shot.add_argument("--out", type=Path, required=True, help="PNG to write")
    shot.add_argument("--at", type=float, default=0.5, help="where in the recording (0 … 1)")
    shot.add_argument("--settle", type=float, default=2.0, help="seconds to let the page draw")
    shot.set_defaults(
        handler=lambda a: _call(
            "bris.services.console.screenshot:main",
            path=a.file,
            out=a.out,
            at_fraction=a.at,
            settle_s=a.settle,
        )
    )

    hasher = console_sub.add_parser(
        "hash-password",
        help="an operator password's scrypt hash, for the console's `operators` config",
        description="Read a password (prompted twice on a terminal, else one line from "
        "stdin) and print its scrypt hash for `operators.NAME` in the console's config.",
    )
    hasher.add_argument("--json", action="store_true", help='print {"hash": ...}')
    hasher.set_defaults(
        handler=lambda a: _call("bris.services.console.tools:hash_password_command", as_json=a.json)
    )

    bench = bench_sub.add_parser(
        "console",
        help="console view rendering cost and websocket picture latency",
        description="Benchmark: the console's view render + JSON, and a picture's latency "
        "from the hand-over to a page on a loopback websocket at 30 Hz.",
    )
    bench.add_argument("--json", action="store_true", help="one JSON object on stdout")
    bench.add_argument("--seconds", type=float, default=None, help="how long to measure")
    bench.set_defaults(
        handler=lambda a: _call(
            "bris.services.console.bench:main", as_json=a.json, seconds=a.seconds
        )
    )
