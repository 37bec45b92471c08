"""The sine-test experiment of the identification (paper Table II), and the runners that perform it.

The experiment, :func:`run_experiment`, takes a *run one sine* callable
``run_sine(frequency_hz, amplitude_nm, duration_s, step_s) -> (time, i_q,
theta_2, tau_s)``, arrays from a fresh start at rest.  :class:`CoreSineRunner`
runs it on :class:`cosim.models.PlantCore`, :class:`FmuSineRunner` on the plant
FMU in a loop of its own, :class:`MasterSineRunner` as a run of the
co-simulation master.  Every runner applies the command :func:`sine_command`.

The details: ``docs/identification.md``, "The sine-test experiment, precisely".
"""

import math
from array import array
from dataclasses import dataclass

import numpy as np

from cosim.base.paper import TABLE_II
from cosim.models import PLANT, PlantCore
from cosim.studies.sysid.model import K_M, FrequencyResponse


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
    cosim.models.ParameterError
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
    of :class:`cosim.master.fixed_step.Master` from rest, recording ``theta_2``,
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
        from cosim.hosting.components import CoreComponent, SignalComponent
        from cosim.hosting.fmu import FmuComponent
        from cosim.master.fixed_step import Master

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
        if result.status == "interrupted":  # Ctrl-C or SIGTERM: the identification stops (130), not fails
            raise KeyboardInterrupt
        if not result.completed:
            raise RuntimeError(f"sine test at {frequency_hz:g} Hz stopped: {result.reason}")
        data = result.data
        return data["time"], data["plant.tau_a"] / self.K_m, data["plant.theta_2"], data["plant.tau_s"]


class FmuSineRunner:
    """``run_sine`` on the EpsPlant FMU, in a loop of its own (no master).

    The FMU is loaded, instantiated and initialised once, through
    :class:`cosim.hosting.fmu.FmuComponent` (the master's way of calling an
    FMU); its state right after initialisation is saved with
    ``fmi2GetFMUstate`` and restored before every sine, so each test starts
    from rest without a new instance (about 3x faster than
    :class:`MasterSineRunner`, which runs the master from a new instance per
    sine).  Use as a context manager, or call :meth:`close`.

    Parameters
    ----------
    fmu_path : path-like
        The EpsPlant FMU (e.g. ``cosim.building.pythonfmu.ensure_fmus()["plant"]``).
    params, K_m
        As for :class:`CoreSineRunner`.

    Raises
    ------
    cosim.models.ParameterError
        When a parameter is out of range (checked before the FMU is loaded).
    cosim.hosting.components.ComponentError
        When the FMU cannot be loaded, or a call fails (with the FMU's log).
    """

    _OUTPUTS = ["theta_2", "tau_s", "tau_a"]

    def __init__(self, fmu_path, params=None, K_m=K_M):
        from cosim.hosting.fmu import FmuComponent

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
        from cosim.hosting.components import ComponentError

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
