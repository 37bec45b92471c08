"""Named co-simulation scenarios of the EPS loop, and running them.

A scenario fixes the stop time, the communication step, the parameters that
differ from the component defaults, and the inputs held constant (the
vehicle speed).  :func:`run_scenario` wires the four instances ``plant``,
``controller``, ``tire`` and ``driver``, runs them with
:class:`cosim.master.fixed_step.Master`, and computes the metrics.

Two variations of the wiring (:func:`layout`): with ``system=True`` one
``system`` instance (EpsSystem: the controller and the plant in one, their
torque loop stepped inside at the controller's sample time) takes the place
of ``controller`` and ``plant``, as a vehicle master couples at 1 ms; and a
scenario whose ``load`` is ``"vehicle"`` takes its load torque from the
single-track ``vehicle`` instead of the ``tire``.

By default the controller and the plant run as FMUs built from this
checkout (cached, rebuilt when their sources change) and the tire and the
driver as plain-Python cores.
"""

import dataclasses
import functools
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cosim.base.errors import ConfigurationError
from cosim.base.paper import TABLE_IV
from cosim.hosting.components import ComponentError, CoreComponent
from cosim.hosting.fmu import FmuComponent
from cosim.master.fixed_step import Master, check_format
from cosim.models import CORES, SPECS
from cosim.models.controller import MAX_SECTIONS
from cosim.scenarios.metrics import VibrationIndexStream, VibrationIndexUnavailable, vibration_index

__all__ = [
    "Scenario",
    "SCENARIOS",
    "EPS_CONNECTIONS",
    "GAUSS_SEIDEL_ORDER",
    "Layout",
    "layout",
    "known_layout",
    "DEFAULT_RECORD",
    "DIVERGENCE_LIMIT",
    "VIBRATION_THRESHOLD",
    "ScenarioResult",
    "OutputFiles",
    "controller_parameters",
    "controller_sections",
    "resolve_parameters",
    "check_parameters",
    "prepare_output",
    "tau_s_metrics",
    "write_outputs",
    "build_master",
    "RunOptions",
    "run_scenario",
    "ProgressBar",
]

#: The EPS loop: the plant's outputs feed driver, tire and controller, theirs feed the plant.
EPS_CONNECTIONS = (
    "plant.theta_1 -> driver.theta_1",
    "plant.omega_1 -> driver.omega_1",
    "plant.theta_2 -> tire.theta_2",
    "plant.tau_s -> controller.tau_s",
    "driver.tau_h -> plant.tau_h",
    "tire.tau_l -> plant.tau_l",
    "controller.tau_a_ref -> plant.tau_a_ref",
)

#: Driver, tire and controller read the plant at t and step first; then the plant steps.
GAUSS_SEIDEL_ORDER = ("driver", "tire", "controller", "plant")

DEFAULT_RECORD = (
    "plant.tau_s", "plant.theta_1", "plant.theta_2", "plant.omega_2", "plant.tau_a",
    "controller.tau_a_ref", "controller.tau_a_map", "tire.tau_l", "driver.tau_h", "driver.theta_ref",
)

#: |tau_s| above this (N.m) counts as divergence.
DIVERGENCE_LIMIT = 50.0

#: A completed run whose vibration index reaches this (N.m) is reported as vibrating.
#: With the defaults it separates the paper's controllers 2 and 3 (which vibrate in its
#: Figs. 12-13) from controller 4 (which does not, Fig. 14); the index of a run without
#: sustained vibration comes from the torque reversals of the hysteretic tire load.
VIBRATION_THRESHOLD = 0.05


@dataclass(frozen=True)
class Scenario:
    """A named preset: timing, parameters differing from defaults, constant inputs."""

    name: str
    description: str
    stop_time: float
    step: float
    v_car: float
    parameters: dict = field(default_factory=dict)
    #: The outputs recorded (``"instance.output"``).
    record: tuple = DEFAULT_RECORD
    #: Where the load torque comes from: ``"tire"`` (TireLoad) or ``"vehicle"`` (single-track Vehicle).
    load: str = "tire"
    #: The communication step with EpsSystem (``system=True``): a vehicle master's.
    system_step: float = 1e-3


SCENARIOS = {
    "parking": Scenario(
        name="parking",
        description=("Paper Sec. IV-B: vehicle at rest (v = 0, K_v = 35), parking tire load with "
                     "hysteresis, steering-wheel command 120 deg * sin(2 pi 0.5 t), 4 s at 1e-4 s."),
        stop_time=4.0,
        step=1e-4,
        v_car=0.0,
        parameters={
            "tire": {"mode": 1},
            "driver": {"amplitude": math.radians(120.0), "frequency": 0.5},
        },
    ),
    "driving": Scenario(
        name="driving",
        description=("Driving at 60 km/h (16.67 m/s; K_v = 8 from the speed table), linear "
                     "self-aligning tire load, slalom-like command 60 deg * sin(2 pi 0.4 t), 5 s at 1e-4 s."),
        stop_time=5.0,
        step=1e-4,
        v_car=16.6667,
        parameters={
            "tire": {"mode": 2},
            "driver": {"amplitude": math.radians(60.0), "frequency": 0.4},
        },
    ),
    "driving-vehicle": Scenario(
        name="driving-vehicle",
        description=("Driving at 60 km/h (16.67 m/s; K_v = 8) as in driving, the load torque from a "
                     "single-track vehicle (its aligning torque at the column) instead of the tire spring, "
                     "command 60 deg * sin(2 pi 0.4 t), 5 s; 1e-4 s with the separate controller and "
                     "plant, 1 ms with EpsSystem (--system), as a vehicle master couples."),
        stop_time=5.0,
        step=1e-4,
        v_car=16.6667,
        parameters={
            "driver": {"amplitude": math.radians(60.0), "frequency": 0.4},
        },
        load="vehicle",
    ),
}


