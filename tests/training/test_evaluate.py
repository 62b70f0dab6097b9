"""The greedy values `swarm eval` reports: each decision's Q, its lead over the next action, and the C51 mass on
the support's top atom (a distribution collapsed on the top atom makes every action worth the same)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from training.evaluate import greedy_action, value_summary
from training.networks import QNetwork


def test_value_summary_reduces_the_decisions():
    summary = value_summary([(10.0, 0.0, 1.0), (9.0, 0.2, 0.8), (8.0, 0.4, 0.9)])
    assert summary == pytest.approx({"q_mean": 9.0, "q_lead_median": 0.2, "top_atom_mass_mean": 0.9})
    assert "top_atom_mass_mean" not in value_summary([(1.0, 0.5, math.nan)])
    assert value_summary([]) == {}


@pytest.mark.parametrize("algo", ["dqn", "c51-duel"])
def test_greedy_action_records_what_it_chose_from(algo):
    network = QNetwork(algo, generator=torch.Generator().manual_seed(3))
    frame = np.random.default_rng(0).integers(0, 256, (84, 84, 3), dtype=np.uint8)
    values: list = []
    action = greedy_action(network, frame, values)
    with torch.no_grad():
        q = network.q_values(torch.from_numpy(frame).unsqueeze(0))[0]
    assert action == int(q.argmax())
    best, lead, top = values[0]
    ranked = torch.sort(q, descending=True).values
    assert best == pytest.approx(float(ranked[0])) and lead == pytest.approx(float(ranked[0] - ranked[1]))
    if algo == "dqn":
        assert math.isnan(top)
    else:
        with torch.no_grad():
            expected = float(network(torch.from_numpy(frame).unsqueeze(0))[0, action, -1].exp())
        assert top == pytest.approx(expected)


def test_a_distribution_collapsed_on_the_top_atom_shows_as_such():
    network = QNetwork("c51-duel", generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        network.head_weight.zero_()
        network.head_bias.zero_()
        network.head_bias[network.num_atoms - 1] = 50.0  # the value stream's top atom, for every action
    values: list = []
    greedy_action(network, np.zeros((84, 84, 3), np.uint8), values)
    summary = value_summary(values)
    assert summary["top_atom_mass_mean"] > 0.99 and summary["q_lead_median"] < 1e-6
    assert summary["q_mean"] == pytest.approx(10.0, abs=0.01)
