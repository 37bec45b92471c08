"""Figures of merit of a steering run (spec section 6)."""

import numpy as np

__all__ = ["VIBRATION_BAND_HZ", "vibration_index", "band_pass"]

#: Pass band of the vibration index, Hz.
VIBRATION_BAND_HZ = (15.0, 100.0)


def band_pass(signal, sample_time, band=VIBRATION_BAND_HZ, order=4):
    """Zero-phase Butterworth band-pass of ``signal`` sampled every ``sample_time`` s.

    ``scipy.signal.butter(order, band, "bandpass")`` run forwards and
    backwards (``sosfiltfilt``), so the filtered signal has no phase lag.
    """
    from scipy.signal import butter, sosfiltfilt

    nyquist = 0.5 / sample_time
    if band[1] >= nyquist:
        raise ValueError(f"sample time {sample_time:g} s is too coarse for a band up to {band[1]:g} Hz")
    sos = butter(order, band, btype="bandpass", fs=1.0 / sample_time, output="sos")
    return sosfiltfilt(sos, np.asarray(signal, dtype=float))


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
    """
    time = np.asarray(time, dtype=float)
    if len(time) < 16:
        raise ValueError("too few samples for the vibration index")
    sample_time = (time[-1] - time[0]) / (len(time) - 1)
    filtered = band_pass(tau_s, sample_time)
    window = time >= stop_time / 3.0
    return float(np.sqrt(np.mean(filtered[window] ** 2)))
