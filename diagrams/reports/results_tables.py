"""Result tables generated from the experiments' ``metrics.json`` files (``safe-mpc-results``).

Every figure in ``docs/results.md`` is rendered here from ``results/<job>/metrics.json``, never
copied by hand. ``results_markdown`` reads the ``metrics.json`` of every job folder present,
renders the job's tables and names the sha256 of the exact bytes it read, so a reader can tell
which run produced a table. A known job without a ``metrics.json`` is listed as not run; a job
folder this module has no tables for is listed with its sha256 only.

The output holds no clock time or machine name: the same metrics give the same file.

Run ``safe-mpc-results [--results DIR] [--output FILE]``.
"""

import argparse
import dataclasses
import hashlib
import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from diagrams.algorithms.records import CemSummary, ScenarioArm
from diagrams.reports.deployable_report import deployable_report
from diagrams.reports.driving_tables import driving_section
from diagrams.reports.kept_sections import KEPT_NOTE, previous_sections
from diagrams.reports.markdown import MISSING, fmt, get, table
from diagrams.reports.recovery_report import recovery_section
from diagrams.reports.seed_spread import spread_lines
from diagrams.runtime.outputs import write_text

METRICS_FILE = "metrics.json"


@dataclasses.dataclass(frozen=True)
class JobMetrics:
    """One job folder's ``metrics.json`` as read.

    Attributes:
        name: The job folder's name (``cartpole_state``, ...).
        path: The ``metrics.json`` path.
        sha256: The first 12 hex digits of the sha256 of the bytes read (``None``: not read).
        metrics: The parsed metrics (``None``: missing or unreadable).
        error: Why the file could not be read (``None``: it was read, or it does not exist).
        timings: The job's ``timings.json`` beside it (wall-clock figures; ``{}`` if absent).
    """

    name: str
    path: Path
    sha256: str | None = None
    metrics: dict | None = None
    error: str | None = None
    timings: dict = dataclasses.field(default_factory=dict)


def read_job(results_dir: Path, name: str) -> JobMetrics:
    """Reads ``results_dir/name/metrics.json`` once, hashing the same bytes it parses.

    Args:
        results_dir: The results folder.
        name: The job folder's name.

    Returns:
        The job's metrics; ``metrics`` is ``None`` if the file is missing or unreadable.
    """
    path = Path(results_dir) / name / METRICS_FILE
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return JobMetrics(name, path)
    except OSError as error:
        return JobMetrics(name, path, error=f"{type(error).__name__}: {error}")
    sha = hashlib.sha256(data).hexdigest()[:12]
    try:
        metrics = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        return JobMetrics(name, path, sha, error=f"not valid JSON ({error})")
    if not isinstance(metrics, dict):
        return JobMetrics(name, path, sha, error="not a JSON object")
    return JobMetrics(name, path, sha, metrics, timings=_timings(path.parent / "timings.json"))


def _timings(path: Path) -> dict:
    """``timings.json`` parsed (``{}`` if missing or unreadable: the tables show "-")."""
    try:
        timings = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {}
    return timings if isinstance(timings, dict) else {}


# -- formatting helpers ---------------------------------------------------------------------


def named_arms(arms: Mapping) -> list[tuple[str, Mapping]]:
    """The threshold experiments' arms in report order, the grid's one per threshold.

    Args:
        arms: ``scenario["arms"]`` (``learned``, ``learner_only``, ``expert_only``,
            ``sweep_best``, ``grid.per_threshold``).
    """
    rows = [
        (label, arms[key])
        for label, key in (
            ("learned", "learned"),
            ("learner only", "learner_only"),
            ("expert only", "expert_only"),
            ("sweep best", "sweep_best"),
        )
        if isinstance(arms.get(key), Mapping)
    ]
    grid = get(arms, "grid", "per_threshold") or []
    return rows + [(f"grid {fmt(g.get('threshold'), 'g')}", g) for g in grid]


def arms_table(arms: Mapping, first: Sequence[str] = ()) -> list[list[str]]:
    """Rows ``first + [arm, threshold, success, learner share, mean reward, delay]``.

    Args:
        arms: ``scenario["arms"]``.
        first: Cells put in front of every row (e.g. the cart mass).
    """
    rows = []
    for name, entry in named_arms(arms):
        arm = ScenarioArm.from_json(entry)
        no_limit = name == "learner only" and arm.threshold is None  # JSON has no inf
        rows.append(
            [
                *first,
                name,
                "inf" if no_limit else fmt(arm.threshold, ".4g"),
                fmt(arm.success_rate, ".2f"),
                fmt(arm.learner_share, ".3f"),
                fmt(arm.mean_reward, ".1f"),
                fmt(arm.median_handover_delay_s, ".2f"),
            ]
        )
    return rows


