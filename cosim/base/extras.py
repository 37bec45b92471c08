"""Optional dependencies: import one, or fail with a one-line message naming what to install.

The core (co-simulation, analysis, design, identification) needs numpy,
scipy, python-control, fmpy and pythonfmu only.  Figures need matplotlib
(the ``plots`` extra), sweeps need dask and distributed (the ``sweep``
extra), and the ``to_pandas`` methods of the results need pandas.
"""

import importlib

__all__ = ["MissingExtra", "require", "available", "installed"]

#: What to install for each optional module.
INSTALL = {
    "matplotlib": "pip install 'eps-cosim[plots]'",
    "dask": "pip install 'eps-cosim[sweep]'",
    "distributed": "pip install 'eps-cosim[sweep]'",
    "pandas": "pip install pandas",
}


class MissingExtra(ImportError):
    """An optional dependency is not installed; the message names the command that installs it."""


def require(module, purpose):
    """Import ``module`` (e.g. ``"dask.distributed"``) or raise :class:`MissingExtra`.

    Parameters
    ----------
    module : str
        The module to import; its top-level package names the extra.
    purpose : str
        What needs it, for the message (``"sweeps"``, ``"figures"``, ...).

    Returns
    -------
    module

    Raises
    ------
    MissingExtra
        ``"<purpose> need <package>, which is not installed: pip install ..."``.
    """
    try:
        return importlib.import_module(module)
    except ImportError as error:
        top = module.partition(".")[0]
        missing = (getattr(error, "name", None) or top).partition(".")[0]
        if missing not in INSTALL:  # a broken installation, not a missing extra
            raise
        raise MissingExtra(f"{purpose} need {missing}, which is not installed: {INSTALL[missing]}") from None


def available(module):
    """Whether ``module`` can be imported (without importing it when it already has been)."""
    try:
        require(module, "this")
    except MissingExtra:
        return False
    return True


def installed(*modules):
    """Whether every one of ``modules`` is installed: found, not imported (so it costs no import)."""
    import importlib.util

    try:
        return all(importlib.util.find_spec(module) is not None for module in modules)
    except (ImportError, ValueError):
        return False
