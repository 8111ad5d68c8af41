"""The COLMAP side of a capture: the model (read with pycolmap, .bin or .txt), its registered images,
and the depth maps aligned with them (COLMAP .bin depth maps or uint16 PNGs). pycolmap is imported where
it is used, so loading the CLI does not load it."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import DatagenError

DEPTH_SUFFIXES = (".geometric.bin", ".photometric.bin", ".bin")


@dataclass
class CaptureImage:
    im_id: int
    image_id: int
    name: str
    camera_id: int
    path: Path
    R_cw: np.ndarray      # COLMAP cam_from_world rotation
    t_cw: np.ndarray      # COLMAP cam_from_world translation (COLMAP units)
    depth_path: Path | None = None

    @property
    def center(self) -> np.ndarray:
        return -self.R_cw.T @ self.t_cw


def model_file(model: Path, what: str) -> Path:
    """The file of the model holding `what` (cameras, images), as it lies on disk (.bin or .txt)."""
    for ext in (".bin", ".txt"):
        if (model / f"{what}{ext}").is_file():
            return model / f"{what}{ext}"
    return model / f"{what}.bin"


def read_model(model: Path):
    import pycolmap
    model = Path(model)
    if not model.is_dir():
        raise DatagenError(f"{model}: COLMAP model folder not found; give the folder holding cameras.bin and "
                           f"images.bin (or the .txt files), e.g. sparse/0")
    if not (model_file(model, "cameras").is_file() and model_file(model, "images").is_file()):
        raise DatagenError(f"{model}: no cameras.bin/images.bin (or .txt) here; give the folder of one "
                           f"reconstruction, e.g. sparse/0")
    try:
        return pycolmap.Reconstruction(str(model))
    except (ValueError, RuntimeError) as e:
        raise DatagenError(f"{model}: pycolmap cannot read this COLMAP model ({e}); re-export it with "
                           f"`colmap model_converter`") from None


def _bin_depth_size(path: Path) -> tuple[int, int]:
    """(width, height) from a COLMAP depth map's text header 'W&H&C&'."""
    try:
        with open(path, "rb") as f:
            head = f.read(64)
        w, h, c = (int(x) for x in head.split(b"&")[:3])
    except (OSError, ValueError):
        raise DatagenError(f"{path}: not a COLMAP depth map (expected a 'width&height&1&' header then float32 "
                           f"values)") from None
    if c != 1 or w < 1 or h < 1:
        raise DatagenError(f"{path}: a COLMAP depth map must have one channel (header says {w}x{h}x{c})")
    return w, h


def find_depth(depth_dir: Path, name: str) -> Path | None:
    """The depth map of image NAME: DIR/NAME.geometric.bin, .photometric.bin, NAME.bin (COLMAP's
    stereo/depth_maps), or DIR/<NAME without its extension>.png (uint16)."""
    for suf in DEPTH_SUFFIXES:
        p = depth_dir / f"{name}{suf}"
        if p.is_file():
            return p
    p = (depth_dir / name).with_suffix(".png")
    return p if p.is_file() else None


def read_depth_input(path: Path, sim_scale: float, input_depth_scale: float) -> np.ndarray:
    """Depth in mm (float32, 0 where unknown) from a COLMAP .bin (COLMAP units) or a uint16 PNG."""
    if path.suffix == ".bin":
        import pycolmap
        dm = pycolmap.DepthMap()
        try:
            dm.read(str(path))
        except (ValueError, RuntimeError) as e:
            raise DatagenError(f"{path}: unreadable COLMAP depth map ({e})") from None
        d = np.asarray(dm.to_array(), np.float64) / sim_scale
    else:
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise DatagenError(f"{path}: missing or unreadable depth image")
        if raw.ndim != 2 or raw.dtype not in (np.uint16, np.uint8):
            raise DatagenError(f"{path}: depth PNGs must be single-channel uint16 (got {raw.dtype}, shape "
                               f"{raw.shape})")
        d = raw.astype(np.float64) * input_depth_scale
    d[~np.isfinite(d) | (d <= 0)] = 0.0
    return d.astype(np.float32)
