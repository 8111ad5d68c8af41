"""Independent checks used by the tests: a pixel-centre rasteriser and BOP readers."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np

from datagen.geometry import invert_pose, make_pose

LABEL_FILES = ("scene_gt.json", "scene_camera.json", "scene_gt_info.json", "scene_markers.json")


def rasterize(K, R, t, vertices, faces, shape) -> np.ndarray:
    """Silhouette of a posed mesh: pixels whose centre (integer coordinates) falls in a triangle."""
    H, W = shape
    pc = vertices @ np.asarray(R).T + np.asarray(t).reshape(1, 3)
    uv = (pc @ np.asarray(K).T)
    uv = uv[:, :2] / uv[:, 2:3]
    mask = np.zeros((H, W), bool)
    for tri in uv[faces]:
        x0, y0 = np.floor(tri.min(0)).astype(int)
        x1, y1 = np.ceil(tri.max(0)).astype(int)
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W - 1), min(y1, H - 1)
        if x0 > x1 or y0 > y1:
            continue
        xs, ys = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
        p = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
        a, b, c = tri
        d = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        if abs(d) < 1e-12:
            continue
        w1 = ((b[0] - p[:, 0]) * (c[1] - p[:, 1]) - (b[1] - p[:, 1]) * (c[0] - p[:, 0])) / d
        w2 = ((c[0] - p[:, 0]) * (a[1] - p[:, 1]) - (c[1] - p[:, 1]) * (a[0] - p[:, 0])) / d
        w3 = 1 - w1 - w2
        inside = (w1 >= 0) & (w2 >= 0) & (w3 >= 0)
        mask[p[inside, 1].astype(int), p[inside, 0].astype(int)] = True
    return mask


def far_from(m8: np.ndarray, reach: int) -> np.ndarray:
    """Pixels farther than `reach` from M8 (L2), with one pixel of slack for the distance transform:
    those the learned remover copies byte for byte."""
    d = cv2.distanceTransform((~m8).astype(np.uint8), cv2.DIST_L2, 5)
    return d > reach + 1


def read_mask(path: Path) -> np.ndarray:
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert m is not None, path
    return m > 0


def scenes(ds: Path, split: str = "train_pbr") -> list[Path]:
    return sorted(p for p in (ds / split).iterdir() if p.is_dir() and p.name.isdigit())


def labels(ds: Path, split: str = "train_pbr") -> dict:
    return {f"{sd.name}/{f}": json.loads((sd / f).read_text()) for sd in scenes(ds, split) for f in LABEL_FILES}


def real_style(ds: Path, tmp_path: Path):
    """A capture as a user would bring it: rgb/ holds the marker images, depth/ the sensor depth,
    no scene_markers.json; marker positions come from a motion-capture export."""
    real = tmp_path / "real"
    (real / "train_pbr").mkdir(parents=True)
    shutil.copy(ds / "camera.json", real / "camera.json")
    world = {}
    for sd in scenes(ds):
        dst = real / "train_pbr" / sd.name
        shutil.copytree(sd / "rgb_marker", dst / "rgb")
        shutil.copytree(sd / "depth_marker", dst / "depth")
        for f in ("scene_gt.json", "scene_camera.json"):
            shutil.copy(sd / f, dst / f)
        cams = json.loads((sd / "scene_camera.json").read_text())
        mk = json.loads((sd / "scene_markers.json").read_text())["0"]["marker"]
        Tcw = make_pose(np.array(cams["0"]["cam_R_w2c"]).reshape(3, 3), cams["0"]["cam_t_w2c"])
        Twc = invert_pose(Tcw)
        world[str(int(sd.name))] = [(Twc[:3, :3] @ m["center_cam"] + Twc[:3, 3]).tolist() for m in mk]
    return real, world


def upscaled(ds: Path, dst: Path, F: int) -> Path:
    """A render seen by a camera of F times its resolution (markers F times larger): colour images bicubic,
    depth and masks nearest, intrinsics scaled with pixel centres kept; marker masks are left for
    `datagen masks` to make at the new size."""
    dst.mkdir(parents=True)
    (dst / "models").symlink_to((ds / "models").resolve())
    c = (F - 1) / 2
    cam = json.loads((ds / "camera.json").read_text())
    cam.update(fx=cam["fx"] * F, fy=cam["fy"] * F, cx=cam["cx"] * F + c, cy=cam["cy"] * F + c,
               width=cam["width"] * F, height=cam["height"] * F)
    (dst / "camera.json").write_text(json.dumps(cam))
    for sd in scenes(ds):
        od = dst / "train_pbr" / sd.name
        od.mkdir(parents=True)
        for f in sd.glob("*.json"):
            body = json.loads(f.read_text())
            if f.name == "scene_camera.json":
                for v in body.values():
                    K = v["cam_K"]
                    K[0], K[4], K[2], K[5] = K[0] * F, K[4] * F, K[2] * F + c, K[5] * F + c
            (od / f.name).write_text(json.dumps(body))
        for f in sd.iterdir():
            if not f.is_dir() or f.name.endswith(("_proj", "_d4", "_d8")):
                continue
            (od / f.name).mkdir()
            interp = cv2.INTER_CUBIC if f.name.startswith("rgb") else cv2.INTER_NEAREST
            for p in sorted(f.iterdir()):
                a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
                cv2.imwrite(str(od / f.name / p.name), cv2.resize(a, None, fx=F, fy=F, interpolation=interp))
    return dst
