"""The step limit checked against co-simulation: whether a run at a coarse step is clean, and the measured
boundary between clean and vibrating runs (:func:`cosim.control.sampled.max_step` predicts it)."""

import math

from cosim.control.sampled import max_step

__all__ = ["STRONG_VIBRATION", "VIBRATION_GROWTH", "run_is_clean", "measured_boundary"]


# --------------------------------------------------------------------------- the check against co-simulation

#: A co-simulated run at a coarse step "vibrates strongly" (the sign of a lost
#: loop) from this vibration index (N.m), or from VIBRATION_GROWTH times the
#: index of the same loop at the scenario's own step if that is larger.  Near
#: the step limit the index climbs steeply (it doubles within 10 % of step);
#: controllers that violate Condition 2 already vibrate at 1e-4 s (paper
#: controller 2: 0.2 N.m) from the deadband's limit cycle, which is no loss
#: of linear stability, hence a level above theirs rather than the 0.05 N.m
#: that tells vibrating from clean runs at the nominal step.
STRONG_VIBRATION = 0.3
VIBRATION_GROWTH = 1.5


def run_is_clean(h, sections, plant=None, algorithm="gauss-seidel", reference=None, scenario="parking", fmus=()):
    """Whether the co-simulated ``scenario`` at step ``h`` neither diverges nor vibrates strongly.

    Parameters
    ----------
    reference : float, optional
        The vibration index of the same loop at the scenario's step with
        Gauss-Seidel; computed when not given.
    fmus : tuple of str
        Instances run as FMUs (default none: every component a core, the same
        arithmetic and faster).

    Returns
    -------
    (bool, dict)
        Clean or not, and ``{"step", "diverged", "vibration_index", "limit"}``.
    """
    from cosim.scenarios.runner import run_scenario

    params = {"plant": dict(plant)} if plant else None
    sections = [tuple(s) for s in sections]
    if reference is None:
        reference = run_scenario(scenario, sections=sections, params=params, fmus=fmus).vibration_index or 0.0
    limit = max(STRONG_VIBRATION, VIBRATION_GROWTH * reference)
    result = run_scenario(scenario, sections=sections, params=params, step=h, algorithm=algorithm, fmus=fmus)
    index = result.vibration_index
    clean = bool(not result.diverged and index is not None and index < limit)
    return clean, {"step": h, "diverged": bool(result.diverged), "vibration_index": index, "limit": limit}


def measured_boundary(sections, plant=None, algorithm="gauss-seidel", guess=None, bisections=6,
                      scenario="parking", fmus=()):
    """The band of communication steps in which the co-simulated run turns from clean to vibrating.

    Brackets from ``guess`` (default the predicted step limit; the bracket
    ``guess/1.6 .. guess*1.4`` is off-centre so that no run falls on the
    guess itself) by halving and doubling until a clean and a vibrating or diverging step are found, then
    bisects in log h ``bisections`` times (see :func:`run_is_clean`).

    Returns
    -------
    dict
        ``clean_step`` and ``bad_step`` (the band), ``reference_index`` and
        ``runs`` (each run's step, divergence and vibration index).
    """
    from cosim.scenarios.runner import run_scenario

    params = {"plant": dict(plant)} if plant else None
    sections = [tuple(s) for s in sections]
    reference = run_scenario(scenario, sections=sections, params=params, fmus=fmus).vibration_index or 0.0
    runs = []

    def clean(h):
        ok, record = run_is_clean(h, sections, plant, algorithm, reference, scenario, fmus)
        runs.append(record)
        return ok

    if guess is None:
        guess = max_step(sections, plant=plant, algorithm=algorithm)
        if guess is None:
            raise ValueError("the loop is unstable at every step: no boundary to measure")
    lo, hi = guess / 1.6, guess * 1.4
    for _ in range(6):
        if clean(lo):
            break
        hi, lo = lo, lo / 2.0
    else:
        raise ValueError(f"the run is not clean even at {lo:g} s")
    for _ in range(6):
        if not clean(hi):
            break
        lo, hi = hi, hi * 2.0
    else:
        raise ValueError(f"the run is still clean at {hi:g} s")
    for _ in range(bisections):
        mid = math.sqrt(lo * hi)
        if clean(mid):
            lo = mid
        else:
            hi = mid
    return {"clean_step": lo, "bad_step": hi, "reference_index": reference, "runs": runs}
