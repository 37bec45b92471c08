"""System identification of the two-mass plant from sine tests (paper Sec. II-B).

model
    The linear model (eqs. 11-13) and :class:`FrequencyResponse`.
experiment
    The Table II sine tests and the runners that perform them on the core,
    the plant FMU, or the co-simulation master.
fit
    The two-stage fit of ``J1``, ``C1``, then ``J2``, ``C2`` (:func:`identify`).
files
    FRF and time-series CSV files.
plots
    Measured against fitted magnitudes.
synthetic
    Simulated sine tests and the fit in one call (:func:`identify_synthetic`).
"""

from cosim.studies.sysid.experiment import (
                         CoreSineRunner,
                         FmuSineRunner,
                         MasterSineRunner,
                         SineRecord,
                         SweepSettings,
                         add_noise,
                         fit_sine,
                         frf_from_records,
                         frf_point,
                         run_experiment,
                         sine_command,
                         synthetic_plant_parameters,
                         table_ii_frequencies,
)
from cosim.studies.sysid.files import (
                         FRF_COLUMNS,
                         TIMESERIES_COLUMNS,
                         TIMESERIES_OPTIONAL,
                         read_frf_csv,
                         read_timeseries_csv,
                         sine_segments,
                         write_frf_csv,
                         write_timeseries_csv,
)
from cosim.studies.sysid.fit import BOUNDS, Identification, StageFit, fit_column, fit_wheel, identify
from cosim.studies.sysid.model import K_M, FrequencyResponse, model_frf, tau_s_per_iq, theta2_per_iq, theta2_per_tau_s
from cosim.studies.sysid.plots import plot_identification
from cosim.studies.sysid.synthetic import identify_synthetic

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
    "identify_synthetic",
    "read_frf_csv",
    "write_frf_csv",
    "read_timeseries_csv",
    "write_timeseries_csv",
    "frf_from_records",
    "plot_identification",
]
