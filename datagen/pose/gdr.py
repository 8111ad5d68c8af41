"""The GDR estimator (GDR-Net family): a zoomed-in crop -> dense maps -> pose.

The network sees a CROP x CROP crop of the object's box and predicts, at MAP x MAP, per-pixel
model coordinates (normalised by the model's box, datagen.pose.coords) and the visible mask. The
pose comes from the maps in one of two ways:
- `ransac`: OpenCV RANSAC-EPnP on the pixels the mask calls visible, refined by Levenberg-Marquardt
  on the inliers (geometry does the work; needs enough visible pixels);
- `head`: GDR-Net's learned Patch-PnP: a small conv head on (coordinates, mask, 2D pixel
  coordinates) regresses the allocentric 6D rotation and the scale-invariant translation
  (datagen.pose.geometry), trained end to end with a symmetry-aware point-matching loss.
`hybrid` takes the rotation from RANSAC-PnP and the translation from the head.
"""
from __future__ import annotations

import cv2
import numpy as np
import torch
from torch import nn

from .augment import LEGACY_POLICY, augment, sim2real
from .coords import CoordCache, ObjectModel, region_labels, warp_silhouette, warp_targets
from .data import ImageCache, Item, crop_affine, crop_box, pose_target
from .geometry import decode

CROP, MAP = 64, 32
LITE0_CROP = 128  # the pretrained encoder's crop: its stride-4 features at MAP (ImageNet's objects span ~100+ px)
REGIONS = 64  # GDR-Net's surface regions (a classification target beside the coordinates)
SOLVERS = ("ransac", "head", "hybrid")
DEFAULT_TTA = True
DEFAULT_SOLVER = "head"  # measured best on the small study (docs/pose-and-study.md, bench-pose)


