"""Builders that wire a task's plant to a controller, and to the whole hybrid loop.

``MakeClosedLoopDiagram`` closes the loop between any task's plant and any controller system
with an input port ``state`` and an output port ``control`` (the MPC-DDP expert, a learned
policy, a switch...), adds loggers for the state and the applied control, and optionally the
SceneGraph geometry and a Meshcat visualiser. ``MakeHybridDiagram`` wires the paper's loop:
plant -> observation -> policy, plant -> expert, both -> switch -> plant. The results keep
handles to every named box. The task (``diagrams.tasks.base.Task``) supplies the plant, its
ports, sizes and geometry; nothing here knows which plant it is.
"""

import dataclasses
import math
from collections.abc import Mapping

import numpy as np
from pydrake.geometry import Meshcat, MeshcatVisualizer, MeshcatVisualizerParams, SceneGraph
from pydrake.systems.analysis import (
    ApplySimulatorConfig,
    GetIntegrationSchemes,
    Simulator,
    SimulatorConfig,
)
from pydrake.systems.framework import Diagram, DiagramBuilder, System
from pydrake.systems.primitives import LogVectorOutput, VectorLogSink

from diagrams.tasks.base import Task
from systems.validation import check_choice, check_positive


def check_simulator_config(config: SimulatorConfig) -> None:
    """Raises ValueError naming the bad field of Drake's ``SimulatorConfig``."""
    schemes = GetIntegrationSchemes()
    check_choice("SimulatorConfig", "integration_scheme", config.integration_scheme, schemes)
    check_positive("SimulatorConfig", max_step_size=config.max_step_size, accuracy=config.accuracy)


@dataclasses.dataclass
class ClosedLoopDiagram:
    """A built closed loop and handles to its parts.

    Attributes:
        task: The task whose plant it is.
        diagram: The Diagram (named ``<task>_loop``).
        plant: The task's plant (named ``plant``).
        controller: The controller system (named ``controller``).
        state_logger: Logs the plant state at the log period.
        control_logger: Logs the control applied to the plant.
        scene_graph: The SceneGraph, when geometry was requested.
        meshcat: The Meshcat instance, when visualisation was requested.
        visualizer: The MeshcatVisualizer, when visualisation was requested.
        parameter_logger: Logs the controller's ``model_parameters`` output (an adaptive
            expert's estimate), when it has one.
    """

    task: Task
    diagram: Diagram
    plant: System
    controller: System
    state_logger: VectorLogSink
    control_logger: VectorLogSink
    scene_graph: SceneGraph | None = None
    meshcat: Meshcat | None = None
    visualizer: MeshcatVisualizer | None = None
    parameter_logger: VectorLogSink | None = None

    def create_simulator(
        self,
        initial_state: np.ndarray,
        plant_parameters: Mapping[str, float] | None = None,
        simulator_config: SimulatorConfig | None = None,
        initialize: bool = True,
    ) -> Simulator:
        """A Simulator with the plant at ``initial_state`` (and optional parameters), initialised.

        Args:
            initial_state: The plant's full state (``task.num_states`` values).
            plant_parameters: Named plant parameters set in this context (e.g. ``cart_mass``).
            simulator_config: Drake's integrator settings (default: the task's,
                ``task.simulator_config()``).
            initialize: Call ``simulator.Initialize()``; pass False to set more of the
                context first (then call it yourself, once: it publishes the loggers).
        """
        if simulator_config is None:
            simulator_config = self.task.simulator_config()
        check_simulator_config(simulator_config)
        initial_state = np.asarray(initial_state, dtype=float)
        size = self.task.num_states
        if initial_state.shape != (size,) or not np.all(np.isfinite(initial_state)):
            raise ValueError(f"initial_state must be {size} finite values, got {initial_state}")
        simulator = Simulator(self.diagram)
        ApplySimulatorConfig(simulator_config, simulator)
        context = simulator.get_mutable_context()
        plant_context = self.plant.GetMyMutableContextFromRoot(context)
        plant_context.SetContinuousState(initial_state)
        if plant_parameters:
            self.task.set_plant_parameters(self.plant, plant_context, plant_parameters)
        if initialize:
            simulator.Initialize()
        return simulator

    def logs(self, context) -> dict[str, np.ndarray]:
        """The logged run, aligned so that ``control[k]`` acted on ``[time[k], time[k+1])``.

        Drake publishes the loggers at ``t_k`` before the discrete updates at ``t_k`` run, so
        the raw control log at ``t_k`` holds the control of the previous period; this shifts it
        by one sample. Returns ``time`` ``(T,)``, ``state`` ``(T, n)`` and ``control``
        ``(T - 1,)`` (the first control; ``(T - 1, m)`` for ``m > 1``).
        """
        state_log = self.state_logger.FindLog(context)
        control_log = self.control_logger.FindLog(context)
        times = state_log.sample_times().copy()
        data = control_log.data()
        controls = (data[0] if data.shape[0] == 1 else data.T)[1:].copy()
        logs = {
            "time": times,
            "state": state_log.data().T.copy(),
            "control": controls[: max(times.size - 1, 0)],
        }
        if self.parameter_logger is not None:
            # ``model_parameters[k]``: the estimate the controller held at ``t_k``.
            logs["model_parameters"] = self.parameter_logger.FindLog(context).data().T.copy()
        return logs


