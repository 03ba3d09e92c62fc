"""The simulated rig: one MuJoCo world of the airway phantom, the FOB, its servos and axes.

:class:`SimWorld` builds the model once (:mod:`mjcf`) and steps it. Its inputs are what the
rig's devices take, its outputs what they report:

- the FOB insertion lead screw (a stepper: stiff position control of the carriage, 20 kN/m,
  60 N at most, where it stalls: :attr:`SimWorld.carriage_stalled`) and the ET tube's
  (kinematic), each as a position goal or a velocity, the set point following at the screw's
  top speed (5 cm/s);
- four XM430-W210 servos in current control: goal current and torque enable in, present
  position / velocity / current out (:meth:`servo_state`), for the Dynamixel emulator. The
  motor and cable are an ODE inside MuJoCo (output inertia, viscous and Coulomb friction,
  torque ``Kt I`` with Kt = 3.0 N m / 2.3 A = 1.30 N m/A, the cable's pull back through the
  6 mm pulley, slack as a dead band in the cable length); here, every step, the current is
  what the servo's H-bridge can drive, ``|I R + Ke w| <= 12 V`` (R = 5.2 ohm, Ke = 1.49 V s)
  within the current limit (3.21 A), 0 with torque off; and the friction along the cable
  (sheath and eyelets) is set from the last cable tension: constant + 15 % capstan share;
- outputs: the backbone, tip pose and velocity, the ET tip, contacts of the FOB with the
  airway (walls, cords, epiglottis) or with the mouthpiece (count, total and largest normal
  force, by ``mj_contactForce``), the ET tube's wall contacts (it is kinematic: overlap by
  ``mj_geomDistance`` times a soft-wall stiffness, :meth:`SimWorld.et_contacts`), ground
  truth from :meth:`AirwayGeometry.locate`, and offscreen RGB + metric depth from the tip,
  mouthpiece and overview cameras and a cut-away - here (:meth:`SimWorld.render`) or from a
  snapshot on another thread (:meth:`SimWorld.render_state`, :class:`OffscreenView`).

No wall clock: time is ``steps * timestep``. All randomness (the rig's tendon slack and
friction spread) comes from a numpy Generator seeded at construction, so a seed gives the
same trajectory bit for bit. :meth:`place_along_airway` poses the FOB kinematically for
pictures only; physics tests drive it through its actuators. :class:`CentrelineAutopilot`
steers from ground truth, as a stand-in operator for tests, benchmarks and data collection.

Rendering needs an OpenGL context: ``MUJOCO_GL`` defaults to ``egl`` here (headless; set it
before importing to use another backend).
"""

from __future__ import annotations

import copy
import functools
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Literal

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco

from bris.schemas.messages import Zone
from bris.services.sim.airway import (
    AirwayGeometry,
    AirwayLocation,
    AirwaySpec,
    ZoneThresholds,
    build_geometry,
)
from bris.services.sim.mjcf import (
    FobParams,
    MjcfDocument,
    ServoParams,
    build_mjcf,
)
from bris.services.sim.sensors import ContactSummary, GroundTruth

Camera = Literal["tip", "mouthpiece", "overview", "cutaway"]
CAMERAS: tuple[Camera, ...] = ("tip", "mouthpiece", "overview", "cutaway")
N_TENDONS = 4


@dataclass(frozen=True)
class TipState:
    """The FOB tip (distal face) in the airway frame."""

    position_m: np.ndarray  # (3,)
    rotation: np.ndarray  # (3, 3) columns: link x (image left), y (image up), z (forward)
    velocity_m_s: np.ndarray  # (3,)
    angular_velocity_rad_s: np.ndarray  # (3,)

    @property
    def forward(self) -> np.ndarray:
        out: np.ndarray = self.rotation[:, 2]
        return out

    @property
    def image_up(self) -> np.ndarray:
        out: np.ndarray = self.rotation[:, 1]
        return out

    @property
    def image_right(self) -> np.ndarray:
        out: np.ndarray = -self.rotation[:, 0]
        return out


@dataclass(frozen=True)
class ServoState:
    position_rad: float  # cable wound in is positive
    velocity_rad_s: float
    current_a: float
    tension_n: float  # cable tension (not something the servo reports)


@dataclass
class _Axis:
    """A lead-screw axis: the commanded position (or a velocity integrated into one), and the
    set point that follows it at no more than ``max_speed_m_s`` (the screw's top speed)."""

    goal_m: float
    low_m: float
    high_m: float
    max_speed_m_s: float
    velocity_m_s: float = 0.0
    target_m: float = 0.0

    def advance(self, dt_s: float) -> None:
        if self.velocity_m_s:
            speed = max(-self.max_speed_m_s, min(self.max_speed_m_s, self.velocity_m_s))
            self.goal_m = min(self.high_m, max(self.low_m, self.goal_m + speed * dt_s))
        error = self.goal_m - self.target_m
        if error:
            move = self.max_speed_m_s * dt_s
            self.target_m += max(-move, min(move, error))


#: The FOB carriage counts as stalled at this fraction of the screw's force limit.
STALL_FRACTION = 0.99
#: The rig's geometry: with both axes at zero the ET tube's tip sits this far behind the
#: FOB's tip, so it comes into the FOB camera's view once the ET axis is this far ahead.
ET_HOME_GAP_M = 0.02
#: The ET tube's track is the FOB tip's path sampled every this much of insertion.
TRACK_STEP_M = 0.001


