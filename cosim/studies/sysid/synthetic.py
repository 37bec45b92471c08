"""The synthetic identification in one call: sine tests on the plant core, then the two-stage fit."""

from cosim.studies.sysid.experiment import (
    CoreSineRunner,
    SweepSettings,
    run_experiment,
    synthetic_plant_parameters,
    table_ii_frequencies,
)
from cosim.studies.sysid.fit import identify
from cosim.studies.sysid.model import K_M

__all__ = ["identify_synthetic"]

#: The parameters the fit estimates.
FITTED = ("J1", "C1", "J2", "C2")


def identify_synthetic(plant=None, count=51, amplitudes_nm=(5.0, 7.0, 9.0), noise=0.01, seed=0,
                       step_s=None, settle_s=None, K_m=K_M):
    """Identify the plant core from simulated sine tests, as ``eps-cosim identify --synthetic --runner core``.

    Parameters
    ----------
    plant : dict, optional
        Plant parameter overrides (``J1``, ``C1``, ``J2``, ``C2``, ``K``,
        ``F_c``, ...) of the simulated plant; see
        :func:`~cosim.studies.sysid.synthetic_plant_parameters` for the defaults.
    count : int
        Number of frequencies of Table II's range (>= 5).
    amplitudes_nm : sequence of float
        Excitation amplitudes as assist torque, N.m.
    noise : float
        Relative measurement noise (0 for none).
    seed : int
        Seed of the noise.
    step_s, settle_s : float, optional
        Sample step and settling time of each test, s (default
        :class:`~cosim.studies.sysid.SweepSettings`'s).
    K_m : float
        Motor torque constant, N.m/A.

    Returns
    -------
    fit : Identification
        ``J1``, ``C1``, ``J2``, ``C2`` with their standard deviations.
    frf : FrequencyResponse
        The measured magnitudes the fit used.
    truth : dict
        The simulated plant's values of the fitted parameters.

    Raises
    ------
    ValueError
        For a bad plant parameter, or a fit that fails.
    """
    plant = dict(plant or {})
    defaults = SweepSettings()
    settings = SweepSettings(step_s=defaults.step_s if step_s is None else float(step_s),
                             settle_s=defaults.settle_s if settle_s is None else float(settle_s))
    frf = run_experiment(CoreSineRunner(plant, K_m), table_ii_frequencies(count), list(amplitudes_nm), settings,
                         noise, seed)
    truth = synthetic_plant_parameters(plant)
    fit = identify(frf, truth["K"], K_m)
    return fit, frf, {name: truth[name] for name in FITTED}
