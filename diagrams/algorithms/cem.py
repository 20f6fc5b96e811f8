"""Algorithm 2: the Cross-Entropy Method learns the uncertainty threshold from Simulator rollouts.

A pure optimizer: ``run_cem`` takes a score function (thresholds and environments in, one
outcome per pair out) and returns a resumable history; it knows nothing of rollouts. Per CEM
episode ``i``: draw ``n_ro`` thresholds from ``N(mu, sigma^2)``; score each threshold in the
episode's environments (``diagrams.algorithms.threshold`` scores them with Simulator rollouts of the
hybrid diagram and the paper's reward); refit ``mu, sigma^2`` to the ``b_max`` best thresholds
(by default those that succeeded in the most environments, then by mean reward:
``CemConfig.ranking``); redo the episode (fresh draws) if fewer than ``b_min`` outcomes
succeeded.

Common random numbers: Algorithm 2 resets the environment once per episode, and so does this:
each episode draws ``environments_per_episode`` environments (start state, ``t'``, mask seed)
and every threshold of the episode is rolled out in the same ones. With a fresh environment
per rollout the reward differences between thresholds drown in the differences between draws
(measured: the elite set was picked by the draws and sigma collapsed around the initial mu).

Positivity: a threshold is a variance, so negative draws are meaningless; they are redrawn
(rejection sampling, i.e. ``N(mu, sigma^2)`` truncated to ``(0, inf)``).

Determinism: environment ``e`` of attempt ``a`` of episode ``i`` is named by the seed words
``(seed, stream, i, a, e)`` (a rollout draws every random number from them), and every
threshold draw comes from ``SeedSequence([seed, stream, i, a])``, so the result is identical for
any number of worker processes and after a resume from the per-episode checkpoint.

Parallelism: rollouts run in a ``diagrams.runtime.pool.RolloutPool``.
"""

import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from diagrams.runtime.cache import KEY_ENTRY, settings_key
from diagrams.runtime.outputs import write_json
from systems.atomic import reading
from systems.validation import check_between, check_positive

# -- CEM ------------------------------------------------------------------------------------

