"""The city as PyBullet bodies in one physics client, and the UAVs' first-person cameras.

Nothing here simulates dynamics: motion and collisions are exact geometry (`world.motion`); PyBullet
holds the visual scene and renders it. Every call names this scene's physics client, so several
worlds can live in one process.
"""

from __future__ import annotations

import numpy as np

from world.bullet import pb
from world.city import City
from world.config import WorldConfig

HIDDEN = (0.0, 0.0, -1000.0)
"""Where bodies of finished UAVs wait, far below the ground and out of every camera's view."""
GROUND_RGBA = (0.36, 0.37, 0.39, 1.0)
ZONE_RGBA = (0.1, 0.75, 0.2, 1.0)
BEACON_RGBA = (0.95, 0.1, 0.1, 1.0)
UAV_RGBA = ((1.0, 0.85, 0.0, 1.0), (0.0, 0.9, 1.0, 1.0), (1.0, 0.3, 0.9, 1.0), (1.0, 1.0, 1.0, 1.0))
CAMERA_AHEAD_M = 0.75
"""The camera sits this far ahead of the UAV's centre, beyond its own rotors, looking forward (+x)."""
NEAR_M, FAR_M = 0.05, 400.0
LIGHT_DIRECTION = (-1.0, 0.4, 1.2)
"""Towards the sun: west, a little north, high. Given explicitly, because TinyRenderer's default light is
kept between calls and drifts, so that the same scene rendered twice could differ by a grey level."""


def prism_bodies(city: City, client: int) -> list[int]:
    """The city's prisms as one merged mesh body: walls and roofs (the footprints triangulated, concave ones
    included), each building coloured by its own texel of a one-row texture."""
    import os
    import tempfile

    import cv2

    from world.meshes import prism_mesh

    vertices, normals, uvs, indices = prism_mesh(city.footprints, city.box_max[:, 2])
    texels = np.clip(np.round(np.asarray(city.colours) * 255), 0, 255).astype(np.uint8)[None, :, ::-1]
    handle, path = tempfile.mkstemp(suffix=".png")
    os.close(handle)
    try:
        cv2.imwrite(path, texels)
        texture = pb.loadTexture(path, physicsClientId=client)
    finally:
        os.unlink(path)
    shape = pb.createVisualShape(pb.GEOM_MESH, vertices=vertices.tolist(), indices=indices.tolist(),
                                 normals=normals.tolist(), uvs=uvs.tolist(), physicsClientId=client)
    body = pb.createMultiBody(baseMass=0, baseVisualShapeIndex=shape, physicsClientId=client)
    pb.changeVisualShape(body, -1, textureUniqueId=texture, rgbaColor=[1, 1, 1, 1], physicsClientId=client)
    return [body]


