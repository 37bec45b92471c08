"""The specification of a sweep, the sampling of its cars, and the identity of the code.

A spread of ``f`` on a parameter with nominal value ``x0`` means the uniform
distribution on ``[x0 (1 - f), x0 (1 + f)]``.  ``method="mc"`` draws
independent uniforms (``numpy.random.default_rng(seed)``); ``method="lhs"``
a Latin hypercube (:class:`scipy.stats.qmc.LatinHypercube`).  Sample ``i``
depends only on the seed, the method, the spreads and (for LHS) ``N``, so a
sweep is reproducible, whatever the cluster and the batching.
"""

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cosim.control.analysis import LINEAR_PLANT_PARAMETERS
from cosim.models import SPECS

#: Parameters that may be spread: physical properties that differ from car to car.
#: (Not the integration step, the start angles or the tire's mode switches.)
SPREADABLE = {
    "plant": ("J1", "C1", "J2", "C2", "K", "omega_m", "F_c", "omega_eps"),
    "tire": ("K_tire_park", "theta_max"),
}

#: Plant parameters that enter the linear analysis (:data:`cosim.control.analysis.LINEAR_PLANT_PARAMETERS`);
#: every other spread or fixed parameter matters only in the co-simulation.
LINEAR_PARAMETERS = tuple(LINEAR_PLANT_PARAMETERS)

#: Sampling methods: independent uniforms, or a Latin hypercube.
METHODS = ("mc", "lhs")

#: The most samples of a Latin hypercube (``method="lhs"``): its strata's permutations take 4
#: bytes per sample and parameter (40 MB each at this size), kept while the sweep runs.
MAX_LHS_SAMPLES = 10**7

#: The co-simulated scenario.
SCENARIO = "parking"

#: Per-sample results of the linear analysis (names of :meth:`cosim.control.analysis.Analysis.to_dict`).
ANALYSIS_COLUMNS = ("pm_deg", "gm_db", "hinf_tzw", "condition_1", "condition_2", "w_gc", "w_pc",
                    "w_peak_tzw", "closed_loop_stable", "tzw_stable")

#: Per-sample results of the parking co-simulation.
COSIM_COLUMNS = ("status", "diverged", "vibration_index", "vibrates", "diverged_at", "max_abs_tau_s")


_FORMAT = 1


class SweepError(ValueError):
    """A sweep is specified wrongly, or its output folder holds a different sweep."""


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


def _checked_stop_time(stop_time, cosim):
    """A sweep's co-simulation stop time checked (None: the scenario's)."""
    from cosim.master.fixed_step import step_count_problem
    from cosim.scenarios.runner import SCENARIOS

    if stop_time is not None:
        if not cosim:
            raise SweepError("a stop time applies to the co-simulation: give cosim (--cosim) too")
        stop_time = float(stop_time)
        if not (math.isfinite(stop_time) and stop_time > 0.0):
            raise SweepError(f"stop time {stop_time!r} must be a finite number > 0 (s)")
        problem = step_count_problem(stop_time, SCENARIOS[SCENARIO].step)
        if problem:
            raise SweepError(f"--stop-time {stop_time:g}: {problem} (give a smaller --stop-time)")
        if stop_time < 100 * SCENARIOS[SCENARIO].step:
            raise SweepError(f"stop time {stop_time:g} s is too short for the vibration index "
                             f"(at least {100 * SCENARIOS[SCENARIO].step:g} s)")
    return stop_time


def _fixed_parameters(params, cosim):
    """``params`` (``{instance: {name: value}}``) checked and converted: the nominal values of the sweep."""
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
    return fixed


def _spreads(spreads, fixed, cosim):
    """The spreads (``{"plant.J1": 0.1}`` or ``[("plant", "J1", 0.1)]``) checked, as ``{(instance, name): Spread}``."""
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
    return found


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
        from cosim.control.analysis import check_sections, default_kv
        from cosim.models.controller import MAX_SECTIONS
        from cosim.scenarios.runner import SCENARIOS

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
        if method == "lhs" and samples > MAX_LHS_SAMPLES:
            raise SweepError(f"samples {samples}: a Latin hypercube keeps a permutation of all its samples per "
                             f"parameter in memory, so it takes at most {MAX_LHS_SAMPLES:,}; the Monte Carlo "
                             "method (mc) draws each sample alone and takes any number")
        stop_time = _checked_stop_time(stop_time, cosim)

        fixed = _fixed_parameters(params, cosim)
        found = _spreads(spreads, fixed, cosim)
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
        from cosim.scenarios.runner import SCENARIOS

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
        from cosim import __version__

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


