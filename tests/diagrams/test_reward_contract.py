"""The rollout's reward to the step: Algorithm 2's +1 per learner step from ``t'`` on, plus ``T``.

A scripted learner (a LeafSystem with the ``BayesianPolicy``'s ports and timing) reports zero
uncertainty until a set time and a large one after it, so the real ``UncertaintySwitch`` hands
over at a known tick and the learner's step count after ``t'`` is known exactly. The plant, the
DDP expert, the switch and the Simulator are the project's own.

Timing (the ``BayesianPolicy``'s): the learner's outputs are discrete state updated at each tick
``t_j``; the switch's update at ``t_k`` reads the value stored at ``t_{k-1}``. With the
uncertainty large from the tick at ``RISE_TIME`` (0.60) on, the switch latches at 0.62, so the
learner drives the ticks in ``[t', 0.62)``.
"""

import math

import numpy as np
import pytest
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

from diagrams.disturbances import NoDisturbance, PlantParameterChange
from diagrams.hybrid import HybridRollout
from diagrams.tasks.cartpole import CartPoleTask
from systems.control.mpc import DdpMpcController, MpcConfig
from systems.plants.cartpole import CartPoleModel
from systems.switch import EXPERT, LEARNER, SwitchConfig, UncertaintySwitch

PERIOD = 0.02
RISE_TIME = 0.59  # the first tick at or after it, 0.60, stores the large uncertainty
HANDOVER_TIME = 0.62  # the switch reads the 0.60 value at the next tick
THRESHOLD = 1.0  # between the two uncertainty levels (0 and 100)
DURATION = 1.0
T_STEPS = round(DURATION / PERIOD)  # 50

UPRIGHT_AT_REST = np.zeros(4)  # an equilibrium: zero force holds it, the expert keeps it
HANGING_AT_REST = np.array([0.0, 0.0, math.pi, 0.0])  # no swing-up fits in the 0.38 s left


class ScriptedLearner(LeafSystem):
    """A learner with the ``BayesianPolicy``'s ports, timing and hooks, but a scripted output.

    Input ``observation`` (``size``); outputs ``control`` (1) and ``uncertainty`` (3), discrete
    state updated every ``period`` from ``t = 0``: the control is always ``force``, the three
    uncertainties are 0 before ``rise_time`` and ``high`` from it on. ``set_seed`` and
    ``decision_ms`` are what ``HybridRollout`` and ``RolloutWorker`` use.
    """

    def __init__(
        self,
        size: int,
        rise_time: float,
        force: float = 0.0,
        high: float = 100.0,
        period: float = PERIOD,
    ) -> None:
        super().__init__()
        self.rise_time, self.force, self.high = rise_time, force, high
        self.decision_ms: list[float] = []
        self.DeclareVectorInputPort("observation", size)
        self._seed_index = self.DeclareNumericParameter(BasicVector([0.0]))
        self._control_index = self.DeclareDiscreteState(1)
        self._uncertainty_index = self.DeclareDiscreteState(3)
        self.DeclareStateOutputPort("control", self._control_index)
        self.DeclareStateOutputPort("uncertainty", self._uncertainty_index)
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)

    def set_seed(self, context, seed: int) -> None:
        """Stores the seed (the script draws nothing)."""
        context.get_mutable_numeric_parameter(self._seed_index).SetAtIndex(0, float(seed))

    def _update(self, context, discrete_state) -> EventStatus:
        level = self.high if context.get_time() >= self.rise_time else 0.0
        discrete_state.get_mutable_vector(self._control_index).SetAtIndex(0, self.force)
        discrete_state.get_mutable_vector(self._uncertainty_index).SetFromVector([level] * 3)
        self.decision_ms.append(0.0)
        return EventStatus.Succeeded()


@pytest.fixture(scope="module")
def rollout():
    """The hybrid loop of the cart-pole task with the scripted learner and the DDP expert."""
    task = CartPoleTask()
    observation = task.make_state_observation()
    learner = ScriptedLearner(observation.GetOutputPort("observation").size(), RISE_TIME)
    return HybridRollout(
        task,
        learner,
        DdpMpcController(CartPoleModel(), MpcConfig()),
        UncertaintySwitch(SwitchConfig()),
        observation,
        period=PERIOD,
    )


def disturbance_at(kind: str, time: float):
    """The disturbance of kind ``kind`` at ``time`` (both start the reward at ``time``)."""
    if kind == "none":
        return NoDisturbance(time=time)
    return PlantParameterChange(time=time, values={"cart_mass": 0.3}, expert_knows=True)


# (t', k, steps from t' to T). t' = 0.51 (between ticks): the learner drives 0.52, ..., 0.60,
# k = 5, of the 24 ticks 0.52, ..., 0.98. t' = 0.50 (a tick): the tick at t' counts too,
# 0.50, ..., 0.60, k = 6, of 25.
CASES = [(0.51, 5, 24), (0.50, 6, 25)]


@pytest.mark.parametrize("kind", ["none", "parameter_change"])
@pytest.mark.parametrize("disturbance_time, k, steps_after", CASES)
def test_success_earns_k_learner_steps_plus_T(rollout, kind, disturbance_time, k, steps_after):
    result = rollout.run(
        UPRIGHT_AT_REST,
        DURATION,
        threshold=THRESHOLD,
        disturbance=disturbance_at(kind, disturbance_time),
    )
    assert result.handover_time == pytest.approx(HANDOVER_TIME, abs=1e-9)
    assert result.success
    assert result.learner_steps_after_disturbance == k
    assert result.reward == float(k + T_STEPS)
    # Every step from t' to T ran; the learner drove the first k of them, then the expert.
    assert result.steps_after_disturbance == steps_after
    times = result.logs["time"][: result.logs["mode"].size]
    np.testing.assert_array_equal(result.logs["mode"][times < HANDOVER_TIME - 1e-9], LEARNER)
    np.testing.assert_array_equal(result.logs["mode"][times > HANDOVER_TIME - 1e-9], EXPERT)


@pytest.mark.parametrize("kind", ["none", "parameter_change"])
@pytest.mark.parametrize("disturbance_time, k, steps_after", CASES)
def test_failure_earns_the_k_learner_steps_only(rollout, kind, disturbance_time, k, steps_after):
    result = rollout.run(
        HANGING_AT_REST,
        DURATION,
        threshold=THRESHOLD,
        disturbance=disturbance_at(kind, disturbance_time),
    )
    assert result.handover_time == pytest.approx(HANDOVER_TIME, abs=1e-9)
    assert not result.success
    assert result.logs["time"][-1] == pytest.approx(DURATION)  # a failure at T, not an early end
    assert result.learner_steps_after_disturbance == k
    assert result.steps_after_disturbance == steps_after
    assert result.reward == float(k)
