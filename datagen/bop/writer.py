"""Writers for BOP dataset-level files (camera.json, models/) shared by every stage."""
from __future__ import annotations

import shutil
from pathlib import Path

from ..fileio import read_json, write_json_atomic
from ..geometry import Intrinsics
from ..objects import ObjectLibrary


def camera_json(intr: Intrinsics, depth_scale: float) -> dict:
    return {"cx": intr.cx, "cy": intr.cy, "fx": intr.fx, "fy": intr.fy, "width": intr.width,
            "height": intr.height, "depth_scale": depth_scale}


def write_models(library: ObjectLibrary, obj_ids: list[int], out_dir: Path) -> None:
    """Copy the models a dataset uses (PLY, textures) and their models_info entries."""
    out_dir.mkdir(parents=True, exist_ok=True)
    info = {}
    for oid in sorted(set(obj_ids)):
        model = library.get(oid)
        for src in [model.ply_path] + ([model.mesh.texture] if model.mesh.texture else []):
            dst = out_dir / src.name
            if not dst.exists() or dst.stat().st_size != src.stat().st_size:
                tmp = dst.with_name(f".{dst.name}.tmp")
                shutil.copyfile(src, tmp)
                tmp.replace(dst)
        info[str(oid)] = model.info
    write_json_atomic(out_dir / "models_info.json", info)


def write_scene_json(scene_dir: Path, name: str, data: dict) -> None:
    write_json_atomic(scene_dir / name, data)


def load_scene_json(scene_dir: Path, name: str) -> dict:
    return read_json(scene_dir / name)
