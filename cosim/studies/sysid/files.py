"""Files of an identification: frequency responses (FRF CSV) and rig time series."""

import csv
import math
from pathlib import Path

import numpy as np

from cosim.base.errors import UsageError
from cosim.studies.sysid.experiment import SineRecord, SweepSettings, frf_point
from cosim.studies.sysid.fit import _MIN_FREQUENCIES
from cosim.studies.sysid.model import FrequencyResponse

#: Columns of an FRF file, in this order when written (SI units).
FRF_COLUMNS = ("freq_hz", "mag_theta2_per_iq", "mag_tau_s_per_iq", "mag_theta2_per_tau_s")

#: Columns a time-series file must have; ``segment`` and ``amplitude_nm`` are optional.
TIMESERIES_COLUMNS = ("time", "i_q", "theta_2", "tau_s")
#: Optional columns of a time-series file: the commanded frequency at each
#: sample, a test number, the commanded amplitude.
TIMESERIES_OPTIONAL = ("freq_hz", "segment", "amplitude_nm")


def _where(path, line):
    return f"{path}: line {line}"


def _read_table(path, required, optional=(), hint=""):
    """Rows of a CSV file as ``(line number, {column: float})``, checked; UsageError on any problem."""
    import stat

    path = Path(path)
    try:
        if path.exists() and not stat.S_ISREG(path.stat().st_mode):  # /dev/zero or a pipe: read without end
            raise UsageError(f"{path}: not a regular file (a device, a pipe or a folder); give a CSV file")
        handle = open(path, newline="")
    except OSError as error:
        raise UsageError(f"{path}: cannot read: {error.strerror or error}") from None
    with handle:
        reader = csv.reader(handle)
        header = None
        rows = []
        try:
            for fields in reader:
                if not fields or not "".join(fields).strip() or fields[0].lstrip().startswith("#"):
                    continue
                line = reader.line_num
                if header is None:
                    header = [f.strip() for f in fields]
                    missing = [c for c in required if c not in header]
                    if missing:
                        raise UsageError(
                            f"{_where(path, line)}: missing column(s) {', '.join(missing)}; the header must "
                            f"name {', '.join(required)}" + (f" (optional: {', '.join(optional)})" if optional else "")
                            + f", found: {', '.join(header) or 'nothing'}" + hint)
                    twice = sorted({c for c in header if c in (*required, *optional) and header.count(c) > 1})
                    if twice:  # which of the two would be read is a guess: refuse it
                        raise UsageError(f"{_where(path, line)}: the header names {', '.join(twice)} more than "
                                         "once; give each column once")
                    columns = {c: header.index(c) for c in (*required, *optional) if c in header}
                    continue
                if len(fields) != len(header):
                    raise UsageError(f"{_where(path, line)}: {len(fields)} values for {len(header)} columns")
                row = {}
                for name, index in columns.items():
                    text = fields[index].strip()
                    try:
                        value = float(text)
                    except ValueError:
                        raise UsageError(f"{_where(path, line)}: column {name}: {text!r} is not a number") from None
                    if not math.isfinite(value):
                        raise UsageError(f"{_where(path, line)}: column {name}: {text!r} is not a finite number")
                    row[name] = value
                rows.append((line, row))
        except UnicodeDecodeError:
            raise UsageError(f"{path}: not a text (UTF-8) CSV file") from None
        except csv.Error as error:
            raise UsageError(f"{_where(path, reader.line_num)}: {error}") from None
    if header is None:
        raise UsageError(f"{path}: line 1: the file is empty; expected the header {','.join(required)}")
    return rows, [c for c in optional if c in header]


