"""Run an SSP with our master (:class:`cosim.master.fixed_step.Master`), every component an FMU."""

from dataclasses import dataclass
from pathlib import Path

from cosim.base.errors import ConfigurationError
from cosim.master.fixed_step import Master
from cosim.ssp.ssd import SspSystem, read_ssp


def _check_core_parameters(system, params):
    """Range checks of the cores for components that are our FMUs under their default names."""
    from cosim.building.pythonfmu import ALL_FMU_MODELS
    from cosim.scenarios.runner import check_parameters

    values = {}
    for instance, component in system.components.items():
        if ALL_FMU_MODELS.get(instance) == component.model.modelName:
            bound = dict(system.parameters.get(instance, {}))
            bound.update((params or {}).get(instance, {}))
            variables = component.variables
            values[instance] = {k: v for k, v in bound.items()
                                if k in variables and variables[k].causality == "parameter"}
    check_parameters(values)


def _split_overrides(system, params):
    parameters = {k: dict(v) for k, v in system.parameters.items()}
    inputs = dict(system.inputs)
    fed = {(c.target, c.input) for c in system.connections}
    for instance, values in (params or {}).items():
        if instance not in system.components:
            raise ConfigurationError(f"override for unknown instance {instance!r}; instances: "
                                     f"{', '.join(system.components)}")
        variables = system.components[instance].variables
        for name, value in values.items():
            var = variables.get(name)
            if var is not None and var.causality == "input" and (instance, name) not in fed:
                inputs[f"{instance}.{name}"] = value
            else:
                parameters.setdefault(instance, {})[name] = value
    return parameters, inputs


def build_ssp_master(system, algorithm="gauss-seidel", params=None):
    """A :class:`~cosim.master.fixed_step.Master` of an SSP, every component an FMU from the SSP.

    Parameters
    ----------
    system : SspSystem or path-like
        As from :func:`read_ssp`.
    algorithm : {"gauss-seidel", "jacobi"}
        Gauss-Seidel steps the EPS instances in the order of their
        :func:`cosim.scenarios.runner.known_layout` (driver, load, controller, plant;
        or driver, load, system); a system with other instance names in
        document order.
    params : dict, optional
        ``{instance: {name: value}}`` overriding the SSP's bindings.

    Raises
    ------
    ConfigurationError
        Naming every wiring problem (e.g. an input neither connected nor bound).
    """
    from cosim.hosting.components import ComponentError
    from cosim.hosting.fmu import FmuComponent
    from cosim.scenarios.runner import known_layout

    if not isinstance(system, SspSystem):
        system = read_ssp(system)
    _check_core_parameters(system, params)
    parameters, inputs = _split_overrides(system, params)
    wiring = known_layout(system.components)
    order = list(wiring.order) if wiring is not None else list(system.components)
    components = {}
    try:
        for instance in order:
            component = system.components[instance]
            try:
                components[instance] = FmuComponent(instance, component.fmu)
            except ComponentError as error:
                message = str(error).replace(str(component.fmu), component.source)
                raise ConfigurationError(f"{system.path}: {message}") from None
        return Master(components, system.connections, inputs=inputs, parameters=parameters, order=order,
                      algorithm=algorithm)
    except BaseException:
        for component in components.values():
            component.terminate()
        raise


def _sections(system, params):
    from cosim.scenarios.runner import controller_sections

    instance = next((i for i in ("controller", "system") if i in system.components), None)
    if instance is None:
        return []
    values = system.values(instance)
    values.update((params or {}).get(instance, {}))
    return controller_sections(values)


@dataclass
class SspResult:
    """A run of an SSP with our master: like :class:`cosim.scenarios.runner.ScenarioResult`, plus the file."""

    ssp: Path
    result: object

    def __getattr__(self, name):
        if name in ("ssp", "result"):
            raise AttributeError(name)
        return getattr(self.result, name)

    def summary(self):
        """The JSON-ready summary: that of ``run SCENARIO`` plus ``"ssp"``."""
        found = self.result.summary()
        found["ssp"] = str(self.ssp)
        return found


def _step_warnings(system, wiring, params, step, algorithm):
    """The step-limit warnings of an SSP of the separate controller and plant with a tire load.

    As ``eps-cosim run`` gives them (:func:`cosim.control.sampled.step_warnings`),
    from the SSP's parameter values (FMU start values, then its bindings,
    then ``params``); none for EpsSystem, which closes its torque loop
    inside, or for a Vehicle load, which the step-limit analysis does not model.
    """
    from cosim.control.sampled import step_warnings
    from cosim.models import SPECS

    if wiring is None or wiring.system or wiring.load != "tire":
        return []
    parameters = {}
    for instance in ("plant", "controller", "tire", "driver"):
        declared = {var.name for var in SPECS[instance].parameters}
        values = {**system.values(instance), **(params or {}).get(instance, {})}
        parameters[instance] = {name: value for name, value in values.items() if name in declared}
    v_car = float(system.values("controller").get("v_car", 0.0))
    parameters["tire"]["v_car"] = float(system.values("tire").get("v_car", v_car))
    return step_warnings(parameters, step, algorithm, v_car)


