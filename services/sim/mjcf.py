"""The rig as MJCF: the airway phantom's walls, the mouthpiece and the tendon-driven FOB.

Pure: an :class:`~bris.services.sim.airway.AirwayGeometry` and parameters in, an MJCF XML
string plus its in-memory assets (texture PNGs) out. No MuJoCo import; :mod:`world` compiles.

Airway (frame of :mod:`airway`: origin at the upper incisors, +x anterior, +y the patient's
left, +z cranial; the patient lies supine, so gravity is -x):

- The lumen is a union of tubes (:class:`Lumen`), each a centreline with an elliptical
  cross-section that may sit off the airway centreline: the upper airway (mouth, the
  oropharyngeal bend, the pharynx widening into the hypopharynx), larynx + trachea, the two
  main bronchi and the oesophagus. Where tubes overlap, the wall pieces of each that lie
  inside another are dropped, so the union is one closed lumen; every tube end is inside
  another tube or closed by a cap.
- Collision walls are static boxes tangent to the walls, 4 mm thick, about 7 mm around, in
  rings every 9 mm round the bend and 12-15 mm along the straight tubes, grouped into
  world-fixed bodies by 2 cm cells (the broadphase then prunes by cell). The hypopharynx
  floor is a cap with two holes, the laryngeal inlet anterior and the oesophageal inlet
  posterior, so an oesophageal misplacement is possible. The glottis is a diaphragm with the
  rima glottidis (apex anterior, ``rima_length_m`` x ``rima_width_m``) cut out (a wall thick,
  so the carriage's push cannot drive the FOB through it), bounded by two
  vocal-cord capsules, arytenoids at its posterior corners; the epiglottis is a flap leaning
  back over the inlet by ``epiglottis_tilt_deg``; the tongue base bulges into the bend by
  ``tongue_intrusion_m`` (plus a mild natural bulge). Contacts: solref 4 ms, solimp 0.95-0.99
  (about 4 kN/m on a link: soft tissue), friction 0.15 (wet mucosa).
- Each bronchus' medial wall runs through the carina point of the geometry along the
  bronchus direction, so the ridge is where ground truth puts distance 0; at the ridge each
  bronchus fills its half of the trachea (an oval) and widens to its own radius over 12 mm;
  it continues 30 mm past its spec length (narrowing) before the model closes it. Dead ends
  (bronchi, oesophagus) are capped ``END_CAP_THICKNESS_M`` thick where nothing lies behind.
- What the cameras see is a separate smooth mesh of the inner surface (no collision) with a
  procedural mucosa texture (mottling, vessels); tracheal cartilage rings are C-shaped
  ridges of 0.5 mm on that mesh, open over the posterior membranous wall, and pale bands in
  its texture. Collision walls are smooth, so the FOB does not catch on the rings. Each
  visual mesh is split into the patient's left half (geom group 2) and the rest (group 1):
  hiding group 2 gives the cut-away from the left.

Mouthpiece: the rig's camera-augmented mouthpiece (Macintosh-blade shaped) guides the FOB
and the ET tube. Modelled as an ET-sized channel (6.5 mm inner radius) along the airway
centreline from 25 mm outside the incisors round the oropharyngeal bend, its exit aimed down
the laryngeal axis (moved toward the palate where the tongue would press into it). Its
collision is four plates round the bend only (along the straight oral axis the FOB runs
straight anyway), frictionless (a lubricated PTFE-like lining: condim 1, which also keeps
the contact solver small); the mouthpiece camera sits at its exit. Outside the mouth the
same bore goes on straight as the rig's anti-buckling guide to the carriage
(``GUIDE_OUTER_X_M``): unguided, the carriage's push buckled the free span out of the mouth.

FOB (OD 6 mm, ID 4 mm, ``I = pi (OD^4 - ID^4)/64 = 5.11e-11 m^4``): a chain of capsules with
two hinges per link, as in CathSim, of ``simulated_length_m`` (0.35 m: what is inside and
just outside the airway): a rigid distal tip (15 mm, the camera housing), the articulation
section (45 mm in 5 links of 9 mm, Pebax 3533, E = 25 MPa, EI = 1.28e-3 N m^2) and the shaft
(Pebax 7233, E = 550 MPa, EI = 2.81e-2 N m^2; 14 links of 12 mm, and 4 links of 30 mm for the
proximal part that only ever lies outside the mouth or in the straight oral cavity). Each
hinge joins two links and carries half of each one's compliance,
``1/k = (l_a/2)/(E_a I) + (l_b/2)/(E_b I)``: k = 0.142 N m/rad in the articulation, 2.31 in
the shaft, 0.94 between 30 mm links. Damping is stiffness-proportional,
``b = damping_time_s * k`` (20 ms): the chain is quasi-static and the 2 ms step is stable with
the implicit-in-damping integrator; a 5e-6 kg m^2 hinge armature floors the link inertia.
Mass 30 g/m (tube, camera cable, fibres, tendons), 1 g tip.

Four tendons, index 0..3 = up, right, down, left in the tip camera image, are spatial
tendons through sites ``tendon_offset_m`` (2.5 mm) off the axis at the middle of every
articulation link, from the sheath end (where the Bowden sheath ends and the shaft carries
the compression) to the anchor at the tip/articulation junction. Each servo is modelled
inside MuJoCo as a slide joint on the last shaft link, 15 mm behind the sheath end (the cable
end it winds in): armature = servo output inertia / r^2 (75 kg at r = 6 mm), damping and
Coulomb friction the gearbox's over r (278 N s/m, 8.3 N), a motor actuator gives
``Kt I / r`` = 217 N per ampere. The cable runs from that slider through the sites with a
length limit (direct stiffness 8 kN/m: 0.3 mm steel cable and sheath): taut it pulls - a
unilateral constraint, so it can never push - and the limit sits ``tendon_slack_m`` (1 mm,
per cable +-30 % in :mod:`world`) beyond the straight length: the slack dead band. Friction
along the cable (sheath and eyelets) acts where the cable slides, on the slider: a constant
plus a capstan share of the tension, updated every step in :mod:`world` - the hysteresis.

ET tube (ID 8 mm, OD 11 mm): rides coaxially over the FOB on its own lead screw; its tip is
the FOB centreline point at the ET axis' arc length (computed in :mod:`world`), drawn as
translucent tube segments on mocap bodies. Simplification: it takes no part in the physics and
does not stiffen the FOB (the FOB is its guide); its overlap with the walls is measured on
demand and reported as contacts with a soft-wall force (``SimWorld.et_contacts``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from bris.services.sim.airway import AirwayGeometry

# --- parameters ---------------------------------------------------------------------------


@dataclass(frozen=True)
class FobParams:
    """The bronchoscope, its tendons and the ET tube. SI units."""

    outer_diameter_m: float = 0.006
    inner_diameter_m: float = 0.004
    tip_length_m: float = 0.015  # section 1, rigid (Pebax 7233), camera housing
    articulation_length_m: float = 0.045  # section 2, compliant (Pebax 3533)
    articulation_links: int = 5
    shaft_link_m: float = 0.0125  # sections 3-4, rigid (Pebax 7233)
    #: The proximal shaft only ever lies outside the mouth or in the straight oral cavity:
    #: it is simulated with longer links (this length, this many).
    proximal_link_m: float = 0.030
    proximal_links: int = 4
    simulated_length_m: float = 0.35
    articulation_modulus_pa: float = 25e6  # Pebax 3533: 20-30 MPa
    shaft_modulus_pa: float = 550e6  # Pebax 7233: 500-600 MPa
    #: Pebax tube (1.6e-5 m^2 x 1010 kg/m^3) plus camera cable, fibres and tendons.
    linear_density_kg_m: float = 0.030
    tip_mass_kg: float = 0.001
    #: Stiffness-proportional damping, b = damping_time_s * k (quasi-static chain).
    damping_time_s: float = 0.02
    #: Hinge armature, kg m^2: a floor on each hinge's inertia for the 2 ms step.
    hinge_armature_kg_m2: float = 5e-6
    tendon_offset_m: float = 0.0025
    tendon_slack_m: float = 0.0010
    #: Eyelet friction of each tendon along the articulation section, N: lumped with the
    #: sheath friction on the cable end (see ServoParams), where the cable slides.
    tendon_frictionloss_n: float = 0.3
    #: Cable and Bowden sheath as a spring: 0.3 mm steel over about 1.6 m, N/m.
    cable_stiffness_n_m: float = 8000.0
    wall_friction: float = 0.15  # wet mucosa on Pebax
    #: Where the tip sits with the insertion axis at 0: outside the incisors, on the oral axis.
    home_tip_x_m: float = 0.010
    insertion_range_m: tuple[float, float] = (-0.01, 0.33)
    #: Lead screw + NEMA 17 reflected to the carriage (rotor 5.7e-6 kg m^2, 8 mm lead), kg.
    carriage_armature_kg: float = 3.5
    carriage_stiffness_n_m: float = 20000.0  # a stepper holds its step: stiff
    carriage_force_limit_n: float = 60.0
    et_inner_diameter_m: float = 0.008
    et_outer_diameter_m: float = 0.011
    et_segments: int = 14
    et_segment_length_m: float = 0.018
    #: The soft wall against the (kinematic) ET tube: force per metre of overlap, N/m, as the
    #: walls' contact softness gives a FOB link (solref 4 ms: about 4 kN/m).
    et_wall_stiffness_n_m: float = 4000.0

    @property
    def radius_m(self) -> float:
        return 0.5 * self.outer_diameter_m

    @property
    def shaft_length_m(self) -> float:
        return self.simulated_length_m - self.tip_length_m - self.articulation_length_m

    @property
    def shaft_links(self) -> int:
        distal = self.shaft_length_m - self.proximal_link_m * self.proximal_links
        return self.proximal_links + max(2, round(distal / self.shaft_link_m))

    @property
    def articulation_link_m(self) -> float:
        return self.articulation_length_m / self.articulation_links

    @property
    def second_moment_m4(self) -> float:
        return second_moment_of_area(self.outer_diameter_m, self.inner_diameter_m)

    def link_lengths_m(self) -> list[float]:
        """Proximal to distal: shaft links, articulation links, the tip."""
        proximal = [self.proximal_link_m] * self.proximal_links
        count = self.shaft_links - self.proximal_links
        distal = self.shaft_length_m - self.proximal_link_m * self.proximal_links
        shaft = proximal + [distal / count] * count
        return shaft + [self.articulation_link_m] * self.articulation_links + [self.tip_length_m]

    def link_moduli_pa(self) -> list[float]:
        return (
            [self.shaft_modulus_pa] * self.shaft_links
            + [self.articulation_modulus_pa] * self.articulation_links
            + [self.shaft_modulus_pa]
        )

    def hinge_stiffness_n_m_rad(self) -> list[float]:
        """Stiffness of the hinge at the proximal end of links 1..n (link 0 is the base)."""
        lengths, moduli = self.link_lengths_m(), self.link_moduli_pa()
        out = []
        for a in range(len(lengths) - 1):
            b = a + 1
            out.append(
                joint_stiffness(
                    (lengths[a], moduli[a]), (lengths[b], moduli[b]), self.second_moment_m4
                )
            )
        return out


@dataclass(frozen=True)
class ServoParams:
    """DYNAMIXEL XM430-W210-T at 12 V driving one tendon through a pulley.

    ROBOTIS e-Manual: stall torque 3.0 N m at 12 V and 2.3 A, no-load speed 77 rev/min,
    gear ratio 212.6:1. The torque constant used is the stall point's ratio, 3.0/2.3 =
    1.30 N m/A (the 1.7 N m/A sometimes quoted does not match that point); winding resistance
    12 V / 2.3 A and back-EMF constant 12 V / 8.06 rad/s follow from the same data.
    """

    torque_constant_n_m_a: float = 3.0 / 2.3
    supply_voltage_v: float = 12.0
    stall_current_a: float = 2.3
    no_load_speed_rad_s: float = 77.0 * 2.0 * math.pi / 60.0
    current_limit_a: float = 1193 * 0.00269
    #: Output-side inertia: a 16 mm coreless rotor (~0.6 g cm^2) times 212.6^2.
    output_inertia_kg_m2: float = 2.7e-3
    viscous_damping_n_m_s: float = 0.01
    coulomb_friction_n_m: float = 0.05
    pulley_radius_m: float = 0.006
    #: Bowden sheath friction, a fraction of the cable tension (capstan), and a constant, N.
    sheath_friction_ratio: float = 0.15
    sheath_friction_n: float = 0.5
    #: Cable travel of the slider: wound in (negative slide) and paid out, m.
    cable_travel_m: tuple[float, float] = (-0.03, 0.01)

    @property
    def winding_resistance_ohm(self) -> float:
        return self.supply_voltage_v / self.stall_current_a

    @property
    def back_emf_v_s_rad(self) -> float:
        return self.supply_voltage_v / self.no_load_speed_rad_s


def second_moment_of_area(outer_diameter_m: float, inner_diameter_m: float) -> float:
    """``I = pi (OD^4 - ID^4) / 64`` of a tube, m^4."""
    return math.pi * (outer_diameter_m**4 - inner_diameter_m**4) / 64.0


def joint_stiffness(
    link_a: tuple[float, float], link_b: tuple[float, float], second_moment_m4: float
) -> float:
    """Bending stiffness (N m/rad) of the hinge between two links given as (length, modulus):
    half of each link's compliance in series, ``k = E I / l`` for equal links."""
    compliance = sum(
        0.5 * length / (modulus * second_moment_m4) for length, modulus in (link_a, link_b)
    )
    return 1.0 / compliance