class SimWorld:
    """The rig in MuJoCo. Deterministic for a seed; see the module docstring."""

    def __init__(
        self,
        spec: AirwaySpec,
        seed: int,
        timestep_s: float = 0.002,
        fob: FobParams | None = None,
        servo: ServoParams | None = None,
    ) -> None:
        self.spec = spec
        self.seed = seed
        self.document: MjcfDocument = _document(spec, fob, servo, timestep_s)
        self.geometry: AirwayGeometry = self.document.layout.geometry
        self.fob = self.document.fob
        self.servo = self.document.servo
        self.model = mujoco.MjModel.from_xml_string(self.document.xml, self.document.assets)
        self.data = mujoco.MjData(self.model)
        self.rng = np.random.default_rng(seed)
        self.zones = ZoneThresholds()
        self._timestep = float(self.model.opt.timestep)
        self._steps = 0
        m = self.model
        name = mujoco.mj_name2id
        obj = mujoco.mjtObj
        self._link_body = np.array(
            [name(m, obj.mjOBJ_BODY, n) for n in self.document.link_names], dtype=np.int64
        )
        self._link_s = np.concatenate(([0.0], np.cumsum(self.document.link_lengths_m)))
        self._tip_body = int(self._link_body[-1])
        self._tip_site = name(m, obj.mjOBJ_SITE, "tip_end")
        self._insert_joint = name(m, obj.mjOBJ_JOINT, "fob_insert")
        self._insert_qpos = int(m.jnt_qposadr[self._insert_joint])
        self._insert_dof = int(m.jnt_dofadr[self._insert_joint])
        self._insert_act = name(m, obj.mjOBJ_ACTUATOR, "fob_insert")
        rotor_joints = [name(m, obj.mjOBJ_JOINT, f"rotor_{i}") for i in range(N_TENDONS)]
        self._rotor_qpos = np.array([m.jnt_qposadr[j] for j in rotor_joints], dtype=np.int64)
        self._rotor_dof = np.array([m.jnt_dofadr[j] for j in rotor_joints], dtype=np.int64)
        self._servo_act = np.array(
            [name(m, obj.mjOBJ_ACTUATOR, f"servo_{i}") for i in range(N_TENDONS)], dtype=np.int64
        )

        self._cable = np.array(
            [name(m, obj.mjOBJ_TENDON, f"cable_{i}") for i in range(N_TENDONS)], dtype=np.int64
        )
        self._tension_adr = np.array(
            [m.sensor_adr[name(m, obj.mjOBJ_SENSOR, f"tension_{i}")] for i in range(N_TENDONS)],
            dtype=np.int64,
        )

        hinge_ids = [name(m, obj.mjOBJ_JOINT, n) for n in self.document.hinge_names]
        self._hinge_qpos = np.array([m.jnt_qposadr[j] for j in hinge_ids], dtype=np.int64)
        links = set(self._link_body.tolist())
        self._fob_geoms = frozenset(
            int(g) for g in range(m.ngeom) if int(m.geom_bodyid[g]) in links
        )
        names = [mujoco.mj_id2name(m, obj.mjOBJ_GEOM, g) or "" for g in range(m.ngeom)]
        self._airway_geoms = frozenset(
            g
            for g, n in enumerate(names)
            if n.startswith(("wall_", "cord_", "arytenoid_")) or n == "epiglottis"
        )
        self._mouthpiece_geoms = frozenset(
            g for g, n in enumerate(names) if n.startswith("mouthpiece_")
        )
        et_bodies = [name(m, obj.mjOBJ_BODY, n) for n in self.document.et_segment_names]
        self._et_mocap = np.array([m.body_mocapid[b] for b in et_bodies], dtype=np.int64)
        # The ET tube is kinematic (mocap, no collision in the physics): its wall contacts are
        # measured on demand, geom by geom (et_contacts), against these static geoms.
        self._et_geoms = np.array(
            [next(g for g in range(m.ngeom) if int(m.geom_bodyid[g]) == b) for b in et_bodies],
            dtype=np.int64,
        )
        collides = {g for g in range(m.ngeom) if m.geom_contype[g] or m.geom_conaffinity[g]}
        self._static_sets = {
            "airway": np.array(sorted(self._airway_geoms & collides), dtype=np.int64),
            "mouthpiece": np.array(sorted(self._mouthpiece_geoms & collides), dtype=np.int64),
        }
        # The rig's spread: each cable's slack and sheath friction differ a little.
        spread = self.rng.uniform(-1.0, 1.0, size=(N_TENDONS, 2))
        self.tendon_slack_m = self.fob.tendon_slack_m * (1.0 + 0.3 * spread[:, 0])
        for i in range(N_TENDONS):
            rest = self.document.tendon_rest_lengths_m[i]
            m.tendon_range[self._cable[i]] = (0.0, rest + float(self.tendon_slack_m[i]))
        self._friction_scale = 1.0 + 0.1 * spread[:, 1]
        self._base_friction_n = (
            self.servo.coulomb_friction_n_m / self.servo.pulley_radius_m
            + self.servo.sheath_friction_n
            + self.fob.tendon_frictionloss_n
        )
        #: Top speed of either lead screw, m/s.
        self.axis_max_speed_m_s = 0.05
        #: ET tip at axis 0: this far behind the FOB tip at its axis 0, along the FOB.
        self.et_home_gap_m = ET_HOME_GAP_M
        self._renderer: _Renderer | None = None
        self._chain_paths: dict[str, _ChainPath] = {}
        self.reset()
        self._static_xpos = {k: self.data.geom_xpos[v].copy() for k, v in self._static_sets.items()}

    def reset(self) -> None:
        """Back to the state at construction (the same rig: its seeded spread stays)."""
        mujoco.mj_resetData(self.model, self.data)
        self._steps = 0
        self._goal_current = np.zeros(N_TENDONS)
        self._torque_on = [False] * N_TENDONS
        self._current = np.zeros(N_TENDONS)
        low, high = self.fob.insertion_range_m
        self._fob_axis = _Axis(0.0, low, high, self.axis_max_speed_m_s)
        self._et_axis = _Axis(0.0, -0.01, 0.35, self.axis_max_speed_m_s)
        self.data.ctrl[self._insert_act] = 0.0
        mujoco.mj_forward(self.model, self.data)
        #: (FOB axis position, tip position) each time the FOB went deeper than before: the
        #: track the ET tube follows once it is past the FOB's tip.
        self._tip_track: list[tuple[float, np.ndarray]] = []
        self._deepest: tuple[float, np.ndarray] = (-math.inf, np.zeros(3))
        #: the tip's forward direction at the deepest point: the track goes on straight there
        self._deepest_forward = np.array([1.0, 0.0, 0.0])
        self._record_track()

    def _record_track(self) -> None:
        depth = float(self.data.qpos[self._insert_qpos])
        deeper = depth > self._deepest[0]
        if not self._tip_track or depth > self._tip_track[-1][0] + TRACK_STEP_M:
            self._tip_track.append((depth, self.data.site_xpos[self._tip_site].copy()))
            self._deepest = self._tip_track[-1]
        elif deeper:
            # the deepest point, between samples: the track reaches as far as the tip went
            self._deepest = (depth, self.data.site_xpos[self._tip_site].copy())
        if deeper:
            self._deepest_forward = self.data.xmat[self._tip_body].reshape(3, 3)[:, 2].copy()

    # ------------------------------------------------------------------ time and stepping
    @property
    def timestep_s(self) -> float:
        return self._timestep

    @property
    def time_s(self) -> float:
        return self._steps * self._timestep

    @property
    def steps(self) -> int:
        return self._steps

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps."""
        m, d = self.model, self.data
        servo = self.servo
        # Per step: the lead-screw set points, each servo's current as its H-bridge can drive
        # it (|I R + Ke w| <= V, |I| <= the current limit; 0 with torque off) and the sheath
        # friction from the last cable tension. Plain floats: this loop runs at 500 Hz.
        limit = servo.current_limit_a
        goals = [
            max(-limit, min(limit, float(g))) if on else 0.0
            for g, on in zip(self._goal_current, self._torque_on, strict=True)
        ]
        emf_gain = -servo.back_emf_v_s_rad / servo.winding_resistance_ohm / servo.pulley_radius_m
        headroom = servo.supply_voltage_v / servo.winding_resistance_ohm
        ratio = servo.sheath_friction_ratio
        friction = [
            (float(scale), float(scale) * self._base_friction_n) for scale in self._friction_scale
        ]
        dofs = [int(i) for i in self._rotor_dof]
        acts = [int(i) for i in self._servo_act]
        sensors = [int(i) for i in self._tension_adr]
        qvel, ctrl, sensordata, frictionloss = d.qvel, d.ctrl, d.sensordata, m.dof_frictionloss
        fob_axis, et_axis, dt, insert = (
            self._fob_axis,
            self._et_axis,
            self._timestep,
            self._insert_act,
        )
        currents = [0.0] * N_TENDONS
        for _ in range(n):
            fob_axis.advance(dt)
            et_axis.advance(dt)
            ctrl[insert] = fob_axis.target_m
            for i in range(N_TENDONS):
                goal = goals[i]
                if goal:
                    emf = emf_gain * qvel[dofs[i]]  # back-EMF current, A
                    goal = max(-headroom - emf, min(headroom - emf, goal))
                currents[i] = goal
                ctrl[acts[i]] = goal
                scale, base = friction[i]
                frictionloss[dofs[i]] = base + scale * ratio * abs(sensordata[sensors[i]])
            mujoco.mj_step(m, d)
            self._steps += 1
        self._current = np.array(currents)
        self._record_track()

    # ------------------------------------------------------------------ inputs
    def set_insertion_target(self, position_m: float) -> None:
        """FOB lead screw: go to ``position_m`` (m past home; + inserts)."""
        axis = self._fob_axis
        axis.velocity_m_s = 0.0
        axis.goal_m = min(axis.high_m, max(axis.low_m, position_m))

    def set_insertion_velocity(self, velocity_m_s: float) -> None:
        """FOB lead screw: run at ``velocity_m_s`` until a position target or 0."""
        self._fob_axis.velocity_m_s = velocity_m_s

    def set_et_target(self, position_m: float) -> None:
        """ET lead screw: go to ``position_m`` (m past its home; + advances the tube)."""
        axis = self._et_axis
        axis.velocity_m_s = 0.0
        axis.goal_m = min(axis.high_m, max(axis.low_m, position_m))

    def set_et_velocity(self, velocity_m_s: float) -> None:
        self._et_axis.velocity_m_s = velocity_m_s

    @property
    def insertion_m(self) -> float:
        """Present FOB axis position (m)."""
        return float(self.data.qpos[self._insert_qpos])

    @property
    def insertion_target_m(self) -> float:
        """The FOB carriage's set point now (it follows the goal at the screw's top speed)."""
        return self._fob_axis.target_m

    @property
    def carriage_force_n(self) -> float:
        """The FOB lead screw's push on the carriage now (N; + inserts). It saturates at the
        screw's stall force, ``fob.carriage_force_limit_n``."""
        return float(self.data.actuator_force[self._insert_act])

    @property
    def carriage_stalled(self) -> bool:
        """Whether the FOB lead screw pushes (or pulls) with all it has: a stepper there
        loses steps."""
        return abs(self.carriage_force_n) >= STALL_FRACTION * self.fob.carriage_force_limit_n

    @property
    def et_position_m(self) -> float:
        """Present ET axis position (m; the tube is driven kinematically)."""
        return self._et_axis.target_m

    def set_goal_current(self, index: int, amps: float) -> None:
        """Servo ``index`` (0 up, 1 right, 2 down, 3 left): goal current; + winds the cable."""
        self._goal_current[index] = float(amps)

    def set_goal_torque(self, index: int, torque_n_m: float) -> None:
        """Goal current for an output torque, ``I = tau / Kt``."""
        self.set_goal_current(index, torque_n_m / self.servo.torque_constant_n_m_a)

    def set_torque_enabled(self, index: int, enabled: bool) -> None:
        self._torque_on[index] = bool(enabled)

    def servo_state(self, index: int) -> tuple[float, float, float]:
        """(present position rad, velocity rad/s, current A) of servo ``index``."""
        state = self.servo_full_state(index)
        return state.position_rad, state.velocity_rad_s, state.current_a

    def servo_full_state(self, index: int) -> ServoState:
        r = self.servo.pulley_radius_m
        return ServoState(
            position_rad=float(-self.data.qpos[self._rotor_qpos[index]] / r),
            velocity_rad_s=float(-self.data.qvel[self._rotor_dof[index]] / r),
            current_a=float(self._current[index]),
            tension_n=float(abs(self.data.sensordata[self._tension_adr[index]])),
        )

    # ------------------------------------------------------------------ outputs
    def _nodes_m(self) -> np.ndarray:
        nodes = self.data.xpos[self._link_body]
        out: np.ndarray = np.vstack([nodes, self.data.site_xpos[self._tip_site]])
        return out

    def backbone_m(self, count: int = 48, length_m: float | None = None) -> np.ndarray:
        """``count`` points along the distal ``length_m`` of the FOB, proximal -> distal."""
        length = self.document.shape_sensor_length_m if length_m is None else length_m
        total = float(self._link_s[-1])
        s = np.linspace(total - length, total, count)
        return _polyline_at(self._nodes_m(), self._link_s, s)

    def centreline_m(self) -> tuple[np.ndarray, np.ndarray]:
        """The whole simulated FOB as nodes (proximal -> distal) and their arc lengths."""
        return self._nodes_m(), self._link_s.copy()

    def tip_state(self) -> TipState:
        velocity = np.zeros(6)
        mujoco.mj_objectVelocity(
            self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, self._tip_site, velocity, 0
        )
        return TipState(
            position_m=self.data.site_xpos[self._tip_site].copy(),
            rotation=self.data.xmat[self._tip_body].reshape(3, 3).copy(),
            velocity_m_s=velocity[3:].copy(),
            angular_velocity_rad_s=velocity[:3].copy(),
        )

    def et_tip_arclength_m(self) -> float:
        """The ET tip's arc length along the simulated FOB, from its proximal end."""
        total = float(self._link_s[-1])
        return total - self.et_home_gap_m + self._et_axis.target_m - self.insertion_m

    def et_tip_position_m(self) -> np.ndarray:
        """The ET tip: the FOB centreline point at the ET axis' arc length (straight on past
        the FOB tip)."""
        s = self.et_tip_arclength_m()
        nodes = self._nodes_m()
        total = float(self._link_s[-1])
        if s <= total:
            out: np.ndarray = _polyline_at(nodes, self._link_s, np.array([max(0.0, s)]))[0]
            return out
        # Past the FOB's tip the tube lies on the track the tip made on its way in (the FOB
        # withdrawn through it, or the tube railroaded beyond it), then straight on from the
        # deepest point the tip reached, the way the tip pointed there (not from where the
        # withdrawn FOB's tip is now: the tube does not follow it back round the bend).
        along = s - total + self.insertion_m  # the FOB axis position that tip track needs
        track = self._tip_track
        if track and self._deepest[0] > track[-1][0]:
            track = [*track, self._deepest]
        if track and along <= track[-1][0]:
            depths = np.array([t[0] for t in track])
            points = np.array([t[1] for t in track])
            on_track: np.ndarray = np.array(
                [np.interp(along, depths, points[:, k]) for k in range(3)]
            )
            return on_track
        if track:
            last_depth, last_point = track[-1]
            ahead: np.ndarray = last_point + (along - last_depth) * self._deepest_forward
            return ahead
        forward = self.data.xmat[self._tip_body].reshape(3, 3)[:, 2]
        beyond: np.ndarray = nodes[-1] + (s - total) * forward
        return beyond

    def contacts(self, against: Literal["airway", "mouthpiece"] = "airway") -> ContactSummary:
        """Contacts of the FOB with the airway (walls, cords, epiglottis) or with the
        mouthpiece channel now: count and normal forces (N)."""
        d = self.data
        n = d.ncon
        if n == 0:
            return ContactSummary(count=0, total_normal_n=0.0, max_normal_n=0.0)
        con = d.contact  # each attribute access builds an array: read each once, as lists
        geom1, geom2 = con.geom1[:n].tolist(), con.geom2[:n].tolist()
        fob = self._fob_geoms
        other = self._airway_geoms if against == "airway" else self._mouthpiece_geoms
        chosen = [
            i
            for i, (g1, g2) in enumerate(zip(geom1, geom2, strict=True))
            if (g1 in fob and g2 in other) or (g2 in fob and g1 in other)
        ]
        if not chosen:
            return ContactSummary(count=0, total_normal_n=0.0, max_normal_n=0.0)
        normals: list[float] = []
        if self.model.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL:
            # mj_contactForce's normal force: the sum of the contact's pyramid edge forces
            # (one row for a frictionless contact)
            address, dim = con.efc_address[:n].tolist(), con.dim[:n].tolist()
            force = d.efc_force
            for i in chosen:
                a = address[i]
                rows = 2 * (dim[i] - 1) if dim[i] > 1 else 1
                normals.append(abs(float(force[a : a + rows].sum())) if a >= 0 else 0.0)
        else:
            out = np.zeros(6)
            for i in chosen:
                mujoco.mj_contactForce(self.model, d, i, out)
                normals.append(abs(float(out[0])))
        return ContactSummary(
            count=len(chosen), total_normal_n=math.fsum(normals), max_normal_n=max(normals)
        )

    def et_contacts(self, against: Literal["airway", "mouthpiece"] = "airway") -> ContactSummary:
        """Contacts of the ET tube with the airway (walls, cords, epiglottis) or with the
        mouthpiece channel now: count (segment-wall pairs that overlap) and normal forces (N).

        The tube is kinematic - it rides on the FOB, driven by its lead screw - so MuJoCo's
        solver gives it no contact forces; the overlap of each tube segment (its outer
        surface, OD ``et_outer_diameter_m``) with each wall geom comes from
        ``mj_geomDistance``, and the force is what the soft wall (``et_wall_stiffness_n_m``)
        pushes back with at that depth. Nothing of it acts on the physics."""
        m, d = self.model, self.data
        self._place_et_segments()
        stiffness = self.fob.et_wall_stiffness_n_m
        walls = self._static_sets[against]
        centres = self._static_xpos[against]
        reach = m.geom_rbound[walls]
        count, total, largest = 0, 0.0, 0.0
        quat_mat = np.zeros(9)
        positions = d.mocap_pos[self._et_mocap]
        gap = np.linalg.norm(centres[None, :, :] - positions[:, None, :], axis=2)
        near = gap < reach[None, :] + m.geom_rbound[self._et_geoms][:, None]
        for j in np.flatnonzero(near.any(axis=1)):
            body, geom = int(self._et_mocap[j]), int(self._et_geoms[j])
            mujoco.mju_quat2Mat(quat_mat, d.mocap_quat[body])
            d.geom_xpos[geom] = d.mocap_pos[body]  # the segment's geom sits at its body origin
            d.geom_xmat[geom] = quat_mat
            for wall in walls[near[j]]:
                distance = mujoco.mj_geomDistance(m, d, geom, int(wall), 0.0, None)
                if distance < 0.0:
                    force = stiffness * -distance
                    count += 1
                    total += force
                    largest = max(largest, force)
        return ContactSummary(count=count, total_normal_n=total, max_normal_n=largest)

    def locate(self, point_m: np.ndarray) -> AirwayLocation:
        return self.geometry.locate(point_m)

    def zone_of(self, location: AirwayLocation) -> Zone:
        g = self.geometry
        return self.zones.classify(location, g.carina_s_m - g.trachea_start_s_m)

    def lumen_target_m(self, lookahead_m: float = 0.015) -> np.ndarray:
        """The airway centreline point ``lookahead_m`` ahead of the tip (beyond the carina,
        along the tracheal axis): where an operator who knows the anatomy would aim."""
        tip = self.data.site_xpos[self._tip_site]
        return self._lumen_target_from(self.geometry.locate(tip), lookahead_m)

    def _lumen_target_from(self, where: AirwayLocation, lookahead_m: float) -> np.ndarray:
        """:meth:`lumen_target_m` for the tip located at ``where``."""
        g = self.geometry
        ahead = (where.s_m if where.path == "main" else g.carina_s_m) + lookahead_m
        if ahead <= g.carina_s_m:
            return np.asarray(g.point_at(ahead), dtype=np.float64)
        return np.asarray(g.carina_m + (ahead - g.carina_s_m) * g.axis, dtype=np.float64)

    def lumen_direction_cam(self, lookahead_m: float = 0.015) -> np.ndarray:
        """Unit vector to :meth:`lumen_target_m` in the tip camera's frame (x right, y down,
        z forward)."""
        tip = self.tip_state()
        direction = self.lumen_target_m(lookahead_m) - tip.position_m
        direction = direction / max(float(np.linalg.norm(direction)), 1e-9)
        return np.array(
            [
                float(direction @ tip.image_right),
                -float(direction @ tip.image_up),
                float(direction @ tip.forward),
            ]
        )

    def truth(self, include_et: bool = False) -> GroundTruth:
        """Ground truth now; with ``include_et`` also the ET tube's wall contacts (measured
        on demand, about a millisecond: off by default for lockstep loops)."""
        tip = self.data.site_xpos[self._tip_site].copy()
        where = self.geometry.locate(tip)
        et_tip = self.et_tip_position_m()
        et_where = self.geometry.locate(et_tip)
        return GroundTruth(
            time_s=self.time_s,
            tip_position_m=tip,
            tip_location=where,
            zone=self.zone_of(where),
            et_tip_position_m=et_tip,
            et_location=et_where,
            contacts=self.contacts(),
            carina_m=self.geometry.carina_m.copy(),
            et_contacts=self.et_contacts() if include_et else None,
            lumen_direction_cam=self.lumen_direction_cam(),
        )

    # ------------------------------------------------------------------ pictures
    def place_along_airway(
        self,
        tip_s_m: float,
        branch: Literal["main", "right_bronchus", "left_bronchus", "oesophagus"] = "main",
        et_behind_tip_m: float = 0.04,
    ) -> None:
        """Pose the FOB kinematically along the airway, its tip ``tip_s_m`` along the main
        centreline (or that far into ``branch`` past its start). For pictures only: it sets
        joint positions directly, which is not physics."""
        chain = self._chain_path(branch)
        path = chain.path
        total = float(self._link_s[-1])
        lengths = np.diff(self._link_s)
        target = tip_s_m
        if branch != "main":
            # arc along the path (from the incisors) of the branch point tip_s_m past its start
            b = self.geometry.branch(branch)
            nearest = int(np.argmin(np.linalg.norm(path - b.point(tip_s_m), axis=1)))
            target = float(chain.arc[nearest]) - chain.incisor
        nodes = _solve_chain_base(chain, target, lengths, total)
        home_base_x = self.fob.home_tip_x_m + total
        self.data.qpos[self._insert_qpos] = home_base_x - nodes[0][0]
        here = float(self.data.qpos[self._insert_qpos])
        self._fob_axis.target_m = self._fob_axis.goal_m = here
        self._fob_axis.velocity_m_s = 0.0
        self.data.ctrl[self._insert_act] = here
        self.data.qpos[self._hinge_qpos] = _hinge_angles(nodes, self._link_s)
        self.data.qvel[:] = 0.0
        # the ET tip et_behind_tip_m behind the FOB tip
        et = self.insertion_m + self.et_home_gap_m - et_behind_tip_m
        self._et_axis.target_m = self._et_axis.goal_m = et
        self._et_axis.velocity_m_s = 0.0
        mujoco.mj_forward(self.model, self.data)

    def _chain_path(self, branch: str) -> _ChainPath:
        """The path the chain is laid on for ``branch`` (built once per world)."""
        cached = self._chain_paths.get(branch)
        if cached is None:
            cached = self._chain_paths[branch] = _ChainPath(self._path(branch))
        return cached

    def _path(self, branch: str) -> np.ndarray:
        g = self.geometry
        outside = np.array([[x, 0.0, 0.0] for x in np.arange(0.6, 0.0, -0.001)])
        main = g.centreline_m
        if branch == "main":
            return np.vstack([outside, main])
        if branch == "oesophagus":
            b = g.branch("oesophagus")
            lumen = self.document.layout.lumen("oesophagus")
            start = lumen.centre_m[0]
            cut = int(np.argmin(np.linalg.norm(main - start, axis=1))) - 25
            bridge = _bezier(main[cut], main[cut] + 0.012 * g.axis, start + 0.004 * b.direction)
            t = np.arange(0.004, lumen.s_m[-1], 0.001)
            return np.vstack([outside, main[:cut], bridge, start + t[:, None] * b.direction])
        lumen = self.document.layout.lumen(branch)
        direction = lumen.tangent[-1]
        cut = len(main) - 1 - 22
        join_k = int(np.searchsorted(lumen.s_m, lumen.s_m[0] + 0.02))
        bridge = _bezier(main[cut], main[cut] + 0.012 * g.axis, lumen.centre_m[join_k])
        beyond = lumen.centre_m[-1] + np.arange(0.001, 0.05, 0.001)[:, None] * direction
        return np.vstack([outside, main[:cut], bridge, lumen.centre_m[join_k + 1 :], beyond])

    def render(
        self, camera: Camera = "tip", width: int = 256, height: int = 256
    ) -> tuple[np.ndarray, np.ndarray]:
        """RGB (uint8, H x W x 3) and depth (float32 metres along the view axis, H x W)."""
        if self._renderer is None:
            self._renderer = _Renderer(self.model)
        self._place_et_segments()
        return self._renderer.render(self.data, camera, width, height)

    def render_rgb(self, camera: Camera = "tip", width: int = 256, height: int = 256) -> np.ndarray:
        """RGB only (uint8, H x W x 3), as :meth:`render` gives it: reading back and
        converting the depth buffer costs as much again on a CPU renderer."""
        if self._renderer is None:
            self._renderer = _Renderer(self.model)
        self._place_et_segments()
        return self._renderer.render_rgb(self.data, camera, width, height)

    def render_state(self) -> RenderState:
        """What a picture of the rig now needs, copied: for rendering elsewhere (another
        thread, an :class:`OffscreenView`) while the physics goes on."""
        self._place_et_segments()
        d = self.data
        return RenderState(
            time_s=self.time_s,
            qpos=d.qpos.copy(),
            mocap_pos=d.mocap_pos.copy(),
            mocap_quat=d.mocap_quat.copy(),
        )

    def _place_et_segments(self) -> None:
        """Move the ET tube's drawn segments (mocap bodies) onto the FOB behind the ET tip."""
        seg = self.fob.et_segment_length_m
        count = len(self._et_mocap)
        tip_s = self.et_tip_arclength_m()
        nodes = self._nodes_m()
        total = float(self._link_s[-1])
        forward = self.data.xmat[self._tip_body].reshape(3, 3)[:, 2]
        mids = tip_s - (np.arange(count) + 0.5) * seg
        s = np.concatenate([mids - 0.5 * seg, mids, mids + 0.5 * seg])
        points = _polyline_at(nodes, self._link_s, np.clip(s, 0.0, total))
        beyond = np.maximum(s - total, 0.0)
        points = points + beyond[:, None] * forward[None, :]
        back, mid, front = points[:count], points[count : 2 * count], points[2 * count :]
        axes = front - back
        norms = np.linalg.norm(axes, axis=1, keepdims=True)
        axes = np.where(norms > 1e-9, axes / np.maximum(norms, 1e-12), forward)
        self.data.mocap_pos[self._et_mocap] = mid
        self.data.mocap_quat[self._et_mocap] = _quats_z_to(axes)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> SimWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- helpers ----------------------------------------------------------------------------------