@dataclass(frozen=True)
class Layout:
    """Which instances a run wires, in which Gauss-Seidel order, and how."""

    order: tuple
    connections: tuple
    #: The instance whose ``tau_s`` is watched and measured (``plant`` or ``system``).
    torque: str
    #: The instance giving the load torque (``tire`` or ``vehicle``).
    load: str
    #: The instances that take the vehicle speed as a constant input.
    speed_inputs: tuple

    @property
    def system(self):
        return self.torque == "system"

    def instance(self, name):
        """The instance that plays default instance ``name``'s part here (or None)."""
        if self.system and name in ("plant", "controller"):
            return "system"
        return name if name in self.order else None


def layout(scenario, system=False):
    """The :class:`Layout` of a run of ``scenario``, with EpsSystem or the separate controller and plant."""
    return _layout(scenario.load, system)


def known_layout(instances):
    """The :class:`Layout` whose instances are exactly ``instances`` (e.g. an SSP's), or None."""
    for load in ("tire", "vehicle"):
        for system in (False, True):
            wiring = _layout(load, system)
            if set(wiring.order) == set(instances):
                return wiring
    return None


def _layout(load, system):
    if system:
        order = ("driver", load, "system")
        connections = tuple(
            text.replace("plant.", "system.").replace("tire.", f"{load}.") for text in EPS_CONNECTIONS
            if "controller." not in text)
        return Layout(order, connections, "system", load, ("system", load))
    order = tuple(load if name == "tire" else name for name in GAUSS_SEIDEL_ORDER)
    connections = tuple(text.replace("tire.", f"{load}.") for text in EPS_CONNECTIONS)
    return Layout(order, connections, "plant", load, ("controller", load))


def _record(wiring, record=DEFAULT_RECORD):
    """The outputs ``record`` (named as in the separate layout) as they are named in ``wiring``."""
    found = []
    for text in record:
        instance, name = text.split(".", 1)
        if wiring.system and text == "controller.tau_a_map":
            continue  # internal to EpsSystem
        if instance == "tire" and wiring.load == "vehicle":
            continue
        found.append(f"{wiring.instance(instance)}.{name}")
    if wiring.system:
        found.append("system.tau_s_vib")
    if wiring.load == "vehicle":
        found += [f"vehicle.{name}" for name in ("tau_l", "yaw_rate", "a_y", "beta", "delta")]
    return tuple(dict.fromkeys(found))


def controller_parameters(sections):
    """Controller parameters for a cascade ``[(p, z), ...]`` (rad/s)."""
    sections = [(float(p), float(z)) for p, z in sections]
    if len(sections) > MAX_SECTIONS:
        raise ConfigurationError(f"{len(sections)} sections given; the controller has at most {MAX_SECTIONS}")
    for i, (p, z) in enumerate(sections, 1):
        if not (p > 0 and z > 0 and math.isfinite(p) and math.isfinite(z)):
            raise ConfigurationError(f"section {i} = {p!r}:{z!r}: pole and zero must be finite and > 0 rad/s")
    found = {"n_sections": len(sections)}
    for i, (p, z) in enumerate(sections, 1):
        found[f"p_{i}"] = p
        found[f"z_{i}"] = z
    return found


def resolve_parameters(scenario, sections=None, params=None, system=False):
    """The parameters of every instance for a run: scenario, then cascade, then overrides.

    With ``system``, the plant's and the controller's parameters (same names)
    go to the ``system`` instance (EpsSystem); a parameter of an instance the
    run does not have is an error.
    """
    merged = {instance: dict(values) for instance, values in scenario.parameters.items()}
    if sections is not None:
        merged.setdefault("controller", {}).update(controller_parameters(sections))
    for instance, values in (params or {}).items():
        if instance not in SPECS:
            raise ConfigurationError(f"unknown instance {instance!r}; instances: {', '.join(SPECS)}")
        merged.setdefault(instance, {}).update(values)
    wiring = layout(scenario, system)
    found = {}
    for instance, values in merged.items():
        target = wiring.instance(instance)
        if target is None:
            raise ConfigurationError(
                f"{instance}: no such instance in this run of {scenario.name} (its instances: "
                f"{', '.join(wiring.order)}{'' if wiring.system else '; system only with EpsSystem, --system'})")
        found.setdefault(target, {}).update(values)
    return found


