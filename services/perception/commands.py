"""``bris`` subcommands that belong to the perception package (see :mod:`bris.shared.cli`).

Only argparse at import time: ``bris --help`` imports every commands module.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bris.shared.lazy import call as _call


def _seeds(text: str) -> list[int]:
    try:
        seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"seeds must be integers separated by commas: {text!r}"
        ) from None
    if not seeds:
        raise argparse.ArgumentTypeError("no seeds given")
    return seeds


def add_commands(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
    bench_sub: argparse._SubParsersAction[argparse.ArgumentParser],
) -> None:
    """Add this package's subcommands to ``bris`` (``sub``) and ``bris bench`` (``bench_sub``)."""
    perception = sub.add_parser(
        "perception",
        help="depth perception: evaluate against the simulator, re-train the CPU default",
        description="Monocular depth on the FOB video: tip-to-carina distance, zone, cue.",
    )
    actions = perception.add_subparsers(dest="perception_command", metavar="ACTION", required=True)
    ev = actions.add_parser(
        "eval",
        help="carina-distance error, zone accuracy, lumen error, fps over simulated insertions",
        description="Render insertions through each airway (several seeds) and score a "
        "backend against the simulator's ground truth.",
    )
    ev.add_argument(
        "--airway",
        action="append",
        required=True,
        help="standard, constrained or a spec file (repeatable)",
    )
    ev.add_argument(
        "--backend", default="tiny", help="tiny, depth-anything-small, depth-anything-base, oracle"
    )
    ev.add_argument(
        "--seeds",
        type=_seeds,
        default=None,
        help="comma-separated (default: the held-out seeds, docs/perception.md)",
    )
    ev.add_argument("--cache", type=Path, default=None, help="keep rendered frames here (reused)")
    ev.add_argument("--json", action="store_true", help="one JSON object on stdout")
    ev.set_defaults(
        handler=lambda a: _call(
            "bris.services.perception.evaluate:main",
            airways=a.airway,
            backend=a.backend,
            seeds=a.seeds,
            cache=a.cache,
            as_json=a.json,
        )
    )
    train = actions.add_parser(
        "train",
        help="re-train the CPU default's network on simulator renders (a few minutes)",
        description="Render training frames from the development airways (seeds 1000+) and "
        "train the tiny depth network; writes the package's weights unless --out is given.",
    )
    train.add_argument("--frames", type=int, default=640, help="frames to render (default 640)")
    train.add_argument("--seeds", type=int, default=8, help="seeds per airway (default 8)")
    train.add_argument("--epochs", type=int, default=10, help="epochs (default 10; 0: render only)")
    train.add_argument("--out", type=Path, default=None, help="weights file to write")
    train.add_argument(
        "--init", type=Path, default=None, help="start from these weights (a fine-tune)"
    )
    train.add_argument(
        "--data",
        type=Path,
        action="append",
        default=None,
        help="npz of frames (repeatable): those present are reused, the first missing one "
        "receives the frames rendered now",
    )
    train.add_argument(
        "--first-seed", type=int, default=1000, help="first training seed (1000-1999)"
    )
    train.add_argument(
        "--oesophagus",
        type=float,
        default=None,
        help="fraction of the rendered poses in the oesophagus (default: none)",
    )
    train.add_argument("--json", action="store_true", help="one JSON object on stdout")
    train.set_defaults(
        handler=lambda a: _call(
            "bris.services.perception.train:main",
            frames=a.frames,
            seeds=a.seeds,
            epochs=a.epochs,
            out=a.out,
            data=a.data,
            as_json=a.json,
            first_seed=a.first_seed,
            init=a.init,
            **({} if a.oesophagus is None else {"oesophagus_fraction": a.oesophagus}),
        )
    )
    bench = bench_sub.add_parser(
        "perception",
        help="perception frames/s and latency per backend, 256 and 518 px",
        description="Benchmark: the per-frame pipeline for each backend available here.",
    )
    bench.add_argument("--json", action="store_true", help="one JSON object on stdout")
    bench.add_argument("--seconds", type=float, default=None, help="seconds per size and backend")
    bench.set_defaults(
        handler=lambda a: _call(
            "bris.services.perception.bench:main", as_json=a.json, seconds=a.seconds
        )
    )
