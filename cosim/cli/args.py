"""Parsing and checking of the command-line values shared by the subcommands.

Every problem raises :class:`UsageError` with one line that names the bad
value and what would be valid; ``eps-cosim`` turns it into exit status 2.
"""

import math
import sys

from cosim.base.errors import UsageError
from cosim.base.paper import TABLE_IV
from cosim.models import SPECS

__all__ = [
    "UsageError",
    "positive_number",
    "parse_section",
    "parse_param",
    "parse_params",
    "add_cascade_arguments",
    "cascades_from_args",
    "print_summary",
    "summary_lost",
]


def _file_in_the_way(folder):
    """The file that stands where ``folder`` (a Path) or a folder above it would be, or None."""
    for each in (folder, *folder.parents):
        if each.exists():
            return None if each.is_dir() else each
    return None


def output_folder(path, option):
    """Refuse, before any work, an output folder ``path`` (given as ``option``) that cannot be one.

    A file there, or a file where one of the folders above it would be, is a
    :class:`UsageError`; a folder that does not exist yet is fine (it is made).
    """
    from pathlib import Path

    blocking = _file_in_the_way(Path(path))
    if blocking is not None:
        where = "is a file" if blocking == Path(path) else f"is inside {blocking}, a file"
        raise UsageError(f"{option} {path}: {where}; give a folder")


def output_file(path, option):
    """Refuse, before any work, an output file ``path`` (given as ``option``) that is a folder or
    whose folder cannot be one (:func:`output_folder`)."""
    from pathlib import Path

    if Path(path).is_dir():
        raise UsageError(f"{option} {path}: is a folder; give a file name")
    blocking = _file_in_the_way(Path(path).parent)
    if blocking is not None:
        raise UsageError(f"{option} {path}: is inside {blocking}, a file; give a file name")


def os_error_text(error):
    """An OSError as one line naming the file: ``"PATH: No such file or directory"``."""
    if error.filename is None:
        return error.strerror or str(error)
    names = f"{error.filename} -> {error.filename2}" if error.filename2 is not None else f"{error.filename}"
    return f"{names}: {error.strerror or error}"


def deprecated(old, new):
    """Say on stderr that the spelling ``old`` (which still works) is now ``new``."""
    print(f"eps-cosim: note: {old} is deprecated and will be removed; use {new}", file=sys.stderr)


def positive_number(text, what, unit=""):
    """``text`` as a finite float > 0, or :class:`UsageError` naming ``what``."""
    try:
        value = float(text)
    except ValueError:
        raise UsageError(f"{what} {text!r} is not a number") from None
    if not math.isfinite(value) or value <= 0.0:
        raise UsageError(f"{what} {text!r} must be a finite number > 0" + (f" ({unit})" if unit else ""))
    return value


def parse_section(text):
    """``"P:Z"`` -> ``(p, z)`` in rad/s, both finite and > 0."""
    parts = text.split(":")
    if len(parts) != 2:
        raise UsageError(f"--section {text!r} is not P:Z (pole:zero in rad/s, e.g. 1000:55.3)")
    return (positive_number(parts[0], f"--section {text!r}: pole", "rad/s"),
            positive_number(parts[1], f"--section {text!r}: zero", "rad/s"))


