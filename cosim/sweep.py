"""Robustness sweeps: car-to-car parameter variation, on Dask (issue 10).

Cars of one type differ in their parameters.  A sweep draws ``N`` cars from
uniform distributions around the nominal plant and tire parameters and, for
each one, computes

* the linear analysis of :func:`cosim.analysis.analyze`: the critical phase
  and gain margins of ``L``, ``||T_zw||`` and Conditions 1 and 2;
* optionally (``cosim=True``) the parking co-simulation of spec section 6,
  with the plant and the controller as FMUs (the tire and the driver as
  cores, as :func:`cosim.scenarios.run_scenario` does): the vibration index
  and whether the run diverged.

Sampling
    A spread of ``f`` on a parameter with nominal value ``x0`` means the
    uniform distribution on ``[x0 (1 - f), x0 (1 + f)]``.  ``method="mc"``
    draws independent uniforms (``numpy.random.default_rng(seed)``);
    ``method="lhs"`` a Latin hypercube (:class:`scipy.stats.qmc.LatinHypercube`),
    which covers each parameter's range evenly with few samples.  Sample ``i``
    depends only on the seed, the method, the spreads and (for LHS) ``N``, so a
    sweep is reproducible, whatever the cluster and the batching.

Execution
    Samples go to a Dask cluster in batches: by default a
    :class:`~dask.distributed.LocalCluster` of worker *processes* with one
    thread each (pythonfmu FMUs hold the GIL, threads would not run in
    parallel), or an existing cluster given by its scheduler address.  The
    FMUs are built once in the client (:func:`cosim.build.ensure_fmus`); their
    bytes are broadcast to the workers once (:class:`FmuBundle`), and a worker
    uses the client's path when it sees the same file there (same machine or a
    shared filesystem) and otherwise writes the bytes to its own temporary
    folder.  The workers must run the same eps-cosim code as the client
    (checked: :func:`code_fingerprint`).

FMU reuse
    Each worker process instantiates the plant and controller FMUs once and
    reuses them for every co-simulation it runs: after a run it calls
    ``fmi2Terminate`` and ``fmi2Reset`` (pythonfmu then re-creates the Python
    slave, so no state leaks from one car to the next) and sets the next car's
    parameters.  ``benchmarks/bench_sweep_reuse.py`` measures it: about
    11 ms saved per car against fresh instances (reading the model
    description and ``fmi2Instantiate`` for two FMUs), more than half of a
    car with a 0.01 s run, lost in the noise from 1 s on; the results are
    identical.  The FMUs' shared libraries stay loaded for the life of the
    process.

Files in the output folder
    ``sweep.json``
        The sweep specification; a later run with the same specification
        resumes the sweep.
    ``samples.csv``
        One row per finished sample, appended and flushed as batches complete,
        so an interrupted sweep keeps what it finished.  Columns: ``sample``,
        the spread parameters (``plant.J1``, ...), :data:`ANALYSIS_COLUMNS`,
        with ``cosim`` :data:`COSIM_COLUMNS`, and ``error``.
    ``summary.json``
        :func:`summarize`.
    ``hist_pm.png``, ``hist_gm.png``, ``hist_hinf.png``, with ``cosim`` also ``vibration_vs_hinf.png``
        :func:`plot_sweep`.
"""

import csv
import hashlib
import json
import logging
import math
import os
import signal
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .analysis import LINEAR_PLANT_PARAMETERS
from .core import SPECS

__all__ = [
    "SPREADABLE",
    "LINEAR_PARAMETERS",
    "METHODS",
    "SCENARIO",
    "ANALYSIS_COLUMNS",
    "COSIM_COLUMNS",
    "SweepError",
    "Spread",
    "SweepSpec",
    "parse_spread",
    "generate_samples",
    "evaluate_samples",
    "FmuBundle",
    "SweepResult",
    "run_sweep",
    "read_samples",
    "summarize",
    "plot_sweep",
    "auto_batch_size",
    "code_fingerprint",
    "worker_stats",
]

#: Parameters that may be spread: physical properties that differ from car to car.
#: (Not the integration step, the start angles or the tire's mode switches.)
SPREADABLE = {
    "plant": ("J1", "C1", "J2", "C2", "K", "omega_m", "F_c", "omega_eps"),
    "tire": ("K_tire_park", "theta_max"),
}

#: Plant parameters that enter the linear analysis (:data:`cosim.analysis.LINEAR_PLANT_PARAMETERS`);
#: every other spread or fixed parameter matters only in the co-simulation.
LINEAR_PARAMETERS = tuple(LINEAR_PLANT_PARAMETERS)

#: Sampling methods: independent uniforms, or a Latin hypercube.
METHODS = ("mc", "lhs")

#: The co-simulated scenario.
SCENARIO = "parking"

#: Per-sample results of the linear analysis (names of :meth:`cosim.analysis.Analysis.to_dict`).
ANALYSIS_COLUMNS = ("pm_deg", "gm_db", "hinf_tzw", "condition_1", "condition_2", "w_gc", "w_pc",
                    "w_peak_tzw", "closed_loop_stable", "tzw_stable")

#: Per-sample results of the parking co-simulation.
COSIM_COLUMNS = ("status", "diverged", "vibration_index", "vibrates", "diverged_at", "max_abs_tau_s")

_BOOL_COLUMNS = {"condition_1", "condition_2", "closed_loop_stable", "tzw_stable", "diverged", "vibrates"}
_TEXT_COLUMNS = {"status", "error"}
_SPEC_FILE = "sweep.json"
_SAMPLES_FILE = "samples.csv"
_SUMMARY_FILE = "summary.json"
_PLOT_FILES = ("hist_pm.png", "hist_gm.png", "hist_hinf.png", "vibration_vs_hinf.png")
_FORMAT = 1


class SweepError(ValueError):
    """A sweep is specified wrongly, or its output folder holds a different sweep."""


# --------------------------------------------------------------------------- specification

@dataclass(frozen=True)
class Spread:
    """The uniform distribution of one parameter.

    Attributes
    ----------
    instance, name : str
        E.g. ``"plant"``, ``"J1"``.
    fraction : float
        Relative half-width, ``0 < fraction <= 1``.
    nominal : float
        Centre of the distribution.
    """

    instance: str
    name: str
    fraction: float
    nominal: float

    @property
    def target(self):
        """``"instance.name"``."""
        return f"{self.instance}.{self.name}"

    @property
    def low(self):
        """Lower end of the range, ``nominal (1 - fraction)``."""
        return self.nominal * (1.0 - self.fraction)

    @property
    def high(self):
        """Upper end of the range, ``nominal (1 + fraction)``."""
        return self.nominal * (1.0 + self.fraction)

    @property
    def linear(self):
        """Whether the parameter enters the linear analysis."""
        return self.instance == "plant" and self.name in LINEAR_PARAMETERS


