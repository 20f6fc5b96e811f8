"""Algorithm 2: the Cross-Entropy Method learns the uncertainty threshold from Simulator rollouts.

Per CEM episode ``i``: draw ``n_ro`` thresholds from ``N(mu, sigma^2)``; run each threshold's
rollouts of the hybrid diagram (the learner drives from the start; the cart mass changes at
``t'`` drawn per rollout; the switch is armed from ``t'``); score each rollout with the paper's
reward (+1 per control step on the learner after ``t'``, plus ``T`` — the number of steps — if the
task succeeded at the end, whoever drove); refit ``mu, sigma^2`` to the ``b_max`` thresholds with
the best mean reward; redo the episode (fresh draws) if fewer than ``b_min`` rollouts succeeded.

Common random numbers: Algorithm 2 resets the environment once per episode, and so does this:
each episode draws ``environments_per_episode`` environments (start state, ``t'``, mask seed)
and every threshold of the episode is rolled out in the same ones. With a fresh environment
per rollout the reward differences between thresholds drown in the differences between draws
(measured: the elite set was picked by the draws and sigma collapsed around the initial mu).

Positivity: a threshold is a variance, so negative draws are meaningless; they are redrawn
(rejection sampling, i.e. ``N(mu, sigma^2)`` truncated to ``(0, inf)``).

Determinism: every random number of a rollout (its start, ``t'``, the policy's dropout masks)
comes from ``SeedSequence([seed, episode, attempt, rollout])``, and every threshold draw from
``SeedSequence([seed, episode, attempt])``, so the result is identical for any number of worker
processes and after a resume from the per-episode checkpoint.

Parallelism: rollouts run in a ``multiprocessing`` pool whose workers each build their own
diagram (``RolloutWorker``); ``workers=1`` runs in-process. A cluster engine would replace the
pool's ``map`` only (see the README).
"""

import dataclasses
import json
import math
import multiprocessing
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from diagrams.study.outputs import write_json
from diagrams.study.statistics import draw_hanging_start
from systems.perception.novel_object import NovelObjectConfig, NovelObjectSpec

# -- rollout specification and workers ------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RolloutSpec:
    """Everything that defines one rollout; picklable, so it can cross to a worker."""

    threshold: float
    seed_words: tuple[int, ...]  # SeedSequence entropy of this rollout
    cart_mass: float | None  # the cart mass from t' on (None: unchanged)
    disturbance_time_range: tuple[float, float]
    duration: float
    armed_from_start: bool = False  # arm the switch at t = 0 instead of t' (expert-only arm)
    novel_objects: NovelObjectConfig | None = None  # draw an object appearing at t' from this
    uncertainty_window: float = 1.0  # mean_uncertainty_after averages over [t', t' + this)
    record_uncertainty: bool = False  # return the (time, total uncertainty) trace
    relabel: bool = False  # return the visited states and the expert's labels (DAgger)


@dataclasses.dataclass(frozen=True)
class RolloutOutcome:
    """What CEM and the evaluation keep of a rollout."""

    threshold: float
    reward: float
    success: bool
    learner_share: float
    disturbance_time: float
    handover_delay: float  # handover time - t' (nan if no hand-over)
    expert_solve_ms: float
    object_size: float = math.nan  # the novel object's size (nan: none)
    mean_uncertainty_after: float = math.nan  # mean switching uncertainty in the window after t'
    max_uncertainty_before: float = math.nan  # largest switching uncertainty before t'
    median_decision_ms: float = math.nan  # the policy's median decision time in this rollout
    uncertainty_trace: list | None = None  # [[time, switching uncertainty], ...] if asked for
    states: np.ndarray | None = None  # (ticks, 4) states at the control ticks (``relabel``)
    expert_labels: np.ndarray | None = None  # (ticks,) the expert's force at each (``relabel``)

    def to_dict(self) -> dict:
        """Plain-dict form for JSON, without the wall-clock fields (``TIMING_FIELDS``): what
        is written into histories and metrics must not depend on the machine's load. The
        DAgger arrays are left out too."""
        data = dataclasses.asdict(self)
        for name in TIMING_FIELDS + ("states", "expert_labels"):
            data.pop(name)
        return data


TIMING_FIELDS = ("expert_solve_ms", "median_decision_ms")
"""``RolloutOutcome`` fields that measure wall-clock time."""