@functools.lru_cache(maxsize=4)
def _document(
    spec: AirwaySpec, fob: FobParams | None, servo: ServoParams | None, timestep_s: float
) -> MjcfDocument:
    """The MJCF of a rig (pure and deterministic, so worlds of one spec share it)."""
    return build_mjcf(build_geometry(spec), fob, servo, timestep_s)


def _polyline_at(nodes: np.ndarray, node_s: np.ndarray, s: np.ndarray) -> np.ndarray:
    out: np.ndarray = np.stack([np.interp(s, node_s, nodes[:, k]) for k in range(3)], axis=1)
    return out


def _rot_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _hinge_angles(nodes: np.ndarray, link_s: np.ndarray) -> np.ndarray:
    """Hinge (x, y) angles per link 1..n that point link i from node i to node i + 1."""
    count = len(link_s) - 1  # links
    rotation = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    out = []
    for i in range(1, count):
        direction = nodes[i + 1] - nodes[i]
        local = rotation.T @ (direction / np.linalg.norm(direction))
        beta = math.asin(max(-1.0, min(1.0, float(local[0]))))
        alpha = math.atan2(-float(local[1]), float(local[2]))
        out.extend([alpha, beta])
        rotation = rotation @ _rot_x(alpha) @ _rot_y(beta)
    return np.array(out)


