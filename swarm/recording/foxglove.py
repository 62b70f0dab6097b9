"""Foxglove's well-known message types: schemas and builders for what the recorder writes.

Foxglove recognises a channel by its schema name (``foxglove.RawImage`` ...). Camera frames are written in the
``protobuf`` encoding (the schemas are foxglove-sdk's FileDescriptorSets), so a frame's pixels go into the message
as they are, with a few bytes of header; in the ``json`` encoding (``jsonschema`` schemas) a frame's pixels are a
base64 string, a third longer and slower to build, which the live view still serves. The other types are JSON.
Only the types the recorder uses are here: RawImage, CompressedImage, FrameTransform and SceneUpdate (cubes,
spheres and cylinders). JSON times are ``{sec, nsec}``.

Image formats (``IMAGE_FORMATS``), all lossless:

    raw       foxglove.RawImage rgb8          protobuf   the recorder's default
    png       foxglove.CompressedImage png    protobuf
    raw-json  foxglove.RawImage rgb8          json       the live view's (a client without protobuf support reads it)
"""

from __future__ import annotations

import base64
import json
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

IMAGE_FORMATS = ("raw", "png", "raw-json")
"""Camera channel types (see the module's table)."""
IMAGE_ENCODINGS = {"raw": "protobuf", "png": "protobuf", "raw-json": "json"}
"""The message encoding of each image format's channel."""

WORLD_FRAME = "world"
TARGET_FRAME = "target"


def uav_frame(uav: int) -> str:
    """Frame id of UAV ``uav``'s body and camera."""
    return f"uav_{uav}"


# --- JSON schemas ------------------------------------------------------------------------------------


def _number(description: str) -> dict[str, Any]:
    return {"type": "number", "description": description}


def _object(title: str, description: str, properties: dict[str, Any]) -> dict[str, Any]:
    return {
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": list(properties),
    }


def _time(description: str) -> dict[str, Any]:
    return {
        "type": "object",
        "title": "time",
        "description": description,
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
        },
    }


def _duration(description: str) -> dict[str, Any]:
    return {
        "type": "object",
        "title": "duration",
        "description": description,
        "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
    }


def _vector3(description: str) -> dict[str, Any]:
    return _object("foxglove.Vector3", description, {axis: _number(f"{axis} length") for axis in "xyz"})


def _quaternion(description: str) -> dict[str, Any]:
    return _object("foxglove.Quaternion", description, {part: _number(f"{part} value") for part in "xyzw"})


def _pose(description: str) -> dict[str, Any]:
    return _object(
        "foxglove.Pose",
        description,
        {"position": _vector3("Position in 3D space"), "orientation": _quaternion("Orientation in 3D space")},
    )


def _color(description: str) -> dict[str, Any]:
    return _object("foxglove.Color", description, {c: _number(f"{c} value between 0 and 1") for c in "rgba"})


def _primitive(title: str, description: str, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    properties = {"pose": _pose("Pose of the primitive's centre"), "size": _vector3("Size along each axis")}
    properties.update(extra or {})
    properties["color"] = _color("Colour of the primitive")
    return {"type": "array", "items": _object(title, description, properties)}


def _any_array(description: str) -> dict[str, Any]:
    return {"type": "array", "items": {"type": "object"}, "description": description}


RAW_IMAGE_SCHEMA = {
    "title": "foxglove.RawImage",
    "description": "A raw image",
    "type": "object",
    "properties": {
        "timestamp": _time("Timestamp of the image"),
        "frame_id": {"type": "string", "description": "Frame of reference of the camera"},
        "width": {"type": "integer", "minimum": 0, "description": "Image width in pixels"},
        "height": {"type": "integer", "minimum": 0, "description": "Image height in pixels"},
        "encoding": {"type": "string", "description": "Pixel encoding (rgb8 here)"},
        "step": {"type": "integer", "minimum": 0, "description": "Bytes per row"},
        "data": {"type": "string", "contentEncoding": "base64", "description": "Pixel data"},
    },
}

COMPRESSED_IMAGE_SCHEMA = {
    "title": "foxglove.CompressedImage",
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": _time("Timestamp of the image"),
        "frame_id": {"type": "string", "description": "Frame of reference of the camera"},
        "data": {"type": "string", "contentEncoding": "base64", "description": "Compressed image data"},
        "format": {"type": "string", "description": "Image format (png here)"},
    },
}

