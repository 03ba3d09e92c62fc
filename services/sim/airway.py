"""The airway phantom: a validated spec (JSON), built-in variants, and its geometry.

Frame (metres): origin at the upper incisors, +x anterior (out of the mouth), +y the
patient's left, +z cranial. The FOB enters along -x, turns down through the oropharynx and
descends through the glottis and trachea to the carina.

The main path is a centreline of three pieces: the oral segment (straight, along -x), the
oropharyngeal bend (an arc of ``bend_radius_m`` through ``bend_angle_deg``; a sharper,
larger angle when neck extension is limited), and one straight laryngotracheal axis
through the glottis to the carina. Branches leave it: right and left main bronchi at the
carina, the oesophagus behind the larynx. Everything ground truth needs (tip-to-carina
distance along the airway, zone, which branch) is computed here from that geometry.

Default values are adult anatomy; the comments name their ranges.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from bris.schemas.messages import ZONE_II_BELOW_M, ZONE_III_BELOW_M, Zone

if TYPE_CHECKING:
    from bris.services.sim.mesh_airway import ImportedAirway

#: Built-in spec names usable wherever a spec file is.
BUILTIN_NAMES = ("standard", "constrained")
#: Adult incisors-to-carina distance the path lengths must add up to (23–27 cm typical).
INCISORS_TO_CARINA_M = (0.21, 0.29)
#: Sampling step of the centreline, m.
CENTRELINE_STEP_M = 0.001


class AirwaySpecError(ValueError):
    """A spec that does not load; the message names the field."""


Point3 = tuple[float, float, float]
BranchName = Literal["right_bronchus", "left_bronchus", "oesophagus"]
MESH_SUFFIXES = (".stl", ".obj")


class AirwayMesh(BaseModel):
    """An external airway surface (a CT segmentation, say) with its centreline and carina.

    Points and files are in ``units``. Relative file paths are relative to the spec file
    (to the working directory for a spec built in Python). With ``align`` the whole airway
    is moved into the airway frame: the centreline's first point (where the FOB enters, at
    the incisors) to the origin, its first 10 mm along -x, the carina straight below (-z).
    See :mod:`bris.services.sim.mesh_airway` for how it is rendered and collided.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    surface_file: Path = Field(description="STL (binary or ASCII) or OBJ: the lumen's wall")
    centreline: tuple[Point3, ...] | None = Field(
        default=None, description="incisors to carina, inline; or centreline_file"
    )
    centreline_file: Path | None = Field(
        default=None, description="text, one point a line: x y z (or x,y,z); # comments"
    )
    carina: Point3 = Field(description="the carina ridge; ground truth measures to it")
    glottis: Point3 | None = Field(
        default=None, description="a point at the glottis; default: the narrowest section"
    )
    branches: dict[BranchName, tuple[Point3, ...]] = Field(
        default_factory=dict,
        description="optional centrelines of the main bronchi and oesophagus, from their start",
    )
    units: Literal["m", "mm"] = Field(default="m", description="of the files and points")
    align: bool = Field(default=True, description="move the airway into the airway frame")
    mouthpiece_exit_s_m: float | None = Field(
        default=None,
        gt=0.0,
        description="where the mouthpiece channel ends, m along the centreline; default: "
        "where the centreline has turned 80°, at most 15 mm above the glottis",
    )

    def __hash__(self) -> int:  # the dict of branches is not hashable; its items are
        return hash(
            (
                self.surface_file,
                self.centreline,
                self.centreline_file,
                self.carina,
                self.glottis,
                tuple(sorted(self.branches.items())),
                self.units,
                self.align,
                self.mouthpiece_exit_s_m,
            )
        )

    @property
    def unit_m(self) -> float:
        return 0.001 if self.units == "mm" else 1.0

    @field_validator("surface_file", "centreline_file", mode="after")
    @classmethod
    def _resolve(cls, value: Path | None, info: ValidationInfo) -> Path | None:
        if value is None:
            return None
        base = (info.context or {}).get("spec_dir")
        path = value if value.is_absolute() or base is None else Path(base) / value
        path = path.resolve()
        if not path.is_file():
            raise ValueError(f"no such file: {path}")
        if info.field_name == "surface_file" and path.suffix.lower() not in MESH_SUFFIXES:
            raise ValueError(f"{path.name}: expected an STL or OBJ file (.stl, .obj)")
        return path

    @field_validator("branches", mode="after")
    @classmethod
    def _branch_points(cls, value: dict[str, tuple[Point3, ...]]) -> dict[str, tuple[Point3, ...]]:
        for name, points in value.items():
            if len(points) < 2:
                raise ValueError(f"{name}: a centreline needs at least 2 points")
        return value

    @model_validator(mode="after")
    def _one_centreline(self) -> AirwayMesh:
        if (self.centreline is None) == (self.centreline_file is None):
            raise ValueError("give exactly one of centreline and centreline_file")
        if self.centreline is not None and len(self.centreline) < 3:
            raise ValueError("centreline: at least 3 points, incisors to carina")
        return self


