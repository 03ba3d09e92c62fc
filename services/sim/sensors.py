"""The rig's sensors on top of the physics: endoscope image formation, the shape sensor and
the ground-truth record. Pure numpy, no MuJoCo, no clock: times are passed in, noise comes
from a numpy Generator the caller seeds.

- :func:`endoscope_image`: a rendered frame as the FOB's distal camera would deliver it -
  the small lens' blur, lens vignetting (cos^4 falloff) inside the round field stop of an
  endoscope (black corners), sensor noise (shot noise growing with the signal plus read
  noise, in linear light), and display gamma.
- :class:`ShapeSensor`: the fibre-optic shape sensor - 48 points resampled uniformly along
  the sensed segment (proximal -> distal), white noise per point (0.5 mm) plus a slow drift
  that grows along the fibre (a shape reconstructed by integrating strain accumulates its
  error toward the tip), at 50 Hz.
- :class:`GroundTruth`: what the simulator knows (tip-to-carina distance, zone, ET tip,
  contacts and forces); :meth:`GroundTruth.message_fields` gives the fields of
  ``bris.schemas.messages.SimTruth``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from bris.schemas.messages import Zone
from bris.services.sim.airway import AirwayLocation

# --- endoscope image ------------------------------------------------------------------------


@dataclass(frozen=True)
class EndoscopeOptics:
    """Image formation of the FOB's distal camera."""

    #: Relative illumination at the edge of the field stop (1 = none), cos^4 falloff shape.
    vignetting_edge: float = 0.45
    #: Radius of the round field stop, as a fraction of the half-diagonal (1 = no stop).
    field_stop: float = 0.84
    #: Width of the field stop's soft edge, fraction of the half-diagonal.
    field_stop_softness: float = 0.02
    #: Shot noise: standard deviation at full scale, linear light, fraction of full scale.
    shot_noise: float = 0.02
    read_noise: float = 0.006
    gamma: float = 2.2
    #: Linear-light exposure gain applied before the noise (auto-exposure of the camera).
    gain: float = 1.0
    #: Optical blur (Gaussian standard deviation, pixels) of the small distal lens.
    blur_px: float = 0.7


def vignetting_mask(height: int, width: int, optics: EndoscopeOptics) -> np.ndarray:
    """Relative illumination per pixel (H x W, 0..1): cos^4 falloff inside a round stop."""
    return _vignetting_mask(height, width, optics).copy()


@functools.lru_cache(maxsize=8)
def _vignetting_mask(height: int, width: int, optics: EndoscopeOptics) -> np.ndarray:
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    cy, cx = 0.5 * (height - 1), 0.5 * (width - 1)
    half_diagonal = math.hypot(cx, cy) or 1.0
    r = np.hypot(x - cx, y - cy) / half_diagonal  # 0 centre .. 1 corner
    stop = max(1e-6, optics.field_stop)
    # cos^4 of a field angle scaled so that the stop's edge has vignetting_edge
    edge_cos = optics.vignetting_edge**0.25
    tan_edge = math.sqrt(max(0.0, 1.0 / edge_cos**2 - 1.0))
    cos_theta = 1.0 / np.sqrt(1.0 + (r / stop * tan_edge) ** 2)
    falloff = cos_theta**4
    soft = max(1e-6, optics.field_stop_softness)
    aperture = np.clip((stop - r) / soft + 0.5, 0.0, 1.0)
    out: np.ndarray = (falloff * aperture).astype(np.float32)
    return out


