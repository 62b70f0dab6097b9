"""`swarm replay`: a recording as a video or as a summary picture of the trails.

- Video (opencv): one frame per world step (each ``world/target`` message ends a step): every UAV's camera
  side by side, enlarged, and a top-down map of the city with the UAVs' trails and the moving target.
- Summary picture: one episode's trails on the map of the city (`world.show.draw_map`).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from swarm.fabric import codec
from swarm.recording.inspection import require_codec, require_recording
from swarm.recording.mcap_io import ReadStatus, RecordedMessage, read_messages, read_metadata
from swarm.recording.schemas import CODEC_ENCODING, parse_key

_MARGIN_PX = 6
_TEXT = (255, 255, 255)


def recorded_world_config(path: Path) -> Any:
    """The WorldConfig of a recording (from the world's world_start, else the recorder's scenario)."""
    from world import WorldConfig

    metadata = read_metadata(path)
    for source in ("world_config.world_start", "world_config.scenario"):
        if source in metadata:
            return WorldConfig().replace(**json.loads(metadata[source]["world_config"]))
    raise ValueError(
        f"{path} holds no world config (no world_start event was recorded and no --scenario "
        "was given to the recorder), so the city cannot be drawn"
    )


def _uav_colours_bgr(n: int) -> list[tuple[int, int, int]]:
    from world.scene import UAV_RGBA

    return [tuple(int(255 * c) for c in reversed(UAV_RGBA[i % len(UAV_RGBA)][:3])) for i in range(n)]


class MapCanvas:
    """A top-down map of a city drawn once with opencv; trails and markers are drawn on copies of it."""

    def __init__(self, city: Any, height_px: int) -> None:
        import cv2

        sx, sy = city.size_m
        self.city = city
        self.scale = (height_px - 2 * _MARGIN_PX) / sy
        width_px = int(round(sx * self.scale)) + 2 * _MARGIN_PX
        self.size = (width_px + width_px % 2, height_px)
        image = np.full((height_px, self.size[0], 3), 30, dtype=np.uint8)
        cv2.rectangle(image, self.pixel((0, 0)), self.pixel((sx, sy)), (99, 94, 92), thickness=-1)
        x0, y0, x1, y1 = city.target_zone
        cv2.rectangle(image, self.pixel((x0, y0)), self.pixel((x1, y1)), (51, 191, 26), thickness=-1)
        for k, (lo, hi, colour, kind) in enumerate(zip(city.box_min, city.box_max, city.colours, city.kinds,
                                                        strict=True)):
            bgr = tuple(int(255 * c) for c in reversed(colour[:3]))
            if city.footprints:  # a real district's footprint polygon
                outline = np.array([self.pixel(p) for p in city.footprints[k]], dtype=np.int32)
                cv2.fillPoly(image, [outline], bgr)
                if kind == "villa":
                    cv2.polylines(image, [outline], True, (0, 0, 0), thickness=1)
                continue
            cv2.rectangle(image, self.pixel(lo[:2]), self.pixel(hi[:2]), bgr, thickness=-1)
            if kind == "villa":
                # Villas can be overflown: outlined in black so they read differently from tall buildings.
                cv2.rectangle(image, self.pixel(lo[:2]), self.pixel(hi[:2]), (0, 0, 0), thickness=1)
        self.background = image

    def pixel(self, xy: Any) -> tuple[int, int]:
        """Image coordinates of a world (x, y): x to the right, y (north) up."""
        _, sy = self.city.size_m
        return (
            int(round(_MARGIN_PX + float(xy[0]) * self.scale)),
            int(round(_MARGIN_PX + (sy - float(xy[1])) * self.scale)),
        )

    def draw(self, trails: dict[int, list], target_trail: list, colours: list[tuple[int, int, int]]) -> np.ndarray:
        import cv2

        image = self.background.copy()
        if len(target_trail) > 1:
            points = np.array([self.pixel(p) for p in target_trail], dtype=np.int32)
            cv2.polylines(image, [points], False, (40, 40, 230), 1, cv2.LINE_AA)
        for uav, trail in sorted(trails.items()):
            colour = colours[uav % len(colours)]
            points = np.array([self.pixel(p) for p in trail], dtype=np.int32)
            if len(points) > 1:
                cv2.polylines(image, [points], False, colour, 2, cv2.LINE_AA)
            if len(points):
                cv2.circle(image, tuple(points[-1]), 4, colour, -1, cv2.LINE_AA)
        if target_trail:
            cv2.circle(image, self.pixel(target_trail[-1]), 5, (40, 40, 230), -1, cv2.LINE_AA)
        return image


@dataclass
class _Step:
    """What the video shows at one world step; an episode's trails stay valid after the next episode starts."""

    episode: int = -1
    step: int = 0
    frames: dict[int, np.ndarray] = dataclasses.field(default_factory=dict)
    rewards: dict[int, float] = dataclasses.field(default_factory=dict)
    outcomes: dict[int, str] = dataclasses.field(default_factory=dict)
    trails: dict[int, list] = dataclasses.field(default_factory=dict)
    target_trail: list = dataclasses.field(default_factory=list)
    ends: dict[int, dict[str, Any]] = dataclasses.field(default_factory=dict)
    """The episode_end event of each episode that ended so far."""
    cities: dict[int, int] = dataclasses.field(default_factory=dict)
    """Episode -> the city it flew, where the world's poses say (worlds that draw a city per episode)."""
    undecodable: int = 0
    """Recorded observations this software's codec cannot decode (their camera panel stays as it was)."""

    def start_episode(self, episode: int) -> None:
        if episode != self.episode:
            self.episode = episode
            self.outcomes, self.trails, self.target_trail = {}, {}, []


