"""Receding-horizon DDP (MPC-DDP) as a Drake LeafSystem: the paper's expert controller.

``DdpMpcController`` reads the full ``state``, and on a periodic discrete update (50 Hz by
default, inside the paper's 40-60 Hz band) iterates its DDP from the measured state until it
converges (within an iteration budget), warm-started with the previous plan shifted by one tick,
and holds the plan's first control on its ``control`` output until the next tick. When the
model's parameters changed since the plan was made, or the plan's cost kept rising over several
ticks, the tick re-solves from candidate guesses (the shifted plan, no force, the cold-start
guess and its mirror image) and keeps the cheapest. Every decision depends only on the state and
the history in the context (the budgets count iterations; the optional wall-clock cap is counted
when hit). The output is a discrete state (``DeclareStateOutputPort``), so the controller has no
direct feedthrough and closes a loop with the plant without an algebraic loop.

Timing semantics: the update at ``t_k`` reads ``x(t_k)``; the new control is in force on
``[t_k, t_k+1)`` (Drake applies discrete updates before integrating), which is exactly the
zero-order hold the DDP model's explicit Euler step assumes.

The internal model is any ``systems.plants.model.DynamicsModel`` (e.g. ``CartPoleModel``): its
sizes set the ports, the plan and the cost's weights; its physical parameters are a numeric
parameter of this system's context, so a script can set them to the true plant's (or leave them
nominal when the plant is disturbed, as in the paper's experiments).

An optional ``enable`` input lets the uncertainty switch keep the expert idle while the learner
drives (the paper's point: the expert's compute is saved); at hand-over it solves from the
current state, from every fresh guess, and keeps the cheapest plan: a single swing-up guess
taken over at the upright equilibrium of a changed plant (a 0.1 kg cart) converged to a plan
that turns the pole a full circle.

Discrete state (all in the context, so cloned contexts and parallel rollouts are independent):
``control`` (m), ``plan`` (N m controls of the last plan), ``solver`` (``[mu, has_plan, plan
cost, rising ticks]``; ``has_plan`` is 1 with a plan, 0 before the first tick and -1 once the plan
went stale while idle), ``planned`` (the model parameters the plan was made with).
Wall-clock solve statistics are diagnostics, not state: they accumulate on the system
(``solve_statistics()``).
"""

import dataclasses
import logging
import math
import time

import numpy as np
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem, NumericParameterIndex

from systems.control.cost import AngleAwareQuadraticCost
from systems.control.ddp import DdpOptions, DdpSolver
from systems.control.discretization import EulerDiscretization
from systems.control.solve_statistics import SolveStatistics
from systems.control.symbolic_jacobians import compile_jacobians
from systems.plants.model import DynamicsModel
from systems.validation import check_non_negative, check_positive

_LOG = logging.getLogger(__name__)


STATE_MAGNITUDE_LIMIT = 1e9
"""A state entry beyond this magnitude (or non-finite) is a sensor fault: the expert holds."""


