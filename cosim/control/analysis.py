"""Linear stability analysis of the EPS torque loop (paper Sec. III, Appendix).

The details: ``docs/analysis.md``, "Transfer functions and margin conventions".
"""

import math
from dataclasses import dataclass, field

import numpy as np

from cosim.models import CONTROLLER, PLANT

__all__ = [
    "LINEAR_PLANT_PARAMETERS",
    "HINF_RTOL",
    "plant_parameters",
    "default_kv",
    "default_sections",
    "check_sections",
    "plant_polynomials",
    "loop_state_space",
    "LoopTransferFunctions",
    "transfer_functions",
    "Loop",
    "Crossing",
    "Margins",
    "margins",
    "linf_norm",
    "hinf_tzw",
    "hinf_tzw_with_delay",
    "Analysis",
    "analyze",
    "bode_data",
    "plot_bode",
    "analysis_table",
]

#: Plant parameters that enter the linear model; the others (friction, RK4 step,
#: start angles) do not.
LINEAR_PLANT_PARAMETERS = ("J1", "C1", "J2", "C2", "K", "omega_m")

#: Default relative accuracy of :func:`linf_norm`.
HINF_RTOL = 1e-10


# --------------------------------------------------------------------------- inputs

def plant_parameters(plant=None):
    """The plant parameters of the linear model: declared defaults with overrides.

    Parameters
    ----------
    plant : dict, optional
        ``{name: value}`` overrides of :data:`cosim.models.PLANT` parameters, e.g.
        ``{"J1": 0.05}``.  Only :data:`LINEAR_PLANT_PARAMETERS` are accepted.

    Returns
    -------
    dict
        ``{name: float}`` for every name in :data:`LINEAR_PLANT_PARAMETERS`.

    Raises
    ------
    ValueError
        For an unknown name, a parameter that does not enter the linear model,
        a value outside its declared range, or ``C1 = C2 = 0``.
    """
    values = {name: float(PLANT.defaults()[name]) for name in LINEAR_PLANT_PARAMETERS}
    for name, value in (plant or {}).items():
        if name not in PLANT or PLANT[name].causality != "parameter":
            raise ValueError(f"plant has no parameter {name!r}; "
                             f"the linear model uses: {', '.join(LINEAR_PLANT_PARAMETERS)}")
        if name not in LINEAR_PLANT_PARAMETERS:
            raise ValueError(f"plant.{name} does not enter the linear analysis; "
                             f"it uses: {', '.join(LINEAR_PLANT_PARAMETERS)}")
        var = PLANT[name]
        value = var.convert(value)
        problem = var.range_problem(value)
        if problem:
            raise ValueError(f"plant.{problem}")
        values[name] = float(value)
    if values["C1"] + values["C2"] <= 0.0:
        raise ValueError("plant.C1 + plant.C2 must be > 0 for the linear analysis: without any damping the "
                         "free rotation of the column is an undamped pole at s = 0")
    return values


#: Poles and zeros (rad/s) and K_v the analysis accepts: far beyond any steering
#: compensator, short of where the frequency grid (corners / 100 to corners * 100)
#: and the state-space arithmetic overflow.
SECTION_RANGE = (1e-4, 1e8)
KV_RANGE = (1e-6, 1e6)


def default_kv():
    """``K_v`` at standstill (parking), the first point of the controller's K_v table."""
    return float(CONTROLLER.defaults()["kv_gain_1"])


def default_sections():
    """The controller's default cascade ``((p, z), ...)`` (paper Table IV, controller 4)."""
    defaults = CONTROLLER.defaults()
    return tuple((float(defaults[f"p_{i}"]), float(defaults[f"z_{i}"]))
                 for i in range(1, defaults["n_sections"] + 1))


def check_sections(sections):
    """Validate a cascade and return it as a tuple of ``(p, z)`` floats.

    Raises
    ------
    ValueError
        If a pole or zero is not a finite number > 0 or a section is not a pair.
    """
    found = []
    for i, section in enumerate(sections, 1):
        try:
            p, z = section
            p, z = float(p), float(z)
        except (TypeError, ValueError):
            raise ValueError(f"section {i} {section!r} is not a (pole, zero) pair of numbers") from None
        for what, value in (("pole", p), ("zero", z)):
            if not math.isfinite(value) or value <= 0.0:
                raise ValueError(f"section {i}: {what} {value!r} must be a finite number > 0 (rad/s)")
            if not SECTION_RANGE[0] <= value <= SECTION_RANGE[1]:
                raise ValueError(f"section {i}: {what} {value!r} rad/s is outside {SECTION_RANGE[0]:g} to "
                                 f"{SECTION_RANGE[1]:g} rad/s, where the analysis is numerically sound")
        found.append((p, z))
    return tuple(found)


