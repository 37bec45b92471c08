"""Figures of merit of a steering run: the vibration index and its band-pass.

The band-pass is the spec's 4th-order Butterworth 15-100 Hz, run forwards and backwards as
``scipy.signal.sosfiltfilt`` runs it (odd padding, ``sosfilt_zi``'s steady state).  Its design is
the plain-Python one of EpsSystem's core (:func:`cosim.models.system.butterworth_band_pass`), its
recursion the C helper's ``sosfilt`` (:mod:`cosim.hosting.fmi_stage`) or, without a compiler,
``scipy.signal.sosfilt``: a run imports no ``scipy.signal``.  :class:`VibrationIndexStream`
computes the same index, bit for bit, from a trace given in pieces as a run goes.  It equals
scipy's ``sosfiltfilt(butter(...))`` to rounding (the sections are paired and scaled otherwise).
"""

import numpy as np

from cosim.models.system import butterworth_band_pass

__all__ = ["VIBRATION_BAND_HZ", "VibrationIndexUnavailable", "vibration_index", "band_pass",
           "butter_band_pass", "VibrationIndexStream"]

#: Pass band of the vibration index, Hz.
VIBRATION_BAND_HZ = (15.0, 100.0)
#: Order of its Butterworth band-pass (spec section 6): as many second-order sections. EpsSystem's
#: core, which imports no numpy, has its own (``cosim.models.system._BAND_ORDER``), the same.
BAND_ORDER = 4

_recursion = []  # the recursion this process uses, chosen at its first use (then never another)
_designs = {}


class VibrationIndexUnavailable(ValueError):
    """A trace from which the vibration index cannot be computed (too coarse, too short)."""


def butter_band_pass(sample_time, band=VIBRATION_BAND_HZ, order=BAND_ORDER):
    """``(sos, zi)``: the Butterworth band-pass in second-order sections (rows ``b0 b1 b2 1 a1 a2``)
    and ``sosfilt_zi``'s steady state of a unit step (closed form per section); once per sample time.

    Raises
    ------
    VibrationIndexUnavailable
        When the band reaches the Nyquist frequency of ``sample_time``, or the design breaks down.
    """
    if not sample_time > 0.0:
        raise VibrationIndexUnavailable(f"the sample time {sample_time!r} s is not > 0")
    nyquist = 0.5 / sample_time
    if band[1] >= nyquist:
        raise VibrationIndexUnavailable(
            f"the sample time {sample_time:g} s is too coarse for the {band[0]:g}-{band[1]:g} Hz band "
            f"(it needs a step below {0.5 / band[1]:g} s)")
    key = (order, tuple(band), sample_time)
    found = _designs.get(key)
    if found is None:
        too_fine = (f"the sample time {sample_time:g} s is too fine for a {band[0]:g}-{band[1]:g} Hz "
                    "band-pass")
        try:
            sections = butterworth_band_pass(order, band, sample_time)
        except (ValueError, ZeroDivisionError, OverflowError) as error:
            raise VibrationIndexUnavailable(f"{too_fine} ({error})") from None
        sos = np.array([(b0, b1, b2, 1.0, a1, a2) for b0, b1, b2, a1, a2 in sections])
        zi = np.empty((order, 2))
        scale = 1.0
        with np.errstate(all="ignore"):
            for row, (b0, b1, b2, _, a1, a2) in zip(zi, sos):
                # scipy.signal.lfilter_zi of one section, solved by hand, times the gain before it
                first = (b1 + b2 - b0 * (a1 + a2)) / (1.0 + a1 + a2)
                row[:] = scale * first, scale * (b2 - a2 * b0 - a2 * first)
                scale *= (b0 + b1 + b2) / (1.0 + a1 + a2)
        if not (np.all(np.isfinite(sos)) and np.all(np.isfinite(zi))):
            raise VibrationIndexUnavailable(too_fine)
        found = _designs[key] = (sos, zi)
    return found


def _samples_needed(sections):
    """The fewest samples sosfiltfilt takes with a band-pass of ``sections`` second-order sections:
    more than the 3 * (2 * sections + 1) it pads each side with."""
    return 3 * (2 * sections + 1) + 1


def _padding(sos):
    """sosfiltfilt's default odd-extension length for ``sos``."""
    ntaps = 2 * len(sos) + 1 - min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum()))
    return 3 * ntaps