def check_parameters(parameters):
    """Check ``{instance: {name: value}}`` against the declarations and the cores' own rules.

    Done before any FMU is loaded, so that a bad value is a clear error and
    not an FMU's fatal status.

    Raises
    ------
    ConfigurationError
        Naming every problem.
    """
    problems = []
    for instance, values in parameters.items():
        if instance not in CORES:
            problems.append(f"unknown instance {instance!r}; instances: {', '.join(CORES)}")
            continue
        try:
            core = CORES[instance](**values)
        except (KeyError, ValueError) as error:
            problems.append(f"{instance}: {error.args[0] if error.args else error}")
            continue
        problems.extend(f"{instance}.{problem}" for problem in core.problems())
    if problems:
        raise ConfigurationError("; ".join(problems))


def build_master(scenario, parameters, fmus=("plant", "controller"), fmu_paths=None, algorithm="gauss-seidel",
                 inputs=None, components=None, system=False, native=False, fmi_version=2):
    """The :class:`~cosim.master.fixed_step.Master` of the EPS loop for one run.

    Parameters
    ----------
    scenario : Scenario
    parameters : dict
        ``{instance: {name: value}}`` as from :func:`resolve_parameters`.
    fmus : iterable of str
        Instances that run as FMUs; the others run as cores.
    fmu_paths : dict, optional
        FMU path by instance; default: built from this checkout.
    inputs : dict, optional
        Constant inputs; default: the scenario's speed on ``controller.v_car`` and ``tire.v_car``.
    components : dict, optional
        Ready components by instance (e.g. FMU instances a sweep worker reuses);
        they take the place of those in ``fmus`` and stay the caller's to release.
    system : bool
        EpsSystem (instance ``system``) in place of the controller and the
        plant; then ``plant`` or ``controller`` in ``fmus`` means ``system``.
    native : bool
        The FMUs not given a path are the native (C source-code) ones, not the pythonfmu ones.
    fmi_version : {2, 3}
        The FMI version of the native FMUs built for the instances not given a path (FMI 3.0:
        ``native`` only; the pythonfmu FMUs are FMI 2.0).
    """
    check_fmi_version(fmi_version, native)
    wiring = layout(scenario, system)
    given = dict(components or {})
    # "tire" stands for the run's load (--fmu-all names the four default instances).
    fmus = {wiring.instance(wiring.load if name == "tire" else name) or name for name in fmus} - set(given)
    unknown = fmus - set(wiring.order)
    if unknown:
        raise ConfigurationError(f"unknown FMU instance(s) {', '.join(sorted(unknown))} for this run; "
                                 f"instances: {', '.join(wiring.order)}")
    if fmus and (fmu_paths is None or not fmus <= set(fmu_paths)):
        if native:
            from cosim.building.native import ensure_native_fmus as ensure_fmus
        else:
            from cosim.building.pythonfmu import ensure_fmus

        # The FMUs built from this checkout, for the instances not given a path.
        built_paths = ensure_fmus(fmi_version) if native else ensure_fmus()
        fmu_paths = {**built_paths, **(fmu_paths or {})}
        missing = sorted(fmus - set(fmu_paths))
        if native and missing:
            raise ConfigurationError(f"no native FMU of {', '.join(missing)}: the native FMUs are "
                                     f"{', '.join(sorted(set(fmu_paths)))} (run {', '.join(missing)} as pythonfmu "
                                     "FMUs, without --native)")
    built = {}
    components = built
    try:
        for instance in wiring.order:
            if instance in given:
                continue
            if instance in fmus:
                components[instance] = FmuComponent(instance, fmu_paths[instance])
                _check_interface(instance, components[instance], (parameters or {}).get(instance, {}))
            else:
                components[instance] = CoreComponent(instance, CORES[instance])
        if inputs is None:
            inputs = {f"{instance}.v_car": scenario.v_car for instance in wiring.speed_inputs}
        # A value given for a constant input (--param controller.v_car=...) replaces
        # the scenario's: the master would otherwise set it and then overwrite it.
        inputs = dict(inputs)
        parameters = {instance: dict(values) for instance, values in (parameters or {}).items()}
        for text in list(inputs):
            instance, name = text.split(".", 1)
            if name in parameters.get(instance, {}):
                inputs[text] = parameters[instance].pop(name)
        components = {instance: given.get(instance) or built[instance] for instance in wiring.order}
        return Master(components, wiring.connections, inputs=inputs, parameters=parameters,
                      order=wiring.order, algorithm=algorithm)
    except ComponentError as error:
        # A missing, corrupt or unloadable FMU file: a configuration problem.
        for component in built.values():
            component.terminate()
        raise ConfigurationError(str(error)) from None
    except Exception:
        for component in built.values():
            component.terminate()
        raise


def check_fmi_version(fmi_version, native):
    """A ConfigurationError unless ``fmi_version`` is 2, or 3 with ``native``."""
    if fmi_version not in (2, 3):
        raise ConfigurationError(f"FMI version {fmi_version!r}: it is 2 or 3")
    if fmi_version == 3 and not native:
        raise ConfigurationError("FMI 3.0 is for the native FMUs (--native): the pythonfmu FMUs are FMI 2.0 only")