RANKINGS = ("successes_first", "mean_reward")
"""Names ``CemConfig.ranking`` accepts."""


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
        ranking: How the elite is picked from an episode's thresholds (``RANKINGS``):
            ``successes_first`` ranks by the number of shared environments a threshold
            succeeded in, then by mean reward (the order Algorithm 2's reward gives a single
            environment, where a success's ``T`` outweighs every learner step); ``mean_reward``
            by mean reward alone (a threshold that fails one environment in four can outrank
            one that fails none).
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
    ranking: str = "successes_first"  # Algorithm 2's order, kept over shared environments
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
        if self.ranking not in RANKINGS:
            raise ValueError(f"CemConfig.ranking must be one of {RANKINGS}, got {self.ranking!r}")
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
        check_positive("CemConfig", duration=self.duration)
        check_between("CemConfig", 0.0, 1.0, sigma_floor_fraction=self.sigma_floor_fraction)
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


def draw_thresholds(
    mu: float, sigma: float, count: int, rng: np.random.Generator, upper: float = math.inf
) -> np.ndarray:
    """``count`` draws of ``N(mu, sigma^2)`` truncated to ``(0, upper]`` by redrawing."""
    draws = np.empty(0)
    for _ in range(10_000):
        batch = rng.normal(mu, sigma, size=count)
        draws = np.concatenate([draws, batch[(batch > 0) & (batch <= upper)]])
        if draws.size >= count:
            return draws[:count]
    raise ValueError(f"N({mu}, {sigma}^2) has almost no mass above 0 (and at most {upper})")


def elite_order(
    rewards: np.ndarray, thresholds: np.ndarray, successes: np.ndarray | None = None
) -> np.ndarray:
    """Indices from best to worst: most environments succeeded first (with ``successes``),
    then highest mean reward, ties to the larger threshold.

    In one environment Algorithm 2's reward already orders every success before every failure
    (a success earns ``T``; a failure at most the ``T - t'`` learner steps after ``t'``). A
    mean over shared environments loses that order: one failure in four costs ``T / 4``, which
    a threshold can win back with learner steps. ``successes`` restores it.

    Equal rewards mean equal learner steps and equal success, so the larger threshold is at
    least as good and trusts the learner more. On a plateau of equal rewards (every drawn
    threshold hands over at the same tick) this moves ``mu`` up the plateau towards its
    failure edge, as the paper describes, instead of refitting to an arbitrary subset that
    leaves ``sigma`` where it was.
    """
    keys = [-np.asarray(thresholds), -np.asarray(rewards)]
    if successes is not None:
        keys.append(-np.asarray(successes))
    return np.lexsort(keys)


ScoreFunction = Callable[[Sequence[float], Sequence[tuple[int, ...]]], list[dict]]
"""``score(thresholds, environments)``: one outcome dict (at least ``threshold``, ``reward``,
``success``, ``learner_share``) per (threshold, environment) pair, threshold-major."""


def _episode_attempts(
    score: ScoreFunction, config: CemConfig, mu, sigma, stream, episode, upper=math.inf
):
    """Draws and scores an episode's thresholds, redrawing while too few succeed."""
    attempts = []
    for attempt in range(config.max_attempts):
        rng = np.random.default_rng(np.random.SeedSequence([config.seed, stream, episode, attempt]))
        thresholds = draw_thresholds(mu, sigma, config.rollouts_per_episode, rng, upper)
        environments = [
            (config.seed, stream, episode, attempt, environment)
            for environment in range(config.environments_per_episode)
        ]
        outcomes = score([float(threshold) for threshold in thresholds], environments)
        attempts.append(outcomes)
        if sum(o["success"] for o in outcomes) >= config.min_successes:
            break
    return attempts


def refit(
    config: CemConfig, mu: float, sigma: float, sigma0: float, rewards, thresholds, successes
):
    """The smoothed refit of ``(mu, sigma)`` to the elite (``elite_order``'s first
    ``elite_count``; ``successes``, each threshold's successful environments, count only under
    the ``successes_first`` ranking), with ``sigma`` floored at ``sigma_floor_fraction *
    sigma0``."""
    ranked = successes if config.ranking == "successes_first" else None
    elite = thresholds[elite_order(rewards, thresholds, ranked)[: config.elite_count]]
    a = config.smoothing
    b = a if config.sigma_smoothing is None else config.sigma_smoothing
    mu = float(a * np.mean(elite) + (1.0 - a) * mu)
    sigma = float(
        max(b * np.std(elite) + (1.0 - b) * sigma, config.sigma_floor_fraction * sigma0, 1e-12)
    )
    return mu, sigma


def _episode_record(config: CemConfig, episode: int, attempts: list, mu: float, sigma: float):
    """The history entry of an episode (its last attempt's outcomes, per threshold)."""
    final = attempts[-1]
    shape = (config.rollouts_per_episode, config.environments_per_episode)
    per_threshold = np.array([o["reward"] for o in final]).reshape(shape)
    successes = np.array([o["success"] for o in final]).reshape(shape)
    shares = np.array([o["learner_share"] for o in final]).reshape(shape)
    thresholds = np.array([o["threshold"] for o in final]).reshape(shape)[:, 0]
    return {
        "episode": episode,
        "attempts": len(attempts),
        "redrawn": attempts[:-1],
        "thresholds": thresholds.tolist(),
        "rewards": per_threshold.mean(axis=1).tolist(),
        "rollout_rewards": per_threshold.tolist(),
        "successes": [bool(s) for s in successes.all(axis=1)],
        "success_counts": successes.sum(axis=1).tolist(),
        "learner_shares": shares.mean(axis=1).tolist(),
        "total_reward": float(per_threshold.sum()),
        "mu": mu,
        "sigma": sigma,
    }


def _load_state(checkpoint: Path | None, key: str, mu0: float, sigma0: float) -> dict:
    """The saved history if ``checkpoint`` holds one with the same key, else a fresh one."""
    state = {KEY_ENTRY: key, "mu": mu0, "sigma": sigma0, "episodes": []}
    if checkpoint is not None and checkpoint.exists():
        with reading(checkpoint, "CEM state (JSON)"):
            saved = json.loads(checkpoint.read_text(encoding="utf-8"))
            if not isinstance(saved, dict):
                raise TypeError(f"holds a {type(saved).__name__}, not a map")
            if saved.get(KEY_ENTRY) == key:
                _check_state(saved)
                state = saved
    return state


def _check_state(saved: dict) -> None:
    """Raises ``TypeError`` unless ``saved`` has the fields a resume reads, of their types."""
    for name in ("mu", "sigma"):
        value = saved.get(name)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise TypeError(f"{name} must be a number, got {value!r}")
    episodes = saved.get("episodes")
    if not isinstance(episodes, list) or not all(isinstance(e, dict) for e in episodes):
        raise TypeError("episodes must be a list of maps")


def run_cem(
    score: ScoreFunction,
    config: CemConfig,
    mu0: float,
    sigma0: float,
    checkpoint: Path | None = None,
    progress: bool = True,
    label: str = "",
    stream: int = 0,
    depends_on: dict | None = None,
    upper: float = math.inf,
) -> dict:
    """Runs Algorithm 2 on ``score``; returns the whole history. Resumes from ``checkpoint``.

    Args:
        score: Scores thresholds in environments (``ScoreFunction``).
        config: CEM settings (validated here).
        mu0, sigma0: The initial distribution.
        checkpoint: JSON file rewritten after every episode; a run with the same key (these
            arguments' settings, ``diagrams.runtime.cache.settings_key``) resumes from it.
        progress: Show a progress bar.
        label: The bar's label.
        stream: An independent random stream under ``config.seed`` (thresholds and
            environments): scenarios of one job pass different streams.
        depends_on: What else the score depends on (e.g. the disturbance), for the resume
            check.
        upper: The largest threshold drawn (the search is ``(0, upper]``).

    Returns:
        ``{"mu0", "sigma0", "mu", "sigma", "learned_threshold", "episodes": [{"episode",
        "attempts", "redrawn", "thresholds", "rewards", "successes", "mu", "sigma",
        "total_reward", ...}...], "converged_episode", "sigma_shrink"}``.
    """
    config.validate()
    bounded = {} if math.isinf(upper) else {"upper": upper}
    key = settings_key(
        config=config, mu0=mu0, sigma0=sigma0, stream=stream, depends_on=depends_on or {}, **bounded
    )
    state = _load_state(checkpoint, key, mu0, sigma0)
    mu, sigma = state["mu"], state["sigma"]
    done = len(state["episodes"])
    bar = tqdm(range(config.episodes), desc=f"CEM {label}".strip(), disable=not progress)
    bar.update(done)
    for episode in range(done, config.episodes):
        attempts = _episode_attempts(score, config, mu, sigma, stream, episode, upper)
        record = _episode_record(config, episode, attempts, mu, sigma)
        rewards, thresholds = np.array(record["rewards"]), np.array(record["thresholds"])
        successes = np.array(record["success_counts"])
        mu, sigma = refit(config, mu, sigma, sigma0, rewards, thresholds, successes)
        record["mu"], record["sigma"] = mu, sigma
        state["episodes"].append(record)
        state["mu"], state["sigma"] = mu, sigma
        if checkpoint is not None:
            write_json(checkpoint, state)
        bar.update(1)
        bar.set_postfix(mu=f"{mu:.3g}", sigma=f"{sigma:.2g}")
    bar.close()
    return _summary(state, mu0, sigma0)


def _summary(state: dict, mu0: float, sigma0: float) -> dict:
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