def _add_loggers(builder: DiagramBuilder, ports: dict, period: float) -> dict:
    """A ``VectorLogSink`` per named port (named ``<name>_logger``), logging every ``period``."""
    loggers = {}
    for name, port in ports.items():
        loggers[name] = LogVectorOutput(port, builder, period)
        loggers[name].set_name(f"{name}_logger")
    return loggers


def check_ports(system: System, role: str, inputs: dict[str, int], outputs: dict[str, int]) -> None:
    """Raises ValueError unless ``system`` has the named vector ports with the given sizes.

    Args:
        system: The box to check.
        role: Its role in the diagram, for the message (e.g. ``"controller"``).
        inputs: Input port name -> size.
        outputs: Output port name -> size.
    """
    for kind, ports in (("input", inputs), ("output", outputs)):
        for name, size in ports.items():
            has = system.HasInputPort(name) if kind == "input" else system.HasOutputPort(name)
            if not has:
                raise ValueError(f"{role} {system.get_name()!r} has no {kind} port {name!r}")
            port = system.GetInputPort(name) if kind == "input" else system.GetOutputPort(name)
            if size is not None and port.size() != size:
                raise ValueError(
                    f"{role} {kind} port {name!r} has size {port.size()}, expected {size}"
                )


def MakeClosedLoopDiagram(  # noqa: N802 (Drake naming)
    task: Task,
    controller: System,
    log_period: float = 0.02,
    with_geometry: bool = False,
    meshcat: Meshcat | None = None,
    actuator: System | None = None,
) -> ClosedLoopDiagram:
    """Closes the loop ``plant.state -> controller.state``, ``controller.control -> plant``.

    Args:
        task: Supplies the plant (its nominal parameters), its ports and its geometry.
        controller: Any system with an input port named ``state`` (``task.num_states``) and an
            output port named ``control`` (``task.num_controls``); it is added as
            ``controller``. An input port ``applied_control`` (an adaptive expert's) gets the
            control the plant receives.
        log_period: Period of the state and control loggers (s).
        with_geometry: Registers the cart-pole geometry with a SceneGraph (needed by renderers).
        meshcat: If given, adds a MeshcatVisualizer (implies geometry).
        actuator: Optional box between the controller and the plant (input and output port
            ``control``), e.g. ``DartNoise``; the control logger still logs the controller's
            own command.

    Raises:
        ValueError: the controller lacks the ports or their sizes are wrong.
    """
    if not (math.isfinite(log_period) and log_period > 0):
        raise ValueError(f"log_period must be finite and > 0, got {log_period}")
    n, m = task.num_states, task.num_controls
    check_ports(controller, "controller", inputs={"state": n}, outputs={"control": m})
    builder = DiagramBuilder()
    plant = builder.AddNamedSystem("plant", task.make_plant())
    state, control = task.state_output(plant), task.control_input(plant)
    builder.AddNamedSystem("controller", controller)
    builder.Connect(state, controller.GetInputPort("state"))
    applied = controller.GetOutputPort("control")
    if actuator is not None:
        check_ports(actuator, "actuator", inputs={"control": m}, outputs={"control": m})
        builder.AddNamedSystem("actuator", actuator)
        builder.Connect(applied, actuator.GetInputPort("control"))
        applied = actuator.GetOutputPort("control")
    builder.Connect(applied, control)
    if controller.HasInputPort("applied_control"):  # an adaptive expert learns from it
        builder.Connect(applied, controller.GetInputPort("applied_control"))
    logged = {"state": state, "control": controller.GetOutputPort("control")}
    if controller.HasOutputPort("model_parameters"):
        logged["model_parameters"] = controller.GetOutputPort("model_parameters")
    loggers = _add_loggers(builder, logged, log_period)
    scene_graph = visualizer = None
    if with_geometry or meshcat is not None:
        scene_graph = builder.AddNamedSystem("scene_graph", SceneGraph())
        task.add_geometry(builder, state, scene_graph)
        if meshcat is not None:
            # Publish on the log period: a publish event forces an integrator step boundary, and
            # off-period boundaries would break the Gym-exact Euler steps of the default config.
            visualizer = MeshcatVisualizer.AddToBuilder(
                builder, scene_graph, meshcat, MeshcatVisualizerParams(publish_period=log_period)
            )
    builder.ExportOutput(state, "plant.state")
    builder.ExportOutput(controller.GetOutputPort("control"), "controller.control")
    diagram = builder.Build()
    diagram.set_name(f"{task.name}_loop")
    return ClosedLoopDiagram(
        task=task,
        diagram=diagram,
        plant=plant,
        controller=controller,
        state_logger=loggers["state"],
        control_logger=loggers["control"],
        scene_graph=scene_graph,
        meshcat=meshcat,
        visualizer=visualizer,
        parameter_logger=loggers.get("model_parameters"),
    )


