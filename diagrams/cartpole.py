"""Builders that wire the cart-pole plant to a controller, and the helpers to run them.

``MakeCartPoleDiagram`` closes the loop between a ``CartPolePlant`` and any controller system
with an input port ``state`` and an output port ``control`` (the MPC-DDP expert, a learned
policy, a switch...), adds loggers for the state and the applied control, and optionally the
SceneGraph geometry and a Meshcat visualiser. The result keeps handles to every named box.
"""

import dataclasses
import math

import numpy as np
from pydrake.geometry import Meshcat, MeshcatVisualizer, MeshcatVisualizerParams, SceneGraph
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder, System
from pydrake.systems.primitives import LogVectorOutput, VectorLogSink

from systems.cartpole import CartPoleGeometry, CartPoleParams, CartPolePlant

SUCCESS_X_LIMIT = 2.4
"""The paper's (and Gym's) success bound on ``|x_T|`` in m."""

SUCCESS_THETA_LIMIT = math.radians(15.0)
"""The paper's success bound on ``|theta_T|`` (15 degrees), on the wrapped angle."""


def wrap_angle(theta: np.ndarray | float) -> np.ndarray | float:
    """Wraps an angle to ``[-pi, pi)``: a pole that swung over the top is upright again."""
    return (np.asarray(theta) + np.pi) % (2.0 * np.pi) - np.pi


def is_success(state: np.ndarray) -> bool:
    """The paper's terminal test: ``|x| < 2.4`` and ``|theta| < 15 deg`` (wrapped), all finite."""
    state = np.asarray(state, dtype=float)
    return bool(
        np.all(np.isfinite(state))
        and abs(state[0]) < SUCCESS_X_LIMIT
        and abs(wrap_angle(state[2])) < SUCCESS_THETA_LIMIT
    )


@dataclasses.dataclass
class SimulationConfig:
    """How the Simulator integrates the continuous plant.

    The default reproduces Gym exactly: Gym's ``CartPoleEnv.step`` is one explicit Euler step of
    ``tau = 0.02`` s, so the plant is integrated by explicit Euler at the control period. Any
    Drake integrator name works (e.g. ``"runge_kutta3"`` for an accurate continuous truth, in
    which case ``max_step`` is the largest step and ``accuracy`` the error target).

    Attributes:
        integrator: Drake integrator scheme name (``GetIntegrationSchemes()``).
        max_step: Fixed step (explicit Euler) or maximum step (error-controlled), s.
        accuracy: Target accuracy for error-controlled integrators.
    """

    integrator: str = "explicit_euler"  # Gym's own step: x += tau * f(x, u)
    max_step: float = 0.02  # Gym's tau, equal to the control period
    accuracy: float = 1e-6  # only read by error-controlled integrators

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        if not (math.isfinite(self.max_step) and self.max_step > 0):
            raise ValueError(f"SimulationConfig.max_step must be > 0, got {self.max_step}")
        if not (math.isfinite(self.accuracy) and self.accuracy > 0):
            raise ValueError(f"SimulationConfig.accuracy must be > 0, got {self.accuracy}")


@dataclasses.dataclass
class CartPoleDiagram:
    """A built closed loop and handles to its parts.

    Attributes:
        diagram: The Diagram (named ``cartpole_loop``).
        plant: The ``CartPolePlant`` (named ``plant``).
        controller: The controller system (named ``controller``).
        state_logger: Logs the plant state at the log period.
        control_logger: Logs the control applied to the plant.
        scene_graph: The SceneGraph, when geometry was requested.
        meshcat: The Meshcat instance, when visualisation was requested.
        visualizer: The MeshcatVisualizer, when visualisation was requested.
    """

    diagram: Diagram
    plant: CartPolePlant
    controller: System
    state_logger: VectorLogSink
    control_logger: VectorLogSink
    scene_graph: SceneGraph | None = None
    meshcat: Meshcat | None = None
    visualizer: MeshcatVisualizer | None = None

    def create_simulator(
        self,
        initial_state: np.ndarray,
        cart_mass: float | None = None,
        simulation: SimulationConfig | None = None,
    ) -> Simulator:
        """A Simulator with the plant at ``initial_state`` (and optional cart mass), initialised.

        Args:
            initial_state: ``[x, xdot, theta, thetadot]``.
            cart_mass: Overrides the plant's cart mass in this context.
            simulation: Integrator settings (default: Gym's explicit Euler at 0.02 s).
        """
        simulation = SimulationConfig() if simulation is None else simulation
        simulation.validate()
        initial_state = np.asarray(initial_state, dtype=float)
        if initial_state.shape != (4,) or not np.all(np.isfinite(initial_state)):
            raise ValueError(f"initial_state must be 4 finite values, got {initial_state}")
        simulator = Simulator(self.diagram)
        integrator = ResetIntegratorFromFlags(simulator, simulation.integrator, simulation.max_step)
        if simulation.integrator != "explicit_euler":
            integrator.set_target_accuracy(simulation.accuracy)
        context = simulator.get_mutable_context()
        plant_context = self.plant.GetMyMutableContextFromRoot(context)
        plant_context.SetContinuousState(initial_state)
        if cart_mass is not None:
            self.plant.set_cart_mass(plant_context, cart_mass)
        simulator.Initialize()
        return simulator

    def logs(self, context) -> dict[str, np.ndarray]:
        """The logged run, aligned so that ``control[k]`` acted on ``[time[k], time[k+1])``.

        Drake publishes the loggers at ``t_k`` before the discrete updates at ``t_k`` run, so
        the raw control log at ``t_k`` holds the control of the previous period; this shifts it
        by one sample. Returns ``time`` ``(T,)``, ``state`` ``(T, 4)`` and ``control``
        ``(T - 1,)``.
        """
        state_log = self.state_logger.FindLog(context)
        control_log = self.control_logger.FindLog(context)
        times = state_log.sample_times().copy()
        controls = control_log.data()[0][1:].copy()
        return {
            "time": times,
            "state": state_log.data().T.copy(),
            "control": controls[: max(times.size - 1, 0)],
        }


