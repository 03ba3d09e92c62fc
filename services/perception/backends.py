"""Depth backends behind one interface: an RGB frame in, a depth map out.

- ``tiny`` (the CPU default): :class:`TinyDepthBackend`, a 0.1 M-parameter network trained on
  the simulator's renders (``bris perception train``), shipped in the package; relative depth.
- ``depth-anything-small`` / ``depth-anything-base``: :class:`DepthAnythingBackend`, Depth
  Anything V2 through ``transformers``, loaded only from a local weights directory or an
  existing Hugging Face cache (``local_files_only``: never the network); fp16 on CUDA, fp32
  on CPU. Its output (relative inverse depth) is turned into relative depth.
- ``oracle``: :class:`OracleBackend`, the simulator's metric depth passed through; an upper
  bound for evaluation only (the service refuses it).

Every backend returns a :class:`DepthMap`: larger is farther; unless ``metric``, the scale is
arbitrary and may change from frame to frame (the core never relies on it).
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:
    import torch

BACKENDS = ("tiny", "depth-anything-small", "depth-anything-base", "oracle")
DEFAULT_BACKEND = "tiny"
#: Hugging Face repositories of the two Depth Anything V2 sizes (looked up in the local cache).
DEPTH_ANYTHING_REPOS = {
    "small": "depth-anything/Depth-Anything-V2-Small-hf",
    "base": "depth-anything/Depth-Anything-V2-Base-hf",
}
#: Where a Depth Anything weights directory is looked for (``<dir>/small``, ``<dir>/base``)
#: when the backend's config names none.
DEPTH_ANYTHING_DIR_ENV = "BRIS_DEPTH_ANYTHING_DIR"
DEFAULT_DEPTH_ANYTHING_DIR = Path.home() / ".cache" / "bris" / "depth-anything"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class BackendUnavailableError(RuntimeError):
    """A backend that cannot run here (weights missing, package missing); says what to do."""


@dataclass(frozen=True)
class DepthMap:
    depth: np.ndarray  # float32 H x W, larger = farther; finite
    metric: bool  # True: metres; False: relative, arbitrary scale


class DepthBackend(Protocol):
    name: str
    metric: bool

    def estimate(self, rgb: np.ndarray, truth_depth_m: np.ndarray | None = None) -> DepthMap:
        """Depth of an RGB frame (uint8 H x W x 3). ``truth_depth_m`` is for the oracle only."""
        ...


@functools.lru_cache(maxsize=16)
def _field_stop(height: int, width: int, radius: float) -> np.ndarray:
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    cy, cx = 0.5 * (height - 1), 0.5 * (width - 1)
    r = np.hypot(x - cx, y - cy) / math.hypot(cx, cy)
    mask: np.ndarray = r < radius
    mask.setflags(write=False)
    return mask


def field_stop_mask(height: int, width: int, radius: float = 0.80) -> np.ndarray:
    """Pixels inside the endoscope's round field stop (``radius``: fraction of the
    half-diagonal; the FOB camera's stop is at 0.84, less a margin for its soft edge)."""
    return _field_stop(height, width, radius)


# --- the CPU default ------------------------------------------------------------------------


class TinyDepthBackend:
    """The shipped network (:mod:`bris.services.perception.model`) on the CPU."""

    name = "tiny"
    metric = False

    def __init__(self, weights: Path | None = None, threads: int = 1) -> None:
        import torch

        from bris.services.perception.model import TinyDepthNet
        from bris.services.perception.train import WEIGHTS_PATH

        path = weights or WEIGHTS_PATH
        if not path.is_file():
            raise BackendUnavailableError(f"no weights at {path}: run `bris perception train`")
        torch.set_num_threads(threads)
        self._torch = torch
        self._model = TinyDepthNet()
        state = torch.load(path, map_location="cpu", weights_only=True)
        self._model.load_state_dict({k: v.float() for k, v in state.items()})
        self._model.eval()

    def estimate(self, rgb: np.ndarray, truth_depth_m: np.ndarray | None = None) -> DepthMap:
        import cv2

        from bris.services.perception.model import INPUT_PX

        small = cv2.resize(rgb, (INPUT_PX, INPUT_PX), interpolation=cv2.INTER_AREA)
        x = self._torch.from_numpy(np.ascontiguousarray(small.transpose(2, 0, 1)))
        with self._torch.inference_mode():
            log_depth = self._model(x[None].float() / 255.0)[0, 0].numpy()
        # exp of log-depth up to a constant: relative depth, centred so exp stays finite
        depth = np.exp(np.clip(log_depth - float(np.median(log_depth)), -20.0, 20.0))
        return DepthMap(depth.astype(np.float32), metric=False)


# --- the simulator's depth ------------------------------------------------------------------


class OracleBackend:
    """The simulator's metric depth (evaluation only: an upper bound on the rest of the
    pipeline)."""

    name = "oracle"
    metric = True

    def estimate(self, rgb: np.ndarray, truth_depth_m: np.ndarray | None = None) -> DepthMap:
        if truth_depth_m is None:
            raise ValueError("the oracle backend needs the simulator's depth (evaluation only)")
        depth = np.nan_to_num(np.asarray(truth_depth_m, dtype=np.float32), nan=0.15, posinf=0.15)
        return DepthMap(depth, metric=True)


# --- Depth Anything V2 ----------------------------------------------------------------------


