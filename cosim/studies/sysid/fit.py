"""Fitting the two-mass model to measured frequency responses (paper eqs. 11 and 13).

Stage 1 fits ``J1``, ``C1`` to ``|theta_2/tau_s|`` (eq. 13, with ``K``
known); stage 2 fits ``J2``, ``C2`` to ``|theta_2/i_q|`` (eq. 11) with the
stage-1 values.  Both are bounded least squares
(:func:`scipy.optimize.least_squares`) on log-magnitudes; see
:func:`fit_wheel` for why.  Each parameter gets a standard error from the
Jacobian and the residual variance; the stage-2 errors include what the
stage-1 uncertainty propagates.

"""

import math
from dataclasses import dataclass, field

import numpy as np

from cosim.studies.sysid.model import K_M, model_frf, theta2_per_iq, theta2_per_tau_s

_MIN_FREQUENCIES = 5


#: Bounds of the fitted parameters (SI): wide, physical.
BOUNDS = {"J1": (1e-5, 10.0), "C1": (0.0, 100.0), "J2": (1e-5, 100.0), "C2": (0.0, 1000.0)}


@dataclass
class StageFit:
    """The result of one stage of the fit.

    Attributes
    ----------
    names : tuple of str
        The fitted parameters.
    values, std : numpy.ndarray
        Estimates and standard errors (``inf`` when not determined).
    residual_rms : float
        RMS of ``ln(measured) - ln(model)``: about the relative RMS misfit.
    n_points : int
    at_bound : tuple of str
        Parameters that ended on a bound (their error is unreliable).
    message : str
        The optimiser's message.
    """

    names: tuple
    values: np.ndarray
    std: np.ndarray
    residual_rms: float
    n_points: int
    at_bound: tuple = ()
    message: str = ""
    jacobian: np.ndarray = field(default=None, repr=False)
    covariance: np.ndarray = field(default=None, repr=False)


@dataclass
class Identification:
    """Identified plant parameters (paper eq. 14 form).

    Attributes
    ----------
    J1, C1, J2, C2 : float
        kg.m2, N.m.s/rad, kg.m2, N.m.s/rad.
    K, K_m : float
        The stiffness (N.m/rad) and motor constant (N.m/A) used, known.
    std : dict
        Standard error of each fitted parameter.
    wheel, column : StageFit
        Stage 1 (eq. 13) and stage 2 (eq. 11).
    residual_rms : float
        RMS log-residual over both stages.
    """

    J1: float
    C1: float
    J2: float
    C2: float
    K: float
    K_m: float
    std: dict
    wheel: StageFit
    column: StageFit
    residual_rms: float

    @property
    def parameters(self):
        """``{"J1", "C1", "J2", "C2", "K"}`` as a dict, ready for the plant."""
        return {"J1": self.J1, "C1": self.C1, "J2": self.J2, "C2": self.C2, "K": self.K}

    def model(self, freq_hz):
        """The fitted model's magnitudes at ``freq_hz``."""
        return model_frf(freq_hz, self.J1, self.C1, self.J2, self.C2, self.K, self.K_m)

    def to_dict(self):
        """JSON-ready summary: parameters, uncertainties, residuals."""
        return {
            "J1": self.J1, "C1": self.C1, "J2": self.J2, "C2": self.C2,
            "K": self.K, "K_m": self.K_m,
            "uncertainty": {k: _finite_or_none(v) for k, v in self.std.items()},
            "residual": self.residual_rms,
            "residual_wheel": self.wheel.residual_rms,
            "residual_column": self.column.residual_rms,
            "residual_unit": "RMS of ln(measured/model), about the relative misfit",
            "n_points": self.wheel.n_points,
            "at_bound": list(self.wheel.at_bound + self.column.at_bound),
        }


def _finite_or_none(value):
    value = float(value)
    return value if math.isfinite(value) else None


def _log_magnitude_fit(residuals, starts, bounds, names, refine=3):
    """Bounded least squares from several starts; the best solution with its covariance."""
    from scipy.optimize import least_squares

    low = np.array([bounds[n][0] for n in names])
    high = np.array([bounds[n][1] for n in names])
    # Rank the starts by their cost and refine only the most promising few.
    ranked = []
    for start in starts:
        x0 = np.clip(np.asarray(start, float), low + 1e-12 * (high - low), high - 1e-12 * (high - low))
        with np.errstate(all="ignore"):
            r = residuals(x0)
        if np.all(np.isfinite(r)):
            ranked.append((float(r @ r), tuple(x0)))
    ranked.sort()
    best = None
    for _, x0 in ranked[:refine]:
        try:
            solution = least_squares(residuals, x0, bounds=(low, high), x_scale="jac", method="trf",
                                     xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=2000)
        except ValueError:
            continue
        if not np.all(np.isfinite(solution.fun)):
            continue
        if best is None or solution.cost < best.cost:
            best = solution
    if best is None:
        raise ValueError("the fit failed from every starting point")
    n, p = len(best.fun), len(names)
    jac = best.jac
    variance = 2.0 * best.cost / max(n - p, 1)
    try:
        covariance = variance * np.linalg.inv(jac.T @ jac)
        std = np.sqrt(np.clip(np.diag(covariance), 0.0, None))
    except np.linalg.LinAlgError:
        covariance = np.full((p, p), np.inf)
        std = np.full(p, np.inf)
    span = high - low
    at_bound = tuple(name for name, x, lo, hi, d in zip(names, best.x, low, high, span)
                     if x - lo <= 1e-9 * d or hi - x <= 1e-9 * d)
    return StageFit(tuple(names), best.x.copy(), std, float(np.sqrt(np.mean(best.fun ** 2))), n,
                    at_bound, str(best.message), jac, covariance)


