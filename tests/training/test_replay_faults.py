"""The replay under a distributed run's faults: both end flags at once, an action the world replaced, a lost step."""

from __future__ import annotations

import numpy as np
import pytest

from training.replay import ReplayBuffer

GAMMA = 0.9


def frame(value: int) -> np.ndarray:
    return np.full((2, 2, 1), value, dtype=np.uint8)


def targets(replay) -> dict[int, tuple[float, float, int, int]]:
    """{start frame value: (return, discount, bootstrap frame value, action)} for every valid start."""
    slots = np.arange(len(replay))
    valid, returns, discounts, bootstrap = replay.n_step_targets(slots)
    return {
        int(replay.frames[s].flat[0]): (float(r), float(d), int(replay.frames[b].flat[0]), int(replay.actions[s]))
        for s, v, r, d, b in zip(slots, valid, returns, discounts, bootstrap, strict=True)
        if v
    }


def test_a_step_both_terminated_and_truncated_does_not_bootstrap():
    replay = ReplayBuffer(64, gamma=GAMMA, n_step=3, frame_shape=(2, 2, 1))
    replay.begin_episode(0)
    for k in range(3):
        replay.add(0, frame(k), 2)
        last = k == 2
        replay.record_outcome(0, 1.0, terminated=last, truncated=last)
    t = targets(replay)
    assert [t[k][1] for k in range(3)] == [0.0, 0.0, 0.0]
    assert t[0][0] == pytest.approx(1 + GAMMA + GAMMA**2)
    # The chain is over: a next episode's frame does not link to it.
    replay.begin_episode(0)
    replay.add(0, frame(9), 1)
    assert replay.next_serials[2] == -1
    batch = replay.sample(64, np.random.default_rng(0))
    assert (batch.discounts == 0).all()


def test_the_action_the_world_applied_replaces_the_one_chosen():
    replay = ReplayBuffer(64, gamma=GAMMA, n_step=1, frame_shape=(2, 2, 1))
    replay.begin_episode(0)
    replay.add(0, frame(0), 2, origin=(7, 3, 0))
    replay.record_outcome(0, 1.0, False, False, applied=6)  # the world hovered the UAV
    replay.add(0, frame(1), 4, origin=(7, 3, 1))
    replay.record_outcome(0, 1.0, False, False, applied=4)
    replay.add(0, frame(2), 5)
    replay.record_outcome(0, 1.0, True, False)  # no applied action known: the chosen one stays
    assert replay.actions[:3].tolist() == [6, 4, 5]
    assert replay.origins[:3].tolist() == [[7, 3, 0], [7, 3, 1], [-1, -1, -1]]
    with pytest.raises(ValueError):
        replay.record_outcome(0, 1.0, False, False, applied=1)  # the episode is over


def test_a_lost_step_ends_the_chain_without_a_made_up_transition():
    replay = ReplayBuffer(64, gamma=GAMMA, n_step=3, frame_shape=(2, 2, 1))
    replay.begin_episode(0)
    for k in range(3):
        replay.add(0, frame(k), 1)
        replay.record_outcome(0, float(k + 1), False, False)
    replay.add(0, frame(3), 1)  # the outcome of this action never comes: the next step was lost
    replay.cut(0)
    replay.add(0, frame(5), 2)  # the chain starts again two steps on
    replay.record_outcome(0, 10.0, True, False)
    t = targets(replay)
    # Frames 0..2 end their windows at frame 3 (a bootstrap frame now); frame 3 starts nothing;
    # nothing links frame 3 to frame 5.
    assert t[0] == pytest.approx((1 + GAMMA * 2 + GAMMA**2 * 3, GAMMA**3, 3, 1))
    assert t[1] == pytest.approx((2 + GAMMA * 3, GAMMA**2, 3, 1))
    assert t[2] == pytest.approx((3.0, GAMMA, 3, 1))
    assert 3 not in t
    assert t[5] == pytest.approx((10.0, 0.0, 5, 2))
    assert set(t) == {0, 1, 2, 5}
    assert replay.next_serials[3] == -1


def test_a_cut_right_after_an_episode_start_leaves_nothing_behind():
    replay = ReplayBuffer(64, gamma=GAMMA, n_step=3, frame_shape=(2, 2, 1))
    replay.cut(0)  # nothing stored yet
    replay.begin_episode(0)
    replay.add(0, frame(0), 1)
    replay.cut(0)
    assert targets(replay) == {}
    assert not replay.can_sample()


def test_origins_survive_a_checkpoint():
    replay = ReplayBuffer(8, gamma=GAMMA, n_step=1, frame_shape=(2, 2, 1))
    replay.begin_episode(0)
    replay.add(0, frame(0), 1, origin=(1, 2, 3))
    state = replay.state_dict()
    back = ReplayBuffer(8, gamma=GAMMA, n_step=1, frame_shape=(2, 2, 1))
    back.load_state_dict(state)
    assert back.origins[0].tolist() == [1, 2, 3]
    del state["origins"]  # a checkpoint from before origins were kept
    back.load_state_dict(state)
    assert back.origins[0].tolist() == [-1, -1, -1]
