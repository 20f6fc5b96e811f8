"""The deployable switch's speed: its decision per tick and a learner episode with it.

* ``switch_decision_ms``: median wall time of one tick of the deployable study's switch: the
  recoverability monitor's update (the one-step residual, the tube's tracker and, every
  ``check_every`` ticks, the compiled forecast and its risk; the switch's comparison after it
  is a few scalar operations), over 8 s learner-only episodes of the deployable loop (the
  adaptive expert identifying the plant); ``switch_decision_mean_ms`` and
  ``switch_decision_p99_ms`` beside it, and ``switch_forecast_ms``, the median of one forecast
  and its risk (the ticks that forecast).
* ``learner_episode_realtime_factor``: simulated over wall seconds of that episode, with the
  deployable switch; ``learner_episode_realtime_factor_plain_loop`` is the paper's loop
  (the policy's uncertainty, the told expert) in the same process, and
  ``learner_episode_realtime_factor_vs_plain_loop`` their ratio.

The policy is an untrained network of the main job's architecture (the cost does not depend
on the weights) unless a checkpoint is given.
"""

import numpy as np

from diagrams.algorithms.deployable_config import DeployableConfig
from diagrams.algorithms.loops import loop_boxes
from diagrams.hybrid import MakeHybridRollout
from diagrams.tasks.cartpole import CartPoleTask, gym_simulator_config
from systems.switch import SwitchConfig

EPISODE_S = 8.0
"""The episodes' length (s)."""


def deployable_loop(model, study: DeployableConfig):
    """The main job's deployable loop around ``model``: the study's switch and expert."""
    task = CartPoleTask()
    signal, switch = loop_boxes(task, study, study.switch_loop, model, SwitchConfig(), 0.02)
    return MakeHybridRollout(
        task,
        model,
        switch=switch,
        signal=signal,
        expert_model=study.expert_model,
        simulator_config=gym_simulator_config(),
    )


def benchmark_switch(model, episodes: int = 3) -> dict:
    """The keys above, for ``model`` (a trained policy network or an untrained one)."""
    study = DeployableConfig()
    hanging = np.array([0.0, 0.0, np.pi, 0.0])
    deployable = deployable_loop(model, study)
    plain = MakeHybridRollout(CartPoleTask(), model, simulator_config=gym_simulator_config())
    monitor = deployable.loop.signal
    monitor.update_ms.clear()
    monitor.forecast_ms.clear()
    walls = {"deployable": [], "plain": []}
    for episode in range(episodes):
        for name, rollout in (("deployable", deployable), ("plain", plain)):
            result = rollout.run(hanging, EPISODE_S, arm_time=0.0, policy_seed=episode)
            walls[name].append(result.wall_s)
    ticks = np.array(monitor.update_ms)
    realtime = {name: EPISODE_S / float(np.median(w)) for name, w in walls.items()}
    return {
        "switch_decision_ms": float(np.median(ticks)),
        "switch_decision_mean_ms": float(np.mean(ticks)),
        "switch_decision_p99_ms": float(np.percentile(ticks, 99)),
        "switch_forecast_ms": float(np.median(monitor.forecast_ms)),
        "learner_episode_realtime_factor": realtime["deployable"],
        "learner_episode_realtime_factor_plain_loop": realtime["plain"],
        "learner_episode_realtime_factor_vs_plain_loop": realtime["deployable"] / realtime["plain"],
    }
