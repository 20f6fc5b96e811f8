"""An expert that keeps its model right by itself: ``AdaptiveExpert``.

A Drake ``Diagram`` with an expert's ports: an MPC-DDP expert (``DdpMpcController``) plans
on the parameter vector that an online identifier outputs, so a plant change nobody reports
still reaches the expert's model within a few ticks. The identifier is any system with inputs
``state`` and ``control`` and an output ``model_parameters`` of the expert's size: for a model
linear in its parameters ``systems.learning.identification.OnlineParameterIdentifier`` (the
cart-pole), for a learned model ``systems.learning.online_ssgp.OnlineSsgpLearner`` (the rally
car).

Ports: inputs ``state`` (n), ``applied_control`` (m: what the plant received, which in a
hybrid loop is the switch's output, not the expert's; the builders wire it) and, where the
expert has one, ``enable`` (optional, as the expert's); outputs ``control`` (m),
``planning_parameters`` (the expert's: the identifier's estimate) and every output of the
identifier under its own name (``model_parameters``, and ``parameter_covariance`` and
``status`` where it has them).
"""

from pydrake.systems.framework import Diagram, DiagramBuilder, System

from systems.control.mpc import DdpMpcController


class AdaptiveExpert(Diagram):
    """``expert`` planning on the ``model_parameters`` that ``identifier`` outputs.

    Args:
        expert: The MPC-DDP expert (its ``model_parameters`` input gets wired).
        identifier: Inputs ``state``, ``control``; output ``model_parameters``.
        name: The diagram's name.
    """

    def __init__(
        self, expert: DdpMpcController, identifier: System, name: str = "adaptive_expert"
    ) -> None:
        super().__init__()
        expected = expert.get_model_parameters_input_port().size()
        if identifier.GetOutputPort("model_parameters").size() != expected:
            raise ValueError(
                f"AdaptiveExpert: the identifier's model_parameters has size "
                f"{identifier.GetOutputPort('model_parameters').size()}, the expert's model "
                f"{expected}"
            )
        builder = DiagramBuilder()
        builder.AddNamedSystem("expert", expert)
        builder.AddNamedSystem("identifier", identifier)
        builder.ExportInput(expert.get_state_input_port(), "state")
        builder.ConnectInput("state", identifier.GetInputPort("state"))
        builder.ExportInput(identifier.GetInputPort("control"), "applied_control")
        builder.ExportInput(expert.get_enable_input_port(), "enable")
        builder.Connect(
            identifier.GetOutputPort("model_parameters"),
            expert.get_model_parameters_input_port(),
        )
        builder.ExportOutput(expert.get_control_output_port(), "control")
        builder.ExportOutput(expert.GetOutputPort("planning_parameters"), "planning_parameters")
        for index in range(identifier.num_output_ports()):
            port = identifier.get_output_port(index)
            builder.ExportOutput(port, port.get_name())
        builder.BuildInto(self)
        self.set_name(name)
        self.expert, self.identifier = expert, identifier

    @property
    def model(self):
        """The expert's ``DynamicsModel``."""
        return self.expert.model

    @property
    def statistics(self):
        """The expert's ``SolveStatistics``."""
        return self.expert.statistics

    def reset_statistics(self) -> None:
        """Forgets the expert's recorded solves (and the identifier's update times)."""
        self.expert.reset_statistics()
        if hasattr(self.identifier, "reset_statistics"):
            self.identifier.reset_statistics()

    def tick_ms(self) -> list[float]:
        """Wall time of each whole tick since the last reset (ms): the expert's update plus
        the identifier's, where it records them."""
        expert = self.expert.statistics.update_ms
        identifier = getattr(self.identifier, "update_ms", [0.0] * len(expert))
        return [a + b for a, b in zip(expert, identifier, strict=True)]

    def label_states(self, states):
        """The forces the expert commands along ``states`` with its nominal model
        (``DdpMpcController.label_states``)."""
        return self.expert.label_states(states)

    def solve_statistics(self) -> dict[str, float]:
        """The expert's solve summary."""
        return self.expert.solve_statistics()

    def estimate(self, root_context):
        """The identifier's physical estimate in the loop's ``root_context``."""
        return self.identifier.GetOutputPort("model_parameters").Eval(
            self.identifier.GetMyContextFromRoot(root_context)
        )


__all__ = ["AdaptiveExpert"]
