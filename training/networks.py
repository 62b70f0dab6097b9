"""Q-networks of the paper (section 4.2): a convolutional torso and three heads (dqn, duel, c51-duel).

The torso is conv 4x4/4 ReLU, conv 4x4/4 ReLU, conv 5x5/2 ReLU, then two hidden layers of 256 with Tanh, on
uint8 84x84x3 frames (channels last) scaled to [0, 1] inside the network. The paper gives no channel counts;
we use 32, 64 and 64, as in the Atari DQN torso these kernels come from.

All three convolutions are patch products, so the torso computes them as matrix products rather than with
``nn.Conv2d`` (about three times faster on CPU, same result up to float rounding):

- conv1 (4x4, stride 4) on 84x84 tiles the frame into 21x21 non-overlapping 4x4 patches;
- conv2 (4x4, stride 4) on that 21x21 map reads only its top-left 20x20, as 5x5 patches of 4x4, so row and
  column 20 of conv1 (frame pixels 80..83) never reach the output and are not computed;
- conv3 (5x5, stride 2) on the 5x5 map has one output position: a product with the whole map.

The parameters keep the ``nn.Conv2d`` layout (out, in, kh, kw), so a state dict maps one-to-one onto the
convolutional formulation.

Gathering conv1's patches moves 12-byte pieces (4 pixels x 3 channels) and costs as much as a layer. The
replay therefore stores frames *packed* (``pack_frames``): the same 21,168 bytes reordered once, when
stored, so that the first 19,200 bytes are conv1's patches in the order the torso reads them and the
rest is the unused border. ``forward`` takes frames either way: (B, 84, 84, 3) or packed (B, 21168).

A network built with ``last_move=True`` also takes the move its UAV made at the previous step (``LAST_NONE``
at an episode's first step): a learned vector per move added to the first hidden layer's input, zero at the
start, so that such a network started from a frame-only one's weights scores every frame as that one does.
A frame alone cannot tell a slide the UAV is holding along a block from the same slide about to be reversed;
its last move can.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from swarm.fabric.actions import N_ACTIONS

FRAME_SHAPE = (84, 84, 3)
CHANNELS = (32, 64, 64)
HIDDEN = 256
# Frame pixels the torso reads: conv2 uses 5 patches of 4 conv1 outputs of 4 pixels = 80 per side.
_USED = 80
PATCH_BYTES = _USED * _USED * 3
PACKED_FRAME_BYTES = 84 * 84 * 3
LAST_NONE = N_ACTIONS
"""The last-move input at an episode's first step, where the UAV has made no move yet."""


def last_moves(moves: list[int | None] | tuple[int | None, ...]) -> torch.Tensor:
    """The ``last`` input of a last-move network for a batch: each UAV's previous move, None where it made none."""
    return torch.tensor([LAST_NONE if move is None else int(move) for move in moves], dtype=torch.int64)


def pack_frames(frames: np.ndarray) -> np.ndarray:
    """uint8 frames (..., 84, 84, 3) -> (..., 21168): conv1's patches in torso order, then the border.

    Patch order: (conv2 row, conv2 col, conv1 row in it, conv1 col in it), each patch as (pixel row, pixel
    col, channel). The border is rows 80..83, then columns 80..83 of rows 0..79. Lossless (``unpack_frames``).
    """
    lead = frames.shape[:-3]
    core = frames[..., :_USED, :_USED, :].reshape(*lead, 5, 4, 4, 5, 4, 4, 3)
    k = len(lead)
    core = core.transpose(*range(k), k, k + 3, k + 1, k + 4, k + 2, k + 5, k + 6).reshape(*lead, PATCH_BYTES)
    bottom = frames[..., _USED:, :, :].reshape(*lead, -1)
    right = frames[..., :_USED, _USED:, :].reshape(*lead, -1)
    return np.concatenate([core, bottom, right], axis=-1)