def _check_interface(instance, component, parameters):
    """Raise ConfigurationError unless FMU ``component`` has the interface of ``instance``.

    Every declared input and output must be there with its causality and
    type, and every parameter the run sets; more variables are fine.
    """
    spec = SPECS[instance]
    problems = []
    wanted = [(var.name, (var.causality,), var.type) for var in spec.inputs + spec.outputs]
    wanted += [(name, ("parameter", "input"), None) for name in parameters]
    for name, causalities, kind in wanted:
        found = component.variables.get(name)
        if found is None:
            problems.append(f"no {causalities[0]} {name}")
        elif found.causality not in causalities:
            problems.append(f"{name} is {found.causality}, not {' or '.join(causalities)}")
        elif kind is not None and found.type != kind:
            problems.append(f"{name} is {found.type}, not {kind}")
    if problems:
        expected = (f"inputs {', '.join(v.name for v in spec.inputs)}; "
                    f"outputs {', '.join(v.name for v in spec.outputs)}")
        raise ConfigurationError(
            f"{instance}: {component.path} (model {component.model_name}) does not have the interface of "
            f"{spec.model_name}: {'; '.join(problems)}. {spec.model_name} has {expected}")


@dataclass
class ScenarioResult:
    """A scenario run: the master's :class:`~cosim.master.fixed_step.RunResult` and the metrics."""

    scenario: str
    controller: object
    sections: list
    run: object
    vibration_index: float | None
    max_abs_tau_s: float
    files: dict = field(default_factory=dict)
    note: str | None = None  # why a completed run has no vibration index
    #: A Ctrl-C or SIGTERM came once the steps were over, while the results were put together.
    interrupted_after: bool = False
    #: EpsSystem's own vibration measure at the end of the run (None without EpsSystem).
    tau_s_vib: float | None = None
    components: tuple = GAUSS_SEIDEL_ORDER
    #: EpsSystem's vib_start: tau_s_vib is the RMS from there on (None without EpsSystem).
    vib_start: float | None = None
    warnings: list = field(default_factory=list)  # e.g. a step beyond the loop's step limit
    output_error: str | None = None  # a result file that could not be written

    @property
    def diverged(self):
        return self.run.diverged

    @property
    def data(self):
        return self.run.data

    def to_pandas(self):
        """The recorded signals as a :class:`pandas.DataFrame` indexed by ``time`` (s); needs pandas.

        One column per recorded variable (``"instance.variable"``), at the
        output interval, up to where the run stopped.
        """
        from cosim.base.extras import require

        pd = require("pandas", "results as tables")
        data = self.run.data
        return pd.DataFrame({name: data[name] for name in data.dtype.names}).set_index("time")

    to_dataframe = to_pandas

    def summary(self):
        """The JSON-ready summary of the run."""
        run = self.run
        vibrating = None if self.vibration_index is None else self.vibration_index >= VIBRATION_THRESHOLD
        if vibrating is None and self.tau_s_vib is not None and run.completed:
            vibrating = self.tau_s_vib >= VIBRATION_THRESHOLD
        return {
            "scenario": self.scenario,
            "components": list(self.components),
            "controller": self.controller,
            "sections": [list(s) for s in self.sections],
            "status": run.status,
            "diverged": run.diverged,
            "diverged_at": run.diverged_at,
            "reason": run.reason,
            "vibration_index": self.vibration_index,
            "tau_s_vib": self.tau_s_vib,
            "vib_start": self.vib_start,
            "vibrates": vibrating,
            "note": self.note,
            "max_abs_tau_s": self.max_abs_tau_s,
            "stop_time": run.stop_time,
            "step": run.step,
            "steps": run.steps,
            "algorithm": run.algorithm,
            "wall_time_s": run.wall_time_s,
            "result_csv": _path_text(self.files, "csv"),
            "result_file": _path_text(self.files, "result"),
            "format": getattr(self.files, "format", "csv" if "csv" in self.files else None),
            "plot": _path_text(self.files, "plot"),
            "warnings": list(self.warnings),
        }


def _path_text(files, key):
    path = _final(files, key)
    return None if path is None else str(path)


def controller_sections(values):
    """The lead-lag cascade ``[(p, z), ...]`` that controller parameter values make.

    Parameters missing from ``values`` take their defaults; values that make
    no cascade (unparsable, or a section without its pole or zero) give ``[]``.
    """
    controller = {**SPECS["controller"].defaults(), **values}
    try:
        n = int(controller["n_sections"])
        return [(float(controller[f"p_{i}"]), float(controller[f"z_{i}"])) for i in range(1, n + 1)]
    except (KeyError, ValueError, TypeError):
        return []


def table_iv_label(sections):
    """The Table IV number of the cascade ``sections`` (the default cascade is controller 4's), else
    ``"custom"``: what a run's summary calls its controller."""
    cascade = [(float(p), float(z)) for p, z in sections]
    return next((n for n, table in TABLE_IV.items() if [tuple(map(float, s)) for s in table] == cascade), "custom")


