"""One command reproduces the paper: ``eps-cosim reproduce`` writes a report.

The chain, each step computed by the run that writes the report:

1. system identification: the synthetic Table II experiment on the plant,
   1 % measurement noise, the two-stage fit (paper Sec. II-B, Figs. 3-4);
2. Table IV: margins and ||T_zw|| of the four controllers and of K_v alone;
3. the parking co-simulations of controllers 1-4 with the FMUs (Figs. 11-14);
4. Bode plots of L and T_zw for controller 4 (Figs. 15-16);
5. the optimised compensator of ``eps-cosim design`` and its co-simulation
   beside controller 4's.

The only numbers not computed are the columns marked "paper".
``report.md`` and ``report.html`` go to the output folder with the figures.
"""

import datetime
import html
import json
import math
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["ReproductionSettings", "reproduce", "QUICK"]


@dataclass(frozen=True)
class ReproductionSettings:
    """How much work each step does (the defaults are the paper's)."""

    sysid_frequencies: int = 51
    sysid_amplitudes: tuple = (5.0, 7.0, 9.0)
    sysid_noise: float = 0.01
    parking_stop_time: float = 4.0
    design_maxiter: int | None = None
    design_popsize: int | None = None
    seed: int = 0


#: Reduced settings for a fast check of the whole chain (the test uses them).
#: The design keeps its full budget: it takes seconds, and a cut-down global search may
#: find no feasible cascade at all.
QUICK = ReproductionSettings(sysid_frequencies=8, sysid_amplitudes=(5.0,), parking_stop_time=0.9)


def _say(progress, text):
    if progress is not None:
        progress(text)


def _fmt(value, digits=3):
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{value:.{digits}f}"


