"""`datagen capture`: a real marker capture reconstructed with COLMAP, as the BOP layout `datagen masks`
and `datagen inpaint` read.

Inputs: a COLMAP sparse model (read with pycolmap; cameras of any perspective COLMAP model, image
poses), the images it was made from, optional depth maps (COLMAP `.bin` depth maps or uint16 PNGs,
aligned with the input images), and a motion-capture markers file in datagen's world-frame format
(mm). The motion-capture frame is related to COLMAP's by a similarity

    x_colmap = scale * R @ x_mocap_mm + t

either given (`--transform FILE`) or fitted (`--observations FILE`: marker pixels in the images,
triangulated in COLMAP's frame, then a least-squares similarity, Umeyama 1991).

Output (a BOP dataset root, one scene):

    OUT/camera.json                       pinhole K of the undistorted images, width, height, depth_scale
                                          (one size for all images: a model whose cameras differ gets one
                                          common pinhole camera, every image resampled to it)
    OUT/train_pbr/000000/rgb/             undistorted images, {im_id:06d}.png (im_id: images in name order)
    OUT/train_pbr/000000/depth/           undistorted depth (nearest neighbour), uint16 x depth_scale = mm;
                                          all 0 ("no depth") when no depth maps are given
    OUT/train_pbr/000000/scene_camera.json  cam_K, depth_scale, cam_R_w2c, cam_t_w2c (mm)
    OUT/train_pbr/000000/scene_gt.json    {im_id: []} (a COLMAP model holds no object poses); scene_gt_info.json alike
    OUT/models/models_info.json           {} (no object models, as a BOP dataset with no objects says)
    OUT/markers_world.json                the markers in the output world frame (for `datagen masks --markers`)
    OUT/similarity.json                   the transform used (reusable as --transform)
    OUT/capture.json                      options, inputs, image list, cameras, fit residuals; written last

The output world frame is COLMAP's world expressed in mm: x_world_mm = x_colmap / scale, so that
cam_R_w2c = R_cam_from_world (COLMAP) and cam_t_w2c = t_cam_from_world / scale.

Pixel conventions: COLMAP puts the centre of the top-left pixel at (0.5, 0.5), BOP/OpenCV at
(0, 0); K written here is BOP's (cx_bop = cx_colmap - 0.5), and marker observations are read in
OpenCV's convention (integer coordinates at pixel centres, as any OpenCV-based detector reports them).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import DatagenError
from .fileio import image_size, read_image, read_json, write_image_atomic, write_json_atomic
from .guard import LOCK, check_out, clean_stale, fingerprint, float_in, int_in, output_lock, replace_dir
from .markers.positions import MarkerFile, load_marker_file

STAGE = "capture"
RECORD = "capture.json"
SPLIT = "train_pbr"
SCENE = "000000"
MODELS_INFO = "models/models_info.json"
NEW_CAMERAS = ("auto", "common", "colmap", "same")
INTERPOLATIONS = {"linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC, "lanczos": cv2.INTER_LANCZOS4,
                  "nearest": cv2.INTER_NEAREST}
DEPTH_SUFFIXES = (".geometric.bin", ".photometric.bin", ".bin")
MIN_TRIANGULATION_DEG = 1.0


# --------------------------------------------------------------------------------------------
# Similarity transforms

@dataclass
class Similarity:
    """x_colmap = scale * R @ x_mocap_mm + t."""
    scale: float
    R: np.ndarray
    t: np.ndarray
    source: str                       # "given" or "fitted"
    file: Path
    fit: dict | None = None           # residuals of a fit

    def apply(self, pts_mm: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(pts_mm, float).reshape(-1, 3) @ self.R.T + self.t

    def to_json(self) -> dict:
        d = {"scale": self.scale, "rotation": self.R.tolist(), "translation": self.t.tolist(),
             "maps": "x_colmap = scale * rotation @ x_mocap_mm + translation", "source": self.source,
             "from_file": str(self.file)}
        if self.fit is not None:
            d["fit"] = self.fit
        return d


def _number_list(v, n: int, file: Path, fld: str) -> np.ndarray:
    try:
        a = np.array(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        a = None
    if a is None or a.size != n or not np.all(np.isfinite(a)):
        raise DatagenError(f"{file}: field '{fld}' must be {n} finite numbers, got {v!r}")
    return a


def load_similarity(path: Path) -> Similarity:
    """A transform file: {"scale": s, "rotation": 3x3 (nested or 9 numbers, row-major), "translation": [x, y, z]}
    mapping motion-capture mm to COLMAP's world: x_colmap = s * R @ x_mm + t."""
    path = Path(path)
    data = read_json(path, "--transform")
    if not isinstance(data, dict):
        raise DatagenError(f"{path}: must be a JSON object with 'scale', 'rotation' and 'translation'")
    for k in ("scale", "rotation", "translation"):
        if k not in data:
            raise DatagenError(f"{path}: field '{k}' missing; the transform is {{\"scale\": s, \"rotation\": 3x3, "
                               f"\"translation\": [x, y, z]}} with x_colmap = s * rotation @ x_mocap_mm + translation")
    s = data["scale"]
    if isinstance(s, bool) or not isinstance(s, (int, float)) or not (math.isfinite(s) and s > 0):
        raise DatagenError(f"{path}: field 'scale' must be a finite number > 0 (COLMAP units per mm, e.g. 0.001 "
                           f"for a model in metres), got {s!r}")
    R = _number_list(data["rotation"], 9, path, "rotation").reshape(3, 3)
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > 1e-5:
        raise DatagenError(f"{path}: field 'rotation' is not a rotation matrix (|R R^T - I| = {err:.2g}); give a "
                           f"row-major 3x3 rotation and put any scale into 'scale'")
    if np.linalg.det(R) < 0:
        raise DatagenError(f"{path}: field 'rotation' has determinant -1 (a reflection); the motion-capture and "
                           f"COLMAP frames must both be right-handed: flip one axis of the transform")
    U, _, Vt = np.linalg.svd(R)
    t = _number_list(data["translation"], 3, path, "translation")
    return Similarity(float(s), U @ Vt, t, "given", path)


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity dst ~ s R src + t (Umeyama 1991, with the reflection fix)."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = (xs ** 2).sum() / len(src)
    U, D, Vt = np.linalg.svd(xd.T @ xs / len(src))
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s)
    return s, R, mu_d - s * R @ mu_s


