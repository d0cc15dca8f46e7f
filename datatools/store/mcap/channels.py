"""How a FrameSchema maps onto MCAP channels: one topic per sensor stream, Foxglove schemas where one fits.

Every schema field is carried exactly by one topic (``TopicCodec.fields``); a few topics exist only so that a
shard opens in Foxglove as it is (transforms of the ego and of each camera) and carry no field of their own,
the exact values of those poses travel in the ``/frame`` JSON record.

    /frame                      json     drivekit.Frame: scalars, strings, small arrays (<= 16 values), row
    /camera/<name>/image        protobuf foxglove.CompressedImage (jpeg/png bytes, never re-encoded on copy)
    /camera/<name>/calibration  protobuf foxglove.CameraCalibration (K, plumb_bob D)
    /lidar/points               protobuf foxglove.PointCloud (x y z intensity ring, float32)
    /bev                        protobuf foxglove.Grid (one uint8 grid field per BEV channel)
    /teacher/<tap>, ...         protobuf drivekit.Tensor (any other array)
    /tf/ego, /tf/camera/<name>  protobuf foxglove.FrameTransform (view only)
    /bev/colour                 protobuf foxglove.CompressedImage PNG (view only: `drivekit show`'s palette)
    /route                      protobuf foxglove.SceneUpdate line strip of route.waypoints (view only)
    /objects/boxes              protobuf foxglove.SceneUpdate cubes of the `objects` rows (view only)

Coordinate frames are scoped by episode: ``<episode_id>/world`` -> ``<episode_id>/ego`` ->
``<episode_id>/camera_<name>``. Episodes are independent worlds, so one episode's ego never jumps to the next.
View-only topics carry no field; a shard written before one of them existed simply lacks that channel.
"""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.timestamp_pb2 import Timestamp

from schemas.errors import CorruptShardError, FrameValueError, SchemaError
from schemas.frame import OBJECT_COLUMNS, CameraConfig, FieldSpec, FrameSchema
from schemas.proto import Tensor
from ..base import EncodedImage

JSON_MAX_ELEMENTS = 16  # arrays up to this many values go in the JSON record, larger ones in a Tensor
FRAME_TOPIC = "/frame"
EGO_FRAME = "ego"
WORLD_FRAME = "world"
LIDAR_COLUMNS = ("x", "y", "z", "intensity", "ring")
IMAGE_MAGIC = {"jpeg": b"\xff\xd8", "png": b"\x89PNG"}


def camera_frame_id(name: str) -> str:
    return f"camera_{name}"


def episode_frame_id(frame: dict, name: str) -> str:
    """A coordinate frame of one episode: ``<episode_id>/<name>`` (each episode is its own world)."""
    return f"{frame['episode_id']}/{name}"


IDENTITY_POSE = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def stamp(log_time_ns: int) -> Timestamp:
    return Timestamp(seconds=log_time_ns // 1_000_000_000, nanos=log_time_ns % 1_000_000_000)


def yaw_quaternion(yaw: float) -> dict:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}


def matrix_quaternion(r: np.ndarray) -> dict:
    """Quaternion of a 3x3 rotation matrix (Shepperd's method: divide by the largest diagonal term)."""
    r = np.asarray(r, dtype=np.float64)
    tr = np.trace(r)
    if tr > 0:
        s = 2 * math.sqrt(tr + 1)
        q = (0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s)
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2 * math.sqrt(max(1 + r[i, i] - r[j, j] - r[k, k], 1e-12))
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (r[j, i] + r[i, j]) / s
        v[k] = (r[k, i] + r[i, k]) / s
        q = ((r[k, j] - r[j, k]) / s, *v)
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z) or 1.0
    return {"x": x / n, "y": y / n, "z": z / n, "w": w / n}


