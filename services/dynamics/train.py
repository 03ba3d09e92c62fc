"""``bris dynamics train``: the TCN encoder and residual network, end to end, and baselines.

Loss per transition ``t → t+1`` (the paper's): ``‖x̂_{t+1} − x_{t+1}‖² + β ‖z_{t+1} − z_t‖²``
with ``x̂_{t+1} = f(x_t, z_t, u_t)``, ``z_t = E(S_{t−5..t})``; the state error is measured in
units of the training set's per-component increment spread (``dx_std``), so position and
velocity weigh alike. Adam, lr 1e-3, batch 256, β = 0.1, 120 epochs by default; the
weights of the epoch with the lowest validation loss are kept. Train and validation are
split by session. The same run trains ``tip_only`` (the same network, z = 0) and fits the
``linear`` and ``constant_curvature`` baselines on the training sessions, so ``bris
dynamics eval`` compares like with like.

Progress (one line per epoch) goes to stderr.
"""

from __future__ import annotations

import importlib.metadata
import json
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from bris.services.dynamics.artifact import (
    encoder_arrays,
    load_artifact,
    mlp_arrays,
    write_artifact,
)
from bris.services.dynamics.baselines import fit_cc, fit_linear
from bris.services.dynamics.dataset import (
    DT_S,
    Session,
    Windows,
    data_hash,
    load_dataset,
    split_by_session,
    windows,
)
from bris.services.dynamics.evaluate import evaluate_models, horizon_samples
from bris.services.dynamics.export import HISTORY_FRAMES, LATENT_DIM, STATE_DIM, Activation
from bris.services.dynamics.model import ResidualNet, TcnEncoderNet

#: Floors on the normalisation spreads (m, m/s, N·m): a coordinate that never moves in the
#: data must not blow up.
_STD_FLOOR = {"x": 1e-4, "u": 1e-3, "dx": 1e-6, "bb": 1e-3}


class TrainConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    epochs: int = Field(default=120, ge=1)
    batch_size: int = Field(default=256, ge=1)
    learning_rate: float = Field(default=1e-3, gt=0.0)
    #: 0: Adam, as the paper; > 0: AdamW with this decoupled weight decay.
    weight_decay: float = Field(default=0.0, ge=0.0)
    beta: float = Field(default=0.1, ge=0.0, description="latent smoothness weight")
    hidden: tuple[int, ...] = (128, 128)
    activation: Activation = "tanh"
    encoder_channels: int = Field(default=32, ge=1)
    kernels: tuple[int, ...] = (1, 3, 3)
    dilations: tuple[int, ...] = (1, 1, 2)
    relative_to_tip: bool = Field(default=True, description="encoder sees shape, not place")
    #: 1 is the paper's one-step loss; H > 1 rolls the network out H steps from x_t with z_t
    #: held (as the MPC predicts) and averages the state loss over the steps.
    rollout_steps: int = Field(default=1, ge=1, le=20)
    #: Wall-clock budget for the whole run (None: none). The learned model stops after the
    #: epoch that passes 80 % of it, the tip-only baseline after the one that passes all of
    #: it; the metadata records the epochs done. For shared machines, not for the paper.
    time_budget_s: float | None = Field(default=None, gt=0.0)
    validation_fraction: float = Field(default=0.15, gt=0.0, lt=1.0)
    seed: int = 0
    threads: int = Field(default=1, ge=1, description="torch CPU threads (a shared machine)")
    sensed: bool = Field(default=False, description="train on the shape-sensor model's noise")
    tip_only: bool = Field(default=True, description="also train the tip-only baseline")
    #: Staged training: the tip-only network first; the learned model starts from its
    #: weights with the z inputs' weights zero (so it starts as tip-only, whatever z says)
    #: and trains on, encoder and all; the epoch with the lowest validation loss is kept.
    #: The time budget then splits 45 % tip-only, the rest learned. Needs ``tip_only``.
    warm_start: bool = Field(default=False, description="learned starts from tip-only")


def _progress(text: str) -> None:
    print(f"bris dynamics train: {text}", file=sys.stderr, flush=True)


def code_version() -> str:
    here = Path(__file__).resolve().parent
    try:
        found = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--tags"],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
        return found.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        try:
            return importlib.metadata.version("bris")
        except importlib.metadata.PackageNotFoundError:
            return "unknown"


