"""System identification of the two-mass plant from sine tests (paper Sec. II-B).

The experiment (spec section 6, ``sysid``; paper Table II)
-----------------------------------------------------------
The car is lifted (``tau_l = 0``) and the handle is free (``tau_h = 0``).  The
motor is driven with sines of motor current ``i_q`` at the Table II
amplitudes (5, 7, 9 N.m as assist torque, i.e. ``A / K_m`` in A) and
frequencies ``f_i = a0 * r**(i-1)``, ``i = 1..51`` (1 to 19.8 Hz).  The
column angle ``theta_2``, the torque-sensor torque ``tau_s`` and the motor
current are recorded.

*What "i_q" is.*  The plant's motor lag ``G_m = omega_m/(s + omega_m)`` sits
between the commanded ``tau_a_ref`` and the delivered ``tau_a``.  A rig
measures the actual phase current, so the recorded ``i_q`` is
``tau_a / K_m``, read from the plant's ``tau_a`` output, and every frequency
response here is relative to that measured ``i_q``.  Eqs. 11-13 then hold
exactly, without ``G_m`` (relative to the commanded current they would carry
an extra ``G_m``, 2 % and 11 deg at 20 Hz for ``omega_m`` = 100 Hz, which
a fit would wrongly put into ``J2`` and ``C2``).

*Friction.*  The paper's linear model (eqs. 11-13) has no friction, so the
synthetic experiment uses ``F_c = 0`` unless the caller sets ``F_c``
explicitly.  With Coulomb friction on the column the response depends on the
amplitude: to first order (describing function) friction acts as an extra
column damping ``4 F_c / (pi * omega * |theta_2|)`` that grows as the motion
shrinks, so the fitted ``C2`` and ``J2`` are biased upward (the full Table II
experiment with ``F_c = 2`` N.m gives ``C2`` about +110 % and ``J2`` +20 %,
with a column residual of 0.18 against 2e-4 without friction).
``theta_2/tau_s`` (eq. 13) involves only the steering wheel, on which no
friction acts, so ``J1`` and ``C1`` stay unbiased with friction (within 0.1 %).

*Drift.*  With ``tau_h = tau_l = 0`` nothing holds the steering: the system
has a free rigid-body rotation (an integrator) and the column settles at an
arbitrary offset, or creeps with friction.  Each channel is therefore fitted
with ``a*cos(w t) + b*sin(w t) + offset + slope*t`` (plus harmonics, see
:func:`fit_sine`) by linear least squares over a whole number of periods
after the transient.

*Timing.*  The slowest decaying mode of eq. 14's plant is the torsional
resonance at 10.7 Hz with a decay rate of 3.8 1/s (time constant 0.27 s).
Each sine starts from rest, settles for ``settle_s`` (default 2 s, 7.5 time
constants: the magnitudes are then within 2e-4 of eqs. 11-13) and is measured
over ``max(min_periods, ceil(measure_s * f))`` whole periods.  Samples are taken
at the communication step ``step_s`` (default 2e-4 s), with the command
held over each step.

The fit (paper eqs. 11 and 13)
------------------------------
Stage 1 fits ``J1``, ``C1`` to ``|theta_2/tau_s|`` (eq. 13, with ``K``
known); stage 2 fits ``J2``, ``C2`` to ``|theta_2/i_q|`` (eq. 11) with the
stage-1 values.  Both are bounded least squares
(:func:`scipy.optimize.least_squares`) on log-magnitudes; see
:func:`fit_wheel` for why.  Each parameter gets a standard error from the
Jacobian and the residual variance; the stage-2 errors include what the
stage-1 uncertainty propagates.

Structure
---------
The experiment, :func:`run_experiment`, takes a *run one sine* callable
``run_sine(frequency_hz, amplitude_nm, duration_s, step_s) -> (time, i_q,
theta_2, tau_s)``, arrays from a fresh start at rest.  :class:`CoreSineRunner`
runs it on :class:`cosim.core.PlantCore`, :class:`FmuSineRunner` on the plant
FMU in a loop of its own, :class:`MasterSineRunner` as a run of the
co-simulation master.  Every runner applies the command :func:`sine_command`.
"""

import csv
import math
from array import array
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .cliargs import UsageError
from .core import PLANT, PlantCore
from .paper import TABLE_II

__all__ = [
    "K_M",
    "BOUNDS",
    "FRF_COLUMNS",
    "TIMESERIES_COLUMNS",
    "TIMESERIES_OPTIONAL",
    "sine_segments",
    "table_ii_frequencies",
    "theta2_per_iq",
    "tau_s_per_iq",
    "theta2_per_tau_s",
    "model_frf",
    "FrequencyResponse",
    "SweepSettings",
    "SineRecord",
    "sine_command",
    "CoreSineRunner",
    "MasterSineRunner",
    "FmuSineRunner",
    "synthetic_plant_parameters",
    "fit_sine",
    "frf_point",
    "run_experiment",
    "add_noise",
    "StageFit",
    "Identification",
    "fit_wheel",
    "fit_column",
    "identify",
    "read_frf_csv",
    "write_frf_csv",
    "read_timeseries_csv",
    "write_timeseries_csv",
    "frf_from_records",
    "plot_identification",
]

#: Motor torque constant of Table II, N.m/A.
K_M = TABLE_II["K_m"]

#: Columns of an FRF file, in this order when written (SI units).
FRF_COLUMNS = ("freq_hz", "mag_theta2_per_iq", "mag_tau_s_per_iq", "mag_theta2_per_tau_s")

#: Columns a time-series file must have; ``segment`` and ``amplitude_nm`` are optional.
TIMESERIES_COLUMNS = ("time", "i_q", "theta_2", "tau_s")
#: Optional columns of a time-series file: the commanded frequency at each
#: sample, a test number, the commanded amplitude.
TIMESERIES_OPTIONAL = ("freq_hz", "segment", "amplitude_nm")

