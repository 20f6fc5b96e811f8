"""The results tables: the right figure in the right column, jobs not run, the file's sha256."""

import hashlib
import json

from diagrams.reports.kept_sections import KEPT_NOTE
from diagrams.reports.results_tables import SECTIONS, main, results_markdown


def _arm(threshold, success, share, reward, delay):
    return {
        "threshold": threshold,
        "success_rate": success,
        "learner_share": share,
        "mean_reward": reward,
        "median_handover_delay_s": delay,
        "handover_fraction": 1.0,
    }


def _scenario(learned: float, success: float) -> dict:
    grid = [_arm(0.3, 1.0, 0.0031, 200.6, 0.0), _arm(30.0, 0.97, 0.2604, 215.2, 0.41)]
    return {
        "learned_threshold": learned,
        "cem": {
            "mu0": 21.1,
            "sigma0": 18.2,
            "mu": learned,
            "sigma": 3.19,
            "converged_episode": 8,
            "sigma_shrink": 5.7,
            "episodes": [],
        },
        "arms": {
            "learned": _arm(learned, success, 0.1221, 224.9, 0.03),
            "learner_only": _arm(None, 0.49, 1.0, 187.3, None),  # inf is null in JSON
            "expert_only": _arm(0.0, 0.96, 0.0, 192.0, -0.6),
            "sweep_best": _arm(59.4, 0.93, 0.0905, 213.4, 0.12),
            "grid": {"thresholds": [0.3, 30.0], "per_threshold": grid},
        },
        "boundary": {
            "largest_safe_sweep_threshold": 59.4,
            "smallest_unsafe_sweep_threshold": 173.6,
        },
    }


STATE = {
    "episode_duration_s": 4.0,
    "disturbance_time_range_s": [0.2, 1.0],
    "learner_alone_nominal": "100/100",
    "heldout": {"rmse": 1.8812, "coverage_95": 0.9461},
    "scenarios": {"0.1": _scenario(76.8, 1.0), "0.3": _scenario(81.5, 0.98)},
}

VISION = {
    "learner_alone": "95/100",
    "learner_alone_success_rate": 0.95,
    "training_frames_with_object": 0,
    "training_frames": 66000,
    "heldout": {"rmse": 2.18, "coverage_95": 0.906},
    "switching_uncertainty": "state epistemic variance [label std^2]",
    "dagger": [{"learner_success_rate_before_refit": r} for r in (0.0, 0.05, 0.88)],
    "uncertainty_separation": {
        "full": {"auroc": 0.9871, "auroc_before_vs_after": 0.9824},
        "head": {"auroc": 0.9869, "auroc_before_vs_after": 0.9712},
    },
    "scenario": _scenario(0.29, 0.96),
}


def _write(results, job: str, metrics: dict, **dumps) -> bytes:
    folder = results / job
    folder.mkdir(parents=True)
    data = json.dumps(metrics, **dumps).encode()
    (folder / "metrics.json").write_bytes(data)
    return data


def _section(text: str, title: str) -> str:
    """The text of the ``## title`` section."""
    start = text.index(f"## {title}")
    end = text.find("\n## ", start + 1)
    return text[start : None if end < 0 else end]


def _tables(section: str) -> list[list[dict[str, str]]]:
    """Every markdown table of ``section``, as rows of {column title: cell}."""
    tables, block = [], []
    for line in section.splitlines() + [""]:
        if line.startswith("|"):
            block.append([cell.strip() for cell in line.strip("|").split(" | ")])
        elif block:
            header, rows = block[0], block[2:]
            tables.append([dict(zip(header, row, strict=True)) for row in rows])
            block = []
    return tables


