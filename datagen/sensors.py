"""Sensor models applied to what Cycles renders (plain numpy, seeded): a depth camera's view of the
exact depth, and a colour camera's view of the linear light.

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

from dataclasses import asdict, dataclass, replace

import cv2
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


def stereo_disparities(fx: float, baseline_mm: float, near_mm: float, width: int) -> int:
    """The disparity search range (a multiple of 16, as OpenCV needs) that reaches the nearest depth of
    the working range, at most half the image width."""
    need = fx * baseline_mm / max(near_mm, 1e-6)
    return int(min(max(16, np.ceil(need / 16) * 16), max(16, width // 2 // 16 * 16)))


def stereo(left: np.ndarray, right: np.ndarray, K: np.ndarray, cfg) -> np.ndarray:
    """Depth (mm, float64, 0 = none) of the left camera from a rectified pair (8-bit RGB; the right
    camera `cfg.stereo_baseline_mm` to the right, same intrinsics) by OpenCV's semi-global matching:
    Z = fx B / d. No depth where matching fails (too little texture, occluded in the right image, the
    left band no disparity reaches) or outside the working range. Deterministic."""
    H, W = left.shape[:2]
    fx, B = float(K[0, 0]), float(cfg.stereo_baseline_mm)
    n = stereo_disparities(fx, B, cfg.range_mm[0], W)
    bs = int(cfg.stereo_block_px)
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=n, blockSize=bs, P1=8 * 3 * bs * bs,
                                 P2=32 * 3 * bs * bs, disp12MaxDiff=1, uniquenessRatio=10, speckleWindowSize=100,
                                 speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    d = sgbm.compute(cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY))
    d = d.astype(np.float64) / 16.0  # OpenCV's fixed point: 4 fractional bits
    z = np.zeros((H, W), np.float64)
    ok = d > 0
    z[ok] = fx * B / d[ok]
    z[(z < cfg.range_mm[0]) | (z > cfg.range_mm[1])] = 0.0
    return z


def sensor_depth(kind: str, depth_mm, rgb, K, seed: int, cfg, right=None) -> np.ndarray | None:
    """The recipe's depth sensor applied to one image (`right`: the stereo pair's right image), or None
    for `exact` (no sensor output)."""
    if kind == "exact":
        return None
    if kind == "kinect_azure":
        return kinect_azure(depth_mm, rgb, K, seed, cfg)
    if kind == "stereo":
        return stereo(rgb, right, K, cfg)
    raise ValueError(f"unknown depth sensor {kind!r}")


@dataclass(frozen=True)
class CameraDraw:
    """One view's colour-camera settings (`sensor.rgb`), drawn once and shared by its three twins."""
    exposure_ev: float
    wb_gains: tuple[float, float, float]  # R, G, B multipliers of linear light; G is 1
    full_well_e: float
    read_noise_e: float
    blur_px: float
    blur_deg: float
    fstop: float | None
    jpeg_quality: int | None
    noise_seed: int

    def record(self) -> dict:
        return asdict(self)


def draw_camera(rng: np.random.Generator, cfg) -> CameraDraw:
    """The view's draw: every field consumes its random numbers in a fixed order whatever the recipe sets
    or turns off, so that changing one effect changes no other draw."""
    def u(r):
        return float(r[0] + (r[1] - r[0]) * rng.random())

    ev = u(cfg.exposure_ev)
    r, b = u(cfg.white_balance), u(cfg.white_balance)
    fw, rn = u(cfg.full_well_e), u(cfg.read_noise_e)
    blur, deg = u(cfg.motion_blur_px), u((0.0, 180.0))
    fstop = u(cfg.defocus_fstop or (1.0, 1.0))
    lo, hi = cfg.jpeg_quality or (1, 1)
    q = min(int(lo + (hi - lo + 1) * rng.random()), hi)
    seed = int(rng.integers(0, 2**63 - 1))
    return CameraDraw(ev, (r, 1.0, b), fw, rn, blur, deg, fstop if cfg.defocus_fstop else None,
                      q if cfg.jpeg_quality else None, seed)


def grey_world(linear: np.ndarray) -> tuple[float, float, float]:
    """A camera's auto white balance: the R, G, B gains that make the image's mean grey (the grey-world
    assumption; like a real camera's, it shifts a scene of one strong colour)."""
    m = np.asarray(linear, np.float64).reshape(-1, 3).mean(0)
    if not (m > 1e-9).all():
        return (1.0, 1.0, 1.0)  # a channel without light: nothing to balance by
    return (float(m[1] / m[0]), 1.0, float(m[1] / m[2]))


