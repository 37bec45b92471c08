"""Numbers published in the reference paper, for comparison only.

Lee, Kim, Kim, "Controller Design of an Electric Power Steering System",
IEEE Trans. Control Systems Technology, 2017.  Nothing in the toolkit's
computations reads these values except to compare against them or to select
a published controller; the physical defaults live in the component
declarations (``cosim.models``).
"""

__all__ = ["TABLE_IV", "TABLE_IV_MARGINS", "PM_WITHOUT_COMPENSATOR_DEG", "EQ14", "TABLE_II", "TABLE_III"]

#: Table IV lead-lag cascades as ((p, z), ...) in rad/s, cascade order.
#: The paper pads unused sections with p = z = 1 (identity); they are left out.
TABLE_IV = {
    1: ((150.0, 100.0),),
    2: ((300.0, 100.0),),
    3: ((300.0, 100.0), (5.0, 25.0)),
    4: ((1000.0, 55.3), (6.0, 32.7), (713.0, 80.2)),
}

#: Table IV margins as printed: phase margin (deg), gain margin (dB), ||T_zw||_inf.
TABLE_IV_MARGINS = {
    1: {"pm_deg": -9.74, "gm_db": -7.09, "hinf_tzw": 44.308},
    2: {"pm_deg": 2.05, "gm_db": 0.89, "hinf_tzw": 4.083},
    3: {"pm_deg": 15.0, "gm_db": 13.1, "hinf_tzw": 3.478},
    4: {"pm_deg": 56.4, "gm_db": 11.2, "hinf_tzw": 0.998},
}

#: Sec. IV-B: phase margin of P_eq*K_v*G_m with no compensator, parking.
PM_WITHOUT_COMPENSATOR_DEG = -15.7

#: Eq. 14: identified i30 parameters.
EQ14 = {"K": 143.24, "J1": 0.044, "C1": 0.25, "J2": 0.11, "C2": 1.35}

#: Table II: system identification sweep (amplitudes as assist torque, N.m).
TABLE_II = {"amplitudes": (5.0, 7.0, 9.0), "a0_hz": 1.0, "ratio": 1.0615, "count": 51, "K_m": 0.8764}

#: Table III: simulation and optimisation settings.
TABLE_III = {"omega_m_hz": 100.0, "tau_s0": 2.0, "K_v": 35.0, "F_c": 2.0, "a": 0.1, "b": 1.0,
             "p_min": 6.0, "p_max": 1000.0}
