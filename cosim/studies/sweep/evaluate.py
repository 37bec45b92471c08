"""Evaluating cars in one process: the linear analysis, and the parking co-simulation.

Each worker process instantiates the plant and controller FMUs once and
reuses them for every co-simulation it runs (:meth:`FmuComponent.reset
<cosim.hosting.fmu.FmuComponent.reset>` between cars, so no state leaks from one car
to the next); ``benchmarks/bench_sweep_reuse.py`` measures what it saves.
"""

import hashlib
import math
import os
import tempfile
import threading
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cosim.hosting.components import ComponentError
from cosim.hosting.fmu import FmuComponent
from cosim.studies.sweep.spec import LINEAR_PARAMETERS, SCENARIO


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
        """Read the FMUs of ``instances`` from ``{instance: path}`` (e.g. :func:`cosim.building.pythonfmu.ensure_fmus`)."""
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


_STATS = {"samples": 0, "cosim_runs": 0, "fmus_instantiated": 0, "fmu_resets": 0, "fmus_materialized": 0}
_POOL = {}
_POOL_LOCK = threading.Lock()


def worker_stats():
    """Counters of this process: samples evaluated, co-simulation runs, FMUs instantiated and reset.

    Run it on every worker with ``client.run(cosim.studies.sweep.worker_stats)``.
    """
    with _POOL_LOCK:
        return {**_STATS, "pid": os.getpid(), "pooled": sum(len(v) for v in _POOL.values())}


class ReusableFmu(FmuComponent):
    """An FMU instance that a finished run resets (:meth:`FmuComponent.reset`) instead of freeing."""

    def __init__(self, name, path):
        super().__init__(name, path)
        self.broken = False
        _STATS["fmus_instantiated"] += 1

    def terminate(self):
        # Called by the master when a run ends: make the instance as new.
        if self.broken or self.freed:
            return
        try:
            if self.reset():
                _STATS["fmu_resets"] += 1
        except ComponentError:
            self.broken = True

    def close(self):
        """Free the instance for good (the library stays loaded)."""
        FmuComponent.terminate(self)


@contextmanager
def _fmu_instances(paths, reuse=True):
    """``{instance: component}`` for one run: from this process's pool, or fresh ones.

    With ``reuse`` the instances are :class:`ReusableFmu` that the master's
    final ``terminate`` resets; they go back to the pool unless broken.
    Without, they are plain :class:`~cosim.hosting.fmu.FmuComponent` that the
    master frees.
    """
    if not reuse:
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
    key = tuple(sorted((instance, str(path)) for instance, path in paths.items()))
    with _POOL_LOCK:
        free = _POOL.get(key)
        fmus = free.pop() if free else None
    if fmus is None:
        fmus = {}
        try:
            for instance, path in paths.items():
                fmus[instance] = ReusableFmu(instance, path)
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


def close_pool():
    """Free this process's pooled FMU instances (after a sweep run in the client's own process)."""
    with _POOL_LOCK:
        pooled = [fmus for free in _POOL.values() for fmus in free]
        _POOL.clear()
    for fmus in pooled:
        for fmu in fmus.values():
            fmu.close()


def _num(value):
    return None if value is None else float(value)


def _analysis_row(spec, plant):
    from cosim.control.analysis import analyze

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
    from cosim.master.signals import signals_deferred
    from cosim.scenarios.runner import (
        DIVERGENCE_LIMIT,
        SCENARIOS,
        VIBRATION_THRESHOLD,
        build_master,
        check_parameters,
        resolve_parameters,
        tau_s_metrics,
    )

    scenario = SCENARIOS[SCENARIO]
    parameters = resolve_parameters(scenario, spec.sections, params)
    check_parameters(parameters)
    stop_time = spec.effective_stop_time
    # A Ctrl-C or SIGTERM while the FMUs are set up is noted, not raised inside an FMU's Python (a
    # pythonfmu FMU then failed the car: "Fatal py exception"); the master's run takes it over for
    # its steps, and stops at once for one noted before them.
    with signals_deferred() as noted:
        with _fmu_instances(fmu_paths, reuse) as fmus:
            master = build_master(scenario, parameters, fmus=(), components=fmus)
            run = master.run(stop_time, scenario.step, limits={"plant.tau_s": DIVERGENCE_LIMIT})
    if noted or run.status == "interrupted":  # Ctrl-C or SIGTERM in this process: the sweep stops, this car untaken
        raise KeyboardInterrupt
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


def warm_up(spec):
    """Import what evaluating a car of ``spec`` imports, without loading an FMU.

    Worker processes forked afterwards inherit the modules instead of each
    importing them again (scipy's optimisers alone take about 0.3 s); the
    summary of the sweep needs them here anyway.  It analyses the nominal car.
    """
    plant = {name: value for name, value in spec.nominal().get("plant", {}).items() if name in LINEAR_PARAMETERS}
    _analysis_row(spec, plant)
    if spec.cosim:
        import fmpy.fmi2  # noqa: F401  (what FmuComponent loads an FMU with)

        from cosim.scenarios import runner as scenarios  # noqa: F401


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
        default :func:`cosim.building.pythonfmu.ensure_fmus`).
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
        from cosim.building.pythonfmu import ensure_fmus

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