_MIN_FREQUENCIES = 5


def table_ii_frequencies(count=TABLE_II["count"], a0_hz=TABLE_II["a0_hz"], ratio=TABLE_II["ratio"]):
    """The Table II frequency grid ``f_i = a0 * r**(i-1)``, ``i = 1..51``, in Hz (1 to 19.8 Hz).

    Parameters
    ----------
    count : int
        Number of frequencies.  51 gives the paper's grid; another count
        spans the same range, 1 to ``a0 * r**50``, with ``count`` points in
        geometric progression (a shorter sweep for a quick test).
    a0_hz : float
        First frequency.
    ratio : float
        Ratio of successive frequencies of the 51-point grid.

    Returns
    -------
    numpy.ndarray
    """
    full = TABLE_II["count"]
    if count < 2:
        raise ValueError(f"count = {count!r}: at least 2 frequencies")
    exponents = np.arange(count) * ((full - 1) / (count - 1)) if count != full else np.arange(full)
    return a0_hz * ratio ** exponents


# --------------------------------------------------------------------------- model (eqs. 11-13)

def _s(freq_hz):
    return 2j * np.pi * np.asarray(freq_hz, dtype=float)


def theta2_per_iq(freq_hz, J1, C1, J2, C2, K, K_m=K_M):
    """Eq. 11: ``theta_2/i_q`` in rad/A, complex, at ``s = j*2*pi*f``.

    ``K_m (J1 s^2 + C1 s + K) / ((J1 s^2 + C1 s + K)(J2 s^2 + C2 s + K) - K^2)``.
    """
    s = _s(freq_hz)
    p1 = J1 * s * s + C1 * s + K
    p2 = J2 * s * s + C2 * s + K
    return K_m * p1 / (p1 * p2 - K * K)


def tau_s_per_iq(freq_hz, J1, C1, J2, C2, K, K_m=K_M):
    """Eq. 12 with its sign: ``tau_s/i_q`` in N.m/A, complex.

    ``-K_m K (J1 s^2 + C1 s) / dom``; the paper prints the magnitude's form
    (the sign follows from ``tau_s = K (theta_1 - theta_2)``).
    """
    s = _s(freq_hz)
    p1 = J1 * s * s + C1 * s + K
    p2 = J2 * s * s + C2 * s + K
    return -K_m * K * (J1 * s * s + C1 * s) / (p1 * p2 - K * K)


def theta2_per_tau_s(freq_hz, J1, C1, K):
    """Eq. 13 with its sign: ``theta_2/tau_s`` in rad/N.m, complex.

    ``-(J1 s^2 + C1 s + K) / (K (J1 s^2 + C1 s))``: it involves only the
    steering wheel.
    """
    s = _s(freq_hz)
    wheel = J1 * s * s + C1 * s
    return -(wheel + K) / (K * wheel)


def model_frf(freq_hz, J1, C1, J2, C2, K, K_m=K_M):
    """The magnitudes of eqs. 11-13 as a :class:`FrequencyResponse`."""
    freq = np.asarray(freq_hz, dtype=float)
    return FrequencyResponse(
        freq_hz=freq,
        mag_theta2_per_iq=np.abs(theta2_per_iq(freq, J1, C1, J2, C2, K, K_m)),
        mag_tau_s_per_iq=np.abs(tau_s_per_iq(freq, J1, C1, J2, C2, K, K_m)),
        mag_theta2_per_tau_s=np.abs(theta2_per_tau_s(freq, J1, C1, K)),
    )


@dataclass
class FrequencyResponse:
    """Measured (or modelled) FRF magnitudes, one entry per sine test.

    A frequency may appear several times (one entry per amplitude).

    Attributes
    ----------
    freq_hz : numpy.ndarray
        Frequencies, Hz.
    mag_theta2_per_iq : numpy.ndarray
        ``|theta_2/i_q|``, rad/A.
    mag_tau_s_per_iq : numpy.ndarray
        ``|tau_s/i_q|``, N.m/A.
    mag_theta2_per_tau_s : numpy.ndarray
        ``|theta_2/tau_s|``, rad/N.m.
    amplitude_nm : numpy.ndarray or None
        Excitation amplitude as assist torque, N.m, when known.
    """

    freq_hz: np.ndarray
    mag_theta2_per_iq: np.ndarray
    mag_tau_s_per_iq: np.ndarray
    mag_theta2_per_tau_s: np.ndarray
    amplitude_nm: np.ndarray | None = None

    def __len__(self):
        return len(self.freq_hz)

    @property
    def n_frequencies(self):
        """Number of distinct frequencies."""
        return len(np.unique(self.freq_hz))


# --------------------------------------------------------------------------- the experiment

@dataclass(frozen=True)
class SweepSettings:
    """Timing of the stepped-sine experiment; see the module docstring.

    Attributes
    ----------
    step_s : float
        Sample and communication step, s.  The command is held over a step.
    settle_s : float
        Time from the start of each sine discarded as transient, s.
    measure_s : float
        Shortest analysed window, s, rounded up to whole periods.
    min_periods : int
        Fewest whole periods analysed.
    """

    step_s: float = 2e-4
    settle_s: float = 2.0
    measure_s: float = 1.0
    min_periods: int = 3

    def periods(self, frequency_hz):
        """Number of whole periods analysed at ``frequency_hz``."""
        return max(int(self.min_periods), int(math.ceil(self.measure_s * frequency_hz - 1e-9)))

    def duration(self, frequency_hz):
        """Length of the sine test at ``frequency_hz``, s (settle plus analysed periods)."""
        return self.settle_s + self.periods(frequency_hz) / frequency_hz


@dataclass
class SineRecord:
    """The time series of one sine test.

    Attributes
    ----------
    frequency_hz, amplitude_nm : float
        The commanded sine; the amplitude as assist torque, N.m.
    time, i_q, theta_2, tau_s : numpy.ndarray
        Samples: s, A, rad, N.m.
    settle_s : float
        Time from the record's first sample before which the samples are transient.
    """

    frequency_hz: float
    amplitude_nm: float
    time: np.ndarray
    i_q: np.ndarray
    theta_2: np.ndarray
    tau_s: np.ndarray
    settle_s: float


