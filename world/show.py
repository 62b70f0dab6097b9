"""Pictures of a world: a top-down map of the city and each UAV's first-person view at the start."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from world.city import City
from world.env import UavCityEnv


def draw_map(
    city: City,
    starts: np.ndarray,
    target_xy: np.ndarray,
    out: Path,
    title: str = "",
    trails: dict[str, np.ndarray] | None = None,
    target_trail: np.ndarray | None = None,
) -> Path:
    """Top-down map: buildings shaded by height, the green zone, the target, starts and optional trails."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon, Rectangle

    fig, ax = plt.subplots(figsize=(7.5, 8.0), dpi=110)
    sx, sy = city.size_m
    ax.add_patch(Rectangle((0, 0), sx, sy, facecolor="#5c5e63", edgecolor="black", zorder=0))
    x0, y0, x1, y1 = city.target_zone
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, facecolor="#1abf33", alpha=0.8, zorder=1, label="target zone"))
    heights = city.box_max[:, 2]
    norm = matplotlib.colors.Normalize(vmin=0.0, vmax=float(max(heights.max(initial=1.0), city.ceiling_m)))
    cmap = matplotlib.colormaps["viridis"]
    for k, (lo, hi, kind) in enumerate(zip(city.box_min, city.box_max, city.kinds, strict=True)):
        hatch = "//" if kind == "villa" else None
        shape = (Polygon(city.footprints[k], closed=True) if city.footprints else
                 Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1]))
        shape.set(facecolor=cmap(norm(hi[2])), edgecolor="white" if kind != "villa" else "black", linewidth=0.6,
                  hatch=hatch, zorder=2)
        ax.add_patch(shape)
    sm = matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap)
    bar = fig.colorbar(sm, ax=ax, fraction=0.046, pad=0.04)
    bar.set_label(f"building height (m); red line: the ceiling, {city.ceiling_m:g} m")
    bar.ax.axhline(city.ceiling_m, color="red", linewidth=2)
    if target_trail is not None and len(target_trail):
        ax.plot(target_trail[:, 0], target_trail[:, 1], color="red", linewidth=1, alpha=0.6, zorder=3)
    colours = ["#ffd900", "#00e5ff", "#ff4de6", "#ffffff"]
    for name, trail in (trails or {}).items():
        i = int(name.rsplit("_", 1)[-1])
        ax.plot(trail[:, 0], trail[:, 1], color=colours[i % len(colours)], linewidth=1.8, zorder=4)
    for i, start in enumerate(starts):
        ax.scatter(
            start[0],
            start[1],
            s=60,
            marker="^",
            color=colours[i % len(colours)],
            edgecolor="black",
            zorder=5,
            label=f"uav_{i} start",
        )
    ax.scatter(
        target_xy[0],
        target_xy[1],
        s=80,
        marker="o",
        color="red",
        edgecolor="white",
        zorder=5,
        label="target (moves along the zone)",
    )
    ax.add_patch(Rectangle((0, 0), 0, 0, facecolor="none", edgecolor="black", hatch="//",
                           label="villa (below the ceiling: can be overflown)"))
    ax.set_xlim(-2, sx + 2)
    ax.set_ylim(-2, sy + 2)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m) - cameras look this way")
    ax.set_ylabel("y (m)")
    ax.set_title(title or "city, top down", fontsize=9)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, fontsize=7)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def write_views(env: UavCityEnv, observations: dict[str, np.ndarray], out_dir: Path, scale: int = 4) -> list[Path]:
    """Each UAV's camera frame as a PNG at its true size, plus one enlarged strip of all of them."""
    paths = []
    for agent, frame in observations.items():
        path = out_dir / f"{env.config.scenario}_{agent}_view.png"
        cv2.imwrite(str(path), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        paths.append(path)
    strip = np.concatenate([observations[a] for a in observations], axis=1)
    big = cv2.resize(strip, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    path = out_dir / f"{env.config.scenario}_views_x{scale}.png"
    cv2.imwrite(str(path), cv2.cvtColor(big, cv2.COLOR_RGB2BGR))
    paths.append(path)
    return paths


def show(env: UavCityEnv, out_dir: Path, seed: int = 0) -> list[Path]:
    """The map and the start views of a world, written under out_dir; returns the files written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    observations, _ = env.reset(seed=seed)
    title = f"scenario {env.config.scenario}: {env.config.description}"
    paths = [draw_map(env.city, env.positions, env.target_xy, out_dir / f"{env.config.scenario}_map.png", title)]
    paths.extend(write_views(env, observations, out_dir))
    return paths
