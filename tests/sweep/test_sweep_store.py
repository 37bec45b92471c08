"""The sweep's result table as MAT and Parquet files (cosim/studies/sweep/store.py), round-tripped."""

import math

import numpy as np
import pytest

from cosim.cli.main import main
from cosim.studies.sweep import read_samples, store

ARGS = ["sweep", "--controller", "2", "--spread", "plant.J1=20%", "--spread", "plant.C2=30%", "--samples", "6",
        "--quiet"]


def _same(a, b):
    return (a is None and b is None) or a == b or (isinstance(a, float) and isinstance(b, float)
                                                   and math.isnan(a) and math.isnan(b))


def test_mat_results_hold_every_column_of_samples_csv(tmp_path, capsys):
    from scipy.io import loadmat

    out = tmp_path / "s"
    assert main([*ARGS, "--format", "mat", "--out", str(out)]) == 0
    assert "samples.mat" in capsys.readouterr().out
    rows = read_samples(out / "samples.csv")
    mat = loadmat(out / "samples.mat")
    columns = [str(name[0]) for name in mat["column_names"].ravel()]
    assert columns == list(rows[0])
    for column in columns:
        values = mat[column.replace(".", "_")].ravel()
        assert len(values) == len(rows) == 6
        for row, value in zip(rows, values):
            if column in ("status", "error"):
                got = str(value[0]) if value.size else ""
                assert got == (row[column] or "")
            elif row[column] is None:
                assert np.isnan(value)
            else:
                assert value == float(row[column]), column  # bit for bit, booleans as 1/0


def test_parquet_results_round_trip(tmp_path):
    pyarrow_parquet = pytest.importorskip("pyarrow.parquet")
    out = tmp_path / "s"
    assert main([*ARGS, "--format", "parquet", "--out", str(out)]) == 0
    rows = read_samples(out / "samples.csv")
    table = pyarrow_parquet.read_table(out / "samples.parquet").to_pylist()
    assert len(table) == len(rows) == 6
    for got, row in zip(table, rows):
        assert list(got) == list(row)
        assert all(_same(got[c], row[c]) for c in row), (got, row)


def test_parquet_without_pyarrow_is_a_usage_error(tmp_path, monkeypatch, capsys):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "pyarrow" else real(name, *a))
    assert main([*ARGS, "--format", "parquet", "--out", str(tmp_path / "never")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--format parquet: " in err and "needs pyarrow, which is not installed" in err
    assert not (tmp_path / "never").exists()


def test_cosim_columns_keep_missing_values_missing(tmp_path):
    """Text and missing values of the co-simulation columns (a failed car) in both formats."""
    pyarrow_parquet = pytest.importorskip("pyarrow.parquet")
    from scipy.io import loadmat

    columns = ("sample", "plant.J1", "pm_deg", "status", "diverged", "vibration_index", "error")
    rows = [{"sample": 0, "plant.J1": 0.04, "pm_deg": 40.0, "status": "completed", "diverged": False,
             "vibration_index": 0.1, "error": None},
            {"sample": 1, "plant.J1": 0.05, "pm_deg": None, "status": None, "diverged": None,
             "vibration_index": None, "error": "RuntimeError: broken"}]
    store.write_table(tmp_path / "t.parquet", rows, columns, "parquet")
    assert pyarrow_parquet.read_table(tmp_path / "t.parquet").to_pylist() == rows
    store.write_table(tmp_path / "t.mat", rows, columns, "mat")
    mat = loadmat(tmp_path / "t.mat")
    assert np.isnan(mat["vibration_index"][1, 0]) and mat["diverged"][0, 0] == 0.0
    assert str(mat["error"][1, 0][0]) == "RuntimeError: broken" and mat["error"][0, 0].size == 0


def test_a_resume_computes_again_the_rows_edited_by_hand(tmp_path, capsys):
    out = tmp_path / "s"
    assert main([*ARGS, "--no-plot", "--out", str(out)]) == 0
    path = out / "samples.csv"
    original = path.read_text()
    before = read_samples(path)
    lines = original.splitlines()
    header = lines[0].split(",")
    assert header[-1] == store.CHECK_COLUMN
    fields = lines[2].split(",")
    fields[header.index("pm_deg")] = "-999.0"  # a hand edit of sample 1's phase margin
    path.write_text("\n".join([*lines[:2], ",".join(fields), *lines[3:]]) + "\n")
    capsys.readouterr()
    assert main([*ARGS, "--no-plot", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "1 row(s) of" in err and "no longer match their check" in err and "sample(s) 1" in err
    after = sorted(read_samples(path), key=lambda row: row["sample"])
    assert all(row["pm_deg"] != -999.0 for row in after)
    assert [row["pm_deg"] for row in after] == [row["pm_deg"] for row in sorted(before, key=lambda r: r["sample"])]
    import json

    summary = json.loads((out / "summary.json").read_text())
    assert summary["resumed"] == 5 and summary["computed_now"] == 1
