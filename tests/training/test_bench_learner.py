"""The learner benchmark: light to import, and its FLOP count matches the network worked out by hand."""

from __future__ import annotations

import subprocess
import sys

from training.networks import QNetwork


def test_importing_the_benchmark_does_not_import_torch():
    code = "import sys, bench.learner; print('torch' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False"


def test_update_flops_count_every_product_once_per_pass():
    from bench.learner import _update_flops

    network = QNetwork("c51-duel")
    conv1 = 400 * 48 * 32  # 20x20 patch positions that reach conv2, 4x4x3 inputs, 32 channels
    rest = 25 * 512 * 64 + 1600 * 64 + 64 * 256 + 256 * 256 + 256 * 51 * 8
    forward = 2 * (conv1 + rest)
    # Online and target forward, weight gradients of every layer, input gradients of all but conv1.
    assert _update_flops(network, 1) == 3 * forward + 2 * rest
    assert _update_flops(network, 256) == 256 * (3 * forward + 2 * rest)
