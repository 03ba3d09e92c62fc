"""A simulated Operator A, pure: what they perceive in → the joystick and phase requests out.

It stands in for the clinician in trials and the demo. It sees what the console shows
(:class:`Percept`): the procedure phase and its allowed next steps, and — with visual
guidance — perception's cue, zone, tip-to-carina distance and the lumen arrow; and it
reads the anatomy in the raw endoscope image itself, as a bronchoscopist does (the shell
supplies that reading, coarser than the arrow: :class:`OperatorProfile` and the service
say how much). It steers by the arrow while guidance is reliable, by its own reading
otherwise (no guidance, or perception unsure, as in the pharynx). It acts through the
joystick, with the teleop mapping's assignments (``bris.services.teleop.core``): the hat
steers, the advance axis (y) advances what the phase gives the stick, buttons go to
waypoints. Human-like:

- **reaction time**: it acts on the newest percept at least ``reaction_time_s`` old
  (plus a seeded jitter per decision);
- **noise**: stick noise and a tremor on every axis; the hat is a 3×3 switch, so steering is
  bang-bang with a deadband on the lumen vector, and a seeded chance of a late release;
- **corrections**: a Withdraw cue (or its own estimate inside 1 cm of the carina) pulls the
  FOB back until the cue clears; a lost view (no lumen to aim at, or no reliable guidance)
  backs it off slowly, steering the way the lumen last was, until it shows again; and when
  pushing on gains no insertion (the tip caught on the wall: the axis does not move) it
  lets the tip straighten and backs off a centimetre before trying again; and when the view
  shows the oesophagus (its own reading: a collapsed muscular tube, no tracheal rings) it
  pulls back out of it and a little further, then goes on carefully (slowly, steering by
  the lumen) past where it had slipped in; a lumen that stays at the view's edge while it
  steers toward it (the tip bent as far as it goes) is crept on for a few centimetres with
  the flexion held, so the scope follows the bend, before it backs off — each start of any
  of these but the creep counts as a
  corrective withdrawal, unless it follows the last back-off within a few seconds (working
  the scope back and forth is one correction);
- it asks for the next phase only when the phase's goal is met and the supervisor lists it
  in ``allowed_next``.

No clock, no bus: :meth:`SimulatedOperator.step` takes the time and a percept, returns a
:class:`Action`. The randomness is a numpy Generator seeded at construction.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from bris.schemas.messages import ZONE_III_BELOW_M, Cue, Phase, Zone

Axes = tuple[float, float, float]
Hat = tuple[int, int]


class OperatorProfile(BaseModel):
    """How the simulated operator behaves (config ``operator.*``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    reaction_time_s: float = Field(default=0.25, ge=0.0, le=2.0)
    reaction_jitter_s: float = Field(default=0.05, ge=0.0, le=1.0, description="SD per decision")
    stick_noise: float = Field(default=0.03, ge=0.0, le=0.5, description="SD, normalised stick")
    tremor_amplitude: float = Field(default=0.02, ge=0.0, le=0.5)
    tremor_hz: float = Field(default=8.0, gt=0.0, le=30.0)
    steer_deadband_px: float = Field(default=10.0, ge=0.0, description="|arrow| ignored below")
    own_deadband_px: float = Field(
        default=18.0, ge=0.0, description="without the arrow, misalignment judged by eye"
    )
    late_release_p: float = Field(default=0.1, ge=0.0, le=1.0, description="hat held a step late")
    advance_stick: float = Field(default=0.8, gt=0.0, le=1.0, description="far from target")
    approach_stick: float = Field(default=0.3, gt=0.0, le=1.0, description="near the target")
    #: just beyond the target window on a Maintain cue: creep on (the operator once held
    #: still here, and a trial waited 180 s at 28 mm for a target of 20 ± 4 mm)
    creep_stick: float = Field(default=0.15, gt=0.0, le=1.0, description="nearly on target")
    slow_down_m: float = Field(default=0.03, gt=0.0, description="beyond the target: slow down")
    withdraw_stick: float = Field(default=0.4, gt=0.0, le=1.0)
    lost_view_stick: float = Field(default=0.25, gt=0.0, le=1.0, description="backing off")
    withdrawal_merge_s: float = Field(
        default=3.0, ge=0.0, description="a back-off this soon after the last: the same one"
    )
    #: the lumen this far from the image centre (either axis) has gone off the view's edge
    view_edge_px: float = Field(default=112.0, gt=0.0, description="lumen lost beyond")
    off_centre_px: float = Field(
        default=64.0, gt=0.0, description="the lumen this far off-centre: advance slowly"
    )
    edge_near_px: float = Field(default=96.0, gt=0.0, description="the lumen about the edge")
    edge_patience_s: float = Field(
        default=3.0, gt=0.0, description="the lumen about the edge this long: creep on, bent"
    )
    edge_creep_m: float = Field(
        default=0.03, ge=0.0, description="creeping on at the edge: at most this far"
    )
    throttle: float = Field(default=0.8, ge=0.0, le=1.0)
    target_distance_m: float = Field(default=0.02, gt=0.0, description="FOB tip above carina")
    target_tolerance_m: float = Field(default=0.004, gt=0.0)
    zone3_distance_m: float = Field(
        default=ZONE_III_BELOW_M, gt=0.0, description="withdraw inside this"
    )
    settle_s: float = Field(default=0.5, ge=0.0, description="on target this long → reached")
    fine_alignment_s: float = Field(default=2.0, ge=0.0)
    fine_alignment_stick: float = Field(default=0.15, ge=0.0, le=1.0)
    withdrawn_m: float = Field(default=0.005, ge=0.0, description="FOB out: insertion below")
    stuck_window_s: float = Field(
        default=4.0, gt=0.0, description="pushing on this long with no progress → stuck"
    )
    stuck_progress_m: float = Field(
        default=0.001, ge=0.0, description="insertion gained in the window below this: stuck"
    )
    unstick_back_m: float = Field(default=0.01, gt=0.0, description="backed off when stuck")
    unstick_timeout_s: float = Field(
        default=6.0, gt=0.0, description="backing off gains nothing this long: go on"
    )
    oesophagus_back_m: float = Field(
        default=0.02, gt=0.0, description="out of the oesophagus: backed off this much more"
    )
    retry_stick: float = Field(
        default=0.3, gt=0.0, le=1.0, description="re-advancing where it slipped in"
    )
    press_s: float = Field(default=0.2, gt=0.0, le=2.0, description="a button is held this long")
    arm_start_s: float = Field(
        default=1.5, gt=0.0, description="the arm not moving this long after a press: unseen"
    )
    press_attempts: int = Field(default=3, ge=1, le=10, description="waypoint presses at most")
    request_retry_s: float = Field(
        default=1.0, gt=0.0, description="a refused phase request is asked again this late"
    )
    approach_button: int = Field(default=2, ge=0, lt=32)
    home_button: int = Field(default=1, ge=0, lt=32)
    buttons: int = Field(default=12, ge=1, le=32, description="the stick's button count")


@dataclass(frozen=True)
class Percept:
    """What the operator sees at one instant (the console, the mouthpiece view, the rig)."""

    phase: Phase | None
    allowed_next: tuple[Phase, ...] = ()
    cue: Cue | None = None  # None: no guidance shown (or no assessment)
    zone: Zone | None = None
    carina_distance_m: float | None = None
    misalignment_px: tuple[float, float] | None = None  # the guidance arrow: x right, y down
    #: where the operator's own reading of the anatomy says the lumen is (the same frame)
    own_misalignment_px: tuple[float, float] | None = None
    arm_moving: bool = False
    arm_waypoint: str | None = None
    fob_insertion_m: float = 0.0
    et_tip_visible: bool = False
    #: the operator's own reading of the view: the tip is in the oesophagus
    in_oesophagus: bool = False


@dataclass(frozen=True)
class Action:
    axes: Axes
    throttle: float
    hat: Hat
    buttons: tuple[bool, ...]
    phase_request: Phase | None = None
    #: True on the step a corrective withdrawal starts.
    withdrawal_started: bool = False


#: The phase each phase leads to when its goal is met (the operator's plan).
NEXT: dict[Phase, Phase] = {
    Phase.IDLE: Phase.APPROACH,
    Phase.APPROACH: Phase.FINE_ALIGNMENT,
    Phase.FINE_ALIGNMENT: Phase.NAVIGATION,
    Phase.NAVIGATION: Phase.TARGET_REACHED,
    Phase.TARGET_REACHED: Phase.FOB_HOLD,
    Phase.FOB_HOLD: Phase.RAILROADING,
    Phase.RAILROADING: Phase.FOB_WITHDRAWAL,
    Phase.FOB_WITHDRAWAL: Phase.ARM_RETRACTION,
    Phase.ARM_RETRACTION: Phase.COMPLETE,
}


def hat_from_misalignment(v_px: tuple[float, float], deadband_px: float) -> Hat:
    """Steer toward the lumen: image x right → hat right; image y down → hat down."""
    vx, vy = v_px
    if math.hypot(vx, vy) <= deadband_px:
        return (0, 0)
    # Each hat axis only when its component is a fair share of the vector (a 3×3 switch).
    share = 0.4 * math.hypot(vx, vy)
    hx = 0 if abs(vx) < share else int(math.copysign(1, vx))
    hy = 0 if abs(vy) < share else -int(math.copysign(1, vy))
    return (hx, hy)


@dataclass
class SimulatedOperator:
    profile: OperatorProfile
    seed: int = 0
    corrective_withdrawals: int = 0
    _rng: np.random.Generator = field(init=False)
    _seen: deque[tuple[float, Percept]] = field(default_factory=deque)
    _phase_since_s: float | None = None
    _phase: Phase | None = None
    _on_target_since_s: float | None = None
    _withdrawing: bool = False
    _pressed: int | None = None
    _press_until_s: float = -1.0
    _presses: int = 0
    _arm_moved: bool = False
    _requested: Phase | None = None
    _requested_at_s: float = 0.0
    _hat: Hat = (0, 0)
    _last_steer: Hat = (0, 0)
    _lost: bool = False
    _edge_since_s: float | None = None  # the lumen near the view's edge since
    _edge_creep_from_m: float | None = None  # creeping on at the edge from this insertion
    _off_centre: bool = False
    _backed_s: float = -math.inf  # the last step that backed off in navigation
    _delay_s: float = 0.0
    #: (since, insertion then) while pushing forward; None while not pushing.
    _push_from: tuple[float, float] | None = None
    #: Backing off after getting stuck, down to this insertion, until this time at most.
    _unstick_to_m: float | None = None
    _unstick_until_s: float = 0.0
    #: Escaping the oesophagus: the insertion it was seen at; once out of it, the insertion
    #: to back off to (until a time at most); then re-advancing carefully up to the first.
    _oesophagus_at_m: float | None = None
    _escape_to_m: float | None = None
    _escape_until_s: float = 0.0
    _careful_to_m: float | None = None

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._delay_s = self._draw_delay()

    def _draw_delay(self) -> float:
        p = self.profile
        return max(0.0, p.reaction_time_s + p.reaction_jitter_s * float(self._rng.normal()))

    def _delayed(self, now_s: float, percept: Percept) -> Percept | None:
        """The newest percept at least the reaction time old (None before the first)."""
        self._seen.append((now_s, percept))
        cutoff = now_s - self._delay_s
        while len(self._seen) >= 2 and self._seen[1][0] <= cutoff:
            self._seen.popleft()
        return self._seen[0][1] if self._seen[0][0] <= cutoff else None

    def step(self, now_s: float, percept: Percept) -> Action:
        seen = self._delayed(now_s, percept)
        if seen is None or seen.phase is None:
            return self._act(now_s, (0.0, 0.0, 0.0), (0, 0), self._held(now_s))
        if seen.phase != self._phase:
            self._phase, self._phase_since_s = seen.phase, now_s
            self._on_target_since_s, self._pressed, self._requested = None, None, None
            self._presses, self._arm_moved = 0, False
            self._withdrawing = False
            self._push_from, self._unstick_to_m = None, None
            self._oesophagus_at_m = self._escape_to_m = self._careful_to_m = None
            self._delay_s = self._draw_delay()
        in_phase_s = now_s - (self._phase_since_s or now_s)
        phase = seen.phase
        forward = 0.0
        hat: Hat = (0, 0)
        done = False
        started_withdrawal = False
        p = self.profile
        if phase is Phase.IDLE:
            done = True
        elif phase in (Phase.APPROACH, Phase.ARM_RETRACTION):
            button = p.approach_button if phase is Phase.APPROACH else p.home_button
            self._arm_moved = self._arm_moved or seen.arm_moving
            # The arm not moving a while after the press: the press went unseen; press again.
            unseen = not self._arm_moved and now_s - self._press_until_s >= p.arm_start_s
            if self._pressed is None or (unseen and self._presses < p.press_attempts):
                self._pressed, self._press_until_s = button, now_s + p.press_s
                self._presses += 1
                unseen = False
            # arrived: the move it asked for has ended — or it never started, after every try
            # (the arm already there)
            done = not seen.arm_moving and (
                (self._arm_moved and in_phase_s > 1.0)
                or (unseen and self._presses >= p.press_attempts)
            )
        elif phase is Phase.FINE_ALIGNMENT:
            forward = p.fine_alignment_stick * math.sin(2 * math.pi * 0.5 * in_phase_s)
            done = in_phase_s >= p.fine_alignment_s
        elif phase in (Phase.NAVIGATION, Phase.TARGET_REACHED):
            forward, hat, done, started_withdrawal = self._navigate(now_s, seen)
            done = done or phase is Phase.TARGET_REACHED
        elif phase is Phase.FOB_HOLD:
            done = True
        elif phase is Phase.RAILROADING:
            forward = 0.0 if seen.et_tip_visible else p.advance_stick
            done = seen.et_tip_visible
        elif phase is Phase.FOB_WITHDRAWAL:
            done = seen.fob_insertion_m <= p.withdrawn_m
            forward = 0.0 if done else -p.advance_stick
        request = None
        nxt = NEXT.get(phase)
        if seen.in_oesophagus and phase in (Phase.TARGET_REACHED, Phase.FOB_HOLD):
            # not where the tube must go: back to navigation (the FOB comes out first)
            nxt, done = Phase.NAVIGATION, True
        # Asked once; asked again if the supervisor has not moved on a while later (refused).
        asked = self._requested == nxt and now_s - self._requested_at_s < p.request_retry_s
        if done and nxt is not None and nxt in seen.allowed_next and not asked:
            request, self._requested, self._requested_at_s = nxt, nxt, now_s
        # While the arm moves to a waypoint the operator lets go of the stick (a touch would
        # take over from the move).
        hands_off = phase in (Phase.APPROACH, Phase.ARM_RETRACTION)
        action = self._act(
            now_s, (0.0, forward, 0.0), hat, self._held(now_s), request, hands_off=hands_off
        )
        # One working of the scope back and forth is one correction: a back-off that starts
        # within ``withdrawal_merge_s`` of the last one's end is not counted again.
        if started_withdrawal and now_s - self._backed_s > p.withdrawal_merge_s:
            self.corrective_withdrawals += 1
            action = Action(**{**action.__dict__, "withdrawal_started": True})
        if forward < 0 and phase in (Phase.NAVIGATION, Phase.TARGET_REACHED):
            self._backed_s = now_s
        return action

    def _held(self, now_s: float) -> int | None:
        return self._pressed if now_s < self._press_until_s else None

    def _navigate(self, now_s: float, seen: Percept) -> tuple[float, Hat, bool, bool]:
        p = self.profile
        escaping = self._escape_oesophagus(now_s, seen)
        if escaping is not None:
            return escaping
        if self._unstick_to_m is not None:
            if seen.fob_insertion_m > self._unstick_to_m and now_s < self._unstick_until_s:
                return -p.withdraw_stick, (0, 0), False, False  # tip relaxed, backing off
            self._unstick_to_m = None
        forward, hat, done, started = self._guide(now_s, seen)
        if self._off_centre and forward > p.approach_stick:
            forward = p.approach_stick  # steer first: slowly while the lumen is well off-centre
        if forward < p.approach_stick or started:
            self._push_from = None
        elif self._push_from is None:
            self._push_from = (now_s, seen.fob_insertion_m)
        elif now_s - self._push_from[0] >= p.stuck_window_s:
            if seen.fob_insertion_m - self._push_from[1] < p.stuck_progress_m:
                self._push_from = None
                self._unstick_to_m = seen.fob_insertion_m - p.unstick_back_m
                self._unstick_until_s = now_s + p.unstick_timeout_s
                self._on_target_since_s = None
                return -p.withdraw_stick, (0, 0), False, True
            self._push_from = (now_s, seen.fob_insertion_m)
        if self._careful_to_m is not None:
            if seen.fob_insertion_m >= self._careful_to_m:
                self._careful_to_m = None
            else:
                forward = min(forward, p.retry_stick)
        return forward, hat, done, started

    def _escape_oesophagus(
        self, now_s: float, seen: Percept
    ) -> tuple[float, Hat, bool, bool] | None:
        """Out of the oesophagus with the tip relaxed, then ``oesophagus_back_m`` more: the
        step's (forward, hat, goal met, a withdrawal starts), or None when not escaping."""
        p = self.profile
        if seen.in_oesophagus:
            began = self._oesophagus_at_m is None
            if began:
                self._oesophagus_at_m = seen.fob_insertion_m
            self._escape_to_m = None
            self._push_from = self._unstick_to_m = self._on_target_since_s = None
            return -p.withdraw_stick, (0, 0), False, began
        if self._oesophagus_at_m is None:
            return None
        if self._escape_to_m is None:  # the view has just cleared
            self._escape_to_m = seen.fob_insertion_m - p.oesophagus_back_m
            self._escape_until_s = now_s + p.unstick_timeout_s
        if seen.fob_insertion_m > self._escape_to_m and now_s < self._escape_until_s:
            return -p.withdraw_stick, (0, 0), False, False
        self._careful_to_m, self._oesophagus_at_m = self._oesophagus_at_m, None
        return None

    def _guide(self, now_s: float, seen: Percept) -> tuple[float, Hat, bool, bool]:
        """Navigation by what the operator sees: (forward stick, hat, goal met, a corrective
        withdrawal starts)."""
        p = self.profile
        distance = seen.carina_distance_m
        too_close = seen.cue is Cue.WITHDRAW or (
            distance is not None and distance < p.zone3_distance_m
        )
        started = too_close and not self._withdrawing
        # Once pulling back, keep going until back at the target's far edge (hysteresis).
        cleared = (
            distance >= p.target_distance_m
            if distance is not None
            else seen.cue is not Cue.WITHDRAW
        )
        if self._withdrawing and cleared and not too_close:
            self._withdrawing = False
        self._withdrawing = self._withdrawing or too_close
        # Steer by the guidance arrow while guidance is reliable, else by one's own reading.
        arrow = seen.misalignment_px if seen.cue not in (None, Cue.NONE) else None
        aim = arrow if arrow is not None else seen.own_misalignment_px
        deadband = p.steer_deadband_px if arrow is not None else p.own_deadband_px
        self._off_centre = aim is not None and max(abs(aim[0]), abs(aim[1])) > p.off_centre_px
        hat = (0, 0)
        if aim is not None:
            hat = hat_from_misalignment(aim, deadband)
        if hat == (0, 0) and self._hat != (0, 0) and self._rng.random() < p.late_release_p:
            hat = self._hat  # released a moment late
        self._hat = hat
        if self._withdrawing:
            self._on_target_since_s = None
            self._lost = False
            return -p.withdraw_stick, hat, False, started
        at_edge = aim is not None and max(abs(aim[0]), abs(aim[1])) >= p.view_edge_px
        near_edge = aim is not None and max(abs(aim[0]), abs(aim[1])) >= p.edge_near_px
        if not near_edge:
            self._edge_since_s = self._edge_creep_from_m = None
        elif self._edge_since_s is None:
            self._edge_since_s = now_s
        if (
            near_edge
            and self._edge_since_s is not None
            and now_s - self._edge_since_s >= p.edge_patience_s
        ):
            # At (or about) the edge for a while although steered toward it: the tip is bent
            # as far as it goes. Creep on with the flexion held (the scope follows the bend
            # round), up to ``edge_creep_m``; then back off as from a lost view.
            if self._edge_creep_from_m is None:
                self._edge_creep_from_m = seen.fob_insertion_m
            if seen.fob_insertion_m - self._edge_creep_from_m < p.edge_creep_m:
                self._lost = False
                self._push_from = None
                self._last_steer = hat
                return p.creep_stick, hat, False, False
        if aim is None or at_edge:
            # The view is lost (nothing to aim at, or the lumen gone off its edge): back off
            # slowly, steering the way the lumen is (or last was), until it shows again.
            # Each episode is a corrective withdrawal.
            began = not self._lost
            self._lost = True
            self._on_target_since_s = None
            if at_edge:
                self._last_steer = hat
            return -p.lost_view_stick, self._last_steer, False, began
        self._lost = False
        if hat != (0, 0):
            self._last_steer = hat
        if distance is None:
            # No distance to judge by (the carina not in view yet): go on while guidance
            # says Advance, or while perception cannot judge (cue none: the pharynx) and
            # one's own view shows the way — the supervisor holds the speed down then;
            # carefully while guidance says Maintain.
            by_eye = seen.cue in (None, Cue.NONE) and seen.own_misalignment_px is not None
            forward = p.advance_stick if seen.cue is Cue.ADVANCE or by_eye else p.approach_stick
            return forward, hat, False, False
        error = distance - p.target_distance_m
        on_target = abs(error) <= p.target_tolerance_m and seen.cue is not Cue.ADVANCE
        if on_target:
            if self._on_target_since_s is None:
                self._on_target_since_s = now_s
            reached = now_s - self._on_target_since_s >= p.settle_s
            return 0.0, hat, reached, False
        self._on_target_since_s = None
        if error < 0:  # short of the carina's 2 cm mark: ease back
            return -p.approach_stick, hat, False, False
        forward = p.advance_stick if error > p.slow_down_m else p.approach_stick
        if seen.cue is Cue.MAINTAIN and error <= p.target_tolerance_m * 2:
            forward = p.creep_stick
        return forward, hat, False, False

    def _act(
        self,
        now_s: float,
        axes: Axes,
        hat: Hat,
        press: int | None = None,
        request: Phase | None = None,
        *,
        hands_off: bool = False,
    ) -> Action:
        p = self.profile
        tremor = p.tremor_amplitude * math.sin(2 * math.pi * p.tremor_hz * now_s)
        noise = self._rng.normal(0.0, p.stick_noise, size=3) if p.stick_noise > 0 else (0, 0, 0)
        if hands_off:
            tremor, noise = 0.0, (0, 0, 0)
        noisy = tuple(
            max(-1.0, min(1.0, a + float(n) + tremor)) for a, n in zip(axes, noise, strict=True)
        )
        buttons = tuple(i == press for i in range(p.buttons))
        return Action(
            axes=(noisy[0], noisy[1], noisy[2]),
            throttle=p.throttle,
            hat=hat,
            buttons=buttons,
            phase_request=request,
        )
