"""The result store of a sweep (``samples.csv``, ``sweep.json``) and resuming it.

``samples.csv`` gets one row per finished sample, appended and flushed as
batches complete, so an interrupted sweep keeps what it finished; a later
run with the same specification (``sweep.json``) computes only the others.

Files in the output folder: ``sweep.json`` (the specification),
``samples.csv`` (columns ``sample``, the spread parameters,
:data:`~cosim.studies.sweep.spec.ANALYSIS_COLUMNS`, with ``cosim``
:data:`~cosim.studies.sweep.spec.COSIM_COLUMNS`, ``error``, and ``check``: a hash of the row's other
fields, so that a resume computes again a row that was edited), ``summary.json``
(:func:`~cosim.studies.sweep.summary.summarize`) and the PNG plots
(:func:`~cosim.studies.sweep.summary.plot_sweep`).
"""

import csv
import hashlib
import json
import os
import sys
from pathlib import Path

import numpy as np

from cosim.studies.sweep.spec import SweepError, code_fingerprint, generate_samples

_BOOL_COLUMNS = {"condition_1", "condition_2", "closed_loop_stable", "tzw_stable", "diverged", "vibrates"}
_TEXT_COLUMNS = {"status", "error"}
_SPEC_FILE = "sweep.json"
_SAMPLES_FILE = "samples.csv"
_SUMMARY_FILE = "summary.json"
_PLOT_FILES = ("hist_pm.png", "hist_gm.png", "hist_hinf.png", "vibration_vs_hinf.png")

#: The sweep's result table is always ``samples.csv`` (what a resume reads); with
#: ``--format`` also ``samples.mat`` or ``samples.parquet``: the formats of a run's result file,
#: :data:`cosim.master.fixed_step.FORMATS`.


def _format(value):
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return "True" if value else "False"
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    return str(value)


def _parse(column, text):
    if column == "sample":
        return int(text)
    if text == "":
        return None
    if column in _TEXT_COLUMNS:
        return text
    if column in _BOOL_COLUMNS:
        if text not in ("True", "False"):
            raise ValueError(f"{column}: {text!r} is not True or False")
        return text == "True"
    return float(text)


#: The last column of ``samples.csv``: the row's check (not one of the sweep's columns).
CHECK_COLUMN = "check"


def _check(fields):
    """The check of a row's text fields: the first 16 hex digits of their SHA-256."""
    return hashlib.sha256("\x1f".join(fields).encode()).hexdigest()[:16]


def _csv_row(row, columns):
    fields = [_format(row.get(column)) for column in columns]
    return fields + [_check(fields)]


def _read_raw(path):
    try:
        with open(path, newline="", encoding="utf-8") as file:
            return file.read()
    except UnicodeDecodeError as error:
        raise SweepError(f"{path} is not a text CSV file (byte {error.start} is not UTF-8); give --fresh to "
                         "replace the sweep") from None


def read_samples(path, columns=None, edited=None):
    """The valid rows of a ``samples.csv``, as dicts (file order), without their check.

    Rows that do not parse (a line cut short by an interruption) or whose
    check does not match their fields (edited by hand) are left out; with
    ``edited`` (a list), the sample numbers of the latter are appended to it.

    Parameters
    ----------
    path : path-like
    columns : sequence of str, optional
        Expected columns (before the check); a different header raises :class:`SweepError`.

    Returns
    -------
    list of dict
    """
    path = Path(path)
    lines = _read_raw(path).split("\n")
    lines = [line[:-1] if line.endswith("\r") else line for line in lines[:-1]]  # the last is cut short or ""
    if not lines:
        return []
    reader = csv.reader(lines)
    header = next(reader)
    if header[-1:] != [CHECK_COLUMN] or (columns is not None and tuple(header[:-1]) != tuple(columns)):
        raise SweepError(f"{path} has columns {', '.join(header)}, not those of this sweep")
    header = header[:-1]
    rows = []
    for record in reader:
        if len(record) != len(header) + 1:
            continue
        try:
            row = {column: _parse(column, value) for column, value in zip(header, record)}
        except ValueError:
            continue
        if record[-1] != _check(record[:-1]):
            if edited is not None:
                edited.append(row["sample"])
            continue
        rows.append(row)
    return rows


class _CsvAppender:
    def __init__(self, path, columns):
        self.path = Path(path)
        self.columns = list(columns)
        self.rows = []  # the rows written by this appender
        new = not self.path.exists() or self.path.stat().st_size == 0
        self.file = open(self.path, "a", newline="")
        self.writer = csv.writer(self.file, lineterminator="\n")
        if new:
            self.writer.writerow([*self.columns, CHECK_COLUMN])
            self.file.flush()

    def write(self, rows):
        for row in rows:
            self.writer.writerow(_csv_row(row, self.columns))
        self.file.flush()
        self.rows.extend(rows)

    def close(self):
        self.file.close()


def keep_results(found, rows, wanted, appender, bar):
    """Take the rows ``found`` that ``wanted`` still needs: into the file, into ``rows``, onto the bar."""
    found = found[:max(0, wanted - len(rows))]
    appender.write(found)
    rows.extend(found)
    bar.update(len(found))


def _rewrite(path, columns, rows):
    partial = path.with_name(path.name + ".part")
    with open(partial, "w", newline="") as file:
        writer = csv.writer(file, lineterminator="\n")
        writer.writerow([*columns, CHECK_COLUMN])
        for row in rows:
            writer.writerow(_csv_row(row, columns))
    os.replace(partial, path)


