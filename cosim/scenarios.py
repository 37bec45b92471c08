"""Named co-simulation scenarios of the EPS loop, and running them.

A scenario fixes the stop time, the communication step, the parameters that
differ from the component defaults, and the inputs held constant (the
vehicle speed).  :func:`run_scenario` wires the four instances ``plant``,
``controller``, ``tire`` and ``driver`` (spec section 6), runs them with
:class:`cosim.master.Master`, and computes the metrics.

By default the controller and the plant run as FMUs built from this
checkout (cached, rebuilt when their sources change) and the tire and the
driver as plain-Python cores.
"""

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .components import ComponentError, CoreComponent
from .fmi import FmuComponent
from .core import CORES, SPECS
from .core.controller import MAX_SECTIONS
from .master import ConfigurationError, Master
from .metrics import VibrationIndexUnavailable, vibration_index
from .paper import TABLE_IV

__all__ = [
    "Scenario",
    "SCENARIOS",
    "EPS_CONNECTIONS",
    "GAUSS_SEIDEL_ORDER",
    "DEFAULT_RECORD",
    "DIVERGENCE_LIMIT",
    "VIBRATION_THRESHOLD",
    "ScenarioResult",
    "controller_parameters",
    "controller_sections",
    "resolve_parameters",
    "check_parameters",
    "prepare_output",
    "tau_s_metrics",
    "write_outputs",
    "build_master",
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

#: |tau_s| above this (N.m) counts as divergence (spec section 6).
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
}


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


def resolve_parameters(scenario, sections=None, params=None):
    """The parameters of every instance for a run: scenario, then cascade, then overrides."""
    merged = {instance: dict(values) for instance, values in scenario.parameters.items()}
    if sections is not None:
        merged.setdefault("controller", {}).update(controller_parameters(sections))
    for instance, values in (params or {}).items():
        if instance not in SPECS:
            raise ConfigurationError(f"unknown instance {instance!r}; instances: {', '.join(SPECS)}")
        merged.setdefault(instance, {}).update(values)
    return merged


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
                 inputs=None, components=None):
    """The :class:`~cosim.master.Master` of the EPS loop for one run.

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
    """
    given = dict(components or {})
    fmus = set(fmus) - set(given)
    unknown = fmus - set(CORES)
    if unknown:
        raise ConfigurationError(f"unknown FMU instance(s) {', '.join(sorted(unknown))}; instances: {', '.join(CORES)}")
    if fmus and (fmu_paths is None or not fmus <= set(fmu_paths)):
        from .build import ensure_fmus

        # The FMUs built from this checkout, for the instances not given a path.
        fmu_paths = {**ensure_fmus(), **(fmu_paths or {})}
    built = {}
    components = built
    try:
        for instance in GAUSS_SEIDEL_ORDER:
            if instance in given:
                continue
            if instance in fmus:
                components[instance] = FmuComponent(instance, fmu_paths[instance])
                _check_interface(instance, components[instance], (parameters or {}).get(instance, {}))
            else:
                components[instance] = CoreComponent(instance, CORES[instance])
        if inputs is None:
            inputs = {"controller.v_car": scenario.v_car, "tire.v_car": scenario.v_car}
        # A value given for a constant input (--param controller.v_car=...) replaces
        # the scenario's: the master would otherwise set it and then overwrite it.
        inputs = dict(inputs)
        parameters = {instance: dict(values) for instance, values in (parameters or {}).items()}
        for text in list(inputs):
            instance, name = text.split(".", 1)
            if name in parameters.get(instance, {}):
                inputs[text] = parameters[instance].pop(name)
        components = {instance: given.get(instance) or built[instance] for instance in GAUSS_SEIDEL_ORDER}
        return Master(components, EPS_CONNECTIONS, inputs=inputs, parameters=parameters,
                      order=GAUSS_SEIDEL_ORDER, algorithm=algorithm)
    except ComponentError as error:
        # A missing, corrupt or unloadable FMU file: a configuration problem.
        for component in built.values():
            component.terminate()
        raise ConfigurationError(str(error)) from None
    except Exception:
        for component in built.values():
            component.terminate()
        raise


def _check_interface(instance, component, parameters):
    """Raise ConfigurationError unless FMU ``component`` has the interface of ``instance`` (spec section 7).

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
    """A scenario run: the master's :class:`~cosim.master.RunResult` and the metrics."""

    scenario: str
    controller: object
    sections: list
    run: object
    vibration_index: float | None
    max_abs_tau_s: float
    files: dict = field(default_factory=dict)
    note: str | None = None  # why a completed run has no vibration index

    @property
    def diverged(self):
        return self.run.diverged

    @property
    def data(self):
        return self.run.data

    def summary(self):
        """The JSON-ready summary of the run."""
        run = self.run
        return {
            "scenario": self.scenario,
            "controller": self.controller,
            "sections": [list(s) for s in self.sections],
            "status": run.status,
            "diverged": run.diverged,
            "diverged_at": run.diverged_at,
            "reason": run.reason,
            "vibration_index": self.vibration_index,
            "vibrates": None if self.vibration_index is None else self.vibration_index >= VIBRATION_THRESHOLD,
            "note": self.note,
            "max_abs_tau_s": self.max_abs_tau_s,
            "stop_time": run.stop_time,
            "step": run.step,
            "steps": run.steps,
            "algorithm": run.algorithm,
            "wall_time_s": run.wall_time_s,
            "result_csv": str(self.files["csv"]) if "csv" in self.files else None,
            "plot": str(self.files["plot"]) if "plot" in self.files else None,
        }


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