FRAME_TRANSFORM_SCHEMA = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "type": "object",
    "properties": {
        "timestamp": _time("Timestamp of the transform"),
        "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
        "child_frame_id": {"type": "string", "description": "Name of the child frame"},
        "translation": _vector3("Translation component of the transform"),
        "rotation": _quaternion("Rotation component of the transform"),
    },
}

SCENE_UPDATE_SCHEMA = {
    "title": "foxglove.SceneUpdate",
    "description": "An update to the entities displayed in a 3D scene",
    "type": "object",
    "properties": {
        "deletions": {
            "type": "array",
            "items": {
                "title": "foxglove.SceneEntityDeletion",
                "type": "object",
                "properties": {
                    "timestamp": _time("Timestamp of the deletion"),
                    "type": {"type": "integer", "description": "0: the entity with id; 1: all entities"},
                    "id": {"type": "string", "description": "Identifier of the entity to delete"},
                },
            },
            "description": "Scene entities to delete",
        },
        "entities": {
            "type": "array",
            "description": "Scene entities to add or replace",
            "items": {
                "title": "foxglove.SceneEntity",
                "description": "A visual element in a 3D scene",
                "type": "object",
                "properties": {
                    "timestamp": _time("Timestamp of the entity"),
                    "frame_id": {"type": "string", "description": "Frame of reference"},
                    "id": {"type": "string", "description": "Identifier; a later entity with the same id replaces it"},
                    "lifetime": _duration("How long the entity stays; zero means until replaced or deleted"),
                    "frame_locked": {"type": "boolean", "description": "Whether the entity follows its frame"},
                    "metadata": {
                        "type": "array",
                        "items": _object(
                            "foxglove.KeyValuePair",
                            "A key with its value",
                            {"key": {"type": "string"}, "value": {"type": "string"}},
                        ),
                    },
                    "arrows": _any_array("Arrow primitives (unused)"),
                    "cubes": _primitive("foxglove.CubePrimitive", "A cube or rectangular prism"),
                    "spheres": _primitive("foxglove.SpherePrimitive", "A sphere or ellipsoid"),
                    "cylinders": _primitive(
                        "foxglove.CylinderPrimitive",
                        "A cylinder, elliptic cylinder or truncated cone",
                        {
                            "bottom_scale": _number("Radius scale of the bottom face"),
                            "top_scale": _number("Radius scale of the top face"),
                        },
                    ),
                    "lines": _any_array("Line primitives (unused)"),
                    "triangles": _any_array("Triangle list primitives: the buildings of real districts"),
                    "texts": _any_array("Text primitives (unused)"),
                    "models": _any_array("Model primitives (unused)"),
                },
            },
        },
    },
}


def schema_bytes(schema: dict[str, Any]) -> bytes:
    """A JSON schema as the bytes of an MCAP schema record."""
    return json.dumps(schema, separators=(",", ":")).encode("utf-8")


# --- messages ----------------------------------------------------------------------------------------


