"""Reference documentation generated from the code: the FMU variables and the command line.

``python -m cosim.cli.docs`` rewrites ``docs/fmu-interface.md`` (from the component
declarations) and ``docs/cli.md`` (from the argparse parsers); tests keep the
committed files equal to what the code declares.
"""

import os
from pathlib import Path

from cosim.models import SPECS

__all__ = ["interface_markdown", "cli_markdown", "write_all"]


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
        "Generated from the declarations in `cosim/models/` by `python -m cosim.cli.docs`; "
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
    lines += ["", "## Communication points and saved states", "",
              "Both kinds of FMU (pythonfmu and native) refuse a `fmi2DoStep` whose communication point is not "
              "where the last step ended (the start time before the first step), within 1e-9 relative "
              "(absolute below 1 s), with fmi2Error and one message; after `fmi2SetFMUstate` the next step "
              "continues from the restored state's time.",
              "",
              "A serialised FMU state ends with a checksum over every byte before it, checked before its "
              "content is read: in a native FMU the last 8 bytes are the FNV-1a 64 hash (native byte "
              "order) of the header, the core's bytes and the texts; in a pythonfmu FMU the state's JSON is "
              "followed by `\\ncrc32 ` and the zlib CRC-32 of the JSON in 8 hexadecimal digits. A state "
              "damaged in storage or transit (one bit flipped) is refused by `fmi2DeSerializeFMUstate` with "
              "fmi2Error and a message naming the checksum; the checks of the state's content (model, sizes, "
              "ranges, finiteness) come after it. The checksum detects damage, not tampering: a state edited "
              "and sealed again is checked by those content checks only.",
              "",
              "## FMI 3.0 (native FMUs)",
              "",
              "The FMI 3.0 native FMUs (`eps-cosim build --native --fmi 3`) have the variables above, with "
              "FMI 3.0's type names (`Float64` for Real, `Int32` for Integer) and `time`, the independent "
              "variable, after them (the next value reference; `fmi3GetFloat64` reads the current "
              "communication point). Their statuses are the FMI 2.0 ones: the same calls are refused with "
              "fmi3Error and the same message but for the names (`fmi3DoStep`, `a Int32, not a Float64`), "
              "the same time-jump refusal (1e-9 relative) and the same state layout and FNV-1a checksum. "
              "FMI 3.0 adds refusals of its own, each fmi3Error (NULL at instantiation) with a message: "
              "`eventModeUsed` or required intermediate variables at `fmi3InstantiateCoSimulation`, an "
              "instantiation token of another build, `nValues` other than the number of value references, "
              "a type the FMU has no variable of (`Float32`, `Boolean`, `Binary`, `Clock`, ...), setting "
              "`time`, a NULL out-argument of `fmi3DoStep`, and the functions of model exchange, event mode, "
              "clocks and configuration mode ([native-fmus.md](native-fmus.md#fmi-30))."]
    return "\n".join(lines) + "\n"


def cli_markdown():
    """Every ``eps-cosim`` subcommand's ``--help`` text, as Markdown."""
    from cosim.cli.main import COMMANDS, ENVIRONMENT, _parser

    parser = _parser()
    # argparse wraps to the terminal's width: fix it so the page is the same everywhere.
    previous = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "100"
    try:
        subparsers = next(a for a in parser._actions if a.dest == "command").choices
        lines = [
            "# Command-line reference",
            "",
            "Generated from the argparse parsers by `python -m cosim.cli.docs`; each section is what "
            "`eps-cosim COMMAND --help` prints.",
            "",
        ]
        lines += [f"- [`{name}`](#eps-cosim-{name}): {subparsers[name].description.strip().splitlines()[0]}"
                  for name in COMMANDS if name in subparsers]
        lines += ["", "## Conventions", "",
                  "- What a command runs is its first argument (`run parking`, `export-ssp parking`); where it "
                  "writes is `--out`: a folder (`DIR`) or, for `export-ssp`, a file (`FILE.ssp`).",
                  "- An option of the same name takes the same kind of value in every command: `--step H` and "
                  "`--max-step H` a communication step in s, `--stop-time` a time in s, `--param` "
                  "`INSTANCE.NAME=VALUE`, `--controller` a Table IV number. A flag says what it does "
                  "(`analyze --step-limit` reports the largest stable step).",
                  "- Figures a command makes by default (`run`, `sweep`: into `--out`) are turned off with "
                  "`--no-plot`; figures it makes only when asked (`analyze`, `identify`) go to `--plot DIR`.",
                  "- `--json` prints the summary as JSON on standard output; `--quiet` silences the progress "
                  "on standard error (a bar on a terminal, else a line every few seconds).",
                  "- Old spellings still work and say on standard error what replaces them: "
                  "`analyze --max-step` (now `--step-limit`), `export-ssp OUT.ssp --scenario NAME` "
                  "(now `export-ssp NAME --out OUT.ssp`)."]
        for name in COMMANDS:
            if name not in subparsers:
                continue
            lines += ["", f"## eps-cosim {name}", "", "```", subparsers[name].format_help().rstrip(), "```"]
        lines += ["", "## Environment", "", "Exit status: 0 success, 2 a usage error (one line), 1 any other "
                  "failure (one line), 130 interrupted (Ctrl-C, or SIGTERM, which every command takes as Ctrl-C; "
                  "an interrupted `run` first writes and reports what it had). "
                  "The environment variables eps-cosim reads:", "",
                  "| variable | effect |", "|---|---|"]
        lines += [f"| `{name}` | {effect} |" for name, effect in ENVIRONMENT.items()]
    finally:
        if previous is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = previous
    return "\n".join(lines) + "\n"


#: Generated page -> the function that writes it.
PAGES = {"fmu-interface.md": interface_markdown, "cli.md": cli_markdown}


def write_all(docs_dir=Path(__file__).resolve().parents[2] / "docs"):
    """Rewrite every generated page under ``docs_dir``."""
    for name, make in PAGES.items():
        (Path(docs_dir) / name).write_text(make())


if __name__ == "__main__":
    write_all()
