"""The simulated operator's behaviour, phase by phase, on the pure core."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from bris.schemas.messages import Cue, Phase, Zone
from bris.services.sim_operator.core import (
    NEXT,
    Action,
    OperatorProfile,
    Percept,
    SimulatedOperator,
    hat_from_misalignment,
)
from bris.services.sim_operator.service import project

DT = 0.01  # the joystick's 100 Hz
QUIET = {"stick_noise": 0.0, "tremor_amplitude": 0.0, "reaction_jitter_s": 0.0}


class Run:
    def __init__(self, seed: int = 0, **profile: Any) -> None:
        self.op = SimulatedOperator(OperatorProfile(**{**QUIET, **profile}), seed=seed)
        self.t = 0.0

    def hold(self, percept: Percept, seconds: float) -> list[Action]:
        out = []
        for _ in range(round(seconds / DT)):
            self.t += DT
            out.append(self.op.step(self.t, percept))
        return out


def allowing(phase: Phase, **fields: Any) -> Percept:
    if phase is Phase.NAVIGATION:
        fields.setdefault("misalignment_px", (0.0, 0.0))  # the lumen in view, centred
    nxt = NEXT.get(phase)
    return Percept(phase=phase, allowed_next=(nxt,) if nxt else (), **fields)


def requests(actions: list[Action]) -> list[Phase]:
    return [a.phase_request for a in actions if a.phase_request is not None]


@pytest.mark.parametrize(
    ("v_px", "hat"),
    [
        ((0.0, 0.0), (0, 0)),
        ((5.0, 5.0), (0, 0)),  # inside the deadband
        ((40.0, 0.0), (1, 0)),  # lumen to the right → hat right
        ((-40.0, 0.0), (-1, 0)),
        ((0.0, -40.0), (0, 1)),  # lumen above the centre (image y down) → hat up
        ((0.0, 40.0), (0, -1)),
        ((30.0, -30.0), (1, 1)),  # a diagonal
        ((40.0, 5.0), (1, 0)),  # a small component does not move its hat axis
    ],
)
def test_hat_points_the_tip_at_the_lumen(v_px: tuple[float, float], hat: tuple[int, int]) -> None:
    assert hat_from_misalignment(v_px, deadband_px=10.0) == hat


def test_it_acts_on_what_it_saw_a_reaction_time_ago() -> None:
    run = Run(reaction_time_s=0.3)
    far = allowing(Phase.NAVIGATION, cue=Cue.ADVANCE, carina_distance_m=0.1, zone=Zone.I)
    assert all(a.axes[1] == 0.0 for a in run.hold(far, 0.28))  # nothing seen yet
    assert run.hold(far, 0.05)[-1].axes[1] > 0.5  # advancing
    near = replace(far, cue=Cue.WITHDRAW, carina_distance_m=0.005, zone=Zone.III)
    early = run.hold(near, 0.25)
    assert all(a.axes[1] > 0 for a in early)  # still reacting to the old view
    assert run.hold(near, 0.1)[-1].axes[1] < 0  # then pulls back


def test_it_asks_for_the_next_phase_only_when_allowed() -> None:
    run = Run(reaction_time_s=0.0)
    assert requests(run.hold(Percept(phase=Phase.IDLE), 0.5)) == []
    assert requests(run.hold(allowing(Phase.IDLE), 0.5)) == [Phase.APPROACH]  # once


def test_a_refused_request_is_asked_again_a_while_later() -> None:
    run = Run(reaction_time_s=0.0, request_retry_s=1.0)
    out = run.hold(allowing(Phase.FOB_HOLD), 2.5)  # the supervisor stays in fob_hold
    assert requests(out) == [Phase.RAILROADING] * 3


def test_approach_presses_the_approach_button_and_waits_for_the_arm() -> None:
    run = Run(reaction_time_s=0.0, approach_button=2, press_s=0.2)
    moving = allowing(Phase.APPROACH, arm_moving=True, arm_waypoint="approach")
    out = run.hold(moving, 3.0)
    pressed = [a.buttons[2] for a in out]
    assert pressed[:19] == [True] * 19 and not any(pressed[21:])
    assert requests(out) == []
    done = run.hold(replace(moving, arm_moving=False, arm_waypoint=None), 0.5)
    assert requests(done) == [Phase.FINE_ALIGNMENT]


def presses(actions: list[Action], button: int) -> list[int]:
    """The steps at which ``button`` goes down."""
    down = [False] + [a.buttons[button] for a in actions]
    return [i for i, (was, now) in enumerate(itertools.pairwise(down)) if now and not was]


def test_a_press_the_arm_did_not_answer_is_pressed_again() -> None:
    run = Run(reaction_time_s=0.0, approach_button=2, press_s=0.2, arm_start_s=1.5)
    still = allowing(Phase.APPROACH, arm_moving=False)
    out = run.hold(still, 1.6)  # pressed 0.0-0.2 s; not yet given up on
    assert presses(out, 2) == [0] and requests(out) == []
    out = run.hold(still, 0.3)
    assert len(presses(out, 2)) == 1 and requests(out) == []  # 1.5 s after the first ended
    # the arm answers the second press: it waits for the move to end
    moving = run.hold(replace(still, arm_moving=True, arm_waypoint="approach"), 2.0)
    assert requests(moving) == [] and presses(moving, 2) == []
    assert requests(run.hold(still, 0.3)) == [Phase.FINE_ALIGNMENT]


def test_an_arm_that_never_moves_is_taken_as_there_after_the_last_press() -> None:
    run = Run(reaction_time_s=0.0, press_s=0.2, arm_start_s=1.0, press_attempts=3)
    out = run.hold(allowing(Phase.APPROACH, arm_moving=False), 5.0)
    pressed = presses(out, 2)
    asked = [i for i, a in enumerate(out) if a.phase_request is Phase.FINE_ALIGNMENT]
    assert len(pressed) == 3 and asked and asked[0] > pressed[-1]


def test_hands_off_the_stick_while_the_arm_moves_to_a_waypoint() -> None:
    run = Run(stick_noise=0.05, tremor_amplitude=0.02, reaction_time_s=0.0)
    moving = allowing(Phase.APPROACH, arm_moving=True, arm_waypoint="approach")
    assert all(a.axes == (0.0, 0.0, 0.0) for a in run.hold(moving, 1.0))
    aligning = run.hold(allowing(Phase.FINE_ALIGNMENT), 0.5)
    assert any(a.axes[0] != 0.0 for a in aligning)  # hands back on: tremor and noise


def test_navigation_advances_slows_and_reports_the_target() -> None:
    run = Run(reaction_time_s=0.0, target_distance_m=0.02, settle_s=0.5)
    far = run.hold(allowing(Phase.NAVIGATION, cue=Cue.ADVANCE, carina_distance_m=0.09), 0.2)
    near = run.hold(allowing(Phase.NAVIGATION, cue=Cue.ADVANCE, carina_distance_m=0.035), 0.2)
    assert far[-1].axes[1] > near[-1].axes[1] > 0
    # just beyond the window on Maintain: it creeps on, it does not wait there
    beyond = allowing(Phase.NAVIGATION, cue=Cue.MAINTAIN, carina_distance_m=0.027, zone=Zone.II)
    creeping = run.hold(beyond, 0.2)
    assert 0 < creeping[-1].axes[1] < near[-1].axes[1]
    assert requests(creeping) == []
    on = allowing(Phase.NAVIGATION, cue=Cue.MAINTAIN, carina_distance_m=0.021, zone=Zone.II)
    out = run.hold(on, 1.0)
    assert all(a.axes[1] == 0.0 for a in out)
    assert requests(out) == [Phase.TARGET_REACHED]
    assert run.op.corrective_withdrawals == 0


def test_a_withdraw_cue_is_one_corrective_withdrawal_until_cleared() -> None:
    run = Run(reaction_time_s=0.0, target_distance_m=0.02, withdrawal_merge_s=0.0)
    close = allowing(Phase.NAVIGATION, cue=Cue.WITHDRAW, carina_distance_m=0.008, zone=Zone.III)
    out = run.hold(close, 0.5)
    assert all(a.axes[1] < 0 for a in out)
    assert sum(a.withdrawal_started for a in out) == 1
    # back in Zone II but not yet at 2 cm: keeps withdrawing, no new count
    mid = allowing(Phase.NAVIGATION, cue=Cue.MAINTAIN, carina_distance_m=0.015, zone=Zone.II)
    assert all(a.axes[1] < 0 for a in run.hold(mid, 0.3))
    clear = replace(mid, carina_distance_m=0.021)
    assert run.hold(clear, 0.1)[-1].axes[1] == 0.0
    run.hold(close, 0.1)
    assert run.op.corrective_withdrawals == 2


def test_without_a_distance_it_advances_on_advance_or_by_eye_and_is_careful_on_maintain() -> None:
    run = Run(reaction_time_s=0.0, advance_stick=0.8, approach_stick=0.3)
    assert run.hold(allowing(Phase.NAVIGATION, cue=Cue.ADVANCE), 0.1)[-1].axes[1] == 0.8
    assert run.hold(allowing(Phase.NAVIGATION, cue=Cue.MAINTAIN), 0.1)[-1].axes[1] == 0.3
    unsure = allowing(Phase.NAVIGATION, cue=Cue.NONE, own_misalignment_px=(0.0, 0.0))
    assert run.hold(unsure, 0.1)[-1].axes[1] == 0.8  # by its own view (the supervisor creeps)


def test_it_steers_by_the_arrow_while_guidance_is_reliable_else_by_its_own_reading() -> None:
    run = Run(reaction_time_s=0.0, steer_deadband_px=10.0, own_deadband_px=18.0)
    both = {"misalignment_px": (40.0, 0.0), "own_misalignment_px": (-40.0, 0.0)}
    guided = allowing(Phase.NAVIGATION, cue=Cue.ADVANCE, **both)
    assert run.hold(guided, 0.1)[-1].hat == (1, 0)  # the arrow
    unsure = allowing(Phase.NAVIGATION, cue=Cue.NONE, **both)
    assert run.hold(unsure, 0.1)[-1].hat == (-1, 0)  # its own reading
    small = allowing(Phase.NAVIGATION, misalignment_px=None, own_misalignment_px=(15.0, 0.0))
    assert run.hold(small, 0.1)[-1].hat == (0, 0)  # by eye, a wider deadband


def test_a_lost_view_backs_off_steering_the_way_the_lumen_was() -> None:
    run = Run(reaction_time_s=0.0, lost_view_stick=0.25)
    run.hold(allowing(Phase.NAVIGATION, cue=Cue.ADVANCE, misalignment_px=(0.0, -40.0)), 0.1)
    lost = run.hold(allowing(Phase.NAVIGATION, cue=Cue.NONE, misalignment_px=None), 0.5)
    assert all(a.axes[1] == -0.25 and a.hat == (0, 1) for a in lost)
    assert sum(a.withdrawal_started for a in lost) == 1
    back = run.hold(allowing(Phase.NAVIGATION, cue=Cue.ADVANCE), 0.1)
    assert back[-1].axes[1] > 0 and run.op.corrective_withdrawals == 1


def test_pushing_on_without_progress_backs_off_a_centimetre_with_the_tip_relaxed() -> None:
    run = Run(reaction_time_s=0.0, stuck_window_s=4.0, stuck_progress_m=0.001, unstick_back_m=0.01)
    steer = {"cue": Cue.ADVANCE, "misalignment_px": (0.0, 40.0)}
    moving = [
        run.op.step(
            run.t + k * DT, allowing(Phase.NAVIGATION, fob_insertion_m=0.1 + k * 1e-4, **steer)
        )
        for k in range(1, 500)
    ]
    run.t += 499 * DT
    assert all(a.axes[1] > 0 for a in moving)  # 1 mm/s of progress: not stuck
    caught = allowing(Phase.NAVIGATION, fob_insertion_m=0.15, **steer)
    out = run.hold(caught, 8.5)  # the window that saw it moving ends first
    back = [a for a in out if a.axes[1] < 0]
    assert back and all(a.hat == (0, 0) for a in back)
    assert sum(a.withdrawal_started for a in out) == 1
    # it keeps backing off until a centimetre out, then pushes on again
    assert run.hold(replace(caught, fob_insertion_m=0.145), 0.1)[-1].axes[1] < 0
    assert run.hold(replace(caught, fob_insertion_m=0.139), 0.1)[-1].axes[1] > 0
    assert run.op.corrective_withdrawals == 1


def test_railroading_advances_until_the_tube_shows_then_withdraws_the_fob() -> None:
    run = Run(reaction_time_s=0.0, withdrawn_m=0.005)
    assert run.hold(allowing(Phase.RAILROADING), 0.2)[-1].axes[1] > 0
    shown = run.hold(allowing(Phase.RAILROADING, et_tip_visible=True), 0.2)
    assert shown[-1].axes[1] == 0.0 and requests(shown) == [Phase.FOB_WITHDRAWAL]
    back = run.hold(allowing(Phase.FOB_WITHDRAWAL, fob_insertion_m=0.2), 0.2)
    assert back[-1].axes[1] < 0 and requests(back) == []
    out = run.hold(allowing(Phase.FOB_WITHDRAWAL, fob_insertion_m=0.003), 0.2)
    assert requests(out) == [Phase.ARM_RETRACTION]


def test_noise_is_seeded() -> None:
    percept = allowing(Phase.NAVIGATION, cue=Cue.ADVANCE, carina_distance_m=0.08)
    profile = {"stick_noise": 0.05, "tremor_amplitude": 0.02, "reaction_jitter_s": 0.05}
    a = [x.axes for x in Run(seed=3, **profile).hold(percept, 1.0)]
    b = [x.axes for x in Run(seed=3, **profile).hold(percept, 1.0)]
    c = [x.axes for x in Run(seed=4, **profile).hold(percept, 1.0)]
    assert a == b and a != c
    assert all(-1.0 <= v <= 1.0 for axes in a for v in axes)


@pytest.mark.parametrize(
    ("direction", "expected"),
    [
        ((0.0, 0.0, 1.0), (0.0, 0.0)),
        ((1.0, 0.0, 1.0), (128.0 / math.tan(math.radians(50.0)), 0.0)),  # 45° right
        ((0.0, -0.2, 1.0), (0.0, -0.2 * 128.0 / math.tan(math.radians(50.0)))),  # up
        ((1.0, 0.0, 0.1), (128.0, 0.0)),  # off the image: on its edge
        ((0.0, 1.0, -1.0), (0.0, 128.0)),  # behind the camera: on the edge toward it
    ],
)
def test_a_direction_projects_into_the_fob_view(
    direction: tuple[float, float, float], expected: tuple[float, float]
) -> None:
    u, v = project(np.array(direction), 256, 100.0)
    assert u == pytest.approx(expected[0]) and v == pytest.approx(expected[1])


def test_backing_off_that_gains_nothing_gives_up_after_a_while() -> None:
    run = Run(reaction_time_s=0.0, stuck_window_s=1.0, unstick_timeout_s=2.0)
    caught = allowing(Phase.NAVIGATION, cue=Cue.ADVANCE, fob_insertion_m=0.15)
    out = run.hold(caught, 2.5)  # stuck after the window; then the axis will not move back
    assert sum(a.withdrawal_started for a in out) == 1 and out[-1].axes[1] < 0
    assert run.hold(caught, 1.0)[-1].axes[1] > 0  # 2 s of backing off gained nothing: go on


def test_the_oesophagus_seen_is_left_and_re_entered_carefully() -> None:
    run = Run(reaction_time_s=0.0, oesophagus_back_m=0.02, retry_stick=0.3)
    steer = {"cue": Cue.ADVANCE, "misalignment_px": (0.0, -40.0)}
    assert (
        run.hold(allowing(Phase.NAVIGATION, fob_insertion_m=0.13, **steer), 0.1)[-1].axes[1] > 0.5
    )
    slipped = allowing(Phase.NAVIGATION, fob_insertion_m=0.14, in_oesophagus=True, **steer)
    out = run.hold(slipped, 1.0)
    assert all(a.axes[1] < 0 and a.hat == (0, 0) for a in out)  # out of it, tip relaxed
    assert sum(a.withdrawal_started for a in out) == 1
    # out of the oesophagus at 12 cm: still backing off, 2 cm more
    cleared = allowing(Phase.NAVIGATION, fob_insertion_m=0.12, **steer)
    assert run.hold(cleared, 0.1)[-1].axes[1] < 0
    assert run.hold(replace(cleared, fob_insertion_m=0.105), 0.1)[-1].axes[1] < 0
    # then on again, slowly and steering, until past where it slipped in
    again = run.hold(replace(cleared, fob_insertion_m=0.099), 0.1)
    assert again[-1].axes[1] == pytest.approx(0.3) and again[-1].hat == (0, 1)
    assert run.hold(replace(cleared, fob_insertion_m=0.141), 0.1)[-1].axes[1] > 0.5
    assert run.op.corrective_withdrawals == 1


def test_a_target_reached_in_the_oesophagus_goes_back_to_navigation() -> None:
    run = Run(reaction_time_s=0.0)
    phase = Percept(
        phase=Phase.TARGET_REACHED,
        allowed_next=(Phase.FOB_HOLD, Phase.NAVIGATION),
        cue=Cue.MAINTAIN,
        carina_distance_m=0.02,
        misalignment_px=(0.0, 0.0),
        fob_insertion_m=0.2,
        in_oesophagus=True,
    )
    out = run.hold(phase, 0.3)
    assert requests(out) == [Phase.NAVIGATION] and out[-1].axes[1] < 0


def test_a_lumen_off_the_views_edge_is_a_lost_view_and_off_centre_it_steers_first() -> None:
    run = Run(reaction_time_s=0.0, view_edge_px=112.0, off_centre_px=64.0, approach_stick=0.3)
    own = {"cue": Cue.NONE, "misalignment_px": None}
    centred = run.hold(allowing(Phase.NAVIGATION, own_misalignment_px=(0.0, -20.0), **own), 0.1)
    assert centred[-1].axes[1] == pytest.approx(0.8)  # by eye, the lumen ahead: on
    off = run.hold(allowing(Phase.NAVIGATION, own_misalignment_px=(0.0, -90.0), **own), 0.1)
    assert off[-1].axes[1] == pytest.approx(0.3) and off[-1].hat == (0, 1)
    gone = run.hold(allowing(Phase.NAVIGATION, own_misalignment_px=(-30.0, -128.0), **own), 0.5)
    assert all(a.axes[1] < 0 and a.hat == (0, 1) for a in gone)  # back off, steering to it
    assert sum(a.withdrawal_started for a in gone) == 1
    back = run.hold(allowing(Phase.NAVIGATION, own_misalignment_px=(0.0, -100.0), **own), 0.1)
    assert back[-1].axes[1] == pytest.approx(0.3) and run.op.corrective_withdrawals == 1


def test_backing_off_again_within_a_few_seconds_is_the_same_correction() -> None:
    run = Run(reaction_time_s=0.0, withdrawal_merge_s=3.0)
    ahead = allowing(Phase.NAVIGATION, cue=Cue.NONE, misalignment_px=None)
    seen, gone = (0.0, -20.0), (0.0, -128.0)
    for pause_s in (1.0, 2.0, 4.0):  # the lumen off the edge for 0.5 s, then back in view
        run.hold(replace(ahead, own_misalignment_px=gone), 0.5)
        run.hold(replace(ahead, own_misalignment_px=seen), pause_s)
    # three back-offs: the second 1 s after the first, the third 2 s after it: one
    # correction; the fourth, 4 s after the third: another
    run.hold(replace(ahead, own_misalignment_px=gone), 0.5)
    assert run.op.corrective_withdrawals == 2


def test_a_lumen_that_stays_at_the_edge_is_crept_on_with_the_tip_bent_then_backed_off() -> None:
    run = Run(
        reaction_time_s=0.0,
        view_edge_px=112.0,
        edge_near_px=96.0,
        edge_patience_s=3.0,
        edge_creep_m=0.03,
        creep_stick=0.15,
    )
    edge = allowing(
        Phase.NAVIGATION,
        cue=Cue.NONE,
        misalignment_px=None,
        own_misalignment_px=(0.0, -118.0),
        fob_insertion_m=0.08,
    )
    first = run.hold(edge, 2.9)  # steered toward it but still at the edge: a lost view
    assert all(a.axes[1] < 0 and a.hat == (0, 1) for a in first)
    crept = run.hold(edge, 1.0)[20:]  # then: the tip is bent as far as it goes, creep on
    assert all(a.axes[1] == pytest.approx(0.15, abs=0.1) and a.hat == (0, 1) for a in crept)
    assert all(a.axes[1] > 0 for a in crept)
    further = replace(edge, fob_insertion_m=0.08 + 0.031)  # 3 cm on and still at the edge
    assert all(a.axes[1] < 0 for a in run.hold(further, 0.5))  # back off as from a lost view
    # in view again (well inside the edge): the ordinary rules, the patience from the start
    inside = replace(edge, own_misalignment_px=(0.0, -40.0))
    assert run.hold(inside, 0.1)[-1].axes[1] == pytest.approx(0.8, abs=0.1)
    assert all(a.axes[1] < 0 for a in run.hold(edge, 1.0))