@dataclasses.dataclass
class HybridDiagram(ClosedLoopDiagram):
    """The full loop: plant, observation, learned policy, expert and switch.

    Attributes (beyond ``ClosedLoopDiagram``; ``controller`` is the switch):
        observation: The box turning the plant state into the policy's observation.
        policy: The learner (``observation`` -> ``control``, ``uncertainty``).
        expert: The expert (``state`` -> ``control``; ``enable`` if it has one).
        switch: The switch (learner/expert control, uncertainty -> ``control``, ``mode``).
        mode_logger: Logs the switch's ``mode``.
        uncertainty_logger: Logs the uncertainty the switch compares (the policy's, or the
            signal box's).
        signals_logger: Logs the signal box's ``signals`` (where it has them).
        signal: The switching signal's box (``None``: the switch reads the policy's).
        frame_logger: Logs the observation's ``frame`` (where asked for: ``log_frames``).
    """

    observation: System | None = None
    policy: System | None = None
    expert: System | None = None
    switch: System | None = None
    mode_logger: VectorLogSink | None = None
    uncertainty_logger: VectorLogSink | None = None
    signals_logger: VectorLogSink | None = None
    signal: System | None = None
    frame_logger: VectorLogSink | None = None

    def logs(self, context) -> dict[str, np.ndarray]:
        """``ClosedLoopDiagram.logs`` plus ``mode`` and ``uncertainty`` aligned with ``control``.

        ``mode[k]`` tells who produced ``control[k]``; ``uncertainty[k]`` is the policy's output
        in force over ``[time[k], time[k+1])`` (computed from the observation at ``time[k]``).
        """
        logs = super().logs(context)
        count = logs["control"].shape[0]
        logs["mode"] = self.mode_logger.FindLog(context).data()[0][1:][:count].copy()
        logs["uncertainty"] = self.uncertainty_logger.FindLog(context).data().T[1:][:count].copy()
        if self.signals_logger is not None:
            logs["signals"] = self.signals_logger.FindLog(context).data().T[1:][:count].copy()
        if self.frame_logger is not None:  # frame[k] is rendered from state[k]
            logs["frame"] = self.frame_logger.FindLog(context).data().T[: logs["time"].size]
        return logs


def _check_signal_ports(task: Task, signal) -> None:
    check_ports(
        signal,
        "signal",
        inputs={"state": task.num_states, "control": task.num_controls, "uncertainty": 3},
        outputs={"uncertainty": 3},
    )


def _check_hybrid_ports(task: Task, policy, expert, switch, observation, signal=None) -> None:
    """Raises ValueError unless every box has the ports ``MakeHybridDiagram`` wires."""
    if signal is not None:
        _check_signal_ports(task, signal)
    n, m = task.num_states, task.num_controls
    check_ports(observation, "observation", inputs={"state": n}, outputs={"observation": None})
    observation_size = observation.GetOutputPort("observation").size()
    check_ports(
        policy,
        "policy",
        inputs={"observation": observation_size},
        outputs={"control": None, "uncertainty": 3},
    )
    learned = policy.GetOutputPort("control").size()
    if learned > m:
        raise ValueError(f"policy: its control has {learned} entries, the plant takes {m}")
    check_ports(expert, "expert", inputs={"state": n}, outputs={"control": m})
    check_ports(
        switch,
        "switch",
        inputs={"learner_control": learned, "expert_control": m, "uncertainty": 3},
        outputs={"control": m, "mode": 1},
    )


