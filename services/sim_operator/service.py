"""The ``sim-operator`` service: a simulated Operator A at the stick, for the demo and trials.

It takes the joystick's place on ``sense/joystick`` (so teleop and everything after it run
unchanged) and confirms phases on ``safety/phase/request``. Each step (100 Hz, the
joystick's rate) it builds a :class:`~.core.Percept` from what a person at the rig sees —
the phase, and the console: perception's assessment while it is fresh
(``assessment_stale_s``; stale → shown as stale, so no cue and no distance), the arm, the
axes — and steps :class:`~.core.SimulatedOperator`.

A person also reads the anatomy in the raw view (the glottis, the tracheal rings, the
lumen ahead). That reading is modelled from the simulator's truth (``sim/truth``, read here
only to model a person's eyes, never by the rig's services): the direction of the airway
centreline 15 mm ahead of the tip, projected into the image (``image_size_px``,
``TIP_CAMERA_FOVY_DEG``), with a per-glance error (``own_noise_px``, redrawn every
``glance_s``), and whether the view shows the oesophagus (no rings, a collapsed tube:
``in_oesophagus``). ``guidance = false`` is the paper's ablation: no cue, no zone, no
distance, no arrow; the operator steers by that reading alone and judges the distance to
the carina by eye: the true distance plus a per-run bias and per-glance noise (none in the
oesophagus, where there is no carina to see).

The ET tip "shows in the FOB view" when the ET axis has come ``et_visible_gap_m`` further
than the FOB axis: with both carriages at zero the ET tip rides that far behind the FOB tip.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from pydantic import Field

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.services.sim.mjcf import TIP_CAMERA_FOVY_DEG
from bris.services.sim.world import ET_HOME_GAP_M
from bris.services.sim_operator.core import OperatorProfile, Percept, SimulatedOperator
from bris.shared.service import LoopConfig, Runtime, ServiceDefinition

log = logging.getLogger(__name__)

NAME = "sim-operator"


def project(direction_cam: np.ndarray, size_px: int, fovy_deg: float) -> tuple[float, float]:
    """A camera-frame direction → its offset from the image centre in pixels (x right, y
    down); a direction off the image's edge (or behind) is put on the edge, toward it."""
    x, y, z = (float(v) for v in direction_cam)
    half = size_px / 2.0
    focal = half / math.tan(math.radians(fovy_deg) / 2.0)
    if z > 1e-6:
        u, v = focal * x / z, focal * y / z
        if max(abs(u), abs(v)) <= half:
            return (u, v)
    norm = math.hypot(x, y)
    return (0.0, 0.0) if norm < 1e-9 else (half * x / norm, half * y / norm)


class SimOperatorConfig(LoopConfig):
    loop_hz: float = Field(default=100.0, ge=10.0, le=1000.0, description="stick states/s")
    seed: int = Field(default=0, ge=0)
    operator: OperatorProfile = Field(default_factory=OperatorProfile)
    guidance: bool = Field(default=True, description="False: the ablation without guidance")
    assessment_stale_s: float = Field(default=0.5, gt=0.0, le=5.0)
    phase_stale_s: float = Field(default=1.0, gt=0.0, le=10.0)
    et_visible_gap_m: float = Field(
        default=ET_HOME_GAP_M, ge=0.0, le=0.1, description="ET axis ahead of the FOB's: it shows"
    )
    unguided_bias_sd_m: float = Field(default=0.006, ge=0.0, description="by-eye, per run")
    unguided_noise_sd_m: float = Field(default=0.004, ge=0.0, description="by-eye, per glance")
    own_noise_px: float = Field(default=8.0, ge=0.0, description="reading the lumen by eye")
    glance_s: float = Field(default=0.2, gt=0.0, le=5.0, description="a new look this often")
    image_size_px: int = Field(default=256, ge=16, le=4096, description="the FOB view's width")
    name: str = Field(default="operator-a", min_length=1, max_length=64)


