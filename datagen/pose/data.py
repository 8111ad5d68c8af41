"""Training and test crops: a square zoom-in around the object's box from scene_gt_info.json.

The box is `bbox_visib` (what a detector of the visible object gives, as zoom-in methods such as
GDR-Net use given detections); during training it is jittered (shift and scale) so the network
does not rely on perfect boxes.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..bop.dataset import BopDataset, open_dataset
from ..bop.reader import camera_K, find_image, label_pose
from ..errors import DatagenError
from .geometry import encode, matrix_to_rot6d

PAD = 1.5  # crop side = PAD x the box's longer side


@dataclass
class Item:
    image: Path
    scene_id: int
    im_id: int
    obj_id: int
    K: np.ndarray
    box: np.ndarray           # x, y, w, h
    R: np.ndarray | None
    t: np.ndarray | None
    inst: int = 0             # index in scene_gt.json (mask_visib/{im}_{inst}.png)


def load_items(dataset: Path | BopDataset, split: str, min_visib: float = 0.1, need_gt: bool = True,
               targets_only: bool = False) -> list[Item]:
    """`dataset`: a folder, or the BopDataset handle a command has open on it (its scenes and labels)."""
    ds = open_dataset(dataset)
    wanted = None
    targets = ds.targets(split) if targets_only else None
    if targets is not None:
        wanted = {(t["scene_id"], t["im_id"], t["obj_id"]) for t in targets}
    items = []
    for sd in ds.scenes(split):
        gt, info, cams = ds.gt(sd), ds.gt_info(sd), ds.camera(sd)
        for k in sorted(gt, key=int):
            img = find_image(sd, "rgb", int(k))
            if img is None:
                raise DatagenError(f"{sd / 'rgb'}: image {int(k):06d} missing; a training dataset needs its images")
            K, _ = camera_K(cams, k, sd / "scene_camera.json")
            for n, (inst, inf) in enumerate(zip(gt[k], info[k])):
                box = box_of(inf, f"{sd / 'scene_gt_info.json'}: image {k} instance {n}")
                if inf["visib_fract"] < min_visib or box[2] < 0:
                    continue
                if wanted is not None and (int(sd.name), int(k), inst["obj_id"]) not in wanted:
                    continue
                if need_gt:
                    R, t = label_pose(inst, f"{sd / 'scene_gt.json'}: image {k} instance {n}")
                else:  # predicting: the labels are not used
                    R = np.array(inst["cam_R_m2c"], float).reshape(3, 3)
                    t = np.array(inst["cam_t_m2c"], float)
                items.append(Item(img, int(sd.name), int(k), inst["obj_id"], K, box, R, t, n))
    if not items and need_gt:
        raise DatagenError(f"{ds.root / split}: no instance with visib_fract >= {min_visib} to train on")
    return items


def box_of(info: dict, where: str) -> np.ndarray:
    """An instance's bbox_visib (x, y, w, h; w = -1: not visible) and visib_fract, checked: a box of NaNs
    crops nothing, and the error names the label, not a crop."""
    try:
        box = np.array(info["bbox_visib"], float)
        vf = float(info["visib_fract"])
    except (KeyError, TypeError, ValueError):
        raise DatagenError(f"{where}: needs bbox_visib (4 numbers: x, y, w, h in pixels) and visib_fract (a number); "
                           f"fix the label or rebuild scene_gt_info.json") from None
    if box.shape != (4,) or not np.isfinite(box).all() or not np.isfinite(vf):
        raise DatagenError(f"{where}: bbox_visib {info['bbox_visib']} and visib_fract {info['visib_fract']} must be "
                           f"finite (bbox_visib 4 numbers: x, y, w, h in pixels); fix the label or rebuild "
                           f"scene_gt_info.json")
    return box


def crop_box(box: np.ndarray, rng: np.random.Generator | None = None, shift: float = 0.1, scale: float = 0.15):
    x, y, w, h = box  # BOP: w = x_max - x_min, so the box spans w + 1 pixels
    c = np.array([x + w / 2, y + h / 2])  # pixel-centre coordinates
    s = max(w + 1, h + 1) * PAD
    if rng is not None:
        c = c + rng.uniform(-shift, shift, 2) * np.array([w, h])
        s = s * rng.uniform(1 - scale, 1 + scale)
    return c, s


def rot2(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def crop_affine(center: np.ndarray, size: float, out: int, theta: float = 0.0) -> np.ndarray:
    """The 2x3 affine from image pixels to an out x out crop of side `size` px around `center`,
    turned by `theta`: the crop's centre (out/2 - 0.5, pixel centres at integers) is `center`."""
    M = (out / size) * rot2(theta)
    o = np.array([out / 2 - 0.5, out / 2 - 0.5])
    return np.concatenate([M, (o - M @ center)[:, None]], axis=1)


