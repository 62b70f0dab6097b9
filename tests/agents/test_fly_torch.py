"""A fly-mode agent sets torch up as training.runtime.configure_torch(1) does, without loading torch.compile's
compiler (inductor): the same thread count and deterministic algorithms, the same scores bit for bit and the same
actions (the shipped generalist policy, which keeps a flight level)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

PROBE = r"""
import json, sys
import numpy as np
import torch
from agents.agent import AgentConfig, Policy, load_greedy_policy

path = sys.argv[1]
policy = Policy(AgentConfig(mode="fly", policy=path))
state = {"inductor": "torch._inductor.config" in sys.modules, "threads": torch.get_num_threads(),
         "deterministic": torch.are_deterministic_algorithms_enabled(),
         "fill": torch.utils.deterministic.fill_uninitialized_memory}
frames = np.random.default_rng(0).integers(0, 256, (16, 84, 84, 3), dtype=np.uint8)
scripted = torch.jit.load(path)
scripted.eval()

def scores():
    with torch.no_grad():
        return b"".join(scripted.q_values(torch.from_numpy(frame)).numpy().tobytes() for frame in frames)

before = scores()
actions = [policy.act(0, frame, 0.0, False, False, False, k, key=(0, 0, k)) for k, frame in enumerate(frames)]
from training.runtime import configure_torch
configure_torch(1)
after = scores()
again = load_greedy_policy(path)
state |= {"same_scores": before == after, "actions": actions,
          "actions_after": [again(frame, step=k) for k, frame in enumerate(frames)]}
print(json.dumps(state))
"""


def test_a_fly_agent_configures_torch_as_training_does_without_inductor():
    policy = ROOT / "agents" / "policies" / "generalist" / "uav0.pt"
    done = subprocess.run([sys.executable, "-c", PROBE, str(policy)], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    state = json.loads(done.stdout.strip().splitlines()[-1])
    assert state["inductor"] is False  # about 800 modules and 70 MB an agent does not load
    assert state["threads"] == 1 and state["deterministic"] is True and state["fill"] is False
    assert state["same_scores"] is True  # bit for bit, before and after configure_torch itself
    assert state["actions"] == state["actions_after"]
