"""The EPS loop as co-simulated: a sampled-data system, and its step limit.

The map mirrors the components step for step; the details: ``docs/analysis.md``, "The loop as
co-simulated".
"""

import functools
import math
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from cosim.control.analysis import check_sections, default_kv, default_sections, plant_parameters
from cosim.models import CONTROLLER, DRIVER, TIRE
from cosim.models.tire import MODE_AUTO, MODE_DRIVE, MODE_PARK

__all__ = [
    "ALGORITHMS",
    "MAX_PERIOD",
    "STEP_RANGE",
    "LoopSettings",
    "loop_settings",
    "sample_counts",
    "spectral_radius",
    "spectral_radius_batch",
    "is_stable",
    "max_step",
    "max_step_batch",
    "StepAnalysis",
    "analyze_step",
    "loop_of_run",
    "step_warnings",
    "step_limits",
    "step_limit_statement",
    "default_step_limit_statement",
    "plant_map",
    "analysed_step",
]

ALGORITHMS = ("gauss-seidel", "jacobi")

#: Largest period (in communication steps) of the sample-count pattern; ``h/Ts``
#: is rounded to the nearest fraction with at most this denominator.
MAX_PERIOD = 40

#: The range of communication steps :func:`max_step` searches, as multiples of Ts
#: at the bottom (a master stepping at an eighth of the ECU's sample time is
#: not a case) and in seconds at the top.
STEP_RANGE = (1.0 / 8.0, 0.1)

#: Grid points per decade of the scan in :func:`max_step`, and bisection steps.
SCAN_PER_DECADE = 24
BISECTIONS = 30


@dataclass(frozen=True)
class LoopSettings:
    """The non-plant constants of the sampled loop.

    Attributes
    ----------
    ts : float
        Controller sample time (s).
    kp, kd : float
        Driver PD gains.
    tire_slopes : tuple of float
        Load slopes ``d tau_l / d theta_2`` to check (N.m/rad): parking, the
        elastic and the sliding branch ``(K_tire_park, 0)``; driving,
        ``(K_tire_drive,)``.
    """

    ts: float
    kp: float
    kd: float
    tire_slopes: tuple


def loop_settings(controller=None, driver=None, tire=None, v_car=0.0):
    """:class:`LoopSettings` from the declared defaults with overrides.

    Parameters
    ----------
    controller, driver, tire : dict, optional
        ``{name: value}`` overrides (``Ts``; ``Kp``, ``Kd``; ``mode``,
        ``K_tire_park``, ``K_tire_drive``, ``v_park_max``).
    v_car : float
        Vehicle speed (m/s); decides the tire law in automatic mode.
    """
    ctrl = {**CONTROLLER.defaults(), **(controller or {})}
    drv = {**DRIVER.defaults(), **(driver or {})}
    tir = {**TIRE.defaults(), **(tire or {})}
    ts = float(ctrl["Ts"])
    if not math.isfinite(ts) or ts <= 0.0:
        raise ValueError(f"controller.Ts {ts!r} must be a finite number > 0 (s)")
    mode = int(tir["mode"])
    parking = mode == MODE_PARK or (mode == MODE_AUTO and abs(float(v_car)) < float(tir["v_park_max"]))
    slopes = (float(tir["K_tire_park"]), 0.0) if parking else (float(tir["K_tire_drive"]),)
    if mode not in (MODE_AUTO, MODE_PARK, MODE_DRIVE):
        raise ValueError(f"tire.mode {mode!r} must be 0, 1 or 2")
    return LoopSettings(ts=ts, kp=float(drv["Kp"]), kd=float(drv["Kd"]), tire_slopes=slopes)


def analysed_step(h, ts, max_period=MAX_PERIOD):
    """``(h', p, q)``: the step actually analysed, ``h' = p Ts / q``, nearest to ``h``."""
    r = Fraction(h / ts).limit_denominator(max_period)
    if r == 0:
        raise ValueError(f"communication step {h!r} s is below Ts/{max_period} = {ts / max_period:g} s: "
                         "too many steps per controller sample for this analysis")
    return ts * r.numerator / r.denominator, r.numerator, r.denominator


