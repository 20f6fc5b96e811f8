"""The expert recovery study's figures and report (``diagrams.experiments.expert_recovery``)."""

from pathlib import Path

import numpy as np

from diagrams.algorithms.expert_trials import make_expert_rollout
from diagrams.reports.markdown import fmt, table
from diagrams.runtime.outputs import save_figure
from diagrams.runtime.pool import rollout_draws


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_recovery(metrics: dict, path: Path) -> None:
    """Success rate per case, one bar per expert, with the 95% lower bounds as ticks."""
    plt = _pyplot()
    experts = metrics["experts"]
    labels = [case["case"] for case in next(iter(experts.values()))["cases"]]
    figure, axis = plt.subplots(figsize=(max(8.0, 0.6 * len(labels)), 4.5))
    width = 0.8 / len(experts)
    positions = np.arange(len(labels))
    for offset, (name, expert) in enumerate(experts.items()):
        rates = [case["success_rate"] for case in expert["cases"]]
        lows = [case["success_lower_95"] for case in expert["cases"]]
        x = positions + (offset - (len(experts) - 1) / 2) * width
        axis.bar(x, rates, width, label=name)
        axis.scatter(x, lows, marker="_", color="black", s=80, zorder=3)
    axis.set_xticks(positions, labels, rotation=45, ha="right")
    lowest = min(case["success_lower_95"] for e in experts.values() for case in e["cases"])
    axis.set_ylim(max(0.0, lowest - 0.05), 1.005)  # the differences are a few percent
    axis.set_ylabel("success rate (ticks: 95% lower bound)")
    axis.set_title(
        f"Expert alone after a plant change ({metrics['trials_per_case']} trials per case)"
    )
    axis.legend(loc="lower left")
    save_figure(figure, path)


def find_example(outcomes: dict) -> tuple[int, int] | None:
    """The first ``(case, trial)`` that some expert fails and the first expert succeeds
    (``outcomes``: expert name -> per case, per trial ``ExpertOutcome``)."""
    names = list(outcomes)
    for case_index, results in enumerate(outcomes[names[0]]):
        for trial, first in enumerate(results):
            others = [outcomes[name][case_index][trial] for name in names[1:]]
            if first.success and any(not other.success for other in others):
                return case_index, trial
    return None


def plot_trial(experts: dict, task, specs: dict, title: str, path: Path) -> dict:
    """Reruns one trial with every expert (name -> ``ExpertConfig``; ``specs``: name -> the
    trial's ``RolloutSpec`` as that expert runs it) and plots theta, the force and the
    iterations per tick; returns each expert's success."""
    plt = _pyplot()
    figure, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    shown = {}
    for name, expert in experts.items():
        spec = specs[name]
        start, disturbance, _ = rollout_draws(task, spec)
        episode = make_expert_rollout(task, expert).run(start, spec.duration, disturbance)
        shown[name] = episode.success
        times = episode.logs["time"]
        label = f"{name} ({'success' if episode.success else 'failure'})"
        axes[0].plot(times, episode.logs["state"][:, 2], label=label)
        controls = episode.logs["control"].reshape(len(episode.logs["control"]), -1)
        axes[1].plot(times[: len(controls)], controls[:, 0])  # the first control
        ticks = np.arange(len(episode.iterations)) * expert.mpc.period
        axes[2].step(ticks, episode.iterations, where="post")
    for axis in axes:
        axis.axvline(disturbance.time, color="grey", ls="--")
    axes[0].set_ylabel("theta (rad)")
    axes[0].legend()
    axes[0].set_title(f"{title}, t' = {disturbance.time:.2f} s (dashed)")
    axes[1].set_ylabel("force (N)")
    axes[2].set_ylabel("DDP iterations per tick")
    axes[2].set_xlabel("time (s)")
    save_figure(figure, path)
    return shown