class AirwaySpec(BaseModel):
    """Parametric adult airway. Lengths in metres, angles in degrees."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    name: str = Field(description="a label", default="standard", min_length=1, max_length=64)
    variant: Literal["standard", "constrained"] = Field(
        default="standard",
        description="which built-in it derives from (Cormack–Lehane I / difficult)",
    )
    sex: Literal["male", "female"] = Field(
        default="male", description="recorded with the data (lengths are set by the fields)"
    )
    # mouth and oral cavity
    mouth_opening_m: float = Field(default=0.045, ge=0.02, le=0.06, description="inter-incisor")
    oral_length_m: float = Field(
        description="incisors to the oropharyngeal bend, along the oral axis",
        default=0.055,
        ge=0.04,
        le=0.09,
    )
    oral_radius_m: float = Field(
        description="half-width of the oral cavity (height: half the mouth opening)",
        default=0.018,
        ge=0.008,
        le=0.03,
    )
    tongue_intrusion_m: float = Field(
        default=0.0, ge=0.0, le=0.02, description="tongue base pushed up into the view"
    )
    # oropharynx
    bend_radius_m: float = Field(
        description="radius of the oropharyngeal bend (tighter with limited neck extension)",
        default=0.030,
        ge=0.015,
        le=0.06,
    )
    bend_angle_deg: float = Field(
        default=95.0, ge=70.0, le=130.0, description="oral axis → laryngeal axis"
    )
    pharynx_radius_m: float = Field(
        description="radius of the oro- and hypopharynx", default=0.016, ge=0.008, le=0.025
    )
    pharynx_length_m: float = Field(default=0.025, ge=0.01, le=0.05, description="to glottis")
    # larynx
    epiglottis_length_m: float = Field(
        description="free flap above the laryngeal inlet", default=0.030, ge=0.015, le=0.045
    )
    epiglottis_tilt_deg: float = Field(
        default=35.0, ge=0.0, le=80.0, description="into the lumen; a floppy one hides the cords"
    )
    rima_length_m: float = Field(default=0.020, ge=0.017, le=0.023, description="antero-post.")
    rima_width_m: float = Field(default=0.010, ge=0.005, le=0.014, description="posterior")
    subglottis_length_m: float = Field(
        description="glottis to the first tracheal ring", default=0.015, ge=0.01, le=0.025
    )
    # trachea
    trachea_length_m: float = Field(description="adult 10–13 cm", default=0.110, ge=0.10, le=0.13)
    trachea_diameter_m: float = Field(
        description="adult 15–20 mm (female smaller)", default=0.018, ge=0.013, le=0.022
    )
    cartilage_rings: int = Field(
        description="C-shaped, open posteriorly (drawn, not felt)", default=18, ge=14, le=22
    )
    # carina and main bronchi
    right_bronchus_angle_deg: float = Field(
        description="off the tracheal axis (right + left: the subcarinal angle, 60–80°)",
        default=25.0,
        ge=15.0,
        le=35.0,
    )
    left_bronchus_angle_deg: float = Field(
        description="off the tracheal axis", default=45.0, ge=35.0, le=55.0
    )
    right_bronchus_diameter_m: float = Field(
        description="wider than the left", default=0.015, ge=0.010, le=0.018
    )
    left_bronchus_diameter_m: float = Field(
        description="narrower than the right", default=0.012, ge=0.008, le=0.015
    )
    right_bronchus_length_m: float = Field(
        description="carina to the upper-lobe take-off", default=0.025, ge=0.015, le=0.035
    )
    left_bronchus_length_m: float = Field(
        description="carina to the lobar division", default=0.050, ge=0.035, le=0.060
    )
    # oesophagus, behind the larynx
    oesophagus_diameter_m: float = Field(
        default=0.016,
        ge=0.010,
        le=0.022,
        description="behind the larynx: a misplacement is possible",
    )
    oesophagus_length_m: float = Field(default=0.080, ge=0.04, le=0.15, description="modelled")
    wall_thickness_m: float = Field(default=0.003, ge=0.001, le=0.006, description="party wall")
    # seeded anatomical variation (fraction of each range's half-width, 0 = none)
    variation: float = Field(
        description="seeded anatomical variation: a fraction of each range's half-width",
        default=0.0,
        ge=0.0,
        le=1.0,
    )
    seed: int | None = Field(default=None, description="seed of the variation (none: no variation)")
    # an external surface instead of the parametric lumen (the anatomy fields above are then
    # unused but for subglottis_length_m and cartilage_rings)
    mesh: AirwayMesh | None = Field(default=None, description="external surface (STL/OBJ)")

    @model_validator(mode="after")
    def _plausible(self) -> AirwaySpec:
        if self.right_bronchus_diameter_m <= self.left_bronchus_diameter_m:
            raise ValueError("right_bronchus_diameter_m must exceed the left (the right is wider)")
        subcarinal = self.right_bronchus_angle_deg + self.left_bronchus_angle_deg
        if not 60.0 <= subcarinal <= 80.0:
            raise ValueError(f"subcarinal angle {subcarinal:.0f}° outside 60–80° (right + left)")
        if self.rima_width_m >= self.trachea_diameter_m:
            raise ValueError("rima_width_m must be smaller than trachea_diameter_m")
        if not INCISORS_TO_CARINA_M[0] <= self.incisors_to_carina_m <= INCISORS_TO_CARINA_M[1]:
            low, high = INCISORS_TO_CARINA_M
            raise ValueError(
                f"incisors to carina {self.incisors_to_carina_m * 100:.1f} cm is outside "
                f"{low * 100:.0f}–{high * 100:.0f} cm: check the lengths"
            )
        return self

    @property
    def subcarinal_angle_deg(self) -> float:
        return self.right_bronchus_angle_deg + self.left_bronchus_angle_deg

    @property
    def incisors_to_carina_m(self) -> float:
        bend = self.bend_radius_m * math.radians(self.bend_angle_deg)
        return (
            self.oral_length_m
            + bend
            + self.pharynx_length_m
            + self.subglottis_length_m
            + self.trachea_length_m
        )


def builtin_spec(name: str) -> AirwaySpec:
    if name == "standard":
        # Cormack–Lehane grade I: wide mouth, gentle bend, epiglottis clear of the cords.
        return AirwaySpec(name="standard")
    if name == "constrained":
        # Mouth opening 2.5–3 cm, limited neck extension (sharper, tighter oropharyngeal
        # bend), tongue displaced into the view, an epiglottis leaning over the inlet.
        return AirwaySpec(
            name="constrained",
            variant="constrained",
            mouth_opening_m=0.027,
            oral_radius_m=0.013,
            tongue_intrusion_m=0.008,
            # Sharper than standard (0.030 m, 95°); at 0.022 m / 115° the simulated FOB's
            # stiff shaft buckles in the pharynx before its tip reaches Zone II.
            bend_radius_m=0.025,
            bend_angle_deg=108.0,
            pharynx_radius_m=0.012,
            epiglottis_tilt_deg=60.0,
        )
    raise AirwaySpecError(f"no built-in airway {name!r}; built-ins are {', '.join(BUILTIN_NAMES)}")


def load_spec(name_or_path: str | Path) -> AirwaySpec:
    """A built-in name, or a JSON spec file (fields as :class:`AirwaySpec`)."""
    if str(name_or_path) in BUILTIN_NAMES:
        spec = builtin_spec(str(name_or_path))
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise AirwaySpecError(
                f"airway {name_or_path!r} is neither a built-in ({', '.join(BUILTIN_NAMES)}) "
                "nor a spec file"
            )
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise AirwaySpecError(f"{path}: not JSON: {exc}") from None
        try:
            spec = AirwaySpec.model_validate(data, context={"spec_dir": path.parent})
        except ValidationError as exc:
            problems = "; ".join(
                f"{'.'.join(str(p) for p in e['loc']) or '(spec)'}: {e['msg']}"
                for e in exc.errors()
            )
            raise AirwaySpecError(f"{path}: {problems}") from None
        if spec.mesh is not None:
            from bris.services.sim.mesh_airway import check_mesh

            check_mesh(spec.mesh, where=str(path))  # an unreadable mesh fails here, not later
    return varied(spec) if spec.variation > 0 and spec.seed is not None else spec


def varied(spec: AirwaySpec) -> AirwaySpec:
    """The spec with each length/angle drawn around its value, within its allowed range."""
    rng = np.random.default_rng(spec.seed)
    updates: dict[str, float] = {}
    for name, info in AirwaySpec.model_fields.items():
        value = getattr(spec, name)
        if not isinstance(value, float) or name == "variation":
            continue
        low, high = _bounds(info.metadata)
        if low is None or high is None:
            continue
        half = 0.5 * (high - low) * spec.variation
        updates[name] = float(np.clip(value + rng.uniform(-half, half), low, high))
    # Keep the relations the validator checks: fall back to the nominal values if broken.
    candidate = spec.model_dump() | updates | {"variation": 0.0}
    for _ in range(2):
        try:
            return AirwaySpec.model_validate(candidate)
        except ValidationError:
            for pair in (("right_bronchus_angle_deg", "left_bronchus_angle_deg"),):
                for key in pair:
                    candidate[key] = getattr(spec, key)
            candidate["right_bronchus_diameter_m"] = spec.right_bronchus_diameter_m
            candidate["left_bronchus_diameter_m"] = spec.left_bronchus_diameter_m
    return spec.model_copy(update={"variation": 0.0})


def _bounds(metadata: list[object]) -> tuple[float | None, float | None]:
    low = high = None
    for item in metadata:
        low = getattr(item, "ge", low)
        high = getattr(item, "le", high)
    return low, high


# --- geometry -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Branch:
    """A straight tube: start point, unit direction, length and radius (m)."""

    name: Literal["right_bronchus", "left_bronchus", "oesophagus"]
    start_m: np.ndarray
    direction: np.ndarray
    length_m: float
    radius_m: float

    def point(self, t_m: float) -> np.ndarray:
        return self.start_m + t_m * self.direction


@dataclass(frozen=True)
class AirwayGeometry:
    spec: AirwaySpec
    centreline_m: np.ndarray  # (N, 3), incisors → carina
    arclength_m: np.ndarray  # (N,)
    radius_m: np.ndarray  # (N,) lumen radius along the centreline
    axis: np.ndarray  # unit direction of the laryngotracheal axis (downwards)
    posterior: np.ndarray  # unit vector toward the back, perpendicular to the axis
    glottis_s_m: float
    trachea_start_s_m: float
    carina_s_m: float
    branches: tuple[Branch, ...]
    #: An imported surface (``spec.mesh``): the mesh and the tubes measured from it.
    imported: ImportedAirway | None = None

    @property
    def carina_m(self) -> np.ndarray:
        point: np.ndarray = self.centreline_m[-1]
        return point

    def point_at(self, s_m: float) -> np.ndarray:
        """The centreline point at arc length ``s_m`` (clamped to the path)."""
        s = float(np.clip(s_m, 0.0, self.carina_s_m))
        return np.array([np.interp(s, self.arclength_m, self.centreline_m[:, k]) for k in range(3)])

    def branch(self, name: str) -> Branch:
        for b in self.branches:
            if b.name == name:
                return b
        have = ", ".join(b.name for b in self.branches) or "none"
        raise KeyError(f"this airway has no {name} (it has: {have})")

    def has_branch(self, name: str) -> bool:
        return any(b.name == name for b in self.branches)

    @functools.cached_property
    def _branch_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The branches' starts, directions (B, 3) and lengths (B,), for :meth:`locate`."""
        if not self.branches:
            empty = np.zeros((0, 3))
            return empty, empty.copy(), np.zeros(0)
        return (
            np.array([b.start_m for b in self.branches], dtype=np.float64),
            np.array([b.direction for b in self.branches], dtype=np.float64),
            np.array([b.length_m for b in self.branches], dtype=np.float64),
        )

    def locate(self, point_m: np.ndarray) -> AirwayLocation:
        """Where a point is: the nearest path (main or a branch) and distances along it."""
        point = np.asarray(point_m, dtype=np.float64)
        # Squared distances, one square root: this runs several times a control step.
        diff = self.centreline_m - point
        squares = np.einsum("ij,ij->i", diff, diff)
        index = int(np.argmin(squares))
        best = AirwayLocation(
            path="main",
            s_m=float(self.arclength_m[index]),
            off_axis_m=math.sqrt(float(squares[index])),
            carina_distance_m=float(self.carina_s_m - self.arclength_m[index]),
        )
        starts, directions, lengths = self._branch_arrays
        if not len(lengths):
            return best
        rel = point - starts
        along = np.clip(np.einsum("ij,ij->i", rel, directions), 0.0, lengths)
        away = rel - along[:, None] * directions
        offs = np.sqrt(np.einsum("ij,ij->i", away, away))
        for k, branch in enumerate(self.branches):
            t, off = float(along[k]), float(offs[k])
            if t > 0.0 and off < best.off_axis_m:
                # Past the carina in a bronchus; the oesophagus never leads to it.
                distance = math.inf if branch.name == "oesophagus" else -t
                best = AirwayLocation(branch.name, t, off, distance)
        return best