def sample_counts(h, ts, max_period=MAX_PERIOD):
    """Samples the controller takes in each step of one period of the pattern.

    The controller takes the samples ``k Ts`` in ``[t, t + h)`` (with the
    tolerance ``1e-6 Ts`` of :class:`cosim.models.controller.ControllerCore`);
    with ``h/Ts = p/q`` the counts repeat every ``q`` steps and add up to ``p``.

    Returns
    -------
    list of int
        ``q`` counts, the first step's first.
    """
    _, p, q = analysed_step(h, ts, max_period)
    # samples taken by the end of step j: floor((j+1) p/q - 1e-6) + 1
    taken = [math.floor((j + 1) * p / q - 1e-6) + 1 for j in range(q)]
    return [taken[0]] + [taken[j] - taken[j - 1] for j in range(1, q)]


def _as_batch(plant, poles, zeros, kv):
    """Plant parameters as arrays (m,), cascades (m, n), kv (m,)."""
    poles = np.atleast_2d(np.asarray(poles, dtype=float))
    zeros = np.atleast_2d(np.asarray(zeros, dtype=float))
    m = max(poles.shape[0], max(np.size(np.asarray(v)) for v in plant.values()), np.size(kv))
    if poles.shape[0] == 1 and m > 1:
        poles = np.repeat(poles, m, axis=0)
        zeros = np.repeat(zeros, m, axis=0)
    pp = {name: np.broadcast_to(np.asarray(value, dtype=float), (m,)) for name, value in plant.items()}
    return pp, poles, zeros, np.broadcast_to(np.asarray(kv, dtype=float), (m,))


def plant_map(plant, h, ts):
    """``(Phi, Gamma)`` of the plant over the step analysed for ``h`` (see :func:`analysed_step`).

    ``plant``: ``{name: array (m,)}``; for :func:`spectral_radius_batch`'s ``plant_map``.
    """
    return _plant_map({k: np.atleast_1d(np.asarray(v, dtype=float)) for k, v in plant.items()},
                      analysed_step(h, ts)[0])


def _expm(a):
    """The matrix exponential of each matrix of ``a`` (m, n, n), by scaling and squaring.

    ``a / 2**s`` has a 1-norm of at most 1/2, where the Taylor series to
    degree 18 is exact in double precision (its remainder is below 2e-23
    relative); the result is squared ``s`` times.  scipy.linalg.expm (Pade
    approximants, also scaled and squared) gives the same to rounding (a test
    compares them); this one needs numpy only.
    """
    a = np.asarray(a, dtype=float)
    norm = float(np.max(np.abs(a).sum(axis=-2))) if a.size else 0.0
    if not math.isfinite(norm):
        raise ValueError("the plant matrix is not finite")
    squarings = math.ceil(math.log2(norm / 0.5)) if norm > 0.5 else 0
    x = a / 2.0 ** squarings
    eye = np.broadcast_to(np.eye(a.shape[-1]), a.shape)
    result = eye
    for k in range(18, 0, -1):  # Horner: I + x/1 (I + x/2 (I + ... (I + x/18)))
        result = eye + (x @ result) / k
    for _ in range(squarings):
        result = result @ result
    return result


def _plant_map(pp, h):
    """``Phi`` (m, 5, 5) and ``Gamma`` (m, 5, 3) of the plant and motor lag over ``h``."""
    j1, c1, j2, c2, k, wm = (pp[n] for n in ("J1", "C1", "J2", "C2", "K", "omega_m"))
    m = j1.shape[0]
    a = np.zeros((m, 8, 8))
    # x = theta_1, omega_1, theta_2, omega_2, tau_a; u = tau_h, tau_a_ref, tau_l
    a[:, 0, 1] = 1.0
    a[:, 1, 0] = -k / j1
    a[:, 1, 1] = -c1 / j1
    a[:, 1, 2] = k / j1
    a[:, 1, 5] = 1.0 / j1
    a[:, 2, 3] = 1.0
    a[:, 3, 0] = k / j2
    a[:, 3, 2] = -k / j2
    a[:, 3, 3] = -c2 / j2
    a[:, 3, 4] = 1.0 / j2
    a[:, 3, 7] = -1.0 / j2
    a[:, 4, 4] = -wm
    a[:, 4, 6] = wm
    e = _expm(a * h)
    return e[:, :5, :5], e[:, :5, 5:]