def normalisation(w: Windows, relative_to_tip: bool = True) -> dict[str, np.ndarray]:
    """Means and spreads of the training transitions (floored). The backbone's are per
    coordinate over all frames (each relative to its own tip with ``relative_to_tip``: close
    to relative to the latest tip of a window, which moves little in 0.1 s)."""
    t = w.index
    x, u = w.states[t], w.u[t]
    dx = w.states[t + 1] - x
    bb = w.backbone_m.astype(np.float64)
    if relative_to_tip:
        bb = bb - bb[:, -1:, :]
    frames = bb.reshape(len(bb), -1)
    out = {
        "x_mean": x.mean(0),
        "x_std": np.maximum(x.std(0), _STD_FLOOR["x"]),
        "u_mean": u.mean(0),
        "u_std": np.maximum(u.std(0), _STD_FLOOR["u"]),
        "dx_mean": dx.mean(0),
        "dx_std": np.maximum(dx.std(0), _STD_FLOOR["dx"]),
        "bb_mean": frames.mean(0),
        "bb_std": np.maximum(frames.std(0), _STD_FLOOR["bb"]),
    }
    return out


class _Tensors:
    """One split's frames as tensors, gathered into batches by frame index."""

    def __init__(self, w: Windows) -> None:
        self.frames = torch.as_tensor(w.backbone_m.reshape(len(w.backbone_m), -1))
        self.states = torch.as_tensor(w.states, dtype=torch.float32)
        self.u = torch.as_tensor(w.u, dtype=torch.float32)
        self.index = torch.as_tensor(w.index)
        self._back = torch.arange(HISTORY_FRAMES - 1, -1, -1)

    def history(self, t: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.frames[t[:, None] - self._back[None, :]]
        return out


def _loss(
    net: ResidualNet,
    encoder: TcnEncoderNet | None,
    data: _Tensors,
    t: torch.Tensor,
    *,
    beta: float,
    steps: int = 1,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(total loss, state loss) of the transitions at frames ``t`` (rolled out ``steps``)."""
    x = data.states[t]
    if encoder is not None:
        z_both = encoder(torch.cat([data.history(t), data.history(t + 1)]))
        z, z_next = z_both[: len(t)], z_both[len(t) :]
        smooth = ((z_next - z) ** 2).sum(-1).mean()
    else:
        z = torch.zeros((len(t), LATENT_DIM))
        smooth = torch.zeros(())
    state = torch.zeros(())
    for k in range(steps):
        x = net(x, z, data.u[t + k])
        error = (x - data.states[t + k + 1]) / net.dx_std
        state = state + (error**2).sum(-1).mean()
    state = state / steps
    return state + beta * smooth, state


def train_network(
    config: TrainConfig,
    norms: dict[str, np.ndarray],
    train: Windows,
    val: Windows,
    *,
    with_encoder: bool,
    progress: Callable[[str], None],
    label: str,
    deadline: float | None = None,
    init: ResidualNet | None = None,
) -> tuple[ResidualNet, TcnEncoderNet | None, list[dict[str, float]]]:
    """Train one network; stop early after the epoch that passes ``deadline``
    (``time.perf_counter()`` seconds). ``init``: start from its weights, z's inputs zeroed."""
    torch.manual_seed(config.seed)
    net = ResidualNet(norms, config.hidden, config.activation)
    if init is not None:
        net.load_state_dict(init.state_dict())
        with torch.no_grad():
            first = cast(nn.Linear, net.layers[0])
            first.weight[:, STATE_DIM : STATE_DIM + LATENT_DIM] = 0.0
    encoder = (
        TcnEncoderNet(
            norms["bb_mean"],
            norms["bb_std"],
            channels=config.encoder_channels,
            kernels=config.kernels,
            dilations=config.dilations,
            activation=config.activation,
            relative_to_tip=config.relative_to_tip,
        )
        if with_encoder
        else None
    )
    params = list(net.parameters()) + (list(encoder.parameters()) if encoder else [])
    optimiser: torch.optim.Optimizer = (
        torch.optim.AdamW(params, lr=config.learning_rate, weight_decay=config.weight_decay)
        if config.weight_decay > 0.0
        else torch.optim.Adam(params, lr=config.learning_rate)
    )
    train_t, val_t = _Tensors(train), _Tensors(val)
    generator = torch.Generator().manual_seed(config.seed)
    history: list[dict[str, float]] = []
    best: tuple[float, dict[str, torch.Tensor], dict[str, torch.Tensor] | None] | None = None
    for epoch in range(config.epochs):
        began = time.perf_counter()
        net.train()
        order = train_t.index[torch.randperm(len(train_t.index), generator=generator)]
        total, batches = 0.0, 0
        for start in range(0, len(order), config.batch_size):
            t = order[start : start + config.batch_size]
            loss, _ = _loss(net, encoder, train_t, t, beta=config.beta, steps=config.rollout_steps)
            optimiser.zero_grad()
            loss.backward()  # type: ignore[no-untyped-call]
            optimiser.step()
            total += loss.item()
            batches += 1
        with torch.no_grad():
            val_loss, val_state = 0.0, 0.0
            chunks = 0
            for start in range(0, len(val_t.index), 4096):
                t = val_t.index[start : start + 4096]
                loss, state = _loss(
                    net, encoder, val_t, t, beta=config.beta, steps=config.rollout_steps
                )
                val_loss += float(loss) * len(t)
                val_state += float(state) * len(t)
                chunks += len(t)
            val_loss /= max(chunks, 1)
            val_state /= max(chunks, 1)
        row = {
            "epoch": epoch + 1,
            "train_loss": total / max(batches, 1),
            "val_loss": val_loss,
            "val_state_loss": val_state,
        }
        history.append(row)
        if best is None or val_loss < best[0]:
            best = (
                val_loss,
                {k: v.clone() for k, v in net.state_dict().items()},
                {k: v.clone() for k, v in encoder.state_dict().items()} if encoder else None,
            )
        progress(
            f"{label} epoch {epoch + 1}/{config.epochs}: train {row['train_loss']:.4f}, "
            f"validation {val_loss:.4f} (state {val_state:.4f}), "
            f"{time.perf_counter() - began:.1f} s"
        )
        if deadline is not None and time.perf_counter() > deadline and epoch + 1 < config.epochs:
            progress(f"{label}: time budget spent, stopping after epoch {epoch + 1}")
            break
    assert best is not None
    net.load_state_dict(best[1])
    if encoder is not None and best[2] is not None:
        encoder.load_state_dict(best[2])
    return net, encoder, history


def _fit_baselines(train_sessions: Sequence[Session], sensed: bool) -> dict[str, np.ndarray]:
    theta = fit_linear(train_sessions)
    samples = horizon_samples(train_sessions, stride=7, sensed=sensed)
    params = fit_cc(
        samples.frame, samples.x0, samples.u_prev, samples.u_seq, samples.x_true[:, :, :3]
    )
    return {"linear/theta": theta, "cc/params": params}


def train(
    data_dir: Path,
    out: Path,
    config: TrainConfig,
    progress: Callable[[str], None] = _progress,
) -> dict[str, Any]:
    """Train, write the artifact (``out`` .npz + .json) and return its metadata."""
    torch.set_num_threads(config.threads)
    began = time.perf_counter()
    dataset = load_dataset(data_dir)
    ids = [s.session_id for s in dataset.sessions]
    train_ids, val_ids = split_by_session(ids, config.validation_fraction, config.seed)
    train_sessions, val_sessions = dataset.select(train_ids), dataset.select(val_ids)
    train_w = windows(train_sessions, sensed=config.sensed, horizon=config.rollout_steps)
    val_w = windows(val_sessions, sensed=config.sensed, horizon=config.rollout_steps)
    if len(train_w.index) == 0 or len(val_w.index) == 0:
        raise ValueError("too few usable transitions (sessions shorter than the history)")
    progress(
        f"{len(train_sessions)} training sessions ({len(train_w.index)} transitions), "
        f"{len(val_sessions)} validation sessions ({len(val_w.index)})"
    )
    norms = normalisation(train_w, config.relative_to_tip)
    budget = config.time_budget_s
    if config.warm_start and not config.tip_only:
        raise ValueError("warm_start needs the tip-only network (tip_only)")

    def deadline(share: float) -> float | None:
        return None if budget is None else began + share * budget

    def train_tip_only(share: float) -> tuple[ResidualNet, list[dict[str, float]]]:
        tip_net, _, tip_history = train_network(
            config,
            norms,
            train_w,
            val_w,
            with_encoder=False,
            progress=progress,
            label="tip_only",
            deadline=deadline(share),
        )
        return tip_net, tip_history

    tip_net: ResidualNet | None = None
    tip_history: list[dict[str, float]] = []
    if config.warm_start:
        tip_net, tip_history = train_tip_only(0.45)
    net, encoder, learned_history = train_network(
        config,
        norms,
        train_w,
        val_w,
        with_encoder=True,
        progress=progress,
        label="learned",
        deadline=deadline(1.0 if config.warm_start else 0.8),
        init=tip_net,
    )
    assert encoder is not None
    arrays = {**mlp_arrays("learned", net.export(DT_S)), **encoder_arrays(encoder.export())}
    if config.tip_only and tip_net is None:
        tip_net, tip_history = train_tip_only(1.0)
    if tip_net is not None:
        arrays |= mlp_arrays("tip_only", tip_net.export(DT_S))
    progress("fitting the linear and constant-curvature baselines")
    arrays |= _fit_baselines(train_sessions, config.sensed)
    metadata: dict[str, Any] = {
        "architecture": {
            "state_dim": 6,
            "input_dim": 5,
            "latent_dim": LATENT_DIM,
            "history_frames": HISTORY_FRAMES,
            "hidden": list(config.hidden),
            "activation": config.activation,
            "encoder_activation": config.activation,
            "encoder_channels": config.encoder_channels,
            "kernels": list(config.kernels),
            "dilations": list(config.dilations),
            "relative_to_tip": config.relative_to_tip,
            "input_convention": "u = [tau_up, tau_right, tau_down, tau_left (N m, >= 0), "
            "v_insertion (m/s)]",
        },
        "dt_s": DT_S,
        "config": json.loads(config.model_dump_json()),
        "data": {
            "directory": str(data_dir),
            "hash_sha256": data_hash(data_dir),
            "transitions": dataset.transitions,
            "collect_seed": dataset.manifest.get("seed"),
        },
        "sessions": {"train": list(train_ids), "validation": list(val_ids)},
        "code_version": code_version(),
        "torch_version": torch.__version__,
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "training": {
            "learned": _summary(learned_history),
            "tip_only": _summary(tip_history) if tip_history else None,
            "wall_s": 0.0,
        },
    }
    path = write_artifact(out, arrays, metadata)
    # metrics on the validation sessions, from the written artifact (what eval will see)
    loaded = load_artifact(path)
    samples = horizon_samples(val_sessions, sensed=config.sensed)
    metrics = evaluate_models(loaded, samples)
    metadata["metrics"] = {"validation": metrics, "rollouts": len(samples.x0)}
    metadata["training"]["wall_s"] = round(time.perf_counter() - began, 1)
    path = write_artifact(out, arrays, metadata)
    size = path.stat().st_size + path.with_suffix(".json").stat().st_size
    progress(f"wrote {path} ({size / 1e6:.2f} MB); validation RMSE (mm): {metrics}")
    return metadata


def _summary(history: list[dict[str, float]]) -> dict[str, Any]:
    best = min(history, key=lambda row: row["val_loss"])
    return {
        "epochs": len(history),
        "best_epoch": int(best["epoch"]),
        "best_val_loss": best["val_loss"],
        "final_train_loss": history[-1]["train_loss"],
        "curve": [[round(r["train_loss"], 5), round(r["val_loss"], 5)] for r in history],
    }


def main(data_dir: Path, out: Path, epochs: int, as_json: bool, **overrides: Any) -> int:
    try:
        config = TrainConfig(epochs=epochs, **{k: v for k, v in overrides.items() if v is not None})
    except ValueError as exc:
        print(f"bris dynamics train: {exc}", file=sys.stderr)
        return 2
    try:
        metadata = train(data_dir, out, config)
    except (FileNotFoundError, ValueError) as exc:
        print(f"bris dynamics train: {exc}", file=sys.stderr)
        return 2
    if as_json:
        print(json.dumps({"artifact": str(out), "metrics": metadata["metrics"]}))
    return 0