def _sosfilt(sos, x, zi):
    """``scipy.signal.sosfilt(sos, x, zi=zi)`` for a 1-D float array; ``zi`` (sections x 2) is updated in place.

    Returns the filtered copy of ``x``.  By the C helper's recursion where it is available (the
    same for the whole process, so that a streamed index and a whole trace's agree bit for bit).
    """
    if not _recursion:
        from cosim.hosting import fmi_stage  # the project's C helper, compiled on first use

        module = fmi_stage.load()
        _recursion.append(None if module is None else module.sosfilt)
    x = np.ascontiguousarray(x, dtype=float)
    recursion = _recursion[0]
    if recursion is None:
        from scipy.signal import sosfilt  # no C compiler here

        y, final = sosfilt(sos, x, zi=zi)
        zi[...] = final
        return y
    y = np.empty_like(x)
    recursion(sos, x, zi, y)
    return y


def _filtfilt(sos, zi, signal):
    """``scipy.signal.sosfiltfilt(sos, signal)`` (odd padding) by :func:`_sosfilt`."""
    edge = _padding(sos)
    padded = np.concatenate((2 * signal[:1] - signal[edge:0:-1], signal, 2 * signal[-1:] - signal[-2:-(edge + 2):-1]))
    forward = _sosfilt(sos, padded, zi * padded[:1])
    backward = _sosfilt(sos, forward[::-1], zi * forward[-1:])[::-1]
    return backward[edge:-edge]


def band_pass(signal, sample_time, band=VIBRATION_BAND_HZ, order=BAND_ORDER):
    """Zero-phase Butterworth band-pass of ``signal`` sampled every ``sample_time`` s.

    The band-pass run forwards and backwards as ``scipy.signal.sosfiltfilt`` runs it, so the
    filtered signal has no phase lag.
    """
    sos, zi = butter_band_pass(sample_time, band, order)
    signal = np.asarray(signal, dtype=float)
    needed = _samples_needed(len(sos))
    if len(signal) < needed:
        raise VibrationIndexUnavailable(f"{len(signal)} samples are too few for the zero-phase band-pass "
                                        f"(it needs {needed}): run longer")
    return _filtfilt(sos, zi, signal)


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