def _sample_map(poles, zeros, ts):
    """One controller sample as ``[mem'; u] = S [mem; u]`` and ``y = CD [mem; u]``.

    The same transposed direct form II as the core: per section
    ``out = b0 v + mem``, ``mem' = b1 v - a1 out``, ``v`` the previous
    section's output (the first section's is the map output ``u``).
    """
    m, n = poles.shape
    cz = 2.0 / (ts * zeros)
    cp = 2.0 / (ts * poles)
    a0 = 1.0 + cp
    b0, b1, a1 = (1.0 + cz) / a0, (1.0 - cz) / a0, (1.0 - cp) / a0
    s = np.zeros((m, n + 1, n + 1))
    s[:, n, n] = 1.0
    v = np.zeros((m, n + 1))
    v[:, n] = 1.0
    for i in range(n):
        unit = np.zeros(n + 1)
        unit[i] = 1.0
        out = b0[:, i:i + 1] * v + unit
        s[:, i, :] = (b1[:, i:i + 1] - a1[:, i:i + 1] * b0[:, i:i + 1]) * v - a1[:, i:i + 1] * unit
        v = out
    return s, v


def _step_maps(pp, poles, zeros, kv, h, settings, slope, algorithm, counts, plant_map=None):
    """The one-step map ``T`` (m, d, d) for each distinct sample count in ``counts``."""
    m, n = poles.shape
    phi, gam = _plant_map(pp, h) if plant_map is None else plant_map
    s, cd = _sample_map(poles, zeros, settings.ts)
    jacobi = algorithm == "jacobi"
    d = 5 + n + 1 + (2 if jacobi else 0)
    iy = 5 + n
    # z -> [mem; u], u = K_v tau_s = K_v K (theta_1 - theta_2)
    pick = np.zeros((m, n + 1, d))
    for i in range(n):
        pick[:, i, 5 + i] = 1.0
    gain = kv * pp["K"]
    pick[:, n, 0] = gain
    pick[:, n, 2] = -gain
    driver = np.zeros(d)
    driver[0], driver[1] = -settings.kp, -settings.kd
    tire = np.zeros(d)
    tire[2] = slope
    maps = {}
    for count in sorted(set(counts)):
        t = np.zeros((m, d, d))
        if count == 0:
            t[:, 5:iy + 1, 5:iy + 1] = np.eye(n + 1)
            y_row = np.zeros((m, d))
            y_row[:, iy] = 1.0
        else:
            power = np.linalg.matrix_power(s, count - 1)
            y_row = np.einsum("mi,mij,mjk->mk", cd, power, pick)
            mem_rows = np.einsum("mij,mjk,mkl->mil", s[:, :n, :], power, pick)
            t[:, 5:5 + n, :] = mem_rows
            t[:, iy, :] = y_row
        if jacobi:
            t[:, :5, :5] = phi
            t[:, :5, 5 + n] += gam[:, :, 1]
            t[:, :5, d - 2] += gam[:, :, 0]
            t[:, :5, d - 1] += gam[:, :, 2]
            t[:, d - 2, :] = driver
            t[:, d - 1, :] = tire
        else:
            t[:, :5, :] = (gam[:, :, 0:1] * driver[None, None, :] + gam[:, :, 2:3] * tire[None, None, :]
                           + gam[:, :, 1:2] * y_row[:, None, :])
            t[:, :5, :5] += phi
        maps[count] = t
    return maps


