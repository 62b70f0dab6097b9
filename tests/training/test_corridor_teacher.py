"""The corridor teacher: east along rows that run clear to the target, for cities of any plan and real districts."""

from __future__ import annotations

import numpy as np

from swarm.fabric.actions import ACTION_NAMES
from training.metrics import EpisodeTally
from training.teacher import CorridorTeacher, RouteTeacher, StreetTeacher
from world import episode_seed, make_env
from world.motion import first_static_contact

FRONT, LEFT, RIGHT = (ACTION_NAMES.index(n) for n in ("front", "left", "right"))
DELTAS = {0: (0, 0, 1.6), 1: (0, 0, -1.6), 2: (4.0, 0, 0), 3: (-4.0, 0, 0), 4: (0, 4.0, 0), 5: (0, -4.0, 0),
          6: (0, 0, 0)}


def planned_pair(env, k: int, first: type, second: type) -> tuple[np.ndarray, np.ndarray, object, object]:
    """Episode ``episode_seed(6, k)``: UAV 0's take-off and the target, and two teachers of those classes from
    there, each with its corridors planned."""
    env.reset(seed=episode_seed(6, k))
    start, target = env.positions[0].copy(), np.asarray(env.target_xy)
    a, b = first(env.config, env.city, start), second(env.config, env.city, start)
    a.actions(start, target)
    b.actions(start, target)
    return start, target, a, b


def fly(scenario: str, episodes: int) -> tuple[float, int]:
    """Missions completed by the corridor teacher alone, and its moves into a building (none expected)."""
    env = make_env(scenario, max_steps=300)
    successes, into_buildings = 0, 0
    try:
        for k in range(episodes):
            env.reset(seed=episode_seed(21, k))
            teachers = {a: CorridorTeacher(env.config, env.city, env.positions[i])
                        for i, a in enumerate(env.possible_agents)}
            tally, step = EpisodeTally(), 0
            while env.agents:
                actions = {a: teachers[a].action(env.positions[int(a[4:])], env.target_xy) for a in env.agents}
                for agent, action in actions.items():
                    contact = first_static_contact(env.positions[int(agent[4:])], np.array(DELTAS[action]),
                                                   env.city, env.config.uav_radius_m)
                    into_buildings += contact is not None and contact.what == "building"
                _, rewards, terms, truncs, infos = env.step(actions)
                step += 1
                tally.add_step(rewards, terms, truncs, infos, step)
            successes += tally.success
    finally:
        env.close()
    return successes / episodes, into_buildings


def test_the_corridor_teacher_flies_real_districts_and_plans_without_a_street_plan():
    for scenario in ("helsinki-held-out", "plans-held-out"):
        success, into_buildings = fly(scenario, 6)
        assert success >= 0.75, (scenario, success)  # its failures are UAVs meeting: it never sees the others
        assert into_buildings == 0, scenario


def test_on_a_corridor_it_flies_east_and_in_the_strip_it_turns_north_to_the_next_one():
    env = make_env("s1-held-out")
    try:
        env.reset(seed=episode_seed(4, 0))
        start = env.positions[0].copy()
        corridor = CorridorTeacher(env.config, env.city, start)
        street = StreetTeacher(env.config, env.city, start)
        routes = RouteTeacher(env.config, env.city, start)
        target = np.asarray(env.target_xy)
        corridor.actions(start, target)  # plans the corridors
        seen = set()
        for j, y in enumerate(routes.ys):
            position = np.array([routes.xs[1], y, start[2]])
            if not routes.free[1, j] or position[0] >= corridor.strip_x:
                continue
            moves = corridor.actions(position, target)
            if corridor._corridor[1, j]:
                assert moves == (FRONT,)
            else:
                assert moves in ((LEFT,), (RIGHT,))
            seen.add(moves)
            if street.in_band(y):  # in s1's family a street through the blocks is a corridor
                assert corridor._corridor[1, j] or not np.isfinite(corridor._dist[corridor._target_column, j])
        assert seen >= {(FRONT,), (LEFT,)}
    finally:
        env.close()


