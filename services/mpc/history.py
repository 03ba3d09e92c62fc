"""The backbone history the dynamics model's encoder reads, on the model's own time grid.

The encoder was trained on ``frames`` backbones exactly one model step (``dt_s``) apart. On
the rig the samples do not always come that way: the bus delivers them with jitter, a
control period that runs late sees only the newest of two, and a loaded simulator steps its
physics in catch-up bursts, so consecutive backbones can be 10 ms or 200 ms apart (the
demo on this 2-core machine: p50 25 ms, p99 214 ms). Taking "the last ``frames``
messages" then feeds the encoder a history whose spacing it was never trained on, and the
latent state, the model's velocities with it, come out wrong.

So every backbone is kept with its *sample* stamp (the sender's clock: only differences
between samples of one sender are used, so no two hosts' clocks are compared) and the
history is read back at ``newest − k·dt`` for ``k = frames−1 … 0``, each frame linearly
interpolated between the two samples around it. Samples that already lie on the grid (the
lockstep trials: exactly 20 ms apart) are returned as they are, bit for bit.
"""

from __future__ import annotations

import bisect

import numpy as np

#: Samples kept (a little over a second at 50 Hz): the grid never reaches further back.
KEEP_SAMPLES = 64


class SampledHistory:
    """Backbones by sample stamp; :meth:`frames` reads them on the ``dt_ns`` grid."""

    def __init__(self, frames: int, dt_ns: int, keep: int = KEEP_SAMPLES) -> None:
        if frames < 1 or dt_ns <= 0 or keep < frames:
            raise ValueError("frames ≥ 1, dt_ns > 0 and keep ≥ frames")
        self.frames_needed = frames
        self.dt_ns = dt_ns
        self.keep = keep
        self._stamps: list[int] = []
        self._points: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self._stamps)

    def add(self, sample_ns: int, points_m: np.ndarray) -> None:
        """One backbone sampled at ``sample_ns``; a stamp already held is ignored (the same
        sample seen twice), an older one is put in its place."""
        at = bisect.bisect_left(self._stamps, sample_ns)
        if at < len(self._stamps) and self._stamps[at] == sample_ns:
            return
        self._stamps.insert(at, sample_ns)
        self._points.insert(at, np.asarray(points_m, dtype=float))
        if len(self._stamps) > self.keep:
            del self._stamps[0], self._points[0]

    def frames(self) -> np.ndarray | None:
        """``(frames, points, 3)``, oldest first, at ``newest − k·dt``; None while the
        samples do not reach back ``(frames − 1)·dt``."""
        if not self._stamps:
            return None
        newest = self._stamps[-1]
        out: list[np.ndarray] = []
        for k in range(self.frames_needed - 1, -1, -1):
            frame = self._at(newest - k * self.dt_ns)
            if frame is None:
                return None
            out.append(frame)
        return np.stack(out)

    def _at(self, t_ns: int) -> np.ndarray | None:
        stamps = self._stamps
        at = bisect.bisect_left(stamps, t_ns)
        if at < len(stamps) and stamps[at] == t_ns:
            return self._points[at]
        if at == 0 or at == len(stamps):
            return None
        before, after = stamps[at - 1], stamps[at]
        w = (t_ns - before) / (after - before)
        blended: np.ndarray = (1.0 - w) * self._points[at - 1] + w * self._points[at]
        return blended