def _walk_chain(path: np.ndarray, base_s: float, lengths: np.ndarray) -> tuple[np.ndarray, float]:
    """Chain nodes on ``path`` (polyline, 1 mm steps from outside the mouth) with the base at
    arc ``base_s`` from the incisors, each node a link length (chord) beyond the last; and the
    tip's arc from the incisors."""
    return _ChainPath(path).walk(base_s, lengths)


#: :meth:`SimWorld.place_along_airway` lays the chain's tip within this of its target arc.
PLACE_TOLERANCE_M = 1e-9


def _solve_chain_base(
    chain: _ChainPath, target_m: float, lengths: np.ndarray, total_m: float
) -> np.ndarray:
    """Chain nodes with the tip at arc ``target_m`` (from the incisors) along the path.

    The tip's arc grows with the base's almost one for one (the links are chords of a gently
    curved path), so a secant iteration from "chords = arcs" lands within
    :data:`PLACE_TOLERANCE_M` in a few walks; where it does not (the tip off the path's end)
    a bisection over the same bracket as before decides."""
    low, high = target_m - total_m - 0.05, target_m - 0.5 * total_m
    base = min(high, max(low, target_m - total_m))
    nodes, reached = chain.walk(base, lengths)
    previous: tuple[float, float] | None = None
    for _ in range(12):
        error = reached - target_m
        if abs(error) <= PLACE_TOLERANCE_M:
            return nodes
        slope = 1.0
        if previous is not None and previous[0] != base:
            slope = (reached - previous[1]) / (base - previous[0])
            if not 0.5 <= slope <= 2.0:
                break  # not the smooth, monotonic case: bisect
        previous = (base, reached)
        base = min(high, max(low, base - error / slope))
        nodes, reached = chain.walk(base, lengths)
    for _ in range(60):
        base = 0.5 * (low + high)
        nodes, reached = chain.walk(base, lengths)
        if reached < target_m:
            low = base
        else:
            high = base
    return nodes


