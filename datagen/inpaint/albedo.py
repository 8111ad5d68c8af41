"""The model-albedo prior: what a target looks like under its marker, from its own textured model.

A marker hides part of the object it sits on, but the labels know that part: the object's model at the
label pose gives every hidden pixel its albedo (texture or vertex colour), and a ring of pixels just
around the hole, on the same object, tells how that object is lit there. Each channel of the linear image
is fitted over the ring as gain x albedo + offset, both planes across the hole (the gain for diffuse
light, the offset for specular and ambient light, which a pure ratio would wrongly scale by dark texels),
and the fit applied to the hidden albedo is a guess that knows the texture under the marker: a print, an
edge of a label, a letter, which no fill from the neighbourhood can know. Inside the holes of textured
targets on 25 held-out ycbv5 images (marker twin) it reached 28.7 dB where the version 2 remover reached
22.2 (constant gain and offset: 26.0; a ratio image / albedo carried in by Telea: 19.6). The version 3
remover starts from it where it is known and learns the rest.

Only what the labels give is used (models, poses, K, `mask_visib/`), so real captures with BOP labels
(mocap poses) get the prior too; objects without texture or colours, pixels of other objects and
datasets without models get none (the remover then runs on the fill from the neighbourhood alone).
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.ndimage import map_coordinates

from ..appearance import srgb_to_linear as _decode
from ..bop.reader import label_pose
from ..errors import DatagenError
from ..fileio import read_image
from ..markers.masks import dilate

RING = 3          # px around the hole where the light on the object is fitted (5: -0.5 dB, constant fits)
MARGIN = 8        # px around a training crop's holes where the albedo is known (the ring at any crop scale)
SUBPIXEL = (-0.25, 0.25)  # 2 x 2 rays per pixel, the texture's average over it (3 x 3: +0.2 dB with constant fits, twice the time)
MIN_ALBEDO = 0.02  # linear; the gain-only fit's floor for a dark ring
AFFINE_MIN_STD = 0.02  # linear albedo spread in the ring below which only a gain is fitted
PLANE_MIN_RING = 20  # ring pixels below which the light is fitted as constants, not planes
RIDGE = 0.1  # damping of the planes' slopes (0.001-0.1 within 0.05 dB; 1: -0.5 dB)
PAD = 8           # px of context around each part of the hole (the ring lies within it)


def uses_albedo(config: dict) -> bool:
    """Whether a remover model reads the prior (version 3 inputs); here, so callers need not import torch."""
    return "albedo_known" in config.get("inputs", ())


def _decode8(x: np.ndarray) -> np.ndarray:
    return _decode(np.asarray(x, np.float32) / 255.0).astype(np.float32)


_LUT = _decode8(np.arange(256))  # uint8 input: a table look-up, the same values (a texture: 20x faster)


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """8-bit sRGB values (0-255) to linear float32 (0-1)."""
    x = np.asarray(x)
    return _LUT[x] if x.dtype == np.uint8 else _decode8(x)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return (255.0 * np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)).astype(np.float32)


@dataclass
class _Model:
    tm: object                  # trimesh.Trimesh (Embree ray casting when embreex is installed)
    faces: np.ndarray
    uv: np.ndarray | None
    texture: np.ndarray | None  # float32 HxWx3, linear
    colors: np.ndarray | None   # float32 Nx3, linear


class AlbedoModels:
    """The textured or vertex-coloured models of a BOP `models/` folder, read on first use."""

    def __init__(self, models_dir: Path | None):
        self.dir = Path(models_dir) if models_dir else None
        self._cache: dict[int, _Model | None] = {}
        self._lock = threading.Lock()  # `datagen inpaint`'s image threads share one set of models

    def get(self, obj_id: int) -> _Model | None:
        with self._lock:
            if obj_id not in self._cache:
                self._cache[obj_id] = self._load(obj_id)
            return self._cache[obj_id]

    def _load(self, obj_id: int) -> _Model | None:
        if self.dir is None:
            return None
        path = self.dir / f"obj_{obj_id:06d}.ply"
        if not path.is_file():
            return None
        from ..ply import read_ply
        md = read_ply(path)
        tex = None
        if md.uv is not None and md.texture is not None:
            tex = srgb_to_linear(read_image(md.texture))  # 8-bit RGB, whatever the file holds
        colors = srgb_to_linear(md.colors) if md.colors is not None and tex is None else None
        if tex is None and colors is None:
            return None
        tm = md.trimesh()
        # one ray here, under the lock: trimesh builds its Embree scene on first use, and the image threads
        # then only query it
        tm.ray.intersects_id(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]), multiple_hits=False)
        return _Model(tm, md.faces, md.uv if tex is not None else None, tex, colors)


def _cast_albedo(m: _Model, K: np.ndarray, R: np.ndarray, t: np.ndarray, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """Linear albedo (N, 3) where the pixel's 2 x 2 rays hit the posed model, NaN where none does."""
    import trimesh
    offs = [(dx, dy) for dy in SUBPIXEL for dx in SUBPIXEL]
    px = np.concatenate([xs + dx for dx, _ in offs]).astype(float)
    py = np.concatenate([ys + dy for _, dy in offs]).astype(float)
    dirs = np.stack([px, py, np.ones_like(px)], 1) @ np.linalg.inv(K).T @ R  # model frame: R^T d
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origin = -R.T @ t
    loc, ray, tri = m.tm.ray.intersects_location(np.broadcast_to(origin, dirs.shape), dirs, multiple_hits=False)
    acc = np.zeros((len(px), 3), np.float32)
    hit = np.zeros(len(px), bool)
    if len(ray):
        bary = trimesh.triangles.points_to_barycentric(m.tm.triangles[tri], loc)
        if m.texture is not None:
            uv = np.einsum("ij,ijk->ik", bary, m.uv[m.faces[tri]])
            h, w = m.texture.shape[:2]
            u = (uv[:, 0] % 1.0) * w - 0.5
            v = (1.0 - uv[:, 1] % 1.0) * h - 0.5  # v up
            c = np.stack([map_coordinates(m.texture[..., ch], [v, u], order=1, mode="grid-wrap")
                          for ch in range(3)], -1)  # cv2.remap takes at most 32767 points a row
        else:
            c = np.einsum("ij,ijk->ik", bary, m.colors[m.faces[tri]])
        acc[ray], hit[ray] = c, True
    n = len(xs)
    acc, hit = acc.reshape(len(offs), n, 3), hit.reshape(len(offs), n)
    cnt = hit.sum(0)
    out = np.full((n, 3), np.nan, np.float32)
    ok = cnt > 0
    out[ok] = acc.sum(0)[ok] / cnt[ok, None]
    return out


