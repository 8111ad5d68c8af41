"""Pixel-centre rays cast at one posed model (trimesh + Embree): exact silhouettes and surface points.

The labels' geometry is exact (masks are the projected model), so casting the same mesh through
the same K, R, t gives each pixel's model-frame surface point, and the part of the silhouette
outside the image (BOP's amodal box and pixel count), without a second renderer. Only the one
object is cast (occluders ignored). Rays go through integer pixel coordinates (OpenCV/BOP: pixel
centres at integers).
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


def cast_object(tm: trimesh.Trimesh, K: np.ndarray, R: np.ndarray, t: np.ndarray, shape: tuple[int, int],
                canvas: tuple[int, int, int, int] | None = None, outside_only: bool = False) -> Hits:
    """First hit of every pixel ray inside the model's projected box (plus 1 px), within `canvas`
    (inclusive x0, y0, x1, y1; default the image) and, with `outside_only`, outside the image."""
    H, W = shape
    K, R, t = np.asarray(K, float), np.asarray(R, float), np.asarray(t, float).reshape(3)
    cx0, cy0, cx1, cy1 = canvas or (0, 0, W - 1, H - 1)
    pc = tm.vertices @ R.T + t
    empty = Hits(np.zeros(0, int), np.zeros(0, int), np.zeros((0, 3)))
    front = pc[:, 2] > 1e-6
    if not front.any():
        return empty
    if front.all():
        uv = pc @ K.T
        uv = uv[:, :2] / uv[:, 2:3]
        x0, y0 = np.floor(uv.min(0)).astype(int) - 1
        x1, y1 = np.ceil(uv.max(0)).astype(int) + 1
    else:  # the model crosses the camera plane: its projection is unbounded, the canvas bounds it
        x0, y0, x1, y1 = cx0, cy0, cx1, cy1
    x0, y0, x1, y1 = max(x0, cx0), max(y0, cy0), min(x1, cx1), min(y1, cy1)
    if x0 > x1 or y0 > y1:
        return empty
    xs, ys = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
    xs, ys = xs.ravel(), ys.ravel()
    if outside_only:
        keep = (xs < 0) | (ys < 0) | (xs >= W) | (ys >= H)
        xs, ys = xs[keep], ys[keep]
        if len(xs) == 0:
            return empty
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


def cast_scene(parts: list[trimesh.Trimesh], K: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Z-depth (mm, 0 = nothing) and part index (-1 = nothing) of every pixel-centre ray against
    meshes already in the camera frame: the labels a one-sample label render gives, by Embree."""
    H, W = shape
    sizes = [len(p.faces) for p in parts]
    scene = trimesh.util.concatenate(parts)
    owner = np.repeat(np.arange(len(parts)), sizes)
    xs, ys = np.meshgrid(np.arange(W), np.arange(H))
    dirs = np.stack([xs.ravel(), ys.ravel(), np.ones(H * W)], 1) @ np.linalg.inv(np.asarray(K, float)).T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    tri, ray, loc = scene.ray.intersects_id(np.zeros_like(dirs), dirs, multiple_hits=False, return_locations=True)
    depth, index = np.zeros(H * W), np.full(H * W, -1)
    depth[ray] = loc[:, 2]
    index[ray] = owner[tri]
    return depth.reshape(H, W), index.reshape(H, W)
