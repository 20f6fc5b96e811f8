"""Speed benchmarks, written to ``benchmark.json`` (medians, and ratios to in-process baselines).

Each section adds its keys to the file (existing keys from other sections are kept):

* ``mpc_update_ms``: median wall time of one ``DdpMpcController`` periodic update (the whole
  event: read the state, shift the plan, DDP iterations, write the state) along closed-loop
  swing-ups, keyed ``"N{horizon}_K{iterations}"``; cold-start ticks are excluded.
* ``mpc_update_p90_ms``: the same, 90th percentile.
* ``mpc_profile_N100_K1_ms``: where one N = 100, K = 1 iteration spends its time.
* ``ddp_jacobian_batched_speedup``: per-knot ``ToAutoDiffXd()`` system Jacobians
  (``SystemEulerDiscretization``) over one batched ``InitializeAutoDiff`` evaluation of the
  whole horizon (``EulerDiscretization``), same trajectory, same process.
* ``ddp_solve_N50_one_iteration_ms`` / ``ddp_compiled_vs_interpreted_ratio``: one warm-started
  N = 50 iteration of the expert's solver with its numba kernels (``systems.control.ddp_compiled``)
  and with the interpreted reference loops (``DdpOptions.compiled = False``), interleaved.

* ``expert_tick``: per expert (``expert``, the project's; ``fixed_one_iteration``, the
  paper's real-time iteration), the median, p90, p99 and max wall time of a tick, the share of
  ticks over the control period, and DDP iterations per tick, on the same seeded trials of the
  main job's episode (cart mass told at t'), interleaved; ``expert_tick_median_ratio``: their
  medians' ratio.
* ``ddp_jacobians_N50_us``: median of one ``EulerDiscretization.jacobians`` call along an
  N = 50 cart-pole plan, from one ``AutoDiffXd`` evaluation (``autodiff``) and from the kernel
  compiled from Drake's symbolic derivatives (``compiled``, ``systems.control.symbolic_jacobians``);
  ``ddp_jacobians_compiled_speedup`` is their ratio.
* ``ddp_solve_N50_one_iteration_jacobians_ms``: one warm-started N = 50 iteration of the
  expert's compiled solver with either kind of Jacobian, interleaved;
  ``ddp_jacobians_compiled_vs_autodiff_iteration_ratio`` is compiled over autodiff.
* ``ddp_jacobians_compile_s``: what deriving and compiling the cart-pole kernel took, once per
  process.
* ``expert_cost_us``: one DDP iteration's cost calls on an N = 50 plan (the trajectory's total,
  the running and the terminal derivatives), with the compiled state terms (``compiled``, what
  the expert runs) and the numpy expressions they equal bit for bit (``numpy``), interleaved;
  ``expert_cost_numpy_vs_compiled_ratio`` is their ratio.

* ``policy_decision_ms``: median of one ``BayesianPolicy`` decision (K = 50 MC samples in one
  batched pass, the default 2 x 256 BayesianMLP), observation to (control, uncertainty).
* ``mc_batched_speedup``: K = 50 sequential forward passes over one batched pass, same model,
  same process (``mc_predict_sequential`` / ``mc_predict``).
* ``mc_bound_ms`` / ``mc_unbound_vs_bound_ratio``: the batched pass bound to its model once
  (``MonteCarloDropout``, what the policy runs) and ``mc_predict``'s per-call lookups over it.
* ``mc_layered_ms`` / ``mc_layered_vs_fused_ratio``: the bound pass layer by layer
  (``MonteCarloDropout(model, fused=False)``) and over the fused one the policy runs
  (``FusedMLPSampler``: every mask drawn and formed at once; the same numbers), interleaved.
* ``switch_decision_ms`` (with its mean, p99 and forecasting ticks),
  ``learner_episode_realtime_factor`` (with the deployable switch) and
  ``learner_episode_realtime_factor_plain_loop`` (the paper's loop, same process):
  ``diagrams.experiments.switching.benchmark``.

* ``vision_decision_ms``: median of one camera decision as the job decides
  (``vision_decision_scheme``, the job's ``PolicyConfig.sampling``): a new state rendered
  (``RenderEngineVtk``, EGL) and stacked, then the policy's pass, the perception members side
  by side (``StackedPerceptionSampler``). The job's default is the deterministic pass
  (``"mean"``: trunk and head once, every dropout off), its signal the features' novelty.
* ``vision_decision_head_ms`` / ``vision_decision_vs_head_ratio``: the same decision with the
  fast Monte-Carlo scheme (K = 32 samples, the trunk once and MC over the dropout head,
  ``"head"``), interleaved with the job's on the same states, and the job's over it.
* ``vision_decision_members_in_turn_ms`` / ``vision_decision_stacked_vs_in_turn_ratio``: the
  fast MC scheme member after member (``mc_predict_head``, the reference pass), interleaved
  with the stacked one on the same states, and the stacked over it.
* ``vision_decision_full_mc_ms``: the same decision with full MC dropout (32 whole passes).
* ``vision_head_vs_full_mc_speedup``: full MC over the fast MC scheme (same states, same
  process).
* ``vision_episode_realtime_factor``: simulated over wall seconds of an 8 s learner-only episode
  with the camera in the loop.
* ``vision_perception_members``: the perception ensemble's size (the fast scheme runs that
  many convolutional trunks once each; full MC deals its 32 passes among the members).

* ``vision_ensemble_trunk_batch{1,32}_ms``: the perception ensemble's trunks on one
  observation and on 32, looped over the members (``loop``, what the policy runs) and batched
  with ``torch.func`` (``batched``, ``PerceptionEnsemble.batched_features``), interleaved;
  ``..._batched_vs_loop_ratio`` is batched over loop, ``..._max_abs_difference`` their largest
  difference.

* ``vision_train_step_ms`` (with its per-sample time, counted GFLOP/s and the
  ``channels_last`` step beside it): ``diagrams.experiments.vision.benchmark``.

* ``drive_mpc_update_ms``, ``drive_render_ms``, ``drive_expert_realtime_factor`` (and their
  baselines): the driving expert's tick, camera frame and loop
  (``diagrams.experiments.driving.benchmark``).

The policy section times an untrained network of the experiment's architecture (the cost does
not depend on the weights), or ``--checkpoint`` if given; the vision section uses
``results/cartpole_vision/policy.pt`` if it exists, else an untrained learner of the
experiment's default architecture (``vision_model`` says which).

Everything runs on one core (the process is pinned to CPU 0, one torch thread).
Run ``safe-mpc-benchmark [--output benchmark.json] [--sections mpc]``.
"""