def controller_title(sections, label="custom"):
    """``"controller 4"`` when ``sections`` is a Table IV cascade, else from ``label``: for titles."""
    number = table_iv_label(sections)
    if number != "custom":
        return f"controller {number}"
    return "custom controller" if label == "custom" else f"controller {label}"


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """How :func:`run_scenario` runs a scenario: everything but what runs (the scenario, the
    controller, the parameters).  ``run_scenario(name, options=RunOptions(...))``, or its fields as
    keywords: ``run_scenario("parking", stop_time=0.5, out_dir="out")``.

    Attributes
    ----------
    stop_time, step : float, optional
        Override the scenario's (with ``system``, its ``system_step``).
    algorithm : {"gauss-seidel", "jacobi"}
    output_interval : float, optional
        Recording interval (default: every step).
    fmus : iterable of str
        Instances that run as FMUs (default plant and controller).
    fmu_paths : dict, optional
        ``{instance: path}`` of FMUs to run instead of those built from this checkout.
    native : bool
        The FMUs are the native (C source-code) ones built from this checkout.
    fmi_version : {2, 3}
        With ``native``, the FMI version of the native FMUs (3: FMI 3.0, the same results).
    system : bool
        Run EpsSystem (instance ``system``, the controller and the plant in
        one) in place of the separate controller and plant; its
        ``vib_start`` is ``stop_time/3`` unless given, so that its
        ``tau_s_vib`` at the end stands for the vibration index.
    out_dir : path-like, optional
        If given: ``result.csv`` (or ``result.mat``, ``result.parquet``;
        written as the run goes), ``tau_s.png`` and ``summary.json`` go
        there, replacing earlier results when the run ends (see
        :func:`prepare_output`).
    output_format : {"csv", "mat", "parquet"}
        The result file's format.
    plot : bool
        Make ``tau_s.png``.
    keep : bool, optional
        Keep the recorded rows in memory (``result.data``) even for a long
        run; by default a long run streamed to a file reads them back from
        it when asked for (see :meth:`cosim.master.fixed_step.Master.run`).
    quiet : bool
        No progress bar.
    progress : callable, optional
        ``progress(fraction)``, overrides the default progress bar.
    report : callable, optional
        ``report(result)``, called once the result is put together and
        before the outputs are written (the command line prints the summary
        there), with Ctrl-C held as for the rest of that work.
    figures : cosim.scenarios.figure_worker.FigureWorker, optional
        The process that draws the plot (see :func:`write_outputs`).
    finish : bool
        Write the plot and the summary and move the files into ``out_dir``
        before returning; with False the caller does it with
        :func:`write_outputs` (e.g. after printing the summary).
    """

    stop_time: float | None = None
    step: float | None = None
    algorithm: str = "gauss-seidel"
    output_interval: float | None = None
    fmus: tuple = ("plant", "controller")
    fmu_paths: dict | None = None
    native: bool = False
    fmi_version: int = 2
    system: bool = False
    out_dir: object = None
    output_format: str = "csv"
    plot: bool = True
    keep: bool | None = None
    quiet: bool = True
    progress: object = None
    report: object = None
    figures: object = None
    finish: bool = True

    def replace(self, **changes):
        """These options with ``changes``; an unknown name is a TypeError naming it and the fields."""
        fields = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - fields)
        if unknown:
            raise TypeError(f"no run option {', '.join(map(repr, unknown))}; RunOptions has "
                            f"{', '.join(sorted(fields))}")
        return dataclasses.replace(self, **changes) if changes else self


