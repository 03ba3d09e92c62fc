"""The teleop mapping, table-driven over the paper's assignments, on the pure core."""

from __future__ import annotations

import itertools
import math
from typing import Any

import pytest

from bris.schemas.messages import Phase
from bris.services.teleop.core import (
    STICK_TARGET,
    Input,
    LinearRequest,
    Mapping,
    Output,
    TeleopCore,
    arm_target,
    deadzone,
    slew,
)

MS = 1_000_000
PERIOD_NS = 20 * MS  # 50 Hz
FAST = {"max_accel_m_s2": 10.0, "max_decel_m_s2": 20.0}  # no rate limit within one step
ET_M_S = Mapping().et_speed_m_s  # the ET tube at full stick and gain


def joy(
    axes: tuple[float, float, float] = (0.0, 0.0, 0.0),
    throttle: float = 1.0,
    hat: tuple[int, int] = (0, 0),
    pressed: tuple[int, ...] = (),
) -> Input:
    return Input(axes, throttle, hat, tuple(i in pressed for i in range(12)))


class Driver:
    """Steps a core at 50 Hz with a fresh joystick state each step."""

    def __init__(self, **mapping: Any) -> None:
        self.core = TeleopCore(Mapping(**mapping))
        self.now = 0

    def step(self, state: Input | None = None, seed: Any = None) -> Output:
        self.now += PERIOD_NS
        if state is not None:
            self.core.on_joystick(state, self.now)
        return self.core.step(self.now, seed)

    def hold(self, state: Input, steps: int) -> list[Output]:
        return [self.step(state) for _ in range(steps)]


def close(a: Any, b: Any, tol: float = 1e-9) -> bool:
    return all(math.isclose(x, y, abs_tol=tol) for x, y in zip(a, b, strict=True))


# --- axes → arm velocity ------------------------------------------------------------------

V = 0.05  # default max speed
D = 0.1  # deadzone used below

AXES = [
    # (axes, throttle, mapping overrides, expected [vx, vy, vz])
    ((1.0, 0.0, 0.0), 1.0, {}, (V, 0.0, 0.0)),
    ((-1.0, 0.0, 0.0), 1.0, {}, (-V, 0.0, 0.0)),
    ((0.0, 1.0, 0.0), 1.0, {}, (0.0, V, 0.0)),
    ((0.0, -1.0, 0.0), 1.0, {}, (0.0, -V, 0.0)),
    ((0.0, 0.0, 1.0), 1.0, {}, (0.0, 0.0, V)),
    ((0.0, 0.0, -1.0), 1.0, {}, (0.0, 0.0, -V)),
    ((0.5, 0.0, 0.0), 1.0, {}, ((0.5 - D) / (1 - D) * V, 0.0, 0.0)),
    # throttle: a scalar gain
    ((1.0, 0.0, 0.0), 0.5, {}, (V / 2, 0.0, 0.0)),
    ((1.0, 0.0, 0.0), 0.0, {}, (0.0, 0.0, 0.0)),
    ((0.0, 0.0, -1.0), 0.25, {}, (0.0, 0.0, -V / 4)),
    ((1.0, 0.0, 0.0), 0.0, {"throttle_floor": 0.2}, (0.2 * V, 0.0, 0.0)),
    ((1.0, 0.0, 0.0), 1.0, {"max_speed_m_s": 0.02}, (0.02, 0.0, 0.0)),
    # signs map joystick axes onto arm base axes
    ((1.0, 1.0, 0.0), 1.0, {"axis_signs": (-1, 1, -1)}, (-V / 2**0.5, V / 2**0.5, 0.0)),
    # a diagonal is no faster than one axis
    ((1.0, 1.0, 1.0), 1.0, {}, (V / 3**0.5,) * 3),
    # deadzone edges
    ((D, -D, D / 2), 1.0, {}, (0.0, 0.0, 0.0)),
    ((D + 0.09, 0.0, 0.0), 1.0, {}, (0.1 * V, 0.0, 0.0)),
]