def _check_kv(kv):
    kv = default_kv() if kv is None else float(kv)
    if not math.isfinite(kv) or kv <= 0.0:
        raise ValueError(f"K_v {kv!r} must be a finite number > 0")
    if not KV_RANGE[0] <= kv <= KV_RANGE[1]:
        raise ValueError(f"K_v {kv!r} is outside {KV_RANGE[0]:g} to {KV_RANGE[1]:g}, where the analysis is "
                         "numerically sound")
    return kv


def plant_polynomials(pp):
    """The two-mass plant's polynomials in ``s`` (coefficients, highest power first).

    Parameters
    ----------
    pp : dict
        Plant parameters ``J1, C1, J2, C2, K`` (:func:`plant_parameters`).

    Returns
    -------
    g1, g2, den : numpy.ndarray
        ``G1 = g1/den`` (``tau_a -> -tau_s``) and ``G2 = g2/den``
        (``tau_h -> tau_s``) share the denominator ``den``.
    """
    j1, c1, j2, c2, k = pp["J1"], pp["C1"], pp["J2"], pp["C2"], pp["K"]
    den = np.array([j1 * j2, j1 * c2 + j2 * c1, c1 * c2 + (j1 + j2) * k, (c1 + c2) * k])
    g1 = np.array([k * j1, k * c1])
    g2 = np.array([k * j2, k * c2])
    return g1, g2, den


# --------------------------------------------------------------------------- python-control objects

@dataclass(frozen=True)
class LoopTransferFunctions:
    """The transfer functions of the loop (paper eqs. 24-28) as :class:`control.TransferFunction`.

    Attributes
    ----------
    P_eq, G1 : control.TransferFunction
        ``tau_a -> -tau_s`` (the same function; the paper names it twice).
    G2 : control.TransferFunction
        ``tau_h -> tau_s``.
    G_m : control.TransferFunction
        Motor lag ``tau_a_ref -> tau_a``.
    H : control.TransferFunction
        Controller ``tau_s -> tau_a_ref`` with the torque map as the gain ``K_v``.
    L : control.TransferFunction
        Open loop ``P_eq H G_m``.
    T_zw : control.TransferFunction
        ``(L/2) / (1 + L/2)``.
    """

    P_eq: object
    G1: object
    G2: object
    G_m: object
    H: object
    L: object
    T_zw: object


def transfer_functions(sections=None, kv=None, plant=None):
    """Build P_eq, G1, G2, G_m, H, L and T_zw with python-control.

    Parameters
    ----------
    sections : sequence of (p, z), optional
        Lead-lag cascade in rad/s; default :func:`default_sections`.
    kv : float, optional
        Torque-map gain; default :func:`default_kv`.
    plant : dict, optional
        Plant parameter overrides, see :func:`plant_parameters`.

    Returns
    -------
    LoopTransferFunctions
    """
    import control

    pp = plant_parameters(plant)
    sections = default_sections() if sections is None else check_sections(sections)
    kv = _check_kv(kv)
    g1n, g2n, den = plant_polynomials(pp)
    g1 = control.tf(g1n, den)
    g2 = control.tf(g2n, den)
    wm = pp["omega_m"]
    gm = control.tf([wm], [1.0, wm])
    h = control.tf([kv], [1.0])
    for p, z in sections:
        h = h * control.tf([1.0 / z, 1.0], [1.0 / p, 1.0])
    loop = g1 * h * gm
    half = loop / 2
    num = np.atleast_1d(np.squeeze(half.num[0][0]))
    dnm = np.atleast_1d(np.squeeze(half.den[0][0]))
    tzw = control.tf(num, np.polyadd(dnm, num))
    return LoopTransferFunctions(P_eq=g1, G1=g1, G2=g2, G_m=gm, H=h, L=loop, T_zw=tzw)


# --------------------------------------------------------------------------- fast numeric loop

