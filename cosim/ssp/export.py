"""Export a scenario of the EPS loop as an SSP 1.0 file.

The archive holds the run's FMUs under ``resources/`` (plant, controller,
tire or vehicle, driver; or with ``system=True`` EpsSystem in place of the
controller and the plant), their connected inputs and their outputs as
connectors, the connections of the run's :func:`cosim.scenarios.runner.layout`
(those of :data:`cosim.scenarios.runner.EPS_CONNECTIONS`, renamed), one inline
parameter binding per component (every parameter at its value for the run,
and the unconnected inputs, the speeds ``v_car``, at their constant value),
and a ``ssd:DefaultExperiment`` with the communication step as the Open
Simulation Platform annotation that libcosim reads, beside OMSimulator's own
annotations (its master's step on the system, its simulation information on
the experiment; see :func:`cosim.ssp.ssd.write_ssd`).  The SSD's name is the
scenario's as an identifier, which OMSimulator requires (``driving_vehicle``).

The unconnected inputs are bound but not declared as connectors: fmpy's
``simulate_ssp`` reads no binding and feeds an input connector that has no
connection from the source of the input before it, while without a
connector it leaves the input at the FMU's start value (the declared
default, 0 m/s, the parking scenario's speed).
"""

import math
import os
import re
import tempfile
import zipfile
from pathlib import Path

from cosim.base.errors import ConfigurationError
from cosim.ssp.ssd import SSD_NAME, _model_variables, _start_value, write_ssd


def export_ssp(path, scenario="parking", sections=None, controller=None, params=None, stop_time=None,
               step=None, fmu_paths=None, system=False):
    """Write a scenario of the EPS loop as an SSP 1.0 file.

    Parameters
    ----------
    path : path-like
        The ``.ssp`` file to write (replaced if it exists).
    scenario : str
        A key of :data:`cosim.scenarios.runner.SCENARIOS`.
    sections : list of (p, z), optional
        The lead-lag cascade (rad/s); exclusive with ``controller``.
    controller : int, optional
        A Table IV controller (1-4).  With neither, the controller FMU's
        defaults (Table IV controller 4).
    params : dict, optional
        ``{instance: {name: value}}`` overrides of parameters or of input
        values, applied last.
    stop_time, step : float, optional
        Override the scenario's, for the DefaultExperiment.
    fmu_paths : dict, optional
        FMU by instance; default: :func:`cosim.building.pythonfmu.ensure_fmus`.
    system : bool
        EpsSystem (instance ``system``) in place of the controller and the
        plant, as ``eps-cosim run --system``: the default step is then the
        scenario's ``system_step`` (1 ms), and ``vib_start`` a third of the
        stop time unless given.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ConfigurationError
        For an unknown scenario or controller, or invalid parameters.
    """
    from cosim.base.paper import TABLE_IV
    from cosim.scenarios.runner import SCENARIOS, check_parameters, layout, resolve_parameters

    if scenario not in SCENARIOS:
        raise ConfigurationError(f"unknown scenario {scenario!r}; scenarios: {', '.join(SCENARIOS)}")
    if sections is not None and controller is not None:
        raise ConfigurationError("give a Table IV controller or sections, not both")
    if controller is not None:
        if controller not in TABLE_IV:
            raise ConfigurationError(f"controller {controller!r} is not in Table IV ({', '.join(map(str, TABLE_IV))})")
        sections = TABLE_IV[controller]
    preset = SCENARIOS[scenario]
    stop_time = preset.stop_time if stop_time is None else float(stop_time)
    step = (preset.system_step if system else preset.step) if step is None else float(step)
    if not (step > 0 and math.isfinite(step)):
        raise ConfigurationError(f"step {step!r} must be a finite number > 0 (s)")
    if not (stop_time > 0 and math.isfinite(stop_time)):
        raise ConfigurationError(f"stop time {stop_time!r} must be a finite number > 0 (s)")
    resolved = resolve_parameters(preset, sections, params, system=system)
    if system:
        resolved.setdefault("system", {}).setdefault("vib_start", stop_time / 3.0)
    check_parameters(resolved)
    wiring = layout(preset, system)
    if fmu_paths is None:
        from cosim.building.pythonfmu import ensure_fmus

        fmu_paths = ensure_fmus()

    components, bindings, unconnected = _components_and_bindings(wiring, preset, resolved, fmu_paths)
    from cosim.control.sampled import step_limit_statement

    # The step the SSP really takes comes first; the scenario's own description, which names the step
    # of 'eps-cosim run SCENARIO' (1e-4 s, not EpsSystem's 1 ms), is quoted after it as such.
    description = (f"As exported: {stop_time:g} s in communication steps of {step:g} s"
                   + (" (EpsSystem: the torque loop stepped inside at the controller's Ts)." if system else "."))
    if not system and wiring.load == "tire":  # EpsSystem closes its torque loop inside, at Ts
        description += " " + step_limit_statement(resolved, preset.v_car)
    description += f" The scenario, as 'eps-cosim run {scenario}' runs it: {preset.description}"
    # OMSimulator takes the SSD's name for its model's, which must be an identifier ([a-zA-Z][a-zA-Z0-9_]*):
    # driving-vehicle is named driving_vehicle.
    name = re.sub(r"[^A-Za-z0-9_]", "_", scenario)
    text = write_ssd(components, wiring.connections, bindings, name=name, stop_time=stop_time, step=step,
                     description=description, unconnected=unconnected)

    path = Path(path)
    _write_archive(path, text, components, fmu_paths)
    return path


def _components_and_bindings(wiring, preset, resolved, fmu_paths):
    """The SSD's components (``{instance: (source, model description)}``), every parameter's and
    unconnected input's value to bind, and the unconnected inputs."""
    from cosim.building.pythonfmu import ALL_FMU_MODELS
    from cosim.models import SPECS

    connected = set(_targets(wiring.connections))
    components, bindings, unconnected = {}, {}, set()
    for instance, model_name in ALL_FMU_MODELS.items():
        if instance not in wiring.order:
            continue
        model = _model_variables(fmu_paths[instance])
        components[instance] = (f"resources/{model_name}.fmu", model)
        # The declarations' defaults, not the modelDescription's start values: those are
        # decimal text that need not round-trip to the very double the core starts from.
        defaults = {**SPECS[instance].defaults("input"), **SPECS[instance].defaults()}
        overrides = resolved.get(instance, {})
        values = {}
        for var in model.modelVariables:
            if var.causality == "parameter":
                values[var.name] = overrides.get(var.name, defaults.get(var.name, _start_value(var)))
            elif var.causality == "input" and (instance, var.name) not in connected:
                # the scenario's speed, unless an override gives the input a value
                default = preset.v_car if var.name == "v_car" else defaults.get(var.name, _start_value(var))
                values[var.name] = overrides.get(var.name, default)
                unconnected.add((instance, var.name))
        bindings[instance] = values
    return components, bindings, unconnected


def _write_archive(path, text, components, fmu_paths):
    """The SSP zip at ``path``: the SSD ``text`` and the FMUs, written beside and moved into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    os.close(handle)
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as archive:
            archive.writestr(SSD_NAME, text)
            for instance, (source, _) in components.items():
                archive.write(fmu_paths[instance], source)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _targets(connections):
    from cosim.master.fixed_step import parse_connection

    for text in connections:
        c = parse_connection(text)
        yield (c.target, c.input)
