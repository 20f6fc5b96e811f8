"""The driving expert's section of the results file (``diagrams.reports.results_tables``)."""

from collections.abc import Mapping

from diagrams.reports.markdown import fmt, get, table


def driving_section(metrics: Mapping) -> list[str]:
    """The driving expert: the learned model against its baselines, then the laps.

    Args:
        metrics: ``results/driving/expert/metrics.json``.
    """
    identification = metrics.get("identification") or {}
    rmse = identification.get("heldout_rmse") or {}
    outputs = ["vx_dot", "vy_dot", "yaw_acceleration"]
    lines = ["Held-out RMSE of the accelerations (m/s^2, rad/s^2):", ""]
    lines += table(
        ["model", *outputs],
        [[n, *(fmt(get(v, o), ".4f") for o in outputs)] for n, v in rmse.items()],
    )
    likelihood = identification.get("heldout_log_likelihood") or {}
    lines += [
        "",
        "SSGP held-out log likelihood per sample, initial against fitted hyperparameters:",
        "",
    ]
    lines += table(
        ["output", "initial", "fitted"],
        [
            [n, fmt(get(v, "initial_hyperparameters"), ".3f"), fmt(get(v, "fitted"), ".3f")]
            for n, v in likelihood.items()
        ],
    )
    gap = identification.get("incremental_vs_batch") or {}
    lines += [
        "",
        f"Rank-1 updates against a batch refit on {fmt(gap.get('samples'), 'd')} samples: largest"
        f" mean difference {fmt(gap.get('max_mean_gap'), '.2g')}.",
        "",
        f"Trials from seeded starts ({fmt(metrics.get('laps'), 'g')} laps each; obstacle at"
        f" ({fmt(get(metrics, 'obstacle', 0), '.2f')}, {fmt(get(metrics, 'obstacle', 1), '.2f')})"
        " m):",
        "",
    ]
    rows = [
        [
            name,
            condition,
            f"{fmt(v.get('successes'), 'd')}/{fmt(v.get('trials'), 'd')}",
            fmt(v.get("left_track"), "d"),
            fmt(v.get("fewest_laps"), ".2f"),
            fmt(v.get("worst_max_lateral_m"), ".2f"),
            fmt(v.get("smallest_closest_approach_m"), ".2f"),
            fmt(v.get("median_steering_rate_rms"), ".2f"),
            fmt(get(metrics, "timings", "tick_ms", name, condition, "median"), ".1f"),
        ]
        for name, conditions in (metrics.get("driving") or {}).items()
        for condition, v in conditions.items()
    ]
    lines += table(
        [
            "model",
            "condition",
            "success",
            "left track",
            "fewest laps",
            "worst lateral (m)",
            "closest to obstacle (m)",
            "steering rate RMS (1/s)",
            "median tick (ms, loaded)",
        ],
        rows,
    )
    ticks = get(metrics, "timings", "tick_ms", "online") or {}
    return lines + _online_section(metrics.get("online") or {}, ticks)


def _online_section(online: Mapping, ticks: Mapping) -> list[str]:
    """The online study: the frozen and the learning model on a car with other tyres."""
    if not online:
        return []
    outputs = ["vx_dot", "vy_dot", "yaw_acceleration"]
    lines = [
        "",
        f"The SSGP expert on a car with friction {fmt(online.get('friction'), 'g')}, its model"
        " frozen or learning as it drives (one-step prediction RMSE, median over trials, each"
        " sample predicted before it is learned):",
        "",
    ]
    rows = []
    for arm in ("frozen", "online"):
        v = online.get(arm) or {}
        rows.append(
            [
                arm,
                f"{fmt(v.get('successes'), 'd')}/{fmt(v.get('trials'), 'd')}",
                fmt(v.get("median_lateral_rms_m"), ".3f"),
                *(fmt(get(v, "median_first_lap_rmse", o), ".3f") for o in outputs),
                *(fmt(get(v, "median_last_lap_rmse", o), ".3f") for o in outputs),
                fmt(get(ticks, arm, "median"), ".1f"),
            ]
        )
    header = ["model", "success", "lateral RMS (m)"]
    header += [f"first lap {o}" for o in outputs] + [f"last lap {o}" for o in outputs]
    return lines + table([*header, "median tick (ms, loaded)"], rows)


__all__ = ["driving_section"]
