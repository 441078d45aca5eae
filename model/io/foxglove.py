"""The Foxglove message layouts a trajectory recording uses, as JSON schemas, and helpers that
build their messages; plus our own plottable "named numbers" schemas.

Foxglove recognises its built-in message types by the schema *name* (``foxglove.FrameTransform``,
``foxglove.SceneUpdate``); the field layouts below follow foxglove/foxglove-sdk
``schemas/jsonschema/*.json`` (times are ``{sec, nsec}``, enums integers). (Moved from
protocol/mcap.py: these are the recordings' vocabulary, not the file format's.)
"""
from __future__ import annotations

from typing import Any, Iterable, Mapping

from protocol.mcap import stamp


def numbers_schema(title: str, names: Iterable[str], description: str = "",
                   extra: Mapping[str, Any] | None = None) -> dict:
    """An object schema of named numbers (one plottable field per name)."""
    props: dict[str, Any] = {n: {"type": "number"} for n in names}
    props.update(extra or {})
    return {"title": title, "description": description, "type": "object",
            "properties": props, "required": list(props)}



# ----------------------------------------------------------------------------- Foxglove
# Layouts after foxglove/foxglove-sdk schemas/jsonschema (FrameTransform.json, SceneUpdate.json,
# SceneEntity.json, *Primitive.json); only the optional lineage/uuid fields are left out.
def _numbers(title: str, keys: str, desc: str = "") -> dict:
    return {"title": title, "description": desc, "type": "object",
            "properties": {k: {"type": "number"} for k in keys}, "required": list(keys)}


_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_DURATION = {"type": "object", "title": "duration",
             "properties": {"sec": {"type": "integer"},
                            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_VECTOR3 = _numbers("foxglove.Vector3", "xyz")
_POINT3 = _numbers("foxglove.Point3", "xyz")
_QUATERNION = _numbers("foxglove.Quaternion", "xyzw")
_COLOR = _numbers("foxglove.Color", "rgba", "RGBA, each between 0 and 1")
_POSE = {"title": "foxglove.Pose", "type": "object",
         "properties": {"position": _VECTOR3, "orientation": _QUATERNION},
         "required": ["position", "orientation"]}


def _prim(title: str, props: dict) -> dict:
    return {"title": title, "type": "object", "properties": props, "required": list(props)}


def _arr(items: dict) -> dict:
    return {"type": "array", "items": items}


_NUM, _BOOL, _STR = {"type": "number"}, {"type": "boolean"}, {"type": "string"}
_ARROW = _prim("foxglove.ArrowPrimitive", {
    "pose": _POSE, "shaft_length": _NUM, "shaft_diameter": _NUM, "head_length": _NUM,
    "head_diameter": _NUM, "color": _COLOR})
_CUBE = _prim("foxglove.CubePrimitive", {"pose": _POSE, "size": _VECTOR3, "color": _COLOR})
_SPHERE = _prim("foxglove.SpherePrimitive", {"pose": _POSE, "size": _VECTOR3, "color": _COLOR})
_CYLINDER = _prim("foxglove.CylinderPrimitive", {
    "pose": _POSE, "size": _VECTOR3, "bottom_scale": _NUM, "top_scale": _NUM, "color": _COLOR})
_LINE = _prim("foxglove.LinePrimitive", {
    "type": {"title": "foxglove.LineType",
             "oneOf": [{"title": "LINE_STRIP", "const": 0}, {"title": "LINE_LOOP", "const": 1},
                       {"title": "LINE_LIST", "const": 2}]},
    "pose": _POSE, "thickness": _NUM, "scale_invariant": _BOOL, "points": _arr(_POINT3),
    "color": _COLOR, "colors": _arr(_COLOR),
    "indices": _arr({"type": "integer", "minimum": 0})})
_TRIANGLES = _prim("foxglove.TriangleListPrimitive", {
    "pose": _POSE, "points": _arr(_POINT3), "color": _COLOR, "colors": _arr(_COLOR),
    "indices": _arr({"type": "integer", "minimum": 0})})
_TEXT = _prim("foxglove.TextPrimitive", {
    "pose": _POSE, "billboard": _BOOL, "font_size": _NUM, "scale_invariant": _BOOL,
    "color": _COLOR, "text": _STR})
_MODEL = _prim("foxglove.ModelPrimitive", {
    "pose": _POSE, "scale": _VECTOR3, "color": _COLOR, "override_color": _BOOL, "url": _STR,
    "media_type": _STR, "data": {"type": "string", "contentEncoding": "base64"}})
_KEYVALUE = _prim("foxglove.KeyValuePair", {"key": _STR, "value": _STR})
_ENTITY = _prim("foxglove.SceneEntity", {
    "timestamp": _TIME, "frame_id": _STR, "id": _STR, "lifetime": _DURATION,
    "frame_locked": _BOOL, "metadata": _arr(_KEYVALUE), "arrows": _arr(_ARROW),
    "cubes": _arr(_CUBE), "spheres": _arr(_SPHERE), "cylinders": _arr(_CYLINDER),
    "lines": _arr(_LINE), "triangles": _arr(_TRIANGLES), "texts": _arr(_TEXT),
    "models": _arr(_MODEL)})
_DELETION = _prim("foxglove.SceneEntityDeletion", {
    "timestamp": _TIME,
    "type": {"title": "foxglove.SceneEntityDeletionType",
             "oneOf": [{"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}]},
    "id": _STR})

FRAME_TRANSFORM_SCHEMA = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "type": "object",
    "properties": {"timestamp": _TIME, "parent_frame_id": _STR, "child_frame_id": _STR,
                   "translation": _VECTOR3, "rotation": _QUATERNION},
    "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"]}
SCENE_UPDATE_SCHEMA = {
    "title": "foxglove.SceneUpdate",
    "description": "An update to the entities displayed in a 3D scene",
    "type": "object",
    "properties": {"deletions": _arr(_DELETION), "entities": _arr(_ENTITY)},
    "required": ["deletions", "entities"]}


def vec3(v) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def quat(q) -> dict:
    """(x, y, z, w) -> foxglove.Quaternion."""
    return {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}


def color(r: float, g: float, b: float, a: float = 1.0) -> dict:
    return {"r": r, "g": g, "b": b, "a": a}


def pose(position, orientation=(0.0, 0.0, 0.0, 1.0)) -> dict:
    return {"position": vec3(position), "orientation": quat(orientation)}


def entity(ns: int, frame_id: str, id: str, **prims: list) -> dict:
    """A foxglove.SceneEntity with every required array present (empty unless given)."""
    e = {"timestamp": stamp(ns), "frame_id": frame_id, "id": id,
         "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": []}
    for k in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts",
              "models"):
        e[k] = list(prims.pop(k, []))
    if prims:
        raise TypeError(f"unknown SceneEntity primitive lists: {sorted(prims)}")
    return e