import argparse
import functools
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from diagrams.algorithms.expert_trials import (
    ExpertWorker,
    fixed_one_iteration_expert,
    make_expert_rollout,
)
from diagrams.builders import MakeClosedLoopDiagram
from diagrams.disturbances import ParameterChangeFamily
from diagrams.experiments.driving.benchmark import benchmark_driving
from diagrams.experiments.switching.benchmark import benchmark_switch
from diagrams.experiments.vision.benchmark import benchmark_vision_training
from diagrams.experiments.vision.decision_benchmark import benchmark_vision
from diagrams.expert_models import ExpertConfig, IdentifiedModel, is_told
from diagrams.runtime.outputs import write_json
from diagrams.runtime.pool import RolloutSpec
from diagrams.tasks.cartpole import CartPoleTask
from systems.control.adaptive_expert import AdaptiveExpert
from systems.control.ddp import DdpSolver
from systems.control.discretization import EulerDiscretization, SystemEulerDiscretization
from systems.control.mpc import DdpMpcController, MpcConfig
from systems.control.symbolic_jacobians import build_times, compile_jacobians
from systems.plants.cartpole import CartPoleModel, CartPoleParams, CartPolePlant, cartpole_dynamics

MPC_SETTINGS = ((50, 1), (100, 1), (100, 2))
"""(horizon, iterations per tick) pairs timed: the default and two longer horizons."""


