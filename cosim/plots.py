"""Figures of co-simulation runs, in the style of the paper's Figs. 11-14."""

import numpy as np

__all__ = ["plot_run"]


def plot_run(data, path, title, instance="plant"):
    """Torque-sensor torque and steering angle against time, written as PNG to ``path``.

    ``data`` is a structured array with ``time`` and ``INSTANCE.tau_s``
    (``plant``, or ``system`` for EpsSystem), and ``INSTANCE.theta_1`` /
    ``driver.theta_ref`` when recorded: a run's
    :attr:`~cosim.master.RunResult.preview` (its min/max envelope, as many
    points as the figure shows) or its rows.  Drawn with matplotlib's Agg
    canvas directly (no pyplot, no GUI backend).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    names = data.dtype.names
    figure = Figure(figsize=(8, 5.5))
    FigureCanvasAgg(figure)
    torque, angle = figure.subplots(2, 1, sharex=True)
    torque.plot(data["time"], data[f"{instance}.tau_s"], lw=0.8, color="tab:blue")
    torque.set_ylabel("torque sensor tau_s [N.m]")
    torque.grid(True, alpha=0.4)
    torque.set_title(title)
    if "driver.theta_ref" in names:
        angle.plot(data["time"], np.degrees(data["driver.theta_ref"]), lw=0.8, ls="--", color="gray",
                   label="command")
    if f"{instance}.theta_1" in names:
        angle.plot(data["time"], np.degrees(data[f"{instance}.theta_1"]), lw=0.9, color="tab:red",
                   label="steering wheel")
    angle.set_ylabel("steering angle [deg]")
    angle.set_xlabel("time [s]")
    angle.grid(True, alpha=0.4)
    angle.legend(loc="upper right", fontsize="small")
    figure.subplots_adjust(left=0.1, right=0.97, bottom=0.09, top=0.94, hspace=0.12)  # as tight_layout placed them, without measuring every label first
    figure.savefig(path, dpi=110)
    return path
