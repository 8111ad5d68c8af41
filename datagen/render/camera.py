"""The camera a render uses: intrinsics from camera.json, the recipe or its field of view, checked by the
one camera check every reader of a K shares, before anything is written."""
from __future__ import annotations

from ..bop.reader import camera_json_intrinsics
from ..errors import DatagenError
from ..geometry import Intrinsics, intrinsics_problem
from ..recipe import Recipe


def resolve_intrinsics(recipe: Recipe, resolution: tuple[int, int] | None = None) -> Intrinsics:
    r = recipe.render
    if r.camera_json is not None:
        intr = camera_json_intrinsics(r.camera_json)
    elif r.intrinsics is not None:
        i = r.intrinsics
        intr = Intrinsics(i.fx, i.fy, i.cx, i.cy, *r.resolution)
    else:
        intr = Intrinsics.from_fov(r.hfov_deg, *r.resolution)
    if resolution is not None and tuple(resolution) != (intr.width, intr.height):
        if not all(isinstance(x, int) and 8 <= x <= 8192 for x in resolution):
            raise DatagenError(f"--resolution {resolution[0]}x{resolution[1]}: width and height must be in 8..8192")
        intr = intr.scaled(*resolution)
    where = r.camera_json or "the recipe's render section"
    if not (8 <= intr.width <= 8192 and 8 <= intr.height <= 8192):
        raise DatagenError(f"{where}: image size {intr.width}x{intr.height} must be in 8..8192 per side")
    problem = intrinsics_problem(intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height)
    if problem:
        raise DatagenError(f"{where}: intrinsics {problem}" + (f" (at --resolution {intr.width}x{intr.height})"
                                                              if resolution is not None else ""))
    return intr
