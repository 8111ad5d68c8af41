"""Poses, intrinsics, projection and the Blender <-> OpenCV/BOP camera conventions.

Conventions (see DESIGN.md): BOP/OpenCV camera frame (x right, y down, z forward), millimetres,
row-major rotations, integer pixel coordinates at pixel centres.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Blender cameras look down -Z with +Y up; OpenCV looks down +Z with +Y down: a 180 degree turn
# about the camera x axis maps one to the other (it is its own inverse).
BLENDER_TO_OPENCV_CAM = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The same camera at another resolution (pixel-centre convention kept)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
                          width, height)

    @staticmethod
    def from_fov(hfov_deg: float, width: int, height: int) -> "Intrinsics":
        f = (width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
        return Intrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height)


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t).reshape(3)
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return make_pose(R.T, -R.T @ t)


def transform(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ T[:3, :3].T + T[:3, 3]


def project(K: np.ndarray, R: np.ndarray, t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Project model points (N,3) in mm to pixel coordinates (N,2) with the pinhole model."""
    pc = pts @ np.asarray(R).T + np.asarray(t).reshape(1, 3)
    uv = pc @ np.asarray(K).T
    return uv[:, :2] / uv[:, 2:3]


def blender_cam_world_to_opencv(T_world_cam_blender: np.ndarray) -> np.ndarray:
    """World pose of an OpenCV camera from a Blender camera's matrix_world (same units)."""
    T = np.array(T_world_cam_blender, dtype=float).copy()
    T[:3, :3] = T[:3, :3] @ BLENDER_TO_OPENCV_CAM
    return T


def opencv_cam_world_to_blender(T_world_cam_cv: np.ndarray) -> np.ndarray:
    return blender_cam_world_to_opencv(T_world_cam_cv)  # the flip is an involution


def look_at_cv(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0), inplane_deg: float = 0.0) -> np.ndarray:
    """World pose of an OpenCV camera at `eye` whose optical axis (+z) points at `target`.

    The image's "up" (-y) is aligned with the world `up` before an in-plane rotation about z.
    """
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    up = np.asarray(up, float)
    x = np.cross(z, up)  # x = y cross z with y = -up
    if np.linalg.norm(x) < 1e-9:  # looking straight along up: pick any x
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    a = np.radians(inplane_deg)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return make_pose(R @ Rz, eye)


@dataclass(frozen=True)
class BlenderCameraParams:
    """Blender camera data that reproduces an OpenCV K exactly (sensor fit horizontal)."""
    lens_mm: float
    sensor_width_mm: float
    shift_x: float
    shift_y: float
    pixel_aspect_x: float
    pixel_aspect_y: float