@pytest.mark.parametrize(("axes", "throttle", "overrides", "expected"), AXES)
def test_axes_map_to_arm_velocity(
    axes: tuple[float, float, float],
    throttle: float,
    overrides: dict[str, Any],
    expected: tuple[float, float, float],
) -> None:
    drive = Driver(deadzone=D, **FAST, **overrides)
    out = drive.hold(joy(axes, throttle), 3)[-1]
    assert out.arm_velocity_m_s is not None
    assert close(out.arm_velocity_m_s, expected), out.arm_velocity_m_s
    assert not out.stale
    # nothing else moves
    assert out.tip_velocity_m_s == (0.0, 0.0, 0.0)
    assert out.et_axis is None
    assert out.waypoints == ()


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        (0.0, 0.0),
        (0.1, 0.0),
        (-0.1, 0.0),
        (0.1 + 1e-9, 0.0),
        (0.55, 0.5),
        (-0.55, -0.5),
        (1.0, 1.0),
        (-1.0, -1.0),
        (1.5, 1.0),
    ],
)
def test_deadzone_rescales_continuously(value: float, expected: float) -> None:
    assert deadzone(value, 0.1) == pytest.approx(expected, abs=1e-8)


def test_deadzone_output_is_continuous_and_monotonic() -> None:
    xs = [i / 1000 for i in range(-1000, 1001)]
    ys = [deadzone(x, 0.1) for x in xs]
    assert all(b >= a for a, b in itertools.pairwise(ys))
    assert max(abs(b - a) for a, b in itertools.pairwise(ys)) < 0.0012


def test_target_norm_never_exceeds_gain_times_max_speed() -> None:
    mapping = Mapping()
    for throttle in (0.0, 0.3, 1.0):
        for axes in ((1.0, 1.0, 1.0), (-1.0, 0.7, 0.2), (0.3, -1.0, 1.0)):
            v = arm_target(mapping, axes, throttle)
            assert math.hypot(*v) <= throttle * mapping.max_speed_m_s + 1e-12


# --- rate limits --------------------------------------------------------------------------


def test_acceleration_limit_over_time_steps() -> None:
    drive = Driver(deadzone=0.0, max_accel_m_s2=0.25, max_decel_m_s2=1.0)
    drive.step(joy())  # first step: dt = 0
    vx = [o.arm_velocity_m_s[0] for o in drive.hold(joy((1.0, 0.0, 0.0)), 12) if o.arm_velocity_m_s]
    # 0.25 m/s² × 20 ms = 5 mm/s per step, up to 0.05 m/s
    assert vx == pytest.approx([0.005 * k for k in range(1, 11)] + [0.05, 0.05])


def test_deceleration_limit_and_reversal() -> None:
    drive = Driver(deadzone=0.0, max_accel_m_s2=0.25, max_decel_m_s2=1.0)
    drive.step(joy())
    drive.hold(joy((1.0, 0.0, 0.0)), 12)
    released = [o.arm_velocity_m_s[0] for o in drive.hold(joy(), 4) if o.arm_velocity_m_s]
    assert released == pytest.approx([0.03, 0.01, 0.0, 0.0])  # 20 mm/s per step
    drive.hold(joy((1.0, 0.0, 0.0)), 12)
    reversed_ = [
        o.arm_velocity_m_s[0] for o in drive.hold(joy((-1.0, 0.0, 0.0)), 4) if o.arm_velocity_m_s
    ]
    # slows to 0 at the deceleration limit first, then speeds up the other way
    assert reversed_ == pytest.approx([0.03, 0.01, -0.0025, -0.0075])


@pytest.mark.parametrize(
    ("current", "target", "dt", "expected"),
    [
        (0.0, 1.0, 0.1, 0.1),  # accel 1
        (0.0, -1.0, 0.1, -0.1),
        (1.0, 0.0, 0.1, 0.8),  # decel 2
        (0.1, 0.0, 0.1, 0.0),
        (0.1, -1.0, 0.1, -0.05),  # 0.05 s to stop, then 0.05 s at accel 1
        (0.5, 0.5, 0.1, 0.5),
        (0.5, 0.4, 0.01, 0.48),
    ],
)
def test_slew_per_component(current: float, target: float, dt: float, expected: float) -> None:
    assert slew(current, target, 1.0, 2.0, dt) == pytest.approx(expected)


# --- hat → FOB steering -------------------------------------------------------------------

S = 0.005  # default tip speed
HAT_MPC = [
    ((0, 1), (0.0, -S, 0.0)),  # up: −y in the camera frame (y down)
    ((1, 0), (S, 0.0, 0.0)),  # right
    ((0, -1), (0.0, S, 0.0)),  # down
    ((-1, 0), (-S, 0.0, 0.0)),  # left
    ((0, 0), (0.0, 0.0, 0.0)),
    ((1, 1), (S / 2**0.5, -S / 2**0.5, 0.0)),
]


