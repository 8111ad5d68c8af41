"""Contact sheets: the three twins of a few views side by side, with masks and marker centres."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .bop.reader import camera_K, find_image
from .fileio import read_image, read_json, write_image_atomic
from .geometry import project

TWINS = (("rgb", None), ("rgb_marker", "marker"), ("rgb_markeraug", "markeraug"))


def annotate_view(scene_dir: Path, im_id: int, tile_w: int = 480) -> np.ndarray:
    """One row: no markers | fixed markers | random markers, each annotated."""
    gt = read_json(scene_dir / "scene_gt.json")[str(im_id)]
    K, _ = camera_K(read_json(scene_dir / "scene_camera.json"), str(im_id), scene_dir / "scene_camera.json")
    markers = read_json(scene_dir / "scene_markers.json")[str(im_id)]
    tiles = []
    for folder, variant in TWINS:
        img = read_image(find_image(scene_dir, folder, im_id) or scene_dir / folder / f"{im_id:06d}.png").copy()
        for gt_id in range(len(gt)):
            m = read_image(scene_dir / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png", unchanged=True) > 0
            cs, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(img, cs, -1, (0, 255, 0), 1)
        if variant:
            mm = read_image(scene_dir / f"mask_{variant}" / f"{im_id:06d}.png", unchanged=True) > 0
            cs, _ = cv2.findContours(mm.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(img, cs, -1, (255, 255, 0), 1)
            for mk in markers[variant]:
                c = np.array(mk["center_cam"], float)
                if c[2] <= 0:
                    continue
                u, v = project(K, np.eye(3), np.zeros(3), c[None])[0]
                colour = (0, 255, 255) if mk["visible"] else (255, 0, 0)
                cv2.drawMarker(img, (int(round(u)), int(round(v))), colour,
                               cv2.MARKER_CROSS if mk["visible"] else cv2.MARKER_TILTED_CROSS, 7, 1)
        h, w = img.shape[:2]
        scale = tile_w / w
        img = cv2.resize(img, (tile_w, int(round(h * scale))), interpolation=cv2.INTER_AREA if scale < 1 else
                         cv2.INTER_NEAREST)
        label = f"{scene_dir.name}/{im_id:06d} {folder}"
        cv2.putText(img, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(img)
    return np.concatenate(tiles, axis=1)


def contact_sheet(split_dir: Path, out_path: Path, max_views: int = 6, tile_w: int = 480) -> Path | None:
    """A PNG with up to `max_views` rows taken across the scenes of a split."""
    scenes = sorted(p for p in Path(split_dir).iterdir() if p.is_dir() and p.name.isdigit())
    rows = []
    per_scene = max(1, max_views // max(1, len(scenes)))
    for sd in scenes:
        ids = sorted(int(k) for k in read_json(sd / "scene_gt.json"))
        for im_id in ids[:per_scene]:
            rows.append(annotate_view(sd, im_id, tile_w))
            if len(rows) >= max_views:
                break
        if len(rows) >= max_views:
            break
    if not rows:
        return None
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]
    write_image_atomic(out_path, np.concatenate(rows, axis=0))
    return out_path
