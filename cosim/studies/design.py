"""Lead-lag compensator design by optimisation (paper eqs. 29-30).

The details: ``docs/analysis.md``, "The design problem, precisely".
"""

import math
import time
from dataclasses import dataclass

import numpy as np

from cosim.control.analysis import (
    analyze,
    check_sections,
    default_kv,
    hinf_tzw_with_delay,
    linf_norm,
    loop_state_space,
    plant_parameters,
    plant_polynomials,
)
from cosim.models import CONTROLLER
from cosim.models.controller import MAX_SECTIONS

__all__ = [
    "A_WEIGHT",
    "B_WEIGHT",
    "P_MIN",
    "P_MAX",
    "HINF_MAX",
    "SEPARATION",
    "DEFAULT_MAXITER",
    "DEFAULT_POPSIZE",
    "DEFAULT_STRUCTURE",
    "parse_structure",
    "check_structure",
    "ordering_problems",
    "decode",
    "decode_batch",
    "encode",
    "cost",
    "Evaluator",
    "DesignResult",
    "design",
    "ROBUST_PARAMETERS",
    "ROBUST_SAMPLES",
    "parse_robust_spread",
    "spread_plants",
    "speed_points",
    "car_margins",
    "RobustResult",
    "robust_design",
    "verify_robust",
]

#: Cost weights of eq. 29 (paper Table III).
A_WEIGHT = 0.1
B_WEIGHT = 1.0
#: Bounds of the poles and zeros in rad/s (paper Table III).
P_MIN = 6.0
P_MAX = 1000.0
#: Safety margin of Condition 2: the design requires ||T_zw|| <= HINF_MAX.
HINF_MAX = 0.998
#: Strict ordering means at least this relative gap between ordered poles/zeros.
SEPARATION = 1e-3

#: A ``max_step = H`` design must be stable at this times H too: a margin below the edge of
#: stability, where a co-simulated run still rings.  (A margin on the spectral radius at H would
#: not do: the loop's slow modes keep it near 1 at any short step, e.g. 0.997 at 0.3 ms.)
STEP_MARGIN = 1.2
#: Default budget of the global search (generations; population per dimension).
DEFAULT_MAXITER = 100
DEFAULT_POPSIZE = 15
#: One lag and two leads, as in the paper.
DEFAULT_STRUCTURE = ("lag", "lead", "lead")


def parse_structure(text):
    """``"lag,lead,lead"`` -> ``("lag", "lead", "lead")``.

    Raises
    ------
    ValueError
        For a token other than ``lag``/``lead``, or no or more than
        :data:`cosim.models.controller.MAX_SECTIONS` sections.
    """
    tokens = tuple(t.strip().lower() for t in str(text).split(",") if t.strip())
    return check_structure(tokens)


def check_structure(structure):
    """Validate a structure (a sequence of ``"lag"``/``"lead"``) and return it as a tuple."""
    structure = tuple(structure)
    bad = [t for t in structure if t not in ("lag", "lead")]
    if bad:
        raise ValueError(f"structure: unknown section type {bad[0]!r}; use lag and lead, e.g. lag,lead,lead")
    if not 1 <= len(structure) <= MAX_SECTIONS:
        raise ValueError(f"structure: {len(structure)} sections; the controller takes 1 to {MAX_SECTIONS}")
    return structure


def ordering_problems(sections, structure, p_min=P_MIN, p_max=P_MAX, separation=0.0):
    """Every violation of the ordering constraints, as messages (empty when satisfied).

    ``p_min <= p_lag < z_lag < z_lead < p_lead <= p_max`` for every lag and
    lead; each ``<`` requires a ratio of at least ``1 + separation``.
    """
    sections = check_sections(sections)
    structure = check_structure(structure)
    if len(sections) != len(structure):
        return [f"{len(sections)} sections for a structure of {len(structure)}"]
    ratio = 1.0 + separation
    tiny = 1e-12
    found = []
    for i, ((p, z), kind) in enumerate(zip(sections, structure), 1):
        if p < p_min * (1 - tiny) or z < p_min * (1 - tiny):
            found.append(f"section {i}: below p_min = {p_min:g}")
        if p > p_max * (1 + tiny) or z > p_max * (1 + tiny):
            found.append(f"section {i}: above p_max = {p_max:g}")
        if kind == "lag" and not z >= p * ratio * (1 - tiny):
            found.append(f"section {i} (lag): needs p < z, has p = {p:g}, z = {z:g}")
        if kind == "lead" and not p >= z * ratio * (1 - tiny):
            found.append(f"section {i} (lead): needs z < p, has z = {z:g}, p = {p:g}")
    lag_zeros = [z for (p, z), kind in zip(sections, structure) if kind == "lag"]
    lead_zeros = [z for (p, z), kind in zip(sections, structure) if kind == "lead"]
    if lag_zeros and lead_zeros and not min(lead_zeros) >= max(lag_zeros) * ratio * (1 - tiny):
        found.append(f"every lag zero must be below every lead zero: "
                     f"max lag zero {max(lag_zeros):g}, min lead zero {min(lead_zeros):g}")
    return found


# --------------------------------------------------------------------------- search variables

def decode_batch(u, structure, p_min=P_MIN, p_max=P_MAX, separation=SEPARATION):
    """Map points of the unit cube, shape (m, 2n), onto ordered cascades.

    Returns
    -------
    poles, zeros : ndarray, shape (m, n)
        In the order of ``structure``; see :func:`decode`.
    """
    structure = check_structure(structure)
    u = np.clip(np.atleast_2d(np.asarray(u, dtype=float)), 0.0, 1.0)
    if u.shape[1] != 2 * len(structure):
        raise ValueError(f"{u.shape[1]} coordinates for {len(structure)} sections (need {2 * len(structure)})")
    lo, hi = math.log(p_min), math.log(p_max)
    d = math.log1p(separation)
    lags = [i for i, kind in enumerate(structure) if kind == "lag"]
    leads = [i for i, kind in enumerate(structure) if kind == "lead"]
    m, n = u.shape[0], len(structure)
    p_log = np.zeros((m, n))
    z_log = np.zeros((m, n))
    k = 0
    if lags:
        top = hi - 2 * d if leads else hi
        b_log = (lo + d) + (top - lo - d) * u[:, k]
        k += 1
        for count, i in enumerate(lags):
            p_log[:, i] = lo + (b_log - d - lo) * u[:, k]
            k += 1
            if count == 0:
                z_log[:, i] = b_log
            else:
                z_log[:, i] = (p_log[:, i] + d) + (b_log - p_log[:, i] - d) * u[:, k]
                k += 1
        floor = b_log + d
    else:
        floor = np.full(m, lo)
    for i in leads:
        z_log[:, i] = floor + (hi - d - floor) * u[:, k]
        p_log[:, i] = (z_log[:, i] + d) + (hi - z_log[:, i] - d) * u[:, k + 1]
        k += 2
    poles, zeros = np.exp(p_log), np.exp(z_log)
    for values in (poles, zeros):  # exp(log(x)) may miss a bound by an ulp
        values[np.abs(values - p_min) <= 1e-12 * p_min] = p_min
        values[np.abs(values - p_max) <= 1e-12 * p_max] = p_max
    return poles, zeros