class _ChainPath:
    """A polyline the FOB chain is laid on (:meth:`SimWorld.place_along_airway`), with its
    arc lengths precomputed: :meth:`walk` lays the nodes, each a chord of its link's length
    beyond the last, solving each chord on its path segment in closed form."""

    def __init__(self, path: np.ndarray) -> None:
        self.path = path
        self.seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        self.arc = np.concatenate(([0.0], np.cumsum(self.seg)))
        self.incisor = float(self.arc[int(np.argmin(np.linalg.norm(path, axis=1)))])
        #: plain floats: the walk is a short scalar loop
        self._points: list[list[float]] = path.tolist()

    def walk(self, base_s: float, lengths: np.ndarray) -> tuple[np.ndarray, float]:
        path, arc, seg, pts = self.path, self.arc, self.seg, self._points
        last = len(path) - 1
        s = base_s + self.incisor
        index = int(np.searchsorted(arc, s))
        node: list[float] = _polyline_at(path, arc, np.array([s]))[0].tolist()
        nodes = [node]
        for length in lengths.tolist():
            px, py, pz = node
            limit = length * length

            def far2(k: int, px: float = px, py: float = py, pz: float = pz) -> float:
                q = pts[k]
                return (q[0] - px) ** 2 + (q[1] - py) ** 2 + (q[2] - pz) ** 2

            while index < last and far2(index) < limit:
                index += 1
            k = max(index - 1, 0)
            a, b = pts[k], pts[index]
            # |a + t (b - a) - node| = length: the larger root of a convex quadratic in t,
            # which is negative at t = 0 and not at t = 1 (the segment crosses the sphere).
            dx, dy, dz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
            ex, ey, ez = a[0] - px, a[1] - py, a[2] - pz
            qa = dx * dx + dy * dy + dz * dz
            qb = 2.0 * (dx * ex + dy * ey + dz * ez)
            qc = ex * ex + ey * ey + ez * ez - limit
            if qa > 0.0 and qc < 0.0 and qa + qb + qc >= 0.0:
                t = (-qb + math.sqrt(qb * qb - 4.0 * qa * qc)) / (2.0 * qa)
                t = min(1.0, max(0.0, t))
            else:  # off the end of the path, or a degenerate segment: as far as it goes
                t = _chord_bisect(a, b, node, length)
            new = [a[0] + t * dx, a[1] + t * dy, a[2] + t * dz]
            gap = math.dist(new, node)
            if gap < 0.5 * length:  # ran off the path: go straight
                if len(nodes) > 1:
                    prev = nodes[-2]
                    direction = [node[i] - prev[i] for i in range(3)]
                else:
                    direction = [-1.0, 0.0, 0.0]
                norm = math.sqrt(sum(c * c for c in direction))
                new = [node[i] + length * direction[i] / norm for i in range(3)]
            nodes.append(new)
            node = new
            s = float(arc[k] + t * seg[min(k, len(seg) - 1)])
        return np.array(nodes), s - self.incisor