def sine_command(t, frequency_hz, amplitude_nm):
    """The assist-torque command of one sine test, N.m: ``amplitude_nm * sin(2 pi f t)``.

    Switched on at ``t = 0`` from rest.  (A smooth ramp-in was tried: it
    saves less settling than it takes, because the transient that matters is
    the lightly damped torsional resonance, not the switch-on.)

    Parameters
    ----------
    t : array_like
        Time from the start of the test, s.
    frequency_hz, amplitude_nm : float
    """
    return amplitude_nm * np.sin(2.0 * np.pi * frequency_hz * np.asarray(t, dtype=float))


def synthetic_plant_parameters(params=None):
    """Plant parameters of the synthetic experiment: the declared defaults, ``F_c = 0``, then ``params``.

    ``F_c`` is 0 (the paper's linear model) unless ``params`` sets it, and
    the largest RK4 step ``h_max`` is 2e-4 s (the default sample step:
    the magnitudes then agree with ``h_max = 1e-4`` to 1e-7 without friction
    and 3e-6 with it, for two thirds of the cost) unless ``params`` sets it.

    Returns
    -------
    dict
        Every plant parameter by name.
    """
    values = PLANT.defaults()
    values["F_c"] = 0.0
    values["h_max"] = SweepSettings.step_s
    for name, value in (params or {}).items():
        variable = PLANT[name]
        if variable.causality != "parameter":
            raise KeyError(f"plant {name!r} is an {variable.causality}, not a parameter")
        values[name] = variable.convert(value)
    return values


def _check_plant(values):
    core = PlantCore(**values)
    core.initialize()  # raises ParameterError naming every bad value
    return core


class CoreSineRunner:
    """``run_sine`` on the plain-Python plant core (fast).

    Parameters
    ----------
    params : dict, optional
        Plant parameters over :func:`synthetic_plant_parameters` (so ``F_c``
        is 0 unless given).
    K_m : float
        Motor torque constant, N.m/A: the recorded current is ``tau_a / K_m``.

    Raises
    ------
    cosim.core.ParameterError
        When a parameter is out of range.
    """

    def __init__(self, params=None, K_m=K_M):
        self.parameters = synthetic_plant_parameters(params)
        self.K_m = float(K_m)
        _check_plant(self.parameters)

    def __call__(self, frequency_hz, amplitude_nm, duration_s, step_s):
        """Run one sine test from rest; return ``(time, i_q, theta_2, tau_s)`` arrays."""
        n = int(math.ceil(duration_s / step_s - 1e-9))
        time = np.arange(n + 1) * step_s
        command = sine_command(time[:-1], frequency_hz, amplitude_nm).tolist()
        plant = PlantCore(**self.parameters)
        plant.tau_h = 0.0
        plant.tau_l = 0.0
        plant.initialize(0.0)
        theta_2 = [plant.theta_2]
        tau_s = [plant.tau_s]
        tau_a = [plant.tau_a]
        step = plant.step
        for k in range(n):
            plant.tau_a_ref = command[k]
            step(k * step_s, step_s)
            theta_2.append(plant.theta_2)
            tau_s.append(plant.tau_s)
            tau_a.append(plant.tau_a)
        return time, np.asarray(tau_a) / self.K_m, np.asarray(theta_2), np.asarray(tau_s)


class MasterSineRunner:
    """``run_sine`` as a co-simulation of the master: the ``sysid`` scenario.

    Two instances: ``rig``, a signal source whose ``tau_a_ref`` is
    :func:`sine_command`, and ``plant`` (the EpsPlant FMU, or the plant core),
    connected ``rig.tau_a_ref -> plant.tau_a_ref``, with ``plant.tau_h`` and
    ``plant.tau_l`` held at 0 (free handle, lifted car).  Every sine is a run
    of :class:`cosim.master.Master` from rest, recording ``theta_2``,
    ``tau_s`` and ``tau_a`` at every step.

    Parameters
    ----------
    fmu_path : path-like or None
        The EpsPlant FMU; None runs the plant core instead.
    params, K_m
        As for :class:`CoreSineRunner`.
    """

    def __init__(self, fmu_path=None, params=None, K_m=K_M):
        self.fmu_path = fmu_path
        self.parameters = synthetic_plant_parameters(params)
        self.K_m = float(K_m)
        _check_plant(self.parameters)

    def __call__(self, frequency_hz, amplitude_nm, duration_s, step_s):
        """Run one sine test from rest; return ``(time, i_q, theta_2, tau_s)`` arrays."""
        from .components import CoreComponent, FmuComponent, SignalComponent
        from .master import Master

        omega = 2.0 * math.pi * frequency_hz
        amplitude = float(amplitude_nm)
        rig = SignalComponent("rig", {"tau_a_ref": lambda t: amplitude * math.sin(omega * t)})
        plant = (FmuComponent("plant", self.fmu_path) if self.fmu_path is not None
                 else CoreComponent("plant", PlantCore))
        master = Master({"rig": rig, "plant": plant}, ["rig.tau_a_ref -> plant.tau_a_ref"],
                        inputs={"plant.tau_h": 0.0, "plant.tau_l": 0.0},
                        parameters={"plant": self.parameters}, order=["rig", "plant"])
        n = int(math.ceil(duration_s / step_s - 1e-9))
        result = master.run(n * step_s, step_s, record=["plant.tau_a", "plant.theta_2", "plant.tau_s"])
        if not result.completed:
            raise RuntimeError(f"sine test at {frequency_hz:g} Hz stopped: {result.reason}")
        data = result.data
        return data["time"], data["plant.tau_a"] / self.K_m, data["plant.theta_2"], data["plant.tau_s"]


