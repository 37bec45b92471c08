"""The summary of a sweep (``summary.json``) and its plots."""

import math
import os
from pathlib import Path

import numpy as np

from cosim.studies.sweep.spec import LINEAR_PARAMETERS


def _jsonable(value):
    if isinstance(value, dict):
        return {key: _jsonable(v) for key, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def _spearman(x, y):
    """Spearman's rho and its p-value (scipy.stats.spearmanr), or (None, None) when undefined."""
    from scipy.stats import spearmanr

    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None, None
    result = spearmanr(x, y)
    return float(result.statistic), float(result.pvalue)


def _ranks(values):
    """Average ranks (ties share the mean of their ranks), as scipy.stats.rankdata's default."""
    _, inverse, counts = np.unique(values, return_inverse=True, return_counts=True)
    ends = np.cumsum(counts)
    return ((ends - (counts - 1) / 2.0))[inverse]


def _spearman_rho(x, y):
    """Spearman's rho alone: the Pearson correlation of the average ranks, or None when undefined.

    For the sensitivity table, which needs no p-value: numpy only, so an
    analysis sweep does not import scipy.stats (a third of a second).
    """
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    rx, ry = _ranks(x), _ranks(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    return float(np.dot(rx, ry) / math.sqrt(np.dot(rx, rx) * np.dot(ry, ry)))


def _stats(values):
    values = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if not len(values):
        return None
    p5, p50, p95 = np.percentile(values, [5, 50, 95])
    return {"min": float(values.min()), "p5": float(p5), "median": float(p50), "p95": float(p95),
            "max": float(values.max()), "n": int(len(values))}


def _case_of(spec):
    """A function giving one sample's entry in the summary's ``worst`` lists."""
    def case(row):
        found = {"sample": row["sample"], "params": {t: row[t] for t in spec.targets}}
        for key in ("pm_deg", "gm_db", "hinf_tzw", "condition_1", "condition_2"):
            found[key] = row[key]
        if spec.cosim:
            for key in ("status", "vibration_index"):
                found[key] = row[key]
        return found
    return case


def _add_cosim(summary, spec, rows, ok, ranked, case, fraction, worst):
    """The co-simulated runs' part of :func:`summarize`: diverged and vibrating fractions, the
    vibration index's statistics and worst cases, and its rank correlation with ``||T_zw||``."""
    runs = [r for r in ok if r.get("status") is not None]
    completed = [r for r in runs if r["status"] == "completed"]
    diverged = [r for r in runs if r["diverged"]]
    summary["fractions"]["diverged"] = fraction("diverged", runs)
    summary["fractions"]["vibrates"] = fraction("vibrates", completed)
    summary["counts"]["diverged"] = len(diverged)
    summary["counts"]["vibrates"] = sum(1 for r in completed if r["vibrates"])
    summary["counts"]["failed"] = sum(1 for r in rows if r.get("status") == "failed")
    summary["stats"]["vibration_index"] = _stats(r["vibration_index"] for r in completed)
    summary["worst"]["vibration_index"] = ranked("vibration_index", True)
    summary["worst"]["diverged"] = [case(r) for r in diverged[:worst]]
    rho, p = _spearman([r["hinf_tzw"] for r in completed], [r["vibration_index"] for r in completed])
    both = completed + diverged
    top = max((r["vibration_index"] for r in completed), default=0.0) + 1.0
    rho_all, p_all = _spearman([r["hinf_tzw"] for r in both],
                               [r["vibration_index"] for r in completed] + [top] * len(diverged))
    summary["vibration_vs_hinf"] = {
        "method": "spearman", "rho": rho, "p_value": p, "n": len(completed),
        "rho_with_diverged": rho_all, "p_value_with_diverged": p_all, "n_with_diverged": len(both),
        "stop_time": spec.effective_stop_time,
    }


def summarize(spec, rows, worst=3):
    """Fractions meeting each condition, statistics, the worst cases and rank correlations.

    Parameters
    ----------
    spec : SweepSpec
    rows : list of dict
        Finished samples (:func:`read_samples` or :attr:`SweepResult.rows`).
    worst : int
        Cases listed per criterion.

    Returns
    -------
    dict
        JSON-ready after :func:`json.dumps` (infinite margins, i.e. no crossing,
        appear as ``null`` in ``summary.json``).  Keys: ``samples`` (asked),
        ``finished``, ``errors``, ``fractions`` (over the samples without
        error), ``counts``, ``nominal`` (analysis of the nominal car),
        ``stats``, ``worst``, ``sensitivity`` (Spearman rank correlation of
        each parameter with each result) and, with ``cosim``,
        ``vibration_vs_hinf`` (Spearman rank correlation of the vibration index
        with ``||T_zw||`` over the runs that completed; and with diverged runs
        ranked above every completed one).
    """
    from cosim.control.analysis import analyze

    ok = [row for row in rows if row.get("error") is None]
    n = len(ok)

    def fraction(key, among=None):
        among = ok if among is None else among
        return (sum(1 for row in among if row.get(key)) / len(among)) if among else None

    nominal_plant = {k: v for k, v in spec.nominal().get("plant", {}).items() if k in LINEAR_PARAMETERS}
    nominal = analyze(spec.sections, kv=spec.kv, plant=nominal_plant)
    summary = {
        "controller": spec.controller,
        "sections": [list(s) for s in spec.sections],
        "kv": spec.kv,
        "method": spec.method,
        "seed": spec.seed,
        "spreads": {s.target: {"fraction": s.fraction, "nominal": s.nominal, "low": s.low, "high": s.high}
                    for s in spec.spreads},
        "samples": spec.samples,
        "finished": len(rows),
        "complete": len(rows) == spec.samples,
        "errors": len(rows) - n,
        "nominal": {"pm_deg": nominal.pm_deg, "gm_db": nominal.gm_db, "hinf_tzw": float(nominal.hinf_tzw),
                    "condition_1": nominal.condition_1, "condition_2": nominal.condition_2},
        "fractions": {
            "condition_1": fraction("condition_1"),
            "condition_2": fraction("condition_2"),
            "both": (sum(1 for r in ok if r["condition_1"] and r["condition_2"]) / n) if n else None,
            "closed_loop_stable": fraction("closed_loop_stable"),
        },
        "counts": {
            "condition_1": sum(1 for r in ok if r["condition_1"]),
            "condition_2": sum(1 for r in ok if r["condition_2"]),
            "both": sum(1 for r in ok if r["condition_1"] and r["condition_2"]),
        },
        "stats": {key: _stats(r[key] for r in ok) for key in ("pm_deg", "gm_db", "hinf_tzw")},
    }

    case = _case_of(spec)

    def ranked(key, reverse):
        candidates = [r for r in ok if r.get(key) is not None and math.isfinite(r[key])]
        return [case(r) for r in sorted(candidates, key=lambda r: (r[key], r["sample"]) if not reverse
                                        else (-r[key], r["sample"]))[:worst]]

    summary["worst"] = {"pm_deg": ranked("pm_deg", False), "gm_db": ranked("gm_db", False),
                        "hinf_tzw": ranked("hinf_tzw", True)}
    results = ["pm_deg", "gm_db", "hinf_tzw"]
    if spec.cosim:
        _add_cosim(summary, spec, rows, ok, ranked, case, fraction, worst)
        results.append("vibration_index")
    sensitivity = {}
    for target in spec.targets:
        sensitivity[target] = {}
        for key in results:
            pairs = [(r[target], r[key]) for r in ok if r.get(key) is not None and math.isfinite(r[key])]
            rho = _spearman_rho([a for a, _ in pairs], [b for _, b in pairs]) if pairs else None
            sensitivity[target][key] = rho
    summary["sensitivity"] = sensitivity
    return summary


def sweep_plots(spec):
    """The names of a sweep's plots, in the order :func:`plot_sweep` draws them."""
    return ["hist_pm", "hist_gm", "hist_hinf"] + (["vibration_vs_hinf"] if spec.cosim else [])


def prepare_plots():
    """What the figure process does first for a sweep, while the cars are computed: import this
    module and what of matplotlib :func:`plot_sweep_one` uses.  (Drawing a stand-in figure too
    would not make the first plot any quicker: only the imports are paid once.)"""
    import matplotlib.backends.backend_agg  # noqa: F401
    import matplotlib.figure  # noqa: F401
    import matplotlib.ticker  # noqa: F401


def plot_sweep(spec, rows, out_dir, summary=None):
    """Histograms of PM, GM and ``||T_zw||``; with ``cosim`` the vibration index against ``||T_zw||``.

    Returns
    -------
    dict
        ``{"hist_pm": path, "hist_gm": path, "hist_hinf": path[, "vibration_vs_hinf": path]}``.
    """
    summary = summary or summarize(spec, rows)
    return {name: plot_sweep_one(spec, rows, out_dir, summary, name) for name in sweep_plots(spec)}


def plot_path(out_dir, name):
    """The PNG of the plot ``name`` (one of :func:`sweep_plots`) in the sweep folder ``out_dir``."""
    return Path(out_dir) / f"{name}.png"


def part_path(path):
    """Where :func:`plot_sweep_one` writes the PNG ``path`` until it is whole: a hidden name beside it."""
    path = Path(path)
    return path.with_name(f".{path.name}.part")


def remove_parts(spec, out_dir):
    """Remove what is left of the sweep's plots being written (their :func:`part_path` files), as after
    drawing was interrupted in processes that could not tidy up themselves."""
    for name in sweep_plots(spec):
        try:
            os.unlink(part_path(plot_path(out_dir, name)))
        except OSError:
            pass


def _write_png(figure, path):
    """``figure`` as PNG at ``path``, whole or not at all: written under :func:`part_path`, then renamed
    (an interrupted sweep leaves neither a cut PNG nor the part behind; see :func:`add_plots`)."""
    part = part_path(path)
    try:
        figure.savefig(part, dpi=110, format="png")
        os.replace(part, path)
    except BaseException:
        try:
            os.unlink(part)
        except OSError:
            pass
        raise
    return path


def plot_sweep_one(spec, rows, out_dir, summary, name):
    """The plot ``name`` (one of :func:`sweep_plots`) of :func:`plot_sweep`, written as PNG; its path.

    Each plot stands alone, so that the figure process can draw them side by side.
    """
    ok = [r for r in rows if r.get("error") is None]
    label = f"controller {spec.controller}" if spec.controller != "custom" else "custom controller"
    spread_text = ", ".join(f"{s.target} ±{100 * s.fraction:g}%" for s in spec.spreads)
    fr = summary["fractions"]

    def pct(x):
        return "n/a" if x is None else f"{100 * x:.1f}%"

    condition_1 = f"Condition 1 (GM > 0 dB and PM > 0 deg) met by {pct(fr['condition_1'])}"
    if name == "hist_pm":
        return _histogram(ok, summary, out_dir, label, spread_text, "pm_deg", "hist_pm", "phase margin of L (deg)", 0.0,
                          "PM = 0 (Condition 1)", condition_1)
    if name == "hist_gm":
        return _histogram(ok, summary, out_dir, label, spread_text, "gm_db", "hist_gm", "gain margin of L (dB)", 0.0,
                          "GM = 0 (Condition 1)", condition_1)
    if name == "hist_hinf":
        return _histogram(ok, summary, out_dir, label, spread_text, "hinf_tzw", "hist_hinf", "||T_zw||", 1.0,
                          "||T_zw|| = 1 (Condition 2)", f"Condition 2 (||T_zw|| < 1) met by {pct(fr['condition_2'])}")
    if name == "vibration_vs_hinf" and spec.cosim:
        return _vibration_plot(spec, ok, summary, out_dir, label, name)
    raise ValueError(f"no plot {name!r} for this sweep: it has {', '.join(sweep_plots(spec))}")


def _new_figure(size):
    """A figure on the Agg canvas directly: no pyplot (its import and global state cost a sweep a second)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=size)
    FigureCanvasAgg(figure)
    return figure, figure.add_subplot()


def _histogram(ok, summary, out_dir, label, spread_text, key, file_key, xlabel, limit, limit_label, good_text):
    """A histogram of ``key`` over the cars ``ok``, with the condition's limit and the nominal car."""
    from matplotlib.ticker import MaxNLocator

    values = [r[key] for r in ok if r[key] is not None]
    finite = [v for v in values if math.isfinite(v)]
    figure, axis = _new_figure((7, 4.2))
    if finite:
        axis.hist(finite, bins=min(40, max(5, int(math.sqrt(len(finite))) * 2)), color="tab:blue", alpha=0.8)
    nominal = summary["nominal"][key]
    shown = finite + ([nominal] if nominal is not None and math.isfinite(nominal) else [])
    low, high = (min(shown), max(shown)) if shown else (limit, limit)
    span = max(high - low, 0.05 * abs(high), 1e-12)
    if low - span <= limit <= high + span:
        axis.axvline(limit, color="tab:red", lw=1.2, label=limit_label)
    else:  # far from every car: a line there would squeeze the histogram into a sliver
        side = "left" if limit < low else "right"
        axis.plot([], [], color="tab:red", lw=1.2, label=f"{limit_label}: off the axes, to the {side}")
    if nominal is not None and math.isfinite(nominal):
        axis.axvline(nominal, color="k", lw=1.0, ls="--", label=f"nominal car ({nominal:.4g})")
    axis.set_xlabel(xlabel)
    axis.set_ylabel("cars")
    axis.yaxis.set_major_locator(MaxNLocator(integer=True))  # counts: whole numbers only
    extra = f"; {len(values) - len(finite)} without crossing" if len(values) > len(finite) else ""
    axis.set_title(f"{label}, {len(values)} cars ({spread_text}){extra}\n{good_text}", fontsize=8)
    # the legend below the axes, where it covers no bar
    axis.legend(fontsize="small", loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, frameon=False)
    axis.grid(True, alpha=0.3)
    figure.subplots_adjust(left=0.09, right=0.97, top=0.88, bottom=0.24)  # drawn once, not twice
    return _write_png(figure, plot_path(out_dir, file_key))



def _vibration_plot(spec, ok, summary, out_dir, label, name):
    """The vibration index of each co-simulated car against its ``||T_zw||``, diverged cars at the top."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    from cosim.scenarios.runner import VIBRATION_THRESHOLD  # (a heavy module: the histograms do without it)

    completed = [r for r in ok if r.get("status") == "completed"]
    diverged = [r for r in ok if r.get("diverged")]
    figure, axis = _new_figure((7, 5.2))
    if completed:
        axis.scatter([r["hinf_tzw"] for r in completed], [r["vibration_index"] for r in completed], s=14,
                     color="tab:blue", label="completed runs")
    ys = [r["vibration_index"] for r in completed if r["vibration_index"] and r["vibration_index"] > 0]
    top = (max(ys) * 2.0) if ys else 1.0
    if diverged:
        axis.scatter([r["hinf_tzw"] for r in diverged], [top] * len(diverged), marker="x", color="tab:red",
                     label="diverged (drawn at the top)")
    xs = [r["hinf_tzw"] for r in completed + diverged if r["hinf_tzw"] is not None and math.isfinite(r["hinf_tzw"])]
    # the axes fit the cars: a reference line far from them is named in the legend, not drawn
    _reference_line(axis, "y", VIBRATION_THRESHOLD, ys + ([top] if diverged else []), log=bool(ys),
                    color="tab:orange", lw=1.0, ls="--", label=f"vibration threshold {VIBRATION_THRESHOLD:g} N.m")
    _reference_line(axis, "x", 1.0, xs, color="tab:red", lw=1.0, label="||T_zw|| = 1")
    if ys:
        axis.set_yscale("log")
        # decades labelled 10^k, and 2 and 5 between them when the range is short
        axis.yaxis.set_major_locator(LogLocator(base=10.0, numticks=12))
        axis.yaxis.set_minor_locator(LogLocator(base=10.0, subs=(2.0, 5.0), numticks=12))
        plain = FuncFormatter(lambda value, _: f"{value:g}")  # 0.01, 0.02, 0.05: read at a glance
        axis.yaxis.set_major_formatter(plain)
        short = max(ys + [top]) / min(ys) < 1e3
        axis.yaxis.set_minor_formatter(plain if short else NullFormatter())
    axis.set_xlabel("||T_zw||")
    axis.set_ylabel("vibration index (N.m), RMS of tau_s 15-100 Hz")
    corr = summary.get("vibration_vs_hinf", {})
    rho = corr.get("rho")
    rho_text = "n/a" if rho is None else f"{rho:.3f} (p = {corr['p_value']:.2g}, n = {corr['n']})"
    axis.set_title(f"{label}, parking {spec.effective_stop_time:g} s, {len(ok)} cars\n"
                   f"Spearman rank correlation of vibration with ||T_zw||: {rho_text}", fontsize=8)
    axis.legend(fontsize="small", loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, frameon=False)
    axis.grid(True, which="both", alpha=0.3)
    figure.subplots_adjust(left=0.11, right=0.97, top=0.9, bottom=0.24)
    return _write_png(figure, plot_path(out_dir, name))


def _reference_line(axis, which, value, data, log=False, **style):
    """A line at ``value`` across the axes when it is near ``data`` (within their span on either side,
    in decades when ``log``); else only its legend entry, saying on which side it is."""
    near = not data
    if data:
        low, high = min(data), max(data)
        if log:
            low, high, value_ = math.log10(low), math.log10(high), math.log10(value)
        else:
            value_ = value
        span = max(high - low, 0.5 if log else 0.05 * abs(high), 1e-12)
        near = low - span <= value_ <= high + span
    if near:
        (axis.axvline if which == "x" else axis.axhline)(value, **style)
        return
    side = ("left" if which == "x" else "below") if value < min(data) else ("right" if which == "x" else "above")
    axis.plot([], [], **{**style, "label": f"{style.get('label', '')}: off the axes, {side}"})