# --- the airway lumen as tubes --------------------------------------------------------------

#: Collision rings along each tube: closer round the oropharyngeal bend than along the
#: straight trachea, bronchi and oesophagus (fewer boxes near each link, faster contact).
RING_SPACING_M = {
    "upper": 0.009,
    "trachea": 0.012,
    "right_bronchus": 0.012,
    "left_bronchus": 0.012,
    "oesophagus": 0.015,
}
BOX_WIDTH_M = 0.007
#: The FOB tip camera's vertical field of view (square image: horizontal too); endoscopes
#: see 90–120°.
TIP_CAMERA_FOVY_DEG = 100.0
WALL_THICKNESS_M = 0.004
CAP_TILE_M = 0.004
VISUAL_COLUMNS = 64
VISUAL_SEAM_M = 0.0025
#: A wall piece of one tube is dropped when it lies this deep inside another tube's lumen.
INSIDE_MARGIN_M = 0.0008
RIDGE_HEIGHT_M = 0.0005
RIDGE_SIGMA_M = 0.0009
CORD_RADIUS_M = 0.0012


@dataclass(frozen=True)
class Lumen:
    """One tube of the lumen: centre samples with a frame and an elliptical cross-section.

    A wall point at angle ``phi`` is ``centre + semi_p cos(phi) axis_p + semi_l sin(phi)
    axis_l`` (phi = 0 posterior, pi/2 left, pi anterior), moved inward by the inset.
    """

    name: str
    s_m: np.ndarray  # (K,) arc length along this tube's centre
    centre_m: np.ndarray  # (K, 3)
    tangent: np.ndarray  # (K, 3)
    axis_p: np.ndarray  # (K, 3) toward posterior
    axis_l: np.ndarray  # (K, 3) toward the patient's left
    semi_p_m: np.ndarray  # (K,)
    semi_l_m: np.ndarray  # (K,)
    cap_start: bool = False
    cap_end: bool = False
    tongue_m: np.ndarray | None = None  # (K,) inward bulge of the anterior wall (phi = pi)
    ring_s_m: tuple[float, ...] = ()  # cartilage ring positions (this tube's s), visual
    texture: str = "mucosa"

    def inset_m(self, k: np.ndarray, phi: np.ndarray, visual: bool) -> np.ndarray:
        out = np.zeros(np.broadcast(k, phi).shape)
        if self.tongue_m is not None:
            anterior = np.cos(0.5 * (phi - math.pi)) ** 6  # 1 at phi = pi, 0 posterior
            out = out + self.tongue_m[k] * anterior
        if visual and self.ring_s_m:
            s = self.s_m[k]
            ridge = np.zeros_like(out)
            for ring in self.ring_s_m:
                ridge = np.maximum(ridge, np.exp(-0.5 * ((s - ring) / RIDGE_SIGMA_M) ** 2))
            out = out + RIDGE_HEIGHT_M * ridge * cartilage_weight(phi)
        return out

    def surface(
        self, k: np.ndarray, phi: np.ndarray, visual: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """Wall points and their outward unit normals, shape broadcast(k, phi) + (3,)."""
        k, phi = np.broadcast_arrays(np.asarray(k), np.asarray(phi, dtype=np.float64))
        a, b = self.semi_p_m[k][..., None], self.semi_l_m[k][..., None]
        cos, sin = np.cos(phi)[..., None], np.sin(phi)[..., None]
        p, lat = self.axis_p[k], self.axis_l[k]
        normal = (cos / a) * p + (sin / b) * lat
        normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
        point = self.centre_m[k] + a * cos * p + b * sin * lat
        point = point - self.inset_m(k, phi, visual)[..., None] * normal
        return point, normal

    def depth_inside_m(self, points: np.ndarray) -> np.ndarray:
        """How deep each point lies inside this lumen (m, approximately); -inf outside its
        length, negative outside its wall."""
        return self._local(points)[0]

    def _local(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        points = np.atleast_2d(points)
        depth = np.full(len(points), -np.inf)
        index = np.zeros(len(points), dtype=np.int64)
        u_all = np.zeros(len(points))
        v_all = np.zeros(len(points))
        step = float(np.median(np.diff(self.s_m))) if len(self.s_m) > 1 else 1e-3
        for start in range(0, len(points), 2048):
            chunk = points[start : start + 2048]
            d2 = ((chunk[:, None, :] - self.centre_m[None, :, :]) ** 2).sum(-1)
            k = np.argmin(d2, axis=1)
            rel = chunk - self.centre_m[k]
            along = (rel * self.tangent[k]).sum(-1)
            beyond = ((k == 0) & (along < -0.5 * step)) | (
                (k == len(self.s_m) - 1) & (along > 0.5 * step)
            )
            u = (rel * self.axis_p[k]).sum(-1) / self.semi_p_m[k]
            v = (rel * self.axis_l[k]).sum(-1) / self.semi_l_m[k]
            d = (1.0 - np.hypot(u, v)) * np.minimum(self.semi_p_m[k], self.semi_l_m[k])
            sl = slice(start, start + len(chunk))
            depth[sl] = np.where(beyond, -np.inf, d)
            index[sl], u_all[sl], v_all[sl] = k, u, v
        return depth, index, u_all, v_all


def cartilage_weight(phi: np.ndarray) -> np.ndarray:
    """1 where the C-shaped cartilage rings are, 0 over the posterior membranous wall."""
    wrapped = np.abs(np.angle(np.exp(1j * np.asarray(phi))))  # 0 posterior .. pi anterior
    return np.clip((wrapped - math.radians(35.0)) / math.radians(25.0), 0.0, 1.0)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    out: np.ndarray = x * x * (3.0 - 2.0 * x)
    return out


@dataclass(frozen=True)
class Rima:
    """The rima glottidis in the glottic plane: anterior commissure and posterior corners."""

    centre_m: np.ndarray  # point of the airway centreline in the glottic plane
    axis_p: np.ndarray
    axis_l: np.ndarray
    anterior_p_m: float  # apex, along axis_p from centre_m
    posterior_p_m: float
    posterior_width_m: float  # clear width between the cords at the posterior end

    def corners_m(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        apex = self.centre_m + self.anterior_p_m * self.axis_p
        base = self.centre_m + self.posterior_p_m * self.axis_p
        half = 0.5 * self.posterior_width_m * self.axis_l
        return apex, base + half, base - half

    def outside_distance_m(self, p_m: np.ndarray, l_m: np.ndarray) -> np.ndarray:
        """Signed distance outside the triangle in (p, l) plane coordinates (negative in)."""
        length = self.posterior_p_m - self.anterior_p_m
        half_w = 0.5 * self.posterior_width_m
        # edges: |l| <= half_w (p - p_a) / length, p <= p_p
        norm = math.hypot(half_w, length)
        side = (np.abs(l_m) * length - half_w * (p_m - self.anterior_p_m)) / norm
        back = p_m - self.posterior_p_m
        front = self.anterior_p_m - p_m
        out: np.ndarray = np.maximum(np.maximum(side, back), front)
        return out


@dataclass(frozen=True)
class Pose:
    """A camera or light pose: position and the camera's x (right) and y (up) axes."""

    position_m: np.ndarray
    x_axis: np.ndarray
    y_axis: np.ndarray

    @property
    def forward(self) -> np.ndarray:
        out: np.ndarray = np.cross(self.y_axis, self.x_axis)  # -z of the camera
        return out


@dataclass(frozen=True)
class AirwayLayout:
    """Everything the MJCF needs about the airway, derived from the geometry."""

    geometry: AirwayGeometry
    lumens: tuple[Lumen, ...]
    rima: Rima
    glottis_lumen: str
    floor_s_m: float
    epiglottis_base_m: np.ndarray
    epiglottis_dir: np.ndarray
    epiglottis_length_m: float
    epiglottis_width_m: float
    mouthpiece_camera: Pose
    channel: Lumen  # the mouthpiece's guide channel (not part of the airway)
    overview_camera: Pose
    overview_fovy_deg: float

    def lumen(self, name: str) -> Lumen:
        return next(item for item in self.lumens if item.name == name)

    def depth_inside_m(self, points: np.ndarray, exclude: str = "") -> np.ndarray:
        """Deepest inside any lumen (except ``exclude``)."""
        points = np.atleast_2d(points)
        out = np.full(len(points), -np.inf)
        for lumen in self.lumens:
            if lumen.name != exclude:
                out = np.maximum(out, lumen.depth_inside_m(points))
        return out


def _main_frames(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    tangent = np.gradient(points, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    left = np.tile(np.array([0.0, 1.0, 0.0]), (len(points), 1))
    posterior = np.cross(left, tangent)
    posterior /= np.linalg.norm(posterior, axis=1, keepdims=True)
    return tangent, posterior, left


def _straight_lumen(
    name: str,
    *,
    start: np.ndarray,
    direction: np.ndarray,
    length_m: float,
    radius_m: float,
    posterior: np.ndarray,
    step_m: float = 0.001,
    **kwargs: object,
) -> Lumen:
    direction = direction / np.linalg.norm(direction)
    count = max(2, math.ceil(length_m / step_m) + 1)
    s = np.linspace(0.0, length_m, count)
    p = posterior - (posterior @ direction) * direction
    p /= np.linalg.norm(p)
    lat = np.cross(direction, p)
    ones = np.ones(count)
    return Lumen(
        name=name,
        s_m=s,
        centre_m=start + s[:, None] * direction,
        tangent=np.tile(direction, (count, 1)),
        axis_p=np.tile(p, (count, 1)),
        axis_l=np.tile(lat, (count, 1)),
        semi_p_m=radius_m * ones,
        semi_l_m=radius_m * ones,
        **kwargs,  # type: ignore[arg-type]
    )


def _overview_camera(lumens: Sequence[Lumen], fovy_deg: float) -> Pose:
    """From the patient's left, the sagittal section, cranial up, framing the airway and the
    mouthpiece's outer end."""
    rims = [
        lumen.centre_m + sign * np.maximum(lumen.semi_p_m, lumen.semi_l_m)[:, None] * axis_dir
        for lumen in lumens
        for axis_dir in (np.array([1.0, 0, 0]), np.array([0, 0, 1.0]))
        for sign in (-1.0, 1.0)
    ]
    cloud = np.concatenate([*rims, np.array([[0.04, 0.0, 0.0]])])
    lo, hi = cloud.min(axis=0), cloud.max(axis=0)
    centre = 0.5 * (lo + hi)
    extent = 1.1 * float(max(hi[2] - lo[2], hi[0] - lo[0]))
    distance = 0.5 * extent / math.tan(math.radians(0.5 * fovy_deg))
    return _look_at(
        centre + np.array([0.0, distance, 0.0]), centre, up_hint=np.array([0.0, 0.0, 1.0])
    )


def imported_layout(geometry: AirwayGeometry) -> AirwayLayout:
    """The layout of an imported airway (:mod:`mesh_airway`): its measured tubes, the main
    one capped at the carina and every branch at its end; the mouthpiece channel along the
    centreline to its exit; no parametric glottis, cords or epiglottis (the surface has its
    own, seen but not collided)."""
    imported = geometry.imported
    if imported is None:
        raise ValueError("not an imported airway")
    lumens = tuple(
        Lumen(
            name=tube.name,
            s_m=tube.s_m,
            centre_m=tube.centre_m,
            tangent=tube.tangent,
            axis_p=tube.axis_p,
            axis_l=tube.axis_l,
            semi_p_m=tube.semi_p_m,
            semi_l_m=tube.semi_l_m,
            cap_end=True,
            texture="mucosa",
        )
        for tube in imported.tubes
    )
    main = lumens[0]
    glottis_k = int(np.argmin(np.abs(main.s_m - geometry.glottis_s_m)))
    semi_p, semi_l = float(main.semi_p_m[glottis_k]), float(main.semi_l_m[glottis_k])
    rima = Rima(
        centre_m=main.centre_m[glottis_k],
        axis_p=main.axis_p[glottis_k],
        axis_l=main.axis_l[glottis_k],
        anterior_p_m=-semi_p,
        posterior_p_m=semi_p,
        posterior_width_m=semi_l,
    )
    channel = _mouthpiece_channel(main, imported.oral_end_s_m, imported.channel_exit_s_m)
    exit_k = len(channel.s_m) - 1
    mp_pos = (
        channel.centre_m[exit_k]
        - (CHANNEL_RADIUS_M + CHANNEL_WALL_M + 0.002) * channel.axis_p[exit_k]
        + 0.002 * channel.tangent[exit_k]
    )
    mouthpiece = _look_at(mp_pos, rima.centre_m, up_hint=-geometry.posterior)
    fovy = 40.0
    return AirwayLayout(
        geometry=geometry,
        lumens=lumens,
        rima=rima,
        glottis_lumen=main.name,
        floor_s_m=geometry.glottis_s_m - 0.012,
        epiglottis_base_m=rima.centre_m,
        epiglottis_dir=-geometry.axis,
        epiglottis_length_m=0.0,
        epiglottis_width_m=0.0,
        mouthpiece_camera=mouthpiece,
        channel=channel,
        overview_camera=_overview_camera(lumens, fovy),
        overview_fovy_deg=fovy,
    )


def airway_layout(geometry: AirwayGeometry) -> AirwayLayout:
    """The tubes, caps, glottis and cameras of the airway, from its geometry."""
    if geometry.imported is not None:
        return imported_layout(geometry)
    spec = geometry.spec
    s_all, line = geometry.arclength_m, geometry.centreline_m
    tangent, posterior, left = _main_frames(line)
    axis, back = geometry.axis, geometry.posterior
    r_t = 0.5 * spec.trachea_diameter_m
    oesophagus = geometry.branch("oesophagus")
    oes_offset = float((oesophagus.start_m - geometry.point_at(geometry.glottis_s_m)) @ back)
    r_o = oesophagus.radius_m

    # Glottis: the rima in the glottic plane; the larynx around it, anterior of the axis so
    # its posterior wall stays clear of the oesophagus.
    rima_posterior = 0.45 * r_t
    rima_anterior = rima_posterior - spec.rima_length_m
    larynx_front = rima_anterior - 2.0 * CORD_RADIUS_M - 0.002
    larynx_back = max(rima_posterior + 2.0 * CORD_RADIUS_M + 0.001, r_t)
    larynx_semi_p = 0.5 * (larynx_back - larynx_front)
    larynx_offset = 0.5 * (larynx_back + larynx_front)
    larynx_semi_l = max(r_t, 0.5 * spec.rima_width_m + 2.0 * CORD_RADIUS_M + 0.002)

    # Hypopharynx floor: an ellipse holding the laryngeal inlet and the oesophageal inlet.
    margin = 0.0025
    floor_front = min(larynx_front - margin, -spec.pharynx_radius_m)
    floor_back = oes_offset + r_o + margin
    floor_semi_p = 0.5 * (floor_back - floor_front)
    floor_offset = 0.5 * (floor_back + floor_front)
    phi = np.linspace(0.0, 2.0 * math.pi, 90, endpoint=False)
    contained = np.concatenate(
        [
            np.stack(
                [
                    larynx_offset + (larynx_semi_p + margin) * np.cos(phi),
                    (larynx_semi_l + margin) * np.sin(phi),
                ],
                axis=1,
            ),
            np.stack(
                [oes_offset + (r_o + margin) * np.cos(phi), (r_o + margin) * np.sin(phi)], axis=1
            ),
        ]
    )
    frac = np.clip(np.abs(contained[:, 0] - floor_offset) / floor_semi_p, 0.0, 0.999)
    floor_semi_l = max(
        spec.pharynx_radius_m, float(np.max(np.abs(contained[:, 1]) / np.sqrt(1.0 - frac**2)))
    )
    vestibule = min(0.012, 0.5 * spec.pharynx_length_m)
    floor_s = geometry.glottis_s_m - vestibule

    # 1. upper airway: mouth, oropharyngeal bend, pharynx widening to the floor.
    upper = s_all <= floor_s + 1e-9
    s_up = s_all[upper]
    oral_end = spec.oral_length_m
    bend_end = oral_end + spec.bend_radius_m * math.radians(spec.bend_angle_deg)
    oral_semi_p = min(spec.oral_radius_m, 0.5 * spec.mouth_opening_m)
    oral_semi_l = max(spec.oral_radius_m, oral_semi_p)
    to_pharynx = _smoothstep((s_up - oral_end) / max(1e-6, 0.5 * (bend_end - oral_end)))
    semi_p = oral_semi_p + (spec.pharynx_radius_m - oral_semi_p) * to_pharynx
    semi_l = oral_semi_l + (spec.pharynx_radius_m - oral_semi_l) * to_pharynx
    morph_len = max(0.015, floor_s - bend_end)
    to_floor = _smoothstep((s_up - (floor_s - morph_len)) / morph_len)
    semi_p = semi_p + (floor_semi_p - semi_p) * to_floor
    semi_l = semi_l + (floor_semi_l - semi_l) * to_floor
    offset = floor_offset * to_floor
    tongue_centre = 0.5 * (oral_end + bend_end)
    tongue_width = 0.5 * (bend_end - oral_end) + 0.01
    tongue = spec.tongue_intrusion_m * np.exp(-0.5 * ((s_up - tongue_centre) / tongue_width) ** 2)
    tongue = tongue + 0.1 * semi_p * np.exp(-0.5 * ((s_up - tongue_centre) / tongue_width) ** 2)
    upper_lumen = Lumen(
        name="upper",
        s_m=s_up,
        centre_m=line[upper] + offset[:, None] * posterior[upper],
        tangent=tangent[upper],
        axis_p=posterior[upper],
        axis_l=left[upper],
        semi_p_m=semi_p,
        semi_l_m=semi_l,
        cap_end=True,
        tongue_m=tongue,
    )

    # 2. larynx and trachea, from just above the floor to the carina.
    lower = s_all >= floor_s - 0.003
    s_low = s_all[lower]
    to_trachea = _smoothstep(
        (s_low - geometry.glottis_s_m)
        / max(1e-6, geometry.trachea_start_s_m - geometry.glottis_s_m)
    )
    lt_semi_p = larynx_semi_p + (r_t - larynx_semi_p) * to_trachea
    lt_semi_l = larynx_semi_l + (r_t - larynx_semi_l) * to_trachea
    lt_offset = larynx_offset * (1.0 - to_trachea)
    ring_count = spec.cartilage_rings
    trachea_len = geometry.carina_s_m - geometry.trachea_start_s_m
    rings = tuple(
        float(geometry.trachea_start_s_m - s_low[0] + trachea_len * (i + 0.5) / ring_count)
        for i in range(ring_count)
    )
    trachea_lumen = Lumen(
        name="trachea",
        s_m=s_low - s_low[0],
        centre_m=line[lower] + lt_offset[:, None] * posterior[lower],
        tangent=tangent[lower],
        axis_p=posterior[lower],
        axis_l=left[lower],
        semi_p_m=lt_semi_p,
        semi_l_m=lt_semi_l,
        cap_end=True,
        ring_s_m=rings,
        texture="trachea",
    )

    # 3. oesophagus: from above the floor along the laryngotracheal axis.
    rise = geometry.glottis_s_m - floor_s + 0.003
    oes_lumen = _straight_lumen(
        "oesophagus",
        start=oesophagus.start_m - rise * axis,
        direction=axis,
        length_m=oesophagus.length_m + rise,
        radius_m=r_o,
        posterior=back,
        cap_end=True,
    )

    # 4. bronchi: each one's medial wall runs through the carina point along its direction,
    # so the ridge is where ground truth puts the carina. At the ridge each bronchus fills its
    # half of the trachea (oval: the trachea's depth, half its width), widening to its own
    # radius over BRONCHUS_FLARE_M; above the ridge it starts inside the trachea.
    carina = geometry.carina_m
    bronchi = []
    side_of = {"right_bronchus": np.array([0.0, 1.0, 0.0]), "left_bronchus": np.array([0, -1.0, 0])}
    for name in ("right_bronchus", "left_bronchus"):
        branch = geometry.branch(name)
        d = branch.direction
        toward_other = side_of[name] - (side_of[name] @ d) * d
        medial = toward_other / np.linalg.norm(toward_other)
        half_width = r_t / (2.0 * abs(float(medial @ side_of[name])))
        w0 = min(branch.radius_m, half_width - 0.0008)
        h0 = max(branch.radius_m, r_t - 0.0015)
        length = branch.length_m + BRONCHUS_BEYOND_M
        # fine samples where the bronchus meets the trachea and the other bronchus
        t = np.concatenate(
            [
                np.arange(-BRONCHUS_START_M, BRONCHUS_FLARE_M, 0.0004),
                np.arange(BRONCHUS_FLARE_M, length + 1e-9, 0.0015),
            ]
        )
        grow = _smoothstep(t / BRONCHUS_FLARE_M)
        narrow = 1.0 - 0.3 * _smoothstep((t - branch.length_m) / BRONCHUS_BEYOND_M)
        w = (w0 + (branch.radius_m - w0) * grow) * narrow
        h = (h0 + (branch.radius_m - h0) * grow) * narrow
        p = back - (back @ d) * d
        p /= np.linalg.norm(p)
        lat = np.cross(d, p)
        count = len(t)
        bronchi.append(
            Lumen(
                name=name,
                s_m=t - t[0],
                centre_m=carina + t[:, None] * d - w[:, None] * medial,
                tangent=np.tile(d, (count, 1)),
                axis_p=np.tile(p, (count, 1)),
                axis_l=np.tile(lat, (count, 1)),
                semi_p_m=h,
                semi_l_m=w,
                cap_end=True,
            )
        )

    glottis_k = int(np.argmin(np.abs(s_all - geometry.glottis_s_m)))
    rima = Rima(
        centre_m=line[glottis_k],
        axis_p=posterior[glottis_k],
        axis_l=left[glottis_k],
        anterior_p_m=rima_anterior,
        posterior_p_m=rima_posterior,
        posterior_width_m=spec.rima_width_m,
    )

    # Epiglottis: hinged just anterior of the laryngeal inlet, leaning back over it.
    floor_k = int(np.argmin(np.abs(s_all - floor_s)))
    epi_base = line[floor_k] + (larynx_front - 0.0015) * posterior[floor_k]
    tilt = math.radians(spec.epiglottis_tilt_deg)
    epi_dir = math.cos(tilt) * (-axis) + math.sin(tilt) * back
    epi_dir /= np.linalg.norm(epi_dir)

    # Mouthpiece: a channel (ET-sized) along the oral axis and round the bend, its exit in
    # the oropharynx aimed down toward the glottis; moved posteriorly where the tongue is.
    channel = _mouthpiece_channel(upper_lumen, oral_end, bend_end)
    exit_k = len(channel.s_m) - 1
    mp_pos = (
        channel.centre_m[exit_k]
        - (CHANNEL_RADIUS_M + CHANNEL_WALL_M + 0.002) * channel.axis_p[exit_k]
        + 0.002 * channel.tangent[exit_k]
    )
    target = rima.centre_m + 0.5 * (rima_anterior + rima_posterior) * rima.axis_p
    mouthpiece = _look_at(mp_pos, target, up_hint=-back)

    fovy = 40.0
    overview = _overview_camera((upper_lumen, trachea_lumen, oes_lumen, *bronchi), fovy)
    lumens = (upper_lumen, trachea_lumen, oes_lumen, *bronchi)
    return AirwayLayout(
        geometry=geometry,
        lumens=lumens,
        rima=rima,
        glottis_lumen="trachea",
        floor_s_m=floor_s,
        epiglottis_base_m=epi_base,
        epiglottis_dir=epi_dir,
        epiglottis_length_m=0.6 * spec.epiglottis_length_m,
        epiglottis_width_m=0.014,
        mouthpiece_camera=mouthpiece,
        channel=channel,
        overview_camera=overview,
        overview_fovy_deg=fovy,
    )


#: Bronchi: how far above the carina their tubes start, and over how far below it they
#: widen from half the trachea to their own radius.
BRONCHUS_START_M = 0.006
BRONCHUS_FLARE_M = 0.012
#: The main bronchi go on (narrowing, undivided) this far past their spec length before the
#: model closes them, so the view down a bronchus ends in the dark.
BRONCHUS_BEYOND_M = 0.03
CHANNEL_RADIUS_M = 0.0065  # the ET tube (OD 11 mm) passes too
CHANNEL_WALL_M = 0.0015
#: The channel leaves the mouthpiece this far round the oropharyngeal bend.
CHANNEL_BEND_FRACTION = 1.0


def _mouthpiece_channel(upper: Lumen, oral_end: float, bend_end: float) -> Lumen:
    """The mouthpiece's channel: from 25 mm outside the incisors along the airway centreline
    to ``CHANNEL_BEND_FRACTION`` of the way round the bend; shifted posteriorly (toward the
    palate) where the tongue would otherwise press into it."""
    s_exit = oral_end + CHANNEL_BEND_FRACTION * (bend_end - oral_end)
    inside = upper.s_m <= s_exit
    outer = CHANNEL_RADIUS_M + CHANNEL_WALL_M + 0.001
    room = upper.semi_p_m[inside] - (upper.tongue_m[inside] if upper.tongue_m is not None else 0)
    shift = float(max(0.0, np.max(outer - room)))
    ramp = _smoothstep(upper.s_m[inside] / max(1e-6, oral_end))
    centre = upper.centre_m[inside] + (shift * ramp)[:, None] * upper.axis_p[inside]
    outside = np.arange(0.025, 0.0, -0.001)
    out_centre = np.stack([outside, np.zeros_like(outside), np.zeros_like(outside)], axis=1)
    tangent0 = upper.tangent[0]
    count = len(outside)
    centre = np.vstack([out_centre, centre])
    tangent, _, _ = _main_frames(centre)
    tangent[:count] = tangent0
    posterior = np.cross(np.array([0.0, 1.0, 0.0]), tangent)
    posterior /= np.linalg.norm(posterior, axis=1, keepdims=True)
    left = np.tile(np.array([0.0, 1.0, 0.0]), (len(centre), 1))
    arc = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(centre, axis=0), axis=1))))
    ones = np.full(len(centre), CHANNEL_RADIUS_M)
    return Lumen("mouthpiece", arc, centre, tangent, posterior, left, ones, ones.copy())


def _look_at(position: np.ndarray, target: np.ndarray, up_hint: np.ndarray) -> Pose:
    forward = target - position
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, up_hint)
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return Pose(np.asarray(position, dtype=np.float64), right, up)


