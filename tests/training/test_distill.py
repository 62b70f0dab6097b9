"""Distillation: a privileged route teacher and the pixel policies taught from it (DAgger)."""

from __future__ import annotations

import functools
import json
import tomllib

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from swarm.cli import main
from training.distill import DistillConfig, set_cross_entropy
from training.evaluate import greedy_action, load_policies, run_episodes
from training.metrics import EpisodeTally
from training.teacher import RouteTeacher
from world import episode_seed, make_env
from world.motion import first_static_contact

EPISODES = 40


def fly_teacher(scenario: str, episodes: int, **overrides) -> tuple[float, list]:
    env = make_env(scenario, **overrides)
    moves = []
    successes = 0
    try:
        for k in range(episodes):
            env.reset(seed=episode_seed(11, k))
            teachers = {a: RouteTeacher(env.config, env.city, env.positions[i])
                        for i, a in enumerate(env.possible_agents)}
            tally, step = EpisodeTally(), 0
            while env.agents:
                actions = {a: teachers[a].action(env.positions[int(a[4:])], env.target_xy) for a in env.agents}
                moves.extend((env.positions[int(a[4:])].copy(), act, env.city) for a, act in actions.items())
                _, rewards, terms, truncs, infos = env.step(actions)
                step += 1
                tally.add_step(rewards, terms, truncs, infos, step)
            successes += tally.success
    finally:
        env.close()
    return successes / episodes, moves


def test_the_teacher_finds_the_opening_of_every_wall():
    success, _ = fly_teacher("tiny-wall", EPISODES, city_seeds="0-999")
    assert success >= 0.95


def test_the_teacher_never_plans_a_move_into_a_building():
    _, moves = fly_teacher("s1-wide", 3, city_seeds="0-999", max_steps=120)
    env = make_env("s1")
    deltas = {2: (4.0, 0, 0), 3: (-4.0, 0, 0), 4: (0, 4.0, 0), 5: (0, -4.0, 0), 0: (0, 0, 1.6), 6: (0, 0, 0)}
    assert len(moves) > 100
    for position, action, city in moves:
        contact = first_static_contact(position, np.array(deltas[action]), city, env.config.uav_radius_m)
        assert contact is None or contact.what != "building", (position, action)
    env.close()


def test_every_move_the_teacher_offers_starts_a_shortest_route():
    env = make_env("s1-wide", city_seeds="0-999", max_steps=60)
    try:
        env.reset(seed=episode_seed(5, 0))
        teacher = RouteTeacher(env.config, env.city, env.positions[0])
        dist = teacher.distances(env.target_xy)
        step = {2: (1, 0), 3: (-1, 0), 4: (0, 1), 5: (0, -1)}
        ties = 0
        for i in range(0, dist.shape[0], 3):
            for j in range(0, dist.shape[1], 3):
                if not teacher.free[i, j] or not 0 < dist[i, j] < np.inf:
                    continue
                position = np.array([teacher.xs[i], teacher.ys[j], teacher.altitude])
                moves = teacher.actions(position, env.target_xy)
                assert moves[0] == teacher.action(position, env.target_xy)
                for move in moves:
                    di, dj = step[move]
                    assert dist[i + di, j + dj] == dist[i, j] - 1, (i, j, move)
                ties += len(moves) > 1
        assert ties > 10  # open ground leaves several shortest first moves
    finally:
        env.close()


def test_the_set_loss_is_cross_entropy_for_one_move_and_rewards_any_move_of_the_set():
    logits = torch.tensor([[2.0, 0.5, -1.0, 0.0, 0.3, 0.1, -0.2]])
    one = torch.zeros(1, 7, dtype=torch.bool)
    one[0, 2] = True
    assert torch.isclose(set_cross_entropy(logits, one), F.cross_entropy(logits, torch.tensor([2])))
    both = one.clone()
    both[0, 0] = True  # the set holds the network's favourite: the loss falls
    assert set_cross_entropy(logits, both) < 0.5 * set_cross_entropy(logits, one)