def parse_spread(text):
    """``"plant.J1=10%"`` -> ``("plant", "J1", 0.1)``, checked against :data:`SPREADABLE`.

    Raises
    ------
    SweepError
        With one line naming the problem and what would be valid.
    """
    def allowed():
        return ", ".join(f"{i}.{n}" for i, names in SPREADABLE.items() for n in names)

    if "=" not in text:
        raise SweepError(f"--spread {text!r} is not INSTANCE.NAME=PERCENT%, e.g. plant.J1=10%")
    target, value = (part.strip() for part in text.split("=", 1))
    if "." not in target:
        raise SweepError(f"--spread {text!r}: {target!r} is not INSTANCE.NAME; spreadable: {allowed()}")
    instance, name = target.split(".", 1)
    if instance not in SPREADABLE or name not in SPREADABLE[instance]:
        if instance in SPECS and name in SPECS[instance]:
            why = f"{target} is not a car-to-car parameter"
        else:
            why = f"no parameter {target!r}"
        raise SweepError(f"--spread {text!r}: {why}; spreadable: {allowed()}")
    if not value.endswith("%"):
        raise SweepError(f"--spread {text!r}: give the relative half-width in percent, e.g. {target}=10%")
    try:
        percent = float(value[:-1])
    except ValueError:
        raise SweepError(f"--spread {text!r}: {value[:-1]!r} is not a number") from None
    if not (math.isfinite(percent) and 0.0 < percent <= 100.0):
        raise SweepError(f"--spread {text!r}: the half-width must be > 0% and <= 100%")
    return instance, name, percent / 100.0


@dataclass(frozen=True)
class SweepSpec:
    """What a sweep computes; build it with :meth:`create`, which checks everything.

    Attributes
    ----------
    sections : tuple of (p, z)
        The lead-lag cascade (rad/s).
    controller : int or str
        Table IV number or ``"custom"``, for display.
    spreads : tuple of Spread
        In declaration order (plant, then tire), whatever order they were given in.
    params : dict
        ``{instance: {name: value}}``: the nominal values given instead of the
        declared defaults (spread or not).
    samples, seed : int
    method : {"mc", "lhs"}
    cosim : bool
        Also run the parking co-simulation of each sample.
    stop_time : float or None
        Stop time of the co-simulation (default: the scenario's 4 s).
    kv : float
        Torque-map gain of the analysis (the controller's ``K_v`` at standstill).
    """

    sections: tuple
    controller: object
    spreads: tuple
    params: dict
    samples: int
    seed: int
    method: str
    cosim: bool
    stop_time: float | None
    kv: float
    step: float = field(default=1e-4)

    @classmethod
    def create(cls, sections, spreads, params=None, samples=100, seed=0, method="lhs", cosim=False,
               stop_time=None, controller="custom"):
        """Check a sweep and build its specification.

        Parameters
        ----------
        sections : sequence of (p, z)
            The cascade, rad/s.
        spreads : dict or sequence
            ``{"plant.J1": 0.1, ...}`` (relative half-widths), or
            ``[("plant", "J1", 0.1), ...]``, e.g. from :func:`parse_spread`.
        params : dict, optional
            ``{instance: {name: value}}`` nominal values of plant or tire
            parameters (default: the declarations').
        samples : int
            Number of cars, >= 1.
        seed : int
            Seed of the random generator, >= 0.
        method : {"mc", "lhs"}
        cosim : bool
        stop_time : float, optional
            Co-simulation stop time, s; only with ``cosim``.
        controller : int or str
            Label.

        Raises
        ------
        SweepError
            Naming the problem.
        """
        from .analysis import check_sections, default_kv
        from .core.controller import MAX_SECTIONS
        from .scenarios import SCENARIOS

        try:
            sections = check_sections(sections)
        except ValueError as error:
            raise SweepError(str(error)) from None
        if len(sections) > MAX_SECTIONS:
            raise SweepError(f"{len(sections)} sections given; the controller has at most {MAX_SECTIONS}")
        if method not in METHODS:
            raise SweepError(f"method {method!r} is not one of {', '.join(METHODS)}")
        if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1:
            raise SweepError(f"samples {samples!r} must be an integer >= 1")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise SweepError(f"seed {seed!r} must be an integer >= 0")
        if stop_time is not None:
            if not cosim:
                raise SweepError("a stop time applies to the co-simulation: give cosim (--cosim) too")
            stop_time = float(stop_time)
            if not (math.isfinite(stop_time) and stop_time > 0.0):
                raise SweepError(f"stop time {stop_time!r} must be a finite number > 0 (s)")
            if stop_time < 100 * SCENARIOS[SCENARIO].step:
                raise SweepError(f"stop time {stop_time:g} s is too short for the vibration index "
                                 f"(at least {100 * SCENARIOS[SCENARIO].step:g} s)")

        fixed = {}
        for instance, values in (params or {}).items():
            if instance not in SPREADABLE:
                raise SweepError(f"--param: only plant and tire parameters can be set for a sweep, not {instance}")
            spec = SPECS[instance]
            for name, value in values.items():
                if name not in spec or spec[name].causality != "parameter":
                    names = ", ".join(v.name for v in spec.parameters)
                    raise SweepError(f"--param {instance}.{name}: {instance} has no parameter {name!r}; it has: {names}")
                var = spec[name]
                try:
                    value = var.convert(value)
                except (TypeError, ValueError):
                    raise SweepError(f"--param {instance}.{name}={value!r} is not a valid {var.type}") from None
                problem = var.range_problem(value)
                if problem:
                    raise SweepError(f"--param {instance}.{problem}")
                if not cosim and not (instance == "plant" and name in LINEAR_PARAMETERS):
                    raise SweepError(f"--param {instance}.{name} does not enter the linear analysis; "
                                     "it matters only in the co-simulation: add --cosim")
                fixed.setdefault(instance, {})[name] = value

        items = spreads.items() if isinstance(spreads, dict) else [((i, n), f) for i, n, f in spreads]
        found = {}
        for key, fraction in items:
            instance, name = key.split(".", 1) if isinstance(key, str) else key
            if instance not in SPREADABLE or name not in SPREADABLE[instance]:
                raise SweepError(f"{instance}.{name} cannot be spread; spreadable: "
                                 + ", ".join(f"{i}.{n}" for i, names in SPREADABLE.items() for n in names))
            fraction = float(fraction)
            if not (math.isfinite(fraction) and 0.0 < fraction <= 1.0):
                raise SweepError(f"spread of {instance}.{name} = {fraction!r} must be > 0 and <= 1 (100%)")
            if (instance, name) in found:
                raise SweepError(f"{instance}.{name} is spread twice")
            if not cosim and not (instance == "plant" and name in LINEAR_PARAMETERS):
                raise SweepError(f"--spread {instance}.{name}: it does not enter the linear analysis "
                                 f"({', '.join('plant.' + n for n in LINEAR_PARAMETERS)} do); "
                                 "it matters only in the co-simulation: add --cosim")
            var = SPECS[instance][name]
            nominal = float(fixed.get(instance, {}).get(name, var.start))
            if nominal == 0.0:
                raise SweepError(f"{instance}.{name} is 0: a relative spread around 0 is no spread")
            spread = Spread(instance, name, fraction, nominal)
            for end in (spread.low, spread.high):
                problem = var.range_problem(end)
                if problem:
                    raise SweepError(f"--spread {instance}.{name}={100 * fraction:g}% reaches outside the "
                                     f"declared range: {instance}.{problem}")
            found[(instance, name)] = spread
        if not found:
            raise SweepError("give at least one spread, e.g. --spread plant.J1=10%")
        order = {(i, n): k for k, (i, n) in enumerate((i, v.name) for i in SPREADABLE for v in SPECS[i].variables)}
        ordered = tuple(found[key] for key in sorted(found, key=order.__getitem__))
        return cls(sections=sections, controller=controller, spreads=ordered, params=fixed,
                   samples=int(samples), seed=int(seed), method=method, cosim=bool(cosim),
                   stop_time=stop_time, kv=default_kv(), step=SCENARIOS[SCENARIO].step)

    # --------------------------------------------------------------- derived
    @property
    def targets(self):
        """``("plant.J1", ...)``: the names of the sample columns."""
        return tuple(s.target for s in self.spreads)

    @property
    def columns(self):
        """Columns of ``samples.csv``."""
        return ("sample", *self.targets, *ANALYSIS_COLUMNS, *(COSIM_COLUMNS if self.cosim else ()), "error")

    @property
    def effective_stop_time(self):
        from .scenarios import SCENARIOS

        return SCENARIOS[SCENARIO].stop_time if self.stop_time is None else self.stop_time

    def nominal(self):
        """``{instance: {name: value}}`` of the nominal car: given values over declared defaults.

        Only the parameters the sweep sets (spread or given) appear.
        """
        found = {instance: dict(values) for instance, values in self.params.items()}
        for s in self.spreads:
            found.setdefault(s.instance, {})[s.name] = s.nominal
        return found

    def to_dict(self):
        """The JSON-ready specification, as written to ``sweep.json``."""
        from . import __version__

        return {
            "format": _FORMAT,
            "scenario": SCENARIO if self.cosim else None,
            "controller": self.controller,
            "sections": [[p, z] for p, z in self.sections],
            "kv": self.kv,
            "spreads": {s.target: s.fraction for s in self.spreads},
            "nominal": {s.target: s.nominal for s in self.spreads},
            "params": {f"{i}.{n}": v for i, values in self.params.items() for n, v in values.items()},
            "method": self.method,
            "seed": self.seed,
            "samples": self.samples,
            "cosim": self.cosim,
            "stop_time": self.effective_stop_time if self.cosim else None,
            "step": self.step if self.cosim else None,
            "columns": list(self.columns),
            "eps_cosim_version": __version__,
            "code_fingerprint": code_fingerprint(),
        }

    def identity(self):
        """What must agree for finished samples to be reused (resume).

        Everything that changes a sample's values or results, except the
        number of samples for ``mc`` (independent draws: sample ``i`` does not
        depend on ``N``, so a Monte Carlo sweep can be extended).
        """
        spec = self.to_dict()
        for key in ("controller", "eps_cosim_version", "code_fingerprint"):
            spec.pop(key)
        if self.method == "mc":
            spec.pop("samples")
        return spec