def _connect_signal(builder, state, policy, expert, switch, signal) -> dict:
    """The switching signal: the policy's ``uncertainty``, or ``signal``'s (fed the policy's,
    the plant state, the applied control and, where it takes them, the expert's
    ``planning_parameters``). Returns the ports to log: ``uncertainty`` (what
    the switch compares) and the signal box's ``signals`` where it has them."""
    if signal is None:
        builder.Connect(policy.GetOutputPort("uncertainty"), switch.GetInputPort("uncertainty"))
        return {"uncertainty": policy.GetOutputPort("uncertainty")}
    builder.Connect(policy.GetOutputPort("uncertainty"), signal.GetInputPort("uncertainty"))
    builder.Connect(state, signal.GetInputPort("state"))
    builder.Connect(switch.GetOutputPort("control"), signal.GetInputPort("control"))
    builder.Connect(signal.GetOutputPort("uncertainty"), switch.GetInputPort("uncertainty"))
    if signal.HasInputPort("model_parameters") and expert.HasOutputPort("planning_parameters"):
        # A forecast plans with the expert's model (told, identified or nominal).
        builder.Connect(
            expert.GetOutputPort("planning_parameters"), signal.GetInputPort("model_parameters")
        )
    ports = {"uncertainty": signal.GetOutputPort("uncertainty")}
    if signal.HasOutputPort("signals"):
        ports["signals"] = signal.GetOutputPort("signals")
    return ports


def _connect_hybrid(builder, state, control, policy, expert, switch, observation) -> None:
    """plant -> observation -> policy, plant -> expert, both -> switch -> plant; the optional
    idling wires (``handover_request`` -> ``expert.enable``, ``learner_enable`` ->
    ``policy.enable``, ``observation_enable`` -> ``observation.enable``) where both ends
    exist."""
    builder.Connect(state, observation.GetInputPort("state"))
    builder.Connect(observation.GetOutputPort("observation"), policy.GetInputPort("observation"))
    builder.Connect(state, expert.GetInputPort("state"))
    builder.Connect(policy.GetOutputPort("control"), switch.GetInputPort("learner_control"))
    builder.Connect(expert.GetOutputPort("control"), switch.GetInputPort("expert_control"))
    builder.Connect(switch.GetOutputPort("control"), control)
    if expert.HasInputPort("applied_control"):  # an adaptive expert learns from every tick
        builder.Connect(switch.GetOutputPort("control"), expert.GetInputPort("applied_control"))
    if expert.HasInputPort("enable") and switch.HasOutputPort("handover_request"):
        builder.Connect(switch.GetOutputPort("handover_request"), expert.GetInputPort("enable"))
    if policy.HasInputPort("enable") and switch.HasOutputPort("learner_enable"):
        builder.Connect(switch.GetOutputPort("learner_enable"), policy.GetInputPort("enable"))
    if observation.HasInputPort("enable") and switch.HasOutputPort("observation_enable"):
        builder.Connect(
            switch.GetOutputPort("observation_enable"), observation.GetInputPort("enable")
        )


def _export_hybrid(builder, state, policy, switch) -> None:
    """The diagram's outputs: the plant state, the switch's control and mode, the policy's
    uncertainty."""
    builder.ExportOutput(state, "plant.state")
    builder.ExportOutput(switch.GetOutputPort("control"), "switch.control")
    builder.ExportOutput(switch.GetOutputPort("mode"), "switch.mode")
    builder.ExportOutput(policy.GetOutputPort("uncertainty"), "policy.uncertainty")


def _add_scene(builder: DiagramBuilder, task: Task, state) -> SceneGraph:
    """A SceneGraph with the task's geometry posed by ``state``."""
    scene_graph = builder.AddNamedSystem("scene_graph", SceneGraph())
    task.add_geometry(builder, state, scene_graph)
    return scene_graph


def _add_named(builder: DiagramBuilder, **systems: System | None) -> None:
    """Adds each system that is not ``None`` under its name."""
    for name, system in systems.items():
        if system is not None:
            builder.AddNamedSystem(name, system)


