"""Helpers of the identification tests: the two-mass plant's frequency responses written from its ODEs, files, the CLI."""


import numpy as np

from cosim.cli import main as cli

FITTED = ("J1", "C1", "J2", "C2")


def state_space_frf(freq_hz, J1, C1, J2, C2, K, K_m):
    """|theta_2/i_q|, |tau_s/i_q|, |theta_2/tau_s| of the two-mass ODEs, tau_h = tau_l = 0.

    States (theta_1, omega_1, theta_2, omega_2), input tau_a = K_m * i_q.
    """
    A = np.array([[0.0, 1.0, 0.0, 0.0],
                  [-K / J1, -C1 / J1, K / J1, 0.0],
                  [0.0, 0.0, 0.0, 1.0],
                  [K / J2, 0.0, -K / J2, -C2 / J2]])
    B = np.array([0.0, 0.0, 0.0, K_m / J2])
    theta2, tau_s = [], []
    for f in np.atleast_1d(freq_hz):
        x = np.linalg.solve(2j * np.pi * f * np.eye(4) - A, B)
        theta2.append(x[2])
        tau_s.append(K * (x[0] - x[2]))
    theta2, tau_s = np.array(theta2), np.array(tau_s)
    return np.abs(theta2), np.abs(tau_s), np.abs(theta2 / tau_s)


def relative_errors(found, truth):
    return {name: found[name] / truth[name] - 1.0 for name in FITTED}


def run_cli(capsys, *argv):
    status = cli.main(["identify", *map(str, argv)])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def write_csv(path, header, rows):
    with open(path, "w") as handle:
        handle.write(",".join(header) + "\n")
        for row in rows:
            handle.write(",".join(str(v) for v in row) + "\n")
    return path
