"""The pixels a marker twin can differ in from the markerless render, from the scene's geometry.

A marker changes a pixel only if the ray through it meets the marker (its silhouette), if the
pixel's surface point sees part of a light through the marker (its shadow), or if the point is close
enough to take sky light the marker blocks (its neighbourhood). Markers shadow only what the camera
sees (the renderer makes them transparent to the shadow rays of a path's later vertices), so no
light bounced off a marker's shadow carries a change elsewhere in the frame. Rendering a twin inside
this region only and compositing it onto the markerless render gives the full twin at a fraction of
the cost; `datagen bench` measures how close. Plain numpy: the renderer and the tests share it.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

REACH_RADII = 4.0  # the neighbourhood: surface points within this many marker radii of a centre (docs/render.md, twins)
SLACK_RADII = 4.0  # a pixel's footprint counts up to this many marker radii
PAD_PX = 3  # pixels around the region: the pixel filter (1.5 px), depth edges and grazing surfaces


@dataclass(frozen=True)
class Light:
    """A light in the camera frame (mm): a sphere, or a planar panel bounded by its circumscribed
    sphere and facing `normal` (the panel only lights points on that side)."""
    center: np.ndarray
    radius: float
    normal: np.ndarray | None = None


def camera_lights(lights: list[dict], T_cam_world: np.ndarray) -> list[Light]:
    """`SceneDesc.lights()` (world) in the camera frame of `T_cam_world` (4x4, mm)."""
    R, t = np.asarray(T_cam_world, float)[:3, :3], np.asarray(T_cam_world, float)[:3, 3]
    out = []
    for light in lights:
        c = R @ np.asarray(light["center"], float) + t
        if light["kind"] == "sphere":
            out.append(Light(c, float(light["radius"])))
        elif light["kind"] == "rect":
            out.append(Light(c, float(np.hypot(*light["half_size"])), R @ np.asarray(light["normal"], float)))
        else:
            raise ValueError(f"unknown light kind {light['kind']!r}")
    return out


def surface_points(depth_mm: np.ndarray, K: np.ndarray) -> np.ndarray:
    """H x W x 3 camera-frame points of the depth image (pixel centres at integer coordinates)."""
    H, W = depth_mm.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    z = depth_mm.astype(np.float64)
    return np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], -1)


def shadow(P: np.ndarray, centers: np.ndarray, radii: np.ndarray, light: Light, slack=0.0) -> np.ndarray:
    """Whether each point of P (N x 3) sees part of `light` through any sphere (centers M x 3, radii M),
    or would if it moved by up to `slack` (mm, per point): the cone from the point to the sphere grown
    by the slack overlaps the cone to the light, and the sphere is nearer. Angles are compared by their
    cosines (theta < a + b), which needs no arcsin/arccos per pixel."""
    Lc = np.asarray(light.center, P.dtype)
    e = Lc - P
    dl = np.maximum(np.sqrt(np.einsum("ij,ij->i", e, e)), 1e-6)
    e /= dl[:, None]
    sin_b = np.minimum(light.radius / dl, 1.0)
    cos_b = np.sqrt(1.0 - sin_b ** 2)
    side = None
    if light.normal is not None:  # the panel lights one side: the sphere must lie between the point and its plane
        n = (light.normal / np.linalg.norm(light.normal)).astype(P.dtype)
        h_p = (P - Lc) @ n
        side = h_p > 0
    hit = np.zeros(len(P), bool)
    for c, r in zip(centers, radii):
        d = c - P
        dist = np.maximum(np.sqrt(np.einsum("ij,ij->i", d, d)), 1e-6)
        rr = r + slack
        sin_a = np.minimum(rr / dist, 1.0)
        cos_a = np.sqrt(1.0 - sin_a ** 2)
        cos_t = np.einsum("ij,ij->i", d, e) / dist
        h = (cos_t > cos_a * cos_b - sin_a * sin_b) & (dist - rr < dl)
        if side is not None:
            h &= side & (float((c - Lc) @ n) - rr < h_p)
        hit |= h | (dist <= rr)
    return hit


def footprint(P: np.ndarray, valid: np.ndarray, cap: float) -> np.ndarray:
    """Per pixel, the largest 3D distance (mm, at most `cap`) from its surface point to a valid
    neighbour's: how far the surface its samples hit can lie from the centre's point (grazing
    surfaces, rims between pixel centres)."""
    H, W = valid.shape
    out = np.zeros((H, W), np.float32)
    Pp = np.pad(P, ((1, 1), (1, 1), (0, 0)))
    vp = np.pad(valid, 1)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy or dx:
                q = P - Pp[1 + dy:1 + dy + H, 1 + dx:1 + dx + W]
                d2 = np.einsum("ijk,ijk->ij", q, q)
                out = np.maximum(out, np.where(vp[1 + dy:1 + dy + H, 1 + dx:1 + dx + W], d2, 0.0))
    return np.minimum(np.sqrt(np.where(valid, out, 0.0)), cap)


def influence_region(depth_mm: np.ndarray, K: np.ndarray, centers: np.ndarray, radii, lights: list[Light],
                     silhouette: np.ndarray | None = None, reach: float = REACH_RADII, pad: int = PAD_PX,
                     margin: float = 0.1, slack_radii: float = SLACK_RADII) -> np.ndarray:
    """Boolean H x W mask of the pixels the markers (camera frame, mm) can change.

    `depth_mm` is the markerless depth (0 = nothing hit), `silhouette` the markers' own pixels from
    the twin's label render. Each pixel's point counts with its footprint (`footprint`, at most
    `slack_radii` marker radii); radii are grown by `margin` (fraction) for the shadow test.
    """
    H, W = depth_mm.shape
    mask = np.zeros((H, W), bool) if silhouette is None else np.asarray(silhouette, bool).copy()
    centers = np.asarray(centers, np.float32).reshape(-1, 3)
    radii = np.broadcast_to(np.asarray(radii, np.float32), len(centers))
    valid = depth_mm > 0
    if len(centers) and valid.any():
        P_img = surface_points(depth_mm, K).astype(np.float32)
        slack = footprint(P_img, valid, slack_radii * float(radii.min()))[valid]
        P = P_img[valid]
        hit = np.zeros(len(P), bool)
        for c, r in zip(centers, radii):
            q = P - c
            hit |= np.einsum("ij,ij->i", q, q) < (reach * r + slack) ** 2
        for light in lights:
            hit |= shadow(P, centers, radii * (1.0 + margin), light, slack)
        mask[valid] |= hit
    if pad > 0 and mask.any():
        mask = cv2.dilate(mask.astype(np.uint8), np.ones((2 * pad + 1, 2 * pad + 1), np.uint8)) > 0
    return mask


RENDER_OVERHEAD = 0.01  # one border render's fixed cost, as a share of a full frame's (docs/render.md: measured)
COVER_MARGIN_PX = 2  # borders keep this much more around the region: where single light paths land (docs/render.md)


def _area(b) -> int:
    return (b[2] - b[0]) * (b[3] - b[1])


def _tight(mask: np.ndarray, box) -> tuple[int, int, int, int] | None:
    x0, y0, x1, y1 = box
    sub = mask[y0:y1, x0:x1]
    r, c = np.flatnonzero(sub.any(1)), np.flatnonzero(sub.any(0))
    if not len(r):
        return None
    return x0 + int(c[0]), y0 + int(r[0]), x0 + int(c[-1]) + 1, y0 + int(r[-1]) + 1


def _cut_areas(sub: np.ndarray) -> np.ndarray:
    """For every cut between rows k-1 and k (k = 1 .. h-1), the summed areas of the tight boxes of
    `sub`'s pixels above and below it (prefix and suffix spans, so all cuts cost O(h) after one pass)."""
    h, w = sub.shape
    rows = sub.any(1)
    lo = np.where(rows, sub.argmax(1), w)
    hi = np.where(rows, w - sub[:, ::-1].argmax(1), 0)

    def prefix(lo, hi, rows):
        idx = np.arange(h)
        first = np.minimum.accumulate(np.where(rows, idx, h))
        last = np.maximum.accumulate(np.where(rows, idx, -1))
        width = np.maximum(np.maximum.accumulate(hi) - np.minimum.accumulate(lo), 0)
        return np.where(last >= 0, (last - first + 1) * width, 0)

    above = prefix(lo, hi, rows)
    below = prefix(lo[::-1], hi[::-1], rows[::-1])[::-1]
    return above[:-1] + below[1:]