def pin_to_one_core() -> None:
    """Pins this process to one CPU and one thread for numpy/torch."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


def _interleaved_ms(functions, repeats: int) -> list[float]:
    """Each function's median wall time (ms), the functions called in turn ``repeats`` times
    (so a change of machine load falls on all of them alike)."""
    times = [[] for _ in functions]
    for _ in range(repeats):
        for function, record in zip(functions, times, strict=True):
            start = time.perf_counter()
            function()
            record.append((time.perf_counter() - start) * 1e3)
    return [float(np.median(record)) for record in times]


def _median_time_ms(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append((time.perf_counter() - start) * 1e3)
    return float(np.median(times))


def benchmark_mpc(episodes: int = 3, duration: float = 4.0) -> dict:
    """Closed-loop MPC update times, a profile of one iteration and the autodiff speedup."""
    results: dict = {"mpc_update_ms": {}, "mpc_update_p90_ms": {}}
    for horizon, iterations in MPC_SETTINGS:
        times: list[float] = []
        for episode in range(episodes):
            rng = np.random.default_rng(episode)
            x0 = np.array([rng.uniform(-0.2, 0.2), 0.0, np.pi + rng.uniform(-0.1, 0.1), 0.0])
            mpc = DdpMpcController(
                CartPoleModel(), MpcConfig(horizon=horizon, max_iterations_per_tick=iterations)
            )
            loop = MakeClosedLoopDiagram(CartPoleTask(), mpc)
            simulator = loop.create_simulator(x0)
            simulator.AdvanceTo(duration)
            times.extend(mpc.statistics.update_ms[1:])  # the first tick is the cold start
        key = f"N{horizon}_K{iterations}"
        results["mpc_update_ms"][key] = float(np.median(times))
        results["mpc_update_p90_ms"][key] = float(np.percentile(times, 90))

    # Profile one warm-started N = 100 iteration along a converged swing-up plan.
    config = MpcConfig(horizon=100)
    parameters = CartPoleParams().as_vector()
    model = EulerDiscretization(
        lambda x, u: cartpole_dynamics(x, u[0], parameters), 4, 1, config.period
    )
    solver = DdpSolver(model, config.make_cost(), [-10.0], [10.0], config.ddp)
    x0 = np.array([0.0, 0.0, np.pi, 0.0])
    plan = solver.solve(x0, config.initial_guess(), max_iterations=200)
    states, controls = plan.states, plan.controls
    backward = solver._backward(states, controls, 1e-6)
    repeats = 200
    jacobians = _median_time_ms(lambda: model.jacobians(states[:-1], controls), repeats)
    cost_derivatives = _median_time_ms(
        lambda: solver.cost.running_derivatives(states[:-1], controls), repeats
    )
    backward_total = _median_time_ms(lambda: solver._backward(states, controls, 1e-6), repeats)
    forward = _median_time_ms(
        lambda: solver._forward(x0, states, controls, backward[0], backward[1], 1.0), repeats
    )
    rollout = _median_time_ms(lambda: solver.rollout(x0, controls), repeats)
    results["mpc_profile_N100_K1_ms"] = {
        "initial_rollout": rollout,
        "autodiff_jacobians": jacobians,
        "cost_derivatives": cost_derivatives,
        "backward_recursion": backward_total - jacobians - cost_derivatives,
        "forward_pass_one_step_size": forward,
    }

    # The expert's own solver: one warm-started N = 50 iteration with the compiled kernels
    # against the interpreted reference loops, interleaved in this process.
    expert = DdpMpcController(CartPoleModel(), MpcConfig())
    solver50 = expert.solver
    plan50 = solver50.solve(x0, expert.config.initial_guess(), max_iterations=30)
    shifted = np.concatenate([plan50.controls[1:], plan50.controls[-1:]])
    solve_times: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(repeats):
        for compiled in (False, True):
            solver50.options.compiled = compiled
            start = time.perf_counter()
            solver50.solve(
                plan50.states[1], shifted, max_iterations=1, regularization=plan50.regularization
            )
            solve_times[compiled].append((time.perf_counter() - start) * 1e3)
    solver50.options.compiled = True
    compiled_ms = float(np.median(solve_times[True]))
    interpreted_ms = float(np.median(solve_times[False]))
    results["ddp_solve_N50_one_iteration_ms"] = {
        "compiled": compiled_ms,
        "interpreted": interpreted_ms,
    }
    results["ddp_compiled_vs_interpreted_ratio"] = compiled_ms / interpreted_ms

    plant = CartPolePlant()
    per_knot = SystemEulerDiscretization(plant, plant.CreateDefaultContext(), config.period)
    per_knot_ms = _median_time_ms(lambda: per_knot.jacobians(states[:-1], controls), 20)
    results["ddp_jacobian_per_knot_system_ms"] = per_knot_ms
    results["ddp_jacobian_batched_ms"] = jacobians
    results["ddp_jacobian_batched_speedup"] = per_knot_ms / jacobians
    return results


def _cost_calls(cost, plan, time_step: float, repeats: int) -> dict:
    """One iteration's cost calls, compiled and in numpy (the same values), interleaved."""
    states, controls = plan.states, plan.controls

    def iteration() -> None:
        cost.total(states, controls, time_step)
        cost.running_derivatives(states[:-1], controls)
        cost.terminal_derivatives(states[-1])

    def with_numpy() -> None:
        cost._state_terms = cost._numpy_terms  # shadows the method on this instance
        try:
            iteration()
        finally:
            del cost._state_terms

    compiled_ms, numpy_ms = _interleaved_ms([iteration, with_numpy], 5 * repeats)
    return {
        "expert_cost_us": {"compiled": 1e3 * compiled_ms, "numpy": 1e3 * numpy_ms},
        "expert_cost_numpy_vs_compiled_ratio": numpy_ms / compiled_ms,
    }


