"""Learner speed and memory: C51-Duel update times, FLOP efficiency, replay bytes, training steps per second.

- ``update_ms_batch_B``: median time of one C51-Duel learner update (replay sample plus gradient step) at
  batch B, on random frames.
- ``efficiency``: useful FLOP/s of a batch-256 update divided by the FLOP/s of ``torch.matmul`` on a square
  product (``--matmul-size``) measured in the same run, same threads. Useful FLOPs count every matrix
  product of the network as it is defined (conv1 over the 80x80 pixels that reach the output): the online
  and target forward passes, the weight gradients of every layer, and the input gradients of every layer
  but the first (frames need none); 2 FLOPs per multiply-add; element-wise work is not counted.
- ``bytes_per_transition``: replay memory (all arrays' nbytes) per transition at the paper's capacity,
  against one 84x84x3 frame (21,168 bytes).
- ``train_steps_per_s``: environment steps per second of in-process C51-Duel-IP training on ``--scenario``
  with the ``cpu`` preset, measured over ``--train-steps`` steps once learning has started; learning starts
  at ``--learning-starts`` steps (not 2,000) so that the window is reached quickly, with updates on.
  Its baseline, ``env_steps_per_s``, steps the same world with random actions and no learner.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

from training.config import TrainConfig

FRAME_BYTES = 84 * 84 * 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--repeats", type=int, default=15, help="timed updates per batch size (median reported)")
    parser.add_argument("--matmul-size", type=int, default=2048, help="side of the square matmul baseline")
    parser.add_argument("--scenario", default="s1", help="scenario for train_steps_per_s (default s1, 3 UAVs)")
    parser.add_argument("--train-steps", type=int, default=600, help="environment steps timed for training")
    parser.add_argument("--learning-starts", type=int, default=200, help="learning starts for the training run")
    parser.add_argument(
        "--threads", type=int, default=TrainConfig().torch_threads, help="torch threads (default: the presets')"
    )
    parser.add_argument("--skip-train", action="store_true", help="leave out the training measurement")


def run(args: argparse.Namespace) -> dict:
    import torch

    from training.runtime import configure_torch

    configure_torch(args.threads)
    figures: dict = {"threads": args.threads}
    matmul_flops = _matmul_flops_per_s(torch, args.matmul_size, args.repeats)
    figures["matmul_gflop_per_s"] = round(matmul_flops / 1e9, 1)
    print(f"matmul {args.matmul_size}^2: {matmul_flops / 1e9:.1f} GFLOP/s", flush=True)
    for batch in (32, 256, 1024):
        seconds, flops = _update_time(batch, max(3, args.repeats if batch < 1024 else args.repeats // 3))
        figures[f"update_ms_batch_{batch}"] = round(seconds * 1e3, 2)
        print(f"update batch {batch}: {seconds * 1e3:.2f} ms, {flops / seconds / 1e9:.1f} GFLOP/s", flush=True)
        if batch == 256:
            figures["update_gflop_per_s_batch_256"] = round(flops / seconds / 1e9, 1)
            figures["efficiency"] = round(flops / seconds / matmul_flops, 3)
    figures["bytes_per_transition"] = round(_bytes_per_transition(), 1)
    figures["bytes_per_transition_ratio_to_frame"] = round(figures["bytes_per_transition"] / FRAME_BYTES, 4)
    if not args.skip_train:
        env_rate, train_rate = _training_rates(args)
        figures["env_steps_per_s"] = round(env_rate, 1)
        figures["train_steps_per_s"] = round(train_rate, 1)
        figures["train_to_env_ratio"] = round(train_rate / env_rate, 3)
    figures["goals"] = {"efficiency": 0.3, "bytes_per_transition": round(1.1 * FRAME_BYTES, 1), "train_steps_per_s": 40}
    return figures


def _median_seconds(fn, repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _matmul_flops_per_s(torch, size: int, repeats: int) -> float:
    a, b = torch.randn(size, size), torch.randn(size, size)
    return 2.0 * size**3 / _median_seconds(lambda: torch.matmul(a, b), repeats)


def _update_flops(network, batch: int) -> float:
    """Useful FLOPs of one update: see the module docstring."""
    shapes = network.matmul_shapes()
    forward = sum(2 * rows * inner * out for rows, inner, out in shapes)
    first = 2 * shapes[0][0] * shapes[0][1] * shapes[0][2]
    # online forward + target forward + weight gradients (one forward each) + input gradients but the first
    return batch * (forward + forward + forward + (forward - first))


def _update_time(batch: int, repeats: int) -> tuple[float, float]:
    import numpy as np

    from training.config import make_config
    from training.learner import Learner
    from training.networks import pack_frames

    config = make_config("c51-duel", "cpu", batch_size=batch, buffer_size=max(4 * batch, 2048))
    learner = Learner(config, seed=0)
    rng = np.random.default_rng(0)
    replay = learner.replay
    # Episodes of 100 random frames fill the ring, so that samples mix bootstrapped and terminal targets.
    replay.begin_episode(0)
    for i in range(config.buffer_size):
        replay.add(0, pack_frames(rng.integers(0, 256, (84, 84, 3), dtype=np.uint8)), int(rng.integers(7)))
        end = i % 100 == 99
        replay.record_outcome(0, float(rng.normal()), terminated=end, truncated=False)
        if end:
            replay.begin_episode(0)
    seconds = _median_seconds(lambda: learner.update(replay.sample(batch, learner.rng)), repeats)
    return seconds, _update_flops(learner.online, batch)


def _bytes_per_transition() -> float:
    from training.replay import ReplayBuffer

    paper = TrainConfig()
    replay = ReplayBuffer(paper.buffer_size, gamma=paper.gamma, n_step=paper.n_step)
    return replay.nbytes / replay.capacity


def _training_rates(args: argparse.Namespace) -> tuple[float, float]:
    import numpy as np

    from training.config import make_config
    from training.trainer import Trainer
    from world import make_env

    env = make_env(args.scenario)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    steps = 0
    start = time.perf_counter()
    while steps < args.train_steps:
        if not env.agents:
            env.reset()
        env.step({a: int(rng.integers(7)) for a in env.agents})
        steps += 1
    env_rate = steps / (time.perf_counter() - start)
    env.close()

    config = make_config("c51-duel", "cpu", scenario=args.scenario, learning_starts=args.learning_starts)
    with tempfile.TemporaryDirectory() as run_dir:
        trainer = Trainer(config, run_dir)
        while trainer.step <= args.learning_starts:
            trainer.act_and_step()
        updates_before = sum(learner.updates for learner in trainer.learners)
        steps = 0
        start = time.perf_counter()
        while steps < args.train_steps:
            steps += trainer.act_and_step()
        train_rate = steps / (time.perf_counter() - start)
        updates = sum(learner.updates for learner in trainer.learners) - updates_before
        trainer.env.close()
    print(f"training: {train_rate:.1f} steps/s with {updates} updates; world alone {env_rate:.1f} steps/s", flush=True)
    return env_rate, train_rate
