"""The trained dynamics on disk, loaded without torch: ``dynamics.npz`` + ``dynamics.json``.

The ``.npz`` holds plain arrays (float64):

- ``learned/``: the residual network of the learned model (``w0, b0, w1, b1 ...``) and its
  normalisation (``x_mean, x_std, u_mean, u_std, dx_mean, dx_std``);
- ``encoder/``: the TCN — per layer ``conv{i}_w`` (out, in, kernel) and ``conv{i}_b``, the
  head ``head_w`` (16, channels), ``head_b``, and the backbone normalisation ``bb_mean``,
  ``bb_std`` (144 = 48 points x 3, point-major);
- ``tip_only/``: the same network trained without ``z`` (z = 0), a baseline;
- ``linear/``: ``theta`` (12, 6), the least-squares model ``x⁺ = x + [x, u, 1] @ theta``;
- ``cc/``: the constant-curvature baseline's fitted parameters (``params``).

``dynamics.json`` is the metadata: format, architecture (activation, hidden sizes, kernel,
dilations), training config, data hash, sessions used, metrics, code version.

:func:`load_artifact` gives the controller what it needs: the encoder as a callable over the
last six backbone frames, and the network as a :class:`ResidualMlp`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from bris.services.dynamics.export import (
    BACKBONE_POINTS,
    HISTORY_FRAMES,
    LATENT_DIM,
    Activation,
    Encoder,
    ResidualMlp,
    _activate,
)

FORMAT = "bris.dynamics.artifact/1"
ARTIFACT_DIR = Path(__file__).resolve().parent / "artifacts"
DEFAULT_NAME = "dynamics.npz"
ACTIVATIONS: tuple[Activation, ...] = ("tanh", "relu", "silu")


@dataclass(frozen=True)
class TcnEncoder:
    """The TCN encoder in numpy: history ``(6, 48, 3)`` m (or a batch ``(B, 6, 48, 3)``) → z.

    With ``relative_to_tip`` every frame is first taken relative to the latest tip position
    (the shape and its recent motion, not where in the airway it is: that is in ``x``), then
    normalised per coordinate. Each layer is a causal dilated 1-D convolution over time
    (zero history before the first frame) followed by ``activation``; the head maps the last
    frame's features to ``z``."""

    conv_w: tuple[np.ndarray, ...]  # (out, in, kernel)
    conv_b: tuple[np.ndarray, ...]
    dilations: tuple[int, ...]
    head_w: np.ndarray  # (LATENT_DIM, channels)
    head_b: np.ndarray
    bb_mean: np.ndarray  # (144,)
    bb_std: np.ndarray  # (144,)
    activation: Activation
    relative_to_tip: bool = True

    def __post_init__(self) -> None:
        if not (len(self.conv_w) == len(self.conv_b) == len(self.dilations)) or not self.conv_w:
            raise ValueError("one bias and one dilation per convolution, at least one layer")
        channels = BACKBONE_POINTS * 3
        for w, b in zip(self.conv_w, self.conv_b, strict=True):
            if w.ndim != 3 or w.shape[1] != channels or b.shape != (w.shape[0],):
                raise ValueError("convolution shapes do not chain")
            channels = w.shape[0]
        if self.head_w.shape != (LATENT_DIM, channels) or self.head_b.shape != (LATENT_DIM,):
            raise ValueError(f"the head must map {channels} features to {LATENT_DIM}")
        size = BACKBONE_POINTS * 3
        if self.bb_mean.shape != (size,) or self.bb_std.shape != (size,):
            raise ValueError(f"backbone normalisation must have shape ({size},)")

    def __call__(self, history_m: np.ndarray) -> np.ndarray:
        h = np.asarray(history_m, dtype=np.float64)
        single = h.ndim == 3
        if single:
            h = h[None]
        if h.ndim != 4 or h.shape[1:] != (HISTORY_FRAMES, BACKBONE_POINTS, 3):
            raise ValueError(
                f"history must be ({HISTORY_FRAMES}, {BACKBONE_POINTS}, 3) metres "
                f"(or a batch of them), not {np.shape(history_m)}"
            )
        if not np.all(np.isfinite(h)):
            raise ValueError("history has non-finite values")
        if self.relative_to_tip:
            h = h - h[:, -1:, -1:, :]
        a = (h.reshape(h.shape[0], HISTORY_FRAMES, -1) - self.bb_mean) / self.bb_std  # (B, T, C)
        for w, b, d in zip(self.conv_w, self.conv_b, self.dilations, strict=True):
            k = w.shape[2]
            pad = (k - 1) * d
            padded = np.concatenate([np.zeros((a.shape[0], pad, a.shape[2])), a], axis=1)
            out = np.broadcast_to(b, (a.shape[0], HISTORY_FRAMES, b.shape[0])).copy()
            for j in range(k):
                start = j * d
                out += padded[:, start : start + HISTORY_FRAMES, :] @ w[:, :, j].T
            a = _activate(self.activation, out)
        z: np.ndarray = a[:, -1, :] @ self.head_w.T + self.head_b
        return z[0] if single else z


