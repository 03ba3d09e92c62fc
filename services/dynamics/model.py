"""The learned dynamics in PyTorch, and its exact export to arrays (:mod:`.artifact`).

- :class:`TcnEncoderNet`: the last ``L = 6`` backbone frames (48 x 3 each, relative to the
  latest tip position, normalised per coordinate) as 144 channels over time; a per-frame
  projection (kernel 1) to 32 channels, then causal dilated convolutions (kernel 3,
  dilations 1 and 2: the receptive field, 7 frames, covers the six), the last frame's
  features through a linear head → ``z ∈ R^16``.
- :class:`ResidualNet`: ``x⁺ = x + dx_mean + dx_std · MLP([(x − x_mean)/x_std, z,
  (u − u_mean)/u_std])`` — hidden layers Linear + activation, the last Linear — exactly
  :class:`~bris.services.dynamics.export.ResidualMlp`.

Torch is imported here only; the controller loads the exported arrays with numpy.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import cast

import numpy as np
import torch
from torch import nn
from torch.nn import functional

from bris.services.dynamics.artifact import TcnEncoder
from bris.services.dynamics.export import (
    BACKBONE_POINTS,
    HISTORY_FRAMES,
    INPUT_DIM,
    LATENT_DIM,
    STATE_DIM,
    Activation,
    ResidualMlp,
)

CHANNELS_IN = BACKBONE_POINTS * 3


def activation_fn(name: Activation) -> nn.Module:
    if name == "tanh":
        return nn.Tanh()
    if name == "relu":
        return nn.ReLU()
    if name == "silu":
        return nn.SiLU()
    raise ValueError(f"unknown activation {name!r}")


class TcnEncoderNet(nn.Module):
    """History ``(B, 6, 144)`` (normalised inside) → ``z (B, 16)``."""

    bb_mean: torch.Tensor
    bb_std: torch.Tensor

    def __init__(
        self,
        bb_mean: np.ndarray,
        bb_std: np.ndarray,
        *,
        channels: int = 32,
        kernels: Sequence[int] = (1, 3, 3),
        dilations: Sequence[int] = (1, 1, 2),
        activation: Activation = "tanh",
        relative_to_tip: bool = True,
    ) -> None:
        super().__init__()
        self.relative_to_tip = relative_to_tip
        if len(kernels) != len(dilations) or not kernels:
            raise ValueError("one kernel size per dilation, at least one layer")
        self.kernels = tuple(kernels)
        self.dilations = tuple(dilations)
        self.activation_name: Activation = activation
        self.register_buffer("bb_mean", torch.as_tensor(bb_mean, dtype=torch.float32))
        self.register_buffer("bb_std", torch.as_tensor(bb_std, dtype=torch.float32))
        sizes = [CHANNELS_IN, *([channels] * len(self.dilations))]
        self.convs = nn.ModuleList(
            nn.Conv1d(a, b, k, dilation=d)
            for a, b, k, d in zip(sizes[:-1], sizes[1:], self.kernels, self.dilations, strict=True)
        )
        self.act = activation_fn(activation)
        self.head = nn.Linear(channels, LATENT_DIM)

    def forward(self, history: torch.Tensor) -> torch.Tensor:
        if self.relative_to_tip:  # (B, T, 144): the tip is the last point's x, y, z
            history = history - history[:, -1:, -3:].repeat(1, 1, BACKBONE_POINTS)
        a = ((history - self.bb_mean) / self.bb_std).transpose(1, 2)  # (B, C, T)
        for conv, k, d in zip(self.convs, self.kernels, self.dilations, strict=True):
            a = self.act(conv(functional.pad(a, ((k - 1) * d, 0))))
        out: torch.Tensor = self.head(a[:, :, -1])
        return out

    def _convs(self) -> list[nn.Conv1d]:
        return [cast(nn.Conv1d, c) for c in self.convs]

    def export(self) -> TcnEncoder:
        def arr(t: torch.Tensor) -> np.ndarray:
            return np.asarray(t.detach().cpu().numpy(), dtype=np.float64)

        return TcnEncoder(
            conv_w=tuple(arr(c.weight) for c in self._convs()),
            conv_b=tuple(arr(cast(torch.Tensor, c.bias)) for c in self._convs()),
            dilations=self.dilations,
            head_w=arr(self.head.weight),
            head_b=arr(self.head.bias),
            bb_mean=arr(self.bb_mean),
            bb_std=arr(self.bb_std),
            activation=self.activation_name,
            relative_to_tip=self.relative_to_tip,
        )


class ResidualNet(nn.Module):
    """``f(x, z, u) → x⁺`` with the normalisation of :class:`ResidualMlp`."""

    x_mean: torch.Tensor
    x_std: torch.Tensor
    u_mean: torch.Tensor
    u_std: torch.Tensor
    dx_mean: torch.Tensor
    dx_std: torch.Tensor

    def __init__(
        self,
        norms: dict[str, np.ndarray],
        hidden: Sequence[int] = (128, 128),
        activation: Activation = "tanh",
    ) -> None:
        super().__init__()
        self.activation_name: Activation = activation
        self.hidden = tuple(hidden)
        for name in ("x_mean", "x_std", "u_mean", "u_std", "dx_mean", "dx_std"):
            self.register_buffer(name, torch.as_tensor(norms[name], dtype=torch.float32))
        sizes = [STATE_DIM + LATENT_DIM + INPUT_DIM, *self.hidden, STATE_DIM]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(sizes))
        self.act = activation_fn(activation)

    def increment(self, x: torch.Tensor, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The network's output: the state increment in units of ``dx_std``, less the mean."""
        h = torch.cat([(x - self.x_mean) / self.x_std, z, (u - self.u_mean) / self.u_std], -1)
        for i, layer in enumerate(self.layers):
            h = layer(h)
            if i < len(self.layers) - 1:
                h = self.act(h)
        return h

    def forward(self, x: torch.Tensor, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = x + self.dx_mean + self.dx_std * self.increment(x, z, u)
        return out

    def _linears(self) -> list[nn.Linear]:
        return [cast(nn.Linear, layer) for layer in self.layers]

    def export(self, dt_s: float) -> ResidualMlp:
        def arr(t: torch.Tensor) -> np.ndarray:
            return np.asarray(t.detach().cpu().numpy(), dtype=np.float64)

        return ResidualMlp(
            weights=tuple(arr(layer.weight) for layer in self._linears()),
            biases=tuple(arr(layer.bias) for layer in self._linears()),
            activation=self.activation_name,
            x_mean=arr(self.x_mean),
            x_std=arr(self.x_std),
            u_mean=arr(self.u_mean),
            u_std=arr(self.u_std),
            dx_mean=arr(self.dx_mean),
            dx_std=arr(self.dx_std),
            dt_s=dt_s,
        )


def history_shape() -> tuple[int, int]:
    return HISTORY_FRAMES, CHANNELS_IN
