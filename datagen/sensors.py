"""Depth-sensor models applied to the exact rendered depth (plain numpy, seeded).

`kinect_azure`: a time-of-flight camera as BlenderProc models one. Each pixel reads the exact depth a
Gaussian lateral shift away (~0.25 px: the sensor's footprint and calibration jitter), plus axial
noise growing with distance (sigma = a + b z + c z^2 mm, z in metres; by default about 0.6 mm at
0.4 m, 1 mm at 1 m and 3.6 mm at 3 m), and no depth (0) where the surface is dark (too little
signal returns), seen at a grazing angle, or outside the working range.

Every random field is drawn for the whole image in a fixed order from the view's seed, whatever the
content: the three marker twins, given the same seed, get the same shifts and noise, so their noisy
depths differ only where their exact depth or image differ, i.e. near the markers.
"""
from __future__ import annotations

import numpy as np

from .markers.influence import surface_points


def grazing_mask(depth_mm: np.ndarray, K: np.ndarray, max_deg: float) -> np.ndarray:
    """Pixels whose surface (normal from the depth's neighbours) is seen more than `max_deg` off its
    normal; pixels next to a hole or the image border count as not grazing."""
    P = surface_points(depth_mm, K)
    du = np.zeros_like(P)
    dv = np.zeros_like(P)
    du[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dv[1:-1] = P[2:] - P[:-2]
    n = np.cross(du, dv)
    nn = np.linalg.norm(n, axis=-1)
    ray = P / np.maximum(np.linalg.norm(P, axis=-1, keepdims=True), 1e-9)
    cos = np.abs(np.einsum("ijk,ijk->ij", n, ray)) / np.maximum(nn, 1e-12)
    valid = (depth_mm > 0) & (nn > 0)
    for axis, shift in ((0, 1), (0, -1), (1, 1), (1, -1)):  # a neighbour without depth: no normal
        valid &= np.roll(depth_mm > 0, shift, axis=axis)
    return valid & (cos < np.cos(np.radians(max_deg)))


def kinect_azure(depth_mm: np.ndarray, rgb: np.ndarray, K: np.ndarray, seed: int, cfg) -> np.ndarray:
    """Noisy depth (mm, float64, 0 = none) of a view from its exact depth and its 8-bit RGB image;
    `cfg` is the recipe's `sensor` section."""
    H, W = depth_mm.shape
    rng = np.random.default_rng(seed)
    shift = rng.normal(0.0, cfg.lateral_sigma_px, (2, H, W))  # drawn first, always: twins share it
    axial = rng.standard_normal((H, W))
    v, u = np.mgrid[0:H, 0:W]
    us = np.clip(np.rint(u + shift[0]).astype(int), 0, W - 1)
    vs = np.clip(np.rint(v + shift[1]).astype(int), 0, H - 1)
    z = depth_mm[vs, us].astype(np.float64)
    zm = z / 1000.0
    a, b, c = cfg.axial_sigma_mm
    out = z + axial * (a + b * zm + c * zm ** 2)
    grey = np.asarray(rgb, np.float64).mean(-1) / 255.0
    holes = (z <= 0) | (grey[vs, us] < cfg.dark_below) | (z < cfg.range_mm[0]) | (z > cfg.range_mm[1])
    holes |= grazing_mask(depth_mm, K, cfg.grazing_deg)[vs, us]
    out[holes] = 0.0
    return out


def sensor_depth(kind: str, depth_mm, rgb, K, seed: int, cfg) -> np.ndarray | None:
    """The recipe's depth sensor applied to one image, or None for `exact` (no sensor output)."""
    if kind == "exact":
        return None
    if kind == "kinect_azure":
        return kinect_azure(depth_mm, rgb, K, seed, cfg)
    raise ValueError(f"unknown depth sensor {kind!r}")
