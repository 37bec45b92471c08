"""The identification's model, eqs. 11-13 (cosim/studies/sysid/model.py).

Expectations are independent of the code under test: the frequency responses
come from a state-space model written here from the plant's equations, and
the true parameters are the ones the data were made with.
"""


import numpy as np
from sysid_helpers import state_space_frf

from cosim.studies import sysid


def test_eqs_11_to_13_match_the_plant_equations():
    freq = np.geomspace(0.5, 40.0, 200)
    params = dict(J1=0.05, C1=0.3, J2=0.13, C2=1.1, K=160.0)
    expected = state_space_frf(freq, **params, K_m=0.9)
    model = sysid.model_frf(freq, **params, K_m=0.9)
    np.testing.assert_allclose(model.mag_theta2_per_iq, expected[0], rtol=1e-10)
    np.testing.assert_allclose(model.mag_tau_s_per_iq, expected[1], rtol=1e-10)
    np.testing.assert_allclose(model.mag_theta2_per_tau_s, expected[2], rtol=1e-10)
