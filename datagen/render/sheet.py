"""`datagen sheet-materials`: one small render per material family and per HDRI, and a labelled sheet of
them, so the looks can be judged (and every family and map is proven to build and render).

Each family tile: floor and walls of the family (room UVs: planks, tiles), a sphere and a box of it
(object coordinates), under the ceiling panel at 6500 K and a point light. Each HDRI tile: a grey plaster room with an
open ceiling, a metal sphere and a white box, lit by the map alone at strength 1."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .. import appearance
from ..fileio import write_image_atomic
from ..geometry import Intrinsics, look_at_cv, make_pose
from ..objects import ObjectLibrary
from ..scene import Material, ObjectInstance, SceneDesc

ROOM = (2000.0, 2000.0, 1500.0)


def _desc(floor: Material, walls: Material, things: list[tuple[str, list, Material]], hdri: dict | None) -> SceneDesc:
    d = SceneDesc(scene_id=0, split="train_pbr", room_size=ROOM, floor=floor, walls=walls, ceiling_strength=2.0,
                  ceiling_color=(1, 1, 1), point_strength=40.0, point_color=(1, 1, 1),
                  point_location=(300.0, -400.0, 900.0), point_radius=50.0, style="realistic",
                  ceiling_temperature=6500.0, point_temperature=5500.0, ceiling_on=hdri is None,
                  point_on=hdri is None, hdri=hdri)
    for k, (kind, dims, mat) in enumerate(things):
        pose = make_pose(np.eye(3), [(-1) ** k * 70.0, 0.0, dims[2] / 2])
        d.objects.append(ObjectInstance(name=f"distractor_{k:02d}", role="distractor", obj_id=None,
                                        primitive={"kind": kind, "dims": dims}, material=mat, drop_pose=pose.tolist(),
                                        friction=0.5, linear_damping=0.1, angular_damping=0.1, pose=pose.tolist()))
    return d


def sheet_scenes(seed: int = 0) -> list[tuple[str, SceneDesc]]:
    """(label, scene) for every family, then every bundled HDRI; parameters drawn from `seed`."""
    rng = np.random.default_rng(seed)
    out = []
    for fam in appearance.FAMILIES:
        room = Material(kind="family", family=fam, params=appearance.sample_family(rng, fam, on_room=True))
        obj = Material(kind="family", family=fam, params=appearance.sample_family(rng, fam, on_room=False))
        out.append((fam, _desc(room, room, [("sphere", [110.0] * 3, obj), ("box", [90.0, 90.0, 90.0], obj)], None)))
    grey = Material(kind="family", family="plaster", params=appearance.sample_family(rng, "plaster", True))
    grey.params.update(color_a=(0.5, 0.5, 0.5), color_b=(0.45, 0.45, 0.45))
    metal = Material(kind="family", family="metal", params=appearance.sample_family(rng, "metal", False))
    metal.params.update(roughness=0.15, color_a=(0.9, 0.9, 0.9), color_b=(0.88, 0.88, 0.88))
    white = Material(kind="flat", color_a=(0.8, 0.8, 0.8), roughness=0.6)
    for path in appearance.hdri_files(None):
        st = appearance.hdri_stats(path)
        h = {"path": path, "rotation_deg": 0.0, "strength": 1.0, "mean_up": st["mean_up"], "suns": st["suns"]}
        out.append((Path(path).stem, _desc(grey, grey, [("sphere", [110.0] * 3, metal), ("box", [90.0] * 3, white)], h)))
    return out


def _label(img: np.ndarray, text: str) -> np.ndarray:
    img = img.copy()
    scale = max(0.3, img.shape[1] / 400)
    cv2.putText(img, text, (3, int(14 * scale) + 2), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (3, int(14 * scale) + 2), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def render_sheet(out: Path, size: tuple[int, int] = (160, 120), samples: int = 16, seed: int = 0,
                 threads: int = 0) -> dict:
    """Render every tile into `out` (`<label>.png`) and `materials_sheet.png`; returns their paths."""
    from .blender import BlenderScene, _set_matrix, _to_m
    from .scene_render import quiet_stdout
    W, H = size
    intr = Intrinsics.from_fov(60.0, W, H)
    bs = BlenderScene(ObjectLibrary(None), intr, threads)
    cfg = type("Cfg", (), {"samples": samples, "adaptive_threshold": 0.0, "denoiser": "none", "max_bounces": 3,
                           "light_tree": False})()
    tiles, files = [], {}
    try:
        for label, desc in sheet_scenes(seed):
            with quiet_stdout():
                bs.build(desc)
                for inst in desc.objects:
                    _set_matrix(bs.objects[inst.name], _to_m(inst.pose))
                bs.set_camera(look_at_cv(np.array([0.0, -330.0, 250.0]), np.array([0.0, 0.0, 45.0])))
                img, _ = bs.render_beauty(cfg, seed)
            files[label] = out / f"{label}.png"
            write_image_atomic(files[label], img)
            tiles.append(_label(img, label))
    finally:
        bs.close()
    cols = 4
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i:i + cols], 1) for i in range(0, len(tiles), cols)]
    sheet = out / "materials_sheet.png"
    write_image_atomic(sheet, np.concatenate(rows, 0))
    return {"sheet": str(sheet), "tiles": {k: str(v) for k, v in files.items()}}
