"""The summary of a sweep (cosim/sweep/summary.py)."""

import math

from cosim import sweep
from cosim.analysis import analyze
from cosim.paper import TABLE_IV
from cosim.sweep import SweepSpec


def test_summary_counts_samples_that_fail():
    spec = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1}, samples=3)
    good = {"sample": 0, "plant.J1": 0.044, "pm_deg": 10.0, "gm_db": 5.0, "hinf_tzw": 0.9, "condition_1": True,
            "condition_2": True, "closed_loop_stable": True, "error": None}
    bad = {**good, "pm_deg": -3.0, "gm_db": -1.0, "hinf_tzw": 2.0, "condition_1": False, "condition_2": False,
           "sample": 1, "plant.J1": 0.047}
    broken = {**dict.fromkeys(good), "sample": 2, "plant.J1": 0.041, "error": "ValueError: boom"}
    summary = sweep.summarize(spec, [good, bad, broken])
    assert summary["errors"] == 1 and summary["finished"] == 3
    assert summary["fractions"]["condition_1"] == 0.5 and summary["fractions"]["both"] == 0.5
    assert summary["worst"]["pm_deg"][0]["sample"] == 1 and summary["worst"]["hinf_tzw"][0]["sample"] == 1
    assert math.isclose(summary["nominal"]["pm_deg"], analyze(TABLE_IV[4]).pm_deg)
