"""The deployable switch's speed: its decision per tick and a learner episode with it.

* ``switch_decision_ms``: median wall time of one tick of the deployable study's switch: the
  recoverability monitor's update (the one-step residual, the tube's tracker and, every
  ``check_every`` ticks, the compiled forecast and its risk; the switch's comparison after it
  is a few scalar operations), over 8 s learner-only episodes of the deployable loop (the
  adaptive expert identifying the plant); ``switch_decision_mean_ms`` and
  ``switch_decision_p99_ms`` beside it, and ``switch_forecast_ms``, the median of the ticks
  that forecast.
* ``learner_episode_realtime_factor``: simulated over wall seconds of that episode, with the
  deployable switch; ``learner_episode_realtime_factor_plain_loop`` is the paper's loop
  (the policy's uncertainty, the told expert) in the same process, and
  ``learner_episode_realtime_factor_vs_plain_loop`` their ratio.

The policy is an untrained network of the main job's architecture (the cost does not depend
on the weights) unless a checkpoint is given.
"""

import numpy as np

from diagrams.experiments.cartpole_state import CartPoleStateConfig, assemble_rollout

EPISODE_S = 8.0
"""The episodes' length (s)."""


def benchmark_switch(model, episodes: int = 3) -> dict:
    """The keys above, for ``model`` (a trained policy network or an untrained one)."""
    config = CartPoleStateConfig()
    config.validate()
    hanging = np.array([0.0, 0.0, np.pi, 0.0])
    deployable = assemble_rollout(config, model, config.deployable.switch_loop, deployable=True)
    plain = assemble_rollout(config, model)
    monitor = deployable.loop.signal
    monitor.update_ms.clear()
    walls = {"deployable": [], "plain": []}
    for episode in range(episodes):
        for name, rollout in (("deployable", deployable), ("plain", plain)):
            result = rollout.run(hanging, EPISODE_S, arm_time=0.0, policy_seed=episode)
            walls[name].append(result.wall_s)
    ticks = np.array(monitor.update_ms)
    every = config.deployable.forecast.check_every
    forecasting = ticks[::every]  # each episode forecasts on its first tick, then every few
    realtime = {name: EPISODE_S / float(np.median(w)) for name, w in walls.items()}
    return {
        "switch_decision_ms": float(np.median(ticks)),
        "switch_decision_mean_ms": float(np.mean(ticks)),
        "switch_decision_p99_ms": float(np.percentile(ticks, 99)),
        "switch_forecast_ms": float(np.median(forecasting)),
        "learner_episode_realtime_factor": realtime["deployable"],
        "learner_episode_realtime_factor_plain_loop": realtime["plain"],
        "learner_episode_realtime_factor_vs_plain_loop": realtime["deployable"] / realtime["plain"],
    }
