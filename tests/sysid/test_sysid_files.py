"""FRF and time-series files, good and bad (cosim/studies/sysid/files.py)."""

import json
import math
import re

import numpy as np
import pytest
from sysid_helpers import relative_errors, run_cli, state_space_frf, write_csv

from cosim.base.paper import EQ14, TABLE_II
from cosim.studies import sysid


def test_timeseries_file_gives_the_same_fit_as_the_records(tmp_path, capsys):
    settings = sysid.SweepSettings(step_s=1e-3, settle_s=1.2, measure_s=0.4)
    frequencies = sysid.table_ii_frequencies(6)
    _, records = sysid.run_experiment(sysid.CoreSineRunner({"C1": 0.3}), frequencies, [7.0], settings,
                                      noise=0.01, seed=4, keep_records=True)
    path = tmp_path / "sweep.csv"
    sysid.write_timeseries_csv(path, records, pause_s=0.05)
    # A rig's file: no segment column, pauses marked freq_hz = 0 between the sines.
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    keep = [i for i, name in enumerate(header) if name not in ("segment", "amplitude_nm")]
    rig = [",".join(header[i] for i in keep)]
    last_time = None
    for line in lines[1:]:
        fields = line.split(",")
        time = float(fields[0])
        if last_time is not None and time - last_time > 0.01:
            rig.append(f"{last_time + 0.02!r},0.001,0.0,0.0,0")  # a pause sample
        rig.append(",".join(fields[i] for i in keep))
        last_time = time
    rig_path = tmp_path / "rig.csv"
    rig_path.write_text("\n".join(rig) + "\n")

    read = sysid.read_timeseries_csv(rig_path, settle_s=1.2)
    assert [r.frequency_hz for r in read] == pytest.approx(list(frequencies))
    direct = sysid.frf_from_records(records)
    from_file = sysid.frf_from_records(read)
    np.testing.assert_allclose(from_file.mag_theta2_per_iq, direct.mag_theta2_per_iq, rtol=1e-8)
    np.testing.assert_allclose(from_file.mag_theta2_per_tau_s, direct.mag_theta2_per_tau_s, rtol=1e-8)

    status, out, err = run_cli(capsys, "--timeseries", rig_path, "--settle", "1.2", "--json",
                               "--write-frf", tmp_path / "frf.csv")
    assert status == 0, err
    found = json.loads(out)
    truth = sysid.synthetic_plant_parameters({"C1": 0.3})
    for name, error in relative_errors(found, truth).items():
        assert abs(error) < 0.02, (name, error)
    again = sysid.read_frf_csv(tmp_path / "frf.csv")
    np.testing.assert_allclose(again.mag_theta2_per_iq, direct.mag_theta2_per_iq, rtol=1e-8)


def test_a_rigs_file_without_frequencies_is_cut_into_its_sines(tmp_path, capsys):
    """The issue's format, time,i_q,theta_2,tau_s: the sines are found in the current."""
    settings = sysid.SweepSettings(step_s=1e-3, settle_s=1.2, measure_s=0.4)
    frequencies = sysid.table_ii_frequencies(6)
    truth = sysid.synthetic_plant_parameters({"C1": 0.3})
    _, records = sysid.run_experiment(sysid.CoreSineRunner({"C1": 0.3}), frequencies, [5.0, 7.0, 9.0], settings,
                                      noise=0.01, seed=4, keep_records=True)
    path = tmp_path / "sweep.csv"
    sysid.write_timeseries_csv(path, records, pause_s=0.05)  # three amplitudes per frequency, a pause between
    bare = tmp_path / "rig.csv"
    bare.write_text("".join(",".join(line.split(",")[:4]) + "\n" for line in path.read_text().splitlines()))
    assert bare.read_text().splitlines()[0] == "time,i_q,theta_2,tau_s"

    read = sysid.read_timeseries_csv(bare, settle_s=1.2)
    assert [r.frequency_hz for r in read] == pytest.approx([r.frequency_hz for r in records], rel=2e-3)
    # Each sine is found whole but for the few samples of its start inside the band around zero.
    for found, written in zip(read, records):
        assert 0 <= len(written.time) - len(found.time) < 0.02 * len(written.time)
    direct, from_file = sysid.frf_from_records(records), sysid.frf_from_records(read)
    np.testing.assert_allclose(from_file.mag_theta2_per_iq, direct.mag_theta2_per_iq, rtol=3e-3)
    np.testing.assert_allclose(from_file.mag_theta2_per_tau_s, direct.mag_theta2_per_tau_s, rtol=3e-3)

    status, out, err = run_cli(capsys, "--timeseries", bare, "--settle", "1.2", "--json")
    assert status == 0, err
    for name, error in relative_errors(json.loads(out), truth).items():
        assert abs(error) < 0.02, (name, error)


def test_sine_segments_splits_where_the_frequency_steps():
    step = 1e-3
    time = np.arange(0.0, 6.0, step)
    frequency = np.where(time < 3.0, 4.0, 7.0)
    phase = np.where(time < 3.0, 2 * np.pi * 4.0 * time, 2 * np.pi * 7.0 * (time - 3.0))
    segments = sysid.sine_segments(time, np.sin(phase))
    assert [round(f, 6) for _, _, f in segments] == [4.0, 7.0]
    (lo_a, hi_a, _), (lo_b, hi_b, _) = segments
    assert time[lo_a] < 0.01 and abs(time[hi_a] - 3.0) < 0.02 and abs(time[lo_b] - 3.0) < 0.02
    assert time[hi_b] > 5.97
    assert np.all(frequency[lo_a:hi_a + 1] == 4.0) and np.all(frequency[lo_b:hi_b + 1] == 7.0)
    assert sysid.sine_segments(time, np.zeros_like(time)) == []


