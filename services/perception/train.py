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

from bris.services.perception.dataset import (
    OESOPHAGUS_CAP_CLEARANCE_M,
    Station,
    render_sequence,
)

TRAIN_SEED_BASE = 1000
TRAIN_SEED_MAX = 1999
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
WEIGHTS_PATH = WEIGHTS_DIR / "tiny_depth.pt"
#: The far field (pixels within this depth ratio of the frame's deepest: the bronchial
#: openings and the ridge between them from a few cm away) weighs this much more in the loss:
#: it is a few pixels of a 64-px map, and the whole point of the network.
FAR_FIELD_RATIO = 3.0
FAR_FIELD_WEIGHT = 4.0


#: Where the training poses are drawn (fractions; the rest inside either main bronchus):
#: anywhere from 1 cm above the glottis to the carina; the band 2.5-7.5 cm above the carina,
#: where the two openings first separate and Zone II begins (a 64-px depth map resolves them
#: there only when trained on it); and the pharynx 0-4 cm above the glottis, where the larynx
#: and the oesophagus entrance side by side look like a fork.
MIX_ANYWHERE = 0.45
MIX_FAR_BAND = 0.25
MIX_PHARYNX = 0.15
FAR_BAND_M = (0.025, 0.075)
PHARYNX_ABOVE_GLOTTIS_M = 0.04
#: Before any of those: this fraction of the poses in the oesophagus, anywhere from its start
#: to just short of its capped end (``--oesophagus``; the rest of the mix above is then drawn
#: in its proportions). The shipped weights never saw an oesophagus - they read its near-lit
#: cap as near and the rim around it as deep, a ring the carina detector split into two
#: "openings" (the core's ``CarinaParams.min_opening_depth_m`` rejects it). 0 by default, so
#: the documented commands still make the shipped weights: a fine-tune with oesophagus frames
#: was measured and not shipped (docs/perception.md, "The oesophagus"); a retrain with them
#: must re-fit the calibrations (``TINY_DISTANCE_CALIBRATION``, ``far_end_ratio``).
MIX_OESOPHAGUS = 0.0


def _stations(
    rng: np.random.Generator,
    count: int,
    glottis_to_carina_m: float,
    oesophagus_length_m: float = 0.08,
    oesophagus_fraction: float = MIX_OESOPHAGUS,
) -> list[Station]:
    """``count`` random poses; "main" stations carry *minus* their height above the carina
    (resolved against the airway by the caller)."""
    if not 0.0 <= oesophagus_fraction <= 1.0:
        raise ValueError(f"oesophagus fraction {oesophagus_fraction} is not in 0..1")
    out: list[Station] = []
    for _ in range(count):
        if rng.uniform() < oesophagus_fraction:
            reach = max(0.0, oesophagus_length_m - OESOPHAGUS_CAP_CLEARANCE_M)
            out.append(Station("oesophagus", float(rng.uniform(0.0, reach))))
            continue
        u = rng.uniform()
        if u < MIX_ANYWHERE:
            above = rng.uniform(0.002, glottis_to_carina_m + 0.01)
            out.append(Station("main", -above))
        elif u < MIX_ANYWHERE + MIX_FAR_BAND:
            out.append(Station("main", -float(rng.uniform(*FAR_BAND_M))))
        elif u < MIX_ANYWHERE + MIX_FAR_BAND + MIX_PHARYNX:
            above = glottis_to_carina_m + rng.uniform(0.0, PHARYNX_ABOVE_GLOTTIS_M)
            out.append(Station("main", -float(above)))
        elif rng.uniform() < 0.5:
            out.append(Station("right_bronchus", float(rng.uniform(0.003, 0.02))))
        else:
            out.append(Station("left_bronchus", float(rng.uniform(0.003, 0.02))))
    return out