def _chord_bisect(a: list[float], b: list[float], node: list[float], length: float) -> float:
    """The largest ``t`` in [0, 1) found by bisection with ``|a + t (b - a) - node| < length``
    (the general case of :meth:`_ChainPath.walk`'s closed form)."""
    lo, hi = 0.0, 1.0
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        point = [a[i] + mid * (b[i] - a[i]) for i in range(3)]
        if math.dist(point, node) < length:
            lo = mid
        else:
            hi = mid
    return lo


def _bezier(a: np.ndarray, control: np.ndarray, b: np.ndarray, step_m: float = 0.001) -> np.ndarray:
    count = max(3, int(np.linalg.norm(b - a) / step_m))
    t = np.linspace(0.0, 1.0, count)[1:-1, None]
    out: np.ndarray = (1 - t) ** 2 * a + 2 * (1 - t) * t * control + t**2 * b
    return out


def _quats_z_to(directions: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) turning +z onto each unit row of ``directions``."""
    c = directions[:, 2]
    # z x d = (-d_y, d_x, 0)
    q = np.stack([1.0 + c, -directions[:, 1], directions[:, 0], np.zeros_like(c)], axis=1)
    q[c < -0.999999] = (0.0, 1.0, 0.0, 0.0)
    out: np.ndarray = q / np.linalg.norm(q, axis=1, keepdims=True)
    return out


def _quat_z_to(direction: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) turning +z onto ``direction``."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, direction)
    c = float(z @ direction)
    if c < -0.999999:
        return np.array([0.0, 1.0, 0.0, 0.0])
    q = np.array([1.0 + c, v[0], v[1], v[2]])
    out: np.ndarray = q / np.linalg.norm(q)
    return out


@dataclass(frozen=True)
class RenderState:
    """The rig's pose at one instant, enough to render it (:meth:`SimWorld.render_state`)."""

    time_s: float
    qpos: np.ndarray
    mocap_pos: np.ndarray
    mocap_quat: np.ndarray


