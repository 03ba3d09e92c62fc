"""The display overlay: the FOB frame with the misalignment arrow, zone banner, cue, distance
and confidence drawn on it (RGB in, RGB out; the service encodes it as JPEG)."""

from __future__ import annotations

import cv2
import numpy as np

from bris.schemas.messages import Cue, Zone
from bris.services.perception.core import Assessment

#: Banner colours (RGB): Zone I blue, II green (the placement window), III red.
ZONE_COLOURS: dict[Zone, tuple[int, int, int]] = {
    Zone.I: (40, 110, 220),
    Zone.II: (30, 170, 60),
    Zone.III: (220, 40, 40),
    Zone.UNKNOWN: (110, 110, 110),
}
CUE_TEXT = {
    Cue.ADVANCE: "ADVANCE",
    Cue.MAINTAIN: "MAINTAIN POSITION",
    Cue.WITHDRAW: "WITHDRAW",
    Cue.NONE: "NO GUIDANCE",
}
ZONE_TEXT = {
    Zone.I: "ZONE I  proximal",
    Zone.II: "ZONE II  placement window",
    Zone.III: "ZONE III  carina / bronchus",
    Zone.UNKNOWN: "ZONE ?",
}


def draw_overlay(rgb: np.ndarray | None, result: Assessment, size_px: int = 512) -> np.ndarray:
    """The overlay at ``size_px`` square (the frame scaled up for legible text); a grey
    field when the frame could not be used."""
    canvas: np.ndarray
    if rgb is None:
        canvas = np.full((size_px, size_px, 3), 40, np.uint8)
        sx = sy = 1.0
    else:
        height, width = rgb.shape[:2]
        canvas = cv2.resize(rgb, (size_px, size_px), interpolation=cv2.INTER_LINEAR)
        sx, sy = size_px / width, size_px / height
    canvas = np.ascontiguousarray(canvas)
    font = cv2.FONT_HERSHEY_SIMPLEX
    centre = (size_px // 2, size_px // 2)
    # optical centre: a small crosshair
    cv2.drawMarker(canvas, centre, (255, 255, 255), cv2.MARKER_CROSS, 18, 1, cv2.LINE_AA)
    if result.lumen_center_px is not None and result.misalignment_px is not None:
        tip = (
            round((result.lumen_center_px[0] + 0.5) * sx - 0.5),
            round((result.lumen_center_px[1] + 0.5) * sy - 0.5),
        )
        length = float(np.hypot(*result.misalignment_px))
        colour = (60, 230, 60) if length < 15 else (250, 210, 40) if length < 40 else (250, 80, 40)
        cv2.circle(canvas, tip, 8, colour, 2, cv2.LINE_AA)
        if length >= 2.0:
            cv2.arrowedLine(canvas, centre, tip, colour, 3, cv2.LINE_AA, tipLength=0.2)
    zone_colour = ZONE_COLOURS[result.zone]
    cv2.rectangle(canvas, (0, 0), (size_px, 40), zone_colour, -1)
    cv2.putText(
        canvas, ZONE_TEXT[result.zone], (10, 28), font, 0.8, (255, 255, 255), 2, cv2.LINE_AA
    )
    cv2.rectangle(canvas, (0, size_px - 70), (size_px, size_px), (0, 0, 0), -1)
    cv2.putText(
        canvas,
        CUE_TEXT[result.cue],
        (10, size_px - 40),
        font,
        0.9,
        zone_colour if result.cue is not Cue.NONE else (200, 200, 200),
        2,
        cv2.LINE_AA,
    )
    if result.carina_distance_m is None:
        distance = "carina: --"
    else:
        distance = f"carina {result.carina_distance_m * 1000:.1f} mm"
    if result.problem:
        distance = f"bad frame: {result.problem}"[:40]
    cv2.putText(canvas, distance, (10, size_px - 12), font, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    # confidence bar, bottom right
    x0, x1, y0, y1 = size_px - 150, size_px - 10, size_px - 26, size_px - 10
    cv2.rectangle(canvas, (x0, y0), (x1, y1), (200, 200, 200), 1)
    fill = x0 + round((x1 - x0) * float(np.clip(result.confidence, 0.0, 1.0)))
    cv2.rectangle(canvas, (x0, y0), (fill, y1), (200, 200, 200), -1)
    cv2.putText(
        canvas,
        f"conf {result.confidence:.2f}",
        (x0, y0 - 6),
        font,
        0.5,
        (255, 255, 255),
        1,
        cv2.LINE_AA,
    )
    return canvas