def unpack_frames(packed: np.ndarray) -> np.ndarray:
    """The inverse of ``pack_frames``."""
    lead = packed.shape[:-1]
    k = len(lead)
    frames = np.empty((*lead, *FRAME_SHAPE), dtype=packed.dtype)
    core = packed[..., :PATCH_BYTES].reshape(*lead, 5, 5, 4, 4, 4, 4, 3)
    core = core.transpose(*range(k), k, k + 2, k + 4, k + 1, k + 3, k + 5, k + 6)
    frames[..., :_USED, :_USED, :] = core.reshape(*lead, _USED, _USED, 3)
    bottom_bytes = (84 - _USED) * 84 * 3
    frames[..., _USED:, :, :] = packed[..., PATCH_BYTES : PATCH_BYTES + bottom_bytes].reshape(*lead, 84 - _USED, 84, 3)
    frames[..., :_USED, _USED:, :] = packed[..., PATCH_BYTES + bottom_bytes :].reshape(*lead, _USED, 84 - _USED, 3)
    return frames


class Torso(nn.Module):
    """Conv 4x4/4, conv 4x4/4, conv 5x5/2 (ReLU), then two hidden layers of 256 (Tanh)."""

    def __init__(self, generator: torch.Generator | None = None) -> None:
        super().__init__()
        c1, c2, c3 = CHANNELS
        # He init for the ReLU convolutions, Glorot for the Tanh layers, zero biases. Torch's default
        # layer init shrinks the signal at every layer; city frames differ by a few grey levels, so the
        # hidden layers would start almost constant and saturate under the first updates.
        self.conv1_weight = _he((c1, 3, 4, 4), generator)
        self.conv1_bias = _zeros(c1)
        self.conv2_weight = _he((c2, c1, 4, 4), generator)
        self.conv2_bias = _zeros(c2)
        self.conv3_weight = _he((c3, c2, 5, 5), generator)
        self.conv3_bias = _zeros(c3)
        self.fc1_weight = _glorot((HIDDEN, c3), generator)
        self.fc1_bias = _zeros(HIDDEN)
        self.fc2_weight = _glorot((HIDDEN, HIDDEN), generator)
        self.fc2_bias = _zeros(HIDDEN)

    def forward(self, frames: torch.Tensor, fc1_extra: torch.Tensor | None = None) -> torch.Tensor:
        """uint8 frames (B, 84, 84, 3) or packed frames (B, 21168) -> features (B, 256); ``fc1_extra`` (B, 256),
        where given, is added to the first hidden layer's input."""
        batch = frames.shape[0]
        c1, c2, c3 = CHANNELS
        patches = _conv1_patches(frames)
        # Patch features are ordered (row, column, channel); the weights are permuted to match.
        w1 = self.conv1_weight.permute(2, 3, 1, 0).reshape(48, c1) * (1.0 / 255.0)
        # mm then in-place bias and ReLU is faster on CPU than addmm for these tall, thin products.
        h = torch.mm(patches, w1).add_(self.conv1_bias).relu_()
        # Rows come out grouped by conv2 patch, so each conv2 patch is already one contiguous row.
        h = h.view(batch * 25, 16 * c1)
        w2 = self.conv2_weight.permute(2, 3, 1, 0).reshape(16 * c1, c2)
        h = torch.mm(h, w2).add_(self.conv2_bias).relu_().view(batch, 25 * c2)
        w3 = self.conv3_weight.permute(2, 3, 1, 0).reshape(25 * c2, c3)
        h = torch.addmm(self.conv3_bias, h, w3).relu_()
        h = torch.addmm(self.fc1_bias, h, self.fc1_weight.t())
        if fc1_extra is not None:
            h = h + fc1_extra
        h = torch.tanh(h)
        return torch.tanh(torch.addmm(self.fc2_bias, h, self.fc2_weight.t()))

    def matmul_shapes(self) -> list[tuple[int, int, int]]:
        """(rows per frame, inner size, outputs) of each matrix product the torso computes per frame."""
        c1, c2, c3 = CHANNELS
        return [(400, 48, c1), (25, 16 * c1, c2), (1, 25 * c2, c3), (1, c3, HIDDEN), (1, HIDDEN, HIDDEN)]