# --------------------------------------------------------------------------- sampling

def generate_samples(spec):
    """The parameter values of every sample, ``(samples, len(spreads))``.

    Column ``j`` is ``spec.spreads[j]``; row ``i`` is sample ``i``.
    """
    d = len(spec.spreads)
    rng = np.random.default_rng(spec.seed)
    if spec.method == "mc":
        unit = rng.random((spec.samples, d))
    else:
        from scipy.stats import qmc

        unit = qmc.LatinHypercube(d=d, rng=rng).random(spec.samples)
    nominal = np.array([s.nominal for s in spec.spreads])
    fraction = np.array([s.fraction for s in spec.spreads])
    return nominal * (1.0 + fraction * (2.0 * unit - 1.0))


# --------------------------------------------------------------------------- code identity

_FINGERPRINT = None


def code_fingerprint():
    """A short hash of the eps-cosim source files that compute a sample, read once per process.

    The client and every worker must agree on it, or a sweep would mix results
    of different code; ``sweep.json`` records it.
    """
    global _FINGERPRINT
    if _FINGERPRINT is None:
        from . import analysis, components, master, metrics, scenarios
        from . import core

        digest = hashlib.sha256()
        files = [Path(m.__file__) for m in (analysis, components, master, metrics, scenarios, sys.modules[__name__])]
        files += sorted(Path(core.__file__).parent.glob("*.py"))
        for path in files:
            digest.update(path.name.encode())
            digest.update(path.read_bytes())
        _FINGERPRINT = digest.hexdigest()[:12]
    return _FINGERPRINT


# --------------------------------------------------------------------------- FMUs on the workers

@dataclass(frozen=True)
class FmuBundle:
    """The FMUs a co-simulation needs, as shipped to the workers.

    Attributes
    ----------
    files : dict
        ``{instance: (client path, sha256 hex, bytes)}``.
    """

    files: dict

    @classmethod
    def from_paths(cls, paths, instances=("plant", "controller")):
        """Read the FMUs of ``instances`` from ``{instance: path}`` (e.g. :func:`cosim.build.ensure_fmus`)."""
        files = {}
        for instance in instances:
            data = Path(paths[instance]).read_bytes()
            files[instance] = (str(paths[instance]), hashlib.sha256(data).hexdigest(), data)
        return cls(files)

    def local_paths(self):
        """Paths of the FMUs on this machine: the client's if it holds the same file, else a local copy."""
        return {instance: _local_fmu(path, digest, data) for instance, (path, digest, data) in self.files.items()}