def generate(
    frames: int,
    seed_count: int,
    size_px: int = 256,
    first_seed: int = TRAIN_SEED_BASE,
    oesophagus_fraction: float = MIX_OESOPHAGUS,
) -> dict[str, np.ndarray]:
    """Render ``frames`` training frames over ``seed_count`` seeds (from ``first_seed``) of
    each built-in airway, ``oesophagus_fraction`` of them in the oesophagus."""
    if not TRAIN_SEED_BASE <= first_seed <= TRAIN_SEED_MAX - seed_count + 1:
        raise ValueError(
            f"training seeds must lie in {TRAIN_SEED_BASE}..{TRAIN_SEED_MAX} "
            "(the evaluation's and development's seeds are outside it)"
        )
    from bris.services.perception.dataset import airway_for_seed
    from bris.services.sim.airway import build_geometry

    images: list[np.ndarray] = []
    depths: list[np.ndarray] = []
    per_sequence = max(1, frames // (2 * seed_count))
    started = time.monotonic()
    for airway in ("standard", "constrained"):
        for k in range(seed_count):
            seed = first_seed + k
            rng = np.random.default_rng(seed)
            g = build_geometry(airway_for_seed(airway, seed, 0.6))
            raw = _stations(
                rng,
                per_sequence,
                g.carina_s_m - g.glottis_s_m,
                g.branch("oesophagus").length_m,
                oesophagus_fraction,
            )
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
    data: dict[str, np.ndarray],
    epochs: int,
    seed: int = 0,
    threads: int = 2,
    init: Path | None = None,
) -> tuple[object, dict[str, float]]:
    """Train a :class:`TinyDepthNet` on ``data`` (from the weights ``init`` when given: a
    fine-tune, at a third of the learning rate); the model and its final figures."""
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
    max_lr = 3e-3
    if init is not None:
        state = torch.load(init, map_location="cpu", weights_only=True)
        model.load_state_dict({k: v.float() for k, v in state.items()})
        max_lr /= 3.0
    optimiser = torch.optim.AdamW(model.parameters(), lr=max_lr, weight_decay=1e-4)
    batch = 32
    steps = epochs * math.ceil(len(train) / batch)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=max_lr, total_steps=steps)

    def loss_of(x: torch.Tensor, y: torch.Tensor, far_weight: float = 0.0) -> torch.Tensor:
        # scale-invariant: the variance of the log-depth error over the field stop, each
        # pixel weighted (the far field, where the carina is, counts more when asked)
        w = mask * (1.0 + far_weight * far_field(y))
        e = model(x) - y
        n = w.sum(dim=(1, 2, 3))
        mean = (w * e).sum(dim=(1, 2, 3)) / n
        var = (w * e**2).sum(dim=(1, 2, 3)) / n - mean**2
        out: torch.Tensor = var.mean()
        return out

    def far_field(y: torch.Tensor) -> torch.Tensor:
        top = (y * mask - 1e3 * (1.0 - mask)).amax(dim=(2, 3), keepdim=True)
        return (y >= top - math.log(FAR_FIELD_RATIO)).float()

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
            loss = loss_of(x, y, FAR_FIELD_WEIGHT)
            optimiser.zero_grad()
            loss.backward()  # type: ignore[no-untyped-call]
            optimiser.step()
            schedule.step()
            total += float(loss.detach()) * len(idx)  # the far-weighted loss
        model.eval()
        with torch.no_grad():
            held_idx = torch.from_numpy(held)
            val = float(loss_of(images[held_idx], logd[held_idx]))  # unweighted
        figures = {"train_si_rmse": math.sqrt(total / len(train)), "val_si_rmse": math.sqrt(val)}
        print(
            f"epoch {epoch + 1}/{epochs}: train SI-RMSE(log) {figures['train_si_rmse']:.3f}, "
            f"held-out {figures['val_si_rmse']:.3f}, {time.monotonic() - started:.0f} s",
            file=sys.stderr,
        )
    return model, figures


def load_data(paths: list[Path]) -> dict[str, np.ndarray]:
    """Frames saved by earlier runs (``--data``), concatenated."""
    images, depths = [], []
    for path in paths:
        loaded = np.load(path)
        images.append(loaded["images"])
        depths.append(loaded["depths"])
        print(f"train data: {len(loaded['images'])} frames from {path}", file=sys.stderr)
    return {"images": np.concatenate(images), "depths": np.concatenate(depths)}


def main(
    *,
    frames: int,
    seeds: int,
    epochs: int,
    out: Path | None,
    data: list[Path] | None,
    as_json: bool,
    first_seed: int = TRAIN_SEED_BASE,
    init: Path | None = None,
    oesophagus_fraction: float = MIX_OESOPHAGUS,
) -> int:
    """Render (or reuse) frames and train. ``data``: npz files; those that exist are reused,
    the first missing one receives the frames rendered now. ``epochs`` 0: render only."""
    import torch

    paths = list(data or [])
    existing = [p for p in paths if p.is_file()]
    missing = [p for p in paths if not p.is_file()]
    if existing and not missing:
        arrays = load_data(existing)
    else:
        try:
            arrays = generate(
                frames, seeds, first_seed=first_seed, oesophagus_fraction=oesophagus_fraction
            )
        except ValueError as exc:
            print(f"bris perception train: {exc}", file=sys.stderr)
            return 2
        if missing:
            missing[0].parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(missing[0], images=arrays["images"], depths=arrays["depths"])
        if existing:
            old = load_data(existing)
            arrays = {k: np.concatenate([old[k], arrays[k]]) for k in arrays}
    if epochs <= 0:
        result: dict[str, object] = {"weights": None, "frames": len(arrays["images"])}
        print(json.dumps(result) if as_json else f"rendered {result['frames']} frames")
        return 0
    if init is not None and not init.is_file():
        print(f"bris perception train: no weights at {init}", file=sys.stderr)
        return 2
    model, figures = fit(arrays, epochs, init=init)
    target = out or WEIGHTS_PATH
    target.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.half() if v.is_floating_point() else v for k, v in model.state_dict().items()}  # type: ignore[attr-defined]
    torch.save(state, target)
    result = {"weights": str(target), "frames": len(arrays["images"]), **figures}
    print(json.dumps(result) if as_json else f"wrote {target}: {figures}")
    return 0
