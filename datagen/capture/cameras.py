"""The pinhole camera of the undistorted images and the maps that resample each image to it.

A BOP dataset has one image size and K, so the choice is per model, not per image: COLMAP's own
undistorted camera ('colmap'), one camera shared by all input cameras ('common'), or the input camera's
intrinsics ('same'). K is kept in BOP's pixel convention (centres at integers, COLMAP's minus 0.5)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import DatagenError

NEW_CAMERAS = ("auto", "common", "colmap", "same")
INTERPOLATIONS = {"linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC, "lanczos": cv2.INTER_LANCZOS4,
                  "nearest": cv2.INTER_NEAREST}


@dataclass
class NewCamera:
    K: np.ndarray         # BOP convention (pixel centres at integers)
    width: int
    height: int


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