class Loop:
    """The open loop L and T_zw in plain numpy, fast enough for an optimiser.

    Frequency responses are evaluated from the factored form; a minimal
    state-space realisation (plant states ``theta_1 - theta_2, omega_1,
    omega_2``, motor torque, one state per section) serves the closed-loop poles
    and the Hamiltonian norm computation.

    Parameters
    ----------
    sections, kv, plant
        As for :func:`transfer_functions`.
    """

    def __init__(self, sections=None, kv=None, plant=None):
        self.plant = plant_parameters(plant)
        self.sections = default_sections() if sections is None else check_sections(sections)
        self.kv = _check_kv(kv)
        self._g1, self._g2, self._den = plant_polynomials(self.plant)
        self._ss = None

    # frequency responses -------------------------------------------------
    def P_eq(self, w):
        """``P_eq(jw)`` (= G1) for an array of frequencies in rad/s."""
        s = 1j * np.asarray(w, dtype=float)
        return np.polyval(self._g1, s) / np.polyval(self._den, s)

    def G1(self, w):
        """``G1(jw)``, the same as :meth:`P_eq`."""
        return self.P_eq(w)

    def G2(self, w):
        """``G2(jw)``."""
        s = 1j * np.asarray(w, dtype=float)
        return np.polyval(self._g2, s) / np.polyval(self._den, s)

    def G_m(self, w):
        """``G_m(jw)``."""
        wm = self.plant["omega_m"]
        return wm / (1j * np.asarray(w, dtype=float) + wm)

    def H(self, w):
        """``H(jw)``: K_v times the cascade."""
        s = 1j * np.asarray(w, dtype=float)
        h = np.full(s.shape, self.kv, dtype=complex)
        for p, z in self.sections:
            h *= (s / z + 1.0) / (s / p + 1.0)
        return h

    def L(self, w):
        """``L(jw) = P_eq H G_m``."""
        return self.P_eq(w) * self.H(w) * self.G_m(w)

    def T_zw(self, w):
        """``T_zw(jw) = (L/2)/(1 + L/2)``."""
        half = 0.5 * self.L(w)
        return half / (1.0 + half)

    # state space -----------------------------------------------------------
    def state_space(self):
        """Minimal realisation ``(A, B, C, D)`` of L (input tau_s error, output tau_s)."""
        if self._ss is None:
            self._ss = loop_state_space(self.plant, self.sections, self.kv)
        return self._ss

    def closed_loop(self, gain=1.0):
        """``(A, B, C)`` of ``g L / (1 + g L)`` for the loop gain scaling ``gain``.

        ``gain = 1`` is the loop with the torque map as ``K_v`` (Condition 1);
        ``gain = 0.5`` gives T_zw (Condition 2).
        """
        a, b, c, _ = self.state_space()
        return a - gain * np.outer(b, c), b, gain * c

    def closed_loop_poles(self, gain=1.0):
        """Roots of ``1 + gain * L(s) = 0``."""
        return np.linalg.eigvals(self.closed_loop(gain)[0])

    def frequency_range(self):
        """``(w_lo, w_hi)`` in rad/s that holds every crossing and resonance.

        Two decades beyond the lowest and the highest pole or zero of L,
        widened at the top until ``|L| < 1`` there.
        """
        corners = [self.plant["omega_m"]]
        for root in np.concatenate([np.roots(self._den), np.roots(self._g1)]):
            if abs(root) > 0:
                corners.append(abs(root))
        for p, z in self.sections:
            corners.extend((p, z))
        lo = min(corners) / 100.0
        hi = max(corners) * 100.0
        while abs(self.L(np.array([hi]))[0]) >= 1.0 and hi < 1e12:
            hi *= 10.0
        return lo, hi

    def grid(self, points_per_decade=200):
        """Log-spaced frequencies over :meth:`frequency_range`."""
        lo, hi = self.frequency_range()
        n = int(math.ceil(points_per_decade * math.log10(hi / lo))) + 1
        return np.logspace(math.log10(lo), math.log10(hi), n)


def _series(first, second):
    """State space of ``second(first(u))``."""
    a1, b1, c1, d1 = first
    a2, b2, c2, d2 = second
    n1, n2 = len(a1), len(a2)
    a = np.zeros((n1 + n2, n1 + n2))
    a[:n1, :n1] = a1
    a[n1:, :n1] = np.outer(b2, c1)
    a[n1:, n1:] = a2
    b = np.concatenate([b1, b2 * d1])
    c = np.concatenate([d2 * c1, c2])
    return a, b, c, d2 * d1


def loop_state_space(pp, sections, kv):
    """State space ``(A, B, C, D)`` of the open loop ``L = P_eq G_m H`` from ``tau_s`` to ``-tau_s``.

    Parameters
    ----------
    pp : dict
        Plant parameters, :data:`LINEAR_PLANT_PARAMETERS` among them.
    sections : sequence of (p, z)
        The lead-lag cascade, rad/s.
    kv : float
        The torque map's gain ``K_v``.

    Returns
    -------
    a : numpy.ndarray, (n, n)
    b, c : numpy.ndarray, (n,)
    d : float
    """
    j1, c1, j2, c2, k, wm = (pp[n] for n in LINEAR_PLANT_PARAMETERS)
    # controller: K_v, then each section (s/z + 1)/(s/p + 1) = p/z + (p/z)(z - p)/(s + p)
    system = (np.zeros((0, 0)), np.zeros(0), np.zeros(0), kv)
    for p, z in sections:
        system = _series(system, (np.array([[-p]]), np.array([p]), np.array([(z - p) / z]), p / z))
    motor = (np.array([[-wm]]), np.array([wm]), np.array([1.0]), 0.0)
    system = _series(system, motor)
    # plant from tau_a to -tau_s; states delta = theta_1 - theta_2, omega_1, omega_2
    a = np.array([[0.0, 1.0, -1.0],
                  [-k / j1, -c1 / j1, 0.0],
                  [k / j2, 0.0, -c2 / j2]])
    plant = (a, np.array([0.0, 0.0, 1.0 / j2]), np.array([-k, 0.0, 0.0]), 0.0)
    return _series(system, plant)