def triangulate(centers: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """The point nearest (least squares) to the rays centers[i] + l * dirs[i] (unit directions)."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for c, d in zip(centers, dirs):
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c
    return np.linalg.solve(A, b)


# --------------------------------------------------------------------------------------------
# The COLMAP model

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


@dataclass
class NewCamera:
    K: np.ndarray         # BOP convention (pixel centres at integers)
    width: int
    height: int


@dataclass
class Plan:
    model: Path
    images_dir: Path
    recon: object
    images: list[CaptureImage]
    skipped: list[str]
    new_cams: dict[int, NewCamera]
    camera_mode: str                                      # the mode that chose new_cams ('auto' resolved)
    sim: Similarity
    markers_file: Path
    markers: MarkerFile
    world_scenes: list[list[float]]                       # output frame, mm
    world_images: dict[str, list[list[float]]] = field(default_factory=dict)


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


def _check_perspective(cam, cameras_file: Path, used_by: str) -> None:
    if not cam.is_perspective():
        raise DatagenError(f"{cameras_file}: camera {cam.camera_id} (used by {used_by}): model {cam.model.name} "
                           f"cannot be undistorted to a pinhole camera (pycolmap undistorts perspective models "
                           f"only); reconstruct with a perspective model such as OPENCV or OPENCV_FISHEYE, or "
                           f"convert the images to perspective views first")


def _undistorted(cam, blank_pixels: float, max_image_size: int, cameras_file: Path, used_by: str):
    """pycolmap.undistort_camera: the pinhole camera COLMAP's image_undistorter picks (COLMAP's pixel
    convention)."""
    import pycolmap
    opts = pycolmap.UndistortCameraOptions()
    opts.blank_pixels = float(blank_pixels)
    opts.max_image_size = int(max_image_size)
    try:
        u = pycolmap.undistort_camera(opts, cam)
    except (ValueError, RuntimeError) as e:
        raise DatagenError(f"{cameras_file}: camera {cam.camera_id} (model {cam.model.name}, used by {used_by}): "
                           f"pycolmap cannot undistort it ({e}); try --new-camera same") from None
    if u.width < 1 or u.height < 1 or not np.all(np.isfinite(u.params)):
        raise DatagenError(f"{cameras_file}: camera {cam.camera_id} (model {cam.model.name}): undistortion gives "
                           f"an empty image ({u.width}x{u.height}); check its parameters or use --new-camera same")
    return u


def new_camera(cam, mode: str, blank_pixels: float, max_image_size: int, cameras_file: Path, used_by: str
               ) -> NewCamera:
    """The pinhole camera of one input camera's undistorted images: COLMAP's choice
    (pycolmap.undistort_camera) or the distorted camera's own focal lengths, principal point and size
    ('same')."""
    _check_perspective(cam, cameras_file, used_by)
    if mode == "same":
        K = np.array([[cam.focal_length_x, 0, cam.principal_point_x - 0.5],
                      [0, cam.focal_length_y, cam.principal_point_y - 0.5], [0, 0, 1.0]])
        return NewCamera(K, int(cam.width), int(cam.height))
    u = _undistorted(cam, blank_pixels, max_image_size, cameras_file, used_by)
    K = np.array(u.calibration_matrix(), float)
    K[:2, 2] -= 0.5
    return NewCamera(K, int(u.width), int(u.height))


def _field_of_view(u) -> np.ndarray:
    """[x_min, x_max, y_min, y_max] of a pinhole camera's image (pixel edges) on the plane z = 1."""
    fx, fy, cx, cy = u.params
    return np.array([-cx / fx, (u.width - cx) / fx, -cy / fy, (u.height - cy) / fy])


def _camera_on(fov: np.ndarray, fx: float, fy: float, max_image_size: int) -> NewCamera:
    """The pinhole camera of focal lengths fx, fy whose image lies inside FOV (z = 1 plane), centred in
    it; scaled down so its longest side is at most max_image_size (> 0)."""
    w, h = fx * (fov[1] - fov[0]), fy * (fov[3] - fov[2])
    if max_image_size > 0 and max(w, h) > max_image_size:
        k = max_image_size / max(w, h)
        fx, fy, w, h = fx * k, fy * k, w * k, h * k
    W, H = max(1, int(math.floor(w + 1e-6))), max(1, int(math.floor(h + 1e-6)))
    cx = -fov[0] * fx - (w - W) / 2 - 0.5          # BOP convention
    cy = -fov[2] * fy - (h - H) / 2 - 0.5
    return NewCamera(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), W, H)


def blank_fraction(cam, mx: np.ndarray, my: np.ndarray) -> float:
    """Fraction of pinhole pixels whose ray falls outside the distorted image of `cam` (left blank)."""
    out = (mx < -0.5) | (mx > cam.width - 0.5) | (my < -0.5) | (my > cam.height - 0.5)
    return float(out.mean())