def decode(u, structure, p_min=P_MIN, p_max=P_MAX, separation=SEPARATION):
    """Map a point of the unit cube ``[0, 1]^(2n)`` onto an ordered cascade.

    Log-frequencies are built in order: ``B``, the largest lag zero (the first
    lag's zero), then each lag pole below it and further lag zeros between
    their pole and ``B``, then each lead zero above ``B`` and its pole above
    that.  Every point of the cube gives a cascade satisfying
    :func:`ordering_problems` with ``separation``, and every ordered cascade
    is reached (:func:`encode`), up to the order of several lags among
    themselves (the first lag holds the largest lag zero), which does not
    change ``H``.

    Returns
    -------
    tuple of (p, z)
        In the order of ``structure``.
    """
    poles, zeros = decode_batch(np.asarray(u, dtype=float)[None, :], structure, p_min, p_max, separation)
    return tuple((float(p), float(z)) for p, z in zip(poles[0], zeros[0]))


def encode(sections, structure, p_min=P_MIN, p_max=P_MAX, separation=SEPARATION):
    """Inverse of :func:`decode` for a cascade that satisfies the ordering.

    Raises
    ------
    ValueError
        If there are several lags and the first has not the largest zero
        (reorder them: that leaves ``H`` unchanged).
    """
    structure = check_structure(structure)
    sections = check_sections(sections)
    lag_zeros = [z for (_, z), kind in zip(sections, structure) if kind == "lag"]
    if lag_zeros and lag_zeros[0] < max(lag_zeros):
        raise ValueError("the first lag must hold the largest lag zero; reorder the lags")
    lo, hi = math.log(p_min), math.log(p_max)
    d = math.log1p(separation)
    lags = [i for i, kind in enumerate(structure) if kind == "lag"]
    leads = [i for i, kind in enumerate(structure) if kind == "lead"]

    def frac(x, a, b):
        return 0.0 if b <= a else min(1.0, max(0.0, (x - a) / (b - a)))

    u = []
    if lags:
        top = hi - 2 * d if leads else hi
        b_log = max(math.log(sections[i][1]) for i in lags)
        u.append(frac(b_log, lo + d, top))
        b_log = (lo + d) + (top - lo - d) * u[-1]
        for n, i in enumerate(lags):
            p_log = math.log(sections[i][0])
            u.append(frac(p_log, lo, b_log - d))
            p_log = lo + (b_log - d - lo) * u[-1]
            if n > 0:
                u.append(frac(math.log(sections[i][1]), p_log + d, b_log))
        floor = b_log + d
    else:
        floor = lo
    for i in leads:
        z_log = math.log(sections[i][1])
        u.append(frac(z_log, floor, hi - d))
        z_log = floor + (hi - d - floor) * u[-1]
        u.append(frac(math.log(sections[i][0]), z_log + d, hi))
    return np.array(u)


# --------------------------------------------------------------------------- the cost

def cost(gm_db, pm_deg, a=A_WEIGHT, b=B_WEIGHT):
    """``J = a * GM_dB + b * PM_deg`` (paper eq. 29)."""
    return a * gm_db + b * pm_deg