def _conv1_patches(frames: torch.Tensor) -> torch.Tensor:
    """uint8 frames -> float (B * 400, 48): conv1's 4x4 patches, grouped by the conv2 patch they feed.

    Rows are ordered (frame, conv2 row, conv2 col, conv1 row in it, conv1 col in it); each row holds one
    4x4x3 patch as (pixel row, pixel col, channel): the order of ``pack_frames``. Packed frames need no
    shuffle. For (B, 84, 84, 3) frames the shuffle moves 4-byte words rather than bytes: one patch row of
    4 pixels x 3 channels is 12 bytes, three int32 words, which makes the copy about twice as fast.
    """
    batch = frames.shape[0]
    if frames.dtype == torch.uint8 and tuple(frames.shape[1:]) == (PACKED_FRAME_BYTES,):
        return frames[:, :PATCH_BYTES].reshape(batch, 400, 48).float().view(batch * 400, 48)
    if frames.dtype != torch.uint8 or tuple(frames.shape[1:]) != FRAME_SHAPE:
        raise ValueError(
            f"expected uint8 frames of shape (B, 84, 84, 3) or packed (B, {PACKED_FRAME_BYTES}), "
            f"got {frames.dtype} {tuple(frames.shape)}"
        )
    frames = frames.contiguous()
    if frames.storage_offset() % 4:
        frames = frames.clone()
    words = frames.view(batch, 84, 84 * 3).view(torch.int32)[:, :_USED, : _USED * 3 // 4]
    # (frame, R2, R1, P, C2, C1, word) -> (frame, R2, C2, R1, C1, P, word)
    words = words.reshape(batch, 5, 4, 4, 5, 4, 3).permute(0, 1, 4, 2, 5, 3, 6)
    return words.reshape(batch * 400, 12).view(torch.uint8).float()


class QNetwork(nn.Module):
    """Torso plus one of three heads.

    - ``dqn``: one Q-value per action.
    - ``duel``: Q = V + A - mean_a A.
    - ``c51-duel``: V and A per atom, combined in logit space (V + A - mean_a A), softmax over ``num_atoms``
      atoms on [v_min, v_max]; Q is the expectation over the support.

    ``forward`` returns Q-values (B, actions) for dqn and duel, and log-probabilities (B, actions, atoms)
    for c51-duel; ``q_values`` gives Q-values for every head, for acting. With ``last_move``, both also take
    ``last`` (B,) int64: each frame's UAV's previous move, ``LAST_NONE`` where it made none.
    """

    def __init__(
        self,
        algo: str,
        *,
        num_actions: int = N_ACTIONS,
        num_atoms: int = 51,
        v_min: float = -10.0,
        v_max: float = 10.0,
        last_move: bool = False,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if algo not in ("dqn", "duel", "c51-duel"):
            raise ValueError(f"algo = {algo!r} is not known: allowed dqn, duel, c51-duel")
        self.algo = algo
        self.num_actions = num_actions
        self.distributional = algo == "c51-duel"
        self.num_atoms = num_atoms if self.distributional else 1
        self.torso = Torso(generator)
        # dqn: one Q per action; the others: V (one per atom) and A (one per action and atom) in one product.
        outputs = num_actions if algo == "dqn" else self.num_atoms * (1 + num_actions)
        self.head_weight = _param((outputs, HIDDEN), generator, fan_in=HIDDEN)
        self.head_bias = _param((outputs,), generator, fan_in=HIDDEN)
        if self.distributional:
            self.register_buffer("support", torch.linspace(v_min, v_max, num_atoms))
        self.last_move = bool(last_move)
        if self.last_move:  # one row per move and one for none; zero: the frame-only network's scores
            self.last_move_weight = _zeros((num_actions + 1, HIDDEN))

    def forward(self, frames: torch.Tensor, last: torch.Tensor | None = None) -> torch.Tensor:
        out = torch.addmm(self.head_bias, self.torso(frames, self._last_move_term(last, frames.shape[0])),
                          self.head_weight.t())
        if self.algo == "dqn":
            return out
        atoms = self.num_atoms
        value = out[:, :atoms].unsqueeze(1)
        advantage = out[:, atoms:].view(-1, self.num_actions, atoms)
        combined = value + advantage - advantage.mean(dim=1, keepdim=True)
        if self.distributional:
            return torch.log_softmax(combined, dim=-1)
        return combined.squeeze(-1)

    def q_values(self, frames: torch.Tensor, last: torch.Tensor | None = None) -> torch.Tensor:
        """Q-values (B, actions) whatever the head."""
        out = self(frames, last)
        return self.expected_q(out) if self.distributional else out

    def _last_move_term(self, last: torch.Tensor | None, batch: int) -> torch.Tensor | None:
        """The first hidden layer's added input for the moves ``last`` (None for a frame-only network, which
        ignores them)."""
        if not self.last_move:
            return None
        if last is None:
            raise ValueError("this network also takes each UAV's last move (last_move=True): give `last`")
        if last.shape != (batch,) or last.dtype != torch.int64:
            raise ValueError(f"expected last moves of shape ({batch},) int64, got {last.dtype} {tuple(last.shape)}")
        if bool(((last < 0) | (last > self.num_actions)).any()):
            raise ValueError(f"a last move is outside 0..{self.num_actions} ({self.num_actions}: none)")
        return self.last_move_weight[last]

    def expected_q(self, log_probs: torch.Tensor) -> torch.Tensor:
        """Expectation over the support of a C51 output (B, actions, atoms) -> (B, actions)."""
        return (log_probs.exp() * self.support).sum(dim=-1)

    def matmul_shapes(self) -> list[tuple[int, int, int]]:
        """(rows per frame, inner size, outputs) of every matrix product of one forward pass, per frame."""
        return [*self.torso.matmul_shapes(), (1, HIDDEN, self.head_weight.shape[0])]


def load_weights(network: QNetwork, state: dict[str, torch.Tensor]) -> None:
    """``network.load_state_dict(state)``, where a last-move network may start from a frame-only one's weights:
    its ``last_move_weight`` then stays zero (the start scores every frame as the frame-only network did). Any
    other key missing or left over is an error, as with ``load_state_dict``."""
    if network.last_move and "last_move_weight" not in state:
        state = {**state, "last_move_weight": torch.zeros_like(network.last_move_weight)}
    network.load_state_dict(state)


def _uniform(shape: tuple[int, ...], bound: float, generator: torch.Generator | None) -> nn.Parameter:
    return nn.Parameter(torch.empty(shape).uniform_(-bound, bound, generator=generator))


def _he(shape: tuple[int, ...], generator: torch.Generator | None) -> nn.Parameter:
    """He-uniform: keeps the signal's scale through a ReLU layer."""
    return _uniform(shape, math.sqrt(6.0 / math.prod(shape[1:])), generator)


def _glorot(shape: tuple[int, int], generator: torch.Generator | None) -> nn.Parameter:
    """Glorot-uniform: keeps the signal's scale through a Tanh layer."""
    return _uniform(shape, math.sqrt(6.0 / (shape[0] + shape[1])), generator)


def _zeros(size: int | tuple[int, ...]) -> nn.Parameter:
    return nn.Parameter(torch.zeros(size))


def _param(shape: tuple[int, ...], generator: torch.Generator | None, fan_in: int) -> nn.Parameter:
    """Torch's default layer init, uniform in +-1/sqrt(fan_in): small head outputs at the start."""
    return _uniform(shape, 1.0 / math.sqrt(fan_in), generator)