def _split(mask: np.ndarray, box, overhead: float, depth: int = 0) -> tuple[float, list]:
    """Cover `box`'s part of the mask: its tight box, or, when cheaper, the covers of the two halves
    of the cut (row or column) whose tight boxes are smallest, recursively."""
    t = _tight(mask, box)
    if t is None:
        return 0.0, []
    x0, y0, x1, y1 = t
    whole = _area(t) + overhead
    if _area(t) <= 2 * overhead or depth >= 16:  # two renders of it could not cost less
        return whole, [t]
    sub = mask[y0:y1, x0:x1]
    rows = _cut_areas(sub) if y1 - y0 > 1 else np.zeros(0)
    cols = _cut_areas(sub.T) if x1 - x0 > 1 else np.zeros(0)
    if len(rows) and (not len(cols) or rows.min() <= cols.min()):
        k = y0 + int(rows.argmin()) + 1
        halves = (x0, y0, x1, k), (x0, k, x1, y1)
    elif len(cols):
        k = x0 + int(cols.argmin()) + 1
        halves = (x0, y0, k, y1), (k, y0, x1, y1)
    else:
        return whole, [t]
    (ca, ba), (cb, bb) = (_split(mask, h, overhead, depth + 1) for h in halves)
    return (ca + cb, ba + bb) if ca + cb < whole else (whole, [t])


