"""Inpainting backends behind one interface: `backend(image_rgb_uint8, hole_bool) -> image`, and marker
removers behind a second one: `remover.remove(image_rgb_uint8, MarkerMasks) -> image`.

A hole backend fills one hole at a time, so the driver runs it in passes (M4, then M8). A remover
(an object with a `remove` method, e.g. the learned backend) sees M0, M4 and M8 together and removes
the markers in one go, including what they do outside the masks (shadows, reflections).
`MarkerMasks` and `mask_crops` live in `holes.py`, below this module and `learned.py`.

Diffusion backends (Telea, Navier-Stokes, biharmonic) and the patch-based FSR work on crops
around each hole (with context), which is where nearly all their cost would otherwise go. LaMa
runs a user-supplied TorchScript file (big-lama exported with the usual interface: RGB in [0, 1],
a binary mask, input padded to a multiple of 8, output RGB in [0, 1]); no weights are shipped or
downloaded.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from ..errors import DatagenError
from .holes import MarkerMasks as MarkerMasks  # re-exported: passes.py, fidelity.py, tests
from .holes import mask_crops

Backend = Callable[[np.ndarray, np.ndarray], np.ndarray]


def read_regions(scene_dir: Path, im: int, instances: int) -> np.ndarray | None:
    """The visible objects of image `im` as a label map (instance k -> k + 1) from the BOP masks
    `mask_visib/IM_K.png`, which come from the labels, not the image (markers do not change them);
    None where the scene has none of them (e.g. a capture without masks)."""
    paths = [Path(scene_dir) / "mask_visib" / f"{im:06d}_{k:06d}.png" for k in range(instances)]
    if not paths or not all(p.is_file() for p in paths):
        return None
    from ..fileio import read_image
    out = None
    for k, p in enumerate(paths):
        m = read_image(p, unchanged=True) > 0
        if out is None:
            out = np.zeros(m.shape, np.uint16)
        if m.shape != out.shape:
            raise DatagenError(f"{p}: {m.shape[1]}x{m.shape[0]}, but {paths[0]} is {out.shape[1]}x{out.shape[0]}")
        out[m] = k + 1
    return out


def is_remover(backend) -> bool:
    return callable(getattr(backend, "remove", None))


def per_crop(fn: Callable[[np.ndarray, np.ndarray], np.ndarray], margin: int = 24) -> Backend:
    def run(img: np.ndarray, hole: np.ndarray) -> np.ndarray:
        out = img.copy()
        for y0, y1, x0, x1 in mask_crops(hole, margin):
            h = hole[y0:y1, x0:x1]
            res = fn(img[y0:y1, x0:x1], h)
            out[y0:y1, x0:x1][h] = res[h]
        return out
    return run


def _opencv(flag):
    def fn(img, hole):
        return cv2.inpaint(np.ascontiguousarray(img), hole.astype(np.uint8), 3, flag)
    return fn


def _biharmonic(img, hole):
    from skimage.restoration import inpaint_biharmonic
    res = inpaint_biharmonic(img.astype(np.float64) / 255.0, hole, channel_axis=-1)
    return np.clip(np.rint(res * 255.0), 0, 255).astype(np.uint8)


def _fsr(quality):
    def fn(img, hole):
        if not hasattr(cv2, "xphoto"):
            raise DatagenError("the 'fsr' backend needs opencv-contrib-python-headless (cv2.xphoto)")
        dst = np.zeros_like(img)
        valid = (~hole).astype(np.uint8) * 255  # xphoto: non-zero = known pixels
        bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        cv2.xphoto.inpaint(bgr, valid, dst, quality)
        return cv2.cvtColor(dst, cv2.COLOR_BGR2RGB)
    return fn


class LamaBackend:
    """big-lama as TorchScript: model(image [1,3,H,W] in [0,1], mask [1,1,H,W] in {0,1}) -> [1,3,H,W]."""

    def __init__(self, weights: str | Path | None, device: str = "auto", context: int = 128):
        if not weights:
            raise DatagenError("the 'lama' backend needs --lama-weights PATH (a TorchScript big-lama file; "
                               "weights are never downloaded)")
        weights = Path(weights)
        if not weights.is_file():
            raise DatagenError(f"{weights}: LaMa weights file not found")
        import torch
        self.torch = torch
        from ..pose.weights import pick_device
        self.device = device = pick_device(device)
        try:
            self.model = torch.jit.load(str(weights), map_location=device).eval()
        except Exception as e:  # torch raises RuntimeError or ValueError for bad archives
            raise DatagenError(f"{weights}: not a TorchScript model ({type(e).__name__}: {e})") from None
        self.context = context

    def _run(self, img: np.ndarray, hole: np.ndarray) -> np.ndarray:
        torch = self.torch
        H, W = hole.shape
        ph, pw = (-H) % 8, (-W) % 8
        x = np.pad(img.astype(np.float32) / 255.0, ((0, ph), (0, pw), (0, 0)), mode="symmetric")
        m = np.pad(hole.astype(np.float32), ((0, ph), (0, pw)), mode="symmetric")
        with torch.inference_mode():
            xt = torch.from_numpy(x).permute(2, 0, 1)[None].to(self.device)
            mt = torch.from_numpy(m)[None, None].to(self.device)
            y = self.model(xt, mt)[0].permute(1, 2, 0).float().cpu().numpy()
        return np.clip(np.rint(y[:H, :W] * 255.0), 0, 255).astype(np.uint8)

    def __call__(self, img: np.ndarray, hole: np.ndarray) -> np.ndarray:
        return per_crop(self._run, margin=self.context)(img, hole)


BACKENDS = {
    "telea": lambda **kw: per_crop(_opencv(cv2.INPAINT_TELEA)),
    "ns": lambda **kw: per_crop(_opencv(cv2.INPAINT_NS)),
    "biharmonic": lambda **kw: per_crop(_biharmonic, margin=12),
    "fsr": lambda **kw: per_crop(_fsr(cv2.xphoto.INPAINT_FSR_FAST if hasattr(cv2, "xphoto") else 0), margin=32),
    "lama": lambda **kw: LamaBackend(kw.get("lama_weights"), kw.get("device", "auto")),
    "learned": lambda **kw: _learned(kw.get("remover"), kw.get("device", "auto")),
}


def _learned(path, device):
    from .learned import LearnedRemover
    return LearnedRemover(path, device)


def get_backend(name: str, **kw) -> Backend:
    if name not in BACKENDS:
        raise DatagenError(f"unknown inpainting backend '{name}'; choose from {sorted(BACKENDS)}")
    return BACKENDS[name](**kw)
