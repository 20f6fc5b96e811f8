"""Smoke runs of the command-line entry points on tiny configs (real Simulator, real DDP)."""

import json

import numpy as np

from diagrams.experiments import benchmark, swingup


def test_swingup_cli_writes_metrics_plot_and_report(tmp_path):
    swingup.main(["--config_name", "tiny", "--output", str(tmp_path / "out")])
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["success"] is True
    assert metrics["mpc"]["solves"] == 150
    assert metrics["max_abs_force"] <= 10.0
    assert (tmp_path / "out" / "swingup.png").stat().st_size > 10_000
    assert "MPC-DDP swing-up" in (tmp_path / "out" / "report.md").read_text()
    assert not [p for p in (tmp_path / "out").iterdir() if p.name.startswith(".")]


def test_benchmark_section_writes_the_mpc_keys(tmp_path, monkeypatch):
    monkeypatch.setattr(benchmark, "pin_to_one_core", lambda: None)
    output = tmp_path / "benchmark.json"
    output.write_text(json.dumps({"other_key": 1}))
    monkeypatch.setattr(
        benchmark, "SECTIONS", {"mpc": lambda: benchmark.benchmark_mpc(episodes=1, duration=0.2)}
    )
    benchmark.run_benchmarks(output, ["mpc"])
    data = json.loads(output.read_text())
    assert set(data["mpc_update_ms"]) == {"N50_K1", "N100_K1", "N100_K2"}
    assert all(v > 0 for v in data["mpc_update_ms"].values())
    assert data["other_key"] == 1  # other sections' keys are kept


def test_policy_benchmark_reports_its_keys():
    results = benchmark.benchmark_policy(repeats=30)
    assert results["policy_decision_ms"] > 0
    # A ratio of two timings: positive and finite here; its size is benchmark.json's business
    # (a loaded machine once measured 0.1 in this test).
    assert 0 < results["mc_batched_speedup"] < float("inf")
    assert 0 < results["mc_unbound_vs_bound_ratio"] < float("inf")
    assert 0 < results["mc_layered_vs_fused_ratio"] < float("inf")
    assert results["learner_episode_realtime_factor"] > 0


def test_cartpole_state_cli_writes_the_contracted_metrics_and_figures(tiny_state_run):
    from diagrams.experiments import cartpole_state

    output, arguments = tiny_state_run
    metrics = json.loads((output / "metrics.json").read_text())
    assert set(metrics["scenarios"]) == {"0.1", "0.2", "0.3"}
    for scenario in metrics["scenarios"].values():
        assert scenario["learned_threshold"] > 0
        for arm in ("learned", "learner_only", "expert_only", "grid", "sweep_best"):
            assert "success_rate" in scenario["arms"][arm]
            assert "learner_share" in scenario["arms"][arm]
        assert scenario["arms"]["learner_only"]["learner_share"] == 1.0
        assert len(scenario["cem"]["episodes"]) == 2
    for mass in ("0.1", "0.2", "0.3"):
        assert (output / f"cem_mass_{mass}.png").stat().st_size > 20_000
    assert "learned" in (output / "report.md").read_text()
    _check_deployable(metrics["deployable"], metrics["scenarios"], output)
    # A second run reuses every checkpoint (demonstrations, policy, CEM) and agrees.
    cartpole_state.main(arguments)
    second = json.loads((output / "metrics.json").read_text())
    assert json.dumps(metrics, sort_keys=True) == json.dumps(second, sort_keys=True)
    assert "wall_seconds" in json.loads((output / "timings.json").read_text())


