"""The camera decision's latency, timed (``safe-mpc-benchmark --sections vision``).

One decision: a new state on the camera box's input (so the renderer runs), the stacked
observation evaluated, then ``BayesianPolicy.predict`` under the job's scheme and the others,
interleaved on the same states in the same process; the keys are listed in
``diagrams.experiments.benchmark``'s docstring.
"""

import time
from pathlib import Path

import numpy as np

from diagrams.tasks.cartpole import CartPoleTask


def fitted_novelty(model, states: np.ndarray, camera, dims: int):
    """A ``FeatureNovelty`` of ``model``'s trunk on the camera's stacks of ``states`` (at most
    ``dims`` directions, fewer than the stacks), fitted as the job fits its own."""
    from diagrams.experiments.vision.perception import fit_novelty

    context = camera.CreateDefaultContext()
    observations = []
    for state in states:
        camera.GetInputPort("state").FixValue(context, state)
        observations.append(camera.GetOutputPort("observation").Eval(context))
    shape = (len(states), *camera.observation_shape)
    frames = np.asarray(observations, dtype=np.float32).reshape(shape)
    return fit_novelty(model, [frames], max(1, min(dims, len(states) - 1)), len(states))["model"]


def decision_settings(model, vision_config, states: np.ndarray, camera, perception: bool) -> dict:
    """The experiment's policy settings for the decision benchmark, per scheme (K = 32 where
    it samples): ``head`` and ``full`` always, ``mean`` where the signal is the features'
    novelty (it samples nothing). Full MC samples the trunk, so it reports the state's
    variances where the others report the features' novelty; a model without a novelty gets
    one fitted on ``states``' frames, so that its decision costs what the job's does."""
    from systems.policy import PolicyConfig

    uncertainty_of = vision_config.policy.uncertainty_of if perception else "control"
    if uncertainty_of == "novelty" and getattr(model, "novelty", None) is None:
        model.set_novelty(fitted_novelty(model, states, camera, vision_config.learner.novelty_dims))
    sources = {"head": uncertainty_of, "mean": uncertainty_of}
    sources["full"] = "state" if uncertainty_of == "novelty" else uncertainty_of
    schemes = ("mean", "head", "full") if uncertainty_of == "novelty" else ("head", "full")
    return {
        scheme: PolicyConfig(num_samples=32, sampling=scheme, uncertainty_of=sources[scheme])
        for scheme in schemes
    }


def _vision_model(checkpoint: str | None):
    import torch

    from diagrams.experiments.vision.config import CartPoleVisionConfig
    from diagrams.experiments.vision.learners import untrained_learner
    from systems.learning import load_checkpoint

    if checkpoint and Path(checkpoint).exists():
        return load_checkpoint(checkpoint)[0], checkpoint
    torch.manual_seed(0)
    model = untrained_learner(CartPoleVisionConfig())
    return model, f"untrained {type(model).__name__} of the vision experiment's default learner"


def _decision_times(policies: dict, states, state_port, observation_port, context) -> dict:
    """Median (and p90) ms of render and stack plus each policy's decision, per key of
    ``policies``, on the same states with the policies interleaved (machine drift falls on
    all of them alike); ``vision_render_and_stack_ms`` is the render and stack alone."""
    times = {key: [] for key in ("vision_render_and_stack_ms", *policies)}
    for index, state in enumerate(states):
        start = time.perf_counter()
        state_port.FixValue(context, state)
        observation = observation_port.Eval(context)
        render = (time.perf_counter() - start) * 1e3
        decisions = {}
        for key, policy in policies.items():
            start = time.perf_counter()
            policy.predict(observation)
            decisions[key] = render + (time.perf_counter() - start) * 1e3
        if index >= 10:  # the first calls warm the renderer and torch up
            times["vision_render_and_stack_ms"].append(render)
            for key, value in decisions.items():
                times[key].append(value)
    results = {key: float(np.median(values)) for key, values in times.items()}
    for key in policies:
        results[f"{key.removesuffix('_ms')}_p90_ms"] = float(np.percentile(times[key], 90))
    return results


def benchmark_vision(
    checkpoint: str | None = "results/cartpole_vision/policy.pt", repeats: int = 100
) -> dict:
    """Camera decision latency (render + stack + the policy's pass) per scheme; episode speed.

    One decision: a new state on the camera box's input (so the renderer runs), the stacked
    observation evaluated, then ``BayesianPolicy.predict`` under the job's scheme
    (``vision_decision_ms``), the fast MC scheme (``head``, K = 32, stacked and member after
    member) and full MC (``vision_decision_full_mc_ms``), on the same states in the same
    process. The realtime factor is simulated over wall seconds of 8 s learner-only episodes
    of the full hybrid diagram with the camera in the loop, under the job's scheme.
    """
    from diagrams.experiments.vision.config import CartPoleVisionConfig
    from diagrams.hybrid import MakeHybridRollout
    from diagrams.tasks.cartpole_camera import CartPoleCameraObservation
    from systems.policy import BayesianPolicy

    vision_config = CartPoleVisionConfig()
    camera_config = vision_config.camera
    model, source = _vision_model(checkpoint)
    perception = getattr(model, "perception", None)
    camera = CartPoleCameraObservation(camera_config)
    context = camera.CreateDefaultContext()
    state_port = camera.GetInputPort("state")
    observation_port = camera.GetOutputPort("observation")
    shape = camera.observation_shape
    size = int(np.prod(shape))
    rng = np.random.default_rng(0)
    states = np.column_stack(
        [
            rng.uniform(-1.5, 1.5, repeats + 10),
            rng.normal(size=repeats + 10),
            rng.uniform(-np.pi, np.pi, repeats + 10),
            rng.normal(size=repeats + 10),
        ]
    )
    results: dict = {
        "vision_model": source,
        "vision_num_samples": 32,
        "vision_perception_members": len(getattr(perception, "members", [perception])),
    }
    settings = decision_settings(model, vision_config, states, camera, perception is not None)
    scheme = vision_config.policy.sampling if vision_config.policy.sampling in settings else "head"
    results["vision_decision_scheme"] = scheme
    fast = {  # interleaved, the job's first (right after the render, as in the loop)
        "vision_decision_ms": BayesianPolicy(model, size, settings[scheme], shape),
        "vision_decision_head_ms": BayesianPolicy(model, size, settings["head"], shape),
        "vision_decision_members_in_turn_ms": BayesianPolicy(
            model, size, settings["head"], shape, reference_sampling=True
        ),
    }  # full MC on its own (its 32 whole passes would evict their caches)
    full = {"vision_decision_full_mc_ms": BayesianPolicy(model, size, settings["full"], shape)}
    for policies in (fast, full):
        results |= _decision_times(policies, states, state_port, observation_port, context)
    results["vision_head_vs_full_mc_speedup"] = (
        results["vision_decision_full_mc_ms"] / results["vision_decision_head_ms"]
    )
    results["vision_decision_vs_head_ratio"] = (
        results["vision_decision_ms"] / results["vision_decision_head_ms"]
    )
    results["vision_decision_stacked_vs_in_turn_ratio"] = (
        results["vision_decision_head_ms"] / results["vision_decision_members_in_turn_ms"]
    )
    rollout = MakeHybridRollout(
        CartPoleTask(),
        model,
        settings[scheme],
        observation=CartPoleCameraObservation(camera_config),
        observation_shape=shape,
    )
    walls = [
        rollout.run(np.array([0.0, 0.0, np.pi, 0.0]), 8.0, policy_seed=i).wall_s for i in range(3)
    ]
    results["vision_episode_realtime_factor"] = float(8.0 / np.median(walls))
    return results