# --- collision walls ------------------------------------------------------------------------


@dataclass(frozen=True)
class Box:
    """A static collision box: centre, x and y axes (z = x cross y), half sizes."""

    centre_m: np.ndarray
    x_axis: np.ndarray
    y_axis: np.ndarray
    half_m: tuple[float, float, float]
    lumen: str


def _ring_indices(lumen: Lumen, spacing_m: float) -> np.ndarray:
    count = max(2, math.ceil((lumen.s_m[-1] - lumen.s_m[0]) / spacing_m) + 1)
    targets = np.linspace(lumen.s_m[0], lumen.s_m[-1], count)
    return np.unique(np.searchsorted(lumen.s_m, targets).clip(0, len(lumen.s_m) - 1))


def wall_boxes(layout: AirwayLayout) -> list[Box]:
    """The airway walls as thin boxes, tube walls inside another tube removed, plus caps."""
    boxes: list[Box] = []
    for lumen in layout.lumens:
        spacing = RING_SPACING_M.get(lumen.name, min(RING_SPACING_M.values()))
        boxes.extend(_tube_boxes(lumen, spacing, BOX_WIDTH_M, WALL_THICKNESS_M, layout))
        for end, flag in ((0, lumen.cap_start), (len(lumen.s_m) - 1, lumen.cap_end)):
            if flag:
                boxes.extend(_cap_boxes(layout, lumen, end))
    if layout.geometry.imported is None:
        boxes.extend(_glottis_boxes(layout))
    return boxes