class OffscreenView:
    """Renders :class:`RenderState` snapshots of a world with its own copy of the model and
    data, so it can live on another thread than the physics. The GL context belongs to the
    thread that creates the view: create, render and close it on that one thread."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = copy.copy(model)  # lights are switched per camera: not the physics' model
        self.data = mujoco.MjData(self.model)
        self._renderer = _Renderer(self.model)

    def _pose(self, state: RenderState) -> None:
        m, d = self.model, self.data
        d.qpos[:] = state.qpos
        d.mocap_pos[:] = state.mocap_pos
        d.mocap_quat[:] = state.mocap_quat
        # positions, cameras and lights, cable paths: what the scene draws
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_camlight(m, d)
        mujoco.mj_tendon(m, d)

    def render(
        self, state: RenderState, camera: Camera = "tip", width: int = 256, height: int = 256
    ) -> tuple[np.ndarray, np.ndarray]:
        """RGB (uint8, H x W x 3) and depth (float32 metres), as :meth:`SimWorld.render`."""
        self._pose(state)
        return self._renderer.render(self.data, camera, width, height)

    def render_rgb(
        self, state: RenderState, camera: Camera = "tip", width: int = 256, height: int = 256
    ) -> np.ndarray:
        """RGB only, as :meth:`SimWorld.render_rgb`."""
        self._pose(state)
        return self._renderer.render_rgb(self.data, camera, width, height)

    def close(self) -> None:
        self._renderer.close()


class _Renderer:
    """Offscreen rendering of one model: one pass gives RGB and metric depth.

    The same steps as ``mujoco.Renderer`` (an EGL/OSMesa context, an offscreen MjrContext with
    reversed-Z depth), but RGB and depth are read back from one render."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        width, height = model.vis.global_.offwidth, model.vis.global_.offheight
        self._gl = mujoco.GLContext(width, height)
        self._gl.make_current()
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._context)
        self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=6000)
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._options: dict[str, mujoco.MjvOption] = {}
        self._lights = {
            n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_LIGHT, n)
            for n in ("tip_light", "mouthpiece_light", "overview_light")
        }
        for camera in CAMERAS:
            option = mujoco.MjvOption()
            option.flags[mujoco.mjtVisFlag.mjVIS_TENDON] = camera == "cutaway"
            option.geomgroup[:] = 0
            option.geomgroup[0] = 1
            option.geomgroup[1] = 1
            option.geomgroup[2] = 0 if camera == "cutaway" else 1
            option.sitegroup[:] = 0
            self._options[camera] = option

    def _draw(self, data: mujoco.MjData, camera: Camera, width: int, height: int) -> mujoco.MjrRect:
        """The scene drawn into the offscreen buffer; the rectangle to read back."""
        model = self.model
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(
                f"{width}x{height} exceeds the offscreen buffer "
                f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}"
            )
        fixed = "overview" if camera == "cutaway" else camera
        self._camera.fixedcamid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, fixed)
        model.light_active[self._lights["tip_light"]] = camera == "tip"
        model.light_active[self._lights["mouthpiece_light"]] = camera == "mouthpiece"
        model.light_active[self._lights["overview_light"]] = fixed == "overview"
        model.vis.headlight.active = int(fixed == "overview")
        self._gl.make_current()
        mujoco.mjv_updateScene(
            model,
            data,
            self._options[camera],
            None,
            self._camera,
            mujoco.mjtCatBit.mjCAT_ALL.value,
            self._scene,
        )
        rect = mujoco.MjrRect(0, 0, width, height)
        mujoco.mjr_render(rect, self._scene, self._context)
        return rect

    def render_rgb(
        self, data: mujoco.MjData, camera: Camera, width: int, height: int
    ) -> np.ndarray:
        rect = self._draw(data, camera, width, height)
        rgb = np.empty((height, width, 3), dtype=np.uint8)
        mujoco.mjr_readPixels(rgb, None, rect, self._context)
        return np.ascontiguousarray(np.flipud(rgb))

    def render(
        self, data: mujoco.MjData, camera: Camera, width: int, height: int
    ) -> tuple[np.ndarray, np.ndarray]:
        rect = self._draw(data, camera, width, height)
        rgb = np.empty((height, width, 3), dtype=np.uint8)
        depth = np.empty((height, width), dtype=np.float32)
        mujoco.mjr_readPixels(rgb, depth, rect, self._context)
        model = self.model
        extent = model.stat.extent
        near = np.float32(model.vis.map.znear * extent)
        far = np.float32(model.vis.map.zfar * extent)
        c_coef = -(far + near) / (far - near)
        d_coef = -(np.float32(2) * far * near) / (far - near)
        c_coef = np.float32(-0.5) * c_coef - np.float32(0.5)
        d_coef = np.float32(-0.5) * d_coef
        metric = (d_coef / (depth.astype(np.float64) + c_coef)).astype(np.float32)
        return np.ascontiguousarray(np.flipud(rgb)), np.ascontiguousarray(np.flipud(metric))

    def close(self) -> None:
        self._gl.free()