@dataclasses.dataclass
class MpcConfig:
    """Settings of the MPC-DDP expert. Defaults swing up and hold Gym's cart-pole at 50 Hz.

    Attributes:
        period: Control period in s (also the DDP step ``dt``).
        horizon: DDP horizon ``N`` in control steps.
        max_iterations_per_tick: Iteration budget of a warm tick: it iterates from the shifted
            plan until the DDP converges (``ddp.tolerance``) or this many iterations ran.
        cold_start_iterations: Iteration budget of each fresh guess (no force, the
            ``initial_guess`` sine and its mirror image) in a solve without a plan (the first
            tick, and the first after the ``enable`` input turns on); the cheapest is kept.
        tick_time_cap: Safety cap on one tick's wall time (s): no iteration starts after it.
            The iteration budgets make every decision deterministic; a tick that reaches the
            cap is counted (``SolveStatistics.time_cap_hits``), since its decision then
            depends on the machine's speed.
        restart_on_model_change: When the model's parameters differ from those the plan was
            made with, the tick re-solves from candidate guesses (below) and keeps the best.
        model_change_tolerance: The relative change of a parameter that counts as a model
            change (0: any; an identifier's estimate moves a little every tick).
        restart_on_stall: When the plan's cost rose over ``stall_ticks`` consecutive ticks
            (each by more than ``stall_rise`` of it), the next tick re-solves from the
            candidates.
        stall_ticks: Consecutive rising ticks that count as a stalled plan.
        stall_rise: Relative cost rise a tick must exceed to count as rising.
        restart_iterations: Iteration budget of each restart candidate (the shifted plan and
            ``restart_guesses``).
        initial_guess_amplitude: Amplitude (N) of the sinusoidal cold-start guess; an all-zero
            guess is a stationary point of DDP at the hanging state.
        initial_guess_cycles: Sine cycles of the cold-start guess over the horizon.
        catch_guess_ticks: With ``k > 0``, a hand-over's and a restart's fresh guesses also
            hold ``+force_limit`` and ``-force_limit`` on every control for the first ``k``
            ticks, then no force: from a pole leaning and turning near upright (a hand-over
            while the learner balances) every one of the other guesses can converge to a plan
            that turns the pole a full circle, where a push the right way converges to
            catching it. The first tick of a run (from the task's start, at rest) keeps the
            three cold-start guesses (0: no such guesses anywhere).
        state_weights: Running cost weights, one per state coordinate (angles as
            ``1 - cos``); the defaults are the cart-pole's ``[x, xdot, theta, thetadot]``.
        control_weight: Running cost weight on each control.
        terminal_weights: Terminal cost weights, one per state coordinate.
        force_limit: Bound on each planned control (the plant's actuator limit).
        target_state: The state the cost pulls towards (``None``: zeros, the cart-pole's
            upright).
        state_limits: Soft bounds on ``|x_i|`` (``inf``: none; ``None``: none at all), one per
            state coordinate (``AngleAwareQuadraticCost``).
        limit_weight: Weight of the soft bounds' quadratic excess.
    """

    period: float = 0.02  # 50 Hz: the paper's 40-60 Hz band, and Gym's tau
    # 1 s look-ahead: plans the swing-up within a few ticks and, unlike 2 s, never prefers
    # "one more turn" local minima when the plant differs from the Euler model (20/20 hanging
    # starts under both Euler and RK3 integration; N = 100 needs the Gym-exact Euler plant).
    horizon: int = 50
    # Effort follows need: most warm ticks converge in 1-4 iterations, a tick after the plant
    # changed needs more (one fixed iteration per tick failed 14/200 episodes at 0.2 kg).
    max_iterations_per_tick: int = 10
    cold_start_iterations: int = 30  # the first plan starts from a blind guess
    # No cap by default: the iteration budgets bound a tick, and a cap that binds makes the
    # decisions depend on the machine's load (a loaded 2-core run hit even 0.1 s). A real-time
    # deployment sets it to the period.
    tick_time_cap: float = math.inf
    restart_on_model_change: bool = True  # the shifted plan was made for the old dynamics
    model_change_tolerance: float = 0.0
    restart_on_stall: bool = True  # a plan whose cost keeps rising is in a bad local minimum
    stall_ticks: int = 5  # 0.1 s of rising cost at 50 Hz
    stall_rise: float = 0.01  # 1%: ignores the rounding-level wobble of a converged plan
    restart_iterations: int = 10  # three candidates of 10 fit a tick with room to spare
    initial_guess_amplitude: float = 1.0  # breaks the hanging-state symmetry
    initial_guess_cycles: float = 2.0  # a slow pump at the pendulum's natural frequency
    catch_guess_ticks: int = 0
    state_weights: list[float] = dataclasses.field(
        default_factory=lambda: [0.1, 0.1, 1.0, 0.1]
    )  # [x, xdot, theta, thetadot]: mostly the angle, a little cart position
    control_weight: float = 0.01  # force is cheap: the box bounds it, not the cost
    terminal_weights: list[float] = dataclasses.field(
        default_factory=lambda: [10.0, 1.0, 100.0, 1.0]
    )  # end upright and centred
    force_limit: float = 10.0  # Gym force_mag
    target_state: list[float] | None = None  # zeros: the cart-pole upright and centred
    # The cart keeps off the rail's ends (|x| < 2.4): a 1 s plan does not see them otherwise,
    # and full force on a light cart covered the last metre within the horizon.
    state_limits: list[float] | None = dataclasses.field(
        default_factory=lambda: [1.5, math.inf, math.inf, math.inf]
    )
    limit_weight: float = 100.0  # at the rail's end, 40/s: more than the pole fallen (2/s)
    ddp: DdpOptions = dataclasses.field(default_factory=DdpOptions)

    def validate(self, num_states: int = 4) -> None:
        """Raises ValueError naming the first out-of-range field (weights sized ``num_states``)."""
        if not (math.isfinite(self.period) and self.period > 0):
            raise ValueError(f"MpcConfig.period must be finite and > 0, got {self.period}")
        if int(self.horizon) != self.horizon or self.horizon < 2:
            raise ValueError(f"MpcConfig.horizon must be an integer >= 2, got {self.horizon}")
        for name in (
            "max_iterations_per_tick",
            "cold_start_iterations",
            "stall_ticks",
            "restart_iterations",
        ):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ValueError(f"MpcConfig.{name} must be an integer >= 1, got {value}")
        catch = self.catch_guess_ticks
        if int(catch) != catch or not 0 <= catch <= self.horizon:
            raise ValueError(
                f"MpcConfig.catch_guess_ticks must be an integer in [0, horizon], got {catch}"
            )
        if not self.tick_time_cap > 0:  # inf is allowed: no cap
            raise ValueError(f"MpcConfig.tick_time_cap must be > 0, got {self.tick_time_cap}")
        if not (math.isfinite(self.model_change_tolerance) and self.model_change_tolerance >= 0):
            raise ValueError(
                "MpcConfig.model_change_tolerance must be finite and >= 0, got "
                f"{self.model_change_tolerance}"
            )
        if not (math.isfinite(self.stall_rise) and self.stall_rise >= 0):
            raise ValueError(f"MpcConfig.stall_rise must be finite and >= 0, got {self.stall_rise}")
        if not (math.isfinite(self.force_limit) and self.force_limit > 0):
            raise ValueError(
                f"MpcConfig.force_limit must be finite and > 0, got {self.force_limit}"
            )
        for name in ("state_weights", "terminal_weights"):
            weights = getattr(self, name)
            if len(weights) != num_states or any(
                not (math.isfinite(w) and w >= 0) for w in weights
            ):
                raise ValueError(
                    f"MpcConfig.{name} must be {num_states} finite values >= 0, got {weights}"
                )
        target = self.target_state
        if target is not None and (
            len(target) != num_states or not all(math.isfinite(v) for v in target)
        ):
            raise ValueError(f"MpcConfig.target_state must be {num_states} finite values or null")
        limits = self.state_limits
        if limits is not None and (len(limits) != num_states or not all(v > 0 for v in limits)):
            raise ValueError(
                f"MpcConfig.state_limits must be {num_states} values > 0 (.inf: none) or null,"
                f" got {limits}"
            )
        if not (math.isfinite(self.limit_weight) and self.limit_weight >= 0):
            raise ValueError(
                f"MpcConfig.limit_weight must be finite and >= 0, got {self.limit_weight}"
            )
        if not (math.isfinite(self.control_weight) and self.control_weight > 0):
            raise ValueError("MpcConfig.control_weight must be finite and > 0")
        check_non_negative("MpcConfig", initial_guess_amplitude=self.initial_guess_amplitude)
        check_positive("MpcConfig", initial_guess_cycles=self.initial_guess_cycles)
        self.ddp.validate()

    def make_cost(
        self, angle_indices: tuple[int, ...] = (2,), num_controls: int = 1
    ) -> AngleAwareQuadraticCost:
        """The DDP cost these weights describe (default: the cart-pole's theta is the angle)."""
        return AngleAwareQuadraticCost(
            self.state_weights,
            [self.control_weight] * num_controls,
            self.terminal_weights,
            angle_indices=list(angle_indices),
            target_state=self.target_state,
            state_limits=self.state_limits,
            limit_weight=self.limit_weight,
        )

    def initial_guess(self, num_controls: int = 1) -> np.ndarray:
        """The cold-start control sequence ``(N, m)`` (the same sine on every control)."""
        phase = np.linspace(0.0, 2.0 * np.pi * self.initial_guess_cycles, self.horizon)
        return np.repeat((self.initial_guess_amplitude * np.sin(phase))[:, None], num_controls, 1)

    def cold_start_guesses(self, num_controls: int = 1) -> list[np.ndarray]:
        """The first tick's fresh guesses: no force, the cold-start sine and its mirror."""
        guess = self.initial_guess(num_controls)
        return [np.zeros_like(guess), guess, -guess]

    def restart_guesses(self, num_controls: int = 1) -> list[np.ndarray]:
        """Fresh guesses a restart tries besides the shifted plan: no force (near an upright
        equilibrium it converges in a few iterations, where a plan made for other dynamics
        may not), the cold-start sine and its mirror image (the pump the other way), and with
        ``catch_guess_ticks`` a short full push either way."""
        guesses = self.cold_start_guesses(num_controls)
        if self.catch_guess_ticks:
            push = np.zeros_like(guesses[0])
            push[: self.catch_guess_ticks] = self.force_limit
            guesses += [push, -push]
        return guesses