def _coarse(nc: NewCamera, samples: int = 160) -> NewCamera:
    """The same camera on a grid of about `samples` pixels along its longest side (for blank fractions)."""
    k = min(1.0, samples / max(nc.width, nc.height))
    K = nc.K.copy()
    K[:2] *= k
    return NewCamera(K, max(1, round(nc.width * k)), max(1, round(nc.height * k)))


def common_camera(cams: dict, users: dict[int, str], blank_pixels: float, max_image_size: int,
                  cameras_file: Path) -> tuple[NewCamera, dict[int, float]]:
    """One pinhole camera for every input camera, so the dataset has one image size and K. Its field of
    view spans from the intersection of COLMAP's no-blank choices of all cameras (blank_pixels 0) towards
    the union of their keep-every-pixel choices (blank_pixels 1), as far as leaves no image more than
    `blank_pixels` blank; its focal lengths are the largest of the cameras' (no image is downsampled,
    unless --max-image-size asks). Returns it with the blank fraction of each camera's images."""
    inner, outer, fx, fy = [], [], 0.0, 0.0
    for cid, cam in cams.items():
        _check_perspective(cam, cameras_file, users[cid])
        u0 = _undistorted(cam, 0.0, -1, cameras_file, users[cid])
        inner.append(_field_of_view(u0))
        outer.append(_field_of_view(_undistorted(cam, 1.0, -1, cameras_file, users[cid])))
        fx, fy = max(fx, u0.params[0]), max(fy, u0.params[1])
    inner, outer = np.array(inner), np.array(outer)
    lo = np.array([inner[:, 0].max(), inner[:, 1].min(), inner[:, 2].max(), inner[:, 3].min()])
    hi = np.array([outer[:, 0].min(), outer[:, 1].max(), outer[:, 2].min(), outer[:, 3].max()])
    if lo[1] - lo[0] < 1 / fx or lo[3] - lo[2] < 1 / fy:
        raise DatagenError(f"{cameras_file}: cameras {sorted(cams)} share no field of view (their undistorted "
                           f"images do not overlap on the image plane), so no one pinhole camera holds them all; "
                           f"make one capture per group of cameras that share a view (a sparse model each)")

    def blank(s: float, exact: bool = False) -> tuple[NewCamera, dict[int, float]]:
        nc = _camera_on(lo + s * (hi - lo), fx, fy, max_image_size)
        grid = nc if exact else _coarse(nc)
        return nc, {cid: blank_fraction(cam, *undistortion_maps(cam, grid)) for cid, cam in cams.items()}

    def widest(a: float, b: float, steps: int, exact: bool):
        """The largest s in [a, b] whose images stay within the allowed blank (bisection; a is taken as
        allowed)."""
        best = blank(a, exact)
        for _ in range(steps):
            m = (a + b) / 2
            trial = blank(m, exact)
            if max(trial[1].values()) <= blank_pixels:
                a, best = m, trial
            else:
                b = m
        return a, best

    if blank_pixels <= 0:
        return blank(0.0)
    top = blank(1.0, exact=True)
    if max(top[1].values()) <= blank_pixels:
        return top
    s, _ = widest(0.0, 1.0, 12, exact=False)      # on a coarse grid, then checked on every pixel
    best = blank(s, exact=True)
    if max(best[1].values()) > blank_pixels:
        _, best = widest(0.0, s, 6, exact=True)
    return best


def choose_cameras(cams: dict, users: dict[int, str], mode: str, blank_pixels: float, max_image_size: int,
                   cameras_file: Path) -> tuple[dict[int, NewCamera], str]:
    """The pinhole camera of each input camera and the mode that gave it. A BOP dataset has one image
    size, so 'auto' is COLMAP's camera when the model's cameras all give the same one and 'common'
    otherwise; 'colmap' and 'same' are refused where they would give images of different sizes."""
    if mode == "common":
        nc, _ = common_camera(cams, users, blank_pixels, max_image_size, cameras_file)
        return {cid: nc for cid in cams}, mode
    per = {cid: new_camera(cam, "same" if mode == "same" else "colmap", blank_pixels, max_image_size,
                           cameras_file, users[cid]) for cid, cam in cams.items()}
    first = next(iter(per.values()))
    if mode == "auto":
        if all(nc.width == first.width and nc.height == first.height and np.array_equal(nc.K, first.K)
               for nc in per.values()):
            return per, "colmap"
        return choose_cameras(cams, users, "common", blank_pixels, max_image_size, cameras_file)
    sizes = {}
    for cid, nc in per.items():
        sizes.setdefault((nc.width, nc.height), []).append(cid)
    if len(sizes) > 1:
        listed = "; ".join(f"{w}x{h}: camera(s) {ids[:5]}{' ...' if len(ids) > 5 else ''} (used by {users[ids[0]]})"
                           for (w, h), ids in sorted(sizes.items()))
        raise DatagenError(f"{cameras_file}: with --new-camera {mode} the {len(cams)} cameras of the model give "
                           f"undistorted images of {len(sizes)} sizes ({listed}), but a BOP dataset has one image "
                           f"size (camera.json width, height): use --new-camera common (the default for such a "
                           f"model): one pinhole camera for all images, each resampled to it")
    return per, mode


