"""Training configuration: one frozen dataclass, built from a preset, validated, read from and written to TOML.

Presets:

- ``paper``: the paper's Table 1 (batch 1024, one update per environment step).
- ``cpu``: what learns in reasonable time on a 2-core CPU. It keeps every Table 1 value except three:
  batch 32 instead of 1024 and one update every 4 environment steps instead of every step (a batch-1024
  update per step would cap training near one step per second on two cores), and Adam's epsilon
  0.01 / batch, the value the C51 authors used, because with small batches the default 1e-8 makes the
  first updates of the distributional head large and noisy. Table 1 gives no Adam epsilon, so ``paper``
  uses 0.01 / 1024 by the same rule.

Every schedule (epsilon, learning starts, updates, target copies) runs on environment steps, as in Table 1
and the known-to-learn CPU setting: each learner updates once every ``train_every`` environment steps,
whether its UAV is still flying or not (see training.learner). The shared learner (SP) counts each step
once, so it makes one update where IP's N learners make N.

Both presets use one torch thread per process. Agent processes share the machine's cores (three agents
and a world on two cores); with two threads each, torch's worker threads spin-wait for one another and an
update runs about ten times slower. Results depend on the thread count, so the in-process trainer uses
the same count as the agents, which keeps their actions identical.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

ALGOS = ("dqn", "duel", "c51-duel")
POLICIES = ("ip", "sp")
PRESETS = ("cpu", "paper")
AUGMENTS = ("none", "shift", "vshift")
UPDATE_PRIORITIES = ("normal", "low", "idle")
# What the learners store of each world reward, in both presets: (reward - step cost) x scale (see
# TrainConfig.reward_scale and TrainConfig.step_cost, and docs/results.md for what each did).
DEFAULT_REWARD_SCALE = 0.05
DEFAULT_STEP_COST = 1.0


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run: the task, the algorithm and its hyper-parameters."""

    algo: str = "c51-duel"
    """Learning algorithm: ``dqn``, ``duel`` (dueling heads) or ``c51-duel`` (C51 with dueling heads)."""
    policy: str = "ip"
    """``ip``: one independent learner per UAV; ``sp``: one shared learner acting for every UAV."""
    scenario: str = "s1"
    """World scenario the run trains on."""
    preset: str = "cpu"
    """Preset the hyper-parameters started from (``cpu`` or ``paper``), kept for the record."""
    seed: int = 0
    """Run seed: learner i is seeded with ``seed + i``; episode k of the world with a seed derived from it."""
    steps: int = 100_000
    """Environment steps to train for (one step moves every live UAV once)."""
    log_every: int = 5_000
    """Environment steps between rows of metrics.csv; a checkpoint is written at each row."""
    gamma: float = 0.995
    """Discount factor per step."""
    learning_rate: float = 1e-4
    """Adam learning rate."""
    adam_eps: float = 0.01 / 32
    """Adam epsilon (0.01 / batch_size in both presets)."""
    batch_size: int = 32
    """Transitions per gradient update."""
    buffer_size: int = 50_000
    """Replay capacity in frames per learner; each transition holds one frame."""
    n_step: int = 3
    """Steps summed in the return before bootstrapping (3 for C51 variants, 1 for dqn and duel)."""
    learning_starts: int = 2_000
    """Environment steps before the first update."""
    train_every: int = 4
    """Environment steps between two gradient updates of a learner."""
    target_update_every: int = 1_000
    """Environment steps between hard copies of the online network into the target network."""
    epsilon_start: float = 1.0
    """Exploration rate at the first transition."""
    epsilon_final: float = 0.01
    """Exploration rate once the decay is over."""
    epsilon_decay_steps: int = 50_000
    """Environment steps over which epsilon falls linearly from start to final."""
    num_atoms: int = 51
    """Atoms of the C51 value distribution (ignored by dqn and duel)."""
    v_min: float = -10.0
    """Lowest value of the C51 support."""
    v_max: float = 10.0
    """Highest value of the C51 support."""
    reward_scale: float = 1.0
    """Factor the learner applies to each world reward before storing it (the world's rewards, and the
    metrics, stay as they are). The paper's rewards (+-20 at the end, up to 4 per step on the way) give
    returns near 190 on a 180 m route, far outside the C51 support [-10, 10]: every return is clipped to
    the top atom and the actions' values become equal. 0.05 maps arrival to +1 and a route's return into
    the support; ``make_config`` uses it for every algorithm (a departure from the paper, stated in
    docs/results.md with the step cost below)."""
    step_cost: float = 0.0
    """Subtracted from every world reward before scaling, in the world's units (a departure from the paper
    when not 0; the world's rewards and the metrics stay the paper's). The paper's reward pays nothing for
    time: hovering costs only discounting, a Q lead of (1 - gamma) x Q over the best move, about 0.005 near
    the target, which the learners do not resolve (their UAVs stall and hover until the time limit).
    ``make_config`` uses 1.0 for every algorithm: a hover then costs 0.05 after scaling."""
    torch_threads: int = 1
    """Threads torch uses; fixed so that the same seed gives bit-identical runs (results depend on it)."""
    augment: str = "none"
    """Image augmentation of the frames each update learns from: ``none``, or ``shift`` (DrQ's random shift:
    each frame padded by ``augment_pad`` pixels, edges repeated, and cropped back to 84x84 at a random offset,
    drawn apart for a frame and its successor), or ``vshift`` (the same shift, up and down only: a thing's
    bearing, its column in the frame, stays where it is). Acting always sees the frame as it is."""
    augment_pad: int = 4
    """Largest shift, in pixels, of ``augment = "shift"`` or ``"vshift"``."""
    update_lag: int = 0
    """Pipelined learning when >= 1: each learner's gradient updates run on its own thread while the world
    steps and the other UAVs act, and the weights an update leaves take effect ``update_lag`` steps later
    than they would inline (the update due after the action of step t acts from step t + 1 + update_lag on).
    The lag counts world steps, not time, so a run stays deterministic whatever the timing. 0: every update
    runs inline before the next action (the paper's schedule)."""
    update_priority: str = "normal"
    """The scheduling priority of a pipelined learner's update thread (``update_lag`` >= 1; Linux only, elsewhere
    ignored): ``normal`` (the process's), ``low`` (nice 10 above the process's, at most 19: it yields the core
    to the threads that step the world and act, but not to a background job at nice 15) or ``idle``
    (SCHED_IDLE: it runs only where a core would otherwise idle; a background job at any nice comes first).
    The lag fixes which weights act at which step, so the priority changes the speed, never the run."""
    update_stagger: bool = False
    """Learner i of an IP run (UAV i) updates at the environment steps t where (t + i) is a multiple of
    ``train_every``, instead of every learner at the same steps, so that the learners' updates spread over
    the steps between two of them. It changes which steps update, hence the run (the in-process trainer and
    ``swarm launch --mode train`` alike); off: every learner at the multiples of ``train_every``. A shared
    learner (SP) is learner 0."""
    init_from: str = ""
    """Where every learner's networks start (a fine-tuning run): a run folder (its latest checkpoint), a run's
    snapshot folder (``RUN/snapshots/<step>``) or a policy folder of single networks (``swarm export --all``),
    with as many networks as this run has learners, of the same algorithm and camera; learner i takes network
    i, online and target alike. Empty: random weights. A path is read once, when the run begins: the
    checkpoints hold everything after."""
    prior_weight: float = 0.0
    """With ``init_from``: weight of a large-margin loss that keeps each learner's greedy move where its starting
    network's was (DQfD's supervised loss, with the starting network, frozen, as the demonstrator: for each
    replayed frame, max_a [Q(s, a) + margin (a != a_E)] - Q(s, a_E), a_E the prior's greedy move), added to the
    TD loss; it falls linearly to 0 over ``prior_decay_steps``. 0: plain TD."""
    prior_margin: float = 0.8
    """The margin of ``prior_weight``'s loss, in Q's units (the C51 support's)."""
    prior_decay_steps: int = 0
    """Environment steps over which ``prior_weight`` falls to 0 (0: it stays as it is)."""
    guide_steps: int = 0
    """With ``init_from``: jump-start RL. The first ``guide_steps`` steps of every episode are flown by the
    starting network's greedy move (frozen), the learner's own epsilon-greedy moves the rest; the guided span
    falls linearly to 0 over ``guide_decay_steps``. Every transition is learnt from. 0: the learner flies all."""
    guide_decay_steps: int = 1
    """Environment steps over which the guided span of ``guide_steps`` falls to 0."""
    refit_steps: int = 0
    """With ``init_from``: for this many environment steps the TD target's next move is the starting network's
    greedy move rather than the target network's, so the values are first fitted to the returns of the policy
    the run starts from (a distilled network's scores are logits, not returns); then plain TD. 0: none."""

    last_move_input: bool = False
    """The network also takes its UAV's move of the previous step (``training.networks.QNetwork``'s
    ``last_move``), as well as the frame; every flier of it says that move (none at an episode's first step)."""

    def __post_init__(self) -> None:
        _check_choice("algo", self.algo, ALGOS)
        _check_choice("policy", self.policy, POLICIES)
        _check_choice("preset", self.preset, PRESETS)
        _check_choice("augment", self.augment, AUGMENTS)
        _check_choice("update_priority", self.update_priority, UPDATE_PRIORITIES)
        if not isinstance(self.last_move_input, bool):
            raise ValueError(f"last_move_input = {self.last_move_input!r} is not allowed: true or false")
        if not isinstance(self.update_stagger, bool):
            raise ValueError(f"update_stagger = {self.update_stagger!r} is not allowed: true or false")
        if not isinstance(self.scenario, str) or not self.scenario:
            raise ValueError(f"scenario = {self.scenario!r} is not allowed: give a scenario name")
        for name, low, high in _INT_RANGES:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise ValueError(f"{name} = {value!r} is out of range: allowed integers {low}..{high}")
        for name, low, high, low_open in _FLOAT_RANGES:
            value = getattr(self, name)
            ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
            ok = ok and (low < value if low_open else low <= value) and value <= high
            if not ok:
                bracket = "(" if low_open else "["
                raise ValueError(f"{name} = {value!r} is out of range: allowed {bracket}{low}, {high}]")
        if self.v_min >= self.v_max:
            raise ValueError(f"v_min = {self.v_min} must be below v_max = {self.v_max}")
        if self.epsilon_final > self.epsilon_start:
            raise ValueError(
                f"epsilon_final = {self.epsilon_final} must not exceed epsilon_start = {self.epsilon_start}"
            )
        if not isinstance(self.init_from, str):
            raise ValueError(f"init_from = {self.init_from!r} is not allowed: give a folder's path, or nothing")
        uses_prior = [name for name in ("prior_weight", "guide_steps", "refit_steps") if getattr(self, name)]
        if uses_prior and not self.init_from:
            raise ValueError(f"{uses_prior[0]} = {getattr(self, uses_prior[0])!r} needs init_from: it follows the "
                             "network a run starts from")
        if self.batch_size > self.buffer_size:
            raise ValueError(f"batch_size = {self.batch_size} must not exceed buffer_size = {self.buffer_size}")

    @property
    def distributional(self) -> bool:
        """Whether the algorithm learns a value distribution (C51) rather than one value per action."""
        return self.algo == "c51-duel"

    def replace(self, **changes: Any) -> TrainConfig:
        """A copy with some fields changed, validated again."""
        unknown = sorted(set(changes) - {f.name for f in fields(self)})
        if unknown:
            raise KeyError(f"unknown config field(s): {', '.join(unknown)}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_toml(self) -> str:
        """The config as a TOML document, one ``key = value`` line per field, each under its docstring."""
        docs = field_docs()
        lines = ["# Training run configuration (training.config.TrainConfig)."]
        for f in fields(self):
            lines.append(f"# {docs[f.name]}")
            lines.append(f"{f.name} = {_toml_value(getattr(self, f.name))}")
        return "\n".join(lines) + "\n"

    def write_toml(self, path: Path) -> None:
        path.write_text(self.to_toml())

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> TrainConfig:
        unknown = sorted(set(values) - {f.name for f in fields(cls)})
        if unknown:
            raise KeyError(f"unknown config field(s): {', '.join(unknown)}")
        return cls(**values)

    @classmethod
    def from_toml(cls, path: Path) -> TrainConfig:
        """Read a run folder's own record (config.toml, written whole by the trainer); a missing field is one
        the record predates and keeps the class default, an unknown one is an error. A config file a person
        writes, which may set only some fields, is read with ``load_config`` (the presets' defaults)."""
        values = read_toml_values(path)
        try:
            return cls.from_dict(values)
        except (KeyError, ValueError) as exc:
            raise ValueError(f"{path}: {exc}") from exc


_INT_RANGES = (
    ("seed", 0, 2**31 - 1),
    ("steps", 1, 10**9),
    ("log_every", 1, 10**9),
    ("batch_size", 1, 1 << 20),
    ("buffer_size", 16, 10**7),
    ("n_step", 1, 100),
    ("learning_starts", 0, 10**9),
    ("train_every", 1, 10**6),
    ("target_update_every", 1, 10**9),
    ("epsilon_decay_steps", 1, 10**9),
    ("num_atoms", 2, 1001),
    ("torch_threads", 1, 256),
    ("augment_pad", 0, 16),
    ("update_lag", 0, 1000),
    ("prior_decay_steps", 0, 10**9),
    ("guide_steps", 0, 10**6),
    ("guide_decay_steps", 1, 10**9),
    ("refit_steps", 0, 10**9),
)

# (field, low, high, low bound excluded)
_FLOAT_RANGES = (
    ("gamma", 0.0, 1.0, False),
    ("learning_rate", 0.0, 1.0, True),
    ("adam_eps", 0.0, 1.0, True),
    ("epsilon_start", 0.0, 1.0, False),
    ("epsilon_final", 0.0, 1.0, False),
    ("v_min", -1e6, 1e6, False),
    ("v_max", -1e6, 1e6, False),
    ("reward_scale", 0.0, 1e6, True),
    ("step_cost", 0.0, 1e6, False),
    ("prior_weight", 0.0, 1e6, False),
    ("prior_margin", 0.0, 1e6, False),
)


def make_config(algo: str = "c51-duel", preset: str = "cpu", **overrides: Any) -> TrainConfig:
    """The config of ``preset`` for ``algo`` (n-step 3 for C51, 1 otherwise), with ``overrides`` applied."""
    _check_choice("algo", algo, ALGOS)
    _check_choice("preset", preset, PRESETS)
    values: dict[str, Any] = {
        "algo": algo,
        "preset": preset,
        "n_step": 3 if algo == "c51-duel" else 1,
        "reward_scale": DEFAULT_REWARD_SCALE,
        "step_cost": DEFAULT_STEP_COST,
    }
    if preset == "paper":
        values.update(batch_size=1024, train_every=1, adam_eps=0.01 / 1024)
    else:
        values.update(batch_size=32, train_every=4, adam_eps=0.01 / 32)
    values.update(overrides)
    return TrainConfig.from_dict(values)


def load_config(path: Path, **overrides: Any) -> TrainConfig:
    """The learner config of a TOML file, as every reader of one takes it (`swarm train --config`, `swarm agent
    --train-config`, the launcher's train.toml): ``make_config`` of the file's ``algo`` and ``preset``
    (c51-duel and cpu when it names none), with the fields the file sets, then ``overrides``, applied over it.
    A file that sets every field (what ``write_toml`` writes) reads back as written."""
    values = read_toml_values(path) | overrides
    algo, preset = values.pop("algo", "c51-duel"), values.pop("preset", "cpu")
    try:
        return make_config(algo, preset, **values)
    except (KeyError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from exc


def read_toml_values(path: Path) -> dict[str, Any]:
    """The fields a TOML config file sets (names checked, values not yet)."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"config file {path} does not exist")
    try:
        with open(path, "rb") as handle:
            values = tomllib.load(handle)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from exc
    unknown = sorted(set(values) - {f.name for f in fields(TrainConfig)})
    if unknown:
        raise ValueError(f"{path}: unknown config field(s): {', '.join(unknown)}")
    return values


def field_docs() -> dict[str, str]:
    """Each field's docstring (the string literal under it in the class body), by field name."""
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(TrainConfig))
    body = tree.body[0].body
    docs = {}
    for node, following in zip(body, body[1:], strict=False):
        if isinstance(node, ast.AnnAssign) and isinstance(following, ast.Expr):
            docs[node.target.id] = " ".join(following.value.value.split())
    return docs


def _check_choice(name: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{name} = {value!r} is not known: allowed {', '.join(allowed)}")


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    # JSON string escapes are a subset of TOML basic-string escapes.
    return json.dumps(value)
