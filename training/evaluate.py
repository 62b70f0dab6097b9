"""Greedy evaluation of trained policies: success rate with its 95% interval, collisions, path lengths.

Any policy source flies (a run folder, a policy folder, a run's snapshot), on its own scenario or another,
with world overrides and conditions (pools of cities), so that a policy can be tried on cities it never saw.
"""

from __future__ import annotations

import functools
import json
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from training.checkpoint import load_policy_network
from training.config import TrainConfig
from training.levels import (
    check_flight_levels,
    climb_steps,
    level_action,
    policy_climb,
    policy_takes_last_move,
    run_flight_levels,
)
from training.metrics import EpisodeTally, wilson_interval
from training.networks import QNetwork, last_moves
from training.runtime import configure_torch
from training.trainer import read_run
from world import UavCityEnv, episode_seed, load_scenario

# Evaluation episodes draw their world seeds from this run seed unless told otherwise, apart from training's.
DEFAULT_EVAL_SEED = 1_000_003


def load_policies(run_dir: Path) -> tuple[list[QNetwork], str]:
    """The online network of each learner in a run's latest checkpoint, and the run's default scenario."""
    config, record = read_run(run_dir)
    configure_torch(config.torch_threads)
    return [load_policy_network(Path(run_dir) / name, config) for name in record["learners"]], config.scenario


def load_actors(source: Path) -> tuple[list[Callable[..., int]], str, str]:
    """Greedy actors (frame, values=None, step=None) -> action of a policy source, its default scenario, and
    its kind.

    A source is a run folder (its latest checkpoint), a policy folder (``manifest.json`` and one exported
    policy per UAV: the shipped ones, ``swarm export --all``), or a run's snapshot folder
    (``RUN/snapshots/<step>/learner_<i>.pt``, kept by ``swarm train --snapshot-every``). Policies with a
    flight level (``training.levels``) fly it, from the episode's ``step``.
    """
    source = Path(source)
    if not source.is_dir():
        raise FileNotFoundError(f"{source} is not a run folder: it does not exist (nor a policy or snapshot folder)")
    if (source / "manifest.json").is_file():
        return _policy_folder_actors(source)
    snapshots = snapshot_files(source)
    if snapshots:
        from training.checkpoint import read_learner_file

        config = TrainConfig.from_dict(json.loads(read_learner_file(snapshots[0])["config"]))
        configure_torch(config.torch_threads)
        networks = [load_policy_network(path, config) for path in snapshots]
        scenario, kind = config.scenario, "snapshot"
    else:
        networks, scenario = load_policies(source)
        kind = "run"
    levels = run_flight_levels(source)
    actors = [functools.partial(greedy_action, net, climb=climb_steps(levels, uav))
              for uav, net in enumerate(networks)]
    return actors, scenario, kind


def with_flight_levels(actors: list[Callable[..., int]], flight_levels: int) -> list[Callable[..., int]]:
    """``load_actors``'s actors flying the rule of ``flight_levels`` (0: none) instead of their own."""
    check_flight_levels(flight_levels)
    return [functools.partial(actor.func, *actor.args, **{**actor.keywords, "climb": climb_steps(flight_levels, uav)})
            for uav, actor in enumerate(actors)]


def snapshot_files(source: Path) -> list[Path]:
    """The learner files of a run's snapshot folder (``RUN/snapshots/<step>/learner_<i>.pt``) in UAV order, or
    none where ``source`` is not one (a run folder has its ``checkpoint.json``)."""
    source = Path(source)
    if (source / "checkpoint.json").is_file():
        return []
    return sorted(source.glob("learner_*.pt"), key=lambda p: int(p.stem.split("_")[1]))


def _policy_folder_actors(folder: Path) -> tuple[list[Callable[..., int]], str, str]:
    try:
        manifest = json.loads((folder / "manifest.json").read_text())
        names, scenario = list(manifest["policies"]), str(manifest["scenario"])
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"{folder}/manifest.json is not a policy manifest: {exc}") from None
    missing = [name for name in names if not (folder / name).is_file()]
    if missing:
        raise FileNotFoundError(f"{folder} lacks the policy file(s) its manifest names: {', '.join(missing)}")
    configure_torch(1)
    actors = []
    for name in names:
        extra = {"policy.json": ""}
        scripted = torch.jit.load(str(folder / name), _extra_files=extra)
        scripted.eval()
        try:
            info = json.loads(extra["policy.json"]) if extra["policy.json"] else {}
        except json.JSONDecodeError:
            info = {}
        climb = policy_climb(info, str(folder / name))
        actors.append(functools.partial(_scripted_action, scripted, climb=climb,
                                        takes_last=policy_takes_last_move(info, str(folder / name))))
    return actors, scenario, "policies"