class Evaluator:
    """Fast, vectorised evaluation of J and of the constraints for many cascades.

    The plant and motor responses ``K_v P_eq G_m`` are computed once on a fixed
    log grid (``points_per_decade`` from ``w_lo`` to ``w_hi`` rad/s); per cascade
    only the sections are multiplied in, for a whole population at once.
    Crossings are bracketed on the grid and refined by the Illinois method on
    the exact response (relative frequency error ~1e-12).  Condition 2 is
    decided exactly: the grid gives a lower bound of ``||T_zw||`` (enough to
    reject), and one Hamiltonian eigenvalue test at the level ``hinf_max``
    confirms ``||T_zw|| < hinf_max`` (no imaginary-axis eigenvalue) or not.

    Parameters
    ----------
    kv : float, optional
        Torque-map gain; default :func:`cosim.control.analysis.default_kv`.
    plant : dict, optional
        Plant parameter overrides.
    hinf_max : float
        Bound on ``||T_zw||``.
    a, b : float
        Cost weights.
    w_lo, w_hi : float
        Grid range in rad/s; it must hold every crossing (the default does for
        poles and zeros in [0.1, 1e4] rad/s).
    points_per_decade : int
    max_step : float, optional
        Also require the co-simulated loop to be stable at this communication step.
    algorithm : {"gauss-seidel", "jacobi"}
        Coupling for ``max_step``.
    loop_settings : cosim.control.sampled.LoopSettings, optional
        Driver, tire and controller sample time for ``max_step`` (default parking).
    cars : list of dict, optional
        Many loops at once (car-to-car spread, speed points): each a dict of
        plant parameter overrides and optionally ``"kv"`` and ``"loop_settings"``.
        :meth:`evaluate` then pairs each cascade with a car by index, so one
        call covers every candidate on every car.  Car 0 is the evaluator's own
        ``kv``/``plant`` when ``cars`` is not given.
    infinite_ok : bool
        Accept a loop without a gain or phase crossover (an infinite margin)
        as meeting Condition 1; its J is then infinite, which a worst case over
        cars ignores.  Off for the nominal design, whose J must be defined.
    """

    def __init__(self, kv=None, plant=None, hinf_max=HINF_MAX, a=A_WEIGHT, b=B_WEIGHT,
                 w_lo=1e-2, w_hi=1e5, points_per_decade=60, max_step=None, algorithm="gauss-seidel",
                 loop_settings=None, cars=None, infinite_ok=False):
        self.kv = default_kv() if kv is None else float(kv)
        if not math.isfinite(self.kv) or self.kv <= 0.0:
            raise ValueError(f"K_v {kv!r} must be a finite number > 0")
        self.plant = plant_parameters(plant)
        self.infinite_ok = bool(infinite_ok)
        self.hinf_max = float(hinf_max)
        self.a = float(a)
        self.b = float(b)
        n = int(round(points_per_decade * math.log10(w_hi / w_lo))) + 1
        self.w = np.logspace(math.log10(w_lo), math.log10(w_hi), n)
        self.logw = np.log(self.w)
        self.s = 1j * self.w
        # the co-simulated loop at communication step max_step must be stable too
        from cosim.control.sampled import loop_settings as default_loop_settings

        self.max_step = None if max_step is None else float(max_step)
        self.algorithm = algorithm
        self.loop_settings = loop_settings or default_loop_settings()
        if cars is None:
            cars = [{"kv": self.kv, **self.plant}]
        self.cars = [dict(car) for car in cars]
        plants = [plant_parameters({k: v for k, v in car.items() if k not in ("kv", "loop_settings")})
                  for car in self.cars]
        self.car_plants = {name: np.array([pp[name] for pp in plants]) for name in plants[0]}
        self.car_kv = np.array([float(car.get("kv", self.kv)) for car in self.cars])
        if not np.all(np.isfinite(self.car_kv) & (self.car_kv > 0.0)):
            raise ValueError("every car's K_v must be a finite number > 0")
        settings = [car.get("loop_settings") or self.loop_settings for car in self.cars]
        self._setting_groups = {}
        for i, setting in enumerate(settings):
            self._setting_groups.setdefault(setting, []).append(i)
        self._setting_of_car = np.zeros(len(self.cars), dtype=int)
        self._settings = list(self._setting_groups)
        for k, members in enumerate(self._setting_groups.values()):
            self._setting_of_car[members] = k
        polys = [plant_polynomials(pp) for pp in plants]
        self._num = np.array([g1 for g1, _, _ in polys])  # (c, 2)
        self._den = np.array([den for _, _, den in polys])  # (c, 4)
        self._plant_maps = None
        self.base = self._base(np.broadcast_to(self.w, (len(self.cars), self.w.size)),
                               np.arange(len(self.cars)))
        self.calls = 0

    def _base(self, w, car):
        """``K_v P_eq G_m`` of car ``car[i]`` at ``w[i]`` (shape (m,) or (m, k))."""
        s = 1j * w
        expand = (slice(None), None) if w.ndim == 2 else (slice(None),)
        num, den = self._num[car], self._den[car]
        top = num[:, 0][expand] * s + num[:, 1][expand]
        bottom = ((den[:, 0][expand] * s + den[:, 1][expand]) * s + den[:, 2][expand]) * s + den[:, 3][expand]
        wm = self.car_plants["omega_m"][car][expand]
        return self.car_kv[car][expand] * top / bottom * wm / (s + wm)

    def response(self, poles, zeros, w, car=None):
        """``L(jw)`` for cascades ``poles``/``zeros`` of shape (m, n) at ``w`` of shape (m,) or (m, k).

        ``car`` (m,): the car of each row (default car 0).
        """
        w = np.asarray(w, dtype=float)
        expand = w.ndim == 2
        car = np.zeros(poles.shape[0], dtype=int) if car is None else car
        resp = self._base(w, car)
        s = 1j * w
        for i in range(poles.shape[1]):
            p = poles[:, i:i + 1] if expand else poles[:, i]
            z = zeros[:, i:i + 1] if expand else zeros[:, i]
            resp = resp * (s / z + 1.0) / (s / p + 1.0)
        return resp

    def _refine(self, poles, zeros, rows, xa, xb, fa, fb, fun, iterations=30, car=None):
        """Illinois (modified regula falsi) on log-frequency brackets, vectorised."""
        p, z = poles[rows], zeros[rows]
        car = np.zeros(rows.size, dtype=int) if car is None else car[rows]
        for _ in range(iterations):
            denom = fb - fa
            ok = denom != 0.0
            xc = np.where(ok, xb - fb * (xb - xa) / np.where(ok, denom, 1.0), 0.5 * (xa + xb))
            step = np.abs(xc - xb)
            fc = fun(self.response(p, z, np.exp(xc), car))
            flip = np.signbit(fc) != np.signbit(fb)
            xa = np.where(flip, xb, xa)
            fa = np.where(flip, fb, 0.5 * fa)
            xb, fb = xc, fc
            if np.all(step < 1e-13):
                break
        return self.response(p, z, np.exp(xb), car)

    def margins(self, poles, zeros, car=None):
        """Critical margins ``(gm_db, pm_deg)`` (smallest magnitude) and ``L`` on the grid.

        Parameters
        ----------
        poles, zeros : ndarray, shape (m, n)
        car : ndarray of int, shape (m,), optional
            The car of each row (default car 0).

        Returns
        -------
        gm_db, pm_deg : ndarray, shape (m,)
            ``inf`` where there is no crossing.
        resp : ndarray, shape (m, len(w))
        """
        m = poles.shape[0]
        car = np.zeros(m, dtype=int) if car is None else np.asarray(car)
        s = self.s[None, :]
        resp = self.base[car] * ((s + zeros[:, 0:1]) / (s + poles[:, 0:1]) * (poles[:, 0:1] / zeros[:, 0:1]))
        for i in range(1, poles.shape[1]):
            resp *= (s + zeros[:, i:i + 1]) / (s + poles[:, i:i + 1]) * (poles[:, i:i + 1] / zeros[:, i:i + 1])
        logw = self.logw

        def pick(rows, values):
            best = np.full(m, np.inf)
            np.minimum.at(best, rows, np.abs(values))
            out = np.full(m, np.inf)
            hit = np.abs(values) == best[rows]
            out[rows[hit]] = values[hit]
            return out

        above = (resp.real ** 2 + resp.imag ** 2) > 1.0
        rows, cols = np.nonzero(above[:, :-1] != above[:, 1:])
        pm = np.full(m, np.inf)
        if rows.size:
            fa = np.log(np.abs(resp[rows, cols]))
            fb = np.log(np.abs(resp[rows, cols + 1]))
            v = self._refine(poles, zeros, rows, logw[cols], logw[cols + 1], fa, fb, lambda r: np.log(np.abs(r)),
                             car=car)
            pm = pick(rows, np.degrees(np.angle(v)) % 360.0 - 180.0)
        negative = np.signbit(resp.imag)
        rows, cols = np.nonzero(negative[:, :-1] != negative[:, 1:])
        gm = np.full(m, np.inf)
        if rows.size:
            ra, rb = resp[rows, cols], resp[rows, cols + 1]
            v = self._refine(poles, zeros, rows, logw[cols], logw[cols + 1], ra.imag / np.abs(ra),
                             rb.imag / np.abs(rb), lambda r: r.imag / np.abs(r), car=car)
            left = v.real < 0.0
            if np.any(left):
                gm = pick(rows[left], -20.0 * np.log10(np.abs(v[left])))
        return gm, pm, resp

    def evaluate(self, poles, zeros, car=None):
        """Cost and constraint status of many cascades.

        Parameters
        ----------
        poles, zeros : ndarray, shape (m, n)
        car : ndarray of int, shape (m,), optional
            The car each cascade is evaluated on (default car 0).

        Returns
        -------
        dict of ndarray, shape (m,)
            ``cost`` (J), ``gm_db``, ``pm_deg``, ``feasible`` (bool) and
            ``violation`` (>= 0, 0 when feasible).
        """
        poles = np.atleast_2d(np.asarray(poles, dtype=float))
        zeros = np.atleast_2d(np.asarray(zeros, dtype=float))
        m = poles.shape[0]
        car = np.zeros(m, dtype=int) if car is None else np.asarray(car)
        self.calls += m
        gm, pm, resp = self.margins(poles, zeros, car)
        finite = np.isfinite(gm) & np.isfinite(pm)
        if self.infinite_ok:
            finite = np.ones(m, dtype=bool)
        violation = np.where(finite, 0.0, 10.0)
        violation += np.where(finite & (pm <= 0.0), 1.0 - pm / 180.0, 0.0)
        violation += np.where(finite & (gm <= 0.0), 1.0 - gm / 20.0, 0.0)
        half = 0.5 * resp
        peak = np.max(np.abs(half / (1.0 + half)), axis=1)
        violation += np.where(peak >= self.hinf_max, 1.0 + (peak - self.hinf_max), 0.0)
        if self.max_step is not None:
            todo = np.nonzero(violation == 0.0)[0]
            if todo.size:
                radius = self.step_radius(poles[todo], zeros[todo], car[todo])
                violation[todo] += np.where(radius < 1.0, 0.0, 1.0 + (radius - 1.0))
        todo = np.nonzero(violation == 0.0)[0]
        if todo.size:
            rows = car[todo]
            a, b, c = _tzw_state_space_batch({k: v[rows] for k, v in self.car_plants.items()}, poles[todo],
                                             zeros[todo], self.car_kv[rows])
            unstable = np.any(np.linalg.eigvals(a).real >= 0.0, axis=1)
            violation[todo[unstable]] += 1.0
            keep = ~unstable
            if np.any(keep):
                idx, a, b, c = todo[keep], a[keep], b[keep], c[keep]
                g = self.hinf_max
                bb = b[:, :, None] * b[:, None, :] / g ** 2
                cc = c[:, :, None] * c[:, None, :]
                ham = np.block([[a, bb], [-cc, -np.transpose(a, (0, 2, 1))]])
                eig = np.linalg.eigvals(ham)
                size = np.maximum(1.0, np.max(np.abs(eig), axis=1))
                # an imaginary-axis eigenvalue: |T_zw(jw)| = hinf_max at some w, so the norm is >= it
                crossing = np.any(np.abs(eig.real) <= 1e-7 * size[:, None], axis=1)
                violation[idx[crossing]] += 1.0
        return {"cost": cost(gm, pm, self.a, self.b), "gm_db": gm, "pm_deg": pm,
                "feasible": violation == 0.0, "violation": violation}

    def step_radius(self, poles, zeros, car=None):
        """Spectral radius of the co-simulated loop at ``STEP_MARGIN * max_step`` for cascades (m, n) on cars ``car``."""
        from cosim.control.sampled import plant_map, spectral_radius_batch

        car = np.zeros(poles.shape[0], dtype=int) if car is None else np.asarray(car)
        if self._plant_maps is None:
            # the plant over the step depends on the car only: once per car
            self._plant_maps = plant_map(self.car_plants, STEP_MARGIN * self.max_step, self.loop_settings.ts)
        radius = np.empty(poles.shape[0])
        group = self._setting_of_car[car]
        for k, settings in enumerate(self._settings):
            rows = np.nonzero(group == k)[0]
            if rows.size:
                phi, gam = self._plant_maps
                radius[rows] = spectral_radius_batch(
                    STEP_MARGIN * self.max_step, {n: v[car[rows]] for n, v in self.car_plants.items()}, poles[rows],
                    zeros[rows], self.car_kv[car[rows]], settings, self.algorithm,
                    plant_map=(phi[car[rows]], gam[car[rows]]))
        return radius

    def penalised(self, poles, zeros):
        """``-J`` where feasible, else ``100 + violation`` (above any feasible value)."""
        r = self.evaluate(poles, zeros)
        return np.where(r["feasible"], -r["cost"], 100.0 + r["violation"])


