"""Figures of co-simulation runs, in the style of the paper's Figs. 11-14."""

import numpy as np

__all__ = ["plot_run", "prepare_run"]

# Figures made ahead by prepare_run (in the figure process, while the run goes on), each used once.
_PREPARED = {}

# The run figure's resolution: made at the one it is written at, so that what prepare_run draws
# ahead (text laid out and rendered at this resolution) is what plot_run draws again.
_DPI = 110


def plot_run(data, path, title, instance="plant"):
    """Torque-sensor torque and steering angle against time, written as PNG to ``path``.

    ``data`` is a structured array with ``time`` and ``INSTANCE.tau_s``
    (``plant``, or ``system`` for EpsSystem), and ``INSTANCE.theta_1`` /
    ``driver.theta_ref`` when recorded (and ``vehicle.yaw_rate``, in a
    third panel, with the Vehicle as load): a run's
    :attr:`~cosim.master.fixed_step.RunResult.preview` (its min/max envelope, as many
    points as the figure shows) or its rows.  Drawn with matplotlib's Agg
    canvas directly (no pyplot, no GUI backend); with a figure of this shape
    made ahead by :func:`prepare_run` when there is one, else from scratch
    (the PNG is the same).
    """
    names = data.dtype.names
    shape = (instance, "driver.theta_ref" in names, f"{instance}.theta_1" in names) + (
        ("vehicle",) if "vehicle.yaw_rate" in names else ())
    figure, axes, lines = _PREPARED.pop(shape, None) or _run_figure(*shape)
    _fill(axes, lines, data, title, instance)
    _write_png(figure, path)
    return path


def _write_png(figure, path):
    """Draw ``figure`` and write it to ``path`` as an RGB PNG, at zlib's fastest level.

    What ``figure.savefig(path, dpi=_DPI)`` writes, pixel for pixel and with
    its text chunk and resolution, without the alpha channel (the figure is
    opaque) and compressed at level 1 instead of 6: about half the time, the
    file about as large (docs/performance.md).
    """
    import matplotlib
    from PIL import Image, PngImagePlugin

    figure.canvas.draw()
    image = Image.fromarray(np.asarray(figure.canvas.buffer_rgba())).convert("RGB")
    info = PngImagePlugin.PngInfo()
    info.add_text("Software", f"Matplotlib version{matplotlib.__version__}, https://matplotlib.org/")
    image.save(path, format="png", compress_level=1, pnginfo=info, dpi=(figure.dpi, figure.dpi))


def prepare_run(instance="plant"):
    """Make and draw, with stand-in data, the figure :func:`plot_run` will draw for ``instance``.

    What costs most in drawing a figure the first time is the same for any
    data: its axes, ticks, labels and fonts.  The figure process calls this
    while the run goes on, so that :func:`plot_run` has only the data to put in.
    """
    shape = (instance, True, True)
    figure, axes, lines = _run_figure(*shape)
    stand_in = np.zeros(400, dtype=[("time", "f8"), (f"{instance}.tau_s", "f8"), (f"{instance}.theta_1", "f8"),
                                    ("driver.theta_ref", "f8")])
    stand_in["time"] = np.linspace(0.0, 4.0, len(stand_in))
    stand_in[f"{instance}.tau_s"] = 5.0 * np.sin(np.pi * stand_in["time"])
    stand_in[f"{instance}.theta_1"] = stand_in["driver.theta_ref"] = 2.1 * np.sin(np.pi * stand_in["time"])
    _fill(axes, lines, stand_in, "stand-in", instance)
    figure.canvas.draw()
    _PREPARED[shape] = figure, axes, lines


def _run_figure(instance, command, wheel, vehicle=None):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(8, 7.5 if vehicle else 5.5), dpi=_DPI)
    FigureCanvasAgg(figure)
    torque, angle, *rest = figure.subplots(3 if vehicle else 2, 1, sharex=True)
    lines = {"tau_s": torque.plot([], [], lw=0.8, color="tab:blue")[0]}
    torque.set_ylabel("torque sensor tau_s [N.m]")
    torque.grid(True, alpha=0.4)
    if command:
        lines["command"] = angle.plot([], [], lw=0.8, ls="--", color="gray", label="command")[0]
    if wheel:
        lines["wheel"] = angle.plot([], [], lw=0.9, color="tab:red", label="steering wheel")[0]
    angle.set_ylabel("steering angle [deg]")
    angle.grid(True, alpha=0.4)
    if command or wheel:  # where it covers the least of the traces
        angle.legend(loc="best", fontsize="small")
    if vehicle:
        (yaw,) = rest
        lines["yaw_rate"] = yaw.plot([], [], lw=0.9, color="tab:green")[0]
        yaw.set_ylabel("vehicle yaw rate [deg/s]")
        yaw.grid(True, alpha=0.4)
    (rest or [angle])[-1].set_xlabel("time [s]")
    # as tight_layout placed them, without measuring every label first
    figure.subplots_adjust(left=0.1, right=0.97, bottom=0.07 if vehicle else 0.09, top=0.95 if vehicle else 0.94,
                           hspace=0.12)
    return figure, (torque, angle, *rest), lines


def _fill(axes, lines, data, title, instance):
    time, path = _envelope_path(data)
    lines["tau_s"].set_data(time, path(f"{instance}.tau_s"))
    if "command" in lines:
        lines["command"].set_data(time, np.degrees(path("driver.theta_ref")))
    if "wheel" in lines:
        lines["wheel"].set_data(time, np.degrees(path(f"{instance}.theta_1")))
    if "yaw_rate" in lines:
        lines["yaw_rate"].set_data(time, np.degrees(path("vehicle.yaw_rate")))
    axes[0].set_title(title)
    for axis in axes:
        axis.relim()
        axis.autoscale_view()


def _envelope_path(data):
    """The times to draw ``data`` at and a function of a column's name giving its values in drawing order.

    A preview of a run (:attr:`cosim.master.fixed_step.RunResult.preview`) is a min/max envelope: two rows per
    bucket of steps, both at the bucket's first time (at least 1,000 buckets for a run of more rows than
    that, whatever its planned stop time).  Drawn as they come, a trace whose buckets are wide on the
    figure would be a staircase.  Here the second row of a bucket is drawn half-way to the next one, and
    a falling bucket's maximum before its minimum, so that the line follows the trace.  Other
    data (rows of a run) are drawn as they are.
    """
    time = data["time"]
    n = len(time)
    if n < 4 or n % 2 or not np.array_equal(time[0::2], time[1::2]):
        return time, lambda name: data[name]
    starts = time[0::2]
    ends = np.append(starts[1:], starts[-1] + (starts[-1] - starts[-2]))
    drawn = np.empty(n)
    drawn[0::2], drawn[1::2] = starts, starts + 0.5 * (ends - starts)

    def path(name):
        low, high = data[name][0::2], data[name][1::2]
        middle = 0.5 * (low + high)
        falling = middle[1:] < middle[:-1]
        falling = np.append(falling, falling[-1])  # the last bucket goes on as the one before
        values = np.empty(n)
        values[0::2] = np.where(falling, high, low)
        values[1::2] = np.where(falling, low, high)
        return values
    return drawn, path
