"""The CPU default's network: a small encoder-decoder from the FOB image to relative depth.

Input: RGB at :data:`INPUT_PX` square, values in [0, 1]. Output: log-depth up to an additive
constant (trained with a scale-invariant loss, so it carries no metric scale) at
:data:`OUTPUT_PX` square. About 0.08 M parameters: well under 1 MB of weights, a few
milliseconds per frame on one CPU core (about 60 M multiply-adds).
"""

from __future__ import annotations

import torch
from torch import nn

INPUT_PX = 128
OUTPUT_PX = 64


def _block(c_in: int, c_out: int, stride: int, convs: int = 2) -> nn.Sequential:
    layers: list[nn.Module] = []
    for k in range(convs):
        layers += [
            nn.Conv2d(
                c_in if k == 0 else c_out,
                c_out,
                3,
                stride=stride if k == 0 else 1,
                padding=1,
                bias=False,
            ),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
        ]
    return nn.Sequential(*layers)


class TinyDepthNet(nn.Module):
    """U-Net-like: 128 → 64 → 32 → 16 → 8 and back up to 64 (log-depth, relative)."""

    def __init__(self, width: int = 12) -> None:
        super().__init__()
        w = width
        self.e1 = _block(5, w, 2)  # 64; RGB + the pixel's two normalised coordinates
        self.e2 = _block(w, 2 * w, 2)  # 32
        self.e3 = _block(2 * w, 3 * w, 2)  # 16
        self.e4 = _block(3 * w, 4 * w, 2)  # 8
        # one convolution per decoder level: the 64 x 64 level dominates the cost
        self.d3 = _block(4 * w + 3 * w, 3 * w, 1, convs=1)
        self.d2 = _block(3 * w + 2 * w, 2 * w, 1, convs=1)
        self.d1 = _block(2 * w + w, w, 1, convs=1)
        self.head = nn.Conv2d(w, 1, 1)
        self.up = nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B, 3, 128, 128) in [0, 1] → (B, 1, 64, 64) relative log-depth."""
        b, _, h, w = rgb.shape
        ys = torch.linspace(-1.0, 1.0, h, device=rgb.device, dtype=rgb.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=rgb.device, dtype=rgb.dtype)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        coords = torch.stack([grid_x, grid_y]).expand(b, 2, h, w)
        x = torch.cat([rgb - 0.4, coords], dim=1)
        e1 = self.e1(x)
        e2 = self.e2(e1)
        e3 = self.e3(e2)
        e4 = self.e4(e3)
        d3 = self.d3(torch.cat([self.up(e4), e3], dim=1))
        d2 = self.d2(torch.cat([self.up(d3), e2], dim=1))
        d1 = self.d1(torch.cat([self.up(d2), e1], dim=1))
        out: torch.Tensor = self.head(d1)
        return out
