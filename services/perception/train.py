"""``bris perception train``: re-train the CPU default's network on the simulator's renders.

Data: the development airways (the built-in standard and constrained airways with seeded
anatomical variation, seeds from :data:`TRAIN_SEED_BASE` up: disjoint from the evaluation's
seeds, which start at 0 and stay below it), posed at random depths from above the glottis to
inside either main bronchus, each pose rendered a few times with random tip bends and
exposure. Loss: scale-invariant log-depth (Eigen et al. 2014) inside the endoscope's field
stop, so the network learns relative depth only; metric scale is the core's business.
Progress goes to stderr; the weights go to the package (``weights/tiny_depth.pt``).
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from bris.services.perception.dataset import Station, render_sequence

TRAIN_SEED_BASE = 1000
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
WEIGHTS_PATH = WEIGHTS_DIR / "tiny_depth.pt"


def _stations(rng: np.random.Generator, count: int, glottis_to_carina_m: float) -> list[Station]:
    out: list[Station] = []
    for _ in range(count):
        u = rng.uniform()
        if u < 0.8:
            # main path: from 1 cm above the glottis to the carina (in metres above it)
            above = rng.uniform(0.002, glottis_to_carina_m + 0.01)
            out.append(Station("main", -above))  # resolved against the airway below
        elif u < 0.9:
            out.append(Station("right_bronchus", float(rng.uniform(0.003, 0.02))))
        else:
            out.append(Station("left_bronchus", float(rng.uniform(0.003, 0.02))))
    return out


def generate(frames: int, seed_count: int, size_px: int = 256) -> dict[str, np.ndarray]:
    """Render ``frames`` training frames over ``seed_count`` seeds of each built-in airway."""
    from bris.services.perception.dataset import airway_for_seed
    from bris.services.sim.airway import build_geometry

    images: list[np.ndarray] = []
    depths: list[np.ndarray] = []
    per_sequence = max(1, frames // (2 * seed_count))
    started = time.monotonic()
    for airway in ("standard", "constrained"):
        for k in range(seed_count):
            seed = TRAIN_SEED_BASE + k
            rng = np.random.default_rng(seed)
            g = build_geometry(airway_for_seed(airway, seed, 0.6))
            raw = _stations(rng, per_sequence, g.carina_s_m - g.glottis_s_m)
            stations = [
                Station(st.path, g.carina_s_m + st.s_m) if st.path == "main" else st for st in raw
            ]
            for sample in render_sequence(
                airway,
                seed,
                variation=0.6,
                size_px=size_px,
                sigma_rad=0.035,
                gain_range=(0.6, 1.6),
                stations=stations,
            ):
                images.append(_small(sample.rgb))
                depths.append(_small_depth(sample.depth_m))
            print(
                f"train data: {airway} seed {seed}: {len(images)} frames, "
                f"{time.monotonic() - started:.0f} s",
                file=sys.stderr,
            )
    return {"images": np.stack(images), "depths": np.stack(depths)}


def _small(rgb: np.ndarray) -> np.ndarray:
    import cv2

    from bris.services.perception.model import INPUT_PX

    out: np.ndarray = cv2.resize(rgb, (INPUT_PX, INPUT_PX), interpolation=cv2.INTER_AREA)
    return out


def _small_depth(depth_m: np.ndarray) -> np.ndarray:
    import cv2

    from bris.services.perception.model import OUTPUT_PX

    out: np.ndarray = cv2.resize(depth_m, (OUTPUT_PX, OUTPUT_PX), interpolation=cv2.INTER_AREA)
    return out.astype(np.float32)


def fit(
    data: dict[str, np.ndarray], epochs: int, seed: int = 0, threads: int = 2
) -> tuple[object, dict[str, float]]:
    """Train a :class:`TinyDepthNet` on ``data``; the model and its final figures."""
    import torch

    from bris.services.perception.backends import field_stop_mask
    from bris.services.perception.model import OUTPUT_PX, TinyDepthNet

    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    rng = np.random.default_rng(seed)
    images = torch.from_numpy(data["images"]).permute(0, 3, 1, 2).float() / 255.0
    logd = torch.from_numpy(np.log(np.maximum(data["depths"], 1e-3))).unsqueeze(1)
    mask = torch.from_numpy(field_stop_mask(OUTPUT_PX, OUTPUT_PX).copy()).float()[None, None]
    count = len(images)
    order = rng.permutation(count)
    held = order[: max(1, count // 10)]
    train = order[len(held) :]
    model = TinyDepthNet()
    optimiser = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=1e-4)
    batch = 32
    steps = epochs * math.ceil(len(train) / batch)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=3e-3, total_steps=steps)

    def loss_of(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        e = (model(x) - y) * mask
        n = mask.sum()
        mean = e.sum(dim=(1, 2, 3)) / n
        var = (e**2).sum(dim=(1, 2, 3)) / n - mean**2
        out: torch.Tensor = var.mean()
        return out

    started = time.monotonic()
    figures: dict[str, float] = {}
    for epoch in range(epochs):
        model.train()
        rng.shuffle(train)
        total = 0.0
        for i in range(0, len(train), batch):
            idx = torch.from_numpy(train[i : i + batch])
            x, y = images[idx], logd[idx]
            if rng.uniform() < 0.5:  # mirror: left and right bronchi swap, still an airway
                x, y = x.flip(3), y.flip(3)
            if rng.uniform() < 0.5:
                x, y = x.flip(2), y.flip(2)
            x = (x * float(rng.uniform(0.7, 1.4))).clamp(0.0, 1.0)  # exposure
            loss = loss_of(x, y)
            optimiser.zero_grad()
            loss.backward()  # type: ignore[no-untyped-call]
            optimiser.step()
            schedule.step()
            total += loss.item() * len(idx)
        model.eval()
        with torch.no_grad():
            held_idx = torch.from_numpy(held)
            val = float(loss_of(images[held_idx], logd[held_idx]))
        figures = {"train_si_rmse": math.sqrt(total / len(train)), "val_si_rmse": math.sqrt(val)}
        print(
            f"epoch {epoch + 1}/{epochs}: train SI-RMSE(log) {figures['train_si_rmse']:.3f}, "
            f"held-out {figures['val_si_rmse']:.3f}, {time.monotonic() - started:.0f} s",
            file=sys.stderr,
        )
    return model, figures


def main(
    *, frames: int, seeds: int, epochs: int, out: Path | None, data: Path | None, as_json: bool
) -> int:
    import torch

    if data is not None and data.is_file():
        loaded = np.load(data)
        arrays = {"images": loaded["images"], "depths": loaded["depths"]}
        print(f"train data: {len(arrays['images'])} frames from {data}", file=sys.stderr)
    else:
        arrays = generate(frames, seeds)
        if data is not None:
            np.savez_compressed(data, images=arrays["images"], depths=arrays["depths"])
    model, figures = fit(arrays, epochs)
    target = out or WEIGHTS_PATH
    target.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.half() if v.is_floating_point() else v for k, v in model.state_dict().items()}  # type: ignore[attr-defined]
    torch.save(state, target)
    result = {"weights": str(target), "frames": len(arrays["images"]), **figures}
    print(json.dumps(result) if as_json else f"wrote {target}: {figures}")
    return 0
