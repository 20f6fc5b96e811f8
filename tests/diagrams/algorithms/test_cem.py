"""Algorithm 2 on real rollouts: truncated draws, data-driven start, determinism, resume."""

import functools
import json

import numpy as np
import pytest
from pydrake.common.yaml import yaml_dump_typed

from diagrams.algorithms.cem import CemConfig, draw_thresholds, initial_distribution, run_cem
from diagrams.algorithms.threshold import evaluate_thresholds, rollout_score
from diagrams.disturbances import parameter_change
from diagrams.experiments.cartpole_state import CartPoleStateConfig, build_rollout
from diagrams.imitation.demonstrations import DemonstrationConfig, collect_demonstrations
from diagrams.runtime.pool import RolloutPool
from diagrams.tasks.cartpole import CartPoleTask
from systems.control.mpc import MpcConfig
from systems.learning import BayesianMLPConfig, TrainingConfig, save_checkpoint
from systems.learning import train_bayesian_policy as train


def mass_score(pool, cart_mass):
    """CEM's score: rollouts in ``pool`` with the cart mass changing at t' (TINY_CEM's times)."""
    return rollout_score(pool, parameter_change("cart_mass", cart_mass, True), [0.2, 0.6], 1.5)


TINY_CEM = CemConfig(
    episodes=2,
    rollouts_per_episode=4,
    environments_per_episode=2,
    elite_count=2,
    min_successes=0,
    duration=1.5,
    disturbance_time_range=[0.2, 0.6],
)


@pytest.fixture(scope="module")
def factory(tmp_path_factory):
    """A real (small, briefly trained) policy checkpoint and the rollout factory for it."""
    demonstrations = collect_demonstrations(
        CartPoleTask(), DemonstrationConfig(episodes=2, duration=3.0), MpcConfig(), progress=False
    )
    result = train(
        BayesianMLPConfig(input_dim=5, output_dim=1, hidden_sizes=(16, 16)),
        demonstrations.observations,
        demonstrations.controls,
        TrainingConfig(max_epochs=5, patience=5),
        seed=0,
        progress=False,
    )
    path = tmp_path_factory.mktemp("policy") / "policy.pt"
    save_checkpoint(path, result.model)
    return functools.partial(build_rollout, str(path), yaml_dump_typed(CartPoleStateConfig()))


def test_draws_are_positive_and_follow_the_normal_above_zero():
    rng = np.random.default_rng(0)
    draws = draw_thresholds(1.0, 2.0, 20_000, rng)
    assert draws.shape == (20_000,) and np.all(draws > 0)
    # Truncated N(1, 2^2) at 0 has mean 1 + 2 * phi(0.5) / Phi(0.5) = 2.0468.
    assert draws.mean() == pytest.approx(2.0468, abs=0.05)
    with pytest.raises(ValueError, match="mass above 0"):
        draw_thresholds(-100.0, 1.0, 5, rng)


def test_initial_distribution_spans_the_quantiles():
    values = np.linspace(0.0, 10.0, 10_001)
    mu, sigma = initial_distribution(values, [0.5, 0.9])
    assert mu - sigma == pytest.approx(5.0) and mu + sigma == pytest.approx(9.0)


def test_bad_cem_config_raises_naming_the_field():
    with pytest.raises(ValueError, match="elite_count"):
        run_cem(None, CemConfig(elite_count=1), 1.0, 1.0)
    with pytest.raises(ValueError, match="ranking"):
        run_cem(None, CemConfig(ranking="best"), 1.0, 1.0)


def test_same_seed_same_history_for_one_and_two_workers(factory):
    with RolloutPool(factory, 1) as pool:
        serial = run_cem(mass_score(pool, 0.1), TINY_CEM, 5.0, 3.0, progress=False)
    with RolloutPool(factory, 2) as pool:
        parallel = run_cem(mass_score(pool, 0.1), TINY_CEM, 5.0, 3.0, progress=False)
    assert json.dumps(serial, sort_keys=True) == json.dumps(parallel, sort_keys=True)
    first = serial["episodes"][0]
    assert len(first["thresholds"]) == 4 and all(t > 0 for t in first["thresholds"])
    # Each threshold's reward is its mean over the episode's shared environments.
    rollout_rewards = np.array(first["rollout_rewards"])
    assert rollout_rewards.shape == (4, 2)
    np.testing.assert_allclose(first["rewards"], rollout_rewards.mean(axis=1))
    # Elite: highest reward first, equal rewards to the larger threshold.
    rewards, drawn = np.array(first["rewards"]), np.array(first["thresholds"])
    elite = sorted(drawn, key=lambda t: (-rewards[list(drawn).index(t)], -t))
    a, b = TINY_CEM.smoothing, TINY_CEM.sigma_smoothing
    assert first["mu"] == pytest.approx(a * np.mean(elite[:2]) + (1 - a) * 5.0)
    assert first["sigma"] == pytest.approx(b * np.std(elite[:2]) + (1 - b) * 3.0)


class InterruptingPool:
    """A real pool that raises KeyboardInterrupt on its ``after``-th map call (a kill)."""

    def __init__(self, pool, after):
        self.pool, self.calls, self.after = pool, 0, after

    def map(self, specs, desc=None):
        self.calls += 1
        if self.calls == self.after:
            raise KeyboardInterrupt
        return self.pool.map(specs, desc)