def _check_deployable(deployable: dict, scenarios: dict, output) -> None:
    """The deployable study's contracted keys, and figures that agree with each other."""
    from diagrams.algorithms.rules import arm_names

    certification = deployable["certification"]
    learned = deployable["learned_threshold"]
    assert learned > 0 and deployable["objective"]["name"] == "constrained"
    ladder = [c["threshold"] for c in certification["candidates"]]
    assert ladder == sorted(ladder) and certification["learned"]["threshold"] == learned
    assert certification["chosen_threshold"] in [0.0, *ladder]
    assert certification["falls_back"] == (certification["chosen_threshold"] == 0.0)
    assert isinstance(certification["confirmation"]["within_bound"], bool)
    assert set(deployable["families"]) == {"cart_mass=0.1", "gravity=12.25"}
    for family in deployable["families"].values():
        assert set(family["arms"]) == set(arm_names())
        arms = family["arms"]
        assert arms["deployable"]["threshold"] == certification["chosen_threshold"]
        assert arms["expert_only"]["context_switches"] == 0.0
        assert arms["learner_only"]["mean_expert_solves"] == 0.0
        for name, arm in arms.items():
            assert 0.0 <= arm["failure_rate_upper_bound"] <= 1.0
            # The tiny config's safety_trials: the verdict's two arms and the oracle on more.
            safety = ("expert_only", "learner_only", "deployable")
            assert arm["trials"] == (3 if name in safety else 2), name
    # The paper's arm: its own scenario's threshold, else the median of the scenarios'.
    paper = [s["learned_threshold"] for s in scenarios.values()]
    families = deployable["families"]
    assert families["cart_mass=0.1"]["arms"]["paper_cem"]["threshold"] == paper[0]
    assert families["gravity=12.25"]["arms"]["paper_cem"]["threshold"] == np.median(paper)
    assert not families["gravity=12.25"]["paper_threshold_is_its_own"]
    # Each signal's detection per family: the loop carries the surprise box.
    assert deployable["signal"]["compare"] == "combined"
    assert set(deployable["detection"]) == set(families)
    for detected in deployable["detection"].values():
        assert set(detected) == {"compared", "policy", "surprise"}
        for entry in detected.values():
            assert 0.0 <= entry["auroc"] <= 1.0
    assert (output / "deployable.png").stat().st_size > 20_000
    assert "One deployable switch" in (output / "report.md").read_text()


def test_vision_benchmark_reports_its_keys():
    results = benchmark.benchmark_vision(checkpoint=None, repeats=15)
    for key in ("vision_decision_ms", "vision_decision_full_mc_ms", "vision_render_and_stack_ms"):
        assert results[key] > 0
    assert results["vision_episode_realtime_factor"] > 0
    assert results["vision_model"].startswith("untrained")


def test_vision_training_benchmark_times_the_default_recipes_step_both_ways():
    results = benchmark.SECTIONS["vision_training"](steps=2)
    assert results["vision_train_step_batch"] == 64
    for key in (
        "vision_train_step_ms",
        "vision_train_step_channels_last_ms",
        "vision_train_step_two_threads_ms",
    ):
        assert results[key] > 0
    assert results["vision_train_step_gflops"] > 0
    # The same weights and masks give the same first loss in either memory format.
    assert results["vision_train_step_channels_last_first_loss_difference"] < 1e-4


def test_cartpole_state_repeats_the_pipeline_per_training_seed(tmp_path):
    from diagrams.experiments import cartpole_state

    output = tmp_path / "seeds"
    text = "{training_seeds: 2, deployable: {enabled: false}, cart_masses: [0.2]}"
    arguments = ["--config_name", "tiny", "--config_text", text, "--output", str(output)]
    cartpole_state.main([*arguments, "--quiet"])
    metrics = json.loads((output / "metrics.json").read_text())
    second = json.loads((output / "seeds" / "1" / "metrics.json").read_text())
    spread = metrics["seed_spread"]
    assert spread["training_seeds"] == [0, 1]
    learned = spread["scenarios"]["0.2"]["learned"]["learner_share"]
    runs = [metrics, second]
    assert learned["values"] == [
        r["scenarios"]["0.2"]["arms"]["learned"]["learner_share"] for r in runs
    ]
    assert learned["min"] <= learned["mean"] <= learned["max"]
    # The seeds differ in training only: the same demonstrations, another network.
    assert metrics["training"] != second["training"]
    assert "Spread over training seeds 0, 1" in (output / "report.md").read_text()
    assert len(json.loads((output / "timings.json").read_text())["per_seed_wall_seconds"]) == 2


def test_the_cost_benchmark_times_both_paths_and_leaves_the_cost_compiled():
    from systems.control.mpc import DdpMpcController, MpcConfig
    from systems.plants.cartpole import CartPoleModel

    expert = DdpMpcController(CartPoleModel(), MpcConfig())
    x0 = np.array([0.0, 0.0, np.pi, 0.0])
    plan = expert.solver.solve(x0, expert.config.initial_guess(), max_iterations=3)
    cost = expert.solver.cost
    results = benchmark._cost_calls(cost, plan, expert.solver.dynamics.time_step, repeats=4)
    assert set(results["expert_cost_us"]) == {"compiled", "numpy"}
    assert 0 < results["expert_cost_numpy_vs_compiled_ratio"] < float("inf")
    assert "_state_terms" not in vars(cost)  # the numpy path was borrowed, then given back