@dataclass(frozen=True)
class AirwayLocation:
    path: Literal["main", "right_bronchus", "left_bronchus", "oesophagus"]
    s_m: float  # along that path from its start
    off_axis_m: float
    #: Along the airway to the carina; negative past it (in a bronchus); inf in the oesophagus.
    carina_distance_m: float


@dataclass(frozen=True)
class ZoneThresholds:
    """Zone boundaries by tip-to-carina distance (DESIGN.md; the paper's three zones)."""

    zone3_below_m: float = ZONE_III_BELOW_M  # or in a main bronchus
    zone2_below_m: float = ZONE_II_BELOW_M  # the mid-tracheal placement window

    def classify(self, location: AirwayLocation, trachea_start_carina_m: float) -> Zone:
        if location.path in ("right_bronchus", "left_bronchus"):
            return Zone.III
        if location.path == "oesophagus":
            return Zone.UNKNOWN
        distance = location.carina_distance_m
        if distance < self.zone3_below_m:
            return Zone.III
        if distance < min(self.zone2_below_m, trachea_start_carina_m):
            return Zone.II
        return Zone.I


def build_geometry(spec: AirwaySpec) -> AirwayGeometry:
    if spec.mesh is not None:
        from bris.services.sim.mesh_airway import build_imported_geometry

        return build_imported_geometry(spec)
    step = CENTRELINE_STEP_M
    inward = np.array([-1.0, 0.0, 0.0])  # along the oral axis, into the mouth
    down = np.array([0.0, 0.0, -1.0])
    points: list[np.ndarray] = []
    radii: list[float] = []
    # 1. oral segment
    for s in np.arange(0.0, spec.oral_length_m, step):
        points.append(s * inward)
        radii.append(min(spec.oral_radius_m, 0.5 * spec.mouth_opening_m))
    # 2. oropharyngeal bend, turning from -x toward -z (past it when the angle > 90°)
    start = spec.oral_length_m * inward
    centre = start + spec.bend_radius_m * down
    angle = math.radians(spec.bend_angle_deg)
    arc_steps = max(2, math.ceil(spec.bend_radius_m * angle / step))
    for k in range(arc_steps):
        phi = angle * k / arc_steps
        radial = -down * math.cos(phi) + inward * math.sin(phi)  # from centre to the path
        points.append(centre + spec.bend_radius_m * radial)
        radii.append(spec.pharynx_radius_m)
    axis = down * math.sin(angle) + inward * math.cos(angle)  # tangent at the arc's end
    axis /= np.linalg.norm(axis)
    bend_end = centre + spec.bend_radius_m * (-down * math.cos(angle) + inward * math.sin(angle))
    # 3. pharynx → glottis → subglottis → trachea → carina, one straight axis
    straight = spec.pharynx_length_m + spec.subglottis_length_m + spec.trachea_length_m
    for s in np.arange(0.0, straight + 0.5 * step, step):
        points.append(bend_end + min(s, straight) * axis)
        if s < spec.pharynx_length_m:
            radii.append(spec.pharynx_radius_m)
        else:
            radii.append(0.5 * spec.trachea_diameter_m)
    centreline = np.array(points)
    arclength = np.concatenate(
        ([0.0], np.cumsum(np.linalg.norm(np.diff(centreline, axis=0), axis=1)))
    )
    bend_len = spec.oral_length_m + spec.bend_radius_m * angle
    glottis_s = bend_len + spec.pharynx_length_m
    trachea_start_s = glottis_s + spec.subglottis_length_m
    carina_s = float(arclength[-1])
    posterior = np.cross(axis, np.array([0.0, 1.0, 0.0]))  # axis × left = posterior
    posterior /= np.linalg.norm(posterior)
    if posterior @ inward < 0:
        posterior = -posterior
    carina = centreline[-1]
    right_dir = _rotate_toward(axis, np.array([0.0, -1.0, 0.0]), spec.right_bronchus_angle_deg)
    left_dir = _rotate_toward(axis, np.array([0.0, 1.0, 0.0]), spec.left_bronchus_angle_deg)
    glottis = bend_end + spec.pharynx_length_m * axis
    oesophagus_offset = (
        0.5 * spec.trachea_diameter_m + spec.wall_thickness_m + 0.5 * spec.oesophagus_diameter_m
    )
    branches = (
        Branch(
            "right_bronchus",
            carina,
            right_dir,
            spec.right_bronchus_length_m,
            0.5 * spec.right_bronchus_diameter_m,
        ),
        Branch(
            "left_bronchus",
            carina,
            left_dir,
            spec.left_bronchus_length_m,
            0.5 * spec.left_bronchus_diameter_m,
        ),
        Branch(
            "oesophagus",
            glottis + oesophagus_offset * posterior,
            axis,
            spec.oesophagus_length_m,
            0.5 * spec.oesophagus_diameter_m,
        ),
    )
    return AirwayGeometry(
        spec=spec,
        centreline_m=centreline,
        arclength_m=arclength,
        radius_m=np.array(radii),
        axis=axis,
        posterior=posterior,
        glottis_s_m=glottis_s,
        trachea_start_s_m=trachea_start_s,
        carina_s_m=carina_s,
        branches=branches,
    )


def _rotate_toward(axis: np.ndarray, toward: np.ndarray, angle_deg: float) -> np.ndarray:
    """``axis`` tilted by ``angle_deg`` toward ``toward`` (made perpendicular to it)."""
    side = toward - (toward @ axis) * axis
    side /= np.linalg.norm(side)
    a = math.radians(angle_deg)
    out: np.ndarray = math.cos(a) * axis + math.sin(a) * side
    return out
