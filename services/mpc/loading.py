"""Loading the learned dynamics for the controller, failing soft.

The trained artifact comes from :mod:`bris.services.dynamics` (``load_artifact``). A
missing or unreadable artifact is not an error for the service: it runs in fallback and
says why (diagnostics status ``fallback``, a log line), so the rest of the stack keeps
working without a trained model.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bris.services.dynamics.export import LATENT_DIM, random_residual_mlp
from bris.services.mpc.core import LoadedModel


@dataclass(frozen=True)
class LoadResult:
    model: LoadedModel | None
    reason: str  # why there is none, or where it came from
    source: str


#: ``artifact = "random:SEED"``: an untrained network and a zero latent — for tests and
#: demos of the plumbing only, never for steering a scope.
RANDOM_PREFIX = "random:"


def _zero_latent(history_m: np.ndarray) -> np.ndarray:
    return np.zeros(LATENT_DIM)


def load_model(path: str | Path | None) -> LoadResult:
    """The encoder and network of the artifact at ``path`` (None: the shipped default)."""
    if isinstance(path, str) and path.startswith(RANDOM_PREFIX):
        seed = int(path[len(RANDOM_PREFIX) :])
        model = LoadedModel(_zero_latent, random_residual_mlp(seed))
        return LoadResult(model, f"UNTRAINED random network (seed {seed})", path)
    if path is not None and not Path(path).exists():
        return LoadResult(None, f"no dynamics artifact at {path}", str(path))
    try:
        artifact = importlib.import_module("bris.services.dynamics.artifact")
    except ImportError as exc:
        return LoadResult(None, f"dynamics artifacts cannot be loaded here: {exc}", "")
    try:
        loaded = artifact.load_artifact(None if path is None else Path(path))
    except (OSError, ValueError, KeyError, RuntimeError) as exc:
        return LoadResult(None, f"dynamics artifact not loaded: {exc}", str(path or "default"))
    source = str(path) if path is not None else "default artifact"
    return LoadResult(LoadedModel(loaded.encoder, loaded.mlp), f"loaded {source}", source)
