"""Every deployable service, by the name ``bris run NAME`` takes. Modules load lazily."""

from __future__ import annotations

import importlib

from bris.shared.service import ServiceDefinition

#: service name → module that defines ``DEFINITION``.
SERVICES: dict[str, str] = {
    "arm-driver": "bris.services.arm_driver.service",
    "camera": "bris.services.camera.service",
    "console": "bris.services.console.service",
    "joystick": "bris.services.joystick.service",
    "linear-driver": "bris.services.linear_driver.service",
    "mpc": "bris.services.mpc.service",
    "perception": "bris.services.perception.service",
    "recorder": "bris.services.recorder.service",
    "sim": "bris.services.sim.service",
    "supervisor": "bris.services.supervisor.service",
    "sim-operator": "bris.services.sim_operator.service",
    "synthetic": "bris.services.synthetic.service",
    "teleop": "bris.services.teleop.service",
    "tendon-driver": "bris.services.tendon_driver.service",
}


def definition(name: str) -> ServiceDefinition:  # type: ignore[type-arg]
    if name not in SERVICES:
        known = ", ".join(sorted(SERVICES))
        raise KeyError(f"no service {name!r}; the services are: {known}")
    module = importlib.import_module(SERVICES[name])
    found: ServiceDefinition = module.DEFINITION  # type: ignore[type-arg]
    return found