def spectral_radius_batch(h, plant, poles, zeros, kv, settings, algorithm="gauss-seidel", plant_map=None):
    """Spectral radius of the co-simulated loop's step map for many loops at once.

    Parameters
    ----------
    h : float
        Communication step (s).
    plant : dict
        ``{name: float or array (m,)}`` for ``J1, C1, J2, C2, K, omega_m``.
    poles, zeros : array (m, n) or (n,)
        Cascades (rad/s).
    kv : float or array (m,)
        Torque-map slope.
    settings : LoopSettings
    algorithm : {"gauss-seidel", "jacobi"}
    plant_map : (ndarray, ndarray), optional
        ``Phi`` (m, 5, 5) and ``Gamma`` (m, 5, 3) of :func:`plant_map` at the
        analysed step, when the caller has them (they depend on the plant only).

    Returns
    -------
    ndarray (m,)
        The radius per step (the ``q``-th root of the radius over a period of
        ``q`` steps); for parking the larger of the two tire branches.
    """
    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm {algorithm!r} is not one of {', '.join(ALGORITHMS)}")
    h = float(h)
    if not math.isfinite(h) or h <= 0.0:
        raise ValueError(f"communication step {h!r} must be a finite number > 0 (s)")
    pp, poles, zeros, kv = _as_batch(plant, poles, zeros, kv)
    h = analysed_step(h, settings.ts)[0]
    counts = sample_counts(h, settings.ts)
    worst = None
    for slope in settings.tire_slopes:
        maps = _step_maps(pp, poles, zeros, kv, h, settings, slope, algorithm, counts, plant_map)
        total = maps[counts[0]]
        for count in counts[1:]:
            total = maps[count] @ total
        with np.errstate(all="ignore"):
            eig = np.linalg.eigvals(total)
        radius = np.max(np.abs(eig), axis=-1) ** (1.0 / len(counts))
        radius = np.where(np.isfinite(radius), radius, np.inf)
        worst = radius if worst is None else np.maximum(worst, radius)
    return worst


def spectral_radius(h, sections=None, kv=None, plant=None, settings=None, algorithm="gauss-seidel"):
    """Spectral radius of one loop's step map at communication step ``h`` (s); < 1 is stable.

    ``sections``, ``kv``, ``plant`` as for :func:`cosim.control.analysis.analyze`;
    ``settings`` a :class:`LoopSettings` (default: parking with the declared
    defaults).
    """
    sections = default_sections() if sections is None else check_sections(sections)
    kv = default_kv() if kv is None else float(kv)
    pp = plant_parameters(plant)
    settings = settings or loop_settings()
    poles, zeros = _cascade_arrays(sections)
    return float(spectral_radius_batch(h, pp, poles, zeros, kv, settings, algorithm)[0])


def _cascade_arrays(sections):
    poles = np.array([[p for p, _ in sections]], dtype=float).reshape(1, len(sections))
    zeros = np.array([[z for _, z in sections]], dtype=float).reshape(1, len(sections))
    return poles, zeros


def is_stable(h, **kwargs):
    """True when :func:`spectral_radius` at ``h`` is below 1."""
    return spectral_radius(h, **kwargs) < 1.0