def _xy(values: Any) -> tuple[float, float]:
    return float(values[0]), float(values[1])


def _world_body(item: RecordedMessage) -> dict[str, Any] | None:
    try:
        body = json.loads(item.data)["body"]
    except (ValueError, KeyError, TypeError):
        return None
    return body if isinstance(body, dict) else None


def _steps(path: Path, run: str, state: _Step) -> Iterator[_Step]:
    """Update ``state`` from the recording in file order, and yield it after each world step."""
    for item in read_messages(path, ReadStatus()):
        if not isinstance(item, RecordedMessage):
            continue
        parsed = parse_key(item.topic, run)
        if parsed is None:
            continue
        area, uav, name = parsed
        if area == "uav" and name == "obs" and item.message_encoding == CODEC_ENCODING:
            try:
                msg = codec.decode_observation(item.data)
            except codec.DecodeError:
                state.undecodable += 1
                continue
            state.start_episode(msg.episode)
            state.frames[uav] = msg.frame
            state.rewards[uav] = msg.reward
            continue
        if area != "world":
            continue
        body = _world_body(item)
        if body is None or not isinstance(body.get("episode"), int):
            continue
        try:
            if name == "poses":
                state.start_episode(body["episode"])
                if isinstance(body.get("city_seed"), int):
                    state.cities[body["episode"]] = body["city_seed"]
                for agent, position in body["uavs"].items():
                    state.trails.setdefault(int(agent.removeprefix("uav_")), []).append(_xy(position))
            elif name == "events" and body.get("event") == "uav_done":
                state.outcomes[int(body["uav"])] = str(body.get("outcome"))
            elif name == "events" and body.get("event") == "episode_end":
                state.ends[body["episode"]] = body
            elif name == "target":
                state.start_episode(body["episode"])
                state.step = int(body.get("step", 0))
                state.target_trail.append(_xy(body["xy"]))
                yield state
        except (KeyError, TypeError, ValueError, AttributeError):
            # A body the recorder kept as it came but that does not say what the video needs: skipped.
            continue