class FmuSineRunner:
    """``run_sine`` on the EpsPlant FMU, in a loop of its own (no master).

    The FMU is loaded, instantiated and initialised once, through
    :class:`cosim.components.FmuComponent` (the master's way of calling an
    FMU); its state right after initialisation is saved with
    ``fmi2GetFMUstate`` and restored before every sine, so each test starts
    from rest without a new instance (about 3x faster than
    :class:`MasterSineRunner`, which runs the master from a new instance per
    sine).  Use as a context manager, or call :meth:`close`.

    Parameters
    ----------
    fmu_path : path-like
        The EpsPlant FMU (e.g. ``cosim.build.ensure_fmus()["plant"]``).
    params, K_m
        As for :class:`CoreSineRunner`.

    Raises
    ------
    cosim.core.ParameterError
        When a parameter is out of range (checked before the FMU is loaded).
    cosim.components.ComponentError
        When the FMU cannot be loaded, or a call fails (with the FMU's log).
    """

    _OUTPUTS = ["theta_2", "tau_s", "tau_a"]

    def __init__(self, fmu_path, params=None, K_m=K_M):
        from .components import FmuComponent

        self.parameters = synthetic_plant_parameters(params)
        self.K_m = float(K_m)
        _check_plant(self.parameters)
        self._plant = None
        self._state = None
        plant = FmuComponent("plant", fmu_path)
        try:
            for name, value in self.parameters.items():
                if name in plant.variables and isinstance(value, float):
                    plant.set(name, value)
            for name in ("tau_h", "tau_l", "tau_a_ref"):
                plant.set(name, 0.0)
            plant.initialize(0.0, None)
            self._state = plant.fmu.getFMUstate()
        except Exception:
            plant.terminate()
            raise
        self._plant = plant
        # Slot 0: the command; slots 1-3: the outputs.  The FMI calls of a step
        # go through the C helper's Stage when there is one, as in the master.
        self._values = array("d", bytes(8 * (1 + len(self._OUTPUTS))))
        self._stage = plant.c_stage(self._values, ["tau_a_ref"], [0], self._OUTPUTS, 1)
        if self._stage is None:
            self._values = [0.0] * (1 + len(self._OUTPUTS))
            self._advance = plant.stage(["tau_a_ref"], [0], self._values, self._OUTPUTS, 1)
        else:
            self._advance = self._stage.advance
        self._read = plant.output_reader(self._OUTPUTS, self._values, 1)

    def __call__(self, frequency_hz, amplitude_nm, duration_s, step_s):
        """Run one sine test from rest; return ``(time, i_q, theta_2, tau_s)`` arrays."""
        from .components import ComponentError

        plant = self._plant
        if plant is None:
            raise RuntimeError("the FMU runner is closed")
        plant.fmu.setFMUstate(self._state)
        n = int(math.ceil(duration_s / step_s - 1e-9))
        time = np.arange(n + 1) * step_s
        command = sine_command(time[:-1], frequency_hz, amplitude_nm).tolist()
        values, advance = self._values, self._advance
        self._read()
        recorded = array("d", values[1:])
        extend = recorded.extend
        for k in range(n):
            values[0] = command[k]
            code = advance(k * step_s, step_s)
            if code:
                if self._stage is not None:
                    plant.raise_stage_failure(self._stage, code, k * step_s, step_s)
                raise ComponentError(plant.step_failure(code, k * step_s, step_s))
            extend(values[1:])
        out = np.frombuffer(recorded, dtype=float).reshape(n + 1, len(self._OUTPUTS))
        return time, out[:, 2] / self.K_m, out[:, 0].copy(), out[:, 1].copy()

    def close(self):
        """Free the FMU instance."""
        plant, self._plant = self._plant, None
        if plant is not None:
            try:
                if self._state is not None:
                    plant.fmu.freeFMUstate(self._state)
            finally:
                self._state = None
                plant.terminate()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def fit_sine(time, channels, frequency_hz, t_start=None, harmonics=20):
    """Phasors of ``channels`` at ``frequency_hz`` over whole periods after ``t_start``.

    Every channel is fitted, by linear least squares, with
    ``sum_k (a_k cos(k w t) + b_k sin(k w t)) + offset + slope (t - t_mid)``,
    ``w = 2 pi f``, ``k = 1..harmonics``, over the largest whole number of
    periods that ends at the last sample and starts at or after ``t_start``.
    The offset and slope take up the free rigid-body drift.  The harmonics
    are fitted too because over whole periods a harmonic is orthogonal to
    the fundamental but not to the slope: left out, the harmonics that
    friction makes (stick-slip has sharp corners, so they fall off slowly)
    would leak through the slope into the fundamental.  With Table III's
    friction, 5 harmonics leave errors of 1 %, 20 harmonics less than 1e-4.

    Parameters
    ----------
    time : array_like, shape (n,)
        Sample times, s, increasing (need not be uniform).
    channels : array_like, shape (n,) or (n, m)
    frequency_hz : float
    t_start : float, optional
        Start of the usable part (default: the first sample).
    harmonics : int
        Highest harmonic fitted (1: the fundamental only); harmonics at or
        above half the sample rate are left out.

    Returns
    -------
    phasors : numpy.ndarray, complex, shape () or (m,)
        ``a_1 - j b_1``, so that the fundamental is ``Re(phasor * exp(j w t))``.
    periods : int
        Number of whole periods used.

    Raises
    ------
    ValueError
        If not even one whole period (with at least 8 samples) follows ``t_start``.
    """
    time = np.asarray(time, dtype=float)
    data = np.asarray(channels, dtype=float)
    t_end = time[-1]
    if t_start is None:
        t_start = time[0]
    period = 1.0 / frequency_hz
    periods = int(math.floor((t_end - t_start) / period + 1e-9))
    if periods < 1:
        raise ValueError(f"less than one period of {frequency_hz:g} Hz after t = {t_start:g} s "
                         f"(the record ends at {t_end:g} s)")
    t_first = t_end - periods * period
    use = time >= t_first - 1e-9 * period
    count = int(np.count_nonzero(use))
    if count < 8:
        raise ValueError(f"fewer than 8 samples in the analysed {periods} period(s) of {frequency_hz:g} Hz")
    t = time[use]
    w = 2.0 * np.pi * frequency_hz
    per_period = count / periods
    top = max(1, min(int(harmonics), int(per_period // 4), (count - 3) // 2))
    columns = []
    rotation = np.exp(1j * w * t)
    power = rotation
    for _ in range(top):
        columns += [power.real, power.imag]
        power = power * rotation  # a new array: the columns are views of the old one
    half = 0.5 * (t[-1] - t[0])
    columns += [np.ones_like(t), (t - t[0] - half) / half]
    basis = np.column_stack(columns)
    # Normal equations: the columns are near-orthogonal and of similar norm, so
    # this is accurate, and much cheaper than an SVD on a loaded machine.
    try:
        coefficients = np.linalg.solve(basis.T @ basis, basis.T @ data[use])
    except np.linalg.LinAlgError:
        coefficients, *_ = np.linalg.lstsq(basis, data[use], rcond=None)
    return coefficients[0] - 1j * coefficients[1], periods


def frf_point(record):
    """FRF magnitudes ``(|theta_2/i_q|, |tau_s/i_q|, |theta_2/tau_s|)`` of one :class:`SineRecord`.

    Raises
    ------
    ValueError
        If the record is too short, or a channel shows no response at the frequency.
    """
    phasors, _ = fit_sine(record.time, np.column_stack([record.i_q, record.theta_2, record.tau_s]),
                          record.frequency_hz, record.time[0] + record.settle_s)
    i_q, theta_2, tau_s = phasors
    if not (abs(i_q) > 0.0 and abs(tau_s) > 0.0 and abs(theta_2) > 0.0):
        raise ValueError(f"no response at {record.frequency_hz:g} Hz (i_q {abs(i_q):.3g} A, "
                         f"theta_2 {abs(theta_2):.3g} rad, tau_s {abs(tau_s):.3g} N.m)")
    return abs(theta_2 / i_q), abs(tau_s / i_q), abs(theta_2 / tau_s)


def frf_from_records(records):
    """A :class:`FrequencyResponse` with one entry per :class:`SineRecord`."""
    points = np.array([frf_point(r) for r in records], dtype=float).reshape(-1, 3)
    amplitudes = np.array([r.amplitude_nm for r in records], dtype=float)
    return FrequencyResponse(
        freq_hz=np.array([r.frequency_hz for r in records], dtype=float),
        mag_theta2_per_iq=points[:, 0],
        mag_tau_s_per_iq=points[:, 1],
        mag_theta2_per_tau_s=points[:, 2],
        amplitude_nm=amplitudes if np.all(np.isfinite(amplitudes)) else None,
    )


def add_noise(record, noise, rng):
    """Add white Gaussian measurement noise to a :class:`SineRecord`, in place.

    Each of ``i_q``, ``theta_2``, ``tau_s`` gets noise of standard deviation
    ``noise`` times the channel's standard deviation over the analysed part
    (after ``settle_s``): ``noise = 0.01`` is a 40 dB signal-to-noise ratio.
    """
    if noise <= 0.0:
        return record
    steady = record.time >= record.time[0] + record.settle_s
    for name in ("i_q", "theta_2", "tau_s"):
        values = getattr(record, name)
        scale = noise * float(np.std(values[steady]))
        setattr(record, name, values + rng.normal(0.0, scale, size=values.shape))
    return record


def run_experiment(run_sine, frequencies_hz=None, amplitudes_nm=None, settings=None, noise=0.0,
                   seed=None, keep_records=False, progress=None):
    """The stepped-sine experiment: run every sine, estimate the FRF magnitudes.

    Parameters
    ----------
    run_sine : callable
        ``run_sine(frequency_hz, amplitude_nm, duration_s, step_s) ->
        (time, i_q, theta_2, tau_s)``: one test from rest of the lifted,
        free-handle plant under :func:`sine_command`, with ``i_q`` the
        measured motor current (``tau_a / K_m``), e.g. :class:`CoreSineRunner`.
    frequencies_hz : array_like, optional
        Default: :func:`table_ii_frequencies`.
    amplitudes_nm : sequence of float, optional
        As assist torque; default: Table II's 5, 7, 9 N.m.
    settings : SweepSettings, optional
    noise : float
        Relative measurement noise, see :func:`add_noise`; 0 for none.
    seed : int or numpy.random.Generator, optional
        For the noise.
    keep_records : bool
        Also return the time series.
    progress : callable, optional
        ``progress(done, total)`` after each test.

    Returns
    -------
    FrequencyResponse
        Or ``(FrequencyResponse, list of SineRecord)`` with ``keep_records``.
        Entries run amplitude by amplitude, each over all frequencies.
    """
    settings = settings or SweepSettings()
    frequencies = table_ii_frequencies() if frequencies_hz is None else np.asarray(frequencies_hz, float)
    amplitudes = TABLE_II["amplitudes"] if amplitudes_nm is None else tuple(amplitudes_nm)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    records = []
    magnitudes = []
    total = len(frequencies) * len(amplitudes)
    for amplitude in amplitudes:
        for frequency in frequencies:
            frequency = float(frequency)
            time, i_q, theta_2, tau_s = run_sine(frequency, float(amplitude),
                                                 settings.duration(frequency), settings.step_s)
            record = SineRecord(frequency, float(amplitude), np.asarray(time, float), np.asarray(i_q, float),
                                np.asarray(theta_2, float), np.asarray(tau_s, float), settings.settle_s)
            add_noise(record, noise, rng)
            magnitudes.append(frf_point(record))
            if keep_records:
                records.append(record)
            if progress is not None:
                progress(len(magnitudes), total)
    points = np.array(magnitudes, dtype=float).reshape(-1, 3)
    frf = FrequencyResponse(
        freq_hz=np.tile(frequencies, len(amplitudes)),
        mag_theta2_per_iq=points[:, 0],
        mag_tau_s_per_iq=points[:, 1],
        mag_theta2_per_tau_s=points[:, 2],
        amplitude_nm=np.repeat(np.asarray(amplitudes, float), len(frequencies)),
    )
    return (frf, records) if keep_records else frf


# --------------------------------------------------------------------------- the fit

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


# --------------------------------------------------------------------------- files

def _where(path, line):
    return f"{path}: line {line}"


def _read_table(path, required, optional=(), hint=""):
    """Rows of a CSV file as ``(line number, {column: float})``, checked; UsageError on any problem."""
    path = Path(path)
    try:
        handle = open(path, newline="")
    except OSError as error:
        raise UsageError(f"{path}: cannot read: {error.strerror or error}") from None
    with handle:
        reader = csv.reader(handle)
        header = None
        rows = []
        try:
            for fields in reader:
                if not fields or not "".join(fields).strip() or fields[0].lstrip().startswith("#"):
                    continue
                line = reader.line_num
                if header is None:
                    header = [f.strip() for f in fields]
                    missing = [c for c in required if c not in header]
                    if missing:
                        raise UsageError(
                            f"{_where(path, line)}: missing column(s) {', '.join(missing)}; the header must "
                            f"name {', '.join(required)}" + (f" (optional: {', '.join(optional)})" if optional else "")
                            + f", found: {', '.join(header) or 'nothing'}" + hint)
                    columns = {c: header.index(c) for c in (*required, *optional) if c in header}
                    continue
                if len(fields) != len(header):
                    raise UsageError(f"{_where(path, line)}: {len(fields)} values for {len(header)} columns")
                row = {}
                for name, index in columns.items():
                    text = fields[index].strip()
                    try:
                        value = float(text)
                    except ValueError:
                        raise UsageError(f"{_where(path, line)}: column {name}: {text!r} is not a number") from None
                    if not math.isfinite(value):
                        raise UsageError(f"{_where(path, line)}: column {name}: {text!r} is not a finite number")
                    row[name] = value
                rows.append((line, row))
        except UnicodeDecodeError:
            raise UsageError(f"{path}: not a text (UTF-8) CSV file") from None
        except csv.Error as error:
            raise UsageError(f"{_where(path, reader.line_num)}: {error}") from None
    if header is None:
        raise UsageError(f"{path}: line 1: the file is empty; expected the header {','.join(required)}")
    return rows, [c for c in optional if c in header]


def read_frf_csv(path):
    """Read an FRF file; see the README section on ``eps-cosim identify``.

    One row per sine test, header ``freq_hz,mag_theta2_per_iq,
    mag_tau_s_per_iq,mag_theta2_per_tau_s`` in any order (SI: Hz, rad/A,
    N.m/A, rad/N.m); ``mag_tau_s_per_iq`` may be left out (it is then the
    ratio of the other two); an ``amplitude_nm`` column is kept; other
    columns, blank lines and lines starting with ``#`` are ignored.  A
    frequency may repeat (several amplitudes); at least 5 distinct ones.

    Raises
    ------
    cosim.cliargs.UsageError
        Naming the file, the line and the problem.
    """
    required = ("freq_hz", "mag_theta2_per_iq", "mag_theta2_per_tau_s")
    rows, present = _read_table(path, required, ("mag_tau_s_per_iq", "amplitude_nm"))
    positive = [c for c in (*required, "mag_tau_s_per_iq") if c in required or c in present]
    for line, row in rows:
        for name in positive:
            if not row[name] > 0.0:
                raise UsageError(f"{_where(path, line)}: column {name}: {row[name]!r} must be > 0"
                                 + (" (a magnitude)" if name.startswith("mag") else " (a frequency, Hz)"))
    _enough_frequencies(path, rows, [row["freq_hz"] for _, row in rows], "frequencies")

    def column(name):
        return np.array([row[name] for _, row in rows], dtype=float)

    theta2_iq = column("mag_theta2_per_iq")
    theta2_tau = column("mag_theta2_per_tau_s")
    tau_iq = column("mag_tau_s_per_iq") if "mag_tau_s_per_iq" in present else theta2_iq / theta2_tau
    return FrequencyResponse(column("freq_hz"), theta2_iq, tau_iq, theta2_tau,
                             column("amplitude_nm") if "amplitude_nm" in present else None)


def _enough_frequencies(path, rows, frequencies, what):
    distinct = len(set(frequencies))
    if distinct < _MIN_FREQUENCIES:
        span = f"lines {rows[0][0]}-{rows[-1][0]}" if rows else "no data lines"
        raise UsageError(f"{path}: {span}: only {distinct} distinct {what}; the fit needs at least "
                         f"{_MIN_FREQUENCIES}")


def write_frf_csv(path, frf):
    """Write ``frf`` in the format :func:`read_frf_csv` reads (plus ``amplitude_nm`` when known)."""
    columns = list(FRF_COLUMNS) + (["amplitude_nm"] if frf.amplitude_nm is not None else [])
    data = [frf.freq_hz, frf.mag_theta2_per_iq, frf.mag_tau_s_per_iq, frf.mag_theta2_per_tau_s]
    if frf.amplitude_nm is not None:
        data.append(frf.amplitude_nm)
    with open(path, "w", newline="") as handle:
        handle.write(",".join(columns) + "\n")
        for values in zip(*data):
            handle.write(",".join(f"{v:.10g}" for v in values) + "\n")


def sine_segments(time, current, tolerance=0.02, min_cycles=3):
    """Split a stepped-sine record into its sines, by the zero crossings of the current.

    Upward zero crossings are taken with hysteresis (the current must have
    gone below -10 % of its 99th-percentile magnitude since the last one),
    their times interpolated between samples.  Consecutive cycles whose
    frequencies agree within ``tolerance`` (the Table II steps differ by
    6 %) make one sine; a cycle that does not fit (a change of frequency,
    a pause, a restart) ends it.  Sines of fewer than ``min_cycles`` cycles
    are dropped.

    Parameters
    ----------
    time, current : array_like
        Sample times (increasing) and the motor current.

    Returns
    -------
    list of (first, last, frequency_hz)
        Sample index range (inclusive) of each sine, and its frequency (the
        least-squares slope of its crossing times).  A sine is taken to run
        from a period before its first whole cycle (where one that starts at
        rest at zero phase begins) to a period after its last, but not past
        a gap in the sampling or the next sine.
    """
    time = np.asarray(time, dtype=float)
    current = np.asarray(current, dtype=float)
    if len(current) < 3:
        return []
    threshold = 0.1 * float(np.percentile(np.abs(current), 99))
    if not threshold > 0.0:
        return []
    index = np.arange(len(current))
    state = np.where(current > threshold, 1, np.where(current < -threshold, -1, 0))
    # The last decided state at each sample (+1 above the band, -1 below).
    last_decided = np.maximum.accumulate(np.where(state != 0, index, 0))
    held = state[last_decided]
    rises = np.nonzero((held[1:] == 1) & (held[:-1] == -1))[0] + 1  # first sample above the band
    last_negative = np.maximum.accumulate(np.where(current < 0.0, index, 0))
    below = last_negative[rises - 1]
    above = below + 1
    fraction = -current[below] / (current[above] - current[below])
    crossings = time[below] + fraction * (time[above] - time[below])
    if len(crossings) < min_cycles + 1:
        return []
    frequencies = 1.0 / np.diff(crossings)
    groups = []  # (first crossing time, last crossing time, frequency)
    first, total = 0, frequencies[0]

    def close(first, last_cycle):
        cycles = last_cycle - first + 1
        if cycles >= min_cycles:
            times = crossings[first:last_cycle + 2]
            # The period is the slope of crossing time over cycle number: least
            # squares over all crossings, less sensitive to noise than the ends.
            period = np.polyfit(np.arange(len(times), dtype=float), times, 1)[0]
            groups.append((times[0], times[-1], 1.0 / period))

    for k in range(1, len(frequencies)):
        mean = total / (k - first)
        if abs(frequencies[k] / mean - 1.0) <= tolerance:
            total += frequencies[k]
            continue
        close(first, k - 1)
        first, total = k, frequencies[k]
    close(first, len(frequencies) - 1)

    # A sine runs about a period before its first whole cycle (one that
    # starts from rest at zero phase: exactly) and up to a period after its
    # last.  Widen each by that much, but where two sines meet, split at a
    # gap in the sampling between them if there is one, else where the second
    # began; and keep to the samples where the current is out of the band
    # around zero, so that a pause is left out.
    steps = np.diff(time)
    gap = 1.5 * float(np.median(steps))
    gap_starts, gap_ends = time[:-1][steps > gap], time[1:][steps > gap]
    splits = []  # (end of one sine, start of the next)
    for (_, stop, _), (start, _, frequency) in zip(groups, groups[1:]):
        between = np.nonzero((gap_starts >= stop) & (gap_starts < start))[0]
        if len(between):
            splits.append((gap_starts[between[0]], gap_ends[between[-1]]))
        else:
            boundary = max(stop, start - 1.0 / frequency)
            splits.append((boundary, boundary))
    decided = index[state != 0]
    segments = []
    for number, (start, stop, frequency) in enumerate(groups):
        period = 1.0 / frequency
        begin = max(start - period, splits[number - 1][1] if number else time[0])
        end = min(stop + period, splits[number][0] if number < len(splits) else time[-1])
        lo = int(np.searchsorted(time, begin, side="left"))
        hi = int(np.searchsorted(time, end, side="right")) - 1
        if segments:
            lo = max(lo, segments[-1][1] + 1)
        inside = decided[(decided >= lo) & (decided <= hi)]
        if len(inside):
            lo, hi = int(inside[0]), int(inside[-1])
        segments.append((lo, hi, frequency))
    return segments


def read_timeseries_csv(path, settle_s=SweepSettings.settle_s):
    """Read a stepped-sine time series and cut it into one :class:`SineRecord` per sine.

    Header (any order): ``time,i_q,theta_2,tau_s`` (s, A, rad, N.m), and
    optionally ``freq_hz`` (Hz), ``segment``, ``amplitude_nm``.  ``time``
    must increase.

    * With ``freq_hz``, the commanded frequency of the sine running at each
      sample (0 marks samples outside any sine, which are skipped), a sine
      test is a maximal run of consecutive rows with the same ``freq_hz``
      (and the same ``segment``, when given: use it when two tests at one
      frequency follow each other).
    * Without it, the sines are found in the current (:func:`sine_segments`):
      a new test starts where the frequency steps, or after a pause (a gap
      in time, or the current near zero, of a tenth of a period or more);
      two tests at the same frequency need such a pause between them.

    In each test the first ``settle_s`` seconds are transient; the rest must
    hold at least 2 whole periods.

    Raises
    ------
    cosim.cliargs.UsageError
        Naming the file, the line(s) and the problem.
    """
    rows, present = _read_table(path, TIMESERIES_COLUMNS, TIMESERIES_OPTIONAL)
    previous = None
    for line, row in rows:
        if row.get("freq_hz", 0.0) < 0.0:
            raise UsageError(f"{_where(path, line)}: column freq_hz: {row['freq_hz']!r} must be >= 0 "
                             "(0 marks samples outside any sine)")
        if previous is not None and not row["time"] > previous:
            raise UsageError(f"{_where(path, line)}: column time: {row['time']!r} does not increase "
                             f"(the line before has {previous!r})")
        previous = row["time"]
    if "freq_hz" in present:
        segments = []
        key = None
        for line, row in rows:
            this = (row["freq_hz"], row.get("segment"))
            if this != key:
                segments.append([])
                key = this
            if row["freq_hz"] > 0.0:
                segments[-1].append((line, row))
        segments = [(s, s[0][1]["freq_hz"]) for s in segments if s]
    else:
        found = sine_segments([r["time"] for _, r in rows], [r["i_q"] for _, r in rows])
        segments = [(rows[lo:hi + 1], frequency) for lo, hi, frequency in found]
    records = []
    for segment, frequency in segments:
        first, last = segment[0][0], segment[-1][0]
        data = np.array([[r["time"], r["i_q"], r["theta_2"], r["tau_s"]] for _, r in segment], dtype=float)
        length = data[-1, 0] - data[0, 0]
        if length - settle_s < 2.0 / frequency - 1e-9 * length:
            raise UsageError(
                f"{path}: lines {first}-{last}: the sine at {frequency:g} Hz lasts {length:.4g} s, less than "
                f"the settling time {settle_s:g} s plus 2 periods ({2.0 / frequency:.4g} s); "
                "record longer or pass a shorter --settle")
        amplitude = segment[0][1].get("amplitude_nm", float("nan"))
        record = SineRecord(frequency, amplitude, data[:, 0], data[:, 1], data[:, 2], data[:, 3], settle_s)
        try:
            frf_point(record)
        except ValueError as error:
            raise UsageError(f"{path}: lines {first}-{last}: {error}") from None
        records.append(record)
    frequencies = [r.frequency_hz for r in records]
    if "freq_hz" in present:
        _enough_frequencies(path, rows, frequencies, "sine frequencies (freq_hz > 0)")
    else:
        # Estimates of one commanded frequency differ in the last digits: one within 1 %.
        distinct, last = [], None
        for frequency in sorted(frequencies):
            if last is None or frequency > 1.01 * last:
                distinct.append(frequency)
            last = frequency
        _enough_frequencies(path, rows, distinct, "sine frequencies found in i_q")
    return records


def write_timeseries_csv(path, records, pause_s=0.0):
    """Write records one after another in the format :func:`read_timeseries_csv` reads.

    Each record's time is shifted to follow the previous one; each gets a
    ``segment`` number and its ``amplitude_nm``.
    """
    offset = 0.0
    with open(path, "w", newline="") as handle:
        handle.write("time,i_q,theta_2,tau_s,freq_hz,amplitude_nm,segment\n")
        for number, record in enumerate(records, start=1):
            t = record.time - record.time[0] + offset
            tail = f",{record.frequency_hz:.10g},{record.amplitude_nm:.10g},{number}\n"
            for values in zip(t, record.i_q, record.theta_2, record.tau_s):
                handle.write(",".join(f"{v:.12g}" for v in values) + tail)
            step = float(np.median(np.diff(record.time))) if len(record.time) > 1 else 1.0
            offset = t[-1] + step + pause_s


# --------------------------------------------------------------------------- plots

_TICKS_HZ = (0.1, 0.2, 0.5, 1, 2, 3, 5, 7, 10, 15, 20, 30, 50, 100, 200, 500, 1000)


def plot_identification(result, frf, out_dir):
    """The paper's Figs. 3 and 4 (and eq. 11's fit): measured against fitted magnitude.

    Writes ``fig3_theta2_per_tau_s.png`` (eq. 13, stage 1),
    ``fig4_tau_s_per_iq.png`` (eq. 12, not fitted: a check) and
    ``theta2_per_iq.png`` (eq. 11, stage 2), in dB over log frequency.

    Returns
    -------
    list of pathlib.Path
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    low, high = float(np.min(frf.freq_hz)), float(np.max(frf.freq_hz))
    dense = np.geomspace(low, high, 600)
    model = result.model(dense)
    fitted = (f"J1 = {result.J1:.4g}, C1 = {result.C1:.4g}, J2 = {result.J2:.4g}, C2 = {result.C2:.4g}, "
              f"K = {result.K:.5g}")
    figures = [
        ("fig3_theta2_per_tau_s.png", "mag_theta2_per_tau_s", "|theta_2 / tau_s|  (dB re 1 rad/N.m)",
         "Fig. 3: theta_2/tau_s, eq. 13 (stage 1: J1, C1)"),
        ("fig4_tau_s_per_iq.png", "mag_tau_s_per_iq", "|tau_s / i_q|  (dB re 1 N.m/A)",
         "Fig. 4: tau_s/i_q, eq. 12 (not fitted)"),
        ("theta2_per_iq.png", "mag_theta2_per_iq", "|theta_2 / i_q|  (dB re 1 rad/A)",
         "theta_2/i_q, eq. 11 (stage 2: J2, C2)"),
    ]
    written = []
    for name, attribute, ylabel, title in figures:
        fig, ax = plt.subplots(figsize=(7.0, 4.5))
        amplitudes = frf.amplitude_nm
        measured = getattr(frf, attribute)
        if amplitudes is not None and np.all(np.isfinite(amplitudes)):
            for amplitude in np.unique(amplitudes):
                pick = amplitudes == amplitude
                ax.semilogx(frf.freq_hz[pick], 20 * np.log10(measured[pick]), "o", ms=3.5, mfc="none",
                            label=f"measured, {amplitude:g} N.m")
        else:
            ax.semilogx(frf.freq_hz, 20 * np.log10(measured), "o", ms=3.5, mfc="none", label="measured")
        ax.semilogx(dense, 20 * np.log10(getattr(model, attribute)), "-", lw=1.5, label="fitted model")
        ticks = [t for t in _TICKS_HZ if 0.98 * low <= t <= 1.02 * high]
        if len(ticks) >= 2:
            ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
            ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("frequency (Hz)")
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        fig.text(0.01, 0.01, fitted, fontsize=7)
        fig.tight_layout(rect=(0, 0.03, 1, 1))
        path = out_dir / name
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    return written
