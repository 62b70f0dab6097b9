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
- Frame stores (``training.replay``), ``lz4`` (what learners use) against ``raw`` (one array of frames,
  the store before compression), both filled alike to ``--store-capacity`` slots with frames the world
  rendered on ``--store-scenarios`` (random flights, cycled to fill the ring, in episodes of 100 frames):
  ``bytes_per_transition`` and ``bytes_per_transition_raw`` (the replay's nbytes per stored transition:
  frames, bookkeeping and, compressed, Python's per-blob header; goal <= 6,000), the growth of the
  heap in use from building to filling each, per slot (``heap_bytes_per_transition*``, from glibc's
  mallinfo2: malloc's own headers too; None without glibc), and ``update_steps_per_s_lz4`` / ``_raw``:
  C51-Duel updates (replay sample plus gradient step, at the ``cpu`` preset's batch, inline:
  decompression included) per second. Each of ``--store-repeats`` repeats times both stores,
  ``--store-updates`` updates each, taking turns update by update (raw first in even repeats, then lz4
  first in the next pair, and so on); ``update_ratio`` is the median over repeats of lz4 / raw (goal
  >= 0.95), with its spread (min, max) and every repeat's ratio, ``sample_ms_*`` the median time of the
  sampling alone (frames decompressed included), and ``cpu_busy`` the busy fraction of each core (from
  /proc/stat, ``bench.cpu``) while timing, also per repeat (``cpu_busy_per_repeat``). The two learners
  start alike and draw the same batches, so their losses must be equal: checked (``same_losses``).
- ``train_steps_per_s``: environment steps per second of in-process C51-Duel-IP training on ``--scenario``
  with the ``cpu`` preset, measured over ``--train-steps`` steps once learning has started; learning starts
  at ``--learning-starts`` steps (not 2,000) so that the window is reached quickly, with updates on.
  Its baseline, ``env_steps_per_s``, steps the same world with random actions and no learner.

``update_ms_batch_B`` and ``efficiency`` use random frames, which LZ4 cannot shrink: they are kept as they
are, so those figures time the network, not the decompression.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

from bench.cpu import CpuMeter, format_busy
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
    parser.add_argument("--store-repeats", type=int, default=7, help="repeats of the frame-store comparison (>= 5)")
    parser.add_argument("--store-updates", type=int, default=40, help="timed updates per store and repeat")
    parser.add_argument(
        "--store-capacity", type=int, default=TrainConfig().buffer_size, help="replay slots filled per store"
    )
    parser.add_argument(
        "--store-scenarios", default="s1,helsinki,plans", help="comma-separated scenarios whose frames fill them"
    )
    parser.add_argument("--store-steps", type=int, default=100, help="world steps rendered per scenario")
    parser.add_argument("--skip-store", action="store_true", help="leave out the frame-store comparison")
    parser.add_argument("--skip-updates", action="store_true", help="leave out the matmul and update timings")


def run(args: argparse.Namespace) -> dict:
    import torch

    from training.runtime import configure_torch

    if not args.skip_store and (args.store_repeats < 5 or args.store_updates < 1 or args.store_capacity < 1024):
        raise ValueError("--store-repeats must be >= 5, --store-updates >= 1 and --store-capacity >= 1024")
    configure_torch(args.threads)
    figures: dict = {"threads": args.threads}
    if not args.skip_store:
        figures |= _store_comparison(args)
    if not args.skip_updates:
        figures |= _update_figures(torch, args)
    if not args.skip_train:
        env_rate, train_rate = _training_rates(args)
        figures["env_steps_per_s"] = round(env_rate, 1)
        figures["train_steps_per_s"] = round(train_rate, 1)
        figures["train_to_env_ratio"] = round(train_rate / env_rate, 3)
    figures["goals"] = {
        "efficiency": 0.3,
        "bytes_per_transition": 6000,
        "update_ratio": 0.95,
        "train_steps_per_s": 40,
    }
    return figures


def _update_figures(torch, args: argparse.Namespace) -> dict:
    figures: dict = {}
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


def rendered_frames(scenarios: list[str], steps: int):
    """Packed frames the world renders on random flights of ``steps`` steps in each of ``scenarios``."""
    import numpy as np

    from training.networks import pack_frames
    from world import make_env

    frames = []
    for scenario in scenarios:
        env = make_env(scenario)
        rng = np.random.default_rng(0)
        observations, _ = env.reset(seed=0)
        frames += observations.values()
        for _ in range(steps):
            if not env.agents:
                observations, _ = env.reset()
                frames += observations.values()
            observations, *_ = env.step({agent: int(rng.integers(7)) for agent in env.agents})
            frames += observations.values()
        env.close()
    return pack_frames(np.stack(frames))


def _fill(replay, frames, rng) -> None:
    """``replay.capacity`` frames drawn from ``frames`` (a fresh permutation each pass), episodes of 100."""
    import numpy as np

    order = np.concatenate([rng.permutation(len(frames)) for _ in range(-(-replay.capacity // len(frames)))])
    replay.begin_episode(0)
    for i in range(replay.capacity):
        replay.add(0, frames[order[i]], int(rng.integers(7)))
        end = i % 100 == 99
        replay.record_outcome(0, float(rng.normal()), terminated=end, truncated=False)
        if end:
            replay.begin_episode(0)


def _heap_in_use() -> int | None:
    """Bytes malloc has handed out and not taken back (glibc's mallinfo2, all arenas), or None."""
    import ctypes

    class MallInfo2(ctypes.Structure):
        _fields_ = [(name, ctypes.c_size_t) for name in
                    ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                     "keepcost")]  # fmt: skip

    try:
        mallinfo2 = ctypes.CDLL("libc.so.6").mallinfo2
    except (OSError, AttributeError):
        return None
    mallinfo2.restype = MallInfo2
    info = mallinfo2()
    return info.uordblks + info.hblkhd


def _store_comparison(args: argparse.Namespace) -> dict:
    """Bytes per transition and update steps/s of the lz4 and the raw frame store; see the module docstring."""
    import numpy as np

    from training.config import make_config
    from training.learner import Learner
    from training.networks import PACKED_FRAME_BYTES
    from training.replay import ReplayBuffer

    scenarios = [name for name in args.store_scenarios.split(",") if name]
    frames = rendered_frames(scenarios, args.store_steps)
    print(f"frame stores: {len(frames)} frames rendered on {', '.join(scenarios)}", flush=True)
    config = make_config("c51-duel", "cpu", buffer_size=args.store_capacity)
    arms: dict[str, Learner] = {}
    figures: dict = {"store_capacity": args.store_capacity, "store_frames_rendered": len(frames)}
    for store in ("lz4", "raw"):  # lz4 first: its small blobs could reuse heap memory the raw array freed
        learner = Learner(config, seed=0)
        learner.replay = None  # its own, freed before the heap is read
        heap = _heap_in_use()
        replay = learner.replay = ReplayBuffer(
            config.buffer_size, gamma=config.gamma, n_step=config.n_step, frame_shape=(PACKED_FRAME_BYTES,),
            store=store,
        )  # fmt: skip
        _fill(replay, frames, np.random.default_rng(0))
        heap_per_slot = None if heap is None else (_heap_in_use() - heap) / replay.capacity
        suffix = "" if store == "lz4" else "_raw"
        figures[f"bytes_per_transition{suffix}"] = round(replay.nbytes / len(replay), 1)
        figures[f"heap_bytes_per_transition{suffix}"] = None if heap_per_slot is None else round(heap_per_slot, 1)
        print(
            f"store {store}: {replay.nbytes / len(replay):.0f} bytes per transition"
            + ("" if heap_per_slot is None else f", heap grew {heap_per_slot:.0f} per slot"),
            flush=True,
        )
        arms[store] = learner
    figures["bytes_per_transition_ratio_to_frame"] = round(figures["bytes_per_transition"] / FRAME_BYTES, 4)
    batch = config.batch_size
    losses: dict[str, list[float]] = {store: [] for store in arms}

    sampling: dict[str, list[float]] = {store: [] for store in arms}

    def timed(store: str) -> float:
        learner = arms[store]
        start = time.perf_counter()
        sample = learner.replay.sample(batch, learner.rng)
        sample.frames, sample.next_frames  # noqa: B018 - decompressed here, to time the sampling apart
        sampled = time.perf_counter()
        losses[store].append(learner.update(sample))
        sampling[store].append(sampled - start)
        return time.perf_counter() - start

    for _ in range(5):  # warm-up, the same updates for both
        for store in arms:
            timed(store)
    rates: dict[str, list[float]] = {store: [] for store in arms}
    ratios: list[float] = []
    per_repeat: list[list[float] | None] = []
    whole = CpuMeter()
    whole.start()
    for repeat in range(args.store_repeats):
        meter = CpuMeter()
        meter.start()
        # Update by update, the stores take turns (which goes first alternates), so that the machine's load
        # drifts alike under both.
        order = ("raw", "lz4") if repeat % 2 == 0 else ("lz4", "raw")
        seconds = {store: 0.0 for store in arms}
        for k in range(args.store_updates):
            for store in order if k % 2 == 0 else order[::-1]:
                seconds[store] += timed(store)
        for store in arms:
            rates[store].append(args.store_updates / seconds[store])
        ratios.append(rates["lz4"][-1] / rates["raw"][-1])
        per_repeat.append(meter.stop())
        print(
            f"repeat {repeat} ({order[0]} first): raw {rates['raw'][-1]:.1f}, lz4 {rates['lz4'][-1]:.1f} "
            f"updates/s, ratio {ratios[-1]:.3f}, {format_busy(per_repeat[-1])}",
            flush=True,
        )
    cpu_busy = whole.stop()
    same = losses["raw"] == losses["lz4"]
    if not same:
        raise RuntimeError("the lz4 and raw stores gave different losses: their batches differ")
    figures |= {
        "update_batch": batch,
        "update_steps_per_s_raw": round(statistics.median(rates["raw"]), 2),
        "update_steps_per_s_lz4": round(statistics.median(rates["lz4"]), 2),
        "update_ratio": round(statistics.median(ratios), 3),
        "update_ratio_min": round(min(ratios), 3),
        "update_ratio_max": round(max(ratios), 3),
        "update_ratios": [round(r, 3) for r in ratios],
        "sample_ms_raw": round(statistics.median(sampling["raw"]) * 1e3, 3),
        "sample_ms_lz4": round(statistics.median(sampling["lz4"]) * 1e3, 3),
        "store_repeats": args.store_repeats,
        "cpu_busy": cpu_busy,
        "cpu_busy_per_repeat": per_repeat,
        "same_losses": same,
    }
    print(
        f"update ratio lz4/raw: median {figures['update_ratio']} (min {figures['update_ratio_min']}, max "
        f"{figures['update_ratio_max']}) over {args.store_repeats} repeats; cores busy {cpu_busy}",
        flush=True,
    )
    for learner in arms.values():
        learner.close()
    return figures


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
