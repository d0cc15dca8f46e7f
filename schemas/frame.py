"""Frame schema v1: the per-frame contract between collector and trainer.

A frame is a plain ``dict[str, value]`` keyed by field name. The schema is built from a
:class:`FrameSchemaConfig` (cameras, LiDAR point budget, BEV layout, teacher taps) so that the shapes
of every field follow from the sensor setup. Geometry is in the ego frame (ISO 8855: x forward, y left,
z up; metres, radians) unless a field says ``frame="world"`` (ISO-oriented world: y up, converted once
at the simulator boundary).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, asdict, replace

import numpy as np

from .bev import get_layout, BevLayout
from .errors import FrameValueError, SchemaError
from .taps import ALL_TAPS, tap_shapes
from .errors import UnknownVersionError

FRAME_SCHEMA_VERSION = 1

# codecs a field may declare; the writers map them to their own encodings
#  raw        exact bytes (zstd-compressed where the format compresses)
#  mask       uint8 masks: bitshuffle + zstd (lossless)
#  f16        stored as float16 (lossy: relative error <= 2**-11, absolute for |x| < 6e-5 below 6e-8)
#  jpeg       encoded image, lossy (bounded mean abs error, see tolerance)
#  png        encoded image, lossless
CODECS = ("raw", "mask", "f16", "jpeg", "png")
IMAGE_CODECS = ("jpeg", "png")  # the codecs that encode a field as images, frame by frame

RULE_IDS = {0: "none", 1: "vehicle_ahead", 2: "pedestrian_ahead", 3: "collision_imminent"}
COMMANDS = {0: "follow", 1: "left", 2: "right", 3: "straight", 4: "change_left", 5: "change_right"}
# columns of the privileged `objects` field: one row per other road user, nearest first, ego frame
OBJECT_COLUMNS = ("valid", "id", "kind", "x", "y", "z", "length", "width", "height", "heading", "vx", "vy")
OBJECT_KINDS = {0: "vehicle", 1: "pedestrian", 2: "static obstacle"}


@dataclass(frozen=True)
class FieldSpec:
    name: str
    dtype: str  # numpy dtype string, or "str"
    shape: tuple[int, ...]
    unit: str = ""
    frame: str = ""  # coordinate frame: "ego", "world", "camera:<name>", "pixel", "" (none)
    rate_hz: float | None = None  # None: the stored frame rate
    codec: str = "raw"
    description: str = ""
    lossy_tol: float = 0.0  # max abs error allowed by the codec (0: bit-exact); for jpeg: mean abs error
    optional: bool = False
    privileged: bool = False  # ground truth a sensor-only agent must never see
    group: str = ""

    def __post_init__(self):
        if self.codec not in CODECS:
            raise SchemaError(f"field {self.name}: unknown codec {self.codec!r}")

    @property
    def np_dtype(self):
        return None if self.dtype == "str" else np.dtype(self.dtype)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["shape"] = list(self.shape)
        return d

    @staticmethod
    def from_dict(d: dict) -> "FieldSpec":
        d = dict(d)
        d["shape"] = tuple(d["shape"])
        return FieldSpec(**d)


@dataclass(frozen=True)
class CameraConfig:
    name: str
    width: int = 160
    height: int = 96
    fov_deg: float = 100.0
    x: float = 0.0  # mount in the ego frame, metres / degrees
    y: float = 0.0
    z: float = 2.5
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)  # k1, k2, p1, p2, k3 (OpenCV order)

    def intrinsics(self) -> np.ndarray:
        f = self.width / 2 / math.tan(math.radians(self.fov_deg) / 2)
        return np.array([[f, 0, self.width / 2], [0, f, self.height / 2], [0, 0, 1]], dtype=np.float32)


# the paper's supplement: four cameras, Brown-Conrady distortion estimated from CARLA
PAPER_DISTORTION = (0.00888296, -0.00130899, 0.00012061, -0.00338673, 0.00028834)


def default_cameras() -> tuple[CameraConfig, ...]:
    # positions from the paper's supplement (its y is CARLA's left-handed y: negated here for ISO y-left)
    return (
        CameraConfig("front", x=1.5, y=0.0, z=2.5, yaw_deg=0.0),
        CameraConfig("left", x=0.0, y=0.3, z=2.5, yaw_deg=90.0),
        CameraConfig("right", x=0.0, y=-0.3, z=2.5, yaw_deg=-90.0),
        CameraConfig("back", x=-1.6, y=0.0, z=2.5, yaw_deg=180.0),
    )


@dataclass(frozen=True)
class FrameSchemaConfig:
    cameras: tuple[CameraConfig, ...] = field(default_factory=default_cameras)
    camera_codec: str = "jpeg"  # "jpeg" (lossy) or "png" (lossless)
    jpeg_quality: int = 90
    camera_depth: bool = False
    camera_semantic: bool = False
    lidar_max_points: int = 8192
    bev_layout: str = "roach15"
    taps: tuple[str, ...] = ALL_TAPS
    feature_codec: str = "f16"  # "f16" or "raw" (float32)
    max_objects: int = 32  # rows of the privileged `objects` field (0: no such field)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["cameras"] = [asdict(c) for c in self.cameras]
        for c in d["cameras"]:
            c["distortion"] = list(c["distortion"])
        d["taps"] = list(self.taps)
        return d

    @staticmethod
    def from_dict(d: dict) -> "FrameSchemaConfig":
        d = dict(d)
        d["cameras"] = tuple(CameraConfig(**{**c, "distortion": tuple(c["distortion"])}) for c in d["cameras"])
        d["taps"] = tuple(d["taps"])
        d.setdefault("max_objects", 0)  # a schema stored before `objects` existed has none
        return FrameSchemaConfig(**d)

    def with_(self, **kw) -> "FrameSchemaConfig":
        return replace(self, **kw)


JPEG_MEAN_ABS_TOL = 4.0  # mean absolute error per pixel (0-255) allowed for jpeg at quality >= 85


class FrameSchema:
    """Ordered field specs built from a config, plus validation of a frame against them."""

    def __init__(self, config: FrameSchemaConfig | None = None):
        self.config = config or FrameSchemaConfig()
        self.layout: BevLayout = get_layout(self.config.bev_layout)
        self.fields: dict[str, FieldSpec] = {f.name: f for f in self._build()}

    # ------------------------------------------------------------------ building
    def _build(self) -> list[FieldSpec]:
        cfg = self.config
        F = FieldSpec
        out: list[FieldSpec] = [
            F("episode_id", "str", (), description="unique across workers", group="meta"),
            F("step", "int64", (), description="policy step index within the episode", group="meta"),
            F("t_ns", "int64", (), unit="ns", description="time since episode start", group="meta"),
            F("seed", "int64", (), description="simulator seed of the episode", group="meta"),
        ]
        img_tol = JPEG_MEAN_ABS_TOL if cfg.camera_codec == "jpeg" else 0.0
        for cam in cfg.cameras:
            p = f"camera.{cam.name}"
            out += [
                F(f"{p}.image", "uint8", (cam.height, cam.width, 3), unit="RGB", frame="pixel",
                  codec=cfg.camera_codec, lossy_tol=img_tol, description=f"{cam.name} camera RGB", group="camera"),
                F(f"{p}.intrinsics", "float32", (3, 3), unit="px", frame=f"camera:{cam.name}",
                  description="pinhole K", group="camera"),
                F(f"{p}.extrinsics", "float32", (4, 4), unit="m", frame="ego",
                  description="camera-to-ego transform (camera axes: x right, y down, z forward)", group="camera"),
                F(f"{p}.distortion", "float32", (5,), description="Brown-Conrady k1 k2 p1 p2 k3", group="camera"),
            ]
            if cfg.camera_depth:
                out.append(F(f"{p}.depth", "float16", (cam.height, cam.width), unit="m", frame="pixel",
                             codec="f16", lossy_tol=0.0, optional=True, privileged=True, group="camera",
                             description="z-depth per pixel (inf-free: sky at 1000 m)"))
            if cfg.camera_semantic:
                out.append(F(f"{p}.semantic", "uint8", (cam.height, cam.width), frame="pixel", codec="mask",
                             optional=True, privileged=True, group="camera",
                             description="0 sky, 1 ground, 2 road, 3 lane marking, 4 vehicle"))
        out += [
            F("lidar.points", "float32", (cfg.lidar_max_points, 5), unit="m", frame="ego", group="lidar",
              description="x, y, z, intensity, ring; rows >= lidar.num_points are zero padding"),
            F("lidar.num_points", "int32", (), group="lidar", description="valid rows of lidar.points"),
            F("imu.accel", "float32", (3,), unit="m/s^2", frame="ego", group="ego", description="specific force"),
            F("imu.gyro", "float32", (3,), unit="rad/s", frame="ego", group="ego", description="angular rate (z = yaw rate)"),
            F("gnss.position", "float64", (3,), unit="m", frame="world", group="ego",
              description="noisy position x, y, z in the ISO world frame"),
            F("speed", "float32", (), unit="m/s", group="ego", description="speedometer"),
            F("ego.pose", "float64", (3,), unit="m,m,rad", frame="world", privileged=True, group="ego",
              description="ground-truth x, y, yaw in the ISO world frame"),
            F("ego.velocity", "float32", (2,), unit="m/s", frame="ego", group="ego", description="vx, vy"),
            F("measurements", "float32", (6,), group="ego",
              description="Roach measurements: prev throttle, steer, brake, gear/5, vx, vy (ego)"),
            F("command", "int8", (), group="route", description="high-level command " + str(COMMANDS)),
            F("target_point", "float32", (2,), unit="m", frame="ego", group="route",
              description="next route target point"),
            F("route.waypoints", "float32", (32, 2), unit="m", frame="ego", group="route",
              description="next route waypoints every 1.5 m (padded with the last); the BEV route channel is "
                          "drawn from exactly these (datatools.bev.draw_route_mask)"),
            F("route.completion", "float32", (), group="route", description="fraction of route length driven"),
            *([F("objects", "float32", (cfg.max_objects, len(OBJECT_COLUMNS)), unit="m,m/s,rad", frame="ego",
                 optional=True, privileged=True, group="objects",
                 description="other road users, nearest first, columns " + ", ".join(OBJECT_COLUMNS) +
                             " (box centre, size and heading in the ego frame; kind " + str(OBJECT_KINDS) +
                             "); rows with valid 0 are padding")] if cfg.max_objects > 0 else []),
            F("bev.masks", "uint8", self.layout.shape, frame="ego", codec="mask", privileged=True, group="bev",
              description=f"privileged BEV raster, layout {self.layout.name}: " + ", ".join(self.layout.channel_names)),
        ]
        shapes = tap_shapes(self.layout.size_px)
        ftol = 0.0 if cfg.feature_codec == "raw" else -1.0  # -1: relative float16 rounding (see CODECS)
        for t in cfg.taps:
            if t not in shapes:
                raise SchemaError(f"unknown teacher tap {t!r}; known: {', '.join(shapes)}")
            out.append(F(f"teacher.{t}", "float32", shapes[t], codec=cfg.feature_codec, lossy_tol=ftol,
                         group="teacher", description=f"frozen teacher tap {t} on the ground-truth BEV"))
        out += [
            F("teacher.alpha", "float32", (2,), group="teacher", description="Beta alpha (accel, steer)"),
            F("teacher.beta", "float32", (2,), group="teacher", description="Beta beta (accel, steer)"),
            F("teacher.value", "float32", (), group="teacher", description="value head"),
            F("action.teacher", "float32", (3,), group="action", description="policy's own throttle, steer, brake"),
            F("action.teacher_native", "float32", (2,), group="action", description="policy's own accel, steer in [-1, 1]"),
            F("action.final", "float32", (3,), group="action", description="applied throttle, steer, brake (after rule)"),
            F("action.final_native", "float32", (2,), group="action", description="applied accel, steer in [-1, 1]"),
            F("action.expert", "float32", (3,), group="action", privileged=True,
              description="expert label for this state (DAgger); NaN-free zeros when not asked, see action.has_expert"),
            F("action.has_expert", "bool", (), group="action", description="action.expert holds a real label"),
            F("action.noise", "float32", (2,), group="action", description="noise added to the applied native action"),
            F("rule_override", "bool", (), group="action", description="the safety rule changed the action"),
            F("rule_id", "int8", (), group="action", description="which rule fired " + str(RULE_IDS)),
            F("only_ap_brake", "bool", (), group="action", description="teacher brake <= 0 and rule fired (DriveAdapter)"),
            F("event.collision", "bool", (), group="event", description="ego collided at this step"),
            F("event.off_road", "bool", (), group="event", description="ego off the drivable area"),
        ]
        return out

    # ------------------------------------------------------------------ access
    def __iter__(self):
        return iter(self.fields.values())

    def __contains__(self, name: str) -> bool:
        return name in self.fields

    def __getitem__(self, name: str) -> FieldSpec:
        try:
            return self.fields[name]
        except KeyError:
            raise SchemaError(f"schema has no field {name!r}") from None

    @property
    def names(self) -> list[str]:
        return list(self.fields)

    def required(self) -> list[FieldSpec]:
        return [f for f in self.fields.values() if not f.optional]

    def to_dict(self) -> dict:
        return {"version": FRAME_SCHEMA_VERSION, "config": self.config.to_dict(),
                "bev_layout": self.layout.to_dict(), "fields": [f.to_dict() for f in self.fields.values()]}

    @staticmethod
    def from_dict(d: dict) -> "FrameSchema":
        v = d.get("version")
        if v != FRAME_SCHEMA_VERSION:
            raise UnknownVersionError(f"frame schema version {v!r} is not known (this drivekit reads {FRAME_SCHEMA_VERSION})")
        return FrameSchema(FrameSchemaConfig.from_dict(d["config"]))

    # ------------------------------------------------------------------ validation
    def validate(self, frame: dict, *, partial: bool = False) -> None:
        """Raise FrameValueError naming the first bad field (missing, wrong shape/dtype, NaN/inf)."""
        for spec in self.fields.values():
            if spec.name not in frame:
                if spec.optional or partial:
                    continue
                raise FrameValueError(f"frame is missing field {spec.name!r}")
            v = frame[spec.name]
            if spec.dtype == "str":
                if not isinstance(v, str) or not v:
                    raise FrameValueError(f"field {spec.name!r} must be a non-empty string, got {type(v).__name__}")
                continue
            a = np.asarray(v)
            if a.shape != spec.shape:
                raise FrameValueError(f"field {spec.name!r} has shape {a.shape}, schema says {spec.shape}")
            if not np.can_cast(a.dtype, spec.np_dtype, casting="same_kind") and a.dtype != spec.np_dtype:
                raise FrameValueError(f"field {spec.name!r} has dtype {a.dtype}, schema says {spec.dtype}")
            if a.dtype.kind == "f" and not np.isfinite(a).all():
                bad = "NaN" if np.isnan(a).any() else "inf"
                raise FrameValueError(f"field {spec.name!r} holds {bad} (step {frame.get('step', '?')}, "
                                      f"episode {frame.get('episode_id', '?')})")
        extra = set(frame) - set(self.fields)
        if extra:
            raise FrameValueError(f"frame has fields the schema does not know: {', '.join(sorted(extra))}")

    def coerce(self, frame: dict) -> dict:
        """Cast every value to its schema dtype (after validate)."""
        out = {}
        for k, v in frame.items():
            spec = self.fields[k]
            out[k] = v if spec.dtype == "str" else np.asarray(v, dtype=spec.np_dtype)
        return out