def benchmark_jacobians(repeats: int = 200) -> dict:
    """Autodiff against compiled symbolic Jacobians: the call alone and one DDP iteration."""
    expert = DdpMpcController(CartPoleModel(), MpcConfig())
    solver, dynamics = expert.solver, expert.solver.dynamics
    kernel = compile_jacobians(expert.model, dynamics.parameters)
    build_s = build_times()[(CartPoleModel, 4, 1, 4)]
    x0 = np.array([0.0, 0.0, np.pi, 0.0])
    plan = solver.solve(x0, expert.config.initial_guess(), max_iterations=30)
    states, controls = plan.states[:-1], plan.controls
    dynamics.compiled_jacobians = kernel
    autodiff_us = 1e3 * _median_time_ms(
        lambda: dynamics.jacobians(states, controls, compiled=False), repeats
    )
    compiled_us = 1e3 * _median_time_ms(lambda: dynamics.jacobians(states, controls), 20 * repeats)
    # One iteration with each, interleaved; everything else runs the same compiled kernels.
    shifted = np.concatenate([plan.controls[1:], plan.controls[-1:]])
    solve_times: dict[str, list[float]] = {"autodiff": [], "compiled": []}
    for _ in range(repeats):
        for name, jacobians in (("autodiff", None), ("compiled", kernel)):
            dynamics.compiled_jacobians = jacobians
            start = time.perf_counter()
            solver.solve(
                plan.states[1], shifted, max_iterations=1, regularization=plan.regularization
            )
            solve_times[name].append((time.perf_counter() - start) * 1e3)
    solve_ms = {name: float(np.median(times)) for name, times in solve_times.items()}
    return {
        "ddp_jacobians_N50_us": {"autodiff": autodiff_us, "compiled": compiled_us},
        "ddp_jacobians_compiled_speedup": autodiff_us / compiled_us,
        "ddp_solve_N50_one_iteration_jacobians_ms": solve_ms,
        "ddp_jacobians_compiled_vs_autodiff_iteration_ratio": (
            solve_ms["compiled"] / solve_ms["autodiff"]
        ),
        "ddp_jacobians_compile_s": build_s,
        **_cost_calls(solver.cost, plan, dynamics.time_step, repeats),
    }