ARM_COLUMNS = [
    "arm",
    "threshold",
    "success",
    "learner share",
    "mean reward",
    "median hand-over delay (s)",
]


def cem_row(scenario: Mapping) -> list[str]:
    """A scenario's CEM run and where the learned threshold falls in the sweep.

    Args:
        scenario: ``metrics["scenarios"][mass]`` or ``metrics["scenario"]`` (its ``cem``
            and ``boundary``).

    Returns:
        Cells in ``CEM_COLUMNS`` order.
    """
    cem = CemSummary.from_json(scenario.get("cem"))
    boundary = scenario.get("boundary") or {}
    shrink = cem.sigma_shrink
    return [
        fmt(cem.mu0, ".4g"),
        fmt(cem.sigma0, ".4g"),
        fmt(cem.mu, ".4g"),
        fmt(cem.sigma, ".4g"),
        MISSING if shrink is None else f"{fmt(shrink, '.1f')}x",
        fmt(cem.converged_episode, "d"),
        fmt(boundary.get("largest_safe_sweep_threshold"), ".4g"),
        fmt(boundary.get("smallest_unsafe_sweep_threshold"), ".4g"),
    ]


CEM_COLUMNS = [
    "mu0",
    "sigma0",
    "learned mu",
    "sigma",
    "sigma shrink",
    "sigma <= sigma0 / 5 at episode",
    "largest safe sweep threshold",
    "smallest unsafe",
]
"""A sweep threshold is safe when it succeeds in at least 95% of its trials."""


# -- the jobs -------------------------------------------------------------------------------


def _grid_cell(arms: Mapping) -> str:
    """``"threshold: success, share / ..."`` over the grid's thresholds."""
    grid = [ScenarioArm.from_json(g) for g in get(arms, "grid", "per_threshold") or []]
    cells = [
        f"{fmt(g.threshold, 'g')}: {fmt(g.success_rate, '.2f')}, {fmt(g.learner_share, '.3f')}"
        for g in grid
    ]
    return " / ".join(cells) or MISSING


def _summary_row(mass: str, arms: Mapping) -> list[str]:
    """A cart mass's row of the state job's summary table."""
    learned, learner, expert, best = (
        ScenarioArm.from_json(arms.get(name))
        for name in ("learned", "learner_only", "expert_only", "sweep_best")
    )
    return [
        mass,
        fmt(learned.threshold, ".4g"),
        fmt(learned.success_rate, ".2f"),
        fmt(learned.learner_share, ".3f"),
        fmt(learner.success_rate, ".2f"),
        fmt(expert.success_rate, ".2f"),
        f"{fmt(best.threshold, '.4g')}: {fmt(best.success_rate, '.2f')}",
        _grid_cell(arms),
    ]


def state_section(metrics: Mapping) -> list[str]:
    """The fully observable job: summary per cart mass, CEM, and every arm.

    Args:
        metrics: ``results/cartpole_state/metrics.json``.
    """
    scenarios = metrics.get("scenarios") or {}
    lines = [
        f"Episodes of T = {fmt(metrics.get('episode_duration_s'), 'g')} s; the cart mass"
        f" changes at t' uniform in {fmt(metrics.get('disturbance_time_range_s'))} s. Learner"
        f" alone at nominal mass: {fmt(metrics.get('learner_alone_nominal'))}. Held-out force"
        f" RMSE {fmt(get(metrics, 'heldout', 'rmse'), '.2f')} N, 95% interval coverage"
        f" {fmt(get(metrics, 'heldout', 'coverage_95'), '.3f')}.",
        "",
    ]
    summary = [_summary_row(mass, s.get("arms") or {}) for mass, s in scenarios.items()]
    lines += table(
        [
            "cart mass",
            "learned threshold",
            "success",
            "learner share",
            "learner only",
            "expert only",
            "sweep best: success",
            "grid threshold: success, learner share",
        ],
        summary,
    )
    lines += ["", "CEM per scenario:", ""]
    cem = [[mass, *cem_row(s)] for mass, s in scenarios.items()]
    lines += table(["cart mass", *CEM_COLUMNS], cem)
    lines += ["", "Every arm:", ""]
    rows = [r for mass, s in scenarios.items() for r in arms_table(s.get("arms") or {}, [mass])]
    lines += table(["cart mass", *ARM_COLUMNS], rows)
    return lines + deployable_lines(metrics) + seed_safety_lines(metrics)


