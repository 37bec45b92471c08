"""The EPS loop as one in-process loop of the cores, with no FMI and no master.

The same equations as a co-simulation, stepped together in a hand-written
loop in the Gauss-Seidel order of :mod:`cosim.scenarios.runner`.  It is the
reference the co-simulation is checked against, and the speed floor of this
Python model in the benchmark.
"""

import math

import numpy as np

from cosim.models import ControllerCore, DriverCore, PlantCore, TireCore
from cosim.scenarios.runner import DIVERGENCE_LIMIT, SCENARIOS, resolve_parameters

__all__ = ["simulate_monolithic"]


def simulate_monolithic(scenario="parking", sections=None, params=None, stop_time=None, step=None):
    """Simulate a scenario of the EPS loop in one loop.

    Parameters are as for :func:`cosim.scenarios.runner.run_scenario`.

    Returns
    -------
    dict
        ``time`` and ``tau_s`` (every step, up to where the run stopped),
        ``diverged_at`` (s or None).
    """
    preset = SCENARIOS[scenario]
    parameters = resolve_parameters(preset, sections, params)
    stop_time = preset.stop_time if stop_time is None else stop_time
    h = preset.step if step is None else step
    plant = PlantCore(**parameters.get("plant", {}))
    controller = ControllerCore(**parameters.get("controller", {}))
    tire = TireCore(**parameters.get("tire", {}))
    driver = DriverCore(**parameters.get("driver", {}))
    controller.v_car = tire.v_car = preset.v_car
    for core in (plant, controller, tire, driver):
        core.initialize(0.0)
    n = max(1, math.ceil(stop_time / h - 1e-9))
    tau_s = np.empty(n + 1)
    tau_s[0] = plant.tau_s
    diverged_at = None
    taken = 0
    for i in range(n):
        t = i * h
        dt = h if i < n - 1 else stop_time - t
        driver.theta_1 = plant.theta_1
        driver.omega_1 = plant.omega_1
        driver.step(t, dt)
        tire.theta_2 = plant.theta_2
        tire.step(t, dt)
        controller.tau_s = plant.tau_s
        controller.step(t, dt)
        plant.tau_h = driver.tau_h
        plant.tau_l = tire.tau_l
        plant.tau_a_ref = controller.tau_a_ref
        plant.step(t, dt)
        taken = i + 1
        value = plant.tau_s
        tau_s[taken] = value
        if not math.isfinite(value) or abs(value) > DIVERGENCE_LIMIT:
            diverged_at = t + dt
            break
    time = np.arange(taken + 1) * h
    time[-1] = min(time[-1], stop_time)
    return {"time": time, "tau_s": tau_s[:taken + 1], "diverged_at": diverged_at}
