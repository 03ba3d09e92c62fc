"""The carriage's full push cannot drive the FOB through the simulated airway's walls.

The insertion carriage pushes with up to ``FobParams.carriage_force_limit_n`` (60 N). Before
the anti-buckling guide outside the mouth, the full-length mouthpiece channel, a wall-thick
glottic diaphragm and thick dead-end caps, that push buckled the shaft out of the mouth and
through the walls (tip jumps of 2 m/s, 920 N). Here the FOB is driven in at the screw's top
speed for 5 s, straight or with one tendon pulled hard into a wall, until the carriage stalls.
"""

from __future__ import annotations

import numpy as np
import pytest

from bris.services.sim.airway import load_spec
from bris.services.sim.mjcf import DEAD_ENDS
from bris.services.sim.world import N_TENDONS, SimWorld

#: A node's centre may sit this far beyond the modelled wall surface (the FOB's radius is
#: 3 mm and the soft wall gives a few millimetres under the carriage's push); a breach of
#: the wall puts it centimetres out.
OUTSIDE_TOLERANCE_M = 0.006
#: The tip's largest step in one 20 ms control period (0.75 m/s): beyond it, it punched
#: through something.
MAX_TIP_STEP_M = 0.015


def _beyond_wall_m(world: SimWorld) -> float:
    """How far the FOB's nodes inside the body lie beyond the airway's wall at worst (m;
    negative inside). A node past a dead end's cap counts from the cap's rim."""
    layout = world.document.layout
    nodes, _ = world.centreline_m()
    ends = [
        (lumen.centre_m[-1], max(float(lumen.semi_p_m[-1]), float(lumen.semi_l_m[-1])))
        for lumen in layout.lumens
        if lumen.name in DEAD_ENDS
    ]
    inside = nodes[nodes[:, 0] < -0.01]  # past the incisors
    beyond = -layout.depth_inside_m(inside)
    for centre, radius in ends:
        beyond = np.minimum(beyond, np.linalg.norm(inside - centre, axis=1) - radius)
    return float(np.max(beyond, initial=-1.0))


@pytest.mark.parametrize(
    ("airway", "tendon"),
    [("standard", None), ("standard", 2), ("constrained", None)],
    ids=["standard-straight", "standard-pulled-down", "constrained-straight"],
)
def test_the_carriage_cannot_push_the_fob_through_a_wall(airway: str, tendon: int | None) -> None:
    world = SimWorld(load_spec(airway), seed=0)
    world.set_insertion_velocity(world.axis_max_speed_m_s)
    for i in range(N_TENDONS):
        world.set_torque_enabled(i, tendon is not None)
        world.set_goal_torque(i, 0.3 if i == tendon else 0.0)
    worst, largest_step, stalled = -1.0, 0.0, False
    previous = world.tip_state().position_m.copy()
    while world.time_s < 5.0:  # each stalls the carriage after 3-4 s
        world.step(10)
        tip = world.tip_state().position_m
        largest_step = max(largest_step, float(np.linalg.norm(tip - previous)))
        previous = tip.copy()
        stalled = stalled or world.carriage_stalled
        if world.steps % 50 == 0:
            worst = max(worst, _beyond_wall_m(world))
    worst = max(worst, _beyond_wall_m(world))
    assert largest_step < MAX_TIP_STEP_M
    assert worst < OUTSIDE_TOLERANCE_M
    assert stalled  # it did push with all the carriage has