# --------------------------------------------------------------------------- margins

@dataclass(frozen=True)
class Crossing:
    """One crossing of the Nyquist curve of L.

    Attributes
    ----------
    w : float
        Frequency in rad/s.
    kind : {"gain", "phase"}
        ``"gain"``: ``|L| = 1``; ``"phase"``: ``L`` on the negative real axis.
    margin : float
        Phase margin in degrees (gain crossing) or gain margin in dB (phase crossing).
    """

    w: float
    kind: str
    margin: float


@dataclass(frozen=True)
class Margins:
    """Gain and phase margins of L, the critical ones and every crossing.

    Attributes
    ----------
    gm_db : float
        Critical gain margin (dB): the phase crossing of smallest ``|GM|``;
        ``inf`` when the phase never crosses -180 deg.
    pm_deg : float
        Critical phase margin (deg): the gain crossing of smallest ``|PM|``;
        ``inf`` when ``|L|`` never crosses 1.
    w_pc : float or None
        Phase-crossover frequency of ``gm_db`` (rad/s).
    w_gc : float or None
        Gain-crossover frequency of ``pm_deg`` (rad/s).
    gain_crossings, phase_crossings : tuple of Crossing
        All of them, by increasing frequency.
    """

    gm_db: float
    pm_deg: float
    w_pc: float | None
    w_gc: float | None
    gain_crossings: tuple = field(default=())
    phase_crossings: tuple = field(default=())


def _refine(fun, lo, hi):
    from scipy.optimize import brentq

    return math.exp(brentq(lambda x: fun(math.exp(x)), math.log(lo), math.log(hi), xtol=1e-13, rtol=1e-13))


def margins(sections=None, kv=None, plant=None, loop=None, points_per_decade=200):
    """All gain and phase crossings of L and the critical margins.

    The crossings are bracketed on a log grid (``points_per_decade`` over
    :meth:`Loop.frequency_range`) and refined with Brent's method to a relative
    frequency error of about 1e-13.

    Parameters
    ----------
    sections, kv, plant
        As for :func:`transfer_functions`; ignored when ``loop`` is given.
    loop : Loop, optional
        A prepared loop.
    points_per_decade : int
        Density of the bracketing grid.

    Returns
    -------
    Margins
    """
    loop = loop or Loop(sections, kv, plant)
    w = loop.grid(points_per_decade)
    resp = loop.L(w)

    def log_gain(x):
        return math.log(abs(loop.L(np.array([x]))[0]))

    def imag(x):
        return loop.L(np.array([x]))[0].imag

    gains = []
    mag = np.log(np.abs(resp))
    for i in np.nonzero(np.sign(mag[:-1]) != np.sign(mag[1:]))[0]:
        wc = _refine(log_gain, w[i], w[i + 1]) if mag[i] != 0.0 else float(w[i])
        value = loop.L(np.array([wc]))[0]
        # 180 + angle(L), wrapped into [-180, 180)
        pm = (math.degrees(math.atan2(value.imag, value.real)) % 360.0) - 180.0
        gains.append(Crossing(wc, "gain", pm))
    phases = []
    im = resp.imag
    for i in np.nonzero(np.sign(im[:-1]) != np.sign(im[1:]))[0]:
        wc = _refine(imag, w[i], w[i + 1]) if im[i] != 0.0 else float(w[i])
        value = loop.L(np.array([wc]))[0]
        if value.real < 0.0:
            phases.append(Crossing(wc, "phase", -20.0 * math.log10(abs(value.real))))
    gains = _unique(gains)
    phases = _unique(phases)
    best_gm = min(phases, key=lambda c: abs(c.margin), default=None)
    best_pm = min(gains, key=lambda c: abs(c.margin), default=None)
    return Margins(
        gm_db=best_gm.margin if best_gm else math.inf,
        pm_deg=best_pm.margin if best_pm else math.inf,
        w_pc=best_gm.w if best_gm else None,
        w_gc=best_pm.w if best_pm else None,
        gain_crossings=tuple(gains),
        phase_crossings=tuple(phases),
    )


def _unique(crossings):
    found = []
    for crossing in crossings:
        if found and abs(crossing.w - found[-1].w) <= 1e-9 * crossing.w:
            continue
        found.append(crossing)
    return found


# --------------------------------------------------------------------------- H-infinity

def _gains(a, b, c, w):
    """``|C (jwI - A)^-1 B|`` for an array of frequencies."""
    w = np.atleast_1d(np.asarray(w, dtype=float))
    n = len(a)
    mats = 1j * w[:, None, None] * np.eye(n)[None, :, :] - a[None, :, :]
    rhs = np.broadcast_to(b.astype(complex), (w.size, n))[:, :, None]
    return np.abs(np.linalg.solve(mats, rhs)[:, :, 0] @ c)


