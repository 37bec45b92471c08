"""The Vehicle core: the linear single-track model that gives the steering load."""

import json
import math

import numpy as np
import pytest
from scipy.linalg import expm

from cosim.models import SPECS, VEHICLE, ParameterError, VehicleCore
from cosim.models.vehicle import VehicleSpeedError


def _closed_form_yaw_gain(v, m=1300.0, a=1.05, b=1.60, C_f=90000.0, C_r=110000.0, i_s=16.0, **_):
    length = a + b
    k_us = (m / length) * (b / C_f - a / C_r)
    return v / (i_s * (length + k_us * v * v))


def test_vehicle_declares_the_single_track_parameters_with_their_defaults_and_units():
    expected = {"m": (1300.0, "kg"), "I_z": (2000.0, "kg.m2"), "a": (1.05, "m"), "b": (1.60, "m"),
                "C_f": (90000.0, "N/rad"), "C_r": (110000.0, "N/rad"), "trail": (0.04, "m"), "i_s": (16.0, "1")}
    for name, (start, unit) in expected.items():
        assert (VEHICLE[name].start, VEHICLE[name].unit) == (start, unit)
    assert [v.name for v in VEHICLE.inputs] == ["theta_2", "v_car"]
    assert [v.name for v in VEHICLE.outputs] == ["tau_l", "yaw_rate", "a_y", "beta", "delta"]
    assert VEHICLE["yaw_rate"].depends_on == ()
    assert SPECS["vehicle"] is VEHICLE


@pytest.mark.parametrize("v, params", [
    (16.6667, {}),
    (5.0, {}),
    (30.0, {}),
    (22.0, {"m": 1800.0, "I_z": 3100.0, "a": 1.3, "b": 1.5, "C_f": 70000.0, "C_r": 120000.0, "i_s": 14.0}),
])
def test_vehicle_steady_state_yaw_gain_is_the_closed_form(v, params):
    vehicle = VehicleCore(v_car=v, theta_2=0.3, **params)
    vehicle.initialize()
    for i in range(20000):  # 20 s: far past the yaw mode's transient
        vehicle.step(i * 1e-3, 1e-3)
    assert vehicle.yaw_rate / 0.3 == pytest.approx(_closed_form_yaw_gain(v, **params), rel=1e-9)
    # in steady state the lateral acceleration is v*r
    assert vehicle.a_y == pytest.approx(v * vehicle.yaw_rate, rel=1e-9)


def test_vehicle_load_at_60_kmh_is_about_9_Nm_per_rad_of_column_angle():
    vehicle = VehicleCore(v_car=60 / 3.6, theta_2=0.2)
    vehicle.initialize()
    for i in range(10000):
        vehicle.step(i * 1e-3, 1e-3)
    assert vehicle.tau_l / 0.2 == pytest.approx(9.0, abs=0.3)


def test_vehicle_rk4_follows_the_exact_linear_response():
    v, th2 = 20.0, 0.25
    vehicle = VehicleCore(v_car=v, theta_2=th2)
    vehicle.initialize()
    m, iz, a, b, cf, cr, i_s = 1300.0, 2000.0, 1.05, 1.60, 90000.0, 110000.0, 16.0
    # x = (v_y, r): x' = A x + B delta
    A = np.array([[-(cf + cr) / (m * v), (b * cr - a * cf) / (m * v) - v],
                  [(b * cr - a * cf) / (iz * v), -(a * a * cf + b * b * cr) / (iz * v)]])
    B = np.array([cf / m, a * cf / iz])
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2] = A, B
    for i in range(1, 6):
        vehicle.step((i - 1) * 0.1, 0.1)  # 100 sub-steps of 1e-3 s each
        exact = expm(M * 0.1 * i) @ np.array([0.0, 0.0, th2 / i_s])
        assert vehicle._v_y == pytest.approx(exact[0], rel=1e-7, abs=1e-12)
        assert vehicle.yaw_rate == pytest.approx(exact[1], rel=1e-7, abs=1e-12)


def test_vehicle_sub_steps_a_long_step_into_steps_of_h_max():
    coarse, fine = VehicleCore(v_car=15.0, theta_2=0.1), VehicleCore(v_car=15.0, theta_2=0.1)
    coarse.initialize()
    fine.initialize()
    for i in range(20):
        coarse.theta_2 = fine.theta_2 = 0.1 * math.sin(0.7 * i)
        coarse.step(i * 1e-2, 1e-2)
        for j in range(10):
            fine.step(i * 1e-2 + j * 1e-3, 1e-3)
        assert coarse.get_state() == fine.get_state()


def test_vehicle_outputs_after_a_step_use_the_held_column_angle():
    vehicle = VehicleCore(v_car=16.0, theta_2=0.4)
    vehicle.initialize()
    assert vehicle.delta == 0.4 / 16.0
    assert vehicle.tau_l == pytest.approx(0.04 * 90000.0 * 0.4 / 16.0 / 16.0)
    vehicle.step(0.0, 1e-3)
    alpha_f = vehicle.delta - (vehicle._v_y + 1.05 * vehicle.yaw_rate) / 16.0
    assert vehicle.tau_l == pytest.approx(0.04 * 90000.0 * alpha_f / 16.0, rel=1e-12)
    assert vehicle.beta == math.atan(vehicle._v_y / 16.0)


def test_vehicle_refuses_a_speed_below_1_m_s_at_initialisation_and_at_a_step():
    with pytest.raises(ParameterError, match=r"v_car = 0.5 m/s is below 1 m/s.*use the tire load"):
        VehicleCore(v_car=0.5).initialize()
    with pytest.raises(ParameterError, match=r"v_car = -10.0 m/s is below 1 m/s"):
        VehicleCore(v_car=-10.0).initialize()
    vehicle = VehicleCore(v_car=10.0, theta_2=0.1)
    vehicle.initialize()
    vehicle.step(0.0, 1e-3)
    state = vehicle.get_state()
    vehicle.v_car = 0.0
    with pytest.raises(VehicleSpeedError, match=r"v_car = 0.0 m/s is below 1 m/s.*at t = 0.001 s"):
        vehicle.step(1e-3, 1e-3)
    vehicle.v_car = 10.0
    assert vehicle.get_state() == {**state, "v_car": 10.0}  # refused before anything changed


def test_vehicle_state_survives_json_and_continues_identically():
    vehicle = VehicleCore(v_car=12.0, theta_2=0.2)
    vehicle.initialize()
    for i in range(100):
        vehicle.step(i * 1e-3, 1e-3)
    saved = json.loads(json.dumps(vehicle.get_state()))
    for i in range(100, 150):
        vehicle.step(i * 1e-3, 1e-3)
    restored = VehicleCore()
    restored.set_state(saved)
    for i in range(100, 150):
        restored.step(i * 1e-3, 1e-3)
    assert restored.get_state() == vehicle.get_state()
