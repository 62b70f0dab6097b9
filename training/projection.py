"""The C51 projection of an n-step target distribution onto a fixed support (Bellemare et al. 2017, Eq. 7)."""

from __future__ import annotations

import torch


def project_distribution(
    next_probs: torch.Tensor,
    returns: torch.Tensor,
    discounts: torch.Tensor,
    support: torch.Tensor,
) -> torch.Tensor:
    """Project the distribution of ``returns + discounts * Z`` onto ``support``.

    ``next_probs`` (B, N) are the probabilities of the bootstrap distribution Z on ``support`` (N,), evenly
    spaced from v_min to v_max; ``returns`` (B,) are the discounted n-step reward sums and ``discounts`` (B,)
    are gamma^k for the k steps summed, or 0 where the episode terminated (no bootstrap). Returns the target
    probabilities (B, N). Pure and branch-free: every row is computed by the same tensor operations.
    """
    v_min, v_max = support[0], support[-1]
    delta = (v_max - v_min) / (support.shape[0] - 1)
    # Eq. 7, the bracket's argument: T z_j = r + gamma^k z_j, clipped to [v_min, v_max]. (B, N)
    target_atoms = (returns.unsqueeze(1) + discounts.unsqueeze(1) * support.unsqueeze(0)).clamp(v_min, v_max)
    # Eq. 7, the bracket: 1 - |T z_j - z_i| / delta, clipped to [0, 1], is the share of atom j's mass
    # landing on atom i: 1 when T z_j is exactly z_i, split linearly between the two neighbours otherwise.
    share = (1.0 - (target_atoms.unsqueeze(1) - support.view(1, -1, 1)).abs() / delta).clamp(0.0, 1.0)  # (B, i, j)
    # Eq. 7, the sum over j of share times p_j(x_{t+n}, a*).
    return torch.bmm(share, next_probs.unsqueeze(2)).squeeze(2)