def run_scenario(name, sections=None, controller=None, params=None, options=None, **changes):
    """Run a named scenario of the EPS loop.

    Parameters
    ----------
    name : str or Scenario
        A key of :data:`SCENARIOS`, or a scenario (e.g. read from a file).
    sections : list of (p, z), optional
        The lead-lag cascade (rad/s).  Exclusive with ``controller``.
    controller : int, optional
        A Table IV controller (1-4).  With neither, the controller's defaults
        (Table IV controller 4) are used.
    params : dict, optional
        ``{instance: {name: value}}`` overrides, applied last.
    options : RunOptions, optional
        How it runs (stop time, step, FMUs, output folder, ...); ``changes``
        (its fields as keywords) are applied over it.

    Returns
    -------
    ScenarioResult
        With ``options.finish``, a Ctrl-C or SIGTERM held while the results were put
        together and written raises KeyboardInterrupt once they are in place;
        without it, ``interrupted_after`` says that one came.
    """
    o = (options or RunOptions()).replace(**changes)
    if isinstance(name, Scenario):  # e.g. from a scenario file (cosim.scenarios.scenario_file)
        scenario, name = name, name.name
    elif name not in SCENARIOS:
        raise ConfigurationError(f"unknown scenario {name!r}; scenarios: {', '.join(SCENARIOS)}")
    else:
        scenario = SCENARIOS[name]
    if sections is not None and controller is not None:
        raise ConfigurationError("give a Table IV controller or sections, not both")
    check_fmi_version(o.fmi_version, o.native)
    if controller is not None:
        if controller not in TABLE_IV:
            raise ConfigurationError(f"controller {controller!r} is not in Table IV ({', '.join(map(str, TABLE_IV))})")
        sections = TABLE_IV[controller]
    parameters = resolve_parameters(scenario, sections, params, system=o.system)
    label = controller if controller is not None else table_iv_label(
        controller_sections(parameters.get("system" if o.system else "controller", {})))
    check_parameters(parameters)
    stop_time = scenario.stop_time if o.stop_time is None else float(o.stop_time)
    step = (scenario.system_step if o.system else scenario.step) if o.step is None else float(o.step)
    check_format(o.output_format)
    n_steps = Master.count_steps(stop_time, step)
    wiring = layout(scenario, o.system)
    if o.system:
        parameters.setdefault("system", {}).setdefault("vib_start", stop_time / 3.0)

    from cosim.control.sampled import step_warnings

    # the step limit is that of the controller and the plant coupled through the master with a tire
    # load; EpsSystem closes its torque loop inside at Ts, and a vehicle load is not in the analysis
    warnings = [] if o.system or wiring.load != "tire" else step_warnings(parameters, step, o.algorithm,
                                                                             scenario.v_car)
    progress = o.progress
    own_progress = progress is None and not o.quiet
    if own_progress:
        progress = ProgressBar(f"{name} {label}")
    master = build_master(scenario, parameters, fmus=o.fmus, fmu_paths=o.fmu_paths, algorithm=o.algorithm,
                          system=o.system, native=o.native, fmi_version=o.fmi_version)
    # Only now, with the system wired and checked, is the output folder taken.
    files = prepare_output(o.out_dir, master, o.output_format)
    if not o.plot or not _can_plot():  # without matplotlib: no figure, said once
        files.pop("plot", None)
    torque = f"{wiring.torque}.tau_s"
    from cosim.master.fixed_step import signals_deferred

    # From here until the files are in place a Ctrl-C (or SIGTERM) waits, but for the steps, which
    # the master's run takes it over for, and the figure: one in between lost the results.
    with signals_deferred() as late:
        try:
            stream = VibrationIndexStream(0.0, stop_time, step, n_steps)
            run = master.run(stop_time, step, record=_record(wiring, scenario.record),
                             output_interval=o.output_interval, limits={torque: DIVERGENCE_LIMIT},
                             csv_path=files.get("result"), progress=progress, trace_to={torque: stream},
                             output_format=o.output_format, keep=o.keep)
        except BaseException:
            if hasattr(files, "discard"):
                files.discard()
            raise
        finally:
            if own_progress and hasattr(progress, "close"):
                progress.close()  # its line ends, also when the run is interrupted
        index, max_abs, note = tau_s_metrics(run, stop_time, stream=stream)
        result = ScenarioResult(scenario=name, controller=label,
                                sections=controller_sections(parameters.get(wiring.instance("controller"), {})),
                                run=run, vibration_index=index, max_abs_tau_s=max_abs, files=files, note=note,
                                tau_s_vib=_tau_s_vib(run) if o.system else None, components=wiring.order,
                                warnings=warnings,
                                vib_start=float(parameters["system"]["vib_start"]) if o.system else None)
        report_and_write(result, f"{name}, {controller_title(result.sections, label)}", late, o.report,
                         write=o.finish, plot=o.plot, figures=o.figures)
    result.interrupted_after = bool(late)
    if o.finish and late:
        raise KeyboardInterrupt  # the results are in place
    return result


#: The files of a run in its output folder, by key.
OUTPUT_NAMES = {"csv": "result.csv", "mat": "result.mat", "parquet": "result.parquet",
                "units": "result.units.csv", "plot": "tau_s.png", "summary": "summary.json"}


class OutputFiles(dict):
    """The result files of one run in an output folder: ``{"result", "csv", "plot", "summary"}`` paths.

    While the run goes, the paths are in a private folder inside the output
    folder (``.partial-*``), and the output folder is locked (``flock``) so
    that a second run into it is refused; :meth:`commit` moves the files into
    place (each ``os.replace`` atomic), removes older results this run did
    not make, and releases the folder.  :meth:`final` gives a file's path
    after the commit.  Not committed (an error, the process killed), the
    earlier results stay as they were and the private folder is removed.
    """

    def __init__(self, out, staging, lock, output_format):
        self.out, self.staging, self.format = Path(out), Path(staging), output_format
        result = self.staging / OUTPUT_NAMES[output_format]
        super().__init__({"result": result, **({"csv": result, "units": self.staging / OUTPUT_NAMES["units"]}
                                               if output_format == "csv" else {}),
                          "plot": self.staging / OUTPUT_NAMES["plot"],
                          "summary": self.staging / OUTPUT_NAMES["summary"]})
        import weakref

        self._finalizer = weakref.finalize(self, _release_output, str(self.staging), lock)

    def final(self, key):
        """Where the file ``key`` is once the run is committed."""
        return self.out / self[key].name

    @property
    def committed(self):
        return not self._finalizer.alive

    def commit(self):
        """Move the run's files into the output folder; paths then point there."""
        if self.committed:
            return
        try:
            for partial in self.out.glob("result.partial.*"):  # of an earlier run that could not finish
                partial.unlink()
            produced = {path.name for path in self.values() if path.exists()}
            for key in ("result", "units", "plot", "summary"):  # the summary last: it describes the others
                path = self.get(key)
                if path is not None and path.exists():
                    os.replace(path, self.out / path.name)
            for stale in set(OUTPUT_NAMES.values()) - produced:
                try:
                    (self.out / stale).unlink()
                except FileNotFoundError:
                    pass
            for key, path in list(self.items()):
                self[key] = self.out / path.name
        finally:
            self._finalizer()

    def discard(self):
        """Leave the output folder as it was (remove this run's files)."""
        self._finalizer()

    def set_aside(self, problem):
        """A file could not be written (``problem``, e.g. a full disk): the earlier results stay as they
        are, and this run's result file goes beside them as ``result.partial.<ext>`` if it reads back
        (else nothing is kept); the one-line account of it, naming how far that file goes."""
        from cosim.master.recording import last_time

        path = self["result"]
        last = last_time(path) if path.exists() else None
        partial = self.out / f"result.partial{path.suffix}"
        try:
            for old in self.out.glob("result.partial.*"):
                old.unlink()
            if last is not None:
                os.replace(path, partial)  # a rename in one folder: it needs no room
                if self.get("units") is not None and self["units"].exists():
                    os.replace(self["units"], self.out / "result.partial.units.csv")
        except OSError:
            last = None
        finally:
            self._finalizer()
        self.clear()
        if last is not None:
            self.update({"result": partial, **({"csv": partial} if self.format == "csv" else {})})
        kept = "the earlier results there are kept" if any(
            (self.out / name).exists() for name in OUTPUT_NAMES.values()) else "no earlier results were there"
        return (f"{problem}; the run's files were not put in {self.out} ({kept}); "
                + (f"its partial result {partial} holds the rows up to t = {last!r} s" if last is not None
                   else "nothing of its result was kept (what was written could not be read back)"))