class VibrationIndexStream:
    """The vibration index and max |tau_s| of a run from its ``tau_s`` trace given in pieces.

    Equal, bit for bit, to :func:`vibration_index` of the whole trace
    (``time = start + k * step``, the last sample at ``stop_time``): the
    forward pass of the zero-phase filter runs on each piece as it comes
    (the recursion is causal), keeping only its output over the window
    ``t >= stop_time / 3``; the backward pass runs at the end over that
    part only (from the end padding down), which is all the window's values
    depend on.  The mean of the squares is numpy's pairwise sum, evaluated
    over pieces of the window in the same tree.  The forward output is kept
    in memory up to :attr:`in_memory` samples (8 MB), beyond in an unnamed
    temporary file, so that memory does not grow with the run.

    Parameters
    ----------
    start_time, stop_time, step : float
    n_steps : int
        Steps of a completed run; the trace then has ``n_steps + 1`` samples.
    """

    in_memory = 1 << 20
    piece = 1 << 16

    def __init__(self, start_time, stop_time, step, n_steps):
        self.start_time, self.stop_time, self.step, self.n_steps = start_time, stop_time, step, n_steps
        self.count = 0
        self.max_abs = float("nan")
        self.problem = None
        self.kept = self.file = None
        n = n_steps + 1
        # vibration_index(times - start_time, tau_s, stop_time - start_time), with
        # times = start_time + k * step and the last one min(.., stop_time), as the master's.
        last = min(start_time + n_steps * step, stop_time) - start_time
        needed = _samples_needed(BAND_ORDER)  # a band-pass of order N has N sections
        if n < 2 or n < needed:  # said before the design, which a very short run's sample time breaks
            self.problem = (f"{n} samples are too few for the vibration index: run longer" if n < 2 else
                            f"{n} samples are too few for the zero-phase band-pass (it needs {needed}): run longer")
            return
        try:
            self.sos, zi = butter_band_pass(last / n_steps)
        except VibrationIndexUnavailable as problem:
            self.problem = str(problem)
            return
        self.zi = zi
        self.edge = _padding(self.sos)
        threshold = (stop_time - start_time) / 3.0
        k0 = int(threshold / step)
        k0 = max(0, min(k0 - 2, n - 1))
        while k0 < n - 1 and self._time(k0) < threshold:
            k0 += 1
        while k0 > 0 and self._time(k0 - 1) >= threshold:
            k0 -= 1
        self.k0 = k0 if self._time(k0) >= threshold else n
        self.pieces = []        # the samples until there are edge + 1, for the left padding
        self.state = None       # the forward pass's filter state once it runs
        self.n_window = n - self.k0
        # the forward output over the window, in memory or in a temporary file
        if self.n_window <= self.in_memory:
            self.kept, self.file = np.empty(self.n_window), None
        else:
            import tempfile

            self.kept, self.file = None, tempfile.TemporaryFile(prefix="eps_vibration_")
        self.tail = np.empty(0)  # the last edge + 1 samples, for the right padding

    def _time(self, k):
        t = self.start_time + k * self.step
        if k == self.n_steps:
            t = min(t, self.stop_time)
        return t - self.start_time

    def feed(self, values):
        """The next samples of the trace (a float array)."""
        values = np.asarray(values, dtype=float)
        if not len(values):
            return
        finite = values[np.isfinite(values)]
        if len(finite):
            largest = float(np.abs(finite).max())
            if not self.max_abs >= largest:  # also when max_abs is still NaN
                self.max_abs = largest
        first = self.count
        self.count += len(values)
        if self.problem is not None:
            return
        if self.count > self.n_steps + 1:
            self.problem = "the trace is longer than the run"
            return
        self.tail = np.concatenate((self.tail, values))[-(self.edge + 1):]
        if self.state is None:
            self.pieces.append(values)
            if self.count <= self.edge:
                return
            values, first, self.pieces = np.concatenate(self.pieces), 0, None
            left = 2 * values[:1] - values[self.edge:0:-1]
            self.state = self.zi * left[:1]
            _sosfilt(self.sos, left, self.state)
        self._forward(first, values)

    def _forward(self, first, values):
        y = _sosfilt(self.sos, values, self.state)
        start = max(first, self.k0)
        if start < first + len(y):
            part = y[start - first:]
            if self.kept is not None:
                self.kept[start - self.k0:start - self.k0 + len(part)] = part
            else:
                self.file.write(part.tobytes())

    def _window(self, lo, n):
        """The forward output at window samples ``lo .. lo + n - 1``."""
        if self.kept is not None:
            return self.kept[lo:lo + n]
        self.file.seek(8 * lo)
        return np.fromfile(self.file, dtype=float, count=n)

    def result(self, completed=True):
        """``(vibration index or None, max |tau_s|, note or None)`` as :func:`cosim.scenarios.runner.tau_s_metrics`."""
        if not completed:
            self.close()
            return None, self.max_abs, None
        if self.problem is None and self.count != self.n_steps + 1:
            self.problem = f"the trace has {self.count} samples, not {self.n_steps + 1}"
        if self.problem is not None:
            self.close()
            return None, self.max_abs, f"no vibration index: {self.problem}"
        try:
            edge, tail = self.edge, self.tail
            right = _sosfilt(self.sos, 2 * tail[-1:] - tail[-2:-(edge + 2):-1], self.state)
            state = self.zi * right[-1:]
            _sosfilt(self.sos, right[::-1], state)  # the backward pass over the end padding
            # The backward pass over the window, from its end, a leaf of numpy's
            # pairwise-summation tree at a time; each leaf's sum of squares is np.add.reduce's.
            sums = {}
            for lo, n in reversed(_pairwise_leaves(0, self.n_window, self.piece)):
                filtered = np.ascontiguousarray(_sosfilt(self.sos, self._window(lo, n)[::-1], state)[::-1])
                np.multiply(filtered, filtered, out=filtered)
                sums[lo] = np.add.reduce(filtered)  # in time order, as np.mean adds them
            total = _pairwise_total(0, self.n_window, self.piece, sums)
            return float(np.sqrt(total / self.n_window)), self.max_abs, None
        finally:
            self.close()

    def close(self):
        """Release the temporary file (if any)."""
        if self.file is not None:
            self.file.close()
            self.file = None


def _pairwise_leaves(lo, n, limit):
    """The ranges ``(lo, n)`` of at most ``limit`` samples at which numpy's pairwise sum of
    ``n`` values splits, in order (``n // 2`` rounded down to a multiple of 8, recursively)."""
    if n <= limit:
        return [(lo, n)]
    half = n // 2
    half -= half % 8
    return _pairwise_leaves(lo, half, limit) + _pairwise_leaves(lo + half, n - half, limit)


def _pairwise_total(lo, n, limit, sums):
    """numpy's pairwise sum of ``n`` values from the sums of its leaves (see :func:`_pairwise_leaves`)."""
    if n <= limit:
        return sums[lo]
    half = n // 2
    half -= half % 8
    return _pairwise_total(lo, half, limit, sums) + _pairwise_total(lo + half, n - half, limit, sums)
