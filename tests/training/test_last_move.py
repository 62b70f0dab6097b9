"""Networks that also take their UAV's last move: a frame-only start is kept exactly, the input is learnt where a
frame cannot tell, `swarm distill --last-move` stores the move flown before every frame, and every flier gives it
(swarm eval, the exported file and the onboard loader, a fly-mode agent, a launch over Zenoh)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from agents import levels as onboard
from agents.agent import AgentConfig, Policy, load_greedy_policy
from deploy.export import export_policy, read_policy_info
from swarm.cli import main
from swarm.fabric.actions import ACTION_NAMES, N_ACTIONS
from swarm.launcher import LaunchConfig, Launcher
from training.checkpoint import load_learner, save_learner
from training.config import make_config
from training.distill import DistillConfig, Distiller, set_cross_entropy, stored_last_moves
from training.evaluate import greedy_action, load_policies, run_episodes
from training.finetune import init_networks, start_learners
from training.learner import Learner
from training.networks import LAST_NONE, QNetwork, last_moves, load_weights
from training.replay import ReplayBuffer
from training.trainer import read_run
from world import make_env

RNG_FRAMES = np.random.default_rng(5).integers(0, 256, size=(16, 84, 84, 3), dtype=np.uint8)


def frames_tensor(frames: np.ndarray = RNG_FRAMES) -> torch.Tensor:
    return torch.from_numpy(frames)


def test_a_last_move_network_started_from_a_frame_only_one_scores_every_frame_as_it_does():
    for algo in ("c51-duel", "dqn"):
        frame_only = QNetwork(algo, generator=torch.Generator().manual_seed(1))
        network = QNetwork(algo, last_move=True)
        load_weights(network, frame_only.state_dict())
        assert torch.count_nonzero(network.last_move_weight) == 0
        with torch.no_grad():
            expected = frame_only.q_values(frames_tensor())
            for move in range(N_ACTIONS + 1):
                last = torch.full((len(RNG_FRAMES),), move, dtype=torch.int64)
                assert torch.equal(network.q_values(frames_tensor(), last), expected)
    # A frame-only network ignores the moves; a last-move one needs them, each in range.
    assert torch.equal(frame_only.q_values(frames_tensor(), last), frame_only.q_values(frames_tensor()))
    with pytest.raises(ValueError, match="give `last`"):
        network.q_values(frames_tensor())
    with pytest.raises(ValueError, match="outside 0..7"):
        network.q_values(frames_tensor()[:1], torch.tensor([8]))
    # Any other weight missing is still an error.
    state = frame_only.state_dict()
    del state["head_bias"]
    with pytest.raises(RuntimeError, match="head_bias"):
        load_weights(QNetwork("dqn", last_move=True), state)


def test_the_last_move_is_learnt_where_the_frame_cannot_tell():
    """Every frame is seen after either slide, and the label is to hold the slide flown: from the frame alone no
    network does better than a coin; given the last move, the network learns it."""
    left, right = ACTION_NAMES.index("left"), ACTION_NAMES.index("right")
    frames = frames_tensor(np.repeat(RNG_FRAMES[:8], 2, axis=0))
    last = torch.tensor([left, right] * 8, dtype=torch.int64)
    allowed = torch.zeros(16, N_ACTIONS, dtype=torch.bool)
    allowed[torch.arange(16), last] = True

    def agreement(last_move: bool) -> float:
        torch.manual_seed(0)
        network = QNetwork("c51-duel", last_move=last_move, generator=torch.Generator().manual_seed(2))
        optimizer = torch.optim.Adam(network.parameters(), lr=1e-3)
        given = last if last_move else None
        for _ in range(150):
            loss = set_cross_entropy(network.q_values(frames, given), allowed)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        with torch.no_grad():
            chosen = network.q_values(frames, given).argmax(dim=1)
        return float((chosen == last).float().mean())

    assert agreement(last_move=False) <= 0.5
    assert agreement(last_move=True) == 1.0


def counting_learner(seed: int = 0) -> Learner:
    """A last-move DQN learner whose greedy move is the move after its last one (``up`` after none): its moves
    show whether each flier gives it its last move. It never explores."""
    config = make_config("dqn", "cpu", scenario="tiny", buffer_size=64, batch_size=8, learning_starts=10,
                         last_move_input=True, epsilon_start=0.0, epsilon_final=0.0)
    learner = Learner(config, seed=seed)
    network = learner.online
    with torch.no_grad():
        for parameter in network.parameters():
            parameter.zero_()
        network.last_move_weight[torch.arange(N_ACTIONS + 1), torch.arange(N_ACTIONS + 1)] = 3.0
        network.torso.fc2_weight.copy_(torch.eye(network.torso.fc2_weight.shape[0]))
        for action in range(N_ACTIONS):
            network.head_weight[action, (action - 1) % N_ACTIONS] = 1.0
        network.head_weight[0, LAST_NONE] = 1.0
    return learner


def counted(moves: list[int]) -> bool:
    return moves[0] == 0 and all(b == (a + 1) % N_ACTIONS for a, b in zip(moves, moves[1:], strict=False))


def test_every_flier_gives_a_last_move_policy_its_last_move(tmp_path):
    learner = counting_learner()
    network = learner.online
    frame = RNG_FRAMES[0]
    assert [greedy_action(network, frame, last=last) for last in (None, 0, 3, 6)] == [0, 1, 4, 0]

    # A training stream acts on the move the replay keeps before the frame (the world's applied one).
    stream = learner.streams[0]
    moves = [stream.step(frame, 0.0, False, False, True, 0)]
    moves += [stream.step(frame, 0.0, False, False, False, k) for k in range(1, 4)]
    moves += [stream.step(frame, 0.0, False, False, False, 4, applied=6)]
    assert moves == [0, 1, 2, 3, 0]

    # swarm eval's episodes.
    env = make_env("tiny", max_steps=12)
    flown: list[int] = []

    def actor(frame, last=None):
        move = greedy_action(network, frame, last=last)
        flown.append(move)
        return move

    run_episodes(env, {"uav_0": actor}, episodes=1, seed=3, with_last=True)
    env.close()
    assert len(flown) >= 3 and counted(flown)

    # The checkpoint and its exported file, as an agent process loads them: the same moves, its inputs said.
    checkpoint = tmp_path / "policies" / "uav0.pt"
    checkpoint.parent.mkdir()
    save_learner(learner, checkpoint, run_dir=checkpoint.parent, frames_dir=Path("replay"), segments=[])
    exported = tmp_path / "exported.pt"
    export_policy(checkpoint, exported, uav=0, action_names=ACTION_NAMES)
    assert read_policy_info(exported)["inputs"] == ["frame", "last_move"]
    for path in (checkpoint, exported):
        act = load_greedy_policy(path)
        assert [act(frame, step=k, last=last) for k, last in enumerate((None, 0, 3, 6))] == [0, 1, 4, 0]
    scripted = torch.jit.load(str(exported))
    with torch.no_grad():
        for move in (LAST_NONE, 2):
            assert torch.equal(scripted.q_values_after(frames_tensor()[:4], torch.full((4,), move)),
                               network.q_values(frames_tensor()[:4], torch.full((4,), move)))
    with pytest.raises(Exception, match="q_values_after"):
        scripted(frames_tensor()[0])

    # A fly-mode agent: the move the world says it applied, none at an episode's first step.
    policy = Policy(AgentConfig(mode="fly", uav=0, policy=exported))
    chosen = [policy.act(0, frame, 0.0, False, False, step == 0, step, key=(1, 0, step),
                         applied=None if step == 0 else applied)
              for step, applied in enumerate((None, 5, 5, 1))]
    assert chosen == [0, 6, 6, 2]
    # Poses from telemetry (the world applies none): the move the agent sent.
    chosen = [policy.act(0, frame, 0.0, False, False, step == 0, step, key=(1, 1, step)) for step in range(4)]
    assert chosen == [0, 1, 2, 3]

    # Over Zenoh: a world and an agent process, the world's trace of every step's action.
    trace = tmp_path / "trace.jsonl"
    launch = LaunchConfig(scenario="tiny", agents=1, mode="fly", policy_dir=checkpoint.parent, episodes=2,
                          run="lastmove", out=tmp_path / "launch", trace=trace, restart_agents=False)
    Launcher(launch, say=lambda line: None, progress=False).run()
    steps = [json.loads(line) for line in trace.read_text().splitlines()]
    episodes = sorted({s["episode"] for s in steps})
    assert len(episodes) == 2
    for episode in episodes:
        moves = [ACTION_NAMES.index(s["actions"]["uav_0"]) if isinstance(s["actions"]["uav_0"], str)
                 else s["actions"]["uav_0"] for s in steps if s["episode"] == episode]
        assert len(moves) >= 2 and counted(moves), moves


def test_distill_with_last_move_stores_the_move_flown_before_each_frame(tmp_path):
    config = DistillConfig(scenario="tiny-wall", teacher="route", iterations=1, episodes_per_iteration=3,
                           updates_per_iteration=5, beta=0.5, max_steps=20, last_move=True, augment="none")
    distiller = Distiller(config, tmp_path / "run", announce=lambda line: None)
    flown: list[list[int | None]] = []
    step = distiller.env.step

    def recording_step(actions):
        if distiller.env.step_count == 0:
            flown.append([None])
        flown[-1].append(int(actions["uav_0"]))
        return step(actions)

    distiller.env.step = recording_step
    distiller.run()
    expected = [last for episode in flown for last in episode[:-1]]  # the move before each stored frame
    stored = stored_last_moves(distiller.labels[0][: distiller.count[0]])
    assert stored.tolist() == [LAST_NONE if last is None else last for last in expected]
    assert stored.tolist().count(LAST_NONE) == len(flown) == 3
    # The moves stored do not touch the labels' move bits, and resume reads them back.
    assert main(["distill", "--resume", str(tmp_path / "run"), "--iterations", "2"]) == 0
    resumed = Distiller.resume(tmp_path / "run", 3, announce=lambda line: None)
    assert torch.equal(stored_last_moves(resumed.labels[0][: len(expected)]), stored)
    assert resumed.learners[0].online.last_move


def test_the_replay_keeps_the_move_made_before_every_frame_as_the_world_applied_it():
    replay = ReplayBuffer(16, gamma=0.9, n_step=2, frame_shape=(2, 2, 1))
    frame = np.zeros((2, 2, 1), np.uint8)
    replay.begin_episode(0)
    assert replay.before(0) == LAST_NONE
    replay.add(0, frame, 3)
    assert replay.before(0) == 3
    replay.record_outcome(0, 1.0, False, False, applied=6)  # the world hovered it: the move made was 6
    assert replay.before(0) == 6
    replay.add(0, frame, 2)
    replay.record_outcome(0, 1.0, False, True)
    replay.add_final_frame(0, frame)
    replay.begin_episode(0)
    replay.add(0, frame, 4)
    assert replay.befores[:4].tolist() == [LAST_NONE, 6, 2, LAST_NONE]
    batch = replay.sample(16, np.random.default_rng(0))
    # The whole transitions are slots 0 and 1, both bootstrapping from the final frame, seen after move 2.
    pairs = set(zip(batch.lasts.tolist(), batch.next_lasts.tolist(), strict=True))
    assert pairs == {(LAST_NONE, 2), (6, 2)}


@pytest.fixture(scope="module")
def last_move_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("last-move") / "run"
    config = DistillConfig(scenario="tiny-wall", teacher="route", iterations=1, episodes_per_iteration=2,
                           updates_per_iteration=30, last_move=True, augment="none")
    Distiller(config, folder, announce=lambda line: None).run()
    return folder


def test_swarm_train_fine_tunes_a_last_move_network_from_the_replay(last_move_run, tmp_path):
    # --init-from a last-move source: the run takes the input too, and starts from exactly its networks.
    small = tmp_path / "small.toml"
    small.write_text("learning_starts = 20\ntrain_every = 2\nbatch_size = 8\nbuffer_size = 500\n")
    assert main(["train", "--init-from", str(last_move_run), "--steps", "60", "--epsilon-start", "0.3",
                 "--config", str(small), "--out", str(tmp_path / "ft"), "--no-progress", "--log-every", "30",
                 "--prior-weight", "0.5", "--refit-steps", "30", "--guide-steps", "3"]) == 0
    config, record = read_run(tmp_path / "ft")
    assert config.last_move_input
    source = load_policies(last_move_run)[0][0]
    trainer_start = Learner(config, config.seed)
    start_learners([trainer_start], config, 0)
    frame = make_env("tiny-wall").reset(seed=0)[0]["uav_0"]
    for last in (None, 2, 5):
        code = LAST_NONE if last is None else last
        assert trainer_start.greedy_action(frame, last=code) == greedy_action(source, frame, last=last)
    # What it learnt from: every stored frame's move before it is its chain's previous action.
    learner = Learner(config, config.seed)
    load_learner(learner, tmp_path / "ft" / record["learners"][0], tmp_path / "ft")
    replay = learner.replay
    for slot in range(len(replay)):
        following = replay.next_serials[slot]
        if following >= 0:
            assert replay.befores[following % replay.capacity] == replay.actions[slot]
    assert learner.updates > 0


def test_a_last_move_source_is_refused_where_it_cannot_fly_in_one_line(last_move_run, tmp_path, capsys):
    # A run told it takes none, from networks that take one.
    start = make_config("c51-duel", "cpu", scenario="tiny-wall", init_from=str(last_move_run))
    with pytest.raises(ValueError, match="give --last-move") as refused:
        init_networks(start, 1)
    assert "\n" not in str(refused.value)
    # A frame-only distillation does not start from it.
    frame_only = DistillConfig(scenario="tiny-wall", teacher="route", iterations=1, episodes_per_iteration=1,
                               updates_per_iteration=2, augment="none", init_from=str(last_move_run))
    with pytest.raises(ValueError, match="give --last-move"):
        Distiller(frame_only, tmp_path / "frame-only", announce=lambda line: None)
    # An ensemble member whose file cannot be given a move, beside members that take one.
    old = tmp_path / "old"
    old.mkdir()
    frame_only = torch.jit.script(FrameOnlyFile())
    torch.jit.save(frame_only, str(old / "uav0.pt"), _extra_files={"policy.json": json.dumps(
        {"format": "uav-swarm-policy", "inputs": ["frame"]})})
    (old / "manifest.json").write_text(json.dumps({"algo": "c51-duel", "policy": "ip", "scenario": "tiny-wall",
                                                   "steps": 1, "run": "old", "policies": ["uav0.pt"]}))
    assert main(["export", str(last_move_run), str(old), "--all", str(tmp_path / "ens")]) != 0
    err = capsys.readouterr().err.strip()
    assert "predate policies that take a last move" in err and "\n" not in err


class FrameOnlyFile(torch.nn.Module):
    """A policy file as written before policies took a last move: q_values, no q_values_after."""

    def __init__(self) -> None:
        super().__init__()
        self.num_actions = N_ACTIONS

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.q_values(frames).argmax(dim=-1)

    @torch.jit.export
    def q_values(self, frames: torch.Tensor) -> torch.Tensor:
        return torch.zeros(self.num_actions)


def test_an_ensemble_of_last_move_members_flies_the_mean_of_their_probabilities_after_the_move(
        last_move_run, tmp_path):
    # A second last-move student (another seed) and a frame-only one, of the same scenario.
    other = tmp_path / "other"
    Distiller(DistillConfig(scenario="tiny-wall", teacher="route", iterations=1, episodes_per_iteration=2,
                            updates_per_iteration=30, last_move=True, augment="none", seed=1), other,
              announce=lambda line: None).run()
    frame_only = tmp_path / "frame-only"
    Distiller(DistillConfig(scenario="tiny-wall", teacher="route", iterations=1, episodes_per_iteration=2,
                            updates_per_iteration=30, augment="none", seed=2), frame_only,
              announce=lambda line: None).run()
    members = [load_policies(run)[0][0] for run in (last_move_run, other, frame_only)]
    assert [m.last_move for m in members] == [True, True, False]
    out = tmp_path / "ensemble"
    assert main(["export", str(last_move_run), str(other), str(frame_only), "--all", str(out)]) == 0
    assert read_policy_info(out / "uav0.pt")["inputs"] == ["frame", "last_move"]
    scripted = torch.jit.load(str(out / "uav0.pt"))
    batch = frames_tensor()[:6]
    with torch.no_grad():
        for move in (LAST_NONE, 1, 4):
            last = torch.full((len(batch),), move)
            mean = sum(torch.softmax(m.q_values(batch, last if m.last_move else None), dim=-1) for m in members) / 3
            assert torch.allclose(scripted.q_values_after(batch, last), mean.log(), atol=1e-6)
        # The move changes the ensemble's scores (its last-move members read it).
        assert not torch.allclose(scripted.q_values_after(batch, torch.full((6,), 0)),
                                  scripted.q_values_after(batch, torch.full((6,), 5)))
    with pytest.raises(Exception, match="q_values_after"):
        scripted.q_values(batch)
    # The onboard loader gives it the move: the argmax of those scores, none at the first step.
    act = load_greedy_policy(out / "uav0.pt")
    frame = RNG_FRAMES[0]
    for step, last in enumerate((None, 0, 3, 6)):
        code = LAST_NONE if last is None else last
        mean = sum(torch.softmax(m.q_values(torch.from_numpy(frame)[None], torch.tensor([code]) if m.last_move
                                            else None), dim=-1) for m in members)
        assert act(frame, step=step, last=last) == int(mean.argmax())
    # swarm eval flies the folder, every UAV given its own last move.
    assert main(["eval", str(out), "--episodes", "2", "--max-steps", "40", "--json"]) == 0


def test_a_policy_file_names_its_inputs_and_an_unknown_one_is_refused_in_one_line():
    from training.levels import policy_takes_last_move

    assert onboard.policy_takes_last_move({}, "old.pt") is False
    assert onboard.policy_takes_last_move({"inputs": ["frame"]}, "a.pt") is False
    assert onboard.policy_takes_last_move({"inputs": ["frame", "last_move"]}, "b.pt") is True
    for info, message in (({"inputs": ["frame", "depth"]}, "needs the input 'depth'"),
                          ({"inputs": "frame"}, "is not a list"), ({"inputs": ["last_move"]}, "holds 'frame'")):
        with pytest.raises(ValueError, match=message) as refused:
            onboard.policy_takes_last_move(info, "c.pt")
        assert "\n" not in str(refused.value)
    # The onboard reader and the training copy read every file alike.
    cases = [{}, {"inputs": ["frame"]}, {"inputs": ["frame", "last_move"]}, {"inputs": ["frame", "depth"]},
             {"inputs": "frame"}, {"inputs": []}, "not a dict"]
    for info in cases:
        outcomes = []
        for read in (policy_takes_last_move, onboard.policy_takes_last_move):
            try:
                outcomes.append(read(info, "policy.pt"))
            except ValueError as exc:
                outcomes.append(str(exc))
        assert outcomes[0] == outcomes[1], info
    assert last_moves([None, 2]).tolist() == [LAST_NONE, 2]


def test_last_move_dropout_gives_the_move_as_none_with_its_chance(tmp_path):
    from training.distill import LAST_SHIFT

    labels = np.full(4000, (2 + 1) << LAST_SHIFT | 1, dtype=np.uint16)  # move 0 labelled, move 2 made before
    for dropout, low, high in ((0.0, 0, 0), (0.5, 0.45, 0.55), (1.0, 1, 1)):
        config = DistillConfig(scenario="tiny-wall", teacher="route", last_move=True, last_move_dropout=dropout)
        moves = Distiller(config, tmp_path / f"d{dropout}", announce=lambda line: None)._last_moves_taught(labels)
        dropped = float((moves == LAST_NONE).float().mean())
        assert low <= dropped <= high and set(moves.tolist()) <= {2, LAST_NONE}
    with pytest.raises(ValueError, match="needs last_move"):
        DistillConfig(scenario="tiny-wall", teacher="route", last_move_dropout=0.5)
    with pytest.raises(ValueError, match="out of range"):
        DistillConfig(scenario="tiny-wall", teacher="route", last_move=True, last_move_dropout=1.5)
