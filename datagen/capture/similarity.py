"""The similarity between the motion-capture frame (mm) and COLMAP's world, x_colmap = s R x_mm + t:
read from a transform file (--transform), or fitted (--observations) by triangulating the markers
observed in the images and solving for it in least squares (Umeyama 1991)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DatagenError
from ..fileio import read_json
from .colmap import CaptureImage

MIN_TRIANGULATION_DEG = 1.0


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
