"""Constants and helpers of the sweep tests: the co-simulated sweep they all agree on."""

import csv

from cosim.base.paper import TABLE_IV
from cosim.studies.sweep import SweepSpec

WAIT = 240  # s: the longest any single wait here may take before the test fails (a loaded 2-core machine)

# The cosim sweep that the interrupted and resumed local-cluster runs, the remote-cluster run
# and the in-process evaluation must all agree on, sample by sample.
SAMPLES = 32
COSIM_ARGS = ["--controller", "3", "--spread", "plant.J1=10%", "--spread", "plant.C2=20%",
              "--spread", "tire.K_tire_park=20%", "--samples", str(SAMPLES), "--seed", "7", "--cosim",
              "--stop-time", "0.05"]


def cosim_spec():
    return SweepSpec.create(TABLE_IV[3], {"plant.J1": 0.1, "plant.C2": 0.2, "tire.K_tire_park": 0.2},
                            samples=SAMPLES, seed=7, cosim=True, stop_time=0.05, controller=3)


def read_rows(path):
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def by_sample(rows):
    return {int(row["sample"]): row for row in rows}