def _tzw_state_space_batch(pp, poles, zeros, kv):
    """``(A, B, C)`` of T_zw = (L/2)/(1 + L/2) for many cascades, shape (m, N, N), (m, N), (m, N).

    States: the sections, the motor torque, then theta_1 - theta_2, omega_1,
    omega_2, as :func:`cosim.control.analysis.Loop.state_space`.
    """
    m, n = poles.shape
    size = n + 4
    j1, c1, j2, c2, k, wm = (np.broadcast_to(np.asarray(pp[name], dtype=float), (m,))
                             for name in ("J1", "C1", "J2", "C2", "K", "omega_m"))
    a = np.zeros((m, size, size))
    bvec = np.zeros((m, size))
    row = np.zeros((m, size))  # input of the next block as row @ x + gain * e
    gain = np.array(np.broadcast_to(np.asarray(kv, dtype=float), (m,)))
    for i in range(n):
        p, z = poles[:, i], zeros[:, i]
        a[:, i, :] = p[:, None] * row
        a[:, i, i] -= p
        bvec[:, i] = p * gain
        d = p / z
        row = d[:, None] * row
        row[:, i] += (z - p) / z
        gain = d * gain
    mot, dl, w1, w2 = n, n + 1, n + 2, n + 3
    a[:, mot, :] = wm[:, None] * row
    a[:, mot, mot] -= wm
    bvec[:, mot] = wm * gain
    a[:, dl, w1] = 1.0
    a[:, dl, w2] = -1.0
    a[:, w1, dl] = -k / j1
    a[:, w1, w1] = -c1 / j1
    a[:, w2, mot] = 1.0 / j2
    a[:, w2, dl] = k / j2
    a[:, w2, w2] = -c2 / j2
    cvec = np.zeros((m, size))
    cvec[:, dl] = -0.5 * k  # output of L/2
    a = a - bvec[:, :, None] * cvec[:, None, :]
    return a, bvec, cvec


# --------------------------------------------------------------------------- the design

@dataclass(frozen=True)
class DesignResult:
    """An optimised cascade, re-analysed independently.

    Attributes
    ----------
    sections : tuple of (p, z)
        Cascade order, as the structure.
    structure : tuple of str
    cost : float
        ``J = a GM + b PM`` from the re-analysis.
    pm_deg, gm_db, hinf_tzw : float
        From :func:`cosim.control.analysis.analyze`.
    hinf_tzw_with_hold : float
        ``||T_zw||`` with the controller's sample-and-hold as a delay of Ts/2
        (Ts, the controller's default sample time).
    condition_1, condition_2 : bool
    feasible : bool
        Both conditions, ``T_zw`` stable, ``||T_zw|| <= hinf_max``, the ordering,
        and with ``max_step`` the co-simulated loop stable at that step.
    max_step_s : float or None
        The design's own step limit (parking, coupling ``algorithm``), from
        :func:`cosim.control.sampled.max_step`; None if unstable at every step.
    step_radius : float or None
        With ``max_step``: the spectral radius of the co-simulated loop there.
    wall_time_s : float
    evaluations : int
    settings : dict
        ``kv, a, b, p_min, p_max, hinf_max, seed, maxiter, popsize``.
    """

    sections: tuple
    structure: tuple
    cost: float
    pm_deg: float
    gm_db: float
    hinf_tzw: float
    hinf_tzw_with_hold: float
    condition_1: bool
    condition_2: bool
    feasible: bool
    wall_time_s: float
    evaluations: int
    settings: dict
    max_step_s: float | None = None
    step_radius: float | None = None

    def to_dict(self):
        """JSON-ready dict."""
        return {
            "sections": [[p, z] for p, z in self.sections],
            "structure": list(self.structure),
            "pm_deg": self.pm_deg,
            "gm_db": self.gm_db,
            "hinf_tzw": self.hinf_tzw,
            "hinf_tzw_with_hold": self.hinf_tzw_with_hold,
            "cost": self.cost,
            "condition_1": self.condition_1,
            "condition_2": self.condition_2,
            "feasible": self.feasible,
            "max_step_s": self.max_step_s,
            "step_radius": self.step_radius,
            "wall_time_s": self.wall_time_s,
            "evaluations": self.evaluations,
            **self.settings,
        }


def _generations(progress):
    """A differential_evolution callback that calls ``progress.update(1)`` (a
    :func:`cosim.base.progress.bar`) each generation, or None; it returns nothing, so the search is as without it."""
    if progress is None:
        return None
    return lambda *_args, **_kwargs: progress.update(1)


