"""``bris bench perception``: frames/s and latency of the whole per-frame pipeline (JPEG decode,
frame checks, depth backend, core) for every backend that can run here, at 256x256 and
518x518 FOB frames (a simulator render of mid-trachea, scaled).

A backend whose weights are not on this machine is listed under ``unavailable`` with the
reason. Depth Anything V2 Small's architecture is also timed with random weights
(``depth-anything-small-random-init``) so its speed is known where its weights are not.
"""

from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np

from bris.services.perception.backends import (
    BackendUnavailableError,
    DepthAnythingBackend,
    DepthBackend,
    make_backend,
)
from bris.shared.output import print_figures

SIZES = (256, 518)


def _frame(size: int) -> tuple[bytes, np.ndarray]:
    import cv2

    from bris.services.perception.dataset import jpeg_round_trip
    from bris.services.sim.airway import load_spec
    from bris.services.sim.sensors import endoscope_image
    from bris.services.sim.world import SimWorld

    with SimWorld(load_spec("standard"), seed=0) as world:
        g = world.geometry
        world.place_along_airway(g.carina_s_m - 0.03)
        rgb, _ = world.render("tip", 256, 256)
    image = endoscope_image(rgb, np.random.default_rng(0))
    image = cv2.resize(image, (size, size), interpolation=cv2.INTER_LINEAR)
    return jpeg_round_trip(image)


def small_random_depth_anything() -> Any:
    """Depth Anything V2 Small's architecture (ViT-S/14 DINOv2, DPT head) with random weights."""
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    backbone = Dinov2Config(  # type: ignore[call-arg]
        hidden_size=384,
        num_hidden_layers=12,
        num_attention_heads=6,
        intermediate_size=1536,
        patch_size=14,
        image_size=518,
        out_indices=[3, 6, 9, 12],
        reshape_hidden_states=False,
        apply_layernorm=True,
    )
    config = DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=384,
        neck_hidden_sizes=[48, 96, 192, 384],
        fusion_hidden_size=64,
        head_hidden_size=32,
    )
    return DepthAnythingForDepthEstimation(config)


def time_backend(
    backend: DepthBackend, frames: dict[int, tuple[bytes, np.ndarray]], seconds: float
) -> dict[str, float]:
    from bris.schemas.base import Header
    from bris.schemas.messages import CameraId, ImageEncoding, ImageFrame
    from bris.services.perception.core import PerceptionCore, PerceptionParams, check_frame

    params = PerceptionParams()
    out: dict[str, float] = {}
    for size, (data, _) in frames.items():
        core = PerceptionCore(params, metric=backend.metric)
        frame = ImageFrame(
            header=Header(source="bench", seq=0, stamp_ns=0),
            camera=CameraId.FOB,
            encoding=ImageEncoding.JPEG,
            width_px=size,
            height_px=size,
            data=data,
        )
        latencies: list[float] = []
        deadline = time.perf_counter() + seconds
        warm = 2
        while time.perf_counter() < deadline or len(latencies) < 3:
            started = time.perf_counter()
            verdict = check_frame(frame, params.frame, params.field_stop)
            assert verdict.rgb is not None, verdict.problem
            depth = backend.estimate(verdict.rgb, None)
            core.assess(depth, (size, size), 0.1, verdict.glare_fraction)
            elapsed = time.perf_counter() - started
            if warm:
                warm -= 1
                continue
            latencies.append(elapsed)
        lat = np.array(latencies) * 1000.0
        out[f"fps_{size}"] = round(float(len(lat) / (lat.sum() / 1000.0)), 1)
        out[f"latency_p50_ms_{size}"] = round(float(np.percentile(lat, 50)), 2)
        out[f"latency_p99_ms_{size}"] = round(float(np.percentile(lat, 99)), 2)
        out[f"frames_{size}"] = len(lat)
    return out


def main(as_json: bool, seconds: float | None) -> int:
    per_size = seconds or 5.0
    frames = {size: _frame(size) for size in SIZES}
    report: dict[str, Any] = {}
    unavailable: dict[str, str] = {}
    for name in ("tiny", "depth-anything-small", "depth-anything-base"):
        try:
            backend = make_backend(name)
        except BackendUnavailableError as exc:
            unavailable[name] = str(exc).split(";")[0]
            continue
        print(f"bench perception: {name}", file=sys.stderr)
        report[name] = {
            "device": str(getattr(backend, "device", "cpu")),
            **time_backend(backend, frames, per_size),
        }
    try:
        random_small = DepthAnythingBackend("small", model=small_random_depth_anything())
    except BackendUnavailableError as exc:
        unavailable["depth-anything-small-random-init"] = str(exc)
    else:
        print("bench perception: depth-anything-small-random-init", file=sys.stderr)
        report["depth-anything-small-random-init"] = {
            "device": str(random_small.device),
            **time_backend(random_small, frames, per_size),
        }
    report["unavailable"] = unavailable
    print_figures(report, as_json)
    return 0
