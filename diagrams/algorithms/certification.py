"""Certifying a switching threshold on fresh rollouts: a failure-rate bound and a Learn-then-Test
choice, checked on a second fresh set.

After CEM has learned a threshold, ``certify`` calibrates on rollouts no learning has seen:

1. the expert alone on ``trials`` calibration trials gives its failure rate; the risk to
   certify is that rate plus ``tolerance``;
2. a ladder of candidate thresholds (the learned one times ``ladder_factors``, smallest
   first: the smallest hands over soonest, the safest) is tested in that fixed order on the
   same calibration trials (Learn then Test with fixed-sequence testing, Angelopoulos et al.
   2021): a candidate is certified when the exact binomial p-value of "its failure rate
   exceeds the risk" is at most ``delta``, and testing stops at the first candidate that is
   not (so no rollouts are spent above it). With probability at least ``1 - delta`` over the
   calibration trials, the chosen candidate's failure rate is at most the risk. Without any
   certified candidate the choice falls back to the expert alone (threshold 0, armed from
   t = 0: ``falls_back``);
3. every tested candidate and the learned threshold get a one-sided Clopper-Pearson upper
   bound on their failure rate at confidence ``1 - delta`` (a candidate is certified exactly
   when its bound is at most the risk: the exact binomial test and the Clopper-Pearson bound
   are dual);
4. the certified bound of the choice (``failure_rate_bound``) is the risk, or, when it falls
   back to the expert, the expert's own Clopper-Pearson bound; the choice runs on a second
   fresh set, whose observed failure rate is compared with that bound. (The comparison is a
   check, not a second guarantee: a threshold whose true rate sits just below the risk
   exceeds it on a finite set about half the time.)

A candidate's (and the learned threshold's) calibration trials run in blocks of
``block_trials``, and stop once its failures exceed the most that could still certify it: more
trials cannot lower a failure count, so the verdict is the one all ``trials`` would give, and a
rejected candidate costs only the trials that rejected it (its entry names the trials it ran).

Every trial is named by seed words under ``seed`` with its own tag, so the calibration and
confirmation sets are disjoint from each other and from CEM's and the evaluation's.
"""

import dataclasses
import math
from collections.abc import Sequence

from diagrams.algorithms.statistics import clopper_pearson_upper, failure_p_value, learn_then_test
from diagrams.disturbances import DisturbanceFamily
from diagrams.runtime.pool import RolloutPool, RolloutSpec

CALIBRATION_TAG = 104729
"""Seed word of the calibration trials."""

CONFIRMATION_TAG = 130363
"""Seed word of the second fresh set."""


@dataclasses.dataclass
class CertificationConfig:
    """Calibration of a learned threshold.

    Attributes:
        trials: Calibration trials per candidate (and for the expert alone).
        confirmation_trials: Trials of the second fresh set.
        ladder_factors: Candidates are the learned threshold times these (sorted ascending;
            1 keeps the learned threshold itself among them).
        delta: The certificate may be wrong with probability at most ``delta``.
        seed: Seed of the calibration and confirmation trials.
        block_trials: A candidate's calibration trials run in blocks of this many, and stop
            once its verdict is reached (0: all at once).
    """

    trials: int = 200  # 0 failures certify a 2% risk at delta 0.05 from 149 trials on
    confirmation_trials: int = 200
    ladder_factors: list[float] = dataclasses.field(
        default_factory=lambda: [0.25, 0.5, 1.0, 2.0]
    )  # octaves around the learned threshold
    delta: float = 0.05
    seed: int = 271828
    block_trials: int = 10  # five per worker on two cores

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        if self.trials < 1 or self.confirmation_trials < 1:
            raise ValueError("CertificationConfig.trials and confirmation_trials must be >= 1")
        if not self.ladder_factors or not all(
            math.isfinite(f) and f > 0 for f in self.ladder_factors
        ):
            raise ValueError(
                "CertificationConfig.ladder_factors must be a non-empty list of finite "
                f"factors > 0, got {self.ladder_factors}"
            )
        if not 0 < self.delta < 1:
            raise ValueError(f"CertificationConfig.delta must lie in (0, 1), got {self.delta}")
        if int(self.block_trials) != self.block_trials or self.block_trials < 0:
            raise ValueError(
                f"CertificationConfig.block_trials must be an integer >= 0, got {self.block_trials}"
            )


@dataclasses.dataclass(frozen=True)
class Trials:
    """Where a set of trials comes from: the disturbance family, its window and ``T``."""

    disturbance: DisturbanceFamily | None
    disturbance_time_range: tuple[float, float]
    duration: float


def run_trials(
    pool: RolloutPool,
    trials: Trials,
    threshold: float,
    seed_words: Sequence[tuple],
    armed: bool = False,
    desc: str | None = None,
    probes: tuple[str, ...] = (),
) -> list:
    """``threshold`` on one rollout per entry of ``seed_words`` (outcomes in order; ``armed``:
    from t = 0; ``desc`` labels a progress bar; ``probes``: the extra measurements asked for)."""
    specs = [
        RolloutSpec(
            threshold=float(threshold),
            seed_words=tuple(words),
            disturbance=trials.disturbance,
            disturbance_time_range=tuple(trials.disturbance_time_range),
            duration=trials.duration,
            armed_from_start=armed,
            probes=probes,
        )
        for words in seed_words
    ]
    return pool.map(specs, desc)


def _failures(outcomes: list) -> int:
    return int(sum(not o.success for o in outcomes))


def _candidate(threshold: float, failures: int, trials: int, risk: float, delta: float) -> dict:
    return {
        "threshold": float(threshold),
        "failures": failures,
        "trials": trials,
        "p_value": failure_p_value(failures, trials, risk),
        "failure_rate_upper_bound": clopper_pearson_upper(failures, trials, 1.0 - delta),
    }