def _jacobian_kernel(model: DynamicsModel, model_vector: np.ndarray):
    """The model's own Euler Jacobian kernel (``jacobian_kernel``, e.g. a learned model's
    closed-form derivatives) or the one compiled from its symbolic dynamics."""
    own = getattr(model, "jacobian_kernel", None)
    return own if own is not None else compile_jacobians(model, model_vector)


class DdpMpcController(LeafSystem):
    """MPC-DDP expert: input ``state`` (n), output ``control`` (m), periodic discrete update.

    Args:
        model: The internal model (``DynamicsModel``: sizes, parameters, dynamics).
        config: Controller settings (validated here against the model's sizes).
        model_parameters: The internal model's parameter vector (default the model's nominal
            one); it becomes the default value of this system's numeric parameter, changeable
            per context with ``set_model_parameters``.
        cost: The plan's cost (``running``, ``terminal``, their ``*_derivatives``, ``total``,
            ``num_states``, ``num_controls``, as ``AngleAwareQuadraticCost``); default the
            quadratic cost ``config``'s weights describe. A cost with a
            ``set_previous_control(u)`` method (one that prices the control's rate) is handed
            the control applied last before every solve. A cost with ``cost_parameter_size >
            0`` and a ``set_cost_parameters(vector)`` method gets the input port
            ``cost_parameters`` of that size, handed to it before every solve (e.g. the
            obstacles the expert is told of).
    """

    def __init__(
        self,
        model: DynamicsModel,
        config: MpcConfig | None = None,
        model_parameters: np.ndarray | None = None,
        cost=None,
    ) -> None:
        super().__init__()
        if not isinstance(model, DynamicsModel):
            raise TypeError(
                f"DdpMpcController.model must be a DynamicsModel, got {type(model).__name__}"
            )
        self.model = model
        self.config = MpcConfig() if config is None else config
        n, m = model.num_states, model.num_controls
        self.config.validate(n)
        cfg = self.config
        if model_parameters is None:
            model_parameters = model.default_parameters()
        model_vector = np.array(model_parameters, dtype=float)
        model.check_parameters(dict(zip(model.parameter_names, model_vector, strict=True)))
        self._model_vector = model_vector  # shared with the dynamics closures, refreshed per tick
        model_floats = model_vector.tolist()  # the same parameters as Python floats
        self._model_floats = model_floats
        float_dynamics = None
        if model.float_dynamics is not None:
            float_dynamics = lambda x, u: model.float_dynamics(x, u, model_floats)  # noqa: E731
        self._dynamics = EulerDiscretization(
            lambda x, u: model.dynamics(x, u, model_vector),
            n,
            m,
            cfg.period,
            float_dynamics=float_dynamics,
            compiled_dynamics=model.compiled_dynamics,
            parameters=model_vector,
            compiled_jacobians=_jacobian_kernel(model, model_vector) if cfg.ddp.compiled else None,
        )
        self._solver = DdpSolver(
            self._dynamics,
            cfg.make_cost(model.angle_indices, m) if cost is None else cost,
            [-cfg.force_limit] * m,
            [cfg.force_limit] * m,
            cfg.ddp,
        )
        self._initial_guess = cfg.initial_guess(m)
        self._restart_guesses = cfg.restart_guesses(m)
        self._cold_start_guesses = cfg.cold_start_guesses(m)
        # One throw-away iteration compiles (or loads) the solver's kernels now, so that no
        # tick pays for it against its time cap.
        self._solver.solve(np.zeros(n), self._initial_guess, max_iterations=1)
        self.statistics = SolveStatistics()

        self._state_port = self.DeclareVectorInputPort("state", n)
        self._enable_port = self.DeclareVectorInputPort("enable", 1)
        self._model_port = self.DeclareVectorInputPort("model_parameters", len(model_vector))
        cost_size = int(getattr(self._solver.cost, "cost_parameter_size", 0))
        self._cost_port = (
            self.DeclareVectorInputPort("cost_parameters", cost_size) if cost_size > 0 else None
        )
        self._parameter_index = self.DeclareNumericParameter(BasicVector(model_vector))
        self._control_index = self.DeclareDiscreteState(m)
        self._plan_index = self.DeclareDiscreteState(cfg.horizon * m)
        # [mu, has_plan, the plan's cost, consecutive ticks its cost rose]
        self._solver_index = self.DeclareDiscreteState(
            np.array([cfg.ddp.regularization_initial, 0.0, math.inf, 0.0])
        )
        self._planned_index = self.DeclareDiscreteState(model_vector)  # the plan's model
        self._control_port = self.DeclareStateOutputPort("control", self._control_index)
        self.DeclareVectorOutputPort(
            "planning_parameters",
            len(model_vector),
            lambda context, output: output.SetFromVector(self.planning_parameters(context)),
            prerequisites_of_calc={
                self._model_port.ticket(),
                self.numeric_parameter_ticket(NumericParameterIndex(self._parameter_index)),
            },
        )
        self.DeclarePeriodicDiscreteUpdateEvent(cfg.period, 0.0, self._update)

    # -- ports and parameters ---------------------------------------------------------------

    def get_state_input_port(self):
        """The full-state input port (the model's ``num_states``)."""
        return self._state_port

    def get_enable_input_port(self):
        """Optional: while connected and < 0.5 the expert idles (no solve, output held).

        The first tick after it turns on solves from the current state with
        ``cold_start_iterations`` (the stale plan is dropped). Unconnected means always on.
        """
        return self._enable_port

    def get_model_parameters_input_port(self):
        """Optional: while connected, the internal model's parameter vector each tick (e.g.
        an online learner's, ``systems.learning.online_ssgp``) in place of the context's
        numeric parameter. A tick whose vector is not finite holds the last control."""
        return self._model_port

    def get_cost_parameters_input_port(self):
        """Optional, where the cost has ``cost_parameter_size``: its ``set_cost_parameters``
        vector each tick (e.g. ``systems.world.track_obstacle``'s ``obstacle`` output). A tick
        whose vector is not finite plans with the last finite one."""
        if self._cost_port is None:
            raise RuntimeError("DdpMpcController: this cost takes no cost_parameters input")
        return self._cost_port

    def get_control_output_port(self):
        """The control output port (the model's ``num_controls``, held between ticks)."""
        return self._control_port

    def label_states(self, states: np.ndarray) -> np.ndarray:
        """The forces this expert commands along a given state sequence (DAgger's labels).

        Row ``k`` of ``states`` is the state at control tick ``k`` of one trajectory (e.g. one
        a learner drove). Each row runs this system's own periodic update on a fresh context,
        so the first tick cold-starts and the later ones warm-start from the shifted plan,
        exactly as in closed loop; the internal model is the context's default (nominal).

        Returns:
            ``(len(states),)`` forces (``(len(states), m)`` controls for a model with ``m > 1``).
            A non-finite state holds the last control, as in closed loop.
        """
        states = np.asarray(states, dtype=float)
        n, m = self.model.num_states, self.model.num_controls
        if states.ndim != 2 or states.shape[1] != n:
            raise ValueError(f"states must have shape (ticks, {n}), got {states.shape}")
        context = self.CreateDefaultContext()
        controls = np.empty((len(states), m))
        for index, state in enumerate(states):
            self._state_port.FixValue(context, state)
            context.SetDiscreteState(self.EvalUniquePeriodicDiscreteUpdate(context))
            controls[index] = context.get_discrete_state(self._control_index).value()
        return controls[:, 0] if m == 1 else controls

    def set_model_parameters(self, context, **values: float) -> None:
        """Sets the internal model's named physical parameters in ``context`` (e.g.
        ``cart_mass``); the model checks the names and values."""
        self.model.check_parameters(values)
        vector = context.get_mutable_numeric_parameter(self._parameter_index)
        names = self.model.parameter_names
        for name, value in values.items():
            vector.SetAtIndex(names.index(name), value)

    def get_model_parameters(self, context) -> np.ndarray:
        """The internal model's parameter vector (in ``model.parameter_names`` order)."""
        return context.get_numeric_parameter(self._parameter_index).value().copy()

    def planning_parameters(self, context) -> np.ndarray:
        """The parameter vector the next tick plans with: the ``model_parameters`` input
        where it is connected (an identifier's estimate), else the context's (nominal, or
        what a told disturbance set). Also the ``planning_parameters`` output, which a
        forecast of the learner reads (``systems.recoverability``)."""
        if self._model_port.HasValue(context):
            return np.asarray(self._model_port.Eval(context), dtype=float).copy()
        return self.get_model_parameters(context)

    def get_plan(self, context) -> np.ndarray:
        """The last plan's controls ``(N, m)`` stored in ``context``."""
        m = self.model.num_controls
        return context.get_discrete_state(self._plan_index).value().reshape(-1, m).copy()

    def get_solver_state(self, context) -> dict[str, float]:
        """The tick-to-tick solver state in ``context``: ``regularization`` (mu),
        ``has_plan``, ``plan_cost`` (the last plan's cost) and ``rising_ticks`` (consecutive
        ticks its cost rose, the stall count)."""
        mu, has_plan, cost, rising = context.get_discrete_state(self._solver_index).value()
        return {
            "regularization": float(mu),
            "has_plan": bool(has_plan > 0.5),
            "plan_cost": float(cost),
            "rising_ticks": int(rising),
        }

    def solve_statistics(self) -> dict[str, float]:
        """Summary of all solves since construction or ``reset_statistics``."""
        return self.statistics.summary()

    @property
    def solver(self) -> DdpSolver:
        """The DDP solver behind the expert (``solver.options`` may be changed, e.g.
        ``compiled``, between episodes)."""
        return self._solver

    def reset_statistics(self) -> None:
        """Forgets the recorded solve times."""
        self.statistics = SolveStatistics()

    # -- the update -------------------------------------------------------------------------

    def _update(self, context, discrete_state) -> EventStatus:
        start = time.perf_counter()
        status = self._solve_tick(context, discrete_state)
        self.statistics.update_ms.append((time.perf_counter() - start) * 1e3)
        return status

    def _solve_tick(self, context, discrete_state) -> EventStatus:
        if self._enable_port.HasValue(context) and self._enable_port.Eval(context)[0] < 0.5:
            self.statistics.idle_ticks += 1
            solver_state = discrete_state.get_mutable_vector(self._solver_index)
            solver_state.SetAtIndex(1, -1.0)  # the plan goes stale while idle
            return EventStatus.Succeeded()
        state = self._state_port.Eval(context)
        if not np.all(np.abs(state) <= STATE_MAGNITUDE_LIMIT):
            # Non-finite, or beyond any physical state (the Euler rollout would overflow): hold
            # the last finite control (the discrete state is left as it is) and report.
            self.statistics.nonfinite_state_ticks += 1
            if self.statistics.nonfinite_state_ticks == 1:
                _LOG.warning(
                    "DdpMpcController: non-finite or absurd state %s at t=%.3f; holding the "
                    "last control",
                    state,
                    context.get_time(),
                )
            return EventStatus.Succeeded()
        if self._model_port.HasValue(context):
            vector = self._model_port.Eval(context)
            if not np.all(np.isfinite(vector)):
                self.statistics.nonfinite_model_ticks += 1
                return EventStatus.Succeeded()
            self._model_vector[:] = vector
        else:
            self._model_vector[:] = context.get_numeric_parameter(self._parameter_index).value()
        self._model_floats[:] = self._model_vector.tolist()
        cost = self._solver.cost
        if self._cost_port is not None and self._cost_port.HasValue(context):
            vector = self._cost_port.Eval(context)
            if np.all(np.isfinite(vector)):
                cost.set_cost_parameters(vector)
            else:
                self.statistics.nonfinite_cost_ticks += 1
        if hasattr(cost, "set_previous_control"):
            cost.set_previous_control(context.get_discrete_state(self._control_index).value())
        start = time.perf_counter()
        self._tick_iterations, self._tick_cap_hit = 0, False
        result, fresh = self._plan(context, state, start)
        stats = self.statistics
        stats.solve_ms.append((time.perf_counter() - start) * 1e3)
        stats.iterations.append(self._tick_iterations)
        stats.costs.append(result.cost)
        stats.time_cap_hits += int(self._tick_cap_hit)
        if not np.all(np.isfinite(result.controls)):
            stats.failed_solves += 1
            return EventStatus.Succeeded()  # keep the last finite control and plan
        _, _, last_cost, rising = context.get_discrete_state(self._solver_index).value()
        if fresh:
            rising = 0.0
        else:
            rising = rising + 1.0 if result.cost > last_cost * (1 + self.config.stall_rise) else 0.0
        discrete_state.get_mutable_vector(self._control_index).SetFromVector(result.controls[0])
        discrete_state.get_mutable_vector(self._plan_index).SetFromVector(
            result.controls.reshape(-1)
        )
        mu = max(result.regularization, self.config.ddp.regularization_min)
        discrete_state.get_mutable_vector(self._solver_index).SetFromVector(
            [mu, 1.0, result.cost, rising]
        )
        discrete_state.get_mutable_vector(self._planned_index).SetFromVector(self._model_vector)
        return EventStatus.Succeeded()

    def _restart_reason(self, context) -> str | None:
        """Why this tick re-solves from fresh guesses (``None``: it does not)."""
        cfg = self.config
        if cfg.restart_on_model_change and self._model_changed(context):
            return "model changed"
        rising = context.get_discrete_state(self._solver_index).value()[3]
        if cfg.restart_on_stall and rising >= cfg.stall_ticks:
            return "cost stalled"
        return None

    def _model_changed(self, context) -> bool:
        """The model differs from the plan's by more than ``model_change_tolerance``."""
        planned = context.get_discrete_state(self._planned_index).value()
        tolerance = self.config.model_change_tolerance
        if tolerance == 0:
            return not np.array_equal(planned, self._model_vector)
        return bool(np.any(np.abs(self._model_vector - planned) > tolerance * np.abs(planned)))

    def _plan(self, context, state: np.ndarray, start: float):
        """This tick's solve: ``(result, fresh)``, fresh when it did not continue the plan."""
        cfg = self.config
        deadline = start + cfg.tick_time_cap
        mu, has_plan = context.get_discrete_state(self._solver_index).value()[:2]
        if has_plan < 0.5:  # the first tick, or a hand-over (-1: from a moving state)
            guesses = self._restart_guesses if has_plan < 0 else self._cold_start_guesses
            return self._cheapest(state, guesses, cfg.cold_start_iterations, deadline), True
        plan = self.get_plan(context)
        shifted = np.concatenate([plan[1:], plan[-1:]])  # the warm start: shifted by one tick
        if self._restart_reason(context) is None:
            return self._counted_solve(
                state, shifted, cfg.max_iterations_per_tick, mu, deadline
            ), False
        self.statistics.restarts += 1
        guesses = [shifted] + self._restart_guesses
        return self._cheapest(state, guesses, cfg.restart_iterations, deadline), True

    def _cheapest(self, state, guesses: list, iterations: int, deadline: float):
        """The cheapest finite solve over ``guesses`` (ties keep the earlier guess)."""
        best = None
        for guess in guesses:
            result = self._counted_solve(state, guess, iterations, None, deadline)
            if math.isfinite(result.cost) and (best is None or result.cost < best.cost):
                best = result
        return result if best is None else best

    def _counted_solve(self, state, guess, iterations: int, mu, deadline: float):
        """One DDP solve; its iterations and a cap hit count towards this tick's."""
        if mu is None:
            mu = self.config.ddp.regularization_initial
        result = self._solver.solve(
            state, guess, max_iterations=iterations, regularization=mu, deadline=deadline
        )
        self._tick_iterations += result.iterations
        self._tick_cap_hit |= result.deadline_hit
        return result