def _label(image: np.ndarray, text: str, origin: tuple[int, int], colour: tuple[int, int, int]) -> None:
    """Text on a dark band, readable over any camera frame."""
    import cv2

    (width, height), baseline = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
    x, y = origin
    cv2.rectangle(image, (x - 3, y - height - 3), (x + width + 3, y + baseline), (0, 0, 0), thickness=-1)
    cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)


def write_video(path: Path, out: Path, *, fps: float = 10.0, scale: int = 4) -> dict[str, Any]:
    """An mp4 of the recording, one frame per world step; returns what it wrote."""
    import cv2

    meta = require_recording(path)
    require_codec(meta, path)
    if not fps > 0 or scale < 1:
        raise ValueError(f"fps={fps!r} and scale={scale!r} are out of range: fps > 0 and scale >= 1 are allowed")
    from world import generate_city

    config = recorded_world_config(path)
    n = config.n_uavs
    side = config.image_size * scale
    canvas = MapCanvas(generate_city(config), side)
    colours = _uav_colours_bgr(n)
    width, height = side * n + canvas.size[0], side
    out.parent.mkdir(parents=True, exist_ok=True)
    video = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    if not video.isOpened():
        raise ValueError(f"opencv cannot write an mp4 video to {out}")
    blank = np.zeros((side, side, 3), dtype=np.uint8)
    frames = 0
    state = _Step()
    canvas_city = config.city_seed
    try:
        for _ in _steps(path, meta["run"], state):
            city = state.cities.get(state.episode, canvas_city)
            if city != canvas_city:  # a world that draws a city per episode: the map follows
                canvas, canvas_city = MapCanvas(generate_city(config.replace(city_seed=city)), side), city
            panels = []
            for i in range(n):
                frame = state.frames.get(i)
                panel = (
                    blank.copy()
                    if frame is None
                    else cv2.resize(
                        cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), (side, side), interpolation=cv2.INTER_NEAREST
                    )
                )
                label = f"uav_{i} r={state.rewards.get(i, 0.0):+.2f} {state.outcomes.get(i, '')}"
                _label(panel, label, (6, 18), colours[i])
                panels.append(panel)
            panels.append(canvas.draw(state.trails, state.target_trail, colours))
            image = np.concatenate(panels, axis=1)
            _label(image, f"episode {state.episode} step {state.step}", (6, height - 8), _TEXT)
            video.write(image)
            frames += 1
    finally:
        video.release()
    if frames == 0:
        out.unlink(missing_ok=True)
        raise ValueError(f"{path} holds no world steps (no world/target messages): nothing to put in a video")
    return {
        "video": str(out),
        "frames": frames,
        "width": width,
        "height": height,
        "fps": fps,
        "undecodable": state.undecodable,
    }


@dataclass(frozen=True)
class EpisodePaths:
    """The recorded trails of one episode: each UAV's xy positions, step by step, and the target's."""

    run: str
    episode: int
    trails: dict[int, np.ndarray]
    """UAV index -> (steps + 1, 2) positions, the start included."""
    target: np.ndarray
    """(steps, 2) target positions."""
    end: dict[str, Any] | None
    """The episode_end event (success, outcomes, steps), or None if the recording stops before the end."""
    city_seed: int | None = None
    """The city the episode flew, where the recording says (None: the recorded config's ``city_seed``)."""

    @property
    def steps(self) -> int:
        """Steps recorded: the longest trail's, its start not counted."""
        return max((len(points) - 1 for points in self.trails.values()), default=0)

    @property
    def verdict(self) -> str:
        return "not ended" if self.end is None else ("success" if self.end.get("success") else "failure")

    def outcome(self, uav: int) -> str:
        return "" if self.end is None else str(self.end.get("outcomes", {}).get(f"uav_{uav}", ""))