@dataclass(frozen=True)
class LoadedDynamics:
    """What :func:`load_artifact` gives: ``encoder(history) -> z`` and ``mlp.predict``."""

    encoder: Encoder
    mlp: ResidualMlp
    metadata: dict[str, Any]
    path: Path | None = None
    #: The baselines stored beside the model (``tip_only`` network etc.), arrays by name.
    extras: dict[str, np.ndarray] = field(default_factory=dict)


def mlp_arrays(prefix: str, mlp: ResidualMlp) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for i, (w, b) in enumerate(zip(mlp.weights, mlp.biases, strict=True)):
        out[f"{prefix}/w{i}"] = np.asarray(w, dtype=np.float64)
        out[f"{prefix}/b{i}"] = np.asarray(b, dtype=np.float64)
    for name in ("x_mean", "x_std", "u_mean", "u_std", "dx_mean", "dx_std"):
        out[f"{prefix}/{name}"] = np.asarray(getattr(mlp, name), dtype=np.float64)
    return out


def encoder_arrays(encoder: TcnEncoder) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for i, (w, b) in enumerate(zip(encoder.conv_w, encoder.conv_b, strict=True)):
        out[f"encoder/conv{i}_w"] = np.asarray(w, dtype=np.float64)
        out[f"encoder/conv{i}_b"] = np.asarray(b, dtype=np.float64)
    out["encoder/head_w"] = np.asarray(encoder.head_w, dtype=np.float64)
    out["encoder/head_b"] = np.asarray(encoder.head_b, dtype=np.float64)
    out["encoder/bb_mean"] = np.asarray(encoder.bb_mean, dtype=np.float64)
    out["encoder/bb_std"] = np.asarray(encoder.bb_std, dtype=np.float64)
    return out


def mlp_from_arrays(
    arrays: dict[str, np.ndarray], prefix: str, activation: Activation, dt_s: float
) -> ResidualMlp:
    count = sum(1 for key in arrays if key.startswith(f"{prefix}/w"))
    if count == 0:
        raise ValueError(f"no {prefix} network in the artifact")
    return ResidualMlp(
        weights=tuple(arrays[f"{prefix}/w{i}"] for i in range(count)),
        biases=tuple(arrays[f"{prefix}/b{i}"] for i in range(count)),
        activation=activation,
        x_mean=arrays[f"{prefix}/x_mean"],
        x_std=arrays[f"{prefix}/x_std"],
        u_mean=arrays[f"{prefix}/u_mean"],
        u_std=arrays[f"{prefix}/u_std"],
        dx_mean=arrays[f"{prefix}/dx_mean"],
        dx_std=arrays[f"{prefix}/dx_std"],
        dt_s=dt_s,
    )