def test_interrupted_run_resumes_to_the_same_result(factory, tmp_path):
    with RolloutPool(factory, 1) as pool:
        reference = run_cem(mass_score(pool, 0.2), TINY_CEM, 5.0, 3.0, progress=False)
        checkpoint = tmp_path / "cem.json"
        with pytest.raises(KeyboardInterrupt):
            run_cem(
                mass_score(InterruptingPool(pool, 2), 0.2), TINY_CEM, 5.0, 3.0, checkpoint, False
            )
        saved = json.loads(checkpoint.read_text())
        assert len(saved["episodes"]) == 1  # episode 0 was checkpointed before the kill
        resumed_pool = InterruptingPool(pool, after=-1)
        resumed = run_cem(mass_score(resumed_pool, 0.2), TINY_CEM, 5.0, 3.0, checkpoint, False)
        assert resumed_pool.calls == 1  # only the missing episode ran
    assert json.dumps(resumed, sort_keys=True) == json.dumps(reference, sort_keys=True)


def test_evaluation_uses_common_random_numbers(factory):
    with RolloutPool(factory, 1) as pool:
        results, _ = evaluate_thresholds(
            pool,
            [float("inf"), 0.0, 0.0],
            2,
            parameter_change("cart_mass", 0.1, True),
            [0.2, 0.6],
            1.5,
            3,
            [False, False, True],
        )
    learner_only, handover_at_disturbance, expert_only = results
    assert learner_only["learner_share"] == 1.0 and learner_only["handover_fraction"] == 0.0
    assert handover_at_disturbance["learner_share"] < 0.1  # the first tick after t'
    assert 0.0 < handover_at_disturbance["median_handover_delay_s"] <= 0.02
    assert expert_only["learner_share"] == 0.0
    assert expert_only["median_handover_delay_s"] < -0.1  # handed over long before t'
    # Context switches count hand-overs from t' on: none for the expert alone.
    assert learner_only["context_switches"] == 0.0 and expert_only["context_switches"] == 0.0
    assert handover_at_disturbance["context_switches"] == 1.0
    assert expert_only["mean_expert_solves"] > handover_at_disturbance["mean_expert_solves"] > 0
    assert learner_only["mean_expert_solves"] == 0.0


def test_the_score_carries_the_objectives_value_and_keeps_the_paper_reward(factory):
    from diagrams.algorithms.objectives import constrained_objective

    with RolloutPool(factory, 1) as pool:
        family = parameter_change("cart_mass", 0.1, True)
        paper = rollout_score(pool, family, [0.2, 0.6], 1.5)([0.0, 1e9], [(0, 1)])
        constrained = rollout_score(pool, family, [0.2, 0.6], 1.5, constrained_objective(0.1))(
            [0.0, 1e9], [(0, 1)]
        )
    for plain, scored in zip(paper, constrained, strict=True):
        assert scored["paper_reward"] == plain["reward"] == plain["paper_reward"]
        penalty = 0.0 if scored["success"] else 10.0
        assert scored["reward"] == pytest.approx(scored["learner_share"] - penalty)


def test_elite_order_prefers_reward_then_the_larger_threshold():
    from diagrams.algorithms.cem import elite_order

    rewards = np.array([200.0, 206.0, 206.0, 150.0, 206.0])
    thresholds = np.array([50.0, 20.0, 35.0, 90.0, 30.0])
    # The plateau at 206 is ordered by threshold, largest first; then 200, then 150.
    assert elite_order(rewards, thresholds).tolist() == [2, 4, 1, 0, 3]


def test_traces_record_the_uncertainty_the_switch_compares():
    import torch

    from diagrams.hybrid import MakeHybridRollout
    from diagrams.runtime.pool import RolloutSpec, RolloutWorker
    from diagrams.tasks.cartpole import CartPoleTask
    from systems.learning import BayesianMLP
    from systems.policy import PolicyConfig
    from systems.switch import SwitchConfig

    torch.manual_seed(0)
    network = BayesianMLP(5, 1, hidden_sizes=(16, 16)).eval()
    spec = RolloutSpec(
        threshold=float("inf"),
        seed_words=(0, 1),
        disturbance=None,
        disturbance_time_range=(0.2, 0.3),
        duration=0.5,
        probes=("uncertainty_trace",),
    )
    traces = {}
    for name in ("total", "epistemic"):
        worker = RolloutWorker(
            lambda name=name: MakeHybridRollout(
                CartPoleTask(),
                network,
                PolicyConfig(num_samples=8),
                switch=SwitchConfig(uncertainty=name),
            )
        )
        outcome = worker(spec)
        traces[name] = np.asarray(outcome.uncertainty_trace)
        after = (traces[name][:, 0] >= outcome.disturbance_time) & (
            traces[name][:, 0] < outcome.disturbance_time + spec.uncertainty_window
        )
        assert outcome.mean_uncertainty_after == pytest.approx(traces[name][after, 1].mean())
    # Same rollout (never handed over), same masks: the epistemic part is below the total.
    np.testing.assert_array_equal(traces["total"][:, 0], traces["epistemic"][:, 0])
    assert bool((traces["epistemic"][:, 1] < traces["total"][:, 1]).all())
    assert bool((traces["epistemic"][:, 1] > 0).all())


def test_draws_respect_an_upper_bound_and_an_unbounded_search_draws_as_before():
    from diagrams.algorithms.cem import draw_thresholds

    bounded = draw_thresholds(0.9, 0.5, 5000, np.random.default_rng(1), upper=1.0)
    assert np.all((bounded > 0) & (bounded <= 1.0))
    free = draw_thresholds(0.9, 0.5, 50, np.random.default_rng(2))
    again = draw_thresholds(0.9, 0.5, 50, np.random.default_rng(2), upper=float("inf"))
    np.testing.assert_array_equal(free, again)
