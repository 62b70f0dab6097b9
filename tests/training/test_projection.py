"""C51 projection: known answers worked out by hand on a 5-atom support [-2, -1, 0, 1, 2]."""

from __future__ import annotations

import pytest
import torch

from training.projection import project_distribution

SUPPORT = torch.linspace(-2.0, 2.0, 5)  # atoms -2, -1, 0, 1, 2; spacing 1


def one_hot(index: int) -> torch.Tensor:
    probs = torch.zeros(5)
    probs[index] = 1.0
    return probs


def project(probs, reward, discount, support=SUPPORT):
    return project_distribution(probs.unsqueeze(0), torch.tensor([reward]), torch.tensor([discount]), support)[0]


def close(got, expected):
    torch.testing.assert_close(got, torch.tensor(expected, dtype=torch.float32), rtol=0, atol=1e-6)


def test_mass_landing_exactly_on_an_atom_stays_whole():
    # All mass at z = 0; 1 + 1.0 * 0 = 1: exactly the atom z = 1.
    close(project(one_hot(2), 1.0, 1.0), [0, 0, 0, 1, 0])


def test_mass_between_atoms_splits_linearly():
    # 0.25 + 0: a quarter of the way from atom 0 to atom 1.
    close(project(one_hot(2), 0.25, 1.0), [0, 0, 0.75, 0.25, 0])


def test_discount_shrinks_the_distribution():
    # Uniform mass on the atoms, r = 0, gamma^n = 0.5: lands on -1, -0.5, 0, 0.5, 1, 0.2 each.
    close(project(torch.full((5,), 0.2), 0.0, 0.5), [0, 0.3, 0.4, 0.3, 0])


def test_targets_beyond_the_support_are_clipped_to_its_ends():
    close(project(one_hot(4), 5.0, 1.0), [0, 0, 0, 0, 1])  # 2 + 5 = 7 -> v_max
    close(project(one_hot(0), -5.0, 1.0), [1, 0, 0, 0, 0])  # -2 - 5 = -7 -> v_min
    # Half at 1, half at 2, shifted by 1.5: 2.5 and 3.5, both beyond v_max.
    close(project(torch.tensor([0, 0, 0, 0.5, 0.5]), 1.5, 1.0), [0, 0, 0, 0, 1])
    # Partly beyond: mass at -1 and 1 shifted by 1.5 -> 0.5 (split) and 2.5 (clipped).
    close(project(torch.tensor([0, 0.5, 0, 0.5, 0]), 1.5, 1.0), [0, 0, 0.25, 0.25, 0.5])


def test_terminal_transition_does_not_bootstrap():
    # Discount 0: the target is the reward alone, whatever the next distribution.
    close(project(torch.full((5,), 0.2), 0.5, 0.0), [0, 0, 0.5, 0.5, 0])
    close(project(one_hot(4), -0.3, 0.0), [0, 0.3, 0.7, 0, 0])
    close(project(one_hot(0), 20.0, 0.0), [0, 0, 0, 0, 1])


def test_rows_are_independent_and_mass_is_conserved():
    generator = torch.Generator().manual_seed(0)
    probs = torch.rand(64, 5, generator=generator)
    probs /= probs.sum(1, keepdim=True)
    rewards = torch.randn(64, generator=generator) * 3
    discounts = torch.rand(64, generator=generator)
    discounts[::4] = 0.0
    batched = project_distribution(probs, rewards, discounts, SUPPORT)
    torch.testing.assert_close(batched.sum(1), torch.ones(64))
    assert (batched >= 0).all()
    for row in (0, 1, 17, 63):
        torch.testing.assert_close(batched[row], project(probs[row], float(rewards[row]), float(discounts[row])))


def test_mean_is_preserved_when_nothing_is_clipped():
    # Linear interpolation onto neighbours keeps the expectation: E[target] = r + gamma^n E[Z].
    probs = torch.tensor([0.0, 0.1, 0.5, 0.4, 0.0])
    target = project(probs, 0.3, 0.9)
    expected_mean = 0.3 + 0.9 * float((probs * SUPPORT).sum())
    assert float((target * SUPPORT).sum()) == pytest.approx(expected_mean, abs=1e-6)


def test_paper_support_atom_hit():
    support = torch.linspace(-10.0, 10.0, 51)  # spacing 0.4
    probs = torch.zeros(51)
    probs[25] = 1.0  # z = 0
    target = project(probs, 0.4, 0.995, support)  # 0.4 + 0.995 * 0 = 0.4: atom 26
    assert float(target[26]) == pytest.approx(1.0, abs=1e-5)
    assert float(target.sum()) == pytest.approx(1.0, abs=1e-6)