def linf_norm(a, b, c, rtol=HINF_RTOL, guesses=(), max_iter=50):
    """Peak gain ``sup_w |C (jwI - A)^-1 B|`` of a strictly proper SISO system.

    Bruinsma-Steinbuch iteration: with a lower bound ``g`` (the largest gain
    evaluated so far), the Hamiltonian ``[[A, B B^T / G^2], [-C^T C, -A^T]]``
    at ``G = (1 + 2 rtol) g`` has imaginary eigenvalues exactly at the
    frequencies where the gain equals ``G``; if there are none, the peak is
    below ``G`` and the iteration stops, otherwise the gain at the midpoints
    of the intervals between them gives a new lower bound.  Convergence is
    quadratic.

    Parameters
    ----------
    a, b, c : ndarray
        State space with ``D = 0``; ``A`` may be unstable (then the result is
        the L-infinity norm, which is what the paper tabulates for unstable loops).
    rtol : float
        Relative accuracy: the returned ``g`` satisfies
        ``g <= norm <= g * (1 + 2 rtol)``.
    guesses : sequence of float
        Frequencies (rad/s) to seed the lower bound, e.g. a grid peak.
    max_iter : int

    Returns
    -------
    norm : float
        ``inf`` if ``A`` has an eigenvalue on the imaginary axis.
    w_peak : float
        Frequency of the peak (rad/s).
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    c = np.asarray(c, dtype=float)
    poles = np.linalg.eigvals(a)
    scale = max(1.0, float(np.max(np.abs(poles))))
    if np.any(np.abs(poles.real) <= 1e-12 * scale):
        w_bad = float(np.abs(poles[np.argmin(np.abs(poles.real))].imag))
        return math.inf, w_bad
    candidates = [0.0, *guesses]
    for pole in poles:
        # the gain near a lightly damped pole peaks close to its natural frequency
        candidates.append(abs(pole))
        candidates.append(abs(pole.imag))
    candidates = np.asarray(candidates, dtype=float)
    gains = _gains(a, b, c, candidates)
    i = int(np.argmax(gains))
    best, best_w = float(gains[i]), float(candidates[i])
    if best == 0.0:
        return 0.0, 0.0
    bb = np.outer(b, b)
    cc = np.outer(c, c)
    for _ in range(max_iter):
        level = (1.0 + 2.0 * rtol) * best
        ham = np.block([[a, bb / level ** 2], [-cc, -a.T]])
        eig = np.linalg.eigvals(ham)
        size = max(1.0, float(np.max(np.abs(eig))))
        on_axis = np.sort(eig[(np.abs(eig.real) <= 1e-7 * size) & (eig.imag > 0.0)].imag)
        # w = 0 is an imaginary eigenvalue pair (+-0) when the DC gain is the level
        if on_axis.size == 0:
            return best, best_w
        edges = np.concatenate([[0.0], on_axis]) if on_axis.size % 2 else on_axis
        mids = 0.5 * (edges[:-1] + edges[1:])
        gains = _gains(a, b, c, mids)
        i = int(np.argmax(gains))
        if not gains[i] > best * (1.0 + rtol):
            return best, best_w
        best, best_w = float(gains[i]), float(mids[i])
    return best, best_w


def hinf_tzw(sections=None, kv=None, plant=None, loop=None, rtol=HINF_RTOL):
    """``||T_zw||`` (peak gain) and the frequency of the peak.

    Parameters
    ----------
    sections, kv, plant, loop
        As for :func:`margins`.
    rtol : float
        Relative accuracy, see :func:`linf_norm`.

    Returns
    -------
    (float, float)
        Norm and peak frequency in rad/s.
    """
    loop = loop or Loop(sections, kv, plant)
    w = loop.grid(50)
    guess = float(w[np.argmax(np.abs(loop.T_zw(w)))])
    a, b, c = loop.closed_loop(0.5)
    return linf_norm(a, b, c, rtol=rtol, guesses=(guess,))


def hinf_tzw_with_delay(delay, sections=None, kv=None, plant=None, loop=None):
    """Peak gain of T_zw when the loop carries a pure delay: ``L(jw) e^{-jw delay}``.

    A sampled controller with a hold behaves, below a tenth of its sample
    rate, like the continuous one followed by a delay of half a sample; this
    gives the Condition-2 margin that the ECU's sampling eats.  Computed on a
    grid of 400 points per decade with every local maximum refined (bounded
    Brent search in log w); a delay has no finite state space, so there is no
    Hamiltonian certificate here.

    Parameters
    ----------
    delay : float
        Seconds, >= 0.
    sections, kv, plant, loop
        As for :func:`margins`.

    Returns
    -------
    (float, float)
        Peak gain and its frequency (rad/s).
    """
    from scipy.optimize import minimize_scalar

    loop = loop or Loop(sections, kv, plant)
    delay = float(delay)
    if not math.isfinite(delay) or delay < 0.0:
        raise ValueError(f"delay {delay!r} must be a finite number >= 0 (s)")

    def gain(w):
        half = 0.5 * loop.L(w) * np.exp(-1j * np.asarray(w) * delay)
        return np.abs(half / (1.0 + half))

    w = loop.grid(400)
    g = gain(w)
    best, best_w = float(g.max()), float(w[np.argmax(g)])
    peaks = np.nonzero((g[1:-1] >= g[:-2]) & (g[1:-1] >= g[2:]))[0] + 1
    for i in peaks[np.argsort(g[peaks])[::-1][:8]]:
        res = minimize_scalar(lambda x: -gain(np.array([math.exp(x)]))[0], method="bounded",
                              bounds=(math.log(w[i - 1]), math.log(w[i + 1])), options={"xatol": 1e-12})
        if -res.fun > best:
            best, best_w = float(-res.fun), math.exp(res.x)
    return best, best_w


# --------------------------------------------------------------------------- the report

@dataclass(frozen=True)
class Analysis:
    """Conditions 1 and 2 for one controller.

    Attributes
    ----------
    sections : tuple of (p, z)
    kv : float
    pm_deg, gm_db : float
        Critical margins of L (see :class:`Margins`).
    w_gc, w_pc : float or None
        Gain- and phase-crossover frequencies (rad/s).
    hinf_tzw : float
        ``||T_zw||`` (peak gain), relative accuracy ``2 * HINF_RTOL``.
    w_peak_tzw : float
        Frequency of that peak (rad/s).
    closed_loop_stable : bool
        All roots of ``1 + L = 0`` in the open left half plane (independent of the margins).
    tzw_stable : bool
        All roots of ``1 + L/2 = 0`` in the open left half plane; the small-gain
        argument of Condition 2 needs it.
    condition_1 : bool
        ``gm_db > 0`` and ``pm_deg > 0``.
    condition_2 : bool
        ``hinf_tzw < 1``.
    margins : Margins
        Every crossing.
    """

    sections: tuple
    kv: float
    pm_deg: float
    gm_db: float
    w_gc: float | None
    w_pc: float | None
    hinf_tzw: float
    w_peak_tzw: float
    closed_loop_stable: bool
    tzw_stable: bool
    condition_1: bool
    condition_2: bool
    margins: Margins

    def to_dict(self):
        """JSON-ready dict; infinite margins (no crossing) become ``None``."""
        def num(x):
            return None if x is None or not math.isfinite(x) else float(x)

        return {
            "sections": [[p, z] for p, z in self.sections],
            "kv": self.kv,
            "pm_deg": num(self.pm_deg),
            "gm_db": num(self.gm_db),
            "hinf_tzw": num(self.hinf_tzw),
            "condition_1": self.condition_1,
            "condition_2": self.condition_2,
            "w_gc": num(self.w_gc),
            "w_pc": num(self.w_pc),
            "w_peak_tzw": num(self.w_peak_tzw),
            "closed_loop_stable": self.closed_loop_stable,
            "tzw_stable": self.tzw_stable,
            "gain_crossings": [{"w": c.w, "pm_deg": c.margin} for c in self.margins.gain_crossings],
            "phase_crossings": [{"w": c.w, "gm_db": c.margin} for c in self.margins.phase_crossings],
        }

    def to_pandas(self):
        """The scalar results of :meth:`to_dict` as a :class:`pandas.Series` (needs pandas).

        ``sections`` is kept as a list; the crossing lists are left out
        (they are in :attr:`margins`).
        """
        from cosim.base.extras import require

        pd = require("pandas", "results as tables")
        row = {k: v for k, v in self.to_dict().items() if k not in ("gain_crossings", "phase_crossings")}
        return pd.Series(row, dtype=object)


def analyze(sections=None, kv=None, plant=None):
    """Margins of L, ``||T_zw||`` and Conditions 1 and 2 for one cascade.

    Parameters
    ----------
    sections : sequence of (p, z), optional
        Lead-lag cascade in rad/s; default the controller's default (Table IV, 4).
        An empty sequence means ``H = K_v`` (no compensator).
    kv : float, optional
        Torque-map gain; default ``K_v`` at standstill from :data:`cosim.models.CONTROLLER`.
    plant : dict, optional
        Plant parameter overrides (:data:`LINEAR_PLANT_PARAMETERS`).

    Returns
    -------
    Analysis

    Raises
    ------
    ValueError
        For a non-positive pole, zero or K_v, or a bad plant parameter.
    """
    loop = Loop(sections, kv, plant)
    m = margins(loop=loop)
    norm, w_peak = hinf_tzw(loop=loop)
    return Analysis(
        sections=loop.sections,
        kv=loop.kv,
        pm_deg=m.pm_deg,
        gm_db=m.gm_db,
        w_gc=m.w_gc,
        w_pc=m.w_pc,
        hinf_tzw=norm,
        w_peak_tzw=w_peak,
        closed_loop_stable=bool(np.all(loop.closed_loop_poles(1.0).real < 0.0)),
        tzw_stable=bool(np.all(loop.closed_loop_poles(0.5).real < 0.0)),
        condition_1=bool(m.gm_db > 0.0 and m.pm_deg > 0.0),
        condition_2=bool(norm < 1.0),
        margins=m,
    )


# --------------------------------------------------------------------------- Bode plots

def bode_data(sections=None, kv=None, plant=None, w=None):
    """Frequency responses for Bode plots.

    Parameters
    ----------
    sections, kv, plant
        As for :func:`analyze`.
    w : array_like, optional
        Frequencies, rad/s; default a log grid a decade beyond the loop's
        corners (at least 1 to 1e4 rad/s) and the peak of ``T_zw``.

    Returns
    -------
    dict
        ``w`` (rad/s), ``L`` and ``T_zw`` (complex arrays).
    """
    loop = Loop(sections, kv, plant)
    if w is None:
        # from a decade below the lowest corner to a decade above the highest (at least 1 to 1e4 rad/s)
        lo, hi = loop.frequency_range()
        lo, hi = min(1.0, 10 ** math.floor(math.log10(lo * 10.0))), max(1e4, 10 ** math.ceil(math.log10(hi / 10.0)))
        w = np.logspace(math.log10(lo), math.log10(hi), int(500 * math.log10(hi / lo)) + 1)
        norm, w_peak = hinf_tzw(loop=loop)
        w = np.union1d(w, [w_peak])
    return {"w": w, "L": loop.L(w), "T_zw": loop.T_zw(w)}


def _phase_ticks(ax, phase):
    """Phase ticks every 45 degrees (every 90, with 45-degree minor ticks, over more than 360 degrees)."""
    from matplotlib.ticker import MultipleLocator

    span = float(np.nanmax(phase) - np.nanmin(phase)) if len(phase) else 0.0
    ax.yaxis.set_major_locator(MultipleLocator(45.0 if span <= 360.0 else 90.0))
    ax.yaxis.set_minor_locator(MultipleLocator(45.0 if span > 360.0 else 15.0))


def _save_bode(fig, axes, path):
    """Grid the axes, write ``fig`` as PNG to ``path``, close it; return the path."""
    import matplotlib.pyplot as plt

    for ax in axes:
        ax.grid(True, which="major", lw=0.5)
        ax.grid(True, which="minor", lw=0.2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_bode(directory, sections=None, kv=None, plant=None, label="custom"):
    """Write Bode plots of L and T_zw (like the paper's Figs. 15 and 16) as PNG files.

    Parameters
    ----------
    directory : str or path
        Created if missing.
    sections, kv, plant
        As for :func:`analyze`.
    label : str or int
        Names the files: ``bode_L_<label>.png`` and ``bode_Tzw_<label>.png``.

    Returns
    -------
    list of pathlib.Path
        The files written.
    """
    import pathlib

    from cosim.base.extras import require

    matplotlib = require("matplotlib", "Bode plots")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    result = analyze(sections, kv, plant)
    data = bode_data(sections, kv, plant)
    w = data["w"]
    out = pathlib.Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    name = f"controller {label}" if label != "custom" else "custom controller"
    written = []

    fig, (ax_mag, ax_ph) = plt.subplots(2, 1, sharex=True, figsize=(7, 6))
    ax_mag.semilogx(w, 20 * np.log10(np.abs(data["L"])))
    ax_mag.axhline(0.0, color="k", lw=0.6)
    ax_mag.set_ylabel("Magnitude (dB)")
    phase = np.degrees(np.unwrap(np.angle(data["L"])))
    ax_ph.semilogx(w, phase)
    ax_ph.axhline(-180.0, color="k", lw=0.6)
    for line in range(-720, 361, 360):
        if phase.min() - 10 < line - 180 < phase.max() + 10 and line != 0:
            ax_ph.axhline(line - 180.0, color="k", lw=0.3, ls=":")
    # the crossovers, labelled with their frequency and margin (legend in the empty lower left)
    if result.w_gc:
        text = f"gain crossover {result.w_gc:.4g} rad/s: PM = {result.pm_deg:.2f} deg"
        ax_mag.axvline(result.w_gc, color="C1", lw=0.9, ls="--", label=text)
        ax_ph.axvline(result.w_gc, color="C1", lw=0.9, ls="--")
        ax_ph.plot([result.w_gc], [np.interp(result.w_gc, w, phase)], "o", color="C1", ms=4)
    if result.w_pc:
        text = f"phase crossover {result.w_pc:.4g} rad/s: GM = {result.gm_db:.2f} dB"
        ax_mag.axvline(result.w_pc, color="C2", lw=0.9, ls="--", label=text)
        ax_ph.axvline(result.w_pc, color="C2", lw=0.9, ls="--")
        ax_mag.plot([result.w_pc], [20 * np.log10(np.interp(result.w_pc, w, np.abs(data["L"])))], "o",
                    color="C2", ms=4)
    if result.w_gc or result.w_pc:
        ax_mag.legend(loc="lower left", fontsize=8, framealpha=0.9)
    _phase_ticks(ax_ph, phase)
    ax_ph.set_ylabel("Phase (deg)")
    ax_ph.set_xlabel("Frequency (rad/s)")
    ax_mag.set_title(f"Bode plot of P_eq H G_m, {name}: "
                     f"GM = {result.gm_db:.2f} dB (at {result.w_pc or float('nan'):.4g} rad/s), "
                     f"PM = {result.pm_deg:.2f} deg (at {result.w_gc or float('nan'):.4g} rad/s)",
                     fontsize=8)
    written.append(_save_bode(fig, (ax_mag, ax_ph), out / f"bode_L_{label}.png"))

    fig, (ax_mag, ax_ph) = plt.subplots(2, 1, sharex=True, figsize=(7, 6))
    ax_mag.semilogx(w, 20 * np.log10(np.abs(data["T_zw"])))
    ax_mag.axhline(0.0, color="k", lw=0.6)
    ax_mag.plot([result.w_peak_tzw], [20 * np.log10(result.hinf_tzw)], "o", color="C3", ms=4,
                label=f"peak ||T_zw|| = {result.hinf_tzw:.4g} ({20 * np.log10(result.hinf_tzw):.3f} dB) "
                      f"at {result.w_peak_tzw:.4g} rad/s")
    ax_mag.axvline(result.w_peak_tzw, color="C3", lw=0.9, ls="--")
    ax_mag.legend(loc="lower left", fontsize=8, framealpha=0.9)
    ax_mag.set_ylabel("Magnitude (dB)")
    phase_tzw = np.degrees(np.unwrap(np.angle(data["T_zw"])))
    ax_ph.semilogx(w, phase_tzw)
    ax_ph.axvline(result.w_peak_tzw, color="C3", lw=0.9, ls="--")
    _phase_ticks(ax_ph, phase_tzw)
    ax_ph.set_ylabel("Phase (deg)")
    ax_ph.set_xlabel("Frequency (rad/s)")
    ax_mag.set_title(f"Bode plot of T_zw, {name}: ||T_zw|| = {result.hinf_tzw:.4g} "
                     f"at {result.w_peak_tzw:.4g} rad/s", fontsize=8)
    written.append(_save_bode(fig, (ax_mag, ax_ph), out / f"bode_Tzw_{label}.png"))
    return written


# --------------------------------------------------------------------------- tables


def analysis_table(controllers=(1, 2, 3, 4), kv=None, plant=None):
    """Conditions 1 and 2 of several controllers, one row each, as ``eps-cosim analyze`` prints them.

    Parameters
    ----------
    controllers : iterable or dict
        Table IV numbers (``1``-``4``) and/or cascades (sequences of
        ``(p, z)``, rad/s), or a dict ``{label: cascade}``.
    kv, plant
        As for :func:`analyze`.

    Returns
    -------
    pandas.DataFrame
        Indexed by ``controller`` (the Table IV number, or ``custom N`` for
        the N-th cascade given); the columns of :meth:`Analysis.to_dict`
        without the crossing lists, and ``hinf_tzw_with_hold``: ``||T_zw||``
        with the ECU's sample-and-hold as a delay of ``Ts/2``.

    Raises
    ------
    ValueError
        For an unknown controller number or a bad cascade, K_v or plant parameter.
    ImportError
        Without pandas, naming ``pip install pandas``.
    """
    from cosim.base.extras import require
    from cosim.base.paper import TABLE_IV
    from cosim.models import CONTROLLER

    pd = require("pandas", "results as tables")
    if isinstance(controllers, dict):
        items = list(controllers.items())
    else:
        items, custom = [], 0
        for entry in controllers:
            if isinstance(entry, int):
                if entry not in TABLE_IV:
                    raise ValueError(f"controller {entry!r} is not in Table IV ({', '.join(map(str, TABLE_IV))})")
                items.append((entry, TABLE_IV[entry]))
            else:
                custom += 1
                items.append((f"custom {custom}", entry))
    rows = []
    for label, sections in items:
        row = {"controller": label, **analyze(sections, kv=kv, plant=plant).to_pandas().to_dict()}
        # the ECU samples at Ts and holds: about a delay of Ts/2 in the loop (as the analyze command reports)
        row["hinf_tzw_with_hold"] = hinf_tzw_with_delay(0.5 * CONTROLLER["Ts"].start, sections, kv=kv,
                                                        plant=plant)[0]
        rows.append(row)
    return pd.DataFrame(rows).set_index("controller")