def rollout_draws(spec: RolloutSpec) -> tuple[np.ndarray, float, int, NovelObjectSpec | None]:
    """The start, the disturbance time, the policy seed and the novel object of a rollout.

    All come from the rollout's own seed; the object is drawn last, so adding objects leaves
    the other draws unchanged.
    """
    rng = np.random.default_rng(np.random.SeedSequence(list(spec.seed_words)))
    start = draw_hanging_start(rng)
    low, high = spec.disturbance_time_range
    disturbance_time = float(rng.uniform(low, high))
    policy_seed = int(rng.integers(2**31 - 1))
    novel_object = None
    if spec.novel_objects is not None:
        novel_object = NovelObjectSpec.draw(spec.novel_objects, rng)
    return start, disturbance_time, policy_seed, novel_object


class RolloutWorker:
    """Runs ``RolloutSpec``s on a ``HybridRollout`` built by ``factory`` (once per process)."""

    def __init__(self, factory: Callable[[], object]) -> None:
        self.rollout = factory()

    def __call__(self, spec: RolloutSpec) -> RolloutOutcome:
        from diagrams.hybrid import Disturbance

        start, disturbance_time, policy_seed, novel_object = rollout_draws(spec)
        decisions_before = len(self.rollout.policy.decision_ms)
        result = self.rollout.run(
            start,
            spec.duration,
            threshold=spec.threshold,
            disturbance=Disturbance(disturbance_time, spec.cart_mass, novel_object),
            arm_time=0.0 if spec.armed_from_start else None,
            policy_seed=policy_seed,
        )
        logs = result.logs
        times = logs["time"][: logs["uncertainty"].shape[0]]
        # The entry the switch compares (SwitchConfig.uncertainty: total by default).
        total = logs["uncertainty"][:, self.rollout.switch.uncertainty_index]
        after = (times >= disturbance_time) & (times < disturbance_time + spec.uncertainty_window)
        before = times < disturbance_time
        decisions = self.rollout.policy.decision_ms[decisions_before:]
        del self.rollout.policy.decision_ms[:]  # bounded memory over thousands of rollouts
        trace = None
        if spec.record_uncertainty:
            trace = np.stack([times, total], axis=1).tolist()
        states = labels = None
        if spec.relabel:
            # The state each control tick decided from, and what the expert would have done.
            states = logs["state"][: logs["control"].shape[0]]
            labels = self.rollout.expert.label_states(states)
        return RolloutOutcome(
            threshold=spec.threshold,
            reward=result.reward,
            success=bool(result.success),
            learner_share=result.learner_share,
            disturbance_time=disturbance_time,
            handover_delay=result.handover_time - disturbance_time,
            expert_solve_ms=result.expert_solve_ms,
            object_size=math.nan if novel_object is None else float(novel_object.size),
            mean_uncertainty_after=float(np.mean(total[after])) if after.any() else math.nan,
            max_uncertainty_before=float(np.max(total[before])) if before.any() else math.nan,
            median_decision_ms=float(np.median(decisions)) if decisions else math.nan,
            uncertainty_trace=trace,
            states=states,
            expert_labels=labels,
        )


_WORKER: RolloutWorker | None = None


def _initialize_worker(factory) -> None:
    global _WORKER
    import torch

    torch.set_num_threads(1)
    _WORKER = RolloutWorker(factory)


def _run_in_worker(spec: RolloutSpec) -> RolloutOutcome:
    assert _WORKER is not None
    return _WORKER(spec)


class RolloutPool:
    """Maps rollout specs to outcomes, in order, over ``workers`` processes (1: in-process).

    Args:
        factory: A picklable callable building the ``HybridRollout`` (e.g. a
            ``functools.partial``); each worker calls it once.
        workers: Number of processes.
    """

    def __init__(self, factory: Callable[[], object], workers: int = 1) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = workers
        self._factory = factory
        self._local: RolloutWorker | None = None
        self._pool = None
        if workers > 1:
            context = multiprocessing.get_context("forkserver" if os.name != "nt" else "spawn")
            self._pool = context.Pool(workers, _initialize_worker, (factory,))

    def map(self, specs: Sequence[RolloutSpec]) -> list[RolloutOutcome]:
        """Outcomes of ``specs``, in their order."""
        if self._pool is not None:
            return self._pool.map(_run_in_worker, specs, chunksize=1)
        if self._local is None:
            self._local = RolloutWorker(self._factory)
        return [self._local(spec) for spec in specs]

    def close(self) -> None:
        """Stops the worker processes."""
        if self._pool is not None:
            self._pool.close()
            self._pool.join()
            self._pool = None

    def __enter__(self) -> "RolloutPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- CEM ------------------------------------------------------------------------------------


