"""Plots of an identification: measured against fitted magnitude (the paper's Figs. 3 and 4)."""

from pathlib import Path

import numpy as np

_TICKS_HZ = (0.1, 0.2, 0.5, 1, 2, 3, 5, 7, 10, 15, 20, 30, 50, 100, 200, 500, 1000)


def _footer(result):
    """Three lines: each stage's fitted values with standard error and unit (from the declarations), the known ones."""
    from cosim.models import PLANT

    def value(name):
        std = result.std.get(name)
        spread = f" +/- {std:.2g}" if std is not None and np.isfinite(std) else ""
        return f"{name} = {getattr(result, name):.6g}{spread} {PLANT[name].unit}"

    wheel = ", ".join(value(name) for name in ("J1", "C1"))
    column = ", ".join(value(name) for name in ("J2", "C2"))
    known = (f"known: K = {result.K:.6g} {PLANT['K'].unit}, K_m = {result.K_m:.6g} N.m/A; "
             f"RMS log-residual {result.residual_rms:.2g}")
    return f"stage 1: {wheel}\nstage 2: {column}\n{known}"


def plot_identification(result, frf, out_dir):
    """The paper's Figs. 3 and 4 (and eq. 11's fit): measured against fitted magnitude.

    Writes ``fig3_theta2_per_tau_s.png`` (eq. 13, stage 1),
    ``fig4_tau_s_per_iq.png`` (eq. 12, not fitted: a check) and
    ``theta2_per_iq.png`` (eq. 11, stage 2), in dB over log frequency.

    Returns
    -------
    list of pathlib.Path
    """
    from cosim.base.extras import require

    matplotlib = require("matplotlib", "identification plots")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    low, high = float(np.min(frf.freq_hz)), float(np.max(frf.freq_hz))
    dense = np.geomspace(low, high, 600)
    model = result.model(dense)
    fitted = _footer(result)
    figures = [
        ("fig3_theta2_per_tau_s.png", "mag_theta2_per_tau_s", "|theta_2 / tau_s|  (dB re 1 rad/N.m)",
         "Fig. 3: theta_2/tau_s, eq. 13 (stage 1: J1, C1)"),
        ("fig4_tau_s_per_iq.png", "mag_tau_s_per_iq", "|tau_s / i_q|  (dB re 1 N.m/A)",
         "Fig. 4: tau_s/i_q, eq. 12 (not fitted)"),
        ("theta2_per_iq.png", "mag_theta2_per_iq", "|theta_2 / i_q|  (dB re 1 rad/A)",
         "theta_2/i_q, eq. 11 (stage 2: J2, C2)"),
    ]
    written = []
    for name, attribute, ylabel, title in figures:
        fig, ax = plt.subplots(figsize=(7.0, 4.5))
        amplitudes = frf.amplitude_nm
        measured = getattr(frf, attribute)
        if amplitudes is not None and np.all(np.isfinite(amplitudes)):
            for amplitude in np.unique(amplitudes):
                pick = amplitudes == amplitude
                ax.semilogx(frf.freq_hz[pick], 20 * np.log10(measured[pick]), "o", ms=3.5, mfc="none",
                            label=f"measured, {amplitude:g} N.m")
        else:
            ax.semilogx(frf.freq_hz, 20 * np.log10(measured), "o", ms=3.5, mfc="none", label="measured")
        ax.semilogx(dense, 20 * np.log10(getattr(model, attribute)), "-", lw=1.5, label="fitted model")
        ticks = [t for t in _TICKS_HZ if 0.98 * low <= t <= 1.02 * high]
        if len(ticks) >= 2:
            ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
            ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("frequency (Hz)")
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        fig.text(0.01, 0.01, fitted, fontsize=7, va="bottom", family="monospace")
        fig.tight_layout(rect=(0, 0.1, 1, 1))
        path = out_dir / name
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    return written