CHANNEL_RING_M = 0.015
CHANNEL_BOX_WIDTH_M = 0.0105
#: The anti-buckling guide: a straight tube of the channel's bore on the oral axis from the
#: channel's outer end out to this x (m; past the chain's base at the axis' lower limit), as
#: a rig guides the FOB between its insertion carriage and the mouthpiece. Unguided, the
#: carriage's push (up to its force limit) buckled the free span sideways out of the mouth
#: (Euler: about 27 N over 10 cm of the Pebax 7233 shaft) and dragged it through the walls.
GUIDE_OUTER_X_M = 0.40
#: The guide's boxes are this long (ring spacing; few, long boxes: it is straight).
GUIDE_RING_M = 0.05


#: Collision of the channel starts this far before the oropharyngeal bend: along the straight
#: oral axis the FOB runs straight anyway (the channel is drawn from outside the mouth).
CHANNEL_COLLIDE_BEFORE_BEND_M = 0.012


def channel_boxes(layout: AirwayLayout) -> list[Box]:
    """The mouthpiece channel's wall (rigid plastic) round the bend, and the straight guide
    outside the mouth (:data:`GUIDE_OUTER_X_M`), as boxes."""
    channel = layout.channel
    imported = layout.geometry.imported
    oral_end = layout.geometry.spec.oral_length_m if imported is None else imported.oral_end_s_m
    outside = float(channel.s_m[0] + 0.025)  # the channel starts 25 mm outside the mouth
    keep = channel.s_m >= outside + oral_end - CHANNEL_COLLIDE_BEFORE_BEND_M
    part = Lumen(
        "mouthpiece",
        channel.s_m[keep],
        channel.centre_m[keep],
        channel.tangent[keep],
        channel.axis_p[keep],
        channel.axis_l[keep],
        channel.semi_p_m[keep],
        channel.semi_l_m[keep],
    )
    boxes = _tube_boxes(part, CHANNEL_RING_M, CHANNEL_BOX_WIDTH_M, CHANNEL_WALL_M, None)
    start = channel.centre_m[0]
    tangent = channel.tangent[0]  # into the mouth
    length = float(GUIDE_OUTER_X_M - start[0]) / max(1e-6, float(-tangent[0]))
    if length <= 0.0:
        return boxes
    t = np.linspace(length, 0.0, max(2, math.ceil(length / 0.001) + 1))
    count = len(t)
    guide = Lumen(
        "mouthpiece",
        length - t,
        start[None, :] - t[:, None] * tangent[None, :],
        np.tile(tangent, (count, 1)),
        np.tile(channel.axis_p[0], (count, 1)),
        np.tile(channel.axis_l[0], (count, 1)),
        np.full(count, channel.semi_p_m[0]),
        np.full(count, channel.semi_l_m[0]),
    )
    return _tube_boxes(guide, GUIDE_RING_M, CHANNEL_BOX_WIDTH_M, CHANNEL_WALL_M, None) + boxes


