"""Marker masks from known 3D marker positions: project, keep what the depth shows, dilate.

Each marker is a sphere; its image is the set of pixel-centre rays that hit it (the true
perspective silhouette, an ellipse, not a disc around the projected centre). A hit pixel is kept
when the sphere's front surface is not behind the scene there:

    z_front <= D + tol,   tol = depth_tol_rel * radius + depth_scale

where D is the depth image (mm). In a depth image that contains the markers (our marker twins'
`depth_marker/`, or a real sensor) D equals z_front up to quantisation (depth_scale); in a
markerless depth D is the host surface behind the marker. An occluder shows up as D < z_front - tol.
The relative part absorbs sensor noise and edge pixels that mix foreground and background; the
default 0.5 r keeps a 6 mm marker masked where a real sensor is within 3 mm. Pixels without depth
(D = 0) are kept: a mask that is too large costs a little inpainting, one too small leaves a marker.
"""
from __future__ import annotations

import cv2
import numpy as np


def sphere_hits(K: np.ndarray, center_cam: np.ndarray, radius: float, shape: tuple[int, int]):
    """Pixels whose centre ray hits the sphere, with the Z-depth (mm) of the first hit.

    Returns (ys, xs, z_front) for the hit pixels, all empty when the sphere is out of view.
    """
    H, W = shape
    c = np.asarray(center_cam, float)
    if c[2] <= radius:  # behind or around the camera centre: never an image marker
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u, v = fx * c[0] / c[2] + cx, fy * c[1] / c[2] + cy
    # conservative pixel radius of the silhouette: the sphere seen at its nearest depth
    r_px = max(fx, fy) * radius / (c[2] - radius) * (1.0 + np.hypot(c[0], c[1]) / c[2]) + 2.0
    x0, x1 = int(max(0, np.floor(u - r_px))), int(min(W - 1, np.ceil(u + r_px)))
    y0, y1 = int(max(0, np.floor(v - r_px))), int(min(H - 1, np.ceil(v + r_px)))
    if x0 > x1 or y0 > y1:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0)
    xs, ys = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
    d = np.stack([(xs - cx) / fx, (ys - cy) / fy, np.ones_like(xs, float)], -1)  # rays with d_z = 1
    dd = (d * d).sum(-1)
    dc = d @ c
    disc = dc**2 - dd * (c @ c - radius**2)
    hit = disc >= 0
    t = (dc[hit] - np.sqrt(disc[hit])) / dd[hit]
    return ys[hit], xs[hit], t  # t is the Z-depth because d_z = 1


def project_markers(K: np.ndarray, centers_cam: np.ndarray, radius, depth_mm: np.ndarray | None,
                    depth_scale: float = 0.1, depth_tol_rel: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """M0 and a per-pixel marker id image (0 none, k + 1 for marker k, the nearest hit wins)."""
    H, W = depth_mm.shape
    radii = np.broadcast_to(np.asarray(radius, float), (len(centers_cam),))
    best = np.full((H, W), np.inf)
    ids = np.zeros((H, W), np.uint16)
    for k, (c, r) in enumerate(zip(np.asarray(centers_cam, float).reshape(-1, 3), radii)):
        ys, xs, z = sphere_hits(K, c, r, (H, W))
        if len(z) == 0:
            continue
        D = depth_mm[ys, xs]
        keep = (D <= 0) | (z <= D + depth_tol_rel * r + depth_scale)
        ys, xs, z = ys[keep], xs[keep], z[keep]
        nearer = z < best[ys, xs]
        best[ys[nearer], xs[nearer]] = z[nearer]
        ids[ys[nearer], xs[nearer]] = k + 1
    return ids > 0, ids


ELEMENTS = {"cross": cv2.MORPH_CROSS, "square": cv2.MORPH_RECT, "disk": cv2.MORPH_ELLIPSE}


def dilate(mask: np.ndarray, iterations: int, element: str = "cross") -> np.ndarray:
    """Binary dilation repeated `iterations` times (cross = the 4 nearest neighbours, as the paper)."""
    if iterations <= 0:
        return mask.copy()
    k = cv2.getStructuringElement(ELEMENTS[element], (3, 3))
    return cv2.dilate(mask.astype(np.uint8), k, iterations=iterations) > 0