@pytest.mark.parametrize(("hat", "expected"), HAT_MPC)
def test_hat_to_tip_velocity_in_mpc_mode(
    hat: tuple[int, int], expected: tuple[float, float, float]
) -> None:
    drive = Driver(steering="mpc")
    out = drive.hold(joy(hat=hat), 2)[-1]
    assert out.tip_velocity_m_s is not None and close(out.tip_velocity_m_s, expected)
    assert out.tendon_torque_nm is None
    assert out.arm_velocity_m_s == (0.0, 0.0, 0.0)  # the hat never moves the arm


HAT_BASELINE = [
    # hat, tendon pulled, its antagonist
    ((0, 1), 0, 2),
    ((1, 0), 1, 3),
    ((0, -1), 2, 0),
    ((-1, 0), 3, 1),
]


@pytest.mark.parametrize(("hat", "pulled", "antagonist"), HAT_BASELINE)
def test_hat_to_tendon_increments_in_baseline_mode(
    hat: tuple[int, int], pulled: int, antagonist: int
) -> None:
    drive = Driver(steering="baseline", tendon_rate_nm_s=0.05, tendon_max_nm=0.15)
    drive.step(joy())
    # the antagonist was pulled before: it is released as soon as the opposite is pressed
    opposite = (-hat[0], -hat[1])
    drive.hold(joy(hat=opposite), 50)
    assert drive.core.tendons[antagonist] == pytest.approx(0.05)
    outs = drive.hold(joy(hat=hat), 50)  # 1 s at 0.05 N·m/s
    torque = outs[-1].tendon_torque_nm
    assert torque is not None and outs[-1].tip_velocity_m_s is None
    assert torque[pulled] == pytest.approx(0.05)
    assert torque[antagonist] == 0.0
    assert outs[0].tendon_torque_nm is not None and outs[0].tendon_torque_nm[antagonist] == 0.0
    others = [i for i in range(4) if i not in (pulled, antagonist)]
    assert all(torque[i] == 0.0 for i in others)
    # centred: held where it is (published every step, the driver's deadline needs it)
    held = drive.hold(joy(), 10)
    assert all(o.tendon_torque_nm == torque for o in held)
    # capped at tendon_max_nm
    capped = drive.hold(joy(hat=hat), 200)[-1].tendon_torque_nm
    assert capped is not None and capped[pulled] == pytest.approx(0.15)


def test_baseline_pretension_floor() -> None:
    drive = Driver(steering="baseline", tendon_pretension_nm=0.01)
    out = drive.step(joy())
    assert out.tendon_torque_nm == (0.01, 0.01, 0.01, 0.01)
    drive.hold(joy(hat=(0, 1)), 20)
    out = drive.step(joy(hat=(0, 1)))
    assert out.tendon_torque_nm is not None and out.tendon_torque_nm[2] == 0.01


# --- mode switch ----------------------------------------------------------------------------


def test_mode_button_toggles_mpc_and_baseline_seeded_from_tendon_state() -> None:
    drive = Driver(steering="mpc", mode_button=5)
    assert drive.step(joy(hat=(0, 1))).tip_velocity_m_s == (0.0, -S, 0.0)
    seed = (0.02, 0.0, 0.5, 0.01)  # measured torques; 0.5 is above the cap
    out = drive.step(joy(hat=(0, 0), pressed=(5,)), seed)
    assert out.mode == "baseline" and out.tip_velocity_m_s is None
    cap = drive.core.mapping.tendon_max_nm
    assert out.tendon_torque_nm == pytest.approx((0.02, 0.0, cap, 0.01))
    # held: no second toggle
    assert drive.step(joy(pressed=(5,)), seed).mode == "baseline"
    drive.step(joy())
    out = drive.step(joy(pressed=(5,)))
    assert out.mode == "mpc" and out.tendon_torque_nm is None
    assert out.tip_velocity_m_s == (0.0, 0.0, 0.0)


def test_configured_steering_mode_is_the_start_mode() -> None:
    assert Driver(steering="baseline").step(joy()).mode == "baseline"
    assert Driver().step(joy()).mode == "mpc"


