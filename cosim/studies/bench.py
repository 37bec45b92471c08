"""Benchmark of the parking co-simulation: where a step's time goes.

The details: ``docs/performance.md``, "What the bench measures".
"""

import contextlib
import ctypes
import os
import statistics
import time
from array import array

__all__ = ["measure", "report", "measure_processes", "report_processes", "measure_memory", "report_memory"]


def _median_time(function, repeat):
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _direct_fmi_loop(fmu_paths, stop_time, step, through_c=True):
    """The parking loop with the FMU calls made by hand: the floor for FMU-based runs.

    ``through_c``: through the C helper's Stage when it is available, else ctypes.
    """
    from cosim.hosting import fmi_stage
    from cosim.hosting.components import CoreComponent
    from cosim.hosting.fmu import FmuComponent
    from cosim.models import DriverCore, TireCore
    from cosim.scenarios.runner import SCENARIOS, resolve_parameters

    scenario = SCENARIOS["parking"]
    parameters = resolve_parameters(scenario)
    plant = FmuComponent("plant", fmu_paths["plant"])
    controller = FmuComponent("controller", fmu_paths["controller"])
    tire = CoreComponent("tire", TireCore)
    driver = CoreComponent("driver", DriverCore)
    for component in (plant, controller, tire, driver):
        for name, value in parameters.get(component.name, {}).items():
            component.set(name, value)
    controller.set("v_car", 0.0)
    tire.set("v_car", 0.0)
    for component in (plant, controller, tire, driver):
        component.initialize(0.0, stop_time)
    try:
        if through_c and fmi_stage.load() is not None:
            return _direct_stage_loop(plant, controller, driver.core, tire.core, stop_time, step)
        return _direct_ctypes_loop(plant, controller, driver.core, tire.core, stop_time, step)
    finally:
        plant.terminate()
        controller.terminate()


_PLANT_OUTPUTS = ("theta_1", "omega_1", "theta_2", "tau_s")
_PLANT_INPUTS = ("tau_h", "tau_l", "tau_a_ref")


def _direct_stage_loop(plant, controller, d, t_core, stop_time, step):
    # values: the plant's 4 outputs, the controller's tau_a_ref, tau_h, tau_l
    values = array("d", bytes(8 * 7))
    advance_p = plant.c_stage(values, _PLANT_INPUTS, [5, 6, 4], _PLANT_OUTPUTS, 0).advance
    advance_c = controller.c_stage(values, ["tau_s"], [3], ["tau_a_ref"], 4).advance
    plant.output_reader(_PLANT_OUTPUTS, values, 0)()
    n = round(stop_time / step)
    start = time.perf_counter()
    for i in range(n):
        t = i * step
        d.theta_1 = values[0]
        d.omega_1 = values[1]
        d.step(t, step)
        values[5] = d.tau_h
        t_core.theta_2 = values[2]
        t_core.step(t, step)
        values[6] = t_core.tau_l
        if advance_c(t, step) or advance_p(t, step):
            raise RuntimeError(f"an FMU call failed at t = {t}")
    return time.perf_counter() - start