def crop(image: np.ndarray, center: np.ndarray, size: float, out: int, theta: float = 0.0) -> np.ndarray:
    """Square crop of side `size` px around `center`, turned by `theta` (image plane), resized to out x out."""
    return cv2.warpAffine(image, crop_affine(center, size, out, theta), (out, out), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)


class ImageCache:
    """Decoded images kept in memory (small datasets are read from disk once per run)."""

    def __init__(self, limit_bytes: int = 2 << 30):
        self.limit, self.used, self.data = limit_bytes, 0, {}

    def get(self, path: Path) -> np.ndarray:
        img = self.data.get(path)
        if img is None:
            raw = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if raw is None:  # a view links the user's images: name their file, not the link
                raise DatagenError(f"{Path(path).resolve()}: missing or not a readable image (truncated or of "
                                   f"another format?); replace it, or drop the image's labels")
            img = cv2.cvtColor(raw, cv2.COLOR_BGR2RGB)
            if self.used + img.nbytes <= self.limit:
                self.data[path] = img
                self.used += img.nbytes
        return img

    def mask(self, item: "Item") -> np.ndarray:
        """The instance's visible mask (BOP mask_visib) as float32 0/1."""
        path = item.image.parent.parent / "mask_visib" / f"{item.im_id:06d}_{item.inst:06d}.png"
        m = self.data.get(path)
        if m is None:
            raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if raw is None:
                raise DatagenError(f"{path}: missing or unreadable; the GDR estimator trains on the visible masks "
                                   f"(mask_visib) a BOP training split has")
            m = (raw > 0).astype(np.float32)
            if m.ndim == 3:
                m = m[..., 0]
            if self.used + m.nbytes <= self.limit:
                self.data[path] = m
                self.used += m.nbytes
        return m


def make_sample(item: Item, cache: ImageCache, size: int, diameter: float, rng: np.random.Generator | None):
    """(crop float32 [3,S,S], target vector [9] or None, centre, size)."""
    img = cache.get(item.image)
    c, s = crop_box(item.box, rng)
    # in-plane turn of the crop: the same as turning the allocentric pose about the viewing ray, so
    # each training view also teaches the rotated ones
    theta = float(rng.uniform(-np.pi / 3, np.pi / 3)) if rng is not None else 0.0
    x = crop(img, c, s, size, theta).astype(np.float32) / 255.0
    if rng is not None:  # photometric jitter only: geometry must stay true to the labels
        x = np.clip(x * rng.uniform(0.8, 1.2) + rng.uniform(-0.08, 0.08) + rng.normal(0, 0.01, x.shape), 0, 1)
    x = (x - 0.5).transpose(2, 0, 1).astype(np.float32)
    target = pose_target(item, c, s, diameter, theta) if item.R is not None else None
    return x, target, c, s


def pose_target(item: Item, c: np.ndarray, s: float, diameter: float, theta: float = 0.0) -> np.ndarray:
    """(9,) regression target of a crop: 6D allocentric rotation, centre offset, relative depth; a crop
    turned by theta turns the allocentric pose about the viewing ray by the same angle."""
    R_allo, off, zn = encode(item.K, item.R, item.t, c, s, diameter)
    if theta:
        Rz = np.eye(3)
        Rz[:2, :2] = rot2(theta)
        R_allo, off = Rz @ R_allo, rot2(theta) @ off
    return np.concatenate([matrix_to_rot6d(R_allo), off, [zn]]).astype(np.float32)