def _check_magnitudes(freq_hz, magnitude, what):
    freq = np.asarray(freq_hz, float)
    mag = np.asarray(magnitude, float)
    if freq.shape != mag.shape or freq.ndim != 1:
        raise ValueError(f"{what}: frequencies and magnitudes must be 1-D arrays of one length")
    if not (np.all(np.isfinite(freq)) and np.all(freq > 0) and np.all(np.isfinite(mag)) and np.all(mag > 0)):
        raise ValueError(f"{what}: frequencies and magnitudes must be finite and > 0")
    if len(np.unique(freq)) < _MIN_FREQUENCIES:
        raise ValueError(f"{what}: at least {_MIN_FREQUENCIES} distinct frequencies are needed")
    return freq, mag


def fit_wheel(freq_hz, mag_theta2_per_tau_s, K, bounds=None):
    """Stage 1: ``J1``, ``C1`` from ``|theta_2/tau_s|`` (eq. 13), ``K`` known.

    Minimises ``sum (ln|measured| - ln|model|)^2`` within bounds.  Log
    magnitudes, not the paper's plain magnitudes, because (i) the data span
    decades (``|theta_2/i_q|`` falls 400-fold over 1-20 Hz, eq. 13 has a deep
    notch at the wheel's antiresonance), and a plain sum of squares would be
    ruled by the largest values and all but ignore the notch and the high
    frequencies, which carry ``C1`` and the inertias; (ii) rig noise and
    calibration errors are relative, and a log residual weights every point by
    its relative error (it is the Bode plot an engineer reads); (iii) an error
    in a gain such as ``K_m`` becomes a constant offset instead of a
    frequency-dependent weight.

    Starts from a linearised guess (eq. 13 squared is linear in ``J1^2``,
    ``C1^2``, ``J1``) and a small grid, and keeps the best solution.

    Parameters
    ----------
    freq_hz, mag_theta2_per_tau_s : array_like
        Hz and rad/N.m; frequencies may repeat.
    K : float
        Torsion-bar stiffness, N.m/rad.
    bounds : dict, optional
        ``{"J1": (lo, hi), "C1": (lo, hi)}``; default :data:`BOUNDS`.

    Returns
    -------
    StageFit
    """
    freq, mag = _check_magnitudes(freq_hz, mag_theta2_per_tau_s, "|theta_2/tau_s|")
    bounds = {**BOUNDS, **(bounds or {})}
    w = 2.0 * np.pi * freq
    log_mag = np.log(mag)
    K = float(K)

    def residuals(x):
        return np.log(np.abs(theta2_per_tau_s(freq, x[0], x[1], K))) - log_mag

    # (K m)^2 (J1^2 w^4 + C1^2 w^2) = (K - J1 w^2)^2 + C1^2 w^2  <=>
    # J1^2 w^4 (M^2 - 1) + C1^2 w^2 (M^2 - 1) + 2 K J1 w^2 = K^2,  M = K m.
    m2 = (K * mag) ** 2 - 1.0
    design = np.column_stack([w ** 4 * m2, w ** 2 * m2, 2.0 * K * w ** 2])
    starts = []
    try:
        (a, b, c), *_ = np.linalg.lstsq(design, np.full_like(w, K * K), rcond=None)
        j1 = c if c > 0 else math.sqrt(abs(a))
        starts.append((j1, math.sqrt(abs(b))))
    except np.linalg.LinAlgError:
        pass
    notch = w[np.argmin(mag)]
    j1_notch = K / notch ** 2
    for j1 in (j1_notch * 0.5, j1_notch, j1_notch * 2.0):
        for zeta in (0.01, 0.05, 0.2):
            starts.append((j1, 2.0 * zeta * math.sqrt(K * j1)))
    return _log_magnitude_fit(residuals, starts, bounds, ("J1", "C1"))