def depth_anything_source(size: str, weights_dir: Path | None) -> tuple[str, Path | None]:
    """Where the ``size`` weights are: a directory with config.json (the config's
    ``weights_dir``, else ``$BRIS_DEPTH_ANYTHING_DIR/<size>``, else
    ``~/.cache/bris/depth-anything/<size>``), or the Hugging Face repository id to look up
    in the local cache. Returns (what to pass to ``from_pretrained``, the directory or None)."""
    if size not in DEPTH_ANYTHING_REPOS:
        raise ValueError(
            f"Depth Anything size {size!r}: choose one of {sorted(DEPTH_ANYTHING_REPOS)}"
        )
    base = weights_dir
    if base is None:
        env = os.environ.get(DEPTH_ANYTHING_DIR_ENV)
        base = Path(env) / size if env else DEFAULT_DEPTH_ANYTHING_DIR / size
    if (base / "config.json").is_file():
        return str(base), base
    return DEPTH_ANYTHING_REPOS[size], None


def preprocess(rgb: np.ndarray, input_px: int) -> np.ndarray:
    """Depth Anything's input: resized to ``input_px`` square (a multiple of the ViT's 14 px
    patch), ImageNet-normalised, channels first (float32 3 x N x N)."""
    import cv2

    if input_px % 14:
        raise ValueError(f"input_px {input_px} is not a multiple of the 14 px patch")
    resized = cv2.resize(rgb, (input_px, input_px), interpolation=cv2.INTER_CUBIC)
    scaled: np.ndarray = resized.astype(np.float32) / np.float32(255.0)
    mean, std = np.array(IMAGENET_MEAN, np.float32), np.array(IMAGENET_STD, np.float32)
    out: np.ndarray = np.ascontiguousarray(((scaled - mean) / std).transpose(2, 0, 1))
    return out


def disparity_to_depth(disparity: np.ndarray, floor: float = 0.02) -> np.ndarray:
    """Relative depth from Depth Anything's relative inverse depth (affine-invariant): scaled
    so its 99th percentile is 1, floored at ``floor`` (its unknown shift makes the far field
    uncertain; the floor bounds it), inverted."""
    d = np.asarray(disparity, dtype=np.float32)
    top = float(np.percentile(d, 99.0))
    if not math.isfinite(top) or top <= 0.0:
        return np.ones_like(d)
    out: np.ndarray = (1.0 / np.maximum(d / top, floor)).astype(np.float32)
    return out


class DepthAnythingBackend:
    """Depth Anything V2 (Small or Base) through ``transformers``' DepthAnythingForDepthEstimation.

    ``model`` may be given directly (tests build one from a small random config of the real
    architecture); otherwise it is loaded with ``local_files_only=True``."""

    metric = False

    def __init__(
        self,
        size: str = "small",
        *,
        weights_dir: Path | None = None,
        input_px: int = 518,
        device: str | None = None,
        model: Any = None,
    ) -> None:
        try:
            import torch
            from transformers import DepthAnythingForDepthEstimation
        except ImportError as exc:  # transformers is an optional extra
            raise BackendUnavailableError(f"Depth Anything needs transformers: {exc}") from None
        self.name = f"depth-anything-{size}"
        self.input_px = input_px
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.dtype = torch.float16 if self.device.type == "cuda" else torch.float32
        if model is None:
            source, directory = depth_anything_source(size, weights_dir)
            try:
                model = DepthAnythingForDepthEstimation.from_pretrained(
                    source, local_files_only=True
                )
            except (OSError, ValueError) as exc:
                where = directory or f"the Hugging Face cache ({source})"
                raise BackendUnavailableError(
                    f"no Depth Anything V2 {size} weights in {where}; put them in "
                    f"{DEFAULT_DEPTH_ANYTHING_DIR / size} (docs/perception.md): {exc}"
                ) from None
        self._torch = torch
        self.model = model.to(device=self.device, dtype=self.dtype).eval()

    def inputs(self, rgb: np.ndarray) -> torch.Tensor:
        x = self._torch.from_numpy(preprocess(rgb, self.input_px))[None]
        return x.to(device=self.device, dtype=self.dtype)

    def disparity(self, rgb: np.ndarray) -> np.ndarray:
        """The network's relative inverse depth at the frame's size (float32 H x W)."""
        from torch.nn import functional

        with self._torch.inference_mode():
            predicted = self.model(pixel_values=self.inputs(rgb)).predicted_depth
            resized = functional.interpolate(
                predicted[:, None].float(), size=rgb.shape[:2], mode="bilinear", align_corners=False
            )
        out: np.ndarray = resized[0, 0].cpu().numpy()
        return out

    def estimate(self, rgb: np.ndarray, truth_depth_m: np.ndarray | None = None) -> DepthMap:
        return DepthMap(disparity_to_depth(self.disparity(rgb)), metric=False)


def make_backend(name: str, **options: Any) -> DepthBackend:
    """The backend called ``name`` (one of :data:`BACKENDS`); :class:`BackendUnavailableError` if
    it cannot run here."""
    factories: dict[str, Callable[[], DepthBackend]] = {
        "tiny": lambda: TinyDepthBackend(**options),
        "oracle": OracleBackend,
        "depth-anything-small": lambda: DepthAnythingBackend("small", **options),
        "depth-anything-base": lambda: DepthAnythingBackend("base", **options),
    }
    if name not in factories:
        raise ValueError(f"no depth backend {name!r}; choose one of {', '.join(BACKENDS)}")
    return factories[name]()
