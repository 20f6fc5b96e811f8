"""Rollouts as data: a ``RolloutSpec`` in, a ``RolloutOutcome`` out, over a pool of workers.

A spec holds everything that defines one rollout (threshold, seed, disturbance family, times),
so it is picklable and its outcome does not depend on which process runs it. Every random number
of a rollout (its start, ``t'``, the policy's dropout masks, the disturbance) comes from
``SeedSequence(seed_words)``, drawn in that order, so adding a kind of draw at the end leaves the
others unchanged.

The outcome is the core every consumer needs (reward, success, learner share, hand-over delay,
summaries of the switching signal around ``t'``); a caller that needs more asks for probes by
name (``PROBES``): ``"uncertainty_trace"`` (the switching signal over time), ``"relabel"``
(the visited states and the expert's labels, for DAgger), ``"trajectory"`` (the visited states
and their times), ``"frames"`` (the camera frame of each of those states, from a rollout that
logs its frames) and ``"signal_peaks"`` (each signal's peak before and after ``t'``, for
detection AUROCs).

``RolloutPool`` runs specs over the workers of a backend (``diagrams.runtime.backends``: local
processes by default, ``workers=1`` in-process, or Ray actors), each of which builds its own
diagram once from a picklable factory (``RolloutWorker``). Results come
back in the specs' order. Since an outcome depends on its spec alone, equal specs run once: within
one ``map`` call (two arms whose thresholds coincide, say) and, for specs without probes, across
the pool's calls (two studies that evaluate the same arm on the same seeded trials).
"""

import dataclasses
import functools
import math
import pickle
from collections.abc import Callable, Sequence

import numpy as np
from tqdm import tqdm

from diagrams.disturbances import DisturbanceFamily, NoDisturbance, NovelObjectAppears
from diagrams.runtime.backends import check_workers, current_backend


@dataclasses.dataclass(frozen=True)
class RolloutSpec:
    """Everything that defines one rollout; picklable, so it can cross to a worker.

    Attributes:
        threshold: The switch's threshold.
        seed_words: ``SeedSequence`` entropy of this rollout.
        disturbance: What happens at ``t'`` (``None``: nothing changes; ``t'`` still arms the
            switch and starts the reward).
        disturbance_time_range: ``t'`` is uniform in this window (s).
        duration: ``T`` (s).
        armed_from_start: Arm the switch at t = 0 instead of ``t'`` (the expert-only arm).
        uncertainty_window: ``mean_uncertainty_after`` averages over ``[t', t' + this)``.
        probes: Names of the extra measurements to return (keys of ``PROBES``).
        loop: Which of a ``LoopWorker``'s loops runs it (empty: a ``RolloutWorker``'s one).
    """

    threshold: float
    seed_words: tuple[int, ...]
    disturbance: DisturbanceFamily | None
    disturbance_time_range: tuple[float, float]
    duration: float
    armed_from_start: bool = False
    uncertainty_window: float = 1.0
    probes: tuple[str, ...] = ()
    loop: str = ""


@dataclasses.dataclass(frozen=True)
class RolloutOutcome:
    """What the studies keep of a rollout."""

    threshold: float
    reward: float
    success: bool
    learner_share: float
    disturbance_time: float
    handover_delay: float  # handover time - t' (nan if no hand-over)
    expert_solve_ms: float
    expert_solves: int = 0  # control ticks the expert solved (its compute, load-independent)
    object_size: float = math.nan  # the novel object's size (nan: none)
    mean_uncertainty_after: float = math.nan  # mean switching uncertainty in the window after t'
    max_uncertainty_before: float = math.nan  # largest switching uncertainty before t'
    median_decision_ms: float = math.nan  # the policy's median decision time in this rollout
    takeovers: int = 0  # times the expert took control
    handbacks: int = 0  # times the learner got it back
    probes: dict = dataclasses.field(default_factory=dict)  # name -> value, as asked for

    @property
    def uncertainty_trace(self) -> list | None:
        """``[[time, switching uncertainty], ...]`` if the ``uncertainty_trace`` probe ran."""
        return self.probes.get("uncertainty_trace")

    def to_dict(self) -> dict:
        """Plain-dict form for JSON, without the wall-clock fields (``TIMING_FIELDS``): what
        is written into histories and metrics must not depend on the machine's load. Of the
        probes only the uncertainty trace is kept (``None`` if not asked for)."""
        data = dataclasses.asdict(self)
        for name in TIMING_FIELDS + ("probes",):
            data.pop(name)
        data["uncertainty_trace"] = self.uncertainty_trace
        return data


TIMING_FIELDS = ("expert_solve_ms", "median_decision_ms")
"""``RolloutOutcome`` fields that measure wall-clock time."""


