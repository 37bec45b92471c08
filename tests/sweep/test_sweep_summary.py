"""The summary of a sweep (cosim/studies/sweep/summary.py)."""

import math

import pytest

from cosim.base.paper import TABLE_IV
from cosim.control.analysis import analyze
from cosim.studies import sweep
from cosim.studies.sweep import SweepSpec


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


def _rows(spec, pms):
    return [{"sample": i, "plant.J1": 0.044, "pm_deg": pm, "gm_db": 10.0 + i, "hinf_tzw": 0.9 + 0.01 * i,
             "condition_1": True, "condition_2": True, "closed_loop_stable": True, "error": None}
            for i, pm in enumerate(pms)]


def test_histograms_count_whole_cars_and_keep_a_far_limit_off_the_axes(tmp_path, monkeypatch):
    """Integer count ticks; a limit line far from every car does not squeeze the bars into a sliver."""
    from matplotlib.figure import Figure

    figures = []
    real_savefig = Figure.savefig
    monkeypatch.setattr(Figure, "savefig", lambda self, *a, **k: (figures.append(self), real_savefig(self, *a, **k)))
    spec = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1}, samples=7)
    files = sweep.plot_sweep(spec, _rows(spec, [55.6, 55.7, 55.7, 55.8, 55.9, 56.0, 56.1]), tmp_path)
    assert set(files) == {"hist_pm", "hist_gm", "hist_hinf"} and all(p.is_file() for p in files.values())
    axis = figures[0].axes[0]
    ticks = [t for t in axis.get_yticks() if axis.get_ylim()[0] <= t <= axis.get_ylim()[1]]
    assert ticks and all(float(t).is_integer() for t in ticks), ticks
    low, high = axis.get_xlim()
    assert low > 50.0  # PM = 0 is 55 deg away: not drawn, but named in the legend
    assert any("off the axes, to the left" in text.get_text() for text in axis.get_legend().get_texts())
    # the legend sits below the axes, over no bar
    assert axis.get_legend().get_bbox_to_anchor().y0 < axis.get_window_extent().y0


def test_the_sensitivity_rho_is_scipy_s_spearman_ties_included():
    import numpy as np
    from scipy.stats import spearmanr

    from cosim.studies.sweep.summary import _spearman_rho

    x = np.array([1.0, 2.0, 2.0, 3.0, 5.0, 5.0, 5.0, 0.5])
    y = np.array([0.3, 0.1, 0.4, 0.4, 0.9, 0.2, 0.7, 0.0])
    assert math.isclose(_spearman_rho(x, y), spearmanr(x, y).statistic, rel_tol=0, abs_tol=1e-14)
    assert _spearman_rho([1.0, 1.0, 1.0], [1.0, 2.0, 3.0]) is None


def test_the_summary_comes_before_the_plots_and_no_plot_writes_none(tmp_path, capsys):
    from cosim.cli.main import main

    args = ["sweep", "--controller", "4", "--spread", "plant.J1=10%", "--samples", "3", "--quiet"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    out = capsys.readouterr().out
    assert out.index("results:") < out.index("plots: ") and (tmp_path / "a" / "hist_pm.png").is_file()
    assert main([*args, "--no-plot", "--out", str(tmp_path / "b")]) == 0
    assert "plots:" not in capsys.readouterr().out and not list((tmp_path / "b").glob("*.png"))


def test_a_plot_interrupted_while_written_leaves_neither_a_cut_png_nor_its_part(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    spec = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1}, samples=3)
    rows = _rows(spec, [55.6, 55.7, 55.8])
    (tmp_path / "whole").mkdir()
    whole = sweep.plot_sweep(spec, rows, tmp_path / "whole")  # written under another name, then renamed
    assert sorted(p.name for p in (tmp_path / "whole").iterdir()) == ["hist_gm.png", "hist_hinf.png", "hist_pm.png"]

    def interrupted(self, path, **kwargs):
        with open(path, "wb") as file:
            file.write(b"\x89PNG begun")
        raise KeyboardInterrupt
    monkeypatch.setattr(Figure, "savefig", interrupted)
    (tmp_path / "cut").mkdir()
    with pytest.raises(KeyboardInterrupt):
        sweep.plot_sweep(spec, rows, tmp_path / "cut")
    assert list((tmp_path / "cut").iterdir()) == []
    assert all(path.read_bytes().startswith(b"\x89PNG\r\n") for path in whole.values())


def test_the_vibration_figure_s_axes_fit_the_cars_not_a_reference_line_far_from_them():
    """||T_zw|| of 3.4-3.55 drawn with the line at 1 squeezed every car into a sliver at the right."""
    from matplotlib.figure import Figure

    from cosim.studies.sweep.summary import _reference_line

    axis = Figure().add_subplot()
    axis.scatter([3.42, 3.55], [0.07, 0.09])
    _reference_line(axis, "x", 1.0, [3.42, 3.55], color="tab:red", label="||T_zw|| = 1")
    _reference_line(axis, "y", 0.05, [0.07, 0.09], log=True, color="tab:orange", label="threshold")
    axis.set_yscale("log")
    assert axis.get_xlim()[0] > 3.3  # no line at 1
    labels = [line.get_label() for line in axis.get_lines()]
    assert labels == ["||T_zw|| = 1: off the axes, left", "threshold"]  # the threshold is near: drawn
    assert axis.get_ylim()[0] < 0.05
