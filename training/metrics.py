"""Episode bookkeeping and the metrics of the paper's figures: success rate and mean reward per interval."""

from __future__ import annotations

import csv
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

METRICS_COLUMNS = (
    "step",
    "episodes",
    "success_rate",
    "mean_reward",
    "collisions",
    "out_of_bounds",
    "time_limits",
    "mean_steps_to_arrival",
    "steps_per_s",
    "epsilon",
)


@dataclass
class EpisodeTally:
    """One swarm episode as it unfolds: each UAV's reward so far and, once it ended, how."""

    rewards: dict[str, float] = field(default_factory=dict)
    outcomes: dict[str, str] = field(default_factory=dict)
    """UAV -> "arrived" | "collision" | "out_of_bounds" | "time_limit"."""
    collided_with: dict[str, str] = field(default_factory=dict)
    end_steps: dict[str, int] = field(default_factory=dict)
    path_lengths: dict[str, float] = field(default_factory=dict)
    end_positions: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    """Where each UAV was when it ended (the point of contact, for a collision)."""

    def add_step(self, rewards: dict, terminations: dict, truncations: dict, infos: dict, step: int) -> None:
        """Account for one environment step (``step`` counts steps since the episode began)."""
        for agent, reward in rewards.items():
            self.rewards[agent] = self.rewards.get(agent, 0.0) + float(reward)
            if terminations[agent] or truncations[agent]:
                info = infos[agent]
                self.outcomes[agent] = info.get("outcome", "time_limit" if truncations[agent] else "collision")
                if "collided_with" in info:
                    self.collided_with[agent] = info["collided_with"]
                self.end_steps[agent] = step
                self.path_lengths[agent] = float(info.get("path_length_m", math.nan))
                if "position" in info:
                    self.end_positions[agent] = tuple(float(v) for v in info["position"])

    @property
    def success(self) -> bool:
        """Mission success: every UAV arrived."""
        return bool(self.outcomes) and all(o == "arrived" for o in self.outcomes.values())


@dataclass
class Window:
    """Counters over the episodes that ended within one log interval."""

    episodes: int = 0
    successes: int = 0
    reward_sum: float = 0.0
    collisions: int = 0
    out_of_bounds: int = 0
    time_limits: int = 0
    arrivals: int = 0
    arrival_steps: int = 0

    def add(self, tally: EpisodeTally) -> None:
        self.episodes += 1
        self.successes += int(tally.success)
        self.reward_sum += sum(tally.rewards.values())
        for agent, outcome in tally.outcomes.items():
            self.collisions += outcome == "collision"
            self.out_of_bounds += outcome == "out_of_bounds"
            self.time_limits += outcome == "time_limit"
            if outcome == "arrived":
                self.arrivals += 1
                self.arrival_steps += tally.end_steps[agent]

    def row(self, step: int, steps_per_s: float, epsilon: float) -> dict[str, float | int]:
        """The metrics.csv row of this window (NaN where no episode ended or no UAV arrived)."""
        per_episode = 1.0 / self.episodes if self.episodes else math.nan
        return {
            "step": step,
            "episodes": self.episodes,
            "success_rate": self.successes * per_episode,
            "mean_reward": self.reward_sum * per_episode,
            "collisions": self.collisions,
            "out_of_bounds": self.out_of_bounds,
            "time_limits": self.time_limits,
            "mean_steps_to_arrival": self.arrival_steps / self.arrivals if self.arrivals else math.nan,
            "steps_per_s": steps_per_s,
            "epsilon": epsilon,
        }

    def to_dict(self) -> dict:
        return asdict(self)


def write_header(path: Path) -> None:
    with open(path, "w", newline="") as stream:
        csv.writer(stream).writerow(METRICS_COLUMNS)


def append_row(path: Path, row: dict) -> None:
    with open(path, "a", newline="") as stream:
        csv.writer(stream).writerow([_format(row[c]) for c in METRICS_COLUMNS])


def read_metrics(path: Path) -> list[dict[str, float]]:
    """The rows of a metrics.csv, as floats (NaN for empty windows)."""
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    with open(path, newline="") as stream:
        reader = csv.DictReader(stream)
        if reader.fieldnames is None or "step" not in reader.fieldnames:
            raise ValueError(f"{path} is not a metrics file: no 'step' column")
        try:
            return [{k: float(v) for k, v in row.items()} for row in reader]
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path} has a malformed row: {exc}") from exc


def truncate_after(path: Path, step: int) -> None:
    """Drop rows logged after ``step`` (written after the checkpoint a resumed run starts from)."""
    with open(path, newline="") as stream:
        rows = list(csv.reader(stream))
    kept = [rows[0]] + [row for row in rows[1:] if row and int(row[0]) <= step]
    with open(path, "w", newline="") as stream:
        csv.writer(stream).writerows(kept)


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% for the default z)."""
    if trials == 0:
        return (0.0, 1.0)
    p = successes / trials
    denominator = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denominator
    # At p = 0 and p = 1 the bound is exactly 0 or 1; the subtraction would leave rounding error.
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return (low, high)


def _format(value: float | int) -> str:
    if isinstance(value, int):
        return str(value)
    return "nan" if math.isnan(value) else f"{value:.6g}"