def blender_camera_from_K(intr: Intrinsics, sensor_width_mm: float = 36.0) -> BlenderCameraParams:
    """Blender lens, shift and pixel aspect for an OpenCV camera matrix.

    Blender's image plane is continuous with the image centre at W/2; OpenCV pixel u's centre is
    at continuous u + 0.5, so the principal point offset is cx - (W-1)/2. With the sensor fitted
    horizontally, shifts are in units of the image width; a non-square pixel (fx != fy) is a
    pixel aspect of fx/fy, which makes the vertical unit W * fy / fx pixels.
    """
    W, H = intr.width, intr.height
    lens = intr.fx * sensor_width_mm / W
    aspect = intr.fx / intr.fy  # pixel_aspect_y / pixel_aspect_x
    if aspect >= 1.0:
        pax, pay = 1.0, aspect
    else:
        pax, pay = 1.0 / aspect, 1.0
    shift_x = -(intr.cx - (W - 1) / 2.0) / W
    shift_y = (intr.cy - (H - 1) / 2.0) / (W * intr.fy / intr.fx)
    return BlenderCameraParams(lens, sensor_width_mm, shift_x, shift_y, pax, pay)


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle between two rotations in degrees."""
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


# How far from orthonormal a label's rotation may be. The benchmarks ship ground truth rounded and
# re-estimated: a real LM-O test scene's scene_gt.json is up to 9.6e-3 off (median 2.2e-4, 64 % of its
# labels above 1e-4), and the BOP toolkit scores those labels. 2e-2 reads them; a matrix scaled by 1 % or
# more, a shear, R = 2I or any other matrix that is not a rotation is still refused.
ROTATION_TOL = 2e-2


# What a real camera can be: a field of view between these (a 0.5 degree telephoto to the 179 degrees
# the recipe's hfov_deg allows), square-ish pixels and a principal point near the image. A K outside them is
# a unit or typing slip (fx in metres, a K of another image size), and renders or predicts nonsense.
FOV_DEG = (0.5, 179.0)
ASPECT = (0.25, 4.0)  # fy / fx
PP_MARGIN = 0.5  # the principal point within half the image beyond each edge


def pinhole_problem(K: np.ndarray) -> str | None:
    """Why a finite 3x3 K is no pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]], or None."""
    if K[1, 0] != 0 or np.abs(K[2] - [0, 0, 1]).max() > 1e-9:
        return "is no pinhole matrix (its last row must be 0, 0, 1 and K[1][0] 0)"
    return None


def intrinsics_problem(fx, fy, cx, cy, width=None, height=None) -> str | None:
    """Why (fx, fy, cx, cy) is no camera for an image of width x height (None: size unknown), or None.
    The one check every reader of a K uses (camera.json, scene_camera.json's cam_K, the recipe)."""
    try:
        v = np.array([fx, fy, cx, cy], float)
    except (TypeError, ValueError):
        return f"fx, fy, cx, cy must be numbers, got {[fx, fy, cx, cy]}"
    if not np.isfinite(v).all():
        return f"fx={fx}, fy={fy}, cx={cx}, cy={cy} must be finite"
    if fx <= 0 or fy <= 0:
        return f"fx={fx:g} and fy={fy:g} must be > 0 (focal lengths in pixels)"
    if not ASPECT[0] <= fy / fx <= ASPECT[1]:
        return f"fy / fx = {fy / fx:.3g} is no camera's pixel aspect (expected {ASPECT[0]:g}..{ASPECT[1]:g})"
    if width is None or height is None:
        return None
    for f, n, axis in ((fx, width, "horizontal"), (fy, height, "vertical")):
        fov = float(np.degrees(2 * np.arctan2(n / 2, f)))
        if not FOV_DEG[0] <= fov <= FOV_DEG[1]:
            return (f"f{'x' if axis == 'horizontal' else 'y'}={f:g} px gives a {axis} field of view of {fov:.3g} "
                    f"degrees on {width}x{height} images (a camera has {FOV_DEG[0]:g}..{FOV_DEG[1]:g}): focal "
                    f"lengths are in pixels of this image size")
    for c, n, name in ((cx, width, "cx"), (cy, height, "cy")):
        if not -PP_MARGIN * n <= c <= (1 + PP_MARGIN) * n:
            return (f"{name}={c:g} puts the principal point far outside the {width}x{height} image (expected "
                    f"{-PP_MARGIN * n:g}..{(1 + PP_MARGIN) * n:g} px)")
    return None


def rotation_problem(R, tol: float = ROTATION_TOL) -> str | None:
    """Why R is not a rotation matrix (wrong size, non-finite, not orthonormal, a reflection), or None.
    Metrics computed from a non-rotation are numbers with no meaning, so readers refuse them."""
    R = np.asarray(R, float)
    if R.size != 9:
        return f"has {R.size} numbers instead of 9 (row-major 3x3)"
    R = R.reshape(3, 3)
    if not np.isfinite(R).all():
        return "is not finite (NaN or inf)"
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if err > tol or det <= 0:  # orthonormal rows give |det| within ~1.5 tol of 1: only the sign is left to test
        kind = "a reflection" if det < 0 else "not orthonormal"
        return (f"is not a rotation, {kind} (|R R^T - I| = {err:.2e}, det {det:.4f}; the tolerance is "
                f"{tol:g}): it must be orthonormal with det +1")
    return None
