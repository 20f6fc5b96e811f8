"""The driving expert's cost: stay on the centreline, head along it, hold the speed, avoid the
obstacles, steer gently. A Gauss-Newton cost of residuals, with closed-form Jacobians.

Per knot, with the track's geometry (``systems.world.track``: ``lateral``, the heading error
``e``), the residuals are

- ``sqrt(w_lateral) * lateral``,
- ``sqrt(w_heading) * (sin e, 1 - cos e)`` (an angle's ``w (1 - cos e)``, smooth everywhere),
- ``sqrt(w_speed) * (vx - target_speed)`` and ``sqrt(w_sideslip) * vy``,
- ``sqrt(w_steering) * steering`` and ``sqrt(w_throttle) * (throttle - cruise_throttle)``,
- per obstacle ``sqrt(w_obstacle) * exp(-d^2 / (4 sigma^2))`` (``d``: the distance from the
  car to its centre, so the squared residual is ``w exp(-d^2 / (2 sigma^2))``),
- between knots, the steering rate ``sqrt(w_steering_rate) * (u_t - u_{t-1}) / dt`` (the first
  knot's against the control applied last, which the MPC hands over with
  ``set_previous_control``),

and the running cost is half their squared sum per second; the terminal cost takes the state
residuals with ``terminal_scale`` times the weights. The solver gets the gradient ``J' r`` and
the Gauss-Newton Hessian ``J' J`` (positive semi-definite), the residuals' Jacobian ``J``
written out (a test checks it against central differences). The steering rate couples
neighbouring knots; DDP's per-knot expansion takes its exact gradient and the diagonal of its
Hessian (the coupling is left out, and the line search on the exact total keeps every step a
descent).
"""

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from systems.validation import check_between, check_non_negative, check_positive
from systems.world.track import OvalTrack
from systems.world.track_scene import OBSTACLE_SHAPE

MIN_RADIUS = 1e-6
"""The distance from the track's centre segment is floored here (no direction on it)."""


@dataclasses.dataclass
class TrackCostConfig:
    """Weights of the driving cost (see the module docstring).

    Attributes:
        target_speed: The speed to hold (m/s).
        cruise_throttle: The throttle the throttle weight pulls towards.
        lateral: Weight on the lateral distance (1/m^2).
        heading: Weight on the heading error's ``1 - cos e``.
        speed: Weight on the speed error (s^2/m^2).
        sideslip: Weight on the lateral velocity.
        steering: Weight on the steering command.
        throttle: Weight on the throttle's distance from ``cruise_throttle``.
        obstacle: Weight of each obstacle's bump.
        obstacle_radius: ``sigma`` of the bump (m): the car keeps about 2 sigma away.
        steering_rate: Weight on the steering command's rate (s^2).
        terminal_scale: The terminal cost's weights over the running ones (per second).
    """

    target_speed: float = 5.0  # the paper's 5 m/s
    cruise_throttle: float = 0.11  # rolling resistance and drag at 5 m/s over the drive force
    lateral: float = 2.0  # 1 m off costs as much as 2 m/s of speed error
    heading: float = 4.0
    # Slowing down must cost more than going round an obstacle: with 0.5 a 1.5 s plan kept
    # the obstacle out of its horizon by braking, tick after tick, and stopped before it.
    speed: float = 5.0
    sideslip: float = 0.1
    steering: float = 0.5  # keeps the plan's steering smooth and small
    throttle: float = 0.2
    obstacle: float = 200.0  # 100x the lateral weight at the obstacle's centre
    obstacle_radius: float = 0.4  # the bump is 0.08 of its peak 0.9 m from the centre
    steering_rate: float = 0.01  # a full-lock swing in 0.2 s costs as much as 1 m off the line
    terminal_scale: float = 2.0

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        owner = "TrackCostConfig"
        check_between(owner, -1.0, 1.0, cruise_throttle=self.cruise_throttle)
        check_positive(owner, target_speed=self.target_speed, obstacle_radius=self.obstacle_radius)
        weights = {
            name: getattr(self, name)
            for name in (
                "lateral",
                "heading",
                "speed",
                "sideslip",
                "steering",
                "throttle",
                "obstacle",
                "steering_rate",
                "terminal_scale",
            )
        }
        check_non_negative(owner, **weights)