def _direct_ctypes_loop(plant, controller, d, t_core, stop_time, step):
    p_vars, c_vars = plant.variables, controller.variables
    p_out = (ctypes.c_uint * 4)(*[p_vars[n].value_reference for n in _PLANT_OUTPUTS])
    p_in = (ctypes.c_uint * 3)(*[p_vars[n].value_reference for n in _PLANT_INPUTS])
    c_in = (ctypes.c_uint * 1)(c_vars["tau_s"].value_reference)
    c_out = (ctypes.c_uint * 1)(c_vars["tau_a_ref"].value_reference)
    p_values = (ctypes.c_double * 4)()
    p_inputs = (ctypes.c_double * 3)()
    c_value = (ctypes.c_double * 1)()
    # The master's calling convention (see FmuComponent): PyDLL functions, ready ctypes arguments.
    p_c, c_c = plant._handle, controller._handle
    get_p, set_p, step_p = (plant._hot[name] for name in ("fmi2GetReal", "fmi2SetReal", "fmi2DoStep"))
    get_c, set_c, step_c = (controller._hot[name] for name in ("fmi2GetReal", "fmi2SetReal", "fmi2DoStep"))
    one, three, four = ctypes.c_size_t(1), ctypes.c_size_t(3), ctypes.c_size_t(4)
    c_double = ctypes.c_double
    h = c_double(step)
    n = round(stop_time / step)
    start = time.perf_counter()
    get_p(p_c, p_out, four, p_values)
    for i in range(n):
        t = i * step
        d.theta_1 = p_values[0]
        d.omega_1 = p_values[1]
        d.step(t, step)
        t_core.theta_2 = p_values[2]
        t_core.step(t, step)
        c_value[0] = p_values[3]
        now = c_double(t)
        set_c(c_c, c_in, one, c_value)
        step_c(c_c, now, h, 1)
        get_c(c_c, c_out, one, c_value)
        p_inputs[0] = d.tau_h
        p_inputs[1] = t_core.tau_l
        p_inputs[2] = c_value[0]
        set_p(p_c, p_in, three, p_inputs)
        step_p(p_c, now, h, 1)
        get_p(p_c, p_out, four, p_values)
    return time.perf_counter() - start


def _core_steps_only(stop_time, step):
    """Just the tire and driver core steps of the loop, to subtract from the direct FMI loop."""
    from cosim.models import DriverCore, TireCore
    from cosim.scenarios.runner import SCENARIOS, resolve_parameters

    parameters = resolve_parameters(SCENARIOS["parking"])
    tire, driver = TireCore(**parameters["tire"]), DriverCore(**parameters["driver"])
    tire.initialize(0.0)
    driver.initialize(0.0)
    n = round(stop_time / step)
    start = time.perf_counter()
    for i in range(n):
        t = i * step
        driver.theta_1 = 0.1
        driver.omega_1 = 0.0
        driver.step(t, step)
        tire.theta_2 = 0.1
        tire.step(t, step)
    return time.perf_counter() - start