# --- buttons ------------------------------------------------------------------------------


def test_retract_button_held_then_released() -> None:
    drive = Driver(retract_button=0, retract_speed_m_s=0.004)
    assert drive.step(joy()).et_axis is None
    held = drive.hold(joy(pressed=(0,)), 5)
    assert all(o.et_axis is not None and o.et_axis.velocity_m_s == -0.004 for o in held)
    released = drive.hold(joy(), 3)
    assert released[0].et_axis is not None and released[0].et_axis.velocity_m_s is None  # STOP
    assert released[1].et_axis is None and released[2].et_axis is None


# --- the phase decides what the stick's advance axis drives ----------------------------------

FWD = (0.0, 1.0, 0.0)  # full forward on the default advance axis (y)
PHASE_TABLE = [
    # (phase, steering mode, expected: arm vy, tip z, FOB axis velocity, ET axis velocity)
    (None, "mpc", 0.05, 0.0, None, None),
    (Phase.APPROACH, "mpc", 0.05, 0.0, None, None),
    (Phase.FINE_ALIGNMENT, "baseline", 0.05, None, None, None),
    (Phase.NAVIGATION, "mpc", 0.0, 0.01, None, None),
    (Phase.NAVIGATION, "baseline", 0.0, None, 0.01, None),
    (Phase.TARGET_REACHED, "baseline", 0.0, None, 0.01, None),
    (Phase.FOB_HOLD, "mpc", 0.0, 0.0, None, None),
    (Phase.FOB_HOLD, "baseline", 0.0, None, None, None),
    (Phase.RAILROADING, "mpc", 0.0, 0.0, None, ET_M_S),
    (Phase.FOB_WITHDRAWAL, "baseline", 0.0, None, 0.02, None),  # out through the tube
    (Phase.FOB_WITHDRAWAL, "mpc", 0.0, None, 0.02, None),  # the axis itself: the MPC lets go
    (Phase.ARM_RETRACTION, "mpc", 0.05, 0.0, None, None),
]


@pytest.mark.parametrize("row", PHASE_TABLE)
def test_the_phase_decides_what_the_stick_drives(
    row: tuple[Phase | None, str, float, float | None, float | None, float | None],
) -> None:
    phase, mode, arm_vy, tip_z, fob, et = row
    drive = Driver(steering=mode, **FAST)
    drive.core.on_phase(phase)
    out = drive.hold(joy(FWD), 2)[-1]  # the first step has no dt for the rate limiter
    assert out.arm_velocity_m_s is not None and close(out.arm_velocity_m_s, (0.0, arm_vy, 0.0))
    if tip_z is None:
        assert out.tip_velocity_m_s is None
    else:
        assert out.tip_velocity_m_s is not None and math.isclose(out.tip_velocity_m_s[2], tip_z)
    assert (out.fob_axis.velocity_m_s if out.fob_axis else None) == fob
    assert (out.et_axis.velocity_m_s if out.et_axis else None) == et


def test_every_phase_has_a_stick_target() -> None:
    assert set(STICK_TARGET) == set(Phase)


def test_advance_scales_with_throttle_sign_and_deadzone() -> None:
    drive = Driver(steering="baseline", advance_sign=-1, fob_speed_m_s=0.02, deadzone=0.1)
    drive.core.on_phase(Phase.NAVIGATION)
    out = drive.step(joy((0.0, -1.0, 0.0), throttle=0.5))
    assert out.fob_axis is not None and out.fob_axis.velocity_m_s == pytest.approx(0.01)
    assert drive.step(joy((0.0, -0.05, 0.0))).fob_axis == LinearRequest(None)  # STOP, once
    assert drive.step(joy((0.0, -0.05, 0.0))).fob_axis is None


def test_leaving_the_fob_phase_stops_the_fob_axis_once() -> None:
    drive = Driver(steering="baseline")
    drive.core.on_phase(Phase.NAVIGATION)
    assert drive.step(joy(FWD)).fob_axis == LinearRequest(0.01)
    drive.core.on_phase(Phase.FOB_HOLD)
    assert drive.step(joy(FWD)).fob_axis == LinearRequest(None)
    assert drive.step(joy(FWD)).fob_axis is None


