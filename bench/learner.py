"""Learner speed and memory: C51-Duel update times, FLOP efficiency, replay bytes, training steps per second.

- ``update_ms_batch_B``: median time of one C51-Duel learner update (replay sample plus gradient step) at
  batch B, on random frames.
- ``efficiency``: useful FLOP/s of a batch-256 update divided by the FLOP/s of ``torch.matmul`` on a square
  product (``--matmul-size``) measured in the same run, same threads. Useful FLOPs count every matrix
  product of the network as it is defined (conv1 over the 80x80 pixels that reach the output): the online
  and target forward passes, the weight gradients of every layer, and the input gradients of every layer
  but the first (frames need none); 2 FLOPs per multiply-add; element-wise work is not counted.
  ``conv2d_efficiency`` is the same figure for the same update written with ``nn.Conv2d`` layers on
  (B, 3, 84, 84) frames, the plain formulation the patch products replace.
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
            conv_seconds = _conv2d_update_time(torch, batch, args.repeats)
            figures["conv2d_update_ms_batch_256"] = round(conv_seconds * 1e3, 2)
            figures["conv2d_efficiency"] = round(flops / conv_seconds / matmul_flops, 3)
            print(f"update batch {batch} with nn.Conv2d: {conv_seconds * 1e3:.2f} ms", flush=True)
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


def _conv2d_update_time(torch, batch: int, repeats: int) -> float:
    """A C51-Duel update of the same network written with nn.Conv2d, on random frames."""
    from torch import nn

    from training.projection import project_distribution

    def network() -> nn.Module:
        return nn.Sequential(
            nn.Conv2d(3, 32, 4, stride=4), nn.ReLU(), nn.Conv2d(32, 64, 4, stride=4), nn.ReLU(),
            nn.Conv2d(64, 64, 5, stride=2), nn.ReLU(), nn.Flatten(),
            nn.Linear(64, 256), nn.Tanh(), nn.Linear(256, 256), nn.Tanh(), nn.Linear(256, 51 * 8),
        )  # fmt: skip

    def log_probs(net: nn.Module, frames: torch.Tensor) -> torch.Tensor:
        out = net(frames.permute(0, 3, 1, 2).float() / 255.0)
        value, advantage = out[:, :51].unsqueeze(1), out[:, 51:].view(-1, 7, 51)
        return torch.log_softmax(value + advantage - advantage.mean(1, keepdim=True), dim=-1)

    online, target = network(), network()
    target.requires_grad_(False)
    optimizer = torch.optim.Adam(online.parameters(), lr=1e-4, eps=0.01 / batch)
    support = torch.linspace(-10.0, 10.0, 51)
    generator = torch.Generator().manual_seed(0)
    shape = (batch, 84, 84, 3)
    frames = torch.randint(0, 256, shape, dtype=torch.uint8, generator=generator)
    next_frames = torch.randint(0, 256, shape, dtype=torch.uint8, generator=generator)
    actions, rows = torch.randint(0, 7, (batch,), generator=generator), torch.arange(batch)
    returns, discounts = torch.randn(batch, generator=generator), torch.full((batch,), 0.985)

    def update() -> None:
        with torch.no_grad():
            next_probs = log_probs(target, next_frames).exp()
            best = (next_probs * support).sum(-1).argmax(1)
            projected = project_distribution(next_probs[rows, best], returns, discounts, support)
        loss = -(projected * log_probs(online, frames)[rows, actions]).sum(-1).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    return _median_seconds(update, max(3, repeats // 3))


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