def _tube_boxes(
    lumen: Lumen,
    spacing_m: float,
    width_m: float,
    thickness_m: float,
    layout: AirwayLayout | None,
) -> list[Box]:
    rows = _ring_indices(lumen, spacing_m)
    perimeter = (
        math.pi
        * 2.0
        * math.sqrt(0.5 * (float(np.max(lumen.semi_p_m)) ** 2 + float(np.max(lumen.semi_l_m)) ** 2))
    )
    columns = max(4, math.ceil(perimeter / width_m))
    phi = np.linspace(0.0, 2.0 * math.pi, columns, endpoint=False)
    dphi = phi[1] - phi[0]
    kk, pp = np.meshgrid(rows, phi, indexing="ij")
    point, normal = lumen.surface(kk, pp)
    ahead, _ = lumen.surface(kk, pp + 0.5 * dphi)
    behind, _ = lumen.surface(kk, pp - 0.5 * dphi)
    along_ring = ahead - behind
    width = np.linalg.norm(along_ring, axis=-1)
    x_axis = along_ring / width[..., None]
    # distance to the neighbouring rings at the same angle
    gap = np.zeros(point.shape[:2])
    step = np.linalg.norm(point[1:] - point[:-1], axis=-1)
    gap[1:] = step
    gap[:-1] = np.maximum(gap[:-1], step)
    if layout is None:
        inside_other = np.full(point.shape[:2], -np.inf)
    else:
        inside_other = layout.depth_inside_m(point.reshape(-1, 3), exclude=lumen.name).reshape(
            point.shape[:2]
        )
    boxes = []
    for i in range(point.shape[0]):
        for j in range(point.shape[1]):
            if inside_other[i, j] > INSIDE_MARGIN_M:
                continue
            n = normal[i, j]
            x = x_axis[i, j] - (x_axis[i, j] @ n) * n
            x /= np.linalg.norm(x)
            half = (0.6 * width[i, j], 0.5 * thickness_m, 0.62 * gap[i, j])
            boxes.append(Box(point[i, j] + n * half[1], x, n, half, lumen.name))
    return boxes


def _cap_grid(lumen: Lumen, k: int, tile: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a, b = lumen.semi_p_m[k] + tile, lumen.semi_l_m[k] + tile
    us = np.arange(-a, a + 1e-9, tile)
    vs = np.arange(-b, b + 1e-9, tile)
    uu, vv = np.meshgrid(us, vs, indexing="ij")
    keep = (uu / a) ** 2 + (vv / b) ** 2 <= 1.0
    uu, vv = uu[keep], vv[keep]
    points = lumen.centre_m[k] + uu[:, None] * lumen.axis_p[k] + vv[:, None] * lumen.axis_l[k]
    return points, uu, vv


#: The lumens whose far end is a dead end of the model.
DEAD_ENDS = ("oesophagus", "right_bronchus", "left_bronchus")
#: Dead ends (the far ends of the bronchi and the oesophagus) are capped this thick: the
#: carriage's push on a tip driven into one must not get it through.
END_CAP_THICKNESS_M = 0.02


def _cap_boxes(layout: AirwayLayout, lumen: Lumen, k: int) -> list[Box]:
    outward = lumen.tangent[k] * (1.0 if k > 0 else -1.0)
    points, _, _ = _cap_grid(lumen, k, CAP_TILE_M)
    probe = points + outward * 0.001
    inside_other = layout.depth_inside_m(probe, exclude=lumen.name)
    thickness = np.full(len(points), WALL_THICKNESS_M)
    if k > 0 and lumen.name in DEAD_ENDS:
        # each tile as thick as it can be with no other lumen behind it (the party wall)
        for candidate in (0.5 * END_CAP_THICKNESS_M, END_CAP_THICKNESS_M):
            behind = points + outward * (candidate + WALL_THICKNESS_M)
            clear = layout.depth_inside_m(behind, exclude=lumen.name) <= -WALL_THICKNESS_M
            thickness = np.where(clear, candidate, thickness)
    out = []
    for point, depth, thick in zip(points, inside_other, thickness, strict=True):
        if depth > 0.0:
            continue
        half = (0.6 * CAP_TILE_M, 0.6 * CAP_TILE_M, 0.5 * float(thick))
        out.append(
            Box(
                point + outward * half[2],
                lumen.axis_p[k],
                np.cross(outward, lumen.axis_p[k]),
                half,
                lumen.name,
            )
        )
    return out


def _glottis_boxes(layout: AirwayLayout) -> list[Box]:
    """The glottic diaphragm around the rima (the cords themselves are capsules)."""
    lumen = layout.lumen(layout.glottis_lumen)
    rima = layout.rima
    k = int(np.argmin(np.linalg.norm(lumen.centre_m - rima.centre_m, axis=1)))
    k = int(np.argmin(np.abs((lumen.centre_m - rima.centre_m) @ lumen.tangent[k])))
    points, _, _ = _cap_grid(lumen, k, CAP_TILE_M)
    rel = points - rima.centre_m
    p_coord, l_coord = rel @ rima.axis_p, rel @ rima.axis_l
    outside = rima.outside_distance_m(p_coord, l_coord)
    down = lumen.tangent[k]
    # The diaphragm's upper face 0.75 mm above the rima's plane, as before; it reaches a wall
    # thickness down (it was 1.5 mm thick, and the carriage pushed the FOB through it).
    half = (0.6 * CAP_TILE_M, 0.6 * CAP_TILE_M, 0.5 * WALL_THICKNESS_M)
    shift = down * (half[2] - 0.75e-3)
    return [
        Box(point + shift, rima.axis_p, np.cross(down, rima.axis_p), half, "glottis")
        for point, dist in zip(points, outside, strict=True)
        if dist > 2.0 * CORD_RADIUS_M + 0.6e-3
    ]


# --- visual meshes ----------------------------------------------------------------------------


Surface = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # vertices, normals, uv, faces


@dataclass(frozen=True)
class Mesh:
    name: str
    vertices: np.ndarray  # (V, 3)
    normals: np.ndarray  # (V, 3), toward the viewer inside the lumen
    texcoords: np.ndarray  # (V, 2)
    faces: np.ndarray  # (F, 3) int
    material: str
    group: int


def visual_meshes(layout: AirwayLayout) -> list[Mesh]:
    """Inner surfaces of every lumen (and caps), split into left half (group 2) and the rest."""
    if layout.geometry.imported is not None:
        return _imported_meshes(layout)
    meshes: list[Mesh] = []
    for lumen in layout.lumens:
        meshes.extend(
            _split_left(f"wall_{lumen.name}", _tube_surface(layout, lumen), lumen.texture)
        )
        for end, flag in ((0, lumen.cap_start), (len(lumen.s_m) - 1, lumen.cap_end)):
            if flag:
                cap = _cap_surface(layout, lumen, end, rima=None)
                if cap is not None:
                    meshes.extend(_split_left(f"cap_{lumen.name}_{end}", cap, "mucosa"))
    lumen = layout.lumen(layout.glottis_lumen)
    k = int(np.argmin(np.abs((lumen.centre_m - layout.rima.centre_m) @ lumen.tangent[0])))
    glottis = _cap_surface(layout, lumen, k, rima=layout.rima)
    if glottis is not None:
        meshes.extend(_split_left("glottis", glottis, "mucosa"))
    meshes.extend(_split_left("mouthpiece", _tube_surface(None, layout.channel), "mouthpiece"))
    return meshes


def _imported_meshes(layout: AirwayLayout) -> list[Mesh]:
    """The imported surface (tracheal texture below the glottis, mucosa above) and the
    mouthpiece, each split into the left half (group 2) and the rest."""
    from bris.services.sim.mesh_airway import surface_texcoords

    geometry = layout.geometry
    imported = geometry.imported
    if imported is None:
        raise ValueError("not an imported airway")
    verts, norms = imported.surface.vertices_m, imported.vertex_normals
    faces = imported.surface.faces
    uvs, in_trachea = surface_texcoords(geometry)
    trachea_face = np.all(in_trachea[faces], axis=1)
    meshes: list[Mesh] = []
    for name, mask, texture in (
        ("wall_imported_upper", ~trachea_face, "mucosa"),
        ("wall_imported_trachea", trachea_face, "trachea"),
    ):
        if np.any(mask):
            meshes.extend(_split_left(name, (verts, norms, uvs, faces[mask]), texture))
    meshes.extend(_split_left("mouthpiece", _tube_surface(None, layout.channel), "mouthpiece"))
    return meshes


#: Visual mesh resolution per tube: columns around, every how many centre samples a row.
VISUAL_RESOLUTION = {
    "upper": (64, 1),
    "trachea": (64, 1),  # 1 mm rows resolve the cartilage ridges
    "right_bronchus": (96, 1),
    "left_bronchus": (96, 1),
    "oesophagus": (32, 2),
    "mouthpiece": (24, 3),
}


def _tube_surface(layout: AirwayLayout | None, lumen: Lumen) -> Surface:
    columns, every = VISUAL_RESOLUTION.get(lumen.name, (VISUAL_COLUMNS, 1))
    rows = np.unique(np.append(np.arange(0, len(lumen.s_m), every), len(lumen.s_m) - 1))
    phi = np.linspace(0.0, 2.0 * math.pi, columns + 1)  # seam column duplicated for the uv wrap
    kk, pp = np.meshgrid(rows, phi, indexing="ij")
    point, normal = lumen.surface(kk, pp, visual=True)
    # normals of the (ridged) surface: from the grid's finite differences
    d_s = np.gradient(point, axis=0)
    d_phi = np.gradient(point, axis=1)
    surf_n = np.cross(d_s, d_phi)
    length = np.linalg.norm(surf_n, axis=-1, keepdims=True)
    surf_n = np.where(length > 1e-12, surf_n / np.maximum(length, 1e-12), normal)
    surf_n = np.where((surf_n * normal).sum(-1, keepdims=True) > 0, -surf_n, surf_n)
    if lumen.texture == "trachea" and lumen.ring_s_m:
        spacing = (lumen.ring_s_m[-1] - lumen.ring_s_m[0]) / max(1, len(lumen.ring_s_m) - 1)
        v = (lumen.s_m[kk] - lumen.ring_s_m[0]) / spacing + 0.5
    else:
        v = lumen.s_m[kk] / 0.03
    u = pp / (2.0 * math.pi) * (1.0 if lumen.texture == "trachea" else 3.0)
    verts = point.reshape(-1, 3)
    norms = surf_n.reshape(-1, 3)
    uvs = np.stack([u.reshape(-1), v.reshape(-1)], axis=1)
    index = np.arange(len(rows) * (columns + 1)).reshape(len(rows), columns + 1)
    a, b = index[:-1, :-1], index[1:, :-1]
    c, d = index[1:, 1:], index[:-1, 1:]
    faces = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    )
    if layout is None:
        return verts, norms, uvs, faces
    # A triangle is dropped when all its corners lie inside another tube: at a seam the two
    # surfaces overlap a little rather than leave a gap to look through.
    inside = layout.depth_inside_m(verts, exclude=lumen.name) > 0.0
    keep = ~np.all(inside[faces], axis=1)
    return verts, norms, uvs, faces[keep]


