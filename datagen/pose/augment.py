"""Appearance augmentation of training crops. Geometry is never touched here: labels stay exact.
Deterministic given the generator.

Two policies (`datagen train --augment`):
- `basic`: colour jitter, blur, sensor noise and coarse dropout, mild (the tool's first policy);
- `sim2real`: GDRNPP's list for its PBR-only models (with probability 0.8 a random order of brightness
  x0.1-6, contrast, sharpness, saturation, add, multiply, linear contrast, invert, grey, blur, noise and
  coarse dropout), and the background outside the object's silhouette replaced with probability 0.5 by a
  window of a real photograph: the CC0 environment maps the bpy wheel ships (tone-mapped), nothing
  downloaded. Strengths are GDRNPP's, rescaled from its full-image pixels to the crop where they are sizes.
"""
from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np

from ..errors import DatagenError

POLICIES = ("basic", "sim2real")
# gdr's: measured best on real photos (docs/pose-and-study.md); regress has its own mild jitter (data.make_sample)
DEFAULT_POLICY = "sim2real"
LEGACY_POLICY = "basic"   # what every run made before the policies trained with (its config names none)
BG_PROB = 0.5  # GDRNPP: backgrounds replaced in half the training images
COLOUR_PROB = 0.8
GDRNPP_CROP_PX = 200.0  # a typical crop side in GDRNPP's 640x480 images: its blur sigmas are in those pixels