def stamp(time_ns: int) -> dict[str, int]:
    """A Foxglove time from nanoseconds since the epoch."""
    sec, nsec = divmod(int(time_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def encode(message: dict[str, Any]) -> bytes:
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode("utf-8")


def _rgb8(frame: np.ndarray) -> tuple[int, int]:
    """(height, width) of an RGB uint8 H x W x 3 frame; ValueError for any other array."""
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"expected an RGB uint8 frame, got {frame.dtype} {frame.shape}")
    return frame.shape[0], frame.shape[1]


def raw_image(frame: np.ndarray, frame_id: str, time_ns: int) -> dict[str, Any]:
    """A foxglove.RawImage of an RGB uint8 H x W x 3 frame, as a JSON object."""
    height, width = _rgb8(frame)
    return {
        "timestamp": stamp(time_ns),
        "frame_id": frame_id,
        "width": width,
        "height": height,
        "encoding": "rgb8",
        "step": width * 3,
        "data": base64.b64encode(np.ascontiguousarray(frame).tobytes()).decode("ascii"),
    }


def raw_image_json(frame: np.ndarray, frame_id: str, time_ns: int) -> bytes:
    """``encode(raw_image(...))``, byte for byte, without building the object: the base64 pixels are joined as they
    are, since they need no JSON escaping."""
    height, width = _rgb8(frame)
    sec, nsec = divmod(int(time_ns), 1_000_000_000)
    head = json.dumps(frame_id)  # the only field that could need escaping
    return b"".join(
        (
            f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"frame_id":{head},"width":{width},"height":{height},'
            f'"encoding":"rgb8","step":{width * 3},"data":"'.encode(),
            base64.b64encode(np.ascontiguousarray(frame).data),
            b'"}',
        )
    )


def png_bytes(frame: np.ndarray) -> bytes:
    """A lossless png of an RGB uint8 H x W x 3 frame."""
    import cv2

    _rgb8(frame)
    ok, png = cv2.imencode(".png", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"opencv could not encode a {frame.shape} frame as png")
    return png.tobytes()


def png_image(frame: np.ndarray, frame_id: str, time_ns: int) -> dict[str, Any]:
    """A foxglove.CompressedImage (lossless png) of an RGB uint8 H x W x 3 frame, as a JSON object."""
    return {
        "timestamp": stamp(time_ns),
        "frame_id": frame_id,
        "data": base64.b64encode(png_bytes(frame)).decode("ascii"),
        "format": "png",
    }


# --- protobuf ------------------------------------------------------------------------------------------
# The wire format of protobuf (proto3), for the two image messages: fields in number order, a field at its
# default value (0, empty) left out, as protobuf encoders (foxglove-sdk's among them) write them.

_VARINT, _FIXED64, _LENGTH, _FIXED32 = 0, 1, 2, 5


def _varint(value: int) -> bytes:
    out = bytearray()
    while value > 0x7F:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _tag(number: int, wire: int) -> bytes:
    return _varint(number << 3 | wire)


def _pb_bytes(number: int, value: bytes | memoryview) -> list[bytes | memoryview]:
    return [_tag(number, _LENGTH) + _varint(len(value)), value] if len(value) else []


def _pb_fixed32(number: int, value: int) -> bytes:
    return _tag(number, _FIXED32) + struct.pack("<I", value) if value else b""


def _pb_timestamp(time_ns: int) -> bytes:
    """Field 1, a google.protobuf.Timestamp {seconds = 1, nanos = 2}."""
    sec, nsec = divmod(int(time_ns), 1_000_000_000)
    body = (_tag(1, _VARINT) + _varint(sec) if sec else b"") + (_tag(2, _VARINT) + _varint(nsec) if nsec else b"")
    return _tag(1, _LENGTH) + _varint(len(body)) + body


def raw_image_protobuf(frame: np.ndarray, frame_id: str, time_ns: int) -> bytes:
    """A foxglove.RawImage (rgb8) in protobuf: timestamp 1, width 2, height 3, encoding 4, step 5, data 6,
    frame_id 7. The pixels are copied once, into the message."""
    height, width = _rgb8(frame)
    pixels = np.ascontiguousarray(frame).data.cast("B")
    head = b"".join(
        (
            _pb_timestamp(time_ns),
            _pb_fixed32(2, width),
            _pb_fixed32(3, height),
            *_pb_bytes(4, b"rgb8"),
            _pb_fixed32(5, width * 3),
        )
    )
    return b"".join((head, *_pb_bytes(6, pixels), *_pb_bytes(7, frame_id.encode("utf-8"))))


def png_image_protobuf(frame: np.ndarray, frame_id: str, time_ns: int) -> bytes:
    """A foxglove.CompressedImage (png) in protobuf: timestamp 1, data 2, format 3, frame_id 4."""
    return b"".join(
        (
            _pb_timestamp(time_ns),
            *_pb_bytes(2, png_bytes(frame)),
            *_pb_bytes(3, b"png"),
            *_pb_bytes(4, frame_id.encode("utf-8")),
        )
    )


def _read_varint(data: memoryview, offset: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if offset >= len(data) or shift > 63:
            raise ValueError("protobuf message cut short in a varint")
        byte = data[offset]
        offset += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if byte < 0x80:
            return value, offset


def protobuf_fields(data: bytes | memoryview) -> dict[int, int | memoryview]:
    """The fields of a protobuf message by number (the last of a repeated number): an int for a varint or a fixed
    field, a view of the bytes for a length-delimited one; ValueError for a message cut short or damaged."""
    view = memoryview(data).cast("B")
    fields: dict[int, int | memoryview] = {}
    offset = 0
    while offset < len(view):
        key, offset = _read_varint(view, offset)
        number, wire = key >> 3, key & 7
        if wire == _VARINT:
            fields[number], offset = _read_varint(view, offset)
        elif wire in (_FIXED32, _FIXED64):
            size = 4 if wire == _FIXED32 else 8
            if offset + size > len(view):
                raise ValueError("protobuf message cut short in a fixed field")
            fields[number] = int.from_bytes(view[offset : offset + size], "little")
            offset += size
        elif wire == _LENGTH:
            size, offset = _read_varint(view, offset)
            if offset + size > len(view):
                raise ValueError("protobuf message cut short in a length-delimited field")
            fields[number] = view[offset : offset + size]
            offset += size
        else:
            raise ValueError(f"protobuf wire type {wire} is not one an image message uses")
    return fields


# --- reading images back -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Image:
    """A recorded camera message, decoded: its frame id, its time and its RGB uint8 H x W x 3 pixels."""

    frame_id: str
    time_ns: int
    frame: np.ndarray


def _rgb8_rows(pixels: bytes | memoryview, encoding: str, width: int, height: int, step: int) -> np.ndarray:
    if encoding != "rgb8":
        raise ValueError(f"unsupported RawImage encoding {encoding!r}")
    if step < width * 3 or len(pixels) != step * height:
        raise ValueError(f"RawImage of {len(pixels)} bytes is not {height} rows of {step} bytes")
    rows = np.frombuffer(pixels, dtype=np.uint8).reshape(height, step)
    return rows[:, : width * 3].reshape(height, width, 3)


def _png_pixels(pixels: bytes | memoryview, image_format: str) -> np.ndarray:
    import cv2

    bgr = cv2.imdecode(np.frombuffer(pixels, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"opencv could not decode a {image_format!r} image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_image(schema_name: str, message_encoding: str, data: bytes) -> Image:
    """A RawImage (rgb8) or CompressedImage message of either encoding (protobuf or json), decoded; ValueError
    for another schema or encoding, or a message that does not hold an image."""
    if message_encoding == "protobuf":
        fields = protobuf_fields(data)
        stamp_fields = protobuf_fields(fields.get(1, b""))
        time_ns = int(stamp_fields.get(1, 0)) * 1_000_000_000 + int(stamp_fields.get(2, 0))

        def text(number: int) -> str:
            return bytes(fields.get(number, b"")).decode("utf-8")

        if schema_name == "foxglove.RawImage":
            frame = _rgb8_rows(fields.get(6, b""), text(4), int(fields.get(2, 0)), int(fields.get(3, 0)),
                               int(fields.get(5, 0)))
            return Image(text(7), time_ns, frame)
        if schema_name == "foxglove.CompressedImage":
            return Image(text(4), time_ns, _png_pixels(fields.get(2, b""), text(3)))
    elif message_encoding == "json":
        message = json.loads(data)
        stamp_json = message["timestamp"]
        time_ns = int(stamp_json["sec"]) * 1_000_000_000 + int(stamp_json["nsec"])
        pixels = base64.b64decode(message["data"])
        if schema_name == "foxglove.RawImage":
            frame = _rgb8_rows(pixels, message["encoding"], message["width"], message["height"], message["step"])
            return Image(message["frame_id"], time_ns, frame)
        if schema_name == "foxglove.CompressedImage":
            return Image(message["frame_id"], time_ns, _png_pixels(pixels, message.get("format", "")))
    else:
        raise ValueError(f"{message_encoding!r} is not an image message encoding (protobuf or json)")
    raise ValueError(f"{schema_name!r} is not an image schema")


def decode_image(schema_name: str, data: bytes, message_encoding: str = "json") -> np.ndarray:
    """The RGB uint8 frame of a RawImage (rgb8) or CompressedImage message (see ``read_image``)."""
    return read_image(schema_name, message_encoding, data).frame


IMAGE_BUILDERS = {"raw": raw_image_protobuf, "png": png_image_protobuf, "raw-json": raw_image_json}
"""The bytes of one camera message of each image format, from (frame, frame id, time in ns)."""


def frame_transform(child: str, translation: Sequence[float], time_ns: int) -> dict[str, Any]:
    """A foxglove.FrameTransform from the world frame to ``child``, translated, not rotated."""
    x, y, z = (float(v) for v in translation)
    return {
        "timestamp": stamp(time_ns),
        "parent_frame_id": WORLD_FRAME,
        "child_frame_id": child,
        "translation": {"x": x, "y": y, "z": z},
        "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
    }


def _rgba(colour: Sequence[float], alpha: float = 1.0) -> dict[str, float]:
    r, g, b = (float(v) for v in colour[:3])
    return {"r": r, "g": g, "b": b, "a": float(colour[3]) if len(colour) > 3 else alpha}


def _box(centre: Sequence[float], size: Sequence[float], colour: dict[str, float]) -> dict[str, Any]:
    cx, cy, cz = (float(v) for v in centre)
    sx, sy, sz = (float(v) for v in size)
    return {
        "pose": {"position": {"x": cx, "y": cy, "z": cz}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
        "size": {"x": sx, "y": sy, "z": sz},
        "color": colour,
    }


def _entity(entity_id: str, frame_id: str, time_ns: int, *, locked: bool = False, **primitives: list) -> dict:
    entity = {
        "timestamp": stamp(time_ns),
        "frame_id": frame_id,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": locked,
        "metadata": [],
    }
    # Every primitive list is present, empty where unused, so that no reader has to guess a default.
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        entity[kind] = primitives.get(kind, [])
    return entity


def _prism_triangles(ring: Any, height: float, colour: Sequence[float]) -> dict[str, Any]:
    """A foxglove.TriangleListPrimitive of one extruded footprint (walls and roof), three points a triangle."""
    from world.meshes import prism_mesh

    vertices, _, _, indices = prism_mesh([ring], [float(height)])
    points = [{"x": float(x), "y": float(y), "z": float(z)} for x, y, z in np.round(vertices[indices], 3)]
    return {
        "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
        "points": points,
        "color": _rgba(colour),
        "colors": [],
        "indices": [],
    }


def city_scene(city: Any, n_uavs: int, beacon_height_m: float, time_ns: int) -> dict[str, Any]:
    """A foxglove.SceneUpdate of a `world.City`: ground, one cube per building, the green zone, the target's
    beacon (on the target frame) and a marker per UAV (on its frame), so the 3D panel shows them move."""
    from world.scene import BEACON_RGBA, GROUND_RGBA, UAV_RGBA, ZONE_RGBA

    sx, sy = city.size_m
    if city.footprints:
        shapes = {"triangles": [_prism_triangles(ring, hi[2], colour) for ring, hi, colour in
                                zip(city.footprints, city.box_max, city.colours, strict=True)]}
    else:
        shapes = {"cubes": [_box((lo + hi) / 2.0, hi - lo, _rgba(colour))
                            for lo, hi, colour in zip(city.box_min, city.box_max, city.colours, strict=True)]}
    x0, y0, x1, y1 = city.target_zone
    entities = [
        _entity(
            "ground", WORLD_FRAME, time_ns, cubes=[_box((sx / 2, sy / 2, -0.05), (sx, sy, 0.1), _rgba(GROUND_RGBA))]
        ),
        _entity("buildings", WORLD_FRAME, time_ns, **shapes),
        _entity(
            "target_zone",
            WORLD_FRAME,
            time_ns,
            cubes=[_box(((x0 + x1) / 2, (y0 + y1) / 2, 0.02), (x1 - x0, y1 - y0, 0.04), _rgba(ZONE_RGBA))],
        ),
        _entity(
            "target",
            TARGET_FRAME,
            time_ns,
            locked=True,
            cylinders=[
                {
                    **_box((0.0, 0.0, beacon_height_m / 2), (1.0, 1.0, beacon_height_m), _rgba(BEACON_RGBA)),
                    "bottom_scale": 1.0,
                    "top_scale": 1.0,
                }
            ],
        ),
    ]
    for i in range(n_uavs):
        colour = _rgba(UAV_RGBA[i % len(UAV_RGBA)])
        entities.append(
            _entity(
                uav_frame(i),
                uav_frame(i),
                time_ns,
                locked=True,
                spheres=[_box((0.0, 0.0, 0.0), (1.4, 1.4, 1.4), colour)],
            )
        )
    return {"deletions": [], "entities": entities}


def trail_scene(paths: dict[int, Sequence[Sequence[float]]], time_ns: int) -> dict[str, Any]:
    """A foxglove.SceneUpdate with one line strip per UAV through the positions it has flown this episode (entity
    ``trail_<i>``, in the world frame, in the UAV's marker colour); a UAV with an empty path has its trail deleted."""
    from world.scene import UAV_RGBA

    entities, deletions = [], []
    for uav, points in sorted(paths.items()):
        if not points:
            deletions.append({"timestamp": stamp(time_ns), "type": 0, "id": f"trail_{uav}"})
            continue
        line = {
            "type": 0,
            "pose": _box((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), {})["pose"],
            "thickness": 0.4,
            "scale_invariant": False,
            "points": [{"x": float(x), "y": float(y), "z": float(z)} for x, y, z in points],
            "color": _rgba(UAV_RGBA[uav % len(UAV_RGBA)]),
            "colors": [],
            "indices": [],
        }
        entities.append(_entity(f"trail_{uav}", WORLD_FRAME, time_ns, lines=[line]))
    return {"deletions": deletions, "entities": entities}