def _cap_surface(layout: AirwayLayout, lumen: Lumen, k: int, rima: Rima | None) -> Surface | None:
    tile = 0.0004 if lumen.name == "trachea" else 0.0008
    a, b = lumen.semi_p_m[k] + 0.0015, lumen.semi_l_m[k] + 0.0015
    us = np.arange(-a, a + 1e-9, tile)
    vs = np.arange(-b, b + 1e-9, tile)
    uu, vv = np.meshgrid(us, vs, indexing="ij")
    centre = lumen.centre_m[k]
    verts = centre + uu[..., None] * lumen.axis_p[k] + vv[..., None] * lumen.axis_l[k]
    inward = -lumen.tangent[k] * (1.0 if k > 0 else -1.0)
    index = np.arange(uu.size).reshape(uu.shape)
    quads_a, quads_b = index[:-1, :-1], index[1:, :-1]
    quads_c, quads_d = index[1:, 1:], index[:-1, 1:]
    faces = np.concatenate(
        [
            np.stack([quads_a, quads_b, quads_c], -1).reshape(-1, 3),
            np.stack([quads_a, quads_c, quads_d], -1).reshape(-1, 3),
        ]
    )
    flat = verts.reshape(-1, 3)
    centroids = flat[faces].mean(axis=1)
    rel = centroids - centre
    cu, cv = rel @ lumen.axis_p[k], rel @ lumen.axis_l[k]
    keep = (cu / a) ** 2 + (cv / b) ** 2 <= 1.0
    if rima is not None:
        rr = centroids - rima.centre_m
        keep &= rima.outside_distance_m(rr @ rima.axis_p, rr @ rima.axis_l) > CORD_RADIUS_M
    else:
        keep &= layout.depth_inside_m(centroids - inward * 0.001, exclude=lumen.name) <= 0.0006
    if not np.any(keep):
        return None
    normals = np.tile(inward, (len(flat), 1))
    uvs = np.stack([uu.reshape(-1) / 0.03, vv.reshape(-1) / 0.03], axis=1)
    return flat, normals, uvs, faces[keep]


