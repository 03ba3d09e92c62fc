"""``bris experiment``: the paper's trials in simulation (see :mod:`.experiment`).

Only argparse at import time: ``bris --help`` imports every commands module.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def _experiment(args: argparse.Namespace) -> int:
    from bris.services.trials.experiment import main

    return main(
        airways=args.airway,
        trials=args.trials,
        seed=args.seed,
        baseline=args.baseline,
        unguided=args.unguided,
        jobs=args.jobs,
        out_dir=args.out,
        as_json=args.json,
        perception_backend=args.backend,
        paper=args.protocol == "paper",
        resume=args.resume,
        report_only=args.report,
    )


def add_commands(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
    bench_sub: argparse._SubParsersAction[argparse.ArgumentParser],
) -> None:
    """Add ``bris experiment``."""
    experiment = sub.add_parser(
        "experiment",
        help="simulated intubation trials: the paper's figures and a report",
        description="Run simulated intubations in lockstep (the deployed services on an "
        "in-process bus) with the simulated operator: guided trials, baseline repeats without "
        "shape-aware control, unguided repeats (the ablation). `bris experiment paper` is the "
        "paper's protocol: 24 standard + 24 constrained, 8 + 8 of each comparison.",
    )
    experiment.add_argument(
        "protocol", nargs="?", choices=["paper"], help="the paper's 48-trial protocol"
    )
    experiment.add_argument(
        "--airway",
        action="append",
        default=[],
        help="standard, constrained or a spec file (repeatable; default standard)",
    )
    experiment.add_argument("--trials", type=int, default=4, help="guided trials per airway")
    experiment.add_argument("--baseline", type=int, default=None, help="default trials/3")
    experiment.add_argument("--unguided", type=int, default=None, help="default trials/3")
    experiment.add_argument("--seed", type=int, default=0)
    experiment.add_argument("--jobs", type=int, default=None, help="worker processes")
    experiment.add_argument(
        "--backend", default=None, help="perception backend (default: the service's)"
    )
    experiment.add_argument(
        "--out", type=Path, default=None, help="write trials.json, report.md and plots here"
    )
    experiment.add_argument(
        "--resume",
        action="store_true",
        help="go on with the trials already in --out (trials.jsonl): run only the rest",
    )
    experiment.add_argument(
        "--report",
        action="store_true",
        help="run nothing: the summary and report of the trials already in --out",
    )
    experiment.add_argument("--json", action="store_true", help="one JSON object on stdout")
    experiment.set_defaults(handler=_experiment)