def test_stale_input_stops_a_moving_axis() -> None:
    drive = Driver(steering="baseline")
    drive.core.on_phase(Phase.RAILROADING)
    assert drive.step(joy(FWD)).et_axis == LinearRequest(ET_M_S)
    drive.now += 10**9  # a second without input
    out = drive.step()
    assert out.stale and out.et_axis == LinearRequest(None) and out.target == "et"


def test_retraction_overrides_the_stick_while_railroading() -> None:
    drive = Driver(retract_button=0, retract_speed_m_s=0.004)
    drive.core.on_phase(Phase.RAILROADING)
    assert drive.step(joy(FWD, pressed=(0,))).et_axis == LinearRequest(-0.004)


def test_waypoint_buttons_are_edge_triggered() -> None:
    drive = Driver(waypoint_buttons={1: "home", 2: "face"})
    outs = drive.hold(joy(pressed=(2,)), 5)
    assert [o.waypoints for o in outs] == [("face",), (), (), (), ()]
    drive.step(joy())
    assert drive.step(joy(pressed=(2,))).waypoints == ("face",)
    assert drive.step(joy(pressed=(1, 2))).waypoints == ("home",)


def test_waypoint_pauses_arm_velocity_until_the_stick_moves() -> None:
    drive = Driver(deadzone=0.1, **FAST)
    out = drive.step(joy(pressed=(1,)))
    assert out.waypoints == ("home",) and out.arm_velocity_m_s is None
    assert all(o.arm_velocity_m_s is None for o in drive.hold(joy((0.05, 0.0, 0.0)), 5))
    resumed = drive.hold(joy((1.0, 0.0, 0.0)), 2)
    assert resumed[-1].arm_velocity_m_s is not None and resumed[-1].arm_velocity_m_s[0] > 0


def test_buttons_beyond_the_device_are_not_pressed() -> None:
    drive = Driver(retract_button=20, waypoint_buttons={25: "far"})
    out = drive.step(Input((0.0, 0.0, 0.0), 1.0, (0, 0), (True, True)))
    assert out.et_axis is None and out.waypoints == ()


# --- stale input --------------------------------------------------------------------------


def test_no_input_yet_is_stale_zero() -> None:
    drive = Driver()
    out = drive.step(None)
    assert out.stale and out.arm_velocity_m_s == (0.0, 0.0, 0.0)
    assert out.tip_velocity_m_s == (0.0, 0.0, 0.0) and out.waypoints == ()


def test_stale_input_zeroes_velocity_at_once_and_stops_retraction() -> None:
    drive = Driver(deadzone=0.0, stale_after_s=0.1, max_decel_m_s2=0.1)
    drive.step(joy())
    drive.hold(joy((1.0, 0.0, 0.0), hat=(0, 1), pressed=(0,)), 30)
    assert drive.core.velocity[0] == pytest.approx(0.05)
    # the state stops coming: fresh for 100 ms, then stale
    fresh = [drive.step(None) for _ in range(5)]
    assert all(not o.stale for o in fresh)
    out = drive.step(None)
    assert out.stale
    assert out.arm_velocity_m_s == (0.0, 0.0, 0.0)  # not slewed down at 0.1 m/s²
    assert out.tip_velocity_m_s == (0.0, 0.0, 0.0)
    assert out.et_axis is not None and out.et_axis.velocity_m_s is None
    later = drive.step(None)
    assert later.et_axis is None and later.arm_velocity_m_s == (0.0, 0.0, 0.0)
    # a button held across the gap counts as a new press once input is back
    back = drive.step(joy(pressed=(1,)))
    assert not back.stale and back.waypoints == ("home",)


def test_stale_in_baseline_holds_the_tendons() -> None:
    drive = Driver(steering="baseline")
    drive.step(joy())
    drive.hold(joy(hat=(1, 0)), 20)
    assert drive.core.tendons[1] > 0
    outs = [drive.step(None) for _ in range(12)]
    stale = [o for o in outs if o.stale]
    assert len(stale) == 7  # the last state applies for stale_after_s (100 ms), then stale
    torque = stale[0].tendon_torque_nm
    assert torque is not None and torque[1] > 0
    assert all(o.tendon_torque_nm == torque for o in stale)


def test_a_button_shared_by_two_assignments_is_refused() -> None:
    with pytest.raises(ValueError, match="two assignments"):
        Mapping(retract_button=1, waypoint_buttons={1: "home"})