class Scene:
    """PyBullet bodies for the ground, target zone, buildings, beacon and UAVs, and their cameras."""

    def __init__(self, config: WorldConfig, city: City) -> None:
        self.config = config
        self.client = pb.connect(pb.DIRECT)
        self._renderer = pb.ER_TINY_RENDERER
        if config.renderer == "egl":
            self._load_egl()
        self._build_static(city)
        self.beacon = self._beacon_body()
        self.uavs = [self._uav_body(UAV_RGBA[i % len(UAV_RGBA)]) for i in range(config.n_uavs)]
        self._projection = pb.computeProjectionMatrixFOV(
            config.fov_deg, 1.0, NEAR_M, FAR_M, physicsClientId=self.client
        )

    def _load_egl(self) -> None:
        import pkgutil

        egl = pkgutil.get_loader("eglRenderer")
        plugin = -1
        if egl is not None:
            plugin = pb.loadPlugin(egl.get_filename(), "_eglRendererPlugin", physicsClientId=self.client)
        if plugin < 0:
            pb.disconnect(physicsClientId=self.client)
            raise ValueError("renderer='egl' is not available on this machine: use renderer='tiny'")
        self._renderer = pb.ER_BULLET_HARDWARE_OPENGL

    def _box(self, lo: np.ndarray, hi: np.ndarray, rgba: tuple[float, ...]) -> int:
        half = (np.asarray(hi) - np.asarray(lo)) / 2.0
        shape = pb.createVisualShape(
            pb.GEOM_BOX, halfExtents=half.tolist(), rgbaColor=list(rgba), physicsClientId=self.client
        )
        centre = ((np.asarray(hi) + np.asarray(lo)) / 2.0).tolist()
        return pb.createMultiBody(
            baseMass=0, baseVisualShapeIndex=shape, basePosition=centre, physicsClientId=self.client
        )

    def _build_static(self, city: City) -> None:
        sx, sy = city.size_m
        margin = 60.0  # ground beyond the city's edge, so the horizon is not the void
        x0, y0, x1, y1 = city.target_zone
        self._ground = (tuple(city.size_m), tuple(city.target_zone))
        self._static = [self._box(np.array([-margin, -margin, -0.2]), np.array([sx + margin, sy + margin, 0.0]),
                                  GROUND_RGBA),
                        self._box(np.array([x0, y0, 0.0]), np.array([x1, y1, 0.05]), ZONE_RGBA)]
        self._buildings = self._building_bodies(city)

    def _building_bodies(self, city: City) -> list[int]:
        if city.footprints:
            return prism_bodies(city, self.client)
        return [self._box(lo, hi, (*rgb, 1.0)) for lo, hi, rgb in
                zip(city.box_min, city.box_max, city.colours, strict=True)]

    def set_city(self, city: City) -> None:
        """Replace the buildings by another city's (and the ground and zone, where its size or zone differ)."""
        for body in self._buildings:
            pb.removeBody(body, physicsClientId=self.client)
        if (tuple(city.size_m), tuple(city.target_zone)) != self._ground:
            for body in self._static:
                pb.removeBody(body, physicsClientId=self.client)
            self._build_static(city)
            return
        self._buildings = self._building_bodies(city)

    def _beacon_body(self) -> int:
        height = self.config.target_height_m
        shape = pb.createVisualShape(
            pb.GEOM_CYLINDER, radius=1.5, length=height, rgbaColor=list(BEACON_RGBA), physicsClientId=self.client
        )
        return pb.createMultiBody(
            baseMass=0, baseVisualShapeIndex=shape, basePosition=list(HIDDEN), physicsClientId=self.client
        )

    def _uav_body(self, rgba: tuple[float, ...]) -> int:
        """A quadrotor that shows up in other UAVs' cameras: a dark hull and four bright rotors."""
        arm = 0.45
        shapes = [pb.GEOM_BOX] + [pb.GEOM_CYLINDER] * 4
        offsets = [[0.0, 0.0, 0.0]] + [[sx * arm, sy * arm, 0.2] for sx in (-1, 1) for sy in (-1, 1)]
        shape = pb.createVisualShapeArray(
            shapeTypes=shapes,
            halfExtents=[[0.4, 0.4, 0.25]] + [[0, 0, 0]] * 4,
            radii=[0.0] + [0.25] * 4,
            lengths=[0.0] + [0.12] * 4,
            rgbaColors=[[0.08, 0.08, 0.1, 1.0]] + [list(rgba)] * 4,
            visualFramePositions=offsets,
            physicsClientId=self.client,
        )
        return pb.createMultiBody(
            baseMass=0, baseVisualShapeIndex=shape, basePosition=list(HIDDEN), physicsClientId=self.client
        )

    def place_uav(self, index: int, position: np.ndarray | tuple[float, float, float]) -> None:
        pb.resetBasePositionAndOrientation(
            self.uavs[index], list(map(float, position)), [0, 0, 0, 1], physicsClientId=self.client
        )

    def hide_uav(self, index: int) -> None:
        self.place_uav(index, HIDDEN)

    def place_target(self, xy: np.ndarray) -> None:
        position = [float(xy[0]), float(xy[1]), self.config.target_height_m / 2.0]
        pb.resetBasePositionAndOrientation(self.beacon, position, [0, 0, 0, 1], physicsClientId=self.client)

    def render_first_person(self, position: np.ndarray) -> np.ndarray:
        """The forward camera's RGB frame, (size, size, 3) uint8, from a UAV at `position`."""
        eye = [float(position[0]) + CAMERA_AHEAD_M, float(position[1]), float(position[2])]
        view = pb.computeViewMatrix(eye, [eye[0] + 1.0, eye[1], eye[2]], [0, 0, 1], physicsClientId=self.client)
        return self.render(view)

    def render(self, view: list[float], *, fast: bool = True) -> np.ndarray:
        """RGB frame for a view matrix. `fast=False` is PyBullet's default call (shadows and segmentation mask on)."""
        size = self.config.image_size
        if fast:
            _, _, rgba, _, _ = pb.getCameraImage(
                size,
                size,
                view,
                self._projection,
                shadow=0,
                lightDirection=list(LIGHT_DIRECTION),
                flags=pb.ER_NO_SEGMENTATION_MASK,
                renderer=self._renderer,
                physicsClientId=self.client,
            )
        else:
            # shadow=1 said explicitly: left out, PyBullet keeps the shadow setting of the previous call.
            _, _, rgba, _, _ = pb.getCameraImage(
                size, size, view, self._projection, shadow=1, physicsClientId=self.client
            )
        return np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(size, size, 4)[:, :, :3])

    def close(self) -> None:
        if self.client >= 0:
            pb.disconnect(physicsClientId=self.client)
            self.client = -1