def _checked_settings(structure, a, b, p_min, p_max, hinf_max, maxiter, popsize, max_step, algorithm, settings):
    """:func:`design`'s settings checked before any work; returns ``max_step`` as a float (or None)."""
    from cosim.control.sampled import ALGORITHMS, MAX_PERIOD

    for name, value in (("a", a), ("b", b)):
        if not math.isfinite(value) or value < 0.0:
            raise ValueError(f"{name} = {value!r} must be a finite number >= 0")
    if a == 0.0 and b == 0.0:
        raise ValueError("a and b are both 0: nothing to maximise")
    if not (math.isfinite(p_min) and math.isfinite(p_max) and 0.0 < p_min):
        raise ValueError(f"p_min = {p_min!r} and p_max = {p_max!r} must be finite and > 0")
    if not p_max > p_min * (1.0 + SEPARATION) ** (2 * len(structure) + 1):
        raise ValueError(f"p_max = {p_max!r} must be above p_min = {p_min!r} "
                         f"with room for {len(structure)} ordered sections")
    if not 0.0 < hinf_max <= 1.0:
        raise ValueError(f"hinf_max = {hinf_max!r} must be in (0, 1]")
    if int(maxiter) < 1 or int(popsize) < 1:
        raise ValueError("maxiter and popsize must be >= 1")
    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm {algorithm!r} is not one of {', '.join(ALGORITHMS)}")
    if max_step is None:
        return None
    max_step = float(max_step)
    if not (math.isfinite(max_step) and max_step >= settings.ts / MAX_PERIOD):
        raise ValueError(f"max_step = {max_step!r} must be a finite step >= Ts/{MAX_PERIOD} = "
                         f"{settings.ts / MAX_PERIOD:g} s")
    return max_step


def _infeasible(evaluator, best_u, structure, p_min, p_max, max_step):
    """The error of a search that found no cascade satisfying the conditions (best cost >= 100)."""
    closest = decode(best_u, structure, p_min, p_max)
    gm, pm, _ = evaluator.margins(*decode_batch(best_u[None, :], structure, p_min, p_max))
    if not (math.isfinite(gm[0]) and math.isfinite(pm[0])):
        # Conditions 1 and 2 may hold (an infinite margin is no violation), but J is not defined.
        return RuntimeError(
            f"J = a GM + b PM is not defined here: at K_v = {evaluator.kv:g} the loop L of the closest "
            f"cascade found ({closest}) has no {'phase' if not math.isfinite(gm[0]) else 'gain'} crossover, "
            "so its margin is infinite; design at a K_v where L crosses 0 dB and -180 deg "
            "(the paper's 35)")
    return RuntimeError("no cascade satisfies Conditions 1 and 2"
                        + ("" if max_step is None
                           else f" and is stable at a {max_step:g} s step (and at {STEP_MARGIN:g} times it)")
                        + " within the bounds "
                        f"(closest: {closest}); "
                        "try other bounds, another structure or a larger budget")


def _is_feasible(check, sections, structure, p_min, p_max, hinf_max, max_step, kv, plant, settings, algorithm):
    """Whether a designed cascade meets everything asked: Conditions 1 and 2, a stable ``T_zw`` within
    ``hinf_max``, a loop stable at ``max_step`` and at :data:`STEP_MARGIN` times it, and the ordering;
    and the loop's spectral radius at ``max_step`` (None without it)."""
    from cosim.control.sampled import spectral_radius

    radius = None if max_step is None else spectral_radius(max_step, sections, kv, plant, settings, algorithm)
    feasible = bool(check.condition_1 and check.condition_2 and check.tzw_stable
                    and check.hinf_tzw <= hinf_max and (radius is None or radius < 1.0)
                    and (max_step is None or spectral_radius(STEP_MARGIN * max_step, sections, kv, plant,
                                                             settings, algorithm) < 1.0)
                    and not ordering_problems(sections, structure, p_min, p_max, SEPARATION * 0.999))
    return feasible, radius


def design(kv=None, structure=DEFAULT_STRUCTURE, a=A_WEIGHT, b=B_WEIGHT, p_min=P_MIN, p_max=P_MAX,
           seed=0, hinf_max=HINF_MAX, plant=None, maxiter=DEFAULT_MAXITER, popsize=DEFAULT_POPSIZE,
           polish=True, max_step=None, algorithm="gauss-seidel", progress=None):
    """Maximise ``J = a GM_dB + b PM_deg`` under Conditions 1 and 2 and the ordering.

    Parameters
    ----------
    kv : float, optional
        Torque-map gain the design is for; default ``K_v`` at standstill (35).
    structure : sequence of {"lag", "lead"}
        Section types in cascade order.
    a, b : float
        Cost weights (paper Table III: 0.1 and 1).
    p_min, p_max : float
        Bounds of every pole and zero, rad/s (Table III: 6 and 1000).
    seed : int
        Seed of the global search; equal seeds give equal results.
    hinf_max : float
        Upper bound imposed on ``||T_zw||`` (< 1 for a safety margin).
    plant : dict, optional
        Plant parameter overrides.
    maxiter, popsize : int
        Budget of :func:`scipy.optimize.differential_evolution` (generations, and
        population per dimension).
    polish : bool
        Run the SLSQP polish after the global search.
    max_step : float, optional
        A communication (or ECU) step at which the co-simulated parking loop
        must be stable too (s).
    algorithm : {"gauss-seidel", "jacobi"}
        The coupling for ``max_step`` and for the reported ``max_step_s``.

    Returns
    -------
    DesignResult

    Raises
    ------
    ValueError
        For inconsistent settings (``p_min >= p_max``, ``hinf_max`` not in (0, 1], ...).
    RuntimeError
        If no feasible cascade is found.
    """
    from scipy.optimize import differential_evolution

    from cosim.control.sampled import loop_settings
    from cosim.control.sampled import max_step as step_limit

    start = time.perf_counter()
    structure = check_structure(structure)
    a, b, p_min, p_max, hinf_max = (float(x) for x in (a, b, p_min, p_max, hinf_max))
    settings = loop_settings()
    max_step = _checked_settings(structure, a, b, p_min, p_max, hinf_max, maxiter, popsize, max_step, algorithm,
                                 settings)
    evaluator = Evaluator(kv=kv, plant=plant, hinf_max=hinf_max, a=a, b=b,
                          w_lo=min(1e-2, p_min / 100.0), w_hi=max(1e6, p_max * 1e3), max_step=max_step,
                          algorithm=algorithm, loop_settings=settings)

    def objective(u):
        # scipy passes (dim, S) when vectorised
        poles, zeros = decode_batch(np.asarray(u).T, structure, p_min, p_max)
        return evaluator.penalised(poles, zeros)

    dim = 2 * len(structure)
    result = differential_evolution(
        objective, [(0.0, 1.0)] * dim, rng=int(seed), maxiter=int(maxiter), popsize=int(popsize), tol=1e-8,
        mutation=(0.5, 1.0), recombination=0.9, init="latinhypercube", polish=False, workers=1,
        updating="deferred", vectorized=True, callback=_generations(progress))
    best_u = np.clip(np.array(result.x), 0.0, 1.0)
    best = float(objective(best_u[:, None])[0])
    if best >= 100.0:
        raise _infeasible(evaluator, best_u, structure, p_min, p_max, max_step)
    if polish:
        best_u, best = _polish(evaluator, objective, structure, p_min, p_max, best_u, best)
    sections = decode(best_u, structure, p_min, p_max)
    check = analyze(sections, kv=evaluator.kv, plant=plant)
    feasible, radius = _is_feasible(check, sections, structure, p_min, p_max, hinf_max, max_step, evaluator.kv,
                                    plant, settings, algorithm)
    return DesignResult(
        sections=sections,
        structure=structure,
        cost=cost(check.gm_db, check.pm_deg, a, b),
        pm_deg=check.pm_deg,
        gm_db=check.gm_db,
        hinf_tzw=float(check.hinf_tzw),
        hinf_tzw_with_hold=hinf_tzw_with_delay(0.5 * CONTROLLER["Ts"].start, sections, evaluator.kv, plant)[0],
        condition_1=check.condition_1,
        condition_2=check.condition_2,
        feasible=feasible,
        wall_time_s=time.perf_counter() - start,
        evaluations=evaluator.calls,
        max_step_s=step_limit(sections, evaluator.kv, plant, settings, algorithm),
        step_radius=radius,
        settings={"max_step": max_step, "algorithm": algorithm,
                  "kv": evaluator.kv, "a": a, "b": b, "p_min": p_min, "p_max": p_max,
                  "hinf_max": hinf_max, "seed": int(seed), "maxiter": int(maxiter), "popsize": int(popsize)},
    )


