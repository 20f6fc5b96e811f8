"""Smoke runs of the command-line entry points on tiny configs (real Simulator, real DDP)."""

import json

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
    assert results["learner_episode_realtime_factor"] > 0


def test_cartpole_state_cli_writes_the_contracted_metrics_and_figures(tmp_path):
    from diagrams.experiments import cartpole_state

    output = tmp_path / "state"
    arguments = ["--config_name", "tiny", "--output", str(output), "--quiet"]
    cartpole_state.main(arguments)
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
    # A second run reuses every checkpoint (demonstrations, policy, CEM) and agrees.
    first = metrics["scenarios"]
    cartpole_state.main(arguments)
    second = json.loads((output / "metrics.json").read_text())["scenarios"]
    assert json.dumps(first, sort_keys=True) == json.dumps(second, sort_keys=True)
    assert "wall_seconds" in json.loads((output / "timings.json").read_text())


def test_vision_benchmark_reports_its_keys():
    results = benchmark.benchmark_vision(checkpoint=None, repeats=15)
    for key in ("vision_decision_ms", "vision_decision_full_mc_ms", "vision_render_and_stack_ms"):
        assert results[key] > 0
    assert results["vision_episode_realtime_factor"] > 0
    assert results["vision_model"].startswith("untrained")