def _column_residuals(freq, log_mag, J1, C1, K, K_m):
    def residuals(x):
        return np.log(np.abs(theta2_per_iq(freq, J1, C1, x[0], x[1], K, K_m))) - log_mag
    return residuals


def fit_column(freq_hz, mag_theta2_per_iq, J1, C1, K, K_m=K_M, bounds=None):
    """Stage 2: ``J2``, ``C2`` from ``|theta_2/i_q|`` (eq. 11) with ``J1``, ``C1``, ``K``, ``K_m``.

    Log-magnitude bounded least squares as :func:`fit_wheel`, from a grid of
    starts.  The standard errors are conditional on ``J1``, ``C1``;
    :func:`identify` adds what their uncertainty propagates.

    Parameters
    ----------
    freq_hz, mag_theta2_per_iq : array_like
        Hz and rad/A.
    J1, C1, K : float
        From stage 1 and the sensor.
    K_m : float
        Motor torque constant, N.m/A.
    bounds : dict, optional

    Returns
    -------
    StageFit
    """
    freq, mag = _check_magnitudes(freq_hz, mag_theta2_per_iq, "|theta_2/i_q|")
    bounds = {**BOUNDS, **(bounds or {})}
    residuals = _column_residuals(freq, np.log(mag), J1, C1, float(K), float(K_m))
    # Scale of J2 from the high-frequency asymptote |theta_2/i_q| ~ K_m / (J2' w^2)
    # with J2' between J2 and J1 + J2; of C2 from the low-frequency one.
    w = 2.0 * np.pi * freq
    j_scale = float(np.median(K_m / (mag * w ** 2)))
    c_scale = float(np.median(K_m / (mag * w)))
    starts = [(j * j_scale, c * c_scale) for j in (0.3, 1.0, 3.0) for c in (0.05, 0.3, 1.0)]
    return _log_magnitude_fit(residuals, starts, bounds, ("J2", "C2"))


def identify(frf, K, K_m=K_M, bounds=None):
    """The paper's two-stage fit (eq. 13, then eq. 11) of an FRF.

    Parameters
    ----------
    frf : FrequencyResponse
        Uses ``mag_theta2_per_tau_s`` and ``mag_theta2_per_iq``.
    K : float
        Known torsion-bar stiffness, N.m/rad.
    K_m : float
        Motor torque constant, N.m/A.
    bounds : dict, optional
        Overrides of :data:`BOUNDS`.

    Returns
    -------
    Identification
        ``std`` of ``J2``, ``C2`` includes the propagated stage-1 uncertainty
        (first order: ``A cov1 A^T`` with ``A = -(J2^T J2)^-1 J2^T dr2/dp1``).
    """
    wheel = fit_wheel(frf.freq_hz, frf.mag_theta2_per_tau_s, K, bounds)
    J1, C1 = (float(v) for v in wheel.values)
    column = fit_column(frf.freq_hz, frf.mag_theta2_per_iq, J1, C1, K, K_m, bounds)
    J2, C2 = (float(v) for v in column.values)

    # Propagate the stage-1 covariance into stage 2.
    freq = np.asarray(frf.freq_hz, float)
    log_mag = np.log(np.asarray(frf.mag_theta2_per_iq, float))
    cov2 = column.covariance
    if np.all(np.isfinite(wheel.covariance)) and np.all(np.isfinite(cov2)):
        sensitivity = np.empty((len(freq), 2))
        for j, (base, other) in enumerate(((J1, C1), (C1, J1))):
            delta = 1e-6 * max(abs(base), 1e-6)
            args_plus = (base + delta, other) if j == 0 else (other, base + delta)
            args_minus = (base - delta, other) if j == 0 else (other, base - delta)
            plus = _column_residuals(freq, log_mag, *args_plus, K, K_m)(column.values)
            minus = _column_residuals(freq, log_mag, *args_minus, K, K_m)(column.values)
            sensitivity[:, j] = (plus - minus) / (2.0 * delta)
        jac2 = column.jacobian
        try:
            gain = -np.linalg.solve(jac2.T @ jac2, jac2.T @ sensitivity)
            cov2 = cov2 + gain @ wheel.covariance @ gain.T
        except np.linalg.LinAlgError:
            cov2 = np.full((2, 2), np.inf)
    std2 = np.sqrt(np.clip(np.diag(cov2), 0.0, None))
    residual = float(np.sqrt((wheel.residual_rms ** 2 * wheel.n_points + column.residual_rms ** 2 * column.n_points)
                             / (wheel.n_points + column.n_points)))
    return Identification(
        J1=J1, C1=C1, J2=J2, C2=C2, K=float(K), K_m=float(K_m),
        std={"J1": float(wheel.std[0]), "C1": float(wheel.std[1]), "J2": float(std2[0]), "C2": float(std2[1])},
        wheel=wheel, column=column, residual_rms=residual,
    )
