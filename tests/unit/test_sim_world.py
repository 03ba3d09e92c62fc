"""The simulated rig in MuJoCo: tendons bend the tip their way, insertion advances along the
airway, lockstep is deterministic, wall contacts are reported, rendering gives sane images."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from bris.schemas.messages import SimTruth, Zone
from bris.services.sim.airway import load_spec
from bris.services.sim.mjcf import (
    FobParams,
    ServoParams,
    joint_stiffness,
    second_moment_of_area,
)
from bris.services.sim.world import CentrelineAutopilot, SimWorld


@pytest.fixture(scope="module")
def world() -> Iterator[SimWorld]:
    w = SimWorld(load_spec("standard"), seed=7)
    yield w
    w.close()


def test_stiffness_follows_the_pebax_grades() -> None:
    fob = FobParams()
    second = second_moment_of_area(0.006, 0.004)
    assert second == pytest.approx(math.pi * (0.006**4 - 0.004**4) / 64)
    art = joint_stiffness((0.0075, 25e6), (0.0075, 25e6), second)
    assert art == pytest.approx(25e6 * second / 0.0075)
    k = fob.hinge_stiffness_n_m_rad()
    assert len(k) == len(fob.link_lengths_m()) - 1
    assert max(k) / min(k) > 10.0  # shaft (Pebax 7233) far stiffer than the articulation
    assert sum(fob.link_lengths_m()) == pytest.approx(fob.simulated_length_m)


@pytest.mark.parametrize(
    ("index", "direction"), [(0, "up"), (1, "right"), (2, "down"), (3, "left")]
)
def test_pulling_a_tendon_bends_the_tip_toward_its_side(
    world: SimWorld, index: int, direction: str
) -> None:
    world.reset()
    start = world.tip_state()
    world.set_torque_enabled(index, True)
    world.set_goal_current(index, 0.08)
    world.step(300)
    tip = world.tip_state()
    moved = tip.position_m - start.position_m
    up, right = float(moved @ start.image_up), float(moved @ start.image_right)
    expected = {"up": (1, 0), "right": (0, 1), "down": (-1, 0), "left": (0, -1)}[direction]
    along = up * expected[0] + right * expected[1]
    across = up * expected[1] - right * expected[0]
    assert along > 0.003  # metres toward that tendon's side of the image
    assert abs(across) < 0.2 * along
    # the tip also turns that way, and the servo wound the cable in under tension
    turned = tip.forward @ (start.image_up * expected[0] + start.image_right * expected[1])
    assert turned > 0.2
    position, velocity, current = world.servo_state(index)
    assert position > 0.0
    assert current == pytest.approx(0.08)
    assert world.servo_full_state(index).tension_n > 1.0
    assert abs(velocity) < 1.0


def test_servo_current_is_zero_with_torque_off_and_limited_by_the_supply(world: SimWorld) -> None:
    world.reset()
    world.set_goal_current(0, 0.5)
    world.step(5)
    assert world.servo_state(0)[2] == 0.0  # torque off: no current, whatever the goal
    world.set_torque_enabled(0, True)
    world.set_goal_current(0, 10.0)
    world.step(5)
    servo = ServoParams()
    assert 0.0 < world.servo_state(0)[2] <= servo.stall_current_a + 1e-9


def test_insertion_advances_the_tip_along_the_airway(world: SimWorld) -> None:
    world.reset()
    start = world.truth()
    assert start.tip_location.path == "main"
    world.set_insertion_velocity(0.03)
    distances = []
    for _ in range(8):
        world.step(250)
        distances.append(world.truth().tip_carina_distance_m)
    assert world.insertion_m == pytest.approx(0.03 * world.time_s, abs=0.004)
    assert all(
        b < a for a, b in zip([start.tip_carina_distance_m, *distances], distances, strict=False)
    )
    assert start.tip_carina_distance_m - distances[-1] > 0.05


def test_same_seed_same_trajectory_in_lockstep() -> None:
    def run(seed: int) -> tuple[np.ndarray, np.ndarray]:
        w = SimWorld(load_spec("standard"), seed=seed)
        w.set_insertion_velocity(0.04)
        for i in range(4):
            w.set_torque_enabled(i, True)
        trace = []
        for k in range(12):
            w.set_goal_current(k % 4, 0.03 + 0.01 * (k % 3))
            w.step(50)
            trace.append(w.data.qpos.copy())
        return np.array(trace), w.backbone_m()

    first, first_backbone = run(3)
    again, again_backbone = run(3)
    assert np.array_equal(first, again)
    assert np.array_equal(first_backbone, again_backbone)
    other, _ = run(4)  # another rig: a different tendon slack spread
    assert not np.array_equal(first, other)


def test_contacts_are_reported_when_the_fob_is_pushed_into_a_wall(world: SimWorld) -> None:
    world.reset()
    world.set_insertion_target(0.125)  # tip just out of the mouthpiece, in the oropharynx
    world.step(1300)
    assert world.contacts().count == 0
    world.set_torque_enabled(3, True)  # curl the tip left, into the pharyngeal wall
    world.set_goal_current(3, 0.1)
    world.set_insertion_velocity(0.02)
    world.step(800)
    contacts = world.contacts()
    assert contacts.count > 0
    assert contacts.max_normal_n > 0.1
    assert contacts.total_normal_n >= contacts.max_normal_n
    truth = world.truth()
    assert truth.contacts.count == contacts.count
    fields = truth.message_fields()
    message = SimTruth.model_validate(
        {"header": {"source": "sim", "seq": 0, "stamp_ns": 0}, **fields}
    )
    assert message.contact_count == contacts.count


def test_backbone_is_48_points_proximal_to_distal(world: SimWorld) -> None:
    world.reset()
    points = world.backbone_m()
    assert points.shape == (48, 3)
    tip = world.tip_state().position_m
    assert np.linalg.norm(points[-1] - tip) < 1e-9
    spacing = np.linalg.norm(np.diff(points, axis=0), axis=1)
    assert np.allclose(spacing, spacing[0], rtol=1e-6)
    assert spacing.sum() == pytest.approx(world.document.shape_sensor_length_m, rel=1e-4)


def test_et_tube_rides_on_the_fob(world: SimWorld) -> None:
    world.reset()
    behind = np.linalg.norm(world.et_tip_position_m() - world.tip_state().position_m)
    assert behind == pytest.approx(world.et_home_gap_m, abs=1e-6)
    world.set_et_target(0.02 + world.et_home_gap_m)
    world.step(500)  # the ET axis alone: the tube slides 2 cm past the FOB tip
    ahead = world.et_tip_position_m() - world.tip_state().position_m
    assert ahead @ world.tip_state().forward == pytest.approx(0.02, abs=2e-4)


def test_et_tube_stays_on_the_fob_track_when_the_fob_is_withdrawn(world: SimWorld) -> None:
    world.reset()
    world.set_insertion_target(0.12)  # round the oropharyngeal bend
    world.step(2000)
    assert world.insertion_m == pytest.approx(0.12, abs=0.005)
    world.set_et_target(world.insertion_m + world.et_home_gap_m)  # ET tip at the FOB tip
    world.step(1500)
    railroaded = world.et_tip_position_m()
    assert np.linalg.norm(railroaded - world.tip_state().position_m) < 0.002
    world.set_insertion_target(0.0)  # the FOB withdrawn through the tube
    world.step(1500)
    assert world.insertion_m < 0.003
    assert np.linalg.norm(world.et_tip_position_m() - railroaded) < 0.003
    tip = world.tip_state()  # straight on from the withdrawn FOB's tip would be far off
    straight = tip.position_m + 0.12 * tip.forward
    assert np.linalg.norm(straight - railroaded) > 0.01


def test_et_tube_railroaded_past_the_fob_tip_stays_there_when_the_fob_is_withdrawn(
    world: SimWorld,
) -> None:
    world.reset()
    world.set_insertion_target(0.12)  # round the oropharyngeal bend
    world.step(2000)
    world.set_et_target(world.insertion_m + world.et_home_gap_m + 0.004)  # 4 mm past the tip
    world.step(1500)
    railroaded = world.et_tip_position_m()
    assert np.linalg.norm(railroaded - world.tip_state().position_m) == pytest.approx(
        0.004, abs=0.002
    )
    world.set_insertion_target(0.0)  # withdrawn back round the bend
    world.step(1500)
    assert np.linalg.norm(world.et_tip_position_m() - railroaded) < 0.003


def test_render_gives_sane_rgb_and_metric_depth(world: SimWorld) -> None:
    world.reset()
    g = world.geometry
    world.place_along_airway(0.5 * (g.trachea_start_s_m + g.carina_s_m))
    rgb, depth = world.render("tip", 96, 80)
    assert rgb.shape == (80, 96, 3)
    assert rgb.dtype == np.uint8
    assert depth.shape == (80, 96)
    assert depth.dtype == np.float32
    assert np.all(np.isfinite(depth))
    assert np.all(depth > 0.0)
    assert 0.003 < float(np.median(depth)) < 0.05  # inside a trachea of 18 mm
    assert float(depth.max()) < 0.3  # the lumen is closed: no ray escapes
    centre = depth[30:50, 38:58].mean()
    assert centre > depth[:10].mean()  # looking down the lumen: far in the middle
    assert np.array_equal(world.render_rgb("tip", 96, 80), rgb)  # the camera's RGB-only path
    assert rgb.std() > 5.0
    assert rgb[30:50, 38:58].mean() < rgb[:10].mean()  # the lumen ahead is dark
    for camera in ("mouthpiece", "overview", "cutaway"):
        image, metres = world.render(camera, 64, 64)  # type: ignore[arg-type]
        assert image.std() > 1.0
        assert np.all(np.isfinite(metres))


def test_autopilot_steers_from_the_mouthpiece_into_the_placement_window(world: SimWorld) -> None:
    world.reset()
    pilot = CentrelineAutopilot(world)
    world.set_insertion_velocity(0.03)
    while world.truth().tip_carina_distance_m > 0.04 and world.time_s < 15.0:
        pilot.update(10 * world.timestep_s)
        world.step(10)
    truth = world.truth()
    assert truth.zone is Zone.II
    assert truth.tip_location.path == "main"
    assert truth.tip_location.off_axis_m < 0.5 * world.spec.trachea_diameter_m


def test_snapshot_writes_the_pictures(tmp_path: Path) -> None:
    from bris.services.sim.snapshot import main

    assert main("standard", tmp_path) == 0
    pictures = sorted(p.name for p in tmp_path.glob("*.png"))
    assert len(pictures) == 12
    assert "7_cutaway.png" in pictures
    assert "4_above_carina_2cm_tip_depth.png" in pictures
    assert all((tmp_path / name).stat().st_size > 1000 for name in pictures)
    assert main(str(tmp_path / "missing.json"), tmp_path) == 2


def test_et_tube_contacts_are_counted_and_forced_without_touching_the_physics(
    world: SimWorld,
) -> None:
    world.reset()
    g = world.geometry
    world.place_along_airway(g.carina_s_m - 0.03, et_behind_tip_m=0.25)  # tube in the mouth
    assert world.et_contacts().count == 0
    truth = world.truth()
    assert truth.et_contacts is None  # measured on request only
    # railroaded through the glottis: the tube (OD 11 mm) meets the cords and walls
    world.place_along_airway(g.carina_s_m - 0.03, et_behind_tip_m=0.02)
    contacts = world.et_contacts()
    assert contacts.count > 0
    assert 0.0 < contacts.max_normal_n <= contacts.total_normal_n
    # the force is the soft wall's push-back at the overlap: below its stiffness x radius
    assert contacts.max_normal_n < world.fob.et_wall_stiffness_n_m * 0.0055
    truth = world.truth(include_et=True)
    assert truth.et_contacts == contacts
    assert truth.contacts == world.contacts()  # the FOB's stay what they were

    from bris.schemas.messages import SimContacts
    from bris.services.sim.sensors import contact_fields

    message = SimContacts.model_validate(
        {
            "header": {"source": "sim", "seq": 0, "stamp_ns": 0},
            **contact_fields(truth.contacts, contacts),
        }
    )
    assert message.et_count == contacts.count

    # asking for the tube's contacts leaves the trajectory as it was
    def run(ask: bool) -> np.ndarray:
        world.reset()
        world.set_insertion_velocity(0.04)
        world.set_et_velocity(0.04)
        for _ in range(40):
            world.step(10)
            if ask:
                world.et_contacts()
                world.truth(include_et=True)
        return world.data.qpos.copy()

    assert np.array_equal(run(False), run(True))


def test_autopilot_for_the_standard_airway_keeps_the_defaults(world: SimWorld) -> None:
    world.reset()
    pilot = CentrelineAutopilot.for_airway(world)
    default = CentrelineAutopilot(world)
    assert (pilot.kp_a_rad, pilot.ki_a_rad_s, pilot.limit_a, pilot.lookahead_m) == (
        default.kp_a_rad,
        default.ki_a_rad_s,
        default.limit_a,
        default.lookahead_m,
    )
    assert pilot.approach_speed_m_s is None
    assert pilot.insertion_speed_m_s(0.03) == 0.03
    slow = CentrelineAutopilot.for_airway(world, approach_speed_m_s=0.01)
    assert slow.insertion_speed_m_s(0.03) == 0.03  # the tip is outside the mouth
    world.place_along_airway(world.geometry.glottis_s_m - 0.005)
    assert slow.insertion_speed_m_s(0.03) == 0.01  # at the laryngeal inlet