def test_the_lattice_distances_are_those_of_a_plain_breadth_first_search():
    from collections import deque

    from training.teacher import MOVES

    env = make_env("helsinki-held-out")
    try:
        for k in range(3):
            env.reset(seed=episode_seed(5, k))
            teacher = RouteTeacher(env.config, env.city, env.positions[0])
            dist = teacher.distances(np.asarray(env.target_xy))
            expected = np.full(dist.shape, np.inf)
            queue = deque(zip(*np.nonzero(dist == 0), strict=True))
            for i, j in queue:
                expected[i, j] = 0
            nx, ny = dist.shape
            while queue:
                i, j = queue.popleft()
                for move, (_, di, dj) in enumerate(MOVES):
                    pi, pj = i - di, j - dj
                    if 0 <= pi < nx and 0 <= pj < ny and expected[pi, pj] == np.inf and teacher.edges[move][pi, pj]:
                        expected[pi, pj] = expected[i, j] + 1
                        queue.append((pi, pj))
            assert np.array_equal(dist, expected) and np.isfinite(dist).sum() > 500
            assert teacher.distances(np.asarray(env.target_xy)) is dist  # the same goal cells: computed once
    finally:
        env.close()


def test_the_slide_teacher_slides_north_to_the_next_corridor_where_the_corridor_teacher_goes_to_the_nearest():
    from training.teacher import SlideTeacher

    env = make_env("plans-held-out")
    differ = 0
    try:
        for k in range(4):
            start, target, corridor, slide = planned_pair(env, k, CorridorTeacher, SlideTeacher)
            r = slide.routes
            for i in range(r.free.shape[0]):
                for j in range(r.free.shape[1]):
                    position = np.array([r.xs[i], r.ys[j], start[2]])
                    if (not r.free[i, j] or position[0] < slide.strip_x or slide._corridor[i, j]
                            or position[0] >= target[0] - slide.approach_m):
                        continue
                    north = any(slide._corridor[i, jj] and r.free[i, j:jj + 1].all() for jj in range(j + 1, len(r.ys)))
                    moves = slide.actions(position, target)
                    slide.approaching = corridor.approaching = False
                    if north:
                        assert moves == (LEFT,), (k, i, j, moves)
                        differ += LEFT not in corridor.actions(position, target)
                        corridor.approaching = False
    finally:
        env.close()
    assert differ > 0  # somewhere the nearest corridor lies south, or west around a block, and the slide goes north


def test_the_either_teacher_flies_as_the_slide_teacher_and_labels_both_slides_and_east_where_they_hold():
    from swarm.commands.training_cmd import LAYERED as CLI_LAYERED
    from swarm.commands.training_cmd import TEACHER_NAMES
    from training.teacher import LAYERED, TEACHERS, EitherTeacher, SlideTeacher

    assert tuple(TEACHERS) == TEACHER_NAMES and LAYERED == CLI_LAYERED  # the CLI's choices are the teachers
    env = make_env("plans-held-out")
    both = east = 0
    try:
        for k in range(3):
            start, target, slide, either = planned_pair(env, k, SlideTeacher, EitherTeacher)
            r = either.routes
            for i in range(r.free.shape[0]):
                for j in range(r.free.shape[1]):
                    if not r.free[i, j]:
                        continue
                    position = np.array([r.xs[i], r.ys[j], start[2]])
                    moves, own = either.actions(position, target), slide.actions(position, target)
                    assert moves[0] == own[0], (k, i, j, moves, own)  # it flies as the slide teacher
                    assert set(own) <= set(moves)
                    if set(moves) - set(own):  # only off a corridor, by its two rules
                        assert not either._corridor[i, j] and set(moves) - set(own) <= {LEFT, RIGHT, FRONT}
                        if FRONT in moves:
                            assert either._to_corridor[i + 1, j] <= either._to_corridor[i, j] < np.inf
                        if {LEFT, RIGHT} <= set(moves):
                            assert any(either._corridor[i, jj] and r.free[i, j:jj + 1].all()
                                       for jj in range(j + 1, len(r.ys)))
                            assert any(either._corridor[i, jj] and r.free[i, jj:j + 1].all() for jj in range(j))
                        both += {LEFT, RIGHT} <= set(moves)
                        east += FRONT in moves and FRONT not in own
                    slide.approaching = either.approaching = False
    finally:
        env.close()
    assert both > 0 and east > 0  # both rules label somewhere


