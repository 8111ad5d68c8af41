"""Reading BOP datasets (ours or a user's) with errors that name the file and the fix."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import DatagenError
from ..fileio import read_json
from ..geometry import Intrinsics, intrinsics_problem, pinhole_problem, rotation_problem

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif")


def list_scenes(split_dir: Path) -> list[Path]:
    split_dir = Path(split_dir)
    if not split_dir.is_dir():
        raise DatagenError(f"{split_dir}: split folder not found")
    return sorted(p for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit())


def list_splits(root: Path) -> list[str]:
    """Split folders of a dataset: those with scene folders holding BOP label files (not e.g.
    ZebraPose's train_pbr_GT/ label images or models/)."""
    root = Path(root)
    return sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith("models")
                  and any(c.is_dir() and c.name.isdigit() and
                          ((c / "scene_camera.json").is_file() or (c / "scene_gt.json").is_file())
                          for c in p.iterdir()))


def find_image(scene_dir: Path, folder: str, im_id: int) -> Path | None:
    for ext in IMAGE_EXTS:
        p = scene_dir / folder / f"{im_id:06d}{ext}"
        if p.is_file():
            return p
    return None


def read_depth_mm(path: Path, depth_scale: float) -> np.ndarray:
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None:
        raise DatagenError(f"{path}: missing or unreadable depth image")
    if d.ndim != 2 or d.dtype not in (np.uint16, np.uint8, np.float32):
        raise DatagenError(f"{path}: depth must be a single-channel uint16 PNG (got {d.dtype}, shape {d.shape})")
    return d.astype(np.float64) * depth_scale


def check_K(raw, where: str, size: tuple[int, int] | None = None) -> np.ndarray:
    """A scene_camera.json cam_K as a 3x3 pinhole matrix, checked by `intrinsics_problem` (against the
    image size when known): every reader of a K refuses one that is no camera, naming `where`."""
    fix = "cam_K is 9 numbers, row-major [fx, 0, cx, 0, fy, cy, 0, 0, 1], in pixels of this image"
    try:
        if not isinstance(raw, (list, tuple, np.ndarray)):
            raise TypeError
        K = np.array(raw, float)
    except (TypeError, ValueError):
        raise DatagenError(f"{where}: cam_K {str(raw)[:80]} is not a list of numbers; {fix}") from None
    if K.size != 9:
        raise DatagenError(f"{where}: cam_K has {K.size} number(s); {fix}")
    K = K.reshape(3, 3)
    form = pinhole_problem(K) if np.isfinite(K).all() else None  # non-finite: intrinsics_problem names it
    if form:
        raise DatagenError(f"{where}: cam_K {K.ravel().tolist()} {form}; {fix}")
    problem = intrinsics_problem(K[0, 0], K[1, 1], K[0, 2], K[1, 2], *(size or (None, None)))
    if problem:
        raise DatagenError(f"{where}: cam_K {problem}; {fix}")
    return K


def camera_K(scene_camera: dict, im_key: str, file: Path, size: tuple[int, int] | None = None
             ) -> tuple[np.ndarray, float]:
    try:
        cam = scene_camera[im_key]
        raw = cam["cam_K"]
    except KeyError as e:
        raise DatagenError(f"{file}: image {im_key}: field {e} missing (cam_K is required)") from None
    except TypeError:
        raise DatagenError(f"{file}: image {im_key}: must be an object with cam_K") from None
    K = check_K(raw, f"{file}: image {im_key}", size)
    dist = cam.get("cam_dist") or cam.get("dist")
    if dist is not None and np.any(np.abs(np.asarray(dist, float)) > 0):
        raise DatagenError(f"{file}: image {im_key} has lens distortion {list(dist)}; datagen assumes undistorted "
                           f"pinhole images: undistort images and depth first (`datagen capture` does it for a "
                           f"COLMAP reconstruction, or cv2.undistort with the same coefficients) and remove the "
                           f"distortion field")
    return K, float(cam.get("depth_scale", 1.0))


def camera_json_intrinsics(cfile: Path) -> Intrinsics:
    """A BOP camera.json (fx, fy, cx, cy: numbers; width, height: whole pixels) as Intrinsics, checked
    like every other K (`intrinsics_problem`), before anything is written from it."""
    cam = read_json(cfile)
    fix = "a BOP camera.json is an object with fx, fy, cx, cy (pixels) and width, height (whole pixels)"
    if not isinstance(cam, dict):
        raise DatagenError(f"{cfile}: holds a JSON {type(cam).__name__}, not an object; {fix}")
    missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in cam]
    if missing:
        raise DatagenError(f"{cfile}: field(s) {', '.join(missing)} missing; {fix}")
    for k in ("fx", "fy", "cx", "cy", "width", "height"):
        if isinstance(cam[k], bool) or not isinstance(cam[k], (int, float)):
            raise DatagenError(f"{cfile}: field '{k}' is {cam[k]!r}, not a number; {fix}")
    for k in ("width", "height"):
        if not (np.isfinite(cam[k]) and cam[k] == int(cam[k])):
            raise DatagenError(f"{cfile}: field '{k}' is {cam[k]!r}, not a whole number of pixels; {fix}")
    intr = Intrinsics(float(cam["fx"]), float(cam["fy"]), float(cam["cx"]), float(cam["cy"]),
                      int(cam["width"]), int(cam["height"]))
    problem = intrinsics_problem(intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height)
    if problem:
        raise DatagenError(f"{cfile}: {problem}; {fix}")
    return intr


def check_dataset_camera(root: Path, cam: dict | None = None) -> None:
    """No lens distortion in the dataset's camera.json (`cam`: the file as a caller has it parsed)."""
    cfile = Path(root) / "camera.json"
    if cam is not None or cfile.is_file():
        cam = read_json(cfile) if cam is None else cam
        dist = cam.get("dist") or cam.get("cam_dist")
        if dist is not None and np.any(np.abs(np.asarray(dist, float)) > 0):
            raise DatagenError(f"{cfile}: lens distortion {list(dist)} is not supported; undistort images and depth "
                               f"first (`datagen capture` for a COLMAP reconstruction, or cv2.undistort) and remove "
                               f"the distortion field")


def label_pose(label: dict, where: str, rkey: str = "cam_R_m2c", tkey: str = "cam_t_m2c"
               ) -> tuple[np.ndarray, np.ndarray]:
    """The (R, t) of a scene_gt instance (or, with cam_R_w2c / cam_t_w2c, a scene_camera entry),
    checked: every reader of poses refuses a label that is no rigid pose rather than compute with it.
    `where` names the file and the entry (file: image K instance N)."""
    fix = ("fix or drop the label (`datagen validate` lists every such label)" if rkey == "cam_R_m2c" else
           "fix the camera pose (world to camera, mm)")
    if not isinstance(label, dict) or rkey not in label or tkey not in label:
        raise DatagenError(f"{where}: needs {rkey} (9 numbers, row-major) and {tkey} (3 numbers, mm); {fix}")
    try:
        R = np.array(label[rkey], float)
        t = np.array(label[tkey], float)
    except (TypeError, ValueError):
        raise DatagenError(f"{where}: {rkey} and {tkey} must be lists of numbers; {fix}") from None
    problem = rotation_problem(R)
    if problem:
        raise DatagenError(f"{where}: {rkey} {problem}; {fix}")
    if t.size != 3 or not np.isfinite(t).all():
        raise DatagenError(f"{where}: {tkey} must be 3 finite numbers (mm), got {t.ravel().tolist()[:6]}; {fix}")
    return R.reshape(3, 3), t.reshape(3)