def albedo_map(models: AlbedoModels, instances: list[dict], K, regions: np.ndarray | None, m0: np.ndarray,
               margin: int = RING + 1, where: str = "scene_gt.json"):
    """(albedo, valid): the visible targets' albedo as 8-bit sRGB (HxWx3 uint8) near the markers (M0 grown by
    1 + `margin` px: the ring and a pixel more at inference, MARGIN for training crops drawn at other scales),
    and where it is known (HxW bool). None where nothing is known: no regions (masks), no
    model with texture or colours under a marker. `instances`: scene_gt's entries of the image, whose poses
    are checked as every pose reader checks them (`where` names the file and image in the message)."""
    if regions is None or not m0.any():
        return None
    near = dilate(dilate(m0, 1, "square"), margin, "square")
    H, W = m0.shape
    srgb = np.zeros((H, W, 3), np.uint8)
    valid = np.zeros((H, W), bool)
    K = np.asarray(K, float).reshape(3, 3)
    for j, inst in enumerate(instances):
        own = near & (regions == j + 1)
        if not own.any():
            continue
        m = models.get(int(inst["obj_id"]))
        if m is None:
            continue
        R, t = label_pose(inst, f"{where} instance {j}")
        ys, xs = np.nonzero(own)
        a = _cast_albedo(m, K, R, t, ys, xs)
        ok = ~np.isnan(a[:, 0])
        srgb[ys[ok], xs[ok]] = np.rint(linear_to_srgb(a[ok])).astype(np.uint8)  # the cast pixels only
        valid[ys[ok], xs[ok]] = True
    if not valid.any():
        return None
    return srgb, valid


