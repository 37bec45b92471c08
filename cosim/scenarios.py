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
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .components import ComponentError, CoreComponent, FmuComponent
from .core import CORES, SPECS
from .core.controller import MAX_SECTIONS
from .master import ConfigurationError, Master, check_format
from .metrics import VibrationIndexStream, VibrationIndexUnavailable, vibration_index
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
    "OutputFiles",
    "controller_parameters",
    "controller_sections",
    "resolve_parameters",
    "check_parameters",
    "prepare_output",
    "tau_s_metrics",
    "write_outputs",
    "build_master",
    "run_scenario",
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
    output_error: str | None = None  # a result file that could not be written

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
            "result_csv": _path_text(self.files, "csv"),
            "result_file": _path_text(self.files, "result"),
            "format": getattr(self.files, "format", "csv" if "csv" in self.files else None),
            "plot": _path_text(self.files, "plot"),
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


def run_scenario(name, sections=None, controller=None, params=None, stop_time=None, step=None,
                 algorithm="gauss-seidel", fmus=("plant", "controller"), fmu_paths=None, out_dir=None,
                 output_interval=None, quiet=True, progress=None, output_format="csv", plot=True, finish=True,
                 keep=None):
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
        If given: ``result.csv`` (or ``result.mat``, ``result.parquet``;
        written as the run goes), ``tau_s.png`` and ``summary.json`` go
        there, replacing earlier results when the run ends (see
        :func:`prepare_output`).
    output_interval : float, optional
        Recording interval (default: every step).
    quiet : bool
        No progress bar.
    progress : callable, optional
        ``progress(fraction)``, overrides the default progress bar.
    output_format : {"csv", "mat", "parquet"}
        The result file's format.
    plot : bool
        Make ``tau_s.png``.
    finish : bool
        Write the plot and the summary and move the files into ``out_dir``
        before returning; with False the caller does it with
        :func:`write_outputs` (e.g. after printing the summary).
    keep : bool, optional
        Keep the recorded rows in memory (``result.data``) even for a long
        run; by default a long run streamed to a file reads them back from
        it when asked for (see :meth:`cosim.master.Master.run`).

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
    check_format(output_format)
    n_steps = Master.count_steps(stop_time, step)

    if progress is None and not quiet:
        progress = _ProgressBar(f"{name} {label}")
    master = build_master(scenario, parameters, fmus=fmus, fmu_paths=fmu_paths, algorithm=algorithm)
    # Only now, with the system wired and checked, is the output folder taken.
    files = prepare_output(out_dir, master, output_format)
    if not plot:
        files.pop("plot", None)
    try:
        stream = VibrationIndexStream(0.0, stop_time, step, n_steps)
        run = master.run(stop_time, step, record=DEFAULT_RECORD, output_interval=output_interval,
                         limits={"plant.tau_s": DIVERGENCE_LIMIT}, csv_path=files.get("result"),
                         progress=progress, trace_to={"plant.tau_s": stream}, output_format=output_format,
                         keep=keep)
    except BaseException:
        if hasattr(files, "discard"):
            files.discard()
        raise
    index, max_abs, note = tau_s_metrics(run, stop_time, stream=stream)
    result = ScenarioResult(scenario=name, controller=label,
                            sections=controller_sections(parameters.get("controller", {})), run=run,
                            vibration_index=index, max_abs_tau_s=max_abs, files=files, note=note)
    if finish:
        write_outputs(result, f"{name}, controller {label}")
    return result


#: The files of a run in its output folder, by key.
OUTPUT_NAMES = {"csv": "result.csv", "mat": "result.mat", "parquet": "result.parquet",
                "plot": "tau_s.png", "summary": "summary.json"}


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
        super().__init__({"result": result, **({"csv": result} if output_format == "csv" else {}),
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
            produced = {path.name for path in self.values() if path.exists()}
            for key in ("result", "plot", "summary"):  # the summary last: it describes the others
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
        try:
            import fcntl
        except ImportError:  # not POSIX (Windows): no lock; the files are still replaced at the end
            fcntl = None
        if fcntl is not None:
            try:
                lock = os.open(out, os.O_RDONLY)
            except OSError as error:
                raise ConfigurationError(f"cannot use the output folder {out}: {error.strerror}") from None
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                raise ConfigurationError(f"output folder {out} is in use by another run; wait for it to end "
                                         "or give another folder") from None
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
    """``(vibration index or None, max |tau_s|, note)`` of a run's ``plant.tau_s``.

    From ``stream``, the :class:`~cosim.metrics.VibrationIndexStream` the
    run fed, or else from the run's full-rate trace.  The index is computed
    for completed runs only; ``note`` says why a completed run has none (a
    step too coarse for the band, a run too short), else it is None.
    """
    if stream is not None:
        return stream.result(run.completed)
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


def write_outputs(result, title, plot=True):
    """The plot and the summary of a finished run into ``result.files``, then the files into place.

    The plot is made from the run's preview (at most a few thousand points,
    what a figure shows) unless ``plot`` is False or the files have no
    ``"plot"``.  A file that cannot be written (e.g. a full disk) is left
    out; ``result.output_error`` then says why.
    """
    files, run = result.files, result.run
    if not files:
        return
    if plot and "plot" in files and run.preview is not None and len(run.preview) > 1 \
            and "plant.tau_s" in run.preview.dtype.names:
        from .plots import plot_run

        if run.completed:
            state = f" - vibration index {result.vibration_index:.3f} N.m" if result.vibration_index is not None else ""
        elif run.diverged:
            state = f" - diverged at {run.diverged_at:.3f} s"
        else:
            state = f" - {run.status}"
        try:
            plot_run(run.preview, files["plot"], title + state)
        except OSError as error:
            result.output_error = f"cannot write {_final(files, 'plot')}: {error.strerror or error}"
            files.pop("plot", None)
    else:
        files.pop("plot", None)
    try:
        files["summary"].write_text(json.dumps(result.summary(), indent=2) + "\n")
    except OSError as error:
        result.output_error = f"cannot write {_final(files, 'summary')}: {error.strerror or error}"
        try:
            files["summary"].unlink()
        except OSError:
            pass
    if hasattr(files, "commit"):
        files.commit()
        if run.csv_path is not None:
            run.csv_path = files["result"]  # where the rows are now, for run.data


def _final(files, key):
    """The path of result file ``key`` once the run's files are in place."""
    if key not in files:
        return None
    return files.final(key) if hasattr(files, "final") else files[key]


class _ProgressBar:
    """A one-line progress bar on stderr, shown only on a terminal and for runs over ~2 s."""

    def __init__(self, label):
        import sys

        self.stream = sys.stderr
        self.enabled = self.stream.isatty()
        self.label = label
        self.start = time.perf_counter()
        self.shown = False

    def __call__(self, fraction):
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.start
        if not self.shown and (elapsed < 2.0 and fraction < 1.0):
            if fraction <= 0 or elapsed / fraction < 3.0:
                return
        self.shown = True
        width = 30
        filled = int(width * fraction)
        self.stream.write(f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] {100 * fraction:5.1f}% "
                          f"{elapsed:5.1f} s")
        if fraction >= 1.0:
            self.stream.write("\n")
        self.stream.flush()
