"""``bris dynamics eval``: open-loop tip-position error on held-out sessions (numpy only).

From every usable frame ``t`` of the held-out sessions (a full six-frame history and ten
successors), each model rolls out open loop over ten steps with the recorded inputs
``u_t .. u_{t+9}``, from the measured state ``x_t``; the learned model holds ``z_t`` over the
horizon, as the MPC does. Reported: the RMSE (mm, Euclidean over x, y, z) of the tip
position after one step and after ten steps.

Models: ``learned`` (TCN encoder + residual network), ``tip_only`` (the same network trained
with z = 0), ``constant_curvature`` and ``linear`` (:mod:`.baselines`), all stored in the
artifact. Held-out sessions are those of the data directory the artifact did not train on.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bris.services.dynamics.artifact import (
    LoadedDynamics,
    load_artifact,
    mlp_from_arrays,
)
from bris.services.dynamics.baselines import CcFrame, cc_frame, cc_rollout, predict_linear
from bris.services.dynamics.dataset import Session, load_dataset, windows
from bris.services.dynamics.export import HISTORY_FRAMES, LATENT_DIM, Encoder, ResidualMlp

HORIZON = 10
MODELS = ("learned", "tip_only", "constant_curvature", "linear")


@dataclass(frozen=True)
class Horizon:
    """Samples for an open-loop rollout: histories, start states, inputs and the truth."""

    history_m: np.ndarray  # (N, 6, 48, 3)
    x0: np.ndarray  # (N, 6)
    u_prev: np.ndarray  # (N, 5)
    u_seq: np.ndarray  # (N, H, 5)
    x_true: np.ndarray  # (N, H, 6)
    frame: CcFrame


def horizon_samples(
    sessions: Sequence[Session], horizon: int = HORIZON, stride: int = 1, sensed: bool = False
) -> Horizon:
    w = windows(sessions, sensed=sensed, horizon=horizon)
    t = w.index[::stride]
    steps = np.arange(HISTORY_FRAMES - 1, -1, -1)
    history = w.backbone_m[t[:, None] - steps[None, :]].astype(np.float64)
    ahead = t[:, None] + np.arange(horizon)[None, :]
    return Horizon(
        history_m=history,
        x0=w.states[t],
        u_prev=w.u[t - 1],
        u_seq=w.u[ahead],
        x_true=w.states[ahead + 1],
        frame=cc_frame(history[:, -1]),
    )


def rollout_mlp(mlp: ResidualMlp, z: np.ndarray, x0: np.ndarray, u_seq: np.ndarray) -> np.ndarray:
    """States (N, H, 6): ``x_{k+1} = f(x_k, z, u_k)`` with ``z`` held."""
    out = np.empty((*u_seq.shape[:2], x0.shape[-1]))
    x = x0
    for k in range(u_seq.shape[1]):
        x = mlp.predict(x, z, u_seq[:, k])
        out[:, k] = x
    return out


def rollout_linear(theta: np.ndarray, x0: np.ndarray, u_seq: np.ndarray) -> np.ndarray:
    out = np.empty((*u_seq.shape[:2], x0.shape[-1]))
    x = x0
    for k in range(u_seq.shape[1]):
        x = predict_linear(theta, x, u_seq[:, k])
        out[:, k] = x
    return out


def encode_batched(encoder: Encoder, history_m: np.ndarray, batch: int = 4096) -> np.ndarray:
    if len(history_m) == 0:
        return np.zeros((0, LATENT_DIM))
    return np.concatenate(
        [encoder(history_m[i : i + batch]) for i in range(0, len(history_m), batch)]
    )


def rmse_mm(pred: np.ndarray, true: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((pred[:, :3] - true[:, :3]) ** 2, axis=-1))) * 1000.0)


def scores(rollout: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    return {
        "rmse_1step_mm": round(rmse_mm(rollout[:, 0], truth[:, 0]), 4),
        "rmse_10step_mm": round(rmse_mm(rollout[:, -1], truth[:, -1]), 4),
    }


def evaluate_models(dynamics: LoadedDynamics, samples: Horizon) -> dict[str, dict[str, float]]:
    """Each model's 1- and 10-step RMSE (mm) on ``samples``."""
    meta = dynamics.metadata
    arch = meta["architecture"]
    extras = dynamics.extras
    results: dict[str, dict[str, float]] = {}
    z = encode_batched(dynamics.encoder, samples.history_m)
    results["learned"] = scores(
        rollout_mlp(dynamics.mlp, z, samples.x0, samples.u_seq), samples.x_true
    )
    if any(k.startswith("tip_only/") for k in extras):
        tip_only = mlp_from_arrays(extras, "tip_only", arch["activation"], dynamics.mlp.dt_s)
        zero = np.zeros_like(z)
        results["tip_only"] = scores(
            rollout_mlp(tip_only, zero, samples.x0, samples.u_seq), samples.x_true
        )
    if "cc/params" in extras:
        cc = cc_rollout(
            samples.frame, samples.x0, samples.u_prev, samples.u_seq, extras["cc/params"]
        )
        results["constant_curvature"] = scores(cc, samples.x_true)
    if "linear/theta" in extras:
        results["linear"] = scores(
            rollout_linear(extras["linear/theta"], samples.x0, samples.u_seq), samples.x_true
        )
    hold = np.repeat(samples.x0[:, None, :], samples.u_seq.shape[1], axis=1)
    hold[:, :, 3:] = 0.0
    results["hold"] = scores(hold, samples.x_true)  # not a model: the tip stays where it is
    return results