def _fit_light(alb: np.ndarray, img: np.ndarray, ring: np.ndarray, target: np.ndarray, box, size: int) -> np.ndarray:
    """sRGB estimate of the window from its linear albedo: per channel, image = gain x albedo + offset with
    gain and offset planes across the hole (the light changes over a curved or shadowed surface; constant
    ones did 1.7-2.7 dB worse inside the holes), fitted over the ring by ridge-damped least squares
    (the slopes only: RIDGE x pixels); a ring of fewer than PLANE_MIN_RING pixels fits constants, and one
    of a single albedo a gain alone (the offset cannot be told from it)."""
    y0, y1, x0, x1 = box
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
    iy, ix = np.nonzero(target)
    half = max(size, 4) / 2.0
    yy, xx = (yy - (iy.mean() + y0)) / half, (xx - (ix.mean() + x0)) / half
    est = np.empty(img.shape, np.float32)
    n = int(ring.sum())
    for ch in range(3):
        a = alb[..., ch]
        if n >= PLANE_MIN_RING:
            feats = np.stack([a, a * xx, a * yy, np.ones_like(a), xx, yy], -1)
            X, Y = feats[ring].astype(np.float64), img[..., ch][ring].astype(np.float64)
            damp = np.sqrt(RIDGE * n) * np.diag([0.0, 1, 1, 0, 1, 1])[[1, 2, 4, 5]]  # rows: the four slopes
            coef = np.linalg.lstsq(np.vstack([X, damp]), np.concatenate([Y, np.zeros(4)]), rcond=None)[0]
            est[..., ch] = feats @ coef.astype(np.float32)
        elif a[ring].std() > AFFINE_MIN_STD:
            gain = max(float(np.polyfit(a[ring], img[..., ch][ring], 1)[0]), 0.0)
            est[..., ch] = gain * a + float(img[..., ch][ring].mean() - gain * a[ring].mean())
        else:
            est[..., ch] = a * float(img[..., ch][ring].mean() / max(float(a[ring].mean()), MIN_ALBEDO))
    return linear_to_srgb(est)


def albedo_guess(rgb: np.ndarray, hole: np.ndarray, albedo: np.ndarray, valid: np.ndarray,
                 regions: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(guess float32 HxWx3 in 0-255, known HxW bool) in the hole's pixels of known albedo: per part of the
    hole and object, the light fitted over a RING px ring around it on the same object (`_fit_light`);
    `known` is False where that ring has fewer than 3 pixels."""
    H, W = hole.shape
    guess = np.zeros((H, W, 3), np.float32)
    known = np.zeros((H, W), bool)
    if not (hole & valid).any():
        return guess, known
    lab = regions if regions is not None else np.ones((H, W), np.uint16)
    n, comp, st, _ = cv2.connectedComponentsWithStats((hole & valid).astype(np.uint8), connectivity=8)
    for i in range(1, n):
        x, y, w, h = st[i, :4]
        y0, y1 = max(0, y - PAD), min(H, y + h + PAD)
        x0, x1 = max(0, x - PAD), min(W, x + w + PAD)
        sl = (slice(y0, y1), slice(x0, x1))
        part, hl, v, reg = comp[sl] == i, hole[sl], valid[sl], lab[sl]
        ring_all = dilate(hl, RING, "square") & ~hl & v
        alb = srgb_to_linear(albedo[sl])
        img = srgb_to_linear(rgb[sl])
        for label in np.unique(reg[part]):
            ring = ring_all & (reg == label)
            target = part & (reg == label)
            if ring.sum() < 3:
                continue
            est = _fit_light(alb, img, ring, target, (y0, y1, x0, x1), max(h, w))
            g = guess[sl]
            g[target] = est[target]
            known[sl][target] = True
    return guess, known


def read_albedo(models: AlbedoModels, instances: list[dict], K, regions, m0,
                margin: int = RING + 1, where: str = "scene_gt.json") -> tuple[np.ndarray, np.ndarray] | None:
    """albedo_map with the models' errors named (a broken model file is the user's to fix)."""
    try:
        return albedo_map(models, instances, K, regions, m0, margin, where)
    except (ValueError, OSError) as e:
        raise DatagenError(f"{models.dir}: a model could not be read for the albedo prior ({e}); fix the "
                           f"model file or train a remover without the prior (version 2)") from None