class TrackCost:
    """The driving cost for states ``[x, y, yaw, vx, vy, yaw_rate]`` and controls
    ``[steering, throttle]`` (the interface of ``systems.control.cost.AngleAwareQuadraticCost``).

    Args:
        track: The track's geometry.
        config: The weights.
        obstacles: Obstacle centres ``(k, 2)`` in the world (m) the expert is given.
        time_step: The knots' spacing (s), for the steering rate.
        told_obstacles: Obstacles the expert may be told of while it drives: the cost then
            has ``cost_parameter_size = 4 * told_obstacles`` and ``set_cost_parameters``
            takes ``[x, y, radius, visible]`` per obstacle (``TrackObstacle``'s
            ``obstacle`` output). A visible one gets a bump widened by half its radius
            beyond the parked cone's (``OBSTACLE_SHAPE``) the weights were tuned on.
    """

    num_states = 6
    num_controls = 2

    def __init__(
        self,
        track: OvalTrack,
        config: TrackCostConfig | None = None,
        obstacles: Sequence[Sequence[float]] = (),
        time_step: float = 0.02,
        told_obstacles: int = 0,
    ) -> None:
        check_positive("TrackCost", time_step=time_step)
        if int(told_obstacles) != told_obstacles or told_obstacles < 0:
            raise ValueError(
                f"TrackCost.told_obstacles must be an integer >= 0, got {told_obstacles}"
            )
        self.cost_parameter_size = 4 * int(told_obstacles)
        self.time_step = float(time_step)
        self.previous_control: np.ndarray | None = None
        self.track = track
        self.config = TrackCostConfig() if config is None else config
        self.config.validate()
        self.obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 2)
        if not np.all(np.isfinite(self.obstacles)):
            raise ValueError("TrackCost.obstacles must be finite (k, 2) positions")
        self.told = np.zeros((0, 3))  # the visible told obstacles' [x, y, sigma]
        self._given = np.column_stack(
            [self.obstacles, np.full(len(self.obstacles), self.config.obstacle_radius)]
        )
        self._bumps = self._given  # every priced obstacle: the given, then the told
        c = self.config
        self._state_roots = np.sqrt([c.lateral, c.heading, c.heading, c.speed, c.sideslip])
        self._control_roots = np.sqrt([c.steering, c.throttle])

    # -- residuals ------------------------------------------------------------------------

    def _geometry(self, states: np.ndarray):
        half = self.track.half_straight
        x, y = states[..., 0], states[..., 1]
        dx = x - np.clip(x, -half, half)
        radius = np.maximum(np.sqrt(dx * dx + y * y), MIN_RADIUS)
        ux, uy = dx / radius, y / radius
        on_arc = np.abs(x) > half
        return x, y, radius, ux, uy, on_arc

    def state_residuals(self, states: np.ndarray, scale: float = 1.0):
        """``(residuals (..., 5 + k), jacobian (..., 5 + k, 6))`` of the state terms."""
        states = np.asarray(states, dtype=float)
        x, y, radius, ux, uy, on_arc = self._geometry(states)
        yaw, vx, vy = states[..., 2], states[..., 3], states[..., 4]
        sin_yaw, cos_yaw = np.sin(yaw), np.cos(yaw)
        sin_e = sin_yaw * -uy - cos_yaw * ux  # cos h = -u_y, sin h = u_x
        cos_e = cos_yaw * -uy + sin_yaw * ux
        roots = self._state_roots * np.sqrt(scale)
        values = [radius - self.track.radius, sin_e, 1.0 - cos_e, vx - self.config.target_speed, vy]
        bumps = self._bumps
        count = len(values) + len(bumps)
        residuals = np.zeros((*states.shape[:-1], count))
        jacobian = np.zeros((*states.shape[:-1], count, 6))
        for index, value in enumerate(values):
            residuals[..., index] = roots[index] * value
        # grad h = (-u_y, u_x) / r on the arcs, 0 on the straights
        grad_hx = np.where(on_arc, -uy / radius, 0.0)
        grad_hy = np.where(on_arc, ux / radius, 0.0)
        jacobian[..., 0, 0], jacobian[..., 0, 1] = roots[0] * ux, roots[0] * uy
        jacobian[..., 1, 0], jacobian[..., 1, 1] = (
            -roots[1] * cos_e * grad_hx,
            -roots[1] * cos_e * grad_hy,
        )
        jacobian[..., 1, 2] = roots[1] * cos_e
        jacobian[..., 2, 0], jacobian[..., 2, 1] = (
            -roots[2] * sin_e * grad_hx,
            -roots[2] * sin_e * grad_hy,
        )
        jacobian[..., 2, 2] = roots[2] * sin_e
        jacobian[..., 3, 3] = roots[3]
        jacobian[..., 4, 4] = roots[4]
        root = np.sqrt(self.config.obstacle * scale)
        for k, (ox, oy, sigma) in enumerate(bumps):
            ex, ey = x - ox, y - oy
            bump = root * np.exp(-(ex * ex + ey * ey) / (4.0 * sigma * sigma))
            residuals[..., 5 + k] = bump
            jacobian[..., 5 + k, 0] = -bump * ex / (2.0 * sigma * sigma)
            jacobian[..., 5 + k, 1] = -bump * ey / (2.0 * sigma * sigma)
        return residuals, jacobian

    def set_cost_parameters(self, vector: np.ndarray) -> None:
        """The told obstacles, ``[x, y, radius, visible]`` each (``told_obstacles`` of them)."""
        rows = np.asarray(vector, dtype=float).reshape(-1, 4)
        if len(rows) * 4 != self.cost_parameter_size:
            raise ValueError(
                f"TrackCost.set_cost_parameters: expected {self.cost_parameter_size} values "
                f"([x, y, radius, visible] per told obstacle), got {rows.size}"
            )
        seen = rows[rows[:, 3] > 0.5]
        sigma = self.config.obstacle_radius + 0.5 * (seen[:, 2] - OBSTACLE_SHAPE[0])
        self.told = np.column_stack([seen[:, :2], sigma])
        self._bumps = np.concatenate([self._given, self.told])

    def control_residuals(self, controls: np.ndarray) -> np.ndarray:
        """``(..., 2)``: the steering and the throttle's distance from cruise, weighted."""
        controls = np.asarray(controls, dtype=float)
        offset = np.array([0.0, self.config.cruise_throttle])
        return (controls - offset) * self._control_roots

    def set_previous_control(self, control: np.ndarray) -> None:
        """The control applied last: the first knot's steering rate is against it."""
        self.previous_control = np.array(control, dtype=float).reshape(self.num_controls)

    def _steering_steps(self, controls: np.ndarray) -> np.ndarray:
        """``(N,)``: each knot's steering change from the knot before (the first knot's from
        ``previous_control``, zero without one)."""
        steering = controls[:, 0]
        before = steering[0] if self.previous_control is None else self.previous_control[0]
        return np.diff(steering, prepend=before)

    def rate_cost(self, controls: np.ndarray) -> float:
        """``sum_t dt * w / 2 * ((u_t - u_{t-1}) / dt)^2`` of a plan's steering ``(N, 2)``."""
        steps = self._steering_steps(np.asarray(controls, dtype=float))
        return 0.5 * self.config.steering_rate * float(np.sum(steps * steps)) / self.time_step

    def _rate_derivatives(self, controls: np.ndarray):
        """Per knot (per second, as the running terms): the rate cost's gradient in the
        steering and its Hessian's diagonal."""
        steps = self._steering_steps(controls)
        scale = self.config.steering_rate / self.time_step**2
        gradient = scale * (steps - np.append(steps[1:], 0.0))
        curvature = np.full(len(steps), 2.0 * scale)
        curvature[-1] = scale
        if self.previous_control is None:
            curvature[0] = scale
        return gradient, curvature

    # -- the cost interface ---------------------------------------------------------------

    def running(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """``l`` per knot for ``states`` ``(..., 6)`` and ``controls`` ``(..., 2)``."""
        residuals, _ = self.state_residuals(states)
        control = self.control_residuals(controls)
        return 0.5 * (np.sum(residuals * residuals, axis=-1) + np.sum(control * control, axis=-1))

    def terminal(self, state: np.ndarray) -> np.ndarray:
        """``phi_T`` for ``state`` ``(..., 6)``."""
        residuals, _ = self.state_residuals(state, self.config.terminal_scale)
        return 0.5 * np.sum(residuals * residuals, axis=-1)

    def running_derivatives(self, states: np.ndarray, controls: np.ndarray):
        """``l_x (N, 6)``, ``l_u (N, 2)``, Gauss-Newton ``l_xx (N, 6, 6)``, ``l_uu (N, 2, 2)``."""
        residuals, jacobian = self.state_residuals(states)
        lx = np.einsum("nr,nri->ni", residuals, jacobian)
        lxx = np.einsum("nri,nrj->nij", jacobian, jacobian)
        lu = self.control_residuals(controls) * self._control_roots
        luu = np.repeat(np.diag(self._control_roots**2)[None], len(states), axis=0)
        if self.config.steering_rate > 0.0:
            gradient, curvature = self._rate_derivatives(np.asarray(controls, dtype=float))
            lu[:, 0] += gradient
            luu[:, 0, 0] += curvature
        return lx, lu, lxx, luu

    def terminal_derivatives(self, state: np.ndarray):
        """``phi_x (6,)`` and Gauss-Newton ``phi_xx (6, 6)``."""
        residuals, jacobian = self.state_residuals(state, self.config.terminal_scale)
        return jacobian.T @ residuals, jacobian.T @ jacobian

    def total(self, states: np.ndarray, controls: np.ndarray, time_step: float) -> np.ndarray:
        """``sum_t dt l(x_t, u_t) + phi_T(x_N)`` with the steering rate's terms; ``states``
        ``(N + 1, 6)``, ``controls`` ``(N, 2)``, ``time_step`` the knots' spacing."""
        if not math.isclose(time_step, self.time_step):
            raise ValueError(
                f"TrackCost.total: time_step {time_step} differs from the cost's {self.time_step}"
            )
        knots = time_step * self.running(states[:-1], controls).sum(axis=0)
        return knots + self.terminal(states[-1]) + self.rate_cost(controls)


__all__ = ["TrackCost", "TrackCostConfig"]