def _polish(evaluator, objective, structure, p_min, p_max, u0, f0):
    """SLSQP from ``u0`` with ``||T_zw|| <= hinf_max`` as a smooth constraint; kept only if better."""
    from scipy.optimize import minimize

    cache = {}

    def analyse(u):
        key = tuple(np.asarray(u, dtype=float))
        if key not in cache:
            poles, zeros = decode_batch(np.asarray(u)[None, :], structure, p_min, p_max)
            gm, pm, _ = evaluator.margins(poles, zeros)
            sections = tuple(zip(poles[0], zeros[0]))
            a, b, c, _ = loop_state_space(evaluator.plant, sections, evaluator.kv)
            acl = a - 0.5 * np.outer(b, c)
            norm, _ = linf_norm(acl, b, 0.5 * c, rtol=1e-10)
            value = cost(gm[0], pm[0], evaluator.a, evaluator.b)
            cache[key] = (value if math.isfinite(value) else -1e3, norm)
        return cache[key]

    limit = evaluator.hinf_max * (1.0 - 1e-9)
    constraints = [{"type": "ineq", "fun": lambda u: limit - analyse(u)[1]}]
    if evaluator.max_step is not None:
        def radius(u):
            poles, zeros = decode_batch(np.asarray(u)[None, :], structure, p_min, p_max)
            return float(evaluator.step_radius(poles, zeros)[0])

        constraints.append({"type": "ineq", "fun": lambda u: (1.0 - 1e-7) - radius(u)})
    try:
        res = minimize(lambda u: -analyse(u)[0], u0, method="SLSQP", bounds=[(0.0, 1.0)] * len(u0),
                       constraints=constraints,
                       options={"maxiter": 100, "ftol": 1e-10, "eps": 1e-8})
        u1 = np.clip(res.x, 0.0, 1.0)
    except (ValueError, np.linalg.LinAlgError, ArithmeticError):
        return u0, f0
    f1 = float(objective(u1[:, None])[0])
    if f1 >= 100.0:
        # SLSQP may end a hair outside the constraint: back off towards u0 to the feasible boundary
        lo, hi = 0.0, 1.0
        for _ in range(30):
            t = 0.5 * (lo + hi)
            if float(objective((u0 + t * (u1 - u0))[:, None])[0]) < 100.0:
                lo = t
            else:
                hi = t
        u1 = u0 + lo * (u1 - u0)
        f1 = float(objective(u1[:, None])[0])
    if f1 < f0:
        return u1, f1
    return u0, f0


# --------------------------------------------------------------------------- robust design

#: Plant parameters a robust design may spread: those of the linear model.
ROBUST_PARAMETERS = ("J1", "C1", "J2", "C2", "K", "omega_m")
#: Cars sampled from the spread box by default, and the most refinement rounds.
ROBUST_SAMPLES = 200
ROBUST_ROUNDS = 12


def parse_robust_spread(text):
    """``"plant.J1=10%"`` -> ``("J1", 0.1)``.

    Raises
    ------
    ValueError
        With one line naming the problem and what would be valid.
    """
    allowed = ", ".join(f"plant.{n}" for n in ROBUST_PARAMETERS)
    target, sep, value = (part.strip() for part in str(text).partition("="))
    if not sep:
        raise ValueError(f"--spread {text!r} is not INSTANCE.NAME=PERCENT%, e.g. plant.J1=10%")
    instance, dot, name = target.partition(".")
    if not dot or instance != "plant" or name not in ROBUST_PARAMETERS:
        raise ValueError(f"--spread {text!r}: the design spreads the plant parameters of the linear model: {allowed}")
    if not value.endswith("%"):
        raise ValueError(f"--spread {text!r}: give the relative half-width in percent, e.g. {target}=10%")
    try:
        percent = float(value[:-1])
    except ValueError:
        raise ValueError(f"--spread {text!r}: {value[:-1]!r} is not a number") from None
    if not (math.isfinite(percent) and 0.0 < percent < 100.0):
        raise ValueError(f"--spread {text!r}: the half-width must be > 0% and < 100%")
    return name, percent / 100.0


def _check_spreads(spreads, plant=None):
    nominal = plant_parameters(plant)
    found = {}
    for name, fraction in spreads:
        if name not in ROBUST_PARAMETERS:
            raise ValueError(f"plant.{name} cannot be spread; the design spreads {', '.join(ROBUST_PARAMETERS)}")
        if name in found:
            raise ValueError(f"plant.{name} is spread twice")
        fraction = float(fraction)
        if not (math.isfinite(fraction) and 0.0 < fraction < 1.0):
            raise ValueError(f"spread of plant.{name} = {fraction!r} must be > 0 and < 1 (100%)")
        found[name] = fraction
    if not found:
        raise ValueError("give at least one spread, e.g. plant.J1=10%")
    # the box must stay inside the declared ranges
    for name, fraction in found.items():
        for end in (nominal[name] * (1 - fraction), nominal[name] * (1 + fraction)):
            plant_parameters({**(plant or {}), name: end})
    return nominal, found


def spread_plants(spreads, samples=ROBUST_SAMPLES, seed=0, plant=None):
    """The cars of a spread: the nominal one, the corners of the box, and ``samples`` drawn uniformly.

    Parameters
    ----------
    spreads : sequence of (name, fraction)
        Plant parameters and relative half-widths, e.g. ``[("J1", 0.1)]``.
    samples : int
    seed : int
        Seed of :func:`numpy.random.default_rng`; the draw depends only on it,
        the spreads (in order) and ``samples``.
    plant : dict, optional
        Nominal plant overrides.

    Returns
    -------
    (list of dict, list of dict, list of dict)
        Nominal (one), corners (``2^d``) and sampled cars, each a full dict of
        the linear plant parameters.
    """
    nominal, found = _check_spreads(spreads, plant)
    names = list(found)
    fractions = np.array([found[n] for n in names])
    centre = np.array([nominal[n] for n in names])

    def car(values):
        return {**nominal, **{n: float(v) for n, v in zip(names, values)}}

    corners = [car(centre * (1.0 + fractions * np.array(signs)))
               for signs in np.array(np.meshgrid(*[[-1.0, 1.0]] * len(names), indexing="ij")).reshape(len(names), -1).T]
    unit = np.random.default_rng(int(seed)).random((int(samples), len(names)))
    drawn = [car(row) for row in centre * (1.0 + fractions * (2.0 * unit - 1.0))]
    return [car(centre)], corners, drawn