def gaussian_blur(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """Separable Gaussian blur of an H x W (x C) image, edges extended."""
    radius = max(1, math.ceil(2.5 * sigma_px))
    x = np.arange(-radius, radius + 1, dtype=np.float32)
    kernel = np.exp(-0.5 * (x / sigma_px) ** 2)
    kernel /= kernel.sum()
    out = image
    for axis in (0, 1):
        pad = [(0, 0)] * image.ndim
        pad[axis] = (radius, radius)
        padded = np.pad(out, pad, mode="edge")
        size = out.shape[axis]
        out = sum(
            w * np.take(padded, np.arange(k, k + size), axis=axis) for k, w in enumerate(kernel)
        )
    result: np.ndarray = np.asarray(out)
    return result


def endoscope_image(
    rgb: np.ndarray, rng: np.random.Generator, optics: EndoscopeOptics | None = None
) -> np.ndarray:
    """The endoscope's frame (uint8 H x W x 3) from a rendered one."""
    optics = optics or EndoscopeOptics()
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an H x W x 3 image, got shape {rgb.shape}")
    lut = _decode_lut(optics.gamma, optics.gain)
    linear = lut[rgb]
    if optics.blur_px > 0.0:
        linear = gaussian_blur(linear, optics.blur_px)
    linear *= _vignetting_mask(rgb.shape[0], rgb.shape[1], optics)[..., None]
    sigma = np.sqrt(
        np.float32(optics.shot_noise**2) * np.clip(linear, 0.0, None) + optics.read_noise**2
    )
    noisy = linear + sigma * rng.standard_normal(linear.shape, dtype=np.float32)
    encoded = np.clip(noisy, 0.0, 1.0) ** np.float32(1.0 / optics.gamma)
    out: np.ndarray = (encoded * 255.0 + 0.5).astype(np.uint8)
    return out


@functools.lru_cache(maxsize=8)
def _decode_lut(gamma: float, gain: float) -> np.ndarray:
    """uint8 code value -> linear light (float32), display gamma undone, exposure gain on."""
    out: np.ndarray = ((np.arange(256, dtype=np.float32) / 255.0) ** gamma * gain).astype(
        np.float32
    )
    return out


# --- shape sensor ---------------------------------------------------------------------------


def resample_polyline(points: np.ndarray, count: int) -> np.ndarray:
    """``count`` points evenly spaced by arc length along a polyline (first to last)."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 2:
        raise ValueError(f"expected an (N >= 2) x 3 polyline, got shape {points.shape}")
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate(([0.0], np.cumsum(seg)))
    s = np.linspace(0.0, float(arc[-1]), count)
    out: np.ndarray = np.stack([np.interp(s, arc, points[:, k]) for k in range(3)], axis=1)
    return out


@dataclass(frozen=True)
class ShapeSensorParams:
    points: int = 48
    rate_hz: float = 50.0
    noise_sigma_m: float = 0.0005
    #: Drift at the distal end: stationary standard deviation and correlation time.
    drift_sigma_m: float = 0.001
    drift_time_s: float = 20.0


class ShapeSensor:
    """The fibre-optic shape sensor: noisy, drifting 48-point backbone samples at 50 Hz."""

    def __init__(self, rng: np.random.Generator, params: ShapeSensorParams | None = None) -> None:
        self.params = params or ShapeSensorParams()
        self._rng = rng
        self._drift = np.zeros(3)
        self._last_s: float | None = None
        self._next_s = 0.0

    @property
    def period_s(self) -> float:
        return 1.0 / self.params.rate_hz

    def due(self, now_s: float) -> bool:
        """Whether a sample is due at ``now_s`` (on the 50 Hz grid)."""
        return now_s + 1e-9 >= self._next_s

    @property
    def drift_m(self) -> np.ndarray:
        return self._drift.copy()

    def sample(self, backbone_m: np.ndarray, now_s: float) -> np.ndarray:
        """A measurement (``points`` x 3, proximal -> distal) of the true backbone now."""
        p = self.params
        truth = resample_polyline(backbone_m, p.points)
        dt = p.drift_time_s if self._last_s is None else max(0.0, now_s - self._last_s)
        # Ornstein-Uhlenbeck drift, exact discretisation
        decay = math.exp(-dt / p.drift_time_s)
        if self._last_s is None:
            self._drift = p.drift_sigma_m * self._rng.standard_normal(3)
        else:
            spread = p.drift_sigma_m * math.sqrt(max(0.0, 1.0 - decay**2))
            self._drift = decay * self._drift + spread * self._rng.standard_normal(3)
        self._last_s = now_s
        self._next_s = (math.floor(now_s * p.rate_hz + 1e-6) + 1) / p.rate_hz
        weight = np.linspace(0.0, 1.0, p.points)[:, None]  # grows along the fibre
        noise = p.noise_sigma_m * self._rng.standard_normal(truth.shape)
        out: np.ndarray = truth + weight * self._drift[None, :] + noise
        return out


# --- ground truth -----------------------------------------------------------------------------


@dataclass(frozen=True)
class ContactSummary:
    """Contacts of the FOB (and ET tube) with the airway walls at one instant."""

    count: int
    total_normal_n: float
    max_normal_n: float


@dataclass(frozen=True)
class GroundTruth:
    """What the simulator knows at one instant."""

    time_s: float
    tip_position_m: np.ndarray
    tip_location: AirwayLocation
    zone: Zone
    et_tip_position_m: np.ndarray
    et_location: AirwayLocation
    contacts: ContactSummary  # the FOB's, with the airway
    carina_m: np.ndarray
    et_contacts: ContactSummary | None = None  # the ET tube's, with the airway
    #: unit vector toward the centreline ahead, tip camera frame (x right, y down, z forward)
    lumen_direction_cam: np.ndarray | None = None

    @property
    def tip_carina_distance_m(self) -> float:
        return finite_carina_distance(self.tip_location, self.carina_m, self.tip_position_m)

    def message_fields(self) -> dict[str, Any]:
        """Keyword arguments for ``SimTruth`` (less its header)."""
        location = self.tip_location
        bronchus = {"right_bronchus": "right", "left_bronchus": "left"}.get(location.path)
        return {
            "tip_position_m": np.asarray(self.tip_position_m, dtype=np.float64),
            "tip_carina_distance_m": self.tip_carina_distance_m,
            "zone": self.zone,
            "et_tip_position_m": np.asarray(self.et_tip_position_m, dtype=np.float64),
            "et_tip_carina_distance_m": finite_carina_distance(
                self.et_location, self.carina_m, self.et_tip_position_m
            ),
            "contact_count": int(self.contacts.count),
            "contact_force_max_n": float(self.contacts.max_normal_n),
            "contact_force_total_n": float(self.contacts.total_normal_n),
            "in_bronchus": bronchus,
            "in_oesophagus": location.path == "oesophagus",
            "lumen_direction_cam": None
            if self.lumen_direction_cam is None
            else np.asarray(self.lumen_direction_cam, dtype=np.float64),
        }


def contact_fields(
    fob: ContactSummary,
    et: ContactSummary,
    fob_mouthpiece: ContactSummary | None = None,
    et_mouthpiece: ContactSummary | None = None,
) -> dict[str, Any]:
    """Keyword arguments for ``SimContacts`` (less its header)."""
    return {
        "fob_count": int(fob.count),
        "fob_force_max_n": float(fob.max_normal_n),
        "fob_force_total_n": float(fob.total_normal_n),
        "et_count": int(et.count),
        "et_force_max_n": float(et.max_normal_n),
        "et_force_total_n": float(et.total_normal_n),
        "fob_mouthpiece_count": int(fob_mouthpiece.count) if fob_mouthpiece else 0,
        "et_mouthpiece_count": int(et_mouthpiece.count) if et_mouthpiece else 0,
    }


def finite_carina_distance(
    location: AirwayLocation, carina_m: np.ndarray, point_m: np.ndarray
) -> float:
    """Carina distance as a message carries it (finite floats only): along the airway, or,
    in the oesophagus (which does not lead to the carina), the straight-line distance from
    the point to the carina; ``in_oesophagus`` says which."""
    if math.isfinite(location.carina_distance_m):
        return float(location.carina_distance_m)
    return float(np.linalg.norm(np.asarray(point_m) - np.asarray(carina_m)))