def max_step_batch(plant, poles, zeros, kv, settings, algorithm="gauss-seidel", step_range=STEP_RANGE,
                   per_decade=SCAN_PER_DECADE, bisections=BISECTIONS):
    """The step limit of many loops: the first loss of stability on a log grid, then bisection.

    Scans ``per_decade`` log-spaced steps per decade over ``step_range``
    (``(Ts/8, 0.1 s)`` by default, see :data:`STEP_RANGE`) for the
    first step at which a loop is unstable (radius >= 1), then bisects
    (in log h) between it and the grid step below it, ``bisections`` times.

    Returns
    -------
    ndarray (m,)
        The largest stable step found (s); ``step_range[1]`` where no grid step
        is unstable, ``0`` where even the smallest is.
    """
    pp, poles, zeros, kv = _as_batch(plant, poles, zeros, kv)
    m = poles.shape[0]
    lo, hi = math.log10(step_range[0] * settings.ts), math.log10(step_range[1])
    grid = np.logspace(lo, hi, int(round(per_decade * (hi - lo))) + 1)
    first = np.full(m, -1)
    todo = np.arange(m)
    for i, h in enumerate(grid):
        if todo.size == 0:
            break
        sub = {k: v[todo] for k, v in pp.items()}
        radius = spectral_radius_batch(h, sub, poles[todo], zeros[todo], kv[todo], settings, algorithm)
        unstable = ~(radius < 1.0)
        first[todo[unstable]] = i
        todo = todo[~unstable]
    result = np.full(m, float(grid[-1]))
    result[first == 0] = 0.0
    active = np.nonzero(first > 0)[0]
    if active.size:
        a = np.log(grid[first[active] - 1])
        b = np.log(grid[first[active]])
        sub = {k: v[active] for k, v in pp.items()}
        # bisect loop by loop (each has its own step), batched over loops that share nothing else
        for _ in range(bisections):
            mid = 0.5 * (a + b)
            stable = np.empty(active.size, dtype=bool)
            for j in range(active.size):
                one = {k: v[j:j + 1] for k, v in sub.items()}
                r = spectral_radius_batch(math.exp(mid[j]), one, poles[active[j]:active[j] + 1],
                                          zeros[active[j]:active[j] + 1], kv[active[j]:active[j] + 1],
                                          settings, algorithm)
                stable[j] = r[0] < 1.0
            a = np.where(stable, mid, a)
            b = np.where(stable, b, mid)
        result[active] = np.exp(a)
    return result


def max_step(sections=None, kv=None, plant=None, settings=None, algorithm="gauss-seidel", **kwargs):
    """The step limit (s) of one loop; see :func:`max_step_batch`.

    Returns
    -------
    float or None
        None when the loop is unstable even at the smallest step searched
        (``Ts/8``); ``STEP_RANGE[1]`` when stable over the whole range.
    """
    sections = default_sections() if sections is None else check_sections(sections)
    kv = default_kv() if kv is None else float(kv)
    pp = plant_parameters(plant)
    settings = settings or loop_settings()
    poles, zeros = _cascade_arrays(sections)
    value = float(max_step_batch(pp, poles, zeros, kv, settings, algorithm, **kwargs)[0])
    return None if value == 0.0 else value


@dataclass(frozen=True)
class StepAnalysis:
    """The co-simulated loop at one communication step.

    Attributes
    ----------
    step : float or None
    algorithm : str
    spectral_radius : float or None
    stable : bool or None
    max_step_s : float or None
        The step limit, when asked for (None also when unstable at any step).
    """

    step: float | None
    algorithm: str
    spectral_radius: float | None
    stable: bool | None
    max_step_s: float | None

    def to_dict(self):
        return {"step": self.step, "algorithm": self.algorithm, "spectral_radius": self.spectral_radius,
                "stable": self.stable, "max_step_s": self.max_step_s}


def analyze_step(step=None, sections=None, kv=None, plant=None, settings=None, algorithm="gauss-seidel",
                 want_max_step=False):
    """:class:`StepAnalysis` of one loop at ``step`` (and its step limit if ``want_max_step``)."""
    settings = settings or loop_settings()
    radius = None if step is None else spectral_radius(step, sections, kv, plant, settings, algorithm)
    limit = max_step(sections, kv, plant, settings, algorithm) if want_max_step else None
    return StepAnalysis(step=step, algorithm=algorithm, spectral_radius=radius,
                        stable=None if radius is None else bool(radius < 1.0), max_step_s=limit)


# --------------------------------------------------------------------------- a run's parameters

