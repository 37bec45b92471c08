"""The linear two-mass model of the identification (paper eqs. 11-13) and its frequency responses."""

from dataclasses import dataclass

import numpy as np

from cosim.base.paper import TABLE_II

#: Motor torque constant of Table II, N.m/A.
K_M = TABLE_II["K_m"]


def _s(freq_hz):
    return 2j * np.pi * np.asarray(freq_hz, dtype=float)


def theta2_per_iq(freq_hz, J1, C1, J2, C2, K, K_m=K_M):
    """Eq. 11: ``theta_2/i_q`` in rad/A, complex, at ``s = j*2*pi*f``.

    ``K_m (J1 s^2 + C1 s + K) / ((J1 s^2 + C1 s + K)(J2 s^2 + C2 s + K) - K^2)``.
    """
    s = _s(freq_hz)
    p1 = J1 * s * s + C1 * s + K
    p2 = J2 * s * s + C2 * s + K
    return K_m * p1 / (p1 * p2 - K * K)


def tau_s_per_iq(freq_hz, J1, C1, J2, C2, K, K_m=K_M):
    """Eq. 12 with its sign: ``tau_s/i_q`` in N.m/A, complex.

    ``-K_m K (J1 s^2 + C1 s) / dom``; the paper prints the magnitude's form
    (the sign follows from ``tau_s = K (theta_1 - theta_2)``).
    """
    s = _s(freq_hz)
    p1 = J1 * s * s + C1 * s + K
    p2 = J2 * s * s + C2 * s + K
    return -K_m * K * (J1 * s * s + C1 * s) / (p1 * p2 - K * K)


def theta2_per_tau_s(freq_hz, J1, C1, K):
    """Eq. 13 with its sign: ``theta_2/tau_s`` in rad/N.m, complex.

    ``-(J1 s^2 + C1 s + K) / (K (J1 s^2 + C1 s))``: it involves only the
    steering wheel.
    """
    s = _s(freq_hz)
    wheel = J1 * s * s + C1 * s
    return -(wheel + K) / (K * wheel)


def model_frf(freq_hz, J1, C1, J2, C2, K, K_m=K_M):
    """The magnitudes of eqs. 11-13 as a :class:`FrequencyResponse`."""
    freq = np.asarray(freq_hz, dtype=float)
    return FrequencyResponse(
        freq_hz=freq,
        mag_theta2_per_iq=np.abs(theta2_per_iq(freq, J1, C1, J2, C2, K, K_m)),
        mag_tau_s_per_iq=np.abs(tau_s_per_iq(freq, J1, C1, J2, C2, K, K_m)),
        mag_theta2_per_tau_s=np.abs(theta2_per_tau_s(freq, J1, C1, K)),
    )


@dataclass
class FrequencyResponse:
    """Measured (or modelled) FRF magnitudes, one entry per sine test.

    A frequency may appear several times (one entry per amplitude).

    Attributes
    ----------
    freq_hz : numpy.ndarray
        Frequencies, Hz.
    mag_theta2_per_iq : numpy.ndarray
        ``|theta_2/i_q|``, rad/A.
    mag_tau_s_per_iq : numpy.ndarray
        ``|tau_s/i_q|``, N.m/A.
    mag_theta2_per_tau_s : numpy.ndarray
        ``|theta_2/tau_s|``, rad/N.m.
    amplitude_nm : numpy.ndarray or None
        Excitation amplitude as assist torque, N.m, when known.
    """

    freq_hz: np.ndarray
    mag_theta2_per_iq: np.ndarray
    mag_tau_s_per_iq: np.ndarray
    mag_theta2_per_tau_s: np.ndarray
    amplitude_nm: np.ndarray | None = None

    def __len__(self):
        return len(self.freq_hz)

    @property
    def n_frequencies(self):
        """Number of distinct frequencies."""
        return len(np.unique(self.freq_hz))