def rollout_draws(task, spec: RolloutSpec):
    """The start, the disturbance and the policy seed of a rollout, from its own seed.

    Drawn in the order start, ``t'``, policy seed, disturbance.
    """
    rng = np.random.default_rng(np.random.SeedSequence(list(spec.seed_words)))
    start = task.draw_start(rng)
    low, high = spec.disturbance_time_range
    disturbance_time = float(rng.uniform(low, high))
    policy_seed = int(rng.integers(2**31 - 1))
    if spec.disturbance is None:
        disturbance = NoDisturbance(disturbance_time)
    else:
        disturbance = spec.disturbance.draw(disturbance_time, rng)
    return start, disturbance, policy_seed


def run_spec(rollout, spec: RolloutSpec):
    """``(EpisodeResult, disturbance)``: ``spec``'s episode on ``rollout`` (a ``HybridRollout``),
    its draws from its own seed."""
    start, disturbance, policy_seed = rollout_draws(rollout.task, spec)
    result = rollout.run(
        start,
        spec.duration,
        threshold=spec.threshold,
        disturbance=disturbance,
        arm_time=0.0 if spec.armed_from_start else None,
        policy_seed=policy_seed,
    )
    return result, disturbance


def _uncertainty_trace(rollout, result, times: np.ndarray, signal: np.ndarray, windows) -> list:
    return np.stack([times, signal], axis=1).tolist()


def _trajectory(rollout, result, times: np.ndarray, signal: np.ndarray, windows) -> dict:
    # The state each control tick decided from, its time and the control applied then.
    logs = result.logs
    count = logs["control"].shape[0]
    return {
        "times": logs["time"][:count].copy(),
        "states": logs["state"][:count].copy(),
        "controls": logs["control"][:count].copy(),
        "angles": tuple(rollout.task.expert_model().angle_indices),
    }


def _relabel(rollout, result, times: np.ndarray, signal: np.ndarray, windows) -> dict:
    # The state each control tick decided from, and what the expert would have done.
    return _trajectory(rollout, result, times, signal, windows) | {
        "labels": rollout.expert.label_states(
            result.logs["state"][: result.logs["control"].shape[0]]
        )
    }


SIGNAL_NAMES = ("policy", "surprise")
"""The entries of a signal box's ``signals`` port, in order
(``systems.model_surprise.ModelSurpriseSignal``)."""


def _peak(values: np.ndarray) -> float:
    """The largest value (``inf`` if one is nan: a nan hands over; ``-inf`` if empty)."""
    values = np.where(np.isnan(values), np.inf, values)
    return float(np.max(values)) if values.size else -math.inf


def _signal_peaks(rollout, result, times: np.ndarray, signal: np.ndarray, windows) -> dict:
    """Each signal's largest value before ``t'`` and in the window after it (``[before,
    after]`` by name): ``compared`` (what the switch compares) and, where the loop has a
    signal box, its ``policy`` and ``surprise`` entries."""
    before, after = windows
    signals = {"compared": signal}
    logs = result.logs
    if "signals" in logs:
        for index, name in enumerate(SIGNAL_NAMES):
            signals[name] = logs["signals"][: times.size, index]
    return {name: [_peak(values[before]), _peak(values[after])] for name, values in signals.items()}


def _frames(rollout, result, times: np.ndarray, signal: np.ndarray, windows) -> np.ndarray:
    # The camera's frame at each control tick, from the state ``_trajectory`` gives for it
    # (the rollout must log its frames: ``HybridRollout(log_frames=True)``).
    if "frame" not in result.logs:
        raise ValueError("the 'frames' probe needs a rollout that logs its frames (log_frames)")
    count = result.logs["control"].shape[0]
    return result.logs["frame"][:count].astype(np.float32)


PROBES: dict[str, Callable] = {
    "uncertainty_trace": _uncertainty_trace,
    "relabel": _relabel,
    "trajectory": _trajectory,
    "frames": _frames,
    "signal_peaks": _signal_peaks,
}
"""Optional measurements a ``RolloutSpec`` may ask for: ``(rollout, result, times, signal,
(before, after))``, the last two the masks of the ticks before ``t'`` and in the window after
it."""


