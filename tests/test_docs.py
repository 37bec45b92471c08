"""The committed documentation matches what the code declares."""

from pathlib import Path

import pytest

from cosim.cli.docs import PAGES

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("page", sorted(PAGES))
def test_generated_reference_page_is_current(page):
    committed = (ROOT / "docs" / page).read_text()
    assert committed == PAGES[page](), "run: python -m cosim.cli.docs"


def test_readme_names_every_contract_variable():
    readme = (ROOT / "README.md").read_text()
    contract = {
        "EpsPlant": ["tau_h", "tau_a_ref", "tau_l", "theta_1", "omega_1", "theta_2", "omega_2", "tau_s", "tau_a",
                     "J1", "C1", "J2", "C2", "K", "omega_m", "F_c", "omega_eps", "theta_1_start", "theta_2_start"],
        "EpsController": ["tau_s", "v_car", "tau_a_ref", "tau_s0", "n_sections", "Ts", "tau_a_max"],
        "TireLoad": ["theta_2", "v_car", "tau_l", "mode", "K_tire_park", "theta_max", "K_tire_drive"],
        "Driver": ["theta_1", "omega_1", "tau_h", "Kp", "Kd", "amplitude", "frequency"],
    }
    for model, names in contract.items():
        row = next(line for line in readme.splitlines() if line.startswith(f"| {model} "))
        for name in names:
            assert f"`{name}`" in row, (model, name)


def test_every_relative_link_in_the_readme_and_docs_points_to_a_file():
    import re

    pages = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").glob("*.md"))]
    broken = []
    for page in pages:
        for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue  # a web address or an anchor in the same page
            path = (page.parent / target.split("#", 1)[0]).resolve()
            if not path.exists():
                broken.append(f"{page.relative_to(ROOT)}: {target}")
    assert not broken, broken


def test_the_cli_reference_lists_every_environment_variable_the_sources_read():
    import re

    from cosim.cli.main import ENVIRONMENT

    named = set()
    for folder in ("cosim", "fmu_src"):
        for path in (ROOT / folder).rglob("*"):
            if path.suffix in (".py", ".c", ".h"):
                named |= set(re.findall(r"EPS_COSIM_[A-Z_]*[A-Z]", path.read_text()))
    assert named == {name for name in ENVIRONMENT if name.startswith("EPS_COSIM_")}
    cli_page = (ROOT / "docs" / "cli.md").read_text()
    assert all(f"| `{name}` |" in cli_page for name in ENVIRONMENT)


def test_analysis_md_quotes_what_design_max_step_gives():
    """docs/analysis.md once called a 1 ms run clean that the run itself reported as vibrating."""
    import re

    from cosim.base.paper import TABLE_IV
    from cosim.scenarios.runner import VIBRATION_THRESHOLD, run_scenario
    from cosim.studies.boundary import run_is_clean
    from cosim.studies.design import design

    text = " ".join((ROOT / "docs" / "analysis.md").read_text().split())
    quoted = re.search(r"stable only up to (\S+) s \(J = (\S+)\); with `--max-step 1e-3` it gives J = (\S+) "
                       r"\(PM (\S+) deg, GM (\S+) dB, \|\|T_zw\|\| (\S+), spectral radius (\S+) at 1 ms, step limit "
                       r"(\S+) s\), and its parking run at 1 ms does not vibrate \(vibration index (\S+) N.m, below "
                       r"the 0.05 N.m threshold\).*?controller 4 \((\S+) against (\S+) N.m\)", text)
    assert quoted, "the paragraph of design --max-step in docs/analysis.md"
    nominal, at = design(), design(max_step=1e-3)
    assert float(quoted[1]) == float(f"{nominal.max_step_s:.2g}") and f"{nominal.cost:.1f}" == quoted[2]
    assert [f"{at.cost:.1f}", f"{at.pm_deg:.1f}", f"{at.gm_db:.1f}", f"{at.hinf_tzw:.3f}",
            f"{at.step_radius:.3f}"] == list(quoted.groups()[2:7])
    assert float(quoted[8]) == float(f"{at.max_step_s:.3g}")
    clean, record = run_is_clean(1e-3, at.sections)
    assert clean and record["vibration_index"] < VIBRATION_THRESHOLD and f"{record['vibration_index']:.3f}" == quoted[9]
    designed = run_scenario("parking", sections=at.sections, fmus=()).vibration_index
    four = run_scenario("parking", sections=TABLE_IV[4], fmus=()).vibration_index
    assert [f"{designed:.3f}", f"{four:.3f}"] == [quoted[10], quoted[11]]


def test_the_usage_errors_docs_faults_md_shows_are_what_the_commands_print(tmp_path, capsys, monkeypatch):
    """docs/faults.md showed an instance list of before EpsSystem and the Vehicle."""
    import re
    import shlex

    from cosim.cli.main import main

    shown = re.findall(r"^    \$ eps-cosim (.+)\n    (eps-cosim: error: .+)$", (ROOT / "docs" / "faults.md").read_text(),
                       re.MULTILINE)
    assert len(shown) >= 3
    monkeypatch.chdir(tmp_path)
    (tmp_path / "dist").mkdir()
    from cosim.building.pythonfmu import ensure_fmus

    (tmp_path / "dist" / "Driver.fmu").write_bytes(ensure_fmus()["driver"].read_bytes())
    for command, error in shown:
        assert main(shlex.split(command) + ["--no-plot", "--quiet"]) == 2
        printed = capsys.readouterr().err.strip()
        assert printed.startswith(error[:-3]) if error.endswith("...") else printed == error, (command, printed)


def test_the_scripts_of_docs_api_md_print_what_it_shows():
    """docs/api.md showed numbers and a Dask notice its sweep script no longer printed."""
    import os
    import re
    import subprocess
    import sys

    scripts = re.findall(r"```python\n(.*?)```\n\nprints\n\n```text\n(.*?)```", (ROOT / "docs" / "api.md").read_text(),
                         re.DOTALL)
    assert len(scripts) == 2
    for code, shown in scripts:
        # one BLAS thread, as docs/api.md says (on two the design's last digits differ)
        ran = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=600,
                             env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
        assert ran.returncode == 0, ran.stderr
        assert ran.stdout == shown and ran.stderr == ""