def _prepare_folder(spec, out, fresh):
    """Check ``out`` against ``spec``; return the finished rows that belong to this sweep."""
    out.mkdir(parents=True, exist_ok=True)
    spec_path, csv_path = out / _SPEC_FILE, out / _SAMPLES_FILE
    if fresh:
        for name in (_SPEC_FILE, _SAMPLES_FILE, _SUMMARY_FILE, *_PLOT_FILES, "samples.mat", "samples.parquet"):
            if (out / name).exists():
                (out / name).unlink()
    finished = []
    if spec_path.exists():
        try:
            old = json.loads(spec_path.read_text())
        except ValueError:
            raise SweepError(f"{spec_path} is not readable JSON; give --fresh to replace the sweep in {out}") from None
        mine = spec.identity()
        theirs = {key: old.get(key) for key in mine}
        if theirs != mine:
            differ = ", ".join(key for key in mine if theirs[key] != mine[key])
            raise SweepError(f"{out} holds a different sweep (it differs in: {differ}); "
                             "give another --out, or --fresh to replace it")
        if old.get("code_fingerprint") != code_fingerprint():
            print(f"eps-cosim: warning: the samples in {csv_path} were computed by other eps-cosim sources "
                  f"({old.get('code_fingerprint')}, now {code_fingerprint()})", file=sys.stderr)
        if csv_path.exists():
            edited = []
            rows = read_samples(csv_path, spec.columns, edited)
            if edited:
                print(f"eps-cosim: warning: {len(edited)} row(s) of {csv_path} no longer match their check "
                      f"(edited by hand?), sample(s) {', '.join(map(str, sorted(set(edited))[:10]))}"
                      f"{' ...' if len(set(edited)) > 10 else ''}: computed again", file=sys.stderr)
            candidates = sorted({row['sample'] for row in rows if 0 <= row['sample'] < spec.samples})
            values = dict(zip(candidates, generate_samples(spec, candidates)))
            seen = set()
            for row in rows:
                i = row["sample"]
                if i in seen or not 0 <= i < spec.samples:
                    continue
                if row.get("error") is not None:
                    continue  # a car that failed to evaluate is computed again
                if any(row[t] != values[i][j] for j, t in enumerate(spec.targets)):
                    raise SweepError(f"{csv_path}: sample {i} has other parameter values than this sweep draws; "
                                     "give --fresh to replace it")
                seen.add(i)
                finished.append(row)
            raw = _read_raw(csv_path)
            expected = 1 + len(rows)
            if edited or len(finished) != len(rows) or raw.count("\n") != expected or not raw.endswith("\n"):
                _rewrite(csv_path, spec.columns, finished)
    elif csv_path.exists():
        raise SweepError(f"{csv_path} exists without {spec_path}: give another --out, or --fresh to replace it")
    spec_path.write_text(json.dumps(spec.to_dict(), indent=2) + "\n")
    return finished


def check_format(output_format):
    """Raise SweepError when ``output_format`` cannot be written here (Parquet without pyarrow).

    The run's rule (:func:`cosim.master.fixed_step.check_format`), as a sweep error.
    """
    from cosim.base.errors import ConfigurationError
    from cosim.master.fixed_step import check_format as check

    try:
        check(output_format)
    except ConfigurationError as error:
        raise SweepError(f"--format {output_format}: {error}") from None


def write_table(path, rows, columns, output_format):
    """Write the sweep's rows (dicts, by sample) as a MAT or Parquet file; the path written.

    MAT (``scipy.io.savemat``, version 5): one column vector per column, named
    without dots (numbers and booleans as doubles, a missing value as
    NaN; ``status`` and ``error`` as cell arrays of strings, ``''`` when
    missing), and ``column_names``, the columns' own names.  Parquet: one
    column each, ``sample`` int64, booleans as booleans, text as strings, a
    missing value as null.
    """
    path = Path(path)
    partial = path.with_name(path.name + ".part")
    if output_format == "mat":
        from scipy.io import savemat

        from cosim.master.fixed_step import _mat_name  # the run's MAT names: plant.J1 -> plant_J1

        variables = {}
        for column in columns:
            values = [row.get(column) for row in rows]
            if column in _TEXT_COLUMNS:
                variables[_mat_name(column)] = np.array(["" if v is None else v for v in values], dtype=object)
            else:
                variables[_mat_name(column)] = np.array([np.nan if v is None else float(v) for v in values])
        variables["column_names"] = np.array(list(columns), dtype=object)
        with open(partial, "wb") as file:
            savemat(file, variables, oned_as="column")
    elif output_format == "parquet":
        import pyarrow
        import pyarrow.parquet

        def kind(column):
            if column == "sample":
                return pyarrow.int64()
            if column in _TEXT_COLUMNS:
                return pyarrow.string()
            if column in _BOOL_COLUMNS:
                return pyarrow.bool_()
            return pyarrow.float64()

        table = pyarrow.table({column: pyarrow.array([row.get(column) for row in rows], type=kind(column))
                               for column in columns})
        pyarrow.parquet.write_table(table, str(partial))
    else:
        raise SweepError(f"format {output_format!r} is not one of mat, parquet")
    os.replace(partial, path)
    return path