def speed_points():
    """``[(v_car, K_v), ...]``: the controller's K_v table (declared defaults)."""
    defaults = CONTROLLER.defaults()
    return [(float(defaults[f"kv_speed_{i}"]), float(defaults[f"kv_gain_{i}"]))
            for i in range(1, int(defaults["kv_points"]) + 1)]


def _with_speeds(plants, speeds, kv):
    """Cars as Evaluator rows: every plant at every speed point (or at ``kv`` alone)."""
    from cosim.control.sampled import loop_settings

    if not speeds:
        return [{**pp, "kv": kv, "speed": None} for pp in plants]
    rows = []
    for pp in plants:
        for v, gain in speed_points():
            rows.append({**pp, "kv": gain, "speed": v, "loop_settings": loop_settings(v_car=v)})
    return rows


def _evaluator_cars(rows):
    return [{k: v for k, v in row.items() if k != "speed"} for row in rows]


@dataclass(frozen=True)
class RobustResult:
    """A compensator designed for every car of a spread (and every speed point).

    Attributes
    ----------
    sections, structure
    nominal : dict
        ``pm_deg, gm_db, hinf_tzw, cost`` of the nominal car (at parking K_v).
    worst : dict
        ``pm_deg`` and ``gm_db`` (the smallest over the cars), ``hinf_tzw``
        (the largest), ``cost`` (the smallest J, the objective), each with the
        car where it occurs; ``car``: the parameters of the car of the worst J.
    cars : int
        Cars checked (nominal, corners and samples, times speed points).
    active : int
        Cars the optimiser carried when it stopped (the rest only checked).
    rounds : int
        Refinement rounds (a round adds the worst violating car and re-optimises).
    all_feasible : bool
        Every car meets both conditions (with the safety margin hinf_max) and,
        with max_step, is stable at that step.
    max_step_s : float or None
        The step limit of the nominal car at parking.
    wall_time_s : float
    settings : dict
    verify : dict or None
        See :func:`verify_robust`.
    """

    sections: tuple
    structure: tuple
    nominal: dict
    worst: dict
    cars: int
    active: int
    rounds: int
    all_feasible: bool
    max_step_s: float | None
    wall_time_s: float
    settings: dict
    verify: dict | None = None

    def to_dict(self):
        return {"sections": [[p, z] for p, z in self.sections], "structure": list(self.structure),
                "nominal": self.nominal, "worst": self.worst, "cars": self.cars, "active": self.active,
                "rounds": self.rounds, "all_feasible": self.all_feasible, "max_step_s": self.max_step_s,
                "wall_time_s": self.wall_time_s, **self.settings, "verify": self.verify}


def _car_label(row):
    text = {k: v for k, v in row.items() if k in ROBUST_PARAMETERS}
    if row.get("speed") is not None:
        text["v_car"] = row["speed"]
        text["K_v"] = row["kv"]
    return text


def car_margins(sections, rows, hinf_level=1.0, max_step=None, algorithm="gauss-seidel", evaluator=None):
    """Margins and conditions of one cascade on many cars, vectorised over the cars.

    Returns
    -------
    dict of ndarray (cars,)
        ``gm_db``, ``pm_deg``, ``cost``, ``peak_tzw`` (grid peak of |T_zw|, a
        lower bound of the norm), ``ok`` (Conditions 1 and 2 at ``hinf_level``
        and, with ``max_step``, stable there) and ``violation``.
    """
    ev = evaluator or Evaluator(hinf_max=hinf_level, cars=_evaluator_cars(rows), infinite_ok=True,
                                max_step=max_step, algorithm=algorithm, w_lo=1e-2, w_hi=1e6)
    n = len(rows)
    poles = np.repeat(np.array([[p for p, _ in sections]]), n, axis=0)
    zeros = np.repeat(np.array([[z for _, z in sections]]), n, axis=0)
    car = np.arange(n)
    r = ev.evaluate(poles, zeros, car)
    _, _, resp = ev.margins(poles, zeros, car)
    half = 0.5 * resp
    return {"gm_db": r["gm_db"], "pm_deg": r["pm_deg"], "cost": r["cost"], "ok": r["feasible"],
            "violation": r["violation"], "peak_tzw": np.max(np.abs(half / (1.0 + half)), axis=1)}


def _worst_case_objective(evaluator, structure, p_min, p_max, active):
    """The robust search's objective over the cars ``active``: minus the worst J where every car is
    feasible, else 100 plus the summed violation (5 more where a J is not defined)."""
    active = np.asarray(active)

    def objective(u):
        u = np.atleast_2d(np.asarray(u).T)
        poles, zeros = decode_batch(u, structure, p_min, p_max)
        m, c = poles.shape[0], active.size
        r = evaluator.evaluate(np.repeat(poles, c, axis=0), np.repeat(zeros, c, axis=0), np.tile(active, m))
        cost_ = r["cost"].reshape(m, c)
        worst = np.min(cost_, axis=1)
        feasible = np.all(r["feasible"].reshape(m, c), axis=1) & np.isfinite(worst)
        violation = r["violation"].reshape(m, c).sum(axis=1) + np.where(np.isfinite(worst), 0.0, 5.0)
        return np.where(feasible, -worst, 100.0 + violation)
    return objective


