"""docs/architecture.md names every module of the package, so that its layout table stays complete."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _named_paths(text):
    """Every path in backquotes in the table rows, with ``a/b.py, c.py`` shorthands expanded."""
    named = set()
    for row in (line for line in text.splitlines() if line.startswith("| `")):
        cell = row.split("|")[1]
        folder = ""
        for path in re.findall(r"`([^`]+)`", cell):
            if "/" in path:
                folder = path.rsplit("/", 1)[0]
            else:
                path = f"{folder}/{path}" if folder else path
            named.add(path.rstrip("/"))
    return named


def test_the_architecture_page_names_every_module_and_no_missing_one():
    named = _named_paths((ROOT / "docs" / "architecture.md").read_text())
    modules = {str(p.relative_to(ROOT)) for folder in ("cosim", "fmu_src")
               for p in (ROOT / folder).rglob("*") if p.suffix in (".py", ".c") and "__pycache__" not in p.parts}
    covered = {m for m in modules if m in named or any(m.startswith(f"{n}/") for n in named)}
    unlisted = {m for m in modules - covered if not m.endswith("/__init__.py") or m == "cosim/models/__init__.py"}
    assert not unlisted, f"add to docs/architecture.md: {sorted(unlisted)}"
    missing = {n for n in named if not (ROOT / n).exists()}
    assert not missing, f"docs/architecture.md names paths that do not exist: {sorted(missing)}"