class TopicCodec:
    """One MCAP channel: which fields it carries and how a frame's values become one message and back."""

    topic: str
    fields: tuple[str, ...] = ()
    required = True  # a message on every row (False: only on rows whose frame holds the field)
    view_only = False  # True: carries no field, exists so that viewers draw the frame (decode gives {})
    message_class = None  # protobuf class; None: JSON

    @property
    def schema_name(self) -> str:
        return self.message_class.DESCRIPTOR.full_name

    def present(self, frame: dict) -> bool:
        return True

    def encode(self, frame: dict, row: int, log_time: int) -> bytes:
        raise NotImplementedError

    def decode(self, payload) -> dict:  # payload: bytes or a memoryview into a chunk
        raise NotImplementedError


class ImageTopic(TopicCodec):
    message_class = CompressedImage

    def __init__(self, cam: CameraConfig, spec: FieldSpec, jpeg_quality: int):
        self.topic = f"/camera/{cam.name}/image"
        self.fields = (spec.name,)
        self.spec = spec
        self.format = spec.codec  # "jpeg" or "png"
        self.frame_name = camera_frame_id(cam.name)
        self.params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if self.format == "jpeg" else []

    def encode_image(self, value) -> bytes:
        if isinstance(value, EncodedImage):
            if value.codec == self.format:
                return self.encode_image(value.data)
            value = self.decode_bytes(value.data)  # another codec: decode once, encode in ours
        if isinstance(value, (bytes, bytearray, memoryview)):
            data = bytes(value)
            if not data.startswith(IMAGE_MAGIC[self.format]):
                raise FrameValueError(f"field {self.spec.name!r}: encoded bytes are not {self.format}")
            return data
        rgb = np.asarray(value)
        if rgb.shape != self.spec.shape or rgb.dtype != np.uint8:
            raise FrameValueError(f"field {self.spec.name!r} has shape {rgb.shape} {rgb.dtype}, "
                                  f"schema says {self.spec.shape} uint8")
        ok, buf = cv2.imencode("." + ("jpg" if self.format == "jpeg" else "png"),
                               cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), self.params)
        if not ok:
            raise FrameValueError(f"field {self.spec.name!r}: OpenCV could not encode the image as {self.format}")
        return buf.tobytes()

    def encode(self, frame, row, log_time):
        return CompressedImage(timestamp=stamp(log_time), frame_id=episode_frame_id(frame, self.frame_name),
                               format=self.format,
                               data=self.encode_image(frame[self.spec.name])).SerializeToString()

    def encoded_bytes(self, payload: bytes) -> bytes:
        return CompressedImage.FromString(payload).data

    def decode_bytes(self, data: bytes) -> np.ndarray:
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None or bgr.shape != self.spec.shape:
            raise CorruptShardError(f"{self.topic}: image does not decode to {self.spec.shape}")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def decode(self, payload):
        return {self.spec.name: self.decode_bytes(self.encoded_bytes(payload))}


class CalibrationTopic(TopicCodec):
    message_class = CameraCalibration

    def __init__(self, cam: CameraConfig):
        self.topic = f"/camera/{cam.name}/calibration"
        self.cam = cam
        self.k_field, self.d_field = f"camera.{cam.name}.intrinsics", f"camera.{cam.name}.distortion"
        self.fields = (self.k_field, self.d_field)

    def encode(self, frame, row, log_time):
        k = np.asarray(frame[self.k_field], dtype=np.float64).reshape(3, 3)
        p = np.zeros((3, 4)); p[:, :3] = k
        return CameraCalibration(
            timestamp=stamp(log_time), frame_id=episode_frame_id(frame, camera_frame_id(self.cam.name)),
            width=self.cam.width,
            height=self.cam.height, distortion_model="plumb_bob", K=k.ravel().tolist(),
            D=np.asarray(frame[self.d_field], dtype=np.float64).ravel().tolist(),
            R=np.eye(3).ravel().tolist(), P=p.ravel().tolist()).SerializeToString()

    def decode(self, payload):
        m = CameraCalibration.FromString(payload)
        return {self.k_field: np.asarray(m.K, dtype=np.float32).reshape(3, 3),
                self.d_field: np.asarray(m.D, dtype=np.float32)}