def loop_of_run(parameters, v_car=0.0):
    """``(sections, kv, plant, settings)`` of the linearised loop a run's parameters make.

    Parameters
    ----------
    parameters : dict
        ``{instance: {name: value}}`` as :func:`cosim.scenarios.runner.resolve_parameters` gives.
    v_car : float
        The vehicle speed (m/s): picks ``K_v`` from the controller's table, as the
        controller does, and the tire law in automatic mode.
    """
    from cosim.control.analysis import LINEAR_PLANT_PARAMETERS
    from cosim.models import ControllerCore

    controller = dict(parameters.get("controller", {}))
    v_car = float(controller.pop("v_car", v_car))
    core = ControllerCore(**controller)
    core.v_car = v_car
    core.initialize(0.0)
    sections = tuple((float(getattr(core, f"p_{i}")), float(getattr(core, f"z_{i}")))
                     for i in range(1, core.n_sections + 1))
    plant = {k: v for k, v in parameters.get("plant", {}).items() if k in LINEAR_PLANT_PARAMETERS}
    tire = dict(parameters.get("tire", {}))
    v_tire = float(tire.pop("v_car", v_car))
    settings = loop_settings(controller, parameters.get("driver"), tire, v_car=v_tire)
    return sections, float(core.K_v), plant, settings


def step_warnings(parameters, step, algorithm="gauss-seidel", v_car=0.0):
    """Warnings for a run at communication step ``step`` whose linearised loop is unstable there.

    Returns
    -------
    list of str
        Empty when the loop is stable at ``step`` (or cannot be analysed, e.g.
        no torque-map gain, which the run itself reports).
    """
    try:
        sections, kv, plant, settings = loop_of_run(parameters, v_car)
        if kv <= 0.0 or step < settings.ts / MAX_PERIOD:
            return []
        with np.errstate(over="ignore", invalid="ignore"):
            try:
                radius = spectral_radius(step, sections, kv, plant, settings, algorithm)
            except np.linalg.LinAlgError:  # a huge step overflows the step map: unstable, its radius unknown
                radius = math.nan
        if radius < 1.0:  # (a NaN radius is not < 1)
            return []
        limit = max_step(sections, kv, plant, settings, algorithm)
    except (ValueError, KeyError, ArithmeticError, np.linalg.LinAlgError):
        return []
    size = f"spectral radius {radius:.4f} >= 1" if math.isfinite(radius) else "its step map overflows"
    if limit is None:
        where = f"the linearised co-simulated loop of this compensator is unstable at every communication step ({size})"
    else:
        where = (f"the step {step:g} s exceeds the step limit {limit:.3g} s of this compensator, parameters and "
                 f"coupling ({algorithm}): the linearised co-simulated loop is unstable at this step ({size})")
    return [f"{where}; expect vibration or divergence (eps-cosim analyze --step-limit)"]


def step_limits(parameters=None, v_car=0.0):
    """``{algorithm: step limit or None}`` of the loop a run's parameters make (see :func:`loop_of_run`)."""
    sections, kv, plant, settings = loop_of_run(parameters or {}, v_car)
    return {algorithm: max_step(sections, kv, plant, settings, algorithm) for algorithm in ALGORITHMS}


def step_limit_statement(parameters=None, v_car=0.0, subject="the compensator"):
    """One sentence stating the step limits of a loop, for descriptions and summaries."""
    limits = step_limits(parameters, v_car)

    def text(value):
        return "none (unstable at every step)" if value is None else f"{value:.3g} s"

    load = "parking" if loop_of_run(parameters or {}, v_car)[3].tire_slopes[-1] == 0.0 else "driving"
    return (f"Step limit of {subject} ({load}; the largest communication step at which the linearised "
            f"co-simulated loop is stable): {text(limits['gauss-seidel'])} with Gauss-Seidel coupling, "
            f"{text(limits['jacobi'])} with Jacobi; at coarser steps the loop vibrates or diverges.")


@functools.lru_cache(maxsize=None)
def default_step_limit_statement(subject="the default compensator"):
    """:func:`step_limit_statement` of the declared defaults (parking), computed once per process."""
    return step_limit_statement(subject=subject)