def _policy_model(checkpoint: str | None):
    import torch

    from diagrams.imitation.cloning import NetworkConfig
    from systems.learning import BayesianMLP, load_checkpoint

    if checkpoint:
        return load_checkpoint(checkpoint)[0]
    torch.manual_seed(0)
    network = BayesianMLP(5, 1, hidden_sizes=tuple(NetworkConfig().hidden_sizes))
    return network.eval()


def benchmark_policy(checkpoint: str | None = None, repeats: int = 300) -> dict:
    """Policy decision latency, batched-vs-sequential MC speedup, the deployable switch's tick
    and a learner episode with it (``diagrams.experiments.switching.benchmark``)."""
    import torch

    from systems.learning import MonteCarloDropout, mc_predict, mc_predict_sequential
    from systems.policy import BayesianPolicy, PolicyConfig

    model = _policy_model(checkpoint)
    policy = BayesianPolicy(model, 5, PolicyConfig(num_samples=50))
    rng = np.random.default_rng(0)
    observations = rng.normal(size=(repeats, 5))
    for observation in observations[:20]:  # warm-up
        policy.predict(observation)
    decision = []
    for observation in observations:
        start = time.perf_counter()
        policy.predict(observation)
        decision.append((time.perf_counter() - start) * 1e3)
    batch = torch.as_tensor(observations[:1], dtype=torch.float32)
    batched = _median_time_ms(lambda: mc_predict(model, batch, 50), repeats)
    bound_predictor = MonteCarloDropout(model)
    bound = _median_time_ms(lambda: bound_predictor(batch, 50), repeats)
    layered_predictor = MonteCarloDropout(model, fused=False)
    fused_ms, layered_ms = _interleaved_ms(
        [lambda: bound_predictor(batch, 50), lambda: layered_predictor(batch, 50)], repeats
    )
    sequential = _median_time_ms(lambda: mc_predict_sequential(model, batch, 50), repeats // 5)
    return {
        "policy_decision_ms": float(np.median(decision)),
        "policy_decision_p90_ms": float(np.percentile(decision, 90)),
        "mc_batched_ms": batched,
        "mc_sequential_ms": sequential,
        "mc_batched_speedup": sequential / batched,
        "mc_bound_ms": bound,
        "mc_unbound_vs_bound_ratio": batched / bound,
        "mc_layered_ms": layered_ms,
        "mc_layered_vs_fused_ratio": layered_ms / fused_ms,
    } | benchmark_switch(model)


def benchmark_ensemble_trunk(repeats: int = 60) -> dict:
    """The perception ensemble's trunks, looped over the members (``features``, what the
    policy runs) against one ``vmap``-ed call over their stacked parameters
    (``batched_features``): the vision experiment's default learner, untrained, trunk dropout
    off, one observation (a tick) and a batch of 32 (an evaluation pass), interleaved."""
    import torch

    from diagrams.experiments.vision.config import CartPoleVisionConfig
    from diagrams.experiments.vision.learners import untrained_learner
    from systems.learning import dropout_sampling

    config = CartPoleVisionConfig()
    torch.manual_seed(0)
    ensemble = untrained_learner(config).perception
    results: dict = {"vision_ensemble_members": len(ensemble)}
    for batch in (1, 32):
        x = torch.rand(batch, *ensemble.input_shape)
        times: dict[str, list[float]] = {"loop": [], "batched": []}
        with torch.no_grad(), dropout_sampling(ensemble, False):
            difference = float((ensemble.features(x) - ensemble.batched_features(x)).abs().max())
            for _ in range(repeats):
                for name, run in (
                    ("loop", ensemble.features),
                    ("batched", ensemble.batched_features),
                ):
                    start = time.perf_counter()
                    run(x)
                    times[name].append((time.perf_counter() - start) * 1e3)
        medians = {name: float(np.median(values[5:])) for name, values in times.items()}
        results[f"vision_ensemble_trunk_batch{batch}_ms"] = medians
        results[f"vision_ensemble_trunk_batch{batch}_batched_vs_loop_ratio"] = (
            medians["batched"] / medians["loop"]
        )
        results[f"vision_ensemble_trunk_batch{batch}_max_abs_difference"] = difference
    return results


def _tick_summary(ticks: list[float], iterations: list[int], period: float) -> dict:
    ticks_ms = np.asarray(ticks)
    return {
        "median_ms": float(np.median(ticks_ms)),
        "p90_ms": float(np.percentile(ticks_ms, 90)),
        "p99_ms": float(np.percentile(ticks_ms, 99)),
        "max_ms": float(ticks_ms.max()),
        "over_period_share": float(np.mean(ticks_ms > period * 1e3)),
        "mean_iterations": float(np.mean(iterations)),
        "max_iterations": int(np.max(iterations)),
        "ticks": int(ticks_ms.size),
    }


def benchmark_expert(trials: int = 20, cart_mass: float = 0.2) -> dict:
    """Whole-tick wall times (the expert's update; for the adaptive expert plus the
    identifier's) of the project's expert (told of the change), the adaptive expert (told
    nothing, identifying the plant online) and the fixed one-iteration expert on the same
    seeded trials (the main job's episode: a hanging start, the cart mass changing at t' in
    [0.2, 1.0] s), interleaved trial by trial in this process."""
    task = CartPoleTask()
    experts = {
        "expert": ExpertConfig(),
        "adaptive": ExpertConfig(model=IdentifiedModel()),
        "fixed_one_iteration": ExpertConfig(fixed_one_iteration_expert()),
    }
    workers = {
        name: ExpertWorker(functools.partial(make_expert_rollout, task, expert))
        for name, expert in experts.items()
    }
    ticks: dict = {name: [] for name in experts}
    iterations: dict = {name: [] for name in experts}
    successes = dict.fromkeys(experts, 0)
    for trial in range(trials):
        for name, worker in workers.items():
            family = ParameterChangeFamily(
                ((("cart_mass", cart_mass),)), is_told(experts[name].model)
            )
            outcome = worker(RolloutSpec(0.0, (2026, trial), family, (0.2, 1.0), 4.0))
            expert = worker.rollout.expert
            adaptive = isinstance(expert, AdaptiveExpert)
            ticks[name].extend(expert.tick_ms() if adaptive else expert.statistics.update_ms)
            iterations[name].extend(expert.statistics.iterations)
            successes[name] += int(outcome.success)
    period = MpcConfig().period
    summary = {name: _tick_summary(ticks[name], iterations[name], period) for name in experts}
    for name in experts:
        summary[name]["successes"] = f"{successes[name]}/{trials}"
    return {
        "expert_tick": summary,
        "expert_tick_median_ratio": summary["expert"]["median_ms"]
        / summary["fixed_one_iteration"]["median_ms"],
        "adaptive_expert_tick_median_ratio": summary["adaptive"]["median_ms"]
        / summary["expert"]["median_ms"],
    }


SECTIONS = {
    "mpc": benchmark_mpc,
    "jacobians": benchmark_jacobians,
    "expert": benchmark_expert,
    "policy": benchmark_policy,
    "vision": benchmark_vision,
    "vision_training": benchmark_vision_training,
    "ensemble": benchmark_ensemble_trunk,
    "driving": benchmark_driving,
}


def run_benchmarks(output: Path, sections: list[str]) -> dict:
    """Runs the named sections and merges their keys into ``output``."""
    pin_to_one_core()
    existing = json.loads(output.read_text()) if output.exists() else {}
    for name in sections:
        existing.update(SECTIONS[name]())
    existing["machine"] = {
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "cores_used": 1,
    }
    write_json(output, existing)
    return existing


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(description="Runs the speed benchmarks.")
    parser.add_argument("--output", default="benchmark.json", type=Path)
    parser.add_argument("--sections", nargs="+", default=list(SECTIONS), choices=list(SECTIONS))
    args = parser.parse_args(argv)
    results = run_benchmarks(args.output, args.sections)
    print(json.dumps(results, indent=2, sort_keys=True))
    print(f"benchmark written to {args.output.resolve()}")


if __name__ == "__main__":
    main()