class CentrelineAutopilot:
    """Steers the FOB along the airway centreline from ground truth, as a stand-in operator
    for tests, benchmarks and data collection (not a controller of the rig: it reads what
    only the simulator knows).

    Every :meth:`update` it aims the tip at the centreline point ``lookahead_m`` ahead of
    where the tip is, turns the pointing error (in the tip camera frame) into a tendon
    current by PI control, and drives one tendon of each antagonist pair: the agonist gets
    ``pretension_a`` plus the command, the antagonist pays out at ``payout_a``.

    It steers only; the caller drives the insertion, at :meth:`insertion_speed_m_s` if it
    takes the pilot's advice (slower through the laryngeal inlet with ``approach_speed_m_s``).
    :meth:`for_airway` picks settings that suit the airway: the defaults get through the
    standard airway at 3 cm/s; in the constrained one (a 115° bend of 22 mm radius, the
    mouthpiece's exit 6-8 mm behind the centreline, the tongue in the view) they let the tip
    drop behind the larynx into the oesophagus (a misplacement, as it happens clinically), so
    there it steers harder and advises 1.5 cm/s from the mouthpiece's exit to 1 cm past the
    trachea's start: the tip then passes the glottis into the trachea. Further down the
    stiff shaft (Pebax 7233) forced round that tight bend stalls the carriage near its
    force limit (see docs/sim.md).
    """

    #: Settings :meth:`for_airway` uses for the constrained variant (tuned by insertion runs).
    CONSTRAINED_SETTINGS: Mapping[str, float] = MappingProxyType(
        {"kp_a_rad": 0.1, "ki_a_rad_s": 0.1, "limit_a": 0.2, "approach_speed_m_s": 0.015}
    )
    #: The approach window around the laryngeal inlet, m before the mouthpiece's exit and
    #: past the trachea's start.
    APPROACH_BEFORE_M = 0.01
    APPROACH_AFTER_M = 0.01

    @classmethod
    def for_airway(cls, world: SimWorld, **overrides: float) -> CentrelineAutopilot:
        """A pilot with settings suited to ``world``'s airway (the defaults but for the
        constrained variant), ``overrides`` on top."""
        settings: dict[str, float] = {}
        if world.spec.variant == "constrained":
            settings.update(cls.CONSTRAINED_SETTINGS)
        settings.update(overrides)
        return cls(world, **settings)

    def __init__(
        self,
        world: SimWorld,
        *,
        lookahead_m: float = 0.015,
        kp_a_rad: float = 0.03,
        ki_a_rad_s: float = 0.03,
        pretension_a: float = 0.02,
        payout_a: float = 0.05,
        limit_a: float = 0.1,
        approach_speed_m_s: float | None = None,
    ) -> None:
        self.world = world
        self.approach_speed_m_s = approach_speed_m_s
        self.lookahead_m = lookahead_m
        self.kp_a_rad = kp_a_rad
        self.ki_a_rad_s = ki_a_rad_s
        self.pretension_a = pretension_a
        self.payout_a = payout_a
        self.limit_a = limit_a
        self._integral = np.zeros(2)
        channel = world.document.layout.channel
        exit_point = channel.centre_m[-1]
        self._channel_exit_s = world.geometry.locate(exit_point).s_m
        for i in range(N_TENDONS):
            world.set_torque_enabled(i, True)

    def insertion_speed_m_s(self, nominal_m_s: float) -> float:
        """The insertion speed the pilot advises: ``approach_speed_m_s`` (when set) while the
        tip is in the approach window round the laryngeal inlet, else ``nominal_m_s``."""
        if self.approach_speed_m_s is None:
            return nominal_m_s
        g = self.world.geometry
        where = g.locate(self.world.tip_state().position_m)
        low = self._channel_exit_s - self.APPROACH_BEFORE_M
        high = g.trachea_start_s_m + self.APPROACH_AFTER_M
        if where.path == "main" and low < where.s_m < high:
            return min(nominal_m_s, self.approach_speed_m_s)
        return nominal_m_s

    def update(self, dt_s: float) -> np.ndarray:
        """Set the tendon currents; the pointing error (up, right) in rad."""
        w = self.world
        # the tip's pose only (no velocity): the rotation's columns are image left, image up
        # and forward (TipState)
        position = w.data.site_xpos[w._tip_site]
        rotation = w.data.xmat[w._tip_body].reshape(3, 3)
        where = w.geometry.locate(position)
        direction = w._lumen_target_from(where, self.lookahead_m) - position
        direction = direction / np.linalg.norm(direction)
        forward = float(direction @ rotation[:, 2])
        error = np.array(
            [
                math.atan2(float(direction @ rotation[:, 1]), forward),
                math.atan2(float(direction @ -rotation[:, 0]), forward),
            ]
        )
        if where.path == "main" and where.s_m < self._channel_exit_s:
            self._integral[:] = 0.0  # no wind-up while the channel holds the tip
        else:
            self._integral = np.clip(
                self._integral + self.ki_a_rad_s * error * dt_s, -self.limit_a, self.limit_a
            )
        command = np.clip(self.kp_a_rad * error + self._integral, -self.limit_a, self.limit_a)
        for axis, (positive, negative) in enumerate(((0, 2), (1, 3))):
            u = float(command[axis])
            pull, release = (positive, negative) if u >= 0.0 else (negative, positive)
            w.set_goal_current(pull, self.pretension_a + abs(u))
            w.set_goal_current(release, -self.payout_a)
        return error