def held_out(dynamics: LoadedDynamics, sessions: Sequence[Session]) -> list[Session]:
    trained = set(dynamics.metadata.get("sessions", {}).get("train", []))
    return [s for s in sessions if s.session_id not in trained]


def _print_table(title: str, results: dict[str, dict[str, float]]) -> None:
    print(title, file=sys.stderr)
    for name, row in results.items():
        label = "(hold: tip stays)" if name == "hold" else name
        print(
            f"  {label:20s} 1-step {row['rmse_1step_mm']:8.3f} mm   "
            f"10-step {row['rmse_10step_mm']:8.3f} mm",
            file=sys.stderr,
        )


def main(
    data_dir: Path,
    artifact: Path | None,
    as_json: bool,
    stride: int = 1,
    by_scenario: bool = False,
) -> int:
    if stride < 1:
        print("bris dynamics eval: --stride must be >= 1", file=sys.stderr)
        return 2
    try:
        dynamics = load_artifact(artifact)
        dataset = load_dataset(data_dir)
    except (FileNotFoundError, ValueError) as exc:
        print(f"bris dynamics eval: {exc}", file=sys.stderr)
        return 2
    sessions = held_out(dynamics, dataset.sessions)
    if not sessions:
        print(
            f"bris dynamics eval: every session in {data_dir} was used to train the artifact; "
            "collect a test set with another --seed",
            file=sys.stderr,
        )
        return 2
    sensed = bool(dynamics.metadata.get("config", {}).get("sensed", False))
    samples = horizon_samples(sessions, stride=stride, sensed=sensed)
    results = evaluate_models(dynamics, samples)
    _print_table(
        f"bris dynamics eval: {len(sessions)} held-out sessions, {len(samples.x0)} rollouts "
        f"of {HORIZON} steps ({dynamics.path})",
        results,
    )
    if by_scenario:
        for scenario in sorted({s.scenario for s in sessions}):
            group = [s for s in sessions if s.scenario == scenario]
            part = horizon_samples(group, stride=stride, sensed=sensed)
            if len(part.x0):
                _print_table(
                    f"{scenario}: {len(group)} sessions, {len(part.x0)} rollouts",
                    evaluate_models(dynamics, part),
                )
    results.pop("hold")
    learned = results["learned"]
    for name, row in results.items():
        if name == "learned":
            continue
        for key in ("rmse_1step_mm", "rmse_10step_mm"):
            if learned[key] >= row[key]:
                print(f"  note: learned does not beat {name} on {key}", file=sys.stderr)
    if as_json:
        out: dict[str, Any] = {name: results[name] for name in MODELS if name in results}
        print(json.dumps(out))
    return 0