def read_frf_csv(path):
    """Read an FRF file; see the README section on ``eps-cosim identify``.

    One row per sine test, header ``freq_hz,mag_theta2_per_iq,
    mag_tau_s_per_iq,mag_theta2_per_tau_s`` in any order (SI: Hz, rad/A,
    N.m/A, rad/N.m); ``mag_tau_s_per_iq`` may be left out (it is then the
    ratio of the other two); an ``amplitude_nm`` column is kept; other
    columns, blank lines and lines starting with ``#`` are ignored.  A
    frequency may repeat (several amplitudes); at least 5 distinct ones.

    Parameters
    ----------
    path : path-like

    Returns
    -------
    FrequencyResponse

    Raises
    ------
    cosim.base.errors.UsageError
        Naming the file, the line and the problem.
    """
    required = ("freq_hz", "mag_theta2_per_iq", "mag_theta2_per_tau_s")
    rows, present = _read_table(path, required, ("mag_tau_s_per_iq", "amplitude_nm"))
    positive = [c for c in (*required, "mag_tau_s_per_iq") if c in required or c in present]
    for line, row in rows:
        for name in positive:
            if not row[name] > 0.0:
                raise UsageError(f"{_where(path, line)}: column {name}: {row[name]!r} must be > 0"
                                 + (" (a magnitude)" if name.startswith("mag") else " (a frequency, Hz)"))
    _enough_frequencies(path, rows, [row["freq_hz"] for _, row in rows], "frequencies")

    def column(name):
        return np.array([row[name] for _, row in rows], dtype=float)

    theta2_iq = column("mag_theta2_per_iq")
    theta2_tau = column("mag_theta2_per_tau_s")
    tau_iq = column("mag_tau_s_per_iq") if "mag_tau_s_per_iq" in present else theta2_iq / theta2_tau
    return FrequencyResponse(column("freq_hz"), theta2_iq, tau_iq, theta2_tau,
                             column("amplitude_nm") if "amplitude_nm" in present else None)


def _enough_frequencies(path, rows, frequencies, what):
    distinct = len(set(frequencies))
    if distinct < _MIN_FREQUENCIES:
        span = f"lines {rows[0][0]}-{rows[-1][0]}" if rows else "no data lines"
        raise UsageError(f"{path}: {span}: only {distinct} distinct {what}; the fit needs at least "
                         f"{_MIN_FREQUENCIES}")


def write_frf_csv(path, frf):
    """Write ``frf`` in the format :func:`read_frf_csv` reads (plus ``amplitude_nm`` when known)."""
    columns = list(FRF_COLUMNS) + (["amplitude_nm"] if frf.amplitude_nm is not None else [])
    data = [frf.freq_hz, frf.mag_theta2_per_iq, frf.mag_tau_s_per_iq, frf.mag_theta2_per_tau_s]
    if frf.amplitude_nm is not None:
        data.append(frf.amplitude_nm)
    with open(path, "w", newline="") as handle:
        handle.write(",".join(columns) + "\n")
        for values in zip(*data):
            handle.write(",".join(f"{v:.10g}" for v in values) + "\n")