def generate_samples(spec, indices=None):
    """The parameter values of samples ``indices`` (default: all), ``(len(indices), len(spreads))``.

    Column ``j`` is ``spec.spreads[j]``; row ``k`` is sample ``indices[k]``.
    The values are those of the whole design drawn at once: ``method="mc"``
    is ``default_rng(seed).random((N, d))`` and ``"lhs"``
    ``qmc.LatinHypercube(d, rng=default_rng(seed)).random(N)``, bit for bit.
    They are computed for the requested samples only (see :class:`Sampler`,
    which keeps what several calls share).
    """
    return Sampler(spec)(indices)


class Sampler:
    """The values of a sweep's samples, drawn for the samples asked for.

    A Monte Carlo sample is drawn by jumping the generator ahead to its
    draws, so its cost does not grow with ``N``.  A Latin hypercube needs the
    permutation of the ``N`` strata of each parameter (O(N) work once, and 4
    bytes per sample and parameter, kept for later calls), but draws no other
    sample's offsets.
    """

    def __init__(self, spec):
        self.spec = spec
        self._strata = None

    def __call__(self, indices=None):
        spec = self.spec
        n, d = spec.samples, len(spec.spreads)
        if indices is None:
            indices = np.arange(n)
        indices = np.asarray(indices, dtype=np.int64).reshape(-1)
        if indices.size and not (0 <= indices.min() and indices.max() < n):
            raise IndexError(f"sample indices outside 0..{n - 1}")
        # scipy's LatinHypercube draws from a child it spawns of the generator it is given
        generator = _generator if spec.method == "mc" else _lhs_generator
        unit = _draws(generator, spec.seed, indices, d)  # the uniforms of these rows: draws i*d .. i*d + d - 1
        if spec.method == "lhs":
            # scipy's LatinHypercube (scrambled, no optimisation): the n x d uniforms, then a shuffle
            # of 1..n per parameter from the generator as it is after them; (stratum - uniform) / n.
            if self._strata is None:
                rng = _lhs_generator(spec.seed)
                rng.bit_generator.advance(n * d)
                self._strata = []
                for _ in range(d):
                    perm = np.arange(1, n + 1, dtype=np.int32 if n < 2**31 else np.int64)
                    rng.shuffle(perm)
                    self._strata.append(perm)
            strata = np.column_stack([perm[indices] for perm in self._strata]).astype(float)
            unit = (strata - unit) / n
        nominal = np.array([s.nominal for s in spec.spreads])
        fraction = np.array([s.fraction for s in spec.spreads])
        return nominal * (1.0 + fraction * (2.0 * unit - 1.0))


def _generator(seed):
    return np.random.default_rng(seed)


def _lhs_generator(seed):
    return np.random.default_rng(seed).spawn(1)[0]


def _draws(generator, seed, indices, d):
    """Rows ``indices`` of ``generator(seed).random((N, d))``, without drawing the other rows.

    Each double takes one 64-bit output of PCG64, so row ``i`` starts after
    ``i * d`` outputs; consecutive rows are drawn in one call.
    """
    out = np.empty((len(indices), d))
    if not len(indices):
        return out
    order = np.argsort(indices, kind="stable")
    sorted_rows = indices[order]
    breaks = np.flatnonzero(np.diff(sorted_rows) != 1) + 1
    for run in np.split(np.arange(len(sorted_rows)), breaks):
        first = int(sorted_rows[run[0]])
        rng = generator(seed)
        rng.bit_generator.advance(first * d)
        out[order[run]] = rng.random((len(run), d))
    return out


_FINGERPRINT = None


def code_fingerprint():
    """A short hash of the eps-cosim source files that compute a sample, read once per process.

    The client and every worker must agree on it, or a sweep would mix results
    of different code; ``sweep.json`` records it.
    """
    global _FINGERPRINT
    if _FINGERPRINT is None:
        from cosim import models as core
        from cosim.control import analysis
        from cosim.hosting import components
        from cosim.hosting import fmu as fmi
        from cosim.master import fixed_step as master
        from cosim.scenarios import metrics
        from cosim.scenarios import runner as scenarios

        digest = hashlib.sha256()
        files = [Path(m.__file__) for m in (analysis, components, master, metrics, scenarios)]
        for package in (core.__file__, fmi.__file__, __file__):  # the cores, FMU hosting, and this package
            files += sorted(Path(package).parent.glob("*.py"))
        for path in files:
            digest.update(path.name.encode())
            digest.update(path.read_bytes())
        _FINGERPRINT = digest.hexdigest()[:12]
    return _FINGERPRINT