class RolloutWorker:
    """Runs ``RolloutSpec``s on a ``HybridRollout`` built by ``factory`` (once per process)."""

    def __init__(self, factory: Callable[[], object]) -> None:
        self.rollout = factory()

    def __call__(self, spec: RolloutSpec) -> RolloutOutcome:
        unknown = set(spec.probes) - set(PROBES)
        if unknown:
            raise ValueError(
                f"RolloutSpec.probes: unknown {sorted(unknown)}; known {sorted(PROBES)}"
            )
        decisions_before = len(self.rollout.policy.decision_ms)
        result, disturbance = run_spec(self.rollout, spec)
        logs = result.logs
        times = logs["time"][: logs["uncertainty"].shape[0]]
        # The entry the switch compares (SwitchConfig.uncertainty: total by default).
        signal = logs["uncertainty"][:, self.rollout.switch.uncertainty_index]
        start_time = disturbance.time
        after = (times >= start_time) & (times < start_time + spec.uncertainty_window)
        before = times < start_time
        decisions = self.rollout.policy.decision_ms[decisions_before:]
        del self.rollout.policy.decision_ms[:]  # bounded memory over thousands of rollouts
        shown = disturbance.spec if isinstance(disturbance, NovelObjectAppears) else None
        return RolloutOutcome(
            threshold=spec.threshold,
            reward=result.reward,
            success=bool(result.success),
            learner_share=result.learner_share,
            disturbance_time=start_time,
            handover_delay=result.handover_time - start_time,
            expert_solve_ms=result.expert_solve_ms,
            expert_solves=result.expert_solves,
            object_size=math.nan if shown is None else float(shown.size),
            mean_uncertainty_after=float(np.mean(signal[after])) if after.any() else math.nan,
            max_uncertainty_before=float(np.max(signal[before])) if before.any() else math.nan,
            median_decision_ms=float(np.median(decisions)) if decisions else math.nan,
            takeovers=result.takeovers,
            handbacks=result.handbacks,
            probes={
                name: PROBES[name](self.rollout, result, times, signal, (before, after))
                for name in spec.probes
            },
        )


class LoopWorker(RolloutWorker):
    """A ``RolloutWorker`` over several loops: ``factories`` maps a loop's name to the factory
    of its rollout, each built the first time a spec names it (``RolloutSpec.loop``), so one
    pool of processes serves every loop of a study."""

    def __init__(self, factories: dict[str, Callable[[], object]]) -> None:
        self._factories = dict(factories)
        self._built: dict[str, object] = {}

    def __call__(self, spec: RolloutSpec) -> RolloutOutcome:
        if spec.loop not in self._factories:
            raise ValueError(
                f"RolloutSpec.loop {spec.loop!r}: this pool runs {sorted(self._factories)}"
            )
        if spec.loop not in self._built:
            self._built[spec.loop] = self._factories[spec.loop]()
        self.rollout = self._built[spec.loop]
        return super().__call__(spec)


class LoopView:
    """One loop of a ``LoopWorker`` pool, used as a pool: ``map`` tags the specs with it."""

    def __init__(self, pool: "RolloutPool", loop: str) -> None:
        self.pool, self.loop, self.workers = pool, loop, pool.workers

    def map(self, specs: Sequence[RolloutSpec], desc: str | None = None) -> list:
        """The outcomes of ``specs`` in this loop, in their order."""
        return self.pool.map([dataclasses.replace(s, loop=self.loop) for s in specs], desc)


class RolloutPool:
    """Maps rollout specs to outcomes, in order, over ``workers`` workers of a backend.

    Args:
        factory: A picklable callable building the rollout (e.g. a ``functools.partial``
            building a ``HybridRollout``); each worker calls it once.
        workers: Number of workers.
        backend: Where the workers run (default: ``diagrams.runtime.backends.current_backend()``,
            local processes unless the job's ``--backend`` chose Ray).
        worker: What runs the specs on the built rollout: ``worker(factory)`` is called once
            per process, then with each spec (default ``RolloutWorker``; the expert-alone
            trials use ``diagrams.algorithms.expert_trials.ExpertWorker``).
    """

    def __init__(
        self,
        factory: Callable[[], object],
        workers: int = 1,
        worker: type = RolloutWorker,
        backend=None,
    ) -> None:
        check_workers(workers)
        self.workers = workers
        self._known: dict[bytes, object] = {}  # outcomes of specs without probes, by spec
        chosen = current_backend() if backend is None else backend
        self._runner = chosen.start(functools.partial(worker, factory), workers)

    def map(self, specs: Sequence[RolloutSpec], desc: str | None = None) -> list:
        """Outcomes of ``specs``, in their order (equal specs run once); with ``desc``, a
        progress bar so labelled."""
        keys = [pickle.dumps(spec) for spec in specs]
        unique: dict[bytes, RolloutSpec] = {}
        for key, spec in zip(keys, specs, strict=True):
            if key not in self._known:
                unique.setdefault(key, spec)
        results = self._runner.imap(list(unique.values()))
        bar = tqdm(results, total=len(unique), desc=desc, disable=desc is None, leave=False)
        ran = {}
        for (key, spec), outcome in zip(unique.items(), bar, strict=True):
            ran[key] = outcome
            if not getattr(spec, "probes", ()):
                self._known[key] = outcome
        return [ran[key] if key in ran else self._known[key] for key in keys]

    def close(self) -> None:
        """Stops the workers."""
        if self._runner is not None:
            self._runner.close()
            self._runner = None

    def __enter__(self) -> "RolloutPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
