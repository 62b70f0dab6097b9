"""The city world as a PettingZoo ParallelEnv: N UAVs, first-person RGB cameras, a moving target."""

from __future__ import annotations

import copy
import dataclasses
import functools
import itertools
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from world.city import City, generate_city
from world.config import WorldConfig, load_scenario
from world.motion import (
    ACTION_NAMES,
    HOVER,
    N_ACTIONS,
    action_deltas,
    first_static_contact,
    resolve_moves,
    segment_point_distance_xy,
)
from world.pools import CITY_REDRAWS, START_CLEARANCE_M, NoStartError, parse_city_seeds, sample_starts
from world.scene import Scene
from world.target import MovingTarget

REACH_CELL_M = 1.0
"""Cell of a city's ``plan["reach"]`` grid (the cells from which its target can be reached; ``world.osm``)."""

OUTCOMES = ("arrived", "collision", "out_of_bounds", "time_limit")
CITY_CACHE = 64
"""Cities of a pool kept built (their boxes; the scene is rebuilt from them at a change of city)."""
SCENE_RENEW_EVERY = 100
"""Changes of city after which the PyBullet client is replaced by a new one: removing bodies does not free
their visual shapes (about 0.3 MB a city), so a fresh city every episode would grow without bound."""


class UavCityEnv(ParallelEnv):
    """UAVs fly a PyBullet city to a moving target, each seeing only its own forward camera.

    Actions are ``Discrete(7)``: up, down, front, back, left, right, hover. Reward: +20 on arrival,
    -20 on collision (building, ground, ceiling, another UAV) or on leaving the city, otherwise the
    decrease of the horizontal distance to the target. Arrival and collision terminate a UAV; the time
    limit truncates. A UAV that ended leaves ``agents`` and its body leaves the city.
    """

    metadata = {"name": "uav_city_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(self, config: WorldConfig, city: City | None = None, render_mode: str | None = None) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r} is unknown: None or 'rgb_array' is allowed")
        self.config = config
        self.render_mode = render_mode
        self.city = city if city is not None else generate_city(config)
        self.city_seed = config.city_seed
        """Seed of the city flown now: ``city_seed``, or the draw of the episode from the ``city_seeds`` pool."""
        self._pool = parse_city_seeds(config.city_seeds) if config.city_seeds else None
        self._cities: dict[int, City] = {config.city_seed: self.city}
        self._city_changes = 0
        self.possible_agents = [f"uav_{i}" for i in range(config.n_uavs)]
        self.agents: list[str] = []
        self._index = {name: i for i, name in enumerate(self.possible_agents)}
        self._deltas = action_deltas(config)
        self._check_starts()
        self._scene = Scene(config, self.city)
        self._target = MovingTarget(self.city.target_zone, config.target_speed_mps, config.step_duration_s)
        self._rng: np.random.Generator | None = None
        self.positions = np.array(config.starts, dtype=np.float64)
        self.distances = np.zeros(config.n_uavs)
        self.path_lengths = np.zeros(config.n_uavs)
        self.step_count = 0
        self.episode = -1
        self._alone: dict[tuple[int, bytes, bytes], Any] = {}
        """Static contacts `move_alone` found this step, by (UAV, start, move): the step takes them as found."""
        self._ahead: np.ndarray | None = None
        """The target's position at the next step, once asked for."""

    @functools.cache  # noqa: B019 - one space object per agent, as PettingZoo requires
    def observation_space(self, agent: str) -> spaces.Box:
        size = self.config.image_size
        return spaces.Box(0, 255, (size, size, 3), np.uint8)

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Discrete:
        return spaces.Discrete(N_ACTIONS)

    # --- episode -------------------------------------------------------------------------------------

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """Start an episode. A seed restarts the world's one Generator; without one, it carries on."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        elif self._rng is None:
            self._rng = np.random.default_rng(0)
        if self._pool is not None:
            self._use_city(self._pool.draw(self._rng))
        if self.config.start_region:
            for redraw in range(CITY_REDRAWS + 1):
                try:
                    self.positions = sample_starts(
                        self.city.start_region or self.config.start_region,
                        [float(s[2]) for s in self.config.starts],
                        self.config.start_separation_m,
                        self._clear_of_buildings,
                        self._rng,
                    )
                    break
                except NoStartError:
                    # A pool's city with no start from which the world's moves reach the target (a real district
                    # whose open cells do, while the moves' lattice does not): the episode draws another city.
                    # Only such episodes change; every other one is drawn as before.
                    if self._pool is None or self._pool.size == 1 or redraw == CITY_REDRAWS:
                        raise
                    self._use_city(self._pool.draw(self._rng))
        else:
            jitter = self._rng.uniform(-1.0, 1.0, size=(self.config.n_uavs, 2)) * self.config.start_jitter_m
            self.positions = np.array(self.config.starts, dtype=np.float64)
            self.positions[:, :2] += jitter
        self._target.reset(self._rng)
        self._alone, self._ahead = {}, None
        self.agents = list(self.possible_agents)
        self.step_count = 0
        self.episode += 1
        self.path_lengths[:] = 0.0
        self.distances = self._distances()
        self._scene.place_target(self._target.position_xy)
        for i in range(self.config.n_uavs):
            self._scene.place_uav(i, self.positions[i])
        observations = {agent: self.observe(agent) for agent in self.agents}
        infos = {agent: self._info(agent) for agent in self.agents}
        return observations, infos

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Move every live UAV at once, then render the camera of each UAV that acted."""
        acted, rewards, terminations, truncations, infos = self.advance(actions)
        observations = {agent: self.observe(agent) for agent in acted}
        return observations, rewards, terminations, truncations, infos

    def advance(self, actions: dict[str, Any]) -> tuple[list[str], dict, dict, dict, dict]:
        """The step without the rendering: for callers that render and ship each camera in turn.

        Returns the agents that acted (whose observations `observe` then gives), rewards,
        terminations, truncations and infos.
        """
        live = list(self.agents)
        if not live:
            raise ValueError("the episode is over (no live UAVs): call reset() first")
        chosen = self._check_actions(actions, live)
        deltas = self._deltas[[chosen[a] for a in live]]
        return self._move(live, deltas, {a: ACTION_NAMES[chosen[a]] for a in live})

    def advance_to(self, positions: dict[str, Any]) -> tuple[list[str], dict, dict, dict, dict]:
        """A step in which each live UAV flies straight to a given position (where its autopilot says it is).

        The hardware-in-the-loop world uses it: the vehicles move, the world checks their paths against
        the city and each other and scores them exactly as for a discrete move. A live UAV without a
        position stays where it is.
        """
        live = list(self.agents)
        if not live:
            raise ValueError("the episode is over (no live UAVs): call reset() first")
        unknown = sorted(set(positions) - set(live))
        if unknown:
            raise ValueError(f"positions for {unknown}, which are not live: live agents are {live}")
        deltas = np.zeros((len(live), 3))
        for k, agent in enumerate(live):
            if agent in positions:
                target = np.asarray(positions[agent], dtype=np.float64)
                if target.shape != (3,) or not np.all(np.isfinite(target)):
                    raise ValueError(f"position for {agent!r} must be three finite numbers, got {positions[agent]!r}")
                deltas[k] = target - self.positions[self._index[agent]]
        return self._move(live, deltas, dict.fromkeys(live, "flown"))

    def _move(
        self, live: list[str], deltas: np.ndarray, labels: dict[str, str]
    ) -> tuple[list[str], dict, dict, dict, dict]:
        idx = [self._index[a] for a in live]
        starts = self.positions[idx]
        static = {k: self._alone[key] for k in range(len(live))
                  if (key := (idx[k], starts[k].tobytes(), deltas[k].tobytes())) in self._alone}
        self._alone, self._ahead = {}, None
        ends, contacts, travelled = resolve_moves(starts, deltas, live, self.city, self.config.uav_radius_m, static)
        self._target.advance()
        target_xy = self._target.position_xy
        self.step_count += 1
        before = self.distances.copy()
        self.positions[idx] = ends
        self.path_lengths[idx] += travelled * np.linalg.norm(deltas, axis=1)
        self.distances = self._distances()

        rewards, terminations, truncations, infos = {}, {}, {}, {}
        for k, agent in enumerate(live):
            i = idx[k]
            reward, outcome, detail = self._score(contacts[k], starts[k], ends[k], target_xy, before[i],
                                                  self.distances[i])
            terminated = outcome is not None
            truncated = not terminated and self.step_count >= self.config.max_steps
            if truncated:
                outcome = "time_limit"
            rewards[agent] = float(reward)
            terminations[agent] = terminated
            truncations[agent] = truncated
            info = self._info(agent)
            info["action"] = labels[agent]
            if outcome is not None:
                info["outcome"] = outcome
                if detail is not None:
                    info["collided_with"] = detail.what
                    info["collided_detail"] = detail.detail
            infos[agent] = info
        self.agents = [a for a in live if not (terminations[a] or truncations[a])]
        for agent in live:
            if agent not in self.agents:
                self._scene.hide_uav(self._index[agent])
            else:
                self._scene.place_uav(self._index[agent], self.positions[self._index[agent]])
        self._scene.place_target(target_xy)
        return live, rewards, terminations, truncations, infos

    def _score(
        self, contact: Any, start: np.ndarray, end: np.ndarray, target_xy: np.ndarray, before: float, after: float
    ) -> tuple[float, str | None, Any]:
        """A UAV's reward for a move, and its outcome (None: it flies on) and contact."""
        if contact is not None:
            outcome = "out_of_bounds" if contact.what == "out_of_bounds" else "collision"
            return self.config.reward_collision, outcome, contact
        if segment_point_distance_xy(start, end, target_xy) <= self.config.arrival_radius_m:
            return self.config.reward_arrival, "arrived", None
        return float(before - after), None, None

    def move_alone(self, agent: str, action: Any) -> tuple[np.ndarray, float, bool, bool]:
        """Where ``action`` takes live ``agent`` at the next step were no other UAV in its way: its position, reward,
        termination and truncation. The world is left as it is.

        Where no other UAV can come within contact of it during the step, `advance` gives the agent these very
        values (the same arithmetic on the same numbers), whatever the others do.
        """
        if agent not in self.agents:
            raise ValueError(f"{agent!r} is not live: live agents are {self.agents}")
        i = self._index[agent]
        start = self.positions[[i]]
        delta = self._deltas[[check_action(action, agent)]]
        ends, contacts, _ = resolve_moves(start, delta, [agent], self.city, self.config.uav_radius_m)
        # The step that follows moves this UAV along this very segment unless its action or start differs: it
        # takes this static contact instead of computing it again.
        self._alone[(i, start[0].tobytes(), delta[0].tobytes())] = contacts[0]
        target_xy = self.target_ahead()
        positions = self.positions.copy()
        positions[i] = ends[0]
        after = self._distances(positions, target_xy)
        reward, outcome, _ = self._score(contacts[0], start[0], ends[0], target_xy, self.distances[i], after[i])
        terminated = outcome is not None
        truncated = not terminated and self.step_count + 1 >= self.config.max_steps
        return ends[0], float(reward), terminated, truncated

    def target_ahead(self) -> np.ndarray:
        """Where the target will be at the next step."""
        if self._ahead is None:
            ahead = copy.copy(self._target)
            ahead.advance()
            self._ahead = ahead.position_xy
        return self._ahead.copy()

    def observe_ahead(self, agent: str, position: np.ndarray, ended: bool) -> np.ndarray:
        """The frame ``agent`` sees at the next step from ``position``, rendered now: the beacon and the agent's own
        body go to their places of the next step (its body hidden if it ``ended``), every other body stays where it
        is. `advance` then puts every body where this leaves it, or moves it on."""
        i = self._index[agent]
        self._scene.place_target(self.target_ahead())
        if ended:
            self._scene.hide_uav(i)
        else:
            self._scene.place_uav(i, position)
        return self._scene.render_first_person(position)

    def observe(self, agent: str) -> np.ndarray:
        """The forward camera frame of one UAV at its current position."""
        if agent not in self._index:
            raise ValueError(f"unknown agent {agent!r}: one of {self.possible_agents} is allowed")
        return self._scene.render_first_person(self.positions[self._index[agent]])

    def observe_as_if(self, agent: str, moved: dict[int, Any]) -> np.ndarray:
        """The frame ``agent`` would see were the UAVs numbered in ``moved`` at those positions.

        Only the picture changes: the world's state is untouched, and every body is back in its place on
        return. A distillation uses it to show a UAV another one close ahead, far more often than flights
        bring two together.
        """
        if agent not in self._index:
            raise ValueError(f"unknown agent {agent!r}: one of {self.possible_agents} is allowed")
        try:
            for index, position in moved.items():
                self._scene.place_uav(index, np.asarray(position, dtype=np.float64))
            return self.observe(agent)
        finally:
            for index in moved:
                if self.possible_agents[index] in self.agents:
                    self._scene.place_uav(index, self.positions[index])
                else:
                    self._scene.hide_uav(index)

    def render(self) -> np.ndarray | None:
        """With render_mode 'rgb_array': the cameras of all UAVs side by side."""
        if self.render_mode is None:
            return None
        return np.concatenate([self.observe(a) for a in self.possible_agents], axis=1)

    def close(self) -> None:
        self._scene.close()

    # --- ground truth for servers, recorders and tests ----------------------------------------------

    @property
    def target_xy(self) -> np.ndarray:
        return self._target.position_xy

    def _distances(self, positions: np.ndarray | None = None, target_xy: np.ndarray | None = None) -> np.ndarray:
        positions = self.positions if positions is None else positions
        target_xy = self._target.position_xy if target_xy is None else target_xy
        return np.linalg.norm(positions[:, :2] - target_xy[None, :], axis=1)

    def _info(self, agent: str) -> dict[str, Any]:
        i = self._index[agent]
        return {
            "position": tuple(float(v) for v in self.positions[i]),
            "distance_m": float(self.distances[i]),
            "path_length_m": float(self.path_lengths[i]),
            "step": self.step_count,
            "city_seed": self.city_seed,
        }

    def _check_actions(self, actions: dict[str, Any], live: list[str]) -> dict[str, int]:
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict of agent name -> action, not {type(actions).__name__}")
        chosen: dict[str, int] = {}
        for agent, action in actions.items():
            if agent not in self._index:
                raise ValueError(f"action for unknown agent {agent!r}: agents are {self.possible_agents}")
            if agent not in live:
                raise ValueError(f"action for {agent!r}, which has finished its episode: live agents are {live}")
            chosen[agent] = check_action(action, agent)
        missing = [a for a in live if a not in chosen]
        if missing:
            raise ValueError(f"no action for live agent(s) {missing}: every live agent needs one (6 = hover)")
        return chosen

    def _use_city(self, seed: int) -> None:
        """Fly city ``seed`` from now on (built once, then kept while the cache has room)."""
        if seed == self.city_seed:
            return
        city = self._cities.get(seed)
        if city is None:
            city = generate_city(dataclasses.replace(self.config, city_seed=seed))
            if len(self._cities) >= CITY_CACHE:
                self._cities.pop(next(iter(self._cities)))
            self._cities[seed] = city
        if city.target_zone != self.city.target_zone:
            self._target = MovingTarget(city.target_zone, self.config.target_speed_mps, self.config.step_duration_s)
        self.city, self.city_seed = city, seed
        self._city_changes += 1
        if self._city_changes % SCENE_RENEW_EVERY == 0:
            self._scene.close()
            self._scene = Scene(self.config, city)
        else:
            self._scene.set_city(city)

    def _clear_of_buildings(self, point: np.ndarray) -> bool:
        radius = self.config.uav_radius_m + START_CLEARANCE_M
        if first_static_contact(point, np.zeros(3), self.city, radius) is not None:
            return False
        reach = self.city.plan.get("reach") if isinstance(self.city.plan, dict) else None
        if reach is None:
            return True
        i, j = int(point[0] // REACH_CELL_M), int(point[1] // REACH_CELL_M)
        if not (0 <= i < reach.shape[0] and 0 <= j < reach.shape[1] and reach[i, j]):
            return False
        from world.osm import lattice_reaches

        return lattice_reaches(self.config, self.city, point)

    def _check_starts(self) -> None:
        if self.config.start_region:
            return  # drawn at each reset, clear of the city of that episode (world.pools.sample_starts)
        r = self.config.uav_radius_m
        starts = np.array(self.config.starts, dtype=np.float64)
        slack = np.sqrt(2.0) * self.config.start_jitter_m
        for i, start in enumerate(starts):
            for dx, dy in itertools.product((-slack, slack), repeat=2):
                p = start + np.array([dx, dy, 0.0])
                if first_static_contact(p, np.zeros(3), self.city, r) is not None or not (
                    0 < p[0] < self.city.size_m[0] and 0 < p[1] < self.city.size_m[1]
                ):
                    raise ValueError(f"starts[{i}]={tuple(float(v) for v in start)} touches a building or the city's "
                                     f"edge in city {self.config.city_seed}: move it or draw starts in a start_region")
        for i, j in itertools.combinations(range(len(starts)), 2):
            if np.linalg.norm(starts[i] - starts[j]) - 2.0 * slack < 2.0 * r:
                raise ValueError(
                    f"starts[{i}] and starts[{j}] are too close for start_jitter_m={self.config.start_jitter_m}: "
                    f"UAVs need {2 * r:g} m between them"
                )


def check_action(action: Any, agent: str = "agent") -> int:
    """An action as an int in 0..6, or a ValueError naming the value and what is allowed."""
    if isinstance(action, np.ndarray) and action.shape == ():
        action = action.item()
    if isinstance(action, bool | np.bool_) or not isinstance(action, int | np.integer):
        raise ValueError(
            f"action {action!r} for {agent!r} has type {type(action).__name__}: an integer 0..{N_ACTIONS - 1} "
            f"({', '.join(f'{i}={n}' for i, n in enumerate(ACTION_NAMES))}) is allowed"
        )
    value = int(action)
    if not 0 <= value < N_ACTIONS:
        raise ValueError(f"action {value} for {agent!r} is out of range: 0..{N_ACTIONS - 1} is allowed")
    return value


def episode_seed(run_seed: int, episode: int) -> int:
    """The world seed of episode ``episode`` of a run, independent of every other episode's.

    Every runner (the in-process trainer, the world server) seeds episode k with this, so a run can
    resume at any episode and a distributed run replays the in-process one exactly.
    """
    return int(np.random.SeedSequence([run_seed, episode]).generate_state(1)[0])


def make_env(scenario: str = "s1", render_mode: str | None = None, **overrides: Any) -> UavCityEnv:
    """The world of a shipped scenario (or a scenario TOML path), with config overrides."""
    return UavCityEnv(load_scenario(scenario, **overrides), render_mode=render_mode)


__all__ = ["UavCityEnv", "make_env", "check_action", "episode_seed", "OUTCOMES", "HOVER"]