def run_scenario(name, sections=None, controller=None, params=None, stop_time=None, step=None,
                 algorithm="gauss-seidel", fmus=("plant", "controller"), fmu_paths=None, out_dir=None,
                 output_interval=None, quiet=True, progress=None):
    """Run a named scenario of the EPS loop.

    Parameters
    ----------
    name : str
        A key of :data:`SCENARIOS`.
    sections : list of (p, z), optional
        The lead-lag cascade (rad/s).  Exclusive with ``controller``.
    controller : int, optional
        A Table IV controller (1-4).  With neither, the controller's defaults
        (Table IV controller 4) are used.
    params : dict, optional
        ``{instance: {name: value}}`` overrides, applied last.
    stop_time, step : float, optional
        Override the scenario's.
    algorithm : {"gauss-seidel", "jacobi"}
    fmus : iterable of str
        Instances that run as FMUs (default plant and controller).
    out_dir : path-like, optional
        If given: ``result.csv`` (written as the run goes), ``tau_s.png``
        and ``summary.json`` go there; earlier results there are replaced.
    output_interval : float, optional
        Recording interval (default: every step).
    quiet : bool
        No progress bar.
    progress : callable, optional
        ``progress(fraction)``, overrides the default progress bar.

    Returns
    -------
    ScenarioResult
    """
    if name not in SCENARIOS:
        raise ConfigurationError(f"unknown scenario {name!r}; scenarios: {', '.join(SCENARIOS)}")
    if sections is not None and controller is not None:
        raise ConfigurationError("give a Table IV controller or sections, not both")
    scenario = SCENARIOS[name]
    if controller is not None:
        if controller not in TABLE_IV:
            raise ConfigurationError(f"controller {controller!r} is not in Table IV ({', '.join(map(str, TABLE_IV))})")
        sections = TABLE_IV[controller]
    label = controller if controller is not None else ("custom" if sections is not None else "default")
    parameters = resolve_parameters(scenario, sections, params)
    check_parameters(parameters)
    stop_time = scenario.stop_time if stop_time is None else float(stop_time)
    step = scenario.step if step is None else float(step)

    own_progress = progress is None and not quiet
    if progress is None and not quiet:
        progress = ProgressBar(f"{name} {label}")
    master = build_master(scenario, parameters, fmus=fmus, fmu_paths=fmu_paths, algorithm=algorithm)
    # Only now, with the system wired and checked, are earlier results replaced.
    files = prepare_output(out_dir, master)
    csv_path = files.get("csv")
    try:
        run = master.run(stop_time, step, record=DEFAULT_RECORD, output_interval=output_interval,
                         limits={"plant.tau_s": DIVERGENCE_LIMIT}, csv_path=csv_path, progress=progress)
    finally:
        if own_progress and hasattr(progress, "close"):
            progress.close()  # its line ends, also when the run is interrupted
    index, max_abs, note = tau_s_metrics(run, stop_time)
    result = ScenarioResult(scenario=name, controller=label,
                            sections=controller_sections(parameters.get("controller", {})), run=run,
                            vibration_index=index, max_abs_tau_s=max_abs, files=files, note=note)
    write_outputs(result, f"{name}, controller {label}")
    return result


def prepare_output(out_dir, master=None):
    """The result files of a run in ``out_dir`` (created), with earlier ones removed.

    Returns ``{}`` when ``out_dir`` is None, else ``{"csv", "plot", "summary"}``
    paths: a rerun into the same folder never mixes old and new files.  If the
    folder cannot be used, the components of ``master`` are released first.
    """
    if out_dir is None:
        return {}
    out = Path(out_dir)
    try:
        if out.exists() and not out.is_dir():
            raise ConfigurationError(f"output folder {out} is a file; give a folder")
        out.mkdir(parents=True, exist_ok=True)
    except Exception:
        for component in (master.components.values() if master is not None else ()):
            component.terminate()
        raise
    files = {"csv": out / "result.csv", "plot": out / "tau_s.png", "summary": out / "summary.json"}
    for path in files.values():
        if path.exists():
            path.unlink()
    return files


def tau_s_metrics(run, stop_time, start_time=0.0):
    """``(vibration index or None, max |tau_s|, note)`` of a run from its full-rate ``plant.tau_s`` trace.

    The index is computed for completed runs only; ``note`` says why a
    completed run has none (a step too coarse for the band, a run too short),
    else it is None.
    """
    if "plant.tau_s" not in run.traces:
        return None, float("nan"), None
    times, tau_s = run.traces["plant.tau_s"]
    finite = tau_s[np.isfinite(tau_s)]
    max_abs = float(np.abs(finite).max()) if len(finite) else float("nan")
    index = note = None
    if run.completed:
        try:
            index = vibration_index(times - start_time, tau_s, stop_time - start_time)
        except VibrationIndexUnavailable as problem:
            note = f"no vibration index: {problem}"
    return index, max_abs, note


def write_outputs(result, title):
    """The plot and the summary of a finished run into ``result.files`` (if any)."""
    files, run = result.files, result.run
    if not files:
        return
    from .plots import plot_run

    if run.completed:
        state = f" - vibration index {result.vibration_index:.3f} N.m" if result.vibration_index is not None else ""
    elif run.diverged:
        state = f" - diverged at {run.diverged_at:.3f} s"
    else:
        state = f" - {run.status}"
    if len(run.data) > 1 and "plant.tau_s" in run.data.dtype.names:
        plot_run(run.data, files["plot"], title + state)
    else:
        files.pop("plot", None)
    files["summary"].write_text(json.dumps(result.summary(), indent=2) + "\n")


class ProgressBar:
    """A run's progress bar on stderr (tqdm), drawn only on a terminal and once the run has taken 2 s.

    Call it with the fraction done; :meth:`close` ends its line (also when the
    run is interrupted), so the next line starts clean.
    """

    STEPS = 1000

    def __init__(self, label):
        from .progress import bar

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
