"""The two-stage fit (cosim/studies/sysid/fit.py).

Expectations are independent of the code under test: the frequency responses
come from a state-space model written here from the plant's equations, and
the true parameters are the ones the data were made with.
"""

import json

import numpy as np
import pytest
from sysid_helpers import FITTED, relative_errors, run_cli, state_space_frf, write_csv

from cosim.base.paper import EQ14, TABLE_II
from cosim.studies import sysid


def random_plant(rng):
    """A plausible column EPS: about +-40 % around eq. 14, antiresonance inside the sweep."""
    return dict(K=rng.uniform(100.0, 200.0), J1=rng.uniform(0.03, 0.06), C1=rng.uniform(0.15, 0.4),
                J2=rng.uniform(0.07, 0.16), C2=rng.uniform(0.8, 2.0))


def test_frf_files_of_random_plants_are_recovered(tmp_path, capsys):
    rng = np.random.default_rng(2017)
    freq = np.tile(sysid.table_ii_frequencies(), 3)  # three amplitudes per frequency, as Table II
    for trial in range(6):
        plant = random_plant(rng)
        K_m = rng.uniform(0.5, 1.5)
        mags = state_space_frf(freq, **plant, K_m=K_m)
        # 1 % multiplicative measurement noise on every magnitude.
        noisy = [m * np.exp(rng.normal(0.0, 0.01, m.size)) for m in mags]
        path = write_csv(tmp_path / f"plant{trial}.csv", sysid.FRF_COLUMNS, zip(freq, *noisy))
        status, out, err = run_cli(capsys, "--frf", path, "--param", f"plant.K={plant['K']!r}",
                                   "--km", repr(K_m), "--json")
        assert status == 0, err
        found = json.loads(out)
        assert found["K"] == pytest.approx(plant["K"]) and found["K_m"] == pytest.approx(K_m)
        for name, error in relative_errors(found, plant).items():
            assert abs(error) < 0.02, (trial, name, error, plant)
        # The residual is the noise level (1 % in ln units), not a misfit.
        assert 0.005 < found["residual"] < 0.02


def test_uncertainty_matches_the_scatter():
    rng = np.random.default_rng(5)
    freq = sysid.table_ii_frequencies()
    exact = state_space_frf(freq, **EQ14, K_m=TABLE_II["K_m"])
    estimates, stds = [], []
    for _ in range(30):
        noisy = [m * np.exp(rng.normal(0.0, 0.02, m.size)) for m in exact]
        result = sysid.identify(sysid.FrequencyResponse(freq, *noisy), K=EQ14["K"])
        estimates.append([result.parameters[n] for n in FITTED])
        stds.append([result.std[n] for n in FITTED])
    estimates, stds = np.array(estimates), np.array(stds)
    scatter = estimates.std(axis=0, ddof=1)
    predicted = stds.mean(axis=0)
    # 30 samples: the sample standard deviation is within about +-35 % of the true one.
    np.testing.assert_array_less(0.6 * predicted, scatter)
    np.testing.assert_array_less(scatter, 1.6 * predicted)
    inside = np.abs(estimates - np.array([EQ14[n] for n in FITTED])) < 2.0 * stds
    assert np.all(inside.mean(axis=0) >= 0.8)


def test_log_fit_finds_a_plant_far_from_the_defaults():
    plant = dict(K=90.0, J1=0.02, C1=0.05, J2=0.6, C2=6.0)
    freq = sysid.table_ii_frequencies(40)
    mags = state_space_frf(freq, **plant, K_m=1.2)
    result = sysid.identify(sysid.FrequencyResponse(freq, *mags), K=plant["K"], K_m=1.2)
    for name, error in relative_errors(result.parameters, plant).items():
        assert abs(error) < 1e-6, (name, error)
