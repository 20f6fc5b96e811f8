"""The spread over training seeds: values, mean, min and max of every arm, and its checks."""

import pytest

from diagrams.reports.seed_spread import seed_spread, spread_lines


def _arm(success: float, share: float) -> dict:
    return {"success_rate": success, "learner_share": share}


def _run(success: float, gap: float) -> dict:
    arms = {name: _arm(success, 0.5) for name in ("learned", "learner_only", "expert_only")}
    arms["sweep_best"] = _arm(1.0, 0.1)
    family = {"arms": {"deployable": _arm(success, 0.2), "expert_only": _arm(1.0, 0.0)}}
    return {
        "scenarios": {"0.1": {"arms": arms}},
        "deployable": {
            "families": {"cart_mass=0.1": family},
            "safety": {"worst_gap": gap, "within_tolerance_on_every_family": gap >= -0.02},
            "certification": {"chosen_threshold": 10.0, "confirmation": {"within_bound": True}},
        },
    }


def test_every_arm_gets_its_values_and_range_over_the_seeds():
    spread = seed_spread([0, 1, 2], [_run(0.9, -0.1), _run(1.0, 0.0), _run(0.95, -0.05)])
    learned = spread["scenarios"]["0.1"]["learned"]["success_rate"]
    assert learned["values"] == [0.9, 1.0, 0.95]
    assert learned["mean"] == pytest.approx(0.95) and (learned["min"], learned["max"]) == (0.9, 1.0)
    deployable = spread["deployable"]
    assert deployable["worst_gap"]["min"] == pytest.approx(-0.1)
    assert deployable["within_tolerance_on_every_family"] == [False, True, False]
    assert deployable["families"]["cart_mass=0.1"]["deployable"]["learner_share"][
        "mean"
    ] == pytest.approx(0.2)
    text = "\n".join(spread_lines(spread))
    assert "Spread over training seeds 0, 1, 2" in text and "0.950 [0.900, 1.000]" in text


def test_runs_over_other_scenarios_are_refused():
    other = _run(1.0, 0.0)
    other["scenarios"] = {"0.2": other["scenarios"]["0.1"]}
    with pytest.raises(ValueError, match="scenarios differ"):
        seed_spread([0, 1], [_run(1.0, 0.0), other])


def test_the_results_file_lists_the_safety_gap_per_seed():
    from diagrams.reports.results_tables import seed_safety_lines

    runs = [_run(0.99, -0.01), _run(1.0, 0.0), _run(0.97, -0.03)]
    metrics = {"deployable": runs[0]["deployable"], "seed_spread": seed_spread([4, 5, 6], runs)}
    metrics["deployable"]["families"]["cart_mass=0.1"]["arms"]["deployable"]["trials"] = 200
    text = "\n".join(seed_safety_lines(metrics))
    assert "per training seed (4, 5, 6)" in text
    assert "| cart_mass=0.1 | 200 | -0.010 / +0.000 / -0.030 | 0.990 / 1.000 / 0.970 |" in text
    assert seed_safety_lines({"deployable": runs[0]["deployable"]}) == []  # one seed: nothing
