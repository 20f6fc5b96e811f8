"""The expert's record of its solves: wall-clock times, iterations, costs and the ticks it could
not plan on (diagnostics, not simulation state)."""

import dataclasses

import numpy as np


@dataclasses.dataclass
class SolveStatistics:
    """Wall-clock record of the controller's solves (diagnostics, not simulation state)."""

    solve_ms: list[float] = dataclasses.field(default_factory=list)
    update_ms: list[float] = dataclasses.field(default_factory=list)
    iterations: list[int] = dataclasses.field(default_factory=list)
    costs: list[float] = dataclasses.field(default_factory=list)
    nonfinite_state_ticks: int = 0
    nonfinite_model_ticks: int = 0  # ticks whose ``model_parameters`` input was not finite
    nonfinite_cost_ticks: int = 0  # ticks whose ``cost_parameters`` input was not finite
    failed_solves: int = 0
    idle_ticks: int = 0
    restarts: int = 0  # ticks that re-solved from candidate guesses
    time_cap_hits: int = 0  # ticks stopped by ``MpcConfig.tick_time_cap``

    def summary(self) -> dict[str, float]:
        """Counts; total, median, p90, p99 and max of the solve times (ms); iterations per
        solve (mean, max)."""
        times = np.asarray(self.solve_ms)
        counts = {
            "solves": int(times.size),
            "nonfinite_state_ticks": self.nonfinite_state_ticks,
            "nonfinite_model_ticks": self.nonfinite_model_ticks,
            "failed_solves": self.failed_solves,
            "idle_ticks": self.idle_ticks,
            "restarts": self.restarts,
            "time_cap_hits": self.time_cap_hits,
        }
        if times.size == 0:
            nan = float("nan")
            return counts | {
                "total_ms": 0.0,
                **dict.fromkeys(("median_ms", "p90_ms", "p99_ms", "max_ms"), nan),
                **dict.fromkeys(("mean_iterations", "max_iterations"), nan),
            }
        return counts | {
            "total_ms": float(times.sum()),
            "median_ms": float(np.median(times)),
            "p90_ms": float(np.percentile(times, 90)),
            "p99_ms": float(np.percentile(times, 99)),
            "max_ms": float(times.max()),
            "mean_iterations": float(np.mean(self.iterations)),
            "max_iterations": int(np.max(self.iterations)),
        }


__all__ = ["SolveStatistics"]
