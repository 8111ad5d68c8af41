"""Marker positions for a user's dataset (e.g. a motion-capture export), validated.

Two frames are supported (mm):

    {"frame": "object", "radius": 6.0,
     "objects": {"<obj_id>": [[x, y, z], ...]}}           # model frame; posed by scene_gt.json

    {"frame": "world", "radius": 6.0,
     "scenes": {"<scene_id>": [[x, y, z], ...]},           # world frame, static in a scene
     "images": {"<scene_id>/<im_id>": [[x, y, z], ...]}}   # world frame per image (moving objects)

World positions are mapped into each camera with cam_R_w2c / cam_t_w2c from scene_camera.json.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from ..errors import DatagenError
from ..fileio import read_json

Point = tuple[float, float, float]
# A tracked object carries a few to a few dozen markers (the renderer places at most 50); 1000 per
# entry is far above any real layout. 16 MiB holds ~400k positions as tools write them (~40 bytes
# each), 20 markers for each of 20k images: a larger file is not a markers file, and parsing it
# would take minutes before any check could speak.
MAX_MARKERS_PER_ENTRY = 1000
MARKERS_MAX_BYTES = 16 << 20
Points = Annotated[list[Point], Field(max_length=MAX_MARKERS_PER_ENTRY)]


class MarkerFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    frame: Literal["object", "world"]
    radius: float = Field(6.0, gt=0, le=100, description="mm; the markers the paper tracks are 6-12 mm spheres")
    objects: dict[str, Points] = Field(default_factory=dict)
    scenes: dict[str, Points] = Field(default_factory=dict)
    images: dict[str, Points] = Field(default_factory=dict)

    @field_validator("objects", "scenes", "images")
    @classmethod
    def _finite(cls, v):
        for key, pts in v.items():
            for p in pts:
                if not all(math.isfinite(x) for x in p):
                    raise ValueError(f"entry '{key}' has a non-finite position {list(p)}")
        return v


def load_marker_file(path: Path) -> MarkerFile:
    path = Path(path)
    data = read_json(path, "markers (--markers)", MARKERS_MAX_BYTES)
    try:
        mf = MarkerFile.model_validate(data)
    except ValidationError as e:
        err = e.errors()[0]
        loc = ".".join(str(p) for p in err["loc"])
        raise DatagenError(f"{path}: field '{loc}': {err['msg']}") from None
    if mf.frame == "object" and not mf.objects:
        raise DatagenError(f"{path}: frame 'object' needs an 'objects' mapping obj_id -> marker centres")
    if mf.frame == "world" and not (mf.scenes or mf.images):
        raise DatagenError(f"{path}: frame 'world' needs 'scenes' or 'images' with marker centres")
    return mf
