"""Greedy evaluation of a trained run: success rate with its 95% interval, collisions, path lengths."""

from __future__ import annotations

import functools
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from training.checkpoint import load_policy_network
from training.metrics import EpisodeTally, wilson_interval
from training.networks import QNetwork
from training.runtime import configure_torch
from training.trainer import read_run
from world import episode_seed, make_env

# Evaluation episodes draw their world seeds from this run seed unless told otherwise, apart from training's.
DEFAULT_EVAL_SEED = 1_000_003


def load_policies(run_dir: Path) -> tuple[list[QNetwork], str]:
    """The online network of each learner in a run's latest checkpoint, and the run's default scenario."""
    config, record = read_run(run_dir)
    configure_torch(config.torch_threads)
    return [load_policy_network(Path(run_dir) / name, config) for name in record["learners"]], config.scenario


def greedy_action(network: QNetwork, frame: np.ndarray, values: list | None = None) -> int:
    """The action of highest Q; with ``values``, also appends (Q of it, its lead over the next action, the
    probability its C51 distribution puts on the top atom of the support, NaN for the other heads)."""
    with torch.no_grad():
        out = network(torch.from_numpy(np.ascontiguousarray(frame)).unsqueeze(0))
        q = network.expected_q(out) if network.distributional else out
        action = int(q.argmax(1).item())
        if values is not None:
            ranked = torch.sort(q[0], descending=True).values
            top = float(out[0, action, -1].exp()) if network.distributional else float("nan")
            values.append((float(ranked[0]), float(ranked[0] - ranked[1]), top))
    return action


def value_summary(values: list[tuple[float, float, float]]) -> dict[str, float]:
    """What the greedy decisions' values looked like: a collapsed C51 distribution (all its mass on the top
    atom, every action worth the same) shows as a tiny lead and a top-atom mass near 1."""
    array = np.array(values, dtype=np.float64).reshape(-1, 3)
    if not len(array):
        return {}
    summary = {"q_mean": float(array[:, 0].mean()), "q_lead_median": float(np.median(array[:, 1]))}
    if not np.isnan(array[:, 2]).all():
        summary["top_atom_mass_mean"] = float(array[:, 2].mean())
    return summary


def evaluate(run_dir: Path, *, episodes: int = 100, scenario: str | None = None, seed: int = DEFAULT_EVAL_SEED) -> dict:
    """Fly ``episodes`` greedy episodes of a run's policies and summarise them."""
    if episodes < 1:
        raise ValueError(f"episodes = {episodes} is out of range: at least 1")
    networks, default_scenario = load_policies(run_dir)
    env = make_env(scenario or default_scenario)
    agents = env.possible_agents
    if len(networks) == 1:
        networks = networks * len(agents)
    elif len(networks) != len(agents):
        raise ValueError(f"{run_dir} has {len(networks)} independent learners but the scenario has {len(agents)} UAVs")
    values: list[tuple[float, float, float]] = []
    actors = {
        agent: functools.partial(greedy_action, network, values=values)
        for agent, network in zip(agents, networks, strict=True)
    }
    try:
        result = run_episodes(env, actors, episodes=episodes, seed=seed)
    finally:
        env.close()
    result["values"] = value_summary(values)
    return result


def run_episodes(env: Any, actors: dict[str, Callable[[np.ndarray], int]], *, episodes: int, seed: int) -> dict:
    """Episodes where each UAV's action is ``actors[uav](frame)``; episode k's world seed as in training."""
    successes, reward_sum, outcomes, kinds, paths, arrival_steps = 0, 0.0, Counter(), Counter(), [], []
    for k in range(episodes):
        observations, _ = env.reset(seed=episode_seed(seed, k))
        tally, step = EpisodeTally(), 0
        while env.agents:
            actions = {agent: actors[agent](observations[agent]) for agent in env.agents}
            observations, rewards, terminations, truncations, infos = env.step(actions)
            step += 1
            tally.add_step(rewards, terminations, truncations, infos, step)
        successes += tally.success
        reward_sum += sum(tally.rewards.values())
        outcomes.update(tally.outcomes.values())
        kinds.update(tally.collided_with.values())
        paths.extend(tally.path_lengths.values())
        arrival_steps.extend(tally.end_steps[a] for a, o in tally.outcomes.items() if o == "arrived")
    low, high = wilson_interval(successes, episodes)
    return {
        "episodes": episodes,
        "success_rate": successes / episodes,
        "success_ci95": [low, high],
        "mean_reward": reward_sum / episodes,
        "outcomes": dict(sorted(outcomes.items())),
        "collisions_by_kind": dict(sorted(kinds.items())),
        "mean_path_length_m": float(np.mean(paths)) if paths else float("nan"),
        "mean_steps_to_arrival": float(np.mean(arrival_steps)) if arrival_steps else float("nan"),
    }
