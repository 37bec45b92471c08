"""What the figures say: labelled Bode crossovers and 45-degree phase ticks, the identification footer's units, titles."""

import numpy as np
import pytest

from cosim.base.paper import TABLE_IV
from cosim.control import analysis
from cosim.scenarios.runner import controller_title


@pytest.fixture
def bode_axes(monkeypatch, tmp_path):
    """``{file name: (magnitude axes, phase axes)}`` of controller 4's Bode plots, captured before saving."""
    captured = {}
    real = analysis._save_bode

    def capture(fig, axes, path):
        captured[path.name] = axes
        return real(fig, axes, path)

    monkeypatch.setattr(analysis, "_save_bode", capture)
    written = analysis.plot_bode(tmp_path, TABLE_IV[4], label=4)
    assert [p.name for p in written] == ["bode_L_4.png", "bode_Tzw_4.png"]
    assert all(p.stat().st_size > 0 for p in written)
    return captured


def test_bode_of_l_labels_both_crossovers_with_frequency_and_margin(bode_axes):
    result = analysis.analyze(TABLE_IV[4])
    magnitude, _ = bode_axes["bode_L_4.png"]
    texts = [t.get_text() for t in magnitude.get_legend().get_texts()]
    assert texts == [f"gain crossover {result.w_gc:.4g} rad/s: PM = {result.pm_deg:.2f} deg",
                     f"phase crossover {result.w_pc:.4g} rad/s: GM = {result.gm_db:.2f} dB"]


def test_bode_of_tzw_labels_the_peak(bode_axes):
    result = analysis.analyze(TABLE_IV[4])
    magnitude, _ = bode_axes["bode_Tzw_4.png"]
    (text,) = [t.get_text() for t in magnitude.get_legend().get_texts()]
    assert text.startswith(f"peak ||T_zw|| = {result.hinf_tzw:.4g}") and f"{result.w_peak_tzw:.4g} rad/s" in text


def test_bode_phase_ticks_are_multiples_of_45_degrees(bode_axes):
    for _, phase in bode_axes.values():
        ticks = np.asarray(phase.get_yticks())
        assert len(ticks) >= 3
        np.testing.assert_array_equal(np.mod(ticks, 45.0), 0.0)


def test_identification_footer_gives_units_errors_and_six_digits():
    from cosim.studies.sysid.plots import _footer
    from cosim.studies.sysid.synthetic import identify_synthetic

    fit, _, _ = identify_synthetic(count=7, amplitudes_nm=(5.0,), noise=0.01, seed=0)
    stage1, stage2, known = _footer(fit).splitlines()
    assert stage1.startswith(f"stage 1: J1 = {fit.J1:.6g} +/- ") and "kg.m2" in stage1 and "N.m.s/rad" in stage1
    assert stage2.startswith(f"stage 2: J2 = {fit.J2:.6g} +/- ") and stage2.endswith("N.m.s/rad")
    assert "K = 143.24 N.m/rad" in known and "N.m/A" in known


def test_title_names_table_iv_controller_4_for_the_default_cascade():
    assert controller_title(TABLE_IV[4], "custom") == "controller 4"
    assert controller_title([list(s) for s in TABLE_IV[2]], 2) == "controller 2"
    assert controller_title([(100.0, 10.0)], "custom") == "custom controller"