def metered_ev(linear: np.ndarray, gains, target: float) -> float:
    """A camera's average metering, in stops: the exposure that brings the view's mean luminance (Rec. 709
    weights, after the white-balance `gains`) to `target` (0.18: middle grey). The brightest 1 % of the
    pixels count at the 99th percentile, so a lamp or a sunlit patch in view does not darken the rest;
    0 for a dark frame (nothing to meter)."""
    x = np.asarray(linear, np.float32).reshape(-1, 3) * np.asarray(gains, np.float32)
    lum = x @ np.asarray([0.2126, 0.7152, 0.0722], np.float32)
    m = float(np.minimum(lum, np.percentile(lum, 99.0)).mean())
    if not m > 1e-9:
        return 0.0
    return float(np.clip(np.log2(target / m), -10.0, 10.0))


def balanced(d: CameraDraw, awb: tuple[float, float, float]) -> CameraDraw:
    """The draw with its white-balance error applied on top of the auto white balance's gains."""
    return replace(d, wb_gains=tuple(float(a * g) for a, g in zip(awb, d.wb_gains)))


def metered(d: CameraDraw, ev: float) -> CameraDraw:
    """The draw with its exposure error applied on top of the metered exposure."""
    return replace(d, exposure_ev=float(ev + d.exposure_ev))


def blur_kernel(length_px: float, angle_deg: float) -> np.ndarray | None:
    """A normalised streak `length_px` long (anti-aliased line): the image of a point while the camera
    turns during the exposure; None below half a pixel."""
    if length_px < 0.5:
        return None
    n = int(np.ceil(length_px)) | 1
    n += 2
    k = np.zeros((n, n), np.float32)
    c, h = (n - 1) / 2.0, length_px / 2.0
    dx, dy = h * np.cos(np.radians(angle_deg)), h * np.sin(np.radians(angle_deg))
    S = 16  # cv2.line's sub-pixel shift: endpoints in 1/16 px
    p0 = (int(round((c - dx) * S)), int(round((c - dy) * S)))
    p1 = (int(round((c + dx) * S)), int(round((c + dy) * S)))
    cv2.line(k, p0, p1, 1.0, 1, cv2.LINE_AA, 4)
    return k / k.sum()


def expose(linear: np.ndarray, d: CameraDraw) -> np.ndarray:
    """What the sensor records of the linear light (H x W x 3 float): exposure and white-balance error,
    the shake streak, then shot and read noise, before any tone curve (noise is signal-dependent only
    in linear light). The noise field is drawn whole from the view's seed, so equal inputs give equal
    outputs pixel by pixel: the twins differ only where their light does (plus the streak's length)."""
    x = np.asarray(linear, np.float32) * np.float32(2.0 ** d.exposure_ev) * np.asarray(d.wb_gains, np.float32)
    k = blur_kernel(d.blur_px, d.blur_deg)
    if k is not None:
        x = cv2.filter2D(x, -1, k, borderType=cv2.BORDER_REFLECT)
    n = np.random.default_rng(d.noise_seed).standard_normal(x.shape, dtype=np.float32)
    e = np.maximum(x, 0.0) * np.float32(d.full_well_e)  # electrons
    sigma = np.sqrt(e + np.float32(d.read_noise_e) ** 2) / np.float32(d.full_well_e)
    return np.maximum(x + sigma * n, 0.0)


def compress(rgb: np.ndarray, d: CameraDraw) -> np.ndarray:
    """The 8-bit image after the camera's JPEG encoder (baseline JPEG codes each 8x8 block, 16x16 with
    chroma subsampling, on its own: twins differ only in the blocks their markers touch)."""
    if d.jpeg_quality is None:
        return rgb
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, d.jpeg_quality])
    if not ok:
        raise RuntimeError("OpenCV could not encode a JPEG")
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()


def coc_px(depth_mm: np.ndarray, focus_mm: float, fstop: float, lens_mm: float, fx: float) -> float:
    """The largest circle of confusion (diameter, px) of a thin lens focused at `focus_mm` over the
    view's depths: how far defocus can carry a marker's change across the image."""
    z = depth_mm[depth_mm > 0]
    if z.size == 0:
        return 0.0
    aperture = lens_mm / fstop
    c = aperture * np.abs(z - focus_mm) / (z * max(focus_mm - lens_mm, 1e-6))  # on the sensor / lens_mm
    return float(c.max() * fx)
