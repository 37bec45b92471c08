"""`eps-cosim reproduce` with reduced settings: the report, its figures, and its numbers."""

import json
import re

import pytest

from cosim.base.paper import TABLE_IV, TABLE_IV_MARGINS
from cosim.cli.main import main
from cosim.control.analysis import analyze
from cosim.scenarios.runner import run_scenario
from cosim.studies.reproduce import QUICK


class Report:
    """What ``eps-cosim reproduce --quick`` wrote: the folder, the Markdown, the saved results."""

    def __init__(self, out_dir):
        self.out_dir = out_dir
        self.markdown = (out_dir / "report.md").read_text()
        self.saved = json.loads((out_dir / "results.json").read_text())


@pytest.fixture(scope="module")
def quick_report(fmu_paths, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    assert main(["reproduce", "--quick", "--out", str(out)]) == 0
    return Report(out)


def table_rows(markdown, first_header):
    """The rows of the Markdown table whose header starts with ``first_header``, as lists of cells."""
    lines = markdown.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"| {first_header} |"))
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in re.split(r"(?<!\\)\|", line)[1:-1]])
    return rows


def test_report_and_figures_exist(quick_report):
    out = quick_report.out_dir
    markdown = (out / "report.md").read_text()
    html = (out / "report.html").read_text()
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", markdown)
    assert len(images) == 11  # Figs. 3-4 and eq. 11 fit, Figs. 11-14, Figs. 15-16, controller 4 vs designed
    for image in images:
        path = out / image
        assert path.is_file() and path.stat().st_size > 5000, image
        assert image in html
    for heading in ("System identification", "Table IV", "Parking co-simulations", "Bode plots",
                    "Optimised compensator"):
        assert heading in markdown


def test_table_iv_in_the_report_is_what_the_library_computes(quick_report):
    rows = table_rows(quick_report.markdown, "ctrl")
    assert [row[0] for row in rows] == ["1", "2", "3", "4"]
    for row in rows:
        number = int(row[0])
        found, paper = analyze(TABLE_IV[number]), TABLE_IV_MARGINS[number]
        assert row[2:5] == [f"{paper['pm_deg']:g}", f"{found.pm_deg:.2f}", f"{found.pm_deg - paper['pm_deg']:+.2f}"]
        assert row[5:8] == [f"{paper['gm_db']:g}", f"{found.gm_db:.2f}", f"{found.gm_db - paper['gm_db']:+.2f}"]
        assert row[8:11] == [f"{paper['hinf_tzw']:g}", f"{found.hinf_tzw:.3f}",
                             f"{found.hinf_tzw - paper['hinf_tzw']:+.3f}"]
        assert row[11] == ("yes" if found.condition_1 else "no")
        assert row[12] == ("yes" if found.condition_2 else "no")


def test_parking_rows_are_what_runs_give(quick_report, fmu_paths):
    rows = {row[0]: row for row in table_rows(quick_report.markdown, "controller")
            if row[1] in ("diverges", "vibrates", "no vibration")}
    assert sorted(rows) == ["1", "2", "3", "4"]
    for number, row in rows.items():
        again = run_scenario("parking", controller=int(number), stop_time=QUICK.parking_stop_time,
                             fmu_paths=fmu_paths)
        saved = quick_report.saved["parking"][number]
        if again.diverged:
            assert row[2] == f"diverged at {again.run.diverged_at:.3f} s" and saved["diverged_at"] == again.run.diverged_at
        else:
            assert row[3] == f"{again.vibration_index:.4f}" and saved["vibration_index"] == again.vibration_index


def test_identification_is_what_the_library_identifies(quick_report):
    from cosim.base.paper import TABLE_II
    from cosim.models import PLANT
    from cosim.studies.sysid import CoreSineRunner, identify, run_experiment, table_ii_frequencies

    frf = run_experiment(CoreSineRunner(), frequencies_hz=table_ii_frequencies(count=QUICK.sysid_frequencies),
                         amplitudes_nm=QUICK.sysid_amplitudes, noise=QUICK.sysid_noise, seed=QUICK.seed)
    found = identify(frf, K=PLANT["K"].start, K_m=TABLE_II["K_m"])
    rows = {row[0]: row for row in table_rows(quick_report.markdown, "parameter")}
    for name in ("J1", "C1", "J2", "C2"):
        assert quick_report.saved["identification"][name] == getattr(found, name)
        assert rows[name][3] == f"{getattr(found, name):.5g}"
        assert abs(getattr(found, name) / {"J1": 0.044, "C1": 0.25, "J2": 0.11, "C2": 1.35}[name] - 1) < 0.02


def test_design_is_what_the_library_designs(quick_report, fmu_paths):
    from cosim.studies.design import design

    options = {key: value for key, value in (("maxiter", QUICK.design_maxiter), ("popsize", QUICK.design_popsize))
               if value is not None}
    found = design(seed=QUICK.seed, **options)
    saved = quick_report.saved["design"]
    assert [tuple(s) for s in saved["sections"]] == [tuple(s) for s in found.sections]
    designed = next(row for row in table_rows(quick_report.markdown, "") if row[0] == "designed")
    assert designed[2:6] == [f"{found.pm_deg:.2f}", f"{found.gm_db:.2f}", f"{found.hinf_tzw:.3f}",
                             f"{found.cost:.2f}"]
    assert found.condition_1 and found.condition_2
    parked = run_scenario("parking", sections=found.sections, stop_time=QUICK.parking_stop_time, fmu_paths=fmu_paths)
    assert designed[6] == f"{parked.vibration_index:.4f}"
    assert quick_report.saved["design_parking"]["vibration_index"] == parked.vibration_index


def test_cli_rejects_bad_options(capsys):
    assert main(["reproduce", "--seed", "x"]) == 2
    assert "invalid int value" in capsys.readouterr().err


def test_a_rerun_removes_the_earlier_report_first(tmp_path, monkeypatch):
    """An interrupted rerun leaves nothing of the earlier report that could pass for its own."""
    from cosim.studies import reproduce as module

    (tmp_path / "report.md").write_text("an earlier report")
    (tmp_path / "parking_3").mkdir()
    (tmp_path / "parking_3" / "tau_s.png").write_bytes(b"earlier")
    (tmp_path / "notes.txt").write_text("the user's own")

    def interrupted(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(module, "_identification_step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        module.reproduce(tmp_path, QUICK)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]
