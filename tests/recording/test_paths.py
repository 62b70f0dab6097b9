"""Paths printed at the end of a fly session: the corners of each UAV's recorded trail."""

from __future__ import annotations

import numpy as np

from swarm.recording.render import EpisodePaths, path_lines, waypoints


def test_waypoints_keep_the_start_each_turn_and_the_end():
    east = [(8.0 + 4 * k, 40.0) for k in range(4)]  # 8 -> 20
    north = [(20.0, 40.0 + 4 * k) for k in range(1, 3)]  # 44, 48
    hover = [(20.0, 48.0)] * 3
    back_east = [(24.0, 48.0), (28.0, 48.0)]
    points = np.array(east + north + hover + back_east)
    assert waypoints(points).tolist() == [[8, 40], [20, 40], [20, 48], [28, 48]]
    assert waypoints(np.array([(1.0, 2.0)])).tolist() == [[1, 2]]
    assert waypoints(np.array([(1.0, 2.0)] * 4)).tolist() == [[1, 2]]
    # A reversal is a turn too.
    assert waypoints(np.array([(0.0, 0), (4, 0), (0, 0)])).tolist() == [[0, 0], [4, 0], [0, 0]]


def test_path_lines_give_outcome_steps_length_and_corners():
    trail = np.array([(8.0, 40.0), (12.0, 40.0), (12.0, 40.0), (12.0, 44.0)])
    paths = EpisodePaths(run="r", episode=3, trails={0: trail, 1: trail[:2]}, target=np.zeros((3, 2)),
                         end={"success": False, "outcomes": {"uav_0": "arrived"}})
    assert paths.verdict == "failure"
    assert path_lines(paths) == [
        "uav_0: arrived after 3 steps, 8 m: (8,40) -> (12,40) -> (12,44)",
        "uav_1: flying after 1 steps, 4 m: (8,40) -> (12,40)",
    ]