def augment(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """`basic`: x float32 (S, S, 3) in [0, 1] -> augmented copy."""
    x = x.copy()
    if rng.random() < 0.8:  # colour: brightness, contrast, saturation, per-channel gain
        grey = x.mean(axis=2, keepdims=True)
        x = grey + (x - grey) * rng.uniform(0.5, 1.5)
        x = (x - x.mean()) * rng.uniform(0.7, 1.3) + x.mean()
        x = x * rng.uniform(0.7, 1.3) * rng.uniform(0.9, 1.1, 3) + rng.uniform(-0.08, 0.08)
    if rng.random() < 0.3:  # blur (defocus / motion-free Gaussian)
        sigma = rng.uniform(0.3, 1.2)
        x = cv2.GaussianBlur(x, (0, 0), sigma)
    if rng.random() < 0.5:  # sensor noise
        x = x + rng.normal(0, rng.uniform(0.005, 0.04), x.shape)
    if rng.random() < 0.3:  # coarse dropout: a few rectangles of flat colour (unlabelled occluders)
        S = x.shape[0]
        for _ in range(int(rng.integers(1, 4))):
            w, h = (rng.uniform(0.1, 0.3, 2) * S).astype(int)
            x0, y0 = rng.integers(0, S - w), rng.integers(0, S - h)
            x[y0:y0 + h, x0:x0 + w] = rng.uniform(0, 1, 3)
    return np.clip(x, 0, 1).astype(np.float32)


# --------------------------------------------------------------------------- sim2real

def _grey(x: np.ndarray) -> np.ndarray:
    return (x @ np.array([0.299, 0.587, 0.114], np.float32))[..., None]  # ITU-R 601, as PIL's "L"


def _channels(rng, per_channel: float, lo: float, hi: float) -> np.ndarray:
    """One factor for the image, or (with probability per_channel) one per colour channel."""
    return rng.uniform(lo, hi, 3 if rng.random() < per_channel else 1).astype(np.float32)


_SMOOTH = np.array([[1, 1, 1], [1, 5, 1], [1, 1, 1]], np.float32) / 13  # PIL's SMOOTH: the sharpness base


def _dropout(x, rng):
    S = x.shape[0]
    cells = max(2, round(S / 6.4))  # GDRNPP: 20 px cells in its images, ~1/10 of a crop
    keep = (rng.random((cells, cells)) >= 0.2).astype(np.float32)
    return x * cv2.resize(keep, (S, S), interpolation=cv2.INTER_NEAREST)[..., None]


def _blur(x, rng):
    sigma = rng.uniform(0.0, 3.0) * x.shape[0] / GDRNPP_CROP_PX
    return cv2.GaussianBlur(x, (0, 0), sigma) if sigma > 0.05 else x


def _sharpness(x, rng):
    base = cv2.filter2D(x, -1, _SMOOTH, borderType=cv2.BORDER_REPLICATE)
    return base + rng.uniform(0.0, 50.0) * (x - base)


def _contrast(x, rng):
    m = float(_grey(x).mean())
    return m + rng.uniform(0.2, 50.0) * (x - m)


def _saturation(x, rng):
    g = _grey(x)
    return g + rng.uniform(0.0, 20.0) * (x - g)


def _invert(x, rng):
    flip = rng.random(3) < 0.2
    return np.where(flip, 1.0 - x, x)


# (probability, op): GDRNPP's `code` colour augmentation for its PBR-only models, written for float crops
SIM2REAL_OPS = (
    (0.5, _dropout),
    (0.4, _blur),
    (0.3, _sharpness),
    (0.3, _contrast),
    (0.5, lambda x, rng: x * rng.uniform(0.1, 6.0)),                             # brightness
    (0.3, _saturation),
    (0.5, lambda x, rng: x + _channels(rng, 0.3, -25 / 255, 25 / 255)),          # add
    (0.3, _invert),
    (0.5, lambda x, rng: x * _channels(rng, 0.5, 0.6, 1.4)),                     # multiply, per channel
    (0.5, lambda x, rng: x * rng.uniform(0.6, 1.4)),                             # multiply
    (0.1, lambda x, rng: x + rng.normal(0, 10 / 255, x.shape).astype(np.float32)),  # sensor noise
    (0.5, lambda x, rng: 0.5 + _channels(rng, 0.3, 0.5, 2.2) * (x - 0.5)),       # linear contrast
    (0.5, lambda x, rng: x + rng.uniform(0.0, 1.0) * (_grey(x) - x)),            # towards grey
)


def sim2real_colour(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """With probability COLOUR_PROB, each op of SIM2REAL_OPS with its probability, in a random order,
    clipped after each as 8-bit images are."""
    x = x.astype(np.float32, copy=True)
    if rng.random() >= COLOUR_PROB:
        return x
    for i in rng.permutation(len(SIM2REAL_OPS)):
        p, op = SIM2REAL_OPS[i]
        if rng.random() < p:
            x = np.clip(op(x, rng), 0.0, 1.0).astype(np.float32)
    return x


@functools.lru_cache(maxsize=1)
def backgrounds() -> tuple[np.ndarray, ...]:
    """The environment maps the bpy wheel ships, as sRGB photographs (uint8, ~1024 px wide): the band
    between 60 degrees above and below the horizon (the poles are stretched), exposed to a mean grey of
    0.18 and tone-mapped (Reinhard)."""
    from ..appearance import hdri_files, read_any_image
    try:
        files = hdri_files(None)
    except DatagenError as e:
        raise DatagenError(f"--augment sim2real replaces backgrounds with the environment maps bpy ships: {e}; "
                           f"install the project (`make .venv/.installed`) or use --augment basic") from None
    out = []
    for f in files:
        img = np.maximum(read_any_image(Path(f))[..., :3], 0.0)
        H, W = img.shape[:2]
        img = img[H // 6: H - H // 6]
        if W > 1024:
            img = cv2.resize(img, (1024, round(img.shape[0] * 1024 / W)), interpolation=cv2.INTER_AREA)
        lum = float(_grey(img).mean())
        v = img * (0.18 / max(lum, 1e-6))
        v = v / (1.0 + v)  # Reinhard: the sun and lamps stay inside the range
        srgb = np.where(v <= 0.0031308, 12.92 * v, 1.055 * np.power(v, 1 / 2.4) - 0.055)
        out.append(np.clip(srgb * 255 + 0.5, 0, 255).astype(np.uint8))
    return tuple(out)


def background_window(rng: np.random.Generator, size: int) -> np.ndarray:
    """A random window (a tenth to half the map's height, at any place, mirrored or not) of a random
    map, resized to size x size, float32 in [0, 1]."""
    maps = backgrounds()
    img = maps[int(rng.integers(len(maps)))]
    H, W = img.shape[:2]
    side = int(rng.uniform(0.1, 0.5) * H)
    y0, x0 = int(rng.integers(0, H - side + 1)), int(rng.integers(0, W - side + 1))
    win = img[y0:y0 + side, x0:x0 + side]
    if rng.random() < 0.5:
        win = win[:, ::-1]
    return cv2.resize(np.ascontiguousarray(win), (size, size), interpolation=cv2.INTER_AREA).astype(np.float32) / 255


def replace_background(x: np.ndarray, silhouette: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """With probability BG_PROB, the crop outside the silhouette (float32 (S, S), soft at its edge) becomes a
    background_window; inside it the pixels stay as they are."""
    if rng.random() >= BG_PROB:
        return x
    a = silhouette[..., None].astype(np.float32)
    return (x * a + background_window(rng, x.shape[0]) * (1.0 - a)).astype(np.float32)


def sim2real(x: np.ndarray, silhouette: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """x float32 (S, S, 3) in [0, 1]; silhouette float32 (S, S): the object's whole projected shape
    (occluders inside it stay, as they are part of the object's view) -> augmented copy."""
    return sim2real_colour(replace_background(x, silhouette, rng), rng)