def test_the_sight_teacher_takes_a_street_clear_for_forty_metres_as_a_corridor():
    from training.teacher import SightTeacher, SlideTeacher

    env = make_env("helsinki-held-out")
    found = 0
    try:
        for k in range(3):
            start, target, slide, sight = planned_pair(env, k, SlideTeacher, SightTeacher)
            r, cells = sight.routes, sight.sight_cells
            assert (sight._corridor >= slide._corridor).all()  # every corridor of the slide teacher is one
            for i, j in zip(*np.nonzero(sight._corridor & ~slide._corridor), strict=True):
                assert r.edges[0][i, j]  # the way east is open, on a run that is clear 10 moves east from a cell
                first = i  # at or west of it, where the route is shorter from the far end
                while not (first + cells < r.free.shape[0] and r.edges[0][first:first + cells, j].all()
                           and sight._dist[first + cells, j] < sight._dist[first, j]):
                    first -= 1
                    assert first >= 0 and r.edges[0][first, j], (k, i, j)
                position = np.array([r.xs[i], r.ys[j], start[2]])
                if position[0] < target[0] - sight.approach_m:
                    assert sight.actions(position, target) == (FRONT,)
                    sight.approaching = False
                    found += 1
    finally:
        env.close()
    assert found > 0  # somewhere a street open for 40 m closes before the target's column


def fly_layered(scenario: str, name: str, episodes, on_move=None) -> tuple[int, int]:
    """Validation episodes ``episode_seed(1000003, k)`` flown by teacher ``name`` with a layer per UAV, stepped
    without frames (the teacher needs none); ``on_move(teacher, position, action, env)`` sees every move. Flights
    ended, and flights that arrived."""
    from training.teacher import make_teacher

    env = make_env(scenario, max_steps=300)
    arrived = flights = 0
    try:
        for k in episodes:
            env.reset(seed=episode_seed(1000003, k))
            teachers = {a: make_teacher(name, env.config, env.city, env.positions[i].copy(), layer_steps=1,
                                        index=i) for i, a in enumerate(env.possible_agents)}
            while env.agents:
                actions = {}
                for a in env.agents:
                    teacher, position = teachers[a], env.positions[env.possible_agents.index(a)]
                    actions[a] = teacher.action(position, env.target_xy)
                    if on_move is not None:
                        on_move(teacher, position, actions[a], env)
                acted, _, terms, truncs, infos = env.advance(actions)
                for agent in acted:
                    if terms[agent] or truncs[agent]:
                        flights += 1
                        arrived += infos[agent]["outcome"] == "arrived"
    finally:
        env.close()
    return flights, arrived


def test_the_sight_teacher_completes_missions_without_turning_back_into_a_closed_street():
    flights, arrived = fly_layered("plans-validation", "sight", range(4))
    assert flights == 12 and arrived == 12  # without the leading rule, a UAV of episodes 1 and 3 looped in a street