def most_certified_failures(trials: int, risk: float, delta: float) -> int:
    """The most failures in ``trials`` that still certify ``risk`` at ``delta`` (-1: none)."""
    failures = -1
    while failures + 1 <= trials and failure_p_value(failures + 1, trials, risk) <= delta:
        failures += 1
    return failures


def _sequential(run, seed_words: list, allowed: int, block: int) -> tuple[int, int]:
    """``(failures, trials run)`` of ``run(seed_words)`` in blocks of ``block`` (0: one),
    stopped once the failures exceed ``allowed`` (after the first block: a candidate that
    nothing could certify still gets a measured failure rate)."""
    failures, done = 0, 0
    step = block if block > 0 else len(seed_words)
    while done < len(seed_words) and (done == 0 or failures <= allowed):
        failures += _failures(run(seed_words[done : done + step]))
        done = min(done + step, len(seed_words))
    return failures, done


def _test_ladder(run, ladder: list[float], config: CertificationConfig, risk: float):
    """``(tested, chosen)``: the candidates tested in order, smallest first, until the first
    that is not certified (fixed-sequence testing), and the last certified one (``None``).
    ``run(threshold, name)`` gives a candidate's ``(failures, trials run)``."""
    tested: dict[float, dict] = {}
    chosen = None
    for threshold in ladder:
        failures, trials = run(threshold, f"{threshold:.4g}")
        tested[threshold] = _candidate(threshold, failures, trials, risk, config.delta)
        counts = [entry["failures"] for entry in tested.values()]
        index = learn_then_test(list(tested), counts, config.trials, risk, config.delta)
        if index != len(tested) - 1:
            break  # nothing above the first rejection is tested
        chosen = threshold
    return tested, chosen


def certify(
    pool: RolloutPool,
    trials: Trials,
    learned: float,
    config: CertificationConfig,
    tolerance: float,
    progress: bool = False,
    armed: bool = False,
    upper: float = math.inf,
) -> dict:
    """Calibrates ``learned`` (see the module's docstring); ``progress`` shows a bar per set;
    ``armed`` arms every candidate's switch from t = 0 (a switch that does not know ``t'``);
    no candidate exceeds ``upper`` (the switch's largest meaningful threshold).

    Returns:
        ``{"risk", "expert_failures", "candidates": [...tested, smallest first],
        "learned": {...}, "chosen_threshold", "falls_back", "chosen": {...},
        "failure_rate_bound", "confirmation": {"failures", "trials", "failure_rate",
        "failure_rate_upper_bound", "within_bound"}}``;
        the learned threshold's and the chosen one's entries carry
        ``failure_rate_upper_bound``.
    """
    config.validate()
    calibration = [(config.seed, CALIBRATION_TAG, i) for i in range(config.trials)]

    def label(name: str) -> str | None:
        return f"certification: {name}" if progress else None

    expert = run_trials(pool, trials, 0.0, calibration, True, label("expert"))
    expert_failures = _failures(expert)
    risk = min(expert_failures / config.trials + tolerance, 1.0 - 1e-12)
    ladder = sorted({min(float(learned) * factor, upper) for factor in config.ladder_factors})

    allowed = most_certified_failures(config.trials, risk, config.delta)

    def run(threshold: float, name: str) -> tuple[int, int]:
        def block(words: list) -> list:
            return run_trials(pool, trials, threshold, words, armed, desc=label(name))

        return _sequential(block, calibration, allowed, config.block_trials)

    tested, chosen = _test_ladder(run, ladder, config, risk)
    if float(learned) not in tested:
        failures, ran = run(learned, "learned")
        tested[float(learned)] = _candidate(learned, failures, ran, risk, config.delta)
    chosen_threshold = 0.0 if chosen is None else chosen
    if chosen is None:
        chosen_entry = _candidate(0.0, expert_failures, config.trials, risk, config.delta)
    else:
        chosen_entry = tested[chosen]
    confirmation = [(config.seed, CONFIRMATION_TAG, i) for i in range(config.confirmation_trials)]
    confirmed = run_trials(
        pool, trials, chosen_threshold, confirmation, armed or chosen is None, label("second set")
    )
    confirmed_failures = _failures(confirmed)
    rate = confirmed_failures / config.confirmation_trials
    bound = chosen_entry["failure_rate_upper_bound"] if chosen is None else risk
    return {
        "risk": risk,
        "delta": config.delta,
        "expert_failures": expert_failures,
        "calibration_trials": config.trials,
        "candidates": [tested[t] for t in ladder if t in tested],
        "learned": tested[float(learned)],
        "chosen_threshold": chosen_threshold,
        "falls_back": chosen is None,
        "chosen": chosen_entry,
        "failure_rate_bound": bound,
        "confirmation": {
            "failures": confirmed_failures,
            "trials": config.confirmation_trials,
            "failure_rate": rate,
            "failure_rate_upper_bound": clopper_pearson_upper(
                confirmed_failures, config.confirmation_trials, 1.0 - config.delta
            ),
            "within_bound": bool(rate <= bound),
        },
    }


def ladder_rows(certification: dict) -> list[list[str]]:
    """Report rows ``[threshold, failures/trials, p-value, bound, certified]`` per candidate."""
    delta = certification["delta"]
    return [
        [
            f"{c['threshold']:.4g}",  # a candidate is finite
            f"{c['failures']}/{c['trials']}",
            f"{c['p_value']:.3g}",
            f"{c['failure_rate_upper_bound']:.3f}",
            "yes" if c["p_value"] <= delta else "no",
        ]
        for c in certification["candidates"]
    ]