def _conv(cin, cout, stride=1):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class GDRNet(nn.Module):
    """U-Net to the maps (per object: 3 coordinates + 1 mask logit) and the Patch-PnP head. The stride-2
    stem puts the first features at map resolution: half the cost of a full-resolution stage, so
    twice the training steps in the same minutes, which is what a CPU budget needs.
    `encoder` "lite0": the encoder is EfficientNet-Lite0 with its ImageNet weights (datagen.pose.encoder)
    on a LITE0_CROP crop, its features at strides 4-32 decoded to the same MAP x MAP maps; `pretrained`
    False builds it without loading them (a trained model's weights replace them anyway)."""

    def __init__(self, n_objects: int, width: int = 32, encoder: str = "scratch", pretrained: bool = True):
        super().__init__()
        w = width
        self.n = n_objects
        self.encoder = encoder
        if encoder == "scratch":
            self.crop = CROP
            self.e1 = nn.Sequential(_conv(3, w, 2), _conv(w, w))               # 32 (= MAP)
            self.e2 = nn.Sequential(_conv(w, 2 * w, 2), _conv(2 * w, 2 * w))   # 16
            self.e3 = nn.Sequential(_conv(2 * w, 4 * w, 2), _conv(4 * w, 4 * w))  # 8
            self.e4 = nn.Sequential(_conv(4 * w, 8 * w, 2), _conv(8 * w, 8 * w))  # 4: the whole object in view
            skips = (w, 2 * w, 4 * w)
        elif encoder == "lite0":
            from .encoder import TAPS, EfficientNetLite0, pretrained_lite0
            self.crop = LITE0_CROP
            net = pretrained_lite0() if pretrained else EfficientNetLite0()
            net._conv_head = net._bn1 = net._fc = None  # the classifier's head: not part of the pose network
            self.backbone = net
            self.e4 = _conv(TAPS[3][1], 8 * w)                                 # 4
            skips = tuple(c for _, c in TAPS[:3])                              # 32, 16, 8
        else:
            raise ValueError(f"encoder {encoder!r}: one of scratch, lite0")
        self.u3 = nn.Sequential(_conv(8 * w + skips[2], 4 * w), _conv(4 * w, 4 * w))  # 8
        self.u2 = nn.Sequential(_conv(4 * w + skips[1], 2 * w), _conv(2 * w, 2 * w))  # 16
        self.u1 = nn.Sequential(_conv(2 * w + skips[0], w), _conv(w, w))              # 32
        self.maps = nn.Conv2d(w, (4 + REGIONS) * n_objects, 1)
        self.pnp = nn.Sequential(_conv(6 + REGIONS, 64, 2), _conv(64, 128, 2), _conv(128, 128, 2),  # 32 -> 4
                                 nn.Flatten(), nn.Linear(128 * 16, 256), nn.ReLU(inplace=True),
                                 nn.Linear(256, 9 * n_objects))
        with torch.no_grad():  # start near the identity rotation, centred, at a typical relative depth
            b = self.pnp[-1].bias.view(n_objects, 9)
            b.zero_()
            b[:, 0] = b[:, 4] = b[:, 8] = 1.0
        yy, xx = torch.meshgrid(torch.linspace(-1, 1, MAP), torch.linspace(-1, 1, MAP), indexing="ij")
        self.register_buffer("grid", torch.stack([xx, yy])[None], persistent=False)

    def _features(self, x: torch.Tensor) -> list[torch.Tensor]:
        if self.encoder == "lite0":
            f1, f2, f3, f4 = self.backbone.pyramid(x + 0.5)  # the crops are centred on 0; ImageNet's are 0..1
            return [f1, f2, f3, self.e4(f4)]
        f1 = self.e1(x)
        f2 = self.e2(f1)
        f3 = self.e3(f2)
        return [f1, f2, f3, self.e4(f3)]

    def forward(self, x: torch.Tensor, obj_index: torch.Tensor):
        """-> coordinates (B, 3, MAP, MAP) in [0, 1], mask logits (B, MAP, MAP), region logits
        (B, REGIONS, MAP, MAP), pose vector (B, 9)."""
        up = nn.functional.interpolate
        f1, f2, f3, f4 = self._features(x)
        d3 = self.u3(torch.cat([up(f4, scale_factor=2.0, mode="nearest"), f3], 1))
        d2 = self.u2(torch.cat([up(d3, scale_factor=2.0, mode="nearest"), f2], 1))
        d1 = self.u1(torch.cat([up(d2, scale_factor=2.0, mode="nearest"), f1], 1))
        B = len(obj_index)
        m = self.maps(d1).view(B, self.n, 4 + REGIONS, MAP, MAP)[torch.arange(B), obj_index]
        xyz, logit, region = torch.sigmoid(m[:, :3]), m[:, 3], m[:, 4:]
        head_in = torch.cat([xyz, torch.sigmoid(logit)[:, None], torch.softmax(region, 1),
                             self.grid.expand(B, -1, -1, -1)], 1)
        pose = self.pnp(head_in).view(B, self.n, 9)[torch.arange(B), obj_index]
        return xyz, logit, region, pose