def _orient_faces(verts: np.ndarray, norms: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces wound so their geometric normal agrees with the vertex normals (the renderer
    culls back faces)."""
    if len(faces) == 0:
        return faces
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    geometric = np.cross(b - a, c - a)
    wanted = norms[faces].sum(axis=1)
    flip = (geometric * wanted).sum(axis=1) < 0.0
    out = faces.copy()
    out[flip] = out[flip][:, [0, 2, 1]]
    return out


def _split_left(name: str, surface: Surface, material: str) -> list[Mesh]:
    verts, norms, uvs, faces = surface
    out = []
    faces = _orient_faces(verts, norms, faces)
    left = verts[faces].mean(axis=1)[:, 1] > 0.0
    for suffix, mask, group in (("_left", left, 2), ("_rest", ~left, 1)):
        chosen = faces[mask]
        if len(chosen) == 0:
            continue
        used, inverse = np.unique(chosen.reshape(-1), return_inverse=True)
        out.append(
            Mesh(
                name + suffix,
                verts[used],
                norms[used],
                uvs[used],
                inverse.reshape(-1, 3),
                material,
                group,
            )
        )
    return out


def et_tube_mesh(params: FobParams, columns: int = 32) -> Mesh:
    """One ET tube segment: an open annulus along +z, centred on its origin."""
    ri, ro = 0.5 * params.et_inner_diameter_m, 0.5 * params.et_outer_diameter_m
    half = 0.5 * params.et_segment_length_m
    phi = np.linspace(0.0, 2.0 * math.pi, columns, endpoint=False)
    ring = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)
    verts, norms = [], []
    for radius, sign in ((ri, -1.0), (ro, 1.0)):
        for z in (-half, half):
            verts.append(ring * radius + np.array([0.0, 0.0, z]))
            norms.append(ring * sign)
    v = np.concatenate(verts)
    n = np.concatenate(norms)
    faces = []
    for j in range(columns):
        jn = (j + 1) % columns
        for base, flip in ((0, True), (2 * columns, False)):  # inner surface, outer surface
            a, b = base + j, base + jn
            c, d = base + columns + jn, base + columns + j
            faces += [(a, c, b), (a, d, c)] if flip else [(a, b, c), (a, c, d)]
        # end rings: inner-near to outer-near, inner-far to outer-far
        faces += [(j, jn, 2 * columns + jn), (j, 2 * columns + jn, 2 * columns + j)]
        a, b = columns + j, columns + jn
        faces += [(a, 3 * columns + jn, b), (a, 3 * columns + j, 3 * columns + jn)]
    uvs = np.zeros((len(v), 2))
    return Mesh("et_segment", v, n, uvs, np.array(faces), "et_tube", 0)


# --- textures -------------------------------------------------------------------------------


def _noise(rng: np.random.Generator, size: int, scale: int) -> np.ndarray:
    coarse = rng.standard_normal((size // scale + 1, size // scale + 1)).astype(np.float32)
    tiled = np.concatenate([coarse[:-1], coarse[:1]], axis=0)
    tiled = np.concatenate([tiled[:, :-1], tiled[:, :1]], axis=1)
    big = cv2.resize(tiled, (size + scale, size + scale), interpolation=cv2.INTER_CUBIC)
    out: np.ndarray = big[:size, :size]
    return out


def mucosa_texture(size: int = 256, rings: bool = False) -> bytes:
    """A tileable mucosa texture (PNG): pink-red, mottled, fine vessels; with pale cartilage
    bands across v (one per tile row, open over the posterior part) when ``rings``."""
    rng = np.random.default_rng(7 if rings else 3)
    base = np.array([0.80, 0.42, 0.40], dtype=np.float32)  # RGB
    mottle = 0.06 * _noise(rng, size, 32) + 0.04 * _noise(rng, size, 8)
    image = np.clip(base[None, None, :] * (1.0 + mottle[..., None]), 0, 1)
    vessels = np.zeros((size, size), np.float32)
    for _ in range(14):
        points = [rng.uniform(0, size, 2)]
        heading = rng.uniform(0, 2 * math.pi)
        for _ in range(40):
            heading += rng.normal(0, 0.35)
            points.append(points[-1] + 6.0 * np.array([math.cos(heading), math.sin(heading)]))
        pts = np.array(points, np.int32).reshape(-1, 1, 2) % size
        cv2.polylines(vessels, [pts], False, float(rng.uniform(0.4, 1.0)), 1, cv2.LINE_AA)
    soft = cv2.GaussianBlur(vessels, (3, 3), 0.7)[..., None]
    vessel_rgb = np.array([0.55, 0.12, 0.14], dtype=np.float32)
    image = image * (1 - 0.5 * soft) + 0.5 * soft * vessel_rgb
    if rings:
        v = (np.arange(size) + 0.5) / size
        band = np.exp(-0.5 * ((v - 0.5) / 0.16) ** 2)  # rows = v
        u = (np.arange(size) + 0.5) / size
        phi = 2.0 * math.pi * u  # texcoord u = phi / 2 pi on the trachea
        weight = cartilage_weight(phi).astype(np.float32)
        pale = np.array([0.93, 0.78, 0.72], dtype=np.float32)
        mix = (0.55 * band[:, None] * weight[None, :])[..., None]
        image = image * (1 - mix) + mix * pale
    bgr = (np.clip(image, 0, 1)[..., ::-1] * 255).astype(np.uint8)
    ok, png = cv2.imencode(".png", bgr)
    if not ok:  # pragma: no cover - encoding an in-memory image does not fail
        raise RuntimeError("PNG encoding failed")
    return bytes(png.tobytes())


# --- the MJCF document -------------------------------------------------------------------------


@dataclass(frozen=True)
class MjcfDocument:
    """An MJCF string with its assets, and the names the world looks up."""

    xml: str
    assets: dict[str, bytes]
    layout: AirwayLayout
    fob: FobParams
    servo: ServoParams
    link_names: tuple[str, ...]  # proximal -> distal; the last is the tip
    link_lengths_m: tuple[float, ...]
    hinge_names: tuple[str, ...]
    tendon_rest_lengths_m: tuple[float, ...]
    shape_sensor_length_m: float
    wall_box_count: int
    et_segment_names: tuple[str, ...] = field(default=())


TENDON_DIRECTIONS = ("up", "right", "down", "left")
#: The servo slider's rest position behind the sheath end (more than the pay-out travel).
SLIDER_OFFSET_M = 0.015


def tendon_site_offset(index: int, offset_m: float) -> tuple[float, float]:
    """(x, y) in a link frame of tendon ``index``. Link frames: z distal, y = image up,
    x = image left (the tip camera's x axis is -x of the link)."""
    return ((0.0, offset_m), (-offset_m, 0.0), (0.0, -offset_m), (offset_m, 0.0))[index]


def _fmt(values: Sequence[float] | np.ndarray) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


def _mesh_xml(mesh: Mesh) -> str:
    return (
        f'<mesh name="{mesh.name}" vertex="{_fmt(mesh.vertices.reshape(-1))}" '
        f'normal="{_fmt(mesh.normals.reshape(-1))}" '
        f'texcoord="{_fmt(mesh.texcoords.reshape(-1))}" '
        f'face="{" ".join(str(int(i)) for i in mesh.faces.reshape(-1))}"/>'
    )


def build_mjcf(
    geometry: AirwayGeometry,
    fob: FobParams | None = None,
    servo: ServoParams | None = None,
    timestep_s: float = 0.002,
    shape_sensor_length_m: float = 0.10,
) -> MjcfDocument:
    """The whole rig as MJCF."""
    fob = fob or FobParams()
    servo = servo or ServoParams()
    layout = airway_layout(geometry)
    boxes = wall_boxes(layout)
    channel = channel_boxes(layout)
    meshes = visual_meshes(layout)
    et_mesh = et_tube_mesh(fob)
    lines: list[str] = []
    emit = lines.append
    emit('<mujoco model="bris_rig">')
    emit('<compiler angle="radian" autolimits="true" inertiafromgeom="false"/>')
    emit(
        f'<option timestep="{timestep_s:g}" integrator="implicitfast" gravity="-9.81 0 0" '
        'cone="pyramidal" solver="Newton" iterations="30" ls_iterations="10" '
        'tolerance="1e-8" noslip_iterations="0"/>'
    )
    emit('<size memory="64M"/>')
    emit('<statistic extent="0.5" center="-0.03 0 -0.12"/>')
    emit(
        "<visual>"
        '<global offwidth="1280" offheight="1024" fovy="45"/>'
        '<quality shadowsize="0" offsamples="0"/>'
        '<headlight active="0" ambient="0.25 0.25 0.25" diffuse="0.6 0.6 0.6" '
        'specular="0.1 0.1 0.1"/>'
        '<map znear="0.002" zfar="4"/>'
        "</visual>"
    )
    emit("<default>")
    emit(
        '<default class="wall"><geom type="box" contype="0" conaffinity="1" group="3" '
        f'friction="{fob.wall_friction:g} 0.005 0.0001" solref="0.004 1" '
        'solimp="0.95 0.99 0.001" rgba="0.8 0.5 0.5 1"/></default>'
    )
    emit(
        '<default class="mouthpiece"><geom type="box" contype="0" conaffinity="1" group="3" '
        'priority="1" condim="1" friction="0.05 0.005 0.0001" solref="0.004 1" '
        'solimp="0.95 0.99 0.001"/></default>'
    )
    emit(
        '<default class="visual"><geom type="mesh" contype="0" conaffinity="0" '
        'material="mucosa"/></default>'
    )
    emit(
        '<default class="fob"><geom type="capsule" contype="1" conaffinity="0" '
        'condim="3" material="fob" group="0" solref="0.004 1" solimp="0.95 0.99 0.001"/>'
        "</default>"
    )
    emit("</default>")

    emit("<asset>")
    assets = {
        "mucosa.png": mucosa_texture(rings=False),
        "trachea.png": mucosa_texture(rings=True),
    }
    emit('<texture name="mucosa" type="2d" file="mucosa.png"/>')
    emit('<texture name="trachea" type="2d" file="trachea.png"/>')
    emit(
        '<material name="mucosa" texture="mucosa" specular="0.25" shininess="0.75" '
        'reflectance="0"/>'
    )
    emit(
        '<material name="trachea" texture="trachea" specular="0.25" shininess="0.75" '
        'reflectance="0"/>'
    )
    emit('<material name="cord" rgba="0.93 0.86 0.80 1" specular="0.5" shininess="0.7"/>')
    emit('<material name="epiglottis" rgba="0.85 0.50 0.48 1" specular="0.3" shininess="0.5"/>')
    emit('<material name="mouthpiece" rgba="0.92 0.93 0.95 0.55" specular="0.6" shininess="0.8"/>')
    emit('<material name="fob" rgba="0.08 0.08 0.09 1" specular="0.6" shininess="0.8"/>')
    emit('<material name="et_tube" rgba="0.80 0.88 0.95 0.35" specular="0.8" shininess="0.9"/>')
    for mesh in meshes:
        emit(_mesh_xml(mesh))
    emit(_mesh_xml(et_mesh))
    emit("</asset>")

    emit("<worldbody>")
    emit(
        '<light name="overview_light" type="directional" pos="0 0.5 0.3" dir="0 -1 -0.5" '
        'diffuse="0.6 0.6 0.6" specular="0.2 0.2 0.2" castshadow="false" active="false"/>'
    )
    lines.extend(_static_boxes_xml(boxes, "wall"))
    lines.extend(_static_boxes_xml(channel, "mouthpiece"))
    for mesh in meshes:
        emit(
            f'<geom name="{mesh.name}" class="visual" mesh="{mesh.name}" '
            f'material="{mesh.material}" group="{mesh.group}"/>'
        )
    if geometry.imported is None:
        lines.extend(_larynx_xml(layout))
    lines.extend(_camera_xml(layout))
    chain_xml, link_names, hinge_names, rest_lengths = _fob_xml(fob, servo)
    lines.extend(chain_xml)
    et_names = []
    for j in range(fob.et_segments):
        name = f"et_{j}"
        et_names.append(name)
        emit(
            f'<body name="{name}" mocap="true" pos="0.2 0 {0.05 + 0.02 * j:g}">'
            f'<geom type="mesh" mesh="et_segment" material="et_tube" contype="0" '
            f'conaffinity="0" group="0"/></body>'
        )
    emit("</worldbody>")

    emit("<tendon>")
    for i in range(4):
        sites = [f"puller_{i}", f"sheath_{i}"]
        sites += [f"t{i}_a{j}" for j in range(fob.articulation_links)]
        sites.append(f"anchor_{i}")
        emit(
            f'<spatial name="cable_{i}" limited="true" range="0 '
            f'{rest_lengths[i] + fob.tendon_slack_m:.6g}" '
            f'solreflimit="{_cable_solref(fob):s}" solimplimit="0.95 0.99 0.0001" '
            'width="0.0002" rgba="0.7 0.7 0.75 1">'
            + "".join(f'<site site="{s}"/>' for s in sites)
            + "</spatial>"
        )
    emit("</tendon>")

    emit("<actuator>")
    low, high = fob.insertion_range_m
    emit(
        f'<position name="fob_insert" joint="fob_insert" kp="{fob.carriage_stiffness_n_m:g}" '
        f'dampratio="1" ctrlrange="{low:g} {high:g}" '
        f'forcerange="{-fob.carriage_force_limit_n:g} {fob.carriage_force_limit_n:g}"/>'
    )
    gear = -servo.torque_constant_n_m_a / servo.pulley_radius_m  # + current winds the cable in
    for i in range(4):
        emit(
            f'<motor name="servo_{i}" joint="rotor_{i}" gear="{gear:.6g}" '
            f'ctrlrange="{-servo.current_limit_a:.6g} {servo.current_limit_a:.6g}"/>'
        )
    emit("</actuator>")

    emit("<sensor>")
    for i in range(4):
        emit(f'<tendonlimitfrc name="tension_{i}" tendon="cable_{i}"/>')
    emit("</sensor>")
    emit("</mujoco>")
    return MjcfDocument(
        xml="\n".join(lines),
        assets=assets,
        layout=layout,
        fob=fob,
        servo=servo,
        link_names=tuple(link_names),
        link_lengths_m=tuple(fob.link_lengths_m()),
        hinge_names=tuple(hinge_names),
        tendon_rest_lengths_m=tuple(rest_lengths),
        shape_sensor_length_m=shape_sensor_length_m,
        wall_box_count=len(boxes),
        et_segment_names=tuple(et_names),
    )


#: Static collision boxes are grouped into world-fixed bodies by cells of this size, so the
#: broadphase prunes by body and each FOB link meets only the few boxes near it (one body of
#: thousands of geoms costs a bounding-volume walk per link per step).
STATIC_CELL_M = 0.02


def _static_boxes_xml(boxes: Sequence[Box], kind: str) -> list[str]:
    cells: dict[tuple[int, int, int], list[int]] = {}
    for i, box in enumerate(boxes):
        x, y, z = (math.floor(float(c) / STATIC_CELL_M) for c in box.centre_m)
        cells.setdefault((x, y, z), []).append(i)
    out = []
    for n, key in enumerate(sorted(cells)):
        out.append(f'<body name="{kind}_cell_{n}">')
        for i in cells[key]:
            box = boxes[i]
            out.append(
                f'<geom name="{kind}_{i}" class="{kind}" pos="{_fmt(box.centre_m)}" '
                f'xyaxes="{_fmt(box.x_axis)} {_fmt(box.y_axis)}" size="{_fmt(box.half_m)}"/>'
            )
        out.append("</body>")
    return out


def _cable_solref(fob: FobParams) -> str:
    # Direct stiffness/damping (negative solref) for the cable-and-sheath spring.
    stiffness = fob.cable_stiffness_n_m
    return f"{-stiffness:g} {-2.0 * math.sqrt(stiffness * 1.0):g}"


def _larynx_xml(layout: AirwayLayout) -> list[str]:
    out = []
    apex, left_corner, right_corner = layout.rima.corners_m()
    rima = layout.rima
    for name, corner, side in (("cord_left", left_corner, 1.0), ("cord_right", right_corner, -1.0)):
        edge = corner - apex
        outward = side * rima.axis_l - (side * rima.axis_l @ edge) * edge / (edge @ edge)
        outward /= np.linalg.norm(outward)
        a = apex + outward * CORD_RADIUS_M
        b = corner + outward * CORD_RADIUS_M
        out.append(
            f'<geom name="{name}" type="capsule" fromto="{_fmt(a)} {_fmt(b)}" '
            f'size="{CORD_RADIUS_M:g}" material="cord" contype="0" conaffinity="1" group="3"/>'
        )
        # drawn as a flat band (the fold's free edge along the rima), the capsule collides
        along = (b - a) / np.linalg.norm(b - a)
        band = (0.5 * float(np.linalg.norm(b - a)) + 0.5e-3, 1.7e-3, 0.8e-3)
        middle = 0.5 * (a + b) + 0.5e-3 * outward
        out.append(
            f'<geom name="{name}_visual" type="ellipsoid" pos="{_fmt(middle)}" '
            f'xyaxes="{_fmt(along)} {_fmt(outward)}" size="{_fmt(band)}" material="cord" '
            'contype="0" conaffinity="0" group="1"/>'
        )
        aryt = (
            corner
            + outward * 2.5e-3
            + rima.axis_p * 1.5e-3
            - 1.5e-3 * np.cross(rima.axis_p, rima.axis_l)
        )
        out.append(
            f'<geom name="arytenoid_{name[5:]}" type="ellipsoid" pos="{_fmt(aryt)}" '
            f'size="0.0024 0.0018 0.002" xyaxes="{_fmt(rima.axis_p)} {_fmt(rima.axis_l)}" '
            'material="epiglottis" contype="0" conaffinity="1" group="1"/>'
        )
    d = layout.epiglottis_dir
    lateral = np.array([0.0, 1.0, 0.0])
    normal = np.cross(d, lateral)
    centre = layout.epiglottis_base_m + 0.5 * layout.epiglottis_length_m * d
    half = (0.5 * layout.epiglottis_width_m, 0.0012, 0.5 * layout.epiglottis_length_m)
    out.append(
        f'<geom name="epiglottis" type="box" pos="{_fmt(centre)}" '
        f'xyaxes="{_fmt(lateral)} {_fmt(normal)}" size="{_fmt(half)}" '
        'material="epiglottis" contype="0" conaffinity="1" group="3" '
        'solref="0.004 1" solimp="0.95 0.99 0.001"/>'
    )
    out.append(
        f'<geom name="epiglottis_visual" type="ellipsoid" pos="{_fmt(centre)}" '
        f'xyaxes="{_fmt(lateral)} {_fmt(normal)}" size="{_fmt((half[0], 0.0015, half[2]))}" '
        'material="epiglottis" contype="0" conaffinity="0" group="1"/>'
    )
    return out


def _camera_xml(layout: AirwayLayout) -> list[str]:
    mp, ov = layout.mouthpiece_camera, layout.overview_camera
    return [
        f'<camera name="mouthpiece" pos="{_fmt(mp.position_m)}" '
        f'xyaxes="{_fmt(mp.x_axis)} {_fmt(mp.y_axis)}" fovy="75"/>',
        f'<light name="mouthpiece_light" type="spot" pos="{_fmt(mp.position_m)}" '
        f'dir="{_fmt(mp.forward)}" cutoff="60" exponent="2" attenuation="0.2 0 800" '
        'diffuse="1 0.95 0.9" specular="0.3 0.3 0.3" ambient="0 0 0" castshadow="false" '
        'active="false"/>',
        f'<camera name="overview" pos="{_fmt(ov.position_m)}" '
        f'xyaxes="{_fmt(ov.x_axis)} {_fmt(ov.y_axis)}" fovy="{layout.overview_fovy_deg:g}"/>',
    ]


def _fob_xml(
    fob: FobParams, servo: ServoParams
) -> tuple[list[str], list[str], list[str], list[float]]:
    lengths = fob.link_lengths_m()
    stiffness = fob.hinge_stiffness_n_m_rad()
    radius = fob.radius_m
    n_shaft, n_art = fob.shaft_links, fob.articulation_links
    tip_index = len(lengths) - 1
    total = sum(lengths)
    out: list[str] = []
    link_names: list[str] = []
    hinge_names: list[str] = []
    # carriage frame: z along -x (into the mouth), y = image up = -z world, x = +y world
    base_x = fob.home_tip_x_m + total
    out.append(f'<body name="fob_carriage" pos="{base_x:.6g} 0 0" xyaxes="0 1 0 0 0 -1">')
    low, high = fob.insertion_range_m
    out.append(
        f'<joint name="fob_insert" type="slide" axis="0 0 1" range="{low:g} {high:g}" '
        f'armature="{fob.carriage_armature_kg:g}" damping="5"/>'
    )
    out.append('<inertial pos="0 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>')
    ri, ro = 0.5 * fob.inner_diameter_m, radius
    for index, length in enumerate(lengths):
        name = "fob_tip" if index == tip_index else f"fob_{index}"
        link_names.append(name)
        pos = 0.0 if index == 0 else lengths[index - 1]
        out.append(f'<body name="{name}" pos="0 0 {pos:.6g}">')
        mass = fob.tip_mass_kg if index == tip_index else fob.linear_density_kg_m * length
        i_axial = 0.5 * mass * (ri**2 + ro**2)
        i_trans = mass * (3.0 * (ri**2 + ro**2) + length**2) / 12.0
        out.append(
            f'<inertial pos="0 0 {0.5 * length:.6g}" mass="{mass:.6g}" '
            f'diaginertia="{i_trans:.6g} {i_trans:.6g} {i_axial:.6g}"/>'
        )
        if index > 0:
            k = stiffness[index - 1]
            damping = fob.damping_time_s * k
            for axis_name, axis in (("x", "1 0 0"), ("y", "0 1 0")):
                joint = f"{name}_b{axis_name}"
                hinge_names.append(joint)
                out.append(
                    f'<joint name="{joint}" type="hinge" axis="{axis}" stiffness="{k:.6g}" '
                    f'damping="{damping:.6g}" armature="{fob.hinge_armature_kg_m2:g}"/>'
                )
        cap_len = max(1e-4, length - (radius if index == tip_index else 0.0))
        out.append(
            f'<geom name="{name}_geom" class="fob" fromto="0 0 0 0 0 {cap_len:.6g}" '
            f'size="{radius:g}"/>'
        )
        if index == n_shaft - 1:  # sheath end: the servo sliders and the sheath sites
            for i in range(4):
                x, y = tendon_site_offset(i, fob.tendon_offset_m)
                out.append(
                    f'<site name="sheath_{i}" pos="{x:g} {y:g} {length:.6g}" size="0.0003" '
                    'group="4"/>'
                )
                low_c, high_c = servo.cable_travel_m
                r2 = servo.pulley_radius_m**2
                # The slider (cable end at the servo) sits behind the sheath end on the same
                # rigid link, so the cable inside the sheath keeps its length however the
                # shaft bends (Bowden), and paying out never carries it past the sheath.
                out.append(
                    f'<body name="slider_{i}" pos="{x:g} {y:g} {length - SLIDER_OFFSET_M:.6g}">'
                )
                out.append(
                    f'<joint name="rotor_{i}" type="slide" axis="0 0 1" '
                    f'range="{low_c:g} {high_c:g}" '
                    f'armature="{servo.output_inertia_kg_m2 / r2:.6g}" '
                    f'damping="{servo.viscous_damping_n_m_s / r2:.6g}" '
                    f'frictionloss="{servo.coulomb_friction_n_m / servo.pulley_radius_m:.6g}"/>'
                )
                out.append('<inertial pos="0 0 0" mass="1e-5" diaginertia="1e-10 1e-10 1e-10"/>')
                out.append(f'<site name="puller_{i}" pos="0 0 0" size="0.0003" group="4"/>')
                out.append("</body>")
        if n_shaft <= index < n_shaft + n_art:
            j = index - n_shaft
            for i in range(4):
                x, y = tendon_site_offset(i, fob.tendon_offset_m)
                out.append(
                    f'<site name="t{i}_a{j}" pos="{x:g} {y:g} {0.5 * length:.6g}" '
                    'size="0.0003" group="4"/>'
                )
        if index == tip_index:
            for i in range(4):
                x, y = tendon_site_offset(i, fob.tendon_offset_m)
                out.append(
                    f'<site name="anchor_{i}" pos="{x:g} {y:g} 0.0005" size="0.0003" group="4"/>'
                )
            out.append(
                f'<camera name="tip" pos="0 0 {length + 0.0002:.6g}" xyaxes="-1 0 0 0 1 0" '
                f'fovy="{TIP_CAMERA_FOVY_DEG:g}"/>'
            )
            out.append(
                f'<light name="tip_light" type="spot" pos="0 0 {length:.6g}" dir="0 0 1" '
                'cutoff="80" exponent="1" attenuation="0.1 0 2500" diffuse="0.85 0.82 0.78" '
                'specular="0.4 0.4 0.4" ambient="0 0 0" castshadow="false"/>'
            )
            out.append(f'<site name="tip_end" pos="0 0 {length:.6g}" size="0.0003" group="4"/>')
    out.extend("</body>" for _ in lengths)
    out.append("</body>")
    # straight rest length of each cable: sheath end to the anchor
    art = fob.articulation_link_m
    rest = [SLIDER_OFFSET_M + art * n_art + 0.0005 for _ in range(4)]
    return out, link_names, hinge_names, rest