def test_the_look_teacher_flies_by_its_view_and_completes_missions_where_a_bare_view_rule_loops():
    """The look teacher's moves away from the target follow from what its camera would show: it flies east
    where the way ahead is clear for 12 m, and slides towards the nearer end of what blocks it. Episodes 1, 4 and
    7 of the validation plans hold the places where a rule of the view alone goes to and fro (north, south,
    north; or east, west, east in a pocket): it holds a slide and leaves a pocket by its route, and every UAV
    arrives, never moving into a building."""
    from training.teacher import LookTeacher

    reasons: dict[str, int] = {}
    into_buildings = 0

    def check(teacher: LookTeacher, position: np.ndarray, action: int, env) -> None:
        nonlocal into_buildings
        reasons[teacher.reason] = reasons.get(teacher.reason, 0) + 1
        if teacher.reason == "open":
            assert teacher.clear(position, (1.0, 0.0), teacher.look_m) >= teacher.open_m
        contact = first_static_contact(position, np.array(DELTAS[action]), env.city, env.config.uav_radius_m)
        into_buildings += contact is not None and contact.what == "building"

    flights, arrived = fly_layered("plans-validation-cam150", "look", (1, 4, 7), check)
    assert flights == 9 and arrived == 9 and into_buildings == 0
    assert set(reasons) <= set(LookTeacher.REASONS)
    moves = sum(reasons.values())
    by_view = reasons.get("open", 0) + reasons.get("end in view", 0)
    assert reasons.get("held", 0) > 0 and reasons.get("pocket", 0) > 0  # these episodes need both rules, ...
    # ... more than most (over 10 validation episodes: 3 % of the moves; here 7 %)
    assert by_view >= 0.6 * moves and reasons.get("held", 0) + reasons.get("pocket", 0) <= 0.1 * moves


def test_the_look_teachers_rays_stay_inside_the_cameras_view():
    from training.teacher import LookTeacher

    for scenario, fov in (("plans-validation-cam150", 150.0), ("plans-validation", 90.0)):
        env = make_env(scenario)
        try:
            env.reset(seed=0)
            assert env.config.fov_deg == fov
            teacher = LookTeacher(env.config, env.city, env.positions[0].copy())
            angles = np.degrees(np.arctan2(teacher.fan[:, 1], teacher.fan[:, 0]))
            assert angles.min() > 0 and angles.max() < fov / 2 and len(angles) >= 8
        finally:
            env.close()


def test_the_look_teacher_holds_the_slide_the_uav_flew_not_the_one_it_said():
    """In DAgger the student flies against the teacher's label at times. A held slide must then be the one the UAV
    flew (its last frames show it), not the teacher's own earlier choice: after a slide flown against the label,
    the next slide the teacher labels (the way ahead still blocked, the flown side still clear) is the flown one."""
    from training.teacher import LATTICE, LEFT, RIGHT, make_teacher

    env = make_env("plans-validation-cam150", max_steps=300)
    rng = np.random.default_rng(5)
    followed = 0
    try:
        for k in (1, 4, 7):
            env.reset(seed=episode_seed(1000003, k))
            teachers = {a: make_teacher("look", env.config, env.city, env.positions[i].copy(), layer_steps=1,
                                        index=i) for i, a in enumerate(env.possible_agents)}
            against: dict[str, int] = {}  # the side each UAV flew against its last label
            while env.agents:
                actions = {}
                for a in env.agents:
                    teacher, position = teachers[a], env.positions[env.possible_agents.index(a)]
                    said = teacher.actions(position, env.target_xy)
                    flown_side = against.pop(a, None)
                    sliding = said[0] in (LEFT, RIGHT) and teacher.reason in ("held", "end in view")
                    if (flown_side is not None and sliding
                            and teacher.clear(position, LATTICE[flown_side], teacher.step) >= teacher.step):
                        assert said[0] == flown_side
                        followed += 1
                    move = said[0]
                    other = {LEFT: RIGHT, RIGHT: LEFT}.get(move)
                    if other is not None and rng.random() < 0.3 and \
                            teacher.clear(position, LATTICE[other], teacher.step) >= teacher.step:
                        move = against[a] = other  # a student flying the other way along the block
                    teacher.flown(move)
                    actions[a] = move
                env.advance(actions)
    finally:
        env.close()
    assert followed >= 5