def _release_output(staging, lock):
    import shutil

    shutil.rmtree(staging, ignore_errors=True)
    if lock is not None:
        try:
            os.close(lock)  # closing the descriptor releases the flock
        except OSError:
            pass


def prepare_output(out_dir, master=None, output_format="csv"):
    """The result files of a run in ``out_dir`` (created), as an :class:`OutputFiles`.

    Returns ``{}`` when ``out_dir`` is None.  Earlier results there stay
    until the run is committed (:func:`write_outputs`), and are then
    replaced all together, so a rerun into the same folder never mixes old
    and new files.  If the folder cannot be used (a file, not writable, or in
    use by another run), the components of ``master`` are released and
    ConfigurationError says so.
    """
    if out_dir is None:
        return {}
    out = Path(out_dir)
    lock = None
    try:
        if out.exists() and not out.is_dir():
            raise ConfigurationError(f"output folder {out} is a file; give a folder")
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise ConfigurationError(f"cannot use the output folder {out}: {error.strerror}") from None
        lock = lock_folder(out)
        # Private folders of runs that did not end (killed): nobody holds them any more.
        import shutil

        for stale in out.glob(".partial-*"):
            shutil.rmtree(stale, ignore_errors=True)
        import tempfile

        try:
            staging = tempfile.mkdtemp(prefix=".partial-", dir=out)
        except OSError as error:
            raise ConfigurationError(f"cannot write in the output folder {out}: {error.strerror}") from None
        return OutputFiles(out, staging, lock, output_format)
    except Exception:
        if lock is not None:
            os.close(lock)
        for component in (master.components.values() if master is not None else ()):
            component.terminate()
        raise


def tau_s_metrics(run, stop_time, start_time=0.0, stream=None):
    """``(vibration index or None, max |tau_s|, note)`` of a run's ``tau_s``.

    From ``stream``, the :class:`~cosim.scenarios.metrics.VibrationIndexStream` the
    run fed, or else from the run's full-rate trace of ``plant.tau_s`` (or
    ``system.tau_s`` for a run with EpsSystem).  The index is computed for
    completed runs only; ``note`` says why a completed run has none (a step
    too coarse for the band, a run too short), else it is None.
    """
    if stream is not None:
        return stream.result(run.completed)
    key = next((key for key in ("plant.tau_s", "system.tau_s") if key in run.traces), None)
    if key is None:
        return None, float("nan"), None
    times, tau_s = run.traces[key]
    finite = tau_s[np.isfinite(tau_s)]
    max_abs = float(np.abs(finite).max()) if len(finite) else float("nan")
    index = note = None
    if run.completed:
        try:
            index = vibration_index(times - start_time, tau_s, stop_time - start_time)
        except VibrationIndexUnavailable as problem:
            note = f"no vibration index: {problem}"
    return index, max_abs, note


def _tau_s_vib(run):
    """EpsSystem's ``tau_s_vib`` at the end of a completed run, else None."""
    if not run.completed or "system.tau_s_vib" not in run.data.dtype.names or not len(run.data):
        return None
    return float(run.data["system.tau_s_vib"][-1])


@functools.lru_cache(maxsize=None)
def _can_plot():
    """Whether matplotlib is installed; without it, say on stderr that runs write no figure.

    Found, not imported: the figure process imports it, beside the run (importing it here too
    delayed the loop, see docs/performance.md); asked once per process, so said once.
    """
    from cosim.base.extras import MissingExtra, installed, require

    if installed("matplotlib"):
        return True
    try:
        require("matplotlib", "figures")
    except MissingExtra as error:
        import sys

        print(f"eps-cosim: warning: no tau_s.png: {error}", file=sys.stderr)
        return False
    return True


def lock_folder(out):
    """Take the output folder ``out`` (which exists) for this process alone: the descriptor that
    holds its ``flock`` (closing it lets go), or None where there is no flock (not POSIX).

    Raises ConfigurationError when another run or sweep holds it.
    """
    try:
        import fcntl
    except ImportError:  # not POSIX (Windows): no lock; the files are still replaced at the end
        return None
    try:
        lock = os.open(out, os.O_RDONLY)
    except OSError as error:
        raise ConfigurationError(f"cannot use the output folder {out}: {error.strerror}") from None
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(lock)
        raise ConfigurationError(f"output folder {out} is in use by another run or sweep; wait for it to end "
                                 "or give another folder") from None
    return lock