def _timing(system, stop_time, step):
    """The run's stop time and step: given, else the file's; checked."""
    from cosim.master.fixed_step import step_count_problem

    stop_time = system.stop_time if stop_time is None else float(stop_time)
    step = system.step if step is None else float(step)
    if stop_time is None:
        raise ConfigurationError(f"{system.path}: no stopTime in ssd:DefaultExperiment; give a stop time")
    if step is None:
        raise ConfigurationError(f"{system.path}: no step (osp:FixedStepAlgorithm baseStepSize in "
                                 "ssd:DefaultExperiment); give a step")
    problem = step_count_problem(stop_time, step, system.start_time or 0.0)
    if problem:
        raise ConfigurationError(f"{system.path}: the stop time and step (baseStepSize in the file, or "
                                 f"--stop-time and --step): {problem}")
    return stop_time, step


def _recorded(system, wiring):
    """The outputs recorded (as a scenario of the same wiring records them, those the SSP has) and the
    divergence limit on the steering torque."""
    from cosim.scenarios.runner import DEFAULT_RECORD, DIVERGENCE_LIMIT, _record

    outputs = {f"{i}.{n}" for i, c in system.components.items() for n, v in c.variables.items()
               if v.causality == "output" and v.type == "Real"}
    record = [name for name in (DEFAULT_RECORD if wiring is None else _record(wiring)) if name in outputs]
    watched = next((name for name in ("plant.tau_s", "system.tau_s") if name in outputs), None)
    return record, ({watched: DIVERGENCE_LIMIT} if watched else {})


def run_ssp(path, algorithm="gauss-seidel", params=None, stop_time=None, step=None, out_dir=None,
            output_interval=None, quiet=True, progress=None, report=None):
    """Run an SSP with our master, every component as an FMU, and compute the metrics.

    Parameters
    ----------
    path : path-like or SspSystem
        An :class:`SspSystem` is closed after the run.
    algorithm : {"gauss-seidel", "jacobi"}
    params : dict, optional
        ``{instance: {name: value}}`` overriding the SSP's bindings.
    stop_time, step : float, optional
        Override the DefaultExperiment's stop time and OSP step.
    out_dir, output_interval, quiet, progress, report
        As for :func:`cosim.scenarios.runner.run_scenario` (a Ctrl-C held while the
        results are put together and written raises KeyboardInterrupt once
        they are in place).

    Returns
    -------
    SspResult
        ``.summary()`` as ``eps-cosim run SCENARIO`` reports it, with the
        SSD's name as the scenario, the controller as its Table IV number
        when the bound cascade is one of Table IV (else ``"custom"``), and
        ``"ssp"``: the file.

    Raises
    ------
    ConfigurationError
        For a malformed SSP, missing FMU, unknown connector, bad binding, or
        no stop time or step (in the file or given).
    """
    from contextlib import ExitStack

    from cosim.base.paper import TABLE_IV
    from cosim.master.fixed_step import signals_deferred
    from cosim.scenarios.runner import (
        GAUSS_SEIDEL_ORDER,
        ProgressBar,
        ScenarioResult,
        _tau_s_vib,
        known_layout,
        prepare_output,
        report_and_write,
        tau_s_metrics,
    )

    own_progress = progress is None and not quiet
    system = path if isinstance(path, SspSystem) else read_ssp(path)
    held = ExitStack()  # from the steps until the files are in place, Ctrl-C waits (see run_scenario)
    try:
        stop_time, step = _timing(system, stop_time, step)
        sections = _sections(system, params)
        vib_start = None
        if "system" in system.components and "vib_start" in system.components["system"].variables:
            vib_start = float({**system.values("system"), **(params or {}).get("system", {})}["vib_start"])
        label = next((number for number, cascade in TABLE_IV.items()
                      if [tuple(map(float, s)) for s in cascade] == sections), "custom")
        wiring = known_layout(system.components)
        record, limits = _recorded(system, wiring)

        warnings = _step_warnings(system, wiring, params, step, algorithm)
        if progress is None and not quiet:
            progress = ProgressBar(f"{system.name} (SSP)")
        master = build_ssp_master(system, algorithm=algorithm, params=params)
        files = prepare_output(out_dir, master)  # only once the system is wired and checked
        csv_path = files.get("csv")
        late = held.enter_context(signals_deferred())
        run = master.run(stop_time, step, start_time=system.start_time, record=record,
                         output_interval=output_interval, limits=limits, csv_path=csv_path, progress=progress)
    except BaseException:
        held.close()
        raise
    finally:
        if own_progress and hasattr(progress, "close"):
            progress.close()
        system.close()
    with held:
        index, max_abs, note = tau_s_metrics(run, stop_time, system.start_time)
        result = SspResult(ssp=Path(system.path), result=ScenarioResult(
            scenario=system.name, controller=label, sections=sections, run=run, vibration_index=index,
            max_abs_tau_s=max_abs, files=files, note=note, tau_s_vib=_tau_s_vib(run),
            components=tuple(wiring.order if wiring is not None else GAUSS_SEIDEL_ORDER), vib_start=vib_start,
            warnings=warnings))
        report_and_write(result, f"{system.name} (SSP), controller {label}", late, report)
    if late:
        raise KeyboardInterrupt  # the results are in place
    return result
