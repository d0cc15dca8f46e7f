"""The typed model of dataset.json, checked once on load (DatasetManifest.from_dict): a wrong-typed member is
refused in one line naming its place and the type expected, before any command uses it."""
from __future__ import annotations

import re
from typing import Any, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt, StrictStr, ValidationError

from .errors import SchemaError

Number = StrictFloat  # strict: an integer is a number, a string or true/false is not


class _Model(BaseModel):
    model_config = ConfigDict(extra="allow", strict=True)


class CameraModel(_Model):
    name: StrictStr
    width: StrictInt = Field(gt=0)
    height: StrictInt = Field(gt=0)
    fov_deg: Number = Field(gt=0, lt=180)
    x: Number = 0.0
    y: Number = 0.0
    z: Number = 0.0
    yaw_deg: Number = 0.0
    pitch_deg: Number = 0.0
    distortion: list[Number] = Field(min_length=5, max_length=5)


class SchemaConfigModel(_Model):
    cameras: list[CameraModel]
    camera_codec: Literal["jpeg", "png"] = "jpeg"
    jpeg_quality: StrictInt = Field(default=90, ge=1, le=100)
    camera_depth: StrictBool = False
    camera_semantic: StrictBool = False
    lidar_max_points: StrictInt = Field(default=8192, ge=1)
    bev_layout: StrictStr = "roach15"
    taps: list[StrictStr]
    feature_codec: Literal["f16", "raw"] = "f16"


class FieldModel(_Model):
    name: StrictStr
    dtype: StrictStr
    shape: list[StrictInt]
    codec: StrictStr = "raw"


class FrameSchemaModel(_Model):
    version: StrictInt
    config: SchemaConfigModel
    bev_layout: dict[str, Any] = Field(default_factory=dict)
    fields: list[FieldModel]


class CountsModel(_Model):
    episodes: StrictInt = Field(ge=0)
    frames: StrictInt = Field(ge=0)
    shards: StrictInt = Field(ge=0)


class ManifestModel(_Model):
    format: Literal["zarr", "mcap"]
    schema_: FrameSchemaModel = Field(alias="schema")
    teacher_sha256: Optional[StrictStr] = None
    teacher: dict[str, Any] = Field(default_factory=dict)
    sim: dict[str, Any] = Field(default_factory=dict)
    collector: dict[str, Any] = Field(default_factory=dict)
    counts: CountsModel = Field(default_factory=lambda: CountsModel(episodes=0, frames=0, shards=0))
    stats: dict[str, Any] = Field(default_factory=dict)
    fps: Number = Field(default=2.0, gt=0)
    version: StrictInt
    description: StrictStr = ""
    dataset_id: Optional[StrictStr] = None


_TYPE_NAMES = {dict: "an object", list: "a list", str: "a string", int: "an integer", float: "a number",
               bool: "true/false", type(None): "null"}


def _explain(err: dict) -> str:
    where = ".".join(str(p) for p in err["loc"]) or "(top level)"
    got = _TYPE_NAMES.get(type(err.get("input")), type(err.get("input")).__name__)
    msg = re.sub(r"a valid dictionary or instance of \w+", "an object", err["msg"])
    msg = msg[0].lower() + msg[1:] if msg else "invalid"
    if err["type"] == "missing":
        return f"{where}: missing"
    return f"{where}: {msg} (got {got}{' ' + repr(err['input']) if not isinstance(err['input'], (dict, list)) else ''})"


def check_manifest(d: dict, source: str) -> None:
    """Raise SchemaError naming the first wrong-typed or missing member of a manifest."""
    try:
        ManifestModel.model_validate(d)
    except ValidationError as e:
        errs = e.errors(include_url=False)
        more = f" (and {len(errs) - 1} more)" if len(errs) > 1 else ""
        raise SchemaError(f"{source}: {_explain(errs[0])}{more}") from None