class PointCloudTopic(TopicCodec):
    """Only the valid rows travel (what Foxglove should draw); the reader pads back to the schema's N_max.

    A frame whose padding rows are not all zero keeps every row, so the round trip stays exact."""

    message_class = PointCloud

    def __init__(self, spec: FieldSpec, count_field: str | None):
        self.topic = "/lidar/points"
        self.spec = spec
        self.fields = (spec.name,)
        self.count_field = count_field
        self.stride = 4 * len(LIDAR_COLUMNS)

    def encode(self, frame, row, log_time):
        pts = np.ascontiguousarray(frame[self.spec.name], dtype="<f4")
        n = len(pts)
        if self.count_field is not None and self.count_field in frame:
            k = int(frame[self.count_field])
            if 0 <= k <= n and not pts[k:].any():
                n = k
        fields = [PackedElementField(name=c, offset=4 * i, type=PackedElementField.FLOAT32)
                  for i, c in enumerate(LIDAR_COLUMNS)]
        return PointCloud(timestamp=stamp(log_time), frame_id=episode_frame_id(frame, EGO_FRAME),
                          point_stride=self.stride, fields=fields, pose=IDENTITY_POSE,
                          data=pts[:n].tobytes()).SerializeToString()

    def decode(self, payload):
        data = PointCloud.FromString(payload).data
        n_max = self.spec.shape[0]
        if len(data) % self.stride or len(data) // self.stride > n_max:
            raise CorruptShardError(f"{self.topic}: {len(data)} bytes of points do not fit ({n_max}, 5) float32")
        out = np.zeros(self.spec.shape, np.float32)
        out[:len(data) // self.stride] = np.frombuffer(data, "<f4").reshape(-1, len(LIDAR_COLUMNS))
        return {self.spec.name: out}


class GridTopic(TopicCodec):
    """The BEV as a foxglove.Grid in the ego frame: one uint8 grid field per layout channel.

    Grid cells run x along a row and y from row to row; the raster's row 0 is the far edge ahead and its
    column 0 the left edge, so rows are stored bottom-up and the grid is yawed -90 degrees: grid x points to
    the ego's right, grid y forward, and the grid's corner sits behind-left of the ego."""

    message_class = Grid

    def __init__(self, schema: FrameSchema, spec: FieldSpec):
        self.topic = "/bev"
        self.spec = spec
        self.fields = (spec.name,)
        lay = schema.layout
        self.cell = 1.0 / lay.px_per_m
        self.channels = lay.channel_names
        self.origin = {"x": -lay.ego_from_bottom_px * self.cell, "y": lay.size_px / 2 * self.cell, "z": 0.0}

    def encode(self, frame, row, log_time):
        m = np.asarray(frame[self.spec.name], dtype=np.uint8)
        c, h, w = m.shape
        cells = np.ascontiguousarray(m.transpose(1, 2, 0)[::-1])
        fields = [PackedElementField(name=n, offset=i, type=PackedElementField.UINT8) for i, n in enumerate(self.channels)]
        return Grid(timestamp=stamp(log_time), frame_id=episode_frame_id(frame, EGO_FRAME),
                    pose={"position": self.origin, "orientation": yaw_quaternion(-math.pi / 2)},
                    column_count=w, cell_size={"x": self.cell, "y": self.cell}, row_stride=w * c, cell_stride=c,
                    fields=fields, data=cells.tobytes()).SerializeToString()

    def decode(self, payload):
        c, h, w = self.spec.shape
        data = Grid.FromString(payload).data
        if len(data) != c * h * w:
            raise CorruptShardError(f"{self.topic}: grid holds {len(data)} bytes, layout needs {c * h * w}")
        cells = np.frombuffer(data, np.uint8).reshape(h, w, c)[::-1]
        return {self.spec.name: np.ascontiguousarray(cells.transpose(2, 0, 1))}


class TensorTopic(TopicCodec):
    message_class = Tensor

    def __init__(self, spec: FieldSpec):
        self.topic = "/" + spec.name.replace(".", "/")
        self.spec = spec
        self.fields = (spec.name,)
        self.required = not spec.optional
        self.stored = np.dtype("float16") if spec.codec == "f16" else spec.np_dtype

    def present(self, frame):
        return frame.get(self.spec.name) is not None

    def encode(self, frame, row, log_time):
        value = frame[self.spec.name]
        with np.errstate(over="ignore"):  # overflow is reported below, by name
            a = np.ascontiguousarray(value, dtype=self.stored.newbyteorder("<"))
        if self.stored == np.float16 and not np.isfinite(a).all() and np.isfinite(value).all():
            raise FrameValueError(f"field {self.spec.name!r} exceeds the float16 range (|x| > 65504); "
                                  "store features with feature_codec='raw'")
        return Tensor(name=self.spec.name, dtype=self.stored.name, shape=a.shape, data=a.tobytes()).SerializeToString()

    def decode(self, payload):
        t = Tensor.FromString(payload)
        if tuple(t.shape) != self.spec.shape:
            raise CorruptShardError(f"{self.topic}: tensor shape {tuple(t.shape)}, schema says {self.spec.shape}")
        a = np.frombuffer(t.data, np.dtype(t.dtype).newbyteorder("<")).reshape(self.spec.shape)
        return {self.spec.name: a.astype(self.spec.np_dtype)}


class EgoTransformTopic(TopicCodec):
    """world -> ego for Foxglove's 3D panel; the exact ego.pose travels in the JSON record."""

    message_class = FrameTransform
    topic = "/tf/ego"
    view_only = True

    def encode(self, frame, row, log_time):
        x, y, yaw = (float(v) for v in frame["ego.pose"])
        return FrameTransform(timestamp=stamp(log_time), parent_frame_id=episode_frame_id(frame, WORLD_FRAME),
                              child_frame_id=episode_frame_id(frame, EGO_FRAME),
                              translation={"x": x, "y": y, "z": 0.0},
                              rotation=yaw_quaternion(yaw)).SerializeToString()

    def decode(self, payload):
        return {}


class CameraTransformTopic(TopicCodec):
    """ego -> camera for Foxglove; the exact extrinsics travel in the JSON record."""

    message_class = FrameTransform
    view_only = True

    def __init__(self, cam: CameraConfig):
        self.topic = f"/tf/camera/{cam.name}"
        self.cam = cam
        self.extrinsics = f"camera.{cam.name}.extrinsics"

    def encode(self, frame, row, log_time):
        t = np.asarray(frame[self.extrinsics], dtype=np.float64)
        return FrameTransform(timestamp=stamp(log_time), parent_frame_id=episode_frame_id(frame, EGO_FRAME),
                              child_frame_id=episode_frame_id(frame, camera_frame_id(self.cam.name)),
                              translation=dict(zip("xyz", t[:3, 3].tolist())),
                              rotation=matrix_quaternion(t[:3, :3])).SerializeToString()

    def decode(self, payload):
        return {}


class BevColourTopic(TopicCodec):
    """The BEV in `drivekit show`'s colours as a PNG image (forward up, ego near the bottom); view only."""

    message_class = CompressedImage
    topic = "/bev/colour"
    view_only = True

    def __init__(self, schema: FrameSchema, spec: FieldSpec):
        # the one palette, shared with the BEV previews
        # deferred: the datatools.bev package imports the simulator's scene state; only this view needs it
        from datatools.bev.colour import bev_colour

        self.colour = lambda masks: bev_colour(masks, schema)
        self.spec = spec

    def encode(self, frame, row, log_time):
        ok, buf = cv2.imencode(".png", self.colour(np.asarray(frame[self.spec.name], np.uint8)))  # BGR in
        if not ok:
            raise FrameValueError("OpenCV could not encode the colour BEV as png")
        return CompressedImage(timestamp=stamp(log_time), frame_id=episode_frame_id(frame, EGO_FRAME), format="png",
                               data=buf.tobytes()).SerializeToString()

    def decode(self, payload):
        return {}


ROUTE_RGBA = {"r": 0.16, "g": 0.47, "b": 0.78, "a": 1.0}  # the colour BEV's route colour


class RouteTopic(TopicCodec):
    """route.waypoints as a foxglove.SceneUpdate line strip in the ego frame (the exact values travel in
    /route/waypoints); view only."""

    message_class = SceneUpdate
    topic = "/route"
    view_only = True

    def encode(self, frame, row, log_time):
        pts = np.asarray(frame["route.waypoints"], np.float64)
        line = LinePrimitive(type=LinePrimitive.LINE_STRIP, pose=IDENTITY_POSE, thickness=0.4, scale_invariant=False,
                             points=[{"x": x, "y": y, "z": 0.05} for x, y in pts.tolist()], color=ROUTE_RGBA)
        entity = SceneEntity(timestamp=stamp(log_time), frame_id=episode_frame_id(frame, EGO_FRAME), id="route",
                             frame_locked=True, lines=[line])
        return SceneUpdate(entities=[entity]).SerializeToString()

    def decode(self, payload):
        return {}


OBJECT_RGBA = {0: {"r": 0.16, "g": 0.71, "b": 0.16, "a": 0.8},   # vehicle: the colour BEV's vehicle green
               1: {"r": 0.86, "g": 0.78, "b": 0.16, "a": 0.8},   # pedestrian
               2: {"r": 0.6, "g": 0.6, "b": 0.6, "a": 0.8}}      # static obstacle


class ObjectBoxesTopic(TopicCodec):
    """The `objects` rows as foxglove.SceneUpdate cubes in the ego frame (exact values: the /objects tensor);
    view only, on the rows whose frame holds the field."""

    message_class = SceneUpdate
    topic = "/objects/boxes"
    view_only = True
    required = False

    def __init__(self, columns: tuple[str, ...]):
        self.col = {n: i for i, n in enumerate(columns)}

    def present(self, frame):
        return frame.get("objects") is not None

    def encode(self, frame, row, log_time):
        c = self.col
        objs = np.asarray(frame["objects"], np.float64)
        cubes = []
        for o in objs[objs[:, c["valid"]] > 0]:
            cubes.append(CubePrimitive(
                pose={"position": {"x": o[c["x"]], "y": o[c["y"]], "z": o[c["z"]]},
                      "orientation": yaw_quaternion(float(o[c["heading"]]))},
                size={"x": o[c["length"]], "y": o[c["width"]], "z": o[c["height"]]},
                color=OBJECT_RGBA.get(int(o[c["kind"]]), OBJECT_RGBA[0])))
        entity = SceneEntity(timestamp=stamp(log_time), frame_id=episode_frame_id(frame, EGO_FRAME), id="objects",
                             frame_locked=True, cubes=cubes,
                             metadata=[{"key": "ids", "value": ",".join(str(int(i)) for i in
                                                                          objs[objs[:, c["valid"]] > 0, c["id"]])}])
        return SceneUpdate(entities=[entity]).SerializeToString()

    def decode(self, payload):
        return {}


class FrameRecordTopic(TopicCodec):
    """Small per-frame values as one JSON object; field names nest on their dots ("action.final" ->
    {"action": {"final": [...]}}) so Foxglove plots them as /frame.action.final[0]."""

    topic = FRAME_TOPIC
    schema_name = "drivekit.Frame"

    def __init__(self, specs: list[FieldSpec]):
        self.specs = {s.name: s for s in specs}
        self.fields = tuple(self.specs)
        self.paths = {s.name: s.name.split(".") for s in specs}
        leaves = {tuple(p) for p in self.paths.values()}
        for p in leaves:
            for i in range(1, len(p)):
                if p[:i] in leaves:
                    raise SchemaError(f"field {'.'.join(p[:i])!r} is both a value and a group of "
                                      f"{'.'.join(p)!r}: the JSON record cannot nest them")

    def json_schema(self) -> dict:
        root: dict = {"type": "object", "properties": {"row": {"type": "integer"}}}
        for name, spec in self.specs.items():
            node = root
            for part in self.paths[name][:-1]:
                node = node["properties"].setdefault(part, {"type": "object", "properties": {}})
            node["properties"][self.paths[name][-1]] = _json_type(spec)
        return root

    def present(self, frame):
        return True

    def encode(self, frame, row, log_time):
        doc: dict = {"row": row}
        for name, path in self.paths.items():
            v = frame.get(name)
            if v is None:
                continue
            node = doc
            for part in path[:-1]:
                node = node.setdefault(part, {})
            node[path[-1]] = v if isinstance(v, str) else np.asarray(v).tolist()
        return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()

    def decode(self, payload):
        doc = json.loads(bytes(payload))
        out = {"row": doc.get("row")}
        for name, path in self.paths.items():
            node = doc
            for part in path:
                node = node.get(part) if isinstance(node, dict) else None
                if node is None:
                    break
            if node is None:
                continue
            spec = self.specs[name]
            out[name] = node if spec.dtype == "str" else np.asarray(node, dtype=spec.np_dtype)
        return out


def _json_type(spec: FieldSpec) -> dict:
    if spec.dtype == "str":
        t: dict = {"type": "string"}
    elif spec.dtype == "bool":
        t = {"type": "boolean"}
    elif np.dtype(spec.dtype).kind in "iu":
        t = {"type": "integer"}
    else:
        t = {"type": "number"}
    for n in reversed(spec.shape):
        t = {"type": "array", "items": t, "minItems": n, "maxItems": n}
    if spec.description:
        t["description"] = spec.description
    return t


class ChannelPlan:
    """All topics of a schema, in a fixed order (the writer registers channels in this order)."""

    def __init__(self, schema: FrameSchema, jpeg_quality: int | None = None):
        self.schema = schema
        quality = schema.config.jpeg_quality if jpeg_quality is None else int(jpeg_quality)
        topics: list[TopicCodec] = []
        carried: set[str] = set()

        def add(t: TopicCodec):
            topics.append(t)
            carried.update(t.fields)

        for cam in schema.config.cameras:
            image = f"camera.{cam.name}.image"
            if image in schema:
                add(ImageTopic(cam, schema[image], quality))
            if f"camera.{cam.name}.intrinsics" in schema and f"camera.{cam.name}.distortion" in schema:
                add(CalibrationTopic(cam))
            if f"camera.{cam.name}.extrinsics" in schema:
                add(CameraTransformTopic(cam))
        if "lidar.points" in schema:
            add(PointCloudTopic(schema["lidar.points"], "lidar.num_points" if "lidar.num_points" in schema else None))
        if "bev.masks" in schema:
            add(GridTopic(schema, schema["bev.masks"]))
            add(BevColourTopic(schema, schema["bev.masks"]))
        if "route.waypoints" in schema:
            add(RouteTopic())
        if "objects" in schema:
            add(ObjectBoxesTopic(OBJECT_COLUMNS))
        if "ego.pose" in schema:
            add(EgoTransformTopic())
        small = []
        for spec in schema:
            if spec.name in carried:
                continue
            if spec.dtype == "str" or int(np.prod(spec.shape, dtype=np.int64)) <= JSON_MAX_ELEMENTS:
                small.append(spec)
            else:
                add(TensorTopic(spec))
        self.frame_record = FrameRecordTopic(small)
        topics.insert(0, self.frame_record)
        carried.update(self.frame_record.fields)
        self.topics = topics
        self.by_topic = {t.topic: t for t in topics}
        self.by_field = {f: t for t in topics for f in t.fields}
        missing = set(schema.names) - set(self.by_field)
        if missing:  # a guard for future schema changes
            raise SchemaError(f"no MCAP channel carries {', '.join(sorted(missing))}")

    def topic_of(self, field: str) -> TopicCodec:
        try:
            return self.by_field[field]
        except KeyError:
            raise SchemaError(f"schema has no field {field!r}") from None
