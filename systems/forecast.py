"""Compiled forecasts of the learner in closed loop, and how close they come to the limits.

A forecast rolls the learner's mean policy (``systems.learning.mean_network``) forward through
a plant model (any ``DynamicsModel`` with compiled dynamics, at the parameters the expert plans
with) by explicit Euler steps of the control period, the integration the cart-pole plant itself
uses. ``forecast_risk`` scores the forecast against the task's limits, widened by a tube: at
step ``j`` every coordinate ``i`` may be off by ``min(j, tube_steps) * radius[i]`` (the
one-step residual's quantile ``radius``, accumulated while the model is still wrong), so 1
means "the tube touches a limit".

A ``StateLimit`` bounds ``|x_i|`` (angles wrapped); with a velocity coordinate and a
deceleration it bounds the stopping point instead, ``|x_i| + v_out^2 / (2 a)`` while the
coordinate moves outward at ``v_out``: the position the expert could still stop at (the
cart-pole's rail). Path limits hold at every forecast step, terminal limits (the task's
success test) at every step from the last moment the expert could still reach them by the
episode's end: a forecast that has not reached them by then is one the expert must take over
from while it still can.
"""

import dataclasses
import math

import numba
import numpy as np

from systems.learning.mean_network import MeanNetwork
from systems.validation import check_positive


@dataclasses.dataclass
class StateLimit:
    """``|x[index]|`` (or its stopping point) at most ``limit``.

    Attributes:
        index: The state coordinate.
        limit: Its bound (the coordinate's unit).
        angle: Wrap it to ``[-pi, pi)`` first.
        velocity_index: Its rate's coordinate (``-1``: none): with ``deceleration`` the bound
            holds for the point the coordinate can stop at.
        deceleration: The braking the expert can apply to it (its unit per s^2).
    """

    index: int = 0
    limit: float = 1.0
    angle: bool = False
    velocity_index: int = -1
    deceleration: float = math.inf

    def validate(self, owner: str, num_states: int) -> None:
        """Raises ValueError naming the bad field."""
        if not 0 <= self.index < num_states:
            raise ValueError(f"{owner}.index must lie in [0, {num_states}), got {self.index}")
        if not -1 <= self.velocity_index < num_states:
            raise ValueError(
                f"{owner}.velocity_index must be -1 or lie in [0, {num_states}), got "
                f"{self.velocity_index}"
            )
        check_positive(owner, limit=self.limit)
        if math.isnan(self.deceleration) or self.deceleration <= 0:
            raise ValueError(
                f"{owner}.deceleration must be > 0 (inf: none), got {self.deceleration}"
            )


def limit_arrays(limits: list[StateLimit]) -> tuple[np.ndarray, ...]:
    """``(index, limit, angle, velocity_index, deceleration)`` arrays for the kernels."""
    return (
        np.array([c.index for c in limits], dtype=np.int64),
        np.array([c.limit for c in limits], dtype=float),
        np.array([c.angle for c in limits], dtype=np.bool_),
        np.array([c.velocity_index for c in limits], dtype=np.int64),
        np.array([c.deceleration for c in limits], dtype=float),
    )


@numba.njit(cache=True, fastmath=True)
def _dense(weights, biases, w_at, b_at, rows, cols, current, out):
    """``out[:rows] = W current[:cols] + b`` for the layer at ``w_at``/``b_at`` (fastmath: the
    sums vectorise, in an order fixed by the compiled code)."""
    for r in range(rows):
        row = weights[w_at + r * cols : w_at + (r + 1) * cols]
        total = 0.0
        for c in range(cols):
            total += row[c] * current[c]
        out[r] = total + biases[b_at + r]


@numba.njit(cache=True)
def mean_control(
    observation, weights, biases, widths, input_mean, input_std, output_mean, output_std, act
):
    """``MeanNetwork``'s pass, compiled: the mean control ``(controls,)`` of ``observation``."""
    layers = widths.size - 1
    largest = 0
    for index in range(widths.size):
        largest = max(largest, widths[index])
    current = np.empty(largest)
    following = np.empty(largest)
    for i in range(widths[0]):
        current[i] = (observation[i] - input_mean[i]) / input_std[i]
    w_at, b_at = 0, 0
    for index in range(layers):
        rows, cols = widths[index + 1], widths[index]
        _dense(weights, biases, w_at, b_at, rows, cols, current, following)
        if index < layers - 1:
            for r in range(rows):
                value = following[r]
                following[r] = max(value, 0.0) if act == 0 else np.tanh(value)
        w_at += rows * cols
        b_at += rows
        current, following = following, current
    controls = widths[layers] // 2
    out = np.empty(controls)
    for i in range(controls):
        out[i] = current[i] * output_std[i] + output_mean[i]
    return out