def _scripted_action(policy: Any, frame: np.ndarray, values: list | None = None, *, climb: int | None = None,
                     step: int | None = None, last: int | None = None, takes_last: bool = False) -> int:
    """As ``greedy_action``, for an exported policy (its Q-values only: no C51 mass is recorded); one that
    ``takes_last`` is given the UAV's ``last`` move."""
    with torch.no_grad():
        batch = torch.from_numpy(np.ascontiguousarray(frame)).unsqueeze(0)
        q = policy.q_values_after(batch, last_moves([last])) if takes_last else policy.q_values(batch)
        return _chosen(q, values, climb=climb, step=step)


def _chosen(q: torch.Tensor, values: list | None, top: Callable[[int], float] = lambda action: float("nan"), *,
            climb: int | None = None, step: int | None = None) -> int:
    """The action of highest Q in ``q`` (1, actions), kept to a flight level where ``climb`` is set
    (``training.levels.level_action``); with ``values``, appends (its Q, its lead, ``top(action)``)."""
    action = level_action(q, step, climb)
    if values is not None:
        ranked = torch.sort(q[0], descending=True).values
        values.append((float(ranked[0]), float(ranked[0] - ranked[1]), top(action)))
    return action


def parse_condition(text: str) -> dict[str, Any]:
    """A condition from ``--city-seeds`` text: the world override it names (checked at once)."""
    from world.pools import parse_city_seeds

    return {"city_seeds": parse_city_seeds(text).spec}


def greedy_action(network: QNetwork, frame: np.ndarray, values: list | None = None, *, climb: int | None = None,
                  step: int | None = None, last: int | None = None) -> int:
    """The action of highest Q (kept to a flight level where ``climb`` is set, at episode step ``step``); with
    ``values``, also appends (Q of it, its lead over the next action, the probability its C51 distribution puts
    on the top atom of the support, NaN for the other heads). ``last``: the UAV's move of the previous step
    (None: none), for a network that takes it; the others ignore it."""
    with torch.no_grad():
        out = network(torch.from_numpy(np.ascontiguousarray(frame)).unsqueeze(0),
                      last_moves([last]) if network.last_move else None)
        if not network.distributional:
            return _chosen(out, values, climb=climb, step=step)
        return _chosen(network.expected_q(out), values, lambda action: float(out[0, action, -1].exp()),
                       climb=climb, step=step)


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


def teacher_actors(env: Any, name: str, close_in_deg: float = 0.0, turn_margin_m: float = 0.0,
                   layer_steps: int = 0, give_way_m: float = 0.0) -> dict[str, Callable[..., int]]:
    """Actors that fly ``env``'s UAVs with a privileged teacher (``training.teacher.TEACHERS``), one per UAV.

    Each UAV's teacher is planned afresh at the first step of every episode, from its take-off position; it
    sees the city map, its own pose and the target (the frame it is handed goes unused); with ``give_way_m``,
    also the other UAVs that its own camera shows within that range (``training.teacher.GiveWay``). What they
    score bounds what a pixel policy distilled from them can.
    """
    from training.teacher import check_teacher, make_teacher

    check_teacher(name, close_in_deg, turn_margin_m, layer_steps, give_way_m)
    agents = list(env.possible_agents)
    planned: dict[str, Any] = {}

    def actor(agent: str, frame: np.ndarray, values: list | None = None, last: int | None = None) -> int:
        index = agents.index(agent)
        position = env.positions[index]
        if env.step_count == 0 or agent not in planned:
            planned[agent] = make_teacher(name, env.config, env.city, position, close_in_deg, turn_margin_m,
                                          layer_steps, index, give_way_m)
        others = [env.positions[agents.index(a)] for a in env.agents if a != agent]
        return planned[agent].action(position, env.target_xy, others)

    return {agent: functools.partial(actor, agent) for agent in agents}