def test_state_tables_put_each_figure_in_its_column(tmp_path):
    _write(tmp_path, "cartpole_state", STATE)
    section = _section(results_markdown(tmp_path), "Fully observable cart-pole")
    assert "Learner alone at nominal mass: 100/100" in section
    assert "RMSE 1.88 N, 95% interval coverage 0.946" in section
    summary, cem, arms = _tables(section)
    assert [row["cart mass"] for row in summary] == ["0.1", "0.3"]
    row = summary[1]
    assert row["learned threshold"] == "81.5"
    assert row["success"] == "0.98"
    assert row["learner share"] == "0.122"
    assert row["learner only"] == "0.49"
    assert row["expert only"] == "0.96"
    assert row["sweep best: success"] == "59.4: 0.93"
    assert row["grid threshold: success, learner share"] == "0.3: 1.00, 0.003 / 30: 0.97, 0.260"
    assert cem[0] == {
        "cart mass": "0.1",
        "mu0": "21.1",
        "sigma0": "18.2",
        "learned mu": "76.8",
        "sigma": "3.19",
        "sigma shrink": "5.7x",
        "sigma <= sigma0 / 5 at episode": "8",
        "largest safe sweep threshold": "59.4",
        "smallest unsafe": "173.6",
    }
    by_arm = {(r["cart mass"], r["arm"]): r for r in arms}
    assert len(arms) == 2 * 6  # learned, learner only, expert only, sweep best, 2 grid points
    assert by_arm["0.1", "learner only"]["threshold"] == "inf"
    assert by_arm["0.1", "learner only"]["mean reward"] == "187.3"
    assert by_arm["0.1", "learner only"]["median hand-over delay (s)"] == "-"
    assert by_arm["0.3", "grid 30"]["learner share"] == "0.260"
    assert by_arm["0.3", "learned"]["median hand-over delay (s)"] == "0.03"


def test_vision_tables_put_each_figure_in_its_column(tmp_path):
    _write(tmp_path, "cartpole_vision", VISION)
    section = _section(results_markdown(tmp_path), "Partially observable cart-pole")
    assert "Learner alone without objects: 95/100 (success rate 0.95)" in section
    assert "novel-object pixels: 0 of 66000" in section
    assert "The switch compares the state epistemic variance [label std^2]." in section
    assert "before its refit: 0.00, 0.05, 0.88." in section
    separation, cem, arms = _tables(section)
    schemes = {row["sampling"]: row for row in separation}
    assert schemes["full"]["AUROC (object-free twins vs after t')"] == "0.987"
    assert schemes["head"]["AUROC (before vs after t')"] == "0.971"
    assert cem[0]["learned mu"] == "0.29"
    learned = next(row for row in arms if row["arm"] == "learned")
    assert (learned["threshold"], learned["success"], learned["learner share"]) == (
        "0.29",
        "0.96",
        "0.122",
    )


def test_a_job_without_metrics_is_listed_as_not_run(tmp_path):
    _write(tmp_path, "cartpole_state", STATE)
    text = results_markdown(tmp_path, results_label="results")
    assert "not run" not in _section(text, "Fully observable cart-pole")
    for title, job in (
        ("Partially observable cart-pole", "cartpole_vision"),
        ("Imitation checks", "imitation"),
        ("Expert swing-up", "swingup"),
    ):
        section = _section(text, title)
        assert f"not run (no `results/{job}/metrics.json`)" in section
        assert "sha256 `" not in section
    empty = results_markdown(tmp_path / "nothing")
    assert empty.count("not run") == len(SECTIONS)


def test_each_section_names_the_sha256_of_the_file_it_read(tmp_path):
    data = _write(tmp_path, "cartpole_state", STATE)
    sha = hashlib.sha256(data).hexdigest()[:12]
    assert f"sha256 `{sha}`" in _section(results_markdown(tmp_path), "Fully observable")
    # The same figures in another layout are another file: another sha256, same tables.
    (tmp_path / "cartpole_state" / "metrics.json").write_text(json.dumps(STATE, indent=2))
    again = results_markdown(tmp_path)
    other = hashlib.sha256(json.dumps(STATE, indent=2).encode()).hexdigest()[:12]
    assert other != sha
    assert f"sha256 `{other}`" in again and sha not in again