def sine_segments(time, current, tolerance=0.02, min_cycles=3):
    """Split a stepped-sine record into its sines, by the zero crossings of the current.

    Upward zero crossings are taken with hysteresis (the current must have
    gone below -10 % of its 99th-percentile magnitude since the last one),
    their times interpolated between samples.  Consecutive cycles whose
    frequencies agree within ``tolerance`` (the Table II steps differ by
    6 %) make one sine; a cycle that does not fit (a change of frequency,
    a pause, a restart) ends it.  Sines of fewer than ``min_cycles`` cycles
    are dropped.

    Parameters
    ----------
    time, current : array_like
        Sample times (increasing) and the motor current.

    Returns
    -------
    list of (first, last, frequency_hz)
        Sample index range (inclusive) of each sine, and its frequency (the
        least-squares slope of its crossing times).  A sine is taken to run
        from a period before its first whole cycle (where one that starts at
        rest at zero phase begins) to a period after its last, but not past
        a gap in the sampling or the next sine.
    """
    time = np.asarray(time, dtype=float)
    current = np.asarray(current, dtype=float)
    if len(current) < 3:
        return []
    threshold = 0.1 * float(np.percentile(np.abs(current), 99))
    if not threshold > 0.0:
        return []
    index = np.arange(len(current))
    state = np.where(current > threshold, 1, np.where(current < -threshold, -1, 0))
    # The last decided state at each sample (+1 above the band, -1 below).
    last_decided = np.maximum.accumulate(np.where(state != 0, index, 0))
    held = state[last_decided]
    rises = np.nonzero((held[1:] == 1) & (held[:-1] == -1))[0] + 1  # first sample above the band
    last_negative = np.maximum.accumulate(np.where(current < 0.0, index, 0))
    below = last_negative[rises - 1]
    above = below + 1
    fraction = -current[below] / (current[above] - current[below])
    crossings = time[below] + fraction * (time[above] - time[below])
    if len(crossings) < min_cycles + 1:
        return []
    frequencies = 1.0 / np.diff(crossings)
    groups = []  # (first crossing time, last crossing time, frequency)
    first, total = 0, frequencies[0]

    def close(first, last_cycle):
        cycles = last_cycle - first + 1
        if cycles >= min_cycles:
            times = crossings[first:last_cycle + 2]
            # The period is the slope of crossing time over cycle number: least
            # squares over all crossings, less sensitive to noise than the ends.
            period = np.polyfit(np.arange(len(times), dtype=float), times, 1)[0]
            groups.append((times[0], times[-1], 1.0 / period))

    for k in range(1, len(frequencies)):
        mean = total / (k - first)
        if abs(frequencies[k] / mean - 1.0) <= tolerance:
            total += frequencies[k]
            continue
        close(first, k - 1)
        first, total = k, frequencies[k]
    close(first, len(frequencies) - 1)

    # A sine runs about a period before its first whole cycle (one that
    # starts from rest at zero phase: exactly) and up to a period after its
    # last.  Widen each by that much, but where two sines meet, split at a
    # gap in the sampling between them if there is one, else where the second
    # began; and keep to the samples where the current is out of the band
    # around zero, so that a pause is left out.
    steps = np.diff(time)
    gap = 1.5 * float(np.median(steps))
    gap_starts, gap_ends = time[:-1][steps > gap], time[1:][steps > gap]
    splits = []  # (end of one sine, start of the next)
    for (_, stop, _), (start, _, frequency) in zip(groups, groups[1:]):
        between = np.nonzero((gap_starts >= stop) & (gap_starts < start))[0]
        if len(between):
            splits.append((gap_starts[between[0]], gap_ends[between[-1]]))
        else:
            boundary = max(stop, start - 1.0 / frequency)
            splits.append((boundary, boundary))
    decided = index[state != 0]
    segments = []
    for number, (start, stop, frequency) in enumerate(groups):
        period = 1.0 / frequency
        begin = max(start - period, splits[number - 1][1] if number else time[0])
        end = min(stop + period, splits[number][0] if number < len(splits) else time[-1])
        lo = int(np.searchsorted(time, begin, side="left"))
        hi = int(np.searchsorted(time, end, side="right")) - 1
        if segments:
            lo = max(lo, segments[-1][1] + 1)
        inside = decided[(decided >= lo) & (decided <= hi)]
        if len(inside):
            lo, hi = int(inside[0]), int(inside[-1])
        segments.append((lo, hi, frequency))
    return segments