def test_distilled_policies_learn_to_pass_the_walls_they_were_taught_on(tmp_path, capsys):
    run = tmp_path / "taught"
    argv = ["distill", "--scenario", "tiny-wall", "--out", str(run), "--iterations", "6", "--episodes", "20",
            "--updates", "200"]
    assert main(argv) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["iteration"] == 5 and last["frames_per_uav"] > 1000
    assert last["teacher_agreement"] > 0.85  # flying on its own, it moves as the teacher would (0.90 here)
    assert len(list((run / "snapshots").iterdir())) == 6
    networks, scenario = load_policies(run)  # a run folder like a trained one: eval, export, fly take it
    assert scenario == "tiny-wall" and len(networks) == 1
    env = make_env("tiny-wall")  # its eight training walls, with starts and target phases never flown
    rng = np.random.default_rng(0)
    try:
        taught = run_episodes(env, {"uav_0": functools.partial(greedy_action, networks[0])}, episodes=EPISODES,
                              seed=77)["success_rate"]
        straight = run_episodes(env, {"uav_0": lambda frame: 2}, episodes=EPISODES, seed=77)["success_rate"]
        random = run_episodes(env, {"uav_0": lambda frame: int(rng.integers(7))}, episodes=EPISODES,
                              seed=77)["success_rate"]
    finally:
        env.close()
    assert taught >= straight + 0.2 and taught >= random + 0.4, (taught, straight, random)


