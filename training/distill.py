"""Distillation of a privileged teacher into pixel policies, one per UAV, with DAgger.

Each UAV's policy is a C51-Duel network (the same ``QNetwork`` the learners train, so ``swarm eval``,
``swarm export`` and ``swarm launch --mode fly`` take it as they take a trained one) that sees only that
UAV's camera. The teacher (``training.teacher.RouteTeacher``) plans with the city map, the UAV's own pose
and the target, and sees another UAV only where ``give_way_m`` has it wait for one in its own camera's view;
it is only the label: what the policy flies on is pixels.

Iteration k flies ``episodes_per_iteration`` episodes of the scenario (each drawing its city and starts
from its seed): at every step each UAV takes the teacher's move with probability ``beta ** k`` and its own
policy's otherwise, and the teacher's move is stored as the label of the frame the UAV saw (DAgger: the
policy is taught in the states it reaches itself, not only along the teacher's routes). A label is the set
of every move that starts a shortest route (lattice routes tie often, and which tied move a planner takes
cannot be seen in a frame). Then each UAV's network takes ``updates_per_iteration`` steps on batches drawn
from everything its UAV has seen, each frame randomly shifted (``augment``: DrQ's shift, or up and down
only), minimising the negative log of the probability its Q-values (as logits) give to the label's set; its
greedy move is then one of the set. The run
folder is a training run folder (``config.toml``, ``checkpoint.json``, learner checkpoints) with a snapshot
after each iteration and ``distill.csv``. It also keeps what a resume needs (the state in ``checkpoint.json``, the
optimisers, and every stored frame in ``distill-frames/``, one file per UAV and iteration): ``swarm distill
--resume RUN`` runs on exactly as if it had never stopped.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import shutil
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from swarm.fabric.actions import N_ACTIONS
from training.checkpoint import atomic_write, load_learner, load_policy_network, save_learner
from training.config import AUGMENTS, make_config
from training.learner import Learner
from training.levels import UP, check_flight_levels, climb_steps, level_action
from training.metrics import EpisodeTally, Window
from training.networks import LAST_NONE, PACKED_FRAME_BYTES, last_moves, load_weights, pack_frames
from training.replay import Lz4Frames
from training.runtime import configure_torch
from training.teacher import (
    LAYERED,
    LAYERED_NAMES,
    LEFT,
    RIGHT,
    TEACHERS,
    GiveWay,
    RouteTeacher,
    StreetTeacher,
    check_teacher,
    make_teacher,
)
from training.tensorboard import RunBoard
from training.trainer import CHECKPOINT_FILE, CONFIG_FILE, RUN_FORMAT, RUN_VERSION, keep_snapshot, read_run
from world import episode_seed, load_scenario
from world.env import UavCityEnv
from world.scene import CAMERA_AHEAD_M

DISTILL_FILE = "distill.toml"
FRAMES_DIR = "distill-frames"
LOG_FILE = "distill.csv"
SLIDES = (LEFT, RIGHT)
"""The moves of ``noise``: north and south."""
LOG_COLUMNS = ("iteration", "env_steps", "episodes", "beta", "success_rate", "teacher_agreement", "frames_per_uav",
               "loss", "seconds")


@dataclass(frozen=True)
class DistillConfig:
    """A distillation run: the world it flies, how many DAgger iterations, and how each network learns."""

    scenario: str = "s1-wide"
    """Scenario flown (its city pool and start region are what the policies learn to fly)."""
    city_seeds: str = ""
    """Another pool of cities than the scenario's own (``"fresh"``, ``"1000-1063"``); empty: the scenario's."""
    seed: int = 0
    """Run seed: networks, episode seeds, mixing and batch draws all derive from it."""
    iterations: int = 10
    """DAgger iterations (fly, then learn)."""
    episodes_per_iteration: int = 16
    """Episodes flown per iteration."""
    beta: float = 0.5
    """Teacher-mixing base: iteration k takes the teacher's move with probability beta ** k (1 at first)."""
    updates_per_iteration: int = 400
    """Gradient steps of each UAV's network per iteration."""
    batch_size: int = 64
    learning_rate: float = 3e-4
    augment: str = "shift"
    """How each training frame is shifted: ``shift`` (DrQ: up to ``augment_pad`` pixels on both axes),
    ``vshift`` (up and down only: where a street or the beacon lies across the frame, its bearing, is what the
    teacher's moves depend on) or ``none``."""
    augment_pad: int = 4
    """Largest shift of a training frame, in pixels (0: none)."""
    max_steps: int = 300
    """Time limit of a collection episode."""
    max_frames: int = 60_000
    """Frames kept per UAV (the oldest go first); 21 KB each."""
    teacher: str = "route"
    """``route``: every move that starts a shortest route (``RouteTeacher``); ``street``: keep to the east-west
    streets, then sideways to the target once the blocks are behind (``StreetTeacher``, ``blocks`` layout)."""
    close_in_deg: float = 0.0
    """``street`` only: past the blocks, fly on east until the beacon is this far off the nose, then sideways
    (0: sideways at once, onto the beacon's line, where the UAVs meet most)."""
    turn_margin_m: float = 0.0
    """``street`` only: turn into a street from the strip only this far inside its band, and sideways past the
    blocks only this far beyond them, so that a student turning a little early still clears the corner."""
    layer_steps: int = 0
    """``street`` only: UAV i flies ``i * layer_steps`` vertical steps above its take-off altitude, so that no
    two UAVs' paths cross at one height (0: all at the take-off altitude)."""
    give_way_m: float = 0.0
    """The teacher hovers while another UAV is in its camera's view within this range (``GiveWay``; 0: never).
    Frames where it does are rare (a few in a thousand), so each batch draws ``GIVE_WAY_SHARE`` of its frames
    from them (and from the ``encounters`` frames)."""
    encounters: float = 0.0
    """With ``give_way_m``: the chance, at each UAV's decision, of also storing a frame that shows another UAV
    at a random place ahead (within the camera's view, up to 1.75 x ``give_way_m`` away), labelled with what
    the teacher would do were it there. Flights bring two UAVs close only a few times in a thousand frames;
    these frames teach both when to wait and when a UAV is far enough to fly on."""
    flight_levels: int = 0
    """``street`` or ``corridor``: each UAV flies a level of its own (``training.levels``): UAV i climbs ``i *
    flight_levels`` vertical steps at take-off (its teacher is layered so, ``layer_steps``), then its network
    chooses among the level moves only, while collecting as when flown. Frames of the climb are not stored: the
    rule flies it. 0: no levels."""
    noise: float = 0.0
    """The chance that a move the teacher flies is a random slide instead (north or south), its frame labelled with
    the teacher's move all the same: the teacher's own flights then leave its routes and show how it comes back
    to them (noise injected into the demonstrator, as DART does), where without it a student sees only the
    teacher's routes until it flies itself. 0: none (and no extra draw: a run without it is unchanged)."""
    share_frames: bool = False
    """Each UAV's network learns from every UAV's stored frames, not only its own. The networks stay one per UAV
    and each flies on its own camera alone; only what they are taught from is pooled (three times the frames with
    three UAVs). False: each from its own (and a run is the run it was)."""
    last_move: bool = False
    """Each network also takes its UAV's move of the previous step (the move flown, whoever chose it; none at an
    episode's first step), stored with every frame: a frame alone cannot tell a slide held along a block from the
    same slide about to be reversed. A frame-only start (``init_from``) starts it unchanged, and its stored frames,
    which carry no last move, are taught with none. False: the frame only."""
    last_move_dropout: float = 0.0
    """With ``last_move``: the chance that a training frame's last move is given as none. A network given its
    last move can lean on it where the frame shows what to do (on the teacher's flights the next move is most
    often the last one again), and then goes on as it went where the frame says otherwise; given none as often,
    it must read the frame (the past-motion dropout of imitation learning). 0: the move as stored always."""
    init_from: str = ""
    """What starts each UAV's network (a fine-tuning run): a run folder's latest checkpoint (a distillation's
    stored frames too), a snapshot folder or a policy folder (``FOLDER#K``: member K of each ensemble, as
    ``training.finetune.init_networks`` reads it); empty: at random."""

    def __post_init__(self) -> None:
        for name in ("iterations", "episodes_per_iteration", "updates_per_iteration", "batch_size", "max_steps",
                     "max_frames"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} = {value!r} is out of range: an integer >= 1 is allowed")
        if not (isinstance(self.seed, int) and 0 <= self.seed < 2**31):
            raise ValueError(f"seed = {self.seed!r} is out of range: 0 .. 2**31 - 1")
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"beta = {self.beta!r} is out of range: 0 .. 1")
        if not (math.isfinite(self.learning_rate) and 0 < self.learning_rate <= 1):
            raise ValueError(f"learning_rate = {self.learning_rate!r} is out of range: (0, 1]")
        check_teacher(self.teacher, self.close_in_deg, self.turn_margin_m, self.layer_steps, self.give_way_m)
        check_flight_levels(self.flight_levels)
        if self.flight_levels and self.layer_steps:
            raise ValueError(f"flight_levels = {self.flight_levels!r} layers the teacher itself: it takes no "
                             f"layer_steps (got {self.layer_steps!r})")
        if self.flight_levels and self.teacher not in LAYERED:
            raise ValueError(f"flight_levels = {self.flight_levels!r} needs teacher = {LAYERED_NAMES}, not "
                             f"{self.teacher!r}")
        _check_fraction("encounters", self.encounters)
        if self.encounters and not self.give_way_m:
            raise ValueError(f"encounters = {self.encounters!r} needs give_way_m above 0: without it, no frame "
                             "is labelled as giving way")
        _check_fraction("noise", self.noise)
        if not isinstance(self.share_frames, bool):
            raise ValueError(f"share_frames = {self.share_frames!r} is not true or false")
        if not isinstance(self.last_move, bool):
            raise ValueError(f"last_move = {self.last_move!r} is not true or false")
        _check_fraction("last_move_dropout", self.last_move_dropout)
        if self.last_move_dropout and not self.last_move:
            raise ValueError(f"last_move_dropout = {self.last_move_dropout!r} needs last_move: a frame-only network "
                             "takes no move to drop")
        if self.augment not in AUGMENTS:
            raise ValueError(f"augment = {self.augment!r} is unknown: one of {', '.join(AUGMENTS)} is allowed")
        if not (isinstance(self.augment_pad, int) and 0 <= self.augment_pad <= 16):
            raise ValueError(f"augment_pad = {self.augment_pad!r} is out of range: 0 .. 16")