class SimOperatorNode:
    def __init__(self, config: SimOperatorConfig, runtime: Runtime) -> None:
        self.config = config
        bus = runtime.bus
        self._clock = runtime.clock
        self._core = SimulatedOperator(config.operator, seed=config.seed)
        self._rng = np.random.default_rng(config.seed + 1)
        self._bias_m = float(self._rng.normal(0.0, config.unguided_bias_sd_m))
        self._phase = bus.latest(Topics.PHASE)
        self._assessment = bus.latest(Topics.ASSESSMENT)
        self._arm = bus.latest(Topics.ARM_STATE)
        self._axes = bus.latest(Topics.LINEAR_STATE)
        self._truth = bus.latest(Topics.SIM_TRUTH)
        self._joystick = bus.publisher(Topics.JOYSTICK)
        self._requests = bus.publisher(Topics.PHASE_REQUEST)
        self._start_ns: int | None = None
        self._glance_ns: int | None = None
        self._own_noise_px = np.zeros(2)
        self._distance_noise_m = 0.0

    def _fresh(self, age_ns: int | None, limit_s: float) -> bool:
        return age_ns is not None and age_ns <= limit_s * 1e9

    def percept(self, now_mono_ns: int) -> Percept:
        c = self.config
        phase = self._phase.get()
        if phase is None or not self._fresh(self._phase.age_ns(now_mono_ns), c.phase_stale_s):
            return Percept(phase=None)
        arm = self._arm.get()
        axes = self._axes.get()
        fields: dict[str, object] = {
            "phase": phase.phase,
            "allowed_next": phase.allowed_next,
            "arm_moving": arm is not None and arm.mode is m.ArmMode.WAYPOINT,
            "arm_waypoint": arm.waypoint if arm is not None else None,
        }
        if axes is not None:
            fob, et = axes.fob_insertion.position_m, axes.et_advance.position_m
            fields["fob_insertion_m"] = fob
            fields["et_tip_visible"] = et - fob >= c.et_visible_gap_m
        self._glance(now_mono_ns)
        truth = self._truth.get()
        if truth is not None and truth.lumen_direction_cam is not None:
            x, y = project(truth.lumen_direction_cam, c.image_size_px, TIP_CAMERA_FOVY_DEG)
            fields["own_misalignment_px"] = (
                x + float(self._own_noise_px[0]),
                y + float(self._own_noise_px[1]),
            )
        if truth is not None:
            fields["in_oesophagus"] = truth.in_oesophagus
        if c.guidance:
            a = self._assessment.get()
            if a is not None and self._fresh(
                self._assessment.age_ns(now_mono_ns), c.assessment_stale_s
            ):
                fields.update(
                    cue=a.cue,
                    zone=a.zone,
                    carina_distance_m=a.carina_distance_m,
                    misalignment_px=a.misalignment_px,
                )
        elif truth is not None and not truth.in_oesophagus:  # no carina to judge by there
            by_eye = truth.tip_carina_distance_m + self._bias_m + self._distance_noise_m
            fields["carina_distance_m"] = max(0.0, by_eye)
        return Percept(**fields)  # type: ignore[arg-type]

    def _glance(self, now_mono_ns: int) -> None:
        """A new look at the view every ``glance_s``: new reading errors."""
        c = self.config
        if self._glance_ns is not None and now_mono_ns - self._glance_ns < c.glance_s * 1e9:
            return
        self._glance_ns = now_mono_ns
        self._own_noise_px = self._rng.normal(0.0, c.own_noise_px, size=2)
        self._distance_noise_m = float(self._rng.normal(0.0, c.unguided_noise_sd_m))

    @property
    def corrective_withdrawals(self) -> int:
        return self._core.corrective_withdrawals

    def step(self, now_mono_ns: int) -> None:
        if self._start_ns is None:
            self._start_ns = now_mono_ns
        now_s = (now_mono_ns - self._start_ns) / 1e9
        action = self._core.step(now_s, self.percept(now_mono_ns))
        self._joystick.send(
            axes=list(action.axes),
            throttle=action.throttle,
            hat=list(action.hat),
            buttons=list(action.buttons),
            device=NAME,
        )
        if action.phase_request is not None:
            log.info("asking for phase %s", action.phase_request.value)
            self._requests.send(target=action.phase_request, operator=self.config.name)
        if action.withdrawal_started:
            log.info("corrective withdrawal (%d so far)", self._core.corrective_withdrawals)

    def close(self) -> None:
        pass


DEFINITION = ServiceDefinition(
    name=NAME,
    summary="a simulated Operator A: follows the cue and lumen vector through the joystick",
    config_type=SimOperatorConfig,
    build=SimOperatorNode,
)