def MakeCartPoleDiagram(  # noqa: N802 (Drake naming)
    controller: System,
    plant_params: CartPoleParams | None = None,
    log_period: float = 0.02,
    with_geometry: bool = False,
    meshcat: Meshcat | None = None,
) -> CartPoleDiagram:
    """Closes the loop ``plant.state -> controller.state``, ``controller.control -> plant``.

    Args:
        controller: Any system with an input port named ``state`` (size 4) and an output port
            named ``control`` (size 1); it is added as ``controller``.
        plant_params: The true plant's parameters (default Gym's).
        log_period: Period of the state and control loggers (s).
        with_geometry: Registers the cart-pole geometry with a SceneGraph (needed by renderers).
        meshcat: If given, adds a MeshcatVisualizer (implies geometry).

    Raises:
        ValueError: the controller lacks the ports or their sizes are wrong.
    """
    if not (math.isfinite(log_period) and log_period > 0):
        raise ValueError(f"log_period must be finite and > 0, got {log_period}")
    for kind, name, size in (("input", "state", 4), ("output", "control", 1)):
        has = controller.HasInputPort(name) if kind == "input" else controller.HasOutputPort(name)
        if not has:
            raise ValueError(f"controller {controller.get_name()!r} has no {kind} port {name!r}")
        port = controller.GetInputPort(name) if kind == "input" else controller.GetOutputPort(name)
        if port.size() != size:
            raise ValueError(
                f"controller {kind} port {name!r} has size {port.size()}, expected {size}"
            )
    builder = DiagramBuilder()
    plant = builder.AddNamedSystem("plant", CartPolePlant(plant_params))
    builder.AddNamedSystem("controller", controller)
    builder.Connect(plant.get_state_output_port(), controller.GetInputPort("state"))
    builder.Connect(controller.GetOutputPort("control"), plant.get_control_input_port())
    state_logger = LogVectorOutput(plant.get_state_output_port(), builder, log_period)
    state_logger.set_name("state_logger")
    control_logger = LogVectorOutput(controller.GetOutputPort("control"), builder, log_period)
    control_logger.set_name("control_logger")
    scene_graph = visualizer = None
    if with_geometry or meshcat is not None:
        scene_graph = builder.AddNamedSystem("scene_graph", SceneGraph())
        CartPoleGeometry.AddToBuilder(
            builder, plant.get_state_output_port(), scene_graph, plant_params
        )
        if meshcat is not None:
            # Publish on the log period: a publish event forces an integrator step boundary, and
            # off-period boundaries would break the Gym-exact Euler steps of the default config.
            visualizer = MeshcatVisualizer.AddToBuilder(
                builder, scene_graph, meshcat, MeshcatVisualizerParams(publish_period=log_period)
            )
    builder.ExportOutput(plant.get_state_output_port(), "plant.state")
    builder.ExportOutput(controller.GetOutputPort("control"), "controller.control")
    diagram = builder.Build()
    diagram.set_name("cartpole_loop")
    return CartPoleDiagram(
        diagram=diagram,
        plant=plant,
        controller=controller,
        state_logger=state_logger,
        control_logger=control_logger,
        scene_graph=scene_graph,
        meshcat=meshcat,
        visualizer=visualizer,
    )
