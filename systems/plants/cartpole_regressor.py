"""The cart-pole's dynamics as a regressor linear in four base parameters.

Gym's cart-pole (``systems.plants.cartpole``: a uniform pole of half-length ``l`` and mass
``m`` on a cart of mass ``M``, ``theta = 0`` upright) has the manipulator equations

* cart: ``(M + m) xdd + m l (cos(theta) thetadd - thetad^2 sin(theta)) = F``;
* pole, about its pivot: ``m l cos(theta) xdd + (4/3) m l^2 thetadd - m g l sin(theta) = 0``,

linear in the base parameters ``b = [M + m, m l, (4/3) m l^2, m g l]``: total mass, the pole's
first moment, its moment of inertia about the pivot and its gravity torque's amplitude. Both
rows together determine ``b`` from a few states that move, and ``b`` determines the physical
parameters: ``l = (3/4) b_3 / b_2``, ``m = b_2 / l``, ``M = b_1 - m``, ``g = b_4 / b_2``.

With Gym's explicit Euler at the control period (the default plant), the forward difference of
the measured states over one tick is exactly ``f(x_k, u_k)``, so the rows hold to rounding at
the earlier tick's state; with a finer integrator they hold to ``O(h)``.
"""

import numpy as np

from systems.plants.cartpole import PARAMETER_NAMES

BASE_NAMES = ("total_mass", "pole_first_moment", "pole_pivot_inertia", "pole_gravity_torque")
"""``[M + m, m l, (4/3) m l^2, m g l]`` in kg, kg m, kg m^2 and N m."""


class CartPoleRegressor:
    """``systems.plants.model.LinearInParameters`` for the cart-pole (see the module)."""

    parameter_names = PARAMETER_NAMES
    base_names = BASE_NAMES
    row_names = ("cart force (N)", "pole torque about the pivot (N m)")

    def regressor(
        self, state: np.ndarray, derivative: np.ndarray, control: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The two rows at ``state = [x, xdot, theta, thetadot]`` with accelerations
        ``derivative[1]`` and ``derivative[3]`` under the force ``control[0]``."""
        theta, theta_dot = state[2], state[3]
        x_acc, theta_acc = derivative[1], derivative[3]
        sin_theta, cos_theta = np.sin(theta), np.cos(theta)
        rows = np.array(
            [
                [x_acc, cos_theta * theta_acc - theta_dot * theta_dot * sin_theta, 0.0, 0.0],
                [0.0, cos_theta * x_acc, theta_acc, -sin_theta],
            ]
        )
        return rows, np.array([float(control[0]), 0.0])

    @staticmethod
    def base_parameters(parameters: np.ndarray) -> np.ndarray:
        """``b`` of ``[cart_mass, pole_mass, pole_half_length, gravity]``."""
        cart_mass, pole_mass, half_length, gravity = np.asarray(parameters, dtype=float)
        first_moment = pole_mass * half_length
        return np.array(
            [
                cart_mass + pole_mass,
                first_moment,
                4.0 / 3.0 * first_moment * half_length,
                first_moment * gravity,
            ]
        )

    @staticmethod
    def physical_parameters(base: np.ndarray) -> np.ndarray:
        """``[cart_mass, pole_mass, pole_half_length, gravity]`` of ``b``."""
        total_mass, first_moment, pivot_inertia, gravity_torque = np.asarray(base, dtype=float)
        half_length = 0.75 * pivot_inertia / first_moment
        pole_mass = first_moment / half_length
        return np.array(
            [total_mass - pole_mass, pole_mass, half_length, gravity_torque / first_moment]
        )


__all__ = ["BASE_NAMES", "CartPoleRegressor"]