def encoder_from_arrays(
    arrays: dict[str, np.ndarray],
    dilations: tuple[int, ...],
    activation: Activation,
    relative_to_tip: bool,
) -> TcnEncoder:
    return TcnEncoder(
        conv_w=tuple(arrays[f"encoder/conv{i}_w"] for i in range(len(dilations))),
        conv_b=tuple(arrays[f"encoder/conv{i}_b"] for i in range(len(dilations))),
        dilations=dilations,
        head_w=arrays["encoder/head_w"],
        head_b=arrays["encoder/head_b"],
        bb_mean=arrays["encoder/bb_mean"],
        bb_std=arrays["encoder/bb_std"],
        activation=activation,
        relative_to_tip=relative_to_tip,
    )


def write_artifact(path: Path, arrays: dict[str, np.ndarray], metadata: dict[str, Any]) -> Path:
    """Write ``path`` (.npz) and its metadata beside it (.json); returns the .npz path."""
    if path.suffix != ".npz":
        path = path / DEFAULT_NAME if path.suffix == "" else path.with_suffix(".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        np.savez_compressed(f, **arrays)  # type: ignore[arg-type]
    body = {"format": FORMAT, **metadata}
    path.with_suffix(".json").write_text(json.dumps(body, indent=1) + "\n", encoding="utf-8")
    return path


def resolve(path: Path | None) -> Path:
    """The .npz of ``path`` (a file, its .json, or a folder holding ``dynamics.npz``)."""
    if path is None:
        path = ARTIFACT_DIR / DEFAULT_NAME
    path = Path(path)
    if path.is_dir():
        path = path / DEFAULT_NAME
    if path.suffix == ".json":
        path = path.with_suffix(".npz")
    return path


def read_artifact(path: Path | None = None) -> tuple[Path, dict[str, np.ndarray], dict[str, Any]]:
    """The arrays and metadata of an artifact; FileNotFoundError / ValueError, clearly."""
    npz = resolve(path)
    meta_path = npz.with_suffix(".json")
    for needed in (npz, meta_path):
        if not needed.is_file():
            where = "the default artifact" if path is None else str(path)
            raise FileNotFoundError(
                f"dynamics artifact {where}: {needed} is missing "
                "(train one with `bris dynamics train --data DIR --out ARTIFACT`)"
            )
    try:
        metadata = json.loads(meta_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{meta_path}: not JSON: {exc}") from None
    if not isinstance(metadata, dict) or metadata.get("format") != FORMAT:
        raise ValueError(f"{meta_path}: format is not {FORMAT!r}")
    try:
        with np.load(npz, allow_pickle=False) as data:
            arrays = {key: np.asarray(data[key]) for key in data.files}
    except (OSError, ValueError) as exc:
        raise ValueError(f"{npz}: not a readable .npz: {exc}") from None
    return npz, arrays, cast(dict[str, Any], metadata)


def load_artifact(path: Path | None = None) -> LoadedDynamics:
    """The trained encoder and residual network; ``path=None`` is the shipped default."""
    npz, arrays, metadata = read_artifact(path)
    try:
        arch = metadata["architecture"]
        activation = arch["activation"]
        if activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}")
        dilations = tuple(int(d) for d in arch["dilations"])
        encoder_activation = arch.get("encoder_activation", activation)
        dt_s = float(metadata.get("dt_s", 0.02))
        mlp = mlp_from_arrays(arrays, "learned", activation, dt_s)
        relative = bool(arch.get("relative_to_tip", False))
        encoder = encoder_from_arrays(arrays, dilations, encoder_activation, relative)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{npz}: malformed dynamics artifact: {exc!r}") from None
    extras = {k: v for k, v in arrays.items() if not k.startswith(("learned/", "encoder/"))}
    return LoadedDynamics(encoder=encoder, mlp=mlp, metadata=metadata, path=npz, extras=extras)
