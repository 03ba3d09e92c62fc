"""The constrained airway (mouth opening 2.7 cm, a sharp oropharyngeal bend, the tongue in
the view): the centreline autopilot with the settings for it steers the FOB through the
glottis into the trachea, never into the oesophagus."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from bris.services.sim.airway import load_spec
from bris.services.sim.world import CentrelineAutopilot, SimWorld

NOMINAL_M_S = 0.03


def test_the_tuned_autopilot_reaches_the_trachea_of_the_constrained_airway() -> None:
    with SimWorld(load_spec("constrained"), seed=0) as world:
        pilot = CentrelineAutopilot.for_airway(world)
        assert pilot.approach_speed_m_s is not None  # the constrained settings
        g = world.geometry
        paths: set[str] = set()
        deepest = 0.0
        slowed = False
        while world.time_s < 14.0 and deepest < g.trachea_start_s_m + 0.004:
            pilot.update(10 * world.timestep_s)
            speed = pilot.insertion_speed_m_s(NOMINAL_M_S)
            slowed |= speed < NOMINAL_M_S
            world.set_insertion_velocity(speed)
            world.step(10)
            where = world.truth().tip_location
            paths.add(where.path)
            if where.path == "main":
                deepest = max(deepest, where.s_m)
        assert slowed  # through the laryngeal inlet at the approach speed
        assert paths == {"main"}  # never in the oesophagus
        assert deepest > g.trachea_start_s_m + 0.004  # past the glottis, in the trachea