@dataclasses.dataclass
class CemConfig:
    """Settings of Algorithm 2.

    Attributes:
        episodes: ``n_RL``, CEM episodes.
        rollouts_per_episode: ``n_ro``, thresholds drawn per episode.
        environments_per_episode: Environments (start, ``t'``, seed) shared by every threshold
            of an episode; a threshold's reward is its mean over them.
        elite_count: ``b_max``, the best rollouts the distribution is refitted to.
        min_successes: ``b_min``; an episode with fewer successful rollouts is redrawn.
        max_attempts: Redraws per episode before the episode is accepted anyway (recorded).
        sigma_floor_fraction: ``sigma`` never drops below this share of the initial sigma
            (keeps the search alive; 0 disables).
        smoothing: The refit is ``mu <- a mu_elite + (1 - a) mu`` (de Boer et al. 2005's
            smoothed update; 1 is the plain refit).
        sigma_smoothing: Likewise ``sigma <- b sigma_elite + (1 - b) sigma``; ``None``: ``b = a``.
            The elite's spread is far smaller than the search's, so a plain or lightly smoothed
            refit collapses sigma in one or two episodes (measured: one environment that failed
            every threshold above 23 in the first episode shrank sigma 3x, and CEM never again
            sampled the optimum near 30); a smaller ``b`` keeps exploring while ``mu`` moves.
        initial_quantiles: The initial ``mu +- sigma`` spans these quantiles of the learner's
            uncertainty on held-out demonstrations (the data-driven start).
        duration: Episode length ``T`` (s).
        disturbance_time_range: ``t'`` is uniform in this window (s).
        seed: Seed of every draw.
    """

    episodes: int = 8  # with sigma_smoothing 0.3, sigma shrinks 5x in about 6-7 episodes
    rollouts_per_episode: int = 10  # n_ro thresholds per episode
    environments_per_episode: int = 4  # each threshold's mean reward over 4 shared environments
    elite_count: int = 3  # b_max: the top quarter, the usual CEM elite ratio
    min_successes: int = 3  # b_min: at least an elite set's worth must succeed
    max_attempts: int = 3  # bounded redraws: a hopeless scenario still terminates
    sigma_floor_fraction: float = 0.0  # sigma may shrink freely
    smoothing: float = 0.7  # in de Boer et al.'s recommended 0.6-0.9
    sigma_smoothing: float | None = 0.3  # sigma shrinks at most ~0.7x per episode
    initial_quantiles: list[float] = dataclasses.field(
        default_factory=lambda: [0.5, 0.999]
    )  # from the typical to the rarest nominal uncertainty
    duration: float = 4.0  # the expert recovers within ~2.5 s of a disturbance in [0.2, 1] s
    disturbance_time_range: list[float] = dataclasses.field(
        default_factory=lambda: [0.2, 1.0]
    )  # during the swing-up, when the disturbance is dangerous
    seed: int = 0

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        if self.episodes < 1:
            raise ValueError(f"CemConfig.episodes must be >= 1, got {self.episodes}")
        if self.rollouts_per_episode < 2:
            raise ValueError("CemConfig.rollouts_per_episode must be >= 2")
        if self.environments_per_episode < 1:
            raise ValueError("CemConfig.environments_per_episode must be >= 1")
        if not 2 <= self.elite_count <= self.rollouts_per_episode:
            raise ValueError("CemConfig.elite_count must lie in [2, rollouts_per_episode]")
        if not 0 <= self.min_successes <= self.rollouts_per_episode * self.environments_per_episode:
            raise ValueError(
                "CemConfig.min_successes must lie in [0, rollouts_per_episode * "
                "environments_per_episode]"
            )
        if self.max_attempts < 1:
            raise ValueError("CemConfig.max_attempts must be >= 1")
        if not 0 < self.smoothing <= 1:
            raise ValueError(f"CemConfig.smoothing must lie in (0, 1], got {self.smoothing}")
        if self.sigma_smoothing is not None and not 0 < self.sigma_smoothing <= 1:
            raise ValueError(
                f"CemConfig.sigma_smoothing must lie in (0, 1] or be null, "
                f"got {self.sigma_smoothing}"
            )
        low, high = self.initial_quantiles
        if not 0 <= low < high <= 1:
            raise ValueError("CemConfig.initial_quantiles must be 0 <= low < high <= 1")
        low, high = self.disturbance_time_range
        if not 0 <= low <= high < self.duration:
            raise ValueError("CemConfig.disturbance_time_range must lie inside [0, duration)")