_LOCAL_FMUS = {}
_LOCAL_LOCK = threading.Lock()


def _sha256(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _local_fmu(path, digest, data):
    with _LOCAL_LOCK:
        found = _LOCAL_FMUS.get((path, digest))
        if found is not None:
            return found
        if Path(path).is_file() and _sha256(path) == digest:
            found = Path(path)
        else:
            folder = Path(tempfile.gettempdir()) / "eps-cosim-worker-fmus" / digest
            found = folder / Path(path).name
            if not (found.is_file() and _sha256(found) == digest):
                folder.mkdir(parents=True, exist_ok=True)
                partial = folder / f".{found.name}.{os.getpid()}.part"
                partial.write_bytes(data)
                os.replace(partial, found)
            _STATS["fmus_materialized"] += 1
        _LOCAL_FMUS[(path, digest)] = found
        return found


# --------------------------------------------------------------------------- reusable FMU instances

_STATS = {"samples": 0, "cosim_runs": 0, "fmus_instantiated": 0, "fmu_resets": 0, "fmus_materialized": 0}
_POOL = {}
_POOL_LOCK = threading.Lock()


def worker_stats():
    """Counters of this process: samples evaluated, co-simulation runs, FMUs instantiated and reset.

    Run it on every worker with ``client.run(cosim.sweep.worker_stats)``.
    """
    with _POOL_LOCK:
        return {**_STATS, "pid": os.getpid(), "pooled": sum(len(v) for v in _POOL.values())}


def _reusable_fmu_class():
    from .components import FmuComponent

    class ReusableFmu(FmuComponent):
        """An FMU instance that a finished run resets (``fmi2Reset``) instead of freeing."""

        def __init__(self, name, path):
            super().__init__(name, path)
            self.used = False
            self.broken = False
            _STATS["fmus_instantiated"] += 1

        def initialize(self, start_time, stop_time):
            self.used = True
            super().initialize(start_time, stop_time)

        def terminate(self):
            # Called by the master when a run ends: make the instance as new.
            self._pending = []
            if not self.used or self.broken or self._freed:
                return
            if self._fatal:
                self.broken = True
                return
            try:
                if self._initialized:
                    self.fmu.terminate()
                self.fmu.reset()
            except Exception:
                self.broken = True
                return
            self._initialized = False
            self.used = False
            self.log.clear()
            _STATS["fmu_resets"] += 1

        def close(self):
            """Free the instance for good (the library stays loaded)."""
            FmuComponent.terminate(self)

    return ReusableFmu


_REUSABLE = None


@contextmanager
def _fmu_instances(paths, reuse=True):
    """``{instance: component}`` for one run: from this process's pool, or fresh ones.

    With ``reuse`` the instances are :class:`ReusableFmu` that the master's
    final ``terminate`` resets; they go back to the pool unless broken.
    Without, they are plain :class:`~cosim.components.FmuComponent` that the
    master frees.
    """
    global _REUSABLE
    if not reuse:
        from .components import FmuComponent

        fmus = {}
        try:
            for instance, path in paths.items():
                fmus[instance] = FmuComponent(instance, path)
                _STATS["fmus_instantiated"] += 1
            yield fmus
        finally:
            for fmu in fmus.values():
                fmu.terminate()
        return
    if _REUSABLE is None:
        _REUSABLE = _reusable_fmu_class()
    key = tuple(sorted((instance, str(path)) for instance, path in paths.items()))
    with _POOL_LOCK:
        free = _POOL.get(key)
        fmus = free.pop() if free else None
    if fmus is None:
        fmus = {}
        try:
            for instance, path in paths.items():
                fmus[instance] = _REUSABLE(instance, path)
        except Exception:
            for fmu in fmus.values():
                fmu.close()
            raise
    try:
        yield fmus
    finally:
        for fmu in fmus.values():
            fmu.terminate()  # a no-op when the master has already reset it
        if any(fmu.broken for fmu in fmus.values()):
            for fmu in fmus.values():
                fmu.close()
        else:
            with _POOL_LOCK:
                _POOL.setdefault(key, []).append(fmus)


# --------------------------------------------------------------------------- one sample

def _num(value):
    return None if value is None else float(value)


def _analysis_row(spec, plant):
    from .analysis import analyze

    linear = {name: value for name, value in plant.items() if name in LINEAR_PARAMETERS}
    result = analyze(spec.sections, kv=spec.kv, plant=linear)
    return {
        "pm_deg": float(result.pm_deg),
        "gm_db": float(result.gm_db),
        "hinf_tzw": float(result.hinf_tzw),
        "condition_1": bool(result.condition_1),
        "condition_2": bool(result.condition_2),
        "w_gc": _num(result.w_gc),
        "w_pc": _num(result.w_pc),
        "w_peak_tzw": _num(result.w_peak_tzw),
        "closed_loop_stable": bool(result.closed_loop_stable),
        "tzw_stable": bool(result.tzw_stable),
    }


def _cosim_row(spec, params, fmu_paths, reuse):
    from .scenarios import (DIVERGENCE_LIMIT, SCENARIOS, VIBRATION_THRESHOLD, build_master, check_parameters,
                            resolve_parameters, tau_s_metrics)

    scenario = SCENARIOS[SCENARIO]
    parameters = resolve_parameters(scenario, spec.sections, params)
    check_parameters(parameters)
    stop_time = spec.effective_stop_time
    with _fmu_instances(fmu_paths, reuse) as fmus:
        master = build_master(scenario, parameters, fmus=(), components=fmus)
        run = master.run(stop_time, scenario.step, limits={"plant.tau_s": DIVERGENCE_LIMIT})
    _STATS["cosim_runs"] += 1
    index, max_abs, _ = tau_s_metrics(run, stop_time)
    row = {
        "status": run.status,
        "diverged": run.diverged,
        "vibration_index": index,
        "vibrates": None if index is None else bool(index >= VIBRATION_THRESHOLD),
        "diverged_at": run.diverged_at,
        "max_abs_tau_s": max_abs if math.isfinite(max_abs) else None,
    }
    if run.status == "failed":
        row["error"] = " ".join(str(run.reason).split())
    return row


def evaluate_samples(spec, indices, values, fmu_paths=None, reuse=True):
    """Evaluate samples in this process: what a worker does with one batch.

    Parameters
    ----------
    spec : SweepSpec
    indices : sequence of int
        Sample numbers.
    values : array_like
        ``(len(indices), len(spec.spreads))`` parameter values, rows of
        :func:`generate_samples`.
    fmu_paths : dict, optional
        ``{instance: path}`` of the plant and controller FMUs (``cosim`` only;
        default :func:`cosim.build.ensure_fmus`).
    reuse : bool
        Reuse this process's FMU instances (reset between runs) instead of
        instantiating fresh ones for every sample.

    Returns
    -------
    list of dict
        One row per sample with :attr:`SweepSpec.columns`.  A sample that
        raises gets its message in ``error`` and ``None`` results; it does not
        stop the batch.
    """
    if spec.cosim and fmu_paths is None:
        from .build import ensure_fmus

        fmu_paths = ensure_fmus()
    if fmu_paths is not None:
        fmu_paths = {instance: fmu_paths[instance] for instance in ("plant", "controller")}
    rows = []
    for index, sample in zip(indices, np.asarray(values, dtype=float).reshape(len(indices), -1)):
        params = spec.nominal()
        row = {"sample": int(index)}
        for s, value in zip(spec.spreads, sample):
            params[s.instance][s.name] = float(value)
            row[s.target] = float(value)
        row.update(dict.fromkeys(spec.columns[len(row):], None))
        try:
            row.update(_analysis_row(spec, params.get("plant", {})))
            if spec.cosim:
                row.update(_cosim_row(spec, params, fmu_paths, reuse))
        except Exception as error:
            row["error"] = " ".join(f"{type(error).__name__}: {error}".split())
        _STATS["samples"] += 1
        rows.append(row)
    return rows


def _run_batch(spec, indices, values, bundle, fingerprint, reuse):
    """The Dask task: check the code, find the FMUs, evaluate one batch."""
    mine = code_fingerprint()
    if mine != fingerprint:
        from . import __version__

        raise RuntimeError(f"this worker runs different eps-cosim code ({__version__}, sources {mine}) "
                           f"than the client (sources {fingerprint}): install the same eps-cosim on the workers")
    paths = bundle.local_paths() if bundle is not None else None
    return evaluate_samples(spec, indices, values, fmu_paths=paths, reuse=reuse)


# --------------------------------------------------------------------------- CSV

def _format(value):
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return "True" if value else "False"
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    return str(value)


def _parse(column, text):
    if column == "sample":
        return int(text)
    if text == "":
        return None
    if column in _TEXT_COLUMNS:
        return text
    if column in _BOOL_COLUMNS:
        if text not in ("True", "False"):
            raise ValueError(f"{column}: {text!r} is not True or False")
        return text == "True"
    return float(text)


def _read_raw(path):
    with open(path, newline="") as file:
        return file.read()


def read_samples(path, columns=None):
    """The valid rows of a ``samples.csv``, as dicts (file order).

    Rows that do not parse (a line cut short by an interruption) are left out.

    Parameters
    ----------
    path : path-like
    columns : sequence of str, optional
        Expected header; a different header raises :class:`SweepError`.

    Returns
    -------
    list of dict
    """
    path = Path(path)
    lines = _read_raw(path).split("\n")
    lines = [line[:-1] if line.endswith("\r") else line for line in lines[:-1]]  # the last is cut short or ""
    if not lines:
        return []
    reader = csv.reader(lines)
    header = next(reader)
    if columns is not None and tuple(header) != tuple(columns):
        raise SweepError(f"{path} has columns {', '.join(header)}, not those of this sweep")
    rows = []
    for record in reader:
        if len(record) != len(header):
            continue
        try:
            rows.append({column: _parse(column, value) for column, value in zip(header, record)})
        except ValueError:
            continue
    return rows


class _CsvAppender:
    def __init__(self, path, columns):
        self.path = Path(path)
        self.columns = list(columns)
        new = not self.path.exists() or self.path.stat().st_size == 0
        self.file = open(self.path, "a", newline="")
        self.writer = csv.writer(self.file, lineterminator="\n")
        if new:
            self.writer.writerow(self.columns)
            self.file.flush()

    def write(self, rows):
        for row in rows:
            self.writer.writerow([_format(row.get(column)) for column in self.columns])
        self.file.flush()

    def close(self):
        self.file.close()


def _rewrite(path, columns, rows):
    partial = path.with_name(path.name + ".part")
    with open(partial, "w", newline="") as file:
        writer = csv.writer(file, lineterminator="\n")
        writer.writerow(list(columns))
        for row in rows:
            writer.writerow([_format(row.get(column)) for column in columns])
    os.replace(partial, path)


# --------------------------------------------------------------------------- resume

def _prepare_folder(spec, out, fresh):
    """Check ``out`` against ``spec``; return the finished rows that belong to this sweep."""
    out.mkdir(parents=True, exist_ok=True)
    spec_path, csv_path = out / _SPEC_FILE, out / _SAMPLES_FILE
    if fresh:
        for name in (_SPEC_FILE, _SAMPLES_FILE, _SUMMARY_FILE, *_PLOT_FILES):
            if (out / name).exists():
                (out / name).unlink()
    finished = []
    if spec_path.exists():
        try:
            old = json.loads(spec_path.read_text())
        except ValueError:
            raise SweepError(f"{spec_path} is not readable JSON; give --fresh to replace the sweep in {out}") from None
        mine = spec.identity()
        theirs = {key: old.get(key) for key in mine}
        if theirs != mine:
            differ = ", ".join(key for key in mine if theirs[key] != mine[key])
            raise SweepError(f"{out} holds a different sweep (it differs in: {differ}); "
                             "give another --out, or --fresh to replace it")
        if old.get("code_fingerprint") != code_fingerprint():
            print(f"eps-cosim: warning: the samples in {csv_path} were computed by other eps-cosim sources "
                  f"({old.get('code_fingerprint')}, now {code_fingerprint()})", file=sys.stderr)
        if csv_path.exists():
            values = generate_samples(spec)
            rows = read_samples(csv_path, spec.columns)
            seen = set()
            for row in rows:
                i = row["sample"]
                if i in seen or not 0 <= i < spec.samples:
                    continue
                if row.get("error") is not None:
                    continue  # a car that failed to evaluate is computed again
                if any(row[t] != values[i, j] for j, t in enumerate(spec.targets)):
                    raise SweepError(f"{csv_path}: sample {i} has other parameter values than this sweep draws; "
                                     "give --fresh to replace it")
                seen.add(i)
                finished.append(row)
            raw = _read_raw(csv_path)
            expected = 1 + len(rows)
            if len(finished) != len(rows) or raw.count("\n") != expected or not raw.endswith("\n"):
                _rewrite(csv_path, spec.columns, finished)
    elif csv_path.exists():
        raise SweepError(f"{csv_path} exists without {spec_path}: give another --out, or --fresh to replace it")
    spec_path.write_text(json.dumps(spec.to_dict(), indent=2) + "\n")
    return finished


# --------------------------------------------------------------------------- execution

def auto_batch_size(spec, workers, todo):
    """Samples per Dask task: about 1 s of work, and at least four tasks per worker.

    An analysis takes about 15 ms; a co-simulation about 0.45 s per simulated
    second (2-core development machine).
    """
    per_sample = 0.015 + (0.45 * spec.effective_stop_time if spec.cosim else 0.0)
    by_time = max(1, int(1.0 / per_sample))
    by_balance = max(1, math.ceil(todo / (4 * max(1, workers))))
    return max(1, min(by_time, by_balance))


class _Progress:
    """One line on stderr, only on a terminal."""

    def __init__(self, total, done, enabled):
        self.total, self.done = total, done
        self.start_done = done
        self.enabled = enabled and sys.stderr.isatty()
        self.start = time.perf_counter()
        self.update(0)

    def update(self, n):
        self.done += n
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.start
        new = self.done - self.start_done
        rate = new / elapsed if elapsed > 0 and new else 0.0
        eta = f", {(self.total - self.done) / rate:.0f} s left" if rate and self.done < self.total else ""
        width = 30
        filled = int(width * self.done / max(1, self.total))
        sys.stderr.write(f"\rsweep [{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} samples, "
                         f"{elapsed:.0f} s{eta}   ")
        sys.stderr.flush()

    def close(self):
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()


@dataclass
class SweepResult:
    """What :func:`run_sweep` did.

    Attributes
    ----------
    spec : SweepSpec
    out_dir : pathlib.Path
    rows : list of dict
        Every finished sample of the sweep (earlier runs included), by sample number.
    summary : dict
        :func:`summarize` of ``rows`` with the status and the file names, as
        written to ``summary.json`` (non-finite numbers as ``None``).
    status : {"complete", "partial", "interrupted", "timeout", "failed"}
        ``partial``: stopped at ``limit``; ``timeout``: stopped at
        ``timeout``; ``failed``: some batches raised (their samples are not
        in the file), or some cars failed to evaluate (their rows carry the
        ``error``); a rerun computes both again.
    computed, resumed : int
        Samples computed now, and found finished from an earlier run.
    failures : list of str
        Messages of failed batches.
    wall_time_s : float
    """

    spec: SweepSpec
    out_dir: Path
    rows: list
    summary: dict
    status: str
    computed: int
    resumed: int
    failures: list = field(default_factory=list)
    wall_time_s: float = 0.0

    @property
    def files(self):
        return self.summary.get("files", {})


def _start_client(scheduler, workers):
    from dask.distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="20s")
        except Exception as error:
            raise RuntimeError(f"cannot connect to the Dask scheduler at {scheduler}: {error}") from None
        return client, None
    # The worker processes inherit an ignored SIGINT, so that Ctrl-C in a terminal (sent to the
    # whole process group) interrupts only this client, which then shuts the cluster down.
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None, silence_logs=logging.ERROR)
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)
    try:
        client = Client(cluster)
    except Exception:
        cluster.close()
        raise
    return client, cluster