def robust_design(spreads, samples=ROBUST_SAMPLES, seed=0, speeds=False, max_step=None, algorithm="gauss-seidel",
                  kv=None, plant=None, structure=DEFAULT_STRUCTURE, a=A_WEIGHT, b=B_WEIGHT, p_min=P_MIN,
                  p_max=P_MAX, hinf_max=HINF_MAX, maxiter=DEFAULT_MAXITER, popsize=DEFAULT_POPSIZE,
                  rounds=ROBUST_ROUNDS, carry_corners=True, progress=None):
    """Maximise the worst-case J over a spread of cars subject to both conditions on every car.

    The cars are the nominal one, the ``2^d`` corners of the parameter box and
    ``samples`` drawn uniformly in it (:func:`spread_plants`), with ``speeds``
    each at every speed point of the controller's K_v table (its own K_v; for
    ``max_step`` also its own tire law).  The optimiser carries the nominal car
    and the corners (``carry_corners``; without them it starts from the
    nominal car alone); after each optimisation every car is checked (one
    vectorised evaluation), the worst violating car is added, and the design
    is re-optimised from the last optimum, until no car violates or
    ``rounds`` rounds have passed.

    Returns
    -------
    RobustResult

    Raises
    ------
    ValueError
        For a bad spread or setting.
    RuntimeError
        If no cascade meets the conditions on the carried cars.
    """
    from scipy.optimize import differential_evolution

    from cosim.control.sampled import loop_settings
    from cosim.control.sampled import max_step as step_limit

    start = time.perf_counter()
    structure = check_structure(structure)
    kv = default_kv() if kv is None else float(kv)
    if int(samples) < 0 or int(rounds) < 1:
        raise ValueError("samples must be >= 0 and rounds >= 1")
    a, b, p_min, p_max, hinf_max = (float(x) for x in (a, b, p_min, p_max, hinf_max))
    settings = loop_settings()
    max_step = _checked_settings(structure, a, b, p_min, p_max, hinf_max, maxiter, popsize, max_step, algorithm,
                                 settings)
    nominal, corners, drawn = spread_plants(spreads, samples, seed, plant)
    rows = _with_speeds(nominal + corners + drawn, speeds, kv)
    per_plant = len(speed_points()) if speeds else 1
    # carried from the start: the nominal car at every speed point and the corners at the first
    # (parking, the largest K_v); the refinement adds any other car that violates
    carried = list(range(per_plant)) + ([per_plant * (1 + i) for i in range(len(corners))] if carry_corners else [])
    evaluator = Evaluator(kv=kv, plant=plant, hinf_max=hinf_max, a=a, b=b, cars=_evaluator_cars(rows),
                          infinite_ok=True, max_step=max_step, algorithm=algorithm, loop_settings=settings,
                          w_lo=min(1e-2, p_min / 100.0), w_hi=max(1e6, p_max * 1e3))
    dim = 2 * len(structure)

    best_u = None
    done_rounds = 0
    for done_rounds in range(1, int(rounds) + 1):
        objective = _worst_case_objective(evaluator, structure, p_min, p_max, carried)
        result = differential_evolution(
            objective, [(0.0, 1.0)] * dim, rng=int(seed) + done_rounds, maxiter=int(maxiter), popsize=int(popsize),
            tol=1e-8, mutation=(0.5, 1.0), recombination=0.9, init="latinhypercube", polish=False, workers=1,
            updating="deferred", vectorized=True, x0=best_u,
            callback=_generations(progress))
        best_u = np.clip(np.array(result.x), 0.0, 1.0)
        if float(objective(best_u[:, None])[0]) >= 100.0:
            raise RuntimeError("no cascade meets Conditions 1 and 2"
                               + ("" if max_step is None else f" and is stable at a {max_step:g} s step (and at {STEP_MARGIN:g} times it)")
                               + f" on the {len(carried)} cars carried (nominal, corners"
                               + (", worst samples" if done_rounds > 1 else "") + "); try a smaller spread")
        sections = decode(best_u, structure, p_min, p_max)
        check = car_margins(sections, rows, evaluator=evaluator)
        bad = np.nonzero(~check["ok"])[0]
        bad = bad[~np.isin(bad, carried)]
        if bad.size == 0:
            break
        carried.append(int(bad[np.argmax(check["violation"][bad])]))
    sections = decode(best_u, structure, p_min, p_max)
    check = car_margins(sections, rows, evaluator=evaluator)
    summary = _robust_summary(sections, rows, check, a, b)
    return RobustResult(
        sections=sections, structure=structure, nominal=summary["nominal"], worst=summary["worst"],
        cars=len(rows), active=len(carried), rounds=done_rounds, all_feasible=bool(np.all(check["ok"])),
        max_step_s=step_limit(sections, kv, plant, settings, algorithm),
        wall_time_s=time.perf_counter() - start,
        settings={"spreads": {f"plant.{n}": f for n, f in spreads}, "samples": int(samples), "seed": int(seed),
                  "speeds": bool(speeds), "max_step": max_step, "algorithm": algorithm, "kv": kv, "a": a, "b": b,
                  "p_min": p_min, "p_max": p_max, "hinf_max": hinf_max, "maxiter": int(maxiter),
                  "popsize": int(popsize)})


def _robust_summary(sections, rows, check, a, b):
    """Nominal and worst-case margins, exact (:func:`cosim.control.analysis.analyze`) at the worst cars."""
    def exact(row):
        found = analyze(sections, kv=row["kv"], plant={k: row[k] for k in ROBUST_PARAMETERS})
        return {"pm_deg": found.pm_deg, "gm_db": found.gm_db, "hinf_tzw": float(found.hinf_tzw),
                "cost": cost(found.gm_db, found.pm_deg, a, b)}

    nominal = exact(rows[0])

    def pick(values, largest=False):
        values = np.where(np.isfinite(values), values, -np.inf if largest else np.inf)
        return int(np.argmax(values) if largest else np.argmin(values))

    worst = {}
    for key, index in (("cost", pick(check["cost"])), ("pm_deg", pick(check["pm_deg"])),
                       ("gm_db", pick(check["gm_db"])), ("hinf_tzw", pick(check["peak_tzw"], largest=True))):
        worst[key] = exact(rows[index])[key]
        worst[f"{key}_car"] = _car_label(rows[index])
    worst["car"] = worst["cost_car"]
    return {"nominal": nominal, "worst": worst}


def verify_robust(result, samples=None, seed=None, cosim=True):
    """A fresh sweep of unseen cars from the same spread, and the parking run of the worst car.

    Draws ``samples`` cars (default: as many as the design) with another seed
    (default: the design's + 1) and checks every one (at every speed point
    when the design was for speeds) for Condition 1, Condition 2 (``||T_zw||
    < 1``, decided exactly by the Hamiltonian test) and, with the design's
    ``max_step``, stability there; then co-simulates parking with the worst
    cars of the design, of J and of ||T_zw|| (cores, the FMUs' arithmetic).

    Returns
    -------
    dict
        ``samples``, ``seed``, ``fraction_ok``, ``failures`` (cars that miss),
        ``worst_car_parking`` (per co-simulated car: ``plant``, ``worst_of``,
        ``vibration_index``, ``diverged``, ``vibrates``) and ``passed``.
    """
    from cosim.scenarios.runner import VIBRATION_THRESHOLD, run_scenario

    s = result.settings
    samples = s["samples"] if samples is None else int(samples)
    seed = s["seed"] + 1 if seed is None else int(seed)
    spreads = [(name.split(".", 1)[1], f) for name, f in s["spreads"].items()]
    _, _, drawn = spread_plants(spreads, samples, seed)
    rows = _with_speeds(drawn, s["speeds"], s["kv"])
    check = car_margins(result.sections, rows, hinf_level=1.0, max_step=s["max_step"], algorithm=s["algorithm"])
    failures = [_car_label(rows[i]) for i in np.nonzero(~check["ok"])[0]]
    found = {"samples": samples, "seed": seed, "cars": len(rows), "fraction_ok": float(np.mean(check["ok"])),
             "failures": failures[:10]}
    if cosim:
        # the car of the worst J, and the car of the largest ||T_zw|| (vibration grows with it)
        runs = []
        for key in ("car", "hinf_tzw_car"):
            car = {k: v for k, v in result.worst[key].items() if k in ROBUST_PARAMETERS}
            if any(car == r["plant"] for r in runs):
                continue
            run = run_scenario("parking", sections=list(result.sections), params={"plant": car}, fmus=())
            runs.append({"plant": car, "worst_of": "J" if key == "car" else "||T_zw||",
                         "vibration_index": run.vibration_index, "diverged": bool(run.diverged),
                         "vibrates": bool(run.diverged or run.vibration_index is None
                                          or run.vibration_index >= VIBRATION_THRESHOLD)})
        found["worst_car_parking"] = runs
    found["passed"] = bool(not failures and (not cosim or not any(r["vibrates"] for r in found["worst_car_parking"])))
    return found
