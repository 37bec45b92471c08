"""Tire and road load torque at the column (paper eqs. 31-32).

Parking, a saturation with hysteresis (the paper's sign typo fixed)::

    if   th2_k - tht_{k-1} >  theta_max:  tht_k = th2_k - theta_max
    elif th2_k - tht_{k-1} < -theta_max:  tht_k = th2_k + theta_max
    else:                                 tht_k = tht_{k-1}
    tau_l_k = K_tire_park * (th2_k - tht_k)

Driving: ``tau_l = K_tire_drive * th2``.

``mode`` picks the law: 1 parking, 2 driving, 0 automatic (parking while
``|v_car| < v_park_max``).  One update ``k`` happens per ``step(t, h)``, from
the inputs set for ``t``; the output then applies over ``[t, t + h]``.  While
driving, the hysteresis state follows the column, so a switch back to parking
starts from zero load.
"""

from .base import Core
from .variables import ComponentSpec, Variable

__all__ = ["TIRE", "TireCore", "MODE_AUTO", "MODE_PARK", "MODE_DRIVE"]

MODE_AUTO = 0
MODE_PARK = 1
MODE_DRIVE = 2

# Physical ranges: far beyond any tire and road (parking loads are tens of
# N.m at the column), but they keep K_tire*theta finite for any angle the
# plant can reach; theta_max > 0 (a zero-width hysteresis is the spring law).
TIRE = ComponentSpec(
    model_name="TireLoad",
    instance_name="tire",
    description=(
        "Tire/road load torque at the steering column: saturation with hysteresis when "
        "parking, a linear spring when driving (Lee, Kim, Kim, IEEE TCST 2017, eqs. 31-32)."
    ),
    variables=(
        Variable("mode", "parameter", MODE_AUTO, "",
                 "Load law: 0 = automatic by speed, 1 = parking (hysteresis), 2 = driving (spring)",
                 type="Integer", min=0, max=2),
        Variable("K_tire_park", "parameter", 100.0, "N.m/rad",
                 "Stiffness of the parking load before it saturates", min=0.0, max=1e7),
        Variable("theta_max", "parameter", 0.5, "rad",
                 "Column-angle width of the parking hysteresis; the load saturates at "
                 "K_tire_park*theta_max", min=1e-9, max=1e4),
        Variable("K_tire_drive", "parameter", 15.0, "N.m/rad",
                 "Stiffness of the driving load (self-aligning torque at the column)", min=0.0, max=1e7),
        Variable("v_park_max", "parameter", 0.5, "m/s",
                 "In automatic mode, speeds below this use the parking law", min=0.0, max=1e3),
        Variable("theta_2", "input", 0.0, "rad", "Column angle"),
        Variable("v_car", "input", 0.0, "m/s", "Vehicle speed"),
        Variable("tau_l", "output", 0.0, "N.m", "Load torque at the column",
                 depends_on=("theta_2", "v_car")),
        Variable("theta_t", "output", 0.0, "rad",
                 "Hysteresis state: the column angle at which the parking load is zero",
                 depends_on=("theta_2", "v_car")),
    ),
)


class TireCore(Core):
    """Time-domain core of :data:`TIRE`; see the module docstring."""

    SPEC = TIRE

    def _setup(self):
        self.theta_t = self.theta_2
        self.tau_l = 0.0
        self._update()

    def _update(self):
        th2 = self.theta_2
        mode = self.mode
        if mode == MODE_PARK or (mode == MODE_AUTO and abs(self.v_car) < self.v_park_max):
            width = self.theta_max
            tht = self.theta_t
            if th2 - tht > width:
                tht = th2 - width
            elif th2 - tht < -width:
                tht = th2 + width
            self.theta_t = tht
            self.tau_l = self.K_tire_park * (th2 - tht)
        else:
            self.theta_t = th2
            self.tau_l = self.K_tire_drive * th2

    def step(self, t, h):
        self._update()