def parse_param(text, specs=SPECS):
    """``"INSTANCE.NAME=VALUE"`` -> ``(instance, name, value)``, checked against the declarations.

    The value is converted to the variable's type; only parameters and inputs
    (start values) may be set.
    """
    if "=" not in text:
        raise UsageError(f"--param {text!r} is not INSTANCE.NAME=VALUE")
    target, value_text = text.split("=", 1)
    if "." not in target:
        raise UsageError(f"--param {text!r}: {target!r} is not INSTANCE.NAME; instances: {', '.join(specs)}")
    instance, name = target.split(".", 1)
    if instance not in specs:
        raise UsageError(f"--param {text!r}: unknown instance {instance!r}; instances: {', '.join(specs)}")
    spec = specs[instance]
    settable = [v.name for v in spec.variables if v.causality != "output"]
    if name not in settable:
        raise UsageError(f"--param {text!r}: {instance} has no parameter or input {name!r}; "
                         f"it has: {', '.join(settable)}")
    var = spec[name]
    try:
        value = var.convert(value_text)
    except ValueError:
        raise UsageError(f"--param {text!r}: {value_text!r} is not a valid {var.type} for {instance}.{name}") from None
    problem = var.range_problem(value)
    if problem:
        raise UsageError(f"--param {text!r}: {instance}.{problem}")
    return instance, name, value


def parse_params(texts, specs=SPECS):
    """Many ``--param`` values -> ``{instance: {name: value}}``."""
    found = {}
    for text in texts or ():
        instance, name, value = parse_param(text, specs)
        found.setdefault(instance, {})[name] = value
    return found


def add_fmi_argument(parser, what="the native FMUs"):
    """``--fmi 2|3``: the FMI version of ``what`` (FMI 3.0 is for the native FMUs only)."""
    parser.add_argument("--fmi", type=int, choices=(2, 3), metavar="{2,3}",
                        help=f"FMI version of {what}: 2 (default) or 3 (FMI 3.0; native FMUs only, "
                             "the same results)")


def native_fmi_version(args, option="--native"):
    """The FMI version ``--fmi`` asks for (2 if not given); a UsageError for 3 without ``option``."""
    version = getattr(args, "fmi", None) or 2
    if version == 3 and not getattr(args, option.lstrip("-").replace("-", "_")):
        raise UsageError(f"--fmi 3 needs {option}: FMI 3.0 is for the native FMUs; the pythonfmu FMUs are "
                         "FMI 2.0 only")
    return version


def add_cascade_arguments(parser, many_controllers=False):
    """Add ``--controller N`` (Table IV) and repeatable ``--section P:Z``."""
    parser.add_argument(
        "--controller", type=int, choices=sorted(TABLE_IV), action="append" if many_controllers else "store",
        help="a compensator of the paper's Table IV" + (" (repeatable)" if many_controllers else ""))
    parser.add_argument(
        "--section", action="append", metavar="P:Z", default=[],
        help="a lead-lag section (s/Z + 1)/(s/P + 1), pole and zero in rad/s; repeat for a cascade")


def cascades_from_args(args, default=None):
    """The cascades selected by ``--controller``/``--section``.

    Returns
    -------
    list of (label, sections)
        ``label`` is the Table IV number or ``"custom"``; ``sections`` a tuple
        of ``(p, z)``.  With neither option, ``default`` (a list of Table IV
        numbers) is used.
    """
    chosen = args.controller
    if chosen is None:
        chosen = []
    elif isinstance(chosen, int):
        chosen = [chosen]
    found = [(number, TABLE_IV[number]) for number in chosen]
    if args.section:
        found.append(("custom", tuple(parse_section(text) for text in args.section)))
    if not found:
        found = [(number, TABLE_IV[number]) for number in (default or [])]
    return found


def print_summary(text):
    """Print a command's summary on standard output: the OSError that stopped it, or None.

    A reader that went away (``| head``) or a full disk must not lose the results that are
    still to be written: the command goes on, and standard output is let go of (what is
    buffered is dropped; the interpreter's exit does not try again).
    """
    try:
        print(text, flush=True)
    except OSError as error:
        import os

        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            sys.stdout = None
        return error
    return None


def summary_lost(error, results):
    """Whether :func:`print_summary`'s ``error`` is one to report (not a reader gone), which it does."""
    if error is None or isinstance(error, BrokenPipeError):
        return False
    print(f"eps-cosim: error: cannot write the summary to standard output: {error.strerror or error} "
          f"(the results are in {results})", file=sys.stderr)
    return True