def _optional_logged_ports(expert, observation, log_frames: bool) -> dict:
    """An adaptive expert's ``model_parameters`` and, with ``log_frames``, the observation's
    ``frame`` (ValueError if it has none)."""
    ports = {}
    if expert.HasOutputPort("model_parameters"):  # an adaptive expert's estimate
        ports["model_parameters"] = expert.GetOutputPort("model_parameters")
    if log_frames:
        if not observation.HasOutputPort("frame"):
            raise ValueError(
                f"log_frames: the observation {observation.get_name()!r} has no 'frame' output"
            )
        ports["frame"] = observation.GetOutputPort("frame")
    return ports


def MakeHybridDiagram(  # noqa: N802 (Drake naming)
    task: Task,
    policy: System,
    expert: System,
    switch: System,
    observation: System,
    log_period: float = 0.02,
    with_geometry: bool = False,
    signal: System | None = None,
    log_frames: bool = False,
) -> HybridDiagram:
    """Wires plant -> observation -> policy, plant -> expert, both -> switch -> plant.

    Every box can be replaced by any system with the same ports:

    * ``observation``: input ``state`` (n), output ``observation``, optional input ``enable``
      (1, the switch's ``observation_enable``: a camera stops rendering for good);
    * ``policy``: input ``observation``, outputs ``control`` (m, or fewer: the controls it
      learned, e.g. the rally car's steering) and ``uncertainty`` (3);
    * ``expert``: input ``state`` (n), output ``control`` (m), optional inputs ``enable`` (1)
      and ``applied_control`` (m: the switch's control, for an adaptive expert);
    * ``switch``: inputs ``learner_control`` (the policy's size), ``expert_control`` (m),
      ``uncertainty``; outputs ``control``, ``mode`` and optionally ``handover_request`` (to
      ``expert.enable``: the expert idles while the learner drives) and ``learner_enable``
      (to ``policy.enable``: the policy idles once the expert drives);
    * ``signal`` (optional, e.g. ``systems.model_surprise.ModelSurpriseSignal``): inputs
      ``uncertainty`` (3, the policy's), ``state`` (n), ``control`` (m, the applied control);
      output ``uncertainty`` (3), which the switch then compares instead of the policy's; an
      optional input ``model_parameters`` gets the expert's ``planning_parameters`` (e.g.
      ``systems.recoverability.RecoverabilityMonitor``).

    Args:
        task: Supplies the plant, its ports, sizes and geometry.
        policy: The learner.
        expert: The expert.
        switch: The switch.
        observation: The observation box (``task.make_state_observation()``, a camera).
        log_period: Logger period (s).
        with_geometry: Adds SceneGraph geometry (renderers need it).
        signal: The switching signal's box (``None``: the policy's uncertainty).
        log_frames: Logs the observation's ``frame`` (a camera's frames, not rendered again).
    """
    _check_hybrid_ports(task, policy, expert, switch, observation, signal)
    builder = DiagramBuilder()
    plant = builder.AddNamedSystem("plant", task.make_plant())
    boxes = dict(observation=observation, policy=policy, expert=expert, switch=switch)
    _add_named(builder, **boxes, signal=signal)
    state = task.state_output(plant)
    _connect_hybrid(builder, state, task.control_input(plant), policy, expert, switch, observation)
    ports = {
        "state": state,
        "control": switch.GetOutputPort("control"),
        "mode": switch.GetOutputPort("mode"),
        **_connect_signal(builder, state, policy, expert, switch, signal),
    }
    ports |= _optional_logged_ports(expert, observation, log_frames)
    loggers = _add_loggers(builder, ports, log_period)
    scene_graph = _add_scene(builder, task, state) if with_geometry else None
    _export_hybrid(builder, state, policy, switch)
    diagram = builder.Build()
    diagram.set_name(f"{task.name}_hybrid_loop")
    return HybridDiagram(
        task=task,
        diagram=diagram,
        plant=plant,
        controller=switch,
        state_logger=loggers["state"],
        control_logger=loggers["control"],
        scene_graph=scene_graph,
        observation=observation,
        policy=policy,
        expert=expert,
        switch=switch,
        mode_logger=loggers["mode"],
        uncertainty_logger=loggers["uncertainty"],
        signals_logger=loggers.get("signals"),
        signal=signal,
        parameter_logger=loggers.get("model_parameters"),
        frame_logger=loggers.get("frame"),
    )