class Distiller:
    """Runs a distillation into ``run_dir`` (a new folder)."""

    board: RunBoard | None = None
    """TensorBoard events of the run, while it runs."""

    def __init__(self, config: DistillConfig, run_dir: Path, announce: Any = print, *, new: bool = True) -> None:
        configure_torch(1)
        self.config = config
        self.run_dir = Path(run_dir)
        self.announce = announce
        if new and ((self.run_dir / CONFIG_FILE).exists() or (self.run_dir / DISTILL_FILE).exists()):
            raise ValueError(f"{self.run_dir} already holds a run: choose another folder")
        pool = {"city_seeds": config.city_seeds} if config.city_seeds else {}
        self.world = load_scenario(config.scenario, max_steps=config.max_steps, **pool)
        self.env = UavCityEnv(self.world)
        self.agents = list(self.env.possible_agents)
        self.train_config = make_config("c51-duel", "cpu", scenario=config.scenario, seed=config.seed,
                                        augment=config.augment if config.augment_pad else "none",
                                        augment_pad=config.augment_pad, last_move_input=config.last_move)
        self.learners = [Learner(self.train_config, config.seed + i) for i in range(len(self.agents))]
        self.optimizers = [torch.optim.Adam(ln.online.parameters(), lr=config.learning_rate) for ln in self.learners]
        self.frames = [self._new_store() for _ in self.agents]
        """Each UAV's stored frames (packed), a ring of ``max_frames`` slots, each frame LZ4-compressed (about 1 KB of
        its 21 KB on the cities' frames): an empty slot costs a pointer, so the ring is not grown."""
        self.labels = [np.zeros(config.max_frames, dtype=self._label_dtype) for _ in self.agents]
        """Each UAV's labels: bit ``m`` set where move ``m`` starts a shortest route (``GIVE_WAY_FLAG`` where the
        teacher gave way); with ``last_move``, the UAV's last move plus one in the bits from ``LAST_SHIFT`` (0
        where none is known: a frame stored without it)."""
        self.count = [0] * len(self.agents)
        self.next = [0] * len(self.agents)
        self.serial = [0] * len(self.agents)
        """Frames each UAV has stored since the run began (frame ``k`` lives in slot ``k % max_frames``)."""
        self.segments: list[list[list]] = [[] for _ in self.agents]
        """Each UAV's saved frame files: [first serial, end serial, frames file, labels file], in order."""
        self.rng = np.random.default_rng([config.seed, 7])
        self.env_steps = 0
        self.episodes = 0
        self.iteration = 0
        if new and config.init_from:
            self._start_from(Path(config.init_from))

    @classmethod
    def resume(cls, run_dir: Path, iterations: int | None = None, announce: Any = print) -> Distiller:
        """The distillation in ``run_dir`` as its last iteration left it, to run on to ``iterations`` in all."""
        run_dir = Path(run_dir)
        if not (run_dir / DISTILL_FILE).is_file() or not (run_dir / CHECKPOINT_FILE).is_file():
            raise ValueError(f"{run_dir} holds no distillation to resume (no {DISTILL_FILE} and {CHECKPOINT_FILE})")
        saved = tomllib.loads((run_dir / DISTILL_FILE).read_text())
        config = DistillConfig(**saved)
        if iterations is not None:
            config = dataclasses.replace(config, iterations=iterations)
        record = json.loads((run_dir / CHECKPOINT_FILE).read_text())
        state = record.get("distilled", {}).get("state")
        if state is None:
            raise ValueError(f"{run_dir} holds no distillation state to resume: it was not written by swarm distill")
        if state["iteration"] >= config.iterations:
            raise ValueError(f"{run_dir} has run its {state['iteration']} iterations: give --iterations N above "
                             f"{state['iteration']} to go on")
        self = cls(config, run_dir, announce, new=False)
        for learner, name in zip(self.learners, record["learners"], strict=True):
            load_learner(learner, run_dir / name, run_dir)
        optimizers = torch.load(run_dir / state["optimizers"], weights_only=True)
        for optimizer, saved_state in zip(self.optimizers, optimizers, strict=True):
            optimizer.load_state_dict(saved_state)
        self.rng.bit_generator.state = state["rng"]
        self.env_steps, self.episodes, self.iteration = state["env_steps"], state["episodes"], state["iteration"]
        self._load_frames(run_dir, state)
        return self

    @property
    def _label_dtype(self) -> type:
        return np.uint16 if self.config.last_move else np.uint8

    def _new_store(self) -> Lz4Frames:
        return Lz4Frames(self.config.max_frames, (PACKED_FRAME_BYTES,))

    def _load_frames(self, run_dir: Path, state: dict[str, Any]) -> None:
        """Each UAV's stored frames and labels, as a distillation's saved ``state`` lists them in ``run_dir``."""
        size = self.config.max_frames
        for uav, (segments, end) in enumerate(zip(state["segments"], state["serial"], strict=True)):
            store, self.labels[uav] = self._new_store(), np.zeros(size, dtype=self._label_dtype)
            self.frames[uav] = store
            covered = end
            segments = [seg for seg in segments if seg[1] > end - size]  # older ones the ring has overwritten
            for first, last, frames_name, labels_name in reversed(segments):
                frames, labels = np.load(run_dir / frames_name, mmap_mode="r"), np.load(run_dir / labels_name)
                if len(frames) != last - first or len(labels) != last - first or last != covered:
                    raise ValueError(f"{run_dir / frames_name} does not hold frames {first}..{covered}")
                keep = slice(max(first, end - size) - first, None)  # older frames are overwritten in the ring
                slots = np.arange(first, last)[keep] % size
                for slot, frame in zip(slots.tolist(), frames[keep], strict=True):
                    store.put(slot, frame)
                self.labels[uav][slots] = labels[keep]
                covered = first
            if covered > max(0, end - size):
                raise ValueError(f"{run_dir / FRAMES_DIR} lacks UAV {uav}'s frames {max(0, end - size)}..{covered}")
            self.segments[uav] = [list(seg) for seg in segments]
            self.serial[uav], self.count[uav], self.next[uav] = end, min(end, size), end % size

    def _start_from(self, source: Path) -> None:
        """Each UAV's networks from the latest checkpoint of the run in ``source``; where that run is a
        distillation, its stored frames and labels too (linked into this run's folder, so that it resumes on
        its own)."""
        if not (source / CHECKPOINT_FILE).is_file():  # a snapshot or a policy folder: networks only
            from training.finetune import init_networks

            start = dataclasses.replace(self.train_config, init_from=str(source))
            for learner, network in zip(self.learners, init_networks(start, len(self.learners)), strict=True):
                load_weights(learner.online, network.state_dict())
                load_weights(learner.target, network.state_dict())
            return
        config, record = read_run(source)
        if config.algo != self.train_config.algo or config.policy != "ip":
            raise ValueError(f"init_from = {str(source)!r} is a {config.algo}-{config.policy} run: a c51-duel-ip "
                             "run (one network per UAV) is needed")
        if len(record["learners"]) != len(self.learners):
            raise ValueError(f"init_from = {str(source)!r} has {len(record['learners'])} UAVs' networks, scenario "
                             f"{self.config.scenario!r} has {len(self.learners)} UAVs")
        if config.last_move_input and not self.config.last_move:
            raise ValueError(f"init_from = {str(source)!r}: its networks also take their UAV's last move; give "
                             "--last-move to start from them")
        for learner, name in zip(self.learners, record["learners"], strict=True):
            network = load_policy_network(source / name, config)
            load_weights(learner.online, network.state_dict())
            load_weights(learner.target, network.state_dict())
        state = record.get("distilled", {}).get("state")
        if state is None:
            return
        if len(state["segments"]) != len(self.learners):
            raise ValueError(f"init_from = {str(source)!r} stored frames of {len(state['segments'])} UAVs, scenario "
                             f"{self.config.scenario!r} has {len(self.learners)} UAVs")
        (self.run_dir / FRAMES_DIR).mkdir(parents=True, exist_ok=True)
        for segments, end in zip(state["segments"], state["serial"], strict=True):
            for _, last, *names in segments:
                for name in names if last > end - self.config.max_frames else ():  # what this run's ring keeps
                    if not (self.run_dir / name).exists():
                        _link_or_copy(source / name, self.run_dir / name)
        self._load_frames(self.run_dir, state)

    def run(self) -> dict[str, Any]:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / DISTILL_FILE).write_text(
            "".join(f"{k} = {json.dumps(v)}\n" for k, v in dataclasses.asdict(self.config).items()))
        if self.iteration == 0:
            with open(self.run_dir / LOG_FILE, "w", newline="") as handle:
                csv.writer(handle).writerow(LOG_COLUMNS)
        row: dict[str, Any] = {}
        self.board = RunBoard(self.run_dir, purge_step=self.env_steps + 1 if self.iteration else None)
        try:
            for iteration in range(self.iteration, self.config.iterations):
                start = time.perf_counter()
                beta = self.config.beta ** iteration
                flown = self._collect(beta)
                loss = self._learn()
                row = {"iteration": iteration, "env_steps": self.env_steps, "episodes": self.episodes, "beta": beta,
                       **flown, "frames_per_uav": self.count[0], "loss": loss,
                       "seconds": time.perf_counter() - start}
                with open(self.run_dir / LOG_FILE, "a", newline="") as handle:
                    csv.writer(handle).writerow([_cell(row[c]) for c in LOG_COLUMNS])
                self.board.distill_row(row)
                self.iteration = iteration + 1
                self._save()
                self.announce(f"iteration {iteration}: {self.env_steps} steps, beta {beta:.3f}, success while "
                              f"collecting {flown['success_rate']:.2f}, agreement with the teacher "
                              f"{flown['teacher_agreement']:.2f}, loss {loss:.3f}")
        finally:
            self.env.close()
            self.board.close()
        return row

    # --- flying ----------------------------------------------------------------------------------------

    def _collect(self, beta: float) -> dict[str, float]:
        successes, agree, decisions = 0, 0, 0
        for _ in range(self.config.episodes_per_iteration):
            observations, _ = self.env.reset(seed=episode_seed(self.config.seed, self.episodes))
            self.episodes += 1
            teachers = {a: self._teacher(self.env.positions[i], i) for i, a in enumerate(self.agents)}
            last: dict[str, int | None] = dict.fromkeys(self.agents)  # each UAV's move flown at the last step
            tally, step = EpisodeTally(), 0
            while self.env.agents:
                actions = {}
                for agent in self.env.agents:
                    i = self.agents.index(agent)
                    climb = climb_steps(self.config.flight_levels, i)
                    if climb is not None and step < climb:
                        actions[agent] = UP  # the level's climb: the rule flies it, and nothing is learned
                        continue
                    others = [self.env.positions[self.agents.index(a)] for a in self.env.agents if a != agent]
                    teacher = teachers[agent]
                    if isinstance(teacher, GiveWay):
                        moves, waits = teacher.decide(self.env.positions[i], self.env.target_xy, others)
                    else:
                        moves, waits = teacher.actions(self.env.positions[i], self.env.target_xy), False
                    own = self._own_move(i, observations[agent], step, climb, last[agent])
                    self._store(i, observations[agent], sum(1 << m for m in moves) | (GIVE_WAY_FLAG if waits else 0),
                                last[agent])
                    if self.config.encounters and self.rng.random() < self.config.encounters:
                        self._store_encounter(agent, teacher, last[agent])
                    agree += own in moves
                    decisions += 1
                    actions[agent] = self._teachers_move(moves) if self.rng.random() < beta else own
                    if hasattr(teacher, "flown"):  # a teacher that holds a slide holds the one flown
                        teacher.flown(actions[agent])
                last.update(actions)
                observations, rewards, terms, truncs, infos = self.env.step(actions)
                step += 1
                self.env_steps += 1
                tally.add_step(rewards, terms, truncs, infos, step)
            successes += tally.success
            if self.board is not None:
                self.board.episode(self.env_steps, tally, self.agents)
        return {"success_rate": successes / self.config.episodes_per_iteration,
                "teacher_agreement": agree / max(decisions, 1)}

    def _teachers_move(self, moves: tuple[int, ...]) -> int:
        """The move flown where the teacher flies: its first, or with chance ``noise`` a random slide."""
        if self.config.noise and self.rng.random() < self.config.noise:
            return SLIDES[int(self.rng.integers(len(SLIDES)))]
        return moves[0]

    def _own_move(self, uav: int, frame: np.ndarray, step: int, climb: int | None, last: int | None = None) -> int:
        """The student's move as it flies: its greedy move (given its ``last`` move, where its network takes
        it), kept to its level where it has one."""
        network = self.learners[uav].online
        with torch.no_grad():
            q = network.q_values(torch.from_numpy(np.ascontiguousarray(frame)).unsqueeze(0),
                                 last_moves([last]) if network.last_move else None)
        return level_action(q, step, climb)

    def _store_encounter(self, agent: str, teacher: GiveWay, last: int | None = None) -> None:
        """Store the frame ``agent`` would see with another UAV moved to a random place ahead of its camera,
        labelled by the teacher as if that UAV were there (``encounters``)."""
        i = self.agents.index(agent)
        j = int(self.rng.choice([k for k in range(len(self.agents)) if k != i]))
        position = self.env.positions[i]
        ahead = self.rng.uniform(1.5, ENCOUNTER_REACH * self.config.give_way_m)
        side = self.rng.uniform(-0.95, 0.95) * teacher.tan_half * ahead
        shown = position + np.array([CAMERA_AHEAD_M + ahead, side, self.rng.uniform(-1.0, 1.0)])
        radius = float(self.world.uav_radius_m)
        size = self.env.city.size_m
        city = self.env.city
        if (not (radius < shown[0] < size[0] - radius and radius < shown[1] < size[1] - radius
                 and radius < shown[2] < float(self.world.ceiling_m) - radius)
                or bool(np.any(np.all((shown >= city.box_min - radius) & (shown <= city.box_max + radius), axis=1)))):
            return  # no UAV can be there
        frame = self.env.observe_as_if(agent, {j: shown})
        live = (self.agents.index(a) for a in self.env.agents if a != agent)
        in_view = [shown] + [self.env.positions[k] for k in live if k != j]  # j stands at ``shown`` now
        moves = teacher.actions(position, self.env.target_xy, in_view)
        self._store(i, frame, sum(1 << m for m in moves) | GIVE_WAY_FLAG, last)  # drawn as often as the waits

    def _teacher(self, start: np.ndarray, index: int) -> RouteTeacher | StreetTeacher | GiveWay:
        """The teacher of UAV number ``index`` for the episode now begun, from its take-off position."""
        return make_teacher(self.config.teacher, self.world, self.env.city, start,
                            close_in_deg=self.config.close_in_deg, turn_margin_m=self.config.turn_margin_m,
                            layer_steps=self.config.layer_steps or self.config.flight_levels, index=index,
                            give_way_m=self.config.give_way_m)

    def _store(self, uav: int, frame: np.ndarray, label: int, last: int | None = None) -> None:
        """Keep a frame with its label (a bit mask of the teacher's moves, and ``GIVE_WAY_FLAG`` where the
        teacher gave way) and, with ``last_move``, the UAV's ``last`` move (None: none)."""
        slot = self.next[uav]
        self.frames[uav].put(slot, pack_frames(frame))
        if self.config.last_move:
            label = int(label) | ((LAST_NONE if last is None else int(last)) + 1) << LAST_SHIFT
        self.labels[uav][slot] = int(label)
        self.count[uav] = max(self.count[uav], slot + 1)
        self.next[uav] = (slot + 1) % self.config.max_frames
        self.serial[uav] += 1

    # --- learning --------------------------------------------------------------------------------------

    def _learn(self) -> float:
        losses = []
        for i, learner in enumerate(self.learners):
            n = self.count[i]
            if not n:
                continue
            net, optimizer = learner.online, self.optimizers[i]
            frames, labels = self._taught_from(i)
            n = len(labels)
            waited = np.flatnonzero(labels & GIVE_WAY_FLAG)
            size = min(self.config.batch_size, n)
            extra = min(size - 1, max(1, round(GIVE_WAY_SHARE * size))) if len(waited) else 0
            for _ in range(self.config.updates_per_iteration):
                rows = self.rng.integers(n, size=size - extra)
                if extra:  # the rare frames where the teacher gave way, a fixed share of every batch
                    rows = np.concatenate([rows, waited[self.rng.integers(len(waited), size=extra)]])
                batch = learner.augmented(frames[rows])  # shifted as the run's train config says
                allowed = torch.from_numpy((labels[rows, None] >> MOVE_BITS) & 1).bool()
                loss = set_cross_entropy(net.q_values(batch, self._last_moves_taught(labels[rows])), allowed)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                losses.append(float(loss.item()))
            learner.target.load_state_dict(net.state_dict())
        return float(np.mean(losses[-50:])) if losses else float("nan")

    def _last_moves_taught(self, labels: np.ndarray) -> torch.Tensor | None:
        """A batch's last-move input: the moves its labels store, each given as none with chance
        ``last_move_dropout``; None for a frame-only network."""
        if not self.config.last_move:
            return None
        moves = stored_last_moves(labels)
        if self.config.last_move_dropout:
            moves[torch.from_numpy(self.rng.random(len(moves)) < self.config.last_move_dropout)] = LAST_NONE
        return moves

    def _taught_from(self, uav: int) -> tuple[Any, np.ndarray]:
        """What UAV ``uav``'s network learns from: stored frames (packed) to index with rows, and their labels. Its
        own; or with ``share_frames`` every UAV's, one after the other (the frames gathered row by row, never
        copied whole)."""
        if not self.config.share_frames:
            return PooledFrames([self.frames[uav]], [self.count[uav]]), self.labels[uav][: self.count[uav]]
        return (PooledFrames(self.frames, self.count),
                np.concatenate([lab[:c] for lab, c in zip(self.labels, self.count, strict=True)]))

    # --- run folder ------------------------------------------------------------------------------------

    def _save(self) -> None:
        """Write the run folder's config, learner checkpoints and record, and keep a snapshot of this step."""
        config = self.train_config.replace(steps=max(self.env_steps, 1))
        config.write_toml(self.run_dir / CONFIG_FILE)
        files = []
        for i, learner in enumerate(self.learners):
            learner.config = config
            path = self.run_dir / "checkpoints" / f"learner_{i}-{self.env_steps:010d}.pt"
            save_learner(learner, path, run_dir=self.run_dir, frames_dir=Path("replay") / f"learner_{i}", segments=[])
            files.append(path.relative_to(self.run_dir).as_posix())
        keep_snapshot(self.run_dir, self.env_steps, files)
        record = {"format": RUN_FORMAT, "version": RUN_VERSION, "step": self.env_steps, "algo": config.algo,
                  "policy": config.policy, "learners": files, "episode": self.episodes, "episode_actions": [],
                  "feed_crc": {}, "window": Window().to_dict(), "recent": [],
                  "distilled": {"teacher": TEACHERS[self.config.teacher].__name__,
                                "config": dataclasses.asdict(self.config)}}
        overwritten = self._save_frames()
        optimizers = f"checkpoints/distill-optimizers-{self.env_steps:010d}.pt"
        torch.save([opt.state_dict() for opt in self.optimizers], self.run_dir / optimizers)
        # One atomic write makes the iteration's state current; until it lands, the last one stays whole.
        record["distilled"]["state"] = {
            "iteration": self.iteration, "env_steps": self.env_steps, "episodes": self.episodes,
            "rng": self.rng.bit_generator.state, "serial": self.serial, "segments": self.segments,
            "optimizers": optimizers}
        atomic_write(self.run_dir / CHECKPOINT_FILE, lambda temp: temp.write_text(json.dumps(record)))
        keep = {*files, optimizers}
        for path in (self.run_dir / "checkpoints").glob("*.pt"):
            if path.relative_to(self.run_dir).as_posix() not in keep:
                path.unlink()
        for name in overwritten:
            (self.run_dir / name).unlink(missing_ok=True)

    def _save_frames(self) -> list[str]:
        """Write each UAV's frames stored since the last save to a new file; returns the files the ring has
        overwritten (deleted once the new state is written)."""
        folder = self.run_dir / FRAMES_DIR
        folder.mkdir(exist_ok=True)
        size = self.config.max_frames
        overwritten: list[str] = []
        for uav, segments in enumerate(self.segments):
            first = segments[-1][1] if segments else 0
            end = self.serial[uav]
            if end > first:
                slots = np.arange(first, end) % size
                stem = f"uav{uav}-{first:010d}-{end:010d}"
                names = [f"{FRAMES_DIR}/{stem}.frames.npy", f"{FRAMES_DIR}/{stem}.labels.npy"]
                np.save(self.run_dir / names[0], self.frames[uav][slots])
                np.save(self.run_dir / names[1], self.labels[uav][slots])
                segments.append([first, end, *names])
            oldest_kept = end - size
            for seg in [seg for seg in segments if seg[1] <= oldest_kept]:
                segments.remove(seg)
                overwritten.extend(seg[2:])
        return overwritten


