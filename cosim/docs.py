"""Reference documentation generated from the component declarations.

``python -m cosim.docs > docs/fmu-interface.md`` rewrites the FMU variable
reference; a test keeps the committed file equal to the declarations.
"""

from .core import SPECS

__all__ = ["interface_markdown"]


def _start(var):
    if var.type == "String":
        return repr(var.start)
    if var.type == "Real":
        return f"{var.start:.6g}"
    return str(var.start)


def interface_markdown():
    """The variables of the four FMUs as Markdown tables."""
    lines = [
        "# FMU variable reference",
        "",
        "Generated from the declarations in `cosim/core/` by `python -m cosim.docs`; "
        "these names, units and defaults are what the FMUs' modelDescription.xml declares.",
    ]
    for instance, spec in SPECS.items():
        lines += ["", f"## {spec.model_name} (instance `{instance}`)", "", spec.description, "",
                  "| variable | causality | type | unit | default | range | description |",
                  "|---|---|---|---|---|---|---|"]
        for var in spec.variables:
            depends = ""
            if var.causality == "output":
                depends = (" Direct feedthrough from " + ", ".join(f"`{d}`" for d in var.depends_on) + "."
                           if var.depends_on else " Depends on the state only.")
            lines.append(f"| `{var.name}` | {var.causality} | {var.type} | {var.unit or '-'} | {_start(var)} | "
                         f"{var.range_text().replace('must be ', '') or '-'} | {var.description}.{depends} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(interface_markdown(), end="")