def seed_safety_lines(metrics: Mapping) -> list[str]:
    """With several training seeds: per family and seed, the deployable switch's success minus
    the expert's and its learner share, then every arm's spread (none for one seed)."""
    spread = metrics.get("seed_spread")
    if not spread or "deployable" not in spread:
        return []
    seeds = spread["training_seeds"]
    families = spread["deployable"]["families"]
    first = get(metrics, "deployable", "families") or {}
    rows = []
    for label, arms in families.items():
        ours, expert = arms["deployable"], arms["expert_only"]
        gaps = [
            d - e
            for d, e in zip(
                ours["success_rate"]["values"], expert["success_rate"]["values"], strict=True
            )
        ]
        rows.append(
            [
                label,
                fmt(get(first, label, "arms", "deployable", "trials")),
                " / ".join(fmt(gap, "+.3f") for gap in gaps),
                " / ".join(fmt(v, ".3f") for v in ours["success_rate"]["values"]),
                " / ".join(fmt(v, ".3f") for v in ours["learner_share"]["values"]),
            ]
        )
    header = ["family", "trials", "success minus expert's", "success", "learner share"]
    seed_list = ", ".join(str(seed) for seed in seeds)
    lines = ["", f"### The deployable switch per training seed ({seed_list})", ""]
    lines += table(header, rows)
    return lines + [""] + spread_lines(spread, level=3)


def deployable_lines(metrics: Mapping) -> list[str]:
    """The deployable switch's tables, one heading level down (none without its study)."""
    if "deployable" not in metrics:
        return []
    report = deployable_report(metrics["deployable"])
    return ["", *(line.replace("## ", "### ", 1) for line in report)]


def size_lines(size: Mapping | None) -> list[str]:
    """The mean switching uncertainty after ``t'`` against the object's size, as a line.

    Args:
        size: ``metrics["uncertainty_vs_object_size"]`` (``None``: no line).
    """
    if not size:
        return []
    terciles = ", ".join(
        f"{fmt(get(b, 'size_range_m', 0), '.2f')}-{fmt(get(b, 'size_range_m', 1), '.2f')} m:"
        f" {fmt(b.get('median_uncertainty'), '.3g')}"
        for b in size.get("by_size_tercile") or []
    )
    return [
        f"Mean uncertainty after t' against object size (learner only): Spearman"
        f" {fmt(size.get('spearman_size_vs_uncertainty'), '.2f')}; median by size tercile"
        f" {terciles or MISSING}."
    ]


def vision_section(metrics: Mapping) -> list[str]:
    """The camera job: the checks, the uncertainty's separation, CEM and every arm.

    Args:
        metrics: ``results/cartpole_vision/metrics.json``.
    """
    lines = [
        f"Learner alone without objects: {fmt(metrics.get('learner_alone'))} (success rate"
        f" {fmt(metrics.get('learner_alone_success_rate'), '.2f')}). Rendered demonstration"
        f" frames with novel-object pixels: {fmt(metrics.get('training_frames_with_object'), 'd')}"
        f" of {fmt(metrics.get('training_frames'), 'd')}. Held-out force RMSE"
        f" {fmt(get(metrics, 'heldout', 'rmse'), '.2f')} N, 95% coverage"
        f" {fmt(get(metrics, 'heldout', 'coverage_95'), '.3f')}.",
    ]
    if "switching_uncertainty" in metrics:
        lines.append(f"The switch compares the {metrics['switching_uncertainty']}.")
    rounds = metrics.get("dagger") or []
    if rounds:
        before = ", ".join(fmt(r.get("learner_success_rate_before_refit"), ".2f") for r in rounds)
        lines.append(
            f"DAgger rounds: the learner alone on each round's starts, before its refit: {before}."
        )
    lines += size_lines(metrics.get("uncertainty_vs_object_size"))
    separation = metrics.get("uncertainty_separation") or {}
    rows = [
        [
            scheme,
            fmt(values.get("auroc"), ".3f"),
            fmt(values.get("auroc_before_vs_after"), ".3f"),
            fmt(values.get("median_without_object"), ".3g"),
            fmt(values.get("median_after_object"), ".3g"),
        ]
        for scheme, values in separation.items()
    ]
    lines += ["", "Uncertainty with and without the novel object:", ""]
    lines += table(
        [
            "sampling",
            "AUROC (object-free twins vs after t')",
            "AUROC (before vs after t')",
            "median without object",
            "median after t'",
        ],
        rows,
    )
    scenario = metrics.get("scenario") or {}
    lines += ["", "CEM:", ""]
    lines += table(CEM_COLUMNS, [cem_row(scenario)])
    lines += ["", "Every arm (the novel object appears at t'):", ""]
    lines += table(ARM_COLUMNS, arms_table(scenario.get("arms") or {}))
    return lines + deployable_lines(metrics)