def run_sweep(spec, out_dir, client=None, scheduler=None, workers=2, batch_size=None, fresh=False,
              limit=None, reuse=True, progress=True, plots=True, worst=3, timeout=None):
    """Run (or resume) a sweep on Dask, streaming the samples to ``out_dir/samples.csv``.

    Parameters
    ----------
    spec : SweepSpec
    out_dir : path-like
        Created if missing.  If it holds a sweep with the same
        :meth:`SweepSpec.identity`, its finished samples are kept and only the
        others computed (resume); a different sweep there is an error unless
        ``fresh``.
    client : dask.distributed.Client, optional
        Use this client (left open).
    scheduler : str, optional
        Address of an existing scheduler, e.g. ``"tcp://10.0.0.5:8786"``; its
        workers need eps-cosim installed (the same sources) and numpy.
    workers : int
        Worker processes of the local cluster (neither ``client`` nor ``scheduler``).
    batch_size : int, optional
        Samples per task; default :func:`auto_batch_size`.
    fresh : bool
        Discard the sweep in ``out_dir`` first.
    limit : int, optional
        Stop after this many newly finished samples (a rerun continues).
    reuse : bool
        Reuse FMU instances on the workers (``fmi2Reset``) rather than fresh ones per sample.
    progress : bool
        Progress bar on stderr (shown only on a terminal).
    plots : bool
        Write the PNG plots.
    worst : int
        Worst cases listed per criterion in the summary.
    timeout : float, optional
        Seconds to wait for the samples; then the sweep stops with status
        ``"timeout"`` (finished samples stay in the file).

    Returns
    -------
    SweepResult
    """
    start = time.perf_counter()
    if limit is not None and (isinstance(limit, bool) or limit < 1):
        raise SweepError(f"limit {limit!r} must be >= 1")
    if batch_size is not None and (isinstance(batch_size, bool) or batch_size < 1):
        raise SweepError(f"batch size {batch_size!r} must be >= 1")
    out = Path(out_dir)
    finished = _prepare_folder(spec, out, fresh)
    done = {row["sample"] for row in finished}
    todo = [i for i in range(spec.samples) if i not in done]
    wanted = len(todo) if limit is None else min(limit, len(todo))
    new_rows, failures, status = [], [], "complete"
    if todo:
        from dask.distributed import as_completed

        values = generate_samples(spec)
        bundle = None
        if spec.cosim:
            from .build import ensure_fmus

            bundle = FmuBundle.from_paths(ensure_fmus())
        own_client = cluster = bar = None
        futures = []
        appender = _CsvAppender(out / _SAMPLES_FILE, spec.columns)
        try:
            own_client, cluster = (client, None) if client is not None else _start_client(scheduler, workers)
            if client is None and scheduler is not None:
                try:
                    own_client.wait_for_workers(1, timeout=60)
                except TimeoutError:
                    raise RuntimeError(f"no worker joined the Dask cluster at {scheduler} within 60 s") from None
            nthreads = sum(own_client.nthreads().values()) or 1
            size = batch_size or auto_batch_size(spec, nthreads, len(todo))
            shipped = own_client.scatter(bundle, broadcast=True, hash=False) if bundle is not None else None
            fingerprint = code_fingerprint()
            for k in range(0, len(todo), size):
                indices = todo[k:k + size]
                futures.append(own_client.submit(_run_batch, spec, indices, values[indices], shipped, fingerprint,
                                                 reuse, pure=False))
            bar = _Progress(spec.samples, len(done), progress)
            try:
                for future in as_completed(futures, timeout=timeout):
                    try:
                        rows = future.result()
                    except Exception as error:
                        failures.append(f"{type(error).__name__}: {error}")
                        continue
                    finally:
                        future.release()
                    rows = rows[:wanted - len(new_rows)]
                    appender.write(rows)
                    new_rows.extend(rows)
                    bar.update(len(rows))
                    if len(new_rows) >= wanted:
                        break
            except TimeoutError:
                status = "timeout"
        except KeyboardInterrupt:
            status = "interrupted"
        finally:
            appender.close()
            if bar is not None:
                bar.close()
            for future in futures:
                if not future.done():
                    future.cancel()
            if client is None and own_client is not None:
                own_client.close()
            if cluster is not None:
                cluster.close()
        if status not in ("interrupted", "timeout"):
            if failures or any(row.get("error") is not None for row in new_rows):
                status = "failed"
            elif len(new_rows) < len(todo):
                status = "partial"
    rows = sorted(finished + new_rows, key=lambda row: row["sample"])
    summary = summarize(spec, rows, worst=worst)
    summary["status"] = status
    summary["computed_now"] = len(new_rows)
    summary["resumed"] = len(finished)
    summary["failures"] = failures
    files = {"spec": str(out / _SPEC_FILE), "samples": str(out / _SAMPLES_FILE), "summary": str(out / _SUMMARY_FILE)}
    if plots and rows and status not in ("interrupted", "timeout"):
        files.update({key: str(path) for key, path in plot_sweep(spec, rows, out, summary).items()})
    summary["files"] = files
    summary["wall_time_s"] = time.perf_counter() - start
    summary = _jsonable(summary)
    (out / _SUMMARY_FILE).write_text(json.dumps(summary, indent=2) + "\n")
    return SweepResult(spec=spec, out_dir=out, rows=rows, summary=summary, status=status,
                       computed=len(new_rows), resumed=len(finished), failures=failures,
                       wall_time_s=summary["wall_time_s"])