def episode_paths(path: Path, *, episode: int | None = None) -> EpisodePaths:
    """The trails of one recorded episode (the last one that ended unless ``episode`` is given)."""
    meta = require_recording(path)
    trails: dict[int, dict[int, list]] = {}
    targets: dict[int, list] = {}
    ends: dict[int, dict[str, Any]] = {}
    cities: dict[int, int] = {}
    for state in _steps(path, meta["run"], _Step()):
        # References, not copies: the generator starts new containers for each episode.
        trails[state.episode], targets[state.episode], ends = state.trails, state.target_trail, state.ends
        cities = state.cities
    trails = {k: v for k, v in trails.items() if v}
    if not trails:
        raise ValueError(f"{path} holds no UAV poses: no trails to draw")
    if episode is None:
        ended = [k for k in ends if k in trails]
        episode = max(ended) if ended else max(trails)
    if episode not in trails:
        raise ValueError(f"episode {episode} has no poses in {path}; episodes with poses: {sorted(trails)}")
    return EpisodePaths(
        run=meta["run"],
        episode=episode,
        trails={i: np.array(points) for i, points in sorted(trails[episode].items())},
        target=np.array(targets[episode]),
        end=ends.get(episode),
        city_seed=cities.get(episode),
    )


def waypoints(points: np.ndarray) -> np.ndarray:
    """The corners of a path: its start, each point where the direction of travel changes, and its end.

    Steps that do not move (hover, or a vertical move seen from above) are dropped first.
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) < 2:
        return points
    moves = np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-6
    kept = points[np.concatenate([[True], moves])]
    if len(kept) < 3:
        return kept
    steps = np.diff(kept, axis=0)
    headings = steps / np.linalg.norm(steps, axis=1, keepdims=True)
    turns = np.flatnonzero(np.linalg.norm(np.diff(headings, axis=0), axis=1) > 1e-6) + 1
    return kept[np.concatenate([[0], turns, [len(kept) - 1]])]


def path_lines(paths: EpisodePaths) -> list[str]:
    """One line per UAV: outcome, length flown (horizontal) and the path's corners."""
    lines = []
    for uav, points in paths.trails.items():
        length = float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum()) if len(points) > 1 else 0.0
        corners = " -> ".join(f"({x:.0f},{y:.0f})" for x, y in waypoints(points))
        outcome = paths.outcome(uav) or "flying"
        lines.append(f"uav_{uav}: {outcome} after {len(points) - 1} steps, {length:.0f} m: {corners}")
    return lines


def write_summary_png(path: Path, out: Path, *, episode: int | None = None) -> dict[str, Any]:
    """One episode's trails on the city map (the last ended episode unless ``episode`` is given)."""
    from world import generate_city
    from world.show import draw_map

    paths = episode_paths(path, episode=episode)
    config = recorded_world_config(path)
    if paths.city_seed is not None:
        config = config.replace(city_seed=paths.city_seed)
    # Where each UAV took off this episode (drawn per episode with a start region), else the configured starts.
    starts = np.array(config.starts, dtype=np.float64)
    for i, points in paths.trails.items():
        if i < len(starts) and len(points):
            starts[i, :2] = points[0]
    end = paths.end
    outcomes = "" if end is None else ", ".join(f"{k}={v}" for k, v in sorted(end.get("outcomes", {}).items()))
    city = f" (city {paths.city_seed})" if paths.city_seed is not None else ""
    title = f"run {paths.run} episode {paths.episode}{city}: {paths.verdict}" + (f"\n{outcomes}" if outcomes else "")
    draw_map(
        generate_city(config),
        starts,
        paths.target[-1],
        out,
        title,
        trails={f"uav_{i}": points for i, points in paths.trails.items()},
        target_trail=paths.target,
    )
    return {
        "png": str(out),
        "episode": paths.episode,
        "outcome": paths.verdict,
        # Steps of the episode, as launch and inspect count them (a trail holds its start and one point per step).
        "steps": int(end["steps"]) if end and isinstance(end.get("steps"), int) else paths.steps,
        "paths": path_lines(paths),
    }