def _uncertainty_order(name: str) -> tuple[int, str]:
    """Sort key: total, epistemic, aleatoric, then any other name."""
    known = ("total", "epistemic", "aleatoric")
    return (known.index(name) if name in known else len(known), name)


def imitation_section(metrics: Mapping) -> list[str]:
    """The imitation checks: learner alone, calibration, uncertainty AUROC, expert compute.

    Args:
        metrics: ``results/imitation/metrics.json``.
    """
    alone = metrics.get("learner_alone") or {}
    separation = metrics.get("uncertainty_separation") or {}
    compute = metrics.get("expert_compute") or {}
    ratio = get(metrics, "timings", "expert_compute", "ratio")
    rows = [
        [
            "demonstration samples (episodes)",
            f"{fmt(get(metrics, 'demonstrations', 'samples'), 'd')}"
            f" ({fmt(get(metrics, 'demonstrations', 'episodes'), 'd')})",
        ],
        [
            "learner alone, seeded hanging starts",
            f"{fmt(alone.get('successes'), 'd')} / {fmt(alone.get('trials'), 'd')}",
        ],
        ["held-out force RMSE (N)", fmt(get(metrics, "heldout", "rmse"), ".3f")],
        ["held-out 95% interval coverage", fmt(get(metrics, "heldout", "coverage_95"), ".3f")],
        [
            "learner alone after the disturbance",
            f"{fmt(separation.get('learner_success_after_disturbance'), 'd')}"
            f" / {fmt(separation.get('runs'), 'd')}",
        ],
        [
            f"expert solve time, hand-over at {fmt(compute.get('handover_time_requested'), 'g')} s"
            " / expert only",
            fmt(ratio, ".2f"),
        ],
    ]
    lines = table(["check", "result"], rows)
    lines += [
        "",
        f"Uncertainty, nominal runs vs 1 s after the cart mass drops to"
        f" {fmt(separation.get('disturbance_cart_mass'), 'g')} kg:",
        "",
    ]
    auroc = [
        [
            name,
            fmt(get(separation, "auroc", name), ".3f"),
            fmt(get(separation, "median_nominal", name), ".4g"),
            fmt(get(separation, "median_disturbed", name), ".4g"),
        ]
        for name in sorted(separation.get("auroc") or {}, key=_uncertainty_order)
    ]
    return lines + table(["uncertainty", "AUROC", "median nominal", "median disturbed"], auroc)


def swingup_section(metrics: Mapping) -> list[str]:
    """The expert alone swinging up from the hanging state.

    Args:
        metrics: ``results/swingup/metrics.json``.
    """
    mpc = metrics.get("mpc") or {}
    rows = [
        ["success at T", fmt(metrics.get("success"))],
        ["simulated (s)", fmt(metrics.get("simulated_s"), "g")],
        ["time to upright (s)", fmt(metrics.get("time_to_upright_s"), ".2f")],
        ["final theta, wrapped (rad)", fmt(metrics.get("final_theta_wrapped"), ".3g")],
        ["max \\|force\\| (N)", fmt(metrics.get("max_abs_force"), ".3f")],
        ["max \\|x\\| (m)", fmt(metrics.get("max_abs_x"), ".3f")],
        [
            "horizon N, period (s)",
            f"{fmt(get(metrics, 'config', 'horizon'), 'd')},"
            f" {fmt(get(metrics, 'config', 'period'), 'g')}",
        ],
        ["MPC solves", fmt(mpc.get("solves"), "d")],
        [
            "MPC solve median / p90 / max (ms, wall clock)",
            " / ".join(fmt(mpc.get(k), ".2f") for k in ("median_ms", "p90_ms", "max_ms")),
        ],
    ]
    return table(["figure", "value"], rows)


