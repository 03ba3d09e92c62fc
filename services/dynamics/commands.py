"""``bris`` subcommands that belong to the dynamics package (see :mod:`bris.shared.cli`).

Only argparse at import time: ``bris --help`` imports every commands module.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bris.shared.lazy import call as _call


def _collect(a: argparse.Namespace) -> int:
    return _call(
        "bris.services.dynamics.collect:main",
        out_dir=a.out,
        transitions=a.transitions,
        seed=a.seed,
        session_transitions=a.session_transitions,
        as_json=a.json,
    )


def _train(a: argparse.Namespace) -> int:
    return _call(
        "bris.services.dynamics.train:main",
        data_dir=a.data,
        out=a.out,
        epochs=a.epochs,
        as_json=a.json,
        seed=a.seed,
        threads=a.threads,
        sensed=a.sensed or None,
        tip_only=False if a.no_tip_only else None,
        time_budget_s=a.time_budget_s,
        rollout_steps=a.rollout_steps,
        weight_decay=a.weight_decay,
        warm_start=a.warm_start or None,
    )


def _eval(a: argparse.Namespace) -> int:
    return _call(
        "bris.services.dynamics.evaluate:main",
        data_dir=a.data,
        artifact=a.artifact,
        as_json=a.json,
        stride=a.stride,
        by_scenario=a.by_scenario,
    )


def add_commands(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
    bench_sub: argparse._SubParsersAction[argparse.ArgumentParser],
) -> None:
    """Add this package's subcommands to ``bris`` (``sub``) and ``bris bench`` (``bench_sub``)."""
    dynamics = sub.add_parser(
        "dynamics",
        help="learned FOB dynamics: collect data in the simulator, train, evaluate",
        description="The learned dynamics the MPC predicts with: teleoperation-like sessions "
        "in the simulator (collect), the TCN encoder + residual network (train), open-loop "
        "tip error against baselines on held-out sessions (eval). See docs/dynamics.md.",
    )
    dyn_sub = dynamics.add_subparsers(dest="dynamics_command", metavar="ACTION", required=True)

    collect = dyn_sub.add_parser(
        "collect",
        help="simulated teleoperation sessions at 50 Hz -> a dataset folder",
        description="Run teleoperation-like sessions (straight insertions, sharp bends, "
        "S-curves, contact, autopilot-following, random torques) in the simulator in lockstep "
        "and write one .npz per session and manifest.json into --out. Progress on stderr.",
    )
    collect.add_argument("--out", type=Path, required=True, help="dataset folder")
    collect.add_argument(
        "--transitions", type=int, default=62_000, help="total 50 Hz transitions (default 62000)"
    )
    collect.add_argument("--seed", type=int, default=0, help="collection seed (default 0)")
    collect.add_argument(
        "--session-transitions",
        type=int,
        default=1000,
        help="transitions per session (default 1000 = 20 s)",
    )
    collect.add_argument("--json", action="store_true", help="one JSON summary on stdout")
    collect.set_defaults(handler=_collect)

    train = dyn_sub.add_parser(
        "train",
        help="train the TCN encoder + residual network (and baselines) -> an artifact",
        description="Train on --data (split by session), write ARTIFACT (.npz) and its "
        "metadata (.json) beside it. One progress line per epoch on stderr.",
    )
    train.add_argument("--data", type=Path, required=True, help="dataset folder (collect)")
    train.add_argument("--out", type=Path, required=True, help="artifact .npz (or a folder)")
    train.add_argument("--epochs", type=int, default=120, help="epochs (default 120)")
    train.add_argument("--seed", type=int, default=None, help="split and weight seed")
    train.add_argument("--threads", type=int, default=None, help="torch CPU threads (default 1)")
    train.add_argument("--sensed", action="store_true", help="train on the sensor-noise backbone")
    train.add_argument("--no-tip-only", action="store_true", help="skip the tip-only baseline")
    train.add_argument(
        "--rollout-steps",
        type=int,
        default=None,
        help="state loss over an H-step rollout with z held (default 1: the paper's loss)",
    )
    train.add_argument(
        "--weight-decay", type=float, default=None, help="AdamW weight decay (default 0: Adam)"
    )
    train.add_argument(
        "--warm-start",
        action="store_true",
        help="train tip-only first; the learned model starts from it (z's weights zero)",
    )
    train.add_argument(
        "--time-budget-s",
        type=float,
        default=None,
        help="stop early (after an epoch) once this much wall time is spent; recorded",
    )
    train.add_argument("--json", action="store_true", help="one JSON summary on stdout")
    train.set_defaults(handler=_train)

    evaluate = dyn_sub.add_parser(
        "eval",
        help="1- and 10-step open-loop tip RMSE on held-out sessions, learned vs baselines",
        description="Roll each model out open loop from every usable frame of the sessions in "
        "--data that the artifact did not train on; print the tip-position RMSE (mm) after "
        "1 and 10 steps. --json: one object {model: {rmse_1step_mm, rmse_10step_mm}}.",
    )
    evaluate.add_argument("--data", type=Path, required=True, help="dataset folder")
    evaluate.add_argument(
        "--artifact", type=Path, default=None, help="artifact (default: the shipped one)"
    )
    evaluate.add_argument("--stride", type=int, default=1, help="use every Nth start frame")
    evaluate.add_argument(
        "--by-scenario", action="store_true", help="also a table per scenario (stderr)"
    )
    evaluate.add_argument("--json", action="store_true", help="one JSON object on stdout")
    evaluate.set_defaults(handler=_eval)