# --------------------------------------------------------------------------- summary

def _jsonable(value):
    if isinstance(value, dict):
        return {key: _jsonable(v) for key, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def _spearman(x, y):
    from scipy.stats import spearmanr

    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None, None
    result = spearmanr(x, y)
    return float(result.statistic), float(result.pvalue)


def _stats(values):
    values = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if not len(values):
        return None
    p5, p50, p95 = np.percentile(values, [5, 50, 95])
    return {"min": float(values.min()), "p5": float(p5), "median": float(p50), "p95": float(p95),
            "max": float(values.max()), "n": int(len(values))}


def summarize(spec, rows, worst=3):
    """Fractions meeting each condition, statistics, the worst cases and rank correlations.

    Parameters
    ----------
    spec : SweepSpec
    rows : list of dict
        Finished samples (:func:`read_samples` or :attr:`SweepResult.rows`).
    worst : int
        Cases listed per criterion.

    Returns
    -------
    dict
        JSON-ready after :func:`json.dumps` (infinite margins, i.e. no crossing,
        appear as ``null`` in ``summary.json``).  Keys: ``samples`` (asked),
        ``finished``, ``errors``, ``fractions`` (over the samples without
        error), ``counts``, ``nominal`` (analysis of the nominal car),
        ``stats``, ``worst``, ``sensitivity`` (Spearman rank correlation of
        each parameter with each result) and, with ``cosim``,
        ``vibration_vs_hinf`` (Spearman rank correlation of the vibration index
        with ``||T_zw||`` over the runs that completed; and with diverged runs
        ranked above every completed one).
    """
    from .analysis import analyze

    ok = [row for row in rows if row.get("error") is None]
    n = len(ok)

    def fraction(key, among=None):
        among = ok if among is None else among
        return (sum(1 for row in among if row.get(key)) / len(among)) if among else None

    nominal_plant = {k: v for k, v in spec.nominal().get("plant", {}).items() if k in LINEAR_PARAMETERS}
    nominal = analyze(spec.sections, kv=spec.kv, plant=nominal_plant)
    summary = {
        "controller": spec.controller,
        "sections": [list(s) for s in spec.sections],
        "kv": spec.kv,
        "method": spec.method,
        "seed": spec.seed,
        "spreads": {s.target: {"fraction": s.fraction, "nominal": s.nominal, "low": s.low, "high": s.high}
                    for s in spec.spreads},
        "samples": spec.samples,
        "finished": len(rows),
        "complete": len(rows) == spec.samples,
        "errors": len(rows) - n,
        "nominal": {"pm_deg": nominal.pm_deg, "gm_db": nominal.gm_db, "hinf_tzw": float(nominal.hinf_tzw),
                    "condition_1": nominal.condition_1, "condition_2": nominal.condition_2},
        "fractions": {
            "condition_1": fraction("condition_1"),
            "condition_2": fraction("condition_2"),
            "both": (sum(1 for r in ok if r["condition_1"] and r["condition_2"]) / n) if n else None,
            "closed_loop_stable": fraction("closed_loop_stable"),
        },
        "counts": {
            "condition_1": sum(1 for r in ok if r["condition_1"]),
            "condition_2": sum(1 for r in ok if r["condition_2"]),
            "both": sum(1 for r in ok if r["condition_1"] and r["condition_2"]),
        },
        "stats": {key: _stats(r[key] for r in ok) for key in ("pm_deg", "gm_db", "hinf_tzw")},
    }

    def case(row):
        found = {"sample": row["sample"], "params": {t: row[t] for t in spec.targets}}
        for key in ("pm_deg", "gm_db", "hinf_tzw", "condition_1", "condition_2"):
            found[key] = row[key]
        if spec.cosim:
            for key in ("status", "vibration_index"):
                found[key] = row[key]
        return found

    def ranked(key, reverse):
        candidates = [r for r in ok if r.get(key) is not None and math.isfinite(r[key])]
        return [case(r) for r in sorted(candidates, key=lambda r: (r[key], r["sample"]) if not reverse
                                        else (-r[key], r["sample"]))[:worst]]

    summary["worst"] = {"pm_deg": ranked("pm_deg", False), "gm_db": ranked("gm_db", False),
                        "hinf_tzw": ranked("hinf_tzw", True)}
    results = ["pm_deg", "gm_db", "hinf_tzw"]
    if spec.cosim:
        runs = [r for r in ok if r.get("status") is not None]
        completed = [r for r in runs if r["status"] == "completed"]
        diverged = [r for r in runs if r["diverged"]]
        summary["fractions"]["diverged"] = fraction("diverged", runs)
        summary["fractions"]["vibrates"] = fraction("vibrates", completed)
        summary["counts"]["diverged"] = len(diverged)
        summary["counts"]["vibrates"] = sum(1 for r in completed if r["vibrates"])
        summary["counts"]["failed"] = sum(1 for r in rows if r.get("status") == "failed")
        summary["stats"]["vibration_index"] = _stats(r["vibration_index"] for r in completed)
        summary["worst"]["vibration_index"] = ranked("vibration_index", True)
        summary["worst"]["diverged"] = [case(r) for r in diverged[:worst]]
        rho, p = _spearman([r["hinf_tzw"] for r in completed], [r["vibration_index"] for r in completed])
        both = completed + diverged
        top = max((r["vibration_index"] for r in completed), default=0.0) + 1.0
        rho_all, p_all = _spearman([r["hinf_tzw"] for r in both],
                                   [r["vibration_index"] for r in completed] + [top] * len(diverged))
        summary["vibration_vs_hinf"] = {
            "method": "spearman", "rho": rho, "p_value": p, "n": len(completed),
            "rho_with_diverged": rho_all, "p_value_with_diverged": p_all, "n_with_diverged": len(both),
            "stop_time": spec.effective_stop_time,
        }
        results.append("vibration_index")
    sensitivity = {}
    for target in spec.targets:
        sensitivity[target] = {}
        for key in results:
            pairs = [(r[target], r[key]) for r in ok if r.get(key) is not None and math.isfinite(r[key])]
            rho, _ = _spearman([a for a, _ in pairs], [b for _, b in pairs]) if pairs else (None, None)
            sensitivity[target][key] = rho
    summary["sensitivity"] = sensitivity
    return summary


# --------------------------------------------------------------------------- plots

def plot_sweep(spec, rows, out_dir, summary=None):
    """Histograms of PM, GM and ``||T_zw||``; with ``cosim`` the vibration index against ``||T_zw||``.

    Returns
    -------
    dict
        ``{"hist_pm": path, "hist_gm": path, "hist_hinf": path[, "vibration_vs_hinf": path]}``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .scenarios import VIBRATION_THRESHOLD

    summary = summary or summarize(spec, rows)
    out = Path(out_dir)
    ok = [r for r in rows if r.get("error") is None]
    label = f"controller {spec.controller}" if spec.controller != "custom" else "custom controller"
    spread_text = ", ".join(f"{s.target} ±{100 * s.fraction:g}%" for s in spec.spreads)
    written = {}

    def histogram(key, file_key, xlabel, limit, limit_label, good_text):
        values = [r[key] for r in ok if r[key] is not None]
        finite = [v for v in values if math.isfinite(v)]
        figure, axis = plt.subplots(figsize=(7, 4.2))
        if finite:
            axis.hist(finite, bins=min(40, max(5, int(math.sqrt(len(finite))) * 2)), color="tab:blue", alpha=0.8)
        axis.axvline(limit, color="tab:red", lw=1.2, label=limit_label)
        nominal = summary["nominal"][key]
        if nominal is not None and math.isfinite(nominal):
            axis.axvline(nominal, color="k", lw=1.0, ls="--", label=f"nominal car ({nominal:.4g})")
        axis.set_xlabel(xlabel)
        axis.set_ylabel("samples")
        extra = f"; {len(values) - len(finite)} without crossing" if len(values) > len(finite) else ""
        axis.set_title(f"{label}, {len(values)} cars ({spread_text}){extra}\n{good_text}", fontsize=8)
        axis.legend(fontsize="small")
        axis.grid(True, alpha=0.3)
        figure.tight_layout()
        path = out / f"{file_key}.png"
        figure.savefig(path, dpi=110)
        plt.close(figure)
        written[file_key] = path

    fr = summary["fractions"]

    def pct(x):
        return "n/a" if x is None else f"{100 * x:.1f}%"

    histogram("pm_deg", "hist_pm", "phase margin of L (deg)", 0.0, "PM = 0 (Condition 1)",
              f"Condition 1 (GM > 0 dB and PM > 0 deg) met by {pct(fr['condition_1'])}")
    histogram("gm_db", "hist_gm", "gain margin of L (dB)", 0.0, "GM = 0 (Condition 1)",
              f"Condition 1 (GM > 0 dB and PM > 0 deg) met by {pct(fr['condition_1'])}")
    histogram("hinf_tzw", "hist_hinf", "||T_zw||", 1.0, "||T_zw|| = 1 (Condition 2)",
              f"Condition 2 (||T_zw|| < 1) met by {pct(fr['condition_2'])}")

    if spec.cosim:
        completed = [r for r in ok if r.get("status") == "completed"]
        diverged = [r for r in ok if r.get("diverged")]
        figure, axis = plt.subplots(figsize=(7, 4.8))
        if completed:
            axis.scatter([r["hinf_tzw"] for r in completed], [r["vibration_index"] for r in completed], s=14,
                         color="tab:blue", label="completed runs")
        ys = [r["vibration_index"] for r in completed if r["vibration_index"] and r["vibration_index"] > 0]
        top = (max(ys) * 2.0) if ys else 1.0
        if diverged:
            axis.scatter([r["hinf_tzw"] for r in diverged], [top] * len(diverged), marker="x", color="tab:red",
                         label="diverged (drawn at the top)")
        axis.axhline(VIBRATION_THRESHOLD, color="tab:orange", lw=1.0, ls="--",
                     label=f"vibration threshold {VIBRATION_THRESHOLD:g} N.m")
        axis.axvline(1.0, color="tab:red", lw=1.0, label="||T_zw|| = 1")
        if ys:
            axis.set_yscale("log")
        axis.set_xlabel("||T_zw||")
        axis.set_ylabel("vibration index (N.m), RMS of tau_s 15-100 Hz")
        corr = summary.get("vibration_vs_hinf", {})
        rho = corr.get("rho")
        rho_text = "n/a" if rho is None else f"{rho:.3f} (p = {corr['p_value']:.2g}, n = {corr['n']})"
        axis.set_title(f"{label}, parking {spec.effective_stop_time:g} s, {len(ok)} cars\n"
                       f"Spearman rank correlation of vibration with ||T_zw||: {rho_text}", fontsize=8)
        axis.legend(fontsize="small")
        axis.grid(True, which="both", alpha=0.3)
        figure.tight_layout()
        path = out / "vibration_vs_hinf.png"
        figure.savefig(path, dpi=110)
        plt.close(figure)
        written["vibration_vs_hinf"] = path
    return written
