"""Figures of merit of a steering run (spec section 6)."""

import numpy as np

__all__ = ["VIBRATION_BAND_HZ", "VibrationIndexUnavailable", "vibration_index", "band_pass"]

#: Pass band of the vibration index, Hz.
VIBRATION_BAND_HZ = (15.0, 100.0)


class VibrationIndexUnavailable(ValueError):
    """A trace from which the vibration index cannot be computed (too coarse, too short)."""


def band_pass(signal, sample_time, band=VIBRATION_BAND_HZ, order=4):
    """Zero-phase Butterworth band-pass of ``signal`` sampled every ``sample_time`` s.

    ``scipy.signal.butter(order, band, "bandpass")`` run forwards and
    backwards (``sosfiltfilt``), so the filtered signal has no phase lag.
    """
    from scipy.signal import butter, sosfiltfilt

    nyquist = 0.5 / sample_time
    if band[1] >= nyquist:
        raise VibrationIndexUnavailable(
            f"the sample time {sample_time:g} s is too coarse for the {band[0]:g}-{band[1]:g} Hz band "
            f"(it needs a step below {0.5 / band[1]:g} s)")
    sos = butter(order, band, btype="bandpass", fs=1.0 / sample_time, output="sos")
    signal = np.asarray(signal, dtype=float)
    # sosfiltfilt pads with 3 * (2 * sections + 1) samples each side and needs more than that.
    needed = 3 * (2 * len(sos) + 1) + 1
    if len(signal) < needed:
        raise VibrationIndexUnavailable(f"{len(signal)} samples are too few for the zero-phase band-pass "
                                        f"(it needs {needed}): run longer")
    return sosfiltfilt(sos, signal)


def vibration_index(time, tau_s, stop_time):
    """The vibration index of a run, N.m.

    The RMS of ``tau_s`` after the zero-phase 4th-order Butterworth band-pass
    15-100 Hz, over ``t >= stop_time/3``.  The whole trace is filtered and
    then windowed, so the window's start carries no filter transient.

    Parameters
    ----------
    time, tau_s : array_like
        Uniformly sampled trace (the master traces ``tau_s`` at every
        communication step).
    stop_time : float

    Raises
    ------
    VibrationIndexUnavailable
        When the trace is sampled too coarsely for the band, or too short.
    """
    time = np.asarray(time, dtype=float)
    if len(time) < 2:
        raise VibrationIndexUnavailable(f"{len(time)} samples are too few for the vibration index: run longer")
    sample_time = (time[-1] - time[0]) / (len(time) - 1)
    filtered = band_pass(tau_s, sample_time)
    window = time >= stop_time / 3.0
    return float(np.sqrt(np.mean(filtered[window] ** 2)))
