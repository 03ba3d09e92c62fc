"""What a person makes of the raw endoscope image, for the operator without guidance.

Without the overlay a bronchoscopist aims for the dark hole: with the light at the tip, the
lumen far ahead is the darkest part of the picture. :func:`dark_lumen_offset` finds it the
way an eye would — coarsely (a heavy blur, the darkest few per cent of the picture) — and
returns its offset from the image centre in pixels (x right, y down), or None when nothing
stands out (a wall filling the view, a black or blown-out frame).
"""

from __future__ import annotations

import cv2
import numpy as np

#: The darkest fraction of pixels taken as "the hole".
DARK_FRACTION = 0.04
#: The hole must be this much darker than the picture's median (0–255 grey levels).
MIN_CONTRAST = 25.0


def decode_gray(jpeg: bytes) -> np.ndarray | None:
    image = cv2.imdecode(np.frombuffer(jpeg, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
    return None if image is None else np.asarray(image)


def dark_lumen_offset(gray: np.ndarray) -> tuple[float, float] | None:
    if gray.ndim != 2 or gray.size == 0:
        return None
    height, width = gray.shape
    kernel = max(3, (min(height, width) // 8) | 1)
    blurred = cv2.GaussianBlur(gray.astype(np.float32), (kernel, kernel), 0)
    threshold = float(np.quantile(blurred, DARK_FRACTION))
    if float(np.median(blurred)) - threshold < MIN_CONTRAST:
        return None
    ys, xs = np.nonzero(blurred <= threshold)
    if xs.size == 0:
        return None
    return (float(xs.mean()) - (width - 1) / 2.0, float(ys.mean()) - (height - 1) / 2.0)
