"""The committed documentation matches what the code declares."""

from pathlib import Path

import pytest

from cosim.docs import PAGES

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("page", sorted(PAGES))
def test_generated_reference_page_is_current(page):
    committed = (ROOT / "docs" / page).read_text()
    assert committed == PAGES[page](), "run: python -m cosim.docs"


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

    from cosim.cli import ENVIRONMENT

    named = set()
    for folder in ("cosim", "fmu_src"):
        for path in (ROOT / folder).rglob("*"):
            if path.suffix in (".py", ".c", ".h"):
                named |= set(re.findall(r"EPS_COSIM_[A-Z_]*[A-Z]", path.read_text()))
    assert named == {name for name in ENVIRONMENT if name.startswith("EPS_COSIM_")}
    cli_page = (ROOT / "docs" / "cli.md").read_text()
    assert all(f"| `{name}` |" in cli_page for name in ENVIRONMENT)