def _check_fraction(name: str, value: Any) -> None:
    """A setting that is a chance or a share: a number (not a bool) in 0 .. 1."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} = {value!r} is out of range: 0 .. 1")


MOVE_BITS = np.arange(N_ACTIONS, dtype=np.uint8)
GIVE_WAY_FLAG = 1 << N_ACTIONS
LAST_SHIFT = 8
"""With ``last_move``, a label's bits from here hold the UAV's last move plus one (0: none known)."""


def stored_last_moves(labels: np.ndarray) -> torch.Tensor:
    """The last moves stored in labels (``LAST_SHIFT``), as a last-move network's ``last`` input: none where a
    frame was stored without one."""
    code = (labels.astype(np.int64) >> LAST_SHIFT) & 0xF
    return torch.from_numpy(np.where(code == 0, LAST_NONE, code - 1))
"""The label bit above the moves' that marks a frame where the teacher gave way (``GiveWay``)."""
ENCOUNTER_REACH = 1.75
"""An encounter frame shows the other UAV up to this many times ``give_way_m`` ahead: about as often beyond the
range (fly on) as within it (wait)."""
GIVE_WAY_SHARE = 1 / 16
"""Share of each batch drawn from the frames where the teacher gave way, while there are any."""


class PooledFrames:
    """Several UAVs' stored frames as one array to index with rows, the first UAV's rows first: rows
    ``0 .. counts[0] - 1`` are the first store's slots, the next ``counts[1]`` the second's, and so on."""

    def __init__(self, parts: list[Any], counts: list[int]) -> None:
        self.parts = parts
        self.starts = np.cumsum([0, *counts])

    def __len__(self) -> int:
        return int(self.starts[-1])

    def __getitem__(self, rows: np.ndarray) -> np.ndarray:
        rows = np.asarray(rows)
        if rows.size and (rows.min() < 0 or rows.max() >= len(self)):
            raise IndexError(f"rows outside 0..{len(self) - 1}")
        owner = np.searchsorted(self.starts, rows, side="right") - 1
        gathered = []
        for k, part in enumerate(self.parts):
            mine = np.flatnonzero(owner == k)
            if len(mine):
                gathered.append((mine, np.asarray(part[rows[mine] - self.starts[k]])))
        if not gathered:
            raise IndexError("no rows to gather")
        first = gathered[0][1]
        out = np.empty((len(rows), *first.shape[1:]), dtype=first.dtype)
        for mine, frames in gathered:
            out[mine] = frames
        return out


def set_cross_entropy(logits: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    """Mean of ``-log P(allowed set)`` under ``softmax(logits)``: a one-move set is the usual cross-entropy."""
    inside = torch.logsumexp(logits.masked_fill(~allowed, float("-inf")), dim=1)
    return (torch.logsumexp(logits, dim=1) - inside).mean()


def _link_or_copy(source: Path, target: Path) -> None:
    try:
        os.link(source, target)
    except OSError:  # another file system
        shutil.copyfile(source, target)


def _cell(value: Any) -> Any:
    return f"{value:.6g}" if isinstance(value, float) else value


def distill(config: DistillConfig, run_dir: Path, announce: Any = print) -> dict[str, Any]:
    """Distil the teacher into one pixel policy per UAV of ``config.scenario``; returns the last log row."""
    return Distiller(config, run_dir, announce).run()


def resume_distill(run_dir: Path, iterations: int | None = None, announce: Any = print) -> dict[str, Any]:
    """Run a distillation on from its last iteration (to ``iterations`` in all); the same as never stopping."""
    return Distiller.resume(run_dir, iterations, announce).run()
