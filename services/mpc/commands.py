"""``bris`` subcommands that belong to the mpc package (see :mod:`bris.shared.cli`).

Only argparse at import time: ``bris --help`` imports every commands module.
"""

from __future__ import annotations

import argparse
import os

from bris.shared.lazy import call as _call

#: Set before numpy loads, so the bench measures one core: BLAS pools read these at import.
SINGLE_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _bench(args: argparse.Namespace) -> int:
    for name in SINGLE_THREAD_ENV:
        os.environ[name] = "1"
    return _call(
        "bris.services.mpc.bench:main",
        as_json=args.json,
        steps=args.steps,
        ipopt_every=args.ipopt_every,
        artifact=args.artifact,
        random_model=args.random,
        lumen=not args.no_lumen,
        cpu=None if args.cpu < 0 else args.cpu,
        out=args.out,
    )


def _track(args: argparse.Namespace) -> int:
    return _call(
        "bris.services.mpc.track:main",
        as_json=args.json,
        artifact=args.artifact,
        trajectories=args.trajectory,
        scenes=args.scene,
        duration_s=args.duration,
        seeds=args.seed,
        out=args.out,
        baseline_rates=args.baseline_rate,
        mpc_config=args.mpc_config,
    )


def _sides(args: argparse.Namespace) -> int:
    return _call(
        "bris.services.mpc.sides:main",
        as_json=args.json,
        data=args.data,
        artifact=args.artifact,
        every=args.every,
    )


def add_commands(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
    bench_sub: argparse._SubParsersAction[argparse.ArgumentParser],
) -> None:
    """Add this package's subcommands to ``bris`` (``sub``) and ``bris bench`` (``bench_sub``)."""
    bench = bench_sub.add_parser(
        "mpc",
        help="RTI controller vs a full IPOPT solve: solve time p50/p99, cost gap",
        description="Benchmark: the MPC's real-time iteration against IPOPT on the same "
        "problems (goals: p99 <= 2 ms on one core, cost within 5 %).",
    )
    bench.add_argument("--json", action="store_true", help="one JSON object on stdout")
    bench.add_argument("--steps", type=int, default=500, help="closed-loop periods (500)")
    bench.add_argument(
        "--ipopt-every",
        type=int,
        default=17,
        help="IPOPT on every N-th period (17: prime to the 50-period episodes, so the "
        "compared periods cover every phase of an episode alike)",
    )
    bench.add_argument("--artifact", default=None, help="dynamics artifact (default: shipped)")
    bench.add_argument("--random", action="store_true", help="an untrained network instead")
    bench.add_argument("--no-lumen", action="store_true", help="without the lumen constraint")
    bench.add_argument("--cpu", type=int, default=0, help="core to pin to (-1: no pinning)")
    bench.add_argument("--out", default=None, help="also write the JSON here")
    bench.set_defaults(handler=_bench)

    mpc = sub.add_parser(
        "mpc",
        help="the MPC: closed-loop tracking in the simulator",
        description="The NMPC on the learned dynamics, outside its service: closed-loop "
        "experiments in the simulator (the service itself is `bris run mpc`).",
    )
    mpc_sub = mpc.add_subparsers(dest="mpc_command", metavar="COMMAND", required=True)
    track = mpc_sub.add_parser(
        "track",
        help="track step, circle and figure-eight tip references in the simulator (lockstep): "
        "tip RMSE of the MPC and of the direct joystick-to-tendon baseline",
        description="Closed-loop tip tracking in the simulator, lockstep: step, circle and "
        "figure-eight references in free space and inside the trachea, tip RMSE (mm) of the "
        "MPC and of the teleop baseline (hat -> tendon torque increments). Needs the trained "
        "dynamics artifact. See docs/control.md.",
    )
    track.add_argument("--json", action="store_true", help="one JSON object on stdout")
    track.add_argument("--artifact", default=None, help="dynamics artifact (default: shipped)")
    track.add_argument(
        "--trajectory",
        action="append",
        choices=("step", "circle", "figure8"),
        help="repeatable (default: all three)",
    )
    track.add_argument(
        "--scene",
        action="append",
        choices=("free", "trachea"),
        help="repeatable (default: both)",
    )
    track.add_argument("--duration", type=float, default=4.0, help="seconds per run (4: one turn)")
    track.add_argument("--seed", type=int, action="append", help="repeatable (default: 0, 1, 2)")
    track.add_argument(
        "--baseline-rate",
        type=float,
        action="append",
        help="baseline tendon rate N·m/s, repeatable (default: 0.1, 0.2, 0.4, 0.8); "
        "the best is reported",
    )
    track.add_argument(
        "--mpc-config",
        default=None,
        help='MpcConfig overrides as JSON, e.g. \'{"weights": {"position_m": 0.0005}}\'',
    )
    track.add_argument("--out", default=None, help="also write the JSON here")
    track.set_defaults(handler=_track)

    sides = mpc_sub.add_parser(
        "sides",
        help="does the learned network know which way each tendon bends the tip? "
        "(its one-step tendon effects on the artifact's held-out sessions)",
        description="The learned one-step effect of each tendon, projected on that "
        "tendon's side of the camera image (the frame estimated from the sensed backbone, "
        "as the service does), over the artifact's held-out sessions of a dataset: the "
        "fraction pointing the wrong way, percentiles, in contact and free. Why the MPC "
        "has a tendon prior: docs/control.md.",
    )
    sides.add_argument("--data", required=True, help="dynamics dataset directory")
    sides.add_argument("--artifact", default=None, help="dynamics artifact (default: shipped)")
    sides.add_argument("--every", type=int, default=5, help="every N-th state (5)")
    sides.add_argument("--json", action="store_true", help="one JSON object on stdout")
    sides.set_defaults(handler=_sides)
