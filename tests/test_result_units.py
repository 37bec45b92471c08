"""Issue 33.6 (part): every result file gives its columns' units, from the declarations.

CSV: the companion ``result.units.csv`` (fmpy's read_csv still reads ``result.csv``); MAT: a
``units`` struct; Parquet: each field's metadata. Under ``--system`` the columns keep their
names (``system.tau_s``) and the companion says what each stands for (``plant.tau_s``).
"""

import csv

import pytest
from fmpy.util import read_csv

from cosim.models import SPECS
from cosim.scenarios.runner import run_scenario


def _declared(name):
    if name == "time":
        return "s"
    instance, variable = name.split(".", 1)
    return next(var.unit for var in SPECS[instance].variables if var.name == variable)


def test_the_csv_has_a_units_companion_and_still_reads_with_fmpy(tmp_path):
    run_scenario("parking", fmus=(), stop_time=0.01, out_dir=tmp_path, plot=False)
    names = read_csv(str(tmp_path / "result.csv")).dtype.names
    with open(tmp_path / "result.units.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert [row["name"] for row in rows] == list(names)
    assert all(row["unit"] == _declared(row["name"]) for row in rows)
    assert {row["name"]: row["unit"] for row in rows}["plant.tau_s"] == "N.m"
    assert {row["separate_name"] for row in rows} == {""}


def test_the_mat_file_has_a_units_struct(tmp_path):
    from scipy.io import loadmat

    run_scenario("parking", fmus=(), stop_time=0.01, out_dir=tmp_path, plot=False, output_format="mat")
    found = loadmat(str(tmp_path / "result.mat"), squeeze_me=True)
    units = found["units"]
    names = ["time", *found["signal_names"]]
    assert set(units.dtype.names) == {name.replace(".", "_") for name in names}
    for name in names:
        assert str(units[name.replace(".", "_")]) == _declared(name), name


def test_the_parquet_fields_carry_their_unit(tmp_path):
    parquet = pytest.importorskip("pyarrow.parquet")
    run_scenario("parking", fmus=(), stop_time=0.01, out_dir=tmp_path, plot=False, output_format="parquet")
    schema = parquet.read_schema(str(tmp_path / "result.parquet"))
    for field in schema:
        assert field.metadata[b"unit"].decode() == _declared(field.name), field.name


def test_under_system_the_names_are_kept_and_the_companion_maps_them(tmp_path):
    run_scenario("parking", fmus=(), stop_time=0.01, out_dir=tmp_path, plot=False, system=True)
    with open(tmp_path / "result.units.csv", newline="") as handle:
        rows = {row["name"]: row for row in csv.DictReader(handle)}
    assert "system.tau_s" in rows and "plant.tau_s" not in rows
    assert rows["system.tau_s"]["separate_name"] == "plant.tau_s"
    assert rows["system.tau_a_ref"]["separate_name"] == "controller.tau_a_ref"
    assert rows["system.tau_s_vib"]["separate_name"] == "" and rows["system.tau_s_vib"]["unit"] == "N.m"
    assert rows["tire.tau_l"]["separate_name"] == ""