def test_bad_distill_settings_are_one_line_errors(tmp_path, capsys):
    for argv, message in (
        (["--iterations", "0"], "iterations = 0 is out of range"),
        (["--beta", "1.5"], "beta = 1.5 is out of range"),
        (["--scenario", "nowhere"], "unknown scenario 'nowhere'"),
        (["--augment-pad", "40"], "augment_pad = 40 is out of range"),
        (["--close-in-deg", "30"], "close_in_deg = 30.0 needs teacher = 'street'"),
        (["--teacher", "street", "--close-in-deg", "90"], "close_in_deg = 90.0 is out of range"),
        (["--turn-margin-m", "1"], "turn_margin_m = 1.0 needs teacher = 'street'"),
        (["--teacher", "street", "--turn-margin-m", "2.5"], "turn_margin_m = 2.5 is out of range"),
        (["--layer-steps", "2"], "layer_steps = 2 needs teacher = 'street'"),
        (["--teacher", "street", "--layer-steps", "-1"], "layer_steps = -1 is out of range"),
        (["--noise", "1.5"], "noise = 1.5 is out of range"),
    ):
        assert main(["distill", "--out", str(tmp_path / "x"), *argv]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1
    with pytest.raises(ValueError, match="max_frames = 0"):
        DistillConfig(max_frames=0)
    with pytest.raises(ValueError, match="augment = 'flip' is unknown"):
        DistillConfig(augment="flip")


def test_noise_flies_a_random_slide_in_place_of_the_teachers_move_and_without_it_draws_nothing(tmp_path, capsys):
    from training.distill import SLIDES, Distiller

    front = (2,)
    noisy = Distiller(DistillConfig(scenario="tiny-wall", noise=0.3, max_steps=20), tmp_path / "noisy")
    flown = [noisy._teachers_move(front) for _ in range(2000)]
    assert set(flown) == {2, *SLIDES} and 0.25 < sum(m in SLIDES for m in flown) / 2000 < 0.35
    plain = Distiller(DistillConfig(scenario="tiny-wall", max_steps=20), tmp_path / "plain")
    before = plain.rng.bit_generator.state
    assert all(plain._teachers_move(front) == 2 for _ in range(100))
    assert plain.rng.bit_generator.state == before  # a run without noise is the run it was
    noisy.env.close()
    plain.env.close()

    # Flown: the route teacher passes tiny-wall's walls; sliding at every move, it never does.
    rates = {}
    for noise in ("0", "1"):
        run = tmp_path / f"flown-{noise}"
        shared = ["--share-frames"] if noise == "1" else []  # one UAV: its own frames are all there are
        assert main(["distill", "--scenario", "tiny-wall", "--out", str(run), "--iterations", "1", "--episodes", "4",
                     "--beta", "1", "--noise", noise, "--updates", "2", "--max-steps", "40", *shared]) == 0
        rates[noise] = json.loads(capsys.readouterr().out.splitlines()[-1])["success_rate"]
        saved = tomllib.loads((run / "distill.toml").read_text())
        assert saved["noise"] == float(noise) and saved["share_frames"] == bool(shared)
    assert rates == {"0": 1.0, "1": 0.0}


def test_shared_frames_teach_each_uav_from_every_uavs_frames_and_its_own_stay_the_default(tmp_path):
    from training.distill import Distiller, PooledFrames

    pooled = PooledFrames([np.arange(6).reshape(3, 2), np.arange(6, 10).reshape(2, 2)], [3, 2])
    assert len(pooled) == 5
    assert pooled[np.array([4, 0, 3, 2, 4])].tolist() == [[8, 9], [0, 1], [6, 7], [4, 5], [8, 9]]
    frame = np.zeros((84, 84, 3), dtype=np.uint8)
    for share in (False, True):
        distiller = Distiller(DistillConfig(scenario="s1", share_frames=share, max_steps=20), tmp_path / f"{share}")
        for uav in range(3):
            for k in range(uav + 2):  # 2, 3 and 4 frames, each UAV's labelled with its own move
                distiller._store(uav, frame + k, 1 << uav)
        frames, labels = distiller._taught_from(1)
        assert len(frames) == len(labels) == (9 if share else 3)
        assert sorted(set(labels.tolist())) == ([1, 2, 4] if share else [2])
        rows = np.arange(len(labels))
        assert np.array_equal(frames[rows], np.concatenate([distiller.frames[u][np.arange(u + 2)] for u in range(3)])
                              if share else distiller.frames[1][np.arange(3)])
        distiller.env.close()
    with pytest.raises(ValueError, match="share_frames = 1 is not true or false"):
        DistillConfig(share_frames=1)


def test_stored_frames_are_kept_compressed_and_read_back_byte_for_byte(tmp_path):
    from training.distill import Distiller
    from training.networks import PACKED_FRAME_BYTES, pack_frames

    distiller = Distiller(DistillConfig(scenario="tiny-wall", max_steps=20, max_frames=8), tmp_path / "run")
    try:
        seen = [distiller.env.reset(seed=k)[0]["uav_0"] for k in range(10)]  # a wall of another seed each
        for k, frame in enumerate(seen):
            distiller._store(0, frame, 1 << (k % 7))
    finally:
        distiller.env.close()
    store = distiller.frames[0]
    assert distiller.count[0] == 8 and distiller.serial[0] == 10  # the ring of 8 overwrote the first two
    assert store.nbytes < 8 * PACKED_FRAME_BYTES // 4
    kept = [8, 9, *range(2, 8)]  # slot s holds the last frame k with k % 8 == s
    expected = np.stack([pack_frames(seen[k]) for k in kept])
    frames, labels = distiller._taught_from(0)
    assert np.array_equal(frames[np.arange(8)], expected) and np.array_equal(store[np.arange(8)], expected)
    assert labels.tolist() == [1 << (k % 7) for k in kept]
    with pytest.raises(IndexError):
        frames[np.array([8])]  # beyond what is stored


def test_the_augmentation_chosen_is_the_runs_own(tmp_path, capsys):
    run = tmp_path / "vertical"
    assert main(["distill", "--scenario", "tiny-wall", "--out", str(run), "--iterations", "1", "--episodes", "1",
                 "--updates", "2", "--max-steps", "10", "--augment", "vshift", "--augment-pad", "3"]) == 0
    capsys.readouterr()
    saved = tomllib.loads((run / "distill.toml").read_text())
    assert (saved["augment"], saved["augment_pad"]) == ("vshift", 3)
    trained = tomllib.loads((run / "config.toml").read_text())
    assert (trained["augment"], trained["augment_pad"]) == ("vshift", 3)


def test_a_resumed_distillation_is_the_one_that_never_stopped(tmp_path, capsys):
    settings = ["--scenario", "tiny-wall", "--episodes", "3", "--updates", "20", "--max-steps", "40",
                "--max-frames", "40"]
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    assert main(["distill", "--out", str(straight), "--iterations", "4", *settings]) == 0
    assert main(["distill", "--out", str(stopped), "--iterations", "2", *settings]) == 0
    frames = sorted(p.name for p in (stopped / "distill-frames").iterdir())
    assert frames and all(p.startswith("uav0-") for p in frames)
    assert main(["distill", "--resume", str(stopped), "--iterations", "4"]) == 0
    capsys.readouterr()
    drop = lambda rows: [r.rsplit(",", 1)[0] for r in rows]  # noqa: E731 - all but the seconds column
    assert drop((stopped / "distill.csv").read_text().splitlines()) == drop(
        (straight / "distill.csv").read_text().splitlines())
    a, _ = load_policies(straight)
    b, _ = load_policies(stopped)
    for x, y in zip(a[0].state_dict().values(), b[0].state_dict().values(), strict=True):
        assert torch.equal(x, y)
    # more than max_frames stored: the ring overwrote its oldest frames, whose files are gone
    state = json.loads((stopped / "checkpoint.json").read_text())["distilled"]["state"]
    assert state["serial"][0] > 80 and state["segments"][0][0][0] > 0
    assert main(["distill", "--resume", str(stopped)]) == 2
    assert "has run its 4 iterations: give --iterations N above 4" in capsys.readouterr().err
    step = state["env_steps"]  # only the current iteration's optimisers and learner are kept
    assert sorted(p.name for p in (stopped / "checkpoints").iterdir()) == [
        f"distill-optimizers-{step:010d}.pt", f"learner_0-{step:010d}.pt"]
    assert main(["distill", "--resume", str(tmp_path / "nothing")]) == 2
    assert "holds no distillation to resume" in capsys.readouterr().err
    assert main(["distill", "--scenario", "tiny-wall"]) == 2
    assert "give --out NEW_FOLDER" in capsys.readouterr().err


def test_the_street_teachers_close_in_angle_is_the_runs_own(tmp_path, capsys):
    from training.distill import Distiller
    from training.teacher import StreetTeacher

    run = tmp_path / "late"
    assert main(["distill", "--scenario", "s1-held-out", "--teacher", "street", "--close-in-deg", "45",
                 "--turn-margin-m", "1.5", "--layer-steps", "2", "--out",
                 str(run), "--iterations", "1", "--episodes", "1", "--updates", "2", "--max-steps", "5",
                 "--max-frames", "50", "--augment", "none"]) == 0
    capsys.readouterr()
    saved = tomllib.loads((run / "distill.toml").read_text())
    assert (saved["teacher"], saved["close_in_deg"], saved["turn_margin_m"], saved["layer_steps"]) == (
        "street", 45.0, 1.5, 2)
    resumed = Distiller.resume(run, iterations=2, announce=lambda line: None)
    try:
        resumed.env.reset(seed=0)
        teacher = resumed._teacher(resumed.env.positions[0], 0)
        assert isinstance(teacher, StreetTeacher) and teacher.close_in == pytest.approx(1.0)
        assert teacher.turn_margin == 1.5
        third = resumed._teacher(resumed.env.positions[2], 2)  # UAV 2's layer: 2 x 2 steps of 1.6 m up
        assert third.altitude == pytest.approx(resumed.env.positions[2][2] + 6.4) and teacher.layered
    finally:
        resumed.env.close()
