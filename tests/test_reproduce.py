"""`eps-cosim reproduce` with reduced settings: the report, its figures, and its numbers."""

import json
import re

import pytest

from cosim.analysis import analyze
from cosim.cli import main
from cosim.paper import TABLE_IV
from cosim.reproduce import QUICK, reproduce
from cosim.scenarios import run_scenario


@pytest.fixture(scope="module")
def quick_report(fmu_paths, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    return reproduce(out, QUICK)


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
    rows = table_rows((quick_report.out_dir / "report.md").read_text(), "ctrl")
    assert [row[0] for row in rows] == ["1", "2", "3", "4"]
    for row in rows:
        found = analyze(TABLE_IV[int(row[0])])
        assert row[3] == f"{found.pm_deg:.2f}"
        assert row[6] == f"{found.gm_db:.2f}"
        assert row[9] == f"{found.hinf_tzw:.3f}"
        assert row[10] == ("yes" if found.condition_1 else "no")
        assert row[11] == ("yes" if found.condition_2 else "no")


def test_parking_rows_are_what_a_run_gives(quick_report, fmu_paths):
    markdown = (quick_report.out_dir / "report.md").read_text()
    rows = {row[0]: row for row in table_rows(markdown, "controller") if row[1] in ("diverges", "vibrates",
                                                                             "no vibration")}
    assert rows["1"][2].startswith("diverged at")
    again = run_scenario("parking", controller=2, stop_time=QUICK.parking_stop_time, fmu_paths=fmu_paths)
    assert rows["2"][3] == f"{again.vibration_index:.4f}"
    saved = json.loads((quick_report.out_dir / "results.json").read_text())
    assert saved["parking"]["2"]["vibration_index"] == again.vibration_index


def test_identification_and_design_numbers_match_the_saved_results(quick_report):
    markdown = (quick_report.out_dir / "report.md").read_text()
    saved = json.loads((quick_report.out_dir / "results.json").read_text())
    identified = {row[0]: row for row in table_rows(markdown, "parameter")}
    for name in ("J1", "C1", "J2", "C2"):
        assert identified[name][3] == f"{saved['identification'][name]:.5g}"
        assert abs(saved["identification"][name] / {"J1": 0.044, "C1": 0.25, "J2": 0.11, "C2": 1.35}[name] - 1) < 0.02
    designed = next(row for row in table_rows(markdown, "") if row[0] == "designed")
    assert designed[2] == f"{saved['design']['pm_deg']:.2f}"
    assert designed[5] == f"{saved['design']['cost']:.2f}"
    assert saved["design"]["condition_1"] and saved["design"]["condition_2"]


def test_cli_rejects_bad_options(capsys):
    assert main(["reproduce", "--seed", "x"]) == 2
    assert "invalid int value" in capsys.readouterr().err
