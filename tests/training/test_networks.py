"""The patch-product torso equals the convolutional one; heads have the paper's shapes and identities."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from training.networks import PACKED_FRAME_BYTES, QNetwork, pack_frames, unpack_frames


def random_frames(batch: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (batch, 84, 84, 3), dtype=np.uint8)


def conv_reference(net: QNetwork, frames: torch.Tensor) -> torch.Tensor:
    """The torso written with nn.functional.conv2d on NCHW input, from the same parameters."""
    t = net.torso
    x = frames.permute(0, 3, 1, 2).float() / 255.0
    x = F.relu(F.conv2d(x, t.conv1_weight, t.conv1_bias, stride=4))
    x = F.relu(F.conv2d(x, t.conv2_weight, t.conv2_bias, stride=4))
    x = F.relu(F.conv2d(x, t.conv3_weight, t.conv3_bias, stride=2))
    assert x.shape[1:] == (64, 1, 1)
    x = torch.tanh(F.linear(x.flatten(1), t.fc1_weight, t.fc1_bias))
    return torch.tanh(F.linear(x, t.fc2_weight, t.fc2_bias))


@pytest.mark.parametrize("algo", ["dqn", "duel", "c51-duel"])
def test_patch_products_equal_the_convolutions(algo):
    torch.manual_seed(1)
    net = QNetwork(algo, generator=torch.Generator().manual_seed(3))
    frames = random_frames(6)
    expected = conv_reference(net, torch.from_numpy(frames))
    # Not a trivial comparison: features vary and mostly sit away from tanh's saturation.
    assert expected.std() > 0.05 and (expected.abs() < 0.99).float().mean() > 0.5
    got = net.torso(torch.from_numpy(frames))
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
    packed = net.torso(torch.from_numpy(pack_frames(frames)))
    torch.testing.assert_close(packed, got, rtol=0, atol=1e-6)


def test_gradients_match_the_convolutions():
    net = QNetwork("c51-duel", generator=torch.Generator().manual_seed(4))
    frames = torch.from_numpy(random_frames(3, seed=2))
    net.torso(frames).square().sum().backward()
    ours = [p.grad.clone() for p in net.torso.parameters()]
    net.zero_grad()
    conv_reference(net, frames).square().sum().backward()
    for a, b in zip(ours, [p.grad for p in net.torso.parameters()], strict=True):
        # float32 sums in another order: compare relative to the gradient's scale.
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5 * float(b.abs().max()))


def test_torso_ignores_the_border_conv2_never_reads():
    net = QNetwork("dqn", generator=torch.Generator().manual_seed(0))
    frames = random_frames(2)
    changed = frames.copy()
    changed[:, 80:, :, :] = 0
    changed[:, :, 80:, :] = 255
    torch.testing.assert_close(net(torch.from_numpy(frames)), net(torch.from_numpy(changed)), rtol=0, atol=0)


def test_pack_is_a_lossless_reordering():
    frames = random_frames(4, seed=5)
    packed = pack_frames(frames)
    assert packed.shape == (4, PACKED_FRAME_BYTES) and packed.dtype == np.uint8
    assert np.array_equal(unpack_frames(packed), frames)
    assert np.array_equal(pack_frames(frames[1]), packed[1])
    assert sorted(packed[2].tolist()) == sorted(frames[2].ravel().tolist())


def test_heads():
    frames = torch.from_numpy(random_frames(5))
    gen = torch.Generator().manual_seed(0)
    assert QNetwork("dqn", generator=gen)(frames).shape == (5, 7)
    duel = QNetwork("duel", generator=gen)
    assert duel(frames).shape == (5, 7)
    c51 = QNetwork("c51-duel", generator=gen)
    log_probs = c51(frames)
    assert log_probs.shape == (5, 7, 51)
    torch.testing.assert_close(log_probs.exp().sum(-1), torch.ones(5, 7))
    torch.testing.assert_close(c51.q_values(frames), (log_probs.exp() * torch.linspace(-10, 10, 51)).sum(-1))
    assert "support" in dict(c51.named_buffers()) and "support" in c51.state_dict()
    assert c51.support[0] == -10 and c51.support[-1] == 10


def test_dueling_combines_value_and_mean_free_advantage():
    duel = QNetwork("duel", generator=torch.Generator().manual_seed(0))
    frames = torch.from_numpy(random_frames(3))
    out = torch.addmm(duel.head_bias, duel.torso(frames), duel.head_weight.t())
    value, advantage = out[:, :1], out[:, 1:]
    torch.testing.assert_close(duel(frames), value + advantage - advantage.mean(1, keepdim=True))
    # The mean over actions of Q is V.
    torch.testing.assert_close(duel(frames).mean(1, keepdim=True), value)


def test_c51_dueling_combines_in_logit_space():
    net = QNetwork("c51-duel", generator=torch.Generator().manual_seed(0))
    frames = torch.from_numpy(random_frames(2))
    out = torch.addmm(net.head_bias, net.torso(frames), net.head_weight.t())
    value, advantage = out[:, :51].unsqueeze(1), out[:, 51:].view(2, 7, 51)
    expected = torch.log_softmax(value + advantage - advantage.mean(1, keepdim=True), dim=-1)
    torch.testing.assert_close(net(frames), expected)


def test_same_generator_seed_same_weights():
    a = QNetwork("c51-duel", generator=torch.Generator().manual_seed(7))
    b = QNetwork("c51-duel", generator=torch.Generator().manual_seed(7))
    c = QNetwork("c51-duel", generator=torch.Generator().manual_seed(8))
    for (name, pa), pb, pc in zip(
        a.state_dict().items(), b.state_dict().values(), c.state_dict().values(), strict=True
    ):
        assert torch.equal(pa, pb), name
        if name.endswith("weight") or name == "head_bias":
            assert not torch.equal(pa, pc), name


def test_wrong_input_is_refused():
    net = QNetwork("dqn")
    with pytest.raises(ValueError, match="uint8 frames"):
        net(torch.zeros(1, 84, 84, 3))
    with pytest.raises(ValueError, match="uint8 frames"):
        net(torch.zeros(1, 64, 64, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match="algo"):
        QNetwork("rainbow")