SECTIONS: dict[str, tuple[str, Callable[[Mapping], list[str]]]] = {
    "cartpole_state": ("Fully observable cart-pole (the main job)", state_section),
    "cartpole_state_full": (
        "Fully observable cart-pole at full size (`--config_name full`)",
        state_section,
    ),
    "cartpole_state_deployable_full": (
        "Fully observable cart-pole, three training seeds (`--config_name deployable_full`)",
        state_section,
    ),
    "cartpole_vision": ("Partially observable cart-pole (camera images)", vision_section),
    "cartpole_vision_full": (
        "Partially observable cart-pole at full size (`--config_name full`)",
        vision_section,
    ),
    "imitation": ("Imitation checks", imitation_section),
    "swingup": ("Expert swing-up", swingup_section),
    "expert_recovery": ("The expert alone after a plant change", recovery_section),
    "driving/expert": ("The driving expert (`make drive-expert`)", driving_section),
}
"""Job folder -> (title, renderer), in the order the file lists them."""


# -- the file -------------------------------------------------------------------------------


def job_section(job: JobMetrics, results_label: str) -> list[str]:
    """A job's heading, its source line (path and sha256) and its tables.

    Args:
        job: The job's metrics as read.
        results_label: How the results folder is named in the text.
    """
    title, render = SECTIONS.get(job.name, (job.name, None))
    source = f"`{results_label}/{job.name}/{METRICS_FILE}`"
    lines = [f"## {title}", ""]
    if job.sha256 is None and job.error is None:
        return lines + [f"Status: not run (no {source}).", ""]
    lines += [f"From {source}, sha256 `{job.sha256 or MISSING}`.", ""]
    if job.error is not None:
        return lines + [f"Could not be read: {job.error}.", ""]
    if render is None:
        return lines + ["No tables are defined for this job.", ""]
    try:
        body = render(job.metrics | {"timings": job.timings})
    except (AttributeError, KeyError, TypeError, ValueError) as error:
        body = [f"Could not be rendered: {type(error).__name__}: {error}."]
    return lines + body + [""]


def results_markdown(
    results_dir: Path, results_label: str | None = None, keep: dict | None = None
) -> str:
    """The results file: every job's tables from its ``metrics.json``, with its sha256.

    Args:
        results_dir: The folder holding one folder per job (``results``).
        results_label: How the folder is named in the text (default: ``results_dir`` as given).
        keep: Sections of the previous file (``previous_sections``) to keep, marked as kept,
            for the jobs this folder has no metrics of (default: none, ``not run``).

    Returns:
        Markdown text, starting with the line that says it is generated.
    """
    results_dir = Path(results_dir)
    label = str(results_dir).rstrip("/") if results_label is None else results_label
    present = sorted(p.parent.name for p in results_dir.glob(f"*/{METRICS_FILE}"))
    names = list(SECTIONS) + [name for name in present if name not in SECTIONS]
    lines = [
        f"Generated by `safe-mpc-results` from `{label}/*/{METRICS_FILE}`: do not edit by"
        " hand, run the command again.",
        "",
        "# Results",
        "",
        "Each section names the sha256 (first 12 hex digits) of the `metrics.json` it was"
        " rendered from. Success is the paper's terminal test at T; learner share is the share"
        " of control steps after t' that the learner drove.",
        "",
    ]
    for name in names:
        job = read_job(results_dir, name)
        title = SECTIONS.get(name, (name, None))[0]
        if job.sha256 is None and job.error is None and title in (keep or {}):
            lines += [f"## {title}", "", KEPT_NOTE, "", *keep[title]]
            continue
        lines += job_section(job, label)
    return "\n".join(lines).rstrip("\n") + "\n"


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point: writes the results file atomically.

    Args:
        argv: Command-line arguments (default ``sys.argv[1:]``).
    """
    parser = argparse.ArgumentParser(
        description="Render the result tables from results/*/metrics.json."
    )
    parser.add_argument("--results", default="results", help="results folder (default: results)")
    parser.add_argument(
        "--output", default="docs/results.md", help="file to write (default: docs/results.md)"
    )
    parser.add_argument(
        "--keep-missing",
        action="store_true",
        help="keep the output file's sections of jobs this results folder has not run",
    )
    args = parser.parse_args(argv)
    output = Path(args.output)
    keep = None
    if args.keep_missing and output.exists():
        keep = previous_sections(output.read_text())
    path = write_text(output, results_markdown(Path(args.results), keep=keep))
    print(f"results tables written to {path}")


if __name__ == "__main__":
    main()