def test_a_file_without_frequencies_and_without_sines_exits_2(tmp_path, capsys):
    rows = [[k * 1e-3, 0.0, 0.0, 0.0] for k in range(2000)]
    path = write_csv(tmp_path / "flat.csv", sysid.TIMESERIES_COLUMNS, rows)
    status, out, err = run_cli(capsys, "--timeseries", path)
    assert status == 2 and str(path) in err and "only 0 distinct sine frequencies found in i_q" in err


GOOD_FRF = [(f, 0.01 / f ** 2, 0.3, 0.01 / f ** 2 / 0.3) for f in (1.0, 2.0, 3.0, 5.0, 8.0, 13.0)]


@pytest.mark.parametrize("header, rows, line, problem", [
    (("freq_hz", "mag_theta2_per_iq", "mag_tau_s_per_iq"), GOOD_FRF, 1, "mag_theta2_per_tau_s"),
    (sysid.FRF_COLUMNS, GOOD_FRF[:2] + [(3.0, "abc", 0.3, 0.1)] + GOOD_FRF[3:], 4, "not a number"),
    (sysid.FRF_COLUMNS, GOOD_FRF[:4] + [(5.0, 0.01, 0.3, "nan")] + GOOD_FRF[5:], 6, "not a finite number"),
    (sysid.FRF_COLUMNS, GOOD_FRF[:3] + [(5.0, 0.0, 0.3, 0.1)] + GOOD_FRF[4:], 5, "must be > 0"),
    (sysid.FRF_COLUMNS, GOOD_FRF[:1] + [(2.0, 0.01, -0.3, 0.1)] + GOOD_FRF[2:], 3, "must be > 0"),
    (sysid.FRF_COLUMNS, GOOD_FRF[:4] + GOOD_FRF[:4], 2, "only 4 distinct frequencies"),
    (sysid.FRF_COLUMNS, [GOOD_FRF[0][:3]] + GOOD_FRF[1:], 2, "3 values for 4 columns"),
    (("freq_hz", *sysid.FRF_COLUMNS), [(row[0], *row) for row in GOOD_FRF], 1, "names freq_hz more than once"),
])
def test_bad_frf_files_exit_2_naming_file_line_and_problem(tmp_path, capsys, header, rows, line, problem):
    path = write_csv(tmp_path / "bad.csv", header, rows)
    status, out, err = run_cli(capsys, "--frf", path)
    assert status == 2
    assert str(path) in err and re.search(rf"\blines? {line}\b", err) and problem in err
    assert "Traceback" not in err and out == ""


def test_empty_and_missing_frf_files(tmp_path, capsys):
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    status, _, err = run_cli(capsys, "--frf", empty)
    assert status == 2 and str(empty) in err and "empty" in err
    status, _, err = run_cli(capsys, "--frf", tmp_path / "absent.csv")
    assert status == 2 and "absent.csv" in err


def test_frf_file_without_tau_s_column_and_with_comments(tmp_path):
    freq = sysid.table_ii_frequencies(8)
    mags = state_space_frf(freq, **EQ14, K_m=TABLE_II["K_m"])
    path = tmp_path / "frf.csv"
    text = "# measured on the rig\nmag_theta2_per_tau_s,freq_hz,mag_theta2_per_iq,note\n"
    text += "".join(f"{c:.17g},{f:.17g},{a:.17g},x\n" for f, a, c in zip(freq, mags[0], mags[2]))
    path.write_text(text)
    frf = sysid.read_frf_csv(path)
    np.testing.assert_allclose(frf.mag_tau_s_per_iq, mags[1], rtol=1e-12)


def _timeseries_rows(segments, step=1e-3, length=1.0):
    rows, t = [], 0.0
    for f in segments:
        for k in range(int(length / step)):
            rows.append([t, math.sin(2 * math.pi * f * t), 0.01 * math.sin(2 * math.pi * f * t + 1.0),
                         0.3 * math.cos(2 * math.pi * f * t), f])
            t += step
    return rows


@pytest.mark.parametrize("edit, line, problem", [
    (lambda rows: [r[:3] + r[4:] for r in rows], 1, "missing column(s) tau_s"),
    (lambda rows: rows[:9] + [[rows[9][0], "x", *rows[9][2:]]] + rows[10:], 11, "not a number"),
    (lambda rows: rows[:99] + [[rows[98][0], *rows[99][1:]]] + rows[100:], 101, "does not increase"),
    (lambda rows: rows[:3000], 2, "only 3 distinct sine frequencies"),
    (lambda rows: rows[:500] + rows[1000:], 2, "lasts"),
    (lambda rows: rows[:5] + [[*rows[5][:4], -2.0]] + rows[6:], 7, "must be >= 0"),
])
def test_bad_timeseries_files_exit_2(tmp_path, capsys, edit, line, problem):
    rows = edit(_timeseries_rows([3.0, 4.0, 5.0, 6.0, 7.0]))
    header = (*sysid.TIMESERIES_COLUMNS, "freq_hz") if len(rows[0]) == 5 else ("time", "i_q", "theta_2", "freq_hz")
    path = write_csv(tmp_path / "bad_ts.csv", header, rows)
    status, out, err = run_cli(capsys, "--timeseries", path, "--settle", "0.2")
    assert status == 2, err
    assert str(path) in err and re.search(rf"\blines? {line}\b", err) and problem in err
    assert out == ""
