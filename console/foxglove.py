"""Foxglove, natively: every protege key as a channel Foxglove decodes and plots, and the field as a 3D scene.

One translation (:class:`Translator`) turns each sample heard on a team's keys into Foxglove messages, and
both sinks use it: ``protege record`` writes them into the MCAP file beside the protege msgpack channels (which
replay uses), and ``protege foxglove`` serves them live over Foxglove's WebSocket protocol (the foxglove-sdk
package). So a recording and a live team show the same channels with the same schemas:

- every key ``K`` of a protege kind: a JSON channel ``/K`` whose schema (JSON Schema, ``protege.<kind>``) is
  generated from the message dataclass in runtime/messages.py, so every field can be plotted
  (``/protege/small/robot/tank/pose.x``); bytes are base64, as Foxglove reads JSON bytes. A CAN frame also
  carries its decoded command (``decoded.cmd``, ``decoded.vel``), an IR packet its decoded fields.
- camera frames: ``/foxglove/<cam>/image`` (``foxglove.CompressedImage``, JPEG); the camera's calibration:
  ``/foxglove/<cam>/calibration`` (``foxglove.CameraCalibration``), so the image panel projects the scene
  onto the image;
- ``/foxglove/scene`` (``foxglove.SceneUpdate``): the field, its lines and goals, every robot the vision server
  sees (labelled with its id, hat and body, its heading as an arrow), the ball, and the imitator's prediction
  of each demonstrator's next item above it;
- ``/foxglove/tf`` (``foxglove.FrameTransforms``): field -> ``robot/<id>`` for each robot seen, and
  field -> ``camera/<cam>`` from the calibration;
- ``/foxglove/<cam>/robots`` (``foxglove.PosesInFrame``) and ``/foxglove/<cam>/ball`` (``foxglove.PoseInFrame``).

Why JSON with JSON Schema and not protobuf: the schemas come straight from the dataclasses (no .proto files to
keep in step), a reader needs nothing but a JSON parser (``jq`` reads a recording), and Foxglove decodes and
plots JSON channels like any other; the cost is size, which zstd chunk compression mostly takes back.

Foxglove's own schemas (``FOXGLOVE_SCHEMAS``) are written here from the field lists of Foxglove's public
message reference, for the fields this module fills. Every message stamp is sim time under a sim clock.
"""

from __future__ import annotations

import base64
import collections
import dataclasses
import json
import math
import sys
import threading
import time
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Callable, Iterable, Union

import msgpack

from ..runtime.bounds import BoundsParams, Rejected, decode_bounded
from ..runtime.geometry import DEFAULT_FIELD, FieldSpec
from ..runtime.messages import (BY_KIND, CameraCalibration, CameraFrame, Clock, DecodeError, DetectionFrame,
                                Message, Prediction, RobotStatus)
from .tools import DECODERS, load_decoders, team_keyexprs

NS = 1_000_000_000
FIELD_FRAME = "field"  # the field frame of docs/protocol.md: origin at the centre, +x toward the attacked goal
SCENE_TOPIC = "/foxglove/scene"
TF_TOPIC = "/foxglove/tf"


@dataclass(frozen=True)
class FoxgloveParams:
    """Defaults of the Foxglove views, the recorder's and the bridge's alike."""

    # camera images: JPEG at this quality, scaled by image_scale (the calibration scaled alike). The sim's 1280x720
    # frames at 0.5 and 80: ~20 kB each, a recording ~22 MB a minute at 30 Hz; at full size ~73 kB (film grain costs)
    jpeg_quality: int = 80
    image_scale: float = 0.5
    host: str = "127.0.0.1"  # the bridge listens on loopback only: it shows the team's traffic to whoever reaches it
    port: int = 8765  # Foxglove's customary WebSocket port
    text_size: float = 0.06  # m, labels in the scene
    status_period: float = 10.0  # s of wall time between the bridge's lines on what it served
    # colours (r, g, b, a) of the scene
    field_color: tuple[float, float, float, float] = (0.18, 0.49, 0.2, 1.0)
    line_color: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    own_goal_color: tuple[float, float, float, float] = (0.08, 0.4, 0.75, 0.7)  # the goal at -x, as protege view
    goal_color: tuple[float, float, float, float] = (0.99, 0.85, 0.21, 0.7)  # the attacked goal at +x
    robot_color: tuple[float, float, float, float] = (0.15, 0.2, 0.22, 1.0)
    imitator_color: tuple[float, float, float, float] = (0.0, 0.59, 0.53, 1.0)
    ball_color: tuple[float, float, float, float] = (1.0, 0.55, 0.0, 1.0)
    label_color: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    prediction_color: tuple[float, float, float, float] = (1.0, 0.92, 0.23, 1.0)


# ------------------------------------------------------------------ JSON Schemas of the protege kinds

_JSON_SCALARS: dict[Any, dict[str, Any]] = {
    # null: a NaN or an infinity (an idle piece's score is -inf), which JSON cannot carry
    float: {"type": ["number", "null"]}, int: {"type": "integer"}, bool: {"type": "boolean"}, str: {"type": "string"},
    bytes: {"type": "string", "contentEncoding": "base64"}, Any: {},
}


def _type_schema(hint: Any) -> dict[str, Any]:
    """The JSON Schema of one field type of runtime/messages.py (the types its codec supports)."""
    if hint in _JSON_SCALARS:
        return dict(_JSON_SCALARS[hint])
    origin = typing.get_origin(hint)
    if origin in (Union, types.UnionType):
        options = [_type_schema(a) for a in typing.get_args(hint) if a is not type(None)]
        if type(None) in typing.get_args(hint):
            options.append({"type": "null"})
        return options[0] if len(options) == 1 else {"anyOf": options}
    if origin is list:
        return {"type": "array", "items": _type_schema(typing.get_args(hint)[0])}
    if origin is dict:
        return {"type": "object", "additionalProperties": _type_schema(typing.get_args(hint)[1])}
    if dataclasses.is_dataclass(hint):
        return _record_schema(hint)
    raise TypeError(f"no JSON Schema for field type {hint!r}")  # a schema the codec would refuse too