@numba.njit(cache=True)
def _features(state, angles, out):
    """``systems.observation.angle_features`` of one state, into ``out``."""
    at = 0
    for i in range(state.size):
        if angles[i]:
            out[at] = math.sin(state[i])
            out[at + 1] = math.cos(state[i])
            at += 2
        else:
            out[at] = state[i]
            at += 1


@numba.njit(cache=True)
def forecast_states(dynamics, parameters, time_step, x0, steps, angles, bound, network):
    """The learner's closed loop from ``x0`` for ``steps`` control periods: ``(steps + 1, n)``
    states (nan from the first non-finite one on). ``network`` is ``MeanNetwork``'s arrays
    ``(weights, biases, widths, input_mean, input_std, output_mean, output_std, activation)``;
    each control is clipped to ``[-bound, bound]``."""
    weights, biases, widths, in_mean, in_std, out_mean, out_std, act = network
    n = x0.size
    states = np.full((steps + 1, n), math.nan)
    states[0] = x0
    features = np.empty(widths[0])
    xdot = np.empty(n)
    for k in range(steps):
        _features(states[k], angles, features)
        control = mean_control(
            features, weights, biases, widths, in_mean, in_std, out_mean, out_std, act
        )
        for i in range(control.size):
            control[i] = min(max(control[i], -bound), bound)
        dynamics(states[k], control, parameters, xdot)
        finite = True
        for i in range(n):
            states[k + 1, i] = states[k, i] + time_step * xdot[i]
            finite = finite and math.isfinite(states[k + 1, i])
        if not finite:
            states[k + 1] = math.nan
            break
    return states


@numba.njit(cache=True)
def _limit_use(state, j, radius, index, limit, angle, velocity, deceleration):
    """The largest ``(|x_i| + tube + stopping distance) / limit`` over the limits, the tube
    ``j * radius`` wide."""
    worst = 0.0
    for c in range(index.size):
        i = index[c]
        value = state[i]
        if angle[c]:
            value = (value + math.pi) % (2.0 * math.pi) - math.pi
        reach = abs(value) + j * radius[i]
        v = velocity[c]
        if v >= 0:
            outward = state[v] if value >= 0 else -state[v]
            outward += j * radius[v]
            if outward > 0:
                reach += outward * outward / (2.0 * deceleration[c])
        use = reach / limit[c]
        if not math.isfinite(use):
            return math.inf
        worst = max(worst, use)
    return worst


@numba.njit(cache=True)
def forecast_risk(states, radius, path, terminal, terminal_from, last, tube_steps):
    """How close the tube round ``states`` comes to the limits (1: it touches one).

    Args:
        states: ``forecast_states``'s output.
        radius: The tube's growth per step, per state coordinate.
        tube_steps: The tube grows over the first this many steps and then holds.
        path: ``limit_arrays`` of the limits at every step.
        terminal: ``limit_arrays`` of the limits from step ``terminal_from`` on.
        terminal_from: The first step the terminal limits hold at (beyond ``last``: none).
        last: The last step that counts (the episode's end, or the forecast's).
    """
    worst = 0.0
    p_index, p_limit, p_angle, p_velocity, p_decel = path
    t_index, t_limit, t_angle, t_velocity, t_decel = terminal
    for j in range(min(last, states.shape[0] - 1) + 1):
        k = min(j, tube_steps)
        use = _limit_use(states[j], k, radius, p_index, p_limit, p_angle, p_velocity, p_decel)
        worst = max(worst, use)
        if j >= terminal_from:
            use = _limit_use(states[j], k, radius, t_index, t_limit, t_angle, t_velocity, t_decel)
            worst = max(worst, use)
    return worst


def network_arrays(network: MeanNetwork) -> tuple:
    """``forecast_states``'s ``network`` argument."""
    return (
        network.weights,
        network.biases,
        network.widths,
        network.input_mean,
        network.input_std,
        network.output_mean,
        network.output_std,
        network.activation,
    )