def test_unreadable_and_unknown_jobs_are_reported(tmp_path):
    (tmp_path / "swingup").mkdir()
    (tmp_path / "swingup" / "metrics.json").write_text("{ truncated")
    _write(tmp_path, "my_study", {"anything": 1})
    text = results_markdown(tmp_path)
    assert "Could not be read: not valid JSON" in _section(text, "Expert swing-up")
    assert "No tables are defined for this job." in _section(text, "my_study")


def test_main_writes_the_file_atomically_and_reproducibly(tmp_path):
    results = tmp_path / "results"
    _write(results, "cartpole_state", STATE)
    output = tmp_path / "docs" / "results.md"
    main(["--results", str(results), "--output", str(output)])
    text = output.read_text()
    assert text.splitlines()[0].startswith("Generated by `safe-mpc-results` from `")
    assert "do not edit by hand" in text.splitlines()[0]
    assert [p.name for p in output.parent.iterdir()] == ["results.md"]  # no temporary left
    main(["--results", str(results), "--output", str(output)])
    assert output.read_text() == text


def _case(label: str, successes: int, lower: float, restarts: int) -> dict:
    return {
        "case": label,
        "trials": 200,
        "successes": successes,
        "success_lower_95": lower,
        "restarts": restarts,
    }


RECOVERY = {
    "trials_per_case": 200,
    "experts": {
        "expert": {
            "cases": [
                _case("cart_mass 0.2", 200, 0.9851, 200),
                _case("gravity 12", 199, 0.9765, 210),
            ],
            "cases_passed": 2,
            "worst_success_rate": 0.995,
        },
        "fixed_one_iteration": {
            "cases": [_case("cart_mass 0.2", 186, 0.9036, 0), _case("gravity 12", 200, 0.9851, 0)],
            "cases_passed": 1,
            "worst_success_rate": 0.93,
        },
    },
}


def test_recovery_tables_put_each_expert_in_its_column(tmp_path):
    _write(tmp_path, "expert_recovery", RECOVERY)
    section = _section(results_markdown(tmp_path), "The expert alone after a plant change")
    cases, summary = _tables(section)
    by_case = {row["case"]: row for row in cases}
    assert by_case["cart_mass 0.2"]["expert"] == "200/200 (0.985)"
    assert by_case["cart_mass 0.2"]["fixed_one_iteration"] == "186/200 (0.904)"
    assert by_case["gravity 12"]["expert"] == "199/200 (0.977)"
    experts = {row["expert"]: row for row in summary}
    assert experts["expert"]["cases passed"] == "2/2"
    assert experts["fixed_one_iteration"]["worst success"] == "0.930"
    assert experts["expert"]["restarts"] == "410"


DRIVING = {
    "identification": {
        "heldout_rmse": {
            "ssgp": {"vx_dot": 0.0493, "vy_dot": 0.0511, "yaw_acceleration": 0.0553},
            "linear_regression": {"vx_dot": 0.1246, "vy_dot": 0.3642, "yaw_acceleration": 1.6449},
        },
        "heldout_log_likelihood": {
            "vx_dot": {"initial_hyperparameters": -5.47, "fitted": 1.59},
        },
        "incremental_vs_batch": {"samples": 400, "max_mean_gap": 8.2e-12},
    },
    "driving": {
        "ssgp": {
            "free": {
                "successes": 97,
                "trials": 100,
                "left_track": 3,
                "worst_max_lateral_m": 1.7,
                "smallest_closest_approach_m": None,
            },
        },
        "true": {
            "obstacle": {
                "successes": 100,
                "trials": 100,
                "left_track": 0,
                "worst_max_lateral_m": 0.9,
                "smallest_closest_approach_m": 0.81,
            },
        },
    },
    "laps": 3.0,
    "obstacle": [0.0, 6.155],
}


