"""Object coordinates per pixel, by casting each pixel-centre ray at the posed model.

The labels' geometry is exact (masks are the projected model, IoU 1.0), so ray casting the same
mesh through the same K, R, t gives each pixel's model-frame surface point without a second
renderer. Only the one object is cast (occluders ignored): the full, amodal silhouette that
GDR-Net's xyz maps and ZebraPose's code images cover, clipped at the image border.
Rays go through integer pixel coordinates (OpenCV/BOP: pixel centres at integers).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh


@dataclass
class Hits:
    """Pixels (ys, xs) of the silhouette and their model-frame surface points (mm)."""
    ys: np.ndarray
    xs: np.ndarray
    points: np.ndarray  # (N, 3) mm, model frame

    def xyxy(self) -> list[int] | None:
        """Inclusive box (x1, y1, x2, y2) of the hit pixels, as GDR-Net's xyz files store it."""
        if len(self.xs) == 0:
            return None
        return [int(self.xs.min()), int(self.ys.min()), int(self.xs.max()), int(self.ys.max())]


def cast_object(tm: trimesh.Trimesh, K: np.ndarray, R: np.ndarray, t: np.ndarray, shape: tuple[int, int]) -> Hits:
    """First hit of every pixel ray inside the model's projected box (plus 1 px)."""
    H, W = shape
    K, R, t = np.asarray(K, float), np.asarray(R, float), np.asarray(t, float).reshape(3)
    pc = tm.vertices @ R.T + t
    empty = Hits(np.zeros(0, int), np.zeros(0, int), np.zeros((0, 3)))
    front = pc[:, 2] > 1e-6
    if not front.any():
        return empty
    uv = pc[front] @ K.T
    uv = uv[:, :2] / uv[:, 2:3]
    x0, y0 = np.floor(uv.min(0)).astype(int) - 1
    x1, y1 = np.ceil(uv.max(0)).astype(int) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W - 1), min(y1, H - 1)
    if x0 > x1 or y0 > y1:
        return empty
    xs, ys = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
    xs, ys = xs.ravel(), ys.ravel()
    rays_cam = np.stack([xs, ys, np.ones_like(xs)], 1).astype(float) @ np.linalg.inv(K).T
    # in the model frame: origin at the camera centre, directions rotated by R^T
    origin = -R.T @ t
    dirs = rays_cam @ R  # (R^T d)^T = d^T R
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    loc, ray_idx, _ = tm.ray.intersects_location(np.broadcast_to(origin, dirs.shape), dirs, multiple_hits=False)
    if len(ray_idx) == 0:
        return empty
    order = np.argsort(ray_idx)
    ray_idx, loc = ray_idx[order], loc[order]
    return Hits(ys[ray_idx], xs[ray_idx], np.asarray(loc, float))


def xyz_crop(hits: Hits, shape: tuple[int, int]) -> dict:
    """GDR-Net's xyz record: float16 model coordinates in metres over the inclusive box `xyxy`,
    0 outside the silhouette; an object with no pixel gets a zero image over the whole frame."""
    H, W = shape
    box = hits.xyxy()
    if box is None:
        return {"xyz_crop": np.zeros((H, W, 3), np.float16), "xyxy": [0, 0, W - 1, H - 1]}
    x1, y1, x2, y2 = box
    crop = np.zeros((y2 - y1 + 1, x2 - x1 + 1, 3), np.float32)
    crop[hits.ys - y1, hits.xs - x1] = hits.points / 1000.0
    return {"xyz_crop": crop.astype(np.float16), "xyxy": box}
