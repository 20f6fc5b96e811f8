"""Every vector input port of every LeafSystem on the loop's path, fed NaN, +-inf and an absurd
finite value (1e300) under a Drake Simulator: nothing raises from inside the simulation, no
non-finite control leaves the expert, the switch, the DART box or reaches a plant's state, the
policy and the signal box report infinite uncertainty, and the switch hands over."""

import math

import numpy as np
import pytest
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
from pydrake.systems.framework import PortDataType

from diagrams.tasks.cartpole_camera import CartPoleCameraObservation
from systems.control.dart_noise import DartNoise
from systems.control.mpc import DdpMpcController, MpcConfig
from systems.learning import BayesianMLP
from systems.model_surprise import ModelSurpriseSignal
from systems.observation import StateFeatureObservation
from systems.plants.bicycle import BicyclePlant
from systems.plants.cartpole import CartPoleModel, CartPoleParams, CartPolePlant
from systems.policy import BayesianPolicy, PolicyConfig
from systems.switch import EXPERT, LEARNER, SwitchConfig, UncertaintySwitch

FAULTS = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf, "absurd": 1e300}
NOMINAL = {
    "state": [0.1, 0.0, 0.2, 0.0],
    "control": [1.0],
    "learner_control": [1.0],
    "expert_control": [2.0],
    "uncertainty": [0.1, 0.05, 0.05],
    "enable": [1.0],
}


def _systems() -> dict:
    model = CartPoleModel(CartPoleParams())
    network = BayesianMLP(5, 1, hidden_sizes=(8, 8)).eval()
    return {
        "switch": lambda: UncertaintySwitch(SwitchConfig()),
        "expert": lambda: DdpMpcController(model, MpcConfig()),
        "cartpole_plant": CartPolePlant,
        "bicycle_plant": BicyclePlant,
        "policy": lambda: BayesianPolicy(network, 5, PolicyConfig()),
        "state_observation": lambda: StateFeatureObservation(4, (2,)),
        "surprise_signal": lambda: ModelSurpriseSignal(model, 0.02),
        "dart_noise": lambda: DartNoise(0.02, 1.0),
        "camera_observation": CartPoleCameraObservation,
    }


def _cases():
    for name, make in _systems().items():
        system = make()
        for index in range(system.num_input_ports()):
            port = system.get_input_port(index)
            if port.get_data_type() == PortDataType.kVectorValued and port.get_name() != "enable":
                for fault in FAULTS:
                    yield pytest.param(
                        name, port.get_name(), fault, id=f"{name}-{port.get_name()}-{fault}"
                    )


def _run(name: str, faulty: str, value: float):
    system = _systems()[name]()
    context = system.CreateDefaultContext()
    for index in range(system.num_input_ports()):
        port = system.get_input_port(index)
        if port.get_data_type() != PortDataType.kVectorValued:
            continue
        nominal = np.array(NOMINAL.get(port.get_name(), []), dtype=float)
        if nominal.size != port.size():
            nominal = np.full(port.size(), 0.1)
        if port.get_name() == faulty:
            nominal[0] = value
        port.FixValue(context, nominal)
    simulator = Simulator(system, context)
    # Fixed steps: an error-controlled integrator stalls on a NaN derivative (a hang, not a
    # failure, if a plant let one through).
    ResetIntegratorFromFlags(simulator, "runge_kutta2", 0.01)
    simulator.AdvanceTo(0.1)  # five control ticks
    outputs = {}
    for index in range(system.num_output_ports()):
        port = system.get_output_port(index)
        if port.get_data_type() == PortDataType.kVectorValued:
            outputs[port.get_name()] = np.asarray(port.Eval(simulator.get_context()))
    return outputs


CONTROLS = {"expert", "switch", "dart_noise"}
PLANTS = {"cartpole_plant", "bicycle_plant"}


@pytest.mark.parametrize("name, port, fault", list(_cases()))
def test_a_fault_at_any_port_is_contained(name, port, fault):
    outputs = _run(name, port, FAULTS[fault])
    finite = math.isfinite(FAULTS[fault])
    if name in CONTROLS:
        assert np.all(np.isfinite(outputs["control"]))
    if name in PLANTS:
        assert np.all(np.isfinite(outputs["state"]))
    if name == "switch" and port in ("learner_control", "uncertainty") and not finite:
        assert outputs["mode"][0] == EXPERT
    if name == "switch" and port == "expert_control":
        assert outputs["mode"][0] == LEARNER and outputs["control"][0] == 1.0
    if name == "policy":
        assert np.all(np.isinf(outputs["uncertainty"]))  # absurd too: beyond float32
    if name == "surprise_signal" and not finite:
        assert math.isinf(outputs["uncertainty"][0])  # what the switch compares
    if name == "camera_observation" and not finite:
        assert np.all(np.isnan(outputs["observation"]))  # the policy then reports inf


@pytest.mark.parametrize("fault", ["nan", "inf", "-inf"])
def test_the_switch_never_passes_a_non_finite_expert_control_while_the_expert_drives(fault):
    system = UncertaintySwitch(SwitchConfig())
    context = system.CreateDefaultContext()
    system.GetInputPort("learner_control").FixValue(context, [math.nan])  # hands over
    system.GetInputPort("expert_control").FixValue(context, [FAULTS[fault]])
    system.GetInputPort("uncertainty").FixValue(context, [math.inf] * 3)
    simulator = Simulator(system, context)
    simulator.AdvanceTo(0.1)
    assert system.GetOutputPort("mode").Eval(simulator.get_context())[0] == EXPERT
    assert np.all(np.isfinite(system.GetOutputPort("control").Eval(simulator.get_context())))