def report_and_write(result, title, late, report=None, write=True, **options):
    """:func:`write_outputs` (with ``write``), then ``report(result)`` (if given), so that what it
    lists was written; inside the caller's :class:`~cosim.master.fixed_step.signals_deferred` block, whose list
    ``late`` a Ctrl-C that ended the writing joins: the figure cut, or one held while the files
    were moved (they are in place either way)."""
    if write:
        try:
            write_outputs(result, title, **options)
        except KeyboardInterrupt:
            late.append("outputs")
    if report is not None:
        report(result)


def write_outputs(result, title, plot=True, figures=None):
    """The plot and the summary of a finished run into ``result.files``, then the files into place.

    The plot is made from the run's preview (at most a few thousand points,
    what a figure shows) unless ``plot`` is False or the files have no
    ``"plot"``; by ``figures`` (a :class:`cosim.scenarios.figure_worker.FigureWorker`)
    when given, else in this process.  A file that cannot be written (e.g. a
    full disk) is left out; ``result.output_error`` then says why.
    """
    files, run = result.files, result.run
    if not files:
        return
    if hasattr(files, "set_aside") and run.status == "failed" and \
            (run.reason or "").startswith(f"cannot write {files['result']}: "):
        # The result file could not be written whole (a full disk): no figure, no summary.
        why = run.reason[len(f"cannot write {files['result']}: "):].split("; ")[0]
        run.reason = files.set_aside(f"cannot write {files.final('result')}: {why}")
        run.csv_path = files.get("result")
        return
    interrupted = False
    instance = next((i for i in ("plant", "system")
                     if run.preview is not None and f"{i}.tau_s" in run.preview.dtype.names), None)
    if plot and "plot" in files and instance is not None and len(run.preview) > 1 and _can_plot():
        from cosim.scenarios.plots import plot_run

        if run.completed:
            state = f" - vibration index {result.vibration_index:.3f} N.m" if result.vibration_index is not None else ""
        elif run.diverged:
            state = f" - diverged at {run.diverged_at:.3f} s"
        else:
            state = f" - {run.status}"
        from cosim.master.fixed_step import signals_raising

        try:
            with signals_raising():  # a Ctrl-C may cut the figure (inside a caller's deferral too)
                if figures is not None:
                    figures.draw("cosim.scenarios.plots", "plot_run", run.preview, files["plot"], title + state, instance)
                else:
                    plot_run(run.preview, files["plot"], title + state, instance)
        except OSError as error:
            result.output_error = f"cannot write {_final(files, 'plot')}: {error.strerror or error}"
            _drop(files, "plot")
        except KeyboardInterrupt:  # Ctrl-C while the figure is drawn: the results go into place without it
            interrupted = True
            _drop(files, "plot")
        except Exception as error:  # whatever became of the figure, the other results are not lost for it
            result.output_error = (f"no {_final(files, 'plot').name}: drawing it failed: "
                                   f"{type(error).__name__}: {error}")
            _drop(files, "plot")
    else:
        files.pop("plot", None)
    from cosim.master.fixed_step import signals_deferred

    # A Ctrl-C (or SIGTERM) from here on waits until the files are in place: one in the summary's
    # writing or in the moves lost them all.
    with signals_deferred() as late:
        try:
            files["summary"].write_text(json.dumps(result.summary(), indent=2) + "\n")
        except OSError as error:
            result.output_error = f"cannot write {_final(files, 'summary')}: {error.strerror or error}"
            try:
                files["summary"].unlink()
            except OSError:
                pass
        if hasattr(files, "set_aside") and result.output_error is not None \
                and result.output_error.startswith("cannot write "):  # a file not written: none go in place
            result.output_error = files.set_aside(result.output_error)
            run.csv_path = files.get("result") if run.csv_path is not None else None
        elif hasattr(files, "commit"):
            files.commit()
            if run.csv_path is not None:
                run.csv_path = files["result"]  # where the rows are now, for run.data
    if interrupted or late:
        raise KeyboardInterrupt


def _drop(files, key):
    """Leave file ``key`` out of the results, and remove what was begun of it."""
    path = files.pop(key, None)
    if path is not None:
        try:
            Path(path).unlink()
        except OSError:
            pass


def _final(files, key):
    """The path of result file ``key`` once the run's files are in place."""
    if key not in files:
        return None
    return files.final(key) if hasattr(files, "final") else files[key]


class ProgressBar:
    """A run's progress bar on stderr (tqdm), drawn only on a terminal and once the run has taken 2 s.

    Call it with the fraction done; :meth:`close` ends its line (also when the
    run is interrupted), so the next line starts clean.
    """

    STEPS = 1000

    def __init__(self, label):
        from cosim.base.progress import bar

        self.bar = bar(self.STEPS, label, delay=2.0,
                       bar_format="{desc} {percentage:5.1f}%|{bar}| {elapsed}<{remaining}")

    def __call__(self, fraction):
        n = min(self.STEPS, max(0, int(fraction * self.STEPS)))
        if n > self.bar.n:
            self.bar.update(n - self.bar.n)
        if fraction >= 1.0:
            self.close()

    def close(self):
        self.bar.close()
