"""The MPC-DDP LeafSystem: structure, timing, closed-loop swing-up, bad input."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantVectorSource

from diagrams.builders import MakeClosedLoopDiagram
from diagrams.tasks.cartpole import CartPoleTask, is_success, wrap_angle
from systems.control.mpc import DdpMpcController, MpcConfig
from systems.plants.cartpole import CartPoleModel


def hanging_start(seed):
    rng = np.random.default_rng(seed)
    return np.array([rng.uniform(-0.2, 0.2), 0.0, np.pi + rng.uniform(-0.1, 0.1), 0.0])


def test_ports_and_no_direct_feedthrough():
    mpc = DdpMpcController(CartPoleModel(), MpcConfig(horizon=20))
    assert mpc.get_state_input_port().get_name() == "state"
    assert mpc.get_control_output_port().get_name() == "control"
    # The control is a discrete state: nothing reaches it within a tick. Only the reported
    # planning parameters follow the model_parameters input directly.
    control = mpc.get_control_output_port().get_index()
    for port in range(mpc.num_input_ports()):
        assert not mpc.HasDirectFeedthrough(port, control)
    model = mpc.get_model_parameters_input_port().get_index()
    planning = mpc.GetOutputPort("planning_parameters").get_index()
    assert mpc.HasDirectFeedthrough(model, planning)
    loop = MakeClosedLoopDiagram(CartPoleTask(), mpc)
    names = {system.get_name() for system in loop.diagram.GetSystems()}
    assert names == {"plant", "controller", "state_logger", "control_logger"}
    assert loop.controller is mpc
    wiring = {
        (sink.get_name(), sink.get_input_port(i).get_name()): (
            source.get_name(),
            source.get_output_port(o).get_name(),
        )
        for (sink, i), (source, o) in loop.diagram.connection_map().items()
    }
    # The loop is closed through the MPC alone (its optional enable input is left free).
    assert wiring == {
        ("controller", "state"): ("plant", "state"),
        ("plant", "control"): ("controller", "control"),
        ("state_logger", "data"): ("plant", "state"),
        ("control_logger", "data"): ("controller", "control"),
    }


def test_update_at_tk_reads_x_tk_and_its_control_acts_on_the_same_interval():
    config = MpcConfig(horizon=30)
    mpc = DdpMpcController(CartPoleModel(), config)
    loop = MakeClosedLoopDiagram(CartPoleTask(), mpc)
    x0 = np.array([0.0, 0.0, 0.3, 0.0])
    simulator = loop.create_simulator(x0)
    simulator.AdvanceTo(0.02)
    context = simulator.get_context()
    # The tick at t = 0 solved from x(0) with the cold-start guess ...
    offline = mpc._solver.solve(
        x0, config.initial_guess(), max_iterations=config.cold_start_iterations
    )
    applied = loop.logs(context)["control"]
    assert len(mpc.statistics.solve_ms) == 1
    assert applied[0] == pytest.approx(offline.controls[0, 0], abs=1e-12)
    assert mpc.get_control_output_port().Eval(mpc.GetMyContextFromRoot(context))[0] == applied[0]
    # ... and that control drove the plant over [0, 0.02): no tick of delay (Gym's Euler step).
    x_002 = loop.plant.GetMyContextFromRoot(context).get_continuous_state_vector().CopyToVector()
    np.testing.assert_allclose(x_002, offline.states[1], atol=1e-12)
    simulator.AdvanceTo(0.1)
    mpc_context = mpc.GetMyContextFromRoot(context)
    held = mpc.get_control_output_port().Eval(mpc_context)[0]
    assert held == mpc.get_plan(mpc_context)[0, 0]
    assert len(mpc.statistics.solve_ms) == 5  # ticks at 0, 0.02, ..., 0.08


@pytest.mark.slow
def test_closed_loop_swings_up_and_holds_from_20_hanging_starts():
    successes = 0
    for seed in range(20):
        mpc = DdpMpcController(CartPoleModel(), MpcConfig())
        loop = MakeClosedLoopDiagram(CartPoleTask(), mpc)
        simulator = loop.create_simulator(hanging_start(seed))
        simulator.AdvanceTo(8.0)
        logs = loop.logs(simulator.get_context())
        final = logs["state"][-1]
        assert np.all(np.isfinite(logs["state"])) and np.all(np.isfinite(logs["control"]))
        assert np.max(np.abs(logs["control"])) <= 10.0 + 1e-12
        assert abs(final[0]) < 2.4 and abs(np.degrees(wrap_angle(final[2]))) < 15.0
        successes += is_success(final)
    assert successes == 20


class NanInjector(LeafSystem):
    """Passes the state through, but replaces it by NaN inside a time window."""

    def __init__(self, start, stop):
        super().__init__()
        self.window = (start, stop)
        self.DeclareVectorInputPort("state_in", 4)
        self.DeclareVectorOutputPort("state", 4, self._calc)

    def _calc(self, context, output):
        value = self.get_input_port(0).Eval(context).copy()
        if self.window[0] <= context.get_time() < self.window[1]:
            value[:] = np.nan
        output.SetFromVector(value)


def test_non_finite_state_holds_last_finite_control_and_is_reported():
    builder = DiagramBuilder()
    source = builder.AddSystem(ConstantVectorSource([0.0, 0.0, 0.2, 0.0]))
    injector = builder.AddSystem(NanInjector(0.05, 0.11))
    mpc = builder.AddSystem(DdpMpcController(CartPoleModel(), MpcConfig(horizon=20)))
    builder.Connect(source.get_output_port(), injector.get_input_port(0))
    builder.Connect(injector.get_output_port(0), mpc.get_state_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.AdvanceTo(0.041)
    mpc_context = mpc.GetMyContextFromRoot(simulator.get_context())
    before = mpc.get_control_output_port().Eval(mpc_context)[0]
    simulator.AdvanceTo(0.101)  # ticks at 0.06, 0.08, 0.10 see NaN
    held = mpc.get_control_output_port().Eval(mpc_context)[0]
    assert np.isfinite(held) and held == before
    assert mpc.solve_statistics()["nonfinite_state_ticks"] == 3
    simulator.AdvanceTo(0.121)
    assert mpc.solve_statistics()["nonfinite_state_ticks"] == 3  # finite again: solving again


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"period": 0.0}, "period"),
        ({"horizon": 1}, "horizon"),
        ({"max_iterations_per_tick": 0}, "max_iterations_per_tick"),
        ({"force_limit": -1.0}, "force_limit"),
        ({"state_weights": (1.0, 1.0, 1.0)}, "state_weights"),
    ],
)
def test_out_of_range_config_raises_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        DdpMpcController(CartPoleModel(), MpcConfig(**kwargs))


def test_negative_model_mass_raises_naming_the_field():
    with pytest.raises(ValueError, match="cart_mass"):
        DdpMpcController(CartPoleModel(), MpcConfig(), np.array([-1.0, 0.1, 0.5, 9.8]))
    mpc = DdpMpcController(CartPoleModel(), MpcConfig(horizon=10))
    with pytest.raises(ValueError, match="cart_mass"):
        mpc.set_model_parameters(mpc.CreateDefaultContext(), cart_mass=-0.5)


class WrongSizeController(LeafSystem):
    def __init__(self, state_size, control_size):
        super().__init__()
        self.DeclareVectorInputPort("state", state_size)
        self.DeclareVectorOutputPort("control", control_size, lambda c, o: o.SetZero())


@pytest.mark.parametrize(
    "sizes, message",
    [((3, 1), "input port 'state' has size 3, expected 4"), ((4, 2), "'control' has size 2")],
)
def test_builder_rejects_wrong_port_sizes(sizes, message):
    with pytest.raises(ValueError, match=message):
        MakeClosedLoopDiagram(CartPoleTask(), WrongSizeController(*sizes))


def test_wrong_size_state_fixed_on_the_port_raises():
    mpc = DdpMpcController(CartPoleModel(), MpcConfig(horizon=10))
    context = mpc.CreateDefaultContext()
    with pytest.raises(RuntimeError, match="size"):
        mpc.get_state_input_port().FixValue(context, np.zeros(3))


def test_label_states_replays_the_closed_loop_commands_and_validates():
    # DAgger's relabelling: along the expert's own closed-loop trajectory, label_states
    # (a fresh context, cold start, then warm starts) commands what the loop commanded.
    config = MpcConfig(horizon=30)
    loop = MakeClosedLoopDiagram(CartPoleTask(), DdpMpcController(CartPoleModel(), config))
    simulator = loop.create_simulator(hanging_start(3))
    simulator.AdvanceTo(1.0)
    logs = loop.logs(simulator.get_context())
    states = logs["state"][: logs["control"].size]
    labels = DdpMpcController(CartPoleModel(), config).label_states(states)
    np.testing.assert_allclose(labels, logs["control"], rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match=r"states must have shape \(ticks, 4\)"):
        DdpMpcController(CartPoleModel(), config).label_states(np.zeros((5, 3)))


@pytest.mark.parametrize("catch_ticks, catches", [(2, True), (0, False)])
def test_a_hand_over_while_balancing_catches_the_pole_with_the_push_guesses(catch_ticks, catches):
    # A camera learner's state when it handed over while balancing (the pole one full turn
    # from 0, leaning and turning away): from no force and the sine pumps the DDP converges
    # to a plan that turns the pole a full circle; a 2-tick push either way catches it.
    start = np.array([0.36, -1.21, 6.24, 1.09])
    mpc = DdpMpcController(CartPoleModel(), MpcConfig(catch_guess_ticks=catch_ticks))
    assert len(mpc.config.restart_guesses()) == (5 if catch_ticks else 3)
    assert len(mpc.config.cold_start_guesses()) == 3
    loop = MakeClosedLoopDiagram(CartPoleTask(), mpc)
    simulator = loop.create_simulator(start)
    # The expert takes over here: its plan went stale while the learner drove (an idle tick
    # leaves has_plan -1; test_mpc_warm_start checks that).
    context = mpc.GetMyMutableContextFromRoot(simulator.get_mutable_context())
    context.get_mutable_discrete_state(mpc._solver_index).SetAtIndex(1, -1.0)
    simulator.AdvanceTo(1.2)
    angles = loop.logs(simulator.get_context())["state"][:, 2]
    turned = np.max(np.abs(wrap_angle(angles - start[2]) - (angles - start[2])))
    assert (np.max(np.abs(wrap_angle(angles))) < 0.5) == catches
    assert (turned > 1.0) != catches  # a full circle shows as a wrap of the angle change
    assert catches == (abs(wrap_angle(angles[-1])) < np.radians(15))


def test_catch_guess_ticks_is_checked():
    with pytest.raises(ValueError, match="catch_guess_ticks"):
        MpcConfig(catch_guess_ticks=-1).validate()
    with pytest.raises(ValueError, match="catch_guess_ticks"):
        MpcConfig(horizon=10, catch_guess_ticks=11).validate()