def region_boxes(mask: np.ndarray, overhead_px: float | None = None,
                 margin_px: int = COVER_MARGIN_PX) -> list[tuple[int, int, int, int]]:
    """Render borders (x0, y0, x1, y1, end exclusive) covering `mask` grown by `margin_px` at the least
    rendered pixels plus `overhead_px` per render (one render's fixed cost, default RENDER_OVERHEAD of
    the frame): the tight box, cut in two along a row or column wherever the halves' covers cost less
    (a guillotine cover: influence regions are unions of discs and shadows, which one box per part
    covers with much empty space). The whole frame when that is cheaper; [] for an empty mask."""
    H, W = mask.shape
    overhead = RENDER_OVERHEAD * W * H if overhead_px is None else float(overhead_px)
    mask = np.asarray(mask, bool)
    if margin_px > 0 and mask.any():
        mask = cv2.dilate(mask.astype(np.uint8), np.ones((2 * margin_px + 1,) * 2, np.uint8)) > 0
    cost, boxes = _split(mask, (0, 0, W, H), overhead)
    if boxes and cost >= W * H + overhead:
        return [(0, 0, W, H)]
    return sorted(boxes)


def boxes_mask(boxes, shape) -> np.ndarray:
    m = np.zeros(shape, bool)
    for x0, y0, x1, y1 in boxes:
        m[y0:y1, x0:x1] = True
    return m


def view_region(scene_dir, im_id: int, variant: str) -> np.ndarray:
    """The influence region of one rendered view's twin, recomputed from the scene's files (markerless
    depth, camera, markers, lights in scene_world.json, the twin's marker mask): for `datagen bench`
    and the tests, which hold the files, not the renderer's memory."""
    from pathlib import Path

    from ..bop.reader import camera_K, find_image, read_depth_mm
    from ..fileio import read_image, read_json
    from ..scene import scene_lights
    sd, key = Path(scene_dir), str(im_id)
    cams = read_json(sd / "scene_camera.json")
    K, ds = camera_K(cams, key, sd / "scene_camera.json")
    depth = read_depth_mm(find_image(sd, "depth", im_id), ds)
    world = read_json(sd / "scene_world.json")
    T = np.eye(4)
    T[:3, :3] = np.reshape(cams[key]["cam_R_w2c"], (3, 3))
    T[:3, 3] = cams[key]["cam_t_w2c"]
    lights = camera_lights(scene_lights(world), T)
    ms = read_json(sd / "scene_markers.json")[key][variant]
    sil = read_image(sd / f"mask_{variant}" / f"{im_id:06d}.png", unchanged=True) > 0
    return influence_region(depth, K, np.reshape([m["center_cam"] for m in ms], (-1, 3)),
                            [m["radius"] for m in ms], lights, sil)