def evaluate(
    source: Path | None,
    *,
    episodes: int = 100,
    scenario: str | None = None,
    seed: int = DEFAULT_EVAL_SEED,
    conditions: list[dict[str, Any]] | None = None,
    overrides: dict[str, Any] | None = None,
    teacher: str | None = None,
    close_in_deg: float = 0.0,
    turn_margin_m: float = 0.0,
    layer_steps: int = 0,
    give_way_m: float = 0.0,
    flight_levels: int | None = None,
    label_with: str | None = None,
    warn: Callable[[str], None] | None = None,
) -> dict:
    """Fly ``episodes`` greedy episodes per condition with a source's policies (see ``load_actors``), or, with
    ``teacher`` instead of a source, with a privileged teacher (``teacher_actors``; ``scenario`` is then needed).

    ``overrides`` are world config fields applied to every condition (``start_jitter_m``, ``max_steps``, ...);
    each condition adds its own (``{"city_seeds": "0-999"}``). The top level of the result is over every
    condition's episodes together; ``conditions`` lists each with its own success and Wilson interval, and
    ``cities`` the success per city flown. Where the scenario's camera differs from the one the policies were
    trained with, ``warnings`` says so (and ``warn`` is called with it before any episode).

    ``flight_levels`` flies the source's policies with that rule instead of the one their files carry: 0 with no
    rule (every move as the network scores it), K >= 1 with UAV i climbing ``i * K`` steps and then flying level
    (``training.levels``); None as the files say. The same networks can so be measured with and without it.

    ``label_with`` names a teacher that labels every move of the source's own flights (``training.labels``), a
    layer per UAV as far apart as the policies' flight levels; the result's ``teacher_labels`` says how often the
    policies agree with it, by its reason, and why the failing flights ended. The flights are the same without it.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes = {episodes!r} is out of range: at least 1")
    if (source is None) == (teacher is None):
        raise ValueError("fly either a policy source or a teacher, not both and not neither")
    if flight_levels is not None and teacher is not None:
        raise ValueError("flight_levels sets a policy source's rule; a teacher's layers are its layer_steps")
    if label_with is not None:
        if teacher is not None:
            raise ValueError("label_with labels a policy source's flights: a teacher that flies needs no labels")
        from training.teacher import check_teacher

        check_teacher(label_with)
    if teacher is not None:
        if not scenario:
            raise ValueError(f"the {teacher!r} teacher flies a scenario that must be named")
        from training.teacher import check_teacher

        check_teacher(teacher, close_in_deg, turn_margin_m, layer_steps, give_way_m)
        actors_list, default_scenario, kind = [], scenario, "teacher"
        source = (f"teacher:{teacher}" + (f" close-in {close_in_deg:g} deg" if close_in_deg else "")
                  + (f" turn margin {turn_margin_m:g} m" if turn_margin_m else "")
                  + (f" layers {layer_steps} steps apart" if layer_steps else "")
                  + (f" giving way within {give_way_m:g} m" if give_way_m else ""))
    else:
        actors_list, default_scenario, kind = load_actors(source)
        if flight_levels is not None:
            actors_list = with_flight_levels(actors_list, flight_levels)
    scenario = scenario or default_scenario
    climbs = [actor.keywords.get("climb") for actor in actors_list if isinstance(actor, functools.partial)]
    label_layers = climbs[1] if len(climbs) > 1 and climbs[1] else 0  # UAV i climbs i * K: K apart
    labellers: list[tuple[Any, list]] = []
    conditions = list(conditions or [{}])
    labels = [", ".join(f"{k}={v}" for k, v in c.items()) or "as configured" for c in conditions]
    # Build every condition's world first: a bad override fails before any episode is flown.
    configs = [load_scenario(scenario, **(overrides or {}), **condition) for condition in conditions]
    warnings: list[str] = []
    if teacher is None:
        from world.config import camera_mismatch

        warnings = sorted({w for w in (camera_mismatch(default_scenario, c) for c in configs) if w})
        for warning in warnings if warn is not None else ():
            warn(warning)  # before the episodes: they may take minutes
    values: list[tuple[float, float, float]] = []
    per_condition, episodes_all = [], []
    for label, condition, config in zip(labels, conditions, configs, strict=True):
        env = UavCityEnv(config)
        agents = env.possible_agents
        if teacher is not None:
            actors = teacher_actors(env, teacher, close_in_deg, turn_margin_m, layer_steps, give_way_m)
        else:
            actors_now = actors_list * len(agents) if len(actors_list) == 1 else actors_list
            if len(actors_now) != len(agents):
                env.close()
                raise ValueError(f"{source} has {len(actors_list)} independent policies but scenario {scenario!r} "
                                 f"has {len(agents)} UAVs")
            # The episode's step, for policies that fly a level (every UAV steps at once, so it is the world's).
            actors = {agent: lambda frame, last=None, actor=actor, env=env: actor(frame, values=values,
                                                                                   step=env.step_count, last=last)
                      for agent, actor in zip(agents, actors_now, strict=True)}
        labeller = None
        if label_with is not None:
            from training.labels import TeacherLabels

            labeller = TeacherLabels(env, label_with, label_layers)
            actors = {agent: labeller.wrap(agent, actor) for agent, actor in actors.items()}
        try:
            result = run_episodes(env, actors, episodes=episodes, seed=seed, with_last=True)
        finally:
            env.close()
        result.update(condition=label, overrides=dict(condition))
        flown = result.pop("per_episode")
        episodes_all.extend(flown)
        if labeller is not None:
            labellers.append((labeller, flown))
        per_condition.append(result)
    overall = summarise(episodes_all)
    if any(climb is not None for climb in climbs):
        overall["climb_steps"] = climbs  # each UAV's flight level (``training.levels``)
    if flight_levels is not None:
        overall["flight_levels"] = flight_levels  # the rule flown, in place of the files' own
    if label_with is not None:
        from training.labels import summarise_labels

        overall["teacher_labels"] = summarise_labels(label_with, labellers[0][0].layer_steps, labellers)
    overall.update(
        source=str(source), source_kind=kind, scenario=scenario, seed=seed, overrides=dict(overrides or {}),
        conditions=per_condition, cities=_by_city(episodes_all), values=value_summary(values), warnings=warnings,
    )
    return overall


def run_episodes(env: Any, actors: dict[str, Callable[..., int]], *, episodes: int, seed: int,
                 with_last: bool = False) -> dict:
    """Episodes where each UAV's action is ``actors[uav](frame)`` (``actors[uav](frame, last=move)`` with
    ``with_last``: the UAV's move of the previous step, None at the first); episode k's world seed as in training.

    The summary (``summarise``) plus ``per_episode``: each episode's tally and the city it flew.
    """
    flown = []
    for k in range(episodes):
        observations, _ = env.reset(seed=episode_seed(seed, k))
        tally, step = EpisodeTally(), 0
        last: dict[str, int | None] = dict.fromkeys(env.possible_agents)
        while env.agents:
            if with_last:
                actions = {agent: actors[agent](observations[agent], last=last[agent]) for agent in env.agents}
                last.update(actions)
            else:
                actions = {agent: actors[agent](observations[agent]) for agent in env.agents}
            observations, rewards, terminations, truncations, infos = env.step(actions)
            step += 1
            tally.add_step(rewards, terminations, truncations, infos, step)
        flown.append((tally, int(getattr(env, "city_seed", -1))))
    result = summarise(flown)
    result["per_episode"] = flown
    return result


def summarise(flown: list[tuple[EpisodeTally, int]]) -> dict:
    """Success rate (every UAV arrived) with its Wilson interval, outcomes, collisions, paths, of episodes."""
    successes, reward_sum, outcomes, kinds, paths, arrival_steps = 0, 0.0, Counter(), Counter(), [], []
    for tally, _ in flown:
        successes += tally.success
        reward_sum += sum(tally.rewards.values())
        outcomes.update(tally.outcomes.values())
        kinds.update(tally.collided_with.values())
        paths.extend(tally.path_lengths.values())
        arrival_steps.extend(tally.end_steps[a] for a, o in tally.outcomes.items() if o == "arrived")
    episodes = len(flown)
    low, high = wilson_interval(successes, episodes)
    failures = [{"episode": k, "city": city, "uav": agent, "outcome": outcome,
                 "kind": tally.collided_with.get(agent, outcome), "step": tally.end_steps.get(agent),
                 "position": list(tally.end_positions.get(agent, ()))}
                for k, (tally, city) in enumerate(flown) for agent, outcome in sorted(tally.outcomes.items())
                if outcome != "arrived"]
    return {
        "episodes": episodes,
        "success_rate": successes / episodes if episodes else float("nan"),
        "success_ci95": [low, high],
        "mean_reward": reward_sum / episodes if episodes else float("nan"),
        "outcomes": dict(sorted(outcomes.items())),
        "collisions_by_kind": dict(sorted(kinds.items())),
        "mean_path_length_m": float(np.mean(paths)) if paths else float("nan"),
        "mean_steps_to_arrival": float(np.mean(arrival_steps)) if arrival_steps else float("nan"),
        "failures": failures,
    }


def _by_city(flown: list[tuple[EpisodeTally, int]]) -> dict[str, dict[str, Any]]:
    cities: dict[int, list[bool]] = {}
    for tally, city in flown:
        cities.setdefault(city, []).append(tally.success)
    out = {}
    for city, results in sorted(cities.items()):
        low, high = wilson_interval(sum(results), len(results))
        out[str(city)] = {"episodes": len(results), "success_rate": sum(results) / len(results),
                          "success_ci95": [low, high]}
    return out