def _record_schema(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    fields = dataclasses.fields(cls)
    return {"type": "object", "properties": {f.name: _type_schema(hints[f.name]) for f in fields},
            "required": [f.name for f in fields
                         if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]}


#: What the JSON view of a kind adds to its message's fields: the decoded frame (see :func:`json_message`).
_DECODED: dict[str, dict[str, Any]] = {
    "can_frame": {"type": "object", "description": "the frame by its command (hardware/can_protocol.py): node, "
                  "cmd and its values, or undecoded (why)", "properties": {
                      "node": {"type": "integer"}, "cmd": {"type": "string"}, "undecoded": {"type": "string"}},
                  "additionalProperties": {"type": ["number", "boolean", "string", "null"]}},
    "ir_packet": {"type": "object", "description": "the packet's fields (hardware/ir_protocol.py)", "properties": {
        "channel": {"type": "integer"}, "toggle": {"type": "integer"}, "mode": {"type": "string"},
        "left": {"type": "integer"}, "right": {"type": "integer"}, "action": {"type": "string"},
        "undecoded": {"type": "string"}}},
}


def message_schema(cls: type[Message]) -> dict[str, Any]:
    """The JSON Schema of `cls`'s messages as their JSON channel carries them, generated from the dataclass."""
    schema = _record_schema(cls)
    doc = (cls.__doc__ or "").strip().split("\n\n")[0].replace("\n", " ")
    schema = {"title": f"protege.{cls.KIND}", "description": doc,
              "$comment": f"generated from protege.runtime.messages.{cls.__name__} (schema version {cls.VERSION})",
              "type": "object",
              "properties": {"v": {"const": cls.VERSION}, "kind": {"const": cls.KIND}, **schema["properties"]},
              "required": ["v", "kind", *schema["required"]]}
    if cls.KIND in _DECODED:
        schema["properties"]["decoded"] = _DECODED[cls.KIND]
    return schema


# ------------------------------------------------------------------ Foxglove's schemas (the fields used here)


def _object(title: str, required: bool = True, **props: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {"title": title, "type": "object", "properties": props}
    if required:
        out["required"] = list(props)
    return out


_NUMBER = {"type": "number"}
_STRING = {"type": "string"}
_INTEGER = {"type": "integer"}
_TIME = _object("time", sec={"type": "integer", "minimum": 0}, nsec={"type": "integer", "minimum": 0,
                                                                     "maximum": NS - 1})
_DURATION = _object("duration", sec=_INTEGER, nsec={"type": "integer", "minimum": 0, "maximum": NS - 1})
_VEC3 = _object("foxglove.Vector3", x=_NUMBER, y=_NUMBER, z=_NUMBER)
_QUAT = _object("foxglove.Quaternion", x=_NUMBER, y=_NUMBER, z=_NUMBER, w=_NUMBER)
_POSE = _object("foxglove.Pose", position=_VEC3, orientation=_QUAT)
_COLOR = _object("foxglove.Color", r=_NUMBER, g=_NUMBER, b=_NUMBER, a=_NUMBER)
_POINT3 = _object("foxglove.Point3", x=_NUMBER, y=_NUMBER, z=_NUMBER)


def _array(items: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": items}


_ENTITY = _object(
    "foxglove.SceneEntity", timestamp=_TIME, frame_id=_STRING, id=_STRING, lifetime=_DURATION,
    frame_locked={"type": "boolean"},
    metadata=_array(_object("foxglove.KeyValuePair", key=_STRING, value=_STRING)),
    arrows=_array(_object("foxglove.ArrowPrimitive", pose=_POSE, shaft_length=_NUMBER, shaft_diameter=_NUMBER,
                          head_length=_NUMBER, head_diameter=_NUMBER, color=_COLOR)),
    cubes=_array(_object("foxglove.CubePrimitive", pose=_POSE, size=_VEC3, color=_COLOR)),
    spheres=_array(_object("foxglove.SpherePrimitive", pose=_POSE, size=_VEC3, color=_COLOR)),
    cylinders=_array(_object("foxglove.CylinderPrimitive", pose=_POSE, size=_VEC3, bottom_scale=_NUMBER,
                             top_scale=_NUMBER, color=_COLOR)),
    lines=_array(_object("foxglove.LinePrimitive", required=False, type={"enum": [0, 1, 2]}, pose=_POSE,
                         thickness=_NUMBER, scale_invariant={"type": "boolean"}, points=_array(_POINT3), color=_COLOR,
                         colors=_array(_COLOR), indices=_array({"type": "integer", "minimum": 0}))),
    triangles=_array({"type": "object"}), models=_array({"type": "object"}),
    texts=_array(_object("foxglove.TextPrimitive", pose=_POSE, billboard={"type": "boolean"}, font_size=_NUMBER,
                         scale_invariant={"type": "boolean"}, color=_COLOR, text=_STRING)))

FOXGLOVE_SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.CompressedImage": _object("foxglove.CompressedImage", timestamp=_TIME, frame_id=_STRING,
                                        data={"type": "string", "contentEncoding": "base64"}, format=_STRING),
    "foxglove.CameraCalibration": _object(
        "foxglove.CameraCalibration", timestamp=_TIME, frame_id=_STRING, width={"type": "integer", "minimum": 0},
        height={"type": "integer", "minimum": 0}, distortion_model=_STRING, D=_array(_NUMBER),
        K={**_array(_NUMBER), "minItems": 9, "maxItems": 9}, R={**_array(_NUMBER), "minItems": 9, "maxItems": 9},
        P={**_array(_NUMBER), "minItems": 12, "maxItems": 12}),
    "foxglove.PosesInFrame": _object("foxglove.PosesInFrame", timestamp=_TIME, frame_id=_STRING,
                                     poses=_array(_POSE)),
    "foxglove.PoseInFrame": _object("foxglove.PoseInFrame", timestamp=_TIME, frame_id=_STRING, pose=_POSE),
    "foxglove.FrameTransforms": _object("foxglove.FrameTransforms", transforms=_array(_object(
        "foxglove.FrameTransform", timestamp=_TIME, parent_frame_id=_STRING, child_frame_id=_STRING,
        translation=_VEC3, rotation=_QUAT))),
    "foxglove.SceneUpdate": _object("foxglove.SceneUpdate", deletions=_array(_object(
        "foxglove.SceneEntityDeletion", timestamp=_TIME, type={"enum": [0, 1]}, id=_STRING)),
        entities=_array(_ENTITY)),
}


def schema_for(name: str) -> dict[str, Any]:
    """The JSON Schema named `name`: ``protege.<kind>`` or one of :data:`FOXGLOVE_SCHEMAS`."""
    if name.startswith("protege."):
        return message_schema(BY_KIND[name.removeprefix("protege.")])
    return FOXGLOVE_SCHEMAS[name]


def channels_of(key: str, kind: str) -> list[tuple[str, str]]:
    """(topic, schema) of every Foxglove channel the samples of `kind` on `key` are shown on (:class:`Translator`
    makes exactly these), so a bridge can advertise a team's channels before its first sample."""
    cam = key.split("/")[-2] if kind in ("camera_frame", "camera_calibration", "detection_frame") else ""
    own = (f"/{key}", f"protege.{kind}")
    if kind == "camera_frame":
        return [(f"/foxglove/{cam}/image", "foxglove.CompressedImage")]
    if kind == "camera_calibration":
        return [own, (f"/foxglove/{cam}/calibration", "foxglove.CameraCalibration"), (TF_TOPIC, "foxglove.FrameTransforms")]
    if kind == "detection_frame":
        return [own, (f"/foxglove/{cam}/robots", "foxglove.PosesInFrame"), (f"/foxglove/{cam}/ball", "foxglove.PoseInFrame"),
                (TF_TOPIC, "foxglove.FrameTransforms"), (SCENE_TOPIC, "foxglove.SceneUpdate")]
    return [own]


def team_keys(prefix: str, run_dir: str | Path | None) -> list[tuple[str, str]]:
    """(key, kind) of every key the team of the run folder `run_dir` publishes, from the protocol's table
    (runtime/keys.py KEY_KINDS) and the run's robots, cameras and nodes; [] without a readable run folder."""
    from ..runtime.keys import KEY_KINDS, LIVELINESS

    robots = team_robots(run_dir)
    if not robots:
        return []
    try:
        cameras = sorted(json.loads(Path(run_dir, "config", "sim.json").read_text()).get("cameras", {}))
    except (OSError, ValueError, AttributeError):
        cameras = []
    nodes = sorted(p.stem for p in Path(run_dir, "config").glob("*.json"))
    imitators = sorted(r for r, info in robots.items() if info.role == "imitator")
    names = {"camera": cameras, "vision": cameras, "ack": nodes, "status": nodes, "imitator": imitators,
             "robot/*/pose": sorted(robots), "robot/*/status": sorted(set(robots) - set(imitators)),
             "robot/*/ir": sorted(r for r, info in robots.items() if "ir" in info.adapter),
             "robot/*/can": sorted(r for r, info in robots.items() if "can" in info.adapter)}
    out = []
    for pattern, kind in KEY_KINDS:
        if kind == LIVELINESS or kind not in BY_KIND or kind == "imitator_model":  # a queryable's reply: not published
            continue
        for name in (names.get(pattern, names.get(pattern.split("/")[0], [])) if "*" in pattern else [""]):
            out.append((f"{prefix}/{pattern.replace('*', name)}", kind))
    return out


# ------------------------------------------------------------------ the translation


@dataclass(frozen=True)
class View:
    """One Foxglove message made from a sample: its topic, schema name and JSON-ready message."""

    topic: str
    schema: str
    message: dict[str, Any]
    source: str  # the zenoh key it was made from
    kind: str  # that key's protege kind


def stamp(t: float) -> dict[str, int]:
    """Foxglove's time of `t` s (sim time: never negative)."""
    ns = max(0, int(round(t * NS)))
    return {"sec": ns // NS, "nsec": ns % NS}


def _quat_z(theta: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(theta / 2), "w": math.cos(theta / 2)}


def _pose(x: float, y: float, z: float = 0.0, theta: float = 0.0) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": z}, "orientation": _quat_z(theta)}


def _color(rgba: tuple[float, float, float, float]) -> dict[str, float]:
    return dict(zip("rgba", rgba))


def _quat_of(m: list[list[float]]) -> dict[str, float]:
    """The unit quaternion of a 3x3 rotation matrix (Shepperd's method: stable for every rotation)."""
    trace = m[0][0] + m[1][1] + m[2][2]
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = ((m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s, s / 4)
    elif m[0][0] > m[1][1] and m[0][0] > m[2][2]:
        s = 2.0 * math.sqrt(1.0 + m[0][0] - m[1][1] - m[2][2])
        q = (s / 4, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s, (m[2][1] - m[1][2]) / s)
    elif m[1][1] > m[2][2]:
        s = 2.0 * math.sqrt(1.0 + m[1][1] - m[0][0] - m[2][2])
        q = ((m[0][1] + m[1][0]) / s, s / 4, (m[1][2] + m[2][1]) / s, (m[0][2] - m[2][0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2][2] - m[0][0] - m[1][1])
        q = ((m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, s / 4, (m[1][0] - m[0][1]) / s)
    norm = math.sqrt(sum(v * v for v in q)) or 1.0
    return dict(zip("xyzw", (v / norm for v in q)))


def _finite(value: Any) -> bool:
    """No NaN and no infinity anywhere in a JSON-ready message."""
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, dict):
        return all(_finite(v) for v in value.values())
    if isinstance(value, list):
        return all(_finite(v) for v in value)
    return True


def _jsonable(value: Any) -> Any:
    """A msgpack-decoded value as JSON data: bytes as base64 (Foxglove's JSON bytes), a NaN or an infinity as
    null (JSON has neither; Foxglove plots a gap there)."""
    if isinstance(value, (bytes, bytearray)):
        return base64.b64encode(value).decode()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_jsonable(v) for v in value]
    return value


def json_message(payload: bytes) -> tuple[str, dict[str, Any]]:
    """(kind, JSON-ready message) of a protege payload, checked by its kind's strict decoder; DecodeError for
    a payload of no known kind, or of the wrong shape."""
    limits = BoundsParams()  # the size limits every node applies, checked before anything is built
    if len(payload) > limits.max_payload:
        raise Rejected("too_large", f"{len(payload)} bytes")
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_array_len=limits.max_records,
                              max_map_len=limits.max_map, max_str_len=limits.max_string, max_bin_len=limits.max_payload)
    except Exception as exc:  # msgpack raises several unrelated types
        raise DecodeError(f"not msgpack, or beyond the size limits: {exc}") from None
    kind = obj.get("kind") if isinstance(obj, dict) else None
    cls = BY_KIND.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise DecodeError(f"no protege kind: {kind!r}")
    cls.from_dict(obj)  # the shape, as every node checks it
    message = _jsonable(obj)
    if kind in DECODERS:  # the frame's own fields, decoded (a CAN velocity, an IR packet's motor steps)
        message["decoded"] = _jsonable({k: v for k, v in DECODERS[kind](obj).items() if k not in obj})
    return kind, message


@dataclass
class RobotInfo:
    """What the scene labels a robot with, from the team (the run folder) or its own status."""

    body: str = ""
    hat: int = -1
    role: str = ""  # "imitator" | "demonstrator" | ""
    adapter: str = ""  # its link (sim-ir, sim-can, socketcan, serial-ir): which wire key it has


def team_robots(run_dir: str | Path | None) -> dict[str, RobotInfo]:
    """The robots of the run in `run_dir` (the sim's config: body, hat, role); {} when it cannot be read."""
    if run_dir is None:
        return {}
    try:
        robots = json.loads(Path(run_dir, "config", "sim.json").read_text()).get("robots", {})
    except (OSError, ValueError, AttributeError):
        return {}
    out = {}
    for rid, r in robots.items() if isinstance(robots, dict) else ():
        if isinstance(r, dict):
            out[str(rid)] = RobotInfo(str(r.get("body", "")), int(r.get("hat", -1)), str(r.get("role", "")),
                                      str(r.get("adapter", "")))
    return out


class Translator:
    """Samples of a team's keys -> Foxglove messages (:class:`View`), with the state the scene needs: the robots'
    bodies, the imitator's predictions, each camera's calibration, the sim time. Thread-safe; a sample it
    cannot read is dropped and counted (:attr:`dropped`), never raised."""

    def __init__(self, robots: dict[str, RobotInfo] | None = None, field: FieldSpec = DEFAULT_FIELD,
                 params: FoxgloveParams = FoxgloveParams()) -> None:
        self.robots = dict(robots or {})
        self.field = field
        self.params = params
        self.lock = threading.Lock()
        self.sim_t: float | None = None  # the newest clock tick's time
        self.predictions: dict[str, tuple[str, float]] = {}  # demonstrator -> (item, confidence)
        self.cameras: dict[str, CameraCalibration] = {}
        self.dropped: collections.Counter[str] = collections.Counter()  # key -> samples without a Foxglove view
        load_decoders()  # now, not in a zenoh callback that may still run while the interpreter ends

    def views(self, key: str, payload: bytes, wants: Callable[[str], bool] | None = None) -> list[View]:
        """The Foxglove messages of one sample on `key`; `wants(topic)` False skips a costly one (a camera image
        no one watches). A sample too large, of the wrong shape or of no known kind gives none; a view of it with
        a NaN or an infinity where a place should be (a detection's pose) is left out; both are counted."""
        try:
            out = self._views(key, payload, wants or (lambda topic: True))
        except Exception as exc:  # noqa: BLE001 - a malformed sample must never stop a recorder or a bridge
            with self.lock:
                self.dropped[key] += 1
                first = self.dropped[key] == 1
            if first and not isinstance(exc, (DecodeError, Rejected, ValueError, TypeError, KeyError)):
                print(f"protege foxglove: no view of {key} (said once): {type(exc).__name__}: {exc}", file=sys.stderr)
            return []
        kept = [v for v in out if v.topic == f"/{key}" or _finite(v.message)]  # /key: non-finite as null
        if len(kept) < len(out):
            with self.lock:
                self.dropped[key] += 1
        return kept

    def _views(self, key: str, payload: bytes, wants: Callable[[str], bool]) -> list[View]:
        if "/camera/" in key and key.endswith("/frame"):
            frame = decode_bounded(CameraFrame, payload)
            assert isinstance(frame, CameraFrame)
            topic = f"/foxglove/{frame.camera}/image"
            return [View(topic, "foxglove.CompressedImage", self._image(frame), key, frame.KIND)] if wants(topic) \
                else []
        kind, message = json_message(payload)
        out = [View(f"/{key}", f"protege.{kind}", message, key, kind)]
        cls = BY_KIND[kind]
        if cls is Clock:
            with self.lock:
                self.sim_t = float(message["t"])
        elif cls is RobotStatus:
            with self.lock:
                info = self.robots.setdefault(message["robot"], RobotInfo())
                info.body = info.body or message["body"]
                info.role = info.role or "demonstrator"
        elif cls is Prediction:
            with self.lock:
                self.predictions[message["demonstrator"]] = (message["item"], float(message["confidence"]))
        elif cls is CameraCalibration:
            calibration = CameraCalibration.decode(payload)
            with self.lock:
                self.cameras[calibration.camera] = calibration
            out += [self._calibration(calibration, key), self._transforms([], calibration, None, key, kind)]
        elif cls is DetectionFrame:
            out += self._detections(DetectionFrame.decode(payload), key)
        return out

    def now(self) -> float:
        """The sim time (0 before the first tick): the stamp of what carries no time of its own."""
        with self.lock:
            return self.sim_t or 0.0

    # -------------------------------------------------------------- camera
    def _image(self, frame: CameraFrame) -> dict[str, Any]:
        scale = self.params.image_scale
        if frame.format in ("jpeg", "png") and scale == 1.0:
            data, fmt = frame.data, frame.format
        else:
            import cv2
            import numpy as np

            if frame.format in ("jpeg", "png"):
                pixels = cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_UNCHANGED)
                if pixels is None:
                    raise ValueError(f"{frame.camera}: its {frame.format} data does not decode")
            else:
                channels = 3 if frame.format == "bgr8" else 1
                pixels = np.frombuffer(frame.data, np.uint8).reshape(frame.height, frame.width, channels)
            if scale != 1.0:
                pixels = cv2.resize(pixels, _scaled(frame.width, frame.height, scale), interpolation=cv2.INTER_AREA)
            ok, encoded = cv2.imencode(".jpg", pixels, [int(cv2.IMWRITE_JPEG_QUALITY), self.params.jpeg_quality])
            if not ok:
                raise ValueError(f"{frame.camera}: JPEG encoding failed")
            data, fmt = encoded.tobytes(), "jpeg"
        return {"timestamp": stamp(frame.t_capture), "frame_id": f"camera/{frame.camera}",
                "data": base64.b64encode(data).decode(), "format": fmt}

    def _calibration(self, c: CameraCalibration, key: str) -> View:
        """The calibration of the camera's *image* (scaled as :meth:`_image` scales the frame), so Foxglove
        projects the scene onto it where the vision server saw things."""
        width, height = _scaled(c.width, c.height, self.params.image_scale)
        sx, sy = width / c.width, height / c.height
        fx, skew, cx, _, fy, cy = c.K[:6]
        # a pixel's centre moves with the resize: (u + 0.5) * s - 0.5
        k = [fx * sx, skew * sx, (cx + 0.5) * sx - 0.5, 0.0, fy * sy, (cy + 0.5) * sy - 0.5, 0.0, 0.0, 1.0]
        d = list(c.dist)
        model = "rational_polynomial" if len(d) == 8 else "plumb_bob"
        message = {"timestamp": stamp(self.now()), "frame_id": f"camera/{c.camera}", "width": width,
                   "height": height, "distortion_model": model, "D": d, "K": k,
                   "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                   "P": [k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0]}
        return View(f"/foxglove/{c.camera}/calibration", "foxglove.CameraCalibration", message, key, c.KIND)

    # -------------------------------------------------------------- field, robots, ball
    def _transforms(self, robots: list[Any], calibration: CameraCalibration | None, t: float | None,
                    source: str, kind: str) -> View:
        when = stamp(self.now() if t is None else t)
        transforms = [{"timestamp": when, "parent_frame_id": FIELD_FRAME, "child_frame_id": f"robot/{r.id}",
                       "translation": {"x": r.x, "y": r.y, "z": 0.0}, "rotation": _quat_z(r.theta)}
                      for r in robots if r.id]
        if calibration is not None:
            # x_cam = R x_field + t: the camera's axes in the field frame are R's rows, its centre -R^T t
            rt = [[calibration.R[3 * j + i] for j in range(3)] for i in range(3)]
            x, y, z = (sum(-rt[i][j] * calibration.t[j] for j in range(3)) for i in range(3))
            transforms.append({"timestamp": when, "parent_frame_id": FIELD_FRAME,
                               "child_frame_id": f"camera/{calibration.camera}",
                               "translation": {"x": x, "y": y, "z": z}, "rotation": _quat_of(rt)})
        return View(TF_TOPIC, "foxglove.FrameTransforms", {"transforms": transforms}, source, kind)

    def _detections(self, det: DetectionFrame, key: str) -> list[View]:
        when = stamp(det.t_capture)
        with self.lock:
            calibration = self.cameras.get(det.camera)
            predictions = dict(self.predictions)
            robots = {rid: dataclasses.replace(info) for rid, info in self.robots.items()}
        out = [View(f"/foxglove/{det.camera}/robots", "foxglove.PosesInFrame",
                    {"timestamp": when, "frame_id": FIELD_FRAME,
                     "poses": [_pose(r.x, r.y, 0.0, r.theta) for r in det.robots]}, key, det.KIND)]
        ball = max(det.balls, key=lambda b: b.confidence, default=None)
        if ball is not None:
            out.append(View(f"/foxglove/{det.camera}/ball", "foxglove.PoseInFrame",
                            {"timestamp": when, "frame_id": FIELD_FRAME, "pose": _pose(ball.x, ball.y)}, key,
                            det.KIND))
        out.append(self._transforms(det.robots, calibration, det.t_capture, key, det.KIND))
        out.append(View(SCENE_TOPIC, "foxglove.SceneUpdate", self.scene(det, robots, predictions), key, det.KIND))
        return out

    def scene(self, det: DetectionFrame, robots: dict[str, RobotInfo], predictions: dict[str, tuple[str, float]]
              ) -> dict[str, Any]:
        """The whole scene at one detection frame: it replaces the previous one (a deletion of all, then every
        entity), so a robot the camera lost is not left standing where it was."""
        from ..hardware.profiles import PROFILES

        p, when = self.params, stamp(det.t_capture)
        entities = [self.field_entity(when)]
        for r in det.robots:
            name = r.id or f"hat{r.hat}"
            info = robots.get(r.id, RobotInfo())
            body = PROFILES.get(info.body)
            radius, height = (body.radius, body.hat_height) if body else (0.06, 0.1)
            label = f"{name} · hat {r.hat}" + (f" · {info.body}" if info.body else "")
            texts = [_text(label, r.x, r.y, height + 0.08, p.text_size, p.label_color)]
            if r.id in predictions:
                item, confidence = predictions[r.id]
                texts.append(_text(f"next: {item} ({confidence:.2f})", r.x, r.y, height + 0.16, p.text_size,
                                   p.prediction_color))
            color = p.imitator_color if info.role == "imitator" else p.robot_color
            entities.append(_entity(when, f"robot/{name}", [("hat", str(r.hat)), ("body", info.body or "?"),
                                                           ("confidence", f"{r.confidence:.2f}")],
                                    cylinders=[{"pose": _pose(r.x, r.y, height / 2), "size": _vec(2 * radius,
                                                                                                   2 * radius,
                                                                                                   height),
                                                "bottom_scale": 1.0, "top_scale": 1.0, "color": _color(color)}],
                                    arrows=[{"pose": _pose(r.x, r.y, height + 0.01, r.theta),
                                             "shaft_length": radius * 1.2, "shaft_diameter": 0.012,
                                             "head_length": radius * 0.6, "head_diameter": 0.03,
                                             "color": _color(p.prediction_color)}],
                                    texts=texts))
        ball = max(det.balls, key=lambda b: b.confidence, default=None)
        if ball is not None:
            r = self.field.ball_radius
            entities.append(_entity(when, "ball", [("confidence", f"{ball.confidence:.2f}")],
                                    spheres=[{"pose": _pose(ball.x, ball.y, r), "size": _vec(2 * r, 2 * r, 2 * r),
                                              "color": _color(p.ball_color)}]))
        return {"deletions": [{"timestamp": when, "type": 1, "id": ""}], "entities": entities}

    def field_entity(self, when: dict[str, int]) -> dict[str, Any]:
        """The field: its surface, the lines (boundary, halfway line, centre circle) and the two goals."""
        f, p = self.field, self.params
        hl, hw = f.half_length, f.half_width
        corners = [_point(-hl, -hw), _point(hl, -hw), _point(hl, hw), _point(-hl, hw)]
        circle = [_point(f.centre_circle_radius * math.cos(a), f.centre_circle_radius * math.sin(a))
                  for a in (2 * math.pi * i / 48 for i in range(48))]
        line = {"pose": _pose(0.0, 0.0), "thickness": f.line_width, "scale_invariant": False,
                "color": _color(p.line_color), "colors": [], "indices": []}
        goals = [{"pose": _pose(side * (hl + f.goal_depth / 2), 0.0, f.wall_height / 2),
                  "size": _vec(max(f.goal_depth, 0.01), f.goal_width, f.wall_height),
                  "color": _color(p.goal_color if side > 0 else p.own_goal_color)} for side in (-1, 1)]
        return _entity(when, "field", [("length", f"{f.length:g}"), ("width", f"{f.width:g}")],
                       cubes=[{"pose": _pose(0.0, 0.0, -0.005), "size": _vec(f.length, f.width, 0.01),
                               "color": _color(p.field_color)}, *goals],
                       lines=[{**line, "type": 1, "points": corners},  # LINE_LOOP
                              {**line, "type": 2, "points": [_point(0.0, -hw), _point(0.0, hw)]},  # LINE_LIST
                              {**line, "type": 1, "points": circle}])


def _scaled(width: int, height: int, scale: float) -> tuple[int, int]:
    """An image's size scaled by `scale` (at least one pixel each way)."""
    return max(1, int(round(width * scale))), max(1, int(round(height * scale)))


def _vec(x: float, y: float, z: float) -> dict[str, float]:
    return {"x": x, "y": y, "z": z}


def _point(x: float, y: float, z: float = 0.002) -> dict[str, float]:
    return {"x": x, "y": y, "z": z}


def _text(text: str, x: float, y: float, z: float, size: float, color: tuple[float, float, float, float]
          ) -> dict[str, Any]:
    return {"pose": _pose(x, y, z), "billboard": True, "font_size": size, "scale_invariant": False,
            "color": _color(color), "text": text}


def _entity(when: dict[str, int], ident: str, metadata: list[tuple[str, str]], **primitives: list[dict[str, Any]]
            ) -> dict[str, Any]:
    entity: dict[str, Any] = {"timestamp": when, "frame_id": FIELD_FRAME, "id": ident,
                              "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
                              "metadata": [{"key": k, "value": v} for k, v in metadata]}
    for name in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        entity[name] = primitives.get(name, [])
    return entity


# ------------------------------------------------------------------ the live bridge (protege foxglove)


class FoxgloveMissing(RuntimeError):
    """The foxglove-sdk package (the ``foxglove`` extra) is not installed."""


def _sdk() -> Any:
    try:
        import foxglove
    except ImportError:
        raise FoxgloveMissing("the live bridge needs the foxglove-sdk package: pip install 'protege[foxglove]' "
                              "(recordings need nothing more: protege record writes Foxglove's channels itself)"
                              ) from None
    return foxglove


class Bridge:
    """A running team served over Foxglove's WebSocket protocol (foxglove-sdk): every key's JSON channel, the
    camera images, the scene and the transforms, as :class:`Translator` makes them (a recording holds the same).

    Messages are stamped with the team's sim time, and the server announces it (the Time capability), so
    Foxglove's clock is the team's. A camera image is encoded only while a client subscribes to it."""

    def __init__(self, settings: Any, prefix: str, *, run_dir: str | Path | None = None,
                 field: FieldSpec | None = None, params: FoxgloveParams = FoxgloveParams(),
                 host: str | None = None, port: int | None = None, camera: bool = True) -> None:
        from ..runtime.zconfig import open_session

        foxglove = _sdk()
        self.params = params
        self.translator = Translator(team_robots(run_dir), field or DEFAULT_FIELD, params)
        self.context = foxglove.Context()  # its own channels: two bridges in one process never share one
        self.lock = threading.Lock()
        self.channels: dict[str, Any] = {}
        self.sent: collections.Counter[str] = collections.Counter()
        self.failed = 0  # messages the SDK refused
        self.closed = threading.Event()
        # every channel the team's keys will be shown on exists before the first client connects: foxglove-sdk
        # 0.30 can lose a client's subscription to a channel made while it connects ("Unknown channel ID")
        for key, kind in team_keys(prefix, run_dir):
            for topic, schema in channels_of(key, kind):
                self._channel(View(topic, schema, {}, key, kind))
        self.server = foxglove.start_server(name=f"protege {prefix.split('/', 1)[-1]}", host=host or params.host,
                                            port=params.port if port is None else port,
                                            capabilities=[foxglove.Capability.Time], context=self.context)
        self.subs: list[Any] = []
        self.session = None
        try:
            self.session = open_session(settings)
            for k in team_keyexprs(prefix, camera=camera):
                self.subs.append(self.session.declare_subscriber(k, self._on_sample))
        except BaseException:  # Ctrl-C or no router: nothing left open behind
            self.closed.set()
            for sub in self.subs:
                sub.undeclare()
            if self.session is not None:
                self.session.close()
            self.server.stop()
            raise

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def url(self) -> str:
        return f"ws://{self.params.host}:{self.port}"

    def _channel(self, view: View) -> Any:
        foxglove = _sdk()
        with self.lock:
            channel = self.channels.get(view.topic)
            if channel is None:
                channel = self.channels[view.topic] = foxglove.Channel(
                    view.topic, schema=schema_for(view.schema), context=self.context,
                    metadata={"protege.kind": view.kind, "protege.from": view.source})
            return channel

    def _wants(self, topic: str) -> bool:
        with self.lock:
            channel = self.channels.get(topic)
        return channel is None or channel.has_sinks()

    def _on_sample(self, sample: Any) -> None:
        if self.closed.is_set():  # a callback still running while the bridge closes: the server is going
            return
        views = self.translator.views(str(sample.key_expr), sample.payload.to_bytes(), self._wants)
        now = int(round(self.translator.now() * NS))
        try:
            if views and views[0].kind == Clock.KIND:
                self.server.broadcast_time(now)
            for view in views:
                self._channel(view).log(view.message, log_time=now)
                with self.lock:
                    self.sent[view.topic] += 1
        except Exception as exc:  # noqa: BLE001 - the SDK refusing one message must not stop the bridge
            with self.lock:
                self.failed += 1
                first = self.failed == 1
            if first and not self.closed.is_set():
                print(f"protege foxglove: could not serve {sample.key_expr} (said once): {exc}", file=sys.stderr)

    def report(self) -> str:
        """One line: what the bridge has served, and what it could not read."""
        with self.lock:
            sent, channels = sum(self.sent.values()), len(self.channels)
        dropped = sum(self.translator.dropped.values())
        return (f"{sent} messages on {channels} channels, sim {self.translator.now():.1f} s"
                + (f"; {dropped} samples unreadable (dropped)" if dropped else "")
                + (f"; {self.failed} refused by the SDK" if self.failed else ""))

    def close(self) -> None:
        self.closed.set()
        for sub in self.subs:
            sub.undeclare()
        self.session.close()
        self.server.stop()

    def __enter__(self) -> "Bridge":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def serve(settings: Any, prefix: str, *, run_dir: str | Path | None = None, field: FieldSpec | None = None,
          params: FoxgloveParams = FoxgloveParams(), host: str | None = None, port: int | None = None,
          camera: bool = True, out: IO[str] = sys.stdout, stop: threading.Event | None = None) -> None:
    """Serve the team until `stop` (or Ctrl-C), saying where to connect and, every few seconds, what it served."""
    stop = stop or threading.Event()
    with Bridge(settings, prefix, run_dir=run_dir, field=field, params=params, host=host, port=port,
                camera=camera) as bridge:
        out.write(f"protege foxglove: {bridge.url} (Foxglove: Open connection -> Foxglove WebSocket; layout "
                  f"deploy/foxglove/; Ctrl-C stops)\n")
        out.flush()
        try:
            while not stop.wait(params.status_period):
                out.write(f"protege foxglove: {bridge.report()}\n")
                out.flush()
        except KeyboardInterrupt:
            pass
        out.write(f"protege foxglove: served {bridge.report()}\n")
        out.flush()


# ------------------------------------------------------------------ a layout for a team


def layout(team: str, robots: dict[str, RobotInfo], cameras: Iterable[str]) -> dict[str, Any]:
    """A Foxglove layout for `team`: the 3D scene, the first camera's image (the scene projected onto it through
    the calibration), each demonstrator's LP over time, and each robot's x and y over time."""
    cameras = list(cameras) or ["main"]
    prefix = f"/protege/{team}"
    imitators = sorted(r for r, i in robots.items() if i.role == "imitator")
    demonstrators = sorted(r for r, i in robots.items() if i.role != "imitator")
    scene_topics = {SCENE_TOPIC: {"visible": True}, TF_TOPIC: {"visible": True}}
    lp_paths = [{"value": f"{prefix}/imitator/{imitator}/lp.lp.{d}", "enabled": True, "label": f"{d} (LP)",
                 "timestampMethod": "receiveTime"} for imitator in imitators for d in demonstrators]
    pose_paths = [{"value": f"{prefix}/robot/{r}/pose.{axis}", "enabled": True, "label": f"{r} {axis}",
                   "timestampMethod": "receiveTime"} for r in sorted(robots) for axis in ("x", "y")]
    config = {
        "3D!scene": {"followTf": FIELD_FRAME, "followMode": "follow-none", "topics": scene_topics,
                     "cameraState": {"distance": 3.6, "perspective": True, "phi": 50.0, "thetaOffset": 90.0,
                                     "target": [0, 0, 0], "targetOffset": [0, 0, 0], "targetOrientation": [0, 0, 0, 1],
                                     "fovy": 45.0, "near": 0.01, "far": 100.0},
                     "layers": {"grid": {"layerId": "foxglove.Grid", "visible": False}}},
        "Image!camera": {"imageMode": {"imageTopic": f"/foxglove/{cameras[0]}/image",
                                       "calibrationTopic": f"/foxglove/{cameras[0]}/calibration"},
                         "topics": {SCENE_TOPIC: {"visible": True}}},
        "Plot!lp": {"title": "learning preference", "paths": lp_paths, "showLegend": True,
                    "legendDisplay": "floating", "xAxisVal": "timestamp"},
        "Plot!poses": {"title": "robot poses (m, field frame)", "paths": pose_paths, "showLegend": True,
                       "legendDisplay": "floating", "xAxisVal": "timestamp"},
    }
    return {"configById": config, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1.0},
            "layout": {"direction": "row", "splitPercentage": 55, "first": "3D!scene",
                       "second": {"direction": "column", "splitPercentage": 40, "first": "Image!camera",
                                  "second": {"direction": "column", "first": "Plot!lp", "second": "Plot!poses"}}}}


def team_layout(team_file: str | Path) -> dict[str, Any]:
    """:func:`layout` for the team a team file describes."""
    from .team import load_team

    team = load_team(team_file)
    robots = {rid: RobotInfo(r.body, r.hat, "imitator" if r.role == "imitator" else "demonstrator")
              for rid, r in team.robots.items()}
    return layout(team.name, robots, team.cameras)


def layout_text(team_file: str | Path) -> str:
    """The layout file's text (what deploy/foxglove/<team>.json holds)."""
    return json.dumps(team_layout(team_file), indent=2) + "\n"


# ------------------------------------------------------------------ a picture of a recording's scene


def _matrix_of(q: dict[str, float]) -> list[list[float]]:
    """The rotation matrix of a unit quaternion."""
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    return [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]


def project(calibration: dict[str, Any], camera: dict[str, Any], points: list[tuple[float, float, float]]
            ) -> list[tuple[float, float]]:
    """Field points (m) -> pixels of the camera image, through a recorded ``foxglove.CameraCalibration`` and the
    field -> camera ``foxglove.FrameTransform``: what Foxglove's image panel does to draw the scene on the image."""
    import cv2
    import numpy as np

    rot, c = _matrix_of(camera["rotation"]), camera["translation"]
    # the transform gives the camera's pose in the field (p_field = rot p_cam + c): p_cam = rot^T (p_field - c)
    cam = [[sum(rot[j][i] * (p[j] - c["xyz"[j]]) for j in range(3)) for i in range(3)] for p in points]
    pixels, _ = cv2.projectPoints(np.array(cam, float).reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                  np.array(calibration["K"], float).reshape(3, 3), np.array(calibration["D"], float))
    return [(float(u), float(v)) for u, v in pixels.reshape(-1, 2)]


def camera_transform(transforms: dict[str, Any] | None, camera: str) -> dict[str, Any] | None:
    """The field -> ``camera/<camera>`` transform of a ``foxglove.FrameTransforms`` message, if it holds one."""
    for t in (transforms or {}).get("transforms", []):
        if t["child_frame_id"] == f"camera/{camera}":
            return t
    return None


def last_views(path: str | Path, until: float | None = None,
               keep: dict[str, Callable[[Any], bool]] | None = None) -> dict[str, Any]:
    """The last message of each Foxglove topic of a recording (at or before sim time `until`), JSON-decoded;
    `keep[topic]`: only the last one it accepts."""
    from mcap.reader import make_reader

    last: dict[str, Any] = {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if channel.message_encoding != "json":
                continue
            if until is not None and message.publish_time > until * NS:
                break
            decoded = json.loads(message.data)
            if keep is None or channel.topic not in keep or keep[channel.topic](decoded):
                last[channel.topic] = decoded
    return last


def snapshot(path: str | Path, out: str | Path, until: float | None = None, camera: str = "main") -> Path:
    """Draw a recording's scene as Foxglove's 3D panel shows it from above (field, goals, labelled robots, ball,
    predictions), beside its camera image, into the PNG `out`: a picture of what a recording holds where no
    Foxglove app runs (a headless machine). Uses matplotlib (the report extra)."""
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.patches import Circle, FancyArrow, Rectangle

    views = last_views(path, until, keep={TF_TOPIC: lambda m: camera_transform(m, camera) is not None})
    scene = views.get(SCENE_TOPIC)
    if scene is None:
        raise ValueError(f"{path} holds no {SCENE_TOPIC} (recorded without a vision server?)")
    image = views.get(f"/foxglove/{camera}/image")
    fig, axes = plt.subplots(1, 2 if image else 1, figsize=(14 if image else 8, 5.2), squeeze=False)
    ax = axes[0][0]
    rgb = lambda c: (c["r"], c["g"], c["b"])  # noqa: E731
    for entity in scene["entities"]:
        for cube in entity["cubes"]:
            pos, size = cube["pose"]["position"], cube["size"]
            ax.add_patch(Rectangle((pos["x"] - size["x"] / 2, pos["y"] - size["y"] / 2), size["x"], size["y"],
                                   color=rgb(cube["color"]), alpha=cube["color"]["a"], zorder=1))
        for line in entity["lines"]:
            xs, ys = [q["x"] for q in line["points"]], [q["y"] for q in line["points"]]
            if line["type"] == 1:
                xs, ys = xs + xs[:1], ys + ys[:1]
            ax.plot(xs, ys, color=rgb(line["color"]), linewidth=1.5, zorder=2)
        for cyl in entity["cylinders"]:
            pos = cyl["pose"]["position"]
            ax.add_patch(Circle((pos["x"], pos["y"]), cyl["size"]["x"] / 2, color=rgb(cyl["color"]), zorder=3))
        for sphere in entity["spheres"]:
            pos = sphere["pose"]["position"]
            ax.add_patch(Circle((pos["x"], pos["y"]), max(sphere["size"]["x"] / 2, 0.025),  # a golf ball, visible
                                color=rgb(sphere["color"]), zorder=7))
        for arrow in entity["arrows"]:
            pos, q = arrow["pose"]["position"], arrow["pose"]["orientation"]
            yaw = 2 * math.atan2(q["z"], q["w"])
            length = arrow["shaft_length"] + arrow["head_length"]
            ax.add_patch(FancyArrow(pos["x"], pos["y"], length * math.cos(yaw), length * math.sin(yaw),
                                    width=0.012, head_width=0.04, color=rgb(arrow["color"]), zorder=5))
        for k, text in enumerate(entity["texts"]):
            pos = text["pose"]["position"]
            ax.text(pos["x"] + 0.06, pos["y"] - 0.07 * k, text["text"], color=rgb(text["color"]), fontsize=8,
                    zorder=6, bbox={"facecolor": "black", "alpha": 0.45, "pad": 1.5, "edgecolor": "none"})
    f = DEFAULT_FIELD
    ax.set_xlim(-f.half_length - 0.25, f.half_length + 0.25)
    ax.set_ylim(-f.half_width - 0.2, f.half_width + 0.2)
    ax.set_aspect("equal")
    ax.set_facecolor("#1e1e1e")
    when = scene["entities"][0]["timestamp"]
    ax.set_title(f"{SCENE_TOPIC} (foxglove.SceneUpdate), sim {when['sec'] + when['nsec'] / NS:.2f} s")
    ax.set_xlabel("x (m, field frame)")
    ax.set_ylabel("y (m)")
    if image:
        pixels = cv2.imdecode(np.frombuffer(base64.b64decode(image["data"]), np.uint8), cv2.IMREAD_COLOR)
        axes[0][1].imshow(cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB))
        title = f"/foxglove/{camera}/image (foxglove.CompressedImage)"
        calibration, where = views.get(f"/foxglove/{camera}/calibration"), camera_transform(views.get(TF_TOPIC), camera)
        if calibration is not None and where is not None:  # the scene's robots and ball drawn through the calibration
            tops = [(c["pose"]["position"], c["size"]["z"]) for e in scene["entities"] for c in e["cylinders"]]
            balls = [s["pose"]["position"] for e in scene["entities"] for s in e["spheres"]]
            points = [(p["x"], p["y"], h) for p, h in tops] + [(p["x"], p["y"], p["z"]) for p in balls]
            for k, (u, v) in enumerate(project(calibration, where, points) if points else []):
                axes[0][1].add_patch(Circle((u, v), 9, fill=False, linewidth=1.5,
                                            color="orange" if k >= len(tops) else "cyan"))
            title += f"\nscene drawn through /foxglove/{camera}/calibration and {TF_TOPIC}"
        axes[0][1].set_title(title)
        axes[0][1].axis("off")
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