def read_timeseries_csv(path, settle_s=SweepSettings.settle_s):
    """Read a stepped-sine time series and cut it into one :class:`SineRecord` per sine.

    Header (any order): ``time,i_q,theta_2,tau_s`` (s, A, rad, N.m), and
    optionally ``freq_hz`` (Hz), ``segment``, ``amplitude_nm``.  ``time``
    must increase.

    * With ``freq_hz``, the commanded frequency of the sine running at each
      sample (0 marks samples outside any sine, which are skipped), a sine
      test is a maximal run of consecutive rows with the same ``freq_hz``
      (and the same ``segment``, when given: use it when two tests at one
      frequency follow each other).
    * Without it, the sines are found in the current (:func:`sine_segments`):
      a new test starts where the frequency steps, or after a pause (a gap
      in time, or the current near zero, of a tenth of a period or more);
      two tests at the same frequency need such a pause between them.

    In each test the first ``settle_s`` seconds are transient; the rest must
    hold at least 2 whole periods.

    Raises
    ------
    cosim.base.errors.UsageError
        Naming the file, the line(s) and the problem.
    """
    rows, present = _read_table(path, TIMESERIES_COLUMNS, TIMESERIES_OPTIONAL)
    previous = None
    for line, row in rows:
        if row.get("freq_hz", 0.0) < 0.0:
            raise UsageError(f"{_where(path, line)}: column freq_hz: {row['freq_hz']!r} must be >= 0 "
                             "(0 marks samples outside any sine)")
        if previous is not None and not row["time"] > previous:
            raise UsageError(f"{_where(path, line)}: column time: {row['time']!r} does not increase "
                             f"(the line before has {previous!r})")
        previous = row["time"]
    if "freq_hz" in present:
        segments = []
        key = None
        for line, row in rows:
            this = (row["freq_hz"], row.get("segment"))
            if this != key:
                segments.append([])
                key = this
            if row["freq_hz"] > 0.0:
                segments[-1].append((line, row))
        segments = [(s, s[0][1]["freq_hz"]) for s in segments if s]
    else:
        found = sine_segments([r["time"] for _, r in rows], [r["i_q"] for _, r in rows])
        segments = [(rows[lo:hi + 1], frequency) for lo, hi, frequency in found]
    records = []
    for segment, frequency in segments:
        first, last = segment[0][0], segment[-1][0]
        data = np.array([[r["time"], r["i_q"], r["theta_2"], r["tau_s"]] for _, r in segment], dtype=float)
        length = data[-1, 0] - data[0, 0]
        if length - settle_s < 2.0 / frequency - 1e-9 * length:
            raise UsageError(
                f"{path}: lines {first}-{last}: the sine at {frequency:g} Hz lasts {length:.4g} s, less than "
                f"the settling time {settle_s:g} s plus 2 periods ({2.0 / frequency:.4g} s); "
                "record longer or pass a shorter --settle")
        amplitude = segment[0][1].get("amplitude_nm", float("nan"))
        record = SineRecord(frequency, amplitude, data[:, 0], data[:, 1], data[:, 2], data[:, 3], settle_s)
        try:
            frf_point(record)
        except ValueError as error:
            raise UsageError(f"{path}: lines {first}-{last}: {error}") from None
        records.append(record)
    frequencies = [r.frequency_hz for r in records]
    if "freq_hz" in present:
        _enough_frequencies(path, rows, frequencies, "sine frequencies (freq_hz > 0)")
    else:
        # Estimates of one commanded frequency differ in the last digits: one within 1 %.
        distinct, last = [], None
        for frequency in sorted(frequencies):
            if last is None or frequency > 1.01 * last:
                distinct.append(frequency)
            last = frequency
        _enough_frequencies(path, rows, distinct, "sine frequencies found in i_q")
    return records


def write_timeseries_csv(path, records, pause_s=0.0):
    """Write records one after another in the format :func:`read_timeseries_csv` reads.

    Each record's time is shifted to follow the previous one; each gets a
    ``segment`` number and its ``amplitude_nm``.
    """
    offset = 0.0
    with open(path, "w", newline="") as handle:
        handle.write("time,i_q,theta_2,tau_s,freq_hz,amplitude_nm,segment\n")
        for number, record in enumerate(records, start=1):
            t = record.time - record.time[0] + offset
            tail = f",{record.frequency_hz:.10g},{record.amplitude_nm:.10g},{number}\n"
            for values in zip(t, record.i_q, record.theta_2, record.tau_s):
                handle.write(",".join(f"{v:.12g}" for v in values) + tail)
            step = float(np.median(np.diff(record.time))) if len(record.time) > 1 else 1.0
            offset = t[-1] + step + pause_s