def undistortion_maps(cam, new: NewCamera, rows_per_chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps (OpenCV pixel convention) from the pinhole image to the distorted one: each
    pinhole pixel's ray, projected by the COLMAP camera model. Rays the model cannot project get -1
    (outside: blank)."""
    W, H = new.width, new.height
    fx, fy, cx, cy = new.K[0, 0], new.K[1, 1], new.K[0, 2], new.K[1, 2]
    mx = np.empty((H, W), np.float32)
    my = np.empty((H, W), np.float32)
    xs = (np.arange(W) - cx) / fx
    for y0 in range(0, H, rows_per_chunk):
        ys = (np.arange(y0, min(H, y0 + rows_per_chunk)) - cy) / fy
        gx, gy = np.meshgrid(xs, ys)
        rays = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)], 1)
        uv = np.asarray(cam.img_from_cam(rays, check_cheirality=False), float) - 0.5
        uv[~np.all(np.isfinite(uv), 1)] = -1.0
        mx[y0:y0 + len(ys)] = uv[:, 0].reshape(len(ys), W)
        my[y0:y0 + len(ys)] = uv[:, 1].reshape(len(ys), W)
    return mx, my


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


# --------------------------------------------------------------------------------------------
# Planning: every input read and checked before anything is written

def _load_markers(path: Path) -> MarkerFile:
    mf = load_marker_file(path)
    if mf.frame != "world":
        raise DatagenError(f"{path}: field 'frame' is '{mf.frame}'; `datagen capture` needs world-frame markers "
                           f"(a motion-capture export, mm): {{\"frame\": \"world\", \"scenes\": {{\"0\": [[x, y, z], "
                           f"...]}}}}")
    bad = [k for k in mf.scenes if k != "0"]
    if bad:
        raise DatagenError(f"{path}: field 'scenes' has key '{bad[0]}'; a capture is one scene: put its static "
                           f"markers under 'scenes': {{\"0\": [...]}}")
    return mf


def _image_key(key: str, by_name: dict[str, CaptureImage], by_id: dict[int, CaptureImage], path: Path
               ) -> CaptureImage:
    if key in by_name:
        return by_name[key]
    s, _, i = key.partition("/")
    if s == "0" and i.isdigit() and int(i) in by_id:
        return by_id[int(i)]
    raise DatagenError(f"{path}: field 'images' key '{key}' names no registered image of the model; use the "
                       f"COLMAP image name (e.g. '{next(iter(by_name))}') or '0/<im_id>'")


def _read_observations(path: Path, by_name: dict[str, CaptureImage], n_markers: int, markers_file: Path
                       ) -> dict[int, list[tuple[CaptureImage, np.ndarray]]]:
    data = read_json(path, "--observations")
    if not isinstance(data, dict) or not isinstance(data.get("images"), dict) or not data["images"]:
        raise DatagenError(f"{path}: field 'images' missing or empty; observations are {{\"images\": {{\"<image "
                           f"name>\": {{\"<marker index>\": [u, v], ...}}}}}} (pixels of the input images, OpenCV "
                           f"convention; marker index into 'scenes' '0' of {markers_file})")
    obs: dict[int, list] = {}
    for name, per in data["images"].items():
        if name not in by_name:
            raise DatagenError(f"{path}: field 'images' key '{name}' is no registered image of the COLMAP model "
                               f"(names as in its images file, e.g. '{next(iter(by_name))}')")
        if not isinstance(per, dict):
            raise DatagenError(f"{path}: field 'images.{name}' must map marker indices to [u, v]")
        for k, uv in per.items():
            if not (isinstance(k, str) and k.isdigit() and int(k) < n_markers):
                raise DatagenError(f"{path}: field 'images.{name}' key '{k}' is no marker index of {markers_file} "
                                   f"('scenes' '0' holds {n_markers} markers: indices 0-{n_markers - 1})")
            uv = _number_list(uv, 2, path, f"images.{name}.{k}")
            obs.setdefault(int(k), []).append((by_name[name], uv))
    return obs


def fit_similarity(path: Path, mocap_mm: np.ndarray, by_name: dict[str, CaptureImage], cameras: dict,
                   markers_file: Path, max_rms_mm: float) -> Similarity:
    """Triangulate each marker seen in >= 2 images in COLMAP's frame, then fit the similarity."""
    obs = _read_observations(path, by_name, len(mocap_mm), markers_file)
    used, pts, skipped = [], [], {}
    for j in sorted(obs):
        views = obs[j]
        if len(views) < 2:
            skipped[j] = "seen in fewer than 2 images"
            continue
        C, D = [], []
        for im, uv in views:
            x = np.asarray(cameras[im.camera_id].cam_from_img(np.array([uv + 0.5])), float).reshape(2)
            if not np.all(np.isfinite(x)):
                raise DatagenError(f"{path}: field 'images.{im.name}.{j}': pixel {uv.tolist()} cannot be "
                                   f"unprojected by camera {im.camera_id}")
            d = im.R_cw.T @ np.array([x[0], x[1], 1.0])
            C.append(im.center)
            D.append(d / np.linalg.norm(d))
        D = np.array(D)
        angle = max(np.degrees(np.arccos(np.clip(D[a] @ D[b], -1, 1)))
                    for a in range(len(D)) for b in range(a + 1, len(D)))
        if angle < MIN_TRIANGULATION_DEG:
            skipped[j] = f"rays within {angle:.2f} deg of each other"
            continue
        p = triangulate(np.array(C), D)
        behind = [im.name for im, _ in views if (im.R_cw @ p + im.t_cw)[2] <= 0]
        if behind:
            raise DatagenError(f"{path}: marker {j} triangulates behind image '{behind[0]}'; its observations "
                               f"belong to different markers (check the indices of field 'images')")
        used.append(j)
        pts.append(p)
    if len(used) < 3:
        raise DatagenError(f"{path}: only {len(used)} marker(s) triangulate (seen in >= 2 images with rays "
                           f">= {MIN_TRIANGULATION_DEG} deg apart; skipped: {skipped}); a similarity needs 3 or "
                           f"more non-collinear markers: add observations, or give --transform")
    src, dst = mocap_mm[used], np.array(pts)
    sv = np.linalg.svd(src - src.mean(0), compute_uv=False)
    if sv[1] < 0.01 * sv[0]:
        raise DatagenError(f"{path}: markers {used} of {markers_file} are (nearly) collinear; the rotation about "
                           f"their line is undetermined: observe a marker off that line")
    s, R, t = umeyama(src, dst)
    res = np.linalg.norm(s * src @ R.T + t - dst, axis=1) / s
    rms = float(np.sqrt((res ** 2).mean()))
    fit = {"markers": used, "residual_mm": dict(zip(map(str, used), res.round(3).tolist())), "rms_mm": rms,
           "skipped": {str(k): v for k, v in skipped.items()}}
    if rms > max_rms_mm:
        worst = used[int(np.argmax(res))]
        raise DatagenError(f"{path}: the fitted similarity leaves an RMS residual of {rms:.1f} mm (> --fit-max-rms "
                           f"{max_rms_mm}); marker {worst} is worst at {res.max():.1f} mm: check that the marker "
                           f"indices in field 'images' match the order of 'scenes' '0' in {markers_file}")
    return Similarity(s, R, t, "fitted", path, fit)


def plan_capture(model, images_dir, markers, transform=None, observations=None, depth=None,
                 new_camera_mode="auto", blank_pixels=0.0, max_image_size=-1, fit_max_rms_mm=10.0) -> Plan:
    model, images_dir, markers = Path(model), Path(images_dir), Path(markers)
    recon = read_model(model)
    images_file, cameras_file = model_file(model, "images"), model_file(model, "cameras")
    if recon.num_images() == 0:
        raise DatagenError(f"{images_file}: the COLMAP model {model} has no images (field 'images' is empty); "
                           f"give the model of a finished reconstruction (e.g. sparse/0 after `colmap mapper`)")
    if not images_dir.is_dir():
        raise DatagenError(f"{images_dir}: --images folder not found; give the folder the reconstruction was made "
                           f"from (COLMAP's --image_path)")
    registered, skipped = [], []
    for iid in sorted(recon.images):
        im = recon.images[iid]
        (registered if im.has_pose else skipped).append(im)
    if not registered:
        raise DatagenError(f"{images_file}: none of the {len(skipped)} images of {model} has a pose (field "
                           f"'images': no registered image); give the model of a finished reconstruction")
    registered.sort(key=lambda im: im.name)
    cams, users, plan_images = {}, {}, []
    for im_id, im in enumerate(registered):
        path = images_dir / im.name
        if not path.is_file():
            raise DatagenError(f"{path}: image missing on disk (field 'name' of image {im.image_id} in "
                               f"{images_file}); pass --images the folder the reconstruction was made from "
                               f"(COLMAP's --image_path)")
        cam = recon.cameras[im.camera_id]
        if im.camera_id not in cams:
            cams[im.camera_id], users[im.camera_id] = cam, f"image '{im.name}'"
        w, h = image_size(path)
        if (w, h) != (cam.width, cam.height):
            raise DatagenError(f"{path}: image is {w}x{h} but camera {im.camera_id} in {cameras_file} (fields width, "
                               f"height) is {cam.width}x{cam.height}; give the images the model was made from")
        T = np.asarray(im.cam_from_world().matrix(), float)
        plan_images.append(CaptureImage(im_id, im.image_id, im.name, im.camera_id, path, T[:, :3], T[:, 3]))
    new_cams, camera_mode = choose_cameras(cams, users, new_camera_mode, blank_pixels, max_image_size, cameras_file)
    if depth is not None:
        depth = Path(depth)
        if not depth.is_dir():
            raise DatagenError(f"{depth}: --depth folder not found")
        for ci in plan_images:
            p = find_depth(depth, ci.name)
            if p is None:
                raise DatagenError(f"{depth}: no depth map for image '{ci.name}' (looked for "
                                   f"{', '.join(ci.name + s for s in DEPTH_SUFFIXES)} and "
                                   f"{Path(ci.name).with_suffix('.png')}); give every image a depth map or leave "
                                   f"out --depth")
            size = _bin_depth_size(p) if p.suffix == ".bin" else image_size(p)
            cam = cams[ci.camera_id]
            if size != (cam.width, cam.height):
                raise DatagenError(f"{p}: depth is {size[0]}x{size[1]} but image '{ci.name}' is {cam.width}x"
                                   f"{cam.height}; depth maps must be aligned with the input images (for COLMAP's "
                                   f"dense depth, give the dense workspace's sparse/ and images/)")
            ci.depth_path = p
    mf = _load_markers(markers)
    by_name = {ci.name: ci for ci in plan_images}
    by_id = {ci.im_id: ci for ci in plan_images}
    static_mm = np.asarray(mf.scenes.get("0", []), float).reshape(-1, 3)
    per_image = {_image_key(k, by_name, by_id, markers).im_id: np.asarray(v, float).reshape(-1, 3)
                 for k, v in mf.images.items()}
    if transform is not None:
        sim = load_similarity(Path(transform))
    else:
        if len(static_mm) < 3:
            raise DatagenError(f"{markers}: field 'scenes' '0' holds {len(static_mm)} marker(s); fitting the "
                               f"similarity from --observations needs 3 or more static markers")
        sim = fit_similarity(Path(observations), static_mm, by_name, cams, markers, fit_max_rms_mm)
    _check_in_front(sim, static_mm, per_image, plan_images, markers, model)
    world_static = (sim.apply(static_mm) / sim.scale).tolist() if len(static_mm) else []
    world_images = {f"0/{i}": (sim.apply(v) / sim.scale).tolist() for i, v in sorted(per_image.items())}
    return Plan(model, images_dir, recon, plan_images, [im.name for im in skipped], new_cams, camera_mode, sim,
                markers, mf, world_static, world_images)


def _check_in_front(sim: Similarity, static_mm, per_image, images: list[CaptureImage], markers: Path, model: Path):
    """A marker behind every camera means the transform is wrong (inverted, transposed, mm vs m)."""
    fields = "'scale', 'rotation', 'translation'" if sim.source == "given" else "(fitted from 'images')"
    hint = ("check that it maps motion-capture mm to COLMAP's world (x_colmap = scale * R @ x_mm + t), not the "
            "inverse, and that 'rotation' is not transposed")
    if len(static_mm):
        pc = sim.apply(static_mm)
        z = np.stack([pc @ im.R_cw[2] + im.t_cw[2] for im in images], 1)   # (markers, images)
        for j in np.flatnonzero(~(z > 0).any(1)):
            raise DatagenError(f"{sim.file}: fields {fields} put marker {j} of {markers} (scenes '0', at "
                               f"{np.round(static_mm[j], 1).tolist()} mm) behind every camera of {model} (z <= 0 "
                               f"in all {len(images)} images); {hint}")
    if per_image:
        by_id = {im.im_id: im for im in images}
        if not any(((sim.apply(v) @ by_id[i].R_cw[2] + by_id[i].t_cw[2]) > 0).any() for i, v in per_image.items()):
            raise DatagenError(f"{sim.file}: fields {fields} put every marker of {markers} field 'images' behind "
                               f"its camera; {hint}")


# --------------------------------------------------------------------------------------------
# Writing

def _options(model, images_dir, markers, transform, observations, depth, input_depth_scale, depth_scale,
             new_camera_mode, blank_pixels, max_image_size, interpolation, fit_max_rms_mm) -> dict:
    r = lambda p: str(Path(p).resolve()) if p is not None else None  # noqa: E731
    return {"model": r(model), "images": r(images_dir), "markers": r(markers), "transform": r(transform),
            "observations": r(observations), "depth": r(depth), "input_depth_scale": input_depth_scale,
            "depth_scale": depth_scale, "new_camera": new_camera_mode, "blank_pixels": blank_pixels,
            "max_image_size": max_image_size, "interpolation": interpolation, "fit_max_rms_mm": fit_max_rms_mm}


def _read_record(out: Path) -> dict | None:
    try:
        r = json.loads((out / RECORD).read_text())
        return r if isinstance(r, dict) else None
    except (OSError, ValueError):
        return None


def _check_output(out: Path) -> dict | None:
    """An output folder is new, empty, or an earlier capture (never another dataset)."""
    if not out.exists():
        return None
    rec = _read_record(out)
    if rec is not None and rec.get("stage") == STAGE:
        return rec
    if any(p.name != LOCK for p in out.iterdir()):
        raise DatagenError(f"--out {out}: exists and was not written by `datagen capture` (no {RECORD} of this "
                           f"stage); it is never overwritten: choose a new or empty folder")
    return None


def _outputs(out: Path) -> list[Path]:
    sd = out / SPLIT / SCENE
    return [out / "camera.json", out / "markers_world.json", out / "similarity.json", out / MODELS_INFO,
            sd / "rgb", sd / "depth",
            sd / "scene_camera.json", sd / "scene_gt.json", sd / "scene_gt_info.json"]


def _inputs(plan: Plan, observations, transform) -> str:
    files = [plan.model, *(ci.path for ci in plan.images), *(ci.depth_path for ci in plan.images if ci.depth_path),
             plan.markers_file] + [Path(p) for p in (transform, observations) if p is not None]
    return fingerprint(*files)


def capture_dataset(model, images, out, markers, transform=None, observations=None, depth=None,
                    input_depth_scale: float = 1.0, depth_scale: float = 0.1, new_camera: str = "auto",
                    blank_pixels: float = 0.0, max_image_size: int = -1, interpolation: str = "linear",
                    fit_max_rms_mm: float = 10.0, progress: bool = True) -> dict:
    """Undistort a COLMAP reconstruction's images (and depth) to pinhole and write them as one BOP scene
    with world-to-camera poses in mm and the markers in that world frame. Returns the record
    (capture.json). A rerun with the same options and unchanged inputs does nothing."""
    if (transform is None) == (observations is None):
        raise DatagenError("give exactly one of --transform FILE (the similarity from motion-capture mm to COLMAP's "
                           "world) and --observations FILE (marker pixels to fit it from)")
    if new_camera not in NEW_CAMERAS:
        raise DatagenError(f"--new-camera must be one of {list(NEW_CAMERAS)}, got '{new_camera}'")
    if interpolation not in INTERPOLATIONS:
        raise DatagenError(f"--interpolation must be one of {list(INTERPOLATIONS)}, got '{interpolation}'")
    for name, v in (("--depth-scale", depth_scale), ("--input-depth-scale", input_depth_scale),
                    ("--fit-max-rms", fit_max_rms_mm)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise DatagenError(f"{name} must be a finite number > 0, got {v!r}")
    if not (math.isfinite(blank_pixels) and 0 <= blank_pixels <= 1):
        raise DatagenError(f"--blank-pixels must be between 0 and 1, got {blank_pixels!r}")
    out = check_out(out, "--out", inputs=tuple(Path(p) for p in (model, images, depth) if p is not None))
    _check_output(out)
    plan = plan_capture(model, images, markers, transform, observations, depth, new_camera, blank_pixels,
                        max_image_size, fit_max_rms_mm)
    options = _options(model, images, markers, transform, observations, depth, input_depth_scale, depth_scale,
                       new_camera, blank_pixels, max_image_size, interpolation, fit_max_rms_mm)
    inputs = _inputs(plan, observations, transform)
    with output_lock(out):
        rec = _check_output(out)   # again, under the lock
        if (rec is not None and rec.get("complete") and rec.get("options") == options
                and rec.get("inputs") == inputs and rec.get("output") == fingerprint(*_outputs(out))):
            return {**rec, "made": False}
        clean_stale(out, (".capture.tmp_*", ".*.tmp", f"{SPLIT}/{SCENE}/.rgb.old_*", f"{SPLIT}/{SCENE}/.depth.old_*",
                          f"{SPLIT}/{SCENE}/.*.tmp"))
        return _write(plan, out, options, inputs, input_depth_scale, depth_scale, interpolation, progress)


def _write(plan: Plan, out: Path, options, inputs, input_depth_scale, depth_scale, interpolation, progress) -> dict:
    from tqdm import tqdm
    tmp = out / f".capture.tmp_{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "rgb").mkdir(parents=True)
    (tmp / "depth").mkdir()
    s = plan.sim.scale
    maps: dict[int, tuple[np.ndarray, np.ndarray]] = {}   # the last camera's only (one camera per image is common)
    blank: dict[int, float] = {}
    scene_camera, scene_gt, listing = {}, {}, []
    try:
        for ci in tqdm(plan.images, desc="capture", unit="image", disable=not progress, file=sys.stderr):
            cam, nc = plan.recon.cameras[ci.camera_id], plan.new_cams[ci.camera_id]
            if ci.camera_id not in maps:
                maps = {ci.camera_id: undistortion_maps(cam, nc)}
                blank[ci.camera_id] = blank_fraction(cam, *maps[ci.camera_id])
            mx, my = maps[ci.camera_id]
            img = read_image(ci.path)
            rgb = cv2.remap(img, mx, my, INTERPOLATIONS[interpolation], borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            write_image_atomic(tmp / "rgb" / f"{ci.im_id:06d}.png", rgb)
            if ci.depth_path is not None:
                d = read_depth_input(ci.depth_path, s, input_depth_scale)
                d = cv2.remap(d, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
                q = np.round(d.astype(np.float64) / depth_scale)
                if q.max(initial=0) > 65535:
                    raise DatagenError(f"{ci.depth_path}: depth up to {d.max():.0f} mm does not fit uint16 with "
                                       f"--depth-scale {depth_scale} (max {65535 * depth_scale:.0f} mm); give a "
                                       f"larger --depth-scale" + (" (or check --input-depth-scale)"
                                                                  if ci.depth_path.suffix == ".png" else ""))
                dq = q.astype(np.uint16)
            else:
                dq = np.zeros((nc.height, nc.width), np.uint16)
            write_image_atomic(tmp / "depth" / f"{ci.im_id:06d}.png", dq)
            scene_camera[str(ci.im_id)] = {"cam_K": nc.K.reshape(-1).tolist(), "depth_scale": depth_scale,
                                           "cam_R_w2c": ci.R_cw.reshape(-1).tolist(),
                                           "cam_t_w2c": (ci.t_cw / s).tolist()}
            scene_gt[str(ci.im_id)] = []
            listing.append({"im_id": ci.im_id, "name": ci.name, "image_id": ci.image_id, "camera_id": ci.camera_id,
                            "depth": str(ci.depth_path) if ci.depth_path else None})
        first = plan.new_cams[plan.images[0].camera_id]
        camera = {"cx": first.K[0, 2], "cy": first.K[1, 2], "fx": first.K[0, 0], "fy": first.K[1, 1],
                  "width": first.width, "height": first.height, "depth_scale": depth_scale}
        mk = {"frame": "world", "radius": plan.markers.radius}
        if plan.world_scenes:
            mk["scenes"] = {"0": plan.world_scenes}
        if plan.world_images:
            mk["images"] = plan.world_images
        cameras = {str(cid): {"model": plan.recon.cameras[cid].model.name,
                              "params": np.asarray(plan.recon.cameras[cid].params).tolist(),
                              "width": plan.recon.cameras[cid].width, "height": plan.recon.cameras[cid].height,
                              "pinhole_K": nc.K.reshape(-1).tolist(), "pinhole_width": nc.width,
                              "pinhole_height": nc.height, "blank_fraction": blank[cid]}
                   for cid, nc in plan.new_cams.items()}
        sd = out / SPLIT / SCENE
        sd.mkdir(parents=True, exist_ok=True)
        base = {"stage": STAGE, "options": options, "inputs": inputs}
        write_json_atomic(out / RECORD, {**base, "complete": False})   # never taken as done while replacing
        replace_dir(tmp / "rgb", sd / "rgb")
        replace_dir(tmp / "depth", sd / "depth")
        write_json_atomic(sd / "scene_camera.json", scene_camera)
        write_json_atomic(sd / "scene_gt.json", scene_gt)
        write_json_atomic(sd / "scene_gt_info.json", scene_gt)
        write_json_atomic(out / "camera.json", camera)
        (out / MODELS_INFO).parent.mkdir(exist_ok=True)
        write_json_atomic(out / MODELS_INFO, {})     # a COLMAP model holds no objects: no object models
        write_json_atomic(out / "markers_world.json", mk)
        write_json_atomic(out / "similarity.json", {k: v for k, v in plan.sim.to_json().items()
                                                    if k in ("scale", "rotation", "translation", "maps")})
        record = {**base, "complete": True, "frame": "COLMAP world in mm: x_mm = x_colmap / scale; cam_t_w2c = "
                  "t_cam_from_world / scale", "similarity": plan.sim.to_json(), "new_camera": plan.camera_mode,
                  "cameras": cameras,
                  "images": listing, "skipped_unregistered": plan.skipped, "depth": options["depth"] is not None,
                  "markers": {"static": len(plan.world_scenes), "per_image_entries": len(plan.world_images),
                              "radius": plan.markers.radius},
                  "output": fingerprint(*_outputs(out))}
        write_json_atomic(out / RECORD, record)
        return {**record, "made": True}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# --------------------------------------------------------------------------------------------
# CLI

def cmd_capture(a) -> int:
    rec = capture_dataset(a.model, a.images, a.out, a.markers, transform=a.transform, observations=a.observations,
                          depth=a.depth, input_depth_scale=a.input_depth_scale, depth_scale=a.depth_scale,
                          new_camera=a.new_camera, blank_pixels=a.blank_pixels, max_image_size=a.max_image_size,
                          interpolation=a.interpolation, fit_max_rms_mm=a.fit_max_rms, progress=not a.no_progress)
    sim = rec["similarity"]
    fit = f", fit RMS {sim['fit']['rms_mm']:.2f} mm over {len(sim['fit']['markers'])} markers" if sim.get("fit") else ""
    state = "written" if rec["made"] else "up to date (same options, unchanged inputs)"
    print(f"capture: {len(rec['images'])} images -> {Path(a.out) / SPLIT / SCENE} {state}; similarity "
          f"{sim['source']} (scale {sim['scale']:.6g}{fit}); {len(rec['skipped_unregistered'])} unregistered "
          f"image(s) skipped")
    print(f"next: datagen masks {a.out} --markers {Path(a.out) / 'markers_world.json'}")
    return 0


def _image_size(s: str) -> int:
    """--max-image-size: -1 (no limit) or a side of 8..65536 px (the recipe's resolution bounds, with room)."""
    return -1 if s.strip() == "-1" else int_in(8, 65536, " px (or -1: no limit)")(s)


def add_parser(sub, command) -> argparse.ArgumentParser:
    """The `capture` subcommand, made by the CLI's `command` factory (help format, example epilog)."""
    p = command(sub, "capture", "a COLMAP reconstruction of a real capture as the BOP layout masks/inpaint read: "
                "images (and depth) undistorted to pinhole, one BOP scene with world-to-camera poses in mm, "
                "motion-capture markers mapped into that world frame",
                "datagen capture colmap/sparse/0 --images colmap/images --markers mocap.json "
                "--transform mocap_to_colmap.json --out capture", cmd_capture)
    p.add_argument("model", type=Path, metavar="MODEL",
                   help="COLMAP sparse model folder (cameras, images[, frames, rigs] as .bin or .txt), e.g. sparse/0")
    p.add_argument("--images", type=Path, required=True, metavar="DIR",
                   help="folder the reconstruction was made from (COLMAP's --image_path); image names are relative "
                        "to it")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="output dataset root (new, empty, or an earlier capture)")
    p.add_argument("--markers", type=Path, required=True, metavar="FILE",
                   help="motion-capture markers, datagen's world-frame format in mm: {\"frame\": \"world\", "
                        "\"radius\": r, \"scenes\": {\"0\": [[x,y,z],...]}, \"images\": {\"<image name>\": ...}}")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--transform", type=Path, metavar="FILE",
                   help="similarity from motion-capture mm to COLMAP's world: {\"scale\": s, \"rotation\": 3x3, "
                        "\"translation\": [x,y,z]}, x_colmap = s R x_mm + t")
    g.add_argument("--observations", type=Path, metavar="FILE",
                   help="fit the similarity instead: {\"images\": {\"<image name>\": {\"<marker index>\": [u, v]}}} "
                        "pixels in the input images (OpenCV convention), markers seen in >= 2 images")
    p.add_argument("--depth", type=Path, metavar="DIR",
                   help="depth maps aligned with the input images: NAME.geometric.bin / .photometric.bin (COLMAP, "
                        "its units) or NAME-without-extension.png (uint16); without it depth/ is all 0 (no depth: "
                        "masks then keep every projected marker pixel)")
    p.add_argument("--input-depth-scale", type=float_in(0, 1e6, " mm per unit", low_open=True), default=1.0,
                   metavar="MM",
                   help="mm per unit of the input depth PNGs")
    p.add_argument("--depth-scale", type=float_in(0.001, 10, " mm per unit (as output.depth_scale)"), default=0.1,
                   metavar="MM",
                   help="mm per unit of the written uint16 depth")
    p.add_argument("--new-camera", choices=NEW_CAMERAS, default="auto",
                   help="pinhole camera of the undistorted images: colmap (pycolmap.undistort_camera of each "
                        "camera, as COLMAP's image_undistorter), common (one camera for all images, each resampled "
                        "to it with its own distortion removed), same (the input camera's focal lengths, principal "
                        "point and size); auto: colmap when the model's cameras all give the same "
                        "pinhole camera, common otherwise (a BOP dataset has one image size)")
    p.add_argument("--blank-pixels", type=float_in(0, 1, " (a fraction)"), default=0.0, metavar="F",
                   help="--new-camera colmap/common: fraction of blank pixels allowed at the border of any image "
                        "(0: crop to valid)")
    p.add_argument("--max-image-size", type=_image_size, default=-1, metavar="PX",
                   help="--new-camera colmap/common: longest side of the undistorted images (-1: no limit)")
    p.add_argument("--interpolation", choices=sorted(INTERPOLATIONS), default="linear",
                   help="image resampling (depth is always resampled nearest-neighbour)")
    p.add_argument("--fit-max-rms", type=float_in(0, 1000, " mm", low_open=True), default=10.0, metavar="MM",
                   help="--observations: largest RMS marker residual (mm) of the fitted similarity accepted")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p