def measure(repeat=5, stop_time=4.0, step=1e-4, libcosim=True):
    """Run every measurement; return a dict of medians (s) and derived figures."""
    from cosim.building.pythonfmu import ensure_fmus
    from cosim.scenarios.monolithic import simulate_monolithic
    from cosim.scenarios.runner import SCENARIOS, build_master, resolve_parameters, run_scenario

    fmu_paths = ensure_fmus()
    scenario = SCENARIOS["parking"]
    parameters = resolve_parameters(scenario)
    run_scenario("parking", stop_time=0.05, fmu_paths=fmu_paths)  # warm: extraction, imports

    results = {"stop_time": stop_time, "step": step, "steps": round(stop_time / step), "repeat": repeat}

    def timed(function):
        def run():
            start = time.perf_counter()
            function()
            return time.perf_counter() - start
        return run

    def bare_master():
        master = build_master(scenario, parameters, fmu_paths=fmu_paths)
        master.run(stop_time, step)

    from cosim.hosting import fmi_stage

    results["fmu_calls_through"] = fmi_stage.status()
    cosim = timed(lambda: run_scenario("parking", controller=4, stop_time=stop_time, step=step, fmu_paths=fmu_paths))
    measurements = {
        # The two the loop's target compares, one right after the other in each round: their
        # ratio is taken round by round, so that it holds when the machine's speed drifts.
        "cosim": cosim,
        "monolithic": timed(lambda: simulate_monolithic("parking", stop_time=stop_time, step=step)),
        "master_no_recording": timed(bare_master),
        "master_ctypes": _without(fmi_stage, "load", timed(bare_master)),
        "direct_fmi": lambda: _direct_fmi_loop(fmu_paths, stop_time, step),
        "direct_fmi_ctypes": lambda: _direct_fmi_loop(fmu_paths, stop_time, step, through_c=False),
        "core_steps_tire_driver": lambda: _core_steps_only(stop_time, step),
    }
    measurements.update(_native_measurements(fmu_paths, stop_time, step, timed))
    # Round robin, so that a machine that speeds up or slows down during the
    # benchmark shifts every figure alike and leaves their ratios alone.
    times = {name: [] for name in measurements}
    for _ in range(repeat):
        for name, function in measurements.items():
            times[name].append(function())
    results.update({name: statistics.median(values) for name, values in times.items()})
    results["cosim_x_monolithic"] = paired_ratio(times["cosim"], times["monolithic"])
    results["libcosim"] = None
    if libcosim:
        results["libcosim"] = _libcosim_time(fmu_paths, stop_time, step, max(1, repeat // 2))
    return results


def paired_ratio(first, second):
    """The median of ``first[i] / second[i]``: times taken in pairs, round by round, compared
    pair by pair, so that the ratio holds when the machine's speed drifts between rounds."""
    return statistics.median(a / b for a, b in zip(first, second, strict=True))


def _without(module, name, function):
    """``function`` made to run with ``module.name`` returning None (a C library unavailable, as
    without a compiler), then put back."""
    def run():
        with contextlib.ExitStack() as stack:
            stack.callback(setattr, module, name, getattr(module, name))
            setattr(module, name, lambda *args: None)
            return function()
    return run


def _native_measurements(fmu_paths, stop_time, step, timed):
    """The native FMUs' co-simulation, the pythonfmu one of the same four components, the plain-C loop.

    The co-simulations are timed over ``Master.run`` (initialisation, the
    steps, recording and the divergence watch of the parking scenario), the
    FMUs loaded beforehand, as a run of many steps amortises the loading.
    """
    from cosim.building.native import ensure_native_fmus
    from cosim.hosting import native_loop
    from cosim.scenarios.plain import run_plain
    from cosim.scenarios.runner import (
        DEFAULT_RECORD,
        DIVERGENCE_LIMIT,
        SCENARIOS,
        TABLE_IV,
        build_master,
        resolve_parameters,
    )

    every = ("plant", "controller", "tire", "driver")
    native_paths = ensure_native_fmus()
    scenario = SCENARIOS["parking"]
    parameters = resolve_parameters(scenario, TABLE_IV[4])

    def co_simulation(paths):
        def run():
            master = build_master(scenario, parameters, fmus=every, fmu_paths=paths)
            start = time.perf_counter()
            master.run(stop_time, step, record=DEFAULT_RECORD, limits={"plant.tau_s": DIVERGENCE_LIMIT})
            return time.perf_counter() - start
        return run

    co_simulation(native_paths)()  # warm: build, extraction, the C loop's library
    run_plain("parking", controller=4, stop_time=0.01, step=step)
    return {
        "native_cosim": co_simulation(native_paths),
        "native_cosim_python_loop": _without(native_loop, "native_loop", co_simulation(native_paths)),
        "pythonfmu_cosim": co_simulation(fmu_paths),
        "plain_c": timed(lambda: run_plain("parking", controller=4, stop_time=stop_time, step=step)),
    }


def _libcosim_time(fmu_paths, stop_time, step, repeat):
    try:
        from cosim import ssp
    except ImportError:
        return None
    run = getattr(ssp, "run_ssp_with_libcosim", None)
    export = getattr(ssp, "export_ssp", None)
    if run is None or export is None:
        return None
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory(prefix="eps_bench_") as folder:
        path = Path(folder) / "parking.ssp"
        try:
            export(path, scenario="parking", controller=4)
            return _median_time(lambda: run(path, step=step, stop_time=stop_time, record=["plant.tau_s"]), repeat)
        except Exception as error:  # a missing libcosimpy is a gap in the report, not a crash
            return f"unavailable: {type(error).__name__}: {error}"


def report(results):
    """The benchmark figures as text."""
    steps = results["steps"]
    simulated = results["stop_time"]

    def line(label, seconds, note=""):
        if seconds is None:
            return f"  {label:<34} not measured{note}"
        if isinstance(seconds, str):
            return f"  {label:<34} {seconds}"
        return (f"  {label:<34} {seconds:8.3f} s  {1e6 * seconds / steps:7.2f} us/step  "
                f"real-time factor {simulated / seconds:5.2f}{note}")

    cosim, bare, direct = results["cosim"], results["master_no_recording"], results["direct_fmi"]
    mono, cores = results["monolithic"], results["core_steps_tire_driver"]
    ratio = results["cosim_x_monolithic"]
    lines = [f"parking, controller 4: {simulated:g} s simulated, {steps} steps of {results['step']:g} s; "
             f"medians of {results['repeat']} runs; FMU calls through {results['fmu_calls_through']}",
             line("co-simulation (eps-cosim run)", cosim),
             line("master, nothing recorded", bare),
             line("  the same, FMU calls via ctypes", results["master_ctypes"]),
             line("direct FMI calls, hand loop", direct),
             line("  the same, via ctypes", results["direct_fmi_ctypes"]),
             line("monolithic loop of the cores", mono),
             line("libcosim on the exported SSP", results["libcosim"]),
             "",
             "all four components as FMUs (Master.run, recording as the scenario does):",
             line("native FMUs (C), master's C loop", results["native_cosim"]),
             line("  the same, master's Python loop", results["native_cosim_python_loop"]),
             line("pythonfmu FMUs", results["pythonfmu_cosim"]),
             line("plain C loop, no FMI", results["plain_c"])]
    lines += ["", "per step:",
              f"  FMU calls (2 FMUs, set/step/get)   {1e6 * (direct - cores) / steps:7.2f} us",
              f"  tire + driver core steps           {1e6 * cores / steps:7.2f} us",
              f"  master bookkeeping                 {1e6 * (bare - direct) / steps:7.2f} us",
              f"  recording, tracing, metrics, files {1e6 * (cosim - bare) / steps:7.2f} us",
              "", f"targets (the loop against the monolithic loop: the median of the {results['repeat']} "
              "rounds' ratios):",
              f"  wall time <= 1 s for 4 s simulated  {'met' if cosim <= simulated / 4 else 'NOT met'} "
              f"({cosim:.3f} s)",
              f"  <= 2x the monolithic loop           {'met' if ratio <= 2 else 'NOT met'} ({ratio:.2f}x)"]
    native, pythonfmu, plain = results["native_cosim"], results["pythonfmu_cosim"], results["plain_c"]
    lines += [f"  native >= 10x faster than pythonfmu  {'met' if 10 * native <= pythonfmu else 'NOT met'} "
              f"({pythonfmu / native:.1f}x)",
              f"  native within 5x of the plain C loop {'met' if native <= 5 * plain else 'NOT met'} "
              f"({native / plain:.2f}x)"]
    libcosim = results["libcosim"]
    if isinstance(libcosim, float):
        lines.append(f"  >= 2x faster than libcosim          {'met' if 2 * cosim <= libcosim else 'NOT met'} "
                     f"({libcosim / cosim:.2f}x)")
    return "\n".join(lines)


# ---------------------------------------------------------------- sweeps, as whole processes

#: The analysis sweep the process pair compares: 20 cars of controller 4.
SWEEP_ARGS = ("--controller", "4", "--spread", "plant.J1=10%", "--spread", "plant.C2=20%", "--seed", "0")

_PLAIN_LOOP = """
from cosim.control.analysis import analyze
from cosim.base.paper import TABLE_IV
from cosim.studies.sweep import SweepSpec, generate_samples
spec = SweepSpec.create(TABLE_IV[4], {{"plant.J1": 0.1, "plant.C2": 0.2}}, samples={cars}, seed=0)
for row in generate_samples(spec):
    analyze(spec.sections, kv=spec.kv, plant={{"J1": float(row[0]), "C2": float(row[1])}})
"""


#: A timed process that takes longer than this is killed (and the benchmark fails).
PROCESS_TIMEOUT_S = 1800


def _process_time(argv, timeout=PROCESS_TIMEOUT_S):
    """The wall time (s) of ``python ARGV``, to its exit.

    Waited for without a timeout of the wait itself: ``subprocess`` waits with one by polling,
    its sleeps growing to 50 ms, which made the times of processes of a few tenths of a second
    come out in steps of about 50 ms. A timer kills a process that outlasts ``timeout``.
    """
    import subprocess
    import sys
    import threading

    start = time.perf_counter()
    process = subprocess.Popen([sys.executable, *argv], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    killer = threading.Timer(timeout, process.kill)
    killer.start()
    try:
        code = process.wait()
    finally:
        killer.cancel()
    elapsed = time.perf_counter() - start
    if code != 0:
        raise RuntimeError(f"{' '.join(argv[:3])}... exited with {code}"
                           + (f" (killed after {timeout:g} s)" if elapsed >= timeout else ""))
    return elapsed


#: The ``--cosim`` sweeps timed on 1 and 2 workers: (cars, simulated seconds each).  A small
#: one, whose cars are a fraction of the process, and the parking manoeuvre's own 4 s.
COSIM_SWEEPS = ((8, 1.0), (16, 4.0))


def measure_sweeps(repeat=5, cars=20, cosim_sweeps=COSIM_SWEEPS):
    """Sweeps as the user waits for them: whole processes, paired, medians (s).

    ``sweep_process``: ``eps-cosim sweep`` of ``cars`` cars (analysis only,
    its default outputs: CSV, summary, plots); ``sweep_no_plot_process``: the
    same with ``--no-plot``; ``plain_loop_process``: a Python process that
    evaluates the same cars' analysis in a loop; taken in turns ``repeat``
    times.  ``cosim``: for each ``(cars, stop time)`` of ``cosim_sweeps``, a
    ``--cosim`` sweep on 1 and 2 worker processes, taking turns
    ``min(repeat, 3)`` times (the machine's load average is reported beside
    them: a shared machine takes the second worker's core).  The ratios (``sweep_x_plain``,
    ``no_plot_x_plain``, each case's ``speedup``) are medians of the rounds' ratios.
    """
    import tempfile
    from pathlib import Path

    folder = Path(tempfile.mkdtemp(prefix="eps_bench_sweep_"))
    try:
        sweep = ["-m", "cosim", "sweep", *SWEEP_ARGS, "--samples", str(cars), "--quiet", "--fresh",
                 "--out", str(folder / "analysis")]
        commands = {"sweep_process": sweep, "sweep_no_plot_process": sweep + ["--no-plot"],
                    "plain_loop_process": ["-c", _PLAIN_LOOP.format(cars=cars)]}
        _process_time(commands["plain_loop_process"])  # warm the file cache and the FMU build check
        times = {name: [] for name in commands}
        for _ in range(repeat):
            for name, argv in commands.items():
                times[name].append(_process_time(argv))
        results = {name: statistics.median(values) for name, values in times.items()}
        results.update({"cars": cars, "repeat": repeat, "load_before": os.getloadavg()[0], "cosim": [],
                        # round by round, as the loop's
                        "sweep_x_plain": paired_ratio(times["sweep_process"], times["plain_loop_process"]),
                        "no_plot_x_plain": paired_ratio(times["sweep_no_plot_process"],
                                                        times["plain_loop_process"])})
        for n_cars, stop_time in cosim_sweeps:
            taken = {1: [], 2: []}
            for _ in range(min(repeat, 3)):
                for workers in (1, 2):
                    argv = ["-m", "cosim", "sweep", *SWEEP_ARGS, "--samples", str(n_cars), "--cosim",
                            "--stop-time", f"{stop_time:g}", "--workers", str(workers), "--quiet", "--fresh",
                            "--out", str(folder / f"cosim{workers}")]
                    taken[workers].append(_process_time(argv))
            results["cosim"].append({"cars": n_cars, "stop_time": stop_time, "runs": len(taken[1]),
                                     "workers_1": statistics.median(taken[1]),
                                     "workers_2": statistics.median(taken[2]),
                                     "speedup": paired_ratio(taken[1], taken[2])})
        results["load_after"] = os.getloadavg()[0]
        return results
    finally:
        import shutil

        shutil.rmtree(folder, ignore_errors=True)


def report_sweeps(results):
    """The sweep figures of :func:`measure_sweeps` as text, with their targets."""
    ratio, bare = results["sweep_x_plain"], results["no_plot_x_plain"]
    lines = [
        f"sweeps as whole processes ({results['cars']} cars, analysis only; medians of {results['repeat']} "
        "runs taking turns, ratios the median of the rounds'):",
        f"  eps-cosim sweep (CSV, summary, plots) {results['sweep_process']:8.3f} s",
        f"  eps-cosim sweep --no-plot          {results['sweep_no_plot_process']:8.3f} s",
        f"  plain loop over the same cars      {results['plain_loop_process']:8.3f} s",
        f"--cosim sweeps on 1 and 2 workers (load average {results['load_before']:.1f} before, "
        f"{results['load_after']:.1f} after; {os.cpu_count()} cores):"]
    for case in results["cosim"]:
        lines.append(f"  {case['cars']} cars of {case['stop_time']:g} s: 1 worker {case['workers_1']:.3f} s, "
                     f"2 workers {case['workers_2']:.3f} s ({case['speedup']:.2f}x; "
                     f"medians of {case['runs']})")
    lines += ["targets:",
              f"  sweep <= 1.5x the plain loop        {'met' if ratio <= 1.5 else 'NOT met'} ({ratio:.2f}x; "
              f"{bare:.2f}x with --no-plot)"]
    for case in results["cosim"]:
        speedup = case["speedup"]
        lines.append(f"  a second worker speeds --cosim up   {'met' if speedup > 1.0 else 'NOT met'} "
                     f"({speedup:.2f}x, {case['cars']} cars of {case['stop_time']:g} s)")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- whole processes


def _process(argv, cwd, env=None):
    """``(wall time s, peak resident memory MB)`` of a child process running ``argv``.

    The peak comes from GNU time (``/usr/bin/time -f %M``) when it is there: Linux counts in a
    child's ``ru_maxrss`` the memory of the process it was forked from (this one, with its
    in-process measurements) until it calls exec.  Without GNU time the peak is None.
    """
    import subprocess
    import tempfile

    gnu_time = "/usr/bin/time" if os.access("/usr/bin/time", os.X_OK) else None
    with tempfile.NamedTemporaryFile(prefix="eps_bench_", suffix=".rss", dir=cwd, delete=False) as handle:
        report = handle.name
    command = [gnu_time, "-f", "%M", "-o", report] + list(argv) if gnu_time else list(argv)
    try:
        start = time.perf_counter()
        done = subprocess.run(command, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              env=None if env is None else {**os.environ, **env})
        elapsed = time.perf_counter() - start
        if done.returncode != 0:
            error = done.stderr.decode(errors="replace").strip()
            raise RuntimeError(f"{' '.join(argv[1:])} exited with {done.returncode}: {error[-500:]}")
        peak = None
        if gnu_time:
            lines = [line for line in open(report).read().split() if line.isdigit()]
            peak = int(lines[-1]) / 1024.0 if lines else None  # KiB
        return elapsed, peak
    finally:
        os.unlink(report)


def _median(values):
    values = [value for value in values if value is not None]
    return statistics.median(values) if values else None


def _process_commands(stop_time, folder):
    import sys

    run = [sys.executable, "-m", "cosim", "run", "parking", "--controller", "4", "--quiet"]
    if stop_time != 4.0:
        run += ["--stop-time", repr(stop_time)]
    return {
        "run": run + ["--out", os.path.join(folder, "run")],
        "run_figure_here": run + ["--out", os.path.join(folder, "run_figure_here")],
        "run_no_plot": run + ["--no-plot", "--out", os.path.join(folder, "run_no_plot")],
        "monolithic": [sys.executable, "-c", "from cosim.scenarios.monolithic import simulate_monolithic; "
                       f"simulate_monolithic('parking', stop_time={stop_time!r})"],
    }


def measure_processes(repeat=5, stop_time=4.0):
    """Whole processes, taking turns (A B C A B C ...): medians of wall time and peak memory.

    Returns ``{name: {"wall_s", "peak_mb"}}`` for ``run`` (``eps-cosim run
    parking --controller 4``, default outputs: CSV, plot, summary),
    ``run_no_plot`` and ``monolithic`` (a process running the monolithic
    loop of the cores alone), and the ratios to ``monolithic`` (the median of the rounds' ratios).
    """
    import tempfile

    from cosim.building.pythonfmu import ensure_fmus

    ensure_fmus()  # built before the first measurement, not inside it
    with tempfile.TemporaryDirectory(prefix="eps_bench_") as folder:
        commands = _process_commands(stop_time, folder)
        _process(commands["run"], folder)  # warm: the FMU cache, the C helper, the page cache
        times = {name: [] for name in commands}
        memory = {name: [] for name in commands}
        for _ in range(repeat):
            for name, argv in commands.items():
                # run_figure_here: the figure drawn by the run's own process, not by a child
                env = {"EPS_COSIM_FIGURE_PROCESS": "0" if name == "run_figure_here" else "1"}
                elapsed, peak = _process(argv, folder, env)
                times[name].append(elapsed)
                memory[name].append(peak)
    found = {name: {"wall_s": statistics.median(times[name]), "peak_mb": _median(memory[name])}
             for name in commands}
    for name in ("run", "run_figure_here", "run_no_plot"):  # round by round, as the loop's
        found[name]["x_monolithic"] = paired_ratio(times[name], times["monolithic"])
    found.update(stop_time=stop_time, repeat=repeat)
    return found


def report_processes(found):
    """The whole-process figures as text."""
    lines = [f"whole processes, parking {found['stop_time']:g} s, controller 4; medians of {found['repeat']}, "
             "taking turns, ratios the median of the rounds':"]
    labels = {"run": "eps-cosim run (CSV, plot, summary)",
              "run_figure_here": "  the same, figure drawn in-process",
              "run_no_plot": "eps-cosim run --no-plot", "monolithic": "monolithic loop alone"}
    for name, label in labels.items():
        figure = found[name]
        ratio = f"  {figure['x_monolithic']:5.2f}x the monolithic process" if "x_monolithic" in figure else ""
        peak = "   n/a" if figure["peak_mb"] is None else f"{figure['peak_mb']:6.1f}"
        lines.append(f"  {label:<36} {figure['wall_s']:7.3f} s  {peak} MB{ratio}")
    ratio = found["run"]["x_monolithic"]
    lines.append(f"  target: eps-cosim run <= 2x the monolithic process  {'met' if ratio <= 2.0 else 'NOT met'} "
                 f"({ratio:.2f}x; {found['run_no_plot']['x_monolithic']:.2f}x without the plot)")
    return "\n".join(lines)


def measure_memory(long_stop_time=400.0, short_stop_time=4.0, output_interval=0.01):
    """Peak memory of ``eps-cosim run parking`` for a long and a short run, recording every ``output_interval``.

    Once each (the long one takes a minute or so); also the long run with
    every step recorded, whose rows only go to the file.
    """
    import sys
    import tempfile

    from cosim.building.pythonfmu import ensure_fmus

    ensure_fmus()
    found = {"output_interval": output_interval}
    with tempfile.TemporaryDirectory(prefix="eps_bench_") as folder:
        base = [sys.executable, "-m", "cosim", "run", "parking", "--controller", "4", "--quiet"]
        for name, extra in (("short", ["--stop-time", repr(short_stop_time), "--output-interval",
                                       repr(output_interval)]),
                            ("long", ["--stop-time", repr(long_stop_time), "--output-interval",
                                      repr(output_interval)]),
                            ("long_every_step", ["--stop-time", repr(long_stop_time / 10), "--no-plot"])):
            elapsed, peak = _process(base + extra + ["--out", os.path.join(folder, name)], folder)
            found[name] = {"stop_time": float(extra[1]), "wall_s": elapsed, "peak_mb": peak}
    if found["long"]["peak_mb"] is None:
        raise RuntimeError("measuring peak memory needs GNU time (/usr/bin/time)")
    found["long_x_short"] = found["long"]["peak_mb"] / found["short"]["peak_mb"]
    return found


def report_memory(found):
    """The memory figures as text."""
    short, long, every = found["short"], found["long"], found["long_every_step"]
    ratio = found["long_x_short"]
    return "\n".join([
        f"peak memory, recording every {found['output_interval']:g} s:",
        f"  --stop-time {short['stop_time']:g}   {short['peak_mb']:6.1f} MB  ({short['wall_s']:.1f} s)",
        f"  --stop-time {long['stop_time']:g} {long['peak_mb']:6.1f} MB  ({long['wall_s']:.1f} s)",
        f"  target: <= 1.2x  {'met' if ratio <= 1.2 else 'NOT met'} ({ratio:.2f}x)",
        f"  --stop-time {every['stop_time']:g}, every step recorded (to the file only): {every['peak_mb']:.1f} MB"])