def _identification_table(metrics: dict) -> list[str]:
    """Per case, each adaptive expert's identification: trials settled within 5% of the truth
    by T, and the median and 95th percentile of the time from t' (empty: none identifies)."""
    names = [
        name
        for name, expert in metrics["experts"].items()
        if "identification" in expert["cases"][0]
    ]
    if not names:
        return []
    lines = [
        "",
        "Identification: trials whose estimate settled within 5% of every true parameter by T,"
        " and the time from t' it took (median / 95th percentile, s, over those). A change"
        " while the pole rests upright (a late t') moves nothing the regressor sees, so the"
        " estimate keeps the nominal values until the plant moves: such trials count as not"
        " settled, and the expert needs no better estimate to hold the pole there.",
        "",
        "| case | " + " | ".join(f"{name}: settled, median / p95 (s)" for name in names) + " |",
        "|---|" + "---|" * len(names),
    ]
    cases = zip(*(metrics["experts"][name]["cases"] for name in names), strict=True)
    for row in cases:
        cells = []
        for case in row:
            found = case["identification"]
            times = (
                "-"
                if found["median_s"] is None
                else f"{found['median_s']:.2f} / {found['p95_s']:.2f}"
            )
            cells.append(f"{found['settled']}/{case['trials']}, {times}")
        lines.append(f"| {row[0]['case']} | " + " | ".join(cells) + " |")
    return lines


def recovery_report(config, metrics: dict, timings: dict) -> str:
    """``report.md``: successes per case and expert, then the tick times."""
    names = list(metrics["experts"])
    header = "| case | " + " | ".join(f"{name}: successes (95% lower bound)" for name in names)
    lines = [
        "# The expert alone after a plant change",
        "",
        f"{config.trials} seeded trials per case: a hanging start, the change at t' uniform in"
        f" {config.disturbance_time_range} s, success at T = {config.duration:g} s. Pass mark"
        f" {config.required_successes}/{config.trials}. What each expert's model knows: "
        + ", ".join(
            f"{name} {type(expert.model).__name__}" for name, expert in config.experts.items()
        )
        + " (`ToldModel`: set to the new parameters at t'; `IdentifiedModel`: identified"
        " online, told nothing; `NominalModel`: neither).",
        "",
        header + " |",
        "|---|" + "---|" * len(names),
    ]
    cases = zip(*(metrics["experts"][name]["cases"] for name in names), strict=True)
    for row in cases:
        cells = [
            f"{case['successes']}/{case['trials']} ({case['success_lower_95']:.3f})" for case in row
        ]
        lines.append(f"| {row[0]['case']} | " + " | ".join(cells) + " |")
    lines += _identification_table(metrics)
    lines += [
        "",
        "| expert | cases passed | restarts | tick median / p90 / p99 / max (ms) | time-cap hits |",
        "|---|---|---|---|---|",
    ]
    for name in names:
        expert, tick = metrics["experts"][name], timings["experts"][name]
        restarts = sum(case["restarts"] for case in expert["cases"])
        lines.append(
            f"| {name} | {expert['cases_passed']}/{len(expert['cases'])} | {restarts} |"
            f" {tick['median_ms']:.2f} / {tick['p90_ms']:.2f} / {tick['p99_ms']:.2f} /"
            f" {tick['max_ms']:.1f} | {tick['time_cap_hits']} |"
        )
    example = metrics.get("example_trial")
    if example is not None:
        lines += [
            "",
            f"`recovery_trial.png`: {example['case']}, trial {example['trial']}:"
            f" {example['success']}.",
        ]
    lines += ["", f"Wall time {timings['wall_seconds']:.0f} s with {timings['workers']} workers."]
    return "\n".join(lines) + "\n"


def recovery_section(metrics: dict) -> list[str]:
    """``docs/results.md``'s section: successes per case and expert, each adaptive expert's
    identification, and a summary per expert.

    Args:
        metrics: ``results/expert_recovery/metrics.json``.
    """
    experts = metrics["experts"]
    names = list(experts)
    lines = [
        f"{metrics['trials_per_case']} seeded trials per case: a hanging start, the change at"
        " t' anywhere in the episode; `report.md` says what each expert's model knows (told,"
        " identified online, or neither). Cells: successes (one-sided 95% Clopper-Pearson lower"
        " bound on the success rate).",
        "",
    ]
    rows = []
    for cases in zip(*(experts[name]["cases"] for name in names), strict=True):
        cells = [
            f"{case['successes']}/{case['trials']} ({fmt(case['success_lower_95'], '.3f')})"
            for case in cases
        ]
        rows.append([cases[0]["case"], *cells])
    lines += table(["case", *names], rows)
    lines += _identification_table(metrics)
    summary = [
        [
            name,
            f"{experts[name]['cases_passed']}/{len(experts[name]['cases'])}",
            fmt(experts[name]["worst_success_rate"], ".3f"),
            fmt(sum(case["restarts"] for case in experts[name]["cases"]), "d"),
        ]
        for name in names
    ]
    return lines + [""] + table(["expert", "cases passed", "worst success", "restarts"], summary)