def gdr_sample(item: Item, images: ImageCache, coords: CoordCache | None, model: ObjectModel, diameter: float,
               rng: np.random.Generator | None, view: tuple[float, float, float] | None = None, crop: int = CROP,
               policy: str = LEGACY_POLICY):
    """One crop and its targets. Training (rng given): dynamic zoom-in (box shifted and scaled),
    an in-plane turn and appearance augmentation. Returns (x (3, crop, crop), targets or None,
    centre, size, theta); targets = (coordinates (3, MAP, MAP), visible mask (MAP, MAP), pose (9,),
    region of each visible pixel (MAP, MAP), -1 elsewhere). `view` (test time): the crop's centre
    shifted by (dx, dy) box sizes and its size scaled by k. `policy`: the augmentation's
    (datagen.pose.augment; sim2real also replaces the background outside the object's silhouette)."""
    img = images.get(item.image)
    c, s = crop_box(item.box, rng, shift=0.15 if rng is not None else 0.1, scale=0.25 if rng is not None else 0.15)
    if view is not None:
        x0, y0, w, h = item.box
        c = c + np.array([view[0] * (w + 1), view[1] * (h + 1)])
        s = s * view[2]
    theta = float(rng.uniform(-np.pi / 4, np.pi / 4)) if rng is not None else 0.0
    A = crop_affine(c, s, crop, theta)
    x = cv2.warpAffine(img, A, (crop, crop), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    x = x.astype(np.float32) / 255.0
    tg = None if item.R is None or coords is None else coords.get(item.obj_id, item.K, item.R, item.t, img.shape[:2])
    if rng is not None:
        x = sim2real(x, warp_silhouette(tg, A, crop), rng) if policy == "sim2real" and tg is not None \
            else augment(x, rng)
    x = (x - 0.5).transpose(2, 0, 1).astype(np.float32)
    if tg is None:
        return x, None, c, s, theta
    Am = crop_affine(c, s, MAP, theta)
    xyz, full = warp_targets(tg, Am, MAP)
    visib = images.mask(item)
    vis = cv2.warpAffine(visib, Am, (MAP, MAP), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT) * full
    pose = pose_target(item, c, s, diameter, theta)
    region = region_labels(xyz, vis, model.regions(REGIONS))
    return x, (xyz, vis.astype(np.float32), pose, region), c, s, theta


def map_pixels(c: np.ndarray, s: float, theta: float = 0.0) -> np.ndarray:
    """(MAP, MAP, 2) image coordinates of the map's pixel centres (inverse of crop_affine)."""
    A = crop_affine(c, s, MAP, theta)
    Ainv = cv2.invertAffineTransform(A)
    v, u = np.mgrid[0:MAP, 0:MAP].astype(float)
    return np.stack([u, v, np.ones_like(u)], -1) @ Ainv.T


def solve_pnp(xyz: np.ndarray, mask: np.ndarray, pix: np.ndarray, K: np.ndarray, model: ObjectModel,
              reproj_px: float = 2.0, min_points: int = 6, seed: int = 0) -> tuple[np.ndarray, np.ndarray] | None:
    """RANSAC-EPnP + LM refinement on the masked map pixels. xyz (3, M, M) normalised, mask (M, M)
    bool, pix (M, M, 2) image coordinates. None when too few pixels or no consistent pose."""
    sel = mask.astype(bool)
    if sel.sum() < min_points:
        return None
    obj = model.denormalise(xyz.transpose(1, 2, 0)[sel]).astype(np.float64)
    img = pix[sel].astype(np.float64)
    cv2.setRNGSeed(seed)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K.astype(np.float64), None, iterationsCount=150,
                                             reprojectionError=reproj_px, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < min_points:
        return None
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K.astype(np.float64), None, rvec, tvec)
    R = cv2.Rodrigues(rvec)[0]
    t = tvec.ravel()
    if not (np.isfinite(R).all() and np.isfinite(t).all()) or t[2] <= 0:
        return None
    return R, t


# test-time views: the box as given, shifted by 8 % of its size each way, and scaled by 0.8, 0.9, 1.1
# and 1.2; the head's poses from these crops are averaged (translation mean, rotation projected
# mean). On the small study's variant I this took the median translation error from 11.6 to 9.1 mm.
TTA_VIEWS = [(0.0, 0.0, 1.0), (0.08, 0.0, 1.0), (-0.08, 0.0, 1.0), (0.0, 0.08, 1.0), (0.0, -0.08, 1.0),
             (0.0, 0.0, 0.9), (0.0, 0.0, 1.1), (0.0, 0.0, 0.8), (0.0, 0.0, 1.2)]


def mean_pose(Rs: list[np.ndarray], ts: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The chordal L2 mean of rotations (the SVD projection of their sum) and the mean translation."""
    U, _, Vt = np.linalg.svd(np.sum(Rs, axis=0))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return R, np.mean(ts, axis=0)


def head_pose(p: np.ndarray, item: Item, c: np.ndarray, s: float, diameter: float):
    from .geometry import rot6d_to_matrix
    R_allo = rot6d_to_matrix(torch.from_numpy(np.asarray(p[:6], np.float32))).numpy().astype(float)
    return decode(item.K, R_allo, p[6:8].astype(float), float(p[8]), c, s, diameter)