DRIVING_TIMINGS = {  # wall clock: timings.json, beside metrics.json
    "tick_ms": {
        "ssgp": {"free": {"median": 12.3, "p90": 20.0}},
        "true": {"obstacle": {"median": 4.5, "p90": 9.0}},
    }
}


def test_driving_tables_put_each_figure_in_its_column(tmp_path):
    _write(tmp_path, "driving/expert", DRIVING)
    (tmp_path / "driving/expert/timings.json").write_text(json.dumps(DRIVING_TIMINGS))
    section = _section(results_markdown(tmp_path), "The driving expert")
    rmse, likelihood, trials = _tables(section)
    by_model = {row["model"]: row for row in rmse}
    assert by_model["ssgp"]["yaw_acceleration"] == "0.0553"
    assert by_model["linear_regression"]["vy_dot"] == "0.3642"
    assert likelihood[0] == {"output": "vx_dot", "initial": "-5.470", "fitted": "1.590"}
    rows = {(row["model"], row["condition"]): row for row in trials}
    assert rows[("ssgp", "free")]["success"] == "97/100"
    assert rows[("ssgp", "free")]["left track"] == "3"
    assert rows[("true", "obstacle")]["closest to obstacle (m)"] == "0.81"
    assert rows[("true", "obstacle")]["median tick (ms, loaded)"] == "4.5"
    assert rows[("ssgp", "free")]["median tick (ms, loaded)"] == "12.3"
    assert "8.2e-12" in section and "(0.00, 6.16) m" in section


def test_the_imitation_table_reads_the_compute_ratio_from_the_timings(tmp_path):
    metrics = {
        "demonstrations": {"samples": 900, "episodes": 12},
        "learner_alone": {"successes": 7, "trials": 10},
        "expert_compute": {"handover_time_requested": 1.0},
    }
    _write(tmp_path, "imitation", metrics)
    timings = {"expert_compute": {"ratio": 0.4321}}
    (tmp_path / "imitation/timings.json").write_text(json.dumps(timings))
    section = _section(results_markdown(tmp_path), "Imitation checks")
    rows = {row["check"]: row["result"] for row in _tables(section)[0]}
    assert rows["expert solve time, hand-over at 1 s / expert only"] == "0.43"
    assert rows["learner alone, seeded hanging starts"] == "7 / 10"


def test_keep_missing_keeps_the_sections_of_jobs_not_in_the_folder(tmp_path):
    """Rerunning one job and rendering with --keep-missing keeps the others' sections (marked
    as kept, with the sha256 they name) and renders the rerun job anew; twice gives the same."""
    both, one = tmp_path / "both", tmp_path / "one"
    _write(both, "cartpole_state", STATE)
    _write(both, "expert_recovery", RECOVERY)
    output = tmp_path / "results.md"
    main(["--results", str(both), "--output", str(output)])
    state_before = _section(output.read_text(), SECTIONS["cartpole_state"][0])
    rerun = json.loads(json.dumps(RECOVERY))
    rerun["experts"]["expert"]["cases"][0]["successes"] = 199
    _write(one, "expert_recovery", rerun)
    main(["--results", str(one), "--output", str(output), "--keep-missing"])
    text = output.read_text()
    state_after = _section(text, SECTIONS["cartpole_state"][0])
    assert "Kept from the previous results file" in state_after
    assert state_after.replace(KEPT_NOTE + "\n\n", "") == state_before
    recovery = _section(text, "The expert alone after a plant change")
    assert "199/200" in recovery and "Kept" not in recovery
    assert "Status: not run" in _section(text, SECTIONS["swingup"][0])  # never rendered
    main(["--results", str(one), "--output", str(output), "--keep-missing"])
    assert output.read_text() == text
    main(["--results", str(one), "--output", str(output)])  # without: not run again
    assert "Status: not run" in _section(output.read_text(), SECTIONS["cartpole_state"][0])