def initial_distribution(
    uncertainties: np.ndarray, quantiles: Sequence[float]
) -> tuple[float, float]:
    """``(mu, sigma)`` so that ``mu +- sigma`` spans the given quantiles of ``uncertainties``."""
    finite = np.asarray(uncertainties, dtype=float)
    finite = finite[np.isfinite(finite)]
    if finite.size == 0:
        raise ValueError("initial_distribution needs finite uncertainties")
    low, high = np.quantile(finite, quantiles)
    return float(0.5 * (low + high)), float(max(0.5 * (high - low), 1e-12))


def draw_thresholds(mu: float, sigma: float, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` draws of ``N(mu, sigma^2)`` truncated to ``(0, inf)`` by redrawing."""
    draws = np.empty(0)
    for _ in range(10_000):
        batch = rng.normal(mu, sigma, size=count)
        draws = np.concatenate([draws, batch[batch > 0]])
        if draws.size >= count:
            return draws[:count]
    raise ValueError(f"N({mu}, {sigma}^2) has almost no mass above 0")


def elite_order(rewards: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Indices from best to worst: highest mean reward first, ties to the larger threshold.

    Equal rewards mean equal learner steps and equal success, so the larger threshold is at
    least as good and trusts the learner more. On a plateau of equal rewards (every drawn
    threshold hands over at the same tick) this moves ``mu`` up the plateau towards its
    failure edge, as the paper describes, instead of refitting to an arbitrary subset that
    leaves ``sigma`` where it was.
    """
    return np.lexsort((-np.asarray(thresholds), -np.asarray(rewards)))


def run_cem(
    pool: RolloutPool,
    config: CemConfig,
    cart_mass: float | None,
    mu0: float,
    sigma0: float,
    checkpoint: Path | None = None,
    progress: bool = True,
    label: str = "",
    novel_objects: NovelObjectConfig | None = None,
    stream: int = 0,
) -> dict:
    """Runs Algorithm 2; returns the whole history. Resumes from ``checkpoint`` if present.

    ``stream`` selects an independent random stream under ``config.seed`` (thresholds and
    environments): scenarios of one job pass different streams so that their CEM runs do not
    share draws.

    The scenario is the disturbance at ``t'``: the cart mass becomes ``cart_mass`` (``None``:
    unchanged) and/or an object drawn from ``novel_objects`` appears in the camera's view.

    Returns:
        ``{"mu", "sigma", "learned_threshold", "episodes": [{"episode", "attempts",
        "thresholds", "rewards", "successes", "mu", "sigma", "total_reward"}...],
        "converged_episode", "sigma_shrink"}``.
    """
    config.validate()
    stamp = {
        "config": dataclasses.asdict(config),
        "cart_mass": cart_mass,
        "novel_objects": None if novel_objects is None else dataclasses.asdict(novel_objects),
        "mu0": mu0,
        "sigma0": sigma0,
        "stream": stream,
    }
    state = {"stamp": stamp, "mu": mu0, "sigma": sigma0, "episodes": []}
    if checkpoint is not None and checkpoint.exists():
        saved = json.loads(checkpoint.read_text())
        if saved.get("stamp") == json.loads(json.dumps(stamp)):
            state = saved
    mu, sigma = state["mu"], state["sigma"]
    bar = tqdm(
        range(config.episodes),
        desc=f"CEM {label}".strip(),
        disable=not progress,
        initial=len(state["episodes"]),
    )
    for episode in range(len(state["episodes"]), config.episodes):
        attempts = []
        for attempt in range(config.max_attempts):
            rng = np.random.default_rng(
                np.random.SeedSequence([config.seed, stream, episode, attempt])
            )
            thresholds = draw_thresholds(mu, sigma, config.rollouts_per_episode, rng)
            environments = config.environments_per_episode
            specs = [
                RolloutSpec(
                    threshold=float(threshold),
                    seed_words=(config.seed, stream, episode, attempt, environment),
                    cart_mass=cart_mass,
                    disturbance_time_range=tuple(config.disturbance_time_range),
                    duration=config.duration,
                    novel_objects=novel_objects,
                )
                for threshold in thresholds
                for environment in range(environments)
            ]
            outcomes = pool.map(specs)
            attempts.append([o.to_dict() for o in outcomes])
            if sum(o.success for o in outcomes) >= config.min_successes:
                break
        final = attempts[-1]
        count = config.rollouts_per_episode
        per_threshold = np.array([o["reward"] for o in final]).reshape(count, environments)
        successes = np.array([o["success"] for o in final]).reshape(count, environments)
        shares = np.array([o["learner_share"] for o in final]).reshape(count, environments)
        rewards = per_threshold.mean(axis=1)
        thresholds = np.array([o["threshold"] for o in final]).reshape(count, environments)[:, 0]
        elite = thresholds[elite_order(rewards, thresholds)[: config.elite_count]]
        a = config.smoothing
        b = a if config.sigma_smoothing is None else config.sigma_smoothing
        mu = float(a * np.mean(elite) + (1.0 - a) * mu)
        sigma = float(
            max(b * np.std(elite) + (1.0 - b) * sigma, config.sigma_floor_fraction * sigma0, 1e-12)
        )
        state["episodes"].append(
            {
                "episode": episode,
                "attempts": len(attempts),
                "redrawn": attempts[:-1],
                "thresholds": thresholds.tolist(),
                "rewards": rewards.tolist(),
                "rollout_rewards": per_threshold.tolist(),
                "successes": [bool(s) for s in successes.all(axis=1)],
                "success_counts": successes.sum(axis=1).tolist(),
                "learner_shares": shares.mean(axis=1).tolist(),
                "total_reward": float(per_threshold.sum()),
                "mu": mu,
                "sigma": sigma,
            }
        )
        state["mu"], state["sigma"] = mu, sigma
        if checkpoint is not None:
            write_json(checkpoint, state)
        bar.update(1)
        bar.set_postfix(mu=f"{mu:.3g}", sigma=f"{sigma:.2g}")
    bar.close()
    sigmas = [sigma0] + [e["sigma"] for e in state["episodes"]]
    converged = next(
        (e["episode"] + 1 for e in state["episodes"] if e["sigma"] <= sigma0 / 5.0), None
    )
    return {
        "mu0": mu0,
        "sigma0": sigma0,
        "mu": state["mu"],
        "sigma": state["sigma"],
        "learned_threshold": state["mu"],
        "episodes": state["episodes"],
        "converged_episode": converged,
        "sigma_shrink": float(sigmas[0] / sigmas[-1]),
    }


def evaluate_thresholds(
    pool: RolloutPool,
    thresholds: Sequence[float],
    trials: int,
    cart_mass: float | None,
    disturbance_time_range: Sequence[float],
    duration: float,
    seed: int,
    armed_from_start: Sequence[bool] | None = None,
    novel_objects: NovelObjectConfig | None = None,
    outcomes_out: list | None = None,
) -> list[dict]:
    """Each threshold on the same ``trials`` seeded rollouts (common random numbers).

    The disturbance is as in ``run_cem``. If ``outcomes_out`` is a list, every rollout's
    ``RolloutOutcome`` is appended to it (threshold-major order).

    ``armed_from_start[i]`` arms threshold ``i``'s switch at t = 0 rather than at ``t'``
    (with threshold 0: the expert drives the whole episode).

    Returns per threshold: success rate, mean learner share after ``t'``, mean reward, median
    hand-over delay after ``t'`` (over rollouts that handed over), expert solve time.
    """
    armed = [False] * len(thresholds) if armed_from_start is None else list(armed_from_start)
    specs = [
        RolloutSpec(
            threshold=float(threshold),
            seed_words=(seed, 7919, trial),  # 7919: a tag keeping these apart from CEM's seeds
            cart_mass=cart_mass,
            disturbance_time_range=tuple(disturbance_time_range),
            duration=duration,
            armed_from_start=armed_here,
            novel_objects=novel_objects,
        )
        for threshold, armed_here in zip(thresholds, armed, strict=True)
        for trial in range(trials)
    ]
    outcomes = pool.map(specs)
    if outcomes_out is not None:
        outcomes_out.extend(outcomes)
    results = []
    for index, threshold in enumerate(thresholds):
        block = outcomes[index * trials : (index + 1) * trials]
        delays = [o.handover_delay for o in block if not math.isnan(o.handover_delay)]
        results.append(
            {
                "threshold": float(threshold),
                "trials": trials,
                "success_rate": float(np.mean([o.success for o in block])),
                "learner_share": float(np.mean([o.learner_share for o in block])),
                "mean_reward": float(np.mean([o.reward for o in block])),
                "handover_fraction": len(delays) / trials,
                "median_handover_delay_s": float(np.median(delays)) if delays else None,
                "mean_expert_solve_ms": float(np.mean([o.expert_solve_ms for o in block])),
            }
        )
    return results