class _Report:
    """Blocks of a report, rendered as Markdown and as HTML."""

    def __init__(self):
        self.blocks = []

    def heading(self, text, level=2):
        self.blocks.append(("heading", level, text))

    def paragraph(self, text):
        self.blocks.append(("paragraph", text))

    def table(self, header, rows):
        self.blocks.append(("table", header, [[str(c) for c in row] for row in rows]))

    def images(self, pairs):
        self.blocks.append(("images", pairs))

    def markdown(self):
        lines = []
        for block in self.blocks:
            kind = block[0]
            if kind == "heading":
                lines += ["#" * block[1] + " " + block[2], ""]
            elif kind == "paragraph":
                lines += [block[1], ""]
            elif kind == "table":
                header, rows = block[1], block[2]

                def cells(values):
                    return "| " + " | ".join(value.replace("|", "\\|") for value in values) + " |"
                lines.append(cells(header))
                lines.append("|" + "---|" * len(header))
                lines += [cells(row) for row in rows]
                lines.append("")
            elif kind == "images":
                lines += [f"![{caption}]({path})" for path, caption in block[1]]
                lines.append("")
        return "\n".join(lines)

    def html(self, title):
        parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
                 "<style>body{font-family:sans-serif;max-width:70em;margin:2em auto;padding:0 1em}"
                 "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:.25em .6em;"
                 "text-align:right}th{background:#eee}img{max-width:48%;margin:.3em}</style></head><body>"]
        for block in self.blocks:
            kind = block[0]
            if kind == "heading":
                parts.append(f"<h{block[1]}>{html.escape(block[2])}</h{block[1]}>")
            elif kind == "paragraph":
                parts.append(f"<p>{html.escape(block[1]).replace('`', '')}</p>")
            elif kind == "table":
                parts.append("<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in block[1]) + "</tr>")
                for row in block[2]:
                    parts.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>")
                parts.append("</table>")
            elif kind == "images":
                parts.append("<div>" + "".join(
                    f"<img src='{html.escape(str(path))}' alt='{html.escape(caption)}' title='{html.escape(caption)}'>"
                    for path, caption in block[1]) + "</div>")
        parts.append("</body></html>")
        return "\n".join(parts)


@dataclass
class Reproduction:
    """What :func:`reproduce` computed, for the report and for checking it."""

    out_dir: Path
    identification: dict = field(default_factory=dict)
    table_iv: dict = field(default_factory=dict)
    no_compensator_pm_deg: float | None = None
    parking: dict = field(default_factory=dict)
    design: dict = field(default_factory=dict)
    design_parking: dict = field(default_factory=dict)
    wall_time_s: float = 0.0
    files: dict = field(default_factory=dict)

    def to_dict(self):
        return {
            "identification": self.identification,
            "table_iv": {str(k): v for k, v in self.table_iv.items()},
            "no_compensator_pm_deg": self.no_compensator_pm_deg,
            "parking": {str(k): v for k, v in self.parking.items()},
            "design": self.design,
            "design_parking": self.design_parking,
            "wall_time_s": self.wall_time_s,
        }


def _identification_step(out, settings, report, result, progress):
    from cosim.base.paper import EQ14, TABLE_II
    from cosim.models import PLANT
    from cosim.studies.sysid import CoreSineRunner, identify, plot_identification, run_experiment, table_ii_frequencies

    frequencies = table_ii_frequencies(count=settings.sysid_frequencies)
    _say(progress, f"system identification: {len(frequencies)} frequencies x "
                   f"{len(settings.sysid_amplitudes)} amplitudes, {100 * settings.sysid_noise:g} % noise")
    start = time.perf_counter()
    frf = run_experiment(CoreSineRunner(), frequencies_hz=frequencies, amplitudes_nm=settings.sysid_amplitudes,
                         noise=settings.sysid_noise, seed=settings.seed)
    found = identify(frf, K=PLANT["K"].start, K_m=TABLE_II["K_m"])
    figures = plot_identification(found, frf, out / "sysid")
    elapsed = time.perf_counter() - start
    result.identification = {"J1": found.J1, "C1": found.C1, "J2": found.J2, "C2": found.C2, "K": found.K,
                             "std": dict(found.std), "residual_rms": found.residual_rms, "wall_time_s": elapsed}
    report.heading("1. System identification (paper Sec. II-B, Table II, Figs. 3-4)")
    report.paragraph(
        f"The lifted, free-handle plant core (eq. 14 parameters, friction off as in the paper's linear model) "
        f"is excited by motor-current sines at {len(frequencies)} frequencies "
        f"({frequencies[0]:.2f}-{frequencies[-1]:.2f} Hz) and amplitudes "
        f"{', '.join(f'{a:g}' for a in settings.sysid_amplitudes)} N.m; theta_2, tau_s and i_q get "
        f"{100 * settings.sysid_noise:g} % measurement noise. J1, C1 are fitted to |theta_2/tau_s| (eq. 13) "
        f"with K known, then J2, C2 to |theta_2/i_q| (eq. 11), by bounded least squares on log-magnitudes. "
        f"({elapsed:.1f} s)")
    rows = []
    for name, unit in (("J1", "kg.m2"), ("C1", "N.m.s/rad"), ("J2", "kg.m2"), ("C2", "N.m.s/rad")):
        value = result.identification[name]
        rows.append([name, unit, f"{EQ14[name]:g}", f"{value:.5g}", f"{found.std[name]:.2g}",
                     f"{100 * (value / EQ14[name] - 1):+.3f} %"])
    report.table(["parameter", "unit", "paper eq. 14", "identified", "std. error", "difference"], rows)
    report.images([(Path("sysid") / Path(path).name, Path(path).stem) for path in figures])


def _table_iv_step(report, result, progress):
    from cosim.base.paper import PM_WITHOUT_COMPENSATOR_DEG, TABLE_IV, TABLE_IV_MARGINS
    from cosim.control.analysis import analyze

    _say(progress, "Table IV: margins and ||T_zw||")
    rows = []
    for number, sections in TABLE_IV.items():
        found = analyze(sections)
        paper = TABLE_IV_MARGINS[number]
        result.table_iv[number] = {"pm_deg": found.pm_deg, "gm_db": found.gm_db, "hinf_tzw": found.hinf_tzw,
                                   "condition_1": found.condition_1, "condition_2": found.condition_2}
        rows.append([str(number), " ".join(f"{p:g}:{z:g}" for p, z in sections),
                     f"{paper['pm_deg']:g}", _fmt(found.pm_deg, 2), f"{found.pm_deg - paper['pm_deg']:+.2f}",
                     f"{paper['gm_db']:g}", _fmt(found.gm_db, 2), f"{found.gm_db - paper['gm_db']:+.2f}",
                     f"{paper['hinf_tzw']:g}", _fmt(found.hinf_tzw, 3),
                     f"{found.hinf_tzw - paper['hinf_tzw']:+.3f}",
                     "yes" if found.condition_1 else "no", "yes" if found.condition_2 else "no"])
    bare = analyze(())
    result.no_compensator_pm_deg = bare.pm_deg
    report.heading("2. Stability analysis: Table IV (paper Sec. III, eqs. 24-28)")
    report.paragraph(
        "L = P_eq H G_m with H = K_v prod G_i, K_v = 35; Condition 1: GM > 0 dB and PM > 0 deg of L; "
        "Condition 2: ||T_zw||_inf < 1 with T_zw = (L/2)/(1 + L/2). Poles and zeros as printed in Table IV "
        "(P:Z in rad/s); the paper's columns are its printed values, the others are computed now. "
        f"Without compensator (H = K_v): PM = {bare.pm_deg:.2f} deg computed, "
        f"{PM_WITHOUT_COMPENSATOR_DEG:g} deg in the paper.")
    report.table(["ctrl", "sections P:Z", "PM paper", "PM", "diff", "GM paper", "GM", "diff",
                  "||Tzw|| paper", "||Tzw||", "diff", "cond. 1", "cond. 2"], rows)


def _parking_step(out, settings, report, result, progress):
    from cosim.base.paper import TABLE_IV
    from cosim.scenarios.runner import run_scenario

    report.heading("3. Parking co-simulations (paper Sec. IV-B, Figs. 11-14)")
    report.paragraph(
        f"EpsController and EpsPlant FMUs with the tire-load and driver cores, Gauss-Seidel coupling at 1e-4 s, "
        f"v = 0, steering command 120 deg sin(2 pi 0.5 t), {settings.parking_stop_time:g} s. Vibration index: RMS "
        f"of tau_s band-passed 15-100 Hz (zero-phase 4th-order Butterworth) over t >= stop/3. A run diverges "
        f"when |tau_s| > 50 N.m or a signal turns non-finite.")
    rows, images = [], []
    for number, sections in TABLE_IV.items():
        _say(progress, f"parking co-simulation, controller {number}")
        run = run_scenario("parking", controller=number, stop_time=settings.parking_stop_time,
                           out_dir=out / f"parking_{number}")
        summary = run.summary()
        result.parking[number] = {key: summary[key] for key in
                                  ("status", "diverged", "diverged_at", "vibration_index", "vibrates",
                                   "max_abs_tau_s", "wall_time_s")}
        outcome = (f"diverged at {summary['diverged_at']:.3f} s" if summary["diverged"]
                   else "vibrates" if summary["vibrates"] else "no vibration")
        paper = {1: "diverges", 2: "vibrates", 3: "vibrates", 4: "no vibration"}[number]
        rows.append([str(number), paper, outcome, _fmt(summary["vibration_index"], 4),
                     _fmt(summary["max_abs_tau_s"], 2), _fmt(result.table_iv.get(number, {}).get("hinf_tzw"), 3),
                     f"{summary['wall_time_s']:.2f} s"])
        if "plot" in run.files:
            images.append((Path(f"parking_{number}") / "tau_s.png", f"controller {number}"))
    report.table(["controller", "paper", "this run", "vibration index [N.m]", "max |tau_s| [N.m]", "||Tzw||",
                  "wall time"], rows)
    report.images(images)


def _bode_step(out, report, progress):
    from cosim.base.paper import TABLE_IV
    from cosim.control.analysis import plot_bode

    _say(progress, "Bode plots of controller 4")
    files = plot_bode(out / "bode", sections=TABLE_IV[4], label=4)
    report.heading("4. Bode plots of L and T_zw, controller 4 (paper Figs. 15-16)")
    report.images([(Path("bode") / Path(path).name, Path(path).stem) for path in files])


def _design_step(out, settings, report, result, progress):
    from cosim.base.paper import TABLE_IV, TABLE_IV_MARGINS
    from cosim.scenarios.runner import run_scenario
    from cosim.studies.design import design

    _say(progress, "compensator design (differential evolution, then local polish)")
    options = {}
    if settings.design_maxiter is not None:
        options["maxiter"] = settings.design_maxiter
    if settings.design_popsize is not None:
        options["popsize"] = settings.design_popsize
    found = design(seed=settings.seed, **options)
    result.design = found.to_dict()
    _say(progress, "parking co-simulation, designed controller")
    run = run_scenario("parking", sections=found.sections, stop_time=settings.parking_stop_time,
                       out_dir=out / "parking_designed")
    summary = run.summary()
    result.design_parking = {key: summary[key] for key in
                             ("status", "diverged", "vibration_index", "vibrates", "max_abs_tau_s")}
    four = result.table_iv.get(4, {})
    a, b = found.settings["a"], found.settings["b"]
    cost_four = a * four.get("gm_db", float("nan")) + b * four.get("pm_deg", float("nan"))
    paper_four = TABLE_IV_MARGINS[4]
    report.heading("5. Optimised compensator (paper eqs. 29-30), beside controller 4")
    report.paragraph(
        f"Maximise J = {found.settings['a']:g} GM_dB + {found.settings['b']:g} PM_deg subject to "
        f"||T_zw||_inf <= {found.settings['hinf_max']:g} (< 1 with a "
        f"safety margin) and {found.settings['p_min']:g} <= p_lag < z_lag < z_lead < p_lead <= "
        f"{found.settings['p_max']:g} rad/s, one lag and two leads, K_v = {found.settings['kv']:g}: "
        f"scipy differential evolution "
        f"(seed {settings.seed}) and a local polish, {found.wall_time_s:.1f} s, {found.evaluations} evaluations. "
        f"The paper's local MATLAB solver found controller 4 (J = "
        f"{a * paper_four['gm_db'] + b * paper_four['pm_deg']:.1f} from its printed margins).")
    parking_four = result.parking.get(4, {})
    report.table(["", "sections P:Z", "PM [deg]", "GM [dB]", "||Tzw||", "J", "vibration index [N.m]"], [
        ["controller 4", " ".join(f"{p:g}:{z:g}" for p, z in TABLE_IV[4]), _fmt(four.get("pm_deg"), 2),
         _fmt(four.get("gm_db"), 2), _fmt(four.get("hinf_tzw"), 3), _fmt(cost_four, 2),
         _fmt(parking_four.get("vibration_index"), 4)],
        ["designed", " ".join(f"{p:.4g}:{z:.4g}" for p, z in found.sections), _fmt(found.pm_deg, 2),
         _fmt(found.gm_db, 2), _fmt(found.hinf_tzw, 3), _fmt(found.cost, 2),
         _fmt(summary["vibration_index"], 4)],
    ])
    if "plot" in run.files:
        images = [(Path("parking_designed") / "tau_s.png", "designed controller")]
        if (out / "parking_4" / "tau_s.png").exists():
            images.insert(0, (Path("parking_4") / "tau_s.png", "controller 4"))
        report.images(images)


#: What a reproduction writes into its folder (and a new one removes first).
REPORT_FILES = ("report.md", "report.html", "results.json")
REPORT_FOLDERS = ("sysid", "bode", "parking_1", "parking_2", "parking_3", "parking_4", "parking_designed")


def _clear_earlier_report(out):
    """Remove what an earlier reproduction wrote, so none of it passes for this run's; nothing else."""
    import shutil

    for name in REPORT_FILES:
        (out / name).unlink(missing_ok=True)
    for name in REPORT_FOLDERS:
        if (out / name).is_dir():
            shutil.rmtree(out / name)


def reproduce(out_dir="report", settings=ReproductionSettings(), progress=None):
    """Run the whole chain and write ``report.md``, ``report.html`` and ``results.json``.

    Parameters
    ----------
    out_dir : path-like
    settings : ReproductionSettings
        :data:`QUICK` for a fast check.
    progress : callable, optional
        ``progress(text)`` at the start of each step.

    Returns
    -------
    Reproduction
    """
    from cosim import __version__

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _clear_earlier_report(out)
    start = time.perf_counter()
    result = Reproduction(out_dir=out)
    report = _Report()
    report.heading("eps-cosim reproduces Lee, Kim, Kim, IEEE TCST 2017", level=1)
    report.paragraph(
        f"Generated {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M UTC} by eps-cosim {__version__} "
        f"(Python {platform.python_version()}, {platform.machine()}) with `eps-cosim reproduce`. Every number "
        f"is computed by this run, except the columns marked 'paper'."
        + ("" if settings == ReproductionSettings() else f" Reduced settings: {settings}."))
    _identification_step(out, settings, report, result, progress)
    _table_iv_step(report, result, progress)
    _parking_step(out, settings, report, result, progress)
    _bode_step(out, report, progress)
    _design_step(out, settings, report, result, progress)
    result.wall_time_s = time.perf_counter() - start
    report.paragraph(f"Total wall time {result.wall_time_s:.0f} s.")
    result.files = {"markdown": out / "report.md", "html": out / "report.html", "json": out / "results.json"}
    result.files["markdown"].write_text(report.markdown())
    result.files["html"].write_text(report.html("eps-cosim reproduction report"))
    result.files["json"].write_text(json.dumps(result.to_dict(), indent=2) + "\n")
    return result


def print_progress(text):
    """Progress on stderr (on a terminal only), with the time since the first message.

    Written through tqdm, above any bar a step is drawing, so the two do not mix.
    """
    from cosim.base.progress import note

    now = time.perf_counter()
    if not hasattr(print_progress, "start"):
        print_progress.start = now
    note(f"[{now - print_progress.start:6.1f} s] {text}")
