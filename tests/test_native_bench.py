"""The benchmark measures the native co-simulation, the pythonfmu one and the plain-C loop (nothing timed)."""

import numpy as np
import pytest

from cosim.scenarios.plain import run_plain
from cosim.scenarios.runner import run_scenario
from cosim.studies.bench import measure, report


def test_bench_measures_native_pythonfmu_and_plain_c_and_reports_the_ratios():
    results = measure(repeat=1, stop_time=0.02, libcosim=False)
    for name in ("native_cosim", "native_cosim_python_loop", "pythonfmu_cosim", "plain_c"):
        assert results[name] > 0.0, name
    text = report(results)
    for words in ("native FMUs (C), master's C loop", "pythonfmu FMUs", "plain C loop, no FMI",
                  "native >= 10x faster than pythonfmu", "native within 5x of the plain C loop"):
        assert words in text


@pytest.mark.parametrize("scenario, controller, params", [
    ("parking", 4, None), ("parking", 1, None), ("driving", None, {"driver": {"manoeuvre": 4, "frequency": 0.7}}),
    ("parking", 2, {"driver": {"angle_table": "0,0; 0.3,1; 0.5,1; 0.9,-0.5"}, "plant": {"h_max": 3e-5}}),
])
def test_plain_c_loop_equals_the_cores_bit_for_bit(scenario, controller, params):
    """The benchmark's floor is the same model: its tau_s is the cores' (a diverging run up to the limit)."""
    plain = run_plain(scenario, controller=controller, params=params, stop_time=1.0)
    cores = run_scenario(scenario, controller=controller, params=params, fmus=(), stop_time=1.0)
    expected = cores.data["plant.tau_s"][1:]
    assert len(plain) >= len(expected)
    assert np.array_equal(plain[:len(expected)], expected)
